//! Reading a tracking session back: poses, kinematics and diagnostics per frame, for
//! `fluorotrack evaluate`, the tests and replay comparisons.

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::OnceLock;

use prost::Message;

use super::schema::{
    ComponentDiagnosticsMessage, DIAGNOSTICS_SCHEMA, DiagnosticsMessage, KINEMATICS_SCHEMA,
    KinematicsMessage,
};
use super::{FrameDiagnostics, side_name};
use crate::imaging::calibration::{CalibrationError, DistortionCalibration};
use crate::kinematics::{ImplantFrames, KneeJoint, KneeKinematics, Side};
use crate::model::Component;
use crate::pose::Pose;
use crate::recording::convert::WireEncoding;
use crate::recording::reader::{POSE_SCHEMA, TopicBatch, timed_pose};
use crate::recording::{RecordingError, SessionReader, TimedPose, names, poses_by_time, topics};

/// One component of a [`RecordedFrame`].
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedComponent {
    /// Refined pose (`/…/pose` at the frame's capture time).
    pub refined: Option<Pose>,
    /// Conventional pose (`/…/pose_conventional`).
    pub conventional: Option<Pose>,
    /// RMSD of the refined fit (mm).
    pub rmsd_mm: f64,
    /// RMSD of the conventional fit (mm).
    pub conventional_rmsd_mm: f64,
    /// LM iterations.
    pub iterations: u32,
    /// Contour points the registration used.
    pub points: u32,
    /// Contour points assigned to the component.
    pub contour_points: u32,
    /// Why there is no (refined) pose.
    pub failure: Option<String>,
    /// Where the fit's start pose came from.
    pub start: Option<String>,
}

/// One frame's result as recorded (everything but the contour points, which live in the
/// annotations).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    /// Frame index.
    pub frame_index: u64,
    /// Capture time (ns).
    pub capture_time_ns: u64,
    /// Femoral component.
    pub femoral: RecordedComponent,
    /// Tibial component.
    pub tibial: RecordedComponent,
    /// Kinematics as recorded (`/kinematics`, back in radians).
    pub kinematics: Option<KneeKinematics>,
    /// Filtered kinematics as recorded (`/kinematics/filtered`), if the session wrote them.
    pub kinematics_filtered: Option<KneeKinematics>,
    /// Pipeline figures.
    pub diagnostics: FrameDiagnostics,
}

impl RecordedFrame {
    /// The result of `component`.
    pub fn of(&self, component: Component) -> &RecordedComponent {
        match component {
            Component::Femoral => &self.femoral,
            Component::Tibial => &self.tibial,
        }
    }
}

/// A finished tracking session opened for reading (checked like any [`SessionReader`]).
pub struct TrackedRecording {
    reader: SessionReader,
    /// The per-frame result topics, read in one pass on first use.
    results: OnceLock<TopicBatch>,
}

/// The topics [`TrackedRecording`] reads.
const RESULT_TOPICS: [&str; 9] = [
    topics::DIAGNOSTICS,
    topics::FEMORAL_POSE,
    topics::TIBIAL_POSE,
    topics::FEMORAL_POSE_CONVENTIONAL,
    topics::TIBIAL_POSE_CONVENTIONAL,
    topics::KINEMATICS,
    topics::KINEMATICS_FILTERED,
    topics::GROUND_TRUTH_FEMORAL_POSE,
    topics::GROUND_TRUTH_TIBIAL_POSE,
];

