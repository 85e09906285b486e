//! Capture adapters: where frames enter the tracker.
//!
//! The capture stage asks a [`FrameSource`] for one [`CaptureItem`] at a time and publishes
//! it. Four adapters, chosen by [`CaptureConfig`] and opened with [`open_source`]:
//!
//! | adapter | source | live | pacing | truth |
//! | --- | --- | --- | --- | --- |
//! | `synthetic` | the renderer ([`SyntheticWorld`](crate::synthetic::world::SyntheticWorld)) | yes (`paced = true`) | frame k at start + k/fps on the [`Clock`] | per frame |
//! | `images` | a directory or glob of TIFF/PNG frames | no | as fast as asked | no |
//! | `mcap` | a recording's frames topic | no | recorded intervals or as fast as asked | `/ground_truth/*/pose` at the frame's log time |
//! | `watch` | files a frame grabber writes into a folder | yes | as the files appear | no |
//!
//! * **Live** adapters ([`FrameSource::is_live`]) produce frames whether or not the pipeline is
//!   ready: the caller must not block them, and an adapter asked late delivers the current
//!   frame and counts the instants it skipped ([`FrameSource::dropped`]). **Replay** adapters
//!   wait for the caller (back-pressure) and drop nothing.
//! * A frame that cannot be delivered (unreadable file, undecodable message, a frame of
//!   another size than the session's) is a [`CaptureItem::Bad`] with a reason, and the stream
//!   goes on; only a failure of the source as a whole (directory gone, corrupt recording) is
//!   an `Err`.
//! * `frame_index` is the frame's position in the source's sequence (synthetic: the capture
//!   instant; images: the file's place in name order; mcap: the message's place in log-time
//!   order; watch: pick-up order). It increases strictly; delivered frames are consecutive
//!   unless a live adapter skipped instants or an item was [`CaptureItem::Bad`].
//! * Two times per frame: `capture_time_ns` on the capture clock (the synthetic world's or
//!   the recording's times, `frames.csv` times or a nominal rate for images, wall-clock arrival
//!   for watch: what the recorder stamps), and `arrival_ns`, the [`Clock`] reading when the
//!   frame became available to the pipeline (the system-wide monotonic clock by default, so
//!   a recorder in another process can measure capture → pose latency against it).
//! * [`FrameSource::session_context`] carries what the source knows about how its frames were
//!   taken (intrinsics, a bead-grid frame and its pitch for the distortion calibration, the
//!   camera response, implant models, start poses from pose files), so a synthetic run or a
//!   replay needs no separate calibration files. Ground truth is never used as a start pose.

mod images;
mod recorded;
mod synthetic;
mod watch;

use std::cmp::Ordering;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering as AtomicOrdering};

use serde::{Deserialize, Serialize};

use crate::imaging::{Fluoroscope, GrayFrame};
use crate::kinematics::{ImplantFrames, Side};
use crate::model::TriMesh;
use crate::pose::Pose;
use crate::recording::{RecordingError, topics};
use crate::synthetic::world::{SynthSettings, WorldError};

/// One frame as an adapter delivers it.
#[derive(Debug, Clone, PartialEq)]
pub struct CapturedFrame {
    /// Position in the source's sequence (see the module doc).
    pub frame_index: u64,
    /// Capture time on the capture clock (ns; see the module doc for each adapter's clock).
    pub capture_time_ns: u64,
    /// [`Clock`] reading when the frame became available to the pipeline (ns).
    pub arrival_ns: u64,
    /// The raw (distorted) frame as the detector gave it.
    pub frame: GrayFrame,
    /// Where it came from: a file name, `synthetic frame 17`, `mcap:/path#12`.
    pub source: String,
    /// Ground truth, when the source has it (synthetic, recordings with `/ground_truth/*`).
    pub truth: Option<FrameTruth>,
}

/// Both components' poses at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTruth {
    /// `camera_from_femoral`, mm.
    pub camera_from_femoral: Pose,
    /// `camera_from_tibial`, mm.
    pub camera_from_tibial: Pose,
}

