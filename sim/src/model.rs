//! The immutable Go1 model: a compiled MuJoCo model plus the indices the simulator needs,
//! resolved once by the standard Go1 names so any Go1 MJCF that uses them can be loaded.

use std::path::Path;
use std::sync::Arc;

use gaitd_schema::{NUM_JOINTS, NUM_LEGS};
use mujoco_rs::mujoco_c;
use mujoco_rs::prelude::*;

/// The project's own Go1 MJCF (see `models/go1.xml`), embedded so the binary needs no path.
pub const BUILTIN_MJCF: &str = include_str!("../models/go1.xml");

/// Joint names in Unitree order (FR, FL, RR, RL × hip, thigh, calf).
pub const JOINT_NAMES: [&str; NUM_JOINTS] = [
    "FR_hip_joint",
    "FR_thigh_joint",
    "FR_calf_joint",
    "FL_hip_joint",
    "FL_thigh_joint",
    "FL_calf_joint",
    "RR_hip_joint",
    "RR_thigh_joint",
    "RR_calf_joint",
    "RL_hip_joint",
    "RL_thigh_joint",
    "RL_calf_joint",
];

/// Foot geom names in Unitree leg order.
pub const FOOT_NAMES: [&str; NUM_LEGS] = ["FR", "FL", "RR", "RL"];

/// Name of the ground geom; without it the first plane on the world body is used.
pub const FLOOR_NAME: &str = "floor";

/// Joint constants of the built-in MJCF (`models/go1.xml`, its default class): what a
/// controller can know as nominal. A test checks them against the compiled model.
pub const BUILTIN_JOINT_DAMPING: f64 = 1.0;
pub const BUILTIN_JOINT_FRICTIONLOSS: f64 = 0.2;
pub const BUILTIN_JOINT_ARMATURE: f64 = 0.01;

/// Accepted ranges of the robot parameters (beyond them a value is a mistake, not an
/// experiment): joint damping N·m·s/rad, friction loss N·m, armature kg·m², and the scales.
pub const JOINT_DAMPING_RANGE: (f64, f64) = (0.0, 10.0);
pub const JOINT_FRICTIONLOSS_RANGE: (f64, f64) = (0.0, 5.0);
pub const JOINT_ARMATURE_RANGE: (f64, f64) = (0.0, 1.0);
pub const MASS_SCALE_RANGE: (f64, f64) = (0.5, 2.0);
pub const MOTOR_STRENGTH_RANGE: (f64, f64) = (0.5, 1.5);

/// Physics settings applied to a model at load time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsParams {
    /// Control period, s.
    pub control_dt: f64,
    /// Physics steps per control tick; the MuJoCo timestep is `control_dt / substeps`.
    pub substeps: u32,
    /// Sliding friction of every contact with the floor.
    pub ground_friction: f64,
    /// Extra mass at the trunk origin, kg.
    pub payload_kg: f64,
    /// Viscous damping of the 12 leg joints, N·m·s/rad; None keeps the MJCF's (built-in: 1).
    pub joint_damping: Option<f64>,
    /// Dry friction (MuJoCo frictionloss) of the 12 leg joints, N·m; None keeps the MJCF's
    /// (built-in: 0.2).
    pub joint_frictionloss: Option<f64>,
    /// Rotor armature (reflected inertia) of the 12 leg joints, kg·m²; None keeps the MJCF's
    /// (built-in: 0.01).
    pub joint_armature: Option<f64>,
    /// Multiplies the mass and inertia of every robot body (uniform density change; the
    /// payload is added after, unscaled).
    pub mass_scale: f64,
    /// Multiplies the motor torque, the torque limit included (see `motor`).
    pub motor_strength: f64,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        PhysicsParams {
            control_dt: 1.0 / 330.0,
            substeps: 4,
            ground_friction: 0.8,
            payload_kg: 0.0,
            joint_damping: None,
            joint_frictionloss: None,
            joint_armature: None,
            mass_scale: 1.0,
            motor_strength: 1.0,
        }
    }
}