impl TrackedRecording {
    /// Opens and checks the file (errors name it: not MCAP, truncated, corrupt).
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        Ok(Self {
            reader: SessionReader::open(path)?,
            results: OnceLock::new(),
        })
    }

    /// The result topics' messages (read at the first call).
    fn results(&self) -> Result<&TopicBatch, RecordingError> {
        if let Some(batch) = self.results.get() {
            return Ok(batch);
        }
        let batch = self.reader.read_topics(&RESULT_TOPICS)?;
        Ok(self.results.get_or_init(|| batch))
    }

    /// The underlying reader.
    pub fn reader(&self) -> &SessionReader {
        &self.reader
    }

    /// Whether the file has messages on `topic`.
    pub fn has_messages(&self, topic: &str) -> bool {
        self.message_count(topic) > 0
    }

    /// Messages on `topic` (from the summary's statistics; 0 if the topic is absent).
    pub fn message_count(&self, topic: &str) -> u64 {
        self.reader
            .topics()
            .iter()
            .filter(|t| t.topic == topic)
            .map(|t| t.message_count)
            .sum()
    }

    /// The side recorded in the session metadata (`fluorotrack.track`), if any.
    pub fn side(&self) -> Result<Option<Side>, RecordingError> {
        recorded_side(&self.reader)
    }

    /// The implant frames recorded in the session metadata (`fluorotrack.track`), if any
    /// (recordings before they were recorded have none: their kinematics used the models'
    /// own frames).
    pub fn implant_frames(&self) -> Result<Option<ImplantFrames>, RecordingError> {
        recorded_implant_frames(&self.reader)
    }

    /// The knee the recording's kinematics refer to: its side and implant frames (a right
    /// knee in the models' frames where the metadata says nothing).
    pub fn knee_joint(&self) -> Result<KneeJoint, RecordingError> {
        Ok(KneeJoint::new(
            self.side()?.unwrap_or_default(),
            &self.implant_frames()?.unwrap_or_default(),
        ))
    }

    /// Refined poses of a component in log-time order; empty if the topic is absent.
    pub fn refined_poses(&self, component: Component) -> Result<Vec<TimedPose>, RecordingError> {
        self.poses_if_present(match component {
            Component::Femoral => topics::FEMORAL_POSE,
            Component::Tibial => topics::TIBIAL_POSE,
        })
    }

    /// Conventional (pre-refinement) poses; empty if the topic is absent.
    pub fn conventional_poses(
        &self,
        component: Component,
    ) -> Result<Vec<TimedPose>, RecordingError> {
        self.poses_if_present(match component {
            Component::Femoral => topics::FEMORAL_POSE_CONVENTIONAL,
            Component::Tibial => topics::TIBIAL_POSE_CONVENTIONAL,
        })
    }

    /// Ground-truth poses; empty if the topic is absent.
    pub fn ground_truth(&self, component: Component) -> Result<Vec<TimedPose>, RecordingError> {
        self.poses_if_present(match component {
            Component::Femoral => topics::GROUND_TRUTH_FEMORAL_POSE,
            Component::Tibial => topics::GROUND_TRUTH_TIBIAL_POSE,
        })
    }

    fn poses_if_present(&self, topic: &str) -> Result<Vec<TimedPose>, RecordingError> {
        if self.reader.topics().iter().any(|t| t.topic == topic) {
            self.reader
                .decode_batch(self.results()?, topic, POSE_SCHEMA, timed_pose)
        } else {
            Ok(Vec::new())
        }
    }

    /// `(frame index, capture time, kinematics)` of every `/kinematics` message, log-time
    /// order; empty if the topic is absent.
    pub fn kinematics(&self) -> Result<Vec<(u64, u64, KneeKinematics)>, RecordingError> {
        self.kinematics_on(topics::KINEMATICS)
    }

    /// The same for `/kinematics/filtered`; empty if the session wrote none.
    pub fn kinematics_filtered(&self) -> Result<Vec<(u64, u64, KneeKinematics)>, RecordingError> {
        self.kinematics_on(topics::KINEMATICS_FILTERED)
    }

    fn kinematics_on(
        &self,
        topic: &str,
    ) -> Result<Vec<(u64, u64, KneeKinematics)>, RecordingError> {
        if !self.reader.topics().iter().any(|t| t.topic == topic) {
            return Ok(Vec::new());
        }
        self.reader.decode_batch(
            self.results()?,
            topic,
            KINEMATICS_SCHEMA,
            |wire, _, data| {
                let m: KinematicsMessage = decode_protobuf(wire, data)?;
                Ok((
                    m.frame_index,
                    m.capture_time_ns,
                    kinematics_from_message(&m),
                ))
            },
        )
    }

    /// Every frame with a `/diagnostics` message, in log-time order, joined with its poses and
    /// kinematics by capture time. Refuses a file without `/diagnostics` (not a tracking
    /// session) with an error naming it.
    pub fn frames(&self) -> Result<Vec<RecordedFrame>, RecordingError> {
        let diagnostics = self.reader.decode_batch(
            self.results()?,
            topics::DIAGNOSTICS,
            DIAGNOSTICS_SCHEMA,
            |wire, _, data| decode_protobuf::<DiagnosticsMessage>(wire, data),
        )?;
        let refined = [
            poses_by_time(self.refined_poses(Component::Femoral)?),
            poses_by_time(self.refined_poses(Component::Tibial)?),
        ];
        let conventional = [
            poses_by_time(self.conventional_poses(Component::Femoral)?),
            poses_by_time(self.conventional_poses(Component::Tibial)?),
        ];
        let by_time = |list: Vec<(u64, u64, KneeKinematics)>| {
            let mut map: HashMap<u64, KneeKinematics> = HashMap::new();
            for (_, t, k) in list {
                map.entry(t).or_insert(k);
            }
            map
        };
        let kinematics = by_time(self.kinematics()?);
        let kinematics_filtered = by_time(self.kinematics_filtered()?);
        // The results at a capture time belong to the first frame recorded there; a later
        // frame at the same instant (a replay skips it, naming the frame before) has none.
        let mut seen = HashSet::new();
        Ok(diagnostics
            .into_iter()
            .map(|d| {
                let t = d.capture_time_ns;
                let first = seen.insert(t);
                let component = |m: &Option<ComponentDiagnosticsMessage>, i: usize| {
                    let m = m.clone().unwrap_or_default();
                    let at = |poses: &HashMap<u64, Pose>| poses.get(&t).copied().filter(|_| first);
                    RecordedComponent {
                        refined: at(&refined[i]),
                        conventional: at(&conventional[i]),
                        rmsd_mm: m.rmsd_mm,
                        conventional_rmsd_mm: m.conventional_rmsd_mm,
                        iterations: m.iterations,
                        points: m.points,
                        contour_points: m.contour_points,
                        failure: non_empty(m.failure),
                        start: non_empty(m.start),
                    }
                };
                RecordedFrame {
                    frame_index: d.frame_index,
                    capture_time_ns: t,
                    femoral: component(&d.femoral, 0),
                    tibial: component(&d.tibial, 1),
                    kinematics: kinematics.get(&t).copied().filter(|_| first),
                    kinematics_filtered: kinematics_filtered.get(&t).copied().filter(|_| first),
                    diagnostics: FrameDiagnostics {
                        stage_latency_ns: d
                            .stages
                            .into_iter()
                            .map(|s| (s.stage, s.latency_ns))
                            .collect(),
                        capture_to_record_ns: d.capture_to_record_ns,
                        dropped_frames_total: d.dropped_frames_total,
                        lost_frames_total: d.lost_frames_total,
                        note: non_empty(d.note),
                        source: non_empty(d.source),
                    },
                }
            })
            .collect())
    }
}

