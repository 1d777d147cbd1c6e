//! `gaitd-expert run`: the expert as a controller process against the simulator, in the
//! daemon's place and speaking its messages: LowState, SimTruth and OperatorCmd in, LowCmd and
//! Telemetry out.
//!
//! The expert is a training-time teacher: besides the robot's own LowState it reads the
//! simulator's truth (base position and world velocity), so it runs against `gaitd-sim` only.
//! A tick steps the expert only when it has a current valid LowState (lockstep: a new one; real
//! time: one received within the last period) and a SimTruth of the same session and time.
//! Otherwise it holds the last command for one tick, then damps; before the first complete
//! inputs it damps (waiting). Every received message is validated; a rejected one is counted,
//! never used.
//!
//! Damping is latched for the rest of the run (the expert has no stand-up behaviour) after an
//! operator DAMP or ESTOP, or once the inputs have been missing for [`LOST_S`] after the expert
//! started. A new simulator session (the simulator restarted) starts a fresh expert.
//!
//! Exit codes, as the daemon's: 0 clean stop (signal or `--duration`), 1 runtime failure,
//! 2 bad command line or config, 3 shared-memory set-up failure (a schema mismatch included).

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use gaitd_expert::{Command, Expert, ExpertConfig, Gait, Observation};
use gaitd_go1::damping;
use gaitd_host::{Clocking, Controller, Host, HostConfig, Inputs, RunLimits, StepReport};
use gaitd_ipc::Ipc;
use gaitd_rt::monotonic_ns;
use gaitd_schema::validate::{VX_MAX, VY_MAX, YAW_RATE_MAX};
use gaitd_schema::{
    controller_state, operator_mode, plan_fallback, LowCmd, LowState, OperatorCmd, RejectCounts, SimTruth,
    Telemetry,
};

/// Consecutive ticks without complete inputs after which the expert damps instead of holding.
const STALE_TICKS_TO_DAMP: u32 = 2;
/// Real time: a state taken from the queue this many periods ago is still current.
const STATE_MAX_AGE_PERIODS: u64 = 2;
/// Inputs missing this long after the expert started: damping, latched, s.
pub const LOST_S: f64 = 0.1;
/// Largest difference between a LowState's time and the SimTruth used with it, s (real time
/// publishes truth once per control tick and the state at 1 kHz; lockstep gives equal times).
const TRUTH_MAX_LAG_S: f64 = 0.02;
/// Real-time control rate bounds, Hz (the expert needs a period under 0.1 s).
const RATE_RANGE_HZ: (f64, f64) = (10.0, 10_000.0);

#[derive(clap::Args, Debug)]
#[command(
    after_help = "Exit codes: 0 clean stop (signal or --duration), 1 runtime failure, 2 bad command line or \
                  config, 3 shared-memory set-up failure (a schema mismatch with a peer included)."
)]
pub struct RunArgs {
    /// Tick once per received LowState (gaitd-sim --lockstep) instead of on the wall-clock timer.
    #[arg(long)]
    lockstep: bool,
    /// Control rate, Hz (absolute deadlines). In lockstep the period comes from the LowState
    /// clock; this rate is assumed until two states give it.
    #[arg(long, default_value_t = 330.0)]
    rate_hz: f64,
    /// iceoryx2 service-name prefix (default: $GAITD_SERVICE_PREFIX or "gaitd").
    #[arg(long)]
    prefix: Option<String>,
    /// Named gait (trot, pace, bound, pronk) used until an operator command fixes one [default: trot].
    #[arg(long, conflicts_with = "theta")]
    gait: Option<String>,
    /// Gait vector θ1,θ2,θ3 (Walk These Ways) instead of a named gait.
    #[arg(long, value_parser = parse_theta, allow_hyphen_values = true)]
    theta: Option<[f64; 3]>,
    /// Stepping frequency of --gait or --theta, Hz.
    #[arg(long, default_value_t = Gait::FREQ_HZ)]
    freq: f64,
    /// Forward speed, m/s, used until an operator command arrives.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    vx: f64,
    /// Lateral speed, m/s, used until an operator command arrives.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    vy: f64,
    /// Yaw rate, rad/s, used until an operator command arrives.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    yaw_rate: f64,
    /// Expert configuration (TOML); defaults apply to every missing field.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stop after this many seconds, 0 = until SIGINT/SIGTERM. Lockstep counts the simulated
    /// time answered; real time counts the wall clock.
    #[arg(long, default_value_t = 0.0)]
    duration: f64,
}

