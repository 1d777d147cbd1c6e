//! `gaitd-demo`: starts `gaitd-sim` and `gaitd` as separate real-time processes, watches the
//! simulator-truth and telemetry channels like an external observer, stops both and prints
//! one summary. By default the robot stands up, then WALKs with the trained weights in `mppi`
//! mode (realtime profile) on a speed ramp 0 → 1.5 m/s, and the demo prints per second the
//! commanded and actual speed, the gait vector the planner chose, the mean power, and the cost
//! of transport over the walk. Exits non-zero on a fall (or, with `--mode stand`, if the robot
//! did not stand within tolerance).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use gaitd_ipc::{Ipc, Subscriber};
use gaitd_schema::{SimTruth, Telemetry, Validate};

#[derive(Parser, Debug)]
#[command(
    name = "gaitd-demo",
    about = "Run the simulator and the daemon in real time and summarise"
)]
struct Cli {
    /// Simulated (= wall-clock) seconds to run.
    #[arg(long, default_value_t = 20.0)]
    duration: f64,
    /// Window at the end of the run over which the stand is judged, s.
    #[arg(long, default_value_t = 5.0)]
    window: f64,
    /// Allowed deviation of the trunk height from the daemon's target, m.
    #[arg(long, default_value_t = 0.01)]
    tolerance: f64,
    /// Daemon config (TOML); the stand height target is read from it. Default in mppi mode:
    /// tools/demo/mppi-trained.toml (the planner held close to the trained clone).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Simulator scenario (TOML).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Where gaitd and gaitd-sim are (default: next to this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// The daemon's mode: mppi, policy or stand (stand: no WALK, the stand is judged).
    #[arg(long, default_value = "mppi", value_parser = ["mppi", "policy", "stand"])]
    mode: String,
    /// Weights directory (default: the daemon's, the committed weights/trained).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Planner profile for mppi: realtime or paper.
    #[arg(long, default_value = "realtime")]
    profile: String,
    /// WALK starts at this time (after the stand-up), s.
    #[arg(long, default_value_t = 4.0)]
    walk_at: f64,
    /// The forward-speed command rises linearly from 0 to this, m/s.
    #[arg(long, default_value_t = 1.5)]
    ramp_to: f64,
    /// Over this long, s; then it holds.
    #[arg(long, default_value_t = 12.0)]
    ramp_s: f64,
    /// The gait the walk starts with (θ1, θ2, θ3) and its frequency; the planner adapts it.
    #[arg(long, value_delimiter = ',', default_value = "0.5,0,0")]
    gait: Vec<f32>,
    #[arg(long, default_value_t = 3.0)]
    gait_freq: f32,
    /// Simulator and daemon in lockstep instead of real time (one tick per command, as fast
    /// as the plans allow: the paper profile's plans, 40-60 ms on an Intel AVX-512 machine and
    /// more than 0.2 s on an AMD EPYC family 23).
    #[arg(long)]
    lockstep: bool,
}

/// The walk's scenario: lying start, stand, then WALK on the ramp (0.1 s steps).
fn ramp_scenario(cli: &Cli) -> String {
    use std::fmt::Write as _;
    let mut s = format!(
        "duration_s = {}\nseed = 3\ninitial_pose = \"lying\"\n\n[[commands]]\nt = 0.0\nmode = \"stand\"\n",
        cli.duration
    );
    let steps = (cli.ramp_s / 0.1).ceil().max(1.0) as usize;
    for k in 0..=steps {
        let t = cli.walk_at + k as f64 * 0.1;
        if t >= cli.duration {
            break;
        }
        let v = cli.ramp_to * (k as f64 / steps as f64);
        let _ = write!(s, "\n[[commands]]\nt = {t:.3}\nmode = \"walk\"\nvx = {v:.4}\n");
        // mppi: only the first point forces the gait; from then on the planner chooses it.
        if k == 0 || cli.mode != "mppi" {
            let g = &cli.gait;
            let _ = writeln!(
                s,
                "gait = [{}, {}, {}]\ngait_freq_hz = {}",
                g[0], g[1], g[2], cli.gait_freq
            );
        }
    }
    s
}