impl PhysicsParams {
    pub fn physics_dt(&self) -> f64 {
        self.control_dt / self.substeps as f64
    }

    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |field: &'static str, message: String| Err(ModelError::Param { field, message });
        if !(self.control_dt.is_finite() && self.control_dt > 0.0 && self.control_dt <= 0.1) {
            return bad("control_dt", format!("{} must be in (0, 0.1] s", self.control_dt));
        }
        if !(1..=1000).contains(&self.substeps) {
            return bad("substeps", format!("{} must be in 1..=1000", self.substeps));
        }
        if !(self.ground_friction.is_finite() && self.ground_friction > 0.0) {
            return bad(
                "ground_friction",
                format!("{} must be finite and > 0", self.ground_friction),
            );
        }
        if !(self.payload_kg.is_finite() && self.payload_kg >= 0.0) {
            return bad(
                "payload_kg",
                format!("{} must be finite and >= 0", self.payload_kg),
            );
        }
        let in_range = |field: &'static str, x: f64, (lo, hi): (f64, f64)| {
            if x.is_finite() && (lo..=hi).contains(&x) {
                Ok(())
            } else {
                bad(field, format!("{x} must be in [{lo}, {hi}]"))
            }
        };
        let optional = [
            ("joint_damping", self.joint_damping, JOINT_DAMPING_RANGE),
            (
                "joint_frictionloss",
                self.joint_frictionloss,
                JOINT_FRICTIONLOSS_RANGE,
            ),
            ("joint_armature", self.joint_armature, JOINT_ARMATURE_RANGE),
        ];
        for (field, x, range) in optional {
            if let Some(x) = x {
                in_range(field, x, range)?;
            }
        }
        in_range("mass_scale", self.mass_scale, MASS_SCALE_RANGE)?;
        in_range("motor_strength", self.motor_strength, MOTOR_STRENGTH_RANGE)?;
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// MuJoCo's own parse or compile error text.
    #[error("MuJoCo could not load the model: {0}")]
    Load(String),
    #[error("the model lacks {}", .0.join(", "))]
    Missing(Vec<String>),
    #[error("invalid Go1 model: {0}")]
    Invalid(String),
    #[error("invalid physics parameter {field}: {message}")]
    Param { field: &'static str, message: String },
}

/// A compiled Go1 model with resolved indices. Immutable and `Send + Sync`: share it between
/// environments through an `Arc`.
#[derive(Debug)]
pub struct Go1Model {
    mj: Arc<MjModel>,
    params: PhysicsParams,
    joint_qpos: [usize; NUM_JOINTS],
    joint_dof: [usize; NUM_JOINTS],
    joint_range: [[f64; 2]; NUM_JOINTS],
    free_qpos: usize,
    free_dof: usize,
    trunk_body: usize,
    foot_geoms: [usize; NUM_LEGS],
    floor_geom: usize,
    /// Per geom: is it part of the robot (under the trunk)?
    robot_geom: Vec<bool>,
    /// Per geom: does its contact with the floor mean a fall?
    fall_geom: Vec<bool>,
    total_mass: f64,
}

impl Go1Model {
    /// The embedded model (`models/go1.xml`).
    pub fn builtin(params: &PhysicsParams) -> Result<Self, ModelError> {
        Self::from_xml_str(BUILTIN_MJCF, params)
    }

    /// Any Go1 MJCF that uses the standard names; assets are resolved relative to the file.
    pub fn from_file(path: impl AsRef<Path>, params: &PhysicsParams) -> Result<Self, ModelError> {
        params.validate()?;
        let mj = MjModel::from_xml(path.as_ref()).map_err(load_error)?;
        Self::from_mj(mj, params)
    }

    /// An MJCF document given as a string (no external assets).
    pub fn from_xml_str(xml: &str, params: &PhysicsParams) -> Result<Self, ModelError> {
        params.validate()?;
        let mj = MjModel::from_xml_string(xml).map_err(load_error)?;
        Self::from_mj(mj, params)
    }

