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

/// Separate peaks of the coarse grid [`OutlineEdges::best_shift`] refines.
const SHIFT_PEAKS: usize = 4;

/// Step of [`OutlineEdges::best_shift`]'s coarse grid (pixels).
const SHIFT_GRID_PX: i32 = 4;

/// Most 1-px steps a coarse peak climbs (it starts within a grid step of its top).
const SHIFT_CLIMB_STEPS: usize = 6;

/// Refined peaks farther apart than this (pixels, either axis) are separate places.
const SHIFT_PEAK_APART_PX: i32 = 3;

/// A shift whose runner-up peak ([`ShiftFit::runner_up`]) has this fraction of its support
/// or more is not clear: near standing the tray's outline also fits ~9 px above its
/// silhouette, with up to 10 % more support than at it (synthetic rise, default dose, the
/// phantom with bone above the tray; on the resected one see [`COVERED_RUNNER_FRACTION`]).
pub const AMBIGUOUS_SHIFT_FRACTION: f64 = 0.9;

/// An outline edge whose contrast ([`OutlineEdges::support`]) reaches this lies on an edge
/// of the frame, for [`ShiftPeak::coverage`]: at the truth the tray's mean is ~0.3, and off
/// its silhouette an edge over bone or soft tissue has ~0.
pub const COVERED_CONTRAST: f64 = 0.1;

/// Of two places an outline fits about as well, one covered by this factor more of its
/// length ([`ShiftPeak::coverage`]) is where the component is. Where the sit-down starts (the
/// soak's frame 30), the tray's best shift lies 6–10 px below its silhouette, with up to 8 %
/// more support than at it; there its plate's upper rim lies on the metal's lower edge, which
/// doubles the contrast there, and its lower rim on bone, which has none: 0.51–0.54 of the
/// outline covered against 0.63–0.66 near the truth (1.18–1.28 times more; 32 starts off by
/// 9–14 px on frames 29–31 and 86 of the repeating rise; the phantom with bone above the
/// tray, and 1.25 on the resected one).
pub const COVERAGE_MARGIN: f64 = 1.1;

/// A runner-up peak with this fraction of the best's support or more, covered by
/// [`COVERAGE_MARGIN`] times more of the outline's length, makes the shift unclear too. On the
/// resected-tibia phantom the tray's plate slid by its thickness, its upper rim on the metal's
/// lower edge and its lower rim on the flat bone cut, has the most support: the true place has
/// 0.81–0.89 of it, from 1.25 times more coverage. Measured on every third frame of the repeating rise,
/// starts 6 and 11 px off in 8 directions: tray best shifts more than 4 px from the truth and
/// taken (clear, or the better covered) 148 of 320 → 75 (resected), 83 → 36 (the bone
/// reaching above the tray); the femoral outline stays clear and right on all 320.
pub const COVERED_RUNNER_FRACTION: f64 = 0.75;

/// One place an outline fits ([`OutlineEdges::best_shift`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftPeak {
    /// The shift (pixels: columns right, rows down).
    pub shift_px: Vector2<f64>,
    /// The outline's support there.
    pub support: f64,
    /// The fraction of the outline's length whose contrast there is at least
    /// [`COVERED_CONTRAST`]: the mean contrast (the support) can be as high where part of
    /// the outline lies on doubled contrast and part on none.
    pub coverage: f64,
}

/// The outline shift [`OutlineEdges::best_shift`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftFit {
    /// The peak with the most support.
    pub best: ShiftPeak,
    /// The best other peak, if there is one: a close second means the outline fits two
    /// places (a tray's plate slid by about its own thickness).
    pub runner_up: Option<ShiftPeak>,
}

impl ShiftFit {
    /// Whether the outline fits here clearly better than anywhere else searched
    /// ([`AMBIGUOUS_SHIFT_FRACTION`]), and no runner-up nearly as well supported
    /// ([`COVERED_RUNNER_FRACTION`]) is covered by clearly more of its length.
    pub fn is_clear(&self) -> bool {
        self.runner_up.is_none_or(|r| {
            r.support < AMBIGUOUS_SHIFT_FRACTION * self.best.support
                && !(r.support >= COVERED_RUNNER_FRACTION * self.best.support
                    && r.coverage >= COVERAGE_MARGIN * self.best.coverage)
        })
    }

