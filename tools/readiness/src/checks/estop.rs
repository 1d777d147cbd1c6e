//! 8 `estop_latency`: an ESTOP OperatorCmd; from its header stamp to the stamp of the first
//! all-damping LowCmd (its tick found in telemetry, the command itself checked on the wire)
//! must be at most 2 tick periods: the daemon reads the operator at the start of every tick,
//! so the next tick after the message already damps. Then STAND must not leave ESTOP.

use std::time::Duration;

use anyhow::Result;
use gaitd_schema::{controller_state as cs, operator_mode};

use super::{ms, not_ready};
use crate::analysis::{first_in_state, not_in_state, sent_ns, state_name};
use crate::cli::Check;
use crate::observer::Phase;
use crate::report::CheckResult;
use crate::suite::Suite;

/// The bound in tick periods.
pub const MAX_PERIODS: u64 = 2;
const LATCH_HOLD: Duration = Duration::from_millis(500);

pub fn run(s: &mut Suite) -> Result<CheckResult> {
    let mut r = CheckResult::new(Check::EstopLatency);
    if let Err(e) = s.ensure_ready() {
        return not_ready(Check::EstopLatency, e);
    }
    s.obs.set_phase(Phase::Faults);
    let session = s.session()?;
    let bound_ns = MAX_PERIODS * s.cfg.period_ns();
    let mut fails = Vec::new();
    let estop = s.operator(operator_mode::ESTOP, 0.0)?;
    let e_ns = estop.header.stamp_ns;
    s.sleep(Duration::from_millis(300))?;
    let latency_ms = judge_latency(s, session, e_ns, bound_ns, &mut r, &mut fails);
    let n = judge_latch(s, session, &mut r, &mut fails)?;
    r.measured = format!(
        "{} ms to all-DAMPING; latched for {} ms of STAND ({} ticks out)",
        latency_ms.map_or("?".into(), |l| format!("{l:.3}")),
        LATCH_HOLD.as_millis(),
        n
    );
    r.threshold = format!(
        "≤ {MAX_PERIODS} periods ({:.3} ms); 0 ticks out of ESTOP",
        ms(bound_ns)
    );
    r.decide(
        &fails,
        "ESTOP damped every joint within the bound and stayed latched",
    );
    Ok(r)
}

/// From the ESTOP's stamp `e_ns` to the first all-DAMPING command, within `bound_ns`, and
/// not damping already before it. Returns the latency in ms.
fn judge_latency(
    s: &Suite,
    session: u64,
    e_ns: u64,
    bound_ns: u64,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Option<f64> {
    let w = s.telemetry_between(e_ns.saturating_sub(50_000_000), gaitd_rt::monotonic_ns());
    let t = match first_in_state(&w, cs::ESTOP, e_ns) {
        None => {
            fails.push("no tick in ESTOP within 300 ms".into());
            return None;
        }
        Some(t) => t,
    };
    let cmd_ns = sent_ns(t);
    let latency = cmd_ns.saturating_sub(e_ns);
    let before = w.iter().rev().find(|x| x.header.stamp_ns < e_ns);
    let ticks = before.map(|b| t.tick.saturating_sub(b.tick));
    r.measure("ESTOP stamp → first all-DAMPING command stamp", ms(latency), "ms");
    r.measure("bound", ms(bound_ns), "ms");
    if let Some(k) = ticks {
        r.measure("ticks after the last tick before the ESTOP", k as f64, "ticks");
    }
    if latency > bound_ns {
        fails.push(format!("latency {:.3} ms > {:.3} ms", ms(latency), ms(bound_ns)));
    }
    if let Some(b) = before {
        if damping_before(b.controller_state) {
            fails.push(format!(
                "already {} before the ESTOP",
                state_name(b.controller_state)
            ));
        }
    }
    match s.obs.with(|sh| sh.cmd_at(session, cmd_ns).map(|c| c.all_damping)) {
        Some(true) => {}
        Some(false) => fails.push(format!("the command of tick {} was not all-DAMPING", t.tick)),
        None => r.note(format!(
            "the command of tick {} was not received by the observer (telemetry says ESTOP)",
            t.tick
        )),
    }
    Some(ms(latency))
}

/// The latch: STAND is ignored until the daemon restarts. Returns the ticks out of ESTOP
/// over [`LATCH_HOLD`] after STAND.
fn judge_latch(s: &mut Suite, session: u64, r: &mut CheckResult, fails: &mut Vec<String>) -> Result<usize> {
    let stand = s.operator(operator_mode::STAND, 0.0)?;
    s.sleep(LATCH_HOLD)?;
    let now = gaitd_rt::monotonic_ns();
    let w = s.telemetry_between(stand.header.stamp_ns, now);
    let (n, first) = not_in_state(&w, cs::ESTOP);
    let undamped = s.obs.with(|sh| {
        sh.cmds_between(stand.header.stamp_ns, now)
            .filter(|c| c.session == session && !c.all_damping)
            .count()
    });
    r.measure("ticks out of ESTOP after STAND", n as f64, "");
    r.measure("commands not all-DAMPING after STAND", undamped as f64, "");
    if w.is_empty() {
        fails.push("no telemetry after STAND".into());
    }
    if n + undamped > 0 {
        fails.push(format!(
            "not latched: {n} ticks left ESTOP (first {}), {undamped} commands not damping",
            first.map_or("?", |t| state_name(t.controller_state))
        ));
    }
    Ok(n)
}

fn damping_before(code: u32) -> bool {
    code == cs::ESTOP || code == cs::DAMPING
}
