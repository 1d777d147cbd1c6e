//! Sizing the plan budget to the machine it runs on: the same binary plans on an AVX-512
//! desktop, an AVX2-only server core or a robot computer, and each needs another budget.
//!
//! [`calibrate`] times real plans of the loaded weights, on the calling thread (the daemon
//! calls it on the control thread, after its CPU pinning and real-time priority), for a
//! ladder of budgets with the profile's horizon fixed ([`LADDER`], each rung about 1.3–1.5×
//! the work of the one below). It keeps the largest rung whose p99.9 plan time stays within
//! the limit (the daemon's is a share of the control period). A plan's time here is what a
//! tick computes: the estimator and the history update (`Model::push_observation`), then the
//! plan:
//!
//! 1. **Probe, upwards.** Each rung plans [`CalibrationSpec::probe_plans`] times (after two
//!    warm-up plans); the climb stops at the first rung whose median is over the limit.
//! 2. **Verify, downwards.** The largest probed rung whose probe p90 is within 80 % of the
//!    limit and the rung below it take turns planning, up to [`CalibrationSpec::verify_plans`]
//!    times each, as many as the time left allows (so when the larger fails, the smaller has
//!    been judged on the same stretch of the machine). It fits when its p99.9 (interpolated between order statistics) is within the
//!    limit: over 200 to 1000 plans that allows one slow plan, close enough to the limit,
//!    and never two. A rung stops at its second plan over the limit. The larger of the pair
//!    that fits is chosen; when neither does, the next pair below is verified.
//!
//! Plans start on the grid of the control period, as the loop's do, and the thread sleeps in
//! between: an idle core is not a busy one (a virtual CPU that sleeps is descheduled by its
//! host, a real one enters a power state; either way its caches go cold), and on this
//! project's development VM the realtime plan takes 1.4× longer after a loop-length sleep
//! than back to back. The whole calibration ends by [`CalibrationSpec::max_ns`]: a rung
//! that could not get [`CalibrationSpec::min_verify_plans`] plans is taken on its probe and
//! reported as not verified. When even the smallest rung is over the limit it is used anyway
//! and the result says so: the deadline checks then fall back on the slow ticks.

use std::fmt::Write as _;

use gaitd_weights::obs::OBS_DIM;

use crate::config::{Budget, ConfigError};
use crate::model::{Costs, Model, PlanInput, Workspace};

const fn rung(samples: usize, iterations: usize, policy_samples: usize, elites: usize) -> Budget {
    Budget {
        samples,
        iterations,
        policy_samples,
        elites,
    }
}

/// The budgets calibration chooses from, smallest first. Rung 6 is [D]'s fixed realtime
/// budget; the top rung is the paper's sampling budget (at the profile's horizon). The two
/// below N 1 M 8 Mπ 4 are for hosts where a tick's fixed parts (the estimator, the history)
/// leave that rung no room: on an AMD EPYC family 23 it took 1.9 ms of the 1.82 ms limit.
pub const LADDER: [Budget; 18] = [
    rung(4, 1, 2, 2),
    rung(6, 1, 3, 3),
    rung(8, 1, 4, 4),
    rung(16, 1, 4, 4),
    rung(16, 2, 6, 6),
    rung(24, 2, 8, 8),
    rung(32, 2, 8, 8),
    rung(48, 2, 8, 8),
    rung(64, 2, 12, 10),
    rung(64, 3, 16, 12),
    rung(96, 3, 16, 16),
    rung(128, 3, 20, 20),
    rung(128, 4, 24, 24),
    rung(192, 4, 30, 30),
    rung(256, 4, 30, 40),
    rung(256, 6, 30, 48),
    rung(384, 6, 30, 60),
    rung(500, 6, 30, 60),
];

