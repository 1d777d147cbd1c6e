//! Motor model: Unitree's per-joint servo / damping law, torque clamping at the Go1 limits,
//! a strength scale and a fixed command latency. Evaluated at every physics substep.
//!
//! Strength `s` multiplies the clamped torque: τ = s·clamp(law, ±limit), the same as
//! clamp(s·law, ±s·limit), so a weaker motor is weaker at its limit too.

use std::collections::VecDeque;

use gaitd_schema::{go1, motor_mode, LowCmd, NUM_JOINTS};

/// Damping gain used before the first command and during the lying-start settle, N·m·s/rad.
pub const DEFAULT_DAMPING_KD: f64 = 2.0;

/// One motor command per joint (Unitree order), in f64.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCommand {
    pub mode: [u8; NUM_JOINTS],
    pub q_des: [f64; NUM_JOINTS],
    pub dq_des: [f64; NUM_JOINTS],
    pub kp: [f64; NUM_JOINTS],
    pub kd: [f64; NUM_JOINTS],
    pub tau_ff: [f64; NUM_JOINTS],
}

impl MotorCommand {
    /// Every joint in damping mode with gain `kd`.
    pub fn damping(kd: f64) -> Self {
        MotorCommand {
            mode: [motor_mode::DAMPING; NUM_JOINTS],
            q_des: [0.0; NUM_JOINTS],
            dq_des: [0.0; NUM_JOINTS],
            kp: [0.0; NUM_JOINTS],
            kd: [kd; NUM_JOINTS],
            tau_ff: [0.0; NUM_JOINTS],
        }
    }

    pub fn from_low_cmd(c: &LowCmd) -> Self {
        let f = |a: &[f32; NUM_JOINTS]| a.map(|x| x as f64);
        MotorCommand {
            mode: c.mode,
            q_des: f(&c.q_des),
            dq_des: f(&c.dq_des),
            kp: f(&c.kp),
            kd: f(&c.kd),
            tau_ff: f(&c.tau_ff),
        }
    }

    /// Torque of joint `j` at position `q` and speed `dq`, clamped to the Go1 limit.
    /// Any mode other than SERVO is treated as damping (the safe reading of a bad value).
    #[inline]
    pub fn torque(&self, j: usize, q: f64, dq: f64) -> f64 {
        let tau = if self.mode[j] == motor_mode::SERVO {
            self.kp[j] * (self.q_des[j] - q) + self.kd[j] * (self.dq_des[j] - dq) + self.tau_ff[j]
        } else {
            -self.kd[j] * dq
        };
        let limit = go1::TORQUE_LIMIT[j] as f64;
        // NaN gains or targets give zero torque rather than poisoning the physics.
        if tau.is_nan() {
            0.0
        } else {
            tau.clamp(-limit, limit)
        }
    }
}

/// The motors of one robot: the command in effect, commands still in flight, and the torque
/// applied at the last substep.
#[derive(Debug, Clone)]
pub struct Motors {
    active: MotorCommand,
    /// (substep index at which it takes effect, command), in increasing order.
    pending: VecDeque<(u64, MotorCommand)>,
    delay_substeps: u64,
    strength: f64,
    tau: [f64; NUM_JOINTS],
}

impl Motors {
    /// `delay_substeps`: command latency in physics substeps.
    pub fn new(delay_substeps: u64) -> Self {
        // At most one pending command per substep of the delay window, plus the newest.
        let capacity = delay_substeps as usize + 2;
        Motors {
            active: MotorCommand::damping(DEFAULT_DAMPING_KD),
            pending: VecDeque::with_capacity(capacity),
            delay_substeps,
            strength: 1.0,
            tau: [0.0; NUM_JOINTS],
        }
    }

    /// Scales every torque, limit included, by `strength` (1: nominal).
    pub fn with_strength(mut self, strength: f64) -> Self {
        self.strength = strength;
        self
    }

    pub fn strength(&self) -> f64 {
        self.strength
    }

