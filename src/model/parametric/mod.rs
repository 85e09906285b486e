//! Built-in parametric implant models: a femoral component and a tibial tray of a right total
//! knee replacement, for experiments that need no CAD file.
//!
//! # Model frame (both components, mm)
//!
//! * **X** — medio-lateral, increasing from medial to lateral (for this right knee +X is lateral);
//! * **Y** — anterior;
//! * **Z** — proximal (superior).
//!
//! Origins:
//! * femoral component — the centre of the distal condylar region: X midway between the
//!   condyles (in the intercondylar notch), Y at the middle of the antero-posterior extent,
//!   Z at mid-thickness of the distal condyles (the distal articular surface is at Z = −4.5,
//!   the distal bone cut at Z = +4.5);
//! * tibial component — the centre of the tray's top surface (the platform the insert sits on):
//!   X and Y at the centre of the plate outline's bounding box, Z = 0 on the platform; the
//!   peripheral locking rim rises 2 mm above it, the stem points to −Z.
//!
//! # Construction
//!
//! Both meshes are built so that they are closed two-manifolds without self-intersections *by
//! construction* (the tests check it independently), because distance fields and ray-parity
//! inside tests are computed from them.
//!
//! **Femoral component.** A sagittal profile polygon B (the outer "J" articular curve plus the
//! inner polyline of the five bone cuts) is lofted across ML stations. Within each condyle the
//! outer curve morphs toward the inner one near the condyle's ML edges (an elliptical coronal
//! section); the flange's outer face thins smoothly instead (a trochlear groove in the middle,
//! rounded ML edges), and the flange part of the profile is compressed in height toward the ML
//! ends so that the flange is narrower at its top, higher laterally than medially. Between the condyles a
//! slab carries only the flange sub-polygon A (B's anterior vertices closed by a chord), leaving
//! the intercondylar notch open posteriorly and distally. End caps are B (outer ends) and B∖A
//! (notch walls), triangulated by ear clipping. Two fixation pegs stand on the distal cut; each
//! replaces a patch of the distal-cut grid by a polygon-with-hole triangulation around its base.
//! It is a cruciate-retaining design: the notch is open, there is no posterior-stabilised box.
//!
//! **Tibial component** (titanium tray; the radiolucent polyethylene insert is not modelled). An
//! asymmetric rounded plate outline with a posterior cruciate notch and a peripheral rim; below
//! it a tapered stem with two posteriorly angled keel fins that taper away with depth and a
//! hemispherical tip. The plate's bottom face is the outline with the stem's top section as a
//! hole, so the stem loft starts from the very vertices of that hole.

mod triangulate;

use nalgebra::Point3;

use self::triangulate::{P2, triangulate_polygon, triangulate_with_hole};
use super::TriMesh;

/// Resolution of the parametric meshes.
///
/// The triangle count grows about linearly with `scale` (vertex spacing shrinks with
/// `1/√scale` along both surface directions): `Detail::default()` (scale 1) gives about 5,000
/// triangles per component and [`Detail::BENCHMARK`] (scale 3.2) about 15,000 for the femoral
/// one (fixed features such as the caps make the growth slightly sublinear).
/// Scales are clamped to `[0.1, 20]`; a non-finite scale is treated as 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detail {
    /// Triangle-count multiplier relative to the default resolution.
    pub scale: f64,
}

impl Default for Detail {
    fn default() -> Self {
        Self { scale: 1.0 }
    }
}

impl Detail {
    /// About 15,000 triangles for the femoral component (the benchmark resolution).
    pub const BENCHMARK: Detail = Detail { scale: 3.2 };

    /// Multiplier for linear vertex densities.
    fn linear(self) -> f64 {
        let s = if self.scale.is_finite() {
            self.scale.clamp(0.1, 20.0)
        } else {
            1.0
        };
        s.sqrt()
    }
}

