//! Opening tribo's iceoryx2 services and the ports one side needs.
//!
//! The plant calls [`PlantEndpoint::open_plant`], the daemon [`DaemonEndpoint::open_daemon`];
//! services are opened or created with one set of settings, so start order does not matter. Ports are created in
//! the order that makes the start-up handshake safe: the wake-up listener before the
//! subscriber, so a peer that sees our subscriber can be sure its notification reaches us.

use core::fmt::Debug;
use core::time::Duration;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{DegradationAction, DegradationCause, DegradationInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeVerifier};
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use tribo_protocol::{
    ActuatorSample, InvalidInstance, PROTOCOL_ATTRIBUTE, PROTOCOL_VERSION, Pattern, SensorSample,
    ServiceNames,
};

/// The iceoryx2 config tribo's nodes use: the global one without iceoryx2's automatic
/// dead-node cleanup (on node creation and destruction and on service open), which can
/// hang on a segment a process died creating. [`crate::cleanup::remove_stale`] does that cleanup at
/// start-up instead, with a deadline.
///
/// Its creation timeout is 5 s, not 1 s: a port that opens a connection its peer is still
/// creating waits that long for it, and when the wait runs out iceoryx2 0.10 only warns
/// (its default degradation handler) and does not try that connection again until the
/// peer's port list changes, so every sample is lost from then on
/// ([`Endpoint::log_failed_connections`] names it). On a host without RT throttling
/// (`kernel.sched_rt_runtime_us` equal to its period, or -1), a loop spinning at
/// SCHED_FIFO holds its CPU for as long as it spins (the supervision tests' stuck model
/// does, 1.5 to about 3 s), and a process starting beside it can be held off that CPU
/// mid-creation as long: a rare start-up wedge (a sample 0 that never arrives) was seen on
/// such a host, and this is its likely cause.
pub fn node_config() -> Config {
    let mut config = Config::global_config().clone();
    config.global.creation_timeout = Duration::from_secs(5);
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    config.global.service.cleanup_dead_nodes_on_open = false;
    config
}

/// [`Endpoint::log_failed_connections`]' bits: our samples to the peer's subscriber ...
const OUTBOUND: u8 = 1;
/// ... and the peer's samples to ours.
const INBOUND: u8 = 2;

/// Samples a subscriber can hold before the oldest is dropped.
const SUBSCRIBER_BUFFER: usize = 8;

/// Why the services of an instance could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The instance prefix cannot name services.
    #[error(transparent)]
    InvalidInstance(#[from] InvalidInstance),
    /// The iceoryx2 node could not be created (shared memory or permissions).
    #[error("cannot create the iceoryx2 node {node:?}: {reason}")]
    Node {
        /// Node name.
        node: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// The service exists but was created by a peer speaking another protocol version.
    #[error(
        "protocol mismatch on service {service:?}: this build speaks tribo protocol {ours}, the peer that created the service speaks {theirs}; rebuild both sides from one tribo-protocol"
    )]
    ProtocolMismatch {
        /// Service name.
        service: String,
        /// This build's [`PROTOCOL_VERSION`].
        ours: u32,
        /// What the service says, or a description when it cannot be read.
        theirs: String,
    },
    /// The service could not be opened or created for another reason.
    #[error("cannot open or create service {service:?}: {reason}")]
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create the {port} port on service {service:?}: {reason}")]
    Port {
        /// Service name.
        service: String,
        /// Which port.
        port: &'static str,
        /// iceoryx2's reason.
        reason: String,
    },
}

