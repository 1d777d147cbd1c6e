//! The systemd notify supervisor: a thread of its own that tells the service manager READY
//! once the loop says so, a STATUS line every interval, WATCHDOG=1 only while the loop's
//! heartbeat advances, and STOPPING when shutdown starts. The loop never makes these calls
//! (sd-notify builds a string and opens a socket per call).

use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use sd_notify::NotifyState;

use crate::heartbeat::Heartbeat;

/// Where notifications go: systemd, or a recorder in tests.
pub trait Notify: Send + 'static {
    fn notify(&mut self, states: &[NotifyState<'_>]) -> io::Result<()>;
}

/// The service manager's socket (`$NOTIFY_SOCKET`); without one every call is a no-op.
pub struct Systemd;

impl Notify for Systemd {
    fn notify(&mut self, states: &[NotifyState<'_>]) -> io::Result<()> {
        sd_notify::notify(states)
    }
}

#[derive(Debug, Clone, Copy)]
pub struct SupervisorOptions {
    /// The service manager's watchdog timeout (`WatchdogSec`); pings go out at half of it.
    /// None: no pings.
    pub watchdog: Option<Duration>,
    pub status_interval: Duration,
    /// A loop with no pass for this long is stalled: pings stop and the status says so.
    pub stall_after: Duration,
}

impl SupervisorOptions {
    /// The watchdog from `$WATCHDOG_USEC` (and `$WATCHDOG_PID` if set), a 1 s status line, and
    /// a stall after half the watchdog timeout (or 500 ms without a watchdog).
    pub fn from_env() -> Self {
        let watchdog = sd_notify::watchdog_enabled().filter(|d| !d.is_zero());
        SupervisorOptions {
            watchdog,
            status_interval: Duration::from_secs(1),
            stall_after: watchdog.map_or(Duration::from_millis(500), |w| w / 2),
        }
    }
}

/// What the status callback is told about the loop.
#[derive(Debug, Clone, Copy)]
pub struct Liveness {
    /// Passes of the loop since start.
    pub passes: u64,
    /// Time since the heartbeat last advanced.
    pub silent_for: Duration,
    pub stalled: bool,
}

/// Tracks the heartbeat: alive while it advanced within `stall_after`.
#[derive(Debug)]
struct Watch {
    last_passes: u64,
    last_change: Instant,
    stall_after: Duration,
}

impl Watch {
    fn new(passes: u64, now: Instant, stall_after: Duration) -> Self {
        Watch {
            last_passes: passes,
            last_change: now,
            stall_after,
        }
    }

    fn observe(&mut self, passes: u64, now: Instant) -> Liveness {
        if passes != self.last_passes {
            self.last_passes = passes;
            self.last_change = now;
        }
        let silent_for = now.saturating_duration_since(self.last_change);
        Liveness {
            passes,
            silent_for,
            stalled: silent_for >= self.stall_after,
        }
    }
}

pub struct Supervisor {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Supervisor {
    /// Starts the supervisor thread (at normal priority, whatever the caller's). `shutdown`
    /// is the process's signal flag: STOPPING goes out as soon as it is set. `status` makes the
    /// STATUS line from the heartbeat.
    pub fn spawn<N, F>(
        heartbeat: Arc<Heartbeat>,
        shutdown: Arc<AtomicBool>,
        options: SupervisorOptions,
        mut notify: N,
        mut status: F,
    ) -> io::Result<Supervisor>
    where
        N: Notify,
        F: FnMut(&Heartbeat, Liveness) -> String + Send + 'static,
    {
        let stop = Arc::new(AtomicBool::new(false));
        let stop_thread = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("supervisor".into())
            .spawn(move || {
                crate::realtime::demote_current_thread();
                let mut send = |states: &[NotifyState<'_>]| {
                    if let Err(e) = notify.notify(states) {
                        tracing::warn!("sd_notify failed: {e}");
                    }
                };
                let start = Instant::now();
                let mut watch = Watch::new(heartbeat.passes(), start, options.stall_after);
                let ping_every = options.watchdog.map(|w| w / 2);
                let mut next_ping = start;
                let mut next_status = start;
                let mut ready_sent = false;
                let mut stopping_sent = false;
                let mut was_stalled = false;
                let step = Duration::from_millis(10);
                loop {
                    let now = Instant::now();
                    let live = watch.observe(heartbeat.passes(), now);
                    let stopped = stop_thread.load(Ordering::Relaxed);
                    if !stopping_sent && (stopped || shutdown.load(Ordering::Relaxed)) {
                        let line = status(&heartbeat, live);
                        send(&[NotifyState::Stopping, NotifyState::Status(&line)]);
                        stopping_sent = true;
                    }
                    if stopped {
                        break;
                    }
                    if !stopping_sent {
                        if !ready_sent && heartbeat.is_ready() {
                            let line = status(&heartbeat, live);
                            send(&[NotifyState::Ready, NotifyState::Status(&line)]);
                            ready_sent = true;
                            next_status = now + options.status_interval;
                        }
                        if now >= next_status || live.stalled != was_stalled {
                            let line = status(&heartbeat, live);
                            send(&[NotifyState::Status(&line)]);
                            next_status = now + options.status_interval;
                            if live.stalled && !was_stalled {
                                tracing::error!(
                                    "control loop stalled for {:?}: watchdog pings stopped",
                                    live.silent_for
                                );
                            }
                            was_stalled = live.stalled;
                        }
                    }
                    // Pings go on through the shutdown damping, while the loop lives.
                    if let Some(every) = ping_every {
                        if now >= next_ping && !live.stalled {
                            send(&[NotifyState::Watchdog]);
                            next_ping = now + every;
                        }
                    }
                    std::thread::sleep(step);
                }
            })?;
        Ok(Supervisor {
            stop,
            thread: Some(thread),
        })
    }

    /// Sends STOPPING (if shutdown had not already) and joins the thread.
    pub fn stop(mut self) {
        self.finish();
    }

    fn finish(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        self.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[derive(Clone, Default)]
    struct Recorder(Arc<Mutex<Vec<String>>>);

    impl Notify for Recorder {
        fn notify(&mut self, states: &[NotifyState<'_>]) -> io::Result<()> {
            let line = states
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join("\n");
            self.0.lock().unwrap().push(line);
            Ok(())
        }
    }

    impl Recorder {
        fn count(&self, what: &str) -> usize {
            self.0.lock().unwrap().iter().filter(|l| l.contains(what)).count()
        }
        fn all(&self) -> Vec<String> {
            self.0.lock().unwrap().clone()
        }
    }

    fn options() -> SupervisorOptions {
        SupervisorOptions {
            watchdog: Some(Duration::from_millis(200)),
            status_interval: Duration::from_millis(100),
            stall_after: Duration::from_millis(150),
        }
    }

    /// Beats the heartbeat every ms for `d` (the loop).
    fn beat_for(hb: &Heartbeat, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            hb.beat();
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn ready_waits_for_the_loop_and_pings_follow_the_heartbeat() {
        let hb = Arc::new(Heartbeat::new());
        let shutdown = Arc::new(AtomicBool::new(false));
        let rec = Recorder::default();
        let sup = Supervisor::spawn(
            Arc::clone(&hb),
            Arc::clone(&shutdown),
            options(),
            rec.clone(),
            |hb, live| format!("passes {} stalled {}", hb.passes(), live.stalled),
        )
        .unwrap();

        // Alive but not ready: pings (every 100 ms), statuses, no READY.
        beat_for(&hb, Duration::from_millis(500));
        assert_eq!(rec.count("READY=1"), 0, "{:?}", rec.all());
        let pings_before_ready = rec.count("WATCHDOG=1");
        assert!(pings_before_ready >= 2, "{:?}", rec.all());

        hb.set_ready();
        beat_for(&hb, Duration::from_millis(500));
        assert_eq!(rec.count("READY=1"), 1, "{:?}", rec.all());
        let pings_alive = rec.count("WATCHDOG=1");
        assert!(pings_alive >= pings_before_ready + 2, "{:?}", rec.all());

        // The loop stops beating: after the stall threshold no more pings, and the status says so.
        std::thread::sleep(Duration::from_millis(200));
        let at_stall = rec.count("WATCHDOG=1");
        std::thread::sleep(Duration::from_millis(500));
        assert_eq!(
            rec.count("WATCHDOG=1"),
            at_stall,
            "pinged while stalled: {:?}",
            rec.all()
        );
        assert!(rec.count("stalled true") >= 1, "{:?}", rec.all());

        // It beats again: pings resume.
        beat_for(&hb, Duration::from_millis(500));
        assert!(rec.count("WATCHDOG=1") >= at_stall + 2, "{:?}", rec.all());

        shutdown.store(true, Ordering::Relaxed);
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(rec.count("STOPPING=1"), 1, "{:?}", rec.all());
        sup.stop();
        assert_eq!(rec.count("STOPPING=1"), 1, "{:?}", rec.all());
        assert_eq!(rec.count("READY=1"), 1);
    }

    #[test]
    fn no_watchdog_means_no_pings_and_stop_sends_stopping() {
        let hb = Arc::new(Heartbeat::new());
        let rec = Recorder::default();
        let sup = Supervisor::spawn(
            Arc::clone(&hb),
            Arc::new(AtomicBool::new(false)),
            SupervisorOptions {
                watchdog: None,
                ..options()
            },
            rec.clone(),
            |_, _| "s".into(),
        )
        .unwrap();
        hb.set_ready();
        beat_for(&hb, Duration::from_millis(120));
        sup.stop();
        assert_eq!(rec.count("WATCHDOG=1"), 0);
        assert_eq!(rec.count("READY=1"), 1);
        assert_eq!(rec.count("STOPPING=1"), 1, "{:?}", rec.all());
    }

    #[test]
    fn the_watch_reports_silence() {
        let t0 = Instant::now();
        let mut w = Watch::new(5, t0, Duration::from_millis(10));
        assert!(!w.observe(5, t0 + Duration::from_millis(5)).stalled);
        let l = w.observe(5, t0 + Duration::from_millis(10));
        assert!(l.stalled);
        assert_eq!(l.silent_for, Duration::from_millis(10));
        assert!(!w.observe(6, t0 + Duration::from_millis(11)).stalled);
    }
}
