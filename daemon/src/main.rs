//! `gaitd`: the control daemon.
//!
//! Exit codes: 0 clean stop (signal or run limit), 1 runtime failure, 2 bad command line,
//! config or weights, 3 IPC set-up failure (including a schema mismatch with a peer),
//! 4 another gaitd already runs on this service prefix, 5 real-time set-up required by the
//! config but not permitted.
//!
//! Under systemd (`Type=notify`) it sends READY once the weights are loaded, the services are
//! open and the first valid state is in; a STATUS line every second; WATCHDOG pings from the
//! supervisor thread while the loop's heartbeat advances; STOPPING when shutdown starts.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use gaitd::config::{Clocking, Config, Mode};
use gaitd::control_loop::{status_slot, ControlLoop, RunLimits};
use gaitd::learned::Learned;
use gaitd_service::heartbeat::Heartbeat;
use gaitd_service::supervisor::Liveness;
use gaitd_service::{Supervisor, SupervisorOptions, Systemd};

// Counts heap operations inside the control loop (reported in the summary and telemetry).
#[global_allocator]
static ALLOC: gaitd::alloc_count::CountingAlloc = gaitd::alloc_count::CountingAlloc;

#[derive(Parser, Debug)]
#[command(
    name = "gaitd",
    version,
    about = "Real-time Go1 control daemon",
    after_help = "Exit codes: 0 clean stop (signal or run limit), 1 runtime failure, 2 bad command line, \
                  config or weights, 3 shared-memory set-up failure (a schema mismatch with a peer included), \
                  4 another gaitd already runs on this service prefix, 5 real-time set-up required \
                  ([realtime] required = true) but not permitted.\n\n\
                  Under systemd (Type=notify): READY after the weights, the services and the first \
                  state; STATUS every second; WATCHDOG while the loop's heartbeat advances; STOPPING \
                  on shutdown."
)]
struct Cli {
    /// Config file (TOML); defaults apply to every missing field.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Tick once per received LowState instead of on the wall-clock timer.
    #[arg(long)]
    lockstep: bool,
    /// iceoryx2 service-name prefix (default: $GAITD_SERVICE_PREFIX or "gaitd").
    #[arg(long)]
    prefix: Option<String>,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// Stop after this many ticks.
    #[arg(long)]
    max_ticks: Option<u64>,
    /// Override the config's mode: stand, policy, mppi or shadow.
    #[arg(long, value_parser = ["stand", "policy", "mppi", "shadow"])]
    mode: Option<String>,
    /// Weights directory, overriding the config's. Modes policy, mppi and shadow default to
    /// the trained weights when neither names one: $GAITD_WEIGHTS if set (and only it), else
    /// weights/trained under the current directory, else weights/trained in the workspace
    /// gaitd was built from.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Override the config's planner profile (paper or realtime).
    #[arg(long)]
    profile: Option<String>,
    /// Override the config's planner.threads (the control thread plus workers).
    #[arg(long)]
    planner_threads: Option<usize>,
    /// Time the planner's budget ladder with these weights on this machine (after the
    /// config's real-time set-up: priority, CPU), print every rung and the chosen budget, and
    /// exit. Opens no service.
    #[arg(long)]
    calibrate: bool,
}

