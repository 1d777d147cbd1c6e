//! The controller host: everything around a controller's tick that every controller process
//! needs the same way, so the daemon and the expert get one set of limits, bounds and
//! semantics.
//!
//! ```text
//!   LowState, OperatorCmd, SimTruth ──► receive (bounded, validated, counted) ──► Inputs
//!   Inputs ──► Controller::step (pure: no ports) ──► LowCmd + the controller's telemetry
//!   LowCmd ──► seal (enforce_limits, limit_torque, stamp) ──► publish + notify
//!   Telemetry ──► the telemetry thread (never waited for)
//! ```
//!
//! [`Host`] owns the ports, the timing (lockstep: once per new state; real time: absolute
//! deadlines), the statistics, the heartbeat and the shutdown damping. A [`Controller`] owns
//! only its decision, so it runs offline too ([`record`] replays a recorded run through it).

pub mod controller;
pub mod host;
pub mod ports;
pub mod receive;
pub mod record;
pub mod stats;
pub mod telemetry;
pub mod times;

pub use controller::{Controller, Inputs, StepReport};
pub use host::{
    status_slot, Clocking, Host, HostConfig, HostError, RunLimits, DAMPING_KD, SESSION_TAKEOVER_NS,
    SHUTDOWN_DAMPING_TICKS,
};
pub use ports::seal;
pub use stats::LoopStats;
