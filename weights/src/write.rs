//! Writing weights: the general writer for trained networks and random weights for tests,
//! benchmarks and the demo.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use safetensors::{Dtype, View};

use crate::manifest::{Control, Manifest, NetworkSpec, Normalisation, ObservationSpec, RewardSpec};
use crate::network::{Activation, Layer, Network, Role};
use crate::obs::{ACTION_DIM, NUM_JOINTS, OBS_DIM};
use crate::{tensor_name, Dreamer, WeightsError, FORMAT, FORMAT_VERSION, MANIFEST_FILE, TENSORS_FILE};

/// Go1 standing pose, Unitree order.
const Q_NOMINAL: [f32; NUM_JOINTS] = [-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5];

/// What a writer produced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Summary {
    pub networks: usize,
    pub parameters: usize,
    /// Size of the tensors file.
    pub tensors_bytes: u64,
}

impl core::fmt::Display for Summary {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{} networks, {} parameters, {} bytes of tensors",
            self.networks, self.parameters, self.tensors_bytes
        )
    }
}

/// The manifest `write_random` writes, for the given hidden sizes (`tensors_bytes` is 0 until
/// written). Not validated: bad hidden sizes are reported when it is used.
pub fn random_manifest(hidden: &[usize]) -> Manifest {
    let mut action_scale = [0.25; ACTION_DIM];
    for hip in [0, 3, 6, 9] {
        action_scale[hip] = 0.125;
    }
    let networks = Role::ALL
        .into_iter()
        .map(|role| {
            let mut sizes = vec![role.inputs()];
            sizes.extend_from_slice(hidden);
            sizes.push(role.outputs());
            let mut activations = vec![Activation::Elu; hidden.len()];
            activations.push(Activation::Identity);
            (role.name().to_string(), NetworkSpec { sizes, activations })
        })
        .collect();
    Manifest {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        tensors: TENSORS_FILE.into(),
        tensors_bytes: 0,
        observation: ObservationSpec::current(),
        normalisation: Normalisation {
            obs_mean: vec![0.0; OBS_DIM],
            obs_std: vec![1.0; OBS_DIM],
        },
        control: Control {
            dt_s: 1.0 / 330.0,
            kp: 20.0,
            kd: 0.5,
            action_scale: action_scale.to_vec(),
            action_clip: 10.0,
            q_nominal: Q_NOMINAL.to_vec(),
        },
        reward: RewardSpec::with_alphas([1.0; 4]),
        networks,
        training: None,
    }
}

/// Random weights in memory (the manifest's `tensors_bytes` is 0): weights uniform in
/// ±sqrt(6/(in+out)), output layers × 0.01, biases 0, from Xoshiro256++ seeded with `seed`.
pub fn random(seed: u64, hidden: &[usize]) -> Result<Dreamer, WeightsError> {
    let manifest = random_manifest(hidden);
    manifest.validate()?;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let [policy, dynamics, reward, value, estimator] = Role::ALL.map(|role| {
        let spec = manifest.network(role).expect("random_manifest has every role");
        random_network(&mut rng, role, spec)
    });
    Ok(Dreamer {
        manifest,
        policy,
        dynamics,
        reward,
        value,
        estimator,
    })
}

fn random_network(rng: &mut Xoshiro256PlusPlus, role: Role, spec: &NetworkSpec) -> Network {
    let n = spec.activations.len();
    let layers = (0..n)
        .map(|i| {
            let (inputs, outputs) = (spec.sizes[i], spec.sizes[i + 1]);
            // Small outputs keep dynamics deltas and rewards small, so rollouts do not blow up.
            let scale = if i + 1 == n { 0.01 } else { 1.0 };
            let bound = (6.0 / (inputs + outputs) as f64).sqrt() * scale;
            let weight = (0..inputs * outputs)
                .map(|_| {
                    let u = gaitd_rt::sample::unit_f64(rng.next_u64());
                    ((2.0 * u - 1.0) * bound) as f32
                })
                .collect();
            Layer {
                inputs,
                outputs,
                activation: spec.activations[i],
                weight,
                bias: vec![0.0; outputs],
            }
        })
        .collect();
    Network {
        name: role.name().into(),
        layers,
    }
}

/// Writes random weights (see [`random`]) to a new directory `dir`.
pub fn write_random(dir: &Path, seed: u64, hidden: &[usize]) -> Result<Summary, WeightsError> {
    let d = random(seed, hidden)?;
    let tensors_bytes = write_counted(dir, &d.manifest, &d.networks())?;
    Ok(Summary {
        networks: Role::ALL.len(),
        parameters: d.networks().iter().map(|n| n.parameters()).sum(),
        tensors_bytes,
    })
}

/// Writes `networks` (one per role, any order) and the manifest with `tensors_bytes` filled in
/// to a new directory `dir`. Refuses a `dir` that already holds a manifest.toml (or anything
/// else); writes into a sibling `DIR.partial-<pid>` and renames it at the end, so a failure
/// leaves no half-written weights. What is written is validated as `load` would first.
pub fn write(
    dir: &Path,
    manifest_without_bytes: &Manifest,
    networks: &[&Network],
) -> Result<(), WeightsError> {
    write_counted(dir, manifest_without_bytes, networks).map(|_| ())
}

