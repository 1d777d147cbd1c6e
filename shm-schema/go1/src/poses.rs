//! Named leg poses, and a robot state in one: what tests and tools send as a plausible robot.

use gaitd_schema::{LowState, Message, NUM_JOINTS, NUM_LEGS};

/// One leg (hip, thigh, calf) folded under the body: the robot lying down.
pub const LYING_LEG: [f32; 3] = [0.0, 1.2, -2.7];
/// One leg in the nominal standing pose.
pub const STANDING_LEG: [f32; 3] = [0.0, 0.9, -1.8];

/// Every leg at `leg`.
pub fn legs(leg: [f32; 3]) -> [f32; NUM_JOINTS] {
    let mut q = [0.0; NUM_JOINTS];
    for l in 0..NUM_LEGS {
        q[3 * l..3 * l + 3].copy_from_slice(&leg);
    }
    q
}

/// A valid state of `session` with every leg at `leg`: level, at rest, gravity on the IMU,
/// motors at 30 °C.
pub fn state(session: u64, leg: [f32; 3]) -> LowState {
    let mut s = LowState::empty(session);
    s.q = legs(leg);
    s.imu_quat = [1.0, 0.0, 0.0, 0.0];
    s.imu_accel = [0.0, 0.0, 9.81];
    s.temperature_c = [30.0; NUM_JOINTS];
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Validate;

    #[test]
    fn the_poses_are_valid_states() {
        for leg in [LYING_LEG, STANDING_LEG] {
            state(1, leg).validate().unwrap();
        }
        assert_eq!(legs(STANDING_LEG)[7], 0.9);
    }
}
