//! The tracking recorder: one tracking session as one MCAP file with Foxglove well-known
//! schemas, written frame by frame while the trial runs (issue 5, item 6), and read back for
//! evaluation and replay comparisons.
//!
//! # Writing
//!
//! ```text
//! let mut w = TrackWriter::create(path, &info)?;      // attachments, metadata, /implants
//! for each frame, in capture order:
//!     w.write_raw_frame(k, t, frame)?;                 // /fluoro/raw (optional)
//!     w.write_corrected_frame(k, t, corrected)?;       // /fluoro/corrected (optional)
//!     w.write_ground_truth(k, t, &fem, &tib)?;         // synthetic / replayed sessions
//!     w.write_frame_result(&result)?;                  // poses, /tf, kinematics, diagnostics,
//!                                                      // annotations
//!     w.write_log(t, LogLevel::Info, "stage", "...")?; // whenever a stage has something to say
//!     about once a second: w.flush()?;                 // a crash loses at most this much
//! w.finish()?;                                         // summary, index, rename into place
//! ```
//!
//! After a crash (`kill -9`, power loss after a flush) the temporary `.NAME.partial-PID` file
//! of the dead writer holds every chunk flushed before it; [`TrackWriter::create_resuming`]
//! copies all of it into a new writer for the same path and says which frames it held.
//!
//! # What a session holds
//!
//! | topic | schema | per |
//! | --- | --- | --- |
//! | `/fluoro/raw`, `/fluoro/corrected` | `foxglove.RawImage` mono16 | frame (optional) |
//! | `/fluoro/corrected/annotations`, `/fluoro/raw/annotations` | `foxglove.ImageAnnotations` | result |
//! | `/femoral/pose`, `/tibial/pose` (refined), `/…/pose_conventional` | `foxglove.PoseInFrame` | result with that pose |
//! | `/ground_truth/{femoral,tibial}/pose` | `foxglove.PoseInFrame` | frame with truth |
//! | `/ground_truth/kinematics` | `fluorotrack.Kinematics` of the truth poses | frame with truth |
//! | `/tf` | `foxglove.FrameTransforms` (fluoroscope → femoral, → tibial; femoral → femoral_anatomical, tibial → tibial_anatomical where `implant_frames` are given) | result with a pose |
//! | `/implants` | `foxglove.SceneUpdate` (both meshes, binary STL, mm → m scale) | session |
//! | `/kinematics` | `fluorotrack.Kinematics` (deg, mm) | result with both poses |
//! | `/kinematics/filtered` | `fluorotrack.Kinematics`, causally filtered ([`crate::kinematics::filter`]) | result with both poses, filter on |
//! | `/diagnostics` | `fluorotrack.Diagnostics` | result |
//! | `/log` | `foxglove.Log` | log line |
//!
//! Attachments: `calibration/jt_intcalib.txt` and `calibration/fluoroscope.toml` (the geometry
//! the tracker used), `calibration/distortion_calibration.toml` (when the tracker corrected
//! distortion), `config/run.toml`, `implants/femoral.stl`, `implants/tibial.stl`; metadata
//! record `fluorotrack.track` (generator, source, side, version, and the caller's extras).
//!
//! Every message's log time is its frame's capture time (the session start for `/implants`
//! and the attachments), never the wall clock, and nothing else varies between runs, so the
//! same calls give byte-identical files (what replay determinism is checked with).
//!
//! Units: the API speaks `camera_from_model` poses in mm and kinematics in radians; the file
//! holds metres (the PoseInFrame and FrameTransform schemas' unit) and, in `/kinematics`,
//! degrees (an output edge that Foxglove plots directly).

mod export;
mod outline;
mod read;
mod salvage;
pub mod schema;

pub use export::{LabFiles, NOT_RECORDED};
pub use outline::{OUTLINE_POINT_BUDGET, projected_outline};
pub use read::{
    CarriedOver, RESPONSE_METADATA_KEY, RESPONSE_ORIGIN_METADATA_KEY, RecordedComponent,
    RecordedCorrection, RecordedFrame, RecordedResponse, ResponseOrigin, TrackedRecording,
    carried_over, recorded_correction, recorded_implant_frames, recorded_response, recorded_side,
    response_metadata,
};
pub use salvage::ResumeReport;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use foxglove::messages::{
    Color, FrameTransform, FrameTransforms, ImageAnnotations, Log, ModelPrimitive,
    Point2 as FoxglovePoint2, PointsAnnotation, Pose as FoxglovePose,
    Quaternion as FoxgloveQuaternion, SceneEntity, SceneUpdate, TextAnnotation, Timestamp,
    Vector3 as FoxgloveVector3, log::Level, points_annotation,
};
use nalgebra::Point2;

