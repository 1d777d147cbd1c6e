//! Service-launch support shared by the daemon and the simulator: the systemd notify
//! supervisor (READY, STATUS, WATCHDOG, STOPPING from its own thread, driven by the loop's
//! [`Heartbeat`]), real-time set-up (mlockall, SCHED_FIFO, CPU pinning) and the
//! single-instance lock.
//!
//! The loop's only contact with this crate is [`Heartbeat`]: relaxed atomic stores, no lock,
//! no allocation, no system call.

pub mod files;
pub mod heartbeat;
pub mod instance;
pub mod realtime;
pub mod supervisor;

pub use heartbeat::Heartbeat;
pub use instance::{InstanceLock, LockError};
pub use realtime::{RealtimeConfig, RealtimeReport, Scheduler};
pub use supervisor::{Notify, Supervisor, SupervisorOptions, Systemd};