/// What [`FrameSource::next_item`] yields.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureItem {
    /// A frame.
    Frame(CapturedFrame),
    /// A frame that could not be delivered (unreadable file, undecodable message, wrong size or
    /// bit depth): the stream goes on.
    Bad {
        /// Its position in the source's sequence.
        frame_index: u64,
        /// Its capture time, as far as known (ns).
        capture_time_ns: u64,
        /// Where it came from.
        source: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl CaptureItem {
    /// The item's position in the source's sequence.
    pub fn frame_index(&self) -> u64 {
        match self {
            CaptureItem::Frame(f) => f.frame_index,
            CaptureItem::Bad { frame_index, .. } => *frame_index,
        }
    }

    /// Where the item came from.
    pub fn source(&self) -> &str {
        match self {
            CaptureItem::Frame(f) => &f.source,
            CaptureItem::Bad { source, .. } => source,
        }
    }
}

/// A stream of frames.
pub trait FrameSource: Send {
    /// The next item; blocks as the adapter's pacing requires (a live adapter returns at the
    /// frame's capture instant). `Ok(None)`: end of stream (also after a stop request).
    /// `Err`: the source as a whole failed (the directory vanished, the recording is corrupt);
    /// the stream is over.
    fn next_item(&mut self) -> Result<Option<CaptureItem>, CaptureError>;
    /// Live adapters (synthetic paced, watch) must not be blocked: frames the pipeline cannot
    /// take are dropped. Replay adapters (images, mcap, unpaced synthetic) wait for the caller.
    fn is_live(&self) -> bool;
    /// One line for logs and the recording's metadata.
    fn describe(&self) -> String;
    /// What the source knows about how its frames were taken.
    fn session_context(&self) -> &SourceContext;
    /// Capture instants the adapter skipped because it was asked too late (live adapters).
    fn dropped(&self) -> u64 {
        0
    }
}

/// A bead-grid frame for the distortion calibration, and the grid's pitch.
#[derive(Debug, Clone, PartialEq)]
pub struct GridShot {
    /// The raw frame of the grid.
    pub frame: GrayFrame,
    /// Bead pitch (mm).
    pub pitch_mm: f64,
    /// Where it came from (for messages).
    pub source: String,
}

/// The camera response the contour detector undoes (its `response_gamma`, `offset_dn`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorResponse {
    /// Response exponent.
    pub gamma: f64,
    /// Dark level (counts).
    pub offset_dn: f64,
}

/// Calibration, models and start poses a source carries; every field is optional.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SourceContext {
    /// Intrinsic geometry of the (distortion-corrected) frames.
    pub scope: Option<Fluoroscope>,
    /// A bead-grid frame from the same session, to calibrate the distortion from.
    pub distortion_grid: Option<GridShot>,
    /// The camera response.
    pub response: Option<DetectorResponse>,
    /// A tracked recording's camera response that its config gave, not its source: the
    /// session takes the response from its own config and says where that one differs.
    pub config_response: Option<DetectorResponse>,
    /// Femoral component model (mm, outward-wound, validated).
    pub femoral_mesh: Option<TriMesh>,
    /// Tibial component model.
    pub tibial_mesh: Option<TriMesh>,
    /// The models' anatomical frames, when the source records them (a tracked recording).
    pub implant_frames: Option<ImplantFrames>,
    /// Which knee, when the source records it (a tracked recording).
    pub side: Option<Side>,
    /// How a tracked recording's frames were corrected when it was tracked (`None` for
    /// other sources): a replay corrects them the same way when the recording has no
    /// bead-grid frame to calibrate from.
    pub recorded_correction: Option<crate::recording::track::RecordedCorrection>,
    /// Start poses for the first frame: from the pose files an image adapter names or a
    /// recording's first tracked poses, never from ground truth.
    pub initial_poses: [Option<Pose>; 2],
    /// Nominal frame rate (frames/s), when the source has one.
    pub nominal_fps: Option<f64>,
    /// Number of frames the source will deliver, when known in advance (Bad items included).
    pub frame_count: Option<u64>,
}

/// How a replayed recording is paced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pacing {
    /// Sleep to reproduce the recorded intervals between frames.
    Recorded,
    /// As fast as the caller takes them.
    #[default]
    Asap,
}

fn yes() -> bool {
    true
}
fn raw_topic() -> String {
    topics::RAW_FRAMES.to_string()
}
fn any_name() -> String {
    "*".to_string()
}
fn poll_ms() -> u64 {
    50
}
fn idle_s() -> f64 {
    10.0
}
fn unreadable_s() -> f64 {
    2.0
}

