//! Weights written here load back bit for bit; the random writer is deterministic by seed.

mod common;

use common::{Scratch, HIDDEN};
use gaitd_weights::{
    load, random, random_manifest, write, write_random, Activation, Layer, Network, Role, TrainingSpec,
    WeightsError, PAPER_HIDDEN, TENSORS_FILE,
};

#[test]
fn random_weights_load_back_equal() {
    let s = Scratch::new("round_trip");
    let dir = s.join("w");
    let summary = write_random(&dir, 7, &PAPER_HIDDEN).unwrap();
    let loaded = load(&dir).unwrap();
    let made = random(7, &PAPER_HIDDEN).unwrap();

    for role in Role::ALL {
        assert_eq!(loaded.network(role), made.network(role), "{}", role.name());
        assert_eq!(loaded.network(role).inputs(), role.inputs());
        assert_eq!(loaded.network(role).outputs(), role.outputs());
    }
    let mut m = made.manifest.clone();
    m.tensors_bytes = summary.tensors_bytes;
    assert_eq!(loaded.manifest, m);
    assert_eq!(
        summary.tensors_bytes,
        std::fs::metadata(dir.join(TENSORS_FILE)).unwrap().len()
    );

    // The paper's policy: 2190 → 256 → 128 → 12.
    let policy = (2190 * 256 + 256) + (256 * 128 + 128) + (128 * 12 + 12);
    assert_eq!(loaded.policy.parameters(), policy);
    let total: usize = loaded.networks().iter().map(|n| n.parameters()).sum();
    assert_eq!(summary.parameters, total);
    assert_eq!(summary.networks, 5);

    for net in loaded.networks() {
        let x: Vec<f32> = (0..net.inputs()).map(|i| ((i % 17) as f32 - 8.0) * 0.3).collect();
        let y = net.forward_reference(&x);
        assert_eq!(y.len(), net.outputs());
        assert!(y.iter().all(|v| v.is_finite()), "{}: {y:?}", net.name);
        assert!(y.iter().any(|&v| v != 0.0), "{}", net.name);
        // Output layers are scaled down so dynamics deltas and rewards stay small.
        assert!(y.iter().all(|v| v.abs() < 1.0), "{}: {y:?}", net.name);
    }
    assert_eq!(loaded.value.outputs(), 4, "one return per reward term");
    let r = &loaded.manifest.reward;
    assert_eq!((r.scales.as_slice(), r.gamma), (&[1.0; 4][..], 0.99));
    assert_eq!(loaded.manifest.format_version, 3);
    assert_eq!(loaded.estimator.outputs(), 3, "body linear velocity");
    assert!(loaded.manifest.training.is_none());
    assert_eq!(loaded.policy.layers[2].activation, Activation::Identity);
    assert_eq!(loaded.policy.layers[0].activation, Activation::Elu);
    assert!(loaded
        .value
        .layers
        .iter()
        .all(|l| l.bias.iter().all(|&b| b == 0.0)));
    let bound = (6.0f32 / (2190.0 + 256.0)).sqrt();
    assert!(loaded.policy.layers[0].weight.iter().all(|w| w.abs() <= bound));
}

#[test]
fn same_seed_gives_byte_identical_files() {
    let s = Scratch::new("determinism");
    for (name, seed) in [("a", 5), ("b", 5), ("c", 6)] {
        write_random(&s.join(name), seed, &HIDDEN).unwrap();
    }
    for file in ["manifest.toml", TENSORS_FILE] {
        let read = |d: &str| std::fs::read(s.join(d).join(file)).unwrap();
        assert_eq!(read("a"), read("b"), "{file}");
    }
    let read = |d: &str| std::fs::read(s.join(d).join(TENSORS_FILE)).unwrap();
    assert_ne!(read("a"), read("c"));
}

