//! 5 `hostile_messages`: malformed and hostile LowStates (on a second publisher) and
//! OperatorCmds, each sent once and waited for until the daemon's reject counter for its
//! reason rises; at the end every counter must have risen by exactly the number sent of its
//! reason. The daemon keeps STANDING and answering the simulator meanwhile. Replayed and
//! repeated sequence numbers are sent while the simulator is paused (SIGSTOP): with a live
//! 1 kHz simulator, whether a copy of its newest state counts as "repeated" or "stale" is a
//! sub-millisecond race. Then a flood of bad states for 1 s.

use std::time::Duration;

use anyhow::{anyhow, Result};
use gaitd_schema::{
    controller_state as cs, LowState, Message, MessageKind, OperatorCmd, RejectReason, Telemetry,
    NUM_REJECT_REASONS, SCHEMA_VERSION,
};

use super::not_ready;
use crate::analysis::{misses, not_in_state, rate_stats, state_name, MissCause, RateStats};
use crate::cli::Check;
use crate::observer::Phase;
use crate::report::CheckResult;
use crate::suite::{Suite, STAND_BOUND};

/// How long one message may take to show up in the counters.
const COUNT_TIMEOUT: Duration = Duration::from_millis(500);
const FLOOD: Duration = Duration::from_secs(1);
/// The most samples one publisher gives one drain of the daemon (iceoryx2's borrow limit).
const FLOOD_SHARE: f64 = 2.0;

type Rejects = [u32; NUM_REJECT_REASONS];

fn delta(a: &Rejects, b: &Rejects) -> Rejects {
    let mut d = [0; NUM_REJECT_REASONS];
    for i in 0..NUM_REJECT_REASONS {
        d[i] = b[i].wrapping_sub(a[i]);
    }
    d
}

fn show(r: &Rejects) -> String {
    gaitd_schema::RejectCounts(r).to_string()
}

/// What each hostile message is.
struct Case {
    what: &'static str,
    reason: RejectReason,
}

struct Tally {
    sent: Rejects,
    not_counted: Vec<String>,
    latencies_ms: Vec<f64>,
}

impl Tally {
    fn new() -> Tally {
        Tally {
            sent: [0; NUM_REJECT_REASONS],
            not_counted: Vec::new(),
            latencies_ms: Vec::new(),
        }
    }
}

/// Sends with `send`, then waits until the daemon's counter for `case.reason` rises.
fn send_counted(
    s: &Suite,
    t: &mut Tally,
    case: &Case,
    send: impl FnOnce(&Suite) -> Result<()>,
) -> Result<()> {
    let session = s.session()?;
    let before = s.last_telemetry().ok_or_else(|| anyhow!("no telemetry"))?.rejects[case.reason as usize];
    let t0 = gaitd_rt::monotonic_ns();
    send(s)?;
    t.sent[case.reason as usize] += 1;
    let seen = s.wait_for(COUNT_TIMEOUT, |sh| {
        sh.last_telemetry(session)
            .filter(|x| x.rejects[case.reason as usize] > before)
            .map(|x| x.header.stamp_ns)
    })?;
    match seen {
        Some(at) => t.latencies_ms.push(at.saturating_sub(t0) as f64 * 1e-6),
        None => t
            .not_counted
            .push(format!("{} ({})", case.what, case.reason.name())),
    }
    // One more tick apart than strictly needed.
    s.sleep(Duration::from_millis(4))
}

fn send_state(s: &Suite, m: &LowState) -> Result<()> {
    let p = s
        .ports
        .hostile_state
        .as_ref()
        .ok_or_else(|| anyhow!("hostile publisher closed"))?;
    p.send_raw(m)?;
    Ok(())
}

fn send_operator(s: &Suite, m: &OperatorCmd) -> Result<()> {
    let p = s
        .ports
        .hostile_operator
        .as_ref()
        .ok_or_else(|| anyhow!("hostile publisher closed"))?;
    p.send_raw(m)?;
    Ok(())
}

/// The newest simulator state, restamped as if it were its next one: realistic content,
/// a sequence number the daemon would accept, so only the fault makes it bad.
fn next_like_sim(s: &Suite) -> Result<LowState> {
    let mut m = s
        .obs
        .with(|sh| sh.states.latest().copied())
        .ok_or_else(|| anyhow!("no simulator state recorded"))?;
    m.header.seq += 1;
    m.header.stamp_ns = gaitd_rt::monotonic_ns();
    Ok(m)
}

