//! Inter-process transport: iceoryx2 publish–subscribe in shared memory, one event service
//! per stage for blocking waits (notes §1).
//!
//! Every process of a session creates one node with the session's own iceoryx2 prefix (its
//! "domain"), so two sessions on one machine never see each other's services, and its
//! services are named below the session id for the `iox2` tool. Publishers allocate
//! statically at the topic's largest payload (no re-allocation, which could lose samples of
//! a crashed sender), with safe overflow: a subscriber that falls behind loses its oldest
//! sample, a producer never blocks on a dead consumer.

use std::marker::PhantomData;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::{Element, Header, TransportError};
use crate::pipeline::messages::StageId;
use crate::pipeline::services::{
    BORROWED_SAMPLES, LOANED_SAMPLES, MAX_PUBLISHERS, SUBSCRIBER_BUFFER, TopicSpec,
};

fn ipc_err(what: impl Into<String>, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Ipc {
        what: what.into(),
        detail: format!("{e:?}"),
    }
}

/// The iceoryx2 configuration of a session: the global defaults with the session's prefix.
pub fn session_config(prefix: &str) -> Result<Config, TransportError> {
    let mut config = Config::global_config().clone();
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| ipc_err(format!("session prefix {prefix:?}"), e))?;
    Ok(config)
}

/// Removes what dead processes of the session's domain left behind (nodes, their ports).
/// Returns the number of dead nodes cleaned.
pub fn cleanup_dead_nodes(config: &Config) -> Result<usize, TransportError> {
    let mut cleaned = 0usize;
    Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc_err("listing the session's nodes", e))?;
    Ok(cleaned)
}

/// One process's node in the session's domain.
pub struct IpcBus {
    node: Node<ipc::Service>,
    session: String,
}

