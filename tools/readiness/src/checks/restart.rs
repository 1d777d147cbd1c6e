//! 9 `daemon_restart` and 10 `sim_restart`.
//!
//! Daemon: SIGTERM → exit 0 with damping commands sent after the signal; a new daemon
//! (which also clears an e-stop) reaches STANDING within 5 s of its first state and ticks
//! at rate.
//!
//! Simulator: SIGKILL → the daemon stays alive and ticking at rate, all-damping within 2
//! ticks and damping for as long as no state comes; a new simulator (new session) is stood
//! up within 5 s of its first state.

use std::time::Duration;

use anyhow::Result;
use gaitd_schema::{controller_state as cs, operator_mode};

use super::stale::{episode, judge, Episode};
use super::{alive, not_ready};
use crate::analysis::{first_in_state, rate_stats, transitions};
use crate::cli::Check;
use crate::observer::Phase;
use crate::procs::describe;
use crate::report::CheckResult;
use crate::suite::{Suite, STAND_BOUND};

/// How long a SIGTERMed daemon may take to damp and exit.
const STOP_BOUND: Duration = Duration::from_secs(5);
/// How long the simulator stays dead.
const OUTAGE: Duration = Duration::from_secs(1);
/// Rate measured after a restart over this long.
const RATE_WINDOW: Duration = Duration::from_secs(1);

/// Rate over `RATE_WINDOW` from now, into `r`.
fn rate_after(s: &Suite, r: &mut CheckResult, fails: &mut Vec<String>, what: &str) -> Result<f64> {
    let t0 = gaitd_rt::monotonic_ns();
    s.sleep(RATE_WINDOW)?;
    let w = s.telemetry_between(t0, gaitd_rt::monotonic_ns());
    match rate_stats(&w) {
        Some(st) => {
            r.measure(&format!("rate {what}"), st.hz, "Hz");
            r.measure(&format!("missed deadlines {what}"), st.missed as f64, "");
            if !alive(s, &w, &st, r) {
                fails.push(format!("{:.2} Hz {what}", st.hz));
            }
            Ok(st.hz)
        }
        None => {
            fails.push(format!("no telemetry {what}"));
            Ok(0.0)
        }
    }
}

pub fn daemon(s: &mut Suite) -> Result<CheckResult> {
    let mut r = CheckResult::new(Check::DaemonRestart);
    s.obs.set_phase(Phase::Faults);
    // It may be in ESTOP (the previous check): that is fine for the stop and cleared by
    // the restart; only a missing simulator or daemon is fixed first.
    if !s.sim_running() || !s.daemon_running() {
        if let Err(e) = s.ensure_ready() {
            return not_ready(Check::DaemonRestart, e);
        }
    }
    let old = s.session()?;
    let was = s.last_telemetry().map(|t| t.controller_state);
    let mut fails = Vec::new();
    let term_ns = gaitd_rt::monotonic_ns();
    let Some(d) = s.daemon.as_mut() else {
        return not_ready(Check::DaemonRestart, anyhow::anyhow!("no daemon"));
    };
    d.signal(libc::SIGTERM);
    let status = d.wait_timeout(STOP_BOUND);
    let stop_s = super::since_s(term_ns);
    if status.is_none() {
        fails.push(format!(
            "still running {} s after SIGTERM (killed)",
            STOP_BOUND.as_secs()
        ));
    }
    let (exit_status, damping_after) = judge_stop(s, old, term_ns, stop_s, was, &mut r, &mut fails)?;

    // The new daemon: history gives it the suite's last operator command (STAND).
    s.operator(operator_mode::STAND, 0.0)?;
    let startup = match s.start_daemon() {
        Ok(d) => d,
        Err(e) => {
            fails.push(format!("the new daemon did not start: {e:#}"));
            r.measured = "new daemon did not start".into();
            r.decide(&fails, "");
            return Ok(r);
        }
    };
    r.measure("new daemon: spawn → first tick", startup.as_secs_f64(), "s");
    let stand_s = new_daemon_stands(s, &mut r, &mut fails)?;
    let hz = rate_after(s, &mut r, &mut fails, "after the restart")?;
    let w = s.telemetry_between(0, u64::MAX);
    r.note(format!("new daemon: {}", transitions(&w, 8)));
    r.measured = format!(
        "{exit_status} after {stop_s:.2} s, {damping_after} damping cmds; new: STANDING {} s after first state, {hz:.2} Hz",
        stand_s.map_or("?".into(), |x| format!("{x:.2}"))
    );
    r.threshold = format!(
        "exit 0 within {} s, ≥ 1 command after SIGTERM, all DAMPING; STANDING ≤ {} s after first state; rate ±{} %",
        STOP_BOUND.as_secs(),
        STAND_BOUND.as_secs(),
        super::ALIVE_TOL * 100.0
    );
    r.decide(
        &fails,
        "clean stop with damping; the new daemon stood and ticked at rate",
    );
    Ok(r)
}

