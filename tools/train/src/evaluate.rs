//! `gaitd-train evaluate`: a finished run's held-out episodes replayed tick by tick through the
//! planner crate (`Model::push_observation`, `Model::policy_action`: what `gaitd --mode policy`
//! runs), per data source. It separates "the policy got worse" from "the held-out set got
//! harder" (DAgger's states), and shows the estimator's bias by commanded speed, the clone's
//! speed error's likely cause.

use std::path::Path;

use anyhow::{bail, Result};
use gaitd_planner::{Model, PlannerConfig};
use gaitd_weights::obs::{slot, ACTION_DIM};
use gaitd_weights::Dreamer;
use rayon::prelude::*;
use serde::Serialize;

use crate::dataset::{self, Episode};
use crate::roles::PRE_FALL_DROP;

/// Commanded forward speed bins (m/s) of the estimator's bias table.
pub const SPEED_BINS: [(f32, f32); 4] = [(0.0, 0.75), (0.75, 1.25), (1.25, 1.75), (1.75, 2.5)];

#[derive(Debug, Clone, Serialize)]
pub struct SourceError {
    pub source: String,
    pub episodes: usize,
    pub ticks: usize,
    /// Σ squared action error / Σ action variance over the source's held-out ticks.
    pub relative_action_error: f64,
    /// Mean (estimate − truth) of vx per commanded-speed bin, and the ticks in it.
    pub vx_bias: Vec<f64>,
    pub bin_ticks: Vec<usize>,
}

#[derive(Default, Clone, Copy)]
struct Sums {
    se: [f64; ACTION_DIM],
    s1: [f64; ACTION_DIM],
    s2: [f64; ACTION_DIM],
    n: usize,
    bias: [f64; SPEED_BINS.len()],
    bin_n: [usize; SPEED_BINS.len()],
}

impl Sums {
    fn add(mut self, o: Sums) -> Sums {
        for j in 0..ACTION_DIM {
            self.se[j] += o.se[j];
            self.s1[j] += o.s1[j];
            self.s2[j] += o.s2[j];
        }
        for b in 0..SPEED_BINS.len() {
            self.bias[b] += o.bias[b];
            self.bin_n[b] += o.bin_n[b];
        }
        self.n += o.n;
        self
    }
}

/// One episode through a fresh workspace, as the daemon sees it from its first tick.
fn replay(model: &Model, e: &Episode) -> Sums {
    let mut ws = model.workspace();
    let mut s = Sums::default();
    let scored = if e.unlabelled {
        0
    } else if e.fell {
        e.len().saturating_sub(PRE_FALL_DROP)
    } else {
        e.len()
    };
    for t in 0..e.len() {
        let mut f = e.frames[t];
        model.push_observation(&mut ws, &mut f);
        let a = model.policy_action(&mut ws);
        if t >= scored {
            continue;
        }
        for (j, (&aj, &yj)) in a.iter().zip(&e.label[t]).enumerate() {
            let y = yj as f64;
            s.se[j] += (aj as f64 - y).powi(2);
            s.s1[j] += y;
            s.s2[j] += y * y;
        }
        s.n += 1;
        let cmd = e.command[t][0];
        if let Some(b) = SPEED_BINS.iter().position(|&(lo, hi)| cmd >= lo && cmd < hi) {
            s.bias[b] += (f[slot::BASE_LIN_VEL.start] - e.vel_body[t][0]) as f64;
            s.bin_n[b] += 1;
        }
    }
    s
}

/// The held-out episodes of each source of the run in `run` (its `data/` and the preset's
/// seed and hold-out share from `report/metrics.json`) through the weights in `weights`. The
/// run is checked before the weights are read, so a wrong directory says so.
pub fn by_source(run: &Path, weights: &Path) -> Result<Vec<SourceError>> {
    let metrics = crate::pipeline::load_metrics(run)?;
    let (seed, holdout) = (metrics.preset.seed, metrics.preset.holdout);
    let weights: Dreamer =
        gaitd_weights::load(weights).map_err(|e| anyhow::anyhow!("weights {}: {e}", weights.display()))?;
    let model = Model::new(&weights, PlannerConfig::realtime())?;
    let mut out = Vec::new();
    let mut all = Sums::default();
    // The run's sources in its order (the index seeds each one's split), as its report lists
    // them; a source without labels (model data) has no action to score.
    let sources: Vec<&str> = metrics.data.iter().map(|d| d.source.as_str()).collect();
    if sources.first() != Some(&"expert") {
        bail!("report/metrics.json lists no expert data first");
    }
    for (r, name) in sources.into_iter().enumerate() {
        let dir = run.join("data").join(name);
        if !gaitd_expert::collect::read_manifest(&dir)
            .map_err(anyhow::Error::msg)?
            .labelled
        {
            continue;
        }
        let episodes = dataset::load(&dir, r)?;
        let (_, val) = crate::targets::split(episodes.len(), holdout, crate::targets::split_seed(seed, r));
        let s = val
            .par_iter()
            .map(|&i| replay(&model, &episodes[i]))
            .reduce(Sums::default, Sums::add);
        all = all.add(s);
        out.push(row(name.to_string(), val.len(), &s));
    }
    let n: usize = out.iter().map(|r| r.episodes).sum();
    out.push(row("all".into(), n, &all));
    Ok(out)
}

fn row(source: String, episodes: usize, s: &Sums) -> SourceError {
    let nf = s.n.max(1) as f64;
    let var: f64 = (0..ACTION_DIM)
        .map(|j| s.s2[j] / nf - (s.s1[j] / nf).powi(2))
        .sum();
    SourceError {
        source,
        episodes,
        ticks: s.n,
        relative_action_error: s.se.iter().sum::<f64>() / nf / var.max(1e-12),
        vx_bias: (0..SPEED_BINS.len())
            .map(|b| s.bias[b] / s.bin_n[b].max(1) as f64)
            .collect(),
        bin_ticks: s.bin_n.to_vec(),
    }
}

pub fn markdown(rows: &[SourceError], weights: &Path, run: &Path) -> String {
    let mut md = format!(
        "# Held-out episodes through the daemon's path, per source\n\nWeights `{}`, run `{}`: every held-out episode replayed from its first tick through `Model::push_observation` and `Model::policy_action`; the last {PRE_FALL_DROP} ticks before a fall are not scored (as in training).\n\n| source | episodes | ticks | action error / variance |",
        weights.display(),
        run.display()
    );
    for (lo, hi) in SPEED_BINS {
        md.push_str(&format!(" vx bias, cmd {lo}–{hi} |"));
    }
    md.push_str("\n|---|---|---|---|");
    md.push_str(&"---|".repeat(SPEED_BINS.len()));
    md.push('\n');
    for r in rows {
        md.push_str(&format!(
            "| {} | {} | {} | {:.4} |",
            r.source, r.episodes, r.ticks, r.relative_action_error
        ));
        for (b, n) in r.vx_bias.iter().zip(&r.bin_ticks) {
            if *n == 0 {
                md.push_str(" — |");
            } else {
                md.push_str(&format!(" {b:+.3} |"));
            }
        }
        md.push('\n');
    }
    md.push_str("\n`all` is the held-out set the training reported for its last round (the same ticks, the same error). vx bias: mean (estimate − truth) of the body's forward velocity, m/s.\n");
    md
}
