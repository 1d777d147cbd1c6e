//! One expert episode on an in-process simulator, and many of them on all cores. An episode:
//! stand for `stand_s`, walk with the command (the expert ramps it at its acceleration limit),
//! settle, then measure tracking errors and the cost of transport over the window.

use std::sync::Arc;

use gaitd_schema::{go1::TORQUE_LIMIT, LowState, Message, SimTruth, NUM_JOINTS};
use gaitd_sim::env::{EnvConfig, Go1Env, InitialPose};
use gaitd_sim::model::{Go1Model, PhysicsParams};
use rayon::prelude::*;
use serde::Serialize;

use crate::action_space::ActionSpace;
use crate::expert::{Command, Expert, ExpertConfig, Observation, Output};
use crate::gait::Gait;
use crate::mpc::GRAVITY;

/// Trunk below this height, or tilted beyond `FALL_TILT_RAD`, ends the episode as a fall.
pub const FALL_HEIGHT_M: f64 = 0.12;
pub const FALL_TILT_RAD: f64 = 1.0;

/// A push on the trunk.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Push {
    /// Time since the start of the window, s.
    pub at_s: f64,
    pub force: [f64; 3],
    pub duration_s: f64,
}

/// A change of command during an episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Segment {
    /// Time since the start of the episode, s.
    pub at_s: f64,
    pub speed: f64,
    pub yaw_rate: f64,
    pub gait: Gait,
}

/// How the expert's output reaches the motors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drive {
    /// The expert's torques, as it commands them.
    Torque,
    /// The same torques converted each tick into the spec's learning action space
    /// (fixed-gain PD).
    ActionSpace,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSpec {
    pub gait: Gait,
    /// Commanded forward speed, m/s, and yaw rate, rad/s.
    pub speed: f64,
    pub yaw_rate: f64,
    /// From the start of walking to the start of the window, s.
    pub ramp_s: f64,
    pub window_s: f64,
    pub ground_friction: f64,
    pub payload_kg: f64,
    pub pushes: Vec<Push>,
    /// Later commands, in time order (data generation); errors are measured against the
    /// command in force.
    pub segments: Vec<Segment>,
    pub seed: u64,
    pub latency_s: f64,
    pub drive: Drive,
    /// The action space the torque-reproduction statistics are measured in (and the one
    /// `Drive::ActionSpace` sends).
    pub action_space: ActionSpace,
    pub expert: ExpertConfig,
}

/// Time to settle after the command has ramped up, before the window, s.
pub const SETTLE_S: f64 = 1.5;

impl EpisodeSpec {
    /// Flat ground, nominal robot, a ramp long enough for `speed` at the expert's acceleration
    /// limit plus [`SETTLE_S`].
    pub fn flat(gait: Gait, speed: f64, window_s: f64) -> EpisodeSpec {
        let expert = ExpertConfig::default();
        EpisodeSpec {
            gait,
            speed,
            yaw_rate: 0.0,
            ramp_s: Self::ramp_for(speed, &expert),
            window_s,
            ground_friction: PhysicsParams::default().ground_friction,
            payload_kg: 0.0,
            pushes: Vec::new(),
            segments: Vec::new(),
            seed: 0,
            latency_s: 0.0,
            drive: Drive::Torque,
            action_space: ActionSpace::default(),
            expert,
        }
    }

    fn ramp_for(speed: f64, expert: &ExpertConfig) -> f64 {
        speed.abs() / expert.accel_limit + SETTLE_S
    }

