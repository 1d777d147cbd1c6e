//! Scenario files (TOML): physics settings, the initial pose, a piecewise-constant operator
//! command schedule and external pushes.

use std::path::Path;

use gaitd_schema::validate::{GAIT_FREQ_RANGE, TEMPERATURE_RANGE, VX_MAX, VY_MAX, YAW_RATE_MAX};
use gaitd_schema::{operator_mode, Message, OperatorCmd};
use serde::{Deserialize, Serialize};

use crate::env::{EnvConfig, InitialPose};
use crate::model::{
    PhysicsParams, JOINT_ARMATURE_RANGE, JOINT_DAMPING_RANGE, JOINT_FRICTIONLOSS_RANGE, MASS_SCALE_RANGE,
    MOTOR_STRENGTH_RANGE,
};

/// Bounds beyond which a scenario value is a mistake rather than an experiment.
pub const MAX_PAYLOAD_KG: f64 = 20.0;
pub const MAX_LATENCY_S: f64 = 0.5;
pub const MAX_PUSH_N: f64 = 2000.0;
pub const MAX_PUSH_S: f64 = 10.0;
pub const CONTROL_RATE_RANGE_HZ: (f64, f64) = (10.0, 10_000.0);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum CommandMode {
    #[default]
    Stand,
    Walk,
    Damp,
    Estop,
}

impl CommandMode {
    pub const fn operator_mode(self) -> u32 {
        match self {
            CommandMode::Stand => operator_mode::STAND,
            CommandMode::Walk => operator_mode::WALK,
            CommandMode::Damp => operator_mode::DAMP,
            CommandMode::Estop => operator_mode::ESTOP,
        }
    }
}

/// The operator command from time `t` until the next point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandPoint {
    /// Start time, s (required).
    pub t: f64,
    #[serde(default)]
    pub mode: CommandMode,
    #[serde(default)]
    pub vx: f32,
    #[serde(default)]
    pub vy: f32,
    #[serde(default)]
    pub yaw_rate: f32,
    /// A fixed gait (θ1, θ2, θ3); with it or `gait_freq_hz` the command forces the gait.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gait: Option<[f32; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gait_freq_hz: Option<f32>,
}

/// An external force on the trunk's centre of mass.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Push {
    /// Start time, s (required).
    pub t: f64,
    /// World-frame force, N (required).
    pub force: [f64; 3],
    #[serde(default = "default_push_duration")]
    pub duration_s: f64,
}

fn default_push_duration() -> f64 {
    0.1
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    pub duration_s: f64,
    pub seed: u64,
    pub control_rate_hz: f64,
    pub substeps: u32,
    pub ground_friction: f64,
    pub payload_kg: f64,
    /// Leg-joint damping (N·m·s/rad), friction loss (N·m) and armature (kg·m²); absent keeps
    /// the model file's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub joint_damping: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub joint_frictionloss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub joint_armature: Option<f64>,
    /// Multiplies every robot body's mass and inertia.
    pub mass_scale: f64,
    /// Multiplies the motor torque and its limit.
    pub motor_strength: f64,
    pub command_latency_s: f64,
    pub ambient_temperature_c: f64,
    pub initial_pose: InitialPose,
    /// Sorted by strictly increasing `t`. Before the first point the operator asks for DAMP.
    pub commands: Vec<CommandPoint>,
    pub pushes: Vec<Push>,
}

