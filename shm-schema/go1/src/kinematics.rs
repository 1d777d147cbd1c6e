//! Go1 leg kinematics in the hip frame (x forward, y left, z up), Unitree joint conventions:
//! abduction about x, then thigh and calf about y. Dimensions from `gaitd_schema::go1`.

use gaitd_schema::go1::{CALF_LENGTH, FOOT_RADIUS, THIGH_LENGTH, THIGH_OFFSET};
use glam::{Mat3, Vec3};

/// Lateral sign of a leg's thigh offset: −1 for right legs (FR, RR), +1 for left.
pub const fn side(leg: usize) -> f32 {
    if leg.is_multiple_of(2) {
        -1.0
    } else {
        1.0
    }
}

/// The trigonometry both the position and the Jacobian need.
struct Leg {
    s0: f32,
    c0: f32,
    s12: f32,
    c12: f32,
    /// Lateral thigh offset.
    y0: f32,
    /// Foot x and z in the abduction-rotated frame.
    a: f32,
    c: f32,
}

impl Leg {
    fn new(leg: usize, q: [f32; 3]) -> Leg {
        let (s0, c0) = q[0].sin_cos();
        let (s1, c1) = q[1].sin_cos();
        let (s12, c12) = (q[1] + q[2]).sin_cos();
        Leg {
            s0,
            c0,
            s12,
            c12,
            y0: side(leg) * THIGH_OFFSET,
            a: -THIGH_LENGTH * s1 - CALF_LENGTH * s12,
            c: -THIGH_LENGTH * c1 - CALF_LENGTH * c12,
        }
    }
}

/// Foot centre relative to the hip joint for joint angles `q` = (hip, thigh, calf).
pub fn foot_position(leg: usize, q: [f32; 3]) -> Vec3 {
    let Leg { s0, c0, y0, a, c, .. } = Leg::new(leg, q);
    Vec3::new(a, y0 * c0 - c * s0, y0 * s0 + c * c0)
}

/// ∂(foot position)/∂q; column j is the derivative by joint j.
pub fn foot_jacobian(leg: usize, q: [f32; 3]) -> Mat3 {
    let Leg {
        s0,
        c0,
        s12,
        c12,
        y0,
        a,
        c,
    } = Leg::new(leg, q);
    Mat3::from_cols(
        Vec3::new(0.0, -y0 * s0 - c * c0, y0 * c0 - c * s0),
        Vec3::new(c, a * s0, -a * c0),
        Vec3::new(
            -CALF_LENGTH * c12,
            -CALF_LENGTH * s12 * s0,
            CALF_LENGTH * s12 * c0,
        ),
    )
}

/// Joint angles that put the foot straight below the thigh joint with the trunk (hip joints)
/// `height` above the ground. None if the leg cannot reach.
pub fn stand_pose(height: f32) -> Option<[f32; 3]> {
    let reach = (height - FOOT_RADIUS) / (THIGH_LENGTH + CALF_LENGTH);
    if !(0.05..1.0).contains(&reach) {
        return None;
    }
    // Equal link lengths: thigh at θ and calf at −2θ keep the foot under the thigh joint.
    let theta = reach.acos();
    Some([0.0, theta, -2.0 * theta])
}

/// Joint torques that make the foot push on the ground with `force` (hip frame): τ = Jᵀ·f.
pub fn torques_for_foot_force(leg: usize, q: [f32; 3], force: Vec3) -> [f32; 3] {
    let t = foot_jacobian(leg, q).transpose() * force;
    [t.x, t.y, t.z]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_pose_puts_the_foot_under_the_hip() {
        let p = foot_position(0, [0.0, 0.9, -1.8]);
        assert!(p.x.abs() < 1e-6);
        assert!((p.y + THIGH_OFFSET).abs() < 1e-6);
        assert!((p.z + 2.0 * 0.213 * 0.9f32.cos()).abs() < 1e-6);
        assert!((foot_position(1, [0.0, 0.9, -1.8]).y - THIGH_OFFSET).abs() < 1e-6);
    }

    #[test]
    fn stand_pose_reaches_the_height() {
        for h in [0.22f32, 0.26, 0.28, 0.30] {
            let q = stand_pose(h).unwrap();
            let p = foot_position(2, q);
            assert!((-p.z + FOOT_RADIUS - h).abs() < 1e-5, "{h}: {p}");
            assert!(p.x.abs() < 1e-5);
        }
        assert!(stand_pose(0.5).is_none());
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.2f32, 0.7, -1.5];
        for leg in 0..4 {
            let j = foot_jacobian(leg, q);
            for k in 0..3 {
                let eps = 1e-3;
                let mut qp = q;
                let mut qm = q;
                qp[k] += eps;
                qm[k] -= eps;
                let d = (foot_position(leg, qp) - foot_position(leg, qm)) / (2.0 * eps);
                assert!(
                    (d - j.col(k)).length() < 1e-3,
                    "leg {leg} joint {k}: {d} vs {}",
                    j.col(k)
                );
            }
        }
    }
}
