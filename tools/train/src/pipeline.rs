//! `gaitd-train run`: collect → estimator → behaviour cloning → DAgger rounds → dynamics, reward, value →
//! export → report, into a new directory. Every stage is timed.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use gaitd_expert::collect::CollectSize;
use gaitd_expert::ExpertConfig;
use gaitd_mlp::Kernel;
use gaitd_planner::Estimator;
use gaitd_weights::obs::NUM_JOINTS;
use gaitd_weights::obs::{slot, OBS_DIM};
use gaitd_weights::{Dreamer, Network, Normalisation};
use rayon::prelude::*;
use serde::Serialize;

use crate::dagger::{self, Success};
use crate::dataset::{self, Episode};
use crate::mlp::FitOptions;
use crate::roles::{self, Corpus, DynamicsMetrics, PolicyMetrics, TermMetrics};
use crate::targets::{self, TERMS};

/// How much of everything: `full` is `make train`, `smoke` the test suite's seconds-long run.
#[derive(Debug, Clone, Serialize)]
pub struct Preset {
    pub name: String,
    pub seed: u64,
    pub hidden: Vec<usize>,
    pub expert_episodes: usize,
    pub episode_s: f64,
    pub segment_s: f64,
    /// Gaussian noise on the executed action of expert-driven episodes (the expert corrects).
    pub expert_noise: f64,
    pub dagger_rounds: usize,
    /// The expert's share of the executed action in the first round (halved each round).
    pub dagger_beta: f32,
    pub dagger_episodes: usize,
    pub dagger_episode_s: f64,
    pub policy_epochs: usize,
    pub dagger_epochs: usize,
    /// The estimator's epochs in a DAgger round (it trains on from the last round).
    pub dagger_estimator_epochs: usize,
    pub model_epochs: usize,
    pub batch: usize,
    /// Samples per epoch (0: all).
    pub samples_per_epoch: usize,
    pub patience: usize,
    pub horizon: usize,
    pub gamma: f32,
    pub holdout: f64,
    /// Closed-loop check per round: speeds of the named-gait grid, random gaits, window.
    pub check_speeds: Vec<f64>,
    /// How many of trot, pace, bound, pronk (in that order) the check runs.
    pub check_gaits: usize,
    pub check_random: usize,
    pub check_window_s: f64,
}

