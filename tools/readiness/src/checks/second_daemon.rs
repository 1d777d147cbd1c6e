//! 2 `second_daemon_refused`: a second gaitd with the same command line on the same prefix
//! exits 4 saying "already running" within 10 s, publishes nothing, and the first one keeps
//! ticking (same session, consecutive ticks at rate, no restart).

use std::process::ExitStatus;
use std::time::Duration;

use anyhow::Result;
use gaitd_schema::controller_state as cs;

use super::{alive, not_ready};
use crate::analysis::{rate_stats, state_counts, RateStats};
use crate::cli::Check;
use crate::procs::{describe, tail, Managed};
use crate::report::CheckResult;
use crate::suite::Suite;

/// How long the second daemon may take to give up (it may load weights first).
const BOUND: Duration = Duration::from_secs(10);

pub fn run(s: &mut Suite) -> Result<CheckResult> {
    let mut r = CheckResult::new(Check::SecondDaemonRefused);
    if let Err(e) = s.ensure_ready() {
        return not_ready(Check::SecondDaemonRefused, e);
    }
    let session = s.session()?;
    let prefix = s.cfg.prefix.clone();
    let mut second = s.spawn_extra_daemon("gaitd-second", &prefix)?;
    let t0 = second.spawned_ns;
    let (status, killed, took) = wait_refused(s, &mut second)?;
    // Let the first daemon's next ticks arrive, then judge the whole period.
    s.sleep(Duration::from_millis(300))?;
    let t1 = gaitd_rt::monotonic_ns();
    let stderr = second.stderr_text();
    let code = status.and_then(|s| s.code());
    let mut fails = Vec::new();
    if killed {
        fails.push(format!(
            "the second daemon was still running after {} s (killed)",
            BOUND.as_secs()
        ));
    } else if code != Some(4) {
        fails.push(format!(
            "the second daemon ended with {}, expected exit 4",
            describe(status)
        ));
    }
    if !stderr.contains("already running") {
        fails.push(format!(
            "its error does not say 'already running': {}",
            tail(&stderr, 2)
        ));
    }
    let (stats, others) = first_meanwhile(s, session, t0, t1, &mut r, &mut fails);
    r.measure("second daemon exit code", code.map_or(-1.0, |c| c as f64), "");
    r.measure("second daemon ran for", took, "s");
    r.measure("messages published by the second daemon", others as f64, "");
    r.note(format!(
        "second daemon: {} after {took:.2} s: {}",
        describe(status),
        tail(&stderr, 1)
    ));
    r.measured = format!(
        "second → {} after {took:.2} s; first: {:.1} Hz, {} ticks, {} published by the second",
        describe(status),
        stats.as_ref().map_or(0.0, |s| s.hz),
        stats.as_ref().map_or(0, |s| s.ticks),
        others
    );
    r.threshold = format!(
        "exit 4 'already running' within {} s; first ticking on (same session, at rate ±{} %, no restart); nothing published by the second",
        BOUND.as_secs(),
        super::ALIVE_TOL * 100.0
    );
    r.decide(&fails, "the second daemon was refused; the first kept ticking");
    Ok(r)
}

/// Waits up to [`BOUND`] for the second daemon to exit, killing it after. Returns its exit
/// status, whether it had to be killed, and how long it ran (s).
fn wait_refused(s: &Suite, second: &mut Managed) -> Result<(Option<ExitStatus>, bool, f64)> {
    let mut status = None;
    while second.spawned.elapsed() < BOUND {
        s.interrupted()?;
        status = second.poll();
        if status.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let took = second.spawned.elapsed().as_secs_f64();
    let killed = status.is_none();
    if killed {
        status = second.kill();
    }
    Ok((status, killed, took))
}

/// The first daemon (`session`) over [t0, t1]: still running, ticking at rate without gaps
/// or a restart, and nothing published by another. Returns its rate and the messages others
/// published.
fn first_meanwhile(
    s: &mut Suite,
    session: u64,
    t0: u64,
    t1: u64,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> (Option<RateStats>, usize) {
    let (w, other_tele, other_cmds) = s.obs.with(|sh| {
        let w = sh.telemetry_between(session, t0, t1);
        let other_tele = sh
            .telemetry
            .iter()
            .filter(|t| t.header.stamp_ns >= t0 && t.header.session != session)
            .count();
        let other_cmds = sh.cmds_between(t0, t1).filter(|c| c.session != session).count();
        (w, other_tele, other_cmds)
    });
    if other_tele + other_cmds > 0 {
        fails.push(format!(
            "another daemon published {other_tele} telemetry and {other_cmds} commands"
        ));
    }
    if !s.daemon_running() {
        fails.push("the first daemon is gone".into());
    }
    let stats = rate_stats(&w);
    match &stats {
        None => fails.push("the first daemon published no telemetry meanwhile".into()),
        Some(st) => {
            if st.tick_gaps > 0 {
                fails.push(format!(
                    "{} of the first daemon's ticks not received",
                    st.tick_gaps
                ));
            }
            if !alive(s, &w, st, r) {
                fails.push(format!("the first daemon ticked at {:.1} Hz", st.hz));
            }
            r.measure("first daemon ticks meanwhile", st.ticks as f64, "");
            r.measure("first daemon rate meanwhile", st.hz, "Hz");
            r.measure("first daemon missed deadlines meanwhile", st.missed as f64, "");
        }
    }
    // A restart would start again from WAITING (tick 0); a stale state from a simulator
    // stall may damp it for a moment, which is not the second daemon's doing.
    let restarted = w.iter().any(|t| t.controller_state == cs::WAITING);
    if restarted {
        fails.push("the first daemon went back to WAITING".into());
    }
    if let (Some(a), Some(b)) = (w.first(), w.last()) {
        r.measure(
            "first daemon's stale-state ticks meanwhile",
            b.stale_state_ticks.saturating_sub(a.stale_state_ticks) as f64,
            "",
        );
    }
    r.note(format!(
        "first daemon's controller meanwhile: {}",
        state_counts(&w)
    ));
    (stats, other_tele + other_cmds)
}
