//! Daemon configuration (TOML). Every field has a default; unknown fields and bad values are
//! errors at start-up, never surprises in the loop.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use gaitd_planner::PlannerSection;
pub use gaitd_service::{RealtimeConfig, Scheduler};
use serde::Deserialize;

/// What drives the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The stand controller only (no weights needed).
    Stand,
    /// The cloned policy with a fixed gait (the baselines), on WALK.
    Policy,
    /// The MPPI planner, gait chosen by the plan, on WALK.
    Mppi,
    /// Plan every tick and publish the plan in telemetry, but send the stand controller's
    /// command: how timing is validated before a controller is trusted with the robot.
    Shadow,
}

impl Mode {
    pub fn needs_weights(self) -> bool {
        self != Mode::Stand
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaitConfig {
    /// The gait before the operator or the planner picks one (θ1, θ2, θ3): trot.
    pub theta: [f32; 3],
    pub freq_hz: f32,
    pub duty: f32,
}

impl Default for GaitConfig {
    fn default() -> Self {
        GaitConfig {
            theta: [0.5, 0.0, 0.0],
            freq_hz: 3.0,
            duty: 0.5,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clocking {
    /// Absolute-deadline timer at `rate_hz`.
    Realtime,
    /// One tick per received LowState (the simulator's lockstep mode).
    Lockstep,
}

/// A field's check: `ok`, or an error naming the field, its value and the rule.
fn check(ok: bool, field: &'static str, value: impl ToString, why: &'static str) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            field,
            value: value.to_string(),
            why,
        })
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub clocking: Clocking,
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// Ticks without a fresh LowState after which the daemon commands damping.
    pub stale_ticks_to_damp: u32,
    /// How long the state publisher must have been silent, ms, before another session may
    /// take its place (a simulator restart); until then another publisher's states are
    /// rejected as `foreign_session`.
    pub session_takeover_ms: u32,
    /// Ticks of damping sent on shutdown before exiting.
    pub shutdown_damping_ticks: u32,
    /// Damping gain, N·m·s/rad, for damping commands.
    pub damping_kd: f32,
    /// Robot mass for the gravity feed-forward, kg.
    pub robot_mass_kg: f32,
    pub stand: StandConfig,
    pub mode: Mode,
    /// Directory of dreamer weights (manifest.toml + safetensors); needed by every mode but
    /// `stand`. Unset: the trained weights (see [`default_weights_candidates`]).
    pub weights: Option<PathBuf>,
    /// A plan must finish this long before the tick's deadline, µs (time to publish).
    pub plan_margin_us: u32,
    pub gait: GaitConfig,
    pub planner: PlannerSection,
    /// Memory locking, scheduling policy and CPU of the control thread.
    pub realtime: RealtimeConfig,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StandConfig {
    /// Trunk height to stand at, m.
    pub height_m: f32,
    /// Time to go from the pose at start to the stand pose, s.
    pub rise_time_s: f32,
    pub kp: f32,
    pub kd: f32,
    /// Stiffness at the start of the rise (ramps up to `kp`), so a folded robot is not jerked.
    pub kp_start: f32,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            clocking: Clocking::Realtime,
            rate_hz: 330.0,
            stale_ticks_to_damp: 2,
            session_takeover_ms: (gaitd_host::SESSION_TAKEOVER_NS / 1_000_000) as u32,
            shutdown_damping_ticks: gaitd_host::SHUTDOWN_DAMPING_TICKS,
            damping_kd: gaitd_host::DAMPING_KD,
            robot_mass_kg: 12.74,
            stand: StandConfig::default(),
            mode: Mode::Stand,
            weights: None,
            plan_margin_us: 300,
            gait: GaitConfig::default(),
            planner: PlannerSection {
                profile: Some("realtime".into()),
                ..PlannerSection::default()
            },
            realtime: RealtimeConfig::default(),
        }
    }
}

impl Default for StandConfig {
    fn default() -> Self {
        StandConfig {
            height_m: 0.28,
            rise_time_s: 1.5,
            kp: 80.0,
            kd: 2.0,
            kp_start: 20.0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("config {path}: {message}")]
    Parse { path: String, message: String },
    #[error("config: {0}")]
    Planner(String),
    #[error("config: {field} = {value} is invalid: {why}")]
    Invalid {
        field: &'static str,
        value: String,
        why: &'static str,
    },
    #[error(
        "config: modes policy, mppi and shadow need a weights directory; none was named \
         (weights = \"DIR\" in the config, or --weights DIR) and no default exists: tried {}",
        tried.join(", ")
    )]
    NoWeights { tried: Vec<String> },
}