    fn from_mj(mut mj: MjModel, params: &PhysicsParams) -> Result<Self, ModelError> {
        let mut missing = Vec::new();
        let mut joint_ids = [0usize; NUM_JOINTS];
        for (i, name) in JOINT_NAMES.iter().enumerate() {
            match mj.name_to_id(MjtObjBase::mjOBJ_JOINT, name) {
                Some(id) => joint_ids[i] = id,
                None => missing.push(format!("joint `{name}`")),
            }
        }
        let mut foot_geoms = [0usize; NUM_LEGS];
        for (i, name) in FOOT_NAMES.iter().enumerate() {
            match mj.name_to_id(MjtObjBase::mjOBJ_GEOM, name) {
                Some(id) => foot_geoms[i] = id,
                None => missing.push(format!("foot geom `{name}`")),
            }
        }
        let floor_geom = mj.name_to_id(MjtObjBase::mjOBJ_GEOM, FLOOR_NAME).or_else(|| {
            (0..mj.ffi().ngeom as usize)
                .find(|&g| mj.geom_bodyid()[g] == 0 && mj.geom_type()[g] == MjtGeomBase::mjGEOM_PLANE)
        });
        if floor_geom.is_none() {
            missing.push(format!(
                "a floor (a geom named `{FLOOR_NAME}` or a plane on the world body)"
            ));
        }
        if !missing.is_empty() {
            return Err(ModelError::Missing(missing));
        }
        let floor_geom = floor_geom.unwrap_or(0);

        let mut joint_qpos = [0usize; NUM_JOINTS];
        let mut joint_dof = [0usize; NUM_JOINTS];
        let mut joint_range = [[f64::NEG_INFINITY, f64::INFINITY]; NUM_JOINTS];
        for (i, &j) in joint_ids.iter().enumerate() {
            if mj.jnt_type()[j] != MjtJoint::mjJNT_HINGE {
                return Err(ModelError::Invalid(format!(
                    "joint `{}` is not a hinge",
                    JOINT_NAMES[i]
                )));
            }
            joint_qpos[i] = mj.jnt_qposadr()[j] as usize;
            joint_dof[i] = mj.jnt_dofadr()[j] as usize;
            if mj.jnt_limited()[j] {
                joint_range[i] = mj.jnt_range()[j];
            }
        }

        // The root body is the world child above the legs; it must carry a free joint.
        let parent = mj.body_parentid();
        let mut trunk_body = mj.jnt_bodyid()[joint_ids[0]] as usize;
        while trunk_body != 0 && parent[trunk_body] != 0 {
            trunk_body = parent[trunk_body] as usize;
        }
        let free_joint = (mj.body_jntnum()[trunk_body] > 0)
            .then(|| mj.body_jntadr()[trunk_body] as usize)
            .filter(|&j| mj.jnt_type()[j] == MjtJoint::mjJNT_FREE)
            .ok_or_else(|| ModelError::Invalid("the root body of the legs has no free joint".to_string()))?;
        let free_qpos = mj.jnt_qposadr()[free_joint] as usize;
        let free_dof = mj.jnt_dofadr()[free_joint] as usize;
        for (i, &j) in joint_ids.iter().enumerate() {
            if root_of(parent, mj.jnt_bodyid()[j] as usize) != trunk_body {
                return Err(ModelError::Invalid(format!(
                    "joint `{}` is not under the root body",
                    JOINT_NAMES[i]
                )));
            }
        }
        for (i, &g) in foot_geoms.iter().enumerate() {
            if root_of(parent, mj.geom_bodyid()[g] as usize) != trunk_body {
                return Err(ModelError::Invalid(format!(
                    "foot geom `{}` is not on the robot",
                    FOOT_NAMES[i]
                )));
            }
        }

        // A floor contact means a fall for every robot geom outside the calf subtrees (the
        // calves carry the feet and may brush the ground in a deep crouch).
        let calf_bodies: Vec<usize> = (0..NUM_LEGS)
            .map(|l| mj.jnt_bodyid()[joint_ids[3 * l + 2]] as usize)
            .collect();
        let ngeom = mj.ffi().ngeom as usize;
        let robot_geom: Vec<bool> = (0..ngeom)
            .map(|g| {
                let b = mj.geom_bodyid()[g] as usize;
                b != 0 && root_of(parent, b) == trunk_body
            })
            .collect();
        let fall_geom: Vec<bool> = (0..ngeom)
            .map(|g| {
                let b = mj.geom_bodyid()[g] as usize;
                if !robot_geom[g] || foot_geoms.contains(&g) {
                    return false;
                }
                let mut a = b;
                while a != 0 {
                    if calf_bodies.contains(&a) {
                        return false;
                    }
                    a = parent[a] as usize;
                }
                true
            })
            .collect();

        // SAFETY: `ffi_mut` asks that MuJoCo's invariants survive the writes: only two scalar
        // options are written (the timestep, a positive finite value validated with the
        // params, and one more disable flag), neither a size nor an address, and MuJoCo reads
        // both afresh at every step. `mj` is exclusively borrowed, so nothing reads meanwhile.
        unsafe {
            let m = mj.ffi_mut();
            m.opt.timestep = params.physics_dt();
            // The simulator applies torques through qfrc_applied; actuators in a loaded file
            // must not add forces of their own.
            m.opt.disableflags |= mujoco_c::mjtDisableBit::mjDSBL_ACTUATION as i32;
        }
        // The floor's friction governs every floor contact: give it the highest priority.
        let max_priority = mj.geom_priority().iter().copied().max().unwrap_or(0);
        mj.geom_priority_mut()[floor_geom] = max_priority + 1;
        mj.geom_friction_mut()[floor_geom][0] = params.ground_friction;
        // Only values that differ are written, and constants are only recomputed then, so
        // the defaults leave the compiled model untouched.
        let mut changed = false;
        let mut set_dofs = |values: &mut [f64], x: Option<f64>| {
            if let Some(x) = x {
                for &d in &joint_dof {
                    if values[d] != x {
                        values[d] = x;
                        changed = true;
                    }
                }
            }
        };
        set_dofs(mj.dof_damping_mut(), params.joint_damping);
        set_dofs(mj.dof_frictionloss_mut(), params.joint_frictionloss);
        set_dofs(mj.dof_armature_mut(), params.joint_armature);
        if params.mass_scale != 1.0 {
            let robot: Vec<usize> = (1..mj.ffi().nbody as usize)
                .filter(|&b| root_of(mj.body_parentid(), b) == trunk_body)
                .collect();
            for b in robot {
                mj.body_mass_mut()[b] *= params.mass_scale;
                for x in &mut mj.body_inertia_mut()[b] {
                    *x *= params.mass_scale;
                }
            }
            changed = true;
        }
        if params.payload_kg > 0.0 {
            add_point_mass(&mut mj, trunk_body, params.payload_kg);
        } else if changed {
            set_const(&mut mj);
        }

        let parent = mj.body_parentid();
        let total_mass = (1..mj.ffi().nbody as usize)
            .filter(|&b| root_of(parent, b) == trunk_body)
            .map(|b| mj.body_mass()[b])
            .sum();
        Ok(Go1Model {
            mj: Arc::new(mj),
            params: *params,
            joint_qpos,
            joint_dof,
            joint_range,
            free_qpos,
            free_dof,
            trunk_body,
            foot_geoms,
            floor_geom,
            robot_geom,
            fall_geom,
            total_mass,
        })
    }

