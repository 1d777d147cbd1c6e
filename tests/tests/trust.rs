//! A second publisher on the prefix cannot take over a live robot: while the real simulator
//! is live, another session's states are rejected (`foreign_session`) and counted, and the
//! daemon keeps serving the real robot. (A real simulator restart, once the old session has
//! gone stale, is still followed: `processes.rs`, the restart test.)

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gaitd_e2e::{stand_sim, unique_prefix, Csv, Proc, Scratch};
use gaitd_ipc::{Ipc, Wake};
use gaitd_schema::{LowState, RejectReason, Telemetry};

/// Publishes valid lying-robot states under its own session every 2 ms until `stop`.
fn hijacker(prefix: String, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let ipc = Ipc::new(&prefix, "hijacker").unwrap();
        let mut publisher = ipc.publisher::<LowState>(0x4242).unwrap();
        let ready = ipc.notifier(Wake::State).unwrap();
        let mut sent = 0;
        while !stop.load(Ordering::Relaxed) {
            let mut s = gaitd_go1::poses::state(0x4242, gaitd_go1::poses::LYING_LEG);
            if publisher.publish(&mut s).is_ok() {
                sent += 1;
            }
            let _ = ready.notify();
            std::thread::sleep(Duration::from_millis(2));
        }
        sent
    })
}

#[test]
fn a_hijacking_publisher_is_rejected_and_counted_while_the_simulator_is_live() {
    let _serial = gaitd_e2e::exclusive();
    gaitd_e2e::realtime_attempts("stand while a hijacker publishes", || {
        let dir = Scratch::new("hijack");
        let log = dir.path("episode.csv");
        let prefix = unique_prefix("hijack");
        let daemon = Proc::spawn("gaitd", &["--prefix", &prefix]);
        let sim = stand_sim(&prefix, "6", Some(&log));
        let observer = Ipc::new(&prefix, "hijack-observer").unwrap();
        let telemetry = observer.subscriber::<Telemetry>().unwrap();
        // Let the robot stand up under the real simulator first.
        std::thread::sleep(Duration::from_millis(2000));
        let stop = Arc::new(AtomicBool::new(false));
        let h = hijacker(prefix.clone(), Arc::clone(&stop));
        let until = Instant::now() + Duration::from_millis(2500);
        let mut last = None;
        while Instant::now() < until {
            while let Ok(Some(t)) = telemetry.try_recv() {
                last = Some(t);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        stop.store(true, Ordering::Relaxed);
        let sent = h.join().unwrap();
        let sim = sim.wait(Duration::from_secs(30));
        daemon.signal(libc::SIGTERM);
        let d = daemon.wait(Duration::from_secs(10));
        sim.assert_success();
        d.assert_success();
        assert!(sent > 500, "the hijacker published only {sent} states");
        let t = last.expect("telemetry while the hijacker published");
        let foreign = t.rejects[RejectReason::ForeignSession as usize];
        assert!(
            foreign > 100,
            "foreign states rejected: {foreign} of {sent}: {:?}",
            t.rejects
        );
        assert!(d.stdout.contains("peer restarts 0"), "{}", d.stdout);
        assert!(d.stdout.contains("foreign_session"), "{}", d.stdout);
        // The real robot stood through it: the trunk at the stand height for the last 1.5 s.
        let summaries = format!("{}\n{}", sim.stdout, d.stdout);
        Csv::read(&log)
            .stands(1.5, 0.02)
            .map_err(|e| format!("{e}\n{summaries}"))
    });
}
