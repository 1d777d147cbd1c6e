//! `gaitd-expert`: the convex-MPC expert as an evaluation tool (in-process simulators on every
//! core) and as a controller process against the simulator.

mod process;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use gaitd_expert::collect::{CollectOptions, DomainRanges};
use gaitd_expert::episode::{run_episode, Drive, EpisodeSpec, Tick};
use gaitd_expert::eval::{self, EvalSize};
use gaitd_expert::{report, ExpertConfig, Gait};

#[derive(Parser)]
#[command(version, about = "Gait-conditioned convex-MPC expert for the Go1")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args)]
struct EpisodeArgs {
    /// trot, pace, bound or pronk.
    #[arg(long, default_value = "trot")]
    gait: String,
    /// A gait vector (phase, offset, bound) instead of a named gait, e.g. 0.25,0,0.5.
    #[arg(long, value_delimiter = ',')]
    theta: Option<Vec<f64>>,
    /// Stepping frequency, Hz.
    #[arg(long, default_value_t = Gait::FREQ_HZ)]
    freq: f64,
    /// Fraction of the cycle each foot is in stance.
    #[arg(long, default_value_t = Gait::DUTY)]
    duty: f64,
    /// Commanded forward speed, m/s.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    speed: f64,
    /// Measurement window after the ramp, s.
    #[arg(long, default_value_t = 5.0)]
    window: f64,
    /// Expert configuration (TOML); defaults when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Per-tick trace (CSV).
    #[arg(long)]
    trace: Option<PathBuf>,
}

#[derive(Subcommand)]
enum Cmd {
    /// The expert as a controller process against the simulator (gaitd-sim).
    Run(process::RunArgs),
    /// One in-process episode on flat ground, printed as a summary.
    Episode(EpisodeArgs),
    /// The acceptance evaluation: fixed-gait grid, random gaits, robustness, action space.
    /// Writes expert_eval.{csv,md} and the figures into --out.
    Eval(EvalArgs),
    /// Data generation: random gaits and commands on every core, recorded into safetensors
    /// shards and a dataset.toml manifest in --out (which must not hold a dataset yet).
    Collect(CollectArgs),
}

#[derive(clap::Args)]
struct EvalArgs {
    #[arg(long, default_value = "results/expert")]
    out: PathBuf,
    /// A seconds-long smoke version of every suite.
    #[arg(long)]
    quick: bool,
    #[arg(long, default_value_t = 2026)]
    seed: u64,
    /// Only these suites (grid, action_space, random, robust); all by default.
    #[arg(long, value_delimiter = ',')]
    suites: Vec<String>,
    /// Number of random gait vectors (default 200, 4 with --quick).
    #[arg(long)]
    random_gaits: Option<usize>,
    /// Expert configuration (TOML) for every episode; defaults when absent.
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(clap::Args)]
struct CollectArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Length of each episode, s.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Mean time between command changes, s.
    #[arg(long, default_value_t = 4.0)]
    segment: f64,
    #[arg(long, default_value_t = 10)]
    episodes_per_shard: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Expert configuration (TOML); defaults when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// No domain randomisation: nominal robot, default ground, no latency, no pushes.
    #[arg(long, conflicts_with = "domain")]
    nominal: bool,
    /// Domain ranges (TOML, `DomainRanges`: every field optional, unknown fields an error).
    #[arg(long)]
    domain: Option<PathBuf>,
    /// Gaussian noise on the executed action, action units (the expert keeps labelling).
    #[arg(long, default_value_t = 0.0)]
    action_noise: f64,
    /// Send the expert's torques instead of driving through the action space (the old data).
    #[arg(long)]
    torque: bool,
    /// The first N episodes steady: nominal robot and ground, no pushes, one gait and speed.
    #[arg(long, default_value_t = 0)]
    steady: usize,
}

fn load_config(path: &Option<PathBuf>) -> anyhow::Result<ExpertConfig> {
    match path {
        Some(p) => ExpertConfig::from_file(p).map_err(anyhow::Error::msg),
        None => Ok(ExpertConfig::default()),
    }
}

