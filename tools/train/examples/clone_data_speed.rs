//! How fast clone-driven data comes with and without the expert's labels: the same episodes
//! (the clone of WEIGHTS alone, MPPI's σ 0.2 action noise, half steady), collected on every
//! core twice each, interleaved; ticks per second of each.
//!
//! `cargo run --release -p gaitd-train --example clone_data_speed -- WEIGHTS SCRATCH [EPISODES]`

use std::path::Path;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        anyhow::bail!("usage: clone_data_speed WEIGHTS SCRATCH [EPISODES]");
    }
    let (weights, scratch) = (Path::new(&args[1]), Path::new(&args[2]));
    let episodes: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(8);
    let d = gaitd_weights::load(weights).map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
    for run in 0..4 {
        let labels = run % 2 == 0;
        let dir = scratch.join(format!("run-{run}"));
        anyhow::ensure!(!dir.exists(), "{} exists", dir.display());
        let t = Instant::now();
        gaitd_train::dagger::collect_clone(&dir, &d, episodes, 0.2, 77, labels)?;
        let s = t.elapsed().as_secs_f64();
        let ticks = gaitd_expert::collect::read_manifest(&dir)
            .map_err(anyhow::Error::msg)?
            .ticks;
        println!(
            "{}: {ticks} ticks in {s:.1} s, {:.0} ticks/s",
            if labels { "labelled  " } else { "unlabelled" },
            ticks as f64 / s
        );
        std::fs::remove_dir_all(&dir)?;
    }
    Ok(())
}
