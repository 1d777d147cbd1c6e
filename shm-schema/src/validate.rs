//! Validation of received messages: header (version, layout, kind), every value finite and in
//! its physical range, sequence progress, and who may start a new session (see
//! [`SeqTracker`]). Each failure is a typed [`Reject`] with a
//! [`RejectReason`] code the receiver counts; nothing here panics.

use crate::go1;
use crate::messages::*;
use crate::{SCHEMA_LAYOUT_HASH, SCHEMA_VERSION};

/// Why a message was rejected (the index into [`Telemetry::rejects`]).
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RejectReason {
    VersionMismatch = 0,
    LayoutMismatch = 1,
    WrongKind = 2,
    NonFinite = 3,
    OutOfRange = 4,
    StaleSequence = 5,
    RepeatedSequence = 6,
    BadEnum = 7,
    /// A new session while the current one is live (see [`SeqTracker`]).
    ForeignSession = 8,
}

impl RejectReason {
    pub const ALL: [RejectReason; NUM_REJECT_REASONS] = [
        RejectReason::VersionMismatch,
        RejectReason::LayoutMismatch,
        RejectReason::WrongKind,
        RejectReason::NonFinite,
        RejectReason::OutOfRange,
        RejectReason::StaleSequence,
        RejectReason::RepeatedSequence,
        RejectReason::BadEnum,
        RejectReason::ForeignSession,
    ];
    pub const fn name(self) -> &'static str {
        match self {
            RejectReason::VersionMismatch => "version_mismatch",
            RejectReason::LayoutMismatch => "layout_mismatch",
            RejectReason::WrongKind => "wrong_kind",
            RejectReason::NonFinite => "non_finite",
            RejectReason::OutOfRange => "out_of_range",
            RejectReason::StaleSequence => "stale_sequence",
            RejectReason::RepeatedSequence => "repeated_sequence",
            RejectReason::BadEnum => "bad_enum",
            RejectReason::ForeignSession => "foreign_session",
        }
    }
}

/// Per-reason reject counters, displayed as "non_finite 2, stale_sequence 1" (or "none").
pub struct RejectCounts<'a, T>(pub &'a [T; NUM_REJECT_REASONS]);

impl<T: Copy + Into<u64>> core::fmt::Display for RejectCounts<'_, T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let mut first = true;
        for r in RejectReason::ALL {
            let n: u64 = self.0[r as usize].into();
            if n > 0 {
                write!(f, "{}{} {n}", if first { "" } else { ", " }, r.name())?;
                first = false;
            }
        }
        if first {
            write!(f, "none")?;
        }
        Ok(())
    }
}

/// A rejected message, with what was wrong.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reject {
    VersionMismatch {
        got: u32,
        expected: u32,
    },
    LayoutMismatch {
        got: u64,
        expected: u64,
    },
    WrongKind {
        got: u32,
        expected: u32,
    },
    /// `field[index]` is NaN or infinite.
    NonFinite {
        field: &'static str,
        index: usize,
    },
    /// `field[index]` = `value` lies outside [`min`, `max`].
    OutOfRange {
        field: &'static str,
        index: usize,
        value: f64,
        min: f64,
        max: f64,
    },
    /// Sequence went backwards within a session (a replay or reordering).
    StaleSequence {
        got: u64,
        last: u64,
    },
    /// The same sequence number again.
    RepeatedSequence {
        seq: u64,
    },
    /// An enumerated field holds a value outside its set.
    BadEnum {
        field: &'static str,
        index: usize,
        value: u32,
    },
    /// A new session (another publisher, or a restart of the current one) while the current
    /// session is live: the receiver said it was heard recently
    /// ([`SeqTracker::set_current_live`]), so a second publisher cannot take over.
    ForeignSession {
        got: u64,
        current: u64,
    },
}

