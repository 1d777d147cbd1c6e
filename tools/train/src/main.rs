//! `gaitd-train`: the whole training pipeline in one command (see the crate README).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use gaitd_expert::ExpertConfig;
use gaitd_train::closed_loop;
use gaitd_train::pipeline::{self, Preset};

#[derive(Parser)]
#[command(
    version,
    about = "Trains the dreamer from the convex-MPC expert and writes a weights directory"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Collect, clone, DAgger, train dynamics/reward/value, export, report, into a new --out
    /// (data/, checkpoints/, weights/, report/).
    Run {
        /// full (make train), quick (minutes), smoke (seconds, for the tests) or a preset file
        /// (.toml, every field).
        #[arg(long, default_value = "full")]
        preset: String,
        /// A new directory; default target/train/run-<unix time>.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        seed: Option<u64>,
        /// Gaussian noise (action units) on the executed action of the expert-driven episodes,
        /// in place of the preset's (0: none; the expert corrects what the noise does).
        #[arg(long)]
        expert_noise: Option<f64>,
        /// Expert configuration (TOML, as gaitd-expert --config).
        #[arg(long)]
        expert_config: Option<PathBuf>,
        /// Unix seconds by which the run should end (`make train`: an hour after it started,
        /// the build included): the DAgger rounds after the first stop where one more and the
        /// stages after them would not fit. The report says how many ran.
        #[arg(long)]
        deadline: Option<u64>,
    },
    /// A named preset as TOML, to start a preset file from (`--preset FILE.toml`).
    Preset { name: String },
    /// The stages after the DAgger rounds again (the policy's final fit on the aggregate, the
    /// planner's models, export, report), with a preset's epochs, on a finished run's data and
    /// networks: into a new --out, written whole or not at all.
    Refit {
        /// The finished run (data/, checkpoints/, weights/, report/metrics.json).
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Its seed, hold-out share, hidden sizes, horizon and γ must be the run's.
        #[arg(long, default_value = "full")]
        preset: String,
        /// DAgger rounds more before those stages, numbered on from the run's last (the
        /// estimator and the policy train on from the run's).
        /// The run's expert (its data manifest's configuration) labels them.
        #[arg(long, default_value_t = 0)]
        rounds: usize,
        /// Keep the policy, estimator and normalisation of these weights and fit only the
        /// planner's models, on the run's data as that estimator frames it and the preset's
        /// model data collected with that policy (no --rounds; no final policy fit).
        #[arg(long)]
        policy_of: Option<PathBuf>,
        /// Start the dynamics, reward and value from a run's checkpoints
        /// (checkpoints/{dynamics,reward,value}.safetensors) or from a weights directory's nets
        /// (the same hidden sizes; its normalisation must be that of the weights framing the
        /// data, as with --policy-of the same directory) instead of fresh nets: they train on,
        /// with the preset's epochs, on this refit's data.
        #[arg(long)]
        models_from: Option<PathBuf>,
    },
    /// The cloned policy in closed loop through the real processes (`gaitd --mode policy`
    /// beside `gaitd-sim --lockstep`): the named gaits at each speed and random gait vectors.
    /// Writes closed_loop.md and closed_loop.json into --out.
    ClosedLoop {
        #[arg(long, default_value = "weights/trained")]
        weights: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_delimiter = ',', default_value = "0.5,1.0,1.5,2.0")]
        speeds: Vec<f64>,
        /// Random gait vectors (the expert's distribution).
        #[arg(long, default_value_t = 100)]
        random: usize,
        /// Measured window after the ramp, s.
        #[arg(long, default_value_t = 20.0)]
        window: f64,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Process pairs at a time.
        #[arg(long, default_value_t = 2)]
        parallel: usize,
        /// The expert's results to compare with.
        #[arg(long, default_value = "tools/expert/results/expert_eval.csv")]
        expert_csv: PathBuf,
        /// What drives the robot.
        #[arg(long, value_enum, default_value_t = closed_loop::Driver::Policy)]
        driver: closed_loop::Driver,
        /// Daemon config (TOML) for every cell. Default for the planner: gaitd-demo's
        /// (tools/demo/mppi-trained.toml); none for the clone.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// A finished run's report (metrics.md, losses.png) written again from its metrics.json,
    /// as this build renders it.
    Report {
        /// The run's directory (report/metrics.json).
        #[arg(long)]
        run: PathBuf,
    },
    /// A finished run's held-out episodes, per data source (expert, each DAgger round), replayed
    /// through the planner crate's policy path: action error / variance and the estimator's
    /// forward-velocity bias by commanded speed. Writes report/held_out_by_source.{md,json}.
    Evaluate {
        /// The run's directory (data/, report/metrics.json).
        #[arg(long)]
        run: PathBuf,
        /// Default: the run's own weights/.
        #[arg(long)]
        weights: Option<PathBuf>,
    },
    /// The dynamics of a weights directory (default: the run's own) on a finished run's
    /// held-out episodes, rolled out as the planner does: all of them, those with labels and
    /// the model data apart. Writes dynamics_held_out.{md,json} into --out.
    ScoreDynamics {
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        weights: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
}