    /// Latency rounded to whole substeps of `physics_dt`.
    pub fn delay_for(latency_s: f64, physics_dt: f64) -> u64 {
        if latency_s.is_finite() && latency_s > 0.0 {
            (latency_s / physics_dt).round() as u64
        } else {
            0
        }
    }

    pub fn delay_substeps(&self) -> u64 {
        self.delay_substeps
    }

    /// Queues `cmd`, issued just before substep `now`; it takes effect at substep
    /// `now + delay`. A later command for the same substep replaces the earlier one.
    pub fn push(&mut self, now: u64, cmd: MotorCommand) {
        let due = now + self.delay_substeps;
        if let Some(last) = self.pending.back_mut() {
            if last.0 >= due {
                *last = (due, cmd);
                return;
            }
        }
        if self.pending.len() == self.pending.capacity() {
            // Cannot happen with one push per substep; keep the queue bounded regardless.
            if let Some((_, c)) = self.pending.pop_front() {
                self.active = c;
            }
        }
        self.pending.push_back((due, cmd));
    }

    /// All joints damped with `kd` now; commands still in flight are dropped.
    pub fn set_damping(&mut self, kd: f64) {
        self.pending.clear();
        self.active = MotorCommand::damping(kd);
    }

    pub fn reset(&mut self) {
        self.set_damping(DEFAULT_DAMPING_KD);
        self.tau = [0.0; NUM_JOINTS];
    }

    /// Computes the torques of substep `now` from the joint state; returns them.
    pub fn update(&mut self, now: u64, q: &[f64; NUM_JOINTS], dq: &[f64; NUM_JOINTS]) -> &[f64; NUM_JOINTS] {
        while let Some(&(due, cmd)) = self.pending.front() {
            if due > now {
                break;
            }
            self.active = cmd;
            self.pending.pop_front();
        }
        for j in 0..NUM_JOINTS {
            self.tau[j] = self.strength * self.active.torque(j, q[j], dq[j]);
        }
        &self.tau
    }

    /// Torques applied at the last substep (the motors' tau_est).
    pub fn tau(&self) -> &[f64; NUM_JOINTS] {
        &self.tau
    }

