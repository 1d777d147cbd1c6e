//! `manifest.toml`: what the tensors file holds and how the networks were trained to be used.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize, Serializer};

use crate::network::{Activation, Role};
use crate::obs::{self, ACTION_DIM, HISTORY, NUM_JOINTS, OBS_DIM};
use crate::{WeightsError, FORMAT, FORMAT_VERSION, MAX_HIDDEN, REWARD_TERMS};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always "gaitd-dreamer".
    pub format: String,
    pub format_version: u32,
    /// File name of the safetensors file, in the manifest's directory.
    pub tensors: String,
    /// Exact size of the tensors file, so a truncated file is named as such.
    pub tensors_bytes: u64,
    pub observation: ObservationSpec,
    pub normalisation: Normalisation,
    pub control: Control,
    pub reward: RewardSpec,
    /// policy, dynamics, reward, value and estimator; no others.
    pub networks: BTreeMap<String, NetworkSpec>,
    /// What the weights were trained on and how well (informational; random weights omit it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<TrainingSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    /// `OBS_LAYOUT_HASH` in hex (TOML integers are signed).
    pub layout_hash: String,
    pub history: usize,
    pub fields: Vec<FieldSpec>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSpec {
    pub name: String,
    pub size: usize,
}

/// `n(o) = (o − obs_mean) / obs_std`, per observation float.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    #[serde(serialize_with = "short_f32s")]
    pub obs_mean: Vec<f32>,
    #[serde(serialize_with = "short_f32s")]
    pub obs_std: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Control {
    /// The step the dynamics model predicts, s (the daemon checks it equals its tick).
    pub dt_s: f64,
    #[serde(serialize_with = "short_f32")]
    pub kp: f32,
    #[serde(serialize_with = "short_f32")]
    pub kd: f32,
    /// `q_des = q_nominal + action_scale ⊙ a`, per joint.
    #[serde(serialize_with = "short_f32s")]
    pub action_scale: Vec<f32>,
    /// Actions are clipped to ±action_clip.
    #[serde(serialize_with = "short_f32")]
    pub action_clip: f32,
    #[serde(serialize_with = "short_f32s")]
    pub q_nominal: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardSpec {
    /// The reward net's outputs, in order: exactly `REWARD_TERMS`. The value net has one
    /// output per term, in the same order.
    pub terms: Vec<String>,
    /// Each term is trained as r_i / scale_i, so no term swamps the others: the reward and
    /// value nets' outputs are in these scaled units (raw = scaled × scale).
    #[serde(serialize_with = "short_f32s")]
    pub scales: Vec<f32>,
    /// The discount the value net was trained with: the planner must bootstrap with the same.
    #[serde(serialize_with = "short_f32")]
    pub gamma: f32,
    /// α1..α4 the weights suggest for deployment (informational: the planner's config decides).
    #[serde(serialize_with = "short_f32s")]
    pub value_alphas: Vec<f32>,
}

/// A summary of the training data and its metrics, for people and reports; nothing reads it
/// to run. Every field is optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingSpec {
    /// The tool (and version) that trained the weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool: Option<String>,
    /// When they were written, e.g. "2025-01-31T12:00:00Z".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created_utc: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Episodes and control ticks of data trained on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ticks: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dagger_rounds: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub notes: Option<String>,
    /// Named results (validation losses, returns, …), each finite.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub metrics: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkSpec {
    /// Input, hidden..., output.
    pub sizes: Vec<usize>,
    /// One per layer.
    pub activations: Vec<Activation>,
}

// TOML floats are f64: write each f32 as its shortest decimal so 0.1 stays "0.1", unless that
// would not read back as the same f32.
fn short(x: f32) -> f64 {
    match x.to_string().parse::<f64>() {
        Ok(d) if d as f32 == x => d,
        _ => x as f64,
    }
}

fn short_f32<S: Serializer>(x: &f32, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(short(*x))
}

fn short_f32s<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
    s.collect_seq(v.iter().map(|&x| short(x)))
}

