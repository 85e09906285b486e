//! Distortion calibration from a bead-grid frame (`notes/algorithms.md` §3, "global
//! polynomial"; Gronenschild: a global fit reproduces 4–10× better than local cell models).
//!
//! 1. **Lattice indices** ([`walk_lattice`]): from an origin bead — the larger marker bead
//!    nearer the image centre when the grid has two markers side by side (the synthetic grid's
//!    3 mm beads at (0, 0) and (1, 0)), else the bead nearest the image centre — a
//!    breadth-first walk predicts each neighbour from the local lattice steps (taken from the
//!    neighbours already found, so the slowly growing pincushion spacing is followed) and takes
//!    the nearest bead within 30 % of a step.
//! 2. **Polynomial** `P`: distorted pixel → lattice plane (mm), a tensor Legendre basis of
//!    total degree `n` on coordinates scaled to [−1, 1] over the image; `n` ∈ 3..=5 chosen by
//!    5-fold held-out bead residual, with at least 3 beads per coefficient.
//! 3. **Corrected image**: `C(x) = c + J⁻¹ (P(x) − P(c))`, `c` the image centre and `J` the
//!    Jacobian of the distorted → lattice map at `c`. The corrected image therefore equals
//!    the raw one at the image centre, with unit Jacobian there, and is otherwise free of the
//!    intensifier's distortion: the lattice's own scale, rotation and position (which `P`
//!    carries) drop out. An intensifier has no distortion at its optical centre; the synthetic
//!    one's centre is a few pixels from the image centre, where its Jacobian differs from
//!    unity by ~3·10⁻⁵, so an exact `J` recovers the ideal pixel frame to ~10⁻⁴ px at the
//!    centre and ~3·10⁻⁵ in scale. The intrinsic calibration then measures principal distance
//!    and point in this frame.
//!
//!    **The gauge `J`.** S-distortion turns the image by an angle ∝ ρ (a cone at the centre)
//!    that no polynomial follows there: the fitted `P`'s own Jacobian at `c` is turned by
//!    ~6·10⁻⁴ rad, which turns the whole corrected image (0.3 px RMS on a 1024² frame,
//!    although the shape is right to 0.03 px). So `J` is `dP/dx(c)` times the turn of the
//!    correction that an auxiliary fit with the S-distortion terms `r̂·x̂, r̂·ŷ` (zero
//!    Jacobian at the centre) makes to it; not its scale, which those terms bias by a few
//!    10⁻⁴ (a depth bias of a few tenths of a millimetre). `C` then matches the ideal frame to
//!    ~0.05 px RMS (`experiment calibration-check`).
//! 4. **Inverse** `C⁻¹` (corrected → distorted, for remapping frames): a second polynomial
//!    fitted to `C` on a dense sample of the calibrated disk, of the lowest order (≥ n) whose
//!    round trip stays below 10⁻³ px, up to 9.
//!
//! [`DistortionCalibration`] is the file the pipeline reads (TOML).

use std::path::Path;

use nalgebra::{DMatrix, Matrix2, Point2, Vector2};
use serde::{Deserialize, Serialize};

use super::CalibrationError;
use super::beads::{BeadDetectorParams, DetectedBead, detect_beads};
use crate::imaging::GrayFrame;

/// Lowest polynomial order tried for the fit.
pub const MIN_ORDER: u32 = 3;
/// Highest polynomial order tried for the fit.
pub const MAX_ORDER: u32 = 5;
/// Highest order of the inverse polynomial.
pub const MAX_INVERSE_ORDER: u32 = 9;
/// Beads required per polynomial coefficient (notes §3).
pub const BEADS_PER_COEFFICIENT: usize = 3;
/// Largest number of S-distortion term pairs.
pub const MAX_S_TERMS: u32 = 2;
/// S-distortion term pairs of the auxiliary fit that fixes the gauge `J` (the stored maps are
/// pure polynomials).
pub const GAUGE_S_TERMS: u32 = 1;
/// Round trip the inverse aims for (px).
const INVERSE_TARGET_PX: f64 = 1e-3;

/// Number of coefficients of a total-degree-`n` polynomial in two variables.
pub fn coefficient_count(order: u32) -> usize {
    ((order + 1) * (order + 2) / 2) as usize
}

/// Coefficients per coordinate of the calibration's map of `order` (Legendre terms plus the
/// S-distortion pairs).
pub fn term_count(order: u32) -> usize {
    coefficient_count(order) + 2 * GAUGE_S_TERMS as usize
}

/// Legendre polynomials `P_0..=P_n` at `t` and their derivatives.
fn legendre(n: usize, t: f64, p: &mut [f64; 10], dp: &mut [f64; 10]) {
    p[0] = 1.0;
    dp[0] = 0.0;
    if n >= 1 {
        p[1] = t;
        dp[1] = 1.0;
    }
    for k in 1..n {
        let kf = k as f64;
        p[k + 1] = ((2.0 * kf + 1.0) * t * p[k] - kf * p[k - 1]) / (kf + 1.0);
        dp[k + 1] = dp[k - 1] + (2.0 * kf + 1.0) * p[k];
    }
}

/// Pixel → [−1, 1] scaling of both polynomials: `x̂ = (x − centre_x) / half_width`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    /// Centre of the scaling, x (pixels).
    pub centre_x_px: f64,
    /// Centre of the scaling, y (pixels).
    pub centre_y_px: f64,
    /// Half range, x (pixels).
    pub half_width_px: f64,
    /// Half range, y (pixels).
    pub half_height_px: f64,
}

