//! Real-time set-up of the control thread: lock memory, SCHED_FIFO at a priority, pin to a
//! CPU. Each step is tried and reported; a step the system does not permit is a warning
//! that names the fix, unless the config says real time is required.

use serde::Deserialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scheduler {
    /// The normal time-sharing scheduler (no real-time policy).
    Other,
    Fifo,
    Rr,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// mlockall(MCL_CURRENT | MCL_FUTURE) before the loop starts: no page faults on the robot.
    pub lock_memory: bool,
    pub scheduler: Scheduler,
    /// Real-time priority, 1..=99 (fifo and rr).
    pub priority: i32,
    /// Pin the control thread to this CPU (none: leave the affinity alone).
    pub cpu: Option<usize>,
    /// Fail at start-up (exit 5) instead of warning when a step is not permitted.
    pub required: bool,
}

impl Default for RealtimeConfig {
    fn default() -> Self {
        RealtimeConfig {
            lock_memory: true,
            scheduler: Scheduler::Fifo,
            priority: 80,
            cpu: None,
            required: false,
        }
    }
}

impl RealtimeConfig {
    /// The configuration that changes nothing (tests, tools).
    pub fn off() -> Self {
        RealtimeConfig {
            lock_memory: false,
            scheduler: Scheduler::Other,
            priority: 0,
            cpu: None,
            required: false,
        }
    }

    /// Checks the values (field name, value, why) without touching the system.
    pub fn validate(&self) -> Result<(), (&'static str, String, &'static str)> {
        if self.scheduler != Scheduler::Other && !(1..=99).contains(&self.priority) {
            return Err((
                "realtime.priority",
                self.priority.to_string(),
                "must be in 1..=99 for fifo and rr",
            ));
        }
        if let Some(cpu) = self.cpu {
            if cpu >= libc::CPU_SETSIZE as usize {
                return Err(("realtime.cpu", cpu.to_string(), "is beyond the CPU set size"));
            }
        }
        Ok(())
    }
}

/// One set-up step and what came of it.
#[derive(Debug, Clone)]
pub struct Step {
    pub what: &'static str,
    /// Ok(what was done) or Err(why not, and the fix).
    pub outcome: Result<String, String>,
}

#[derive(Debug, Clone, Default)]
pub struct RealtimeReport {
    pub steps: Vec<Step>,
}

impl RealtimeReport {
    pub fn all_ok(&self) -> bool {
        self.steps.iter().all(|s| s.outcome.is_ok())
    }

    pub fn failures(&self) -> impl Iterator<Item = &Step> {
        self.steps.iter().filter(|s| s.outcome.is_err())
    }

    /// Logs each step: info when done, a warning with the fix when not.
    pub fn log(&self) {
        for s in &self.steps {
            match &s.outcome {
                Ok(done) => tracing::info!("real-time set-up: {}: {done}", s.what),
                Err(why) => tracing::warn!("real-time set-up: {} not applied: {why}", s.what),
            }
        }
    }

    /// One line for a status message: "mlock, fifo 80, cpu 1" or what is missing.
    pub fn summary(&self) -> String {
        let parts: Vec<String> = self
            .steps
            .iter()
            .map(|s| match &s.outcome {
                Ok(_) => s.what.to_string(),
                Err(_) => format!("no {}", s.what),
            })
            .collect();
        if parts.is_empty() {
            "no real-time set-up".into()
        } else {
            parts.join(", ")
        }
    }
}

fn errno_text() -> (i32, String) {
    let e = std::io::Error::last_os_error();
    (e.raw_os_error().unwrap_or(0), e.to_string())
}