fn parse_theta(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("'{x}': {e}")))
        .collect::<Result<_, _>>()?;
    <[f64; 3]>::try_from(v.as_slice()).map_err(|_| format!("expected three values θ1,θ2,θ3, got {}", v.len()))
}

/// Everything the command line and the config file decide, checked before any IPC.
struct Settings {
    lockstep: bool,
    rate_hz: f64,
    duration_s: f64,
    expert: ExpertConfig,
    /// The command until an operator command arrives; its gait also serves when one does not
    /// fix the gait.
    default_cmd: Command,
}

impl Settings {
    fn from_args(a: &RunArgs) -> Result<Settings, String> {
        let mut gait = match (&a.gait, a.theta) {
            (_, Some(theta)) => Gait::new(theta, a.freq),
            (name, None) => {
                let name = name.as_deref().unwrap_or("trot");
                Gait::by_name(name).ok_or_else(|| {
                    let names: Vec<_> = Gait::named().iter().map(|(n, _)| *n).collect();
                    format!("unknown gait '{name}' (one of {})", names.join(", "))
                })?
            }
        };
        gait.freq_hz = a.freq;
        gait.validate()
            .map_err(|e| format!("--gait/--theta/--freq: {e}"))?;
        if !(a.rate_hz.is_finite() && (RATE_RANGE_HZ.0..=RATE_RANGE_HZ.1).contains(&a.rate_hz)) {
            return Err(format!(
                "--rate-hz must be within [{}, {}] Hz, got {}",
                RATE_RANGE_HZ.0, RATE_RANGE_HZ.1, a.rate_hz
            ));
        }
        if !(a.duration.is_finite() && a.duration >= 0.0) {
            return Err(format!(
                "--duration must be a number of seconds >= 0, got {}",
                a.duration
            ));
        }
        for (name, v, max) in [
            ("--vx", a.vx, VX_MAX),
            ("--vy", a.vy, VY_MAX),
            ("--yaw-rate", a.yaw_rate, YAW_RATE_MAX),
        ] {
            if !(v.is_finite() && v.abs() <= max as f64) {
                return Err(format!("{name} must be within ±{max}, got {v}"));
            }
        }
        let expert = match &a.config {
            Some(p) => ExpertConfig::from_file(p).map_err(|e| format!("config {e}"))?,
            None => ExpertConfig::default(),
        };
        Ok(Settings {
            lockstep: a.lockstep,
            rate_hz: a.rate_hz,
            duration_s: a.duration,
            expert,
            default_cmd: Command {
                vx: a.vx,
                vy: a.vy,
                yaw_rate: a.yaw_rate,
                gait,
            },
        })
    }

    fn period_s(&self) -> f64 {
        1.0 / self.rate_hz
    }

    /// The host around the expert: the daemon's damping, limits and bounds.
    fn host(&self) -> HostConfig {
        let period_ns = (1e9 / self.rate_hz).round() as u64;
        HostConfig {
            clocking: if self.lockstep {
                Clocking::Lockstep
            } else {
                Clocking::Realtime { period_ns }
            },
            period_ns,
            damping_kd: gaitd_host::DAMPING_KD,
            shutdown_damping_ticks: gaitd_host::SHUTDOWN_DAMPING_TICKS,
            session_stale_ns: gaitd_host::SESSION_TAKEOVER_NS,
            truth: true,
            alloc_count_after_ticks: self.rate_hz as u64,
            alloc_traces: 0,
            record: None,
        }
    }
}