impl Normalisation {
    /// The whole image onto [−1, 1]².
    pub fn image(width_px: u32, height_px: u32) -> Self {
        Self {
            centre_x_px: 0.5 * width_px as f64,
            centre_y_px: 0.5 * height_px as f64,
            half_width_px: 0.5 * width_px as f64,
            half_height_px: 0.5 * height_px as f64,
        }
    }

    fn apply(&self, p: &Point2<f64>) -> (f64, f64) {
        (
            (p.x - self.centre_x_px) / self.half_width_px,
            (p.y - self.centre_y_px) / self.half_height_px,
        )
    }
}

/// A 2-D → 2-D polynomial in the tensor Legendre basis of total degree `order`, terms ordered
/// by total degree, then by the power of ŷ: `P_0(x̂)P_0(ŷ), P_1(x̂)P_0(ŷ), P_0(x̂)P_1(ŷ), …`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolyMap {
    /// Total degree.
    pub order: u32,
    /// Number of S-distortion term pairs `r̂^(2k−1)·x̂, r̂^(2k−1)·ŷ` (k = 1..) appended to the
    /// Legendre terms (`r̂ = √(x̂² + ŷ²)`).
    #[serde(default)]
    pub s_terms: u32,
    /// Coefficients of the output x.
    pub x: Vec<f64>,
    /// Coefficients of the output y.
    pub y: Vec<f64>,
}

impl PolyMap {
    fn check(&self) -> Result<(), String> {
        if self.s_terms > MAX_S_TERMS {
            return Err(format!("s_terms {} exceeds {MAX_S_TERMS}", self.s_terms));
        }
        let m = coefficient_count(self.order) + 2 * self.s_terms as usize;
        if self.order > MAX_INVERSE_ORDER {
            return Err(format!(
                "polynomial order {} exceeds {MAX_INVERSE_ORDER}",
                self.order
            ));
        }
        if self.x.len() != m || self.y.len() != m {
            return Err(format!(
                "order {} with {} S-distortion pairs needs {m} coefficients per coordinate, found {} and {}",
                self.order,
                self.s_terms,
                self.x.len(),
                self.y.len()
            ));
        }
        if self.x.iter().chain(&self.y).any(|c| !c.is_finite()) {
            return Err("a coefficient is not a finite number".into());
        }
        Ok(())
    }

    /// Basis values (and their derivatives in x̂ and ŷ when asked) at normalised `(x̂, ŷ)`.
    fn basis(
        order: u32,
        s_terms: u32,
        xh: f64,
        yh: f64,
        out: &mut Vec<f64>,
        grad: Option<&mut Vec<[f64; 2]>>,
    ) {
        let n = order as usize;
        let (mut px, mut dpx, mut py, mut dpy) = ([0.0; 10], [0.0; 10], [0.0; 10], [0.0; 10]);
        legendre(n, xh, &mut px, &mut dpx);
        legendre(n, yh, &mut py, &mut dpy);
        out.clear();
        let mut g = grad;
        if let Some(g) = g.as_deref_mut() {
            g.clear();
        }
        for d in 0..=n {
            for b in 0..=d {
                let a = d - b;
                out.push(px[a] * py[b]);
                if let Some(g) = g.as_deref_mut() {
                    g.push([dpx[a] * py[b], px[a] * dpy[b]]);
                }
            }
        }
        // S-distortion: a rotation growing with odd powers of the radius, a cone at the centre
        // that polynomials only smooth over (their Jacobian there would pick up a spurious
        // rotation). These terms have zero Jacobian at the centre.
        let r = xh.hypot(yh);
        for k in 1..=s_terms {
            let e = (2 * k - 1) as i32;
            let rp = r.powi(e);
            out.push(rp * xh);
            out.push(rp * yh);
            if let Some(g) = g.as_deref_mut() {
                // d(r^e x)/dx = r^e + e r^(e−2) x², d(r^e x)/dy = e r^(e−2) x y.
                let q = if r > 0.0 {
                    e as f64 * r.powi(e - 2)
                } else {
                    0.0
                };
                g.push([rp + q * xh * xh, q * xh * yh]);
                g.push([q * xh * yh, rp + q * yh * yh]);
            }
        }
    }

    fn eval_normalised(&self, xh: f64, yh: f64) -> Point2<f64> {
        let mut basis = Vec::with_capacity(self.x.len());
        Self::basis(self.order, self.s_terms, xh, yh, &mut basis, None);
        let x = basis.iter().zip(&self.x).map(|(b, c)| b * c).sum();
        let y = basis.iter().zip(&self.y).map(|(b, c)| b * c).sum();
        Point2::new(x, y)
    }

    /// Value at pixel `p` under `norm`.
    pub fn eval(&self, norm: &Normalisation, p: &Point2<f64>) -> Point2<f64> {
        let (xh, yh) = norm.apply(p);
        self.eval_normalised(xh, yh)
    }

    /// Jacobian (output per input pixel) at pixel `p`.
    pub fn jacobian(&self, norm: &Normalisation, p: &Point2<f64>) -> Matrix2<f64> {
        let (xh, yh) = norm.apply(p);
        let mut basis = Vec::new();
        let mut grad = Vec::new();
        Self::basis(
            self.order,
            self.s_terms,
            xh,
            yh,
            &mut basis,
            Some(&mut grad),
        );
        let mut j = Matrix2::zeros();
        for (g, (cx, cy)) in grad.iter().zip(self.x.iter().zip(&self.y)) {
            j[(0, 0)] += cx * g[0] / norm.half_width_px;
            j[(0, 1)] += cx * g[1] / norm.half_height_px;
            j[(1, 0)] += cy * g[0] / norm.half_width_px;
            j[(1, 1)] += cy * g[1] / norm.half_height_px;
        }
        j
    }

