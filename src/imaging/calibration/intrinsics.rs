//! Intrinsic calibration from one frame of a two-plane calibration cage
//! (`notes/algorithms.md` §3 "Intrinsics"; the paper's Sec. II-B calibrates principal point
//! and distance with a 3-D board).
//!
//! 1. **Beads** are detected in the raw frame and their centroids corrected with the
//!    distortion calibration (points, not a resampled frame: no interpolation blur).
//! 2. **Plates** are told apart by image size: the plate whose beads are larger in the
//!    geometry file (the source-side plate of the synthetic cage, 3 mm against 2 mm, and
//!    further magnified) gives the larger blobs; the split is the largest gap in diameter.
//! 3. **Lattice indices** per plate by the lattice walk of the distortion calibration, both
//!    plates walked with the same image axes.
//! 4. **Index hypotheses**: a shared orientation (the 8 symmetries of the square lattice) and an
//!    offset per plate. A periodic cage is ambiguous: shifting one plate's indices by whole
//!    pitches is explained *exactly* by a camera whose focus has moved sideways by
//!    `m₀m₁s/(m₁ − m₀)` (≈ 26 mm for the 5 mm left over by a one-pitch shift of both plates of
//!    the synthetic cage, ≈ 100 mm per pitch of one plate), so the reprojection error cannot
//!    tell these hypotheses apart. Each hypothesis is fitted by DLT; mirrored ones (an improper
//!    rotation) and clearly worse ones (reprojection error) are dropped, and of the rest the
//!    one whose principal point lies nearest the image centre is taken — real principal
//!    points sit a few mm from it, far less than the spacing of the hypotheses.
//! 5. **DLT** (Hartley-normalised, ≥ 6 non-coplanar points), **RQ** → `K`, then
//!    **Levenberg–Marquardt** on the reprojection error over principal distance, principal
//!    point and cage pose (square pixels, zero skew), with one round of outlier rejection.
//!
//! The result is a [`Fluoroscope`] in the JointTrack convention (principal distance in mm,
//! principal point offsets in mm from the image centre, x right, y up).

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Matrix3x4, Matrix4, Point2, Point3, Rotation3, SMatrix,
    Translation3, UnitQuaternion, Vector2, Vector3,
};
use serde::{Deserialize, Serialize};

use super::CalibrationError;
use super::beads::{BeadDetectorParams, detect_beads};
use super::distortion_fit::{perpendicular_up, walk_lattice};
use crate::imaging::correction::Undistorter;
use crate::imaging::{Fluoroscope, GrayFrame};
use crate::synthetic::phantoms::PhantomTruth;

/// One bead of the cage geometry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CageBead {
    /// Plate: 0 = detector side, 1 = source side.
    pub plate: u8,
    /// Lattice index along the cage's x axis.
    pub i: i32,
    /// Lattice index along the cage's y axis.
    pub j: i32,
    /// Bead diameter (mm).
    pub diameter_mm: f64,
    /// Centre in the cage frame (mm).
    pub position_in_phantom_mm: [f64; 3],
}

/// The known geometry of a two-plane cage: every bead's plate, lattice index and position.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CageGeometry {
    /// The beads.
    pub beads: Vec<CageBead>,
}

impl CageGeometry {
    /// The geometry of a synthetic phantom's truth.
    pub fn from_truth(truth: &PhantomTruth) -> Self {
        Self {
            beads: truth
                .beads
                .iter()
                .map(|b| CageBead {
                    plate: b.plate,
                    i: b.i,
                    j: b.j,
                    diameter_mm: b.diameter_mm,
                    position_in_phantom_mm: b.position_in_phantom_mm,
                })
                .collect(),
        }
    }