    /// Another expert configuration, with the ramp fitted to its acceleration limit.
    pub fn set_expert(&mut self, expert: ExpertConfig) {
        self.ramp_s = Self::ramp_for(self.speed, &expert);
        self.expert = expert;
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct EpisodeResult {
    pub fell: bool,
    /// Simulated time of the fall since start, s.
    pub fell_at_s: Option<f64>,
    /// Mean forward (heading-frame) speed over the window, m/s.
    pub mean_vx: f64,
    /// Mean |vx − commanded|, m/s; mean |vy|, m/s; mean |yaw rate − commanded|, rad/s.
    pub vx_err: f64,
    pub vy_err: f64,
    pub yaw_err: f64,
    /// Mean Σ|τ·dq| over the window, W.
    pub mean_power_w: f64,
    pub cot: Option<f64>,
    pub mpc_solves: u64,
    pub mpc_failures: u64,
    /// RMS over joints and physics substeps of (action-space PD torque − expert torque), both
    /// clamped at the motor limits, N·m; and the RMS of the expert torque itself.
    pub repro_rms_nm: f64,
    pub torque_rms_nm: f64,
    /// Fraction of action values at the clip.
    pub action_clip_frac: f64,
    pub sim_s: f64,
    /// Control ticks inside the window (0: it fell before the window began).
    pub window_ticks: u64,
}

fn clamp_tau(j: usize, t: f64) -> f64 {
    let l = TORQUE_LIMIT[j] as f64;
    t.clamp(-l, l)
}

/// Forward and lateral speed in the trunk's heading frame, m/s.
fn heading_velocity(t: &SimTruth) -> (f64, f64) {
    let [w, x, y, z] = t.base_quat;
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    let (s, c) = yaw.sin_cos();
    let v = t.base_lin_vel_world;
    (c * v[0] + s * v[1], -s * v[0] + c * v[1])
}

fn tilted(t: &SimTruth) -> bool {
    let [w, x, y, _] = t.base_quat;
    // Cosine of the angle between the trunk's z axis and the world's.
    let cz = 1.0 - 2.0 * (x * x + y * y);
    cz < FALL_TILT_RAD.cos() || !w.is_finite()
}

/// What a tick hook sees.
pub struct Tick<'a> {
    /// Time since the start of the episode, s.
    pub t: f64,
    pub state: &'a LowState,
    pub truth: &'a SimTruth,
    pub obs: &'a Observation,
    pub command: &'a Command,
    pub out: &'a Output,
    /// The expert's torque in the learning action space.
    pub action: &'a [f64; NUM_JOINTS],
}

/// Per-tick hook (data generation, traces).
pub type TickHook<'a> = &'a mut dyn FnMut(&Tick);

/// Runs one episode. `hook`, if given, sees every tick (for data generation).
pub fn run_episode(spec: &EpisodeSpec, mut hook: Option<TickHook>) -> Result<EpisodeResult, String> {
    spec.gait.validate()?;
    spec.action_space.validate()?;
    for s in &spec.segments {
        s.gait.validate()?;
        if !(s.speed.is_finite() && s.yaw_rate.is_finite() && s.at_s.is_finite()) {
            return Err(format!("segment {s:?} must be finite"));
        }
    }
    let params = PhysicsParams {
        ground_friction: spec.ground_friction,
        payload_kg: spec.payload_kg,
        ..PhysicsParams::default()
    };
    let model = Arc::new(Go1Model::builtin(&params).map_err(|e| e.to_string())?);
    let mass = model.total_mass();
    let mut env = Go1Env::new(
        model,
        EnvConfig {
            latency_s: spec.latency_s,
            initial_pose: InitialPose::Standing,
            seed: spec.seed,
            ..EnvConfig::default()
        },
    );
    let dt = env.control_dt();
    let mut expert = Expert::new(spec.expert.clone(), dt, spec.gait)?;
    let stand_s = spec.expert.stand_s;
    let window_start = stand_s + spec.ramp_s;
    let end = window_start + spec.window_s;
    let ticks = (end / dt).round() as u64;

    let mut state = LowState::empty(0);
    let mut truth = SimTruth::empty(0);
    let mut r = EpisodeResult::default();
    let (mut n_win, mut sum_vx, mut sum_vx_err, mut sum_vy, mut sum_yaw) = (0u64, 0.0, 0.0, 0.0, 0.0);
    let (mut rep_sq, mut tau_sq, mut rep_n) = (0.0, 0.0, 0u64);
    let (mut clipped, mut actions) = (0u64, 0u64);
    let mut next_push = 0;
    let mut windowed = false;
    let mut cmd = Command {
        vx: spec.speed,
        vy: 0.0,
        yaw_rate: spec.yaw_rate,
        gait: spec.gait,
    };
    let mut next_segment = 0;
    for tick in 0..ticks {
        let t = tick as f64 * dt;
        while next_segment < spec.segments.len() && t >= spec.segments[next_segment].at_s {
            let s = spec.segments[next_segment];
            cmd = Command {
                vx: s.speed,
                vy: 0.0,
                yaw_rate: s.yaw_rate,
                gait: s.gait,
            };
            next_segment += 1;
        }
        env.fill_state(&mut state);
        env.fill_truth(&mut truth);
        if env.fallen() || truth.base_pos[2] < FALL_HEIGHT_M || tilted(&truth) {
            r.fell = true;
            r.fell_at_s = Some(t);
            break;
        }
        if !windowed && t >= window_start {
            windowed = true;
            env.energy_mut().start_window();
        }
        if windowed {
            let (vx, vy) = heading_velocity(&truth);
            n_win += 1;
            sum_vx += vx;
            sum_vx_err += (vx - cmd.vx).abs();
            sum_vy += vy.abs();
            sum_yaw += (truth.base_ang_vel_body[2] - cmd.yaw_rate).abs();
            while next_push < spec.pushes.len() && t - window_start >= spec.pushes[next_push].at_s {
                let p = spec.pushes[next_push];
                env.apply_push(p.force, p.duration_s);
                next_push += 1;
            }
        }
        let obs = Observation::from_messages(&state, &truth);
        let out = expert.step(&obs, &cmd);
        let action = spec.action_space.from_torque(&obs.q, &obs.dq, &out.tau);
        clipped += action
            .iter()
            .filter(|a| a.abs() >= spec.action_space.clip)
            .count() as u64;
        actions += NUM_JOINTS as u64;
        if let Some(h) = hook.as_mut() {
            h(&Tick {
                t,
                state: &state,
                truth: &truth,
                obs: &obs,
                command: &cmd,
                out: &out,
                action: &action,
            });
        }
        match &spec.drive {
            Drive::Torque => env.set_command(&out.cmd),
            Drive::ActionSpace => env.set_command(&spec.action_space.command(&action)),
        }
        for _ in 0..env.substeps() {
            let (q, dq) = (env.joint_q(), env.joint_dq());
            let pd = spec.action_space.torque(&action, &q, &dq);
            for (j, (&want, &got)) in out.tau.iter().zip(&pd).enumerate() {
                let e = clamp_tau(j, want);
                rep_sq += (clamp_tau(j, got) - e).powi(2);
                tau_sq += e * e;
            }
            rep_n += NUM_JOINTS as u64;
            env.step_substep();
        }
    }
    r.sim_s = env.time();
    r.window_ticks = n_win;
    if n_win > 0 {
        let n = n_win as f64;
        r.mean_vx = sum_vx / n;
        r.vx_err = sum_vx_err / n;
        r.vy_err = sum_vy / n;
        r.yaw_err = sum_yaw / n;
        r.mean_power_w = env.energy().mean_power().unwrap_or(0.0);
        r.cot = env.energy().cost_of_transport(mass, GRAVITY);
    }
    if rep_n > 0 {
        r.repro_rms_nm = (rep_sq / rep_n as f64).sqrt();
        r.torque_rms_nm = (tau_sq / rep_n as f64).sqrt();
    }
    r.action_clip_frac = clipped as f64 / actions.max(1) as f64;
    r.mpc_solves = expert.mpc_solves;
    r.mpc_failures = expert.mpc_failures;
    Ok(r)
}

/// Runs every spec on rayon's pool (all cores); results in the order of `specs`.
pub fn run_many(specs: &[EpisodeSpec]) -> Vec<Result<EpisodeResult, String>> {
    specs.par_iter().map(|s| run_episode(s, None)).collect()
}
