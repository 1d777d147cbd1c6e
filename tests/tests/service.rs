//! The service side of the real processes: the systemd notify protocol on a real notify
//! socket, the single-instance lock, the real-time set-up's failure modes, and the unit files.

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use gaitd_e2e::{bin, scenario, unique_prefix, workspace_root, Proc, Scratch};

/// A notify socket like systemd's: every datagram the service sends, one string per message.
struct NotifySocket {
    sock: UnixDatagram,
    path: PathBuf,
    seen: Vec<String>,
}

impl NotifySocket {
    fn bind(path: PathBuf) -> NotifySocket {
        let sock = UnixDatagram::bind(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        sock.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        NotifySocket {
            sock,
            path,
            seen: Vec::new(),
        }
    }

    fn env(&self) -> String {
        self.path.display().to_string()
    }

    /// Reads datagrams for `d`.
    fn collect_for(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.read_one();
        }
    }

    /// Reads until a message contains `what` (true) or `timeout` passes (false).
    fn wait_for(&mut self, what: &str, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        let from = self.seen.len();
        while Instant::now() < end {
            self.read_one();
            if self.seen[from..].iter().any(|m| m.contains(what)) {
                return true;
            }
        }
        false
    }

    fn read_one(&mut self) {
        let mut buf = [0u8; 4096];
        if let Ok(n) = self.sock.recv(&mut buf) {
            self.seen.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
    }

    fn count(&self, what: &str) -> usize {
        self.seen.iter().filter(|m| m.contains(what)).count()
    }
}

/// The daemon under a (simulated) service manager: pings while its loop runs, READY only once
/// a robot state is in, STATUS lines that say what it does, STOPPING on SIGTERM. The simulator
/// speaks the same protocol.
#[test]
fn the_daemon_and_the_simulator_speak_sd_notify_on_a_real_socket() {
    let _serial = gaitd_e2e::exclusive();
    let scratch = Scratch::new("notify");
    let prefix = unique_prefix("notify");
    let mut daemon_sock = NotifySocket::bind(scratch.path("daemon.sock"));
    let mut sim_sock = NotifySocket::bind(scratch.path("sim.sock"));
    let daemon_env = daemon_sock.env();
    // WatchdogSec=0.4s: pings every 200 ms.
    let daemon = Proc::spawn_env(
        "gaitd",
        &["--prefix", &prefix],
        &[("NOTIFY_SOCKET", &daemon_env), ("WATCHDOG_USEC", "400000")],
    );

    // No robot yet: alive (pings) but not ready.
    daemon_sock.collect_for(Duration::from_millis(1500));
    assert!(daemon_sock.count("WATCHDOG=1") >= 3, "{:?}", daemon_sock.seen);
    assert_eq!(daemon_sock.count("READY=1"), 0, "{:?}", daemon_sock.seen);
    assert!(
        daemon_sock.count("STATUS=waiting for the first robot state") >= 1,
        "{:?}",
        daemon_sock.seen
    );

    let sim_env = sim_sock.env();
    let scenario = scenario("stand.toml");
    let sim = Proc::spawn_env(
        "gaitd-sim",
        &["--prefix", &prefix, "--scenario", &scenario, "--duration", "30"],
        &[("NOTIFY_SOCKET", &sim_env), ("WATCHDOG_USEC", "400000")],
    );
    assert!(
        sim_sock.wait_for("READY=1", Duration::from_secs(10)),
        "{:?}",
        sim_sock.seen
    );
    assert!(
        daemon_sock.wait_for("READY=1", Duration::from_secs(10)),
        "{:?}",
        daemon_sock.seen
    );
    assert!(
        daemon_sock.wait_for("STATUS=standing;", Duration::from_secs(10)),
        "{:?}",
        daemon_sock.seen
    );
    sim_sock.collect_for(Duration::from_millis(500));
    assert!(sim_sock.count("WATCHDOG=1") >= 2, "{:?}", sim_sock.seen);
    let pings = daemon_sock.count("WATCHDOG=1");
    daemon_sock.collect_for(Duration::from_millis(600));
    assert!(
        daemon_sock.count("WATCHDOG=1") >= pings + 2,
        "{:?}",
        daemon_sock.seen
    );

    let threads = thread_policies(daemon.pid());
    let locked_kb = vm_locked_kb(daemon.pid());

    daemon.signal(libc::SIGTERM);
    assert!(
        daemon_sock.wait_for("STOPPING=1", Duration::from_secs(5)),
        "{:?}",
        daemon_sock.seen
    );
    let out = daemon.wait(Duration::from_secs(10));
    out.assert_success();

    // The loop (main thread) runs SCHED_FIFO 80 where permitted (else the daemon said why);
    // the supervisor stays on the normal scheduler; memory is locked where permitted.
    let policy = |name: &str| {
        threads
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|&(_, p, prio)| (p, prio))
            .unwrap_or_else(|| panic!("no thread {name} in {threads:?}"))
    };
    if out.stderr.contains("SCHED_FIFO not applied") {
        assert_eq!(policy("gaitd").0, libc::SCHED_OTHER, "{threads:?}");
    } else {
        assert_eq!(
            policy("gaitd"),
            (libc::SCHED_FIFO, 80),
            "{threads:?}\n{}",
            out.stderr
        );
    }
    assert_eq!(policy("supervisor").0, libc::SCHED_OTHER, "{threads:?}");
    if !out.stderr.contains("mlockall not applied") {
        assert!(locked_kb > 0, "VmLck {locked_kb} kB\n{}", out.stderr);
    }
    sim.signal(libc::SIGTERM);
    assert!(
        sim_sock.wait_for("STOPPING=1", Duration::from_secs(5)),
        "{:?}",
        sim_sock.seen
    );
    sim.wait(Duration::from_secs(10)).assert_success();
    assert_eq!(daemon_sock.count("READY=1"), 1, "{:?}", daemon_sock.seen);
}

