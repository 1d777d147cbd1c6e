//! One simulated Go1 (like mjData: preallocated and reused). Stepping and filling messages do
//! not allocate.

use std::sync::Arc;

use gaitd_schema::{LowCmd, LowState, SimTruth, NUM_JOINTS, NUM_LEGS};
use mujoco_rs::mujoco_c;
use mujoco_rs::prelude::*;
use rand_xoshiro::rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use crate::energy::EnergyMeter;
use crate::model::{quat_to_mat, Go1Model};
use crate::motor::{MotorCommand, Motors};

/// Joint angles (hip, thigh, calf) of the standing start, rad.
pub const STANDING_POSE: [f64; 3] = [0.0, 0.9, -1.8];
const STANDING_JOINTS: [f64; NUM_JOINTS] = {
    let mut q = [0.0; NUM_JOINTS];
    let mut j = 0;
    while j < NUM_JOINTS {
        q[j] = STANDING_POSE[j % 3];
        j += 1;
    }
    q
};
/// Joint angles of the lying start, Unitree order: legs folded (calves near their limit) and
/// splayed outward so that the trunk, not the knees, rests on the ground.
pub const LYING_POSE: [f64; NUM_JOINTS] = [
    -0.45, 1.25, -2.75, 0.45, 1.25, -2.75, -0.45, 1.25, -2.75, 0.45, 1.25, -2.75,
];
/// Half-width of the uniform, seeded perturbation of every initial joint angle, rad.
pub const INITIAL_JOINT_NOISE: f64 = 0.03;
/// Simulated time the lying start settles, motors damped, before time restarts at 0, s.
pub const LYING_SETTLE_S: f64 = 1.0;
/// `fallen` only counts once the trunk origin has been above this height since reset, m.
pub const FALL_ARM_HEIGHT: f64 = 0.2;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialPose {
    /// Trunk resting on the ground, legs folded, at rest.
    #[default]
    Lying,
    /// [`STANDING_POSE`] with the feet just touching the ground, zero velocity.
    Standing,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvConfig {
    /// Command latency, s (rounded to whole physics substeps).
    pub latency_s: f64,
    pub initial_pose: InitialPose,
    /// Seeds the initial joint perturbation.
    pub seed: u64,
    /// Reported as every motor's temperature (there is no thermal model), °C.
    pub ambient_temperature_c: f64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            latency_s: 0.0,
            initial_pose: InitialPose::Lying,
            seed: 0,
            ambient_temperature_c: 25.0,
        }
    }
}

/// A simulated Go1. `Send`: run many on threads, each with its own `Go1Env`.
pub struct Go1Env {
    model: Arc<Go1Model>,
    data: MjData<Arc<MjModel>>,
    cfg: EnvConfig,
    motors: Motors,
    energy: EnergyMeter,
    /// Substeps since reset (time = substep · physics_dt).
    substep: u64,
    push_force: [f64; 3],
    push_substeps_left: u64,
    armed: bool,
    fallen: bool,
    tick_start_energy: f64,
    tick_power_w: f64,
}

impl Go1Env {
    /// Creates the environment and resets it.
    pub fn new(model: Arc<Go1Model>, cfg: EnvConfig) -> Self {
        let data = MjData::new(model.mj_arc().clone());
        let motors = Motors::new(Motors::delay_for(cfg.latency_s, model.physics_dt()))
            .with_strength(model.params().motor_strength);
        let mut env = Go1Env {
            model,
            data,
            cfg,
            motors,
            energy: EnergyMeter::new(),
            substep: 0,
            push_force: [0.0; 3],
            push_substeps_left: 0,
            armed: false,
            fallen: false,
            tick_start_energy: 0.0,
            tick_power_w: 0.0,
        };
        env.reset();
        env
    }

    /// Back to the configured initial pose with the configured seed (the same state every time).
    pub fn reset(&mut self) {
        self.reset_with_seed(self.cfg.seed);
    }

