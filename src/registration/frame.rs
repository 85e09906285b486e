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

use nalgebra::{Point2, Point3, Vector2};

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
    // Not guided: a start off by tens of pixels would vouch for faint edges beside it. Not
    // refitted along the edge: the edges only place the starts, to a pixel.
    let search = DetectorParams {
        band_px: detector.band_px.max(ALIGN_BAND_PX),
        guided_px: 0.0,
        along_edge_px: 0.0,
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
    aligned_in_plane(edges, mesh, start, scope, &[0.0], &AlignSearch::SHIFTS)
        .map_or(*start, |(pose, _)| pose)
}

/// How far and how coarsely [`align_in_plane_rotating`] searches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignSearch {
    /// Largest shift tried (pixels, each axis).
    pub max_shift_px: i32,
    /// Step of the coarse shift grid (pixels); the best coarse shift is refined at 1 px.
    pub coarse_step_px: i32,
    /// Distance at which a predicted point counts as unmatched (pixels): at least about the
    /// coarse step, so that the coarse grid still sees the basin.
    pub cap_px: f32,
    /// Largest turn tried either way (degrees) and its step.
    pub max_turn_deg: f64,
    /// Step of the turns (degrees).
    pub turn_step_deg: f64,
}

impl AlignSearch {
    /// [`align_in_plane`]'s search: shifts only, ±[`ALIGN_MAX_SHIFT_PX`].
    pub const SHIFTS: Self = Self {
        max_shift_px: ALIGN_MAX_SHIFT_PX,
        coarse_step_px: 4,
        cap_px: ALIGN_CAP_PX,
        max_turn_deg: 0.0,
        turn_step_deg: 0.0,
    };
}

/// [`align_in_plane`] that also searches turns of the start about the ray from the focus
/// through the model's centroid (±`max_deg` in `step_deg` steps) and keeps the pose whose
/// turned and shifted silhouette matches the edges best. For recovering a track lost over
/// several frames of a chair rise, in which the flexion turns a lateral silhouette by up to 7°
/// per frame in the image plane: a shift alone does not bring such a start into the fit's
/// basin. A turn about that ray turns the silhouette about the centroid's image point, so the
/// silhouette is drawn once and its points turned.
pub fn align_in_plane_rotating(
    edges: &[ContourPoint],
    mesh: &TriMesh,
    start: &Pose,
    scope: &Fluoroscope,
    search: &AlignSearch,
) -> Pose {
    align_in_plane_rotating_scored(edges, mesh, start, scope, search)
        .map_or(*start, |(pose, _)| pose)
}

/// [`align_in_plane_rotating`] with the kept pose's mean truncated chamfer score (pixels, up
/// to the search's `cap_px`; lower is better), or `None` where the start's silhouette cannot
/// be drawn or there are no edges: how well the place it found explains the edges.
pub fn align_in_plane_rotating_scored(
    edges: &[ContourPoint],
    mesh: &TriMesh,
    start: &Pose,
    scope: &Fluoroscope,
    search: &AlignSearch,
) -> Option<(Pose, f32)> {
    let steps = if search.turn_step_deg > 0.0 && search.max_turn_deg.is_finite() {
        (search.max_turn_deg / search.turn_step_deg)
            .floor()
            .clamp(0.0, 90.0) as i64
    } else {
        0
    };
    let angles: Vec<f64> = (-steps..=steps)
        .map(|k| (k as f64 * search.turn_step_deg).to_radians())
        .collect();
    aligned_in_plane(edges, mesh, start, scope, &angles, search)
}