fn write_counted(dir: &Path, manifest: &Manifest, networks: &[&Network]) -> Result<u64, WeightsError> {
    refuse_existing(dir)?;
    manifest.validate()?;
    let bytes = serialise_tensors(manifest, networks)?;
    let mut m = manifest.clone();
    m.tensors_bytes = bytes.len() as u64;
    let text = m.to_toml()?;
    // Read back exactly what goes to disk, so a writer bug cannot produce weights that fail to load.
    let manifest_path = dir.join(MANIFEST_FILE);
    let parsed = Manifest::from_toml(&text, &manifest_path)?;
    Dreamer::from_parts(parsed, &bytes, &dir.join(&m.tensors))?;
    write_dir(
        dir,
        &[(m.tensors.as_str(), &bytes), (MANIFEST_FILE, text.as_bytes())],
    )?;
    Ok(m.tensors_bytes)
}

fn refuse_existing(dir: &Path) -> Result<(), WeightsError> {
    let refuse = |why| {
        Err(WeightsError::Exists {
            path: dir.to_path_buf(),
            why,
        })
    };
    let md = match std::fs::symlink_metadata(dir) {
        Ok(md) => md,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(WeightsError::Read {
                path: dir.to_path_buf(),
                source,
            })
        }
    };
    if !md.is_dir() {
        return refuse("it exists and is not a directory");
    }
    if dir.join(MANIFEST_FILE).exists() {
        return refuse("it already holds weights (manifest.toml); remove it or choose another directory");
    }
    let mut entries = std::fs::read_dir(dir).map_err(|source| WeightsError::Read {
        path: dir.to_path_buf(),
        source,
    })?;
    if entries.next().is_some() {
        return refuse("it exists and is not empty");
    }
    Ok(())
}

struct Tensor {
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl View for &Tensor {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn invalid(field: String, why: String) -> WeightsError {
    WeightsError::InvalidValue { field, why }
}

/// Checks the networks against the manifest and serialises them.
/// The safetensors file of `networks` (one per role) in memory, as `write` writes it.
pub fn serialise_tensors(manifest: &Manifest, networks: &[&Network]) -> Result<Vec<u8>, WeightsError> {
    let mut by_role = BTreeMap::new();
    for &net in networks {
        let role = Role::from_name(&net.name).ok_or_else(|| WeightsError::UnknownNetwork {
            name: net.name.clone(),
        })?;
        if by_role.insert(role, net).is_some() {
            return Err(invalid("networks".into(), format!("{} given twice", net.name)));
        }
    }
    let mut tensors = BTreeMap::new();
    for role in Role::ALL {
        let net = by_role.get(&role).ok_or_else(|| WeightsError::MissingNetwork {
            name: role.name().into(),
        })?;
        for (i, l) in net.layers.iter().enumerate() {
            if l.weight.len() != l.inputs * l.outputs || l.bias.len() != l.outputs {
                return Err(invalid(
                    format!("network {} layer {i}", net.name),
                    format!(
                        "{} weights and {} biases for {} inputs × {} outputs",
                        l.weight.len(),
                        l.bias.len(),
                        l.inputs,
                        l.outputs
                    ),
                ));
            }
            if i > 0 && l.inputs != net.layers[i - 1].outputs {
                return Err(invalid(
                    format!("network {} layer {i}", net.name),
                    format!(
                        "takes {} inputs, layer {} gives {}",
                        l.inputs,
                        i - 1,
                        net.layers[i - 1].outputs
                    ),
                ));
            }
            let w = Tensor {
                shape: vec![l.outputs, l.inputs],
                data: f32_bytes(&l.weight),
            };
            let b = Tensor {
                shape: vec![l.outputs],
                data: f32_bytes(&l.bias),
            };
            tensors.insert(tensor_name(role.name(), i, "weight"), w);
            tensors.insert(tensor_name(role.name(), i, "bias"), b);
        }
        let spec = net.spec();
        let want = manifest.network(role).expect("validated");
        if &spec != want {
            return Err(invalid(
                format!("networks.{}", role.name()),
                format!(
                    "the manifest says sizes {:?}, activations {:?}; the network has {:?}, {:?}",
                    want.sizes, want.activations, spec.sizes, spec.activations
                ),
            ));
        }
    }
    safetensors::serialize(tensors.iter().map(|(k, v)| (k.as_str(), v)), None).map_err(|e| {
        WeightsError::Serialise {
            what: "tensors",
            message: e.to_string(),
        }
    })
}

/// Writes `files` into `DIR.partial-<pid>` beside `dir`, then renames it to `dir`.
fn write_dir(dir: &Path, files: &[(&str, &[u8])]) -> Result<(), WeightsError> {
    let Some(name) = dir.file_name() else {
        return Err(WeightsError::Exists {
            path: dir.to_path_buf(),
            why: "it does not end in a directory name",
        });
    };
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |source| WeightsError::Write { path, source }
    };
    std::fs::create_dir_all(parent).map_err(werr(parent))?;
    let tmp: PathBuf = parent.join(format!(
        "{}.partial-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    // A leftover of this pid can only be from an earlier failed write of ours.
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(werr(&tmp))?;
    }
    std::fs::create_dir(&tmp).map_err(werr(&tmp))?;
    let result = (|| {
        for (file, bytes) in files {
            let path = tmp.join(file);
            let mut f = std::fs::File::create(&path).map_err(werr(&path))?;
            std::io::Write::write_all(&mut f, bytes).map_err(werr(&path))?;
            f.sync_all().map_err(werr(&path))?;
        }
        std::fs::rename(&tmp, dir).map_err(werr(dir))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}
