//! One expert episode on an in-process simulator, and many of them on all cores. An episode:
//! stand for `stand_s`, walk with the command (the expert ramps it at its acceleration limit),
//! settle, then measure tracking errors and the cost of transport over the window.
//!
//! The expert always runs and labels every tick; what drives the robot is the expert itself,
//! or (DAgger) a [`Learner`] choosing the executed action, optionally with action noise.

use std::sync::Arc;

use gaitd_schema::{go1::TORQUE_LIMIT, LowState, Message, SimTruth, NUM_JOINTS};
use gaitd_sim::env::{EnvConfig, Go1Env, InitialPose};
use gaitd_sim::model::{
    Go1Model, PhysicsParams, BUILTIN_JOINT_ARMATURE, BUILTIN_JOINT_DAMPING, BUILTIN_JOINT_FRICTIONLOSS,
};
use rand_xoshiro::rand_core::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::action_space::ActionSpace;
use crate::expert::{Command, Expert, ExpertConfig, Observation, Output};
use crate::gait::Gait;
use crate::mpc::GRAVITY;

/// Trunk below this height, or tilted beyond `FALL_TILT_RAD`, ends the episode as a fall.
pub const FALL_HEIGHT_M: f64 = 0.12;
pub const FALL_TILT_RAD: f64 = 1.0;

/// What a push's `at_s` counts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PushClock {
    /// The start of the measurement window (evaluation: the window moves with the ramp).
    #[default]
    Window,
    /// The start of the episode (data generation, whose episodes have no window).
    Episode,
}

/// A push on the trunk's centre of mass.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Push {
    /// Start time, s, counted from `clock`'s origin.
    pub at_s: f64,
    /// World frame, N.
    pub force: [f64; 3],
    pub duration_s: f64,
    pub clock: PushClock,
}

/// The robot's physical parameters beyond the ground (domain randomisation). The default is
/// the built-in model's nominal robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelParams {
    /// Leg-joint viscous damping, N·m·s/rad.
    pub joint_damping: f64,
    /// Leg-joint dry friction, N·m.
    pub joint_frictionloss: f64,
    /// Rotor armature, kg·m².
    pub joint_armature: f64,
    /// Multiplies every robot body's mass and inertia.
    pub mass_scale: f64,
    /// Multiplies the motor torque and its limit.
    pub motor_strength: f64,
}

impl Default for ModelParams {
    fn default() -> Self {
        ModelParams {
            joint_damping: BUILTIN_JOINT_DAMPING,
            joint_frictionloss: BUILTIN_JOINT_FRICTIONLOSS,
            joint_armature: BUILTIN_JOINT_ARMATURE,
            mass_scale: 1.0,
            motor_strength: 1.0,
        }
    }
}

