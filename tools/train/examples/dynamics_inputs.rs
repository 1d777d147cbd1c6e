//! What the dynamics model lacks: the planner's model (n(o), a) → Δo trained as `gaitd-train`
//! trains it (one step + open loop over the horizon, grounded slots from the data), against the
//! same model given more of the state (the feet's contacts, the trunk's height, the previous
//! frame, the domain parameters, the true body velocity), another loss, width or weight decay,
//! or the velocity slot of each predicted frame filled by the estimator, each predicting its
//! extra slots like physical ones. Held-out 6-step error per slot group against the
//! zero-change predictor: all held-out rows, those at least a second before a fall, those of
//! steady episodes. Results: `results/experiments/dynamics-inputs/`.
//!
//! `cargo run --release -p gaitd-train --example dynamics_inputs -- WEIGHTS DATA [EPOCHS]`
//!
//! DATA is collected on the first run (the `full` preset's 48 expert episodes of 14 s, then 24
//! episodes of 10 s that the clone of WEIGHTS drives alone, 12 of them steady); frames get the
//! estimate of WEIGHTS' estimator, as the daemon's frames do. `VARIANTS=0,5` runs only those
//! rows; `TRAIN_SHARE=0.5` trains on that share of the training episodes; `EXTRA=96` adds that
//! many clone-driven episodes with MPPI's action noise to the training set (collected without
//! the expert's labels, which the dynamics does not read).

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use gaitd_expert::collect::CollectSize;
use gaitd_expert::ExpertConfig;
use gaitd_planner::Estimator;
use gaitd_train::dagger;
use gaitd_train::dataset::{self, Episode};
use gaitd_train::mlp::{fit, new_net, tensor, FitOptions};
use gaitd_train::roles::PHYSICAL;
use gaitd_train::targets::column_moments;
use gaitd_weights::obs::{slot, ACTION_DIM, OBS_DIM};

const HORIZON: usize = 6;
/// Ticks before a fall that the "walking" rows leave out (1 s).
const BEFORE_FALL: usize = 330;
/// The clone data's first episodes are steady.
const STEADY: usize = 12;

#[derive(Clone, Copy)]
struct Variant {
    name: &'static str,
    contacts: bool,
    height: bool,
    previous: bool,
    true_velocity: bool,
    /// The episode's domain parameters (truth), grounded like the command.
    domain: bool,
    /// Weight of the one-step term (units of Δ std) beside the open-loop term (state std).
    one_step: f64,
    hidden: [usize; 2],
    weight_decay: f64,
    /// At evaluation, the velocity slot of each predicted frame is the estimator's output on
    /// the history with the predicted frames in it (as a planner running the estimator in its
    /// rollouts would have it), not the model's prediction.
    estimate_rollout: bool,
}

/// Contacts (truth, 0/1) and trunk height (m) per tick, episodes in `dataset::load`'s order.
struct Data {
    /// Per episode: states (`dim` wide, flat), actions, fell.
    states: Vec<Vec<f32>>,
    actions: Vec<Vec<[f32; ACTION_DIM]>>,
    fell: Vec<bool>,
    steady: Vec<bool>,
    dim: usize,
    /// Predicted (physical) columns.
    mask: Vec<f32>,
}

fn build(eps: &[Episode], v: Variant) -> Data {
    let predicted = OBS_DIM + if v.contacts { 4 } else { 0 } + if v.height { 1 } else { 0 };
    let dim = predicted
        + if v.domain {
            gaitd_expert::episode::DOMAIN_FIELDS.len()
        } else {
            0
        };
    let mut mask = vec![0.0; dim];
    for (_, r) in PHYSICAL {
        mask[r].fill(1.0);
    }
    mask[OBS_DIM..predicted].fill(1.0);
    let states = eps
        .iter()
        .map(|e| {
            let mut s = Vec::with_capacity(e.len() * dim);
            for t in 0..e.len() {
                let mut f = e.frames[t];
                if v.true_velocity {
                    f[slot::BASE_LIN_VEL].copy_from_slice(&e.vel_body[t]);
                }
                s.extend_from_slice(&f);
                if v.contacts {
                    s.extend_from_slice(&e.contact[t]);
                }
                if v.height {
                    s.push(e.height[t]);
                }
                if v.domain {
                    s.extend_from_slice(&e.domain);
                }
            }
            s
        })
        .collect();
    Data {
        states,
        actions: eps.iter().map(|e| e.executed.clone()).collect(),
        fell: eps.iter().map(|e| e.fell).collect(),
        steady: eps.iter().map(|e| e.source == 1 && e.index < STEADY).collect(),
        dim,
        mask,
    }
}

