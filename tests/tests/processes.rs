//! End-to-end: the real simulator and daemon binaries as separate processes over iceoryx2.

use std::path::Path;
use std::time::Duration;

use gaitd_e2e::{
    minimal_go1_mjcf, realtime_attempts, scenario, stand_sim, unique_prefix, Csv, Output, Proc, Scratch,
};

/// Episode-log column of the trunk height (see sim/README.md).
const TRUNK_Z: &str = "truth_base_pos_z";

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
            &scenario("stand.toml"),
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

#[test]
fn the_daemon_stands_the_robot_up_in_lockstep() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("stand-lockstep");
    let log = dir.path("episode.csv");
    let summary = lockstep_run("stand-lockstep", "5", &log);
    assert!(summary.contains("fallen no"), "{summary}");
    let csv = Csv::read(&log);
    // It starts lying down…
    assert!(
        csv.column(TRUNK_Z)[0] < 0.15,
        "the episode should start lying down"
    );
    // …and stands within ±1 cm of the target for the last 2 s.
    csv.assert_stands(2.0, 0.01, &summary);
}

#[test]
fn lockstep_runs_are_bit_identical() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("determinism");
    let a = dir.path("a.csv");
    let b = dir.path("b.csv");
    lockstep_run("det-a", "2", &a);
    lockstep_run("det-b", "2", &b);
    let (a, b) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(a.len() > 10_000, "log too short: {} bytes", a.len());
    assert!(a == b, "two lockstep runs of one scenario gave different logs");
}

#[test]
fn the_daemon_stands_the_robot_up_in_real_time() {
    let _serial = gaitd_e2e::exclusive();
    realtime_attempts("stand in real time", || {
        let (sim, daemon, csv) = realtime_run("stand-rt", 5.0, None);
        sim.assert_success();
        daemon.assert_success();
        assert!(daemon.stdout.contains("gaitd loop summary"), "{}", daemon.stdout);
        // The simulator steps as the robot's own computer would, not behind the host's other
        // work: where the daemon got SCHED_FIFO, so did the simulator, one level below it.
        assert!(sim.stdout.contains("real-time set-up:"), "{}", sim.stdout);
        if daemon.stderr.contains("SCHED_FIFO priority 80") {
            assert!(sim.stderr.contains("SCHED_FIFO priority 70"), "{}", sim.stderr);
        }
        // Real time on a shared machine: a looser band than lockstep, still a standing robot.
        let summaries = format!("{}\n{}", sim.stdout, daemon.stdout);
        if !sim.stdout.contains("fallen no") {
            return Err(format!("fell\n{summaries}"));
        }
        csv.stands(2.0, 0.02).map_err(|e| format!("{e}\n{summaries}"))
    });
}

/// Work at normal priority on every core (a build, another test binary) must not stop the
/// robot's states: with the simulator at the normal priority it did, the daemon damped on the
/// stale states and the robot sagged (5 of 5 runs under three busy loops, `--rt-priority 0`).
#[test]
fn the_robot_stands_in_real_time_beside_busy_work_on_every_core() {
    let _serial = gaitd_e2e::exclusive();
    realtime_attempts("stand beside busy work", || {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        let hogs: Vec<_> = (0..cores + 1)
            .map(|_| {
                let stop = std::sync::Arc::clone(&stop);
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                    }
                })
            })
            .collect();
        let (sim, daemon, csv) = realtime_run("stand-busy", 5.0, None);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        hogs.into_iter().for_each(|h| h.join().unwrap());
        sim.assert_success();
        daemon.assert_success();
        if !(daemon.stderr.contains("SCHED_FIFO priority 80")
            && sim.stderr.contains("SCHED_FIFO priority 70"))
        {
            // Without real-time scheduling nothing orders the robot before the busy work.
            eprintln!(
                "not judged: this system grants no SCHED_FIFO\n{}\n{}",
                sim.stderr, daemon.stderr
            );
            return Ok(());
        }
        let summaries = format!("{}\n{}", sim.stdout, daemon.stdout);
        csv.stands(2.0, 0.02).map_err(|e| format!("{e}\n{summaries}"))
    });
}