/// How a calibration runs.
#[derive(Debug, Clone, Copy)]
pub struct CalibrationSpec {
    /// A rung fits when its p99.9 plan time is at most this, ns.
    pub limit_ns: u64,
    /// The whole calibration ends by this long after its start, ns.
    pub max_ns: u64,
    /// Plans per rung on the way up.
    pub probe_plans: usize,
    /// Plans that judge a rung's p99.9.
    pub verify_plans: usize,
    /// Fewest plans a verdict may rest on when time runs short.
    pub min_verify_plans: usize,
    /// Plans start on a grid of this period, ns (0: back to back).
    pub period_ns: u64,
}

impl CalibrationSpec {
    /// The daemon's calibration: p99.9 within `share` of the control period, plans at the
    /// control rate, at most 2 s (about 660 plans at 330 Hz).
    pub fn for_period(period_ns: u64, share: f32) -> CalibrationSpec {
        CalibrationSpec {
            limit_ns: (period_ns as f64 * share as f64) as u64,
            max_ns: 2_000_000_000,
            probe_plans: 12,
            verify_plans: 1000,
            min_verify_plans: 200,
            period_ns,
        }
    }
}

/// Plan times of one batch of plans.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Timing {
    pub plans: usize,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

impl Timing {
    /// Percentiles interpolated between order statistics (position q·(n − 1), numpy's
    /// default): over 300 to 1000 plans the p99.9 lies between the two slowest, so one slow
    /// plan may pass within the limit and two never do.
    fn of(ns: &mut [u64]) -> Option<Timing> {
        if ns.is_empty() {
            return None;
        }
        ns.sort_unstable();
        let at = |q: f64| {
            let pos = q * (ns.len() - 1) as f64;
            let lo = pos.floor() as usize;
            let hi = (lo + 1).min(ns.len() - 1);
            let frac = pos - lo as f64;
            (ns[lo] as f64 + frac * (ns[hi] as f64 - ns[lo] as f64)).round() as u64
        };
        Some(Timing {
            plans: ns.len(),
            p50_ns: at(0.5),
            p90_ns: at(0.9),
            p99_ns: at(0.99),
            p999_ns: at(0.999),
            max_ns: at(1.0),
        })
    }
}

/// What the calibration found for one rung.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Verified: p99.9 within the limit.
    Fits,
    /// Probed and not verified (the climb went on, or a larger rung was verified instead).
    Probed,
    /// Over the limit: the probe's median, or the verified p99.9.
    TooSlow,
    /// Not timed: a smaller rung was already too slow, or time ran out.
    NotTimed,
}

#[derive(Debug, Clone, Copy)]
pub struct RungResult {
    pub budget: Budget,
    /// (Mπ + N·M)·H.
    pub sample_steps: usize,
    pub probe: Option<Timing>,
    pub verify: Option<Timing>,
    /// Verification plans over the limit.
    pub over_limit: usize,
    pub verdict: Verdict,
    /// Piece costs measured by the rung's last run.
    pub costs: Costs,
}

/// The outcome: every rung's timings and the chosen one.
#[derive(Debug, Clone)]
pub struct Calibration {
    pub limit_ns: u64,
    pub horizon: usize,
    pub kernel: &'static str,
    pub rungs: Vec<RungResult>,
    /// Index into `rungs` of the chosen budget.
    pub chosen: usize,
    /// The chosen rung's p99.9 was verified within the limit. False when even the smallest
    /// rung is over it, or time ran out before a rung could be verified.
    pub verified: bool,
    pub elapsed_ns: u64,
    /// Piece costs measured on the chosen rung: they seed the loop's deadline checks.
    pub costs: Costs,
    /// Plans start every this many ns (0: back to back).
    pub period_ns: u64,
}

impl Calibration {
    pub fn budget(&self) -> Budget {
        self.rungs[self.chosen].budget
    }

    /// The chosen rung's verified (or probed) timing.
    pub fn timing(&self) -> Option<Timing> {
        let r = &self.rungs[self.chosen];
        r.verify.or(r.probe)
    }

