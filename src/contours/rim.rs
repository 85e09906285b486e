//! Model-based correction of where the detector puts an edge that is not a straight, sharp
//! step on a flat background: the rim profile, the curvature of the silhouette
//! ([`curvature_offset_px`]) and the slope of the tissue behind it ([`BackgroundSlope`]).
//! Each moves the LoG zero crossing by a fraction of a pixel in a pattern that scales the
//! silhouette, which the weakly observed depth absorbs; together they took the femoral depth
//! bias on the synthetic rise from +0.5 mm to +0.07 mm (without distortion).
//!
//! The LoG zero crossing (Sec. II-C) lies where the blurred transmission changes fastest. On
//! an opaque edge that is the geometric silhouette, but at a rounded rim the metal path is
//! short near the silhouette, so the transmission falls gradually and its steepest point lies
//! inside: measured −0.16 px on the CoCr femoral component and −0.31 px (up to several pixels at
//! the stem tip) on the titanium tray. Registration then fits a model that is too small, which
//! the weakly observed depth absorbs (a tibial depth bias of several mm).
//!
//! The correction predicts the offset from the *predicted* pose, never the truth: for a point
//! of the predicted silhouette, the exact metal path length `L(s)` through the mesh is sampled
//! along its outward normal, the 1-D transmission `exp(−μ·L(s))` (the tissue behind it is
//! smooth on this scale and cancels) is blurred by the imaging system and the detector's
//! Gaussian together, and the steepest point of that profile — the 1-D LoG zero crossing — is
//! the expected edge position `δ` relative to the silhouette. A detected point is moved by `−δ`
//! along the normal of its nearest predicted point. The attenuation `μ` is the material's
//! (settable per component: CoCr, titanium) and the blur the system's (settable, or the
//! synthetic world's); both describe the imaging chain, not the frame being measured.
//!
//! Opt-in ([`crate::contours::detect::DetectorParams::profile_fit`]): rather than moving the
//! zero crossing by `−δ`, the same traced profile, blurred by the system only
//! ([`EdgeProfile`]), is fitted to the frame across the point ([`fit_edge_offset_px`]). It
//! locates the points better, but the tracked tibial depth is worse with it (README).

use nalgebra::{Point2, Point3, Vector2, Vector3};

use crate::contours::ContourPoint;
use crate::imaging::Fluoroscope;
use crate::model::TriMesh;
use crate::pose::Pose;
use crate::rounding::floor;

/// Side of the image tiles the projected triangles are binned into (pixels).
const TILE_PX: f64 = 4.0;
/// Sample spacing of the path-length profile along the normal (pixels).
const STEP_PX: f64 = 0.25;
/// Half-length of the profile (pixels): the blur's reach plus the largest offset expected.
const HALF_LENGTH_PX: f64 = 12.0;
/// How far (pixels) a triangle's box must lie from a run of points for the tracer to skip
/// the triangle: the exact test's rounding is ~1e-12 px² in edge-function units, i.e. under
/// 1e-9 px from the triangle for an edge of ≥ 1e-3 px (an edge function is distance × edge
/// length), so a point this far outside its box is outside it by the exact test too.
const BOX_SLACK_PX: f64 = 1e-3;

/// A triangle as the path-length tracer uses it: the ray through a pixel hits it exactly when
/// the pixel lies in its projection (a pinhole maps the triangle onto the image), and then at
/// distance `k / (n·d)` along the unit ray direction `d`.
struct ProjectedTriangle {
    /// Projected vertices (pixels).
    a: Point2<f64>,
    b: Point2<f64>,
    c: Point2<f64>,
    /// Outward (unnormalised) normal in the camera frame and `n·vertex`.
    n: Vector3<f64>,
    k: f64,
    /// The projection's box `[x_min, x_max, y_min, y_max]` (pixels).
    bbox_px: [f64; 4],
}

/// Exact metal path lengths along the rays through image points, for one mesh at one pose.
pub struct PathLengths {
    /// Per triangle: its projection (pixels) and its plane in the camera frame.
    triangles: Vec<ProjectedTriangle>,
    origin: Point2<f64>,
    tiles_x: usize,
    tiles_y: usize,
    start: Vec<u32>,
    index: Vec<u32>,
    scope: Fluoroscope,
}

