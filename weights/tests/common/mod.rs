//! Scratch directories and editors that damage one thing in a valid weights directory.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gaitd_weights::{Manifest, MANIFEST_FILE};
use safetensors::tensor::{Dtype, View};

/// A directory under the system temp dir, unique per process and test, removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(test: &str) -> Scratch {
        let p = std::env::temp_dir().join(format!("gaitd-weights-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Scratch(p)
    }

    pub fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Small hidden sizes keep the tests fast; the checks do not depend on them.
pub const HIDDEN: [usize; 2] = [32, 16];

/// Valid random weights in `scratch/weights`.
pub fn weights(scratch: &Scratch) -> PathBuf {
    let dir = scratch.join("weights");
    gaitd_weights::write_random(&dir, 3, &HIDDEN).unwrap();
    dir
}

pub struct RawTensor {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl View for &RawTensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        (&self.data[..]).into()
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn read_manifest(dir: &Path) -> Manifest {
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).unwrap();
    toml::from_str(&text).unwrap()
}

fn write_manifest(dir: &Path, m: &Manifest) {
    std::fs::write(dir.join(MANIFEST_FILE), m.to_toml().unwrap()).unwrap();
}

/// Edits the tensors, re-serialises them and fixes `tensors_bytes`, so only the edit is wrong.
pub fn edit_tensors(dir: &Path, edit: impl FnOnce(&mut BTreeMap<String, RawTensor>)) {
    let mut m = read_manifest(dir);
    let path = dir.join(&m.tensors);
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: BTreeMap<String, RawTensor> = st
        .tensors()
        .into_iter()
        .map(|(name, t)| {
            let raw = RawTensor {
                dtype: t.dtype(),
                shape: t.shape().to_vec(),
                data: t.data().to_vec(),
            };
            (name, raw)
        })
        .collect();
    edit(&mut tensors);
    let out = safetensors::serialize(tensors.iter().map(|(k, v)| (k.as_str(), v)), None).unwrap();
    std::fs::write(&path, &out).unwrap();
    m.tensors_bytes = out.len() as u64;
    write_manifest(dir, &m);
}

/// Edits the parsed manifest and writes it back.
pub fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut Manifest)) {
    let mut m = read_manifest(dir);
    edit(&mut m);
    write_manifest(dir, &m);
}

/// Edits the manifest's text (for things the struct cannot hold).
pub fn edit_manifest_text(dir: &Path, edit: impl FnOnce(String) -> String) {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, edit(text)).unwrap();
}
