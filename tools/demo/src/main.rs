//! `gaitd-demo`: starts `gaitd-sim` and `gaitd` as separate real-time processes, watches the
//! simulator-truth and telemetry channels like an external observer, stops both and prints
//! one summary. Exits non-zero if the robot did not stand within tolerance.

use std::path::PathBuf;
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use gaitd_ipc::Ipc;
use gaitd_schema::{SimTruth, Telemetry, Validate};

#[derive(Parser, Debug)]
#[command(
    name = "gaitd-demo",
    about = "Run the simulator and the daemon in real time and summarise"
)]
struct Cli {
    /// Simulated (= wall-clock) seconds to run.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Window at the end of the run over which the stand is judged, s.
    #[arg(long, default_value_t = 5.0)]
    window: f64,
    /// Allowed deviation of the trunk height from the daemon's target, m.
    #[arg(long, default_value_t = 0.01)]
    tolerance: f64,
    /// Daemon config (TOML); the stand height target is read from it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Simulator scenario (TOML).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Where gaitd and gaitd-sim are (default: next to this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

struct Reaped(Option<Child>);

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn percentile(sorted: &[i64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i] as f64 / 1000.0
}

fn main() -> ExitCode {
    match run() {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("gaitd-demo: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run() -> Result<bool> {
    let cli = Cli::parse();
    if !(cli.duration.is_finite() && cli.duration > cli.window && cli.window > 0.0) {
        bail!("--duration must be longer than --window (both positive seconds)");
    }
    let cfg = match &cli.config {
        Some(p) => gaitd::config::Config::from_file(p)?,
        None => gaitd::config::Config::default(),
    };
    let target = cfg.stand.height_m as f64;
    let bin_dir = match &cli.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("binary directory")?
            .to_path_buf(),
    };
    let prefix = format!("gaitd-demo-{}", std::process::id());
    // Subscribe before anything runs so the observer misses nothing.
    let ipc = Ipc::new(&prefix, "gaitd-demo")?;
    let truth_sub = ipc.subscriber::<SimTruth>()?;
    let telemetry_sub = ipc.subscriber::<Telemetry>()?;

    let mut daemon_cmd = Command::new(bin_dir.join("gaitd"));
    daemon_cmd.args(["--prefix", &prefix]);
    if let Some(c) = &cli.config {
        daemon_cmd.arg("--config").arg(c);
    }
    let mut daemon = Reaped(Some(
        daemon_cmd
            .stdout(Stdio::piped())
            .spawn()
            .context("starting gaitd (run `make build` first)")?,
    ));
    let mut sim_cmd = Command::new(bin_dir.join("gaitd-sim"));
    sim_cmd.args(["--prefix", &prefix, "--duration", &cli.duration.to_string()]);
    if let Some(s) = &cli.scenario {
        sim_cmd.arg("--scenario").arg(s);
    }
    let mut sim = Reaped(Some(
        sim_cmd
            .stdout(Stdio::piped())
            .spawn()
            .context("starting gaitd-sim")?,
    ));
    println!(
        "gaitd-demo: simulator and daemon running in real time for {} s (prefix {prefix})",
        cli.duration
    );

    let mut truth: Vec<(f64, f64, u32)> = Vec::with_capacity(8192);
    let mut telemetry: Vec<Telemetry> = Vec::with_capacity(8192);
    let give_up = Instant::now() + Duration::from_secs_f64(cli.duration + 30.0);
    let sim_status = loop {
        while let Some(t) = truth_sub.try_recv()? {
            if t.validate().is_ok() {
                truth.push((t.sim_time_s, t.base_pos[2], t.fallen));
            }
        }
        while let Some(t) = telemetry_sub.try_recv()? {
            if t.validate().is_ok() {
                telemetry.push(t);
            }
        }
        if let Some(s) = sim.0.as_mut().unwrap().try_wait()? {
            break s;
        }
        if Instant::now() > give_up {
            bail!("the simulator did not finish in time");
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let d = daemon.0.take().unwrap();
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(d.id() as i32, libc::SIGTERM) };
    let daemon_out = d.wait_with_output()?;
    let sim_out = sim.0.take().unwrap().wait_with_output()?;
    print!("\n{}", String::from_utf8_lossy(&sim_out.stdout));
    print!("{}", String::from_utf8_lossy(&daemon_out.stdout));
    if !sim_status.success() || !daemon_out.status.success() {
        bail!(
            "simulator exited {sim_status}, daemon exited {}",
            daemon_out.status
        );
    }

    // The observer's own verdict.
    let end = truth.last().map(|t| t.0).unwrap_or(0.0);
    let window: Vec<f64> = truth
        .iter()
        .filter(|t| t.0 >= end - cli.window)
        .map(|t| t.1)
        .collect();
    let fallen = truth.iter().any(|t| t.2 != 0);
    let (min, max) = window
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), z| {
            (a.min(*z), b.max(*z))
        });
    let mean = window.iter().sum::<f64>() / window.len().max(1) as f64;
    let ticks = telemetry.len();
    let span_s = match (telemetry.first(), telemetry.last()) {
        (Some(a), Some(b)) => b.header.stamp_ns.saturating_sub(a.header.stamp_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    let missed = telemetry.last().map(|t| t.missed_deadlines).unwrap_or(0);
    let mut wake: Vec<i64> = telemetry.iter().map(|t| t.wake_latency_ns).collect();
    let mut s2c: Vec<i64> = telemetry
        .iter()
        .filter(|t| t.state_seq > 0)
        .map(|t| t.state_to_cmd_ns)
        .collect();
    let mut period: Vec<i64> = telemetry.iter().skip(1).map(|t| t.period_ns).collect();
    wake.sort_unstable();
    s2c.sort_unstable();
    period.sort_unstable();
    println!("gaitd-demo observer (truth and telemetry channels)");
    println!(
        "  telemetry ticks {ticks} over {span_s:.2} s: {:.1} Hz (target {:.0} Hz), missed deadlines {missed}",
        if span_s > 0.0 {
            (ticks - 1) as f64 / span_s
        } else {
            0.0
        },
        cfg.rate_hz
    );
    println!(
        "  {:<18} {:>9} {:>9} {:>9} {:>9}",
        "µs", "p50", "p99", "p99.9", "max"
    );
    for (name, v) in [
        ("wake latency", &wake),
        ("state → command", &s2c),
        ("tick period", &period),
    ] {
        println!(
            "  {:<18} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            name,
            percentile(v, 0.5),
            percentile(v, 0.99),
            percentile(v, 0.999),
            percentile(v, 1.0)
        );
    }
    let ok = !window.is_empty()
        && !fallen
        && (min - target).abs() <= cli.tolerance
        && (max - target).abs() <= cli.tolerance;
    println!(
        "  trunk height over the last {:.1} s: mean {mean:.4} m, min {min:.4} m, max {max:.4} m; target {target:.3} ± {:.3} m: {}",
        cli.window,
        cli.tolerance,
        if ok { "PASS" } else { "FAIL" }
    );
    Ok(ok)
}