/// Held-out sums per group: [1 step, zero change, h steps, zero change].
type Sums = Vec<[f64; 4]>;

/// The held-out rows: all, those at least a second before a fall, those of steady episodes
/// (nominal robot and ground, one gait and speed, the clone driving).
const BUCKETS: [&str; 3] = [
    "all held-out rows",
    "rows at least 1 s before a fall",
    "steady episodes (nominal robot)",
];

fn run(
    d: &Data,
    train: &[usize],
    val: &[usize],
    v: Variant,
    opts: &FitOptions,
    est: &Estimator,
) -> Result<[(Sums, usize); 3]> {
    let (dim, h) = (d.dim, HORIZON);
    let row = |e: usize, t: usize| &d.states[e][t * dim..(t + 1) * dim];
    let samples = |eps: &[usize]| -> Vec<(usize, usize)> {
        eps.iter()
            .flat_map(|&e| (1..d.actions[e].len().saturating_sub(h)).map(move |t| (e, t)))
            .collect()
    };
    let (tr, va) = (samples(train), samples(val));
    let (mean, std) = column_moments(
        train
            .iter()
            .flat_map(|&e| (0..d.actions[e].len()).map(move |t| row(e, t).to_vec())),
        dim,
        1e-3,
    );
    let deltas = train.iter().flat_map(|&e| {
        (0..d.actions[e].len() - 1).map(move |t| {
            (0..dim)
                .map(|j| row(e, t + 1)[j] - row(e, t)[j])
                .collect::<Vec<f32>>()
        })
    });
    let (dmean, dstd) = column_moments(deltas, dim, 1e-6);
    let dmean: Vec<f32> = dmean.iter().zip(&d.mask).map(|(a, m)| a * m).collect();
    let dstd: Vec<f32> = dstd.iter().zip(&d.mask).map(|(a, m)| a * m).collect();
    let prev_dim = if v.previous { dim } else { 0 };
    let (vars, net) = new_net(&[dim + prev_dim + ACTION_DIM, v.hidden[0], v.hidden[1], dim])?;
    let r1 = |x: &[f32]| tensor(x.to_vec(), 1, dim);
    let (t_mean, t_std, t_mask, t_dmean, t_dstd) =
        (r1(&mean)?, r1(&std)?, r1(&d.mask)?, r1(&dmean)?, r1(&dstd)?);
    let inv_mask = (1.0 - &t_mask)?;
    let n_phys = d.mask.iter().sum::<f32>() as f64;
    // Frames o_{t−1..=t+h}, actions a_{t..t+h}.
    let gather = |s: &[(usize, usize)], idx: &[usize]| -> candle_core::Result<(Vec<Tensor>, Vec<Tensor>)> {
        let (mut os, mut acts) = (Vec::new(), Vec::new());
        for k in 0..=h + 1 {
            let mut o = Vec::with_capacity(idx.len() * dim);
            let mut a = Vec::with_capacity(idx.len() * ACTION_DIM);
            for &i in idx {
                let (e, t) = s[i];
                o.extend_from_slice(row(e, t + k - 1));
                a.extend_from_slice(&d.actions[e][(t + k).min(d.actions[e].len() - 1)]);
            }
            os.push(tensor(o, idx.len(), dim)?);
            acts.push(tensor(a, idx.len(), ACTION_DIM)?);
        }
        Ok((os, acts))
    };
    let norm = |o: &Tensor| o.broadcast_sub(&t_mean)?.broadcast_div(&t_std);
    let step =
        |o: &Tensor, prev: &Tensor, a: &Tensor, truth: &Tensor| -> candle_core::Result<(Tensor, Tensor)> {
            let mut x = vec![norm(o)?];
            if v.previous {
                x.push(norm(prev)?);
            }
            x.push(a.clone());
            let out = net.forward(&Tensor::cat(&x, 1)?)?;
            let delta = out.broadcast_mul(&t_dstd)?.broadcast_add(&t_dmean)?;
            let next = ((o + delta)?.broadcast_mul(&t_mask)? + truth.broadcast_mul(&inv_mask)?)?;
            Ok((out, next))
        };
    fit(v.name, &vars, tr.len(), va.len(), opts, None, |idx, val| {
        let (os, acts) = gather(if val { &va } else { &tr }, idx)?;
        let b = idx.len() as f64;
        let (mut prev, mut o) = (os[0].clone(), os[1].clone());
        let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu)?;
        for k in 0..h {
            let (out, next) = step(&o, &prev, &acts[k], &os[k + 2])?;
            if k == 0 {
                let safe = t_dstd.broadcast_add(&inv_mask)?;
                let target = (&os[2] - &os[1])?.broadcast_sub(&t_dmean)?.broadcast_div(&safe)?;
                let e = (out - target)?.broadcast_mul(&t_mask)?.sqr()?.sum_all()?;
                loss = (loss + (e * (v.one_step / (b * n_phys)))?)?;
            }
            let e = (&next - &os[k + 2])?
                .broadcast_div(&t_std)?
                .broadcast_mul(&t_mask)?
                .sqr()?
                .sum_all()?;
            loss = (loss + (e / (b * n_phys * h as f64))?)?;
            prev = o;
            o = next;
        }
        Ok(loss)
    })?;
    // Held-out sums per original group and bucket.
    let mut out: [(Sums, usize); 3] = std::array::from_fn(|_| (vec![[0f64; 4]; PHYSICAL.len()], 0));
    let buckets = |e: usize, t0: usize| {
        [
            true,
            !d.fell[e] || t0 + h + BEFORE_FALL < d.actions[e].len(),
            d.steady[e],
        ]
    };
    let idx: Vec<usize> = (0..va.len()).collect();
    for chunk in idx.chunks(4096) {
        let (os, acts) = gather(&va, chunk)?;
        let first: Vec<f32> = os[1].flatten_all()?.to_vec1()?;
        let (mut prev, mut o) = (os[0].clone(), os[1].clone());
        // One estimator history per row, the data's frames up to t.
        let mut hist: Vec<_> = if v.estimate_rollout {
            chunk
                .iter()
                .map(|&i| {
                    let (e, t0) = va[i];
                    let mut st = est.state();
                    for t in t0.saturating_sub(gaitd_weights::obs::HISTORY - 1)..=t0 {
                        let mut f: [f32; OBS_DIM] = row(e, t)[..OBS_DIM].try_into().unwrap_or([0.0; OBS_DIM]);
                        est.push(&mut st, &mut f);
                    }
                    st
                })
                .collect()
        } else {
            Vec::new()
        };
        for k in 0..h {
            let (_, mut next) = step(&o, &prev, &acts[k], &os[k + 2])?;
            if v.estimate_rollout {
                let mut p: Vec<f32> = next.flatten_all()?.to_vec1()?;
                for (r, st) in hist.iter_mut().enumerate() {
                    let mut f: [f32; OBS_DIM] =
                        p[r * dim..r * dim + OBS_DIM].try_into().unwrap_or([0.0; OBS_DIM]);
                    est.push(st, &mut f);
                    p[r * dim + slot::BASE_LIN_VEL.start..r * dim + slot::BASE_LIN_VEL.end]
                        .copy_from_slice(&f[slot::BASE_LIN_VEL]);
                }
                next = tensor(p, chunk.len(), dim)?;
            }
            if k == 0 || k == h - 1 {
                let p: Vec<f32> = next.flatten_all()?.to_vec1()?;
                let t: Vec<f32> = os[k + 2].flatten_all()?.to_vec1()?;
                let col = if k == 0 { 0 } else { 2 };
                for (r, &i) in chunk.iter().enumerate() {
                    let (e, t0) = va[i];
                    let inb = buckets(e, t0);
                    for (g, (_, range)) in PHYSICAL.iter().enumerate() {
                        for j in range.clone() {
                            let at = r * dim + j;
                            let m = (((p[at] - t[at]) / std[j]) as f64).powi(2);
                            let z = (((first[at] - t[at]) / std[j]) as f64).powi(2);
                            for (b, &yes) in inb.iter().enumerate() {
                                if yes {
                                    out[b].0[g][col] += m;
                                    out[b].0[g][col + 1] += z;
                                }
                            }
                        }
                    }
                }
            }
            prev = o;
            o = next;
        }
        for &i in chunk {
            let (e, t0) = va[i];
            for (b, &yes) in buckets(e, t0).iter().enumerate() {
                out[b].1 += yes as usize;
            }
        }
    }
    Ok(out)
}

