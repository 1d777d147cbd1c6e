//! The run: set-up (binaries, weights, the suite's ports, simulator, daemon), the checks in
//! order, teardown, the report. The suite is the operator: the simulator runs with
//! `--no-operator` and every OperatorCmd comes from here.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use gaitd_ipc::{Ipc, Publisher};
use gaitd_schema::{controller_state as cs, operator_mode, LowState, Message, OperatorCmd, Telemetry};

use crate::cli::{parse_cpus, selection, Check, Cli};
use crate::flood::Flood;
use crate::observer::{Observer, Shared};
use crate::procs::{describe, tail, Managed, Spec};
use crate::report::{CheckResult, Machine, Report, Verdict, FORMAT, FORMAT_VERSION};
use gaitd_stallprobe::StallProbe;

/// From a new daemon's first state to STANDING (its rise takes 1.5 s by default).
pub const STAND_BOUND: Duration = Duration::from_secs(5);
/// A process start-up: MuJoCo model load, weights load and validation.
pub const STARTUP_BOUND: Duration = Duration::from_secs(60);
/// Simulated seconds the simulator runs for: longer than any suite run.
const SIM_DURATION_S: &str = "1000000";

/// The run was interrupted (SIGINT/SIGTERM to the suite).
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// Resolved settings.
#[derive(Debug, Clone)]
pub struct Settings {
    pub bin_dir: PathBuf,
    pub out_dir: PathBuf,
    pub logs_dir: PathBuf,
    pub prefix: String,
    pub mode: String,
    pub weights: Option<PathBuf>,
    pub daemon_args: Vec<String>,
    pub sim_args: Vec<String>,
    pub sustain_secs: f64,
    pub rate_hz: f64,
    pub allow_missed: u64,
    pub excuse_stalls: bool,
    pub weights_kp: f32,
    pub weights_hidden: Vec<usize>,
    pub daemon_cpus: Option<Vec<usize>>,
    pub sim_cpus: Option<Vec<usize>>,
    pub rt_priority: Option<i32>,
    pub selected: [bool; 10],
}

impl Settings {
    pub fn from_cli(cli: &Cli) -> Result<Settings> {
        let bin_dir = match &cli.bin_dir {
            Some(d) => d.clone(),
            None => std::env::current_exe()
                .context("locating this executable")?
                .parent()
                .context("this executable's directory")?
                .to_path_buf(),
        };
        let prefix = cli.prefix.clone().unwrap_or_else(|| {
            format!(
                "gaitd-readiness-{}-{:x}",
                std::process::id(),
                gaitd_rt::monotonic_ns() & 0xffff_ffff
            )
        });
        Ok(Settings {
            bin_dir,
            logs_dir: cli.out.join("logs"),
            out_dir: cli.out.clone(),
            prefix,
            mode: cli.mode.clone(),
            weights: cli.weights.clone(),
            daemon_args: cli.daemon_args.clone(),
            sim_args: cli.sim_args.clone(),
            sustain_secs: cli.sustain_secs,
            rate_hz: cli.rate_hz,
            allow_missed: cli.allow_missed,
            excuse_stalls: cli.excuse_stalls,
            weights_kp: cli.weights_kp,
            weights_hidden: cli.weights_hidden.clone(),
            daemon_cpus: cli.daemon_cpu.as_deref().map(parse_cpus).transpose()?,
            sim_cpus: cli.sim_cpu.as_deref().map(parse_cpus).transpose()?,
            rt_priority: cli.rt_priority,
            selected: selection(&cli.only, &cli.skip)?,
        })
    }

    pub fn learned(&self) -> bool {
        self.mode != "stand"
    }

    /// Modes that drive the robot with the learned controller on WALK.
    pub fn walks(&self) -> bool {
        self.mode == "mppi" || self.mode == "policy"
    }

    pub fn selected(&self, c: Check) -> bool {
        self.selected[c.index()]
    }

    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }
}

/// The suite's own publishers (main thread).
pub struct Ports {
    _ipc: Ipc,
    pub operator: Publisher<OperatorCmd>,
    /// Second publishers for hostile messages; dropped after that check so a restarted
    /// daemon does not receive their last sample as history.
    pub hostile_state: Option<Publisher<LowState>>,
    pub hostile_operator: Option<Publisher<OperatorCmd>>,
}