/// Which adapter, and its settings (the `[capture]` table of a pipeline config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "adapter", rename_all = "lowercase", deny_unknown_fields)]
pub enum CaptureConfig {
    /// The synthetic chair rise, rendered frame by frame.
    Synthetic {
        /// The world (one trial: `world.frames` frames at `world.fps`).
        #[serde(default)]
        world: SynthSettings,
        /// Frames to deliver (the trial repeats when this is longer). Default: one trial.
        #[serde(default)]
        frames: Option<u64>,
        /// Or the run's length in seconds (`ceil(duration_s · fps)` frames).
        #[serde(default)]
        duration_s: Option<f64>,
        /// Live at `world.fps` (true) or as fast as asked, deterministic (false, for tests).
        #[serde(default = "yes")]
        paced: bool,
    },
    /// TIFF/PNG frames from a directory or a glob, in natural name order.
    Images {
        /// A directory (its `frames.csv` files if it has one, else every `.tif/.tiff/.png`) or
        /// a glob pattern such as `/data/trial3/*.tif`.
        path: String,
        /// Capture times k/fps (default: `frames.csv` beside the frames, else 7.5 fps).
        #[serde(default)]
        fps: Option<f64>,
        /// Significant bits of every frame (default: the first frame's).
        #[serde(default)]
        bits: Option<u8>,
        /// `JT_INTCALIB` or TOML calibration (default: `calibration.txt` in the directory).
        #[serde(default)]
        calibration: Option<PathBuf>,
        /// Bead-grid frame (default: `bead_grid.tif|png` in the directory).
        #[serde(default)]
        grid_frame: Option<PathBuf>,
        /// Bead-grid pitch (default: from `bead_grid.json` in the directory).
        #[serde(default)]
        grid_pitch_mm: Option<f64>,
        /// Femoral component STL, mm, outward-wound (default: `femoral.stl` in the directory).
        #[serde(default)]
        femoral: Option<PathBuf>,
        /// Tibial component STL (default: `tibial.stl` in the directory).
        #[serde(default)]
        tibial: Option<PathBuf>,
        /// `JT_EULER_312` start pose of the femoral component (first row).
        #[serde(default)]
        init_femoral: Option<PathBuf>,
        /// `JT_EULER_312` start pose of the tibial component (first row).
        #[serde(default)]
        init_tibial: Option<PathBuf>,
    },
    /// Frames from an MCAP recording.
    Mcap {
        /// The recording.
        path: PathBuf,
        /// Frames topic.
        #[serde(default = "raw_topic")]
        topic: String,
        /// `recorded` or `asap`.
        #[serde(default)]
        pacing: Pacing,
    },
    /// Frames a frame grabber writes into a folder.
    Watch {
        /// The folder.
        dir: PathBuf,
        /// File-name pattern (glob syntax, e.g. `frame_*.tif`); only `.tif/.tiff/.png` files
        /// that are not hidden are considered.
        #[serde(default = "any_name")]
        pattern: String,
        /// Also deliver the files already there at start.
        #[serde(default)]
        existing: bool,
        /// Directory polling interval (ms).
        #[serde(default = "poll_ms")]
        poll_interval_ms: u64,
        /// End the stream after this long without a new file (s).
        #[serde(default = "idle_s")]
        idle_timeout_s: f64,
        /// A complete-looking file that stays unreadable this long is Bad (s).
        #[serde(default = "unreadable_s")]
        unreadable_timeout_s: f64,
        /// Significant bits of every frame (default: the first frame's).
        #[serde(default)]
        bits: Option<u8>,
        /// `JT_INTCALIB` or TOML calibration of the frames.
        #[serde(default)]
        calibration: Option<PathBuf>,
        /// Femoral component STL, mm, outward-wound.
        #[serde(default)]
        femoral: Option<PathBuf>,
        /// Tibial component STL.
        #[serde(default)]
        tibial: Option<PathBuf>,
        /// `JT_EULER_312` start pose of the femoral component (first row).
        #[serde(default)]
        init_femoral: Option<PathBuf>,
        /// `JT_EULER_312` start pose of the tibial component (first row).
        #[serde(default)]
        init_tibial: Option<PathBuf>,
    },
}

/// Why a source cannot be opened or went away. Every variant names the file or setting.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// A capture setting is out of range.
    #[error("capture setting {name} = {value} is not valid: {why}")]
    Config {
        /// Setting name.
        name: &'static str,
        /// Its value.
        value: String,
        /// What it must satisfy.
        why: String,
    },
    /// The directory or glob holds no frames.
    #[error("{what}: no frames: {detail}")]
    NoFrames {
        /// The directory, glob or recording.
        what: String,
        /// What was looked for.
        detail: String,
    },
    /// A file-system call failed (e.g. the watched directory vanished).
    #[error("{}: {action}: {source}", .path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        action: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A side file (calibration, grid, model, pose file) cannot be used.
    #[error("{}: {detail}", .path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The recording cannot be read (names the file).
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The synthetic world cannot be built or rendered.
    #[error("synthetic capture: {0}")]
    World(#[from] WorldError),
}