    /// Reads a geometry file: JSON with a `beads` array whose items carry `plate`, `i`, `j`,
    /// `diameter_mm` and `position_in_phantom_mm` (the `calibration_cage.json` the synthetic
    /// world writes; other fields are ignored).
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = crate::files::read_text_bounded(path, crate::files::MAX_TEXT_BYTES).map_err(
            |source| CalibrationError::Io {
                path: path.to_path_buf(),
                source,
            },
        )?;
        let g: Self = serde_json::from_str(&text).map_err(|e| CalibrationError::File {
            path: path.to_path_buf(),
            why: format!("not a cage geometry (JSON with a beads array): {e}"),
        })?;
        g.validate().map_err(|why| CalibrationError::File {
            path: path.to_path_buf(),
            why,
        })?;
        Ok(g)
    }

    /// Checks that the geometry can calibrate: two plates, distinct bead sizes, finite
    /// positions, unique indices.
    pub fn validate(&self) -> Result<(), String> {
        let mut seen = HashMap::new();
        for b in &self.beads {
            if b.plate > 1 {
                return Err(format!(
                    "bead ({}, {}) is on plate {}, but a cage has plates 0 and 1",
                    b.i, b.j, b.plate
                ));
            }
            if !(b.position_in_phantom_mm.iter().all(|v| v.is_finite())
                && b.diameter_mm.is_finite()
                && b.diameter_mm > 0.0)
            {
                return Err(format!(
                    "bead ({}, {}) of plate {} has a non-finite position or diameter",
                    b.i, b.j, b.plate
                ));
            }
            if seen.insert((b.plate, b.i, b.j), ()).is_some() {
                return Err(format!(
                    "bead ({}, {}) of plate {} is listed twice",
                    b.i, b.j, b.plate
                ));
            }
        }
        let counts = [0u8, 1].map(|p| self.beads.iter().filter(|b| b.plate == p).count());
        if counts.iter().any(|&c| c < 4) {
            return Err(format!(
                "a cage needs at least 4 beads on each plate, found {} and {}",
                counts[0], counts[1]
            ));
        }
        let [d0, d1] = self.plate_diameters_mm();
        if (d0 - d1).abs() < 0.2 * d0.max(d1) {
            return Err(format!(
                "the plates' beads ({d0:.2} and {d1:.2} mm) differ by less than 20 %: their images \
                 cannot be told apart by size"
            ));
        }
        Ok(())
    }

    fn plate_diameters_mm(&self) -> [f64; 2] {
        [0u8, 1].map(|p| {
            let (s, n) = self
                .beads
                .iter()
                .filter(|b| b.plate == p)
                .fold((0.0, 0), |(s, n), b| (s + b.diameter_mm, n + 1));
            s / n.max(1) as f64
        })
    }
}

/// Settings of the intrinsic calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntrinsicsParams {
    /// Detector pixel pitch (mm); not observable from one frame (only PD / pitch is).
    pub pixel_pitch_mm: f64,
    /// Bead detector settings.
    pub beads: BeadDetectorParams,
    /// Neighbour search radius as a fraction of the lattice step.
    pub walk_tolerance: f64,
    /// Largest acceptable RMS reprojection error after refinement (pixels).
    pub max_reprojection_rms_px: f64,
}

impl Default for IntrinsicsParams {
    fn default() -> Self {
        Self {
            pixel_pitch_mm: 0.3,
            beads: BeadDetectorParams::default(),
            walk_tolerance: 0.3,
            max_reprojection_rms_px: 1.0,
        }
    }
}

/// A cage bead matched to the geometry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CageMatch {
    /// Plate of the geometry.
    pub plate: u8,
    /// Lattice index in the geometry.
    pub index: [i32; 2],
    /// Centroid in the raw frame (pixels).
    pub distorted_px: Point2<f64>,
    /// Distortion-corrected centroid (pixels).
    pub corrected_px: Point2<f64>,
    /// Reprojection residual of the refined camera (pixels; `None` if rejected as outlier).
    pub residual_px: Option<f64>,
}

/// The result of an intrinsic calibration.
#[derive(Debug, Clone, Serialize)]
pub struct IntrinsicCalibration {
    /// The calibrated geometry (JointTrack convention).
    pub fluoroscope: Fluoroscope,
    /// The DLT estimate before refinement (square-pixel average of its focal lengths).
    pub dlt_fluoroscope: Fluoroscope,
    /// Cage pose in the JointTrack camera frame.
    #[serde(skip)]
    pub camera_from_cage: Isometry3<f64>,
    /// RMS reprojection error of the refined camera (pixels).
    pub reprojection_rms_px: f64,
    /// Largest reprojection error (pixels).
    pub reprojection_max_px: f64,
    /// Beads used per plate.
    pub beads_used: [usize; 2],
    /// Beads detected in the frame.
    pub beads_detected: usize,
    /// Index hypotheses fitted, and how many survived the mirror/fit checks.
    pub hypotheses: [usize; 2],
    /// Every matched bead.
    pub matches: Vec<CageMatch>,
}

/// The 8 symmetries of the square lattice as integer matrices.
const D4: [[i32; 4]; 8] = [
    [1, 0, 0, 1],
    [0, -1, 1, 0],
    [-1, 0, 0, -1],
    [0, 1, -1, 0],
    [1, 0, 0, -1],
    [-1, 0, 0, 1],
    [0, 1, 1, 0],
    [0, -1, -1, 0],
];

