//! The gait-conditioned expert: the gait clock decides which feet are in stance; convex MPC
//! gives the stance forces, mapped to joint torques through the leg Jacobian; swing feet follow
//! a Raibert foothold through Cartesian PD. One call per control tick.
//!
//! What it reads (a training-time teacher may use simulator truth): joint positions and speeds,
//! the IMU quaternion and gyro from `LowState`; base position and world linear velocity from
//! `SimTruth`. It does not read contact sensors or foot forces: contacts follow the gait clock.

use gaitd_go1::kinematics::{foot_jacobian, foot_position, side};
use gaitd_go1::{FOOT_RADIUS, HIP_OFFSETS, JOINT_MAX, JOINT_MIN, TORQUE_LIMIT};
use gaitd_schema::{motor_mode, LowCmd, LowState, Message, SimTruth, NUM_JOINTS, NUM_LEGS};
use glam::{DMat3, DQuat, DVec3, EulerRot};
use serde::{Deserialize, Serialize};

use crate::gait::{Gait, GaitClock, LegPhase};
use crate::mpc::{ConvexMpc, MpcConfig, MpcProblem};
use crate::swing::{foothold, swing_point, Placement};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    pub mpc: MpcConfig,
    /// Control ticks between MPC solves (also solved whenever the contact set changes).
    pub mpc_every_ticks: u32,
    /// Trunk-origin height reference, m.
    pub height: f64,
    /// Swing apex above the higher end of the swing, m.
    pub swing_height: f64,
    /// Cartesian swing PD, N/m and N·s/m.
    pub kp_swing: [f64; 3],
    pub kd_swing: [f64; 3],
    /// Cartesian damping of stance feet against sliding, N·s/m.
    pub kd_stance: f64,
    /// Raibert velocity feedback gain, s.
    pub raibert_k: f64,
    /// Largest foothold offset from the hip, m.
    pub max_foothold_offset: f64,
    /// Commanded linear acceleration limit, m/s², and yaw acceleration limit, rad/s².
    pub accel_limit: f64,
    pub yaw_accel_limit: f64,
    /// All four feet in stance for this long after start before the gait clock runs, s.
    pub stand_s: f64,
    /// Centre of mass of the whole robot in the trunk frame, m.
    pub com_offset: [f64; 3],
    /// The position and yaw setpoints integrate the command and stay this close to the
    /// measured values (m, rad): integral action on velocity without wind-up.
    pub max_position_error: f64,
    pub max_yaw_error: f64,
    /// Stance legs add this times the joint speed, cancelling the joints' viscous damping,
    /// which otherwise brakes the body at speed. It is the NOMINAL damping (default: the
    /// built-in MJCF's, `gaitd_sim::model::BUILTIN_JOINT_DAMPING`), what a real controller can
    /// know; episodes with randomised damping never change it.
    pub stance_damping_comp: f64,
    /// Footholds sit this far outside the hip joint (m; the thigh offset puts the foot 0.08
    /// outside). A gait whose same-side legs move together (pace) narrows it by
    /// `pace_narrowing`, so the two supporting feet stay under the body.
    pub foot_lateral_offset: f64,
    pub pace_narrowing: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            mpc: MpcConfig::default(),
            mpc_every_ticks: 5,
            height: 0.30,
            swing_height: 0.08,
            kp_swing: [500.0, 500.0, 500.0],
            kd_swing: [10.0, 10.0, 10.0],
            kd_stance: 0.0,
            raibert_k: 0.03,
            max_foothold_offset: 0.3,
            accel_limit: 1.0,
            yaw_accel_limit: 2.0,
            stand_s: 0.5,
            com_offset: [0.0, 0.0, 0.0],
            max_position_error: 0.3,
            max_yaw_error: 0.2,
            stance_damping_comp: gaitd_sim::model::BUILTIN_JOINT_DAMPING,
            foot_lateral_offset: 0.08,
            pace_narrowing: 0.06,
        }
    }
}

