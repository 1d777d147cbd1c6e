//! End-to-end: the real simulator and daemon binaries as separate processes over iceoryx2.

use std::path::Path;
use std::time::Duration;

use gaitd_e2e::{minimal_go1_mjcf, unique_prefix, Csv, Proc};

/// Episode-log column of the trunk height (see sim/README.md).
const TRUNK_Z: &str = "truth_base_pos_z";
/// The daemon's default stand height, m.
const STAND_HEIGHT: f64 = 0.28;

fn stand_scenario() -> String {
    gaitd_e2e::workspace_root()
        .join("sim/scenarios/stand.toml")
        .display()
        .to_string()
}

/// Runs the simulator and the daemon in lockstep for `duration` s and returns the log.
fn lockstep_run(test: &str, duration: &str, log: &Path) -> String {
    let prefix = unique_prefix(test);
    let log_s = log.display().to_string();
    let sim = Proc::spawn(
        "gaitd-sim",
        &[
            "--lockstep",
            "--prefix",
            &prefix,
            "--scenario",
            &stand_scenario(),
            "--duration",
            duration,
            "--log",
            &log_s,
        ],
    );
    let daemon = Proc::spawn("gaitd", &["--lockstep", "--prefix", &prefix]);
    let out = sim.wait(Duration::from_secs(120));
    daemon.signal(libc::SIGTERM);
    let d = daemon.wait(Duration::from_secs(10));
    out.assert_success();
    d.assert_success();
    out.stdout
}

fn assert_stands(csv: &Csv, last_s: f64, tol: f64) {
    let z = csv.column(TRUNK_Z);
    let t = csv.column("sim_time_s");
    let end = *t.last().unwrap();
    let window: Vec<f64> = z
        .iter()
        .zip(&t)
        .filter(|(_, t)| **t >= end - last_s)
        .map(|(z, _)| *z)
        .collect();
    assert!(window.len() > 100, "too few rows in the window: {}", window.len());
    for z in &window {
        assert!(
            (z - STAND_HEIGHT).abs() <= tol,
            "trunk height {z} outside {STAND_HEIGHT} ± {tol}"
        );
    }
}

#[test]
fn the_daemon_stands_the_robot_up_in_lockstep() {
    let dir = std::env::temp_dir().join(unique_prefix("stand-lockstep"));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("episode.csv");
    let summary = lockstep_run("stand-lockstep", "5", &log);
    assert!(summary.contains("fallen no"), "{summary}");
    let csv = Csv::read(&log);
    // It starts lying down…
    assert!(
        csv.column(TRUNK_Z)[0] < 0.15,
        "the episode should start lying down"
    );
    // …and stands within ±1 cm of the target for the last 2 s.
    assert_stands(&csv, 2.0, 0.01);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn lockstep_runs_are_bit_identical() {
    let dir = std::env::temp_dir().join(unique_prefix("determinism"));
    std::fs::create_dir_all(&dir).unwrap();
    let a = dir.join("a.csv");
    let b = dir.join("b.csv");
    lockstep_run("det-a", "2", &a);
    lockstep_run("det-b", "2", &b);
    let (a, b) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(a.len() > 10_000, "log too short: {} bytes", a.len());
    assert!(a == b, "two lockstep runs of one scenario gave different logs");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_daemon_stands_the_robot_up_in_real_time() {
    let dir = std::env::temp_dir().join(unique_prefix("stand-rt"));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("episode.csv");
    let prefix = unique_prefix("stand-rt");
    let log_s = log.display().to_string();
    let daemon = Proc::spawn("gaitd", &["--prefix", &prefix]);
    let sim = Proc::spawn(
        "gaitd-sim",
        &[
            "--prefix",
            &prefix,
            "--scenario",
            &stand_scenario(),
            "--duration",
            "5",
            "--log",
            &log_s,
        ],
    );
    let out = sim.wait(Duration::from_secs(60));
    daemon.signal(libc::SIGINT);
    let d = daemon.wait(Duration::from_secs(10));
    out.assert_success();
    d.assert_success();
    assert!(d.stdout.contains("gaitd loop summary"), "{}", d.stdout);
    assert!(out.stdout.contains("fallen no"), "{}", out.stdout);
    // Real time on a shared machine: a looser band than lockstep, still a standing robot.
    assert_stands(&Csv::read(&log), 2.0, 0.02);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_simulator_loads_a_foreign_go1_model_with_model_flag() {
    let dir = std::env::temp_dir().join(unique_prefix("model"));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("minimal_go1.xml");
    std::fs::write(&path, minimal_go1_mjcf()).unwrap();
    let p = path.display().to_string();
    let out = Proc::spawn("gaitd-sim", &["--model", &p, "--check"]).wait(Duration::from_secs(30));
    out.assert_success();
    assert!(out.stdout.contains("total mass"), "{}", out.stdout);

    // The same file without one of the standard joints is refused, naming the joint.
    std::fs::write(&path, minimal_go1_mjcf().replace("RL_calf_joint", "RL_knee")).unwrap();
    let out = Proc::spawn("gaitd-sim", &["--model", &p, "--check"]).wait(Duration::from_secs(30));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("RL_calf_joint"), "{}", out.stderr);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_command_lines_and_configs_are_clear_errors() {
    let out = Proc::spawn(
        "gaitd-sim",
        &["--scenario", "/nonexistent/scenario.toml", "--check"],
    )
    .wait(Duration::from_secs(30));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("scenario"), "{}", out.stderr);

    let dir = std::env::temp_dir().join(unique_prefix("badcfg"));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("gaitd.toml");
    std::fs::write(&cfg, "rate_hz = -5.0\n").unwrap();
    let out = Proc::spawn("gaitd", &["--config", &cfg.display().to_string()]).wait(Duration::from_secs(30));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("rate_hz"), "{}", out.stderr);
    std::fs::remove_dir_all(&dir).ok();
}
