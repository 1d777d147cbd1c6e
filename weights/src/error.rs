use std::path::PathBuf;

/// Everything that can be wrong with a weights directory, one variant per problem, so callers
/// and tests can tell them apart and the message says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("manifest {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("manifest: format is \"{found}\", expected \"{expected}\"")]
    Format { found: String, expected: &'static str },
    #[error("manifest: format_version is {found}, this build reads version {supported}{}", version_hint(*found))]
    FormatVersion { found: i64, supported: u32 },
    #[error("manifest: observation.layout_hash \"{value}\" is not a hex u64 (like \"0x0123456789abcdef\")")]
    LayoutHashSyntax { value: String },
    #[error(
        "the weights were made for another observation layout: layout hash {found:#018x}, \
         this build's layout is {expected:#018x}"
    )]
    LayoutHash { expected: u64, found: u64 },
    #[error("manifest: observation.history is {found}, this build uses {expected} frames")]
    History { expected: usize, found: usize },
    #[error("manifest: observation.fields[{index}] is {found}, this build's layout has {expected}")]
    FieldMismatch {
        index: usize,
        expected: String,
        found: String,
    },
    #[error("manifest: network \"{name}\" is missing (policy, dynamics, reward and value are required)")]
    MissingNetwork { name: String },
    #[error("manifest: unknown network \"{name}\" (only policy, dynamics, reward and value)")]
    UnknownNetwork { name: String },
    #[error("network {network}: {which} is {found}, expected {expected}")]
    NetworkSize {
        network: String,
        which: String,
        expected: String,
        found: usize,
    },
    #[error("network {network}: {found} activations for {expected} layers")]
    ActivationCount {
        network: String,
        expected: usize,
        found: usize,
    },
    #[error("{field} is invalid: {why}")]
    InvalidValue { field: String, why: String },
    #[error("tensors file {path}: {}", size_problem(*found, *expected))]
    TensorsSize {
        path: PathBuf,
        found: u64,
        expected: u64,
    },
    #[error("tensors file {path} is not valid safetensors: {source}")]
    SafeTensors {
        path: PathBuf,
        source: safetensors::SafeTensorError,
    },
    #[error("tensor {name} is missing")]
    MissingTensor { name: String },
    #[error("unexpected tensor {name} (not part of any network in the manifest)")]
    UnexpectedTensor { name: String },
    #[error("tensor {name} has dtype {found}, expected F32")]
    Dtype { name: String, found: String },
    #[error("tensor {name} has shape {found:?}, expected {expected:?}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("tensor {name} has a non-finite value ({value}) at flat index {index}")]
    NonFinite { name: String, index: usize, value: f32 },
    #[error("refusing to write weights to {path}: {why}")]
    Exists { path: PathBuf, why: &'static str },
    #[error("cannot serialise {what}: {message}")]
    Serialise { what: &'static str, message: String },
}

fn version_hint(found: i64) -> &'static str {
    match found {
        1 => {
            " (version 1's value network had one output; version 2 has one per reward term, \
             plus reward.scales and reward.gamma: retrain or re-export the weights)"
        }
        2 => {
            " (version 2 had no estimator network and no base_lin_vel slot in the frame: \
             retrain the weights with gaitd-train)"
        }
        _ => "",
    }
}

fn size_problem(found: u64, expected: u64) -> String {
    let what = if found < expected { "truncated" } else { "too long" };
    format!("{what}: {found} bytes, manifest says {expected}")
}
