//! Recorder stage: assembles each frame's messages (raw frame, contours, conventional and
//! refined poses of both components) into one [`FrameResult`] and writes it with the
//! [`TrackWriter`]. A raw frame is kept from the moment it arrives and written with the
//! frame's results, so a frame is recorded even when the pipeline loses it (a stage crash):
//! such a frame is written as lost once a later frame has completed (every stage handles
//! frames in order, so an older frame that is still incomplete then will never complete).
//!
//! Writing a raw frame costs the recorder ~10–20 ms (encoding and compressing 2 MiB): done on
//! arrival it took a core from correction and contour detection, the start of the frame's
//! own latency; done after the results, it falls in the idle rest of the frame period.

use std::collections::BTreeMap;
use std::path::PathBuf;

use nalgebra::Point2;

use crate::imaging::FrameRef;
use crate::kinematics::{KinematicsFilter, KinematicsFilterParams, KneeJoint};
use crate::pipeline::messages::{
    COMPONENTS, ContourHeader, ContourPointWire, FrameHeader, PoseHeader, ProgressHeader, StageId,
    Status, component_index, monotonic_ns,
};
use crate::pipeline::stages::predictor::RECOVER_FROM_PARTNER;
use crate::pose::Pose;
use crate::recording::RecordingError;
use crate::recording::track::{
    ComponentResult, FrameDiagnostics, FrameResult, LOST_FAILURE, LogLevel, ResumeReport,
    TrackWriter,
};

#[derive(Debug, Default)]
struct Pending {
    capture_time_ns: u64,
    captured_mono_ns: u64,
    dropped_total: u64,
    skipped: Option<String>,
    /// Where an intact frame came from (its file, for image sequences).
    source: Option<String>,
    /// Whether its raw frame's header arrived (once is enough).
    raw_seen: bool,
    contour_pixels: [Vec<Point2<f64>>; 2],
    conventional: [Option<PoseHeader>; 2],
    refined: [Option<PoseHeader>; 2],
    contour_header: Option<ContourHeader>,
    /// The raw frame and its ground truth, until the frame is written.
    raw: Option<RawFrame>,
    /// Whether the frame's images (raw and corrected) are recorded, decided once, when the
    /// first of them arrives ([`RecorderStage::with_disk_reserve`]).
    images: Option<bool>,
}

/// A raw frame held by the recorder (a copy: the sample goes back to the capture's pool).
#[derive(Debug)]
struct RawFrame {
    width: u32,
    height: u32,
    bits: u8,
    pixels: Vec<u16>,
    /// Ground truth: camera_from_femoral, camera_from_tibial.
    truth: Option<(Pose, Pose)>,
}

impl Pending {
    /// A frame whose raw frame went to a recorder that died still gets its capture time
    /// (every message carries it), so it is written at its place in time.
    fn times_from(&mut self, capture_time_ns: u64, captured_mono_ns: u64) {
        if self.capture_time_ns == 0 {
            self.capture_time_ns = capture_time_ns;
            self.captured_mono_ns = captured_mono_ns;
        }
    }
}

/// Totals of a recorded session.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecorderTotals {
    /// Frames written (tracked, failed, skipped or lost).
    pub frames_recorded: u64,
    /// Frames with both refined poses.
    pub frames_tracked: u64,
    /// Frames skipped as unusable (bad file, wrong size).
    pub frames_skipped: u64,
    /// Frames lost inside the pipeline.
    pub frames_lost: u64,
    /// Frames the capture adapter dropped.
    pub frames_dropped: u64,
    /// Frames whose results were recorded without their images, the disk being short of room
    /// (this recorder's: a restarted one counts afresh; each such frame's diagnostics note
    /// says so, which is the record).
    pub frames_without_images: u64,
}

/// Asks how many bytes are free beside the recording (`None`: it cannot be told).
pub type FreeSpaceProbe = Box<dyn FnMut() -> Option<u64> + Send>;

/// Keeps a recording's disk from filling (`[recording] keep_free_mb`). The frames' images
/// (raw and corrected) are ~94 % of a recording's bytes: while less than `keep_free_bytes` is
/// free they are left out, and the poses, contours and diagnostics go on being recorded. A
/// full disk would instead stop the recording, and with it the session.
struct DiskReserve {
    keep_free_bytes: u64,
    probe: FreeSpaceProbe,
    /// The frame from which images are left out, while they are.
    paused_from: Option<u64>,
    /// Whether `/log` has said that the free space cannot be told (once: it then says
    /// nothing until it can be told again).
    unknown_said: bool,
}