    /// One line for the log, the STATUS line and the exit summary.
    pub fn summary(&self) -> String {
        let r = &self.rungs[self.chosen];
        let ms = |ns: u64| ns as f64 * 1e-6;
        let measured = match (r.verify, r.probe) {
            (Some(v), _) => format!("p99.9 {:.3} ms over {} plans", ms(v.p999_ns), v.plans),
            (None, Some(p)) => format!("probe p90 {:.3} ms over {} plans", ms(p.p90_ns), p.plans),
            _ => "not timed".into(),
        };
        format!(
            "calibrated H {} {} (rung {} of {}, {measured}, limit {:.3} ms{})",
            self.horizon,
            r.budget,
            self.chosen,
            self.rungs.len() - 1,
            ms(self.limit_ns),
            if self.verified {
                ""
            } else {
                "; NOT verified within the limit"
            }
        )
    }

    /// The whole ladder, one rung a line (`gaitd --calibrate`).
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "planner calibration: kernel {}, horizon {}, limit p99.9 ≤ {:.3} ms, a plan every {:.3} ms, took {:.2} s",
            self.kernel,
            self.horizon,
            self.limit_ns as f64 * 1e-6,
            self.period_ns as f64 * 1e-6,
            self.elapsed_ns as f64 * 1e-9
        );
        let _ = writeln!(
            s,
            "{:>4} {:>2} {:>4} {:>3} {:>6} {:>12} {:>6} {:>8} {:>8} {:>8} {:>8} {:>8}  verdict",
            "rung",
            "N",
            "M",
            "Mπ",
            "elites",
            "sample-steps",
            "plans",
            "p50 ms",
            "p90 ms",
            "p99 ms",
            "p99.9 ms",
            "max ms"
        );
        for (i, r) in self.rungs.iter().enumerate() {
            r.table_row(&mut s, i, i == self.chosen);
        }
        let c = &self.costs;
        let _ = writeln!(
            s,
            "chosen: {}\ncosts of the chosen rung: warm-start step {:.1} µs; per row: sampling {:.2} µs, rollout step {:.2} µs, value {:.2} µs",
            self.summary(),
            c.warm_step_ns * 1e-3,
            c.sample_row_ns * 1e-3,
            c.rollout_row_ns * 1e-3,
            c.value_row_ns * 1e-3
        );
        s
    }
}

impl RungResult {
    /// Rung `i`'s line of [`Calibration::table`].
    fn table_row(&self, s: &mut String, i: usize, chosen: bool) {
        let ms = |v: Option<u64>| v.map_or("–".to_string(), |ns| format!("{:.3}", ns as f64 * 1e-6));
        let t = self.verify.or(self.probe);
        let verified = self.verify.is_some();
        let verdict = match self.verdict {
            Verdict::Fits => "fits",
            Verdict::Probed => "probed",
            Verdict::TooSlow => "too slow",
            Verdict::NotTimed => "not timed",
        };
        let _ = writeln!(
            s,
            "{:>4} {:>2} {:>4} {:>3} {:>6} {:>12} {:>6} {:>8} {:>8} {:>8} {:>8} {:>8}  {verdict}{}",
            i,
            self.budget.iterations,
            self.budget.samples,
            self.budget.policy_samples,
            self.budget.elites,
            self.sample_steps,
            t.map_or(0, |t| t.plans),
            ms(t.map(|t| t.p50_ns)),
            ms(t.map(|t| t.p90_ns)),
            ms(t.filter(|_| verified).map(|t| t.p99_ns)),
            ms(t.filter(|_| verified).map(|t| t.p999_ns)),
            ms(t.map(|t| t.max_ns)),
            if chosen { "  ← chosen" } else { "" }
        );
    }

    fn untimed(m: &Model) -> RungResult {
        RungResult {
            budget: m.config().budget(),
            sample_steps: m.config().sample_steps(),
            probe: None,
            verify: None,
            over_limit: 0,
            verdict: Verdict::NotTimed,
            costs: Costs::default(),
        }
    }
}