fn episode(a: &EpisodeArgs) -> anyhow::Result<()> {
    let (freq, duty, speed, window) = (a.freq, a.duty, a.speed, a.window);
    let mut g = match &a.theta {
        Some(t) if t.len() == 3 => Gait::new([t[0], t[1], t[2]], freq),
        Some(t) => anyhow::bail!("--theta takes three values (phase,offset,bound), got {}", t.len()),
        None => Gait::by_name(&a.gait).ok_or_else(|| anyhow::anyhow!("unknown gait {:?}", a.gait))?,
    };
    g.freq_hz = freq;
    g.duty = duty;
    g.validate().map_err(anyhow::Error::msg)?;
    if !(speed.is_finite() && speed.abs() <= 3.0 && window.is_finite() && window > 0.0) {
        anyhow::bail!("speed must be within ±3 m/s and the window > 0 s");
    }
    let mut spec = EpisodeSpec::flat(g, speed, window);
    spec.set_expert(load_config(&a.config)?);
    let t0 = std::time::Instant::now();
    let mut rows = Vec::new();
    let mut hook = |k: &Tick| {
        let (o, out, f) = (k.obs, k.out, k.out.forces);
        let stance: String = out.stance.iter().map(|s| if *s { '1' } else { '0' }).collect();
        rows.push(format!(
            "{:.4},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3},{stance},{:.1},{:.1},{:.1},{:.1},{:.1},{:.1},{:.1},{:.1}",
            k.t,
            o.base_vel_world[0],
            o.base_vel_world[1],
            o.base_pos[2],
            out.cmd_filtered[0],
            o.gyro[0],
            o.gyro[1],
            o.gyro[2],
            f[0][0],
            f[0][2],
            f[1][0],
            f[1][2],
            f[2][0],
            f[2][2],
            f[3][0],
            f[3][2]
        ));
    };
    let r = run_episode(&spec, a.trace.is_some().then_some(&mut hook as _)).map_err(anyhow::Error::msg)?;
    if let Some(p) = &a.trace {
        let header = "t,vx,vy,z,vcmd,wx,wy,wz,stance,f0x,f0z,f1x,f1z,f2x,f2z,f3x,f3z";
        std::fs::write(p, format!("{header}\n{}\n", rows.join("\n")))
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    println!("{r:#?}\nwall {:.2} s", t0.elapsed().as_secs_f64());
    Ok(())
}

fn eval(a: &EvalArgs) -> anyhow::Result<()> {
    let mut size = if a.quick {
        EvalSize::quick()
    } else {
        EvalSize::full()
    };
    if let Some(n) = a.random_gaits {
        size.random_gaits = n;
    }
    let expert = load_config(&a.config)?;
    let t0 = std::time::Instant::now();
    let rows = eval::run(&size, a.seed, &a.suites, &expert).map_err(anyhow::Error::msg)?;
    let out = &a.out;
    let mut command = format!("gaitd-expert eval --out {} --seed {}", out.display(), a.seed);
    if a.quick {
        command.push_str(" --quick");
    }
    if !a.suites.is_empty() {
        command.push_str(&format!(" --suites {}", a.suites.join(",")));
    }
    if let Some(n) = a.random_gaits {
        command.push_str(&format!(" --random-gaits {n}"));
    }
    if let Some(c) = &a.config {
        command.push_str(&format!(" --config {}", c.display()));
    }
    report::write(out, &rows, &command).map_err(anyhow::Error::msg)?;
    let sim: f64 = rows.iter().map(|r| r.result.sim_s).sum();
    println!(
        "{} episodes, {sim:.0} s simulated in {:.1} s wall on {} threads; report in {}",
        rows.len(),
        t0.elapsed().as_secs_f64(),
        rayon::current_num_threads(),
        out.join("expert_eval.md").display()
    );
    Ok(())
}

fn collect(a: &CollectArgs) -> anyhow::Result<()> {
    let expert = load_config(&a.config)?;
    let size = gaitd_expert::collect::CollectSize {
        episodes: a.episodes,
        episode_s: a.seconds,
        episodes_per_shard: a.episodes_per_shard,
        segment_s: a.segment,
    };
    let out = &a.out;
    let t0 = std::time::Instant::now();
    let opts = CollectOptions {
        domain: match (&a.domain, a.nominal) {
            (Some(p), _) => {
                let text = std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
                toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
            }
            (None, true) => DomainRanges::nominal(),
            (None, false) => DomainRanges::default(),
        },
        drive: if a.torque {
            Drive::Torque
        } else {
            Drive::ActionSpace
        },
        action_noise_std: a.action_noise,
        make_learner: None,
        steady: a.steady,
        labels: true,
    };
    let m = gaitd_expert::collect::collect_opts(out, &size, a.seed, &expert, &opts)
        .map_err(anyhow::Error::msg)?;
    println!(
        "{} episodes ({} fell), {} ticks ({:.0} s simulated) in {:.1} s wall on {} threads; {} shards and dataset.toml in {}",
        m.episodes,
        m.falls,
        m.ticks,
        m.ticks as f64 * m.control_dt_s,
        t0.elapsed().as_secs_f64(),
        rayon::current_num_threads(),
        m.shards.len(),
        out.display()
    );
    let pushes: usize = m.episode_info.iter().map(|e| e.pushes).sum();
    println!("domain (min / mean / max over episodes; {pushes} pushes):");
    for (name, lo, mean, hi) in m.domain_coverage() {
        println!("  {name:<20} {lo:>8.4} {mean:>8.4} {hi:>8.4}");
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Run(args) => match process::run(&args) {
            Ok(code) => std::process::exit(code),
            Err(e) => Err(e),
        },
        Cmd::Episode(a) => episode(&a),
        Cmd::Eval(a) => eval(&a),
        Cmd::Collect(a) => collect(&a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("gaitd-expert: {e:#}");
            ExitCode::from(2)
        }
    }
}
