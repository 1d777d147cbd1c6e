//! The simulator side of the wire: steps the Go1 environment and exchanges messages, either in
//! lockstep (one tick per command) or paced to the wall clock like the real robot.
//!
//! # One controller at a time
//!
//! The first valid LowCmd makes its session the controller's. While that controller is live,
//! a LowCmd of any other session (a second controller on the prefix) is rejected and counted
//! as `foreign_session` ([`SeqTracker::set_current_live`]); once it is not, the next valid
//! LowCmd of a new session takes over, so a restarted daemon is followed. Live means:
//!
//! - real time: a command of the controller was accepted within `--cmd-timeout-ms` (sim
//!   time), i.e. the simulator still holds its command and has not damped for lack of one;
//! - lockstep: the controller answered the previous state and the state awaiting an answer
//!   went out less than [`LOCKSTEP_RESEND_NS`] ago; from the first re-send on (the call for a
//!   controller that (re)connected) any session may answer.
//!
//! A single controller never changes session, so none of this touches its run (lockstep
//! episode logs stay byte-identical).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::anyhow;
use gaitd_ipc::{Ipc, Listener, Notifier, Publisher, Subscriber, Wake};
use gaitd_rt::{monotonic_ns, sleep_until};
use gaitd_schema::validate::{accept, SeqEvent};
use gaitd_schema::{LowCmd, LowState, Message, OperatorCmd, SeqTracker, SimTruth};
use gaitd_service::Heartbeat;
use gaitd_sim::env::Go1Env;
use gaitd_sim::episode_log::EpisodeLog;
use gaitd_sim::model::Go1Model;
use gaitd_sim::scenario::Scenario;

use crate::summary::Summary;
use crate::{fail, Cli, Failure};
use gaitd_service::RealtimeConfig;

/// How many published states are remembered to judge command lateness.
const STATE_TIMES: usize = 64;
/// Lockstep: a state without an answer for this long is published again (for a controller
/// that connected late), and from then on a new controller session may answer it.
pub const LOCKSTEP_RESEND_NS: u64 = 200_000_000;

struct Ports {
    state_pub: Publisher<LowState>,
    truth_pub: Publisher<SimTruth>,
    operator_pub: Option<Publisher<OperatorCmd>>,
    cmd_sub: Subscriber<LowCmd>,
    state_ready: Notifier,
    cmd_ready: Listener,
}

pub struct Bridge {
    env: Go1Env,
    scenario: Scenario,
    ports: Ports,
    log: Option<EpisodeLog>,
    state: LowState,
    truth: SimTruth,
    operator: OperatorCmd,
    cmd: LowCmd,
    cmd_seq: SeqTracker,
    /// (seq, wall ns) of recent states, for lateness.
    state_times: [(u64, u64); STATE_TIMES],
    tick: u64,
    next_push: usize,
    summary: Summary,
    // Real-time options.
    state_period_s: f64,
    cmd_timeout_s: f64,
    late_ns: u64,
    /// Proof of life for the supervisor thread (atomics only).
    pub heartbeat: Arc<Heartbeat>,
}

/// What each heartbeat status slot holds.
pub mod status_slot {
    pub const TICKS: usize = 0;
    pub const SIM_TIME_MS: usize = 1;
    pub const FALLEN: usize = 2;
}

impl Bridge {
    pub fn new(cli: &Cli, scenario: &Scenario, model: Arc<Go1Model>, ipc: &Ipc) -> Result<Self, Failure> {
        let session = gaitd_ipc::new_session_id();
        let ipc_err = |e: gaitd_ipc::IpcError| fail(3)(e.into());
        let ports = Ports {
            state_pub: ipc.publisher(session).map_err(ipc_err)?,
            truth_pub: ipc.publisher(session).map_err(ipc_err)?,
            operator_pub: if cli.no_operator {
                None
            } else {
                Some(ipc.publisher(session).map_err(ipc_err)?)
            },
            cmd_sub: ipc.subscriber().map_err(ipc_err)?,
            state_ready: ipc.notifier(Wake::State).map_err(ipc_err)?,
            cmd_ready: ipc.listener(Wake::Cmd).map_err(ipc_err)?,
        };
        let mass = model.total_mass();
        let env = Go1Env::new(model, scenario.env_config());
        let log = match &cli.log {
            Some(p) => Some(
                EpisodeLog::create(p).map_err(|e| fail(2)(anyhow!("episode log {}: {e}", p.display())))?,
            ),
            None => None,
        };
        let control_dt = env.control_dt();
        Ok(Bridge {
            env,
            scenario: scenario.clone(),
            ports,
            log,
            state: LowState::empty(session),
            truth: SimTruth::empty(session),
            operator: OperatorCmd::empty(session),
            cmd: LowCmd::empty(0),
            cmd_seq: SeqTracker::new(),
            state_times: [(0, 0); STATE_TIMES],
            tick: 0,
            next_push: 0,
            summary: Summary::new(cli.lockstep, mass, control_dt),
            state_period_s: 1.0 / cli.state_rate_hz,
            cmd_timeout_s: cli.cmd_timeout_ms * 1e-3,
            late_ns: (cli.late_ms * 1e6) as u64,
            heartbeat: Arc::new(Heartbeat::new()),
        })
    }