    /// Least-squares fit of `targets` at pixel `inputs`; `None` if the system is singular.
    fn fit(
        order: u32,
        s_terms: u32,
        norm: &Normalisation,
        inputs: &[Point2<f64>],
        targets: &[Point2<f64>],
    ) -> Option<Self> {
        let m = coefficient_count(order) + 2 * s_terms as usize;
        if inputs.len() < m {
            return None;
        }
        let mut a = DMatrix::<f64>::zeros(inputs.len(), m);
        let mut b = DMatrix::<f64>::zeros(inputs.len(), 2);
        let mut basis = Vec::with_capacity(m);
        for (r, (p, t)) in inputs.iter().zip(targets).enumerate() {
            let (xh, yh) = norm.apply(p);
            Self::basis(order, s_terms, xh, yh, &mut basis, None);
            for (c, v) in basis.iter().enumerate() {
                a[(r, c)] = *v;
            }
            b[(r, 0)] = t.x;
            b[(r, 1)] = t.y;
        }
        let svd = a.svd(true, true);
        let s_max = svd.singular_values.max();
        let s_min = svd.singular_values.min();
        if s_max.is_nan() || s_max <= 0.0 || s_min < 1e-10 * s_max {
            return None;
        }
        let sol = svd.solve(&b, 1e-12 * s_max).ok()?;
        Some(Self {
            order,
            s_terms,
            x: sol.column(0).iter().copied().collect(),
            y: sol.column(1).iter().copied().collect(),
        })
    }
}

/// The distortion calibration file: the correction `C` (distorted → corrected pixels) and its
/// inverse, with the fit's figures. See the module documentation for the convention.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistortionCalibration {
    /// Always `distorted_to_corrected` for `corrected_from_distorted` (documentation).
    pub convention: String,
    /// Image width the calibration refers to (pixels).
    pub width_px: u32,
    /// Image height (pixels).
    pub height_px: u32,
    /// Order of the fitted polynomial (3–5).
    pub order: u32,
    /// Pixel → [−1, 1] scaling shared by both polynomials.
    pub normalisation: Normalisation,
    /// `C`: distorted pixel → corrected pixel.
    pub corrected_from_distorted: PolyMap,
    /// `C⁻¹`: corrected pixel → distorted pixel.
    pub distorted_from_corrected: PolyMap,
    /// Centre of the disk the beads covered, in distorted pixels (outside it the polynomial
    /// extrapolates).
    pub valid_centre_px: [f64; 2],
    /// Radius of that disk (pixels).
    pub valid_radius_px: f64,
    /// Grid pitch the calibration was made with (mm).
    pub pitch_mm: f64,
    /// Lattice scale at the image centre: corrected pixels per mm on the grid plane.
    pub grid_px_per_mm: f64,
    /// Beads used in the final fit.
    pub beads_used: usize,
    /// Beads found but left out (no lattice index, or outliers of the fit).
    pub beads_rejected: usize,
    /// RMS bead residual of the fit, in corrected pixels.
    pub rms_residual_px: f64,
    /// Largest bead residual (pixels).
    pub max_residual_px: f64,
    /// Held-out (5-fold) RMS residual of the chosen order (pixels).
    pub held_out_rms_px: f64,
    /// Largest `|C⁻¹(C(x)) − x|` over the valid disk (pixels).
    pub round_trip_max_px: f64,
}

/// The convention string written to the file.
pub const CONVENTION: &str = "corrected = c + inv(J) (P(distorted) - P(c)), c = image centre";

impl DistortionCalibration {
    /// Corrected pixel position of a distorted one.
    pub fn correct(&self, distorted: &Point2<f64>) -> Point2<f64> {
        self.corrected_from_distorted
            .eval(&self.normalisation, distorted)
    }

    /// Distorted pixel position of a corrected one.
    pub fn distort(&self, corrected: &Point2<f64>) -> Point2<f64> {
        self.distorted_from_corrected
            .eval(&self.normalisation, corrected)
    }

    /// True when a distorted pixel lies inside the disk the beads covered.
    pub fn is_calibrated_at(&self, distorted: &Point2<f64>) -> bool {
        (distorted - Point2::from(self.valid_centre_px)).norm() <= self.valid_radius_px
    }

    /// Checks that the file describes a usable map.
    pub fn validate(&self) -> Result<(), String> {
        if self.width_px < 16
            || self.height_px < 16
            || self.width_px > 16384
            || self.height_px > 16384
        {
            return Err(format!(
                "image size {}×{} is not valid (16 to 16384 per side)",
                self.width_px, self.height_px
            ));
        }
        let n = &self.normalisation;
        if ![
            n.centre_x_px,
            n.centre_y_px,
            n.half_width_px,
            n.half_height_px,
        ]
        .iter()
        .all(|v| v.is_finite())
            || n.half_width_px <= 0.0
            || n.half_height_px <= 0.0
        {
            return Err("normalisation must be finite with positive half ranges".into());
        }
        self.corrected_from_distorted
            .check()
            .map_err(|e| format!("corrected_from_distorted: {e}"))?;
        self.distorted_from_corrected
            .check()
            .map_err(|e| format!("distorted_from_corrected: {e}"))?;
        if !(self.valid_radius_px.is_finite()
            && self.valid_radius_px > 0.0
            && self.valid_centre_px.iter().all(|v| v.is_finite()))
        {
            return Err("valid disk must be finite with a positive radius".into());
        }
        Ok(())
    }

