//! The bounded, CI-sized version of the `weights_manifest` and `weights_load` fuzz targets
//! (tools/fuzz): edited manifests either validate or are refused naming what changed, and
//! random, cut or edited tensors files are refused with an error, never a panic.

mod fuzz_body;

use fuzz_body::{
    check_edited_manifest, check_load_bytes, check_manifest_bytes, check_tensors, check_truncation,
    header_len, paths, valid_manifest_doc, valid_parts, Edit, Seg,
};
use gaitd_weights::WeightsError;
use proptest::prelude::*;
use proptest::sample::Index;

/// Fixed case counts keep the three fuzz_* test files well under 30 s of CI time together.
fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        ..ProptestConfig::default()
    }
}

fn value() -> impl Strategy<Value = toml::Value> {
    use toml::Value::*;
    prop_oneof![
        any::<i64>().prop_map(Integer),
        (-20i64..5000).prop_map(Integer),
        any::<f64>().prop_map(Float),
        (-10.0f64..10.0).prop_map(Float),
        any::<bool>().prop_map(Boolean),
        "[a-z0-9_. -]{0,12}".prop_map(String),
        prop::collection::vec((-5i64..5).prop_map(Integer), 0..4).prop_map(Array),
        Just(Table(toml::Table::new())),
    ]
}

/// String, number (integers and floats convert), bool, array, table.
fn class(v: &toml::Value) -> u8 {
    match v {
        toml::Value::String(_) => 0,
        toml::Value::Integer(_) | toml::Value::Float(_) => 1,
        toml::Value::Boolean(_) => 2,
        toml::Value::Array(_) => 3,
        toml::Value::Table(_) => 4,
        toml::Value::Datetime(_) => 5,
    }
}

fn node<'a>(doc: &'a toml::Value, path: &[Seg]) -> &'a toml::Value {
    path.iter().fold(doc, |v, s| match s {
        Seg::Key(k) => &v[k.as_str()],
        Seg::Index(i) => &v[*i],
    })
}

/// The key nearest to the node: what an error about it should name.
fn nearest_key(path: &[Seg]) -> &str {
    path.iter()
        .rev()
        .find_map(|s| match s {
            Seg::Key(k) => Some(k.as_str()),
            Seg::Index(_) => None,
        })
        .expect("every path starts with a key")
}

fn refused(r: Option<Result<gaitd_weights::Manifest, WeightsError>>, what: &str) -> Option<String> {
    match r? {
        Ok(m) => panic!("{what}: accepted {m:?}"),
        Err(e) => Some(e.to_string()),
    }
}

#[test]
fn the_valid_parts_load() {
    let (m, bytes) = valid_parts();
    let d = check_tensors(m, bytes).unwrap();
    assert_eq!(d.manifest, *m);
    assert_eq!(check_edited_manifest(&[]).unwrap().unwrap(), *m);
}

proptest! {
    #![proptest_config(config(512))]

    #[test]
    fn random_manifest_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..1500)) {
        check_manifest_bytes(&data);
    }

    #[test]
    fn random_load_inputs_never_panic(data in prop::collection::vec(any::<u8>(), 0..1500)) {
        check_load_bytes(&data);
    }

    /// A value of another type anywhere is refused naming the key; one of the same type is
    /// accepted only if it is valid (and then it round-trips).
    #[test]
    fn replaced_values_are_refused_naming_the_key_or_valid(at in any::<Index>(), v in value()) {
        let doc = valid_manifest_doc();
        let all = paths(doc);
        let path = at.get(&all).clone();
        let old = node(doc, &path);
        let r = check_edited_manifest(&[Edit::Replace(path.clone(), v.clone())]);
        if class(old) != class(&v) {
            if let Some(msg) = refused(r, &format!("{path:?} = {v}")) {
                let key = nearest_key(&path);
                prop_assert!(msg.contains(key), "{:?} = {}: {} does not name {}", path, v, msg, key);
            }
        }
    }

    /// Nothing in a manifest is optional: removing any entry or array element is refused, and the
    /// message names the key.
    #[test]
    fn removed_entries_are_refused_naming_the_key(at in any::<Index>()) {
        let all = paths(valid_manifest_doc());
        let path = at.get(&all).clone();
        if let Some(msg) = refused(check_edited_manifest(&[Edit::Remove(path.clone())]), &format!("without {path:?}")) {
            let key = nearest_key(&path);
            prop_assert!(msg.contains(key), "without {:?}: {} does not name {}", path, msg, key);
        }
    }

    /// An unknown key in any table is refused and named.
    #[test]
    fn unknown_keys_are_refused_and_named(at in any::<Index>(), suffix in "[a-z]{1,6}", v in value()) {
        let doc = valid_manifest_doc();
        let mut tables: Vec<Vec<Seg>> = paths(doc).into_iter().filter(|p| node(doc, p).is_table()).collect();
        tables.push(Vec::new());
        let path = at.get(&tables).clone();
        let key = format!("x_{suffix}");
        if let Some(msg) = refused(check_edited_manifest(&[Edit::Insert(path.clone(), key.clone(), v.clone())]), &format!("{path:?}.{key} = {v}")) {
            prop_assert!(msg.contains(&key), "{:?}.{} = {}: {} does not name it", path, key, v, msg);
        }
    }
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn random_tensor_bytes_are_refused(
        data in prop::collection::vec(any::<u8>(), 0..4096),
        framed in any::<bool>(),
    ) {
        let mut bytes = data;
        if framed {
            // A correct length prefix, so the header itself is parsed as JSON.
            let n = bytes.len() as u64;
            let mut b = n.to_le_bytes().to_vec();
            b.append(&mut bytes);
            bytes = b;
        }
        let mut m = valid_parts().0.clone();
        m.tensors_bytes = bytes.len() as u64;
        prop_assert!(check_tensors(&m, &bytes).is_err());
    }

    #[test]
    fn truncated_tensor_files_are_refused(cut in any::<Index>()) {
        let (m, valid) = valid_parts();
        check_truncation(m, valid, cut.index(valid.len()));
    }

    /// Edits in the data section load or name a non-finite value; edits anywhere never panic.
    #[test]
    fn edited_tensor_files_load_or_are_refused(
        edits in prop::collection::vec((any::<Index>(), 1u8..), 1..8),
        in_data in any::<bool>(),
    ) {
        let (m, valid) = valid_parts();
        let data_start = 8 + header_len(valid);
        let mut bytes = valid.clone();
        for (at, x) in &edits {
            let i = if in_data {
                data_start + at.index(valid.len() - data_start)
            } else {
                at.index(valid.len())
            };
            bytes[i] ^= x;
        }
        let r = check_tensors(m, &bytes);
        if in_data {
            prop_assert!(matches!(r, Ok(_) | Err(WeightsError::NonFinite { .. })), "{:?}", r.err());
        }
    }
}
