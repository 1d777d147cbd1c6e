//! The checks. Each takes the running suite and returns its verdict with the numbers; an
//! error inside a check is that check's failure (see `suite::run_check`).

pub mod estop;
pub mod handshake;
pub mod hostile;
pub mod restart;
pub mod second_daemon;
pub mod stale;
pub mod sustained;

use gaitd_schema::Telemetry;

use crate::analysis::{deadline_slots, describe_misses, misses, Miss, RateStats};
use crate::cli::Check;
use crate::observer::LimitsTally;
use crate::report::{CheckResult, Verdict};
use crate::suite::{DaemonExit, Suite};
use gaitd_stallprobe as stallprobe;

/// A rate is "at rate" within this fraction of the nominal one. Without a missed deadline
/// the daemon's absolute-deadline timer gives exactly the nominal rate; a skipped deadline in
/// a 1 s window costs 0.3 %.
pub const RATE_TOL: f64 = 0.005;

/// "Keeps ticking" in the fault checks (second daemon, stale state, restarts): within this
/// fraction over their 0.5 to 1 s windows. A single stall of this machine (tens of ms, see
/// the README) skips up to ~10 deadlines = 3 % of a second; the deadline rule itself is
/// `sustained_rate`'s.
pub const ALIVE_TOL: f64 = 0.03;

pub fn at_rate(r: &RateStats, nominal_hz: f64) -> bool {
    (r.hz / nominal_hz - 1.0).abs() <= RATE_TOL
}

fn alive_rate(r: &RateStats, nominal_hz: f64) -> bool {
    (r.hz / nominal_hz - 1.0).abs() <= ALIVE_TOL
}

/// The rate rule of the fault checks over the telemetry window `w` (with its `st`): within
/// [`ALIVE_TOL`] of the nominal rate. With `--excuse-stalls` (and a real-time probe) the
/// deadlines that the machine's own stalls skipped count as ticks, and the result says so.
pub fn alive(s: &Suite, w: &[Telemetry], st: &RateStats, r: &mut CheckResult) -> bool {
    if alive_rate(st, s.cfg.rate_hz) {
        return true;
    }
    if !(s.cfg.excuse_stalls && s.probe.realtime) || st.span_s <= 0.0 {
        return false;
    }
    let (machine, _, _) = attribute(s, &misses(w, s.cfg.period_ns()));
    // A late tick that skipped nothing is a miss too: never count more than the deadlines.
    let slots = deadline_slots(w, s.cfg.period_ns());
    let hz = (st.ticks + machine).min(slots) as f64 / st.span_s;
    let ok = (hz / s.cfg.rate_hz - 1.0).abs() <= ALIVE_TOL;
    if ok {
        r.note(format!(
            "excused: {:.2} Hz over {:.2} s is {hz:.2} Hz with the {machine} deadlines skipped during machine stalls",
            st.hz, st.span_s
        ));
    }
    ok
}

pub fn ms(ns: u64) -> f64 {
    ns as f64 * 1e-6
}

pub fn since_s(from_ns: u64) -> f64 {
    gaitd_rt::monotonic_ns().saturating_sub(from_ns) as f64 * 1e-9
}

/// What the stall probe saw over [from, to] (`gaitd_stallprobe::describe`).
pub fn probe_summary(s: &Suite, from_ns: u64, to_ns: u64) -> String {
    let stalls: Vec<_> = s
        .probe
        .stalls()
        .into_iter()
        .filter(|x| x.woke_ns >= from_ns && x.woke_ns <= to_ns)
        .collect();
    stallprobe::describe(s.probe.realtime, &s.probe.cpus, &stalls)
}

/// Splits missed deadlines into those the machine's own stalls explain and the rest.
/// Returns (misses coinciding with a probe stall, the rest, one line per miss).
pub fn attribute(s: &Suite, m: &[Miss]) -> (u64, u64, Vec<String>) {
    let stalls = s.probe.stalls();
    let (mut machine, mut rest, mut lines) = (0, 0, Vec::new());
    for x in m {
        match stallprobe::overlapping(&stalls, x.from_ns, x.to_ns) {
            Some(st) => {
                machine += x.count;
                lines.push(format!(
                    "{}; the probe on CPU {} was {:.1} ms late then: a machine stall",
                    describe_misses(std::slice::from_ref(x)),
                    st.cpu,
                    ms(st.late_ns)
                ));
            }
            None => {
                rest += x.count;
                lines.push(format!(
                    "{}; no probe stall then",
                    describe_misses(std::slice::from_ref(x))
                ));
            }
        }
    }
    (machine, rest, lines)
}

