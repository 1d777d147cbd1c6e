//! The observer: a thread with its own ports that records every telemetry message, every
//! LowCmd and the simulator's LowStates for the whole run, and judges each command against
//! the state it answers (the limits check). The main thread reads the records under a lock.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use gaitd_host::SESSION_TAKEOVER_NS;
use gaitd_ipc::Ipc;
use gaitd_schema::{LowCmd, LowState, Telemetry, Validate};

use crate::limits::{all_damping, check_command};

/// Sim states kept for lookups by sequence number (about 8 s at 1 kHz).
const RING: usize = 8192;
/// Polling period of the observer, ns.
const POLL_NS: u64 = 400_000;
/// How long a command waits for the state it answers to show up, ns.
const PENDING_NS: u64 = 50_000_000;

/// What the suite is doing, stamped on every recorded command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Phase {
    #[default]
    Setup,
    Stand,
    /// The planner's (or policy's) WALK: the limits provocation.
    Walk,
    Faults,
}

/// One received LowCmd, compact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CmdRec {
    pub session: u64,
    pub seq: u64,
    pub stamp_ns: u64,
    pub state_seq: u64,
    pub all_damping: bool,
    pub valid: bool,
    pub phase: Phase,
}

/// The limits tally over a set of commands.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LimitsTally {
    pub checked: u64,
    /// Commands with at least one servo joint.
    pub servo: u64,
    /// Servo commands whose answered state was found (the torque rule applied).
    pub servo_matched: u64,
    /// Servo commands whose state the observer never read, though its sequence number lies
    /// between states it did read: the 1-deep queue overwrote it while the observer was held
    /// off (a machine stall), so it existed but cannot be checked.
    pub servo_unseen: u64,
    pub violating: u64,
    /// Commands with a joint at ≥ 99 % of its torque limit (the clamp at work).
    pub at_limit: u64,
    pub examples: Vec<String>,
    pub worst_servo_ratio: f64,
    pub worst_servo_where: String,
    pub worst_damping_ratio: f64,
}

impl LimitsTally {
    fn add(&mut self, cmd: &LowCmd, state: Option<&LowState>, unseen: bool) {
        let r = check_command(cmd, state);
        self.checked += 1;
        if r.servo_joints > 0 {
            self.servo += 1;
            if state.is_some() {
                self.servo_matched += 1;
            } else if unseen {
                self.servo_unseen += 1;
            }
        }
        let worst = r
            .servo_ratio
            .map_or(0.0, |x| x.0)
            .max(r.damping_ratio.unwrap_or(0.0));
        if worst >= 0.99 {
            self.at_limit += 1;
        }
        if let Some((ratio, j)) = r.servo_ratio {
            if ratio > self.worst_servo_ratio {
                self.worst_servo_ratio = ratio;
                self.worst_servo_where = format!(
                    "joint {j}, command seq {} at state {}",
                    cmd.header.seq, cmd.state_seq
                );
            }
        }
        if let Some(d) = r.damping_ratio {
            self.worst_damping_ratio = self.worst_damping_ratio.max(d);
        }
        if !r.ok() {
            self.violating += 1;
            if self.examples.len() < 5 {
                self.examples.push(format!(
                    "command seq {} (session {:x}): {}",
                    cmd.header.seq,
                    cmd.header.session,
                    r.violations.join(", ")
                ));
            }
        }
    }
}

/// Per-session facts about the simulator's state stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateSession {
    pub session: u64,
    pub first_seq: u64,
    pub first_stamp_ns: u64,
    pub last_seq: u64,
    pub last_stamp_ns: u64,
    pub count: u64,
}

/// The simulator's valid states by sequence number. A copy of an old state (a replay sent
/// by the suite) or of the newest one is not recorded again, and, as in the daemon, a state
/// of another session is followed only once the current session has gone stale.
pub struct StateBook {
    ring: Vec<Option<LowState>>,
    pub sessions: Vec<StateSession>,
    /// Received states that failed validation (the suite's hostile ones among them).
    pub invalid: u64,
    /// Valid states that did not move the sequence forward (replays, repeats).
    pub not_forward: u64,
    /// Valid states of another session while the current one was live (a second publisher).
    pub foreign: u64,
}

