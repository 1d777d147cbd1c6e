//! One test per kind of bad weights: each checks its own error variant and that the message
//! names the problem.

mod common;

use common::{edit_manifest, edit_manifest_text, edit_tensors, weights, RawTensor, Scratch, HIDDEN};
use gaitd_weights::{load, obs, write, write_random, WeightsError, MANIFEST_FILE};
use safetensors::Dtype;

fn message(e: &WeightsError) -> String {
    e.to_string()
}

#[test]
fn wrong_tensor_shape_is_named() {
    let s = Scratch::new("wrong_tensor_shape");
    let dir = weights(&s);
    edit_tensors(&dir, |t| {
        let w = t.get_mut("policy.1.weight").unwrap();
        assert_eq!(w.shape, vec![HIDDEN[1], HIDDEN[0]]);
        w.shape = vec![HIDDEN[1], HIDDEN[0] - 1];
        w.data.truncate(HIDDEN[1] * (HIDDEN[0] - 1) * 4);
    });
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    match e {
        WeightsError::Shape {
            name,
            expected,
            found,
        } => {
            assert_eq!(name, "policy.1.weight");
            assert_eq!(expected, vec![16, 32]);
            assert_eq!(found, vec![16, 31]);
        }
        other => panic!("{other:?}"),
    }
    assert!(
        m.contains("policy.1.weight") && m.contains("[16, 31]") && m.contains("[16, 32]"),
        "{m}"
    );
}

#[test]
fn wrong_layout_hash_is_named() {
    let s = Scratch::new("wrong_layout_hash");
    let dir = weights(&s);
    edit_manifest(&dir, |m| m.observation.layout_hash = "0x0123456789abcdef".into());
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    assert!(
        matches!(e, WeightsError::LayoutHash { expected, found: 0x0123_4567_89ab_cdef } if expected == obs::OBS_LAYOUT_HASH),
        "{e:?}"
    );
    assert!(m.contains("another observation layout"), "{m}");
    assert!(
        m.contains("0x0123456789abcdef") && m.contains(&format!("{:#018x}", obs::OBS_LAYOUT_HASH)),
        "{m}"
    );
}

#[test]
fn unparsable_layout_hash_is_named() {
    let s = Scratch::new("unparsable_layout_hash");
    let dir = weights(&s);
    edit_manifest(&dir, |m| {
        m.observation.layout_hash = "12345678901234567890".into()
    });
    let e = load(&dir).unwrap_err();
    assert!(matches!(e, WeightsError::LayoutHashSyntax { .. }), "{e:?}");
    assert!(message(&e).contains("12345678901234567890"));
}

