//! Real-time primitives shared by every gaitd process and library: one clock ([`time`]) and
//! one counting allocator ([`alloc`]), so the daemon, the planner, the simulator and the
//! tests measure time and heap operations the same way.

pub mod alloc;
pub mod sample;
pub mod time;

pub use time::{delta_ns, monotonic_ns, sleep_until, tighten_timer_slack, Schedule, Wake};
