//! The first frame's start: how far a person's alignment of the first frame may be off for
//! the streaming tracker to register it and track on.
//!
//! Each run is the whole pipeline in process (`session::run_in_process`) over the first
//! frames of the synthetic chair rise, unpaced, with both components started off frame 0's
//! true pose by the same offset: a shift in the image plane, a turn about each camera axis
//! (about the component's centroid), both with signs alternating from one start to the next,
//! and a shift in depth as given. The recording is then scored against the truth
//! ([`crate::evaluate::evaluate_recording`]). The configured settings are the session's
//! (the built-in live default unless given), only the capture and the start poses replaced.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use nalgebra::Vector3;
use serde::Serialize;

use crate::evaluate::{ComponentEvaluation, EvaluateError, evaluate_recording};
use crate::model::Component;
use crate::pipeline::capture::CaptureConfig;
use crate::pipeline::session::{
    InitialPoses, PipelineConfig, PoseSpec, SessionError, prepare, run_in_process,
};
use crate::pose::{Pose, apply_camera_increment, euler312_from_pose};
use crate::recording::RecordingError;
use crate::recording::track::{RecordedComponent, TrackedRecording};
use crate::synthetic::world::{SynthSettings, SyntheticWorld, WorldError};

/// A component tracked farther than this from the truth over the run is on a wrong pose:
/// depth RMSE (mm)…
pub const WRONG_DEPTH_MM: f64 = 1.5;
/// …in-plane RMSE (mm)…
pub const WRONG_IN_PLANE_MM: f64 = 0.5;
/// …or the largest rotation RMSE of the three axes (deg). Twice or more the targets of a
/// tracked frame (1 mm depth with noise, 0.15 mm in-plane): the false minima this finds are
/// a tray's near-mirror 3 mm / 2° away or a femur tens of millimetres off.
pub const WRONG_ROTATION_DEG: f64 = 1.0;

/// Why the experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum AcquisitionError {
    /// The synthetic world failed.
    #[error(transparent)]
    World(#[from] WorldError),
    /// A session could not be prepared or run.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// A session's recording could not be scored.
    #[error(transparent)]
    Evaluate(#[from] EvaluateError),
    /// A session's recording could not be read back.
    #[error(transparent)]
    Read(#[from] RecordingError),
    /// Nothing to run.
    #[error("{0}")]
    Options(String),
}

/// The starts to try: every combination of the three offsets.
#[derive(Debug, Clone)]
pub struct AcquisitionOptions {
    /// Frames of the rise each run tracks (from frame 0).
    pub frames: u64,
    /// Shifts in the image plane (mm, along x and y at once: |shift| = √2 × this).
    pub in_plane_mm: Vec<f64>,
    /// Turns about each camera axis (deg; the total turn is about √3 × this).
    pub rotation_deg: Vec<f64>,
    /// Shifts in depth (mm, + towards the focus).
    pub depth_mm: Vec<f64>,
}

impl Default for AcquisitionOptions {
    fn default() -> Self {
        Self {
            frames: 6,
            in_plane_mm: vec![0.0, 5.0, 10.0],
            rotation_deg: vec![0.0, 5.0, 10.0],
            depth_mm: vec![-40.0, -20.0, 0.0, 20.0, 40.0],
        }
    }
}

/// How one start offset was applied (signs included).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StartOffset {
    /// Shift along the camera's x and y (mm): `[s·d, −s·d]`.
    pub in_plane_mm: [f64; 2],
    /// Turns about the camera's x, y, z (deg): `[s·r, −s·r, s·r]`.
    pub rotation_deg: [f64; 3],
    /// Shift along the camera's z (mm).
    pub depth_mm: f64,
}

/// What became of one component from one start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Registered on frame 0 and tracked within the limits on every frame.
    Acquired,
    /// Within the limits where tracked, but frame 0 (or a later one) failed or was lost.
    AcquiredLate,
    /// Tracked on a wrong pose ([`WRONG_DEPTH_MM`], [`WRONG_IN_PLANE_MM`],
    /// [`WRONG_ROTATION_DEG`]), or never tracked.
    Wrong,
}

impl Outcome {
    /// In words, for tables.
    pub fn label(self) -> &'static str {
        match self {
            Self::Acquired => "acquired",
            Self::AcquiredLate => "acquired late",
            Self::Wrong => "wrong",
        }
    }
}