impl PathLengths {
    /// Projects and bins the triangles; `None` if a vertex does not project (behind the focus).
    pub fn new(mesh: &TriMesh, camera_from_model: &Pose, scope: &Fluoroscope) -> Option<Self> {
        let cam: Vec<Point3<f64>> = mesh
            .vertices
            .iter()
            .map(|v| camera_from_model * v)
            .collect();
        let px: Vec<Point2<f64>> = cam
            .iter()
            .map(|v| scope.project_to_pixel(v))
            .collect::<Option<_>>()?;
        let (mut lo, mut hi) = (
            Point2::new(f64::INFINITY, f64::INFINITY),
            Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
        );
        for p in &px {
            lo = Point2::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = Point2::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        if !(lo.x.is_finite() && hi.x.is_finite() && lo.y.is_finite() && hi.y.is_finite()) {
            return None;
        }
        let tiles_x = (((hi.x - lo.x) / TILE_PX).floor() as usize + 1).min(4096);
        let tiles_y = (((hi.y - lo.y) / TILE_PX).floor() as usize + 1).min(4096);
        let tile_range = |a: f64, b: f64, origin: f64, n: usize| {
            let t0 = ((floor((a - origin) / TILE_PX).max(0.0) as usize).min(n - 1)) as u32;
            let t1 = ((floor((b - origin) / TILE_PX).max(0.0) as usize).min(n - 1)) as u32;
            [t0, t1]
        };
        let triangles: Vec<ProjectedTriangle> = mesh
            .triangles
            .iter()
            .map(|t| {
                let [ia, ib, ic] = t.map(|k| k as usize);
                let n = (cam[ib] - cam[ia]).cross(&(cam[ic] - cam[ia]));
                let (a, b, c) = (px[ia], px[ib], px[ic]);
                ProjectedTriangle {
                    a,
                    b,
                    c,
                    n,
                    k: n.dot(&cam[ia].coords),
                    bbox_px: [
                        a.x.min(b.x).min(c.x),
                        a.x.max(b.x).max(c.x),
                        a.y.min(b.y).min(c.y),
                        a.y.max(b.y).max(c.y),
                    ],
                }
            })
            .collect();
        // Per triangle, the tiles its box covers: columns, then rows (inclusive).
        let ranges: Vec<[u32; 4]> = triangles
            .iter()
            .map(|t| {
                let [u0, u1, v0, v1] = t.bbox_px;
                let [x0, x1] = tile_range(u0, u1, lo.x, tiles_x);
                let [y0, y1] = tile_range(v0, v1, lo.y, tiles_y);
                [x0, x1, y0, y1]
            })
            .collect();
        let mut count = vec![0u32; tiles_x * tiles_y + 1];
        for &[x0, x1, y0, y1] in &ranges {
            for ty in y0 as usize..=y1 as usize {
                let row = ty * tiles_x + 1;
                for c in &mut count[row + x0 as usize..=row + x1 as usize] {
                    *c += 1;
                }
            }
        }
        for k in 1..count.len() {
            count[k] += count[k - 1];
        }
        let mut fill = count.clone();
        let mut index = vec![0u32; count[count.len() - 1] as usize];
        for (t, &[x0, x1, y0, y1]) in ranges.iter().enumerate() {
            for ty in y0 as usize..=y1 as usize {
                for c in ty * tiles_x + x0 as usize..=ty * tiles_x + x1 as usize {
                    index[fill[c] as usize] = t as u32;
                    fill[c] += 1;
                }
            }
        }
        Some(Self {
            triangles,
            origin: lo,
            tiles_x,
            tiles_y,
            start: count,
            index,
            scope: *scope,
        })
    }

    /// Length (mm) of the ray through `pixel` inside the mesh. A ray through an edge or a
    /// vertex would count a crossing twice; such a ray (entries ≠ exits) is nudged by a
    /// thousandth of a pixel and traced again.
    pub fn length_mm(&self, pixel: &Point2<f64>) -> f64 {
        for k in 0..4 {
            let p = pixel + Vector2::new(1e-3 * k as f64, 7e-4 * k as f64);
            if let Some(l) = self.trace(&p) {
                return l;
            }
        }
        0.0
    }

    /// [`length_mm`](Self::length_mm) at the points `pixel + s·n` of the ascending offsets
    /// `s_px`, the same values to the bit, tile by tile along the line: the points in one tile
    /// are a run, and each triangle of the tile is clipped to the offsets it can cover before
    /// the points in it are tested, where a point at a time tested every triangle of its tile
    /// (half of a prediction's preparation; ~20 of a profile's ~30 points lie within 5 px of
    /// the silhouette, 0.25 px apart). Each point sums its tile's triangles in the order
    /// [`length_mm`](Self::length_mm) does.
    pub fn lengths_along(&self, pixel: &Point2<f64>, n: &Vector2<f64>, s_px: &[f64]) -> Vec<f64> {
        let points: Vec<Point2<f64>> = s_px.iter().map(|&s| pixel + s * n).collect();
        let tiles: Vec<Option<usize>> = points.iter().map(|p| self.tile_of(p)).collect();
        let directions: Vec<Vector3<f64>> = points.iter().map(|p| self.ray_of(p)).collect();
        let mut lengths = vec![0.0; points.len()];
        debug_assert!(s_px.is_sorted(), "offsets not ascending");
        let mut first = 0;
        while first < points.len() {
            // Not a binary search: points outside the tiles come before and after the run.
            let end = tiles[first..]
                .iter()
                .position(|t| *t != tiles[first])
                .map_or(points.len(), |run| first + run);
            if let Some(c) = tiles[first] {
                let run = first..end;
                let mut sums = vec![(0.0f64, 0i32); run.len()];
                // A triangle whose box lies clear of the run's cannot hold any of its points
                // (by far more than the exact test's rounding).
                let (x0, x1, y0, y1) = points[run.clone()].iter().fold(
                    (
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                    ),
                    |(x0, x1, y0, y1), p| (x0.min(p.x), x1.max(p.x), y0.min(p.y), y1.max(p.y)),
                );
                let (x0, x1, y0, y1) = (
                    x0 - BOX_SLACK_PX,
                    x1 + BOX_SLACK_PX,
                    y0 - BOX_SLACK_PX,
                    y1 + BOX_SLACK_PX,
                );
                for &t in &self.index[self.start[c] as usize..self.start[c + 1] as usize] {
                    let tri = &self.triangles[t as usize];
                    let [u0, u1, v0, v1] = tri.bbox_px;
                    if u1 < x0 || u0 > x1 || v1 < y0 || v0 > y1 {
                        continue;
                    }
                    let within = if run.len() > 2 {
                        let Some((lo, hi)) = covered_offsets(tri, pixel, n) else {
                            continue;
                        };
                        let s = &s_px[run.clone()];
                        s.partition_point(|&s| s < lo)..s.partition_point(|&s| s <= hi)
                    } else {
                        0..run.len()
                    };
                    for i in within {
                        let k = first + i;
                        if let Some(signed) = crossing(tri, &points[k], &directions[k]) {
                            let (length, balance) = &mut sums[i];
                            *length += signed;
                            *balance += if signed > 0.0 { 1 } else { -1 };
                        }
                    }
                }
                for (i, (length, balance)) in sums.into_iter().enumerate() {
                    lengths[first + i] = if balance == 0 && length >= -1e-6 {
                        length.max(0.0)
                    } else {
                        self.length_mm(&points[first + i])
                    };
                }
            }
            first = end;
        }
        lengths
    }

    /// The tile `pixel` lies in, `None` outside the tiles (no triangle there).
    fn tile_of(&self, pixel: &Point2<f64>) -> Option<usize> {
        let tx = floor((pixel.x - self.origin.x) / TILE_PX);
        let ty = floor((pixel.y - self.origin.y) / TILE_PX);
        if tx < 0.0 || ty < 0.0 || tx >= self.tiles_x as f64 || ty >= self.tiles_y as f64 {
            return None;
        }
        Some(ty as usize * self.tiles_x + tx as usize)
    }

    /// The unit direction of the ray through `pixel`.
    fn ray_of(&self, pixel: &Point2<f64>) -> Vector3<f64> {
        self.scope
            .ray_direction(&self.scope.pixel_to_image_mm(pixel))
            .into_inner()
    }

    fn trace(&self, pixel: &Point2<f64>) -> Option<f64> {
        let Some(c) = self.tile_of(pixel) else {
            return Some(0.0);
        };
        let d = self.ray_of(pixel);
        let (mut length, mut balance) = (0.0, 0i32);
        for &t in &self.index[self.start[c] as usize..self.start[c + 1] as usize] {
            if let Some(signed) = crossing(&self.triangles[t as usize], pixel, &d) {
                length += signed;
                balance += if signed > 0.0 { 1 } else { -1 };
            }
        }
        (balance == 0 && length >= -1e-6).then_some(length.max(0.0))
    }
}

/// Where the ray through `pixel` (unit direction `d`) crosses `tri`: its distance from the
/// focus, + where the ray leaves the mesh (outward normal along the ray), − where it enters;
/// `None` if it misses (the test is inclusive: an edge belongs to both its triangles) or runs
/// along the plane.
fn crossing(tri: &ProjectedTriangle, pixel: &Point2<f64>, d: &Vector3<f64>) -> Option<f64> {
    let edge = |p: &Point2<f64>, q: &Point2<f64>| {
        (q.x - p.x) * (pixel.y - p.y) - (q.y - p.y) * (pixel.x - p.x)
    };
    let (e0, e1, e2) = (
        edge(&tri.a, &tri.b),
        edge(&tri.b, &tri.c),
        edge(&tri.c, &tri.a),
    );
    let inside = (e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0) || (e0 <= 0.0 && e1 <= 0.0 && e2 <= 0.0);
    if !inside {
        return None;
    }
    let nd = tri.n.dot(d);
    if nd.abs() < 1e-12 {
        return None;
    }
    let dist = tri.k / nd;
    if dist <= 0.0 {
        return None;
    }
    Some(if nd > 0.0 { dist } else { -dist })
}

/// The offsets `s` (pixels) at which `pixel + s·n` may lie in `tri`'s projection: where all
/// three edge functions, linear in `s`, share a sign within a tolerance, so that the exact
/// test ([`crossing`]) decides at the ends; `None` if nowhere.
fn covered_offsets(
    tri: &ProjectedTriangle,
    pixel: &Point2<f64>,
    n: &Vector2<f64>,
) -> Option<(f64, f64)> {
    // In the edge functions' units (px²): the linear form and the direct one differ by
    // rounding, ~1e-12 px² for edges and offsets of hundreds of pixels; far above that, and
    // far below what moves an interval by a sample (0.25 px times an edge of ≥ 1e-3 px).
    const TOLERANCE_PX2: f64 = 1e-7;
    let edges = [(tri.a, tri.b), (tri.b, tri.c), (tri.c, tri.a)];
    let mut hull: Option<(f64, f64)> = None;
    for sign in [1.0, -1.0] {
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        for (p, q) in &edges {
            let (ax, ay) = (q.x - p.x, q.y - p.y);
            // sign · edge(pixel + s·n) = at0 + slope·s ≥ −TOLERANCE_PX2.
            let at0 = sign * (ax * (pixel.y - p.y) - ay * (pixel.x - p.x));
            let slope = sign * (ax * n.y - ay * n.x);
            let bound = (-TOLERANCE_PX2 - at0) / slope;
            if slope > 0.0 {
                lo = lo.max(bound);
            } else if slope < 0.0 {
                hi = hi.min(bound);
            } else if at0 < -TOLERANCE_PX2 {
                hi = f64::NEG_INFINITY;
            }
        }
        if lo <= hi {
            hull = Some(hull.map_or((lo, hi), |(a, b)| (a.min(lo), b.max(hi))));
        }
    }
    hull
}

/// The imaging chain's part of the edge model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeModel {
    /// Linear attenuation of the component's material (mm⁻¹).
    pub mu_per_mm: f64,
    /// Gaussian σ of the system blur (focal-spot penumbra ⊕ detector), pixels.
    pub blur_px: f64,
    /// σ of the detector's LoG Gaussian, pixels.
    pub log_sigma_px: f64,
}

