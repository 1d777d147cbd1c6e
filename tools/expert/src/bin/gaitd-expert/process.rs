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
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gaitd::controller::{damping, enforce_limits};
use gaitd::timer::{Schedule, TickTimes};
use gaitd_expert::{Command, Expert, ExpertConfig, Gait, Observation};
use gaitd_ipc::{monotonic_ns, Ipc, IpcError, Listener, Notifier, Publisher, Subscriber, Wake};
use gaitd_schema::validate::{accept, SeqEvent, VX_MAX, VY_MAX, YAW_RATE_MAX};
use gaitd_schema::{
    controller_state, operator_mode, LowCmd, LowState, Message, OperatorCmd, RejectCounts, SeqTracker,
    SimTruth, Telemetry, NUM_REJECT_REASONS,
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
    damping_kd: f32,
    shutdown_damping_ticks: u32,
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
        // The daemon's damping, so both controllers make the robot safe the same way.
        let daemon = gaitd::config::Config::default();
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
            damping_kd: daemon.damping_kd,
            shutdown_damping_ticks: daemon.shutdown_damping_ticks,
        })
    }

    fn period_s(&self) -> f64 {
        1.0 / self.rate_hz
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
    let mut control = match ExpertLoop::new(settings, &ipc) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("gaitd-expert run: {e}");
            return Ok(3);
        }
    };
    let c = control.settings.default_cmd;
    eprintln!(
        "gaitd-expert run: prefix {prefix}, {}, gait {:?} at {} Hz, command vx {} vy {} yaw rate {} until an \
         operator command arrives",
        if control.settings.lockstep {
            "lockstep".to_string()
        } else {
            format!("real time at {} Hz", control.settings.rate_hz)
        },
        c.gait.theta,
        c.gait.freq_hz,
        c.vx,
        c.vy,
        c.yaw_rate
    );
    let result = control.run(&shutdown);
    print!("{}", control.summary());
    let _ = std::io::stdout().flush();
    match result {
        Ok(()) => Ok(0),
        Err(e) => {
            eprintln!("gaitd-expert run: loop failed: {e}");
            Ok(1)
        }
    }
}

struct Ports {
    state_sub: Subscriber<LowState>,
    truth_sub: Subscriber<SimTruth>,
    operator_sub: Subscriber<OperatorCmd>,
    cmd_pub: Publisher<LowCmd>,
    telemetry_pub: Publisher<Telemetry>,
    cmd_ready: Notifier,
    state_ready: Listener,
}

#[derive(Default)]
struct Stats {
    ticks: u64,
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
    missed_deadlines: u64,
    peer_restarts: u64,
    rejects_state: [u32; NUM_REJECT_REASONS],
    rejects_truth: [u32; NUM_REJECT_REASONS],
    rejects_operator: [u32; NUM_REJECT_REASONS],
    /// Of experts replaced after a simulator restart (the current one keeps its own).
    mpc_solves: u64,
    mpc_failures: u64,
    step_ns_sum: u64,
    step_ns_max: u64,
    /// Simulated time answered in this session, s.
    answered_s: f64,
}

