//! Session recordings as MCAP files: raw fluoroscopy frames, ground-truth poses, calibration
//! shots, run metadata and attachments in one self-contained file that Foxglove, the official
//! MCAP readers and our own replay can open.
//!
//! Why MCAP with the Foxglove well-known schemas: a recording must be viewable without our code
//! (Foxglove's Image and 3D panels understand `foxglove.RawImage` and `foxglove.PoseInFrame`),
//! checkable by independent tools (the Python `mcap` reader validates CRCs and decodes every
//! message against the schema embedded in the file), and replayable bit-exactly (frames are
//! stored as lossless 16-bit `RawImage`s, never as lossy compressed images).
//!
//! * [`SessionWriter`] writes one session through a temporary sibling file and renames it into
//!   place only in [`SessionWriter::finish`], so a crashed or abandoned recording never leaves
//!   a file that looks complete.
//! * [`SessionReader`] maps a finished file, checks it (magic, footer, data-section CRC, summary
//!   CRC), and decodes frames lazily one at a time, so a long 1024² recording never sits in memory
//!   decoded.
//!
//! Units: times are nanoseconds (`_ns`, any epoch; the writer uses the capture clock), poses are
//! `camera_from_model` with translations in millimetres in the API and in metres inside the file
//! (the `foxglove.PoseInFrame` schema requires metres).

pub(crate) mod convert;
mod reader;
pub mod session;
pub mod track;
mod writer;

pub use reader::{AttachmentInfo, Frames, SessionReader, TopicInfo};
pub use session::RecordedSession;
pub use track::{
    ComponentResult, FrameDiagnostics, FrameResult, LogLevel, ResumeReport, TrackSessionInfo,
    TrackWriter, TrackedRecording,
};
pub use writer::SessionWriter;

use std::path::PathBuf;

use crate::pose::Pose;

/// Topic names, in one place so the recorder, the replay and the tests cannot drift apart.
pub mod topics {
    /// Raw detector frames of the tracked sequence (`foxglove.RawImage`, `mono16`).
    pub const RAW_FRAMES: &str = "/fluoro/raw";
    /// Ground-truth femoral component pose (`foxglove.PoseInFrame`), synthetic sessions only.
    pub const GROUND_TRUTH_FEMORAL_POSE: &str = "/ground_truth/femoral/pose";
    /// Ground-truth tibial component pose (`foxglove.PoseInFrame`), synthetic sessions only.
    pub const GROUND_TRUTH_TIBIAL_POSE: &str = "/ground_truth/tibial/pose";
    /// Grood–Suntay kinematics of the ground-truth poses (`fluorotrack.Kinematics`), written
    /// beside them by the tracking recorder so a viewer plots `/kinematics` against the truth.
    pub const GROUND_TRUTH_KINEMATICS: &str = "/ground_truth/kinematics";
    /// Raw frames of the distortion-calibration bead grid (`foxglove.RawImage`).
    pub const CALIBRATION_BEAD_GRID: &str = "/calibration/bead_grid/raw";
    /// Raw frames of the intrinsic-calibration cage (`foxglove.RawImage`).
    pub const CALIBRATION_CAGE: &str = "/calibration/cage/raw";
    /// Distortion-corrected frames a tracker saw (`foxglove.RawImage`, optional).
    pub const CORRECTED_FRAMES: &str = "/fluoro/corrected";
    /// Contours and projected outlines in corrected-image pixels (`foxglove.ImageAnnotations`).
    pub const CORRECTED_ANNOTATIONS: &str = "/fluoro/corrected/annotations";
    /// The same annotations mapped into raw-image pixels (`foxglove.ImageAnnotations`).
    pub const RAW_ANNOTATIONS: &str = "/fluoro/raw/annotations";
    /// Refined femoral pose, `camera_from_femoral` (`foxglove.PoseInFrame`).
    pub const FEMORAL_POSE: &str = "/femoral/pose";
    /// Refined tibial pose, `camera_from_tibial` (`foxglove.PoseInFrame`).
    pub const TIBIAL_POSE: &str = "/tibial/pose";
    /// Conventional (pre-refinement) femoral pose (`foxglove.PoseInFrame`).
    pub const FEMORAL_POSE_CONVENTIONAL: &str = "/femoral/pose_conventional";
    /// Conventional (pre-refinement) tibial pose (`foxglove.PoseInFrame`).
    pub const TIBIAL_POSE_CONVENTIONAL: &str = "/tibial/pose_conventional";
    /// Source → femoral and source → tibial at the refined poses (`foxglove.FrameTransforms`).
    pub const TRANSFORMS: &str = "/tf";
    /// Both implant meshes in their component frames (`foxglove.SceneUpdate`, once).
    pub const IMPLANTS: &str = "/implants";
    /// Grood–Suntay knee kinematics per frame (`fluorotrack.Kinematics`).
    pub const KINEMATICS: &str = "/kinematics";
    /// Knee kinematics through the causal filter of [`crate::kinematics::filter`] (the
    /// lateral shift smoothed by default, the rest as on [`KINEMATICS`]).
    pub const KINEMATICS_FILTERED: &str = "/kinematics/filtered";
    /// Per-frame tracker diagnostics (`fluorotrack.Diagnostics`).
    pub const DIAGNOSTICS: &str = "/diagnostics";
    /// Log lines of the pipeline's stages (`foxglove.Log`).
    pub const LOG: &str = "/log";
}

