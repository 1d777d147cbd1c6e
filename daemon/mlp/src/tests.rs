use rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::*;

fn uniform(rng: &mut Xoshiro256PlusPlus, n: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|_| ((rng.next_u32() >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0) * scale)
        .collect()
}

struct Net {
    sizes: Vec<usize>,
    acts: Vec<Activation>,
    weights: Vec<Vec<f32>>,
    biases: Vec<Vec<f32>>,
}

impl Net {
    fn random(sizes: &[usize], acts: &[Activation], seed: u64) -> Net {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for w in sizes.windows(2) {
            let s = (6.0 / (w[0] + w[1]) as f32).sqrt();
            weights.push(uniform(&mut rng, w[0] * w[1], s));
            biases.push(uniform(&mut rng, w[1], 0.5));
        }
        Net {
            sizes: sizes.to_vec(),
            acts: acts.to_vec(),
            weights,
            biases,
        }
    }

    fn specs(&self) -> Vec<LayerSpec<'_>> {
        (0..self.acts.len())
            .map(|i| LayerSpec {
                inputs: self.sizes[i],
                outputs: self.sizes[i + 1],
                activation: self.acts[i],
                weight: &self.weights[i],
                bias: &self.biases[i],
            })
            .collect()
    }

    /// Independent reference: f64 throughout, libm activations.
    fn reference(&self, x: &[f32]) -> Vec<f32> {
        let mut v: Vec<f64> = x.iter().map(|&a| a as f64).collect();
        for i in 0..self.acts.len() {
            let (k, n) = (self.sizes[i], self.sizes[i + 1]);
            v = (0..n)
                .map(|o| {
                    let s: f64 = (0..k).map(|j| self.weights[i][o * k + j] as f64 * v[j]).sum();
                    let s = s + self.biases[i][o] as f64;
                    match self.acts[i] {
                        Activation::Identity => s,
                        Activation::Relu => s.max(0.0),
                        Activation::Elu => {
                            if s > 0.0 {
                                s
                            } else {
                                s.exp() - 1.0
                            }
                        }
                        Activation::Tanh => s.tanh(),
                    }
                })
                .collect();
        }
        v.into_iter().map(|a| a as f32).collect()
    }
}

fn check_all_kernels(sizes: &[usize], acts: &[Activation], rows: usize, stride_extra: usize, seed: u64) {
    let net = Net::random(sizes, acts, seed);
    let k0 = sizes[0];
    let stride = k0 + stride_extra;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed + 1);
    let x = uniform(&mut rng, rows * stride, 2.0);
    let want: Vec<Vec<f32>> = (0..rows)
        .map(|r| net.reference(&x[r * stride..r * stride + k0]))
        .collect();
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let mlp = Mlp::new(&net.specs(), kernel).unwrap();
        let mut scratch = mlp.scratch(rows.max(1) + 3);
        let out = mlp.forward(&x, stride, rows, &mut scratch).unwrap();
        assert_eq!((out.rows, out.outputs), (rows, *sizes.last().unwrap()));
        for (r, want_r) in want.iter().enumerate() {
            for (o, (&got, &w)) in out.row(r).iter().zip(want_r).enumerate() {
                assert!(
                    (got - w).abs() <= 2e-4 * (1.0 + w.abs()),
                    "{kernel:?} sizes {sizes:?} row {r} out {o}: {got} vs {w}"
                );
            }
        }
    }
}

#[test]
fn every_kernel_matches_the_reference_on_the_paper_shapes() {
    use Activation::*;
    check_all_kernels(&[82, 256, 128, 70], &[Elu, Elu, Identity], 37, 0, 1);
    check_all_kernels(&[82, 256, 128, 4], &[Elu, Elu, Identity], 25, 3, 2);
    check_all_kernels(&[70, 256, 128, 1], &[Tanh, Relu, Identity], 13, 0, 3);
    check_all_kernels(&[2100, 256, 128, 12], &[Elu, Elu, Identity], 7, 70, 4);
}

#[test]
fn every_kernel_matches_the_reference_on_odd_shapes_and_remainders() {
    use Activation::*;
    for (i, rows) in [1usize, 2, 5, 6, 11, 12, 13, 25, 31].into_iter().enumerate() {
        check_all_kernels(&[1, 1], &[Identity], rows, 0, 10 + i as u64);
        check_all_kernels(&[7, 33, 17], &[Relu, Tanh], rows, 2, 20 + i as u64);
        check_all_kernels(
            &[5, 12, 16, 32, 3],
            &[Elu, Elu, Elu, Identity],
            rows,
            1,
            30 + i as u64,
        );
    }
}

