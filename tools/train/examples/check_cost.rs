//! What one in-process closed-loop check (`full`'s cells: 4 named gaits × 4 speeds + 8 random,
//! 3 s windows) costs, with the expert's MPC running beside the clone as it did before the
//! clone said it reads no labels, and without it (what `gaitd-train run` does now). The clone
//! with β = 1e-9 reads labels and acts as the clone alone to float rounding.
//!
//! `cargo run --release -p gaitd-train --example check_cost -- WEIGHTS_DIR`

use std::time::Instant;

use gaitd_expert::episode::run_episode_driven;
use gaitd_train::dagger;
use rayon::prelude::*;

fn main() -> anyhow::Result<()> {
    let Some(dir) = std::env::args().nth(1) else {
        anyhow::bail!("usage: check_cost WEIGHTS_DIR");
    };
    let d = gaitd_weights::load(std::path::Path::new(&dir)).map_err(|e| anyhow::anyhow!("{dir}: {e}"))?;
    let model = dagger::model(&d)?;
    let specs = dagger::check_specs(4, &[0.5, 1.0, 1.5, 2.0], 8, 3.0, 3026);
    println!("{}", gaitd_train::report::cpu());
    for (label, beta) in [
        ("clone, expert's MPC beside it", 1e-9f32),
        ("clone alone, no MPC", 0.0),
    ] {
        let start = Instant::now();
        let res: Vec<_> = specs
            .par_iter()
            .map(|(_, s)| {
                let mut c = dagger::Clone::mixed(model.clone(), &d, beta);
                run_episode_driven(s, None, Some(&mut c)).map_err(anyhow::Error::msg)
            })
            .collect::<anyhow::Result<_>>()?;
        let up = res.iter().filter(|r| !r.fell).count();
        let ticks: u64 = res.iter().map(|r| r.ticks).sum();
        println!(
            "{label}: {:.1} s, {up}/{} cells up, {ticks} ticks",
            start.elapsed().as_secs_f64(),
            res.len()
        );
    }
    Ok(())
}
