//! The daemon's safety state machine and the stand controller: wait for state, rise from
//! whatever pose the robot is in to the stand pose, hold it, hand the robot to the learned
//! controller while the operator asks to walk (and rise again from wherever walking left the
//! legs when it stops); damp on operator request, on lost state, and (latched) on e-stop.
//! Pure logic: no I/O, no allocation, every output inside the Go1 limits.

use gaitd_go1::{damping, enforce_limits, kinematics};
use gaitd_schema::{controller_state, motor_mode, operator_mode, LowCmd, LowState, NUM_JOINTS};
use glam::{Quat, Vec3};

use crate::config::Config;

const G: f32 = 9.81;
/// Share of the rise spent bringing the hips to their target before the legs extend.
const HIP_PHASE: f32 = 0.3;

fn smoothstep(x: f32) -> f32 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// No valid state yet.
    Waiting,
    Rising {
        start_q: [f32; NUM_JOINTS],
        elapsed_s: f32,
    },
    Standing,
    /// The learned controller drives the robot (it writes the command).
    Walking,
    /// Damped by request or because the state went stale; leaves when both clear.
    Damping,
    /// Latched until restart.
    EStop,
}

/// What one tick knows.
#[derive(Debug, Clone, Copy)]
pub struct TickInput<'a> {
    /// The newest accepted state, if any ever arrived.
    pub state: Option<&'a LowState>,
    /// Consecutive ticks without a fresh state (0 when this tick got one).
    pub stale_ticks: u32,
    /// The operator's mode ([`operator_mode`]).
    pub operator_mode: u32,
    /// A learned controller is ready to walk the robot when the operator asks (policy and
    /// mppi modes with weights).
    pub can_walk: bool,
}

pub struct StandController {
    target_q: [f32; NUM_JOINTS],
    dt: f32,
    rise_time_s: f32,
    kp: f32,
    kd: f32,
    kp_start: f32,
    damping_kd: f32,
    leg_load_n: f32,
    stale_ticks_to_damp: u32,
    phase: Phase,
}

impl StandController {
    pub fn new(cfg: &Config) -> Self {
        // Config::validate guarantees the height is reachable.
        let leg = kinematics::stand_pose(cfg.stand.height_m).unwrap_or([0.0, 0.9, -1.8]);
        let mut target_q = [0.0; NUM_JOINTS];
        for l in 0..4 {
            target_q[3 * l..3 * l + 3].copy_from_slice(&leg);
        }
        StandController {
            target_q,
            dt: (1.0 / cfg.rate_hz) as f32,
            rise_time_s: cfg.stand.rise_time_s,
            kp: cfg.stand.kp,
            kd: cfg.stand.kd,
            kp_start: cfg.stand.kp_start,
            damping_kd: cfg.damping_kd,
            leg_load_n: cfg.robot_mass_kg * G / 4.0,
            stale_ticks_to_damp: cfg.stale_ticks_to_damp,
            phase: Phase::Waiting,
        }
    }

    pub fn target_q(&self) -> &[f32; NUM_JOINTS] {
        &self.target_q
    }

    /// The [`controller_state`] code of the current phase.
    pub fn state_code(&self) -> u32 {
        match self.phase {
            Phase::Waiting => controller_state::WAITING,
            Phase::Rising { .. } => controller_state::STANDING_UP,
            Phase::Standing => controller_state::STANDING,
            Phase::Walking => controller_state::WALKING,
            Phase::Damping => controller_state::DAMPING,
            Phase::EStop => controller_state::ESTOP,
        }
    }

    /// Whether the learned controller drives the robot this tick (it then writes the command).
    pub fn walking(&self) -> bool {
        self.phase == Phase::Walking
    }

    /// Advances one tick and writes the motor command (header untouched; left as it is while
    /// walking, for the learned controller to write).
    pub fn tick(&mut self, input: &TickInput, out: &mut LowCmd) {
        self.phase = self.next_phase(input);
        self.command(input, out);
        // Walking starts on the tick standing is reached.
        if self.phase == Phase::Standing && Self::walk_requested(input) {
            self.phase = Phase::Walking;
        }
    }

    fn walk_requested(input: &TickInput) -> bool {
        input.can_walk && input.operator_mode == operator_mode::WALK
    }

