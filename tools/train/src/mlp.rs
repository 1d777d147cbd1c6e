//! The networks as candle modules (hidden ELU layers, identity output, PyTorch weight
//! layout), a training loop with early stopping on the held-out episodes, and the export into
//! `gaitd_weights::Network`.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Shape, Tensor, Var};
use candle_nn::{Linear, Module, Optimizer, VarBuilder, VarMap};
use gaitd_weights::{Activation, Layer, Network};
use indicatif::{ProgressBar, ProgressStyle};
use rand_core::{RngCore, SeedableRng};
use serde::{Deserialize, Serialize};

pub struct Mlp {
    layers: Vec<Linear>,
    sizes: Vec<usize>,
}

impl Mlp {
    /// `sizes`: input, hidden…, output.
    pub fn new(vb: VarBuilder, sizes: &[usize]) -> Result<Mlp> {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| candle_nn::linear(w[0], w[1], vb.pp(i.to_string())))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Mlp {
            layers,
            sizes: sizes.to_vec(),
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = if i == 0 && !x.track_op() && x.rank() == 2 {
                first_layer_of_data(l, x)?
            } else {
                l.forward(&h)?
            };
            if i < last {
                h = h.elu(1.0)?;
            }
        }
        Ok(h)
    }

    /// The network as the weights format stores it. The output layer is folded with
    /// `y ↦ y·scale + shift` (per output) so the stored net speaks raw units.
    pub fn export(&self, name: &str, scale: &[f32], shift: &[f32]) -> Result<Network> {
        let last = self.layers.len() - 1;
        let mut layers = Vec::new();
        for (i, l) in self.layers.iter().enumerate() {
            let (inputs, outputs) = (self.sizes[i], self.sizes[i + 1]);
            let mut weight: Vec<f32> = l.weight().flatten_all()?.to_vec1()?;
            let mut bias: Vec<f32> = l.bias().context("bias")?.to_vec1()?;
            if i == last {
                for o in 0..outputs {
                    for w in &mut weight[o * inputs..(o + 1) * inputs] {
                        *w *= scale[o];
                    }
                    bias[o] = bias[o] * scale[o] + shift[o];
                }
            }
            layers.push(Layer {
                inputs,
                outputs,
                activation: if i == last {
                    Activation::Identity
                } else {
                    Activation::Elu
                },
                weight,
                bias,
            });
        }
        Ok(Network {
            name: name.into(),
            layers,
        })
    }
}

#[derive(Debug, Clone, Copy)]
pub struct FitOptions {
    pub max_epochs: usize,
    pub batch: usize,
    pub lr: f64,
    /// Stop after this many epochs without a better held-out loss.
    pub patience: usize,
    /// The learning rate halves every `lr_halving` epochs.
    pub lr_halving: usize,
    pub seed: u64,
    /// An epoch is this many samples drawn afresh from the shuffled training set (consecutive
    /// ticks are nearly the same sample); 0 means all of them.
    pub samples_per_epoch: usize,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// No epoch starts after this (a run's deadline); the first always runs.
    pub stop_at: Option<Instant>,
    /// The net starts trained (a fit trained on from other parameters): its held-out loss
    /// before the first epoch is scored too, and it is kept if no epoch beats it.
    pub keep_start: bool,
}

impl FitOptions {
    /// The `full` preset's fit of a fresh net (batch 512, AdamW lr 1e-3, 150 000 samples an
    /// epoch, patience 3, the rate halving every half of the epochs), for the experiments.
    pub fn fresh(max_epochs: usize, seed: u64) -> FitOptions {
        FitOptions {
            max_epochs,
            batch: 512,
            lr: 1e-3,
            patience: 3,
            lr_halving: (max_epochs / 2).max(2),
            seed,
            samples_per_epoch: 150_000,
            weight_decay: 0.0,
            stop_at: None,
            keep_start: false,
        }
    }
}

/// What one fit did.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Curve {
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::vec")]
    pub train: Vec<f64>,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::vec")]
    pub val: Vec<f64>,
    pub best_epoch: usize,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub best_val: f64,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::vec")]
    pub epoch_s: Vec<f64>,
    pub samples: usize,
    pub val_samples: usize,
    /// The fit ended at `FitOptions::stop_at`, before its epochs or its patience ran out.
    #[serde(default)]
    pub stopped_at_deadline: bool,
    /// With `FitOptions::keep_start`: the held-out loss of the parameters it started from
    /// (`best_epoch` 0 if no epoch beat it, and those parameters are the fit's).
    #[serde(default)]
    pub start_val: Option<f64>,
}