impl Default for StateBook {
    fn default() -> Self {
        StateBook {
            ring: vec![None; RING],
            sessions: Vec::new(),
            invalid: 0,
            not_forward: 0,
            foreign: 0,
        }
    }
}

impl StateBook {
    /// Records `s` if it is valid and new; true if recorded.
    pub fn insert(&mut self, s: &LowState) -> bool {
        if s.validate().is_err() {
            self.invalid += 1;
            return false;
        }
        let h = s.header;
        match self.sessions.last_mut() {
            Some(cur) if cur.session == h.session => {
                if h.seq <= cur.last_seq {
                    self.not_forward += 1;
                    return false;
                }
                cur.last_seq = h.seq;
                cur.last_stamp_ns = h.stamp_ns;
                cur.count += 1;
            }
            // The daemon's rule: another session takes over only once the current one has
            // been silent for the takeover time (by the publishers' shared monotonic clock).
            Some(cur) if h.stamp_ns.saturating_sub(cur.last_stamp_ns) < SESSION_TAKEOVER_NS => {
                self.foreign += 1;
                return false;
            }
            _ => {
                if self.sessions.iter().any(|x| x.session == h.session) {
                    // An old session's state after a newer one started: a replay.
                    self.not_forward += 1;
                    return false;
                }
                self.sessions.push(StateSession {
                    session: h.session,
                    first_seq: h.seq,
                    first_stamp_ns: h.stamp_ns,
                    last_seq: h.seq,
                    last_stamp_ns: h.stamp_ns,
                    count: 1,
                });
            }
        }
        self.ring[(h.seq as usize) % RING] = Some(*s);
        true
    }

    /// The state with sequence number `seq` of the current session, if it was seen.
    pub fn get(&self, seq: u64) -> Option<&LowState> {
        let cur = self.sessions.last()?;
        self.ring[(seq as usize) % RING]
            .as_ref()
            .filter(|s| s.header.seq == seq && s.header.session == cur.session)
    }

    /// A state of the current session the observer skipped: `seq` lies between its first
    /// and last states, within the ring, and was never recorded.
    pub fn skipped(&self, seq: u64) -> bool {
        self.sessions.last().is_some_and(|cur| {
            seq > cur.first_seq
                && seq < cur.last_seq
                && seq + RING as u64 > cur.last_seq
                && self.get(seq).is_none()
        })
    }

    pub fn latest(&self) -> Option<&LowState> {
        self.get(self.sessions.last()?.last_seq)
    }

    pub fn current(&self) -> Option<&StateSession> {
        self.sessions.last()
    }
}

/// Everything recorded.
#[derive(Default)]
pub struct Shared {
    pub telemetry: Vec<Telemetry>,
    pub telemetry_invalid: u64,
    pub cmds: Vec<CmdRec>,
    pub states: StateBook,
    pub limits: LimitsTally,
    /// The same tally over the WALK phase only.
    pub limits_walk: LimitsTally,
    pub phase: Phase,
    pub error: Option<String>,
    /// Iterations of the observer loop (it is alive if this moves).
    pub iterations: u64,
}

impl Shared {
    /// The newest telemetry of `session`.
    pub fn last_telemetry(&self, session: u64) -> Option<&Telemetry> {
        self.telemetry.iter().rev().find(|t| t.header.session == session)
    }

    /// Telemetry of `session` with header stamps in [from_ns, to_ns].
    pub fn telemetry_between(&self, session: u64, from_ns: u64, to_ns: u64) -> Vec<Telemetry> {
        let start = self
            .telemetry
            .partition_point(|t| t.header.stamp_ns < from_ns.saturating_sub(1_000_000_000));
        self.telemetry[start..]
            .iter()
            .filter(|t| {
                t.header.session == session && t.header.stamp_ns >= from_ns && t.header.stamp_ns <= to_ns
            })
            .copied()
            .collect()
    }

    /// Telemetry sessions in order of appearance.
    pub fn telemetry_sessions(&self) -> Vec<u64> {
        let mut v: Vec<u64> = Vec::new();
        for t in &self.telemetry {
            if !v.contains(&t.header.session) {
                v.push(t.header.session);
            }
        }
        v
    }