/// Offset (pixels) from the silhouette point of profile sample `k`: half-step offsets, so a
/// step edge at s = 0 falls between two samples and its blurred gradient peaks exactly at 0 by
/// symmetry.
fn s_of(k: usize) -> f64 {
    -HALF_LENGTH_PX + (k as f64 + 0.5) * STEP_PX
}

/// Number of profile samples.
fn profile_len() -> usize {
    (2.0 * HALF_LENGTH_PX / STEP_PX).round() as usize
}

/// The profile samples whose path lengths are traced ([`transmission_along`]): finely (every
/// sample) from 4 px inside to 1 px outside, where the rim's square-root profile lives, and
/// every eighth sample (2 px) beyond, where the path changes slowly; linear in between. A
/// quarter of the rays of a uniform trace; every fourth sample beyond gave the same offsets to
/// 0.001 px on the synthetic rise.
#[derive(Debug, Clone)]
struct TracedSamples {
    /// Their indices, ascending.
    at: Vec<usize>,
    /// Their offsets ([`s_of`]).
    s_px: Vec<f64>,
}

impl TracedSamples {
    fn new() -> Self {
        let count = profile_len();
        let fine = |k: usize| (-4.0..=1.0).contains(&s_of(k));
        let at: Vec<usize> = (0..count)
            .filter(|&k| fine(k) || k % 8 == 0 || k + 1 == count)
            .collect();
        let s_px = at.iter().map(|&k| s_of(k)).collect();
        Self { at, s_px }
    }
}

/// The metal's transmission `exp(−μ·L(s))` along the normal `n` (unit) of silhouette point
/// `pixel`, at the offsets [`s_of`].
fn transmission_along(
    lengths: &PathLengths,
    pixel: &Point2<f64>,
    n: &Vector2<f64>,
    mu_per_mm: f64,
    traced_at: &TracedSamples,
) -> Vec<f64> {
    let count = profile_len();
    let traced: Vec<(usize, f64)> = traced_at
        .at
        .iter()
        .copied()
        .zip(lengths.lengths_along(pixel, n, &traced_at.s_px))
        .collect();
    let mut path = vec![0.0; count];
    for pair in traced.windows(2) {
        let ((k0, l0), (k1, l1)) = (pair[0], pair[1]);
        for (k, value) in path.iter_mut().enumerate().take(k1 + 1).skip(k0) {
            *value = l0 + (l1 - l0) * (k - k0) as f64 / (k1 - k0) as f64;
        }
    }
    // Beyond the rim the path is empty and the transmission exactly 1: half the samples,
    // without their `exp`.
    path.iter()
        .map(|&l| {
            if l == 0.0 {
                1.0
            } else {
                (-mu_per_mm * l).exp()
            }
        })
        .collect()
}

/// A Gaussian over the profile's samples, normalised by its sum.
#[derive(Debug, Clone)]
struct SampleKernel {
    taps: Vec<f64>,
    sum: f64,
    reach: usize,
}

impl SampleKernel {
    fn new(sigma_px: f64) -> Self {
        let sigma = (sigma_px / STEP_PX).max(1e-3);
        let reach = (3.0 * sigma).ceil() as usize;
        let taps: Vec<f64> = (-(reach as i64)..=reach as i64)
            .map(|i| (-0.5 * (i as f64 / sigma).powi(2)).exp())
            .collect();
        let sum = taps.iter().sum();
        Self { taps, sum, reach }
    }

    /// `profile` blurred, held at its end values beyond them, so that every output is a
    /// plain dot product (four running sums: the convolution was half of the rim offsets'
    /// time); only the samples `within` (the others 0), each its own dot product.
    fn blurred_within(&self, profile: &[f64], within: std::ops::Range<usize>) -> Vec<f64> {
        let (count, reach) = (profile.len(), self.reach);
        let padded: Vec<f64> = (0..count + 2 * reach)
            .map(|k| profile[k.saturating_sub(reach).min(count - 1)])
            .collect();
        (0..count)
            .map(|k| {
                if within.contains(&k) {
                    dot4(&self.taps, &padded[k..k + self.taps.len()]) / self.sum
                } else {
                    0.0
                }
            })
            .collect()
    }
}

