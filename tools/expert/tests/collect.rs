//! Data generation writes complete, self-describing shards.

use gaitd_expert::collect::{
    collect, collect_opts, collect_with, read_manifest, CollectOptions, CollectSize, DomainRanges,
    DOMAIN_WIDTH, FIELDS,
};
use gaitd_expert::episode::{Learner, Tick};
use gaitd_expert::ExpertConfig;
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;

fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("gaitd-expert-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_dataset_has_every_field_for_every_tick_and_a_manifest() {
    let dir = scratch("collect");
    let size = CollectSize {
        episodes: 3,
        episode_s: 2.0,
        episodes_per_shard: 2,
        segment_s: 0.6,
    };
    let m = collect(&dir, &size, 5, &ExpertConfig::default()).unwrap();
    assert_eq!(m.shards.len(), 2);
    assert_eq!(read_manifest(&dir).unwrap().ticks, m.ticks);
    let mut ticks = 0;
    let mut episodes = 0;
    for shard in &m.shards {
        let bytes = std::fs::read(dir.join(&shard.file)).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        for (name, dtype, width, _) in FIELDS {
            let t = st.tensor(name).unwrap();
            assert_eq!(t.shape()[0], shard.ticks, "{name}");
            if width > 1 {
                assert_eq!(t.shape()[1], width, "{name}");
            }
            let want = match dtype {
                "i32" => Dtype::I32,
                "u8" => Dtype::U8,
                _ => Dtype::F32,
            };
            assert_eq!(t.dtype(), want, "{name}");
        }
        let done = st.tensor("done").unwrap();
        episodes += done.data().iter().filter(|d| **d == 1).count();
        let f32s = |n: &str| -> Vec<f32> {
            st.tensor(n)
                .unwrap()
                .data()
                .chunks(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        assert!(f32s("q").iter().all(|v| v.is_finite()));
        // The recorded action reproduces the recorded torque at the recorded state.
        let (q, dq, tau, a) = (f32s("q"), f32s("dq"), f32s("tau"), f32s("action"));
        let space = &m.action_space;
        let mut checked = 0;
        for i in 0..q.len() {
            let j = i % 12;
            if (a[i] as f64).abs() >= space.clip - 1e-3 {
                continue;
            }
            let target = space.q_nominal[j] + space.scale[j] * a[i] as f64;
            let pd = space.kp * (target - q[i] as f64) - space.kd * dq[i] as f64;
            assert!(
                (pd - tau[i] as f64).abs() < 1e-2 * (1.0 + tau[i].abs() as f64),
                "{pd} vs {}",
                tau[i]
            );
            checked += 1;
        }
        assert!(checked > q.len() / 2);
        ticks += shard.ticks;
    }
    assert_eq!(ticks, m.ticks);
    assert_eq!(episodes, 3);
    // Commands change within episodes.
    let bytes = std::fs::read(dir.join(&m.shards[0].file)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let cmd = st.tensor("command").unwrap();
    let first = &cmd.data()[..12];
    assert!(
        cmd.data().chunks(12).any(|c| c != first),
        "the command never changed"
    );

    // A second run into the same directory is refused and leaves the dataset alone.
    let err = collect(&dir, &size, 5, &ExpertConfig::default()).unwrap_err();
    assert!(err.contains("refusing to overwrite"), "{err}");
    assert_eq!(read_manifest(&dir).unwrap().ticks, m.ticks);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_sizes_are_refused_before_anything_is_written() {
    let dir = scratch("bad");
    let size = CollectSize {
        episodes: 0,
        episode_s: 2.0,
        episodes_per_shard: 1,
        segment_s: 1.0,
    };
    assert!(collect(&dir, &size, 0, &ExpertConfig::default()).is_err());
    let size = CollectSize {
        episodes: 1,
        episode_s: f64::NAN,
        ..size
    };
    assert!(collect(&dir, &size, 0, &ExpertConfig::default())
        .unwrap_err()
        .contains("episode length"));
    assert!(!dir.exists());
}

fn f32s(st: &SafeTensors, n: &str) -> Vec<f32> {
    st.tensor(n)
        .unwrap()
        .data()
        .chunks(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Returns the expert's label plus a constant: executed and label differ by it.
struct Offset(f64);

impl Learner for Offset {
    fn act(&mut self, tick: &Tick) -> [f64; 12] {
        tick.action.map(|a| a + self.0)
    }
}

#[test]
fn a_learner_drives_while_the_expert_labels_and_the_domain_is_recorded() {
    let dir = scratch("dagger");
    let size = CollectSize {
        episodes: 2,
        episode_s: 2.0,
        episodes_per_shard: 2,
        segment_s: 0.6,
    };
    // Episode 0: the learner; episode 1: the expert.
    let make = |i: usize| -> Option<Box<dyn Learner>> {
        (i == 0).then(|| Box::new(Offset(0.5)) as Box<dyn Learner>)
    };
    let m = collect_with(&dir, &size, 9, &ExpertConfig::default(), &make, 0.0).unwrap();
    assert_eq!(m.format, "gaitd-expert-dataset/2");
    assert_eq!(m.drive, "action_space");
    assert_eq!(m.domain_fields.len(), DOMAIN_WIDTH);
    assert_eq!(m.episode_info.len(), 2);
    assert!(m.episode_info[0].learner && !m.episode_info[1].learner);
    let bytes = std::fs::read(dir.join(&m.shards[0].file)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (action, executed, domain) = (f32s(&st, "action"), f32s(&st, "executed"), f32s(&st, "domain"));
    let episode: Vec<i32> = st
        .tensor("episode")
        .unwrap()
        .data()
        .chunks(4)
        .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let clip = m.action_space.clip as f32;
    let (mut offset, mut same) = (0, 0);
    for (t, &e) in episode.iter().enumerate() {
        let info = &m.episode_info[e as usize];
        // The domain is the episode's, every tick, and randomised away from the nominal robot.
        let d = &domain[t * DOMAIN_WIDTH..(t + 1) * DOMAIN_WIDTH];
        for (k, v) in d.iter().enumerate() {
            assert_eq!(*v, info.domain[k] as f32, "tick {t} domain[{k}]");
        }
        for j in 0..12 {
            let (a, x) = (action[12 * t + j], executed[12 * t + j]);
            assert!(x.abs() <= clip);
            if e == 0 {
                if a.abs() < clip - 0.5 {
                    assert!((x - a - 0.5).abs() < 1e-5, "tick {t}: {x} vs {a}");
                    offset += 1;
                }
            } else {
                assert_eq!(x, a);
                same += 1;
            }
        }
    }
    assert!(offset > 100 && same > 100, "{offset} {same}");
    let nominal = gaitd_expert::episode::ModelParams::default();
    assert!(m
        .episode_info
        .iter()
        .any(|e| e.domain[3] != nominal.joint_damping));
    let cov = m.domain_coverage();
    assert_eq!(cov.len(), DOMAIN_WIDTH);
    assert!(cov.iter().all(|(_, lo, mean, hi)| lo <= mean && mean <= hi));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn action_noise_perturbs_what_is_executed_only() {
    let dir = scratch("noise");
    let size = CollectSize {
        episodes: 1,
        episode_s: 1.5,
        episodes_per_shard: 1,
        segment_s: 0.6,
    };
    let opts = CollectOptions {
        domain: DomainRanges::nominal(),
        action_noise_std: 0.2,
        ..CollectOptions::default()
    };
    let m = collect_opts(&dir, &size, 3, &ExpertConfig::default(), &opts).unwrap();
    assert_eq!(m.episode_info[0].domain[3], 1.0);
    let bytes = std::fs::read(dir.join(&m.shards[0].file)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (a, x) = (f32s(&st, "action"), f32s(&st, "executed"));
    let d: Vec<f64> = a
        .iter()
        .zip(&x)
        .filter(|(a, _)| a.abs() < 9.0)
        .map(|(a, x)| (x - a) as f64)
        .collect();
    assert!(d.len() > 1000, "{} ticks", m.ticks);
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let std = (d.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
    assert!(
        mean.abs() < 0.02 && (std - 0.2).abs() < 0.02,
        "mean {mean}, std {std}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Drives with a fixed sway and never reads the expert's labels.
struct Sway;

impl Learner for Sway {
    fn act(&mut self, tick: &Tick) -> [f64; 12] {
        std::array::from_fn(|j| 0.3 * (7.0 * tick.t + j as f64).sin())
    }
    fn reads_labels(&self) -> bool {
        false
    }
}

#[test]
fn without_labels_the_same_episodes_are_recorded_with_nan_labels_and_no_mpc() {
    let size = CollectSize {
        episodes: 2,
        episode_s: 2.0,
        episodes_per_shard: 2,
        segment_s: 0.6,
    };
    let make = |_: usize| -> Option<Box<dyn Learner>> { Some(Box::new(Sway)) };
    let collect_as = |name: &str, labels: bool| {
        let dir = scratch(name);
        let opts = CollectOptions {
            make_learner: Some(&make),
            action_noise_std: 0.1,
            labels,
            ..CollectOptions::default()
        };
        let m = collect_opts(&dir, &size, 4, &ExpertConfig::default(), &opts).unwrap();
        let bytes = std::fs::read(dir.join(&m.shards[0].file)).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        (m, bytes)
    };
    let (with, with_bytes) = collect_as("labelled", true);
    let (without, without_bytes) = collect_as("unlabelled", false);
    assert!(with.labelled && !without.labelled);
    assert_eq!(with.ticks, without.ticks);
    let (a, b) = (
        SafeTensors::deserialize(&with_bytes).unwrap(),
        SafeTensors::deserialize(&without_bytes).unwrap(),
    );
    // The same episodes, tick for tick: the learner never saw the labels.
    for name in [
        "q",
        "dq",
        "imu_quat",
        "executed",
        "base_lin_vel_body",
        "power_w",
        "clock",
    ] {
        assert_eq!(f32s(&a, name), f32s(&b, name), "{name}");
    }
    for name in ["action", "tau"] {
        assert!(f32s(&a, name).iter().all(|v| v.is_finite()), "{name}");
        assert!(f32s(&b, name).iter().all(|v| v.is_nan()), "{name}");
    }
    // An old manifest without the field reads as labelled.
    let text = toml::to_string(&without)
        .unwrap()
        .replace("labelled = false\n", "");
    let old: gaitd_expert::collect::Manifest = toml::from_str(&text).unwrap();
    assert!(old.labelled);

    // The MPC is what is skipped.
    let mut spec = gaitd_expert::episode::EpisodeSpec::flat(gaitd_expert::gait::Gait::named()[0].1, 0.5, 1.0);
    spec.drive = gaitd_expert::episode::Drive::ActionSpace;
    let solves = |labels: bool| {
        let mut hook = |_: &Tick| {};
        let mut l = Sway;
        gaitd_expert::episode::run_episode_labelled(&spec, Some(&mut hook), Some(&mut l), labels)
            .unwrap()
            .mpc_solves
    };
    assert!(solves(true) > 100);
    assert_eq!(solves(false), 0);

    // Nobody to drive without labels: refused before anything is written.
    let dir = scratch("unlabelled-expert");
    let opts = CollectOptions {
        labels: false,
        ..CollectOptions::default()
    };
    let e = collect_opts(&dir, &size, 4, &ExpertConfig::default(), &opts).unwrap_err();
    assert!(e.contains("learner"), "{e}");
    assert!(!dir.exists());
    let none = |_: usize| -> Option<Box<dyn Learner>> { None };
    let opts = CollectOptions {
        labels: false,
        make_learner: Some(&none),
        ..CollectOptions::default()
    };
    let e = collect_opts(&dir, &size, 4, &ExpertConfig::default(), &opts).unwrap_err();
    assert!(e.contains("learner"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
