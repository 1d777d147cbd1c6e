//! The control loop: LowState in → validate → controller → LowCmd out, once per tick, with
//! telemetry published beside it. Everything is created before the first tick; the tick
//! itself only reads, computes and sends.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use gaitd_service::Heartbeat;

use gaitd_ipc::{Ipc, IpcError, Listener, Notifier, Publisher, Subscriber, Wake};
use gaitd_schema::validate::{accept, SeqEvent};
use gaitd_schema::{operator_mode, LowCmd, LowState, Message, OperatorCmd, SeqTracker, Telemetry};

use crate::config::{Clocking, Config, Mode};
use crate::controller::{damping, enforce_limits, limit_torque, StandController, TickInput};
use crate::learned::{Learned, LearnedError};
use crate::observers::TelemetrySink;
use crate::stats::LoopStats;
use crate::timer::{monotonic_ns, Schedule, TickTimes};
use gaitd_planner::Fallback;

/// Limits on how long the loop runs (for demos and tests); `None` runs until a signal.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunLimits {
    pub max_ticks: Option<u64>,
    pub max_duration: Option<Duration>,
}

/// Samples read per topic and tick: a publisher that floods cannot stretch the tick (each of
/// the up to 4 publishers has a queue of 1, so 16 leaves room for them refilling while read).
const MAX_READS_PER_TICK: usize = 16;

/// Plans run at start-up for a fixed budget under the real-time clock, to measure what the
/// pieces of a plan cost before the first deadline check relies on it.
const WARM_UP_PLANS: usize = 30;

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

/// The robot-facing ports, created once. Observer-facing ones belong to the telemetry
/// thread ([`TelemetrySink`]).
struct Ports {
    state_sub: Subscriber<LowState>,
    operator_sub: Subscriber<OperatorCmd>,
    cmd_pub: Publisher<LowCmd>,
    cmd_ready: Notifier,
    state_ready: Listener,
}

impl Ports {
    /// The last step of every command: torque-limited at the state it answers (when there is
    /// one), stamped with that state's sequence number, published and announced.
    fn send(&mut self, cmd: &mut LowCmd, state: Option<&LowState>) -> Result<(), IpcError> {
        if let Some(s) = state {
            limit_torque(cmd, s);
        }
        cmd.state_seq = state.map_or(0, |s| s.header.seq);
        self.cmd_pub.publish(cmd)?;
        self.cmd_ready.notify()
    }
}

/// One loop's mutable data, preallocated (the mjData of the daemon).
struct Workspace {
    state: LowState,
    state_seq: SeqTracker,
    operator: OperatorCmd,
    operator_seq: SeqTracker,
    stale_ticks: u32,
    cmd: LowCmd,
    telemetry: Telemetry,
    stats: LoopStats,
    prev_wake_ns: u64,
}

impl Workspace {
    /// Whether any valid state was ever accepted (the tracker remembers the last one).
    fn have_state(&self) -> bool {
        self.state_seq.last().is_some()
    }
}

pub struct ControlLoop {
    cfg: Config,
    ports: Ports,
    controller: StandController,
    /// The policy or planner (every mode but `stand`).
    learned: Option<Learned>,
    /// A learned controller is driving the robot.
    walking: bool,
    ws: Workspace,
    telemetry: TelemetrySink,
    /// Allocation counts when counting started (one second after the first state); None
    /// before.
    alloc_base: Option<(u64, u64)>,
    ticks_with_state: u64,
    /// Proof of life and status for the supervisor thread (atomics only).
    heartbeat: Arc<Heartbeat>,
}

