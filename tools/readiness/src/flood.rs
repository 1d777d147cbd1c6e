//! The flood sender: a thread with its own LowState publisher (opened at start-up, before
//! the daemon, so the flood connects no new port) that sends one message as fast as it can
//! for a given time. It runs at nice 19: the test is whether the daemon's loop stays
//! bounded under a hostile publisher, not whether two cores can be starved.

use std::sync::mpsc::{channel, Receiver, Sender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use gaitd_ipc::Ipc;
use gaitd_schema::LowState;

struct Job {
    msg: LowState,
    duration: Duration,
}

pub struct Flood {
    jobs: Option<Sender<Job>>,
    done: Receiver<Result<u64, String>>,
    thread: Option<JoinHandle<()>>,
    pub nice: i32,
}

impl Flood {
    pub fn start(prefix: &str) -> Result<Flood> {
        let (jobs_tx, jobs_rx) = channel::<Job>();
        let (done_tx, done_rx) = channel::<Result<u64, String>>();
        let p = prefix.to_string();
        let thread = std::thread::Builder::new()
            .name("flood".into())
            .spawn(move || run(&p, jobs_rx, done_tx))
            .context("starting the flood thread")?;
        // The first answer says whether the port opened, and the nice value it runs at.
        let nice = match done_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(n)) => n as i32,
            Ok(Err(e)) => return Err(anyhow!("flood sender: {e}")),
            Err(_) => return Err(anyhow!("flood sender: no port within 30 s")),
        };
        Ok(Flood {
            jobs: Some(jobs_tx),
            done: done_rx,
            thread: Some(thread),
            nice,
        })
    }

    /// Sends `msg` repeatedly for `duration`; returns how many were sent.
    pub fn send_for(&self, msg: LowState, duration: Duration) -> Result<u64> {
        let jobs = self
            .jobs
            .as_ref()
            .ok_or_else(|| anyhow!("flood sender stopped"))?;
        jobs.send(Job { msg, duration })
            .map_err(|_| anyhow!("flood sender thread is gone"))?;
        match self.done.recv_timeout(duration + Duration::from_secs(30)) {
            Ok(Ok(n)) => Ok(n),
            Ok(Err(e)) => Err(anyhow!("flood sender: {e}")),
            Err(_) => Err(anyhow!("flood sender did not finish")),
        }
    }
}

impl Drop for Flood {
    fn drop(&mut self) {
        self.jobs.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run(prefix: &str, jobs: Receiver<Job>, done: Sender<Result<u64, String>>) {
    let publisher = match Ipc::new(prefix, "gaitd-readiness-flood").and_then(|ipc| {
        let p = ipc.publisher::<LowState>(gaitd_ipc::new_session_id())?;
        Ok((ipc, p))
    }) {
        Ok(p) => p,
        Err(e) => {
            let _ = done.send(Err(e.to_string()));
            return;
        }
    };
    // SAFETY: setpriority/getpriority on this thread's own id (Linux: per-thread nice).
    let nice = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 19);
        libc::getpriority(libc::PRIO_PROCESS, tid)
    };
    let _ = done.send(Ok(nice.max(0) as u64));
    let (_ipc, publisher) = publisher;
    while let Ok(job) = jobs.recv() {
        let end = Instant::now() + job.duration;
        let mut sent = 0u64;
        let mut error = None;
        while Instant::now() < end {
            match publisher.send_raw(&job.msg) {
                Ok(()) => sent += 1,
                Err(e) => {
                    error = Some(e.to_string());
                    break;
                }
            }
        }
        let _ = done.send(match error {
            Some(e) if sent == 0 => Err(e),
            _ => Ok(sent),
        });
    }
}