/// Forces the planner's kernel (auto, scalar, glam, avx2, avx512) where the config does not
/// name one: `GAITD_PLANNER_KERNEL=glam` stands in for a slower robot computer.
const KERNEL_ENV: &str = "GAITD_PLANNER_KERNEL";

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    // The planner's worker threads count their heap operations with the loop's.
    gaitd_planner::on_worker_start(|| gaitd::alloc_count::arm(true));
    let mut cfg = match &cli.config {
        Some(p) => match Config::from_file(p) {
            Ok(c) => c,
            Err(e) => {
                tracing::error!("{e}");
                return ExitCode::from(2);
            }
        },
        None => Config::default(),
    };
    if cli.lockstep {
        cfg.clocking = Clocking::Lockstep;
    }
    if let Some(m) = &cli.mode {
        cfg.mode = match m.as_str() {
            "policy" => Mode::Policy,
            "mppi" => Mode::Mppi,
            "shadow" => Mode::Shadow,
            _ => Mode::Stand,
        };
    }
    if let Some(w) = &cli.weights {
        cfg.weights = Some(w.clone());
    }
    if let Some(p) = &cli.profile {
        cfg.planner.profile = Some(p.clone());
    }
    if let Some(t) = cli.planner_threads {
        cfg.planner.threads = Some(t);
    }
    if cfg.planner.kernel.is_none() {
        if let Some(k) = std::env::var(KERNEL_ENV).ok().filter(|k| !k.is_empty()) {
            cfg.planner.kernel = Some(k);
        }
    }
    if cli.calibrate && !matches!(cfg.mode, Mode::Mppi | Mode::Shadow) {
        // The ladder is the same whatever drives the robot: time it as mppi would plan.
        cfg.mode = Mode::Mppi;
    }
    if let Err(e) = cfg.validate() {
        tracing::error!("{e}");
        return ExitCode::from(2);
    }
    let env_weights = std::env::var_os(gaitd::config::WEIGHTS_ENV);
    match cfg.resolve_default_weights(env_weights.as_deref()) {
        Ok(true) => {
            let dir = cfg.weights.as_deref().unwrap_or(std::path::Path::new("?"));
            tracing::info!(
                "weights: {} (the default: no --weights or weights = \"DIR\")",
                dir.display()
            );
        }
        Ok(false) => {}
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(2);
        }
    }
    let learned = match (&cfg.weights, cfg.mode.needs_weights()) {
        (Some(dir), true) => {
            let loaded = gaitd_weights::load(dir)
                .map_err(|e| format!("cannot use weights {}: {e}", dir.display()))
                .and_then(|d| Learned::new(&cfg, &d).map_err(|e| format!("weights {}: {e}", dir.display())));
            match loaded {
                Ok(l) => Some(l),
                Err(e) => {
                    tracing::error!("{e}");
                    return ExitCode::from(2);
                }
            }
        }
        _ => None,
    };
    if cli.calibrate {
        return calibrate_and_print(&cfg, learned);
    }
    if let Some(d) = cli.duration {
        if !(d.is_finite() && d > 0.0) {
            tracing::error!("--duration must be a positive number of seconds, got {d}");
            return ExitCode::from(2);
        }
    }
    let limits = RunLimits {
        max_ticks: cli.max_ticks,
        max_duration: cli.duration.map(Duration::from_secs_f64),
    };

    let shutdown = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, Arc::clone(&shutdown)) {
            tracing::error!("cannot install signal handler: {e}");
            return ExitCode::from(1);
        }
    }

    let prefix = cli.prefix.unwrap_or_else(gaitd_ipc::prefix_from_env);
    // Before any port exists: a second daemon must not publish a single command.
    let _instance = match gaitd_service::instance::acquire("gaitd", &prefix) {
        Ok(l) => l,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(4);
        }
    };
    let ipc = match gaitd_ipc::Ipc::new(&prefix, "gaitd") {
        Ok(i) => i,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(3);
        }
    };
    let mut control = match ControlLoop::new(cfg.clone(), &ipc, learned) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(3);
        }
    };
    // Everything is allocated: lock memory and raise this (the loop's) thread. The supervisor
    // thread spawned next puts itself back on the normal scheduler.
    let rt = gaitd_service::realtime::apply(&cfg.realtime);
    rt.log();
    if cfg.realtime.required && !rt.all_ok() {
        let failed: Vec<&str> = rt.failures().map(|s| s.what).collect();
        tracing::error!(
            "real-time set-up is required ([realtime] required = true) but {} failed",
            failed.join(", ")
        );
        return ExitCode::from(5);
    }
    // On the control thread, at its priority and on its CPU, before the first tick (and so
    // before READY; systemd's watchdog starts with READY).
    let planner = match control.prepare_planner() {
        Ok(p) => p,
        Err(e) => {
            tracing::error!("planner: {e}");
            return ExitCode::from(2);
        }
    };
    if let Some(gaitd::learned::BudgetSource::Calibrated(c)) = control.learned().map(|l| l.budget_source()) {
        if c.verified {
            tracing::info!("planner budget: {}", c.summary());
        } else {
            tracing::warn!(
                "planner budget: {}; the deadline checks will fall back on the slow ticks (a smaller ladder, a faster kernel or fewer other processes on this CPU would help)",
                c.summary()
            );
        }
    }
    let mode = format!("{:?}", cfg.mode).to_lowercase();
    let mut status = StatusLine::new(mode, planner.clone(), cfg.rate_hz, rt.summary());
    let supervisor = match Supervisor::spawn(
        control.heartbeat(),
        Arc::clone(&shutdown),
        SupervisorOptions::from_env(),
        Systemd,
        move |hb, live| status.line(hb, live),
    ) {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("cannot start the supervisor thread: {e}");
            return ExitCode::from(1);
        }
    };
    tracing::info!(
        prefix = %prefix,
        clocking = ?cfg.clocking,
        rate_hz = cfg.rate_hz,
        stand_height_m = cfg.stand.height_m,
        mode = ?cfg.mode,
        planner = planner.as_deref().unwrap_or("none"),
        realtime = %rt.summary(),
        "gaitd running"
    );
    let result = control.run(&shutdown, limits);
    supervisor.stop();
    print!("{}", control.stats().summary());
    match result {
        Ok(()) => {
            tracing::info!("stopped; damping sent");
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("loop failed: {e}");
            ExitCode::from(1)
        }
    }
}

