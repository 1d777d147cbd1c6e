//! The host: the run loop (lockstep or real time), one tick around the controller's step,
//! the statistics and heartbeat, and the shutdown damping.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use gaitd_go1::damping;
use gaitd_ipc::{Ipc, IpcError};
use gaitd_rt::{monotonic_ns, Schedule};
use gaitd_schema::{LowCmd, Message, Telemetry};
use gaitd_service::Heartbeat;

use crate::ports::Ports;
use crate::receive::Received;
use crate::record::{Record, RecordError, Recorder};
use crate::stats::LoopStats;
use crate::telemetry::TelemetrySink;
use crate::times::TickTimes;
use crate::{Controller, Inputs, StepReport};

/// What each [`Heartbeat`] status slot holds (the supervisor's STATUS line reads them).
pub mod status_slot {
    pub const TICKS: usize = 0;
    pub const CONTROLLER_STATE: usize = 1;
    pub const MISSED_DEADLINES: usize = 2;
    pub const REJECTS: usize = 3;
    pub const STALE_TICKS: usize = 4;
    pub const PLAN_FALLBACKS: usize = 5;
    pub const LOOP_ALLOCATIONS: usize = 6;
}

/// The damping gain of every safe command, N·m·s/rad (the daemon's default; the expert uses it).
pub const DAMPING_KD: f32 = 3.0;
/// Damping ticks sent at shutdown so the robot sits down softly.
pub const SHUTDOWN_DAMPING_TICKS: u32 = 10;

/// Silence of the state publisher after which another session may take its place, ns (the
/// daemon's default; the expert uses it).
pub const SESSION_TAKEOVER_NS: u64 = 250_000_000;

/// How ticks are timed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clocking {
    /// Once per new state (deterministic with `gaitd-sim --lockstep`).
    Lockstep,
    /// On absolute deadlines of this period.
    Realtime { period_ns: u64 },
}

/// Limits on how long the loop runs (for demos and tests); `None` runs until a signal.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunLimits {
    pub max_ticks: Option<u64>,
    pub max_duration: Option<Duration>,
}

/// The host's settings, fixed at start-up.
#[derive(Debug, Clone)]
pub struct HostConfig {
    pub clocking: Clocking,
    /// The nominal period, also in lockstep (shutdown damping and staleness use it).
    pub period_ns: u64,
    pub damping_kd: f32,
    pub shutdown_damping_ticks: u32,
    /// The current state publisher counts as gone (so a new session may take over) after this
    /// long without a state from it (lockstep: without one since the last command).
    pub session_stale_ns: u64,
    /// Subscribe to the simulator's truth (the expert's teacher signal).
    pub truth: bool,
    /// Count heap operations from this many ticks after the first state.
    pub alloc_count_after_ticks: u64,
    /// Print a backtrace for each of the first this many counted operations (a diagnostic).
    pub alloc_traces: u64,
    /// Record every tick for a replay (lockstep only).
    pub record: Option<PathBuf>,
}

/// The host's mutable data, preallocated (the mjData of the loop).
struct Workspace {
    rx: Received,
    cmd: LowCmd,
    telemetry: Telemetry,
    stats: LoopStats,
    prev_wake_ns: u64,
    last_sent_ns: u64,
}

pub struct Host<C: Controller> {
    cfg: HostConfig,
    ports: Ports,
    controller: C,
    ws: Workspace,
    telemetry: TelemetrySink,
    recorder: Option<Recorder>,
    /// Allocation counts when counting started; None before.
    alloc_base: Option<(u64, u64)>,
    ticks_with_state: u64,
    heartbeat: Arc<Heartbeat>,
}

/// Why the host could not start or stopped early.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("recording needs lockstep clocking (a disk write may wait)")]
    RecordNeedsLockstep,
}

impl<C: Controller> Host<C> {
    /// Opens every port (a schema mismatch fails here, at start-up) and allocates all state.
    pub fn new(cfg: HostConfig, ipc: &Ipc, controller: C) -> Result<Self, HostError> {
        if cfg.record.is_some() && cfg.clocking != Clocking::Lockstep {
            return Err(HostError::RecordNeedsLockstep);
        }
        let recorder = cfg.record.as_deref().map(Recorder::create).transpose()?;
        let session = gaitd_ipc::new_session_id();
        let mut ports = Ports::open(ipc, session, cfg.truth)?;
        let telemetry = TelemetrySink::start(ipc.prefix(), session)?;
        let now = monotonic_ns();
        let mut cmd = LowCmd::empty(session);
        // The first publish on a thread sets up its sample-handle pool (gaitd-ipc): do it
        // here, with a damping command (what the first tick sends anyway).
        damping(&mut cmd, cfg.damping_kd);
        ports.prime(&mut cmd)?;
        Ok(Host {
            ws: Workspace {
                rx: Received::new(),
                cmd,
                telemetry: Telemetry::empty(session),
                stats: LoopStats::new(now),
                prev_wake_ns: now,
                last_sent_ns: now,
            },
            cfg,
            ports,
            controller,
            telemetry,
            recorder,
            alloc_base: None,
            ticks_with_state: 0,
            heartbeat: Arc::new(Heartbeat::new()),
        })
    }