/// The best of the start turned by each of `angles_rad` (image plane, about the centroid's
/// image point) and shifted, with its mean truncated chamfer score (pixels, lower is better),
/// or `None` when the start's silhouette cannot be drawn or there is nothing to match.
fn aligned_in_plane(
    edges: &[ContourPoint],
    mesh: &TriMesh,
    start: &Pose,
    scope: &Fluoroscope,
    angles_rad: &[f64],
    search: &AlignSearch,
) -> Option<(Pose, f32)> {
    let (max_shift, step, cap) = (
        search.max_shift_px.clamp(1, 1024),
        search.coarse_step_px.clamp(1, 64),
        search.cap_px.max(1.0),
    );
    let Ok(sil) = Silhouette::render(mesh, start, scope) else {
        return None;
    };
    let predicted = sil.contour_points(scope, ContourPrecision::Subpixel);
    if predicted.is_empty() || edges.is_empty() {
        return None;
    }
    let centroid = start * mesh.volume_centroid();
    let pivot = scope.project_to_pixel(&centroid)?;
    // At most ~300 predicted points: the score only has to rank shifts.
    let stride = predicted.len().div_ceil(300).max(1);
    let turned: Vec<Vec<(Point2<f64>, Vector2<f64>)>> = angles_rad
        .iter()
        .map(|&a| {
            let r = nalgebra::Rotation2::new(a);
            predicted
                .iter()
                .step_by(stride)
                .map(|p| (pivot + r * (p.pixel - pivot), r * p.normal_px))
                .collect()
        })
        .collect();
    // Distance images of the edges, one per quantised normal direction (8 sectors; a point
    // matches edges of its own and the neighbouring sectors), on the grid of the region the
    // turned and shifted silhouettes can reach.
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (p, _) in turned.iter().flatten() {
        x0 = x0.min(p.x);
        x1 = x1.max(p.x);
        y0 = y0.min(p.y);
        y1 = y1.max(p.y);
    }
    let pad = max_shift as f64 + 2.0;
    let (gx0, gy0) = ((x0 - pad).floor(), (y0 - pad).floor());
    let gw = ((x1 + pad).ceil() - gx0) as usize + 1;
    let gh = ((y1 + pad).ceil() - gy0) as usize + 1;
    if gw.saturating_mul(gh) > 16 << 20 {
        return None;
    }
    let sector = |n: &Vector2<f64>| -> usize {
        let a = n.y.atan2(n.x);
        ((a / std::f64::consts::FRAC_PI_4).round() as i64).rem_euclid(8) as usize
    };
    let mut grid = SectorDistances::new(gw, gh, cap);
    for e in edges {
        let (i, j) = ((e.pixel.x - gx0).floor(), (e.pixel.y - gy0).floor());
        if i < 0.0 || j < 0.0 || i >= gw as f64 || j >= gh as f64 {
            continue;
        }
        grid.mark(i as usize, j as usize, sector(&e.normal_px));
    }
    grid.chamfer();
    // Each turn is searched on its own (half of them on another core: a lost femoral
    // component's 37 turns took ~60 ms on one); the best is then taken in turn order, as one
    // loop would.
    let searched = crate::parallel::map_on_two_threads(&turned, |ai, points| {
        let keyed: Vec<(i64, i64, usize)> = points
            .iter()
            .map(|(p, n)| {
                (
                    (p.x - gx0).floor() as i64,
                    (p.y - gy0).floor() as i64,
                    sector(n),
                )
            })
            .collect();
        let score_of = |points: &[(i64, i64, usize)], du: i32, dv: i32| -> f32 {
            let total: u32 = points
                .iter()
                .map(|&(i0, j0, s)| grid.at(i0 + du as i64, j0 + dv as i64, s))
                .sum();
            grid.to_px(total) / points.len().max(1) as f32
        };
        let score = |du, dv| score_of(&keyed, du, dv);
        let zero_score = (angles_rad[ai] == 0.0).then(|| score(0, 0));
        // The coarse grid only has to find the basins: every few points do (a whole-frame
        // search tries ~6500 shifts per turn), and the best few basins are refined with all.
        let sparse: Vec<(i64, i64, usize)> = keyed
            .iter()
            .step_by(keyed.len().div_ceil(COARSE_POINTS).max(1))
            .copied()
            .collect();
        let mut basins: Vec<(f32, i32, i32)> = Vec::with_capacity(COARSE_BASINS + 1);
        for dv in (-max_shift..=max_shift).step_by(step as usize) {
            for du in (-max_shift..=max_shift).step_by(step as usize) {
                let s = score_of(&sparse, du, dv);
                if basins.len() < COARSE_BASINS || s < basins[basins.len() - 1].0 {
                    let at = basins.partition_point(|b| b.0 <= s);
                    basins.insert(at, (s, du, dv));
                    basins.truncate(COARSE_BASINS);
                }
            }
        }
        let mut local = (score(0, 0), 0, 0);
        let r = step - 1;
        for &(_, cu, cv) in &basins {
            for dv in cv - r..=cv + r {
                for du in cu - r..=cu + r {
                    let s = score(du, dv);
                    if s < local.0 {
                        local = (s, du, dv);
                    }
                }
            }
        }
        (local, zero_score)
    });
    // (mean score, angle index, du, dv)
    let mut best: Option<(f32, usize, i32, i32)> = None;
    let mut zero_score = None;
    for (ai, (local, zero)) in searched.into_iter().enumerate() {
        zero_score = zero_score.or(zero);
        if best.is_none_or(|b| local.0 < b.0) {
            best = Some((local.0, ai, local.1, local.2));
        }
    }
    let (s, ai, du, dv) = best?;
    let angle = angles_rad[ai];
    if zero_score.is_some_and(|z| s >= z) || (du == 0 && dv == 0 && angle == 0.0) {
        return Some((*start, zero_score.unwrap_or(s)));
    }
    // A turn by `angle` in the image (u right, v down) about the centroid's image point is a
    // turn about the ray to the centroid, which points away from the focus (camera z < 0).
    let axis = centroid.coords.normalize();
    let moved = crate::pose::apply_camera_increment(
        start,
        &centroid,
        &(axis * angle),
        &nalgebra::Vector3::zeros(),
    );
    tracing::debug!(
        du,
        dv,
        angle_deg = angle.to_degrees(),
        score = s,
        "in-plane re-centring"
    );
    let shift_px = Vector2::new(du as f64, dv as f64);
    Some((shifted_in_plane(&moved, &centroid, &shift_px, scope), s))
}