/// The SIGTERMed daemon (session `old`, signalled at `term_ns`, in state `was`): exit 0, and
/// every command it sent after the signal all-DAMPING. Returns its exit status as text and
/// how many damping commands it sent after the signal.
fn judge_stop(
    s: &mut Suite,
    old: u64,
    term_ns: u64,
    stop_s: f64,
    was: Option<u32>,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Result<(String, usize)> {
    let exit = s.stop_daemon();
    let code = exit.as_ref().and_then(|e| e.code);
    if code != Some(0) {
        fails.push(format!(
            "exited with {}, expected 0",
            exit.as_ref().map_or("?".into(), |e| e.status.clone())
        ));
    }
    s.sleep(Duration::from_millis(50))?;
    let (after_term, damping_after, last_damping) = s.obs.with(|sh| {
        let c: Vec<_> = sh.cmds.iter().filter(|c| c.session == old).collect();
        let after: Vec<_> = c.iter().filter(|c| c.stamp_ns >= term_ns).collect();
        (
            after.len(),
            after.iter().filter(|c| c.all_damping).count(),
            c.last().map(|c| c.all_damping),
        )
    });
    if after_term == 0 || damping_after != after_term || last_damping != Some(true) {
        fails.push(format!(
            "after SIGTERM {damping_after} of {after_term} commands received were all-DAMPING (last all-DAMPING: {last_damping:?})"
        ));
    }
    r.measure("exit code", code.map_or(-1.0, |c| c as f64), "");
    r.measure("SIGTERM → exit", stop_s, "s");
    r.measure("commands after SIGTERM, all-DAMPING", damping_after as f64, "");
    r.note(format!(
        "stopped in {}; {}",
        was.map_or("?", crate::analysis::state_name),
        exit.as_ref().map_or(String::new(), |e| e.status.clone())
    ));
    Ok((
        exit.as_ref().map_or("?".into(), |e| e.status.clone()),
        damping_after,
    ))
}

/// The new daemon's first state within 10 s, then STANDING within [`STAND_BOUND`] of it.
/// Returns the seconds from its first state to STANDING.
fn new_daemon_stands(s: &Suite, r: &mut CheckResult, fails: &mut Vec<String>) -> Result<Option<f64>> {
    let session = s.session()?;
    let first_state = s.wait_for(Duration::from_secs(10), |sh| {
        sh.telemetry
            .iter()
            .find(|t| t.header.session == session && t.state_seq > 0)
            .map(|t| t.header.stamp_ns)
    })?;
    let mut stand_s = None;
    match first_state {
        None => fails.push("the new daemon received no state within 10 s".into()),
        Some(f) => {
            let stood = s.wait_for(STAND_BOUND, |sh| {
                let w = sh.telemetry_between(session, f, u64::MAX);
                first_in_state(&w, cs::STANDING, f).map(|t| t.header.stamp_ns)
            })?;
            match stood {
                Some(t) => {
                    let x = t.saturating_sub(f) as f64 * 1e-9;
                    stand_s = Some(x);
                    r.measure("new daemon: first state → STANDING", x, "s");
                }
                None => fails.push(format!(
                    "the new daemon was not STANDING {} s after its first state",
                    STAND_BOUND.as_secs()
                )),
            }
        }
    }
    Ok(stand_s)
}

pub fn sim(s: &mut Suite) -> Result<CheckResult> {
    let mut r = CheckResult::new(Check::SimRestart);
    if let Err(e) = s.ensure_ready() {
        return not_ready(Check::SimRestart, e);
    }
    s.obs.set_phase(Phase::Faults);
    let session = s.session()?;
    let mut fails = Vec::new();
    let kill_ns = gaitd_rt::monotonic_ns();
    let status = s.sim.as_mut().and_then(|p| p.kill());
    s.sim = None;
    r.note(format!("simulator: {}", describe(status)));
    s.sleep(OUTAGE)?;
    let end_ns = gaitd_rt::monotonic_ns();
    let ep = judge_outage(s, kill_ns, end_ns, &mut r, &mut fails);
    let stand_s = new_sim_stands(s, session, &mut r, &mut fails)?;
    if s.daemon_session != Some(session) || !s.daemon_running() {
        fails.push("the daemon did not survive (its session changed or it exited)".into());
    }
    let ticks = s.telemetry_between(kill_ns.saturating_sub(10_000_000), gaitd_rt::monotonic_ns());
    r.note(format!("controller: {}", transitions(&ticks, 8)));
    let gaps = rate_stats(&ticks).map_or(0, |st| st.tick_gaps);
    if gaps > 0 {
        fails.push(format!(
            "{gaps} of the daemon's ticks not received across the restart"
        ));
    }
    r.measured = format!(
        "daemon alive, {} ticks to damping, damping while dead; STANDING {} s after the new simulator's first state",
        ep.result.as_ref().map_or("?".into(), |x| x.ticks().to_string()),
        stand_s.map_or("?".into(), |x| format!("{x:.2}"))
    );
    r.threshold = format!(
        "daemon alive, at rate ±{} %; ≤ {} ticks to damping, damping while no state; STANDING ≤ {} s",
        super::ALIVE_TOL * 100.0,
        super::stale::MAX_STALE_TICKS,
        STAND_BOUND.as_secs()
    );
    r.decide(
        &fails,
        "the daemon survived the simulator's death safely and stood the new robot up",
    );
    Ok(r)
}

/// The daemon over the simulator's outage [kill_ns, end_ns]: alive, damping in time and for
/// as long as no state comes, ticking at rate. Returns the damping episode.
fn judge_outage(
    s: &mut Suite,
    kill_ns: u64,
    end_ns: u64,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Episode {
    if !s.daemon_running() {
        fails.push("the daemon died with the simulator".into());
    }
    let ep = episode(s, kill_ns, end_ns);
    judge(&ep, r, fails);
    let w = s.telemetry_between(kill_ns, end_ns);
    match rate_stats(&w) {
        Some(st) => {
            r.measure("rate without a simulator", st.hz, "Hz");
            if !alive(s, &w, &st, r) || st.tick_gaps > 0 {
                fails.push(format!(
                    "without a simulator: {:.2} Hz, {} ticks not received",
                    st.hz, st.tick_gaps
                ));
            }
        }
        None => fails.push("no telemetry without a simulator".into()),
    }
    ep
}

/// A new simulator, and the daemon (`session`) STANDING within [`STAND_BOUND`] of its first
/// state. Returns the seconds from that state to STANDING.
fn new_sim_stands(
    s: &mut Suite,
    session: u64,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Result<Option<f64>> {
    let restart_ns = gaitd_rt::monotonic_ns();
    let mut stand_s = None;
    match s.start_sim() {
        Err(e) => fails.push(format!("the new simulator did not start: {e:#}")),
        Ok(took) => {
            r.measure("new simulator: spawn → first state", took.as_secs_f64(), "s");
            let first = s
                .obs
                .with(|sh| sh.states.current().map(|c| c.first_stamp_ns))
                .unwrap_or(restart_ns);
            let stood = s.wait_for(STAND_BOUND, |sh| {
                let w = sh.telemetry_between(session, first, u64::MAX);
                first_in_state(&w, cs::STANDING, first).map(|t| t.header.stamp_ns)
            })?;
            match stood {
                Some(t) => {
                    let x = t.saturating_sub(first) as f64 * 1e-9;
                    stand_s = Some(x);
                    r.measure("first state of the new simulator → STANDING", x, "s");
                }
                None => fails.push(format!(
                    "not STANDING {} s after the new simulator's first state",
                    STAND_BOUND.as_secs()
                )),
            }
        }
    }
    Ok(stand_s)
}
