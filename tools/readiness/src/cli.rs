//! Command line and check selection.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;

/// The checks, in report order (their numbers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Check {
    SchemaHandshake,
    SecondDaemonRefused,
    SustainedRate,
    ZeroAllocations,
    HostileMessages,
    Limits,
    StaleState,
    EstopLatency,
    DaemonRestart,
    SimRestart,
}

impl Check {
    pub const ALL: [Check; 10] = [
        Check::SchemaHandshake,
        Check::SecondDaemonRefused,
        Check::SustainedRate,
        Check::ZeroAllocations,
        Check::HostileMessages,
        Check::Limits,
        Check::StaleState,
        Check::EstopLatency,
        Check::DaemonRestart,
        Check::SimRestart,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Check::SchemaHandshake => "schema_handshake",
            Check::SecondDaemonRefused => "second_daemon_refused",
            Check::SustainedRate => "sustained_rate",
            Check::ZeroAllocations => "zero_allocations",
            Check::HostileMessages => "hostile_messages",
            Check::Limits => "limits",
            Check::StaleState => "stale_state",
            Check::EstopLatency => "estop_latency",
            Check::DaemonRestart => "daemon_restart",
            Check::SimRestart => "sim_restart",
        }
    }

    pub fn number(self) -> u32 {
        Check::ALL.iter().position(|c| *c == self).unwrap_or(0) as u32 + 1
    }

    pub fn index(self) -> usize {
        self.number() as usize - 1
    }

    pub fn from_name(name: &str) -> Option<Check> {
        Check::ALL.into_iter().find(|c| c.name() == name)
    }

    pub fn summary(self) -> &'static str {
        match self {
            Check::SchemaHandshake => {
                "services carry this build's schema; peers attached; a foreign schema is refused (exit 3)"
            }
            Check::SecondDaemonRefused => "a second gaitd on the prefix exits 4; the first keeps ticking",
            Check::SustainedRate => "N s of STAND then WALK at the nominal rate without a missed deadline",
            Check::ZeroAllocations => "no heap operation in the loop over the sustained window",
            Check::HostileMessages => {
                "bad states and operator commands rejected, each counted under its reason; flood"
            }
            Check::Limits => {
                "every observed command inside the Go1 limits, PD torque at the answered state included"
            }
            Check::StaleState => {
                "simulator stopped: all-damping command within 2 ticks; stands again on resume"
            }
            Check::EstopLatency => "ESTOP to all-damping command within 2 periods; latched",
            Check::DaemonRestart => "SIGTERM: exit 0 after damping; a new daemon stands and ticks",
            Check::SimRestart => "simulator killed: daemon alive, damping; a new simulator is stood up",
        }
    }
}

pub const EXIT_CODES: &str =
    "Exit codes: 0 every selected check passed, 1 at least one check failed, 2 bad usage, \
set-up failure (a binary missing, the daemon never standing, ...) or interrupted.\n\n\
Checks (in run order; `--list` describes them): schema_handshake, second_daemon_refused, \
sustained_rate, zero_allocations, hostile_messages, limits (judged over the whole run), \
stale_state, estop_latency, daemon_restart, sim_restart.";

