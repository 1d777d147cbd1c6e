//! Plans on two planner threads allocate nothing: the counting global allocator
//! (`gaitd_rt::alloc`), armed on the calling thread and (through `on_worker_start`) on the
//! worker, watches warmed-up plans, deadline-cut ones included. One test in its own binary, so nothing else runs meanwhile.

use gaitd_planner::{Model, PlanInput, PlannerConfig};
use gaitd_rt::alloc::{arm, counts, CountingAlloc};
use gaitd_weights::obs::{slot, OBS_DIM};

#[global_allocator]
static A: CountingAlloc = CountingAlloc;

/// The worker's start hook: count its heap operations too.
fn arm_worker() {
    arm(true);
}

#[test]
fn plans_on_two_threads_allocate_nothing() {
    gaitd_planner::on_worker_start(arm_worker);
    let d = gaitd_weights::random(5, &[256, 128]).unwrap();
    let cfg = PlannerConfig {
        threads: 2,
        horizon: 4,
        iterations: 3,
        samples: 96,
        policy_samples: 8,
        elites: 16,
        ..PlannerConfig::paper()
    };
    let model = Model::new(&d, cfg).unwrap();
    let mut ws = model.workspace();
    assert_eq!(ws.threads(), 2);
    let mut o = [0.0; OBS_DIM];
    o[slot::PROJECTED_GRAVITY][2] = -1.0;
    o[slot::GAIT_FREQ.start] = 3.0;
    let plan = |ws: &mut gaitd_planner::Workspace, o: &mut [f32; OBS_DIM], i: u64| {
        model.push_observation(ws, o);
        let deadline_ns = if i % 3 == 2 {
            gaitd_rt::monotonic_ns() + 20_000
        } else {
            0
        };
        model.plan(
            ws,
            &PlanInput {
                obs: o,
                clock_phase: 0.1,
                gait_prev: [0.5, 0.0, 0.0],
                deadline_ns,
            },
        )
    };
    for i in 0..6 {
        plan(&mut ws, &mut o, i);
    }
    arm(true);
    let before = counts();
    let mut fallbacks = 0;
    let mut bad = 0;
    for i in 0..60 {
        let out = plan(&mut ws, &mut o, i);
        fallbacks += (out.fallback != gaitd_planner::Fallback::None) as u32;
        bad += out.action.iter().any(|a| !a.is_finite()) as u32;
    }
    let after = counts();
    arm(false);
    assert_eq!(
        after, before,
        "(allocations, frees) during 60 plans on two threads"
    );
    assert_eq!(bad, 0);
    assert!(fallbacks > 0, "the deadline-cut plans were counted too");
}