impl Reject {
    pub const fn reason(&self) -> RejectReason {
        match self {
            Reject::VersionMismatch { .. } => RejectReason::VersionMismatch,
            Reject::LayoutMismatch { .. } => RejectReason::LayoutMismatch,
            Reject::WrongKind { .. } => RejectReason::WrongKind,
            Reject::NonFinite { .. } => RejectReason::NonFinite,
            Reject::OutOfRange { .. } => RejectReason::OutOfRange,
            Reject::StaleSequence { .. } => RejectReason::StaleSequence,
            Reject::RepeatedSequence { .. } => RejectReason::RepeatedSequence,
            Reject::BadEnum { .. } => RejectReason::BadEnum,
            Reject::ForeignSession { .. } => RejectReason::ForeignSession,
        }
    }
}

impl core::fmt::Display for Reject {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            Reject::VersionMismatch { got, expected } => {
                write!(f, "schema version {got}, expected {expected}")
            }
            Reject::LayoutMismatch { got, expected } => {
                write!(f, "layout hash {got:#018x}, expected {expected:#018x}")
            }
            Reject::WrongKind { got, expected } => {
                write!(f, "message kind {got}, expected {expected}")
            }
            Reject::NonFinite { field, index } => write!(f, "{field}[{index}] is not finite"),
            Reject::OutOfRange {
                field,
                index,
                value,
                min,
                max,
            } => {
                write!(f, "{field}[{index}] = {value} outside [{min}, {max}]")
            }
            Reject::StaleSequence { got, last } => {
                write!(f, "sequence {got} is older than the last accepted {last}")
            }
            Reject::RepeatedSequence { seq } => write!(f, "sequence {seq} repeated"),
            Reject::BadEnum { field, index, value } => {
                write!(f, "{field}[{index}] = {value} is not a valid value")
            }
            Reject::ForeignSession { got, current } => {
                write!(f, "session {got:#018x} while session {current:#018x} is live")
            }
        }
    }
}

/// Content validation of one message (header and values; sequence progress is the
/// [`SeqTracker`]'s job because it needs the receiver's memory).
pub trait Validate {
    fn validate(&self) -> Result<(), Reject>;
}

/// Checks version, layout hash and kind.
pub fn validate_header(h: &Header, kind: MessageKind) -> Result<(), Reject> {
    if h.schema_version != SCHEMA_VERSION {
        return Err(Reject::VersionMismatch {
            got: h.schema_version,
            expected: SCHEMA_VERSION,
        });
    }
    if h.layout_hash != SCHEMA_LAYOUT_HASH {
        return Err(Reject::LayoutMismatch {
            got: h.layout_hash,
            expected: SCHEMA_LAYOUT_HASH,
        });
    }
    if h.kind != kind as u32 {
        return Err(Reject::WrongKind {
            got: h.kind,
            expected: kind as u32,
        });
    }
    Ok(())
}

fn finite<const N: usize>(field: &'static str, v: &[f32; N]) -> Result<(), Reject> {
    for (index, x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(Reject::NonFinite { field, index });
        }
    }
    Ok(())
}

fn finite64<const N: usize>(field: &'static str, v: &[f64; N]) -> Result<(), Reject> {
    for (index, x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(Reject::NonFinite { field, index });
        }
    }
    Ok(())
}

/// Each element finite and within its own [min, max].
fn within<const N: usize>(
    field: &'static str,
    v: &[f32; N],
    min: &[f32; N],
    max: &[f32; N],
) -> Result<(), Reject> {
    finite(field, v)?;
    for index in 0..N {
        let x = v[index];
        if x < min[index] || x > max[index] {
            return Err(Reject::OutOfRange {
                field,
                index,
                value: x as f64,
                min: min[index] as f64,
                max: max[index] as f64,
            });
        }
    }
    Ok(())
}

fn within_abs<const N: usize>(field: &'static str, v: &[f32; N], limit: &[f32; N]) -> Result<(), Reject> {
    let mut neg = *limit;
    for x in neg.iter_mut() {
        *x = -*x;
    }
    within(field, v, &neg, limit)
}

