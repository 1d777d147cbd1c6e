//! iceoryx2 transport for the gaitd schema: one service per message topic, created with the
//! schema version and layout hash as service attributes, so a process built against another
//! schema gets a clear error when it connects instead of reading garbage.
//!
//! Ports are not `Send` (an iceoryx2 property): create them on the thread that uses them.
//!
//! # No allocation per tick
//!
//! A control loop's per-tick calls — [`Publisher::publish`] / [`Publisher::send_raw`],
//! [`Notifier::notify`], [`Subscriber::try_recv`], [`Listener::drain`] / [`Listener::wait`] —
//! do not allocate once warm (the first few calls fill free lists; connecting a new peer may
//! still allocate). With plain `ipc::Service` every publish allocated and freed one `Rc`
//! (iceoryx2 wraps each loaned sample in one); the ports here use [`RtService`], the same
//! service with a recycled handle, so publishing does not. The details, naming the iceoryx2
//! functions involved, are in [`rt_service`]. The test `tests/no_alloc.rs` counts allocations.

use std::fmt;
use std::time::Duration;

use gaitd_rt::monotonic_ns;

use gaitd_schema::{Message, MessageKind, SCHEMA_LAYOUT_HASH, SCHEMA_VERSION};
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::AttributeVerifier;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;

pub use iceoryx2;

pub mod rt_service;
pub use rt_service::RtService;

/// The default service-name prefix; tests and parallel set-ups pick their own.
pub const DEFAULT_PREFIX: &str = "gaitd";
/// Environment variable that overrides the prefix for every gaitd process.
pub const PREFIX_ENV: &str = "GAITD_SERVICE_PREFIX";

const ATTR_VERSION: &str = "gaitd.schema_version";
const ATTR_LAYOUT: &str = "gaitd.layout_hash";

/// A message channel and its quality of service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// Robot → controller.
    LowState,
    /// Controller → robot.
    LowCmd,
    /// Operator → controller.
    Operator,
    /// Simulator → evaluation only.
    Truth,
    /// Controller → profilers.
    Telemetry,
}

impl Topic {
    /// The topic that carries messages of `kind`: each message type has exactly one.
    pub const fn of(kind: MessageKind) -> Topic {
        match kind {
            MessageKind::LowState => Topic::LowState,
            MessageKind::LowCmd => Topic::LowCmd,
            MessageKind::OperatorCmd => Topic::Operator,
            MessageKind::SimTruth => Topic::Truth,
            MessageKind::Telemetry => Topic::Telemetry,
        }
    }

    pub const fn name(self) -> &'static str {
        match self {
            Topic::LowState => "low_state",
            Topic::LowCmd => "low_cmd",
            Topic::Operator => "operator",
            Topic::Truth => "truth",
            Topic::Telemetry => "telemetry",
        }
    }

    /// Samples a subscriber may queue. Control channels keep only the newest value (a stale
    /// state or command is worse than none); observers get a deep queue so they see every tick.
    const fn buffer(self) -> usize {
        match self {
            Topic::LowState | Topic::LowCmd | Topic::Operator => 1,
            Topic::Truth | Topic::Telemetry => 4096,
        }
    }
}

/// Wake-up events that pair with a topic: "a new message is there".
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// The robot published a LowState.
    State,
    /// The controller published a LowCmd.
    Cmd,
}

impl Wake {
    const fn name(self) -> &'static str {
        match self {
            Wake::State => "low_state.ready",
            Wake::Cmd => "low_cmd.ready",
        }
    }
}

#[derive(Debug)]
pub enum IpcError {
    /// The service exists but was made by a process with another schema.
    SchemaMismatch {
        service: String,
        detail: String,
    },
    /// Anything else iceoryx2 reported.
    Iceoryx {
        what: String,
        service: String,
        detail: String,
    },
    BadName {
        name: String,
        detail: String,
    },
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IpcError::SchemaMismatch { service, detail } => write!(
                f,
                "service '{service}' speaks another schema than this build (schema version {SCHEMA_VERSION}, \
                 layout hash {SCHEMA_LAYOUT_HASH:#018x}); rebuild both processes from the same source ({detail})"
            ),
            IpcError::Iceoryx { what, service, detail } => {
                write!(f, "{what} '{service}' failed: {detail}")
            }
            IpcError::BadName { name, detail } => write!(f, "invalid service name '{name}': {detail}"),
        }
    }
}

impl std::error::Error for IpcError {}