use super::convert::{pose_in_frame_from_pose, timestamp_from_ns};
use super::{RecordingError, SessionWriter, names, topics};
use crate::imaging::calibration::DistortionCalibration;
use crate::imaging::jointtrack::format_intcalib;
use crate::imaging::{CalibrationToml, Fluoroscope, FrameRef};
use crate::kinematics::{ImplantFrames, KneeJoint, KneeKinematics, Side};
use crate::model::stl::encode_binary;
use crate::model::{Component, TriMesh};
use crate::pose::Pose;
use schema::{
    ComponentDiagnosticsMessage, DiagnosticsMessage, KinematicsMessage, StageLatencyMessage,
};

/// Frame id of the camera (X-ray source) frame that poses and transforms are expressed in;
/// the same as a synthetic session's images and ground truth.
pub const CAMERA_FRAME_ID: &str = crate::synthetic::export::DETECTOR_FRAME_ID;
/// Frame id of the femoral component (child of [`CAMERA_FRAME_ID`] in `/tf`).
pub const FEMORAL_FRAME_ID: &str = "femoral";
/// Frame id of the tibial component.
pub const TIBIAL_FRAME_ID: &str = "tibial";
/// Frame id of the femoral component's anatomical frame (child of [`FEMORAL_FRAME_ID`] in
/// `/tf`, only where the model is built in other coordinates).
pub const FEMORAL_ANATOMICAL_FRAME_ID: &str = "femoral_anatomical";
/// Frame id of the tibial component's anatomical frame.
pub const TIBIAL_ANATOMICAL_FRAME_ID: &str = "tibial_anatomical";

/// Millimetres per metre (Foxglove's 3-D schemas are in metres).
const MM_PER_M: f64 = 1000.0;

/// Colours (r, g, b) of the components, as in `fluorotrack contours`' PNGs: femoral orange,
/// tibial cyan. Outlines use the same hue, lighter.
const FEMORAL_RGB: [f64; 3] = [1.0, 0.55, 0.0];
const TIBIAL_RGB: [f64; 3] = [0.0, 0.86, 1.0];

/// What a tracking session is: the fixed inputs the tracker runs with.
pub struct TrackSessionInfo<'a> {
    /// Calibrated geometry of the corrected images the tracker registers in.
    pub scope: &'a Fluoroscope,
    /// The distortion correction the tracker applies (`None`: frames are already corrected,
    /// raw and corrected pixels coincide).
    pub distortion: Option<&'a DistortionCalibration>,
    /// Femoral component model (mm, component frame).
    pub femoral_mesh: &'a TriMesh,
    /// Tibial component model.
    pub tibial_mesh: &'a TriMesh,
    /// Which knee (signs of the kinematics).
    pub side: Side,
    /// Each component's anatomical frame in its model's coordinates (the kinematics'
    /// axes), kept in the metadata so that `evaluate` and `replay` use the same.
    pub implant_frames: ImplantFrames,
    /// The resolved run configuration, attached verbatim.
    pub config_toml: &'a str,
    /// Where the frames come from, e.g. `synthetic`, `images:/path`, `mcap:/path`.
    pub source: &'a str,
    /// Extra session metadata (added to the `fluorotrack.track` record; keys must not clash
    /// with its own: `generator`, `version`, `source`, `side`, `implant_frames`).
    pub metadata: BTreeMap<String, String>,
    /// Session start on the capture clock (ns): log time of `/implants` and the attachments
    /// (e.g. the first frame's capture time; never the wall clock).
    pub start_time_ns: u64,
    /// Draw the projected model outlines at the refined poses in the annotations (a
    /// silhouette render per component and frame, a few ms each).
    pub annotate_outlines: bool,
}

/// How a component's failure begins when its frame was lost in the pipeline: a stage died or
/// restarted and the result never arrived.
pub const LOST_FAILURE: &str = "lost in the pipeline";

/// Whether a component's recorded failure says the frame was lost in the pipeline
/// ([`LOST_FAILURE`]), not skipped or failed.
pub fn is_lost_failure(failure: &str) -> bool {
    failure.starts_with(LOST_FAILURE)
}