fn operator_like(seq: u64) -> OperatorCmd {
    let mut m = OperatorCmd::empty(0x5eed);
    m.header.seq = seq;
    m.header.stamp_ns = gaitd_rt::monotonic_ns();
    m
}

type StateFault = (&'static str, RejectReason, fn(&mut LowState));
type OperatorFault = (&'static str, RejectReason, fn(&mut OperatorCmd));

const STATE_FAULTS: [StateFault; 10] = [
    ("NaN joint velocity", RejectReason::NonFinite, |m| {
        m.dq[3] = f32::NAN
    }),
    ("+inf gyro", RejectReason::NonFinite, |m| {
        m.imu_gyro[0] = f32::INFINITY
    }),
    ("-inf robot clock", RejectReason::NonFinite, |m| {
        m.tick_time_s = f64::NEG_INFINITY
    }),
    ("calf bent forwards", RejectReason::OutOfRange, |m| m.q[2] = 1.0),
    ("non-unit quaternion", RejectReason::OutOfRange, |m| {
        m.imu_quat = [0.5, 0.0, 0.0, 0.0]
    }),
    ("100 kN foot force", RejectReason::OutOfRange, |m| {
        m.foot_force[1] = 1e5
    }),
    ("schema version + 1", RejectReason::VersionMismatch, |m| {
        m.header.schema_version = SCHEMA_VERSION + 1
    }),
    ("layout hash flipped", RejectReason::LayoutMismatch, |m| {
        m.header.layout_hash ^= 1
    }),
    ("LowCmd kind on the state topic", RejectReason::WrongKind, |m| {
        m.header.kind = MessageKind::LowCmd as u32
    }),
    // A second simulator (or a hijacker) while the real one is live.
    (
        "a valid state of another session",
        RejectReason::ForeignSession,
        |m| {
            m.header.session ^= 0x5a5a;
            m.header.seq = 1
        },
    ),
];

const OPERATOR_FAULTS: [OperatorFault; 6] = [
    ("mode 99", RejectReason::BadEnum, |m| m.mode = 99),
    ("fixed_gait 7", RejectReason::BadEnum, |m| m.fixed_gait = 7),
    ("vx 10 m/s", RejectReason::OutOfRange, |m| m.vx = 10.0),
    ("gait offset 1.5", RejectReason::OutOfRange, |m| m.gait[1] = 1.5),
    ("NaN yaw rate", RejectReason::NonFinite, |m| m.yaw_rate = f32::NAN),
    ("schema version + 1", RejectReason::VersionMismatch, |m| {
        m.header.schema_version = SCHEMA_VERSION + 1
    }),
];

pub fn run(s: &mut Suite) -> Result<CheckResult> {
    let mut r = CheckResult::new(Check::HostileMessages);
    if let Err(e) = s.ensure_ready() {
        return not_ready(Check::HostileMessages, e);
    }
    s.obs.set_phase(Phase::Faults);
    let session = s.session()?;
    let mut fails = Vec::new();
    let mut tally = Tally::new();
    let base = s.last_telemetry().ok_or_else(|| anyhow!("no telemetry"))?;

    // A: the simulator runs; content and header faults.
    live_faults(s, session, &mut tally, &mut r, &mut fails)?;
    // B: the simulator paused; copies of its own states.
    paused_copies(s, &mut tally, &mut r, &mut fails)?;
    let got = counted_verdict(s, &base, &tally, &mut r, &mut fails)?;

    // C: the flood.
    let flood_summary = flood(s, &mut r, &mut fails)?;
    r.measured = format!(
        "{}/{} counted exactly; {flood_summary}",
        got.iter().zip(&tally.sent).filter(|(a, b)| a == b).count(),
        NUM_REJECT_REASONS
    );
    r.threshold = format!(
        "every reason's counter += its sent count; STANDING; flood: 0 < counted ≤ sent, misses by a long tick ≤ {}{}, at rate ±{} %",
        s.cfg.allow_missed,
        if s.cfg.excuse_stalls { " (not counting machine stalls)" } else { "" },
        super::ALIVE_TOL * 100.0
    );
    r.decide(
        &fails,
        "every hostile message was rejected and counted under its reason; the daemon kept standing and serving",
    );
    Ok(r)
}

/// A: every state and operator fault, one by one, while the simulator runs; the daemon must
/// keep STANDING and answering the simulator's new states.
fn live_faults(
    s: &Suite,
    session: u64,
    tally: &mut Tally,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Result<()> {
    let ta0 = gaitd_rt::monotonic_ns();
    for (what, reason, fault) in STATE_FAULTS {
        let mut m = next_like_sim(s)?;
        fault(&mut m);
        send_counted(s, tally, &Case { what, reason }, |s| send_state(s, &m))?;
    }
    for (i, (what, reason, fault)) in OPERATOR_FAULTS.into_iter().enumerate() {
        let mut m = operator_like(i as u64 + 1);
        fault(&mut m);
        send_counted(s, tally, &Case { what, reason }, |s| send_operator(s, &m))?;
    }
    s.sleep(Duration::from_millis(20))?;
    let ta1 = gaitd_rt::monotonic_ns();
    let wa = s.telemetry_between(ta0, ta1);
    let (n, first) = not_in_state(&wa, cs::STANDING);
    if n > 0 {
        fails.push(format!(
            "left STANDING for {n} ticks while the simulator ran (first {} at tick {})",
            first.map_or("?", |t| state_name(t.controller_state)),
            first.map_or(0, |t| t.tick)
        ));
    }
    let answered = s.obs.with(|sh| {
        let c: Vec<_> = sh
            .cmds_between(ta0, ta1)
            .filter(|c| c.session == session)
            .copied()
            .collect();
        let servo = c.iter().filter(|c| !c.all_damping).count();
        let seqs: Vec<u64> = c.iter().map(|c| c.state_seq).collect();
        let advanced = seqs.windows(2).filter(|p| p[1] > p[0]).count();
        (c.len(), servo, advanced)
    });
    r.measure("commands during the live phase", answered.0 as f64, "");
    r.measure("of them servo", answered.1 as f64, "");
    r.measure(
        "of them answering a newer simulator state than the previous",
        answered.2 as f64,
        "",
    );
    if answered.0 == 0 || answered.1 != answered.0 || answered.2 * 10 < answered.0 * 9 {
        fails.push(format!(
            "did not keep answering the simulator: {} commands, {} servo, {} on a newer state",
            answered.0, answered.1, answered.2
        ));
    }
    Ok(())
}

/// B: pauses the simulator (SIGSTOP), sends copies of its own states, resumes it (SIGCONT,
/// also after an error) and waits for STANDING again.
fn paused_copies(
    s: &mut Suite,
    tally: &mut Tally,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Result<()> {
    let sim_pid_ok = s.sim.as_mut().is_some_and(|p| p.signal(libc::SIGSTOP));
    if !sim_pid_ok {
        fails.push("the simulator is not running (cannot pause it)".into());
        return Ok(());
    }
    let result = send_copies(s, tally, fails);
    if let Some(p) = s.sim.as_mut() {
        p.signal(libc::SIGCONT);
    }
    result?;
    let tcont = gaitd_rt::monotonic_ns();
    match s.wait_standing(tcont, STAND_BOUND)? {
        Some(t) => r.measure(
            "STANDING again after the pause",
            t.header.stamp_ns.saturating_sub(tcont) as f64 * 1e-9,
            "s",
        ),
        None => fails.push(format!(
            "not STANDING {} s after the pause",
            STAND_BOUND.as_secs()
        )),
    }
    Ok(())
}

/// With the simulator paused: the daemon's last state twice (repeated sequence) and two
/// older ones (stale sequence).
fn send_copies(s: &Suite, tally: &mut Tally, fails: &mut Vec<String>) -> Result<()> {
    s.sleep(Duration::from_millis(30))?;
    let last = s
        .last_telemetry()
        .ok_or_else(|| anyhow!("no telemetry"))?
        .state_seq;
    let (repeat, olds) = s.obs.with(|sh| {
        let repeat = sh.states.get(last).copied();
        let olds: Vec<LowState> = (last.saturating_sub(200)..last.saturating_sub(20))
            .rev()
            .filter_map(|k| sh.states.get(k).copied())
            .step_by(25)
            .take(2)
            .collect();
        (repeat, olds)
    });
    match repeat {
        Some(m) => {
            for _ in 0..2 {
                let case = Case {
                    what: "the daemon's last state again",
                    reason: RejectReason::RepeatedSequence,
                };
                send_counted(s, tally, &case, |s| send_state(s, &m))?;
            }
        }
        None => fails.push(format!(
            "the simulator's state {last} was not captured: no repeat sent"
        )),
    }
    if olds.len() < 2 {
        fails.push("too few old simulator states captured for the replay".into());
    }
    for m in olds {
        let case = Case {
            what: "a replayed older simulator state",
            reason: RejectReason::StaleSequence,
        };
        send_counted(s, tally, &case, |s| send_state(s, &m))?;
    }
    Ok(())
}

/// Every reason's counter must have risen by exactly the number sent of it since `base`.
/// Returns the counted deltas.
fn counted_verdict(
    s: &Suite,
    base: &Telemetry,
    tally: &Tally,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Result<Rejects> {
    s.sleep(Duration::from_millis(50))?;
    let after = s.last_telemetry().ok_or_else(|| anyhow!("no telemetry"))?;
    let got = delta(&base.rejects, &after.rejects);
    if got != tally.sent {
        fails.push(format!(
            "counted [{}] for sent [{}]",
            show(&got),
            show(&tally.sent)
        ));
    }
    if !tally.not_counted.is_empty() {
        fails.push(format!(
            "not counted within {} ms: {}",
            COUNT_TIMEOUT.as_millis(),
            tally.not_counted.join(", ")
        ));
    }
    let sent_total: u64 = tally.sent.iter().map(|x| *x as u64).sum();
    r.measure("hostile messages sent one by one", sent_total as f64, "");
    r.measure(
        "of them counted under their reason",
        got.iter().sum::<u32>() as f64,
        "",
    );
    let mut lat = tally.latencies_ms.clone();
    lat.sort_by(f64::total_cmp);
    r.measure(
        "send → counted in telemetry, max",
        lat.last().copied().unwrap_or(0.0),
        "ms",
    );
    r.note(format!("sent: {}", show(&tally.sent)));
    r.note(format!("counted: {}", show(&got)));
    Ok(got)
}

fn flood(s: &mut Suite, r: &mut CheckResult, fails: &mut Vec<String>) -> Result<String> {
    if let Err(e) = s.ensure_ready() {
        fails.push(format!("flood: not ready: {e:#}"));
        return Ok("flood not run".into());
    }
    let Some(flood) = s.flood.as_ref() else {
        fails.push("flood sender not started".into());
        return Ok("flood not run".into());
    };
    let mut m = next_like_sim(s)?;
    m.dq[0] = f32::NAN;
    let base: Telemetry = s.last_telemetry().ok_or_else(|| anyhow!("no telemetry"))?;
    let t0 = gaitd_rt::monotonic_ns();
    let sent = flood.send_for(m, FLOOD)?;
    let t1 = gaitd_rt::monotonic_ns();
    s.sleep(Duration::from_millis(50))?;
    let after = s.last_telemetry().ok_or_else(|| anyhow!("no telemetry"))?;
    let got = delta(&base.rejects, &after.rejects);
    let counted = got[RejectReason::NonFinite as usize] as u64;
    let others: u64 = got.iter().map(|x| *x as u64).sum::<u64>() - counted;
    let w = s.telemetry_between(t0, t1);
    let st = rate_stats(&w);
    r.measure("flood: bad states sent", sent as f64, "");
    r.measure("flood: counted by the daemon", counted as f64, "");
    if let Some(st) = &st {
        // The queue is 1-deep, but a fast flood refills it while the daemon reads: a fair,
        // bounded drain takes at most a publisher's borrow limit (2) from it per tick, so the
        // simulator's state is read too.
        let per_tick = counted as f64 / st.ticks.max(1) as f64;
        r.measure("flood: counted per tick", per_tick, "");
        if per_tick > FLOOD_SHARE {
            fails.push(format!(
                "flood: {per_tick:.2} counted per tick (at most {FLOOD_SHARE} from one publisher)"
            ));
        }
    }
    r.measure("flood: send rate", sent as f64 / ((t1 - t0) as f64 * 1e-9), "1/s");
    if counted == 0 || counted > sent {
        fails.push(format!("flood: {counted} counted of {sent} sent"));
    }
    if others > 0 {
        fails.push(format!("flood: other counters rose: {}", show(&got)));
    }
    let (n, _) = not_in_state(&w, cs::STANDING);
    if n > 0 {
        fails.push(format!("flood: left STANDING for {n} ticks"));
    }
    let servo_cmds = s.obs.with(|sh| {
        let session = s.daemon_session.unwrap_or(0);
        let c: Vec<_> = sh.cmds_between(t0, t1).filter(|c| c.session == session).collect();
        (c.len(), c.iter().filter(|c| !c.all_damping).count())
    });
    if servo_cmds.0 == 0 || servo_cmds.1 != servo_cmds.0 {
        fails.push(format!(
            "flood: {} of {} commands received were servo",
            servo_cmds.1, servo_cmds.0
        ));
    }
    match &st {
        Some(st) => flood_timing(s, &w, st, r, fails),
        None => fails.push("flood: no telemetry".into()),
    }
    Ok(format!(
        "flood {sent} sent / {counted} counted, {:.2} Hz, {} missed",
        st.as_ref().map_or(0.0, |s| s.hz),
        st.as_ref().map_or(0, |s| s.missed)
    ))
}

/// The daemon's timing under the flood: its rate, and the deadlines missed by a long tick
/// (a late wake-up cannot come from the flood).
fn flood_timing(s: &Suite, w: &[Telemetry], st: &RateStats, r: &mut CheckResult, fails: &mut Vec<String>) {
    r.measure("flood: daemon rate", st.hz, "Hz");
    r.measure("flood: missed deadlines", st.missed as f64, "");
    r.measure("flood: longest tick period", st.max_period_ms, "ms");
    r.measure("flood: compute p99", st.compute_p99_us, "µs");
    r.measure("flood: compute max", st.compute_max_us, "µs");
    let m = misses(w, s.cfg.period_ns());
    let overruns: Vec<_> = m
        .iter()
        .filter(|x| x.cause == MissCause::Overrun)
        .copied()
        .collect();
    let (machine, rest, _) = super::attribute(s, &overruns);
    let counted = super::counted_misses(s, machine, rest);
    r.measure(
        "flood: missed deadlines by a long tick",
        (machine + rest) as f64,
        "",
    );
    r.measure("flood: of them during machine stalls", machine as f64, "");
    for l in super::attribute(s, &m).2 {
        r.note(format!("flood: missed: {l}"));
    }
    // A late wake-up cannot come from the flood: it runs in user space (no system
    // call per send) at nice 19, so it cannot hold off the daemon's timer wake-up.
    // A tick that itself ran a period long can.
    if counted > s.cfg.allow_missed {
        fails.push(format!(
            "flood: {} deadlines missed by a long tick ({machine} during machine stalls)",
            machine + rest
        ));
    }
    if !super::alive(s, w, st, r) {
        fails.push(format!("flood: {:.2} Hz", st.hz));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Validate;

    fn good() -> LowState {
        let mut s = LowState::empty(3);
        s.header.seq = 10;
        for l in 0..4 {
            s.q[3 * l..3 * l + 3].copy_from_slice(&[0.0, 0.9, -1.8]);
        }
        s.temperature_c = [25.0; 12];
        s.imu_accel = [0.0, 0.0, 9.81];
        s
    }

    /// Each fault is rejected for exactly the reason the check expects to see counted, by a
    /// receiver that follows the live simulator (its previous state accepted).
    #[test]
    fn each_fault_has_the_reason_it_is_counted_under() {
        assert_eq!(good().validate(), Ok(()));
        for (what, reason, fault) in STATE_FAULTS {
            let mut tracker = gaitd_schema::SeqTracker::new();
            let mut prev = good();
            prev.header.seq -= 1;
            tracker.check(&prev.header).unwrap();
            tracker.set_current_live(true);
            let mut m = good();
            fault(&mut m);
            let got = gaitd_schema::validate::accept(&m, &mut tracker).map_err(|r| r.reason());
            assert_eq!(got, Err(reason), "{what}");
        }
        for (what, reason, fault) in OPERATOR_FAULTS {
            let mut m = operator_like(1);
            assert_eq!(m.validate(), Ok(()));
            fault(&mut m);
            assert_eq!(m.validate().map_err(|r| r.reason()), Err(reason), "{what}");
        }
    }

    #[test]
    fn deltas_wrap_and_show() {
        // Any number of reasons: only version_mismatch (0) and non_finite (3) move.
        let (mut a, mut b, mut d) = (
            [0; NUM_REJECT_REASONS],
            [0; NUM_REJECT_REASONS],
            [0; NUM_REJECT_REASONS],
        );
        (a[0], b[0], b[3]) = (1, 3, 1);
        (d[0], d[3]) = (2, 1);
        assert_eq!(delta(&a, &b), d);
        assert_eq!(show(&delta(&a, &b)), "version_mismatch 2, non_finite 1");
    }
}