    /// Back to the initial pose, perturbed by `seed`.
    pub fn reset_with_seed(&mut self, seed: u64) {
        let m = self.model.clone();
        // SAFETY: `self.data` was made from this very model (`MjData::new(model.mj_arc())`), so
        // its buffers match the model's sizes; both pointers are live for the call, and
        // mj_resetData writes only into the data (it is exclusively borrowed here).
        unsafe { mujoco_c::mj_resetData(m.mj().ffi(), self.data.ffi_mut()) };
        self.clear_episode();

        let pose = match self.cfg.initial_pose {
            InitialPose::Lying => LYING_POSE,
            InitialPose::Standing => STANDING_JOINTS,
        };
        let ranges = m.joint_ranges();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let fq = m.free_qpos_addr();
        {
            let qpos = self.data.qpos_mut();
            for j in 0..NUM_JOINTS {
                let u = gaitd_rt::sample::unit_f64(rng.next_u64());
                let q = pose[j] + INITIAL_JOINT_NOISE * (2.0 * u - 1.0);
                let [lo, hi] = ranges[j];
                qpos[m.joint_qpos_addr()[j]] = q.clamp(lo + 0.01, hi - 0.01);
            }
            qpos[fq..fq + 7].copy_from_slice(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        }
        self.data.qvel_mut().fill(0.0);

        // Place the robot on the ground: the feet just touching (standing) or the lowest
        // part of the robot a few millimetres up (lying, before it settles).
        self.data.kinematics();
        let feet_only = self.cfg.initial_pose == InitialPose::Standing;
        let lowest = lowest_point(&m, &self.data, feet_only);
        let clearance = if feet_only { 0.0 } else { 0.005 };
        self.data.qpos_mut()[fq + 2] = clearance - lowest;

        if self.cfg.initial_pose == InitialPose::Lying {
            let n = (LYING_SETTLE_S / m.physics_dt()).round() as u64;
            for _ in 0..n {
                self.step_substep();
            }
            self.clear_episode();
            // SAFETY: a plain scalar field of our exclusively borrowed mjData; no size, pointer
            // or derived value depends on the clock.
            unsafe { self.data.ffi_mut().time = 0.0 };
        }
        self.data.forward();
        self.armed = self.trunk_height() > FALL_ARM_HEIGHT;
    }

    fn clear_episode(&mut self) {
        self.motors.reset();
        self.energy.reset();
        self.substep = 0;
        self.push_force = [0.0; 3];
        self.push_substeps_left = 0;
        self.armed = false;
        self.fallen = false;
        self.tick_start_energy = 0.0;
        self.tick_power_w = 0.0;
        self.data.qfrc_applied_mut().fill(0.0);
        for x in self.data.xfrc_applied_mut() {
            *x = [0.0; 6];
        }
    }

    /// Queues a motor command (Unitree order and semantics); it takes effect after the
    /// configured latency.
    pub fn set_command(&mut self, cmd: &LowCmd) {
        self.set_motor_command(&MotorCommand::from_low_cmd(cmd));
    }

    pub fn set_motor_command(&mut self, cmd: &MotorCommand) {
        self.motors.push(self.substep, *cmd);
    }

    /// Damps every joint with `kd` from the next substep on, dropping commands in flight.
    pub fn set_damping(&mut self, kd: f64) {
        self.motors.set_damping(kd);
    }

    /// One physics step: motor torques from the current joint state, push, integrate.
    pub fn step_substep(&mut self) {
        let m = &*self.model;
        let (qa, da) = (m.joint_qpos_addr(), m.joint_dof_addr());
        let mut q = [0.0; NUM_JOINTS];
        let mut dq = [0.0; NUM_JOINTS];
        {
            let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
            for j in 0..NUM_JOINTS {
                q[j] = qpos[qa[j]];
                dq[j] = qvel[da[j]];
            }
        }
        let tau = *self.motors.update(self.substep, &q, &dq);
        {
            let f = self.data.qfrc_applied_mut();
            for j in 0..NUM_JOINTS {
                f[da[j]] = tau[j];
            }
        }
        let trunk = m.trunk_body();
        let push = if self.push_substeps_left > 0 {
            self.push_substeps_left -= 1;
            self.push_force
        } else {
            [0.0; 3]
        };
        self.data.xfrc_applied_mut()[trunk] = [push[0], push[1], push[2], 0.0, 0.0, 0.0];

        let forward = self.forward_speed();
        let dt = m.physics_dt();
        self.energy.add(&tau, &dq, forward, dt);
        self.data.step();
        self.substep += 1;
        if self.push_substeps_left == 0 && push != [0.0; 3] {
            self.data.xfrc_applied_mut()[trunk] = [0.0; 6];
        }

        let substeps = m.params().substeps as u64;
        if self.substep.is_multiple_of(substeps) {
            self.tick_power_w = (self.energy.energy_j() - self.tick_start_energy) / m.params().control_dt;
            self.tick_start_energy = self.energy.energy_j();
        }
        self.update_fallen();
    }

    /// One control tick: `substeps()` physics steps.
    pub fn step_tick(&mut self) {
        for _ in 0..self.model.params().substeps {
            self.step_substep();
        }
    }

    fn update_fallen(&mut self) {
        if !self.armed {
            self.armed = self.trunk_height() > FALL_ARM_HEIGHT;
        }
        if !self.armed || self.fallen {
            return;
        }
        let floor = self.model.floor_geom() as i32;
        for c in self.data.contact() {
            if c.exclude != 0 {
                continue;
            }
            let other = if c.geom[0] == floor {
                c.geom[1]
            } else if c.geom[1] == floor {
                c.geom[0]
            } else {
                continue;
            };
            if other >= 0 && self.model.is_fall_geom(other as usize) {
                self.fallen = true;
                return;
            }
        }
    }

    /// Applies `force_world` (N) at the trunk's centre of mass for the next `duration_s`
    /// (rounded to whole substeps, at least one); replaces a push still in progress.
    pub fn apply_push(&mut self, force_world: [f64; 3], duration_s: f64) {
        if duration_s.is_nan() || duration_s <= 0.0 || force_world.iter().any(|f| !f.is_finite()) {
            return;
        }
        self.push_force = force_world;
        self.push_substeps_left = ((duration_s / self.physics_dt()).round() as u64).max(1);
    }

    /// The push force the next substep applies (world frame, N; zero when none is left).
    pub fn push_force(&self) -> [f64; 3] {
        if self.push_substeps_left > 0 {
            self.push_force
        } else {
            [0.0; 3]
        }
    }

    pub fn substeps(&self) -> u32 {
        self.model.params().substeps
    }
    pub fn physics_dt(&self) -> f64 {
        self.model.physics_dt()
    }
    pub fn control_dt(&self) -> f64 {
        self.model.params().control_dt
    }
    /// Simulation time since reset, s.
    pub fn time(&self) -> f64 {
        self.data.ffi().time
    }
    /// Physics substeps since reset.
    pub fn substep_count(&self) -> u64 {
        self.substep
    }
    pub fn energy(&self) -> &EnergyMeter {
        &self.energy
    }
    /// For [`EnergyMeter::start_window`].
    pub fn energy_mut(&mut self) -> &mut EnergyMeter {
        &mut self.energy
    }
    /// Mean mechanical power over the last completed control tick, W.
    pub fn tick_power_w(&self) -> f64 {
        self.tick_power_w
    }
    pub fn fallen(&self) -> bool {
        self.fallen
    }
    pub fn model(&self) -> &Arc<Go1Model> {
        &self.model
    }
    /// The MuJoCo data, for inspection (viewers, tests).
    pub fn mj_data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }
    pub fn motors(&self) -> &Motors {
        &self.motors
    }
    /// Height of the trunk origin above the world origin, m.
    pub fn trunk_height(&self) -> f64 {
        self.data.qpos()[self.model.free_qpos_addr() + 2]
    }
    /// Joint positions, Unitree order, rad.
    pub fn joint_q(&self) -> [f64; NUM_JOINTS] {
        let qpos = self.data.qpos();
        self.model.joint_qpos_addr().map(|a| qpos[a])
    }
    /// Joint speeds, Unitree order, rad/s.
    pub fn joint_dq(&self) -> [f64; NUM_JOINTS] {
        let qvel = self.data.qvel();
        self.model.joint_dof_addr().map(|a| qvel[a])
    }