/// The edges farther than `reach_px` from the outline of `mesh` at `pose`: what is left for
/// another component's search once this one is placed. The tibial recovery search needs it:
/// after a gap its outline, drawn at the last pose, matches the frame's edges poorly everywhere
/// (mean truncated distance ~8 px of 12 at the truth, ten degrees and 230 px away on the
/// synthetic rise), and the femoral component's edges, a long clean outline, can then match it
/// better than the tray's own (the resected-tibia phantom's frame 15 after twelve lost
/// frames). `edges` unchanged when the outline cannot be drawn.
pub fn edges_off_outline(
    edges: &[ContourPoint],
    mesh: &TriMesh,
    pose: &Pose,
    scope: &Fluoroscope,
    reach_px: f64,
) -> Vec<ContourPoint> {
    let Ok(sil) = Silhouette::render(mesh, pose, scope) else {
        return edges.to_vec();
    };
    let outline = sil.contour_points(scope, ContourPrecision::Pixel);
    let (w, h) = (scope.width_px as i64, scope.height_px as i64);
    // A reach beyond the frame's size covers it all; a reach that is not a number, none.
    let reach_px = if reach_px.is_finite() {
        reach_px.clamp(0.0, w.max(h) as f64)
    } else {
        0.0
    };
    if reach_px <= 0.0 {
        return edges.to_vec();
    }
    let r = reach_px.ceil() as i64;
    let mut near = vec![false; (w * h) as usize];
    for p in &outline {
        let (ci, cj) = (p.pixel.x.floor() as i64, p.pixel.y.floor() as i64);
        for j in (cj - r).max(0)..=(cj + r).min(h - 1) {
            for i in (ci - r).max(0)..=(ci + r).min(w - 1) {
                let (dx, dy) = (i as f64 + 0.5 - p.pixel.x, j as f64 + 0.5 - p.pixel.y);
                if dx * dx + dy * dy <= reach_px * reach_px {
                    near[(j * w + i) as usize] = true;
                }
            }
        }
    }
    edges
        .iter()
        .filter(|e| {
            let (i, j) = (e.pixel.x.floor() as i64, e.pixel.y.floor() as i64);
            !(0..w).contains(&i) || !(0..h).contains(&j) || !near[(j * w + i) as usize]
        })
        .copied()
        .collect()
}

