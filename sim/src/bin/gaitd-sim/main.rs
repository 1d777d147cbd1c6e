//! `gaitd-sim`: the Go1 simulator as its own process, speaking the same shared-memory messages
//! as a hardware bridge (LowState out, LowCmd in), plus the operator command from the scenario
//! and the simulator-truth channel for evaluation.
//!
//! Exit codes: 0 scenario finished or stopped by a signal, 1 runtime failure (for example no
//! command in lockstep within the timeout), 2 bad command line, scenario or model, 3 IPC set-up
//! failure (including a schema mismatch with a peer), 4 another simulator already runs on this
//! service prefix.
//!
//! Under systemd (`Type=notify`) it sends READY once its services are open, STATUS every
//! second, WATCHDOG while its stepping loop advances, STOPPING on shutdown.

mod bridge;
mod summary;

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use clap::Parser;
use gaitd_sim::scenario::Scenario;

#[derive(Parser, Debug)]
#[command(
    name = "gaitd-sim",
    version,
    about = "Go1 MuJoCo simulator process",
    after_help = "Exit codes: 0 scenario finished or stopped by SIGINT/SIGTERM, 1 runtime failure, 2 bad \
                  command line, scenario or model, 3 shared-memory set-up failure (a schema mismatch \
                  with a peer included), 4 another simulator already runs on this service prefix."
)]
pub struct Cli {
    /// Scenario file (TOML); without one the built-in default scenario runs.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// A Go1 MJCF with the standard names instead of the built-in model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Advance exactly one control tick per LowCmd (deterministic, as fast as possible).
    #[arg(long)]
    lockstep: bool,
    /// Real time only: LowState publish rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    state_rate_hz: f64,
    /// Real time only: hold the last command this long, then damp, ms. Until then the
    /// controller counts as live: commands of another session are rejected (foreign_session).
    #[arg(long, default_value_t = 100.0)]
    cmd_timeout_ms: f64,
    /// Real time only: a command answering a state older than this is counted late, ms.
    #[arg(long, default_value_t = 10.0)]
    late_ms: f64,
    /// Real time only: SCHED_FIFO priority of the stepping thread, with its memory locked, as
    /// `tools/systemd/gaitd-sim.service` runs it (below the daemon's 80: on a shared core the
    /// controller comes first). A robot's own computer is not descheduled by the host's other
    /// work; a simulator at normal priority is, and the daemon rightly damps when its states
    /// stop. 0: the normal scheduler. Not permitted by the system: a warning, and it runs on.
    #[arg(long, default_value_t = 70, value_parser = clap::value_parser!(i32).range(0..=99))]
    rt_priority: i32,
    /// Lockstep only: give up when no command arrives for this long, s.
    #[arg(long, default_value_t = 30.0)]
    lockstep_timeout_s: f64,
    /// Override the scenario's duration, s.
    #[arg(long)]
    duration: Option<f64>,
    /// Write the episode log (CSV, see sim/README.md) here.
    #[arg(long)]
    log: Option<PathBuf>,
    /// Do not publish the scenario's operator commands (another operator is in charge).
    #[arg(long)]
    no_operator: bool,
    /// iceoryx2 service-name prefix (default: $GAITD_SERVICE_PREFIX or "gaitd").
    #[arg(long)]
    prefix: Option<String>,
    /// Load the model and scenario, print what was loaded and exit.
    #[arg(long)]
    check: bool,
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
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{:#}", e.error);
            ExitCode::from(e.code)
        }
    }
}

/// The stepping thread's set-up for `--rt-priority` (0: none).
fn realtime_config(priority: i32) -> gaitd_service::RealtimeConfig {
    if priority == 0 {
        return gaitd_service::RealtimeConfig::off();
    }
    gaitd_service::RealtimeConfig {
        priority,
        ..Default::default()
    }
}

pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
}

pub fn fail(code: u8) -> impl FnOnce(anyhow::Error) -> Failure {
    move |error| Failure { code, error }
}