/// One component's result on one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ComponentResult {
    /// Accepted contour points of this component, corrected-image pixels.
    pub contour_pixels: Vec<Point2<f64>>,
    /// `camera_from_model` after the first LM (pre-refinement), when it converged.
    pub conventional: Option<Pose>,
    /// After depth refinement and the final LM (Sec. II-D2).
    pub refined: Option<Pose>,
    /// RMSD of the conventional fit (mm, Eq. 1); NaN without one.
    pub conventional_rmsd_mm: f64,
    /// RMSD of the refined fit (mm); NaN without one.
    pub rmsd_mm: f64,
    /// LM iterations.
    pub iterations: u32,
    /// Contour points the registration used.
    pub points: u32,
    /// Why there is no (refined) pose. An empty string reads back as `None`.
    pub failure: Option<String>,
    /// Where the fit's start pose came from, e.g. "constant acceleration (by edge
    /// support)" or "last pose, re-centred". An empty string reads back as `None`.
    pub start: Option<String>,
}

/// Pipeline figures of one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameDiagnostics {
    /// Per stage, in pipeline order: e.g. `("correction", ns)`, `("contours", ns)`,
    /// `("registration/femoral", ns)`.
    pub stage_latency_ns: Vec<(String, u64)>,
    /// Capture → recorded (end-to-end latency).
    pub capture_to_record_ns: u64,
    /// Frames the capture adapter dropped so far.
    pub dropped_frames_total: u64,
    /// Frames lost in the pipeline (e.g. a stage crash) so far.
    pub lost_frames_total: u64,
    /// E.g. "warm start re-initialised from frame 41 (track lost)". Empty reads back as
    /// `None`.
    pub note: Option<String>,
    /// Where the frame came from, as its capture adapter names it: the file's path for
    /// image sequences and watched folders, `synthetic frame 12`; a replay keeps the source
    /// its recording gives the frame, else names it `mcap:IN.mcap#12`; a path of more than 200
    /// bytes keeps its end after a "…". `None` for a skipped frame (the components' failure
    /// names it), for a frame whose raw frame went to a recorder that died, and in
    /// recordings made before the source was kept.
    pub source: Option<String>,
}

/// Everything the tracker found on one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameResult {
    /// Frame index of the tracked sequence.
    pub frame_index: u64,
    /// Capture time (ns): the log time of everything written for the frame.
    pub capture_time_ns: u64,
    /// Femoral component.
    pub femoral: ComponentResult,
    /// Tibial component.
    pub tibial: ComponentResult,
    /// Knee kinematics at the refined poses; `None` when either refined pose is missing.
    pub kinematics: Option<KneeKinematics>,
    /// The same through the session's kinematics filter; `None` without kinematics or with
    /// the filter off.
    pub kinematics_filtered: Option<KneeKinematics>,
    /// Pipeline figures.
    pub diagnostics: FrameDiagnostics,
}

/// Severity of a `/log` line (`foxglove.Log` levels).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    /// Debug detail.
    Debug,
    /// Normal progress.
    Info,
    /// Something is off but tracking goes on (a skipped frame, a lost track).
    Warning,
    /// A stage failed.
    Error,
    /// The session cannot go on.
    Fatal,
}

impl LogLevel {
    fn foxglove(self) -> Level {
        match self {
            LogLevel::Debug => Level::Debug,
            LogLevel::Info => Level::Info,
            LogLevel::Warning => Level::Warning,
            LogLevel::Error => Level::Error,
            LogLevel::Fatal => Level::Fatal,
        }
    }
}

/// Writes one tracking session (see the module documentation for the layout).
///
/// Built on [`SessionWriter`]: the file is written as `.NAME.partial-PID` next to the target
/// and renamed into place by [`finish`](Self::finish); dropping an unfinished writer deletes
/// the temporary file (a crash leaves it, for [`create_resuming`](Self::create_resuming)).
pub struct TrackWriter {
    inner: SessionWriter,
    scope: Fluoroscope,
    distortion: Option<DistortionCalibration>,
    femoral_mesh: TriMesh,
    tibial_mesh: TriMesh,
    knee: KneeJoint,
    annotate_outlines: bool,
}

impl TrackWriter {
    /// Starts a session at `path`: the metadata record, the attachments and the `/implants`
    /// scene are written at once (log time `info.start_time_ns`).
    pub fn create(path: &Path, info: &TrackSessionInfo) -> Result<Self, RecordingError> {
        let inner = SessionWriter::create(path)?;
        Self::start(inner, info)
    }

