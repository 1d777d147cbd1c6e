//! A recorded lockstep run of the real processes replays offline through the daemon's tick
//! core (`Gaitd::step` and the host's `seal`) to byte-identical commands: the core is pure,
//! and nothing the host does is missing from it.

use std::path::Path;

use gaitd::config::{Clocking, Config, Mode};
use gaitd::learned::Learned;
use gaitd::tick::Gaitd;
use gaitd_e2e::{lockstep_pair, workspace_root, Scratch};
use gaitd_host::record::{self, Record};
use gaitd_host::{seal, Controller};
use gaitd_schema::{LowCmd, Message, Telemetry};

/// The motor fields and the answered state of a command, as bits (the header's stamp differs).
fn body(c: &LowCmd) -> Vec<u32> {
    let mut v: Vec<u32> = c.mode.iter().map(|&m| m as u32).collect();
    for a in [&c.q_des, &c.dq_des, &c.kp, &c.kd, &c.tau_ff] {
        v.extend(a.iter().map(|x| x.to_bits()));
    }
    v.extend([c.state_seq as u32, (c.state_seq >> 32) as u32]);
    v
}

/// The daemon's config file of a run, if any (workspace-relative), and the config it gives.
fn config(file: Option<&str>) -> Config {
    file.map_or_else(Config::default, |f| {
        Config::from_file(&workspace_root().join(f)).unwrap()
    })
}

/// Replays `records` through a fresh daemon controller of `mode` (config file `file`); the
/// ticks whose command differs from the recorded one.
fn replay(records: &[Record], mode: Mode, weights: &Path, file: Option<&str>) -> Vec<usize> {
    let cfg = Config {
        mode,
        clocking: Clocking::Lockstep,
        weights: Some(weights.to_path_buf()),
        ..config(file)
    };
    let d = gaitd_weights::load(weights).unwrap();
    let learned = Learned::new(&cfg, &d).unwrap();
    let kd = cfg.damping_kd;
    let mut g = Gaitd::new(cfg, Some(learned));
    // The host's command buffer before the first tick: damping.
    let mut cmd = LowCmd::empty(1);
    gaitd_go1::damping(&mut cmd, kd);
    let mut t = Telemetry::empty(1);
    let mut differ = Vec::new();
    for (k, r) in records.iter().enumerate() {
        let i = r.inputs();
        g.step(&i, &mut cmd, &mut t);
        seal(&mut cmd, i.state, kd);
        if body(&cmd) != body(&r.cmd) {
            differ.push(k);
        }
    }
    differ
}

fn record_and_replay(test: &str, mode: &str, m: Mode, ticks: u64, file: Option<&str>) {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new(test);
    let rec = dir.path("run.rec");
    let weights = workspace_root().join("weights/trained");
    let (rec_s, weights_s) = (rec.display().to_string(), weights.display().to_string());
    let mut args = vec!["--mode", mode, "--weights", &weights_s, "--record", &rec_s];
    let file_s = file.map(|f| workspace_root().join(f).display().to_string());
    if let Some(f) = &file_s {
        args.extend(["--config", f]);
    }
    let (daemon, sim) = lockstep_pair(test, "walk_push.toml", &[], &args, ticks);
    daemon.assert_success();
    assert!(sim.stdout.contains("fallen no"), "{}", sim.stdout);
    let records = record::read(&rec).unwrap();
    assert_eq!(records.len() as u64, ticks, "one record per tick");
    let walking = records
        .iter()
        .filter(|r| r.has_operator && r.operator.mode == gaitd_schema::operator_mode::WALK)
        .count();
    assert!(walking > 300, "the run must walk: {walking} walking ticks");
    let differ = replay(&records, m, &weights, file);
    assert!(
        differ.is_empty(),
        "{} of {} replayed commands differ, first at tick {:?}",
        differ.len(),
        records.len(),
        differ.first()
    );
    // The comparison can fail: the other learned mode gives other commands once walking.
    let other = if m == Mode::Policy {
        Mode::Mppi
    } else {
        Mode::Policy
    };
    assert!(
        !replay(&records, other, &weights, file).is_empty(),
        "{other:?} replayed identically"
    );
}

#[test]
fn a_recorded_policy_walk_replays_to_identical_commands() {
    // Stands up, then walks from 4 s (walk_push.toml): 6 s of ticks.
    record_and_replay("replay-policy", "policy", Mode::Policy, 1980, None);
}

#[test]
fn a_recorded_mppi_walk_replays_to_identical_commands() {
    // The planner as `make demo` runs it: the realtime profile's own sampling (σ 0.5) falls in
    // this scenario's walk since the policy copies' frames carry their own step's clock.
    record_and_replay(
        "replay-mppi",
        "mppi",
        Mode::Mppi,
        1650,
        Some("tools/demo/mppi-trained.toml"),
    );
}

#[test]
fn a_recording_is_refused_in_real_time_with_a_clear_error() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("replay-rt");
    let rec = dir.path("run.rec").display().to_string();
    let out = gaitd_e2e::Proc::spawn("gaitd", &["--record", &rec]).wait(std::time::Duration::from_secs(30));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("--record needs --lockstep"), "{}", out.stderr);
}