    fn base_quat(&self) -> [f64; 4] {
        let a = self.model.free_qpos_addr() + 3;
        let q = self.data.qpos();
        [q[a], q[a + 1], q[a + 2], q[a + 3]]
    }

    /// World linear velocity projected on the trunk's horizontal heading, m/s.
    fn forward_speed(&self) -> f64 {
        let r = quat_to_mat(&self.base_quat());
        let (hx, hy) = (r[0], r[3]);
        let n = (hx * hx + hy * hy).sqrt();
        if n < 1e-9 {
            return 0.0;
        }
        let d = self.model.free_dof_addr();
        let v = self.data.qvel();
        (v[d] * hx + v[d + 1] * hy) / n
    }

    /// Normal force on each foot (N) and whether it touches the ground.
    fn foot_contacts(&self) -> ([f64; NUM_LEGS], [bool; NUM_LEGS]) {
        let feet = self.model.foot_geoms();
        let floor = self.model.floor_geom() as i32;
        let mut force = [0.0; NUM_LEGS];
        let mut touch = [false; NUM_LEGS];
        for (i, c) in self.data.contact().iter().enumerate() {
            if c.exclude != 0 {
                continue;
            }
            let Some(leg) =
                (0..NUM_LEGS).find(|&l| c.geom[0] == feet[l] as i32 || c.geom[1] == feet[l] as i32)
            else {
                continue;
            };
            let mut f = [0.0; 6];
            if c.efc_address >= 0 {
                // SAFETY: model and data are live and belong together (see `reset_with_seed`);
                // `i` indexes `self.data.contact()`, so it is below ncon; `f` is the 6-element
                // array the signature names, the only memory mj_contactForce writes.
                unsafe {
                    mujoco_c::mj_contactForce(self.model.mj().ffi(), self.data.ffi(), i as i32, &mut f)
                };
            }
            force[leg] += f[0].max(0.0);
            if (c.geom[0] == floor || c.geom[1] == floor) && (c.dist <= 0.0 || f[0] > 0.0) {
                touch[leg] = true;
            }
        }
        (force, touch)
    }

