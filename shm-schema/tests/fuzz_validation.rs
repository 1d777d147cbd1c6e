//! The bounded, CI-sized version of the `message_validation` fuzz target (tools/fuzz): random
//! bytes never panic, and each kind of bad field, header or sequence gets its own reject.

mod fuzz_body;

use fuzz_body::{
    check_bytes, check_message, check_stream, from_bytes, to_bytes, valid_cmd, valid_operator, valid_state,
};
use gaitd_schema::validate::{
    accept, validate_header, SeqEvent, ACCEL_MAX, DQ_MEASURE_MAX, FOOT_FORCE_MAX, GYRO_MAX,
};
use gaitd_schema::*;
use proptest::prelude::*;

/// Fixed case counts keep the three fuzz_* test files well under 30 s of CI time together.
fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        ..ProptestConfig::default()
    }
}

/// One float field of a message and the range validation holds it to.
struct Field<M> {
    name: &'static str,
    len: usize,
    slot: fn(&mut M, usize) -> &mut f32,
    /// Inclusive bounds of element `i`; `None`: any finite value.
    range: Option<fn(usize) -> (f32, f32)>,
    /// The upper bound itself is refused (the gait offsets live in [0, 1)).
    max_exclusive: bool,
}

fn sym(limit: f32) -> (f32, f32) {
    (-limit, limit)
}