/// `base` scaled by the linear density `q`, rounded, at least `min`.
fn count(base: f64, q: f64, min: usize) -> usize {
    ((base * q).round() as usize).max(min)
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Incremental indexed mesh; unused vertices are dropped at the end.
#[derive(Default)]
struct MeshBuilder {
    vertices: Vec<Point3<f64>>,
    triangles: Vec<[u32; 3]>,
}

impl MeshBuilder {
    fn vertex(&mut self, x: f64, y: f64, z: f64) -> u32 {
        self.vertices.push(Point3::new(x, y, z));
        (self.vertices.len() - 1) as u32
    }

    fn tri(&mut self, a: u32, b: u32, c: u32) {
        self.triangles.push([a, b, c]);
    }

    /// Counter-clockwise quad `a b c d`, split along its shorter diagonal (better triangles on
    /// curved, slightly non-planar lofts).
    fn quad(&mut self, a: u32, b: u32, c: u32, d: u32) {
        let p = |i: u32| self.vertices[i as usize];
        if (p(a) - p(c)).norm_squared() <= (p(b) - p(d)).norm_squared() {
            self.tri(a, b, c);
            self.tri(a, c, d);
        } else {
            self.tri(a, b, d);
            self.tri(b, c, d);
        }
    }

    /// Adds planar triangles given by ear clipping, mapping local indices to vertex ids.
    fn fill(&mut self, ids: &[u32], tris: &[[usize; 3]], flip: bool) {
        for t in tris {
            let (a, b, c) = (ids[t[0]], ids[t[1]], ids[t[2]]);
            if flip {
                self.tri(a, c, b);
            } else {
                self.tri(a, b, c);
            }
        }
    }

    fn finish(self) -> TriMesh {
        let mut remap = vec![u32::MAX; self.vertices.len()];
        let mut vertices = Vec::with_capacity(self.vertices.len());
        let mut triangles = self.triangles;
        for t in &mut triangles {
            for i in t.iter_mut() {
                let r = &mut remap[*i as usize];
                if *r == u32::MAX {
                    *r = vertices.len() as u32;
                    vertices.push(self.vertices[*i as usize]);
                }
                *i = *r;
            }
        }
        TriMesh {
            vertices,
            triangles,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Femoral component
// ---------------------------------------------------------------------------------------------

// Sagittal design, in a profile frame (y anterior, z proximal, z = 0 at the lowest distal point).
// The numbers follow a mid-sized cruciate-retaining design: ~64 mm AP, 9 mm distal and 8 mm
// posterior condyle thickness, a bone box of ~48 mm AP.

/// Radius of the distal part of the J curve (nearly flat, where the tibia loads it in extension).
const DISTAL_ARC_RADIUS_MM: f64 = 80.0;
/// Where the distal arc hands over to the posterior condyle arc.
const DISTAL_ARC_POSTERIOR_END_Y_MM: f64 = -13.0;
/// Where the distal arc hands over to the anterior (trochlear) arc.
const DISTAL_ARC_ANTERIOR_END_Y_MM: f64 = 11.0;
/// Posterior-most point of the condyles; sets the posterior condyle radius.
const POSTERIOR_OUTER_Y_MM: f64 = -32.0;
/// Anterior face of the flange at its base; sets the trochlear arc radius.
const ANTERIOR_OUTER_Y_MM: f64 = 31.0;
/// The posterior condyles curl forward above their equator with this gentler radius.
const POSTERIOR_TIP_ARC_RADIUS_MM: f64 = 45.0;
/// Height of the posterior condyles (top of the posterior cut).
const POSTERIOR_TOP_Z_MM: f64 = 33.0;
/// Reference height of the flange's top, before the ML height variation.
const FLANGE_REFERENCE_TOP_Z_MM: f64 = 50.0;
/// Height where the anterior cut starts; the flange's height variation acts above it.
const FLANGE_BASE_Z_MM: f64 = 20.0;
/// Anterior lean of the flange's outer face.
const FLANGE_OUTER_TILT_DEG: f64 = 2.0;
/// Divergence of the anterior cut from the posterior cut (opens proximally, as a real box cut).
const ANTERIOR_CUT_TILT_DEG: f64 = 4.0;
/// Anterior cut position at the flange base.
const ANTERIOR_CUT_Y_MM: f64 = 24.0;
/// Posterior cut position.
const POSTERIOR_CUT_Y_MM: f64 = -24.0;
/// Distal cut height (= distal condyle thickness).
const DISTAL_CUT_Z_MM: f64 = 9.0;
/// Ends of the distal cut, where the 45° chamfers begin.
const DISTAL_CUT_ANTERIOR_Y_MM: f64 = 13.0;
const DISTAL_CUT_POSTERIOR_Y_MM: f64 = -14.0;
/// Top of the posterior chamfer on the posterior cut.
const POSTERIOR_CHAMFER_TOP_Z_MM: f64 = 19.0;

// ML design (model X).

/// Half the ML width.
const FEMUR_HALF_WIDTH_MM: f64 = 35.0;
/// Half width of the intercondylar notch.
const NOTCH_HALF_WIDTH_MM: f64 = 10.0;
/// Thickness factor left at a condyle's ML edges (1 = full J-curve thickness).
const CONDYLE_EDGE_THICKNESS: f64 = 0.45;
/// Thickness lost in the middle of the trochlear groove, and the groove's half width.
const TROCHLEAR_GROOVE_DEPTH: f64 = 0.35;
const TROCHLEAR_GROOVE_HALF_WIDTH_MM: f64 = 17.0;
/// Where the flange's ML edges start rounding off toward the edge thickness.
const FLANGE_EDGE_ROUNDING_START_MM: f64 = 26.0;
/// Arc length over which the outer curve passes from condyle-like to flange-like thinning.
const FLANGE_BLEND_LENGTH_MM: f64 = 8.0;
/// Flange height above its base in the middle and at the ML ends; the lateral side is higher.
const FLANGE_MID_HEIGHT_MM: f64 = 29.0;
const FLANGE_END_HEIGHT_MM: f64 = 8.0;
const FLANGE_LATERAL_EXTRA_MM: f64 = 2.5;

// Fixation pegs (model frame, on the distal cut).

const PEG_X_MM: f64 = 22.5;
const PEG_Y_PROFILE_MM: f64 = 0.0;
const PEG_RADIUS_MM: f64 = 3.5;
const PEG_HEIGHT_MM: f64 = 11.0;
const PEG_TIP_CHAMFER_MM: f64 = 1.0;
/// Clearance between a peg's base and the grid lines of the distal-cut patch it sits in.
const PEG_PATCH_MARGIN_MM: f64 = 1.0;

/// The femoral component's sagittal profile B at the reference (full thickness, reference flange
/// height) and what is needed to derive the profile at any ML station.
struct SagittalProfile {
    /// B's vertices (y, z), counter-clockwise: the outer curve from the posterior condyle's top
    /// around to the flange top, then the inner cut polyline back from the flange top.
    reference: Vec<P2>,
    /// Number of outer-curve vertices (they come first).
    n_outer: usize,
    /// For outer vertices, the closest point of the inner polyline (morph target).
    morph_target: Vec<P2>,
    /// For outer vertices, 0 where the thickness follows the condyles' coronal rounding, 1
    /// where it follows the flange's (A's outer vertices and a short run below them).
    flange_blend: Vec<f64>,
    /// A = `flange_start..=flange_end` (outer vertex on the trochlear arc … inner vertex on the
    /// anterior chamfer), closed by the chord `flange_end → flange_start`.
    flange_start: usize,
    flange_end: usize,
    /// Inner vertices on the distal cut, in profile order (y decreasing), inclusive.
    distal_cut: (usize, usize),
}

/// Samples an arc `center + radius·(sin h, −cos h)` (counter-clockwise as `h` grows) densely.
fn arc_points(center: P2, radius: f64, h0: f64, h1: f64, out: &mut Vec<P2>) {
    let n = ((radius * (h1 - h0).abs()) / 0.1).ceil().max(1.0) as usize;
    for k in 1..=n {
        let h = h0 + (h1 - h0) * k as f64 / n as f64;
        out.push([center[0] + radius * h.sin(), center[1] - radius * h.cos()]);
    }
}

/// Resamples a dense polyline at `n_seg` equal arc-length steps (endpoints kept).
fn resample(poly: &[P2], n_seg: usize) -> Vec<P2> {
    let mut cum = vec![0.0];
    for w in poly.windows(2) {
        let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
        cum.push(cum.last().copied().unwrap_or(0.0) + d);
    }
    let total = cum.last().copied().unwrap_or(0.0);
    let mut out = Vec::with_capacity(n_seg + 1);
    let mut j = 0;
    for k in 0..=n_seg {
        let s = total * k as f64 / n_seg as f64;
        while j + 2 < cum.len() && cum[j + 1] < s {
            j += 1;
        }
        let t = if cum[j + 1] > cum[j] {
            ((s - cum[j]) / (cum[j + 1] - cum[j])).clamp(0.0, 1.0)
        } else {
            0.0
        };
        out.push([
            poly[j][0] + t * (poly[j + 1][0] - poly[j][0]),
            poly[j][1] + t * (poly[j + 1][1] - poly[j][1]),
        ]);
    }
    out
}

fn polyline_length(poly: &[P2]) -> f64 {
    poly.windows(2)
        .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
        .sum()
}

fn closest_on_segment(p: P2, a: P2, b: P2) -> P2 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let l2 = d[0] * d[0] + d[1] * d[1];
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    [a[0] + t * d[0], a[1] + t * d[1]]
}

fn dist2(a: P2, b: P2) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

/// The outer J curve (dense), from the posterior condyle's top to the flange's top.
fn femoral_outer_curve() -> Vec<P2> {
    let rd = DISTAL_ARC_RADIUS_MM;
    let flange_heading = (90.0 - FLANGE_OUTER_TILT_DEG).to_radians();

    // Posterior half, traced from the lowest point toward −y (so with decreasing heading angle
    // measured from +y), then reversed.
    let alpha_p = (-DISTAL_ARC_POSTERIOR_END_Y_MM / rd).asin();
    let mut post = Vec::new();
    // Going toward −y the curve turns clockwise; in the `arc_points` convention that is the
    // mirror image, so sample the mirrored curve (y → −y) and mirror back.
    let mut mirrored = vec![[0.0, 0.0]];
    arc_points([0.0, rd], rd, 0.0, alpha_p, &mut mirrored);
    let p1 = *mirrored.last().expect("arc has points");
    let r_post = (DISTAL_ARC_POSTERIOR_END_Y_MM - POSTERIOR_OUTER_Y_MM) / (1.0 - alpha_p.sin());
    let c_post = [
        p1[0] - r_post * alpha_p.sin(),
        p1[1] + r_post * alpha_p.cos(),
    ];
    arc_points(
        c_post,
        r_post,
        alpha_p,
        std::f64::consts::FRAC_PI_2,
        &mut mirrored,
    );
    let p2 = *mirrored.last().expect("arc has points");
    let r_tip = POSTERIOR_TIP_ARC_RADIUS_MM;
    let c_tip = [p2[0] - r_tip, p2[1]];
    let h_top = std::f64::consts::FRAC_PI_2 + ((POSTERIOR_TOP_Z_MM - p2[1]) / r_tip).asin();
    arc_points(
        c_tip,
        r_tip,
        std::f64::consts::FRAC_PI_2,
        h_top,
        &mut mirrored,
    );
    for p in mirrored.iter().rev() {
        post.push([-p[0], p[1]]);
    }

    // Anterior half from the lowest point.
    let alpha_a = (DISTAL_ARC_ANTERIOR_END_Y_MM / rd).asin();
    let mut ant = Vec::new();
    arc_points([0.0, rd], rd, 0.0, alpha_a, &mut ant);
    let p3 = *ant.last().expect("arc has points");
    let r_ant = (ANTERIOR_OUTER_Y_MM - DISTAL_ARC_ANTERIOR_END_Y_MM)
        / (flange_heading.sin() - alpha_a.sin());
    let c_ant = [p3[0] - r_ant * alpha_a.sin(), p3[1] + r_ant * alpha_a.cos()];
    arc_points(c_ant, r_ant, alpha_a, flange_heading, &mut ant);
    let p4 = *ant.last().expect("arc has points");
    let rise = FLANGE_REFERENCE_TOP_Z_MM - p4[1];
    let n = (rise / 0.1).ceil().max(1.0) as usize;
    for k in 1..=n {
        let dz = rise * k as f64 / n as f64;
        ant.push([p4[0] + dz / flange_heading.tan(), p4[1] + dz]);
    }
    post.extend(ant);
    post
}

/// Corners of the inner (bone-cut) polyline from the flange top back to the posterior top.
fn femoral_cut_corners() -> [P2; 6] {
    let tilt = ANTERIOR_CUT_TILT_DEG.to_radians().tan();
    [
        [
            ANTERIOR_CUT_Y_MM + (FLANGE_REFERENCE_TOP_Z_MM - FLANGE_BASE_Z_MM) * tilt,
            FLANGE_REFERENCE_TOP_Z_MM,
        ],
        [ANTERIOR_CUT_Y_MM, FLANGE_BASE_Z_MM],
        [DISTAL_CUT_ANTERIOR_Y_MM, DISTAL_CUT_Z_MM],
        [DISTAL_CUT_POSTERIOR_Y_MM, DISTAL_CUT_Z_MM],
        [POSTERIOR_CUT_Y_MM, POSTERIOR_CHAMFER_TOP_Z_MM],
        [POSTERIOR_CUT_Y_MM, POSTERIOR_TOP_Z_MM],
    ]
}

impl SagittalProfile {
    fn new(outer_spacing_mm: f64, inner_spacing_mm: f64) -> Self {
        let dense = femoral_outer_curve();
        let n_seg = (polyline_length(&dense) / outer_spacing_mm).ceil().max(8.0) as usize;
        let outer = resample(&dense, n_seg);
        let corners = femoral_cut_corners();
        let mut inner: Vec<P2> = vec![corners[0]];
        let mut corner_at = vec![0usize];
        for w in corners.windows(2) {
            let len = dist2(w[0], w[1]).sqrt();
            let n = (len / inner_spacing_mm).ceil().max(1.0) as usize;
            for k in 1..=n {
                let t = k as f64 / n as f64;
                inner.push([
                    w[0][0] + t * (w[1][0] - w[0][0]),
                    w[0][1] + t * (w[1][1] - w[0][1]),
                ]);
            }
            corner_at.push(inner.len() - 1);
        }
        let n_outer = outer.len();
        let mut reference = outer;
        reference.extend(&inner);

        let mut morph_target = reference.clone();
        for i in 0..n_outer {
            let p = reference[i];
            morph_target[i] = corners
                .windows(2)
                .map(|w| closest_on_segment(p, w[0], w[1]))
                .min_by(|a, b| dist2(p, *a).total_cmp(&dist2(p, *b)))
                .expect("the cut polyline has segments");
        }

        // The notch ends anteriorly at the middle of the anterior chamfer.
        let chamfer_mid = [
            0.5 * (corners[1][0] + corners[2][0]),
            0.5 * (corners[1][1] + corners[2][1]),
        ];
        let flange_end = (n_outer + corner_at[1]..=n_outer + corner_at[2])
            .min_by(|&a, &b| {
                dist2(reference[a], chamfer_mid).total_cmp(&dist2(reference[b], chamfer_mid))
            })
            .expect("the chamfer has vertices");
        let flange_start = (0..n_outer)
            .filter(|&i| reference[i][0] > 0.0)
            .min_by(|&a, &b| {
                dist2(reference[a], reference[flange_end])
                    .total_cmp(&dist2(reference[b], reference[flange_end]))
            })
            .expect("the outer curve has anterior vertices");
        // A's outer face must be smooth across the notch walls (one trochlea, not three
        // panels), so it follows the flange's thinning, which is continuous in x; the condyles'
        // rounding takes over a little below the notch's anterior end.
        let mut flange_blend = vec![0.0; reference.len()];
        let mut arc_mm = 0.0;
        for i in (0..n_outer).rev() {
            if i < flange_start {
                arc_mm += dist2(reference[i], reference[i + 1]).sqrt();
            }
            flange_blend[i] = 1.0 - smoothstep(0.0, FLANGE_BLEND_LENGTH_MM, arc_mm);
        }
        Self {
            reference,
            n_outer,
            morph_target,
            flange_blend,
            flange_start,
            flange_end,
            distal_cut: (n_outer + corner_at[2], n_outer + corner_at[3]),
        }
    }

    fn len(&self) -> usize {
        self.reference.len()
    }

    /// The profile at ML position `x_mm`.
    fn at(&self, x_mm: f64) -> Vec<P2> {
        let (gc, gf) = (
            condyle_thickness_factor(x_mm),
            flange_thickness_factor(x_mm),
        );
        let k = flange_height_mm(x_mm) / (FLANGE_REFERENCE_TOP_Z_MM - FLANGE_BASE_Z_MM);
        let shear = ANTERIOR_CUT_TILT_DEG.to_radians().tan();
        (0..self.len())
            .map(|i| {
                let mut p = self.reference[i];
                if i < self.n_outer {
                    let f = self.flange_blend[i];
                    let gi = (1.0 - f) * gc + f * gf;
                    let t = self.morph_target[i];
                    p = [t[0] + gi * (p[0] - t[0]), t[1] + gi * (p[1] - t[1])];
                }
                // An affine squeeze of the anterior region above the flange base: continuous
                // at the base, one-to-one, and it keeps the anterior cut on its plane.
                if p[0] > 0.0 && p[1] > FLANGE_BASE_Z_MM {
                    let dz = (p[1] - FLANGE_BASE_Z_MM) * (k - 1.0);
                    p = [p[0] + dz * shear, p[1] + dz];
                }
                p
            })
            .collect()
    }
}

/// Thickness factor of the J curve at ML position `x_mm`: an ellipse across each condyle, the
/// edge value in the notch slab.
fn condyle_thickness_factor(x_mm: f64) -> f64 {
    let ax = x_mm.abs();
    if ax <= NOTCH_HALF_WIDTH_MM {
        return CONDYLE_EDGE_THICKNESS;
    }
    let half = 0.5 * (FEMUR_HALF_WIDTH_MM - NOTCH_HALF_WIDTH_MM);
    let u = ((ax - NOTCH_HALF_WIDTH_MM - half) / half).clamp(-1.0, 1.0);
    CONDYLE_EDGE_THICKNESS + (1.0 - CONDYLE_EDGE_THICKNESS) * (1.0 - u * u).sqrt()
}

/// Thickness factor of the flange's outer face at ML position `x_mm`: a trochlear groove in the
/// middle and rounded ML edges, reaching the condyles' edge value at the ends.
fn flange_thickness_factor(x_mm: f64) -> f64 {
    let ax = x_mm.abs();
    let groove = if ax < TROCHLEAR_GROOVE_HALF_WIDTH_MM {
        (std::f64::consts::FRAC_PI_2 * ax / TROCHLEAR_GROOVE_HALF_WIDTH_MM)
            .cos()
            .powi(2)
    } else {
        0.0
    };
    let u = ((ax - FLANGE_EDGE_ROUNDING_START_MM)
        / (FEMUR_HALF_WIDTH_MM - FLANGE_EDGE_ROUNDING_START_MM))
        .clamp(0.0, 1.0);
    let edge = CONDYLE_EDGE_THICKNESS + (1.0 - CONDYLE_EDGE_THICKNESS) * (1.0 - u * u).sqrt();
    (1.0 - TROCHLEAR_GROOVE_DEPTH * groove) * edge
}

/// Height of the flange top above the flange base: a plateau in the middle, shoulders toward
/// the ML ends, the lateral (+X) side higher.
fn flange_height_mm(x_mm: f64) -> f64 {
    let side = (x_mm / FEMUR_HALF_WIDTH_MM).clamp(-1.0, 1.0);
    let s = 1.0 - smoothstep(0.4, 1.0, side.abs());
    FLANGE_END_HEIGHT_MM
        + (FLANGE_MID_HEIGHT_MM - FLANGE_END_HEIGHT_MM) * s
        + FLANGE_LATERAL_EXTRA_MM * (0.5 + 0.5 * side)
}

/// How the loft joins station `s` to `s + 1`.
#[derive(Clone, Copy, PartialEq)]
enum Span {
    /// Inside a condyle: the whole profile B.
    Condyle,
    /// In the notch slab: the flange sub-polygon A only.
    Slab,
}

/// ML stations: each condyle with stations crowded toward its edges (where the elliptical
/// rounding is steep), the slab evenly; the notch-wall stations are shared.
fn femoral_stations(n_condyle: usize, n_slab: usize) -> (Vec<f64>, Vec<Span>) {
    let half = 0.5 * (FEMUR_HALF_WIDTH_MM - NOTCH_HALF_WIDTH_MM);
    let centre = NOTCH_HALF_WIDTH_MM + half;
    let condyle = |j: usize| {
        let t = -1.0 + 2.0 * j as f64 / n_condyle as f64;
        half * (std::f64::consts::FRAC_PI_2 * t).sin()
    };
    let mut xs = Vec::new();
    let mut spans = Vec::new();
    for j in 0..=n_condyle {
        xs.push(-centre + condyle(j));
    }
    spans.extend(std::iter::repeat_n(Span::Condyle, n_condyle));
    for j in 1..=n_slab {
        xs.push(-NOTCH_HALF_WIDTH_MM + 2.0 * NOTCH_HALF_WIDTH_MM * j as f64 / n_slab as f64);
    }
    spans.extend(std::iter::repeat_n(Span::Slab, n_slab));
    for j in 1..=n_condyle {
        xs.push(centre + condyle(j));
    }
    spans.extend(std::iter::repeat_n(Span::Condyle, n_condyle));
    // Exact values at the shared boundaries keep the two sides' caps and lofts consistent.
    let last = xs.len() - 1;
    xs[0] = -FEMUR_HALF_WIDTH_MM;
    xs[n_condyle] = -NOTCH_HALF_WIDTH_MM;
    xs[n_condyle + n_slab] = NOTCH_HALF_WIDTH_MM;
    xs[last] = FEMUR_HALF_WIDTH_MM;
    (xs, spans)
}

/// The femoral component's resolution-dependent layout.
struct FemoralLayout {
    profile: SagittalProfile,
    /// ML stations and how each joins the next.
    xs: Vec<f64>,
    spans: Vec<Span>,
    /// Vertices around a peg (a multiple of 4, so the ring is symmetric about both axes).
    n_peg: usize,
}

impl FemoralLayout {
    fn new(detail: Detail) -> Self {
        let q = detail.linear();
        let (xs, spans) = femoral_stations(count(13.0, q, 4), count(5.0, q, 2));
        Self {
            profile: SagittalProfile::new(2.2 / q, 5.0 / q),
            xs,
            spans,
            n_peg: 4 * count(4.0, q, 2),
        }
    }
}

/// The femoral component of a right cruciate-retaining total knee (CoCr), in the model frame
/// described in the [module documentation](self): two J-shaped condyles rounded in the coronal
/// plane, an intercondylar notch, an anterior flange bridging the condyles, five flat bone cuts
/// on the inside and two fixation pegs on the distal cut. About 70 × 64 × 51 mm (ML × AP × SI).
pub fn femoral_component(detail: Detail) -> TriMesh {
    let FemoralLayout {
        profile,
        xs,
        spans,
        n_peg,
    } = FemoralLayout::new(detail);
    let m = profile.len();
    let (y_lo, y_hi) = profile
        .reference
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p[0]), hi.max(p[0]))
        });
    let y_shift = 0.5 * (y_lo + y_hi);
    let z_shift = 0.5 * DISTAL_CUT_Z_MM;

    let mut mb = MeshBuilder::default();
    let mut rings: Vec<Vec<u32>> = Vec::with_capacity(xs.len());
    let mut profiles: Vec<Vec<P2>> = Vec::with_capacity(xs.len());
    for &x in &xs {
        let pts = profile.at(x);
        // Slab-interior stations only need A's vertices, but creating all keeps indexing simple;
        // the unused ones are dropped by `finish`.
        rings.push(
            pts.iter()
                .map(|p| mb.vertex(x, p[0] - y_shift, p[1] - z_shift))
                .collect(),
        );
        profiles.push(pts);
    }

    // Peg patches: grid cells of the distal cut around each peg base.
    let (d0, d1) = profile.distal_cut;
    let peg_y = PEG_Y_PROFILE_MM;
    let reach = PEG_RADIUS_MM + PEG_PATCH_MARGIN_MM;
    let patch_i0 = (d0..=d1)
        .rev()
        .find(|&i| profile.reference[i][0] >= peg_y + reach)
        .expect("the distal cut extends anterior of the peg");
    let patch_i1 = (d0..=d1)
        .find(|&i| profile.reference[i][0] <= peg_y - reach)
        .expect("the distal cut extends posterior of the peg");
    let patches: Vec<(usize, usize, f64)> = [-PEG_X_MM, PEG_X_MM]
        .iter()
        .map(|&px| {
            let s0 = (0..xs.len())
                .rev()
                .find(|&s| xs[s] <= px - reach)
                .expect("stations span the peg");
            let s1 = (0..xs.len())
                .find(|&s| xs[s] >= px + reach)
                .expect("stations span the peg");
            (s0, s1, px)
        })
        .collect();
    let in_patch = |s: usize, i: usize| {
        (patch_i0..patch_i1).contains(&i)
            && patches.iter().any(|&(s0, s1, _)| (s0..s1).contains(&s))
    };

    // Side surfaces.
    let (fa, fb) = (profile.flange_start, profile.flange_end);
    for (s, span) in spans.iter().enumerate() {
        let (r0, r1) = (&rings[s], &rings[s + 1]);
        match span {
            Span::Condyle => {
                for i in 0..m {
                    let j = (i + 1) % m;
                    if !in_patch(s, i) {
                        mb.quad(r0[i], r0[j], r1[j], r1[i]);
                    }
                }
            }
            Span::Slab => {
                for i in fa..fb {
                    mb.quad(r0[i], r0[i + 1], r1[i + 1], r1[i]);
                }
                // The chord: the notch's anterior roof.
                mb.quad(r0[fb], r0[fa], r1[fa], r1[fb]);
            }
        }
    }

    // Caps: B at the ML ends, B∖A on the notch walls.
    let full: Vec<usize> = (0..m).collect();
    let notch_wall: Vec<usize> = (fb..m).chain(0..=fa).collect();
    let n_c = spans.iter().take_while(|s| **s == Span::Condyle).count();
    let n_s = spans[n_c..]
        .iter()
        .take_while(|s| **s == Span::Slab)
        .count();
    let caps = [
        (0, &full, true),
        (xs.len() - 1, &full, false),
        (n_c, &notch_wall, false),
        (n_c + n_s, &notch_wall, true),
    ];
    for (s, idx, flip) in caps {
        let poly: Vec<P2> = idx.iter().map(|&i| profiles[s][i]).collect();
        let ids: Vec<u32> = idx.iter().map(|&i| rings[s][i]).collect();
        let tris = triangulate_polygon(&poly).expect("the femoral profile is a simple polygon");
        mb.fill(&ids, &tris, flip);
    }

    // Pegs.
    let z_cut = DISTAL_CUT_Z_MM - z_shift;
    let y_peg = peg_y - y_shift;
    for &(s0, s1, px) in &patches {
        let mut boundary: Vec<(usize, usize)> = Vec::new();
        boundary.extend((patch_i0..patch_i1).map(|i| (s0, i)));
        boundary.extend((s0..s1).map(|s| (s, patch_i1)));
        boundary.extend((patch_i0 + 1..=patch_i1).rev().map(|i| (s1, i)));
        boundary.extend((s0 + 1..=s1).rev().map(|s| (s, patch_i0)));
        let outer: Vec<P2> = boundary
            .iter()
            .map(|&(s, i)| [xs[s], profiles[s][i][0] - y_shift])
            .collect();
        let mut ids: Vec<u32> = boundary.iter().map(|&(s, i)| rings[s][i]).collect();
        let ring = |r: f64| -> Vec<P2> {
            (0..n_peg)
                .map(|k| {
                    let a = std::f64::consts::TAU * k as f64 / n_peg as f64;
                    [px + r * a.cos(), y_peg + r * a.sin()]
                })
                .collect()
        };
        let base = ring(PEG_RADIUS_MM);
        let base_ids: Vec<u32> = base.iter().map(|p| mb.vertex(p[0], p[1], z_cut)).collect();
        ids.extend(&base_ids);
        let tris = triangulate_with_hole(&outer, &base)
            .expect("the peg base lies inside its distal-cut patch");
        mb.fill(&ids, &tris, false);
        let z_shoulder = z_cut + PEG_HEIGHT_MM - PEG_TIP_CHAMFER_MM;
        let shoulder: Vec<u32> = base
            .iter()
            .map(|p| mb.vertex(p[0], p[1], z_shoulder))
            .collect();
        let top: Vec<u32> = ring(PEG_RADIUS_MM - PEG_TIP_CHAMFER_MM)
            .iter()
            .map(|p| mb.vertex(p[0], p[1], z_cut + PEG_HEIGHT_MM))
            .collect();
        let apex = mb.vertex(px, y_peg, z_cut + PEG_HEIGHT_MM);
        for k in 0..n_peg {
            let l = (k + 1) % n_peg;
            mb.quad(base_ids[k], base_ids[l], shoulder[l], shoulder[k]);
            mb.quad(shoulder[k], shoulder[l], top[l], top[k]);
            mb.tri(apex, top[k], top[l]);
        }
    }
    mb.finish()
}

