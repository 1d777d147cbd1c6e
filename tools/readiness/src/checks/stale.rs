//! 7 `stale_state`: the simulator is stopped (SIGSTOP: no more states, its process and ports
//! stay); from the daemon's last tick with a fresh state to its first all-damping command
//! must be at most 2 ticks. Telemetry keeps flowing at rate while the state is stale, every
//! command after the first damping one stays damping, and after SIGCONT the daemon stands
//! again.

use std::time::Duration;

use anyhow::Result;

use super::{alive, ms, not_ready};
use crate::analysis::{damping_state, rate_stats, sent_ns, stale_to_damp, transitions, StaleToDamp};
use crate::cli::Check;
use crate::observer::Phase;
use crate::report::CheckResult;
use crate::suite::{Suite, STAND_BOUND};

/// The rule.
pub const MAX_STALE_TICKS: u64 = 2;
const PAUSE: Duration = Duration::from_millis(500);
/// The slice analysed starts this long before the stop (so it holds fresh ticks).
const LEAD_NS: u64 = 40_000_000;

/// Outcome of one "state stopped" episode (shared with `sim_restart`).
pub struct Episode {
    pub result: Result<StaleToDamp, String>,
    /// The damping tick's command as seen on the wire: Some(all damping?) or None if missed.
    pub wire_damping: Option<bool>,
    /// Ticks after the first damping one (until `until_ns`) that were not damping, and
    /// received commands of the daemon in that span that were not all-damping.
    pub undamped_ticks: usize,
    pub undamped_cmds: usize,
    pub damp_cmd_ns: u64,
    pub fresh_cmd_ns: u64,
}

/// Analyses the episode that started at `stop_ns` and lasted until `until_ns`.
pub fn episode(s: &Suite, stop_ns: u64, until_ns: u64) -> Episode {
    let session = s.daemon_session.unwrap_or(0);
    let w = s.telemetry_between(stop_ns.saturating_sub(LEAD_NS), until_ns);
    let mut result = stale_to_damp(&w);
    if let Ok(r) = &result {
        if w[r.damp_index].header.stamp_ns < stop_ns {
            result = Err(format!(
                "the daemon damped at tick {} before the state stopped (a hiccup of the simulator)",
                r.damp_tick
            ));
        }
    }
    let (mut wire_damping, mut undamped_ticks, mut undamped_cmds, mut damp_cmd_ns, mut fresh_cmd_ns) =
        (None, 0, 0, 0, 0);
    if let Ok(r) = &result {
        let damp = &w[r.damp_index];
        damp_cmd_ns = sent_ns(damp);
        fresh_cmd_ns = w.iter().find(|t| t.tick == r.fresh_tick).map_or(0, sent_ns);
        undamped_ticks = w[r.damp_index..]
            .iter()
            .filter(|t| !damping_state(t.controller_state))
            .count();
        s.obs.with(|sh| {
            wire_damping = sh.cmd_at(session, damp_cmd_ns).map(|c| c.all_damping);
            undamped_cmds = sh
                .cmds_between(damp_cmd_ns, until_ns)
                .filter(|c| c.session == session && !c.all_damping)
                .count();
        });
    }
    Episode {
        result,
        wire_damping,
        undamped_ticks,
        undamped_cmds,
        damp_cmd_ns,
        fresh_cmd_ns,
    }
}

