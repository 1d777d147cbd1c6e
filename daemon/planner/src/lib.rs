//! The MPPI gait-adaptation planner (Algorithm 1 of the paper; the crate README states every
//! detail the paper leaves open). An immutable [`Model`] plus one [`Workspace`] allocated at
//! start-up: `plan()` allocates nothing, and the same seed gives the same plan. [`calibrate`]
//! sizes the budget to the machine at start-up.

pub mod calibrate;
pub mod config;
pub mod estimator;
mod factored;
#[cfg(test)]
mod fingerprint;
mod model;
mod normalise;
mod pool;
#[cfg(test)]
mod test_clock;

pub use calibrate::{Calibration, CalibrationSpec};
pub use config::{
    Budget, ConfigError, InitMean, Momentum, OutputMode, PlannerConfig, PlannerSection, RolloutVelocity,
    DEFAULT_CALIBRATION_SHARE, MAX_HORIZON, MAX_THREADS,
};
pub use estimator::{Estimator, EstimatorState, MAX_ESTIMATE};
pub use factored::VARYING_LEN as STEP0_INPUTS;
pub use model::{
    Costs, Fallback, Model, PlanInput, PlanOutput, PlanTimings, PlannerError, Workspace, D, GAMMA_TOLERANCE,
};
pub use pool::on_worker_start;