impl Default for Scenario {
    fn default() -> Self {
        let p = PhysicsParams::default();
        let e = EnvConfig::default();
        Scenario {
            duration_s: 10.0,
            seed: e.seed,
            control_rate_hz: 1.0 / p.control_dt,
            substeps: p.substeps,
            ground_friction: p.ground_friction,
            payload_kg: p.payload_kg,
            joint_damping: p.joint_damping,
            joint_frictionloss: p.joint_frictionloss,
            joint_armature: p.joint_armature,
            mass_scale: p.mass_scale,
            motor_strength: p.motor_strength,
            command_latency_s: e.latency_s,
            ambient_temperature_c: e.ambient_temperature_c,
            initial_pose: e.initial_pose,
            commands: vec![CommandPoint {
                t: 0.0,
                mode: CommandMode::Stand,
                vx: 0.0,
                vy: 0.0,
                yaw_rate: 0.0,
                gait: None,
                gait_freq_hz: None,
            }],
            pushes: Vec::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// TOML syntax, a wrong type, or an unknown field (the message names it).
    #[error("{0}")]
    Parse(#[from] toml::de::Error),
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid {
        field: field.into(),
        message: message.into(),
    }
}

fn check_range(field: &str, x: f64, lo: f64, hi: f64) -> Result<(), ScenarioError> {
    if !x.is_finite() {
        return Err(invalid(field, format!("{x} is not finite")));
    }
    if x < lo || x > hi {
        return Err(invalid(field, format!("{x} outside [{lo}, {hi}]")));
    }
    Ok(())
}

fn check_positive(field: &str, x: f64, hi: f64) -> Result<(), ScenarioError> {
    if !x.is_finite() || x <= 0.0 || x > hi {
        return Err(invalid(field, format!("{x} must be > 0 and <= {hi}")));
    }
    Ok(())
}

impl Scenario {
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_str(&text)
    }

    /// Parses and validates a scenario.
    #[allow(clippy::should_implement_trait)]
    pub fn from_str(text: &str) -> Result<Self, ScenarioError> {
        let s: Scenario = toml::from_str(text)?;
        s.validate()?;
        Ok(s)
    }

    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a scenario always serialises")
    }

    pub fn validate(&self) -> Result<(), ScenarioError> {
        check_positive("duration_s", self.duration_s, 1e7)?;
        check_range(
            "control_rate_hz",
            self.control_rate_hz,
            CONTROL_RATE_RANGE_HZ.0,
            CONTROL_RATE_RANGE_HZ.1,
        )?;
        if !(1..=1000).contains(&self.substeps) {
            return Err(invalid(
                "substeps",
                format!("{} outside [1, 1000]", self.substeps),
            ));
        }
        check_positive("ground_friction", self.ground_friction, 10.0)?;
        check_range("payload_kg", self.payload_kg, 0.0, MAX_PAYLOAD_KG)?;
        for (field, x, (lo, hi)) in [
            ("joint_damping", self.joint_damping, JOINT_DAMPING_RANGE),
            (
                "joint_frictionloss",
                self.joint_frictionloss,
                JOINT_FRICTIONLOSS_RANGE,
            ),
            ("joint_armature", self.joint_armature, JOINT_ARMATURE_RANGE),
        ] {
            if let Some(x) = x {
                check_range(field, x, lo, hi)?;
            }
        }
        let (lo, hi) = MASS_SCALE_RANGE;
        check_range("mass_scale", self.mass_scale, lo, hi)?;
        let (lo, hi) = MOTOR_STRENGTH_RANGE;
        check_range("motor_strength", self.motor_strength, lo, hi)?;
        check_range("command_latency_s", self.command_latency_s, 0.0, MAX_LATENCY_S)?;
        check_range(
            "ambient_temperature_c",
            self.ambient_temperature_c,
            TEMPERATURE_RANGE.0 as f64,
            TEMPERATURE_RANGE.1 as f64,
        )?;

        let mut last_t = f64::NEG_INFINITY;
        for (i, c) in self.commands.iter().enumerate() {
            let f = |name: &str| format!("commands[{i}].{name}");
            check_range(&f("t"), c.t, 0.0, self.duration_s)?;
            if c.t <= last_t {
                return Err(invalid(
                    f("t"),
                    format!("{} is not after the previous command's {last_t}", c.t),
                ));
            }
            last_t = c.t;
            check_range(&f("vx"), c.vx as f64, -VX_MAX as f64, VX_MAX as f64)?;
            check_range(&f("vy"), c.vy as f64, -VY_MAX as f64, VY_MAX as f64)?;
            check_range(
                &f("yaw_rate"),
                c.yaw_rate as f64,
                -YAW_RATE_MAX as f64,
                YAW_RATE_MAX as f64,
            )?;
            if let Some(g) = c.gait {
                for (k, x) in g.iter().enumerate() {
                    let x = *x as f64;
                    if !x.is_finite() || !(0.0..1.0).contains(&x) {
                        return Err(invalid(
                            format!("commands[{i}].gait[{k}]"),
                            format!("{x} outside [0, 1)"),
                        ));
                    }
                }
            }
            if let Some(fr) = c.gait_freq_hz {
                check_range(
                    &f("gait_freq_hz"),
                    fr as f64,
                    GAIT_FREQ_RANGE.0 as f64,
                    GAIT_FREQ_RANGE.1 as f64,
                )?;
            }
        }
        for (i, p) in self.pushes.iter().enumerate() {
            let f = |name: &str| format!("pushes[{i}].{name}");
            check_range(&f("t"), p.t, 0.0, self.duration_s)?;
            for (k, x) in p.force.iter().enumerate() {
                check_range(&format!("pushes[{i}].force[{k}]"), *x, -MAX_PUSH_N, MAX_PUSH_N)?;
            }
            check_positive(&f("duration_s"), p.duration_s, MAX_PUSH_S)?;
        }
        Ok(())
    }

    /// The operator command in effect at time `t` (header left for the caller: session 0,
    /// seq 0, stamp 0). Before the first command point: DAMP, zero velocity.
    pub fn command_at(&self, t: f64) -> OperatorCmd {
        let mut cmd = OperatorCmd::empty(0);
        let n = self.commands.partition_point(|c| c.t <= t);
        let Some(c) = n.checked_sub(1).map(|i| &self.commands[i]) else {
            cmd.mode = operator_mode::DAMP;
            cmd.vx = 0.0;
            cmd.vy = 0.0;
            cmd.yaw_rate = 0.0;
            return cmd;
        };
        cmd.mode = c.mode.operator_mode();
        cmd.vx = c.vx;
        cmd.vy = c.vy;
        cmd.yaw_rate = c.yaw_rate;
        if c.gait.is_some() || c.gait_freq_hz.is_some() {
            cmd.fixed_gait = 1;
            if let Some(g) = c.gait {
                cmd.gait = g;
            }
            if let Some(f) = c.gait_freq_hz {
                cmd.gait_freq_hz = f;
            }
        }
        cmd
    }

    /// Pushes that start in [t0, t1): call once per tick with the tick's time span.
    pub fn pushes_starting(&self, t0: f64, t1: f64) -> impl Iterator<Item = &Push> + '_ {
        self.pushes.iter().filter(move |p| p.t >= t0 && p.t < t1)
    }