    /// The command of the current phase; advances a rise.
    fn command(&mut self, input: &TickInput, out: &mut LowCmd) {
        match (self.phase, input.state) {
            (Phase::Rising { start_q, elapsed_s }, Some(s)) => {
                // First bring the hips in while the legs still carry little load (feet slide
                // freely), then extend thigh and calf with rising stiffness and feed-forward.
                // Extending with splayed hips would leave the feet stuck wide by friction.
                let t_hips = HIP_PHASE * self.rise_time_s;
                let mut q_des = start_q;
                for l in 0..4 {
                    q_des[3 * l] = self.target_q[3 * l];
                }
                let (kp, ff) = if elapsed_s < t_hips {
                    let a = smoothstep(elapsed_s / t_hips);
                    for l in 0..4 {
                        let j = 3 * l;
                        q_des[j] = start_q[j] + a * (self.target_q[j] - start_q[j]);
                    }
                    (self.kp_start, 0.0)
                } else {
                    let a = smoothstep((elapsed_s - t_hips) / (self.rise_time_s - t_hips));
                    for (j, q) in q_des.iter_mut().enumerate() {
                        *q += a * (self.target_q[j] - *q);
                    }
                    (self.kp_start + a * (self.kp - self.kp_start), a)
                };
                self.servo(out, &q_des, kp, ff, s);
                // The hips drag the feet sideways over the ground: they need full stiffness.
                for l in 0..4 {
                    out.kp[3 * l] = self.kp;
                }
                self.phase = if elapsed_s + self.dt >= self.rise_time_s {
                    Phase::Standing
                } else {
                    Phase::Rising {
                        start_q,
                        elapsed_s: elapsed_s + self.dt,
                    }
                };
            }
            (Phase::Standing, Some(s)) => {
                let q_des = self.target_q;
                self.servo(out, &q_des, self.kp, 1.0, s);
            }
            (Phase::Walking, Some(_)) => return,
            _ => damping(out, self.damping_kd),
        }
        enforce_limits(out, self.damping_kd);
    }

    fn next_phase(&self, input: &TickInput) -> Phase {
        if matches!(self.phase, Phase::EStop) || input.operator_mode == operator_mode::ESTOP {
            return Phase::EStop;
        }
        let Some(state) = input.state else {
            return Phase::Waiting;
        };
        let lost = input.stale_ticks >= self.stale_ticks_to_damp;
        if lost || input.operator_mode == operator_mode::DAMP {
            return Phase::Damping;
        }
        let rise = Phase::Rising {
            start_q: state.q,
            elapsed_s: 0.0,
        };
        match self.phase {
            // Rise from wherever the robot is now: after damping it may have sat down, after
            // walking the legs are wherever the gait left them.
            Phase::Waiting | Phase::Damping => rise,
            Phase::Walking if !Self::walk_requested(input) => rise,
            p => p,
        }
    }

    /// PD to `q_des` with the gravity feed-forward scaled by `ff_scale`.
    fn servo(&self, out: &mut LowCmd, q_des: &[f32; NUM_JOINTS], kp: f32, ff_scale: f32, s: &LowState) {
        let q = s.imu_quat;
        let body_to_world = Quat::from_xyzw(q[1], q[2], q[3], q[0]).normalize();
        // Each foot pushes down on the ground with a quarter of the weight (world frame).
        let f_body = body_to_world.inverse() * Vec3::new(0.0, 0.0, -self.leg_load_n * ff_scale);
        for leg in 0..4 {
            let r = 3 * leg..3 * leg + 3;
            let ql = [s.q[r.start], s.q[r.start + 1], s.q[r.start + 2]];
            let tau = kinematics::torques_for_foot_force(leg, ql, f_body);
            out.tau_ff[r.clone()].copy_from_slice(&tau);
        }
        out.mode = [motor_mode::SERVO; NUM_JOINTS];
        out.q_des = *q_des;
        out.dq_des = [0.0; NUM_JOINTS];
        out.kp = [kp; NUM_JOINTS];
        out.kd = [self.kd; NUM_JOINTS];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Message;
    use gaitd_schema::Validate;

    fn lying_state() -> LowState {
        gaitd_go1::poses::state(1, gaitd_go1::poses::LYING_LEG)
    }

    fn input(state: Option<&LowState>, stale: u32, mode: u32) -> TickInput<'_> {
        TickInput {
            state,
            stale_ticks: stale,
            operator_mode: mode,
            can_walk: true,
        }
    }

