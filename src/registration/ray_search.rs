//! Minimum of the signed distance along a back-projected ray (Eq. 2, Sec. II-D1).
//!
//! `d_i = min_λ φ(o + λe)`: positive when the ray misses the model (its distance to the
//! surface), negative when it crosses it (depth of the deepest chord point), as in Lavallée &
//! Szeliski's formulation that Zuffi et al. and the paper build on.
//!
//! Within one grid cell the trilinear interpolant restricted to a line is a cubic, so its
//! minimum over the cell's segment is found exactly (notes §1). The global search walks the
//! coarse field brick by brick in order of each brick's lower bound (the trilinear interpolant
//! never goes below its smallest corner) and skips whatever cannot beat the best value so far;
//! the result is then polished in the fine field by exact cell-to-cell descent. Warm searches
//! start the fine descent from the previous minimiser, which is what frame-to-frame tracking and
//! LM iterations provide.

use nalgebra::{Point3, Vector3};

use super::distance_map::{BRICK_CELLS, Cell, GridGeometry, MapView, locate};

/// Which field produced a ray minimum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldSource {
    /// The 0.25 mm band field: the accurate case near convergence.
    Fine,
    /// The coarse field: the ray stays farther than the band from the surface, or crosses deep.
    Coarse,
    /// The ray misses the coarse box entirely (a contour point nowhere near the model).
    Outside,
}

/// The minimum of the distance field along one ray.
#[derive(Debug, Clone, Copy)]
pub struct RayMinimum {
    /// Signed minimum distance `d_i` (mm).
    pub distance_mm: f64,
    /// Ray parameter (mm from the focus) of the minimiser.
    pub lambda_mm: f64,
    /// Ray parameter of a second basin (NaN if none): found by a global search (within the
    /// coarse search's margin, or by the probes of [`MapView::global_minimum_probed`] within
    /// [`TRACK_MARGIN_MM`]), then followed by warm searches.
    /// A ray can graze two parts of a model (both condyles in a lateral view), and a warm
    /// search that followed only one would miss the other taking over.
    pub other_lambda_mm: f64,
    /// Field gradient at the minimiser, model coordinates.
    pub gradient_model: Vector3<f64>,
    /// Which field it came from.
    pub source: FieldSource,
}

/// Coarse candidates within this margin of the best are polished in the fine field too, since
/// the coarse field's interpolation error can misorder two nearly tangent basins.
const BASIN_MARGIN_MM: f64 = 0.15;
/// A second basin is tracked by warm searches while its minimum stays within this of the best.
pub const TRACK_MARGIN_MM: f64 = 2.0;
/// A followed second basin is dropped once its minimum is this far above the best.
pub const DROP_MARGIN_MM: f64 = 3.0;
/// Candidates closer than this along the ray belong to the same basin.
const BASIN_SEPARATION_MM: f64 = 2.0;
/// The fine field is trusted for a polish when the coarse minimum is this far inside the band.
const FINE_ENTRY_SLACK_MM: f64 = 0.3;
/// Maximum cells a descent may walk.
const MAX_DESCENT_STEPS: usize = 80;

/// Cubic `p0 + p1 τ + p2 τ² + p3 τ³` of the trilinear interpolant of `cell` along the segment
/// starting at local coordinates `f0` with local direction `g` (per mm of τ).
#[inline]
fn cell_cubic(cell: &Cell, f0: [f64; 3], g: [f64; 3]) -> [f64; 4] {
    let c = cell.c.map(f64::from);
    let a = c[0];
    let bx = c[1] - c[0];
    let by = c[2] - c[0];
    let bz = c[4] - c[0];
    let cxy = c[3] - c[1] - c[2] + c[0];
    let cxz = c[5] - c[1] - c[4] + c[0];
    let cyz = c[6] - c[2] - c[4] + c[0];
    let d = c[7] - c[3] - c[5] - c[6] + c[1] + c[2] + c[4] - c[0];
    let [x0, y0, z0] = f0;
    let [gx, gy, gz] = g;
    let xy = [x0 * y0, x0 * gy + gx * y0, gx * gy];
    let xz = [x0 * z0, x0 * gz + gx * z0, gx * gz];
    let yz = [y0 * z0, y0 * gz + gy * z0, gy * gz];
    let xyz = [
        xy[0] * z0,
        xy[0] * gz + xy[1] * z0,
        xy[1] * gz + xy[2] * z0,
        xy[2] * gz,
    ];
    [
        a + bx * x0 + by * y0 + bz * z0 + cxy * xy[0] + cxz * xz[0] + cyz * yz[0] + d * xyz[0],
        bx * gx + by * gy + bz * gz + cxy * xy[1] + cxz * xz[1] + cyz * yz[1] + d * xyz[1],
        cxy * xy[2] + cxz * xz[2] + cyz * yz[2] + d * xyz[2],
        d * xyz[3],
    ]
}

