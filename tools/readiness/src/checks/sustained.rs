//! 3 `sustained_rate` and 4 `zero_allocations`, over one window of `--sustain-secs`: the
//! first half STAND, the second half WALK in the modes that walk (the planner plans every
//! tick; this half is also the limits check's provocation). Then STAND again.

use std::time::Duration;

use anyhow::Result;
use gaitd_schema::{controller_state as cs, operator_mode, Telemetry};

use super::{attribute, counted_misses, probe_summary, RATE_TOL};
use crate::analysis::{deadline_slots, misses, percentile, rate_stats, state_counts, RateStats};
use crate::cli::Check;
use crate::observer::Phase;
use crate::report::{CheckResult, Verdict};
use crate::suite::{Suite, STAND_BOUND};

/// Forward speed asked for on WALK, m/s.
const WALK_VX: f32 = 0.5;
/// Share of the WALK half's ticks free to walk (not damping or rising again after a stale
/// state, which the safety rules decide and the notes report) that must have planned.
const MIN_WALKING: f64 = 0.5;
/// And at least this share of the whole WALK half, so that a half spent recovering is no pass.
const MIN_WALKING_OF_HALF: f64 = 0.2;

fn describe_stats(name: &str, st: &RateStats) -> String {
    format!(
        "{name}: {} ticks in {:.2} s = {:.2} Hz, {} missed, {} not received, longest period {:.2} ms, compute p99 {:.0} µs max {:.0} µs",
        st.ticks, st.span_s, st.hz, st.missed, st.tick_gaps, st.max_period_ms, st.compute_p99_us, st.compute_max_us
    )
}

/// What the window observed: its bounds, its telemetry (whole and by half), and what came
/// after it.
struct Window {
    walks: bool,
    t0: u64,
    t2: u64,
    all: Vec<Telemetry>,
    stand_w: Vec<Telemetry>,
    walk_w: Vec<Telemetry>,
    /// The tick of the daemon's first telemetry answering a state (its counter arms a second
    /// later).
    first_state_tick: Option<u64>,
    tele_invalid: u64,
    /// STANDING again within [`STAND_BOUND`] after the window.
    standing_again: bool,
}

pub fn run(s: &mut Suite) -> Result<(CheckResult, CheckResult)> {
    if let Err(e) = s.ensure_ready() {
        let d = format!("not ready: {e:#}");
        return Ok((
            CheckResult::with_verdict(Check::SustainedRate, Verdict::Fail, &d),
            CheckResult::with_verdict(Check::ZeroAllocations, Verdict::Fail, &d),
        ));
    }
    let w = observe_window(s)?;
    Ok((rate_verdict(s, &w), alloc_verdict(s, &w)))
}

/// STAND for the first half, WALK for the second (in the modes that walk), then STAND again;
/// collects the window's telemetry.
fn observe_window(s: &mut Suite) -> Result<Window> {
    let session = s.session()?;
    let walks = s.cfg.walks();
    let total = Duration::from_secs_f64(s.cfg.sustain_secs);
    let half = if walks { total / 2 } else { total };

    s.obs.set_phase(Phase::Stand);
    let t0 = gaitd_rt::monotonic_ns();
    s.sleep(half)?;
    let t1 = gaitd_rt::monotonic_ns();
    if walks {
        s.operator(operator_mode::WALK, WALK_VX)?;
        s.obs.set_phase(Phase::Walk);
        s.sleep(half)?;
    }
    let t2 = gaitd_rt::monotonic_ns();
    s.operator(operator_mode::STAND, 0.0)?;
    s.obs.set_phase(Phase::Stand);
    let standing_again = s.wait_standing(t2, STAND_BOUND)?.is_some();

    let all = s.telemetry_between(t0, t2);
    let stand_w: Vec<Telemetry> = all.iter().filter(|t| t.header.stamp_ns < t1).copied().collect();
    let walk_w: Vec<Telemetry> = all.iter().filter(|t| t.header.stamp_ns >= t1).copied().collect();
    let first_state_tick = s.obs.with(|sh| {
        sh.telemetry
            .iter()
            .find(|t| t.header.session == session && t.state_seq > 0)
            .map(|t| t.tick)
    });
    let tele_invalid = s.obs.with(|sh| sh.telemetry_invalid);
    Ok(Window {
        walks,
        t0,
        t2,
        all,
        stand_w,
        walk_w,
        first_state_tick,
        tele_invalid,
        standing_again,
    })
}

