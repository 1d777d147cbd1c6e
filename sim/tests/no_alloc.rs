//! The real-time path (command, step, fill, log row) must not allocate.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use common::*;
use gaitd_schema::{LowState, Message, SimTruth};
use gaitd_sim::*;

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

// The only test in this binary, so no other thread allocates while counting.
#[test]
fn step_fill_and_record_do_not_allocate() {
    let m = builtin();
    let cfg = EnvConfig {
        latency_s: 0.02,
        initial_pose: InitialPose::Standing,
        ..Default::default()
    };
    let mut env = Go1Env::new(m.clone(), cfg);
    let dir = temp_dir("no-alloc");
    let mut log = EpisodeLog::create(dir.join("log.csv")).unwrap();
    let (mut s, mut t) = (LowState::empty(0), SimTruth::empty(0));
    let stand = standing_joints();
    // Warm up once outside the counted window.
    env.step_tick();

    COUNTING.store(true, Ordering::SeqCst);
    for tick in 0..1000u64 {
        let cmd = pd_command(&env.joint_q(), &stand, 100.0, 2.0, m.total_mass());
        env.set_command(&cmd);
        if tick == 500 {
            env.apply_push([0.0, 50.0, 0.0], 0.05);
        }
        if tick == 900 {
            env.set_damping(1.0);
        }
        env.step_tick();
        env.step_substep();
        env.fill_state(&mut s);
        env.fill_truth(&mut t);
        log.record(tick, &s, &cmd, &t).unwrap();
    }
    COUNTING.store(false, Ordering::SeqCst);

    assert_eq!(ALLOCATIONS.load(Ordering::SeqCst), 0);
    assert!(env.time() > 3.0 && t.energy_j > 1.0, "the loop did real work");
    assert_eq!(log.rows(), 1000);
    log.finish().unwrap();
    std::fs::remove_dir_all(dir).ok();
}