#[derive(Parser, Debug, Clone)]
#[command(
    name = "gaitd-readiness",
    version,
    about = "Readiness suite: starts gaitd-sim and gaitd, runs the checks against them and writes \
             readiness.md and readiness.json",
    after_help = EXIT_CODES
)]
pub struct Cli {
    /// Where gaitd and gaitd-sim are (default: this executable's directory).
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// iceoryx2 service-name prefix (default: a new unique one per run).
    #[arg(long)]
    pub prefix: Option<String>,
    /// The daemon's mode.
    #[arg(long, default_value = "mppi", value_parser = ["stand", "policy", "mppi", "shadow"])]
    pub mode: String,
    /// Weights directory for policy, mppi and shadow (default: random weights of the paper's
    /// shapes, as `gaitd-weights random` writes them, into the report directory; see
    /// --weights-kp).
    #[arg(long, value_name = "DIR")]
    pub weights: Option<PathBuf>,
    /// Servo gain (N·m/rad) in the manifest of the random weights the suite writes (without
    /// --weights). Random weights ask for arbitrary actions; at gaitd-weights' default of 20
    /// they stay far inside the torque limits, at 150 they reach them, so the WALK provocation
    /// exercises the daemon's torque clamp.
    #[arg(long, value_name = "KP", default_value_t = 150.0)]
    pub weights_kp: f32,
    /// Hidden layer sizes of the random weights the suite writes (without --weights),
    /// comma-separated. The paper's by default; smaller ones check the suite and the
    /// processes on a machine too slow to plan with the paper's networks at the rate.
    #[arg(long, value_name = "SIZES", value_delimiter = ',', default_values_t = gaitd_weights::PAPER_HIDDEN)]
    pub weights_hidden: Vec<usize>,
    /// One extra argument for every gaitd the suite starts (repeat it: `--daemon-arg --config
    /// --daemon-arg FILE`).
    #[arg(long = "daemon-arg", value_name = "ARG", allow_hyphen_values = true)]
    pub daemon_args: Vec<String>,
    /// One extra argument for every gaitd-sim the suite starts (repeatable).
    #[arg(long = "sim-arg", value_name = "ARG", allow_hyphen_values = true)]
    pub sim_args: Vec<String>,
    /// Length of the sustained window, s: the first half STAND, the second WALK (modes policy
    /// and mppi; the WALK half is also the limits check's provocation).
    #[arg(long, default_value_t = 10.0)]
    pub sustain_secs: f64,
    /// The daemon's configured control rate, Hz (the rate checks compare against it).
    #[arg(long, default_value_t = 330.0)]
    pub rate_hz: f64,
    /// Missed deadlines tolerated in the sustained window and the flood (reported as the
    /// threshold; the default is the contract, 0).
    #[arg(long, default_value_t = 0)]
    pub allow_missed: u64,
    /// Do not count a missed deadline that coincides with a stall of the machine itself (a
    /// SCHED_FIFO 99 probe thread per CPU woke 0.3 ms or more late in the same span), nor a
    /// servo command whose state the observer skipped. Without it every miss counts; the
    /// report attributes them either way.
    #[arg(long)]
    pub excuse_stalls: bool,
    /// Pin each gaitd to these CPUs (comma-separated list, like `taskset -c`).
    #[arg(long, value_name = "CPUS")]
    pub daemon_cpu: Option<String>,
    /// Pin each gaitd-sim to these CPUs.
    #[arg(long, value_name = "CPUS")]
    pub sim_cpu: Option<String>,
    /// Start each gaitd under SCHED_FIFO at this priority (3..=98), each gaitd-sim one below
    /// it and the suite's observer thread two below (like `chrt -f`). The daemon's and the
    /// simulator's own real-time set-up (config `realtime`, `--rt-priority`) override it for
    /// the control and the stepping thread.
    #[arg(long, value_name = "PRIO")]
    pub rt_priority: Option<i32>,
    /// Report directory (readiness.md, readiness.json, logs/ of every process started).
    #[arg(long, value_name = "DIR", default_value = "readiness-report")]
    pub out: PathBuf,
    /// Run only these checks (comma-separated names; repeatable).
    #[arg(long, value_delimiter = ',', value_name = "CHECKS")]
    pub only: Vec<String>,
    /// Skip these checks (comma-separated names; repeatable).
    #[arg(long, value_delimiter = ',', value_name = "CHECKS")]
    pub skip: Vec<String>,
    /// List the checks and exit.
    #[arg(long)]
    pub list: bool,
}

/// Which checks run: `--only` (all if empty) minus `--skip`; unknown names are errors.
pub fn selection(only: &[String], skip: &[String]) -> Result<[bool; 10]> {
    let parse = |names: &[String]| -> Result<Vec<Check>> {
        names
            .iter()
            .map(|n| n.trim())
            .filter(|n| !n.is_empty())
            .map(|n| {
                Check::from_name(n).with_context(|| {
                    let all: Vec<&str> = Check::ALL.iter().map(|c| c.name()).collect();
                    format!("unknown check '{n}' (checks: {})", all.join(", "))
                })
            })
            .collect()
    };
    let only = parse(only)?;
    let skip = parse(skip)?;
    let mut sel = [false; 10];
    for c in Check::ALL {
        sel[c.index()] = (only.is_empty() || only.contains(&c)) && !skip.contains(&c);
    }
    if !sel.iter().any(|s| *s) {
        bail!("--only/--skip leave no check to run");
    }
    Ok(sel)
}

/// A CPU list like "1" or "0,2-3".
pub fn parse_cpus(s: &str) -> Result<Vec<usize>> {
    let mut cpus = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || format!("bad CPU list '{s}' (expected e.g. 1 or 0,2-3)");
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (a.parse().with_context(bad)?, b.parse().with_context(bad)?);
                if a > b {
                    bail!(bad());
                }
                cpus.extend(a..=b);
            }
            None => cpus.push(part.parse().with_context(bad)?),
        }
    }
    if cpus.is_empty() || cpus.iter().any(|c| *c >= libc::CPU_SETSIZE as usize) {
        bail!("bad CPU list '{s}'");
    }
    Ok(cpus)
}

