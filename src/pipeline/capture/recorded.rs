//! The `mcap` adapter: frames of a recording's topic in log-time order, paced at their
//! recorded intervals or as fast as asked, with the recording's ground truth, first tracked
//! poses (where a replay starts), calibration, bead-grid frame, camera response and implant
//! models.
//!
//! The reader decodes lazily and borrows the open file, so a reader thread owns the session
//! and hands frames over a two-slot channel: back-pressure reaches the file, and at most two
//! decoded frames wait in memory.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crossbeam_channel::{Receiver, bounded};

use crate::model::Component;
use crate::pipeline::capture::images::{grid_pitch_mm, settings_response};
use crate::pipeline::capture::{
    CaptureError, CaptureItem, CapturedFrame, DetectorResponse, FrameSource, FrameTruth, GridShot,
    OpenOptions, Pacing, ShapeCheck, SourceContext, sleep_until,
};
use crate::recording::track::ResponseOrigin;
use crate::recording::{
    RecordedSession, RecordingError, TimedFrame, TimedPose, names, poses_by_time, topics,
};

/// Longest pause a paced replay makes between two frames (5 s): a recording paused that long
/// or a corrupt timestamp (one frame 1000 s off) would otherwise hold the replay as long.
const MAX_PACED_GAP_NS: u64 = 5_000_000_000;

/// See the module doc.
pub(super) struct RecordingSource {
    path: PathBuf,
    frames: Receiver<Result<TimedFrame, RecordingError>>,
    truth: HashMap<u64, FrameTruth>,
    /// The sources a tracked recording gives its frames, by log time (their files).
    sources: HashMap<u64, String>,
    pacing: Pacing,
    options: OpenOptions,
    shape: ShapeCheck,
    next: u64,
    /// (clock reading when due, log time) of the last paced frame: recorded pacing keeps the
    /// recorded interval to the frame before, at most [`MAX_PACED_GAP_NS`].
    last_paced: Option<(u64, u64)>,
    /// Sequence number of the first frame read at each log time, whatever became of it.
    first_at: HashMap<u64, u64>,
    failed: bool,
    context: SourceContext,
    description: String,
}

impl RecordingSource {
    pub(super) fn open(
        path: &Path,
        topic: &str,
        pacing: Pacing,
        options: OpenOptions,
    ) -> Result<Self, CaptureError> {
        let session = RecordedSession::open(path, topic)?;
        let count = session.frame_count();
        if count == 0 {
            return Err(CaptureError::NoFrames {
                what: path.display().to_string(),
                detail: format!("topic {topic} has no messages"),
            });
        }
        let carried = crate::recording::track::carried_over(session.reader())?;
        let truth = ground_truth(carried.truth);
        let sources = carried.sources;
        let mut context = recording_context(&session, count)?;
        // A tracked recording starts its replay where its own tracking began (its first
        // refined poses, not its ground truth: a replay is measured against that).
        context.initial_poses = carried.first_tracked.map(|p| p.map(|p| p.pose));
        let description = format!(
            "mcap: {}#{topic} ({count} frames, {})",
            path.display(),
            match pacing {
                Pacing::Recorded => "paced as recorded",
                Pacing::Asap => "as fast as asked",
            }
        );
        let (tx, rx) = bounded(2);
        let thread_path = path.to_path_buf();
        std::thread::Builder::new()
            .name("mcap-capture".into())
            .spawn(move || {
                let frames = match session.frames() {
                    Ok(f) => f,
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                };
                for item in frames {
                    // The consumer went away: stop reading.
                    if tx.send(item).is_err() {
                        return;
                    }
                }
                tracing::debug!("{}: all frames read", thread_path.display());
            })
            .map_err(|source| CaptureError::Io {
                path: path.to_path_buf(),
                action: "cannot start the reader thread".into(),
                source,
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            frames: rx,
            truth,
            sources,
            pacing,
            options,
            shape: ShapeCheck::default()
                .with_size(context.scope.map(|s| (s.width_px, s.height_px))),
            next: 0,
            last_paced: None,
            first_at: HashMap::new(),
            failed: false,
            context,
            description,
        })
    }
}

