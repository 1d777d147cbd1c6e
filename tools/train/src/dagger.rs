//! DAgger: the cloned policy drives the in-process simulator, in the action space under the
//! weights' Kp/Kd, while the expert labels every tick; and the clone's closed-loop success.
//!
//! The clone runs exactly as the daemon's `policy` mode runs it: frames from the same builder,
//! the planner crate's history and `policy_action`, the planner's kernel.

use gaitd_expert::episode::{run_episode_driven, EpisodeResult, EpisodeSpec, Learner, Tick};
use gaitd_expert::gait::Gait;
use gaitd_planner::{Model, PlannerConfig, Workspace};
use gaitd_weights::obs::{slot, ACTION_DIM, NUM_JOINTS};
use gaitd_weights::Dreamer;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frames::{self, RawTick};

/// The signals of a live tick, as a recorded tick holds them.
pub fn raw_tick(k: &Tick, action: &[f32; ACTION_DIM], last_action: &[f32; ACTION_DIM]) -> RawTick {
    let s = k.state;
    let g = k.out.gait;
    RawTick {
        q: s.q,
        dq: s.dq,
        imu_quat: s.imu_quat,
        gyro: s.imu_gyro,
        command: [
            k.command.vx as f32,
            k.command.vy as f32,
            k.command.yaw_rate as f32,
        ],
        gait: [
            g.theta[0] as f32,
            g.theta[1] as f32,
            g.theta[2] as f32,
            g.freq_hz as f32,
            g.duty as f32,
        ],
        clock: k.out.clock_g as f32,
        action: *action,
        last_action: *last_action,
    }
}

/// The cloned policy as a DAgger learner.
pub struct Clone {
    model: std::sync::Arc<Model>,
    ws: Workspace,
    q_nominal: [f32; NUM_JOINTS],
    action: [f32; ACTION_DIM],
    last_action: [f32; ACTION_DIM],
    /// Share of the expert's action in the executed one (DAgger's β; 0: the clone alone).
    beta: f32,
    /// The estimator's body velocity in the last frame.
    estimate: [f32; 3],
}

impl Clone {
    /// The clone with the expert's action blended in: executed = (1 − β)·clone + β·expert.
    pub fn mixed(model: std::sync::Arc<Model>, dreamer: &Dreamer, beta: f32) -> Clone {
        Clone {
            beta: beta.clamp(0.0, 1.0),
            ..Clone::new(model, dreamer)
        }
    }

    pub fn new(model: std::sync::Arc<Model>, dreamer: &Dreamer) -> Clone {
        let ws = model.workspace();
        let mut q_nominal = [0.0; NUM_JOINTS];
        q_nominal.copy_from_slice(&dreamer.manifest.control.q_nominal);
        Clone {
            model,
            ws,
            q_nominal,
            action: [0.0; ACTION_DIM],
            last_action: [0.0; ACTION_DIM],
            beta: 0.0,
            estimate: [0.0; 3],
        }
    }

    /// The estimator's body-frame linear velocity in the last frame the clone acted on, m/s.
    pub fn estimate(&self) -> [f32; 3] {
        self.estimate
    }
}

impl Learner for Clone {
    fn act(&mut self, k: &Tick) -> [f64; NUM_JOINTS] {
        // a_{t−1} exactly as executed (clipped, with any noise); a_{t−2} from the last call.
        let prev = k.prev_executed.map(|v| v as f32);
        self.last_action = self.action;
        self.action = prev;
        let mut f = frames::build(&raw_tick(k, &self.action, &self.last_action), &self.q_nominal);
        self.model.push_observation(&mut self.ws, &mut f);
        self.estimate.copy_from_slice(&f[slot::BASE_LIN_VEL]);
        let own = self.model.policy_action(&mut self.ws);
        let b = self.beta;
        std::array::from_fn(|j| ((1.0 - b) * own[j] + b * k.action[j] as f32) as f64)
    }

    /// The clone alone (β = 0) reads only the expert's clock and gait: its checks skip the MPC.
    fn reads_labels(&self) -> bool {
        self.beta > 0.0
    }
}

/// The planner model the clone runs in (its policy is all that is used).
pub fn model(dreamer: &Dreamer) -> anyhow::Result<std::sync::Arc<Model>> {
    Ok(std::sync::Arc::new(Model::new(
        dreamer,
        PlannerConfig::realtime(),
    )?))
}

/// `episodes` of 10 s that the clone of `d` drives alone, half of them steady (nominal robot,
/// one gait and speed), with `noise` (action units) on what is executed, into the dataset
/// `dir` (the experiments' clone-driven data). With `labels` the expert labels every tick;
/// without, its MPC does not run (about four times the ticks per second) and the dataset is
/// for the planner's models only.
pub fn collect_clone(
    dir: &std::path::Path,
    d: &Dreamer,
    episodes: usize,
    noise: f64,
    seed: u64,
    labels: bool,
) -> anyhow::Result<()> {
    let size = gaitd_expert::collect::CollectSize {
        episodes,
        episode_s: 10.0,
        episodes_per_shard: 8,
        segment_s: 4.0,
    };
    collect_clone_sized(
        dir,
        d,
        &size,
        noise,
        seed,
        labels,
        &gaitd_expert::ExpertConfig::default(),
    )
}