    #[test]
    fn rises_smoothly_then_stands_and_every_command_is_valid() {
        let cfg = Config::default();
        let mut c = StandController::new(&cfg);
        let s = lying_state();
        let mut cmd = LowCmd::empty(1);
        c.tick(&input(Some(&s), 0, operator_mode::STAND), &mut cmd);
        assert_eq!(c.state_code(), controller_state::STANDING_UP);
        assert_eq!(cmd.q_des, s.q, "the rise starts at the measured pose");
        let ticks = (cfg.stand.rise_time_s * cfg.rate_hz as f32).ceil() as usize;
        let mut prev = cmd.q_des;
        for _ in 0..ticks {
            c.tick(&input(Some(&s), 0, operator_mode::STAND), &mut cmd);
            cmd.validate().unwrap();
            let step = prev
                .iter()
                .zip(&cmd.q_des)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(step < 0.01, "jerky rise: {step} rad in one tick");
            prev = cmd.q_des;
        }
        assert_eq!(c.state_code(), controller_state::STANDING);
        assert_eq!(&cmd.q_des, c.target_q());
        assert_eq!(cmd.kp, [cfg.stand.kp; NUM_JOINTS]);
        // Gravity feed-forward: knees push (negative calf torque for a foot under the hip is
        // not required by sign convention, but it must be non-zero and within limits).
        assert!(cmd.tau_ff.iter().any(|t| t.abs() > 0.5));
    }

    #[test]
    fn feed_forward_matches_statics_for_a_level_trunk() {
        let cfg = Config::default();
        let c = StandController::new(&cfg);
        let mut s = lying_state();
        s.q = *c.target_q();
        let mut cmd = LowCmd::empty(1);
        c.servo(&mut cmd, &s.q, 80.0, 1.0, &s);
        // Foot straight below the thigh joint: the thigh carries no moment, the calf carries
        // load·l·sin(θ) and the hip abduction carries load·y-offset.
        let theta = s.q[1];
        let load = cfg.robot_mass_kg * G / 4.0;
        assert!(cmd.tau_ff[1].abs() < 1e-3, "{:?}", cmd.tau_ff);
        assert!(
            (cmd.tau_ff[2].abs() - load * 0.213 * theta.sin()).abs() < 1e-3,
            "{:?}",
            cmd.tau_ff
        );
        assert!(
            (cmd.tau_ff[0].abs() - load * 0.08).abs() < 1e-3,
            "{:?}",
            cmd.tau_ff
        );
        // Right and left hips push opposite ways.
        assert!(cmd.tau_ff[0] * cmd.tau_ff[3] < 0.0);
    }

    #[test]
    fn waits_damped_without_state() {
        let mut c = StandController::new(&Config::default());
        let mut cmd = LowCmd::empty(1);
        c.tick(&input(None, 0, operator_mode::STAND), &mut cmd);
        assert_eq!(c.state_code(), controller_state::WAITING);
        assert_eq!(cmd.mode, [motor_mode::DAMPING; NUM_JOINTS]);
        cmd.validate().unwrap();
    }

    #[test]
    fn stale_state_damps_and_fresh_state_rises_again() {
        let cfg = Config::default();
        let mut c = StandController::new(&cfg);
        let s = lying_state();
        let mut cmd = LowCmd::empty(1);
        for _ in 0..600 {
            c.tick(&input(Some(&s), 0, operator_mode::STAND), &mut cmd);
        }
        assert_eq!(c.state_code(), controller_state::STANDING);
        c.tick(&input(Some(&s), 1, operator_mode::STAND), &mut cmd);
        assert_eq!(
            c.state_code(),
            controller_state::STANDING,
            "one late state is tolerated"
        );
        c.tick(
            &input(Some(&s), cfg.stale_ticks_to_damp, operator_mode::STAND),
            &mut cmd,
        );
        assert_eq!(c.state_code(), controller_state::DAMPING);
        assert_eq!(cmd.mode, [motor_mode::DAMPING; NUM_JOINTS]);
        c.tick(&input(Some(&s), 0, operator_mode::STAND), &mut cmd);
        assert_eq!(c.state_code(), controller_state::STANDING_UP);
    }

    #[test]
    fn estop_latches() {
        let mut c = StandController::new(&Config::default());
        let s = lying_state();
        let mut cmd = LowCmd::empty(1);
        c.tick(&input(Some(&s), 0, operator_mode::ESTOP), &mut cmd);
        assert_eq!(c.state_code(), controller_state::ESTOP);
        c.tick(&input(Some(&s), 0, operator_mode::STAND), &mut cmd);
        assert_eq!(c.state_code(), controller_state::ESTOP);
        assert_eq!(cmd.mode, [motor_mode::DAMPING; NUM_JOINTS]);
    }
}
