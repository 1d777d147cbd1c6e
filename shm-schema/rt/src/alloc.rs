//! The counting global allocator: it forwards to the system allocator and, on threads that
//! armed it, counts every allocation and free. The control loop arms it after start-up, so
//! the count it reports (summary and telemetry) is the number of heap operations inside the
//! loop: zero is the contract, and the end-to-end tests assert it against the real processes.
//! The no-allocation tests of the planner, the simulator and the IPC layer install it too.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

pub struct CountingAlloc;

static ALLOCS: AtomicU64 = AtomicU64::new(0);
static FREES: AtomicU64 = AtomicU64::new(0);
// How many more counted operations print a backtrace (`trace_next`); zero in normal runs.
static TRACES_LEFT: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Const-initialised and without a destructor, so reading it never allocates.
    static ARMED: Cell<bool> = const { Cell::new(false) };
}

fn armed() -> bool {
    ARMED.try_with(|a| a.get()).unwrap_or(false)
}

/// Counts one operation of an armed thread and, while traces are left, prints where it came
/// from. The trace itself allocates, so the thread is disarmed while it is written.
fn count(counter: &AtomicU64, what: &str, size: usize) {
    counter.fetch_add(1, Ordering::Relaxed);
    if TRACES_LEFT.load(Ordering::Relaxed) == 0 {
        return;
    }
    if TRACES_LEFT
        .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| n.checked_sub(1))
        .is_err()
    {
        return;
    }
    arm(false);
    let bt = std::backtrace::Backtrace::force_capture();
    eprintln!("counted {what} of {size} bytes on an armed thread at:\n{bt}");
    drop(bt);
    arm(true);
}

/// Prints a backtrace for each of the next `n` operations counted on armed threads (a
/// diagnostic: `gaitd` sets it from `GAITD_ALLOC_TRACE`). Tracing is off the loop's normal
/// path: with it at zero a counted operation costs one extra atomic load.
pub fn trace_next(n: u64) {
    TRACES_LEFT.store(n, Ordering::Relaxed);
}

// SAFETY: every call is forwarded unchanged to `System`; counting touches only atomics and a
// const thread-local.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if armed() {
            count(&ALLOCS, "allocation", layout.size());
        }
        System.alloc(layout)
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if armed() {
            count(&ALLOCS, "allocation", layout.size());
        }
        System.alloc_zeroed(layout)
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if armed() {
            count(&ALLOCS, "reallocation", new_size);
        }
        System.realloc(ptr, layout, new_size)
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if armed() {
            count(&FREES, "free", layout.size());
        }
        System.dealloc(ptr, layout)
    }
}

/// Starts (true) or stops counting on the calling thread.
pub fn arm(on: bool) {
    let _ = ARMED.try_with(|a| a.set(on));
}

/// (allocations, frees) counted so far on armed threads. Zero unless `CountingAlloc` is the
/// binary's global allocator.
pub fn counts() -> (u64, u64) {
    (ALLOCS.load(Ordering::Relaxed), FREES.load(Ordering::Relaxed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static A: CountingAlloc = CountingAlloc;

    // The counts are global: the tests take turns so one's operations are not in another's.
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn the_counter_sees_allocations_only_while_armed() {
        let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
        let before = counts();
        let v: Vec<u64> = Vec::with_capacity(100);
        drop(v);
        assert_eq!(counts(), before, "not armed: nothing counted");
        arm(true);
        let v: Vec<u64> = std::hint::black_box(Vec::with_capacity(100));
        drop(v);
        arm(false);
        let after = counts();
        assert!(after.0 > before.0 && after.1 > before.1, "{before:?} → {after:?}");
    }

    #[test]
    fn a_traced_operation_is_counted_once_and_the_trace_itself_is_not() {
        let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
        arm(true);
        trace_next(2);
        let before = counts();
        let v: Vec<u64> = std::hint::black_box(Vec::with_capacity(10));
        let mid = counts();
        drop(v);
        let after = counts();
        arm(false);
        trace_next(0);
        assert_eq!(mid.0 - before.0, 1, "one allocation, however many the trace made");
        assert_eq!(after.1 - mid.1, 1, "one free, however many the traces made");
        assert_eq!(
            (after.0 - mid.0, mid.1 - before.1),
            (0, 0),
            "{before:?} {mid:?} {after:?}"
        );
    }
}