impl FrameSource for RecordingSource {
    fn next_item(&mut self) -> Result<Option<CaptureItem>, CaptureError> {
        if self.failed || self.options.stop.is_stopped() {
            return Ok(None);
        }
        let Ok(item) = self.frames.recv() else {
            return Ok(None);
        };
        let k = self.next;
        self.next += 1;
        let source = format!("mcap:{}#{k}", self.path.display());
        let skip = |capture_time_ns: u64, source: String, reason: String| {
            tracing::warn!("{source}: frame skipped: {reason}");
            Ok(Some(CaptureItem::Bad {
                frame_index: k,
                capture_time_ns,
                source,
                reason,
            }))
        };
        let timed = match item {
            Ok(t) => t,
            Err(RecordingError::BadMessage {
                log_time_ns,
                detail,
                ..
            }) => {
                self.first_at.entry(log_time_ns).or_insert(k);
                return skip(log_time_ns, source, detail);
            }
            Err(e) => {
                self.failed = true;
                return Err(e.into());
            }
        };
        // Results and truth are filed by capture time, so two frames at one instant would
        // share them: the second is skipped. (Times that merely go backwards, in a file without
        // a chunk index read in file order, are left as they are: the tracker goes by frame
        // order, and distinct times keep every frame's results apart.)
        let first = *self.first_at.entry(timed.log_time_ns).or_insert(k);
        if first != k {
            let reason = format!(
                "recorded at {} ns, the same instant as frame {first}: a recording's frames must have distinct times",
                timed.log_time_ns
            );
            return skip(timed.log_time_ns, source, reason);
        }
        let frame = match self.shape.check(timed.frame) {
            Ok(f) => f,
            Err(reason) => return skip(timed.log_time_ns, source, reason),
        };
        let clock = &*self.options.clock;
        if self.pacing == Pacing::Recorded {
            let (due_before, log_before) = self
                .last_paced
                .unwrap_or((clock.now_ns(), timed.log_time_ns));
            let gap_ns = timed.log_time_ns.saturating_sub(log_before);
            if gap_ns > MAX_PACED_GAP_NS {
                tracing::warn!(
                    "{source}: recorded {:.1} s after the frame before; replayed {:.0} s after it",
                    gap_ns as f64 * 1e-9,
                    MAX_PACED_GAP_NS as f64 * 1e-9
                );
            }
            let due = due_before.saturating_add(gap_ns.min(MAX_PACED_GAP_NS));
            self.last_paced = Some((due, timed.log_time_ns));
            if !sleep_until(clock, due, &self.options.stop) {
                return Ok(None);
            }
        }
        // A frame of a tracked recording keeps the source it was recorded with (its file).
        let source = match self.sources.get(&timed.log_time_ns) {
            Some(recorded) => recorded.clone(),
            None => source,
        };
        Ok(Some(CaptureItem::Frame(CapturedFrame {
            frame_index: k,
            capture_time_ns: timed.log_time_ns,
            arrival_ns: clock.now_ns(),
            frame,
            source,
            truth: self.truth.get(&timed.log_time_ns).copied(),
        })))
    }

    fn is_live(&self) -> bool {
        false
    }

    fn describe(&self) -> String {
        self.description.clone()
    }

    fn session_context(&self) -> &SourceContext {
        &self.context
    }
}

/// Both components' truth by log time (only instants where both are recorded).
fn ground_truth([femoral, tibial]: [Vec<TimedPose>; 2]) -> HashMap<u64, FrameTruth> {
    let femoral = poses_by_time(femoral);
    poses_by_time(tibial)
        .into_iter()
        .filter_map(|(t, tibial)| {
            femoral.get(&t).map(|f| {
                (
                    t,
                    FrameTruth {
                        camera_from_femoral: *f,
                        camera_from_tibial: tibial,
                    },
                )
            })
        })
        .collect()
}

fn recording_context(session: &RecordedSession, count: u64) -> Result<SourceContext, CaptureError> {
    let reader = session.reader();
    let path = reader.path();
    let mut context = SourceContext {
        scope: session.calibration()?,
        frame_count: Some(count),
        ..SourceContext::default()
    };
    context.femoral_mesh = session.implant(Component::Femoral)?;
    context.tibial_mesh = session.implant(Component::Tibial)?;
    // A recording of `track` keeps the knee its kinematics describe; a replay describes the same.
    context.side = crate::recording::track::recorded_side(reader)?;
    context.implant_frames = crate::recording::track::recorded_implant_frames(reader)?;
    context.recorded_correction = crate::recording::track::recorded_correction(reader)?;
    // A tracked recording keeps the response its detector used (a synthetic recording's
    // settings, read below, say the same of their own frames). One its config gave is a
    // setting: the replay's config gives it, so that a replay can correct it.
    if let Some(r) = crate::recording::track::recorded_response(reader)? {
        let response = Some(DetectorResponse {
            gamma: r.gamma,
            offset_dn: r.offset_dn,
        });
        match r.origin {
            ResponseOrigin::Source => context.response = response,
            ResponseOrigin::Config => context.config_response = response,
        }
    }
    if let Some(text) = reader.attachment(names::SETTINGS_ATTACHMENT)? {
        let where_ = path.join(names::SETTINGS_ATTACHMENT);
        let text = String::from_utf8_lossy(&text).into_owned();
        match settings_response(&text, &where_) {
            Ok(r) => context.response = Some(r),
            // Settings of another version: the response is then the caller's to give.
            Err(e) => tracing::warn!("{e}"),
        }
        if let Ok(s) = toml::from_str::<crate::synthetic::world::SynthSettings>(&text) {
            context.nominal_fps = Some(s.fps);
        }
    }
    let has_grid = reader
        .topics()
        .iter()
        .any(|t| t.topic == topics::CALIBRATION_BEAD_GRID && t.message_count > 0);
    if has_grid && let Some(json) = reader.attachment(names::BEAD_GRID_TRUTH_ATTACHMENT)? {
        let pitch_mm = grid_pitch_mm(&json, &path.join(names::BEAD_GRID_TRUTH_ATTACHMENT))?;
        match reader.frames(topics::CALIBRATION_BEAD_GRID)?.next() {
            Some(Ok(f)) => {
                context.distortion_grid = Some(GridShot {
                    frame: f.frame,
                    pitch_mm,
                    source: format!("mcap:{}#{}", path.display(), topics::CALIBRATION_BEAD_GRID),
                })
            }
            Some(Err(e)) => return Err(e.into()),
            None => {}
        }
    }
    Ok(context)
}