/// Checks the numbers clap cannot.
pub fn validate(cli: &Cli) -> Result<()> {
    if !(cli.sustain_secs.is_finite() && (1.0..=3600.0).contains(&cli.sustain_secs)) {
        bail!("--sustain-secs must be in 1..=3600, got {}", cli.sustain_secs);
    }
    if !(cli.rate_hz.is_finite() && (10.0..=2000.0).contains(&cli.rate_hz)) {
        bail!("--rate-hz must be in 10..=2000, got {}", cli.rate_hz);
    }
    if !(cli.weights_kp.is_finite() && cli.weights_kp > 0.0 && cli.weights_kp <= gaitd_go1::KP_MAX) {
        bail!(
            "--weights-kp must be in (0, {}], got {}",
            gaitd_go1::KP_MAX,
            cli.weights_kp
        );
    }
    if cli.weights_hidden.is_empty() || cli.weights_hidden.iter().any(|&h| !(1..=4096).contains(&h)) {
        bail!(
            "--weights-hidden must be one or more sizes in 1..=4096, got {:?}",
            cli.weights_hidden
        );
    }
    if let Some(p) = cli.rt_priority {
        if !(3..=98).contains(&p) {
            bail!("--rt-priority must be in 3..=98 (simulator and observer run below it), got {p}");
        }
    }
    if let Some(p) = &cli.prefix {
        if p.is_empty() || p.contains(char::is_whitespace) {
            bail!("--prefix must be a non-empty name without spaces");
        }
    }
    for c in [&cli.daemon_cpu, &cli.sim_cpu].into_iter().flatten() {
        parse_cpus(c)?;
    }
    selection(&cli.only, &cli.skip)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Cli {
        let mut v = vec!["gaitd-readiness"];
        v.extend_from_slice(args);
        Cli::try_parse_from(v).unwrap()
    }

    #[test]
    fn defaults() {
        let c = parse(&[]);
        assert_eq!(c.mode, "mppi");
        assert_eq!(c.sustain_secs, 10.0);
        assert_eq!(c.rate_hz, 330.0);
        assert_eq!(c.allow_missed, 0);
        assert_eq!(c.weights_hidden, [256, 128]);
        assert!(!c.excuse_stalls);
        assert!(c.daemon_args.is_empty() && c.weights.is_none() && c.prefix.is_none());
        validate(&c).unwrap();
        assert_eq!(selection(&c.only, &c.skip).unwrap(), [true; 10]);
    }

    #[test]
    fn passthrough_arguments_may_look_like_options() {
        let c = parse(&[
            "--daemon-arg",
            "--config",
            "--daemon-arg",
            "cfg.toml",
            "--sim-arg=--state-rate-hz",
            "--sim-arg",
            "500",
        ]);
        assert_eq!(c.daemon_args, ["--config", "cfg.toml"]);
        assert_eq!(c.sim_args, ["--state-rate-hz", "500"]);
    }

    #[test]
    fn only_and_skip_select_checks_by_name() {
        let c = parse(&["--only", "stale_state,estop_latency", "--only", "limits"]);
        let sel = selection(&c.only, &c.skip).unwrap();
        let on: Vec<&str> = Check::ALL
            .iter()
            .filter(|k| sel[k.index()])
            .map(|k| k.name())
            .collect();
        assert_eq!(on, ["limits", "stale_state", "estop_latency"]);
        let sel = selection(&[], &["sim_restart".into()]).unwrap();
        assert!(!sel[Check::SimRestart.index()] && sel[Check::SchemaHandshake.index()]);
        let e = selection(&["stale".into()], &[]).unwrap_err().to_string();
        assert!(
            e.contains("unknown check 'stale'") && e.contains("stale_state"),
            "{e}"
        );
        assert!(selection(&["limits".into()], &["limits".into()]).is_err());
    }

    #[test]
    fn bad_numbers_and_modes_are_usage_errors() {
        assert!(validate(&parse(&["--sustain-secs", "0"])).is_err());
        assert!(validate(&parse(&["--sustain-secs", "nan"])).is_err());
        assert!(validate(&parse(&["--rt-priority", "99"])).is_err());
        assert!(validate(&parse(&["--weights-kp", "0"])).is_err());
        assert!(validate(&parse(&["--weights-kp", "600"])).is_err());
        assert!(validate(&parse(&["--weights-hidden", "64,0"])).is_err());
        assert!(validate(&parse(&["--weights-hidden", "5000"])).is_err());
        assert!(Cli::try_parse_from(["gaitd-readiness", "--weights-hidden", "64,x"]).is_err());
        assert_eq!(parse(&["--weights-hidden", "64,32"]).weights_hidden, [64, 32]);
        validate(&parse(&["--weights-hidden", "64,32"])).unwrap();
        assert!(validate(&parse(&["--daemon-cpu", "x"])).is_err());
        assert!(Cli::try_parse_from(["gaitd-readiness", "--mode", "walk"]).is_err());
        assert!(Cli::try_parse_from(["gaitd-readiness", "--bogus"]).is_err());
    }

    #[test]
    fn cpu_lists() {
        assert_eq!(parse_cpus("1").unwrap(), [1]);
        assert_eq!(parse_cpus("0,2-3").unwrap(), [0, 2, 3]);
        assert!(parse_cpus("3-1").is_err());
        assert!(parse_cpus("").is_err());
    }

    #[test]
    fn checks_are_numbered_in_order() {
        for (i, c) in Check::ALL.iter().enumerate() {
            assert_eq!(c.number() as usize, i + 1);
            assert_eq!(Check::from_name(c.name()), Some(*c));
            assert!(!c.summary().is_empty());
        }
    }
}