/// `pose` moved parallel to the image plane so that the image of `point_in_camera` (and of
/// everything at its depth) moves by `shift_px` (columns right, rows down): at that depth a
/// pixel is pitch·|z|/PD, and camera y is up.
pub fn shifted_in_plane(
    pose: &Pose,
    point_in_camera: &Point3<f64>,
    shift_px: &Vector2<f64>,
    scope: &Fluoroscope,
) -> Pose {
    let mm_per_px = scope.pixel_pitch_mm * (-point_in_camera.z) / scope.principal_distance_mm;
    let mut moved = *pose;
    moved.translation.vector +=
        nalgebra::Vector3::new(shift_px.x * mm_per_px, -shift_px.y * mm_per_px, 0.0);
    moved
}

/// Truncated chamfer distances to the edges of each of 8 normal directions, on one grid.
///
/// The 8 sectors of a cell lie side by side (and in fixed point, 1/16 px, capped), so the
/// transform's passes update all 8 at once: its row sweeps are a chain of dependent
/// min-and-add steps, and 8 separate grids would walk that chain 8 times. The whole-frame
/// recovery search covers ~1000² cells; 8 separate float grids took ~170 ms there.
struct SectorDistances {
    w: usize,
    h: usize,
    cap: u8,
    cells: Vec<[u8; 8]>,
}

/// Predicted points scored on the coarse shift grid of the re-centring search.
const COARSE_POINTS: usize = 100;

/// Best coarse shifts per turn refined at 1 px.
const COARSE_BASINS: usize = 3;

/// Fixed-point steps of [`SectorDistances`] per pixel.
const SECTOR_SCALE: f32 = 16.0;

impl SectorDistances {
    /// A `w × h` grid with every distance at `cap_px` (at most 14 px: the transform's
    /// diagonal step must not overflow a byte).
    fn new(w: usize, h: usize, cap_px: f32) -> Self {
        let cap = (cap_px.min(14.0) * SECTOR_SCALE).round() as u8;
        Self {
            w,
            h,
            cap,
            cells: vec![[cap; 8]; w * h],
        }
    }

    /// An edge of normal sector `s` at cell (i, j): it matches points of its own and the two
    /// neighbouring sectors.
    fn mark(&mut self, i: usize, j: usize, s: usize) {
        let c = &mut self.cells[j * self.w + i];
        for ds in [7, 0, 1] {
            c[(s + ds) % 8] = 0;
        }
    }

    /// Distance of sector `s` at cell (i, j), fixed point; the cap outside the grid.
    fn at(&self, i: i64, j: i64, s: usize) -> u32 {
        if i < 0 || j < 0 || i >= self.w as i64 || j >= self.h as i64 {
            return u32::from(self.cap);
        }
        u32::from(self.cells[j as usize * self.w + i as usize][s])
    }

    /// A sum of fixed-point distances in pixels.
    fn to_px(&self, total: u32) -> f32 {
        total as f32 / SECTOR_SCALE
    }