/// A failure while exchanging samples.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// Loaning or sending a sample failed.
    #[error("cannot send on {service:?}: {reason}")]
    Send {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// Receiving failed.
    #[error("cannot receive on {service:?}: {reason}")]
    Receive {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// Waiting for a wake-up failed.
    #[error("cannot wait on {service:?}: {reason}")]
    Wait {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        reason: String,
    },
}

/// Everything one side needs: publisher of `Out`, subscriber of `In`, and the two wake-up
/// ports used in lockstep.
pub struct Endpoint<Out: Debug + ZeroCopySend + 'static, In: Debug + ZeroCopySend + 'static> {
    out_service: PortFactory<ipc::Service, Out, ()>,
    out_name: String,
    in_name: String,
    publisher: Publisher<ipc::Service, Out, ()>,
    subscriber: Subscriber<ipc::Service, In, ()>,
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
    /// The listener's descriptor, for [`Endpoint::wait_until`]'s high-resolution timeout.
    listener_fd: i32,
    /// The connections iceoryx2 could not make or found corrupted ([`OUTBOUND`],
    /// [`INBOUND`] bits), set by the ports' degradation handlers.
    degraded: Arc<AtomicU8>,
    // Dropped last: every port above borrows resources the node owns.
    _node: Node<ipc::Service>,
}

/// What [`Endpoint::drain`] took: the oldest unread sample, the newest, and how many it
/// consumed besides the newest (the oldest among them when there were two or more).
#[derive(Debug, Clone, Copy)]
pub struct Drained<In> {
    /// The oldest unread sample.
    pub oldest: In,
    /// The newest: the one to answer.
    pub newest: In,
    /// Samples overtaken by the newest.
    pub skipped: u64,
}

/// The plant's endpoint.
pub type PlantEndpoint = Endpoint<SensorSample, ActuatorSample>;
/// The daemon's endpoint.
pub type DaemonEndpoint = Endpoint<ActuatorSample, SensorSample>;

impl PlantEndpoint {
    /// Opens (or creates) the services of `instance` for the plant side.
    pub fn open_plant(instance: &str) -> Result<Self, OpenError> {
        let names = ServiceNames::new(instance)?;
        Self::open(
            "tribo-plant",
            (&names.sensor, &names.sensor_ready),
            (&names.actuator, &names.actuator_ready),
        )
    }
}

impl DaemonEndpoint {
    /// Opens (or creates) the services of `instance` for the daemon side.
    pub fn open_daemon(instance: &str) -> Result<Self, OpenError> {
        let names = ServiceNames::new(instance)?;
        Self::open(
            "tribod",
            (&names.actuator, &names.actuator_ready),
            (&names.sensor, &names.sensor_ready),
        )
    }
}

fn protocol_key() -> AttributeKey {
    AttributeKey::new(PROTOCOL_ATTRIBUTE.as_bytes()).expect("the attribute key is a valid name")
}

/// The attribute requirement every tribo service is opened with.
pub(crate) fn protocol_verifier() -> AttributeVerifier {
    let value = PROTOCOL_VERSION.to_string();
    AttributeVerifier::new()
        .require(
            &protocol_key(),
            &value
                .as_str()
                .try_into()
                .expect("a version number is a valid value"),
        )
        .expect("one attribute fits")
}

/// A node named `name` with tribo's settings ([`node_config`]; signals are tribo's own).
pub(crate) fn node(name: &str) -> Result<Node<ipc::Service>, OpenError> {
    // iceoryx2 warns on every start that no config file exists, which is the normal case
    // here; IOX2_LOG_LEVEL still selects its level explicitly.
    set_log_level_from_env_or(LogLevel::Error);
    let err = |e: &dyn Debug| OpenError::Node {
        node: name.to_owned(),
        reason: format!("{e:?}"),
    };
    NodeBuilder::new()
        .config(&node_config())
        .name(&NodeName::new(name).map_err(|e| err(&e))?)
        // tribo handles SIGINT/SIGTERM itself, so a stop is always a clean one.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| err(&e))
}

pub(crate) fn service_name(name: &str) -> Result<ServiceName, OpenError> {
    ServiceName::new(name).map_err(|e| OpenError::Service {
        service: name.to_owned(),
        reason: format!("{e:?}"),
    })
}

impl<Out: Debug + ZeroCopySend + 'static, In: Debug + ZeroCopySend + 'static> Endpoint<Out, In> {
    fn open(node_name: &str, out: (&str, &str), inp: (&str, &str)) -> Result<Self, OpenError> {
        let node = node(node_name)?;

        let out_service = open_pubsub::<Out>(&node, out.0)?;
        let in_service = open_pubsub::<In>(&node, inp.0)?;
        let out_event = open_event(&node, out.1)?;
        let in_event = open_event(&node, inp.1)?;

        let port_err = |service: &str, port: &'static str| {
            let service = service.to_owned();
            move |e: &dyn Debug| OpenError::Port {
                service,
                port,
                reason: format!("{e:?}"),
            }
        };
        // iceoryx2 0.10 only warns of a connection it could not make (and tribo keeps its
        // log at errors) and does not try it again until the peer's ports change: recorded
        // here, for a side that gives up on a silent peer to say so.
        let degraded = Arc::new(AtomicU8::new(0));
        let on_degraded = |bit: u8| {
            let degraded = Arc::clone(&degraded);
            move |_: DegradationCause, _: &DegradationInfo| {
                degraded.fetch_or(bit, Ordering::Relaxed);
                DegradationAction::Warn
            }
        };
        let listener = in_event
            .listener_builder()
            .create()
            .map_err(|e| port_err(inp.1, "listener")(&e))?;
        let subscriber = in_service
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .set_degradation_handler(on_degraded(INBOUND))
            .create()
            .map_err(|e| port_err(inp.0, "subscriber")(&e))?;
        let publisher = out_service
            .publisher_builder()
            .set_degradation_handler(on_degraded(OUTBOUND))
            .create()
            .map_err(|e| port_err(out.0, "publisher")(&e))?;
        let notifier = out_event
            .notifier_builder()
            .create()
            .map_err(|e| port_err(out.1, "notifier")(&e))?;

        // SAFETY: the descriptor is the listener's, owned by it and valid while it lives; the
        // endpoint holds both and only polls it.
        #[allow(unsafe_code)]
        let listener_fd = unsafe { listener.file_descriptor().native_handle() };
        Ok(Self {
            listener_fd,
            out_service,
            out_name: out.0.to_owned(),
            in_name: inp.0.to_owned(),
            publisher,
            subscriber,
            notifier,
            listener,
            degraded,
            _node: node,
        })
    }

    /// Logs the connections to the peer iceoryx2 could not make, or found corrupted,
    /// since the endpoint opened (nothing when there are none). A sample on such a
    /// connection is lost, and iceoryx2 0.10 does not try it again until the peer's ports
    /// change: for a side that gives up on a silent peer to name the likely cause.
    pub fn log_failed_connections(&self) {
        if let Some(failed) = self.failed_connections() {
            tracing::error!("{failed}: samples on it are lost");
        }
    }

    /// [`Endpoint::log_failed_connections`]' connections, in words (`None`: none).
    fn failed_connections(&self) -> Option<String> {
        let bits = self.degraded.load(Ordering::Relaxed);
        let mut failed = Vec::new();
        if bits & OUTBOUND != 0 {
            failed.push(format!("to the peer's subscriber of {}", self.out_name));
        }
        if bits & INBOUND != 0 {
            failed.push(format!("from the peer's publisher of {}", self.in_name));
        }
        (!failed.is_empty()).then(|| {
            format!(
                "iceoryx2 could not connect (or found corrupted) the connection {}",
                failed.join(" and ")
            )
        })
    }

    /// True once the peer's subscriber to our samples exists (and so, by the port order of
    /// the endpoint, its wake-up listener too).
    pub fn peer_connected(&self) -> bool {
        self.out_service.dynamic_config().number_of_subscribers() > 0
    }

    /// Publishes one sample (zero-copy: written straight into shared memory). What it
    /// allocates is iceoryx2's (see [`crate::audit`]).
    pub fn send(&self, value: Out) -> Result<(), IpcError> {
        let err = |e: &dyn Debug| IpcError::Send {
            service: self.out_name.clone(),
            reason: format!("{e:?}"),
        };
        let sent = crate::audit::in_ipc(|| {
            let sample = self.publisher.loan_uninit()?;
            sample.write_payload(value).send().map(|_| ())
        });
        sent.map_err(|e| err(&e))
    }

    /// Wakes the peer if it waits in [`Endpoint::wait`]. A listener created after this
    /// notifier is connected inside the next call, which then allocates: counted as
    /// iceoryx2's (see [`crate::audit`]).
    pub fn notify(&self) -> Result<(), IpcError> {
        crate::audit::in_ipc(|| self.notifier.notify())
            .map(|_| ())
            .map_err(|e| IpcError::Send {
                service: self.out_name.clone(),
                reason: format!("{e:?}"),
            })
    }

    /// The oldest unread sample, if any.
    pub fn receive(&self) -> Result<Option<In>, IpcError>
    where
        In: Copy,
    {
        // A peer's port that appeared since is connected inside this call.
        match crate::audit::in_ipc(|| self.subscriber.receive().map(|s| s.map(|s| *s))) {
            Ok(sample) => Ok(sample),
            Err(e) => Err(IpcError::Receive {
                service: self.in_name.clone(),
                reason: format!("{e:?}"),
            }),
        }
    }

    /// The newest unread sample, if any; older unread samples are consumed and counted in
    /// `skipped`.
    pub fn receive_latest(&self, skipped: &mut u64) -> Result<Option<In>, IpcError>
    where
        In: Copy,
    {
        Ok(self.drain()?.map(|d| {
            *skipped += d.skipped;
            d.newest
        }))
    }

    /// Every unread sample, consumed: the oldest, the newest and how many between (`None`
    /// when there was none).
    pub fn drain(&self) -> Result<Option<Drained<In>>, IpcError>
    where
        In: Copy,
    {
        let Some(oldest) = self.receive()? else {
            return Ok(None);
        };
        let mut drained = Drained {
            oldest,
            newest: oldest,
            skipped: 0,
        };
        while let Some(sample) = self.receive()? {
            drained.newest = sample;
            drained.skipped += 1;
        }
        Ok(Some(drained))
    }

    /// Blocks until the peer notifies, `CLOCK_MONOTONIC` reaches `deadline_ns` or a signal
    /// arrives, to the microsecond: a deadline on a timer, where [`Endpoint::wait`]'s
    /// timeout is a socket's, as coarse as the kernel's tick. Spurious returns are
    /// possible: callers re-check [`Endpoint::receive`]. No allocation.
    pub fn wait_until(&self, deadline_ns: u64) -> Result<(), IpcError> {
        let err = |reason: String| IpcError::Wait {
            service: self.in_name.clone(),
            reason,
        };
        if crate::clock::readable_before(self.listener_fd, deadline_ns)
            .map_err(|e| err(e.to_string()))?
        {
            // The notifications are consumed; the samples are read by the caller.
            match self.listener.try_wait(|_| {}) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(err(format!("{e:?}"))),
            }
        }
        Ok(())
    }

    /// Blocks until the peer notifies, `timeout` passes or a signal arrives. Spurious returns
    /// are possible: callers re-check [`Endpoint::receive`] (and their stop flags).
    pub fn wait(&self, timeout: Duration) -> Result<(), IpcError> {
        match self.listener.timed_wait(|_| {}, timeout) {
            // A signal (SIGHUP for a reload, SIGTERM for a stop) ends the wait early; the
            // caller's loop sees what the handler set.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(IpcError::Wait {
                service: self.in_name.clone(),
                reason: format!("{e:?}"),
            }),
        }
    }
}

