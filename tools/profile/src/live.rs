//! The live loop: waits on the daemon's LowCmd event, reads the newest command (the IPC
//! latency sample), then drains the telemetry queue into the [`Recorder`].

use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use gaitd_ipc::{Ipc, IpcError, Listener, Subscriber, Wake};
use gaitd_rt::monotonic_ns;
use gaitd_schema::{LowCmd, Telemetry};

use crate::record::{MetricId, Recorder, RecorderConfig};
use crate::report::Ended;

/// How long one wait on the command event may block: bounds the reaction to a signal, to the
/// end of the run and to a daemon that stopped.
const POLL: Duration = Duration::from_millis(20);
const PROGRESS_EVERY_NS: u64 = 10_000_000_000;

#[derive(Debug, Clone)]
pub struct LiveOptions {
    pub prefix: String,
    /// Recording time, counted from the first telemetry sample.
    pub duration: Duration,
    /// How long to wait for the first telemetry sample.
    pub wait: Duration,
    /// End the run when telemetry stops for this long (None: wait for the duration).
    pub silence: Option<Duration>,
    pub nominal_rate_hz: f64,
    /// A progress line on stderr every 10 s.
    pub progress: bool,
}

#[derive(Debug)]
pub enum LiveError {
    /// The ports could not be created (exit code 3).
    Ipc(IpcError),
    /// Nothing arrived within `--wait-secs` (exit code 3).
    NoTelemetry { prefix: String, wait_s: f64 },
    /// A signal arrived before the first telemetry sample (exit code 3).
    Interrupted { prefix: String },
}

impl fmt::Display for LiveError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LiveError::Ipc(e) => write!(f, "shared-memory set-up failed: {e}"),
            LiveError::NoTelemetry { prefix, wait_s } => {
                write!(
                    f,
                    "no telemetry on prefix {prefix} within {wait_s} s: is gaitd running?"
                )
            }
            LiveError::Interrupted { prefix } => {
                write!(
                    f,
                    "stopped by a signal before any telemetry arrived on prefix {prefix}"
                )
            }
        }
    }
}

impl std::error::Error for LiveError {}

impl From<IpcError> for LiveError {
    fn from(e: IpcError) -> Self {
        LiveError::Ipc(e)
    }
}

/// A finished recording.
pub struct Recording {
    pub recorder: Recorder,
    pub ended: Ended,
    /// An IPC error that ended the run after it started (its data is still reported).
    pub failure: Option<IpcError>,
}

fn duration_ns(d: Duration) -> u64 {
    d.as_nanos().min(u64::MAX as u128) as u64
}

/// Records until the duration elapses, `shutdown` is set, or the telemetry stops.
pub fn record(opts: &LiveOptions, shutdown: &AtomicBool) -> Result<Recording, LiveError> {
    let ipc = Ipc::new(&opts.prefix, "gaitd-profile")?;
    let telemetry = ipc.subscriber::<Telemetry>()?;
    let cmds = ipc.subscriber::<LowCmd>()?;
    let cmd_ready = ipc.listener(Wake::Cmd)?;
    gaitd_rt::tighten_timer_slack();

    let start = monotonic_ns();
    // Room for the whole timeline up front (10 % over the nominal rate, plus one telemetry
    // queue): growing it mid-run would stall the loop whose wake-ups are the IPC measurement.
    let expected = opts.duration.as_secs_f64() * opts.nominal_rate_hz * 1.1 + 4096.0;
    let mut rec = Recorder::new(RecorderConfig {
        nominal_period_ns: crate::record::period_ns(opts.nominal_rate_hz),
        start_ns: start,
        timeline_capacity: expected as usize,
    });
    let wait_end = start.saturating_add(duration_ns(opts.wait));
    let mut run_end: Option<u64> = None;
    let mut next_progress = 0u64;
    let mut failure = None;

    let ended = loop {
        let step = poll_once(&cmd_ready, &cmds, &telemetry, &mut rec);
        let now = monotonic_ns();
        if let Err(e) = step {
            if !rec.started() {
                return Err(e.into());
            }
            failure = Some(e);
            break Ended::IpcFailure;
        }
        if shutdown.load(Ordering::Relaxed) {
            if !rec.started() {
                return Err(LiveError::Interrupted {
                    prefix: opts.prefix.clone(),
                });
            }
            break Ended::Signal;
        }
        let Some(end) = run_end else {
            if rec.started() {
                run_end = Some(now.saturating_add(duration_ns(opts.duration)));
                next_progress = now + PROGRESS_EVERY_NS;
            } else if now >= wait_end {
                return Err(LiveError::NoTelemetry {
                    prefix: opts.prefix.clone(),
                    wait_s: opts.wait.as_secs_f64(),
                });
            }
            continue;
        };
        if now >= end {
            break Ended::Duration;
        }
        if let (Some(s), Some(last)) = (opts.silence, rec.last_recv_ns) {
            if now.saturating_sub(last) > duration_ns(s) {
                break Ended::Silence;
            }
        }
        if opts.progress && now >= next_progress {
            next_progress += PROGRESS_EVERY_NS;
            print_progress(&rec);
        }
    };
    Ok(Recording {
        recorder: rec,
        ended,
        failure,
    })
}

/// One pass: waits up to `POLL` for a command's wake-up, records the newest command, then
/// every telemetry sample queued.
fn poll_once(
    cmd_ready: &Listener,
    cmds: &Subscriber<LowCmd>,
    telemetry: &Subscriber<Telemetry>,
    rec: &mut Recorder,
) -> Result<(), IpcError> {
    if cmd_ready.wait(POLL)? {
        let mut latest = None;
        while let Some(c) = cmds.try_recv()? {
            latest = Some(c);
        }
        if let Some(c) = latest {
            rec.on_cmd(&c, monotonic_ns());
        }
    }
    while let Some(t) = telemetry.try_recv()? {
        rec.on_telemetry(&t, monotonic_ns());
    }
    Ok(())
}

fn print_progress(rec: &Recorder) {
    let c = rec.metric(MetricId::Compute);
    eprintln!(
        "gaitd-profile: {:.0} s, {} ticks, {} deadline misses, compute p99 {:.1} µs",
        rec.span_s(),
        rec.ticks(),
        rec.missed_deadlines(),
        c.quantile_us(0.99)
    );
}