impl Control {
    /// Joint `j`'s position target for action `a`: `q_nominal + action_scale·clip(a)`; a
    /// non-finite action means the nominal pose.
    pub fn q_des(&self, j: usize, a: f32) -> f32 {
        let a = if a.is_finite() {
            a.clamp(-self.action_clip, self.action_clip)
        } else {
            0.0
        };
        self.q_nominal[j] + self.action_scale[j] * a
    }

    /// The action whose target is `q_des` for joint `j`, clipped (non-finite: 0).
    pub fn action(&self, j: usize, q_des: f32) -> f32 {
        let a = (q_des - self.q_nominal[j]) / self.action_scale[j];
        if a.is_finite() {
            a.clamp(-self.action_clip, self.action_clip)
        } else {
            0.0
        }
    }
}

impl ObservationSpec {
    /// This build's layout.
    pub fn current() -> ObservationSpec {
        ObservationSpec {
            layout_hash: format!("{:#018x}", obs::OBS_LAYOUT_HASH),
            history: HISTORY,
            fields: obs::FIELDS
                .iter()
                .map(|f| FieldSpec {
                    name: f.name.to_string(),
                    size: f.size,
                })
                .collect(),
        }
    }
}

impl RewardSpec {
    /// The required terms with the given α1..α4, unit scales and γ = 0.99.
    pub fn with_alphas(value_alphas: [f32; 4]) -> RewardSpec {
        RewardSpec {
            terms: REWARD_TERMS.iter().map(|t| t.to_string()).collect(),
            scales: vec![1.0; REWARD_TERMS.len()],
            gamma: 0.99,
            value_alphas: value_alphas.to_vec(),
        }
    }
}

impl Manifest {
    /// Parses and validates manifest text; `path` only names the file in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Manifest, WeightsError> {
        // Format and version first: another version's fields would otherwise read as unknown.
        #[derive(Deserialize)]
        struct Head {
            format: Option<String>,
            format_version: Option<i64>,
        }
        if let Ok(head) = toml::from_str::<Head>(text) {
            if let Some(found) = head.format.filter(|f| f != FORMAT) {
                return Err(WeightsError::Format {
                    found,
                    expected: FORMAT,
                });
            }
            if let Some(v) = head.format_version.filter(|&v| v != FORMAT_VERSION as i64) {
                return Err(WeightsError::FormatVersion {
                    found: v,
                    supported: FORMAT_VERSION,
                });
            }
        }
        let m: Manifest = toml::from_str(text).map_err(|e| WeightsError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        m.validate()?;
        Ok(m)
    }

    pub fn to_toml(&self) -> Result<String, WeightsError> {
        toml::to_string(self).map_err(|e| WeightsError::Serialise {
            what: "manifest",
            message: e.to_string(),
        })
    }

    /// `observation.layout_hash` as a number ("0x" prefix optional).
    pub fn layout_hash(&self) -> Result<u64, WeightsError> {
        let v = self.observation.layout_hash.trim();
        let digits = v.strip_prefix("0x").or_else(|| v.strip_prefix("0X")).unwrap_or(v);
        let bad = || WeightsError::LayoutHashSyntax {
            value: self.observation.layout_hash.clone(),
        };
        if digits.is_empty() || digits.len() > 16 || !digits.chars().all(|c| c.is_ascii_hexdigit()) {
            return Err(bad());
        }
        u64::from_str_radix(digits, 16).map_err(|_| bad())
    }

    pub fn network(&self, role: Role) -> Option<&NetworkSpec> {
        self.networks.get(role.name())
    }

    /// Every check that needs only the manifest (not the tensors file).
    pub fn validate(&self) -> Result<(), WeightsError> {
        if self.format != FORMAT {
            return Err(WeightsError::Format {
                found: self.format.clone(),
                expected: FORMAT,
            });
        }
        if self.format_version != FORMAT_VERSION {
            return Err(WeightsError::FormatVersion {
                found: self.format_version.into(),
                supported: FORMAT_VERSION,
            });
        }
        let t = &self.tensors;
        if t.is_empty() || t == "." || t == ".." || t.contains(['/', '\\']) {
            return Err(invalid("tensors", format!("\"{t}\" must be a plain file name")));
        }
        self.validate_observation()?;
        self.validate_networks()?;
        self.validate_values()
    }