fn count(c: &mut [u32; NUM_REJECT_REASONS], r: gaitd_schema::RejectReason) {
    c[r as usize] = c[r as usize].saturating_add(1);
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

struct ExpertLoop {
    settings: Settings,
    ports: Ports,
    expert: Option<Expert>,
    expert_dt: Option<f64>,
    session: Session,
    state: LowState,
    state_seq: SeqTracker,
    fresh_state: bool,
    /// When the newest state arrived, monotonic ns.
    state_rx_ns: u64,
    truth: Option<SimTruth>,
    truth_seq: SeqTracker,
    operator: Option<OperatorCmd>,
    operator_seq: SeqTracker,
    /// Consecutive ticks without complete inputs.
    missing: u32,
    /// Why the expert damps for good, if it does.
    latched: Option<Latch>,
    cmd: LowCmd,
    telemetry: Telemetry,
    prev_wake_ns: u64,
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

impl ExpertLoop {
    fn new(settings: Settings, ipc: &Ipc) -> Result<ExpertLoop, IpcError> {
        let session = gaitd_ipc::new_session_id();
        let ports = Ports {
            state_sub: ipc.subscriber()?,
            truth_sub: ipc.subscriber()?,
            operator_sub: ipc.subscriber()?,
            cmd_pub: ipc.publisher(session)?,
            telemetry_pub: ipc.publisher(session)?,
            cmd_ready: ipc.notifier(Wake::Cmd)?,
            state_ready: ipc.listener(Wake::State)?,
        };
        let mut cmd = LowCmd::empty(session);
        damping(&mut cmd, settings.damping_kd);
        Ok(ExpertLoop {
            settings,
            ports,
            expert: None,
            expert_dt: None,
            session: Session::default(),
            state: LowState::empty(0),
            state_seq: SeqTracker::new(),
            fresh_state: false,
            state_rx_ns: 0,
            truth: None,
            truth_seq: SeqTracker::new(),
            operator: None,
            operator_seq: SeqTracker::new(),
            missing: 0,
            latched: None,
            cmd,
            telemetry: Telemetry::empty(session),
            prev_wake_ns: monotonic_ns(),
            stats: Stats::default(),
            started: Instant::now(),
        })
    }

    fn run(&mut self, shutdown: &AtomicBool) -> Result<(), IpcError> {
        gaitd_ipc::tighten_timer_slack();
        self.started = Instant::now();
        let start = monotonic_ns();
        self.prev_wake_ns = start;
        let duration = self.settings.duration_s;
        if self.settings.lockstep {
            while !shutdown.load(Ordering::Relaxed) && !self.lockstep_done() {
                // Events can be missed across a peer restart, so poll the state too.
                self.ports.state_ready.wait(Duration::from_millis(50))?;
                if self.receive_state() {
                    self.tick(monotonic_ns(), 0, 0)?;
                }
            }
            self.shutdown_damping(None)
        } else {
            let period_ns = (1e9 / self.settings.rate_hz).round() as u64;
            let end_ns = (duration > 0.0).then(|| start + (duration * 1e9) as u64);
            let mut schedule = Schedule::starting_at(start + period_ns, period_ns);
            while !shutdown.load(Ordering::Relaxed) && end_ns.is_none_or(|e| monotonic_ns() < e) {
                let wake = schedule.wait();
                self.stats.missed_deadlines += wake.skipped;
                self.receive_state();
                self.tick(wake.woke_ns, wake.deadline_ns, period_ns)?;
            }
            self.shutdown_damping(Some(&mut schedule))
        }
    }

    /// Lockstep: the simulated time answered reached `--duration`.
    fn lockstep_done(&self) -> bool {
        let d = self.settings.duration_s;
        let dt = self.expert_dt.unwrap_or(self.settings.period_s());
        d > 0.0 && self.stats.answered_s >= d - 0.5 * dt
    }

    /// Drains the state subscriber; true if a new valid state arrived.
    fn receive_state(&mut self) -> bool {
        let mut fresh = false;
        loop {
            match self.ports.state_sub.try_recv() {
                Ok(Some(msg)) => match accept(&msg, &mut self.state_seq) {
                    Ok(ev) => {
                        if ev == SeqEvent::NewSession {
                            self.new_session();
                        }
                        let t = msg.tick_time_s;
                        let s = &mut self.session;
                        s.first_time.get_or_insert(t);
                        if let Some(last) = s.last_time {
                            let dt = t - last;
                            if dt > 0.0 && dt < 0.1 {
                                s.measured_dt = Some(dt);
                            }
                        }
                        s.last_time = Some(t);
                        self.state = msg;
                        fresh = true;
                    }
                    Err(r) => count(&mut self.stats.rejects_state, r.reason()),
                },
                Ok(None) => break,
                // A broken connection is a missing state, handled as missing input.
                Err(_) => break,
            }
        }
        self.fresh_state = fresh;
        if fresh {
            self.state_rx_ns = monotonic_ns();
        }
        fresh
    }

    /// The simulator restarted: a new robot, a new expert (the ESTOP latch stays).
    fn new_session(&mut self) {
        self.stats.peer_restarts += 1;
        if let Some(e) = self.expert.take() {
            self.stats.mpc_solves += e.mpc_solves;
            self.stats.mpc_failures += e.mpc_failures;
        }
        self.expert_dt = None;
        self.session = Session::default();
        self.stats.answered_s = 0.0;
        self.truth = None;
        self.missing = 0;
        if self.latched != Some(Latch::Estop) {
            self.latched = None;
        }
    }

    fn receive_truth(&mut self) {
        while let Ok(Some(msg)) = self.ports.truth_sub.try_recv() {
            match accept(&msg, &mut self.truth_seq) {
                Ok(_) => self.truth = Some(msg),
                Err(r) => count(&mut self.stats.rejects_truth, r.reason()),
            }
        }
    }

    fn receive_operator(&mut self) {
        while let Ok(Some(msg)) = self.ports.operator_sub.try_recv() {
            match accept(&msg, &mut self.operator_seq) {
                Ok(_) => self.operator = Some(msg),
                Err(r) => count(&mut self.stats.rejects_operator, r.reason()),
            }
        }
        match self.operator.map(|o| o.mode) {
            Some(operator_mode::ESTOP) => self.latched = Some(Latch::Estop),
            Some(operator_mode::DAMP) if self.latched.is_none() => self.latched = Some(Latch::Damp),
            _ => {}
        }
    }

    /// The truth that goes with the current state: same session, same time.
    fn matching_truth(&self) -> Option<SimTruth> {
        let t = self.truth?;
        let same_session = t.header.session == self.state.header.session;
        let lag = self.state.tick_time_s - t.sim_time_s;
        (same_session && lag.abs() <= TRUTH_MAX_LAG_S).then_some(t)
    }

    /// The operator's request, or the command line's until there is one.
    fn command(&self) -> Command {
        let default = self.settings.default_cmd;
        let Some(o) = self.operator else {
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
    fn expert_for_this_session(&mut self) -> Option<&mut Expert> {
        if self.expert.is_none() {
            let dt = if self.settings.lockstep {
                self.session.measured_dt.unwrap_or(self.settings.period_s())
            } else {
                self.settings.period_s()
            };
            match Expert::new(self.settings.expert.clone(), dt, self.settings.default_cmd.gait) {
                Ok(e) => {
                    eprintln!(
                        "gaitd-expert run: expert started at state time {:.4} s, dt {dt:.6} s",
                        self.state.tick_time_s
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

    /// Steps the expert into `self.cmd`; returns the gait it executes and whether its MPC
    /// failed this tick, or None if there is no expert.
    fn step_expert(&mut self, truth: &SimTruth) -> Option<(Gait, bool)> {
        let obs = Observation::from_messages(&self.state, truth);
        let c = self.command();
        let t0 = monotonic_ns();
        let expert = self.expert_for_this_session()?;
        let failures = expert.mpc_failures;
        let out = expert.step(&obs, &c);
        let failed = expert.mpc_failures > failures;
        let ns = monotonic_ns().saturating_sub(t0);
        self.stats.step_ns_sum += ns;
        self.stats.step_ns_max = self.stats.step_ns_max.max(ns);
        self.stats.expert_steps += 1;
        self.cmd.mode = out.cmd.mode;
        self.cmd.q_des = out.cmd.q_des;
        self.cmd.dq_des = out.cmd.dq_des;
        self.cmd.kp = out.cmd.kp;
        self.cmd.kd = out.cmd.kd;
        self.cmd.tau_ff = out.cmd.tau_ff;
        Some((out.gait, failed))
    }

    /// One control tick after the state was read. `deadline_ns`/`period_ns` are 0 in lockstep.
    fn tick(&mut self, woke_ns: u64, deadline_ns: u64, period_ns: u64) -> Result<(), IpcError> {
        self.receive_truth();
        self.receive_operator();
        let have_state = self.state_seq.last().is_some();
        let truth = self.matching_truth();
        // Lockstep: the simulator re-sent a state it already had an answer for.
        let resent = self.fresh_state
            && self
                .session
                .answered_time
                .is_some_and(|t| t == self.state.tick_time_s)
            && self.settings.lockstep;
        // Lockstep answers each new state; real time uses the newest state while it was taken
        // within the last STATE_MAX_AGE_PERIODS ticks (the robot publishes faster than the expert
        // ticks, but both processes' wake-ups jitter).
        let current = if self.settings.lockstep {
            self.fresh_state
        } else {
            have_state && woke_ns.saturating_sub(self.state_rx_ns) <= STATE_MAX_AGE_PERIODS * period_ns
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
        let action = if self.latched.is_some() || !have_state {
            Action::Damp
        } else if resent {
            Action::Hold
        } else if complete {
            Action::Step
        } else if self.missing < STALE_TICKS_TO_DAMP && self.expert.is_some() {
            Action::Hold
        } else {
            Action::Damp
        };

        let mut mpc_failed = false;
        let mut gait = None;
        match action {
            Action::Step => match truth.and_then(|t| self.step_expert(&t)) {
                Some((g, failed)) => {
                    gait = Some(g);
                    mpc_failed = failed;
                }
                None => {
                    self.stats.damping_ticks += 1;
                    damping(&mut self.cmd, self.settings.damping_kd);
                }
            },
            // The last command again (the simulator holds it too).
            Action::Hold => {
                self.stats.hold_ticks += 1;
                if resent {
                    self.stats.resent_states += 1;
                }
            }
            Action::Damp => {
                if self.expert.is_none() && self.latched.is_none() {
                    self.stats.waiting_ticks += 1;
                } else {
                    self.stats.damping_ticks += 1;
                }
                damping(&mut self.cmd, self.settings.damping_kd);
            }
        }
        enforce_limits(&mut self.cmd, self.settings.damping_kd);
        self.cmd.state_seq = if have_state { self.state.header.seq } else { 0 };
        self.ports.cmd_pub.publish(&mut self.cmd)?;
        self.ports.cmd_ready.notify()?;
        let sent_ns = self.cmd.header.stamp_ns;
        if period_ns > 0 && sent_ns > deadline_ns + period_ns {
            self.stats.missed_deadlines += 1;
        }
        if have_state && self.fresh_state {
            let s = &mut self.session;
            s.answered_time = Some(self.state.tick_time_s);
            let dt = self.expert_dt.unwrap_or(self.settings.period_s());
            self.stats.answered_s = self.state.tick_time_s - s.first_time.unwrap_or(0.0) + dt;
        }
        self.fresh_state = false;
        self.publish_telemetry(woke_ns, deadline_ns, sent_ns, have_state, gait, mpc_failed);
        self.stats.ticks += 1;
        self.prev_wake_ns = woke_ns;
        Ok(())
    }

    fn publish_telemetry(
        &mut self,
        woke_ns: u64,
        deadline_ns: u64,
        sent_ns: u64,
        have_state: bool,
        gait: Option<Gait>,
        mpc_failed: bool,
    ) {
        let st = &self.stats;
        let t = &mut self.telemetry;
        t.tick = st.ticks;
        t.state_seq = self.cmd.state_seq;
        TickTimes {
            woke_ns,
            deadline_ns,
            prev_wake_ns: self.prev_wake_ns,
            sent_ns,
            state_stamp_ns: have_state.then_some(self.state.header.stamp_ns),
        }
        .fill(t);
        t.missed_deadlines = st.missed_deadlines;
        t.stale_state_ticks = st.missing_input_ticks;
        for (i, r) in t.rejects.iter_mut().enumerate() {
            *r = st.rejects_state[i]
                .saturating_add(st.rejects_truth[i])
                .saturating_add(st.rejects_operator[i]);
        }
        let walking = self.operator.is_none_or(|o| o.mode == operator_mode::WALK);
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
        t.plan_fallback = mpc_failed as u32;
        // Telemetry is best effort: a full or missing profiler never stops the loop.
        let _ = self.ports.telemetry_pub.publish(t);
    }

    /// Sends damping for a few ticks so the robot sits down softly, whatever happens next.
    fn shutdown_damping(&mut self, mut schedule: Option<&mut Schedule>) -> Result<(), IpcError> {
        let period = Duration::from_secs_f64(self.settings.period_s());
        for _ in 0..self.settings.shutdown_damping_ticks {
            match schedule.as_deref_mut() {
                Some(s) => {
                    s.wait();
                }
                None => std::thread::sleep(period),
            }
            damping(&mut self.cmd, self.settings.damping_kd);
            self.cmd.state_seq = self.state.header.seq;
            self.ports.cmd_pub.publish(&mut self.cmd)?;
            self.ports.cmd_ready.notify()?;
        }
        Ok(())
    }

    fn summary(&self) -> String {
        let st = &self.stats;
        let (solves, failures) = self
            .expert
            .as_ref()
            .map_or((0, 0), |e| (e.mpc_solves, e.mpc_failures));
        let mut s = String::new();
        let _ = writeln!(s, "gaitd-expert run summary");
        let _ = writeln!(
            s,
            "  ticks {}  expert steps {}  hold {}  damping {} (+{} waiting)  over {:.2} s wall, {:.2} s \
             simulated answered",
            st.ticks,
            st.expert_steps,
            st.hold_ticks,
            st.damping_ticks,
            st.waiting_ticks,
            self.started.elapsed().as_secs_f64(),
            st.answered_s
        );
        let _ = writeln!(
            s,
            "  mpc solves {}  mpc failures {}  expert dt {}  step mean {:.0} µs max {:.0} µs",
            st.mpc_solves + solves,
            st.mpc_failures + failures,
            self.expert_dt.map_or("-".to_string(), |d| format!("{d:.6} s")),
            st.step_ns_sum as f64 * 1e-3 / st.expert_steps.max(1) as f64,
            st.step_ns_max as f64 * 1e-3
        );
        let _ = writeln!(
            s,
            "  missing-input ticks {} (no current state {})  missed deadlines {}  peer restarts {}  re-sent \
             states {}",
            st.missing_input_ticks,
            st.missing_state_ticks,
            st.missed_deadlines,
            st.peer_restarts,
            st.resent_states
        );
        let _ = writeln!(
            s,
            "  rejected low_state: {}; sim_truth: {}; operator: {}",
            RejectCounts(&st.rejects_state),
            RejectCounts(&st.rejects_truth),
            RejectCounts(&st.rejects_operator)
        );
        let _ = writeln!(s, "  damped for good: {}", self.latched.map_or("no", Latch::why));
        s
    }
}
