//! gaitd-sim: a MuJoCo Unitree Go1 for the gaitd controller.
//!
//! - [`Go1Model`]: an immutable compiled model (the embedded `models/go1.xml` or any Go1 MJCF
//!   that uses the standard names), shared between environments through an `Arc`.
//! - [`Go1Env`]: one simulated robot. Motor torques (Unitree servo / damping law, clamped at
//!   the Go1 limits, with command latency) are applied every physics substep; `step_*` and
//!   `fill_*` do not allocate.
//! - [`EnergyMeter`], [`Scenario`] (TOML), [`EpisodeLog`] (CSV).

// Per-joint arrays are parallel (q, dq, kp, kd, ...): an index reads clearer than zips.
#![allow(clippy::needless_range_loop)]

pub mod energy;
pub mod env;
pub mod episode_log;
pub mod model;
pub mod motor;
pub mod scenario;

pub use energy::EnergyMeter;
pub use env::{EnvConfig, Go1Env, InitialPose, FALL_ARM_HEIGHT, LYING_POSE, STANDING_POSE};
pub use episode_log::EpisodeLog;
pub use model::{Go1Model, ModelError, PhysicsParams, BUILTIN_MJCF, FOOT_NAMES, JOINT_NAMES};
pub use motor::{MotorCommand, Motors, DEFAULT_DAMPING_KD};
pub use scenario::{CommandMode, CommandPoint, Push, Scenario, ScenarioError};
