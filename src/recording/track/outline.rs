//! Projected model outlines for the image annotations: the silhouette of a mesh at a pose
//! ([`Silhouette::render`], the exact pixel-centre coverage the registration core and the
//! synthetic renderer share) traced into closed, ordered polylines and decimated.
//!
//! Why trace instead of [`Silhouette::contour_points`]: those points come in scan order, and
//! Foxglove draws a `LINE_LOOP` in point order, so the outline must be ordered along the
//! boundary. Marching squares over the pixel-centre lattice gives exactly that: every boundary
//! crossing lies midway between an inside and an outside pixel centre (the pixel-level
//! contour of [`ContourPrecision::Pixel`](crate::synthetic::silhouette::ContourPrecision)),
//! and each crossing joins exactly two cell segments, so the segments chain into loops.

use std::collections::HashMap;

use nalgebra::Point2;

use crate::imaging::Fluoroscope;
use crate::model::TriMesh;
use crate::pose::Pose;
use crate::synthetic::silhouette::{Silhouette, SilhouetteError};

/// Loops drawn per component are decimated to about this many points in total: enough to
/// follow the outline at Foxglove's zoom, small enough to keep a 7.5 fps recording lean.
pub const OUTLINE_POINT_BUDGET: usize = 300;

/// The closed outlines (outer boundary and holes) of `mesh` at `camera_from_model`, in
/// corrected-image pixels (pixel centres at `i + 0.5`), each loop in boundary order,
/// decimated to about [`OUTLINE_POINT_BUDGET`] points in total. Loops too short to survive
/// the decimation (specks) are left out.
pub fn projected_outline(
    mesh: &TriMesh,
    camera_from_model: &Pose,
    scope: &Fluoroscope,
) -> Result<Vec<Vec<Point2<f64>>>, SilhouetteError> {
    let silhouette = Silhouette::render(mesh, camera_from_model, scope)?;
    let loops = trace_loops(&silhouette);
    let total: usize = loops.iter().map(Vec::len).sum();
    let step = total.div_ceil(OUTLINE_POINT_BUDGET).max(1);
    Ok(loops
        .into_iter()
        .filter(|l| l.len() >= 3 * step)
        .map(|l| l.into_iter().step_by(step).collect())
        .collect())
}

