//! `gaitd`: the control daemon.
//!
//! Exit codes: 0 clean stop (signal or run limit), 1 runtime failure, 2 bad command line,
//! config or weights, 3 IPC set-up failure (including a schema mismatch with a peer).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use gaitd::config::{Clocking, Config, Mode};
use gaitd::control_loop::{ControlLoop, RunLimits};
use gaitd::learned::Learned;

// Counts heap operations inside the control loop (reported in the summary and telemetry).
#[global_allocator]
static ALLOC: gaitd::alloc_count::CountingAlloc = gaitd::alloc_count::CountingAlloc;

#[derive(Parser, Debug)]
#[command(
    name = "gaitd",
    version,
    about = "Real-time Go1 control daemon",
    after_help = "Exit codes: 0 clean stop (signal or run limit), 1 runtime failure, 2 bad command line, \
                  config or weights, 3 shared-memory set-up failure (a schema mismatch with a peer included)."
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
    /// Override the config's weights directory.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Override the config's planner profile (paper or realtime).
    #[arg(long)]
    profile: Option<String>,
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
    if let Err(e) = cfg.validate() {
        tracing::error!("{e}");
        return ExitCode::from(2);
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
    let ipc = match gaitd_ipc::Ipc::new(&prefix, "gaitd") {
        Ok(i) => i,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(3);
        }
    };
    let planner = learned.as_ref().map(|l| {
        let c = l.model().config();
        format!(
            "{} (H {} N {} M {} Mπ {}, kernel {})",
            c.profile,
            c.horizon,
            c.iterations,
            c.samples,
            c.policy_samples,
            l.model().kernel().name()
        )
    });
    let mut control = match ControlLoop::new(cfg.clone(), &ipc, learned) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(3);
        }
    };
    tracing::info!(
        prefix = %prefix,
        clocking = ?cfg.clocking,
        rate_hz = cfg.rate_hz,
        stand_height_m = cfg.stand.height_m,
        mode = ?cfg.mode,
        planner = planner.as_deref().unwrap_or("none"),
        "gaitd running"
    );
    let result = control.run(&shutdown, limits);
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