fn state_fields() -> Vec<Field<LowState>> {
    vec![
        Field {
            name: "q",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.q[i],
            range: Some(|i| {
                let m = validate::JOINT_MEASURE_MARGIN;
                (go1::JOINT_MIN[i] - m, go1::JOINT_MAX[i] + m)
            }),
            max_exclusive: false,
        },
        Field {
            name: "dq",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.dq[i],
            range: Some(|_| sym(DQ_MEASURE_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "ddq",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.ddq[i],
            range: None,
            max_exclusive: false,
        },
        Field {
            name: "tau_est",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.tau_est[i],
            range: Some(|i| sym(go1::TORQUE_LIMIT[i] * 1.5)),
            max_exclusive: false,
        },
        Field {
            name: "temperature_c",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.temperature_c[i],
            range: Some(|_| validate::TEMPERATURE_RANGE),
            max_exclusive: false,
        },
        Field {
            name: "imu_gyro",
            len: 3,
            slot: |m, i| &mut m.imu_gyro[i],
            range: Some(|_| sym(GYRO_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "imu_accel",
            len: 3,
            slot: |m, i| &mut m.imu_accel[i],
            range: Some(|_| sym(ACCEL_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "foot_force",
            len: NUM_LEGS,
            slot: |m, i| &mut m.foot_force[i],
            range: Some(|_| (-1.0, FOOT_FORCE_MAX)),
            max_exclusive: false,
        },
    ]
}

fn cmd_fields() -> Vec<Field<LowCmd>> {
    vec![
        Field {
            name: "q_des",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.q_des[i],
            range: Some(|i| (go1::JOINT_MIN[i], go1::JOINT_MAX[i])),
            max_exclusive: false,
        },
        Field {
            name: "dq_des",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.dq_des[i],
            range: Some(|i| sym(go1::SPEED_LIMIT[i])),
            max_exclusive: false,
        },
        Field {
            name: "kp",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.kp[i],
            range: Some(|_| (0.0, go1::KP_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "kd",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.kd[i],
            range: Some(|_| (0.0, go1::KD_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "tau_ff",
            len: NUM_JOINTS,
            slot: |m, i| &mut m.tau_ff[i],
            range: Some(|i| sym(go1::TORQUE_LIMIT[i])),
            max_exclusive: false,
        },
    ]
}

fn operator_fields() -> Vec<Field<OperatorCmd>> {
    vec![
        Field {
            name: "vx",
            len: 1,
            slot: |m, _| &mut m.vx,
            range: Some(|_| sym(validate::VX_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "vy",
            len: 1,
            slot: |m, _| &mut m.vy,
            range: Some(|_| sym(validate::VY_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "yaw_rate",
            len: 1,
            slot: |m, _| &mut m.yaw_rate,
            range: Some(|_| sym(validate::YAW_RATE_MAX)),
            max_exclusive: false,
        },
        Field {
            name: "gait",
            len: 3,
            slot: |m, i| &mut m.gait[i],
            range: Some(|_| (0.0, 1.0)),
            max_exclusive: true,
        },
        Field {
            name: "gait_freq_hz",
            len: 1,
            slot: |m, _| &mut m.gait_freq_hz,
            range: Some(|_| validate::GAIT_FREQ_RANGE),
            max_exclusive: false,
        },
    ]
}

fn non_finite() -> impl Strategy<Value = f32> {
    prop_oneof![
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        // Any NaN payload, either sign.
        (any::<bool>(), 1u32..(1 << 23))
            .prop_map(|(neg, m)| f32::from_bits(((neg as u32) << 31) | 0x7f80_0000 | m)),
    ]
}

/// A value strictly beyond `bound` in direction `dir` (±1), from just past it to far out.
fn beyond(bound: f32, dir: f32, how_far: f32) -> f32 {
    let step = (bound.abs() * 1e-3).max(1e-3);
    let v = bound + dir * step * (1.0 + how_far);
    assert!(if dir > 0.0 { v > bound } else { v < bound });
    v
}

/// Sets one element of one field to `f(range)` in a valid message and returns the verdict.
fn with_field<M: Message + Validate>(
    base: M,
    field: &Field<M>,
    index: usize,
    value: f32,
) -> Result<(), Reject> {
    let mut m = base;
    *(field.slot)(&mut m, index) = value;
    m.validate()
}

fn check_non_finite<M: Message + Validate>(base: M, fields: &[Field<M>], pick: usize, index: usize, v: f32) {
    let f = &fields[pick % fields.len()];
    let index = index % f.len;
    assert_eq!(
        with_field(base, f, index, v),
        Err(Reject::NonFinite { field: f.name, index }),
        "{}[{index}] = {v}",
        f.name
    );
}

/// Out of range: the reject names the field, the index and the value; exactly on an inclusive
/// bound or anywhere inside: accepted.
fn check_range<M: Message + Validate>(
    base: M,
    fields: &[Field<M>],
    pick: usize,
    index: usize,
    u: f32,
    far: f32,
    up: bool,
) {
    let ranged: Vec<&Field<M>> = fields.iter().filter(|f| f.range.is_some()).collect();
    let f = ranged[pick % ranged.len()];
    let index = index % f.len;
    let (lo, hi) = (f.range.unwrap())(index);
    let v = if up {
        beyond(hi, 1.0, far)
    } else {
        beyond(lo, -1.0, far)
    };
    match with_field(base, f, index, v) {
        Err(Reject::OutOfRange {
            field,
            index: i,
            value,
            min,
            max,
        }) => {
            assert_eq!((field, i), (f.name, index));
            assert_eq!((value, min, max), (v as f64, lo as f64, hi as f64));
        }
        other => panic!("{}[{index}] = {v} outside [{lo}, {hi}]: {other:?}", f.name),
    }
    assert_eq!(
        with_field(base, f, index, lo),
        Ok(()),
        "{}[{index}] = min {lo}",
        f.name
    );
    let top = if f.max_exclusive {
        f32::from_bits(hi.to_bits() - 1)
    } else {
        hi
    };
    assert_eq!(
        with_field(base, f, index, top),
        Ok(()),
        "{}[{index}] = max {top}",
        f.name
    );
    let inside = (lo + u * (top - lo)).clamp(lo, top);
    assert_eq!(
        with_field(base, f, index, inside),
        Ok(()),
        "{}[{index}] = {inside}",
        f.name
    );
    if f.max_exclusive {
        assert_eq!(
            with_field(base, f, index, hi).unwrap_err().reason(),
            RejectReason::OutOfRange
        );
    }
}

/// Fills every ranged field from unit floats (quaternion apart: it has a norm rule).
fn fill<M: Message>(mut m: M, fields: &[Field<M>], units: &[f32]) -> M {
    let mut u = units.iter().cycle();
    for f in fields {
        for i in 0..f.len {
            let x = *u.next().unwrap();
            *(f.slot)(&mut m, i) = match f.range {
                Some(r) => {
                    let (lo, hi) = r(i);
                    let top = if f.max_exclusive {
                        f32::from_bits(hi.to_bits() - 1)
                    } else {
                        hi
                    };
                    (lo + x * (top - lo)).clamp(lo, top)
                }
                None => (x - 0.5) * 1e4,
            };
        }
    }
    m
}

fn random_state(units: &[f32], quat: [f32; 4]) -> LowState {
    let mut s = fill(valid_state(1), &state_fields(), units);
    let n = quat.iter().map(|x| x * x).sum::<f32>().sqrt();
    s.imu_quat = if n > 0.1 {
        quat.map(|x| x / n)
    } else {
        [1.0, 0.0, 0.0, 0.0]
    };
    s
}

#[test]
fn valid_messages_round_trip_through_bytes_and_pass() {
    let s = valid_state(3);
    let c = valid_cmd(3);
    let o = valid_operator(3);
    let t = Telemetry::empty(3);
    let st = SimTruth::empty(3);
    assert_eq!(to_bytes(&s).len(), core::mem::size_of::<LowState>());
    assert_eq!(to_bytes(&c).len(), core::mem::size_of::<LowCmd>());
    assert_eq!(to_bytes(&o).len(), core::mem::size_of::<OperatorCmd>());
    assert_eq!(to_bytes(&t).len(), core::mem::size_of::<Telemetry>());
    assert_eq!(to_bytes(&st).len(), core::mem::size_of::<SimTruth>());
    assert_eq!(from_bytes::<LowState>(&to_bytes(&s)), s);
    assert_eq!(from_bytes::<LowCmd>(&to_bytes(&c)), c);
    assert_eq!(from_bytes::<OperatorCmd>(&to_bytes(&o)), o);
    assert_eq!(from_bytes::<Telemetry>(&to_bytes(&t)), t);
    assert_eq!(from_bytes::<SimTruth>(&to_bytes(&st)), st);
    assert_eq!(
        check_message::<LowState>(&to_bytes(&s), false),
        Ok(SeqEvent::InOrder)
    );
    assert_eq!(
        check_message::<LowCmd>(&to_bytes(&c), false),
        Ok(SeqEvent::InOrder)
    );
    assert_eq!(
        check_message::<OperatorCmd>(&to_bytes(&o), false),
        Ok(SeqEvent::InOrder)
    );
    assert_eq!(
        check_message::<Telemetry>(&to_bytes(&t), false),
        Ok(SeqEvent::InOrder)
    );
    assert_eq!(
        check_message::<SimTruth>(&to_bytes(&st), false),
        Ok(SeqEvent::InOrder)
    );
    // Too short: the rest reads as zeros, so the header (version 0) is refused.
    assert_eq!(
        check_message::<LowState>(&[], false).unwrap_err().reason(),
        RejectReason::VersionMismatch
    );
}

proptest! {
    #![proptest_config(config(1024))]

    #[test]
    fn random_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..800)) {
        check_bytes(&data);
    }

    #[test]
    fn random_values_behind_a_valid_header_never_panic(
        body in prop::collection::vec(any::<u8>(), 0..400),
    ) {
        let mut data = vec![1u8];
        data.extend_from_slice(&body);
        check_bytes(&data);
    }

    #[test]
    fn random_streams_follow_the_sequence_rules(data in prop::collection::vec(any::<u8>(), 0..600)) {
        check_stream(&data);
    }

    #[test]
    fn one_corrupted_byte_in_a_valid_message_is_caught_or_harmless(
        offset in 0usize..core::mem::size_of::<LowState>(),
        byte in any::<u8>(),
    ) {
        let mut bytes = to_bytes(&valid_state(1));
        prop_assume!(bytes[offset] != byte);
        bytes[offset] = byte;
        let verdict = check_message::<LowState>(&bytes, false);
        // The header's first 16 bytes are version, kind and layout hash: each has its reason.
        let reason = verdict.err().map(|e| e.reason());
        match offset {
            0..=3 => prop_assert_eq!(reason, Some(RejectReason::VersionMismatch)),
            4..=7 => prop_assert_eq!(reason, Some(RejectReason::WrongKind)),
            8..=15 => prop_assert_eq!(reason, Some(RejectReason::LayoutMismatch)),
            // Session, seq and stamp may hold any value.
            16..=39 => prop_assert_eq!(reason, None),
            _ => {}
        }
    }

    #[test]
    fn non_finite_values_are_named(pick in 0usize..16, index in 0usize..16, v in non_finite()) {
        check_non_finite(valid_state(1), &state_fields(), pick, index, v);
        check_non_finite(valid_cmd(1), &cmd_fields(), pick, index, v);
        check_non_finite(valid_operator(1), &operator_fields(), pick, index, v);
        let mut s = valid_state(1);
        s.tick_time_s = v as f64;
        prop_assert_eq!(s.validate(), Err(Reject::NonFinite { field: "tick_time_s", index: 0 }));
    }

    #[test]
    fn out_of_range_values_are_named_and_bounds_are_inclusive(
        pick in 0usize..16,
        index in 0usize..16,
        u in 0.0f32..=1.0,
        far in prop_oneof![Just(0.0f32), 0.0f32..1.0, 1.0f32..1e6],
        up in any::<bool>(),
    ) {
        check_range(valid_state(1), &state_fields(), pick, index, u, far, up);
        check_range(valid_cmd(1), &cmd_fields(), pick, index, u, far, up);
        check_range(valid_operator(1), &operator_fields(), pick, index, u, far, up);
    }

    #[test]
    fn quaternions_far_from_unit_norm_are_refused(quat in prop::array::uniform4(-1.0f32..=1.0)) {
        let mut s = valid_state(1);
        s.imu_quat = quat;
        let n2: f32 = quat.iter().map(|x| x * x).sum();
        let verdict = s.validate();
        if (0.98f32 * 0.98..=1.02f32 * 1.02).contains(&n2) {
            prop_assert_eq!(verdict, Ok(()));
        } else {
            prop_assert!(
                matches!(verdict, Err(Reject::OutOfRange { field: "imu_quat_norm_sq", .. })),
                "{:?}", verdict
            );
        }
    }

    #[test]
    fn bad_enums_are_named(
        index in 0usize..NUM_JOINTS,
        motor in any::<u8>().prop_filter("not a motor mode", |m| *m != motor_mode::DAMPING && *m != motor_mode::SERVO),
        mode in any::<u32>().prop_filter("not an operator mode", |m| !(operator_mode::STAND..=operator_mode::ESTOP).contains(m)),
        fixed in 2u32..,
    ) {
        let mut c = valid_cmd(1);
        c.mode[index] = motor;
        prop_assert_eq!(c.validate(), Err(Reject::BadEnum { field: "mode", index, value: motor as u32 }));
        let mut o = valid_operator(1);
        o.mode = mode;
        prop_assert_eq!(o.validate(), Err(Reject::BadEnum { field: "mode", index: 0, value: mode }));
        let mut o = valid_operator(1);
        o.fixed_gait = fixed;
        prop_assert_eq!(o.validate(), Err(Reject::BadEnum { field: "fixed_gait", index: 0, value: fixed }));
    }

    #[test]
    fn header_mismatches_have_their_own_reasons(
        version in any::<u32>().prop_filter("another version", |v| *v != SCHEMA_VERSION),
        hash in any::<u64>().prop_filter("another layout", |h| *h != SCHEMA_LAYOUT_HASH),
        kind in any::<u32>(),
        which in 0usize..5,
    ) {
        fn check<M: Message + Validate>(mut m: M, version: u32, hash: u64, kind: u32) {
            let good = *m.header();
            m.header_mut().schema_version = version;
            assert_eq!(m.validate(), Err(Reject::VersionMismatch { got: version, expected: SCHEMA_VERSION }));
            *m.header_mut() = good;
            m.header_mut().layout_hash = hash;
            assert_eq!(m.validate(), Err(Reject::LayoutMismatch { got: hash, expected: SCHEMA_LAYOUT_HASH }));
            *m.header_mut() = good;
            m.header_mut().kind = kind;
            let expected = if kind == M::KIND as u32 {
                Ok(())
            } else {
                Err(Reject::WrongKind { got: kind, expected: M::KIND as u32 })
            };
            assert_eq!(m.validate(), expected);
            assert_eq!(validate_header(m.header(), M::KIND), expected);
        }
        match which {
            0 => check(valid_state(1), version, hash, kind),
            1 => check(valid_cmd(1), version, hash, kind),
            2 => check(valid_operator(1), version, hash, kind),
            3 => check(Telemetry::empty(1), version, hash, kind),
            _ => check(SimTruth::empty(1), version, hash, kind),
        }
    }

    /// Any valid state with an increasing seq is accepted (gaps counted); replaying an older seq
    /// is stale, the last one again is repeated, and neither disturbs the tracker.
    #[test]
    fn increasing_sequences_are_accepted_and_replays_refused(
        msgs in prop::collection::vec(
            (prop::collection::vec(0.0f32..=1.0, 70), prop::array::uniform4(-1.0f32..=1.0), 1u64..1000),
            1..12,
        ),
        start in any::<u64>().prop_map(|s| s >> 1),
        replay in any::<prop::sample::Index>(),
    ) {
        let mut t = SeqTracker::new();
        let mut seq = start;
        let mut accepted = Vec::new();
        for (i, (units, quat, step)) in msgs.iter().enumerate() {
            let mut s = random_state(units, *quat);
            prop_assert_eq!(s.validate(), Ok(()));
            seq += step;
            s.header.seq = seq;
            let expected = if i == 0 || *step == 1 { SeqEvent::InOrder } else { SeqEvent::Gap { missed: step - 1 } };
            prop_assert_eq!(accept(&s, &mut t), Ok(expected));
            accepted.push(s);
        }
        let last = *accepted.last().unwrap();
        prop_assert_eq!(accept(&last, &mut t), Err(Reject::RepeatedSequence { seq }));
        let mut old = *replay.get(&accepted);
        if old.header.seq == seq {
            old.header.seq -= 1;
        }
        prop_assert_eq!(accept(&old, &mut t), Err(Reject::StaleSequence { got: old.header.seq, last: seq }));
        prop_assert_eq!(t.last(), Some((1, seq)));
        let mut next = last;
        next.header.seq = seq + 1;
        prop_assert_eq!(accept(&next, &mut t), Ok(SeqEvent::InOrder));
        // A restarted publisher (new session) may start again from any seq.
        next.header.session = 2;
        next.header.seq = 0;
        prop_assert_eq!(accept(&next, &mut t), Ok(SeqEvent::NewSession));
        // While that one is live, a second publisher's session is refused and changes nothing.
        t.set_current_live(true);
        let mut other = next;
        other.header.session = 3;
        other.header.seq = seq;
        prop_assert_eq!(accept(&other, &mut t), Err(Reject::ForeignSession { got: 3, current: 2 }));
        prop_assert_eq!(t.last(), Some((2, 0)));
    }

    #[test]
    fn valid_commands_of_any_value_are_accepted(
        units in prop::collection::vec(0.0f32..=1.0, 60),
        modes in prop::array::uniform12(prop_oneof![Just(motor_mode::DAMPING), Just(motor_mode::SERVO)]),
        op_units in prop::collection::vec(0.0f32..=1.0, 7),
        op_mode in operator_mode::STAND..=operator_mode::ESTOP,
        fixed in 0u32..=1,
    ) {
        let mut c = fill(valid_cmd(1), &cmd_fields(), &units);
        c.mode = modes;
        prop_assert_eq!(check_message::<LowCmd>(&to_bytes(&c), false), Ok(SeqEvent::InOrder));
        let mut o = fill(valid_operator(1), &operator_fields(), &op_units);
        o.mode = op_mode;
        o.fixed_gait = fixed;
        prop_assert_eq!(check_message::<OperatorCmd>(&to_bytes(&o), false), Ok(SeqEvent::InOrder));
    }
}