fn snapshot(vars: &VarMap) -> Result<Vec<(String, Tensor)>> {
    let data = vars
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
    let mut out: Vec<(String, Tensor)> = data
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
        .collect::<candle_core::Result<_>>()?;
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

fn restore(vars: &VarMap, snap: &[(String, Tensor)]) -> Result<()> {
    let data = vars
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
    for (k, t) in snap {
        let v: &Var = data.get(k).with_context(|| format!("variable {k}"))?;
        v.set(t)?;
    }
    Ok(())
}

/// Minimises `loss(indices)` over `train` samples in shuffled batches, scores `val` after
/// each epoch, keeps the best parameters (restored at the end) and checkpoints them to
/// `checkpoint`. `loss` gets the sample indices of one batch.
pub fn fit(
    label: &str,
    vars: &VarMap,
    train: usize,
    val: usize,
    opts: &FitOptions,
    checkpoint: Option<&Path>,
    mut loss: impl FnMut(&[usize], bool) -> candle_core::Result<Tensor>,
) -> Result<Curve> {
    let mut opt = candle_nn::AdamW::new(
        vars.all_vars(),
        candle_nn::ParamsAdamW {
            lr: opts.lr,
            weight_decay: opts.weight_decay,
            ..Default::default()
        },
    )?;
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(opts.seed);
    let mut order: Vec<usize> = (0..train).collect();
    let mut curve = Curve {
        best_val: f64::INFINITY,
        samples: train,
        val_samples: val,
        ..Curve::default()
    };
    let mut best = snapshot(vars)?;
    let per_epoch = if opts.samples_per_epoch == 0 {
        train
    } else {
        opts.samples_per_epoch.min(train)
    };
    let batches = per_epoch.div_ceil(opts.batch.max(1));
    let val_idx: Vec<usize> = (0..val).collect();
    let held_out =
        |loss: &mut dyn FnMut(&[usize], bool) -> candle_core::Result<Tensor>| -> Result<Option<f64>> {
            let (mut vs, mut vn) = (0.0, 0usize);
            for b in val_idx.chunks(opts.batch.max(1) * 4) {
                vs += loss(b, true)?.to_scalar::<f32>()? as f64 * b.len() as f64;
                vn += b.len();
            }
            Ok((vn > 0).then(|| vs / vn as f64))
        };
    if opts.keep_start {
        if let Some(v) = held_out(&mut loss)? {
            curve.start_val = Some(v);
            curve.best_val = v;
            eprintln!("{label}: the start's held-out loss {v:.5}");
        }
    }
    let mut since_best = 0;
    for epoch in 0..opts.max_epochs {
        let start = Instant::now();
        opt.set_learning_rate(opts.lr * 0.5f64.powf(epoch as f64 / opts.lr_halving.max(1) as f64));
        for i in (1..order.len()).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        let bar = ProgressBar::new(batches as u64).with_style(
            ProgressStyle::with_template("{prefix:>14} {bar:30} {pos}/{len} {msg} [{elapsed}<{eta}]")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix(format!("{label} {}", epoch + 1));
        let (mut sum, mut n) = (0.0, 0usize);
        for b in order[..per_epoch].chunks(opts.batch.max(1)) {
            let l = loss(b, false)?;
            opt.backward_step(&l)?;
            sum += l.to_scalar::<f32>()? as f64 * b.len() as f64;
            n += b.len();
            bar.inc(1);
            if n % (opts.batch * 50) < opts.batch {
                bar.set_message(format!("loss {:.4}", sum / n as f64));
            }
        }
        bar.finish_and_clear();
        let train_loss = sum / n.max(1) as f64;
        let val_loss = held_out(&mut loss)?.unwrap_or(train_loss);
        curve.train.push(train_loss);
        curve.val.push(val_loss);
        curve.epoch_s.push(start.elapsed().as_secs_f64());
        if val_loss < curve.best_val {
            curve.best_val = val_loss;
            curve.best_epoch = epoch + 1;
            best = snapshot(vars)?;
            if let Some(p) = checkpoint {
                vars.save(p)
                    .with_context(|| format!("checkpoint {}", p.display()))?;
            }
            since_best = 0;
        } else {
            since_best += 1;
        }
        eprintln!(
            "{label}: epoch {} train {train_loss:.5} held-out {val_loss:.5} ({:.1} s)",
            epoch + 1,
            start.elapsed().as_secs_f64()
        );
        if since_best >= opts.patience {
            break;
        }
        if epoch + 1 < opts.max_epochs && opts.stop_at.is_some_and(|t| Instant::now() >= t) {
            eprintln!("{label}: stopped at the deadline after {} epochs", epoch + 1);
            curve.stopped_at_deadline = true;
            break;
        }
    }
    restore(vars, &best)?;
    Ok(curve)
}

/// `x · Wᵀ + b` for an input that takes no gradient (a batch of data). candle's matmul
/// backward computes the input's gradient too, `grad · W`: for the policy's and the
/// estimator's 2190-wide first layer a third of the backward pass, thrown away.
fn first_layer_of_data(l: &Linear, x: &Tensor) -> candle_core::Result<Tensor> {
    let y = l.weight().apply_op1(DataTimesWeightT { x: x.clone() })?;
    match l.bias() {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// The op on `W` (out × in): forward `x · Wᵀ`, backward `gradᵀ · x` only.
struct DataTimesWeightT {
    x: Tensor,
}

impl CustomOp1 for DataTimesWeightT {
    fn name(&self) -> &'static str {
        "data-times-weight-t"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(w) = s else {
            candle_core::bail!("data-times-weight-t: f32 weights only")
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("data-times-weight-t: contiguous weights only")
        };
        let w = Tensor::from_slice(&w[a..b], l.shape(), &Device::Cpu)?;
        let y = self.x.matmul(&w.t()?)?;
        let shape = y.shape().clone();
        Ok((CpuStorage::F32(y.flatten_all()?.to_vec1()?), shape))
    }

    fn bwd(&self, _w: &Tensor, _y: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.t()?.matmul(&self.x)?))
    }
}

/// Keeps freed memory in the process instead of handing it back to the kernel. Every candle
/// op allocates its output, and glibc maps each large one afresh (and trims the heap after
/// it), so the same pages fault in again on every batch: measured (`examples/fit_speed.rs`),
/// about 12 000 page faults a policy batch and nearly a third of its time. Call it once at
/// start-up.
pub fn retain_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before any worker thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}