/// 3: the rate over the whole window, each half, and (walking) the planner's share.
fn rate_verdict(s: &Suite, w: &Window) -> CheckResult {
    let mut rate = CheckResult::new(Check::SustainedRate);
    let mut fails = Vec::new();
    let whole = whole_window_rate(s, w, &mut rate, &mut fails);
    window_notes(w, &mut rate);
    let walk_summary = if w.walks {
        walk_half(s, &w.walk_w, &mut rate, &mut fails)
    } else {
        String::new()
    };
    if !w.standing_again {
        fails.push(format!(
            "not STANDING {} s after WALK ended",
            STAND_BOUND.as_secs()
        ));
    }
    rate.measured = match whole {
        Some(head) => format!("{head}{walk_summary}"),
        None => "no telemetry".into(),
    };
    rate.threshold = rate_threshold(s, w.walks);
    rate.decide(
        &fails,
        &format!(
            "{} s at the nominal rate without a missed deadline{}",
            s.cfg.sustain_secs,
            if w.walks { " (half STAND, half WALK)" } else { "" }
        ),
    );
    rate
}

/// The deadline rules over the whole window: misses (those of machine stalls apart), the
/// timer's rate, telemetry gaps. Returns the start of the measured text, or None without
/// telemetry.
fn whole_window_rate(
    s: &Suite,
    w: &Window,
    rate: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Option<String> {
    let Some(st) = rate_stats(&w.all) else {
        fails.push("no telemetry in the window".to_string());
        return None;
    };
    let m = misses(&w.all, s.cfg.period_ns());
    let (machine, rest, lines) = attribute(s, &m);
    let counted = counted_misses(s, machine, rest);
    if counted > s.cfg.allow_missed {
        fails.push(format!(
            "{} missed deadlines ({machine} of them during machine stalls the probe saw)",
            st.missed
        ));
    }
    // The timer itself: the deadlines it passed over the window, run or skipped (the
    // misses are judged above).
    let timer_hz = deadline_slots(&w.all, s.cfg.period_ns()) as f64 / st.span_s.max(1e-9);
    if (timer_hz / s.cfg.rate_hz - 1.0).abs() > RATE_TOL {
        fails.push(format!("timer at {timer_hz:.2} Hz"));
    }
    if st.tick_gaps > 0 {
        fails.push(format!("{} ticks' telemetry not received", st.tick_gaps));
    }
    for (name, value, unit) in [
        ("rate", st.hz, "Hz"),
        ("missed deadlines", st.missed as f64, ""),
        ("of them during machine stalls (stall probe)", machine as f64, ""),
        ("missed deadlines counted", counted as f64, ""),
        ("ticks", st.ticks as f64, ""),
        (
            "telemetry not received (sequence gaps)",
            st.tick_gaps as f64,
            "ticks",
        ),
        ("longest tick period", st.max_period_ms, "ms"),
        ("compute p99", st.compute_p99_us, "µs"),
    ] {
        rate.measure(name, value, unit);
    }
    rate.note(describe_stats("whole window", &st));
    for l in lines {
        rate.note(format!("missed: {l}"));
    }
    rate.note(format!(
        "machine stall probe in the window: {}",
        probe_summary(s, w.t0, w.t2)
    ));
    let missed_summary = format!("{} missed ({machine} in machine stalls)", st.missed);
    Some(format!(
        "{:.2} Hz, {missed_summary}, {} gaps over {:.1} s",
        st.hz, st.tick_gaps, st.span_s
    ))
}

/// Validation failures, stale states and rejects over the window, and each half's states and
/// rate.
fn window_notes(w: &Window, rate: &mut CheckResult) {
    if w.tele_invalid > 0 {
        rate.note(format!("{} telemetry messages failed validation", w.tele_invalid));
    }
    if let (Some(a), Some(b)) = (w.all.first(), w.all.last()) {
        let mut rejects = [0u32; gaitd_schema::NUM_REJECT_REASONS];
        for (i, r) in rejects.iter_mut().enumerate() {
            *r = b.rejects[i].wrapping_sub(a.rejects[i]);
        }
        rate.note(format!(
            "in the window: {} stale-state ticks, rejected messages: {}",
            b.stale_state_ticks.saturating_sub(a.stale_state_ticks),
            gaitd_schema::RejectCounts(&rejects)
        ));
    }
    rate.note(format!("STAND half states: {}", state_counts(&w.stand_w)));
    if w.walks {
        rate.note(format!("WALK half states: {}", state_counts(&w.walk_w)));
    }
    if let Some(x) = rate_stats(&w.stand_w) {
        rate.note(describe_stats("STAND half", &x));
        rate.measure("STAND half missed deadlines", x.missed as f64, "");
    }
}

/// The WALK half: its rate, the share of ticks the learned controller drove, the plan times.
/// Returns the measured text's WALK part.
fn walk_half(s: &Suite, walk_w: &[Telemetry], rate: &mut CheckResult, fails: &mut Vec<String>) -> String {
    if let Some(x) = rate_stats(walk_w) {
        rate.note(describe_stats("WALK half", &x));
        rate.measure("WALK half missed deadlines", x.missed as f64, "");
    }
    let planned = walk_w
        .iter()
        .filter(|t| t.controller_state == cs::WALKING && (s.cfg.mode != "mppi" || t.plan_iterations > 0))
        .count();
    let free = walk_w
        .iter()
        .filter(|t| !matches!(t.controller_state, cs::DAMPING | cs::STANDING_UP))
        .count();
    let share = planned as f64 / free.max(1) as f64;
    let share_of_half = planned as f64 / walk_w.len().max(1) as f64;
    let mut plan: Vec<f64> = walk_w
        .iter()
        .filter(|t| t.plan_iterations > 0)
        .map(|t| t.plan_ns as f64 * 1e-3)
        .collect();
    plan.sort_by(f64::total_cmp);
    let fallbacks = walk_w.iter().filter(|t| t.plan_fallback != 0).count();
    rate.measure(
        "WALK ticks free to walk driven by the learned controller",
        share * 100.0,
        "%",
    );
    rate.measure(
        "WALK half driven by the learned controller",
        share_of_half * 100.0,
        "%",
    );
    if s.cfg.mode == "mppi" {
        rate.measure("plan p99", percentile(&plan, 0.99), "µs");
        rate.measure("plan max", plan.last().copied().unwrap_or(0.0), "µs");
        rate.measure("plan fallbacks (warm-start action used)", fallbacks as f64, "");
    }
    if share < MIN_WALKING || share_of_half < MIN_WALKING_OF_HALF {
        fails.push(format!(
            "only {:.0} % of the WALK ticks free to walk ({:.0} % of the WALK half) were driven by the {} controller",
            share * 100.0,
            share_of_half * 100.0,
            s.cfg.mode
        ));
    }
    format!(
        ", WALK {:.0} % planned, plan p99 {:.0} µs",
        share * 100.0,
        percentile(&plan, 0.99)
    )
}

fn rate_threshold(s: &Suite, walks: bool) -> String {
    format!(
        "{} Hz ±{} %, missed ≤ {}{}, 0 gaps{}",
        s.cfg.rate_hz,
        RATE_TOL * 100.0,
        s.cfg.allow_missed,
        if s.cfg.excuse_stalls {
            " (not counting machine stalls)"
        } else {
            ""
        },
        if walks {
            ", ≥ 50 % of the WALK ticks free to walk and ≥ 20 % of the WALK half planned"
        } else {
            ""
        }
    )
}

/// 4: the loop's heap operations over the window, from the telemetry counter (armed a second
/// after the daemon's first state).
fn alloc_verdict(s: &Suite, w: &Window) -> CheckResult {
    let mut alloc = CheckResult::new(Check::ZeroAllocations);
    let mut fails = Vec::new();
    match (w.all.first(), w.all.last()) {
        (Some(a), Some(b)) => {
            let delta = b.loop_allocations.wrapping_sub(a.loop_allocations);
            // The daemon counts from one second (rate_hz ticks) after its first state.
            let armed_at = w
                .first_state_tick
                .map(|t| t.saturating_add(s.cfg.rate_hz.round() as u64));
            let armed = armed_at.is_some_and(|t| a.tick >= t);
            if !armed {
                fails.push(format!(
                    "the window starts at tick {} before the daemon's counter is armed (tick {:?})",
                    a.tick, armed_at
                ));
            }
            if delta != 0 {
                fails.push(format!("{delta} heap operations in the loop during the window"));
            }
            alloc.measure(
                "heap operations in the loop (allocations + frees)",
                delta as f64,
                "",
            );
            alloc.measure("ticks in the window", b.tick.saturating_sub(a.tick) as f64, "");
            alloc.measure("counter at window start", a.loop_allocations as f64, "");
            alloc.measured = format!(
                "{delta} over {} ticks ({:.1} s{})",
                b.tick.saturating_sub(a.tick),
                b.header.stamp_ns.saturating_sub(a.header.stamp_ns) as f64 * 1e-9,
                if w.walks { ", STAND and WALK" } else { "" }
            );
        }
        _ => {
            fails.push("no telemetry in the window".into());
            alloc.measured = "no telemetry".into();
        }
    }
    alloc.threshold = "0 (telemetry loop_allocations delta)".into();
    alloc.decide(&fails, "the loop made no heap allocation or free over the window");
    alloc
}
