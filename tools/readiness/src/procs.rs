//! The children the suite owns: started with their output in log files, signalled, waited
//! for with a timeout, and always killed and reaped (on drop, on error, on panic; and by
//! the kernel through PR_SET_PDEATHSIG if the suite itself dies).

use std::ffi::OsString;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

/// How to start one child.
#[derive(Debug, Clone)]
pub struct Spec {
    pub program: PathBuf,
    pub args: Vec<OsString>,
    /// CPU affinity (none: inherit).
    pub cpus: Option<Vec<usize>>,
    /// SCHED_FIFO priority (none: inherit).
    pub fifo_priority: Option<i32>,
}

impl Spec {
    pub fn new(program: PathBuf) -> Spec {
        Spec {
            program,
            args: Vec::new(),
            cpus: None,
            fifo_priority: None,
        }
    }

    pub fn arg(mut self, a: impl Into<OsString>) -> Spec {
        self.args.push(a.into());
        self
    }

    pub fn args<I: IntoIterator<Item = S>, S: Into<OsString>>(mut self, args: I) -> Spec {
        self.args.extend(args.into_iter().map(Into::into));
        self
    }

    /// The command as a shell-like line, for logs and reports.
    pub fn display(&self) -> String {
        let mut parts = vec![self.program.file_name().map_or_else(
            || self.program.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        )];
        parts.extend(self.args.iter().map(|a| a.to_string_lossy().into_owned()));
        parts.join(" ")
    }
}

/// A running (or finished) child.
pub struct Managed {
    label: String,
    child: Option<Child>,
    status: Option<ExitStatus>,
    stdout: PathBuf,
    stderr: PathBuf,
    /// CLOCK_MONOTONIC ns just before the spawn.
    pub spawned_ns: u64,
    pub spawned: Instant,
}

impl Managed {
    /// Starts `spec`; stdout and stderr go to `<log_dir>/<label>.stdout|stderr`. The child
    /// gets its own process group, so a terminal's Ctrl-C reaches only the suite, which then
    /// stops its children in order.
    pub fn spawn(label: &str, spec: &Spec, log_dir: &Path) -> Result<Managed> {
        let stdout = log_dir.join(format!("{label}.stdout"));
        let stderr = log_dir.join(format!("{label}.stderr"));
        let out = std::fs::File::create(&stdout).with_context(|| format!("creating {}", stdout.display()))?;
        let err = std::fs::File::create(&stderr).with_context(|| format!("creating {}", stderr.display()))?;
        let mut cmd = Command::new(&spec.program);
        cmd.args(&spec.args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .process_group(0);
        // SAFETY: getpid has no preconditions.
        let parent = unsafe { libc::getpid() };
        let cpus = spec.cpus.clone().map(|list| {
            // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET only write into it, and the
            // list was validated against CPU_SETSIZE.
            unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_ZERO(&mut set);
                for c in list {
                    libc::CPU_SET(c, &mut set);
                }
                set
            }
        });
        let prio = spec.fifo_priority;
        // SAFETY: the closure runs between fork and exec and only makes async-signal-safe
        // system calls (prctl, getppid, sched_setaffinity, sched_setscheduler, _exit) on data
        // prepared before the fork.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The suite died between fork and prctl: do not outlive it.
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                if let Some(set) = &cpus {
                    if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                }
                if let Some(p) = prio {
                    let param = libc::sched_param { sched_priority: p };
                    if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                }
                Ok(())
            });
        }
        let spawned_ns = gaitd_rt::monotonic_ns();
        let spawned = Instant::now();
        let child = cmd
            .spawn()
            .with_context(|| format!("starting {} ({})", spec.program.display(), spec.display()))?;
        Ok(Managed {
            label: label.to_string(),
            child: Some(child),
            status: None,
            stdout,
            stderr,
            spawned_ns,
            spawned,
        })
    }

    pub fn label(&self) -> &str {
        &self.label
    }

    /// The pid while the child has not been reaped.
    pub fn pid(&self) -> Option<i32> {
        match (&self.child, self.status) {
            (Some(c), None) => Some(c.id() as i32),
            _ => None,
        }
    }

    /// Sends `sig`; false if the child is already gone.
    pub fn signal(&mut self, sig: i32) -> bool {
        if self.poll().is_some() {
            return false;
        }
        match self.pid() {
            // SAFETY: kill(2) on our own, not yet reaped child (its pid cannot be reused).
            Some(pid) => unsafe { libc::kill(pid, sig) == 0 },
            None => false,
        }
    }

    /// The exit status once it exited (reaps it), None while it runs.
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            if let Some(c) = self.child.as_mut() {
                if let Ok(Some(s)) = c.try_wait() {
                    self.status = Some(s);
                }
            }
        }
        self.status
    }

    pub fn running(&mut self) -> bool {
        self.poll().is_none()
    }

    /// Waits up to `timeout` for the exit.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.poll() {
                return Some(s);
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// SIGKILL (also ends a stopped child) and reap.
    pub fn kill(&mut self) -> Option<ExitStatus> {
        if self.poll().is_none() {
            if let Some(c) = self.child.as_mut() {
                let _ = c.kill();
                if let Ok(s) = c.wait() {
                    self.status = Some(s);
                }
            }
        }
        self.status
    }

    /// Exit code, or None (still running, or ended by a signal).
    pub fn exit_code(&mut self) -> Option<i32> {
        self.poll().and_then(|s| s.code())
    }

    pub fn stdout_text(&self) -> String {
        read_lossy(&self.stdout)
    }

    pub fn stderr_text(&self) -> String {
        read_lossy(&self.stderr)
    }

    pub fn log_paths(&self) -> (&Path, &Path) {
        (&self.stdout, &self.stderr)
    }
}

