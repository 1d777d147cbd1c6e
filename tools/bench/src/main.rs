//! `gaitd-bench`: the planner benchmarks, run in one go and printed as one table.
//!
//! 1. This core's FMA peak at 128, 256 and 512 bits (independent FMA chains).
//! 2. MLP kernel throughput on the planner's layer shapes, against the peak of its width.
//! 3. Plan latency (p50 / p99 / p99.9, and its breakdown) for the `paper` and `realtime`
//!    profiles on random weights of the paper's shapes: with the dynamics' rolled-out velocity
//!    (the algorithm the JAX reference runs), then as they ship (the estimator on the
//!    rolled-out frames).
//! 4. The same plans in jit-compiled JAX (tools/bench/jax), pinned to the same core.
//!
//! Everything runs pinned to one core (`--core`), so the ratios compare like with like.

mod kernels;
mod overrun;
mod peak;
mod plans;
mod roofline;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Parser;
use gaitd_mlp::{Activation, Kernel};
use gaitd_planner::{PlannerConfig, RolloutVelocity};
use gaitd_weights::Dreamer;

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
    /// Plans per variant of the deadline-overrun benchmark (0 skips it).
    #[arg(long, default_value_t = 200)]
    overrun_plans: usize,
    /// Planner threads of the multi-core paper-plan row (1 skips it); the workers run on the
    /// other online cores.
    #[arg(long, default_value_t = 2)]
    threads: usize,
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

/// One row of the table; empty cells stay blank.
#[derive(Default)]
struct Row {
    what: String,
    by: String,
    config: String,
    p50: Option<f64>,
    p99: Option<f64>,
    p999: Option<f64>,
    max: Option<f64>,
    gflops: Option<f64>,
    peak_share: String,
    detail: String,
}

const HEADER: &str = "| benchmark | implementation | configuration | p50 ms | p99 ms | p99.9 ms | max ms | GFLOP/s | % of peak | detail |\n|---|---|---|---|---|---|---|---|---|---|";