    /// The compiled MuJoCo model.
    pub fn mj(&self) -> &MjModel {
        &self.mj
    }
    pub(crate) fn mj_arc(&self) -> &Arc<MjModel> {
        &self.mj
    }
    pub fn params(&self) -> &PhysicsParams {
        &self.params
    }
    pub fn physics_dt(&self) -> f64 {
        self.mj.ffi().opt.timestep
    }
    /// Mass of the robot (the trunk's subtree), payload included, kg.
    pub fn total_mass(&self) -> f64 {
        self.total_mass
    }
    /// qpos addresses of the 12 joints, Unitree order.
    pub fn joint_qpos_addr(&self) -> &[usize; NUM_JOINTS] {
        &self.joint_qpos
    }
    /// qvel (dof) addresses of the 12 joints, Unitree order.
    pub fn joint_dof_addr(&self) -> &[usize; NUM_JOINTS] {
        &self.joint_dof
    }
    /// qpos address of the free joint (position x, y, z then quaternion w, x, y, z).
    pub fn free_qpos_addr(&self) -> usize {
        self.free_qpos
    }
    /// qvel address of the free joint (world linear velocity, then body angular velocity).
    pub fn free_dof_addr(&self) -> usize {
        self.free_dof
    }
    pub fn trunk_body(&self) -> usize {
        self.trunk_body
    }
    /// Foot geom ids, Unitree leg order.
    pub fn foot_geoms(&self) -> &[usize; NUM_LEGS] {
        &self.foot_geoms
    }
    pub fn floor_geom(&self) -> usize {
        self.floor_geom
    }
    /// Whether geom `g` belongs to the robot (the trunk's subtree).
    pub fn is_robot_geom(&self, g: usize) -> bool {
        self.robot_geom.get(g).copied().unwrap_or(false)
    }
    /// Whether a floor contact of geom `g` counts as a fall (trunk, hips, thighs).
    pub fn is_fall_geom(&self, g: usize) -> bool {
        self.fall_geom.get(g).copied().unwrap_or(false)
    }
    /// Ids of all geoms whose floor contact counts as a fall.
    pub fn fall_geoms(&self) -> impl Iterator<Item = usize> + '_ {
        self.fall_geom
            .iter()
            .enumerate()
            .filter(|(_, f)| **f)
            .map(|(g, _)| g)
    }
    /// Joint position ranges, Unitree order, as the model defines them (±∞ if unlimited).
    pub fn joint_ranges(&self) -> [[f64; 2]; NUM_JOINTS] {
        self.joint_range
    }
}

