//! Reads `gaitd-expert collect` datasets (dataset.toml + safetensors shards) into episodes of
//! frames, labels and the truth the reward terms are computed from.

use std::path::Path;

use anyhow::{bail, Context, Result};
use gaitd_weights::obs::{ACTION_DIM, NUM_JOINTS, OBS_DIM};
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;

use crate::frames::{self, RawTick};

/// One recorded episode. Index `t` is a control tick.
#[derive(Debug, Clone, Default)]
pub struct Episode {
    /// Which dataset it came from (0 = the expert's, r = DAgger round r) and its index there.
    pub source: usize,
    pub index: usize,
    /// Raw-unit frames.
    pub frames: Vec<[f32; OBS_DIM]>,
    /// What was executed at `t` (clipped) and the expert's label for `t`.
    pub executed: Vec<[f32; ACTION_DIM]>,
    /// Empty when `unlabelled`.
    pub label: Vec<[f32; ACTION_DIM]>,
    /// From a dataset without the expert's labels (`Manifest::labelled` false): data for the
    /// planner's models, never for the policy.
    pub unlabelled: bool,
    /// Truth: body-frame linear velocity, gyro, requested command.
    pub vel_body: Vec<[f32; 3]>,
    pub gyro: Vec<[f32; 3]>,
    pub command: Vec<[f32; 3]>,
    /// Mean Σ|τ·q̇| over the physics substeps of the tick that ended at `t`, W.
    pub power_w: Vec<f32>,
    /// The episode ended in a fall (on its last tick).
    pub fell: bool,
    /// The episode's domain parameters as recorded (empty for older datasets).
    pub domain: Vec<f32>,
    /// The raw signals each frame was built from (only from [`load_raw`]).
    pub raw: Vec<RawTick>,
    /// Truth, where the dataset records it (empty otherwise): the feet's contacts (1 =
    /// touching; FR, FL, RR, RL) and the trunk's height, m.
    pub contact: Vec<[f32; 4]>,
    pub height: Vec<f32>,
    /// Truth, where the dataset records it (empty otherwise): the magnitude of the push on
    /// the trunk from the start of the tick, N.
    pub push_n: Vec<f32>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.frames.len()
    }
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

struct Shard<'a> {
    st: SafeTensors<'a>,
    ticks: usize,
}

impl Shard<'_> {
    fn f32s(&self, name: &str, width: usize) -> Result<Vec<f32>> {
        let t = self.st.tensor(name).with_context(|| format!("tensor {name}"))?;
        if t.dtype() != Dtype::F32 {
            bail!("tensor {name}: dtype {:?}, expected F32", t.dtype());
        }
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if v.len() != self.ticks * width {
            bail!(
                "tensor {name}: {} values, expected {} × {width}",
                v.len(),
                self.ticks
            );
        }
        Ok(v)
    }
    fn u8s(&self, name: &str) -> Result<Vec<u8>> {
        let t = self.st.tensor(name).with_context(|| format!("tensor {name}"))?;
        if t.dtype() != Dtype::U8 {
            bail!("tensor {name}: dtype {:?}, expected U8", t.dtype());
        }
        Ok(t.data().to_vec())
    }
    fn has(&self, name: &str) -> bool {
        self.st.names().contains(&name)
    }
}

fn arr<const N: usize>(v: &[f32], t: usize) -> [f32; N] {
    let mut a = [0.0; N];
    a.copy_from_slice(&v[t * N..(t + 1) * N]);
    a
}

/// Every episode of the dataset in `dir`, frames built with its manifest's nominal pose and
/// actions clipped at its clip; `source` tags them.
pub fn load(dir: &Path, source: usize) -> Result<Vec<Episode>> {
    load_with(dir, source, false)
}

/// As [`load`], keeping each tick's raw signals beside its frame (tests, replay).
pub fn load_raw(dir: &Path) -> Result<Vec<Episode>> {
    load_with(dir, 0, true)
}

fn load_with(dir: &Path, source: usize, keep_raw: bool) -> Result<Vec<Episode>> {
    let manifest = gaitd_expert::collect::read_manifest(dir).map_err(anyhow::Error::msg)?;
    // The exported weights carry the default action space (`export`), so the frames must too.
    let space = gaitd_expert::action_space::ActionSpace::default();
    if manifest.action_space != space {
        bail!(
            "{}: the dataset's action space {:?} is not the one gaitd-train builds frames and exports weights for ({:?})",
            dir.display(),
            manifest.action_space,
            space
        );
    }
    let q_nominal: [f32; NUM_JOINTS] = space.q_nominal.map(|v| v as f32);
    let (q_nominal, clip) = (&q_nominal, space.clip as f32);
    let mut out = Vec::new();
    for info in &manifest.shards {
        let path = dir.join(&info.file);
        let bytes = std::fs::read(&path).with_context(|| format!("{}", path.display()))?;
        let st = SafeTensors::deserialize(&bytes).with_context(|| format!("{}", path.display()))?;
        let shard = Shard {
            st,
            ticks: info.ticks,
        };
        let first = out.len();
        load_shard(&shard, source, q_nominal, clip, keep_raw, &mut out)
            .with_context(|| format!("{}", path.display()))?;
        if !manifest.labelled {
            for e in &mut out[first..] {
                e.label = Vec::new();
                e.unlabelled = true;
            }
        }
    }
    Ok(out)
}

