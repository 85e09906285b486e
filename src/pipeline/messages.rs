//! The messages between the stages.
//!
//! Every message is a fixed-size `#[repr(C)]` header plus a slice of fixed-size elements, so
//! the same types travel through iceoryx2 shared memory (the header as the sample's user
//! header, the slice as its payload, nothing serialised) and through crossbeam channels in one
//! process. Both transports therefore hand the stage code bit-identical inputs, which is what
//! makes an in-process run and a multi-process run of one recording agree exactly.
//!
//! | service | header | elements | from → to |
//! | --- | --- | --- | --- |
//! | `frames/raw` | [`FrameHeader`] | `u16` pixels | capture → correction, recorder |
//! | `frames/corrected` | [`FrameHeader`] | `u16` pixels | correction → contours, recorder |
//! | `contours` | [`ContourHeader`] | [`ContourPointWire`] | contours → registration ×2, recorder |
//! | `pose/conventional/C` | [`PoseHeader`] | [`RayWire`] | registration C → depth C, recorder |
//! | `pose/refined/C` | [`PoseHeader`] | [`RayWire`] (empty) | depth C → contours (warm start), recorder |
//! | `progress` | [`ProgressHeader`] | `u8` (empty) | recorder → capture (credits), supervisor |
//!
//! A message whose `status` is not [`Status::Ok`] carries no payload and a reason; it travels
//! down the chain like a frame so that every stage, and finally the recording, knows what
//! happened to every frame index.

use iceoryx2::prelude::ZeroCopySend;
use nalgebra::{Point2, Quaternion, Translation3, UnitQuaternion, Vector2};

use crate::contours::ContourPoint;
use crate::model::Component;
use crate::pose::Pose;

/// Longest reason text a message carries (bytes, UTF-8, truncated at a char boundary).
pub const REASON_BYTES: usize = 200;

/// What happened to a frame at the stage that sent the message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Status {
    /// The stage produced its result; the payload holds it.
    Ok = 0,
    /// The frame was unusable at this or an earlier stage (wrong size, unreadable file, no
    /// contour); the reason says why. Tracking goes on with the next frame.
    Skipped = 1,
    /// The stage ran but gave no result for this component (too few points, LM refused).
    Failed = 2,
    /// End of stream: no more frames will follow; stages pass it on and finish.
    End = 3,
}

impl Status {
    /// From the wire value (unknown values read as `Skipped`, never as `Ok`).
    pub fn from_wire(v: u32) -> Self {
        match v {
            0 => Status::Ok,
            2 => Status::Failed,
            3 => Status::End,
            _ => Status::Skipped,
        }
    }
}

/// A short reason text in a fixed buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("fluorotrack::Reason")]
#[repr(C)]
pub struct Reason {
    len: u32,
    bytes: [u8; REASON_BYTES],
}

impl Default for Reason {
    fn default() -> Self {
        Self {
            len: 0,
            bytes: [0; REASON_BYTES],
        }
    }
}

impl Reason {
    /// `text`, cut at the last char boundary that fits.
    pub fn new(text: &str) -> Self {
        let mut end = text.len().min(REASON_BYTES);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let mut r = Self::default();
        r.bytes[..end].copy_from_slice(&text.as_bytes()[..end]);
        r.len = end as u32;
        r
    }

    /// `text`, or where it does not fit "…" and its end: for a frame's source, whose file
    /// name is at the end of its path.
    pub fn keeping_end(text: &str) -> Self {
        const CUT: &str = "…";
        if text.len() <= REASON_BYTES {
            return Self::new(text);
        }
        let mut start = text.len() - (REASON_BYTES - CUT.len());
        while !text.is_char_boundary(start) {
            start += 1;
        }
        Self::new(&format!("{CUT}{}", &text[start..]))
    }

    /// The text (empty when none was given).
    pub fn as_str(&self) -> &str {
        let n = (self.len as usize).min(REASON_BYTES);
        std::str::from_utf8(&self.bytes[..n]).unwrap_or("(reason not UTF-8)")
    }

    /// `None` when empty.
    pub fn to_option(&self) -> Option<String> {
        let s = self.as_str();
        (!s.is_empty()).then(|| s.to_owned())
    }
}

