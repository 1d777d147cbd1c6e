//! `gaitd`: the control daemon.
//!
//! Exit codes: 0 clean stop (signal or run limit), 1 runtime failure, 2 bad command line or
//! config, 3 IPC set-up failure (including a schema mismatch with a peer).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use gaitd::config::{Clocking, Config};
use gaitd::control_loop::{ControlLoop, RunLimits};

#[derive(Parser, Debug)]
#[command(
    name = "gaitd",
    version,
    about = "Real-time Go1 control daemon",
    after_help = "Exit codes: 0 clean stop (signal or run limit), 1 runtime failure, 2 bad command line or \
                  config, 3 shared-memory set-up failure (a schema mismatch with a peer included)."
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
    let mut control = match ControlLoop::new(cfg.clone(), &ipc) {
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
