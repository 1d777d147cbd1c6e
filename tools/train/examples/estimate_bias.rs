//! The estimator in the clone's own closed loop (in-process, nominal flat ground): per named
//! gait and speed, the clone's forward-speed error beside the estimate's bias and RMS error
//! against the simulator's body-frame vx over the window. The held-out episodes do not show
//! this bias: it lives in the states the clone itself walks in.
//!
//! `cargo run --release -p gaitd-train --example estimate_bias -- WEIGHTS_DIR`

use gaitd_expert::episode::{run_episode_driven, Learner, Tick};
use gaitd_train::dagger;
use gaitd_weights::obs::NUM_JOINTS;

/// The clone, recording (time, estimated vx, true body vx) every tick.
struct Recorded {
    clone: dagger::Clone,
    ticks: Vec<(f64, f64, f64)>,
}

impl Learner for Recorded {
    fn act(&mut self, k: &Tick) -> [f64; NUM_JOINTS] {
        let a = self.clone.act(k);
        let est = self.clone.estimate()[0] as f64;
        self.ticks.push((k.t, est, k.truth.base_lin_vel_body[0]));
        a
    }
}

fn main() -> anyhow::Result<()> {
    let Some(dir) = std::env::args().nth(1) else {
        anyhow::bail!("usage: estimate_bias WEIGHTS_DIR");
    };
    let d = gaitd_weights::load(std::path::Path::new(&dir)).map_err(|e| anyhow::anyhow!("{dir}: {e}"))?;
    let model = dagger::model(&d)?;
    println!("| gait | speed | fell | clone vx err | true vx | estimate bias | estimate RMS |\n|---|---|---|---|---|---|---|");
    for (name, spec) in dagger::check_specs(4, &[0.5, 1.0, 1.5, 2.0], 0, 5.0, 1) {
        let mut r = Recorded {
            clone: dagger::Clone::new(model.clone(), &d),
            ticks: Vec::new(),
        };
        let res = run_episode_driven(&spec, None, Some(&mut r)).map_err(anyhow::Error::msg)?;
        if res.fell {
            println!("| {name} | {:.1} | yes | — | — | — | — |", spec.speed);
            continue;
        }
        let t0 = spec.expert.stand_s + spec.ramp_s;
        let w: Vec<_> = r.ticks.iter().filter(|x| x.0 > t0).collect();
        let n = w.len().max(1) as f64;
        let truth = w.iter().map(|x| x.2).sum::<f64>() / n;
        let bias = w.iter().map(|x| x.1 - x.2).sum::<f64>() / n;
        let rms = (w.iter().map(|x| (x.1 - x.2).powi(2)).sum::<f64>() / n).sqrt();
        println!(
            "| {name} | {:.1} | no | {:.3} | {truth:.3} | {bias:+.3} | {rms:.3} |",
            spec.speed, res.vx_err
        );
    }
    Ok(())
}