/// A pose on the wire: `camera_from_model`, translation in mm, unit quaternion `[i, j, k, w]`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::PoseWire")]
#[repr(C)]
pub struct PoseWire {
    /// Translation (mm).
    pub translation_mm: [f64; 3],
    /// Rotation as a unit quaternion, `[i, j, k, w]`.
    pub rotation_ijkw: [f64; 4],
}

impl From<&Pose> for PoseWire {
    fn from(p: &Pose) -> Self {
        let t = p.translation.vector;
        let q = p.rotation.quaternion().coords;
        Self {
            translation_mm: [t.x, t.y, t.z],
            rotation_ijkw: [q.x, q.y, q.z, q.w],
        }
    }
}

impl PoseWire {
    /// Back to a pose; `None` unless finite with a (nearly) unit quaternion.
    pub fn to_pose(&self) -> Option<Pose> {
        let [x, y, z] = self.translation_mm;
        let [i, j, k, w] = self.rotation_ijkw;
        let all = [x, y, z, i, j, k, w];
        if !all.iter().all(|v| v.is_finite()) {
            return None;
        }
        let q = Quaternion::new(w, i, j, k);
        if (q.norm() - 1.0).abs() > 1e-6 {
            return None;
        }
        Some(Pose::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::new_unchecked(q),
        ))
    }
}

/// Monotonic clock (ns) shared by every process on the machine (`CLOCK_MONOTONIC`), for
/// latencies measured across stages.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC is always available on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The stages, in pipeline order; also the index into [`Stamps`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StageId {
    /// Capture adapter.
    Capture = 0,
    /// Distortion correction.
    Correction = 1,
    /// Contour detection.
    Contours = 2,
    /// Femoral registration (conventional LM).
    RegistrationFemoral = 3,
    /// Tibial registration (conventional LM).
    RegistrationTibial = 4,
    /// Femoral depth refinement.
    DepthFemoral = 5,
    /// Tibial depth refinement.
    DepthTibial = 6,
    /// Recorder.
    Recorder = 7,
}

/// Number of [`StageId`]s.
pub const STAGE_COUNT: usize = 8;

impl StageId {
    /// Every stage, in pipeline order.
    pub const ALL: [StageId; STAGE_COUNT] = [
        StageId::Capture,
        StageId::Correction,
        StageId::Contours,
        StageId::RegistrationFemoral,
        StageId::RegistrationTibial,
        StageId::DepthFemoral,
        StageId::DepthTibial,
        StageId::Recorder,
    ];

    /// The subcommand name (`fluorotrack stage NAME`) and the name in diagnostics.
    pub fn name(self) -> &'static str {
        match self {
            StageId::Capture => "capture",
            StageId::Correction => "correction",
            StageId::Contours => "contours",
            StageId::RegistrationFemoral => "registration-femoral",
            StageId::RegistrationTibial => "registration-tibial",
            StageId::DepthFemoral => "depth-femoral",
            StageId::DepthTibial => "depth-tibial",
            StageId::Recorder => "recorder",
        }
    }

    /// From a subcommand name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The registration stage of a component.
    pub fn registration(component: Component) -> Self {
        match component {
            Component::Femoral => StageId::RegistrationFemoral,
            Component::Tibial => StageId::RegistrationTibial,
        }
    }

    /// The depth stage of a component.
    pub fn depth(component: Component) -> Self {
        match component {
            Component::Femoral => StageId::DepthFemoral,
            Component::Tibial => StageId::DepthTibial,
        }
    }
}

/// Per-stage processing time of one frame (ns), filled in as the frame passes; 0 = not run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("fluorotrack::Stamps")]
#[repr(C)]
pub struct Stamps {
    /// Processing time per [`StageId`] (ns).
    pub busy_ns: [u64; STAGE_COUNT],
    /// [`monotonic_ns`] when each stage finished the frame; with the frame's latency origin
    /// this tells a stage's processing from its waiting in a queue.
    pub done_mono_ns: [u64; STAGE_COUNT],
}

impl Stamps {
    /// Records `ns` for `stage`, which finishes the frame now.
    pub fn set(&mut self, stage: StageId, ns: u64) {
        self.busy_ns[stage as usize] = ns;
        self.done_mono_ns[stage as usize] = monotonic_ns();
    }