/// `gaitd --calibrate`: the real-time set-up of the config, the calibration, the ladder.
fn calibrate_and_print(cfg: &Config, learned: Option<Learned>) -> ExitCode {
    // The config check made --calibrate's planning mode require weights.
    let Some(mut l) = learned else {
        tracing::error!("--calibrate needs a weights directory (--weights DIR)");
        return ExitCode::from(2);
    };
    let rt = gaitd_service::realtime::apply(&cfg.realtime);
    rt.log();
    if cfg.realtime.required && !rt.all_ok() {
        tracing::error!("real-time set-up is required ([realtime] required = true) but failed");
        return ExitCode::from(5);
    }
    if let Err(e) = l.calibrate(cfg.period_ns(), cfg.planner.calibration_share()) {
        tracing::error!("calibration: {e}");
        return ExitCode::from(2);
    }
    if let gaitd::learned::BudgetSource::Calibrated(c) = l.budget_source() {
        println!(
            "{} at {} Hz ({:.0} % of the {:.3} ms period); real time: {}",
            l.describe(),
            cfg.rate_hz,
            cfg.planner.calibration_share() * 100.0,
            cfg.period_ns() as f64 * 1e-6,
            rt.summary()
        );
        print!("{}", c.table());
    }
    ExitCode::SUCCESS
}

/// The STATUS line systemd shows (`systemctl status gaitd`), made by the supervisor thread.
struct StatusLine {
    mode: String,
    planner: Option<String>,
    rate_hz: f64,
    /// What the real-time set-up achieved.
    realtime: String,
    last: Option<(std::time::Instant, u64)>,
}

impl StatusLine {
    fn new(mode: String, planner: Option<String>, rate_hz: f64, realtime: String) -> Self {
        StatusLine {
            mode,
            planner,
            rate_hz,
            realtime,
            last: None,
        }
    }

    fn line(&mut self, hb: &Heartbeat, live: Liveness) -> String {
        use gaitd_schema::controller_state as cs;
        let ticks = hb.get(status_slot::TICKS);
        let now = std::time::Instant::now();
        let rate = match self.last {
            Some((t, n)) if now > t => (ticks - n.min(ticks)) as f64 / (now - t).as_secs_f64(),
            _ => 0.0,
        };
        self.last = Some((now, ticks));
        if live.stalled {
            return format!(
                "control loop stalled for {} ms after {ticks} ticks",
                live.silent_for.as_millis()
            );
        }
        if !hb.is_ready() {
            return format!("waiting for the first robot state ({} mode)", self.mode);
        }
        let state = match hb.get(status_slot::CONTROLLER_STATE) as u32 {
            cs::WAITING => "waiting",
            cs::STANDING_UP => "standing up",
            cs::STANDING => "standing",
            cs::DAMPING => "damping",
            cs::ESTOP => "E-STOP latched",
            cs::WALKING => "walking",
            _ => "unknown",
        };
        format!(
            "{state}; {rate:.1}/{:.0} Hz; {ticks} ticks; missed {}; rejected {}; stale {}; fallbacks {}; loop allocations {}; {} mode{}; {}",
            self.rate_hz,
            hb.get(status_slot::MISSED_DEADLINES),
            hb.get(status_slot::REJECTS),
            hb.get(status_slot::STALE_TICKS),
            hb.get(status_slot::PLAN_FALLBACKS),
            hb.get(status_slot::LOOP_ALLOCATIONS),
            self.mode,
            self.planner.as_ref().map(|p| format!(" ({p})")).unwrap_or_default(),
            self.realtime,
        )
    }
}
