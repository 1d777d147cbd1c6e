//! Does the estimator generalise better with regularisation? Fresh estimators fitted on a
//! finished run's whole aggregate (expert and DAgger episodes, the run's own split by
//! episode), as the run's last round trains it (AdamW, 150 000 samples an epoch, batch 512),
//! with and without AdamW weight decay and Gaussian input noise on the physical slots.
//! Reports the held-out R² and RMS error (m/s) of vx, vy, vz over all held-out episodes and
//! the train and held-out losses. Results: `results/experiments/estimator-regularisation/`.
//!
//! `cargo run --release -p gaitd-train --example estimator_regularisation -- RUN [EPOCHS]`

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use gaitd_train::dataset;
use gaitd_train::mlp::FitOptions;
use gaitd_train::roles::{self, Corpus};
use gaitd_train::targets;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(run) = args.next() else {
        anyhow::bail!("usage: estimator_regularisation RUN [EPOCHS]");
    };
    let epochs: usize = args.next().map(|e| e.parse()).transpose()?.unwrap_or(12);
    let run = Path::new(&run);
    let metrics: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("report/metrics.json")).context("RUN/report/metrics.json")?,
    )?;
    let preset = &metrics["preset"];
    let (Some(seed), Some(holdout)) = (preset["seed"].as_u64(), preset["holdout"].as_f64()) else {
        anyhow::bail!("report/metrics.json has no preset seed and holdout");
    };
    let (mut episodes, mut train, mut val) = (Vec::new(), Vec::new(), Vec::new());
    for r in 0.. {
        let dir = if r == 0 {
            run.join("data/expert")
        } else {
            run.join(format!("data/dagger-{r}"))
        };
        if !dir.exists() {
            break;
        }
        let eps = dataset::load(&dir, r)?;
        let (tr, va) = targets::split(eps.len(), holdout, targets::split_seed(seed, r));
        train.extend(tr.into_iter().map(|i| episodes.len() + i));
        val.extend(va.into_iter().map(|i| episodes.len() + i));
        episodes.extend(eps);
    }
    let corpus = Corpus::new(episodes, train, val);
    println!("{}, {epochs} epochs at most\n", gaitd_train::report::cpu());
    println!("| variant | epochs (best) | train loss | held-out loss | R² vx | R² vy | R² vz | RMS vx (m/s) | RMS vy | RMS vz | s |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let variants: [(&str, f64, f32); 5] = [
        ("as the recipe (no regularisation)", 0.0, 0.0),
        ("weight decay 0.1", 0.1, 0.0),
        ("input noise 0.3", 0.0, 0.3),
        ("input noise 1.0", 0.0, 1.0),
        ("weight decay 0.1, input noise 0.3", 0.1, 0.3),
    ];
    let only: Option<Vec<usize>> = std::env::var("VARIANTS")
        .ok()
        .map(|v| v.split(',').map(|i| i.trim().parse()).collect())
        .transpose()?;
    for (i, (name, decay, noise)) in variants.into_iter().enumerate() {
        if only.as_ref().is_some_and(|o| !o.contains(&i)) {
            continue;
        }
        let start = Instant::now();
        let mut est = roles::EstimatorNet::new(&gaitd_weights::PAPER_HIDDEN)?;
        let opts = FitOptions {
            weight_decay: decay,
            ..FitOptions::fresh(epochs, seed + 50)
        };
        let (_, m) = roles::train_estimator(&corpus, &mut est, &opts, noise, None)?;
        let c = &m.curve;
        let b = c.best_epoch.max(1) - 1;
        println!(
            "| {name} | {} ({}) | {:.4} | {:.4} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} |",
            c.train.len(),
            c.best_epoch,
            c.train[b],
            c.val[b],
            m.r2[0],
            m.r2[1],
            m.r2[2],
            m.rmse[0],
            m.rmse[1],
            m.rmse[2],
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