#[inline]
fn eval_cubic(p: &[f64; 4], t: f64) -> f64 {
    ((p[3] * t + p[2]) * t + p[1]) * t + p[0]
}

#[inline]
fn eval_cubic_derivative(p: &[f64; 4], t: f64) -> f64 {
    (3.0 * p[3] * t + 2.0 * p[2]) * t + p[1]
}

/// Minimum of a cubic on `[0, len]`: `(value, τ)`.
#[inline]
fn cubic_min(p: &[f64; 4], len: f64) -> (f64, f64) {
    let mut best = (p[0], 0.0);
    let end = eval_cubic(p, len);
    if end < best.0 {
        best = (end, len);
    }
    // Interior stationary points: 3 p3 τ² + 2 p2 τ + p1 = 0.
    let (a, b, c) = (3.0 * p[3], 2.0 * p[2], p[1]);
    let mut consider = |t: f64| {
        if t > 0.0 && t < len {
            let v = eval_cubic(p, t);
            if v < best.0 {
                best = (v, t);
            }
        }
    };
    if a.abs() > 1e-14 * (b.abs() + c.abs()).max(1e-300) {
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            let s = disc.sqrt();
            // Numerically stable pair of roots.
            let q = -0.5 * (b + b.signum() * s);
            if q != 0.0 {
                consider(q / a);
                consider(c / q);
            } else {
                consider(0.0);
            }
        }
    } else if b.abs() > 0.0 {
        consider(-c / b);
    }
    best
}