/// The recorder stage.
pub struct RecorderStage {
    writer: Option<TrackWriter>,
    knee: KneeJoint,
    pending: BTreeMap<u64, Pending>,
    /// Frames already written (a restarted capture may resend one).
    written_up_to: Option<u64>,
    raw_ended: bool,
    refined_ended: [bool; 2],
    totals: RecorderTotals,
    latencies_ns: Vec<u64>,
    /// Last frame of the salvaged file of a restarted recorder, until the first frame after
    /// it is written (the frames in between died with the old recorder).
    resumed_after: Option<u64>,
    /// The filter of `/kinematics/filtered`; `None` writes none.
    kinematics_filter: Option<KinematicsFilter>,
    /// `None` records every frame's image whatever the free space.
    reserve: Option<DiskReserve>,
}

impl RecorderStage {
    /// A recorder writing with `writer`; `already_written` is the last frame a salvaged
    /// earlier recording of this session holds.
    pub fn new(writer: TrackWriter, knee: KneeJoint, already_written: Option<u64>) -> Self {
        Self {
            writer: Some(writer),
            knee,
            pending: BTreeMap::new(),
            written_up_to: already_written,
            raw_ended: false,
            refined_ended: [false; 2],
            totals: RecorderTotals::default(),
            latencies_ns: Vec::new(),
            resumed_after: None,
            kinematics_filter: None,
            reserve: None,
        }
    }

    /// Leaves the frames' images out while `probe` says less than `keep_free_bytes` is free
    /// beside the recording, and records them again once twice that is (a margin, so that
    /// the images do not come and go with every frame). Checked once a frame, as its raw
    /// frame arrives: a statvfs costs microseconds, and the disk of a live session fills at
    /// ~11 MB/s.
    pub fn with_disk_reserve(mut self, keep_free_bytes: u64, probe: FreeSpaceProbe) -> Self {
        self.reserve = (keep_free_bytes > 0).then_some(DiskReserve {
            keep_free_bytes,
            probe,
            paused_from: None,
            unknown_said: false,
        });
        self
    }

    /// Whether frame `k`'s images are recorded: decided once per frame, when the first of
    /// them arrives (the raw frame, in frame order; the corrected one only after it, while the
    /// frame's results come frames later), and said in `/log` (at `time_ns`) when it changes.
    fn images_of(&mut self, k: u64, time_ns: u64) -> Result<bool, RecordingError> {
        if let Some(decided) = self.pending.get(&k).and_then(|p| p.images) {
            return Ok(decided);
        }
        let allowed = self.images_allowed(k, time_ns)?;
        self.pending.entry(k).or_default().images = Some(allowed);
        Ok(allowed)
    }

    /// Whether images may be recorded from frame `k` on, by the free space now; says so in
    /// `/log` (at `time_ns`) when that changes.
    fn images_allowed(&mut self, k: u64, time_ns: u64) -> Result<bool, RecordingError> {
        let Some(r) = self.reserve.as_mut() else {
            return Ok(true);
        };
        let mb = |bytes: u64| bytes as f64 / 1e6;
        let free = (r.probe)();
        if free.is_some() {
            r.unknown_said = false;
        }
        let change = match (free, r.paused_from) {
            // The state stays as it was, images kept or left out, until the space is known.
            (None, paused) if !r.unknown_said => {
                r.unknown_said = true;
                let now = if paused.is_some() {
                    "still left out"
                } else {
                    "recorded"
                };
                Some((
                    LogLevel::Warning,
                    format!(
                        "frame {k}: the free space beside the recording cannot be told: the frames' images are {now} until it can"
                    ),
                ))
            }
            (Some(free), None) if free < r.keep_free_bytes => {
                r.paused_from = Some(k);
                Some((
                    LogLevel::Warning,
                    format!(
                        "frame {k}: {:.0} MB free beside the recording, under the {:.0} MB kept free: the frames' images are no longer recorded (their poses, contours and diagnostics still are)",
                        mb(free),
                        mb(r.keep_free_bytes)
                    ),
                ))
            }
            (Some(free), Some(from)) if free >= r.keep_free_bytes.saturating_mul(2) => {
                r.paused_from = None;
                Some((
                    LogLevel::Info,
                    format!(
                        "frame {k}: {:.0} MB free beside the recording: the frames' images are recorded again (those of frames {from}–{} were not)",
                        mb(free),
                        k.saturating_sub(1)
                    ),
                ))
            }
            _ => None,
        };
        let allowed = r.paused_from.is_none();
        if let Some((level, line)) = change {
            if level == LogLevel::Warning {
                tracing::warn!("recorder: {line}");
            } else {
                tracing::info!("recorder: {line}");
            }
            self.writer()?
                .write_log(time_ns, level, "recorder", &line)?;
        }
        Ok(allowed)
    }

