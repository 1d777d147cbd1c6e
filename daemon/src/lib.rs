//! gaitd, the real-time Go1 control daemon: reads LowState, runs the controller on a 330 Hz
//! absolute-deadline timer (or once per state in lockstep), publishes LowCmd and telemetry.

pub mod alloc_count;
pub mod config;
pub mod control_loop;
pub mod controller;
pub mod kinematics;
pub mod learned;
pub mod observers;
pub mod stats;
pub mod timer;
