//! The machine's own stalls, measured beside the daemon: one thread pinned to each CPU,
//! SCHED_FIFO 99 when permitted, waking every [`PERIOD_NS`] on an absolute grid and recording
//! every wake-up [`THRESHOLD_NS`] or more late. The probe does nothing but sleep, so a late
//! wake-up is time the machine (hypervisor, kernel) took from everything on that CPU: any stall
//! of 0.55 ms or more is seen, and shorter ones down to 0.3 ms when they cover a wake-up. A
//! deadline the daemon missed while a probe was held off too was lost to the machine, not to
//! the loop. Used by the readiness suite and the profiler ([`attribute`] splits a run's misses).
//!
//! On this project's development VM, an idle FIFO 99 thread waking every 250 µs was held off
//! 0.3 ms or more about twice a second per CPU, and 1 ms or more about once in ten seconds:
//! the old probe (a wake-up per 3 ms control period, a 1 ms threshold) saw few of those.
//! The price is 4000 short wake-ups a second per CPU, about 1 % of each.
//!
//! [`cpu_description`] names the CPU a measurement ran on (every result names its machine).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// The probes' period, ns.
pub const PERIOD_NS: u64 = 250_000;
/// Lateness recorded, ns.
pub const THRESHOLD_NS: u64 = 300_000;
const PRIORITY: i32 = 99;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stall {
    pub cpu: usize,
    /// When the probe finally woke, CLOCK_MONOTONIC ns.
    pub woke_ns: u64,
    pub late_ns: u64,
}

impl Stall {
    /// The interval the probe could not run in.
    pub fn span(&self) -> (u64, u64) {
        (self.woke_ns.saturating_sub(self.late_ns), self.woke_ns)
    }
}

pub struct StallProbe {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    stalls: Arc<Mutex<Vec<Stall>>>,
    /// Every probe thread got SCHED_FIFO (its lateness is then the machine's, not CFS's).
    pub realtime: bool,
    pub cpus: Vec<usize>,
    pub started_ns: u64,
}

/// CPUs this process may run on.
fn allowed_cpus() -> Vec<usize> {
    // SAFETY: sched_getaffinity writes into the set we own; CPU_ISSET only reads it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![0];
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|c| libc::CPU_ISSET(*c, &set))
            .collect()
    }
}

impl StallProbe {
    pub fn start() -> StallProbe {
        let period_ns = PERIOD_NS;
        let stop = Arc::new(AtomicBool::new(false));
        let stalls = Arc::new(Mutex::new(Vec::new()));
        let cpus = allowed_cpus();
        let (tx, rx) = std::sync::mpsc::channel::<bool>();
        let mut threads = Vec::new();
        for &cpu in &cpus {
            let (stop, stalls, tx) = (Arc::clone(&stop), Arc::clone(&stalls), tx.clone());
            let t = std::thread::Builder::new()
                .name(format!("stall-probe-{cpu}"))
                .spawn(move || probe(cpu, period_ns, &stop, &stalls, tx));
            if let Ok(t) = t {
                threads.push(t);
            }
        }
        drop(tx);
        let realtime = rx
            .iter()
            .take(threads.len())
            .fold(!threads.is_empty(), |a, rt| a && rt);
        StallProbe {
            stop,
            threads,
            stalls,
            realtime,
            cpus,
            started_ns: gaitd_rt::monotonic_ns(),
        }
    }

    pub fn stalls(&self) -> Vec<Stall> {
        self.stalls.lock().map(|s| s.clone()).unwrap_or_default()
    }

    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for StallProbe {
    fn drop(&mut self) {
        self.stop();
    }
}

fn probe(
    cpu: usize,
    period_ns: u64,
    stop: &AtomicBool,
    stalls: &Mutex<Vec<Stall>>,
    ready: std::sync::mpsc::Sender<bool>,
) {
    // SAFETY: affinity and policy of the calling thread only, on data we own.
    let realtime = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
        let param = libc::sched_param {
            sched_priority: PRIORITY,
        };
        libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) == 0
    };
    let _ = ready.send(realtime);
    gaitd_rt::tighten_timer_slack();
    let mut next = gaitd_rt::monotonic_ns() + period_ns;
    while !stop.load(Ordering::Relaxed) {
        gaitd_rt::sleep_until(next);
        let now = gaitd_rt::monotonic_ns();
        if now >= next + THRESHOLD_NS {
            if let Ok(mut s) = stalls.lock() {
                s.push(Stall {
                    cpu,
                    woke_ns: now,
                    late_ns: now - next,
                });
            }
        }
        next += period_ns;
        if next <= now {
            next = now + period_ns - (now - next) % period_ns;
        }
    }
}

/// "AMD EPYC (family 23 model 1, x86_64, 2 CPUs, AVX2 FMA)": the CPU model (with its family
/// and model numbers where the name alone is ambiguous, as a hypervisor's generic names are)
/// and the ISA the planner's kernels can use, from /proc/cpuinfo.
pub fn cpu_description() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").unwrap_or_else(|| "unknown CPU".to_string());
    let flags = field("flags").unwrap_or_default();
    let isa: Vec<String> = ["avx2", "fma", "avx512f"]
        .into_iter()
        .filter(|f| flags.split_whitespace().any(|x| x == *f))
        .map(str::to_uppercase)
        .collect();
    let cpus = info.lines().filter(|l| l.starts_with("processor")).count();
    let family = match (field("cpu family"), field("model\t")) {
        (Some(f), Some(m)) => format!("family {f} model {m}, "),
        _ => String::new(),
    };
    format!(
        "{model} ({family}{}, {cpus} CPUs, {})",
        std::env::consts::ARCH,
        if isa.is_empty() {
            "no AVX2".to_string()
        } else {
            isa.join(" ")
        }
    )
}