fn scalar(field: &'static str, x: f32, min: f32, max: f32) -> Result<(), Reject> {
    within(field, &[x], &[min], &[max])
}

const fn splat<const N: usize>(x: f32) -> [f32; N] {
    [x; N]
}

/// Margin beyond the joint range that a measured position may show (encoder offsets, impacts);
/// a reading beyond it is a sensor fault.
pub const JOINT_MEASURE_MARGIN: f32 = 0.3;
/// Implausible joint speed for a measurement, rad/s (about 3× the motor limit).
pub const DQ_MEASURE_MAX: f32 = 100.0;
/// The Go1 IMU's ranges: ±2000 °/s and ±16 g.
pub const GYRO_MAX: f32 = 35.0;
pub const ACCEL_MAX: f32 = 16.0 * 9.81;
pub const FOOT_FORCE_MAX: f32 = 5000.0;
pub const TEMPERATURE_RANGE: (f32, f32) = (-40.0, 150.0);
/// Operator command bounds.
pub const VX_MAX: f32 = 3.0;
pub const VY_MAX: f32 = 1.5;
pub const YAW_RATE_MAX: f32 = 4.0;
pub const GAIT_FREQ_RANGE: (f32, f32) = (1.0, 5.0);

impl Validate for LowState {
    fn validate(&self) -> Result<(), Reject> {
        validate_header(&self.header, MessageKind::LowState)?;
        if !self.tick_time_s.is_finite() {
            return Err(Reject::NonFinite {
                field: "tick_time_s",
                index: 0,
            });
        }
        let mut qmin = go1::JOINT_MIN;
        let mut qmax = go1::JOINT_MAX;
        for i in 0..NUM_JOINTS {
            qmin[i] -= JOINT_MEASURE_MARGIN;
            qmax[i] += JOINT_MEASURE_MARGIN;
        }
        within("q", &self.q, &qmin, &qmax)?;
        within_abs("dq", &self.dq, &splat(DQ_MEASURE_MAX))?;
        finite("ddq", &self.ddq)?;
        let mut tau = go1::TORQUE_LIMIT;
        for t in tau.iter_mut() {
            *t *= 1.5;
        }
        within_abs("tau_est", &self.tau_est, &tau)?;
        within(
            "temperature_c",
            &self.temperature_c,
            &splat(TEMPERATURE_RANGE.0),
            &splat(TEMPERATURE_RANGE.1),
        )?;
        within_abs("imu_quat", &self.imu_quat, &splat(1.01))?;
        let n2: f32 = self.imu_quat.iter().map(|x| x * x).sum();
        // Norm within ±2 % (squared, since core has no sqrt).
        scalar("imu_quat_norm_sq", n2, 0.98 * 0.98, 1.02 * 1.02)?;
        within_abs("imu_gyro", &self.imu_gyro, &splat(GYRO_MAX))?;
        within_abs("imu_accel", &self.imu_accel, &splat(ACCEL_MAX))?;
        within(
            "foot_force",
            &self.foot_force,
            &splat(-1.0),
            &splat(FOOT_FORCE_MAX),
        )?;
        Ok(())
    }
}

impl Validate for LowCmd {
    fn validate(&self) -> Result<(), Reject> {
        validate_header(&self.header, MessageKind::LowCmd)?;
        for (index, m) in self.mode.iter().enumerate() {
            if *m != motor_mode::DAMPING && *m != motor_mode::SERVO {
                return Err(Reject::BadEnum {
                    field: "mode",
                    index,
                    value: *m as u32,
                });
            }
        }
        within("q_des", &self.q_des, &go1::JOINT_MIN, &go1::JOINT_MAX)?;
        within_abs("dq_des", &self.dq_des, &go1::SPEED_LIMIT)?;
        within("kp", &self.kp, &splat(0.0), &splat(go1::KP_MAX))?;
        within("kd", &self.kd, &splat(0.0), &splat(go1::KD_MAX))?;
        within_abs("tau_ff", &self.tau_ff, &go1::TORQUE_LIMIT)?;
        Ok(())
    }
}