/// One component of one run.
#[derive(Debug, Clone, Serialize)]
pub struct ComponentOutcome {
    /// `femoral` / `tibial`.
    pub component: &'static str,
    /// The verdict.
    pub outcome: Outcome,
    /// Frames with a refined pose.
    pub frames_tracked: usize,
    /// Frames without a refined pose.
    pub frames_failed: usize,
    /// RMSE over the tracked frames: depth (mm), in-plane (mm), the largest of the three
    /// rotations (deg). `None` when nothing was tracked.
    pub depth_rmse_mm: Option<f64>,
    /// See [`Self::depth_rmse_mm`].
    pub in_plane_rmse_mm: Option<f64>,
    /// See [`Self::depth_rmse_mm`].
    pub rotation_rmse_deg: Option<f64>,
    /// Why frame 0 has no pose, if it has none.
    pub first_frame_failure: Option<String>,
}

/// One start.
#[derive(Debug, Clone, Serialize)]
pub struct AcquisitionRow {
    /// The offset from frame 0's truth.
    pub offset: StartOffset,
    /// Femoral, tibial.
    pub components: Vec<ComponentOutcome>,
}

/// Counts of the outcomes of one component over all starts.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct OutcomeCounts {
    /// [`Outcome::Acquired`].
    pub acquired: usize,
    /// [`Outcome::AcquiredLate`].
    pub acquired_late: usize,
    /// [`Outcome::Wrong`].
    pub wrong: usize,
}

/// The whole experiment.
#[derive(Debug, Clone, Serialize)]
pub struct AcquisitionReport {
    /// Frames per run.
    pub frames: u64,
    /// Every start.
    pub rows: Vec<AcquisitionRow>,
    /// Femoral and tibial counts.
    pub femoral: OutcomeCounts,
    /// See [`Self::femoral`].
    pub tibial: OutcomeCounts,
    /// Starts from which both components were [`Outcome::Acquired`].
    pub both_acquired: usize,
}

/// `camera_from_model` moved by `offset` about `centroid_model`.
fn offset_pose(
    camera_from_model: &Pose,
    centroid_model: &nalgebra::Point3<f64>,
    o: &StartOffset,
) -> Pose {
    let [dx, dy] = o.in_plane_mm;
    apply_camera_increment(
        camera_from_model,
        &(camera_from_model * centroid_model),
        &Vector3::from(o.rotation_deg.map(f64::to_radians)),
        &Vector3::new(dx, dy, o.depth_mm),
    )
}

fn pose_spec(pose: &Pose) -> PoseSpec {
    let (t, z, x, y) = euler312_from_pose(pose);
    PoseSpec {
        translation_mm: [t.x, t.y, t.z],
        euler312_deg: [z, x, y].map(f64::to_degrees),
    }
}

fn outcome_of(
    component: Component,
    frames: u64,
    evaluation: Option<&ComponentEvaluation>,
    first: Option<&RecordedComponent>,
) -> ComponentOutcome {
    let refined = evaluation.and_then(|e| e.refined.as_ref());
    let depth = refined.map(|r| r.rmse.tz_mm);
    let in_plane = refined.map(|r| r.rmse.tx_mm.hypot(r.rmse.ty_mm));
    let rotation = refined.map(|r| r.rmse.rx_deg.max(r.rmse.ry_deg).max(r.rmse.rz_deg));
    let (tracked, failed) = evaluation.map_or((0, 0), |e| (e.frames_tracked, e.frames_failed));
    let first_frame_failure = match first {
        Some(c) if c.refined.is_some() => None,
        Some(c) => Some(c.failure.clone().unwrap_or_else(|| "no pose".into())),
        None => Some("frame 0 not recorded".into()),
    };
    let wrong = match (depth, in_plane, rotation) {
        (Some(d), Some(p), Some(r)) => {
            d > WRONG_DEPTH_MM || p > WRONG_IN_PLANE_MM || r > WRONG_ROTATION_DEG
        }
        _ => true,
    };
    let outcome = if wrong || tracked == 0 {
        Outcome::Wrong
    } else if failed > 0 || tracked as u64 != frames || first_frame_failure.is_some() {
        Outcome::AcquiredLate
    } else {
        Outcome::Acquired
    };
    ComponentOutcome {
        component: component.name(),
        outcome,
        frames_tracked: tracked,
        frames_failed: failed,
        depth_rmse_mm: depth,
        in_plane_rmse_mm: in_plane,
        rotation_rmse_deg: rotation,
        first_frame_failure,
    }
}