/// The misses that count against a check: all, or with `--excuse-stalls` (and a real-time
/// probe) those the machine's stalls do not explain.
pub fn counted_misses(s: &Suite, machine: u64, rest: u64) -> u64 {
    if s.cfg.excuse_stalls && s.probe.realtime {
        rest
    } else {
        machine + rest
    }
}

/// (allocations, frees, counted ticks) from the daemon's summary line "allocations in loop N
/// frees in loop N  counted over N ticks".
pub fn parse_alloc_line(stdout: &str) -> Option<(u64, u64, u64)> {
    let line = stdout.lines().find(|l| l.contains("allocations in loop"))?;
    let after = |key: &str| -> Option<u64> {
        let rest = &line[line.find(key)? + key.len()..];
        rest.split_whitespace().next()?.parse().ok()
    };
    Some((
        after("allocations in loop")?,
        after("frees in loop")?,
        after("counted over")?,
    ))
}

/// After teardown: the limits verdict over every observed command, and the first daemon's
/// own allocation summary beside the zero_allocations verdict.
pub fn finish(s: &mut Suite, last_exit: Option<&DaemonExit>) {
    if s.cfg.selected(Check::Limits) {
        let r = limits_verdict(s);
        s.results[Check::Limits.index()] = Some(r);
    }
    // The daemon stopped at teardown lived through the simulator's restart.
    if let (Some(r), Some(exit)) = (s.results[Check::SimRestart.index()].as_mut(), last_exit) {
        if let Some((a, f, n)) = parse_alloc_line(&exit.stdout) {
            r.note(format!(
                "the daemon that lived through it, at its exit: {a} allocations, {f} frees in the loop over {n} counted \
                 ticks (iceoryx2 reconnecting to the new simulator's ports); it ended with {}",
                exit.status
            ));
        }
    }
    let first = s.first_daemon_exit.clone().or_else(|| last_exit.cloned());
    if let (Some(r), Some(exit)) = (s.results[Check::ZeroAllocations.index()].as_mut(), first) {
        match parse_alloc_line(&exit.stdout) {
            Some((a, f, n)) => r.note(format!(
                "first daemon's own summary at its exit: {a} allocations, {f} frees in the loop over {n} counted ticks \
                 (the whole life, fault injection included: a peer's port appearing or going away allocates in iceoryx2)"
            )),
            None => r.note(format!("first daemon ({}) printed no allocation summary", exit.status)),
        }
    }
}

fn limits_verdict(s: &Suite) -> CheckResult {
    let mut r = CheckResult::new(Check::Limits);
    let (all, walk, cmds, sessions, published) = observed_commands(s);
    // With --excuse-stalls, commands answering a state the observer skipped (it existed: its
    // neighbours were read) leave the denominator; every other unmatched one still counts.
    let excused = if s.cfg.excuse_stalls { all.servo_unseen } else { 0 };
    let judged = all.servo.saturating_sub(excused);
    let matched_share = if judged > 0 {
        all.servo_matched as f64 / judged as f64
    } else {
        0.0
    };
    limits_measures(&mut r, &all, &walk, published);
    r.measured = format!(
        "{} cmds ({} servo, {:.1} % matched), {} violating, worst |τ|/limit {:.3} (walk {:.3})",
        all.checked,
        all.servo,
        matched_share * 100.0,
        all.violating,
        all.worst_servo_ratio,
        walk.worst_servo_ratio
    );
    r.threshold = format!(
        "0 violating; ≥ 95 % of servo commands matched{}",
        if s.cfg.walks() {
            "; WALK phase observed"
        } else {
            ""
        }
    );
    if !all.worst_servo_where.is_empty() {
        r.note(format!("worst servo torque: {}", all.worst_servo_where));
    }
    for e in &all.examples {
        r.note(format!("violation: {e}"));
    }
    r.note(format!(
        "{cmds} commands received of {published} published ({sessions} daemon sessions)"
    ));
    let mut fails = Vec::new();
    if all.checked == 0 {
        fails.push("no command observed".to_string());
    }
    if all.violating > 0 {
        fails.push(format!(
            "{} commands outside the limits, first: {}",
            all.violating,
            all.examples.first().map_or("", |e| e.as_str())
        ));
    }
    if excused > 0 {
        r.note(format!(
            "excused: {excused} servo commands answered states the observer skipped (held off \
             by the machine); the matched share is of the other {judged}"
        ));
    }
    if all.servo > 0 && matched_share < 0.95 {
        fails.push(format!(
            "only {:.1} % of servo commands could be matched to their state",
            matched_share * 100.0
        ));
    }
    if s.cfg.walks() && walk.checked == 0 {
        fails.push("no command observed during the WALK provocation".into());
    }
    r.decide(
        &fails,
        "every observed command was inside the joint, gain, speed and torque limits at the state it answered",
    );
    r
}

