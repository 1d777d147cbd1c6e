//! Data generation for the dreamer: many episodes on in-process simulators (all cores), with
//! random gait vectors, frequencies and speed commands that change mid-episode, a randomised
//! robot and ground, and random pushes, recorded tick by tick into safetensors shards plus a
//! `dataset.toml` manifest. The robot is driven through the learning action space, by the
//! expert or (DAgger) by a learner the expert labels.
//!
//! The shards hold raw signals, not network observations: the observation layout is the
//! planner's (its weights manifest), so the training tools build observations from these.
//! Every file is written to a `.partial` name and renamed when complete; the manifest is
//! written last, so a directory with a manifest is a complete dataset.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rand_xoshiro::rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use crate::action_space::ActionSpace;
use crate::episode::{
    run_episode_labelled, Drive, EpisodeResult, EpisodeSpec, Learner, ModelParams, Push, PushClock, Segment,
    Tick, DOMAIN_FIELDS,
};
use crate::expert::ExpertConfig;
use crate::gait::Gait;
use crate::{uniform, write_atomic};
use gaitd_schema::NUM_JOINTS;

pub const FORMAT: &str = "gaitd-expert-dataset/2";

/// Width of the `domain` field: one value per [`DOMAIN_FIELDS`] name.
pub const DOMAIN_WIDTH: usize = DOMAIN_FIELDS.len();

/// Every tensor of a shard: name, dtype, values per tick, meaning. Legs and joints are in
/// Unitree order (FR, FL, RR, RL; hip, thigh, calf). Row t holds the state at the start of
/// control tick t and what was decided and sent for tick t.
pub const FIELDS: [(&str, &str, usize, &str); 24] = [
    ("episode", "i32", 1, "episode index in the dataset"),
    ("time_s", "f32", 1, "time since the episode started"),
    ("q", "f32", 12, "joint positions, rad"),
    ("dq", "f32", 12, "joint speeds, rad/s"),
    ("imu_quat", "f32", 4, "trunk orientation (w, x, y, z)"),
    ("imu_gyro", "f32", 3, "body angular velocity, rad/s"),
    ("base_pos", "f32", 3, "truth: trunk origin, world, m"),
    (
        "base_lin_vel_body",
        "f32",
        3,
        "truth: trunk linear velocity, body frame, m/s",
    ),
    ("command", "f32", 3, "requested (vx, vy, yaw rate)"),
    ("command_filtered", "f32", 3, "the expert's rate-limited command"),
    (
        "gait",
        "f32",
        5,
        "gait in force (theta1, theta2, theta3, freq Hz, duty)",
    ),
    (
        "gait_target",
        "f32",
        4,
        "requested gait (theta1, theta2, theta3, freq Hz)",
    ),
    ("clock", "f32", 1, "gait clock g in [0, 1)"),
    ("foot_phase", "f32", 4, "each leg's phase in [0, 1)"),
    ("stance", "u8", 4, "planned stance (1) or swing (0)"),
    ("contact", "u8", 4, "truth: foot touches the ground"),
    ("tau", "f32", 12, "expert joint torque before clamping, N·m"),
    (
        "action",
        "f32",
        12,
        "the label: the expert torque in the learning action space (see manifest)",
    ),
    (
        "executed",
        "f32",
        12,
        "the action sent this tick (expert's or learner's, plus noise), clipped",
    ),
    (
        "power_w",
        "f32",
        1,
        "truth: mean over the physics substeps of sum |tau*dq| during the tick that ended at \
         this row's state (driven by the previous row's executed action; 0 on an episode's \
         first row), W",
    ),
    (
        "push",
        "f32",
        3,
        "truth: push force on the trunk from the start of this tick, world frame, N",
    ),
    (
        "domain",
        "f32",
        DOMAIN_WIDTH,
        "the episode's ground_friction, payload_kg, latency_s, joint_damping (N·m·s/rad), \
         joint_frictionloss (N·m), joint_armature (kg·m²), mass_scale, motor_strength",
    ),
    ("done", "u8", 1, "1 on the last tick of an episode"),
    ("fell", "u8", 1, "1 on the last tick of an episode that fell"),
];

