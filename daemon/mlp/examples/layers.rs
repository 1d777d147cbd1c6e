//! Per-layer AVX-512 throughput on the planner's layer shapes (one layer at a time, batch of
//! 530 rows), for kernel work: `cargo run --release -p gaitd-mlp --example layers` (pin it
//! with taskset). `make bench` is the benchmark of record.

use std::time::Instant;

use gaitd_mlp::{Activation, Kernel, LayerSpec, Mlp};

fn main() {
    let kernel = Kernel::best();
    println!("kernel {}", kernel.name());
    for (k, n, batch) in [
        (82usize, 256usize, 530usize),
        (256, 128, 530),
        (128, 70, 530),
        (128, 4, 530),
        (2100, 256, 30),
    ] {
        for act in [Activation::Identity, Activation::Elu] {
            let w = vec![0.01f32; k * n];
            let b = vec![0.0f32; n];
            let spec = LayerSpec {
                inputs: k,
                outputs: n,
                activation: act,
                weight: &w,
                bias: &b,
            };
            let mlp = Mlp::new(&[spec], kernel).expect("kernel available");
            let mut s = mlp.scratch(batch);
            let x = vec![0.5f32; batch * k];
            let reps = (2e9 / (2.0 * (k * n * batch) as f64)) as usize + 1;
            let mut best = 0.0f64;
            for _ in 0..3 {
                let t = Instant::now();
                for _ in 0..reps {
                    std::hint::black_box(mlp.forward(&x, k, batch, &mut s).expect("sizes fit").data[0]);
                }
                best = best.max(2.0 * (k * n * batch * reps) as f64 / t.elapsed().as_secs_f64() * 1e-9);
            }
            println!("{k:5} → {n:4}, batch {batch:3}, {act:?}: {best:.1} GFLOP/s");
        }
    }
}
