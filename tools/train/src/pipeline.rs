//! `gaitd-train run`: collect → estimator → behaviour cloning → DAgger rounds → dynamics, reward, value →
//! export → report, into a new directory. Every stage is timed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use gaitd_expert::collect::CollectSize;
use gaitd_expert::ExpertConfig;
use gaitd_mlp::Kernel;
use gaitd_planner::Estimator;
use gaitd_weights::obs::{slot, OBS_DIM};
use gaitd_weights::{Dreamer, Network, Normalisation};
use serde::{Deserialize, Serialize};

use crate::dagger::{self, Success};
use crate::dataset::{self, Episode};
use crate::mlp::FitOptions;
use crate::roles::{self, Corpus, DynamicsMetrics, PolicyMetrics, TermMetrics};
use crate::targets::{self, TERMS};

/// How much of everything: `full` is `make train`, `smoke` the test suite's seconds-long run.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    /// How many of each round's episodes are steady (`gaitd_expert::collect::steady`: nominal
    /// robot and ground, one gait and speed held), the closed-loop checks' conditions.
    #[serde(default)]
    pub dagger_steady_episodes: usize,
    /// The first round with steady episodes (earlier rounds have none).
    #[serde(default)]
    pub dagger_steady_from: usize,
    pub dagger_episode_s: f64,
    pub policy_epochs: usize,
    pub dagger_epochs: usize,
    /// After the last round: the policy trains on the whole aggregate this many epochs more
    /// (no new rollouts; 0: none).
    #[serde(default)]
    pub final_policy_epochs: usize,
    /// The final fit starts from fresh parameters (classic DAgger: one fit on the aggregate)
    /// instead of training on.
    #[serde(default)]
    pub final_policy_fresh: bool,
    /// AdamW weight decay of every policy fit.
    #[serde(default)]
    pub policy_weight_decay: f64,
    /// Gaussian noise (units of each slot's std) on the physical slots of the policy's
    /// training inputs; the grounded slots (command, gait, clock, actions) stay exact.
    #[serde(default)]
    pub policy_input_noise: f32,
    /// The estimator's epochs in a DAgger round (it trains on from the last round; reports of
    /// runs from before it was its own field read 0).
    #[serde(default)]
    pub dagger_estimator_epochs: usize,
    /// After the rounds and the final fit: episodes the final clone drives without the
    /// expert's labels (its MPC does not run: about four times a labelled round's ticks per
    /// second), half of them steady, for the planner's models only (0: none).
    #[serde(default)]
    pub model_data_episodes: usize,
    /// Gaussian noise (action units) on what those episodes execute.
    #[serde(default)]
    pub model_data_noise: f64,
    /// Under a deadline: the most seconds their collection may take; the DAgger rounds stop
    /// early enough to leave them.
    #[serde(default)]
    pub model_data_s: f64,
    pub model_epochs: usize,
    /// The planner's models' learning rate (AdamW, halved every half of `model_epochs`); lower
    /// for models trained on from others (`refit --models-from`). 1e-3 in a file without it.
    #[serde(default = "default_model_lr")]
    pub model_lr: f64,
    /// Weights of the dynamics' loss per physical slot group (`roles::PHYSICAL`'s names; a
    /// group not named weighs 1): a group the planner's rollouts need more can count more
    /// than its share of slots gives it.
    #[serde(default)]
    pub dynamics_group_weights: BTreeMap<String, f32>,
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

fn default_model_lr() -> f64 {
    1e-3
}

impl Preset {
    /// A named preset, or a preset file (TOML with every field of `Preset`; how the
    /// experiments under `results/experiments/` name their recipes).
    pub fn load(name_or_file: &str) -> Result<Preset> {
        if !name_or_file.ends_with(".toml") {
            return Preset::by_name(name_or_file);
        }
        let text = std::fs::read_to_string(name_or_file).with_context(|| name_or_file.to_string())?;
        let p: Preset = toml::from_str(&text).with_context(|| name_or_file.to_string())?;
        p.validate().with_context(|| name_or_file.to_string())?;
        Ok(p)
    }

