//! The gait-conditioned expert (convex MPC with swing-leg control) that walks the Go1 with any
//! Walk These Ways gait vector, and the in-process tools around it: episodes on many simulator
//! instances, the evaluation grids and their report, and the learning action space.

pub mod action_space;
pub mod collect;
pub mod episode;
pub mod eval;
pub mod expert;
pub mod gait;
pub mod mpc;
pub mod report;
pub mod swing;

pub use expert::{Command, Expert, ExpertConfig, Observation, Output};
pub use gait::{Gait, GaitClock};