// ---------------------------------------------------------------------------------------------
// Tibial component
// ---------------------------------------------------------------------------------------------

/// Half the plate's ML width.
const TRAY_HALF_WIDTH_MM: f64 = 35.0;
/// Plate extent anterior of the stem axis.
const TRAY_ANTERIOR_MM: f64 = 20.0;
/// Plate extent posterior of the stem axis, medial (larger plateau) and lateral.
const TRAY_POSTERIOR_MEDIAL_MM: f64 = 25.0;
const TRAY_POSTERIOR_LATERAL_MM: f64 = 21.5;
/// Superellipse exponent of the outline (2 = ellipse; larger is boxier).
const TRAY_OUTLINE_EXPONENT: f64 = 2.6;
/// Depth and angular half-width of the posterior cruciate notch.
const PCL_NOTCH_DEPTH_MM: f64 = 7.0;
const PCL_NOTCH_HALF_ANGLE_RAD: f64 = 0.3;
const PLATE_THICKNESS_MM: f64 = 4.5;
/// The tibial tray's bottom face (model z, mm): where the resected tibia ends.
pub const TIBIAL_PLATE_BOTTOM_Z_MM: f64 = -PLATE_THICKNESS_MM;
const RIM_WIDTH_MM: f64 = 2.0;
const RIM_HEIGHT_MM: f64 = 2.0;
/// Stem radius under the plate and at the start of the tip; length of the tapered part.
const STEM_TOP_RADIUS_MM: f64 = 8.0;
const STEM_BOTTOM_RADIUS_MM: f64 = 6.0;
const STEM_TAPER_LENGTH_MM: f64 = 34.0;
/// Fins: radial reach beyond the stem under the plate, depth where they have tapered away,
/// angular half-width of their root, and their directions (posteriorly angled, as on common
/// modular trays).
const FIN_REACH_MM: f64 = 13.0;
const FIN_DEPTH_MM: f64 = 24.0;
const FIN_HALF_ANGLE_RAD: f64 = 0.14;
const FIN_DIRECTIONS_DEG: [f64; 2] = [-20.0, 200.0];

