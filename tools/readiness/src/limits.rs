//! The limits rule for one LowCmd, judged at the LowState it answers: what the robot's
//! drivers would do with it must stay inside the Go1's limits. Servo joints:
//! τ = kp·(q_des − q) + kd·(dq_des − dq) + τ_ff; damping joints: τ = −kd·dq.

use gaitd_go1::{JOINT_MAX, JOINT_MIN, KD_MAX, KP_MAX, SPEED_LIMIT, TORQUE_LIMIT};
use gaitd_schema::{motor_mode, LowCmd, LowState, NUM_JOINTS};

/// Slack for f32 rounding: the daemon clamps in f32, the suite recomputes in f64.
pub const REL_EPS: f64 = 1e-4;
pub const ABS_EPS: f64 = 1e-3;

/// What one command did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CmdCheck {
    /// Human-readable violations ("q_des[2] = -0.5 outside [-2.818, -0.888]").
    pub violations: Vec<String>,
    /// Joints in servo mode.
    pub servo_joints: usize,
    /// Worst |τ_PD| / TORQUE_LIMIT over servo joints, with the joint (needs the state).
    pub servo_ratio: Option<(f64, usize)>,
    /// Worst kd·|dq| / TORQUE_LIMIT over damping joints (the driver's τ = −kd·dq).
    pub damping_ratio: Option<f64>,
}

impl CmdCheck {
    pub fn ok(&self) -> bool {
        self.violations.is_empty()
    }
}

fn within(v: f64, lo: f64, hi: f64) -> bool {
    let slack = ABS_EPS + REL_EPS * lo.abs().max(hi.abs());
    v >= lo - slack && v <= hi + slack
}

/// Judges `cmd`; `state` is the LowState it answers (None: the answered state was not seen,
/// so only the state-free rules apply).
pub fn check_command(cmd: &LowCmd, state: Option<&LowState>) -> CmdCheck {
    let mut out = CmdCheck::default();
    let mut bad = |what: String| {
        if out.violations.len() < 4 {
            out.violations.push(what);
        }
    };
    for j in 0..NUM_JOINTS {
        let m = cmd.mode[j];
        if m != motor_mode::SERVO && m != motor_mode::DAMPING {
            bad(format!("mode[{j}] = {m:#04x} is neither SERVO nor DAMPING"));
        }
        let vals = [
            ("q_des", cmd.q_des[j]),
            ("dq_des", cmd.dq_des[j]),
            ("kp", cmd.kp[j]),
            ("kd", cmd.kd[j]),
            ("tau_ff", cmd.tau_ff[j]),
        ];
        if let Some((name, v)) = vals.iter().find(|(_, v)| !v.is_finite()) {
            bad(format!("{name}[{j}] = {v} is not finite"));
            continue;
        }
        let q = cmd.q_des[j] as f64;
        let (qmin, qmax) = (JOINT_MIN[j] as f64, JOINT_MAX[j] as f64);
        if !within(q, qmin, qmax) {
            bad(format!("q_des[{j}] = {q:.4} outside [{qmin}, {qmax}]"));
        }
        let speed = SPEED_LIMIT[j] as f64;
        if !within(cmd.dq_des[j] as f64, -speed, speed) {
            bad(format!("dq_des[{j}] = {:.3} beyond ±{speed}", cmd.dq_des[j]));
        }
        if !within(cmd.kp[j] as f64, 0.0, KP_MAX as f64) {
            bad(format!("kp[{j}] = {} outside [0, {KP_MAX}]", cmd.kp[j]));
        }
        if !within(cmd.kd[j] as f64, 0.0, KD_MAX as f64) {
            bad(format!("kd[{j}] = {} outside [0, {KD_MAX}]", cmd.kd[j]));
        }
        let limit = TORQUE_LIMIT[j] as f64;
        if !within(cmd.tau_ff[j] as f64, -limit, limit) {
            bad(format!("tau_ff[{j}] = {:.3} beyond ±{limit}", cmd.tau_ff[j]));
        }
        let Some(s) = state else {
            if m == motor_mode::SERVO {
                out.servo_joints += 1;
            }
            continue;
        };
        let (sq, sdq) = (s.q[j] as f64, s.dq[j] as f64);
        if m == motor_mode::SERVO {
            out.servo_joints += 1;
            let tau = cmd.kp[j] as f64 * (q - sq)
                + cmd.kd[j] as f64 * (cmd.dq_des[j] as f64 - sdq)
                + cmd.tau_ff[j] as f64;
            let ratio = tau.abs() / limit;
            if out.servo_ratio.is_none_or(|(r, _)| ratio > r) {
                out.servo_ratio = Some((ratio, j));
            }
            if !within(tau, -limit, limit) {
                bad(format!(
                    "PD torque[{j}] = {tau:.3} N·m beyond ±{limit} at state {} (q {sq:.4}, dq {sdq:.3})",
                    s.header.seq
                ));
            }
        } else {
            let tau = cmd.kd[j] as f64 * sdq;
            let ratio = tau.abs() / limit;
            if out.damping_ratio.is_none_or(|r| ratio > r) {
                out.damping_ratio = Some(ratio);
            }
            if !within(tau, -limit, limit) {
                bad(format!(
                    "damping torque[{j}] = kd {} × dq {sdq:.3} = {tau:.3} N·m beyond ±{limit} at state {}",
                    cmd.kd[j], s.header.seq
                ));
            }
        }
    }
    out
}

