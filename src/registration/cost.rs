//! The registration cost of Eq. (1)–(3): `E = Σ d_i²`, `RMSD = sqrt(E/N)`, with `d_i` the
//! signed minimum distance between the ray through contour point `i` and the model surface.
//!
//! Jacobian by the envelope theorem (notes §1): at an interior minimiser `λ*` the derivative of
//! `φ` along the ray vanishes, so `λ*` may be held fixed and `∂d/∂θ = ∇φ(X*)·∂X*/∂θ`. For the
//! camera-frame increment used by the optimisers (rotate by `ω` about the model centroid `c`,
//! then translate by `v`, see [`crate::pose::apply_camera_increment`]) and `g = R∇φ`:
//! `∂d/∂ω = g × (x* − c)` and `∂d/∂v = −g`.

use nalgebra::{Point2, Point3, Vector3};

use super::distance_map::{DistanceMap, MapView};
use super::ray_search::{FieldSource, RayMinimum, SearchScratch};
use super::silhouette_aid::CoarseSilhouette;
use crate::contours::ContourPoint;
use crate::imaging::Fluoroscope;
use crate::model::TriMesh;
use crate::parallel::joined;
use crate::pose::Pose;

/// The rays [`Hints::Sparse`] searches, chosen in image space (the first point in each
/// [`SPARSE_CELL_PX`] square, so that every stretch of contour is covered whatever the order of
/// the points), and for every point its two nearest searched points.
fn sparse_plan(px: &[Point2<f64>]) -> (Vec<u32>, Vec<[u32; 2]>) {
    let mut seen = std::collections::HashSet::new();
    let searched: Vec<u32> = px
        .iter()
        .enumerate()
        .filter(|(_, p)| {
            seen.insert((
                (p.x / SPARSE_CELL_PX).floor() as i64,
                (p.y / SPARSE_CELL_PX).floor() as i64,
            ))
        })
        .map(|(i, _)| i as u32)
        .collect();
    let at: Vec<Point2<f64>> = searched.iter().map(|&i| px[i as usize]).collect();
    let near = nearest_two_in(&at, px)
        .into_iter()
        .map(|pair| {
            pair.map(|k| {
                if k == NONE {
                    NONE
                } else {
                    searched[k as usize]
                }
            })
        })
        .collect();
    (searched, near)
}

/// `∂d/∂(ω, v)` of a ray minimum for the centroid increment (module docs): with
/// `g = R∇φ`, `(g × (x* − c), −g)`.
#[inline]
fn jacobian_row(
    rot: &nalgebra::Rotation3<f64>,
    m: &RayMinimum,
    d: &Vector3<f64>,
    c_cam: &Point3<f64>,
) -> [f64; 6] {
    let g = rot * m.gradient_model;
    let x = Point3::from(d * m.lambda_mm);
    let w = g.cross(&(x - c_cam));
    [w.x, w.y, w.z, -g.x, -g.y, -g.z]
}

/// Marks "no point found" in [`nearest_two_in`].
const NONE: u32 = u32::MAX;

/// For every query point, the indices of its two nearest points of `set` within about two
/// bucket widths (the nearest repeated if there is only one, [`NONE`] if there is none).
fn nearest_two_in(set: &[Point2<f64>], queries: &[Point2<f64>]) -> Vec<[u32; 2]> {
    // Bucket size adapted to the set's spacing: wide enough that 3 × 3 buckets hold two.
    const CELL_PX: f64 = 24.0;
    let key = |p: &Point2<f64>| {
        (
            (p.x / CELL_PX).floor() as i64,
            (p.y / CELL_PX).floor() as i64,
        )
    };
    let mut buckets: std::collections::HashMap<(i64, i64), Vec<u32>> =
        std::collections::HashMap::new();
    for (k, p) in set.iter().enumerate() {
        buckets.entry(key(p)).or_default().push(k as u32);
    }
    queries
        .iter()
        .map(|p| {
            let (kx, ky) = key(p);
            let mut best = [(f64::INFINITY, NONE); 2];
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for &k in buckets
                        .get(&(kx + dx, ky + dy))
                        .map(Vec::as_slice)
                        .unwrap_or(&[])
                    {
                        let d2 = (set[k as usize] - p).norm_squared();
                        if d2 < best[0].0 {
                            best[1] = best[0];
                            best[0] = (d2, k);
                        } else if d2 < best[1].0 {
                            best[1] = (d2, k);
                        }
                    }
                }
            }
            if !best[1].0.is_finite() {
                best[1] = best[0];
            }
            [best[0].1, best[1].1]
        })
        .collect()
}