fn wait_exit(p: Proc, timeout: Duration) -> gaitd_e2e::Output {
    let out = p.wait(timeout);
    assert!(out.status.is_some(), "{} did not exit: {out:?}", out.name);
    out
}

/// A second daemon (or simulator) on the same prefix exits 4 before opening any port, naming
/// the one that runs; the first is not disturbed.
#[test]
fn a_second_daemon_or_simulator_on_the_same_prefix_is_refused() {
    let _serial = gaitd_e2e::exclusive();
    let prefix = unique_prefix("second");
    let first = Proc::spawn("gaitd", &["--prefix", &prefix]);
    let sim = Proc::spawn("gaitd-sim", &["--prefix", &prefix, "--duration", "30"]);
    std::thread::sleep(Duration::from_millis(1500));

    let second = wait_exit(
        Proc::spawn("gaitd", &["--prefix", &prefix]),
        Duration::from_secs(10),
    );
    assert_eq!(second.status.and_then(|s| s.code()), Some(4), "{second:?}");
    assert!(second.stderr.contains("already running"), "{}", second.stderr);
    assert!(
        second.stderr.contains(&format!("pid {}", first.pid())),
        "{}",
        second.stderr
    );
    let second_sim = wait_exit(
        Proc::spawn("gaitd-sim", &["--prefix", &prefix, "--duration", "30"]),
        Duration::from_secs(20),
    );
    assert_eq!(
        second_sim.status.and_then(|s| s.code()),
        Some(4),
        "{second_sim:?}"
    );
    assert!(
        second_sim.stderr.contains("already running"),
        "{}",
        second_sim.stderr
    );

    // Another prefix is another robot: allowed.
    let other = Proc::spawn("gaitd", &["--prefix", &unique_prefix("second-other")]);
    std::thread::sleep(Duration::from_millis(500));
    other.signal(libc::SIGTERM);
    wait_exit(other, Duration::from_secs(10)).assert_success();

    first.signal(libc::SIGTERM);
    let out = wait_exit(first, Duration::from_secs(10));
    out.assert_success();
    // The first kept running the whole time: it ticked for about two seconds or more.
    let ticks: u64 = out
        .stdout
        .lines()
        .find_map(|l| l.trim().strip_prefix("ticks "))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no tick count in {}", out.stdout));
    assert!(ticks > 500, "{}", out.stdout);
    drop(sim);
}

fn write(path: &Path, text: &str) -> String {
    std::fs::write(path, text).unwrap();
    path.display().to_string()
}

/// Real-time steps that cannot be applied are warnings that name the fix, or exit 5 when the
/// config requires real time.
#[test]
fn realtime_set_up_failures_warn_or_exit_5_when_required() {
    let _serial = gaitd_e2e::exclusive();
    let scratch = Scratch::new("rt");
    let cpu = 1023; // inside the CPU set, on no machine this runs on
    let soft = write(&scratch.path("soft.toml"), &format!("[realtime]\ncpu = {cpu}\n"));
    let hard = write(
        &scratch.path("hard.toml"),
        &format!("[realtime]\ncpu = {cpu}\nrequired = true\n"),
    );
    let p = Proc::spawn(
        "gaitd",
        &["--prefix", &unique_prefix("rt-hard"), "--config", &hard],
    );
    let out = wait_exit(p, Duration::from_secs(10));
    assert_eq!(out.status.and_then(|s| s.code()), Some(5), "{out:?}");
    assert!(out.stderr.contains("required"), "{}", out.stderr);
    assert!(out.stderr.contains("CPU pinning"), "{}", out.stderr);

    let p = Proc::spawn(
        "gaitd",
        &[
            "--prefix",
            &unique_prefix("rt-soft"),
            "--config",
            &soft,
            "--duration",
            "1",
        ],
    );
    let out = wait_exit(p, Duration::from_secs(10));
    out.assert_success();
    assert!(
        out.stderr.contains(&format!("CPU {cpu} is not available")),
        "{}",
        out.stderr
    );

    let bad = write(&scratch.path("bad.toml"), "[realtime]\npriority = 0\n");
    let p = Proc::spawn("gaitd", &["--prefix", &unique_prefix("rt-bad"), "--config", &bad]);
    let out = wait_exit(p, Duration::from_secs(10));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("realtime.priority"), "{}", out.stderr);
}