/// A fresh network with its variables.
pub fn new_net(sizes: &[usize]) -> Result<(VarMap, Mlp)> {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let net = Mlp::new(vb, sizes)?;
    Ok((vars, net))
}

/// An exported network (its output folded into raw units, as [`Mlp::export`] writes it) with
/// each output `k` first multiplied by `rescale[k]`, then put back into the standardised units
/// of target statistics `mean`, `std`: the net to train on from. An output with `std` 0 (one
/// the fit gives no loss) gets zero weights and bias.
pub fn unfold(net: &Network, mean: &[f32], std: &[f32], rescale: &[f32]) -> Result<Network> {
    let k = net.outputs();
    anyhow::ensure!(
        mean.len() == k && std.len() == k && rescale.len() == k,
        "network {}: {k} outputs, statistics for {}, {} and {}",
        net.name,
        mean.len(),
        std.len(),
        rescale.len()
    );
    let mut out = net.clone();
    if let Some(l) = out.layers.last_mut() {
        for o in 0..l.outputs {
            let (m, s, r) = (mean[o], std[o], rescale[o]);
            let row = &mut l.weight[o * l.inputs..(o + 1) * l.inputs];
            if s > 0.0 {
                row.iter_mut().for_each(|v| *v = *v * r / s);
                l.bias[o] = (l.bias[o] * r - m) / s;
            } else {
                row.fill(0.0);
                l.bias[o] = 0.0;
            }
        }
    }
    Ok(out)
}

