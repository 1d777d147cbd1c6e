//! The bounded, validated receive: every sample passes `validate::accept`; a rejected one is
//! counted by reason and topic, never used; a publisher that floods can neither stretch the
//! tick nor crowd out the others.

use gaitd_ipc::Subscriber;
use gaitd_schema::validate::{accept, SeqEvent};
use gaitd_schema::{
    LowState, Message, OperatorCmd, RejectReason, SeqTracker, SimTruth, Validate, NUM_REJECT_REASONS,
};

/// Samples read per topic and tick: each of the up to 4 publishers has a queue of 1 and gives
/// at most 2 samples to one drain ([`Subscriber::drain`]), so 16 leaves room to spare while
/// bounding the tick.
pub const MAX_READS_PER_TICK: usize = gaitd_ipc::MAX_DRAIN;

/// Per-reason reject counts of one topic.
pub type Rejects = [u32; NUM_REJECT_REASONS];

fn count(c: &mut Rejects, r: RejectReason) {
    c[r as usize] = c[r as usize].saturating_add(1);
}

/// The newest accepted message of one topic and its sequence tracker.
pub struct Latest<M> {
    pub msg: M,
    pub seq: SeqTracker,
    pub rejects: Rejects,
}

impl<M: Message + Validate> Latest<M> {
    pub fn new() -> Self {
        Latest {
            msg: M::empty(0),
            seq: SeqTracker::new(),
            rejects: [0; NUM_REJECT_REASONS],
        }
    }

    /// Whether any valid message was ever accepted (the tracker remembers the last one).
    pub fn any(&self) -> bool {
        self.seq.last().is_some()
    }

    pub fn get(&self) -> Option<&M> {
        self.any().then_some(&self.msg)
    }

    /// Validates and keeps `msg`; the event, or None when rejected (and counted).
    pub fn offer(&mut self, msg: M) -> Option<SeqEvent> {
        match accept(&msg, &mut self.seq) {
            Ok(ev) => {
                self.msg = msg;
                Some(ev)
            }
            Err(r) => {
                count(&mut self.rejects, r.reason());
                None
            }
        }
    }
}

impl<M: Message + Validate> Default for Latest<M> {
    fn default() -> Self {
        Self::new()
    }
}

/// What a drain of the state topic brought.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Drained {
    pub fresh: bool,
    pub new_session: bool,
}

/// Everything the host has received, preallocated.
pub struct Received {
    pub state: Latest<LowState>,
    pub operator: Latest<OperatorCmd>,
    pub truth: Latest<SimTruth>,
    /// Consecutive drains without a new state.
    pub stale_ticks: u32,
    /// When the newest state was taken from the queue, monotonic ns.
    pub state_rx_ns: u64,
    pub peer_restarts: u64,
    /// The state topic's drain of the current tick.
    pub drained: Drained,
}

impl Default for Received {
    fn default() -> Self {
        Self::new()
    }
}

impl Received {
    pub fn new() -> Self {
        Received {
            state: Latest::new(),
            operator: Latest::new(),
            truth: Latest::new(),
            stale_ticks: 0,
            state_rx_ns: 0,
            peer_restarts: 0,
            drained: Drained::default(),
        }
    }

    /// Per-reason rejects over every topic.
    pub fn rejects(&self) -> Rejects {
        let mut all = self.state.rejects;
        for (i, r) in all.iter_mut().enumerate() {
            *r = r
                .saturating_add(self.operator.rejects[i])
                .saturating_add(self.truth.rejects[i]);
        }
        all
    }

    /// Drains the state subscriber, at most [`MAX_READS_PER_TICK`] samples, at `now_ns`.
    /// `current_live` says the current session was heard recently: another session is then
    /// refused (a second publisher cannot take over a live robot); true if a new state came.
    pub fn drain_state(&mut self, sub: &Subscriber<LowState>, now_ns: u64, current_live: bool) -> bool {
        let mut d = Drained::default();
        let (state, restarts) = (&mut self.state, &mut self.peer_restarts);
        state.seq.set_current_live(current_live);
        sub.drain(MAX_READS_PER_TICK, |msg| {
            if let Some(ev) = state.offer(msg) {
                if ev == SeqEvent::NewSession {
                    *restarts += 1;
                    d.new_session = true;
                }
                d.fresh = true;
                // The session just heard is live: one drain never flips back and forth.
                state.seq.set_current_live(true);
            }
        });
        if d.fresh {
            self.stale_ticks = 0;
            self.state_rx_ns = now_ns;
        } else {
            self.stale_ticks = self.stale_ticks.saturating_add(1);
        }
        self.drained = d;
        d.fresh
    }

    /// Drains the operator topic: its newest valid command is all that matters.
    pub fn drain_operator(&mut self, sub: &Subscriber<OperatorCmd>) {
        sub.drain(MAX_READS_PER_TICK, |msg| {
            self.operator.offer(msg);
        });
    }

    /// Drains the truth topic (hosts that subscribe to it).
    pub fn drain_truth(&mut self, sub: &Subscriber<SimTruth>) {
        sub.drain(MAX_READS_PER_TICK, |msg| {
            self.truth.offer(msg);
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_go1::poses::{state, STANDING_LEG};
    use gaitd_ipc::{Ipc, Publisher};

    fn publish(p: &mut Publisher<LowState>, seq: u64) {
        let mut s = state(0, STANDING_LEG);
        s.header.seq = seq;
        p.publish(&mut s).unwrap();
    }

    /// A second publisher (another session) is refused while the current one is live and
    /// followed, as a restart, once it is not; every drain counts what it refused.
    #[test]
    fn another_session_is_refused_while_the_current_one_is_live() {
        let prefix = format!("gaitd-host-receive-{}", std::process::id());
        let ipc = Ipc::new(&prefix, "receive-test").unwrap();
        let sub = ipc.subscriber::<LowState>().unwrap();
        let (mut a, mut b) = (ipc.publisher(0xa).unwrap(), ipc.publisher(0xb).unwrap());
        let mut r = Received::new();

        publish(&mut a, 1);
        assert!(r.drain_state(&sub, 10, false));
        assert_eq!(r.state.seq.last(), Some((0xa, 1)));

        publish(&mut b, 1);
        assert!(!r.drain_state(&sub, 20, true));
        assert_eq!(r.state.rejects[RejectReason::ForeignSession as usize], 1);
        assert_eq!((r.stale_ticks, r.state_rx_ns, r.peer_restarts), (1, 10, 0));

        publish(&mut b, 2);
        assert!(r.drain_state(&sub, 30, false));
        assert_eq!(r.state.seq.last(), Some((0xb, 2)));
        assert_eq!(
            r.drained,
            Drained {
                fresh: true,
                new_session: true
            }
        );
        assert_eq!((r.stale_ticks, r.state_rx_ns, r.peer_restarts), (0, 30, 1));

        // A, back, is now the foreign one; nothing else was counted.
        publish(&mut a, 2);
        assert!(!r.drain_state(&sub, 40, true));
        let mut want = [0; NUM_REJECT_REASONS];
        want[RejectReason::ForeignSession as usize] = 2;
        assert_eq!(r.rejects(), want);
    }
}