#[test]
fn nan_in_tensor_is_named_with_its_index() {
    let s = Scratch::new("nan_in_tensor");
    let dir = weights(&s);
    edit_tensors(&dir, |t| {
        let w = t.get_mut("dynamics.0.weight").unwrap();
        w.data[20..24].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    assert!(
        matches!(&e, WeightsError::NonFinite { name, index: 5, value } if name == "dynamics.0.weight" && value.is_nan()),
        "{e:?}"
    );
    assert!(
        m.contains("dynamics.0.weight") && m.contains("index 5") && m.contains("non-finite"),
        "{m}"
    );
}

#[test]
fn truncated_tensors_file_is_named() {
    let s = Scratch::new("truncated_tensors");
    let dir = weights(&s);
    let path = dir.join(gaitd_weights::TENSORS_FILE);
    let mut bytes = std::fs::read(&path).unwrap();
    let full = bytes.len() as u64;
    bytes.truncate(bytes.len() - 100);
    std::fs::write(&path, &bytes).unwrap();
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    assert!(
        matches!(e, WeightsError::TensorsSize { found, expected, .. } if found == full - 100 && expected == full),
        "{e:?}"
    );
    assert!(
        m.contains(&format!("truncated: {} bytes, manifest says {full}", full - 100)),
        "{m}"
    );
}

#[test]
fn longer_tensors_file_is_named() {
    let s = Scratch::new("longer_tensors");
    let dir = weights(&s);
    let path = dir.join(gaitd_weights::TENSORS_FILE);
    let mut bytes = std::fs::read(&path).unwrap();
    bytes.extend_from_slice(&[0; 4]);
    std::fs::write(&path, &bytes).unwrap();
    let e = load(&dir).unwrap_err();
    assert!(matches!(e, WeightsError::TensorsSize { .. }), "{e:?}");
    assert!(message(&e).contains("too long"), "{e}");
}

#[test]
fn missing_tensor_is_named() {
    let s = Scratch::new("missing_tensor");
    let dir = weights(&s);
    edit_tensors(&dir, |t| {
        t.remove("value.1.bias").unwrap();
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::MissingTensor { name } if name == "value.1.bias"),
        "{e:?}"
    );
    let m = message(&e);
    assert!(m.contains("value.1.bias") && m.contains("missing"), "{m}");
}

#[test]
fn unexpected_tensor_is_named() {
    let s = Scratch::new("unexpected_tensor");
    let dir = weights(&s);
    edit_tensors(&dir, |t| {
        let extra = RawTensor {
            dtype: Dtype::F32,
            shape: vec![1, 1],
            data: 1.0f32.to_le_bytes().to_vec(),
        };
        t.insert("value.9.weight".into(), extra);
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::UnexpectedTensor { name } if name == "value.9.weight"),
        "{e:?}"
    );
    let m = message(&e);
    assert!(m.contains("value.9.weight") && m.contains("unexpected"), "{m}");
}

#[test]
fn wrong_dtype_is_named() {
    let s = Scratch::new("wrong_dtype");
    let dir = weights(&s);
    edit_tensors(&dir, |t| t.get_mut("reward.0.bias").unwrap().dtype = Dtype::I32);
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Dtype { name, found } if name == "reward.0.bias" && found == "I32"),
        "{e:?}"
    );
    let m = message(&e);
    assert!(
        m.contains("reward.0.bias") && m.contains("I32") && m.contains("F32"),
        "{m}"
    );
}

