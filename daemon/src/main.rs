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
use gaitd::learned::{BudgetSource, Learned};
use gaitd::tick::Gaitd;
use gaitd_host::{status_slot, Host, HostConfig, RunLimits};
use gaitd_service::heartbeat::Heartbeat;
use gaitd_service::supervisor::Liveness;
use gaitd_service::{Supervisor, SupervisorOptions, Systemd};

// Counts heap operations inside the control loop (reported in the summary and telemetry).
#[global_allocator]
static ALLOC: gaitd_rt::alloc::CountingAlloc = gaitd_rt::alloc::CountingAlloc;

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
    /// Record every tick's inputs and command to this file for an offline replay through the
    /// controller (lockstep only).
    #[arg(long)]
    record: Option<PathBuf>,
}

/// Forces the planner's kernel (auto, scalar, glam, avx2, avx512) where the config does not
/// name one: `GAITD_PLANNER_KERNEL=glam` stands in for a slower robot computer.
const KERNEL_ENV: &str = "GAITD_PLANNER_KERNEL";

/// A diagnostic: print a backtrace for each of the first N heap operations counted inside the
/// loop (the summary's "allocations in loop"), to find where they come from.
const ALLOC_TRACE_ENV: &str = "GAITD_ALLOC_TRACE";

fn alloc_traces() -> Result<u64, String> {
    match std::env::var(ALLOC_TRACE_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(0),
        Ok(v) => v.trim().parse().map_err(|_| {
            format!("${ALLOC_TRACE_ENV} = {v:?}: expected a count of operations to trace, e.g. 3")
        }),
        Err(e) => Err(format!("${ALLOC_TRACE_ENV}: {e}")),
    }
}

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
    gaitd_planner::on_worker_start(|| gaitd_rt::alloc::arm(true));
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Exit(code, msg)) => {
            tracing::error!("{msg}");
            ExitCode::from(code)
        }
    }
}

/// A failed run: the exit code and what to log.
struct Exit(u8, String);

fn exit(code: u8) -> impl Fn(String) -> Exit {
    move |msg| Exit(code, msg)
}

fn run(cli: Cli) -> Result<(), Exit> {
    let traces = alloc_traces().map_err(exit(2))?;
    let cfg = config_from(&cli).map_err(exit(2))?;
    let learned = load_learned(&cfg).map_err(exit(2))?;
    if cli.calibrate {
        return calibrate_and_print(&cfg, learned);
    }
    let limits = run_limits(&cli).map_err(exit(2))?;
    let shutdown = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&shutdown))
            .map_err(|e| Exit(1, format!("cannot install signal handler: {e}")))?;
    }
    let prefix = cli.prefix.clone().unwrap_or_else(gaitd_ipc::prefix_from_env);
    // Before any port exists: a second daemon must not publish a single command.
    let _instance = gaitd_service::instance::acquire("gaitd", &prefix).map_err(|e| Exit(4, e.to_string()))?;
    let ipc = gaitd_ipc::Ipc::new(&prefix, "gaitd").map_err(|e| Exit(3, e.to_string()))?;
    let host_cfg = HostConfig {
        alloc_traces: traces,
        ..cfg.host_config(cli.record.clone())
    };
    let mut host =
        Host::new(host_cfg, &ipc, Gaitd::new(cfg.clone(), learned)).map_err(|e| Exit(3, e.to_string()))?;
    // Everything is allocated: lock memory and raise this (the loop's) thread. The supervisor
    // thread spawned next puts itself back on the normal scheduler.
    let rt = realtime_setup(&cfg)?;
    let planner = prepare_planner(&mut host)?;
    let mode = format!("{:?}", cfg.mode).to_lowercase();
    let mut status = StatusLine::new(mode, planner.clone(), cfg.rate_hz, rt.summary());
    let supervisor = Supervisor::spawn(
        host.heartbeat(),
        Arc::clone(&shutdown),
        SupervisorOptions::from_env(),
        Systemd,
        move |hb, live| status.line(hb, live),
    )
    .map_err(|e| Exit(1, format!("cannot start the supervisor thread: {e}")))?;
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
    let result = host.run(&shutdown, limits);
    supervisor.stop();
    print!("{}", host.stats().summary());
    result.map_err(|e| Exit(1, format!("loop failed: {e}")))?;
    tracing::info!("stopped; damping sent");
    Ok(())
}

