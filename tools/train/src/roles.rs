//! The five networks' training: the data each sees, its loss and its held-out metrics.
//!
//! - estimator: the 30-frame history without its own slot → body-frame linear velocity (truth);
//! - policy: the 30-frame history → the expert's action (behaviour cloning; DAgger adds data);
//! - dynamics: (n(o), a) → Δo of the physical slots, trained one step ahead and on open-loop
//!   rollouts of the planner's horizon with the grounded slots taken from the data, as the
//!   planner grounds them;
//! - reward: (n(o), a) → the four scaled terms;
//! - value: n(o) → the four scaled discounted returns.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use gaitd_weights::obs::{slot, ACTION_DIM, HISTORY, OBS_DIM};
use gaitd_weights::Network;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::Episode;
use crate::frames::history_into;
use crate::mlp::{fit, new_net, predict, tensor, Curve, FitOptions};
use crate::targets::Returns;

const IN: usize = OBS_DIM + ACTION_DIM;

/// The slots the dynamics model predicts; the planner grounds the rest.
pub const PHYSICAL: [(&str, Range<usize>); 5] = [
    ("projected_gravity", slot::PROJECTED_GRAVITY),
    ("base_ang_vel", slot::BASE_ANG_VEL),
    ("base_lin_vel", slot::BASE_LIN_VEL),
    ("joint_pos", slot::JOINT_POS),
    ("joint_vel", slot::JOINT_VEL),
];

pub fn physical_mask() -> [f32; OBS_DIM] {
    let mut m = [0.0; OBS_DIM];
    for (_, r) in PHYSICAL {
        m[r].fill(1.0);
    }
    m
}

/// The dynamics loss's weight per frame slot: `groups`' weight on each slot of the named
/// physical group, 1 on the other physical slots, 0 on the grounded ones. A name that is not
/// a physical group, or a weight that is not finite and > 0, is refused by name.
pub fn dynamics_loss_weights(groups: &BTreeMap<String, f32>) -> Result<[f32; OBS_DIM]> {
    let mut w = physical_mask();
    for (name, &g) in groups {
        let Some((_, r)) = PHYSICAL.iter().find(|(n, _)| n == name) else {
            let known: Vec<&str> = PHYSICAL.iter().map(|(n, _)| *n).collect();
            bail!(
                "{name:?} is not a physical slot group (they are {})",
                known.join(", ")
            );
        };
        if !(g.is_finite() && g > 0.0) {
            bail!("{name}'s weight must be finite and > 0, not {g}");
        }
        w[r.clone()].fill(g);
    }
    Ok(w)
}

/// The per-column std of training-input noise on a 30-frame history: `noise` on the slots of
/// `frame` that are 1, none (`None`) when `noise` is 0.
fn history_noise(frame: [f32; OBS_DIM], noise: f32) -> candle_core::Result<Option<Tensor>> {
    let w = HISTORY * OBS_DIM;
    (noise > 0.0)
        .then(|| tensor((0..w).map(|i| frame[i % OBS_DIM] * noise).collect(), 1, w))
        .transpose()
}

/// `x` plus Gaussian noise of the per-column std `std` (a 1 × cols row).
fn with_noise(x: &Tensor, std: &Tensor) -> candle_core::Result<Tensor> {
    x + x.randn_like(0.0, 1.0)?.broadcast_mul(std)?
}

/// Everything the trainers share: episodes, their normalised frames, the split.
pub struct Corpus {
    pub episodes: Vec<Episode>,
    pub norm: Vec<Vec<[f32; OBS_DIM]>>,
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    pub mean: [f32; OBS_DIM],
    pub std: [f32; OBS_DIM],
}

impl Corpus {
    pub fn new(episodes: Vec<Episode>, train: Vec<usize>, val: Vec<usize>) -> Corpus {
        let tr: Vec<&Episode> = train.iter().map(|&i| &episodes[i]).collect();
        let (mean, std) = crate::targets::obs_moments(&tr);
        Corpus::with_stats(episodes, train, val, mean, std)
    }

    /// The corpus normalised with given statistics (a finished run's, for `refit`).
    pub fn with_stats(
        episodes: Vec<Episode>,
        train: Vec<usize>,
        val: Vec<usize>,
        mean: [f32; OBS_DIM],
        std: [f32; OBS_DIM],
    ) -> Corpus {
        let norm = episodes
            .iter()
            .map(|e| {
                e.frames
                    .iter()
                    .map(|f| std::array::from_fn(|j| (f[j] - mean[j]) / std[j]))
                    .collect()
            })
            .collect();
        Corpus {
            episodes,
            norm,
            train,
            val,
            mean,
            std,
        }
    }

    /// Adds episodes (a DAgger round), normalised with the existing statistics so the
    /// policy's inputs keep their meaning; a share `holdout` of them is held out.
    pub fn extend(&mut self, new: Vec<Episode>, holdout: f64, seed: u64) {
        let base = self.episodes.len();
        let (tr, va) = crate::targets::split(new.len(), holdout, seed);
        self.train.extend(tr.into_iter().map(|i| base + i));
        self.val.extend(va.into_iter().map(|i| base + i));
        for e in new {
            let (mean, std) = (self.mean, self.std);
            self.norm.push(
                e.frames
                    .iter()
                    .map(|f| std::array::from_fn(|j| (f[j] - mean[j]) / std[j]))
                    .collect(),
            );
            self.episodes.push(e);
        }
    }

    /// Normalises every frame again with the existing statistics (after the estimates in the
    /// frames changed).
    pub fn renormalise(&mut self) {
        let (mean, std) = (self.mean, self.std);
        for (n, e) in self.norm.iter_mut().zip(&self.episodes) {
            for (nf, f) in n.iter_mut().zip(&e.frames) {
                *nf = std::array::from_fn(|j| (f[j] - mean[j]) / std[j]);
            }
        }
    }

    /// (episode, tick) samples of the given episodes: ticks `0..len − tail(e)`.
    fn samples(&self, eps: &[usize], tail: impl Fn(&Episode) -> usize) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for &e in eps {
            let ep = &self.episodes[e];
            let n = ep.len().saturating_sub(tail(ep));
            out.extend((0..n).map(|t| (e, t)));
        }
        out
    }
}

fn hidden_sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    let mut s = vec![input];
    s.extend_from_slice(hidden);
    s.push(output);
    s
}

