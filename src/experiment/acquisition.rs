//! The first frame's start: how far a person's alignment of the first frame may be off for
//! the streaming tracker to register it and track on.
//!
//! Each run is the whole pipeline in process (`session::run_in_process`) over the first
//! frames of the synthetic chair rise, unpaced, with both components started off frame 0's
//! true pose by the same offset: a shift in the image plane, a turn about each camera axis
//! (about the component's centroid), both with signs alternating from one start to the next,
//! and a shift in depth as given. Each frame of the recording is then judged against the
//! truth ([`Outcome`]), and the run's RMSE is taken from
//! [`crate::evaluate::evaluate_recording`]. The configured settings are the session's
//! (the built-in live default unless given), only the capture and the start poses replaced.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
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
use crate::pose::{Pose, PoseError, apply_camera_increment, euler312_from_pose};
use crate::recording::track::{RecordedComponent, TrackedRecording};
use crate::recording::{RecordingError, poses_by_time};
use crate::synthetic::world::{SynthSettings, SyntheticWorld, WorldError};

/// A tracked frame is on a wrong pose beyond this depth error (mm)…
pub const WRONG_DEPTH_MM: f64 = 2.0;
/// …in-plane error (mm)…
pub const WRONG_IN_PLANE_MM: f64 = 0.5;
/// …or error about any one camera axis (deg). 1.5–2.5 times what the right fits show on single
/// frames at the default dose (tibial depth within 1.3 mm, rotations within 0.4°); the false
/// minima this finds are a tray's second minimum 3–3.5 mm / 1.3–2.7° away or a femur tens of
/// millimetres off.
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
    /// A recording to keep could not be written.
    #[error("keeping the recording {path}: {source}")]
    Keep {
        /// Where it was to go.
        path: PathBuf,
        /// Why it failed.
        source: std::io::Error,
    },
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
    /// Keep each start's recording here as `start-K.mcap` (K in the order of the rows), for
    /// a look at a wrong one in a viewer or with `evaluate --frames`; `None` removes them. The
    /// directory is created; files of those names in it are replaced.
    pub keep: Option<PathBuf>,
}