    fn publish_state(&mut self) -> Result<u64, Failure> {
        self.env.fill_state(&mut self.state);
        let seq = self
            .ports
            .state_pub
            .publish(&mut self.state)
            .map_err(|e| fail(1)(e.into()))?;
        self.state_times[(seq as usize) % STATE_TIMES] = (seq, self.state.header.stamp_ns);
        self.ports.state_ready.notify().map_err(|e| fail(1)(e.into()))?;
        Ok(seq)
    }

    fn publish_operator(&mut self) -> Result<(), Failure> {
        let Some(p) = self.ports.operator_pub.as_mut() else {
            return Ok(());
        };
        let header = self.operator.header;
        self.operator = self.scenario.command_at(self.env.time());
        self.operator.header = header;
        p.publish(&mut self.operator).map_err(|e| fail(1)(e.into()))?;
        Ok(())
    }

    /// Pushes whose start time has come.
    fn apply_pushes(&mut self) {
        while let Some(p) = self.scenario.pushes.get(self.next_push) {
            if p.t > self.env.time() {
                break;
            }
            self.env.apply_push(p.force, p.duration_s);
            self.next_push += 1;
        }
    }

    /// End of a control tick: truth out, log row, summary.
    fn end_tick(&mut self) -> Result<(), Failure> {
        self.tick += 1;
        self.env.fill_truth(&mut self.truth);
        self.heartbeat.set(status_slot::TICKS, self.tick);
        self.heartbeat
            .set(status_slot::SIM_TIME_MS, (self.truth.sim_time_s * 1e3) as u64);
        self.heartbeat.set(status_slot::FALLEN, self.truth.fallen as u64);
        let _ = self.ports.truth_pub.publish(&mut self.truth);
        self.summary.record_tick(&self.truth);
        if let Some(log) = self.log.as_mut() {
            self.env.fill_state(&mut self.state);
            log.record(self.tick, &self.state, &self.cmd, &self.truth)
                .map_err(|e| fail(1)(anyhow!("writing the episode log: {e}")))?;
        }
        Ok(())
    }

    /// Takes the queued commands (a bounded, fair drain); returns the newest valid one's state_seq. `controller_live`:
    /// the current controller was heard recently (see the module docs), so a command of another
    /// session is rejected.
    fn receive_commands(&mut self, controller_live: bool) -> Option<u64> {
        self.cmd_seq.set_current_live(controller_live);
        let mut newest = None;
        let (seq, summary, cmd) = (&mut self.cmd_seq, &mut self.summary, &mut self.cmd);
        self.ports
            .cmd_sub
            .drain(gaitd_ipc::MAX_DRAIN, |msg| match accept(&msg, seq) {
                Ok(event) => {
                    if event == SeqEvent::NewSession {
                        tracing::info!(
                            "controller session {:#018x} took over (the previous one went quiet)",
                            msg.header.session
                        );
                    }
                    summary.commands += 1;
                    *cmd = msg;
                    newest = Some(msg.state_seq);
                    // Just heard: the rest of this batch may not take over.
                    seq.set_current_live(true);
                }
                Err(r) => summary.rejects[r.reason() as usize] += 1,
            });
        newest
    }

