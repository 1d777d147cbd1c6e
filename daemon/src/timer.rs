//! Absolute-deadline periodic timer on CLOCK_MONOTONIC: sleeping to an absolute time means a
//! late wake-up does not push every later tick back (no drift).

pub use gaitd_ipc::{monotonic_ns, sleep_until};

/// `later − earlier` in ns, saturated into i64 (never overflows, whatever the inputs).
pub fn delta_ns(later: u64, earlier: u64) -> i64 {
    (later as i128 - earlier as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64
}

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

/// The periodic schedule: deadline k = start + k·period.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    period_ns: u64,
    next_ns: u64,
}

/// What happened at one wake-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// The deadline this tick serves.
    pub deadline_ns: u64,
    pub woke_ns: u64,
    /// Whole periods that passed without a tick (the process was not scheduled in time).
    pub skipped: u64,
}

impl Schedule {
    pub fn starting_at(first_ns: u64, period_ns: u64) -> Self {
        Schedule {
            period_ns,
            next_ns: first_ns,
        }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Sleeps to the next deadline and advances the schedule. A wake-up more than one period
    /// late skips the ticks it missed (they are reported, never run late in a burst).
    pub fn wait(&mut self) -> Wake {
        sleep_until(self.next_ns);
        let woke = monotonic_ns();
        self.observe(woke)
    }

    /// The schedule arithmetic of [`Schedule::wait`] for a wake-up at `woke_ns`.
    pub fn observe(&mut self, woke_ns: u64) -> Wake {
        let mut deadline = self.next_ns;
        let mut skipped = 0;
        if woke_ns >= deadline + self.period_ns {
            skipped = (woke_ns - deadline) / self.period_ns;
            deadline += skipped * self.period_ns;
        }
        self.next_ns = deadline + self.period_ns;
        Wake {
            deadline_ns: deadline,
            woke_ns,
            skipped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn on_time_ticks_keep_the_grid() {
        let mut s = Schedule::starting_at(1000, 100);
        assert_eq!(
            s.observe(1003),
            Wake {
                deadline_ns: 1000,
                woke_ns: 1003,
                skipped: 0
            }
        );
        assert_eq!(
            s.observe(1150),
            Wake {
                deadline_ns: 1100,
                woke_ns: 1150,
                skipped: 0
            }
        );
        // Late wake-ups do not shift later deadlines.
        assert_eq!(s.observe(1201).deadline_ns, 1200);
    }

    #[test]
    fn oversleeping_skips_missed_ticks() {
        let mut s = Schedule::starting_at(1000, 100);
        let w = s.observe(1350);
        assert_eq!(w.skipped, 3);
        assert_eq!(w.deadline_ns, 1300);
        assert_eq!(s.observe(1400).deadline_ns, 1400);
    }

    #[test]
    fn deltas_saturate() {
        assert_eq!(delta_ns(10, 3), 7);
        assert_eq!(delta_ns(3, 10), -7);
        assert_eq!(delta_ns(5, u64::MAX), i64::MIN);
        assert_eq!(delta_ns(u64::MAX, 0), i64::MAX);
    }

    #[test]
    fn sleep_until_waits_for_the_deadline() {
        let t0 = monotonic_ns();
        sleep_until(t0 + 2_000_000);
        assert!(monotonic_ns() >= t0 + 2_000_000);
    }
}
