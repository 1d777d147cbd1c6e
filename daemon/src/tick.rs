//! The daemon's controller: one tick of the safety state machine, then the stand command or
//! the learned controller's, and the controller's telemetry. Pure: it sees the host's
//! [`Inputs`] only, so a recorded run replays through it offline.

use gaitd_go1::enforce_limits;
use gaitd_host::{Controller, Inputs, StepReport};
use gaitd_planner::{Fallback, PlanOutput};
use gaitd_schema::{controller_state as cs, operator_mode, LowCmd, Message, OperatorCmd, Telemetry};

use crate::config::{Clocking, Config, Mode};
use crate::controller::{StandController, TickInput};
use crate::learned::{Learned, LearnedError};

/// Plans run at start-up for a fixed budget under the real-time clock, to measure what the
/// pieces of a plan cost before the first deadline check relies on it.
const WARM_UP_PLANS: usize = 30;

pub struct Gaitd {
    cfg: Config,
    stand: StandController,
    /// The policy or planner (every mode but `stand`).
    learned: Option<Learned>,
    /// The operator command in force before the first one arrives.
    no_operator: OperatorCmd,
    /// A walk request can be served: a learned controller in a walking mode (fixed at start-up).
    can_walk: bool,
}

impl Gaitd {
    /// `learned` is required by every mode but `stand` (see `Learned::new`).
    pub fn new(cfg: Config, learned: Option<Learned>) -> Gaitd {
        let mut no_operator = OperatorCmd::empty(0);
        no_operator.mode = operator_mode::STAND;
        let can_walk = learned.is_some() && matches!(cfg.mode, Mode::Mppi | Mode::Policy);
        Gaitd {
            stand: StandController::new(&cfg),
            cfg,
            learned,
            no_operator,
            can_walk,
        }
    }

    pub fn learned(&self) -> Option<&Learned> {
        self.learned.as_ref()
    }

    /// Sizes the planner's budget (calibration) or warms it up before the first tick; call it
    /// on the control thread after its real-time set-up. Returns the planner's description,
    /// or None without a planner; `telemetry` gets the budget.
    pub fn prepare_planner(&mut self, telemetry: &mut Telemetry) -> Result<Option<String>, LearnedError> {
        let Some(l) = self.learned.as_mut().filter(|l| l.plans()) else {
            return Ok(None);
        };
        let realtime = self.cfg.clocking == Clocking::Realtime;
        if self.cfg.planner.calibrates(realtime) {
            l.calibrate(self.cfg.period_ns(), self.cfg.planner.calibration_share())?;
        } else if realtime {
            l.warm_up(WARM_UP_PLANS);
        }
        telemetry.plan_budget = l.budget_array();
        Ok(Some(l.describe()))
    }

    /// The learned controller's part of a tick in a healthy state; the plan if one ran.
    fn drive(&mut self, i: &Inputs, op: &OperatorCmd, cmd: &mut LowCmd) -> Option<PlanOutput> {
        let (Some(l), Some(state)) = (self.learned.as_mut(), i.state) else {
            return None;
        };
        l.observe(state, op);
        let plan_deadline = if i.period_ns > 0 {
            i.deadline_ns + i.period_ns - self.cfg.plan_margin_us as u64 * 1000
        } else {
            0
        };
        let mut plan = None;
        match self.cfg.mode {
            Mode::Shadow => plan = Some(l.plan(plan_deadline)),
            Mode::Mppi | Mode::Policy if self.stand.walking() => {
                let a = if self.cfg.mode == Mode::Mppi {
                    let out = l.plan(plan_deadline);
                    plan = Some(out);
                    out.action
                } else {
                    l.policy()
                };
                l.command(&a, cmd);
                // The action the next observation records is the one the robot gets.
                enforce_limits(cmd, self.cfg.damping_kd);
            }
            _ => {}
        }
        l.sent(cmd);
        plan
    }