    pub fn run_lockstep(&mut self, shutdown: &AtomicBool, timeout_s: f64) -> Result<(), Failure> {
        let timeout_ns = (timeout_s * 1e9) as u64;
        let started = monotonic_ns();
        while self.env.time() < self.scenario.duration_s - 0.5 * self.env.control_dt() {
            self.publish_operator()?;
            let first_seq = self.publish_state()?;
            let wait_start = monotonic_ns();
            let mut last_publish = wait_start;
            loop {
                if shutdown.load(Ordering::Relaxed) {
                    self.summary.wall_s = (monotonic_ns() - started) as f64 * 1e-9;
                    return Ok(());
                }
                self.ports
                    .cmd_ready
                    .wait(Duration::from_millis(20))
                    .map_err(|e| fail(1)(e.into()))?;
                self.heartbeat.beat();
                // The controller that answered the previous state is live until the re-send.
                let live = monotonic_ns() - wait_start < LOCKSTEP_RESEND_NS;
                if self.receive_commands(live).is_some_and(|s| s >= first_seq) {
                    break;
                }
                let now = monotonic_ns();
                if now - wait_start > timeout_ns {
                    return Err(fail(1)(anyhow!(
                        "lockstep: no command for {timeout_s} s at tick {} (is gaitd running with --lockstep and the same prefix?)",
                        self.tick
                    )));
                }
                // A controller that connected late gets the state again (same physics, new seq).
                if now - last_publish > LOCKSTEP_RESEND_NS {
                    self.publish_state()?;
                    last_publish = now;
                }
            }
            self.env.set_command(&self.cmd);
            self.apply_pushes();
            self.env.step_tick();
            self.end_tick()?;
        }
        self.summary.wall_s = (monotonic_ns() - started) as f64 * 1e-9;
        Ok(())
    }

    /// Steps in real time on this thread after giving it `rt` (lockstep never gets a real-time
    /// policy: it runs flat out and would starve the machine).
    pub fn run_realtime(&mut self, shutdown: &AtomicBool, rt: &RealtimeConfig) -> Result<(), Failure> {
        let report = gaitd_service::realtime::apply(rt);
        report.log();
        self.summary.realtime = report.summary();
        gaitd_rt::tighten_timer_slack();
        let dt = self.env.physics_dt();
        let dt_ns = (dt * 1e9) as u64;
        let substeps = self.env.substeps() as u64;
        let start = monotonic_ns();
        let mut k: u64 = 0;
        let mut next_state_t = 0.0;
        let mut last_cmd_t: Option<f64> = None;
        let mut got_cmd_this_tick = false;
        let mut damped = true;
        self.publish_operator()?;
        while self.env.time() < self.scenario.duration_s - 0.5 * dt && !shutdown.load(Ordering::Relaxed) {
            let due = start + (k + 1) * dt_ns;
            let now = monotonic_ns();
            if now < due {
                sleep_until(due);
            } else if now > due + 10 * dt_ns {
                self.summary.overruns += 1;
            }
            // Live while its last command is held, the same test as the damping timeout below.
            let live = last_cmd_t.is_some_and(|t| self.env.time() - t <= self.cmd_timeout_s);
            if let Some(seq) = self.receive_commands(live) {
                let (s, t) = self.state_times[(seq as usize) % STATE_TIMES];
                if s == seq && monotonic_ns().saturating_sub(t) > self.late_ns {
                    self.summary.late_commands += 1;
                }
                self.env.set_command(&self.cmd);
                last_cmd_t = Some(self.env.time());
                got_cmd_this_tick = true;
                damped = false;
            }
            if let Some(t) = last_cmd_t {
                if !damped && self.env.time() - t > self.cmd_timeout_s {
                    // The controller went quiet: hold was tried, now make the robot safe.
                    self.env.set_damping(gaitd_sim::DEFAULT_DAMPING_KD);
                    damped = true;
                    self.summary.damping_timeouts += 1;
                }
            }
            self.apply_pushes();
            self.env.step_substep();
            self.heartbeat.beat();
            k += 1;
            if self.env.time() + 1e-9 >= next_state_t {
                self.publish_state()?;
                next_state_t += self.state_period_s;
            }
            if k.is_multiple_of(substeps) {
                if last_cmd_t.is_some() && !got_cmd_this_tick {
                    self.summary.missing_command_ticks += 1;
                }
                got_cmd_this_tick = false;
                self.publish_operator()?;
                self.end_tick()?;
            }
        }
        self.summary.wall_s = (monotonic_ns() - start) as f64 * 1e-9;
        Ok(())
    }

    /// Closes the episode log (renaming it into place).
    pub fn finish(&mut self) -> Result<(), Failure> {
        self.summary.sim_s = self.env.time();
        self.summary.energy_j = self.env.energy().energy_j();
        if let Some(log) = self.log.take() {
            log.finish()
                .map_err(|e| fail(1)(anyhow!("closing the episode log: {e}")))?;
        }
        Ok(())
    }

    pub fn summary(&self) -> String {
        self.summary.render(self.tick)
    }
}