/// The `map_err` adapter for an iceoryx2 failure that is not a schema mismatch: `what` on
/// `service` failed, with iceoryx2's error as the detail. Building the closure costs nothing;
/// only an error formats (allocates), so the per-tick calls stay allocation-free.
fn iceoryx<'s, E: fmt::Debug>(what: &'static str, service: &'s str) -> impl FnOnce(E) -> IpcError + 's {
    move |e| IpcError::Iceoryx {
        what: what.into(),
        service: service.into(),
        detail: format!("{e:?}"),
    }
}

/// The `map_err` adapter for a node or service name iceoryx2 refuses.
fn bad_name<E: fmt::Debug>(name: &str) -> impl FnOnce(E) -> IpcError + '_ {
    move |e| IpcError::BadName {
        name: name.into(),
        detail: format!("{e:?}"),
    }
}

/// A process's connection: one iceoryx2 node and the service-name prefix.
pub struct Ipc {
    node: Node<RtService>,
    prefix: String,
}

/// The prefix from `GAITD_SERVICE_PREFIX`, or the default.
pub fn prefix_from_env() -> String {
    std::env::var(PREFIX_ENV).unwrap_or_else(|_| DEFAULT_PREFIX.to_string())
}

impl Ipc {
    /// Creates the node `node_name` and removes resources left by dead gaitd processes.
    /// iceoryx2's own signal handling is off: each binary installs its own.
    pub fn new(prefix: &str, node_name: &str) -> Result<Self, IpcError> {
        // iceoryx2 warns on stdout that it runs without a config file; keep its errors only
        // (IOX2_LOG_LEVEL still overrides).
        set_log_level_from_env_or(LogLevel::Error);
        let name = NodeName::new(node_name).map_err(bad_name(node_name))?;
        let node = NodeBuilder::new()
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<RtService>()
            .map_err(iceoryx("creating node", node_name))?;
        // A crashed peer leaves its ports registered; without this a restarted process could
        // find the publisher slots full.
        node.try_cleanup_dead_nodes();
        Ok(Ipc {
            node,
            prefix: prefix.to_string(),
        })
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The node; it speaks [`RtService`], which interoperates with `ipc::Service` peers.
    pub fn node(&self) -> &Node<RtService> {
        &self.node
    }

    fn service_name(&self, leaf: &str) -> Result<ServiceName, IpcError> {
        let full = format!("{}/{}", self.prefix, leaf);
        ServiceName::new(&full).map_err(bad_name(&full))
    }

    fn verifier() -> AttributeVerifier {
        AttributeVerifier::new()
            .require(
                &ATTR_VERSION.try_into().unwrap(),
                &SCHEMA_VERSION.to_string().as_str().try_into().unwrap(),
            )
            .and_then(|v| {
                v.require(
                    &ATTR_LAYOUT.try_into().unwrap(),
                    &format!("{SCHEMA_LAYOUT_HASH:016x}").as_str().try_into().unwrap(),
                )
            })
            .expect("static attribute keys and values are valid")
    }

    fn open_pubsub<M: Message + ZeroCopySend + fmt::Debug>(
        &self,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<RtService, M, ()>, IpcError>
    {
        let topic = Topic::of(M::KIND);
        let name = self.service_name(topic.name())?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<M>()
            .history_size(1)
            .subscriber_max_buffer_size(topic.buffer())
            .enable_safe_overflow(true)
            .max_publishers(4)
            .max_subscribers(16)
            .max_nodes(32)
            .open_or_create_with_attributes(&Self::verifier())
            .map_err(|e| pubsub_error(&name, e))
    }

    /// A publisher on `M`'s topic; it stamps every header with `session` and a sequence number.
    pub fn publisher<M: Message + ZeroCopySend + fmt::Debug>(
        &self,
        session: u64,
    ) -> Result<Publisher<M>, IpcError> {
        let topic = Topic::of(M::KIND);
        let service = self.open_pubsub::<M>()?;
        let port = service
            .publisher_builder()
            .create()
            .map_err(iceoryx("creating a publisher on", topic.name()))?;
        Ok(Publisher {
            port,
            session,
            seq: 0,
        })
    }

    /// A subscriber on `M`'s topic.
    pub fn subscriber<M: Message + ZeroCopySend + fmt::Debug>(&self) -> Result<Subscriber<M>, IpcError> {
        let topic = Topic::of(M::KIND);
        let service = self.open_pubsub::<M>()?;
        let port = service
            .subscriber_builder()
            .create()
            .map_err(iceoryx("creating a subscriber on", topic.name()))?;
        Ok(Subscriber { port })
    }

    fn open_event(
        &self,
        wake: Wake,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<RtService>, IpcError> {
        let name = self.service_name(wake.name())?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(8)
            .max_listeners(8)
            .max_nodes(32)
            .open_or_create_with_attributes(&Self::verifier())
            .map_err(|e| event_error(&name, e))
    }

    pub fn notifier(&self, wake: Wake) -> Result<Notifier, IpcError> {
        let port = self
            .open_event(wake)?
            .notifier_builder()
            .create()
            .map_err(iceoryx("creating a notifier on", wake.name()))?;
        Ok(Notifier { port })
    }

    pub fn listener(&self, wake: Wake) -> Result<Listener, IpcError> {
        let port = self
            .open_event(wake)?
            .listener_builder()
            .create()
            .map_err(iceoryx("creating a listener on", wake.name()))?;
        Ok(Listener { port })
    }
}

fn pubsub_error(name: &ServiceName, e: PublishSubscribeOpenOrCreateError) -> IpcError {
    use PublishSubscribeOpenError as O;
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            O::IncompatibleAttributes | O::IncompatibleTypes,
        ) => IpcError::SchemaMismatch {
            service: name.to_string(),
            detail: format!("{e:?}"),
        },
        other => iceoryx("opening service", &name.to_string())(other),
    }
}

fn event_error(name: &ServiceName, e: EventOpenOrCreateError) -> IpcError {
    match e {
        EventOpenOrCreateError::EventOpenError(EventOpenError::IncompatibleAttributes) => {
            IpcError::SchemaMismatch {
                service: name.to_string(),
                detail: format!("{e:?}"),
            }
        }
        other => iceoryx("opening event service", &name.to_string())(other),
    }
}

/// A session id for a new publisher process: unique per start (time and pid).
pub fn new_session_id() -> u64 {
    monotonic_ns() ^ ((std::process::id() as u64) << 48) | 1
}

pub struct Publisher<M: Message + ZeroCopySend + fmt::Debug> {
    port: iceoryx2::port::publisher::Publisher<RtService, M, ()>,
    session: u64,
    seq: u64,
}

impl<M: Message + ZeroCopySend + fmt::Debug> Publisher<M> {
    /// Stamps `msg`'s header (session, next sequence number, monotonic time) and sends it.
    /// Returns the sequence number used.
    pub fn publish(&mut self, msg: &mut M) -> Result<u64, IpcError> {
        msg.header_mut().stamp_ns = monotonic_ns();
        self.publish_stamped(msg)
    }