fn print_row(out: &mut String, r: &Row) {
    let ms = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.3}"));
    let line = format!(
        "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
        r.what,
        r.by,
        r.config,
        ms(r.p50),
        ms(r.p99),
        ms(r.p999),
        ms(r.max),
        r.gflops.map_or(String::new(), |g| format!("{g:.1}")),
        r.peak_share,
        r.detail
    );
    println!("{line}");
    let _ = writeln!(out, "{line}");
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    pin(cli.core)?;
    let mut out = String::new();
    let title = format!(
        "gaitd planner benchmark, one table, everything pinned to core {}\n\nCPU: {}\n",
        cli.core,
        gaitd_stallprobe::cpu_description()
    );
    println!("{title}\n{HEADER}");
    let _ = writeln!(out, "{title}\n{HEADER}");

    // 1. Peaks.
    let skip = cli.plans_only;
    let peaks = peak_rows(&mut out, skip);
    // 2. Kernels.
    let widest = peaks.iter().filter_map(|p| p.1).fold(0.0, f64::max);
    kernel_rows(&mut out, &peaks, widest, skip);

    // 3. Plans.
    let weights_dir = std::env::temp_dir().join(format!("gaitd-bench-weights-{}", std::process::id()));
    gaitd_weights::write_random(&weights_dir, 1, &gaitd_weights::PAPER_HIDDEN)
        .context("writing random weights")?;
    let dreamer = gaitd_weights::load(&weights_dir)?;
    // The algorithm the JAX reference runs (and the roofline splits): the dynamics predicts
    // the rolled-out velocity. The profiles' own setting, the estimator on the rolled-out
    // frames, after it.
    let by_dynamics = |c: PlannerConfig| PlannerConfig {
        rollout_velocity: RolloutVelocity::Dynamics,
        ..c
    };
    let profiles = [
        (by_dynamics(PlannerConfig::paper()), cli.paper_plans),
        (by_dynamics(PlannerConfig::realtime()), cli.realtime_plans),
    ];
    let rust_p50 = plan_rows(&mut out, &dreamer, &profiles, cli.threads)?;
    estimator_plan_rows(&mut out, &dreamer, &profiles, &rust_p50)?;

    // 3b. The roofline of the paper plan with the best kernel.
    if !skip {
        roofline_rows(&mut out, &dreamer, widest, &rust_p50)?;
    }

    // 4. The realtime budget calibrated on this core at 330 Hz, with the widest kernel and
    // with the portable one, at SCHED_FIFO 80 where permitted (as the daemon does at start-up).
    calibration_rows(&mut out, &dreamer)?;

    // 5. Deadline overrun with the core slowed while the plan works.
    if cli.overrun_plans > 0 {
        overrun_rows(&mut out, &dreamer, cli.overrun_plans, cli.core);
    }

    // 6. JAX.
    if !cli.no_jax {
        jax_rows(&mut out, &cli, &weights_dir, &profiles, &rust_p50)?;
    }
    // 7. The widest peak again: on a shared host it moves while the table runs (other
    // tenants on the same physical core), and this row shows by how much.
    peak_again_row(&mut out, &peaks);
    let note = "\nGFLOP/s of a plan: the multiply-adds of the plain algorithm (every policy forward over its whole \
                30-frame input) × 2 / p50. gaitd factors the policy's first layer by frame and does less work in its \
                warm start, so its plan figure is an equivalent rate.";
    println!("{note}");
    out.push_str(note);
    out.push('\n');
    let _ = std::fs::remove_dir_all(&weights_dir);
    if let Some(path) = &cli.out {
        std::fs::write(path, &out).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The FMA peak per vector width (none with `skip`), each with its row.
fn peak_rows(out: &mut String, skip: bool) -> Vec<(u32, Option<f64>)> {
    let peaks: Vec<(u32, Option<f64>)> = [128, 256, 512]
        .into_iter()
        .filter(|_| !skip)
        .map(|b| (b, peak::fma_peak_gflops(b)))
        .collect();
    for (b, p) in &peaks {
        print_row(
            out,
            &Row {
                what: "FMA peak".into(),
                by: format!("{b}-bit FMA chains"),
                config: "12 independent chains".into(),
                gflops: *p,
                peak_share: if p.is_some() { "100%".into() } else { "n/a".into() },
                ..Row::default()
            },
        );
    }
    peaks
}

/// Every available kernel on the planner's layer shapes (none with `skip`; the scalar one
/// only on the small batches), against the peak of its width and the widest peak.
fn kernel_rows(out: &mut String, peaks: &[(u32, Option<f64>)], widest: f64, skip: bool) {
    let peak_of = |bits: u32| peaks.iter().find(|p| p.0 == bits).and_then(|p| p.1);
    let shapes: [(&str, &[usize], usize); 4] = [
        ("dynamics 85-256-128-73, batch 530", &[85, 256, 128, 73], 530),
        ("dynamics 85-256-128-73, batch 64", &[85, 256, 128, 73], 64),
        ("policy 2190-256-128-12, batch 30", &[2190, 256, 128, 12], 30),
        (
            "estimator 2190-256-128-3, batch 1 (per tick)",
            &[2190, 256, 128, 3],
            1,
        ),
    ];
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
            let own = peak_of(bits).map_or("–".into(), |p| format!("{:.0}% of {bits}-bit", 100.0 * g / p));
            print_row(
                out,
                &Row {
                    what: "MLP kernel".into(),
                    by: kernel.name().into(),
                    config: format!("{name}, ELU"),
                    gflops: Some(g),
                    peak_share: own,
                    detail: if widest > 0.0 {
                        format!("{:.0}% of the widest peak", 100.0 * g / widest)
                    } else {
                        String::new()
                    },
                    ..Row::default()
                },
            );
        }
    }
}

/// A plan profile and its plan count, as the table's configuration cell says it.
fn describe(cfg: &PlannerConfig, n: usize) -> String {
    format!(
        "{}: H {} N {} M {} Mπ {} ({} sample-steps), rollout velocity from the {}, {n} plans",
        cfg.profile,
        cfg.horizon,
        cfg.iterations,
        cfg.samples,
        cfg.policy_samples,
        cfg.sample_steps(),
        match cfg.rollout_velocity {
            RolloutVelocity::Estimator => "estimator",
            RolloutVelocity::Dynamics => "dynamics",
        }
    )
}

/// One plan-latency row of `r`.
fn plan_row(
    out: &mut String,
    cfg: &PlannerConfig,
    n: usize,
    by: String,
    r: &plans::PlanResult,
    detail: String,
) {
    print_row(
        out,
        &Row {
            what: "plan".into(),
            by,
            config: describe(cfg, n),
            p50: Some(r.total.p50),
            p99: Some(r.total.p99),
            p999: Some(r.total.p999),
            max: Some(r.total.max),
            gflops: Some(r.gflops),
            detail,
            ..Row::default()
        },
    );
}