/// The rim offsets and edge profiles of one [`EdgeModel`], its Gaussians made once: a
/// prediction's preparation traces ~200 profiles with the same model (making its kernels
/// for each profile was 4 % of the offsets' instructions).
#[derive(Debug, Clone)]
pub struct EdgeTracer {
    model: EdgeModel,
    /// The system blur and the LoG's Gaussian together ([`zero_crossing_offset_px`]).
    crossing: SampleKernel,
    /// The system blur and the sampling with each of [`ADDED_BLUR_PX2`] added.
    levels: [SampleKernel; 3],
    traced: TracedSamples,
}

impl EdgeTracer {
    /// The tracer of `model`.
    pub fn new(model: &EdgeModel) -> Self {
        let variance_px2 = model.blur_px * model.blur_px + SAMPLING_VARIANCE_PX2;
        Self {
            model: *model,
            crossing: SampleKernel::new(model.blur_px.hypot(model.log_sigma_px)),
            levels: ADDED_BLUR_PX2.map(|added| SampleKernel::new((variance_px2 + added).sqrt())),
            traced: TracedSamples::new(),
        }
    }

    /// Expected position (pixels along `normal_px`, + outward) of the detected edge relative
    /// to the silhouette point `pixel`, or `None` when the profile has no edge near it.
    pub fn edge_offset_px(
        &self,
        lengths: &PathLengths,
        pixel: &Point2<f64>,
        normal_px: &Vector2<f64>,
    ) -> Option<f64> {
        let transmission = self.transmission(lengths, pixel, normal_px)?;
        zero_crossing_offset_px(&transmission, &self.crossing)
    }

    /// [`transmission_along`] the unit `normal_px`; `None` if it has no direction.
    fn transmission(
        &self,
        lengths: &PathLengths,
        pixel: &Point2<f64>,
        normal_px: &Vector2<f64>,
    ) -> Option<Vec<f64>> {
        let n = normal_px.try_normalize(1e-12)?;
        Some(transmission_along(
            lengths,
            pixel,
            &n,
            self.model.mu_per_mm,
            &self.traced,
        ))
    }

    /// Like [`edge_offset_px`](Self::edge_offset_px), and also the profile the frame should
    /// show across the edge there ([`EdgeProfile`]), from one trace of the path lengths.
    pub fn edge_offset_and_profile(
        &self,
        lengths: &PathLengths,
        pixel: &Point2<f64>,
        normal_px: &Vector2<f64>,
    ) -> Option<(f64, EdgeProfile)> {
        let transmission = self.transmission(lengths, pixel, normal_px)?;
        let offset = zero_crossing_offset_px(&transmission, &self.crossing)?;
        let levels = self.levels.each_ref().map(|kernel| {
            kernel
                .blurred_within(&transmission, 0..transmission.len())
                .into_iter()
                .map(|v| v as f32)
                .collect()
        });
        Some((offset, EdgeProfile { levels }))
    }
}

/// [`EdgeTracer::edge_offset_px`] of `model`, for one profile.
pub fn edge_offset_px(
    lengths: &PathLengths,
    pixel: &Point2<f64>,
    normal_px: &Vector2<f64>,
    model: &EdgeModel,
) -> Option<f64> {
    EdgeTracer::new(model).edge_offset_px(lengths, pixel, normal_px)
}

/// [`EdgeTracer::edge_offset_and_profile`] of `model`, for one profile.
pub fn edge_offset_and_profile(
    lengths: &PathLengths,
    pixel: &Point2<f64>,
    normal_px: &Vector2<f64>,
    model: &EdgeModel,
) -> Option<(f64, EdgeProfile)> {
    EdgeTracer::new(model).edge_offset_and_profile(lengths, pixel, normal_px)
}

/// Where the LoG's zero crossing falls on a traced `transmission` (see [`edge_offset_px`]).
fn zero_crossing_offset_px(transmission: &[f64], kernel: &SampleKernel) -> Option<f64> {
    let count = transmission.len();
    let reach = kernel.reach;
    // Gradient (outward = brighter) away from the clamped ends: the search below reads it
    // from `lo − 1` to `hi`, so only the blurred samples from `lo − 2` to `hi + 1` enter.
    let lo = reach + 1;
    let hi = count.saturating_sub(reach + 1);
    if hi <= lo + 2 {
        return None;
    }
    let smooth = kernel.blurred_within(transmission, lo - 2..hi + 2);
    let grad: Vec<f64> = (0..count)
        .map(|k| {
            if k == 0 || k + 1 >= count {
                0.0
            } else {
                smooth[k + 1] - smooth[k - 1]
            }
        })
        .collect();
    let peak = grad[lo..hi].iter().copied().fold(0.0, f64::max);
    if peak <= 0.0 {
        return None;
    }
    // The local maximum of the gradient nearest the silhouette among the strong ones (a thin
    // strip has a second edge a few pixels in, with the opposite sign; other metal beyond the
    // rim a weaker one).
    let mut best: Option<(f64, f64)> = None;
    for k in lo.max(1)..hi.min(count - 1) {
        if grad[k] >= 0.25 * peak && grad[k] >= grad[k - 1] && grad[k] > grad[k + 1] {
            let (a, b, c) = (grad[k - 1], grad[k], grad[k + 1]);
            let den = a - 2.0 * b + c;
            let frac = if den.abs() > 1e-300 {
                (0.5 * (a - c) / den).clamp(-0.5, 0.5)
            } else {
                0.0
            };
            let s = s_of(k) + frac * STEP_PX;
            if best.is_none_or(|(bs, _)| s.abs() < bs.abs()) {
                best = Some((s, b));
            }
        }
    }
    best.map(|(s, _)| s)
}

/// What sampling the frame adds to the system blur of an [`EdgeProfile`] (px²): the detector
/// pixel integrates over a box (variance 1/12), and bilinear interpolation between pixel
/// centres averages two pixels with weights `(1 − f, f)`, a variance `f·(1 − f)` whose mean
/// over the sub-pixel phase `f` is 1/6.
const SAMPLING_VARIANCE_PX2: f64 = 1.0 / 12.0 + 1.0 / 6.0;

/// The metal's transmission across a predicted silhouette point as the frame samples it:
/// `exp(−μ·L(s))` blurred by the system (and the sampling), 1 in the open, relative to the
/// tissue behind it. Its shape, not its level, is what locates the edge
/// ([`fit_edge_offset_px`]).
#[derive(Debug, Clone, PartialEq)]
pub struct EdgeProfile {
    /// At the offsets [`s_of`] from the silhouette point, along its normal, with each of the
    /// [`ADDED_BLUR_PX2`] added.
    levels: [Vec<f32>; 3],
}

/// Blur the frame may add to the system's (variance, px²), which [`fit_edge_offset_px`] takes
/// the best of: each bilinear resampling of a frame adds up to ¼ px², varying over the frame
/// with where its source positions fall between pixels (the distortion correction does one,
/// and the synthetic world renders its distortion with another), and a model sharper than the
/// frame moves the fitted position of a rounded rim inward (on the synthetic rise, with only
/// the sampling's own blur modelled, the femoral depth 0.4 mm too far from the focus).
pub const ADDED_BLUR_PX2: [f64; 3] = [0.0, 0.25, 0.5];