#[derive(Debug, Clone, Copy)]
pub struct CollectSize {
    pub episodes: usize,
    pub episode_s: f64,
    pub episodes_per_shard: usize,
    /// Mean time between command changes, s.
    pub segment_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ShardInfo {
    pub file: String,
    pub episodes: usize,
    pub ticks: usize,
    pub falls: usize,
}

/// Ranges the episodes' domain is drawn from (uniform; `[x, x]` fixes a value).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DomainRanges {
    pub ground_friction: [f64; 2],
    pub payload_kg: [f64; 2],
    /// Command latency, s.
    pub latency_s: [f64; 2],
    pub joint_damping: [f64; 2],
    pub joint_frictionloss: [f64; 2],
    pub joint_armature: [f64; 2],
    pub mass_scale: [f64; 2],
    pub motor_strength: [f64; 2],
    /// Pushes per episode (inclusive), each horizontal in a random direction, starting at a
    /// random time after the stand.
    pub pushes: [u32; 2],
    pub push_force_n: [f64; 2],
    pub push_duration_s: [f64; 2],
}

impl Default for DomainRanges {
    fn default() -> Self {
        DomainRanges {
            ground_friction: [0.4, 1.0],
            payload_kg: [0.0, 2.0],
            latency_s: [0.0, 0.010],
            joint_damping: [0.5, 2.5],
            joint_frictionloss: [0.0, 0.3],
            joint_armature: [0.005, 0.02],
            mass_scale: [0.9, 1.1],
            motor_strength: [0.9, 1.1],
            pushes: [0, 3],
            push_force_n: [20.0, 80.0],
            push_duration_s: [0.1, 0.2],
        }
    }
}

impl DomainRanges {
    /// No randomisation: the nominal robot on the default ground, no pushes.
    pub fn nominal() -> Self {
        let m = ModelParams::default();
        let point = |x: f64| [x, x];
        DomainRanges {
            ground_friction: point(gaitd_sim::model::PhysicsParams::default().ground_friction),
            payload_kg: point(0.0),
            latency_s: point(0.0),
            joint_damping: point(m.joint_damping),
            joint_frictionloss: point(m.joint_frictionloss),
            joint_armature: point(m.joint_armature),
            mass_scale: point(m.mass_scale),
            motor_strength: point(m.motor_strength),
            pushes: [0, 0],
            push_force_n: point(0.0),
            push_duration_s: point(0.1),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        for (name, [lo, hi]) in [
            ("ground_friction", self.ground_friction),
            ("payload_kg", self.payload_kg),
            ("latency_s", self.latency_s),
            ("joint_damping", self.joint_damping),
            ("joint_frictionloss", self.joint_frictionloss),
            ("joint_armature", self.joint_armature),
            ("mass_scale", self.mass_scale),
            ("motor_strength", self.motor_strength),
            ("push_force_n", self.push_force_n),
            ("push_duration_s", self.push_duration_s),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(format!(
                    "domain range {name} [{lo}, {hi}] must be finite with lo <= hi"
                ));
            }
        }
        if self.pushes[0] > self.pushes[1] || self.pushes[1] > 20 {
            return Err(format!(
                "domain range pushes {:?} must be ordered and <= 20",
                self.pushes
            ));
        }
        // The physics checks the rest (each value names its field when a spec is built).
        Ok(())
    }
}

/// One episode of a dataset, in the manifest: enough to report coverage.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeInfo {
    pub episode: usize,
    pub shard: String,
    pub seed: u64,
    pub ticks: usize,
    pub fell: bool,
    /// A learner chose the executed actions (else the expert).
    pub learner: bool,
    pub action_noise_std: f64,
    pub pushes: usize,
    /// Same order as `Manifest::domain_fields`.
    pub domain: Vec<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FieldInfo {
    pub name: String,
    pub dtype: String,
    pub width: usize,
    pub meaning: String,
}