    /// Like [`create`](Self::create), after salvaging the crash-truncated temporary files of
    /// earlier writers of this same path (`.NAME.partial-PID` of a PID that no longer runs,
    /// or of this process): every schema, channel, message, attachment and metadata record
    /// that decodes is copied into the new file (metadata and attachments only where this
    /// session has none of that name; exact duplicate messages once), the old files are
    /// deleted, and the report says which frames (by `/diagnostics` frame index) they held,
    /// so the caller resumes after them. Without leftovers this is `create` with an empty
    /// report.
    pub fn create_resuming(
        path: &Path,
        info: &TrackSessionInfo,
    ) -> Result<(Self, ResumeReport), RecordingError> {
        let leftovers = salvage::claim_leftovers(path)?;
        let mut this = Self::create(path, info)?;
        let report = salvage::copy_into(&mut this.inner, path, &leftovers, false)?;
        // The salvaged data is in the new file before the old copies go.
        this.inner.flush()?;
        salvage::remove(&leftovers, &report);
        Ok((this, report))
    }

    fn start(mut inner: SessionWriter, info: &TrackSessionInfo) -> Result<Self, RecordingError> {
        let path = inner.path().to_path_buf();
        let invalid = |detail: String| RecordingError::InvalidInput {
            path: path.clone(),
            detail,
        };
        info.scope
            .validate()
            .map_err(|e| invalid(format!("calibration: {e}")))?;
        if let Some(d) = info.distortion {
            d.validate()
                .map_err(|e| invalid(format!("distortion calibration: {e}")))?;
            if (d.width_px, d.height_px) != (info.scope.width_px, info.scope.height_px) {
                return Err(invalid(format!(
                    "the distortion calibration is for {}×{} images, the calibration for {}×{}",
                    d.width_px, d.height_px, info.scope.width_px, info.scope.height_px
                )));
            }
        }
        let mut record = BTreeMap::from([
            (
                "generator".to_owned(),
                format!("fluorotrack {} track", env!("CARGO_PKG_VERSION")),
            ),
            ("version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
            ("source".to_owned(), info.source.to_owned()),
            ("side".to_owned(), side_name(info.side).to_owned()),
            (
                "implant_frames".to_owned(),
                info.implant_frames
                    .to_json()
                    .map_err(|e| invalid(format!("implant frames: {e}")))?,
            ),
        ]);
        for (k, v) in &info.metadata {
            if record.contains_key(k) {
                return Err(invalid(format!(
                    "extra metadata key {k:?} clashes with the session's own"
                )));
            }
            record.insert(k.clone(), v.clone());
        }
        inner.write_metadata(names::TRACK_METADATA, &record)?;
        let t0 = info.start_time_ns;
        let calibration_toml = toml::to_string(&CalibrationToml {
            fluoroscope: *info.scope,
        })
        .map_err(|e| invalid(format!("cannot serialise the calibration: {e}")))?;
        inner.attach(
            names::CALIBRATION_ATTACHMENT,
            names::TEXT_MEDIA_TYPE,
            t0,
            format_intcalib(info.scope).as_bytes(),
        )?;
        inner.attach(
            names::CALIBRATION_TOML_ATTACHMENT,
            names::TOML_MEDIA_TYPE,
            t0,
            calibration_toml.as_bytes(),
        )?;
        if let Some(d) = info.distortion {
            let text = toml::to_string(d).map_err(|e| {
                invalid(format!("cannot serialise the distortion calibration: {e}"))
            })?;
            inner.attach(
                names::DISTORTION_CALIBRATION_ATTACHMENT,
                names::TOML_MEDIA_TYPE,
                t0,
                text.as_bytes(),
            )?;
        }
        inner.attach(
            names::CONFIG_ATTACHMENT,
            names::TOML_MEDIA_TYPE,
            t0,
            info.config_toml.as_bytes(),
        )?;
        let femoral_stl = encode_binary(info.femoral_mesh, "fluorotrack femoral component");
        let tibial_stl = encode_binary(info.tibial_mesh, "fluorotrack tibial component");
        inner.attach(
            names::FEMORAL_MODEL_ATTACHMENT,
            names::STL_MEDIA_TYPE,
            t0,
            &femoral_stl,
        )?;
        inner.attach(
            names::TIBIAL_MODEL_ATTACHMENT,
            names::STL_MEDIA_TYPE,
            t0,
            &tibial_stl,
        )?;
        let timestamp = stamp(&inner, topics::IMPLANTS, t0)?;
        let entity = |id: &str, rgb: [f64; 3], stl: Vec<u8>| SceneEntity {
            timestamp: Some(timestamp),
            frame_id: id.to_owned(),
            id: id.to_owned(),
            frame_locked: true,
            models: vec![ModelPrimitive {
                pose: Some(FoxglovePose {
                    position: Some(FoxgloveVector3::default()),
                    orientation: Some(FoxgloveQuaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: 1.0,
                    }),
                }),
                // The STL is in mm, Foxglove's scene in m.
                scale: Some(FoxgloveVector3 {
                    x: 1.0 / MM_PER_M,
                    y: 1.0 / MM_PER_M,
                    z: 1.0 / MM_PER_M,
                }),
                color: Some(colour(rgb, 0.8)),
                override_color: true,
                url: String::new(),
                media_type: names::STL_MEDIA_TYPE.to_owned(),
                data: stl.into(),
            }],
            ..Default::default()
        };
        let scene = SceneUpdate {
            deletions: Vec::new(),
            entities: vec![
                entity(FEMORAL_FRAME_ID, FEMORAL_RGB, femoral_stl),
                entity(TIBIAL_FRAME_ID, TIBIAL_RGB, tibial_stl),
            ],
        };
        inner.write_message(topics::IMPLANTS, t0, &scene)?;
        // From here on the file holds a session: a writer that fails (a full disk) must not
        // delete it, or the frames recorded so far are lost with it; the restarted recorder
        // salvages it (`create_resuming`), `fluorotrack recover` finishes it.
        inner.keep_when_unfinished();
        Ok(Self {
            inner,
            scope: *info.scope,
            distortion: info.distortion.cloned(),
            femoral_mesh: info.femoral_mesh.clone(),
            tibial_mesh: info.tibial_mesh.clone(),
            knee: KneeJoint::new(info.side, &info.implant_frames),
            annotate_outlines: info.annotate_outlines,
        })
    }

