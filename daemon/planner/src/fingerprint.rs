//! A regression fingerprint of the planner's arithmetic: hundreds of plans from fixed seeds,
//! on random weights and on the committed trained weights (`weights/trained`), under the
//! paper's and the realtime profile, on one and two threads, with the other output, warm-start,
//! momentum and rollout-velocity modes, and with deadlines on a simulated clock (plans cut at
//! every point). Each scenario hashes every plan's output (action, gait, iterations, fallback,
//! returns) and the distribution it leaves behind (μ, σ and the next tick's warm start) bit
//! for bit.
//!
//! A refactoring must leave every hash as recorded here. A change meant to change the plans
//! updates them: `cargo test -p gaitd-planner fingerprint -- --nocapture` prints the new ones.

use gaitd_weights::obs::{slot, OBS_DIM as O};
use gaitd_weights::Dreamer;

use crate::config::{InitMean, Momentum, OutputMode, PlannerConfig, RolloutVelocity};
use crate::model::{Model, PlanInput, D};
use crate::test_clock::fake_clock;

/// FNV-1a 64 over 32-bit words.
struct Hash(u64);

impl Hash {
    fn new() -> Hash {
        Hash(0xcbf2_9ce4_8422_2325)
    }

    fn word(&mut self, w: u32) {
        for b in w.to_le_bytes() {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    fn floats(&mut self, v: &[f32]) {
        for x in v {
            self.word(x.to_bits());
        }
    }
}

fn trained() -> Dreamer {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/trained");
    gaitd_weights::load(&dir).expect("weights/trained loads")
}

/// How a scenario's ticks are paced.
#[derive(Clone, Copy)]
enum Clock {
    /// CLOCK_MONOTONIC, no deadline: every plan runs in full.
    Real,
    /// The simulated clock, a deadline `budget(tick)` reads away.
    Simulated,
}

/// Tick `t`'s observation after the actions `action` and `last_action` and with `gait`.
fn observation(
    t: usize,
    phase: f32,
    gait: [f32; 3],
    action: &[f32; 12],
    last_action: &[f32; 12],
) -> [f32; O] {
    let mut o = [0.0; O];
    o[slot::PROJECTED_GRAVITY].copy_from_slice(&[0.02 * (t as f32 * 0.1).sin(), 0.0, -1.0]);
    o[slot::BASE_ANG_VEL][2] = 0.1 * (t as f32 * 0.07).cos();
    o[slot::COMMAND].copy_from_slice(&[0.6, 0.0, 0.1]);
    o[slot::GAIT].copy_from_slice(&gait);
    o[slot::GAIT_FREQ.start] = 3.0;
    o[slot::GAIT_DUTY.start] = 0.5;
    gaitd_weights::obs::set_clock(&mut o, phase, gait);
    for (j, q) in o[slot::JOINT_POS].iter_mut().enumerate() {
        *q = 0.2 * (t as f32 * 0.05 + j as f32).sin() + 0.05 * action[j];
    }
    for (j, v) in o[slot::JOINT_VEL].iter_mut().enumerate() {
        *v = (t as f32 * 0.05 + j as f32).cos();
    }
    o[slot::ACTION].copy_from_slice(action);
    o[slot::LAST_ACTION].copy_from_slice(last_action);
    o
}

/// `ticks` plans of `cfg` on `d`, each tick's observation moved by the last plan (its action
/// and gait) and by a deterministic sway of the joints; one non-finite observation and one
/// reset on the way. The hash of everything the plans produced, and how many plans ended
/// with each fallback (by code).
fn scenario(d: &Dreamer, cfg: PlannerConfig, ticks: usize, clock: Clock) -> (u64, [u32; 4]) {
    let h = cfg.horizon;
    let model = Model::new(d, cfg).expect("model");
    let mut ws = model.workspace();
    if let Clock::Simulated = clock {
        ws.set_clock(fake_clock);
    }
    let mut hash = Hash::new();
    let mut fallbacks = [0; 4];
    let (mut action, mut last_action) = ([0.0; 12], [0.0; 12]);
    let mut gait = [0.5, 0.0, 0.0];
    for t in 0..ticks {
        let phase = (t as f32 * 3.0 / 330.0).fract();
        let mut o = observation(t, phase, gait, &action, &last_action);
        if t == ticks / 3 {
            o[slot::JOINT_VEL.start + 3] = f32::NAN;
        }
        if t == 2 * ticks / 3 {
            model.reset(&mut ws);
        }
        model.push_observation(&mut ws, &mut o);
        let deadline_ns = match clock {
            Clock::Real => 0,
            // From too short for even the warm start to a whole plan.
            Clock::Simulated => fake_clock() + 1000 * [3, 40, 150, 400, 900, 5000, 100_000][t % 7],
        };
        let out = model.plan(
            &mut ws,
            &PlanInput {
                obs: &o,
                clock_phase: phase,
                gait_prev: gait,
                deadline_ns,
            },
        );
        hash.floats(&out.action);
        hash.floats(&out.gait);
        hash.word(out.iterations);
        hash.word(out.fallback.code());
        fallbacks[out.fallback.code() as usize] += 1;
        hash.floats(&[out.best_return, out.elite_return]);
        let (mu, sigma, prev_mu, have_prev) = ws.distribution();
        for k in 0..h {
            hash.floats(&mu[k][..D]);
            hash.floats(&sigma[k][..D]);
            hash.floats(&prev_mu[k][..D]);
        }
        hash.word(have_prev as u32);
        last_action = action;
        action = out.action;
        gait = out.gait;
    }
    (hash.0, fallbacks)
}

fn variant(base: PlannerConfig) -> PlannerConfig {
    PlannerConfig {
        output: OutputMode::Mean,
        init_mean: InitMean::Policy,
        momentum: Momentum::Previous,
        chunk_rows: 5,
        seed: 7,
        rollout_velocity: RolloutVelocity::Dynamics,
        ..base
    }
}

type Scenario = (&'static str, (u64, [u32; 4]));

/// (name, (hash, fallbacks)) of every scenario on `d`.
fn fingerprint(d: &Dreamer) -> Vec<Scenario> {
    let paper = PlannerConfig::paper;
    let realtime = PlannerConfig::realtime;
    let threads = |threads, c: PlannerConfig| PlannerConfig { threads, ..c };
    // Simulated deadlines: a fixed chunk and one kernel (every kernel gives the same bits), so
    // the cuts, and a chunk cut to whole row tiles, do not depend on the machine's kernel.
    let cut = |c: PlannerConfig| PlannerConfig {
        chunk_rows: 16,
        kernel: "glam".into(),
        ..c
    };
    vec![
        ("paper K=1", scenario(d, paper(), 40, Clock::Real)),
        ("paper K=2", scenario(d, threads(2, paper()), 40, Clock::Real)),
        ("realtime K=1", scenario(d, realtime(), 300, Clock::Real)),
        (
            "realtime K=2",
            scenario(d, threads(2, realtime()), 300, Clock::Real),
        ),
        (
            "realtime mean/policy/previous",
            scenario(d, variant(realtime()), 200, Clock::Real),
        ),
        ("paper deadlines", scenario(d, cut(paper()), 60, Clock::Simulated)),
        (
            "realtime deadlines",
            scenario(d, cut(realtime()), 300, Clock::Simulated),
        ),
        (
            "realtime mean/policy/previous deadlines",
            scenario(d, cut(variant(realtime())), 300, Clock::Simulated),
        ),
    ]
}

fn check(weights: &str, got: &[Scenario], want: &[u64]) {
    for (name, (h, f)) in got {
        println!("{weights} {name}: {h:#018x} (fallbacks none/deadline/returns/input {f:?})");
    }
    // One and two threads plan the same.
    assert_eq!(got[0].1, got[1].1, "{weights}: paper K=1 vs K=2");
    assert_eq!(got[2].1, got[3].1, "{weights}: realtime K=1 vs K=2");
    for (name, (_, f)) in got {
        assert_eq!(f[3], 1, "{weights} {name}: one non-finite observation");
        if name.ends_with("deadlines") {
            assert!(
                f[0] > 0 && f[1] > 0,
                "{weights} {name}: cut and whole plans {f:?}"
            );
        }
    }
    let got: Vec<u64> = got.iter().map(|g| g.1 .0).collect();
    assert_eq!(got, want, "{weights}: the plans changed (see the module docs)");
}

#[test]
fn fingerprint_of_random_weights() {
    let d = gaitd_weights::random(3, &gaitd_weights::PAPER_HIDDEN).unwrap();
    let want = [
        0x93b149b3cca4cad9,
        0x93b149b3cca4cad9,
        0x2c9fbbd89960455b,
        0x2c9fbbd89960455b,
        0x665b87d12cbdbdb9,
        0x662cce6e4925444f,
        0xf0b330c9eef1e152,
        0x133419e5efcde508,
    ];
    check("random", &fingerprint(&d), &want);
}

#[test]
fn fingerprint_of_trained_weights() {
    let want = [
        0x0752c09f5a8ad7b3,
        0x0752c09f5a8ad7b3,
        0x8e55a62a0fa5fed2,
        0x8e55a62a0fa5fed2,
        0x2ff245d60fc810d8,
        0xe8288a496f01c598,
        0x4f569ed349e03bbf,
        0x980a72d109e376f7,
    ];
    check("trained", &fingerprint(&trained()), &want);
}
