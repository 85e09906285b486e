//! Registering both components on one frame: contours detected around the start poses, each
//! component fitted (Sec. II-D), then contours detected again in a narrow band around the
//! first result and the fit repeated from there.
//!
//! Between frames at 7.5 fps the femur can turn by 7° and the leg move by 10 mm, which moves
//! the silhouette by 20–40 px: a band narrow enough to keep neighbouring edges out would miss
//! half the contour around a start that far off, and a partial contour can pull the fit away.
//! So each start is first re-centred in the image plane on the edges of a very wide band
//! ([`align_in_plane`]), the first pass uses a wider band (15 px) around it, and the second, narrow one sees the whole silhouette close to where the
//! first fit put it. A first fit whose narrow refit fails is not reported (its own
//! neighbourhood does not support it), and a first-pass failure is final: a narrow band
//! around a start too far off sees only part of the contour, and its fit can slip (measured:
//! a 54° tibial slip when such a fallback was allowed).

use crate::contours::ContourPoint;
use crate::contours::detect::{
    ContourError, ContourSet, DetectorParams, Prediction, detect_contours,
};
use crate::imaging::{Fluoroscope, FrameRef, GrayFrame};
use crate::model::{Component, TriMesh};
use crate::pose::Pose;
use crate::registration::cost::RayCost;
use crate::registration::distance_map::DistanceMap;
use crate::registration::{Method, Registration, RegistrationError, RegistrationParams, register};
use crate::synthetic::silhouette::{ContourPrecision, Silhouette};

/// Fewest contour points a component needs to be registered.
pub const MIN_POINTS: usize = 30;

/// Half-width of the first pass's band (pixels). The starts are re-centred first
/// ([`align_in_plane`]), so this only has to cover what a 2°/2 mm start error and the motion
/// between frames do to the silhouette's shape; wider, real frames bring bone and wire edges
/// into the first fit (measured on the JTML frames: 30 px → no component registered from the
/// reference pose itself).
pub const WIDE_BAND_PX: f64 = 15.0;

/// A component to register: its model, distance map and start pose.
#[derive(Debug, Clone, Copy)]
pub struct ComponentInput<'a> {
    /// Which component.
    pub component: Component,
    /// The closed implant mesh.
    pub mesh: &'a TriMesh,
    /// Its distance map.
    pub map: &'a DistanceMap,
    /// Where to start (e.g. the previous frame's pose).
    pub start: Pose,
}

/// One component's outcome on the frame.
#[derive(Debug)]
pub struct ComponentOutcome {
    /// Which component.
    pub component: Component,
    /// Contour points used by the final fit.
    pub points: usize,
    /// The registration, or why there is none.
    pub result: Result<Registration, FrameRegistrationError>,
}

