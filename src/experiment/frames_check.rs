//! End to end on synthetic frames: distortion calibrated from the session's own bead-grid
//! frame, every trial frame corrected, contours detected around a start pose, both
//! components registered (proposed method), and the poses scored against the truth.
//!
//! The start of frame k is the *previous* frame's true pose moved by 2 mm along each camera
//! axis and turned by 2° about each (frame 0 starts from its own truth so moved), which is what
//! a tracker warm-started from its last result faces at 7.5 fps, with margin.

use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::contours::detect::{ContourError, DetectorParams};
use crate::experiment::stats::{ErrorStats, Summary};
use crate::imaging::calibration::CalibrationError;
use crate::imaging::calibration::distortion_fit::{DistortionFitParams, calibrate_distortion};
use crate::imaging::correction::{CorrectionError, Undistorter};
use crate::model::Component;
use crate::pose::{Pose, PoseError};
use crate::registration::distance_map::{DistanceMap, DistanceMapError, DistanceMapParams};
use crate::registration::frame::FrameRegistrationError;
use crate::registration::frame::{ComponentInput, register_frame};
use crate::registration::{RegistrationError, RegistrationParams};
use crate::synthetic::world::{SynthSettings, SyntheticWorld, WorldError};

/// Why the check could not run.
#[derive(Debug, thiserror::Error)]
pub enum FramesCheckError {
    /// The synthetic world failed.
    #[error(transparent)]
    World(#[from] WorldError),
    /// Distortion calibration failed.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// Correction failed.
    #[error(transparent)]
    Correction(#[from] CorrectionError),
    /// Contour detection failed.
    #[error(transparent)]
    Contours(#[from] ContourError),
    /// A distance map could not be built.
    #[error(transparent)]
    Map(#[from] DistanceMapError),
}

/// Per-component result over the trial.
#[derive(Debug, Clone, Serialize)]
pub struct ComponentResult {
    /// `femoral` / `tibial`.
    pub component: String,
    /// Frames registered.
    pub registered: usize,
    /// Frames that failed (too few points, registration refused).
    pub failed: usize,
    /// RMSE of depth (camera z), mm.
    pub depth_rmse_mm: f64,
    /// Mean depth error, mm.
    pub depth_bias_mm: f64,
    /// RMSE of the in-plane translation (x, y), mm.
    pub in_plane_rmse_mm: f64,
    /// RMSE of the rotation error per camera axis, degrees.
    pub rotation_rmse_deg: [f64; 3],
    /// Contour points per frame, median.
    pub points_median: f64,
}

/// One component on one frame: what the diagnosis of a failure needs.
#[derive(Debug, Clone, Serialize)]
pub struct FrameRow {
    /// Frame index.
    pub frame: usize,
    /// `femoral` / `tibial`.
    pub component: String,
    /// Contour points of the final fit.
    pub points: usize,
    /// Why there is no pose (`None` when registered).
    pub failure: Option<String>,
    /// Pose error against the truth (x, y, z mm; rotation about x, y, z degrees), when
    /// registered.
    pub error: Option<[f64; 6]>,
    /// Final RMSD (mm), also for refused fits when the registration core ran.
    pub rmsd_mm: Option<f64>,
}

/// Options of [`frames_check`].
#[derive(Debug, Clone, Copy)]
pub struct FramesCheckOptions {
    /// Frames of the chair rise.
    pub frames: usize,
    /// Register with [`RegistrationParams::tracking`] (what the streaming tracker uses) instead
    /// of the default (cold-start) schedule.
    pub tracking: bool,
    /// Robust weights of the registration.
    pub robust: crate::registration::lm::Robust,
    /// Correct the contours' rim bias ([`crate::contours::rim`]).
    pub rim_correction: bool,
    /// Locate contour points by the profile fit ([`DetectorParams::profile_fit`]).
    pub profile_fit: bool,
    /// [`DetectorParams::guided_px`].
    pub guided_px: f64,
    /// [`DetectorParams::along_edge_px`].
    pub along_edge_px: f64,
    /// Render the tibia cut flat under the tray ([`SynthSettings::resected_tibia`]).
    pub resected_tibia: bool,
}

/// What `experiment frames-check` prints.
#[derive(Debug, Clone, Serialize)]
pub struct FramesCheckReport {
    /// Trial frames.
    pub frames: usize,
    /// Distortion fit residual (bead centroids), px RMS.
    pub distortion_fit_rms_px: f64,
    /// Registration settings: `default` or `tracking`.
    pub registration: String,
    /// Robust weights used.
    pub robust: crate::registration::lm::Robust,
    /// [`DetectorParams::guided_px`] of the detection.
    pub guided_px: f64,
    /// Whether the phantom's tibia was cut flat under the tray
    /// ([`SynthSettings::resected_tibia`]).
    pub resected_tibia: bool,
    /// Per component.
    pub components: Vec<ComponentResult>,
    /// Per frame and component.
    pub rows: Vec<FrameRow>,
    /// Time per frame: correction + contours + both registrations (ms).
    pub frame_ms: Summary,
}

/// The start pose for a frame: `truth` moved by +2 mm per camera axis and turned by 2°
/// about each camera axis.
pub fn perturbed_start(truth: &Pose) -> Pose {
    let d = 2f64.to_radians();
    let turn = UnitQuaternion::from_scaled_axis(Vector3::new(d, -d, d));
    let mut start = *truth;
    start.translation.vector += Vector3::new(2.0, -2.0, 2.0);
    start.rotation = turn * start.rotation;
    start
}

/// Runs the whole chain on `frames` synthetic frames (distortion on, default dose).
pub fn frames_check(
    options: &FramesCheckOptions,
    mut on_frame: impl FnMut(),
) -> Result<FramesCheckReport, FramesCheckError> {
    let frames = options.frames;
    let settings = SynthSettings {
        frames,
        resected_tibia: options.resected_tibia,
        ..SynthSettings::default()
    };
    let mut world = SyntheticWorld::new(settings.clone())?;
    let scope = *world.renderer().scope();
    let [grid, _] = world.phantoms();
    let grid_frame = world.render_phantom(&grid, 0)?;
    let fit = calibrate_distortion(
        &grid_frame,
        "bead-grid frame",
        grid.truth.pitch_mm,
        &DistortionFitParams::default(),
    )?;
    let undistorter = Undistorter::new(&fit.calibration)?;
    let params = DetectorParams {
        response_gamma: settings.xray.gamma,
        offset_dn: settings.xray.offset_dn,
        rim_correction: options.rim_correction,
        profile_fit: options.profile_fit,
        guided_px: options.guided_px,
        along_edge_px: options.along_edge_px,
        ..DetectorParams::default()
    };
    let map_params = DistanceMapParams::default();
    let femoral_map = DistanceMap::build(world.femoral_mesh(), &map_params)?;
    let tibial_map = DistanceMap::build(world.tibial_mesh(), &map_params)?;
    let mut registration = if options.tracking {
        RegistrationParams::tracking()
    } else {
        RegistrationParams::default()
    };
    registration.lm.robust = options.robust;
    let mut rows = Vec::new();
    let mut stats = [ErrorStats::default(), ErrorStats::default()];
    let mut failed = [0usize; 2];
    let mut points: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    let mut frame_ms = Vec::new();
    for k in 0..frames {
        let raw = world.render_frame(k)?;
        let truth = world.truth()[k];
        let previous = world.truth()[k.saturating_sub(1)];
        let starts = [
            perturbed_start(&previous.camera_from_femoral),
            perturbed_start(&previous.camera_from_tibial),
        ];
        tracing::debug!(frame = k, femoral = ?truth.camera_from_femoral, tibial = ?truth.camera_from_tibial, "truth");
        let t0 = Instant::now();
        let frame = undistorter.undistort(&raw)?;
        let inputs = [
            ComponentInput {
                component: Component::Femoral,
                mesh: world.femoral_mesh(),
                map: &femoral_map,
                start: starts[0],
            },
            ComponentInput {
                component: Component::Tibial,
                mesh: world.tibial_mesh(),
                map: &tibial_map,
                start: starts[1],
            },
        ];
        let (outcomes, _) = register_frame(&frame, &scope, &params, &inputs, &registration)?;
        for (c, outcome) in outcomes.iter().enumerate() {
            points[c].push(outcome.points as f64);
            let mut row = FrameRow {
                frame: k,
                component: outcome.component.name().to_string(),
                points: outcome.points,
                failure: None,
                error: None,
                rmsd_mm: None,
            };
            match &outcome.result {
                Ok(r) => {
                    let t = if c == 0 {
                        truth.camera_from_femoral
                    } else {
                        truth.camera_from_tibial
                    };
                    let e = PoseError::between(&r.pose, &t);
                    stats[c].push(&e);
                    row.error = Some(e.as_mm_deg());
                    row.rmsd_mm = Some(r.rmsd_mm);
                }
                Err(e) => {
                    failed[c] += 1;
                    row.failure = Some(e.to_string());
                    if let FrameRegistrationError::Registration(RegistrationError::NotConverged {
                        registration,
                        ..
                    }) = e
                    {
                        row.rmsd_mm = Some(registration.rmsd_mm);
                    }
                }
            }
            rows.push(row);
        }
        frame_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        on_frame();
    }
    let components = ["femoral", "tibial"]
        .iter()
        .enumerate()
        .map(|(c, name)| {
            // No registered frame: NaN (printed as such), not a perfect 0.
            let (rmse, mean) = if stats[c].is_empty() {
                ([f64::NAN; 6], [f64::NAN; 6])
            } else {
                (stats[c].rmse().to_array(), stats[c].mean().to_array())
            };
            ComponentResult {
                component: name.to_string(),
                registered: stats[c].len(),
                failed: failed[c],
                depth_rmse_mm: rmse[2],
                depth_bias_mm: mean[2],
                in_plane_rmse_mm: rmse[0].hypot(rmse[1]),
                rotation_rmse_deg: [rmse[3], rmse[4], rmse[5]],
                points_median: Summary::of(&points[c]).median,
            }
        })
        .collect();
    Ok(FramesCheckReport {
        frames,
        distortion_fit_rms_px: fit.calibration.rms_residual_px,
        registration: if options.tracking {
            "tracking"
        } else {
            "default"
        }
        .to_string(),
        robust: options.robust,
        guided_px: options.guided_px,
        resected_tibia: options.resected_tibia,
        components,
        rows,
        frame_ms: Summary::of(&frame_ms),
    })
}
