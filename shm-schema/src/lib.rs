//! The gaitd wire schema: fixed-size `#[repr(C)]` messages exchanged over shared memory between
//! the daemon and a Go1 simulator (or a hardware bridge, which speaks the same messages).
//!
//! Every message starts with a [`Header`] that carries the schema version and the layout hash
//! of the whole schema, so a receiver can refuse a message built against another layout.
//! Every received message goes through [`validate`] and a [`SeqTracker`] before use; a rejected
//! message yields a typed [`Reject`], never a panic.
//!
//! Joint order on the wire is Unitree's: legs FR, FL, RR, RL, joints hip, thigh, calf
//! (see [`joints`]).
#![no_std]

pub mod go1;
pub mod joints;
pub mod layout;
mod messages;
pub mod validate;

pub use layout::{Field, SCHEMA_LAYOUT_HASH};
pub use messages::*;
pub use validate::{Reject, RejectCounts, RejectReason, SeqTracker, Validate};

/// Bumped whenever a message changes meaning or layout.
/// 4: the `foreign_session` reject reason (Telemetry's `rejects` grew to 9, plus `_pad`).
pub const SCHEMA_VERSION: u32 = 4;
