//! Property test: any LowState bytes a peer could send, valid or not, go through acceptance
//! and the controller without a panic, and every command the controller then emits is valid.

use gaitd::config::Config;
use gaitd::controller::{StandController, TickInput};
use gaitd_schema::validate::accept;
use gaitd_schema::{
    operator_mode, LowCmd, LowState, Message, MessageKind, SeqTracker, Validate, SCHEMA_LAYOUT_HASH,
    SCHEMA_VERSION,
};
use rand_xoshiro::rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// A plausible value with ±30 % noise.
fn near(rng: &mut Xoshiro256PlusPlus, x: f32) -> f32 {
    x * (1.0 + 0.3 * ((rng.next_u32() % 1000) as f32 / 500.0 - 1.0))
}

/// Any bit pattern, or one of the classic troublemakers.
fn hostile(rng: &mut Xoshiro256PlusPlus) -> f32 {
    if rng.next_u32().is_multiple_of(2) {
        f32::from_bits(rng.next_u32())
    } else {
        [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, -0.0, 1e30][rng.next_u32() as usize % 6]
    }
}

/// A plausible state with, three times in four, a few fields (or the header) corrupted.
fn random_state(rng: &mut Xoshiro256PlusPlus, seq: u64) -> LowState {
    let mut s = LowState::empty(1);
    s.header.schema_version = SCHEMA_VERSION;
    s.header.layout_hash = SCHEMA_LAYOUT_HASH;
    s.header.kind = MessageKind::LowState as u32;
    s.header.seq = seq;
    s.header.stamp_ns = rng.next_u64();
    s.header.session = rng.next_u64() % 3;
    let nominal = [0.0, 0.9, -1.8];
    for j in 0..12 {
        s.q[j] = nominal[j % 3] + near(rng, 0.2);
        s.dq[j] = near(rng, 1.0);
        s.ddq[j] = near(rng, 10.0);
        s.tau_est[j] = near(rng, 5.0);
        s.temperature_c[j] = near(rng, 30.0);
    }
    s.imu_quat = [1.0, 0.0, 0.0, 0.0];
    s.imu_gyro = [near(rng, 0.5), near(rng, -0.5), near(rng, 0.1)];
    s.imu_accel = [near(rng, 0.2), near(rng, 0.2), near(rng, 9.81)];
    s.foot_force = [near(rng, 30.0); 4];
    for _ in 0..rng.next_u32() % 4 {
        let j = rng.next_u32() as usize % 12;
        match rng.next_u32() % 9 {
            0 => s.q[j] = hostile(rng),
            1 => s.dq[j] = hostile(rng),
            2 => s.ddq[j] = hostile(rng),
            3 => s.tau_est[j] = hostile(rng),
            4 => s.temperature_c[j] = hostile(rng),
            5 => s.imu_quat[j % 4] = hostile(rng),
            6 => s.imu_accel[j % 3] = hostile(rng),
            7 => s.foot_force[j % 4] = hostile(rng),
            _ => {
                s.header.seq = rng.next_u64();
                s.header.schema_version = rng.next_u32() % 3;
                s.header.kind = rng.next_u32() % 8;
            }
        }
    }
    s
}

#[test]
fn random_states_never_panic_and_commands_stay_valid() {
    let cfg = Config::default();
    let mut controller = StandController::new(&cfg);
    let mut tracker = SeqTracker::new();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2026);
    let mut last_good: Option<LowState> = None;
    let mut cmd = LowCmd::empty(9);
    let (mut accepted, mut rejected) = (0u32, 0u32);
    for i in 0..50_000u64 {
        let s = random_state(&mut rng, i + 1);
        match accept(&s, &mut tracker) {
            Ok(_) => {
                accepted += 1;
                last_good = Some(s);
            }
            Err(r) => {
                rejected += 1;
                let _ = r.to_string();
            }
        }
        let stale = if last_good.is_some() {
            rng.next_u32() % 4
        } else {
            0
        };
        let mode = [operator_mode::STAND, operator_mode::WALK, operator_mode::DAMP][i as usize % 3];
        let input = TickInput {
            state: last_good.as_ref(),
            stale_ticks: stale,
            operator_mode: mode,
            can_walk: false,
        };
        controller.tick(&input, &mut cmd);
        cmd.validate()
            .unwrap_or_else(|e| panic!("tick {i}: the controller emitted an invalid command: {e}"));
    }
    // Both paths were exercised.
    assert!(rejected > 10_000, "rejected {rejected}");
    assert!(accepted > 5_000, "accepted {accepted}");
}
