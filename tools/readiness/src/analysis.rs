//! Verdict arithmetic over recorded telemetry: pure functions, tested on synthetic ticks.

use gaitd_schema::{controller_state as cs, Telemetry};
/// When a tick woke up and when its LowCmd was published: the daemon's telemetry holds the
/// deadline, wake-up minus deadline and publish minus wake-up (real-time clocking).
pub use gaitd_stallprobe::{sent_ns, woke_ns};

/// The controller damps every joint in these states.
pub fn damping_state(code: u32) -> bool {
    code == cs::DAMPING || code == cs::ESTOP
}

pub fn state_name(code: u32) -> &'static str {
    match code {
        cs::WAITING => "WAITING",
        cs::STANDING_UP => "STANDING_UP",
        cs::STANDING => "STANDING",
        cs::DAMPING => "DAMPING",
        cs::ESTOP => "ESTOP",
        cs::WALKING => "WALKING",
        _ => "unknown",
    }
}

/// Rate and timing over consecutive telemetry of one daemon.
#[derive(Debug, Clone, PartialEq)]
pub struct RateStats {
    /// Telemetry messages in the window.
    pub messages: usize,
    /// Last tick − first tick.
    pub ticks: u64,
    pub span_s: f64,
    pub hz: f64,
    /// Deadline misses the daemon counted in the window.
    pub missed: u64,
    /// Ticks whose telemetry the suite did not receive.
    pub tick_gaps: u64,
    pub max_period_ms: f64,
    pub compute_p99_us: f64,
    pub compute_max_us: f64,
}

pub fn rate_stats(w: &[Telemetry]) -> Option<RateStats> {
    let (first, last) = (w.first()?, w.last()?);
    if w.len() < 2 || last.tick <= first.tick {
        return None;
    }
    let span_s = last.header.stamp_ns.saturating_sub(first.header.stamp_ns) as f64 * 1e-9;
    let ticks = last.tick - first.tick;
    let tick_gaps = w
        .windows(2)
        .map(|p| p[1].tick.saturating_sub(p[0].tick).saturating_sub(1))
        .sum();
    let max_period_ms = w.iter().skip(1).map(|t| t.period_ns).max().unwrap_or(0) as f64 * 1e-6;
    let mut compute: Vec<f64> = w.iter().map(|t| t.compute_ns as f64 * 1e-3).collect();
    compute.sort_by(f64::total_cmp);
    Some(RateStats {
        messages: w.len(),
        ticks,
        span_s,
        hz: if span_s > 0.0 { ticks as f64 / span_s } else { 0.0 },
        missed: last.missed_deadlines.saturating_sub(first.missed_deadlines),
        tick_gaps,
        max_period_ms,
        compute_p99_us: percentile(&compute, 0.99),
        compute_max_us: compute.last().copied().unwrap_or(0.0),
    })
}

/// The control deadlines from the window's first tick to its last: ticks run plus deadlines
/// skipped. A tick that finished late but skipped nothing counts as a missed deadline too, so
/// ticks + missed would count it twice.
pub fn deadline_slots(w: &[Telemetry], period_ns: u64) -> u64 {
    match (w.first(), w.last()) {
        (Some(a), Some(b)) if period_ns > 0 => {
            (b.deadline_ns.saturating_sub(a.deadline_ns) + period_ns / 2) / period_ns
        }
        _ => 0,
    }
}

/// Why a deadline was missed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissCause {
    /// The loop woke up late after a tick whose own work fitted the period: the machine
    /// (scheduler, hypervisor) held it off.
    LateWake,
    /// A tick's own work (wake-up to command sent) took at least a period.
    Overrun,
}

/// One increment of the daemon's missed-deadline counter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Miss {
    pub tick: u64,
    pub count: u64,
    pub period_ms: f64,
    /// The longer compute of this tick and the one before, µs.
    pub compute_us: f64,
    pub cause: MissCause,
    /// The span the deadline was lost in: the previous tick's wake-up to this tick's command.
    pub from_ns: u64,
    pub to_ns: u64,
}

