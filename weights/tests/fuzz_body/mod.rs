//! Bytes in, a verdict out: the shared body of the `weights_manifest` and `weights_load` fuzz
//! targets (tools/fuzz) and of the bounded property tests in `fuzz_manifest.rs`. Every `assert!`
//! here is an invariant of loading; the library itself must answer with a `WeightsError`, never
//! a panic.
#![allow(dead_code)]

use std::path::Path;
use std::sync::OnceLock;

use gaitd_weights::{random, serialise_tensors, Dreamer, Manifest, Role, WeightsError};

/// Small hidden sizes keep a valid tensors file about 20 KB; the checks do not depend on them.
pub const HIDDEN: [usize; 1] = [2];
pub const MANIFEST_PATH: &str = "manifest.toml";
pub const TENSORS_PATH: &str = "dreamer.safetensors";

/// Random weights as a manifest (with `tensors_bytes` filled in) and its tensors file, in memory.
pub fn make_parts(seed: u64, hidden: &[usize]) -> (Manifest, Vec<u8>) {
    let d = random(seed, hidden).expect("valid hidden sizes");
    let bytes = serialise_tensors(&d.manifest, &d.networks()).expect("serialise");
    let mut m = d.manifest;
    m.tensors_bytes = bytes.len() as u64;
    (m, bytes)
}

/// The valid parts every check starts from, built once per process.
pub fn valid_parts() -> &'static (Manifest, Vec<u8>) {
    static PARTS: OnceLock<(Manifest, Vec<u8>)> = OnceLock::new();
    PARTS.get_or_init(|| make_parts(11, &HIDDEN))
}

/// What any error must offer: a message, naming the file where there is one.
pub fn check_error(e: &WeightsError) {
    let msg = e.to_string();
    assert!(!msg.is_empty(), "{e:?}");
    match e {
        WeightsError::Parse { .. } => assert!(msg.contains(MANIFEST_PATH), "{msg}"),
        WeightsError::TensorsSize { .. } | WeightsError::SafeTensors { .. } => {
            assert!(msg.contains(TENSORS_PATH), "{msg}")
        }
        _ => {}
    }
}

/// Parses manifest text; an accepted manifest is valid and reads back as itself.
pub fn check_manifest_text(text: &str) -> Result<Manifest, WeightsError> {
    let path = Path::new(MANIFEST_PATH);
    let r = Manifest::from_toml(text, path);
    match &r {
        Ok(m) => {
            m.validate().expect("from_toml validates");
            let again = m.to_toml().expect("a valid manifest serialises");
            let back = Manifest::from_toml(&again, path).expect("a written manifest reads back");
            assert_eq!(&back, m);
        }
        Err(e) => check_error(e),
    }
    r
}

/// Builds the networks; accepted weights have exactly the manifest's shapes and finite values,
/// and a non-finite value is reported where it is.
pub fn check_tensors(manifest: &Manifest, bytes: &[u8]) -> Result<Dreamer, WeightsError> {
    let r = Dreamer::from_parts(manifest.clone(), bytes, Path::new(TENSORS_PATH));
    match &r {
        Ok(d) => {
            assert_eq!(bytes.len() as u64, manifest.tensors_bytes);
            for role in Role::ALL {
                let net = d.network(role);
                assert_eq!(Some(&net.spec()), manifest.network(role));
                for l in &net.layers {
                    assert_eq!(l.weight.len(), l.inputs * l.outputs);
                    assert_eq!(l.bias.len(), l.outputs);
                    assert!(l.weight.iter().chain(&l.bias).all(|x| x.is_finite()));
                }
            }
        }
        Err(WeightsError::NonFinite { name, index, value }) => {
            assert!(!value.is_finite());
            let st = safetensors::SafeTensors::deserialize(bytes).expect("parsed before values are read");
            let data = st.tensor(name).expect("named tensor exists").data().to_vec();
            let at = &data[index * 4..index * 4 + 4];
            assert!(!f32::from_le_bytes([at[0], at[1], at[2], at[3]]).is_finite());
        }
        Err(e) => check_error(e),
    }
    r
}

/// Length of the safetensors header (the JSON after the 8-byte length prefix).
pub fn header_len(bytes: &[u8]) -> usize {
    u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize
}

