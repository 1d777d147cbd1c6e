//! `gaitd-bench`: the planner benchmarks, run in one go and printed as one table.
//!
//! 1. This core's FMA peak at 128, 256 and 512 bits (independent FMA chains).
//! 2. MLP kernel throughput on the planner's layer shapes, against the peak of its width.
//! 3. Plan latency (p50 / p99 / p99.9, and its breakdown) for the `paper` and `realtime`
//!    profiles on random weights of the paper's shapes.
//! 4. The same plans in jit-compiled JAX (tools/bench/jax), pinned to the same core.
//!
//! Everything runs pinned to one core (`--core`), so the ratios compare like with like.

mod kernels;
mod peak;
mod plans;

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use gaitd_mlp::{Activation, Kernel};
use gaitd_planner::PlannerConfig;

#[derive(Parser, Debug)]
#[command(
    name = "gaitd-bench",
    about = "Planner benchmarks: FMA peak, MLP kernels, plan latency, JAX reference"
)]
struct Cli {
    /// CPU core to pin this process and the JAX process to.
    #[arg(long, default_value_t = 1)]
    core: usize,
    /// Plans timed for the paper profile.
    #[arg(long, default_value_t = 60)]
    paper_plans: usize,
    /// Plans timed for the realtime profile.
    #[arg(long, default_value_t = 3000)]
    realtime_plans: usize,
    /// Skip the JAX reference.
    #[arg(long)]
    no_jax: bool,
    /// Only the plan-latency rows (no peaks, no kernel table).
    #[arg(long)]
    plans_only: bool,
    /// Python of the JAX environment (made by tools/bench/jax/setup.sh).
    #[arg(long, default_value = "target/jax-venv/bin/python")]
    jax_python: PathBuf,
    /// Also write the table (markdown) here.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn pin(core: usize) -> Result<()> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(core, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            bail!("cannot pin to core {core}: {}", std::io::Error::last_os_error());
        }
    }
    Ok(())
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    pin(cli.core)?;
    let mut out = String::new();
    let _ = writeln!(out, "gaitd planner benchmark, pinned to core {}\n", cli.core);

    // 1. Peaks.
    let skip = cli.plans_only;
    let peaks: Vec<(u32, Option<f64>)> = [128, 256, 512]
        .into_iter()
        .filter(|_| !skip)
        .map(|b| (b, peak::fma_peak_gflops(b)))
        .collect();
    let peak_of = |bits: u32| peaks.iter().find(|p| p.0 == bits).and_then(|p| p.1);
    let _ = writeln!(out, "| FMA peak, one core | GFLOP/s |\n|---|---|");
    for (b, p) in &peaks {
        let _ = writeln!(
            out,
            "| {b}-bit | {} |",
            p.map_or("n/a".into(), |v| format!("{v:.1}"))
        );
    }

    // 2. Kernels.
    let shapes: [(&str, &[usize], usize); 3] = [
        ("dynamics 82-256-128-70, batch 530", &[82, 256, 128, 70], 530),
        ("dynamics 82-256-128-70, batch 64", &[82, 256, 128, 70], 64),
        ("policy 2100-256-128-12, batch 30", &[2100, 256, 128, 12], 30),
    ];
    let _ = writeln!(out, "\n| kernel | width | network (ELU) | GFLOP/s | % of its width's peak | % of widest peak |\n|---|---|---|---|---|---|");
    let widest = peaks.iter().filter_map(|p| p.1).fold(0.0, f64::max);
    for kernel in [Kernel::Scalar, Kernel::Glam, Kernel::Avx2, Kernel::Avx512] {
        if !kernel.available() {
            continue;
        }
        let bits = match kernel {
            Kernel::Scalar => 32,
            Kernel::Glam => 128,
            Kernel::Avx2 => 256,
            Kernel::Avx512 => 512,
        };
        for (name, sizes, batch) in shapes {
            if skip || (kernel == Kernel::Scalar && batch > 64) {
                continue;
            }
            let g = kernels::kernel_gflops(kernel, sizes, Activation::Elu, batch);
            let own = peak_of(bits).map_or("–".into(), |p| format!("{:.0}%", 100.0 * g / p));
            let _ = writeln!(
                out,
                "| {} | {bits} | {name} | {g:.1} | {own} | {:.0}% |",
                kernel.name(),
                100.0 * g / widest
            );
        }
    }
    print!("{out}");

    // 3. Plans.
    let weights_dir = std::env::temp_dir().join(format!("gaitd-bench-weights-{}", std::process::id()));
    gaitd_weights::write_random(&weights_dir, 1, &gaitd_weights::PAPER_HIDDEN)
        .context("writing random weights")?;
    let dreamer = gaitd_weights::load(&weights_dir)?;
    let profiles = [
        (PlannerConfig::paper(), cli.paper_plans),
        (PlannerConfig::realtime(), cli.realtime_plans),
    ];
    let mut rows = String::new();
    let _ = writeln!(rows, "\n| planner | profile | H × N × M + Mπ | sample-steps | plans | p50 ms | p99 ms | p99.9 ms | max ms | warm start / rollouts / refit (p50 ms) | GFLOP/s at p50 ¹ |\n|---|---|---|---|---|---|---|---|---|---|---|");
    let mut rust_p50 = Vec::new();
    for (cfg, n) in &profiles {
        let r = plans::time_plans(&dreamer, cfg.clone(), *n)?;
        let _ = writeln!(
            rows,
            "| gaitd ({}) | {} | {} × {} × {} + {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} / {:.3} / {:.3} | {:.1} |",
            r.kernel,
            cfg.profile,
            cfg.horizon,
            cfg.iterations,
            cfg.samples,
            cfg.policy_samples,
            cfg.sample_steps(),
            n,
            r.total.p50,
            r.total.p99,
            r.total.p999,
            r.total.max,
            r.warm.p50,
            r.rollout.p50,
            r.refit.p50,
            r.gflops
        );
        rust_p50.push((cfg.clone(), r.total.p50));
    }

    // 4. JAX.
    if !cli.no_jax {
        if !cli.jax_python.exists() {
            bail!(
                "{} not found: run tools/bench/jax/setup.sh first (or pass --no-jax)",
                cli.jax_python.display()
            );
        }
        for (cfg, n) in &profiles {
            let n = (*n).min(if cfg.profile == "paper" { 60 } else { 1000 });
            let j = plans::jax(&cli.jax_python, &weights_dir, cfg, n, cli.core)?;
            let _ = writeln!(
                rows,
                "| JAX {} (jit, CPU) | {} | {} × {} × {} + {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | – | {:.1} |",
                j.version,
                cfg.profile,
                cfg.horizon,
                cfg.iterations,
                cfg.samples,
                cfg.policy_samples,
                cfg.sample_steps(),
                n,
                j.p50,
                j.p99,
                j.p999,
                j.max,
                j.gflops
            );
            if let Some((_, ours)) = rust_p50.iter().find(|(c, _)| c.profile == cfg.profile) {
                let _ = writeln!(
                    rows,
                    "| speed-up over JAX | {} | | | | {:.2}× | | | | | |",
                    cfg.profile,
                    j.p50 / ours
                );
            }
        }
    }
    let _ = writeln!(
        rows,
        "\n¹ The multiply-adds of the plain algorithm (every policy forward over its whole 30-frame input) × 2 / p50; \
         gaitd factors the policy's first layer by frame and does less work in its warm start, so its figure is an equivalent rate."
    );
    let _ = std::fs::remove_dir_all(&weights_dir);
    print!("{rows}");
    out.push_str(&rows);
    if let Some(path) = &cli.out {
        std::fs::write(path, &out).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