/// Names the weights directory when neither the config nor `--weights` does.
pub const WEIGHTS_ENV: &str = "GAITD_WEIGHTS";
/// The committed trained weights, relative to the workspace root.
pub const TRAINED_WEIGHTS: &str = "weights/trained";

/// Where the default weights are looked for, in order, each with how to name it in an error:
/// `$GAITD_WEIGHTS` alone when it is set and not empty (an explicit choice is never replaced
/// by another directory); otherwise `weights/trained` under the current directory, then
/// under the workspace this binary was built from (so `target/*/gaitd` finds them from
/// anywhere on the machine that built it).
pub fn default_weights_candidates(env: Option<&OsStr>) -> Vec<(PathBuf, String)> {
    if let Some(dir) = env.filter(|v| !v.is_empty()) {
        let dir = PathBuf::from(dir);
        let how = format!("${WEIGHTS_ENV} = {}", dir.display());
        return vec![(dir, how)];
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map_or_else(|| PathBuf::from(TRAINED_WEIGHTS), |ws| ws.join(TRAINED_WEIGHTS));
    let how = format!("{} (the workspace gaitd was built in)", built.display());
    vec![
        (
            PathBuf::from(TRAINED_WEIGHTS),
            format!("{TRAINED_WEIGHTS} (under the current directory)"),
        ),
        (built, how),
    ]
}

/// The first candidate that is a directory.
pub fn find_default_weights(candidates: &[(PathBuf, String)]) -> Result<PathBuf, ConfigError> {
    candidates
        .iter()
        .find(|(dir, _)| dir.is_dir())
        .map(|(dir, _)| dir.clone())
        .ok_or_else(|| ConfigError::NoWeights {
            tried: candidates.iter().map(|(_, how)| how.clone()).collect(),
        })
}

impl Config {
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            ConfigError::Parse { message, .. } => ConfigError::Parse {
                path: path.display().to_string(),
                message,
            },
            other => other,
        })
    }

    /// Fills `weights` with the default (see [`default_weights_candidates`]; `env` is
    /// `$GAITD_WEIGHTS`) when the mode needs weights and none is named. Returns whether it did.
    pub fn resolve_default_weights(&mut self, env: Option<&OsStr>) -> Result<bool, ConfigError> {
        if !self.mode.needs_weights() || self.weights.is_some() {
            return Ok(false);
        }
        self.weights = Some(find_default_weights(&default_weights_candidates(env))?);
        Ok(true)
    }

    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: "<text>".into(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_loop()?;
        self.stand.validate()?;
        self.gait.validate()?;
        gaitd_planner::PlannerConfig::from_section(&self.planner)
            .map_err(|e| ConfigError::Planner(e.to_string()))?;
        self.realtime
            .validate()
            .map_err(|(field, value, why)| ConfigError::Invalid { field, value, why })?;
        Ok(())
    }

    /// The loop's own fields.
    fn validate_loop(&self) -> Result<(), ConfigError> {
        check(
            self.rate_hz.is_finite() && (10.0..=2000.0).contains(&self.rate_hz),
            "rate_hz",
            self.rate_hz,
            "must be in 10..=2000",
        )?;
        check(
            self.stale_ticks_to_damp >= 1,
            "stale_ticks_to_damp",
            self.stale_ticks_to_damp,
            "must be ≥ 1",
        )?;
        check(
            (1..=10_000).contains(&self.session_takeover_ms),
            "session_takeover_ms",
            self.session_takeover_ms,
            "must be in 1..=10000",
        )?;
        check(
            self.damping_kd.is_finite() && self.damping_kd > 0.0 && self.damping_kd <= gaitd_go1::KD_MAX,
            "damping_kd",
            self.damping_kd,
            "must be in (0, 50]",
        )?;
        check(
            self.robot_mass_kg.is_finite() && (5.0..=30.0).contains(&self.robot_mass_kg),
            "robot_mass_kg",
            self.robot_mass_kg,
            "must be in 5..=30",
        )?;
        check(
            (self.plan_margin_us as u64) * 1000 < self.period_ns(),
            "plan_margin_us",
            self.plan_margin_us,
            "must be shorter than the tick period",
        )?;
        Ok(())
    }

    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }

    /// What the controller host needs of this config (`record`: a lockstep recording).
    pub fn host_config(&self, record: Option<std::path::PathBuf>) -> gaitd_host::HostConfig {
        let period_ns = self.period_ns();
        gaitd_host::HostConfig {
            clocking: match self.clocking {
                Clocking::Realtime => gaitd_host::Clocking::Realtime { period_ns },
                Clocking::Lockstep => gaitd_host::Clocking::Lockstep,
            },
            period_ns,
            damping_kd: self.damping_kd,
            shutdown_damping_ticks: self.shutdown_damping_ticks,
            session_stale_ns: self.session_takeover_ms as u64 * 1_000_000,
            truth: false,
            alloc_count_after_ticks: self.rate_hz as u64,
            alloc_traces: 0,
            record,
        }
    }
}

