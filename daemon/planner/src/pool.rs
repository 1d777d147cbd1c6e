//! The planner's worker threads: created and pinned once, with the workspace, then handed one
//! task per rollout phase. The hot path allocates nothing and takes no lock: a job is an
//! epoch counter the workers spin on (then sleep on, through a futex) and a done counter the
//! caller waits on the same way. Workers inherit the creating thread's scheduling policy and
//! priority (the daemon creates its workspace on the control thread after raising it).

use std::cell::UnsafeCell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

/// Run by every worker thread as it starts (after pinning), before its first job: the
/// daemon arms its allocation counter there, so the loop's count covers the workers too.
static WORKER_START: std::sync::OnceLock<fn()> = std::sync::OnceLock::new();

/// Sets the worker start hook for this process (the first call wins; set it before the first
/// workspace with `threads > 1` is made).
pub fn on_worker_start(hook: fn()) {
    let _ = WORKER_START.set(hook);
}

/// What a job runs: `task(i)` on thread `i` (0 is the caller).
pub(crate) type Task<'a> = dyn Fn(usize) + Sync + 'a;

/// Spins before sleeping on the futex: about 50 µs, longer than the gap between two of a
/// plan's phases (the refit and the sampling), far shorter than the gap between ticks.
const SPINS: u32 = 2_000;

struct Shared {
    /// Bumped once per job; workers wait for it to change.
    epoch: AtomicU32,
    /// Workers done with the current job.
    done: AtomicU32,
    stop: AtomicBool,
    /// A worker's task panicked (the caller re-raises it, as if it had run the task itself).
    panicked: AtomicBool,
    /// The current job's task, valid from the epoch bump until `done` reaches the worker count.
    task: UnsafeCell<Option<&'static Task<'static>>>,
}

// SAFETY: `task` is written only by the caller of `run`, while no worker reads it (before the
// epoch bump that publishes it, after every worker has counted itself done); the rest is atomic.
unsafe impl Sync for Shared {}

pub(crate) struct Pool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Pool({} threads)", self.threads())
    }
}

