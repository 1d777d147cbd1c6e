//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::Arc;

use gaitd_schema::{motor_mode, LowCmd, Message, NUM_JOINTS};
use gaitd_sim::*;

pub fn builtin() -> Arc<Go1Model> {
    Arc::new(Go1Model::builtin(&PhysicsParams::default()).unwrap())
}

pub fn standing_joints() -> [f64; NUM_JOINTS] {
    std::array::from_fn(|j| STANDING_POSE[j % 3])
}

/// Joint PD toward `q_des` with a per-leg gravity feed-forward τ = −Jᵀ·(0, 0, m·g/4) from
/// the planar leg kinematics at the measured angles (the trunk held level).
pub fn pd_command(q: &[f64; NUM_JOINTS], q_des: &[f64; NUM_JOINTS], kp: f32, kd: f32, mass: f64) -> LowCmd {
    let (l1, l2) = (0.213, 0.213);
    let f = mass * 9.81 / 4.0;
    let mut c = LowCmd::empty(0);
    for leg in 0..4 {
        let (th, ka) = (q[3 * leg + 1], q[3 * leg + 2]);
        let y = if leg % 2 == 0 { -0.08 } else { 0.08 };
        // ∂z_foot/∂(hip, thigh, calf) for the foot below the hip.
        let dz = [y, l1 * th.sin() + l2 * (th + ka).sin(), l2 * (th + ka).sin()];
        for (k, dzk) in dz.iter().enumerate() {
            let j = 3 * leg + k;
            c.mode[j] = motor_mode::SERVO;
            c.q_des[j] = q_des[j] as f32;
            c.kp[j] = kp;
            c.kd[j] = kd;
            c.tau_ff[j] = (-dzk * f) as f32;
        }
    }
    c
}

pub fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |a, b| a.max(b.abs()))
}

/// A fresh directory under the system temp dir, unique per process and test.
pub fn temp_dir(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gaitd-sim-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