/// Runs the expert process; returns the exit code.
pub fn run(args: &RunArgs) -> anyhow::Result<i32> {
    let settings = match Settings::from_args(args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("gaitd-expert run: {e}");
            return Ok(2);
        }
    };
    let shutdown = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, Arc::clone(&shutdown)) {
            eprintln!("gaitd-expert run: cannot install signal handler: {e}");
            return Ok(1);
        }
    }
    let prefix = args.prefix.clone().unwrap_or_else(gaitd_ipc::prefix_from_env);
    let ipc = match Ipc::new(&prefix, "gaitd-expert") {
        Ok(i) => i,
        Err(e) => {
            eprintln!("gaitd-expert run: {e}");
            return Ok(3);
        }
    };
    let host_cfg = settings.host();
    let mut host = match Host::new(host_cfg, &ipc, ExpertController::new(settings)) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("gaitd-expert run: {e}");
            return Ok(3);
        }
    };
    let st = &host.controller().settings;
    let c = st.default_cmd;
    eprintln!(
        "gaitd-expert run: prefix {prefix}, {}, gait {:?} at {} Hz, command vx {} vy {} yaw rate {} until an \
         operator command arrives",
        if st.lockstep {
            "lockstep".to_string()
        } else {
            format!("real time at {} Hz", st.rate_hz)
        },
        c.gait.theta,
        c.gait.freq_hz,
        c.vx,
        c.vy,
        c.yaw_rate
    );
    let limits = RunLimits {
        max_ticks: None,
        max_duration: (!st.lockstep && st.duration_s > 0.0)
            .then(|| std::time::Duration::from_secs_f64(st.duration_s)),
    };
    let result = host.run(&shutdown, limits);
    print!("{}", summary(&host));
    let _ = std::io::stdout().flush();
    match result {
        Ok(()) => Ok(0),
        Err(e) => {
            eprintln!("gaitd-expert run: loop failed: {e}");
            Ok(1)
        }
    }
}

#[derive(Default)]
struct Stats {
    expert_steps: u64,
    hold_ticks: u64,
    damping_ticks: u64,
    /// Damping before the expert started (no complete inputs yet).
    waiting_ticks: u64,
    /// Ticks (after the first state) without complete inputs.
    missing_input_ticks: u64,
    /// Of those, ticks without a current state (the others lacked a matching truth).
    missing_state_ticks: u64,
    /// Lockstep: states re-sent by the simulator (same time, new number), answered again.
    resent_states: u64,
    /// Of experts replaced after a simulator restart (the current one keeps its own).
    mpc_solves: u64,
    mpc_failures: u64,
    step_ns_sum: u64,
    step_ns_max: u64,
    /// Simulated time answered in this session, s.
    answered_s: f64,
}

/// The state of one simulator session.
#[derive(Default)]
struct Session {
    /// Tick time of the session's first state, and of the last two distinct states.
    first_time: Option<f64>,
    last_time: Option<f64>,
    measured_dt: Option<f64>,
    /// Tick time of the last state answered.
    answered_time: Option<f64>,
}

/// The expert as a controller of the host: its decision per tick, nothing of the ports.
struct ExpertController {
    settings: Settings,
    expert: Option<Expert>,
    expert_dt: Option<f64>,
    session: Session,
    /// Consecutive ticks without complete inputs.
    missing: u32,
    /// Why the expert damps for good, if it does.
    latched: Option<Latch>,
    stats: Stats,
    started: Instant,
}

/// Why the expert damps for the rest of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Latch {
    Estop,
    Damp,
    InputsLost,
    ExpertFailed,
}

impl Latch {
    fn why(self) -> &'static str {
        match self {
            Latch::Estop => "operator ESTOP",
            Latch::Damp => "operator DAMP",
            Latch::InputsLost => "inputs lost",
            Latch::ExpertFailed => "the expert could not start",
        }
    }
}

/// What one tick sends.
enum Action {
    /// Step the expert with the state and its truth.
    Step,
    Hold,
    Damp,
}

/// What the tick knows of its inputs' completeness.
struct Completeness {
    have_state: bool,
    /// Lockstep: the simulator re-sent a state it already had an answer for.
    resent: bool,
    current: bool,
    truth: Option<SimTruth>,
}