    pub fn physics_params(&self) -> PhysicsParams {
        PhysicsParams {
            control_dt: 1.0 / self.control_rate_hz,
            substeps: self.substeps,
            ground_friction: self.ground_friction,
            payload_kg: self.payload_kg,
            joint_damping: self.joint_damping,
            joint_frictionloss: self.joint_frictionloss,
            joint_armature: self.joint_armature,
            mass_scale: self.mass_scale,
            motor_strength: self.motor_strength,
        }
    }

    pub fn env_config(&self) -> EnvConfig {
        EnvConfig {
            latency_s: self.command_latency_s,
            initial_pose: self.initial_pose,
            seed: self.seed,
            ambient_temperature_c: self.ambient_temperature_c,
        }
    }

    /// Number of control ticks in the scenario.
    pub fn ticks(&self) -> u64 {
        (self.duration_s * self.control_rate_hz).round() as u64
    }
}

impl std::str::FromStr for Scenario {
    type Err = ScenarioError;
    fn from_str(text: &str) -> Result<Self, ScenarioError> {
        Scenario::from_str(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err_field(text: &str) -> String {
        match Scenario::from_str(text) {
            Err(ScenarioError::Invalid { field, .. }) => field,
            other => panic!("expected a validation error, got {other:?}"),
        }
    }

    #[test]
    fn empty_file_gives_the_defaults() {
        let s = Scenario::from_str("").unwrap();
        assert_eq!(s, Scenario::default());
        assert_eq!(s.duration_s, 10.0);
        assert_eq!(s.substeps, 4);
        assert_eq!(s.ground_friction, 0.8);
        assert_eq!(s.initial_pose, InitialPose::Lying);
        assert!((s.physics_params().control_dt - 1.0 / 330.0).abs() < 1e-15);
        assert_eq!(s.physics_params(), PhysicsParams::default());
        assert_eq!(s.env_config(), EnvConfig::default());
        assert_eq!(s.command_at(3.0).mode, operator_mode::STAND);
    }

    #[test]
    fn schedule_is_piecewise_constant() {
        let s = Scenario::from_str(
            r#"
            duration_s = 5
            [[commands]]
            t = 1.0
            mode = "stand"
            [[commands]]
            t = 2.0
            mode = "walk"
            vx = 0.5
            gait = [0.0, 0.5, 0.0]
            [[commands]]
            t = 3.0
            mode = "walk"
            vy = -0.2
            yaw_rate = 1.0
            "#,
        )
        .unwrap();
        assert_eq!(s.command_at(0.5).mode, operator_mode::DAMP);
        assert_eq!(s.command_at(1.0).mode, operator_mode::STAND);
        let c = s.command_at(2.5);
        assert_eq!(
            (c.mode, c.vx, c.fixed_gait, c.gait),
            (operator_mode::WALK, 0.5, 1, [0.0, 0.5, 0.0])
        );
        assert_eq!(c.gait_freq_hz, OperatorCmd::empty(0).gait_freq_hz);
        let c = s.command_at(100.0);
        assert_eq!((c.vx, c.vy, c.yaw_rate, c.fixed_gait), (0.0, -0.2, 1.0, 0));
    }

    #[test]
    fn bad_values_name_their_field() {
        assert_eq!(err_field("duration_s = -1.0"), "duration_s");
        assert_eq!(err_field("duration_s = nan"), "duration_s");
        assert_eq!(err_field("ground_friction = 0.0"), "ground_friction");
        assert_eq!(err_field("substeps = 0"), "substeps");
        assert_eq!(err_field("payload_kg = -2.0"), "payload_kg");
        assert_eq!(err_field("joint_damping = -0.1"), "joint_damping");
        assert_eq!(err_field("joint_frictionloss = 50.0"), "joint_frictionloss");
        assert_eq!(err_field("joint_armature = nan"), "joint_armature");
        assert_eq!(err_field("mass_scale = 0.1"), "mass_scale");
        assert_eq!(err_field("motor_strength = 3.0"), "motor_strength");
        assert_eq!(err_field("command_latency_s = inf"), "command_latency_s");
        assert_eq!(
            err_field("[[commands]]\nt = 1.0\n[[commands]]\nt = 0.5"),
            "commands[1].t"
        );
        assert_eq!(
            err_field("[[commands]]\nt = 1.0\n[[commands]]\nt = 1.0"),
            "commands[1].t"
        );
        assert_eq!(err_field("[[commands]]\nt = 0.0\nvx = 5.0"), "commands[0].vx");
        assert_eq!(
            err_field("[[commands]]\nt = 0.0\nyaw_rate = nan"),
            "commands[0].yaw_rate"
        );
        assert_eq!(
            err_field("[[commands]]\nt = 0.0\ngait = [0.5, 1.0, 0.0]"),
            "commands[0].gait[1]"
        );
        assert_eq!(
            err_field("[[commands]]\nt = 0.0\ngait_freq_hz = 9.0"),
            "commands[0].gait_freq_hz"
        );
        assert_eq!(
            err_field("[[pushes]]\nt = 1.0\nforce = [0.0, nan, 0.0]"),
            "pushes[0].force[1]"
        );
        assert_eq!(
            err_field("[[pushes]]\nt = 1.0\nforce = [0.0, 1.0, 0.0]\nduration_s = 0.0"),
            "pushes[0].duration_s"
        );
        assert_eq!(
            err_field("duration_s = 2.0\n[[pushes]]\nt = 3.0\nforce = [1.0, 0.0, 0.0]"),
            "pushes[0].t"
        );
    }

    #[test]
    fn unknown_fields_and_bad_enums_are_parse_errors_naming_them() {
        for (text, needle) in [
            ("duration = 3.0", "duration"),
            ("initial_pose = \"sitting\"", "sitting"),
            ("[[commands]]\nt = 0.0\nmode = \"run\"", "run"),
            ("[[commands]]\nt = 0.0\nspeed = 1.0", "speed"),
            ("[[pushes]]\nt = 0.0", "force"),
        ] {
            match Scenario::from_str(text) {
                Err(ScenarioError::Parse(e)) => assert!(e.to_string().contains(needle), "{e}"),
                other => panic!("{text}: {other:?}"),
            }
        }
    }

    #[test]
    fn round_trips_through_toml() {
        let mut s = Scenario::default();
        s.commands.push(CommandPoint {
            t: 2.0,
            mode: CommandMode::Walk,
            vx: 0.7,
            vy: 0.0,
            yaw_rate: -0.3,
            gait: Some([0.5, 0.0, 0.0]),
            gait_freq_hz: Some(2.5),
        });
        s.pushes.push(Push {
            t: 4.0,
            force: [0.0, 50.0, 0.0],
            duration_s: 0.2,
        });
        let back = Scenario::from_str(&s.to_toml_string()).unwrap();
        assert_eq!(back, s);
        s.joint_damping = Some(1.5);
        s.joint_armature = Some(0.02);
        s.mass_scale = 1.05;
        let back = Scenario::from_str(&s.to_toml_string()).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn robot_parameters_reach_the_physics_params() {
        let s = Scenario::from_str(
            "joint_damping = 2.0\njoint_frictionloss = 0.1\njoint_armature = 0.015\nmass_scale = 1.1\nmotor_strength = 0.9",
        )
        .unwrap();
        let p = s.physics_params();
        assert_eq!(p.joint_damping, Some(2.0));
        assert_eq!(p.joint_frictionloss, Some(0.1));
        assert_eq!(p.joint_armature, Some(0.015));
        assert_eq!((p.mass_scale, p.motor_strength), (1.1, 0.9));
        assert!(p.validate().is_ok());
    }
}
