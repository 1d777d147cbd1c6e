//! The control loop's per-tick IPC calls must not allocate: the project's counting allocator
//! (`gaitd_rt::alloc::CountingAlloc`, the one the daemon runs under) watches a warmed-up
//! publish / notify / receive / drain cycle.
//!
//! It counts only on threads that armed it, into process-wide totals. The test harness runs
//! this file's tests in parallel, so [`counted`] lets one counted region run at a time: while
//! it runs, its thread is the only armed one and the change of the totals is its own.

use std::sync::Mutex;
use std::time::Duration;

use gaitd_ipc::{Ipc, Wake};
use gaitd_rt::alloc::{arm, counts, CountingAlloc};
use gaitd_schema::{LowCmd, Message, Telemetry};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Held while a thread is armed: one counted region at a time.
static COUNTING: Mutex<()> = Mutex::new(());

/// Allocations (alloc, alloc_zeroed, realloc) and frees this thread made while `f` ran.
fn counted<R>(f: impl FnOnce() -> R) -> (R, u64, u64) {
    // A test that failed inside a region poisons the lock; the counts are still sound.
    let _only = COUNTING.lock().unwrap_or_else(|e| e.into_inner());
    let (allocs, frees) = counts();
    arm(true);
    let r = f();
    arm(false);
    let (allocs_after, frees_after) = counts();
    (r, allocs_after - allocs, frees_after - frees)
}

fn prefix(name: &str) -> String {
    format!("gaitd-test-{}-{name}", std::process::id())
}

#[test]
fn the_counter_sees_allocations() {
    // An empty Vec owns no memory: the first push allocates.
    let mut v: Vec<u64> = Vec::new();
    let ((), allocs, frees) = counted(|| v.push(std::hint::black_box(1)));
    assert!(allocs >= 1, "a Vec push allocated {allocs} times");
    assert_eq!(frees, 0);
    let ((), _, frees) = counted(|| drop(v));
    assert!(frees >= 1, "dropping a Vec freed {frees} times");
}

#[test]
fn a_warm_control_tick_does_not_allocate() {
    const WARM_UP: u64 = 100;
    const TICKS: u64 = 10_000;

    let ipc = Ipc::new(&prefix("no-alloc"), "no-alloc").unwrap();
    let cmd_sub = ipc.subscriber::<LowCmd>().unwrap();
    let telemetry_sub = ipc.subscriber::<Telemetry>().unwrap();
    let mut cmd_pub = ipc.publisher::<LowCmd>(11).unwrap();
    let mut telemetry_pub = ipc.publisher::<Telemetry>(11).unwrap();
    let notifier = ipc.notifier(Wake::Cmd).unwrap();
    let listener = ipc.listener(Wake::Cmd).unwrap();

    let mut cmd = LowCmd::empty(0);
    let mut telemetry = Telemetry::empty(0);
    // One control tick; returns how many of its checks failed (asserting inside the counted
    // region would format a message, i.e. allocate, exactly when it matters).
    let mut tick = |i: u64| -> u64 {
        let mut bad = 0;
        cmd.state_seq = i;
        cmd.q_des[3] = i as f32;
        cmd.kp[11] = 20.0 + (i % 7) as f32;
        telemetry.tick = i;
        telemetry.compute_ns = -(i as i64);
        let cmd_seq = cmd_pub.publish(&mut cmd).unwrap();
        let telemetry_seq = telemetry_pub.publish(&mut telemetry).unwrap();
        notifier.notify().unwrap();
        match cmd_sub.try_recv().unwrap() {
            Some(c)
                if c.header.seq == cmd_seq
                    && c.header.session == 11
                    && c.state_seq == i
                    && c.q_des[3] == i as f32
                    && c.kp[11] == 20.0 + (i % 7) as f32 => {}
            _ => bad += 1,
        }
        match telemetry_sub.try_recv().unwrap() {
            Some(t) if t.header.seq == telemetry_seq && t.tick == i && t.compute_ns == -(i as i64) => {}
            _ => bad += 1,
        }
        if cmd_sub.try_recv().unwrap().is_some() || telemetry_sub.try_recv().unwrap().is_some() {
            bad += 1;
        }
        if !listener.drain().unwrap() {
            bad += 1;
        }
        // The blocking wait too (it returns at once: an event is pending).
        notifier.notify().unwrap();
        if !listener.wait(Duration::from_secs(1)).unwrap() {
            bad += 1;
        }
        bad
    };

    let mut bad = 0;
    for i in 1..=WARM_UP {
        bad += tick(i);
    }
    assert_eq!(bad, 0, "warm-up ticks received wrong or no messages");

    let (bad, allocs, frees) = counted(|| (WARM_UP + 1..=WARM_UP + TICKS).map(&mut tick).sum::<u64>());
    assert_eq!(bad, 0, "{bad} checks failed: messages did not round-trip");
    assert_eq!(
        (allocs, frees),
        (0, 0),
        "{TICKS} ticks made {allocs} allocations and {frees} frees"
    );

    // Latest value still holds on the command channel: three sends, only the newest is there.
    for q in [1.0, 2.0, 3.0] {
        cmd.q_des[0] = q;
        cmd_pub.publish(&mut cmd).unwrap();
    }
    let latest = cmd_sub.try_recv().unwrap().expect("the latest command");
    assert_eq!(latest.q_des[0], 3.0);
    assert_eq!(latest.header.seq, cmd_pub.last_seq());
    assert!(cmd_sub.try_recv().unwrap().is_none());
}