/// How a batch of plans is paced and when it stops.
struct Run {
    n: usize,
    warm: usize,
    /// Stop once more than this many plans are over `limit_ns`.
    max_over: usize,
    limit_ns: u64,
    end_ns: u64,
    period_ns: u64,
}

/// The clock and the absolute sleep of a calibration: the daemon passes CLOCK_MONOTONIC
/// (`gaitd_rt::monotonic_ns`, `gaitd_rt::sleep_until`), tests simulated ones.
#[derive(Clone, Copy)]
pub struct Pacing {
    pub now: fn() -> u64,
    pub sleep_until: fn(u64),
}

/// One rung being timed: its workspace and what its plans took.
struct Lane<'a> {
    model: &'a Model,
    ws: Workspace,
    times: Vec<u64>,
    over: usize,
    gait: [f32; 3],
    planned: usize,
}

impl<'a> Lane<'a> {
    fn new(model: &'a Model, run: &Run, pace: Pacing) -> Lane<'a> {
        let mut ws = model.workspace();
        ws.set_clock(pace.now);
        Lane {
            model,
            ws,
            times: Vec::with_capacity(run.n),
            over: 0,
            gait: [0.5, 0.0, 0.0],
            planned: 0,
        }
    }

    fn done(&self, run: &Run) -> bool {
        self.times.len() >= run.n || self.over > run.max_over
    }

    /// One tick's compute, timed: the estimator and the history, then the plan.
    fn tick(&mut self, obs: &[f32; OBS_DIM], run: &Run, pace: Pacing) {
        let mut frame = *obs;
        let t0 = (pace.now)();
        self.model.push_observation(&mut self.ws, &mut frame);
        let out = self.model.plan(
            &mut self.ws,
            &PlanInput::untimed(&frame, (self.planned as f32 * 0.013).fract(), self.gait),
        );
        let took = (pace.now)().saturating_sub(t0);
        self.gait = out.gait;
        self.planned += 1;
        if self.planned > run.warm {
            self.times.push(took);
            if took > run.limit_ns {
                self.over += 1;
            }
        }
    }
}

/// What one lane measured: its timing, its plans over the limit, the costs it measured.
type LaneResult = (Option<Timing>, usize, Costs);

/// Plans each of `models` `run.n` times after `run.warm` warm-up plans, taking turns on the
/// period grid (so rungs timed together see the same machine), until each has its plans or
/// more than `run.max_over` over the limit, or `run.end_ns` passes.
fn time_plans(models: &[&Model], obs: &[f32; OBS_DIM], run: &Run, pace: Pacing) -> Vec<LaneResult> {
    let mut lanes: Vec<Lane> = models.iter().map(|m| Lane::new(m, run, pace)).collect();
    let mut next = (pace.now)();
    let mut turn = 0;
    while let Some(i) = (0..lanes.len())
        .map(|k| (turn + k) % lanes.len())
        .find(|&i| !lanes[i].done(run))
    {
        turn = i + 1;
        if run.period_ns > 0 {
            (pace.sleep_until)(next);
            let now = (pace.now)();
            next += run.period_ns;
            if next <= now {
                // A plan (or a stall) overran its slot: start again on the grid.
                next = now + run.period_ns - (now - next) % run.period_ns;
            }
        }
        if (pace.now)() >= run.end_ns {
            break;
        }
        lanes[i].tick(obs, run, pace);
    }
    lanes
        .into_iter()
        .map(|mut l| (Timing::of(&mut l.times), l.over, l.ws.costs()))
        .collect()
}

/// Times the ladder for `model`'s weights and horizon from the observation `obs` (see the
/// module docs) and returns every rung's result and the chosen budget. Run it on the thread,
/// CPU and priority that will plan.
pub fn calibrate(
    model: &Model,
    obs: &[f32; OBS_DIM],
    spec: &CalibrationSpec,
    pace: Pacing,
) -> Result<Calibration, ConfigError> {
    let start = (pace.now)();
    let models = LADDER
        .iter()
        .map(|b| model.with_budget(*b))
        .collect::<Result<Vec<_>, _>>()?;
    let mut ladder = Ladder {
        rungs: models.iter().map(RungResult::untimed).collect(),
        models,
        obs,
        spec,
        pace,
    };
    ladder.probe(start + spec.max_ns * 3 / 10);
    let (chosen, verified) = ladder.verify(start + spec.max_ns);
    let rungs = ladder.rungs;
    Ok(Calibration {
        limit_ns: spec.limit_ns,
        horizon: model.config().horizon,
        kernel: model.kernel().name(),
        costs: rungs[chosen].costs,
        rungs,
        chosen,
        verified,
        elapsed_ns: (pace.now)() - start,
        period_ns: spec.period_ns,
    })
}

/// A calibration under way: the ladder's models and what has been measured of them.
struct Ladder<'a> {
    models: Vec<Model>,
    rungs: Vec<RungResult>,
    obs: &'a [f32; OBS_DIM],
    spec: &'a CalibrationSpec,
    pace: Pacing,
}