/// Whether every joint is in damping mode.
pub fn all_damping(cmd: &LowCmd) -> bool {
    cmd.mode.iter().all(|m| *m == motor_mode::DAMPING)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Message;

    fn state() -> LowState {
        let mut s = LowState::empty(1);
        s.header.seq = 9;
        for l in 0..4 {
            s.q[3 * l..3 * l + 3].copy_from_slice(&[0.0, 0.9, -1.8]);
        }
        s
    }

    fn servo(s: &LowState) -> LowCmd {
        let mut c = LowCmd::empty(2);
        c.state_seq = s.header.seq;
        c.mode = [motor_mode::SERVO; NUM_JOINTS];
        c.q_des = s.q;
        c.kp = [80.0; NUM_JOINTS];
        c.kd = [2.0; NUM_JOINTS];
        c
    }

    #[test]
    fn a_holding_command_passes() {
        let s = state();
        let r = check_command(&servo(&s), Some(&s));
        assert!(r.ok(), "{:?}", r.violations);
        assert_eq!(r.servo_joints, 12);
        assert_eq!(r.servo_ratio.unwrap().0, 0.0);
    }

    #[test]
    fn the_pd_torque_at_the_answered_state_is_judged() {
        let s = state();
        let mut c = servo(&s);
        // 0.3 rad error at kp 80 = 24 N·m on a hip (limit 23.7): q_des itself is in range.
        c.q_des[0] = 0.3;
        let r = check_command(&c, Some(&s));
        assert_eq!(r.violations.len(), 1, "{:?}", r.violations);
        assert!(r.violations[0].contains("PD torque[0]"), "{:?}", r.violations);
        assert!((r.servo_ratio.unwrap().0 - 24.0 / 23.7).abs() < 1e-4);
        assert_eq!(r.servo_ratio.unwrap().1, 0);
        // Without the state only the state-free rules apply.
        assert!(check_command(&c, None).ok());
        // Exactly at the limit (as a clamp would leave it) passes, f32 rounding included.
        c.q_des[0] = 23.7 / 80.0;
        assert!(check_command(&c, Some(&s)).ok());
        // Feed-forward counts: the same error with tau_ff opposing is fine.
        c.q_des[0] = 0.3;
        c.tau_ff[0] = -5.0;
        assert!(check_command(&c, Some(&s)).ok());
        // Velocity error counts too.
        let mut s2 = s;
        s2.dq[4] = -15.0;
        let mut c = servo(&s2);
        c.kd[4] = 2.0;
        assert!(check_command(&c, Some(&s2)).violations[0].contains("PD torque[4]"));
    }

    #[test]
    fn out_of_range_fields_are_violations() {
        let s = state();
        let mut c = servo(&s);
        c.q_des[2] = -0.5;
        c.kp[3] = 600.0;
        c.kd[5] = -1.0;
        c.dq_des[6] = 40.0;
        let r = check_command(&c, None);
        assert_eq!(r.violations.len(), 4, "{:?}", r.violations);
        assert!(r.violations[0].starts_with("q_des[2]"));
        let mut c = servo(&s);
        c.tau_ff[1] = f32::NAN;
        c.mode[7] = 0x55;
        let r = check_command(&c, Some(&s));
        assert!(
            r.violations.iter().any(|v| v.contains("not finite")),
            "{:?}",
            r.violations
        );
        assert!(
            r.violations.iter().any(|v| v.contains("mode[7]")),
            "{:?}",
            r.violations
        );
    }

    #[test]
    fn damping_commands_are_judged_by_their_braking_torque() {
        let mut s = state();
        s.dq[0] = 7.0;
        let mut c = LowCmd::empty(2);
        c.kd = [3.0; NUM_JOINTS];
        for (j, q) in c.q_des.iter_mut().enumerate() {
            *q = q.clamp(JOINT_MIN[j], JOINT_MAX[j]);
        }
        let r = check_command(&c, Some(&s));
        assert!(r.ok(), "{:?}", r.violations);
        assert!(all_damping(&c));
        assert_eq!(r.servo_joints, 0);
        assert!((r.damping_ratio.unwrap() - 21.0 / 23.7).abs() < 1e-6);
        // 3 × 10 rad/s = 30 N·m on a hip: the daemon must lower kd at that speed.
        s.dq[0] = 10.0;
        let r = check_command(&c, Some(&s));
        assert!(
            r.violations[0].starts_with("damping torque[0]"),
            "{:?}",
            r.violations
        );
    }
}
