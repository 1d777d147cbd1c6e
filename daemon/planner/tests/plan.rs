//! The planner against random weights of the paper's shapes and against hand-made networks
//! whose optimum is known.

use gaitd_planner::{Fallback, Model, Momentum, OutputMode, PlanInput, PlannerConfig, PlannerError};
use gaitd_weights::obs::{slot, ACTION_DIM, OBS_DIM};
use gaitd_weights::{Activation, Dreamer, Layer, Network};

fn observation() -> [f32; OBS_DIM] {
    let mut o = [0.0; OBS_DIM];
    o[slot::PROJECTED_GRAVITY][2] = -1.0;
    o[slot::GAIT].copy_from_slice(&[0.5, 0.0, 0.0]);
    o[slot::GAIT_FREQ.start] = 3.0;
    o[slot::GAIT_DUTY.start] = 0.5;
    o
}

fn small() -> PlannerConfig {
    PlannerConfig {
        horizon: 4,
        iterations: 3,
        samples: 64,
        policy_samples: 8,
        elites: 16,
        ..PlannerConfig::paper()
    }
}

fn input(o: &[f32; OBS_DIM]) -> PlanInput<'_> {
    PlanInput::untimed(o, 0.25, [0.5, 0.0, 0.0])
}

fn run(model: &Model, ticks: usize) -> Vec<([f32; ACTION_DIM], [f32; 3])> {
    let mut ws = model.workspace();
    let mut o = observation();
    (0..ticks)
        .map(|_| {
            model.push_observation(&mut ws, &mut o);
            let out = model.plan(&mut ws, &input(&o));
            (out.action, out.gait)
        })
        .collect()
}

#[test]
fn the_same_seed_gives_the_same_plans_and_another_seed_does_not() {
    let d = gaitd_weights::random(3, &[256, 128]).unwrap();
    let model = Model::new(&d, small()).unwrap();
    let a = run(&model, 5);
    assert_eq!(a, run(&model, 5));
    let other = Model::new(&d, PlannerConfig { seed: 2, ..small() }).unwrap();
    assert_ne!(a, run(&other, 5));
}

#[test]
fn every_kernel_gives_the_same_plan() {
    let d = gaitd_weights::random(4, &[256, 128]).unwrap();
    let plans: Vec<_> = ["glam", "avx2", "avx512"]
        .into_iter()
        .filter(|k| gaitd_mlp::Kernel::from_name(k).unwrap().available())
        .map(|k| {
            run(
                &Model::new(
                    &d,
                    PlannerConfig {
                        kernel: k.into(),
                        ..small()
                    },
                )
                .unwrap(),
                3,
            )
        })
        .collect();
    for p in &plans[1..] {
        assert_eq!(p, &plans[0]);
    }
}

#[test]
fn chunking_the_rollouts_does_not_change_the_plan() {
    // 64 samples in chunks of 5 (a remainder chunk), of the kernel's size, and one per step.
    let d = gaitd_weights::random(4, &[256, 128]).unwrap();
    let plans: Vec<_> = [5, 0, 8192]
        .into_iter()
        .map(|chunk_rows| {
            run(
                &Model::new(
                    &d,
                    PlannerConfig {
                        chunk_rows,
                        ..small()
                    },
                )
                .unwrap(),
                3,
            )
        })
        .collect();
    assert_eq!(plans[0], plans[1]);
    assert_eq!(plans[0], plans[2]);
}

#[test]
fn the_plan_is_the_same_on_one_two_and_three_threads() {
    // 64 samples: shares of 36 + 28 rows on two threads, 24 + 24 + 16 on three (row tiles
    // of 6), chunked inside each share.
    let d = gaitd_weights::random(4, &[256, 128]).unwrap();
    let plans: Vec<_> = [1, 2, 3]
        .into_iter()
        .map(|threads| {
            let model = Model::new(&d, PlannerConfig { threads, ..small() }).unwrap();
            assert_eq!(model.workspace().threads(), threads);
            run(&model, 4)
        })
        .collect();
    assert_eq!(plans[0], plans[1]);
    assert_eq!(plans[0], plans[2]);
    let paper = |threads| {
        let model = Model::new(
            &d,
            PlannerConfig {
                threads,
                ..PlannerConfig::paper()
            },
        )
        .unwrap();
        run(&model, 2)
    };
    assert_eq!(paper(1), paper(2));
}

