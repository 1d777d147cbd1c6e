//! Physical behaviour of the builtin model: heights, lying start, IMU, foot forces, latency,
//! pushes, falls.

mod common;

use common::*;
use gaitd_schema::{motor_mode, LowCmd, LowState, Message, SimTruth, NUM_JOINTS};
use gaitd_sim::*;

#[test]
fn kinematic_standing_height_is_in_the_published_range() {
    let m = builtin();
    let h = m.trunk_height_on_feet(&standing_joints());
    // 2 · 0.213 · cos(0.9) + 0.02 (foot radius)
    assert!((h - (2.0 * 0.213 * 0.9f64.cos() + 0.02)).abs() < 1e-9, "{h}");
    assert!((0.27..=0.30).contains(&h), "{h}");
}

#[test]
fn pd_stand_holds_the_height_for_three_seconds() {
    let m = builtin();
    let target = m.trunk_height_on_feet(&standing_joints());
    let mut env = Go1Env::new(
        m.clone(),
        EnvConfig {
            initial_pose: InitialPose::Standing,
            seed: 3,
            ..Default::default()
        },
    );
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let ticks = (3.0 / env.control_dt()).round() as usize;
    for _ in 0..ticks {
        let cmd = pd_command(&env.joint_q(), &standing_joints(), 100.0, 2.0, m.total_mass());
        env.set_command(&cmd);
        env.step_tick();
        lo = lo.min(env.trunk_height());
        hi = hi.max(env.trunk_height());
    }
    eprintln!("PD stand: kinematic {target:.4} m, held in [{lo:.4}, {hi:.4}] m");
    assert!(
        lo > target - 0.01 && hi < target + 0.01,
        "target {target}, range [{lo}, {hi}]"
    );
    assert!(!env.fallen());

    // Standing still: the IMU reads +g on z, the feet carry the weight.
    let mut s = LowState::empty(0);
    env.fill_state(&mut s);
    let a = s.imu_accel;
    assert!(
        a[0].abs() < 0.2 && a[1].abs() < 0.2 && (a[2] - 9.81).abs() < 0.2,
        "{a:?}"
    );
    assert!(s.imu_gyro.iter().all(|w| w.abs() < 0.05), "{:?}", s.imu_gyro);
    let weight = (m.total_mass() * 9.81) as f32;
    let total: f32 = s.foot_force.iter().sum();
    assert!(
        (total - weight).abs() < 0.05 * weight,
        "{:?} vs {weight}",
        s.foot_force
    );
    assert!(
        s.foot_force.iter().all(|&f| f > 0.15 * weight),
        "{:?}",
        s.foot_force
    );
    let mut t = SimTruth::empty(0);
    env.fill_truth(&mut t);
    assert_eq!(t.contact, [1, 1, 1, 1]);
    assert_eq!(t.fallen, 0);
    assert!(t.energy_j > 0.0);
    // tau_est is the applied torque: the calves carry the weight.
    assert!(s.tau_est[2] > 2.0 && s.tau_est[11] > 2.0, "{:?}", s.tau_est);
}

#[test]
fn lying_start_is_low_at_rest_and_not_fallen_then_stands_up() {
    let m = builtin();
    let mut env = Go1Env::new(m.clone(), EnvConfig::default());
    assert_eq!(env.time(), 0.0);
    assert!(env.trunk_height() < 0.15, "{}", env.trunk_height());
    assert!(max_abs(env.mj_data().qvel()) < 0.02, "{:?}", env.mj_data().qvel());
    assert_eq!(env.energy().energy_j(), 0.0);
    let ranges = m.joint_ranges();
    for (j, q) in env.joint_q().iter().enumerate() {
        // Inside the limits up to the soft-limit give of a joint resting on its stop.
        assert!(
            *q > ranges[j][0] - 0.02 && *q < ranges[j][1] + 0.02,
            "joint {j}: {q}"
        );
    }
    let mut s = LowState::empty(0);
    env.fill_state(&mut s);
    assert!((s.imu_accel[2] - 9.81).abs() < 0.1, "{:?}", s.imu_accel);
    // Damped for two more seconds: it stays put and is not a fall.
    for _ in 0..660 {
        env.step_tick();
    }
    assert!(env.trunk_height() < 0.15 && !env.fallen());

    // A plain joint-space stand-up from the lying pose works.
    let q0 = env.joint_q();
    let stand = standing_joints();
    let ticks = (2.0 / env.control_dt()) as usize;
    for i in 0..ticks + 330 {
        let s = (i as f64 / ticks as f64).min(1.0);
        let s = s * s * (3.0 - 2.0 * s);
        let q_des: [f64; NUM_JOINTS] = std::array::from_fn(|j| q0[j] + s * (stand[j] - q0[j]));
        let cmd = pd_command(&env.joint_q(), &q_des, 100.0, 2.0, m.total_mass());
        env.set_command(&cmd);
        env.step_tick();
    }
    let target = m.trunk_height_on_feet(&stand);
    eprintln!(
        "stand-up from lying: {:.4} m (kinematic {target:.4} m)",
        env.trunk_height()
    );
    assert!(
        (env.trunk_height() - target).abs() < 0.015,
        "{} vs {target}",
        env.trunk_height()
    );
    assert!(!env.fallen());

    // Now a collapse is a fall.
    env.set_damping(0.2);
    for _ in 0..660 {
        env.step_tick();
    }
    assert!(env.trunk_height() < 0.15, "{}", env.trunk_height());
    assert!(env.fallen());
    let mut t = SimTruth::empty(0);
    env.fill_truth(&mut t);
    assert_eq!(t.fallen, 1);
}