/// Boundary loops of the silhouette's mask by marching squares on the pixel-centre lattice.
fn trace_loops(s: &Silhouette) -> Vec<Vec<Point2<f64>>> {
    let (w, h) = (s.width_px(), s.height_px());
    let inside = |i: usize, j: usize| s.is_inside(i, j);
    let [c0, c1, r0, r1] = s.bbox_px();
    // Edge ids: the crossing between centre (i, j) and its right neighbour is 2·(j·w + i),
    // with its lower neighbour 2·(j·w + i) + 1. Every crossing is interior to the image
    // (render() keeps the silhouette off the outermost pixel centres).
    let right = |i: usize, j: usize| 2 * (j * w + i) as u64;
    let down = |i: usize, j: usize| 2 * (j * w + i) as u64 + 1;
    let mut segments: Vec<(u64, u64)> = Vec::new();
    for j in r0.saturating_sub(1)..=r1.min(h.saturating_sub(2)) {
        for i in c0.saturating_sub(1)..=c1.min(w.saturating_sub(2)) {
            // Cell corners: a = (i, j), b = (i+1, j), c = (i+1, j+1), d = (i, j+1).
            let a = inside(i, j);
            let b = inside(i + 1, j);
            let c = inside(i + 1, j + 1);
            let d = inside(i, j + 1);
            let (top, rgt, bot, lft) = (right(i, j), down(i + 1, j), right(i, j + 1), down(i, j));
            let case = u8::from(a) | u8::from(b) << 1 | u8::from(c) << 2 | u8::from(d) << 3;
            match case {
                0 | 15 => {}
                1 | 14 => segments.push((lft, top)),
                2 | 13 => segments.push((top, rgt)),
                3 | 12 => segments.push((lft, rgt)),
                4 | 11 => segments.push((rgt, bot)),
                6 | 9 => segments.push((top, bot)),
                7 | 8 => segments.push((lft, bot)),
                // Saddles: diagonal corners inside; keep them apart (4-connected inside).
                5 => {
                    segments.push((lft, top));
                    segments.push((rgt, bot));
                }
                _ => {
                    // 10: b and d inside.
                    segments.push((top, rgt));
                    segments.push((lft, bot));
                }
            }
        }
    }
    let mut neighbours: HashMap<u64, [Option<usize>; 2]> = HashMap::new();
    for (k, &(p, q)) in segments.iter().enumerate() {
        for e in [p, q] {
            let slot = neighbours.entry(e).or_insert([None, None]);
            if slot[0].is_none() {
                slot[0] = Some(k);
            } else {
                slot[1] = Some(k);
            }
        }
    }
    let point = |e: u64| {
        let cell = (e / 2) as usize;
        let (i, j) = ((cell % w) as f64 + 0.5, (cell / w) as f64 + 0.5);
        if e.is_multiple_of(2) {
            Point2::new(i + 0.5, j)
        } else {
            Point2::new(i, j + 0.5)
        }
    };
    let mut used = vec![false; segments.len()];
    let mut loops = Vec::new();
    // Start points in scan order: deterministic output whatever the map's order.
    for start in 0..segments.len() {
        if used[start] {
            continue;
        }
        let mut poly = Vec::new();
        let (first, mut at) = segments[start];
        used[start] = true;
        poly.push(point(first));
        let mut current = start;
        while at != first {
            poly.push(point(at));
            let next = neighbours
                .get(&at)
                .into_iter()
                .flatten()
                .flatten()
                .copied()
                .find(|&k| k != current && !used[k]);
            let Some(k) = next else { break };
            used[k] = true;
            let (p, q) = segments[k];
            at = if p == at { q } else { p };
            current = k;
        }
        loops.push(poly);
    }
    loops
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::pose_from_euler312;
    use nalgebra::Vector3;

    fn cube(half_mm: f64) -> TriMesh {
        TriMesh::cuboid(Vector3::repeat(half_mm))
    }

    #[test]
    fn a_face_on_cube_outlines_as_one_ordered_square() {
        let scope = Fluoroscope {
            width_px: 256,
            height_px: 256,
            ..Fluoroscope::paper_simulation()
        };
        let pose = pose_from_euler312(Vector3::new(3.0, -2.0, -850.0), 0.0, 0.0, 0.0);
        let mesh = cube(10.0);
        let loops = projected_outline(&mesh, &pose, &scope).expect("renders");
        assert_eq!(loops.len(), 1, "one outer boundary, no holes");
        let sil = Silhouette::render(&mesh, &pose, &scope).expect("renders");
        let [c0, c1, r0, r1] = sil.bbox_px();
        let poly = &loops[0];
        assert!(poly.len() >= 20 && poly.len() <= OUTLINE_POINT_BUDGET + 4);
        // Every point lies on the crack around the inside pixels' box.
        let (x0, x1) = (c0 as f64, c1 as f64 + 1.0);
        let (y0, y1) = (r0 as f64, r1 as f64 + 1.0);
        for p in poly {
            let on_x = (p.x - x0).abs() < 1e-9 || (p.x - x1).abs() < 1e-9;
            let on_y = (p.y - y0).abs() < 1e-9 || (p.y - y1).abs() < 1e-9;
            assert!(on_x || on_y, "{p} off the box {x0}..{x1} × {y0}..{y1}");
        }
        // Ordered: consecutive points are close (decimated steps), never across the square.
        let step = (2.0 * ((x1 - x0) + (y1 - y0))) / poly.len() as f64;
        for k in 0..poly.len() {
            let d = (poly[(k + 1) % poly.len()] - poly[k]).norm();
            assert!(d <= 2.0 * step + 1.5, "jump of {d} px at {k} (step {step})");
        }
    }

    #[test]
    fn a_pose_behind_the_focus_is_an_error_not_an_outline() {
        let scope = Fluoroscope::paper_simulation();
        let pose = pose_from_euler312(Vector3::new(0.0, 0.0, 850.0), 0.0, 0.0, 0.0);
        assert!(projected_outline(&cube(10.0), &pose, &scope).is_err());
    }
}