/// "exit 0", "killed by signal 9", "running".
pub fn describe(status: Option<ExitStatus>) -> String {
    match status {
        None => "still running".into(),
        Some(s) => match (s.code(), s.signal()) {
            (Some(c), _) => format!("exit {c}"),
            (None, Some(sig)) => format!("killed by signal {sig}"),
            _ => "ended".into(),
        },
    }
}

fn read_lossy(p: &Path) -> String {
    std::fs::read(p)
        .map(|b| String::from_utf8_lossy(&b).into_owned())
        .unwrap_or_default()
}

impl Drop for Managed {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The last `n` lines of `text` joined with " / ", for one-line details.
pub fn tail(text: &str, n: usize) -> String {
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join(" / ")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scratch directory per test, removed when the test ends.
    struct Dir(PathBuf);

    impl std::ops::Deref for Dir {
        type Target = Path;
        fn deref(&self) -> &Path {
            &self.0
        }
    }

    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn dir(test: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("gaitd-readiness-procs-{}-{test}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }

    #[test]
    fn output_goes_to_files_and_exit_codes_come_back() {
        let d = dir("output_goes_");
        let spec = Spec::new("/bin/sh".into()).args(["-c", "echo out; echo err >&2; exit 4"]);
        let mut p = Managed::spawn("sh-exit", &spec, &d).unwrap();
        let s = p.wait_timeout(Duration::from_secs(10));
        assert_eq!(s.and_then(|s| s.code()), Some(4));
        assert_eq!(p.stdout_text(), "out\n");
        assert_eq!(p.stderr_text(), "err\n");
        assert_eq!(describe(s), "exit 4");
        assert!(!p.signal(libc::SIGTERM), "no signal to a reaped child");
    }

    #[test]
    fn dropping_kills_and_reaps() {
        let d = dir("dropping_kil");
        let spec = Spec::new("/bin/sleep".into()).arg("30");
        let p = Managed::spawn("sleeper", &spec, &d).unwrap();
        let pid = p.pid().unwrap();
        drop(p);
        // SAFETY: signal 0 only probes whether the pid exists.
        let alive = unsafe { libc::kill(pid, 0) } == 0;
        assert!(!alive, "the child must be gone (reaped) after drop");
    }

    #[test]
    fn a_stopped_child_is_still_killed() {
        let d = dir("a_stopped_ch");
        let spec = Spec::new("/bin/sleep".into()).arg("30");
        let mut p = Managed::spawn("stopped", &spec, &d).unwrap();
        assert!(p.signal(libc::SIGSTOP));
        let s = p.kill();
        assert_eq!(describe(s), "killed by signal 9");
    }

    #[test]
    fn affinity_is_applied_before_exec() {
        let d = dir("affinity_is_");
        let spec = Spec {
            cpus: Some(vec![0]),
            ..Spec::new("/bin/sh".into()).args(["-c", "grep Cpus_allowed_list /proc/self/status"])
        };
        let mut p = Managed::spawn("affinity", &spec, &d).unwrap();
        assert_eq!(
            p.wait_timeout(Duration::from_secs(10)).and_then(|s| s.code()),
            Some(0)
        );
        assert!(
            p.stdout_text().trim_end().ends_with(":\t0"),
            "{}",
            p.stdout_text()
        );
    }

    #[test]
    fn tails_are_one_line() {
        assert_eq!(tail("a\n\nb\nc\n", 2), "b / c");
        assert_eq!(tail("", 3), "");
    }
}