impl ExpertConfig {
    /// Reads and validates a TOML config; every error names the file.
    pub fn from_file(path: &std::path::Path) -> Result<ExpertConfig, String> {
        let at = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
        let text = std::fs::read_to_string(path).map_err(|e| at(&e))?;
        let cfg: ExpertConfig = toml::from_str(&text).map_err(|e| at(&e))?;
        cfg.validate().map_err(|e| at(&e))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        self.mpc.validate()?;
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{name} {v} must be finite and > 0"))
            }
        };
        if self.mpc_every_ticks == 0 {
            return Err("mpc_every_ticks must be >= 1".into());
        }
        pos("height", self.height)?;
        pos("swing_height", self.swing_height)?;
        pos("max_foothold_offset", self.max_foothold_offset)?;
        pos("accel_limit", self.accel_limit)?;
        pos("yaw_accel_limit", self.yaw_accel_limit)?;
        if !(self.stance_damping_comp.is_finite() && (0.0..=5.0).contains(&self.stance_damping_comp)) {
            return Err(format!(
                "stance_damping_comp {} must be in [0, 5]",
                self.stance_damping_comp
            ));
        }
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        if !nonneg(self.max_position_error) || !nonneg(self.max_yaw_error) {
            return Err("max_position_error and max_yaw_error must be finite and >= 0".into());
        }
        for v in self.kp_swing.iter().chain(&self.kd_swing).chain([
            &self.kd_stance,
            &self.raibert_k,
            &self.stand_s,
        ]) {
            if !(v.is_finite() && *v >= 0.0) {
                return Err(format!("gains and times must be finite and >= 0, got {v}"));
            }
        }
        if !(self.foot_lateral_offset.is_finite() && self.pace_narrowing.is_finite()) {
            return Err("foot_lateral_offset and pace_narrowing must be finite".into());
        }
        if !self.com_offset.iter().all(|v| v.is_finite() && v.abs() < 0.1) {
            return Err(format!("com_offset {:?} must be within 0.1 m", self.com_offset));
        }
        Ok(())
    }
}

/// What the expert reads each tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Observation {
    pub q: [f64; NUM_JOINTS],
    pub dq: [f64; NUM_JOINTS],
    /// (w, x, y, z).
    pub quat: [f64; 4],
    /// Body-frame angular velocity, rad/s.
    pub gyro: [f64; 3],
    /// Truth: trunk origin, world, m.
    pub base_pos: [f64; 3],
    /// Truth: world linear velocity, m/s.
    pub base_vel_world: [f64; 3],
}

impl Observation {
    pub fn from_messages(s: &LowState, t: &SimTruth) -> Observation {
        Observation {
            q: s.q.map(f64::from),
            dq: s.dq.map(f64::from),
            quat: s.imu_quat.map(f64::from),
            gyro: s.imu_gyro.map(f64::from),
            base_pos: t.base_pos,
            base_vel_world: t.base_lin_vel_world,
        }
    }
}

/// The operator's request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Body-frame forward and lateral speed, m/s, and yaw rate, rad/s.
    pub vx: f64,
    pub vy: f64,
    pub yaw_rate: f64,
    pub gait: Gait,
}

impl Command {
    pub fn stand(gait: Gait) -> Command {
        Command {
            vx: 0.0,
            vy: 0.0,
            yaw_rate: 0.0,
            gait,
        }
    }
}

/// One tick's output: the motor command and what went into it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    pub cmd: LowCmd,
    /// Joint torques the expert wants, before clamping at the motor limits, N·m.
    pub tau: [f64; NUM_JOINTS],
    pub stance: [bool; NUM_LEGS],
    /// Each leg's phase in [0, 1).
    pub foot_phase: [f64; NUM_LEGS],
    /// Gait clock, current (smoothed) gait, and the filtered command (vx, vy, yaw rate).
    pub clock_g: f64,
    pub gait: Gait,
    pub cmd_filtered: [f64; 3],
    pub mpc_solved: bool,
    /// Stance forces in use (world frame, on the robot), N.
    pub forces: [[f64; 3]; NUM_LEGS],
}