/// The `weights_load` fuzz target: the first byte picks how the rest becomes a tensors file
/// (raw; a cut, byte edits or a new header of the valid file; or a manifest and a file both
/// fuzzed), always with a manifest whose `tensors_bytes` matches, so the checks past the size
/// are reached.
pub fn check_load_bytes(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let (valid_manifest, valid) = valid_parts();
    let sized = |len: usize| {
        let mut m = valid_manifest.clone();
        m.tensors_bytes = len as u64;
        m
    };
    match mode % 5 {
        0 => {
            let _ = check_tensors(&sized(rest.len()), rest);
        }
        1 => {
            let mut cut = [0u8; 4];
            let n = rest.len().min(4);
            cut[..n].copy_from_slice(&rest[..n]);
            let cut = u32::from_le_bytes(cut) as usize % valid.len();
            check_truncation(valid_manifest, valid, cut);
        }
        2 => {
            let mut bytes = valid.clone();
            for e in rest.chunks_exact(5) {
                let at = u32::from_le_bytes([e[0], e[1], e[2], e[3]]) as usize % bytes.len();
                bytes[at] ^= e[4];
            }
            let _ = check_tensors(valid_manifest, &bytes);
        }
        3 => {
            // A new header before the valid data: the fuzzer writes the JSON.
            let data_start = 8 + header_len(valid);
            let mut bytes = (rest.len() as u64).to_le_bytes().to_vec();
            bytes.extend_from_slice(rest);
            bytes.extend_from_slice(&valid[data_start..]);
            let _ = check_tensors(&sized(bytes.len()), &bytes);
        }
        _ => {
            // Manifest text, a 0xff, then the tensors file (0xff never occurs in UTF-8).
            let split = rest.iter().position(|&b| b == 0xff).unwrap_or(rest.len());
            let text = String::from_utf8_lossy(&rest[..split]);
            let tensors = rest.get(split + 1..).unwrap_or(&[]);
            if let Ok(mut m) = check_manifest_text(&text) {
                m.tensors_bytes = tensors.len() as u64;
                let _ = check_tensors(&m, tensors);
            }
        }
    }
}

/// A tensors file cut to `cut` bytes is refused: by size against the real manifest, and as a
/// broken file against a manifest that claims the cut size.
pub fn check_truncation(manifest: &Manifest, valid: &[u8], cut: usize) {
    assert!(cut < valid.len());
    match check_tensors(manifest, &valid[..cut]) {
        Err(WeightsError::TensorsSize { found, expected, .. }) => {
            assert_eq!((found, expected), (cut as u64, valid.len() as u64))
        }
        other => panic!("cut at {cut}: {other:?}"),
    }
    let mut m = manifest.clone();
    m.tensors_bytes = cut as u64;
    let r = check_tensors(&m, &valid[..cut]);
    assert!(
        r.is_err(),
        "a tensors file cut at {cut} of {} loaded",
        valid.len()
    );
}

/// One path into a TOML document: table keys and array indices.
#[derive(Clone, Debug, PartialEq)]
pub enum Seg {
    Key(String),
    Index(usize),
}

