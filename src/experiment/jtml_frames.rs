//! Contours and registration on the three real JTML `Kneel_1` frames (`jtml-kneel1`).
//!
//! For every frame: contours detected with the data set's calibration and predictions at the
//! reference poses, scored by the fraction of each label mask's boundary that has an accepted
//! point of the same component within 2 px; then both components registered
//! ([`register_frame`], proposed method) from the reference pose moved by 2 mm along x and y,
//! 10 mm in depth and 2° about each axis, and compared with the reference. The reference is a
//! human-supervised registration whose depth is itself uncertain: the depth difference is
//! reported as it is.

use std::path::{Path, PathBuf};

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::contours::detect::{ContourError, DetectorParams, Prediction, detect_contours};
use crate::experiment::jtml::{FRAMES, JtmlError};
use crate::imaging::jointtrack::read_calibration;
use crate::imaging::{FrameError, GrayFrame};
use crate::model::Component;
use crate::pose::{Pose, PoseError};
use crate::registration::cost::RayCost;
use crate::registration::distance_map::{DistanceMap, DistanceMapError, DistanceMapParams};
use crate::registration::frame::{ComponentInput, register_frame};
use crate::registration::{MirrorAmbiguity, RegistrationParams, mirror_ambiguity};

/// A label boundary pixel counts as found with an accepted point this near (pixels).
pub const FOUND_PX: f64 = 2.0;