impl Preset {
    pub fn by_name(name: &str) -> Result<Preset> {
        let full = Preset {
            name: "full".into(),
            seed: 2026,
            hidden: gaitd_weights::PAPER_HIDDEN.to_vec(),
            expert_episodes: 48,
            episode_s: 14.0,
            segment_s: 4.0,
            expert_noise: 0.3,
            dagger_rounds: 8,
            dagger_beta: 0.5,
            dagger_episodes: 24,
            dagger_episode_s: 10.0,
            policy_epochs: 10,
            dagger_epochs: 4,
            dagger_estimator_epochs: 4,
            model_epochs: 8,
            batch: 512,
            samples_per_epoch: 150_000,
            patience: 3,
            horizon: 6,
            gamma: 0.99,
            holdout: 0.1,
            check_speeds: vec![0.5, 1.0, 1.5, 2.0],
            check_gaits: 4,
            check_random: 8,
            check_window_s: 3.0,
        };
        Ok(match name {
            "full" => full,
            "quick" => Preset {
                name: "quick".into(),
                expert_episodes: 24,
                episode_s: 16.0,
                dagger_rounds: 1,
                dagger_episodes: 12,
                policy_epochs: 6,
                dagger_epochs: 3,
                dagger_estimator_epochs: 3,
                model_epochs: 4,
                check_random: 4,
                ..full
            },
            "smoke" => Preset {
                name: "smoke".into(),
                hidden: vec![32, 16],
                expert_episodes: 3,
                episode_s: 1.5,
                segment_s: 0.5,
                dagger_rounds: 1,
                dagger_episodes: 2,
                dagger_episode_s: 1.0,
                policy_epochs: 1,
                dagger_epochs: 1,
                dagger_estimator_epochs: 1,
                model_epochs: 1,
                batch: 64,
                patience: 1,
                holdout: 0.34,
                check_speeds: vec![0.5],
                check_gaits: 1,
                check_random: 0,
                check_window_s: 0.3,
                ..full
            },
            other => bail!("unknown preset {other:?} (full, quick or smoke)"),
        })
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Stage {
    pub name: String,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DataSummary {
    pub source: String,
    pub episodes: usize,
    pub ticks: usize,
    pub falls: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Round {
    pub round: usize,
    pub policy: PolicyMetrics,
    pub success: Option<Success>,
}

/// Everything the report shows (`metrics.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    pub preset: Preset,
    pub cpu: String,
    pub data: Vec<DataSummary>,
    pub reward_scales: [f32; TERMS],
    pub fall_reward: [f32; TERMS],
    pub rounds: Vec<Round>,
    pub dynamics: DynamicsMetrics,
    pub reward: TermMetrics,
    pub value: TermMetrics,
    /// The estimator's fit on the expert data (held out), and its error on every held-out
    /// episode at the end (DAgger's states included): R² and RMS m/s of vx, vy, vz.
    pub estimator: TermMetrics,
    pub estimator_final_r2: Vec<f64>,
    pub estimator_final_rmse: Vec<f64>,
    pub stages: Vec<Stage>,
    pub total_s: f64,
}

struct Clock {
    stages: Vec<Stage>,
    at: Instant,
}

impl Clock {
    fn lap(&mut self, name: &str) {
        let s = self.at.elapsed().as_secs_f64();
        eprintln!("stage {name}: {s:.1} s");
        self.stages.push(Stage {
            name: name.into(),
            seconds: s,
        });
        self.at = Instant::now();
    }
}

fn fit_opts(p: &Preset, epochs: usize, lr: f64, seed: u64) -> FitOptions {
    FitOptions {
        max_epochs: epochs,
        batch: p.batch,
        lr,
        patience: p.patience,
        lr_halving: (epochs / 2).max(2),
        seed,
        samples_per_epoch: p.samples_per_epoch,
    }
}

fn summary(name: &str, eps: &[Episode]) -> DataSummary {
    DataSummary {
        source: name.into(),
        episodes: eps.len(),
        ticks: eps.iter().map(|e| e.len()).sum(),
        falls: eps.iter().filter(|e| e.fell).count(),
    }
}

/// A dreamer whose policy and estimator are these and whose normalisation is the corpus': the
/// clone as the planner crate runs it. The other three networks are placeholders of the right
/// shape.
fn clone_dreamer(p: &Preset, c: &Corpus, policy: &Network, estimator: &Network) -> Result<Dreamer> {
    let mut d = gaitd_weights::random(p.seed, &p.hidden)?;
    d.manifest.normalisation = normalisation(c);
    d.policy = policy.clone();
    d.estimator = estimator.clone();
    Ok(d)
}

fn normalisation(c: &Corpus) -> Normalisation {
    Normalisation {
        obs_mean: c.mean.to_vec(),
        obs_std: c.std.to_vec(),
    }
}

fn fill_estimates(est: &Estimator, episodes: &mut [Episode]) {
    episodes
        .par_iter_mut()
        .for_each(|e| crate::frames::fill_estimates(est, &mut e.frames));
}

pub fn run(out: &Path, p: &Preset, expert: &ExpertConfig) -> Result<Metrics> {
    if out.exists() {
        bail!(
            "{} exists: a training run writes a new directory (it never overwrites weights)",
            out.display()
        );
    }
    let t0 = Instant::now();
    let mut clock = Clock {
        stages: Vec::new(),
        at: Instant::now(),
    };
    std::fs::create_dir_all(out.join("checkpoints")).with_context(|| format!("{}", out.display()))?;
    let space = gaitd_expert::action_space::ActionSpace::default();
    let q_nominal: [f32; NUM_JOINTS] = space.q_nominal.map(|v| v as f32);
    let clip = space.clip as f32;

    // 1. Expert-driven data.
    let size = CollectSize {
        episodes: p.expert_episodes,
        episode_s: p.episode_s,
        episodes_per_shard: 8,
        segment_s: p.segment_s,
    };
    let dir = out.join("data/expert");
    gaitd_expert::collect::collect_with(&dir, &size, p.seed, expert, &|_| None, p.expert_noise)
        .map_err(anyhow::Error::msg)?;
    let mut episodes = dataset::load(&dir, 0, &q_nominal, clip)?;
    let mut data = vec![summary("expert", &episodes)];
    clock.lap("collect expert data");

    // 2. The estimator on the expert's data, then every frame completed with its estimate.
    let (train, val) = targets::split(episodes.len(), p.holdout, targets::split_seed(p.seed, 0));
    let corpus = Corpus::new(std::mem::take(&mut episodes), train, val);
    let ck = |n: &str| out.join("checkpoints").join(format!("{n}.safetensors"));
    let mut estimator_state = roles::EstimatorNet::new(&p.hidden)?;
    let (mut estimator_net, estimator_fit) = roles::train_estimator(
        &corpus,
        &mut estimator_state,
        &fit_opts(p, p.model_epochs, 1e-3, p.seed + 50),
        Some(&ck("estimator")),
    )?;
    let mut estimator = Estimator::new(&estimator_net, &normalisation(&corpus), Kernel::best())?;
    let before = (corpus.mean, corpus.std);
    let Corpus {
        mut episodes,
        train,
        val,
        ..
    } = corpus;
    fill_estimates(&estimator, &mut episodes);
    let mut corpus = Corpus::new(episodes, train, val);
    // Only the estimate's own statistics may change: the estimator read the others.
    let others_same = (0..OBS_DIM)
        .filter(|j| !slot::BASE_LIN_VEL.contains(j))
        .all(|j| corpus.mean[j] == before.0[j] && corpus.std[j] == before.1[j]);
    if !others_same {
        bail!("filling in the estimates changed the other slots' normalisation");
    }
    eprintln!(
        "estimator: held-out R² vx {:.3} vy {:.3} vz {:.3}, RMS {:.3} {:.3} {:.3} m/s",
        estimator_fit.r2[0],
        estimator_fit.r2[1],
        estimator_fit.r2[2],
        estimator_fit.rmse[0],
        estimator_fit.rmse[1],
        estimator_fit.rmse[2]
    );
    clock.lap("estimator");

    // 3. Behaviour cloning.
    let policy_net = roles::PolicyNet::new(&p.hidden)?;
    let (mut policy, pm) = roles::train_policy(
        &corpus,
        &policy_net,
        &fit_opts(p, p.policy_epochs, 1e-3, p.seed),
        Some(&ck("policy-0")),
    )?;
    clock.lap("behaviour cloning");
    let specs = dagger::check_specs(
        p.check_gaits,
        &p.check_speeds,
        p.check_random,
        p.check_window_s,
        p.seed + 1000,
    );
    let expert_check = dagger::expert_results(&specs)?;
    let check = |policy: &Network,
                 estimator: &Network,
                 corpus: &Corpus,
                 round: usize|
     -> Result<Option<Success>> {
        if specs.is_empty() {
            return Ok(None);
        }
        let d = clone_dreamer(p, corpus, policy, estimator)?;
        let s = dagger::success(&d, &specs, &expert_check)?;
        eprintln!(
            "round {round}: the clone stayed up in {}/{} cells the expert stayed up in; vx error {:.3} (expert {:.3}) m/s where both did",
            s.clone_up, s.expert_up, s.clone_vx_err, s.expert_vx_err
        );
        Ok(Some(s))
    };
    let mut rounds = vec![Round {
        round: 0,
        success: check(&policy, &estimator_net, &corpus, 0)?,
        policy: pm,
    }];
    clock.lap("closed-loop check 0");

    // 4. DAgger: the clone drives, the expert labels; aggregate and train on.
    for r in 1..=p.dagger_rounds {
        let d = clone_dreamer(p, &corpus, &policy, &estimator_net)?;
        let model = dagger::model(&d)?;
        let dir = out.join(format!("data/dagger-{r}"));
        let size = CollectSize {
            episodes: p.dagger_episodes,
            episode_s: p.dagger_episode_s,
            episodes_per_shard: 8,
            segment_s: p.segment_s,
        };
        // β halves each round: the expert's share keeps the robot up long enough to visit the
        // states the clone drifts into.
        let beta = p.dagger_beta * 0.5f32.powi(r as i32 - 1);
        let make = |_: usize| -> Option<Box<dyn gaitd_expert::episode::Learner>> {
            Some(Box::new(dagger::Clone::mixed(model.clone(), &d, beta)))
        };
        gaitd_expert::collect::collect_with(&dir, &size, p.seed + r as u64, expert, &make, 0.0)
            .map_err(anyhow::Error::msg)?;
        let new = dataset::load(&dir, r, &q_nominal, clip)?;
        data.push(summary(&format!("dagger-{r}"), &new));
        corpus = corpus.extend(new, p.holdout, targets::split_seed(p.seed, r));
        clock.lap(&format!("dagger {r} rollouts"));
        // The estimator trains on the clone's states too (it reads frames without its own
        // slot), then every frame gets its new estimate, so the policy trains on what it
        // will be given.
        let opts = fit_opts(p, p.dagger_estimator_epochs, 5e-4, p.seed + 50 + r as u64);
        let (net, _) = roles::train_estimator(&corpus, &mut estimator_state, &opts, Some(&ck("estimator")))?;
        estimator_net = net;
        estimator = Estimator::new(&estimator_net, &normalisation(&corpus), Kernel::best())?;
        fill_estimates(&estimator, &mut corpus.episodes);
        corpus.renormalise();
        clock.lap(&format!("dagger {r} estimator"));
        let opts = fit_opts(p, p.dagger_epochs, 5e-4, p.seed + r as u64);
        let (next, pm) = roles::train_policy(&corpus, &policy_net, &opts, Some(&ck(&format!("policy-{r}"))))?;
        policy = next;
        clock.lap(&format!("dagger {r} training"));
        rounds.push(Round {
            round: r,
            success: check(&policy, &estimator_net, &corpus, r)?,
            policy: pm,
        });
        clock.lap(&format!("closed-loop check {r}"));
    }

    // 5. The planner's models, on everything.
    let train_eps: Vec<&Episode> = corpus.train.iter().map(|&i| &corpus.episodes[i]).collect();
    let raw: Vec<[f32; TERMS]> = train_eps
        .iter()
        .flat_map(|e| (0..e.len().saturating_sub(1)).map(move |t| targets::reward(e, t)))
        .collect();
    let (_, scales) = targets::moments(raw.iter().copied(), 1e-9);
    let fall_reward = worst(&raw, &scales);
    let horizon_cut = (0.01f32.ln() / p.gamma.ln()).ceil() as usize;
    let ret = targets::returns(&corpus.episodes, &scales, p.gamma, &fall_reward, horizon_cut);
    let opts = fit_opts(p, p.model_epochs, 1e-3, p.seed + 100);
    let (dynamics, dm) = roles::train_dynamics(&corpus, &p.hidden, p.horizon, &opts, Some(&ck("dynamics")))?;
    clock.lap("dynamics");
    let (reward, rm) = roles::train_reward(&corpus, &ret, &p.hidden, &opts, Some(&ck("reward")))?;
    clock.lap("reward");
    let (value, vm) = roles::train_value(&corpus, &ret, &p.hidden, &opts, Some(&ck("value")))?;
    clock.lap("value");

    // 6. Export and report.
    let (final_r2, final_rmse) = roles::estimate_error(&corpus);
    let mut metrics = Metrics {
        preset: p.clone(),
        cpu: crate::report::cpu(),
        data,
        reward_scales: scales,
        fall_reward,
        rounds,
        dynamics: dm,
        reward: rm,
        value: vm,
        estimator: estimator_fit,
        estimator_final_r2: final_r2,
        estimator_final_rmse: final_rmse,
        stages: Vec::new(),
        total_s: 0.0,
    };
    let weights = out.join("weights");
    crate::export::write(
        &weights,
        p,
        &corpus,
        &metrics,
        [&policy, &dynamics, &reward, &value, &estimator_net],
    )?;
    clock.lap("export");
    metrics.stages = clock.stages.clone();
    metrics.total_s = t0.elapsed().as_secs_f64();
    crate::report::write(&out.join("report"), &metrics)?;
    Ok(metrics)
}

/// The 1st percentile of each scaled term: what a fallen robot is charged per tick.
fn worst(raw: &[[f32; TERMS]], scales: &[f32; TERMS]) -> [f32; TERMS] {
    std::array::from_fn(|i| {
        let mut v: Vec<f32> = raw
            .iter()
            .map(|r| r[i] / scales[i])
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            return -1.0;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 100]
    })
}

pub fn default_out() -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from(format!("target/train/run-{secs}"))
}
