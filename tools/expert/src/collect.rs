//! Data generation for the dreamer: many expert episodes on in-process simulators (all cores),
//! with random gait vectors, frequencies and speed commands that change mid-episode, recorded
//! tick by tick into safetensors shards plus a `dataset.toml` manifest.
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
use crate::episode::{run_episode, EpisodeSpec, Segment, Tick};
use crate::expert::ExpertConfig;
use crate::gait::Gait;
use crate::{uniform, write_atomic};

pub const FORMAT: &str = "gaitd-expert-dataset/1";

/// Every tensor of a shard: name, dtype, values per tick, meaning. Legs and joints are in
/// Unitree order (FR, FL, RR, RL; hip, thigh, calf).
pub const FIELDS: [(&str, &str, usize, &str); 21] = [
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
        "the torque in the learning action space (see manifest)",
    ),
    (
        "power_w",
        "f32",
        1,
        "mechanical power sum |tau*dq| over the last tick, W",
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

/// The episode specs of a dataset: each starts on a random gait and speed and changes
/// command (speed in [0, 2] m/s, yaw rate in ±0.5 rad/s, half of the time a new gait) every
/// `segment_s` ± 50%.
pub fn episode_specs(size: &CollectSize, seed: u64, expert: &ExpertConfig) -> Vec<EpisodeSpec> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..size.episodes)
        .map(|i| {
            let gait = random_gait(&mut rng);
            let mut spec = EpisodeSpec::flat(gait, uniform(&mut rng, 0.0, 2.0), 0.0);
            // One long ramp: the episode ends before any window.
            spec.set_expert(expert.clone());
            spec.ramp_s = size.episode_s - spec.expert.stand_s;
            spec.window_s = 0.0;
            spec.seed = i as u64;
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

    fn push(&mut self, episode: i32, k: &Tick) {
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
        self.f("tau", out.tau);
        self.f("action", *k.action);
        self.f("power_w", [k.truth.power_w]);
        self.u("done", [0]);
        self.u("fell", [0]);
        self.ticks += 1;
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
        let tmp = path.with_extension("partial");
        safetensors::serialize_to_file(views, Some(meta), &tmp)
            .map_err(|e| format!("{}: {e}", tmp.display()))?;
        std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// Runs the episodes on every core, one shard per `episodes_per_shard` episodes, then writes
/// the manifest. Returns it.
pub fn collect(dir: &Path, size: &CollectSize, seed: u64, expert: &ExpertConfig) -> Result<Manifest, String> {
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
    expert.validate()?;
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let manifest_path = dir.join("dataset.toml");
    if manifest_path.exists() {
        return Err(format!(
            "{} exists: refusing to overwrite a dataset",
            manifest_path.display()
        ));
    }
    let specs = episode_specs(size, seed, expert);
    let chunks: Vec<(usize, &[EpisodeSpec])> = specs.chunks(size.episodes_per_shard).enumerate().collect();
    let shards: Vec<ShardInfo> = chunks
        .par_iter()
        .map(|&(shard, chunk)| {
            let mut cols = Columns::default();
            let mut falls = 0;
            for (i, spec) in chunk.iter().enumerate() {
                let episode = (shard * size.episodes_per_shard + i) as i32;
                let mut hook = |k: &Tick| cols.push(episode, k);
                let r = run_episode(spec, Some(&mut hook))?;
                cols.end_episode(r.fell);
                falls += usize::from(r.fell);
            }
            let file = format!("shard-{shard:04}.safetensors");
            let meta = HashMap::from([
                ("format".to_string(), FORMAT.to_string()),
                ("episodes".to_string(), chunk.len().to_string()),
            ]);
            cols.write(&dir.join(&file), meta)?;
            Ok(ShardInfo {
                file,
                episodes: chunk.len(),
                ticks: cols.ticks,
                falls,
            })
        })
        .collect::<Result<_, String>>()?;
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
