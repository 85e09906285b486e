//! Every topic of the pipeline with its queue sizes, in one place.
//!
//! iceoryx2 preallocates, per publisher, `subscribers × (buffer + borrowed) + history +
//! loaned` samples of the largest payload (notes §1: its defaults reserve 68 MiB per frame
//! publisher). The sizes here are chosen for a pipeline that keeps at most
//! [`MAX_IN_FLIGHT`] frames between capture and recorder, so no queue ever holds more than
//! that; [`Topics::shared_memory_bytes`] is the whole session's budget, logged at start.

use std::mem::size_of;

use super::messages::{
    COMPONENTS, ContourHeader, ContourPointWire, FrameHeader, PoseHeader, ProgressHeader, RayWire,
    StageId, component_index,
};
use crate::model::Component;

/// Frames the capture stage lets into the pipeline before the recorder has finished the
/// oldest. Steady tracking keeps one or two in flight, so this bounds the start-up: the cold
/// fits of the first frame (0.3–0.65 s on the 2-core VM) and of the next, which confirms it
/// (0.25–0.5 s), must finish within `MAX_IN_FLIGHT` frame periods, or the frame behind the
/// window is dropped. At 5 (667 ms at 7.5 fps) a 653-ms first frame on a slow VM dropped frame
/// 5 of a 90-s soak; 10 gives 1.33 s. Each subscriber port then queues 11 samples, which takes
/// a 1024² session's shared memory to about 275 MiB (210 at 7; the raw frames' publisher: 37
/// samples of 2 MiB; logged at start).
pub const MAX_IN_FLIGHT: u64 = 10;

/// Samples a subscriber may queue (one more than the frames in flight).
pub const SUBSCRIBER_BUFFER: usize = MAX_IN_FLIGHT as usize + 1;

/// Samples a subscriber may hold borrowed at once (stages handle one message at a time).
pub const BORROWED_SAMPLES: usize = 1;

/// Samples a publisher may hold loaned at once.
pub const LOANED_SAMPLES: usize = 1;

/// Most contour points a frame's message carries (both components; a 1024² frame's two
/// silhouettes have ~2,500 points, a full-frame search up to ~10,000).
pub const MAX_CONTOUR_POINTS: usize = 32_768;

/// Most rays a pose message carries (the points of one component).
pub const MAX_RAYS: usize = 16_384;

/// Publishers a service admits: one live, one restarted before the dead one is reaped.
pub const MAX_PUBLISHERS: usize = 2;

/// One topic: name (below the session's prefix), who subscribes, queue sizes, largest
/// payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicSpec {
    /// Service name below the session, e.g. `frames/raw`.
    pub name: String,
    /// The stages that subscribe.
    pub subscribers: Vec<StageId>,
    /// The stages woken when a message is sent (subscribers that wait on it), in this order:
    /// the one that needs the message soonest first.
    pub wakes: Vec<StageId>,
    /// Samples kept for late joiners (a restarted stage gets the last poses).
    pub history: usize,
    /// Largest payload (elements).
    pub max_len: usize,
    /// Size of the header (bytes).
    pub header_bytes: usize,
    /// Size of one element (bytes).
    pub element_bytes: usize,
    /// Whether a monitor outside the stages (the supervisor's progress display) may
    /// subscribe too ([`crate::pipeline::transport::Bus::monitor`]).
    pub monitored: bool,
}

impl TopicSpec {
    /// Samples one publisher preallocates: iceoryx2's worst case for these settings,
    /// `max_subscribers × (buffer + borrowed) + history + loaned`.
    pub fn samples(&self) -> usize {
        self.max_subscribers() * (SUBSCRIBER_BUFFER + BORROWED_SAMPLES)
            + self.history
            + LOANED_SAMPLES
    }

    /// Shared memory one publisher reserves (bytes).
    pub fn shared_memory_bytes(&self) -> usize {
        self.samples() * (self.header_bytes + self.max_len * self.element_bytes)
    }

    /// Subscriber ports the service admits: the listed subscribers, one spare for a
    /// restarted stage whose dead predecessor is not reaped yet, and the monitor's port on
    /// a monitored topic.
    pub fn max_subscribers(&self) -> usize {
        self.subscribers.len() + 1 + usize::from(self.monitored)
    }
}

