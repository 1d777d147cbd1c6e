//! Does the estimator track the body's velocity better in the clone's own closed loop after
//! training on from the committed one on the states that clone walks in (the adaptation
//! module trained on the deployed policy's rollouts, as RMA's second phase does)?
//!
//! The weights' clone drives alone (β = 0; the expert only labels, and the estimator needs no
//! labels) in `EPISODES` episodes of 10 s, half of them steady (nominal robot, one gait and
//! speed), the rest randomised as DAgger's; 10 % held out by episode. The committed estimator
//! trains on from where it is for `EPOCHS` epochs; the held-out error before and after, and a
//! weights directory `OUT/weights` with the new estimator in place of the old (everything else
//! the same), for `estimate_bias` and `gaitd-train closed-loop`.
//!
//! `cargo run --release -p gaitd-train --example estimator_on_policy -- WEIGHTS OUT EPISODES EPOCHS [LR]`

use std::path::Path;

use anyhow::Context;
use gaitd_mlp::Kernel;
use gaitd_planner::Estimator;
use gaitd_train::dagger;
use gaitd_train::mlp::FitOptions;
use gaitd_train::roles::{self, Corpus, EstimatorNet};

fn main() -> anyhow::Result<()> {
    gaitd_train::mlp::retain_freed_memory();
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 5 {
        anyhow::bail!("usage: estimator_on_policy WEIGHTS OUT EPISODES EPOCHS [LR]");
    }
    let (weights, out) = (Path::new(&a[1]), Path::new(&a[2]));
    let episodes: usize = a[3].parse().context("EPISODES")?;
    let epochs: usize = a[4].parse().context("EPOCHS")?;
    let lr: f64 = a
        .get(5)
        .map(|s| s.parse())
        .transpose()
        .context("LR")?
        .unwrap_or(2e-4);
    let d = gaitd_weights::load(weights).map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
    let data = out.join("data");
    if !data.exists() {
        let t = std::time::Instant::now();
        dagger::collect_clone(&data, &d, episodes, 0.0, 4242, true)?;
        eprintln!("collected in {:.1} s", t.elapsed().as_secs_f64());
    }
    let eps = gaitd_train::dataset::load(&data, 1)?;
    let falls = eps.iter().filter(|e| e.fell).count();
    let ticks: usize = eps.iter().map(|e| e.len()).sum();
    let (train, val) = gaitd_train::targets::split(eps.len(), 0.1, 7);
    let norm = &d.manifest.normalisation;
    let mut c = Corpus::with_stats(
        eps,
        train,
        val,
        std::array::from_fn(|j| norm.obs_mean[j]),
        std::array::from_fn(|j| norm.obs_std[j]),
    );
    let fill = |net: &gaitd_weights::Network, c: &mut Corpus| -> anyhow::Result<()> {
        let est = Estimator::new(net, norm, Kernel::best())?;
        gaitd_train::frames::fill_episode_estimates(&est, &mut c.episodes);
        c.renormalise();
        Ok(())
    };
    fill(&d.estimator, &mut c)?;
    let (r2_0, rms_0) = roles::estimate_error(&c);
    let stats = gaitd_train::targets::moments(
        c.train
            .iter()
            .flat_map(|&e| c.episodes[e].vel_body.iter().copied()),
        1e-9,
    );
    let mut est = EstimatorNet::from_exported(&d.estimator, stats)?;
    let opts = FitOptions {
        lr,
        patience: epochs,
        lr_halving: epochs.max(2),
        ..FitOptions::fresh(epochs, 99)
    };
    let (net, _) = roles::train_estimator(&c, &mut est, &opts, 0.0, None)?;
    fill(&net, &mut c)?;
    let (r2_1, rms_1) = roles::estimate_error(&c);
    println!(
        "clone-driven episodes {} ({} held out), {ticks} ticks, {falls} falls; lr {lr}, {epochs} epochs",
        c.episodes.len(),
        c.val.len()
    );
    println!(
        "| estimator | R² vx | R² vy | R² vz | RMS vx | RMS vy | RMS vz |\n|---|---|---|---|---|---|---|"
    );
    for (name, r2, rms) in [("committed", &r2_0, &rms_0), ("trained on", &r2_1, &rms_1)] {
        println!(
            "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            r2[0], r2[1], r2[2], rms[0], rms[1], rms[2]
        );
    }
    let nets = [&d.policy, &d.dynamics, &d.reward, &d.value, &net];
    let mut ordered = Vec::new();
    for role in gaitd_weights::Role::ALL {
        ordered.push(*nets.iter().find(|n| n.name == role.name()).context("role")?);
    }
    gaitd_weights::write(&out.join("weights"), &d.manifest, &ordered)?;
    println!("weights: {}", out.join("weights").display());
    Ok(())
}