    fn validate(&self) -> Result<()> {
        let checks: [(&str, bool, &str); 9] = [
            (
                "hidden",
                !self.hidden.is_empty() && !self.hidden.contains(&0),
                "non-empty, every size > 0",
            ),
            ("batch", self.batch > 0, "> 0"),
            (
                "dagger_steady_episodes",
                self.dagger_steady_episodes <= self.dagger_episodes,
                "<= dagger_episodes",
            ),
            ("patience", self.patience > 0, "> 0"),
            ("horizon", self.horizon > 0, "> 0"),
            ("holdout", self.holdout > 0.0 && self.holdout < 1.0, "in (0, 1)"),
            ("gamma", self.gamma > 0.0 && self.gamma < 1.0, "in (0, 1)"),
            (
                "policy_weight_decay",
                self.policy_weight_decay.is_finite() && self.policy_weight_decay >= 0.0,
                ">= 0",
            ),
            (
                "policy_input_noise",
                self.policy_input_noise.is_finite() && self.policy_input_noise >= 0.0,
                ">= 0",
            ),
        ];
        for (field, ok, want) in checks {
            if !ok {
                bail!("preset field {field} must be {want}");
            }
        }
        for (field, v) in [
            ("expert_noise", self.expert_noise),
            ("model_data_noise", self.model_data_noise),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                bail!("preset field {field} must be in [0, 1]");
            }
        }
        if !(self.model_data_s.is_finite() && self.model_data_s >= 0.0) {
            bail!("preset field model_data_s must be >= 0");
        }
        if !(self.model_lr.is_finite() && self.model_lr > 0.0 && self.model_lr <= 1.0) {
            bail!("preset field model_lr must be in (0, 1]");
        }
        roles::dynamics_loss_weights(&self.dynamics_group_weights)
            .context("preset field dynamics_group_weights")?;
        Ok(())
    }

    /// The seconds the rounds leave for the model-data stage under a deadline.
    fn model_data_reserve_s(&self) -> f64 {
        if self.model_data_episodes > 0 {
            self.model_data_s
        } else {
            0.0
        }
    }

    pub fn by_name(name: &str) -> Result<Preset> {
        let full = Preset {
            name: "full".into(),
            seed: 2026,
            hidden: gaitd_weights::PAPER_HIDDEN.to_vec(),
            expert_episodes: 48,
            episode_s: 14.0,
            segment_s: 4.0,
            expert_noise: 0.3,
            // Measured (results/experiments/steady-rounds/), through the real processes: round 8
            // kept 12 of 14 named cells and 65 of 100 random gaits up; 4 rounds more with half
            // the episodes steady 13 and 77 (without them 12 and 72); 8 more 14 and 85. Steady
            // from round 1: 10 rounds 14 and 71, 14 rounds 13 and 77 (experiments/steady-from-1/).
            dagger_rounds: 16,
            dagger_beta: 0.5,
            dagger_episodes: 24,
            dagger_steady_episodes: 12,
            dagger_steady_from: 9,
            dagger_episode_s: 10.0,
            policy_epochs: 10,
            dagger_epochs: 4,
            // Measured: 12 more epochs on the aggregate (from round 8's parameters) or 20 from
            // fresh ones kept fewer cells up than the last round (results/experiments/).
            final_policy_epochs: 0,
            final_policy_fresh: false,
            policy_weight_decay: 0.0,
            policy_input_noise: 0.0,
            // 4 and 24 in the committed chain; 2 and 16 fit `make train` in an hour (one pass:
            // 50.7 min, tools/train/results/make-train/).
            dagger_estimator_epochs: 2,
            // Measured (results/experiments/dynamics-inputs/): 1 000 such episodes (2.4 M ticks,
            // 9 min) beside 148 k labelled took the dynamics' 6-step body-rate error from 0.60
            // to 0.51 of zero change; beside the hour's 650 k labelled, 822 k changed the
            // labelled held-out errors by under 0.01 (results/make-train/) and the errors on
            // their own held-out episodes by 5-9 % (results/experiments/planner-models/).
            // MPPI's σ.
            model_data_episodes: 480,
            model_data_noise: 0.2,
            model_data_s: 300.0,
            // 40 take every 6-step error down 10-17 % more (results/experiments/planner-models/)
            // but 15 min more than the hour leaves on the slower machine.
            model_epochs: 16,
            model_lr: default_model_lr(),
            dynamics_group_weights: BTreeMap::new(),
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
                dagger_steady_episodes: 6,
                dagger_steady_from: 0,
                policy_epochs: 6,
                dagger_epochs: 3,
                final_policy_epochs: 0,
                dagger_estimator_epochs: 3,
                model_data_episodes: 48,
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
                dagger_steady_episodes: 1,
                dagger_steady_from: 0,
                dagger_episode_s: 1.0,
                policy_epochs: 1,
                dagger_epochs: 1,
                final_policy_epochs: 1,
                dagger_estimator_epochs: 1,
                model_data_episodes: 2,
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
            other => bail!("unknown preset {other:?} (full, quick, smoke or a .toml file)"),
        })
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stage {
    pub name: String,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DataSummary {
    pub source: String,
    pub episodes: usize,
    pub ticks: usize,
    pub falls: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Round {
    pub round: usize,
    /// The final fit on the aggregate: this round collected no new data.
    #[serde(default)]
    pub final_fit: bool,
    pub policy: PolicyMetrics,
    pub success: Option<Success>,
}

/// Everything the report shows (`metrics.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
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
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::vec")]
    pub estimator_final_r2: Vec<f64>,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::vec")]
    pub estimator_final_rmse: Vec<f64>,
    pub stages: Vec<Stage>,
    pub total_s: f64,
    /// Set by `refit`: the name of the run whose data and DAgger rounds these models were
    /// fitted on again.
    #[serde(default)]
    pub refit_of: Option<String>,
    /// How many of the rounds refits added (`refit --rounds`), over every refit in the chain.
    #[serde(default)]
    pub rounds_added: usize,
    /// Set by a run with a deadline (`run --deadline`, as `make train` runs it).
    #[serde(default)]
    pub deadline: Option<DeadlineStop>,
    /// Set by `refit --policy-of`: the weights whose policy, estimator and normalisation were
    /// kept, and their own training summary.
    #[serde(default)]
    pub policy_of: Option<PolicyOf>,
    /// Set by `refit --models-from RUN`: the run whose checkpoints the dynamics, reward and
    /// value trained on from.
    #[serde(default)]
    pub models_from: Option<String>,
}

/// The weights a refit kept the policy of (`refit --policy-of DIR`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyOf {
    /// DIR as given.
    pub weights: String,
    /// Their manifest's training summary, carried into the new one.
    pub training: Option<gaitd_weights::TrainingSpec>,
}

/// What a deadline did to a run: the DAgger rounds it ran of the preset's.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DeadlineStop {
    /// Unix seconds.
    pub at: u64,
    pub rounds_run: usize,
    pub rounds_planned: usize,
    /// The planner's models whose fits the deadline ended early (dynamics, reward, value).
    #[serde(default)]
    pub fits_cut: Vec<String>,
}

/// The stages after the DAgger rounds (the planner's models, export, report), in rounds of the
/// last one's time: measured 3.4 and 3.7 in two `full` passes on the Zen 3
/// (results/make-train/), rounded up for the margin.
const TAIL_IN_ROUNDS: f64 = 4.0;

/// Whether one more DAgger round and the stages after the rounds fit in the `left_s` seconds
/// before the deadline, judged by the last round's time, `reserve_s` of them kept for the
/// model data.
fn another_round_fits(left_s: f64, last_round_s: f64, reserve_s: f64) -> bool {
    left_s - reserve_s >= last_round_s * (1.0 + TAIL_IN_ROUNDS)
}

/// When each of the planner's models must stop fitting (reward, value, dynamics: the cheap
/// fits first, so a short tail cuts the dynamics' epochs, not theirs), of the `left_s` seconds
/// before the deadline. Measured on the AMD EPYC family 23 with the model data: reward 5.6 s
/// and value 5.2 s an epoch (16 and about 9 epochs: 10 and 5 % of the 950 s the fits had),
/// the dynamics 44-56 s an epoch and then 147 s of held-out scoring, which the last 15 % keep.
fn model_fit_ends(now: Instant, left_s: f64) -> [Instant; 3] {
    [0.12, 0.2, 0.85].map(|share| now + std::time::Duration::from_secs_f64(left_s * share))
}