#[test]
fn latency_delays_a_command_by_whole_substeps() {
    let p = PhysicsParams {
        control_dt: 0.004,
        substeps: 4,
        ..Default::default()
    };
    let m = std::sync::Arc::new(Go1Model::builtin(&p).unwrap());
    let cfg = EnvConfig {
        initial_pose: InitialPose::Standing,
        latency_s: 0.005,
        ..Default::default()
    };
    let mut env = Go1Env::new(m, cfg);
    assert_eq!(env.motors().delay_substeps(), 5);
    let mut c = LowCmd::empty(0);
    c.mode = [motor_mode::SERVO; NUM_JOINTS];
    c.tau_ff = [1.0; NUM_JOINTS];
    env.step_substep();
    env.set_command(&c);
    let mut s = LowState::empty(0);
    for k in 0..5 {
        env.step_substep();
        env.fill_state(&mut s);
        assert!(
            s.tau_est.iter().all(|&t| t != 1.0),
            "substep {k}: {:?}",
            s.tau_est
        );
    }
    env.step_substep();
    env.fill_state(&mut s);
    assert_eq!(s.tau_est, [1.0; NUM_JOINTS]);
}

#[test]
fn zero_latency_applies_at_the_next_substep() {
    let mut env = Go1Env::new(
        builtin(),
        EnvConfig {
            initial_pose: InitialPose::Standing,
            ..Default::default()
        },
    );
    let mut c = LowCmd::empty(0);
    c.mode = [motor_mode::SERVO; NUM_JOINTS];
    c.tau_ff = [-2.5; NUM_JOINTS];
    env.set_command(&c);
    env.step_substep();
    let mut s = LowState::empty(0);
    env.fill_state(&mut s);
    assert_eq!(s.tau_est, [-2.5; NUM_JOINTS]);
    // Torque beyond the limit is clamped.
    c.tau_ff = [100.0; NUM_JOINTS];
    env.set_command(&c);
    env.step_substep();
    env.fill_state(&mut s);
    assert_eq!(s.tau_est[0], 23.7);
    assert_eq!(s.tau_est[2], 35.55);
}

fn standing_env(seed: u64) -> Go1Env {
    let m = builtin();
    let mut env = Go1Env::new(
        m.clone(),
        EnvConfig {
            initial_pose: InitialPose::Standing,
            seed,
            ..Default::default()
        },
    );
    for _ in 0..165 {
        let cmd = pd_command(&env.joint_q(), &standing_joints(), 100.0, 2.0, m.total_mass());
        env.set_command(&cmd);
        env.step_tick();
    }
    env
}

#[test]
fn a_push_moves_the_trunk_sideways_and_ends() {
    let mut pushed = standing_env(1);
    let mut calm = standing_env(1);
    pushed.apply_push([0.0, 80.0, 0.0], 0.1);
    let mass = pushed.model().total_mass();
    for _ in 0..33 {
        for env in [&mut pushed, &mut calm] {
            let cmd = pd_command(&env.joint_q(), &standing_joints(), 100.0, 2.0, mass);
            env.set_command(&cmd);
            env.step_tick();
        }
    }
    let (mut a, mut b) = (SimTruth::empty(0), SimTruth::empty(0));
    pushed.fill_truth(&mut a);
    calm.fill_truth(&mut b);
    assert!(
        a.base_lin_vel_world[1] - b.base_lin_vel_world[1] > 0.1,
        "{:?}",
        a.base_lin_vel_world
    );
    let trunk = pushed.model().trunk_body();
    assert_eq!(pushed.mj_data().xfrc_applied()[trunk], [0.0; 6]);
}