static SHARED_READS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// A clock every thread shares: each read advances it 1 µs.
fn shared_clock() -> u64 {
    SHARED_READS.fetch_add(1, std::sync::atomic::Ordering::Relaxed) * 1000
}

#[test]
fn on_two_threads_a_deadline_inside_the_rollouts_stops_the_plan() {
    let d = gaitd_weights::random(6, &[256, 128]).unwrap();
    let cfg = PlannerConfig {
        output: OutputMode::Mean,
        init_mean: gaitd_planner::InitMean::Policy,
        ..small()
    };
    for threads in [1, 2] {
        let model = Model::new(
            &d,
            PlannerConfig {
                threads,
                ..cfg.clone()
            },
        )
        .unwrap();
        let mut ws = model.workspace();
        ws.set_clock(shared_clock);
        let mut o = observation();
        model.push_observation(&mut ws, &mut o);
        let full = model.plan(&mut ws, &input(&o));
        assert_eq!((full.fallback, full.iterations), (Fallback::None, 3));
        // A deadline half a plan away (in clock reads) falls inside the iterations.
        let mut inp = input(&o);
        inp.deadline_ns = shared_clock() + full.timings.total_ns / 2;
        let cut = model.plan(&mut ws, &inp);
        assert_eq!(cut.fallback, Fallback::Deadline, "{threads} threads");
        assert!(cut.iterations < 3, "{threads} threads: {}", cut.iterations);
        assert!(cut.action.iter().all(|a| a.is_finite()));
        assert_eq!(
            cut.action,
            model.policy_action(&mut ws),
            "{threads} threads: the warm-start (policy) action"
        );
    }
}