/// Why a component was not registered on a frame.
#[derive(Debug, thiserror::Error)]
pub enum FrameRegistrationError {
    /// Too few contour points (with the detector's reason when the set was empty).
    #[error("{points} contour points, need {MIN_POINTS}{}", reason.as_ref().map(|r| format!(": {r}")).unwrap_or_default())]
    TooFewPoints {
        /// Points found.
        points: usize,
        /// The detector's explanation, if it gave one.
        reason: Option<String>,
    },
    /// The registration core refused.
    #[error(transparent)]
    Registration(#[from] RegistrationError),
    /// Contours could not be detected around the first fit (e.g. it moved the predicted
    /// silhouette out of the image).
    #[error("contours around the first fit: {0}")]
    SecondPass(String),
}

/// Registers every component on a distortion-corrected frame in two passes (see the module
/// documentation). A first-pass detection error (a frame that does not fit the calibration,
/// a start pose whose silhouette leaves the image) is an error of the frame; a component
/// without enough points, whose fit is refused, or whose second pass fails is reported in its
/// outcome without a pose, and the others go on. The contour set returned is the one the
/// final fits used.
pub fn register_frame(
    frame: &GrayFrame,
    scope: &Fluoroscope,
    detector: &DetectorParams,
    components: &[ComponentInput],
    registration: &RegistrationParams,
) -> Result<(Vec<ComponentOutcome>, ContourSet), ContourError> {
    let wide = DetectorParams {
        band_px: detector.band_px.max(WIDE_BAND_PX),
        ..*detector
    };
    let predict = |poses: &[Pose]| -> Vec<Prediction> {
        components
            .iter()
            .zip(poses)
            .map(|(c, pose)| Prediction {
                component: c.component,
                mesh: c.mesh,
                camera_from_model: *pose,
            })
            .collect()
    };
    let starts: Vec<Pose> = components.iter().map(|c| c.start).collect();
    // Re-centre the starts on the edges of a very wide band (see `align_in_plane`).
    let search = DetectorParams {
        band_px: detector.band_px.max(ALIGN_BAND_PX),
        ..*detector
    };
    let frame: FrameRef<'_> = frame.into();
    let around = detect_contours(frame, scope, &search, &predict(&starts))?;
    let edges: Vec<ContourPoint> = around
        .femoral
        .iter()
        .chain(&around.tibial)
        .chain(&around.unassigned)
        .copied()
        .collect();
    let starts: Vec<Pose> = components
        .iter()
        .map(|c| align_in_plane(&edges, c.mesh, &c.start, scope))
        .collect();
    let first = detect_contours(frame, scope, &wide, &predict(&starts))?;
    let fit_with =
        |contours: &ContourSet, c: &ComponentInput, start: &Pose, p: &RegistrationParams| {
            let points = contours.of(c.component);
            if points.len() < MIN_POINTS {
                return (
                    points.len(),
                    Err(FrameRegistrationError::TooFewPoints {
                        points: points.len(),
                        reason: contours.empty_reason.clone(),
                    }),
                );
            }
            let mut cost = RayCost::new(c.map, scope, points).with_silhouette_aid(c.mesh);
            (
                points.len(),
                register(&mut cost, start, Method::Proposed, p)
                    .map_err(FrameRegistrationError::from),
            )
        };
    let first_results: Vec<_> = components
        .iter()
        .zip(&starts)
        .map(|(c, start)| fit_with(&first, c, start, registration))
        .collect();
    for (c, (n, r)) in components.iter().zip(&first_results) {
        match r {
            Ok(r) => tracing::debug!(
                component = c.component.name(),
                points = n,
                rmsd_mm = r.rmsd_mm,
                pose = ?r.pose,
                "first pass"
            ),
            Err(e) => {
                tracing::debug!(component = c.component.name(), points = n, error = %e, "first pass")
            }
        }
    }
    // Second pass, only for the components whose first fit succeeded, around those fits.
    let refined: Vec<(usize, Pose)> = first_results
        .iter()
        .enumerate()
        .filter_map(|(k, (_, r))| r.as_ref().ok().map(|r| (k, r.pose)))
        .collect();
    let second_predictions: Vec<Prediction> = refined
        .iter()
        .map(|&(k, pose)| Prediction {
            component: components[k].component,
            mesh: components[k].mesh,
            camera_from_model: pose,
        })
        .collect();
    let second = if second_predictions.is_empty() {
        Ok(first.clone())
    } else {
        detect_contours(frame, scope, detector, &second_predictions)
    };
    let mut outcomes = Vec::with_capacity(components.len());
    for (k, (c, (n1, r1))) in components.iter().zip(first_results).enumerate() {
        let outcome = match (r1, &second, refined.iter().find(|(j, _)| *j == k)) {
            (Err(e), _, _) => ComponentOutcome {
                component: c.component,
                points: n1,
                result: Err(e),
            },
            (Ok(_), Ok(set), Some((_, pose))) => {
                // The narrow pass decides: a first fit whose own neighbourhood does not hold
                // enough contour, or does not refit, is not reported as a pose.
                let (points, result) = fit_with(set, c, pose, registration);
                ComponentOutcome {
                    component: c.component,
                    points,
                    result,
                }
            }
            (Ok(_), Err(e), _) => ComponentOutcome {
                component: c.component,
                points: n1,
                result: Err(FrameRegistrationError::SecondPass(e.to_string())),
            },
            (Ok(_), Ok(_), None) => ComponentOutcome {
                component: c.component,
                points: n1,
                result: Err(FrameRegistrationError::SecondPass(
                    "no refined prediction".into(),
                )),
            },
        };
        outcomes.push(outcome);
    }
    let contours = second.unwrap_or(first);
    Ok((outcomes, contours))
}

/// Half-width of the band searched for the in-plane re-centring of the start poses (pixels).
pub const ALIGN_BAND_PX: f64 = 70.0;

/// Largest image shift the re-centring tries (pixels).
pub const ALIGN_MAX_SHIFT_PX: i32 = 64;

/// Distance (pixels) at which a predicted boundary point counts as unmatched in the
/// re-centring score (truncated chamfer distance).
const ALIGN_CAP_PX: f32 = 6.0;

/// Re-centres a start pose in the image plane on the detected edges.
///
/// A leg that moves 10 mm between frames (a chair rise at 7.5 fps) shifts the silhouette by
/// 40 px, beyond any band that keeps neighbouring edges out: the first pass then sees only a
/// fragment of the contour, the fit slips and the frame is lost. The start's silhouette is
/// therefore shifted over the edges of a very wide band first (truncated chamfer distance,
/// with the normals required to agree, coarse-to-fine over ±[`ALIGN_MAX_SHIFT_PX`]), and the
/// start pose moved parallel to the image plane by the best shift at its depth. Only the
/// image position is changed; the registration then fits all six DOF. Returns the start
/// unchanged when no shift matches better than none.
pub fn align_in_plane(
    edges: &[ContourPoint],
    mesh: &TriMesh,
    start: &Pose,
    scope: &Fluoroscope,
) -> Pose {
    let Ok(sil) = Silhouette::render(mesh, start, scope) else {
        return *start;
    };
    let predicted = sil.contour_points(scope, ContourPrecision::Subpixel);
    if predicted.is_empty() || edges.is_empty() {
        return *start;
    }
    // At most ~300 predicted points: the score only has to rank shifts.
    let stride = predicted.len().div_ceil(300).max(1);
    let predicted: Vec<&ContourPoint> = predicted.iter().step_by(stride).collect();
    // Distance images of the edges, one per quantised normal direction (8 sectors; a point
    // matches edges of its own and the neighbouring sectors), on the grid of the region the
    // shifted silhouette can reach.
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for p in &predicted {
        x0 = x0.min(p.pixel.x);
        x1 = x1.max(p.pixel.x);
        y0 = y0.min(p.pixel.y);
        y1 = y1.max(p.pixel.y);
    }
    let pad = ALIGN_MAX_SHIFT_PX as f64 + 2.0;
    let (gx0, gy0) = ((x0 - pad).floor(), (y0 - pad).floor());
    let gw = ((x1 + pad).ceil() - gx0) as usize + 1;
    let gh = ((y1 + pad).ceil() - gy0) as usize + 1;
    let sector = |n: &nalgebra::Vector2<f64>| -> usize {
        let a = n.y.atan2(n.x);
        ((a / std::f64::consts::FRAC_PI_4).round() as i64).rem_euclid(8) as usize
    };
    let mut grids: Vec<Vec<f32>> = vec![vec![ALIGN_CAP_PX; gw * gh]; 8];
    for e in edges {
        let (i, j) = ((e.pixel.x - gx0).floor(), (e.pixel.y - gy0).floor());
        if i < 0.0 || j < 0.0 || i >= gw as f64 || j >= gh as f64 {
            continue;
        }
        let s = sector(&e.normal_px);
        for ds in [7, 0, 1] {
            grids[(s + ds) % 8][j as usize * gw + i as usize] = 0.0;
        }
    }
    for g in &mut grids {
        chamfer(g, gw, gh);
    }
    let score = |du: i32, dv: i32| -> f32 {
        predicted
            .iter()
            .map(|p| {
                let i = (p.pixel.x - gx0).floor() as i64 + du as i64;
                let j = (p.pixel.y - gy0).floor() as i64 + dv as i64;
                if i < 0 || j < 0 || i >= gw as i64 || j >= gh as i64 {
                    return ALIGN_CAP_PX;
                }
                grids[sector(&p.normal_px)][j as usize * gw + i as usize]
            })
            .sum()
    };
    let mut best = (score(0, 0), 0, 0);
    let zero = best.0;
    for dv in (-ALIGN_MAX_SHIFT_PX..=ALIGN_MAX_SHIFT_PX).step_by(4) {
        for du in (-ALIGN_MAX_SHIFT_PX..=ALIGN_MAX_SHIFT_PX).step_by(4) {
            let s = score(du, dv);
            if s < best.0 {
                best = (s, du, dv);
            }
        }
    }
    let (_, cu, cv) = best;
    for dv in cv - 3..=cv + 3 {
        for du in cu - 3..=cu + 3 {
            let s = score(du, dv);
            if s < best.0 {
                best = (s, du, dv);
            }
        }
    }
    let (s, du, dv) = best;
    if s >= zero || (du == 0 && dv == 0) {
        return *start;
    }
    // Parallel to the image plane at the centroid's depth: a pixel is pitch·|z|/PD there
    // (camera y is up, rows grow down).
    let c = start * mesh.volume_centroid();
    let mm_per_px = scope.pixel_pitch_mm * (-c.z) / scope.principal_distance_mm;
    tracing::debug!(du, dv, score = s, zero_score = zero, "in-plane re-centring");
    let mut moved = *start;
    moved.translation.vector +=
        nalgebra::Vector3::new(du as f64 * mm_per_px, -(dv as f64) * mm_per_px, 0.0);
    moved
}

/// Two-pass chamfer distance transform in place (steps 1 and √2 pixels; cells start at 0 on
/// an edge and at the cap elsewhere).
fn chamfer(g: &mut [f32], w: usize, h: usize) {
    let (a, b) = (1.0f32, std::f32::consts::SQRT_2);
    for j in 0..h {
        for i in 0..w {
            let mut v = g[j * w + i];
            if i > 0 {
                v = v.min(g[j * w + i - 1] + a);
            }
            if j > 0 {
                v = v.min(g[(j - 1) * w + i] + a);
                if i > 0 {
                    v = v.min(g[(j - 1) * w + i - 1] + b);
                }
                if i + 1 < w {
                    v = v.min(g[(j - 1) * w + i + 1] + b);
                }
            }
            g[j * w + i] = v;
        }
    }
    for j in (0..h).rev() {
        for i in (0..w).rev() {
            let mut v = g[j * w + i];
            if i + 1 < w {
                v = v.min(g[j * w + i + 1] + a);
            }
            if j + 1 < h {
                v = v.min(g[(j + 1) * w + i] + a);
                if i + 1 < w {
                    v = v.min(g[(j + 1) * w + i + 1] + b);
                }
                if i > 0 {
                    v = v.min(g[(j + 1) * w + i - 1] + b);
                }
            }
            g[j * w + i] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::cuboid;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn scope() -> Fluoroscope {
        Fluoroscope {
            pixel_pitch_mm: 0.3,
            width_px: 512,
            height_px: 512,
            ..Fluoroscope::paper_simulation()
        }
    }

    #[test]
    fn recentring_recovers_a_large_in_plane_shift_and_keeps_a_good_start() {
        let s = scope();
        let mesh = cuboid(Vector3::new(12.0, 7.0, 5.0));
        let rotation = UnitQuaternion::from_euler_angles(0.3, 0.2, 0.5);
        let truth = Pose::from_parts(Translation3::new(3.0, -2.0, -800.0), rotation);
        let edges = Silhouette::render(&mesh, &truth, &s)
            .expect("renders")
            .contour_points(&s, ContourPrecision::Subpixel);
        // 7 mm and −5 mm at 800 mm are ~30 px and ~21 px on the image.
        let mut start = truth;
        start.translation.vector += Vector3::new(7.0, -5.0, 0.0);
        let aligned = align_in_plane(&edges, &mesh, &start, &s);
        let px = |p: &Pose| {
            s.project_to_pixel(&(p * mesh.volume_centroid()))
                .expect("projects")
        };
        let error_px = (px(&aligned) - px(&truth)).norm();
        assert!(error_px < 1.0, "re-centred start is {error_px:.2} px off");
        let kept = align_in_plane(&edges, &mesh, &truth, &s);
        assert!((px(&kept) - px(&truth)).norm() < 1.0);
        // No edges: the start is returned unchanged.
        assert_eq!(align_in_plane(&[], &mesh, &start, &s), start);
    }
}