    fn validate_observation(&self) -> Result<(), WeightsError> {
        let found = self.layout_hash()?;
        if found != obs::OBS_LAYOUT_HASH {
            return Err(WeightsError::LayoutHash {
                expected: obs::OBS_LAYOUT_HASH,
                found,
            });
        }
        if self.observation.history != HISTORY {
            return Err(WeightsError::History {
                expected: HISTORY,
                found: self.observation.history,
            });
        }
        let theirs = &self.observation.fields;
        for i in 0..obs::FIELDS.len().max(theirs.len()) {
            let ours = obs::FIELDS.get(i);
            let found = theirs.get(i);
            if ours.map(|f| (f.name, f.size)) != found.map(|f| (f.name.as_str(), f.size)) {
                return Err(WeightsError::FieldMismatch {
                    index: i,
                    expected: ours.map_or("no field".into(), |f| format!("{} (size {})", f.name, f.size)),
                    found: found.map_or("missing".into(), |f| format!("{} (size {})", f.name, f.size)),
                });
            }
        }
        Ok(())
    }

    fn validate_networks(&self) -> Result<(), WeightsError> {
        for role in Role::ALL {
            if self.network(role).is_none() {
                return Err(WeightsError::MissingNetwork {
                    name: role.name().into(),
                });
            }
        }
        if let Some(name) = self.networks.keys().find(|n| Role::from_name(n).is_none()) {
            return Err(WeightsError::UnknownNetwork { name: name.clone() });
        }
        for role in Role::ALL {
            let spec = &self.networks[role.name()];
            let size_err = |which: String, expected: String, found: usize| WeightsError::NetworkSize {
                network: role.name().into(),
                which,
                expected,
                found,
            };
            let s = &spec.sizes;
            if s.len() < 3 {
                return Err(size_err(
                    "the number of sizes".into(),
                    "at least 3 (input, one or more hidden layers, output)".into(),
                    s.len(),
                ));
            }
            if s[0] != role.inputs() {
                return Err(size_err("the input size".into(), role.inputs().to_string(), s[0]));
            }
            let out = s[s.len() - 1];
            if out != role.outputs() {
                return Err(size_err(
                    "the output size".into(),
                    role.outputs().to_string(),
                    out,
                ));
            }
            for (i, &h) in s[1..s.len() - 1].iter().enumerate() {
                if !(1..=MAX_HIDDEN).contains(&h) {
                    return Err(size_err(
                        format!("hidden layer {} size", i + 1),
                        format!("1..={MAX_HIDDEN}"),
                        h,
                    ));
                }
            }
            if spec.activations.len() != s.len() - 1 {
                return Err(WeightsError::ActivationCount {
                    network: role.name().into(),
                    expected: s.len() - 1,
                    found: spec.activations.len(),
                });
            }
        }
        Ok(())
    }

    fn validate_values(&self) -> Result<(), WeightsError> {
        let n = &self.normalisation;
        check_all("normalisation.obs_mean", &n.obs_mean, OBS_DIM, |_| None)?;
        check_all("normalisation.obs_std", &n.obs_std, OBS_DIM, |x| {
            (x <= 0.0).then_some("must be > 0")
        })?;

        let c = &self.control;
        if !(c.dt_s.is_finite() && c.dt_s > 0.0) {
            return Err(invalid(
                "control.dt_s",
                format!("{} must be finite and > 0", c.dt_s),
            ));
        }
        check_scalar("control.kp", c.kp, |x| (x < 0.0).then_some("must be ≥ 0"))?;
        check_scalar("control.kd", c.kd, |x| (x < 0.0).then_some("must be ≥ 0"))?;
        check_scalar("control.action_clip", c.action_clip, |x| {
            (x <= 0.0).then_some("must be > 0")
        })?;
        check_all("control.action_scale", &c.action_scale, ACTION_DIM, |x| {
            (x <= 0.0).then_some("must be > 0")
        })?;
        check_all("control.q_nominal", &c.q_nominal, NUM_JOINTS, |_| None)?;

        let r = &self.reward;
        if r.terms.iter().map(String::as_str).ne(REWARD_TERMS) {
            return Err(invalid(
                "reward.terms",
                format!("{:?} must be exactly {REWARD_TERMS:?}", r.terms),
            ));
        }
        check_all("reward.scales", &r.scales, REWARD_TERMS.len(), |x| {
            (x <= 0.0).then_some("must be > 0")
        })?;
        check_scalar("reward.gamma", r.gamma, |x| {
            (x <= 0.0 || x > 1.0).then_some("must be in (0, 1]")
        })?;
        check_all("reward.value_alphas", &r.value_alphas, REWARD_TERMS.len(), |_| {
            None
        })?;
        if let Some(t) = &self.training {
            // TOML integers are i64: a larger count could not be written.
            for (field, v) in [
                ("training.seed", t.seed),
                ("training.episodes", t.episodes),
                ("training.ticks", t.ticks),
            ] {
                if let Some(v) = v.filter(|&v| v > i64::MAX as u64) {
                    return Err(invalid(field, format!("{v} must be ≤ {}", i64::MAX)));
                }
            }
            for (name, &v) in &t.metrics {
                if !v.is_finite() {
                    return Err(invalid(
                        &format!("training.metrics.{name}"),
                        format!("{v} is not finite"),
                    ));
                }
            }
        }
        Ok(())
    }
}