/// Metadata-record and attachment names a session uses, in one place like [`topics`].
pub mod names {
    /// Metadata record with the session's parameters (generator, frames, rate, seed, dose).
    pub const SESSION_METADATA: &str = "fluorotrack.session";
    /// Metadata record with the ideal imaging geometry (principal distance, offsets, pitch).
    pub const CALIBRATION_METADATA: &str = "fluorotrack.calibration";
    /// Metadata record with the image-intensifier distortion model.
    pub const DISTORTION_METADATA: &str = "fluorotrack.distortion";
    /// Attachment: the full session settings (TOML).
    pub const SETTINGS_ATTACHMENT: &str = "session/settings.toml";
    /// Attachment: the fluoroscope calibration as `JT_INTCALIB` text.
    pub const CALIBRATION_ATTACHMENT: &str = "calibration/jt_intcalib.txt";
    /// Attachment: the image-intensifier distortion model (TOML, ideal → distorted pixels).
    pub const DISTORTION_ATTACHMENT: &str = "calibration/distortion.toml";
    /// Attachment: the bead-grid phantom's truth (JSON).
    pub const BEAD_GRID_TRUTH_ATTACHMENT: &str = "calibration/bead_grid.json";
    /// Attachment: the calibration cage's truth (JSON).
    pub const CAGE_TRUTH_ATTACHMENT: &str = "calibration/calibration_cage.json";
    /// Attachment: ground-truth femoral poses, `JT_EULER_312`.
    pub const FEMORAL_TRUTH_ATTACHMENT: &str = "ground_truth/fem.jts";
    /// Attachment: ground-truth tibial poses, `JT_EULER_312`.
    pub const TIBIAL_TRUTH_ATTACHMENT: &str = "ground_truth/tib.jts";
    /// Attachment: ground-truth knee kinematics (CSV).
    pub const KINEMATICS_TRUTH_ATTACHMENT: &str = "ground_truth/kinematics.csv";
    /// Attachment: the femoral component model (binary STL).
    pub const FEMORAL_MODEL_ATTACHMENT: &str = "implants/femoral.stl";
    /// Attachment: the tibial component model (binary STL).
    pub const TIBIAL_MODEL_ATTACHMENT: &str = "implants/tibial.stl";
    /// Metadata record of a tracking session (source, side, version, extra metadata).
    pub const TRACK_METADATA: &str = "fluorotrack.track";
    /// Attachment: the fluoroscope calibration in its TOML form (`[fluoroscope]`).
    pub const CALIBRATION_TOML_ATTACHMENT: &str = "calibration/fluoroscope.toml";
    /// Attachment: the distortion calibration a tracker applied (`DistortionCalibration`
    /// TOML, distorted → corrected pixels; unlike [`DISTORTION_ATTACHMENT`], a synthetic
    /// session's ideal → distorted model).
    pub const DISTORTION_CALIBRATION_ATTACHMENT: &str = "calibration/distortion_calibration.toml";
    /// Attachment: the resolved run configuration of a tracking session (TOML).
    pub const CONFIG_ATTACHMENT: &str = "config/run.toml";
    /// Media type of TOML attachments.
    pub const TOML_MEDIA_TYPE: &str = "application/toml";
    /// Media type of STL attachments (what Foxglove's model primitives expect).
    pub const STL_MEDIA_TYPE: &str = "model/stl";
    /// Media type of JSON attachments.
    pub const JSON_MEDIA_TYPE: &str = "application/json";
    /// Media type of CSV attachments.
    pub const CSV_MEDIA_TYPE: &str = "text/csv";
    /// Media type of plain-text attachments.
    pub const TEXT_MEDIA_TYPE: &str = "text/plain";
}

/// Name of the channel-metadata key that stores a frame topic's significant bits.
///
/// `foxglove.RawImage` has no field for it, and a 12-bit detector's frames would otherwise come
/// back as 16-bit; the reader falls back to the encoding's full depth when the key is absent
/// (files written by other tools).
pub const SIGNIFICANT_BITS_KEY: &str = "fluorotrack.significant_bits";

/// Frames are the imaging module's grey frames (`pixels[row * width + col]`, row 0 at the
/// top, every sample below `2^bits`).
pub use crate::imaging::GrayFrame;