    /// Elementwise maximum (merging the two components' branches).
    pub fn merged(&self, other: &Stamps) -> Stamps {
        let mut out = *self;
        for (o, b) in out.busy_ns.iter_mut().zip(other.busy_ns) {
            *o = (*o).max(b);
        }
        for (o, b) in out.done_mono_ns.iter_mut().zip(other.done_mono_ns) {
            *o = (*o).max(b);
        }
        out
    }
}

/// Header of a frame message (raw or corrected): the `#[repr(C)]` user header of the
/// `[u16]` pixel payload.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::FrameHeader")]
#[repr(C)]
pub struct FrameHeader {
    /// Session frame index (0, 1, …, in capture order; gaps are dropped frames).
    pub frame_index: u64,
    /// Capture time on the session's capture clock (ns): the recording's log time.
    pub capture_time_ns: u64,
    /// [`monotonic_ns`] when the frame entered the pipeline (latency origin).
    pub captured_mono_ns: u64,
    /// Width (pixels).
    pub width: u32,
    /// Height (pixels).
    pub height: u32,
    /// Significant bits per sample.
    pub bits: u32,
    /// [`Status`] as `u32`.
    pub status: u32,
    /// Frames the live capture adapter dropped so far (cumulative).
    pub dropped_total: u64,
    /// 1 when `truth_*` hold the ground truth (synthetic and replayed synthetic sessions).
    pub has_truth: u32,
    /// Alignment padding.
    pub _pad: u32,
    /// Ground-truth femoral pose.
    pub truth_femoral: PoseWire,
    /// Ground-truth tibial pose.
    pub truth_tibial: PoseWire,
    /// Processing times so far.
    pub stamps: Stamps,
    /// Why the frame is skipped (status `Skipped`), or where it came from (`Ok`).
    pub reason: Reason,
}

impl FrameHeader {
    /// The status.
    pub fn status(&self) -> Status {
        Status::from_wire(self.status)
    }

    /// Samples the payload must hold.
    pub fn sample_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// A predicted (warm-start) pose for one component, as the contour stage chose it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::Prediction")]
#[repr(C)]
pub struct PredictionWire {
    /// The start pose for this frame.
    pub start: PoseWire,
    /// Frame index of the last good refined pose it was predicted from (`u64::MAX`: the
    /// configured initial pose).
    pub from_frame: u64,
    /// 1 when a constant-velocity step from the last two good poses was applied.
    pub constant_velocity: u32,
    /// 0 while tracking; otherwise the track was lost and the start (no velocity) is its
    /// last good pose (1, `predictor::RECOVER_FROM_LAST`) or its last orientation at the
    /// joint centre its partner's newer pose gives (2, `predictor::RECOVER_FROM_PARTNER`).
    pub recovering: u32,
    /// Contour points of this component in the payload.
    pub points: u32,
    /// 1 when the contour stage re-centred `start` on the frame's edges by a search (the
    /// prediction was uncertain: first frame, a gap, a lost track, or it missed by more than
    /// a nearby shift recovers); 2 when it shifted a tracked start a few pixels onto its
    /// edges by edge support. `start` is then the moved pose.
    pub recentred: u32,
    /// Which start the contour stage took for a tracked component, by edge support: 0 the
    /// predictor's, k ≥ 1 its k-th alternative (1 the last pose, 2 half the step, 3 a
    /// constant-acceleration step); `start` is then the chosen pose (before any
    /// re-centring).
    pub chosen: u32,
    /// 1 when `start` is the component's first good pose, which this frame confirms: it is
    /// registered with the cold schedule (restarts, rays searched afresh), on contours now
    /// detected around that pose rather than around the configured one
    /// (`predictor::Predictor::predict`).
    pub confirm: u32,
}

impl PredictionWire {
    /// Whether the component has to be searched for on frame `frame_index`: its track was
    /// lost, or its last good pose is more than two frames old (a chair rise moves a component
    /// by up to 12 mm and turns the femur by up to 7° per frame, and a constant-velocity step
    /// is not extrapolated that far). Its depth may then have changed by more than a frame's
    /// motion too.
    pub fn needs_search(&self, frame_index: u64) -> bool {
        self.recovering != 0
            || (!self.from_configured_pose() && frame_index > self.from_frame.saturating_add(2))
    }