/// All topics of a session.
#[derive(Debug, Clone)]
pub struct Topics {
    /// Raw frames from capture.
    pub raw: TopicSpec,
    /// Distortion-corrected frames.
    pub corrected: TopicSpec,
    /// Contour points of both components.
    pub contours: TopicSpec,
    /// Conventional poses, per component ([`component_index`]).
    pub conventional: [TopicSpec; 2],
    /// Refined poses, per component.
    pub refined: [TopicSpec; 2],
    /// Recorder progress.
    pub progress: TopicSpec,
}

impl Topics {
    /// The topics for frames of `width × height`; `record_corrected` adds the recorder as
    /// a subscriber of the corrected frames.
    pub fn new(width: u32, height: u32, record_corrected: bool) -> Self {
        let frame_len = width as usize * height as usize;
        let frame = |name: &str, subscribers: Vec<StageId>| TopicSpec {
            name: name.into(),
            wakes: subscribers.clone(),
            subscribers,
            history: 0,
            max_len: frame_len,
            header_bytes: size_of::<FrameHeader>(),
            element_bytes: size_of::<u16>(),
            monitored: false,
        };
        let mut corrected_subs = vec![StageId::Contours];
        if record_corrected {
            corrected_subs.push(StageId::Recorder);
        }
        let conventional = COMPONENTS.map(|c| TopicSpec {
            name: format!("pose/conventional/{}", c.name()),
            subscribers: vec![StageId::depth(c), StageId::Recorder],
            wakes: vec![StageId::depth(c), StageId::Recorder],
            history: 0,
            max_len: MAX_RAYS,
            header_bytes: size_of::<PoseHeader>(),
            element_bytes: size_of::<RayWire>(),
            monitored: false,
        });
        let refined = COMPONENTS.map(|c| {
            // Woken in this order. A woken stage may take the sender's core before the sender
            // wakes the next one (2 cores, 8 processes): the contour stage, which prepares the
            // next frame's starts when it wakes here, goes last. The tibial depth stage's mirror
            // choice may be waiting for the femoral pose (`stages::depth::LateralShiftPrior`).
            let mut subscribers = vec![StageId::Recorder, StageId::Contours];
            if c == Component::Femoral {
                subscribers.insert(0, StageId::DepthTibial);
            }
            TopicSpec {
                name: format!("pose/refined/{}", c.name()),
                wakes: subscribers.clone(),
                subscribers,
                // A restarted contour stage resumes from the last two refined poses
                // (constant-velocity prediction; tracked results are not confirmed again).
                history: 2,
                max_len: 0,
                header_bytes: size_of::<PoseHeader>(),
                element_bytes: size_of::<RayWire>(),
                monitored: false,
            }
        });
        Self {
            raw: frame("frames/raw", vec![StageId::Correction, StageId::Recorder]),
            corrected: frame("frames/corrected", corrected_subs),
            contours: TopicSpec {
                name: "contours".into(),
                subscribers: vec![
                    StageId::RegistrationFemoral,
                    StageId::RegistrationTibial,
                    StageId::Recorder,
                ],
                wakes: vec![
                    StageId::RegistrationFemoral,
                    StageId::RegistrationTibial,
                    StageId::Recorder,
                ],
                history: 0,
                max_len: MAX_CONTOUR_POINTS,
                header_bytes: size_of::<ContourHeader>(),
                element_bytes: size_of::<ContourPointWire>(),
                monitored: false,
            },
            conventional,
            refined,
            progress: TopicSpec {
                name: "progress".into(),
                subscribers: vec![StageId::Capture],
                wakes: vec![StageId::Capture],
                // A restarted capture stage learns where the recorder is.
                history: 1,
                max_len: 0,
                header_bytes: size_of::<ProgressHeader>(),
                element_bytes: 1,
                // The supervisor shows the recorder's progress.
                monitored: true,
            },
        }
    }

    /// The conventional-pose topic of a component.
    pub fn conventional_of(&self, component: Component) -> &TopicSpec {
        &self.conventional[component_index(component)]
    }

    /// The refined-pose topic of a component.
    pub fn refined_of(&self, component: Component) -> &TopicSpec {
        &self.refined[component_index(component)]
    }

    /// Every topic.
    pub fn all(&self) -> Vec<&TopicSpec> {
        let mut v = vec![&self.raw, &self.corrected, &self.contours];
        v.extend(self.conventional.iter());
        v.extend(self.refined.iter());
        v.push(&self.progress);
        v
    }

    /// The session's shared-memory budget: every publisher's preallocation (bytes).
    pub fn shared_memory_bytes(&self) -> usize {
        self.all().iter().map(|t| t.shared_memory_bytes()).sum()
    }
}