fn apply_d4(g: &[i32; 4], ij: [i32; 2]) -> [i32; 2] {
    [g[0] * ij[0] + g[1] * ij[1], g[2] * ij[0] + g[3] * ij[1]]
}

/// A pinhole camera in the computer-vision convention (x right, y down, z forward):
/// `u = fx·X/Z + s·Y/Z + cx`, `v = fy·Y/Z + cy`.
#[derive(Debug, Clone, Copy)]
struct CvCamera {
    fx: f64,
    fy: f64,
    skew: f64,
    cx: f64,
    cy: f64,
    rotation: Rotation3<f64>,
    translation: Vector3<f64>,
}

/// Hartley-normalised DLT; `None` if degenerate.
fn dlt(points: &[Point3<f64>], pixels: &[Point2<f64>]) -> Option<Matrix3x4<f64>> {
    let n = points.len();
    if n < 6 {
        return None;
    }
    let c2 = pixels.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / n as f64;
    let d2 = pixels.iter().map(|p| (p.coords - c2).norm()).sum::<f64>() / n as f64;
    let c3 = points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n as f64;
    let d3 = points.iter().map(|p| (p.coords - c3).norm()).sum::<f64>() / n as f64;
    if !(d2 > 0.0 && d3 > 0.0) {
        return None;
    }
    let s2 = std::f64::consts::SQRT_2 / d2;
    let s3 = 3f64.sqrt() / d3;
    let mut ata = SMatrix::<f64, 12, 12>::zeros();
    for (x, u) in points.iter().zip(pixels) {
        let xn = (x.coords - c3) * s3;
        let un = (u.coords - c2) * s2;
        let xh = [xn.x, xn.y, xn.z, 1.0];
        let mut r1 = [0.0; 12];
        let mut r2 = [0.0; 12];
        for k in 0..4 {
            r1[k] = xh[k];
            r1[8 + k] = -un.x * xh[k];
            r2[4 + k] = xh[k];
            r2[8 + k] = -un.y * xh[k];
        }
        for a in 0..12 {
            for b in a..12 {
                ata[(a, b)] += r1[a] * r1[b] + r2[a] * r2[b];
            }
        }
    }
    for a in 0..12 {
        for b in 0..a {
            ata[(a, b)] = ata[(b, a)];
        }
    }
    let eig = ata.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let v = eig.eigenvectors.column(k);
    let pn = Matrix3x4::from_row_slice(v.as_slice());
    let t = Matrix3::new(s2, 0.0, -s2 * c2.x, 0.0, s2, -s2 * c2.y, 0.0, 0.0, 1.0);
    let u = Matrix4::new(
        s3,
        0.0,
        0.0,
        -s3 * c3.x,
        0.0,
        s3,
        0.0,
        -s3 * c3.y,
        0.0,
        0.0,
        s3,
        -s3 * c3.z,
        0.0,
        0.0,
        0.0,
        1.0,
    );
    let p = t.try_inverse()? * pn * u;
    p.iter().all(|v| v.is_finite()).then_some(p)
}

/// RQ decomposition `P = λ K [R | t]` with positive depth; `None` for a mirrored (improper)
/// or degenerate camera.
fn decompose(p: &Matrix3x4<f64>, points: &[Point3<f64>]) -> Option<CvCamera> {
    let mut p = *p;
    let in_front = points
        .iter()
        .filter(|x| (p.row(2) * x.to_homogeneous())[0] > 0.0)
        .count();
    if 2 * in_front < points.len() {
        p = -p;
    }
    let m: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
    if m.determinant() <= 0.0 {
        return None;
    }
    // RQ via QR of the row-reversed transpose.
    let flip = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
    let qr = (flip * m).transpose().qr();
    let (q_t, r_t) = (qr.q(), qr.r());
    let mut upper = flip * r_t.transpose() * flip;
    let mut rot = flip * q_t.transpose();
    for k in 0..3 {
        if upper[(k, k)] < 0.0 {
            for r in 0..3 {
                upper[(r, k)] = -upper[(r, k)];
            }
            for c in 0..3 {
                rot[(k, c)] = -rot[(k, c)];
            }
        }
    }
    if rot.determinant() <= 0.0 || upper[(2, 2)] <= 0.0 {
        return None;
    }
    let t = upper.try_inverse()? * p.column(3);
    let k = upper / upper[(2, 2)];
    Some(CvCamera {
        fx: k[(0, 0)],
        fy: k[(1, 1)],
        skew: k[(0, 1)],
        cx: k[(0, 2)],
        cy: k[(1, 2)],
        rotation: Rotation3::from_matrix_eps(&rot, 1e-12, 100, Rotation3::identity()),
        translation: t,
    })
}