/// Every key a real-time notify service needs, in both units.
fn unit_keys(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.starts_with('#') && !l.starts_with('[') && l.contains('='))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

#[test]
fn the_units_install_and_declare_notify_watchdog_restart_realtime_and_ipc() {
    let scratch = Scratch::new("units");
    let root = workspace_root();
    for unit in ["gaitd.service", "gaitd-sim.service"] {
        let text = std::fs::read_to_string(root.join("tools/systemd").join(unit)).unwrap();
        let keys = unit_keys(&text);
        let get = |k: &str| {
            keys.iter()
                .find(|(key, _)| key == k)
                .map(|(_, v)| v.as_str())
                .unwrap_or_else(|| panic!("{unit} has no {k}="))
        };
        assert_eq!(get("Type"), "notify", "{unit}");
        assert_eq!(get("NotifyAccess"), "main", "{unit}");
        assert_eq!(get("Restart"), "on-failure", "{unit}");
        assert_eq!(get("RemoveIPC"), "no", "{unit}");
        assert_eq!(get("PrivateTmp"), "no", "{unit}");
        assert_eq!(get("CPUSchedulingPolicy"), "fifo", "{unit}");
        assert_eq!(get("LimitMEMLOCK"), "infinity", "{unit}");
        assert!(get("WatchdogSec").ends_with('s'), "{unit}");
        assert!(
            get("CPUSchedulingPriority").parse::<u32>().unwrap() >= 1,
            "{unit}"
        );
        assert!(get("LimitRTPRIO").parse::<u32>().unwrap() >= 80, "{unit}");
        assert!(get("RestartPreventExitStatus").contains('4'), "{unit}");
    }

    // A staged install from the debug build; systemd's own checker must accept the result.
    let staged = scratch.path("root");
    let prefix = staged.join("usr/local");
    let etc = staged.join("etc");
    let out = std::process::Command::new(root.join("tools/systemd/install.sh"))
        .env("PREFIX", &prefix)
        .env("SYSCONFDIR", &etc)
        .env("PROFILE", bin("gaitd").parent().unwrap().file_name().unwrap())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["gaitd", "gaitd-sim", "gaitd-profile", "gaitd-readiness"] {
        assert!(prefix.join("bin").join(f).exists(), "{f} not installed");
    }
    assert!(etc.join("gaitd/gaitd.toml").exists());
    let units = etc.join("systemd/system");
    let daemon_unit = std::fs::read_to_string(units.join("gaitd.service")).unwrap();
    assert!(
        daemon_unit.contains(&format!(
            "ExecStart={}/bin/gaitd --config {}/gaitd/gaitd.toml",
            prefix.display(),
            etc.display()
        )),
        "{daemon_unit}"
    );
    let Ok(analyze) = which("systemd-analyze") else {
        eprintln!("systemd-analyze not found: the units were checked by key only");
        return;
    };
    let out = std::process::Command::new(analyze)
        .arg("verify")
        .arg(units.join("gaitd.service"))
        .arg(units.join("gaitd-sim.service"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Only what concerns our units: verify also reports on the host's own units.
    let ours: Vec<&str> = stderr.lines().filter(|l| l.contains("gaitd")).collect();
    assert!(
        out.status.success() && ours.is_empty(),
        "systemd-analyze verify: {stderr}"
    );
}

fn which(name: &str) -> Result<PathBuf, ()> {
    std::env::var_os("PATH")
        .and_then(|p| {
            std::env::split_paths(&p)
                .map(|d| d.join(name))
                .find(|f| f.exists())
        })
        .ok_or(())
}

/// (thread name, policy, priority) of every thread of `pid`.
fn thread_policies(pid: i32) -> Vec<(String, i32, i32)> {
    let dir = format!("/proc/{pid}/task");
    std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{dir}: {e}"))
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let tid: i32 = e.file_name().to_str()?.parse().ok()?;
            let name = std::fs::read_to_string(e.path().join("comm")).ok()?;
            // SAFETY: plain queries of another thread's scheduling by its id.
            let policy = unsafe { libc::sched_getscheduler(tid) };
            let mut param = libc::sched_param { sched_priority: 0 };
            unsafe { libc::sched_getparam(tid, &mut param) };
            Some((name.trim().to_string(), policy, param.sched_priority))
        })
        .collect()
}

fn vm_locked_kb(pid: i32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmLck:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}
