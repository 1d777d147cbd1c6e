//! Recording: fixed-bound histograms fed from telemetry and command samples, the run's counters
//! (misses, lost telemetry, restarts) and the per-tick timeline. Pure logic, no IPC: the live
//! loop and the tests feed it the same way.

use gaitd_schema::validate::{accept, SeqEvent, SeqTracker};
use gaitd_schema::{LowCmd, Telemetry};
use gaitd_stallprobe::MissSpan;
use std::collections::HashMap;

use hdrhistogram::Histogram;

/// Upper bound of every histogram, ns (10 s: a stopped process, not a late tick).
pub const MAX_NS: u64 = 10_000_000_000;
/// Significant decimal digits the histograms keep (0.1 % value resolution).
pub const SIGFIG: u8 = 3;
/// Distinct deadline steps tracked (more means the deadlines are not a grid).
const MAX_DISTINCT_STEPS: usize = 64;
/// Timeline rows kept at most (about 100 minutes at 330 Hz): the timeline is allocated up front,
/// so this bounds its memory.
pub const TIMELINE_MAX_ROWS: usize = 2_000_000;

/// The recorded metrics, in report order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MetricId {
    Jitter = 0,
    WakeLatency,
    Compute,
    Plan,
    StateToCmd,
    IpcCmd,
    TelemetryDelivery,
}

pub const NUM_METRICS: usize = 7;

impl MetricId {
    pub const ALL: [MetricId; NUM_METRICS] = [
        MetricId::Jitter,
        MetricId::WakeLatency,
        MetricId::Compute,
        MetricId::Plan,
        MetricId::StateToCmd,
        MetricId::IpcCmd,
        MetricId::TelemetryDelivery,
    ];

    /// Stable name used in the JSON, the CSV and by `--compare`.
    pub const fn key(self) -> &'static str {
        match self {
            MetricId::Jitter => "tick_jitter",
            MetricId::WakeLatency => "wake_latency",
            MetricId::Compute => "compute",
            MetricId::Plan => "plan",
            MetricId::StateToCmd => "state_to_cmd",
            MetricId::IpcCmd => "ipc_cmd",
            MetricId::TelemetryDelivery => "telemetry_delivery",
        }
    }

    pub const fn label(self) -> &'static str {
        match self {
            MetricId::Jitter => "tick jitter |period − nominal|",
            MetricId::WakeLatency => "wake latency (wake − deadline)",
            MetricId::Compute => "compute (wake → command)",
            MetricId::Plan => "plan time",
            MetricId::StateToCmd => "state → command",
            MetricId::IpcCmd => "IPC: LowCmd publish → profiler read",
            MetricId::TelemetryDelivery => "IPC: telemetry delivery (incl. poll wait)",
        }
    }

    /// Whether `--compare` may fail on it. Telemetry delivery depends on when the profiler
    /// happens to poll (up to a period), so it is shown but never gates.
    pub const fn gated(self) -> bool {
        !matches!(self, MetricId::TelemetryDelivery)
    }
}

/// One fixed-bound histogram and what had to be clamped into it.
#[derive(Debug, Clone)]
pub struct Metric {
    pub id: MetricId,
    pub hist: Histogram<u64>,
    /// Negative values, recorded as the lowest bound.
    pub below: u64,
    /// Values above [`MAX_NS`], recorded as the bound.
    pub above: u64,
    /// The exact largest value seen, ns (the histogram's max is rounded to its resolution).
    pub max_ns: i64,
}

impl Metric {
    pub fn new(id: MetricId) -> Metric {
        Metric {
            id,
            hist: Histogram::new_with_bounds(1, MAX_NS, SIGFIG).expect("static histogram bounds are valid"),
            below: 0,
            above: 0,
            max_ns: i64::MIN,
        }
    }

    /// Records `ns` clamped into [1, MAX_NS]; the histogram never resizes. Zero is recorded as
    /// 1 ns without counting (a jitter of exactly 0 is a real value, below the resolution).
    pub fn record(&mut self, ns: i64) {
        self.max_ns = self.max_ns.max(ns);
        let v = if ns < 0 {
            self.below += 1;
            1
        } else if ns as u64 > MAX_NS {
            self.above += 1;
            MAX_NS
        } else {
            (ns as u64).max(1)
        };
        self.hist.saturating_record(v);
    }