/// Why the experiment could not run.
#[derive(Debug, thiserror::Error)]
pub enum JtmlFramesError {
    /// Data files (calibration, poses, models, masks).
    #[error(transparent)]
    Data(#[from] JtmlError),
    /// A frame could not be read.
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// Contour detection failed on a frame.
    #[error("frame {frame}: {source}")]
    Contours {
        /// Frame name.
        frame: String,
        /// What failed.
        source: ContourError,
    },
    /// A distance map could not be built.
    #[error(transparent)]
    Map(#[from] DistanceMapError),
}

/// One component on one frame.
#[derive(Debug, Clone, Serialize)]
pub struct JtmlComponentResult {
    /// Frame name.
    pub frame: String,
    /// `femoral` / `tibial`.
    pub component: String,
    /// Accepted contour points with predictions at the reference pose.
    pub points: usize,
    /// Label-mask boundary pixels.
    pub label_boundary_px: usize,
    /// Fraction of them with an accepted point of this component within [`FOUND_PX`].
    pub boundary_found_fraction: f64,
    /// Registered minus reference pose `[x, y, z mm, rot x, y, z deg]` (camera axes), or
    /// `None` when not registered.
    pub difference: Option<[f64; 6]>,
    /// In-plane distance (mm).
    pub in_plane_mm: Option<f64>,
    /// Largest rotation difference about a camera axis (deg).
    pub max_rotation_deg: Option<f64>,
    /// Final RMSD (mm).
    pub rmsd_mm: Option<f64>,
    /// RMSD (mm) of the reference-pose contours at the reference pose: what the contours
    /// themselves leave unexplained (spurious edges, rim bias), with no optimiser involved.
    pub rmsd_at_reference_mm: f64,
    /// Contour points the final fit used.
    pub fit_points: usize,
    /// A near-mirror pose that fits those contours about as well, if there is one
    /// ([`mirror_ambiguity`]).
    pub mirror: Option<MirrorAmbiguity>,
    /// Why there is no pose.
    pub failure: Option<String>,
}

/// What `experiment jtml-frames` prints.
#[derive(Debug, Clone, Serialize)]
pub struct JtmlFramesReport {
    /// Data directory.
    pub data_dir: PathBuf,
    /// Detector settings used.
    pub params: DetectorParams,
    /// Per frame and component, frame-major, femoral first.
    pub results: Vec<JtmlComponentResult>,
}

/// The start of a registration: `reference` moved by 2 mm along camera x and y, 10 mm along
/// z (away from the focus), and turned by 2° about each camera axis.
pub fn offset_start(reference: &Pose) -> Pose {
    let d = 2f64.to_radians();
    let mut start = *reference;
    start.translation.vector += Vector3::new(2.0, 2.0, -10.0);
    start.rotation = UnitQuaternion::from_scaled_axis(Vector3::new(d, d, -d)) * start.rotation;
    start
}

/// Runs the experiment on a `jtml-kneel1` directory.
pub fn jtml_frames(
    data_dir: &Path,
    params: &DetectorParams,
    registration: &RegistrationParams,
    mut on_frame: impl FnMut(),
) -> Result<JtmlFramesReport, JtmlFramesError> {
    let data = crate::experiment::jtml::load(data_dir)?;
    let first_frame = data_dir.join(format!("{}.tif", FRAMES[0]));
    let first = GrayFrame::load(&first_frame)?;
    let scope = read_calibration(
        &data_dir.join("calibration.txt"),
        (first.width, first.height),
    )
    .map_err(JtmlError::from)?;
    let map_params = DistanceMapParams::default();
    let maps = [
        DistanceMap::build(&data.meshes[0], &map_params)?,
        DistanceMap::build(&data.meshes[1], &map_params)?,
    ];
    let components = [Component::Femoral, Component::Tibial];
    let mut results = Vec::new();
    for (f, name) in FRAMES.iter().enumerate() {
        let frame = GrayFrame::load(&data_dir.join(format!("{name}.tif")))?;
        let reference = [data.poses[0][f], data.poses[1][f]];
        let predictions: Vec<Prediction> = components
            .iter()
            .zip(&data.meshes)
            .zip(&reference)
            .map(|((c, mesh), pose)| Prediction {
                component: *c,
                mesh,
                camera_from_model: *pose,
            })
            .collect();
        let contours = detect_contours(&frame, &scope, params, &predictions).map_err(|source| {
            JtmlFramesError::Contours {
                frame: name.to_string(),
                source,
            }
        })?;
        let inputs: Vec<ComponentInput> = components
            .iter()
            .enumerate()
            .map(|(c, component)| ComponentInput {
                component: *component,
                mesh: &data.meshes[c],
                map: &maps[c],
                start: offset_start(&reference[c]),
            })
            .collect();
        let (outcomes, fitted) = register_frame(&frame, &scope, params, &inputs, registration)
            .map_err(|source| JtmlFramesError::Contours {
                frame: name.to_string(),
                source,
            })?;
        for (c, component) in components.iter().enumerate() {
            let label = crate::experiment::jtml::read_label_boundary(
                &data_dir
                    .join("labels")
                    .join(format!("{name}_{}.tif", component.name())),
                frame.width,
                frame.height,
            )?;
            let points = contours.of(*component);
            let found = label
                .iter()
                .filter(|b| {
                    points
                        .iter()
                        .any(|p| (p.pixel - **b).norm_squared() <= FOUND_PX * FOUND_PX)
                })
                .count();
            let outcome = &outcomes[c];
            let mut row = JtmlComponentResult {
                frame: name.to_string(),
                component: component.name().to_string(),
                points: points.len(),
                label_boundary_px: label.len(),
                boundary_found_fraction: found as f64 / label.len().max(1) as f64,
                difference: None,
                in_plane_mm: None,
                max_rotation_deg: None,
                rmsd_mm: None,
                rmsd_at_reference_mm: if points.is_empty() {
                    f64::NAN
                } else {
                    RayCost::new(&maps[c], &scope, points).rmsd_mm(&reference[c])
                },
                fit_points: outcome.points,
                mirror: None,
                failure: None,
            };
            match &outcome.result {
                Ok(r) => {
                    let e = PoseError::between(&r.pose, &reference[c]);
                    let d = e.as_mm_deg();
                    row.difference = Some(d);
                    row.in_plane_mm = Some(e.in_plane_mm());
                    row.max_rotation_deg = Some(d[3].abs().max(d[4].abs()).max(d[5].abs()));
                    row.rmsd_mm = Some(r.rmsd_mm);
                    let mut cost = RayCost::new(&maps[c], &scope, fitted.of(*component))
                        .with_silhouette_aid(&data.meshes[c]);
                    row.mirror = mirror_ambiguity(&mut cost, r, registration);
                }
                Err(e) => row.failure = Some(e.to_string()),
            }
            results.push(row);
        }
        on_frame();
    }
    Ok(JtmlFramesReport {
        data_dir: data_dir.to_path_buf(),
        params: *params,
        results,
    })
}
