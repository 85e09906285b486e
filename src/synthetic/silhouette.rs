//! Exact projected silhouettes of a mesh on the pixel grid, and their boundary points.
//!
//! A pixel is inside the silhouette when the ray through its *centre* `(i + 0.5, j + 0.5)` hits
//! the mesh, i.e. when the centre lies in at least one projected triangle. For a closed mesh the
//! union of all projected triangles is the silhouette, so no visibility or depth test is needed:
//! the mask is the union of the triangles facing the focus (a ray enters a closed mesh through
//! one of them), each rasterised.
//!
//! Inside tests use `f64` edge functions `e(u, v) = a·u + b·v + c` of counter-clockwise
//! normalised triangles with the rule "inside ⇔ all three `e ≥ 0`". The same stored coefficients
//! serve the mask and the sub-pixel boundary queries, so both agree bit for bit on which pixel
//! centres are covered (a boundary query never finds the "outside" end covered).
//!
//! The projected triangles are kept, binned into square tiles, so that later queries (contour
//! points, [`Silhouette::covers`]) only look at the few triangles near a point.

use crate::rounding::{ceil, floor};
use nalgebra::{Point2, Point3, Vector2};
use serde::{Deserialize, Serialize};

use crate::contours::ContourPoint;
use crate::imaging::{Fluoroscope, GeometryError};
use crate::model::TriMesh;
use crate::pose::Pose;

/// Side of the square tiles the projected triangles are binned into (pixels).
const TILE_PX: usize = 16;

/// Every vertex must lie at least this far in front of the focus (camera z below `-MIN_DEPTH_MM`).
pub const MIN_DEPTH_MM: f64 = 1.0;

/// Twice the projected area (px²) below which a triangle is treated as edge-on and skipped: it
/// covers no pixel centre except by a rounding tie, and the union of its neighbours already
/// covers its edges.
const DEGENERATE_AREA2_PX2: f64 = 1e-12;

/// Slack (in units of the 1-px crack segment) when chaining parameter intervals of adjacent
/// triangles: a shared edge evaluated from either side agrees only to rounding (~1e-15), and a
/// gap that small must not end the silhouette.
const INTERVAL_GAP_SLACK: f64 = 1e-9;

/// How boundary points are placed on the crack between an inside and an outside pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ContourPrecision {
    /// Midway between the two pixel centres, as a pixel-level zero-crossing detector reports
    /// it: quantised to the crack, unbiased on average.
    Pixel,
    /// Exactly where the segment between the two centres leaves the projected mesh.
    Subpixel,
}

/// A silhouette that cannot be rendered, with what is wrong.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SilhouetteError {
    /// The fluoroscope description is unusable.
    #[error("invalid fluoroscope: {0}")]
    Geometry(#[from] GeometryError),
    /// The pose contains NaN or infinite numbers, or a rotation that is not a unit quaternion.
    #[error(
        "the pose is not a finite rigid motion (translation {translation_mm:?} mm, rotation quaternion {quaternion:?})"
    )]
    InvalidPose {
        /// Translation (mm).
        translation_mm: [f64; 3],
        /// Rotation quaternion `[i, j, k, w]`.
        quaternion: [f64; 4],
    },
    /// The mesh has no triangles, a non-finite vertex or an index past the vertex list.
    #[error("unusable mesh: {0}")]
    InvalidMesh(String),
    /// Part of the model is at or behind the focal plane, where the central projection breaks.
    #[error(
        "the model crosses the focal plane: vertex {vertex} is at z = {z_mm:.3} mm in the camera frame, \
         but every vertex must lie in front of the focus at z < -{MIN_DEPTH_MM} mm"
    )]
    CrossesFocalPlane {
        /// Index of the offending vertex (the one nearest to or behind the focus).
        vertex: usize,
        /// Its camera-frame z (mm).
        z_mm: f64,
    },
    /// The projected model reaches the outermost pixel centres or beyond, so its contour would
    /// be cut by the image border.
    #[error(
        "the silhouette does not fit in the {width_px}×{height_px} px image: the projected model spans \
         u ∈ [{u_min_px:.2}, {u_max_px:.2}], v ∈ [{v_min_px:.2}, {v_max_px:.2}] px, but must lie strictly \
         inside (0.5, {width_px}−0.5) × (0.5, {height_px}−0.5) so that no contour is cut by the border"
    )]
    OutsideImage {
        /// Image width (px).
        width_px: u32,
        /// Image height (px).
        height_px: u32,
        /// Smallest projected column coordinate (px).
        u_min_px: f64,
        /// Largest projected column coordinate (px).
        u_max_px: f64,
        /// Smallest projected row coordinate (px).
        v_min_px: f64,
        /// Largest projected row coordinate (px).
        v_max_px: f64,
    },
    /// No pixel centre is covered: the model is too small, or seen exactly edge-on.
    #[error(
        "empty silhouette: the projected model ({extent_u_px:.3} × {extent_v_px:.3} px) covers no pixel centre"
    )]
    Empty {
        /// Projected width (px).
        extent_u_px: f64,
        /// Projected height (px).
        extent_v_px: f64,
    },
}

/// How far (pixels) from the ends of a triangle's row span, solved from its edge functions,
/// the rasteriser tests pixel centres with the edge functions themselves. The two differ by
/// rounding alone: ~1e-13 px·(|a| + |b|)/|a| for coordinates of ~1000 px, and `row_span`
/// refuses edges with |a| below 1e-9·(|a| + |b|), so by under 1e-3 px. The boundary tracer
/// also skips a triangle whose box lies this far clear of a crossing's segment.
const SPAN_SLACK_PX: f64 = 0.01;

/// One projected, counter-clockwise normalised triangle in pixel coordinates.
#[derive(Debug, Clone, Copy)]
struct ProjectedTriangle {
    /// Edge functions `[a, b, c]`, `e(u, v) = a·u + b·v + c ≥ 0` on the inner side; `(a, b)`
    /// points inwards, so `-(a, b)` is the edge's outward normal.
    edges: [[f64; 3]; 3],
    /// Bounding box `[u_min, u_max, v_min, v_max]` (px).
    bbox_px: [f64; 4],
    /// Whether the triangle faces the focus (its outward normal points towards it). A pinhole
    /// keeps a triangle's winding, seen from the focus, on the image plane; pixel rows grow
    /// downwards, which mirrors it: the triangles of an outward-oriented mesh that face the
    /// focus have a negative signed area in (column, row) (a test checks this against the
    /// normals).
    faces_focus: bool,
}

