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
pub mod nan_as_null;
pub mod report;
pub mod swing;

pub use expert::{Command, Expert, ExpertConfig, Observation, Output};

use rand_xoshiro::rand_core::RngCore;
use rand_xoshiro::Xoshiro256PlusPlus;

/// A uniform sample in [lo, hi) from the top 53 bits of the generator
/// ([`gaitd_rt::sample::unit_f64`]).
pub fn uniform(rng: &mut Xoshiro256PlusPlus, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * gaitd_rt::sample::unit_f64(rng.next_u64())
}

/// Writes `bytes` to `path` atomically ([`gaitd_service::files::write_atomic`]: a temporary
/// file beside it, synced and renamed), so a reader never sees a half-written file. The error
/// names the path.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<(), String> {
    gaitd_service::files::write_atomic(path, bytes).map_err(|e| e.to_string())
}
pub use gait::{Gait, GaitClock};