fn open_pubsub<T: Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<PortFactory<ipc::Service, T, ()>, OpenError> {
    let service = service_name(name)?;
    let builder = || {
        node.service_builder(&service)
            .publish_subscribe::<T>()
            .max_publishers(2)
            .max_subscribers(4)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .history_size(0)
            .enable_safe_overflow(true)
    };
    builder()
        .open_or_create_with_attributes(&protocol_verifier())
        .map_err(|e| {
            use iceoryx2::service::builder::publish_subscribe::{
                PublishSubscribeOpenError as O, PublishSubscribeOpenOrCreateError as E,
            };
            match e {
                E::PublishSubscribeOpenError(O::IncompatibleAttributes) => {
                    let theirs = builder()
                        .open()
                        .ok()
                        .and_then(|f| peer_version(f.attributes()))
                        .unwrap_or_else(|| "no or another version".to_owned());
                    mismatch(name, theirs)
                }
                E::PublishSubscribeOpenError(O::IncompatibleTypes) => mismatch(
                    name,
                    "a different sample layout (another version of tribo-protocol)".to_owned(),
                ),
                other => OpenError::Service {
                    service: name.to_owned(),
                    reason: format!("{other:?}"),
                },
            }
        })
}

fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, OpenError> {
    let service = service_name(name)?;
    node.service_builder(&service)
        .event()
        .max_listeners(4)
        .max_notifiers(4)
        .open_or_create_with_attributes(&protocol_verifier())
        .map_err(|e| {
            use iceoryx2::service::builder::event::{
                EventOpenError as O, EventOpenOrCreateError as E,
            };
            match e {
                E::EventOpenError(O::IncompatibleAttributes) => {
                    mismatch(name, "no or another version".to_owned())
                }
                other => OpenError::Service {
                    service: name.to_owned(),
                    reason: format!("{other:?}"),
                },
            }
        })
}