/// Side of the image squares in each of which [`Hints::Sparse`] searches one ray globally
/// (pixels; contour points are about a pixel apart, so roughly every 4th–6th point).
pub const SPARSE_CELL_PX: f64 = 4.0;

/// Binning of the silhouette rendered for the aided coarse stage.
const AID_BINNING: u32 = 4;

/// How much wider than the image the aid's canvas is, so that a model that strays partly out
/// of the field during a coarse step is still rendered whole.
const AID_CANVAS_FACTOR: u32 = 3;

/// The fluoroscope with `k × k` pixels binned into one, on a canvas `m` times the image's
/// width and height about the same centre (same geometry, principal offsets unchanged).
fn binned_scope(scope: &Fluoroscope, k: u32, m: u32) -> Fluoroscope {
    Fluoroscope {
        pixel_pitch_mm: scope.pixel_pitch_mm * k as f64,
        width_px: (scope.width_px * m).div_ceil(k),
        height_px: (scope.height_px * m).div_ceil(k),
        ..*scope
    }
}

/// Position on the binned canvas of a full-resolution pixel position.
fn to_canvas(p: &Point2<f64>, scope: &Fluoroscope, canvas: &Fluoroscope, k: u32) -> Point2<f64> {
    Point2::new(
        (p.x - 0.5 * scope.width_px as f64) / k as f64 + 0.5 * canvas.width_px as f64,
        (p.y - 0.5 * scope.height_px as f64) / k as f64 + 0.5 * canvas.height_px as f64,
    )
}