/// Applies `cfg`: memory locking for the process, then policy and affinity for the calling
/// thread (call it from the control thread, after every other thread is spawned and every
/// buffer allocated).
pub fn apply(cfg: &RealtimeConfig) -> RealtimeReport {
    let mut report = RealtimeReport::default();
    if cfg.lock_memory {
        report.steps.push(Step {
            what: "mlockall",
            outcome: lock_memory(),
        });
    }
    if cfg.scheduler != Scheduler::Other {
        report.steps.push(Step {
            what: match cfg.scheduler {
                Scheduler::Rr => "SCHED_RR",
                _ => "SCHED_FIFO",
            },
            outcome: set_scheduler(cfg.scheduler, cfg.priority),
        });
    }
    if let Some(cpu) = cfg.cpu {
        report.steps.push(Step {
            what: "CPU pinning",
            outcome: pin_to(cpu),
        });
    }
    if cfg.lock_memory {
        prefault_stack();
    }
    report
}

fn lock_memory() -> Result<String, String> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit only writes one `rlimit` through the pointer, which is a live local;
    // on failure it writes nothing and `lim` keeps its zeros.
    unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) };
    // SAFETY: geteuid takes no arguments, touches no memory of ours and cannot fail.
    let privileged = unsafe { libc::geteuid() } == 0;
    let unlimited = lim.rlim_cur == libc::RLIM_INFINITY;
    // With a finite limit, locking future mappings too could make a later mmap fail: lock
    // what is mapped now (everything the loop uses is allocated by now) and say so.
    let flags = if unlimited || privileged {
        libc::MCL_CURRENT | libc::MCL_FUTURE
    } else {
        libc::MCL_CURRENT
    };
    // SAFETY: mlockall takes only flags (valid MCL_* bits) and no pointers; it changes how
    // the process's pages are kept, not their contents.
    if unsafe { libc::mlockall(flags) } != 0 {
        let (code, text) = errno_text();
        let fix = if code == libc::ENOMEM || code == libc::EPERM {
            format!(
                "{text}; the memory-lock limit is {} bytes: raise it (LimitMEMLOCK=infinity in the unit, or `ulimit -l unlimited`)",
                lim.rlim_cur
            )
        } else {
            text
        };
        return Err(fix);
    }
    Ok(if flags & libc::MCL_FUTURE != 0 {
        "current and future pages locked".into()
    } else {
        format!(
            "current pages locked; future mappings are not (memory-lock limit {} bytes: set LimitMEMLOCK=infinity)",
            lim.rlim_cur
        )
    })
}

fn set_scheduler(s: Scheduler, priority: i32) -> Result<String, String> {
    let (policy, name) = match s {
        Scheduler::Rr => (libc::SCHED_RR, "SCHED_RR"),
        _ => (libc::SCHED_FIFO, "SCHED_FIFO"),
    };
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; the kernel only reads the `sched_param`, a live
    // local, for the duration of the call.
    if unsafe { libc::sched_setscheduler(0, policy, &param) } != 0 {
        let (code, text) = errno_text();
        let fix = if code == libc::EPERM {
            format!(
                "{text}: the control loop runs at normal priority; allow it with LimitRTPRIO={priority} (the unit does) or CAP_SYS_NICE"
            )
        } else {
            text
        };
        return Err(fix);
    }
    Ok(format!("{name} priority {priority}"))
}

fn allowed_cpus() -> Vec<usize> {
    // SAFETY: `cpu_set_t` is a plain bit array, for which all zeros is valid (the empty set).
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 is the calling thread; the kernel writes at most the size passed, which is
    // exactly the size of `set`, a live local.
    if unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } != 0 {
        return Vec::new();
    }
    (0..libc::CPU_SETSIZE as usize)
        // SAFETY: CPU_ISSET only reads bit `c` of `set`, and `c` < CPU_SETSIZE, the number of
        // bits in a `cpu_set_t`.
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect()
}

fn pin_to(cpu: usize) -> Result<String, String> {
    let allowed = allowed_cpus();
    if !allowed.contains(&cpu) {
        return Err(format!(
            "CPU {cpu} is not available to this process (allowed: {allowed:?})"
        ));
    }
    // SAFETY: `cpu_set_t` is a plain bit array, for which all zeros is valid (the empty set).
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: CPU_SET writes only bit `cpu` of `set`, and `cpu` < CPU_SETSIZE (it is one of
    // `allowed`, which holds only indices below CPU_SETSIZE).
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: pid 0 is the calling thread; the kernel reads exactly `size_of::<cpu_set_t>()`
    // bytes from `set`, a live local.
    if unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) } != 0 {
        return Err(errno_text().1);
    }
    Ok(format!("pinned to CPU {cpu}"))
}