/// Runs the pipeline from every start of `options` with the settings of `base`, in the
/// scratch directory `dir` (each run's recording is removed once scored); `on_run` is
/// called after each.
pub fn acquisition(
    base: &PipelineConfig,
    options: &AcquisitionOptions,
    dir: &Path,
    mut on_run: impl FnMut(&AcquisitionRow),
) -> Result<AcquisitionReport, AcquisitionError> {
    if options.frames == 0
        || options.in_plane_mm.is_empty()
        || options.rotation_deg.is_empty()
        || options.depth_mm.is_empty()
    {
        return Err(AcquisitionError::Options(
            "acquisition needs at least one frame and one value of each offset".into(),
        ));
    }
    let world = match &base.capture {
        CaptureConfig::Synthetic { world, .. } => world.clone(),
        _ => SynthSettings::default(),
    };
    let truth_world = SyntheticWorld::new(world.clone())?;
    let truth = truth_world.truth()[0];
    let centroids = [
        truth_world.femoral_mesh().volume_centroid(),
        truth_world.tibial_mesh().volume_centroid(),
    ];
    let mut rows = Vec::new();
    let mut k = 0usize;
    for &d in &options.in_plane_mm {
        for &r in &options.rotation_deg {
            for &dz in &options.depth_mm {
                let s = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
                // `+ 0.0`: a zero offset reads 0, not −0.
                let offset = StartOffset {
                    in_plane_mm: [s * d + 0.0, -s * d + 0.0],
                    rotation_deg: [s * r + 0.0, -s * r + 0.0, s * r + 0.0],
                    depth_mm: dz + 0.0,
                };
                let mut config = base.clone();
                config.capture = CaptureConfig::Synthetic {
                    world: world.clone(),
                    frames: Some(options.frames),
                    duration_s: None,
                    paced: false,
                };
                config.initial = InitialPoses {
                    femoral: Some(pose_spec(&offset_pose(
                        &truth.camera_from_femoral,
                        &centroids[0],
                        &offset,
                    ))),
                    tibial: Some(pose_spec(&offset_pose(
                        &truth.camera_from_tibial,
                        &centroids[1],
                        &offset,
                    ))),
                    ..InitialPoses::default()
                };
                config.recording.outlines = false;
                config.recording.corrected = false;
                // The text only goes into the recording as its config attachment.
                let text = toml::to_string(&config).unwrap_or_default();
                let out = dir.join(format!("start-{k}.mcap"));
                let plan = prepare(&config, &text, &out, &dir.join(format!("session-{k}")))?;
                run_in_process(&plan, Arc::new(AtomicBool::new(false)))?;
                // A start from which neither component got any pose is an outcome (wrong for
                // both), not a failure of the experiment.
                let report = match evaluate_recording(&out) {
                    Ok(r) => Some(r),
                    Err(EvaluateError::NoPoses { .. }) => None,
                    Err(e) => return Err(e.into()),
                };
                let frames = TrackedRecording::open(&out)?.frames()?;
                let first = frames.iter().find(|f| f.frame_index == 0);
                let components = [Component::Femoral, Component::Tibial]
                    .iter()
                    .map(|&c| {
                        outcome_of(
                            c,
                            options.frames,
                            report.as_ref().and_then(|r| {
                                r.components.iter().find(|e| e.component == c.name())
                            }),
                            first.map(|f| match c {
                                Component::Femoral => &f.femoral,
                                Component::Tibial => &f.tibial,
                            }),
                        )
                    })
                    .collect();
                // Scratch: a failed removal only leaves a file in the scratch directory.
                let _ = std::fs::remove_file(&out);
                let row = AcquisitionRow { offset, components };
                on_run(&row);
                rows.push(row);
                k += 1;
            }
        }
    }
    let count = |ci: usize| {
        let mut c = OutcomeCounts::default();
        for row in &rows {
            match row.components[ci].outcome {
                Outcome::Acquired => c.acquired += 1,
                Outcome::AcquiredLate => c.acquired_late += 1,
                Outcome::Wrong => c.wrong += 1,
            }
        }
        c
    };
    let both_acquired = rows
        .iter()
        .filter(|r| r.components.iter().all(|c| c.outcome == Outcome::Acquired))
        .count();
    Ok(AcquisitionReport {
        frames: options.frames,
        femoral: count(0),
        tibial: count(1),
        both_acquired,
        rows,
    })
}