    /// Whether `start` began as the configured first-frame pose (re-centred on the frame's
    /// edges, perhaps), not as one predicted from a tracked frame: the component has no good
    /// pose in the contour stage's history, at the session's start or after a restart of
    /// that stage without the last poses (`Predictor::assume_lost`).
    pub fn from_configured_pose(&self) -> bool {
        self.from_frame == u64::MAX
    }

    /// Where the start came from, in words, for `/diagnostics`: the motion model (or the
    /// configured pose, or a lost track's recovery), and whether the contour stage then
    /// re-centred it on the frame's edges.
    pub fn start_source(&self) -> String {
        let model = if self.recovering == crate::pipeline::stages::predictor::RECOVER_FROM_PARTNER {
            "recovering: with the partner component"
        } else if self.recovering != 0 {
            "recovering: last good pose"
        } else if self.from_configured_pose() {
            "configured pose"
        } else if self.confirm != 0 {
            "first pose, confirmed"
        } else {
            match (self.constant_velocity, self.chosen) {
                (0, _) => "last pose",
                (_, 0) => "constant velocity",
                (_, 1) => "last pose (by edge support)",
                (_, 2) => "half step (by edge support)",
                (_, 3) => "constant acceleration (by edge support)",
                _ => "alternative start (by edge support)",
            }
        };
        match self.recentred {
            0 => model.to_owned(),
            crate::pipeline::stages::contours::SHIFTED => {
                format!("{model}, shifted onto its edges")
            }
            _ => format!("{model}, re-centred"),
        }
    }
}

/// Header of the contour message of one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::ContourHeader")]
#[repr(C)]
pub struct ContourHeader {
    /// Frame index.
    pub frame_index: u64,
    /// Capture time (ns).
    pub capture_time_ns: u64,
    /// Latency origin (see [`FrameHeader::captured_mono_ns`]).
    pub captured_mono_ns: u64,
    /// [`Status`].
    pub status: u32,
    /// Alignment padding.
    pub _pad: u32,
    /// Frames dropped at capture so far.
    pub dropped_total: u64,
    /// Femoral prediction (index 0) and tibial (index 1).
    pub predictions: [PredictionWire; 2],
    /// Processing times so far.
    pub stamps: Stamps,
    /// Why the frame was skipped, or the detector's note for an empty set.
    pub reason: Reason,
}

impl ContourHeader {
    /// The status.
    pub fn status(&self) -> Status {
        Status::from_wire(self.status)
    }

    /// The prediction of a component.
    pub fn prediction(&self, component: Component) -> &PredictionWire {
        &self.predictions[component_index(component)]
    }
}

/// Index of a component in two-element arrays (femoral 0, tibial 1).
pub fn component_index(component: Component) -> usize {
    match component {
        Component::Femoral => 0,
        Component::Tibial => 1,
    }
}

/// The two components, in [`component_index`] order.
pub const COMPONENTS: [Component; 2] = [Component::Femoral, Component::Tibial];

/// One contour point on the wire.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::ContourPoint")]
#[repr(C)]
pub struct ContourPointWire {
    /// Corrected-image pixel position (pixel centres at k + ½).
    pub pixel: [f64; 2],
    /// Image-plane position relative to the principal point (mm).
    pub image_mm: [f64; 2],
    /// Unit outward normal in pixels.
    pub normal: [f64; 2],
    /// Edge strength.
    pub strength: f64,
    /// [`component_index`] of the component it was assigned to.
    pub component: u32,
    /// Alignment padding.
    pub _pad: u32,
}

impl ContourPointWire {
    /// A point assigned to `component`.
    pub fn new(p: &ContourPoint, component: Component) -> Self {
        Self {
            pixel: [p.pixel.x, p.pixel.y],
            image_mm: [p.image_mm.x, p.image_mm.y],
            normal: [p.normal_px.x, p.normal_px.y],
            strength: p.strength,
            component: component_index(component) as u32,
            _pad: 0,
        }
    }