/// Each profile as it ships (the estimator on the rolled-out frames), one thread, against the
/// same profile with the dynamics' velocity (`rust_p50`).
fn estimator_plan_rows(
    out: &mut String,
    dreamer: &Dreamer,
    profiles: &[(PlannerConfig, usize)],
    rust_p50: &[(PlannerConfig, f64)],
) -> Result<()> {
    for ((cfg, n), (_, base)) in profiles.iter().zip(rust_p50) {
        let cfg = PlannerConfig {
            rollout_velocity: RolloutVelocity::Estimator,
            ..cfg.clone()
        };
        let r = plans::time_plans(dreamer, cfg.clone(), *n)?;
        let detail = format!(
            "{:.2}× the plan with the dynamics' velocity at p50; p50 warm start {:.3} / rollouts {:.3} ms",
            r.total.p50 / base,
            r.warm.p50,
            r.rollout.p50
        );
        plan_row(out, &cfg, *n, format!("gaitd ({})", r.kernel), &r, detail);
    }
    Ok(())
}

/// The plan latency of each profile on one thread (and the paper plan on `threads` too).
/// Returns each profile's p50.
fn plan_rows(
    out: &mut String,
    dreamer: &Dreamer,
    profiles: &[(PlannerConfig, usize)],
    threads: usize,
) -> Result<Vec<(PlannerConfig, f64)>> {
    let mut rust_p50 = Vec::new();
    for (cfg, n) in profiles {
        let r = plans::time_plans(dreamer, cfg.clone(), *n)?;
        let detail = format!(
            "p50 warm start {:.3} / rollouts {:.3} / refit {:.3} ms",
            r.warm.p50, r.rollout.p50, r.refit.p50
        );
        plan_row(out, cfg, *n, format!("gaitd ({})", r.kernel), &r, detail);
        rust_p50.push((cfg.clone(), r.total.p50));
        if cfg.profile == "paper" && threads > 1 {
            threaded_plan_row(out, dreamer, cfg, *n, threads, &r)?;
        }
    }
    Ok(rust_p50)
}

/// The paper plan on `threads` threads, against its 1-thread result `one`.
fn threaded_plan_row(
    out: &mut String,
    dreamer: &Dreamer,
    cfg: &PlannerConfig,
    n: usize,
    threads: usize,
    one: &plans::PlanResult,
) -> Result<()> {
    let rk = plans::time_plans(
        dreamer,
        PlannerConfig {
            threads,
            ..cfg.clone()
        },
        n,
    )?;
    let detail = format!(
        "{:.2}× the 1-thread plan at p50; plans {} the 1-thread plans (same seed); p50 rollouts {:.3} ms",
        one.total.p50 / rk.total.p50,
        if rk.plans_hash == one.plans_hash {
            "identical to"
        } else {
            "DIFFERENT from"
        },
        rk.rollout.p50
    );
    let by = format!("gaitd ({}, {} threads)", rk.kernel, rk.threads);
    plan_row(out, cfg, n, by, &rk, detail);
    Ok(())
}

/// Each layer of the paper plan timed alone with the best kernel, then the whole plan
/// against the sum of its layers.
fn roofline_rows(
    out: &mut String,
    dreamer: &Dreamer,
    peak: f64,
    rust_p50: &[(PlannerConfig, f64)],
) -> Result<()> {
    let kernel = Kernel::best();
    let chunk = gaitd_planner::Model::new(dreamer, PlannerConfig::paper())?.chunk_rows();
    let shapes = roofline::paper_shapes(chunk);
    let mut per_net: Vec<(&str, f64)> = Vec::new();
    let mut real_flops = 0.0;
    let mut separate_first = 0.0;
    for s in &shapes {
        let t = roofline::time_layer(kernel, s);
        if s.net == "dynamics" && s.layer.starts_with("1, steps") {
            separate_first = t.gflops(s);
        }
        let plan_ms = t.full_s * 1e3 * s.rows_per_plan as f64 / s.batch as f64;
        real_flops += 2.0 * (s.inputs * s.outputs * s.rows_per_plan) as f64;
        if s.rows_per_plan > 0 {
            match per_net.iter_mut().find(|(n, _)| *n == s.net) {
                Some((_, ms)) => *ms += plan_ms,
                None => per_net.push((s.net, plan_ms)),
            }
        }
        print_row(
            out,
            &roofline_layer_row(kernel, s, &t, peak, plan_ms, separate_first),
        );
    }
    if let Some((_, p50)) = rust_p50.iter().find(|(c, _)| c.profile == "paper") {
        let layers: f64 = per_net.iter().map(|(_, ms)| ms).sum();
        let parts: Vec<String> = per_net.iter().map(|(n, ms)| format!("{n} {ms:.1}")).collect();
        let real = real_flops / (p50 * 1e-3) * 1e-9;
        print_row(
            out,
            &Row {
                what: "roofline".into(),
                by: kernel.name().into(),
                config: "whole paper plan, 1 thread: its layers timed alone against the plan".into(),
                p50: Some(*p50),
                gflops: Some(real),
                peak_share: format!("{:.0}%", 100.0 * real / peak),
                detail: format!(
                    "the layers above add up to {layers:.1} ms ({:.0}% of the plan: {}); the other {:.1} ms ({:.0}%) is sampling, grounding, normalising, returns, the warm start's first layer and the refit",
                    100.0 * layers / p50,
                    parts.join(", "),
                    p50 - layers,
                    100.0 * (p50 - layers) / p50
                ),
                ..Row::default()
            },
        );
    }
    Ok(())
}