#[test]
fn unknown_activation_is_a_parse_error_naming_it() {
    let s = Scratch::new("unknown_activation");
    let dir = weights(&s);
    edit_manifest_text(&dir, |t| {
        assert!(t.contains(r#"activations = ["elu""#), "{t}");
        t.replacen(r#"activations = ["elu""#, r#"activations = ["swish""#, 1)
    });
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    assert!(matches!(e, WeightsError::Parse { .. }), "{e:?}");
    assert!(
        m.contains("swish") && m.contains("activations") && m.contains("elu"),
        "{m}"
    );
    assert!(m.contains(MANIFEST_FILE), "{m}");
}

#[test]
fn wrong_network_size_is_named() {
    let s = Scratch::new("wrong_network_size");
    let dir = weights(&s);
    edit_manifest(&dir, |m| m.networks.get_mut("value").unwrap().sizes[0] = 72);
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    assert!(
        matches!(&e, WeightsError::NetworkSize { network, expected, found: 72, .. } if network == "value" && expected == "73"),
        "{e:?}"
    );
    assert!(
        m.contains("network value") && m.contains("input size is 72, expected 73"),
        "{m}"
    );
}

#[test]
fn oversized_hidden_layer_is_named() {
    let s = Scratch::new("oversized_hidden");
    let e = write_random(&s.join("w"), 1, &[5000]).unwrap_err();
    assert!(
        matches!(&e, WeightsError::NetworkSize { found: 5000, .. }),
        "{e:?}"
    );
    assert!(
        message(&e).contains("hidden layer 1 size is 5000, expected 1..=4096"),
        "{e}"
    );
    assert!(!s.join("w").exists());
    let e = write_random(&s.join("w"), 1, &[]).unwrap_err();
    assert!(matches!(&e, WeightsError::NetworkSize { found: 2, .. }), "{e:?}");
}

#[test]
fn activation_count_mismatch_is_named() {
    let s = Scratch::new("activation_count");
    let dir = weights(&s);
    edit_manifest(&dir, |m| {
        m.networks.get_mut("reward").unwrap().activations.pop();
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::ActivationCount { network, expected: 3, found: 2 } if network == "reward"),
        "{e:?}"
    );
    assert!(
        message(&e).contains("network reward: 2 activations for 3 layers"),
        "{e}"
    );
}

#[test]
fn missing_and_unknown_networks_are_named() {
    let s = Scratch::new("missing_network");
    let dir = weights(&s);
    edit_manifest(&dir, |m| {
        m.networks.remove("value");
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::MissingNetwork { name } if name == "value"),
        "{e:?}"
    );
    assert!(message(&e).contains("\"value\" is missing"), "{e}");

    edit_manifest(&dir, |m| {
        let value = gaitd_weights::random_manifest(&HIDDEN).networks["value"].clone();
        m.networks.insert("value".into(), value.clone());
        m.networks.insert("critic".into(), value);
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::UnknownNetwork { name } if name == "critic"),
        "{e:?}"
    );
    assert!(message(&e).contains("unknown network \"critic\""), "{e}");
}

#[test]
fn unknown_manifest_field_is_named() {
    let s = Scratch::new("unknown_field");
    let dir = weights(&s);
    edit_manifest_text(&dir, |t| {
        assert!(t.contains("\n[control]\n"));
        t.replace("\n[control]\n", "\n[control]\ndropout = 0.1\n")
    });
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    assert!(matches!(e, WeightsError::Parse { .. }), "{e:?}");
    assert!(m.contains("unknown field") && m.contains("dropout"), "{m}");
}

#[test]
fn std_not_positive_is_named() {
    let s = Scratch::new("std_not_positive");
    let dir = weights(&s);
    edit_manifest(&dir, |m| m.normalisation.obs_std[25] = 0.0);
    let e = load(&dir).unwrap_err();
    let m = message(&e);
    assert!(
        matches!(&e, WeightsError::InvalidValue { field, .. } if field.starts_with("normalisation.obs_std[25]")),
        "{e:?}"
    );
    assert!(
        m.contains("normalisation.obs_std[25] (joint_pos[0])") && m.contains("must be > 0"),
        "{m}"
    );
}

#[test]
fn bad_control_and_reward_values_are_named() {
    let s = Scratch::new("bad_values");
    let dir = weights(&s);
    edit_manifest(&dir, |m| {
        m.control.q_nominal.pop();
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::InvalidValue { field, .. } if field == "control.q_nominal"),
        "{e:?}"
    );
    assert!(message(&e).contains("has 11 values, expected 12"), "{e}");

    edit_manifest(&dir, |m| {
        m.control.q_nominal.push(0.0);
        m.control.kd = f32::INFINITY;
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::InvalidValue { field, .. } if field == "control.kd"),
        "{e:?}"
    );
    assert!(message(&e).contains("not finite"), "{e}");

    edit_manifest(&dir, |m| {
        m.control.kd = 0.5;
        m.reward.terms.swap(0, 1);
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::InvalidValue { field, .. } if field == "reward.terms"),
        "{e:?}"
    );
    assert!(message(&e).contains("must be exactly"), "{e}");
}

#[test]
fn wrong_format_and_version_are_named() {
    let s = Scratch::new("wrong_format");
    let dir = weights(&s);
    // A newer version's extra fields must not hide the version.
    edit_manifest_text(&dir, |t| {
        assert!(t.contains("format_version = 3\n"), "{t}");
        t.replace("format_version = 3", "format_version = 4\nquantised = true")
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(
            e,
            WeightsError::FormatVersion {
                found: 4,
                supported: 3
            }
        ),
        "{e:?}"
    );
    assert!(message(&e).contains("format_version is 4"), "{e}");

    // Version 1 (one value output, no scales or gamma) is named as such, not as missing fields.
    edit_manifest_text(&dir, |t| {
        t.replace("format_version = 4\nquantised = true", "format_version = 1")
            .replace("\ngamma = 0.99\n", "\n")
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(
            e,
            WeightsError::FormatVersion {
                found: 1,
                supported: 3
            }
        ),
        "{e:?}"
    );
    let m = message(&e);
    assert!(
        m.contains("format_version is 1") && m.contains("one output") && m.contains("version 2"),
        "{m}"
    );
    edit_manifest_text(&dir, |t| t.replace("format_version = 1", "format_version = 2"));
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(
            e,
            WeightsError::FormatVersion {
                found: 2,
                supported: 3
            }
        ),
        "{e:?}"
    );
    assert!(message(&e).contains("no estimator"), "{e}");
    edit_manifest_text(&dir, |t| t.replace("format_version = 2", "format_version = 3"));

    edit_manifest_text(&dir, |t| t.replace("\"gaitd-dreamer\"", "\"onnx\""));
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Format { found, .. } if found == "onnx"),
        "{e:?}"
    );
}

#[test]
fn bad_reward_scales_and_gamma_are_named() {
    let s = Scratch::new("bad_scales_gamma");
    let dir = weights(&s);
    type Edit = fn(&mut gaitd_weights::Manifest);
    let cases: [(Edit, &str, &str); 6] = [
        (|m| m.reward.scales[1] = 0.0, "reward.scales[1]", "must be > 0"),
        (
            |m| m.reward.scales[3] = f32::NAN,
            "reward.scales[3]",
            "not finite",
        ),
        (
            |m| {
                m.reward.scales.pop();
            },
            "reward.scales",
            "has 3 values, expected 4",
        ),
        (|m| m.reward.gamma = 0.0, "reward.gamma", "must be in (0, 1]"),
        (|m| m.reward.gamma = 1.01, "reward.gamma", "must be in (0, 1]"),
        (|m| m.reward.gamma = f32::INFINITY, "reward.gamma", "not finite"),
    ];
    let valid = std::fs::read_to_string(dir.join(MANIFEST_FILE)).unwrap();
    for (edit, field, why) in cases {
        edit_manifest(&dir, edit);
        let e = load(&dir).unwrap_err();
        assert!(
            matches!(&e, WeightsError::InvalidValue { field: f, .. } if f == field),
            "{field}: {e:?}"
        );
        let m = message(&e);
        assert!(m.contains(field) && m.contains(why), "{m}");
        std::fs::write(dir.join(MANIFEST_FILE), &valid).unwrap();
    }
    load(&dir).unwrap();
    // gamma = 1 (no discount) is allowed.
    edit_manifest(&dir, |m| m.reward.gamma = 1.0);
    load(&dir).unwrap();

    // Both are required.
    for key in ["scales", "gamma"] {
        let fresh = s.join(key);
        write_random(&fresh, 3, &HIDDEN).unwrap();
        edit_manifest_text(&fresh, |t| {
            t.lines()
                .filter(|l| !l.starts_with(&format!("{key} =")))
                .collect::<Vec<_>>()
                .join("\n")
        });
        let e = load(&fresh).unwrap_err();
        assert!(matches!(e, WeightsError::Parse { .. }), "{e:?}");
        let m = message(&e);
        assert!(m.contains("missing field") && m.contains(key), "{m}");
    }
}

#[test]
fn training_table_is_optional_checked_and_closed() {
    let s = Scratch::new("training_table");
    let dir = weights(&s);
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).unwrap();
    assert!(
        !text.contains("[training]"),
        "random weights have no training table: {text}"
    );
    edit_manifest_text(&dir, |t| {
        format!(
            "{t}\n[training]\ntool = \"gaitd-train 0.1.0\"\nepisodes = 12\n\n[training.metrics]\nvalue_loss = 0.25\n"
        )
    });
    let d = load(&dir).unwrap();
    let t = d.manifest.training.as_ref().unwrap();
    assert_eq!(
        (t.tool.as_deref(), t.episodes, t.ticks),
        (Some("gaitd-train 0.1.0"), Some(12), None)
    );
    assert_eq!(t.metrics["value_loss"], 0.25);

    edit_manifest_text(&dir, |t| t.replace("value_loss = 0.25", "value_loss = nan"));
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(&e, WeightsError::InvalidValue { field, .. } if field == "training.metrics.value_loss"),
        "{e:?}"
    );
    assert!(message(&e).contains("not finite"), "{e}");

    edit_manifest_text(&dir, |t| {
        t.replace("value_loss = nan", "value_loss = 0.25")
            .replace("episodes = 12", "episodes = 12\nlr = 0.001")
    });
    let e = load(&dir).unwrap_err();
    assert!(matches!(e, WeightsError::Parse { .. }), "{e:?}");
    assert!(
        message(&e).contains("unknown field") && message(&e).contains("lr"),
        "{e}"
    );

    edit_manifest_text(&dir, |t| t.replace("episodes = 12\nlr = 0.001", "episodes = -1"));
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(e, WeightsError::Parse { .. }) && message(&e).contains("episodes"),
        "{e:?}"
    );

    let mut m = gaitd_weights::random_manifest(&HIDDEN);
    m.training = Some(gaitd_weights::TrainingSpec {
        seed: Some(u64::MAX),
        ..Default::default()
    });
    let e = m.validate().unwrap_err();
    assert!(
        matches!(&e, WeightsError::InvalidValue { field, .. } if field == "training.seed"),
        "{e:?}"
    );
}

