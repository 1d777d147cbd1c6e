//! End-to-end: observers come and go without the control loop noticing. A telemetry
//! subscriber attaches to the running daemon, reads a message and leaves, 100 times, inside
//! the daemon's allocation-counted window; the loop makes no heap operation and drops no
//! telemetry.

use std::time::{Duration, Instant};

use gaitd_e2e::{stand_sim, unique_prefix, Proc};
use gaitd_ipc::Ipc;
use gaitd_schema::{Telemetry, Validate};

/// Waits up to `timeout` for a telemetry message of `sub` that satisfies `ok`.
fn wait_for(
    sub: &gaitd_ipc::Subscriber<Telemetry>,
    timeout: Duration,
    ok: impl Fn(&Telemetry) -> bool,
) -> Option<Telemetry> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        match sub.try_recv() {
            Ok(Some(t)) if t.validate().is_ok() && ok(&t) => return Some(t),
            Ok(Some(_)) => {}
            _ => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    None
}

#[test]
fn telemetry_subscribers_attaching_and_leaving_100_times_make_the_loop_allocate_nothing() {
    let _serial = gaitd_e2e::exclusive();
    let prefix = unique_prefix("observers");
    let daemon = Proc::spawn("gaitd", &["--prefix", &prefix, "--duration", "14"]);
    let sim = stand_sim(&prefix, "17", None);
    // One observer that stays, to see when the daemon's allocation count is armed: one
    // second (rate_hz ticks) after its first state. Half a second more for margin.
    let watcher = Ipc::new(&prefix, "e2e-watcher").unwrap();
    let watch = watcher.subscriber::<Telemetry>().unwrap();
    let first = wait_for(&watch, Duration::from_secs(20), |t| t.state_seq > 0)
        .expect("the daemon never reported a state");
    let armed_at = first.tick + 330 + 165;
    wait_for(&watch, Duration::from_secs(10), |t| t.tick >= armed_at).expect("ticks stopped");

    let start = Instant::now();
    let mut read = 0;
    for i in 0..100 {
        let node = Ipc::new(&prefix, &format!("e2e-observer-{i}")).unwrap();
        let sub = node.subscriber::<Telemetry>().unwrap();
        if wait_for(&sub, Duration::from_secs(2), |_| true).is_some() {
            read += 1;
        }
        drop(sub);
        drop(node);
    }
    let took = start.elapsed();
    let last = wait_for(&watch, Duration::from_secs(2), |_| true).expect("the daemon stopped");
    assert!(
        took < Duration::from_secs(9),
        "the attach cycles took {took:?}: they may have run past the daemon's end"
    );
    assert_eq!(read, 100, "every observer read the daemon's telemetry");

    let d = daemon.wait(Duration::from_secs(30));
    drop(sim);
    d.assert_success();
    // The counted window covered the cycles: it started before them and ran past them.
    assert!(
        d.summary_value("counted over") as u64 >= last.tick - armed_at,
        "{}",
        d.stdout
    );
    assert_eq!(d.summary_value("allocations in loop"), 0.0, "{}", d.stdout);
    assert_eq!(d.summary_value("frees in loop"), 0.0, "{}", d.stdout);
    assert_eq!(d.summary_value("telemetry dropped"), 0.0, "{}", d.stdout);
    assert_eq!(last.telemetry_dropped, 0);
    assert_eq!(last.loop_allocations, 0);
}