impl ExpertController {
    fn new(settings: Settings) -> Self {
        ExpertController {
            settings,
            expert: None,
            expert_dt: None,
            session: Session::default(),
            missing: 0,
            latched: None,
            stats: Stats::default(),
            started: Instant::now(),
        }
    }

    /// The simulator restarted: a new robot, a new expert (the ESTOP latch stays).
    fn new_session(&mut self) {
        if let Some(e) = self.expert.take() {
            self.stats.mpc_solves += e.mpc_solves;
            self.stats.mpc_failures += e.mpc_failures;
        }
        self.expert_dt = None;
        self.session = Session::default();
        self.stats.answered_s = 0.0;
        self.missing = 0;
        if self.latched != Some(Latch::Estop) {
            self.latched = None;
        }
    }

    /// Tracks the session's clock from a new state.
    fn note_state(&mut self, t: f64) {
        let s = &mut self.session;
        s.first_time.get_or_insert(t);
        if let Some(last) = s.last_time {
            let dt = t - last;
            if dt > 0.0 && dt < 0.1 {
                s.measured_dt = Some(dt);
            }
        }
        s.last_time = Some(t);
    }

    fn note_operator(&mut self, op: Option<&OperatorCmd>) {
        match op.map(|o| o.mode) {
            Some(operator_mode::ESTOP) => self.latched = Some(Latch::Estop),
            Some(operator_mode::DAMP) if self.latched.is_none() => self.latched = Some(Latch::Damp),
            _ => {}
        }
    }

    /// The truth that goes with the state: same session, same time.
    fn matching_truth(state: &LowState, truth: Option<&SimTruth>) -> Option<SimTruth> {
        let t = *truth?;
        let same_session = t.header.session == state.header.session;
        let lag = state.tick_time_s - t.sim_time_s;
        (same_session && lag.abs() <= TRUTH_MAX_LAG_S).then_some(t)
    }

    /// The operator's request, or the command line's until there is one.
    fn command(&self, op: Option<&OperatorCmd>) -> Command {
        let default = self.settings.default_cmd;
        let Some(o) = op else {
            return default;
        };
        let mut gait = default.gait;
        if o.fixed_gait == 1 {
            let g = Gait::new(o.gait.map(f64::from), o.gait_freq_hz as f64);
            if g.validate().is_ok() {
                gait = g;
            }
        }
        if o.mode == operator_mode::WALK {
            Command {
                vx: o.vx as f64,
                vy: o.vy as f64,
                yaw_rate: o.yaw_rate as f64,
                gait,
            }
        } else {
            Command::stand(gait)
        }
    }

    /// The expert of this simulator session, started at its first complete inputs with the
    /// session's control period. None (and damping latched) if it cannot start.
    fn expert_for_this_session(&mut self, state_time_s: f64) -> Option<&mut Expert> {
        if self.expert.is_none() {
            let dt = if self.settings.lockstep {
                self.session.measured_dt.unwrap_or(self.settings.period_s())
            } else {
                self.settings.period_s()
            };
            match Expert::new(self.settings.expert.clone(), dt, self.settings.default_cmd.gait) {
                Ok(e) => {
                    eprintln!(
                        "gaitd-expert run: expert started at state time {state_time_s:.4} s, dt {dt:.6} s"
                    );
                    self.expert = Some(e);
                    self.expert_dt = Some(dt);
                }
                Err(e) => {
                    eprintln!("gaitd-expert run: cannot start the expert (dt {dt} s): {e}");
                    self.latched = Some(Latch::ExpertFailed);
                }
            }
        }
        self.expert.as_mut()
    }