impl ControlLoop {
    /// Opens every service (a schema mismatch fails here, at start-up) and allocates all state.
    /// `learned` is required by every mode but `stand` (see `Learned::new`).
    pub fn new(cfg: Config, ipc: &Ipc, learned: Option<Learned>) -> Result<Self, IpcError> {
        let session = gaitd_ipc::new_session_id();
        let ports = Ports {
            state_sub: ipc.subscriber()?,
            operator_sub: ipc.subscriber()?,
            cmd_pub: ipc.publisher(session)?,
            cmd_ready: ipc.notifier(Wake::Cmd)?,
            state_ready: ipc.listener(Wake::State)?,
        };
        let telemetry = TelemetrySink::start(ipc.prefix(), session)?;
        let mut operator = OperatorCmd::empty(0);
        operator.mode = operator_mode::STAND;
        let now = monotonic_ns();
        let ws = Workspace {
            state: LowState::empty(0),
            state_seq: SeqTracker::new(),
            operator,
            operator_seq: SeqTracker::new(),
            stale_ticks: 0,
            cmd: LowCmd::empty(session),
            telemetry: Telemetry::empty(session),
            stats: LoopStats::new(now),
            prev_wake_ns: now,
        };
        let controller = StandController::new(&cfg);
        let mut this = ControlLoop {
            cfg,
            ports,
            controller,
            learned,
            walking: false,
            ws,
            telemetry,
            alloc_base: None,
            ticks_with_state: 0,
            heartbeat: Arc::new(Heartbeat::new()),
        };
        // The first publish on a thread sets up its sample-handle pool (gaitd-ipc): do it
        // here, with a damping command (what the first tick sends anyway).
        damping(&mut this.ws.cmd, this.cfg.damping_kd);
        this.ports.cmd_pub.publish(&mut this.ws.cmd)?;
        Ok(this)
    }

    /// Sizes the planner's budget (calibration) or warms it up before the first tick; call it
    /// on the control thread after its real-time set-up. Returns the planner's description,
    /// or None without a planner.
    pub fn prepare_planner(&mut self) -> Result<Option<String>, LearnedError> {
        let Some(l) = self.learned.as_mut() else {
            return Ok(None);
        };
        if !l.plans() {
            return Ok(None);
        }
        let realtime = self.cfg.clocking == Clocking::Realtime;
        if self.cfg.planner.calibrates(realtime) {
            l.calibrate(self.cfg.period_ns(), self.cfg.planner.calibration_share())?;
        } else if realtime {
            l.warm_up(WARM_UP_PLANS);
        }
        self.ws.telemetry.plan_budget = l.budget_array();
        let d = l.describe();
        self.ws.stats.planner = d.clone();
        Ok(Some(d))
    }

    pub fn stats(&self) -> &LoopStats {
        &self.ws.stats
    }

    pub fn learned(&self) -> Option<&Learned> {
        self.learned.as_ref()
    }

    /// The loop's heartbeat: it beats every pass and turns ready with the first valid state.
    pub fn heartbeat(&self) -> Arc<Heartbeat> {
        Arc::clone(&self.heartbeat)
    }

    /// Runs until `shutdown` is set or a limit is reached, then sends damping and returns.
    pub fn run(&mut self, shutdown: &AtomicBool, limits: RunLimits) -> Result<(), IpcError> {
        gaitd_ipc::tighten_timer_slack();
        let start = monotonic_ns();
        self.ws.stats.started_ns = start;
        self.ws.stats.last_ns = start;
        let end_ns = limits.max_duration.map(|d| start + d.as_nanos() as u64);
        let result = self.run_loop(shutdown, limits, start, end_ns);
        crate::alloc_count::arm(false);
        self.update_alloc_stats();
        let sink = self.telemetry.stop();
        self.ws.stats.telemetry_dropped = self.telemetry.dropped() as u64 + sink.publish_errors;
        result
    }

    fn update_alloc_stats(&mut self) {
        let Some((a0, f0)) = self.alloc_base else {
            return;
        };
        let (a, f) = crate::alloc_count::counts();
        self.ws.stats.loop_allocations = a - a0;
        self.ws.stats.loop_frees = f - f0;
    }

