//! Observers off the real-time thread. The loop publishes `LowCmd` to the robot itself, but
//! everything observer-facing (today the telemetry topic) is owned by one normal-priority
//! publisher thread. The loop hands each tick's telemetry over through a preallocated
//! lock-free single-producer queue and wakes the thread; the thread publishes. iceoryx2
//! updates a publisher's connections, and allocates, when a subscriber comes or goes: that
//! now happens on this thread, so profilers, dashboards and the readiness suite can attach
//! and leave without the 330 Hz loop allocating. A full queue drops the message and counts
//! it (`Telemetry::telemetry_dropped`, the summary); nothing is lost silently.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use gaitd_ipc::{Ipc, IpcError};
use gaitd_schema::Telemetry;
use heapless::spsc::{Producer, Queue};

/// Queue slots (one is kept free): 0.38 s of ticks at 330 Hz, for a publisher thread that
/// the scheduler holds off.
const QUEUE_LEN: usize = 128;

/// How long the publisher thread sleeps when nobody wakes it (it is woken every tick).
const IDLE_WAIT: Duration = Duration::from_millis(50);

/// What the publisher thread did, for the summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SinkReport {
    pub published: u64,
    /// Messages the thread could not publish (an iceoryx2 error; counted, never retried).
    pub publish_errors: u64,
}

/// The loop's end of the telemetry queue, and the publisher thread behind it.
pub struct TelemetrySink {
    producer: Producer<'static, Telemetry, QUEUE_LEN>,
    thread: std::thread::Thread,
    handle: Option<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    published: Arc<AtomicU64>,
    publish_errors: Arc<AtomicU64>,
    dropped: u32,
}

impl TelemetrySink {
    /// Starts the publisher thread, which opens its own iceoryx2 node and telemetry
    /// publisher on `prefix` with the daemon's `session` (ports are not `Send`). Returns once
    /// they exist, or with the error that stopped them.
    pub fn start(prefix: &str, session: u64) -> Result<TelemetrySink, IpcError> {
        // The queue lives as long as the process: one per daemon, made at start-up.
        let queue: &'static mut Queue<Telemetry, QUEUE_LEN> = Box::leak(Box::new(Queue::new()));
        let (producer, mut consumer) = queue.split();
        let stop = Arc::new(AtomicBool::new(false));
        let published = Arc::new(AtomicU64::new(0));
        let publish_errors = Arc::new(AtomicU64::new(0));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), IpcError>>();
        let prefix = prefix.to_string();
        let (stop_t, published_t, errors_t) = (
            Arc::clone(&stop),
            Arc::clone(&published),
            Arc::clone(&publish_errors),
        );
        let handle = std::thread::Builder::new()
            .name("gaitd-telemetry".into())
            .spawn(move || {
                let port = Ipc::new(&prefix, "gaitd-telemetry").and_then(|ipc| {
                    let publisher = ipc.publisher::<Telemetry>(session)?;
                    Ok((ipc, publisher))
                });
                let (_ipc, mut publisher) = match port {
                    Ok(p) => {
                        let _ = ready_tx.send(Ok(()));
                        p
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                loop {
                    // Read the flag before draining: what was queued before the stop is sent.
                    let stopping = stop_t.load(Ordering::Acquire);
                    while let Some(mut t) = consumer.dequeue() {
                        match publisher.publish_stamped(&mut t) {
                            Ok(_) => published_t.fetch_add(1, Ordering::Relaxed),
                            Err(_) => errors_t.fetch_add(1, Ordering::Relaxed),
                        };
                    }
                    if stopping {
                        break;
                    }
                    std::thread::park_timeout(IDLE_WAIT);
                }
            })
            .map_err(|e| IpcError::Iceoryx {
                what: "starting the telemetry thread for".into(),
                service: "telemetry".into(),
                detail: e.to_string(),
            })?;
        let thread = handle.thread().clone();
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                let _ = handle.join();
                return Err(e);
            }
            Err(_) => {
                let _ = handle.join();
                return Err(IpcError::Iceoryx {
                    what: "starting the telemetry thread for".into(),
                    service: "telemetry".into(),
                    detail: "the thread ended before opening its port".into(),
                });
            }
        }
        Ok(TelemetrySink {
            producer,
            thread,
            handle: Some(handle),
            stop,
            published,
            publish_errors,
            dropped: 0,
        })
    }

    /// The loop's side: stamps `t` with the time it was made, copies it into the queue and
    /// wakes the publisher thread. Never blocks and never allocates; a full queue drops the
    /// message and counts it.
    pub fn push(&mut self, t: &mut Telemetry) {
        t.header.stamp_ns = gaitd_rt::monotonic_ns();
        t.telemetry_dropped = self.dropped;
        if self.producer.enqueue(*t).is_err() {
            self.dropped = self.dropped.saturating_add(1);
        }
        // A futex wake when the thread sleeps, an atomic swap when it is already awake.
        self.thread.unpark();
    }

    /// Messages dropped because the queue was full.
    pub fn dropped(&self) -> u32 {
        self.dropped
    }

    /// Publishes what is still queued and stops the thread (once; later calls only report).
    pub fn stop(&mut self) -> SinkReport {
        if let Some(h) = self.handle.take() {
            self.stop.store(true, Ordering::Release);
            self.thread.unpark();
            let _ = h.join();
        }
        SinkReport {
            published: self.published.load(Ordering::Relaxed),
            publish_errors: self.publish_errors.load(Ordering::Relaxed),
        }
    }
}

