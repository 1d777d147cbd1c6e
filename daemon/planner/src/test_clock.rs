//! Simulated time for tests, per thread.

use std::cell::Cell;

thread_local! {
    static NOW: Cell<u64> = const { Cell::new(0) };
}

/// Advances the time by `step_ns` and reads it.
pub fn advance(step_ns: u64) -> u64 {
    NOW.with(|n| {
        n.set(n.get() + step_ns);
        n.get()
    })
}

/// A clock that advances 1 µs per read: a plan's time is then its number of deadline
/// checks and measurements, which grows with its work.
pub fn fake_clock() -> u64 {
    advance(1000)
}

/// Sleeping to `until` only moves the time there.
pub fn sleep_to(until: u64) {
    NOW.with(|n| n.set(n.get().max(until)));
}