fn run(cli: Cli) -> Result<(), Failure> {
    let mut scenario = match &cli.scenario {
        Some(p) => Scenario::from_file(p).map_err(|e| fail(2)(e.into()))?,
        None => Scenario::default(),
    };
    if let Some(d) = cli.duration {
        scenario.duration_s = d;
        scenario.validate().map_err(|e| fail(2)(e.into()))?;
    }
    for (name, v) in [
        ("--state-rate-hz", cli.state_rate_hz),
        ("--cmd-timeout-ms", cli.cmd_timeout_ms),
        ("--late-ms", cli.late_ms),
        ("--lockstep-timeout-s", cli.lockstep_timeout_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(fail(2)(anyhow::anyhow!(
                "{name} must be a positive number, got {v}"
            )));
        }
    }
    let params = scenario.physics_params();
    let model = match &cli.model {
        Some(p) => gaitd_sim::model::Go1Model::from_file(p, &params),
        None => gaitd_sim::model::Go1Model::builtin(&params),
    }
    .map_err(|e| fail(2)(e.into()))?;
    let model = Arc::new(model);
    if cli.check {
        println!(
            "model {}: total mass {:.3} kg, physics dt {:.6} s ({} substeps per {:.6} s tick)",
            cli.model
                .as_ref()
                .map_or("built-in go1".to_string(), |p| p.display().to_string()),
            model.total_mass(),
            model.physics_dt(),
            params.substeps,
            params.control_dt,
        );
        // The values in effect (the file's where the scenario leaves them out).
        let (mj, d) = (model.mj(), model.joint_dof_addr()[0]);
        println!(
            "robot: joint damping {} N·m·s/rad, friction loss {} N·m, armature {} kg·m², mass scale {}, motor strength {}",
            mj.dof_damping()[d],
            mj.dof_frictionloss()[d],
            mj.dof_armature()[d],
            params.mass_scale,
            params.motor_strength,
        );
        println!(
            "scenario: {:.1} s, {} command points, {} pushes, seed {}",
            scenario.duration_s,
            scenario.commands.len(),
            scenario.pushes.len(),
            scenario.seed
        );
        return Ok(());
    }

    let shutdown = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&shutdown)).map_err(|e| fail(1)(e.into()))?;
    }
    let prefix = cli.prefix.clone().unwrap_or_else(gaitd_ipc::prefix_from_env);
    // Two robots on one prefix would publish two interleaved state streams.
    let _instance = gaitd_service::instance::acquire("gaitd-sim", &prefix).map_err(|e| fail(4)(e.into()))?;
    let ipc = gaitd_ipc::Ipc::new(&prefix, "gaitd-sim").map_err(|e| fail(3)(e.into()))?;
    let mut bridge = bridge::Bridge::new(&cli, &scenario, model, &ipc)?;
    bridge.heartbeat.set_ready();
    let lockstep = cli.lockstep;
    let supervisor = gaitd_service::Supervisor::spawn(
        Arc::clone(&bridge.heartbeat),
        Arc::clone(&shutdown),
        gaitd_service::SupervisorOptions::from_env(),
        gaitd_service::Systemd,
        move |hb, live| {
            use bridge::status_slot as s;
            if live.stalled {
                return format!("stepping stalled for {} ms", live.silent_for.as_millis());
            }
            format!(
                "{}; {} ticks; simulated {:.1} s{}",
                if lockstep { "lockstep" } else { "real time" },
                hb.get(s::TICKS),
                hb.get(s::SIM_TIME_MS) as f64 * 1e-3,
                if hb.get(s::FALLEN) != 0 {
                    "; robot fallen"
                } else {
                    ""
                }
            )
        },
    )
    .map_err(|e| fail(1)(e.into()))?;
    tracing::info!(prefix = %prefix, lockstep = cli.lockstep, duration_s = scenario.duration_s, "gaitd-sim running");
    let result = if cli.lockstep {
        bridge.run_lockstep(&shutdown, cli.lockstep_timeout_s)
    } else {
        bridge.run_realtime(&shutdown, &realtime_config(cli.rt_priority))
    };
    supervisor.stop();
    let finished = bridge.finish();
    print!("{}", bridge.summary());
    result?;
    finished
}