thread_local! {
    static READS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// A clock that counts its reads and advances 1 µs per read.
fn counting_clock() -> u64 {
    READS.with(|r| {
        r.set(r.get() + 1);
        r.get() * 1000
    })
}

fn reads_of_one_plan(chunk_rows: usize, deadline_ns: u64) -> (u64, gaitd_planner::PlanOutput) {
    reads_of_one_plan_with(chunk_rows, deadline_ns, PlannerConfig::paper().deadline_safety)
}

fn reads_of_one_plan_with(
    chunk_rows: usize,
    deadline_ns: u64,
    deadline_safety: f32,
) -> (u64, gaitd_planner::PlanOutput) {
    let (model, mut ws, o) = counted_model(chunk_rows, deadline_safety);
    READS.with(|r| r.set(0));
    let mut inp = input(&o);
    inp.deadline_ns = deadline_ns;
    let out = model.plan(&mut ws, &inp);
    (READS.with(|r| r.get()), out)
}

/// One iteration of `small` on little random networks, on the counting clock, one
/// observation pushed.
fn counted_model(
    chunk_rows: usize,
    deadline_safety: f32,
) -> (Model, gaitd_planner::Workspace, [f32; OBS_DIM]) {
    let d = gaitd_weights::random(4, &[32, 16]).unwrap();
    let cfg = PlannerConfig {
        iterations: 1,
        chunk_rows,
        deadline_safety,
        ..small()
    };
    let model = Model::new(&d, cfg).unwrap();
    let mut ws = model.workspace();
    ws.set_clock(counting_clock);
    let mut o = observation();
    model.push_observation(&mut ws, &mut o);
    (model, ws, o)
}

#[test]
fn the_deadline_is_checked_before_every_chunk_of_rows() {
    // 64 samples, horizon 4: 8 chunks of 8 rows against 1 chunk of 64, for the sampling,
    // each rollout step and the value. Every chunk is one check and one measurement.
    let (whole, _) = reads_of_one_plan(64, 0);
    let (chunked, _) = reads_of_one_plan(8, 0);
    assert_eq!(
        chunked - whole,
        2 * (7 + 4 * 7 + 7),
        "{chunked} against {whole} clock reads"
    );
}

#[test]
fn a_plan_stops_at_the_first_check_after_its_deadline() {
    // The counting clock passes the deadline in the middle of the rollouts. Without a reserve
    // (safety 1) the next check stops the plan, so it ends a few reads (one chunk and the
    // bookkeeping) after it; with the default reserve it stops before it.
    let (full, _) = reads_of_one_plan(8, 0);
    let deadline = (full / 2) * 1000;
    let (_, out) = reads_of_one_plan_with(8, deadline, 1.0);
    assert_eq!(out.fallback, Fallback::Deadline);
    assert!(
        out.slack_ns < 0 && out.slack_ns >= -4_000,
        "overran by {} ns, more than a chunk",
        -out.slack_ns
    );
    let (_, out) = reads_of_one_plan(8, deadline);
    assert_eq!(out.fallback, Fallback::Deadline);
    assert!(out.slack_ns >= 0, "{} ns late despite the reserve", -out.slack_ns);
    let (_, out) = reads_of_one_plan(8, 10 * full * 1000);
    assert_eq!(out.fallback, Fallback::None);
    assert!(out.slack_ns > 0);
}

#[test]
fn a_last_chunk_whose_reserve_does_not_fit_whole_runs_in_smaller_chunks() {
    // The value of 64 rows at 1 µs a row asks for a 256 µs reserve in one chunk; the plan's
    // deadline leaves about 100 µs after its rollouts. Cut into the rows that fit, with the
    // reserve kept for each, the plan still finishes (and takes more checks than whole).
    let (model, mut ws, mut o) = counted_model(64, PlannerConfig::paper().deadline_safety);
    READS.with(|r| r.set(0));
    let free = model.plan(&mut ws, &input(&o));
    let reads_free = READS.with(|r| r.get());
    assert_eq!(free.fallback, Fallback::None);
    let costs = ws.costs();
    ws.seed_costs(gaitd_planner::Costs {
        value_row_ns: 1000.0,
        ..costs
    });
    model.push_observation(&mut ws, &mut o);
    READS.with(|r| r.set(0));
    let mut inp = input(&o);
    inp.deadline_ns = (reads_free + 100) * 1000;
    let tight = model.plan(&mut ws, &inp);
    let reads_tight = READS.with(|r| r.get());
    assert_eq!(tight.fallback, Fallback::None, "{tight:?}");
    assert_eq!(tight.iterations, 1);
    assert!(tight.slack_ns >= 0, "{} ns late", -tight.slack_ns);
    assert!(
        reads_tight > reads_free,
        "{reads_tight} reads against {reads_free}: one chunk"
    );
}

#[test]
fn an_inflated_cost_estimate_recovers_instead_of_falling_back_forever() {
    let d = gaitd_weights::random(6, &[64, 32]).unwrap();
    let model = Model::new(&d, small()).unwrap();
    let mut ws = model.workspace();
    let mut o = observation();
    model.push_observation(&mut ws, &mut o);
    model.plan(&mut ws, &input(&o));
    let real = ws.costs();
    // Ten times what the plan really needs.
    let budget = 10 * (real.warm_step_ns * 4.0 + real.rollout_row_ns * 64.0 * 4.0 * 3.0) as u64;
    // As if the machine had been so slow for a while that one row tile of a rollout step or
    // of the value, with its reserve, would take 1.5 deadlines.
    let tile = model.kernel().row_tile() as f64;
    let inflated = 1.5 * budget as f64 / (PlannerConfig::paper().deadline_safety as f64 * tile);
    ws.seed_costs(gaitd_planner::Costs {
        warm_step_ns: real.warm_step_ns,
        sample_row_ns: real.sample_row_ns,
        rollout_row_ns: inflated.max(real.rollout_row_ns),
        value_row_ns: inflated.max(real.value_row_ns),
    });
    let mut outcomes = Vec::new();
    for _ in 0..300 {
        model.push_observation(&mut ws, &mut o);
        let mut inp = input(&o);
        inp.deadline_ns = gaitd_rt::monotonic_ns() + budget;
        outcomes.push(model.plan(&mut ws, &inp).fallback);
    }
    assert_eq!(
        outcomes[0],
        Fallback::Deadline,
        "the inflated estimate refuses at first"
    );
    let recovered = outcomes.iter().position(|f| *f == Fallback::None);
    assert!(recovered.is_some(), "never planned again: {:?}", ws.costs());
    // The deadlines are ten plans' worth of wall time: on a shared two-core machine a
    // preemption can still miss one, so the estimate must stay recovered, not be perfect.
    let tail = &outcomes[outcomes.len() - 50..];
    let planned = tail.iter().filter(|f| **f == Fallback::None).count();
    assert!(planned >= 45, "only {planned} of the last 50 planned: {tail:?}");
}

#[test]
fn the_paper_profile_plans_with_finite_outputs() {
    let d = gaitd_weights::random(5, &[256, 128]).unwrap();
    let model = Model::new(&d, PlannerConfig::paper()).unwrap();
    let mut ws = model.workspace();
    let mut o = observation();
    model.push_observation(&mut ws, &mut o);
    let out = model.plan(&mut ws, &input(&o));
    assert_eq!(out.iterations, 6);
    assert_eq!(out.fallback, Fallback::None);
    assert!(out.action.iter().all(|a| a.is_finite() && a.abs() <= 10.0));
    assert!(out.gait.iter().all(|g| (0.0..1.0).contains(g)));
    assert!(out.best_return >= out.elite_return);
    let t = out.timings;
    assert!(t.total_ns >= t.warm_start_ns + t.rollout_ns + t.refit_ns);
}

/// The unfactored policy on the last 30 normalised frames of `pushed` (the first one
/// repeated while there are fewer), clipped.
fn policy_reference(d: &Dreamer, model: &Model, pushed: &[[f32; OBS_DIM]]) -> Vec<f32> {
    let mut x = Vec::new();
    for i in 0..30 {
        let o = &pushed[(pushed.len() + i).saturating_sub(30)];
        let mut f = [0.0; OBS_DIM];
        model.normalise(o, &mut f);
        x.extend_from_slice(&f);
    }
    let clip = d.manifest.control.action_clip;
    d.policy
        .forward_reference(&x)
        .iter()
        .map(|a| a.clamp(-clip, clip))
        .collect()
}

#[test]
fn the_factored_first_policy_layer_equals_the_whole_policy() {
    let d = gaitd_weights::random(9, &[256, 128]).unwrap();
    let model = Model::new(&d, small()).unwrap();
    let mut ws = model.workspace();
    let mut pushed = Vec::new();
    for i in 0..45 {
        let mut o = observation();
        for (j, v) in o[slot::JOINT_POS].iter_mut().enumerate() {
            *v = ((i * 7 + j) % 11) as f32 * 0.05 - 0.25;
        }
        o[slot::JOINT_VEL][i % 12] = 1.5;
        model.push_observation(&mut ws, &mut o);
        pushed.push(o);
        let fast = model.policy_action(&mut ws);
        let reference = policy_reference(&d, &model, &pushed);
        for (a, b) in fast.iter().zip(&reference) {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "frame {i}: {fast:?} vs {reference:?}"
            );
        }
    }
    // A fresh history (after reset) starts again from one repeated frame.
    model.reset(&mut ws);
    let mut o = observation();
    model.push_observation(&mut ws, &mut o);
    let (a, b) = (model.policy_action(&mut ws), policy_reference(&d, &model, &[o]));
    assert!(a
        .iter()
        .zip(&b)
        .all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + y.abs())));
}