fn non_empty(s: String) -> Option<String> {
    (!s.is_empty()).then_some(s)
}

fn decode_protobuf<M: Message + Default>(wire: WireEncoding, data: &[u8]) -> Result<M, String> {
    match wire {
        WireEncoding::Protobuf => M::decode(data).map_err(|e| format!("not a valid message: {e}")),
        WireEncoding::Json => Err("JSON-encoded tracking messages are not supported".to_owned()),
    }
}

/// The message's degrees back to the library's radians.
fn kinematics_from_message(m: &KinematicsMessage) -> KneeKinematics {
    KneeKinematics {
        flexion_rad: m.flexion_deg.to_radians(),
        varus_rad: m.varus_deg.to_radians(),
        internal_rotation_rad: m.internal_rotation_deg.to_radians(),
        lateral_shift_mm: m.lateral_shift_mm,
        anterior_drawer_mm: m.anterior_drawer_mm,
        distraction_mm: m.distraction_mm,
    }
}

/// One key of a recording's `fluorotrack.track` metadata, parsed by `parse` (whose error
/// becomes the file's refusal); `None` where the key is absent (an older recording).
fn track_metadata<T>(
    reader: &SessionReader,
    key: &str,
    parse: impl FnOnce(&str) -> Result<T, String>,
) -> Result<Option<T>, RecordingError> {
    let metadata = reader.metadata()?;
    let Some(value) = metadata.get(names::TRACK_METADATA).and_then(|m| m.get(key)) else {
        return Ok(None);
    };
    parse(value)
        .map(Some)
        .map_err(|e| RecordingError::InvalidInput {
            path: reader.path().to_path_buf(),
            detail: format!(
                "metadata {} has {key} = {value:?}: {e}",
                names::TRACK_METADATA
            ),
        })
}

