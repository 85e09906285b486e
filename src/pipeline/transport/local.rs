//! In-process transport: stages as threads, crossbeam channels between them.
//!
//! Each (topic, subscriber) pair is a bounded channel of `Arc`ed messages (a frame is written
//! once and shared by its subscribers); when a subscriber's queue is full the publisher drops
//! the oldest message, as iceoryx2's safe overflow does. Each stage has a wake channel of
//! capacity one that every publisher feeding it signals. Topic history (a restarted process
//! picking up the last poses) has no meaning for threads and is not kept.

use std::any::Any;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};

use super::{Element, Header, TransportError};
use crate::pipeline::messages::StageId;
use crate::pipeline::services::{SUBSCRIBER_BUFFER, TopicSpec};

type Message<H, E> = Arc<(H, Vec<E>)>;
type Pair<H, E> = (Sender<Message<H, E>>, Receiver<Message<H, E>>);
/// One channel per (topic, subscriber); `None` is the topic's monitor.
type ChannelMap = HashMap<(String, Option<StageId>), Box<dyn Any + Send>>;
type WakeMap = HashMap<StageId, (Sender<()>, Receiver<()>)>;

/// The wiring of one in-process session (cheap to clone; share one per session).
#[derive(Clone, Default)]
pub struct LocalBus {
    channels: Arc<Mutex<ChannelMap>>,
    wakes: Arc<Mutex<WakeMap>>,
}

impl LocalBus {
    /// An empty session.
    pub fn new() -> Self {
        Self::default()
    }

    fn channel<H: Header, E: Element>(
        &self,
        topic: &str,
        stage: Option<StageId>,
    ) -> Result<Pair<H, E>, TransportError> {
        let mut map = self.channels.lock().map_err(|_| TransportError::Closed {
            topic: topic.to_owned(),
        })?;
        let entry = map
            .entry((topic.to_owned(), stage))
            .or_insert_with(|| Box::new(bounded::<Message<H, E>>(SUBSCRIBER_BUFFER)));
        entry
            .downcast_ref::<Pair<H, E>>()
            .cloned()
            .ok_or_else(|| TransportError::NotWired {
                topic: format!("{topic} (message type differs)"),
                stage: stage.map_or(super::MONITOR, StageId::name),
            })
    }

    fn wake(&self, stage: StageId) -> (Sender<()>, Receiver<()>) {
        let mut map = match self.wakes.lock() {
            Ok(m) => m,
            Err(poisoned) => poisoned.into_inner(),
        };
        map.entry(stage).or_insert_with(|| bounded(1)).clone()
    }

    /// A publisher on `topic`.
    pub fn publisher<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
    ) -> Result<LocalPublisher<H, E>, TransportError> {
        let monitor = topic.monitored.then_some(None);
        let outputs = topic
            .subscribers
            .iter()
            .map(|&s| Some(s))
            .chain(monitor)
            .map(|s| self.channel::<H, E>(&topic.name, s))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(LocalPublisher {
            topic: topic.name.clone(),
            max_len: topic.max_len,
            outputs,
            wakes: topic.wakes.iter().map(|&s| self.wake(s).0).collect(),
        })
    }

    /// `stage`'s subscriber on `topic`.
    pub fn subscriber<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
        stage: StageId,
    ) -> Result<LocalSubscriber<H, E>, TransportError> {
        if !topic.subscribers.contains(&stage) {
            return Err(TransportError::NotWired {
                topic: topic.name.clone(),
                stage: stage.name(),
            });
        }
        Ok(LocalSubscriber {
            rx: self.channel::<H, E>(&topic.name, Some(stage))?.1,
        })
    }

    /// The monitor's subscriber on `topic`, which [`super::Bus::monitor`] has checked is
    /// monitored (on another topic nothing would feed its channel).
    pub(super) fn monitor<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
    ) -> Result<LocalSubscriber<H, E>, TransportError> {
        Ok(LocalSubscriber {
            rx: self.channel::<H, E>(&topic.name, None)?.1,
        })
    }

    /// `stage`'s inbox.
    pub fn inbox(&self, stage: StageId) -> Result<LocalInbox, TransportError> {
        Ok(LocalInbox {
            rx: self.wake(stage).1,
        })
    }
}

/// See [`super::Publisher`].
pub struct LocalPublisher<H: Header, E: Element> {
    topic: String,
    max_len: usize,
    outputs: Vec<Pair<H, E>>,
    wakes: Vec<Sender<()>>,
}

impl<H: Header, E: Element> LocalPublisher<H, E> {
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
        let mut payload = vec![E::default(); len];
        let header = fill(&mut payload);
        let message: Message<H, E> = Arc::new((header, payload));
        for (tx, rx) in &self.outputs {
            let mut m = message.clone();
            loop {
                match tx.try_send(m) {
                    Ok(()) => break,
                    // Safe overflow: the oldest queued message makes room.
                    Err(TrySendError::Full(back)) => {
                        let _ = rx.try_recv();
                        m = back;
                    }
                    Err(TrySendError::Disconnected(_)) => {
                        return Err(TransportError::Closed {
                            topic: self.topic.clone(),
                        });
                    }
                }
            }
        }
        for w in &self.wakes {
            // Full means a wake is already pending; that is all a wake needs.
            let _ = w.try_send(());
        }
        Ok(())
    }
}

/// See [`super::Subscriber`].
pub struct LocalSubscriber<H: Header, E: Element> {
    rx: Receiver<Message<H, E>>,
}

impl<H: Header, E: Element> LocalSubscriber<H, E> {
    pub(super) fn try_recv<R>(
        &mut self,
        f: impl FnOnce(&H, &[E]) -> R,
    ) -> Result<Option<R>, TransportError> {
        Ok(self.rx.try_recv().ok().map(|m| f(&m.0, &m.1)))
    }
}

/// See [`super::Inbox`].
pub struct LocalInbox {
    rx: Receiver<()>,
}

impl LocalInbox {
    pub(super) fn wait(&mut self, timeout: Duration) -> bool {
        self.rx.recv_timeout(timeout).is_ok()
    }
}
