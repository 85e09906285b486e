//! Edge support of a pose: how well the outline a pose predicts lies on the dark-to-bright
//! edges of a frame, measured cheaply enough to try several warm starts per frame before the
//! contour detection commits to one band.
//!
//! The outline is the set of the mesh's *contour generator* edges (Sec. II-C's silhouette):
//! edges between a triangle facing the X-ray focus and one facing away. No silhouette is
//! rasterised: a pose costs one transform of the vertices and a pass over the edges
//! (~0.1 ms for a 5000-triangle implant), against ~3 ms for a rendered silhouette. Edges on
//! folds inside the outline are included; their contrast has the same sign (thicker metal on
//! the side of the front face), so they add support at the right pose and none elsewhere.

use std::collections::HashMap;

use nalgebra::{Point2, Point3, Vector2};

use crate::imaging::{Fluoroscope, FrameRef};
use crate::model::TriMesh;
use crate::pose::Pose;

/// How far either side of an outline edge the frame is sampled (pixels): beyond the blur of
/// the edge (~1.5 px), within the thinnest flange seen in the chair rise (~6 px).
const SIDE_PX: f64 = 3.0;

/// A mesh's edges with the triangles on either side, for [`OutlineEdges::support`].
#[derive(Debug, Clone)]
pub struct OutlineEdges {
    /// Per edge: its two vertices and the third vertex of each adjacent triangle
    /// (`u32::MAX` for an open edge with one triangle).
    edges: Vec<[u32; 4]>,
}

impl OutlineEdges {
    /// Indexes the edges of `mesh` (once per mesh; a few milliseconds).
    pub fn new(mesh: &TriMesh) -> Self {
        let mut by_edge: HashMap<(u32, u32), [u32; 4]> = HashMap::new();
        for t in &mesh.triangles {
            for k in 0..3 {
                let (a, b, opposite) = (t[k], t[(k + 1) % 3], t[(k + 2) % 3]);
                let key = (a.min(b), a.max(b));
                by_edge
                    .entry(key)
                    .and_modify(|e| {
                        if e[3] == u32::MAX {
                            e[3] = opposite;
                        }
                    })
                    .or_insert([a, b, opposite, u32::MAX]);
            }
        }
        let mut edges: Vec<[u32; 4]> = by_edge.into_values().collect();
        // Deterministic order (the map's is not): the sum below is then bit-reproducible.
        edges.sort_unstable();
        Self { edges }
    }

    /// Mean contrast across the outline `camera_from_model` predicts on `frame`: per
    /// outline edge, `(I_out − I_in) / (I_out + I_in)` from samples [`SIDE_PX`] either side
    /// of its midpoint, weighted by the edge's projected length. Metal is dark, so an outline
    /// on its silhouette scores well above zero and one off it near zero (measured on the
    /// synthetic rise: ~0.5 femoral, ~0.3 tibial at the truth; ≥ 0.8 of that within 5 px,
    /// mostly ≤ 0.4 of it 10–30 px off).
    /// `None` when no outline edge projects onto the frame (a vertex behind the focus, or
    /// the outline off the frame).
    pub fn support(
        &self,
        mesh: &TriMesh,
        camera_from_model: &Pose,
        scope: &Fluoroscope,
        frame: FrameRef<'_>,
    ) -> Option<f64> {
        let outline = self.outline(mesh, camera_from_model, scope)?;
        let (mut sum, mut weight) = (0.0, 0.0);
        for e in &outline {
            let (Some(outside), Some(inside)) = (
                sample(frame, &(e.pixel + SIDE_PX * e.normal)),
                sample(frame, &(e.pixel - SIDE_PX * e.normal)),
            ) else {
                continue;
            };
            sum += e.length_px * (outside - inside) / (outside + inside + 1.0);
            weight += e.length_px;
        }
        (weight > 0.0).then(|| sum / weight)
    }

    /// The outline `camera_from_model` predicts: one sample per contour-generator edge, at
    /// its projected midpoint, with its outward normal and projected length. `None` if a
    /// vertex does not project (behind the focus).
    fn outline(
        &self,
        mesh: &TriMesh,
        camera_from_model: &Pose,
        scope: &Fluoroscope,
    ) -> Option<Vec<OutlineSample>> {
        let in_camera: Vec<Point3<f64>> = mesh
            .vertices
            .iter()
            .map(|v| camera_from_model * v)
            .collect();
        let pixels: Vec<Point2<f64>> = in_camera
            .iter()
            .map(|v| scope.project_to_pixel(v))
            .collect::<Option<_>>()?;
        // Which side of the plane through `a, b, c` the focus (the camera origin) is on.
        let faces_focus = |a: u32, b: u32, c: u32| {
            let [a, b, c] = [a, b, c].map(|k| in_camera[k as usize]);
            (b - a).cross(&(c - a)).dot(&a.coords) < 0.0
        };
        let mut samples = Vec::new();
        for &[a, b, c, d] in &self.edges {
            if d != u32::MAX && faces_focus(a, b, c) == faces_focus(b, a, d) {
                continue;
            }
            let (pa, pb) = (pixels[a as usize], pixels[b as usize]);
            let along = pb - pa;
            let length = along.norm();
            if length <= 1e-9 {
                continue;
            }
            // Outward: away from the adjacent triangle's third corner (both triangles of a
            // contour-generator edge project onto the same side of it).
            let mut normal = Vector2::new(along.y, -along.x) / length;
            if normal.dot(&(pixels[c as usize] - pa)) > 0.0 {
                normal = -normal;
            }
            samples.push(OutlineSample {
                pixel: pa + 0.5 * along,
                normal,
                length_px: length,
            });
        }
        Some(samples)
    }
}

