//! The learned controllers: observation → planner (or cloned policy) → action → LowCmd.
//! Built once at start-up from the weights and the planner config; `tick` allocates nothing.
//!
//! Data flow per tick: LowState + operator command + the gait clock → observation (layout in
//! `gaitd_weights::obs`) → the estimator's body velocity written into it → history → `policy` (cloned policy, fixed gait) or `mppi`
//! (Algorithm 1, gait chosen by the plan) → action in the weights' action space →
//! `q_des = q_nominal + scale·a` under the weights' Kp and Kd.

use gaitd_planner::calibrate::{calibrate, Calibration, CalibrationSpec, Pacing};
use gaitd_planner::{Model, PlanInput, PlanOutput, PlannerConfig, Workspace};
use gaitd_schema::{motor_mode, LowCmd, LowState, OperatorCmd, NUM_JOINTS};
use gaitd_weights::obs::{self, ObsInputs, ACTION_DIM, GAIT_DIM, OBS_DIM};
use gaitd_weights::{Control, Dreamer};

use crate::config::{Config, Mode};

#[derive(Debug, thiserror::Error)]
pub enum LearnedError {
    #[error("weights: {0}")]
    Weights(#[from] gaitd_weights::WeightsError),
    #[error("planner: {0}")]
    Planner(#[from] gaitd_planner::PlannerError),
    #[error("planner config: {0}")]
    Config(#[from] gaitd_planner::ConfigError),
    #[error("weights predict steps of {weights_dt} s but the daemon ticks every {tick_dt} s (rate_hz); train for this rate or change rate_hz")]
    Rate { weights_dt: f64, tick_dt: f64 },
}

/// How the planner's budget was set.
#[derive(Debug, Clone)]
pub enum BudgetSource {
    /// The profile's or the config's fixed budget.
    Fixed,
    /// Measured at start-up on this machine.
    Calibrated(Box<Calibration>),
}

pub struct Learned {
    model: Model,
    ws: Workspace,
    budget: BudgetSource,
    mode: Mode,
    /// The weights' action space (gains, scale, clip, nominal pose).
    control: Control,
    /// `control.q_nominal` as the observation builder takes it.
    q_nominal: [f32; NUM_JOINTS],
    dt: f32,
    /// The gait in force (θ) and the gait clock.
    gait: [f32; GAIT_DIM],
    default_gait: [f32; GAIT_DIM],
    freq_hz: f32,
    duty: f32,
    clock: f32,
    /// The last two actions sent, in the action space.
    action: [f32; ACTION_DIM],
    last_action: [f32; ACTION_DIM],
    obs: [f32; OBS_DIM],
    /// The planner's or the policy's action of the last tick that ran one (telemetry).
    pub proposed: [f32; ACTION_DIM],
}

impl Learned {
    /// Loads and checks everything a learned mode needs; every problem is an error here,
    /// never in the loop.
    pub fn new(cfg: &Config, dreamer: &Dreamer) -> Result<Learned, LearnedError> {
        let planner = PlannerConfig::from_section(&cfg.planner)?;
        let c = &dreamer.manifest.control;
        let tick_dt = 1.0 / cfg.rate_hz;
        if ((c.dt_s - tick_dt) / tick_dt).abs() > 1e-3 {
            return Err(LearnedError::Rate {
                weights_dt: c.dt_s,
                tick_dt,
            });
        }
        let model = Model::new(dreamer, planner)?;
        let ws = model.workspace();
        let mut q_nominal = [0.0; NUM_JOINTS];
        q_nominal.copy_from_slice(&c.q_nominal);
        Ok(Learned {
            model,
            ws,
            budget: BudgetSource::Fixed,
            mode: cfg.mode,
            control: c.clone(),
            q_nominal,
            dt: tick_dt as f32,
            gait: cfg.gait.theta,
            default_gait: cfg.gait.theta,
            freq_hz: cfg.gait.freq_hz,
            duty: cfg.gait.duty,
            clock: 0.0,
            action: [0.0; ACTION_DIM],
            last_action: [0.0; ACTION_DIM],
            obs: [0.0; OBS_DIM],
            proposed: [0.0; ACTION_DIM],
        })
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    pub fn budget_source(&self) -> &BudgetSource {
        &self.budget
    }

    /// Whether this mode plans (and so has a budget to size).
    pub fn plans(&self) -> bool {
        matches!(self.mode, Mode::Mppi | Mode::Shadow)
    }

    /// The planner's budget in telemetry's order (`gaitd_schema::plan_budget`), zeros when
    /// this mode does not plan.
    pub fn budget_array(&self) -> [u32; 5] {
        if !self.plans() {
            return [0; 5];
        }
        let c = self.model.config();
        [c.horizon, c.iterations, c.samples, c.policy_samples, c.elites].map(|v| v as u32)
    }

    /// "realtime (H 4 N 2 M 32 Mπ 8 elites 8, kernel avx2; calibrated …)" for the log, the
    /// STATUS line and the summary.
    pub fn describe(&self) -> String {
        let c = self.model.config();
        let how = match &self.budget {
            BudgetSource::Fixed => "fixed budget".to_string(),
            BudgetSource::Calibrated(cal) => cal.summary(),
        };
        let threads = match self.ws.threads() {
            1 => String::new(),
            n => format!(", {n} planner threads"),
        };
        format!(
            "{} (H {} {}, kernel {}{threads}; {how})",
            c.profile,
            c.horizon,
            c.budget(),
            self.model.kernel().name()
        )
    }

    /// The observation of the robot standing still in its nominal pose with a trot and a
    /// 0.5 m/s command: what calibration and warm-up plan from.
    fn standing_observation(&self) -> [f32; OBS_DIM] {
        let mut o = [0.0; OBS_DIM];
        let mut q = [0.0; NUM_JOINTS];
        q.copy_from_slice(&self.q_nominal);
        obs::build(
            &mut o,
            &ObsInputs {
                q: &q,
                dq: &[0.0; NUM_JOINTS],
                imu_quat: [1.0, 0.0, 0.0, 0.0],
                gyro: [0.0; 3],
                command: [0.5, 0.0, 0.0],
                gait: self.default_gait,
                gait_freq_hz: self.freq_hz,
                gait_duty: self.duty,
                clock_phase: 0.0,
                q_nominal: &self.q_nominal,
                action: &[0.0; ACTION_DIM],
                last_action: &[0.0; ACTION_DIM],
            },
        );
        o
    }

    /// Times the budget ladder on the calling thread (see `gaitd_planner::calibrate`) with
    /// p99.9 within `share` of `period_ns`, and plans with the chosen budget from now on, its
    /// deadline checks seeded with the costs it measured. Start-up only.
    pub fn calibrate(&mut self, period_ns: u64, share: f32) -> Result<(), LearnedError> {
        let o = self.standing_observation();
        let spec = CalibrationSpec::for_period(period_ns, share);
        let pace = Pacing {
            now: gaitd_rt::monotonic_ns,
            sleep_until: gaitd_rt::sleep_until,
        };
        let cal = calibrate(&self.model, &o, &spec, pace)?;
        self.model = self.model.with_budget(cal.budget())?;
        self.ws = self.model.workspace();
        self.ws.seed_costs(cal.costs);
        self.budget = BudgetSource::Calibrated(Box::new(cal));
        Ok(())
    }

    /// For a fixed budget under the real-time clock: a few plans at start-up fault in every
    /// page and measure the pieces' costs, so the deadline checks of the first ticks do not
    /// start from a cold plan. The workspace is then fresh (same seed, empty history) with
    /// those costs.
    pub fn warm_up(&mut self, plans: usize) {
        let mut o = self.standing_observation();
        let mut gait = self.default_gait;
        for i in 0..plans {
            self.model.push_observation(&mut self.ws, &mut o);
            let out = self.model.plan(
                &mut self.ws,
                &PlanInput::untimed(&o, (i as f32 * 0.013).fract(), gait),
            );
            gait = out.gait;
        }
        let costs = self.ws.costs();
        self.ws = self.model.workspace();
        self.ws.seed_costs(costs);
    }

    pub fn gait(&self) -> [f32; GAIT_DIM] {
        self.gait
    }

    pub fn freq_hz(&self) -> f32 {
        self.freq_hz
    }

    /// The last observation `observe` built (raw, `gaitd_weights::obs` layout): what the
    /// planner and the policy saw this tick, so a test can compare it with a frame built from
    /// recorded data.
    pub fn frame(&self) -> &[f32; OBS_DIM] {
        &self.obs
    }

    /// The gait clock's global phase in [0, 1) (advanced by `observe` before it builds the frame).
    pub fn clock(&self) -> f32 {
        self.clock
    }

    /// Sets the gait clock's phase (wrapped to [0, 1)); the next `observe` advances it one tick
    /// first. For replay and tests only: in the loop the clock only runs.
    pub fn set_clock(&mut self, phase: f32) {
        self.clock = obs::wrap01(phase);
    }

    /// Builds this tick's observation and appends it to the history. The operator may fix
    /// the gait (always obeyed in `policy` mode, the plan's starting gait in `mppi`).
    pub fn observe(&mut self, state: &LowState, op: &OperatorCmd) {
        if op.fixed_gait == 1 {
            self.gait = op.gait;
            if op.gait_freq_hz > 0.0 {
                self.freq_hz = op.gait_freq_hz;
            }
        } else if self.mode == Mode::Policy {
            self.gait = self.default_gait;
        }
        self.clock = obs::wrap01(self.clock + self.freq_hz * self.dt);
        obs::build(
            &mut self.obs,
            &ObsInputs {
                q: &state.q,
                dq: &state.dq,
                imu_quat: state.imu_quat,
                gyro: state.imu_gyro,
                command: [op.vx, op.vy, op.yaw_rate],
                gait: self.gait,
                gait_freq_hz: self.freq_hz,
                gait_duty: self.duty,
                clock_phase: self.clock,
                q_nominal: &self.q_nominal,
                action: &self.action,
                last_action: &self.last_action,
            },
        );
        self.model.push_observation(&mut self.ws, &mut self.obs);
    }

    /// One plan (modes `mppi` and `shadow`). `deadline_ns` 0 means none. The plan's gait
    /// becomes the gait in force.
    pub fn plan(&mut self, deadline_ns: u64) -> PlanOutput {
        let out = self.model.plan(
            &mut self.ws,
            &PlanInput {
                obs: &self.obs,
                clock_phase: self.clock,
                gait_prev: self.gait,
                deadline_ns,
            },
        );
        self.gait = out.gait;
        self.proposed = out.action;
        out
    }

    /// The cloned policy's action (mode `policy`).
    pub fn policy(&mut self) -> [f32; ACTION_DIM] {
        self.proposed = self.model.policy_action(&mut self.ws);
        self.proposed
    }

    /// Writes the motor command of `action` (clipped; a non-finite value means nominal).
    pub fn command(&self, action: &[f32; ACTION_DIM], out: &mut LowCmd) {
        for (j, &a) in action.iter().enumerate() {
            out.q_des[j] = self.control.q_des(j, a);
        }
        out.mode = [motor_mode::SERVO; NUM_JOINTS];
        out.dq_des = [0.0; NUM_JOINTS];
        out.kp = [self.control.kp; NUM_JOINTS];
        out.kd = [self.control.kd; NUM_JOINTS];
        out.tau_ff = [0.0; NUM_JOINTS];
    }

    /// Records what was actually sent, in the action space (the next observation's action
    /// slots). A damping or stand command is mapped back through the action space.
    pub fn sent(&mut self, cmd: &LowCmd) {
        self.last_action = self.action;
        for j in 0..NUM_JOINTS {
            self.action[j] = if cmd.mode[j] == motor_mode::SERVO {
                self.control.action(j, cmd.q_des[j])
            } else {
                0.0
            };
        }
    }

    /// Forget the history and the previous plan (after the robot stopped walking).
    pub fn reset(&mut self) {
        self.model.reset(&mut self.ws);
        self.action = [0.0; ACTION_DIM];
        self.last_action = [0.0; ACTION_DIM];
        self.gait = self.default_gait;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::{Message, Validate};

    fn learned(mode: Mode) -> Learned {
        let cfg = Config {
            mode,
            planner: gaitd_planner::PlannerSection {
                samples: Some(16),
                ..Default::default()
            },
            ..Config::default()
        };
        Learned::new(&cfg, &gaitd_weights::random(1, &[32, 16]).unwrap()).unwrap()
    }

    fn standing() -> LowState {
        let mut s = LowState::empty(1);
        s.q = [0.0, 0.9, -1.8, 0.0, 0.9, -1.8, 0.0, 0.9, -1.8, 0.0, 0.9, -1.8];
        s.imu_quat = [1.0, 0.0, 0.0, 0.0];
        s
    }

    #[test]
    fn actions_map_to_valid_commands_and_back() {
        let l = learned(Mode::Mppi);
        let mut cmd = LowCmd::empty(1);
        let mut a = [0.0; ACTION_DIM];
        a[1] = 1.0;
        a[2] = f32::NAN;
        a[4] = 1e9;
        l.command(&a, &mut cmd);
        cmd.validate().unwrap();
        assert!((cmd.q_des[1] - (0.8 + 0.25)).abs() < 1e-6);
        assert_eq!(cmd.q_des[2], -1.5, "a NaN action means the nominal pose");
        let mut l = l;
        l.sent(&cmd);
        assert!((l.action[1] - 1.0).abs() < 1e-5);
        assert_eq!(l.action[4], 10.0);
    }

    #[test]
    fn mppi_plans_and_adopts_the_gait_policy_keeps_the_fixed_one() {
        let mut l = learned(Mode::Mppi);
        let op = OperatorCmd::empty(1);
        let mut iterations = 0;
        for _ in 0..5 {
            l.observe(&standing(), &op);
            let out = l.plan(0);
            assert!(out.action.iter().all(|v| v.is_finite()));
            iterations = out.iterations;
        }
        assert!(iterations > 0);
        assert!(l.gait().iter().all(|g| (0.0..1.0).contains(g)));

        let mut p = learned(Mode::Policy);
        let mut op = OperatorCmd::empty(1);
        op.fixed_gait = 1;
        op.gait = [0.0, 0.0, 0.0];
        op.gait_freq_hz = 2.0;
        p.observe(&standing(), &op);
        let a = p.policy();
        assert!(a.iter().all(|v| v.is_finite()));
        assert_eq!(p.gait(), [0.0, 0.0, 0.0]);
        assert_eq!(p.freq_hz(), 2.0);
    }

    #[test]
    fn the_frame_is_the_observation_of_the_state_the_command_and_the_clock() {
        let mut l = learned(Mode::Policy);
        l.set_clock(1.25);
        assert_eq!(l.clock(), 0.25);
        let mut op = OperatorCmd::empty(1);
        op.vx = 0.4;
        let state = standing();
        l.observe(&state, &op);
        let phase = obs::wrap01(0.25 + 3.0 / 330.0);
        assert!((l.clock() - phase).abs() < 1e-6, "{}", l.clock());
        let mut want = [0.0; OBS_DIM];
        obs::build(
            &mut want,
            &ObsInputs {
                q: &state.q,
                dq: &state.dq,
                imu_quat: state.imu_quat,
                gyro: state.imu_gyro,
                command: [0.4, 0.0, 0.0],
                gait: [0.5, 0.0, 0.0],
                gait_freq_hz: 3.0,
                gait_duty: 0.5,
                clock_phase: l.clock(),
                q_nominal: &l.q_nominal,
                action: &[0.0; ACTION_DIM],
                last_action: &[0.0; ACTION_DIM],
            },
        );
        // The estimator completes the frame from the (fresh) history: with the estimator in
        // the rollouts the planner sums it by frame from its ring, equal within rounding.
        let est = l.model().estimator();
        let v = est.push(&mut est.state(), &mut want);
        assert!(v.iter().any(|&x| x != 0.0), "{v:?}");
        let got = l.frame();
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            let tol = if obs::slot::BASE_LIN_VEL.contains(&i) {
                1e-5 * (1.0 + w.abs())
            } else {
                0.0
            };
            assert!((g - w).abs() <= tol, "slot {i}: {g} vs {w}");
        }
    }

    #[test]
    fn weights_for_another_rate_are_refused() {
        let cfg = Config {
            rate_hz: 200.0,
            ..Config::default()
        };
        let e = Learned::new(&cfg, &gaitd_weights::random(1, &[8]).unwrap())
            .err()
            .unwrap();
        assert!(e.to_string().contains("rate_hz"), "{e}");
    }

    #[test]
    fn weights_for_another_gamma_are_refused_naming_both() {
        let mut d = gaitd_weights::random(1, &[8]).unwrap();
        d.manifest.reward.gamma = 0.9;
        let e = Learned::new(&Config::default(), &d).err().unwrap().to_string();
        assert!(
            e.contains("planner.gamma is 0.99") && e.contains("gamma 0.9 "),
            "{e}"
        );
    }
}
