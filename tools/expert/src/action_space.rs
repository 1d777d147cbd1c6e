//! The learning action space the dreamer uses (Walk These Ways, facts §3): joint targets
//! q_des = q_nominal + scale·a under fixed gains Kp, Kd, with dq_des = 0 and no feed-forward.
//!
//! Conversion from an expert torque τ at the measured (q, dq): the motor applies
//! Kp·(q_des − q) − Kd·dq, so the target that gives τ now is q_des = q + (τ + Kd·dq)/Kp and
//! a = (q_des − q_nominal)/scale, clipped to ±clip. Within the tick the motor law keeps running
//! on the changing (q, dq), so the applied torque drifts from τ: `episode` measures by how much.

use gaitd_go1::{JOINT_MAX, JOINT_MIN, KD_MAX, KP_MAX};
use gaitd_schema::{motor_mode, LowCmd, Message, NUM_JOINTS};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionSpace {
    /// Nominal joint angles, Unitree order, rad.
    pub q_nominal: [f64; NUM_JOINTS],
    /// Radians per unit action, per joint.
    pub scale: [f64; NUM_JOINTS],
    pub kp: f64,
    pub kd: f64,
    /// Actions are clipped to ±clip.
    pub clip: f64,
}

/// Walk These Ways' nominal pose: hips FL/RL +0.1, FR/RR −0.1; thighs front 0.8, rear 1.0;
/// calves −1.5 (Unitree order FR, FL, RR, RL).
pub const WTW_NOMINAL: [f64; NUM_JOINTS] = [-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5];

impl Default for ActionSpace {
    fn default() -> Self {
        let mut scale = [0.25; NUM_JOINTS];
        for leg in 0..4 {
            scale[3 * leg] = 0.125;
        }
        ActionSpace {
            q_nominal: WTW_NOMINAL,
            scale,
            kp: 20.0,
            kd: 0.5,
            clip: 10.0,
        }
    }
}

impl ActionSpace {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.kp.is_finite() && self.kp > 0.0 && self.kp <= KP_MAX as f64) {
            return Err(format!("action kp {} must be in (0, {KP_MAX}]", self.kp));
        }
        if !(self.kd.is_finite() && self.kd >= 0.0 && self.kd <= KD_MAX as f64) {
            return Err(format!("action kd {} must be in [0, {KD_MAX}]", self.kd));
        }
        if !(self.clip.is_finite() && self.clip > 0.0) {
            return Err(format!("action clip {} must be finite and > 0", self.clip));
        }
        if !self.scale.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err("action scales must be finite and > 0".into());
        }
        if !self.q_nominal.iter().all(|q| q.is_finite()) {
            return Err("nominal pose must be finite".into());
        }
        Ok(())
    }

    /// The action whose PD torque at (q, dq) is τ (before clipping).
    pub fn from_torque(
        &self,
        q: &[f64; NUM_JOINTS],
        dq: &[f64; NUM_JOINTS],
        tau: &[f64; NUM_JOINTS],
    ) -> [f64; NUM_JOINTS] {
        let mut a = [0.0; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            let q_des = q[j] + (tau[j] + self.kd * dq[j]) / self.kp;
            a[j] = ((q_des - self.q_nominal[j]) / self.scale[j]).clamp(-self.clip, self.clip);
        }
        a
    }

    pub fn target(&self, a: &[f64; NUM_JOINTS]) -> [f64; NUM_JOINTS] {
        let mut q = [0.0; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            // A non-finite action means the nominal pose, never a NaN target on the wire.
            let aj = if a[j].is_finite() {
                a[j].clamp(-self.clip, self.clip)
            } else {
                0.0
            };
            q[j] = self.q_nominal[j] + self.scale[j] * aj;
        }
        q
    }

    /// The motor torque of action `a` at (q, dq), before the motor's own clamp.
    pub fn torque(
        &self,
        a: &[f64; NUM_JOINTS],
        q: &[f64; NUM_JOINTS],
        dq: &[f64; NUM_JOINTS],
    ) -> [f64; NUM_JOINTS] {
        let t = self.target(a);
        let mut tau = [0.0; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            tau[j] = self.kp * (t[j] - q[j]) - self.kd * dq[j];
        }
        tau
    }

    /// The motor command of action `a`. Targets outside the joint range are clamped to it (the
    /// wire refuses them), which the reproduction measurement includes.
    pub fn command(&self, a: &[f64; NUM_JOINTS]) -> LowCmd {
        let t = self.target(a);
        let mut cmd = LowCmd::empty(0);
        for j in 0..NUM_JOINTS {
            cmd.mode[j] = motor_mode::SERVO;
            cmd.q_des[j] = (t[j] as f32).clamp(JOINT_MIN[j], JOINT_MAX[j]);
            cmd.kp[j] = self.kp as f32;
            cmd.kd[j] = self.kd as f32;
        }
        cmd
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_converted_action_reproduces_the_torque_at_the_same_state() {
        let s = ActionSpace::default();
        let q = WTW_NOMINAL.map(|x| x + 0.05);
        let dq = [1.5; NUM_JOINTS];
        let tau: [f64; NUM_JOINTS] = std::array::from_fn(|j| (j as f64 - 6.0) * 2.0);
        let a = s.from_torque(&q, &dq, &tau);
        let back = s.torque(&a, &q, &dq);
        for j in 0..NUM_JOINTS {
            assert!(
                (back[j] - tau[j]).abs() < 1e-9,
                "joint {j}: {} vs {}",
                back[j],
                tau[j]
            );
        }
    }

    #[test]
    fn large_torques_are_clipped_and_commands_stay_on_the_wire() {
        let s = ActionSpace::default();
        let a = s.from_torque(&WTW_NOMINAL, &[0.0; NUM_JOINTS], &[1000.0; NUM_JOINTS]);
        assert!(a.iter().all(|x| *x == s.clip));
        let cmd = s.command(&a);
        for j in 0..NUM_JOINTS {
            assert!(cmd.q_des[j] >= JOINT_MIN[j] && cmd.q_des[j] <= JOINT_MAX[j]);
            assert_eq!(cmd.kp[j], 20.0);
        }
        let mut nan = [0.0; NUM_JOINTS];
        nan[3] = f64::NAN;
        assert!(s.command(&nan).q_des.iter().all(|q| q.is_finite()));
        let mut bad = s.clone();
        bad.kp = 0.0;
        assert!(bad.validate().is_err());
        assert!(s.validate().is_ok());
    }
}
