//! The observation layout shared by the daemon, the planner and the training tools: one frame of
//! `OBS_DIM` floats, `HISTORY` frames per policy input. Legs and joints are in Unitree order
//! (FR, FL, RR, RL × hip, thigh, calf).

use core::f32::consts::TAU;
use core::ops::Range;

use gaitd_schema::layout::{fnv1a, FNV1A_OFFSET};
/// Joints and legs of the robot: the wire schema's counts (Unitree order).
pub use gaitd_schema::{NUM_JOINTS, NUM_LEGS};

/// Floats in one observation frame.
pub const OBS_DIM: usize = 73;
/// Frames in the policy's input (oldest first).
pub const HISTORY: usize = 30;
/// One action per joint.
pub const ACTION_DIM: usize = NUM_JOINTS;
/// Walk These Ways gait vector (θ1, θ2, θ3).
pub const GAIT_DIM: usize = 3;
/// The estimated body-frame linear velocity (vx, vy, vz).
pub const LIN_VEL_DIM: usize = 3;

/// One named slice of the observation frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsField {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
}

/// Fields in a frame.
const NUM_FIELDS: usize = 13;

const SPEC: [(&str, usize); NUM_FIELDS] = [
    ("projected_gravity", 3),
    ("base_ang_vel", 3),
    ("base_lin_vel", LIN_VEL_DIM),
    ("command", 3),
    ("gait", GAIT_DIM),
    ("gait_freq", 1),
    ("gait_duty", 1),
    ("clock_sin", NUM_LEGS),
    ("clock_cos", NUM_LEGS),
    ("joint_pos", NUM_JOINTS),
    ("joint_vel", NUM_JOINTS),
    ("action", ACTION_DIM),
    ("last_action", ACTION_DIM),
];