impl Ladder<'_> {
    /// Step 1, probe upwards: until the first rung whose median is over the limit, or
    /// `end_ns`.
    fn probe(&mut self, end_ns: u64) {
        let spec = self.spec;
        for (r, m) in self.rungs.iter_mut().zip(&self.models) {
            let run = Run {
                n: spec.probe_plans,
                warm: 2,
                max_over: usize::MAX,
                limit_ns: spec.limit_ns,
                end_ns,
                period_ns: spec.period_ns,
            };
            let (t, _, costs) = time_plans(&[m], self.obs, &run, self.pace)[0];
            let Some(t) = t else { break };
            (r.probe, r.costs) = (Some(t), costs);
            if t.p50_ns > spec.limit_ns {
                r.verdict = Verdict::TooSlow;
                break;
            }
            r.verdict = Verdict::Probed;
        }
    }

    /// Step 2, verify downwards: from the largest promising rung, together with the rung
    /// below it (they take turns), so that when the larger one fails late the smaller one is
    /// judged already and on the same stretch of the machine. The chosen rung and whether it
    /// was verified.
    fn verify(&mut self, end_ns: u64) -> (usize, bool) {
        let spec = self.spec;
        let promising = |r: &RungResult| {
            r.probe
                .is_some_and(|p| p.p90_ns as f64 <= 0.8 * spec.limit_ns as f64)
        };
        let mut i = self.rungs.iter().rposition(promising).unwrap_or(0);
        loop {
            let left = end_ns.saturating_sub((self.pace.now)());
            let slot = spec
                .period_ns
                .max(self.rungs[i].probe.map_or(0, |p| p.p50_ns))
                .max(1);
            let plans = |lanes: usize| {
                spec.verify_plans
                    .min(((left / slot) as usize / lanes).saturating_sub(2))
            };
            // The pair when both can get enough plans, else this rung alone.
            let (pair, n): (&[usize], usize) = if i > 0 && plans(2) >= spec.min_verify_plans {
                (&[i, i - 1], plans(2))
            } else {
                (&[i], plans(1))
            };
            if n < spec.min_verify_plans {
                // Out of time: this rung (promising on its probe, below any that failed),
                // unverified.
                return (i, false);
            }
            self.verify_pair(pair, n, end_ns);
            let rungs = &self.rungs;
            // The larger of the pair comes first: the first that fits is the choice.
            if let Some(&k) = pair.iter().find(|&&k| rungs[k].verdict == Verdict::Fits) {
                return (k, true);
            }
            let lowest = *pair.last().unwrap_or(&0);
            if pair.iter().any(|&k| rungs[k].verdict == Verdict::Probed) {
                // Time ran out: the largest rung of the pair not found too slow, unverified.
                let k = pair
                    .iter()
                    .copied()
                    .find(|&k| rungs[k].verdict != Verdict::TooSlow);
                return (k.unwrap_or(lowest), false);
            }
            if lowest == 0 {
                // Nothing fits: the smallest rung, with the verdict saying so.
                return (0, false);
            }
            i = lowest - 1;
        }
    }

    /// Times the rungs `pair` together, `n` plans each, and gives each its verdict.
    fn verify_pair(&mut self, pair: &[usize], n: usize, end_ns: u64) {
        let spec = self.spec;
        // Two plans over the limit put the p99.9 of at most 1000 plans over it.
        let run = Run {
            n,
            warm: 2,
            max_over: 1.max(n / 1000),
            limit_ns: spec.limit_ns,
            end_ns,
            period_ns: spec.period_ns,
        };
        let lanes: Vec<&Model> = pair.iter().map(|&k| &self.models[k]).collect();
        let results = time_plans(&lanes, self.obs, &run, self.pace);
        for (&k, &(t, over, costs)) in pair.iter().zip(&results) {
            let r = &mut self.rungs[k];
            (r.verify, r.over_limit, r.costs) = (t, over, costs);
            let within = over <= run.max_over && t.is_some_and(|t| t.p999_ns <= spec.limit_ns);
            r.verdict = match (within, t.is_some_and(|t| t.plans >= spec.min_verify_plans)) {
                (true, true) => Verdict::Fits,
                // Stopped by the time limit before enough plans: not judged.
                (true, false) => Verdict::Probed,
                (false, _) => Verdict::TooSlow,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use gaitd_weights::obs::slot;

    use super::*;
    use crate::config::PlannerConfig;
    use crate::test_clock::fake_clock;

    fn fake_sleep(until: u64) {
        crate::test_clock::sleep_to(until);
    }

    const FAKE: Pacing = Pacing {
        now: fake_clock,
        sleep_until: fake_sleep,
    };

    fn model() -> Model {
        let d = gaitd_weights::random(2, &[16, 8]).unwrap();
        // One row per chunk: the fake plan time is proportional to the rows rolled out.
        Model::new(
            &d,
            PlannerConfig {
                chunk_rows: 1,
                ..PlannerConfig::realtime()
            },
        )
        .unwrap()
    }

    fn observation() -> [f32; OBS_DIM] {
        let mut o = [0.0; OBS_DIM];
        o[slot::PROJECTED_GRAVITY][2] = -1.0;
        o[slot::GAIT_FREQ.start] = 3.0;
        o
    }

    fn spec(limit_ns: u64, max_ns: u64) -> CalibrationSpec {
        CalibrationSpec {
            limit_ns,
            max_ns,
            probe_plans: 8,
            verify_plans: 40,
            min_verify_plans: 20,
            period_ns: 0,
        }
    }

    /// Every plan of a rung takes the same fake time: its percentiles are all equal.
    fn fake_time(m: &Model, b: Budget) -> u64 {
        let run = Run {
            n: 3,
            warm: 1,
            max_over: usize::MAX,
            limit_ns: 0,
            end_ns: u64::MAX,
            period_ns: 0,
        };
        let (t, _, _) = time_plans(&[&m.with_budget(b).unwrap()], &observation(), &run, FAKE)[0];
        let t = t.unwrap();
        assert_eq!(t.p50_ns, t.max_ns);
        t.p50_ns
    }

    #[test]
    fn one_slow_plan_in_600_may_pass_two_never_do() {
        let ms = 1_000_000;
        let mut one = vec![ms; 600];
        one[17] = 3 * ms;
        let t = Timing::of(&mut one).unwrap();
        assert_eq!((t.p50_ns, t.max_ns), (ms, 3 * ms));
        assert!(t.p999_ns < 2 * ms, "{t:?}");
        let mut two = vec![ms; 600];
        two[3] = 3 * ms;
        two[400] = 3 * ms;
        assert_eq!(Timing::of(&mut two).unwrap().p999_ns, 3 * ms);
        assert_eq!(Timing::of(&mut [5, 1]).unwrap().p50_ns, 3, "interpolated");
        assert!(Timing::of(&mut []).is_none());
    }

    #[test]
    fn the_ladder_grows_and_is_valid_for_the_realtime_profile() {
        let m = model();
        let mut last = 0;
        for b in LADDER {
            let c = m.with_budget(b).unwrap();
            assert!(c.config().sample_steps() > last, "{b}");
            last = c.config().sample_steps();
        }
        assert_eq!(LADDER[6], PlannerConfig::realtime().budget());
    }

    #[test]
    fn it_keeps_the_largest_rung_within_the_limit() {
        let m = model();
        let times: Vec<u64> = LADDER.iter().map(|b| fake_time(&m, *b)).collect();
        // A limit between rungs 6 and 7, with room for the 80 % promise rule.
        let limit = (times[6] as f64 / 0.8) as u64 + 1;
        assert!(times[7] as f64 > 0.8 * limit as f64);
        let c = calibrate(&m, &observation(), &spec(limit, u64::MAX / 4), FAKE).unwrap();
        assert_eq!(c.chosen, 6, "{}", c.table());
        assert!(c.verified);
        assert_eq!(c.budget(), LADDER[6]);
        assert_eq!(c.rungs[6].verdict, Verdict::Fits);
        assert_eq!(c.rungs[6].verify.unwrap().plans, 40);
        assert!(c.rungs[6].verify.unwrap().p999_ns <= limit);
        // The climb stopped at the first rung whose median is over the limit.
        let over = times.iter().position(|t| *t > limit).unwrap();
        assert_eq!(c.rungs[over].verdict, Verdict::TooSlow);
        assert!(c.rungs[over + 1..].iter().all(|r| r.verdict == Verdict::NotTimed));
        assert!(c.costs.rollout_row_ns > 0.0);
        let table = c.table();
        assert!(table.contains("← chosen") && table.contains("too slow") && table.contains("not timed"));
    }

    #[test]
    fn when_nothing_fits_the_smallest_rung_is_used_and_says_so() {
        let m = model();
        let c = calibrate(&m, &observation(), &spec(1, u64::MAX / 4), FAKE).unwrap();
        assert_eq!((c.chosen, c.verified), (0, false));
        assert_eq!(c.rungs[0].verdict, Verdict::TooSlow);
        assert!(c.summary().contains("NOT verified"), "{}", c.summary());
    }

    #[test]
    fn it_stops_at_its_time_limit_whatever_the_limit() {
        let m = model();
        let times: Vec<u64> = LADDER.iter().map(|b| fake_time(&m, *b)).collect();
        let limit = times[10];
        // What the probes alone cost (10 plans per rung up to the first one over the limit).
        let probes: u64 = times[..12].iter().map(|t| 10 * t).sum();
        for max in [
            5 * times[0],
            probes / 2,
            probes,
            2 * probes,
            5 * probes,
            50 * probes,
        ] {
            let c = calibrate(&m, &observation(), &spec(limit, max), FAKE).unwrap();
            // A plan that started before the end may finish after it.
            assert!(
                c.elapsed_ns <= max + times[11],
                "{} > {max}\n{}",
                c.elapsed_ns,
                c.table()
            );
            let r = &c.rungs[c.chosen];
            assert!(c.chosen == 0 || r.probe.is_some(), "{}", c.table());
            if c.verified {
                assert!(r.verify.unwrap().plans >= 20 && r.verify.unwrap().p999_ns <= limit);
            }
        }
        let c = calibrate(&m, &observation(), &spec(limit, 50 * probes), FAKE).unwrap();
        assert!(c.verified, "with time enough it verifies: {}", c.table());
    }

    #[test]
    fn plans_start_on_the_period_grid() {
        let m = model();
        let t0 = fake_time(&m, LADDER[0]);
        let period = 10 * t0;
        let s = CalibrationSpec {
            period_ns: period,
            ..spec(20 * t0, 40 * period)
        };
        let before = fake_clock();
        let c = calibrate(&m, &observation(), &s, FAKE).unwrap();
        // 40 periods hold 40 plans at most, whatever the ladder.
        let planned: usize = c
            .rungs
            .iter()
            .map(|r| r.probe.map_or(0, |t| t.plans + 2) + r.verify.map_or(0, |t| t.plans + 2))
            .sum();
        assert!(planned <= 41, "{planned} plans in 40 periods\n{}", c.table());
        assert!(c.elapsed_ns >= 30 * period || c.verified, "{}", c.table());
        assert!(fake_clock() > before);
    }

    thread_local! {
        static SLEEPS: Cell<u64> = const { Cell::new(0) };
        static SLOW_AFTER: Cell<u64> = const { Cell::new(u64::MAX) };
    }

    /// Like [`fake_clock`], three times slower once `SLOW_AFTER` plans have been paced.
    fn slowing_clock() -> u64 {
        let step = if SLEEPS.with(|s| s.get()) > SLOW_AFTER.with(|s| s.get()) {
            3000
        } else {
            1000
        };
        crate::test_clock::advance(step)
    }

    fn counted_sleep(until: u64) {
        SLEEPS.with(|s| s.set(s.get() + 1));
        fake_sleep(until);
    }

    #[test]
    fn a_rung_whose_plans_turn_slow_stops_at_once_and_the_one_below_is_verified() {
        let m = model();
        let times: Vec<u64> = LADDER.iter().map(|b| fake_time(&m, *b)).collect();
        let limit = (times[6] as f64 / 0.8) as u64 + 1;
        let over = times.iter().position(|t| *t > limit).unwrap();
        // The machine turns three times slower right after the probes (10 plans a rung).
        SLEEPS.with(|s| s.set(0));
        SLOW_AFTER.with(|s| s.set(10 * (over as u64 + 1)));
        let pace = Pacing {
            now: slowing_clock,
            sleep_until: counted_sleep,
        };
        let s = CalibrationSpec {
            period_ns: 1,
            ..spec(limit, u64::MAX / 4)
        };
        let c = calibrate(&m, &observation(), &s, pace).unwrap();
        let six = &c.rungs[6];
        assert_eq!(six.verdict, Verdict::TooSlow, "{}", c.table());
        assert_eq!(
            (six.over_limit, six.verify.unwrap().plans),
            (2, 2),
            "stopped at the second slow plan"
        );
        assert!(c.chosen < 6 && c.verified, "{}", c.table());
        assert!(
            3 * times[c.chosen] <= limit && 3 * times[c.chosen + 1] > limit,
            "{}",
            c.table()
        );
        assert_eq!(c.rungs[c.chosen].over_limit, 0);
    }

    #[test]
    fn a_real_clock_calibration_is_consistent() {
        let m = model();
        let s = CalibrationSpec {
            limit_ns: 2_000_000,
            max_ns: 1_000_000_000,
            probe_plans: 16,
            verify_plans: 100,
            min_verify_plans: 50,
            period_ns: 0,
        };
        // Back to back (period 0): nothing sleeps.
        let real = Pacing {
            now: gaitd_rt::monotonic_ns,
            sleep_until: |_| {},
        };
        let c = calibrate(&m, &observation(), &s, real).unwrap();
        let r = &c.rungs[c.chosen];
        if c.verified {
            assert!(r.verify.unwrap().p999_ns <= s.limit_ns, "{}", c.table());
        }
        // Nothing above a rung that was too slow at its median was timed.
        if let Some(slow) = c
            .rungs
            .iter()
            .position(|r| r.verdict == Verdict::TooSlow && r.verify.is_none())
        {
            assert!(
                c.rungs[slow + 1..].iter().all(|r| r.probe.is_none()),
                "{}",
                c.table()
            );
        }
    }
}