    pub fn count(&self) -> u64 {
        self.hist.len()
    }

    pub fn clamped(&self) -> u64 {
        self.below + self.above
    }

    /// The value at quantile `q`, µs (NaN when empty).
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.hist.is_empty() {
            return f64::NAN;
        }
        self.hist.value_at_quantile(q) as f64 / 1000.0
    }

    /// The exact maximum, µs (NaN when empty).
    pub fn max_us(&self) -> f64 {
        if self.hist.is_empty() {
            return f64::NAN;
        }
        self.max_ns as f64 / 1000.0
    }

    pub fn mean_us(&self) -> f64 {
        if self.hist.is_empty() {
            return f64::NAN;
        }
        self.hist.mean() / 1000.0
    }
}

/// One tick of the timeline (compact: 5 minutes is about 100 000 rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Row {
    /// Telemetry stamp minus the run's first stamp, ns.
    pub t_ns: u64,
    pub tick: u64,
    /// Signed period, ns (`None` on a session's first tick: there is no previous wake).
    pub period_ns: Option<i32>,
    pub wake_latency_ns: Option<i32>,
    pub compute_ns: i32,
    pub plan_ns: Option<i32>,
    pub state_to_cmd_ns: Option<i32>,
    /// Deadline misses in the run up to and including this tick.
    pub missed: u32,
}