#[test]
fn kernels_agree_with_each_other_bit_for_bit_within_rounding() {
    // The wide kernels and glam sum in the same order (k ascending, one FMA per term), so they
    // agree exactly, one row (the wide kernels' own one-row path) or many; the scalar
    // reference differs only by rounding.
    let shapes: [(&[usize], &[Activation]); 2] = [
        (
            &[82, 256, 128, 70],
            &[Activation::Elu, Activation::Elu, Activation::Identity],
        ),
        (&[73, 200, 3], &[Activation::Tanh, Activation::Identity]),
    ];
    for (seed, (sizes, acts)) in shapes.into_iter().enumerate() {
        let net = Net::random(sizes, acts, 7 + seed as u64);
        let k0 = sizes[0];
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
        let x = uniform(&mut rng, 50 * k0, 1.0);
        for rows in [1, 2, 50] {
            let outs: Vec<(Kernel, Vec<f32>)> = [Kernel::Glam, Kernel::Avx2, Kernel::Avx512]
                .into_iter()
                .filter(|k| k.available())
                .map(|k| {
                    let mlp = Mlp::new(&net.specs(), k).unwrap();
                    let mut s = mlp.scratch(rows);
                    let o = mlp.forward(&x, k0, rows, &mut s).unwrap();
                    (k, (0..rows).flat_map(|r| o.row(r).to_vec()).collect())
                })
                .collect();
            for (k, o) in &outs[1..] {
                assert_eq!(
                    o, &outs[0].1,
                    "{sizes:?} rows {rows}: {k:?} differs from {:?}",
                    outs[0].0
                );
            }
        }
    }
}

#[test]
fn empty_batches_and_bad_sizes_are_errors_not_panics() {
    let net = Net::random(&[4, 8, 2], &[Activation::Relu, Activation::Identity], 9);
    let mlp = Mlp::new(&net.specs(), Kernel::Glam).unwrap();
    let mut s = mlp.scratch(4);
    assert_eq!(mlp.forward(&[], 4, 0, &mut s).unwrap().rows, 0);
    assert_eq!(
        mlp.forward(&[0.0; 40], 4, 5, &mut s).unwrap_err(),
        MlpError::BatchTooLarge {
            batch: 5,
            capacity: 4
        }
    );
    assert!(matches!(
        mlp.forward(&[0.0; 7], 4, 2, &mut s),
        Err(MlpError::InputTooShort { .. })
    ));
    assert!(matches!(
        mlp.forward(&[0.0; 8], 3, 2, &mut s),
        Err(MlpError::InputTooShort { .. })
    ));
    let other = Mlp::new(
        &Net::random(&[4, 64, 2], &[Activation::Relu, Activation::Identity], 1).specs(),
        Kernel::Glam,
    )
    .unwrap();
    let mut s2 = other.scratch(4);
    assert!(matches!(
        mlp.forward(&[0.0; 8], 4, 2, &mut s2),
        Err(MlpError::ScratchMismatch { .. })
    ));

    let mut bad = net.specs();
    bad[1].inputs = 7;
    assert!(matches!(
        Mlp::new(&bad, Kernel::Glam),
        Err(MlpError::LayerShape { layer: 1, .. })
    ));
    let w = vec![0.0; 16];
    let b = vec![0.0; 2];
    let chain = [
        bad[0],
        LayerSpec {
            inputs: 8,
            outputs: 2,
            activation: Activation::Identity,
            weight: &w,
            bias: &b,
        },
    ];
    assert!(Mlp::new(&chain, Kernel::Glam).is_ok());
    let broken = [
        chain[0],
        LayerSpec {
            inputs: 2,
            outputs: 8,
            activation: Activation::Identity,
            weight: &w,
            bias: &[0.0; 8],
        },
    ];
    assert!(matches!(
        Mlp::new(&broken, Kernel::Glam),
        Err(MlpError::Chain { layer: 1, .. })
    ));
    assert_eq!(Mlp::new(&[], Kernel::Glam).unwrap_err(), MlpError::Empty);
}

#[test]
fn best_kernel_is_available_and_names_round_trip() {
    assert!(Kernel::best().available());
    for k in Kernel::ALL {
        assert_eq!(Kernel::from_name(k.name()), Some(k));
    }
    assert_eq!(Kernel::from_name("avx1024"), None);
}

#[test]
fn a_callers_bias_replaces_the_first_layers_on_every_kernel() {
    use Activation::*;
    let net = Net::random(&[23, 40, 17], &[Elu, Identity], 11);
    let mut shifted = Net::random(&[23, 40, 17], &[Elu, Identity], 11);
    let bias: Vec<f32> = net.biases[0]
        .iter()
        .enumerate()
        .map(|(i, b)| b + 0.01 * i as f32 - 0.2)
        .collect();
    shifted.biases[0] = bias.clone();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
    let x = uniform(&mut rng, 13 * 23, 1.0);
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let (a, b) = (
            Mlp::new(&net.specs(), kernel).unwrap(),
            Mlp::new(&shifted.specs(), kernel).unwrap(),
        );
        let (mut sa, mut sb) = (a.scratch(13), b.scratch(13));
        let got = a.forward_with_bias(&x, 23, 13, &bias, &mut sa).unwrap();
        let want = b.forward(&x, 23, 13, &mut sb).unwrap();
        for r in 0..13 {
            assert_eq!(got.row(r), want.row(r), "{kernel:?} row {r}");
        }
        assert!(matches!(
            a.forward_with_bias(&x, 23, 13, &bias[1..], &mut sa),
            Err(MlpError::LayerShape { layer: 0, .. })
        ));
        // The network's own bias is back on the next plain call.
        let plain = a.forward(&x, 23, 13, &mut sa).unwrap().row(0).to_vec();
        assert_eq!(
            plain,
            Mlp::new(&net.specs(), kernel)
                .unwrap()
                .forward(&x, 23, 13, &mut a.scratch(13))
                .unwrap()
                .row(0)
        );
    }
}