/// The side in a recording's `fluorotrack.track` metadata, if it has one.
pub fn recorded_side(reader: &SessionReader) -> Result<Option<Side>, RecordingError> {
    track_metadata(reader, "side", |side| match side {
        s if s == side_name(Side::Right) => Ok(Side::Right),
        s if s == side_name(Side::Left) => Ok(Side::Left),
        _ => Err("expected right or left".to_owned()),
    })
}

/// How a tracked recording's frames were corrected for distortion before their contours were
/// detected (from its attachments: `track`, `run` and `replay` recordings do not keep the
/// bead-grid frame itself).
#[derive(Debug, Clone, PartialEq)]
pub enum RecordedCorrection {
    /// Tracked as they are (`distortion = "none"`: frames corrected before the tracker).
    Uncorrected,
    /// Tracked through this calibration ([`names::DISTORTION_CALIBRATION_ATTACHMENT`]).
    Corrected(Box<DistortionCalibration>),
}

/// The distortion correction a tracked recording (one with `fluorotrack.track` metadata) was
/// tracked with; `None` for a recording never tracked (a `synth` recording).
pub fn recorded_correction(
    reader: &SessionReader,
) -> Result<Option<RecordedCorrection>, RecordingError> {
    if !reader.metadata()?.contains_key(names::TRACK_METADATA) {
        return Ok(None);
    }
    let Some(bytes) = reader.attachment(names::DISTORTION_CALIBRATION_ATTACHMENT)? else {
        return Ok(Some(RecordedCorrection::Uncorrected));
    };
    let path = reader.path().join(names::DISTORTION_CALIBRATION_ATTACHMENT);
    let invalid = |detail: String| RecordingError::InvalidInput {
        path: path.clone(),
        detail,
    };
    let text = String::from_utf8(bytes).map_err(|_| invalid("not UTF-8 text".into()))?;
    match DistortionCalibration::parse(&text, &path) {
        Ok(c) => Ok(Some(RecordedCorrection::Corrected(Box::new(c)))),
        Err(CalibrationError::File { why, .. }) => Err(invalid(why)),
        Err(e) => Err(invalid(e.to_string())),
    }
}

/// What a replay carries over from a recording besides its frames, read in one pass over the
/// file (a pass decompresses every chunk, the frames' included: ~3 s per GB).
#[derive(Debug, Default)]
pub struct CarriedOver {
    /// Each component's ground truth (`/ground_truth/*/pose`), empty where not recorded.
    pub truth: [Vec<TimedPose>; 2],
    /// Each tracked frame's source by capture time ([`FrameDiagnostics::source`]), where the
    /// recording keeps one (none without `/diagnostics`: synthetic frames).
    pub sources: HashMap<u64, String>,
    /// Each component's refined pose (`/femoral/pose`, `/tibial/pose`) at the earliest
    /// frame where both were tracked, else its own earliest: where a replay can start.
    pub first_tracked: [Option<TimedPose>; 2],
}