/// `dataset.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub control_dt_s: f64,
    pub leg_order: String,
    pub seed: u64,
    pub episodes: usize,
    pub ticks: usize,
    pub falls: usize,
    pub action_space: ActionSpace,
    pub expert: ExpertConfig,
    pub fields: Vec<FieldInfo>,
    pub shards: Vec<ShardInfo>,
    /// "action_space" (the executed action is what the PD law ran) or "torque".
    #[serde(default)]
    pub drive: String,
    #[serde(default)]
    pub action_noise_std: f64,
    #[serde(default)]
    pub domain_ranges: Option<DomainRanges>,
    #[serde(default)]
    pub domain_fields: Vec<String>,
    #[serde(default)]
    pub episode_info: Vec<EpisodeInfo>,
    /// The first this many episodes are steady (`collect::steady`).
    #[serde(default)]
    pub steady_episodes: usize,
    /// Whether the expert labelled every tick (`action`, `tau`). A dataset without labels
    /// (NaN there; learners drove every episode) is data for the planner's models, never for
    /// cloning.
    #[serde(default = "labelled_default")]
    pub labelled: bool,
}

fn labelled_default() -> bool {
    true
}

impl Manifest {
    /// (name, min, mean, max) of every domain value over the episodes.
    pub fn domain_coverage(&self) -> Vec<(String, f64, f64, f64)> {
        let n = self.episode_info.len().max(1) as f64;
        self.domain_fields
            .iter()
            .enumerate()
            .map(|(k, name)| {
                let v = self.episode_info.iter().filter_map(|e| e.domain.get(k).copied());
                let (lo, hi, sum) = v.fold((f64::INFINITY, f64::NEG_INFINITY, 0.0), |(lo, hi, s), x| {
                    (lo.min(x), hi.max(x), s + x)
                });
                (name.clone(), lo, sum / n, hi)
            })
            .collect()
    }
}

/// A random gait: a third of the time one of the named gaits, otherwise a uniform vector.
fn random_gait(rng: &mut Xoshiro256PlusPlus) -> Gait {
    let freq = uniform(rng, 2.0, 4.0);
    let pick = rng.next_u64() % 6;
    let mut g = match pick {
        0 | 1 => Gait::named()[(rng.next_u64() % 4) as usize].1,
        _ => Gait::new(
            [
                uniform(rng, 0.0, 1.0),
                uniform(rng, 0.0, 1.0),
                uniform(rng, 0.0, 1.0),
            ],
            freq,
        ),
    };
    g.freq_hz = freq;
    g
}

/// The episode specs of a dataset with the default [`DomainRanges`].
pub fn episode_specs(size: &CollectSize, seed: u64, expert: &ExpertConfig) -> Vec<EpisodeSpec> {
    episode_specs_in(size, seed, expert, &DomainRanges::default())
}

/// Seeds the domain draws apart from the commands, so the same seed gives the same commands
/// with or without randomisation.
const DOMAIN_SALT: u64 = 0x646f_6d61_696e_5f72;

