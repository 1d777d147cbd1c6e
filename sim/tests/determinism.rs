//! Same seed and commands: bit-identical states and episode logs. Another seed: another start.

mod common;

use common::*;
use gaitd_schema::{LowState, Message, SimTruth, NUM_JOINTS};
use gaitd_sim::*;

/// Runs a stand-up with a push and logs it; returns every tick's (qpos, qvel) bits and the log.
fn run(seed: u64, log_path: &std::path::Path) -> (Vec<Vec<u64>>, Vec<u8>) {
    let m = builtin();
    let cfg = EnvConfig {
        seed,
        latency_s: 0.01,
        ..Default::default()
    };
    let mut env = Go1Env::new(m.clone(), cfg);
    let mut log = EpisodeLog::create(log_path).unwrap();
    let (mut s, mut t) = (LowState::empty(1), SimTruth::empty(1));
    let q0 = env.joint_q();
    let stand = standing_joints();
    let mut states = Vec::new();
    for tick in 0..400u64 {
        let a = (tick as f64 / 300.0).min(1.0);
        let q_des: [f64; NUM_JOINTS] = std::array::from_fn(|j| q0[j] + a * (stand[j] - q0[j]));
        let cmd = pd_command(&env.joint_q(), &q_des, 80.0, 2.0, m.total_mass());
        if tick == 350 {
            env.apply_push([30.0, -40.0, 0.0], 0.05);
        }
        env.set_command(&cmd);
        env.step_tick();
        env.fill_state(&mut s);
        env.fill_truth(&mut t);
        log.record(tick, &s, &cmd, &t).unwrap();
        let d = env.mj_data();
        states.push(d.qpos().iter().chain(d.qvel()).map(|x| x.to_bits()).collect());
    }
    log.finish().unwrap();
    (states, std::fs::read(log_path).unwrap())
}

#[test]
fn same_seed_same_run_bit_for_bit() {
    let dir = temp_dir("determinism");
    let (a, log_a) = run(42, &dir.join("a.csv"));
    let (b, log_b) = run(42, &dir.join("b.csv"));
    assert_eq!(a.len(), 400);
    assert!(a == b, "state sequences differ");
    assert!(log_a == log_b, "episode logs differ");
    assert_eq!(log_a.iter().filter(|&&c| c == b'\n').count(), 401);
    let (c, log_c) = run(43, &dir.join("c.csv"));
    assert!(a[0] != c[0] && log_a != log_c);
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn seeds_change_the_initial_state_and_reset_repeats_it() {
    let m = builtin();
    for pose in [InitialPose::Lying, InitialPose::Standing] {
        let mut a = Go1Env::new(
            m.clone(),
            EnvConfig {
                seed: 1,
                initial_pose: pose,
                ..Default::default()
            },
        );
        let b = Go1Env::new(
            m.clone(),
            EnvConfig {
                seed: 2,
                initial_pose: pose,
                ..Default::default()
            },
        );
        let q1 = a.joint_q();
        assert_ne!(q1, b.joint_q());
        for _ in 0..20 {
            a.step_tick();
        }
        a.reset();
        assert_eq!(a.joint_q(), q1);
        assert_eq!(a.time(), 0.0);
        a.reset_with_seed(2);
        assert_eq!(a.joint_q(), b.joint_q());
        // Within the configured perturbation of the nominal pose.
        if pose == InitialPose::Standing {
            for (j, q) in q1.iter().enumerate() {
                assert!((q - STANDING_POSE[j % 3]).abs() <= 0.03 + 1e-12);
            }
        }
    }
}