/// One contour-generator edge of a predicted outline.
#[derive(Debug, Clone, Copy)]
struct OutlineSample {
    pixel: Point2<f64>,
    normal: Vector2<f64>,
    length_px: f64,
}

/// Bilinear sample at pixel position `p` (centres at `k + ½`); `None` off the frame.
fn sample(frame: FrameRef<'_>, p: &Point2<f64>) -> Option<f64> {
    let (w, h) = (frame.width as usize, frame.height as usize);
    let (x, y) = (p.x - 0.5, p.y - 0.5);
    if !(x >= 0.0 && y >= 0.0 && x < (w - 1) as f64 && y < (h - 1) as f64) {
        return None;
    }
    let (i, j) = (x as usize, y as usize);
    let (fx, fy) = (x - i as f64, y - j as f64);
    let at = |i: usize, j: usize| frame.pixels.get(j * w + i).map(|&v| v as f64);
    let (p00, p10, p01, p11) = (at(i, j)?, at(i + 1, j)?, at(i, j + 1)?, at(i + 1, j + 1)?);
    let top = p00 + fx * (p10 - p00);
    let bottom = p01 + fx * (p11 - p01);
    Some(top + fy * (bottom - top))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::world::{SynthSettings, SyntheticWorld};
    use nalgebra::{Translation3, Vector3};

    /// On a rendered chair-rise frame the true pose has clearly more support than the same
    /// pose moved by 8 mm in the image plane or turned by 5°, and support falls as the offset
    /// grows: what choosing among warm starts relies on.
    #[test]
    fn the_true_pose_has_the_most_support() {
        let settings = SynthSettings {
            frames: 29,
            distortion: false,
            ..SynthSettings::default()
        };
        let mut world = SyntheticWorld::new(settings).expect("world");
        let scope = *world.renderer().scope();
        let frame = world.render_frame(14).expect("frame");
        let truth = world.truth()[14];
        for (mesh, pose) in [
            (world.femoral_mesh(), truth.camera_from_femoral),
            (world.tibial_mesh(), truth.camera_from_tibial),
        ] {
            let edges = OutlineEdges::new(mesh);
            let at = |p: &Pose| {
                edges
                    .support(mesh, p, &scope, frame.view())
                    .expect("support")
            };
            let best = at(&pose);
            assert!(best > 0.05, "support at the truth {best}");
            let shifted = |mm: f64| Translation3::new(mm, 0.0, 0.0) * pose;
            let (near, far) = (at(&shifted(2.0)), at(&shifted(8.0)));
            assert!(near < best && far < near, "{best} > {near} > {far}");
            assert!(far < 0.5 * best, "8 mm off: {far} against {best}");
            let centre = pose * mesh.volume_centroid();
            let turn = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(
                0.0,
                0.0,
                5f64.to_radians(),
            ));
            let turned = Translation3::from(centre.coords)
                * turn
                * Translation3::from(-centre.coords)
                * pose;
            assert!(at(&turned) < best, "turned by 5°");
        }
    }

    /// A pose whose mesh lies behind the focus, or whose outline falls off the frame, gives
    /// no support rather than a number.
    #[test]
    fn no_support_off_the_frame() {
        let settings = SynthSettings {
            frames: 2,
            distortion: false,
            ..SynthSettings::default()
        };
        let mut world = SyntheticWorld::new(settings).expect("world");
        let scope = *world.renderer().scope();
        let frame = world.render_frame(0).expect("frame");
        let mesh = world.femoral_mesh();
        let edges = OutlineEdges::new(mesh);
        let behind = Translation3::new(0.0, 0.0, 2000.0) * world.truth()[0].camera_from_femoral;
        assert!(edges.support(mesh, &behind, &scope, frame.view()).is_none());
        let aside = Translation3::new(5000.0, 0.0, 0.0) * world.truth()[0].camera_from_femoral;
        assert!(edges.support(mesh, &aside, &scope, frame.view()).is_none());
    }
}