    /// Also writes `/kinematics/filtered`, through a filter with `params` (none if they
    /// say `enabled = false`). A restarted recorder starts its filter afresh.
    pub fn with_kinematics_filter(mut self, params: &KinematicsFilterParams) -> Self {
        self.kinematics_filter = params.enabled.then(|| KinematicsFilter::new(params));
        self
    }

    /// A restarted recorder whose earlier file held the frames of `salvaged`: they
    /// count as recorded (the capture stage's credits continue), the running totals go on
    /// from theirs, and the frames between the last of them and the first this recorder
    /// writes are recorded as lost.
    pub fn resuming(writer: TrackWriter, knee: KneeJoint, salvaged: &ResumeReport) -> Self {
        let last = salvaged.frame_indices.last().copied();
        let mut r = Self::new(writer, knee, last);
        // Frames an earlier restart lost unwritten were counted as recorded (the capture's
        // credits): left out, the capture would see them still in flight, and drop frames.
        let lost_unwritten = salvaged
            .lost_frames_total
            .saturating_sub(salvaged.lost_frames_in_file);
        r.totals.frames_recorded = salvaged.frame_indices.len() as u64 + lost_unwritten;
        r.totals.frames_tracked = salvaged.frames_tracked;
        r.totals.frames_lost = salvaged.lost_frames_total;
        r.resumed_after = last;
        r
    }

    fn writer(&mut self) -> Result<&mut TrackWriter, RecordingError> {
        self.writer
            .as_mut()
            .ok_or_else(|| RecordingError::InvalidInput {
                path: PathBuf::new(),
                detail: "the recording is already finished".into(),
            })
    }

    fn is_new(&self, frame_index: u64) -> bool {
        self.written_up_to.is_none_or(|w| frame_index > w)
    }

    /// A raw frame: kept (with its ground truth) until its results are written.
    pub fn raw_frame(&mut self, h: &FrameHeader, pixels: &[u16]) -> Result<(), RecordingError> {
        if h.status() == Status::End {
            self.raw_ended = true;
            return Ok(());
        }
        if !self.is_new(h.frame_index) {
            return Ok(());
        }
        // Results that came first (a restarted recorder's) leave the rest to the raw frame.
        if self.pending.get(&h.frame_index).is_some_and(|p| p.raw_seen) {
            return Ok(());
        }
        if h.status() == Status::Ok && !pixels.is_empty() {
            self.images_of(h.frame_index, h.capture_time_ns)?;
        }
        let p = self.pending.entry(h.frame_index).or_default();
        p.raw_seen = true;
        let truth = match (
            h.has_truth,
            h.truth_femoral.to_pose(),
            h.truth_tibial.to_pose(),
        ) {
            (0, _, _) => None,
            (_, Some(f), Some(t)) => Some((f, t)),
            _ => None,
        };
        let keep = (h.status() == Status::Ok && !pixels.is_empty()) || truth.is_some();
        if keep {
            p.raw = Some(RawFrame {
                width: h.width,
                height: h.height,
                bits: h.bits as u8,
                pixels: if h.status() == Status::Ok {
                    pixels.to_vec()
                } else {
                    Vec::new()
                },
                truth,
            });
        }
        p.capture_time_ns = h.capture_time_ns;
        p.captured_mono_ns = h.captured_mono_ns;
        p.dropped_total = h.dropped_total;
        if h.status() == Status::Ok {
            p.source = h.reason.to_option();
        } else {
            p.skipped = Some(h.reason.as_str().to_owned());
        }
        self.totals.frames_dropped = self.totals.frames_dropped.max(h.dropped_total);
        Ok(())
    }

    /// A corrected frame (recorded when the config asks for it).
    pub fn corrected_frame(
        &mut self,
        h: &FrameHeader,
        pixels: &[u16],
    ) -> Result<(), RecordingError> {
        if h.status() != Status::Ok
            || pixels.is_empty()
            || !self.is_new(h.frame_index)
            || !self.images_of(h.frame_index, h.capture_time_ns)?
        {
            return Ok(());
        }
        let frame = FrameRef {
            width: h.width,
            height: h.height,
            bits: h.bits as u8,
            pixels,
        };
        self.writer()?
            .write_corrected_frame(h.frame_index, h.capture_time_ns, frame)
    }