fn seconds_left(deadline: SystemTime) -> f64 {
    deadline
        .duration_since(SystemTime::now())
        .map_or(0.0, |d| d.as_secs_f64())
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
        weight_decay: 0.0,
        stop_at: None,
        keep_start: false,
    }
}

/// The policy's fits: the preset's weight decay (its input noise goes to `train_policy`).
fn policy_opts(p: &Preset, epochs: usize, lr: f64, seed: u64) -> FitOptions {
    FitOptions {
        weight_decay: p.policy_weight_decay,
        ..fit_opts(p, epochs, lr, seed)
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

impl Clock {
    /// The clock of a run or refit into `out`, which must not exist yet (nothing is ever
    /// overwritten).
    fn start(out: &Path, what: &str) -> Result<(Instant, Clock)> {
        if out.exists() {
            bail!(
                "{} exists: a {what} writes a new directory (it never overwrites weights)",
                out.display()
            );
        }
        let clock = Clock {
            stages: Vec::new(),
            at: Instant::now(),
        };
        Ok((Instant::now(), clock))
    }
}

/// The whole pipeline into `out`. With a `deadline`, the DAgger rounds after the first stop
/// where one more and the stages after them would not end before it (the report says so).
pub fn run(out: &Path, p: &Preset, expert: &ExpertConfig, deadline: Option<SystemTime>) -> Result<Metrics> {
    let (t0, mut clock) = Clock::start(out, "training run")?;
    std::fs::create_dir_all(out.join("checkpoints")).with_context(|| format!("{}", out.display()))?;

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
    let mut episodes = dataset::load(&dir, 0)?;
    let data = vec![summary("expert", &episodes)];
    clock.lap("collect expert data");

    // 2. The estimator on the expert's data, then every frame completed with its estimate.
    let (train, val) = targets::split(episodes.len(), p.holdout, targets::split_seed(p.seed, 0));
    let corpus = Corpus::new(std::mem::take(&mut episodes), train, val);
    let ck = |n: &str| out.join("checkpoints").join(format!("{n}.safetensors"));
    let mut estimator_state = roles::EstimatorNet::new(&p.hidden)?;
    let (estimator_net, estimator_fit) = roles::train_estimator(
        &corpus,
        &mut estimator_state,
        &fit_opts(p, p.model_epochs, 1e-3, p.seed + 50),
        0.0,
        Some(&ck("estimator")),
    )?;
    let estimator = Estimator::new(&estimator_net, &normalisation(&corpus), Kernel::best())?;
    let before = (corpus.mean, corpus.std);
    let Corpus {
        mut episodes,
        train,
        val,
        ..
    } = corpus;
    crate::frames::fill_episode_estimates(&estimator, &mut episodes);
    let corpus = Corpus::new(episodes, train, val);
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
    let (policy, pm) = roles::train_policy(
        &corpus,
        &policy_net,
        &policy_opts(p, p.policy_epochs, 1e-3, p.seed),
        p.policy_input_noise,
        Some(&ck("policy-0")),
    )?;
    clock.lap("behaviour cloning");
    let check = Check::new(p)?;
    let rounds = vec![Round {
        round: 0,
        final_fit: false,
        success: check.run(p, &corpus, &policy, &estimator_net, 0)?,
        policy: pm,
    }];
    clock.lap("closed-loop check 0");

    // 4. DAgger: the clone drives, the expert labels; aggregate and train on.
    let mut l = Learning {
        corpus,
        policy_net,
        policy,
        estimator_state,
        estimator_net,
        data,
        rounds,
    };
    let mut last_round_s = 0.0;
    for r in 1..=p.dagger_rounds {
        if let Some(at) = deadline {
            if r > 1 && !another_round_fits(seconds_left(at), last_round_s, p.model_data_reserve_s()) {
                eprintln!(
                    "deadline: {} of {} DAgger rounds ({last_round_s:.0} s the last; the stages after the rounds take about {TAIL_IN_ROUNDS} rounds' time and {:.0} s of model data)",
                    r - 1,
                    p.dagger_rounds,
                    p.model_data_reserve_s()
                );
                break;
            }
        }
        let t = Instant::now();
        dagger_round(out, p, expert, r, &mut l, &check, &mut clock)?;
        last_round_s = t.elapsed().as_secs_f64();
    }
    // Round 0 is the cloning; every other entry so far is a DAgger round that ran.
    let rounds_run = l.rounds.len() - 1;
    let so_far = SoFar {
        estimator: estimator_fit,
        stages: Vec::new(),
        seconds: 0.0,
        refit_of: None,
        rounds_added: 0,
        policy_of: None,
        models_from: None,
        deadline: deadline.map(|at| DeadlineStop {
            at: at.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()),
            rounds_run,
            rounds_planned: p.dagger_rounds,
            fits_cut: Vec::new(),
        }),
    };
    finish(out, p, expert, l, so_far, &check, clock, t0, deadline, true)
}

/// What the DAgger rounds carry from one round to the next.
struct Learning {
    corpus: Corpus,
    policy_net: roles::PolicyNet,
    policy: Network,
    estimator_state: roles::EstimatorNet,
    estimator_net: Network,
    data: Vec<DataSummary>,
    rounds: Vec<Round>,
}

/// The number of the next round or final fit: on from the last (round 0 is the cloning), so
/// that a refit's rounds and checkpoints go on from its run's.
fn next_round(rounds: &[Round]) -> usize {
    rounds.iter().map(|r| r.round + 1).max().unwrap_or(0)
}

/// DAgger round `r`: the clone drives (the expert's share β halving each round), the expert
/// labels; the episodes join the corpus, the estimator and then the policy train on, and the
/// check runs.
fn dagger_round(
    out: &Path,
    p: &Preset,
    expert: &ExpertConfig,
    r: usize,
    l: &mut Learning,
    check: &Check,
    clock: &mut Clock,
) -> Result<()> {
    let ck = |n: &str| out.join("checkpoints").join(format!("{n}.safetensors"));
    let d = clone_dreamer(p, &l.corpus, &l.policy, &l.estimator_net)?;
    let model = dagger::model(&d)?;
    let dir = out.join(format!("data/dagger-{r}"));
    // Episode ids and the split follow the data's position (a refit's rounds come after the
    // run's model data), the name and seeds the round's number.
    let source = l.data.len();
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
    let opts = gaitd_expert::collect::CollectOptions {
        make_learner: Some(&make),
        steady: if r >= p.dagger_steady_from {
            p.dagger_steady_episodes
        } else {
            0
        },
        ..Default::default()
    };
    gaitd_expert::collect::collect_opts(&dir, &size, p.seed + r as u64, expert, &opts)
        .map_err(anyhow::Error::msg)?;
    let new = dataset::load(&dir, source)?;
    l.data.push(summary(&format!("dagger-{r}"), &new));
    l.corpus
        .extend(new, p.holdout, targets::split_seed(p.seed, source));
    clock.lap(&format!("dagger {r} rollouts"));
    // The estimator trains on the clone's states too (it reads frames without its own slot),
    // then every frame gets its new estimate, so the policy trains on what it will be given.
    let opts = fit_opts(p, p.dagger_estimator_epochs, 5e-4, p.seed + 50 + r as u64);
    let (net, _) = roles::train_estimator(
        &l.corpus,
        &mut l.estimator_state,
        &opts,
        0.0,
        Some(&ck("estimator")),
    )?;
    l.estimator_net = net;
    let estimator = Estimator::new(&l.estimator_net, &normalisation(&l.corpus), Kernel::best())?;
    crate::frames::fill_episode_estimates(&estimator, &mut l.corpus.episodes);
    l.corpus.renormalise();
    clock.lap(&format!("dagger {r} estimator"));
    let opts = policy_opts(p, p.dagger_epochs, 5e-4, p.seed + r as u64);
    let (next, pm) = roles::train_policy(
        &l.corpus,
        &l.policy_net,
        &opts,
        p.policy_input_noise,
        Some(&ck(&format!("policy-{r}"))),
    )?;
    l.policy = next;
    clock.lap(&format!("dagger {r} training"));
    l.rounds.push(Round {
        round: r,
        final_fit: false,
        success: check.run(p, &l.corpus, &l.policy, &l.estimator_net, r)?,
        policy: pm,
    });
    clock.lap(&format!("closed-loop check {r}"));
    Ok(())
}

/// The closed-loop check of the clone after each round: its episodes and the expert's
/// results on them, run once.
struct Check {
    specs: Vec<(String, gaitd_expert::episode::EpisodeSpec)>,
    expert: Vec<gaitd_expert::episode::EpisodeResult>,
}

impl Check {
    fn new(p: &Preset) -> Result<Check> {
        let specs = dagger::check_specs(
            p.check_gaits,
            &p.check_speeds,
            p.check_random,
            p.check_window_s,
            p.seed + 1000,
        );
        let expert = dagger::expert_results(&specs)?;
        Ok(Check { specs, expert })
    }

    /// No check: `run` gives `None`.
    fn none() -> Check {
        Check {
            specs: Vec::new(),
            expert: Vec::new(),
        }
    }

    fn run(
        &self,
        p: &Preset,
        corpus: &Corpus,
        policy: &Network,
        estimator: &Network,
        round: usize,
    ) -> Result<Option<Success>> {
        if self.specs.is_empty() {
            return Ok(None);
        }
        let d = clone_dreamer(p, corpus, policy, estimator)?;
        let s = dagger::success(&d, &self.specs, &self.expert)?;
        eprintln!(
            "round {round}: the clone stayed up in {}/{} cells the expert stayed up in; vx error {:.3} (expert {:.3}) m/s where both did",
            s.clone_up, s.expert_up, s.clone_vx_err, s.expert_vx_err
        );
        Ok(Some(s))
    }
}

/// Episodes per dataset of the model-data stage: under a deadline it stops between them.
const MODEL_DATA_CHUNK: usize = 48;

/// The model-data stage: `p.model_data_episodes` episodes that `clone` drives without labels,
/// in datasets `data/model-R` numbered on from the data sources (R is each one's index, as a
/// round's, so a refit splits them the same way), each added to `corpus` with the estimator's
/// estimates filled in. With `until`, no dataset starts that the last one's time says would
/// end after it.
fn collect_model_data(
    out: &Path,
    p: &Preset,
    expert: &ExpertConfig,
    clone: &Dreamer,
    corpus: &mut Corpus,
    data: &mut Vec<DataSummary>,
    until: Option<Instant>,
) -> Result<()> {
    let estimator = Estimator::new(&clone.estimator, &clone.manifest.normalisation, Kernel::best())?;
    let (mut done, mut last_s) = (0, 0.0);
    while done < p.model_data_episodes {
        if let Some(u) = until {
            if Instant::now() + std::time::Duration::from_secs_f64(last_s) > u {
                eprintln!(
                    "deadline: {done} of {} model-data episodes ({:.0} s allowed)",
                    p.model_data_episodes, p.model_data_s
                );
                break;
            }
        }
        let t = Instant::now();
        let r = data.len();
        let size = CollectSize {
            episodes: (p.model_data_episodes - done).min(MODEL_DATA_CHUNK),
            episode_s: p.dagger_episode_s,
            episodes_per_shard: 8,
            segment_s: p.segment_s,
        };
        let source = format!("model-{r}");
        let dir = out.join("data").join(&source);
        dagger::collect_clone_sized(
            &dir,
            clone,
            &size,
            p.model_data_noise,
            p.seed + 7000 + r as u64,
            false,
            expert,
        )?;
        let mut new = dataset::load(&dir, r)?;
        crate::frames::fill_episode_estimates(&estimator, &mut new);
        data.push(summary(&source, &new));
        corpus.extend(new, p.holdout, targets::split_seed(p.seed, r));
        done += size.episodes;
        last_s = t.elapsed().as_secs_f64();
    }
    Ok(())
}

/// What the stages before `finish` measured (from this run, or from the run `refit` fits on).
struct SoFar {
    estimator: TermMetrics,
    stages: Vec<Stage>,
    seconds: f64,
    refit_of: Option<String>,
    rounds_added: usize,
    deadline: Option<DeadlineStop>,
    policy_of: Option<PolicyOf>,
    /// `refit --models-from`: what the models start from.
    models_from: Option<roles::ModelsFrom>,
}

/// The stages after the DAgger rounds, shared by `run` and `refit`: the policy's final fit on
/// the aggregate, the model data (if `model_data`), the planner's models on everything, export
/// and report. With a `deadline`, the model data takes at most its preset seconds and the
/// planner's models stop fitting at their shares of the time left.
#[allow(clippy::too_many_arguments)]
fn finish(
    out: &Path,
    p: &Preset,
    expert: &ExpertConfig,
    l: Learning,
    mut so_far: SoFar,
    check: &Check,
    mut clock: Clock,
    t0: Instant,
    deadline: Option<SystemTime>,
    model_data: bool,
) -> Result<Metrics> {
    let Learning {
        mut corpus,
        policy_net,
        mut policy,
        estimator_net,
        mut data,
        mut rounds,
        ..
    } = l;
    let ck = |n: &str| out.join("checkpoints").join(format!("{n}.safetensors"));
    // 5. The policy on the whole aggregate once more: every round so far trained a few epochs
    // on a growing set, so the last round's data was seen least.
    if p.final_policy_epochs > 0 {
        let r = next_round(&rounds);
        let (net, lr) = if p.final_policy_fresh {
            (&roles::PolicyNet::new(&p.hidden)?, 1e-3)
        } else {
            (&policy_net, 5e-4)
        };
        let opts = policy_opts(p, p.final_policy_epochs, lr, p.seed + 500);
        let (next, pm) = roles::train_policy(
            &corpus,
            net,
            &opts,
            p.policy_input_noise,
            Some(&ck(&format!("policy-{r}"))),
        )?;
        policy = next;
        clock.lap("final policy fit");
        rounds.push(Round {
            round: r,
            final_fit: true,
            success: check.run(p, &corpus, &policy, &estimator_net, r)?,
            policy: pm,
        });
        clock.lap(&format!("closed-loop check {r}"));
    }

    // 6. Data for the planner's models that needs no label: the final policy drives.
    if model_data && p.model_data_episodes > 0 {
        // Its seconds, and never more than half of what is left for it and the models.
        let until = deadline.map(|d| {
            Instant::now() + std::time::Duration::from_secs_f64(p.model_data_s.min(0.5 * seconds_left(d)))
        });
        let clone = clone_dreamer(p, &corpus, &policy, &estimator_net)?;
        collect_model_data(out, p, expert, &clone, &mut corpus, &mut data, until)?;
        clock.lap("model data");
    }
    let corpus = &corpus;

    // 7. The planner's models, on everything.
    let train_eps: Vec<&Episode> = corpus.train.iter().map(|&i| &corpus.episodes[i]).collect();
    let raw: Vec<[f32; TERMS]> = train_eps
        .iter()
        .flat_map(|e| (0..e.len().saturating_sub(1)).map(move |t| targets::reward(e, t)))
        .collect();
    let (_, scales) = targets::moments(raw.iter().copied(), 1e-9);
    let fall_reward = worst(&raw, &scales);
    let horizon_cut = (0.01f32.ln() / p.gamma.ln()).ceil() as usize;
    let ret = targets::returns(&corpus.episodes, &scales, p.gamma, &fall_reward, horizon_cut);
    let opts = fit_opts(p, p.model_epochs, p.model_lr, p.seed + 100);
    let ends = deadline.map(|d| model_fit_ends(Instant::now(), seconds_left(d)));
    // Models trained on from others keep where they started if no epoch beats it.
    let until = |i: usize| FitOptions {
        stop_at: ends.map(|e| e[i]),
        keep_start: so_far.models_from.is_some(),
        ..opts
    };
    let init = |role: &str| {
        so_far
            .models_from
            .as_ref()
            .map(|m| m.start(role, &scales))
            .transpose()
            .context("--models-from")
    };
    let (reward, rm) = roles::train_reward(
        corpus,
        &ret,
        &p.hidden,
        &until(0),
        Some(&ck("reward")),
        init("reward")?.as_ref(),
    )?;
    clock.lap("reward");
    let (value, vm) = roles::train_value(
        corpus,
        &ret,
        &p.hidden,
        &until(1),
        Some(&ck("value")),
        init("value")?.as_ref(),
    )?;
    clock.lap("value");
    // Scored as the planner rolls out: the estimator fills the rolled-out velocity.
    let estimator = Estimator::new(&estimator_net, &normalisation(corpus), Kernel::best())?;
    let (dynamics, dm) = roles::train_dynamics(
        corpus,
        &p.hidden,
        &roles::DynamicsLoss {
            horizon: p.horizon,
            weights: roles::dynamics_loss_weights(&p.dynamics_group_weights)?,
        },
        &until(2),
        Some(&ck("dynamics")),
        Some(&estimator),
        init("dynamics")?.as_ref(),
    )?;
    clock.lap("dynamics");
    if let Some(d) = so_far.deadline.as_mut().filter(|_| deadline.is_some()) {
        for (name, c) in [
            ("dynamics", &dm.curve),
            ("reward", &rm.curve),
            ("value", &vm.curve),
        ] {
            if c.stopped_at_deadline {
                d.fits_cut.push(name.into());
            }
        }
    }

    // 8. Export and report.
    let (final_r2, final_rmse) = roles::estimate_error(corpus);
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
        estimator: so_far.estimator,
        estimator_final_r2: final_r2,
        estimator_final_rmse: final_rmse,
        stages: Vec::new(),
        total_s: 0.0,
        refit_of: so_far.refit_of,
        rounds_added: so_far.rounds_added,
        deadline: so_far.deadline,
        policy_of: so_far.policy_of,
        models_from: so_far.models_from.map(|m| m.dir().display().to_string()),
    };
    let weights = out.join("weights");
    crate::export::write(
        &weights,
        p,
        corpus,
        &metrics,
        [&policy, &dynamics, &reward, &value, &estimator_net],
    )?;
    clock.lap("export");
    so_far.stages.extend(clock.stages);
    metrics.stages = so_far.stages;
    metrics.total_s = so_far.seconds + t0.elapsed().as_secs_f64();
    crate::report::write(&out.join("report"), &metrics)?;
    Ok(metrics)
}