/// [`collect_clone`] with the episodes' size and the expert (its clock and gait schedule, and
/// its labels if any) given.
pub fn collect_clone_sized(
    dir: &std::path::Path,
    d: &Dreamer,
    size: &gaitd_expert::collect::CollectSize,
    noise: f64,
    seed: u64,
    labels: bool,
    expert: &gaitd_expert::ExpertConfig,
) -> anyhow::Result<()> {
    let model = model(d)?;
    let make = |_: usize| -> Option<Box<dyn gaitd_expert::episode::Learner>> {
        Some(Box::new(Clone::new(model.clone(), d)))
    };
    let opts = gaitd_expert::collect::CollectOptions {
        make_learner: Some(&make),
        steady: size.episodes / 2,
        action_noise_std: noise,
        labels,
        ..Default::default()
    };
    gaitd_expert::collect::collect_opts(dir, size, seed, expert, &opts).map_err(anyhow::Error::msg)?;
    Ok(())
}

/// One closed-loop cell: who drove, what gait and speed, what happened.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Cell {
    pub gait: String,
    pub theta: [f64; 3],
    pub freq_hz: f64,
    pub speed: f64,
    pub clone: EpisodeResult,
    pub expert: EpisodeResult,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Success {
    pub cells: Vec<Cell>,
    /// Cells where the clone stayed up, of those where the expert did.
    pub clone_up: usize,
    pub expert_up: usize,
    /// Mean forward-speed error of the clone and of the expert over the cells both stayed up.
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub clone_vx_err: f64,
    #[serde(deserialize_with = "gaitd_expert::nan_as_null::f64")]
    pub expert_vx_err: f64,
}

/// The check's episodes: the first `gaits` named gaits at `speeds` plus `random` gait vectors
/// (seeded), on nominal flat ground, driven through the action space, `window_s` after the ramp.
pub fn check_specs(
    gaits: usize,
    speeds: &[f64],
    random: usize,
    window_s: f64,
    seed: u64,
) -> Vec<(String, EpisodeSpec)> {
    let mut specs: Vec<(String, Gait, f64)> = Vec::new();
    for (name, g) in Gait::named().into_iter().take(gaits) {
        for &v in speeds {
            specs.push((name.to_string(), g, v));
        }
    }
    let mut rng = <rand_xoshiro::Xoshiro256PlusPlus as rand_core::SeedableRng>::seed_from_u64(seed);
    for _ in 0..random {
        let mut u = |lo, hi| gaitd_expert::uniform(&mut rng, lo, hi);
        let theta = [u(0.0, 1.0), u(0.0, 1.0), u(0.0, 1.0)];
        let g = Gait::new(theta, u(2.0, 4.0));
        specs.push(("random".into(), g, u(0.0, 2.0)));
    }
    specs
        .into_iter()
        .map(|(name, g, v)| {
            let mut spec = EpisodeSpec::flat(g, v, window_s);
            spec.drive = gaitd_expert::episode::Drive::ActionSpace;
            (name, spec)
        })
        .collect()
}

/// The expert on the check's episodes (once per training run: it does not change).
pub fn expert_results(specs: &[(String, EpisodeSpec)]) -> anyhow::Result<Vec<EpisodeResult>> {
    specs
        .par_iter()
        .map(|(_, s)| run_episode_driven(s, None, None).map_err(anyhow::Error::msg))
        .collect()
}

/// The clone on the check's episodes, beside the expert's results.
pub fn success(
    dreamer: &Dreamer,
    specs: &[(String, EpisodeSpec)],
    expert: &[EpisodeResult],
) -> anyhow::Result<Success> {
    let model = model(dreamer)?;
    let cells: Vec<Cell> = specs
        .par_iter()
        .zip(expert)
        .map(|((name, spec), e)| {
            let mut clone = Clone::new(model.clone(), dreamer);
            let c = run_episode_driven(spec, None, Some(&mut clone)).map_err(anyhow::Error::msg)?;
            Ok(Cell {
                gait: name.clone(),
                theta: spec.gait.theta,
                freq_hz: spec.gait.freq_hz,
                speed: spec.speed,
                clone: c,
                expert: *e,
            })
        })
        .collect::<anyhow::Result<_>>()?;
    let expert_up = cells.iter().filter(|c| !c.expert.fell).count();
    let clone_up = cells.iter().filter(|c| !c.expert.fell && !c.clone.fell).count();
    let both: Vec<&Cell> = cells.iter().filter(|c| !c.expert.fell && !c.clone.fell).collect();
    let mean = |f: &dyn Fn(&Cell) -> f64| both.iter().map(|c| f(c)).sum::<f64>() / both.len().max(1) as f64;
    Ok(Success {
        clone_vx_err: mean(&|c| c.clone.vx_err),
        expert_vx_err: mean(&|c| c.expert.vx_err),
        cells,
        clone_up,
        expert_up,
    })
}