    /// Back to the library's contour point.
    pub fn to_point(&self) -> ContourPoint {
        ContourPoint {
            pixel: Point2::new(self.pixel[0], self.pixel[1]),
            image_mm: Point2::new(self.image_mm[0], self.image_mm[1]),
            normal_px: Vector2::new(self.normal[0], self.normal[1]),
            strength: self.strength,
        }
    }
}

/// Header of a pose message (conventional from a registration stage, refined from a depth
/// stage).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::PoseHeader")]
#[repr(C)]
pub struct PoseHeader {
    /// Frame index.
    pub frame_index: u64,
    /// Capture time (ns).
    pub capture_time_ns: u64,
    /// Latency origin.
    pub captured_mono_ns: u64,
    /// [`component_index`].
    pub component: u32,
    /// [`Status`].
    pub status: u32,
    /// The pose (`camera_from_model`); meaningful with status `Ok`.
    pub pose: PoseWire,
    /// The conventional pose this result started from (equal to `pose` for a conventional
    /// message).
    pub conventional: PoseWire,
    /// RMSD of the fit (Eq. 3), mm.
    pub rmsd_mm: f64,
    /// RMSD of the conventional fit, mm.
    pub conventional_rmsd_mm: f64,
    /// LM iterations in total.
    pub iterations: u32,
    /// Contour points used.
    pub points: u32,
    /// The start (prediction) the fit began from.
    pub start: PredictionWire,
    /// Frames dropped at capture so far.
    pub dropped_total: u64,
    /// Processing times so far.
    pub stamps: Stamps,
    /// Why there is no pose.
    pub reason: Reason,
}

impl PoseHeader {
    /// The status.
    pub fn status(&self) -> Status {
        Status::from_wire(self.status)
    }

    /// The component.
    pub fn component(&self) -> Component {
        if self.component == 0 {
            Component::Femoral
        } else {
            Component::Tibial
        }
    }
}

/// One ray of a fit: the contour point's image-plane position and the ray minimisers the fit
/// ended with (hints for the next stage's ray search).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::Ray")]
#[repr(C)]
pub struct RayWire {
    /// Corrected-image pixel position.
    pub pixel: [f64; 2],
    /// Image-plane position (mm).
    pub image_mm: [f64; 2],
    /// Ray parameters of the minimisers (NaN when none).
    pub lambda: [f64; 2],
}

/// The recorder's progress: the last frame it finished, so the capture stage can keep a
/// bounded number of frames in flight.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fluorotrack::ProgressHeader")]
#[repr(C)]
pub struct ProgressHeader {
    /// Frame index just recorded (with or without poses).
    pub frame_index: u64,
    /// Frames recorded so far.
    pub frames_recorded: u64,
    /// Frames with both refined poses so far.
    pub frames_tracked: u64,
    /// Frames lost inside the pipeline so far (never completed).
    pub frames_lost: u64,
    /// 1 once the recorder has finished the file (end of stream).
    pub finished: u32,
    /// Alignment padding.
    pub _pad: u32,
    /// When the recorder wrote the frame ([`monotonic_ns`]): the progress display's times,
    /// to the frame rather than to when it looked.
    pub recorded_mono_ns: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_source_keeps_its_file_name_and_a_short_one_is_kept_whole() {
        assert_eq!(Reason::keeping_end("AT_0160.tif").as_str(), "AT_0160.tif");
        let long = format!("/{}/ÄT_0160.tif", "dir/".repeat(80));
        let kept = Reason::keeping_end(&long);
        assert!(kept.as_str().len() <= REASON_BYTES, "{}", kept.as_str());
        assert!(kept.as_str().starts_with('…'), "{}", kept.as_str());
        assert!(kept.as_str().ends_with("/ÄT_0160.tif"), "{}", kept.as_str());
        // Cut inside a multi-byte character: moved to the next boundary.
        let wide = "é".repeat(150);
        let kept = Reason::keeping_end(&wide);
        assert!(kept.as_str().len() <= REASON_BYTES);
        assert!(
            kept.as_str()
                .trim_start_matches('…')
                .chars()
                .all(|c| c == 'é')
        );
    }
}
