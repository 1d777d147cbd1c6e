//! End-to-end: the readiness suite (`gaitd-readiness`) against the real simulator and daemon
//! processes it starts itself (mode mppi, random weights): every check passes, a daemon with
//! a slower stale-state rule fails `stale_state`, and set-up problems are exit 2.

use std::path::Path;
use std::time::Duration;

use gaitd_e2e::{Output, Proc, Scratch};

/// Runs the suite with `args` plus `--out dir`; returns its output and the JSON report.
fn readiness(dir: &Path, args: &[&str]) -> (Output, Option<serde_json::Value>) {
    let out = dir.display().to_string();
    let mut all = vec!["--out", out.as_str()];
    all.extend_from_slice(args);
    let o = Proc::spawn("gaitd-readiness", &all).wait(Duration::from_secs(240));
    let report = std::fs::read_to_string(dir.join("readiness.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    (o, report)
}

fn code(o: &Output) -> Option<i32> {
    o.status.and_then(|s| s.code())
}

fn check<'a>(report: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    report["checks"]
        .as_array()
        .and_then(|c| c.iter().find(|c| c["name"] == name))
        .unwrap_or_else(|| panic!("no check {name} in {report}"))
}

const CHECKS: [&str; 10] = [
    "schema_handshake",
    "second_daemon_refused",
    "sustained_rate",
    "zero_allocations",
    "hostile_messages",
    "limits",
    "stale_state",
    "estop_latency",
    "daemon_restart",
    "sim_restart",
];

#[test]
fn every_readiness_check_passes_against_the_real_processes() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("readiness-pass");
    // This test checks the suite and the processes, not the CI machine's real-time quality:
    // shared virtual machines stall for milliseconds now and then (a probe thread at
    // SCHED_FIFO 99 sees it too), so such misses are not counted and a few more are allowed.
    // The strict rule (0 misses) is the default of the tool and of its real runs. A 3 s WALK
    // half leaves room for one stale-state recovery (a 1.5 s rise) if the simulator stalls.
    // For the same reason the planner plans with small random networks: on the slowest CPUs
    // this project meets (an AMD EPYC family 23 core), the paper's shapes take about 2.4 ms
    // a tick at the smallest budget (`gaitd --calibrate`), past what a 330 Hz tick leaves,
    // and every plan falls back, which the suite reports and this test is not about.
    let (o, report) = readiness(
        &dir.path("report"),
        &[
            "--sustain-secs",
            "6",
            "--excuse-stalls",
            "--allow-missed",
            "10",
            "--weights-hidden",
            "64,32",
        ],
    );
    let report = report.unwrap_or_else(|| panic!("no JSON report: {o:?}"));
    assert_eq!(code(&o), Some(0), "{}\n{}", o.stdout, o.stderr);
    assert_eq!(report["format"], "gaitd-readiness-report");
    assert_eq!(report["format_version"], 1);
    assert_eq!(report["exit_code"], 0);
    let checks = report["checks"].as_array().unwrap();
    let names: Vec<&str> = checks.iter().map(|c| c["name"].as_str().unwrap()).collect();
    assert_eq!(names, CHECKS);
    for (i, c) in checks.iter().enumerate() {
        assert_eq!(c["number"], i as u64 + 1);
        assert_eq!(
            c["verdict"], "pass",
            "{}: {}\n{}",
            c["name"], c["detail"], o.stdout
        );
        assert!(!c["threshold"].as_str().unwrap().is_empty(), "{c}");
        assert!(!c["measures"].as_array().unwrap().is_empty(), "{c}");
    }
    // The planner's loop was covered: the limits check saw commands of the WALK phase.
    let walk = check(&report, "limits")["measures"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "walk-phase commands checked")
        .unwrap()["value"]
        .as_f64()
        .unwrap();
    assert!(walk > 100.0, "only {walk} commands checked while walking");
    let md = std::fs::read_to_string(dir.path("report").join("readiness.md")).unwrap();
    assert!(md.contains("| 7 | `stale_state` | pass |"), "{md}");
}

/// A daemon that tolerates 8 stale ticks instead of 2: the suite must notice and fail.
#[test]
fn a_daemon_with_a_slow_stale_rule_fails_the_stale_state_check() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("readiness-stale");
    let cfg = dir.path("slow-stale.toml");
    std::fs::write(&cfg, "stale_ticks_to_damp = 8\n").unwrap();
    let cfg = cfg.display().to_string();
    let (o, report) = readiness(
        &dir.path("report"),
        &[
            "--only",
            "stale_state",
            "--daemon-arg",
            "--config",
            "--daemon-arg",
            &cfg,
        ],
    );
    let report = report.unwrap_or_else(|| panic!("no JSON report: {o:?}"));
    assert_eq!(code(&o), Some(1), "{}\n{}", o.stdout, o.stderr);
    let stale = check(&report, "stale_state");
    assert_eq!(stale["verdict"], "fail", "{stale}");
    let ticks = stale["measures"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "ticks from the last fresh state to all-DAMPING")
        .unwrap_or_else(|| panic!("{stale}"))["value"]
        .as_f64()
        .unwrap();
    assert_eq!(ticks, 8.0, "{stale}");
    for name in CHECKS.iter().filter(|n| **n != "stale_state") {
        assert_eq!(check(&report, name)["verdict"], "skipped");
    }
}

#[test]
fn usage_and_set_up_problems_are_exit_2() {
    let dir = Scratch::new("readiness-setup");
    let (o, _) = readiness(&dir.path("a"), &["--only", "no_such_check"]);
    assert_eq!(code(&o), Some(2), "{o:?}");
    assert!(o.stderr.contains("unknown check 'no_such_check'"), "{}", o.stderr);
    let (o, _) = readiness(&dir.path("c"), &["--weights-hidden", "64,0"]);
    assert_eq!(code(&o), Some(2), "{o:?}");
    assert!(o.stderr.contains("--weights-hidden"), "{}", o.stderr);

    let empty = dir.path("empty-bin");
    std::fs::create_dir_all(&empty).unwrap();
    let empty = empty.display().to_string();
    let (o, report) = readiness(&dir.path("b"), &["--bin-dir", &empty]);
    assert_eq!(code(&o), Some(2), "{o:?}");
    let report = report.expect("a report even for a set-up failure");
    assert_eq!(report["exit_code"], 2);
    assert!(
        report["aborted"].as_str().unwrap().contains("gaitd is missing"),
        "{report}"
    );
    assert_eq!(check(&report, "sustained_rate")["verdict"], "not_run");
}
