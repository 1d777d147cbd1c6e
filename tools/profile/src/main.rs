//! `gaitd-profile`: records the daemon's timing from its telemetry and writes the report.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use gaitd_profile::compare::{self, Comparison, Rule};
use gaitd_profile::figures;
use gaitd_profile::live::{self, LiveOptions};
use gaitd_profile::output::{prepare_dir, write_atomic, write_atomic_bytes};
use gaitd_profile::record::Recorder;
use gaitd_profile::report::{command_line, write_timeline, Ended, RunInfo, Summary};

const EXIT_CODES: &str = "\
Exit codes: 0 recorded (and no regression against --compare), 1 regression against the baseline, \
2 bad command line, unusable --out directory or bad baseline file (missing, malformed, other \
version), 3 set-up failure (shared memory, signal handlers), no telemetry within --wait-secs (or a \
signal before it), or receiving failed during the run, 4 an output file could not be written.

Regression rule: a statistic regresses when now > baseline * (1 + tolerance) + slack; p50, p99 \
and p99.9 of every metric (telemetry delivery only shown) and the deadline miss rate are compared.";

/// The longest time option accepted, s: the times become `Duration`s, which must not overflow.
const MAX_SECS: f64 = 1e9;

#[derive(Parser, Debug)]
#[command(
    name = "gaitd-profile",
    version,
    about = "Latency and jitter profiler for gaitd: records its telemetry into fixed-bound histograms, \
             prints percentiles, misses and budget use, writes CSV, PNG and a JSON baseline",
    after_help = EXIT_CODES
)]
struct Cli {
    /// iceoryx2 service-name prefix (default: $GAITD_SERVICE_PREFIX or "gaitd").
    #[arg(long)]
    prefix: Option<String>,
    /// Seconds to record, counted from the first telemetry sample (SIGINT/SIGTERM stop early
    /// and still report).
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    /// Directory for profile.md, profile.json, percentiles.csv, timeline.csv, histogram.png and
    /// timeline.png (created if missing); without it only the report is printed.
    #[arg(long)]
    out: Option<PathBuf>,
    /// The daemon's nominal control rate, Hz: jitter and budget are relative to it (the rate
    /// inferred from the deadlines is reported beside it).
    #[arg(long, default_value_t = 330.0)]
    rate_hz: f64,
    /// A profile.json of an earlier run: compare against it and exit 1 on a regression.
    #[arg(long, value_name = "BASELINE.json")]
    compare: Option<PathBuf>,
    /// Relative tolerance of the comparison (0.25: 25 % worse still passes).
    #[arg(long, default_value_t = 0.25)]
    tolerance: f64,
    /// Absolute slack of the comparison for latencies, µs (keeps tiny values from flapping).
    #[arg(long, default_value_t = 10.0)]
    slack_us: f64,
    /// Absolute slack of the comparison for the deadline miss rate, misses per tick.
    #[arg(long, default_value_t = 0.001)]
    miss_rate_slack: f64,
    /// Seconds to wait for the first telemetry sample.
    #[arg(long, default_value_t = 10.0)]
    wait_secs: f64,
    /// End the run early when no telemetry arrives for this many seconds (0: never).
    #[arg(long, default_value_t = 5.0)]
    silence_secs: f64,
    /// No progress lines on stderr.
    #[arg(long)]
    quiet: bool,
    /// Do not run the stall probe (one SCHED_FIFO 99 thread per CPU that tells the machine's
    /// stalls apart from the controller's own misses).
    #[arg(long)]
    no_stall_probe: bool,
}

fn fail(code: u8, msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("gaitd-profile: {msg}");
    ExitCode::from(code)
}

fn check(cli: &Cli) -> Result<(), String> {
    let positive = [
        ("--duration", cli.duration),
        ("--rate-hz", cli.rate_hz),
        ("--wait-secs", cli.wait_secs),
    ];
    for (name, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return Err(format!("{name} must be a positive number, got {v}"));
        }
    }
    for (name, v) in [
        ("--duration", cli.duration),
        ("--wait-secs", cli.wait_secs),
        ("--silence-secs", cli.silence_secs),
    ] {
        if v > MAX_SECS {
            return Err(format!("{name} must be at most {MAX_SECS:e} s, got {v:e}"));
        }
    }
    let non_negative = [
        ("--tolerance", cli.tolerance),
        ("--slack-us", cli.slack_us),
        ("--miss-rate-slack", cli.miss_rate_slack),
        ("--silence-secs", cli.silence_secs),
    ];
    for (name, v) in non_negative {
        if !(v.is_finite() && v >= 0.0) {
            return Err(format!("{name} must be zero or positive, got {v}"));
        }
    }
    Ok(())
}

