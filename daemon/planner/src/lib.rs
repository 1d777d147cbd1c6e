//! The MPPI gait-adaptation planner (Algorithm 1 of the paper; the crate README states every
//! detail the paper leaves open). An immutable [`Model`] plus one [`Workspace`] allocated at
//! start-up: `plan()` allocates nothing, and the same seed gives the same plan.

pub mod config;
mod model;

pub use config::{ConfigError, InitMean, Momentum, OutputMode, PlannerConfig, PlannerSection, MAX_HORIZON};
pub use model::{Fallback, Model, PlanInput, PlanOutput, PlanTimings, PlannerError, Workspace, D};