impl Validate for OperatorCmd {
    fn validate(&self) -> Result<(), Reject> {
        validate_header(&self.header, MessageKind::OperatorCmd)?;
        if !(operator_mode::STAND..=operator_mode::ESTOP).contains(&self.mode) {
            return Err(Reject::BadEnum {
                field: "mode",
                index: 0,
                value: self.mode,
            });
        }
        if self.fixed_gait > 1 {
            return Err(Reject::BadEnum {
                field: "fixed_gait",
                index: 0,
                value: self.fixed_gait,
            });
        }
        scalar("vx", self.vx, -VX_MAX, VX_MAX)?;
        scalar("vy", self.vy, -VY_MAX, VY_MAX)?;
        scalar("yaw_rate", self.yaw_rate, -YAW_RATE_MAX, YAW_RATE_MAX)?;
        finite("gait", &self.gait)?;
        for (index, g) in self.gait.iter().enumerate() {
            if !(0.0..1.0).contains(g) {
                return Err(Reject::OutOfRange {
                    field: "gait",
                    index,
                    value: *g as f64,
                    min: 0.0,
                    max: 1.0,
                });
            }
        }
        scalar(
            "gait_freq_hz",
            self.gait_freq_hz,
            GAIT_FREQ_RANGE.0,
            GAIT_FREQ_RANGE.1,
        )?;
        Ok(())
    }
}

impl Validate for SimTruth {
    fn validate(&self) -> Result<(), Reject> {
        validate_header(&self.header, MessageKind::SimTruth)?;
        finite64("base_pos", &self.base_pos)?;
        finite64("base_quat", &self.base_quat)?;
        finite64("base_lin_vel_world", &self.base_lin_vel_world)?;
        finite64("base_lin_vel_body", &self.base_lin_vel_body)?;
        finite64("base_ang_vel_body", &self.base_ang_vel_body)?;
        finite64("energy_j", &[self.energy_j, self.power_w])?;
        Ok(())
    }
}

impl Validate for Telemetry {
    fn validate(&self) -> Result<(), Reject> {
        validate_header(&self.header, MessageKind::Telemetry)?;
        finite("gait", &self.gait)?;
        finite("plan_action", &self.plan_action)?;
        Ok(())
    }
}

/// What a [`SeqTracker`] concluded about an accepted message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqEvent {
    /// The next message (or the first ever).
    InOrder,
    /// Accepted, but `missed` messages in between never arrived.
    Gap { missed: u64 },
    /// The publisher restarted (new session); tracking starts again.
    NewSession,
}

/// Sequence progress per publisher: strictly increasing within a session.
///
/// # Who may start a new session
///
/// A message of another session than the current one (the last accepted message's) means a
/// restarted publisher, or a second publisher on the same service. The tracker cannot tell
/// them apart; the receiver can, by time: it says each tick whether the current session is
/// still live ([`SeqTracker::set_current_live`], "heard recently" by the receiver's own
/// standard). While it is live, another session is refused ([`Reject::ForeignSession`]) and
/// the current one continues; once it is not, the next valid message of a new session is
/// accepted ([`SeqEvent::NewSession`]) and becomes the current one. The flag starts false and
/// a receiver that never sets it accepts every new session at once (a restart is always
/// followed).
///
/// The flag is the receiver's alone: the tracker does not change it, not even when it accepts
/// a new session, so the receiver should set it before each batch of messages.
#[derive(Debug, Clone, Copy, Default)]
pub struct SeqTracker {
    last: Option<(u64, u64)>,
    current_live: bool,
}

impl SeqTracker {
    pub const fn new() -> Self {
        SeqTracker {
            last: None,
            current_live: false,
        }
    }

    /// Whether the current session was heard recently (the receiver decides what recently
    /// means). True: a message of another session is rejected as [`Reject::ForeignSession`];
    /// false (the default): it is accepted as a restart.
    pub fn set_current_live(&mut self, live: bool) {
        self.current_live = live;
    }