impl ProjectedTriangle {
    /// `Some` unless the projection is degenerate (zero area).
    fn new(p: [Point2<f64>; 3]) -> Option<Self> {
        let area2 = (p[1] - p[0]).perp(&(p[2] - p[0]));
        if area2.abs() <= DEGENERATE_AREA2_PX2 || !area2.is_finite() {
            return None;
        }
        // Rows grow downwards, so "counter-clockwise" here is only an algebraic convention:
        // order the corners so that the third lies on the non-negative side of the first edge.
        let p = if area2 > 0.0 { p } else { [p[0], p[2], p[1]] };
        let edge = |a: Point2<f64>, b: Point2<f64>| {
            // e(q) = (b - a) × (q - a), expanded into coefficients. They are computed from the
            // edge's ends in one fixed order and negated for the other, so that the two
            // triangles sharing an edge get exactly opposite values at every point: a pixel
            // centre on the edge lies in at least one of them (no crack between triangles
            // facing the focus, the only ones the mask rasterises).
            let coefficients = |a: Point2<f64>, b: Point2<f64>| {
                let ea = -(b.y - a.y);
                let eb = b.x - a.x;
                [ea, eb, -(ea * a.x + eb * a.y)]
            };
            if (a.x, a.y) <= (b.x, b.y) {
                coefficients(a, b)
            } else {
                coefficients(b, a).map(|c| -c)
            }
        };
        Some(Self {
            faces_focus: area2 < 0.0,
            edges: [edge(p[0], p[1]), edge(p[1], p[2]), edge(p[2], p[0])],
            bbox_px: [
                p[0].x.min(p[1].x).min(p[2].x),
                p[0].x.max(p[1].x).max(p[2].x),
                p[0].y.min(p[1].y).min(p[2].y),
                p[0].y.max(p[1].y).max(p[2].y),
            ],
        })
    }

    #[inline]
    fn edge_value(&self, k: usize, u: f64, v: f64) -> f64 {
        let [a, b, c] = self.edges[k];
        a * u + b * v + c
    }

    #[inline]
    fn contains(&self, u: f64, v: f64) -> bool {
        (0..3).all(|k| self.edge_value(k, u, v) >= 0.0)
    }

    /// The interval `[lo, hi]` of `u` where row `v` is inside, solved from the edge
    /// functions (empty when `lo > hi`); `None` when an edge runs (nearly) along the row, where
    /// solving for `u` would lose precision: the caller then tests every pixel. Rounding moves
    /// the ends by under 1e-3 px, so a pixel centre [`SPAN_SLACK_PX`] or more inside both ends
    /// is inside by the exact test too.
    #[inline]
    fn row_span(&self, v: f64) -> Option<(f64, f64)> {
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        for &[a, b, c] in &self.edges {
            if a.abs() <= 1e-9 * (a.abs() + b.abs()) {
                return None;
            }
            let root = -(b * v + c) / a;
            if a > 0.0 {
                lo = lo.max(root);
            } else {
                hi = hi.min(root);
            }
        }
        Some((lo, hi))
    }

    /// The parameter interval `[lo, hi] ⊂ [0, 1]` of the segment `p0 + t·(p1 - p0)` inside the
    /// triangle, and which edge bounds it at `hi` (`None` if the segment end `p1` is inside).
    ///
    /// Each edge function is affine in `t`, so its values at the ends fix the crossing; using
    /// the very values the mask used at pixel centres keeps the two consistent.
    fn clip_segment(
        &self,
        p0: &Point2<f64>,
        p1: &Point2<f64>,
    ) -> Option<(f64, f64, Option<usize>)> {
        let (mut lo, mut hi, mut hi_edge) = (0.0f64, 1.0f64, None);
        for k in 0..3 {
            let e0 = self.edge_value(k, p0.x, p0.y);
            let e1 = self.edge_value(k, p1.x, p1.y);
            match (e0 >= 0.0, e1 >= 0.0) {
                (true, true) => {}
                (false, false) => return None,
                (true, false) => {
                    let t = e0 / (e0 - e1);
                    if t < hi {
                        hi = t;
                        hi_edge = Some(k);
                    }
                }
                (false, true) => lo = lo.max(e0 / (e0 - e1)),
            }
        }
        (lo <= hi).then_some((lo, hi, hi_edge))
    }

    /// Outward unit normal of edge `k` in pixel coordinates.
    fn outward_normal(&self, k: usize) -> Vector2<f64> {
        let [a, b, _] = self.edges[k];
        -Vector2::new(a, b).normalize()
    }
}

/// The exact silhouette of a mesh at a pose: a pixel mask plus the projected triangles, binned
/// into tiles for boundary queries.
#[derive(Debug, Clone)]
pub struct Silhouette {
    width_px: usize,
    height_px: usize,
    /// One byte per pixel of `mask_region`, row-major, 1 inside.
    mask: Vec<u8>,
    /// `[col0, row0, width, height]` of the box the mask covers (the projected vertices', grown
    /// by a pixel, clamped to the frame): every pixel beyond it is outside.
    mask_region: [usize; 4],
    /// Inclusive bounding box of the inside pixels `[col_min, col_max, row_min, row_max]`.
    mask_bbox: [usize; 4],
    area_px: usize,
    triangles: Vec<ProjectedTriangle>,
    tiles_x: usize,
    /// `tile_start[t]..tile_start[t + 1]` indexes `tile_triangles` for tile `t` (row-major).
    tile_start: Vec<u32>,
    tile_triangles: Vec<u32>,
}