    /// The path the recording will have once finished.
    pub fn path(&self) -> &Path {
        self.inner.path()
    }

    /// The temporary file being written until [`finish`](Self::finish).
    pub fn temp_path(&self) -> &Path {
        self.inner.temp_path()
    }

    /// A raw detector frame on `/fluoro/raw` (the same topic and format as a synthetic
    /// session, so a tracked session can be replayed).
    pub fn write_raw_frame(
        &mut self,
        frame_index: u64,
        capture_time_ns: u64,
        frame: FrameRef<'_>,
    ) -> Result<(), RecordingError> {
        self.frame(topics::RAW_FRAMES, frame_index, capture_time_ns, frame)
    }

    /// A distortion-corrected frame on `/fluoro/corrected`.
    pub fn write_corrected_frame(
        &mut self,
        frame_index: u64,
        capture_time_ns: u64,
        frame: FrameRef<'_>,
    ) -> Result<(), RecordingError> {
        self.frame(
            topics::CORRECTED_FRAMES,
            frame_index,
            capture_time_ns,
            frame,
        )
    }

    fn frame(
        &mut self,
        topic: &str,
        frame_index: u64,
        capture_time_ns: u64,
        frame: FrameRef<'_>,
    ) -> Result<(), RecordingError> {
        self.inner
            .write_frame_ref(topic, capture_time_ns, CAMERA_FRAME_ID, frame)
            .map_err(|e| with_frame(e, frame_index))
    }

    /// Ground-truth poses of a synthetic or replayed session on
    /// `/ground_truth/{femoral,tibial}/pose`, as `fluorotrack synth` writes them, and their
    /// kinematics on `/ground_truth/kinematics` (the session's side and implant frames), the same quantities as
    /// `/kinematics` so that a plot shows the tracker's error frame by frame.
    pub fn write_ground_truth(
        &mut self,
        frame_index: u64,
        capture_time_ns: u64,
        camera_from_femoral: &Pose,
        camera_from_tibial: &Pose,
    ) -> Result<(), RecordingError> {
        for (topic, pose) in [
            (topics::GROUND_TRUTH_FEMORAL_POSE, camera_from_femoral),
            (topics::GROUND_TRUTH_TIBIAL_POSE, camera_from_tibial),
        ] {
            self.inner
                .write_pose(topic, capture_time_ns, CAMERA_FRAME_ID, pose)
                .map_err(|e| with_frame(e, frame_index))?;
        }
        let truth = self
            .knee
            .kinematics(camera_from_femoral, camera_from_tibial);
        if !truth.as_deg_mm().iter().all(|v| v.is_finite()) {
            // Finite poses give finite kinematics; should a degenerate truth not, it must not
            // cost the frame its results, which are written after it.
            return Ok(());
        }
        self.write_kinematics(
            topics::GROUND_TRUTH_KINEMATICS,
            frame_index,
            capture_time_ns,
            &truth,
        )
    }

