//! Bytes in, a verdict out: the shared body of the `message_validation` fuzz target
//! (tools/fuzz) and of the bounded property tests in `fuzz_validation.rs`. Every `assert!` here is
//! an invariant of validation, so a violation is reported as a crash by the fuzzer and as a
//! failure by the tests; validation itself must never panic.
#![allow(dead_code)]

use gaitd_schema::validate::{accept, validate_header, SeqEvent};
use gaitd_schema::*;

/// Reads numbers in native byte order, as shared memory holds them, and zeros past the end of
/// the input. Safe by construction: every message field is a plain number or an array of them,
/// so building a message field by field reaches every bit pattern a peer could publish.
pub struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Reader { bytes, pos: 0 }
    }

    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        let start = self.pos.min(self.bytes.len());
        let end = (self.pos + N).min(self.bytes.len());
        out[..end - start].copy_from_slice(&self.bytes[start..end]);
        self.pos += N;
        out
    }

    pub fn read<T: Wire>(&mut self) -> T {
        T::read(self)
    }

    /// Bytes consumed so far (may exceed the input: the rest read as zeros).
    pub fn consumed(&self) -> usize {
        self.pos
    }
}

/// A value with a fixed wire form: read from bytes and written back.
pub trait Wire: Sized {
    fn read(r: &mut Reader) -> Self;
    fn write(&self, out: &mut Vec<u8>);
}

macro_rules! wire_numbers {
    ($($t:ty),*) => {$(
        impl Wire for $t {
            fn read(r: &mut Reader) -> Self {
                <$t>::from_ne_bytes(r.take())
            }
            fn write(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_ne_bytes());
            }
        }
    )*};
}
wire_numbers!(u8, u32, u64, i64, f32, f64);

impl<T: Wire, const N: usize> Wire for [T; N] {
    fn read(r: &mut Reader) -> Self {
        core::array::from_fn(|_| T::read(r))
    }
    fn write(&self, out: &mut Vec<u8>) {
        for x in self {
            x.write(out);
        }
    }
}

/// Field by field in declaration order; the offset check ties the reader to the real layout
/// (a field listed out of order or a new field fails on the first input, not silently).
macro_rules! wire_structs {
    ($($t:ident { $($f:ident),* $(,)? })*) => {$(
        impl Wire for $t {
            fn read(r: &mut Reader) -> Self {
                let base = r.consumed();
                $t {
                    $($f: {
                        assert_eq!(
                            r.consumed() - base,
                            core::mem::offset_of!($t, $f),
                            concat!("harness reads ", stringify!($t), ".", stringify!($f), " out of place")
                        );
                        r.read()
                    }),*
                }
            }
            fn write(&self, out: &mut Vec<u8>) {
                $(self.$f.write(out);)*
            }
        }
    )*};
}

wire_structs! {
    Header { schema_version, kind, layout_hash, session, seq, stamp_ns }
    LowState {
        header, tick_time_s, q, dq, ddq, tau_est, temperature_c, imu_quat, imu_gyro, imu_accel,
        foot_force, _reserved,
    }
    LowCmd { header, state_seq, mode, _pad, q_des, dq_des, kp, kd, tau_ff }
    OperatorCmd { header, mode, fixed_gait, vx, vy, yaw_rate, gait, gait_freq_hz, _pad }
    SimTruth {
        header, sim_time_s, base_pos, base_quat, base_lin_vel_world, base_lin_vel_body,
        base_ang_vel_body, energy_j, power_w, contact, fallen,
    }
    Telemetry {
        header, tick, deadline_ns, state_seq, wake_latency_ns, period_ns, compute_ns,
        state_to_cmd_ns, plan_ns, missed_deadlines, stale_state_ticks, rejects, _pad, controller_state,
        plan_iterations, gait, gait_freq_hz, plan_best_return, plan_mean_return, plan_fallback,
        loop_allocations, plan_action, plan_slack_ns, plan_budget, telemetry_dropped,
    }
}