    /// Of the best peak and the runner-up, the one covered by [`COVERAGE_MARGIN`] times more
    /// of the outline's length, if one is.
    pub fn better_covered(&self) -> Option<ShiftPeak> {
        let runner = self.runner_up?;
        let best = self.best;
        if best.coverage >= COVERAGE_MARGIN * runner.coverage {
            Some(best)
        } else if runner.coverage >= COVERAGE_MARGIN * best.coverage {
            Some(runner)
        } else {
            None
        }
    }
}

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
    /// outline edge, `(I_out − I_in) / (I_out + I_in)` from samples `SIDE_PX` either side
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
        ShiftTaps::new(&outline, frame).contrast(frame, 0, 0)
    }

    /// The shift of the outline `camera_from_model` predicts, within ±`max_shift_px` along
    /// each image axis, with the most [`support`](Self::support) on `frame`, and how clearly
    /// it wins ([`ShiftFit`]). A start a few millimetres off (a rise starting or stopping
    /// faster than any motion model predicts) is found this way in a few milliseconds,
    /// where searching the frame's detected edges
    /// ([`crate::registration::frame::align_in_plane`]) needs a wide contour detection
    /// first. The shifts are scored with the whole outline (with half its edges the tray's
    /// second peak near standing fell off the grid) on a `SHIFT_GRID_PX` grid (the support
    /// peak is ~6 px wide, `SIDE_PX` either side), and the grid's best few local maxima
    /// climbed to their pixel maximum. `None` as for `support`.
    pub fn best_shift(
        &self,
        mesh: &TriMesh,
        camera_from_model: &Pose,
        scope: &Fluoroscope,
        frame: FrameRef<'_>,
        max_shift_px: i32,
    ) -> Option<ShiftFit> {
        let outline = self.outline(mesh, camera_from_model, scope)?;
        let taps = ShiftTaps::new(&outline, frame);
        let max = max_shift_px.clamp(0, 256);
        let at = |du: i32, dv: i32| Vector2::new(du as f64, dv as f64);
        // The coarse grid: shifts g·(i − n), g·(j − n) px.
        let g = SHIFT_GRID_PX;
        let n = max / g;
        let side = (2 * n + 1) as usize;
        let mut grid = vec![f64::NEG_INFINITY; side * side];
        for j in 0..side {
            for i in 0..side {
                let (du, dv) = (g * (i as i32 - n), g * (j as i32 - n));
                if let Some(c) = taps.contrast(frame, du, dv) {
                    grid[j * side + i] = c;
                }
            }
        }
        // Its local maxima, best first (a tie keeps the smaller shift).
        let mut peaks: Vec<(f64, i32, i32)> = Vec::new();
        for j in 0..side {
            for i in 0..side {
                let c = grid[j * side + i];
                if c == f64::NEG_INFINITY {
                    continue;
                }
                let highest = (j.saturating_sub(1)..(j + 2).min(side)).all(|y| {
                    (i.saturating_sub(1)..(i + 2).min(side)).all(|x| grid[y * side + x] <= c)
                });
                if highest {
                    peaks.push((c, g * (i as i32 - n), g * (j as i32 - n)));
                }
            }
        }
        peaks.sort_by(|a, b| {
            b.0.total_cmp(&a.0)
                .then((a.1.abs() + a.2.abs()).cmp(&(b.1.abs() + b.2.abs())))
        });
        peaks.truncate(SHIFT_PEAKS);
        let apart = |a: (i32, i32), b: (i32, i32)| {
            (a.0 - b.0).abs().max((a.1 - b.1).abs()) > SHIFT_PEAK_APART_PX
        };
        // Each peak climbed to its pixel maximum with the whole outline: (support, du, dv).
        let full = |du: i32, dv: i32| {
            (du.abs() <= max && dv.abs() <= max)
                .then(|| taps.contrast(frame, du, dv))
                .flatten()
        };
        let refined: Vec<(f64, i32, i32)> = peaks
            .iter()
            .filter_map(|&(_, cu, cv)| {
                let mut best = (full(cu, cv)?, cu, cv);
                for _ in 0..SHIFT_CLIMB_STEPS {
                    let (_, u, v) = best;
                    let step = (-1..=1)
                        .flat_map(|dv| (-1..=1).map(move |du| (u + du, v + dv)))
                        .filter(|&p| p != (u, v))
                        .filter_map(|(du, dv)| full(du, dv).map(|c| (c, du, dv)))
                        .filter(|c| c.0 > best.0)
                        .max_by(|a, b| a.0.total_cmp(&b.0));
                    match step {
                        Some(c) => best = c,
                        None => break,
                    }
                }
                Some(best)
            })
            .collect();
        let peak = |&(support, du, dv): &(f64, i32, i32)| ShiftPeak {
            shift_px: at(du, dv),
            support,
            coverage: taps.coverage(frame, du, dv).unwrap_or(0.0),
        };
        let best = refined.iter().max_by(|a, b| a.0.total_cmp(&b.0))?;
        let runner_up = refined
            .iter()
            .filter(|r| apart((r.1, r.2), (best.1, best.2)))
            .max_by(|a, b| a.0.total_cmp(&b.0))
            .map(peak);
        Some(ShiftFit {
            best: peak(best),
            runner_up,
        })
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

/// An outline's samples (`SIDE_PX` outside and inside each edge) prepared for shifts by
/// whole pixels, which move each sample's bilinear cell and keep its weights: a shift then
/// costs eight pixel reads per edge (the ±32-px search scores ~300 shifts and climbs).
struct ShiftTaps {
    /// Per edge: its length and its outside and inside taps.
    edges: Vec<(f64, [Tap; 2])>,
    width: i64,
    height: i64,
}

/// A bilinear sample's cell (column, row of its top-left pixel) and weights.
#[derive(Clone, Copy)]
struct Tap {
    i: i64,
    j: i64,
    fx: f64,
    fy: f64,
}

impl ShiftTaps {
    fn new(outline: &[OutlineSample], frame: FrameRef<'_>) -> Self {
        let tap = |p: Point2<f64>| {
            let (x, y) = (p.x - 0.5, p.y - 0.5);
            if !(x.is_finite() && y.is_finite()) {
                // Off every frame, whatever the shift.
                return Tap {
                    i: i64::MIN / 4,
                    j: i64::MIN / 4,
                    fx: 0.0,
                    fy: 0.0,
                };
            }
            let (i, j) = (x.floor(), y.floor());
            Tap {
                i: i as i64,
                j: j as i64,
                fx: x - i,
                fy: y - j,
            }
        };
        let edges = outline
            .iter()
            .map(|e| {
                (
                    e.length_px,
                    [
                        tap(e.pixel + SIDE_PX * e.normal),
                        tap(e.pixel - SIDE_PX * e.normal),
                    ],
                )
            })
            .collect();
        Self {
            edges,
            width: frame.width as i64,
            height: frame.height as i64,
        }
    }

    /// Bilinear sample of `t` moved by (`du`, `dv`) (pixel centres at `k + ½`); `None` off
    /// the frame.
    fn sample(&self, frame: FrameRef<'_>, t: &Tap, du: i32, dv: i32) -> Option<f64> {
        let (i, j) = (t.i + du as i64, t.j + dv as i64);
        if i < 0 || j < 0 || i >= self.width - 1 || j >= self.height - 1 {
            return None;
        }
        let w = self.width as usize;
        let k = j as usize * w + i as usize;
        let (top, bottom) = (
            frame.pixels.get(k..k + 2)?,
            frame.pixels.get(k + w..k + w + 2)?,
        );
        let (p00, p10, p01, p11) = (
            top[0] as f64,
            top[1] as f64,
            bottom[0] as f64,
            bottom[1] as f64,
        );
        let upper = p00 + t.fx * (p10 - p00);
        let lower = p01 + t.fx * (p11 - p01);
        Some(upper + t.fy * (lower - upper))
    }

    /// Fraction of the outline's length, moved by (`du`, `dv`) pixels, whose contrast is at
    /// least [`COVERED_CONTRAST`] ([`ShiftPeak::coverage`]); `None` as for [`Self::contrast`].
    fn coverage(&self, frame: FrameRef<'_>, du: i32, dv: i32) -> Option<f64> {
        self.per_length(frame, du, dv, |length, outside, inside| {
            if (outside - inside) / (outside + inside + 1.0) >= COVERED_CONTRAST {
                length
            } else {
                0.0
            }
        })
    }

    /// Mean contrast across the outline moved by (`du`, `dv`) pixels (see
    /// [`OutlineEdges::support`]); `None` when no edge has both samples on the frame.
    fn contrast(&self, frame: FrameRef<'_>, du: i32, dv: i32) -> Option<f64> {
        self.per_length(frame, du, dv, |length, outside, inside| {
            length * (outside - inside) / (outside + inside + 1.0)
        })
    }

    /// The sum of `term(length, outside, inside)` over the edges with both samples on the
    /// frame, moved by (`du`, `dv`) pixels, per unit of their length; `None` without one.
    fn per_length(
        &self,
        frame: FrameRef<'_>,
        du: i32,
        dv: i32,
        term: impl Fn(f64, f64, f64) -> f64,
    ) -> Option<f64> {
        let (mut sum, mut weight) = (0.0, 0.0);
        for (length, [outside, inside]) in &self.edges {
            let (Some(outside), Some(inside)) = (
                self.sample(frame, outside, du, dv),
                self.sample(frame, inside, du, dv),
            ) else {
                continue;
            };
            sum += term(*length, outside, inside);
            weight += length;
        }
        (weight > 0.0).then(|| sum / weight)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::world::{SynthSettings, SyntheticWorld};
    use nalgebra::{Translation3, Vector3};

    /// The synthetic chair rise without distortion, and its fluoroscope.
    fn rise_world() -> (SyntheticWorld, Fluoroscope) {
        let settings = SynthSettings {
            frames: 29,
            distortion: false,
            ..SynthSettings::default()
        };
        let world = SyntheticWorld::new(settings).expect("world");
        let scope = *world.renderer().scope();
        (world, scope)
    }

    /// On a rendered chair-rise frame the true pose has clearly more support than the same
    /// pose moved by 8 mm in the image plane or turned by 5°, and support falls as the offset
    /// grows: what choosing among warm starts relies on.
    #[test]
    fn the_true_pose_has_the_most_support() {
        let (mut world, scope) = rise_world();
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

    /// A start a few millimetres off in the image plane is brought back to its silhouette by
    /// the outline's best shift, or the shift says that the outline fits two places, one of
    /// them the truth's (only the tray's does).
    #[test]
    fn the_best_shift_brings_a_start_back_onto_its_silhouette() {
        use crate::registration::frame::shifted_in_plane;
        let (mut world, scope) = rise_world();
        for k in [3, 14, 25] {
            let frame = world.render_frame(k).expect("frame");
            let truth = world.truth()[k];
            for (femoral, mesh, pose) in [
                (true, world.femoral_mesh(), truth.camera_from_femoral),
                (false, world.tibial_mesh(), truth.camera_from_tibial),
            ] {
                let edges = OutlineEdges::new(mesh);
                let centroid = pose * mesh.volume_centroid();
                let off = Vector2::new(-9.0, 6.0);
                let start = shifted_in_plane(&pose, &centroid, &off, &scope);
                let fit = edges
                    .best_shift(mesh, &start, &scope, frame.view(), 16)
                    .expect("a shift");
                let at_truth = edges
                    .support(mesh, &pose, &scope, frame.view())
                    .expect("support");
                // Either the outline fits one place, within 4 px of the truth (well inside
                // the 15-px band; the tray's peak is broad along its stem), with the
                // truth's support…
                let near = |p: &ShiftPeak| (p.shift_px + off).norm() <= 4.0;
                if fit.is_clear() {
                    assert!(
                        near(&fit.best),
                        "frame {k}: {fit:?} for a start {off:?} off"
                    );
                    assert!(
                        fit.best.support >= 0.9 * at_truth,
                        "{fit:?} against {at_truth}"
                    );
                } else {
                    // …or it says that it fits two places, and one of them is the truth
                    // (and the better covered, if one is); the femoral outline, with no
                    // symmetry, always fits one.
                    assert!(!femoral, "frame {k}: femoral {fit:?}");
                    assert!(
                        near(&fit.best) || fit.runner_up.is_some_and(|r| near(&r)),
                        "frame {k}: {fit:?}"
                    );
                    if let Some(covered) = fit.better_covered() {
                        assert!(near(&covered), "frame {k}: {fit:?}");
                    }
                }
            }
        }
    }

    /// A runner-up within [`AMBIGUOUS_SHIFT_FRACTION`] of the best's support makes a shift
    /// unclear; one with less, only if it is nearly as well supported
    /// ([`COVERED_RUNNER_FRACTION`]) and clearly better covered ([`COVERAGE_MARGIN`]), and
    /// then it is the better covered.
    #[test]
    fn a_nearly_as_supported_and_better_covered_runner_up_makes_a_shift_unclear() {
        let peak = |support: f64, coverage: f64| ShiftPeak {
            shift_px: Vector2::new(support, coverage),
            support,
            coverage,
        };
        let fit = |runner: ShiftPeak| ShiftFit {
            best: peak(1.0, 0.5),
            runner_up: Some(runner),
        };
        assert!(!fit(peak(0.92, 0.4)).is_clear(), "close in support");
        let covered = peak(0.8, 0.6);
        assert!(
            !fit(covered).is_clear(),
            "nearly as supported, better covered"
        );
        assert_eq!(fit(covered).better_covered(), Some(covered));
        assert!(
            fit(peak(0.8, 0.52)).is_clear(),
            "not clearly better covered"
        );
        assert!(
            fit(peak(0.7, 0.9)).is_clear(),
            "better covered, but far less supported"
        );
        assert!(
            ShiftFit {
                best: peak(1.0, 0.5),
                runner_up: None
            }
            .is_clear()
        );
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

    /// Where the sit-down starts (frame 30 of the repeating rise), every motion model misses
    /// the tray by ~11 px and its outline fits two places about as well: the one it best
    /// fits lies 6–10 px below its silhouette, and the one nearer the truth is told by how
    /// much of the outline lies on an edge.
    #[test]
    fn the_better_covered_of_two_tray_fits_is_the_true_one() {
        use crate::registration::frame::shifted_in_plane;
        let mut world = SyntheticWorld::new(SynthSettings {
            frames: 29,
            ..SynthSettings::default()
        })
        .expect("world");
        let scope = *world.renderer().scope();
        let frame = world.render_repeating(30).expect("frame");
        let pose = world.truth()[world.trial_index(30)].camera_from_tibial;
        let mesh = world.tibial_mesh();
        let edges = OutlineEdges::new(mesh);
        let centroid = pose * mesh.volume_centroid();
        for off in [
            (-11.0, 0.0),
            (-9.0, 0.0),
            (-14.0, 0.0),
            (-11.0, 3.0),
            (-11.0, -2.0),
        ] {
            let off = Vector2::new(off.0, off.1);
            let start = shifted_in_plane(&pose, &centroid, &off, &scope);
            let fit = edges
                .best_shift(mesh, &start, &scope, frame.view(), 32)
                .expect("a shift");
            assert!(!fit.is_clear(), "{off:?}: {fit:?}");
            let covered = fit.better_covered().expect("one better covered");
            // Within 5 px of the truth (the tray's peak is broad along its stem), and not
            // the best-supported peak.
            assert!((covered.shift_px + off).norm() <= 5.0, "{off:?}: {fit:?}");
            assert_ne!(covered, fit.best, "{off:?}: {fit:?}");
        }
    }
}