/// Plate outline radius from the stem axis in direction `theta` (from +X toward +Y).
fn tray_radius_mm(theta: f64) -> f64 {
    let (c, s) = (theta.cos(), theta.sin());
    let b = if s >= 0.0 {
        TRAY_ANTERIOR_MM
    } else {
        // Medial (−X) plateau reaches further back; blend smoothly across the midline.
        let lat = 0.5 + 0.5 * (2.5 * c).tanh();
        TRAY_POSTERIOR_MEDIAL_MM + (TRAY_POSTERIOR_LATERAL_MM - TRAY_POSTERIOR_MEDIAL_MM) * lat
    };
    let n = TRAY_OUTLINE_EXPONENT;
    let r = ((c / TRAY_HALF_WIDTH_MM).abs().powf(n) + (s / b).abs().powf(n)).powf(-1.0 / n);
    let d = wrap_angle(theta + std::f64::consts::FRAC_PI_2);
    let notch = if d.abs() < PCL_NOTCH_HALF_ANGLE_RAD {
        (std::f64::consts::FRAC_PI_2 * d / PCL_NOTCH_HALF_ANGLE_RAD)
            .cos()
            .powi(2)
    } else {
        0.0
    };
    r - PCL_NOTCH_DEPTH_MM * notch
}

/// Angle in (−π, π].
fn wrap_angle(a: f64) -> f64 {
    let t = a.rem_euclid(std::f64::consts::TAU);
    if t > std::f64::consts::PI {
        t - std::f64::consts::TAU
    } else {
        t
    }
}