/// The episode specs of a dataset: each starts on a random gait and speed and changes
/// command (speed in [0, 2] m/s, yaw rate in ±0.5 rad/s, half of the time a new gait) every
/// `segment_s` ± 50%; ground, robot, latency and pushes are drawn from `ranges`. Every episode
/// is driven through the action space.
pub fn episode_specs_in(
    size: &CollectSize,
    seed: u64,
    expert: &ExpertConfig,
    ranges: &DomainRanges,
) -> Vec<EpisodeSpec> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut drng = Xoshiro256PlusPlus::seed_from_u64(seed ^ DOMAIN_SALT);
    let draw = |rng: &mut Xoshiro256PlusPlus, [lo, hi]: [f64; 2]| uniform(rng, lo, hi);
    (0..size.episodes)
        .map(|i| {
            let gait = random_gait(&mut rng);
            let mut spec = EpisodeSpec::flat(gait, uniform(&mut rng, 0.0, 2.0), 0.0);
            // One long ramp: the episode ends before any window.
            spec.set_expert(expert.clone());
            spec.ramp_s = size.episode_s - spec.expert.stand_s;
            spec.window_s = 0.0;
            spec.seed = i as u64;
            spec.drive = Drive::ActionSpace;
            let mut t = spec.expert.stand_s + size.segment_s * uniform(&mut rng, 0.5, 1.5);
            let mut g = gait;
            while t < size.episode_s {
                if rng.next_u64() % 2 == 0 {
                    g = random_gait(&mut rng);
                }
                spec.segments.push(Segment {
                    at_s: t,
                    speed: uniform(&mut rng, 0.0, 2.0),
                    yaw_rate: uniform(&mut rng, -0.5, 0.5),
                    gait: g,
                });
                t += size.segment_s * uniform(&mut rng, 0.5, 1.5);
            }

            let d = &mut drng;
            spec.ground_friction = draw(d, ranges.ground_friction);
            spec.payload_kg = draw(d, ranges.payload_kg);
            spec.latency_s = draw(d, ranges.latency_s);
            spec.model = ModelParams {
                joint_damping: draw(d, ranges.joint_damping),
                joint_frictionloss: draw(d, ranges.joint_frictionloss),
                joint_armature: draw(d, ranges.joint_armature),
                mass_scale: draw(d, ranges.mass_scale),
                motor_strength: draw(d, ranges.motor_strength),
            };
            let [lo, hi] = ranges.pushes;
            let n = lo + (d.next_u64() % (hi - lo + 1) as u64) as u32;
            // Pushes start a second after the stand and end half a second before the end.
            let (t0, t1) = (spec.expert.stand_s + 1.0, size.episode_s - 0.5);
            if t1 > t0 {
                for _ in 0..n {
                    let angle = uniform(d, 0.0, std::f64::consts::TAU);
                    let f = draw(d, ranges.push_force_n);
                    spec.pushes.push(Push {
                        at_s: uniform(d, t0, t1),
                        force: [f * angle.cos(), f * angle.sin(), 0.0],
                        duration_s: draw(d, ranges.push_duration_s),
                        clock: PushClock::Episode,
                    });
                }
                spec.pushes.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
            }
            spec
        })
        .collect()
}

#[derive(Default)]
struct Columns {
    f32s: HashMap<&'static str, Vec<f32>>,
    u8s: HashMap<&'static str, Vec<u8>>,
    i32s: Vec<i32>,
    ticks: usize,
}

impl Columns {
    fn f(&mut self, name: &'static str, v: impl IntoIterator<Item = f64>) {
        self.f32s
            .entry(name)
            .or_default()
            .extend(v.into_iter().map(|x| x as f32));
    }
    fn u(&mut self, name: &'static str, v: impl IntoIterator<Item = u8>) {
        self.u8s.entry(name).or_default().extend(v);
    }

    fn push(&mut self, episode: i32, domain: &[f64; DOMAIN_WIDTH], k: &Tick, labelled: bool) {
        let (o, out, c) = (k.obs, k.out, k.command);
        self.i32s.push(episode);
        self.f("time_s", [k.t]);
        self.f("q", o.q);
        self.f("dq", o.dq);
        self.f("imu_quat", o.quat);
        self.f("imu_gyro", o.gyro);
        self.f("base_pos", o.base_pos);
        self.f("base_lin_vel_body", k.truth.base_lin_vel_body);
        self.f("command", [c.vx, c.vy, c.yaw_rate]);
        self.f("command_filtered", out.cmd_filtered);
        let g = out.gait;
        self.f("gait", [g.theta[0], g.theta[1], g.theta[2], g.freq_hz, g.duty]);
        let t = c.gait;
        self.f("gait_target", [t.theta[0], t.theta[1], t.theta[2], t.freq_hz]);
        self.f("clock", [out.clock_g]);
        self.f("foot_phase", out.foot_phase);
        self.u("stance", out.stance.map(u8::from));
        self.u("contact", k.truth.contact);
        // Without labels the MPC did not run: NaN, never a plausible zero torque.
        let label = |v: [f64; NUM_JOINTS]| if labelled { v } else { [f64::NAN; NUM_JOINTS] };
        self.f("tau", label(out.tau));
        self.f("action", label(*k.action));
        self.f("executed", *k.executed);
        self.f("power_w", [k.truth.power_w]);
        self.f("push", k.push);
        self.f("domain", *domain);
        self.u("done", [0]);
        self.u("fell", [0]);
        self.ticks += 1;
    }