/// Ray parameters `[t_enter, t_exit]` of the axis-aligned box `[lo, hi]`, if the ray meets it.
#[inline]
fn clip_to_box(
    o: &Point3<f64>,
    e: &Vector3<f64>,
    lo: &Point3<f64>,
    hi: &Point3<f64>,
) -> Option<(f64, f64, usize, usize)> {
    let mut t0 = f64::NEG_INFINITY;
    let mut t1 = f64::INFINITY;
    let mut enter_axis = 0;
    let mut exit_axis = 0;
    for a in 0..3 {
        if e[a].abs() < 1e-300 {
            if o[a] < lo[a] || o[a] > hi[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / e[a];
        let (mut ta, mut tb) = ((lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        if ta > t0 {
            t0 = ta;
            enter_axis = a;
        }
        if tb < t1 {
            t1 = tb;
            exit_axis = a;
        }
    }
    if t0 <= t1 {
        Some((t0, t1, enter_axis, exit_axis))
    } else {
        None
    }
}

/// Amanatides–Woo traversal of the cells of a grid along a ray.
struct Dda {
    cell: [i64; 3],
    step: [i64; 3],
    t_max: [f64; 3],
    t_delta: [f64; 3],
    cells: [i64; 3],
    t: f64,
    t_end: f64,
}

impl Dda {
    /// Cells of size `size_mm` from `origin`, `cells` per axis, from `t_start` to `t_end`.
    fn new(
        origin: [f64; 3],
        size_mm: f64,
        cells: [usize; 3],
        o: &Point3<f64>,
        e: &Vector3<f64>,
        t_start: f64,
        t_end: f64,
    ) -> Self {
        let p = o + e * t_start;
        let mut dda = Dda {
            cell: [0; 3],
            step: [0; 3],
            t_max: [f64::INFINITY; 3],
            t_delta: [f64::INFINITY; 3],
            cells: cells.map(|c| c as i64),
            t: t_start,
            t_end,
        };
        for a in 0..3 {
            let u = (p[a] - origin[a]) / size_mm;
            let c = (u.floor() as i64).clamp(0, cells[a] as i64 - 1);
            dda.cell[a] = c;
            if e[a] > 1e-300 {
                dda.step[a] = 1;
                dda.t_delta[a] = size_mm / e[a];
                dda.t_max[a] = t_start + ((c + 1) as f64 - u) * size_mm / e[a];
            } else if e[a] < -1e-300 {
                dda.step[a] = -1;
                dda.t_delta[a] = -size_mm / e[a];
                dda.t_max[a] = t_start + (c as f64 - u) * size_mm / e[a];
            }
        }
        dda
    }

    /// Current cell and its segment `[t_in, t_out]`, then advances; `None` when done.
    fn next_cell(&mut self) -> Option<([usize; 3], f64, f64)> {
        if self.t >= self.t_end
            || self
                .cell
                .iter()
                .zip(&self.cells)
                .any(|(&c, &n)| c < 0 || c >= n)
        {
            return None;
        }
        let axis = if self.t_max[0] < self.t_max[1] {
            if self.t_max[0] < self.t_max[2] { 0 } else { 2 }
        } else if self.t_max[1] < self.t_max[2] {
            1
        } else {
            2
        };
        let t_in = self.t;
        let t_out = self.t_max[axis].min(self.t_end);
        let cell = self.cell.map(|c| c as usize);
        self.t = t_out;
        self.cell[axis] += self.step[axis];
        self.t_max[axis] += self.t_delta[axis];
        Some((cell, t_in, t_out))
    }
}

/// Minimum over one cell's segment `[t_in, t_out]`: `(value, t)`.
#[inline]
fn segment_min(
    g: &GridGeometry,
    cell: &Cell,
    o: &Point3<f64>,
    e: &Vector3<f64>,
    t_in: f64,
    t_out: f64,
) -> (f64, f64) {
    let inv = 1.0 / g.spacing_mm;
    let p = o + e * t_in;
    let f0 = [0, 1, 2].map(|a| (p[a] - g.origin_mm[a]) * inv - cell.ijk[a] as f64);
    let gl = [e.x * inv, e.y * inv, e.z * inv];
    let cubic = cell_cubic(cell, f0, gl);
    let (v, tau) = cubic_min(&cubic, (t_out - t_in).max(0.0));
    (v, t_in + tau)
}

fn gradient_at(g: &GridGeometry, cell: &Cell, p: &Point3<f64>) -> Vector3<f64> {
    let inv = 1.0 / g.spacing_mm;
    let f = [0, 1, 2].map(|a| ((p[a] - g.origin_mm[a]) * inv - cell.ijk[a] as f64).clamp(0.0, 1.0));
    let (_, lg) = cell.value_and_local_gradient(f);
    Vector3::new(lg[0] * inv, lg[1] * inv, lg[2] * inv)
}

/// A basin's minimum along a ray: `(value (mm), ray parameter (mm))`.
pub type Basin = (f64, f64);

/// Reusable buffers for the global search (no allocation per ray).
#[derive(Debug, Default, Clone)]
pub struct SearchScratch {
    bricks: Vec<(f32, f64, f64)>,
    minima: Vec<(f64, f64)>,
}

impl MapView<'_> {
    /// Exact descent of the fine trilinear field along the ray from `t_start` to the nearest
    /// local minimum. `None` if the start or the walk leaves the band (clamped cells).
    pub fn fine_descent(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        t_start: f64,
    ) -> Option<RayMinimum> {
        descent(
            &self.fine_geometry,
            |ijk| self.fine_cell(ijk),
            o,
            e,
            t_start,
            FieldSource::Fine,
        )
    }

    /// The same descent in the coarse field (for warm rays that stay outside the band).
    pub fn coarse_descent(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        t_start: f64,
    ) -> Option<RayMinimum> {
        let g = &self.coarse_geometry;
        descent(
            g,
            |ijk| {
                (ijk.iter().zip(&g.dims).all(|(&i, &d)| i + 1 < d)).then(|| self.coarse_cell(ijk))
            },
            o,
            e,
            t_start,
            FieldSource::Coarse,
        )
    }

    /// Global minimum along the ray over the coarse field, pruned by brick lower bounds.
    /// Returns the best `(value, t)` and, if another basin comes within
    /// `BASIN_MARGIN_MM` of it, the best of that basin too.
    pub fn coarse_global(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        scratch: &mut SearchScratch,
    ) -> Option<(Basin, Option<Basin>)> {
        let g = &self.coarse_geometry;
        let lo = Point3::from(g.origin_mm);
        let hi = g.max_corner();
        let (t0, t1, _, _) = clip_to_box(o, e, &lo, &hi)?;
        let t0 = t0.max(0.0);
        if t1 <= t0 {
            return None;
        }
        let cells = g.dims.map(|d| d - 1);
        let brick_mm = BRICK_CELLS as f64 * g.spacing_mm;
        scratch.bricks.clear();
        let mut dda = Dda::new(g.origin_mm, brick_mm, self.brick_dims, o, e, t0, t1);
        while let Some((b, ta, tb)) = dda.next_cell() {
            let m = self.brick_min[b[0] + self.brick_dims[0] * (b[1] + self.brick_dims[1] * b[2])];
            scratch.bricks.push((m, ta, tb));
        }
        scratch.bricks.sort_by(|a, b| a.0.total_cmp(&b.0));
        scratch.minima.clear();
        let mut best = (f64::INFINITY, t0);
        for &(bmin, ta, tb) in &scratch.bricks {
            if bmin as f64 >= best.0 + BASIN_MARGIN_MM {
                break;
            }
            let mut cd = Dda::new(g.origin_mm, g.spacing_mm, cells, o, e, ta, tb);
            while let Some((c, ca, cb)) = cd.next_cell() {
                let cell = self.coarse_cell(c);
                if cell.min_corner() as f64 >= best.0 + BASIN_MARGIN_MM {
                    continue;
                }
                let (v, t) = segment_min(g, &cell, o, e, ca, cb);
                scratch.minima.push((v, t));
                if v < best.0 {
                    best = (v, t);
                }
            }
        }
        if !best.0.is_finite() {
            return None;
        }
        let second = scratch
            .minima
            .iter()
            .filter(|(v, t)| {
                (t - best.1).abs() > BASIN_SEPARATION_MM && *v < best.0 + BASIN_MARGIN_MM
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .copied();
        Some((best, second))
    }

    /// The signed minimum distance along the ray `o + λe` (model coordinates, `e` unit).
    ///
    /// With a `hint` (the previous minimiser), only a descent from it is made (fine, or coarse
    /// then fine); without a hint, or if the descent leaves the map, the global search runs.
    pub fn ray_minimum(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        hint: Option<[f64; 2]>,
        scratch: &mut SearchScratch,
    ) -> RayMinimum {
        match hint {
            Some(h) => self.ray_minimum_from(o, e, &h, scratch),
            None => self.global_minimum(o, e, scratch),
        }
    }

    /// The lowest of the descents from several starting parameters (NaN entries are skipped,
    /// and starts within `BASIN_SEPARATION_MM` of an earlier one are not repeated), with the
    /// runner-up basin kept for the next search. The global search runs if no descent
    /// succeeds.
    pub fn ray_minimum_from(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        starts: &[f64],
        scratch: &mut SearchScratch,
    ) -> RayMinimum {
        let mut best: Option<RayMinimum> = None;
        let mut other: Option<RayMinimum> = None;
        let mut tried = [f64::NAN; 6];
        for (k, &t) in starts.iter().enumerate() {
            if !t.is_finite()
                || tried[..k.min(6)]
                    .iter()
                    .any(|u| (u - t).abs() < BASIN_SEPARATION_MM)
            {
                continue;
            }
            if k < 6 {
                tried[k] = t;
            }
            let Some(m) = self.warm_descent(o, e, t) else {
                continue;
            };
            match best {
                None => best = Some(m),
                Some(b) if (b.lambda_mm - m.lambda_mm).abs() <= BASIN_SEPARATION_MM => {
                    if m.distance_mm < b.distance_mm {
                        best = Some(m);
                    }
                }
                Some(b) if m.distance_mm < b.distance_mm => {
                    other = Some(b);
                    best = Some(m);
                }
                Some(_) => {
                    if other.is_none_or(|x| m.distance_mm < x.distance_mm) {
                        other = Some(m);
                    }
                }
            }
        }
        let Some(mut best) = best else {
            return self.global_minimum(o, e, scratch);
        };
        // Once a second basin is known, keep following it while it stays within reach (the
        // pose may swing back within the same solve, and only a global search could find it
        // again); one [`DROP_MARGIN_MM`] behind it is no longer a contender.
        if let Some(x) = other
            && (x.lambda_mm - best.lambda_mm).abs() > BASIN_SEPARATION_MM
            && x.distance_mm < best.distance_mm + DROP_MARGIN_MM
        {
            best.other_lambda_mm = x.lambda_mm;
        }
        best
    }

    /// The field's value at ray parameter `t`.
    fn value_along(&self, o: &Point3<f64>, e: &Vector3<f64>, t: f64) -> f64 {
        self.value_and_gradient(&(o + e * t)).0
    }

    /// Descent from `t`: fine, or coarse and then fine once it reaches the band.
    fn warm_descent(&self, o: &Point3<f64>, e: &Vector3<f64>, t: f64) -> Option<RayMinimum> {
        if !t.is_finite() {
            return None;
        }
        if let Some(m) = self.fine_descent(o, e, t) {
            return Some(m);
        }
        let c = self.coarse_descent(o, e, t)?;
        let band = self.fine_band_raw as f64 * super::distance_map::FINE_QUANTUM_MM as f64;
        if c.distance_mm >= band - FINE_ENTRY_SLACK_MM {
            return Some(c);
        }
        Some(self.fine_descent(o, e, c.lambda_mm).unwrap_or(c))
    }

    /// The global search: coarse pruned walk, then fine polish of the candidate basins.
    pub fn global_minimum(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        scratch: &mut SearchScratch,
    ) -> RayMinimum {
        self.global_minimum_with(o, e, scratch, false)
    }

    /// As [`Self::global_minimum`], also probing for a second basin at the near and far ends
    /// of the model's box when the coarse search found none within its margin (so that warm
    /// searches can follow it: see [`RayMinimum::other_lambda_mm`]).
    pub fn global_minimum_probed(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        scratch: &mut SearchScratch,
    ) -> RayMinimum {
        self.global_minimum_with(o, e, scratch, true)
    }

    fn global_minimum_with(
        &self,
        o: &Point3<f64>,
        e: &Vector3<f64>,
        scratch: &mut SearchScratch,
        probe: bool,
    ) -> RayMinimum {
        let band = self.fine_band_raw as f64 * super::distance_map::FINE_QUANTUM_MM as f64;
        let Some((best, second)) = self.coarse_global(o, e, scratch) else {
            // Nowhere near the model: report the field at the ray's closest approach to the
            // coarse box centre, which still pulls the model towards the ray.
            let g = &self.coarse_geometry;
            let c = nalgebra::center(&Point3::from(g.origin_mm), &g.max_corner());
            let t = (c - o).dot(e).max(0.0);
            let (v, grad) = self.value_and_gradient(&(o + e * t));
            return RayMinimum {
                distance_mm: v,
                lambda_mm: t,
                other_lambda_mm: f64::NAN,
                gradient_model: perpendicular_to(grad, e),
                source: FieldSource::Outside,
            };
        };
        let mut out: Option<RayMinimum> = None;
        let mut runner_up = f64::NAN;
        for cand in [Some(best), second].into_iter().flatten() {
            if cand.0 < band - FINE_ENTRY_SLACK_MM
                && let Some(m) = self.fine_descent(o, e, cand.1)
            {
                match out {
                    Some(b) if m.distance_mm >= b.distance_mm => runner_up = m.lambda_mm,
                    Some(b) => {
                        runner_up = b.lambda_mm;
                        out = Some(m);
                    }
                    None => out = Some(m),
                }
            }
        }
        if let Some(m) = out.as_mut() {
            if (runner_up - m.lambda_mm).abs() <= BASIN_SEPARATION_MM {
                runner_up = f64::NAN;
            }
            // The coarse search reports a second basin only within its pruning margin. Probe
            // the near and far ends of the model's box too: the basins a lateral ray meets
            // (medial and lateral condyle) lie at either end, and one can take over from the
            // other as the pose converges.
            if probe && !runner_up.is_finite() {
                let g = &self.fine_geometry;
                if let Some((ta, tb, _, _)) =
                    clip_to_box(o, e, &Point3::from(g.origin_mm), &g.max_corner())
                {
                    for t in [ta + 0.25 * (tb - ta), tb - 0.25 * (tb - ta)] {
                        if let Some(p) = self.warm_descent(o, e, t)
                            && (p.lambda_mm - m.lambda_mm).abs() > BASIN_SEPARATION_MM
                            && p.distance_mm < m.distance_mm + TRACK_MARGIN_MM
                            && (!runner_up.is_finite()
                                || p.distance_mm < self.value_along(o, e, runner_up))
                        {
                            runner_up = p.lambda_mm;
                        }
                    }
                }
            }
            m.other_lambda_mm = runner_up;
        }
        out.unwrap_or_else(|| {
            let g = &self.coarse_geometry;
            let p = o + e * best.1;
            let grad = match locate(g, &p) {
                Some((ijk, _)) => gradient_at(g, &self.coarse_cell(ijk), &p),
                None => Vector3::zeros(),
            };
            RayMinimum {
                distance_mm: best.0,
                lambda_mm: best.1,
                other_lambda_mm: second.map_or(f64::NAN, |s| s.1),
                gradient_model: perpendicular_to(grad, e),
                source: FieldSource::Coarse,
            }
        })
    }
}

/// Exact descent of a trilinear field along the ray from `t_start` to the nearest local
/// minimum, walking cell to cell. `None` if the start or the walk leaves the field.
fn descent(
    g: &GridGeometry,
    cell_at: impl Fn([usize; 3]) -> Option<Cell>,
    o: &Point3<f64>,
    e: &Vector3<f64>,
    t_start: f64,
    source: FieldSource,
) -> Option<RayMinimum> {
    let (mut ijk, _) = locate(g, &(o + e * t_start))?;
    let mut direction = 0i32; // 0 undecided, +1 forward, -1 backward
    let inv = 1.0 / g.spacing_mm;
    let gl = [e.x * inv, e.y * inv, e.z * inv];
    for _ in 0..MAX_DESCENT_STEPS {
        let cell = cell_at(ijk)?;
        let lo = g_node(g, ijk);
        let hi = lo + Vector3::repeat(g.spacing_mm);
        let (t_in, t_out, enter_axis, exit_axis) = clip_to_box(o, e, &lo, &hi)?;
        let len = (t_out - t_in).max(0.0);
        let p_in = o + e * t_in;
        let f0 = [0, 1, 2].map(|a| (p_in[a] - g.origin_mm[a]) * inv - ijk[a] as f64);
        let cubic = cell_cubic(&cell, f0, gl);
        let (v, tau) = cubic_min(&cubic, len);
        let t = t_in + tau;
        let eps = 1e-9 * len.max(1e-6);
        let at_end = tau >= len - eps;
        let at_start = tau <= eps;
        let next = if at_end && direction >= 0 && eval_cubic_derivative(&cubic, len) < 0.0 {
            direction = 1;
            step_cell(ijk, exit_axis, e[exit_axis] > 0.0, g)
        } else if at_start && direction <= 0 && eval_cubic_derivative(&cubic, 0.0) > 0.0 {
            direction = -1;
            step_cell(ijk, enter_axis, e[enter_axis] < 0.0, g)
        } else {
            let p = o + e * t;
            let mut grad = gradient_at(g, &cell, &p);
            // A minimum on a cell face sits on a kink of the interpolant: combine the two
            // one-sided gradients.
            let across = if at_end {
                step_cell(ijk, exit_axis, e[exit_axis] > 0.0, g)
            } else if at_start {
                step_cell(ijk, enter_axis, e[enter_axis] < 0.0, g)
            } else {
                None
            };
            if let Some(n) = across
                && let Some(nc) = cell_at(n)
            {
                grad = kink_gradient(grad, gradient_at(g, &nc, &p), e);
            }
            return Some(RayMinimum {
                distance_mm: v,
                lambda_mm: t,
                other_lambda_mm: f64::NAN,
                gradient_model: perpendicular_to(grad, e),
                source,
            });
        };
        ijk = next?;
    }
    None
}

/// Gradient of a minimum that sits on a kink between two one-sided gradients `g1`, `g2`.
///
/// The minimum of `max`-like pieces along a ray moves with the pose as the convex combination
/// `α g1 + (1−α) g2` that is perpendicular to the ray (the subgradient that balances the two
/// one-sided slopes); when the slopes do not bracket zero the mean is used.
#[inline]
fn kink_gradient(g1: Vector3<f64>, g2: Vector3<f64>, e: &Vector3<f64>) -> Vector3<f64> {
    let (s1, s2) = (g1.dot(e), g2.dot(e));
    let denom = s2 - s1;
    if denom.abs() > 1e-12 {
        let alpha = s2 / denom;
        if (0.0..=1.0).contains(&alpha) {
            return g1 * alpha + g2 * (1.0 - alpha);
        }
    }
    0.5 * (g1 + g2)
}

/// The gradient without its component along the ray.
///
/// At the minimiser of a smooth field the gradient is perpendicular to the ray (the envelope
/// condition). The interpolated field only approximates that where the true field bends faster
/// than the grid resolves — at implant edges, where most silhouette rays graze — and its
/// along-ray component there is an interpolation artefact that would corrupt the Jacobian
/// (e.g. a spurious depth derivative of 0.4 instead of 0.02 at a box edge).
#[inline]
fn perpendicular_to(g: Vector3<f64>, e: &Vector3<f64>) -> Vector3<f64> {
    g - e * g.dot(e)
}

#[inline]
fn g_node(g: &GridGeometry, ijk: [usize; 3]) -> Point3<f64> {
    let h = g.spacing_mm;
    Point3::new(
        g.origin_mm[0] + h * ijk[0] as f64,
        g.origin_mm[1] + h * ijk[1] as f64,
        g.origin_mm[2] + h * ijk[2] as f64,
    )
}

#[inline]
fn step_cell(ijk: [usize; 3], axis: usize, up: bool, g: &GridGeometry) -> Option<[usize; 3]> {
    let mut n = ijk;
    if up {
        if n[axis] + 2 >= g.dims[axis] {
            return None;
        }
        n[axis] += 1;
    } else {
        if n[axis] == 0 {
            return None;
        }
        n[axis] -= 1;
    }
    Some(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::uv_sphere;
    use crate::registration::distance_map::{DistanceMap, DistanceMapParams};
    use crate::rng::Rng;

    /// Brute-force minimum by dense sampling of the same interpolated field.
    fn brute(map: &DistanceMap, o: &Point3<f64>, e: &Vector3<f64>, t0: f64, t1: f64) -> (f64, f64) {
        let n = 40_000;
        let mut best = (f64::INFINITY, 0.0);
        for i in 0..=n {
            let t = t0 + (t1 - t0) * i as f64 / n as f64;
            let v = map.value(&(o + e * t));
            if v < best.0 {
                best = (v, t);
            }
        }
        best
    }

    #[test]
    fn cubic_minimum_is_exact() {
        // (τ-1)² (τ+2) = τ³ - 3τ + 2 has a local minimum 0 at τ = 1.
        let p = [2.0, -3.0, 0.0, 1.0];
        let (v, t) = cubic_min(&p, 3.0);
        assert!(v.abs() < 1e-12 && (t - 1.0).abs() < 1e-9);
        let (v, t) = cubic_min(&p, 0.5);
        assert!((t - 0.5).abs() < 1e-12 && (v - eval_cubic(&p, 0.5)).abs() < 1e-12);
    }

    #[test]
    fn ray_minimum_matches_dense_sampling_and_the_sphere() {
        let mesh = uv_sphere(20.0, 90, 180);
        let map = DistanceMap::build(&mesh, &DistanceMapParams::default()).unwrap();
        let view = map.view();
        let mut scratch = SearchScratch::default();
        let mut r = Rng::seed_from_u64(5);
        let focus = Point3::new(0.0, 0.0, 850.0);
        let mut n_fine = 0;
        for i in 0..200 {
            // Rays from a focus 850 mm away passing at offsets -6..6 mm from the sphere's rim.
            let offset = if i < 150 {
                r.uniform_range(-1.2, 1.2)
            } else {
                r.uniform_range(-6.0, 6.0)
            };
            let ang = r.uniform_range(0.0, std::f64::consts::TAU);
            let target = Point3::new(
                (20.0 + offset) * ang.cos(),
                (20.0 + offset) * ang.sin(),
                0.0,
            );
            let e = (target - focus).normalize();
            let m = view.global_minimum(&focus, &e, &mut scratch);
            let (bv, _) = brute(&map, &focus, &e, 800.0, 900.0);
            // The global search is exact for the interpolated field it uses.
            assert!(
                m.distance_mm <= bv + 2e-3,
                "ray {i}: search {} brute {}",
                m.distance_mm,
                bv
            );
            assert!(
                m.distance_mm >= bv - 0.05,
                "ray {i}: search {} brute {}",
                m.distance_mm,
                bv
            );
            // Against the analytic sphere (distance of the ray line to the centre minus r).
            let closest = (focus.coords - e * focus.coords.dot(&e)).norm();
            let analytic = closest - 20.0;
            if analytic.abs() < 1.0 {
                assert_eq!(m.source, FieldSource::Fine);
                n_fine += 1;
                assert!(
                    (m.distance_mm - analytic).abs() < 0.02,
                    "ray {i}: {} vs {analytic}",
                    m.distance_mm
                );
                // Envelope condition: the gradient is perpendicular to the ray at the minimiser.
                assert!(m.gradient_model.dot(&e).abs() < 0.05);
            } else if analytic > 0.0 {
                assert!(
                    (m.distance_mm - analytic).abs() < 0.1,
                    "ray {i}: {} vs {analytic}",
                    m.distance_mm
                );
            }
            // A warm start from a nearby parameter finds the same minimum.
            if m.source == FieldSource::Fine {
                let w = view.ray_minimum(
                    &focus,
                    &e,
                    Some([m.lambda_mm + 1.5, f64::NAN]),
                    &mut scratch,
                );
                assert!((w.distance_mm - m.distance_mm).abs() < 1e-3);
            }
        }
        assert!(n_fine > 50);
    }

    #[test]
    fn crossing_rays_are_negative_and_far_rays_positive() {
        let mesh = uv_sphere(20.0, 40, 80);
        let map = DistanceMap::build(&mesh, &DistanceMapParams::default()).unwrap();
        let view = map.view();
        let mut s = SearchScratch::default();
        let focus = Point3::new(0.0, 0.0, 850.0);
        let through_centre = view.global_minimum(&focus, &-Vector3::z(), &mut s);
        assert!(
            (through_centre.distance_mm + 20.0).abs() < 0.3,
            "{}",
            through_centre.distance_mm
        );
        let e = (Point3::new(30.0, 0.0, 0.0) - focus).normalize();
        let m = view.global_minimum(&focus, &e, &mut s);
        assert!((m.distance_mm - 10.0).abs() < 0.2, "{}", m.distance_mm);
        // A ray that misses the coarse box entirely still gives a finite, positive distance.
        let e = (Point3::new(400.0, 0.0, 0.0) - focus).normalize();
        let m = view.global_minimum(&focus, &e, &mut s);
        assert_eq!(m.source, FieldSource::Outside);
        assert!(m.distance_mm.is_finite() && m.distance_mm > 50.0);
    }
}