impl Silhouette {
    /// Projects every triangle with the fluoroscope and marks each pixel whose centre
    /// `(i + 0.5, j + 0.5)` lies inside at least one projected triangle (= the ray through the
    /// pixel centre hits the mesh).
    ///
    /// Fails, rather than render something misleading, when the pose or mesh is not finite,
    /// any vertex is within [`MIN_DEPTH_MM`] of the focal plane or behind it, the projection
    /// reaches the outermost pixel centres (its contour would be cut), or no pixel is covered.
    pub fn render(
        mesh: &TriMesh,
        camera_from_model: &Pose,
        scope: &Fluoroscope,
    ) -> Result<Silhouette, SilhouetteError> {
        scope.validate()?;
        check_pose(camera_from_model)?;
        if mesh.triangles.is_empty() {
            return Err(SilhouetteError::InvalidMesh(
                "the mesh has no triangles".into(),
            ));
        }
        if let Some((i, t)) = mesh
            .triangles
            .iter()
            .enumerate()
            .find(|(_, t)| t.iter().any(|&k| k as usize >= mesh.vertices.len()))
        {
            return Err(SilhouetteError::InvalidMesh(format!(
                "triangle {i} refers to vertex {t:?}, but there are only {} vertices",
                mesh.vertices.len()
            )));
        }

        let projected = project_vertices(mesh, camera_from_model, scope)?;
        let (w, h) = (scope.width_px as usize, scope.height_px as usize);

        // The silhouette's bounding box is the projected vertices' bounding box (each triangle's
        // box is its corners' box), so this is exactly "the silhouette avoids the outermost
        // pixel centres", and it also bounds all later rasterisation work.
        let (mut u_min, mut u_max, mut v_min, mut v_max) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for p in &projected {
            u_min = u_min.min(p.x);
            u_max = u_max.max(p.x);
            v_min = v_min.min(p.y);
            v_max = v_max.max(p.y);
        }
        if !(u_min > 0.5 && v_min > 0.5 && u_max < w as f64 - 0.5 && v_max < h as f64 - 0.5) {
            return Err(SilhouetteError::OutsideImage {
                width_px: scope.width_px,
                height_px: scope.height_px,
                u_min_px: u_min,
                u_max_px: u_max,
                v_min_px: v_min,
                v_max_px: v_max,
            });
        }

        // A ray through a closed, outward-oriented mesh enters it through a triangle facing
        // the focus ([`TriMesh::validate`] holds every model to that): those triangles alone
        // cover the silhouette, the pixels on their shared and rim edges included (the test
        // is inclusive), so the mask and the tiles of the boundary tracing hold only them,
        // half the work; only they are kept. (Same points to the bit on the synthetic rise's
        // frames.)
        let triangles: Vec<ProjectedTriangle> = mesh
            .triangles
            .iter()
            .map(|t| t.map(|k| projected[k as usize]))
            .filter(|p| (p[1] - p[0]).perp(&(p[2] - p[0])) < 0.0)
            .filter_map(ProjectedTriangle::new)
            .collect();

        // Only the projected vertices' box can hold inside pixels: the mask covers it alone
        // (a whole frame's mask, freshly allocated, cost a prediction's preparation a
        // megabyte of page faults).
        // It is grown by a pixel, so that the boundary scan finds every inside pixel's
        // neighbours in it.
        let (c0, c1) = (
            ((u_min - 1.5).floor().max(0.0) as usize).min(w - 1),
            ((u_max + 1.5).ceil().max(0.0) as usize).min(w - 1),
        );
        let (r0, r1) = (
            ((v_min - 1.5).floor().max(0.0) as usize).min(h - 1),
            ((v_max + 1.5).ceil().max(0.0) as usize).min(h - 1),
        );
        let (mask_w, mask_h) = (c1 + 1 - c0, r1 + 1 - r0);
        let mut mask = vec![0u8; mask_w * mask_h];
        for tri in &triangles {
            debug_assert!(tri.faces_focus);
            let [tu0, tu1, tv0, tv1] = tri.bbox_px;
            // Pixel centres i + 0.5 within [tu0, tu1]; they lie in the mask's box.
            let (i0, i1) = (
                (ceil(tu0 - 0.5) as usize).max(c0),
                (floor(tu1 - 0.5) as usize).min(c1),
            );
            let (j0, j1) = (
                (ceil(tv0 - 0.5) as usize).max(r0),
                (floor(tv1 - 0.5) as usize).min(r1),
            );
            if i0 > i1 {
                continue;
            }
            for j in j0..=j1 {
                let v = j as f64 + 0.5;
                let row = &mut mask[(j - r0) * mask_w..(j - r0 + 1) * mask_w];
                // Sliver triangles have boxes far larger than themselves: only the row's span
                // (from the edge functions) is visited.
                let Some((lo, hi)) = tri.row_span(v) else {
                    for i in i0..=i1 {
                        let m = &mut row[i - c0];
                        if *m == 0 && tri.contains(i as f64 + 0.5, v) {
                            *m = 1;
                        }
                    }
                    continue;
                };
                // Centres within SPAN_SLACK_PX of an end are decided by `contains` itself,
                // those between by the span alone, so the mask is exactly the per-pixel test's.
                // Column i's centre is i + 0.5: the first at or after x is ⌈x − 0.5⌉, the last
                // at or before y is ⌊y − 0.5⌋ (clamped to the box's columns).
                let (i0f, i1f) = (i0 as f64, i1 as f64);
                let first_at = |x: f64| ceil(x - 0.5).max(i0f);
                let last_at = |y: f64| floor(y - 0.5).min(i1f);
                let (first, last) = (first_at(lo - SPAN_SLACK_PX), last_at(hi + SPAN_SLACK_PX));
                if first > last {
                    continue;
                }
                let (fill_from, fill_to) = (
                    first_at(lo + SPAN_SLACK_PX) as usize,
                    last_at(hi - SPAN_SLACK_PX).max(0.0) as usize,
                );
                let (first, last) = (first as usize, last as usize);
                let mut test = |i: usize| {
                    let m = &mut row[i - c0];
                    if *m == 0 && tri.contains(i as f64 + 0.5, v) {
                        *m = 1;
                    }
                };
                if fill_from > fill_to {
                    (first..=last).for_each(&mut test);
                    continue;
                }
                (first..fill_from).for_each(&mut test);
                (fill_to + 1..=last).for_each(&mut test);
                row[fill_from - c0..=fill_to - c0].fill(1);
            }
        }

        let mut area_px = 0usize;
        let mut bbox = [usize::MAX, 0, usize::MAX, 0];
        for (j, row) in mask.chunks_exact(mask_w).enumerate() {
            let mut any = false;
            for (i, &m) in row.iter().enumerate() {
                if m != 0 {
                    area_px += 1;
                    bbox[0] = bbox[0].min(c0 + i);
                    bbox[1] = bbox[1].max(c0 + i);
                    any = true;
                }
            }
            if any {
                bbox[2] = bbox[2].min(r0 + j);
                bbox[3] = bbox[3].max(r0 + j);
            }
        }
        if area_px == 0 {
            return Err(SilhouetteError::Empty {
                extent_u_px: u_max - u_min,
                extent_v_px: v_max - v_min,
            });
        }

        let (tiles_x, tiles_y) = (w.div_ceil(TILE_PX), h.div_ceil(TILE_PX));
        let tile_range = |tri: &ProjectedTriangle| {
            // Bin by the pixel *areas* [i, i+1) the box touches: any point of a crack segment
            // lies in the area of one of its two end pixels, so querying their tiles finds every
            // triangle that can contain it.
            let [tu0, tu1, tv0, tv1] = tri.bbox_px;
            let tile = |x: f64, n: usize| ((floor(x) as usize) / TILE_PX).min(n - 1);
            (
                tile(tu0, tiles_x),
                tile(tu1, tiles_x),
                tile(tv0, tiles_y),
                tile(tv1, tiles_y),
            )
        };
        let mut tile_start = vec![0u32; tiles_x * tiles_y + 1];
        for tri in &triangles {
            let (x0, x1, y0, y1) = tile_range(tri);
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    tile_start[ty * tiles_x + tx + 1] += 1;
                }
            }
        }
        for t in 1..tile_start.len() {
            tile_start[t] += tile_start[t - 1];
        }
        let mut fill = tile_start.clone();
        let mut tile_triangles = vec![0u32; tile_start[tile_start.len() - 1] as usize];
        for (n, tri) in triangles.iter().enumerate() {
            let (x0, x1, y0, y1) = tile_range(tri);
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    let slot = &mut fill[ty * tiles_x + tx];
                    tile_triangles[*slot as usize] = n as u32;
                    *slot += 1;
                }
            }
        }

        Ok(Silhouette {
            width_px: w,
            height_px: h,
            mask,
            mask_region: [c0, r0, mask_w, mask_h],
            mask_bbox: bbox,
            area_px,
            triangles,
            tiles_x,
            tile_start,
            tile_triangles,
        })
    }

    /// Image width (px).
    pub fn width_px(&self) -> usize {
        self.width_px
    }

    /// Image height (px).
    pub fn height_px(&self) -> usize {
        self.height_px
    }

    /// The whole frame's mask, one byte per pixel, row-major, 1 inside and 0 outside.
    pub fn full_mask(&self) -> Vec<u8> {
        let [c0, r0, mw, _] = self.mask_region;
        let mut full = vec![0u8; self.width_px * self.height_px];
        for (j, row) in self.mask.chunks_exact(mw).enumerate() {
            let at = (r0 + j) * self.width_px + c0;
            full[at..at + mw].copy_from_slice(row);
        }
        full
    }

    /// Inclusive bounding box of the inside pixels: `[col_min, col_max, row_min, row_max]`.
    pub fn bbox_px(&self) -> [usize; 4] {
        self.mask_bbox
    }

    /// Whether pixel `(col, row)` is inside; `false` off the image.
    pub fn is_inside(&self, col: usize, row: usize) -> bool {
        let [c0, r0, mw, mh] = self.mask_region;
        let (i, j) = (col.wrapping_sub(c0), row.wrapping_sub(r0));
        i < mw && j < mh && self.mask[j * mw + i] != 0
    }

    /// Number of inside pixels.
    pub fn area_px(&self) -> usize {
        self.area_px
    }

    /// Whether a continuous pixel position lies in the projected mesh (same rule as the mask:
    /// at a pixel centre this equals [`Self::is_inside`]).
    pub fn covers(&self, pixel: &Point2<f64>) -> bool {
        if !(pixel.x >= 0.0
            && pixel.y >= 0.0
            && pixel.x < self.width_px as f64
            && pixel.y < self.height_px as f64)
        {
            return false;
        }
        let t = self.tile_of(pixel.x as usize, pixel.y as usize);
        self.tile(t)
            .iter()
            .any(|&n| self.triangles[n as usize].contains(pixel.x, pixel.y))
    }

    fn tile_of(&self, col: usize, row: usize) -> usize {
        (row / TILE_PX) * self.tiles_x + col / TILE_PX
    }

    fn tile(&self, t: usize) -> &[u32] {
        &self.tile_triangles[self.tile_start[t] as usize..self.tile_start[t + 1] as usize]
    }

    /// Boundary points: one for every pair of 4-neighbour pixels (horizontal and vertical) with
    /// one centre inside and one outside, in row-major order of the pair's first pixel
    /// (horizontal pair before vertical pair).
    ///
    /// * [`ContourPrecision::Pixel`]: the point midway between the two centres (on the pixel
    ///   crack), normal pointing from the inside centre to the outside one.
    /// * [`ContourPrecision::Subpixel`]: the exact point where the segment between the centres
    ///   leaves the union of the projected triangles, normal = outward normal of the triangle
    ///   edge crossed there.
    ///
    /// Strength is 1. `scope` only converts the pixel positions to image-plane mm; pass the
    /// one the silhouette was rendered with.
    pub fn contour_points(
        &self,
        scope: &Fluoroscope,
        precision: ContourPrecision,
    ) -> Vec<ContourPoint> {
        let [c0, c1, r0, r1] = self.mask_bbox;
        let mut out = Vec::new();
        let mut intervals: Vec<(f64, f64, usize, Option<usize>)> = Vec::new();
        let mut emit = |inside: (usize, usize), outside: (usize, usize)| {
            let p0 = Point2::new(inside.0 as f64 + 0.5, inside.1 as f64 + 0.5);
            let p1 = Point2::new(outside.0 as f64 + 0.5, outside.1 as f64 + 0.5);
            let axis = p1 - p0;
            let (pixel, normal_px) = match precision {
                ContourPrecision::Pixel => (p0 + 0.5 * axis, axis),
                ContourPrecision::Subpixel => {
                    let (t, normal) = self.exit_along(&p0, &p1, inside, outside, &mut intervals);
                    (p0 + t * axis, normal.unwrap_or(axis))
                }
            };
            out.push(ContourPoint::from_pixel(scope, pixel, normal_px, 1.0));
        };
        // Inside pixels never touch the border (render() guarantees it), and the mask's box
        // has a pixel of outside around them, so the neighbours (c0 - 1, ...) and (c1 + 1,
        // ...) lie in it.
        let [x0, y0, mw, _] = self.mask_region;
        let row = |j: usize| &self.mask[(j - y0) * mw..(j - y0 + 1) * mw];
        let word = |cells: &[u8], at: usize| {
            let mut bytes = [0u8; 8];
            bytes.copy_from_slice(&cells[at..at + 8]);
            u64::from_ne_bytes(bytes)
        };
        for j in r0 - 1..=r1 {
            let (this, below) = (row(j), row(j + 1));
            let mut i = c0 - 1;
            while i <= c1 {
                let k = i - x0;
                // Eight pixels at a time where each equals its right and lower neighbours.
                if k + 9 <= mw && {
                    let here = word(this, k);
                    here == word(this, k + 1) && here == word(below, k)
                } {
                    i += 8;
                    continue;
                }
                let here = this[k] != 0;
                if here != (this[k + 1] != 0) {
                    if here {
                        emit((i, j), (i + 1, j));
                    } else {
                        emit((i + 1, j), (i, j));
                    }
                }
                if here != (below[k] != 0) {
                    if here {
                        emit((i, j), (i, j + 1));
                    } else {
                        emit((i, j + 1), (i, j));
                    }
                }
                i += 1;
            }
        }
        out
    }

    /// Parameter `t ∈ [0, 1]` where the segment from the inside centre `p0` to the outside
    /// centre `p1` leaves the union of the projected triangles, and the outward normal of the
    /// edge crossed there.
    fn exit_along(
        &self,
        p0: &Point2<f64>,
        p1: &Point2<f64>,
        inside: (usize, usize),
        outside: (usize, usize),
        intervals: &mut Vec<(f64, f64, usize, Option<usize>)>,
    ) -> (f64, Option<Vector2<f64>>) {
        intervals.clear();
        let t_in = self.tile_of(inside.0, inside.1);
        let t_out = self.tile_of(outside.0, outside.1);
        let tiles: &[usize] = if t_in == t_out {
            &[t_in]
        } else {
            &[t_in, t_out]
        };
        // A triangle whose box lies clear of the segment's cannot clip it: its box test is
        // four comparisons, the clipping six edge functions.
        let (x0, x1) = (
            p0.x.min(p1.x) - SPAN_SLACK_PX,
            p0.x.max(p1.x) + SPAN_SLACK_PX,
        );
        let (y0, y1) = (
            p0.y.min(p1.y) - SPAN_SLACK_PX,
            p0.y.max(p1.y) + SPAN_SLACK_PX,
        );
        for &t in tiles {
            for &n in self.tile(t) {
                let tri = &self.triangles[n as usize];
                let [u0, u1, v0, v1] = tri.bbox_px;
                if u1 < x0 || u0 > x1 || v1 < y0 || v0 > y1 {
                    continue;
                }
                if let Some((lo, hi, edge)) = tri.clip_segment(p0, p1) {
                    intervals.push((lo, hi, n as usize, edge));
                }
            }
        }
        // Union of the intervals, grown from the inside end: the first gap is the exit.
        intervals.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut reach = 0.0f64;
        let mut normal = None;
        for &(lo, hi, n, edge) in intervals.iter() {
            if lo > reach + INTERVAL_GAP_SLACK {
                break;
            }
            if hi > reach {
                reach = hi;
                normal = edge.map(|k| self.triangles[n].outward_normal(k));
            }
        }
        (reach.clamp(0.0, 1.0), normal)
    }

    /// The mask as an 8-bit image, 255 inside (for debugging and plots).
    pub fn to_image(&self) -> image::GrayImage {
        image::GrayImage::from_fn(self.width_px as u32, self.height_px as u32, |i, j| {
            image::Luma([if self.is_inside(i as usize, j as usize) {
                255
            } else {
                0
            }])
        })
    }
}

