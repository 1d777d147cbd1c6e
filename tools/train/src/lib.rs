//! The offline half of gaitd: trains the dreamer's five networks from the convex-MPC expert
//! on the CPU (candle) and writes a weights directory the daemon loads. The daemon never links
//! this crate.

pub mod closed_loop;
pub mod dagger;
pub mod dataset;
pub mod evaluate;
pub mod export;
pub mod frames;
pub mod mlp;
pub mod pipeline;
pub mod report;
pub mod roles;
pub mod targets;