pub fn to_bytes<T: Wire>(m: &T) -> Vec<u8> {
    let mut out = Vec::new();
    m.write(&mut out);
    out
}

pub fn from_bytes<T: Wire>(bytes: &[u8]) -> T {
    Reader::new(bytes).read()
}

/// A standing robot's state: valid.
pub fn valid_state(session: u64) -> LowState {
    let mut s = LowState::empty(session);
    s.q = [0.0, 0.9, -1.8, 0.0, 0.9, -1.8, 0.0, 0.9, -1.8, 0.0, 0.9, -1.8];
    s.temperature_c = [30.0; NUM_JOINTS];
    s.imu_accel = [0.0, 0.0, 9.81];
    s.foot_force = [30.0; NUM_LEGS];
    s
}

/// A servo command holding that pose: valid.
pub fn valid_cmd(session: u64) -> LowCmd {
    let mut c = LowCmd::empty(session);
    c.mode = [motor_mode::SERVO; NUM_JOINTS];
    c.q_des = valid_state(session).q;
    c.kp = [60.0; NUM_JOINTS];
    c.kd = [2.0; NUM_JOINTS];
    c
}

/// Walk forward: valid.
pub fn valid_operator(session: u64) -> OperatorCmd {
    let mut o = OperatorCmd::empty(session);
    o.mode = operator_mode::WALK;
    o.vx = 0.5;
    o
}

const KINDS: [MessageKind; 5] = [
    MessageKind::LowState,
    MessageKind::LowCmd,
    MessageKind::OperatorCmd,
    MessageKind::SimTruth,
    MessageKind::Telemetry,
];

/// What a reject must say about itself, whatever the input.
pub fn check_reject(e: &Reject) {
    assert!(!e.to_string().is_empty());
    assert!(RejectReason::ALL.contains(&e.reason()));
    match *e {
        Reject::NonFinite { field, .. } | Reject::BadEnum { field, .. } => assert!(!field.is_empty()),
        Reject::OutOfRange {
            field,
            value,
            min,
            max,
            ..
        } => {
            assert!(!field.is_empty());
            assert!(value.is_finite() && min.is_finite() && max.is_finite(), "{e}");
            // The reported value really is outside (half-open ranges reject their max).
            assert!(value <= min || value >= max, "{e}");
        }
        Reject::VersionMismatch { got, expected } => assert_ne!(got, expected),
        Reject::LayoutMismatch { got, expected } => assert_ne!(got, expected),
        Reject::WrongKind { got, expected } => assert_ne!(got, expected),
        Reject::StaleSequence { got, last } => assert!(got < last),
        Reject::RepeatedSequence { .. } => {}
        Reject::ForeignSession { got, current } => assert_ne!(got, current),
    }
}

/// Reads one `M` from `bytes` (with a correct header when `force_header`, so the fuzzer reaches
/// the value checks) and runs every check a receiver runs; returns the verdict of `accept` on a
/// fresh tracker.
pub fn check_message<M: Message + Validate + Wire>(
    bytes: &[u8],
    force_header: bool,
) -> Result<SeqEvent, Reject> {
    let mut m: M = from_bytes(bytes);
    if force_header {
        let h = m.header_mut();
        h.schema_version = SCHEMA_VERSION;
        h.layout_hash = SCHEMA_LAYOUT_HASH;
        h.kind = M::KIND as u32;
    }
    let verdict = m.validate();
    let header = validate_header(m.header(), M::KIND);
    match header {
        // The header is checked first: a bad header is the whole verdict.
        Err(e) => assert_eq!(verdict, Err(e)),
        Ok(()) => {
            for k in KINDS.into_iter().filter(|&k| k != M::KIND) {
                assert_eq!(
                    validate_header(m.header(), k),
                    Err(Reject::WrongKind {
                        got: M::KIND as u32,
                        expected: k as u32
                    })
                );
            }
        }
    }
    if force_header {
        assert_eq!(header, Ok(()));
    }
    if let Err(e) = &verdict {
        check_reject(e);
    }
    // Validation reads only the message: same bytes, same verdict.
    assert_eq!(m.validate(), verdict);
    let mut t = SeqTracker::new();
    let accepted = accept(&m, &mut t);
    match verdict {
        Ok(()) => {
            assert_eq!(accepted, Ok(SeqEvent::InOrder));
            assert_eq!(t.last(), Some((m.header().session, m.header().seq)));
        }
        Err(e) => {
            assert_eq!(accepted, Err(e));
            assert_eq!(t.last(), None);
        }
    }
    accepted
}

