//! The clock (CLOCK_MONOTONIC, the time base of every header stamp) and the absolute-deadline
//! periodic schedule: sleeping to an absolute time means a late wake-up does not push every
//! later tick back (no drift).

/// Monotonic clock in nanoseconds (CLOCK_MONOTONIC).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Asks the kernel to wake this thread within 1 µs of its timers instead of the default
/// 50 µs slack: periodic loops call it once at start-up.
pub fn tighten_timer_slack() {
    // SAFETY: PR_SET_TIMERSLACK takes a plain integer and affects only the calling thread.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
    }
}

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC (absolute, so late wake-ups do not drift);
/// returns early only if a signal interrupts, so callers can check their shutdown flag.
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: plain syscall with a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        );
    }
}

/// `later − earlier` in ns, saturated into i64 (never overflows, whatever the inputs).
pub fn delta_ns(later: u64, earlier: u64) -> i64 {
    (later as i128 - earlier as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64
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