    /// Steps the expert into `cmd`; returns the gait it executes and whether its MPC failed
    /// this tick, or None if there is no expert.
    fn step_expert(
        &mut self,
        state: &LowState,
        truth: &SimTruth,
        op: Option<&OperatorCmd>,
        cmd: &mut LowCmd,
    ) -> Option<(Gait, bool)> {
        let obs = Observation::from_messages(state, truth);
        let c = self.command(op);
        let t0 = monotonic_ns();
        let expert = self.expert_for_this_session(state.tick_time_s)?;
        let failures = expert.mpc_failures;
        let out = expert.step(&obs, &c);
        let failed = expert.mpc_failures > failures;
        let ns = monotonic_ns().saturating_sub(t0);
        self.stats.step_ns_sum += ns;
        self.stats.step_ns_max = self.stats.step_ns_max.max(ns);
        self.stats.expert_steps += 1;
        cmd.mode = out.cmd.mode;
        cmd.q_des = out.cmd.q_des;
        cmd.dq_des = out.cmd.dq_des;
        cmd.kp = out.cmd.kp;
        cmd.kd = out.cmd.kd;
        cmd.tau_ff = out.cmd.tau_ff;
        Some((out.gait, failed))
    }

    /// Whether this tick has a current state and its truth, and the missing-input count.
    fn completeness(&mut self, i: &Inputs) -> Completeness {
        let have_state = i.state.is_some();
        let truth = i.state.and_then(|s| Self::matching_truth(s, i.truth));
        let resent = i.fresh
            && self.settings.lockstep
            && i.state
                .is_some_and(|s| self.session.answered_time.is_some_and(|t| t == s.tick_time_s));
        // Lockstep answers each new state; real time uses the newest state while it was taken
        // within the last STATE_MAX_AGE_PERIODS ticks (the robot publishes faster than the expert
        // ticks, but both processes' wake-ups jitter).
        let current = if self.settings.lockstep {
            i.fresh
        } else {
            have_state && i.state_age_ns <= STATE_MAX_AGE_PERIODS * i.period_ns
        };
        let complete = have_state && current && truth.is_some();
        if have_state && !complete && !resent {
            self.missing = self.missing.saturating_add(1);
            self.stats.missing_input_ticks += 1;
            if !current {
                self.stats.missing_state_ticks += 1;
            }
        } else if complete {
            self.missing = 0;
        }
        if self.expert.is_some() && self.latched.is_none() {
            let dt = self.expert_dt.unwrap_or(self.settings.period_s());
            if self.missing as f64 * dt >= LOST_S {
                self.latched = Some(Latch::InputsLost);
            }
        }
        Completeness {
            have_state,
            resent,
            current,
            truth: if complete { truth } else { None },
        }
    }

    fn action(&self, c: &Completeness) -> Action {
        if self.latched.is_some() || !c.have_state {
            Action::Damp
        } else if c.resent {
            Action::Hold
        } else if c.truth.is_some() && c.current {
            Action::Step
        } else if self.missing < STALE_TICKS_TO_DAMP && self.expert.is_some() {
            Action::Hold
        } else {
            Action::Damp
        }
    }

    /// Carries out the tick's action; the gait executed and whether the MPC failed.
    fn act(
        &mut self,
        action: Action,
        i: &Inputs,
        c: &Completeness,
        cmd: &mut LowCmd,
    ) -> (Option<Gait>, bool) {
        let kd = gaitd_host::DAMPING_KD;
        match (action, i.state, c.truth) {
            (Action::Step, Some(state), Some(truth)) => {
                match self.step_expert(state, &truth, i.operator, cmd) {
                    Some((g, failed)) => return (Some(g), failed),
                    None => {
                        self.stats.damping_ticks += 1;
                        damping(cmd, kd);
                    }
                }
            }
            // The last command again (the simulator holds it too).
            (Action::Hold, ..) => {
                self.stats.hold_ticks += 1;
                if c.resent {
                    self.stats.resent_states += 1;
                }
            }
            _ => {
                if self.expert.is_none() && self.latched.is_none() {
                    self.stats.waiting_ticks += 1;
                } else {
                    self.stats.damping_ticks += 1;
                }
                damping(cmd, kd);
            }
        }
        (None, false)
    }