/// Every missed-deadline increment in `w` with its likely cause.
pub fn misses(w: &[Telemetry], nominal_period_ns: u64) -> Vec<Miss> {
    w.windows(2)
        .filter(|p| p[1].missed_deadlines > p[0].missed_deadlines)
        .map(|p| {
            let compute = p[0].compute_ns.max(p[1].compute_ns);
            Miss {
                tick: p[1].tick,
                count: p[1].missed_deadlines.saturating_sub(p[0].missed_deadlines),
                period_ms: p[1].period_ns as f64 * 1e-6,
                compute_us: compute as f64 * 1e-3,
                cause: if compute >= nominal_period_ns as i64 {
                    MissCause::Overrun
                } else {
                    MissCause::LateWake
                },
                from_ns: woke_ns(&p[0]),
                to_ns: sent_ns(&p[1]),
            }
        })
        .collect()
}

/// "tick 1895: 2 missed, period 10.13 ms, compute ≤ 169 µs (late wake-up)", joined.
pub fn describe_misses(m: &[Miss]) -> String {
    m.iter()
        .map(|x| {
            format!(
                "tick {}: {} missed, period {:.2} ms, compute ≤ {:.0} µs ({})",
                x.tick,
                x.count,
                x.period_ms,
                x.compute_us,
                match x.cause {
                    MissCause::LateWake => "late wake-up",
                    MissCause::Overrun => "overrun",
                }
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Nearest-rank percentile of sorted values (NaN if empty).
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    sorted[i]
}

/// The stale-state measurement: from the last tick that used a fresh state to the first
/// damping tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StaleToDamp {
    pub fresh_tick: u64,
    pub damp_tick: u64,
    /// Index of the damping tick in the slice.
    pub damp_index: usize,
}

impl StaleToDamp {
    pub fn ticks(&self) -> u64 {
        self.damp_tick.saturating_sub(self.fresh_tick)
    }
}

/// `w`: consecutive telemetry of one daemon starting a little before the state stopped. A
/// tick used a fresh state when its `state_seq` differs from the previous tick's; the first
/// tick is taken as fresh (start the slice early enough that a real fresh tick follows).
pub fn stale_to_damp(w: &[Telemetry]) -> Result<StaleToDamp, String> {
    let first = w.first().ok_or("no telemetry")?;
    if damping_state(first.controller_state) {
        return Err(format!(
            "the controller was already {} at tick {}",
            state_name(first.controller_state),
            first.tick
        ));
    }
    let mut fresh = first;
    for (i, p) in w.windows(2).enumerate() {
        let (prev, t) = (&p[0], &p[1]);
        if t.tick != prev.tick.wrapping_add(1) {
            return Err(format!(
                "telemetry of ticks {}..{} was not received",
                prev.tick.wrapping_add(1),
                t.tick
            ));
        }
        if damping_state(t.controller_state) {
            return Ok(StaleToDamp {
                fresh_tick: fresh.tick,
                damp_tick: t.tick,
                damp_index: i + 1,
            });
        }
        if t.state_seq != prev.state_seq {
            fresh = t;
        }
    }
    Err(format!(
        "no damping tick in {} ticks after tick {}",
        w.len(),
        first.tick
    ))
}

/// First tick at or after `from_ns` (header stamp) in `code`.
pub fn first_in_state(w: &[Telemetry], code: u32, from_ns: u64) -> Option<&Telemetry> {
    w.iter()
        .find(|t| t.header.stamp_ns >= from_ns && t.controller_state == code)
}

/// Ticks in `w` whose state is not `code` (with the first such tick).
pub fn not_in_state(w: &[Telemetry], code: u32) -> (usize, Option<&Telemetry>) {
    let bad: Vec<&Telemetry> = w.iter().filter(|t| t.controller_state != code).collect();
    (bad.len(), bad.first().copied())
}

/// Controller-state changes in `w`: "tick 10 STANDING_UP, tick 505 STANDING" (at most
/// `max`, then "…").
pub fn transitions(w: &[Telemetry], max: usize) -> String {
    let mut out = Vec::new();
    let mut prev = None;
    for t in w {
        if prev != Some(t.controller_state) {
            if out.len() == max {
                out.push("…".to_string());
                break;
            }
            out.push(format!("tick {} {}", t.tick, state_name(t.controller_state)));
            prev = Some(t.controller_state);
        }
    }
    out.join(", ")
}

/// Ticks per controller state in `w`: "WALKING 650, STANDING 9".
pub fn state_counts(w: &[Telemetry]) -> String {
    let mut counts: Vec<(u32, usize)> = Vec::new();
    for t in w {
        match counts.iter_mut().find(|c| c.0 == t.controller_state) {
            Some(c) => c.1 += 1,
            None => counts.push((t.controller_state, 1)),
        }
    }
    counts
        .iter()
        .map(|(s, n)| format!("{} {n}", state_name(*s)))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use gaitd_schema::Message;

    pub const PERIOD: u64 = 3_030_303;

    /// Synthetic telemetry: tick k at deadline k·period, using state `seqs[k]`.
    pub fn ticks(seqs: &[u64], states: &[u32]) -> Vec<Telemetry> {
        seqs.iter()
            .zip(states)
            .enumerate()
            .map(|(k, (seq, st))| {
                let mut t = Telemetry::empty(5);
                t.tick = 100 + k as u64;
                t.header.seq = t.tick + 2;
                t.deadline_ns = 1_000_000_000 + k as u64 * PERIOD;
                t.wake_latency_ns = 40_000;
                t.compute_ns = 6_000;
                t.period_ns = PERIOD as i64;
                t.header.stamp_ns = t.deadline_ns + 50_000;
                t.state_seq = *seq;
                t.controller_state = *st;
                t
            })
            .collect()
    }

    const S: u32 = cs::STANDING;
    const D: u32 = cs::DAMPING;

    #[test]
    fn the_command_stamp_is_rebuilt_from_telemetry() {
        let t = &ticks(&[1], &[S])[0];
        assert_eq!(sent_ns(t), 1_000_000_000 + 40_000 + 6_000);
    }

    #[test]
    fn two_stale_ticks_then_damping_counts_two() {
        // Fresh states until tick 103 (seq 7), then none: ticks 104 (stale 1) and 105
        // (stale 2 → damping, the default rule).
        let w = ticks(&[4, 5, 6, 7, 7, 7, 7], &[S, S, S, S, S, D, D]);
        let r = stale_to_damp(&w).unwrap();
        assert_eq!((r.fresh_tick, r.damp_tick, r.ticks()), (103, 105, 2));
        assert_eq!(r.damp_index, 5);
    }

    #[test]
    fn a_slow_daemon_counts_more_ticks() {
        let mut seqs = vec![1, 2, 3];
        let mut states = vec![S, S, S];
        seqs.extend([3; 9]);
        states.extend([S; 7]);
        states.extend([D; 2]);
        let r = stale_to_damp(&ticks(&seqs, &states)).unwrap();
        assert_eq!(r.ticks(), 8);
    }

    #[test]
    fn a_state_that_repeats_a_tick_is_not_fresh() {
        // The simulator's 1 kHz states land unevenly: a tick may reuse the previous state
        // once and still stand; freshness is per tick.
        let w = ticks(&[1, 2, 2, 3, 3, 3], &[S, S, S, S, S, D]);
        assert_eq!(stale_to_damp(&w).unwrap().ticks(), 2);
    }

    #[test]
    fn gaps_and_preconditions_are_errors_not_guesses() {
        let mut w = ticks(&[1, 2, 2, 2], &[S, S, S, D]);
        w.remove(2);
        assert!(stale_to_damp(&w).unwrap_err().contains("not received"));
        let w = ticks(&[1, 1], &[D, D]);
        assert!(stale_to_damp(&w).unwrap_err().contains("already DAMPING"));
        let w = ticks(&[1, 2, 3], &[S, S, S]);
        assert!(stale_to_damp(&w).unwrap_err().contains("no damping tick"));
        assert!(stale_to_damp(&[]).is_err());
    }

    #[test]
    fn rate_counts_ticks_over_stamps_and_reports_misses_and_gaps() {
        let seqs: Vec<u64> = (1..=331).collect();
        let mut w = ticks(&seqs, &[S; 331]);
        let r = rate_stats(&w).unwrap();
        assert_eq!(r.ticks, 330);
        assert!((r.hz - 1e9 / PERIOD as f64).abs() < 1e-6, "{}", r.hz);
        assert_eq!((r.missed, r.tick_gaps), (0, 0));
        w[200].period_ns = 9_000_000;
        w[330].missed_deadlines = 2;
        w.remove(10);
        let r = rate_stats(&w).unwrap();
        assert_eq!((r.missed, r.tick_gaps), (2, 1));
        assert_eq!(r.max_period_ms, 9.0);
        assert!((r.compute_p99_us - 6.0).abs() < 1e-9);
        assert!(rate_stats(&w[..1]).is_none());
    }

    #[test]
    fn deadline_slots_count_skips_once_and_late_ticks_not_at_all() {
        let seqs: Vec<u64> = (1..=6).collect();
        let mut w = ticks(&seqs, &[S; 6]);
        // Tick 102 sent late (a miss, nothing skipped); tick 104 woke after 2 skipped deadlines.
        for t in &mut w[2..] {
            t.missed_deadlines = 1;
        }
        for t in &mut w[4..] {
            t.deadline_ns += 2 * PERIOD;
            t.missed_deadlines = 3;
        }
        let st = rate_stats(&w).unwrap();
        assert_eq!((st.ticks, st.missed), (5, 3));
        assert_eq!(deadline_slots(&w, PERIOD), 7);
        assert_eq!(deadline_slots(&w[..1], PERIOD), 0);
        assert_eq!(deadline_slots(&w, 0), 0);
    }

    #[test]
    fn misses_are_attributed_to_late_wake_ups_or_overruns() {
        let seqs: Vec<u64> = (1..=6).collect();
        let mut w = ticks(&seqs, &[S; 6]);
        // Tick 102: woke 10 ms after the previous one, 2 deadlines skipped, short compute.
        w[2].period_ns = 10_000_000;
        for t in &mut w[2..] {
            t.missed_deadlines = 2;
        }
        // Tick 104: its own work took 4 ms.
        w[4].compute_ns = 4_000_000;
        for t in &mut w[4..] {
            t.missed_deadlines = 3;
        }
        let m = misses(&w, PERIOD);
        assert_eq!(m.len(), 2);
        assert_eq!((m[0].tick, m[0].count, m[0].cause), (102, 2, MissCause::LateWake));
        assert_eq!((m[1].tick, m[1].count, m[1].cause), (104, 1, MissCause::Overrun));
        assert_eq!(m[0].from_ns, woke_ns(&w[1]));
        assert_eq!(m[0].to_ns, sent_ns(&w[2]));
        let d = describe_misses(&m);
        assert!(
            d.starts_with("tick 102: 2 missed, period 10.00 ms, compute ≤ 6 µs (late wake-up); tick 104"),
            "{d}"
        );
    }

    #[test]
    fn state_queries() {
        let w = ticks(&[1, 2, 3, 4], &[S, cs::ESTOP, cs::ESTOP, S]);
        let t = first_in_state(&w, cs::ESTOP, 0).unwrap();
        assert_eq!(t.tick, 101);
        assert!(first_in_state(&w, cs::ESTOP, w[3].header.stamp_ns).is_none());
        let (n, first) = not_in_state(&w, cs::ESTOP);
        assert_eq!((n, first.unwrap().tick), (2, 100));
        assert_eq!(
            transitions(&w, 5),
            "tick 100 STANDING, tick 101 ESTOP, tick 103 STANDING"
        );
        assert_eq!(transitions(&w, 2), "tick 100 STANDING, tick 101 ESTOP, …");
        assert_eq!(state_counts(&w), "STANDING 2, ESTOP 2");
        assert_eq!(percentile(&[1.0, 2.0, 3.0], 0.5), 2.0);
        assert!(percentile(&[], 0.5).is_nan());
    }
}
