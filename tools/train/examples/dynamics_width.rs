//! Is the planner's dynamics model short of width? WEIGHTS' dynamics net widened to each
//! HIDDEN without changing its function (the new units' incoming weights random, their
//! outgoing weights zero), then trained on, as `refit --models-from WEIGHTS` trains it on, on
//! a finished run's data framed by WEIGHTS' estimator and normalisation (`--policy-of
//! WEIGHTS`; the run's own split by episode): the recipe's loss (one step plus the open loop
//! over the run's horizon), AdamW at LR, the rate halving every HALVING epochs, 150 000
//! samples an epoch, batch 512, the start kept unless an epoch beats it. A HIDDEN equal to
//! the net's own sizes is the control. Reports the start's and the best held-out loss and
//! the best net's held-out open-loop error / zero-change error per slot group, the velocity
//! slot filled by the estimator as the planner fills it.
//! Results: `results/experiments/dynamics-width/`.
//!
//! `cargo run --release -p gaitd-train --example dynamics_width -- RUN WEIGHTS EPOCHS LR HALVING 512x256`

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use gaitd_mlp::Kernel;
use gaitd_planner::Estimator;
use gaitd_train::mlp::FitOptions;
use gaitd_train::roles::ModelStart;
use gaitd_train::{pipeline, roles};
use gaitd_weights::Network;
use rand_core::{RngCore, SeedableRng};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run, weights, epochs, lr, halving, widths @ ..] = args.as_slice() else {
        bail!("usage: dynamics_width RUN WEIGHTS EPOCHS LR HALVING HIDDEN... (HIDDEN like 512x256)");
    };
    let epochs: usize = epochs.parse().context("EPOCHS")?;
    let lr: f64 = lr.parse().context("LR")?;
    let halving: usize = halving.parse().context("HALVING")?;
    let widths: Vec<Vec<usize>> = widths
        .iter()
        .map(|w| {
            w.split('x')
                .map(|n| n.parse::<usize>().with_context(|| format!("hidden sizes {w:?}")))
                .collect()
        })
        .collect::<Result<_>>()?;
    if widths.is_empty() || widths.iter().any(|w| w.is_empty() || w.contains(&0)) {
        bail!("give at least one HIDDEN, each like 256x128 with no zero size");
    }
    let (old, w, corpus) = pipeline::framed_corpus(Path::new(run), Some(Path::new(weights)))?;
    let estimator = Estimator::new(&w.estimator, &w.manifest.normalisation, Kernel::best())?;
    let horizon = old.preset.horizon;
    println!(
        "{}; run {run}, {} episodes ({} held out), horizon {horizon}; from {weights}'s dynamics, {epochs} epochs at most, lr {lr}, halving every {halving}\n",
        gaitd_train::report::cpu(),
        corpus.episodes.len(),
        corpus.val.len()
    );
    println!("{horizon}-step error / zero change (one step in brackets), all held-out rollout starts:\n");
    println!("| hidden | epochs (best) | held-out loss: start | best | its train loss | gravity | body rates | velocity slot | joint pos | joint vel | s |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for hidden in &widths {
        let t0 = Instant::now();
        let opts = FitOptions {
            lr,
            lr_halving: halving,
            patience: epochs,
            keep_start: true,
            ..FitOptions::fresh(epochs, old.preset.seed + 100)
        };
        let start = ModelStart::Exported {
            net: widen(&w.dynamics, hidden, old.preset.seed)?,
            rescale: vec![1.0; w.dynamics.outputs()],
        };
        let loss = roles::DynamicsLoss {
            horizon,
            weights: roles::dynamics_loss_weights(&Default::default())?,
        };
        let (_, m) = roles::train_dynamics(
            &corpus,
            hidden,
            &loss,
            &opts,
            None,
            Some(&estimator),
            Some(&start),
        )?;
        let c = &m.curve;
        println!(
            "| {hidden:?} | {} ({}) | {:.4} | {:.4} | {:.4} | {} | {:.0} |",
            c.val.len(),
            c.best_epoch,
            c.start_val.unwrap_or(f64::NAN),
            c.best_val,
            c.train
                .get(c.best_epoch.wrapping_sub(1))
                .copied()
                .unwrap_or(f64::NAN),
            gaitd_train::report::ratio_cells(&m.groups),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// `net` with its hidden layers grown to `hidden`, computing the same function: each new
/// unit's incoming weights uniform in ±1/√inputs (candle's own initialisation), its bias 0 and
/// its weights into the next layer 0.
fn widen(net: &Network, hidden: &[usize], seed: u64) -> Result<Network> {
    let have = net.spec().sizes;
    let inner = &have[1..have.len() - 1];
    if hidden.len() != inner.len() || hidden.iter().zip(inner).any(|(h, n)| h < n) {
        bail!("{hidden:?} does not widen the net's hidden sizes {inner:?}");
    }
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut uniform = |bound: f32| (rng.next_u32() as f32 / u32::MAX as f32 * 2.0 - 1.0) * bound;
    let mut out = net.clone();
    for (i, layer) in out.layers.iter_mut().enumerate() {
        let inputs = if i == 0 { layer.inputs } else { hidden[i - 1] };
        let outputs = hidden.get(i).copied().unwrap_or(layer.outputs);
        let bound = 1.0 / (inputs as f32).sqrt();
        let mut weight = Vec::with_capacity(outputs * inputs);
        for o in 0..outputs {
            for j in 0..inputs {
                weight.push(if o < layer.outputs && j < layer.inputs {
                    layer.weight[o * layer.inputs + j]
                } else if o < layer.outputs {
                    0.0
                } else {
                    uniform(bound)
                });
            }
        }
        layer.bias.resize(outputs, 0.0);
        (layer.inputs, layer.outputs, layer.weight) = (inputs, outputs, weight);
    }
    Ok(out)
}