    /// Like [`Publisher::publish`], but keeps the stamp the caller set: a message made on
    /// one thread and published by another carries the time it was made.
    pub fn publish_stamped(&mut self, msg: &mut M) -> Result<u64, IpcError> {
        self.seq += 1;
        let h = msg.header_mut();
        h.session = self.session;
        h.seq = self.seq;
        self.send_raw(msg)?;
        Ok(self.seq)
    }

    /// Sends `msg` exactly as given (tests use it to inject malformed headers).
    pub fn send_raw(&self, msg: &M) -> Result<(), IpcError> {
        let sample = self
            .port
            .loan_uninit()
            .map_err(iceoryx("loaning a sample from", "publisher"))?;
        sample
            .write_payload(*msg)
            .send()
            .map_err(iceoryx("sending on", "publisher"))?;
        Ok(())
    }

    pub fn session(&self) -> u64 {
        self.session
    }

    pub fn last_seq(&self) -> u64 {
        self.seq
    }
}

pub struct Subscriber<M: Message + ZeroCopySend + fmt::Debug> {
    port: iceoryx2::port::subscriber::Subscriber<RtService, M, ()>,
}

/// The most samples one [`Subscriber::drain`] reads.
pub const MAX_DRAIN: usize = 16;

impl<M: Message + ZeroCopySend + fmt::Debug> Subscriber<M> {
    /// The next queued message, copied out of shared memory, or None.
    pub fn try_recv(&self) -> Result<Option<M>, IpcError> {
        let sample = self
            .port
            .receive()
            .map_err(iceoryx("receiving on", "subscriber"))?;
        Ok(sample.map(|s| *s))
    }