fn report(run: &Path) -> anyhow::Result<()> {
    let m = pipeline::load_metrics(run)?;
    gaitd_train::report::write(&run.join("report"), &m)
}

fn evaluate(run: &Path, weights: Option<PathBuf>) -> anyhow::Result<()> {
    let weights = weights.unwrap_or_else(|| run.join("weights"));
    let rows = gaitd_train::evaluate::by_source(run, &weights)?;
    let md = gaitd_train::evaluate::markdown(&rows, &weights, run);
    let report = run.join("report");
    gaitd_expert::write_atomic(
        &report.join("held_out_by_source.json"),
        serde_json::to_string_pretty(&rows)?.as_bytes(),
    )
    .and_then(|_| gaitd_expert::write_atomic(&report.join("held_out_by_source.md"), md.as_bytes()))
    .map_err(anyhow::Error::msg)?;
    print!("{md}");
    Ok(())
}

fn score_dynamics(run: &Path, weights: Option<PathBuf>, out: &Path) -> anyhow::Result<()> {
    let h = pipeline::score_dynamics(run, weights.as_deref())?;
    let weights = weights.unwrap_or_else(|| run.join("weights"));
    let md = gaitd_train::report::held_out_dynamics_markdown(&h, run, &weights);
    std::fs::create_dir_all(out).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
    gaitd_expert::write_atomic(
        &out.join("dynamics_held_out.json"),
        serde_json::to_string_pretty(&h)?.as_bytes(),
    )
    .and_then(|_| gaitd_expert::write_atomic(&out.join("dynamics_held_out.md"), md.as_bytes()))
    .map_err(anyhow::Error::msg)?;
    print!("{md}");
    Ok(())
}

fn closed_loop(
    driver: closed_loop::Driver,
    config: Option<&Path>,
    weights: &Path,
    out: &Path,
    specs: &[closed_loop::CellSpec],
    parallel: usize,
    expert_csv: &Path,
) -> anyhow::Result<()> {
    gaitd_weights::load(weights).map_err(|e| anyhow::anyhow!("weights {}: {e}", weights.display()))?;
    if let Some(c) = config {
        std::fs::metadata(c).map_err(|e| anyhow::anyhow!("--config {}: {e}", c.display()))?;
    }
    let expert = closed_loop::expert_grid(expert_csv)?;
    std::fs::create_dir_all(out)?;
    let work = out.join("work");
    let t = std::time::Instant::now();
    let daemon = closed_loop::Daemon {
        driver,
        config,
        weights,
    };
    let cells = closed_loop::run(&closed_loop::bin_dir()?, &daemon, specs, &work, parallel)?;
    let _ = std::fs::remove_dir_all(&work);
    let mut md = closed_loop::markdown(&cells, &expert, &daemon, &gaitd_train::report::cpu());
    md.push_str(&format!(
        "\n{} cells in {:.1} min, {parallel} pairs at a time.\n",
        cells.len(),
        t.elapsed().as_secs_f64() / 60.0
    ));
    std::fs::write(
        out.join("closed_loop.json"),
        serde_json::to_string_pretty(&cells)?,
    )?;
    std::fs::write(out.join("closed_loop.md"), &md)?;
    print!("{md}");
    Ok(())
}