#[test]
fn general_writer_round_trips_any_order_and_values() {
    let s = Scratch::new("general_writer");
    let d = random(11, &[24]).unwrap();
    let mut m = random_manifest(&[24]);
    m.normalisation.obs_mean[3] = 0.125;
    m.normalisation.obs_std[60] = 3.5;
    m.control.dt_s = 0.002;
    m.reward.value_alphas = vec![1.0, 0.001, 0.5, 0.1];
    m.reward.scales = vec![0.5, 120.0, 1.0, 0.03];
    m.reward.gamma = 0.97;
    let mut metrics = std::collections::BTreeMap::new();
    metrics.insert("dynamics_val_loss".to_string(), 0.0125);
    metrics.insert("policy_val_mse".to_string(), 3.5e-4);
    m.training = Some(TrainingSpec {
        tool: Some("gaitd-train 0.1.0".into()),
        created_utc: Some("2025-01-31T12:00:00Z".into()),
        seed: Some(7),
        episodes: Some(400),
        ticks: Some(1_320_000),
        dagger_rounds: Some(3),
        notes: Some("flat ground, \"walk_push\" scenarios".into()),
        metrics,
    });
    let mut value = d.value.clone();
    value.layers[1].activation = Activation::Tanh;
    m.networks.get_mut("value").unwrap().activations[1] = Activation::Tanh;

    let dir = s.join("trained");
    write(
        &dir,
        &m,
        &[&value, &d.reward, &d.estimator, &d.policy, &d.dynamics],
    )
    .unwrap();
    let back = load(&dir).unwrap();
    assert_eq!(back.value, value);
    assert_eq!(back.policy, d.policy);
    assert_eq!(back.manifest.normalisation, m.normalisation);
    assert_eq!(back.manifest.reward, m.reward);
    assert_eq!(back.manifest.training, m.training);
    assert_eq!(back.manifest.control.dt_s, 0.002);
    let text = std::fs::read_to_string(dir.join("manifest.toml")).unwrap();
    assert!(text.contains("value_alphas = [1.0, 0.001, 0.5, 0.1]"), "{text}");
    assert!(
        text.contains("scales = [0.5, 120.0, 1.0, 0.03]") && text.contains("gamma = 0.97"),
        "{text}"
    );
    assert!(
        text.contains("[training]") && text.contains("[training.metrics]"),
        "{text}"
    );
}

#[test]
fn writer_refuses_inconsistent_networks_and_leaves_nothing() {
    let s = Scratch::new("inconsistent");
    let d = random(1, &HIDDEN).unwrap();
    let dir = s.join("w");
    let listing = || std::fs::read_dir(&s.0).unwrap().count();

    // Manifest says elu, the network says relu.
    let mut policy = d.policy.clone();
    policy.layers[0].activation = Activation::Relu;
    let e = write(&dir, &d.manifest, &[&policy, &d.dynamics, &d.reward, &d.value]).unwrap_err();
    assert!(
        matches!(&e, WeightsError::InvalidValue { field, .. } if field == "networks.policy"),
        "{e:?}"
    );

    let e = write(
        &dir,
        &d.manifest,
        &[&d.policy, &d.dynamics, &d.reward, &d.estimator],
    )
    .unwrap_err();
    assert!(
        matches!(&e, WeightsError::MissingNetwork { name } if name == "value"),
        "{e:?}"
    );

    let e = write(
        &dir,
        &d.manifest,
        &[
            &d.policy,
            &d.dynamics,
            &d.reward,
            &d.value,
            &d.estimator,
            &d.value,
        ],
    )
    .unwrap_err();
    assert!(
        matches!(&e, WeightsError::InvalidValue { .. }) && e.to_string().contains("twice"),
        "{e:?}"
    );

    let critic = Network {
        name: "critic".into(),
        ..d.value.clone()
    };
    let e = write(
        &dir,
        &d.manifest,
        &[&d.policy, &d.dynamics, &d.reward, &critic, &d.estimator],
    )
    .unwrap_err();
    assert!(
        matches!(&e, WeightsError::UnknownNetwork { name } if name == "critic"),
        "{e:?}"
    );

    let mut value = d.value.clone();
    value.layers[0].weight.pop();
    let e = write(
        &dir,
        &d.manifest,
        &[&d.policy, &d.dynamics, &d.reward, &value, &d.estimator],
    )
    .unwrap_err();
    assert!(matches!(&e, WeightsError::InvalidValue { .. }), "{e:?}");

    let mut value = d.value.clone();
    value.layers[1].weight[0] = f32::NAN;
    let e = write(
        &dir,
        &d.manifest,
        &[&d.policy, &d.dynamics, &d.reward, &value, &d.estimator],
    )
    .unwrap_err();
    assert!(matches!(&e, WeightsError::NonFinite { index: 0, .. }), "{e:?}");

    let mut value = d.value.clone();
    value.layers.insert(
        1,
        Layer {
            inputs: 3,
            outputs: 32,
            activation: Activation::Elu,
            weight: vec![0.0; 96],
            bias: vec![0.0; 32],
        },
    );
    let e = write(
        &dir,
        &d.manifest,
        &[&d.policy, &d.dynamics, &d.reward, &value, &d.estimator],
    )
    .unwrap_err();
    assert!(e.to_string().contains("takes 3 inputs"), "{e}");

    assert!(!dir.exists());
    assert_eq!(listing(), 0, "no partial directory is left behind");
}

#[test]
fn writer_fills_an_empty_directory_and_creates_parents() {
    let s = Scratch::new("empty_dir");
    let empty = s.join("empty");
    std::fs::create_dir(&empty).unwrap();
    write_random(&empty, 1, &[4]).unwrap();
    load(&empty).unwrap();
    let nested = s.join("a/b/c");
    write_random(&nested, 1, &[4]).unwrap();
    load(&nested).unwrap();
}