impl Pool {
    /// `threads − 1` workers beside the caller, worker `i` pinned to `cpus[i − 1]` (or, without
    /// a list, to the online CPUs other than the caller's, in turn). A CPU the process may not
    /// use leaves that worker on the affinity it inherited.
    pub fn new(threads: usize, cpus: &[usize]) -> Pool {
        let shared = Arc::new(Shared {
            epoch: AtomicU32::new(0),
            done: AtomicU32::new(0),
            stop: AtomicBool::new(false),
            panicked: AtomicBool::new(false),
            task: UnsafeCell::new(None),
        });
        let others = other_cpus();
        let workers = (1..threads.max(1))
            .map(|i| {
                let cpu = cpus
                    .get(i - 1)
                    .copied()
                    .or_else(|| (!others.is_empty()).then(|| others[(i - 1) % others.len()]));
                let shared = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("gaitd-plan-{i}"))
                    .spawn(move || worker(&shared, i, cpu))
                    .expect("spawning a planner worker thread at start-up")
            })
            .collect();
        Pool { shared, workers }
    }

    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Runs `task(0)` here and `task(i)` on worker `i`, and returns when every one is done.
    pub fn run(&self, task: &Task<'_>) {
        if self.workers.is_empty() {
            task(0);
            return;
        }
        let s = &*self.shared;
        // SAFETY: no worker reads `task` now (all counted themselves done after the last job),
        // and this call does not return before every worker is done with this one, so the
        // borrow outlives every use although its lifetime is erased here.
        unsafe {
            *s.task.get() = Some(std::mem::transmute::<&Task<'_>, &'static Task<'static>>(task));
        }
        s.done.store(0, Ordering::Relaxed);
        s.epoch.fetch_add(1, Ordering::Release);
        futex::wake(&s.epoch);
        let mine = catch_unwind(AssertUnwindSafe(|| task(0)));
        let n = self.workers.len() as u32;
        wait_for(&s.done, |v| v == n);
        // SAFETY: every worker is done with the task.
        unsafe { *s.task.get() = None };
        if let Err(p) = mine {
            std::panic::resume_unwind(p);
        }
        if s.panicked.swap(false, Ordering::Relaxed) {
            panic!("a planner worker thread panicked");
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        self.shared.epoch.fetch_add(1, Ordering::Release);
        futex::wake(&self.shared.epoch);
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

fn worker(s: &Shared, index: usize, cpu: Option<usize>) {
    if let Some(cpu) = cpu {
        pin_to(cpu);
    }
    if let Some(hook) = WORKER_START.get() {
        hook();
    }
    let mut seen = 0;
    loop {
        wait_for(&s.epoch, |v| v != seen);
        seen = s.epoch.load(Ordering::Acquire);
        if s.stop.load(Ordering::Acquire) {
            return;
        }
        // SAFETY: published before the epoch bump just seen; valid until this worker is done.
        if let Some(task) = unsafe { *s.task.get() } {
            if catch_unwind(AssertUnwindSafe(|| task(index))).is_err() {
                s.panicked.store(true, Ordering::Relaxed);
            }
        }
        s.done.fetch_add(1, Ordering::Release);
        futex::wake(&s.done);
    }
}

/// Spins, then sleeps on the futex, until `ready(value)`.
fn wait_for(a: &AtomicU32, ready: impl Fn(u32) -> bool) {
    for _ in 0..SPINS {
        if ready(a.load(Ordering::Acquire)) {
            return;
        }
        std::hint::spin_loop();
    }
    loop {
        let v = a.load(Ordering::Acquire);
        if ready(v) {
            return;
        }
        futex::wait(a, v);
    }
}

/// The online CPUs other than the one the caller runs on.
fn other_cpus() -> Vec<usize> {
    // SAFETY: sysconf and sched_getcpu take no pointers.
    let (online, current) = unsafe { (libc::sysconf(libc::_SC_NPROCESSORS_ONLN), libc::sched_getcpu()) };
    (0..online.max(1) as usize)
        .filter(|&c| c as i64 != current as i64)
        .collect()
}

fn pin_to(cpu: usize) {
    if cpu >= libc::CPU_SETSIZE as usize {
        return;
    }
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes a bit inside it (cpu is
    // below CPU_SETSIZE); pid 0 is the calling thread. A refusal leaves the inherited affinity.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

#[cfg(target_os = "linux")]
mod futex {
    use std::sync::atomic::AtomicU32;

    /// Sleeps while `*a == v` (returns at once if it already differs, or on a spurious wake).
    pub fn wait(a: &AtomicU32, v: u32) {
        // SAFETY: FUTEX_WAIT reads the u32 at a valid, aligned address and takes no timeout.
        unsafe {
            libc::syscall(
                libc::SYS_futex,
                a.as_ptr(),
                libc::FUTEX_WAIT | libc::FUTEX_PRIVATE_FLAG,
                v,
                std::ptr::null::<libc::timespec>(),
            );
        }
    }

    pub fn wake(a: &AtomicU32) {
        // SAFETY: FUTEX_WAKE only uses the address as a key.
        unsafe {
            libc::syscall(
                libc::SYS_futex,
                a.as_ptr(),
                libc::FUTEX_WAKE | libc::FUTEX_PRIVATE_FLAG,
                i32::MAX,
            );
        }
    }
}

#[cfg(not(target_os = "linux"))]
mod futex {
    use std::sync::atomic::AtomicU32;

    pub fn wait(_: &AtomicU32, _: u32) {
        std::thread::yield_now();
    }

    pub fn wake(_: &AtomicU32) {}
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn every_thread_runs_its_index_once_per_job() {
        let pool = Pool::new(3, &[]);
        assert_eq!(pool.threads(), 3);
        let hits: [AtomicUsize; 3] = Default::default();
        for _ in 0..1000 {
            pool.run(&|i| {
                hits[i].fetch_add(1, Ordering::Relaxed);
            });
        }
        for h in &hits {
            assert_eq!(h.load(Ordering::Relaxed), 1000);
        }
    }

    #[test]
    fn a_single_thread_pool_runs_on_the_caller() {
        let pool = Pool::new(1, &[]);
        let me = std::thread::current().id();
        let ran = AtomicBool::new(false);
        pool.run(&|i| {
            assert_eq!((i, std::thread::current().id()), (0, me));
            ran.store(true, Ordering::Relaxed);
        });
        assert!(ran.load(Ordering::Relaxed));
    }

    #[test]
    fn a_worker_panic_reaches_the_caller_and_the_pool_goes_on() {
        let pool = Pool::new(2, &[]);
        let r = catch_unwind(AssertUnwindSafe(|| {
            pool.run(&|i| {
                if i == 1 {
                    panic!("worker fails");
                }
            })
        }));
        assert!(r.is_err());
        let n = AtomicUsize::new(0);
        pool.run(&|_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 2);
    }
}