    /// A frame's contour points.
    pub fn contours(&mut self, h: &ContourHeader, points: &[ContourPointWire]) {
        if h.status() == Status::End || !self.is_new(h.frame_index) {
            return;
        }
        let p = self.pending.entry(h.frame_index).or_default();
        p.times_from(h.capture_time_ns, h.captured_mono_ns);
        for q in points {
            if let Some(v) = p.contour_pixels.get_mut(q.component as usize) {
                v.push(Point2::new(q.pixel[0], q.pixel[1]));
            }
        }
        p.contour_header = Some(*h);
    }

    /// A conventional pose.
    pub fn conventional(&mut self, h: &PoseHeader) {
        if h.status() == Status::End || !self.is_new(h.frame_index) {
            return;
        }
        let p = self.pending.entry(h.frame_index).or_default();
        p.times_from(h.capture_time_ns, h.captured_mono_ns);
        p.conventional[component_index(h.component())] = Some(*h);
    }

    /// A refined pose (the last message of a component's branch).
    pub fn refined(&mut self, h: &PoseHeader) {
        if h.status() == Status::End {
            self.refined_ended[component_index(h.component())] = true;
            return;
        }
        if !self.is_new(h.frame_index) {
            return;
        }
        let p = self.pending.entry(h.frame_index).or_default();
        p.times_from(h.capture_time_ns, h.captured_mono_ns);
        p.refined[component_index(h.component())] = Some(*h);
    }

    /// Which ends of the stream have arrived: raw frames, refined poses (femoral, tibial).
    pub fn ends_seen(&self) -> (bool, [bool; 2]) {
        (self.raw_ended, self.refined_ended)
    }

    /// Whether the end of the stream has come through every branch.
    pub fn stream_ended(&self) -> bool {
        self.raw_ended && self.refined_ended.iter().all(|&e| e)
    }

    /// Writes every frame that is complete, and every older one as lost. Returns the
    /// progress messages to publish (one per frame written).
    pub fn write_completed(&mut self) -> Result<Vec<ProgressHeader>, RecordingError> {
        let Some(newest_complete) = self
            .pending
            .iter()
            .rev()
            .find(|(_, p)| p.refined.iter().all(Option::is_some))
            .map(|(&k, _)| k)
        else {
            return Ok(Vec::new());
        };
        let keys: Vec<u64> = self
            .pending
            .range(..=newest_complete)
            .map(|(&k, _)| k)
            .collect();
        let mut out = Vec::with_capacity(keys.len());
        for k in keys {
            if let Some(p) = self.pending.remove(&k) {
                out.push(self.write_frame(k, p)?);
            }
        }
        Ok(out)
    }

    /// Writes what is still pending as lost and finishes the file. Returns the final
    /// progress message.
    pub fn finish_pending(&mut self) -> Result<ProgressHeader, RecordingError> {
        let pending = std::mem::take(&mut self.pending);
        let mut last = ProgressHeader::default();
        for (k, p) in pending {
            last = self.write_frame(k, p)?;
        }
        if let Some(w) = self.writer.take() {
            let path = w.finish()?;
            tracing::info!("recording finished: {}", path.display());
        }
        last.finished = 1;
        last.frames_recorded = self.totals.frames_recorded;
        last.frames_tracked = self.totals.frames_tracked;
        last.frames_lost = self.totals.frames_lost;
        Ok(last)
    }