#[test]
fn a_plan_past_its_deadline_falls_back_to_the_policy_action() {
    let d = gaitd_weights::random(6, &[256, 128]).unwrap();
    let model = Model::new(&d, small()).unwrap();
    let mut ws = model.workspace();
    let mut o = observation();
    model.push_observation(&mut ws, &mut o);
    let mut inp = input(&o);
    inp.deadline_ns = 1;
    let out = model.plan(&mut ws, &inp);
    assert_eq!(out.fallback, Fallback::Deadline);
    assert_eq!(out.iterations, 0);
    assert_eq!(out.action, model.policy_action(&mut ws));
    assert_eq!(out.gait, [0.5, 0.0, 0.0]);
}

#[test]
fn a_tick_with_no_time_left_sends_the_previous_plans_next_action_at_once() {
    let d = gaitd_weights::random(6, &[256, 128]).unwrap();
    let model = Model::new(
        &d,
        PlannerConfig {
            output: OutputMode::Mean,
            ..small()
        },
    )
    .unwrap();
    let mut ws = model.workspace();
    let mut o = observation();
    model.push_observation(&mut ws, &mut o);
    let first = model.plan(&mut ws, &input(&o));
    assert_eq!(first.fallback, Fallback::None);
    model.push_observation(&mut ws, &mut o);
    let mut inp = input(&o);
    inp.deadline_ns = 1;
    let late = model.plan(&mut ws, &inp);
    assert_eq!(late.fallback, Fallback::Deadline);
    assert_eq!(late.iterations, 0);
    assert_eq!(late.timings.warm_start_ns, 0, "no work was done");
    assert!(late.action.iter().all(|a| a.is_finite()));
    assert_ne!(
        late.action, first.action,
        "the shifted plan's second step, not its first"
    );
}

