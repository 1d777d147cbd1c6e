//! Helpers for end-to-end tests that start the real `gaitd-sim` and `gaitd` processes: unique
//! service prefixes per test, children that are always killed and reaped, CSV reading.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Serialises the tests that start processes: real-time runs on a 2-core machine must not
/// compete with each other (or with a lockstep run going flat out) for the CPU.
pub fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A machine stall this long can starve the daemon of 2 states, which it must answer by
/// damping (the readiness suite's `stale_state`).
const EXCUSING_STALL_NS: u64 = 5_000_000;

/// Runs a real-time check (`attempt`: the processes, then `Err` with what was wrong) up to 3
/// times. An attempt that fails while the machine itself stalled (a SCHED_FIFO 99 probe on
/// every CPU held off 5 ms or more, `gaitd-stallprobe`) runs again; a failure without such a
/// stall, or without a real-time probe to tell, fails the test at once. Dirty pages are written
/// back before each attempt: a build's writeback holds this kind of VM off for whole ticks.
pub fn realtime_attempts(what: &str, mut attempt: impl FnMut() -> Result<(), String>) {
    let mut failures = Vec::new();
    for k in 1..=3 {
        // SAFETY: sync(2) takes no arguments and cannot fail.
        unsafe { libc::sync() };
        let mut probe = gaitd_stallprobe::StallProbe::start();
        let result = attempt();
        probe.stop();
        let Err(e) = result else { return };
        let worst = probe.stalls().iter().map(|s| s.late_ns).max().unwrap_or(0);
        if !probe.realtime || worst < EXCUSING_STALL_NS {
            panic!(
                "{what}: failed with the machine's worst stall {:.1} ms (probe real-time: {}):\n{e}",
                worst as f64 * 1e-6,
                probe.realtime
            );
        }
        eprintln!(
            "{what}: attempt {k} failed while the machine stalled {:.1} ms; running it again",
            worst as f64 * 1e-6
        );
        failures.push(e);
    }
    panic!(
        "{what}: the machine stalled in each of 3 attempts:\n{}",
        failures.join("\n---\n")
    );
}

/// The directory holding the workspace's binaries (next to this test executable's deps/).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    let deps = exe.parent().expect("deps dir");
    let dir = if deps.ends_with("deps") {
        deps.parent().unwrap()
    } else {
        deps
    };
    dir.to_path_buf()
}

/// Path of a workspace binary; panics with the fix if it was not built.
pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.exists(),
        "{} is missing: build the binaries first (`make test` runs `cargo build --workspace --bins`)",
        p.display()
    );
    p
}

/// A service prefix no other test (or test run) shares.
pub fn unique_prefix(test: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("gaitd-e2e-{}-{nanos:x}-{test}", std::process::id())
}

/// A scratch directory of one test, removed when the test passes and kept (its path printed)
/// when it fails, for the logs in it.
pub struct Scratch(PathBuf);