    fn fill_telemetry(
        &self,
        t: &mut Telemetry,
        op: Option<&OperatorCmd>,
        gait: Option<Gait>,
        mpc_failed: bool,
    ) {
        let walking = op.is_none_or(|o| o.mode == operator_mode::WALK);
        t.controller_state = match (self.latched, self.expert.is_some()) {
            (Some(Latch::Estop), _) => controller_state::ESTOP,
            (Some(_), _) => controller_state::DAMPING,
            (None, false) => controller_state::WAITING,
            (None, true) if walking => controller_state::WALKING,
            (None, true) => controller_state::STANDING,
        };
        if let Some(g) = gait {
            t.gait = g.theta.map(|x| x as f32);
            t.gait_freq_hz = g.freq_hz as f32;
        }
        t.plan_fallback = if mpc_failed {
            plan_fallback::SOLVER_FAILED
        } else {
            plan_fallback::NONE
        };
    }
}

impl Controller for ExpertController {
    fn step(&mut self, i: &Inputs, cmd: &mut LowCmd, t: &mut Telemetry) -> StepReport {
        if i.new_session {
            self.new_session();
        }
        if let (true, Some(s)) = (i.fresh, i.state) {
            self.note_state(s.tick_time_s);
        }
        self.note_operator(i.operator);
        let c = self.completeness(i);
        let action = self.action(&c);
        let (gait, mpc_failed) = self.act(action, i, &c, cmd);
        if let (true, Some(s)) = (i.fresh, i.state) {
            let ses = &mut self.session;
            ses.answered_time = Some(s.tick_time_s);
            let dt = self.expert_dt.unwrap_or(self.settings.period_s());
            self.stats.answered_s = s.tick_time_s - ses.first_time.unwrap_or(0.0) + dt;
        }
        self.fill_telemetry(t, i.operator, gait, mpc_failed);
        StepReport {
            plan_ns: None,
            fallback: mpc_failed,
        }
    }

    /// Lockstep: the simulated time answered reached `--duration`.
    fn finished(&self) -> bool {
        let d = self.settings.duration_s;
        let dt = self.expert_dt.unwrap_or(self.settings.period_s());
        self.settings.lockstep && d > 0.0 && self.stats.answered_s >= d - 0.5 * dt
    }
}

fn summary(host: &Host<ExpertController>) -> String {
    let x = host.controller();
    let st = &x.stats;
    let hs = host.stats();
    let rx = host.received();
    let (solves, failures) = x
        .expert
        .as_ref()
        .map_or((0, 0), |e| (e.mpc_solves, e.mpc_failures));
    let mut s = String::new();
    let _ = writeln!(s, "gaitd-expert run summary");
    let _ = writeln!(
        s,
        "  ticks {}  expert steps {}  hold {}  damping {} (+{} waiting)  over {:.2} s wall, {:.2} s \
         simulated answered",
        hs.ticks,
        st.expert_steps,
        st.hold_ticks,
        st.damping_ticks,
        st.waiting_ticks,
        x.started.elapsed().as_secs_f64(),
        st.answered_s
    );
    let _ = writeln!(
        s,
        "  mpc solves {}  mpc failures {}  expert dt {}  step mean {:.0} µs max {:.0} µs",
        st.mpc_solves + solves,
        st.mpc_failures + failures,
        x.expert_dt.map_or("-".to_string(), |d| format!("{d:.6} s")),
        st.step_ns_sum as f64 * 1e-3 / st.expert_steps.max(1) as f64,
        st.step_ns_max as f64 * 1e-3
    );
    let _ = writeln!(
        s,
        "  missing-input ticks {} (no current state {})  missed deadlines {}  peer restarts {}  re-sent \
         states {}",
        st.missing_input_ticks,
        st.missing_state_ticks,
        hs.missed_deadlines,
        hs.peer_restarts,
        st.resent_states
    );
    let _ = writeln!(
        s,
        "  rejected low_state: {}; sim_truth: {}; operator: {}",
        RejectCounts(&rx.state.rejects),
        RejectCounts(&rx.truth.rejects),
        RejectCounts(&rx.operator.rejects)
    );
    let _ = writeln!(s, "  damped for good: {}", x.latched.map_or("no", Latch::why));
    s
}