/// R² of `pred` against `truth`, per column.
pub fn r2(pred: &[f32], truth: &[f32], cols: usize) -> Vec<f64> {
    let rows = truth.len() / cols;
    (0..cols)
        .map(|c| {
            let mean = (0..rows).map(|r| truth[r * cols + c] as f64).sum::<f64>() / rows.max(1) as f64;
            let (mut ss_res, mut ss_tot) = (0.0, 0.0);
            for r in 0..rows {
                let (p, t) = (pred[r * cols + c] as f64, truth[r * cols + c] as f64);
                ss_res += (p - t).powi(2);
                ss_tot += (t - mean).powi(2);
            }
            if ss_tot > 0.0 {
                1.0 - ss_res / ss_tot
            } else {
                0.0
            }
        })
        .collect()
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyMetrics {
    /// Held-out Σ_j MSE_j / Σ_j Var_j of the expert's actions.
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub relative_action_error: f64,
    pub curve: Curve,
}

/// (episode, tick) pairs.
type Samples<'a> = &'a [(usize, usize)];

/// Ticks dropped before a fall: the expert's labels there are of a robot already lost.
pub const PRE_FALL_DROP: usize = 66;

/// The policy's trainable state, kept across DAgger rounds (each round trains on from it).
pub struct PolicyNet {
    vars: candle_nn::VarMap,
    net: crate::mlp::Mlp,
}

impl PolicyNet {
    pub fn new(hidden: &[usize]) -> Result<PolicyNet> {
        let (vars, net) = new_net(&hidden_sizes(HISTORY * OBS_DIM, hidden, ACTION_DIM))?;
        Ok(PolicyNet { vars, net })
    }

    /// The parameters of a checkpoint written by `train_policy` (same shapes).
    pub fn load(&mut self, checkpoint: &Path) -> Result<()> {
        self.vars.load(checkpoint)?;
        Ok(())
    }
}

/// Trains (or trains on) the policy on every episode of the corpus.
/// `noise`: the input noise of the training batches (see `Preset::policy_input_noise`).
pub fn train_policy(
    c: &Corpus,
    p: &PolicyNet,
    opts: &FitOptions,
    noise: f32,
    ckpt: Option<&Path>,
) -> Result<(Network, PolicyMetrics)> {
    // An unlabelled episode (no expert's action to clone) gives no samples.
    let tail = |e: &Episode| match (e.unlabelled, e.fell) {
        (true, _) => e.len(),
        (false, true) => PRE_FALL_DROP,
        (false, false) => 0,
    };
    let tr = c.samples(&c.train, tail);
    let va = c.samples(&c.val, tail);
    let (vars, net) = (&p.vars, &p.net);
    let w = HISTORY * OBS_DIM;
    let batch = |s: &[(usize, usize)], idx: &[usize]| -> candle_core::Result<(Tensor, Tensor)> {
        let mut x = vec![0.0; idx.len() * w];
        let mut y = Vec::with_capacity(idx.len() * ACTION_DIM);
        for (r, &i) in idx.iter().enumerate() {
            let (e, t) = s[i];
            history_into(&c.norm[e], t, &mut x[r * w..(r + 1) * w]);
            y.extend_from_slice(&c.episodes[e].label[t]);
        }
        Ok((tensor(x, idx.len(), w)?, tensor(y, idx.len(), ACTION_DIM)?))
    };
    let noise_mask = history_noise(physical_mask(), noise)?;
    let curve = fit("policy", vars, tr.len(), va.len(), opts, ckpt, |idx, val| {
        let (mut x, y) = batch(if val { &va } else { &tr }, idx)?;
        if let (false, Some(n)) = (val, &noise_mask) {
            x = with_noise(&x, n)?;
        }
        (net.forward(&x)? - y)?.sqr()?.mean_all()
    })?;
    // Held-out relative error.
    let (mut se, mut n) = ([0f64; ACTION_DIM], 0usize);
    let (mut s1, mut s2) = ([0f64; ACTION_DIM], [0f64; ACTION_DIM]);
    let all: Vec<usize> = (0..va.len()).collect();
    let clip = gaitd_expert::action_space::ActionSpace::default().clip as f32;
    for chunk in all.chunks(2048) {
        let (x, y) = batch(&va, chunk)?;
        let mut p: Vec<f32> = net.forward(&x)?.flatten_all()?.to_vec1()?;
        let y: Vec<f32> = y.flatten_all()?.to_vec1()?;
        for row in p.chunks_mut(ACTION_DIM) {
            deployed_action(row, clip);
        }
        for r in 0..chunk.len() {
            for j in 0..ACTION_DIM {
                let (pv, yv) = (p[r * ACTION_DIM + j] as f64, y[r * ACTION_DIM + j] as f64);
                se[j] += (pv - yv).powi(2);
                s1[j] += yv;
                s2[j] += yv * yv;
            }
        }
        n += chunk.len();
    }
    let nf = n.max(1) as f64;
    let var: f64 = (0..ACTION_DIM).map(|j| s2[j] / nf - (s1[j] / nf).powi(2)).sum();
    let rel = se.iter().sum::<f64>() / nf / var.max(1e-12);
    let netw = net.export("policy", &[1.0; ACTION_DIM], &[0.0; ACTION_DIM])?;
    Ok((
        netw,
        PolicyMetrics {
            relative_action_error: rel,
            curve,
        },
    ))
}

/// The action the daemon sends for a policy output (`Model::policy_action`): clamped to the
/// action space's clip, all zero if any entry is not finite. The held-out error scores this,
/// so it is the error the daemon's path gives on the same ticks.
pub fn deployed_action(a: &mut [f32], clip: f32) {
    for v in a.iter_mut() {
        *v = v.clamp(-clip, clip);
    }
    if !a.iter().all(|v| v.is_finite()) {
        a.fill(0.0);
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DynamicsMetrics {
    pub horizon: usize,
    /// Per physical slot group: held-out RMS error in units of each slot's std, one step and
    /// `horizon` steps open loop, and the same for the zero-change predictor.
    pub groups: Vec<GroupError>,
    /// The same over the held-out episodes with the expert's labels only (the expert's and the
    /// rounds'), when other held-out episodes (model data) have none; empty otherwise.
    #[serde(default)]
    pub groups_labelled: Vec<GroupError>,
    pub curve: Curve,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GroupError {
    pub group: String,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub one_step: f64,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub one_step_zero_change: f64,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub multi_step: f64,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub multi_step_zero_change: f64,
}

impl GroupError {
    /// The open-loop and the one-step error over the zero-change predictor's.
    pub fn ratios(&self) -> (f64, f64) {
        (
            self.multi_step / self.multi_step_zero_change.max(1e-12),
            self.one_step / self.one_step_zero_change.max(1e-12),
        )
    }
}

/// The held-out group of the dynamics' own velocity prediction, beside `base_lin_vel` (what
/// the planner's rollouts carry) when the held-out rollouts run the estimator.
pub const DYNAMICS_OWN_VELOCITY: &str = "base_lin_vel_dynamics";

/// What the dynamics' loss sees: open-loop rollouts of `horizon` steps, each physical slot's
/// squared error weighted by `weights` ([`dynamics_loss_weights`]).
pub struct DynamicsLoss {
    pub horizon: usize,
    pub weights: [f32; OBS_DIM],
}

/// Trains the dynamics model. With `estimator`, the held-out rollouts fill each rolled-out
/// frame's velocity slot as the planner does (`rollout_velocity = "estimator"`): the
/// estimator on the data's frames up to the start and the rolled-out frames after it; the
/// `base_lin_vel` group then measures that, and [`DYNAMICS_OWN_VELOCITY`] the dynamics' own
/// prediction of the slot along the same rollouts (one step from the estimated slot it was
/// given, not its open loop).
pub fn train_dynamics(
    c: &Corpus,
    hidden: &[usize],
    loss: &DynamicsLoss,
    opts: &FitOptions,
    ckpt: Option<&Path>,
    estimator: Option<&gaitd_planner::Estimator>,
    init: Option<&ModelStart>,
) -> Result<(Network, DynamicsMetrics)> {
    let (h, loss_weights) = (loss.horizon.max(1), &loss.weights);
    let tr = c.samples(&c.train, |_| h);
    let va = c.samples(&c.val, |_| h);
    let mask = physical_mask();
    // Δ statistics of the physical slots (training episodes).
    let deltas = c.train.iter().flat_map(|&e| {
        let f = &c.episodes[e].frames;
        (0..f.len().saturating_sub(1))
            .map(move |t| std::array::from_fn::<f32, OBS_DIM, _>(|j| f[t + 1][j] - f[t][j]))
    });
    let (dmean, dstd) = crate::targets::moments(deltas, 1e-6);
    let dmean: [f32; OBS_DIM] = std::array::from_fn(|j| dmean[j] * mask[j]);
    let dstd: [f32; OBS_DIM] = std::array::from_fn(|j| if mask[j] > 0.0 { dstd[j] } else { 0.0 });
    let (vars, net) = start_net(
        "dynamics",
        &hidden_sizes(IN, hidden, OBS_DIM),
        init,
        (&dmean, &dstd),
    )?;
    let row = |v: &[f32]| tensor(v.to_vec(), 1, OBS_DIM);
    let (t_mean, t_std, t_mask) = (row(&c.mean)?, row(&c.std)?, row(&mask)?);
    let (t_dmean, t_dstd) = (row(&dmean)?, row(&dstd)?);
    let inv_mask = (1.0 - &t_mask)?;
    // The loss weights each physical slot's squared error (0 elsewhere) and divides by their
    // sum, so that all weights 1 is each physical slot's mean.
    let t_w = row(loss_weights)?;
    let weight_sum = loss_weights.iter().sum::<f32>() as f64;
    // One rollout step: the model's next frame with the known slots from the data.
    let step = |o: &Tensor, a: &Tensor, truth_next: &Tensor| -> candle_core::Result<(Tensor, Tensor)> {
        let x = Tensor::cat(&[o.broadcast_sub(&t_mean)?.broadcast_div(&t_std)?, a.clone()], 1)?;
        let d = net.forward(&x)?;
        let delta = d.broadcast_mul(&t_dstd)?.broadcast_add(&t_dmean)?;
        let next = ((o + delta)?.broadcast_mul(&t_mask)? + truth_next.broadcast_mul(&inv_mask)?)?;
        Ok((d, next))
    };
    let curve = fit("dynamics", &vars, tr.len(), va.len(), opts, ckpt, |idx, val| {
        let (os, acts) = gather(c, if val { &va } else { &tr }, idx, h)?;
        let b = idx.len() as f64;
        let mut o = os[0].clone();
        let mut loss = Tensor::zeros((), candle_core::DType::F32, &candle_core::Device::Cpu)?;
        for k in 0..h {
            let (d, next) = step(&o, &acts[k], &os[k + 1])?;
            if k == 0 {
                // One step, in units of each slot's Δ std.
                let safe = t_dstd.broadcast_add(&inv_mask)?;
                let target = (&os[1] - &os[0])?.broadcast_sub(&t_dmean)?.broadcast_div(&safe)?;
                let e = (d - target)?.sqr()?.broadcast_mul(&t_w)?.sum_all()?;
                loss = (loss + (e / (b * weight_sum))?)?;
            }
            let e = (&next - &os[k + 1])?
                .broadcast_div(&t_std)?
                .sqr()?
                .broadcast_mul(&t_w)?
                .sum_all()?;
            loss = (loss + (e / (b * weight_sum * h as f64))?)?;
            o = next;
        }
        Ok(loss)
    })?;
    let held_out = score_dynamics(c, h, estimator, |x| {
        net.forward(x)?.broadcast_mul(&t_dstd)?.broadcast_add(&t_dmean)
    })?;
    let groups_labelled = if held_out.starts[1] > 0 {
        held_out.labelled
    } else {
        Vec::new()
    };
    let groups = held_out.all;
    let netw = net.export("dynamics", &dstd, &dmean)?;
    Ok((
        netw,
        DynamicsMetrics {
            horizon: h,
            groups,
            groups_labelled,
            curve,
        },
    ))
}

/// A dynamics model's held-out open-loop errors per physical slot group, over all held-out
/// episodes and by kind (with the expert's labels; model data, the clone's without them).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeldOutDynamics {
    pub horizon: usize,
    pub all: Vec<GroupError>,
    pub labelled: Vec<GroupError>,
    pub model_data: Vec<GroupError>,
    /// Rollout starts scored: labelled episodes, model data.
    pub starts: [usize; 2],
}

/// Frames o_{t..=t+h} and actions a_{t..t+h} of the samples `idx` of `s`, raw units.
fn gather(
    c: &Corpus,
    s: &[(usize, usize)],
    idx: &[usize],
    h: usize,
) -> candle_core::Result<(Vec<Tensor>, Vec<Tensor>)> {
    let mut os = Vec::new();
    let mut acts = Vec::new();
    for k in 0..=h {
        let mut o = Vec::with_capacity(idx.len() * OBS_DIM);
        let mut a = Vec::with_capacity(idx.len() * ACTION_DIM);
        for &i in idx {
            let (e, t) = s[i];
            o.extend_from_slice(&c.episodes[e].frames[t + k]);
            a.extend_from_slice(&c.episodes[e].executed[t + k]);
        }
        os.push(tensor(o, idx.len(), OBS_DIM)?);
        acts.push(tensor(a, idx.len(), ACTION_DIM)?);
    }
    Ok((os, acts))
}

/// Open-loop rollouts of `horizon` steps from every held-out tick of `c` with the recorded
/// actions, the grounded slots from the data (as the planner grounds them), scored against
/// the data and the zero-change predictor. `delta` maps a batch of normalised inputs
/// (n(o), a) to the raw Δo of every slot (grounded ones are masked). With `estimator`, each
/// rolled-out frame's velocity slot is the estimator's, as the planner fills it
/// (`rollout_velocity = "estimator"`), and [`DYNAMICS_OWN_VELOCITY`] is the dynamics' own
/// prediction of the slot along the same rollouts.
pub fn score_dynamics(
    c: &Corpus,
    horizon: usize,
    estimator: Option<&gaitd_planner::Estimator>,
    delta: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
) -> Result<HeldOutDynamics> {
    score_dynamics_where(c, horizon, estimator, delta, &|_, _| true)
}

/// [`score_dynamics`] over the held-out rollout starts (episode, tick) that `keep` keeps.
pub fn score_dynamics_where(
    c: &Corpus,
    horizon: usize,
    estimator: Option<&gaitd_planner::Estimator>,
    delta: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
    keep: &dyn Fn(usize, usize) -> bool,
) -> Result<HeldOutDynamics> {
    let h = horizon.max(1);
    let mut va = c.samples(&c.val, |_| h);
    va.retain(|&(e, t)| keep(e, t));
    let mask = physical_mask();
    let row = |v: &[f32]| tensor(v.to_vec(), 1, OBS_DIM);
    let (t_mean, t_std, t_mask) = (row(&c.mean)?, row(&c.std)?, row(&mask)?);
    let inv_mask = (1.0 - &t_mask)?;
    let step = |o: &Tensor, a: &Tensor, truth_next: &Tensor| -> candle_core::Result<Tensor> {
        let x = Tensor::cat(&[o.broadcast_sub(&t_mean)?.broadcast_div(&t_std)?, a.clone()], 1)?;
        (o + delta(&x)?)?.broadcast_mul(&t_mask)? + truth_next.broadcast_mul(&inv_mask)?
    };
    let mut groups: Vec<(&str, Range<usize>)> = PHYSICAL.to_vec();
    if estimator.is_some() {
        groups.push((DYNAMICS_OWN_VELOCITY, slot::BASE_LIN_VEL));
    }
    // Per kind of source: labelled, model data.
    let mut sums = [vec![[0f64; 4]; groups.len()], vec![[0f64; 4]; groups.len()]];
    let mut count = [0usize; 2];
    let all: Vec<usize> = (0..va.len()).collect();
    for chunk in all.chunks(4096) {
        let (os, acts) = gather(c, &va, chunk, h)?;
        let mut o = os[0].clone();
        let first: Vec<f32> = os[0].flatten_all()?.to_vec1()?;
        // One estimator history per row: the data's frames up to the rollout's start.
        let mut hist: Vec<_> = match estimator {
            Some(est) => chunk
                .par_iter()
                .map(|&i| {
                    let (e, t0) = va[i];
                    let mut st = est.state();
                    for f in &c.episodes[e].frames[t0.saturating_sub(HISTORY - 1)..=t0] {
                        est.push(&mut st, &mut f.clone());
                    }
                    st
                })
                .collect(),
            None => Vec::new(),
        };
        for k in 0..h {
            let mut next = step(&o, &acts[k], &os[k + 1])?;
            let own: Vec<f32> = next.flatten_all()?.to_vec1()?;
            if let Some(est) = estimator {
                let mut p = own.clone();
                p.par_chunks_mut(OBS_DIM)
                    .zip(hist.par_iter_mut())
                    .for_each(|(row, st)| {
                        let mut f: [f32; OBS_DIM] = row.try_into().unwrap_or([0.0; OBS_DIM]);
                        est.push(st, &mut f);
                        row[slot::BASE_LIN_VEL].copy_from_slice(&f[slot::BASE_LIN_VEL]);
                    });
                next = tensor(p, chunk.len(), OBS_DIM)?;
            }
            if k == 0 || k == h - 1 {
                let p: Vec<f32> = next.flatten_all()?.to_vec1()?;
                let t: Vec<f32> = os[k + 1].flatten_all()?.to_vec1()?;
                let col = if k == 0 { 0 } else { 2 };
                for r in 0..chunk.len() {
                    let kind = c.episodes[va[chunk[r]].0].unlabelled as usize;
                    if k == 0 {
                        count[kind] += 1;
                    }
                    let sums = &mut sums[kind];
                    for (g, (name, range)) in groups.iter().enumerate() {
                        let pred = if *name == DYNAMICS_OWN_VELOCITY { &own } else { &p };
                        for j in range.clone() {
                            let i = r * OBS_DIM + j;
                            sums[g][col] += (((pred[i] - t[i]) / c.std[j]) as f64).powi(2);
                            sums[g][col + 1] += (((first[i] - t[i]) / c.std[j]) as f64).powi(2);
                        }
                    }
                }
                if h == 1 {
                    for g in sums.iter_mut().flatten() {
                        g[2] = g[0];
                        g[3] = g[1];
                    }
                }
            }
            o = next;
        }
    }
    let errors = |sums: &[[f64; 4]], count: usize| -> Vec<GroupError> {
        groups
            .iter()
            .zip(sums)
            .map(|((name, r), s)| {
                let n = (count * r.len()).max(1) as f64;
                GroupError {
                    group: name.to_string(),
                    one_step: (s[0] / n).sqrt(),
                    one_step_zero_change: (s[1] / n).sqrt(),
                    multi_step: (s[2] / n).sqrt(),
                    multi_step_zero_change: (s[3] / n).sqrt(),
                }
            })
            .collect()
    };
    let both: Vec<[f64; 4]> = sums[0]
        .iter()
        .zip(&sums[1])
        .map(|(a, b)| std::array::from_fn(|i| a[i] + b[i]))
        .collect();
    Ok(HeldOutDynamics {
        horizon: h,
        all: errors(&both, count[0] + count[1]),
        labelled: errors(&sums[0], count[0]),
        model_data: errors(&sums[1], count[1]),
        starts: count,
    })
}

/// [`score_dynamics`] of an exported dynamics network (raw units, as a weights directory
/// stores it).
pub fn score_exported_dynamics(
    c: &Corpus,
    net: &Network,
    horizon: usize,
    estimator: Option<&gaitd_planner::Estimator>,
) -> Result<HeldOutDynamics> {
    score_exported_dynamics_where(c, net, horizon, estimator, &|_, _| true)
}

/// [`score_exported_dynamics`] over the held-out rollout starts that `keep` keeps.
pub fn score_exported_dynamics_where(
    c: &Corpus,
    net: &Network,
    horizon: usize,
    estimator: Option<&gaitd_planner::Estimator>,
    keep: &dyn Fn(usize, usize) -> bool,
) -> Result<HeldOutDynamics> {
    anyhow::ensure!(
        net.inputs() == IN && net.outputs() == OBS_DIM,
        "the dynamics network {} maps {} inputs to {} outputs (this layout: {IN} to {OBS_DIM})",
        net.name,
        net.inputs(),
        net.outputs()
    );
    let (_vars, mlp) = crate::mlp::from_network(net)?;
    score_dynamics_where(c, horizon, estimator, |x| mlp.forward(x), keep)
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TermMetrics {
    /// Held-out R² per output (reward and value: velocity, energy, angular velocity, action
    /// continuity; estimator: vx, vy, vz).
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::vec")]
    pub r2: Vec<f64>,
    /// Held-out RMS error per output, in the target's units.
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::vec")]
    pub rmse: Vec<f64>,
    pub curve: Curve,
}

/// A regression from `input(e, t)` (flat `cols`) to `target(e, t)` (K outputs), targets
/// standardised for training and folded back at export.
#[allow(clippy::too_many_arguments)]
fn regress<const K: usize>(
    label: &str,
    samples: (Samples, Samples),
    cols: usize,
    input: &dyn Fn(usize, usize, &mut Vec<f32>),
    target: &dyn Fn(usize, usize) -> [f32; K],
    hidden: &[usize],
    opts: &FitOptions,
    ckpt: Option<&Path>,
    init: Option<&ModelStart>,
) -> Result<(Network, TermMetrics)> {
    let (tr, _) = samples;
    let stats = crate::targets::moments(tr.iter().map(|&(e, t)| target(e, t)), 1e-9);
    let net = start_net(label, &hidden_sizes(cols, hidden, K), init, (&stats.0, &stats.1))?;
    regress_on(label, &net, stats, samples, cols, input, target, None, opts, ckpt)
}

/// [`regress`] on an existing net (trained on from where it is), with the target statistics
/// it was first trained with.
#[allow(clippy::too_many_arguments)]
fn regress_on<const K: usize>(
    label: &str,
    net: &(candle_nn::VarMap, crate::mlp::Mlp),
    (tmean, tstd): ([f32; K], [f32; K]),
    samples: (Samples, Samples),
    cols: usize,
    input: &dyn Fn(usize, usize, &mut Vec<f32>),
    target: &dyn Fn(usize, usize) -> [f32; K],
    noise: Option<&Tensor>,
    opts: &FitOptions,
    ckpt: Option<&Path>,
) -> Result<(Network, TermMetrics)> {
    let (tr, va) = samples;
    let (vars, net) = (&net.0, &net.1);
    let batch = |s: &[(usize, usize)], idx: &[usize]| -> candle_core::Result<(Tensor, Tensor)> {
        let mut x = Vec::with_capacity(idx.len() * cols);
        let mut y = Vec::with_capacity(idx.len() * K);
        for &i in idx {
            let (e, t) = s[i];
            input(e, t, &mut x);
            let v = target(e, t);
            y.extend((0..K).map(|k| (v[k] - tmean[k]) / tstd[k]));
        }
        Ok((tensor(x, idx.len(), cols)?, tensor(y, idx.len(), K)?))
    };
    let curve = fit(label, vars, tr.len(), va.len(), opts, ckpt, |idx, val| {
        let (mut x, y) = batch(if val { va } else { tr }, idx)?;
        if let (false, Some(n)) = (val, noise) {
            x = with_noise(&x, n)?;
        }
        (net.forward(&x)? - y)?.sqr()?.mean_all()
    })?;
    let mut p = Vec::new();
    let mut ys = Vec::new();
    for chunk in va.chunks(4096) {
        let mut xs = Vec::new();
        for &(e, t) in chunk {
            input(e, t, &mut xs);
            ys.extend(target(e, t));
        }
        p.extend(
            predict(net, &xs, cols)?
                .chunks(K)
                .flat_map(|r| (0..K).map(|k| r[k] * tstd[k] + tmean[k]).collect::<Vec<_>>()),
        );
    }
    let netw = net.export(label, &tstd, &tmean)?;
    Ok((
        netw,
        TermMetrics {
            r2: r2(&p, &ys, K),
            rmse: rmse(&p, &ys, K),
            curve,
        },
    ))
}

/// RMS of `pred − truth`, per column.
pub fn rmse(pred: &[f32], truth: &[f32], cols: usize) -> Vec<f64> {
    let rows = (truth.len() / cols).max(1) as f64;
    (0..cols)
        .map(|c| {
            let ss: f64 = pred
                .iter()
                .zip(truth)
                .skip(c)
                .step_by(cols)
                .map(|(&p, &t)| (p as f64 - t as f64).powi(2))
                .sum();
            (ss / rows).sqrt()
        })
        .collect()
}

/// The estimator's trainable state, kept across DAgger rounds (each round trains on from it),
/// with the velocity statistics of its first fit.
pub struct EstimatorNet {
    net: (candle_nn::VarMap, crate::mlp::Mlp),
    stats: Option<([f32; 3], [f32; 3])>,
}

impl EstimatorNet {
    pub fn new(hidden: &[usize]) -> Result<EstimatorNet> {
        Ok(EstimatorNet {
            net: new_net(&hidden_sizes(HISTORY * OBS_DIM, hidden, 3))?,
            stats: None,
        })
    }

    /// An exported estimator (a weights directory's) to train on, with target statistics
    /// `stats`: the output layer's folded `y·std + mean` is taken out again for them, so the
    /// net computes the same function and trains in standardised units.
    pub fn from_exported(net: &Network, stats: ([f32; 3], [f32; 3])) -> Result<EstimatorNet> {
        anyhow::ensure!(
            net.layers.len() >= 2 && net.outputs() == 3,
            "the estimator {} has {} layers and {} outputs (expected hidden layers and 3)",
            net.name,
            net.layers.len(),
            net.outputs()
        );
        let (mean, std) = stats;
        let unfolded = crate::mlp::unfold(net, &mean, &std, &[1.0; 3])?;
        Ok(EstimatorNet {
            net: crate::mlp::from_network(&unfolded)?,
            stats: Some(stats),
        })
    }

    /// A finished run's estimator to train on: its checkpoint, and the velocity statistics
    /// its first fit took (the expert's training episodes, source 0, of `c`).
    pub fn resume(hidden: &[usize], checkpoint: &Path, c: &Corpus) -> Result<EstimatorNet> {
        let mut est = EstimatorNet::new(hidden)?;
        est.net.0.load(checkpoint)?;
        let expert: Vec<usize> = c
            .train
            .iter()
            .copied()
            .filter(|&e| c.episodes[e].source == 0)
            .collect();
        let tr = c.samples(&expert, |_| 0);
        est.stats = Some(crate::targets::moments(
            tr.iter().map(|&(e, t)| c.episodes[e].vel_body[t]),
            1e-9,
        ));
        Ok(est)
    }
}

/// The estimator: the 30-frame history with every `base_lin_vel` slot masked (the planner
/// crate zeroes those weights, so it never reads its own estimates) → the body-frame linear
/// velocity (truth) at the history's last tick. Trains (or trains on) on every episode.
/// `noise`: Gaussian noise (units of each slot's std) on the physical slots of the training
/// histories, as `train_policy`'s (`results/experiments/estimator-regularisation/`).
pub fn train_estimator(
    c: &Corpus,
    est: &mut EstimatorNet,
    opts: &FitOptions,
    noise: f32,
    ckpt: Option<&Path>,
) -> Result<(Network, TermMetrics)> {
    let tr = c.samples(&c.train, |_| 0);
    let va = c.samples(&c.val, |_| 0);
    let w = HISTORY * OBS_DIM;
    let input = |e: usize, t: usize, x: &mut Vec<f32>| {
        let at = x.len();
        x.resize(at + w, 0.0);
        let h = &mut x[at..];
        history_into(&c.norm[e], t, h);
        for k in 0..HISTORY {
            h[k * OBS_DIM + slot::BASE_LIN_VEL.start..k * OBS_DIM + slot::BASE_LIN_VEL.end].fill(0.0);
        }
    };
    let target = |e: usize, t: usize| c.episodes[e].vel_body[t];
    let stats = *est
        .stats
        .get_or_insert_with(|| crate::targets::moments(tr.iter().map(|&(e, t)| target(e, t)), 1e-9));
    // The velocity slots stay zero: the deployed estimator never reads them.
    let mut phys = physical_mask();
    phys[slot::BASE_LIN_VEL].fill(0.0);
    let mask = history_noise(phys, noise)?;
    regress_on(
        "estimator",
        &est.net,
        stats,
        (&tr, &va),
        w,
        &input,
        &target,
        mask.as_ref(),
        opts,
        ckpt,
    )
}

/// The estimates already in the frames against the truth, on the held-out episodes: R² and
/// RMS error (m/s) of vx, vy, vz.
pub fn estimate_error(c: &Corpus) -> (Vec<f64>, Vec<f64>) {
    let (mut p, mut y) = (Vec::new(), Vec::new());
    for &e in &c.val {
        let ep = &c.episodes[e];
        for t in 0..ep.len() {
            p.extend_from_slice(&ep.frames[t][slot::BASE_LIN_VEL]);
            y.extend_from_slice(&ep.vel_body[t]);
        }
    }
    (r2(&p, &y, 3), rmse(&p, &y, 3))
}

/// The planner's models (reward, value, dynamics) and their layer sizes.
pub fn model_nets(hidden: &[usize]) -> [(&'static str, Vec<usize>); 3] {
    [
        ("reward", hidden_sizes(IN, hidden, crate::targets::TERMS)),
        ("value", hidden_sizes(OBS_DIM, hidden, crate::targets::TERMS)),
        ("dynamics", hidden_sizes(IN, hidden, OBS_DIM)),
    ]
}

/// The checkpoint `refit --models-from DIR` starts `role` from.
pub fn model_checkpoint(dir: &Path, role: &str) -> std::path::PathBuf {
    dir.join("checkpoints").join(format!("{role}.safetensors"))
}

/// Where a planner model's fit starts, other than fresh parameters.
#[derive(Clone, Debug)]
pub enum ModelStart {
    /// A run's checkpoint: the net in the standardised units of that run's fit.
    Checkpoint(std::path::PathBuf),
    /// A weights directory's net (raw units): unfolded with this fit's target statistics after
    /// each output is multiplied by `rescale` (the weights' reward scale over this fit's, for
    /// the reward and the value; ones for the dynamics), so the fit starts from its function.
    Exported { net: Network, rescale: Vec<f32> },
}

/// Where `refit --models-from DIR` starts the planner's models, read once: a run's checkpoints,
/// or the exported nets of a weights directory (it has `manifest.toml`).
pub enum ModelsFrom {
    Run(std::path::PathBuf),
    Weights(std::path::PathBuf, Box<gaitd_weights::Dreamer>),
}

impl ModelsFrom {
    pub fn open(dir: &Path) -> Result<ModelsFrom> {
        if !dir.join("manifest.toml").exists() {
            return Ok(ModelsFrom::Run(dir.to_path_buf()));
        }
        let d = gaitd_weights::load(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        Ok(ModelsFrom::Weights(dir.to_path_buf(), Box::new(d)))
    }

    pub fn dir(&self) -> &Path {
        match self {
            ModelsFrom::Run(d) | ModelsFrom::Weights(d, _) => d,
        }
    }

    /// How `role` starts: a run's checkpoint, or the weights' net with `scales` (this fit's
    /// reward scales) against the weights' own.
    pub fn start(&self, role: &str, scales: &[f32; crate::targets::TERMS]) -> Result<ModelStart> {
        let (dir, d) = match self {
            ModelsFrom::Run(dir) => return Ok(ModelStart::Checkpoint(model_checkpoint(dir, role))),
            ModelsFrom::Weights(dir, d) => (dir, d),
        };
        let (net, rescale) = match role {
            "dynamics" => (d.dynamics.clone(), vec![1.0; OBS_DIM]),
            "reward" | "value" => {
                let old = &d.manifest.reward.scales;
                anyhow::ensure!(
                    old.len() == scales.len(),
                    "{}: {} reward scales, this fit has {}",
                    dir.display(),
                    old.len(),
                    scales.len()
                );
                let net = if role == "reward" { &d.reward } else { &d.value };
                (net.clone(), old.iter().zip(scales).map(|(o, n)| o / n).collect())
            }
            _ => bail!("{role} is not one of the planner's models"),
        };
        Ok(ModelStart::Exported { net, rescale })
    }

    /// Every model loads into the nets of `hidden` (checked before a refit spends its time on
    /// data).
    pub fn check(&self, hidden: &[usize]) -> Result<()> {
        for (role, sizes) in model_nets(hidden) {
            let start = self.start(role, &[1.0; crate::targets::TERMS])?;
            let k = sizes[sizes.len() - 1];
            start_net(role, &sizes, Some(&start), (&vec![0.0; k], &vec![1.0; k]))?;
        }
        Ok(())
    }
}

/// A fresh net, or one started from `init`; `stats` (mean, std of the fit's targets) unfold
/// an exported start.
fn start_net(
    role: &str,
    sizes: &[usize],
    init: Option<&ModelStart>,
    stats: (&[f32], &[f32]),
) -> Result<(candle_nn::VarMap, crate::mlp::Mlp)> {
    match init {
        None => new_net(sizes),
        Some(ModelStart::Checkpoint(p)) => {
            let (mut vars, net) = new_net(sizes)?;
            vars.load(p)
                .with_context(|| format!("{role} from {} (layer sizes {sizes:?})", p.display()))?;
            Ok((vars, net))
        }
        Some(ModelStart::Exported { net, rescale }) => {
            let have = net.spec().sizes;
            anyhow::ensure!(
                have == sizes,
                "{role}: the weights' net has layer sizes {have:?}, this fit's {sizes:?}"
            );
            crate::mlp::from_network(&crate::mlp::unfold(net, stats.0, stats.1, rescale)?)
        }
    }
}

pub fn train_reward(
    c: &Corpus,
    ret: &Returns,
    hidden: &[usize],
    opts: &FitOptions,
    ckpt: Option<&Path>,
    init: Option<&ModelStart>,
) -> Result<(Network, TermMetrics)> {
    let tr = c.samples(&c.train, |_| 1);
    let va = c.samples(&c.val, |_| 1);
    let input = |e: usize, t: usize, x: &mut Vec<f32>| {
        x.extend_from_slice(&c.norm[e][t]);
        x.extend_from_slice(&c.episodes[e].executed[t]);
    };
    let target = |e: usize, t: usize| ret.rewards[e][t];
    regress(
        "reward",
        (&tr, &va),
        IN,
        &input,
        &target,
        hidden,
        opts,
        ckpt,
        init,
    )
}

pub fn train_value(
    c: &Corpus,
    ret: &Returns,
    hidden: &[usize],
    opts: &FitOptions,
    ckpt: Option<&Path>,
    init: Option<&ModelStart>,
) -> Result<(Network, TermMetrics)> {
    let pick = |eps: &[usize]| -> Vec<(usize, usize)> {
        eps.iter()
            .flat_map(|&e| (0..ret.usable[e]).map(move |t| (e, t)))
            .collect()
    };
    let (tr, va) = (pick(&c.train), pick(&c.val));
    let input = |e: usize, t: usize, x: &mut Vec<f32>| x.extend_from_slice(&c.norm[e][t]);
    let target = |e: usize, t: usize| ret.returns[e][t];
    regress(
        "value",
        (&tr, &va),
        OBS_DIM,
        &input,
        &target,
        hidden,
        opts,
        ckpt,
        init,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trained_slots_are_the_ones_the_planner_reads() {
        let mut planner = [0.0; OBS_DIM];
        for r in slot::PREDICTED {
            planner[r].fill(1.0);
        }
        assert_eq!(physical_mask(), planner);
        assert_eq!(physical_mask().iter().sum::<f32>() as usize, slot::PREDICTED_LEN);
    }

    #[test]
    fn the_zero_change_predictor_scores_one_and_keep_picks_the_starts() {
        let episode = |n: usize, phase: f32| Episode {
            frames: (0..n)
                .map(|t| std::array::from_fn(|j| (0.1 * t as f32 + j as f32 + phase).sin()))
                .collect(),
            executed: vec![[0.0; ACTION_DIM]; n],
            ..Episode::default()
        };
        let c = Corpus::new(vec![episode(40, 0.0), episode(30, 0.5)], vec![0, 1], vec![0, 1]);
        let zero = |x: &Tensor| Tensor::zeros((x.dim(0)?, OBS_DIM), candle_core::DType::F32, x.device());
        let h = 6;
        let all = score_dynamics(&c, h, None, zero).unwrap();
        assert_eq!(all.starts, [40 - h + 30 - h, 0]);
        for g in &all.all {
            assert!(g.multi_step_zero_change > 0.0, "{g:?}");
            assert_eq!(g.multi_step, g.multi_step_zero_change, "{g:?}");
            assert_eq!(g.one_step, g.one_step_zero_change, "{g:?}");
        }
        let first = score_dynamics_where(&c, h, None, zero, &|e, t| e == 1 && t < 10).unwrap();
        assert_eq!(first.starts, [10, 0]);
        let none = score_dynamics_where(&c, h, None, zero, &|_, _| false).unwrap();
        assert_eq!(none.starts, [0, 0]);
    }

    #[test]
    fn a_named_group_weighs_its_slots_and_no_others() {
        assert_eq!(dynamics_loss_weights(&BTreeMap::new()).unwrap(), physical_mask());
        let w = dynamics_loss_weights(&[("base_ang_vel".to_string(), 4.0)].into()).unwrap();
        for (j, (&got, &m)) in w.iter().zip(&physical_mask()).enumerate() {
            let want = if slot::BASE_ANG_VEL.contains(&j) { 4.0 } else { m };
            assert_eq!(got, want, "slot {j}");
        }
        let e = dynamics_loss_weights(&[("clock".to_string(), 2.0)].into()).unwrap_err();
        assert!(
            e.to_string().contains("\"clock\" is not a physical slot group"),
            "{e}"
        );
        let e = dynamics_loss_weights(&[("joint_pos".to_string(), f32::NAN)].into()).unwrap_err();
        assert!(
            e.to_string()
                .contains("joint_pos's weight must be finite and > 0"),
            "{e}"
        );
    }

    #[test]
    fn the_held_out_action_is_the_one_the_daemon_sends() {
        let mut d = gaitd_weights::random(7, &[32, 16]).unwrap();
        let clip = gaitd_expert::action_space::ActionSpace::default().clip as f32;
        d.manifest.control.action_clip = clip;
        // Outputs far past the clip on half the joints, inside it on the others.
        let last = d.policy.layers.last_mut().unwrap();
        last.weight.iter_mut().for_each(|w| *w *= 0.01);
        for (j, b) in last.bias.iter_mut().enumerate() {
            *b = if j % 2 == 0 { clip + 2.0 } else { -0.01 * j as f32 };
        }
        let model = gaitd_planner::Model::new(&d, gaitd_planner::PlannerConfig::realtime()).unwrap();
        let mut ws = model.workspace();
        let mut f = [0.1f32; OBS_DIM];
        model.push_observation(&mut ws, &mut f);
        let sent = model.policy_action(&mut ws);
        // A fresh history is the first frame 30 times; this manifest's normalisation is (0, 1).
        let x: Vec<f32> = (0..HISTORY).flat_map(|_| f).collect();
        let mut ours = d.policy.forward_reference(&x);
        assert!(ours.iter().any(|v| v.abs() > clip), "{ours:?}");
        deployed_action(&mut ours, clip);
        for (a, b) in sent.iter().zip(&ours) {
            assert!((a - b).abs() < 1e-4, "{sent:?} against {ours:?}");
        }
        let mut bad = [0.5, f32::NAN, -9.0];
        deployed_action(&mut bad, clip);
        assert_eq!(bad, [0.0; 3]);
    }

    #[test]
    fn model_checkpoints_start_the_nets_they_fit_and_no_others() {
        let dir = std::env::temp_dir().join(format!("gaitd-train-model-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        let hidden = [16, 8];
        let mut saved = Vec::new();
        for (role, sizes) in model_nets(&hidden) {
            let (vars, net) = new_net(&sizes).unwrap();
            vars.save(model_checkpoint(&dir, role)).unwrap();
            saved.push((role, sizes, net));
        }
        let from = ModelsFrom::open(&dir).unwrap();
        from.check(&hidden).unwrap();
        // Started from the checkpoint, a net computes the saved one's function, not a fresh one's.
        for (role, sizes, net) in &saved {
            let x = Tensor::ones((2, sizes[0]), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
            let start = from.start(role, &[1.0; crate::targets::TERMS]).unwrap();
            assert!(matches!(start, ModelStart::Checkpoint(_)), "{role}");
            let k = vec![0.0; sizes[sizes.len() - 1]];
            let (_, started) = start_net(role, sizes, Some(&start), (&k, &k)).unwrap();
            let (_, fresh) = start_net(role, sizes, None, (&k, &k)).unwrap();
            let diff = |a: &crate::mlp::Mlp| {
                let d = (net.forward(&x).unwrap() - a.forward(&x).unwrap()).unwrap();
                d.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
            };
            assert_eq!(diff(&started), 0.0, "{role}");
            assert!(diff(&fresh) > 0.0, "{role}");
        }
        let e = format!("{:#}", from.check(&[32, 8]).unwrap_err());
        assert!(
            e.contains("reward from") && e.contains("reward.safetensors"),
            "{e}"
        );
        std::fs::remove_file(model_checkpoint(&dir, "value")).unwrap();
        let e = format!("{:#}", from.check(&hidden).unwrap_err());
        assert!(e.contains("value from") && e.contains("value.safetensors"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_weights_directory_starts_the_models_as_the_functions_it_stores() {
        let dir = std::env::temp_dir().join(format!("gaitd-train-model-weights-{}", std::process::id()));
        let hidden = [16, 8];
        let _ = std::fs::remove_dir_all(&dir);
        let mut d = gaitd_weights::random(5, &hidden).unwrap();
        let old_scales = [0.5f32, 130.0, 2.0, 5.0];
        d.manifest.reward.scales = old_scales.to_vec();
        gaitd_weights::write(&dir, &d.manifest, &d.networks()).unwrap();
        let from = ModelsFrom::open(&dir).unwrap();
        from.check(&hidden).unwrap();
        let new_scales = [0.6f32, 120.0, 2.5, 4.0];
        for (role, sizes) in model_nets(&hidden) {
            let k = sizes[sizes.len() - 1];
            // This fit's target statistics; the dynamics' second output carries no loss (std 0).
            let mean: Vec<f32> = (0..k).map(|o| 0.1 * o as f32 - 0.2).collect();
            let std: Vec<f32> = (0..k)
                .map(|o| {
                    if role == "dynamics" && o == 1 {
                        0.0
                    } else {
                        0.5 + 0.25 * o as f32
                    }
                })
                .collect();
            let start = from.start(role, &new_scales).unwrap();
            let (_, net) = start_net(role, &sizes, Some(&start), (&mean, &std)).unwrap();
            let stored = match role {
                "dynamics" => &d.dynamics,
                "reward" => &d.reward,
                _ => &d.value,
            };
            let x: Vec<f32> = (0..sizes[0]).map(|i| ((i * 7) % 11) as f32 * 0.1 - 0.5).collect();
            let want = stored.forward_reference(&x);
            let got: Vec<f32> = net
                .forward(&Tensor::from_vec(x, (1, sizes[0]), &candle_core::Device::Cpu).unwrap())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for o in 0..k {
                let raw = got[o] * std[o] + mean[o];
                let expect = match role {
                    "dynamics" if o == 1 => mean[o],
                    "dynamics" => want[o],
                    _ => want[o] * old_scales[o] / new_scales[o],
                };
                assert!(
                    (raw - expect).abs() < 1e-4 * (1.0 + expect.abs()),
                    "{role} output {o}: {raw} vs {expect}"
                );
            }
        }
        let e = format!("{:#}", from.check(&[32, 8]).unwrap_err());
        assert!(e.contains("reward") && e.contains("layer sizes"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_exported_estimator_trains_on_as_the_same_function() {
        let d = gaitd_weights::random(3, &[16, 8]).unwrap();
        let stats = ([0.5, 0.1, -0.2], [2.0, 0.5, 0.25]);
        let est = EstimatorNet::from_exported(&d.estimator, stats).unwrap();
        let back = est.net.1.export("estimator", &stats.1, &stats.0).unwrap();
        assert_eq!(back.layers.len(), d.estimator.layers.len());
        for (a, b) in back.layers.iter().zip(&d.estimator.layers) {
            let worst = a.weight.iter().chain(&a.bias).zip(b.weight.iter().chain(&b.bias));
            let worst = worst.map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-5, "{worst}");
        }
        assert_eq!(est.stats, Some(stats));
    }
}