const fn with_offsets(spec: [(&'static str, usize); NUM_FIELDS]) -> [ObsField; NUM_FIELDS] {
    let mut out = [ObsField {
        name: "",
        offset: 0,
        size: 0,
    }; NUM_FIELDS];
    let mut offset = 0;
    let mut i = 0;
    while i < spec.len() {
        out[i] = ObsField {
            name: spec[i].0,
            offset,
            size: spec[i].1,
        };
        offset += spec[i].1;
        i += 1;
    }
    out
}

/// The fields of one frame, in order.
pub const FIELDS: [ObsField; NUM_FIELDS] = with_offsets(SPEC);

/// Each field's range in the frame.
pub mod slot {
    use super::FIELDS;
    use core::ops::Range;

    const fn range(i: usize) -> Range<usize> {
        FIELDS[i].offset..FIELDS[i].offset + FIELDS[i].size
    }

    /// R(q)ᵀ·(0, 0, −1): gravity direction in the body frame.
    pub const PROJECTED_GRAVITY: Range<usize> = range(0);
    /// Gyro, rad/s, body frame.
    pub const BASE_ANG_VEL: Range<usize> = range(1);
    /// Body-frame linear velocity (m/s) as the estimator infers it from the history; no sensor
    /// measures it, so `build` writes 0 and the estimator fills it in.
    pub const BASE_LIN_VEL: Range<usize> = range(2);
    /// (vx, vy, yaw_rate).
    pub const COMMAND: Range<usize> = range(3);
    /// (θ1, θ2, θ3).
    pub const GAIT: Range<usize> = range(4);
    pub const GAIT_FREQ: Range<usize> = range(5);
    pub const GAIT_DUTY: Range<usize> = range(6);
    /// sin(2π·leg phase), FR, FL, RR, RL.
    pub const CLOCK_SIN: Range<usize> = range(7);
    pub const CLOCK_COS: Range<usize> = range(8);
    /// q − q_nominal.
    pub const JOINT_POS: Range<usize> = range(9);
    pub const JOINT_VEL: Range<usize> = range(10);
    /// a_{t−1}.
    pub const ACTION: Range<usize> = range(11);
    /// a_{t−2}.
    pub const LAST_ACTION: Range<usize> = range(12);

    /// The physical slots, which the dynamics model predicts (two runs of the frame). The
    /// planner grounds every other slot from what it knows (command, gait, clock, actions),
    /// so it reads only these of the model's outputs.
    pub const PREDICTED: [Range<usize>; 2] = [
        PROJECTED_GRAVITY.start..BASE_LIN_VEL.end,
        JOINT_POS.start..JOINT_VEL.end,
    ];
    /// How many values `PREDICTED` covers.
    pub const PREDICTED_LEN: usize =
        (PREDICTED[0].end - PREDICTED[0].start) + (PREDICTED[1].end - PREDICTED[1].start);
}

/// FNV-1a 64 ([`gaitd_schema::layout::fnv1a`]) over each field's name bytes and size (u32 LE),
/// then `history` (u32 LE).
pub const fn layout_hash(fields: &[ObsField], history: usize) -> u64 {
    let mut h = FNV1A_OFFSET;
    let mut i = 0;
    while i < fields.len() {
        h = fnv1a(h, fields[i].name.as_bytes());
        h = fnv1a(h, &(fields[i].size as u32).to_le_bytes());
        i += 1;
    }
    fnv1a(h, &(history as u32).to_le_bytes())
}

/// The hash of this build's layout; weights record it and are refused when it differs.
pub const OBS_LAYOUT_HASH: u64 = layout_hash(&FIELDS, HISTORY);

/// `x` mod 1 in [0, 1). A non-finite `x` gives 0 so a phase can never become NaN.
pub fn wrap01(x: f32) -> f32 {
    let r = x - x.floor();
    // x − floor(x) rounds to 1.0 for tiny negative x.
    if (0.0..1.0).contains(&r) {
        r
    } else {
        0.0
    }
}

/// `d` wrapped to [−0.5, 0.5): the shortest signed step on the unit circle.
pub fn wrap_half(d: f32) -> f32 {
    // wrap01 is < 1 and the subtraction is exact (Sterbenz) or rounds towards −0.5.
    wrap01(d + 0.5) - 0.5
}

/// Per-leg phase offsets of a gait vector, Unitree order (FR, FL, RR, RL), each in [0, 1).
pub fn leg_offsets(theta: [f32; GAIT_DIM]) -> [f32; NUM_LEGS] {
    let [t1, t2, t3] = theta;
    [wrap01(t2), wrap01(t1 + t2 + t3), wrap01(t1), wrap01(t3)]
}

/// What one frame is built from.
#[derive(Debug, Clone, Copy)]
pub struct ObsInputs<'a> {
    /// Joint positions, rad.
    pub q: &'a [f32; NUM_JOINTS],
    /// Joint velocities, rad/s.
    pub dq: &'a [f32; NUM_JOINTS],
    /// Body→world orientation (w, x, y, z); need not be normalised.
    pub imu_quat: [f32; 4],
    /// Body angular velocity, rad/s.
    pub gyro: [f32; 3],
    /// (vx, vy, yaw_rate).
    pub command: [f32; 3],
    /// (θ1, θ2, θ3).
    pub gait: [f32; GAIT_DIM],
    pub gait_freq_hz: f32,
    pub gait_duty: f32,
    /// Global gait-clock phase in [0, 1).
    pub clock_phase: f32,
    pub q_nominal: &'a [f32; NUM_JOINTS],
    /// a_{t−1}.
    pub action: &'a [f32; ACTION_DIM],
    /// a_{t−2}.
    pub last_action: &'a [f32; ACTION_DIM],
}

/// Gravity direction in the body frame, R(q)ᵀ·(0, 0, −1), from a body→world quaternion
/// (w, x, y, z). A zero or non-finite quaternion gives (0, 0, −1).
pub fn projected_gravity(quat: [f32; 4]) -> [f32; 3] {
    let n2: f32 = quat.iter().map(|c| c * c).sum();
    if !n2.is_finite() || n2 < 1e-12 {
        return [0.0, 0.0, -1.0];
    }
    let inv = 1.0 / n2.sqrt();
    let [w, x, y, z] = quat.map(|c| c * inv);
    // Minus the third row of R: Rᵀ·e_z picks R's bottom row.
    [
        -2.0 * (x * z - w * y),
        -2.0 * (y * z + w * x),
        -(1.0 - 2.0 * (x * x + y * y)),
    ]
}

/// Builds one observation frame (the estimated velocity slot 0: the estimator fills it). Every non-finite input value (and any value that overflows)
/// is written as 0, so `out` is always finite; a bad quaternion gives gravity (0, 0, −1).
/// Does not allocate.
pub fn build(out: &mut [f32; OBS_DIM], inp: &ObsInputs) {
    out[slot::PROJECTED_GRAVITY].copy_from_slice(&projected_gravity(inp.imu_quat));
    out[slot::BASE_ANG_VEL].copy_from_slice(&inp.gyro);
    out[slot::BASE_LIN_VEL].fill(0.0);
    out[slot::COMMAND].copy_from_slice(&inp.command);
    out[slot::GAIT].copy_from_slice(&inp.gait);
    out[slot::GAIT_FREQ.start] = inp.gait_freq_hz;
    out[slot::GAIT_DUTY.start] = inp.gait_duty;
    set_clock(out, inp.clock_phase, inp.gait);
    for (o, (q, qn)) in out[slot::JOINT_POS]
        .iter_mut()
        .zip(inp.q.iter().zip(inp.q_nominal))
    {
        *o = q - qn;
    }
    out[slot::JOINT_VEL].copy_from_slice(inp.dq);
    out[slot::ACTION].copy_from_slice(inp.action);
    out[slot::LAST_ACTION].copy_from_slice(inp.last_action);
    for v in out.iter_mut() {
        if !v.is_finite() {
            *v = 0.0;
        }
    }
}

/// Writes only the clock slots: sin/cos(2π·wrap01(clock_phase + offset)) per leg. Non-finite
/// phase or gait values count as 0. Panics if `out` is shorter than `OBS_DIM`.
pub fn set_clock(out: &mut [f32], clock_phase: f32, gait: [f32; GAIT_DIM]) {
    let finite = |x: f32| if x.is_finite() { x } else { 0.0 };
    let phase = wrap01(finite(clock_phase));
    let offsets = leg_offsets(gait.map(finite));
    let (sin, cos) = out[slot::CLOCK_SIN.start..slot::CLOCK_COS.end].split_at_mut(NUM_LEGS);
    for i in 0..NUM_LEGS {
        let (s, c) = (TAU * wrap01(phase + offsets[i])).sin_cos();
        sin[i] = s;
        cos[i] = c;
    }
}

/// Grounds a frame the planner's dynamics predicts in a rollout: writes the slots the planner
/// knows instead of predicting them (the dynamics predicts only [`slot::PREDICTED`]; command,
/// frequency and duty stay as the rollout copied them from the real frame). With
/// `gait = Some((clock_phase, g))`, before the dynamics reads the frame at a step: the gait
/// slot ← `g` and the clock slots for `clock_phase` and `g` ([`set_clock`]). With
/// `actions = Some((a, a_prev))`, after the dynamics advanced it: `action` ← `a` and
/// `last_action` ← `a_prev`. Does not allocate; panics if `frame` is shorter than `OBS_DIM`
/// or an action is not `ACTION_DIM` long.
#[inline]
pub fn ground(frame: &mut [f32], gait: Option<(f32, [f32; GAIT_DIM])>, actions: Option<(&[f32], &[f32])>) {
    if let Some((clock_phase, g)) = gait {
        frame[slot::GAIT].copy_from_slice(&g);
        set_clock(frame, clock_phase, g);
    }
    if let Some((a, a_prev)) = actions {
        frame[slot::ACTION].copy_from_slice(a);
        frame[slot::LAST_ACTION].copy_from_slice(a_prev);
    }
}

/// The range of the field called `name`, if there is one.
pub fn field(name: &str) -> Option<Range<usize>> {
    FIELDS
        .iter()
        .find(|f| f.name == name)
        .map(|f| f.offset..f.offset + f.size)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn standing_inputs<'a>(
        q: &'a [f32; NUM_JOINTS],
        zeros: &'a [f32; NUM_JOINTS],
        quat: [f32; 4],
    ) -> ObsInputs<'a> {
        ObsInputs {
            q,
            dq: zeros,
            imu_quat: quat,
            gyro: [0.0; 3],
            command: [0.0; 3],
            gait: [0.5, 0.0, 0.0],
            gait_freq_hz: 3.0,
            gait_duty: 0.5,
            clock_phase: 0.25,
            q_nominal: q,
            action: zeros,
            last_action: zeros,
        }
    }

    #[test]
    fn offsets_are_contiguous_and_sum_to_obs_dim() {
        let mut next = 0;
        for f in FIELDS {
            assert_eq!(f.offset, next, "{}", f.name);
            assert!(f.size > 0);
            next += f.size;
        }
        assert_eq!(next, OBS_DIM);
        assert_eq!(slot::GAIT, 12..15);
        assert_eq!(slot::BASE_LIN_VEL, 6..9);
        assert_eq!(slot::LAST_ACTION.end, OBS_DIM);
        assert_eq!(field("joint_pos"), Some(slot::JOINT_POS));
        assert_eq!(field("nope"), None);
    }

    #[test]
    fn layout_hash_changes_with_name_size_and_history() {
        assert_eq!(layout_hash(&FIELDS, HISTORY), OBS_LAYOUT_HASH);
        let mut renamed = FIELDS;
        renamed[3].name = "gaits";
        assert_ne!(layout_hash(&renamed, HISTORY), OBS_LAYOUT_HASH);
        let mut resized = FIELDS;
        resized[11].size = 11;
        assert_ne!(layout_hash(&resized, HISTORY), OBS_LAYOUT_HASH);
        assert_ne!(layout_hash(&FIELDS, HISTORY + 1), OBS_LAYOUT_HASH);
        // A tripwire: a new layout refuses every stored weights file (and README names the hash).
        assert_eq!(OBS_LAYOUT_HASH, 0x28d7_c6fe_a15b_d3ad);
    }

    #[test]
    fn wrapping() {
        assert_eq!(wrap01(1.25), 0.25);
        assert_eq!(wrap01(-0.25), 0.75);
        assert_eq!(wrap01(-1e-10), 0.0);
        assert_eq!(wrap01(f32::NAN), 0.0);
        assert_eq!(wrap01(f32::INFINITY), 0.0);
        assert_eq!(wrap_half(0.75), -0.25);
        assert_eq!(wrap_half(0.5), -0.5);
        assert_eq!(wrap_half(-0.5), -0.5);
        assert_eq!(wrap_half(0.25), 0.25);
        for i in -1000..1000 {
            let d = i as f32 * 0.0137;
            let w = wrap_half(d);
            assert!((-0.5..0.5).contains(&w), "{d} → {w}");
        }
    }

    #[test]
    fn leg_offsets_follow_walk_these_ways() {
        assert_eq!(leg_offsets([0.5, 0.0, 0.0]), [0.0, 0.5, 0.5, 0.0]);
        assert_eq!(leg_offsets([0.0, 0.0, 0.5]), [0.0, 0.5, 0.0, 0.5]);
        assert_eq!(leg_offsets([0.5, 0.5, 0.5]), [0.5, 0.5, 0.5, 0.5]);
    }

    #[test]
    fn standing_robot_sees_gravity_straight_down() {
        let q = [0.1; NUM_JOINTS];
        let zeros = [0.0; NUM_JOINTS];
        let mut out = [f32::NAN; OBS_DIM];
        build(&mut out, &standing_inputs(&q, &zeros, [1.0, 0.0, 0.0, 0.0]));
        assert_eq!(&out[slot::PROJECTED_GRAVITY], &[0.0, 0.0, -1.0]);
        assert!(out[slot::JOINT_POS].iter().all(|&v| v == 0.0));
        assert_eq!(out[slot::GAIT_FREQ.start], 3.0);
        // An unnormalised identity quaternion is the same orientation.
        build(&mut out, &standing_inputs(&q, &zeros, [3.0, 0.0, 0.0, 0.0]));
        assert_eq!(&out[slot::PROJECTED_GRAVITY], &[0.0, 0.0, -1.0]);
    }

    #[test]
    fn rolled_ninety_degrees_sees_gravity_along_minus_y() {
        let (s, c) = core::f32::consts::FRAC_PI_4.sin_cos();
        let g = projected_gravity([c, s, 0.0, 0.0]);
        // Roll +90° about x: the body's y axis points up, so gravity is along −y.
        assert!(
            g[0].abs() < 1e-6 && (g[1] + 1.0).abs() < 1e-6 && g[2].abs() < 1e-6,
            "{g:?}"
        );
        // Pitch +90° about y: the body's x axis points down.
        let g = projected_gravity([c, 0.0, s, 0.0]);
        assert!(
            (g[0] - 1.0).abs() < 1e-6 && g[1].abs() < 1e-6 && g[2].abs() < 1e-6,
            "{g:?}"
        );
    }

    #[test]
    fn trot_clock_pairs_diagonal_legs() {
        let mut out = [0.0; OBS_DIM];
        set_clock(&mut out, 0.1, [0.5, 0.0, 0.0]);
        let sin = &out[slot::CLOCK_SIN];
        let cos = &out[slot::CLOCK_COS];
        let (fr, fl, rr, rl) = (0, 1, 2, 3);
        assert!((sin[fr] - sin[rl]).abs() < 1e-6 && (cos[fr] - cos[rl]).abs() < 1e-6);
        assert!((sin[fl] - sin[rr]).abs() < 1e-6 && (cos[fl] - cos[rr]).abs() < 1e-6);
        assert!((sin[fl] + sin[fr]).abs() < 1e-6 && (cos[fl] + cos[fr]).abs() < 1e-6);
        assert!(((TAU * 0.1).sin() - sin[fr]).abs() < 1e-6);
        // Nothing outside the clock slots is written.
        assert!(out[..slot::CLOCK_SIN.start].iter().all(|&v| v == 0.0));
        assert!(out[slot::CLOCK_COS.end..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn non_finite_inputs_give_finite_output() {
        let q = [f32::NAN; NUM_JOINTS];
        let dq = [f32::INFINITY; NUM_JOINTS];
        let mut out = [0.0; OBS_DIM];
        let inp = ObsInputs {
            q: &q,
            dq: &dq,
            imu_quat: [f32::NAN, 0.0, 0.0, 0.0],
            gyro: [f32::NAN, f32::NEG_INFINITY, 1.0],
            command: [f32::NAN; 3],
            gait: [f32::NAN; 3],
            gait_freq_hz: f32::NAN,
            gait_duty: f32::INFINITY,
            clock_phase: f32::NAN,
            q_nominal: &q,
            action: &dq,
            last_action: &q,
        };
        build(&mut out, &inp);
        assert!(out.iter().all(|v| v.is_finite()), "{out:?}");
        assert_eq!(&out[slot::PROJECTED_GRAVITY], &[0.0, 0.0, -1.0]);
        assert_eq!(out[slot::BASE_ANG_VEL.start + 2], 1.0);
        // A quaternion that overflows when squared, and a zero one.
        let g = projected_gravity([f32::MAX, 0.0, 0.0, 0.0]);
        assert_eq!(g, [0.0, 0.0, -1.0]);
        assert_eq!(projected_gravity([0.0; 4]), [0.0, 0.0, -1.0]);
    }

    #[test]
    fn grounding_writes_only_the_known_slots_it_is_given() {
        let base: [f32; OBS_DIM] = core::array::from_fn(|i| i as f32 * 0.01 - 0.3);
        let mut f = base;
        ground(&mut f, None, None);
        assert_eq!(f, base);
        let g = [0.5, 0.25, 0.0];
        ground(&mut f, Some((0.3, g)), None);
        let mut clock = base;
        set_clock(&mut clock, 0.3, g);
        for i in 0..OBS_DIM {
            let want = if slot::GAIT.contains(&i) {
                g[i - slot::GAIT.start]
            } else {
                clock[i]
            };
            assert_eq!(f[i].to_bits(), want.to_bits(), "slot {i}");
        }
        let gaited = f;
        ground(&mut f, None, Some((&[0.7; ACTION_DIM], &[-0.2; ACTION_DIM])));
        for i in 0..OBS_DIM {
            let want = if slot::ACTION.contains(&i) {
                0.7
            } else if slot::LAST_ACTION.contains(&i) {
                -0.2
            } else {
                gaited[i]
            };
            assert_eq!(f[i], want, "slot {i}");
        }
        // What the dynamics predicts and what the real frame gives stay untouched.
        let kept = [slot::COMMAND, slot::GAIT_FREQ, slot::GAIT_DUTY];
        for i in slot::PREDICTED.into_iter().chain(kept).flatten() {
            assert_eq!(f[i], base[i], "slot {i}");
        }
    }
}
