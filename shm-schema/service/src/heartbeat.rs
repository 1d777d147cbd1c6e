//! What the loop tells its supervisor: a pass counter and a few status values, all relaxed
//! atomics so the loop never waits on (or allocates for) a lower-priority thread.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Number of status values a loop may publish ([`Heartbeat::set`]); their meaning belongs to
/// the process (the daemon: ticks, controller state, misses, …).
pub const STATUS_SLOTS: usize = 8;

#[derive(Debug, Default)]
pub struct Heartbeat {
    passes: AtomicU64,
    ready: AtomicBool,
    slots: [AtomicU64; STATUS_SLOTS],
}

impl Heartbeat {
    pub fn new() -> Self {
        Self::default()
    }

    /// One pass of the loop (a tick, or an idle wait that returned): proof of life.
    #[inline]
    pub fn beat(&self) {
        self.passes.fetch_add(1, Ordering::Relaxed);
    }

    /// The process is ready for service (the daemon: weights, services and a first state).
    #[inline]
    pub fn set_ready(&self) {
        self.ready.store(true, Ordering::Relaxed);
    }

    #[inline]
    pub fn set(&self, slot: usize, value: u64) {
        if let Some(s) = self.slots.get(slot) {
            s.store(value, Ordering::Relaxed);
        }
    }

    pub fn passes(&self) -> u64 {
        self.passes.load(Ordering::Relaxed)
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Relaxed)
    }

    pub fn get(&self, slot: usize) -> u64 {
        self.slots.get(slot).map_or(0, |s| s.load(Ordering::Relaxed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beats_and_slots_are_seen_by_readers() {
        let hb = Heartbeat::new();
        assert_eq!((hb.passes(), hb.is_ready()), (0, false));
        hb.beat();
        hb.beat();
        hb.set_ready();
        hb.set(3, 42);
        hb.set(STATUS_SLOTS, 1); // out of range: ignored, no panic
        assert_eq!((hb.passes(), hb.is_ready(), hb.get(3)), (2, true, 42));
    }
}
