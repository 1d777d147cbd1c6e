use gaitd_mlp::{Activation, Kernel, LayerSpec, Mlp};
use std::time::Instant;
fn main() {
    for (k, n, batch) in [
        (64usize, 64usize, 28usize),
        (128, 64, 28),
        (64, 64, 280),
        (82, 256, 530),
        (256, 128, 530),
        (128, 96, 530),
    ] {
        for act in [Activation::Identity, Activation::Elu] {
            let w = vec![0.01f32; k * n];
            let b = vec![0.0f32; n];
            let mlp = Mlp::new(
                &[LayerSpec {
                    inputs: k,
                    outputs: n,
                    activation: act,
                    weight: &w,
                    bias: &b,
                }],
                Kernel::Avx512,
            )
            .unwrap();

            let mut s = mlp.scratch(batch);
            let x = vec![0.5f32; batch * k];
            let reps = (2e9 / (2.0 * (k * n * batch) as f64)) as usize + 1;
            let mut best = 0.0f64;
            for _ in 0..3 {
                let t = Instant::now();
                for _ in 0..reps {
                    std::hint::black_box(mlp.forward(&x, k, batch, &mut s).unwrap().data[0]);
                }
                best = best.max(2.0 * (k * n * batch * reps) as f64 / t.elapsed().as_secs_f64() * 1e-9);
            }
            println!("{k}x{n} {act:?}: {best:.1}");
        }
    }
}