impl EdgeProfile {
    /// The profile at `s_px` from the silhouette point at each of the [`ADDED_BLUR_PX2`]
    /// (linear between samples, held beyond the ends).
    pub fn at(&self, s_px: f64) -> [f64; 3] {
        let x = (s_px + HALF_LENGTH_PX) / STEP_PX - 0.5;
        let last = self.levels[0].len() - 1;
        let (i, f) = if x <= 0.0 {
            (0, 0.0)
        } else if x.floor() as usize >= last {
            (last, 0.0)
        } else {
            (x.floor() as usize, x - x.floor())
        };
        let j = (i + 1).min(last);
        self.levels.each_ref().map(|v| {
            let (a, b) = (v[i] as f64, v[j] as f64);
            a + f * (b - a)
        })
    }
}

/// Half the range of silhouette offsets [`fit_edge_offset_px`] searches (pixels).
pub const FIT_RANGE_PX: f64 = 1.5;

/// The offset `δ` (pixels along the profile's normal) of the silhouette from the point the
/// `observed` samples were taken around, by least squares of `I(sᵢ) = (c₀ + c₁·sᵢ)·M(sᵢ − δ)`
/// over `|δ| ≤` [`FIT_RANGE_PX`]: the frame is metal × tissue (Beer–Lambert), the metal's
/// profile `M` is the [`EdgeProfile`] and the tissue is a level with a slope. `observed[i]`
/// is the linearised frame at `sᵢ = s0_px + i·step_px`. Unlike the corrected LoG zero
/// crossing, the fit takes the rim's shape and the tissue's slope into the model rather than
/// correcting for them afterwards, which removes the tail where the tissue beyond an edge is
/// not a straight slope; on a sharp edge in noise it locates no better. `None` when the best
/// fit lies beyond the range, or the tissue level comes out non-positive.
pub fn fit_edge_offset_px(
    profile: &EdgeProfile,
    observed: &[f64],
    s0_px: f64,
    step_px: f64,
) -> Option<f64> {
    let s = |i: usize| s0_px + i as f64 * step_px;
    let yy: f64 = observed.iter().map(|y| y * y).sum();
    // Residual sum of squares of the best level and slope for a given δ, and the level. The
    // frame's own added blur is not known: the best of the [`ADDED_BLUR_PX2`] is taken (a
    // nuisance parameter, so that it does not move the edge), all from one pass over the
    // samples. (A free linear blur term `c₂·∂M/∂σ²` instead, unbounded, let the noise in:
    // 0.353 px RMS on the tibial tray at the default dose against 0.298.)
    let rss = |delta: f64| -> (f64, f64) {
        let mut sums = [[0.0f64; 5]; 3];
        for (i, &y) in observed.iter().enumerate() {
            let si = s(i);
            for (sum, m) in sums.iter_mut().zip(profile.at(si - delta)) {
                let sm = si * m;
                sum[0] += m * m;
                sum[1] += m * sm;
                sum[2] += sm * sm;
                sum[3] += m * y;
                sum[4] += sm * y;
            }
        }
        let mut best = (f64::INFINITY, 0.0);
        for [a11, a12, a22, b1, b2] in sums {
            let det = a11 * a22 - a12 * a12;
            if det.abs() <= 1e-18 * (a11 * a22).max(1e-300) {
                continue;
            }
            let c0 = (a22 * b1 - a12 * b2) / det;
            let c1 = (a11 * b2 - a12 * b1) / det;
            let r = yy - (c0 * b1 + c1 * b2);
            if r < best.0 {
                best = (r, c0);
            }
        }
        best
    };
    // The start is the corrected zero crossing, rarely more than a few tenths of a pixel off:
    // a window of seven offsets around it, walked on while its best is at an end (up to the
    // range), and a parabola through the best and its neighbours.
    let mut centre = 0.0;
    loop {
        let values: Vec<(f64, f64, f64)> = (-WALK_HALF..=WALK_HALF)
            .map(|k| {
                let d = centre + k as f64 * WALK_STEP_PX;
                let (r, c0) = rss(d);
                (d, r, c0)
            })
            .collect();
        let (k, &(d, r, c0)) = values
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.1.total_cmp(&b.1.1))?;
        if k == 0 || k + 1 == values.len() {
            let next = centre + (k as f64 - WALK_HALF as f64) * WALK_STEP_PX;
            if next.abs() > FIT_RANGE_PX || !r.is_finite() {
                return None;
            }
            centre = next;
            continue;
        }
        let (ra, rc) = (values[k - 1].1, values[k + 1].1);
        let den = ra - 2.0 * r + rc;
        let frac = if den > 0.0 {
            (0.5 * (ra - rc) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        let d = d + frac * WALK_STEP_PX;
        return (c0 > 0.0 && d.abs() < FIT_RANGE_PX).then_some(d);
    }
}

/// The search of [`fit_edge_offset_px`]: offsets this far apart (pixels)…
const WALK_STEP_PX: f64 = 0.2;
/// …this many to each side of the window's centre.
const WALK_HALF: i64 = 3;

/// `Σ aᵢ·bᵢ` over the shorter of the two, in four interleaved running sums (independent
/// additions pipeline; a single running sum waits on each addition).
fn dot4(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for j in 0..4 {
            acc[j] += x[j] * y[j];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// The σ that places the detector's zero crossings (pixels): the LoG's Gaussian `log_sigma_px`,
/// the system blur `blur_px`, and what the discrete detector adds on a pixel grid — the
/// 3-point second difference is the second derivative seen through a triangle of variance
/// 1/6 px², and the detector pixel integrates over a box of variance 1/12 px².
pub fn crossing_sigma_px(log_sigma_px: f64, blur_px: f64) -> f64 {
    (log_sigma_px * log_sigma_px + blur_px * blur_px + 1.0 / 6.0 + 1.0 / 12.0).sqrt()
}

/// Where the background slope is read, beyond an edge: from this many σ (LoG and system
/// blur together) outward, past the blurred step (its tail there, 0.1 % of the step, reads as
/// a slope that moves the point by < 0.002 px)…
const BACKGROUND_NEAR_SIGMAS: f64 = 3.0;
/// …over this baseline (pixels): long enough that the frame's noise in the slope moves a
/// point by ~0.01 px at the default dose, short enough to stay on the tissue next to the edge.
const BACKGROUND_BASELINE_PX: f64 = 4.0;
/// Largest background correction (pixels): a slope read across another edge (the other
/// component a few pixels away, a cortex) is not a background and is not followed further.
const MAX_BACKGROUND_PX: f64 = 0.5;

/// The shift of an edge's LoG zero crossing by the slope of the background transmission `T`
/// beyond it. The frame is a product (Beer–Lambert): metal step × tissue, so near the edge
/// the linearised image is `T(x)·(τ + (1 − τ)·H(x))` for any metal transmission `τ`, and the
/// second derivative of its blur with σ, `(1 − τ)·(T′(0)·G(x) + T(0)·G′(x))` to first order,
/// vanishes at `x = σ²·∂ₙ ln T`: outward where the tissue grows brighter away from the
/// implant. `ln T` (minus the optical depth) is what varies smoothly, so its slope is read. Around the femoral component
/// (bone and soft tissue) this moved the edges by up to 0.1 px, a scale-like pattern that the
/// weakly observed depth absorbed (0.3–0.4 mm too near the focus on the synthetic rise).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackgroundSlope {
    /// σ of the LoG and the system blur together (pixels).
    pub sigma_px: f64,
    /// Distance beyond the edge of the nearer sample (pixels).
    pub near_px: f64,
}

impl BackgroundSlope {
    /// For a total blur `sigma_px` (the LoG's σ ⊕ the system's).
    pub fn new(sigma_px: f64) -> Self {
        Self {
            sigma_px,
            near_px: BACKGROUND_NEAR_SIGMAS * sigma_px,
        }
    }

    /// Distance beyond the edge of the farther sample (pixels).
    pub fn far_px(&self) -> f64 {
        self.near_px + BACKGROUND_BASELINE_PX
    }

    /// Offset (pixels along the outward normal) of the zero crossing, from the linearised,
    /// smoothed image `near` and `far` (at [`Self::near_px`] and [`Self::far_px`] outward).
    pub fn offset_px(&self, near: f64, far: f64) -> f64 {
        if !(near > 0.0 && far > 0.0) {
            return 0.0;
        }
        let slope_per_px = (far / near).ln() / BACKGROUND_BASELINE_PX;
        (self.sigma_px * self.sigma_px * slope_per_px).clamp(-MAX_BACKGROUND_PX, MAX_BACKGROUND_PX)
    }
}

/// Neighbours of a boundary point used to measure its curvature: within this many σ of the
/// LoG and system blur together (the scale over which the zero crossing averages the edge).
const CURVATURE_REACH_SIGMAS: f64 = 2.0;

/// Radius of curvature below which the circle model of [`curvature_offset_px`] is not
/// extended, in σ: at sharper corners the edge is no longer locally a circle.
const MIN_RADIUS_SIGMAS: f64 = 2.0;

/// Signed curvature (1/pixels) of a boundary at `pixel` with outward `normal_px`, from
/// `neighbours` on the same boundary within a few pixels: positive where the boundary bends
/// away from its normal (convex metal), negative in a notch. Least squares of the parabola
/// `h = −κ·u²/2`, with `u` along the tangent and `h` along the normal; neighbours facing the
/// other way (the far side of a thin strip) are left out. `None` without enough of them.
pub fn curvature_per_px<'a>(
    pixel: &Point2<f64>,
    normal_px: &Vector2<f64>,
    neighbours: impl IntoIterator<Item = &'a ContourPoint>,
) -> Option<f64> {
    let n = normal_px.try_normalize(1e-12)?;
    let t = Vector2::new(-n.y, n.x);
    let (mut hu2, mut u4, mut count) = (0.0, 0.0, 0usize);
    for q in neighbours {
        if q.normal_px.dot(&n) < 0.5 * q.normal_px.norm() {
            continue;
        }
        let d = q.pixel - pixel;
        let (u, h) = (d.dot(&t), d.dot(&n));
        hu2 += h * u * u;
        u4 += u.powi(4);
        count += 1;
    }
    (count >= 4 && u4 > 1e-9).then(|| -2.0 * hu2 / u4)
}

/// Offset (pixels along the outward normal) of the LoG zero crossing from a curved edge of
/// signed curvature `curvature_per_px`, blurred with `sigma_px` in all (LoG and system blur
/// together). For a disk of radius `R` the zero crossing lies where the flux of the Gaussian's
/// gradient through the circle vanishes, `r·I₁(rR/σ²) = R·I₀(rR/σ²)`, i.e. at
/// `r − R ≈ σ²/(2R)` away from the centre of curvature (Berzins 1984): outward on convex metal,
/// inward in a notch. On the femoral component this shift, 0.05–0.2 px where the condyles
/// curve, reads as a 0.05 % larger silhouette and put the model 0.5 mm too near the focus.
/// Corners sharper than `MIN_RADIUS_SIGMAS` σ get the offset of that radius.
pub fn curvature_offset_px(curvature_per_px: f64, sigma_px: f64) -> f64 {
    let max_curvature = 1.0 / (MIN_RADIUS_SIGMAS * sigma_px);
    0.5 * sigma_px * sigma_px * curvature_per_px.clamp(-max_curvature, max_curvature)
}

/// Radius (pixels) within which [`curvature_per_px`] takes its neighbours, for a total blur
/// `sigma_px`.
pub fn curvature_reach_px(sigma_px: f64) -> f64 {
    CURVATURE_REACH_SIGMAS * sigma_px
}

/// Offsets for the predicted silhouette points (every `stride`-th; the others get `None`).
pub fn predicted_offsets(
    lengths: &PathLengths,
    predicted: &[ContourPoint],
    model: &EdgeModel,
    stride: usize,
) -> Vec<Option<f64>> {
    let tracer = EdgeTracer::new(model);
    predicted
        .iter()
        .enumerate()
        .map(|(k, p)| {
            if k % stride.max(1) == 0 {
                tracer.edge_offset_px(lengths, &p.pixel, &p.normal_px)
            } else {
                None
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::cuboid;
    use nalgebra::{Translation3, UnitQuaternion};

    fn scope() -> Fluoroscope {
        Fluoroscope {
            pixel_pitch_mm: 0.3,
            width_px: 512,
            height_px: 512,
            ..Fluoroscope::paper_simulation()
        }
    }

    #[test]
    fn path_length_through_a_box_is_its_thickness() {
        let mesh = cuboid(Vector3::new(10.0, 10.0, 4.0));
        let pose = Pose::from_parts(
            Translation3::new(0.0, 0.0, -800.0),
            UnitQuaternion::identity(),
        );
        let s = scope();
        let l = PathLengths::new(&mesh, &pose, &s).expect("projects");
        let centre = s.image_mm_to_pixel(&Point2::new(0.0, 0.0));
        // Near-axial ray: 8 mm, stretched by 1/cos of its tiny angle.
        assert!((l.length_mm(&(centre + Vector2::new(0.3, 0.2))) - 8.0).abs() < 1e-3);
        assert_eq!(l.length_mm(&(centre + Vector2::new(200.0, 0.0))), 0.0);
    }

    /// A plate 20 × 20 mm and `half_thickness_mm` × 2 thick, turned 45° about the image's
    /// vertical axis 800 mm from the focus: its path lengths and the silhouette point on its
    /// left or right side nearest the image centre's row.
    fn tilted_plate_side(half_thickness_mm: f64) -> (PathLengths, ContourPoint) {
        let s = scope();
        let tilt = Pose::from_parts(
            Translation3::new(0.0, 0.0, -800.0),
            UnitQuaternion::from_euler_angles(0.0, 45f64.to_radians(), 0.0),
        );
        let thin = cuboid(Vector3::new(10.0, 10.0, half_thickness_mm));
        let l = PathLengths::new(&thin, &tilt, &s).expect("projects");
        let sil =
            crate::synthetic::silhouette::Silhouette::render(&thin, &tilt, &s).expect("renders");
        let pts = sil.contour_points(&s, crate::synthetic::silhouette::ContourPrecision::Subpixel);
        let centre = s.image_mm_to_pixel(&Point2::new(0.0, 0.0));
        let side = pts
            .iter()
            .filter(|p| p.normal_px.x.abs() > 0.9)
            .min_by(|a, b| {
                (a.pixel.y - centre.y)
                    .abs()
                    .total_cmp(&(b.pixel.y - centre.y).abs())
            })
            .copied()
            .expect("a side point");
        (l, side)
    }

    #[test]
    fn lengths_along_a_line_are_the_point_lengths_to_the_bit() {
        let (l, side) = tilted_plate_side(1.0);
        // The offsets of a profile (`transmission_along`).
        let s_px = TracedSamples::new().s_px;
        let centre = side.pixel;
        let mut lines = 0;
        for (dx, dy) in [(0.0, 0.0), (0.37, -2.1), (-30.0, 5.0), (300.0, 0.0)] {
            for angle_deg in [0.0, 17.0, 45.0, 90.0, 133.0, 180.0, 271.0] {
                let a = f64::to_radians(angle_deg);
                let n = Vector2::new(a.cos(), a.sin());
                let pixel = centre + Vector2::new(dx, dy);
                let along = l.lengths_along(&pixel, &n, &s_px);
                for (s, got) in s_px.iter().zip(&along) {
                    let want = l.length_mm(&(pixel + *s * n));
                    assert_eq!(got.to_bits(), want.to_bits(), "{pixel:?} {n:?} s {s}");
                }
                lines += usize::from(along.iter().any(|&v| v > 0.0));
            }
        }
        // Most lines cross the plate (those 300 px off lie outside the tiles altogether).
        assert!(lines >= 12, "{lines}");
        // A small box that the profile crosses whole: the points outside its tiles lie on both
        // sides of those inside.
        let small = PathLengths::new(
            &cuboid(Vector3::new(1.5, 1.5, 1.5)),
            &Pose::from_parts(
                Translation3::new(0.0, 0.0, -800.0),
                UnitQuaternion::from_euler_angles(0.3, 0.2, 0.1),
            ),
            &scope(),
        )
        .expect("projects");
        let middle = scope().image_mm_to_pixel(&Point2::new(0.0, 0.0));
        for angle_deg in [0.0, 30.0, 90.0, 200.0] {
            let a = f64::to_radians(angle_deg);
            let n = Vector2::new(a.cos(), a.sin());
            let along = small.lengths_along(&middle, &n, &s_px);
            assert!(along.iter().any(|&v| v > 1.0), "{along:?}");
            assert!(
                along[0] == 0.0 && along[along.len() - 1] == 0.0,
                "{along:?}"
            );
            for (s, got) in s_px.iter().zip(&along) {
                let want = small.length_mm(&(middle + *s * n));
                assert_eq!(got.to_bits(), want.to_bits(), "{n:?} s {s}");
            }
        }
        // Through a vertex of the projected mesh, where the nudged retrace decides.
        let corner = l.triangles[0].a;
        let n = Vector2::new(1.0, 0.0);
        let at = l.lengths_along(&corner, &n, &[-0.5, 0.0, 0.5]);
        for (s, got) in [-0.5, 0.0, 0.5].iter().zip(at) {
            assert_eq!(got.to_bits(), l.length_mm(&(corner + *s * n)).to_bits());
        }
    }

    #[test]
    fn opaque_edges_have_no_offset_and_thin_rims_are_seen_inside() {
        let s = scope();
        let pose = Pose::from_parts(
            Translation3::new(0.0, 0.0, -800.0),
            UnitQuaternion::identity(),
        );
        let model = EdgeModel {
            mu_per_mm: 1.0,
            blur_px: 0.7,
            log_sigma_px: 1.5,
        };
        // A thick box seen along its axis: a step of 10 mm of metal at its side.
        let thick = cuboid(Vector3::new(10.0, 10.0, 5.0));
        let l = PathLengths::new(&thick, &pose, &s).expect("projects");
        let centre = s.image_mm_to_pixel(&Point2::new(0.0, 0.0));
        let sil =
            crate::synthetic::silhouette::Silhouette::render(&thick, &pose, &s).expect("renders");
        let pts = sil.contour_points(&s, crate::synthetic::silhouette::ContourPrecision::Subpixel);
        let edge = pts
            .iter()
            .min_by(|a, b| {
                (a.pixel - centre)
                    .norm()
                    .total_cmp(&(b.pixel - centre).norm())
            })
            .expect("has a contour");
        let d = edge_offset_px(&l, &edge.pixel, &edge.normal_px, &model).expect("an edge");
        assert!(d.abs() < 0.05, "opaque edge offset {d}");
        // The same box turned so its side is a wedge: the path grows linearly from the rim,
        // the transmission falls gradually and the steepest point lies inside.
        let (l, side) = tilted_plate_side(0.5);
        let weak = EdgeModel {
            mu_per_mm: 0.1,
            ..model
        };
        let d = edge_offset_px(&l, &side.pixel, &side.normal_px, &weak).expect("an edge");
        assert!(d < -0.2, "wedge rim offset {d} should lie inside");
    }

    #[test]
    fn the_profile_fit_finds_a_moved_rim_on_sloping_tissue_whatever_the_added_blur() {
        // The rounded rim of a thin titanium plate turned 45°: an asymmetric profile, whose
        // position a model of the wrong sharpness would move.
        let (l, side) = tilted_plate_side(1.0);
        let model = EdgeModel {
            mu_per_mm: crate::synthetic::xray::mu_per_mm::TITANIUM,
            blur_px: 0.75,
            log_sigma_px: 1.5,
        };
        let (_, profile) =
            edge_offset_and_profile(&l, &side.pixel, &side.normal_px, &model).expect("an edge");
        let (start, step, count) = (-5.0, 0.5, 21);
        // The frame: tissue 0.6 rising 2 % a pixel outward, times the metal's profile moved
        // by `moved_px` and blurred further: `softer` 0, 1, 2 are the fit's levels, 0.5 lies
        // between the first two (a mean of the profiles).
        let frame = |moved_px: f64, softer: f64| -> Vec<f64> {
            (0..count)
                .map(|i| {
                    let si = start + i as f64 * step;
                    let m = profile.at(si - moved_px);
                    let k = (softer.floor() as usize).min(1);
                    let f = softer - k as f64;
                    (0.6 + 0.012 * si) * (m[k] + f * (m[k + 1] - m[k]))
                })
                .collect()
        };
        for (moved_px, softer, tolerance_px) in [
            (0.0, 0.0, 0.01),
            (0.37, 1.0, 0.01),
            (-0.8, 2.0, 0.01),
            (1.2, 0.0, 0.01),
            // Between the fit's levels: still within a few hundredths.
            (-0.3, 0.5, 0.04),
        ] {
            let d = fit_edge_offset_px(&profile, &frame(moved_px, softer), start, step)
                .expect("a fit within the range");
            assert!(
                (d - moved_px).abs() < tolerance_px,
                "moved {moved_px} px (softer {softer}): fitted {d:+.4} px"
            );
        }
        // Moved beyond the range: no fit, rather than the end of the range.
        assert_eq!(
            fit_edge_offset_px(&profile, &frame(2.5, 0.0), start, step),
            None
        );
        // Tissue alone (no edge in the window): no level to fit a metal edge with.
        let tissue: Vec<f64> = vec![0.6; count];
        assert_eq!(fit_edge_offset_px(&profile, &tissue, start, step), None);
    }

    /// `∫₀^π e^{a·cos θ}·cos(kθ) dθ / π`: the modified Bessel function `I_k(a)`, by the
    /// trapezoid rule (exponentially accurate for a periodic integrand).
    fn bessel_i(k: f64, a: f64) -> f64 {
        let n = 2000;
        (0..n)
            .map(|j| {
                let theta = std::f64::consts::PI * (j as f64 + 0.5) / n as f64;
                (a * theta.cos()).exp() * (k * theta).cos()
            })
            .sum::<f64>()
            / n as f64
    }

    #[test]
    fn the_curvature_offset_is_where_the_log_of_a_blurred_disk_crosses_zero() {
        // Exact: the LoG of a disk of radius R vanishes at r with r·I₁(rR/σ²) = R·I₀(rR/σ²)
        // (bisection with the integrals above; e^{-a} scaling keeps them finite).
        let sigma = 1.7;
        for radius in [6.0, 10.0, 30.0] {
            let f = |r: f64| {
                let a = r * radius / (sigma * sigma);
                r * bessel_i(1.0, a) - radius * bessel_i(0.0, a)
            };
            let (mut lo, mut hi) = (radius, radius + 2.0);
            assert!(f(lo) < 0.0 && f(hi) > 0.0);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if f(mid) < 0.0 { lo = mid } else { hi = mid }
            }
            let exact = lo - radius;
            let convex = curvature_offset_px(1.0 / radius, sigma);
            let notch = curvature_offset_px(-1.0 / radius, sigma);
            assert!(convex > 0.0 && (notch + convex).abs() < 1e-12);
            // First order in σ/R: within 10 % from R = 3.5 σ on.
            assert!(
                (convex - exact).abs() < 0.1 * exact,
                "R {radius}: exact {exact:.4} px, model {convex:.4} px"
            );
        }
        // Sharper than 2σ: capped.
        assert_eq!(
            curvature_offset_px(10.0, sigma),
            curvature_offset_px(1.0 / (2.0 * sigma), sigma)
        );
    }

    #[test]
    fn curvature_is_measured_on_both_sides_and_the_far_side_of_a_strip_is_ignored() {
        let radius = 25.0;
        let circle = |outward: f64| -> Vec<ContourPoint> {
            (0..400)
                .map(|k| {
                    let t = std::f64::consts::TAU * k as f64 / 400.0;
                    let u = Vector2::new(t.cos(), t.sin());
                    ContourPoint {
                        pixel: Point2::new(100.0, 100.0) + radius * u,
                        image_mm: Point2::origin(),
                        normal_px: outward * u,
                        strength: 1.0,
                    }
                })
                .collect()
        };
        let disk = circle(1.0);
        let hole = circle(-1.0);
        let near = |pts: &[ContourPoint], p: &ContourPoint| -> Vec<ContourPoint> {
            pts.iter()
                .filter(|q| (q.pixel - p.pixel).norm() < 3.4)
                .copied()
                .collect()
        };
        let k_disk = curvature_per_px(&disk[0].pixel, &disk[0].normal_px, &near(&disk, &disk[0]))
            .expect("enough neighbours");
        let k_hole = curvature_per_px(&hole[0].pixel, &hole[0].normal_px, &near(&hole, &hole[0]))
            .expect("enough neighbours");
        assert!((k_disk - 1.0 / radius).abs() < 1e-3, "{k_disk}");
        assert!((k_hole + 1.0 / radius).abs() < 1e-3, "{k_hole}");
        // A strip 2 px wide: the facing edge's points do not bend the estimate.
        let mut strip = near(&disk, &disk[0]);
        strip.extend(near(&hole, &hole[0]).into_iter().map(|mut q| {
            q.pixel -= 2.0 * q.normal_px;
            q
        }));
        let k_strip = curvature_per_px(&disk[0].pixel, &disk[0].normal_px, &strip).expect("enough");
        assert!((k_strip - 1.0 / radius).abs() < 1e-3, "{k_strip}");
    }

    #[test]
    fn the_background_offset_is_where_the_log_of_an_edge_on_a_slope_crosses_zero() {
        // 1-D: tissue of linearly growing optical depth, T0·e^{g·x}, times a metal step
        // τ + (1 − τ)·H(x), blurred with σ, second difference on a fine grid; its zero crossing
        // against the model from two samples beyond the edge.
        let (sigma, t0, tau) = (1.65, 0.4, 0.05);
        let model = BackgroundSlope::new(sigma);
        for g in [-0.01, 0.004, 0.02] {
            let h = 0.01;
            let xs: Vec<f64> = (-3000..=3000).map(|k| k as f64 * h).collect();
            let image = |x: f64| t0 * (g * x).exp() * if x >= 0.0 { 1.0 } else { tau };
            let blurred: Vec<f64> = xs
                .iter()
                .map(|&x| {
                    (-800..800)
                        .map(|k| {
                            // Mid-point samples: the step at 0 falls between two.
                            let u = (k as f64 + 0.5) * h;
                            (-0.5 * (u / sigma).powi(2)).exp() * image(x - u)
                        })
                        .sum::<f64>()
                })
                .collect();
            let second: Vec<f64> = (1..xs.len() - 1)
                .map(|k| blurred[k + 1] - 2.0 * blurred[k] + blurred[k - 1])
                .collect();
            let crossing = (2700..3300)
                .find(|&k| {
                    second[k] > 0.0 && second[k + 1] <= 0.0
                        || second[k] < 0.0 && second[k + 1] >= 0.0
                })
                .map(|k| xs[k + 1] + h * second[k] / (second[k] - second[k + 1]))
                .expect("a zero crossing near the edge");
            let sample = |x: f64| {
                let k = ((x - xs[0]) / h).round() as usize;
                let norm = (-800..800)
                    .map(|j| (-0.5 * ((j as f64 + 0.5) * h / sigma).powi(2)).exp())
                    .sum::<f64>();
                blurred[k] / norm
            };
            let predicted = model.offset_px(sample(model.near_px), sample(model.far_px()));
            assert!(
                (predicted - crossing).abs() < 0.05 * crossing.abs() + 2e-3,
                "g {g}: zero crossing {crossing:+.4} px, model {predicted:+.4} px"
            );
        }
    }
}