    /// Everything a real Go1 reports, except `header`.
    pub fn fill_state(&self, s: &mut LowState) {
        let m = &*self.model;
        let (qpos, qvel, qacc) = (self.data.qpos(), self.data.qvel(), self.data.qacc());
        s.tick_time_s = self.time();
        let tau = self.motors.tau();
        for j in 0..NUM_JOINTS {
            let (a, d) = (m.joint_qpos_addr()[j], m.joint_dof_addr()[j]);
            s.q[j] = qpos[a] as f32;
            s.dq[j] = qvel[d] as f32;
            s.ddq[j] = qacc[d] as f32;
            s.tau_est[j] = tau[j] as f32;
            s.temperature_c[j] = self.cfg.ambient_temperature_c as f32;
        }
        let quat = self.base_quat();
        s.imu_quat = quat.map(|x| x as f32);
        let d = m.free_dof_addr();
        // Free-joint angular velocity is already in the body frame.
        s.imu_gyro = [qvel[d + 3] as f32, qvel[d + 4] as f32, qvel[d + 5] as f32];
        // Specific force at the trunk origin: Rᵀ·(a − g), with a the origin's world
        // acceleration (the free joint's linear qacc).
        let g = m.mj().ffi().opt.gravity;
        let a = [qacc[d] - g[0], qacc[d + 1] - g[1], qacc[d + 2] - g[2]];
        let b = rotate_to_body(&quat_to_mat(&quat), &a);
        s.imu_accel = b.map(|x| x as f32);
        let (force, _) = self.foot_contacts();
        s.foot_force = force.map(|x| x as f32);
    }