/// `--models-from` a weights directory: its models read observations in its normalisation and
/// its value discounts with its γ, so they can start this refit's models only where both are
/// those of the weights `frames_dir` that frame this refit's data.
fn models_read_these_frames(
    from: &roles::ModelsFrom,
    frames_dir: &Path,
    frames: &gaitd_weights::Manifest,
    gamma: f32,
) -> Result<()> {
    let roles::ModelsFrom::Weights(models, m) = from else {
        return Ok(());
    };
    if m.manifest.normalisation != frames.normalisation {
        bail!(
            "--models-from {}: its observation normalisation is not that of {}, which frames this refit's data: its models would read other units (give --policy-of the same weights)",
            models.display(),
            frames_dir.display()
        );
    }
    if m.manifest.reward.gamma != gamma {
        bail!(
            "--models-from {}: its value was trained with γ {}, this refit's preset has {}",
            models.display(),
            m.manifest.reward.gamma,
            gamma
        );
    }
    Ok(())
}

/// `gaitd-train refit`: the stages after the DAgger rounds (the policy's final fit, the
/// model data if the run has none, the planner's models, export, report) again, with preset `p`, on the data and the networks of
/// the finished run in `run`, into a new directory `out` (written whole or not at all). The
/// run's episodes get its final estimator's estimates and its normalisation, as its last round
/// left them, so the models fit on what the run's own last stages saw. With `more_rounds`,
/// that many DAgger rounds come first, numbered on from the run's, the estimator and policy
/// training on from the run's checkpoints and the run's expert labelling.
///
/// With `policy_of`, the policy, estimator and normalisation are those of the weights in that
/// directory instead of the run's, and only the planner's models are fitted (on the run's
/// data framed by that estimator, and on the preset's model data collected with that policy;
/// the preset's final policy fit is not run): better models for a policy that is kept.
pub fn refit(
    run: &Path,
    out: &Path,
    p: &Preset,
    more_rounds: usize,
    policy_of: Option<&Path>,
    models_from: Option<&Path>,
) -> Result<Metrics> {
    if policy_of.is_some() && more_rounds > 0 {
        bail!("--policy-of keeps that policy: it takes no --rounds ({more_rounds} given)");
    }
    let models_from = models_from
        .map(roles::ModelsFrom::open)
        .transpose()
        .context("--models-from")?;
    if let Some(m) = &models_from {
        m.check(&p.hidden).context("--models-from")?;
    }
    // Nor a final fit of it.
    let kept_p;
    let p = if policy_of.is_some() {
        kept_p = Preset {
            final_policy_epochs: 0,
            ..p.clone()
        };
        &kept_p
    } else {
        p
    };
    let (t0, mut clock) = Clock::start(out, "refit")?;
    let old = load_metrics(run)?;
    let q = &old.preset;
    if (q.seed, q.holdout, &q.hidden, q.horizon, q.gamma)
        != (p.seed, p.holdout, &p.hidden, p.horizon, p.gamma)
    {
        bail!(
            "the run was made with seed {}, hold-out {}, hidden {:?}, horizon {}, γ {}; the preset {:?} has {}, {}, {:?}, {}, {}: a refit keeps the run's split and shapes",
            q.seed, q.holdout, q.hidden, q.horizon, q.gamma, p.name, p.seed, p.holdout, p.hidden, p.horizon, p.gamma
        );
    }
    let dir = policy_of.map_or_else(|| run.join("weights"), Path::to_path_buf);
    let weights = gaitd_weights::load(&dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    let kept = policy_of.map(|d| PolicyOf {
        weights: d.display().to_string(),
        training: weights.manifest.training.clone(),
    });
    if let Some(m) = &models_from {
        models_read_these_frames(m, &dir, &weights.manifest, p.gamma)?;
    }
    let corpus = run_corpus(run, &old, &weights)?;
    let partial = out.with_extension("partial");
    if partial.exists() {
        std::fs::remove_dir_all(&partial).with_context(|| format!("{}", partial.display()))?;
    }
    std::fs::create_dir_all(partial.join("checkpoints")).with_context(|| format!("{}", partial.display()))?;
    link_tree(&run.join("data"), &partial.join("data"))?;
    let mut policy_net = roles::PolicyNet::new(&p.hidden)?;
    // A kept policy is never trained here, so the run's checkpoint is not needed.
    if kept.is_none() {
        let Some(last) = old.rounds.last() else {
            bail!(
                "{}: the run trained no policy of its own (a --policy-of refit): refit the run it kept the policy of",
                run.display()
            );
        };
        let ckpt = run.join(format!("checkpoints/policy-{}.safetensors", last.round));
        policy_net
            .load(&ckpt)
            .with_context(|| format!("{}", ckpt.display()))?;
    }
    // The check (the expert's episodes first) runs after each new round and a final fit.
    let check = if p.final_policy_epochs > 0 || more_rounds > 0 {
        Check::new(p)?
    } else {
        Check::none()
    };
    let estimator_state = if more_rounds > 0 {
        let ckpt = run.join("checkpoints/estimator.safetensors");
        roles::EstimatorNet::resume(&p.hidden, &ckpt, &corpus)
            .with_context(|| format!("{}", ckpt.display()))?
    } else {
        roles::EstimatorNet::new(&p.hidden)?
    };
    let mut l = Learning {
        corpus,
        policy_net,
        policy: weights.policy,
        estimator_state,
        estimator_net: weights.estimator,
        data: old.data,
        // The run's rounds trained another policy.
        rounds: if kept.is_some() { Vec::new() } else { old.rounds },
    };
    // The new rounds' labels come from the run's own expert.
    let expert = gaitd_expert::collect::read_manifest(&run.join("data/expert"))
        .map_err(anyhow::Error::msg)?
        .expert;
    // The run's model data is reused; a run without gets the preset's, and a kept policy its
    // own beside the run's (where the planner around that policy goes).
    let new_model_data = kept.is_some() || !l.data.iter().any(|d| d.source.starts_with("model-"));
    let first = next_round(&l.rounds);
    for r in first..first + more_rounds {
        dagger_round(&partial, p, &expert, r, &mut l, &check, &mut clock)?;
    }
    let so_far = SoFar {
        // The kept estimator's own fit is in its manifest; its error on this run's held-out
        // episodes is the report's.
        estimator: if kept.is_some() {
            TermMetrics {
                r2: Vec::new(),
                rmse: Vec::new(),
                curve: Default::default(),
            }
        } else {
            old.estimator
        },
        policy_of: kept,
        models_from,
        stages: old.stages,
        seconds: old.total_s,
        // A refit of a refit names the whole chain.
        refit_of: run.file_name().map(|n| {
            let n = n.to_string_lossy();
            match &old.refit_of {
                Some(before) => format!("{before} → {n}"),
                None => n.into_owned(),
            }
        }),
        rounds_added: old.rounds_added + more_rounds,
        // The run's rounds, as its deadline left them; this refit's fits have none.
        deadline: old.deadline.map(|d| DeadlineStop {
            fits_cut: Vec::new(),
            ..d
        }),
    };
    let m = finish(
        &partial,
        p,
        &expert,
        l,
        so_far,
        &check,
        clock,
        t0,
        None,
        new_model_data,
    )?;
    std::fs::rename(&partial, out).with_context(|| format!("{} → {}", partial.display(), out.display()))?;
    Ok(m)
}

/// A finished run's episodes with its split (the report's sources, seed and hold-out share),
/// the velocity slots filled by the estimator of `weights` and normalised with its statistics.
fn run_corpus(run: &Path, old: &Metrics, weights: &Dreamer) -> Result<Corpus> {
    let norm = weights.manifest.normalisation.clone();
    let estimator = Estimator::new(&weights.estimator, &norm, Kernel::best())?;
    let (mut episodes, mut train, mut val) = (Vec::new(), Vec::new(), Vec::new());
    for (r, d) in old.data.iter().enumerate() {
        let mut eps = dataset::load(&run.join("data").join(&d.source), r)?;
        if eps.len() != d.episodes {
            bail!(
                "{}: {} episodes, the run's report says {}",
                d.source,
                eps.len(),
                d.episodes
            );
        }
        crate::frames::fill_episode_estimates(&estimator, &mut eps);
        let (tr, va) = targets::split(
            eps.len(),
            old.preset.holdout,
            targets::split_seed(old.preset.seed, r),
        );
        train.extend(tr.into_iter().map(|i| episodes.len() + i));
        val.extend(va.into_iter().map(|i| episodes.len() + i));
        episodes.extend(eps);
    }
    let to_array = |v: &[f32]| -> Result<[f32; OBS_DIM]> {
        v.try_into()
            .map_err(|_| anyhow::anyhow!("the weights' normalisation has {} slots, not {OBS_DIM}", v.len()))
    };
    Ok(Corpus::with_stats(
        episodes,
        train,
        val,
        to_array(&norm.obs_mean)?,
        to_array(&norm.obs_std)?,
    ))
}

/// A finished run's `report/metrics.json`: a missing file says the directory is not a
/// finished run; a malformed one names the file and the field.
pub fn load_metrics(run: &Path) -> Result<Metrics> {
    let path = run.join("report/metrics.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: not a finished training run", run.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}", path.display()))
}

/// The held-out open-loop errors of the dynamics in `weights` (default: the run's own) over
/// the held-out episodes of the finished run `run` (its split), rolled out as the planner
/// does with the weights' estimator: one run's model scored on another run's data.
pub fn score_dynamics(run: &Path, weights: Option<&Path>) -> Result<roles::HeldOutDynamics> {
    let (old, w, corpus) = framed_corpus(run, weights)?;
    let estimator = Estimator::new(&w.estimator, &w.manifest.normalisation, Kernel::best())?;
    roles::score_exported_dynamics(&corpus, &w.dynamics, old.preset.horizon, Some(&estimator))
}

/// The finished run `run`'s episodes and split, framed by the estimator and normalisation of
/// `weights` (default: the run's own), as `refit --policy-of` frames them; with the run's
/// report and the weights.
pub fn framed_corpus(run: &Path, weights: Option<&Path>) -> Result<(Metrics, Dreamer, Corpus)> {
    let old = load_metrics(run)?;
    let dir = weights.map_or_else(|| run.join("weights"), Path::to_path_buf);
    let w = gaitd_weights::load(&dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    let corpus = run_corpus(run, &old, &w)?;
    Ok((old, w, corpus))
}

/// `to` as a copy of the tree `from`, by hard links where the file system allows.
fn link_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("{}", to.display()))?;
    for entry in std::fs::read_dir(from).with_context(|| format!("{}", from.display()))? {
        let entry = entry?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if entry.file_type()?.is_dir() {
            link_tree(&src, &dst)?;
        } else if std::fs::hard_link(&src, &dst).is_err() {
            std::fs::copy(&src, &dst).with_context(|| format!("{} → {}", src.display(), dst.display()))?;
        }
    }
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_round_starts_only_if_it_and_the_stages_after_it_fit() {
        // 100 s rounds: the round and about four rounds' worth of the planner's models.
        assert!(another_round_fits(500.0, 100.0, 0.0));
        assert!(!another_round_fits(499.0, 100.0, 0.0));
        assert!(!another_round_fits(0.0, 1.0, 0.0));
        assert!(another_round_fits(0.0, 0.0, 0.0));
        // The model data's seconds are kept too, and only when the preset collects any.
        let full = Preset::by_name("full").unwrap();
        assert!(full.model_data_reserve_s() > 0.0);
        assert!(!another_round_fits(500.0, 100.0, full.model_data_reserve_s()));
        assert!(another_round_fits(
            500.0 + full.model_data_s,
            100.0,
            full.model_data_reserve_s()
        ));
        let none = Preset {
            model_data_episodes: 0,
            ..full
        };
        assert_eq!(none.model_data_reserve_s(), 0.0);
        // A deadline already passed leaves no time, never a negative one.
        assert_eq!(seconds_left(UNIX_EPOCH), 0.0);
        let hour = SystemTime::now() + std::time::Duration::from_secs(3600);
        assert!((seconds_left(hour) - 3600.0).abs() < 60.0);
        // The planner's models share what is left in order: reward, value, dynamics.
        let now = Instant::now();
        let [r, v, d] = model_fit_ends(now, 100.0);
        assert!(now < r && r < v && v < d);
        // The dynamics' held-out scoring after its last epoch keeps the rest.
        assert_eq!(d - now, std::time::Duration::from_secs(85));
        assert_eq!(model_fit_ends(now, 0.0), [now; 3]);
    }

    #[test]
    fn models_from_weights_must_read_the_frames_of_this_refit() {
        let root = std::env::temp_dir().join(format!("gaitd-train-models-from-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let d = gaitd_weights::random(7, &[16, 8]).unwrap();
        let models = root.join("models");
        gaitd_weights::write(&models, &d.manifest, &d.networks()).unwrap();
        let frames = Path::new("FRAMES");
        let models = roles::ModelsFrom::open(&models).unwrap();
        models_read_these_frames(&models, frames, &d.manifest, d.manifest.reward.gamma).unwrap();
        let mut other = d.manifest.clone();
        other.normalisation.obs_std[3] *= 2.0;
        let e = models_read_these_frames(&models, frames, &other, d.manifest.reward.gamma)
            .unwrap_err()
            .to_string();
        assert!(e.contains("normalisation") && e.contains("FRAMES"), "{e}");
        let e = models_read_these_frames(&models, frames, &d.manifest, 0.95)
            .unwrap_err()
            .to_string();
        assert!(e.contains("γ") && e.contains("0.95"), "{e}");
        // A run's directory (checkpoints, no manifest) is not checked here.
        models_read_these_frames(&roles::ModelsFrom::open(&root).unwrap(), frames, &other, 0.95).unwrap();
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_preset_file_round_trips_and_bad_fields_are_named() {
        let dir = std::env::temp_dir().join(format!("gaitd-train-preset-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let full = Preset::by_name("full").unwrap();
        let file = dir.join("p.toml");
        std::fs::write(&file, toml::to_string(&full).unwrap()).unwrap();
        let back = Preset::load(file.to_str().unwrap()).unwrap();
        assert_eq!(
            serde_json::to_value(&back).unwrap(),
            serde_json::to_value(&full).unwrap()
        );
        // A file from before the models' learning rate was a field trains them as then.
        let text = toml::to_string(&full).unwrap();
        assert!(text.contains("model_lr = "));
        let older: String = text
            .lines()
            .filter(|l| !l.starts_with("model_lr"))
            .map(|l| format!("{l}\n"))
            .collect();
        std::fs::write(&file, older).unwrap();
        assert_eq!(Preset::load(file.to_str().unwrap()).unwrap().model_lr, 1e-3);
        // A file with group weights reads back with them.
        let weighted = Preset {
            dynamics_group_weights: [("base_ang_vel".to_string(), 4.0)].into(),
            ..full.clone()
        };
        std::fs::write(&file, toml::to_string(&weighted).unwrap()).unwrap();
        let back = Preset::load(file.to_str().unwrap()).unwrap();
        assert_eq!(back.dynamics_group_weights, weighted.dynamics_group_weights);
        let bad = Preset {
            holdout: 1.5,
            ..full.clone()
        };
        std::fs::write(&file, toml::to_string(&bad).unwrap()).unwrap();
        let e = format!("{:#}", Preset::load(file.to_str().unwrap()).unwrap_err());
        assert!(e.contains("preset field holdout must be in (0, 1)"), "{e}");
        for (bad, field) in [
            (
                Preset {
                    model_data_noise: -0.1,
                    ..full.clone()
                },
                "model_data_noise must be in [0, 1]",
            ),
            (
                Preset {
                    model_data_s: f64::NAN,
                    ..full.clone()
                },
                "model_data_s must be >= 0",
            ),
            (
                Preset {
                    model_lr: 0.0,
                    ..full.clone()
                },
                "model_lr must be in (0, 1]",
            ),
            (
                Preset {
                    dynamics_group_weights: [("base_rates".to_string(), 2.0)].into(),
                    ..full.clone()
                },
                "dynamics_group_weights: \"base_rates\" is not a physical slot group",
            ),
            (
                Preset {
                    dynamics_group_weights: [("joint_vel".to_string(), 0.0)].into(),
                    ..full.clone()
                },
                "dynamics_group_weights: joint_vel's weight must be finite and > 0, not 0",
            ),
        ] {
            let e = format!("{:#}", bad.validate().unwrap_err());
            assert!(e.contains(field), "{e}");
        }
        let bad = Preset {
            dagger_steady_episodes: full.dagger_episodes + 1,
            ..full.clone()
        };
        std::fs::write(&file, toml::to_string(&bad).unwrap()).unwrap();
        let e = format!("{:#}", Preset::load(file.to_str().unwrap()).unwrap_err());
        assert!(
            e.contains("preset field dagger_steady_episodes must be <= dagger_episodes"),
            "{e}"
        );
        // A misspelt field is an error, not a default.
        let text = toml::to_string(&full)
            .unwrap()
            .replace("policy_input_noise", "policy_input_nosie");
        std::fs::write(&file, text).unwrap();
        let e = format!("{:#}", Preset::load(file.to_str().unwrap()).unwrap_err());
        assert!(e.contains("unknown field `policy_input_nosie`"), "{e}");
        std::fs::write(&file, "name = \"x\"\n").unwrap();
        let e = format!("{:#}", Preset::load(file.to_str().unwrap()).unwrap_err());
        assert!(e.contains("missing field"), "{e}");
        let e = Preset::load("fast").unwrap_err().to_string();
        assert!(e.contains("unknown preset \"fast\""), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