fn root_of(parent: &[i32], mut b: usize) -> usize {
    while b != 0 && parent[b] != 0 {
        b = parent[b] as usize;
    }
    b
}

fn load_error(e: MjModelError) -> ModelError {
    match e {
        MjModelError::LoadFailed(text) => ModelError::Load(text),
        other => ModelError::Load(other.to_string()),
    }
}

/// Adds a point mass at the body origin: new centre of mass, and the inertia about it
/// (parallel-axis terms of both parts) re-diagonalised into the body's inertial frame.
fn add_point_mass(mj: &mut MjModel, body: usize, mass: f64) {
    let m0 = mj.body_mass()[body];
    let c0 = mj.body_ipos()[body];
    let q0 = mj.body_iquat()[body];
    let d0 = mj.body_inertia()[body];
    let m1 = m0 + mass;
    let c1 = [c0[0] * m0 / m1, c0[1] * m0 / m1, c0[2] * m0 / m1];

    // Inertia about c0 in body coordinates: R·diag(d0)·Rᵀ.
    let r = quat_to_mat(&q0);
    let mut inertia = [0.0f64; 9];
    for i in 0..3 {
        for j in 0..3 {
            inertia[3 * i + j] = (0..3).map(|k| r[3 * i + k] * d0[k] * r[3 * j + k]).sum();
        }
    }
    let mut shift = |m: f64, d: [f64; 3]| {
        let dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        for i in 0..3 {
            for j in 0..3 {
                let e = if i == j { dd } else { 0.0 };
                inertia[3 * i + j] += m * (e - d[i] * d[j]);
            }
        }
    };
    shift(m0, [c0[0] - c1[0], c0[1] - c1[1], c0[2] - c1[2]]);
    shift(mass, [-c1[0], -c1[1], -c1[2]]);

    let mut eigval = [0.0; 3];
    let mut eigvec = [0.0; 9];
    let mut quat = [1.0, 0.0, 0.0, 0.0];
    // SAFETY: the four pointers are live local arrays of exactly the sizes the signature
    // names (3, 9, 4 outputs, a 9-element input); mju_eig3 reads and writes only those.
    unsafe { mujoco_c::mju_eig3(&mut eigval, &mut eigvec, &mut quat, &inertia) };

    mj.body_mass_mut()[body] = m1;
    mj.body_ipos_mut()[body] = c1;
    mj.body_iquat_mut()[body] = quat;
    mj.body_inertia_mut()[body] = eigval;
    set_const(mj);
}

/// Recomputes the model's derived constants (subtree masses, inverse weights, statistics)
/// after masses, inertias or armatures changed.
fn set_const(mj: &mut MjModel) {
    // SAFETY: `m` is the live model, exclusively borrowed through `mj` for the whole block.
    // mj_makeData allocates an mjData sized for it (null on failure, then nothing else runs);
    // mj_setConst only recomputes the model's derived constants using that scratch data, and
    // mj_deleteData frees it exactly once; no pointer to it outlives the block.
    unsafe {
        let m = mj.ffi_mut() as *mut mujoco_c::mjModel;
        let d = mujoco_c::mj_makeData(m);
        if !d.is_null() {
            mujoco_c::mj_setConst(m, d);
            mujoco_c::mj_deleteData(d);
        }
    }
}