fn sat32(v: i64) -> i32 {
    v.clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

fn saturate_i64(v: i128) -> i64 {
    v.clamp(i64::MIN as i128, i64::MAX as i128) as i64
}

/// `to − from`, ns, saturated: a corrupt stamp must not overflow (it is clamped when recorded).
fn elapsed_ns(from: u64, to: u64) -> i64 {
    saturate_i64(to as i128 - from as i128)
}

/// The cumulative counters of one daemon session (one `header.session`).
#[derive(Debug, Clone, Copy, Default)]
struct Session {
    first_tick: u64,
    last_tick: u64,
    first_stamp_ns: u64,
    last_stamp_ns: u64,
    base_missed: u64,
    base_stale: u64,
    base_alloc: u64,
    missed: u64,
    stale: u64,
    alloc: u64,
    /// The previous accepted sample's (seq, deadline), for the period inferred from deadlines.
    prev: Option<(u64, u64)>,
}

impl Session {
    fn start(t: &Telemetry, fresh: bool) -> Session {
        // A daemon seen from its first tick (or a restart inside the run) counted everything
        // within the run; one joined midway has history before it.
        let fresh = fresh || t.tick == 0;
        let base = |v: u64| if fresh { 0 } else { v };
        Session {
            first_tick: t.tick,
            last_tick: t.tick,
            first_stamp_ns: t.header.stamp_ns,
            last_stamp_ns: t.header.stamp_ns,
            base_missed: base(t.missed_deadlines),
            base_stale: base(t.stale_state_ticks),
            base_alloc: base(t.loop_allocations as u64),
            missed: t.missed_deadlines,
            stale: t.stale_state_ticks,
            alloc: t.loop_allocations as u64,
            prev: None,
        }
    }

    fn ticks(&self) -> u64 {
        self.last_tick.saturating_sub(self.first_tick) + 1
    }
    /// Tick intervals and the time they took (for the rate while the daemon ran).
    fn intervals(&self) -> (u64, u64) {
        (
            self.ticks() - 1,
            self.last_stamp_ns.saturating_sub(self.first_stamp_ns),
        )
    }
    fn missed(&self) -> u64 {
        self.missed.saturating_sub(self.base_missed)
    }
    fn stale(&self) -> u64 {
        self.stale.saturating_sub(self.base_stale)
    }
    fn alloc(&self) -> u64 {
        self.alloc.saturating_sub(self.base_alloc)
    }
}

/// Counters summed over closed sessions.
#[derive(Debug, Clone, Copy, Default)]
struct Totals {
    ticks: u64,
    intervals: u64,
    interval_ns: u64,
    missed: u64,
    stale: u64,
    alloc: u64,
}

#[derive(Debug, Clone, Copy)]
pub struct RecorderConfig {
    /// The nominal tick period, ns (jitter and budget are relative to it).
    pub nominal_period_ns: u64,
    /// Samples stamped before this (monotonic ns) are history from before the run: skipped.
    pub start_ns: u64,
    /// Timeline rows to allocate up front (so recording does not stall on a reallocation).
    pub timeline_capacity: usize,
}

/// Everything recorded in one run.
#[derive(Debug, Clone)]
pub struct Recorder {
    pub cfg: RecorderConfig,
    pub metrics: Vec<Metric>,
    seq: SeqTracker,
    session: Option<Session>,
    closed: Totals,
    /// Steps between consecutive deadlines, ns → how often (a few distinct values: the
    /// daemon's integer period and its multiples where ticks were skipped).
    deadline_steps: HashMap<u64, u64>,
    first_stamp_ns: Option<u64>,
    last_stamp_ns: u64,
    /// Monotonic time the last accepted telemetry sample was received.
    pub last_recv_ns: Option<u64>,
    pub received: u64,
    /// Telemetry the daemon published that never reached us (sequence gaps).
    pub lost: u64,
    /// Telemetry that failed validation (wrong schema, stale or repeated sequence).
    pub rejected: u64,
    /// Samples from before the run started (the service's history), skipped.
    pub history_skipped: u64,
    /// New daemon sessions after the first.
    pub restarts: u64,
    /// Ticks without a deadline (the daemon in lockstep).
    pub lockstep_ticks: u64,
    pub plan_ticks: u64,
    pub plan_fallbacks: u64,
    pub commands_seen: u64,
    /// Commands published between two profiler wake-ups that it never read (latest-value queue).
    pub commands_skipped: u64,
    last_cmd: Option<(u64, u64)>,
    pub timeline: Vec<Row>,
    pub timeline_dropped: u64,
    /// Times (ns since the first stamp) at which the miss counter went up.
    pub miss_times_ns: Vec<u64>,
    /// Times (ns since the first stamp) of the first tick of each restarted daemon.
    pub restart_times_ns: Vec<u64>,
    /// Where each miss-counter increase happened (monotonic ns), for the stall probe.
    pub miss_spans: Vec<MissSpan>,
    /// Each plan fallback's tick (wake-up to command), for the stall probe.
    pub fallback_spans: Vec<MissSpan>,
    /// The planner budget the daemon last reported (`gaitd_schema::plan_budget`; zeros
    /// without a planner).
    pub plan_budget: [u32; 5],
    /// The previous accepted sample of the current session.
    prev: Option<Telemetry>,
}

impl Recorder {
    pub fn new(cfg: RecorderConfig) -> Recorder {
        Recorder {
            cfg,
            metrics: MetricId::ALL.iter().map(|&id| Metric::new(id)).collect(),
            seq: SeqTracker::new(),
            session: None,
            closed: Totals::default(),
            deadline_steps: HashMap::new(),
            first_stamp_ns: None,
            last_stamp_ns: 0,
            last_recv_ns: None,
            received: 0,
            lost: 0,
            rejected: 0,
            history_skipped: 0,
            restarts: 0,
            lockstep_ticks: 0,
            plan_ticks: 0,
            plan_fallbacks: 0,
            commands_seen: 0,
            commands_skipped: 0,
            last_cmd: None,
            timeline: Vec::with_capacity(cfg.timeline_capacity.min(TIMELINE_MAX_ROWS)),
            timeline_dropped: 0,
            miss_times_ns: Vec::new(),
            restart_times_ns: Vec::new(),
            miss_spans: Vec::new(),
            fallback_spans: Vec::new(),
            plan_budget: [0; 5],
            prev: None,
        }
    }

    pub fn metric(&self, id: MetricId) -> &Metric {
        &self.metrics[id as usize]
    }

    fn rec(&mut self, id: MetricId, ns: i64) {
        self.metrics[id as usize].record(ns);
    }

    /// The first recorded telemetry stamp (monotonic ns), once the run has started.
    pub fn first_stamp_ns(&self) -> Option<u64> {
        self.first_stamp_ns
    }

    /// Whether any tick was recorded (the run has started).
    pub fn started(&self) -> bool {
        self.first_stamp_ns.is_some()
    }

    /// One telemetry sample, received at `recv_ns` (monotonic).
    pub fn on_telemetry(&mut self, t: &Telemetry, recv_ns: u64) {
        if t.header.stamp_ns < self.cfg.start_ns {
            self.history_skipped += 1;
            return;
        }
        let event = match accept(t, &mut self.seq) {
            Ok(e) => e,
            Err(_) => {
                self.rejected += 1;
                return;
            }
        };
        self.received += 1;
        self.last_recv_ns = Some(recv_ns);
        match event {
            SeqEvent::InOrder => {}
            SeqEvent::Gap { missed } => self.lost += missed,
            SeqEvent::NewSession => {
                self.close_session();
                self.restarts += 1;
                self.prev = None;
            }
        }
        let missed_before = self.missed_deadlines();
        self.update_session(t);
        let first = *self.first_stamp_ns.get_or_insert(t.header.stamp_ns);
        self.last_stamp_ns = self.last_stamp_ns.max(t.header.stamp_ns);
        let t_ns = t.header.stamp_ns.saturating_sub(first);
        if self.restarts as usize > self.restart_times_ns.len() {
            self.restart_times_ns.push(t_ns);
        }
        let missed = self.missed_deadlines();
        if missed > missed_before {
            self.miss_times_ns.push(t_ns);
            if let Some(span) = self.prev.as_ref().and_then(|p| MissSpan::between(p, t)) {
                self.miss_spans.push(span);
            }
        }
        self.prev = Some(*t);
        if t.plan_budget != [0; 5] {
            self.plan_budget = t.plan_budget;
        }
        self.record_tick(t, recv_ns, t_ns, missed);
    }

    /// The current session's counters from `t` (or a new session), and the step of the
    /// daemon's schedule between consecutive samples.
    fn update_session(&mut self, t: &Telemetry) {
        let session = match &mut self.session {
            Some(s) => {
                s.last_tick = t.tick;
                s.last_stamp_ns = t.header.stamp_ns;
                s.missed = t.missed_deadlines;
                s.stale = t.stale_state_ticks;
                s.alloc = t.loop_allocations as u64;
                s
            }
            None => self.session.insert(Session::start(t, self.restarts > 0)),
        };
        // Only consecutive samples with deadlines give a step of the daemon's schedule.
        if let Some((prev_seq, prev_deadline)) = session.prev {
            if t.header.seq == prev_seq + 1 && prev_deadline > 0 && t.deadline_ns > prev_deadline {
                let step = t.deadline_ns - prev_deadline;
                if self.deadline_steps.len() < MAX_DISTINCT_STEPS || self.deadline_steps.contains_key(&step) {
                    *self.deadline_steps.entry(step).or_insert(0) += 1;
                }
            }
        }
        session.prev = Some((t.header.seq, t.deadline_ns));
    }

    /// The tick's latencies into the histograms, its plan fallback, and its timeline row
    /// (`t_ns` from the first sample, `missed` so far).
    fn record_tick(&mut self, t: &Telemetry, recv_ns: u64, t_ns: u64, missed: u64) {
        self.rec(
            MetricId::TelemetryDelivery,
            elapsed_ns(t.header.stamp_ns, recv_ns),
        );
        // The daemon's first tick measures its period from set-up, not from a previous wake.
        let period = (t.tick > 0).then_some(t.period_ns);
        if let Some(p) = period {
            let jitter = (p as i128 - self.cfg.nominal_period_ns as i128).abs();
            self.rec(MetricId::Jitter, saturate_i64(jitter));
        }
        let wake = (t.deadline_ns > 0).then_some(t.wake_latency_ns);
        match wake {
            Some(w) => self.rec(MetricId::WakeLatency, w),
            None => self.lockstep_ticks += 1,
        }
        self.rec(MetricId::Compute, t.compute_ns);
        let plan = (t.plan_ns > 0).then_some(t.plan_ns);
        if let Some(p) = plan {
            self.plan_ticks += 1;
            self.rec(MetricId::Plan, p);
        }
        if t.plan_fallback != 0 {
            self.plan_fallbacks += 1;
            // From the deadline, not the wake-up: a tick woken late has less time to plan.
            let woke = gaitd_stallprobe::woke_ns(t);
            self.fallback_spans.push(MissSpan {
                from_ns: if t.deadline_ns > 0 {
                    t.deadline_ns.min(woke)
                } else {
                    woke
                },
                to_ns: gaitd_stallprobe::sent_ns(t),
                count: 1,
            });
        }
        let s2c = (t.state_seq != 0).then_some(t.state_to_cmd_ns);
        if let Some(v) = s2c {
            self.rec(MetricId::StateToCmd, v);
        }
        if self.timeline.len() < TIMELINE_MAX_ROWS {
            self.timeline.push(Row {
                t_ns,
                tick: t.tick,
                period_ns: period.map(sat32),
                wake_latency_ns: wake.map(sat32),
                compute_ns: sat32(t.compute_ns),
                plan_ns: plan.map(sat32),
                state_to_cmd_ns: s2c.map(sat32),
                missed: missed.min(u32::MAX as u64) as u32,
            });
        } else {
            self.timeline_dropped += 1;
        }
    }

    fn close_session(&mut self) {
        if let Some(s) = self.session.take() {
            self.closed.ticks += s.ticks();
            let (n, ns) = s.intervals();
            self.closed.intervals += n;
            self.closed.interval_ns += ns;
            self.closed.missed += s.missed();
            self.closed.stale += s.stale();
            self.closed.alloc += s.alloc();
        }
    }

    /// The latest LowCmd, read at `now_ns` right after the command event woke the profiler.
    /// Only counted once the run has started, and once per command.
    pub fn on_cmd(&mut self, cmd: &LowCmd, now_ns: u64) {
        if !self.started() || cmd.header.stamp_ns < self.cfg.start_ns {
            return;
        }
        let id = (cmd.header.session, cmd.header.seq);
        match self.last_cmd {
            Some(last) if last == id => return,
            Some((session, seq)) if session == id.0 && id.1 > seq.saturating_add(1) => {
                self.commands_skipped += id.1 - seq - 1;
            }
            _ => {}
        }
        self.last_cmd = Some(id);
        self.commands_seen += 1;
        self.rec(MetricId::IpcCmd, elapsed_ns(cmd.header.stamp_ns, now_ns));
    }

    fn with_open(&self, f: impl Fn(&Session) -> u64, closed: u64) -> u64 {
        closed + self.session.as_ref().map_or(0, f)
    }

    /// Ticks the daemon ran during the run (including those whose telemetry was lost).
    pub fn ticks(&self) -> u64 {
        self.with_open(Session::ticks, self.closed.ticks)
    }
    pub fn missed_deadlines(&self) -> u64 {
        self.with_open(Session::missed, self.closed.missed)
    }
    pub fn stale_state_ticks(&self) -> u64 {
        self.with_open(Session::stale, self.closed.stale)
    }
    pub fn loop_allocations(&self) -> u64 {
        self.with_open(Session::alloc, self.closed.alloc)
    }

    /// Seconds between the first and the last recorded telemetry stamp.
    pub fn span_s(&self) -> f64 {
        match self.first_stamp_ns {
            Some(f) => self.last_stamp_ns.saturating_sub(f) as f64 * 1e-9,
            None => 0.0,
        }
    }

    /// Ticks per second while a daemon ran (the gaps of restarts left out).
    pub fn achieved_rate_hz(&self) -> f64 {
        let (n, ns) = self.session.map_or((0, 0), |s| s.intervals());
        let (n, ns) = (n + self.closed.intervals, ns + self.closed.interval_ns);
        if ns > 0 {
            n as f64 * 1e9 / ns as f64
        } else {
            f64::NAN
        }
    }

    /// The daemon's rate from the most common step between consecutive deadlines (exact: its
    /// schedule adds an integer period); None without deadlines, i.e. lockstep.
    pub fn inferred_rate_hz(&self) -> Option<f64> {
        let (&step, _) = self
            .deadline_steps
            .iter()
            .max_by_key(|&(&step, &n)| (n, std::cmp::Reverse(step)))?;
        Some(1e9 / step as f64)
    }

    /// Deadline misses per tick run.
    pub fn miss_rate(&self) -> f64 {
        let t = self.ticks();
        if t == 0 {
            0.0
        } else {
            self.missed_deadlines() as f64 / t as f64
        }
    }

    /// Compute time at quantile `q` as a percentage of the nominal period.
    pub fn budget_pct(&self, q: Option<f64>) -> f64 {
        let m = self.metric(MetricId::Compute);
        let us = match q {
            Some(q) => m.quantile_us(q),
            None => m.max_us(),
        };
        budget_pct(us, self.cfg.nominal_period_ns)
    }
}

/// `compute_us` as a percentage of a period of `period_ns`.
pub fn budget_pct(compute_us: f64, period_ns: u64) -> f64 {
    100.0 * compute_us * 1000.0 / period_ns as f64
}

/// The nominal period of a rate, ns.
pub fn period_ns(rate_hz: f64) -> u64 {
    (1e9 / rate_hz).round() as u64
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use gaitd_schema::Message;

    pub const P: u64 = 3_030_303;

    pub fn cfg() -> RecorderConfig {
        RecorderConfig {
            nominal_period_ns: P,
            start_ns: 1_000,
            timeline_capacity: 16,
        }
    }

    /// A telemetry sample of tick `tick` in `session` as the daemon would publish it.
    pub fn tel(session: u64, seq: u64, tick: u64, missed: u64) -> Telemetry {
        let mut t = Telemetry::empty(session);
        t.header.seq = seq;
        t.deadline_ns = 1_000_000_000 + tick * P;
        t.header.stamp_ns = t.deadline_ns + 60_000;
        t.tick = tick;
        t.state_seq = 5 + tick;
        t.wake_latency_ns = 40_000;
        t.period_ns = P as i64 + 1_000;
        t.compute_ns = 20_000;
        t.state_to_cmd_ns = 300_000;
        t.missed_deadlines = missed;
        t
    }

    #[test]
    fn clamping_keeps_fixed_bounds_and_counts() {
        let mut m = Metric::new(MetricId::Compute);
        let before = m.hist.distinct_values();
        m.record(-5);
        m.record(0);
        m.record(MAX_NS as i64 * 3);
        m.record(1_500);
        assert_eq!(m.count(), 4);
        assert_eq!((m.below, m.above, m.clamped()), (1, 1, 2));
        // Never resized: the same bucket count and bound after an out-of-range value.
        assert_eq!(m.hist.distinct_values(), before);
        assert_eq!(m.hist.high(), MAX_NS);
        assert_eq!(m.max_ns, MAX_NS as i64 * 3);
        assert_eq!(m.hist.min(), 1);
    }

    #[test]
    fn percentiles_are_in_microseconds_within_resolution() {
        let mut m = Metric::new(MetricId::Compute);
        for i in 1..=1000 {
            m.record(i * 1000); // 1..1000 µs
        }
        for (q, want) in [(0.5, 500.0), (0.9, 900.0), (0.99, 990.0), (0.999, 999.0)] {
            let got = m.quantile_us(q);
            assert!((got - want).abs() <= want * 0.002, "q {q}: {got} vs {want}");
        }
        assert_eq!(m.max_us(), 1000.0);
        assert!(Metric::new(MetricId::Plan).quantile_us(0.5).is_nan());
    }

    #[test]
    fn budget_is_compute_over_the_nominal_period() {
        assert_eq!(period_ns(330.0), 3_030_303);
        assert!((budget_pct(303.0303, 3_030_303) - 10.0).abs() < 1e-3);
        let mut r = Recorder::new(cfg());
        for k in 0..100 {
            let mut t = tel(1, k + 1, k, 0);
            t.compute_ns = if k == 99 { 1_515_151 } else { 30_303 };
            r.on_telemetry(&t, t.header.stamp_ns + 10_000);
        }
        assert!((r.budget_pct(Some(0.5)) - 1.0).abs() < 0.01);
        assert!((r.budget_pct(None) - 50.0).abs() < 0.01);
    }

    #[test]
    fn steady_run_counts_ticks_rate_and_metrics() {
        let mut r = Recorder::new(cfg());
        for k in 0..331 {
            let t = tel(7, k + 1, k, 0);
            r.on_telemetry(&t, t.header.stamp_ns + 5_000);
        }
        assert_eq!(r.ticks(), 331);
        assert_eq!(r.missed_deadlines(), 0);
        // Tick 0's period is from set-up: not a jitter sample.
        assert_eq!(r.metric(MetricId::Jitter).count(), 330);
        assert!((r.metric(MetricId::Jitter).quantile_us(0.5) - 1.0).abs() < 0.01);
        assert_eq!(r.metric(MetricId::Plan).count(), 0);
        assert_eq!(r.inferred_rate_hz(), Some(1e9 / P as f64));
        assert!((r.achieved_rate_hz() - 330.0).abs() < 0.5);
        assert_eq!(r.timeline.len(), 331);
        assert_eq!(r.timeline[0].period_ns, None);
        assert_eq!(r.timeline[1].period_ns, Some(P as i32 + 1_000));
    }

    #[test]
    fn skipped_ticks_do_not_change_the_inferred_rate() {
        let mut r = Recorder::new(cfg());
        let mut tick = 0;
        for k in 0..50 {
            // Every fifth tick comes after two skipped periods.
            tick += if k % 5 == 4 { 3 } else { 1 };
            let t = tel(7, k + 1, tick, 0);
            r.on_telemetry(&t, t.header.stamp_ns);
        }
        assert_eq!(r.inferred_rate_hz(), Some(1e9 / P as f64));
    }

    #[test]
    fn seq_gaps_are_lost_telemetry_not_lost_ticks() {
        let mut r = Recorder::new(cfg());
        for k in (0..10).filter(|k| ![3, 4, 7].contains(k)) {
            let t = tel(7, k + 1, k + 100, 2);
            r.on_telemetry(&t, t.header.stamp_ns);
        }
        assert_eq!(r.lost, 3);
        assert_eq!(r.received, 7);
        assert_eq!(r.ticks(), 10);
        // Joined midway: the two misses before the run are not ours.
        assert_eq!(r.missed_deadlines(), 0);
    }

    #[test]
    fn a_restart_closes_the_session_and_counts_from_zero() {
        let mut r = Recorder::new(cfg());
        // Joined a daemon at tick 50 that had missed 4 deadlines; it misses 2 more.
        for k in 0..20 {
            let t = tel(7, k + 1, k + 50, if k < 10 { 4 } else { 6 });
            r.on_telemetry(&t, t.header.stamp_ns);
        }
        assert_eq!(r.missed_deadlines(), 2);
        // A new daemon: ticks from 0 with their own counters.
        for k in 0..10 {
            let mut t = tel(9, k + 1, k, if k < 5 { 0 } else { 1 });
            t.header.stamp_ns += 1_000_000_000;
            t.stale_state_ticks = k;
            t.loop_allocations = 3;
            r.on_telemetry(&t, t.header.stamp_ns);
        }
        assert_eq!(r.restarts, 1);
        assert_eq!(r.ticks(), 30);
        // The second between the daemons is not in the rate.
        assert!(
            (r.achieved_rate_hz() - 1e9 / P as f64).abs() < 0.01,
            "{}",
            r.achieved_rate_hz()
        );
        assert_eq!(r.missed_deadlines(), 3);
        assert_eq!(r.stale_state_ticks(), 9);
        assert_eq!(r.loop_allocations(), 3);
        assert_eq!(r.lost, 0);
        assert_eq!(r.miss_times_ns.len(), 2);
        assert_eq!(r.restart_times_ns, vec![1_000_000_000 - 50 * P]);
        assert_eq!(r.timeline.last().unwrap().missed, 3);
    }

    #[test]
    fn history_and_invalid_samples_are_skipped() {
        let mut r = Recorder::new(cfg());
        let mut old = tel(7, 1, 0, 0);
        old.header.stamp_ns = 10; // before the run started
        r.on_telemetry(&old, 2_000);
        let mut bad = tel(7, 2, 1, 0);
        bad.header.schema_version = 999;
        r.on_telemetry(&bad, 2_000);
        let t = tel(7, 3, 2, 0);
        r.on_telemetry(&t, t.header.stamp_ns);
        r.on_telemetry(&t, t.header.stamp_ns); // repeated
        assert_eq!((r.history_skipped, r.rejected, r.received), (1, 2, 1));
    }

    #[test]
    fn commands_are_counted_once_and_gaps_noted() {
        let mut r = Recorder::new(cfg());
        let mut c = LowCmd::empty(3);
        c.header.seq = 1;
        c.header.stamp_ns = 5_000;
        r.on_cmd(&c, 6_000);
        assert_eq!(r.commands_seen, 0, "not before the first telemetry");
        let t = tel(7, 1, 0, 0);
        r.on_telemetry(&t, t.header.stamp_ns);
        c.header.seq = 2;
        r.on_cmd(&c, 55_000);
        r.on_cmd(&c, 56_000);
        c.header.seq = 5;
        r.on_cmd(&c, 7_000);
        assert_eq!((r.commands_seen, r.commands_skipped), (2, 2));
        let m = r.metric(MetricId::IpcCmd);
        assert_eq!(m.count(), 2);
        assert_eq!(m.max_us(), 50.0);
    }

    #[test]
    fn plan_and_fallbacks_only_on_planned_ticks() {
        let mut r = Recorder::new(cfg());
        for k in 0..10u64 {
            let mut t = tel(7, k + 1, k, 0);
            if k % 2 == 0 {
                t.plan_ns = 1_000_000;
                t.plan_fallback = (k == 4) as u32;
            }
            r.on_telemetry(&t, t.header.stamp_ns);
        }
        assert_eq!(r.plan_ticks, 5);
        assert_eq!(r.plan_fallbacks, 1);
        assert_eq!(r.metric(MetricId::Plan).count(), 5);
    }

    #[test]
    fn corrupt_stamps_and_periods_are_clamped_without_overflow() {
        let mut r = Recorder::new(cfg());
        let mut t = tel(7, 1, 1, 0);
        t.period_ns = i64::MIN;
        r.on_telemetry(&t, t.header.stamp_ns);
        let mut t = tel(7, 2, 2, 0);
        t.header.stamp_ns = u64::MAX;
        r.on_telemetry(&t, 5_000);
        let mut c = LowCmd::empty(3);
        c.header.seq = u64::MAX;
        c.header.stamp_ns = u64::MAX;
        r.on_cmd(&c, 6_000);
        c.header.seq = 5;
        r.on_cmd(&c, 6_000);
        assert_eq!(r.metric(MetricId::Jitter).above, 1);
        assert_eq!(r.metric(MetricId::TelemetryDelivery).below, 1);
        assert_eq!(r.metric(MetricId::IpcCmd).below, 2);
        assert_eq!(r.commands_seen, 2);
    }

    #[test]
    fn lockstep_has_no_wake_latency_or_inferred_rate() {
        let mut r = Recorder::new(cfg());
        for k in 0..10 {
            let mut t = tel(7, k + 1, k, 0);
            t.deadline_ns = 0;
            t.wake_latency_ns = 0;
            r.on_telemetry(&t, t.header.stamp_ns);
        }
        assert_eq!(r.lockstep_ticks, 10);
        assert_eq!(r.metric(MetricId::WakeLatency).count(), 0);
        assert!(r.inferred_rate_hz().is_none());
    }
}