    /// Ground truth for evaluation, except `header`.
    pub fn fill_truth(&self, t: &mut SimTruth) {
        let m = &*self.model;
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let (p, d) = (m.free_qpos_addr(), m.free_dof_addr());
        t.sim_time_s = self.time();
        t.base_pos = [qpos[p], qpos[p + 1], qpos[p + 2]];
        t.base_quat = self.base_quat();
        let v = [qvel[d], qvel[d + 1], qvel[d + 2]];
        t.base_lin_vel_world = v;
        t.base_lin_vel_body = rotate_to_body(&quat_to_mat(&t.base_quat), &v);
        t.base_ang_vel_body = [qvel[d + 3], qvel[d + 4], qvel[d + 5]];
        t.energy_j = self.energy.energy_j();
        t.power_w = self.tick_power_w;
        let (_, touch) = self.foot_contacts();
        t.contact = touch.map(u8::from);
        t.fallen = self.fallen as u32;
    }
}

impl Go1Model {
    /// Height of the trunk origin above the floor with the trunk level, joints at `q`
    /// (Unitree order) and the lowest foot touching the floor. Allocates: not for the loop.
    pub fn trunk_height_on_feet(&self, q: &[f64; NUM_JOINTS]) -> f64 {
        let mut data = MjData::new(self.mj_arc().clone());
        {
            let qpos = data.qpos_mut();
            for j in 0..NUM_JOINTS {
                qpos[self.joint_qpos_addr()[j]] = q[j];
            }
            let f = self.free_qpos_addr();
            qpos[f..f + 7].copy_from_slice(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        }
        data.kinematics();
        -lowest_point(self, &data, true)
    }
}

/// Lowest world z over the robot's floor-colliding geoms (or only its feet), from the
/// current kinematics of `data`.
fn lowest_point(model: &Go1Model, data: &MjData<Arc<MjModel>>, feet_only: bool) -> f64 {
    let m = model.mj();
    let floor = model.floor_geom();
    let (fct, fca) = (m.geom_contype()[floor], m.geom_conaffinity()[floor]);
    let mut lowest = f64::INFINITY;
    for g in 0..m.ffi().ngeom as usize {
        let robot = model.is_robot_geom(g);
        let collides = (m.geom_contype()[g] & fca) != 0 || (fct & m.geom_conaffinity()[g]) != 0;
        if !robot || !collides || (feet_only && !model.foot_geoms().contains(&g)) {
            continue;
        }
        let z = data.geom_xpos()[g][2];
        let r = &data.geom_xmat()[g];
        let s = m.geom_size()[g];
        // World z components of the geom's local axes.
        let (ax, ay, az) = (r[6], r[7], r[8]);
        let extent = match m.geom_type()[g] {
            MjtGeomBase::mjGEOM_SPHERE => s[0],
            MjtGeomBase::mjGEOM_CAPSULE => s[0] + s[1] * az.abs(),
            MjtGeomBase::mjGEOM_CYLINDER => s[0] * (1.0 - az * az).max(0.0).sqrt() + s[1] * az.abs(),
            MjtGeomBase::mjGEOM_BOX => s[0] * ax.abs() + s[1] * ay.abs() + s[2] * az.abs(),
            MjtGeomBase::mjGEOM_ELLIPSOID => {
                ((s[0] * ax).powi(2) + (s[1] * ay).powi(2) + (s[2] * az).powi(2)).sqrt()
            }
            _ => m.geom_rbound()[g],
        };
        lowest = lowest.min(z - extent);
    }
    if lowest.is_finite() {
        lowest
    } else {
        0.0
    }
}

/// Rᵀ·v for a row-major rotation matrix R (body to world).
fn rotate_to_body(r: &[f64; 9], v: &[f64; 3]) -> [f64; 3] {
    [
        r[0] * v[0] + r[3] * v[1] + r[6] * v[2],
        r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
        r[2] * v[0] + r[5] * v[1] + r[8] * v[2],
    ]
}

// Compile-time check: an env can move to another thread.
const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<Go1Env>();
};

impl std::fmt::Debug for Go1Env {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Go1Env")
            .field("time", &self.time())
            .field("substep", &self.substep)
            .field("cfg", &self.cfg)
            .field("fallen", &self.fallen)
            .finish_non_exhaustive()
    }
}
