//! How far a plan runs past its deadline when its core is slowed while it works, with the
//! deadline checked once per rollout step with a 1.5× reserve (the planner of [D]) or before
//! every chunk of rows with the default reserve (now).
//!
//! The planner thread runs at SCHED_FIFO 10 on the benchmark's core. A disturber thread on
//! the same core at SCHED_FIFO 20 steals it in fine slices during random bursts: it spins
//! 20 µs and sleeps 20 µs for 1–6 ms, then leaves the core alone for 4–20 ms. A piece of
//! work that a burst hits runs about twice as slow as the planner's estimate of it, which is
//! what a busy host, a noisy neighbour or cold caches do to a real tick. Every plan gets a
//! deadline at 60 % of its undisturbed median, so each one is cut inside its rollouts; the
//! overrun is its end minus its deadline.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Result};
use gaitd_planner::{Model, PlanInput, PlannerConfig};
use gaitd_weights::obs::OBS_DIM;
use gaitd_weights::Dreamer;

use crate::plans::{observation, Percentiles};

pub struct OverrunResult {
    /// Overrun past the deadline, ms (negative: it ended in time).
    pub overrun: Percentiles,
    /// Plans that ended after their deadline, and more than the daemon's default plan margin
    /// (0.3 ms, what a tick keeps after its plan's deadline) after it.
    pub late: usize,
    pub past_margin: usize,
    pub plans: usize,
    pub chunk_rows: usize,
}

pub fn set_fifo(priority: i32) -> bool {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: changes only the calling thread's policy.
    unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) == 0 }
}

pub fn set_normal() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: as above.
    unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param) };
}

fn pin(core: usize) {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(core, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

/// A small xorshift for the bursts' lengths (no need for the planner's generator here).
fn next(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

fn disturb(core: usize, stop: &AtomicBool) {
    pin(core);
    set_fifo(20);
    // SAFETY: PR_SET_TIMERSLACK takes a plain integer and affects only this thread: its
    // 20 µs sleeps must be 20 µs, not the default 50 µs of slack more.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
    gaitd_rt::monotonic_ns(); // warm the vDSO
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let spin = |ns: u64| {
        let end = gaitd_rt::monotonic_ns() + ns;
        while gaitd_rt::monotonic_ns() < end {
            std::hint::spin_loop();
        }
    };
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(std::time::Duration::from_micros(4_000 + next(&mut rng) % 16_000));
        let burst_end = gaitd_rt::monotonic_ns() + 1_000_000 + next(&mut rng) % 5_000_000;
        while gaitd_rt::monotonic_ns() < burst_end {
            spin(20_000);
            std::thread::sleep(std::time::Duration::from_micros(20));
        }
    }
}

/// The overrun distribution of `plans` plans of `cfg` with `chunk_rows`, under the disturber.
pub fn measure(
    dreamer: &Dreamer,
    cfg: &PlannerConfig,
    chunk_rows: usize,
    plans: usize,
    core: usize,
) -> Result<OverrunResult> {
    let model = Model::new(
        dreamer,
        PlannerConfig {
            chunk_rows,
            ..cfg.clone()
        },
    )?;
    let mut ws = model.workspace();
    let mut o = observation();
    fn input(o: &[f32; OBS_DIM], deadline_ns: u64) -> PlanInput<'_> {
        PlanInput {
            obs: o,
            clock_phase: 0.0,
            gait_prev: [0.5, 0.0, 0.0],
            deadline_ns,
        }
    }
    // Undisturbed median, and the piece costs the deadline checks start from.
    let mut t: Vec<u64> = (0..30)
        .map(|_| {
            model.push_observation(&mut ws, &mut o);
            model.plan(&mut ws, &input(&o, 0)).timings.total_ns
        })
        .collect();
    t.sort_unstable();
    let budget_ns = t[t.len() / 2] * 6 / 10;

    if !set_fifo(10) {
        bail!("SCHED_FIFO is not permitted: the overrun benchmark needs it for its disturber");
    }
    let stop = Arc::new(AtomicBool::new(false));
    let disturber = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || disturb(core, &stop))
    };
    let mut overrun = Vec::with_capacity(plans);
    for _ in 0..plans {
        model.push_observation(&mut ws, &mut o);
        let deadline = gaitd_rt::monotonic_ns() + budget_ns;
        let out = model.plan(&mut ws, &input(&o, deadline));
        overrun.push(-out.slack_ns);
        // Idle as long as the plan worked: the bursts fall at other points of the next plan,
        // and the two SCHED_FIFO threads stay well under the kernel's real-time throttling
        // (95 % of each second), which would stop them both for 50 ms.
        std::thread::sleep(std::time::Duration::from_nanos(budget_ns));
    }
    stop.store(true, Ordering::Relaxed);
    let _ = disturber.join();
    set_normal();
    let late = overrun.iter().filter(|o| **o > 0).count();
    let past_margin = overrun.iter().filter(|o| **o > 300_000).count();
    overrun.sort_unstable();
    let at = |q: f64| {
        overrun[((overrun.len() as f64 * q).ceil() as usize).clamp(1, overrun.len()) - 1] as f64 * 1e-6
    };
    Ok(OverrunResult {
        overrun: Percentiles {
            p50: at(0.5),
            p99: at(0.99),
            p999: at(0.999),
            max: at(1.0),
        },
        late,
        past_margin,
        plans,
        chunk_rows: model.chunk_rows(),
    })
}
