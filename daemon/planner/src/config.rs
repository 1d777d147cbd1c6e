//! Planner configuration: named profiles, each field overridable from TOML.

use serde::Deserialize;

/// Longest horizon the fixed-size per-step buffers hold.
pub const MAX_HORIZON: usize = 16;

/// The share of the control period a calibrated plan's p99.9 may take: 1.82 of 3.03 ms at
/// 330 Hz. The loop cuts a plan still running about 2.1 ms after its tick started (its deadline
/// is `plan_margin_us` before the tick's end, less the reserve of its last piece and the
/// observation before it), so this keeps the p99.9 plan 0.3 ms clear of the cut. Measured in
/// `make shadow-run` on the AMD EPYC: at 0.66 the chosen budget fell back on 0.10 % of 5
/// minutes' ticks.
pub const DEFAULT_CALIBRATION_SHARE: f32 = 0.6;

/// The part of a config the calibration chooses: how much sampling a plan does. The horizon
/// stays the profile's (it changes what the plan optimises, not only how well).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Budget {
    pub samples: usize,
    pub iterations: usize,
    pub policy_samples: usize,
    pub elites: usize,
}

impl std::fmt::Display for Budget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "N {} M {} Mπ {} elites {}",
            self.iterations, self.samples, self.policy_samples, self.elites
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Momentum {
    /// μ_i = β·μ_elite + (1 − β)·μ_{i−1}: β weights the new fit (the paper and its lab).
    NewFit,
    /// μ_i = β·μ_{i−1} + (1 − β)·μ_elite: β weights the previous distribution (TD-MPC v1).
    Previous,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputMode {
    /// Sample the first action from N(μ_N[0], σ_N[0]) (Algorithm 1).
    Sample,
    /// Send μ_N[0].
    Mean,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitMean {
    /// The previous tick's final mean, shifted one step (TD-MPC2).
    Shifted,
    /// The noise-free policy trajectory of this tick's warm start.
    Policy,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutVelocity {
    /// The estimator on each rolled-out frame's history (the real frames, then the predicted
    /// ones), as the daemon fills every real frame: the slot is the estimator's answer over 30
    /// frames, which one frame and an action cannot predict (6-step error 0.30 of the
    /// zero-change predictor's against the dynamics' 0.62, `tools/train/results/experiments/
    /// dynamics-inputs`). About 1.5× the rollout's arithmetic.
    Estimator,
    /// The dynamics' own prediction of the slot, like any physical one.
    Dynamics,
}

/// Most planner threads a config may ask for.
pub const MAX_THREADS: usize = 64;

/// Declares every planner parameter once, with its doc and its value in the paper profile:
/// the config ([`PlannerConfig`]), the `[planner]` table of overrides ([`PlannerSection`],
/// the same fields, each optional) and the overriding ([`PlannerConfig::from_section`]) are
/// generated from the one list.
macro_rules! planner_parameters {
    ($($(#[$doc:meta])* $field:ident: $ty:ty = $paper:expr,)*) => {
        /// Every planner parameter. Profiles give complete values; a config file may override
        /// any.
        #[derive(Debug, Clone, PartialEq)]
        pub struct PlannerConfig {
            pub profile: String,
            $($(#[$doc])* pub $field: $ty,)*
        }

        /// The `[planner]` table: a profile name plus optional overrides.
        #[derive(Debug, Clone, Default, Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct PlannerSection {
            pub profile: Option<String>,
            $($(#[$doc])* pub $field: Option<$ty>,)*
            /// Size the budget (samples, iterations, policy copies) by timing plans at start-up.
            /// Unset: yes for the realtime profile under the real-time clock when no budget field
            /// is given.
            pub calibrate: Option<bool>,
            /// The share of the control period a calibrated plan's p99.9 may take.
            pub calibration_share: Option<f32>,
        }

        impl PlannerConfig {
            /// The paper's Table II: H 6, N 6, M 500, Mπ 30, 60 elites, γ 0.99, β 0.95, T 0.5.
            pub fn paper() -> PlannerConfig {
                PlannerConfig {
                    profile: "paper".into(),
                    $($field: $paper,)*
                }
            }

            /// Every field `s` sets, over this config's.
            fn override_with(&mut self, s: &PlannerSection) {
                $(if let Some(v) = &s.$field {
                    self.$field = v.clone();
                })*
            }
        }
    };
}

planner_parameters! {
    horizon: usize = 6,
    iterations: usize = 6,
    samples: usize = 500,
    policy_samples: usize = 30,
    elites: usize = 60,
    gamma: f32 = 0.99,
    /// β of the momentum update, under `momentum`'s convention.
    momentum_beta: f32 = 0.95,
    momentum: Momentum = Momentum::NewFit,
    /// T in w = exp(T·(R − R_max)).
    temperature: f32 = 0.5,
    sigma_init_action: f32 = 0.5,
    sigma_init_gait: f32 = 0.1,
    sigma_min: f32 = 0.05,
    sigma_max: f32 = 2.0,
    /// Noise on the policy copies after their first step.
    sigma_policy: f32 = 0.1,
    /// α1..α4 weight the reward net's terms, α5 the actor divergence, α6 the gait continuity.
    alphas: [f32; 6] = [1.0, 1.0, 1.0, 1.0, 0.1, 1.0],
    output: OutputMode = OutputMode::Sample,
    init_mean: InitMean = InitMean::Shifted,
    /// Where a rolled-out frame's `base_lin_vel` comes from.
    rollout_velocity: RolloutVelocity = RolloutVelocity::Estimator,
    seed: u64 = 1,
    /// "auto" or a kernel name (scalar, glam, avx2, avx512).
    kernel: String = "auto".into(),
    /// Rows of a rollout step run between two deadline checks; 0 picks a multiple of the
    /// kernel's row tile near 48. A value ≥ `samples` checks once per step.
    chunk_rows: usize = 0,
    /// A piece of a plan starts only if this many times its cost estimate still fits before
    /// the deadline: it may run that much slower than usual (a busy host, cold caches) and
    /// still end in time. A chunk of rows that does not fit whole is cut to the rows that do,
    /// so on a slow machine a big last piece (the value) does not give the plan up.
    /// (`make bench`, "deadline overrun": with [D]'s 1.5 a slowed core made 3 % of the plans
    /// cut by their deadline end more than 0.3 ms late; with 4, none of 600.)
    deadline_safety: f32 = 4.0,
    /// Planner threads: the calling (control) thread plus `threads − 1` workers, created and
    /// pinned with the workspace, taking blocks of the samples to roll out as they come free.
    /// The plan is the same for every value. 1 (default) on a 2-core machine, where the
    /// simulator or the bridge owns the other core.
    threads: usize = 1,
    /// The CPU of each worker (`threads − 1` entries); empty: the online CPUs other than the
    /// control thread's, in turn.
    worker_cpus: Vec<usize> = Vec::new(),
}

impl PlannerSection {
    /// The first budget field this section sets by hand, and its value.
    pub fn fixed_budget_field(&self) -> Option<(&'static str, usize)> {
        [
            ("samples", self.samples),
            ("iterations", self.iterations),
            ("policy_samples", self.policy_samples),
            ("elites", self.elites),
        ]
        .into_iter()
        .find_map(|(f, v)| v.map(|v| (f, v)))
    }

    /// Whether the budget is calibrated at start-up: `calibrate` if given, else for the
    /// realtime profile when the loop runs on the real-time clock (`realtime_clock`) and no
    /// budget field is set. Lockstep runs keep the profile's fixed budget, so they stay
    /// reproducible on every machine.
    pub fn calibrates(&self, realtime_clock: bool) -> bool {
        self.calibrate.unwrap_or_else(|| {
            self.profile.as_deref().unwrap_or("realtime") == "realtime"
                && realtime_clock
                && self.fixed_budget_field().is_none()
        })
    }

    pub fn calibration_share(&self) -> f32 {
        self.calibration_share.unwrap_or(DEFAULT_CALIBRATION_SHARE)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("planner.profile = \"{0}\" is unknown (profiles: paper, realtime)")]
    UnknownProfile(String),
    #[error("planner.{field} = {value} is invalid: {why}")]
    Invalid {
        field: &'static str,
        value: String,
        why: String,
    },
}

impl PlannerConfig {
    /// The realtime profile: H 4, and a budget the daemon calibrates at start-up on the
    /// machine it runs on (see [`crate::calibrate`]). These fixed values are the budget of
    /// lockstep runs and of configs that disable calibration.
    pub fn realtime() -> PlannerConfig {
        PlannerConfig {
            profile: "realtime".into(),
            horizon: 4,
            iterations: 2,
            samples: 32,
            policy_samples: 8,
            elites: 8,
            ..PlannerConfig::paper()
        }
    }

    pub fn profile(name: &str) -> Result<PlannerConfig, ConfigError> {
        match name {
            "paper" => Ok(Self::paper()),
            "realtime" => Ok(Self::realtime()),
            other => Err(ConfigError::UnknownProfile(other.into())),
        }
    }

    /// The profile named in `s` (default realtime) with its overrides applied, validated.
    pub fn from_section(s: &PlannerSection) -> Result<PlannerConfig, ConfigError> {
        let mut c = Self::profile(s.profile.as_deref().unwrap_or("realtime"))?;
        c.override_with(s);
        c.validate()?;
        if let Some(share) = s.calibration_share {
            if !(share.is_finite() && share > 0.0 && share <= 1.0) {
                return Err(ConfigError::Invalid {
                    field: "calibration_share",
                    value: share.to_string(),
                    why: "must be in (0, 1]".into(),
                });
            }
        }
        if s.calibrate == Some(true) {
            if let Some((field, value)) = s.fixed_budget_field() {
                return Err(ConfigError::Invalid {
                    field,
                    value: value.to_string(),
                    why: "conflicts with planner.calibrate = true: a calibrated budget is chosen by measurement (remove one of them)".into(),
                });
            }
        }
        Ok(c)
    }

    pub fn budget(&self) -> Budget {
        Budget {
            samples: self.samples,
            iterations: self.iterations,
            policy_samples: self.policy_samples,
            elites: self.elites,
        }
    }

    /// This config with another budget, validated.
    pub fn with_budget(&self, b: Budget) -> Result<PlannerConfig, ConfigError> {
        let c = PlannerConfig {
            samples: b.samples,
            iterations: b.iterations,
            policy_samples: b.policy_samples,
            elites: b.elites,
            ..self.clone()
        };
        c.validate()?;
        Ok(c)
    }

    /// Candidates per iteration: the samples plus the policy trajectories.
    pub fn candidates(&self) -> usize {
        self.samples + self.policy_samples
    }

    /// (Mπ + N·M)·H: dynamics-and-reward sample-steps per plan.
    pub fn sample_steps(&self) -> usize {
        (self.policy_samples + self.iterations * self.samples) * self.horizon
    }

    /// Every value in its range, the first one that is not named in the error.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_budget()?;
        self.validate_distribution()?;
        self.validate_execution()
    }

    /// The horizon and the sampling budget.
    fn validate_budget(&self) -> Result<(), ConfigError> {
        let c = self;
        if !(1..=MAX_HORIZON).contains(&c.horizon) {
            return Err(bad(
                "horizon",
                c.horizon,
                &format!("must be in 1..={MAX_HORIZON}"),
            ));
        }
        if !(1..=64).contains(&c.iterations) {
            return Err(bad("iterations", c.iterations, "must be in 1..=64"));
        }
        if !(1..=8192).contains(&c.samples) {
            return Err(bad("samples", c.samples, "must be in 1..=8192"));
        }
        if !(1..=1024).contains(&c.policy_samples) {
            return Err(bad(
                "policy_samples",
                c.policy_samples,
                "must be in 1..=1024 (copy 0 is the fallback action)",
            ));
        }
        if c.elites < 1 || c.elites > c.candidates() {
            return Err(bad("elites", c.elites, "must be in 1..=samples + policy_samples"));
        }
        Ok(())
    }

    /// The return's and the refit's parameters.
    fn validate_distribution(&self) -> Result<(), ConfigError> {
        let c = self;
        let unit = |v: f32| v.is_finite() && (0.0..=1.0).contains(&v);
        if !unit(c.gamma) {
            return Err(bad("gamma", c.gamma, "must be in [0, 1]"));
        }
        if !unit(c.momentum_beta) {
            return Err(bad("momentum_beta", c.momentum_beta, "must be in [0, 1]"));
        }
        if !(c.temperature.is_finite() && c.temperature > 0.0) {
            return Err(bad("temperature", c.temperature, "must be > 0"));
        }
        for (field, v) in [
            ("sigma_init_action", c.sigma_init_action),
            ("sigma_init_gait", c.sigma_init_gait),
            ("sigma_min", c.sigma_min),
            ("sigma_max", c.sigma_max),
            ("sigma_policy", c.sigma_policy),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(field, v, "must be finite and ≥ 0"));
            }
        }
        if c.sigma_min > c.sigma_max {
            return Err(bad("sigma_min", c.sigma_min, "must be ≤ sigma_max"));
        }
        if !c.alphas.iter().all(|a| a.is_finite() && *a >= 0.0) {
            return Err(bad(
                "alphas",
                format!("{:?}", c.alphas),
                "each must be finite and ≥ 0",
            ));
        }
        Ok(())
    }

    /// How a plan runs: its deadline checks, threads and kernel.
    fn validate_execution(&self) -> Result<(), ConfigError> {
        let c = self;
        if !(c.deadline_safety.is_finite() && (1.0..=100.0).contains(&c.deadline_safety)) {
            return Err(bad("deadline_safety", c.deadline_safety, "must be in 1..=100"));
        }
        if c.chunk_rows > 8192 {
            return Err(bad(
                "chunk_rows",
                c.chunk_rows,
                "must be in 0..=8192 (0: automatic)",
            ));
        }
        if !(1..=MAX_THREADS).contains(&c.threads) {
            return Err(bad(
                "threads",
                c.threads,
                &format!("must be in 1..={MAX_THREADS}"),
            ));
        }
        if !c.worker_cpus.is_empty() && c.worker_cpus.len() != c.threads - 1 {
            return Err(bad(
                "worker_cpus",
                format!("{:?}", c.worker_cpus),
                &format!(
                    "must list one CPU per worker ({} for threads = {}), or be empty",
                    c.threads - 1,
                    c.threads
                ),
            ));
        }
        if c.kernel != "auto" && gaitd_mlp::Kernel::from_name(&c.kernel).is_none() {
            return Err(bad(
                "kernel",
                &c.kernel,
                "must be auto, scalar, glam, avx2 or avx512",
            ));
        }
        Ok(())
    }
}

fn bad(field: &'static str, value: impl std::fmt::Display, why: &str) -> ConfigError {
    ConfigError::Invalid {
        field,
        value: value.to_string(),
        why: why.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn section(text: &str) -> PlannerSection {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn profiles_are_valid_and_the_paper_profile_is_table_ii() {
        let p = PlannerConfig::paper();
        p.validate().unwrap();
        assert_eq!(
            (p.horizon, p.iterations, p.samples, p.policy_samples, p.elites),
            (6, 6, 500, 30, 60)
        );
        assert_eq!((p.gamma, p.momentum_beta, p.temperature), (0.99, 0.95, 0.5));
        assert_eq!(p.momentum, Momentum::NewFit);
        PlannerConfig::realtime().validate().unwrap();
        assert_eq!(p.sample_steps(), (30 + 6 * 500) * 6);
    }

    #[test]
    fn overrides_apply_on_top_of_the_profile() {
        let c = PlannerConfig::from_section(&section(
            "profile = \"paper\"\nsamples = 100\nmomentum = \"previous\"\noutput = \"mean\"",
        ))
        .unwrap();
        assert_eq!((c.samples, c.horizon), (100, 6));
        assert_eq!(c.momentum, Momentum::Previous);
        assert_eq!(c.output, OutputMode::Mean);
        assert_eq!(
            PlannerConfig::from_section(&section("")).unwrap().profile,
            "realtime"
        );
    }

    #[test]
    fn the_realtime_profile_calibrates_on_the_real_time_clock_unless_a_budget_is_given() {
        assert!(section("").calibrates(true));
        assert!(section("profile = \"realtime\"").calibrates(true));
        assert!(!section("").calibrates(false), "lockstep keeps the fixed budget");
        assert!(!section("profile = \"paper\"").calibrates(true));
        assert!(!section("samples = 64").calibrates(true));
        assert!(!section("calibrate = false").calibrates(true));
        assert!(section("calibrate = true").calibrates(false));
        assert!(section("profile = \"paper\"\ncalibrate = true").calibrates(false));
        assert_eq!(
            section("iterations = 3").fixed_budget_field(),
            Some(("iterations", 3))
        );
        assert_eq!(section("").calibration_share(), DEFAULT_CALIBRATION_SHARE);
        let b = Budget {
            samples: 48,
            iterations: 3,
            policy_samples: 6,
            elites: 10,
        };
        let c = PlannerConfig::realtime().with_budget(b).unwrap();
        assert_eq!((c.budget(), c.horizon), (b, 4));
        assert!(PlannerConfig::realtime()
            .with_budget(Budget { elites: 0, ..b })
            .is_err());
    }

    #[test]
    fn every_field_overrides_its_profile_value() {
        let c = PlannerConfig::from_section(&section(
            r#"
            profile = "paper"
            horizon = 5
            iterations = 3
            samples = 100
            policy_samples = 10
            elites = 20
            gamma = 0.9
            momentum_beta = 0.5
            momentum = "previous"
            temperature = 2.0
            sigma_init_action = 0.4
            sigma_init_gait = 0.2
            sigma_min = 0.1
            sigma_max = 1.5
            sigma_policy = 0.3
            alphas = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
            output = "mean"
            init_mean = "policy"
            rollout_velocity = "dynamics"
            seed = 9
            kernel = "scalar"
            chunk_rows = 7
            deadline_safety = 2.0
            threads = 2
            worker_cpus = [1]
            calibrate = false
            calibration_share = 0.5
            "#,
        ))
        .unwrap();
        // Every field by name: a new parameter must be added here too.
        let want = PlannerConfig {
            profile: "paper".into(),
            horizon: 5,
            iterations: 3,
            samples: 100,
            policy_samples: 10,
            elites: 20,
            gamma: 0.9,
            momentum_beta: 0.5,
            momentum: Momentum::Previous,
            temperature: 2.0,
            sigma_init_action: 0.4,
            sigma_init_gait: 0.2,
            sigma_min: 0.1,
            sigma_max: 1.5,
            sigma_policy: 0.3,
            alphas: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            output: OutputMode::Mean,
            init_mean: InitMean::Policy,
            rollout_velocity: RolloutVelocity::Dynamics,
            seed: 9,
            kernel: "scalar".into(),
            chunk_rows: 7,
            deadline_safety: 2.0,
            threads: 2,
            worker_cpus: vec![1],
        };
        assert_eq!(c, want);
    }

    #[test]
    fn bad_values_name_the_field() {
        for (text, field) in [
            ("profile = \"fast\"", "fast"),
            ("horizon = 0", "horizon"),
            ("horizon = 99", "horizon"),
            ("elites = 100000", "elites"),
            ("gamma = 1.5", "gamma"),
            ("temperature = 0.0", "temperature"),
            ("sigma_min = 3.0", "sigma_min"),
            ("alphas = [1.0, 1.0, 1.0, 1.0, -1.0, 1.0]", "alphas"),
            ("kernel = \"avx1024\"", "kernel"),
            ("chunk_rows = 100000", "chunk_rows"),
            ("deadline_safety = 0.5", "deadline_safety"),
            ("threads = 0", "threads"),
            ("threads = 65", "threads"),
            ("threads = 2\nworker_cpus = [0, 1]", "worker_cpus"),
            ("calibration_share = 0.0", "calibration_share"),
            ("calibration_share = 1.5", "calibration_share"),
            ("calibrate = true\nsamples = 64", "planner.calibrate"),
        ] {
            let e = PlannerConfig::from_section(&section(text))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{text}: {e}");
        }
        assert!(toml::from_str::<PlannerSection>("typo = 1").is_err());
        assert!(toml::from_str::<PlannerSection>("calibrate = 1").is_err());
        assert!(toml::from_str::<PlannerSection>("momentum = \"sideways\"").is_err());
        let e = toml::from_str::<PlannerSection>("rollout_velocity = \"guess\"").unwrap_err();
        assert!(e.to_string().contains("rollout_velocity"), "{e}");
    }
}