/// See [`CarriedOver`]. Truth that cannot be decoded is an error; sources and tracked poses
/// that cannot are left out with a warning (the frames still replay; a start pose can be
/// given instead).
pub fn carried_over(reader: &SessionReader) -> Result<CarriedOver, RecordingError> {
    const TRUTH: [&str; 2] = [
        topics::GROUND_TRUTH_FEMORAL_POSE,
        topics::GROUND_TRUTH_TIBIAL_POSE,
    ];
    const TRACKED: [&str; 2] = [topics::FEMORAL_POSE, topics::TIBIAL_POSE];
    let present: Vec<String> = reader
        .topics()
        .into_iter()
        .filter(|t| t.message_count > 0)
        .map(|t| t.topic)
        .collect();
    let has = |topic: &str| present.iter().any(|t| t == topic);
    let wanted: Vec<&str> = TRUTH
        .into_iter()
        .chain(TRACKED)
        .chain([topics::DIAGNOSTICS])
        .filter(|t| has(t))
        .collect();
    let mut out = CarriedOver::default();
    if wanted.is_empty() {
        return Ok(out);
    }
    let batch = reader.read_topics(&wanted)?;
    for (truth, topic) in out.truth.iter_mut().zip(TRUTH) {
        if has(topic) {
            *truth = reader.decode_batch(&batch, topic, POSE_SCHEMA, timed_pose)?;
        }
    }
    let mut tracked: [Vec<TimedPose>; 2] = Default::default();
    for (poses, topic) in tracked.iter_mut().zip(TRACKED) {
        if has(topic) {
            match reader.decode_batch(&batch, topic, POSE_SCHEMA, timed_pose) {
                Ok(p) => *poses = p,
                Err(e) => tracing::warn!("the recording's tracked poses are not a start: {e}"),
            }
        }
    }
    out.first_tracked = first_tracked(tracked);
    if has(topics::DIAGNOSTICS) {
        match reader.decode_batch(
            &batch,
            topics::DIAGNOSTICS,
            DIAGNOSTICS_SCHEMA,
            |wire, _, data| decode_protobuf::<DiagnosticsMessage>(wire, data),
        ) {
            Ok(diagnostics) => {
                for d in diagnostics.into_iter().filter(|d| !d.source.is_empty()) {
                    // The first frame at an instant is the one a replay tracks (see `frames`).
                    out.sources.entry(d.capture_time_ns).or_insert(d.source);
                }
            }
            Err(e) => tracing::warn!("the frames' recorded sources are not used: {e}"),
        }
    }
    Ok(out)
}

/// Each component's start for a replay: both at the earliest frame where both were tracked,
/// else each at its own earliest (one tracked only in part, or never at the same frame).
fn first_tracked([femoral, tibial]: [Vec<TimedPose>; 2]) -> [Option<TimedPose>; 2] {
    let tibial_at: HashSet<u64> = tibial.iter().map(|p| p.log_time_ns).collect();
    let common = femoral
        .iter()
        .map(|p| p.log_time_ns)
        .filter(|t| tibial_at.contains(t))
        .min();
    [femoral, tibial].map(|poses| match common {
        Some(t) => poses.into_iter().find(|p| p.log_time_ns == t),
        None => poses.into_iter().min_by_key(|p| p.log_time_ns),
    })
}

/// The implant frames in a recording's `fluorotrack.track` metadata, if it has them.
pub fn recorded_implant_frames(
    reader: &SessionReader,
) -> Result<Option<ImplantFrames>, RecordingError> {
    track_metadata(reader, "implant_frames", ImplantFrames::from_json)
}

/// Metadata key (`fluorotrack.track`) of the camera response the detector tracked with:
/// `"GAMMA OFFSET_DN"`, e.g. `"0.5 40"`.
pub const RESPONSE_METADATA_KEY: &str = "response";