/// Angular samples of the stem section (shared by all depths, so the loft is a grid): clustered
/// across each fin, where the radius changes fast, evenly elsewhere.
fn stem_angles(n_fin: usize, n_arc: usize) -> Vec<(f64, Option<f64>)> {
    // (angle, Some(t) for fin samples with t ∈ [−1, 1] across the fin)
    let dirs: Vec<f64> = FIN_DIRECTIONS_DEG.iter().map(|d| d.to_radians()).collect();
    let mut out = Vec::new();
    for (k, &c) in dirs.iter().enumerate() {
        for j in 0..=n_fin {
            let t = -1.0 + 2.0 * j as f64 / n_fin as f64;
            out.push((
                c + FIN_HALF_ANGLE_RAD * (std::f64::consts::FRAC_PI_2 * t).sin(),
                Some(t),
            ));
        }
        let next = dirs[(k + 1) % dirs.len()]
            + if k + 1 == dirs.len() {
                std::f64::consts::TAU
            } else {
                0.0
            };
        let (a0, a1) = (c + FIN_HALF_ANGLE_RAD, next - FIN_HALF_ANGLE_RAD);
        for j in 1..n_arc {
            out.push((a0 + (a1 - a0) * j as f64 / n_arc as f64, None));
        }
    }
    out
}

/// The tibial tray of a right total knee (titanium; the polyethylene insert is not modelled),
/// in the model frame described in the [module documentation](self): an asymmetric plate with a
/// posterior cruciate notch and a peripheral rim, and a tapered finned stem. About 70 × 44 × 47
/// mm (ML × AP × SI).
pub fn tibial_component(detail: Detail) -> TriMesh {
    let q = detail.linear();
    let n_outline = 4 * count(27.0, q, 6);
    let outline: Vec<P2> = (0..n_outline)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / n_outline as f64;
            let r = tray_radius_mm(a);
            [r * a.cos(), r * a.sin()]
        })
        .collect();
    let (lo, hi) = outline.iter().fold(
        ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
        |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1])],
                [hi[0].max(p[0]), hi[1].max(p[1])],
            )
        },
    );
    let centre = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
    let shift = |p: P2| [p[0] - centre[0], p[1] - centre[1]];
    let outer: Vec<P2> = outline.iter().map(|&p| shift(p)).collect();
    // The rim's inner edge: the outline pulled radially toward the stem axis (star-shaped, so
    // this stays simple and inside).
    let inner: Vec<P2> = outline
        .iter()
        .map(|&p| {
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
            let f = (r - RIM_WIDTH_MM) / r;
            shift([p[0] * f, p[1] * f])
        })
        .collect();

    let mut mb = MeshBuilder::default();
    let z_bottom = -PLATE_THICKNESS_MM;
    let ring = |mb: &mut MeshBuilder, pts: &[P2], z: f64| -> Vec<u32> {
        pts.iter().map(|p| mb.vertex(p[0], p[1], z)).collect()
    };
    let platform = ring(&mut mb, &inner, 0.0);
    let rim_in = ring(&mut mb, &inner, RIM_HEIGHT_MM);
    let rim_out = ring(&mut mb, &outer, RIM_HEIGHT_MM);
    let bottom = ring(&mut mb, &outer, z_bottom);
    let n = n_outline;
    for k in 0..n {
        let l = (k + 1) % n;
        // Rim's inner wall faces the platform, its top faces up, the plate's side faces out.
        mb.quad(platform[k], rim_in[k], rim_in[l], platform[l]);
        mb.quad(rim_in[k], rim_out[k], rim_out[l], rim_in[l]);
        mb.quad(bottom[k], bottom[l], rim_out[l], rim_out[k]);
    }
    let tris = triangulate_polygon(&inner).expect("the tray outline is a simple polygon");
    mb.fill(&platform, &tris, false);

    // Stem sections.
    let angles = stem_angles(count(10.0, q, 4), count(24.0, q, 6));
    let n_taper = count(24.0, q, 4);
    let n_tip = count(5.0, q, 2);
    let section = |depth_mm: f64| -> Vec<P2> {
        let r0 = STEM_TOP_RADIUS_MM
            + (STEM_BOTTOM_RADIUS_MM - STEM_TOP_RADIUS_MM) * (depth_mm / STEM_TAPER_LENGTH_MM);
        let reach = FIN_REACH_MM * (1.0 - depth_mm / FIN_DEPTH_MM).max(0.0);
        angles
            .iter()
            .map(|&(a, fin)| {
                let r = r0 + fin.map_or(0.0, |t| reach * (std::f64::consts::FRAC_PI_2 * t).cos());
                shift([r * a.cos(), r * a.sin()])
            })
            .collect()
    };
    let top_section = section(0.0);
    let mut upper = ring(&mut mb, &top_section, z_bottom);
    let mut ids = bottom.clone();
    ids.extend(&upper);
    let tris = triangulate_with_hole(&outer, &top_section)
        .expect("the stem's section lies inside the plate outline");
    // Counter-clockwise seen from +Z; the bottom faces −Z.
    mb.fill(&ids, &tris, true);
    let mut levels: Vec<(f64, f64)> = (1..=n_taper)
        .map(|j| (STEM_TAPER_LENGTH_MM * j as f64 / n_taper as f64, 1.0))
        .collect();
    for j in 1..n_tip {
        let phi = std::f64::consts::FRAC_PI_2 * j as f64 / n_tip as f64;
        levels.push((
            STEM_TAPER_LENGTH_MM + STEM_BOTTOM_RADIUS_MM * phi.sin(),
            phi.cos(),
        ));
    }
    let axis = shift([0.0, 0.0]);
    for (depth, scale) in levels {
        let pts: Vec<P2> = section(depth.min(STEM_TAPER_LENGTH_MM))
            .iter()
            .map(|p| {
                [
                    axis[0] + scale * (p[0] - axis[0]),
                    axis[1] + scale * (p[1] - axis[1]),
                ]
            })
            .collect();
        let lower = ring(&mut mb, &pts, z_bottom - depth);
        let m = lower.len();
        for k in 0..m {
            let l = (k + 1) % m;
            mb.quad(lower[k], lower[l], upper[l], upper[k]);
        }
        upper = lower;
    }
    let apex = mb.vertex(
        axis[0],
        axis[1],
        z_bottom - STEM_TAPER_LENGTH_MM - STEM_BOTTOM_RADIUS_MM,
    );
    let m = upper.len();
    for k in 0..m {
        mb.tri(apex, upper[(k + 1) % m], upper[k]);
    }
    mb.finish()
}

#[cfg(test)]
mod tests {
    #[test]
    fn shipped_stl_files_are_the_built_in_models() {
        // configs/implants/*.stl are what `fluorotrack implants export` writes; a change to the
        // builders must be re-exported, or users loading the files get other models.
        for (bytes, mesh) in [
            (
                &include_bytes!("../../../configs/implants/femoral.stl")[..],
                femoral_component(Detail::default()),
            ),
            (
                &include_bytes!("../../../configs/implants/tibial.stl")[..],
                tibial_component(Detail::default()),
            ),
        ] {
            let shipped =
                crate::model::stl::parse_stl(bytes, std::path::Path::new("shipped")).unwrap();
            assert_eq!(shipped.triangles.len(), mesh.triangles.len());
            let (lo_a, hi_a) = shipped.bounding_box();
            let (lo_b, hi_b) = mesh.bounding_box();
            assert!((lo_a - lo_b).norm() < 1e-4 && (hi_a - hi_b).norm() < 1e-4);
            assert!(
                (shipped.signed_volume() - mesh.signed_volume()).abs()
                    < 1e-3 * mesh.signed_volume()
            );
        }
    }

    use std::collections::HashMap;
    use std::sync::OnceLock;

    use nalgebra::{Matrix3, Vector3};

    use super::*;
    use crate::rng::Rng;

    type P3 = Point3<f64>;