pub(crate) fn check_pose(pose: &Pose) -> Result<(), SilhouetteError> {
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    let finite = t.iter().chain(q.iter()).all(|x| x.is_finite());
    if !finite || (q.norm() - 1.0).abs() > 1e-6 {
        return Err(SilhouetteError::InvalidPose {
            translation_mm: [t.x, t.y, t.z],
            quaternion: [q.x, q.y, q.z, q.w],
        });
    }
    Ok(())
}

/// Pixel positions of all vertices, after checking that each is finite and in front of the
/// focus.
pub(crate) fn project_vertices(
    mesh: &TriMesh,
    pose: &Pose,
    scope: &Fluoroscope,
) -> Result<Vec<Point2<f64>>, SilhouetteError> {
    let mut out = Vec::with_capacity(mesh.vertices.len());
    let mut worst: Option<(usize, f64)> = None;
    for (i, v) in mesh.vertices.iter().enumerate() {
        if !(v.x.is_finite() && v.y.is_finite() && v.z.is_finite()) {
            return Err(SilhouetteError::InvalidMesh(format!(
                "vertex {i} is not finite ({v:?})"
            )));
        }
        let c: Point3<f64> = pose * v;
        // NaN can only come from overflow here (inputs are finite); treat it as "not in front".
        if c.z.is_nan() || c.z >= -MIN_DEPTH_MM {
            if worst.is_none_or(|(_, z)| c.z > z) {
                worst = Some((i, c.z));
            }
            continue;
        }
        let s = -scope.principal_distance_mm / c.z;
        let p = scope.image_mm_to_pixel(&Point2::new(c.x * s, c.y * s));
        if !(p.x.is_finite() && p.y.is_finite()) {
            return Err(SilhouetteError::InvalidMesh(format!(
                "vertex {i} projects to a non-finite pixel position ({p:?}): coordinates too large"
            )));
        }
        out.push(p);
    }
    if let Some((vertex, z_mm)) = worst {
        return Err(SilhouetteError::CrossesFocalPlane { vertex, z_mm });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::{cuboid, uv_sphere};
    use crate::pose::pose_from_euler312;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

    fn on_axis(z_mm: f64) -> Pose {
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, z_mm),
            UnitQuaternion::identity(),
        )
    }

    /// Image radius (px) of the silhouette of a sphere of radius `r` at distance `d` on the
    /// principal axis: the tangent cone has half-angle asin(r/d), so the radius on the image
    /// plane is PD·tan = PD·r/√(d² − r²).
    fn sphere_image_radius_px(scope: &Fluoroscope, r_mm: f64, d_mm: f64) -> f64 {
        scope.principal_distance_mm * r_mm
            / (d_mm * d_mm - r_mm * r_mm).sqrt()
            / scope.pixel_pitch_mm
    }

    /// Radius of the largest ball about the origin inside a convex mesh: the smallest distance
    /// from the centre to a face plane.
    fn inscribed_radius(mesh: &TriMesh) -> f64 {
        (0..mesh.triangles.len())
            .map(|i| {
                let [a, b, c] = mesh.corners(i);
                let n = (b - a).cross(&(c - a)).normalize();
                n.dot(&a.coords).abs()
            })
            .fold(f64::INFINITY, f64::min)
    }

    struct SphereCase {
        scope: Fluoroscope,
        sil: Silhouette,
        /// Projected vertices of the mesh (px).
        vertices_px: Vec<Point2<f64>>,
        centre_px: Point2<f64>,
        r_outer_px: f64,
        r_inner_px: f64,
    }

    /// A 40 mm sphere (96 stacks × 192 slices, 36 672 triangles) centred on the principal axis
    /// 850 mm from the focus; `offset_px` moves the principal point off the image centre.
    fn sphere_case(offset_px: Vector2<f64>) -> SphereCase {
        let base = Fluoroscope::paper_simulation();
        let scope = Fluoroscope {
            principal_offset_x_mm: offset_px.x * base.pixel_pitch_mm,
            principal_offset_y_mm: -offset_px.y * base.pixel_pitch_mm,
            ..base
        };
        let (r_mm, d_mm) = (40.0, 850.0);
        let mesh = uv_sphere(r_mm, 96, 192);
        let pose = on_axis(-d_mm);
        let sil = Silhouette::render(&mesh, &pose, &scope).unwrap();
        // The UV sphere is convex with its vertices on the sphere, so it lies between the ball
        // of radius `rho` (its inscribed ball) and the true ball: its silhouette lies between
        // the two balls' image circles. That is the faceting tolerance, derived not guessed.
        let rho = inscribed_radius(&mesh);
        SphereCase {
            vertices_px: mesh
                .vertices
                .iter()
                .map(|v| scope.project_to_pixel(&(pose * v)).unwrap())
                .collect(),
            centre_px: Point2::new(512.0, 512.0) + offset_px,
            r_outer_px: sphere_image_radius_px(&scope, r_mm, d_mm),
            r_inner_px: sphere_image_radius_px(&scope, rho, d_mm),
            scope,
            sil,
        }
    }

    fn distance_to_polygon(p: &Point2<f64>, poly: &[Point2<f64>]) -> (usize, f64) {
        let n = poly.len();
        (0..n)
            .map(|k| (k, segment_distance(p, &poly[k], &poly[(k + 1) % n])))
            .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
    }

    /// The projected winding says which triangles face the focus, as their normals do.
    #[test]
    fn projected_winding_tells_the_triangles_facing_the_focus() {
        let scope = Fluoroscope::paper_simulation();
        let pose = pose_from_euler312(Vector3::new(10.0, -20.0, -850.0), 0.3, -0.5, 1.1);
        for mesh in [
            uv_sphere(40.0, 48, 96),
            crate::model::parametric::tibial_component(crate::model::parametric::Detail::default()),
        ] {
            let px = project_vertices(&mesh, &pose, &scope).unwrap();
            let (mut front, mut back) = (0, 0);
            for t in &mesh.triangles {
                let Some(tri) = ProjectedTriangle::new(t.map(|k| px[k as usize])) else {
                    continue;
                };
                let [a, b, c] = t.map(|k| pose * mesh.vertices[k as usize]);
                let towards_focus = (b - a).cross(&(c - a)).dot(&a.coords) < 0.0;
                assert_eq!(tri.faces_focus, towards_focus);
                *if towards_focus { &mut front } else { &mut back } += 1;
            }
            assert!(front > 100 && back > 100, "{front} / {back}");
        }
    }

    #[test]
    fn sphere_subpixel_points_lie_on_the_circle_within_faceting() {
        let c = sphere_case(Vector2::zeros());
        let pts = c.sil.contour_points(&c.scope, ContourPrecision::Subpixel);
        let facet_px = c.r_outer_px - c.r_inner_px;
        // About 0.045 px for 96×192 at this size; a subpixel point off by more than the faceting
        // (e.g. the crack midpoint, up to 0.5 px) fails.
        assert!(facet_px < 0.05, "faceting bound {facet_px}");
        // The mesh is convex, so its exact silhouette is the convex hull of its projected
        // vertices: subpixel points must lie on it to rounding.
        let hull = convex_hull(c.vertices_px.clone());
        let (mut max_deficit, mut sum_deficit, mut max_hull): (f64, f64, f64) = (0.0, 0.0, 0.0);
        for p in &pts {
            let r = (p.pixel - c.centre_px).norm();
            assert!(
                r <= c.r_outer_px + 1e-9 && r >= c.r_inner_px - 1e-9,
                "point {:?} at radius {r}, expected within [{}, {}]",
                p.pixel,
                c.r_inner_px,
                c.r_outer_px
            );
            max_deficit = max_deficit.max(c.r_outer_px - r);
            sum_deficit += c.r_outer_px - r;
            let d = distance_to_polygon(&p.pixel, &hull).1;
            max_hull = max_hull.max(d);
            assert!(
                d <= 1e-6,
                "point {:?} is {d} px off the exact outline",
                p.pixel
            );
            // The crossed edge's normal is nearly radial (facets are 1.9° wide).
            let radial = (p.pixel - c.centre_px) / r;
            assert!(
                p.normal_px.dot(&radial) > 0.999,
                "normal {:?} vs radial {radial:?}",
                p.normal_px
            );
            assert!((p.normal_px.norm() - 1.0).abs() < 1e-12);
            // image_mm is consistent with the pixel position.
            assert!((c.scope.image_mm_to_pixel(&p.image_mm) - p.pixel).norm() < 1e-9);
        }
        eprintln!(
            "sphere R = {:.4} px, faceting band {facet_px:.4} px; subpixel: radius deficit mean {:.4} max {max_deficit:.4} px, \
             max distance to exact outline {max_hull:.1e} px, {} points",
            c.r_outer_px,
            sum_deficit / pts.len() as f64,
            pts.len()
        );
    }

    #[test]
    fn sphere_pixel_points_are_within_half_a_pixel_and_unbiased() {
        let c = sphere_case(Vector2::zeros());
        let pts = c.sil.contour_points(&c.scope, ContourPrecision::Pixel);
        let facet_px = c.r_outer_px - c.r_inner_px;
        // The true crossing is somewhere on the 1-px segment between the two centres, so the
        // midpoint is at most 0.5 px from it along the segment (radially ≤ 0.5 px).
        let mut sum = 0.0;
        let mut max_abs: f64 = 0.0;
        for p in &pts {
            let e = (p.pixel - c.centre_px).norm() - c.r_outer_px;
            assert!(
                e.abs() <= 0.5 + facet_px + 1e-9,
                "radial error {e} at {:?}",
                p.pixel
            );
            sum += e;
            max_abs = max_abs.max(e.abs());
        }
        // Reporting the inside (outside) centre instead of the crack would bias this by about
        // ∓0.5·E|cos φ| = ∓1/π ≈ ∓0.32 px.
        let mean = sum / pts.len() as f64;
        eprintln!(
            "pixel-level, centred: mean radial error vs circle {mean:.4} px, max |error| {max_abs:.4} px, {} points",
            pts.len()
        );
        assert!(mean.abs() < 0.05, "mean radial error {mean}");

        // Count: a convex silhouette has two horizontal boundary pairs per non-empty row and two
        // vertical ones per non-empty column; there are ≈ 2R of each, so ≈ 8R = 4·perimeter/π.
        let (w, h) = (c.sil.width_px(), c.sil.height_px());
        let rows = (0..h)
            .filter(|&j| (0..w).any(|i| c.sil.is_inside(i, j)))
            .count();
        let cols = (0..w)
            .filter(|&i| (0..h).any(|j| c.sil.is_inside(i, j)))
            .count();
        assert_eq!(pts.len(), 2 * (rows + cols));
        let expected = 4.0 * std::f64::consts::TAU * c.r_outer_px / std::f64::consts::PI;
        assert!(
            (pts.len() as f64 - expected).abs() <= 8.0,
            "{} points, expected ≈ {expected:.1}",
            pts.len()
        );
        // The disc area agrees with πR² to within a tenth of the perimeter.
        let disc = std::f64::consts::PI * c.r_outer_px.powi(2);
        assert!((c.sil.area_px() as f64 - disc).abs() < std::f64::consts::TAU * c.r_outer_px * 0.1);
    }

    #[test]
    fn pixel_points_are_unbiased_against_the_exact_outline() {
        // Bias measured against the mesh's own exact outline (the subpixel point of the same
        // crack; both lists come in the same order), so the faceting drops out. The crossing's
        // offset from the crack midpoint is spread uniformly over ±0.5 px, leaving a curvature
        // term ≈ 1/(24 R) < 1e-3 px and sampling noise. A centred circle repeats its error
        // pattern 8-fold (only ~N/8 independent cracks, σ ≈ 0.2/√165 ≈ 0.016 px), so average
        // over principal points at 9 sub-pixel positions to test the claim itself.
        let mut means = Vec::new();
        for a in 0..3 {
            for b in 0..3 {
                let offset = Vector2::new(a as f64 / 3.0 + 0.1, b as f64 / 3.0 + 0.17);
                let c = sphere_case(offset);
                let pix = c.sil.contour_points(&c.scope, ContourPrecision::Pixel);
                let sub = c.sil.contour_points(&c.scope, ContourPrecision::Subpixel);
                assert_eq!(pix.len(), sub.len());
                let sum: f64 = pix
                    .iter()
                    .zip(&sub)
                    .map(|(p, q)| {
                        assert!((p.pixel - q.pixel).norm() <= 0.5 + 1e-12);
                        (p.pixel - q.pixel).dot(&(q.pixel - c.centre_px).normalize())
                    })
                    .sum();
                means.push(sum / pix.len() as f64);
            }
        }
        let mean = means.iter().sum::<f64>() / means.len() as f64;
        eprintln!("pixel-level bias vs exact outline: per position {means:.4?}, mean {mean:.5} px");
        assert!(means.iter().all(|m| m.abs() < 0.05), "{means:?}");
        assert!(mean.abs() < 0.01, "mean bias {mean}");
    }

    /// Convex hull (counter-clockwise in the u-right/v-down frame as computed) by monotone chain.
    fn convex_hull(mut pts: Vec<Point2<f64>>) -> Vec<Point2<f64>> {
        pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
        let cross = |o: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>| (a - o).perp(&(b - o));
        let mut hull: Vec<Point2<f64>> = Vec::new();
        for pass in 0..2 {
            let start = hull.len();
            let iter: Box<dyn Iterator<Item = &Point2<f64>>> = if pass == 0 {
                Box::new(pts.iter())
            } else {
                Box::new(pts.iter().rev())
            };
            for p in iter {
                while hull.len() >= start + 2
                    && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0
                {
                    hull.pop();
                }
                hull.push(*p);
            }
            hull.pop();
        }
        hull
    }

    fn segment_distance(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> f64 {
        let d = b - a;
        let t = ((p - a).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
        (p - (a + t * d)).norm()
    }

    fn box_case() -> (Fluoroscope, TriMesh, Pose, Vec<Point2<f64>>) {
        let scope = Fluoroscope {
            principal_offset_x_mm: 2.5,
            principal_offset_y_mm: -1.5,
            ..Fluoroscope::paper_simulation()
        };
        let mesh = cuboid(Vector3::new(30.0, 20.0, 12.0));
        let pose = pose_from_euler312(Vector3::new(45.0, -30.0, -880.0), 0.4, -0.6, 0.9);
        let hull = convex_hull(
            mesh.vertices
                .iter()
                .map(|v| scope.project_to_pixel(&(pose * v)).unwrap())
                .collect(),
        );
        (scope, mesh, pose, hull)
    }

    #[test]
    fn box_subpixel_points_lie_on_the_projected_outline() {
        let (scope, mesh, pose, hull) = box_case();
        assert!(
            hull.len() >= 6,
            "an oblique box outline has 6 corners, got {}",
            hull.len()
        );
        let sil = Silhouette::render(&mesh, &pose, &scope).unwrap();
        let pts = sil.contour_points(&scope, ContourPrecision::Subpixel);
        assert!(pts.len() > 500);
        let n = hull.len();
        let mut max_d: f64 = 0.0;
        for p in &pts {
            let (k, d) = (0..n)
                .map(|k| (k, segment_distance(&p.pixel, &hull[k], &hull[(k + 1) % n])))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            max_d = max_d.max(d);
            assert!(d <= 1e-6, "point {:?} is {d} px off the outline", p.pixel);
            // Away from the corners the normal is the hull edge's outward normal. The hull is
            // ordered with positive perp in (u, v), so the outward normal is (dv, -du).
            let (a, b) = (hull[k], hull[(k + 1) % n]);
            let near_corner = (p.pixel - a).norm() < 1e-3 || (p.pixel - b).norm() < 1e-3;
            if !near_corner {
                let e = (b - a).normalize();
                let outward = Vector2::new(e.y, -e.x);
                assert!(
                    p.normal_px.dot(&outward) > 1.0 - 1e-9,
                    "normal {:?} vs {outward:?}",
                    p.normal_px
                );
            }
        }
        eprintln!(
            "box: {} subpixel points, max distance to outline {max_d:.2e} px",
            pts.len()
        );
    }

    /// The mask is drawn row span by row span; it must be exactly the per-pixel test
    /// ([`Silhouette::covers`] tests every triangle at the pixel centre) on the implants,
    /// whose many sliver triangles are what the spans are for.
    #[test]
    fn implant_masks_are_the_per_pixel_test_at_every_pixel() {
        use crate::synthetic::world::{SynthSettings, SyntheticWorld};
        let world = SyntheticWorld::new(SynthSettings {
            frames: 29,
            ..SynthSettings::default()
        })
        .unwrap();
        let scope = *world.renderer().scope();
        for k in [0, 14, 28] {
            let t = world.truth()[k];
            for (mesh, pose) in [
                (world.femoral_mesh(), t.camera_from_femoral),
                (world.tibial_mesh(), t.camera_from_tibial),
            ] {
                let sil = Silhouette::render(mesh, &pose, &scope).unwrap();
                let [c0, c1, r0, r1] = sil.bbox_px();
                let mut inside = 0;
                for j in r0.saturating_sub(2)..=(r1 + 2).min(sil.height_px() - 1) {
                    for i in c0.saturating_sub(2)..=(c1 + 2).min(sil.width_px() - 1) {
                        let p = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
                        assert_eq!(sil.is_inside(i, j), sil.covers(&p), "frame {k} ({i}, {j})");
                        inside += usize::from(sil.is_inside(i, j));
                    }
                }
                assert_eq!(inside, sil.area_px());
                assert!(inside > 5000, "frame {k}: {inside} px");
            }
        }
    }

    #[test]
    fn box_mask_is_the_exact_pixel_centre_test_and_its_area_matches_the_polygon() {
        let (scope, mesh, pose, hull) = box_case();
        let sil = Silhouette::render(&mesh, &pose, &scope).unwrap();
        let n = hull.len();
        // Signed distance to the hull (negative inside) decides each centre independently.
        let mut checked = 0;
        for j in 0..sil.height_px() {
            for i in 0..sil.width_px() {
                let p = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
                let inside =
                    (0..n).all(|k| (hull[(k + 1) % n] - hull[k]).perp(&(p - hull[k])) >= 0.0);
                let d = (0..n)
                    .map(|k| segment_distance(&p, &hull[k], &hull[(k + 1) % n]))
                    .fold(f64::INFINITY, f64::min);
                if d > 1e-7 {
                    assert_eq!(
                        sil.is_inside(i, j),
                        inside,
                        "pixel ({i}, {j}), {d} px from the outline"
                    );
                    checked += 1;
                }
                if d > 1e-7 && (i * 7 + j * 13) % 97 == 0 {
                    assert_eq!(sil.covers(&p), inside);
                }
            }
        }
        assert!(checked > 1_000_000);
        let area2: f64 = (0..n)
            .map(|k| hull[k].coords.perp(&hull[(k + 1) % n].coords))
            .sum();
        let area = 0.5 * area2.abs();
        let perimeter: f64 = (0..n).map(|k| (hull[(k + 1) % n] - hull[k]).norm()).sum();
        let diff = sil.area_px() as f64 - area;
        eprintln!(
            "box: mask {} px, polygon {area:.1} px², perimeter {perimeter:.1} px",
            sil.area_px()
        );
        assert!(
            diff.abs() <= perimeter,
            "mask area {} vs polygon {area}",
            sil.area_px()
        );
        // The pixel-level contour has the expected count for a convex outline, too.
        let pts = sil.contour_points(&scope, ContourPrecision::Pixel);
        let rows = (0..sil.height_px())
            .filter(|&j| (0..sil.width_px()).any(|i| sil.is_inside(i, j)))
            .count();
        let cols = (0..sil.width_px())
            .filter(|&i| (0..sil.height_px()).any(|j| sil.is_inside(i, j)))
            .count();
        assert_eq!(pts.len(), 2 * (rows + cols));
        let img = sil.to_image();
        assert_eq!(img.dimensions(), (1024, 1024));
        assert_eq!(
            img.pixels().filter(|p| p.0[0] == 255).count(),
            sil.area_px()
        );
    }

    #[test]
    fn concave_union_exit_chains_across_triangles() {
        // Two overlapping boxes form a non-convex "L": subpixel exits must chain across the
        // overlap and stop at the outer outline, never at an internal triangle edge.
        let scope = Fluoroscope::paper_simulation();
        let a = cuboid(Vector3::new(30.0, 8.0, 8.0));
        let mut b = cuboid(Vector3::new(8.0, 30.0, 8.0));
        for v in &mut b.vertices {
            v.x += 22.0;
            v.y += 22.0;
        }
        let mut mesh = a.clone();
        let off = mesh.vertices.len() as u32;
        mesh.vertices.extend(b.vertices.iter().copied());
        mesh.triangles.extend(
            b.triangles
                .iter()
                .map(|t| [t[0] + off, t[1] + off, t[2] + off]),
        );
        let pose = on_axis(-900.0);
        let sil = Silhouette::render(&mesh, &pose, &scope).unwrap();
        let hulls: Vec<Vec<Point2<f64>>> = [&a, &b]
            .iter()
            .map(|m| {
                convex_hull(
                    m.vertices
                        .iter()
                        .map(|v| scope.project_to_pixel(&(pose * v)).unwrap())
                        .collect(),
                )
            })
            .collect();
        for p in sil.contour_points(&scope, ContourPrecision::Subpixel) {
            // On the outline of the union: on some box's outline and not strictly inside the other.
            let on = |h: &Vec<Point2<f64>>| {
                (0..h.len())
                    .map(|k| segment_distance(&p.pixel, &h[k], &h[(k + 1) % h.len()]))
                    .fold(f64::INFINITY, f64::min)
            };
            let strictly_inside = |h: &Vec<Point2<f64>>| {
                (0..h.len()).all(|k| (h[(k + 1) % h.len()] - h[k]).perp(&(p.pixel - h[k])) > 1e-6)
            };
            let ok = (on(&hulls[0]) < 1e-6 && !strictly_inside(&hulls[1]))
                || (on(&hulls[1]) < 1e-6 && !strictly_inside(&hulls[0]));
            assert!(ok, "{:?} is not on the union's outline", p.pixel);
        }
    }

    #[test]
    fn errors_say_what_is_wrong() {
        let scope = Fluoroscope::paper_simulation();
        let mesh = cuboid(Vector3::new(20.0, 15.0, 10.0));

        let behind = on_axis(100.0);
        let e = Silhouette::render(&mesh, &behind, &scope).unwrap_err();
        assert!(
            matches!(e, SilhouetteError::CrossesFocalPlane { .. }),
            "{e}"
        );
        assert!(e.to_string().contains("focal plane"), "{e}");
        // Straddling the focus: some vertices in front, some behind.
        let e = Silhouette::render(&mesh, &on_axis(-5.0), &scope).unwrap_err();
        assert!(
            matches!(e, SilhouetteError::CrossesFocalPlane { z_mm, .. } if z_mm > -1.0),
            "{e}"
        );

        let aside = Isometry3::from_parts(
            Translation3::new(400.0, 0.0, -900.0),
            UnitQuaternion::identity(),
        );
        let e = Silhouette::render(&mesh, &aside, &scope).unwrap_err();
        assert!(matches!(e, SilhouetteError::OutsideImage { .. }), "{e}");
        assert!(e.to_string().contains("does not fit"), "{e}");
        // Touching the border also counts: the contour would be cut.
        // Centre 2 px from the border: the box overhangs it.
        let edge_x_mm = (512.0 - 2.0) * 0.3 * 900.0 / 1050.0;
        let touching = Isometry3::from_parts(
            Translation3::new(edge_x_mm, 0.0, -900.0),
            UnitQuaternion::identity(),
        );
        assert!(matches!(
            Silhouette::render(&mesh, &touching, &scope),
            Err(SilhouetteError::OutsideImage { .. })
        ));

        let mut nan = on_axis(-900.0);
        nan.translation.vector.x = f64::NAN;
        let e = Silhouette::render(&mesh, &nan, &scope).unwrap_err();
        assert!(matches!(e, SilhouetteError::InvalidPose { .. }), "{e}");
        let mut nan = on_axis(-900.0);
        nan.rotation =
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        assert!(matches!(
            Silhouette::render(&mesh, &nan, &scope),
            Err(SilhouetteError::InvalidPose { .. })
        ));

        // A 0.01 mm cube centred on the image centre (a pixel corner) covers no pixel centre.
        let tiny = cuboid(Vector3::new(0.005, 0.005, 0.005));
        let e = Silhouette::render(&tiny, &on_axis(-900.0), &scope).unwrap_err();
        assert!(matches!(e, SilhouetteError::Empty { .. }), "{e}");
        assert!(e.to_string().contains("empty"), "{e}");

        let mut broken = mesh.clone();
        broken.triangles[3][1] = 99;
        let e = Silhouette::render(&broken, &on_axis(-900.0), &scope).unwrap_err();
        assert!(e.to_string().contains("triangle 3"), "{e}");
        let mut broken = mesh.clone();
        broken.vertices[2].z = f64::INFINITY;
        assert!(matches!(
            Silhouette::render(&broken, &on_axis(-900.0), &scope),
            Err(SilhouetteError::InvalidMesh(_))
        ));
        let mut bad_scope = scope;
        bad_scope.pixel_pitch_mm = f64::NAN;
        assert!(matches!(
            Silhouette::render(&mesh, &on_axis(-900.0), &bad_scope),
            Err(SilhouetteError::Geometry(_))
        ));
    }

    /// Render + contour timing on a ~10k-triangle sphere filling a fair part of the image.
    /// Run with `cargo test --release --lib -- --ignored silhouette_timing --nocapture`.
    #[test]
    #[ignore]
    fn silhouette_timing() {
        let scope = Fluoroscope::paper_simulation();
        let mesh = uv_sphere(40.0, 70, 72);
        let pose = on_axis(-850.0);
        let reps = 20;
        let t = std::time::Instant::now();
        let mut n = 0;
        for _ in 0..reps {
            let sil = Silhouette::render(&mesh, &pose, &scope).unwrap();
            n += sil.contour_points(&scope, ContourPrecision::Subpixel).len();
        }
        let per = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        eprintln!(
            "{} triangles: render + subpixel contours {per:.2} ms ({} points)",
            mesh.triangles.len(),
            n / reps
        );
    }
}