#[test]
fn field_list_mismatch_names_the_first_differing_field() {
    let s = Scratch::new("field_mismatch");
    let dir = weights(&s);
    edit_manifest(&dir, |m| m.observation.fields[5].name = "gait_frequency".into());
    let e = load(&dir).unwrap_err();
    assert!(matches!(e, WeightsError::FieldMismatch { index: 5, .. }), "{e:?}");
    let m = message(&e);
    assert!(
        m.contains("fields[5] is gait_frequency (size 1)") && m.contains("gait_freq (size 1)"),
        "{m}"
    );

    edit_manifest(&dir, |m| {
        m.observation.fields[5].name = "gait_freq".into();
        m.observation.fields.pop();
    });
    let e = load(&dir).unwrap_err();
    assert!(
        matches!(e, WeightsError::FieldMismatch { index: 12, .. }),
        "{e:?}"
    );
    assert!(message(&e).contains("missing"), "{e}");
}

#[test]
fn unreadable_manifest_names_the_path() {
    let s = Scratch::new("no_manifest");
    let e = load(&s.join("nothing")).unwrap_err();
    assert!(matches!(e, WeightsError::Read { .. }), "{e:?}");
    let m = message(&e);
    assert!(m.contains("cannot read") && m.contains("manifest.toml"), "{m}");
}