/// Row-major rotation matrix of a unit quaternion (w, x, y, z).
pub(crate) fn quat_to_mat(q: &[f64; 4]) -> [f64; 9] {
    let [w, x, y, z] = *q;
    [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::go1;

    fn builtin() -> Go1Model {
        Go1Model::builtin(&PhysicsParams::default()).unwrap()
    }

    #[test]
    fn builtin_mass_matches_the_menagerie_total() {
        let m = builtin().total_mass();
        assert!((m - 12.744).abs() < 0.05, "total mass {m}");
        assert!((11.3..=13.1).contains(&m), "total mass {m}");
    }

    #[test]
    fn builtin_joint_ranges_match_the_schema_limits() {
        let r = builtin().joint_ranges();
        for i in 0..NUM_JOINTS {
            assert!(
                (r[i][0] - go1::JOINT_MIN[i] as f64).abs() < 1e-6,
                "joint {i}: {:?}",
                r[i]
            );
            assert!(
                (r[i][1] - go1::JOINT_MAX[i] as f64).abs() < 1e-6,
                "joint {i}: {:?}",
                r[i]
            );
        }
    }

    #[test]
    fn params_set_timestep_friction_and_payload() {
        let p = PhysicsParams {
            control_dt: 0.002,
            substeps: 2,
            ground_friction: 0.5,
            payload_kg: 3.0,
            ..Default::default()
        };
        let m = Go1Model::builtin(&p).unwrap();
        assert_eq!(m.physics_dt(), 0.001);
        assert_eq!(m.mj().geom_friction()[m.floor_geom()][0], 0.5);
        assert!((m.total_mass() - 15.744).abs() < 1e-9);
        let b = m.trunk_body();
        assert!((m.mj().body_mass()[b] - 8.204).abs() < 1e-9);
        // Centre of mass moves toward the origin in proportion to the masses.
        let c = m.mj().body_ipos()[b];
        assert!((c[0] - 0.0223 * 5.204 / 8.204).abs() < 1e-9);
        // Inertia grows (point mass away from the old centre of mass) and stays positive.
        let d = m.mj().body_inertia()[b];
        let mut sorted = d;
        sorted.sort_by(f64::total_cmp);
        assert!(sorted[0] >= 0.0168 - 1e-9, "{d:?}");
        assert!(sorted[2] > 0.0717, "{d:?}");
    }

    #[test]
    fn bad_params_are_rejected() {
        let p = PhysicsParams {
            ground_friction: 0.0,
            ..Default::default()
        };
        match Go1Model::builtin(&p) {
            Err(ModelError::Param {
                field: "ground_friction",
                ..
            }) => {}
            other => panic!("{other:?}"),
        }
        let p = PhysicsParams {
            substeps: 0,
            ..Default::default()
        };
        assert!(matches!(
            Go1Model::builtin(&p),
            Err(ModelError::Param {
                field: "substeps",
                ..
            })
        ));
    }

    /// The arrays the robot parameters write, and what mj_setConst derives from them.
    fn robot_arrays(mj: &MjModel) -> Vec<f64> {
        let mut v = Vec::new();
        v.extend_from_slice(mj.dof_damping());
        v.extend_from_slice(mj.dof_frictionloss());
        v.extend_from_slice(mj.dof_armature());
        v.extend_from_slice(mj.dof_invweight0());
        v.extend_from_slice(mj.body_mass());
        v.extend_from_slice(mj.body_subtreemass());
        v.extend(mj.body_inertia().iter().flatten());
        v.extend(mj.body_ipos().iter().flatten());
        v
    }

    #[test]
    fn default_robot_parameters_leave_the_compiled_mjcf_untouched() {
        let raw = MjModel::from_xml_string(BUILTIN_MJCF).unwrap();
        let m = builtin();
        assert_eq!(robot_arrays(m.mj()), robot_arrays(&raw));
        // The nominal values given explicitly are the same model, and are the MJCF's.
        let nominal = PhysicsParams {
            joint_damping: Some(BUILTIN_JOINT_DAMPING),
            joint_frictionloss: Some(BUILTIN_JOINT_FRICTIONLOSS),
            joint_armature: Some(BUILTIN_JOINT_ARMATURE),
            ..Default::default()
        };
        let n = Go1Model::builtin(&nominal).unwrap();
        assert_eq!(robot_arrays(n.mj()), robot_arrays(&raw));
        assert_eq!(n.total_mass(), m.total_mass());
    }

    #[test]
    fn robot_parameters_change_the_model() {
        let p = PhysicsParams {
            joint_damping: Some(2.0),
            joint_frictionloss: Some(0.1),
            joint_armature: Some(0.02),
            mass_scale: 1.1,
            payload_kg: 1.0,
            ..Default::default()
        };
        let m = Go1Model::builtin(&p).unwrap();
        let mj = m.mj();
        for &d in m.joint_dof_addr() {
            assert_eq!(mj.dof_damping()[d], 2.0);
            assert_eq!(mj.dof_frictionloss()[d], 0.1);
            assert_eq!(mj.dof_armature()[d], 0.02);
        }
        // The free joint keeps its own (zero) values.
        let f = m.free_dof_addr();
        assert!(mj.dof_damping()[f..f + 6].iter().all(|&x| x == 0.0));
        // The payload is added after scaling, unscaled.
        assert!(
            (m.total_mass() - (12.744 * 1.1 + 1.0)).abs() < 1e-9,
            "{}",
            m.total_mass()
        );
        let nominal = builtin();
        let thigh = mj.name_to_id(MjtObjBase::mjOBJ_BODY, "FR_thigh").unwrap();
        assert!((mj.body_inertia()[thigh][0] - 1.1 * nominal.mj().body_inertia()[thigh][0]).abs() < 1e-12);
        // Derived constants follow: heavier armature, smaller inverse joint weight.
        let d = m.joint_dof_addr()[2];
        assert!(mj.dof_invweight0()[d] < nominal.mj().dof_invweight0()[d]);
    }

    #[test]
    fn builtin_joint_constants_are_the_mjcf_values() {
        let m = builtin();
        for &d in m.joint_dof_addr() {
            assert_eq!(m.mj().dof_damping()[d], BUILTIN_JOINT_DAMPING);
            assert_eq!(m.mj().dof_frictionloss()[d], BUILTIN_JOINT_FRICTIONLOSS);
            assert_eq!(m.mj().dof_armature()[d], BUILTIN_JOINT_ARMATURE);
        }
    }

    #[test]
    fn out_of_range_robot_parameters_name_their_field() {
        let field = |p: PhysicsParams| match Go1Model::builtin(&p) {
            Err(ModelError::Param { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let d = PhysicsParams::default();
        assert_eq!(
            field(PhysicsParams {
                joint_damping: Some(-1.0),
                ..d
            }),
            "joint_damping"
        );
        assert_eq!(
            field(PhysicsParams {
                joint_frictionloss: Some(f64::NAN),
                ..d
            }),
            "joint_frictionloss"
        );
        assert_eq!(
            field(PhysicsParams {
                joint_armature: Some(2.0),
                ..d
            }),
            "joint_armature"
        );
        assert_eq!(field(PhysicsParams { mass_scale: 0.0, ..d }), "mass_scale");
        assert_eq!(
            field(PhysicsParams {
                motor_strength: 1.6,
                ..d
            }),
            "motor_strength"
        );
    }

    #[test]
    fn fall_geoms_are_trunk_hips_and_thighs() {
        let m = builtin();
        let names: Vec<&str> = m
            .fall_geoms()
            .filter_map(|g| m.mj().id_to_name(MjtObjBase::mjOBJ_GEOM, g))
            .collect();
        assert!(names.contains(&"trunk") && names.contains(&"RL_thigh") && names.contains(&"FR_hip"));
        assert!(!names
            .iter()
            .any(|n| n.ends_with("calf") || FOOT_NAMES.contains(n) || *n == "floor"));
        assert_eq!(names.len(), 9);
    }

    #[test]
    fn model_is_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<Go1Model>();
    }
}
