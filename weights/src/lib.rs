//! The dreamer weights format (a directory with `manifest.toml` and a safetensors file), the
//! observation layout every network is trained on, and writers for random and trained weights.
//! See README.md for the format.

use std::collections::BTreeSet;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

mod error;
mod manifest;
mod network;
pub mod obs;
mod write;

pub use error::WeightsError;
pub use manifest::{
    Control, FieldSpec, Manifest, NetworkSpec, Normalisation, ObservationSpec, RewardSpec, TrainingSpec,
};
pub use network::{Activation, Layer, Network, Role};
pub use write::{random, random_manifest, serialise_tensors, write, write_random, Summary};

pub const FORMAT: &str = "gaitd-dreamer";
/// 2: the value net has one output per reward term; `[reward] scales` and `gamma`; `[training]`.
/// 3: the estimator network and the frame's `base_lin_vel` slot.
pub const FORMAT_VERSION: u32 = 3;
pub const MANIFEST_FILE: &str = "manifest.toml";
/// The tensors file name the writers here use.
pub const TENSORS_FILE: &str = "dreamer.safetensors";
/// The reward net's outputs, in order.
pub const REWARD_TERMS: [&str; 4] = ["velocity", "energy", "angular_velocity", "action_continuity"];
/// Largest hidden layer accepted.
pub const MAX_HIDDEN: usize = 4096;
/// The paper's hidden sizes.
pub const PAPER_HIDDEN: [usize; 2] = [256, 128];

/// Validated weights: every network fits its role and every value is finite.
#[derive(Clone, Debug, PartialEq)]
pub struct Dreamer {
    pub manifest: Manifest,
    pub policy: Network,
    pub dynamics: Network,
    pub reward: Network,
    pub value: Network,
    pub estimator: Network,
}

impl Dreamer {
    pub fn network(&self, role: Role) -> &Network {
        match role {
            Role::Policy => &self.policy,
            Role::Dynamics => &self.dynamics,
            Role::Reward => &self.reward,
            Role::Value => &self.value,
            Role::Estimator => &self.estimator,
        }
    }

    /// In `Role::ALL` order.
    pub fn networks(&self) -> [&Network; 5] {
        Role::ALL.map(|r| self.network(r))
    }

    /// Validates `manifest` and builds the networks from the bytes of its tensors file;
    /// `path` only names that file in errors.
    pub fn from_parts(manifest: Manifest, tensors: &[u8], path: &Path) -> Result<Dreamer, WeightsError> {
        manifest.validate()?;
        if tensors.len() as u64 != manifest.tensors_bytes {
            return Err(WeightsError::TensorsSize {
                path: path.to_path_buf(),
                found: tensors.len() as u64,
                expected: manifest.tensors_bytes,
            });
        }
        let st = SafeTensors::deserialize(tensors).map_err(|source| WeightsError::SafeTensors {
            path: path.to_path_buf(),
            source,
        })?;
        let mut expected = BTreeSet::new();
        let mut nets = Vec::with_capacity(Role::ALL.len());
        for role in Role::ALL {
            let spec = manifest.network(role).expect("validated");
            let mut layers = Vec::with_capacity(spec.activations.len());
            for (i, &activation) in spec.activations.iter().enumerate() {
                let (inputs, outputs) = (spec.sizes[i], spec.sizes[i + 1]);
                let w = tensor_name(role.name(), i, "weight");
                let b = tensor_name(role.name(), i, "bias");
                let weight = read_tensor(&st, &w, &[outputs, inputs])?;
                let bias = read_tensor(&st, &b, &[outputs])?;
                expected.insert(w);
                expected.insert(b);
                layers.push(Layer {
                    inputs,
                    outputs,
                    activation,
                    weight,
                    bias,
                });
            }
            nets.push(Network {
                name: role.name().into(),
                layers,
            });
        }
        let mut names = st.names();
        names.sort_unstable();
        if let Some(extra) = names.into_iter().find(|n| !expected.contains(*n)) {
            return Err(WeightsError::UnexpectedTensor { name: extra.into() });
        }
        let [policy, dynamics, reward, value, estimator] =
            <[Network; 5]>::try_from(nets).expect("one network per role");
        Ok(Dreamer {
            manifest,
            policy,
            dynamics,
            reward,
            value,
            estimator,
        })
    }
}

/// `"{net}.{i}.weight"` / `"{net}.{i}.bias"`.
pub fn tensor_name(network: &str, layer: usize, kind: &str) -> String {
    format!("{network}.{layer}.{kind}")
}

fn read_tensor(st: &SafeTensors, name: &str, shape: &[usize]) -> Result<Vec<f32>, WeightsError> {
    let t = st
        .tensor(name)
        .map_err(|_| WeightsError::MissingTensor { name: name.into() })?;
    if t.dtype() != Dtype::F32 {
        return Err(WeightsError::Dtype {
            name: name.into(),
            found: format!("{:?}", t.dtype()),
        });
    }
    if t.shape() != shape {
        return Err(WeightsError::Shape {
            name: name.into(),
            expected: shape.to_vec(),
            found: t.shape().to_vec(),
        });
    }
    // safetensors checked data length = shape × 4; the bytes need not be 4-aligned.
    let mut out = Vec::with_capacity(t.data().len() / 4);
    for (index, c) in t.data().chunks_exact(4).enumerate() {
        let value = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        if !value.is_finite() {
            return Err(WeightsError::NonFinite {
                name: name.into(),
                index,
                value,
            });
        }
        out.push(value);
    }
    Ok(out)
}

/// Loads and validates a weights directory: the manifest, then the tensors file's size, then
/// its safetensors header, then every tensor.
pub fn load(dir: &Path) -> Result<Dreamer, WeightsError> {
    let manifest_path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&manifest_path).map_err(|source| WeightsError::Read {
        path: manifest_path.clone(),
        source,
    })?;
    let manifest = Manifest::from_toml(&text, &manifest_path)?;
    let tensors_path = dir.join(&manifest.tensors);
    let read_err = |source| WeightsError::Read {
        path: tensors_path.clone(),
        source,
    };
    // Size first, so a truncated file is named as such before a large read.
    let len = std::fs::metadata(&tensors_path).map_err(read_err)?.len();
    if len != manifest.tensors_bytes {
        return Err(WeightsError::TensorsSize {
            path: tensors_path,
            found: len,
            expected: manifest.tensors_bytes,
        });
    }
    let bytes = std::fs::read(&tensors_path).map_err(read_err)?;
    Dreamer::from_parts(manifest, &bytes, &tensors_path)
}