/// One layer's roofline row: where its time goes (activation, packing, padding, the FMA
/// loop), where its weights live, and its share of a paper plan (`plan_ms`), or for a lever
/// not used its rate against the separate first layers (`separate_first`).
fn roofline_layer_row(
    kernel: Kernel,
    s: &roofline::Shape,
    t: &roofline::LayerTiming,
    peak: f64,
    plan_ms: f64,
    separate_first: f64,
) -> Row {
    let flops = 2.0 * (s.inputs * s.outputs * s.batch) as f64;
    let act = (t.full_s - t.identity_s).max(0.0) / t.full_s;
    let pack = t.pack_s / t.full_s;
    let pad = (t.padded_outputs - s.outputs) as f64 / t.padded_outputs as f64;
    let fma_loop =
        flops * t.padded_outputs as f64 / s.outputs as f64 / (t.identity_s - t.pack_s).max(1e-12) * 1e-9;
    let weights = 4 * s.inputs * t.padded_outputs;
    Row {
        what: "roofline".into(),
        by: kernel.name().into(),
        config: format!(
            "{} layer {}: {}→{} {:?}, batch {}",
            s.net, s.layer, s.inputs, s.outputs, s.activation, s.batch
        ),
        p50: Some(t.full_s * 1e3),
        gflops: Some(t.gflops(s)),
        peak_share: format!("{:.0}%", 100.0 * t.gflops(s) / peak),
        detail: format!(
            "time: activation {:.0}%, packing {:.0}%, padding {:.0}%; FMA loop at {:.0}% of peak; weights {} KiB in {}; {}",
            100.0 * act,
            100.0 * pack,
            100.0 * pad * (1.0 - act - pack),
            100.0 * fma_loop / peak,
            weights / 1024,
            roofline::cache_level_holding(weights),
            if s.rows_per_plan > 0 {
                format!("{plan_ms:.1} ms per paper plan")
            } else {
                format!(
                    "{:.1} GFLOP/s against {:.1} for the two 85→256 products apart",
                    t.gflops(s),
                    separate_first
                )
            }
        ),
        ..Row::default()
    }
}

/// The realtime budget calibrated at 330 Hz with the widest and the portable kernel, at
/// SCHED_FIFO 80 where permitted; back to normal priority after.
fn calibration_rows(out: &mut String, dreamer: &Dreamer) -> Result<()> {
    let period_ns = 1_000_000_000 / 330;
    let fifo = overrun::set_fifo(80);
    for kernel in ["auto", "glam"] {
        let cfg = PlannerConfig {
            kernel: kernel.into(),
            ..PlannerConfig::realtime()
        };
        let model = gaitd_planner::Model::new(dreamer, cfg)?;
        let spec =
            gaitd_planner::CalibrationSpec::for_period(period_ns, gaitd_planner::DEFAULT_CALIBRATION_SHARE);
        let pace = gaitd_planner::calibrate::Pacing {
            now: gaitd_rt::monotonic_ns,
            sleep_until: gaitd_rt::sleep_until,
        };
        let c = gaitd_planner::calibrate::calibrate(&model, &plans::observation(), &spec, pace)?;
        let t = c.timing();
        let b = c.budget();
        print_row(
            out,
            &Row {
                what: "calibration".into(),
                by: format!("gaitd ({})", c.kernel),
                config: format!(
                    "realtime at 330 Hz, plans on the tick grid: chose H {} {b} ({} sample-steps, rung {} of {}{})",
                    c.horizon,
                    c.rungs[c.chosen].sample_steps,
                    c.chosen,
                    c.rungs.len() - 1,
                    if c.verified { "" } else { ", not verified" }
                ),
                p50: t.map(|t| t.p50_ns as f64 * 1e-6),
                p99: t.map(|t| t.p99_ns as f64 * 1e-6),
                p999: t.map(|t| t.p999_ns as f64 * 1e-6),
                max: t.map(|t| t.max_ns as f64 * 1e-6),
                detail: format!(
                    "p99.9 limit {:.2} ms; {} plans; took {:.2} s; {}",
                    c.limit_ns as f64 * 1e-6,
                    t.map_or(0, |t| t.plans),
                    c.elapsed_ns as f64 * 1e-9,
                    if fifo { "SCHED_FIFO 80" } else { "normal priority" }
                ),
                ..Row::default()
            },
        );
    }

    overrun::set_normal();
    Ok(())
}

