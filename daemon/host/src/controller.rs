//! What a controller sees of a tick and what it must do with it.

use gaitd_schema::{LowCmd, LowState, OperatorCmd, SimTruth, Telemetry};

/// What one tick knows: the newest valid inputs and how fresh they are.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// The newest accepted state, if one ever arrived.
    pub state: Option<&'a LowState>,
    /// A new state arrived for this tick.
    pub fresh: bool,
    /// The state's publisher started a new session since the last tick (a peer restart).
    pub new_session: bool,
    /// Consecutive receives without a new state (0 when this tick got one).
    pub stale_ticks: u32,
    /// How long ago the newest state was taken from the queue, ns (0 in lockstep).
    pub state_age_ns: u64,
    /// The newest accepted operator command, if one ever arrived.
    pub operator: Option<&'a OperatorCmd>,
    /// The newest accepted simulator truth (hosts that subscribe to it only).
    pub truth: Option<&'a SimTruth>,
    /// When the tick started; its deadline and the period (both 0 in lockstep).
    pub woke_ns: u64,
    pub deadline_ns: u64,
    pub period_ns: u64,
}

/// What the host records about a tick beside the command.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepReport {
    /// A plan ran this tick, taking this long.
    pub plan_ns: Option<u64>,
    /// The plan fell back to its warm start (or the controller's solver failed).
    pub fallback: bool,
}

/// A controller: one pure decision per tick.
///
/// `step` writes every motor field of `cmd` (the host then clamps it into the Go1's limits,
/// limits its torque at the state and stamps it: a controller cannot skip that) and the
/// telemetry fields it owns: `controller_state`, `gait`, `gait_freq_hz`, `plan_*`. It must not
/// allocate, block or panic on any input.
pub trait Controller {
    fn step(&mut self, inputs: &Inputs, cmd: &mut LowCmd, telemetry: &mut Telemetry) -> StepReport;

    /// True when the controller's own run limit is reached (the host then shuts down).
    fn finished(&self) -> bool {
        false
    }
}