/// The capture clock: what live pacing and arrival stamps read.
pub trait Clock: Send + Sync {
    /// Now (ns, monotonic).
    fn now_ns(&self) -> u64;
    /// Returns at or after `deadline_ns`.
    fn sleep_until_ns(&self, deadline_ns: u64);
}

/// `CLOCK_MONOTONIC`: system-wide, so stamps taken in different processes compare.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        if rc != 0 {
            return 0;
        }
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }

    fn sleep_until_ns(&self, deadline_ns: u64) {
        let now = self.now_ns();
        if deadline_ns > now {
            std::thread::sleep(std::time::Duration::from_nanos(deadline_ns - now));
        }
    }
}

/// A clock that moves only when told to, or when slept on (it jumps to the deadline): pacing
/// tests without timing.
#[derive(Debug, Default)]
pub struct ManualClock {
    now_ns: AtomicU64,
}

impl ManualClock {
    /// A clock at `start_ns`.
    pub fn new(start_ns: u64) -> Self {
        Self {
            now_ns: AtomicU64::new(start_ns),
        }
    }

    /// Moves the clock forward by `ns` (a slow consumer).
    pub fn advance(&self, ns: u64) {
        self.now_ns.fetch_add(ns, AtomicOrdering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.now_ns.load(AtomicOrdering::SeqCst)
    }

    fn sleep_until_ns(&self, deadline_ns: u64) {
        self.now_ns.fetch_max(deadline_ns, AtomicOrdering::SeqCst);
    }
}

/// A stop request shared between the supervisor (or a signal handler) and a source.
#[derive(Debug, Clone, Default)]
pub struct StopSignal(Arc<AtomicBool>);

impl StopSignal {
    /// A signal over an existing flag (e.g. one registered with `signal_hook::flag`).
    pub fn from_flag(flag: Arc<AtomicBool>) -> Self {
        Self(flag)
    }

    /// The underlying flag.
    pub fn flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.0)
    }

    /// Asks the source to end its stream.
    pub fn stop(&self) {
        self.0.store(true, AtomicOrdering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn is_stopped(&self) -> bool {
        self.0.load(AtomicOrdering::SeqCst)
    }
}

/// The clock and stop signal a source is opened with.
#[derive(Clone)]
pub struct OpenOptions {
    /// Pacing and arrival stamps.
    pub clock: Arc<dyn Clock>,
    /// Ends the stream when set.
    pub stop: StopSignal,
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            clock: Arc::new(MonotonicClock),
            stop: StopSignal::default(),
        }
    }
}

/// Opens the adapter `config` names. Errors name the file, directory or setting.
pub fn open_source(
    config: &CaptureConfig,
    options: &OpenOptions,
) -> Result<Box<dyn FrameSource>, CaptureError> {
    Ok(match config {
        CaptureConfig::Synthetic {
            world,
            frames,
            duration_s,
            paced,
        } => Box::new(synthetic::SyntheticSource::open(
            world.clone(),
            *frames,
            *duration_s,
            *paced,
            options.clone(),
        )?),
        CaptureConfig::Images {
            path,
            fps,
            bits,
            calibration,
            grid_frame,
            grid_pitch_mm,
            femoral,
            tibial,
            init_femoral,
            init_tibial,
        } => Box::new(images::ImageSource::open(
            images::ImageOptions {
                path,
                fps: *fps,
                bits: *bits,
                calibration: calibration.as_deref(),
                grid_frame: grid_frame.as_deref(),
                grid_pitch_mm: *grid_pitch_mm,
                femoral: femoral.as_deref(),
                tibial: tibial.as_deref(),
                init_femoral: init_femoral.as_deref(),
                init_tibial: init_tibial.as_deref(),
            },
            options.clone(),
        )?),
        CaptureConfig::Mcap {
            path,
            topic,
            pacing,
        } => Box::new(recorded::RecordingSource::open(
            path,
            topic,
            *pacing,
            options.clone(),
        )?),
        CaptureConfig::Watch {
            dir,
            pattern,
            existing,
            poll_interval_ms,
            idle_timeout_s,
            unreadable_timeout_s,
            bits,
            calibration,
            femoral,
            tibial,
            init_femoral,
            init_tibial,
        } => Box::new(watch::WatchSource::open(
            watch::WatchOptions {
                dir: dir.clone(),
                pattern,
                existing: *existing,
                poll_interval_ms: *poll_interval_ms,
                idle_timeout_s: *idle_timeout_s,
                unreadable_timeout_s: *unreadable_timeout_s,
                bits: *bits,
                calibration: calibration.as_deref(),
                models: [femoral.as_deref(), tibial.as_deref()],
                init: [init_femoral.as_deref(), init_tibial.as_deref()],
            },
            options.clone(),
        )?),
    })
}

