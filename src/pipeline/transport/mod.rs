//! Moving messages between stages: iceoryx2 shared memory between processes, crossbeam
//! channels between threads. Both carry the same `(header, [element])` messages of
//! [`messages`](super::messages) and give a stage the same three things:
//!
//! * [`Publisher`]: sends to every subscriber of a topic and wakes them;
//! * [`Subscriber`]: takes the next message without blocking, borrowed (in shared memory, the
//!   stage reads the sample where the producer wrote it);
//! * [`Inbox`]: the stage's one blocking wait, woken by any publisher that feeds it (an
//!   iceoryx2 event service per stage, attached listener; a crossbeam wake channel in
//!   process), so a stage sleeps until there is work and never polls.
//!
//! The topic table with every queue size and the shared-memory budget is
//! [`services`](super::services).

pub mod ipc;
pub mod local;

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::prelude::ZeroCopySend;

use super::messages::StageId;
use super::services::TopicSpec;

/// A header type that can travel in both transports.
pub trait Header: Debug + Copy + Default + ZeroCopySend + Send + Sync + 'static {}
impl<T: Debug + Copy + Default + ZeroCopySend + Send + Sync + 'static> Header for T {}

/// An element type that can travel in both transports.
pub trait Element: Debug + Copy + Default + ZeroCopySend + Send + Sync + 'static {}
impl<T: Debug + Copy + Default + ZeroCopySend + Send + Sync + 'static> Element for T {}

/// Why a message could not be moved.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// An iceoryx2 call failed.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc {
        /// What was being done (names the service).
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// The payload is longer than the topic allows.
    #[error("{topic}: a message of {len} elements exceeds the topic's maximum {max}")]
    TooLong {
        /// Topic.
        topic: String,
        /// Elements offered.
        len: usize,
        /// Maximum.
        max: usize,
    },
    /// In-process: the other side of a channel is gone.
    #[error("{topic}: the in-process channel is closed")]
    Closed {
        /// Topic.
        topic: String,
    },
    /// In-process: the topic was not set up for this stage.
    #[error("{topic}: no in-process channel for stage {stage}")]
    NotWired {
        /// Topic.
        topic: String,
        /// The stage asking.
        stage: &'static str,
    },
}

/// The name a [`Bus::monitor`] subscriber goes by in errors.
pub const MONITOR: &str = "monitor";

/// Sends `(header, payload)` messages on one topic.
pub enum Publisher<H: Header, E: Element> {
    /// Threads in one process.
    Local(local::LocalPublisher<H, E>),
    /// Processes over iceoryx2.
    Ipc(ipc::IpcPublisher<H, E>),
}

impl<H: Header, E: Element> Publisher<H, E> {
    /// Sends a copy of `payload` with `header`, then wakes the subscribers' stages.
    pub fn send(&mut self, header: &H, payload: &[E]) -> Result<(), TransportError> {
        self.send_with(payload.len(), |out| {
            out.copy_from_slice(payload);
            *header
        })
    }

    /// Sends a message of `len` elements written in place by `fill`, which returns the
    /// header (in shared memory: into the loaned sample, so a frame is written once and never
    /// copied; the header can report what writing it found).
    pub fn send_with(
        &mut self,
        len: usize,
        fill: impl FnOnce(&mut [E]) -> H,
    ) -> Result<(), TransportError> {
        match self {
            Publisher::Local(p) => p.send_with(len, fill),
            Publisher::Ipc(p) => p.send_with(len, fill),
        }
    }
}

impl<H: Header, E: Element> Publisher<H, E> {
    /// Connects subscribers that appeared since the last send and hands them the topic's
    /// history (shared memory only: iceoryx2 does that on a send or here). A publisher that
    /// sends only in reply to its input calls this while idle, so a restarted downstream
    /// stage gets the last poses without waiting for the next frame, which cannot come
    /// before it has them.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        match self {
            Publisher::Local(_) => Ok(()),
            Publisher::Ipc(p) => p.update_connections(),
        }
    }
}

/// Receives `(header, payload)` messages of one topic.
pub enum Subscriber<H: Header, E: Element> {
    /// Threads in one process.
    Local(local::LocalSubscriber<H, E>),
    /// Processes over iceoryx2.
    Ipc(ipc::IpcSubscriber<H, E>),
}

impl<H: Header, E: Element> Subscriber<H, E> {
    /// Takes the oldest waiting message, if any, and hands it to `f` borrowed; never blocks.
    pub fn try_recv<R>(
        &mut self,
        f: impl FnOnce(&H, &[E]) -> R,
    ) -> Result<Option<R>, TransportError> {
        match self {
            Subscriber::Local(s) => s.try_recv(f),
            Subscriber::Ipc(s) => s.try_recv(f),
        }
    }
}