    pub fn controller(&self) -> &C {
        &self.controller
    }

    pub fn controller_mut(&mut self) -> &mut C {
        &mut self.controller
    }

    pub fn stats(&self) -> &LoopStats {
        &self.ws.stats
    }

    /// Everything received so far, with the per-topic reject counts.
    pub fn received(&self) -> &Received {
        &self.ws.rx
    }

    pub fn stats_mut(&mut self) -> &mut LoopStats {
        &mut self.ws.stats
    }

    /// The telemetry every tick starts from (a controller's start-up fields, e.g. the budget).
    pub fn telemetry_mut(&mut self) -> &mut Telemetry {
        &mut self.ws.telemetry
    }

    /// The loop's heartbeat: it beats every pass and turns ready with the first valid state.
    pub fn heartbeat(&self) -> Arc<Heartbeat> {
        Arc::clone(&self.heartbeat)
    }

    /// Runs until `shutdown` is set, a limit is reached or the controller is finished, then
    /// sends damping and returns.
    pub fn run(&mut self, shutdown: &AtomicBool, limits: RunLimits) -> Result<(), HostError> {
        gaitd_rt::tighten_timer_slack();
        let start = monotonic_ns();
        self.ws.stats.started_ns = start;
        self.ws.stats.last_ns = start;
        let end_ns = limits.max_duration.map(|d| start + d.as_nanos() as u64);
        let result = self.run_loop(shutdown, limits, start, end_ns);
        gaitd_rt::alloc::arm(false);
        self.update_alloc_stats();
        let sink = self.telemetry.stop();
        self.ws.stats.telemetry_dropped = self.telemetry.dropped() as u64 + sink.publish_errors;
        let finished = self.recorder.take().map(Recorder::finish).transpose();
        result?;
        finished?;
        Ok(())
    }

    fn update_alloc_stats(&mut self) {
        let Some((a0, f0)) = self.alloc_base else {
            return;
        };
        let (a, f) = gaitd_rt::alloc::counts();
        self.ws.stats.loop_allocations = a - a0;
        self.ws.stats.loop_frees = f - f0;
    }

    fn run_loop(
        &mut self,
        shutdown: &AtomicBool,
        limits: RunLimits,
        start: u64,
        end: Option<u64>,
    ) -> Result<(), HostError> {
        let done = |h: &Self| {
            shutdown.load(Ordering::Relaxed)
                || limits.max_ticks.is_some_and(|n| h.ws.stats.ticks >= n)
                || end.is_some_and(|e| monotonic_ns() >= e)
                || h.controller.finished()
        };
        match self.cfg.clocking {
            Clocking::Realtime { period_ns } => {
                let mut schedule = Schedule::starting_at(start + period_ns, period_ns);
                while !done(self) {
                    let wake = schedule.wait();
                    self.ws.stats.missed_deadlines += wake.skipped;
                    self.receive_state(wake.woke_ns);
                    self.tick(wake.woke_ns, wake.deadline_ns, period_ns)?;
                    self.heartbeat.beat();
                }
                self.shutdown_damping(Some(&mut schedule))
            }
            Clocking::Lockstep => {
                while !done(self) {
                    // Events can be missed across a peer restart, so poll the state too.
                    self.ports.state_ready.wait(Duration::from_millis(50))?;
                    let now = monotonic_ns();
                    if self.receive_state(now) {
                        self.tick(now, 0, 0)?;
                    }
                    self.heartbeat.beat();
                }
                self.shutdown_damping(None)
            }
        }
    }

    /// Drains the state topic; true if a new valid state arrived.
    fn receive_state(&mut self, now_ns: u64) -> bool {
        let rx = &mut self.ws.rx;
        // Heard recently: since the newest state (real time, the robot publishes on its own)
        // or since the newest of it and the last command (lockstep, it answers commands).
        let heard = match self.cfg.clocking {
            Clocking::Realtime { .. } => rx.state_rx_ns,
            Clocking::Lockstep => rx.state_rx_ns.max(self.ws.last_sent_ns),
        };
        let live = rx.state.any() && now_ns.saturating_sub(heard) < self.cfg.session_stale_ns;
        rx.drain_state(&self.ports.state_sub, now_ns, live)
    }