    /// Appends `other`'s ticks after this one's.
    fn append(&mut self, other: Columns) {
        for (k, v) in other.f32s {
            self.f32s.entry(k).or_default().extend(v);
        }
        for (k, v) in other.u8s {
            self.u8s.entry(k).or_default().extend(v);
        }
        self.i32s.extend(other.i32s);
        self.ticks += other.ticks;
    }

    fn end_episode(&mut self, fell: bool) {
        if self.ticks == 0 {
            return;
        }
        if let Some(d) = self.u8s.get_mut("done").and_then(|v| v.last_mut()) {
            *d = 1;
        }
        if let Some(f) = self.u8s.get_mut("fell").and_then(|v| v.last_mut()) {
            *f = u8::from(fell);
        }
    }

    fn write(&self, path: &Path, meta: HashMap<String, String>) -> Result<(), String> {
        let i32_bytes: Vec<u8> = self.i32s.iter().flat_map(|v| v.to_le_bytes()).collect();
        let f32_bytes: HashMap<&str, Vec<u8>> = self
            .f32s
            .iter()
            .map(|(k, v)| (*k, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
            .collect();
        let mut views = Vec::new();
        for (name, dtype, width, _) in FIELDS {
            let shape = if width == 1 {
                vec![self.ticks]
            } else {
                vec![self.ticks, width]
            };
            let (dt, bytes): (Dtype, &[u8]) = match dtype {
                "i32" => (Dtype::I32, &i32_bytes),
                "u8" => (Dtype::U8, self.u8s.get(name).map_or(&[][..], |v| v.as_slice())),
                _ => (Dtype::F32, f32_bytes.get(name).map_or(&[][..], |v| v.as_slice())),
            };
            let view = TensorView::new(dt, shape, bytes).map_err(|e| format!("tensor {name}: {e}"))?;
            views.push((name, view));
        }
        gaitd_service::files::write_atomic_via(path, |tmp| {
            safetensors::serialize_to_file(views, Some(meta), tmp).map_err(std::io::Error::other)
        })
        .map_err(|e| e.to_string())
    }
}

/// Makes the learner of episode `i` (None: the expert drives that episode).
pub type MakeLearner<'a> = &'a (dyn Fn(usize) -> Option<Box<dyn Learner>> + Sync);

/// How a dataset is collected beyond its size.
#[derive(Clone, Copy)]
pub struct CollectOptions<'a> {
    pub domain: DomainRanges,
    /// `Drive::ActionSpace` (default): what is recorded as executed is what the PD law ran.
    /// `Drive::Torque` sends the expert's torques (no learner, no noise; executed = label).
    pub drive: Drive,
    /// Gaussian noise on the executed action, action units (the expert keeps labelling).
    pub action_noise_std: f64,
    /// Per episode: a learner that drives while the expert labels, or None for the expert.
    pub make_learner: Option<MakeLearner<'a>>,
    /// The first `steady` episodes are steady (see [`steady`]); the rest as `domain` says.
    pub steady: usize,
    /// Whether the expert labels every tick. Without (a learner that reads no labels must
    /// drive every episode) its MPC does not run: about four times the ticks per second, and
    /// the dataset's `action` and `tau` are NaN.
    pub labels: bool,
}

impl Default for CollectOptions<'_> {
    fn default() -> Self {
        CollectOptions {
            domain: DomainRanges::default(),
            drive: Drive::ActionSpace,
            action_noise_std: 0.0,
            make_learner: None,
            steady: 0,
            labels: true,
        }
    }
}

/// An episode made steady: the nominal robot on the default ground, no pushes or latency, and
/// its first gait and speed held to the end (no command changes). The closed-loop checks run
/// in these conditions; a learner's DAgger episodes need them too, or it is corrected only in
/// the few seconds before the randomised episodes' falls.
pub fn steady(spec: &mut EpisodeSpec) {
    let nominal = EpisodeSpec::flat(spec.gait, spec.speed, 0.0);
    spec.segments.clear();
    spec.pushes.clear();
    spec.ground_friction = nominal.ground_friction;
    spec.payload_kg = nominal.payload_kg;
    spec.latency_s = nominal.latency_s;
    spec.model = nominal.model;
}