impl Drop for TelemetrySink {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::{Message, Validate};

    #[test]
    fn every_pushed_message_is_published_in_order_with_its_stamp() {
        let prefix = format!("gaitd-test-{}-sink", std::process::id());
        let ipc = Ipc::new(&prefix, "observer").unwrap();
        let sub = ipc.subscriber::<Telemetry>().unwrap();
        let mut sink = TelemetrySink::start(&prefix, 77).unwrap();
        let mut stamps = Vec::new();
        for tick in 0..50 {
            let mut t = Telemetry::empty(0);
            t.tick = tick;
            sink.push(&mut t);
            stamps.push(t.header.stamp_ns);
        }
        // Read while the publisher lives: its samples are in its own shared memory.
        let mut got = Vec::new();
        let end = std::time::Instant::now() + Duration::from_secs(10);
        while got.len() < 50 && std::time::Instant::now() < end {
            match sub.try_recv().unwrap() {
                Some(t) => {
                    t.validate().unwrap();
                    got.push(t);
                }
                None => std::thread::sleep(Duration::from_millis(1)),
            }
        }
        let report = sink.stop();
        assert_eq!(
            report,
            SinkReport {
                published: 50,
                publish_errors: 0
            }
        );
        assert_eq!(got.len(), 50);
        for (i, t) in got.iter().enumerate() {
            assert_eq!(t.tick, i as u64);
            assert_eq!(t.header.session, 77);
            assert_eq!(t.header.seq, i as u64 + 1);
            assert_eq!(
                t.header.stamp_ns, stamps[i],
                "the stamp of the tick, not of the publish"
            );
        }
        assert_eq!(sink.stop(), report, "stopping twice only reports");
    }

    #[test]
    fn a_full_queue_drops_and_counts_instead_of_blocking() {
        let prefix = format!("gaitd-test-{}-full", std::process::id());
        let mut sink = TelemetrySink::start(&prefix, 5).unwrap();
        // Hold the publisher thread off: stop it, then keep pushing into a queue nobody drains.
        sink.stop();
        let mut t = Telemetry::empty(0);
        for _ in 0..QUEUE_LEN + 10 {
            sink.push(&mut t);
        }
        assert_eq!(sink.dropped(), 11, "{QUEUE_LEN} slots, one kept free");
        sink.push(&mut t);
        assert_eq!(
            t.telemetry_dropped, 11,
            "each message carries the count before it"
        );
    }
}
