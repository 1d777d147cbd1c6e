//! The messages. All are dense (`layout` tests prove no implicit padding), 8-byte aligned and
//! made only of numbers and arrays, so they can live in shared memory and be read by any
//! language that follows the descriptors.

use crate::layout::{message, MessageLayout};
use crate::{SCHEMA_LAYOUT_HASH, SCHEMA_VERSION};
#[cfg(feature = "zero-copy")]
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

pub const NUM_LEGS: usize = 4;
pub const NUM_JOINTS: usize = 12;

/// Which message a header belongs to; guards against a message read from the wrong service.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessageKind {
    LowState = 1,
    LowCmd = 2,
    OperatorCmd = 3,
    SimTruth = 4,
    Telemetry = 5,
}

message! {
    /// Common to every message.
    pub struct Header {
        pub schema_version: u32,
        /// A [`MessageKind`] value.
        pub kind: u32,
        pub layout_hash: u64,
        /// Chosen by the publisher at start-up; a new value means the publisher restarted and
        /// its sequence numbers start again.
        pub session: u64,
        /// Strictly increasing within a session.
        pub seq: u64,
        /// CLOCK_MONOTONIC nanoseconds when the message was published.
        pub stamp_ns: u64,
    }
}

impl Header {
    pub const fn new(kind: MessageKind, session: u64) -> Self {
        Header {
            schema_version: SCHEMA_VERSION,
            kind: kind as u32,
            layout_hash: SCHEMA_LAYOUT_HASH,
            session,
            seq: 0,
            stamp_ns: 0,
        }
    }
}

/// Motor modes in Unitree's low-level semantics.
pub mod motor_mode {
    /// Damping: the driver applies τ = −kd·dq and ignores the other fields.
    pub const DAMPING: u8 = 0x00;
    /// Servo: τ = kp·(q_des − q) + kd·(dq_des − dq) + tau_ff.
    pub const SERVO: u8 = 0x0A;
}

message! {
    /// Robot → controller: what a real Go1 reports, nothing more (no base velocity or pose).
    /// Joints in Unitree order (FR, FL, RR, RL × hip, thigh, calf).
    pub struct LowState {
        pub header: Header,
        /// The robot's own clock (simulation time in the simulator), seconds.
        pub tick_time_s: f64,
        pub q: [f32; NUM_JOINTS],
        pub dq: [f32; NUM_JOINTS],
        pub ddq: [f32; NUM_JOINTS],
        pub tau_est: [f32; NUM_JOINTS],
        /// Motor temperature, °C (the simulator reports ambient: it has no thermal model).
        pub temperature_c: [f32; NUM_JOINTS],
        /// IMU orientation, (w, x, y, z), body to world.
        pub imu_quat: [f32; 4],
        /// Body-frame angular velocity, rad/s.
        pub imu_gyro: [f32; 3],
        /// Body-frame specific force, m/s² (reads +9.81 on z when standing still).
        pub imu_accel: [f32; 3],
        /// Foot contact force sensors, N (the Go1 reports int16 raw counts; a bridge scales them).
        pub foot_force: [f32; NUM_LEGS],
        pub _reserved: [f32; 2],
    }
}

message! {
    /// Controller → robot: one motor command per joint, Unitree order and semantics.
    pub struct LowCmd {
        pub header: Header,
        /// The `LowState` sequence number this command answers.
        pub state_seq: u64,
        /// [`motor_mode`] per joint.
        pub mode: [u8; NUM_JOINTS],
        pub _pad: [u8; 4],
        pub q_des: [f32; NUM_JOINTS],
        pub dq_des: [f32; NUM_JOINTS],
        pub kp: [f32; NUM_JOINTS],
        pub kd: [f32; NUM_JOINTS],
        pub tau_ff: [f32; NUM_JOINTS],
    }
}

/// What the operator asks the controller to do.
pub mod operator_mode {
    /// Stand up from wherever the robot is and hold the nominal pose.
    pub const STAND: u32 = 1;
    pub const WALK: u32 = 2;
    /// All joints damped: the robot sits down slowly.
    pub const DAMP: u32 = 3;
    /// Latched damping until the daemon restarts.
    pub const ESTOP: u32 = 4;
}

message! {
    /// Operator → controller: velocity command, mode, and an optional fixed gait.
    pub struct OperatorCmd {
        pub header: Header,
        /// [`operator_mode`].
        pub mode: u32,
        /// 1 to force `gait` and `gait_freq_hz`; 0 lets the controller choose.
        pub fixed_gait: u32,
        pub vx: f32,
        pub vy: f32,
        pub yaw_rate: f32,
        /// Walk These Ways phase offsets (θ1, θ2, θ3), each in [0, 1).
        pub gait: [f32; 3],
        pub gait_freq_hz: f32,
        pub _pad: f32,
    }
}

