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

thread_local! {
    // Const-initialised and without a destructor, so reading it never allocates.
    static ARMED: Cell<bool> = const { Cell::new(false) };
}

fn armed() -> bool {
    ARMED.try_with(|a| a.get()).unwrap_or(false)
}

// SAFETY: every call is forwarded unchanged to `System`; counting touches only atomics and a
// const thread-local.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if armed() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        System.alloc(layout)
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if armed() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        System.alloc_zeroed(layout)
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if armed() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        System.realloc(ptr, layout, new_size)
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if armed() {
            FREES.fetch_add(1, Ordering::Relaxed);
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

    #[test]
    fn the_counter_sees_allocations_only_while_armed() {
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
}