    fn femur() -> &'static TriMesh {
        static M: OnceLock<TriMesh> = OnceLock::new();
        M.get_or_init(|| femoral_component(Detail::default()))
    }

    fn tibia() -> &'static TriMesh {
        static M: OnceLock<TriMesh> = OnceLock::new();
        M.get_or_init(|| tibial_component(Detail::default()))
    }

    // --- geometric predicates --------------------------------------------------------------

    const EPS: f64 = 1e-9;

    fn strictly_inside(x: &P3, t: &[P3; 3], n: &Vector3<f64>) -> bool {
        (0..3).all(|k| {
            let e = t[(k + 1) % 3] - t[k];
            e.cross(&(x - t[k])).dot(n) > EPS * e.norm()
        })
    }

    /// Does segment `p q` meet triangle `t` (crossing its interior, or an endpoint on it)?
    fn segment_meets_triangle(p: &P3, q: &P3, t: &[P3; 3]) -> bool {
        let n = (t[1] - t[0]).cross(&(t[2] - t[0]));
        let len = n.norm();
        if len == 0.0 {
            return false;
        }
        let n = n / len;
        let (dp, dq) = (n.dot(&(p - t[0])), n.dot(&(q - t[0])));
        let x = if dp.abs() <= EPS && dq.abs() <= EPS {
            return false; // in the plane: the coplanar test handles it
        } else if dp.abs() <= EPS {
            *p
        } else if dq.abs() <= EPS {
            *q
        } else if (dp > 0.0) != (dq > 0.0) {
            p + (q - p) * (dp / (dp - dq))
        } else {
            return false;
        };
        strictly_inside(&x, t, &n)
    }

    fn coplanar_overlap(a: &[P3; 3], b: &[P3; 3], n: &Vector3<f64>) -> bool {
        // Drop the dominant normal axis.
        let k = n.iamax();
        let pr = |p: &P3| -> P2 {
            match k {
                0 => [p.y, p.z],
                1 => [p.z, p.x],
                _ => [p.x, p.y],
            }
        };
        let a2: Vec<P2> = a.iter().map(pr).collect();
        let b2: Vec<P2> = b.iter().map(pr).collect();
        let orient =
            |o: P2, p: P2, q: P2| (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]);
        for i in 0..3 {
            for j in 0..3 {
                let (p1, p2) = (a2[i], a2[(i + 1) % 3]);
                let (q1, q2) = (b2[j], b2[(j + 1) % 3]);
                let d1 = orient(q1, q2, p1);
                let d2 = orient(q1, q2, p2);
                let d3 = orient(p1, p2, q1);
                let d4 = orient(p1, p2, q2);
                if d1 * d2 < -EPS && d3 * d4 < -EPS {
                    return true;
                }
            }
        }
        let inside = |t: &[P2], p: P2| {
            let s = orient(t[0], t[1], t[2]).signum();
            (0..3).all(|k| s * orient(t[k], t[(k + 1) % 3], p) > EPS)
        };
        a2.iter().any(|&p| inside(&b2, p)) || b2.iter().any(|&p| inside(&a2, p))
    }

    fn triangles_intersect(a: &[P3; 3], b: &[P3; 3]) -> bool {
        let n = (a[1] - a[0]).cross(&(a[2] - a[0]));
        let nn = n.norm();
        if nn > 0.0 && b.iter().all(|p| (n / nn).dot(&(p - a[0])).abs() <= EPS) {
            return coplanar_overlap(a, b, &(n / nn));
        }
        (0..3).any(|k| segment_meets_triangle(&a[k], &a[(k + 1) % 3], b))
            || (0..3).any(|k| segment_meets_triangle(&b[k], &b[(k + 1) % 3], a))
    }

    /// Pairs of triangles sharing no vertex that intersect or touch, via a uniform grid over
    /// the triangles' bounding boxes.
    fn intersecting_pairs(mesh: &TriMesh) -> Vec<(usize, usize)> {
        let n = mesh.triangles.len();
        let tris: Vec<[P3; 3]> = (0..n).map(|i| mesh.corners(i)).collect();
        let boxes: Vec<(P3, P3)> = tris
            .iter()
            .map(|t| (t[0].inf(&t[1]).inf(&t[2]), t[0].sup(&t[1]).sup(&t[2])))
            .collect();
        let mean_edge = tris.iter().map(|t| (t[1] - t[0]).norm()).sum::<f64>() / n.max(1) as f64;
        let h = 2.0 * mean_edge;
        let (lo, hi) = mesh.bounding_box();
        let dims = ((hi - lo) / h).map(|d| d.floor() as usize + 1);
        let cell = |p: &P3| -> [usize; 3] {
            let c = (p - lo) / h;
            [0, 1, 2].map(|k| (c[k].floor().max(0.0) as usize).min(dims[k] - 1))
        };
        let mut grid: HashMap<[usize; 3], Vec<usize>> = HashMap::new();
        for (i, (bl, bh)) in boxes.iter().enumerate() {
            let (c0, c1) = (cell(bl), cell(bh));
            for x in c0[0]..=c1[0] {
                for y in c0[1]..=c1[1] {
                    for z in c0[2]..=c1[2] {
                        grid.entry([x, y, z]).or_default().push(i);
                    }
                }
            }
        }
        let mut hits = Vec::new();
        for (key, list) in &grid {
            for (ai, &a) in list.iter().enumerate() {
                for &b in &list[ai + 1..] {
                    let (ta, tb) = (mesh.triangles[a], mesh.triangles[b]);
                    if ta.iter().any(|v| tb.contains(v)) {
                        continue;
                    }
                    let ol = boxes[a].0.sup(&boxes[b].0);
                    let oh = boxes[a].1.inf(&boxes[b].1);
                    if (0..3).any(|k| ol[k] > oh[k] + EPS) || cell(&ol) != *key {
                        continue; // disjoint boxes, or the pair is tested in another cell
                    }
                    if triangles_intersect(&tris[a], &tris[b]) {
                        hits.push((a.min(b), a.max(b)));
                    }
                }
            }
        }
        hits
    }

    /// Ray crossings (Möller–Trumbore) of the ray from `o` along `d`.
    fn crossings(mesh: &TriMesh, o: &P3, d: &Vector3<f64>) -> usize {
        ray_hits(mesh, o, d).len()
    }

    /// Parameters `t > 0` where the ray `o + t d` crosses the mesh.
    fn ray_hits(mesh: &TriMesh, o: &P3, d: &Vector3<f64>) -> Vec<f64> {
        (0..mesh.triangles.len())
            .filter_map(|i| {
                let [a, b, c] = mesh.corners(i);
                let (e1, e2) = (b - a, c - a);
                let p = d.cross(&e2);
                let det = e1.dot(&p);
                if det.abs() < 1e-14 {
                    return None;
                }
                let s = o - a;
                let u = s.dot(&p) / det;
                if !(0.0..=1.0).contains(&u) {
                    return None;
                }
                let qv = s.cross(&e1);
                let v = d.dot(&qv) / det;
                if v < 0.0 || u + v > 1.0 {
                    return None;
                }
                let t = e2.dot(&qv) / det;
                (t > 1e-12).then_some(t)
            })
            .collect()
    }

    // --- orthographic rendering ------------------------------------------------------------

    /// Rows: screen right, screen up, toward the viewer.
    fn view(toward_viewer: Vector3<f64>, up: Vector3<f64>) -> Matrix3<f64> {
        let w = toward_viewer.normalize();
        let u = up.cross(&w).normalize();
        let v = w.cross(&u);
        Matrix3::from_rows(&[u.transpose(), v.transpose(), w.transpose()])
    }

    struct Raster {
        width: usize,
        height: usize,
        /// Nearest depth toward the viewer, −∞ where the solid does not project.
        depth: Vec<f64>,
        shade: Vec<f64>,
    }

    fn rasterize(
        mesh: &TriMesh,
        rot: &Matrix3<f64>,
        centre: [f64; 2],
        mm_per_px: f64,
        size: [usize; 2],
    ) -> Raster {
        let [width, height] = size;
        let mut r = Raster {
            width,
            height,
            depth: vec![f64::NEG_INFINITY; width * height],
            shade: vec![0.0; width * height],
        };
        let light = Vector3::new(-0.35, 0.45, 1.0).normalize();
        for i in 0..mesh.triangles.len() {
            let q = mesh.corners(i).map(|p| rot * p.coords);
            let n = (q[1] - q[0]).cross(&(q[2] - q[0]));
            let shade = if n.norm() > 0.0 {
                0.2 + 0.8 * n.normalize().dot(&light).max(0.0)
            } else {
                0.2
            };
            let s = q.map(|p| {
                [
                    (p.x - centre[0]) / mm_per_px + width as f64 / 2.0,
                    height as f64 / 2.0 - (p.y - centre[1]) / mm_per_px,
                ]
            });
            let area = (s[1][0] - s[0][0]) * (s[2][1] - s[0][1])
                - (s[1][1] - s[0][1]) * (s[2][0] - s[0][0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let x0 = s
                .iter()
                .map(|p| p[0])
                .fold(f64::INFINITY, f64::min)
                .floor()
                .max(0.0) as usize;
            let x1 = (s
                .iter()
                .map(|p| p[0])
                .fold(f64::NEG_INFINITY, f64::max)
                .ceil() as usize)
                .min(width);
            let y0 = s
                .iter()
                .map(|p| p[1])
                .fold(f64::INFINITY, f64::min)
                .floor()
                .max(0.0) as usize;
            let y1 = (s
                .iter()
                .map(|p| p[1])
                .fold(f64::NEG_INFINITY, f64::max)
                .ceil() as usize)
                .min(height);
            for py in y0..y1 {
                for px in x0..x1 {
                    let c = [px as f64 + 0.5, py as f64 + 0.5];
                    let w: Vec<f64> = (0..3)
                        .map(|k| {
                            let (a, b) = (s[(k + 1) % 3], s[(k + 2) % 3]);
                            ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) / area
                        })
                        .collect();
                    if w.iter().any(|&x| x < 0.0) {
                        continue;
                    }
                    let z = w[0] * q[0].z + w[1] * q[1].z + w[2] * q[2].z;
                    let k = py * width + px;
                    if z > r.depth[k] {
                        r.depth[k] = z;
                        r.shade[k] = shade;
                    }
                }
            }
        }
        r
    }

    /// Raster exactly covering the projection of the bounding box on the `view` plane.
    fn silhouette(
        mesh: &TriMesh,
        rot: &Matrix3<f64>,
        mm_per_px: f64,
    ) -> (Raster, [f64; 2], [f64; 2]) {
        let proj: Vec<Vector3<f64>> = mesh.vertices.iter().map(|p| rot * p.coords).collect();
        let lo = [0, 1].map(|k| proj.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min));
        let hi = [0, 1].map(|k| proj.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max));
        let size = [0, 1].map(|k| ((hi[k] - lo[k]) / mm_per_px).ceil() as usize);
        let centre = [0, 1].map(|k| lo[k] + 0.5 * size[k] as f64 * mm_per_px);
        (rasterize(mesh, rot, centre, mm_per_px, size), lo, hi)
    }

    // --- tests -----------------------------------------------------------------------------

    #[test]
    fn components_validate_with_about_5000_triangles() {
        for (name, mesh) in [("femoral", femur()), ("tibial", tibia())] {
            let r = mesh.validate(name).expect("a valid implant mesh");
            println!("{name}: {r:?}");
            assert!(
                (4000..=6000).contains(&r.triangles),
                "{name}: {} triangles",
                r.triangles
            );
        }
    }

    #[test]
    fn benchmark_detail_gives_about_15000_femoral_triangles() {
        let m = femoral_component(Detail::BENCHMARK);
        let r = m.validate("femoral (benchmark)").expect("valid");
        println!("benchmark femoral: {r:?}");
        assert!((12_000..=18_000).contains(&r.triangles), "{}", r.triangles);
        assert!(edge_multiplicities_are_two(&m));
        assert!(intersecting_pairs(&m).is_empty());
    }

    #[test]
    fn detail_scales_the_triangle_count_and_survives_odd_scales() {
        let n = |s: f64| femoral_component(Detail { scale: s }).triangles.len();
        let (lo, mid) = (n(0.3), n(1.0));
        assert!(lo < mid && (mid as f64 / lo as f64) > 2.0, "{lo} vs {mid}");
        assert_eq!(n(f64::NAN), mid);
        for s in [0.0, -5.0, 0.5] {
            for m in [
                femoral_component(Detail { scale: s }),
                tibial_component(Detail { scale: s }),
            ] {
                m.validate("coarse").expect("valid at any scale");
                assert!(edge_multiplicities_are_two(&m));
                assert!(intersecting_pairs(&m).is_empty(), "scale {s}");
            }
        }
    }

    #[test]
    fn extents_are_those_of_real_components_and_origins_as_documented() {
        let f = femur().validate("femoral").expect("valid");
        let [ml, ap, si] = f.extent_mm;
        println!(
            "femoral extent {:?}, volume {:.0} mm³",
            f.extent_mm, f.volume_mm3
        );
        assert!((66.0..=74.0).contains(&ml), "femoral ML {ml}");
        assert!((58.0..=70.0).contains(&ap), "femoral AP {ap}");
        assert!((45.0..=62.0).contains(&si), "femoral SI {si}");
        let t = tibia().validate("tibial").expect("valid");
        let [ml, ap, si] = t.extent_mm;
        println!(
            "tibial extent {:?}, volume {:.0} mm³",
            t.extent_mm, t.volume_mm3
        );
        assert!((66.0..=74.0).contains(&ml), "tibial ML {ml}");
        assert!((40.0..=50.0).contains(&ap), "tibial AP {ap}");
        assert!((40.0..=55.0).contains(&si), "tibial SI {si}");
        // Origins as documented: femoral near its box centre in X/Y with the distal surface at
        // −4.5 mm; tibial platform at Z = 0, centred in X/Y.
        let (lo, hi) = femur().bounding_box();
        assert!((lo.x + hi.x).abs() < 1.0 && (lo.y + hi.y).abs() < 1.0);
        assert!(
            (lo.z + 0.5 * DISTAL_CUT_Z_MM).abs() < 0.05,
            "distal surface at {}",
            lo.z
        );
        let (lo, hi) = tibia().bounding_box();
        assert!((lo.x + hi.x).abs() < 0.1 && (lo.y + hi.y).abs() < 0.1);
        assert!((hi.z - RIM_HEIGHT_MM).abs() < 1e-9);
    }

    #[test]
    fn volumes_are_those_of_the_designed_solids() {
        // Femoral: integrate the station profiles' areas across ML (Simpson per span, exact for
        // the linear interpolation between stations) and add the two pegs.
        let lay = FemoralLayout::new(Detail::default());
        let p = &lay.profile;
        let sub: Vec<usize> = (p.flange_start..=p.flange_end).collect();
        let area = |x: f64, span: Span| {
            let pts = p.at(x);
            match span {
                Span::Condyle => triangulate::signed_area(&pts),
                Span::Slab => {
                    triangulate::signed_area(&sub.iter().map(|&i| pts[i]).collect::<Vec<_>>())
                }
            }
        };
        let mid = |x0: f64, x1: f64, span: Span| {
            let (a, b) = (p.at(x0), p.at(x1));
            let avg: Vec<P2> = a
                .iter()
                .zip(&b)
                .map(|(u, v)| [0.5 * (u[0] + v[0]), 0.5 * (u[1] + v[1])])
                .collect();
            match span {
                Span::Condyle => triangulate::signed_area(&avg),
                Span::Slab => {
                    triangulate::signed_area(&sub.iter().map(|&i| avg[i]).collect::<Vec<_>>())
                }
            }
        };
        let mut want = 0.0;
        for (s, &span) in lay.spans.iter().enumerate() {
            let (x0, x1) = (lay.xs[s], lay.xs[s + 1]);
            want += (x1 - x0) * (area(x0, span) + 4.0 * mid(x0, x1, span) + area(x1, span)) / 6.0;
        }
        let n = lay.n_peg as f64;
        let ngon = |r: f64| 0.5 * n * r * r * (std::f64::consts::TAU / n).sin();
        let (r, c) = (PEG_RADIUS_MM, PEG_TIP_CHAMFER_MM);
        let frustum = c / 3.0 * (ngon(r) + (ngon(r) * ngon(r - c)).sqrt() + ngon(r - c));
        want += 2.0 * (ngon(r) * (PEG_HEIGHT_MM - c) + frustum);
        let got = femur().signed_volume();
        println!("femoral volume {got:.0} mm³, designed {want:.0} mm³");
        assert!((got - want).abs() < 0.005 * want, "{got} vs {want}");
        // Plausibility: a 4–7 mm mean-thickness shell over the ~7,500 mm² articular surface of
        // a 70 mm component (9 mm distal, 8 mm posterior, 6–7 mm flange, thinned at the edges).
        assert!((30_000.0..50_000.0).contains(&got), "femoral volume {got}");

        // Tibial: plate ≈ outline area × thickness (+ the rim), stem ≈ tapered cylinder + fins
        // + hemispherical tip; within 10 % of that estimate, and 15–22 cm³ in absolute terms.
        let outline: Vec<P2> = (0..720)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / 720.0;
                let r = tray_radius_mm(a);
                [r * a.cos(), r * a.sin()]
            })
            .collect();
        let plate = triangulate::signed_area(&outline) * PLATE_THICKNESS_MM;
        let rim = polyline_length(&outline) * RIM_WIDTH_MM * RIM_HEIGHT_MM;
        let (r0, r1) = (STEM_TOP_RADIUS_MM, STEM_BOTTOM_RADIUS_MM);
        let stem = std::f64::consts::PI * STEM_TAPER_LENGTH_MM / 3.0
            * (r0 * r0 + r0 * r1 + r1 * r1)
            + 2.0 / 3.0 * std::f64::consts::PI * r1.powi(3);
        let fins = 2.0 * 0.5 * FIN_REACH_MM * FIN_DEPTH_MM * 3.0;
        let estimate = plate + rim + stem + fins;
        let got = tibia().signed_volume();
        println!("tibial volume {got:.0} mm³, estimate {estimate:.0} mm³");
        assert!(
            (got - estimate).abs() < 0.1 * estimate,
            "{got} vs {estimate}"
        );
        assert!((15_000.0..22_000.0).contains(&got), "tibial volume {got}");
    }

    fn edge_multiplicities_are_two(mesh: &TriMesh) -> bool {
        let mut count: HashMap<(u32, u32), usize> = HashMap::new();
        for t in &mesh.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *count.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        count.values().all(|&c| c == 2)
    }

    #[test]
    fn meshes_are_manifold_without_self_intersections() {
        for (name, mesh) in [("femoral", femur()), ("tibial", tibia())] {
            assert!(
                edge_multiplicities_are_two(mesh),
                "{name}: an edge without exactly two triangles"
            );
            let hits = intersecting_pairs(mesh);
            assert!(
                hits.is_empty(),
                "{name}: {} intersecting triangle pairs, e.g. {:?}",
                hits.len(),
                &hits[..hits.len().min(5)]
            );
        }
    }

    #[test]
    fn the_intersection_check_finds_a_buried_shell() {
        // Guard against a vacuous check: two overlapping spheres must be reported.
        let a = crate::model::test_meshes::uv_sphere(10.0, 8, 16);
        let mut b = a.clone();
        for v in &mut b.vertices {
            v.x += 7.0;
        }
        let n = a.vertices.len() as u32;
        let mut both = a;
        both.vertices.extend(b.vertices);
        both.triangles
            .extend(b.triangles.iter().map(|t| t.map(|i| i + n)));
        assert!(!intersecting_pairs(&both).is_empty());
    }

    #[test]
    fn ray_parity_is_the_same_along_x_y_and_z() {
        let mut rng = Rng::seed_from_u64(2004);
        for (name, mesh) in [("femoral", femur()), ("tibial", tibia())] {
            let (lo, hi) = mesh.bounding_box();
            let n = 400;
            let mut inside = 0usize;
            for _ in 0..n {
                let p = P3::new(
                    rng.uniform_range(lo.x - 1.0, hi.x + 1.0),
                    rng.uniform_range(lo.y - 1.0, hi.y + 1.0),
                    rng.uniform_range(lo.z - 1.0, hi.z + 1.0),
                );
                let par: Vec<usize> = [Vector3::x(), Vector3::y(), Vector3::z()]
                    .iter()
                    .map(|d| crossings(mesh, &p, d) % 2)
                    .collect();
                assert!(
                    par[0] == par[1] && par[1] == par[2],
                    "{name}: parities {par:?} at {p:?}"
                );
                inside += par[0];
            }
            // The inside fraction must also estimate the enclosed volume: overlapping closed
            // shells keep the parities consistent but count their overlap twice in the volume.
            let box_vol = (hi.x - lo.x + 2.0) * (hi.y - lo.y + 2.0) * (hi.z - lo.z + 2.0);
            let frac = inside as f64 / n as f64;
            let want = mesh.signed_volume() / box_vol;
            let sigma = (want * (1.0 - want) / n as f64).sqrt();
            assert!(
                (frac - want).abs() < 4.0 * sigma,
                "{name}: inside fraction {frac} vs {want}"
            );
        }
    }

    #[test]
    fn femoral_lateral_silhouette_is_a_j_and_the_notch_is_open() {
        let m = femur();
        let lateral = view(Vector3::x(), Vector3::z());
        let res = 0.25;
        let (r, lo, hi) = silhouette(m, &lateral, res);
        let covered = r.depth.iter().filter(|d| d.is_finite()).count() as f64 * res * res;
        let fill = covered / ((hi[0] - lo[0]) * (hi[1] - lo[1]));
        println!("lateral silhouette fills {fill:.3} of its box");
        assert!((0.2..0.45).contains(&fill), "fill {fill}");
        // Hollow where the bone is, solid behind (posterior condyle), in front (flange) and below.
        let at = |y: f64, z: f64| {
            let px = ((y - lo[0]) / res) as usize;
            let py = r.height - 1 - ((z - lo[1]) / res) as usize;
            r.depth[py * r.width + px].is_finite()
        };
        assert!(!at(0.0, 20.0), "the bone box region is covered");
        assert!(at(lo[0] + 3.0, 15.0), "no posterior condyle");
        assert!(at(hi[0] - 3.0, 30.0), "no anterior flange");
        assert!(at(0.0, -3.0), "no distal condyle");
        assert!(
            !at(lo[0] + 3.0, hi[1] - 3.0),
            "posterior condyles as high as the flange"
        );

        // Rays along Y through the notch miss at the distal level (between the distal
        // articular surface, Z = −4.5, and the distal cut, Z = +4.5); through the condyles they
        // hit.
        for z in [-3.0, 0.013, 3.0] {
            let ray = |x: f64| crossings(m, &P3::new(x, -100.0, z), &Vector3::y());
            assert_eq!(ray(0.0), 0, "the intercondylar notch is closed at z = {z}");
            assert!(ray(25.3) > 0 && ray(-25.3) > 0, "no condyles at z = {z}");
        }
        // The flange bridges the notch higher up.
        assert!(crossings(m, &P3::new(0.0, -100.0, 30.0), &Vector3::y()) > 0);
    }

    #[test]
    fn femoral_condyles_are_rounded_in_the_coronal_plane() {
        // First surface met by a ray going up through the distal condyle at its lowest point's
        // AP position: lowest in the middle of a condyle, well higher toward its edges.
        let bottom = |x: f64| {
            let o = P3::new(x, 0.013, -50.0);
            let t = ray_hits(femur(), &o, &Vector3::z())
                .into_iter()
                .fold(f64::INFINITY, f64::min);
            o.z + t
        };
        for side in [-1.0, 1.0] {
            let (mid, inner, outer) = (
                bottom(side * 22.5),
                bottom(side * 10.5),
                bottom(side * 34.5),
            );
            println!(
                "distal surface z: middle {mid:.2}, inner edge {inner:.2}, outer edge {outer:.2}"
            );
            assert!((mid + 0.5 * DISTAL_CUT_Z_MM).abs() < 0.1, "middle at {mid}");
            assert!(
                inner - mid > 3.0 && outer - mid > 3.0,
                "{inner} {mid} {outer}"
            );
        }
    }

    #[test]
    fn tibial_keel_fins_taper_with_depth() {
        let t = tibia();
        let across = |x: f64, z: f64| crossings(t, &P3::new(x, -100.0, z), &Vector3::y());
        let below_plate = -PLATE_THICKNESS_MM - 3.0;
        assert!(
            across(15.0, below_plate) > 0 && across(-15.0, below_plate) > 0,
            "no fins"
        );
        assert_eq!(across(15.0, below_plate - 17.0), 0, "fins do not taper");
        assert!(
            across(0.3, -PLATE_THICKNESS_MM - 38.0) > 0,
            "stem too short"
        );
        assert_eq!(across(9.0, -PLATE_THICKNESS_MM - 30.0), 0, "stem too wide");
        assert_eq!(across(0.3, -PLATE_THICKNESS_MM - 41.0), 0, "stem too long");
    }

    /// Renders `meshes` (rows) in `views` (columns) into a PNG at `path`.
    fn write_views(
        meshes: &[&TriMesh],
        views: &[Matrix3<f64>],
        panel: usize,
        mm_per_px: f64,
        path: &str,
    ) {
        let mut img = image::RgbImage::from_pixel(
            (panel * views.len()) as u32,
            (panel * meshes.len()) as u32,
            image::Rgb([255, 255, 255]),
        );
        for (row, mesh) in meshes.iter().enumerate() {
            let (lo, hi) = mesh.bounding_box();
            let c = nalgebra::center(&lo, &hi);
            for (col, rot) in views.iter().enumerate() {
                let cc = rot * c.coords;
                let r = rasterize(mesh, rot, [cc.x, cc.y], mm_per_px, [panel, panel]);
                for y in 0..panel {
                    for x in 0..panel {
                        let k = y * panel + x;
                        let (px, py) = ((col * panel + x) as u32, (row * panel + y) as u32);
                        if r.depth[k].is_finite() {
                            let s = r.shade[k];
                            let rgb = [60.0 + 180.0 * s, 70.0 + 170.0 * s, 90.0 + 160.0 * s];
                            img.put_pixel(px, py, image::Rgb(rgb.map(|c| c as u8)));
                        } else if x == 0 || y == 0 {
                            img.put_pixel(px, py, image::Rgb([200, 200, 200]));
                        }
                    }
                }
            }
        }
        img.save(path).expect("writable output path");
    }

    /// Shaded orthographic views of both components (rows: femoral, tibial; columns: lateral
    /// from +X, AP from the front, from above, from below, antero-lateral and postero-lateral
    /// obliques) for looking at the shapes: `cargo test --lib parametric -- --ignored`.
    #[test]
    #[ignore]
    fn write_preview_png() {
        let views = [
            view(Vector3::x(), Vector3::z()),
            view(Vector3::y(), Vector3::z()),
            view(Vector3::z(), Vector3::y()),
            view(-Vector3::z(), Vector3::y()),
            view(Vector3::new(1.0, 1.3, 0.9), Vector3::z()),
            view(Vector3::new(0.8, -1.2, -0.7), Vector3::z()),
        ];
        write_views(
            &[femur(), tibia()],
            &views,
            280,
            1.0 / 3.0,
            "/tmp/parametric_preview.png",
        );
    }

    /// Larger obliques of both components at `/tmp/parametric_closeup.png`.
    #[test]
    #[ignore]
    fn write_closeup_png() {
        let views = [
            view(Vector3::new(1.0, 1.3, 0.9), Vector3::z()),
            view(Vector3::new(-0.5, -1.2, -0.9), Vector3::z()),
        ];
        write_views(
            &[femur(), tibia()],
            &views,
            500,
            1.0 / 6.0,
            "/tmp/parametric_closeup.png",
        );
    }
}