/// The expert drives every episode (default randomisation, no action noise). Runs the
/// episodes on every core, one shard per `episodes_per_shard` episodes, then writes the
/// manifest. Returns it.
pub fn collect(dir: &Path, size: &CollectSize, seed: u64, expert: &ExpertConfig) -> Result<Manifest, String> {
    collect_opts(dir, size, seed, expert, &CollectOptions::default())
}

/// DAgger: episode `i` is driven by `make_learner(i)` (the expert when it returns None), with
/// `noise_std` action noise, while the expert labels every tick; default randomisation.
pub fn collect_with(
    dir: &Path,
    size: &CollectSize,
    seed: u64,
    expert: &ExpertConfig,
    make_learner: MakeLearner<'_>,
    noise_std: f64,
) -> Result<Manifest, String> {
    let opts = CollectOptions {
        action_noise_std: noise_std,
        make_learner: Some(make_learner),
        ..CollectOptions::default()
    };
    collect_opts(dir, size, seed, expert, &opts)
}

/// One recorded episode: its ticks, result, and whether a learner drove it.
type Recorded = (Columns, EpisodeResult, bool);

fn record(
    episode: usize,
    spec: &EpisodeSpec,
    make_learner: Option<MakeLearner<'_>>,
    labels: bool,
) -> Result<Recorded, String> {
    let mut cols = Columns::default();
    let domain = spec.domain();
    let mut learner = make_learner.and_then(|f| f(episode));
    let r = {
        let mut hook = |k: &Tick| cols.push(episode as i32, &domain, k, labels);
        let l = learner.as_mut().map(|b| &mut **b as &mut dyn Learner);
        run_episode_labelled(spec, Some(&mut hook), l, labels)
            .map_err(|e| format!("episode {episode}: {e}"))?
    };
    cols.end_episode(r.fell);
    Ok((cols, r, learner.is_some()))
}