#[test]
fn the_simulator_loads_a_foreign_go1_model_with_model_flag() {
    // Alone: compiling the model takes a core from the real-time tests.
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("model");
    let path = dir.path("minimal_go1.xml");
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
}

#[test]
fn bad_command_lines_and_configs_are_clear_errors() {
    let _serial = gaitd_e2e::exclusive();
    let out = Proc::spawn(
        "gaitd-sim",
        &["--scenario", "/nonexistent/scenario.toml", "--check"],
    )
    .wait(Duration::from_secs(30));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("scenario"), "{}", out.stderr);

    let dir = Scratch::new("badcfg");
    let cfg = dir.path("gaitd.toml");
    std::fs::write(&cfg, "rate_hz = -5.0\n").unwrap();
    let out = Proc::spawn("gaitd", &["--config", &cfg.display().to_string()]).wait(Duration::from_secs(30));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("rate_hz"), "{}", out.stderr);
}

/// Acts as a hostile robot towards a real daemon: every kind of bad LowState is rejected,
/// counted under its own reason in telemetry, and the daemon keeps serving good states.
#[test]
fn the_daemon_rejects_and_counts_hostile_states_and_keeps_running() {
    use gaitd_ipc::{Ipc, Wake};
    use gaitd_schema::{LowCmd, LowState, Message, RejectReason, Telemetry, SCHEMA_VERSION};
    let _serial = gaitd_e2e::exclusive();

    let prefix = unique_prefix("hostile");
    let ipc = Ipc::new(&prefix, "fake-robot").unwrap();
    let state_pub = ipc.publisher::<LowState>(77).unwrap();
    let state_ready = ipc.notifier(Wake::State).unwrap();
    let cmd_sub = ipc.subscriber::<LowCmd>().unwrap();
    let telemetry_sub = ipc.subscriber::<Telemetry>().unwrap();
    let daemon = Proc::spawn("gaitd", &["--lockstep", "--prefix", &prefix]);

    let good = |seq: u64| {
        let mut s = LowState::empty(77);
        s.header.seq = seq;
        s.header.stamp_ns = gaitd_rt::monotonic_ns();
        for l in 0..4 {
            s.q[3 * l..3 * l + 3].copy_from_slice(&[0.0, 1.2, -2.7]);
        }
        s.temperature_c = [30.0; 12];
        s.imu_accel = [0.0, 0.0, 9.81];
        s
    };
    // Sends one state and waits until the daemon has had time to take it.
    let send = |s: &LowState| {
        state_pub.send_raw(s).unwrap();
        state_ready.notify().unwrap();
        std::thread::sleep(Duration::from_millis(150));
    };
    // The daemon answers a good state with a command for it.
    let answered = |seq: u64| {
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while std::time::Instant::now() < deadline {
            while let Some(c) = cmd_sub.try_recv().unwrap() {
                if c.state_seq == seq {
                    return true;
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        false
    };

    // The daemon may still be starting: repeat the first good state under new numbers.
    let mut seq = 1;
    loop {
        send(&good(seq));
        if answered(seq) {
            break;
        }
        seq += 1;
        assert!(seq < 50, "the daemon never answered");
    }
    let mut nan = good(seq + 1);
    nan.dq[3] = f32::NAN;
    send(&nan);
    let mut inf = good(seq + 1);
    inf.imu_gyro[0] = f32::INFINITY;
    send(&inf);
    let mut far = good(seq + 1);
    far.q[2] = 1.0; // a calf cannot bend forwards
    send(&far);
    let mut version = good(seq + 1);
    version.header.schema_version = SCHEMA_VERSION + 1;
    send(&version);
    send(&good(seq)); // repeated
    send(&good(seq - 1)); // stale (seq ≥ 1 here, so seq − 1 may be 0: still older)
    send(&good(seq + 1));
    assert!(
        answered(seq + 1),
        "the daemon stopped answering after the hostile states"
    );

    let mut last = None;
    while let Some(t) = telemetry_sub.try_recv().unwrap() {
        last = Some(t);
    }
    let t = last.expect("telemetry");
    let count = |r: RejectReason| t.rejects[r as usize];
    assert_eq!(count(RejectReason::NonFinite), 2, "{:?}", t.rejects);
    assert_eq!(count(RejectReason::OutOfRange), 1, "{:?}", t.rejects);
    assert_eq!(count(RejectReason::VersionMismatch), 1, "{:?}", t.rejects);
    assert_eq!(count(RejectReason::RepeatedSequence), 1, "{:?}", t.rejects);
    assert_eq!(count(RejectReason::StaleSequence), 1, "{:?}", t.rejects);
    assert_eq!(t.header.kind, Telemetry::KIND as u32);

    daemon.signal(libc::SIGTERM);
    let out = daemon.wait(Duration::from_secs(10));
    out.assert_success();
    assert!(out.stdout.contains("non_finite 2"), "{}", out.stdout);
}

/// Runs both in real time for `duration` s. With `stop = Some((signal, after_s))` the daemon
/// gets `signal` after `after_s` while the simulator runs on; otherwise SIGINT once the
/// simulator finished. Returns both outputs and the episode log.
fn realtime_run(test: &str, duration: f64, stop: Option<(i32, f64)>) -> (Output, Output, Csv) {
    let dir = Scratch::new(test);
    let log = dir.path("episode.csv");
    let prefix = unique_prefix(test);
    let duration = duration.to_string();
    let daemon = Proc::spawn("gaitd", &["--prefix", &prefix]);
    let sim = stand_sim(&prefix, &duration, Some(&log));
    let (sim, daemon) = match stop {
        Some((signal, after_s)) => {
            std::thread::sleep(Duration::from_secs_f64(after_s));
            daemon.signal(signal);
            let d = daemon.wait(Duration::from_secs(10));
            (sim.wait(Duration::from_secs(60)), d)
        }
        None => {
            let out = sim.wait(Duration::from_secs(60));
            daemon.signal(libc::SIGINT);
            (out, daemon.wait(Duration::from_secs(10)))
        }
    };
    sim.assert_success();
    let csv = Csv::read(&log);
    (sim, daemon, csv)
}

#[test]
fn a_terminated_daemon_sends_damping_before_it_exits() {
    let _serial = gaitd_e2e::exclusive();
    let (sim, daemon, csv) = realtime_run("sigterm", 4.5, Some((libc::SIGTERM, 3.0)));
    let sim = sim.stdout;
    daemon.assert_success();
    // The last command the simulator received: every joint in damping mode.
    let last = csv.rows.len() - 1;
    for j in ["FR_hip", "FL_thigh", "RR_calf", "RL_calf"] {
        let mode = csv.column(&format!("cmd_mode_{j}"))[last];
        assert_eq!(mode, gaitd_schema::motor_mode::DAMPING as f64, "{j}: {sim}");
    }
    // Before the signal the robot stood under servo commands.
    let servo_rows = csv
        .column("cmd_mode_FR_calf")
        .iter()
        .filter(|m| **m == 10.0)
        .count();
    assert!(servo_rows > 500, "only {servo_rows} servo ticks");
}

#[test]
fn a_killed_daemon_makes_the_simulator_hold_then_damp() {
    let _serial = gaitd_e2e::exclusive();
    let (sim, daemon, csv) = realtime_run("sigkill", 4.5, Some((libc::SIGKILL, 3.0)));
    let sim = sim.stdout;
    assert!(
        daemon.status.is_some_and(|s| !s.success()),
        "SIGKILL must end the daemon"
    );
    // Its last command was a servo command; the simulator held it, then timed out to damping.
    let last = csv.rows.len() - 1;
    assert_eq!(
        csv.column("cmd_mode_FR_calf")[last],
        gaitd_schema::motor_mode::SERVO as f64
    );
    assert!(sim.contains("damping timeouts 1"), "{sim}");
    // Damped, the robot sinks: the trunk ends lower than it stood.
    let z = csv.column(TRUNK_Z);
    let t = csv.column("sim_time_s");
    let stood = z
        .iter()
        .zip(&t)
        .filter(|(_, t)| **t > 2.0 && **t < 2.9)
        .map(|(z, _)| *z)
        .fold(0.0, f64::max);
    assert!(
        *z.last().unwrap() < stood - 0.02,
        "trunk {} vs stood {stood}",
        z.last().unwrap()
    );
}

/// A service created by a process of another schema: the daemon refuses to start (exit 3) and
/// says why, instead of reading foreign bytes.
#[test]
fn the_daemon_refuses_a_peer_of_another_schema_at_start_up() {
    use gaitd_ipc::iceoryx2::prelude::*;
    use gaitd_ipc::iceoryx2::service::attribute::AttributeSpecifier;
    let _serial = gaitd_e2e::exclusive();
    let prefix = unique_prefix("schema");
    set_log_level(LogLevel::Error);
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let name = ServiceName::new(&format!("{prefix}/low_state")).unwrap();
    let old_schema = AttributeSpecifier::new()
        .define(
            &"gaitd.schema_version".try_into().unwrap(),
            &"0".try_into().unwrap(),
        )
        .unwrap()
        .define(
            &"gaitd.layout_hash".try_into().unwrap(),
            &"00000000deadbeef".try_into().unwrap(),
        )
        .unwrap();
    let _service = node
        .service_builder(&name)
        .publish_subscribe::<gaitd_schema::LowState>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .create_with_attributes(&old_schema)
        .unwrap();
    let out = Proc::spawn("gaitd", &["--prefix", &prefix]).wait(Duration::from_secs(20));
    assert_eq!(out.status.and_then(|s| s.code()), Some(3), "{out:?}");
    assert!(out.stderr.contains("another schema"), "{}", out.stderr);
}

/// The simulator stops and a new one starts (a new session, sequence numbers from 1 again):
/// the daemon keeps running, damps while there is no state, and stands the new robot up.
#[test]
fn the_daemon_survives_a_simulator_restart_and_stands_the_new_robot() {
    let _serial = gaitd_e2e::exclusive();
    realtime_attempts("stand after a simulator restart", || {
        let dir = Scratch::new("restart");
        let log = dir.path("second.csv");
        let prefix = unique_prefix("restart");
        let daemon = Proc::spawn("gaitd", &["--prefix", &prefix]);
        let scenario = scenario("stand.toml");
        let run = |duration: &str, log: Option<&str>| {
            let mut args = vec![
                "--prefix",
                &prefix,
                "--scenario",
                &scenario,
                "--duration",
                duration,
            ];
            if let Some(l) = log {
                args.extend(["--log", l]);
            }
            Proc::spawn("gaitd-sim", &args).wait(Duration::from_secs(60))
        };
        run("2", None).assert_success();
        std::thread::sleep(Duration::from_millis(300));
        let log_s = log.display().to_string();
        let second = run("4", Some(&log_s));
        second.assert_success();
        daemon.signal(libc::SIGTERM);
        let d = daemon.wait(Duration::from_secs(10));
        d.assert_success();
        assert!(d.stdout.contains("peer restarts 1"), "{}", d.stdout);
        let summaries = format!("{}\n{}", second.stdout, d.stdout);
        Csv::read(&log)
            .stands(1.5, 0.02)
            .map_err(|e| format!("{e}\n{summaries}"))
    });
}