/// The commanded forward speed at `t`.
fn commanded(cli: &Cli, t: f64) -> f64 {
    if t < cli.walk_at {
        return 0.0;
    }
    let steps = (cli.ramp_s / 0.1).ceil().max(1.0);
    let k = ((t - cli.walk_at) / 0.1).floor().min(steps);
    cli.ramp_to * k / steps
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

/// One simulator-truth sample: (sim time, trunk height, fallen, forward speed in the heading
/// frame, power).
type TruthRow = (f64, f64, u32, f64, f64);

fn run() -> Result<bool> {
    let (cli, cfg) = parse_cli()?;
    let target = cfg.stand.height_m as f64;
    let walking = cli.mode != "stand";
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

    let mut daemon = spawn_daemon(&cli, &bin_dir, &prefix)?;
    let generated = std::env::temp_dir().join(format!("{prefix}.toml"));
    let mut sim = spawn_sim(&cli, &bin_dir, &prefix, &generated, walking)?;
    println!(
        "gaitd-demo: simulator and daemon running {} for {} s of simulated time (prefix {prefix})",
        if cli.lockstep {
            "in lockstep"
        } else {
            "in real time"
        },
        cli.duration
    );

    let (truth, telemetry, sim_status) = watch(&cli, &truth_sub, &telemetry_sub, &mut sim)?;
    let d = daemon.0.take().unwrap();
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(d.id() as i32, libc::SIGTERM) };
    let daemon_out = d.wait_with_output()?;
    let sim_out = sim.0.take().unwrap().wait_with_output()?;
    let _ = std::fs::remove_file(&generated);
    print!("\n{}", String::from_utf8_lossy(&sim_out.stdout));
    print!("{}", String::from_utf8_lossy(&daemon_out.stdout));
    if !sim_status.success() || !daemon_out.status.success() {
        bail!(
            "simulator exited {sim_status}, daemon exited {}",
            daemon_out.status
        );
    }

    // The observer's own verdict.
    let fallen = truth.iter().any(|t| t.2 != 0);
    print_timing(&telemetry, cfg.rate_hz);
    if walking {
        return Ok(walk_report(
            &cli,
            &truth,
            &telemetry,
            cfg.robot_mass_kg as f64,
            fallen,
        ));
    }
    Ok(stand_verdict(&cli, &truth, target, fallen))
}

/// The command line, checked, with the default config of the mode filled in, and the daemon
/// config it names.
fn parse_cli() -> Result<(Cli, gaitd::config::Config)> {
    let cli = Cli::parse();
    if !(cli.duration.is_finite() && cli.duration > cli.window && cli.window > 0.0) {
        bail!("--duration must be longer than --window (both positive seconds)");
    }
    let mut cli = cli;
    if cli.config.is_none() && cli.mode == "mppi" {
        let c = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("mppi-trained.toml");
        cli.config = c.exists().then_some(c);
    }
    let cfg = match &cli.config {
        Some(p) => gaitd::config::Config::from_file(p)?,
        None => gaitd::config::Config::default(),
    };
    if cli.mode != "stand" {
        if cli.gait.len() != 3 || !cli.gait.iter().all(|g| g.is_finite() && (0.0..1.0).contains(g)) {
            bail!("--gait takes three values in [0, 1)");
        }
        if !(cli.walk_at.is_finite() && cli.walk_at > 0.0 && cli.walk_at + 1.0 < cli.duration) {
            bail!("--walk-at must be > 0 and at least 1 s before --duration");
        }
        if !(cli.ramp_to.is_finite()
            && (0.0..=2.5).contains(&cli.ramp_to)
            && cli.ramp_s.is_finite()
            && cli.ramp_s > 0.0)
        {
            bail!("--ramp-to must be in [0, 2.5] m/s and --ramp-s > 0");
        }
    }
    Ok((cli, cfg))
}

fn spawn_daemon(cli: &Cli, bin_dir: &Path, prefix: &str) -> Result<Reaped> {
    let mut daemon_cmd = Command::new(bin_dir.join("gaitd"));
    daemon_cmd.args(["--prefix", prefix, "--mode", &cli.mode]);
    if cli.lockstep {
        daemon_cmd.arg("--lockstep");
    }
    if cli.mode == "mppi" {
        daemon_cmd.args(["--profile", &cli.profile]);
    }
    if let Some(w) = &cli.weights {
        daemon_cmd.arg("--weights").arg(w);
    }
    if let Some(c) = &cli.config {
        daemon_cmd.arg("--config").arg(c);
    }
    Ok(Reaped(Some(
        daemon_cmd
            .stdout(Stdio::piped())
            .spawn()
            .context("starting gaitd (run `make build` first)")?,
    )))
}

/// Starts the simulator on `--scenario`, or walking on the ramp scenario written to
/// `generated`.
fn spawn_sim(cli: &Cli, bin_dir: &Path, prefix: &str, generated: &Path, walking: bool) -> Result<Reaped> {
    let mut sim_cmd = Command::new(bin_dir.join("gaitd-sim"));
    sim_cmd.args(["--prefix", prefix, "--duration", &cli.duration.to_string()]);
    if cli.lockstep {
        sim_cmd.arg("--lockstep");
    }
    if let Some(s) = &cli.scenario {
        sim_cmd.arg("--scenario").arg(s);
    } else if walking {
        std::fs::write(generated, ramp_scenario(cli)).with_context(|| format!("{}", generated.display()))?;
        sim_cmd.arg("--scenario").arg(generated);
    }
    Ok(Reaped(Some(
        sim_cmd
            .stdout(Stdio::piped())
            .spawn()
            .context("starting gaitd-sim")?,
    )))
}