fn load_shard(
    s: &Shard,
    source: usize,
    q_nominal: &[f32; NUM_JOINTS],
    clip: f32,
    keep_raw: bool,
    out: &mut Vec<Episode>,
) -> Result<()> {
    let episode = {
        let t = s.st.tensor("episode").context("tensor episode")?;
        t.data()
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect::<Vec<_>>()
    };
    if episode.len() != s.ticks {
        bail!("tensor episode: {} values, expected {}", episode.len(), s.ticks);
    }
    let q = s.f32s("q", 12)?;
    let dq = s.f32s("dq", 12)?;
    let quat = s.f32s("imu_quat", 4)?;
    let gyro = s.f32s("imu_gyro", 3)?;
    let vel = s.f32s("base_lin_vel_body", 3)?;
    let command = s.f32s("command", 3)?;
    let gait = s.f32s("gait", 5)?;
    let clock = s.f32s("clock", 1)?;
    let label = s.f32s("action", 12)?;
    let executed = if s.has("executed") {
        s.f32s("executed", 12)?
    } else {
        label.clone()
    };
    let power = s.f32s("power_w", 1)?;
    let fell = s.u8s("fell")?;
    let contact = if s.has("contact") {
        s.u8s("contact")?
    } else {
        Vec::new()
    };
    if !contact.is_empty() && contact.len() != s.ticks * 4 {
        bail!(
            "tensor contact: {} values, expected {} × 4",
            contact.len(),
            s.ticks
        );
    }
    let push = if s.has("push") {
        s.f32s("push", 3)?
    } else {
        Vec::new()
    };
    let base_pos = if s.has("base_pos") {
        s.f32s("base_pos", 3)?
    } else {
        Vec::new()
    };
    let domain_width = if s.has("domain") {
        s.st.tensor("domain")?.shape().get(1).copied().unwrap_or(1)
    } else {
        0
    };
    let domain = if domain_width > 0 {
        s.f32s("domain", domain_width)?
    } else {
        Vec::new()
    };
    let clipped = |a: [f32; ACTION_DIM]| a.map(|v| if v.is_finite() { v.clamp(-clip, clip) } else { 0.0 });
    let mut start = 0;
    while start < s.ticks {
        let id = episode[start];
        let mut end = start;
        while end < s.ticks && episode[end] == id {
            end += 1;
        }
        let mut e = Episode {
            source,
            index: id.max(0) as usize,
            fell: fell[end - 1] != 0,
            domain: if domain_width > 0 {
                domain[start * domain_width..(start + 1) * domain_width].to_vec()
            } else {
                Vec::new()
            },
            ..Episode::default()
        };
        for t in start..end {
            let exec = clipped(arr::<12>(&executed, t));
            let prev = |k: usize| {
                if t >= start + k {
                    clipped(arr::<12>(&executed, t - k))
                } else {
                    [0.0; ACTION_DIM]
                }
            };
            let raw = RawTick {
                q: arr(&q, t),
                dq: arr(&dq, t),
                imu_quat: arr(&quat, t),
                gyro: arr(&gyro, t),
                command: arr(&command, t),
                gait: arr(&gait, t),
                clock: clock[t],
                action: prev(1),
                last_action: prev(2),
            };
            e.frames.push(frames::build(&raw, q_nominal));
            if keep_raw {
                e.raw.push(raw);
            }
            e.executed.push(exec);
            e.label.push(clipped(arr::<12>(&label, t)));
            e.vel_body.push(arr(&vel, t));
            e.gyro.push(arr(&gyro, t));
            e.command.push(arr(&command, t));
            e.power_w.push(power[t]);
            if !contact.is_empty() {
                e.contact.push(std::array::from_fn(|i| contact[t * 4 + i] as f32));
            }
            if !base_pos.is_empty() {
                e.height.push(base_pos[t * 3 + 2]);
            }
            if !push.is_empty() {
                let f: [f32; 3] = arr(&push, t);
                e.push_n.push(f.iter().map(|x| x * x).sum::<f32>().sqrt());
            }
        }
        out.push(e);
        start = end;
    }
    Ok(())
}
