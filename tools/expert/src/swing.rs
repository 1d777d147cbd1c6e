//! Swing legs: Raibert-style foot placement with velocity feedback (facts §7) and the swing
//! path from lift-off to the target: smoothstep in x and y, up to the swing height and back
//! down in z.

use glam::DVec3;

/// Smoothstep b(s) = 3s² − 2s³ and its derivative.
fn smoothstep(s: f64) -> (f64, f64) {
    let s = s.clamp(0.0, 1.0);
    (s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s))
}

/// Foot position and velocity (world) at swing progress `s` ∈ [0, 1] of a swing lasting
/// `duration` seconds from `start` to `target`, lifting `height` above the higher end.
pub fn swing_point(start: DVec3, target: DVec3, height: f64, s: f64, duration: f64) -> (DVec3, DVec3) {
    let s = s.clamp(0.0, 1.0);
    let ds_dt = 1.0 / duration.max(1e-3);
    let (b, db) = smoothstep(s);
    let mut p = start + (target - start) * b;
    let mut v = (target - start) * (db * ds_dt);
    let apex = start.z.max(target.z) + height;
    if s < 0.5 {
        let (b, db) = smoothstep(2.0 * s);
        p.z = start.z + (apex - start.z) * b;
        v.z = (apex - start.z) * db * 2.0 * ds_dt;
    } else {
        let (b, db) = smoothstep(2.0 * s - 1.0);
        p.z = apex + (target.z - apex) * b;
        v.z = (target.z - apex) * db * 2.0 * ds_dt;
    }
    (p, v)
}

/// Inputs of the foot placement rule for one leg, world frame.
pub struct Placement {
    /// The hip's ground projection at touchdown (with the lateral offset of the thigh), z at
    /// foot level: the caller moves it along the commanded velocity for the swing left.
    pub hip_ground: DVec3,
    pub v: DVec3,
    pub v_cmd: DVec3,
    pub yaw_rate_cmd: f64,
    pub stance_s: f64,
    pub height: f64,
    pub k_feedback: f64,
    pub max_offset: f64,
}

/// Where the swing foot should land: under where the hip will be at mid-stance, corrected by
/// the velocity error (Raibert) and the centripetal term.
pub fn foothold(p: &Placement) -> DVec3 {
    let mut off = p.v * (0.5 * p.stance_s) + (p.v - p.v_cmd) * p.k_feedback;
    let w = DVec3::new(0.0, 0.0, p.yaw_rate_cmd);
    off += p.v.cross(w) * (0.5 * p.height / super::mpc::GRAVITY);
    off.x = off.x.clamp(-p.max_offset, p.max_offset);
    off.y = off.y.clamp(-p.max_offset, p.max_offset);
    off.z = 0.0;
    p.hip_ground + off
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_swing_starts_and_ends_on_its_points_and_peaks_at_the_height() {
        let a = DVec3::new(0.0, 0.0, 0.02);
        let b = DVec3::new(0.2, 0.05, 0.02);
        let (p0, v0) = swing_point(a, b, 0.08, 0.0, 0.2);
        let (p1, v1) = swing_point(a, b, 0.08, 1.0, 0.2);
        let (pm, _) = swing_point(a, b, 0.08, 0.5, 0.2);
        assert!((p0 - a).length() < 1e-12 && (p1 - b).length() < 1e-12);
        assert!(
            v0.length() < 1e-12 && v1.length() < 1e-12,
            "lift-off and touchdown at rest"
        );
        assert!((pm.z - 0.10).abs() < 1e-12);
    }

    #[test]
    fn swing_velocity_is_the_derivative_of_the_path() {
        let a = DVec3::new(0.0, 0.1, 0.02);
        let b = DVec3::new(0.25, -0.05, 0.03);
        let d = 0.17;
        for i in 1..20 {
            let s = i as f64 / 20.0;
            let eps = 1e-6;
            let (pp, _) = swing_point(a, b, 0.07, s + eps, d);
            let (pm, _) = swing_point(a, b, 0.07, s - eps, d);
            let (_, v) = swing_point(a, b, 0.07, s, d);
            let fd = (pp - pm) / (2.0 * eps) / d;
            assert!((fd - v).length() < 1e-5, "s {s}: {fd} vs {v}");
        }
    }

    #[test]
    fn footholds_lead_the_hip_by_the_speed_and_are_clamped() {
        // The hip 0.1 s of swing ahead at 1 m/s.
        let base = Placement {
            hip_ground: DVec3::new(1.1, 0.0, 0.02),
            v: DVec3::new(1.0, 0.0, 0.0),
            v_cmd: DVec3::new(1.0, 0.0, 0.0),
            yaw_rate_cmd: 0.0,
            stance_s: 0.2,
            height: 0.28,
            k_feedback: 0.03,
            max_offset: 0.3,
        };
        let f = foothold(&base);
        assert!((f.x - 1.2).abs() < 1e-12 && f.y.abs() < 1e-12, "{f}");
        // Running faster than commanded steps further out.
        let fast = foothold(&Placement {
            v: DVec3::new(1.5, 0.0, 0.0),
            ..base
        });
        assert!(fast.x > f.x);
        let far = foothold(&Placement {
            v: DVec3::new(9.0, 0.0, 0.0),
            ..base
        });
        // Clamped at max_offset from the hip at touchdown.
        assert!((far.x - (base.hip_ground.x + base.max_offset)).abs() < 1e-12);
    }
}
