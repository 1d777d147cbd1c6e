//! End-to-end on the committed trained weights (`weights/trained`): they are what the daemon
//! loads when no weights are named, they drive the simulator, and a copy whose observation
//! layout differs from the daemon's is refused with a clear error.

use std::path::{Path, PathBuf};
use std::time::Duration;

use gaitd_e2e::{policy_walk, unique_prefix, workspace_root, Proc, Scratch};

fn committed() -> PathBuf {
    workspace_root().join("weights/trained")
}

#[test]
fn the_committed_weights_are_trained_in_the_current_format() {
    let d = gaitd_weights::load(&committed()).expect("weights/trained loads");
    assert_eq!(d.value.outputs(), 4);
    let t = d.manifest.training.as_ref().expect("a [training] summary");
    assert!(
        t.episodes.is_some_and(|e| e > 0) && t.ticks.is_some_and(|n| n > 0),
        "{t:?}"
    );
    assert!(d.manifest.reward.scales.iter().all(|s| *s > 0.0));
    // The estimator is there and was measured on held-out episodes.
    assert_eq!(d.estimator.outputs(), 3);
    let r2 = t.metrics.get("estimator_r2_vx").copied();
    assert!(r2.is_some_and(|v| v > 0.5), "estimator R² of vx: {r2:?}");
    // The reward model meets issue [C]'s targets on held-out episodes (energy ≥ 0.9,
    // velocity ≥ 0.8), as its training measured them.
    for (term, min) in [("energy", 0.9), ("velocity", 0.8)] {
        let r2 = t.metrics.get(&format!("reward_r2_{term}")).copied();
        assert!(r2.is_some_and(|v| v >= min), "reward R² of {term}: {r2:?}");
    }
    // Trained, not the random writer's: the normalisation holds the data's statistics.
    assert!(d
        .manifest
        .normalisation
        .obs_std
        .iter()
        .any(|s| (*s - 1.0).abs() > 1e-3));
}

#[test]
fn the_daemon_defaults_to_the_committed_weights_and_walks_on_them() {
    let _x = gaitd_e2e::exclusive();
    // No --weights and no GAITD_WEIGHTS: the workspace's weights/trained.
    let daemon = policy_walk("trained", None, 2000);
    daemon.assert_success();
    assert_eq!(daemon.summary_value("ticks"), 2000.0, "{}", daemon.stdout);
    assert!(
        daemon.stderr.contains("weights/trained") && daemon.stderr.contains("the default"),
        "{}",
        daemon.stderr
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn the_committed_weights_under_another_layout_are_refused_by_name() {
    let dir = Scratch::new("trainedlayout");
    let w = dir.path("weights");
    copy_dir(&committed(), &w);
    let m = w.join("manifest.toml");
    let text = std::fs::read_to_string(&m).unwrap();
    let h = format!("{:#018x}", gaitd_weights::obs::OBS_LAYOUT_HASH);
    assert!(
        text.contains(&h),
        "the committed manifest lacks the daemon's layout hash {h}"
    );
    std::fs::write(&m, text.replace(&h, "0x0123456789abcdef")).unwrap();
    let ws = w.display().to_string();
    let d = Proc::spawn(
        "gaitd",
        &[
            "--lockstep",
            "--prefix",
            &unique_prefix("trainedlayout"),
            "--mode",
            "mppi",
            "--weights",
            &ws,
        ],
    )
    .wait(Duration::from_secs(30));
    assert_eq!(d.status.and_then(|s| s.code()), Some(2), "{d:?}");
    assert!(d.stderr.contains("observation layout"), "{}", d.stderr);
}
