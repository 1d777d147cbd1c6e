//! Go1 physical limits: the one place in the project that holds them (facts: Unitree's published
//! joint ranges, torque and speed limits). Per joint in Unitree order within a leg: hip, thigh, calf.

use crate::messages::{NUM_JOINTS, NUM_LEGS};

/// (min, max) position per joint type, rad.
pub const HIP_RANGE: (f32, f32) = (-0.863, 0.863);
pub const THIGH_RANGE: (f32, f32) = (-0.686, 4.501);
pub const CALF_RANGE: (f32, f32) = (-2.818, -0.888);
/// Torque limits, N·m.
pub const HIP_TORQUE: f32 = 23.7;
pub const THIGH_TORQUE: f32 = 23.7;
pub const CALF_TORQUE: f32 = 35.55;
/// Speed limits, rad/s.
pub const HIP_SPEED: f32 = 30.1;
pub const THIGH_SPEED: f32 = 30.1;
pub const CALF_SPEED: f32 = 20.06;

const fn per_joint<T: Copy>(hip: T, thigh: T, calf: T) -> [T; NUM_JOINTS] {
    [
        hip, thigh, calf, hip, thigh, calf, hip, thigh, calf, hip, thigh, calf,
    ]
}

pub const JOINT_MIN: [f32; NUM_JOINTS] = per_joint(HIP_RANGE.0, THIGH_RANGE.0, CALF_RANGE.0);
pub const JOINT_MAX: [f32; NUM_JOINTS] = per_joint(HIP_RANGE.1, THIGH_RANGE.1, CALF_RANGE.1);
pub const TORQUE_LIMIT: [f32; NUM_JOINTS] = per_joint(HIP_TORQUE, THIGH_TORQUE, CALF_TORQUE);
pub const SPEED_LIMIT: [f32; NUM_JOINTS] = per_joint(HIP_SPEED, THIGH_SPEED, CALF_SPEED);

/// Hip joint origins in the trunk frame, m, Unitree leg order (FR, FL, RR, RL).
pub const HIP_OFFSETS: [[f32; 3]; NUM_LEGS] = [
    [0.1881, -0.04675, 0.0],
    [0.1881, 0.04675, 0.0],
    [-0.1881, -0.04675, 0.0],
    [-0.1881, 0.04675, 0.0],
];
/// Thigh joint lateral offset from the hip, m (negative for right legs).
pub const THIGH_OFFSET: f32 = 0.08;
pub const THIGH_LENGTH: f32 = 0.213;
pub const CALF_LENGTH: f32 = 0.213;
/// Foot sphere radius, m.
pub const FOOT_RADIUS: f32 = 0.02;

/// Limits on gains a command may carry (beyond these a command is hostile or a bug).
pub const KP_MAX: f32 = 500.0;
pub const KD_MAX: f32 = 50.0;