    pub fn active(&self) -> &MotorCommand {
        &self.active
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn servo(kp: f64, kd: f64, q_des: f64, dq_des: f64, tau_ff: f64) -> MotorCommand {
        MotorCommand {
            mode: [motor_mode::SERVO; NUM_JOINTS],
            q_des: [q_des; NUM_JOINTS],
            dq_des: [dq_des; NUM_JOINTS],
            kp: [kp; NUM_JOINTS],
            kd: [kd; NUM_JOINTS],
            tau_ff: [tau_ff; NUM_JOINTS],
        }
    }

    #[test]
    fn servo_law_and_clamp() {
        let c = servo(20.0, 0.5, 1.0, 0.2, 0.3);
        // 20·(1 − 0.9) + 0.5·(0.2 − (−1)) + 0.3 = 2 + 0.6 + 0.3
        assert!((c.torque(1, 0.9, -1.0) - 2.9).abs() < 1e-12);
        // Hip limit 23.7, calf limit 35.55.
        assert_eq!(c.torque(0, -10.0, 0.0), 23.7f32 as f64);
        assert_eq!(c.torque(2, 10.0, 0.0), -(35.55f32 as f64));
        assert_eq!(c.torque(5, -10.0, 0.0), 35.55f32 as f64);
    }

    #[test]
    fn damping_law_ignores_targets_and_clamps() {
        let mut c = servo(100.0, 3.0, 1.0, 5.0, 4.0);
        c.mode = [motor_mode::DAMPING; NUM_JOINTS];
        assert!((c.torque(4, 0.0, 2.0) - -6.0).abs() < 1e-12);
        assert_eq!(c.torque(4, 0.0, -100.0), 23.7f32 as f64);
        // Unknown mode: damping.
        c.mode[3] = 0x07;
        assert!((c.torque(3, 0.0, 1.0) - -3.0).abs() < 1e-12);
        // NaN: no torque.
        c.kd[6] = f64::NAN;
        assert_eq!(c.torque(6, 0.0, 1.0), 0.0);
    }

    #[test]
    fn before_any_command_joints_are_damped() {
        let mut m = Motors::new(0);
        let tau = m.update(0, &[0.5; NUM_JOINTS], &[1.0; NUM_JOINTS]);
        assert!(tau.iter().all(|&t| (t + DEFAULT_DAMPING_KD).abs() < 1e-12));
    }

    #[test]
    fn latency_delays_by_whole_substeps() {
        assert_eq!(Motors::delay_for(0.03, 0.001), 30);
        assert_eq!(Motors::delay_for(0.0, 0.001), 0);
        let delay = 3;
        let mut m = Motors::new(delay);
        let cmd = servo(0.0, 0.0, 0.0, 0.0, 1.5);
        m.push(10, cmd);
        let (q, dq) = ([0.0; NUM_JOINTS], [0.0; NUM_JOINTS]);
        for now in 10..13 {
            assert_eq!(m.update(now, &q, &dq)[0], 0.0, "substep {now}");
        }
        assert_eq!(m.update(13, &q, &dq)[0], 1.5);
        // Zero latency: effective at the very next substep.
        let mut m = Motors::new(0);
        m.push(5, cmd);
        assert_eq!(m.update(5, &q, &dq)[0], 1.5);
    }

    #[test]
    fn queue_stays_bounded_and_ordered() {
        let delay = 4;
        let mut m = Motors::new(delay);
        let cap = m.pending.capacity();
        let (q, dq) = ([0.0; NUM_JOINTS], [0.0; NUM_JOINTS]);
        for now in 0..100u64 {
            // Two commands per substep: the second replaces the first.
            m.push(now, servo(0.0, 0.0, 0.0, 0.0, now as f64 * 0.01));
            m.push(now, servo(0.0, 0.0, 0.0, 0.0, now as f64 * 0.01 + 0.001));
            let t = m.update(now, &q, &dq)[0];
            if now >= delay {
                assert!((t - ((now - delay) as f64 * 0.01 + 0.001)).abs() < 1e-12);
            }
            assert!(m.pending.len() <= delay as usize + 1);
        }
        assert_eq!(m.pending.capacity(), cap);
    }

    #[test]
    fn strength_scales_the_torque_and_its_limit() {
        let (q, dq) = ([0.0; NUM_JOINTS], [0.0; NUM_JOINTS]);
        let mut m = Motors::new(0).with_strength(0.9);
        m.push(0, servo(0.0, 0.0, 0.0, 0.0, 2.0));
        assert!((m.update(0, &q, &dq)[0] - 1.8).abs() < 1e-12);
        m.push(1, servo(0.0, 0.0, 0.0, 0.0, 1000.0));
        assert!((m.update(1, &q, &dq)[2] - 0.9 * 35.55f32 as f64).abs() < 1e-9);
        // Nominal strength is exactly the old law.
        let mut m = Motors::new(0);
        m.push(0, servo(20.0, 0.5, 1.0, 0.2, 0.3));
        assert_eq!(
            m.update(0, &[0.9; NUM_JOINTS], &[-1.0; NUM_JOINTS])[1],
            servo(20.0, 0.5, 1.0, 0.2, 0.3).torque(1, 0.9, -1.0)
        );
    }

    #[test]
    fn set_damping_drops_commands_in_flight() {
        let mut m = Motors::new(2);
        m.push(0, servo(0.0, 0.0, 0.0, 0.0, 1.0));
        m.set_damping(5.0);
        let (q, dq) = ([0.0; NUM_JOINTS], [1.0; NUM_JOINTS]);
        for now in 0..5 {
            assert!((m.update(now, &q, &dq)[0] + 5.0).abs() < 1e-12);
        }
    }
}