    /// Reads a calibration file (errors name the file).
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = crate::files::read_text_bounded(path, crate::files::MAX_TEXT_BYTES).map_err(
            |source| CalibrationError::Io {
                path: path.to_path_buf(),
                source,
            },
        )?;
        Self::parse(&text, path)
    }

    /// Parses a calibration's `text`, checked as [`load`](Self::load) checks it; errors name
    /// `path`, where the text came from.
    pub fn parse(text: &str, path: &Path) -> Result<Self, CalibrationError> {
        let cal: Self = toml::from_str(text).map_err(|e| CalibrationError::File {
            path: path.to_path_buf(),
            why: format!("not a distortion calibration: {}", e.message()),
        })?;
        cal.validate().map_err(|why| CalibrationError::File {
            path: path.to_path_buf(),
            why,
        })?;
        Ok(cal)
    }

    /// Writes the calibration through a temporary file and a rename.
    pub fn save(&self, path: &Path) -> Result<(), CalibrationError> {
        let text = toml::to_string(self).map_err(|e| CalibrationError::File {
            path: path.to_path_buf(),
            why: format!("cannot serialise: {e}"),
        })?;
        let header = "# fluorotrack distortion calibration (notes/algorithms.md §3).\n\
                      # corrected_from_distorted: C(x) = c + inv(J)·(P(x) − P(c)), P the fitted\n\
                      # polynomial distorted pixel → grid plane, c the image centre, J = dP/dx at c.\n\
                      # Both maps: tensor Legendre basis on (x − centre)/half, total degree `order`.\n";
        crate::imaging::jointtrack::write_atomically(path, &format!("{header}{text}")).map_err(
            |e| CalibrationError::File {
                path: path.to_path_buf(),
                why: e.to_string(),
            },
        )
    }
}

/// Settings of the distortion calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistortionFitParams {
    /// Bead detector settings.
    pub beads: BeadDetectorParams,
    /// Lowest order tried.
    pub min_order: u32,
    /// Highest order tried.
    pub max_order: u32,
    /// Folds of the held-out order selection.
    pub folds: usize,
    /// Neighbour search radius as a fraction of the lattice step.
    pub walk_tolerance: f64,
}

impl Default for DistortionFitParams {
    fn default() -> Self {
        Self {
            beads: BeadDetectorParams::default(),
            min_order: MIN_ORDER,
            max_order: MAX_ORDER,
            folds: 5,
            walk_tolerance: 0.3,
        }
    }
}

/// Held-out residual of one candidate order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OrderScore {
    /// Polynomial order.
    pub order: u32,
    /// Coefficients per coordinate.
    pub coefficients: usize,
    /// 5-fold held-out RMS bead residual (pixels).
    pub held_out_rms_px: f64,
}

/// A grid bead with its lattice index and fit residual.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GridBead {
    /// The detection.
    pub bead: DetectedBead,
    /// Lattice index, if the walk reached it.
    pub index: Option<[i32; 2]>,
    /// Residual of the final fit in corrected pixels (`None` if not used).
    pub residual_px: Option<f64>,
}

/// Everything the distortion calibration found: the calibration and how it was made.
#[derive(Debug, Clone, Serialize)]
pub struct GridCalibration {
    /// The calibration.
    #[serde(skip)]
    pub calibration: DistortionCalibration,
    /// Every detected bead.
    pub beads: Vec<GridBead>,
    /// Whether the walk started at the two marker beads.
    pub started_at_markers: bool,
    /// Held-out residual per order tried.
    pub order_scores: Vec<OrderScore>,
    /// RMS round trip `C⁻¹(C(x)) − x` over the valid disk (pixels).
    pub round_trip_rms_px: f64,
}

/// Assigns lattice indices to `points` by a breadth-first walk from `origin`, whose index is
/// (0, 0), with initial lattice steps `a` (+i) and `b` (+j) in pixels. Each neighbour is
/// predicted from the local steps (measured from neighbours already indexed where possible)
/// and accepted if a point lies within `tolerance·|step|` of the prediction.
pub fn walk_lattice(
    points: &[Point2<f64>],
    origin: usize,
    a: Vector2<f64>,
    b: Vector2<f64>,
    tolerance: f64,
) -> Vec<Option<[i32; 2]>> {
    use std::collections::{HashMap, VecDeque};
    let mut index: Vec<Option<[i32; 2]>> = vec![None; points.len()];
    let mut at: HashMap<[i32; 2], usize> = HashMap::new();
    let mut steps: Vec<(Vector2<f64>, Vector2<f64>)> = vec![(a, b); points.len()];
    if origin >= points.len() {
        return index;
    }
    index[origin] = Some([0, 0]);
    at.insert([0, 0], origin);
    let mut queue = VecDeque::from([origin]);
    while let Some(k) = queue.pop_front() {
        let Some([i, j]) = index[k] else { continue };
        let p = points[k];
        // Local steps from indexed neighbours, else inherited.
        let (mut sa, mut sb) = steps[k];
        if let Some(&n) = at.get(&[i + 1, j]) {
            sa = points[n] - p;
        } else if let Some(&n) = at.get(&[i - 1, j]) {
            sa = p - points[n];
        }
        if let Some(&n) = at.get(&[i, j + 1]) {
            sb = points[n] - p;
        } else if let Some(&n) = at.get(&[i, j - 1]) {
            sb = p - points[n];
        }
        steps[k] = (sa, sb);
        for (di, dj, step) in [(1, 0, sa), (-1, 0, -sa), (0, 1, sb), (0, -1, -sb)] {
            let target = [i + di, j + dj];
            if at.contains_key(&target) {
                continue;
            }
            let q = p + step;
            let radius = tolerance * step.norm();
            let best = points
                .iter()
                .enumerate()
                .map(|(n, pt)| (n, (pt - q).norm()))
                .filter(|&(_, d)| d <= radius)
                .min_by(|x, y| x.1.total_cmp(&y.1));
            if let Some((n, _)) = best
                && index[n].is_none()
            {
                index[n] = Some(target);
                at.insert(target, n);
                steps[n] = (sa, sb);
                queue.push_back(n);
            }
        }
    }
    index
}

