//! Where a realtime tick's compute goes, per rung of the calibration ladder: the estimator and
//! the history's first-layer products (`push_observation`), the warm start, the rollouts and
//! the refit, p50 of back-to-back ticks on one core, random weights of the paper's shapes.
//! `taskset -c 1 cargo run --release -p gaitd-planner --example tick_parts`

use gaitd_planner::{calibrate::LADDER, Model, PlanInput, PlannerConfig};
use gaitd_weights::obs::{slot, OBS_DIM};

fn main() {
    let d = gaitd_weights::random(1, &gaitd_weights::PAPER_HIDDEN).expect("random weights");
    let base = Model::new(&d, PlannerConfig::realtime()).expect("model");
    let mut o0 = [0.0; OBS_DIM];
    o0[slot::PROJECTED_GRAVITY][2] = -1.0;
    o0[slot::GAIT_FREQ.start] = 3.0;
    println!("rung sample-steps  history ms  warm start ms  rollouts ms  refit ms  tick ms (p50 each)");
    for (rung, b) in LADDER.iter().enumerate().take(8) {
        let m = base.with_budget(*b).expect("budget");
        let mut ws = m.workspace();
        let mut gait = [0.5, 0.0, 0.0];
        let mut parts: [Vec<u64>; 5] = Default::default();
        for i in 0..600 {
            let mut o = o0;
            let t = gaitd_rt::monotonic_ns();
            m.push_observation(&mut ws, &mut o);
            let pushed = gaitd_rt::monotonic_ns() - t;
            let out = m.plan(&mut ws, &PlanInput::untimed(&o, (i as f32 * 0.013).fract(), gait));
            gait = out.gait;
            if i >= 50 {
                let tm = out.timings;
                let row = [
                    pushed,
                    tm.warm_start_ns,
                    tm.rollout_ns,
                    tm.refit_ns,
                    pushed + tm.total_ns,
                ];
                for (v, x) in parts.iter_mut().zip(row) {
                    v.push(x);
                }
            }
        }
        let p50 = |v: &mut Vec<u64>| {
            v.sort_unstable();
            v[v.len() / 2] as f64 * 1e-6
        };
        let [a, b2, c, e, t] = &mut parts;
        println!(
            "{rung:4} {:12} {:11.3} {:14.3} {:12.3} {:9.3} {:8.3}",
            m.config().sample_steps(),
            p50(a),
            p50(b2),
            p50(c),
            p50(e),
            p50(t)
        );
    }
}
