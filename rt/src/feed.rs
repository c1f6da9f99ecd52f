//! The observers' feeds of an instance: `tribo/<instance>/telemetry`,
//! `tribo/<instance>/events` and `tribo/<instance>/weights`, iceoryx2 publish-subscribe, published by `tribod`'s writer
//! thread and read by `tribo-bridge` (or any local observer).
//!
//! A feed never holds its publisher back: a subscriber whose queue is full (one that does
//! not read, or one that died) misses the sample, and [`FeedPublisher::publish`] says how
//! many subscribers missed it, so the daemon counts what it dropped. Unlike the loop's
//! own services, a feed does not overwrite the oldest sample (which nobody could count).

use core::fmt::Debug;

use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use tribo_protocol::{EventSample, ServiceNames, TelemetrySample, WeightsSample};

use crate::ipc::{IpcError, OpenError, node, protocol_verifier, service_name};

/// Samples a feed's subscriber queue holds: 2.5 s of telemetry at 100 Hz, 0.25 s at 1 kHz
/// (the bridge reads its feeds every 2 ms).
pub const FEED_BUFFER: usize = 256;

/// Subscribers a feed serves at once (bridges, recorders, a test's reader).
pub const FEED_SUBSCRIBERS: usize = 8;

/// Which feed of the instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feed {
    /// [`TelemetrySample`]s.
    Telemetry,
    /// [`EventSample`]s.
    Events,
    /// [`WeightsSample`]s.
    Weights,
}

impl Feed {
    fn service(self, instance: &str) -> Result<String, OpenError> {
        let names = ServiceNames::new(instance)?;
        Ok(match self {
            Self::Telemetry => names.telemetry,
            Self::Events => names.events,
            Self::Weights => names.weights,
        })
    }
}

/// What one [`FeedPublisher::publish`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Delivery {
    /// Subscribers that got the sample.
    pub delivered: usize,
    /// Subscribers that missed it (a full queue).
    pub dropped: usize,
}

fn open<T: Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<PortFactory<ipc::Service, T, ()>, OpenError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .max_publishers(2)
        .max_subscribers(FEED_SUBSCRIBERS)
        .subscriber_max_buffer_size(FEED_BUFFER)
        .history_size(0)
        .enable_safe_overflow(false)
        .open_or_create_with_attributes(&protocol_verifier())
        .map_err(|e| OpenError::Service {
            service: name.to_owned(),
            reason: format!("{e:?}"),
        })
}

/// The daemon's side of one feed.
pub struct FeedPublisher<T: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<ipc::Service, T, ()>,
    service: PortFactory<ipc::Service, T, ()>,
    name: String,
    _node: Node<ipc::Service>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> FeedPublisher<T> {
    fn open(instance: &str, feed: Feed) -> Result<Self, OpenError> {
        let name = feed.service(instance)?;
        let node = node("tribod-feed")?;
        let service = open::<T>(&node, &name)?;
        let publisher = service
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| OpenError::Port {
                service: name.clone(),
                port: "publisher",
                reason: format!("{e:?}"),
            })?;
        Ok(Self {
            publisher,
            service,
            name,
            _node: node,
        })
    }

    /// Subscribers connected now.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Publishes `value` without ever waiting; says who got it and who missed it.
    pub fn publish(&self, value: T) -> Result<Delivery, IpcError> {
        let subscribers = self.subscribers();
        let err = |e: &dyn Debug| IpcError::Send {
            service: self.name.clone(),
            reason: format!("{e:?}"),
        };
        let sample = self.publisher.loan_uninit().map_err(|e| err(&e))?;
        let delivered = sample.write_payload(value).send().map_err(|e| err(&e))?;
        Ok(Delivery {
            delivered,
            dropped: subscribers.saturating_sub(delivered),
        })
    }
}

impl FeedPublisher<TelemetrySample> {
    /// Opens (or creates) `tribo/<instance>/telemetry` for publishing.
    pub fn telemetry(instance: &str) -> Result<Self, OpenError> {
        Self::open(instance, Feed::Telemetry)
    }
}

impl FeedPublisher<EventSample> {
    /// Opens (or creates) `tribo/<instance>/events` for publishing.
    pub fn events(instance: &str) -> Result<Self, OpenError> {
        Self::open(instance, Feed::Events)
    }
}

impl FeedPublisher<WeightsSample> {
    /// Opens (or creates) `tribo/<instance>/weights` for publishing.
    pub fn weights(instance: &str) -> Result<Self, OpenError> {
        Self::open(instance, Feed::Weights)
    }
}

/// An observer's side of one feed.
pub struct FeedSubscriber<T: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    name: String,
    _service: PortFactory<ipc::Service, T, ()>,
    _node: Node<ipc::Service>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> FeedSubscriber<T> {
    /// Subscribes to `feed` of `instance` (creating the service when no daemon has yet).
    pub fn open(instance: &str, feed: Feed, node_name: &str) -> Result<Self, OpenError> {
        let name = feed.service(instance)?;
        let node = node(node_name)?;
        let service = open::<T>(&node, &name)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(FEED_BUFFER)
            .create()
            .map_err(|e| OpenError::Port {
                service: name.clone(),
                port: "subscriber",
                reason: format!("{e:?}"),
            })?;
        Ok(Self {
            subscriber,
            name,
            _service: service,
            _node: node,
        })
    }

    /// The oldest unread sample, if any.
    pub fn receive(&self) -> Result<Option<T>, IpcError> {
        self.subscriber
            .receive()
            .map(|s| s.map(|s| *s))
            .map_err(|e| IpcError::Receive {
                service: self.name.clone(),
                reason: format!("{e:?}"),
            })
    }
}