/// Where each ray's minimum search starts.
#[derive(Debug, Clone, Copy)]
pub enum Hints<'a> {
    /// Global search on every ray.
    Global,
    /// Descent from these minimisers (ray parameters, mm, of the best basin and of a tracked
    /// second basin; NaN means none).
    From(&'a [[f64; 2]]),
    /// As `From`, for a model translated by this camera-frame vector since the hints were
    /// found: each minimiser moves by about `shift·d_i` along its ray.
    Shifted(&'a [[f64; 2]], Vector3<f64>),
    /// A global search on one ray per [`SPARSE_CELL_PX`] square; every other ray descends from the
    /// basins its two nearest searched rays found (and from its own hint, if given). The basin
    /// structure along a contour changes slowly, so this finds each ray's global minimum for a
    /// fraction of the cost of searching every ray.
    Sparse(Option<&'a [[f64; 2]]>),
}

/// Residuals, Jacobian and minimisers of one cost evaluation.
#[derive(Debug, Clone, Default)]
pub struct Evaluation {
    /// Signed distances `d_i` (mm).
    pub residuals: Vec<f64>,
    /// `∂d_i/∂(ω, v)` for the centroid increment (rad, mm); empty unless requested.
    pub jacobian: Vec<[f64; 6]>,
    /// Ray parameters of the minimisers (mm) and of any tracked second basin (NaN if none),
    /// usable as hints for the next evaluation.
    pub lambdas: Vec<[f64; 2]>,
    /// Rays whose minimum came from the fine band field.
    pub fine_rays: usize,
    /// Rays whose minimum came from the coarse field.
    pub coarse_rays: usize,
    /// Rays that missed the map's box.
    pub outside_rays: usize,
}

impl Evaluation {
    /// `E = Σ d_i²` (Eq. 1).
    pub fn sum_squares(&self) -> f64 {
        self.residuals.iter().map(|d| d * d).sum()
    }

    /// `RMSD = sqrt(E/N)` (Eq. 3), mm.
    pub fn rmsd_mm(&self) -> f64 {
        if self.residuals.is_empty() {
            return f64::INFINITY;
        }
        (self.sum_squares() / self.residuals.len() as f64).sqrt()
    }
}

/// The cost of one component against one contour set (a clone evaluates on its own, e.g.
/// on another thread).
#[derive(Clone)]
pub struct RayCost<'m> {
    map: &'m DistanceMap,
    view: MapView<'m>,
    centroid_model: Point3<f64>,
    directions_camera: Vec<Vector3<f64>>,
    scratch: SearchScratch,
    /// Contour pixels and the fluoroscope, when the rays came from image points.
    image: Option<(Fluoroscope, Vec<Point2<f64>>)>,
    /// The model mesh, for the silhouette-aided coarse stage.
    aid_mesh: Option<&'m TriMesh>,
    /// The rays [`Hints::Sparse`] searches globally (ascending).
    sparse_searched: Vec<u32>,
    /// Each ray's two nearest rays among those.
    sparse_neighbours: Vec<[u32; 2]>,
    /// Threads an evaluation splits its rays over ([`RayCost::with_threads`]).
    threads: usize,
}

/// Fewest rays per thread worth a thread of their own: a scoped thread costs ~20 µs to start,
/// a ray search ~0.5–1 µs (tracking) to ~10 µs (global).
const MIN_RAYS_PER_THREAD: usize = 200;

/// `f(i, scratch)` for `i` in `0..n`, in order, over up to `threads` scoped threads (the
/// calling one included) each with its own scratch. Each ray's search depends on its index
/// alone, so the result is the same as on one thread, bit for bit.
fn map_rays<T: Send>(
    n: usize,
    threads: usize,
    scratch: &mut SearchScratch,
    f: &(dyn Fn(usize, &mut SearchScratch) -> T + Sync),
) -> Vec<T> {
    let threads = threads.min(n / MIN_RAYS_PER_THREAD).max(1);
    if threads == 1 {
        return (0..n).map(|i| f(i, scratch)).collect();
    }
    let chunk = n.div_ceil(threads);
    std::thread::scope(|s| {
        let rest: Vec<_> = (1..threads)
            .map(|t| {
                s.spawn(move || {
                    let mut own = SearchScratch::default();
                    (t * chunk..((t + 1) * chunk).min(n))
                        .map(|i| f(i, &mut own))
                        .collect::<Vec<T>>()
                })
            })
            .collect();
        let mut out: Vec<T> = (0..chunk.min(n)).map(|i| f(i, scratch)).collect();
        for h in rest {
            out.extend(joined(h));
        }
        out
    })
}

impl<'m> RayCost<'m> {
    /// Rays through `points` (image-plane mm) of a fluoroscope, against `map`.
    pub fn new(map: &'m DistanceMap, scope: &Fluoroscope, points: &[ContourPoint]) -> Self {
        let dirs = points
            .iter()
            .map(|p| scope.ray_direction(&p.image_mm).into_inner())
            .collect();
        let mut cost = Self::from_directions(map, dirs);
        let pixels: Vec<Point2<f64>> = points.iter().map(|p| p.pixel).collect();
        cost.image = Some((*scope, pixels));
        cost
    }

    /// Enables the silhouette-aided coarse stage (see [`super::silhouette_aid`]): `mesh` must
    /// be the mesh the distance map was built from. Only rays made from image points qualify.
    pub fn with_silhouette_aid(mut self, mesh: &'m TriMesh) -> Self {
        self.aid_mesh = Some(mesh);
        self
    }

    /// Every `step`-th ray (for a cheaper coarse stage), keeping image points and aid.
    pub fn subset(&self, step: usize) -> RayCost<'m> {
        let step = step.max(1);
        let mut sub = Self::from_directions(
            self.map,
            self.directions_camera
                .iter()
                .step_by(step)
                .copied()
                .collect(),
        );
        sub.image = self
            .image
            .as_ref()
            .map(|(scope, px)| (*scope, px.iter().step_by(step).copied().collect()));
        sub.aid_mesh = self.aid_mesh;
        sub.threads = self.threads;
        sub
    }

    /// Hints for every ray of `self` from the minimisers of another cost's rays — a subset of
    /// these contour points, or the previous frame's: each ray takes those of the nearest of
    /// the other rays in the image (neighbouring contour points graze the model at nearby
    /// points). NaN where either cost lacks image points.
    pub fn hints_from_nearest(&self, sub: &RayCost<'_>, sub_lambdas: &[[f64; 2]]) -> Vec<[f64; 2]> {
        let none = vec![[f64::NAN; 2]; self.len()];
        let (Some((_, px)), Some((_, sub_px))) = (self.image.as_ref(), sub.image.as_ref()) else {
            return none;
        };
        if sub_px.is_empty() || sub_px.len() != sub_lambdas.len() {
            return none;
        }
        nearest_two_in(sub_px, px)
            .into_iter()
            .map(|[k, _]| {
                sub_lambdas
                    .get(k as usize)
                    .copied()
                    .unwrap_or([f64::NAN; 2])
            })
            .collect()
    }

    /// Whether the silhouette-aided coarse stage is available.
    pub fn has_silhouette_aid(&self) -> bool {
        self.aid_mesh.is_some() && self.image.is_some()
    }

    /// Rays with the given unit directions (camera frame) from the focus.
    pub fn from_directions(map: &'m DistanceMap, directions_camera: Vec<Vector3<f64>>) -> Self {
        Self {
            map,
            view: map.view(),
            centroid_model: map.centroid_model(),
            directions_camera,
            scratch: SearchScratch::default(),
            image: None,
            aid_mesh: None,
            sparse_searched: Vec::new(),
            sparse_neighbours: Vec::new(),
            threads: 1,
        }
    }

    /// Splits each evaluation's ray searches over `threads` threads (at least 200 rays each;
    /// 1, the default, for none). For a stage on the pipeline's critical path whose partner
    /// has finished and left a core idle; the results are the same, bit for bit.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The distance map.
    pub fn map(&self) -> &'m DistanceMap {
        self.map
    }

    /// Number of rays (contour points).
    pub fn len(&self) -> usize {
        self.directions_camera.len()
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.directions_camera.is_empty()
    }

    /// Ray directions (camera frame).
    pub fn directions(&self) -> &[Vector3<f64>] {
        &self.directions_camera
    }

    /// Model centroid in the camera frame at `pose`: the centre of the optimisers' rotations
    /// and the G of the depth line (Sec. II-D2).
    pub fn centroid_camera(&self, pose: &Pose) -> Point3<f64> {
        pose * self.centroid_model
    }

    /// Evaluates all rays at `pose` into `out` (buffers reused).
    pub fn evaluate_into(
        &mut self,
        pose: &Pose,
        hints: Hints<'_>,
        jacobian: bool,
        out: &mut Evaluation,
    ) {
        let n = self.directions_camera.len();
        out.residuals.clear();
        out.jacobian.clear();
        out.lambdas.clear();
        out.fine_rays = 0;
        out.coarse_rays = 0;
        out.outside_rays = 0;
        let rot = pose.rotation.to_rotation_matrix();
        let rot_t = rot.transpose();
        // The focus (camera origin) in model coordinates.
        let origin_model = Point3::from(-(rot_t * pose.translation.vector));
        let c_cam = self.centroid_camera(pose);
        // Sparse: the searched rays first, so that the others can start from their basins.
        // The sparse plan is built on first use: a tracker that never asks for it pays nothing.
        if matches!(hints, Hints::Sparse(_))
            && self.sparse_neighbours.is_empty()
            && let Some((_, px)) = &self.image
        {
            (self.sparse_searched, self.sparse_neighbours) = sparse_plan(px);
        }
        let Self {
            view,
            directions_camera,
            scratch,
            sparse_searched,
            sparse_neighbours,
            threads,
            ..
        } = self;
        let (view, directions_camera, sparse_neighbours) =
            (&*view, &*directions_camera, &*sparse_neighbours);
        let mut searched: Vec<[f64; 2]> = Vec::new();
        if let Hints::Sparse(_) = hints
            && sparse_neighbours.len() == n
        {
            searched = vec![[f64::NAN; 2]; n];
            let found = map_rays(sparse_searched.len(), *threads, scratch, &|k, scratch| {
                let e = rot_t * directions_camera[sparse_searched[k] as usize];
                let m = view.global_minimum_probed(&origin_model, &e, scratch);
                [m.lambda_mm, m.other_lambda_mm]
            });
            for (&i, m) in sparse_searched.iter().zip(found) {
                searched[i as usize] = m;
            }
        }
        let searched = &searched;
        let minimum = |i: usize, scratch: &mut SearchScratch| {
            let d = directions_camera[i];
            let e = rot_t * d;
            let hint = match hints {
                Hints::Global | Hints::Sparse(_) => None,
                Hints::From(h) => h.get(i).copied().filter(|t| t[0].is_finite()),
                Hints::Shifted(h, s) => h
                    .get(i)
                    .copied()
                    .filter(|t| t[0].is_finite())
                    .map(|t| t.map(|x| x + s.dot(&d))),
            };
            match hints {
                // Without image positions there are no neighbours to borrow from: search all.
                Hints::Sparse(_) if sparse_neighbours.len() != n => {
                    view.global_minimum_probed(&origin_model, &e, scratch)
                }
                Hints::Sparse(own) if searched.len() == n => {
                    if searched[i][0].is_finite() {
                        // Repeat the searched ray's minimum from its basin (exact, cheap).
                        view.ray_minimum_from(&origin_model, &e, &searched[i], scratch)
                    } else {
                        let [a, b] = sparse_neighbours.get(i).copied().unwrap_or([NONE; 2]);
                        let own = own.and_then(|h| h.get(i)).copied().unwrap_or([f64::NAN; 2]);
                        let basin =
                            |k: u32| searched.get(k as usize).copied().unwrap_or([f64::NAN; 2]);
                        let (a, b) = (basin(a), basin(b));
                        let starts = [a[0], b[0], a[1], b[1], own[0], own[1]];
                        if starts.iter().any(|t| t.is_finite()) {
                            view.ray_minimum_from(&origin_model, &e, &starts, scratch)
                        } else {
                            // No searched ray nearby and no hint: search this one too.
                            view.global_minimum_probed(&origin_model, &e, scratch)
                        }
                    }
                }
                _ => view.ray_minimum(&origin_model, &e, hint, scratch),
            }
        };
        let minima = map_rays(n, *threads, scratch, &minimum);
        for (i, m) in minima.into_iter().enumerate() {
            let d = directions_camera[i];
            match m.source {
                FieldSource::Fine => out.fine_rays += 1,
                FieldSource::Coarse => out.coarse_rays += 1,
                FieldSource::Outside => out.outside_rays += 1,
            }
            out.residuals.push(m.distance_mm);
            out.lambdas.push([m.lambda_mm, m.other_lambda_mm]);
            if jacobian {
                out.jacobian.push(jacobian_row(&rot, &m, &d, &c_cam));
            }
        }
    }

    /// Evaluates all rays at `pose`.
    pub fn evaluate(&mut self, pose: &Pose, hints: Hints<'_>, jacobian: bool) -> Evaluation {
        let mut out = Evaluation::default();
        self.evaluate_into(pose, hints, jacobian, &mut out);
        out
    }

    /// Evaluates with Jacobian; with `aided`, crossing rays are scored by their depth inside the
    /// projected silhouette where that is larger (the coarse stage of [`super::lm::solve`]).
    /// Returns how many rays were rescored.
    pub fn evaluate_stage_into(
        &mut self,
        pose: &Pose,
        hints: Hints<'_>,
        aided: bool,
        out: &mut Evaluation,
    ) -> usize {
        self.evaluate_into(pose, hints, true, out);
        if !aided {
            return 0;
        }
        let (Some(mesh), Some((scope, pixels))) = (self.aid_mesh, self.image.as_ref()) else {
            return 0;
        };
        // A coarse stage needs only a coarse silhouette: render it binned.
        let k = AID_BINNING;
        let binned = binned_scope(scope, k, AID_CANVAS_FACTOR);
        // The model may leave the image during a coarse step; then there is nothing to add.
        let Some(sil) = CoarseSilhouette::render(mesh, pose, &binned) else {
            tracing::trace!("silhouette aid unavailable at this pose");
            return 0;
        };
        let nearest = sil.nearest_outside();
        let rot = pose.rotation.to_rotation_matrix();
        let rot_t = rot.transpose();
        let origin_model = Point3::from(-(rot_t * pose.translation.vector));
        let c_cam = self.centroid_camera(pose);
        let mut rescored = 0;
        let mut boundary: Vec<((u32, u32), super::ray_search::RayMinimum)> = Vec::new();
        for (i, pixel) in pixels.iter().enumerate() {
            if out.residuals[i] >= 0.0 {
                continue;
            }
            let p = to_canvas(pixel, scope, &binned, k);
            if !(p.x >= 0.0 && p.y >= 0.0) {
                continue;
            }
            let (col, row) = (p.x as usize, p.y as usize);
            if !sil.is_inside(col, row) {
                continue;
            }
            let Some((bx, by)) = nearest.nearest(col, row) else {
                continue;
            };
            let b = Point2::new(bx as f64 + 0.5, by as f64 + 0.5);
            // Distance to the crack between the last inside and the first outside pixel.
            let depth_px = (b - p).norm() - 0.5;
            if depth_px <= 1.0 {
                continue;
            }
            let q = binned.pixel_to_image_mm(&b);
            let d = scope.ray_direction(&q).into_inner();
            // Neighbouring contour points share nearest outside pixels: search each ray once.
            let key = (bx as u32, by as u32);
            let m = match boundary.iter().find(|(k, _)| *k == key) {
                Some((_, m)) => *m,
                None => {
                    let m =
                        self.view
                            .global_minimum(&origin_model, &(rot_t * d), &mut self.scratch);
                    boundary.push((key, m));
                    m
                }
            };
            let to_object = m.lambda_mm
                / (q.coords.norm_squared() + scope.principal_distance_mm.powi(2)).sqrt();
            let r = m.distance_mm - depth_px * binned.pixel_pitch_mm * to_object;
            if r < out.residuals[i] {
                out.residuals[i] = r;
                out.jacobian[i] = jacobian_row(&rot, &m, &d, &c_cam);
                rescored += 1;
            }
        }
        tracing::trace!(rescored, "silhouette aid");
        rescored
    }

    /// RMSD at `pose` with a global search on every ray (Eq. 3).
    pub fn rmsd_mm(&mut self, pose: &Pose) -> f64 {
        self.evaluate(pose, Hints::Global, false).rmsd_mm()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::cuboid;
    use crate::pose::{apply_camera_increment, pose_from_euler312};
    use crate::registration::distance_map::DistanceMapParams;
    use nalgebra::Point2;

    /// Rays through points just outside/inside the silhouette of a rotated box.
    fn setup() -> (
        crate::model::TriMesh,
        DistanceMap,
        Fluoroscope,
        Pose,
        Vec<ContourPoint>,
    ) {
        // A box turned off the grid lattice, so its edges cut cells generically; sharp edges are
        // the hard case for the envelope Jacobian (every grazing ray meets a kink).
        let mut mesh = cuboid(Vector3::new(20.0, 14.0, 9.0));
        let tilt = nalgebra::Rotation3::from_euler_angles(0.11, -0.07, 0.19);
        for v in &mut mesh.vertices {
            *v = tilt * *v + Vector3::new(0.13, 0.07, -0.11);
        }
        let map = DistanceMap::build(&mesh, &DistanceMapParams::default()).unwrap();
        let scope = Fluoroscope::paper_simulation();
        let pose = pose_from_euler312(Vector3::new(12.0, -7.0, -850.0), 0.4, 0.3, -0.5);
        // Sample image points on a ring around the projected centre; keep the ones whose ray
        // passes within a millimetre of the surface (both sides).
        let mut pts = Vec::new();
        let c = scope.project_to_pixel(&(pose * Point3::origin())).unwrap();
        for k in 0..720 {
            let a = k as f64 * std::f64::consts::TAU / 720.0;
            for r in (40..140).map(|r| r as f64) {
                let px = Point2::new(c.x + r * a.cos(), c.y + r * a.sin());
                pts.push(ContourPoint::from_pixel(
                    &scope,
                    px,
                    nalgebra::Vector2::zeros(),
                    1.0,
                ));
            }
        }
        let mut cost = RayCost::new(&map, &scope, &pts);
        let ev = cost.evaluate(&pose, Hints::Global, false);
        let keep: Vec<ContourPoint> = pts
            .iter()
            .zip(&ev.residuals)
            .filter(|(_, d)| d.abs() < 1.0 && d.abs() > 0.05)
            .map(|(p, _)| *p)
            .step_by(7)
            .collect();
        (mesh, map, scope, pose, keep)
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let (_, map, scope, pose, pts) = setup();
        assert!(pts.len() > 50, "{} points", pts.len());
        let mut cost = RayCost::new(&map, &scope, &pts);
        let ev = cost.evaluate(&pose, Hints::Global, true);
        let c = cost.centroid_camera(&pose);
        let h = 1e-4;
        let mut errors = Vec::new();
        for k in 0..6 {
            let mut delta = [0.0; 6];
            delta[k] = h;
            let step = |s: f64| {
                let w = Vector3::new(delta[0], delta[1], delta[2]) * s;
                let v = Vector3::new(delta[3], delta[4], delta[5]) * s;
                apply_camera_increment(&pose, &c, &w, &v)
            };
            let plus = cost.evaluate(&step(1.0), Hints::Global, false);
            let minus = cost.evaluate(&step(-1.0), Hints::Global, false);
            for i in 0..pts.len() {
                let fd = (plus.residuals[i] - minus.residuals[i]) / (2.0 * h);
                let an = ev.jacobian[i][k];
                // Rotations are in rad about a centre tens of mm away: scale to mm.
                let scale = if k < 3 { 30.0 } else { 1.0 };
                errors.push((fd - an).abs() / scale);
            }
        }
        assert!(errors.len() > 300);
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        let p99 = errors[errors.len() * 99 / 100];
        assert!(median < 1e-3, "median error {median}");
        assert!(p99 < 0.02, "99th percentile error {p99}");
    }

    #[test]
    fn residual_signs_follow_the_paper() {
        let (_, map, scope, pose, pts) = setup();
        let mut cost = RayCost::new(&map, &scope, &pts);
        let c = pose * Point3::origin();
        // A ray through the projected centre crosses the box: negative.
        let centre_ray = vec![c.coords.normalize()];
        let mut through = RayCost::from_directions(&map, centre_ray);
        assert!(through.evaluate(&pose, Hints::Global, false).residuals[0] < -5.0);
        // At the true pose the kept rays are within 1 mm; moving the model 20 mm away in x
        // makes most of them miss by more.
        let far = Pose::from_parts(
            (pose.translation.vector + Vector3::new(20.0, 0.0, 0.0)).into(),
            pose.rotation,
        );
        assert!(cost.rmsd_mm(&far) > 3.0 * cost.rmsd_mm(&pose));
        // Warm hints reproduce the global result at the same pose.
        let g = cost.evaluate(&pose, Hints::Global, false);
        let w = cost.evaluate(&pose, Hints::From(&g.lambdas), false);
        for (a, b) in g.residuals.iter().zip(&w.residuals) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    /// Two boxes one behind the other along the view, sized so that their outlines coincide
    /// in the image: rays near the outline graze both, the double-basin case of a lateral
    /// femoral view (both condyles).
    fn two_boxes() -> (DistanceMap, Fluoroscope, Pose, Vec<ContourPoint>) {
        let a = cuboid(Vector3::new(15.0, 10.0, 8.0));
        // 40 mm nearer the focus at ~850 mm: 810/850 of the width projects the same.
        let mut b = cuboid(Vector3::new(15.0 * 810.0 / 850.0, 10.0, 8.0));
        for v in &mut b.vertices {
            v.z += 40.0;
        }
        let offset = a.vertices.len() as u32;
        let mut mesh = a.clone();
        mesh.vertices.extend(b.vertices.iter().copied());
        mesh.triangles
            .extend(b.triangles.iter().map(|t| t.map(|k| k + offset)));
        let map = DistanceMap::build(&mesh, &DistanceMapParams::default()).unwrap();
        let scope = Fluoroscope::paper_simulation();
        let pose = pose_from_euler312(Vector3::new(2.0, -3.0, -850.0), 0.0, 0.0, 0.0);
        let c = scope
            .project_to_pixel(&(pose * Point3::new(0.0, 0.0, 20.0)))
            .unwrap();
        let mut pts = Vec::new();
        for j in 0..60 {
            for x in [-62.0, 62.0] {
                let px = Point2::new(c.x + x + 0.02 * j as f64, c.y - 30.0 + j as f64);
                pts.push(ContourPoint::from_pixel(
                    &scope,
                    px,
                    nalgebra::Vector2::zeros(),
                    1.0,
                ));
            }
        }
        (map, scope, pose, pts)
    }

    #[test]
    fn rays_split_over_threads_give_the_one_thread_evaluation_bit_for_bit() {
        let (_, map, scope, pose, pts) = setup();
        // Enough rays for three threads of MIN_RAYS_PER_THREAD (repeats are rays too).
        let many: Vec<ContourPoint> = pts
            .iter()
            .cycle()
            .take(3 * MIN_RAYS_PER_THREAD + 17)
            .copied()
            .collect();
        let mut one = RayCost::new(&map, &scope, &many);
        let mut three = RayCost::new(&map, &scope, &many).with_threads(3);
        let moved = Pose::from_parts(
            (pose.translation.vector + Vector3::new(0.4, -0.3, 2.0)).into(),
            pose.rotation,
        );
        let first = one.evaluate(&pose, Hints::Global, true);
        for hints in [
            Hints::Global,
            Hints::Sparse(None),
            Hints::Sparse(Some(&first.lambdas)),
            Hints::From(&first.lambdas),
            Hints::Shifted(&first.lambdas, Vector3::new(0.1, 0.0, 1.0)),
        ] {
            let a = one.evaluate(&moved, hints, true);
            let b = three.evaluate(&moved, hints, true);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.residuals), bits(&b.residuals));
            let flat = |v: &[[f64; 2]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(flat(&a.lambdas), flat(&b.lambdas));
            let jac = |v: &[[f64; 6]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(jac(&a.jacobian), jac(&b.jacobian));
            assert_eq!(
                (a.fine_rays, a.coarse_rays, a.outside_rays),
                (b.fine_rays, b.coarse_rays, b.outside_rays)
            );
        }
    }

    #[test]
    fn sparse_search_matches_the_global_one() {
        let (map, scope, pose, pts) = two_boxes();
        let mut cost = RayCost::new(&map, &scope, &pts);
        for shift in [0.0, 0.7, -1.3] {
            let p = Pose::from_parts(
                (pose.translation.vector + Vector3::new(shift, 0.2 * shift, 0.0)).into(),
                pose.rotation,
            );
            let g = cost.evaluate(&p, Hints::Global, false);
            let s = cost.evaluate(&p, Hints::Sparse(None), false);
            // Exact where it matters, near the surface; farther out, where a coarse basin is
            // broad, a descent from a neighbour's basin may stop a little higher.
            for (i, (a, b)) in g.residuals.iter().zip(&s.residuals).enumerate() {
                assert!(*b >= a - 1e-3, "ray {i}: sparse {b} below global {a}");
                if a.abs() < 1.0 {
                    assert!(
                        (a - b).abs() < 1e-6,
                        "ray {i} at shift {shift}: global {a} sparse {b}"
                    );
                }
            }
            assert!(s.rmsd_mm() < 1.05 * g.rmsd_mm());
        }
    }

    #[test]
    fn warm_search_follows_the_second_basin_when_it_takes_over() {
        let (map, scope, pose, pts) = two_boxes();
        let mut cost = RayCost::new(&map, &scope, &pts);
        let start = cost.evaluate(&pose, Hints::Sparse(None), false);
        assert!(start.lambdas.iter().filter(|l| l[1].is_finite()).count() > pts.len() / 2);
        // Turning the pair about the vertical axis moves the near box one way and the far box
        // the other: on each side the outline passes from one box to the other.
        let c = cost.centroid_camera(&pose);
        let moved = crate::pose::apply_camera_increment(
            &pose,
            &c,
            &Vector3::new(0.0, 0.02, 0.0),
            &Vector3::zeros(),
        );
        let warm = cost.evaluate(&moved, Hints::From(&start.lambdas), false);
        let global = cost.evaluate(&moved, Hints::Global, false);
        for (i, (w, g)) in warm.residuals.iter().zip(&global.residuals).enumerate() {
            assert!((w - g).abs() < 1e-6, "ray {i}: warm {w} global {g}");
        }
    }

    #[test]
    fn hints_from_a_subset_seed_the_full_set() {
        let (_, map, scope, pose, pts) = setup();
        let mut cost = RayCost::new(&map, &scope, &pts);
        let mut sub = cost.subset(3);
        let sub_ev = sub.evaluate(&pose, Hints::Global, false);
        let hints = cost.hints_from_nearest(&sub, &sub_ev.lambdas);
        let seeded = cost.evaluate(&pose, Hints::From(&hints), false);
        let global = cost.evaluate(&pose, Hints::Global, false);
        for (a, b) in seeded.residuals.iter().zip(&global.residuals) {
            assert!((a - b).abs() < 1e-4, "seeded {a} global {b}");
        }
    }
}
