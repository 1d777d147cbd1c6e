//! The Go1 as every controller sees it: the limits and dimensions the wire schema validates
//! against (re-exported from `gaitd_schema::go1`), the leg [`kinematics`], and the [`safety`]
//! clamps that every command passes on its way to the wire.

pub mod kinematics;
pub mod poses;
pub mod safety;

pub use gaitd_schema::go1::*;
pub use safety::{damping, enforce_limits, limit_torque};