    fn report(&self, plan: Option<&PlanOutput>, t: &mut Telemetry) -> StepReport {
        t.controller_state = self.stand.state_code();
        t.plan_ns = 0;
        t.plan_slack_ns = 0;
        t.plan_iterations = 0;
        t.plan_fallback = 0;
        let Some(l) = &self.learned else {
            return StepReport::default();
        };
        t.gait = l.gait();
        t.gait_freq_hz = l.freq_hz();
        t.plan_action = l.proposed;
        let Some(r) = plan else {
            return StepReport::default();
        };
        let finite_or_0 = |x: f32| if x.is_finite() { x } else { 0.0 };
        t.plan_ns = r.timings.total_ns as i64;
        t.plan_slack_ns = r.slack_ns;
        t.plan_iterations = r.iterations;
        t.plan_fallback = r.fallback.code();
        t.plan_best_return = finite_or_0(r.best_return);
        t.plan_mean_return = finite_or_0(r.elite_return);
        StepReport {
            plan_ns: Some(r.timings.total_ns),
            fallback: r.fallback != Fallback::None,
        }
    }
}

impl Controller for Gaitd {
    fn step(&mut self, i: &Inputs, cmd: &mut LowCmd, t: &mut Telemetry) -> StepReport {
        let op = *i.operator.unwrap_or(&self.no_operator);
        let was_walking = self.stand.walking();
        let input = TickInput {
            state: i.state,
            stale_ticks: i.stale_ticks,
            operator_mode: op.mode,
            can_walk: self.can_walk,
        };
        self.stand.tick(&input, cmd);
        let healthy = i.state.is_some()
            && matches!(
                self.stand.state_code(),
                cs::STANDING | cs::STANDING_UP | cs::WALKING
            );
        let mut plan = None;
        if healthy {
            plan = self.drive(i, &op, cmd);
        } else if let Some(l) = self.learned.as_mut() {
            if was_walking || i.stale_ticks == self.cfg.stale_ticks_to_damp {
                l.reset();
            }
        }
        self.report(plan.as_ref(), t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_host::seal;
    use gaitd_schema::{motor_mode, LowState, Message, Validate, NUM_JOINTS};

    fn gaitd(mode: Mode) -> Gaitd {
        let cfg = Config {
            mode,
            clocking: Clocking::Lockstep,
            planner: gaitd_planner::PlannerSection {
                samples: Some(16),
                ..Default::default()
            },
            ..Config::default()
        };
        let learned = (mode != Mode::Stand)
            .then(|| Learned::new(&cfg, &gaitd_weights::random(1, &[32, 16]).unwrap()).unwrap());
        Gaitd::new(cfg, learned)
    }

    fn lying(seq: u64) -> LowState {
        let mut s = gaitd_go1::poses::state(1, gaitd_go1::poses::LYING_LEG);
        s.header.seq = seq;
        s
    }

    fn operator(mode: u32) -> OperatorCmd {
        let mut o = OperatorCmd::empty(2);
        o.mode = mode;
        o.vx = 0.5;
        o
    }

    fn inputs<'a>(state: Option<&'a LowState>, operator: Option<&'a OperatorCmd>, stale: u32) -> Inputs<'a> {
        Inputs {
            state,
            fresh: stale == 0,
            new_session: false,
            stale_ticks: stale,
            state_age_ns: 0,
            operator,
            truth: None,
            woke_ns: 0,
            deadline_ns: 0,
            period_ns: 0,
        }
    }

    /// One tick through the core and the host's seal: the command as it would go out.
    fn tick(g: &mut Gaitd, i: &Inputs, cmd: &mut LowCmd, t: &mut Telemetry) -> StepReport {
        let r = g.step(i, cmd, t);
        seal(cmd, i.state, g.cfg.damping_kd);
        r
    }

    #[test]
    fn without_state_it_waits_damped_and_every_command_is_valid() {
        let mut g = gaitd(Mode::Stand);
        let (mut cmd, mut t) = (LowCmd::empty(1), Telemetry::empty(1));
        let r = tick(&mut g, &inputs(None, None, 1), &mut cmd, &mut t);
        assert_eq!(r, StepReport::default());
        assert_eq!(t.controller_state, cs::WAITING);
        assert_eq!(cmd.mode, [motor_mode::DAMPING; NUM_JOINTS]);
        assert_eq!(cmd.state_seq, 0);
        cmd.validate().unwrap();
    }

    #[test]
    fn a_walk_request_walks_once_standing_and_stops_into_a_rise() {
        let mut g = gaitd(Mode::Policy);
        let s = lying(3);
        let (stand, walk) = (operator(operator_mode::STAND), operator(operator_mode::WALK));
        let (mut cmd, mut t) = (LowCmd::empty(1), Telemetry::empty(1));
        // Asked to walk while lying: it rises first.
        tick(&mut g, &inputs(Some(&s), Some(&walk), 0), &mut cmd, &mut t);
        assert_eq!(t.controller_state, cs::STANDING_UP);
        let rise_ticks = (g.cfg.stand.rise_time_s * g.cfg.rate_hz as f32).ceil() as usize;
        for _ in 0..rise_ticks {
            tick(&mut g, &inputs(Some(&s), Some(&walk), 0), &mut cmd, &mut t);
            cmd.validate().unwrap();
        }
        assert_eq!(
            t.controller_state,
            cs::WALKING,
            "walking starts on the tick standing is reached"
        );
        // The policy's command under the weights' gains, not the stand controller's.
        assert!(cmd.kp.iter().all(|&k| k < g.cfg.stand.kp), "{:?}", cmd.kp);
        assert_eq!(cmd.state_seq, 3);
        tick(&mut g, &inputs(Some(&s), Some(&stand), 0), &mut cmd, &mut t);
        assert_eq!(
            t.controller_state,
            cs::STANDING_UP,
            "stopping rises again from the legs' pose"
        );
        assert!(cmd.kp[1] <= g.cfg.stand.kp_start, "{:?}", cmd.kp);
    }

    #[test]
    fn walking_then_lost_state_damps_and_resets_the_learned_history() {
        let mut g = gaitd(Mode::Mppi);
        let s = lying(1);
        let walk = operator(operator_mode::WALK);
        let (mut cmd, mut t) = (LowCmd::empty(1), Telemetry::empty(1));
        let mut planned = 0;
        let ticks = (g.cfg.stand.rise_time_s * g.cfg.rate_hz as f32).ceil() as usize + 50;
        for _ in 0..ticks {
            planned += tick(&mut g, &inputs(Some(&s), Some(&walk), 0), &mut cmd, &mut t)
                .plan_ns
                .is_some() as usize;
        }
        assert_eq!(t.controller_state, cs::WALKING);
        assert!(planned > 0 && t.plan_iterations > 0, "mppi plans while walking");
        let stale = g.cfg.stale_ticks_to_damp;
        let r = tick(&mut g, &inputs(Some(&s), Some(&walk), stale), &mut cmd, &mut t);
        assert_eq!(t.controller_state, cs::DAMPING);
        assert_eq!(r.plan_ns, None);
        assert_eq!(cmd.mode, [motor_mode::DAMPING; NUM_JOINTS]);
        assert_eq!(
            g.learned.as_ref().unwrap().gait(),
            g.cfg.gait.theta,
            "reset to the default gait"
        );
    }

    #[test]
    fn estop_latches_over_a_walk_request() {
        let mut g = gaitd(Mode::Policy);
        let s = lying(1);
        let (mut cmd, mut t) = (LowCmd::empty(1), Telemetry::empty(1));
        tick(
            &mut g,
            &inputs(Some(&s), Some(&operator(operator_mode::ESTOP)), 0),
            &mut cmd,
            &mut t,
        );
        let ticks = (g.cfg.stand.rise_time_s * g.cfg.rate_hz as f32).ceil() as usize + 50;
        for _ in 0..ticks {
            tick(
                &mut g,
                &inputs(Some(&s), Some(&operator(operator_mode::WALK)), 0),
                &mut cmd,
                &mut t,
            );
        }
        assert_eq!(t.controller_state, cs::ESTOP);
        assert_eq!(cmd.mode, [motor_mode::DAMPING; NUM_JOINTS]);
    }

    #[test]
    fn stand_mode_never_walks_and_a_non_finite_state_still_gives_a_valid_command() {
        let mut g = gaitd(Mode::Stand);
        let mut s = lying(1);
        let walk = operator(operator_mode::WALK);
        let (mut cmd, mut t) = (LowCmd::empty(1), Telemetry::empty(1));
        let ticks = (g.cfg.stand.rise_time_s * g.cfg.rate_hz as f32).ceil() as usize + 50;
        for _ in 0..ticks {
            tick(&mut g, &inputs(Some(&s), Some(&walk), 0), &mut cmd, &mut t);
        }
        assert_eq!(t.controller_state, cs::STANDING);
        // The host validates states, but the core must not trust that.
        s.q[4] = f32::NAN;
        s.imu_quat = [f32::INFINITY; 4];
        tick(&mut g, &inputs(Some(&s), Some(&walk), 0), &mut cmd, &mut t);
        cmd.validate().unwrap();
    }
}
