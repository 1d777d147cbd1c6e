//! The timing fields of a tick's telemetry.

use gaitd_rt::delta_ns;

/// Times of one tick, for its telemetry (all CLOCK_MONOTONIC ns; 0 where there is none).
#[derive(Debug, Clone, Copy, Default)]
pub struct TickTimes {
    pub woke_ns: u64,
    /// 0 in lockstep (no deadline).
    pub deadline_ns: u64,
    pub prev_wake_ns: u64,
    pub sent_ns: u64,
    /// The publish stamp of the state the command answers, if there was one.
    pub state_stamp_ns: Option<u64>,
}

impl TickTimes {
    /// Fills the timing fields of `t`. The state stamp comes from the peer: any value is safe.
    pub fn fill(&self, t: &mut gaitd_schema::Telemetry) {
        t.deadline_ns = self.deadline_ns;
        t.wake_latency_ns = if self.deadline_ns > 0 {
            delta_ns(self.woke_ns, self.deadline_ns)
        } else {
            0
        };
        t.period_ns = delta_ns(self.woke_ns, self.prev_wake_ns);
        t.compute_ns = delta_ns(self.sent_ns, self.woke_ns);
        t.state_to_cmd_ns = self.state_stamp_ns.map_or(0, |s| delta_ns(self.sent_ns, s));
    }
}