/// Names of the per-episode domain values, in the order of [`EpisodeSpec::domain`] (and of the
/// dataset's `domain` field).
pub const DOMAIN_FIELDS: [&str; 8] = [
    "ground_friction",
    "payload_kg",
    "latency_s",
    "joint_damping",
    "joint_frictionloss",
    "joint_armature",
    "mass_scale",
    "motor_strength",
];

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
    /// The simulated robot's parameters (the truth; the expert is not told them).
    pub model: ModelParams,
    pub pushes: Vec<Push>,
    /// Later commands, in time order (data generation); errors are measured against the
    /// command in force.
    pub segments: Vec<Segment>,
    /// Seeds the initial joint perturbation and the action noise.
    pub seed: u64,
    pub latency_s: f64,
    pub drive: Drive,
    /// Standard deviation of Gaussian noise added to the executed action, action units (the
    /// expert keeps labelling and correcting). Needs `Drive::ActionSpace`.
    pub action_noise_std: f64,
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
            model: ModelParams::default(),
            pushes: Vec::new(),
            segments: Vec::new(),
            seed: 0,
            latency_s: 0.0,
            drive: Drive::Torque,
            action_noise_std: 0.0,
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

    /// The episode's domain values, in [`DOMAIN_FIELDS`] order.
    pub fn domain(&self) -> [f64; DOMAIN_FIELDS.len()] {
        let m = &self.model;
        [
            self.ground_friction,
            self.payload_kg,
            self.latency_s,
            m.joint_damping,
            m.joint_frictionloss,
            m.joint_armature,
            m.mass_scale,
            m.motor_strength,
        ]
    }

    /// The simulator's physics parameters of this episode.
    pub fn physics_params(&self) -> PhysicsParams {
        PhysicsParams {
            ground_friction: self.ground_friction,
            payload_kg: self.payload_kg,
            joint_damping: Some(self.model.joint_damping),
            joint_frictionloss: Some(self.model.joint_frictionloss),
            joint_armature: Some(self.model.joint_armature),
            mass_scale: self.model.mass_scale,
            motor_strength: self.model.motor_strength,
            ..PhysicsParams::default()
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub fell: bool,
    /// Simulated time of the fall since start, s.
    pub fell_at_s: Option<f64>,
    /// Mean forward (heading-frame) speed over the window, m/s.
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub mean_vx: f64,
    /// Mean |vx − commanded|, m/s; mean |vy|, m/s; mean |yaw rate − commanded|, rad/s.
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub vx_err: f64,
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub vy_err: f64,
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub yaw_err: f64,
    /// Mean Σ|τ·dq| over the window, W.
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub mean_power_w: f64,
    pub cot: Option<f64>,
    /// The expert's QP solves and failures; this and the expert's torque figures below are 0
    /// when the learner reads no labels ([`Learner::reads_labels`]: the MPC did not run).
    pub mpc_solves: u64,
    pub mpc_failures: u64,
    /// RMS over joints and physics substeps of (action-space PD torque − expert torque), both
    /// clamped at the motor limits, N·m; and the RMS of the expert torque itself.
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub repro_rms_nm: f64,
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub torque_rms_nm: f64,
    /// Fraction of the expert's action values (the labels) at the clip.
    #[serde(deserialize_with = "crate::nan_as_null::f64")]
    pub action_clip_frac: f64,
    pub sim_s: f64,
    /// Control ticks run (commands sent).
    pub ticks: u64,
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

/// What a tick hook (and a [`Learner`]) sees.
pub struct Tick<'a> {
    /// Time since the start of the episode, s.
    pub t: f64,
    pub state: &'a LowState,
    pub truth: &'a SimTruth,
    pub obs: &'a Observation,
    pub command: &'a Command,
    pub out: &'a Output,
    /// The expert's torque in the learning action space: the label.
    pub action: &'a [f64; NUM_JOINTS],
    /// The action sent this tick (the learner's or the expert's, plus noise, clipped). While a
    /// learner is being asked it is not chosen yet and equals `prev_executed`.
    pub executed: &'a [f64; NUM_JOINTS],
    /// The action sent on the previous tick (zeros before the first).
    pub prev_executed: &'a [f64; NUM_JOINTS],
    /// Push force applied from the start of this tick's physics (world frame, N).
    pub push: [f64; 3],
}

/// Per-tick hook (data generation, traces); called once the executed action is known.
pub type TickHook<'a> = &'a mut dyn FnMut(&Tick);

/// Chooses the executed action (learning action space) from what the tick shows; the expert's
/// label is `tick.action`. Created per episode, so it need not be `Send`.
pub trait Learner {
    fn act(&mut self, tick: &Tick) -> [f64; NUM_JOINTS];
    /// Whether `act` reads the expert's label (`tick.action`, `tick.out`'s torques). Without
    /// a hook and a learner that reads none, the episode runs the expert's clock only, not
    /// its MPC: the learner's episode is the same, at a fraction of the cost.
    fn reads_labels(&self) -> bool {
        true
    }
}

impl<F: FnMut(&Tick) -> [f64; NUM_JOINTS]> Learner for F {
    fn act(&mut self, tick: &Tick) -> [f64; NUM_JOINTS] {
        self(tick)
    }
}

/// Seeds the action noise apart from the initial-pose perturbation of the same seed.
const NOISE_SALT: u64 = 0x6e6f_6973_655f_6163;

/// A standard normal sample (Box–Muller).
fn gaussian(rng: &mut Xoshiro256PlusPlus) -> f64 {
    let u1 = 1.0 - crate::uniform(rng, 0.0, 1.0);
    let u2 = crate::uniform(rng, 0.0, 1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Runs one episode driven by the expert. `hook`, if given, sees every tick (for data
/// generation).
pub fn run_episode(spec: &EpisodeSpec, hook: Option<TickHook>) -> Result<EpisodeResult, String> {
    run_episode_driven(spec, hook, None)
}

fn validate(spec: &EpisodeSpec, learner: bool) -> Result<(), String> {
    spec.gait.validate()?;
    spec.action_space.validate()?;
    for s in &spec.segments {
        s.gait.validate()?;
        if !(s.speed.is_finite() && s.yaw_rate.is_finite() && s.at_s.is_finite()) {
            return Err(format!("segment {s:?} must be finite"));
        }
    }
    for p in &spec.pushes {
        let finite = p.force.iter().all(|f| f.is_finite());
        if !(p.at_s.is_finite() && p.at_s >= 0.0 && finite && p.duration_s.is_finite() && p.duration_s > 0.0)
        {
            return Err(format!(
                "push {p:?}: at_s must be >= 0, the force finite and the duration > 0"
            ));
        }
    }
    if !(spec.action_noise_std.is_finite() && spec.action_noise_std >= 0.0) {
        return Err(format!(
            "action_noise_std {} must be finite and >= 0",
            spec.action_noise_std
        ));
    }
    if spec.drive == Drive::Torque && (learner || spec.action_noise_std > 0.0) {
        return Err("a learner or action noise needs Drive::ActionSpace".into());
    }
    Ok(())
}

/// Runs one episode; with `learner`, it chooses the executed action every tick while the expert
/// keeps running and labelling (`Tick::action`). The executed action (with the spec's noise)
/// is clipped to the action space before it is sent. A fall ends the episode.
pub fn run_episode_driven(
    spec: &EpisodeSpec,
    hook: Option<TickHook>,
    learner: Option<&mut dyn Learner>,
) -> Result<EpisodeResult, String> {
    run_episode_labelled(spec, hook, learner, true)
}

/// As [`run_episode_driven`]; with `hook_labels` false the hook records no labels, so with a
/// learner that reads none the expert's MPC does not run (its clock only): the same episode
/// at about a quarter of the cost, and the hook's `Tick::action` and `Tick::out` torques are
/// zeros. Without labels a learner must drive.
pub fn run_episode_labelled(
    spec: &EpisodeSpec,
    mut hook: Option<TickHook>,
    mut learner: Option<&mut dyn Learner>,
    hook_labels: bool,
) -> Result<EpisodeResult, String> {
    validate(spec, learner.is_some())?;
    if !hook_labels && learner.is_none() {
        return Err("an episode without labels needs a learner to drive it".into());
    }
    let model = Arc::new(Go1Model::builtin(&spec.physics_params()).map_err(|e| e.to_string())?);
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
    // The expert keeps its configured (nominal) model knowledge, stance_damping_comp included:
    // spec.model is the simulated truth, which a real controller does not know.
    let mut expert = Expert::new(spec.expert.clone(), dt, spec.gait)?;
    let stand_s = spec.expert.stand_s;
    let window_start = stand_s + spec.ramp_s;
    let end = window_start + spec.window_s;
    let ticks = (end / dt).round() as u64;
    let space = &spec.action_space;
    let mut noise = Xoshiro256PlusPlus::seed_from_u64(spec.seed ^ NOISE_SALT);

    let mut state = LowState::empty(0);
    let mut truth = SimTruth::empty(0);
    let mut r = EpisodeResult::default();
    let (mut n_win, mut sum_vx, mut sum_vx_err, mut sum_vy, mut sum_yaw) = (0u64, 0.0, 0.0, 0.0, 0.0);
    let (mut rep_sq, mut tau_sq, mut rep_n) = (0.0, 0.0, 0u64);
    let (mut clipped, mut actions) = (0u64, 0u64);
    let mut pushed = vec![false; spec.pushes.len()];
    let mut windowed = false;
    let mut prev_executed = [0.0; NUM_JOINTS];
    let mut cmd = Command {
        vx: spec.speed,
        vy: 0.0,
        yaw_rate: spec.yaw_rate,
        gait: spec.gait,
    };
    let mut next_segment = 0;
    let labels = (hook.is_some() && hook_labels) || learner.as_ref().is_none_or(|l| l.reads_labels());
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
        }
        for (p, done) in spec.pushes.iter().zip(&mut pushed) {
            let due = match p.clock {
                PushClock::Window => windowed && t - window_start >= p.at_s,
                PushClock::Episode => t >= p.at_s,
            };
            if due && !*done {
                env.apply_push(p.force, p.duration_s);
                *done = true;
            }
        }
        let obs = Observation::from_messages(&state, &truth);
        let (out, action) = if labels {
            let out = expert.step(&obs, &cmd);
            let action = space.from_torque(&obs.q, &obs.dq, &out.tau);
            clipped += action.iter().filter(|a| a.abs() >= space.clip).count() as u64;
            actions += NUM_JOINTS as u64;
            (out, action)
        } else {
            (expert.step_clock(&obs, &cmd), [0.0; NUM_JOINTS])
        };
        let push = env.push_force();
        let tick_view = |executed| Tick {
            t,
            state: &state,
            truth: &truth,
            obs: &obs,
            command: &cmd,
            out: &out,
            action: &action,
            executed,
            prev_executed: &prev_executed,
            push,
        };
        let mut executed = match learner.as_deref_mut() {
            Some(l) => l.act(&tick_view(&prev_executed)),
            None => action,
        };
        if spec.action_noise_std > 0.0 {
            for a in &mut executed {
                *a += spec.action_noise_std * gaussian(&mut noise);
            }
        }
        for a in &mut executed {
            // A non-finite action means the nominal pose, as `ActionSpace::target` sends it.
            *a = if a.is_finite() {
                a.clamp(-space.clip, space.clip)
            } else {
                0.0
            };
        }
        if let Some(h) = hook.as_mut() {
            h(&tick_view(&executed));
        }
        match &spec.drive {
            Drive::Torque => env.set_command(&out.cmd),
            Drive::ActionSpace => env.set_command(&space.command(&executed)),
        }
        for _ in 0..env.substeps() {
            if !labels {
                env.step_substep();
                continue;
            }
            let (q, dq) = (env.joint_q(), env.joint_dq());
            let pd = space.torque(&action, &q, &dq);
            for (j, (&want, &got)) in out.tau.iter().zip(&pd).enumerate() {
                let e = clamp_tau(j, want);
                rep_sq += (clamp_tau(j, got) - e).powi(2);
                tau_sq += e * e;
            }
            rep_n += NUM_JOINTS as u64;
            env.step_substep();
        }
        prev_executed = executed;
        r.ticks += 1;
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