/// Where a run or refit left its weights and report, or why it failed (exit 1).
fn finished(out: &Path, result: anyhow::Result<pipeline::Metrics>) -> ExitCode {
    match result {
        Ok(m) => {
            println!(
                "weights in {}, report in {} ({:.1} min in all)",
                out.join("weights").display(),
                out.join("report/metrics.md").display(),
                m.total_s / 60.0
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("gaitd-train: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn main() -> ExitCode {
    gaitd_train::mlp::retain_freed_memory();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Preset { name } => match Preset::by_name(&name).map(|p| toml::to_string(&p)) {
            Ok(Ok(t)) => {
                print!("{t}");
                ExitCode::SUCCESS
            }
            Ok(Err(e)) => {
                eprintln!("gaitd-train: {e}");
                ExitCode::from(1)
            }
            Err(e) => {
                eprintln!("gaitd-train: {e}");
                ExitCode::from(2)
            }
        },
        Cmd::Refit {
            run,
            out,
            preset,
            rounds,
            policy_of,
            models_from,
        } => {
            let p = match Preset::load(&preset) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("gaitd-train: {e:#}");
                    return ExitCode::from(2);
                }
            };
            finished(
                &out,
                pipeline::refit(
                    &run,
                    &out,
                    &p,
                    rounds,
                    policy_of.as_deref(),
                    models_from.as_deref(),
                ),
            )
        }
        Cmd::Report { run } => match report(&run) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("gaitd-train: {e:#}");
                ExitCode::from(1)
            }
        },
        Cmd::Evaluate { run, weights } => match evaluate(&run, weights) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("gaitd-train: {e:#}");
                ExitCode::from(1)
            }
        },
        Cmd::ScoreDynamics { run, weights, out } => match score_dynamics(&run, weights, &out) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("gaitd-train: {e:#}");
                ExitCode::from(1)
            }
        },
        Cmd::ClosedLoop {
            weights,
            out,
            speeds,
            random,
            window,
            seed,
            parallel,
            expert_csv,
            driver,
            config,
        } => {
            if !(window.is_finite() && window > 0.0)
                || speeds.iter().any(|v| !(v.is_finite() && (0.0..=3.0).contains(v)))
            {
                eprintln!("gaitd-train: --window must be > 0 s and --speeds in [0, 3] m/s");
                return ExitCode::from(2);
            }
            let specs = closed_loop::cells(&speeds, random, window, seed);
            let config = config.or_else(|| driver.default_config());
            match closed_loop(
                driver,
                config.as_deref(),
                &weights,
                &out,
                &specs,
                parallel,
                &expert_csv,
            ) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("gaitd-train: {e:#}");
                    ExitCode::from(1)
                }
            }
        }
        Cmd::Run {
            preset,
            out,
            seed,
            expert_noise,
            expert_config,
            deadline,
        } => {
            let mut p = match Preset::load(&preset) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("gaitd-train: {e:#}");
                    return ExitCode::from(2);
                }
            };
            if let Some(s) = seed {
                p.seed = s;
            }
            if let Some(n) = expert_noise {
                if !(n.is_finite() && (0.0..=1.0).contains(&n)) {
                    eprintln!("gaitd-train: --expert-noise must be in [0, 1] (action units), got {n}");
                    return ExitCode::from(2);
                }
                p.expert_noise = n;
            }
            let expert = match expert_config {
                None => ExpertConfig::default(),
                Some(path) => match std::fs::read_to_string(&path)
                    .map_err(|e| e.to_string())
                    .and_then(|t| toml::from_str::<ExpertConfig>(&t).map_err(|e| e.to_string()))
                    .and_then(|c| c.validate().map(|_| c))
                {
                    Ok(c) => c,
                    Err(e) => {
                        eprintln!("gaitd-train: expert config {}: {e}", path.display());
                        return ExitCode::from(2);
                    }
                },
            };
            let out = out.unwrap_or_else(pipeline::default_out);
            let deadline = match deadline {
                None => None,
                Some(s) => match std::time::UNIX_EPOCH.checked_add(std::time::Duration::from_secs(s)) {
                    Some(t) => Some(t),
                    None => {
                        eprintln!("gaitd-train: --deadline {s} is not a time this machine can hold");
                        return ExitCode::from(2);
                    }
                },
            };
            if deadline.is_some_and(|d| d <= std::time::SystemTime::now()) {
                eprintln!("gaitd-train: the deadline has passed: one DAgger round only");
            }
            finished(&out, pipeline::run(&out, &p, &expert, deadline))
        }
    }
}