    /// The command of `session` with header stamp `stamp_ns`, if it was received.
    pub fn cmd_at(&self, session: u64, stamp_ns: u64) -> Option<&CmdRec> {
        let i = self
            .cmds
            .partition_point(|c| c.stamp_ns < stamp_ns.saturating_sub(1_000_000_000));
        self.cmds[i..]
            .iter()
            .find(|c| c.session == session && c.stamp_ns == stamp_ns)
    }

    pub fn cmds_between(&self, from_ns: u64, to_ns: u64) -> impl Iterator<Item = &CmdRec> {
        let i = self
            .cmds
            .partition_point(|c| c.stamp_ns < from_ns.saturating_sub(1_000_000_000));
        self.cmds[i..]
            .iter()
            .filter(move |c| c.stamp_ns >= from_ns && c.stamp_ns <= to_ns)
    }
}

impl Shared {
    /// The recordings as CSV files in `dir` (telemetry.csv, commands.csv), for a person
    /// looking into a failed check.
    pub fn write_csv(&self, dir: &std::path::Path) -> std::io::Result<()> {
        use std::fmt::Write as _;
        let mut t = String::from(
            "session,seq,stamp_ns,tick,state_seq,controller_state,missed_deadlines,stale_state_ticks,period_ns,compute_ns,plan_ns,plan_iterations,plan_fallback,loop_allocations,rejects\n",
        );
        for x in &self.telemetry {
            let _ = writeln!(
                t,
                "{:x},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                x.header.session,
                x.header.seq,
                x.header.stamp_ns,
                x.tick,
                x.state_seq,
                x.controller_state,
                x.missed_deadlines,
                x.stale_state_ticks,
                x.period_ns,
                x.compute_ns,
                x.plan_ns,
                x.plan_iterations,
                x.plan_fallback,
                x.loop_allocations,
                x.rejects
                    .iter()
                    .map(|r| r.to_string())
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
        gaitd_service::files::write_atomic(&dir.join("telemetry.csv"), t.as_bytes())?;
        let mut c = String::from("session,seq,stamp_ns,state_seq,all_damping,valid,phase\n");
        for x in &self.cmds {
            let _ = writeln!(
                c,
                "{:x},{},{},{},{},{},{:?}",
                x.session, x.seq, x.stamp_ns, x.state_seq, x.all_damping as u8, x.valid as u8, x.phase
            );
        }
        gaitd_service::files::write_atomic(&dir.join("commands.csv"), c.as_bytes())
    }
}

pub struct Observer {
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Observer {
    /// Starts the thread; returns once its ports exist (so nothing published after this is
    /// missed).
    /// `fifo`: run the thread under SCHED_FIFO at this priority (with `--rt-priority`, so a
    /// real-time simulator does not starve it).
    pub fn start(prefix: &str, fifo: Option<i32>) -> Result<Observer> {
        let shared = Arc::new(Mutex::new(Shared::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let (sh, st, p) = (Arc::clone(&shared), Arc::clone(&stop), prefix.to_string());
        let thread = std::thread::Builder::new()
            .name("observer".into())
            .spawn(move || {
                if let Some(prio) = fifo {
                    let param = libc::sched_param { sched_priority: prio };
                    // SAFETY: sets the calling thread's own policy.
                    let rc = unsafe {
                        libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param)
                    };
                    if rc != 0 {
                        let _ = ready_tx.send(Err(format!(
                            "SCHED_FIFO {prio} for the observer: {}",
                            std::io::Error::from_raw_os_error(rc)
                        )));
                        return;
                    }
                }
                if let Err(e) = observe(&p, &sh, &st, &ready_tx) {
                    let msg = format!("{e:#}");
                    let _ = ready_tx.send(Err(msg.clone()));
                    lock(&sh).error = Some(msg);
                }
            })
            .context("starting the observer thread")?;
        match ready_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(())) => Ok(Observer {
                shared,
                stop,
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(anyhow!("observer: {e}")),
            Err(_) => Err(anyhow!("observer: its ports did not open within 30 s")),
        }
    }

    pub fn with<R>(&self, f: impl FnOnce(&Shared) -> R) -> R {
        f(&lock(&self.shared))
    }

    pub fn set_phase(&self, p: Phase) {
        lock(&self.shared).phase = p;
    }

    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Observer {
    fn drop(&mut self) {
        self.stop();
    }
}

/// A poisoned lock still holds valid records (the observer never panics mid-update by
/// design; if it did, the data up to then is still what was seen).
fn lock(m: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn observe(
    prefix: &str,
    shared: &Mutex<Shared>,
    stop: &AtomicBool,
    ready: &std::sync::mpsc::Sender<Result<(), String>>,
) -> Result<()> {
    let ipc = Ipc::new(prefix, "gaitd-readiness-observer")?;
    let telemetry_sub = ipc.subscriber::<Telemetry>()?;
    let cmd_sub = ipc.subscriber::<LowCmd>()?;
    let state_sub = ipc.subscriber::<LowState>()?;
    let _ = ready.send(Ok(()));
    gaitd_rt::tighten_timer_slack();
    let mut pending: VecDeque<(LowCmd, Phase)> = VecDeque::new();
    let mut states: Vec<LowState> = Vec::with_capacity(64);
    let mut cmds: Vec<LowCmd> = Vec::with_capacity(64);
    let mut tele: Vec<Telemetry> = Vec::with_capacity(4096);
    let mut next = gaitd_rt::monotonic_ns();
    while !stop.load(Ordering::Relaxed) {
        // Polled on an absolute 400 µs grid rather than woken by events: states come at
        // least 0.76 ms apart and commands 3 ms apart into 1-deep queues, so each is read
        // before the next overwrites it, whether or not the simulator is there to notify.
        next += POLL_NS;
        let now = gaitd_rt::monotonic_ns();
        if next < now {
            next = now + POLL_NS;
        }
        gaitd_rt::sleep_until(next);
        // States first: a command received in this pass may answer one of them.
        while let Some(s) = state_sub.try_recv()? {
            states.push(s);
        }
        while let Some(c) = cmd_sub.try_recv()? {
            cmds.push(c);
        }
        while let Some(t) = telemetry_sub.try_recv()? {
            tele.push(t);
        }
        let now = gaitd_rt::monotonic_ns();
        let mut sh = lock(shared);
        sh.iterations += 1;
        record(&mut sh, &mut states, &mut tele, &mut cmds, &mut pending);
        pending = judge_pending(&mut sh, pending, now, stop.load(Ordering::Relaxed));
    }
    // Whatever is still pending is judged without its state.
    let mut sh = lock(shared);
    for (c, phase) in pending {
        let unseen = sh.states.skipped(c.state_seq);
        sh.limits.add(&c, None, unseen);
        if phase == Phase::Walk {
            sh.limits_walk.add(&c, None, unseen);
        }
    }
    Ok(())
}

/// Moves what one poll received into the shared records; each command also waits in
/// `pending` to be judged against its state.
fn record(
    sh: &mut Shared,
    states: &mut Vec<LowState>,
    tele: &mut Vec<Telemetry>,
    cmds: &mut Vec<LowCmd>,
    pending: &mut VecDeque<(LowCmd, Phase)>,
) {
    for s in states.drain(..) {
        sh.states.insert(&s);
    }
    for t in tele.drain(..) {
        if t.validate().is_err() {
            sh.telemetry_invalid += 1;
        }
        sh.telemetry.push(t);
    }
    let phase = sh.phase;
    for c in cmds.drain(..) {
        let valid = c.validate().is_ok();
        sh.cmds.push(CmdRec {
            session: c.header.session,
            seq: c.header.seq,
            stamp_ns: c.header.stamp_ns,
            state_seq: c.state_seq,
            all_damping: all_damping(&c),
            valid,
            phase,
        });
        pending.push_back((c, phase));
    }
}

/// Judges each pending command once its state is here, or after PENDING_NS without it (or
/// when `stopping`). Returns those still waiting.
fn judge_pending(
    sh: &mut Shared,
    mut pending: VecDeque<(LowCmd, Phase)>,
    now: u64,
    stopping: bool,
) -> VecDeque<(LowCmd, Phase)> {
    let mut keep = VecDeque::with_capacity(pending.len());
    while let Some((c, phase)) = pending.pop_front() {
        let state = if c.state_seq == 0 {
            None
        } else {
            sh.states.get(c.state_seq).copied()
        };
        let waited = now.saturating_sub(c.header.stamp_ns) > PENDING_NS;
        if state.is_some() || c.state_seq == 0 || waited || stopping {
            // A command cannot answer a state published after it.
            let state = state.filter(|s| s.header.stamp_ns <= c.header.stamp_ns);
            let unseen = state.is_none() && sh.states.skipped(c.state_seq);
            sh.limits.add(&c, state.as_ref(), unseen);
            if phase == Phase::Walk {
                sh.limits_walk.add(&c, state.as_ref(), unseen);
            }
        } else {
            keep.push_back((c, phase));
        }
    }
    keep
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Message;

    fn state(session: u64, seq: u64) -> LowState {
        let mut s = LowState::empty(session);
        s.header.seq = seq;
        s.header.stamp_ns = seq * 1000;
        for l in 0..4 {
            s.q[3 * l..3 * l + 3].copy_from_slice(&[0.0, 0.9, -1.8]);
        }
        s.temperature_c = [25.0; 12];
        s.imu_accel = [0.0, 0.0, 9.81];
        s
    }

    #[test]
    fn the_state_book_keeps_forward_states_only() {
        let mut b = StateBook::default();
        assert!(b.insert(&state(1, 5)));
        assert!(b.insert(&state(1, 6)));
        assert!(!b.insert(&state(1, 6)), "a repeat is not recorded");
        assert!(!b.insert(&state(1, 2)), "a replay is not recorded");
        let mut nan = state(1, 7);
        nan.dq[0] = f32::NAN;
        assert!(!b.insert(&nan));
        assert_eq!((b.invalid, b.not_forward), (1, 2));
        assert_eq!(b.latest().unwrap().header.seq, 6);
        assert!(b.get(5).is_some() && b.get(7).is_none());
        // A second publisher while the simulator is live is not followed.
        let mut other = state(3, 1);
        other.header.stamp_ns = 6000 + SESSION_TAKEOVER_NS - 1;
        assert!(!b.insert(&other));
        assert_eq!((b.foreign, b.latest().unwrap().header.session), (1, 1));
        // A restarted simulator: new session, numbers from 1, after the takeover time; the
        // old ones are not found.
        let mut restarted = state(2, 1);
        restarted.header.stamp_ns = 6000 + SESSION_TAKEOVER_NS;
        assert!(b.insert(&restarted));
        assert!(b.get(5).is_none());
        assert_eq!(b.get(1).unwrap().header.session, 2);
        assert!(!b.insert(&state(1, 8)), "the old session is over");
        assert_eq!(b.sessions.len(), 2);
        assert_eq!(b.current().unwrap().count, 1);
    }

    #[test]
    fn the_ring_forgets_states_older_than_its_size() {
        let mut b = StateBook::default();
        for seq in 1..=(RING as u64 + 10) {
            b.insert(&state(1, seq));
        }
        assert!(b.get(5).is_none());
        assert!(b.get(RING as u64 + 5).is_some());
    }

    #[test]
    fn a_state_between_two_read_ones_was_skipped_by_the_observer() {
        let mut b = StateBook::default();
        assert!(!b.skipped(2));
        for seq in [1, 2, 5, 6] {
            b.insert(&state(1, seq));
        }
        assert!(b.skipped(3) && b.skipped(4));
        // Read ones, the ends and beyond them were not skipped.
        for seq in [0, 1, 2, 6, 7, 100] {
            assert!(!b.skipped(seq), "{seq}");
        }
    }

    #[test]
    fn the_tally_counts_matched_servo_commands_and_examples() {
        let s = state(1, 3);
        let mut c = LowCmd::empty(9);
        c.mode = [gaitd_schema::motor_mode::SERVO; 12];
        c.q_des = s.q;
        c.kp = [80.0; 12];
        let mut t = LimitsTally::default();
        t.add(&c, Some(&s), false);
        t.add(&c, None, false);
        t.add(&c, None, true);
        c.q_des[0] = 0.5; // 40 N·m on a hip
        t.add(&c, Some(&s), false);
        assert_eq!((t.checked, t.servo, t.servo_matched, t.violating), (4, 4, 2, 1));
        assert_eq!(t.servo_unseen, 1);
        assert_eq!(t.examples.len(), 1);
        assert!((t.worst_servo_ratio - 40.0 / 23.7).abs() < 1e-4);
    }
}