/// One step of a message stream: a valid state whose header moves as `bytes` say, received
/// while the receiver holds the current session live or not.
struct Step {
    session: u64,
    seq: u64,
    corrupt: bool,
    live: bool,
}

fn steps(bytes: &[u8]) -> Vec<Step> {
    let mut r = Reader::new(bytes);
    let mut seq = 0u64;
    let mut out = Vec::new();
    while r.consumed() < bytes.len() {
        let flags: u8 = r.read();
        seq = if flags & 2 != 0 {
            // Small moves (back, same, forward, gaps) are what matter; let one byte reach them.
            seq.wrapping_add(r.read::<u8>() as i8 as u64)
        } else {
            r.read()
        };
        out.push(Step {
            session: (flags & 1) as u64,
            seq,
            corrupt: flags & 4 != 0,
            live: flags & 8 != 0,
        });
    }
    out
}

/// Feeds a stream of states through one tracker and checks every verdict against the sequence
/// rules: strictly increasing within a session, another session refused while the current one
/// is live and anything goes after a session change otherwise, and a rejected message leaves
/// the tracker as it was.
pub fn check_stream(bytes: &[u8]) {
    let mut t = SeqTracker::new();
    for step in steps(bytes) {
        t.set_current_live(step.live);
        let mut s = valid_state(step.session);
        s.header.seq = step.seq;
        if step.corrupt {
            s.dq[3] = f32::NAN;
        }
        let before = t.last();
        let got = accept(&s, &mut t);
        if step.corrupt {
            assert_eq!(
                got,
                Err(Reject::NonFinite {
                    field: "dq",
                    index: 3
                })
            );
            assert_eq!(t.last(), before);
            continue;
        }
        let expected = match before {
            None => Ok(SeqEvent::InOrder),
            Some((current, _)) if current != step.session && step.live => Err(Reject::ForeignSession {
                got: step.session,
                current,
            }),
            Some((session, _)) if session != step.session => Ok(SeqEvent::NewSession),
            Some((_, last)) if step.seq == last => Err(Reject::RepeatedSequence { seq: last }),
            Some((_, last)) if step.seq < last => Err(Reject::StaleSequence { got: step.seq, last }),
            Some((_, last)) if step.seq - last == 1 => Ok(SeqEvent::InOrder),
            Some((_, last)) => Ok(SeqEvent::Gap {
                missed: step.seq - last - 1,
            }),
        };
        assert_eq!(got, expected, "after {before:?}");
        if let Err(e) = &got {
            check_reject(e);
        }
        let after = if got.is_ok() {
            Some((step.session, step.seq))
        } else {
            before
        };
        assert_eq!(t.last(), after);
    }
}

/// The fuzz target: the first byte chooses whether headers are forced valid, the rest is read
/// as each message type and as a stream of sequence steps.
pub fn check_bytes(data: &[u8]) {
    let Some((&flags, rest)) = data.split_first() else {
        return;
    };
    let force = flags & 1 != 0;
    let _ = check_message::<LowState>(rest, force);
    let _ = check_message::<LowCmd>(rest, force);
    let _ = check_message::<OperatorCmd>(rest, force);
    let _ = check_message::<SimTruth>(rest, force);
    let _ = check_message::<Telemetry>(rest, force);
    check_stream(rest);
}