/// Distance from `k` to its nearest other point, and that point.
fn nearest_other(points: &[Point2<f64>], k: usize) -> Option<(usize, f64)> {
    points
        .iter()
        .enumerate()
        .filter(|&(n, _)| n != k)
        .map(|(n, p)| (n, (p - points[k]).norm()))
        .min_by(|x, y| x.1.total_cmp(&y.1))
}

/// Origin and initial steps of a grid walk: the marker pair, or the bead nearest the centre
/// and its nearest neighbour. `b` is `a` turned by −90° in pixel coordinates (rows down), so
/// `j` grows upwards in the image as on the synthetic grid.
fn grid_start(beads: &[DetectedBead], centre: Point2<f64>) -> Option<(usize, Vector2<f64>, bool)> {
    let points: Vec<Point2<f64>> = beads.iter().map(|b| b.centre_px).collect();
    let mut areas: Vec<f64> = beads.iter().map(|b| b.area_px).collect();
    areas.sort_by(f64::total_cmp);
    let median = *areas.get(areas.len() / 2)?;
    let markers: Vec<usize> = (0..beads.len())
        .filter(|&k| beads[k].area_px > 1.6 * median)
        .collect();
    if let [m0, m1] = markers[..] {
        let d = (points[m0] - points[m1]).norm();
        // Side by side: no bead in between, and about one lattice step apart.
        let typical = nearest_other(&points, m0).map(|x| x.1).unwrap_or(d);
        if d < 1.5 * typical {
            let (o, other) = if (points[m0] - centre).norm() <= (points[m1] - centre).norm() {
                (m0, m1)
            } else {
                (m1, m0)
            };
            return Some((o, points[other] - points[o], true));
        }
    }
    let origin = (0..points.len()).min_by(|&x, &y| {
        (points[x] - centre)
            .norm()
            .total_cmp(&(points[y] - centre).norm())
    })?;
    let (n, _) = nearest_other(&points, origin)?;
    Some((origin, points[n] - points[origin], false))
}

/// `a` turned by −90° in pixel coordinates (x right, y down): the upward perpendicular.
pub(crate) fn perpendicular_up(a: Vector2<f64>) -> Vector2<f64> {
    Vector2::new(a.y, -a.x)
}

/// The correction `C` from a fitted `P` (distorted px → grid mm): `C = c + J⁻¹(P − P(c))`,
/// as a polynomial in the same basis. Returns `C` and `|det J|^{1/2}` (mm per px).
fn correction_from_lattice_fit(
    p: &PolyMap,
    j: &Matrix2<f64>,
    norm: &Normalisation,
    centre: &Point2<f64>,
) -> Option<(PolyMap, f64)> {
    let j = *j;
    let j_inv = j.try_inverse()?;
    let pc = p.eval(norm, centre);
    let mut x: Vec<f64> =
        p.x.iter()
            .zip(&p.y)
            .map(|(a, b)| j_inv[(0, 0)] * a + j_inv[(0, 1)] * b)
            .collect();
    let mut y: Vec<f64> =
        p.x.iter()
            .zip(&p.y)
            .map(|(a, b)| j_inv[(1, 0)] * a + j_inv[(1, 1)] * b)
            .collect();
    let shift = j_inv * pc.coords;
    x[0] += centre.x - shift.x;
    y[0] += centre.y - shift.y;
    Some((
        PolyMap {
            order: p.order,
            s_terms: p.s_terms,
            x,
            y,
        },
        j.determinant().abs().sqrt(),
    ))
}

/// Fits `P` of `order` and returns per-bead residuals in corrected pixels.
fn fit_and_residuals(
    order: u32,
    norm: &Normalisation,
    centre: &Point2<f64>,
    fit_px: &[Point2<f64>],
    fit_mm: &[Point2<f64>],
    eval_px: &[Point2<f64>],
    eval_mm: &[Point2<f64>],
) -> Option<(PolyMap, Vec<f64>)> {
    let p = PolyMap::fit(order, 0, norm, fit_px, fit_mm)?;
    let j_inv = p.jacobian(norm, centre).try_inverse()?;
    let res = eval_px
        .iter()
        .zip(eval_mm)
        .map(|(x, l)| (j_inv * (p.eval(norm, x) - l)).norm())
        .collect();
    Some((p, res))
}

fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// Calibrates the distortion from a bead-grid frame of lattice pitch `pitch_mm`; `name`
/// names the frame in errors.
pub fn calibrate_distortion(
    frame: &GrayFrame,
    name: &str,
    pitch_mm: f64,
    params: &DistortionFitParams,
) -> Result<GridCalibration, CalibrationError> {
    let fit_err = |why: String| CalibrationError::Fit {
        frame: name.to_string(),
        why,
    };
    if !(pitch_mm.is_finite() && pitch_mm > 0.0) {
        return Err(fit_err(format!("grid pitch {pitch_mm} mm is not valid")));
    }
    if params.min_order < 1
        || params.max_order > MAX_ORDER + 2
        || params.min_order > params.max_order
    {
        return Err(fit_err(format!(
            "polynomial orders {}..={} are not valid",
            params.min_order, params.max_order
        )));
    }
    let det = detect_beads(frame, name, &params.beads)?;
    let need = BEADS_PER_COEFFICIENT * term_count(params.min_order);
    if det.beads.len() < need {
        return Err(CalibrationError::TooFewBeads {
            frame: name.into(),
            found: det.beads.len(),
            need,
            what: "beads".into(),
        });
    }
    let (w, h) = (frame.width, frame.height);
    let centre = Point2::new(0.5 * w as f64, 0.5 * h as f64);
    let norm = Normalisation::image(w, h);
    let (origin, a, started_at_markers) =
        grid_start(&det.beads, centre).ok_or_else(|| fit_err("no beads to start from".into()))?;
    let points: Vec<Point2<f64>> = det.beads.iter().map(|b| b.centre_px).collect();
    let index = walk_lattice(
        &points,
        origin,
        a,
        perpendicular_up(a),
        params.walk_tolerance,
    );
    let mut used: Vec<usize> = (0..points.len()).filter(|&k| index[k].is_some()).collect();
    if used.len() < need {
        return Err(CalibrationError::TooFewBeads {
            frame: name.into(),
            found: used.len(),
            need,
            what: "grid beads with lattice indices".into(),
        });
    }
    let lattice_mm = |k: usize| {
        let [i, j] = index[k].unwrap_or([0, 0]);
        Point2::new(i as f64 * pitch_mm, j as f64 * pitch_mm)
    };
    // Outliers: a bead the walk mis-indexed or a corrupted centroid. Fit at the lowest order,
    // drop residuals far above the robust spread, repeat.
    for _ in 0..3 {
        let px: Vec<_> = used.iter().map(|&k| points[k]).collect();
        let mm: Vec<_> = used.iter().map(|&k| lattice_mm(k)).collect();
        let order = params.max_order.min(
            (params.min_order..=params.max_order)
                .rev()
                .find(|&o| used.len() >= BEADS_PER_COEFFICIENT * term_count(o))
                .unwrap_or(params.min_order),
        );
        let (_, res) = fit_and_residuals(order, &norm, &centre, &px, &mm, &px, &mm)
            .ok_or_else(|| fit_err("the bead positions do not determine a polynomial".into()))?;
        let mut sorted = res.clone();
        sorted.sort_by(f64::total_cmp);
        let sigma = 1.4826 * sorted[sorted.len() / 2];
        let limit = (8.0 * sigma).max(0.5);
        let before = used.len();
        used = used
            .iter()
            .zip(&res)
            .filter(|&(_, r)| *r <= limit)
            .map(|(&k, _)| k)
            .collect();
        if used.len() == before {
            break;
        }
    }
    if used.len() < need {
        return Err(CalibrationError::TooFewBeads {
            frame: name.into(),
            found: used.len(),
            need,
            what: "grid beads consistent with a smooth distortion".into(),
        });
    }
    let px: Vec<_> = used.iter().map(|&k| points[k]).collect();
    let mm: Vec<_> = used.iter().map(|&k| lattice_mm(k)).collect();

    // Order by k-fold held-out residual.
    let folds = params.folds.max(2);
    let mut order_scores = Vec::new();
    for order in params.min_order..=params.max_order {
        let m = term_count(order);
        if px.len() < BEADS_PER_COEFFICIENT * m {
            continue;
        }
        let mut held = Vec::with_capacity(px.len());
        for f in 0..folds {
            let (mut tp, mut tm, mut ep, mut em) = (vec![], vec![], vec![], vec![]);
            for (k, (p, l)) in px.iter().zip(&mm).enumerate() {
                if k % folds == f {
                    ep.push(*p);
                    em.push(*l);
                } else {
                    tp.push(*p);
                    tm.push(*l);
                }
            }
            if let Some((_, r)) = fit_and_residuals(order, &norm, &centre, &tp, &tm, &ep, &em) {
                held.extend(r);
            }
        }
        if held.len() == px.len() {
            order_scores.push(OrderScore {
                order,
                coefficients: m,
                held_out_rms_px: rms(&held),
            });
        }
    }
    let best = order_scores
        .iter()
        .min_by(|x, y| x.held_out_rms_px.total_cmp(&y.held_out_rms_px))
        .copied()
        .ok_or_else(|| fit_err("no polynomial order could be cross-validated".into()))?;
    let (p, res) = fit_and_residuals(best.order, &norm, &centre, &px, &mm, &px, &mm)
        .ok_or_else(|| fit_err("the final polynomial fit is singular".into()))?;
    // The gauge: J from a fit that also carries the S-distortion terms, whose rotation ∝ ρ
    // is a cone at the centre; the pure polynomial smooths it over and its own Jacobian there
    // is turned by ~6·10⁻⁴ rad (0.3 px at the rim of a 1024² frame).
    let gauge = PolyMap::fit(best.order, GAUGE_S_TERMS, &norm, &px, &mm)
        .ok_or_else(|| fit_err("the gauge fit is singular".into()))?;
    // Only the rotation of the gauge fit's correction to the pure polynomial's Jacobian is
    // taken: the cone is a rotation, the extra terms make the fit's anisotropic part noisier,
    // and they bias its scale. On the synthetic grid (seeds 1–5) the gauge fit's scale at the
    // centre was 1.3–4.1·10⁻⁴ too large (the corrected image magnified by that: 0.1–0.35 mm of
    // depth at 850 mm), the pure polynomial's 0.6–1.2·10⁻⁴ too small; taking the scale from
    // the latter cut the residual to the ideal frame from 0.07–0.16 to 0.04–0.10 px RMS.
    let j_pure = p.jacobian(&norm, &centre);
    let j_gauge = gauge.jacobian(&norm, &centre);
    let m = j_pure
        .try_inverse()
        .ok_or_else(|| fit_err("the fitted map is singular at the image centre".into()))?
        * j_gauge;
    let (ca, cb) = (0.5 * (m[(0, 0)] + m[(1, 1)]), 0.5 * (m[(1, 0)] - m[(0, 1)]));
    let turn = ca.hypot(cb);
    if turn <= 0.0 || !turn.is_finite() {
        return Err(fit_err(
            "the gauge fit is singular at the image centre".into(),
        ));
    }
    let (ca, cb) = (ca / turn, cb / turn);
    let j = j_pure * Matrix2::new(ca, -cb, cb, ca);
    let (correction, mm_per_px) = correction_from_lattice_fit(&p, &j, &norm, &centre)
        .ok_or_else(|| fit_err("the fitted map is singular at the image centre".into()))?;

    // The calibrated disk: around the beads' centroid, out to the farthest bead plus half a
    // step.
    let mean = px.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / px.len() as f64;
    let step_px = pitch_mm / mm_per_px;
    let valid_radius_px = px
        .iter()
        .map(|p| (p.coords - mean).norm())
        .fold(0.0, f64::max)
        + 0.5 * step_px;
    let valid_centre = Point2::from(mean);

    // The inverse on a dense sample of the disk (slightly enlarged).
    let sample = disk_grid(&valid_centre, valid_radius_px + 2.0, 96, 0.0);
    let corrected: Vec<_> = sample.iter().map(|x| correction.eval(&norm, x)).collect();
    let check = disk_grid(&valid_centre, valid_radius_px, 71, 0.37);
    let mut inverse = None;
    for order in best.order..=MAX_INVERSE_ORDER {
        let Some(inv) = PolyMap::fit(order, 0, &norm, &corrected, &sample) else {
            continue;
        };
        let errs: Vec<f64> = check
            .iter()
            .map(|x| (inv.eval(&norm, &correction.eval(&norm, x)) - x).norm())
            .collect();
        let worst = errs.iter().copied().fold(0.0, f64::max);
        let done = worst < INVERSE_TARGET_PX;
        let better = inverse
            .as_ref()
            .is_none_or(|(_, w, _): &(PolyMap, f64, f64)| worst < *w);
        if better {
            inverse = Some((inv, worst, rms(&errs)));
        }
        if done {
            break;
        }
    }
    let (inverse, round_trip_max_px, round_trip_rms_px) =
        inverse.ok_or_else(|| fit_err("the inverse polynomial fit is singular".into()))?;

    let mut residual_of = vec![None; points.len()];
    for (&k, r) in used.iter().zip(&res) {
        residual_of[k] = Some(*r);
    }
    let calibration = DistortionCalibration {
        convention: CONVENTION.into(),
        width_px: w,
        height_px: h,
        order: best.order,
        normalisation: norm,
        corrected_from_distorted: correction,
        distorted_from_corrected: inverse,
        valid_centre_px: [valid_centre.x, valid_centre.y],
        valid_radius_px,
        pitch_mm,
        grid_px_per_mm: 1.0 / mm_per_px,
        beads_used: used.len(),
        beads_rejected: points.len() - used.len(),
        rms_residual_px: rms(&res),
        max_residual_px: res.iter().copied().fold(0.0, f64::max),
        held_out_rms_px: best.held_out_rms_px,
        round_trip_max_px,
    };
    Ok(GridCalibration {
        calibration,
        beads: det
            .beads
            .iter()
            .enumerate()
            .map(|(k, b)| GridBead {
                bead: *b,
                index: index[k],
                residual_px: residual_of[k],
            })
            .collect(),
        started_at_markers,
        order_scores,
        round_trip_rms_px,
    })
}