/// A stored network as a candle module computing the same function (ELU hidden layers, an
/// identity output, as every net of this crate is trained).
pub fn from_network(net: &Network) -> Result<(VarMap, Mlp)> {
    let last = net.layers.len().saturating_sub(1);
    for (i, l) in net.layers.iter().enumerate() {
        let want = if i == last {
            Activation::Identity
        } else {
            Activation::Elu
        };
        anyhow::ensure!(
            l.activation == want,
            "network {} layer {i}: activation {:?}, this crate's nets have {want:?}",
            net.name,
            l.activation
        );
    }
    anyhow::ensure!(!net.layers.is_empty(), "network {} has no layers", net.name);
    let (vars, mlp) = new_net(&net.spec().sizes)?;
    {
        let data = vars
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
        for (i, l) in net.layers.iter().enumerate() {
            let var = |n: &str| {
                data.get(&format!("{i}.{n}"))
                    .with_context(|| format!("{} layer {i} {n}", net.name))
            };
            var("weight")?.set(&tensor(l.weight.clone(), l.outputs, l.inputs)?)?;
            var("bias")?.set(&Tensor::from_vec(l.bias.clone(), l.outputs, &Device::Cpu)?)?;
        }
    }
    Ok((vars, mlp))
}

/// A `[rows, cols]` tensor from a flat buffer.
pub fn tensor(data: Vec<f32>, rows: usize, cols: usize) -> candle_core::Result<Tensor> {
    Tensor::from_vec(data, (rows, cols), &Device::Cpu)
}