message! {
    /// Simulator → evaluation only: ground truth a real robot cannot report. The controller
    /// must never read it.
    pub struct SimTruth {
        pub header: Header,
        pub sim_time_s: f64,
        /// Base position in the world, m.
        pub base_pos: [f64; 3],
        /// Base orientation (w, x, y, z).
        pub base_quat: [f64; 4],
        /// Base linear velocity in the world frame, m/s.
        pub base_lin_vel_world: [f64; 3],
        /// Base linear velocity in the body frame, m/s.
        pub base_lin_vel_body: [f64; 3],
        /// Base angular velocity in the body frame, rad/s.
        pub base_ang_vel_body: [f64; 3],
        /// Mechanical energy Σ|τ·dq|·dt since reset, J.
        pub energy_j: f64,
        /// Mechanical power over the last control tick, W.
        pub power_w: f64,
        /// True foot contacts with the ground (1 = touching).
        pub contact: [u8; NUM_LEGS],
        /// 1 once the trunk or a thigh touched the ground.
        pub fallen: u32,
    }
}

/// The controller's state in telemetry.
pub mod controller_state {
    pub const WAITING: u32 = 0;
    pub const STANDING_UP: u32 = 1;
    pub const STANDING: u32 = 2;
    pub const DAMPING: u32 = 3;
    pub const ESTOP: u32 = 4;
    pub const WALKING: u32 = 5;
}

/// Why a tick did not use a fresh plan ([`Telemetry::plan_fallback`]).
pub mod plan_fallback {
    pub const NONE: u32 = 0;
    /// The planner's next iteration would have missed the deadline.
    pub const DEADLINE: u32 = 1;
    /// No candidate had a finite return.
    pub const INVALID_RETURNS: u32 = 2;
    /// The observation had a non-finite value.
    pub const INVALID_INPUT: u32 = 3;
    /// A model-predictive controller's solver failed (the expert holds its last solution).
    pub const SOLVER_FAILED: u32 = 4;
}

/// Number of counters in [`Telemetry::rejects`], one per [`crate::RejectReason`].
pub const NUM_REJECT_REASONS: usize = 9;
/// `u32`s of [`Telemetry::_pad`]: the counters plus this padding fill whole 8-byte words, so
/// the fields after them stay aligned whatever the number of reasons.
pub const REJECTS_PAD: usize = NUM_REJECT_REASONS % 2;

message! {
    /// Daemon → profilers: one per control tick, published without blocking the loop.
    pub struct Telemetry {
        pub header: Header,
        pub tick: u64,
        /// The tick's absolute deadline, CLOCK_MONOTONIC ns.
        pub deadline_ns: u64,
        /// The `LowState` this tick used (0 if none yet).
        pub state_seq: u64,
        /// Wake-up time minus deadline, ns.
        pub wake_latency_ns: i64,
        /// Time from the previous wake-up, ns.
        pub period_ns: i64,
        /// Wake-up to command published, ns.
        pub compute_ns: i64,
        /// Command publish time minus the state's publish stamp, ns.
        pub state_to_cmd_ns: i64,
        /// Time spent planning this tick, ns (0 without a planner).
        pub plan_ns: i64,
        /// Deadline misses since start.
        pub missed_deadlines: u64,
        /// Ticks that found no fresh state.
        pub stale_state_ticks: u64,
        /// Rejected incoming messages per [`crate::RejectReason`].
        pub rejects: [u32; NUM_REJECT_REASONS],
        /// Zero: pads `rejects` to whole 8-byte words ([`REJECTS_PAD`]).
        pub _pad: [u32; REJECTS_PAD],
        /// [`controller_state`].
        pub controller_state: u32,
        /// Planner iterations run this tick.
        pub plan_iterations: u32,
        /// The gait the controller is executing (θ1, θ2, θ3) and its frequency.
        pub gait: [f32; 3],
        pub gait_freq_hz: f32,
        /// Planner: best return and the return of the chosen plan.
        pub plan_best_return: f32,
        pub plan_mean_return: f32,
        /// Why this tick used a fallback instead of a fresh plan ([`plan_fallback`]): 0 it did
        /// not, 1 the plan would have missed its deadline, 2 no finite return, 3 a non-finite
        /// observation, 4 the expert's MPC solver failed.
        pub plan_fallback: u32,
        /// Heap allocations made inside the loop since counting started (0 is the contract;
        /// counted by the loop's allocator; the summary also reports the frees).
        pub loop_allocations: u32,
        /// The planner's action this tick (the weights' action space), also in shadow mode
        /// where the stand controller's command is the one sent.
        pub plan_action: [f32; NUM_JOINTS],
        /// The plan's deadline minus its end, ns (negative: it overran); 0 without a plan
        /// or a deadline.
        pub plan_slack_ns: i64,
        /// The planner's budget in force, calibrated at start-up or fixed by the config:
        /// [`plan_budget`] indexes (all 0 without a planner).
        pub plan_budget: [u32; 5],
        /// Telemetry messages the loop could not hand to its publisher thread (queue full)
        /// since start.
        pub telemetry_dropped: u32,
    }
}