/// How a daemon ended.
#[derive(Debug, Clone)]
pub struct DaemonExit {
    pub status: String,
    pub code: Option<i32>,
    pub stdout: String,
    pub stderr: String,
}

pub struct Suite {
    pub cfg: Settings,
    pub probe: StallProbe,
    pub obs: Observer,
    pub ports: Ports,
    pub flood: Option<Flood>,
    pub sim: Option<Managed>,
    pub daemon: Option<Managed>,
    sim_runs: u32,
    daemon_runs: u32,
    /// Telemetry session of the running daemon.
    pub daemon_session: Option<u64>,
    known_daemon_sessions: Vec<u64>,
    /// The first daemon's summary (printed at its exit), for zero_allocations.
    pub first_daemon_exit: Option<DaemonExit>,
    pub results: Vec<Option<CheckResult>>,
    interrupted: Arc<AtomicBool>,
    pub notes: Vec<String>,
}

impl Suite {
    pub fn interrupted(&self) -> Result<()> {
        if self.interrupted.load(Ordering::Relaxed) {
            return Err(Interrupted.into());
        }
        Ok(())
    }

    /// Sleeps, returning early with `Interrupted` on a signal.
    pub fn sleep(&self, d: Duration) -> Result<()> {
        let end = Instant::now() + d;
        loop {
            self.interrupted()?;
            let now = Instant::now();
            if now >= end {
                return Ok(());
            }
            std::thread::sleep((end - now).min(Duration::from_millis(10)));
        }
    }