    /// One `fluorotrack.Kinematics` message (degrees and mm, the output edge) on `topic`.
    fn write_kinematics(
        &mut self,
        topic: &str,
        frame_index: u64,
        capture_time_ns: u64,
        kin: &KneeKinematics,
    ) -> Result<(), RecordingError> {
        let values = kin.as_deg_mm();
        let [flexion, varus, rotation, lateral, anterior, distraction] = values;
        if !values.iter().all(|v| v.is_finite()) {
            return Err(self.invalid(format!(
                "frame {frame_index}: kinematics {kin:?} on {topic} are not finite"
            )));
        }
        let msg = KinematicsMessage {
            frame_index,
            capture_time_ns,
            side: side_name(self.knee.side()).to_owned(),
            flexion_deg: flexion,
            varus_deg: varus,
            internal_rotation_deg: rotation,
            lateral_shift_mm: lateral,
            anterior_drawer_mm: anterior,
            distraction_mm: distraction,
        };
        self.inner
            .write_message(topic, capture_time_ns, &msg)
            .map_err(|e| with_frame(e, frame_index))
    }

    /// Everything the tracker found on one frame: conventional and refined poses, `/tf`,
    /// kinematics, diagnostics and the image annotations, all at the frame's capture time.
    pub fn write_frame_result(&mut self, result: &FrameResult) -> Result<(), RecordingError> {
        let t = result.capture_time_ns;
        let k = result.frame_index;
        let components = [
            (
                &result.femoral,
                topics::FEMORAL_POSE,
                topics::FEMORAL_POSE_CONVENTIONAL,
            ),
            (
                &result.tibial,
                topics::TIBIAL_POSE,
                topics::TIBIAL_POSE_CONVENTIONAL,
            ),
        ];
        for (c, refined_topic, conventional_topic) in components {
            for (topic, pose) in [
                (conventional_topic, &c.conventional),
                (refined_topic, &c.refined),
            ] {
                if let Some(pose) = pose {
                    self.inner
                        .write_pose(topic, t, CAMERA_FRAME_ID, pose)
                        .map_err(|e| with_frame(e, k))?;
                }
            }
        }
        let timestamp = stamp(&self.inner, topics::TRANSFORMS, t)?;
        let transform = |parent: &str, child: &str, pose: &Pose| {
            let p = pose_in_frame_from_pose(pose, CAMERA_FRAME_ID, timestamp)?.pose?;
            Some(FrameTransform {
                timestamp: Some(timestamp),
                parent_frame_id: parent.to_owned(),
                child_frame_id: child.to_owned(),
                translation: p.position,
                rotation: p.orientation,
            })
        };
        let mut transforms = Vec::new();
        for (c, child, anatomical, pose) in [
            (
                Component::Femoral,
                FEMORAL_FRAME_ID,
                FEMORAL_ANATOMICAL_FRAME_ID,
                &result.femoral.refined,
            ),
            (
                Component::Tibial,
                TIBIAL_FRAME_ID,
                TIBIAL_ANATOMICAL_FRAME_ID,
                &result.tibial.refined,
            ),
        ] {
            let Some(pose) = pose else { continue };
            transforms.extend(transform(CAMERA_FRAME_ID, child, pose));
            // A lab model's anatomical axes, so a viewer shows what the kinematics measure.
            if let Some(m) = self.knee.model_from_anatomical(c) {
                transforms.extend(transform(child, anatomical, &m));
            }
        }
        if !transforms.is_empty() {
            self.inner
                .write_message(topics::TRANSFORMS, t, &FrameTransforms { transforms })
                .map_err(|e| with_frame(e, k))?;
        }
        if let Some(kin) = &result.kinematics {
            self.write_kinematics(topics::KINEMATICS, k, t, kin)?;
        }
        if let Some(kin) = &result.kinematics_filtered {
            self.write_kinematics(topics::KINEMATICS_FILTERED, k, t, kin)?;
        }
        let d = &result.diagnostics;
        let diagnostics = DiagnosticsMessage {
            frame_index: k,
            capture_time_ns: t,
            femoral: Some(component_message(&result.femoral)),
            tibial: Some(component_message(&result.tibial)),
            stages: d
                .stage_latency_ns
                .iter()
                .map(|(stage, ns)| StageLatencyMessage {
                    stage: stage.clone(),
                    latency_ns: *ns,
                })
                .collect(),
            capture_to_record_ns: d.capture_to_record_ns,
            dropped_frames_total: d.dropped_frames_total,
            lost_frames_total: d.lost_frames_total,
            note: d.note.clone().unwrap_or_default(),
            source: d.source.clone().unwrap_or_default(),
        };
        self.inner
            .write_message(topics::DIAGNOSTICS, t, &diagnostics)
            .map_err(|e| with_frame(e, k))?;
        let corrected = self.annotations(result, timestamp);
        let raw = match &self.distortion {
            Some(d) => map_annotations(&corrected, |p| d.distort(p)),
            None => corrected.clone(),
        };
        self.inner
            .write_message(topics::CORRECTED_ANNOTATIONS, t, &corrected)
            .map_err(|e| with_frame(e, k))?;
        self.inner
            .write_message(topics::RAW_ANNOTATIONS, t, &raw)
            .map_err(|e| with_frame(e, k))
    }

