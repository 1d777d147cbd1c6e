//! Loop statistics: fixed-bound histograms allocated at start-up (recording never resizes
//! them) and the summary printed at exit.

use std::fmt::Write as _;

use gaitd_schema::{RejectCounts, RejectReason, NUM_REJECT_REASONS};
use hdrhistogram::Histogram;

const MAX_NS: u64 = 10_000_000_000;

pub struct LoopStats {
    pub ticks: u64,
    pub missed_deadlines: u64,
    pub stale_state_ticks: u64,
    pub rejects: [u32; NUM_REJECT_REASONS],
    pub peer_restarts: u64,
    pub started_ns: u64,
    pub last_ns: u64,
    pub wake_latency: Histogram<u64>,
    pub compute: Histogram<u64>,
    pub state_to_cmd: Histogram<u64>,
    pub period: Histogram<u64>,
    pub plan: Histogram<u64>,
    /// Ticks whose plan fell back to the warm-start action (deadline or invalid returns).
    pub plan_fallbacks: u64,
    /// Heap allocations inside the loop (counted by `gaitd_rt::alloc`), as in telemetry.
    pub loop_allocations: u64,
    /// Heap frees inside the loop.
    pub loop_frees: u64,
    /// Ticks run while allocations were counted.
    pub counted_ticks: u64,
    /// Telemetry the loop could not hand over (queue full) or its thread could not publish.
    pub telemetry_dropped: u64,
    /// The planner and its budget (empty without one).
    pub planner: String,
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_NS, 3).expect("static histogram bounds are valid")
}

impl LoopStats {
    pub fn new(now_ns: u64) -> Self {
        LoopStats {
            ticks: 0,
            missed_deadlines: 0,
            stale_state_ticks: 0,
            rejects: [0; NUM_REJECT_REASONS],
            peer_restarts: 0,
            started_ns: now_ns,
            last_ns: now_ns,
            wake_latency: histogram(),
            compute: histogram(),
            state_to_cmd: histogram(),
            period: histogram(),
            plan: histogram(),
            plan_fallbacks: 0,
            loop_allocations: 0,
            loop_frees: 0,
            counted_ticks: 0,
            telemetry_dropped: 0,
            planner: String::new(),
        }
    }

    /// Records a value clamped into the histogram's fixed range (never resizes).
    pub fn record(h: &mut Histogram<u64>, ns: i64) {
        h.saturating_record((ns.max(1) as u64).min(MAX_NS));
    }

    pub fn reject(&mut self, r: RejectReason) {
        self.rejects[r as usize] = self.rejects[r as usize].saturating_add(1);
    }

    pub fn summary(&self) -> String {
        let secs = (self.last_ns.saturating_sub(self.started_ns)) as f64 * 1e-9;
        let rate = if secs > 0.0 { self.ticks as f64 / secs } else { 0.0 };
        let mut s = String::new();
        let _ = writeln!(s, "gaitd loop summary");
        let _ = writeln!(
            s,
            "  ticks {}  over {:.2} s  rate {:.1} Hz",
            self.ticks, secs, rate
        );
        let _ = writeln!(
            s,
            "  missed deadlines {}  stale-state ticks {}  peer restarts {}",
            self.missed_deadlines, self.stale_state_ticks, self.peer_restarts
        );
        let _ = writeln!(
            s,
            "  {:<22} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "µs", "p50", "p99", "p99.9", "max", "n"
        );
        for (name, h) in [
            ("wake latency", &self.wake_latency),
            ("compute", &self.compute),
            ("state → command", &self.state_to_cmd),
            ("tick period", &self.period),
            ("plan", &self.plan),
        ] {
            if h.is_empty() {
                continue;
            }
            let us = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
            let _ = writeln!(
                s,
                "  {:<22} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9}",
                name,
                us(0.5),
                us(0.99),
                us(0.999),
                h.max() as f64 / 1000.0,
                h.len()
            );
        }
        if !self.planner.is_empty() {
            let _ = writeln!(s, "  planner {}", self.planner);
        }
        if !self.plan.is_empty() {
            let _ = writeln!(s, "  plan fallbacks {}", self.plan_fallbacks);
        }
        let _ = writeln!(s, "  telemetry dropped {}", self.telemetry_dropped);
        let _ = writeln!(
            s,
            "  allocations in loop {}  frees in loop {}  counted over {} ticks",
            self.loop_allocations, self.loop_frees, self.counted_ticks
        );
        let _ = writeln!(s, "  rejected messages: {}", RejectCounts(&self.rejects));
        s
    }
}