impl Scratch {
    pub fn new(test: &str) -> Scratch {
        let dir = std::env::temp_dir().join(unique_prefix(test));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        Scratch(dir)
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.0.join(file)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept {} for inspection", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// The workspace root (for scenario files).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The path of a scenario file of `sim/scenarios/`, as a command-line argument.
pub fn scenario(name: &str) -> String {
    workspace_root()
        .join("sim/scenarios")
        .join(name)
        .display()
        .to_string()
}

/// The simulator in real time on `stand.toml` for `duration` s on `prefix`, logging to `log`
/// when given.
pub fn stand_sim(prefix: &str, duration: &str, log: Option<&Path>) -> Proc {
    let scenario_path = scenario("stand.toml");
    let log_s = log.map(|l| l.display().to_string());
    let mut args = vec![
        "--prefix",
        prefix,
        "--scenario",
        &scenario_path,
        "--duration",
        duration,
    ];
    if let Some(l) = &log_s {
        args.extend(["--log", l.as_str()]);
    }
    Proc::spawn("gaitd-sim", &args)
}

/// The simulator and the daemon in lockstep, the simulator on `scenario_file` with `sim_args`,
/// the daemon with `daemon_args` (and never `$GAITD_WEIGHTS`, so a test names its weights or
/// gets the default) for `ticks` ticks; both outputs once the simulator is stopped too.
pub fn lockstep_pair(
    test: &str,
    scenario_file: &str,
    sim_args: &[&str],
    daemon_args: &[&str],
    ticks: u64,
) -> (Output, Output) {
    let prefix = unique_prefix(test);
    let scenario_path = scenario(scenario_file);
    let mut sargs = vec!["--lockstep", "--prefix", &prefix, "--scenario", &scenario_path];
    sargs.extend_from_slice(sim_args);
    let sim = Proc::spawn("gaitd-sim", &sargs);
    let ticks = ticks.to_string();
    let mut args = vec!["--lockstep", "--prefix", &prefix, "--max-ticks", &ticks];
    args.extend_from_slice(daemon_args);
    let daemon =
        Proc::spawn_env_without("gaitd", &args, &[], &["GAITD_WEIGHTS"]).wait(Duration::from_secs(300));
    sim.signal(libc::SIGTERM);
    let s = sim.wait(Duration::from_secs(20));
    (daemon, s)
}

/// The daemon in `policy` mode with `weights` (None: no `--weights` and no `$GAITD_WEIGHTS`,
/// so its default) beside the lockstep simulator on `walk_push.toml`, for `ticks` ticks;
/// returns the daemon's output once the simulator is stopped too.
pub fn policy_walk(test: &str, weights: Option<&str>, ticks: u64) -> Output {
    let mut args = vec!["--mode", "policy"];
    if let Some(w) = weights {
        args.extend(["--weights", w]);
    }
    lockstep_pair(test, "walk_push.toml", &[], &args, ticks).0
}

/// A child process that is killed and reaped when dropped, so a failing test leaves nothing
/// running (an unreaped child keeps its iceoryx2 node looking alive).
pub struct Proc {
    name: String,
    child: Option<Child>,
}

impl Proc {
    pub fn spawn(name: &str, args: &[&str]) -> Proc {
        Self::spawn_env(name, args, &[])
    }

    /// Like [`Proc::spawn`], with extra environment variables.
    pub fn spawn_env(name: &str, args: &[&str], env: &[(&str, &str)]) -> Proc {
        Self::spawn_env_without(name, args, env, &[])
    }

    /// As `spawn_env`, with the variables `unset` removed from the child's environment.
    pub fn spawn_env_without(name: &str, args: &[&str], env: &[(&str, &str)], unset: &[&str]) -> Proc {
        let mut cmd = Command::new(bin(name));
        for v in unset {
            cmd.env_remove(v);
        }
        let child = cmd
            .args(args)
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Proc {
            name: name.to_string(),
            child: Some(child),
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().map(|c| c.id() as i32).unwrap_or(0)
    }

    /// Sends a signal (SIGTERM, SIGINT, SIGKILL…).
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// Waits up to `timeout`; returns the exit status and the captured stdout and stderr.
    pub fn wait(mut self, timeout: Duration) -> Output {
        let mut child = self.child.take().unwrap();
        let start = Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().expect("try_wait") {
                break Some(s);
            }
            if start.elapsed() > timeout {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut stdout = String::new();
        let mut stderr = String::new();
        if let Some(mut o) = child.stdout.take() {
            let _ = o.read_to_string(&mut stdout);
        }
        if let Some(mut e) = child.stderr.take() {
            let _ = e.read_to_string(&mut stderr);
        }
        Output {
            name: self.name.clone(),
            status,
            stdout,
            stderr,
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[derive(Debug)]
pub struct Output {
    pub name: String,
    /// None when it had to be killed after the timeout.
    pub status: Option<ExitStatus>,
    pub stdout: String,
    pub stderr: String,
}

impl Output {
    /// The number after `key` in a daemon's summary (e.g. "allocations in loop").
    pub fn summary_value(&self, key: &str) -> f64 {
        let line = self
            .stdout
            .lines()
            .find(|l| l.contains(key))
            .unwrap_or_else(|| panic!("no '{key}' in the summary:\n{}", self.stdout));
        let rest = &line[line.find(key).unwrap() + key.len()..];
        rest.split_whitespace()
            .next()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("bad '{key}' line: {line}"))
    }

    /// Panics with everything the process printed unless it exited 0.
    pub fn assert_success(&self) -> &Self {
        assert!(
            self.status.is_some_and(|s| s.success()),
            "{} ended with {:?}\n--- stdout\n{}\n--- stderr\n{}",
            self.name,
            self.status,
            self.stdout,
            self.stderr
        );
        self
    }
}

/// A parsed CSV episode log: header and numeric rows.
pub struct Csv {
    pub header: Vec<String>,
    pub rows: Vec<Vec<f64>>,
}

impl Csv {
    pub fn read(path: &Path) -> Csv {
        let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut lines = text.lines();
        let header: Vec<String> = lines
            .next()
            .expect("header")
            .split(',')
            .map(str::to_string)
            .collect();
        let rows = lines
            .map(|l| {
                l.split(',')
                    .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect();
        Csv { header, rows }
    }

    pub fn column(&self, name: &str) -> Vec<f64> {
        let i = self
            .header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column {name} in {:?}", self.header));
        self.rows.iter().map(|r| r[i]).collect()
    }

    /// Asserts the trunk within `tol` of the daemon's stand height (0.28 m) over the last
    /// `last_s` s of the log; `context` (the processes' summaries) goes into the failure.
    pub fn assert_stands(&self, last_s: f64, tol: f64, context: &str) {
        if let Err(e) = self.stands(last_s, tol) {
            panic!("{e}\n{context}");
        }
    }

    /// As [`Csv::assert_stands`], the failure as an `Err` (for [`realtime_attempts`]).
    pub fn stands(&self, last_s: f64, tol: f64) -> Result<(), String> {
        const STAND_HEIGHT: f64 = 0.28;
        let (z, t) = (self.column("truth_base_pos_z"), self.column("sim_time_s"));
        let end = *t.last().expect("an empty episode log");
        let window: Vec<f64> = z
            .iter()
            .zip(&t)
            .filter(|(_, t)| **t >= end - last_s)
            .map(|(z, _)| *z)
            .collect();
        if window.len() <= 100 {
            return Err(format!("too few rows in the window: {}", window.len()));
        }
        match window.iter().find(|z| (*z - STAND_HEIGHT).abs() > tol) {
            Some(z) => Err(format!("trunk height {z} outside {STAND_HEIGHT} ± {tol}")),
            None => Ok(()),
        }
    }
}

/// A minimal MJCF with the standard Go1 names (and an actuator the simulator must ignore),
/// written by the tests themselves so `--model` is exercised on a file that is not ours.
pub fn minimal_go1_mjcf() -> String {
    let mut legs = String::new();
    for (name, x, y) in [
        ("FR", 0.1881, -0.04675),
        ("FL", 0.1881, 0.04675),
        ("RR", -0.1881, -0.04675),
        ("RL", -0.1881, 0.04675),
    ] {
        let ty = if y < 0.0 { -0.08 } else { 0.08 };
        legs += &format!(
            r#"
      <body name="{name}_hip" pos="{x} {y} 0">
        <inertial pos="0 0 0" mass="0.68" diaginertia="0.0005 0.0005 0.0005"/>
        <joint name="{name}_hip_joint" axis="1 0 0" range="-0.863 0.863" damping="1"/>
        <body name="{name}_thigh" pos="0 {ty} 0">
          <inertial pos="0 0 -0.03" mass="1.0" diaginertia="0.005 0.005 0.001"/>
          <joint name="{name}_thigh_joint" axis="0 1 0" range="-0.686 4.501" damping="1"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.015"/>
          <body name="{name}_calf" pos="0 0 -0.213">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.0001"/>
            <joint name="{name}_calf_joint" axis="0 1 0" range="-2.818 -0.888" damping="1"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.19" size="0.01"/>
            <geom name="{name}" type="sphere" size="0.02" pos="0 0 -0.213"/>
          </body>
        </body>
      </body>"#
        );
    }
    format!(
        r#"<mujoco model="minimal-go1">
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="trunk" pos="0 0 0.3">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="5.2" diaginertia="0.017 0.063 0.072"/>
      <geom type="box" size="0.188 0.047 0.057"/>{legs}
    </body>
  </worldbody>
  <actuator>
    <position name="should_be_ignored" joint="FR_calf_joint" kp="500"/>
  </actuator>
</mujoco>
"#
    )
}
