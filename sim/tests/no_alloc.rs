//! The real-time path (command, step, fill, log row) must not allocate.

mod common;

use common::*;
use gaitd_rt::alloc::{arm, counts, CountingAlloc};
use gaitd_schema::{LowState, Message, SimTruth};
use gaitd_sim::*;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

// The allocator counts only on the thread that armed it; this is also the only test in the
// binary, so nothing else is armed meanwhile.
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

    let before = counts();
    arm(true);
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
    arm(false);
    let after = counts();

    let (allocs, frees) = (after.0 - before.0, after.1 - before.1);
    assert_eq!(
        allocs, 0,
        "1000 ticks made {allocs} allocations (and {frees} frees)"
    );
    assert!(env.time() > 3.0 && t.energy_j > 1.0, "the loop did real work");
    assert_eq!(log.rows(), 1000);
    log.finish().unwrap();
    std::fs::remove_dir_all(dir).ok();
}