    /// The flag [`SeqTracker::set_current_live`] set last.
    pub fn current_live(&self) -> bool {
        self.current_live
    }

    /// Accepts `h` if its sequence number moves forward within the current session, or if it
    /// starts a new session while the current one is not live; records it on success (a
    /// rejected header leaves the tracker as it was).
    pub fn check(&mut self, h: &Header) -> Result<SeqEvent, Reject> {
        let event = match self.last {
            None => SeqEvent::InOrder,
            Some((current, _)) if current != h.session && self.current_live => {
                return Err(Reject::ForeignSession {
                    got: h.session,
                    current,
                })
            }
            Some((session, _)) if session != h.session => SeqEvent::NewSession,
            Some((_, last)) if h.seq == last => return Err(Reject::RepeatedSequence { seq: h.seq }),
            Some((_, last)) if h.seq < last => return Err(Reject::StaleSequence { got: h.seq, last }),
            Some((_, last)) if h.seq == last + 1 => SeqEvent::InOrder,
            Some((_, last)) => SeqEvent::Gap {
                missed: h.seq - last - 1,
            },
        };
        self.last = Some((h.session, h.seq));
        Ok(event)
    }

    /// The last accepted (session, seq).
    pub fn last(&self) -> Option<(u64, u64)> {
        self.last
    }

    /// Forgets the current session (the liveness flag stays as the receiver set it): the next
    /// valid message is accepted whatever its session.
    pub fn reset(&mut self) {
        self.last = None;
    }
}