    fn run_loop(
        &mut self,
        shutdown: &AtomicBool,
        limits: RunLimits,
        start: u64,
        end_ns: Option<u64>,
    ) -> Result<(), IpcError> {
        let done = |ws: &Workspace| {
            shutdown.load(Ordering::Relaxed)
                || limits.max_ticks.is_some_and(|n| ws.stats.ticks >= n)
                || end_ns.is_some_and(|e| monotonic_ns() >= e)
        };
        match self.cfg.clocking {
            Clocking::Realtime => {
                let mut schedule = Schedule::starting_at(start + self.cfg.period_ns(), self.cfg.period_ns());
                while !done(&self.ws) {
                    let wake = schedule.wait();
                    self.ws.stats.missed_deadlines += wake.skipped;
                    self.receive_state();
                    self.tick(wake.woke_ns, wake.deadline_ns, schedule.period_ns())?;
                    self.heartbeat.beat();
                }
                self.shutdown_damping(Some(&mut schedule))
            }
            Clocking::Lockstep => {
                while !done(&self.ws) {
                    // Events can be missed across a peer restart, so poll the state too.
                    self.ports.state_ready.wait(Duration::from_millis(50))?;
                    if self.receive_state() {
                        let now = monotonic_ns();
                        self.tick(now, 0, 0)?;
                    }
                    self.heartbeat.beat();
                }
                self.shutdown_damping(None)
            }
        }
    }

    /// Drains the state subscriber, at most [`MAX_READS_PER_TICK`] samples; true if a new valid
    /// state arrived.
    fn receive_state(&mut self) -> bool {
        let mut fresh = false;
        for _ in 0..MAX_READS_PER_TICK {
            match self.ports.state_sub.try_recv() {
                Ok(Some(msg)) => match accept(&msg, &mut self.ws.state_seq) {
                    Ok(ev) => {
                        if ev == SeqEvent::NewSession {
                            self.ws.stats.peer_restarts += 1;
                        }
                        self.ws.state = msg;
                        fresh = true;
                    }
                    Err(r) => self.ws.stats.reject(r.reason()),
                },
                Ok(None) => break,
                // A broken connection is a missing state, handled by the stale counter.
                Err(_) => break,
            }
        }
        if fresh {
            self.ws.stale_ticks = 0;
        } else {
            self.ws.stale_ticks = self.ws.stale_ticks.saturating_add(1);
        }
        fresh
    }

    fn receive_operator(&mut self) {
        for _ in 0..MAX_READS_PER_TICK {
            let Ok(Some(msg)) = self.ports.operator_sub.try_recv() else {
                break;
            };
            match accept(&msg, &mut self.ws.operator_seq) {
                Ok(_) => self.ws.operator = msg,
                Err(r) => self.ws.stats.reject(r.reason()),
            }
        }
    }