/// Every node of `v` (not the root itself), depth first.
pub fn paths(v: &toml::Value) -> Vec<Vec<Seg>> {
    fn walk(v: &toml::Value, here: &mut Vec<Seg>, out: &mut Vec<Vec<Seg>>) {
        match v {
            toml::Value::Table(t) => {
                for (k, c) in t {
                    here.push(Seg::Key(k.clone()));
                    out.push(here.clone());
                    walk(c, here, out);
                    here.pop();
                }
            }
            toml::Value::Array(a) => {
                for (i, c) in a.iter().enumerate() {
                    here.push(Seg::Index(i));
                    out.push(here.clone());
                    walk(c, here, out);
                    here.pop();
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(v, &mut Vec::new(), &mut out);
    out
}

/// The node's parent and its own segment.
fn parent_mut<'a>(root: &'a mut toml::Value, path: &[Seg]) -> Option<(&'a mut toml::Value, Seg)> {
    let (last, up) = path.split_last()?;
    let mut v = root;
    for s in up {
        v = match (v, s) {
            (toml::Value::Table(t), Seg::Key(k)) => t.get_mut(k)?,
            (toml::Value::Array(a), Seg::Index(i)) => a.get_mut(*i)?,
            _ => return None,
        };
    }
    Some((v, last.clone()))
}

/// One change to a document.
#[derive(Clone, Debug)]
pub enum Edit {
    /// Replace the node with a value.
    Replace(Vec<Seg>, toml::Value),
    /// Remove a table entry or an array element.
    Remove(Vec<Seg>),
    /// Add `key = value` to the table at the path (or to the root with an empty path).
    Insert(Vec<Seg>, String, toml::Value),
}

/// Applies `edit`; false if its path does not lead where it should.
pub fn apply(root: &mut toml::Value, edit: &Edit) -> bool {
    match edit {
        Edit::Replace(path, value) => match parent_mut(root, path) {
            Some((toml::Value::Table(t), Seg::Key(k))) => t.insert(k, value.clone()).is_some(),
            Some((toml::Value::Array(a), Seg::Index(i))) if i < a.len() => {
                a[i] = value.clone();
                true
            }
            _ => false,
        },
        Edit::Remove(path) => match parent_mut(root, path) {
            Some((toml::Value::Table(t), Seg::Key(k))) => t.remove(&k).is_some(),
            Some((toml::Value::Array(a), Seg::Index(i))) if i < a.len() => {
                a.remove(i);
                true
            }
            _ => false,
        },
        Edit::Insert(path, key, value) => {
            let target = if path.is_empty() {
                Some(root)
            } else {
                parent_mut(root, path).and_then(|(p, s)| match (p, s) {
                    (toml::Value::Table(t), Seg::Key(k)) => t.get_mut(&k),
                    (toml::Value::Array(a), Seg::Index(i)) => a.get_mut(i),
                    _ => None,
                })
            };
            match target {
                Some(toml::Value::Table(t)) => t.insert(key.clone(), value.clone()).is_none(),
                _ => false,
            }
        }
    }
}

/// The valid manifest as a TOML document.
pub fn valid_manifest_doc() -> &'static toml::Value {
    static DOC: OnceLock<toml::Value> = OnceLock::new();
    DOC.get_or_init(|| {
        let text = valid_parts().0.to_toml().expect("serialise");
        toml::from_str(&text).expect("a written manifest is TOML")
    })
}

/// Applies `edits` to the valid manifest and checks the result as text and, if it validates,
/// against the valid tensors file. `None` if an edit did not apply or the document cannot be
/// written as TOML.
pub fn check_edited_manifest(edits: &[Edit]) -> Option<Result<Manifest, WeightsError>> {
    let mut doc = valid_manifest_doc().clone();
    for e in edits {
        if !apply(&mut doc, e) {
            return None;
        }
    }
    let text = toml::to_string(&doc).ok()?;
    let r = check_manifest_text(&text);
    if let Ok(m) = &r {
        let _ = check_tensors(m, &valid_parts().1);
    }
    Some(r)
}

/// Reads `Edit`s from bytes (the fuzz target's structured mode): per edit, a kind byte, a path
/// index and a value.
pub fn edits_from_bytes(doc: &toml::Value, data: &[u8]) -> Vec<Edit> {
    let all = paths(doc);
    let mut out = Vec::new();
    for c in data.chunks(10).take(8) {
        let mut b = [0u8; 10];
        b[..c.len()].copy_from_slice(c);
        let path = all[u16::from_le_bytes([b[1], b[2]]) as usize % all.len()].clone();
        let payload = [b[3], b[4], b[5], b[6], b[7], b[8], b[9], 0];
        let value = match (b[0] >> 2) & 7 {
            0 => toml::Value::Integer(i64::from_le_bytes(payload) >> 8),
            1 => toml::Value::Integer(b[3] as i64 - 16),
            2 => toml::Value::Float(f64::from_le_bytes(payload)),
            3 => toml::Value::Float(f32::from_le_bytes([b[3], b[4], b[5], b[6]]) as f64),
            4 => toml::Value::Boolean(b[3] & 1 != 0),
            5 => toml::Value::String(String::from_utf8_lossy(&b[3..3 + (b[9] as usize % 8)]).into_owned()),
            6 => toml::Value::Array(vec![toml::Value::Integer(b[3] as i64); b[4] as usize % 5]),
            _ => toml::Value::Table(toml::Table::new()),
        };
        out.push(match b[0] & 3 {
            0 | 1 => Edit::Replace(path, value),
            2 => Edit::Remove(path),
            _ => Edit::Insert(path, format!("x_{}", b[5] % 4), value),
        });
    }
    out
}

/// The `weights_manifest` fuzz target: an even first byte makes the rest manifest text, an odd
/// one reads edits of the valid manifest from it.
pub fn check_manifest_bytes(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode & 1 == 0 {
        let _ = check_manifest_text(&String::from_utf8_lossy(rest));
    } else {
        let edits = edits_from_bytes(valid_manifest_doc(), rest);
        let _ = check_edited_manifest(&edits);
    }
}