/// Points of an `n × n` grid over the square around a disk that fall inside it, shifted by
/// `offset` of a cell.
fn disk_grid(centre: &Point2<f64>, radius: f64, n: usize, offset: f64) -> Vec<Point2<f64>> {
    let step = 2.0 * radius / n as f64;
    let mut out = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let p = Point2::new(
                centre.x - radius + (i as f64 + offset) * step,
                centre.y - radius + (j as f64 + offset) * step,
            );
            if (p - centre).norm() <= radius {
                out.push(p);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::calibration::beads::tests::render_phantom;

    #[test]
    fn legendre_values_and_derivatives() {
        let (mut p, mut dp) = ([0.0; 10], [0.0; 10]);
        legendre(5, 0.3, &mut p, &mut dp);
        let t: f64 = 0.3;
        assert!((p[2] - 0.5 * (3.0 * t * t - 1.0)).abs() < 1e-15);
        assert!((p[3] - 0.5 * (5.0 * t.powi(3) - 3.0 * t)).abs() < 1e-15);
        assert!((dp[3] - 0.5 * (15.0 * t * t - 3.0)).abs() < 1e-14);
        let (mut q, mut dq) = ([0.0; 10], [0.0; 10]);
        legendre(5, 0.3 + 1e-7, &mut q, &mut dq);
        assert!(((q[5] - p[5]) / 1e-7 - dp[5]).abs() < 1e-6);
    }

    #[test]
    fn walk_indexes_a_distorted_lattice_from_its_origin() {
        let d = crate::imaging::distortion::DistortionModel::typical(512, 512, 2.0);
        let mut pts = Vec::new();
        let mut truth = Vec::new();
        for j in -10..=10 {
            for i in -10..=10 {
                let ideal = Point2::new(260.0 + 17.0 * i as f64, 250.0 - 17.0 * j as f64);
                if (ideal - Point2::new(256.0, 256.0)).norm() < 230.0 {
                    pts.push(d.distort_px(&ideal, 512, 512));
                    truth.push([i, j]);
                }
            }
        }
        let origin = truth.iter().position(|t| *t == [0, 0]).unwrap();
        let idx = walk_lattice(
            &pts,
            origin,
            Vector2::new(17.0, 0.0),
            Vector2::new(0.0, -17.0),
            0.3,
        );
        for (k, t) in truth.iter().enumerate() {
            assert_eq!(idx[k], Some(*t));
        }
    }

    #[test]
    fn grid_frame_calibrates_to_the_ideal_pixel_frame() {
        let (frame, grid, model) = render_phantom(false, true, 1.0);
        let r =
            calibrate_distortion(&frame, "grid", grid.truth.pitch_mm, &Default::default()).unwrap();
        let cal = &r.calibration;
        assert!(r.started_at_markers);
        assert!((MIN_ORDER..=MAX_ORDER).contains(&cal.order));
        assert!(cal.beads_used as f64 > 0.95 * grid.truth.beads.len() as f64);
        // Indices agree with the truth (the markers fix origin and orientation).
        for gb in &r.beads {
            let t = grid
                .truth
                .beads
                .iter()
                .min_by(|a, b| {
                    let da = (Point2::from(a.distorted_pixel) - gb.bead.centre_px).norm();
                    let db = (Point2::from(b.distorted_pixel) - gb.bead.centre_px).norm();
                    da.total_cmp(&db)
                })
                .unwrap();
            if let Some(ix) = gb.index {
                assert_eq!(ix, [t.i, t.j]);
            }
        }
        // Truth residual after correction.
        let res: Vec<f64> = grid
            .truth
            .beads
            .iter()
            .map(|b| {
                (cal.correct(&Point2::from(b.distorted_pixel)) - Point2::from(b.ideal_pixel)).norm()
            })
            .collect();
        // The bound is set by the S-distortion's rotation ∝ ρ, a cone no polynomial follows at
        // the centre: its best fit turns the corrected frame by ~6·10⁻⁴ rad (0.15 px at the
        // rim of this 512² frame; noise-free fits of the exact positions leave the same).
        assert!(rms(&res) < 0.2, "truth residual {} px", rms(&res));
        // Dense: ideal points inside the calibrated disk.
        let mut dense = Vec::new();
        for j in (0..512).step_by(9) {
            for i in (0..512).step_by(9) {
                let ideal = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
                let dist = model.distort_px(&ideal, 512, 512);
                if cal.is_calibrated_at(&dist) {
                    dense.push((cal.correct(&dist) - ideal).norm());
                }
            }
        }
        assert!(dense.len() > 1500);
        assert!(rms(&dense) < 0.2, "dense residual {} px", rms(&dense));
        // The centre stays put; the Jacobian there differs from the unit matrix only by the
        // gauge's small turn and scale (a conformal matrix).
        let c = Point2::new(256.0, 256.0);
        assert!((cal.correct(&c) - c).norm() < 1e-9);
        let j = cal
            .corrected_from_distorted
            .jacobian(&cal.normalisation, &c);
        assert!((j - Matrix2::identity()).norm() < 3e-3, "{j}");
        assert!((j[(0, 0)] - j[(1, 1)]).abs() < 1e-9 && (j[(0, 1)] + j[(1, 0)]).abs() < 1e-9);
        assert!(cal.round_trip_max_px < 0.005, "{}", cal.round_trip_max_px);
        assert!(cal.rms_residual_px < 0.2 && cal.held_out_rms_px < 0.25);
    }

    #[test]
    fn calibration_file_round_trips_and_bad_files_name_themselves() {
        let (frame, grid, _) = render_phantom(false, false, 1.0);
        let cal = calibrate_distortion(&frame, "grid", grid.truth.pitch_mm, &Default::default())
            .unwrap()
            .calibration;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("distortion.toml");
        cal.save(&path).unwrap();
        let back = DistortionCalibration::load(&path).unwrap();
        assert_eq!(back, cal);
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "width_px = 3\n").unwrap();
        let e = DistortionCalibration::load(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.toml"), "{e}");
        let mut broken = cal.clone();
        broken.corrected_from_distorted.x.pop();
        std::fs::write(&bad, toml::to_string(&broken).unwrap()).unwrap();
        let e = DistortionCalibration::load(&bad).unwrap_err().to_string();
        assert!(e.contains("coefficients"), "{e}");
        let e = DistortionCalibration::load(&dir.path().join("missing.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.toml"), "{e}");
    }

    #[test]
    fn too_few_beads_is_an_error_naming_the_frame() {
        let (frame, _, _) = render_phantom(false, false, 1.0);
        // Keep only a small patch of the frame's beads: blank the rest to the open field.
        let mut cropped = frame.clone();
        let bright = *frame.pixels.iter().max().unwrap();
        for y in 0..512usize {
            for x in 0..512usize {
                let (dx, dy) = (x as f64 - 256.0, y as f64 - 256.0);
                if dx.hypot(dy) > 40.0 {
                    cropped.pixels[y * 512 + x] = bright;
                }
            }
        }
        let e = calibrate_distortion(&cropped, "patch.tif", 10.0, &Default::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("patch.tif") && e.contains("need at least 36"),
            "{e}"
        );
    }
}