    /// One control step after the state was read. `deadline_ns`/`period_ns` are 0 in lockstep.
    fn tick(&mut self, woke_ns: u64, deadline_ns: u64, period_ns: u64) -> Result<(), IpcError> {
        self.receive_operator();
        let ws = &mut self.ws;
        let have_state = ws.have_state();

        if have_state && ws.stale_ticks > 0 {
            ws.stats.stale_state_ticks += 1;
        }
        let input = TickInput {
            state: have_state.then_some(&ws.state),
            stale_ticks: ws.stale_ticks,
            operator_mode: ws.operator.mode,
        };
        self.controller.tick(&input, &mut ws.cmd);
        let stand_code = self.controller.state_code();
        let mut plan = None;
        if let Some(l) = self.learned.as_mut() {
            use gaitd_schema::controller_state as cs;
            let healthy = have_state && matches!(stand_code, cs::STANDING | cs::STANDING_UP);
            if healthy {
                l.observe(&ws.state, &ws.operator);
                let plan_deadline = if period_ns > 0 {
                    deadline_ns + period_ns - self.cfg.plan_margin_us as u64 * 1000
                } else {
                    0
                };
                match self.cfg.mode {
                    Mode::Shadow => plan = Some(l.plan(plan_deadline)),
                    Mode::Mppi | Mode::Policy => {
                        let walk = ws.operator.mode == gaitd_schema::operator_mode::WALK
                            && (stand_code == cs::STANDING || self.walking);
                        if walk {
                            let a = if self.cfg.mode == Mode::Mppi {
                                let out = l.plan(plan_deadline);
                                plan = Some(out);
                                out.action
                            } else {
                                l.policy()
                            };
                            l.command(&a, &mut ws.cmd);
                            enforce_limits(&mut ws.cmd, self.cfg.damping_kd);
                            self.walking = true;
                        } else if self.walking {
                            // Back to standing: rise again from wherever walking left the legs.
                            self.walking = false;
                            self.controller.resume_from(&ws.state);
                            self.controller.tick(&input, &mut ws.cmd);
                        }
                    }
                    Mode::Stand => {}
                }
                l.sent(&ws.cmd);
            } else if self.walking || ws.stale_ticks == self.cfg.stale_ticks_to_damp {
                self.walking = false;
                l.reset();
            }
        }
        self.ports.send(&mut ws.cmd, have_state.then_some(&ws.state))?;
        let sent_ns = ws.cmd.header.stamp_ns;
        let late = period_ns > 0 && sent_ns > deadline_ns + period_ns;
        if late {
            ws.stats.missed_deadlines += 1;
        }

        let t = &mut ws.telemetry;
        t.tick = ws.stats.ticks;
        t.state_seq = ws.cmd.state_seq;
        TickTimes {
            woke_ns,
            deadline_ns,
            prev_wake_ns: ws.prev_wake_ns,
            sent_ns,
            state_stamp_ns: have_state.then_some(ws.state.header.stamp_ns),
        }
        .fill(t);
        t.plan_ns = 0;
        t.plan_slack_ns = 0;
        t.plan_iterations = 0;
        t.plan_fallback = 0;
        if let Some(l) = &self.learned {
            t.gait = l.gait();
            t.gait_freq_hz = l.freq_hz();
            t.plan_action = l.proposed;
            if let Some(r) = &plan {
                let plan_ns = r.timings.total_ns;
                t.plan_ns = plan_ns as i64;
                t.plan_slack_ns = r.slack_ns;
                t.plan_iterations = r.iterations;
                t.plan_fallback = r.fallback.code();
                t.plan_best_return = if r.best_return.is_finite() {
                    r.best_return
                } else {
                    0.0
                };
                t.plan_mean_return = if r.elite_return.is_finite() {
                    r.elite_return
                } else {
                    0.0
                };
                LoopStats::record(&mut ws.stats.plan, plan_ns as i64);
                if r.fallback != Fallback::None {
                    ws.stats.plan_fallbacks += 1;
                }
            }
        }
        let (allocs, frees) = crate::alloc_count::counts();
        t.loop_allocations = self
            .alloc_base
            .map_or(0, |(a0, f0)| (allocs + frees).saturating_sub(a0 + f0) as u32);
        t.missed_deadlines = ws.stats.missed_deadlines;
        t.stale_state_ticks = ws.stats.stale_state_ticks;
        t.rejects = ws.stats.rejects;
        t.controller_state = if self.walking {
            gaitd_schema::controller_state::WALKING
        } else {
            self.controller.state_code()
        };
        // To the telemetry thread: a full queue is counted, never waited for.
        self.telemetry.push(t);

        let st = &mut ws.stats;
        if deadline_ns > 0 {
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
        st.last_ns = sent_ns;
        ws.prev_wake_ns = woke_ns;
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
        // Count from one second after the first state. iceoryx2 allocates when a port connects
        // to a newly started peer (never per message), and a simulator starting after the
        // daemon finishes creating its ports within its first ticks.
        if self.alloc_base.is_some() {
            st.counted_ticks += 1;
        } else if have_state {
            self.ticks_with_state += 1;
            if self.ticks_with_state >= self.cfg.rate_hz as u64 {
                self.alloc_base = Some(crate::alloc_count::counts());
                crate::alloc_count::arm(true);
            }
        }
        Ok(())
    }

    /// Sends damping for a few ticks so the robot sits down softly, whatever happens next.
    fn shutdown_damping(&mut self, schedule: Option<&mut Schedule>) -> Result<(), IpcError> {
        let n = self.cfg.shutdown_damping_ticks;
        let mut schedule = schedule;
        for _ in 0..n {
            if let Some(s) = schedule.as_deref_mut() {
                s.wait();
            } else {
                std::thread::sleep(Duration::from_nanos(self.cfg.period_ns()));
            }
            damping(&mut self.ws.cmd, self.cfg.damping_kd);
            let state = self.ws.have_state().then_some(&self.ws.state);
            self.ports.send(&mut self.ws.cmd, state)?;
        }
        Ok(())
    }
}