/// The config file with the command line's overrides, validated.
fn config_from(cli: &Cli) -> Result<Config, String> {
    let mut cfg = match &cli.config {
        Some(p) => Config::from_file(p).map_err(|e| e.to_string())?,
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
        cfg.planner.kernel = std::env::var(KERNEL_ENV).ok().filter(|k| !k.is_empty());
    }
    if cli.calibrate && !matches!(cfg.mode, Mode::Mppi | Mode::Shadow) {
        // The ladder is the same whatever drives the robot: time it as mppi would plan.
        cfg.mode = Mode::Mppi;
    }
    if cli.record.is_some() && cfg.clocking != Clocking::Lockstep {
        return Err("--record needs --lockstep (a disk write may wait; real time never does)".into());
    }
    cfg.validate().map_err(|e| e.to_string())?;
    let env_weights = std::env::var_os(gaitd::config::WEIGHTS_ENV);
    if cfg
        .resolve_default_weights(env_weights.as_deref())
        .map_err(|e| e.to_string())?
    {
        let dir = cfg.weights.as_deref().unwrap_or(std::path::Path::new("?"));
        tracing::info!(
            "weights: {} (the default: no --weights or weights = \"DIR\")",
            dir.display()
        );
    }
    Ok(cfg)
}

/// The learned controller of the config's mode (None for `stand`).
fn load_learned(cfg: &Config) -> Result<Option<Learned>, String> {
    let (Some(dir), true) = (&cfg.weights, cfg.mode.needs_weights()) else {
        return Ok(None);
    };
    let d = gaitd_weights::load(dir).map_err(|e| format!("cannot use weights {}: {e}", dir.display()))?;
    let l = Learned::new(cfg, &d).map_err(|e| format!("weights {}: {e}", dir.display()))?;
    Ok(Some(l))
}

fn run_limits(cli: &Cli) -> Result<RunLimits, String> {
    if let Some(d) = cli.duration {
        if !(d.is_finite() && d > 0.0) {
            return Err(format!(
                "--duration must be a positive number of seconds, got {d}"
            ));
        }
    }
    Ok(RunLimits {
        max_ticks: cli.max_ticks,
        max_duration: cli.duration.map(Duration::from_secs_f64),
    })
}

/// The config's real-time set-up on this (the loop's) thread; an error if it is required and
/// failed.
fn realtime_setup(cfg: &Config) -> Result<gaitd_service::RealtimeReport, Exit> {
    let rt = gaitd_service::realtime::apply(&cfg.realtime);
    rt.log();
    if cfg.realtime.required && !rt.all_ok() {
        let failed: Vec<&str> = rt.failures().map(|s| s.what).collect();
        return Err(Exit(
            5,
            format!(
                "real-time set-up is required ([realtime] required = true) but {} failed",
                failed.join(", ")
            ),
        ));
    }
    Ok(rt)
}

/// On the control thread, at its priority and on its CPU, before the first tick (and so
/// before READY; systemd's watchdog starts with READY).
fn prepare_planner(host: &mut Host<Gaitd>) -> Result<Option<String>, Exit> {
    let mut t = *host.telemetry_mut();
    let planner = host
        .controller_mut()
        .prepare_planner(&mut t)
        .map_err(|e| Exit(2, format!("planner: {e}")))?;
    *host.telemetry_mut() = t;
    if let Some(d) = &planner {
        host.stats_mut().planner = d.clone();
    }
    if let Some(BudgetSource::Calibrated(c)) = host.controller().learned().map(|l| l.budget_source()) {
        if c.verified {
            tracing::info!("planner budget: {}", c.summary());
        } else {
            tracing::warn!(
                "planner budget: {}; the deadline checks will fall back on the slow ticks (a smaller ladder, a faster kernel or fewer other processes on this CPU would help)",
                c.summary()
            );
        }
    }
    Ok(planner)
}

/// `gaitd --calibrate`: the real-time set-up of the config, the calibration, the ladder.
fn calibrate_and_print(cfg: &Config, learned: Option<Learned>) -> Result<(), Exit> {
    // The config check made --calibrate's planning mode require weights.
    let mut l =
        learned.ok_or_else(|| Exit(2, "--calibrate needs a weights directory (--weights DIR)".into()))?;
    let rt = realtime_setup(cfg)?;
    l.calibrate(cfg.period_ns(), cfg.planner.calibration_share())
        .map_err(|e| Exit(2, format!("calibration: {e}")))?;
    if let BudgetSource::Calibrated(c) = l.budget_source() {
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
    Ok(())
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