/// Validates content, then sequence progress (and who may start a new session, see
/// [`SeqTracker`]): the full acceptance test for a received message.
pub fn accept<M: Message + Validate>(msg: &M, seq: &mut SeqTracker) -> Result<SeqEvent, Reject> {
    msg.validate()?;
    seq.check(msg.header())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> LowState {
        let mut s = LowState::empty(7);
        s.q = [0.0, 0.9, -1.8, 0.0, 0.9, -1.8, 0.0, 0.9, -1.8, 0.0, 0.9, -1.8];
        s.temperature_c = [30.0; NUM_JOINTS];
        s.imu_accel = [0.0, 0.0, 9.81];
        s
    }

    fn cmd() -> LowCmd {
        let mut c = LowCmd::empty(3);
        c.mode = [motor_mode::SERVO; NUM_JOINTS];
        c.q_des = state().q;
        c.kp = [60.0; NUM_JOINTS];
        c.kd = [2.0; NUM_JOINTS];
        c
    }

    #[test]
    fn good_messages_pass() {
        assert_eq!(state().validate(), Ok(()));
        assert_eq!(cmd().validate(), Ok(()));
        assert_eq!(OperatorCmd::empty(1).validate(), Ok(()));
        assert_eq!(SimTruth::empty(1).validate(), Ok(()));
        assert_eq!(Telemetry::empty(1).validate(), Ok(()));
    }

    #[test]
    fn nan_and_infinity_are_non_finite() {
        let mut s = state();
        s.dq[4] = f32::NAN;
        assert_eq!(
            s.validate(),
            Err(Reject::NonFinite {
                field: "dq",
                index: 4
            })
        );
        let mut s = state();
        s.imu_gyro[2] = f32::INFINITY;
        assert_eq!(s.validate().unwrap_err().reason(), RejectReason::NonFinite);
        let mut c = cmd();
        c.tau_ff[11] = f32::NEG_INFINITY;
        assert_eq!(
            c.validate(),
            Err(Reject::NonFinite {
                field: "tau_ff",
                index: 11
            })
        );
        let mut o = OperatorCmd::empty(1);
        o.vx = f32::NAN;
        assert_eq!(o.validate().unwrap_err().reason(), RejectReason::NonFinite);
    }

    #[test]
    fn out_of_range_values_are_rejected_with_the_field() {
        let mut c = cmd();
        c.q_des[2] = -0.5; // calf above its −0.888 limit
        match c.validate() {
            Err(Reject::OutOfRange {
                field: "q_des",
                index: 2,
                ..
            }) => {}
            other => panic!("{other:?}"),
        }
        let mut c = cmd();
        c.tau_ff[0] = 40.0;
        assert_eq!(c.validate().unwrap_err().reason(), RejectReason::OutOfRange);
        let mut c = cmd();
        c.kp[5] = -1.0;
        assert_eq!(c.validate().unwrap_err().reason(), RejectReason::OutOfRange);
        let mut s = state();
        s.imu_quat = [0.5, 0.0, 0.0, 0.0];
        assert_eq!(s.validate().unwrap_err().reason(), RejectReason::OutOfRange);
        let mut o = OperatorCmd::empty(1);
        o.vx = 10.0;
        assert_eq!(o.validate().unwrap_err().reason(), RejectReason::OutOfRange);
        let mut o = OperatorCmd::empty(1);
        o.gait[1] = 1.0;
        assert_eq!(o.validate().unwrap_err().reason(), RejectReason::OutOfRange);
    }

    #[test]
    fn bad_enums_are_rejected() {
        let mut c = cmd();
        c.mode[7] = 0x07;
        assert_eq!(
            c.validate(),
            Err(Reject::BadEnum {
                field: "mode",
                index: 7,
                value: 7
            })
        );
        let mut o = OperatorCmd::empty(1);
        o.mode = 99;
        assert_eq!(o.validate().unwrap_err().reason(), RejectReason::BadEnum);
    }

    #[test]
    fn version_layout_and_kind_mismatches_have_their_own_reasons() {
        let mut s = state();
        s.header.schema_version = SCHEMA_VERSION + 1;
        assert_eq!(
            s.validate(),
            Err(Reject::VersionMismatch {
                got: SCHEMA_VERSION + 1,
                expected: SCHEMA_VERSION
            })
        );
        let mut s = state();
        s.header.layout_hash ^= 1;
        assert_eq!(s.validate().unwrap_err().reason(), RejectReason::LayoutMismatch);
        let mut s = state();
        s.header.kind = MessageKind::LowCmd as u32;
        assert_eq!(s.validate().unwrap_err().reason(), RejectReason::WrongKind);
    }

    #[test]
    fn sequence_must_move_forward_within_a_session() {
        let mut t = SeqTracker::new();
        let mut h = Header::new(MessageKind::LowState, 1);
        h.seq = 5;
        assert_eq!(t.check(&h), Ok(SeqEvent::InOrder));
        assert_eq!(t.check(&h), Err(Reject::RepeatedSequence { seq: 5 }));
        h.seq = 4;
        assert_eq!(t.check(&h), Err(Reject::StaleSequence { got: 4, last: 5 }));
        h.seq = 6;
        assert_eq!(t.check(&h), Ok(SeqEvent::InOrder));
        h.seq = 9;
        assert_eq!(t.check(&h), Ok(SeqEvent::Gap { missed: 2 }));
        // A restarted publisher starts again from 0 under a new session id.
        h.session = 2;
        h.seq = 0;
        assert_eq!(t.check(&h), Ok(SeqEvent::NewSession));
        assert_eq!(t.last(), Some((2, 0)));
    }

    #[test]
    fn a_second_session_is_refused_while_the_current_one_is_live() {
        extern crate std;
        use std::string::ToString;
        let mut t = SeqTracker::new();
        assert!(!t.current_live(), "off by default");
        let mut counts = [0u32; NUM_REJECT_REASONS];
        let mut a = state(); // session 7
        a.header.seq = 1;
        assert_eq!(accept(&a, &mut t), Ok(SeqEvent::InOrder));
        t.set_current_live(true);
        assert!(t.current_live());
        // Another publisher's valid state, whatever its sequence number: refused and counted.
        let mut b = state();
        b.header.session = 9;
        for seq in [0, 1, 2, 100] {
            b.header.seq = seq;
            let r = accept(&b, &mut t).unwrap_err();
            assert_eq!(r, Reject::ForeignSession { got: 9, current: 7 });
            counts[r.reason() as usize] += 1;
        }
        assert_eq!(RejectCounts(&counts).to_string(), "foreign_session 4");
        assert_eq!(
            t.last(),
            Some((7, 1)),
            "a refused session leaves the tracker alone"
        );
        // Content is still checked first: a bad message of another session keeps its reason.
        let mut bad = b;
        bad.dq[0] = f32::NAN;
        assert_eq!(
            accept(&bad, &mut t).unwrap_err().reason(),
            RejectReason::NonFinite
        );
        // The current session continues undisturbed.
        a.header.seq = 2;
        assert_eq!(accept(&a, &mut t), Ok(SeqEvent::InOrder));
        a.header.seq = 5;
        assert_eq!(accept(&a, &mut t), Ok(SeqEvent::Gap { missed: 2 }));
        a.header.seq = 5;
        assert_eq!(accept(&a, &mut t), Err(Reject::RepeatedSequence { seq: 5 }));

        // The current session went quiet: the newcomer is a restart and becomes current.
        t.set_current_live(false);
        b.header.seq = 3;
        assert_eq!(accept(&b, &mut t), Ok(SeqEvent::NewSession));
        assert_eq!(t.last(), Some((9, 3)));
        assert!(!t.current_live(), "only the receiver changes the flag");
        // Once the new one is live, the old session is the foreign one.
        t.set_current_live(true);
        a.header.seq = 6;
        assert_eq!(
            accept(&a, &mut t),
            Err(Reject::ForeignSession { got: 7, current: 9 })
        );
        b.header.seq = 4;
        assert_eq!(accept(&b, &mut t), Ok(SeqEvent::InOrder));
    }

    #[test]
    fn liveness_guards_only_an_existing_session() {
        // The first message ever: there is no current session to protect.
        let mut t = SeqTracker::new();
        t.set_current_live(true);
        let mut h = Header::new(MessageKind::LowState, 1);
        h.seq = 8;
        assert_eq!(t.check(&h), Ok(SeqEvent::InOrder));
        // After a reset neither.
        t.reset();
        h.session = 2;
        assert_eq!(t.check(&h), Ok(SeqEvent::InOrder));
        assert!(t.current_live(), "reset keeps the receiver's flag");
        // A tracker whose receiver never sets the flag follows every restart at once.
        let mut t = SeqTracker::default();
        for session in 1..5 {
            h.session = session;
            let expected = if session == 1 {
                SeqEvent::InOrder
            } else {
                SeqEvent::NewSession
            };
            assert_eq!(t.check(&h), Ok(expected));
        }
    }

    #[test]
    fn a_foreign_session_reject_names_both_sessions() {
        extern crate std;
        use std::string::ToString;
        let r = Reject::ForeignSession {
            got: 0xab,
            current: 0xcd,
        };
        assert_eq!(r.reason().name(), "foreign_session");
        assert_eq!(
            r.to_string(),
            "session 0x00000000000000ab while session 0x00000000000000cd is live"
        );
    }

    #[test]
    fn reject_counts_display_only_what_happened() {
        extern crate std;
        use std::string::ToString;
        let mut c = [0u32; NUM_REJECT_REASONS];
        assert_eq!(RejectCounts(&c).to_string(), "none");
        c[RejectReason::NonFinite as usize] = 2;
        c[RejectReason::StaleSequence as usize] = 1;
        assert_eq!(RejectCounts(&c).to_string(), "non_finite 2, stale_sequence 1");
    }

    #[test]
    fn reasons_index_the_telemetry_counters() {
        for (i, r) in RejectReason::ALL.iter().enumerate() {
            assert_eq!(*r as usize, i);
            assert!(!r.name().is_empty());
        }
    }
}
