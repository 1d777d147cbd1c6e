//! Planner configuration: named profiles, each field overridable from TOML.

use serde::Deserialize;

/// Longest horizon the fixed-size per-step buffers hold.
pub const MAX_HORIZON: usize = 16;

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

/// Every planner parameter. Profiles give complete values; a config file may override any.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerConfig {
    pub profile: String,
    pub horizon: usize,
    pub iterations: usize,
    pub samples: usize,
    pub policy_samples: usize,
    pub elites: usize,
    pub gamma: f32,
    /// β of the momentum update, under `momentum`'s convention.
    pub momentum_beta: f32,
    pub momentum: Momentum,
    /// T in w = exp(T·(R − R_max)).
    pub temperature: f32,
    pub sigma_init_action: f32,
    pub sigma_init_gait: f32,
    pub sigma_min: f32,
    pub sigma_max: f32,
    /// Noise on the policy copies after their first step.
    pub sigma_policy: f32,
    /// α1..α4 weight the reward net's terms, α5 the actor divergence, α6 the gait continuity.
    pub alphas: [f32; 6],
    pub output: OutputMode,
    pub init_mean: InitMean,
    pub seed: u64,
    /// "auto" or a kernel name (scalar, glam, avx2, avx512).
    pub kernel: String,
}

/// The `[planner]` table: a profile name plus optional overrides.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerSection {
    pub profile: Option<String>,
    pub horizon: Option<usize>,
    pub iterations: Option<usize>,
    pub samples: Option<usize>,
    pub policy_samples: Option<usize>,
    pub elites: Option<usize>,
    pub gamma: Option<f32>,
    pub momentum_beta: Option<f32>,
    pub momentum: Option<Momentum>,
    pub temperature: Option<f32>,
    pub sigma_init_action: Option<f32>,
    pub sigma_init_gait: Option<f32>,
    pub sigma_min: Option<f32>,
    pub sigma_max: Option<f32>,
    pub sigma_policy: Option<f32>,
    pub alphas: Option<[f32; 6]>,
    pub output: Option<OutputMode>,
    pub init_mean: Option<InitMean>,
    pub seed: Option<u64>,
    pub kernel: Option<String>,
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
    /// The paper's Table II: H 6, N 6, M 500, Mπ 30, 60 elites, γ 0.99, β 0.95, T 0.5.
    pub fn paper() -> PlannerConfig {
        PlannerConfig {
            profile: "paper".into(),
            horizon: 6,
            iterations: 6,
            samples: 500,
            policy_samples: 30,
            elites: 60,
            gamma: 0.99,
            momentum_beta: 0.95,
            momentum: Momentum::NewFit,
            temperature: 0.5,
            sigma_init_action: 0.5,
            sigma_init_gait: 0.1,
            sigma_min: 0.05,
            sigma_max: 2.0,
            sigma_policy: 0.1,
            alphas: [1.0, 1.0, 1.0, 1.0, 0.1, 1.0],
            output: OutputMode::Sample,
            init_mean: InitMean::Shifted,
            seed: 1,
            kernel: "auto".into(),
        }
    }

    /// The largest budget measured to plan within a 330 Hz tick on one core of the
    /// development machine with margin (see the planner benchmark in the README).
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
        macro_rules! set {
            ($($f:ident),*) => {$( if let Some(v) = &s.$f { c.$f = v.clone(); } )*};
        }
        set!(
            horizon,
            iterations,
            samples,
            policy_samples,
            elites,
            gamma,
            momentum_beta,
            momentum,
            temperature,
            sigma_init_action,
            sigma_init_gait,
            sigma_min,
            sigma_max,
            sigma_policy,
            alphas,
            output,
            init_mean,
            seed,
            kernel
        );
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

    pub fn validate(&self) -> Result<(), ConfigError> {
        fn bad(field: &'static str, value: impl std::fmt::Display, why: &str) -> ConfigError {
            ConfigError::Invalid {
                field,
                value: value.to_string(),
                why: why.into(),
            }
        }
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
        ] {
            let e = PlannerConfig::from_section(&section(text))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{text}: {e}");
        }
        assert!(toml::from_str::<PlannerSection>("typo = 1").is_err());
        assert!(toml::from_str::<PlannerSection>("momentum = \"sideways\"").is_err());
    }
}