impl StandConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        let s = self;
        check(
            s.height_m.is_finite()
                && gaitd_go1::kinematics::stand_pose(s.height_m).is_some()
                && (0.15..=0.33).contains(&s.height_m),
            "stand.height_m",
            s.height_m,
            "must be a reachable height in 0.15..=0.33",
        )?;
        check(
            s.rise_time_s.is_finite() && (0.2..=10.0).contains(&s.rise_time_s),
            "stand.rise_time_s",
            s.rise_time_s,
            "must be in 0.2..=10",
        )?;
        check(
            s.kp.is_finite() && s.kp > 0.0 && s.kp <= gaitd_go1::KP_MAX,
            "stand.kp",
            s.kp,
            "must be in (0, 500]",
        )?;
        check(
            s.kd.is_finite() && (0.0..=gaitd_go1::KD_MAX).contains(&s.kd),
            "stand.kd",
            s.kd,
            "must be in [0, 50]",
        )?;
        check(
            s.kp_start.is_finite() && s.kp_start >= 0.0 && s.kp_start <= s.kp,
            "stand.kp_start",
            s.kp_start,
            "must be in [0, kp]",
        )?;
        Ok(())
    }
}

impl GaitConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        let g = self;
        check(
            g.theta.iter().all(|t| t.is_finite() && (0.0..1.0).contains(t)),
            "gait.theta",
            format!("{:?}", g.theta),
            "each offset must be in [0, 1)",
        )?;
        check(
            g.freq_hz.is_finite() && (1.0..=5.0).contains(&g.freq_hz),
            "gait.freq_hz",
            g.freq_hz,
            "must be in 1..=5",
        )?;
        check(
            g.duty.is_finite() && (0.1..=0.9).contains(&g.duty),
            "gait.duty",
            g.duty,
            "must be in 0.1..=0.9",
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        Config::default().validate().unwrap();
        assert_eq!(Config::from_toml("").unwrap().rate_hz, 330.0);
        assert_eq!(Config::default().period_ns(), 3_030_303);
    }

    #[test]
    fn the_example_file_is_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("gaitd.example.toml");
        let c = Config::from_file(&path).unwrap();
        let d = Config::default();
        assert_eq!(format!("{c:?}"), format!("{d:?}"));
    }

    #[test]
    fn fields_parse() {
        let c = Config::from_toml("clocking = \"lockstep\"\n[stand]\nheight_m = 0.26\n").unwrap();
        assert_eq!(c.clocking, Clocking::Lockstep);
        assert_eq!(c.stand.height_m, 0.26);
        assert_eq!(c.stand.kp, StandConfig::default().kp);
    }

    #[test]
    fn bad_configs_name_the_problem() {
        let e = Config::from_toml("rate_hz = 0.0").unwrap_err().to_string();
        assert!(e.contains("rate_hz"), "{e}");
        let e = Config::from_toml("rate_hz = nan").unwrap_err().to_string();
        assert!(e.contains("rate_hz"), "{e}");
        let e = Config::from_toml("typo = 1").unwrap_err().to_string();
        assert!(e.contains("typo"), "{e}");
        let e = Config::from_toml("[stand]\nheight_m = 0.9")
            .unwrap_err()
            .to_string();
        assert!(e.contains("stand.height_m"), "{e}");
        let e = Config::from_toml("clocking = \"fast\"").unwrap_err().to_string();
        assert!(e.contains("clocking") || e.contains("fast"), "{e}");
        let e = Config::from_toml("mode = \"walk\"").unwrap_err().to_string();
        assert!(e.contains("walk"), "{e}");
        let e = Config::from_toml("[planner]\nsamples = 0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("planner.samples"), "{e}");
        let e = Config::from_toml("[planner]\ncalibrate = true\nsamples = 64")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("planner.samples") && e.contains("planner.calibrate"),
            "{e}"
        );
        let e = Config::from_toml("[planner]\ncalibration_share = 2.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("planner.calibration_share"), "{e}");
        let e = Config::from_toml("[planner]\nprofile = \"fast\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("fast"), "{e}");
        let e = Config::from_toml("[gait]\ntheta = [0.5, 1.5, 0.0]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("gait.theta"), "{e}");
        let e = Config::from_toml("[stand]\nkp = 10.0\nkp_start = 20.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("kp_start"), "{e}");
        let e = Config::from_toml("[realtime]\npriority = 120")
            .unwrap_err()
            .to_string();
        assert!(e.contains("realtime.priority"), "{e}");
        let e = Config::from_toml("[realtime]\nscheduler = \"deadline\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("deadline"), "{e}");
    }

    #[test]
    fn a_learned_mode_without_weights_is_valid_and_gets_the_default() {
        // The default is resolved at start-up, not by the config check.
        let mut c = Config::from_toml("mode = \"mppi\"").unwrap();
        assert!(c.weights.is_none());

        let scratch = std::env::temp_dir().join(format!("gaitd-config-weights-{}", std::process::id()));
        std::fs::create_dir_all(&scratch).unwrap();
        assert!(c.resolve_default_weights(Some(scratch.as_os_str())).unwrap());
        assert_eq!(c.weights.as_deref(), Some(scratch.as_path()));

        // A named directory is kept, and stand needs none.
        let named = PathBuf::from("elsewhere");
        c.weights = Some(named.clone());
        assert!(!c.resolve_default_weights(Some(scratch.as_os_str())).unwrap());
        assert_eq!(c.weights, Some(named));
        let mut stand = Config::default();
        assert!(!stand.resolve_default_weights(None).unwrap());
        assert!(stand.weights.is_none());

        // $GAITD_WEIGHTS is the only candidate when set: a missing one is an error naming it.
        let missing = scratch.join("missing");
        let mut c = Config::from_toml("mode = \"shadow\"").unwrap();
        let e = c
            .resolve_default_weights(Some(missing.as_os_str()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("need a weights directory")
                && e.contains("--weights DIR")
                && e.contains(&format!("$GAITD_WEIGHTS = {}", missing.display())),
            "{e}"
        );
        assert!(!e.contains(TRAINED_WEIGHTS), "{e}");
        std::fs::remove_dir_all(&scratch).unwrap();

        // Unset (or empty): the current directory's weights/trained, then the workspace's.
        for env in [None, Some(OsStr::new(""))] {
            let cands = default_weights_candidates(env);
            assert_eq!(cands.len(), 2);
            assert_eq!(cands[0].0, Path::new(TRAINED_WEIGHTS));
            assert!(cands[1].0.is_absolute() && cands[1].0.ends_with(TRAINED_WEIGHTS));
            assert!(cands[1]
                .0
                .parent()
                .unwrap()
                .parent()
                .unwrap()
                .join("daemon")
                .is_dir());
        }
        let nowhere = [(PathBuf::from("no/such/dir"), "no/such/dir (test)".to_string())];
        let e = find_default_weights(&nowhere).unwrap_err().to_string();
        assert!(e.contains("tried no/such/dir (test)"), "{e}");
    }

    #[test]
    fn realtime_fields_parse() {
        let c = Config::from_toml("[realtime]\nscheduler = \"other\"\ncpu = 1\nlock_memory = false").unwrap();
        assert_eq!(c.realtime.scheduler, Scheduler::Other);
        assert_eq!(c.realtime.cpu, Some(1));
        assert!(!c.realtime.lock_memory && !c.realtime.required);
    }
}