/// The general form of [`collect`] and [`collect_with`].
pub fn collect_opts(
    dir: &Path,
    size: &CollectSize,
    seed: u64,
    expert: &ExpertConfig,
    opts: &CollectOptions,
) -> Result<Manifest, String> {
    if size.episodes == 0 || size.episodes_per_shard == 0 {
        return Err("episodes and episodes per shard must be >= 1".into());
    }
    if !(size.episode_s.is_finite() && size.episode_s > expert.stand_s && size.episode_s <= 3600.0) {
        return Err(format!(
            "episode length {} s must be in ({}, 3600] s",
            size.episode_s, expert.stand_s
        ));
    }
    if !(size.segment_s.is_finite() && size.segment_s > 0.1) {
        return Err(format!("segment length {} s must be > 0.1 s", size.segment_s));
    }
    if !(opts.action_noise_std.is_finite() && opts.action_noise_std >= 0.0) {
        return Err(format!(
            "action noise {} must be finite and >= 0",
            opts.action_noise_std
        ));
    }
    if !opts.labels && opts.make_learner.is_none() {
        return Err("a dataset without labels needs a learner to drive its episodes".into());
    }
    expert.validate()?;
    opts.domain.validate()?;
    let mut specs = episode_specs_in(size, seed, expert, &opts.domain);
    for (i, s) in specs.iter_mut().enumerate() {
        s.action_noise_std = opts.action_noise_std;
        s.drive = opts.drive;
        if i < opts.steady {
            steady(s);
        }
    }
    // A bad range shows here, naming the field, before anything is written.
    for s in &specs {
        s.physics_params().validate().map_err(|e| e.to_string())?;
    }
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let manifest_path = dir.join("dataset.toml");
    if manifest_path.exists() {
        return Err(format!(
            "{} exists: refusing to overwrite a dataset",
            manifest_path.display()
        ));
    }
    let chunks: Vec<(usize, &[EpisodeSpec])> = specs.chunks(size.episodes_per_shard).enumerate().collect();
    let shards: Vec<(ShardInfo, Vec<EpisodeInfo>)> = chunks
        .par_iter()
        .map(|&(shard, chunk)| {
            let first = shard * size.episodes_per_shard;
            // Episodes of a shard run in parallel too, so a single shard uses every core.
            let runs: Vec<Recorded> = chunk
                .par_iter()
                .enumerate()
                .map(|(i, spec)| record(first + i, spec, opts.make_learner, opts.labels))
                .collect::<Result<_, String>>()?;
            let file = format!("shard-{shard:04}.safetensors");
            let mut cols = Columns::default();
            let mut infos = Vec::new();
            for (i, (c, r, learner)) in runs.into_iter().enumerate() {
                let spec = &chunk[i];
                infos.push(EpisodeInfo {
                    episode: first + i,
                    shard: file.clone(),
                    seed: spec.seed,
                    ticks: c.ticks,
                    fell: r.fell,
                    learner,
                    action_noise_std: spec.action_noise_std,
                    pushes: spec.pushes.len(),
                    domain: spec.domain().to_vec(),
                });
                cols.append(c);
            }
            let meta = HashMap::from([
                ("format".to_string(), FORMAT.to_string()),
                ("episodes".to_string(), chunk.len().to_string()),
            ]);
            cols.write(&dir.join(&file), meta)?;
            let info = ShardInfo {
                file,
                episodes: chunk.len(),
                ticks: cols.ticks,
                falls: infos.iter().filter(|e| e.fell).count(),
            };
            Ok((info, infos))
        })
        .collect::<Result<_, String>>()?;
    let (shards, episode_info): (Vec<ShardInfo>, Vec<Vec<EpisodeInfo>>) = shards.into_iter().unzip();
    let manifest = Manifest {
        format: FORMAT.into(),
        control_dt_s: gaitd_sim::model::PhysicsParams::default().control_dt,
        leg_order: "FR, FL, RR, RL (Unitree); joints hip, thigh, calf".into(),
        seed,
        episodes: size.episodes,
        ticks: shards.iter().map(|s| s.ticks).sum(),
        falls: shards.iter().map(|s| s.falls).sum(),
        action_space: specs[0].action_space.clone(),
        expert: expert.clone(),
        fields: FIELDS
            .iter()
            .map(|(n, d, w, m)| FieldInfo {
                name: n.to_string(),
                dtype: d.to_string(),
                width: *w,
                meaning: m.to_string(),
            })
            .collect(),
        shards,
        drive: match opts.drive {
            Drive::ActionSpace => "action_space",
            Drive::Torque => "torque",
        }
        .into(),
        action_noise_std: opts.action_noise_std,
        domain_ranges: Some(opts.domain),
        domain_fields: DOMAIN_FIELDS.iter().map(|s| s.to_string()).collect(),
        episode_info: episode_info.into_iter().flatten().collect(),
        steady_episodes: opts.steady.min(size.episodes),
        labelled: opts.labels,
    };
    let text = toml::to_string(&manifest).map_err(|e| e.to_string())?;
    write_atomic(&manifest_path, text.as_bytes())?;
    Ok(manifest)
}

/// Reads a dataset's manifest.
pub fn read_manifest(dir: &Path) -> Result<Manifest, String> {
    let p: PathBuf = dir.join("dataset.toml");
    let text = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
    toml::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_steady_episode_keeps_its_first_command_on_the_nominal_robot() {
        let size = CollectSize {
            episodes: 8,
            episode_s: 14.0,
            episodes_per_shard: 8,
            segment_s: 2.0,
        };
        let specs = episode_specs(&size, 9, &ExpertConfig::default());
        let nominal = EpisodeSpec::flat(specs[0].gait, 0.0, 0.0).domain();
        // The randomised episodes differ from the nominal robot and change command; made
        // steady, only their own first gait and speed (and their seed) are left.
        assert!(specs
            .iter()
            .all(|s| !s.segments.is_empty() && s.domain() != nominal));
        assert!(specs.iter().any(|s| !s.pushes.is_empty()));
        for mut s in specs {
            let (gait, speed, seed, ramp) = (s.gait, s.speed, s.seed, s.ramp_s);
            steady(&mut s);
            assert!(s.segments.is_empty() && s.pushes.is_empty());
            assert_eq!(s.domain(), nominal);
            assert_eq!((s.gait, s.speed, s.seed, s.ramp_s), (gait, speed, seed, ramp));
        }
    }
}