    /// Reads up to `max` (at most [`MAX_DRAIN`]) queued messages, each copied out and given to
    /// `f`, and returns how many. iceoryx2 serves a subscriber's publishers in a fixed order,
    /// so a publisher that refills its queue as fast as it is read would be read every time;
    /// holding each sample until the drain ends counts it against its publisher's borrow
    /// limit (2 per publisher), after which that publisher is passed over and the others are
    /// read. A receive error ends the drain. Allocates nothing.
    pub fn drain(&self, max: usize, mut f: impl FnMut(M)) -> usize {
        let mut held: heapless::Vec<_, MAX_DRAIN> = heapless::Vec::new();
        while held.len() < max.min(MAX_DRAIN) {
            let Ok(Some(sample)) = self.port.receive() else {
                break;
            };
            f(*sample);
            // Cannot fail: the loop stops at the capacity.
            let _ = held.push(sample);
        }
        held.len()
    }
}

pub struct Notifier {
    port: iceoryx2::port::notifier::Notifier<RtService>,
}

impl Notifier {
    pub fn notify(&self) -> Result<(), IpcError> {
        self.port
            .notify()
            .map(|_| ())
            .map_err(iceoryx("notifying", "event"))
    }
}

pub struct Listener {
    port: iceoryx2::port::listener::Listener<RtService>,
}

impl Listener {
    /// Waits up to `timeout` for at least one event; true if one arrived. Drains all pending.
    pub fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        let mut got = false;
        match self.port.timed_wait(|_| got = true, timeout) {
            Ok(_) => Ok(got),
            // A signal woke us: the caller checks its shutdown flag.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(got),
            Err(e) => Err(iceoryx("waiting on", "event")(e)),
        }
    }

