//! How much of the dynamics' held-out open-loop error is the pushes? WEIGHTS' dynamics scored
//! on a finished run's held-out episodes (framed by WEIGHTS' estimator and normalisation, the
//! run's split), rolled out as the planner does, over all rollout starts and over the starts
//! whose rollout and the `GAP` seconds before it see no push (the simulator's random force on
//! the trunk, recorded per tick), with and without the last second before a fall.
//! Results: `results/experiments/dynamics-width/`.
//!
//! `cargo run --release -p gaitd-train --example dynamics_pushes -- RUN WEIGHTS [GAP...]`

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use gaitd_mlp::Kernel;
use gaitd_planner::Estimator;
use gaitd_train::{pipeline, roles};

const HZ: f64 = 330.0;

/// A named set of held-out rollout starts (episode, tick).
type Starts<'a> = (String, Box<dyn Fn(usize, usize) -> bool + 'a>);

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run, weights, gaps @ ..] = args.as_slice() else {
        bail!("usage: dynamics_pushes RUN WEIGHTS [GAP_S...]");
    };
    let gaps: Vec<f64> = if gaps.is_empty() {
        vec![2.0]
    } else {
        gaps.iter()
            .map(|g| g.parse().context("GAP_S"))
            .collect::<Result<_>>()?
    };
    let (old, w, corpus) = pipeline::framed_corpus(Path::new(run), Some(Path::new(weights)))?;
    let estimator = Estimator::new(&w.estimator, &w.manifest.normalisation, Kernel::best())?;
    let h = old.preset.horizon;
    // Pushed ticks so far, per episode: a window's pushes in O(1).
    let pushed: Vec<Vec<u32>> = corpus
        .episodes
        .iter()
        .map(|e| {
            let mut n = vec![0u32];
            for &f in &e.push_n {
                n.push(n[n.len() - 1] + u32::from(f > 0.0));
            }
            n
        })
        .collect();
    let recorded = corpus
        .val
        .iter()
        .filter(|&&e| !corpus.episodes[e].push_n.is_empty())
        .count();
    let with_push = corpus
        .val
        .iter()
        .filter(|&&e| pushed[e].last().is_some_and(|&n| n > 0))
        .count();
    println!(
        "{}; run {run}, weights {weights}, horizon {h}: {} held-out episodes, {recorded} with pushes recorded, {with_push} pushed\n",
        gaitd_train::report::cpu(),
        corpus.val.len()
    );
    if recorded < corpus.val.len() {
        bail!(
            "{} held-out episodes have no push recorded",
            corpus.val.len() - recorded
        );
    }
    println!("{h}-step error / zero change (one step in brackets), held-out rollout starts:\n");
    println!("| starts | count | gravity | body rates | velocity slot | joint pos | joint vel | s |");
    println!("|---|---|---|---|---|---|---|---|");
    let quiet = |e: usize, t: usize, gap: f64| {
        let from = t.saturating_sub((gap * HZ) as usize);
        let to = (t + h + 1).min(pushed[e].len() - 1);
        pushed[e][to] == pushed[e][from]
    };
    let before_fall = |e: usize, t: usize| {
        let ep = &corpus.episodes[e];
        !ep.fell || t + h + (HZ as usize) < ep.len()
    };
    let mut rows: Vec<Starts> = vec![("all".into(), Box::new(|_, _| true))];
    for &g in &gaps {
        rows.push((
            format!("no push in the rollout or the {g} s before"),
            Box::new(move |e, t| quiet(e, t, g)),
        ));
        rows.push((
            "the same, and 1 s or more before a fall".to_string(),
            Box::new(move |e, t| quiet(e, t, g) && before_fall(e, t)),
        ));
    }
    rows.push((
        "a push in the rollout or the 1 s before".into(),
        Box::new(|e, t| !quiet(e, t, 1.0)),
    ));
    for (name, keep) in &rows {
        let t0 = Instant::now();
        let s =
            roles::score_exported_dynamics_where(&corpus, &w.dynamics, h, Some(&estimator), keep.as_ref())?;
        println!(
            "| {name} | {} | {} | {:.0} |",
            s.starts[0] + s.starts[1],
            gaitd_train::report::ratio_cells(&s.all),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
