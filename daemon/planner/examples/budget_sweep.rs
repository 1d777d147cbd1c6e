//! How the `realtime` profile was chosen: plan latency of candidate budgets on one core.
//! `cargo run --release -p gaitd-planner --example budget_sweep` (pin it with taskset).

use gaitd_planner::{Model, PlanInput, PlannerConfig};
use gaitd_weights::obs::{slot, OBS_DIM};

fn main() {
    let d = gaitd_weights::random(1, &gaitd_weights::PAPER_HIDDEN).expect("random weights");
    let mut o = [0.0; OBS_DIM];
    o[slot::PROJECTED_GRAVITY][2] = -1.0;
    o[slot::GAIT_FREQ.start] = 3.0;
    println!("H  N    M  Mπ elites  sample-steps   p50 ms   p99 ms p99.9 ms   max ms");
    for (h, n, m, p, e) in [
        (4, 2, 64, 8, 16),
        (4, 2, 48, 8, 12),
        (4, 2, 32, 8, 8),
        (3, 2, 64, 8, 16),
        (4, 1, 96, 8, 16),
        (6, 2, 32, 6, 8),
    ] {
        let cfg = PlannerConfig {
            horizon: h,
            iterations: n,
            samples: m,
            policy_samples: p,
            elites: e,
            ..PlannerConfig::realtime()
        };
        let steps = cfg.sample_steps();
        let model = Model::new(&d, cfg).expect("model");
        let mut ws = model.workspace();
        let mut t: Vec<u64> = Vec::new();
        for i in 0..3000 {
            model.push_observation(&mut ws, &mut o);
            let out = model.plan(&mut ws, &PlanInput::untimed(&o, 0.0, [0.5, 0.0, 0.0]));
            if i >= 50 {
                t.push(out.timings.total_ns);
            }
        }
        t.sort_unstable();
        let q = |x: f64| t[((t.len() as f64 * x) as usize).min(t.len() - 1)] as f64 * 1e-6;
        println!(
            "{h}  {n} {m:4} {p:3} {e:6} {steps:13} {:8.3} {:8.3} {:8.3} {:8.3}",
            q(0.5),
            q(0.99),
            q(0.999),
            q(1.0)
        );
    }
}