/// A stage's one blocking wait.
pub enum Inbox {
    /// Threads in one process.
    Local(local::LocalInbox),
    /// Processes over iceoryx2.
    Ipc(Box<ipc::IpcInbox>),
}

impl Inbox {
    /// Blocks until a publisher feeding this stage has sent something, or `timeout` passes.
    /// Returns whether it was woken (spurious wakes are harmless: subscribers are drained).
    pub fn wait(&mut self, timeout: Duration) -> Result<bool, TransportError> {
        match self {
            Inbox::Local(i) => Ok(i.wait(timeout)),
            Inbox::Ipc(i) => i.wait(timeout),
        }
    }
}

/// Where a stage gets its ports from.
pub enum Bus {
    /// In-process wiring (crossbeam).
    Local(local::LocalBus),
    /// One iceoryx2 node of this process in the session's domain.
    Ipc(ipc::IpcBus),
}

impl Bus {
    /// A publisher on `topic`.
    pub fn publisher<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
    ) -> Result<Publisher<H, E>, TransportError> {
        match self {
            Bus::Local(b) => b.publisher(topic).map(Publisher::Local),
            Bus::Ipc(b) => b.publisher(topic).map(Publisher::Ipc),
        }
    }

    /// `stage`'s subscriber on `topic` (the topic must list it as a subscriber).
    pub fn subscriber<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
        stage: StageId,
    ) -> Result<Subscriber<H, E>, TransportError> {
        match self {
            Bus::Local(b) => b.subscriber(topic, stage).map(Subscriber::Local),
            Bus::Ipc(b) => b.subscriber(topic, stage).map(Subscriber::Ipc),
        }
    }

    /// A subscriber on a [`TopicSpec::monitored`] topic for an observer that is not a stage
    /// (the supervisor's progress display). Its queue overflows like any other, oldest
    /// first, so a monitor that falls behind never holds the publisher up.
    pub fn monitor<H: Header, E: Element>(
        &self,
        topic: &TopicSpec,
    ) -> Result<Subscriber<H, E>, TransportError> {
        if !topic.monitored {
            return Err(TransportError::NotWired {
                topic: topic.name.clone(),
                stage: MONITOR,
            });
        }
        match self {
            Bus::Local(b) => b.monitor(topic).map(Subscriber::Local),
            Bus::Ipc(b) => b.subscriber_named(topic, MONITOR).map(Subscriber::Ipc),
        }
    }

    /// `stage`'s inbox.
    pub fn inbox(&self, stage: StageId) -> Result<Inbox, TransportError> {
        match self {
            Bus::Local(b) => b.inbox(stage).map(Inbox::Local),
            Bus::Ipc(b) => b.inbox(stage).map(|i| Inbox::Ipc(Box::new(i))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::messages::{FrameHeader, ProgressHeader};
    use crate::pipeline::services::{SUBSCRIBER_BUFFER, Topics};

    fn progress(frame_index: u64) -> ProgressHeader {
        ProgressHeader {
            frame_index,
            frames_recorded: frame_index + 1,
            ..Default::default()
        }
    }

    /// The monitor gets what the stages get, never holds the publisher up when it falls
    /// behind (the oldest messages go), and exists only on monitored topics.
    #[test]
    fn a_monitor_sees_a_monitored_topic_and_only_that() -> Result<(), TransportError> {
        let topics = Topics::new(64, 64, false);
        let bus = Bus::Local(local::LocalBus::new());
        let mut publisher = bus.publisher::<ProgressHeader, u8>(&topics.progress)?;
        let mut monitor = bus.monitor::<ProgressHeader, u8>(&topics.progress)?;
        let mut capture =
            bus.subscriber::<ProgressHeader, u8>(&topics.progress, StageId::Capture)?;
        let sent = SUBSCRIBER_BUFFER as u64 + 3;
        for k in 0..sent {
            publisher.send(&progress(k), &[])?;
        }
        let drain = |s: &mut Subscriber<ProgressHeader, u8>| -> Result<Vec<u64>, TransportError> {
            let mut v = Vec::new();
            while let Some(i) = s.try_recv(|h, _| h.frame_index)? {
                v.push(i);
            }
            Ok(v)
        };
        let newest: Vec<u64> = (sent - SUBSCRIBER_BUFFER as u64..sent).collect();
        assert_eq!(drain(&mut monitor)?, newest);
        assert_eq!(drain(&mut capture)?, newest);
        assert!(matches!(
            bus.monitor::<FrameHeader, u16>(&topics.raw),
            Err(TransportError::NotWired { stage: MONITOR, .. })
        ));
        Ok(())
    }
}
