//! The binary end to end against a fake daemon in this test process: real iceoryx2 services
//! on a prefix of its own, no simulator needed. Exit codes, output files, the comparison.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use gaitd_ipc::{new_session_id, Ipc, Wake};
use gaitd_rt::{monotonic_ns, sleep_until};
use gaitd_schema::{LowCmd, Message, Telemetry};

const RATE_HZ: u64 = 500;
const PERIOD_NS: u64 = 1_000_000_000 / RATE_HZ;
/// The fake daemon misses a deadline every this many ticks.
const MISS_EVERY: u64 = 100;

fn prefix(test: &str) -> String {
    format!("gaitd-profile-it-{}-{test}", std::process::id())
}

fn scratch(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(prefix(test));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn profile<S: AsRef<OsStr>>(args: &[S]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gaitd-profile"));
    c.args(args).arg("--quiet").stdin(Stdio::null());
    c
}

fn run<S: AsRef<OsStr>>(args: &[S]) -> Output {
    profile(args).output().expect("gaitd-profile runs")
}

/// A recording of `secs` of the fake daemon on `prefix`, at its rate, with `more` arguments.
fn recording(prefix: &str, secs: &str, more: &[&str]) -> Vec<String> {
    let rate = RATE_HZ.to_string();
    let args = ["--prefix", prefix, "--duration", secs, "--rate-hz", &rate];
    args.iter().chain(more).map(|a| a.to_string()).collect()
}

/// A short recording compared against `baseline`, with `more` arguments.
fn compared(prefix: &str, baseline: &Path, more: &[&str]) -> Output {
    let mut args = recording(prefix, "0.7", &["--compare", baseline.to_str().unwrap()]);
    args.extend(more.iter().map(|a| a.to_string()));
    run(&args)
}

fn code(o: &Output) -> i32 {
    o.status.code().unwrap_or(-1)
}

fn text(o: &Output) -> String {
    format!(
        "--- stdout\n{}\n--- stderr\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Publishes LowCmd + event + telemetry on the real-time grid like gaitd, with synthetic
/// timing fields (so the telemetry-derived statistics are deterministic).
struct FakeDaemon {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl FakeDaemon {
    fn start(prefix: &str) -> FakeDaemon {
        let stop = Arc::new(AtomicBool::new(false));
        let (p, s) = (prefix.to_string(), Arc::clone(&stop));
        let thread = std::thread::spawn(move || {
            // Ports are not Send: created on this thread.
            let ipc = Ipc::new(&p, "fake-gaitd").unwrap();
            let session = new_session_id();
            let mut cmd_pub = ipc.publisher::<LowCmd>(session).unwrap();
            let mut tel_pub = ipc.publisher::<Telemetry>(session).unwrap();
            let ready = ipc.notifier(Wake::Cmd).unwrap();
            let mut cmd = LowCmd::empty(session);
            let mut t = Telemetry::empty(session);
            let start = monotonic_ns() + PERIOD_NS;
            let mut tick = 0u64;
            while !s.load(Ordering::Relaxed) {
                let deadline = start + tick * PERIOD_NS;
                sleep_until(deadline);
                cmd.state_seq = tick + 1;
                cmd_pub.publish(&mut cmd).unwrap();
                ready.notify().unwrap();
                t.tick = tick;
                t.deadline_ns = deadline;
                t.state_seq = tick + 1;
                t.wake_latency_ns = 30_000;
                t.period_ns = PERIOD_NS as i64 + if tick.is_multiple_of(2) { 2_000 } else { -2_000 };
                t.compute_ns = 50_000;
                t.state_to_cmd_ns = 400_000;
                t.missed_deadlines = tick / MISS_EVERY;
                tel_pub.publish(&mut t).unwrap();
                tick += 1;
            }
        });
        FakeDaemon {
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for FakeDaemon {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The entry of metric `key` in a profile.json.
fn metric<'a>(profile: &'a serde_json::Value, key: &str) -> &'a serde_json::Value {
    profile["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["key"] == key)
        .unwrap()
}

#[test]
fn records_writes_every_file_and_compares() {
    let p = prefix("record");
    let dir = scratch("record");
    let out = dir.join("run1");
    let _daemon = FakeDaemon::start(&p);
    let o = run(&recording(&p, "1.5", &["--out", out.to_str().unwrap()]));
    assert_eq!(code(&o), 0, "{}", text(&o));
    for f in [
        "profile.md",
        "profile.json",
        "percentiles.csv",
        "timeline.csv",
        "histogram.png",
        "timeline.png",
    ] {
        assert!(out.join(f).exists(), "{f} missing\n{}", text(&o));
    }
    let j = json(&out.join("profile.json"));
    let ticks = j["ticks"].as_u64().unwrap();
    assert!((600..=800).contains(&ticks), "{ticks}");
    assert_eq!(j["inferred_rate_hz"].as_f64(), Some(RATE_HZ as f64));
    let misses = j["missed_deadlines"].as_u64().unwrap();
    assert!(
        misses.abs_diff(ticks / MISS_EVERY) <= 1,
        "{misses} misses in {ticks} ticks"
    );
    let compute = metric(&j, "compute");
    assert!(
        (compute["p99_us"].as_f64().unwrap() - 50.0).abs() < 0.1,
        "{compute}"
    );
    let ipc = metric(&j, "ipc_cmd");
    assert!(ipc["count"].as_u64().unwrap() > ticks / 2, "{ipc}");
    let timeline = std::fs::read_to_string(out.join("timeline.csv")).unwrap();
    assert_eq!(timeline.lines().count() as u64, ticks + 1);
    assert!(String::from_utf8_lossy(&o.stdout).contains("compute (wake → command)"));

    // The same daemon against that run with a wide rule: no regression.
    let baseline = out.join("profile.json");
    let wide_rule = [
        "--tolerance",
        "10",
        "--slack-us",
        "20000",
        "--miss-rate-slack",
        "0.05",
    ];
    let o = compared(&p, &baseline, &wide_rule);
    assert_eq!(code(&o), 0, "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("no regression"),
        "{}",
        text(&o)
    );

    // A baseline where compute took 5 µs: 50 µs now is a regression, exit 1.
    let mut fast = json(&baseline);
    for m in fast["metrics"].as_array_mut().unwrap() {
        if m["key"] == "compute" {
            for k in ["p50_us", "p99_us", "p999_us"] {
                m[k] = serde_json::json!(5.0);
            }
        }
    }
    let fast_path = dir.join("fast.json");
    std::fs::write(&fast_path, serde_json::to_string(&fast).unwrap()).unwrap();
    let run3 = dir.join("run3");
    let o = compared(&p, &fast_path, &["--out", run3.to_str().unwrap()]);
    assert_eq!(code(&o), 1, "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("compute p99") && stdout.contains("REGRESSED"),
        "{}",
        text(&o)
    );
    let md = std::fs::read_to_string(run3.join("profile.md")).unwrap();
    assert!(md.contains("## Comparison against"), "{md}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_signal_stops_the_run_early_with_a_report() {
    let p = prefix("signal");
    let dir = scratch("signal");
    let _daemon = FakeDaemon::start(&p);
    let child = profile(&recording(&p, "60", &["--out", dir.to_str().unwrap()]))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1200));
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    assert_eq!(code(&o), 0, "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("stopped early by a signal"));
    let j = json(&dir.join("profile.json"));
    assert_eq!(j["ended"], "signal");
    assert!(j["ticks"].as_u64().unwrap() > 100);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_output_file_that_cannot_be_written_is_exit_4() {
    let p = prefix("unwritable");
    let dir = scratch("unwritable");
    // A directory where profile.json goes: the up-front probe passes, the final rename fails.
    std::fs::create_dir_all(dir.join("profile.json/taken")).unwrap();
    let _daemon = FakeDaemon::start(&p);
    let o = run(&recording(&p, "0.3", &["--out", dir.to_str().unwrap()]));
    assert_eq!(code(&o), 4, "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("could not write"),
        "{}",
        text(&o)
    );
    // Every other file is still written.
    assert!(dir.join("percentiles.csv").exists() && dir.join("profile.md").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn no_telemetry_is_exit_3() {
    let p = prefix("silent");
    let o = run(&["--prefix", &p, "--wait-secs", "0.3", "--duration", "1"]);
    assert_eq!(code(&o), 3, "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "no telemetry on prefix {p} within 0.3 s: is gaitd running?"
        )),
        "{err}"
    );
}

#[test]
fn bad_baselines_and_arguments_are_exit_2_before_recording() {
    let dir = scratch("bad");
    let garbage = dir.join("garbage.json");
    std::fs::write(&garbage, "{ not json").unwrap();
    let other = dir.join("other.json");
    std::fs::write(&other, r#"{"format":"gaitd-profile","version":999}"#).unwrap();
    let missing = dir.join("missing.json");
    // A prefix nobody publishes on: exit 2 comes before any waiting.
    let p = prefix("bad");
    for (baseline, want) in [
        (&garbage, "not a gaitd-profile"),
        (&other, "version 999"),
        (&missing, "cannot read"),
    ] {
        let o = run(&[
            "--prefix",
            &p,
            "--compare",
            baseline.to_str().unwrap(),
            "--wait-secs",
            "30",
        ]);
        assert_eq!(code(&o), 2, "{}", text(&o));
        assert!(String::from_utf8_lossy(&o.stderr).contains(want), "{}", text(&o));
    }
    let o = run(&["--duration", "-1"]);
    assert_eq!(code(&o), 2, "{}", text(&o));
    let o = run(&["--no-such-flag"]);
    assert_eq!(code(&o), 2, "{}", text(&o));
    let o = run(&["--help"]);
    assert_eq!(code(&o), 0);
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(
        help.contains("Exit codes: 0") && help.contains("1 regression"),
        "{help}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