/// Predictions of `net` for `rows` inputs of `x` (flat, `cols` wide), in batches.
pub fn predict(net: &Mlp, x: &[f32], cols: usize) -> Result<Vec<f32>> {
    let rows = x.len() / cols;
    let mut out = Vec::new();
    for start in (0..rows).step_by(4096) {
        let end = (start + 4096).min(rows);
        let t = tensor(x[start * cols..end * cols].to_vec(), end - start, cols)?;
        out.extend(net.forward(&t)?.flatten_all()?.to_vec1::<f32>()?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn export_matches_candle_and_folds_the_output_scale() {
        let (_vars, net) = new_net(&[5, 8, 3]).unwrap();
        let x: Vec<f32> = (0..5).map(|i| i as f32 * 0.3 - 0.6).collect();
        let y = predict(&net, &x, 5).unwrap();
        let n = net.export("value", &[2.0, 1.0, 0.5], &[1.0, 0.0, -1.0]).unwrap();
        let r = n.forward_reference(&x);
        for i in 0..3 {
            let want = [y[0] * 2.0 + 1.0, y[1], y[2] * 0.5 - 1.0][i];
            assert!((r[i] - want).abs() < 1e-5, "{i}: {} vs {want}", r[i]);
        }
        assert_eq!(n.spec().sizes, vec![5, 8, 3]);
    }

    #[test]
    fn a_stored_network_back_in_candle_computes_the_same_function() {
        let (_vars, net) = new_net(&[5, 8, 3]).unwrap();
        let stored = net
            .export("dynamics", &[2.0, 1.0, 0.5], &[1.0, 0.0, -1.0])
            .unwrap();
        let (_v, back) = from_network(&stored).unwrap();
        let x: Vec<f32> = (0..5).map(|i| 0.7 - i as f32 * 0.4).collect();
        let (want, got) = (stored.forward_reference(&x), predict(&back, &x, 5).unwrap());
        for i in 0..3 {
            assert!((want[i] - got[i]).abs() < 1e-5, "{i}: {} vs {}", got[i], want[i]);
        }
        let mut tanh = stored.clone();
        tanh.layers[0].activation = Activation::Tanh;
        let e = from_network(&tanh)
            .err()
            .expect("a tanh layer is refused")
            .to_string();
        assert!(e.contains("layer 0") && e.contains("Tanh"), "{e}");
    }

    #[test]
    fn the_first_layer_of_data_has_the_plain_layers_gradients() {
        let (vars, net) = new_net(&[7, 5, 3]).unwrap();
        let x: Vec<f32> = (0..4 * 7).map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0).collect();
        let x = tensor(x, 4, 7).unwrap();
        let loss = |h: Tensor| {
            net.layers[1]
                .forward(&h.elu(1.0).unwrap())
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let fast = loss(first_layer_of_data(&net.layers[0], &x).unwrap());
        let plain = loss(net.layers[0].forward(&x).unwrap());
        assert!((fast.to_scalar::<f32>().unwrap() - plain.to_scalar::<f32>().unwrap()).abs() < 1e-5);
        let (gf, gp) = (fast.backward().unwrap(), plain.backward().unwrap());
        let vars = vars.all_vars();
        assert_eq!(vars.len(), 4);
        for v in &vars {
            let (a, b) = (gf.get(v).unwrap(), gp.get(v).unwrap());
            let d = (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-5, "{:?}: {d}", v.shape());
        }
        // An input that carries a gradient (a rolled-out prediction) still gets it.
        let xv = Var::from_tensor(&x).unwrap();
        let g = net
            .forward(xv.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(xv.as_tensor()).is_some());
    }

    #[test]
    fn fit_learns_a_line_and_keeps_the_best_epoch() {
        let (vars, net) = new_net(&[1, 16, 1]).unwrap();
        let xs: Vec<f32> = (0..256).map(|i| i as f32 / 128.0 - 1.0).collect();
        // candle initialises from an unseeded RNG: enough epochs that every start gets there.
        let opts = FitOptions {
            max_epochs: 200,
            batch: 32,
            lr: 1e-2,
            patience: 200,
            lr_halving: 100,
            seed: 1,
            samples_per_epoch: 0,
            weight_decay: 0.0,
            stop_at: None,
            keep_start: false,
        };
        // Every 8th point is held out.
        let (held, fitted): (Vec<f32>, Vec<f32>) = {
            type Indexed = Vec<(usize, f32)>;
            let (h, f): (Indexed, Indexed) = xs.iter().copied().enumerate().partition(|(i, _)| i % 8 == 0);
            (
                h.into_iter().map(|p| p.1).collect(),
                f.into_iter().map(|p| p.1).collect(),
            )
        };
        let curve = fit(
            "line",
            &vars,
            fitted.len(),
            held.len(),
            &opts,
            None,
            |idx, val| {
                let src = if val { &held } else { &fitted };
                let x: Vec<f32> = idx.iter().map(|&i| src[i]).collect();
                let y: Vec<f32> = x.iter().map(|v| 3.0 * v - 0.5).collect();
                let n = x.len();
                let p = net.forward(&tensor(x, n, 1)?)?;
                (p - tensor(y, n, 1)?)?.sqr()?.mean_all()
            },
        )
        .unwrap();
        assert!(curve.best_val < 1e-2, "{curve:?}");
        assert!(curve.val[0] > curve.best_val);
        assert!(!curve.stopped_at_deadline);
        assert_eq!(curve.start_val, None);

        // Trained on with `keep_start`, epochs that only make the held-out loss worse (their
        // training targets are another line) leave the net as it started.
        let score = |x: &[f32]| -> f64 {
            let n = x.len();
            let y: Vec<f32> = x.iter().map(|v| 3.0 * v - 0.5).collect();
            let p = net.forward(&tensor(x.to_vec(), n, 1).unwrap()).unwrap();
            (p - tensor(y, n, 1).unwrap())
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let before = score(&held);
        let on = FitOptions {
            max_epochs: 3,
            keep_start: true,
            ..opts
        };
        let curve = fit(
            "line on",
            &vars,
            fitted.len(),
            held.len(),
            &on,
            None,
            |idx, val| {
                let src = if val { &held } else { &fitted };
                let x: Vec<f32> = idx.iter().map(|&i| src[i]).collect();
                let y: Vec<f32> = x
                    .iter()
                    .map(|v| if val { 3.0 * v - 0.5 } else { 5.0 - 3.0 * v })
                    .collect();
                let n = x.len();
                let p = net.forward(&tensor(x, n, 1)?)?;
                (p - tensor(y, n, 1)?)?.sqr()?.mean_all()
            },
        )
        .unwrap();
        assert_eq!(curve.best_epoch, 0, "{curve:?}");
        let start = curve.start_val.unwrap();
        assert!(
            (start - before).abs() < 1e-6 && curve.val.iter().all(|v| *v > start),
            "{curve:?}"
        );
        assert_eq!(score(&held), before);

        // Past its deadline a fit runs one epoch and says why it stopped.
        let late = FitOptions {
            stop_at: Some(Instant::now()),
            ..opts
        };
        let curve = fit("late", &vars, 8, 0, &late, None, |idx, _| {
            let x: Vec<f32> = idx.iter().map(|&i| i as f32).collect();
            let n = x.len();
            net.forward(&tensor(x, n, 1)?)?.sqr()?.mean_all()
        })
        .unwrap();
        assert_eq!(curve.train.len(), 1);
        assert!(curve.stopped_at_deadline);
    }
}