/// Writes every output file; returns the failures (each file is tried).
fn write_outputs(dir: &Path, r: &Recorder, s: &Summary, cmp: Option<(&Comparison, &str)>) -> Vec<String> {
    let mut errors = Vec::new();
    let mut keep = |res: Result<(), String>| {
        if let Err(e) = res {
            errors.push(e);
        }
    };
    keep(write_atomic_bytes(
        &dir.join("profile.json"),
        s.to_json().as_bytes(),
    ));
    keep(write_atomic_bytes(
        &dir.join("percentiles.csv"),
        s.percentiles_csv().as_bytes(),
    ));
    keep(write_atomic(&dir.join("timeline.csv"), |w| write_timeline(r, w)));
    let drawn = figures::write(dir, r).map_err(|e| format!("figures: {e}"));
    let figures_ok = drawn.is_ok();
    keep(drawn);
    let mut md = s.markdown(figures_ok);
    if let Some((c, name)) = cmp {
        md.push_str(&c.markdown(name));
    }
    keep(write_atomic_bytes(&dir.join("profile.md"), md.as_bytes()));
    errors
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Everything that can be refused is refused before a long run, not after it.
    let baseline = match refuse_early(&cli) {
        Ok(b) => b,
        Err(code) => return code,
    };
    let rule = Rule {
        tolerance: cli.tolerance,
        slack_us: cli.slack_us,
        miss_rate_slack: cli.miss_rate_slack,
    };
    let shutdown = match install_signal_handlers() {
        Ok(s) => s,
        Err(code) => return code,
    };
    let (recording, info) = match record_run(&cli, &shutdown) {
        Ok(r) => r,
        Err(code) => return code,
    };
    report(&cli, &recording, &info, baseline.as_ref(), &rule)
}

/// The command line, the baseline file and the output directory, checked before the run.
/// Returns the baseline to compare against.
fn refuse_early(cli: &Cli) -> Result<Option<Summary>, ExitCode> {
    if let Err(e) = check(cli) {
        return Err(fail(2, e));
    }
    let baseline = match &cli.compare {
        Some(p) => match compare::load_baseline(p) {
            Ok(b) => Some(b),
            Err(e) => return Err(fail(2, e)),
        },
        None => None,
    };
    if let Some(dir) = &cli.out {
        if let Err(e) = prepare_dir(dir) {
            return Err(fail(2, format!("cannot write the output directory: {e}")));
        }
    }
    Ok(baseline)
}

/// SIGINT and SIGTERM end the recording; a second one while the report is being written
/// ends the process at once.
fn install_signal_handlers() -> Result<Arc<AtomicBool>, ExitCode> {
    let shutdown = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // A second signal while the report is being written ends the process at once.
        let registered = signal_hook::flag::register_conditional_shutdown(sig, 130, Arc::clone(&shutdown))
            .and_then(|_| signal_hook::flag::register(sig, Arc::clone(&shutdown)));
        if let Err(e) = registered {
            return Err(fail(3, format!("cannot install the signal handler: {e}")));
        }
    }
    Ok(shutdown)
}

/// Records the daemon's telemetry (with the stall probe beside it unless disabled). Returns
/// the recording and what the report says about the run.
fn record_run(cli: &Cli, shutdown: &AtomicBool) -> Result<(live::Recording, RunInfo), ExitCode> {
    let prefix = cli.prefix.clone().unwrap_or_else(gaitd_ipc::prefix_from_env);
    let opts = LiveOptions {
        prefix: prefix.clone(),
        duration: Duration::from_secs_f64(cli.duration),
        wait: Duration::from_secs_f64(cli.wait_secs),
        silence: (cli.silence_secs > 0.0).then(|| Duration::from_secs_f64(cli.silence_secs)),
        nominal_rate_hz: cli.rate_hz,
        progress: !cli.quiet,
    };
    let mut probe = (!cli.no_stall_probe).then(gaitd_stallprobe::StallProbe::start);
    let recording = match live::record(&opts, shutdown) {
        Ok(r) => r,
        Err(e) => return Err(fail(3, e)),
    };
    let probe = probe.as_mut().map(|p| {
        p.stop();
        gaitd_profile::report::ProbeRecord {
            realtime: p.realtime,
            cpus: p.cpus.clone(),
            stalls: p.stalls(),
        }
    });
    if let Some(e) = &recording.failure {
        eprintln!("gaitd-profile: receiving failed, reporting what was recorded: {e}");
    }
    // clap accepts paths that are not UTF-8; std::env::args would panic on them.
    let args = std::env::args_os()
        .skip(1)
        .map(|a| a.to_string_lossy().into_owned());
    let info = RunInfo {
        command: command_line(std::iter::once("gaitd-profile".to_string()).chain(args)),
        prefix,
        requested_duration_s: cli.duration,
        ended: recording.ended,
        nominal_rate_hz: cli.rate_hz,
        probe,
    };
    Ok((recording, info))
}

/// Prints the summary (and the comparison), writes the output files, and returns the exit
/// code.
fn report(
    cli: &Cli,
    recording: &live::Recording,
    info: &RunInfo,
    baseline: Option<&Summary>,
    rule: &Rule,
) -> ExitCode {
    let r = &recording.recorder;
    let summary = Summary::new(r, info);
    let mut stdout = std::io::stdout().lock();
    let _ = write!(stdout, "{}", summary.text());

    let comparison = baseline.map(|b| compare::compare(b, &summary, rule));
    let baseline_name = cli
        .compare
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    if let Some(c) = &comparison {
        let _ = write!(stdout, "\n{}", c.text(&baseline_name));
    }
    let _ = stdout.flush();

    let mut write_errors = Vec::new();
    if let Some(dir) = &cli.out {
        write_errors = write_outputs(
            dir,
            r,
            &summary,
            comparison.as_ref().map(|c| (c, baseline_name.as_str())),
        );
        if write_errors.is_empty() {
            eprintln!("gaitd-profile: wrote {}", dir.display());
        }
    }
    for e in &write_errors {
        eprintln!("gaitd-profile: could not write {e}");
    }
    if recording.ended == Ended::IpcFailure {
        ExitCode::from(3)
    } else if !write_errors.is_empty() {
        ExitCode::from(4)
    } else if comparison.as_ref().is_some_and(Comparison::regressed) {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}