#[test]
fn garbage_observations_give_a_finite_fallback_not_a_panic() {
    let d = gaitd_weights::random(7, &[64, 32]).unwrap();
    let model = Model::new(&d, small()).unwrap();
    let mut ws = model.workspace();
    for bad in [f32::NAN, f32::INFINITY, 1e30] {
        let mut o = observation();
        o[slot::JOINT_VEL].fill(bad);
        model.push_observation(&mut ws, &mut o);
        let out = model.plan(&mut ws, &input(&o));
        assert!(
            out.action.iter().all(|a| a.is_finite()),
            "{bad}: {:?}",
            out.action
        );
        assert!(out.gait.iter().all(|g| g.is_finite()));
        assert_eq!(
            out.fallback,
            if bad.is_finite() {
                Fallback::None
            } else {
                Fallback::InvalidInput
            }
        );
    }
}

fn dense(inputs: usize, outputs: usize, weight: Vec<f32>) -> Layer {
    Layer {
        inputs,
        outputs,
        activation: Activation::Identity,
        weight,
        bias: vec![0.0; outputs],
    }
}

/// Zero dynamics, value and policy; the reward's velocity term is `w·a + c·θ1`, which the
/// actor divergence (α5) and gait continuity (α6) turn into a known optimum.
fn linear_dreamer(w: &[f32; ACTION_DIM], c: f32) -> Dreamer {
    let mut d = gaitd_weights::random(8, &[8]).unwrap();
    let zero = |name: &str, i: usize, o: usize| Network {
        name: name.into(),
        layers: vec![dense(i, 1, vec![0.0; i]), dense(1, o, vec![0.0; o])],
    };
    d.policy = zero("policy", 30 * OBS_DIM, ACTION_DIM);
    d.dynamics = zero("dynamics", OBS_DIM + ACTION_DIM, OBS_DIM);
    d.value = zero("value", OBS_DIM, 4);
    let mut first = vec![0.0; OBS_DIM + ACTION_DIM];
    first[OBS_DIM..].copy_from_slice(w);
    // Normalisation is identity in random weights, so the gait slot reads θ1 directly.
    first[slot::GAIT.start] = c;
    d.reward = Network {
        name: "reward".into(),
        layers: vec![
            dense(OBS_DIM + ACTION_DIM, 1, first),
            dense(1, 4, vec![1.0, 0.0, 0.0, 0.0]),
        ],
    };
    d
}