/// The verdict lines of an episode.
pub fn judge(ep: &Episode, r: &mut CheckResult, fails: &mut Vec<String>) -> Option<u64> {
    match &ep.result {
        Err(e) => {
            fails.push(e.clone());
            None
        }
        Ok(x) => {
            let n = x.ticks();
            if n > MAX_STALE_TICKS {
                fails.push(format!(
                    "{n} ticks from the last fresh state (tick {}) to damping (tick {})",
                    x.fresh_tick, x.damp_tick
                ));
            }
            match ep.wire_damping {
                Some(true) => {}
                Some(false) => fails.push(format!("the command of tick {} was not all-DAMPING", x.damp_tick)),
                None => r.note(format!(
                    "the command of tick {} was not received by the observer (telemetry says DAMPING)",
                    x.damp_tick
                )),
            }
            if ep.undamped_ticks + ep.undamped_cmds > 0 {
                fails.push(format!(
                    "not damping after the first damping tick: {} ticks, {} commands",
                    ep.undamped_ticks, ep.undamped_cmds
                ));
            }
            r.measure(
                "ticks from the last fresh state to all-DAMPING",
                n as f64,
                "ticks",
            );
            r.measure("last fresh tick", x.fresh_tick as f64, "");
            r.measure("first damping tick", x.damp_tick as f64, "");
            r.measure(
                "last fresh command → first damping command",
                ms(ep.damp_cmd_ns.saturating_sub(ep.fresh_cmd_ns)),
                "ms",
            );
            Some(n)
        }
    }
}

pub fn run(s: &mut Suite) -> Result<CheckResult> {
    let mut r = CheckResult::new(Check::StaleState);
    if let Err(e) = s.ensure_ready() {
        return not_ready(Check::StaleState, e);
    }
    s.obs.set_phase(Phase::Faults);
    let mut fails = Vec::new();
    let stop_ns = gaitd_rt::monotonic_ns();
    if !s.sim.as_mut().is_some_and(|p| p.signal(libc::SIGSTOP)) {
        fails.push("the simulator is not running".to_string());
        r.decide(&fails, "");
        return Ok(r);
    }
    let slept = s.sleep(PAUSE);
    let cont_ns = gaitd_rt::monotonic_ns();
    if let Some(p) = s.sim.as_mut() {
        p.signal(libc::SIGCONT);
    }
    slept?;
    let stood = s.wait_standing(cont_ns, STAND_BOUND)?;

    let ep = episode(s, stop_ns, cont_ns);
    let after = s.telemetry_between(stop_ns.saturating_sub(10_000_000), gaitd_rt::monotonic_ns());
    r.note(format!("controller: {}", transitions(&after, 8)));
    let n = judge(&ep, &mut r, &mut fails);
    let stale = s.telemetry_between(stop_ns, cont_ns);
    match rate_stats(&stale) {
        Some(st) => {
            r.measure("telemetry rate while stale", st.hz, "Hz");
            r.measure("missed deadlines while stale", st.missed as f64, "");
            if !alive(s, &stale, &st, &mut r) || st.tick_gaps > 0 {
                fails.push(format!(
                    "telemetry while stale: {:.2} Hz, {} ticks not received",
                    st.hz, st.tick_gaps
                ));
            }
        }
        None => fails.push("no telemetry while the state was stale".into()),
    }
    match &stood {
        Some(t) => r.measure(
            "SIGCONT → STANDING",
            t.header.stamp_ns.saturating_sub(cont_ns) as f64 * 1e-9,
            "s",
        ),
        None => fails.push(format!("not STANDING {} s after SIGCONT", STAND_BOUND.as_secs())),
    }
    r.measured = format!(
        "{} ticks to damping; {}",
        n.map_or("?".to_string(), |n| n.to_string()),
        match &stood {
            Some(t) => format!(
                "STANDING {:.2} s after resume",
                t.header.stamp_ns.saturating_sub(cont_ns) as f64 * 1e-9
            ),
            None => "did not stand again".into(),
        }
    );
    r.threshold = format!(
        "≤ {MAX_STALE_TICKS} ticks; damping until resumed; telemetry at rate ±{} %; STANDING ≤ {} s after resume",
        super::ALIVE_TOL * 100.0,
        STAND_BOUND.as_secs()
    );
    r.decide(
        &fails,
        "stale state → all-DAMPING within the bound, stands again on fresh state",
    );
    Ok(r)
}