/// "SCHED_FIFO 99 on CPUs [0, 1]: 3 wake-ups ≥ 0.3 ms late, worst 9.4 ms".
pub fn describe(realtime: bool, cpus: &[usize], stalls: &[Stall]) -> String {
    let worst = stalls.iter().map(|s| s.late_ns).max().unwrap_or(0);
    format!(
        "{} on CPUs {cpus:?}: {} wake-ups ≥ {} ms late, worst {:.1} ms",
        if realtime {
            "SCHED_FIFO 99"
        } else {
            "normal priority (real time not permitted: its stalls are the scheduler's too)"
        },
        stalls.len(),
        THRESHOLD_NS as f64 * 1e-6,
        worst as f64 * 1e-6
    )
}

/// A span in which the daemon missed `count` deadlines: from the wake-up of the tick before
/// to the command of the tick that noticed (CLOCK_MONOTONIC ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MissSpan {
    pub from_ns: u64,
    pub to_ns: u64,
    pub count: u64,
}

impl MissSpan {
    /// The span of a missed-deadline increment between two consecutive telemetry messages.
    pub fn between(prev: &gaitd_schema::Telemetry, t: &gaitd_schema::Telemetry) -> Option<MissSpan> {
        let count = t.missed_deadlines.checked_sub(prev.missed_deadlines)?;
        (count > 0).then(|| MissSpan {
            from_ns: woke_ns(prev),
            to_ns: sent_ns(t),
            count,
        })
    }
}

/// When a tick woke up.
pub fn woke_ns(t: &gaitd_schema::Telemetry) -> u64 {
    (t.deadline_ns as i128 + t.wake_latency_ns as i128).clamp(0, u64::MAX as i128) as u64
}

/// When a tick's command went out.
pub fn sent_ns(t: &gaitd_schema::Telemetry) -> u64 {
    let v = t.deadline_ns as i128 + t.wake_latency_ns as i128 + t.compute_ns as i128;
    v.clamp(0, u64::MAX as i128) as u64
}

/// Misses the machine explains (a probe stall overlapping their span) and the rest, the
/// controller's own.
pub fn attribute(misses: &[MissSpan], stalls: &[Stall]) -> (u64, u64) {
    misses.iter().fold((0, 0), |(machine, own), m| {
        if overlapping(stalls, m.from_ns, m.to_ns).is_some() {
            (machine + m.count, own)
        } else {
            (machine, own + m.count)
        }
    })
}

/// The stall that overlaps [from_ns, to_ns] most, if any.
pub fn overlapping(stalls: &[Stall], from_ns: u64, to_ns: u64) -> Option<&Stall> {
    stalls
        .iter()
        .filter(|s| {
            let (a, b) = s.span();
            a <= to_ns && b >= from_ns
        })
        .max_by_key(|s| s.late_ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlap_finds_the_stall_that_covers_an_interval() {
        let s = [
            Stall {
                cpu: 0,
                woke_ns: 10_000_000,
                late_ns: 4_000_000,
            },
            Stall {
                cpu: 1,
                woke_ns: 12_000_000,
                late_ns: 9_000_000,
            },
        ];
        assert_eq!(overlapping(&s, 5_000_000, 7_000_000).unwrap().cpu, 1);
        assert_eq!(overlapping(&s, 11_000_000, 11_500_000).unwrap().cpu, 1);
        assert!(overlapping(&s, 12_500_000, 13_000_000).is_none());
        assert!(overlapping(&s, 0, 2_000_000).is_none());
    }

    #[test]
    fn misses_inside_a_stall_are_the_machines_the_rest_are_the_controllers() {
        let stalls = [Stall {
            cpu: 0,
            woke_ns: 10_000_000,
            late_ns: 4_000_000,
        }];
        let m = |from_ns, to_ns, count| MissSpan {
            from_ns,
            to_ns,
            count,
        };
        let misses = [
            m(5_000_000, 7_000_000, 2),
            m(20_000_000, 23_000_000, 1),
            m(9_000_000, 11_000_000, 3),
        ];
        assert_eq!(attribute(&misses, &stalls), (5, 1));
        assert_eq!(attribute(&misses, &[]), (0, 6));
        use gaitd_schema::Message;
        let mut a = gaitd_schema::Telemetry::empty(1);
        let mut b = a;
        (a.deadline_ns, a.wake_latency_ns, a.missed_deadlines) = (1_000_000, 50_000, 4);
        (b.deadline_ns, b.wake_latency_ns, b.compute_ns, b.missed_deadlines) =
            (10_090_909, 10_000, 3_000_000, 6);
        assert_eq!(MissSpan::between(&a, &b), Some(m(1_050_000, 13_100_909, 2)));
        assert_eq!(MissSpan::between(&a, &a), None);
        assert_eq!(
            MissSpan::between(&b, &a),
            None,
            "a restarted daemon's counter goes down"
        );
    }

    #[test]
    fn an_idle_probe_runs_and_stops() {
        let mut p = StallProbe::start();
        std::thread::sleep(std::time::Duration::from_millis(50));
        p.stop();
        assert!(!p.cpus.is_empty());
        // Stalls may or may not happen here; the probe must just have stopped cleanly.
        let _ = p.stalls();
    }
}