    /// Ends the current chunk.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        match self.writer.as_mut() {
            Some(w) => w.flush(),
            None => Ok(()),
        }
    }

    /// The session's totals so far.
    pub fn totals(&self) -> RecorderTotals {
        self.totals
    }

    /// Capture → recorded latencies of the frames written so far (ns).
    pub fn latencies_ns(&self) -> &[u64] {
        &self.latencies_ns
    }

    fn write_frame(&mut self, k: u64, mut p: Pending) -> Result<ProgressHeader, RecordingError> {
        let gap = match self.resumed_after.take() {
            Some(w) if k > w + 1 => Some((w + 1, k - 1)),
            _ => None,
        };
        if let Some((a, b)) = gap {
            // Frames the old recorder took but never flushed (in a live session some of them
            // may have been capture drops: the recorder cannot tell which).
            let n = b - a + 1;
            self.totals.frames_lost += n;
            self.totals.frames_recorded += n;
            self.writer()?.write_log(
                p.capture_time_ns,
                LogLevel::Warning,
                "pipeline",
                &format!("frames {a}–{b} lost: the recorder restarted before writing them"),
            )?;
        }
        let complete = p.refined.iter().all(Option::is_some);
        let mut stamps = p.contour_header.map(|c| c.stamps).unwrap_or_default();
        let mut components: Vec<ComponentResult> = Vec::with_capacity(2);
        for (i, c) in COMPONENTS.into_iter().enumerate() {
            let conv = p.conventional[i];
            let refd = p.refined[i];
            if let Some(r) = &refd {
                stamps = stamps.merged(&r.stamps);
            }
            let ok = |h: &Option<PoseHeader>| {
                h.filter(|h| h.status() == Status::Ok)
                    .and_then(|h| h.pose.to_pose())
            };
            let failure = match (&refd, &p.skipped) {
                (_, Some(why)) => Some(format!("skipped: {why}")),
                (None, None) => Some(format!("{LOST_FAILURE} (no {} result arrived)", c.name())),
                (Some(r), None) if r.status() != Status::Ok => Some(r.reason.as_str().to_owned()),
                _ => None,
            };
            components.push(ComponentResult {
                contour_pixels: p.contour_pixels[i].clone(),
                conventional: ok(&conv),
                refined: ok(&refd),
                conventional_rmsd_mm: conv
                    .filter(|h| h.status() == Status::Ok)
                    .map_or(f64::NAN, |h| h.rmsd_mm),
                rmsd_mm: refd
                    .filter(|h| h.status() == Status::Ok)
                    .map_or(f64::NAN, |h| h.rmsd_mm),
                iterations: refd.map_or(0, |h| h.iterations),
                points: conv.map_or(0, |h| h.points),
                failure,
                start: p.contour_header.map(|h| h.predictions[i].start_source()),
            });
        }
        let tibial = components.pop().unwrap_or_default();
        let femoral = components.pop().unwrap_or_default();
        let kinematics = match (&femoral.refined, &tibial.refined) {
            (Some(f), Some(t)) => Some(self.knee.kinematics(f, t)),
            _ => None,
        };
        let lost = !complete && p.skipped.is_none();
        let skipped = p.skipped.is_some();
        if lost {
            self.totals.frames_lost += 1;
        }
        if skipped {
            self.totals.frames_skipped += 1;
        }
        if kinematics.is_some() {
            self.totals.frames_tracked += 1;
        }
        self.totals.frames_recorded += 1;
        let latency = if p.captured_mono_ns > 0 {
            monotonic_ns().saturating_sub(p.captured_mono_ns)
        } else {
            0
        };

        if complete && !skipped {
            self.latencies_ns.push(latency);
        }
        let recovering: Vec<String> = COMPONENTS
            .iter()
            .zip(p.contour_header.iter().flat_map(|c| c.predictions))
            .filter(|(_, pr)| pr.recovering != 0)
            .map(|(c, pr)| {
                if pr.recovering == RECOVER_FROM_PARTNER {
                    format!(
                        "{}: from the {} pose and the last knee pose",
                        c.name(),
                        c.partner().name()
                    )
                } else {
                    format!("{}: from its last good pose", c.name())
                }
            })
            .collect();
        // A re-initialised track's poses start afresh: the filter must not pull them back
        // towards the poses it lost.
        if !recovering.is_empty()
            && let Some(f) = &mut self.kinematics_filter
        {
            f.reset();
        }
        let kinematics_filtered = match (&mut self.kinematics_filter, &kinematics) {
            (Some(f), Some(k)) => Some(f.update(p.capture_time_ns, k)),
            _ => None,
        };
        let mut notes = Vec::new();
        if let Some((a, b)) = gap {
            notes.push(format!(
                "frames {a}–{b} lost: the recorder restarted before writing them"
            ));
        }
        // The first frame after a recorder restart may itself be lost: results published
        // before the new recorder subscribed never reach it.
        if lost {
            notes.push("frame lost in the pipeline (a stage stopped or restarted)".to_owned());
        }
        // Said even of a lost frame: the kinematics filter restarts here, visibly.
        if !recovering.is_empty() {
            notes.push(format!(
                "track lost, warm start re-initialised ({})",
                recovering.join("; ")
            ));
        }
        let images_recorded = p.images != Some(false);
        if !images_recorded {
            self.totals.frames_without_images += 1;
            notes.push("its images not recorded: the disk is short of room".to_owned());
        }
        let note = (!notes.is_empty()).then(|| notes.join("; "));
        if tracing::enabled!(tracing::Level::DEBUG) {
            let timeline: Vec<String> = StageId::ALL
                .iter()
                .filter(|&&s| stamps.done_mono_ns[s as usize] > 0)
                .map(|&s| {
                    let done = stamps.done_mono_ns[s as usize].saturating_sub(p.captured_mono_ns);
                    format!("{} {:.1}", s.name(), done as f64 * 1e-6)
                })
                .collect();
            tracing::debug!(
                "frame {k}: stages done at (ms after capture) {}; recorded at {:.1}",
                timeline.join(", "),
                latency as f64 * 1e-6
            );
        }
        let stage_latency_ns = StageId::ALL
            .iter()
            .filter(|&&s| s != StageId::Recorder && stamps.busy_ns[s as usize] > 0)
            .map(|&s| (s.name().to_owned(), stamps.busy_ns[s as usize]))
            .collect();
        let result = FrameResult {
            frame_index: k,
            capture_time_ns: p.capture_time_ns,
            femoral,
            tibial,
            kinematics,
            kinematics_filtered,
            diagnostics: FrameDiagnostics {
                stage_latency_ns,
                capture_to_record_ns: latency,
                source: p.source.clone(),
                dropped_frames_total: p.dropped_total,
                lost_frames_total: self.totals.frames_lost,
                note: note.clone(),
            },
        };
        // For /log: the gap has its own line already.
        let side_note = if gap.is_some() {
            (lost && notes.len() > 1).then(|| notes[1..].join("; "))
        } else {
            note.clone().filter(|_| lost || skipped)
        };
        let w = self.writer()?;
        w.write_frame_result(&result)?;
        // The frame after its results: the poses are recorded first (the latency's end).
        if let Some(raw) = p.raw.take() {
            if !raw.pixels.is_empty() && images_recorded {
                let frame = FrameRef {
                    width: raw.width,
                    height: raw.height,
                    bits: raw.bits,
                    pixels: &raw.pixels,
                };
                w.write_raw_frame(k, p.capture_time_ns, frame)?;
            }
            if let Some((f, t)) = &raw.truth {
                w.write_ground_truth(k, p.capture_time_ns, f, t)?;
            }
        }
        if let Some(why) = &result.femoral.failure.as_ref().filter(|_| skipped) {
            w.write_log(
                p.capture_time_ns,
                LogLevel::Warning,
                "pipeline",
                &format!("frame {k} {why}"),
            )?;
        } else if let Some(n) = side_note {
            w.write_log(
                p.capture_time_ns,
                LogLevel::Warning,
                "pipeline",
                &format!("frame {k}: {n}"),
            )?;
        }
        self.written_up_to = Some(self.written_up_to.map_or(k, |w| w.max(k)));
        Ok(ProgressHeader {
            frame_index: k,
            frames_recorded: self.totals.frames_recorded,
            frames_tracked: self.totals.frames_tracked,
            frames_lost: self.totals.frames_lost,
            finished: 0,
            _pad: 0,
            recorded_mono_ns: monotonic_ns(),
        })
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::kinematics::{ImplantFrames, Side};
    use crate::model::Component;
    use crate::pipeline::messages::{PoseWire, Reason};
    use crate::recording::track::TrackSessionInfo;
    use crate::synthetic::world::{SynthSettings, SyntheticWorld};

    fn refined(world: &SyntheticWorld, k: u64, component: usize) -> PoseHeader {
        let truth = world.truth()[k as usize];
        let pose = [truth.camera_from_femoral, truth.camera_from_tibial][component];
        PoseHeader {
            frame_index: k,
            capture_time_ns: world.capture_time_ns(k as usize),
            component: component as u32,
            status: Status::Ok as u32,
            pose: PoseWire::from(&pose),
            conventional: PoseWire::from(&pose),
            rmsd_mm: 0.2,
            ..Default::default()
        }
    }

    /// A synthetic right knee's session, as the recorder's tests write it.
    fn session_info(world: &SyntheticWorld) -> TrackSessionInfo<'_> {
        TrackSessionInfo {
            scope: world.renderer().scope(),
            distortion: None,
            femoral_mesh: world.femoral_mesh(),
            tibial_mesh: world.tibial_mesh(),
            side: Side::Right,
            implant_frames: ImplantFrames::default(),
            config_toml: "",
            source: "synthetic",
            metadata: BTreeMap::new(),
            start_time_ns: 0,
            annotate_outlines: false,
        }
    }

    /// Frame index, frames recorded, tracked and lost of each progress message.
    fn totals_of(progress: &[ProgressHeader]) -> Vec<(u64, u64, u64, u64)> {
        progress
            .iter()
            .map(|p| {
                (
                    p.frame_index,
                    p.frames_recorded,
                    p.frames_tracked,
                    p.frames_lost,
                )
            })
            .collect()
    }

    /// A frame's raw header that arrives after its first results still gives the frame its
    /// source and truth; a second copy of it changes nothing.
    #[test]
    fn a_raw_frame_after_its_results_still_counts() -> Result<(), Box<dyn std::error::Error>> {
        let world = SynthSettings {
            frames: 2,
            anatomy: false,
            ..SynthSettings::default()
        };
        let world = SyntheticWorld::new(world)?;
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("late-raw.mcap");
        let info = session_info(&world);
        let knee = KneeJoint::in_model_frames(Side::Right);
        let mut r = RecorderStage::new(TrackWriter::create(&path, &info)?, knee, None);
        let truth = world.truth()[0];
        let raw = |source: &str| FrameHeader {
            frame_index: 0,
            capture_time_ns: world.capture_time_ns(0),
            status: Status::Ok as u32,
            has_truth: 1,
            truth_femoral: PoseWire::from(&truth.camera_from_femoral),
            truth_tibial: PoseWire::from(&truth.camera_from_tibial),
            reason: Reason::new(source),
            ..Default::default()
        };
        r.refined(&refined(&world, 0, 0));
        r.raw_frame(&raw("/lab/f0.tif"), &[])?;
        r.raw_frame(&raw("/lab/other.tif"), &[])?;
        r.refined(&refined(&world, 0, 1));
        r.write_completed()?;
        r.finish_pending()?;
        let recording = crate::recording::track::TrackedRecording::open(&path)?;
        let frames = recording.frames()?;
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].diagnostics.source.as_deref(), Some("/lab/f0.tif"));
        assert_eq!(recording.ground_truth(Component::Femoral)?.len(), 1);
        Ok(())
    }

    /// A restarted recorder's running totals go on from the salvaged file's, count the
    /// frames that died with the old recorder, and count the first frame after them when
    /// it is lost itself (its note says both).
    #[test]
    fn a_resumed_recorder_continues_the_salvaged_totals() -> Result<(), Box<dyn std::error::Error>>
    {
        let world = SyntheticWorld::new(SynthSettings {
            frames: 8,
            anatomy: false,
            ..SynthSettings::default()
        })?;
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("resumed.mcap");
        let info = session_info(&world);
        // Frame 1 is in the file, written as lost.
        let salvaged = ResumeReport {
            frame_indices: [0, 1, 2].into(),
            lost_frames_total: 1,
            lost_frames_in_file: 1,
            frames_tracked: 2,
            ..ResumeReport::default()
        };
        let knee = KneeJoint::in_model_frames(Side::Right);
        let mut r = RecorderStage::resuming(TrackWriter::create(&path, &info)?, knee, &salvaged);
        // Frame 3 died with the old recorder; frame 4's tibial result was published before
        // the new recorder subscribed; frame 5 is complete.
        r.refined(&refined(&world, 4, 0));
        r.refined(&refined(&world, 5, 0));
        r.refined(&refined(&world, 5, 1));
        assert_eq!(
            totals_of(&r.write_completed()?),
            vec![(4, 5, 2, 3), (5, 6, 3, 3)]
        );
        r.finish_pending()?;
        let frames = crate::recording::track::TrackedRecording::open(&path)?.frames()?;
        let four = frames
            .iter()
            .find(|f| f.frame_index == 4)
            .ok_or("no frame 4")?;
        let note = four.diagnostics.note.as_deref().unwrap_or("");
        assert!(
            note.contains("frames 3–3 lost") && note.contains("frame lost in the pipeline"),
            "{note}"
        );
        assert_eq!(four.diagnostics.lost_frames_total, 3);

        // A second restart: the file holds frames 0–2 and 4–5 (frame 3 died unwritten with
        // the first recorder, frames 1 and 4 are written as lost). All six count as recorded,
        // as the capture counted them, or it would see one more frame in flight than there is.
        let again = ResumeReport {
            frame_indices: [0, 1, 2, 4, 5].into(),
            lost_frames_total: 3,
            lost_frames_in_file: 2,
            frames_tracked: 3,
            ..ResumeReport::default()
        };
        let path = dir.path().join("resumed-again.mcap");
        let knee = KneeJoint::in_model_frames(Side::Right);
        let mut r = RecorderStage::resuming(TrackWriter::create(&path, &info)?, knee, &again);
        r.refined(&refined(&world, 6, 0));
        r.refined(&refined(&world, 6, 1));
        assert_eq!(totals_of(&r.write_completed()?), vec![(6, 7, 4, 3)]);
        r.finish_pending()?;
        Ok(())
    }

    /// Under the reserve the frames' images (raw and corrected) are left out and everything
    /// else is recorded; each frame without its images says so, and `/log` says when they
    /// stop, when the free space cannot be told (the images stay as they were), and when (with
    /// twice the reserve free) they come back. The decision is the free space's when the
    /// frame's raw frame arrives, not when its results do, frames later.
    #[test]
    fn a_disk_short_of_room_keeps_the_results_and_drops_the_images()
    -> Result<(), Box<dyn std::error::Error>> {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicU64, Ordering};

        use prost::Message;

        use crate::recording::topics;

        const RESERVE_BYTES: u64 = 100_000_000;
        let world = SyntheticWorld::new(SynthSettings {
            frames: 6,
            anatomy: false,
            ..SynthSettings::default()
        })?;
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("short-of-room.mcap");
        let info = session_info(&world);
        let free = Arc::new(AtomicU64::new(10 * RESERVE_BYTES));
        let probe = {
            let free = Arc::clone(&free);
            // u64::MAX: the free space cannot be told.
            Box::new(move || Some(free.load(Ordering::Relaxed)).filter(|&b| b != u64::MAX))
        };
        let knee = KneeJoint::in_model_frames(Side::Right);
        let mut r = RecorderStage::new(TrackWriter::create(&path, &info)?, knee, None)
            .with_disk_reserve(RESERVE_BYTES, probe);
        let pixels = vec![100u16; 64 * 64];
        // Free space as each frame's raw and corrected frames arrive: under the reserve from
        // frame 2, unknown at 3 (the images stay left out), over the reserve (but not twice
        // it) at 4, twice it at 5. The results come after all of them, with room on the disk
        // again.
        let free_at = [
            10 * RESERVE_BYTES,
            10 * RESERVE_BYTES,
            RESERVE_BYTES - 1,
            u64::MAX,
            RESERVE_BYTES + 1,
            2 * RESERVE_BYTES,
        ];
        for (k, &bytes) in free_at.iter().enumerate() {
            let k = k as u64;
            free.store(bytes, Ordering::Relaxed);
            let h = FrameHeader {
                frame_index: k,
                capture_time_ns: world.capture_time_ns(k as usize),
                width: 64,
                height: 64,
                bits: 12,
                status: Status::Ok as u32,
                ..Default::default()
            };
            r.raw_frame(&h, &pixels)?;
            r.corrected_frame(&h, &pixels)?;
        }
        free.store(10 * RESERVE_BYTES, Ordering::Relaxed);
        for k in 0..free_at.len() as u64 {
            r.refined(&refined(&world, k, 0));
            r.refined(&refined(&world, k, 1));
            r.write_completed()?;
        }
        r.finish_pending()?;
        assert_eq!(r.totals().frames_without_images, 3);
        assert_eq!(r.totals().frames_tracked, 6);

        let recording = crate::recording::track::TrackedRecording::open(&path)?;
        assert_eq!(recording.message_count(topics::RAW_FRAMES), 3);
        assert_eq!(recording.message_count(topics::CORRECTED_FRAMES), 3);
        assert_eq!(recording.message_count(topics::FEMORAL_POSE), 6);
        let frames = recording.frames()?;
        let without: Vec<u64> = frames
            .iter()
            .filter(|f| {
                f.diagnostics
                    .note
                    .as_deref()
                    .is_some_and(|n| n.contains("images not recorded"))
            })
            .map(|f| f.frame_index)
            .collect();
        assert_eq!(without, vec![2, 3, 4]);
        let log: Vec<String> =
            recording
                .reader()
                .decode_all(topics::LOG, "foxglove.Log", |_, _, data| {
                    foxglove::schemas::Log::decode(data)
                        .map(|l| l.message)
                        .map_err(|e| e.to_string())
                })?;
        assert_eq!(log.len(), 3, "{log:?}");
        assert!(
            log[0].starts_with("frame 2:") && log[0].contains("no longer recorded"),
            "{log:?}"
        );
        assert!(
            log[1].starts_with("frame 3:") && log[1].contains("still left out"),
            "{log:?}"
        );
        assert!(
            log[2].starts_with("frame 5:") && log[2].contains("frames 2–4 were not"),
            "{log:?}"
        );
        Ok(())
    }
}