    /// Drains pending events without blocking; true if there were any.
    pub fn drain(&self) -> Result<bool, IpcError> {
        let mut got = false;
        self.port
            .try_wait(|_| got = true)
            .map_err(iceoryx("polling", "event"))?;
        Ok(got)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::{LowState, Validate};

    fn prefix(test: &str) -> String {
        format!("gaitd-test-{}-{test}", std::process::id())
    }

    /// A publisher that refills its queue while it is being read takes at most its borrow
    /// limit of one drain: the other publisher's message is read too, whichever of the two
    /// iceoryx2 serves first.
    #[test]
    fn a_flooding_publisher_cannot_crowd_out_another() {
        for flood_first in [true, false] {
            let ipc = Ipc::new(&prefix(&format!("drain-{flood_first}")), "t").unwrap();
            let sub = ipc.subscriber::<LowState>().unwrap();
            let (mut flood, mut other) = if flood_first {
                let f = ipc.publisher::<LowState>(1).unwrap();
                (f, ipc.publisher::<LowState>(2).unwrap())
            } else {
                let o = ipc.publisher::<LowState>(2).unwrap();
                (ipc.publisher::<LowState>(1).unwrap(), o)
            };
            let mut m = LowState::empty(0);
            flood.publish(&mut m).unwrap();
            other.publish(&mut m).unwrap();
            let mut sessions = Vec::new();
            let n = sub.drain(MAX_DRAIN, |got| {
                sessions.push(got.header.session);
                if got.header.session == 1 {
                    flood.publish(&mut LowState::empty(0)).unwrap();
                }
            });
            assert_eq!(n, sessions.len());
            assert!(sessions.contains(&2), "flood first {flood_first}: {sessions:?}");
            assert!(sessions.iter().filter(|&&s| s == 1).count() <= 2, "{sessions:?}");
        }
    }

    #[test]
    fn messages_round_trip_with_stamped_headers() {
        let ipc = Ipc::new(&prefix("roundtrip"), "t").unwrap();
        let sub = ipc.subscriber::<LowState>().unwrap();
        let mut publ = ipc.publisher::<LowState>(42).unwrap();
        let mut m = LowState::empty(0);
        m.q = [0.0, 0.9, -1.8, 0.5, 0.9, -1.8, 0.0, 0.9, -1.8, 0.0, 0.9, -1.8];
        m.temperature_c = [25.0; gaitd_schema::NUM_JOINTS];
        let seq = publ.publish(&mut m).unwrap();
        let got = sub.try_recv().unwrap().expect("a sample");
        assert_eq!(got.q[3], 0.5);
        assert_eq!(got.header.seq, seq);
        assert_eq!(got.header.session, 42);
        assert!(got.header.stamp_ns > 0);
        got.validate().unwrap();
        // Latest-value semantics: two sends, one queued sample, the newer.
        m.q[3] = 0.6;
        publ.publish(&mut m).unwrap();
        m.q[3] = 0.7;
        publ.publish(&mut m).unwrap();
        assert_eq!(sub.try_recv().unwrap().unwrap().q[3], 0.7);
        assert!(sub.try_recv().unwrap().is_none());
    }

    #[test]
    fn a_service_of_another_schema_is_a_clear_error() {
        let p = prefix("mismatch");
        let ipc = Ipc::new(&p, "t").unwrap();
        // Somebody built against schema version 0 created the service first.
        let name = ServiceName::new(&format!("{p}/low_state")).unwrap();
        let spec = iceoryx2::service::attribute::AttributeSpecifier::new()
            .define(&ATTR_VERSION.try_into().unwrap(), &"0".try_into().unwrap())
            .unwrap()
            .define(
                &ATTR_LAYOUT.try_into().unwrap(),
                &"0000000000000000".try_into().unwrap(),
            )
            .unwrap();
        let _other = ipc
            .node()
            .service_builder(&name)
            .publish_subscribe::<LowState>()
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .create_with_attributes(&spec)
            .unwrap();
        let err = ipc.subscriber::<LowState>().err().expect("must fail");
        assert!(matches!(err, IpcError::SchemaMismatch { .. }), "{err:?}");
        assert!(err.to_string().contains("another schema"), "{err}");
    }

    #[test]
    fn a_different_payload_type_is_a_schema_mismatch() {
        let p = prefix("types");
        let ipc = Ipc::new(&p, "t").unwrap();
        let _state = ipc.subscriber::<LowState>().unwrap();
        // Opening the LowState service as if it carried LowCmd.
        let name = ServiceName::new(&format!("{p}/low_state")).unwrap();
        let r = ipc
            .node()
            .service_builder(&name)
            .publish_subscribe::<gaitd_schema::LowCmd>()
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .open_or_create_with_attributes(&Ipc::verifier());
        let Err(e) = r else {
            panic!("opening as another type must fail")
        };
        let err = pubsub_error(&name, e);
        assert!(matches!(err, IpcError::SchemaMismatch { .. }), "{err:?}");
    }

    /// Our ports use `RtService`; a peer on plain `ipc::Service` (as a simulator or tool that
    /// uses iceoryx2 directly would) talks to them both ways.
    #[test]
    fn plain_ipc_service_peers_interoperate() {
        let p = prefix("interop");
        let ipc = Ipc::new(&p, "t").unwrap();
        let plain = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let mut publ = ipc.publisher::<LowState>(5).unwrap();
        let service = plain
            .service_builder(&ServiceName::new(&format!("{p}/low_state")).unwrap())
            .publish_subscribe::<LowState>()
            .open_with_attributes(&Ipc::verifier())
            .unwrap();
        let plain_sub = service.subscriber_builder().create().unwrap();
        let mut m = LowState::empty(0);
        m.q[0] = 1.25;
        let seq = publ.publish(&mut m).unwrap();
        let got = plain_sub.receive().unwrap().expect("a sample");
        assert_eq!((got.q[0], got.header.seq, got.header.session), (1.25, seq, 5));

        let ours = ipc.subscriber::<LowState>().unwrap();
        let plain_pub = service.publisher_builder().create().unwrap();
        m.q[0] = 2.5;
        plain_pub.send_copy(m).unwrap();
        let mut last = None;
        while let Some(s) = ours.try_recv().unwrap() {
            last = Some(s);
        }
        assert_eq!(last.expect("a sample").q[0], 2.5);

        let listener = ipc.listener(Wake::State).unwrap();
        let events = plain
            .service_builder(&ServiceName::new(&format!("{p}/low_state.ready")).unwrap())
            .event()
            .open_with_attributes(&Ipc::verifier())
            .unwrap();
        events.notifier_builder().create().unwrap().notify().unwrap();
        assert!(listener.wait(Duration::from_secs(1)).unwrap());
    }

    #[test]
    fn events_wake_listeners() {
        let ipc = Ipc::new(&prefix("events"), "t").unwrap();
        let l = ipc.listener(Wake::State).unwrap();
        let n = ipc.notifier(Wake::State).unwrap();
        assert!(!l.drain().unwrap());
        n.notify().unwrap();
        assert!(l.wait(Duration::from_secs(1)).unwrap());
        assert!(!l.wait(Duration::from_millis(1)).unwrap());
    }
}