    /// One log line on `/log` (`foxglove.Log`, `name` = the stage), at a capture-clock time.
    pub fn write_log(
        &mut self,
        time_ns: u64,
        level: LogLevel,
        stage: &str,
        message: &str,
    ) -> Result<(), RecordingError> {
        let log = Log {
            timestamp: Some(stamp(&self.inner, topics::LOG, time_ns)?),
            level: level.foxglove() as i32,
            message: message.to_owned(),
            name: stage.to_owned(),
            file: String::new(),
            line: 0,
        };
        self.inner.write_message(topics::LOG, time_ns, &log)
    }

    /// Ends the current chunk and hands it to the operating system, so a crash (even
    /// `kill -9`) loses nothing written before; the recorder calls this about once a second.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.inner.flush()
    }

    /// Completes the file (summary, indexes, CRCs), fsyncs and renames it into place.
    pub fn finish(self) -> Result<PathBuf, RecordingError> {
        self.inner.finish()
    }

    /// Annotations of a result in corrected-image pixels: contour points per component
    /// (POINTS), the projected outlines at the refined poses (LINE_LOOP) and a caption.
    fn annotations(&self, result: &FrameResult, timestamp: Timestamp) -> ImageAnnotations {
        let mut points = Vec::new();
        let mut caption = format!("frame {}", result.frame_index);
        for (name, c, mesh, rgb) in [
            ("femoral", &result.femoral, &self.femoral_mesh, FEMORAL_RGB),
            ("tibial", &result.tibial, &self.tibial_mesh, TIBIAL_RGB),
        ] {
            if !c.contour_pixels.is_empty() {
                points.push(PointsAnnotation {
                    timestamp: Some(timestamp),
                    r#type: points_annotation::Type::Points as i32,
                    points: c.contour_pixels.iter().map(point).collect(),
                    outline_color: Some(colour(rgb, 1.0)),
                    thickness: 3.0,
                    ..Default::default()
                });
            }
            match (&c.refined, &c.failure) {
                (Some(pose), _) => {
                    caption.push_str(&format!("  {name} RMSD {:.3} mm", c.rmsd_mm));
                    if self.annotate_outlines {
                        match projected_outline(mesh, pose, &self.scope) {
                            Ok(loops) => {
                                points.extend(loops.into_iter().map(|l| PointsAnnotation {
                                    timestamp: Some(timestamp),
                                    r#type: points_annotation::Type::LineLoop as i32,
                                    points: l.iter().map(point).collect(),
                                    outline_color: Some(colour(lighter(rgb), 0.9)),
                                    thickness: 1.5,
                                    ..Default::default()
                                }))
                            }
                            Err(e) => tracing::debug!(
                                "frame {}: no {name} outline: {e}",
                                result.frame_index
                            ),
                        }
                    }
                }
                (None, Some(why)) => caption.push_str(&format!("  {name}: {why}")),
                (None, None) => caption.push_str(&format!("  {name}: no pose")),
            }
        }
        ImageAnnotations {
            timestamp: Some(timestamp),
            circles: Vec::new(),
            points,
            texts: vec![TextAnnotation {
                timestamp: Some(timestamp),
                position: Some(FoxglovePoint2 { x: 8.0, y: 24.0 }),
                text: caption,
                font_size: 16.0,
                text_color: Some(colour([1.0, 1.0, 1.0], 1.0)),
                background_color: Some(colour([0.0, 0.0, 0.0], 0.6)),
                metadata: Vec::new(),
            }],
            metadata: Vec::new(),
        }
    }

    fn invalid(&self, detail: String) -> RecordingError {
        RecordingError::InvalidInput {
            path: self.inner.path().to_path_buf(),
            detail,
        }
    }
}

