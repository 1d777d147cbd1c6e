//! The wire-level safety clamps: every command a controller sends passes [`enforce_limits`]
//! and then [`limit_torque`] at the state it answers; [`damping`] is the safe command.

use gaitd_schema::{go1, motor_mode, LowCmd, LowState, NUM_JOINTS};

/// All joints in damping mode.
pub fn damping(out: &mut LowCmd, kd: f32) {
    out.mode = [motor_mode::DAMPING; NUM_JOINTS];
    out.q_des = [0.0; NUM_JOINTS];
    // q_des must still be inside the joint range to pass validation.
    for (j, q) in out.q_des.iter_mut().enumerate() {
        *q = q.clamp(go1::JOINT_MIN[j], go1::JOINT_MAX[j]);
    }
    out.dq_des = [0.0; NUM_JOINTS];
    out.kp = [0.0; NUM_JOINTS];
    out.kd = [kd; NUM_JOINTS];
    out.tau_ff = [0.0; NUM_JOINTS];
}

/// Clamps every command value into the Go1's limits; a non-finite value turns the whole
/// command into damping. The last line of defence before the wire.
pub fn enforce_limits(out: &mut LowCmd, damping_kd: f32) {
    let finite = out
        .q_des
        .iter()
        .chain(&out.dq_des)
        .chain(&out.kp)
        .chain(&out.kd)
        .chain(&out.tau_ff)
        .all(|x| x.is_finite());
    if !finite {
        damping(out, damping_kd);
        return;
    }
    for j in 0..NUM_JOINTS {
        out.q_des[j] = out.q_des[j].clamp(go1::JOINT_MIN[j], go1::JOINT_MAX[j]);
        out.dq_des[j] = out.dq_des[j].clamp(-go1::SPEED_LIMIT[j], go1::SPEED_LIMIT[j]);
        out.kp[j] = out.kp[j].clamp(0.0, go1::KP_MAX);
        out.kd[j] = out.kd[j].clamp(0.0, go1::KD_MAX);
        out.tau_ff[j] = out.tau_ff[j].clamp(-go1::TORQUE_LIMIT[j], go1::TORQUE_LIMIT[j]);
        if out.mode[j] != motor_mode::SERVO {
            out.mode[j] = motor_mode::DAMPING;
        }
    }
}

/// Keeps the torque each joint's command asks for at the measured state `s` within the motor's
/// limit: a servo joint's q_des moves towards q (and, where that cannot do it, its gains and
/// feed-forward are scaled down); a damped joint's kd is lowered at speed. The motor would
/// saturate anyway; this makes the command say what the motor will do.
pub fn limit_torque(out: &mut LowCmd, s: &LowState) {
    for j in 0..NUM_JOINTS {
        let limit = go1::TORQUE_LIMIT[j];
        let (q, dq) = (s.q[j], s.dq[j]);
        if !(q.is_finite() && dq.is_finite()) {
            continue;
        }
        if out.mode[j] == motor_mode::SERVO {
            let kp = out.kp[j];
            let rest = out.kd[j] * (out.dq_des[j] - dq) + out.tau_ff[j];
            let tau = kp * (out.q_des[j] - q) + rest;
            if kp > 0.0 && tau.abs() > limit {
                let q_des = q + (limit.copysign(tau) - rest) / kp;
                out.q_des[j] = q_des.clamp(go1::JOINT_MIN[j], go1::JOINT_MAX[j]);
            }
            let tau = kp * (out.q_des[j] - q) + rest;
            if tau.abs() > limit {
                // τ is linear in (kp, kd, τ_ff) for the given errors.
                let k = limit / tau.abs() * TORQUE_MARGIN;
                out.kp[j] *= k;
                out.kd[j] *= k;
                out.tau_ff[j] *= k;
            }
        } else {
            let tau = out.kd[j] * dq.abs();
            if tau > limit {
                out.kd[j] = limit / dq.abs() * TORQUE_MARGIN;
            }
        }
    }
}

/// Scaled gains land just inside the limit despite f32 rounding.
const TORQUE_MARGIN: f32 = 0.9999;

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::{Message, Validate};

    fn lying_state() -> LowState {
        crate::poses::state(1, crate::poses::LYING_LEG)
    }

    #[test]
    fn limits_are_enforced() {
        let mut cmd = LowCmd::empty(1);
        cmd.mode = [motor_mode::SERVO; NUM_JOINTS];
        cmd.q_des = [10.0; NUM_JOINTS];
        cmd.tau_ff = [-100.0; NUM_JOINTS];
        cmd.kp = [1e6; NUM_JOINTS];
        cmd.mode[3] = 0x55;
        enforce_limits(&mut cmd, 3.0);
        cmd.validate().unwrap();
        assert_eq!(cmd.mode[3], motor_mode::DAMPING);
        let mut cmd = LowCmd::empty(1);
        cmd.mode = [motor_mode::SERVO; NUM_JOINTS];
        cmd.q_des[0] = f32::NAN;
        enforce_limits(&mut cmd, 3.0);
        assert_eq!(cmd.mode, [motor_mode::DAMPING; NUM_JOINTS]);
        cmd.validate().unwrap();
    }

    fn torque(cmd: &LowCmd, s: &LowState, j: usize) -> f32 {
        cmd.kp[j] * (cmd.q_des[j] - s.q[j]) + cmd.kd[j] * (cmd.dq_des[j] - s.dq[j]) + cmd.tau_ff[j]
    }

    #[test]
    fn torque_is_limited_at_the_measured_state() {
        let mut s = lying_state();
        s.dq = [0.0; NUM_JOINTS];
        s.dq[5] = -25.0; // a calf moving fast: damping alone exceeds the limit
        let mut cmd = LowCmd::empty(1);
        cmd.mode = [motor_mode::SERVO; NUM_JOINTS];
        cmd.kp = [80.0; NUM_JOINTS];
        cmd.kd = [2.0; NUM_JOINTS];
        cmd.q_des = s.q;
        cmd.q_des[1] = s.q[1] - 1.0; // 80 N·m asked of a 23.7 N·m thigh
        cmd.q_des[4] = s.q[4] + 0.1; // 8 N·m: untouched
        cmd.tau_ff[7] = 30.0; // feed-forward over the limit
        cmd.kd[5] = 50.0; // 1250 N·m of damping
        enforce_limits(&mut cmd, 3.0);
        let before = cmd;
        limit_torque(&mut cmd, &s);
        for j in 0..NUM_JOINTS {
            let t = torque(&cmd, &s, j);
            assert!(t.abs() <= go1::TORQUE_LIMIT[j], "joint {j}: {t} N·m");
        }
        assert!((torque(&cmd, &s, 1) + go1::TORQUE_LIMIT[1]).abs() < 1e-3);
        assert_eq!(cmd.q_des[4], before.q_des[4]);
        assert_eq!(cmd.kp[4], 80.0);
        assert!(cmd.kd[5] < 2.0, "kd {}", cmd.kd[5]);
        cmd.validate().unwrap();

        let mut damp = LowCmd::empty(1);
        damping(&mut damp, 3.0);
        s.dq[8] = 20.0; // 60 N·m of damping asked of a 35.55 N·m calf
        limit_torque(&mut damp, &s);
        assert!((damp.kd[8] * 20.0) <= go1::TORQUE_LIMIT[8]);
        assert_eq!(damp.kd[0], 3.0);
    }
}