pub struct Expert {
    cfg: ExpertConfig,
    dt: f64,
    mpc: ConvexMpc,
    problem: MpcProblem,
    clock: GaitClock,
    forces: [[f64; 3]; NUM_LEGS],
    was_stance: [bool; NUM_LEGS],
    lift_off: [DVec3; NUM_LEGS],
    cmd: [f64; 3],
    /// World x, y and yaw setpoints (None until the first observation).
    setpoint: Option<[f64; 3]>,
    time: f64,
    ticks_since_solve: u32,
    pub mpc_failures: u64,
    pub mpc_solves: u64,
}

/// Rotation, Euler angles and the feet of one observation.
struct Body {
    r: DMat3,
    rpy: [f64; 3],
    pos: DVec3,
    vel: DVec3,
    omega_world: DVec3,
    omega_body: DVec3,
    /// Foot centres relative to the trunk origin, body frame.
    feet_body: [DVec3; NUM_LEGS],
    jac: [DMat3; NUM_LEGS],
}

impl Body {
    fn new(o: &Observation) -> Body {
        let [w, x, y, z] = o.quat;
        let quat = DQuat::from_xyzw(x, y, z, w).normalize();
        let r = DMat3::from_quat(quat);
        let (yaw, pitch, roll) = quat.to_euler(EulerRot::ZYX);
        let omega_body = DVec3::from(o.gyro);
        let mut feet_body = [DVec3::ZERO; NUM_LEGS];
        let mut jac = [DMat3::ZERO; NUM_LEGS];
        for leg in 0..NUM_LEGS {
            let q = [o.q[3 * leg], o.q[3 * leg + 1], o.q[3 * leg + 2]].map(|v| v as f32);
            feet_body[leg] = DVec3::from(HIP_OFFSETS[leg].map(f64::from)) + foot_position(leg, q).as_dvec3();
            jac[leg] = foot_jacobian(leg, q).as_dmat3();
        }
        Body {
            r,
            rpy: [roll, pitch, yaw],
            pos: DVec3::from(o.base_pos),
            vel: DVec3::from(o.base_vel_world),
            omega_world: r * omega_body,
            omega_body,
            feet_body,
            jac,
        }
    }
    fn foot_world(&self, leg: usize) -> DVec3 {
        self.pos + self.r * self.feet_body[leg]
    }
}

impl Expert {
    /// `dt` is the control period the expert is called at.
    pub fn new(cfg: ExpertConfig, dt: f64, gait: Gait) -> Result<Expert, String> {
        cfg.validate()?;
        gait.validate()?;
        if !(dt.is_finite() && dt > 0.0 && dt < 0.1) {
            return Err(format!("control period {dt} must be in (0, 0.1) s"));
        }
        let h = cfg.mpc.horizon;
        Ok(Expert {
            mpc: ConvexMpc::new(cfg.mpc.clone()),
            problem: MpcProblem {
                x0: [0.0; 12],
                reference: vec![[0.0; 12]; h],
                contact: vec![[true; NUM_LEGS]; h],
                feet: vec![[[0.0; 3]; NUM_LEGS]; h],
            },
            clock: GaitClock::new(gait),
            forces: [[0.0; 3]; NUM_LEGS],
            was_stance: [true; NUM_LEGS],
            lift_off: [DVec3::ZERO; NUM_LEGS],
            cmd: [0.0; 3],
            setpoint: None,
            time: 0.0,
            ticks_since_solve: u32::MAX,
            mpc_failures: 0,
            mpc_solves: 0,
            cfg,
            dt,
        })
    }

    fn walking(&self) -> bool {
        self.time >= self.cfg.stand_s
    }

