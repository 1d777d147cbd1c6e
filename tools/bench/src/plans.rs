//! Plan latency of the Rust planner, and the JAX reference run as a child process.

use std::path::Path;
use std::process::Command;

use anyhow::{bail, Context, Result};
use gaitd_planner::{Model, PlanInput, PlannerConfig};
use gaitd_weights::obs::{slot, OBS_DIM};
use gaitd_weights::Dreamer;

#[derive(Debug, Clone, Copy)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

fn percentiles(ns: &mut [u64]) -> Percentiles {
    ns.sort_unstable();
    let at = |q: f64| ns[((ns.len() as f64 * q).ceil() as usize).clamp(1, ns.len()) - 1] as f64 * 1e-6;
    Percentiles {
        p50: at(0.5),
        p99: at(0.99),
        p999: at(0.999),
        max: at(1.0),
    }
}

pub struct PlanResult {
    pub kernel: &'static str,
    pub total: Percentiles,
    pub warm: Percentiles,
    pub rollout: Percentiles,
    pub refit: Percentiles,
    pub gflops: f64,
    pub threads: usize,
    /// FNV-1a over every timed plan's action and gait bits: equal for equal plans.
    pub plans_hash: u64,
}

/// The standing observation the benchmark plans from (the same as the JAX script's).
pub fn observation() -> [f32; OBS_DIM] {
    let mut o = [0.0; OBS_DIM];
    o[slot::PROJECTED_GRAVITY][2] = -1.0;
    o[slot::GAIT].copy_from_slice(&[0.5, 0.0, 0.0]);
    o[slot::GAIT_FREQ.start] = 3.0;
    o[slot::GAIT_DUTY.start] = 0.5;
    o
}

pub fn time_plans(dreamer: &Dreamer, cfg: PlannerConfig, n: usize) -> Result<PlanResult> {
    let model = Model::new(dreamer, cfg)?;
    let mut ws = model.workspace();
    let mut o = observation();
    let mut gait = [0.5, 0.0, 0.0];
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let mut t = [
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    ];
    for i in 0..n + 5 {
        model.push_observation(&mut ws, &mut o);
        let out = model.plan(&mut ws, &PlanInput::untimed(&o, (i as f32 * 0.01).fract(), gait));
        gait = out.gait;
        for v in out.action.iter().chain(&out.gait) {
            for b in v.to_bits().to_le_bytes() {
                hash = (hash ^ b as u64).wrapping_mul(0x100_0000_01b3);
            }
        }
        if i >= 5 {
            let tm = out.timings;
            t[0].push(tm.total_ns);
            t[1].push(tm.warm_start_ns);
            t[2].push(tm.rollout_ns);
            t[3].push(tm.refit_ns);
        }
    }
    let total = percentiles(&mut t[0]);
    Ok(PlanResult {
        kernel: model.kernel().name(),
        total,
        warm: percentiles(&mut t[1]),
        rollout: percentiles(&mut t[2]),
        refit: percentiles(&mut t[3]),
        gflops: 2.0 * model.macs_per_plan() as f64 / (total.p50 * 1e-3) * 1e-9,
        threads: ws.threads(),
        plans_hash: hash,
    })
}

pub struct JaxResult {
    pub version: String,
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub gflops: f64,
}

pub fn jax(
    python: &Path,
    weights: &Path,
    cfg: &PlannerConfig,
    plans: usize,
    core: usize,
) -> Result<JaxResult> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("jax/planner_jax.py");
    let mut cmd = Command::new("taskset");
    cmd.arg("-c").arg(core.to_string()).arg(python).arg(&script);
    cmd.arg("--weights")
        .arg(weights)
        .arg("--profile")
        .arg(&cfg.profile);
    cmd.arg("--plans").arg(plans.to_string()).arg("--warmup").arg("5");
    if cfg.profile != "paper" {
        for (flag, v) in [
            ("--horizon", cfg.horizon),
            ("--iterations", cfg.iterations),
            ("--samples", cfg.samples),
            ("--policy-samples", cfg.policy_samples),
            ("--elites", cfg.elites),
        ] {
            cmd.arg(flag).arg(v.to_string());
        }
    }
    let out = cmd
        .output()
        .context("running the JAX reference (taskset and python)")?;
    if !out.status.success() {
        bail!("JAX reference failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .context("no JSON line from the JAX reference")?;
    let v: serde_json::Value = serde_json::from_str(line)?;
    let num = |k: &str| v[k].as_f64().with_context(|| format!("JAX output lacks {k}"));
    let p50 = num("p50_ms")?;
    let model_macs = {
        let d = gaitd_weights::load(weights)?;
        Model::new(&d, cfg.clone())?.macs_per_plan()
    };
    Ok(JaxResult {
        version: v["jax_version"].as_str().unwrap_or("?").to_string(),
        p50,
        p99: num("p99_ms")?,
        p999: num("p999_ms")?,
        max: num("max_ms").or_else(|_| num("p999_ms"))?,
        gflops: 2.0 * model_macs as f64 / (p50 * 1e-3) * 1e-9,
    })
}