fn project(cam: &CvCamera, x: &Point3<f64>) -> Option<Point2<f64>> {
    let c = cam.rotation * x.coords + cam.translation;
    if c.z <= 1e-9 {
        return None;
    }
    Some(Point2::new(
        cam.fx * c.x / c.z + cam.skew * c.y / c.z + cam.cx,
        cam.fy * c.y / c.z + cam.cy,
    ))
}

fn residuals(cam: &CvCamera, points: &[Point3<f64>], pixels: &[Point2<f64>]) -> Option<Vec<f64>> {
    points
        .iter()
        .zip(pixels)
        .map(|(x, u)| project(cam, x).map(|p| (p - u).norm()))
        .collect()
}

fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// Refined camera parameters: `[f, cx, cy, rx, ry, rz, tx, ty, tz]` (square pixels, no skew).
fn camera_of(q: &DVector<f64>) -> CvCamera {
    CvCamera {
        fx: q[0],
        fy: q[0],
        skew: 0.0,
        cx: q[1],
        cy: q[2],
        rotation: Rotation3::new(Vector3::new(q[3], q[4], q[5])),
        translation: Vector3::new(q[6], q[7], q[8]),
    }
}

fn stacked_residuals(
    q: &DVector<f64>,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
) -> Option<DVector<f64>> {
    let cam = camera_of(q);
    let mut r = DVector::zeros(2 * points.len());
    for (k, (x, u)) in points.iter().zip(pixels).enumerate() {
        let p = project(&cam, x)?;
        r[2 * k] = p.x - u.x;
        r[2 * k + 1] = p.y - u.y;
    }
    Some(r)
}