fn peer_version(attributes: &iceoryx2::service::attribute::AttributeSet) -> Option<String> {
    attributes
        .key_value(&protocol_key(), 0)
        .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned())
}

fn mismatch(service: &str, theirs: String) -> OpenError {
    OpenError::ProtocolMismatch {
        service: service.to_owned(),
        ours: PROTOCOL_VERSION,
        theirs,
    }
}

/// The services of `instance` that exist right now (any process may own them). Empty when
/// nothing of the instance is left in shared memory.
pub fn existing_services(instance: &str) -> Result<Vec<String>, OpenError> {
    use iceoryx2::service::Service as _;
    let names = ServiceNames::new(instance)?;
    let config = iceoryx2::config::Config::global_config();
    let mut found = Vec::new();
    for (name, pattern) in names.all() {
        let exists = ipc::Service::does_exist(&service_name(name)?, config, messaging(pattern))
            .map_err(|e| OpenError::Service {
                service: name.to_owned(),
                reason: format!("{e:?}"),
            })?;
        if exists {
            found.push(name.to_owned());
        }
    }
    Ok(found)
}

/// iceoryx2's name for a [`Pattern`].
pub(crate) fn messaging(
    pattern: Pattern,
) -> iceoryx2::service::messaging_pattern::MessagingPattern {
    use iceoryx2::service::messaging_pattern::MessagingPattern as M;
    match pattern {
        Pattern::PublishSubscribe => M::PublishSubscribe,
        Pattern::Event => M::Event,
        Pattern::RequestResponse => M::RequestResponse,
    }
}