/// Indexes into [`Telemetry::plan_budget`].
pub mod plan_budget {
    pub const HORIZON: usize = 0;
    pub const ITERATIONS: usize = 1;
    pub const SAMPLES: usize = 2;
    pub const POLICY_SAMPLES: usize = 3;
    pub const ELITES: usize = 4;
}

pub(crate) const ALL_LAYOUTS: [MessageLayout; 6] = [
    Header::LAYOUT,
    LowState::LAYOUT,
    LowCmd::LAYOUT,
    OperatorCmd::LAYOUT,
    SimTruth::LAYOUT,
    Telemetry::LAYOUT,
];

/// Implemented by every top-level message.
pub trait Message: Copy + 'static {
    const KIND: MessageKind;
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
    /// An all-zero message with a valid header for `session`.
    fn empty(session: u64) -> Self;
}

macro_rules! impl_message {
    ($($t:ident),*) => {$(
        impl Message for $t {
            const KIND: MessageKind = MessageKind::$t;
            fn header(&self) -> &Header { &self.header }
            fn header_mut(&mut self) -> &mut Header { &mut self.header }
            fn empty(session: u64) -> Self {
                let mut m: $t = zeroed::$t();
                m.header = Header::new(MessageKind::$t, session);
                m
            }
        }
    )*};
}
impl_message!(LowState, LowCmd, OperatorCmd, SimTruth, Telemetry);

/// All-zero constructors (kept safe: no transmute).
mod zeroed {
    use super::*;
    const H: Header = Header {
        schema_version: 0,
        kind: 0,
        layout_hash: 0,
        session: 0,
        seq: 0,
        stamp_ns: 0,
    };
    const J: [f32; NUM_JOINTS] = [0.0; NUM_JOINTS];
    #[allow(non_snake_case)]
    pub fn LowState() -> super::LowState {
        super::LowState {
            header: H,
            tick_time_s: 0.0,
            q: J,
            dq: J,
            ddq: J,
            tau_est: J,
            temperature_c: J,
            imu_quat: [1.0, 0.0, 0.0, 0.0],
            imu_gyro: [0.0; 3],
            imu_accel: [0.0; 3],
            foot_force: [0.0; NUM_LEGS],
            _reserved: [0.0; 2],
        }
    }
    #[allow(non_snake_case)]
    pub fn LowCmd() -> super::LowCmd {
        super::LowCmd {
            header: H,
            state_seq: 0,
            mode: [super::motor_mode::DAMPING; NUM_JOINTS],
            _pad: [0; 4],
            q_des: J,
            dq_des: J,
            kp: J,
            kd: J,
            tau_ff: J,
        }
    }
    #[allow(non_snake_case)]
    pub fn OperatorCmd() -> super::OperatorCmd {
        super::OperatorCmd {
            header: H,
            mode: super::operator_mode::STAND,
            fixed_gait: 0,
            vx: 0.0,
            vy: 0.0,
            yaw_rate: 0.0,
            gait: [0.5, 0.0, 0.0],
            gait_freq_hz: 3.0,
            _pad: 0.0,
        }
    }
    #[allow(non_snake_case)]
    pub fn SimTruth() -> super::SimTruth {
        super::SimTruth {
            header: H,
            sim_time_s: 0.0,
            base_pos: [0.0; 3],
            base_quat: [1.0, 0.0, 0.0, 0.0],
            base_lin_vel_world: [0.0; 3],
            base_lin_vel_body: [0.0; 3],
            base_ang_vel_body: [0.0; 3],
            energy_j: 0.0,
            power_w: 0.0,
            contact: [0; NUM_LEGS],
            fallen: 0,
        }
    }
    #[allow(non_snake_case)]
    pub fn Telemetry() -> super::Telemetry {
        super::Telemetry {
            header: H,
            tick: 0,
            deadline_ns: 0,
            state_seq: 0,
            wake_latency_ns: 0,
            period_ns: 0,
            compute_ns: 0,
            state_to_cmd_ns: 0,
            plan_ns: 0,
            missed_deadlines: 0,
            stale_state_ticks: 0,
            rejects: [0; NUM_REJECT_REASONS],
            _pad: [0; REJECTS_PAD],
            controller_state: 0,
            plan_iterations: 0,
            gait: [0.0; 3],
            gait_freq_hz: 0.0,
            plan_best_return: 0.0,
            plan_mean_return: 0.0,
            plan_fallback: 0,
            loop_allocations: 0,
            plan_action: [0.0; NUM_JOINTS],
            plan_slack_ns: 0,
            plan_budget: [0; 5],
            telemetry_dropped: 0,
        }
    }
}