/// Sleeps on `clock` until `deadline_ns` in slices, so a stop request is seen within 50 ms.
/// Returns false if stopped first.
fn sleep_until(clock: &dyn Clock, deadline_ns: u64, stop: &StopSignal) -> bool {
    const SLICE_NS: u64 = 50_000_000;
    loop {
        if stop.is_stopped() {
            return false;
        }
        let now = clock.now_ns();
        if now >= deadline_ns {
            return true;
        }
        clock.sleep_until_ns(deadline_ns.min(now + SLICE_NS));
    }
}

/// Keeps a replayed session's frames one size and bit depth: the first good frame (or the
/// configured `bits`) sets them.
#[derive(Debug, Default)]
struct ShapeCheck {
    size: Option<(u32, u32)>,
    bits: Option<u8>,
    bits_fixed: bool,
}

impl ShapeCheck {
    fn new(bits: Option<u8>) -> Result<Self, CaptureError> {
        if let Some(b) = bits
            && !(1..=16).contains(&b)
        {
            return Err(CaptureError::Config {
                name: "bits",
                value: b.to_string(),
                why: "must be 1 to 16".into(),
            });
        }
        Ok(Self {
            size: None,
            bits,
            bits_fixed: bits.is_some(),
        })
    }

    /// Frames must be `size` (the calibration's, where it says) rather than the first good
    /// frame's: an odd first frame is then the one reported, not every frame after it.
    fn with_size(mut self, size: Option<(u32, u32)>) -> Self {
        self.size = size.or(self.size);
        self
    }

    /// The frame relabelled to the session's bit depth, or why it does not fit the session.
    fn check(&mut self, mut frame: GrayFrame) -> Result<GrayFrame, String> {
        if let Some((w, h)) = self.size
            && (frame.width, frame.height) != (w, h)
        {
            return Err(format!(
                "frame is {}×{} pixels but the session's frames are {w}×{h}",
                frame.width, frame.height
            ));
        }
        let max = frame.pixels.iter().copied().max().unwrap_or(0);
        let needed = (16 - max.leading_zeros()) as u8;
        match self.bits {
            Some(bits) if needed > bits => {
                return Err(if self.bits_fixed {
                    format!("a sample of {max} does not fit the configured {bits} bits")
                } else {
                    format!(
                        "a sample of {max} needs {needed} bits but the session's first frame had \
                         {bits} (set the adapter's `bits`)"
                    )
                });
            }
            Some(bits) => frame.bits = bits,
            None => self.bits = Some(frame.bits),
        }
        self.size = Some((frame.width, frame.height));
        Ok(frame)
    }
}

/// Natural order of names: digit runs compare as numbers, so `frame_2` sorts before
/// `frame_10`; names equal that way fall back to plain order.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    fn chunks(s: &str) -> Vec<(bool, &str)> {
        let mut out = Vec::new();
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                out.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        out
    }
    if a.is_empty() || b.is_empty() {
        return a.cmp(b);
    }
    let (ca, cb) = (chunks(a), chunks(b));
    for ((da, sa), (db, sb)) in ca.iter().zip(cb.iter()) {
        let ord = if *da && *db {
            let (ta, tb) = (sa.trim_start_matches('0'), sb.trim_start_matches('0'));
            ta.len().cmp(&tb.len()).then_with(|| ta.cmp(tb))
        } else {
            sa.cmp(sb)
        };
        if ord != Ordering::Equal {
            return ord;
        }
    }
    ca.len().cmp(&cb.len()).then_with(|| a.cmp(b))
}