/// The paper plan's deadline overrun with the core slowed in bursts, with the deadline
/// checked per rollout step and per chunk; a variant that cannot run is skipped with a line.
fn overrun_rows(out: &mut String, dreamer: &Dreamer, plans: usize, core: usize) {
    let cfg = PlannerConfig::paper();
    let variants = [
        (8192, 1.5, "checked once per rollout step, 1.5× reserve ([D])"),
        (
            0,
            cfg.deadline_safety,
            "checked before every chunk of rows, 4× reserve",
        ),
    ];
    for (chunk, safety, how) in variants {
        let cfg = PlannerConfig {
            deadline_safety: safety,
            ..cfg.clone()
        };
        match overrun::measure(dreamer, &cfg, chunk, plans, core) {
            Ok(r) => print_row(
                out,
                &Row {
                    what: "deadline overrun".into(),
                    by: format!("deadline {how}"),
                    config: format!(
                        "paper budget (steps of {} rows{}), deadline at 60 % of the plan, core slowed in bursts, {} plans",
                        cfg.samples,
                        if chunk == 0 { format!(", chunks of {}", r.chunk_rows) } else { String::new() },
                        r.plans
                    ),
                    p50: Some(r.overrun.p50),
                    p99: Some(r.overrun.p99),
                    p999: Some(r.overrun.p999),
                    max: Some(r.overrun.max),
                    detail: format!(
                        "end − deadline; {} of {} plans ended late, {} by more than the daemon's 0.3 ms plan margin",
                        r.late, r.plans, r.past_margin
                    ),
                    ..Row::default()
                },
            ),
            Err(e) => println!("deadline overrun: skipped ({e})"),
        }
    }
}

/// The same plans in jit-compiled JAX on the same core, against gaitd's p50.
fn jax_rows(
    out: &mut String,
    cli: &Cli,
    weights_dir: &Path,
    profiles: &[(PlannerConfig, usize)],
    rust_p50: &[(PlannerConfig, f64)],
) -> Result<()> {
    if !cli.jax_python.exists() {
        bail!(
            "{} not found: run tools/bench/jax/setup.sh first (or pass --no-jax)",
            cli.jax_python.display()
        );
    }
    for (cfg, n) in profiles {
        let n = (*n).min(if cfg.profile == "paper" { 60 } else { 1000 });
        let j = plans::jax(&cli.jax_python, weights_dir, cfg, n, cli.core)?;
        let ours = rust_p50
            .iter()
            .find(|(c, _)| c.profile == cfg.profile)
            .map(|(_, p)| *p);
        print_row(
            out,
            &Row {
                what: "plan".into(),
                by: format!("JAX {} (jit, CPU)", j.version),
                config: describe(cfg, n),
                p50: Some(j.p50),
                p99: Some(j.p99),
                p999: Some(j.p999),
                max: Some(j.max),
                gflops: Some(j.gflops),
                detail: ours.map_or(String::new(), |o| {
                    format!("gaitd is {:.2}× faster at p50", j.p50 / o)
                }),
                ..Row::default()
            },
        );
    }
    Ok(())
}

/// The widest measured peak again, as a share of its value at the start.
fn peak_again_row(out: &mut String, peaks: &[(u32, Option<f64>)]) {
    if let Some(&(bits, Some(first))) = peaks.iter().rev().find(|p| p.1.is_some()) {
        let again = peak::fma_peak_gflops(bits);
        print_row(
            out,
            &Row {
                what: "FMA peak".into(),
                by: format!("{bits}-bit FMA chains"),
                config: "12 independent chains, again at the end of the run".into(),
                gflops: again,
                peak_share: again.map_or(String::new(), |g| format!("{:.0}%", 100.0 * g / first)),
                detail: "of the peak measured at the start".into(),
                ..Row::default()
            },
        );
    }
}