/// How long a lockstep run may go without a new simulator state before it is given up, s.
const LOCKSTEP_SILENCE_S: u64 = 30;

/// Records the valid truth and telemetry until the simulator exits (its status), or fails
/// if it runs well past its duration.
fn watch(
    cli: &Cli,
    truth_sub: &Subscriber<SimTruth>,
    telemetry_sub: &Subscriber<Telemetry>,
    sim: &mut Reaped,
) -> Result<(Vec<TruthRow>, Vec<Telemetry>, ExitStatus)> {
    let mut truth: Vec<TruthRow> = Vec::with_capacity(16384);
    let mut telemetry: Vec<Telemetry> = Vec::with_capacity(8192);
    // Real time ends on the clock. Lockstep runs as fast as the plans allow, which is a
    // property of the machine (the paper plan took 40-60 ms on one and over 0.2 s on an AMD
    // EPYC family 23), so it gives up only once the simulated time stops advancing.
    let grace = Duration::from_secs(LOCKSTEP_SILENCE_S);
    let mut give_up = Instant::now()
        + if cli.lockstep {
            grace
        } else {
            Duration::from_secs_f64(cli.duration + 30.0)
        };
    let sim_status = loop {
        while let Some(t) = truth_sub.try_recv()? {
            if t.validate().is_ok() {
                if cli.lockstep {
                    give_up = Instant::now() + grace;
                }
                let [w, x, y, z] = t.base_quat;
                let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
                let v = t.base_lin_vel_world;
                let vx = yaw.cos() * v[0] + yaw.sin() * v[1];
                truth.push((t.sim_time_s, t.base_pos[2], t.fallen, vx, t.power_w));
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
            if cli.lockstep {
                bail!("the simulated time stopped advancing for {LOCKSTEP_SILENCE_S} s");
            }
            bail!("the simulator did not finish in time");
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    Ok((truth, telemetry, sim_status))
}

/// The daemon's rate and its timing percentiles, from its telemetry.
fn print_timing(telemetry: &[Telemetry], rate_hz: f64) {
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
        rate_hz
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
    println!(
        "  allocations in loop while the simulator ran: {} (telemetry, at its last state)",
        allocations_while_peer_up(telemetry)
    );
}

/// The loop's allocation count at the first tick that held the simulator's last state. The
/// daemon's own summary counts to its end, which includes the simulator leaving: iceoryx2
/// then drops that connection and rebuilds its listener list on the loop thread (about one
/// allocation and three frees, traced with `GAITD_ALLOC_TRACE`).
fn allocations_while_peer_up(telemetry: &[Telemetry]) -> u32 {
    let last_seq = telemetry.iter().map(|t| t.state_seq).max().unwrap_or(0);
    telemetry
        .iter()
        .find(|t| t.state_seq == last_seq)
        .map_or(0, |t| t.loop_allocations)
}

/// `--mode stand`: the trunk height over the last `--window` within `--tolerance` of the
/// target, and no fall.
fn stand_verdict(cli: &Cli, truth: &[TruthRow], target: f64, fallen: bool) -> bool {
    let end = truth.last().map(|t| t.0).unwrap_or(0.0);
    let window: Vec<f64> = truth
        .iter()
        .filter(|t| t.0 >= end - cli.window)
        .map(|t| t.1)
        .collect();
    let (min, max) = window
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), z| {
            (a.min(*z), b.max(*z))
        });
    let mean = window.iter().sum::<f64>() / window.len().max(1) as f64;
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
    ok
}

/// Per second of the walk: commanded and actual speed, the gait vector in force (the
/// planner's choice in mppi), mean power; then the CoT over the walk. True if it stayed up.
fn walk_report(cli: &Cli, truth: &[TruthRow], telemetry: &[Telemetry], mass: f64, fallen: bool) -> bool {
    use gaitd_schema::controller_state::WALKING;
    let first_walk = telemetry.iter().position(|t| t.controller_state == WALKING);
    println!(
        "\n  walk ({} mode{}): per second",
        cli.mode,
        if cli.mode == "mppi" {
            format!(", {} profile", cli.profile)
        } else {
            String::new()
        }
    );
    println!(
        "  {:>5} {:>9} {:>9} {:>22} {:>7} {:>9}",
        "t (s)", "cmd m/s", "vx m/s", "gait θ1 θ2 θ3", "f (Hz)", "power W"
    );
    let end = truth.last().map_or(0.0, |t| t.0);
    let (mut e_sum, mut v_sum, mut n) = (0.0, 0.0, 0usize);
    let mut sec = cli.walk_at.floor() as usize;
    while (sec as f64) < end {
        let (a, b) = (sec as f64, sec as f64 + 1.0);
        let rows: Vec<_> = truth.iter().filter(|t| t.0 >= a && t.0 < b).collect();
        if rows.is_empty() {
            sec += 1;
            continue;
        }
        let k = rows.len() as f64;
        let vx = rows.iter().map(|t| t.3).sum::<f64>() / k;
        let p = rows.iter().map(|t| t.4).sum::<f64>() / k;
        if a >= cli.walk_at {
            e_sum += rows.iter().map(|t| t.4).sum::<f64>();
            v_sum += rows.iter().map(|t| t.3).sum::<f64>();
            n += rows.len();
        }
        let g = second_gait(cli, telemetry, first_walk, a).map_or("—".to_string(), |g| {
            format!("{:.2} {:.2} {:.2}  {:>5.2}", g[0], g[1], g[2], g[3])
        });
        println!(
            "  {:>5.0} {:>9.2} {:>9.2} {:>30} {:>9.1}",
            a,
            commanded(cli, a + 0.5),
            vx,
            g,
            p
        );
        sec += 1;
    }
    let fell_at = truth.iter().find(|t| t.2 != 0).map(|t| t.0);
    if n > 0 {
        let (p, v) = (e_sum / n as f64, v_sum / n as f64);
        let cot = if v > 0.05 {
            format!("{:.2}", p / (mass * 9.81 * v))
        } else {
            "—".into()
        };
        println!("  over the walk: mean speed {v:.2} m/s, mean power {p:.1} W, cost of transport {cot} (mass {mass:.2} kg)");
    }
    match fell_at {
        Some(t) => println!("  FAIL: the robot fell at {t:.2} s"),
        None if fallen => println!("  FAIL: the robot fell"),
        None => println!("  PASS: the robot stayed up"),
    }
    fell_at.is_none() && !fallen
}

/// The gait in force over the second starting at `a` (θ1, θ2, θ3, frequency), from the
/// telemetry ticks of that second counted from the first WALKING tick `first_walk`; None if
/// none of them walked.
fn second_gait(cli: &Cli, telemetry: &[Telemetry], first_walk: Option<usize>, a: f64) -> Option<[f32; 4]> {
    use gaitd_schema::controller_state::WALKING;
    let f = first_walk?;
    let from = f + ((a - cli.walk_at).max(0.0) * 330.0) as usize;
    let tl: Vec<&Telemetry> = telemetry
        .iter()
        .skip(from)
        .take(330)
        .filter(|t| t.controller_state == WALKING)
        .collect();
    if tl.is_empty() {
        return None;
    }
    let m = tl.len() as f32;
    Some(std::array::from_fn(|i| {
        if i < 3 {
            circular_mean_offset(&tl, i)
        } else {
            tl.iter().map(|t| t.gait_freq_hz).sum::<f32>() / m
        }
    }))
}

/// Phase offset `i` of the gait over `tl`: offsets live on the circle (0.98 is next to
/// 0.02), so their circular mean, rounded for printing (0.999 shows as 0.00, not 1.00).
fn circular_mean_offset(tl: &[&Telemetry], i: usize) -> f32 {
    let tau = std::f32::consts::TAU;
    let (s, c) = tl.iter().fold((0.0, 0.0), |(s, c), t| {
        (s + (tau * t.gait[i]).sin(), c + (tau * t.gait[i]).cos())
    });
    let r = ((s.atan2(c) / tau).rem_euclid(1.0) * 100.0).round() / 100.0;
    if r >= 1.0 {
        r - 1.0
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Message;

    #[test]
    fn the_count_while_the_simulator_ran_stops_at_its_last_state() {
        let tick = |seq, allocs| Telemetry {
            state_seq: seq,
            loop_allocations: allocs,
            ..Telemetry::empty(0)
        };
        // States 1..3, then the simulator leaves: two stale ticks, one of them allocating.
        let t = [tick(1, 0), tick(2, 0), tick(3, 0), tick(3, 1), tick(3, 1)];
        assert_eq!(allocations_while_peer_up(&t), 0);
        let t = [tick(1, 0), tick(2, 2), tick(3, 2), tick(3, 3)];
        assert_eq!(allocations_while_peer_up(&t), 2);
        assert_eq!(allocations_while_peer_up(&[]), 0);
    }
}
