//! MLP kernel throughput on the planner's own layer shapes.

use std::time::Instant;

use gaitd_mlp::{Activation, Kernel, LayerSpec, Mlp};

/// GFLOP/s (real multiply-adds × 2, not padding) of `kernel` running the network `sizes`
/// on `batch` rows, best of several repeats of about 0.2 s each.
pub fn kernel_gflops(kernel: Kernel, sizes: &[usize], act: Activation, batch: usize) -> f64 {
    let weights: Vec<Vec<f32>> = sizes
        .windows(2)
        .enumerate()
        .map(|(i, w)| {
            (0..w[0] * w[1])
                .map(|j| ((j * 7 + i) % 13) as f32 * 0.01 - 0.06)
                .collect()
        })
        .collect();
    let biases: Vec<Vec<f32>> = sizes[1..].iter().map(|&n| vec![0.01; n]).collect();
    let specs: Vec<LayerSpec> = (0..sizes.len() - 1)
        .map(|i| LayerSpec {
            inputs: sizes[i],
            outputs: sizes[i + 1],
            activation: if i + 2 == sizes.len() {
                Activation::Identity
            } else {
                act
            },
            weight: &weights[i],
            bias: &biases[i],
        })
        .collect();
    let mlp = Mlp::new(&specs, kernel).expect("kernel available");
    let mut scratch = mlp.scratch(batch);
    let x: Vec<f32> = (0..batch * sizes[0])
        .map(|i| (i % 17) as f32 * 0.1 - 0.8)
        .collect();
    let flops_per_call = 2.0 * mlp.macs_per_row() as f64 * batch as f64;
    let calls = ((0.2e9 / flops_per_call * 20.0) as usize).max(3);
    let mut best = 0.0f64;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..calls {
            let out = mlp.forward(&x, sizes[0], batch, &mut scratch).expect("sizes fit");
            std::hint::black_box(out.data[0]);
        }
        best = best.max(flops_per_call * calls as f64 / t.elapsed().as_secs_f64() * 1e-9);
    }
    best
}
