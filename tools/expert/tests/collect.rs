//! Data generation writes complete, self-describing shards.

use gaitd_expert::collect::{collect, read_manifest, CollectSize, FIELDS};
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