    /// One tick after the state was read. `deadline_ns`/`period_ns` are 0 in lockstep.
    fn tick(&mut self, woke_ns: u64, deadline_ns: u64, period_ns: u64) -> Result<(), HostError> {
        let ws = &mut self.ws;
        ws.rx.drain_operator(&self.ports.operator_sub);
        if let Some(sub) = &self.ports.truth_sub {
            ws.rx.drain_truth(sub);
        }
        let rx = &ws.rx;
        let inputs = Inputs {
            state: rx.state.get(),
            fresh: rx.drained.fresh,
            new_session: rx.drained.new_session,
            stale_ticks: rx.stale_ticks,
            state_age_ns: if period_ns > 0 {
                woke_ns.saturating_sub(rx.state_rx_ns)
            } else {
                0
            },
            operator: rx.operator.get(),
            truth: rx.truth.get(),
            woke_ns,
            deadline_ns,
            period_ns,
        };
        let report = self.controller.step(&inputs, &mut ws.cmd, &mut ws.telemetry);
        self.ports.send(&mut ws.cmd, inputs.state, self.cfg.damping_kd)?;
        if let Some(r) = self.recorder.as_mut() {
            r.push(&Record::of(&inputs, &ws.cmd))?;
        }
        let have_state = inputs.state.is_some();
        let state_stamp_ns = inputs.state.map(|s| s.header.stamp_ns);
        let sent_ns = ws.cmd.header.stamp_ns;
        ws.last_sent_ns = sent_ns;
        ws.rx.drained = Default::default();
        if period_ns > 0 && sent_ns > deadline_ns + period_ns {
            ws.stats.missed_deadlines += 1;
        }
        if have_state && ws.rx.stale_ticks > 0 {
            ws.stats.stale_state_ticks += 1;
        }
        let times = TickTimes {
            woke_ns,
            deadline_ns,
            prev_wake_ns: ws.prev_wake_ns,
            sent_ns,
            state_stamp_ns,
        };
        self.account(times, report, have_state);
        Ok(())
    }

    /// The tick's telemetry, statistics, heartbeat and allocation counting.
    fn account(&mut self, times: TickTimes, report: StepReport, have_state: bool) {
        let ws = &mut self.ws;
        let st = &mut ws.stats;
        st.rejects = ws.rx.rejects();
        st.peer_restarts = ws.rx.peer_restarts;
        if let Some(plan_ns) = report.plan_ns {
            LoopStats::record(&mut st.plan, plan_ns as i64);
            if report.fallback {
                st.plan_fallbacks += 1;
            }
        }
        let t = &mut ws.telemetry;
        t.tick = st.ticks;
        t.state_seq = ws.cmd.state_seq;
        times.fill(t);
        t.loop_allocations = self.alloc_base.map_or(0, |(a0, _)| {
            (gaitd_rt::alloc::counts().0.saturating_sub(a0)).min(u32::MAX as u64) as u32
        });
        t.missed_deadlines = st.missed_deadlines;
        t.stale_state_ticks = st.stale_state_ticks;
        t.rejects = st.rejects;
        // To the telemetry thread: a full queue is counted, never waited for.
        self.telemetry.push(t);
        if times.deadline_ns > 0 {
            LoopStats::record(&mut st.wake_latency, t.wake_latency_ns);
        }
        if st.ticks > 0 {
            LoopStats::record(&mut st.period, t.period_ns);
        }
        LoopStats::record(&mut st.compute, t.compute_ns);
        if have_state {
            LoopStats::record(&mut st.state_to_cmd, t.state_to_cmd_ns);
        }
        st.ticks += 1;
        st.last_ns = times.sent_ns;
        ws.prev_wake_ns = times.woke_ns;
        let hb = &self.heartbeat;
        if have_state {
            hb.set_ready();
        }
        hb.set(status_slot::TICKS, st.ticks);
        hb.set(status_slot::CONTROLLER_STATE, t.controller_state as u64);
        hb.set(status_slot::MISSED_DEADLINES, st.missed_deadlines);
        hb.set(status_slot::REJECTS, st.rejects.iter().map(|&r| r as u64).sum());
        hb.set(status_slot::STALE_TICKS, st.stale_state_ticks);
        hb.set(status_slot::PLAN_FALLBACKS, st.plan_fallbacks);
        hb.set(status_slot::LOOP_ALLOCATIONS, t.loop_allocations as u64);
        // Count from a while after the first state: iceoryx2 allocates when a port connects to
        // a newly started peer (never per message), which a simulator starting after the
        // controller finishes within its first ticks.
        if self.alloc_base.is_some() {
            st.counted_ticks += 1;
        } else if have_state {
            self.ticks_with_state += 1;
            if self.ticks_with_state >= self.cfg.alloc_count_after_ticks {
                self.alloc_base = Some(gaitd_rt::alloc::counts());
                gaitd_rt::alloc::trace_next(self.cfg.alloc_traces);
                gaitd_rt::alloc::arm(true);
            }
        }
    }

    /// Sends damping for a few ticks so the robot sits down softly, whatever happens next.
    fn shutdown_damping(&mut self, mut schedule: Option<&mut Schedule>) -> Result<(), HostError> {
        for _ in 0..self.cfg.shutdown_damping_ticks {
            match schedule.as_deref_mut() {
                Some(s) => {
                    s.wait();
                }
                None => std::thread::sleep(Duration::from_nanos(self.cfg.period_ns)),
            }
            damping(&mut self.ws.cmd, self.cfg.damping_kd);
            let state = self.ws.rx.state.get();
            self.ports.send(&mut self.ws.cmd, state, self.cfg.damping_kd)?;
        }
        Ok(())
    }
}