impl Default for AcquisitionOptions {
    fn default() -> Self {
        Self {
            frames: 6,
            in_plane_mm: vec![0.0, 5.0, 10.0],
            rotation_deg: vec![0.0, 5.0, 10.0],
            depth_mm: vec![-40.0, -20.0, 0.0, 20.0, 40.0],
            keep: None,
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

/// What became of one component from one start, judged frame by frame: a frame is right
/// when it has a refined pose within [`WRONG_DEPTH_MM`], [`WRONG_IN_PLANE_MM`] and
/// [`WRONG_ROTATION_DEG`] of the truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Every frame right, from frame 0 on.
    Acquired,
    /// Every frame right from a frame k > 0 on (a frame before it failed, or was wrong).
    AcquiredLate,
    /// The last frame is not right: the track ended on a wrong pose, or without one.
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
    /// The first frame from which every frame is right (see [`Outcome`]); `None` when the
    /// last one is not.
    pub acquired_on_frame: Option<u64>,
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

/// Whether a refined pose lies within the limits of [`Outcome`] of the truth.
fn right(estimate: &Pose, truth: &Pose) -> bool {
    let e = PoseError::between(estimate, truth);
    e.translation_mm.z.abs() <= WRONG_DEPTH_MM
        && e.in_plane_mm() <= WRONG_IN_PLANE_MM
        && e.rotation_rad.amax().to_degrees() <= WRONG_ROTATION_DEG
}

/// The first of `frames` frames (0, 1, …) from which every frame is right: `right_frames`
/// says which are.
fn acquired_on(frames: u64, right_frames: &HashSet<u64>) -> Option<u64> {
    (0..frames)
        .rev()
        .take_while(|k| right_frames.contains(k))
        .last()
}

fn outcome_of(
    component: Component,
    frames: u64,
    evaluation: Option<&ComponentEvaluation>,
    first: Option<&RecordedComponent>,
    right_frames: &HashSet<u64>,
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
    let acquired_on_frame = acquired_on(frames, right_frames);
    let outcome = match acquired_on_frame {
        Some(0) => Outcome::Acquired,
        Some(_) => Outcome::AcquiredLate,
        None => Outcome::Wrong,
    };
    ComponentOutcome {
        component: component.name(),
        outcome,
        frames_tracked: tracked,
        frames_failed: failed,
        acquired_on_frame,
        depth_rmse_mm: depth,
        in_plane_rmse_mm: in_plane,
        rotation_rmse_deg: rotation,
        first_frame_failure,
    }
}

/// Runs the pipeline from every start of `options` with the settings of `base`, in the
/// scratch directory `dir` (each run's recording is removed once scored, or moved to
/// [`AcquisitionOptions::keep`]); `on_run` is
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
    if let Some(keep) = &options.keep {
        std::fs::create_dir_all(keep).map_err(|source| AcquisitionError::Keep {
            path: keep.clone(),
            source,
        })?;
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
                let recording = TrackedRecording::open(&out)?;
                let frames = recording.frames()?;
                let first = frames.iter().find(|f| f.frame_index == 0);
                let mut components = Vec::new();
                for c in [Component::Femoral, Component::Tibial] {
                    let truth = poses_by_time(recording.ground_truth(c)?);
                    let right_frames: HashSet<u64> = frames
                        .iter()
                        .filter(
                            |f| match (&f.of(c).refined, truth.get(&f.capture_time_ns)) {
                                (Some(p), Some(t)) => right(p, t),
                                _ => false,
                            },
                        )
                        .map(|f| f.frame_index)
                        .collect();
                    components.push(outcome_of(
                        c,
                        options.frames,
                        report
                            .as_ref()
                            .and_then(|r| r.components.iter().find(|e| e.component == c.name())),
                        first.map(|f| f.of(c)),
                        &right_frames,
                    ));
                }
                match &options.keep {
                    Some(keep) => {
                        let kept = keep.join(format!("start-{k}.mcap"));
                        // A rename fails across file systems: copy then.
                        if std::fs::rename(&out, &kept).is_err() {
                            std::fs::copy(&out, &kept).map_err(|source| {
                                AcquisitionError::Keep {
                                    path: kept.clone(),
                                    source,
                                }
                            })?;
                            let _ = std::fs::remove_file(&out);
                        }
                    }
                    // Scratch: a failed removal only leaves a file in the scratch directory.
                    None => {
                        let _ = std::fs::remove_file(&out);
                    }
                }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_start_is_acquired_from_the_first_frame_after_which_every_frame_is_right() {
        let set = |v: &[u64]| v.iter().copied().collect::<HashSet<u64>>();
        assert_eq!(acquired_on(4, &set(&[0, 1, 2, 3])), Some(0));
        assert_eq!(acquired_on(4, &set(&[1, 2, 3])), Some(1));
        // A wrong frame in between: acquired after it.
        assert_eq!(acquired_on(4, &set(&[0, 1, 3])), Some(3));
        // The last frame wrong (or missing): not acquired, whatever came before.
        assert_eq!(acquired_on(4, &set(&[0, 1, 2])), None);
        assert_eq!(acquired_on(0, &set(&[])), None);
    }

    #[test]
    fn a_frame_is_right_within_the_limits_about_each_axis() {
        let truth = Pose::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, -900.0),
            nalgebra::UnitQuaternion::identity(),
        );
        let moved = |t: Vector3<f64>, r_deg: Vector3<f64>| {
            Pose::from_parts(
                (truth.translation.vector + t).into(),
                nalgebra::UnitQuaternion::from_scaled_axis(r_deg.map(f64::to_radians)),
            )
        };
        assert!(right(
            &moved(Vector3::new(0.3, 0.3, 1.9), Vector3::new(0.9, -0.9, 0.9)),
            &truth
        ));
        assert!(!right(
            &moved(Vector3::new(0.0, 0.0, 2.1), Vector3::zeros()),
            &truth
        ));
        assert!(!right(
            &moved(Vector3::new(0.4, 0.4, 0.0), Vector3::zeros()),
            &truth
        ));
        assert!(!right(
            &moved(Vector3::zeros(), Vector3::new(0.0, 1.1, 0.0)),
            &truth
        ));
    }
}