impl IpcBus {
    /// Creates the node `name` in the domain `prefix`, reaping dead peers first.
    pub fn new(prefix: &str, session: &str, name: &str) -> Result<Self, TransportError> {
        let config = session_config(prefix)?;
        let node_name =
            NodeName::new(name).map_err(|e| ipc_err(format!("node name {name:?}"), e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .create::<ipc::Service>()
            .map_err(|e| ipc_err(format!("creating node {name}"), e))?;
        // A restarted stage reaps the process it replaces (notes §1, "Crashes").
        let _ = node.try_cleanup_dead_nodes();
        Ok(Self {
            node,
            session: session.to_owned(),
        })
    }

    /// The node (e.g. for `wait` on termination requests).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    fn service_name(&self, topic: &str) -> Result<ServiceName, TransportError> {
        let full = format!("fluorotrack/{}/{topic}", self.session);
        ServiceName::new(&full).map_err(|e| ipc_err(format!("service name {full}"), e))
    }

    fn open_pubsub<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [E], H>,
        TransportError,
    > {
        let name = self.service_name(&topic.name)?;
        // Bounded retries: a service being created or cleaned by a peer at this instant
        // reports a transient state (notes §1, "Recommended startup").
        let mut last = None;
        for attempt in 0..20 {
            match self
                .node
                .service_builder(&name)
                .publish_subscribe::<[E]>()
                .user_header::<H>()
                .max_publishers(MAX_PUBLISHERS)
                .max_subscribers(topic.max_subscribers())
                .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
                .subscriber_max_borrowed_samples(BORROWED_SAMPLES)
                .history_size(topic.history)
                .enable_safe_overflow(true)
                .open_or_create()
            {
                Ok(s) => return Ok(s),
                Err(e) => {
                    last = Some(format!("{e:?}"));
                    std::thread::sleep(Duration::from_millis(10 * (attempt + 1)));
                }
            }
        }
        Err(ipc_err(
            format!("opening service {}", name.as_str()),
            last.unwrap_or_default(),
        ))
    }

    fn open_event(
        &self,
        stage: StageId,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, TransportError>
    {
        let name = self.service_name(&format!("wake/{}", stage.name()))?;
        let mut last = None;
        for attempt in 0..20 {
            match self
                .node
                .service_builder(&name)
                .event()
                .max_notifiers(16)
                .max_listeners(2)
                .open_or_create()
            {
                Ok(s) => return Ok(s),
                Err(e) => {
                    last = Some(format!("{e:?}"));
                    std::thread::sleep(Duration::from_millis(10 * (attempt + 1)));
                }
            }
        }
        Err(ipc_err(
            format!("opening event service {}", name.as_str()),
            last.unwrap_or_default(),
        ))
    }

    /// A publisher on `topic`, with notifiers for the stages it wakes.
    pub fn publisher<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
    ) -> Result<IpcPublisher<H, E>, TransportError> {
        let service = self.open_pubsub::<H, E>(topic)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(topic.max_len.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(LOANED_SAMPLES)
            .create()
            .map_err(|e| ipc_err(format!("publisher on {}", topic.name), e))?;
        let notifiers = topic
            .wakes
            .iter()
            .map(|&s| {
                self.open_event(s)?
                    .notifier_builder()
                    .create()
                    .map_err(|e| ipc_err(format!("notifier for {}", s.name()), e))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(IpcPublisher {
            topic: topic.name.clone(),
            subscribers: topic.subscribers.len(),
            max_len: topic.max_len,
            publisher,
            notifiers,
            _types: PhantomData,
        })
    }

    /// `stage`'s subscriber on `topic` (asks for the topic's history: a restarted stage
    /// gets the last poses).
    pub fn subscriber<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
        stage: StageId,
    ) -> Result<IpcSubscriber<H, E>, TransportError> {
        self.subscriber_named(topic, stage.name())
    }

    /// A subscriber on `topic` for `who` (a stage's name, or the monitor's).
    pub fn subscriber_named<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
        who: &str,
    ) -> Result<IpcSubscriber<H, E>, TransportError> {
        let service = self.open_pubsub::<H, E>(topic)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .history_request(topic.history)
            .create()
            .map_err(|e| ipc_err(format!("subscriber of {who} on {}", topic.name), e))?;
        Ok(IpcSubscriber {
            topic: topic.name.clone(),
            subscriber,
        })
    }

    /// `stage`'s inbox: a listener on its wake service.
    pub fn inbox(&self, stage: StageId) -> Result<IpcInbox, TransportError> {
        let listener = self
            .open_event(stage)?
            .listener_builder()
            .create()
            .map_err(|e| ipc_err(format!("listener of {}", stage.name()), e))?;
        Ok(IpcInbox { listener })
    }
}

/// See [`super::Publisher`].
pub struct IpcPublisher<H: Header, E: Element> {
    topic: String,
    /// Subscribers the topic is meant to reach (a send reaching fewer is logged).
    subscribers: usize,
    max_len: usize,
    publisher: Publisher<ipc::Service, [E], H>,
    notifiers: Vec<Notifier<ipc::Service>>,
    _types: PhantomData<(H, E)>,
}

impl<H: Header, E: Element> IpcPublisher<H, E> {
    pub(super) fn update_connections(&self) -> Result<(), TransportError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher
            .update_connections()
            .map_err(|e| ipc_err(format!("connecting subscribers of {}", self.topic), e))
    }

    pub(super) fn send_with(
        &mut self,
        len: usize,
        fill: impl FnOnce(&mut [E]) -> H,
    ) -> Result<(), TransportError> {
        if len > self.max_len {
            return Err(TransportError::TooLong {
                topic: self.topic.clone(),
                len,
                max: self.max_len,
            });
        }
        let mut sample = self
            .publisher
            .loan_slice(len)
            .map_err(|e| ipc_err(format!("loaning a sample on {}", self.topic), e))?;
        let header = fill(sample.payload_mut());
        *sample.user_header_mut() = header;
        let delivered = sample
            .send()
            .map_err(|e| ipc_err(format!("sending on {}", self.topic), e))?;
        if delivered < self.subscribers {
            tracing::debug!(
                "{}: delivered to {delivered} of {} subscribers",
                self.topic,
                self.subscribers
            );
        }
        for n in &self.notifiers {
            // A stage that is down is restarted by the supervisor and drains its queue then.
            if let Err(e) = n.notify() {
                tracing::debug!("{}: waking a subscriber failed: {e:?}", self.topic);
            }
        }
        Ok(())
    }
}

/// See [`super::Subscriber`].
pub struct IpcSubscriber<H: Header, E: Element> {
    topic: String,
    subscriber: Subscriber<ipc::Service, [E], H>,
}

impl<H: Header, E: Element> IpcSubscriber<H, E> {
    pub(super) fn try_recv<R>(
        &mut self,
        f: impl FnOnce(&H, &[E]) -> R,
    ) -> Result<Option<R>, TransportError> {
        let sample = self
            .subscriber
            .receive()
            .map_err(|e| ipc_err(format!("receiving on {}", self.topic), e))?;
        Ok(sample.map(|s| f(s.user_header(), s.payload())))
    }
}

/// See [`super::Inbox`].
pub struct IpcInbox {
    listener: Listener<ipc::Service>,
}

impl IpcInbox {
    pub(super) fn wait(&mut self, timeout: Duration) -> Result<bool, TransportError> {
        let mut woken = false;
        match self.listener.timed_wait(|_| woken = true, timeout) {
            Ok(_) => {}
            // SIGTERM/SIGINT: the stage's stop flag is set, its loop ends cleanly next.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => return Ok(false),
            Err(e) => return Err(ipc_err("waiting for work", e)),
        }
        // Collapse a burst of wakes into one round of draining.
        let _ = self.listener.try_wait(|_| woken = true);
        Ok(woken)
    }
}