/// Finishes the session a crashed writer left at `path` (a supervisor or machine that died
/// mid-trial: no later session will reuse the path): everything its temporary files
/// `.NAME.partial-PID` (of writers that no longer run) hold up to their last flush is copied,
/// as [`TrackWriter::create_resuming`] does, into a finished and indexed `path`, and the
/// temporary files are deleted. Refuses a `path` that exists (finished already) and one with
/// no such file beside it.
pub fn recover_session(path: &Path) -> Result<ResumeReport, RecordingError> {
    let invalid = |detail: &str| RecordingError::InvalidInput {
        path: path.to_path_buf(),
        detail: detail.to_owned(),
    };
    if path.exists() {
        return Err(invalid(
            "exists: the session was finished, there is nothing to recover",
        ));
    }
    let leftovers = salvage::claim_leftovers(path)?;
    if leftovers.is_empty() {
        return Err(invalid(
            "no temporary file of a stopped writer beside it (.NAME.partial-PID; a session \
             still running keeps its own)",
        ));
    }
    let mut w = SessionWriter::create(path)?;
    let report = salvage::copy_into(&mut w, path, &leftovers, true)?;
    w.finish()?;
    salvage::remove(&leftovers, &report);
    Ok(report)
}

/// `right` / `left`, as the metadata and `/kinematics` spell the side.
pub fn side_name(side: Side) -> &'static str {
    match side {
        Side::Right => "right",
        Side::Left => "left",
    }
}

fn component_message(c: &ComponentResult) -> ComponentDiagnosticsMessage {
    ComponentDiagnosticsMessage {
        has_refined_pose: c.refined.is_some(),
        has_conventional_pose: c.conventional.is_some(),
        rmsd_mm: c.rmsd_mm,
        conventional_rmsd_mm: c.conventional_rmsd_mm,
        iterations: c.iterations,
        points: c.points,
        contour_points: u32::try_from(c.contour_pixels.len()).unwrap_or(u32::MAX),
        failure: c.failure.clone().unwrap_or_default(),
        start: c.start.clone().unwrap_or_default(),
    }
}

fn point(p: &Point2<f64>) -> FoxglovePoint2 {
    FoxglovePoint2 { x: p.x, y: p.y }
}

fn colour([r, g, b]: [f64; 3], a: f64) -> Color {
    Color { r, g, b, a }
}

fn lighter(rgb: [f64; 3]) -> [f64; 3] {
    rgb.map(|c| 0.5 + 0.5 * c)
}

/// The same annotations with every point moved by `f` (corrected → raw pixels).
fn map_annotations(
    a: &ImageAnnotations,
    f: impl Fn(&Point2<f64>) -> Point2<f64>,
) -> ImageAnnotations {
    let mut out = a.clone();
    for p in &mut out.points {
        for q in &mut p.points {
            let m = f(&Point2::new(q.x, q.y));
            *q = FoxglovePoint2 { x: m.x, y: m.y };
        }
    }
    out
}

fn stamp(w: &SessionWriter, topic: &str, time_ns: u64) -> Result<Timestamp, RecordingError> {
    timestamp_from_ns(time_ns).ok_or_else(|| RecordingError::InvalidInput {
        path: w.path().to_path_buf(),
        detail: format!(
            "topic {topic}: time {time_ns} ns is beyond what foxglove.Timestamp can hold"
        ),
    })
}

/// Adds the frame index to a writer's refusal, so the recorder's log names the frame.
fn with_frame(e: RecordingError, frame_index: u64) -> RecordingError {
    match e {
        RecordingError::InvalidInput { path, detail } => RecordingError::InvalidInput {
            path,
            detail: format!("frame {frame_index}: {detail}"),
        },
        other => other,
    }
}