fn invalid(field: &str, why: String) -> WeightsError {
    WeightsError::InvalidValue {
        field: field.into(),
        why,
    }
}

fn check_scalar(field: &str, x: f32, rule: impl Fn(f32) -> Option<&'static str>) -> Result<(), WeightsError> {
    if !x.is_finite() {
        return Err(invalid(field, format!("{x} is not finite")));
    }
    match rule(x) {
        Some(why) => Err(invalid(field, format!("{x} {why}"))),
        None => Ok(()),
    }
}

fn check_all(
    field: &str,
    v: &[f32],
    len: usize,
    rule: impl Fn(f32) -> Option<&'static str>,
) -> Result<(), WeightsError> {
    if v.len() != len {
        return Err(invalid(field, format!("has {} values, expected {len}", v.len())));
    }
    for (i, &x) in v.iter().enumerate() {
        // Name the observation field too: "obs_std[14] (base_ang_vel…)" is easier to trace.
        let name = if len == OBS_DIM {
            let f = obs::FIELDS
                .iter()
                .find(|f| (f.offset..f.offset + f.size).contains(&i));
            f.map_or(format!("{field}[{i}]"), |f| {
                format!("{field}[{i}] ({}[{}])", f.name, i - f.offset)
            })
        } else {
            format!("{field}[{i}]")
        };
        check_scalar(&name, x, &rule)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_hash_parses_hex() {
        let mut m = crate::random_manifest(&[256, 128]);
        assert_eq!(m.layout_hash().unwrap(), obs::OBS_LAYOUT_HASH);
        m.observation.layout_hash = "ABCDEF".into();
        assert_eq!(m.layout_hash().unwrap(), 0xabcdef);
        for bad in ["", "0x", "0xfffffffffffffffff", "0x12g4", "-1", "0x+1"] {
            m.observation.layout_hash = bad.into();
            assert!(
                matches!(m.layout_hash(), Err(WeightsError::LayoutHashSyntax { .. })),
                "{bad}"
            );
        }
    }

    #[test]
    fn short_floats_round_trip() {
        for x in [0.1f32, 1.0 / 3.0, -1.5, 1e-30, f32::MAX, f32::MIN_POSITIVE, 0.0] {
            assert_eq!(short(x) as f32, x);
        }
        assert_eq!(short(0.1), 0.1f64);
    }

    #[test]
    fn obs_std_error_names_the_observation_field() {
        let mut m = crate::random_manifest(&[8]);
        m.normalisation.obs_std[4] = 0.0;
        let e = m.validate().unwrap_err().to_string();
        assert!(
            e.contains("obs_std[4] (base_ang_vel[1])") && e.contains("> 0"),
            "{e}"
        );
    }

    #[test]
    fn manifest_text_round_trips() {
        let m = crate::random_manifest(&[256, 128]);
        let text = m.to_toml().unwrap();
        let back = Manifest::from_toml(&text, Path::new("manifest.toml")).unwrap();
        assert_eq!(back, m);
        assert!(text.contains("action_scale = [0.125, 0.25, 0.25"), "{text}");
    }
}
