//! The acceptance evaluation: the fixed-gait grid (the paper's ablation), random continuous
//! gaits, robustness (friction, payload, lateral pushes) and the expert driven through the
//! learning action space. Every run is seeded: the same command gives the same numbers.

use rand_xoshiro::rand_core::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;

use crate::episode::{run_many, Drive, EpisodeResult, EpisodeSpec, Push, PushClock};
use crate::expert::ExpertConfig;
use crate::gait::Gait;
use crate::uniform;

pub const GRID_SPEEDS: [f64; 4] = [0.5, 1.0, 1.5, 2.0];

/// Sizes of the evaluation; `full()` is the acceptance run, `quick()` a smoke test.
#[derive(Debug, Clone, Copy)]
pub struct EvalSize {
    pub grid_window_s: f64,
    pub random_gaits: usize,
    pub random_window_s: f64,
    pub robust_window_s: f64,
    pub push_timings: usize,
}

impl EvalSize {
    pub fn full() -> EvalSize {
        EvalSize {
            grid_window_s: 20.0,
            random_gaits: 200,
            random_window_s: 10.0,
            robust_window_s: 10.0,
            push_timings: 3,
        }
    }
    pub fn quick() -> EvalSize {
        EvalSize {
            grid_window_s: 2.0,
            random_gaits: 4,
            random_window_s: 2.0,
            robust_window_s: 2.0,
            push_timings: 1,
        }
    }
}

/// One evaluated episode: what was asked and what happened.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub suite: &'static str,
    pub gait: String,
    pub theta: [f64; 3],
    pub freq_hz: f64,
    pub speed: f64,
    pub friction: f64,
    pub payload_kg: f64,
    /// Lateral push impulse, N·s (0 for none).
    pub push_ns: f64,
    pub drive: &'static str,
    pub result: EpisodeResult,
}

struct Job {
    row: Row,
    spec: EpisodeSpec,
}

fn job(suite: &'static str, name: &str, spec: EpisodeSpec, push_ns: f64) -> Job {
    let drive = match spec.drive {
        Drive::Torque => "torque",
        Drive::ActionSpace => "action_space",
    };
    Job {
        row: Row {
            suite,
            gait: name.to_string(),
            theta: spec.gait.theta,
            freq_hz: spec.gait.freq_hz,
            speed: spec.speed,
            friction: spec.ground_friction,
            payload_kg: spec.payload_kg,
            push_ns,
            drive,
            result: EpisodeResult::default(),
        },
        spec,
    }
}

/// The fixed-gait grid: four named gaits × four speeds on flat ground.
fn grid_jobs(size: &EvalSize, drive: Drive, suite: &'static str) -> Vec<Job> {
    let mut jobs = Vec::new();
    for (name, gait) in Gait::named() {
        for speed in GRID_SPEEDS {
            let mut spec = EpisodeSpec::flat(gait, speed, size.grid_window_s);
            spec.drive = drive;
            jobs.push(job(suite, name, spec, 0.0));
        }
    }
    jobs
}

/// Random gait vectors θ ∈ [0, 1)³, f ∈ [2, 4] Hz, speeds in [0, 2] m/s.
fn random_jobs(size: &EvalSize, seed: u64) -> Vec<Job> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..size.random_gaits)
        .map(|i| {
            let theta = [
                uniform(&mut rng, 0.0, 1.0),
                uniform(&mut rng, 0.0, 1.0),
                uniform(&mut rng, 0.0, 1.0),
            ];
            let freq = 2.0 + 2.0 * uniform(&mut rng, 0.0, 1.0);
            let speed = 2.0 * uniform(&mut rng, 0.0, 1.0);
            let mut spec = EpisodeSpec::flat(Gait::new(theta, freq), speed, size.random_window_s);
            spec.seed = i as u64;
            job("random", "random", spec, 0.0)
        })
        .collect()
}

pub const FRICTIONS: [f64; 4] = [0.4, 0.6, 0.8, 1.0];
pub const PAYLOADS: [f64; 3] = [0.0, 1.0, 2.0];
/// Lateral push impulses, N·s, each applied as a 0.1 s force.
pub const PUSHES_NS: [f64; 3] = [5.0, 10.0, 15.0];
pub const ROBUST_SPEED: f64 = 1.0;

fn robust_jobs(size: &EvalSize, seed: u64) -> Vec<Job> {
    let mut jobs = Vec::new();
    for (name, gait) in Gait::named() {
        for friction in FRICTIONS {
            for payload in PAYLOADS {
                let mut spec = EpisodeSpec::flat(gait, ROBUST_SPEED, size.robust_window_s);
                spec.ground_friction = friction;
                spec.payload_kg = payload;
                jobs.push(job("robust_terrain", name, spec, 0.0));
            }
        }
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    for (name, gait) in Gait::named() {
        for impulse in PUSHES_NS {
            for k in 0..size.push_timings {
                let mut spec = EpisodeSpec::flat(gait, ROBUST_SPEED, size.robust_window_s);
                let dir = if k % 2 == 0 { 1.0 } else { -1.0 };
                let duration = 0.1;
                spec.pushes.push(Push {
                    at_s: 1.0 + (size.robust_window_s - 3.0).max(0.0) * uniform(&mut rng, 0.0, 1.0),
                    force: [0.0, dir * impulse / duration, 0.0],
                    duration_s: duration,
                    clock: PushClock::Window,
                });
                spec.seed = k as u64;
                jobs.push(job("robust_push", name, spec, impulse));
            }
        }
    }
    jobs
}

/// The suites `run` can be asked for.
pub const SUITES: [&str; 4] = ["grid", "action_space", "random", "robust"];

/// The chosen suites (all when `suites` is empty) with `expert` for every episode, run on all
/// cores. Episodes that could not start are an error.
pub fn run(size: &EvalSize, seed: u64, suites: &[String], expert: &ExpertConfig) -> Result<Vec<Row>, String> {
    if let Some(bad) = suites.iter().find(|s| !SUITES.contains(&s.as_str())) {
        return Err(format!("unknown suite {bad:?}; the suites are {SUITES:?}"));
    }
    let want = |s: &str| suites.is_empty() || suites.iter().any(|x| x == s);
    let mut jobs = Vec::new();
    if want("grid") {
        jobs.extend(grid_jobs(size, Drive::Torque, "grid"));
    }
    if want("action_space") {
        jobs.extend(grid_jobs(size, Drive::ActionSpace, "grid_action_space"));
    }
    if want("random") {
        jobs.extend(random_jobs(size, seed));
    }
    if want("robust") {
        jobs.extend(robust_jobs(size, seed.wrapping_add(1)));
    }
    for j in &mut jobs {
        j.spec.set_expert(expert.clone());
    }
    let specs: Vec<EpisodeSpec> = jobs.iter().map(|j| j.spec.clone()).collect();
    let results = run_many(&specs);
    jobs.into_iter()
        .zip(results)
        .map(|(mut j, r)| {
            j.row.result = r?;
            Ok(j.row)
        })
        .collect()
}