#[test]
fn tick_power_integrates_to_the_energy() {
    let mut env = standing_env(2);
    let e0 = env.energy().energy_j();
    let mut sum = 0.0;
    let mass = env.model().total_mass();
    for _ in 0..100 {
        let cmd = pd_command(&env.joint_q(), &standing_joints(), 100.0, 2.0, mass);
        env.set_command(&cmd);
        env.step_tick();
        let mut t = SimTruth::empty(0);
        env.fill_truth(&mut t);
        sum += t.power_w * env.control_dt();
        assert!(t.power_w >= 0.0);
    }
    let de = env.energy().energy_j() - e0;
    assert!(de > 0.0 && (sum - de).abs() < 1e-9 * de.max(1.0), "{sum} vs {de}");
    // Standing still: cost of transport is undefined.
    env.energy_mut().start_window();
    for _ in 0..10 {
        env.step_tick();
    }
    assert_eq!(
        env.energy().cost_of_transport(mass, 9.81),
        None,
        "{:?}",
        env.energy().window()
    );
}

#[test]
fn envs_run_on_other_threads() {
    let m = builtin();
    let handles: Vec<_> = (0..2u64)
        .map(|seed| {
            let m = m.clone();
            std::thread::spawn(move || {
                let mut env = Go1Env::new(
                    m,
                    EnvConfig {
                        seed,
                        ..Default::default()
                    },
                );
                for _ in 0..10 {
                    env.step_tick();
                }
                env.trunk_height()
            })
        })
        .collect();
    for h in handles {
        assert!(h.join().unwrap() < 0.15);
    }
}

#[test]
fn imu_matches_mujoco_sensors_in_motion() {
    // The same model with MuJoCo's own sensors at the IMU site, for comparison only.
    let xml = BUILTIN_MJCF.replace(
        "</mujoco>",
        r#"<sensor><accelerometer site="imu"/><gyro site="imu"/></sensor></mujoco>"#,
    );
    let m = std::sync::Arc::new(Go1Model::from_xml_str(&xml, &PhysicsParams::default()).unwrap());
    let mut env = Go1Env::new(
        m.clone(),
        EnvConfig {
            initial_pose: InitialPose::Standing,
            ..Default::default()
        },
    );
    let mut s = LowState::empty(0);
    let mut worst = [0.0f64; 2];
    for tick in 0..400 {
        if tick == 200 {
            env.apply_push([40.0, 30.0, 0.0], 0.1);
        }
        let cmd = pd_command(&env.joint_q(), &standing_joints(), 60.0, 2.0, m.total_mass());
        env.set_command(&cmd);
        env.step_tick();
        env.fill_state(&mut s);
        if tick < 100 {
            continue; // the drop onto the feet: impacts
        }
        let sd = env.mj_data().sensordata();
        for k in 0..3 {
            worst[0] = worst[0].max((s.imu_accel[k] as f64 - sd[k]).abs());
            worst[1] = worst[1].max((s.imu_gyro[k] as f64 - sd[3 + k]).abs());
        }
    }
    // Sensors see the state before the last integration, fill_state the state after it.
    assert!(worst[0] < 0.1 && worst[1] < 0.05, "{worst:?}");
}

/// Joint angles after 0.2 s of a constant feed-forward torque from the standing start.
fn swing_under(p: &PhysicsParams) -> ([f64; NUM_JOINTS], f32) {
    let m = std::sync::Arc::new(Go1Model::builtin(p).unwrap());
    let mut env = Go1Env::new(
        m,
        EnvConfig {
            initial_pose: InitialPose::Standing,
            ..Default::default()
        },
    );
    let mut c = LowCmd::empty(0);
    c.mode = [motor_mode::SERVO; NUM_JOINTS];
    c.tau_ff = [2.0; NUM_JOINTS];
    for _ in 0..66 {
        env.set_command(&c);
        env.step_tick();
    }
    let mut s = LowState::empty(0);
    env.fill_state(&mut s);
    (env.joint_q(), s.tau_est[0])
}

#[test]
fn robot_parameters_change_the_dynamics_and_defaults_do_not() {
    let d = PhysicsParams::default();
    let (q0, tau0) = swing_under(&d);
    assert_eq!(tau0, 2.0);
    // The nominal values given explicitly: bit-identical motion.
    let nominal = PhysicsParams {
        joint_damping: Some(model::BUILTIN_JOINT_DAMPING),
        joint_frictionloss: Some(model::BUILTIN_JOINT_FRICTIONLOSS),
        joint_armature: Some(model::BUILTIN_JOINT_ARMATURE),
        ..d
    };
    assert_eq!(swing_under(&nominal).0, q0);
    let (q1, _) = swing_under(&PhysicsParams {
        joint_damping: Some(2.5),
        ..d
    });
    let moved = (0..NUM_JOINTS).map(|j| (q1[j] - q0[j]).abs()).fold(0.0, f64::max);
    assert!(moved > 1e-3, "damping did not change the motion: {moved}");
    let (_, tau) = swing_under(&PhysicsParams {
        motor_strength: 0.9,
        ..d
    });
    assert!((tau - 1.8).abs() < 1e-6, "{tau}");
}