fn table(name: &str, s: &Sums, n: usize) -> String {
    let mut out = format!("| {name} |");
    let mut worst: f64 = 0.0;
    for ((_, r), g) in PHYSICAL.iter().zip(s) {
        let k = (n * r.len()).max(1) as f64;
        let ratio = (g[2] / k).sqrt() / (g[3] / k).sqrt().max(1e-12);
        worst = worst.max(ratio);
        let one = (g[0] / k).sqrt() / (g[1] / k).sqrt().max(1e-12);
        out += &format!(
            " {:.3} / {:.3} = **{ratio:.2}** (1 step {one:.2}) |",
            (g[2] / k).sqrt(),
            (g[3] / k).sqrt()
        );
    }
    out + &format!(" {worst:.2} | {n} |")
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        anyhow::bail!("usage: dynamics_inputs WEIGHTS DATA [EPOCHS]");
    }
    let (weights, data) = (Path::new(&args[1]), Path::new(&args[2]));
    let epochs: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(8);
    let d = gaitd_weights::load(weights).map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
    let expert = ExpertConfig::default();
    let seed = 2026;
    if !data.join("expert").exists() {
        let size = CollectSize {
            episodes: 48,
            episode_s: 14.0,
            episodes_per_shard: 8,
            segment_s: 4.0,
        };
        gaitd_expert::collect::collect_with(&data.join("expert"), &size, seed, &expert, &|_| None, 0.3)
            .map_err(anyhow::Error::msg)?;
    }
    if !data.join("clone").exists() {
        dagger::collect_clone(&data.join("clone"), &d, 24, 0.0, seed + 1, true)?;
    }
    // EXTRA=N: N more clone-driven episodes (half steady) with MPPI's action noise (σ 0.2)
    // on what is executed, for training only: more data where the planner goes.
    let extra: usize = std::env::var("EXTRA")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let extra_dir = data.join(format!("clone-noise-{extra}"));
    if extra > 0 && !extra_dir.exists() {
        dagger::collect_clone(&extra_dir, &d, extra, 0.2, seed + 2, false)?;
    }
    let est = Estimator::new(&d.estimator, &d.manifest.normalisation, gaitd_mlp::Kernel::best())?;
    let mut eps = Vec::new();
    let (mut train, mut val) = (Vec::new(), Vec::new());
    let extra_name = extra_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default()
        .to_string();
    let sources: Vec<&str> = if extra > 0 {
        vec!["expert", "clone", &extra_name]
    } else {
        vec!["expert", "clone"]
    };
    for (source, name) in sources.iter().enumerate() {
        let mut e = dataset::load(&data.join(name), source).with_context(|| name.to_string())?;
        anyhow::ensure!(
            e.iter()
                .all(|ep| ep.contact.len() == ep.len() && ep.height.len() == ep.len()),
            "{name}: the dataset does not record the feet's contacts and the trunk's position"
        );
        gaitd_train::frames::fill_episode_estimates(&est, &mut e);
        // A quarter of the clone's episodes, so that a few steady ones are held out.
        let share = [0.1, 0.25, 0.0][source];
        let (tr, va) = if source < 2 {
            gaitd_train::targets::split(e.len(), share, seed + source as u64)
        } else {
            ((0..e.len()).collect(), Vec::new())
        };
        train.extend(tr.iter().map(|i| i + eps.len()));
        val.extend(va.iter().map(|i| i + eps.len()));
        eps.extend(e);
    }
    // TRAIN_SHARE=x: train on the first share x of the training episodes of each source (the
    // held-out set stays), the same samples per epoch: how the error scales with data.
    if let Some(x) = std::env::var("TRAIN_SHARE")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        let mut kept = Vec::new();
        for source in 0..2 {
            let of: Vec<usize> = train
                .iter()
                .copied()
                .filter(|&i| eps[i].source == source)
                .collect();
            kept.extend(of.iter().take(((of.len() as f64 * x).round() as usize).max(1)));
        }
        train = kept;
    }
    let falls = eps.iter().filter(|e| e.fell).count();
    println!(
        "{} episodes ({} trained on, {} held out), {} ticks, {falls} end in a fall; {epochs} epochs of 150 000 samples, horizon {HORIZON}\n",
        eps.len(),
        train.len(),
        val.len(),
        eps.iter().map(|e| e.len()).sum::<usize>()
    );
    let base = Variant {
        name: "frame (today)",
        contacts: false,
        height: false,
        previous: false,
        true_velocity: false,
        domain: false,
        one_step: 1.0,
        hidden: [256, 128],
        weight_decay: 0.0,
        estimate_rollout: false,
    };
    let variants = [
        base,
        Variant {
            name: "+ contacts",
            contacts: true,
            ..base
        },
        Variant {
            name: "+ height",
            height: true,
            ..base
        },
        Variant {
            name: "+ contacts + height",
            contacts: true,
            height: true,
            ..base
        },
        Variant {
            name: "+ previous frame",
            previous: true,
            ..base
        },
        Variant {
            name: "true velocity",
            true_velocity: true,
            ..base
        },
        Variant {
            name: "+ domain (truth)",
            domain: true,
            ..base
        },
        Variant {
            name: "+ domain + previous frame",
            domain: true,
            previous: true,
            ..base
        },
        Variant {
            name: "+ all of the above",
            contacts: true,
            height: true,
            previous: true,
            domain: true,
            true_velocity: true,
            ..base
        },
        Variant {
            name: "open-loop loss only",
            one_step: 0.0,
            ..base
        },
        Variant {
            name: "hidden (512, 256)",
            hidden: [512, 256],
            ..base
        },
        Variant {
            name: "one-step term × 0.1",
            one_step: 0.1,
            ..base
        },
        Variant {
            name: "weight decay 0.1",
            weight_decay: 0.1,
            ..base
        },
        Variant {
            name: "weight decay 1.0",
            weight_decay: 1.0,
            ..base
        },
        Variant {
            name: "velocity slot: the estimator on the rolled-out frames",
            estimate_rollout: true,
            ..base
        },
    ];
    let only: Option<Vec<String>> = std::env::var("VARIANTS")
        .ok()
        .map(|s| s.split(',').map(String::from).collect());
    let head = format!(
        "| inputs | {} | worst | rows |\n|---|{}---|---|",
        PHYSICAL.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(" | "),
        "---|".repeat(PHYSICAL.len())
    );
    let mut tables: [Vec<String>; 3] = Default::default();
    for (i, v) in variants.iter().enumerate() {
        if only.as_ref().is_some_and(|o| !o.contains(&i.to_string())) {
            continue;
        }
        let data = build(&eps, *v);
        let opts = FitOptions {
            weight_decay: v.weight_decay,
            ..FitOptions::fresh(epochs, seed + 100)
        };
        let start = std::time::Instant::now();
        let res = run(&data, &train, &val, *v, &opts, &est)?;
        for (t, (s, n)) in tables.iter_mut().zip(&res) {
            t.push(table(v.name, s, *n));
        }
        eprintln!("{}: {:.0} s", v.name, start.elapsed().as_secs_f64());
        println!("{}\n{}\n", head, tables[0].last().unwrap());
    }
    for (b, t) in BUCKETS.iter().zip(&tables) {
        println!("## {HORIZON}-step open-loop RMS error / zero change (units of each slot's std), {b}\n\n{head}\n{}\n", t.join("\n"));
    }
    Ok(())
}