    /// Polls `f` on the records every 2 ms until it gives a value or `timeout` passes.
    pub fn wait_for<T>(
        &self,
        timeout: Duration,
        mut f: impl FnMut(&Shared) -> Option<T>,
    ) -> Result<Option<T>> {
        let end = Instant::now() + timeout;
        loop {
            self.interrupted()?;
            if let Some(v) = self.obs.with(&mut f) {
                return Ok(Some(v));
            }
            if let Some(e) = self.obs.with(|s| s.error.clone()) {
                bail!("the observer stopped: {e}");
            }
            if Instant::now() >= end {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    pub fn session(&self) -> Result<u64> {
        self.daemon_session.ok_or_else(|| anyhow!("no daemon is running"))
    }

    pub fn last_telemetry(&self) -> Option<Telemetry> {
        let s = self.daemon_session?;
        self.obs.with(|sh| sh.last_telemetry(s).copied())
    }

    /// Telemetry of the running daemon stamped in [from, to].
    pub fn telemetry_between(&self, from_ns: u64, to_ns: u64) -> Vec<Telemetry> {
        match self.daemon_session {
            Some(s) => self.obs.with(|sh| sh.telemetry_between(s, from_ns, to_ns)),
            None => Vec::new(),
        }
    }

    /// Publishes an operator command (stamped); returns it as sent.
    pub fn operator(&mut self, mode: u32, vx: f32) -> Result<OperatorCmd> {
        let mut m = OperatorCmd::empty(0);
        m.mode = mode;
        m.vx = vx;
        self.ports.operator.publish(&mut m)?;
        Ok(m)
    }

    fn daemon_spec(&self, prefix: &str) -> Spec {
        let mut spec =
            Spec::new(self.cfg.bin_dir.join("gaitd")).args(["--prefix", prefix, "--mode", &self.cfg.mode]);
        if self.cfg.learned() {
            if let Some(w) = &self.cfg.weights {
                spec = spec.arg("--weights").arg(w.as_os_str());
            }
        }
        spec = spec.args(&self.cfg.daemon_args);
        spec.cpus = self.cfg.daemon_cpus.clone();
        spec.fifo_priority = self.cfg.rt_priority;
        spec
    }

    /// A daemon exactly like the suite's own but on `prefix` (second instance, foreign
    /// schema), labelled for its log files.
    pub fn spawn_extra_daemon(&self, label: &str, prefix: &str) -> Result<Managed> {
        Managed::spawn(label, &self.daemon_spec(prefix), &self.cfg.logs_dir)
    }

    fn sim_spec(&self) -> Spec {
        let mut spec = Spec::new(self.cfg.bin_dir.join("gaitd-sim")).args([
            "--prefix",
            &self.cfg.prefix,
            "--no-operator",
            "--duration",
            SIM_DURATION_S,
        ]);
        spec = spec.args(&self.cfg.sim_args);
        spec.cpus = self.cfg.sim_cpus.clone();
        spec.fifo_priority = self.cfg.rt_priority.map(|p| p - 1);
        spec
    }

    pub fn command_lines(&self) -> (String, String) {
        (
            self.daemon_spec(&self.cfg.prefix).display(),
            self.sim_spec().display(),
        )
    }

    /// Starts a simulator and waits for its first state (a new state session).
    pub fn start_sim(&mut self) -> Result<Duration> {
        self.sim_runs += 1;
        let before = self.obs.with(|s| s.states.sessions.len());
        let label = format!("gaitd-sim-{}", self.sim_runs);
        let mut sim = Managed::spawn(&label, &self.sim_spec(), &self.cfg.logs_dir)?;
        let end = Instant::now() + STARTUP_BOUND;
        loop {
            self.interrupted()?;
            if self.obs.with(|s| s.states.sessions.len()) > before {
                let took = sim.spawned.elapsed();
                self.sim = Some(sim);
                return Ok(took);
            }
            if let Some(st) = sim.poll() {
                bail!(
                    "{label} ended ({}) before publishing a state: {}",
                    describe(Some(st)),
                    tail(&sim.stderr_text(), 3)
                );
            }
            if Instant::now() > end {
                bail!("{label} published no state within {} s", STARTUP_BOUND.as_secs());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Starts a daemon and waits for its first telemetry (its session).
    pub fn start_daemon(&mut self) -> Result<Duration> {
        self.daemon_runs += 1;
        let label = format!("gaitd-{}", self.daemon_runs);
        let mut d = Managed::spawn(&label, &self.daemon_spec(&self.cfg.prefix), &self.cfg.logs_dir)?;
        let spawned_ns = d.spawned_ns;
        let end = Instant::now() + STARTUP_BOUND;
        loop {
            self.interrupted()?;
            let known = &self.known_daemon_sessions;
            let new = self.obs.with(|s| {
                s.telemetry
                    .iter()
                    .rev()
                    .take_while(|t| t.header.stamp_ns >= spawned_ns)
                    .find(|t| !known.contains(&t.header.session))
                    .map(|t| t.header.session)
            });
            if let Some(session) = new {
                self.known_daemon_sessions.push(session);
                self.daemon_session = Some(session);
                let took = d.spawned.elapsed();
                self.daemon = Some(d);
                return Ok(took);
            }
            if let Some(st) = d.poll() {
                bail!(
                    "{label} ended ({}) before its first tick: {}",
                    describe(Some(st)),
                    tail(&d.stderr_text(), 3)
                );
            }
            if Instant::now() > end {
                bail!(
                    "{label} published no telemetry within {} s",
                    STARTUP_BOUND.as_secs()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Waits for the running daemon to report STANDING in telemetry stamped after `after_ns`.
    pub fn wait_standing(&self, after_ns: u64, timeout: Duration) -> Result<Option<Telemetry>> {
        let session = self.session()?;
        self.wait_for(timeout, |sh| {
            sh.last_telemetry(session)
                .filter(|t| t.header.stamp_ns >= after_ns && t.controller_state == cs::STANDING)
                .copied()
        })
    }

    pub fn daemon_running(&mut self) -> bool {
        self.daemon.as_mut().is_some_and(|d| d.running())
    }

    pub fn sim_running(&mut self) -> bool {
        self.sim.as_mut().is_some_and(|d| d.running())
    }

    /// SIGTERM, wait up to 10 s (then SIGKILL); what it printed.
    pub fn stop_daemon(&mut self) -> Option<DaemonExit> {
        let mut d = self.daemon.take()?;
        d.signal(libc::SIGTERM);
        // SIGCONT in case a check left it stopped.
        d.signal(libc::SIGCONT);
        let status = d.wait_timeout(Duration::from_secs(10)).or_else(|| d.kill());
        self.daemon_session = None;
        let exit = DaemonExit {
            status: describe(status),
            code: status.and_then(|s| s.code()),
            stdout: d.stdout_text(),
            stderr: d.stderr_text(),
        };
        if self.first_daemon_exit.is_none() {
            self.first_daemon_exit = Some(exit.clone());
        }
        Some(exit)
    }

    pub fn stop_sim(&mut self) {
        if let Some(mut s) = self.sim.take() {
            s.signal(libc::SIGCONT);
            s.signal(libc::SIGTERM);
            let status = s.wait_timeout(Duration::from_secs(10)).or_else(|| s.kill());
            // The simulator's own view of the run: late commands, its physics overruns.
            let out = s.stdout_text();
            let lines: Vec<&str> = out
                .lines()
                .map(str::trim)
                .filter(|l| {
                    l.starts_with("commands") || l.starts_with("late commands") || l.starts_with("fallen")
                })
                .collect();
            self.notes.push(format!(
                "{} ({}): {}",
                s.label(),
                describe(status),
                lines.join("; ")
            ));
        }
    }

    /// Simulator and daemon running, STAND requested, daemon STANDING (restarting whatever is
    /// missing, and a daemon latched in ESTOP).
    pub fn ensure_ready(&mut self) -> Result<()> {
        if !self.sim_running() {
            self.notes
                .push(format!("simulator (re)started before run {}", self.sim_runs + 1));
            self.stop_sim();
            self.start_sim()?;
        }
        let estop = self
            .last_telemetry()
            .is_some_and(|t| t.controller_state == cs::ESTOP);
        if !self.daemon_running() || estop {
            self.notes.push(format!(
                "daemon (re)started before run {} ({})",
                self.daemon_runs + 1,
                if estop { "latched in ESTOP" } else { "not running" }
            ));
            self.stop_daemon();
            self.start_daemon()?;
        }
        self.operator(operator_mode::STAND, 0.0)?;
        let now = gaitd_rt::monotonic_ns();
        if self
            .last_telemetry()
            .is_some_and(|t| t.controller_state == cs::STANDING)
        {
            return Ok(());
        }
        match self.wait_standing(now, Duration::from_secs(30))? {
            Some(_) => Ok(()),
            None => {
                let st = self.last_telemetry().map_or("no telemetry", |t| {
                    crate::analysis::state_name(t.controller_state)
                });
                bail!("the daemon did not reach STANDING within 30 s (it is {st})")
            }
        }
    }
}

/// Writes random weights (gaitd-weights' generator, seed 1, hidden sizes `hidden`) with servo
/// gain `kp` into the report directory.
fn random_weights(out: &Path, kp: f32, hidden: &[usize]) -> Result<PathBuf> {
    let dir = out.join("weights-random");
    if dir.join("manifest.toml").exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing old {}", dir.display()))?;
    }
    let mut d = gaitd_weights::random(1, hidden).context("random weights")?;
    d.manifest.control.kp = kp;
    gaitd_weights::write(&dir, &d.manifest, &d.networks())
        .with_context(|| format!("writing random weights to {}", dir.display()))?;
    Ok(dir)
}

fn setup(cfg: Settings, interrupted: Arc<AtomicBool>) -> Result<Suite> {
    for b in ["gaitd", "gaitd-sim"] {
        let p = cfg.bin_dir.join(b);
        if !p.is_file() {
            bail!(
                "{} is missing: build the binaries (`cargo build --release -p gaitd -p gaitd-sim`) or pass --bin-dir",
                p.display()
            );
        }
    }
    std::fs::create_dir_all(&cfg.logs_dir).with_context(|| format!("creating {}", cfg.logs_dir.display()))?;
    let mut cfg = cfg;
    if cfg.learned() && cfg.weights.is_none() {
        cfg.weights = Some(random_weights(&cfg.out_dir, cfg.weights_kp, &cfg.weights_hidden)?);
    }
    let probe = StallProbe::start();
    // Every port of the suite exists before the simulator and the daemon start: the daemon's
    // loop allocates when a peer port appears, and its allocation count must stay 0.
    let obs = Observer::start(&cfg.prefix, cfg.rt_priority.map(|p| p - 2))?;
    let ipc = Ipc::new(&cfg.prefix, "gaitd-readiness")?;
    let ports = Ports {
        operator: ipc.publisher(gaitd_ipc::new_session_id())?,
        hostile_state: Some(ipc.publisher(gaitd_ipc::new_session_id())?),
        hostile_operator: Some(ipc.publisher(gaitd_ipc::new_session_id())?),
        _ipc: ipc,
    };
    let flood = if cfg.selected(Check::HostileMessages) {
        Some(Flood::start(&cfg.prefix)?)
    } else {
        None
    };
    let mut suite = Suite {
        cfg,
        probe,
        obs,
        ports,
        flood,
        sim: None,
        daemon: None,
        sim_runs: 0,
        daemon_runs: 0,
        daemon_session: None,
        known_daemon_sessions: Vec::new(),
        first_daemon_exit: None,
        results: vec![None; 10],
        interrupted,
        notes: Vec::new(),
    };
    suite.operator(operator_mode::STAND, 0.0)?;
    let sim_took = suite.start_sim()?;
    let daemon_took = suite.start_daemon()?;
    let after = gaitd_rt::monotonic_ns();
    if suite.wait_standing(0, Duration::from_secs(30))?.is_none() {
        bail!("the daemon did not reach STANDING within 30 s of its start");
    }
    suite.notes.push(format!(
        "start-up: simulator first state after {:.2} s, daemon first tick after {:.2} s, STANDING {:.2} s later",
        sim_took.as_secs_f64(),
        daemon_took.as_secs_f64(),
        (gaitd_rt::monotonic_ns() - after) as f64 * 1e-9
    ));
    Ok(suite)
}

/// Runs one check, catching its errors as a failure (interruption propagates).
fn run_check(s: &mut Suite, check: Check, f: impl FnOnce(&mut Suite) -> Result<CheckResult>) -> Result<()> {
    if !s.cfg.selected(check) {
        return Ok(());
    }
    eprintln!("gaitd-readiness: {} {} ...", check.number(), check.name());
    let start = Instant::now();
    let mut r = match f(s) {
        Ok(r) => r,
        Err(e) if e.is::<Interrupted>() => return Err(e),
        Err(e) => CheckResult::with_verdict(check, Verdict::Fail, &format!("{e:#}")),
    };
    r.duration_s = start.elapsed().as_secs_f64();
    eprintln!(
        "gaitd-readiness: {} {}: {} ({})",
        check.number(),
        check.name(),
        r.verdict.word(),
        r.measured
    );
    s.results[check.index()] = Some(r);
    Ok(())
}

fn run_checks(s: &mut Suite) -> Result<()> {
    use crate::checks::*;
    run_check(s, Check::SchemaHandshake, handshake::run)?;
    run_check(s, Check::SecondDaemonRefused, second_daemon::run)?;
    if [Check::SustainedRate, Check::ZeroAllocations, Check::Limits]
        .iter()
        .any(|c| s.cfg.selected(*c))
    {
        let start = Instant::now();
        let (rate, alloc) = match sustained::run(s) {
            Ok(r) => r,
            Err(e) if e.is::<Interrupted>() => return Err(e),
            Err(e) => {
                let d = format!("{e:#}");
                (
                    CheckResult::with_verdict(Check::SustainedRate, Verdict::Fail, &d),
                    CheckResult::with_verdict(Check::ZeroAllocations, Verdict::Fail, &d),
                )
            }
        };
        for mut r in [rate, alloc] {
            let c = Check::from_name(r.name).unwrap_or(Check::SustainedRate);
            if s.cfg.selected(c) {
                r.duration_s = start.elapsed().as_secs_f64();
                eprintln!(
                    "gaitd-readiness: {} {}: {} ({})",
                    r.number,
                    r.name,
                    r.verdict.word(),
                    r.measured
                );
                s.results[c.index()] = Some(r);
            }
        }
    }
    run_check(s, Check::HostileMessages, hostile::run)?;
    // The hostile publishers go now: a restarted daemon must not get their last sample.
    s.ports.hostile_state = None;
    s.ports.hostile_operator = None;
    s.flood = None;
    run_check(s, Check::StaleState, stale::run)?;
    run_check(s, Check::EstopLatency, estop::run)?;
    run_check(s, Check::DaemonRestart, restart::daemon)?;
    run_check(s, Check::SimRestart, restart::sim)?;
    Ok(())
}

/// The whole run; returns the report (also written to `--out`).
pub fn run(cli: &Cli, command_line: Vec<String>) -> Report {
    let started = Instant::now();
    let mut report = empty_report(command_line);
    let interrupted = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        let _ = signal_hook::flag::register(sig, Arc::clone(&interrupted));
    }
    let cfg = match Settings::from_cli(cli) {
        Ok(c) => c,
        Err(e) => {
            report.aborted = Some(format!("{e:#}"));
            report.finish();
            return report;
        }
    };
    let selected = cfg.selected;
    report.settings = settings_rows(&cfg);
    let mut results: Vec<Option<CheckResult>> = vec![None; 10];
    match setup(cfg, Arc::clone(&interrupted)) {
        Err(e) => {
            let msg = if e.is::<Interrupted>() {
                "interrupted during set-up".to_string()
            } else {
                format!("set-up failed: {e:#}")
            };
            report.aborted = Some(msg);
        }
        Ok(s) => results = run_and_tear_down(s, &mut report),
    }
    for c in Check::ALL {
        let r = results[c.index()].take().unwrap_or_else(|| {
            if selected[c.index()] {
                CheckResult::with_verdict(c, Verdict::NotRun, "the run stopped before this check")
            } else {
                CheckResult::with_verdict(c, Verdict::Skipped, "not selected")
            }
        });
        report.checks.push(r);
    }
    report.duration_s = started.elapsed().as_secs_f64();
    report.finish();
    report
}

/// The report before anything ran: exit code 2 until the checks decide otherwise.
fn empty_report(command_line: Vec<String>) -> Report {
    let started_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    Report {
        format: FORMAT,
        format_version: FORMAT_VERSION,
        passed: false,
        exit_code: 2,
        checks_passed: 0,
        checks_failed: 0,
        checks_skipped: 0,
        aborted: None,
        command_line,
        settings: Vec::new(),
        machine: Machine::probe(),
        started_unix_s,
        duration_s: 0.0,
        checks: Vec::new(),
    }
}

/// The report's settings rows known before set-up.
fn settings_rows(cfg: &Settings) -> Vec<(String, String)> {
    vec![
        ("mode".into(), cfg.mode.clone()),
        ("prefix".into(), cfg.prefix.clone()),
        ("sustained window".into(), format!("{} s", cfg.sustain_secs)),
        ("nominal rate".into(), format!("{} Hz", cfg.rate_hz)),
        ("missed deadlines allowed".into(), cfg.allow_missed.to_string()),
        (
            "weights".into(),
            match &cfg.weights {
                Some(w) => w.display().to_string(),
                None if cfg.learned() => {
                    format!(
                        "random (seed 1, hidden {:?}{}), servo kp {}",
                        cfg.weights_hidden,
                        if cfg.weights_hidden == gaitd_weights::PAPER_HIDDEN {
                            ", the paper's"
                        } else {
                            ""
                        },
                        cfg.weights_kp
                    )
                }
                None => "none".into(),
            },
        ),
        (
            "misses during machine stalls".into(),
            if cfg.excuse_stalls {
                "not counted (--excuse-stalls)"
            } else {
                "counted"
            }
            .into(),
        ),
    ]
}

/// With the suite set up: the checks, then the teardown (the daemon first: it damps; then
/// the simulator; then the observer, which judges the commands still pending), the
/// recordings and the verdicts decided after teardown. Returns the results by check index.
fn run_and_tear_down(mut s: Suite, report: &mut Report) -> Vec<Option<CheckResult>> {
    let (d, m) = s.command_lines();
    report.settings.push(("daemon command".into(), d));
    report.settings.push(("simulator command".into(), m));
    if let Some(f) = &s.flood {
        report
            .settings
            .push(("flood thread nice".into(), f.nice.to_string()));
    }
    if let Err(e) = run_checks(&mut s) {
        report.aborted = Some(if e.is::<Interrupted>() {
            "interrupted".into()
        } else {
            format!("{e:#}")
        });
    }
    // Teardown: the daemon first (it damps), then the simulator, then the observer,
    // which judges the commands still pending.
    let exit = s.stop_daemon();
    s.stop_sim();
    s.obs.stop();
    s.probe.stop();
    report.settings.push((
        "machine stall probe".into(),
        crate::checks::probe_summary(&s, 0, u64::MAX),
    ));
    if let Err(e) = s.obs.with(|sh| sh.write_csv(&s.cfg.logs_dir)) {
        s.notes.push(format!("recordings not written: {e}"));
    }
    if report.aborted.is_none() {
        crate::checks::finish(&mut s, exit.as_ref());
    }
    report
        .settings
        .extend(s.notes.iter().map(|n| ("note".to_string(), n.clone())));
    std::mem::take(&mut s.results)
}