/// Metadata key (`fluorotrack.track`) of where that response came from: `source` or
/// `config` ([`ResponseOrigin`]). Recordings made before it was written have none and count
/// as `source`.
pub const RESPONSE_ORIGIN_METADATA_KEY: &str = "response_origin";

/// Where a session's camera response came from, which decides what a replay of its
/// recording keeps. A source's response (an image folder's `session.toml`, a synthetic
/// recording's settings) describes the frames, and the recording carries it. A config's
/// response is a detector setting like any other, and a replay with another config uses
/// that config's, so that a replay can correct it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResponseOrigin {
    /// The source gave it.
    #[default]
    Source,
    /// The config gave it (the source knew none).
    Config,
}

impl ResponseOrigin {
    /// The metadata value.
    pub fn name(self) -> &'static str {
        match self {
            Self::Source => "source",
            Self::Config => "config",
        }
    }
}

/// A tracked recording's camera response ([`recorded_response`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedResponse {
    /// Response exponent.
    pub gamma: f64,
    /// Dark level (counts).
    pub offset_dn: f64,
    /// Where the tracked session took it from.
    pub origin: ResponseOrigin,
}

/// The camera response (exponent, dark level in counts) a tracked recording's detector
/// used, and where it came from, from its metadata (`None` for recordings that do not record
/// it).
pub fn recorded_response(
    reader: &SessionReader,
) -> Result<Option<RecordedResponse>, RecordingError> {
    let origin = track_metadata(reader, RESPONSE_ORIGIN_METADATA_KEY, |text| {
        [ResponseOrigin::Source, ResponseOrigin::Config]
            .into_iter()
            .find(|o| o.name() == text)
            .ok_or_else(|| "expected source or config".to_owned())
    })?
    .unwrap_or_default();
    track_metadata(reader, RESPONSE_METADATA_KEY, |text| {
        let values: Vec<f64> = text
            .split_whitespace()
            .map(|v| v.parse::<f64>().map_err(|e| format!("{v:?}: {e}")))
            .collect::<Result<_, _>>()?;
        match values[..] {
            [gamma, offset_dn] if gamma.is_finite() && gamma > 0.0 && offset_dn.is_finite() => {
                Ok(RecordedResponse {
                    gamma,
                    offset_dn,
                    origin,
                })
            }
            _ => Err("expected a positive exponent and a dark level".to_owned()),
        }
    })
}

/// [`recorded_response`]'s metadata value for a response.
pub fn response_metadata(gamma: f64, offset_dn: f64) -> String {
    format!("{gamma} {offset_dn}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(t: u64, x_mm: f64) -> TimedPose {
        TimedPose {
            log_time_ns: t,
            sequence: 0,
            timestamp_ns: Some(t),
            frame_id: "camera".into(),
            pose: Pose::translation(x_mm, 0.0, -800.0),
        }
    }

    /// A replay starts both components at one frame where it can, else each where it was
    /// first tracked.
    #[test]
    fn the_replay_starts_at_the_first_frame_both_were_tracked() {
        let x =
            |p: [Option<TimedPose>; 2]| p.map(|p| p.map(|p| (p.log_time_ns, p.pose.translation.x)));
        // The femur from frame 1 on (its earliest pose last in the list), the tibia from 2.
        let femoral = vec![at(3, 3.0), at(2, 2.0), at(1, 1.0)];
        let tibial = vec![at(2, 20.0), at(3, 30.0)];
        assert_eq!(
            x(first_tracked([femoral.clone(), tibial])),
            [Some((2, 2.0)), Some((2, 20.0))]
        );
        assert_eq!(
            x(first_tracked([femoral, vec![at(7, 70.0)]])),
            [Some((1, 1.0)), Some((7, 70.0))]
        );
        assert_eq!(x(first_tracked([vec![], vec![]])), [None, None]);
    }
}