#[test]
fn mppi_finds_the_optimum_of_a_known_reward() {
    // Per step: w·a − α5‖a‖² is maximal at a = w/(2·α5).
    let mut w = [0.0; ACTION_DIM];
    w[0] = 0.6;
    w[4] = -0.4;
    let d = linear_dreamer(&w, 0.0);
    let cfg = PlannerConfig {
        alphas: [1.0, 0.0, 0.0, 0.0, 0.5, 1.0],
        output: OutputMode::Mean,
        iterations: 12,
        samples: 256,
        elites: 32,
        ..small()
    };
    let model = Model::new(&d, cfg).unwrap();
    let (a, g) = *run(&model, 3).last().unwrap();
    for j in 0..ACTION_DIM {
        assert!((a[j] - w[j]).abs() < 0.1, "a[{j}] = {} want {}", a[j], w[j]);
    }
    // Nothing rewards a gait change, and continuity penalises one: the gait stays.
    for (gi, want) in g.iter().zip([0.5, 0.0, 0.0]) {
        assert!(
            gaitd_weights::obs::wrap_half(gi - want).abs() < 0.05,
            "gait {g:?}"
        );
    }
}

#[test]
fn a_reward_on_the_gait_moves_the_gait_and_continuity_limits_it() {
    let d = linear_dreamer(&[0.0; ACTION_DIM], 0.5);
    let base = PlannerConfig {
        alphas: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        output: OutputMode::Mean,
        iterations: 8,
        samples: 256,
        elites: 32,
        ..small()
    };
    let free = run(&Model::new(&d, base.clone()).unwrap(), 1)[0].1;
    let stiff = run(
        &Model::new(
            &d,
            PlannerConfig {
                alphas: [1.0, 0.0, 0.0, 0.0, 0.0, 50.0],
                ..base
            },
        )
        .unwrap(),
        1,
    )[0]
    .1;
    let moved = |g: [f32; 3]| gaitd_weights::obs::wrap_half(g[0] - 0.5);
    assert!(moved(free) > 0.02, "free {free:?}");
    assert!(moved(stiff) < moved(free), "stiff {stiff:?} free {free:?}");
    assert!(moved(stiff) >= -0.01);
}

#[test]
fn the_momentum_convention_decides_which_side_beta_weights() {
    let mut w = [0.0; ACTION_DIM];
    w[0] = 0.6;
    let d = linear_dreamer(&w, 0.0);
    let cfg = |momentum| PlannerConfig {
        alphas: [1.0, 0.0, 0.0, 0.0, 0.5, 0.0],
        output: OutputMode::Mean,
        momentum_beta: 1.0,
        momentum,
        iterations: 12,
        samples: 256,
        elites: 32,
        ..small()
    };
    // β = 1 with "previous" keeps the initial mean (the zero policy) exactly.
    let kept = run(&Model::new(&d, cfg(Momentum::Previous)).unwrap(), 1)[0].0;
    assert_eq!(kept, [0.0; ACTION_DIM]);
    let moved = run(&Model::new(&d, cfg(Momentum::NewFit)).unwrap(), 1)[0].0;
    assert!(moved[0] > 0.2, "{moved:?}");
}

/// Zero policy and dynamics; the reward net always gives `reward` and the value net `value`
/// (their output biases), in units scaled by `scales`.
fn constant_dreamer(reward: [f32; 4], value: [f32; 4], scales: [f32; 4]) -> Dreamer {
    let mut d = linear_dreamer(&[0.0; ACTION_DIM], 0.0);
    let constant = |name: &str, inputs: usize, out: [f32; 4]| Network {
        name: name.into(),
        layers: vec![
            dense(inputs, 1, vec![0.0; inputs]),
            Layer {
                bias: out.to_vec(),
                ..dense(1, 4, vec![0.0; 4])
            },
        ],
    };
    d.reward = constant("reward", OBS_DIM + ACTION_DIM, reward);
    d.value = constant("value", OBS_DIM, value);
    d.manifest.reward.scales = scales.to_vec();
    d
}

