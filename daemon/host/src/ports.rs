//! The robot-facing ports and the one send path.

use gaitd_go1::{enforce_limits, limit_torque};
use gaitd_ipc::{Ipc, IpcError, Listener, Notifier, Publisher, Subscriber, Wake};
use gaitd_schema::{LowCmd, LowState, OperatorCmd, SimTruth};

/// The last steps of every command, before the wire: clamped into the Go1's limits (a
/// non-finite value damps), torque-limited at the state it answers (when there is one) and
/// stamped with that state's sequence number. Pure, so a replay seals exactly as the host.
pub fn seal(cmd: &mut LowCmd, state: Option<&LowState>, damping_kd: f32) {
    enforce_limits(cmd, damping_kd);
    if let Some(s) = state {
        limit_torque(cmd, s);
    }
    cmd.state_seq = state.map_or(0, |s| s.header.seq);
}

/// The ports of one controller process, created once. Observer-facing ones belong to the
/// telemetry thread.
pub struct Ports {
    pub state_sub: Subscriber<LowState>,
    pub operator_sub: Subscriber<OperatorCmd>,
    /// Only hosts whose controller reads the simulator's truth (the expert).
    pub truth_sub: Option<Subscriber<SimTruth>>,
    cmd_pub: Publisher<LowCmd>,
    cmd_ready: Notifier,
    pub state_ready: Listener,
}

impl Ports {
    pub fn open(ipc: &Ipc, session: u64, truth: bool) -> Result<Ports, IpcError> {
        Ok(Ports {
            state_sub: ipc.subscriber()?,
            operator_sub: ipc.subscriber()?,
            truth_sub: if truth { Some(ipc.subscriber()?) } else { None },
            cmd_pub: ipc.publisher(session)?,
            cmd_ready: ipc.notifier(Wake::Cmd)?,
            state_ready: ipc.listener(Wake::State)?,
        })
    }

    /// Publishes once without announcing: the first publish on a thread sets up its
    /// sample-handle pool, so start-up does it, not the first tick.
    pub fn prime(&mut self, cmd: &mut LowCmd) -> Result<(), IpcError> {
        self.cmd_pub.publish(cmd).map(|_| ())
    }

    /// The one exit for commands: sealed, published, announced.
    pub fn send(
        &mut self,
        cmd: &mut LowCmd,
        state: Option<&LowState>,
        damping_kd: f32,
    ) -> Result<(), IpcError> {
        seal(cmd, state, damping_kd);
        self.cmd_pub.publish(cmd)?;
        self.cmd_ready.notify()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_go1::poses::{state, STANDING_LEG};
    use gaitd_go1::{JOINT_MAX, TORQUE_LIMIT};
    use gaitd_schema::{motor_mode, Message, Validate, NUM_JOINTS};

    fn servo(q_des: f32, kp: f32) -> LowCmd {
        let mut c = LowCmd::empty(1);
        c.mode = [motor_mode::SERVO; NUM_JOINTS];
        c.q_des = [q_des; NUM_JOINTS];
        c.kp = [kp; NUM_JOINTS];
        c
    }

    #[test]
    fn seal_clamps_then_limits_torque_then_stamps() {
        let mut s = state(3, STANDING_LEG);
        s.header.seq = 41;
        // Far outside the joint ranges with a stiff gain: clamped, then torque-limited.
        let mut c = servo(9.0, 60.0);
        seal(&mut c, Some(&s), 1.0);
        assert_eq!(c.validate(), Ok(()));
        assert_eq!(c.state_seq, 41);
        for j in 0..NUM_JOINTS {
            assert!(c.q_des[j] <= JOINT_MAX[j], "joint {j}: {}", c.q_des[j]);
            let tau = c.kp[j] * (c.q_des[j] - s.q[j]) + c.tau_ff[j];
            assert!(tau.abs() <= TORQUE_LIMIT[j] * 1.0001, "joint {j}: τ {tau}");
        }
        // Without a state only the limits apply, and the command answers no state.
        let mut c = servo(9.0, 60.0);
        seal(&mut c, None, 1.0);
        assert_eq!((c.state_seq, c.q_des[2]), (0, JOINT_MAX[2]));
    }

    #[test]
    fn a_non_finite_command_is_sealed_into_damping() {
        let mut c = servo(0.5, 20.0);
        c.q_des[4] = f32::NAN;
        seal(&mut c, Some(&state(3, STANDING_LEG)), 1.5);
        assert_eq!(c.validate(), Ok(()));
        assert!(c.mode.iter().all(|&m| m == motor_mode::DAMPING), "{:?}", c.mode);
        assert!(c.kd.iter().all(|&kd| kd == 1.5), "{:?}", c.kd);
    }
}