/// Levenberg–Marquardt on the reprojection error (numerical Jacobian).
fn refine(start: &CvCamera, points: &[Point3<f64>], pixels: &[Point2<f64>]) -> Option<CvCamera> {
    let rv = start.rotation.scaled_axis();
    let mut q = DVector::from_vec(vec![
        0.5 * (start.fx + start.fy),
        start.cx,
        start.cy,
        rv.x,
        rv.y,
        rv.z,
        start.translation.x,
        start.translation.y,
        start.translation.z,
    ]);
    let mut r = stacked_residuals(&q, points, pixels)?;
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    for _ in 0..100 {
        let mut jac = DMatrix::zeros(r.len(), 9);
        for c in 0..9 {
            let h = match c {
                0 => 1e-3 * q[0].abs().max(1.0),
                1 | 2 => 1e-3,
                3..=5 => 1e-7,
                _ => 1e-4 * q[c].abs().max(1.0),
            };
            let mut qp = q.clone();
            qp[c] += h;
            let rp = stacked_residuals(&qp, points, pixels)?;
            jac.set_column(c, &((rp - &r) / h));
        }
        let jtj = jac.transpose() * &jac;
        let jtr = jac.transpose() * &r;
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for d in 0..9 {
                a[(d, d)] += lambda * jtj[(d, d)].max(1e-12);
            }
            let Some(step) = a.lu().solve(&(-&jtr)) else {
                lambda *= 10.0;
                continue;
            };
            let qn = &q + &step;
            if let Some(rn) = stacked_residuals(&qn, points, pixels) {
                let cn = rn.norm_squared();
                if cn < cost {
                    let rel = (cost - cn) / cost.max(1e-300);
                    q = qn;
                    r = rn;
                    cost = cn;
                    lambda = (lambda * 0.3).max(1e-12);
                    improved = true;
                    if rel < 1e-12 {
                        return Some(camera_of(&q));
                    }
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Some(camera_of(&q))
}

/// Image centre (pixels) of a frame size.
fn centre_of(w: u32, h: u32) -> Point2<f64> {
    Point2::new(0.5 * w as f64, 0.5 * h as f64)
}

/// The fluoroscope of a CV camera in the JointTrack convention.
fn fluoroscope_of(cam: &CvCamera, pitch_mm: f64, w: u32, h: u32) -> Fluoroscope {
    let f = 0.5 * (cam.fx + cam.fy);
    Fluoroscope {
        principal_distance_mm: f * pitch_mm,
        principal_offset_x_mm: (cam.cx - 0.5 * w as f64) * pitch_mm,
        principal_offset_y_mm: (0.5 * h as f64 - cam.cy) * pitch_mm,
        pixel_pitch_mm: pitch_mm,
        width_px: w,
        height_px: h,
    }
}

/// Calibrates principal distance and principal point from a cage frame (raw, distorted);
/// `undistorter` corrects the bead centroids (its identity for an undistorted frame).
pub fn calibrate_intrinsics(
    frame: &GrayFrame,
    name: &str,
    geometry: &CageGeometry,
    undistorter: &Undistorter,
    params: &IntrinsicsParams,
) -> Result<IntrinsicCalibration, CalibrationError> {
    let fit_err = |why: String| CalibrationError::Fit {
        frame: name.to_string(),
        why,
    };
    let corr_err = |why: String| CalibrationError::Correspondence {
        frame: name.to_string(),
        why,
    };
    if !(params.pixel_pitch_mm.is_finite() && params.pixel_pitch_mm > 1e-3) {
        return Err(fit_err(format!(
            "pixel pitch {} mm is not valid",
            params.pixel_pitch_mm
        )));
    }
    geometry
        .validate()
        .map_err(|why| corr_err(format!("cage geometry: {why}")))?;
    let (w, h) = (frame.width, frame.height);
    if undistorter.size() != (w, h) {
        let (cw, ch) = undistorter.size();
        return Err(CalibrationError::InvalidFrame {
            frame: name.into(),
            why: format!(
                "frame is {w}×{h} pixels, but the distortion calibration is for {cw}×{ch}"
            ),
        });
    }
    let det = detect_beads(frame, name, &params.beads)?;
    let too_few = |found: usize, what: &str| CalibrationError::TooFewBeads {
        frame: name.into(),
        found,
        need: 8,
        what: what.into(),
    };
    if det.beads.len() < 8 {
        return Err(too_few(det.beads.len(), "beads"));
    }
    // Split by size at the largest ratio between consecutive diameters.
    let mut order: Vec<usize> = (0..det.beads.len()).collect();
    order.sort_by(|&a, &b| {
        det.beads[a]
            .diameter_px
            .total_cmp(&det.beads[b].diameter_px)
    });
    let (split, ratio) = (1..order.len())
        .map(|k| {
            (
                k,
                det.beads[order[k]].diameter_px / det.beads[order[k - 1]].diameter_px,
            )
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, 1.0));
    if ratio < 1.15 {
        return Err(corr_err(format!(
            "the beads do not fall into two sizes (largest step between diameters ×{ratio:.2}): \
             not a two-plane cage frame, or the plates' beads image alike"
        )));
    }
    let [d0, d1] = geometry.plate_diameters_mm();
    let (small, large) = (order[..split].to_vec(), order[split..].to_vec());
    // plate_members[p] = detections of geometry plate p.
    let plate_members = if d1 > d0 {
        [small, large]
    } else {
        [large, small]
    };
    for (p, m) in plate_members.iter().enumerate() {
        if m.len() < 4 {
            return Err(CalibrationError::TooFewBeads {
                frame: name.into(),
                found: m.len(),
                need: 4,
                what: format!("beads of plate {p}"),
            });
        }
    }
    let centre = centre_of(w, h);
    let corrected: Vec<Point2<f64>> = det
        .beads
        .iter()
        .map(|b| undistorter.correct_point(&b.centre_px))
        .collect();

    // Walk each plate with shared image axes.
    let mut walked: [Vec<(usize, [i32; 2])>; 2] = [Vec::new(), Vec::new()];
    let mut axes: Option<(Vector2<f64>, Vector2<f64>, f64)> = None;
    for p in 0..2 {
        let members = &plate_members[p];
        let pts: Vec<Point2<f64>> = members.iter().map(|&k| corrected[k]).collect();
        let origin = (0..pts.len())
            .min_by(|&a, &b| {
                (pts[a] - centre)
                    .norm()
                    .total_cmp(&(pts[b] - centre).norm())
            })
            .ok_or_else(|| too_few(0, "beads"))?;
        let nn = (0..pts.len())
            .filter(|&k| k != origin)
            .min_by(|&a, &b| {
                (pts[a] - pts[origin])
                    .norm()
                    .total_cmp(&(pts[b] - pts[origin]).norm())
            })
            .ok_or_else(|| too_few(1, "beads"))?;
        let nn_dist = (pts[nn] - pts[origin]).norm();
        let (a, b) = match axes {
            None => {
                let a = pts[nn] - pts[origin];
                axes = Some((a, perpendicular_up(a), nn_dist));
                (a, perpendicular_up(a))
            }
            Some((a0, b0, d0)) => (a0 * (nn_dist / d0), b0 * (nn_dist / d0)),
        };
        let idx = walk_lattice(&pts, origin, a, b, params.walk_tolerance);
        walked[p] = members
            .iter()
            .zip(&idx)
            .filter_map(|(&k, ix)| ix.map(|ix| (k, ix)))
            .collect();
        if walked[p].len() < 4 {
            return Err(CalibrationError::TooFewBeads {
                frame: name.into(),
                found: walked[p].len(),
                need: 4,
                what: format!("beads of plate {p} on a lattice"),
            });
        }
    }

    // Geometry lookup per plate.
    let lookup: [HashMap<[i32; 2], Point3<f64>>; 2] = [0u8, 1].map(|p| {
        geometry
            .beads
            .iter()
            .filter(|b| b.plate == p)
            .map(|b| ([b.i, b.j], Point3::from(b.position_in_phantom_mm)))
            .collect()
    });
    let bbox = |ids: &mut dyn Iterator<Item = [i32; 2]>| {
        ids.fold([i32::MAX, i32::MAX, i32::MIN, i32::MIN], |b, [i, j]| {
            [b[0].min(i), b[1].min(j), b[2].max(i), b[3].max(j)]
        })
    };
    let geo_box = [0, 1].map(|p| bbox(&mut lookup[p].keys().copied()));

    struct Hypothesis {
        points: Vec<Point3<f64>>,
        pixels: Vec<Point2<f64>>,
        members: Vec<(usize, u8, [i32; 2])>,
        camera: CvCamera,
        rms_px: f64,
    }
    let mut fitted = 0usize;
    let mut candidates: Vec<Hypothesis> = Vec::new();
    for g in &D4 {
        // Offsets per plate that keep ≥ 95 % of the walked beads on the geometry.
        let mut per_plate: [Vec<([i32; 2], usize)>; 2] = [Vec::new(), Vec::new()];
        for p in 0..2 {
            let t: Vec<[i32; 2]> = walked[p].iter().map(|(_, ix)| apply_d4(g, *ix)).collect();
            let tb = bbox(&mut t.iter().copied());
            let gb = geo_box[p];
            for di in gb[0] - tb[2]..=gb[2] - tb[0] {
                for dj in gb[1] - tb[3]..=gb[3] - tb[1] {
                    let hits = t
                        .iter()
                        .filter(|ix| lookup[p].contains_key(&[ix[0] + di, ix[1] + dj]))
                        .count();
                    if hits * 100 >= 95 * t.len() {
                        per_plate[p].push(([di, dj], hits));
                    }
                }
            }
        }
        for (o0, _) in &per_plate[0] {
            for (o1, _) in &per_plate[1] {
                let mut points = Vec::new();
                let mut pixels = Vec::new();
                let mut members = Vec::new();
                for (p, off) in [(0usize, o0), (1, o1)] {
                    for (k, ix) in &walked[p] {
                        let t = apply_d4(g, *ix);
                        let gi = [t[0] + off[0], t[1] + off[1]];
                        if let Some(x) = lookup[p].get(&gi) {
                            points.push(*x);
                            pixels.push(corrected[*k]);
                            members.push((*k, p as u8, gi));
                        }
                    }
                }
                fitted += 1;
                let Some(pm) = dlt(&points, &pixels) else {
                    continue;
                };
                let Some(camera) = decompose(&pm, &points) else {
                    continue;
                };
                let Some(res) = residuals(&camera, &points, &pixels) else {
                    continue;
                };
                candidates.push(Hypothesis {
                    rms_px: rms(&res),
                    points,
                    pixels,
                    members,
                    camera,
                });
            }
        }
    }
    let best_rms = candidates
        .iter()
        .map(|c| c.rms_px)
        .fold(f64::INFINITY, f64::min);
    if !best_rms.is_finite() {
        return Err(corr_err(format!(
            "the detected beads do not match the cage geometry: none of {fitted} index hypotheses \
             gives a camera"
        )));
    }
    let limit = 3.0 * best_rms + 0.5;
    let survivors = candidates.iter().filter(|c| c.rms_px <= limit).count();
    let chosen = candidates
        .into_iter()
        .filter(|c| c.rms_px <= limit)
        .min_by(|a, b| {
            let da = (Point2::new(a.camera.cx, a.camera.cy) - centre).norm();
            let db = (Point2::new(b.camera.cx, b.camera.cy) - centre).norm();
            da.total_cmp(&db)
        })
        .ok_or_else(|| corr_err("no index hypothesis survives".into()))?;
    let dlt_fluoroscope = fluoroscope_of(&chosen.camera, params.pixel_pitch_mm, w, h);

    // Refine; drop outliers once and refine again.
    let mut keep: Vec<usize> = (0..chosen.points.len()).collect();
    let mut camera = chosen.camera;
    for round in 0..2 {
        let pts: Vec<_> = keep.iter().map(|&k| chosen.points[k]).collect();
        let pix: Vec<_> = keep.iter().map(|&k| chosen.pixels[k]).collect();
        camera = refine(&camera, &pts, &pix).ok_or_else(|| {
            fit_err("the reprojection refinement put beads behind the focus".into())
        })?;
        if round == 1 {
            break;
        }
        let res = residuals(&camera, &pts, &pix)
            .ok_or_else(|| fit_err("refined camera sees beads behind the focus".into()))?;
        let r = rms(&res);
        let lim = (5.0 * r).max(1.0);
        keep = keep
            .iter()
            .zip(&res)
            .filter(|&(_, e)| *e <= lim)
            .map(|(&k, _)| k)
            .collect();
        if keep.len() < 6 {
            return Err(CalibrationError::TooFewBeads {
                frame: name.into(),
                found: keep.len(),
                need: 6,
                what: "cage beads consistent with one camera".into(),
            });
        }
    }
    let all_res = residuals(&camera, &chosen.points, &chosen.pixels)
        .ok_or_else(|| fit_err("refined camera sees beads behind the focus".into()))?;
    let used: Vec<f64> = keep.iter().map(|&k| all_res[k]).collect();
    let reprojection_rms_px = rms(&used);
    if reprojection_rms_px > params.max_reprojection_rms_px {
        return Err(fit_err(format!(
            "reprojection error {reprojection_rms_px:.3} px RMS exceeds {:.3} px: the beads do not \
             match the cage geometry (or the frame is not distortion-corrected)",
            params.max_reprojection_rms_px
        )));
    }
    let fluoroscope = fluoroscope_of(&camera, params.pixel_pitch_mm, w, h);
    fluoroscope
        .validate()
        .map_err(|e| fit_err(format!("the calibrated geometry is not plausible: {e}")))?;
    // CV camera → JointTrack camera: a half turn about x.
    let flip = Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0,
    ));
    let rot_jt = flip * camera.rotation;
    let t_jt = flip * camera.translation;
    let camera_from_cage = Isometry3::from_parts(
        Translation3::from(t_jt),
        UnitQuaternion::from_rotation_matrix(&rot_jt),
    );
    let kept: std::collections::HashSet<usize> = keep.iter().copied().collect();
    let matches = chosen
        .members
        .iter()
        .enumerate()
        .map(|(n, &(k, plate, index))| CageMatch {
            plate,
            index,
            distorted_px: det.beads[k].centre_px,
            corrected_px: corrected[k],
            residual_px: kept.contains(&n).then_some(all_res[n]),
        })
        .collect::<Vec<_>>();
    let beads_used = [0u8, 1].map(|p| {
        chosen
            .members
            .iter()
            .enumerate()
            .filter(|(n, m)| m.1 == p && kept.contains(n))
            .count()
    });
    Ok(IntrinsicCalibration {
        fluoroscope,
        dlt_fluoroscope,
        camera_from_cage,
        reprojection_rms_px,
        reprojection_max_px: used.iter().copied().fold(0.0, f64::max),
        beads_used,
        beads_detected: det.beads.len(),
        hypotheses: [fitted, survivors],
        matches,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::calibration::beads::tests::{render_phantom, small_scope};
    use crate::imaging::calibration::calibrate_distortion;

    fn undistorter_for_strength(strength: f64) -> Undistorter {
        if strength == 0.0 {
            return Undistorter::identity(512, 512);
        }
        let (grid, truth, _) = render_phantom(false, true, strength);
        let cal = calibrate_distortion(&grid, "grid", truth.truth.pitch_mm, &Default::default())
            .unwrap()
            .calibration;
        Undistorter::new(&cal).unwrap()
    }

    fn params() -> IntrinsicsParams {
        IntrinsicsParams {
            pixel_pitch_mm: 0.6,
            ..IntrinsicsParams::default()
        }
    }

    #[test]
    fn dlt_and_rq_recover_an_exact_camera() {
        let cam = CvCamera {
            fx: 1750.0,
            fy: 1750.0,
            skew: 0.0,
            cx: 260.0,
            cy: 250.0,
            rotation: Rotation3::from_euler_angles(0.03, -0.02, 0.07),
            translation: Vector3::new(-3.0, 2.0, 1000.0),
        };
        let mut pts = Vec::new();
        for z in [0.0, -200.0] {
            for j in -3..=3 {
                for i in -3..=3 {
                    pts.push(Point3::new(25.0 * i as f64, 25.0 * j as f64, z));
                }
            }
        }
        let pix: Vec<_> = pts.iter().map(|x| project(&cam, x).unwrap()).collect();
        let p = dlt(&pts, &pix).unwrap();
        let got = decompose(&p, &pts).unwrap();
        assert!((got.fx - 1750.0).abs() < 1e-6 && (got.fy - 1750.0).abs() < 1e-6);
        assert!((got.cx - 260.0).abs() < 1e-6 && (got.cy - 250.0).abs() < 1e-6);
        assert!(got.skew.abs() < 1e-6);
        assert!((got.translation - cam.translation).norm() < 1e-6);
        // A mirrored point set is refused (improper rotation).
        let mirrored: Vec<_> = pts.iter().map(|x| Point3::new(-x.x, x.y, x.z)).collect();
        let pm = dlt(&mirrored, &pix).unwrap();
        assert!(decompose(&pm, &mirrored).is_none());
    }

    #[test]
    fn cage_frame_gives_principal_distance_and_point() {
        let undistorter = undistorter_for_strength(1.0);
        let (frame, cage, _) = render_phantom(true, true, 1.0);
        let geometry = CageGeometry::from_truth(&cage.truth);
        let cal = calibrate_intrinsics(&frame, "cage", &geometry, &undistorter, &params()).unwrap();
        let truth = small_scope();
        let f = cal.fluoroscope;
        assert!(
            (f.principal_distance_mm - truth.principal_distance_mm).abs() < 3.0,
            "PD {}",
            f.principal_distance_mm
        );
        let pp = f.principal_offset_x_mm.hypot(f.principal_offset_y_mm);
        assert!(pp < 1.5, "principal point {pp} mm off");
        assert!(cal.reprojection_rms_px < 0.3, "{}", cal.reprojection_rms_px);
        // The recovered cage pose is the truth's (up to the cage's lattice symmetry, which
        // moves it in whole multiples of 100 mm in-plane: compare depth and tilt).
        let t = cage.truth.camera_from_phantom_translation_mm;
        assert!((cal.camera_from_cage.translation.vector.z - t[2]).abs() < 5.0);
        // Both plates take part.
        assert!(cal.beads_used[0] > 20 && cal.beads_used[1] > 20);
    }

    #[test]
    fn mismatched_geometry_and_wrong_sizes_are_errors() {
        let undistorter = undistorter_for_strength(0.0);
        let (frame, cage, _) = render_phantom(true, false, 0.0);
        // Bead positions that are not where the geometry says (±3 mm): no consistent camera.
        let mut g = CageGeometry::from_truth(&cage.truth);
        for b in &mut g.beads {
            let k = (b.i * 7 + b.j * 13 + b.plate as i32 * 5).rem_euclid(5) as f64;
            b.position_in_phantom_mm[0] += 1.5 * (k - 2.0);
            b.position_in_phantom_mm[1] -= 1.5 * (k - 2.0);
        }
        let e = calibrate_intrinsics(&frame, "cage.tif", &g, &undistorter, &params())
            .unwrap_err()
            .to_string();
        assert!(e.contains("cage.tif") && e.contains("do not match"), "{e}");
        // Equal bead sizes cannot be told apart.
        let mut same = CageGeometry::from_truth(&cage.truth);
        same.beads.iter_mut().for_each(|b| b.diameter_mm = 2.0);
        let e = calibrate_intrinsics(&frame, "cage.tif", &same, &undistorter, &params())
            .unwrap_err()
            .to_string();
        assert!(e.contains("told apart"), "{e}");
        // Size mismatch with the distortion calibration.
        let e = calibrate_intrinsics(
            &frame,
            "cage.tif",
            &CageGeometry::from_truth(&cage.truth),
            &Undistorter::identity(1024, 1024),
            &params(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("512×512") && e.contains("1024×1024"), "{e}");
        // A bead grid is not a cage.
        let (grid, _, _) = render_phantom(false, false, 0.0);
        let e = calibrate_intrinsics(
            &grid,
            "grid.tif",
            &CageGeometry::from_truth(&cage.truth),
            &undistorter,
            &params(),
        );
        assert!(e.is_err());
    }

    #[test]
    fn geometry_files_are_read_and_checked() {
        let (_, cage, _) = render_phantom(true, false, 0.0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("calibration_cage.json");
        std::fs::write(&path, serde_json::to_string(&cage.truth).unwrap()).unwrap();
        let g = CageGeometry::load(&path).unwrap();
        assert_eq!(g, CageGeometry::from_truth(&cage.truth));
        std::fs::write(&path, "{\"beads\": 3}").unwrap();
        let e = CageGeometry::load(&path).unwrap_err().to_string();
        assert!(e.contains("calibration_cage.json"), "{e}");
        let e = CageGeometry::load(&dir.path().join("nope.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope.json"));
    }
}
