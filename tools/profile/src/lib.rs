//! gaitd's latency and jitter profiler: subscribes to the daemon's telemetry and LowCmd
//! event, records fixed-bound HdrHistograms, and writes the report, CSV, PNG figures and a
//! JSON summary that later runs compare against (`README.md` defines every figure).
//!
//! [`record`] is the pure recording logic, [`live`] feeds it from shared memory, [`report`]
//! summarises, [`figures`] draws, [`compare`] judges a run against a baseline, [`output`]
//! writes files atomically.

pub mod compare;
pub mod figures;
pub mod live;
pub mod output;
pub mod record;
pub mod report;