/// One decoded frame of a recording, with the times needed to replay it in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TimedFrame {
    /// MCAP log time (ns): the capture instant for files we write; the replay clock.
    pub log_time_ns: u64,
    /// Per-channel sequence number (0, 1, ... for files we write): gaps show dropped frames.
    pub sequence: u32,
    /// The image's own `timestamp` field (ns), when the message has one.
    pub timestamp_ns: Option<u64>,
    /// Coordinate frame of the image (`RawImage.frame_id`).
    pub frame_id: String,
    /// The pixels.
    pub frame: GrayFrame,
}

/// One pose sample of a recording, converted back to the library's conventions.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedPose {
    /// MCAP log time (ns).
    pub log_time_ns: u64,
    /// Per-channel sequence number.
    pub sequence: u32,
    /// The message's own `timestamp` field (ns), when present.
    pub timestamp_ns: Option<u64>,
    /// Frame the pose is expressed in (`PoseInFrame.frame_id`).
    pub frame_id: String,
    /// `camera_from_model`, translation in mm.
    pub pose: Pose,
}

/// The poses of `poses` by log time, the first one where several share a time.
///
/// A recording files each frame's results and truth at its capture time, and a replay skips a
/// second frame at one instant (`pipeline::capture`), so the first message at a time is the
/// one that belongs to the frame tracked there.
pub fn poses_by_time(poses: Vec<TimedPose>) -> std::collections::HashMap<u64, Pose> {
    let mut by_time = std::collections::HashMap::with_capacity(poses.len());
    for p in poses {
        by_time.entry(p.log_time_ns).or_insert(p.pose);
    }
    by_time
}

/// Why a recording could not be written or read. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// An operating-system call on the file failed.
    #[error("{}: {action}: {source}", .path.display())]
    Io {
        /// The recording (or, for the writer, its target path).
        path: PathBuf,
        /// What was being done, e.g. "cannot create the temporary file .x.mcap.partial-PID".
        action: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The file is not an MCAP file at all.
    #[error("{}: not an MCAP file: {detail}", .path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        detail: String,
    },
    /// The file starts like an MCAP file but its end is missing.
    #[error(
        "{}: truncated MCAP file ({detail}); the recording was not finished (the writer crashed or is still running)",
        .path.display()
    )]
    Truncated {
        /// The file.
        path: PathBuf,
        /// What is missing.
        detail: String,
    },
    /// A checksum stored in the file does not match its contents.
    #[error(
        "{}: {what} CRC mismatch (stored {stored:08x}, computed {computed:08x}): the file is corrupt",
        .path.display()
    )]
    CrcMismatch {
        /// The file.
        path: PathBuf,
        /// Which checksum ("data section", "summary section", "chunk", "attachment").
        what: &'static str,
        /// Value stored in the file.
        stored: u32,
        /// Value computed from the bytes.
        computed: u32,
    },
    /// The MCAP library rejected the file's structure, or failed while writing.
    #[error("{}: {context}: {source}", .path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What was being read or written.
        context: String,
        /// Underlying error.
        source: mcap::McapError,
    },
    /// A topic is missing or does not carry the expected schema.
    #[error("{}: topic {topic}: {detail}", .path.display())]
    Topic {
        /// The file.
        path: PathBuf,
        /// The topic asked for.
        topic: String,
        /// What is wrong.
        detail: String,
    },
    /// One message could not be decoded; readers skip it and go on.
    #[error(
        "{}: topic {topic}, sequence {sequence}, log time {log_time_ns} ns: {detail}",
        .path.display()
    )]
    BadMessage {
        /// The file.
        path: PathBuf,
        /// Topic of the message.
        topic: String,
        /// Its sequence number.
        sequence: u32,
        /// Its log time.
        log_time_ns: u64,
        /// What is wrong.
        detail: String,
    },
    /// The caller asked the writer for something it cannot record (bad frame, duplicate name,
    /// time out of range, topic reused with another schema).
    #[error("{}: {detail}", .path.display())]
    InvalidInput {
        /// The recording being written.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
}

impl RecordingError {
    /// Maps an MCAP library error, lifting CRC failures into [`RecordingError::CrcMismatch`]
    /// so callers (and messages) see "corrupt" rather than a parse detail.
    fn from_mcap(path: &std::path::Path, context: impl Into<String>, e: mcap::McapError) -> Self {
        let crc = |what, stored, computed| RecordingError::CrcMismatch {
            path: path.to_path_buf(),
            what,
            stored,
            computed,
        };
        match e {
            mcap::McapError::BadChunkCrc { saved, calculated } => crc("chunk", saved, calculated),
            mcap::McapError::BadDataCrc { saved, calculated } => {
                crc("data section", saved, calculated)
            }
            mcap::McapError::BadSummaryCrc { saved, calculated } => {
                crc("summary section", saved, calculated)
            }
            mcap::McapError::BadAttachmentCrc { saved, calculated } => {
                crc("attachment", saved, calculated)
            }
            source => RecordingError::Mcap {
                path: path.to_path_buf(),
                context: context.into(),
                source,
            },
        }
    }
}

#[cfg(test)]
mod tests;