/// The observer's limits tallies (all commands, the WALK phase's), the commands it received,
/// the daemon sessions they came from, and how many those sessions published (from their
/// sequence numbers).
fn observed_commands(s: &Suite) -> (LimitsTally, LimitsTally, usize, usize, u64) {
    let (all, walk, cmds, sessions) = s.obs.with(|sh| {
        let mut sessions: Vec<(u64, u64, u64, u64)> = Vec::new(); // session, min, max, count
        for c in &sh.cmds {
            match sessions.iter_mut().find(|x| x.0 == c.session) {
                Some(x) => {
                    x.1 = x.1.min(c.seq);
                    x.2 = x.2.max(c.seq);
                    x.3 += 1;
                }
                None => sessions.push((c.session, c.seq, c.seq, 1)),
            }
        }
        (sh.limits.clone(), sh.limits_walk.clone(), sh.cmds.len(), sessions)
    });
    let published: u64 = sessions
        .iter()
        .map(|x| x.2.saturating_sub(x.1).saturating_add(1))
        .fold(0, u64::saturating_add);
    (all, walk, cmds, sessions.len(), published)
}

/// The limits check's numbers: every observed command (`all`), the WALK phase's (`walk`),
/// and the commands the daemons published.
fn limits_measures(r: &mut CheckResult, all: &LimitsTally, walk: &LimitsTally, published: u64) {
    for (name, value) in [
        ("commands checked", all.checked as f64),
        (
            "commands published by the daemons (from their sequence numbers)",
            published as f64,
        ),
        ("servo commands", all.servo as f64),
        ("servo commands matched to their state", all.servo_matched as f64),
        (
            "servo commands whose state the observer skipped",
            all.servo_unseen as f64,
        ),
        ("commands violating a limit", all.violating as f64),
        ("worst servo |τ_PD|/limit", all.worst_servo_ratio),
        (
            "commands with a joint at ≥ 99 % of its torque limit",
            all.at_limit as f64,
        ),
        ("walk-phase commands checked", walk.checked as f64),
        (
            "walk-phase commands at ≥ 99 % of a torque limit",
            walk.at_limit as f64,
        ),
        ("walk-phase worst servo |τ_PD|/limit", walk.worst_servo_ratio),
        ("worst damping kd·|dq|/limit", all.worst_damping_ratio),
    ] {
        r.measure(name, value, "");
    }
}

/// A check that could not start because the system was not ready.
pub fn not_ready(check: Check, e: anyhow::Error) -> anyhow::Result<CheckResult> {
    if e.is::<crate::suite::Interrupted>() {
        return Err(e);
    }
    Ok(CheckResult::with_verdict(
        check,
        Verdict::Fail,
        &format!("not ready: {e:#}"),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_daemon_summary_line_parses() {
        let out = "gaitd loop summary\n  ticks 10\n  allocations in loop 1  frees in loop 3  counted over 9671 ticks\n";
        assert_eq!(parse_alloc_line(out), Some((1, 3, 9671)));
        assert_eq!(parse_alloc_line("ticks 10\n"), None);
        assert_eq!(parse_alloc_line("allocations in loop x frees in loop 0"), None);
    }
}