    /// Two-pass chamfer distance transform in place (steps 1 and √2 pixels), truncated at the
    /// cap.
    fn chamfer(&mut self) {
        let (a, b) = (
            SECTOR_SCALE as u8,
            (SECTOR_SCALE * std::f32::consts::SQRT_2).round() as u8,
        );
        crate::imaging::chamfer::chamfer(&mut self.cells, self.w, self.h, |v, n, diagonal| {
            let step = if diagonal { b } else { a };
            for (x, y) in v.iter_mut().zip(n) {
                *x = (*x).min(y.saturating_add(step));
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::cuboid;

    #[test]
    fn sector_distances_are_chamfer_distances_to_the_edges_of_neighbouring_normals() {
        let mut g = SectorDistances::new(40, 30, 6.0);
        g.mark(10, 10, 2);
        g.chamfer();
        let px = |i, j, s| g.to_px(g.at(i, j, s));
        assert_eq!(px(10, 10, 2), 0.0);
        assert_eq!(px(10, 10, 1), 0.0, "a neighbouring sector matches");
        assert_eq!(px(10, 10, 4), 6.0, "an opposite normal does not");
        assert_eq!(px(13, 10, 2), 3.0);
        assert!((px(12, 12, 3) - 2.0 * std::f32::consts::SQRT_2).abs() < 0.05);
        assert_eq!(px(10, 25, 2), 6.0, "capped");
        assert_eq!(px(-1, 10, 2), 6.0, "outside the grid");
    }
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

    /// The edges of a placed outline are left out, to its reach; another outline's edges
    /// beyond it stay, in order.
    #[test]
    fn the_edges_of_a_placed_outline_are_left_out_and_the_others_kept() {
        let s = scope();
        let mesh = cuboid(Vector3::new(12.0, 7.0, 5.0));
        let rotation = UnitQuaternion::from_euler_angles(0.3, 0.2, 0.5);
        // ~130 px long each, ~90 px apart.
        let placed = Pose::from_parts(Translation3::new(-25.0, 0.0, -800.0), rotation);
        let other = Pose::from_parts(Translation3::new(25.0, 0.0, -800.0), rotation);
        let edges_of = |p: &Pose| {
            Silhouette::render(&mesh, p, &s)
                .expect("renders")
                .contour_points(&s, ContourPrecision::Subpixel)
        };
        let (mine, theirs) = (edges_of(&placed), edges_of(&other));
        let all: Vec<ContourPoint> = mine.iter().chain(&theirs).copied().collect();
        let left = edges_off_outline(&all, &mesh, &placed, &s, 4.0);
        assert_eq!(left.len(), theirs.len());
        assert!(left.iter().zip(&theirs).all(|(a, b)| a.pixel == b.pixel));
        // Moved by 6 px, the placed outline's own edges lie beyond a 4-px reach in places.
        let moved = shifted_in_plane(
            &placed,
            &(placed * mesh.volume_centroid()),
            &Vector2::new(6.0, 0.0),
            &s,
        );
        let off = edges_off_outline(&mine, &mesh, &moved, &s, 4.0);
        assert!(!off.is_empty() && off.len() < mine.len());
        // An outline that cannot be drawn takes nothing out.
        let behind = Pose::from_parts(Translation3::new(0.0, 0.0, 800.0), rotation);
        assert_eq!(
            edges_off_outline(&all, &mesh, &behind, &s, 4.0).len(),
            all.len()
        );
    }

    #[test]
    fn recovery_search_finds_a_far_and_turned_silhouette_that_shifts_alone_miss() {
        let s = scope();
        let mesh = cuboid(Vector3::new(20.0, 6.0, 5.0));
        let truth = Pose::from_parts(
            Translation3::new(3.0, -2.0, -800.0),
            UnitQuaternion::from_euler_angles(0.1, 0.1, 0.4),
        );
        let edges = Silhouette::render(&mesh, &truth, &s)
            .expect("renders")
            .contour_points(&s, ContourPrecision::Subpixel);
        // 30 mm at 800 mm is ~125 px; turned by 20° about the ray through the centroid.
        let c = truth * mesh.volume_centroid();
        let mut start = crate::pose::apply_camera_increment(
            &truth,
            &c,
            &(c.coords.normalize() * 20f64.to_radians()),
            &Vector3::zeros(),
        );
        start.translation.vector += Vector3::new(-30.0, 12.0, 0.0);
        let search = AlignSearch {
            max_shift_px: 192,
            coarse_step_px: 8,
            cap_px: 12.0,
            max_turn_deg: 30.0,
            turn_step_deg: 5.0,
        };
        let found = align_in_plane_rotating(&edges, &mesh, &start, &s, &search);
        let px = |p: &Pose| {
            s.project_to_pixel(&(p * mesh.volume_centroid()))
                .expect("projects")
        };
        let error_px = (px(&found) - px(&truth)).norm();
        let turn_deg = found.rotation.angle_to(&truth.rotation).to_degrees();
        assert!(
            error_px < 2.0 && turn_deg < 1.0,
            "{error_px:.2} px, {turn_deg:.2}° off"
        );
        // Shifts alone (±64 px, no turn) cannot reach it.
        let shifted = align_in_plane(&edges, &mesh, &start, &s);
        assert!((px(&shifted) - px(&truth)).norm() > 10.0);
    }
}