/// Touches the stack the loop will use, so its pages are faulted in (and locked) now.
#[inline(never)]
fn prefault_stack() {
    let mut buf = [0u8; 256 * 1024];
    for i in (0..buf.len()).step_by(4096) {
        buf[i] = 1;
    }
    std::hint::black_box(&buf);
}

/// Puts the calling thread back on the normal scheduler: helper threads of a process that
/// systemd started under SCHED_FIFO must not compete with the control loop.
pub fn demote_current_thread() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; the kernel only reads the `sched_param`, a live
    // local (SCHED_OTHER needs priority 0). Lowering the policy is always permitted.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The calling thread's policy and priority.
    pub fn current_policy() -> (i32, i32) {
        // SAFETY: pid 0 is the calling thread; sched_getscheduler takes no pointers.
        let policy = unsafe { libc::sched_getscheduler(0) };
        let mut param = libc::sched_param { sched_priority: 0 };
        // SAFETY: pid 0 is the calling thread; the kernel writes one `sched_param` into
        // `param`, a live local.
        unsafe { libc::sched_getparam(0, &mut param) };
        (policy, param.sched_priority)
    }

    #[test]
    fn config_parses_and_validates() {
        let c: RealtimeConfig = toml::from_str("scheduler = \"rr\"\npriority = 50\ncpu = 1").unwrap();
        assert_eq!(
            (c.scheduler, c.priority, c.cpu, c.lock_memory),
            (Scheduler::Rr, 50, Some(1), true)
        );
        assert!(c.validate().is_ok());
        let bad = RealtimeConfig {
            priority: 0,
            ..RealtimeConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "realtime.priority");
        let far = RealtimeConfig {
            cpu: Some(100_000),
            ..RealtimeConfig::default()
        };
        assert_eq!(far.validate().unwrap_err().0, "realtime.cpu");
        assert!(toml::from_str::<RealtimeConfig>("schedular = \"fifo\"").is_err());
        assert!(toml::from_str::<RealtimeConfig>("scheduler = \"deadline\"").is_err());
        assert!(RealtimeConfig::off().validate().is_ok());
    }

    /// Runs on a thread of its own so the test process keeps its policy.
    #[test]
    fn apply_reports_every_step_and_the_thread_gets_what_was_granted() {
        std::thread::spawn(|| {
            let cpus = allowed_cpus();
            let cfg = RealtimeConfig {
                lock_memory: false, // process-wide: not in a unit test
                scheduler: Scheduler::Fifo,
                priority: 10,
                cpu: cpus.last().copied(),
                required: false,
            };
            let r = apply(&cfg);
            assert_eq!(r.steps.len(), 2, "{r:?}");
            let fifo = &r.steps[0];
            let (policy, prio) = current_policy();
            match &fifo.outcome {
                Ok(_) => assert_eq!((policy, prio), (libc::SCHED_FIFO, 10)),
                Err(why) => {
                    assert_eq!(policy, libc::SCHED_OTHER);
                    assert!(why.contains("LimitRTPRIO"), "{why}");
                }
            }
            assert!(r.steps[1].outcome.is_ok(), "{r:?}");
            assert_eq!(allowed_cpus(), vec![*cpus.last().unwrap()]);
            demote_current_thread();
            assert_eq!(current_policy().0, libc::SCHED_OTHER);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn an_unavailable_cpu_is_a_clear_failure() {
        std::thread::spawn(|| {
            let r = apply(&RealtimeConfig {
                cpu: Some(libc::CPU_SETSIZE as usize - 1),
                ..RealtimeConfig::off()
            });
            let why = r.steps[0].outcome.as_ref().unwrap_err();
            assert!(why.contains("not available"), "{why}");
            assert!(!r.all_ok());
            assert_eq!(r.summary(), "no CPU pinning");
        })
        .join()
        .unwrap();
    }
}