/// The best return of one plan: copy 0 of the warm start (zero actions, the previous gait) has
/// no divergence or gait penalty, so it is the learned return alone and no candidate beats it.
fn best_return(d: &Dreamer, alphas: [f32; 6]) -> f32 {
    let cfg = PlannerConfig { alphas, ..small() };
    let model = Model::new(d, cfg).unwrap();
    let mut ws = model.workspace();
    let mut o = observation();
    model.push_observation(&mut ws, &mut o);
    let out = model.plan(&mut ws, &input(&o));
    assert_eq!(out.fallback, Fallback::None);
    out.best_return
}

#[test]
fn the_terminal_value_weighs_each_terms_return_with_the_running_alphas() {
    let (h, gamma) = (small().horizon as i32, small().gamma);
    let value = [1.0, -2.0, 0.5, 4.0];
    for scales in [[1.0; 4], [2.0, 0.5, 1.0, 0.25]] {
        // α weighs the scaled outputs as they are: the scales only document the units.
        let d = constant_dreamer([0.0; 4], value, scales);
        for alphas in [
            [1.0, 1.0, 1.0, 1.0, 0.1, 1.0],
            [1.0, 0.0, 0.0, 0.0, 0.1, 1.0],
            [0.0, 3.0, 0.0, 0.5, 0.1, 1.0],
        ] {
            let want: f32 = (0..4).map(|i| alphas[i] * value[i]).sum::<f32>() * gamma.powi(h);
            let got = best_return(&d, alphas);
            assert!(
                (got - want).abs() < 1e-5,
                "α {alphas:?}, scales {scales:?}: best return {got}, want {want}"
            );
        }
    }
}

#[test]
fn the_running_reward_and_the_terminal_value_add_up() {
    let (h, gamma) = (small().horizon as i32, small().gamma);
    let reward = [0.5, -1.0, 2.0, 1.0];
    let value = [3.0, 1.0, -1.0, 2.0];
    let d = constant_dreamer(reward, value, [4.0, 100.0, 0.5, 1.0]);
    let alphas = [1.0, 0.01, 2.0, 0.0, 0.1, 1.0];
    let weigh = |t: [f32; 4]| (0..4).map(|i| alphas[i] * t[i]).sum::<f32>();
    let want: f32 = (0..h).map(|k| gamma.powi(k) * weigh(reward)).sum::<f32>() + gamma.powi(h) * weigh(value);
    let got = best_return(&d, alphas);
    assert!((got - want).abs() < 1e-5, "best return {got}, want {want}");
}

#[test]
fn weights_trained_with_another_gamma_are_refused_naming_both() {
    let mut d = gaitd_weights::random(1, &[8]).unwrap();
    d.manifest.reward.gamma = 0.95;
    let e = Model::new(&d, small()).err().expect("refused");
    assert!(
        matches!(e, PlannerError::Gamma { weights, config } if weights == 0.95 && config == 0.99),
        "{e:?}"
    );
    let m = e.to_string();
    assert!(
        m.contains("0.95") && m.contains("0.99") && m.contains("planner.gamma") && m.contains("reward.gamma"),
        "{m}"
    );
    // Matching the config to the weights is accepted; so is a difference within the tolerance.
    Model::new(
        &d,
        PlannerConfig {
            gamma: 0.95,
            ..small()
        },
    )
    .unwrap();
    d.manifest.reward.gamma = 0.99 + 5e-7;
    Model::new(&d, small()).unwrap();
}

#[test]
fn a_value_net_without_one_output_per_term_is_refused() {
    let mut d = gaitd_weights::random(1, &[8]).unwrap();
    d.value.layers[1] = dense(8, 1, vec![0.0; 8]);
    let e = Model::new(&d, small()).err().expect("refused");
    assert!(matches!(e, PlannerError::Weights(_)), "{e:?}");
    assert!(e.to_string().contains("they have 4 and 1"), "{e}");
}