#[test]
fn garbage_tensors_file_is_a_safetensors_error() {
    let s = Scratch::new("garbage_tensors");
    let dir = weights(&s);
    let path = dir.join(gaitd_weights::TENSORS_FILE);
    let len = std::fs::metadata(&path).unwrap().len() as usize;
    std::fs::write(&path, vec![0xab; len]).unwrap();
    let e = load(&dir).unwrap_err();
    assert!(matches!(e, WeightsError::SafeTensors { .. }), "{e:?}");
    assert!(message(&e).contains("not valid safetensors"), "{e}");
}

#[test]
fn existing_directory_is_refused_and_untouched() {
    let s = Scratch::new("existing_dir");
    let dir = weights(&s);
    let before: Vec<(String, Vec<u8>)> = ["manifest.toml", gaitd_weights::TENSORS_FILE]
        .iter()
        .map(|f| (f.to_string(), std::fs::read(dir.join(f)).unwrap()))
        .collect();

    let e = write_random(&dir, 99, &HIDDEN).unwrap_err();
    assert!(matches!(e, WeightsError::Exists { .. }), "{e:?}");
    let m = message(&e);
    assert!(m.contains("refusing") && m.contains("manifest.toml"), "{m}");

    let d = gaitd_weights::random(99, &HIDDEN).unwrap();
    let e = write(&dir, &d.manifest, &d.networks()).unwrap_err();
    assert!(matches!(e, WeightsError::Exists { .. }), "{e:?}");

    for (f, bytes) in &before {
        assert_eq!(&std::fs::read(dir.join(f)).unwrap(), bytes, "{f} changed");
    }
    let names: Vec<_> = std::fs::read_dir(&s.0)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec!["weights"], "nothing else appears beside the weights");

    // A non-empty directory without a manifest is refused too: the rename could not replace it.
    let other = s.join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "keep").unwrap();
    let e = write_random(&other, 1, &HIDDEN).unwrap_err();
    assert!(
        matches!(e, WeightsError::Exists { .. }) && message(&e).contains("not empty"),
        "{e:?}"
    );
    assert_eq!(std::fs::read_to_string(other.join("notes.txt")).unwrap(), "keep");
}