    fn filter_command(&mut self, c: &Command) {
        let lim = [
            self.cfg.accel_limit,
            self.cfg.accel_limit,
            self.cfg.yaw_accel_limit,
        ];
        let target = [c.vx, c.vy, c.yaw_rate];
        for i in 0..3 {
            let t = if target[i].is_finite() { target[i] } else { 0.0 };
            self.cmd[i] += (t - self.cmd[i]).clamp(-lim[i] * self.dt, lim[i] * self.dt);
        }
    }

    fn update_setpoint(&mut self, b: &Body) {
        let measured = [b.pos.x, b.pos.y, b.rpy[2]];
        let mut sp = self.setpoint.unwrap_or(measured);
        let v = self.v_cmd_world(b.rpy[2]);
        sp[0] += v.x * self.dt;
        sp[1] += v.y * self.dt;
        sp[2] += self.cmd[2] * self.dt;
        let (mp, my) = (self.cfg.max_position_error, self.cfg.max_yaw_error);
        sp[0] = measured[0] + (sp[0] - measured[0]).clamp(-mp, mp);
        sp[1] = measured[1] + (sp[1] - measured[1]).clamp(-mp, mp);
        let dyaw = (sp[2] - measured[2] + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        sp[2] = measured[2] + dyaw.clamp(-my, my);
        self.setpoint = Some(sp);
    }

    /// Commanded velocity in the world frame (heading from the current yaw).
    fn v_cmd_world(&self, yaw: f64) -> DVec3 {
        let (s, c) = yaw.sin_cos();
        DVec3::new(
            c * self.cmd[0] - s * self.cmd[1],
            s * self.cmd[0] + c * self.cmd[1],
            0.0,
        )
    }

    /// The hip's ground point (with the thigh's lateral offset) in the world, yaw-rotated,
    /// `t_ahead` seconds from now at the commanded velocity.
    fn hip_ground(&self, b: &Body, leg: usize, t_ahead: f64) -> DVec3 {
        let yaw = b.rpy[2] + self.cmd[2] * t_ahead;
        let (s, c) = yaw.sin_cos();
        let h = HIP_OFFSETS[leg];
        let (hx, hy) = (
            h[0] as f64,
            h[1] as f64 + side(leg) as f64 * self.lateral_offset(),
        );
        let p = b.pos + self.v_cmd_world(b.rpy[2]) * t_ahead;
        DVec3::new(p.x + c * hx - s * hy, p.y + s * hx + c * hy, FOOT_RADIUS as f64)
    }

    /// How far outside the hip the feet land for the current gait.
    fn lateral_offset(&self) -> f64 {
        self.cfg.foot_lateral_offset - self.cfg.pace_narrowing * pacing(self.clock.gait())
    }

    /// Where the foot of `leg` lands if it touches down `t_touchdown` seconds from now.
    fn placement(&self, b: &Body, leg: usize, t_touchdown: f64) -> DVec3 {
        foothold(&Placement {
            hip_ground: self.hip_ground(b, leg, t_touchdown),
            v: DVec3::new(b.vel.x, b.vel.y, 0.0),
            v_cmd: self.v_cmd_world(b.rpy[2]),
            yaw_rate_cmd: self.cmd[2],
            stance_s: self.clock.stance_duration(),
            height: self.cfg.height,
            k_feedback: self.cfg.raibert_k,
            max_offset: self.cfg.max_foothold_offset,
        })
    }

    /// Predicted stance flags `t` seconds from now.
    fn stance_plan(&self, t: f64) -> [bool; NUM_LEGS] {
        if self.walking() {
            return self.clock.stance_ahead(t);
        }
        // Standing now: the clock starts from g = 0 when walking begins.
        let start_in = self.cfg.stand_s - self.time;
        if t < start_in {
            [true; NUM_LEGS]
        } else {
            self.clock.stance_ahead(t - start_in)
        }
    }

    fn build_problem(&mut self, b: &Body, stance_now: &[bool; NUM_LEGS]) {
        let h = self.cfg.mpc.horizon;
        let dt = self.cfg.mpc.dt;
        let com = b.pos + b.r * DVec3::from(self.cfg.com_offset);
        let v_cmd = self.v_cmd_world(b.rpy[2]);
        let mut x0 = [0.0; 12];
        x0[..3].copy_from_slice(&b.rpy);
        x0[3..6].copy_from_slice(&com.to_array());
        x0[6..9].copy_from_slice(&b.omega_world.to_array());
        x0[9..12].copy_from_slice(&b.vel.to_array());
        self.problem.x0 = x0;
        let com_z = self.cfg.height + (b.r * DVec3::from(self.cfg.com_offset)).z;
        let sp = self.setpoint.unwrap_or([b.pos.x, b.pos.y, b.rpy[2]]);
        let com_sp = DVec3::new(sp[0], sp[1], 0.0) + b.r * DVec3::from(self.cfg.com_offset);
        let duty = self.clock.gait().duty;
        let t_st = self.clock.stance_duration();
        for k in 0..h {
            let t = (k + 1) as f64 * dt;
            let p = com_sp + v_cmd * t;
            self.problem.reference[k] = [
                0.0,
                0.0,
                sp[2] + self.cmd[2] * t,
                p.x,
                p.y,
                com_z,
                0.0,
                0.0,
                self.cmd[2],
                v_cmd.x,
                v_cmd.y,
                0.0,
            ];
        }
        // Contact plan and foot positions relative to the reference centre of mass.
        let phases_now = self.clock.leg_phases();
        for k in 0..h {
            let t = k as f64 * dt;
            let contact = self.stance_plan(t);
            self.problem.contact[k] = contact;
            let com_k = com + v_cmd * t;
            for leg in 0..NUM_LEGS {
                // The current stance lasts until lift-off; later stances land on planned footholds.
                let stance_left = match phases_now[leg] {
                    LegPhase::Stance(s) if stance_now[leg] => (1.0 - s) * t_st,
                    _ => 0.0,
                };
                let stance_left = if self.walking() {
                    stance_left
                } else {
                    f64::INFINITY
                };
                let foot = if stance_now[leg] && t < stance_left {
                    b.foot_world(leg)
                } else {
                    // Touchdown of the stance containing t (or the next one).
                    let ph = self.clock.phases_ahead(t)[leg];
                    let into = if contact[leg] { ph / duty * t_st } else { 0.0 };
                    self.placement(b, leg, (t - into).max(0.0))
                };
                let r = foot - com_k;
                self.problem.feet[k][leg] = r.to_array();
            }
        }
    }

    /// One control tick.
    pub fn step(&mut self, o: &Observation, c: &Command) -> Output {
        let stance = self.advance_clock(c);
        let b = Body::new(o);
        self.update_setpoint(&b);
        for (leg, &now) in stance.iter().enumerate() {
            if self.was_stance[leg] && !now {
                self.lift_off[leg] = b.foot_world(leg);
            }
        }
        let changed = stance != self.was_stance;
        self.was_stance = stance;

        let mut solved = false;
        if changed || self.ticks_since_solve >= self.cfg.mpc_every_ticks {
            self.build_problem(&b, &stance);
            self.mpc_solves += 1;
            match self.mpc.solve(&self.problem) {
                Ok(f) => {
                    self.forces = f;
                    solved = true;
                }
                Err(_) => {
                    self.mpc_failures += 1;
                    self.fallback_forces(&stance);
                }
            }
            self.ticks_since_solve = 0;
        }
        self.ticks_since_solve = self.ticks_since_solve.saturating_add(1);

        let tau = self.leg_torques(&b, o, &stance);
        self.time += self.dt;
        self.output(o, tau, stance, solved, self.forces)
    }

    /// One tick of the command filter and the gait clock only: what a learner that reads no
    /// label sees of the expert (the clock and gait of its frames), without the MPC. The
    /// clock and command advance exactly as in `step`; torques and forces are zero.
    pub fn step_clock(&mut self, o: &Observation, c: &Command) -> Output {
        let stance = self.advance_clock(c);
        self.was_stance = stance;
        self.time += self.dt;
        self.output(o, [0.0; NUM_JOINTS], stance, false, [[0.0; 3]; NUM_LEGS])
    }

    fn output(
        &self,
        o: &Observation,
        tau: [f64; NUM_JOINTS],
        stance: [bool; NUM_LEGS],
        mpc_solved: bool,
        forces: [[f64; 3]; NUM_LEGS],
    ) -> Output {
        Output {
            cmd: torque_command(o, &tau),
            tau,
            stance,
            foot_phase: self.clock.phases_ahead(0.0),
            clock_g: self.clock.g(),
            gait: *self.clock.gait(),
            cmd_filtered: self.cmd,
            mpc_solved,
            forces,
        }
    }

    /// The command filter and the gait clock of one tick; the legs' stance from the clock.
    fn advance_clock(&mut self, c: &Command) -> [bool; NUM_LEGS] {
        self.filter_command(c);
        if self.walking() {
            self.clock.set_target(c.gait);
            self.clock.advance(self.dt);
            self.clock.leg_phases().map(|p| p.is_stance())
        } else {
            self.clock.reset_to(c.gait);
            [true; NUM_LEGS]
        }
    }

    /// Weight shared over the stance feet when the QP fails.
    fn fallback_forces(&mut self, stance: &[bool; NUM_LEGS]) {
        let n = stance.iter().filter(|s| **s).count().max(1) as f64;
        let fz = self.cfg.mpc.mass * crate::mpc::GRAVITY / n;
        for (f, &s) in self.forces.iter_mut().zip(stance) {
            *f = if s { [0.0, 0.0, fz] } else { [0.0; 3] };
        }
    }

    fn leg_torques(&self, b: &Body, o: &Observation, stance: &[bool; NUM_LEGS]) -> [f64; NUM_JOINTS] {
        let mut tau = [0.0; NUM_JOINTS];
        let phases = self.clock.leg_phases();
        let t_sw = self.clock.swing_duration();
        for leg in 0..NUM_LEGS {
            let dq = DVec3::new(o.dq[3 * leg], o.dq[3 * leg + 1], o.dq[3 * leg + 2]);
            let j = b.jac[leg];
            let p = b.feet_body[leg];
            let v = j * dq;
            let f_foot = if stance[leg] {
                // The foot pushes on the ground with −f; damping resists sliding.
                let f_body = b.r.transpose() * DVec3::from(self.forces[leg]);
                let v_still = -(b.r.transpose() * b.vel + b.omega_body.cross(p));
                -f_body + (v_still - v) * self.cfg.kd_stance
            } else {
                let s = match phases[leg] {
                    LegPhase::Swing(s) => s,
                    LegPhase::Stance(_) => 0.0,
                };
                let target = self.placement(b, leg, (1.0 - s) * t_sw);
                let (pw, vw) = swing_point(self.lift_off[leg], target, self.cfg.swing_height, s, t_sw);
                let p_des = b.r.transpose() * (pw - b.pos);
                let v_des = b.r.transpose() * (vw - b.vel) - b.omega_body.cross(p_des);
                DVec3::from(self.cfg.kp_swing) * (p_des - p) + DVec3::from(self.cfg.kd_swing) * (v_des - v)
            };
            let mut t = j.transpose() * f_foot;
            if stance[leg] {
                t += dq * self.cfg.stance_damping_comp;
            }
            tau[3 * leg] = t.x;
            tau[3 * leg + 1] = t.y;
            tau[3 * leg + 2] = t.z;
        }
        tau
    }
}

/// 1 for a pace (the legs of each side in phase, the sides in antiphase), 0 for trot, bound
/// and pronk, smooth in between.
pub fn pacing(g: &Gait) -> f64 {
    use std::f64::consts::TAU;
    let o = g.leg_offsets();
    let same_side = 0.5 * (1.0 + (TAU * (o[0] - o[2])).cos()) * 0.5 * (1.0 + (TAU * (o[1] - o[3])).cos());
    let sides_apart = 0.5 * (1.0 - (TAU * (o[0] - o[1])).cos());
    same_side * sides_apart
}

/// A pure torque command: servo mode, zero gains, the torque clamped at the motor limits, and
/// the current position as the (unused) target so that every field is in range.
pub fn torque_command(o: &Observation, tau: &[f64; NUM_JOINTS]) -> LowCmd {
    let mut cmd = LowCmd::empty(0);
    for j in 0..NUM_JOINTS {
        let lim = TORQUE_LIMIT[j] as f64;
        cmd.mode[j] = motor_mode::SERVO;
        // Unused with zero gains, but on the wire: a non-finite measurement must not reach it.
        let q = if o.q[j].is_finite() {
            o.q[j] as f32
        } else {
            0.5 * (JOINT_MIN[j] + JOINT_MAX[j])
        };
        cmd.q_des[j] = q.clamp(JOINT_MIN[j], JOINT_MAX[j]);
        cmd.dq_des[j] = 0.0;
        cmd.kp[j] = 0.0;
        cmd.kd[j] = 0.0;
        cmd.tau_ff[j] = if tau[j].is_finite() {
            tau[j].clamp(-lim, lim) as f32
        } else {
            0.0
        };
    }
    cmd
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Validate;

    fn standing_obs() -> Observation {
        let mut q = [0.0; NUM_JOINTS];
        for leg in 0..NUM_LEGS {
            q[3 * leg + 1] = 0.9;
            q[3 * leg + 2] = -1.8;
        }
        Observation {
            q,
            quat: [1.0, 0.0, 0.0, 0.0],
            base_pos: [0.0, 0.0, ExpertConfig::default().height],
            ..Observation::default()
        }
    }

    #[test]
    fn standing_still_holds_the_weight_with_small_torques_on_the_wire() {
        let mut e = Expert::new(ExpertConfig::default(), 1.0 / 330.0, Gait::trot()).unwrap();
        let out = e.step(&standing_obs(), &Command::stand(Gait::trot()));
        assert!(out.mpc_solved && out.stance == [true; 4]);
        let fz: f64 = out.forces.iter().map(|f| f[2]).sum();
        assert!((fz - 12.74 * 9.81).abs() < 15.0, "{fz}");
        // The command passes the wire's own validation: servo mode, targets and torques in range.
        let cmd = out.cmd;
        assert!(cmd
            .tau_ff
            .iter()
            .zip(TORQUE_LIMIT)
            .all(|(t, l)| t.is_finite() && t.abs() <= l));
        assert_eq!(cmd.validate(), Ok(()));
    }

    #[test]
    fn garbage_in_gives_a_safe_command_not_a_panic() {
        let mut e = Expert::new(ExpertConfig::default(), 1.0 / 330.0, Gait::pace()).unwrap();
        let mut o = standing_obs();
        for _ in 0..400 {
            e.step(&o, &Command::stand(Gait::pace()));
        }
        o.q[4] = f64::NAN;
        o.quat = [0.0; 4];
        o.base_vel_world = [f64::INFINITY, 0.0, 0.0];
        let c = Command {
            vx: f64::NAN,
            ..Command::stand(Gait::pace())
        };
        for _ in 0..20 {
            let out = e.step(&o, &c);
            assert!(out.cmd.tau_ff.iter().all(|t| t.is_finite()));
            assert!(out.cmd_filtered.iter().all(|v| v.is_finite()));
            assert_eq!(out.cmd.validate(), Ok(()));
        }
    }
}