/// Whether a file name is a frame file (`.tif`, `.tiff`, `.png`, any case) and not hidden
/// (writers' temporary files are usually hidden).
fn is_frame_file_name(name: &str) -> bool {
    if name.starts_with('.') {
        return false;
    }
    let lower = name.to_ascii_lowercase();
    lower.ends_with(".tif") || lower.ends_with(".tiff") || lower.ends_with(".png")
}

/// Reads a calibration for frames of `size_px`.
fn read_scope(path: &std::path::Path, size_px: (u32, u32)) -> Result<Fluoroscope, CaptureError> {
    crate::imaging::jointtrack::read_calibration(path, size_px).map_err(|e| CaptureError::File {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order_reads_numbers_as_numbers() {
        let mut names = vec![
            "frame_10.tif",
            "frame_2.tif",
            "frame_1.tif",
            "frame_02.tif",
            "a.tif",
            "frame_1a.tif",
        ];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            names,
            [
                "a.tif",
                "frame_1.tif",
                "frame_1a.tif",
                "frame_02.tif",
                "frame_2.tif",
                "frame_10.tif"
            ]
        );
        assert_eq!(natural_cmp("", "a"), Ordering::Less);
    }

    #[test]
    fn shape_check_keeps_one_size_and_depth() {
        let frame = |w, h, max: u16, bits| GrayFrame {
            width: w,
            height: h,
            bits,
            pixels: {
                let mut p = vec![0u16; (w * h) as usize];
                p[0] = max;
                p
            },
        };
        let mut check = ShapeCheck::new(None).unwrap_or_default();
        assert_eq!(check.check(frame(16, 16, 4000, 12)).map(|f| f.bits), Ok(12));
        // A darker frame is relabelled to the session's 12 bits.
        assert_eq!(check.check(frame(16, 16, 900, 10)).map(|f| f.bits), Ok(12));
        assert!(check.check(frame(16, 16, 9000, 14)).is_err());
        let wrong = check.check(frame(32, 16, 100, 8));
        assert!(wrong.is_err_and(|e| e.contains("32×16")));
        let mut fixed = ShapeCheck::new(Some(12)).unwrap_or_default();
        assert_eq!(fixed.check(frame(16, 16, 200, 8)).map(|f| f.bits), Ok(12));
        assert!(ShapeCheck::new(Some(17)).is_err());
    }

    #[test]
    fn config_parses_each_adapter_and_refuses_unknown_fields() {
        let parse = |s: &str| toml::from_str::<CaptureConfig>(s);
        let synth =
            parse("adapter = \"synthetic\"\nframes = 3\npaced = false\n[world]\nfps = 10.0\n");
        match synth {
            Ok(CaptureConfig::Synthetic {
                world,
                frames,
                paced,
                ..
            }) => {
                assert_eq!(frames, Some(3));
                assert!(!paced);
                assert_eq!(world.fps, 10.0);
                assert_eq!(world.frames, SynthSettings::default().frames);
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            parse("adapter = \"mcap\"\npath = \"x.mcap\"\n"),
            Ok(CaptureConfig::Mcap { ref topic, pacing: Pacing::Asap, .. }) if topic == topics::RAW_FRAMES
        ));
        assert!(matches!(
            parse("adapter = \"watch\"\ndir = \"in\"\n"),
            Ok(CaptureConfig::Watch {
                poll_interval_ms: 50,
                existing: false,
                ..
            })
        ));
        assert!(matches!(
            parse("adapter = \"images\"\npath = \"d/*.tif\"\nfps = 30.0\n"),
            Ok(CaptureConfig::Images {
                fps: Some(30.0),
                ..
            })
        ));
        assert!(parse("adapter = \"mcap\"\npath = \"x.mcap\"\npace = \"asap\"\n").is_err());
        assert!(parse("adapter = \"camera\"\n").is_err());
        assert!(parse("adapter = \"mcap\"\npath = \"x\"\npacing = \"fast\"\n").is_err());
    }

    #[test]
    fn manual_clock_jumps_to_deadlines_and_stop_ends_sleeps() {
        let clock = ManualClock::new(100);
        let stop = StopSignal::default();
        assert!(sleep_until(&clock, 1_000_000_000, &stop));
        assert_eq!(clock.now_ns(), 1_000_000_000);
        clock.advance(5);
        assert_eq!(clock.now_ns(), 1_000_000_005);
        stop.stop();
        assert!(!sleep_until(&clock, 2_000_000_000, &stop));
        let mono = MonotonicClock;
        let (a, b) = (mono.now_ns(), mono.now_ns());
        assert!(a > 0 && b >= a);
    }
}
