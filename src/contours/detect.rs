//! Automatic contour extraction (Sec. II-C, without the manual erasing).
//!
//! The paper filters the frame with a Laplacian of Gaussian, thresholds it, takes the zero
//! crossings and then erases spurious edges by hand. Here every step is automatic:
//!
//! 1. **Linearise.** The camera response is undone (`((DN − offset)/full)^(1/γ)`), so that the
//!    blurred metal edge is symmetric and its LoG zero crossing unbiased; the response is an
//!    input (γ = 0.5 for the synthetic chain, 1 for frames already linear).
//! 2. **LoG.** Separable Gaussian (σ settable) over the region of interest (the whole frame, or
//!    the box around the predicted silhouettes plus the band), then the 5-point Laplacian and
//!    central-difference gradients of the smoothed image.
//! 3. **Zero crossings** of the LoG between 4-neighbours whose smoothed gradient exceeds a
//!    threshold (by default a multiple of the robust noise level of the gradient), located on
//!    the crack by linear interpolation of the LoG: sub-pixel, along the axis that crosses the
//!    edge. The normal is the gradient direction (dark metal → bright), i.e. outward.
//! 4. **Metal test.** Implant metal is far darker than anything else in a fluoroscopic frame:
//!    a point is kept only if the smoothed image a few pixels to its dark side is below
//!    `metal_ratio` of the bright side, and the bright side is clearly above the metal level
//!    (edges between two metal thicknesses inside a silhouette fail that). Bone, soft tissue
//!    and table edges fail the ratio.
//! 5. **Field.** Dark regions connected to the image border (the intensifier's field stop, a
//!    shutter, black bands) are found by a flood fill on a coarse grid; points near them are
//!    dropped, as are points near the image border.
//! 6. **Chains.** Points within 1.5 px are linked; chains shorter than `min_chain_points`, and
//!    chains of only weak crossings (between `hysteresis_low` × threshold and the threshold),
//!    are dropped as noise. Points with another edge a few pixels further out along their
//!    normal are internal (one metal thickness against another) and dropped, as are points
//!    whose image brightens again by `internal_rise` within 15 px beyond their bright side (a
//!    thinner part of the metal whose own outer edge is too faint to be found).
//! 7. **Prediction band and assignment** (when warm-start poses are given): only points within
//!    `band_px` of a predicted silhouette boundary are kept, each is assigned to the component
//!    whose predicted boundary is nearer, and points within `overlap_margin_px` of both (where
//!    the two silhouettes touch or overlap) are dropped, as are points whose normal faces
//!    away from every predicted normal near them (`normal_tolerance_deg`: edges that cross
//!    the silhouette).
//! 8. **Edge corrections** (`rim_correction`, [`rim`]): the zero crossing of a step on a
//!    sloping background is moved by `σ²·∂ₙ ln T`, read from the image beyond each point; with
//!    predictions, assigned points are also moved back by the rim offset of the predicted
//!    metal profile and by the curvature shift `σ²κ/2` of the predicted silhouette.
//! 9. **Along the edge** (`along_edge_px`, [`refit_along_edge`]): each assigned point is moved
//!    onto the parabola its neighbours on the same edge fit, which averages the frame's noise
//!    over a longer stretch of the edge than the LoG's σ.
//!
//! What depends on the predictions only (their silhouettes, bands and rim offsets, about half
//! the work of a band detection) is a [`PreparedPrediction`], which can be made before the
//! frame arrives ([`detect_contours_prepared`]).

use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};

use crate::contours::{ContourPoint, rim};
use crate::imaging::{Fluoroscope, FrameRef};
use crate::model::{Component, TriMesh};
use crate::parallel::joined;
use crate::pose::Pose;
use crate::synthetic::silhouette::{ContourPrecision, Silhouette};

/// Settings of the contour detector.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorParams {
    /// σ of the Gaussian of the LoG (pixels).
    pub sigma_px: f64,
    /// Camera response exponent to undo (1 = the frame is linear in X-ray intensity).
    pub response_gamma: f64,
    /// Dark level of the frame (counts), subtracted before linearising.
    pub offset_dn: f64,
    /// Gradient threshold as a multiple of the robust noise level of the smoothed gradient.
    pub threshold_factor: f64,
    /// Weak crossings down to this fraction of the threshold are kept if their chain holds a
    /// crossing above it (hysteresis, as in Canny's detector).
    pub hysteresis_low: f64,
    /// Floor of the gradient threshold, as a fraction of the frame's linear range (keeps
    /// noise-free frames from accepting rounding-level crossings).
    pub threshold_floor: f64,
    /// A point is metal-bordered if the dark side is below this fraction of the bright side.
    pub metal_ratio: f64,
    /// How far to each side of a point the metal test looks (pixels).
    pub side_px: f64,
    /// The bright side must exceed the region's metal level by this fraction of the way to
    /// its median level (0 = off, the default: the level depends on how much open field the
    /// searched region holds, and internal edges are caught by the shadow test instead).
    pub bright_fraction: f64,
    /// A point whose image, within [`INTERNAL_RISE_SAMPLES_PX`] beyond its bright side, gets
    /// brighter than this multiple of the bright side is internal: the bright side is still
    /// metal, a thinner part of it (a tray's plate seen obliquely, 8 px wide on the synthetic
    /// rise), whose own outer edge is too faint to be found and shadow the point. Silhouette
    /// points stay below 1.8 (tissue beyond a silhouette brightens by < 1.4 in 99 % of them);
    /// those internal edges reach 1.9–2.6, and so does the platform's edge inside a resected
    /// tray's rim (whose edge-on walls pass half the tissue level: 1.9). 1.7 lies between:
    /// it drops the few silhouette points above it (boundary found at dose on the phantom
    /// with bone above the tray, unguided, 92.2 → 91.6 % against 2.0) and catches the rim's platform edge, which a
    /// prediction a few pixels off let into the tibial fit. 1.6–1.8 track alike
    /// (`docs/investigations.md`). 0 turns the test off.
    pub internal_rise: f64,
    /// Shortest chain kept (points).
    pub min_chain_points: usize,
    /// How far out along its normal a point looks for another edge that would make it an
    /// internal one (pixels).
    pub shadow_px: f64,
    /// Points closer than this to the image border or to border-connected dark regions are
    /// dropped (pixels).
    pub border_margin_px: f64,
    /// Half-width of the band around predicted silhouette boundaries (pixels).
    pub band_px: f64,
    /// Points nearer than this to both predicted boundaries are dropped (pixels).
    pub overlap_margin_px: f64,
    /// With predictions, a point is kept only if its normal lies within this angle (deg) of
    /// the normal of a predicted boundary point near it (within `NORMAL_SLACK_PX` of the
    /// nearest). An edge that crosses the band, such as a bone or cement edge meeting a
    /// stem's tip, passes the metal test where it touches the metal but runs across the
    /// silhouette; a tracked prediction is off by a few degrees. 180 turns the test off.
    pub normal_tolerance_deg: f64,
    /// Correct the points for where the LoG puts an edge that is not a straight step on a
    /// flat background ([`crate::contours::rim`]): every point for the slope of the background
    /// beyond it, and, with predictions, assigned points for the rim profile and the curvature
    /// of the predicted silhouette.
    pub rim_correction: bool,
    /// With the rim correction and predictions, locate each assigned point by a least-squares
    /// fit of the predicted edge profile to the frame across it
    /// ([`rim::fit_edge_offset_px`]), rather than by the corrected LoG zero crossing. Off by
    /// default: it locates each point better (`fluorotrack experiment contour-check
    /// --profile-fit`), but the tracked tibial depth on the synthetic rise is worse with it
    /// (README, contour detection).
    pub profile_fit: bool,
    /// Attenuation of the femoral component's material for the rim correction (mm⁻¹; CoCr
    /// by default). 0 turns the correction off for it.
    pub femoral_mu_per_mm: f64,
    /// Attenuation of the tibial component's material (mm⁻¹; Ti-6Al-4V by default).
    pub tibial_mu_per_mm: f64,
    /// Gaussian σ of the imaging system's blur (focal-spot penumbra ⊕ intensifier/camera),
    /// pixels, for the rim correction.
    pub system_blur_px: f64,
    /// With predictions, a crossing within this distance (pixels) of a predicted boundary
    /// point whose normal agrees with its own within [`GUIDED_NORMAL_DEG`] is taken as that
    /// boundary by the model's word: it passes the metal test at
    /// [`guided_metal_ratio`](Self::guided_metal_ratio) instead of `metal_ratio`, and another
    /// edge further out does not make it internal by the shadow test (the model puts no metal
    /// there), unless the same prediction guides that edge too (it is then the boundary; the
    /// `internal_rise` test still applies). Where an
    /// outline borders tissue with little contrast, or a bone or tissue edge a few pixels
    /// beyond shadows it (on the real JTML tray: where the outline meets the plate's top, the
    /// keel's lower step), the image's tests alone drop true boundary. A guided
    /// point still shadows the points inside it (the edge where a thick part meets the thin
    /// one is internal). 2 px by default; 0 turns the guidance off (the contour stage does
    /// on a frame where a start was searched for). Off suits only a tibia
    /// whose bone reaches above the tray's plate (the synthetic world with `resected_tibia =
    /// false`): guidance there brings back the tray's top-edge points that the bone pulls
    /// outwards (the shadow test drops them), and the tracked tibial depth is worse with it
    /// (README, contour detection).
    pub guided_px: f64,
    /// The metal test's ratio for guided crossings (see [`guided_px`](Self::guided_px));
    /// below `metal_ratio` it is `metal_ratio`.
    pub guided_metal_ratio: f64,
    /// With predictions, each assigned point is finally moved onto the parabola that its
    /// component's points beside it on the same edge fit, within this distance along the
    /// edge (pixels; 0 = off, else 1 to 20; [`refit_along_edge`]), with or without the rim
    /// correction. A LoG zero crossing averages the frame's noise only over its Gaussian's σ
    /// along the edge; the edge itself is smooth over longer stretches. 6 px by default: on
    /// the synthetic rise the tibial points' RMS falls from 0.155 / 0.321 px to 0.146 /
    /// 0.249 (noise-free / dose 1000) and the femoral from 0.120 / 0.187 to 0.116 / 0.156.
    /// The tracker gains less: over ten realisations the femoral depth RMSE 0.210 → 0.194 mm,
    /// the tibial 0.568 → 0.577 mm. At 8 px the dose figures fall further, but the femoral
    /// noise-free one rises again and the tracked lateral shift grows more
    /// (`docs/investigations.md`, contour detection).
    pub along_edge_px: f64,
}

impl Default for DetectorParams {
    fn default() -> Self {
        Self {
            sigma_px: 1.5,
            response_gamma: 1.0,
            offset_dn: 0.0,
            threshold_factor: 4.0,
            threshold_floor: 2e-3,
            hysteresis_low: 0.5,
            metal_ratio: 0.45,
            side_px: 3.0,
            bright_fraction: 0.0,
            internal_rise: 1.7,
            min_chain_points: 12,
            shadow_px: 10.0,
            border_margin_px: 6.0,
            band_px: 10.0,
            overlap_margin_px: 3.0,
            normal_tolerance_deg: 60.0,
            rim_correction: true,
            profile_fit: false,
            femoral_mu_per_mm: crate::synthetic::xray::mu_per_mm::COBALT_CHROMIUM,
            tibial_mu_per_mm: crate::synthetic::xray::mu_per_mm::TITANIUM,
            system_blur_px: 0.75,
            guided_px: 2.0,
            guided_metal_ratio: 0.95,
            along_edge_px: 6.0,
        }
    }
}

/// A contour extraction that cannot run.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ContourError {
    /// A setting is out of range.
    #[error("contour setting {name} = {value} is not valid: {why}")]
    Setting {
        /// Setting name.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must satisfy.
        why: &'static str,
    },
    /// The frame does not match the calibration.
    #[error(
        "the frame is {frame_w}×{frame_h} pixels but the calibration describes {scope_w}×{scope_h}"
    )]
    SizeMismatch {
        /// Frame size.
        frame_w: u32,
        /// Frame size.
        frame_h: u32,
        /// Calibration size.
        scope_w: u32,
        /// Calibration size.
        scope_h: u32,
    },
    /// The frame's pixel buffer does not hold width × height samples.
    #[error("the frame holds {got} samples, not {width}×{height}")]
    BadBuffer {
        /// Samples present.
        got: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A predicted silhouette could not be rendered or lies outside the image.
    #[error("the predicted {component} silhouette is unusable: {why}")]
    Prediction {
        /// Component name.
        component: &'static str,
        /// Why.
        why: String,
    },
}

/// A warm-start prediction: a component's model at its expected pose.
#[derive(Debug, Clone, Copy)]
pub struct Prediction<'a> {
    /// Which component.
    pub component: Component,
    /// Its mesh.
    pub mesh: &'a TriMesh,
    /// The predicted pose.
    pub camera_from_model: Pose,
}

/// Counts of what each stage kept, for diagnosis.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct DetectionStats {
    /// Zero crossings above the gradient threshold.
    pub crossings: usize,
    /// Dropped by the metal test.
    pub not_metal: usize,
    /// Dropped near the image border or border-connected dark regions.
    pub near_border: usize,
    /// Dropped in short chains.
    pub short_chains: usize,
    /// Dropped as internal edges (another edge, or thinner metal, further out along the normal).
    pub internal: usize,
    /// Dropped outside the prediction band.
    pub outside_band: usize,
    /// Dropped where the two predicted boundaries are both near.
    pub overlap: usize,
    /// Dropped because no predicted boundary point near them faces their way.
    pub facing: usize,
    /// Dropped because the edge model predicts no visible edge near the silhouette there
    /// (rim correction).
    pub faint_rim: usize,
    /// Kept only by the model's word ([`DetectorParams::guided_px`]): past the metal test
    /// at the guided ratio, or not made internal by an edge beyond (counted after the chain
    /// and internal-edge steps; the band and assignment may still drop them).
    pub guided: usize,
    /// Kept.
    pub accepted: usize,
}

impl std::ops::AddAssign for DetectionStats {
    fn add_assign(&mut self, other: Self) {
        self.crossings += other.crossings;
        self.not_metal += other.not_metal;
        self.near_border += other.near_border;
        self.short_chains += other.short_chains;
        self.internal += other.internal;
        self.outside_band += other.outside_band;
        self.overlap += other.overlap;
        self.facing += other.facing;
        self.faint_rim += other.faint_rim;
        self.guided += other.guided;
        self.accepted += other.accepted;
    }
}

/// The detected contour points: per component when predictions were given, else unassigned.
#[derive(Debug, Clone, Default)]
pub struct ContourSet {
    /// Points assigned to the femoral component.
    pub femoral: Vec<ContourPoint>,
    /// Points assigned to the tibial component.
    pub tibial: Vec<ContourPoint>,
    /// Accepted points not assigned (no predictions given).
    pub unassigned: Vec<ContourPoint>,
    /// What each stage kept.
    pub stats: DetectionStats,
    /// The gradient threshold used (linear units per pixel).
    pub threshold: f64,
    /// Why the set is empty, if it is.
    pub empty_reason: Option<String>,
}

impl ContourSet {
    /// The points of one component.
    pub fn of(&self, component: Component) -> &[ContourPoint] {
        match component {
            Component::Femoral => &self.femoral,
            Component::Tibial => &self.tibial,
        }
    }
}

impl DetectorParams {
    /// Checks the settings, naming the first bad one.
    pub fn validate(&self) -> Result<(), ContourError> {
        let check = |name: &'static str, value: f64, ok: bool, why: &'static str| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(ContourError::Setting { name, value, why })
            }
        };
        check(
            "sigma_px",
            self.sigma_px,
            (0.5..=8.0).contains(&self.sigma_px),
            "must be 0.5 to 8 px",
        )?;
        for (name, value) in [
            ("femoral_mu_per_mm", self.femoral_mu_per_mm),
            ("tibial_mu_per_mm", self.tibial_mu_per_mm),
        ] {
            check(
                name,
                value,
                (0.0..=100.0).contains(&value),
                "must be 0 to 100 per mm",
            )?;
        }
        check(
            "system_blur_px",
            self.system_blur_px,
            (0.0..=10.0).contains(&self.system_blur_px),
            "must be 0 to 10 px",
        )?;
        check(
            "response_gamma",
            self.response_gamma,
            (0.2..=2.0).contains(&self.response_gamma),
            "must be 0.2 to 2",
        )?;
        check(
            "offset_dn",
            self.offset_dn,
            self.offset_dn >= 0.0,
            "must be at least 0",
        )?;
        check(
            "threshold_factor",
            self.threshold_factor,
            self.threshold_factor > 0.0,
            "must be positive",
        )?;
        check(
            "hysteresis_low",
            self.hysteresis_low,
            self.hysteresis_low > 0.0 && self.hysteresis_low <= 1.0,
            "must lie in (0, 1]",
        )?;
        check(
            "threshold_floor",
            self.threshold_floor,
            (0.0..1.0).contains(&self.threshold_floor),
            "must be 0 to 1",
        )?;
        check(
            "metal_ratio",
            self.metal_ratio,
            self.metal_ratio > 0.0 && self.metal_ratio < 1.0,
            "must lie in (0, 1)",
        )?;
        check(
            "bright_fraction",
            self.bright_fraction,
            (0.0..1.0).contains(&self.bright_fraction),
            "must be 0 to 1",
        )?;
        check(
            "side_px",
            self.side_px,
            (1.0..=20.0).contains(&self.side_px),
            "must be 1 to 20 px",
        )?;
        check(
            "border_margin_px",
            self.border_margin_px,
            (0.0..=100.0).contains(&self.border_margin_px),
            "must be 0 to 100 px",
        )?;
        check(
            "internal_rise",
            self.internal_rise,
            self.internal_rise == 0.0 || self.internal_rise >= 1.0,
            "must be 0 (off) or at least 1",
        )?;
        check(
            "normal_tolerance_deg",
            self.normal_tolerance_deg,
            self.normal_tolerance_deg > 0.0 && self.normal_tolerance_deg <= 180.0,
            "must be above 0 and at most 180 degrees",
        )?;
        check(
            "shadow_px",
            self.shadow_px,
            (0.0..=100.0).contains(&self.shadow_px),
            "must be 0 to 100 px",
        )?;
        check(
            "band_px",
            self.band_px,
            (1.0..=200.0).contains(&self.band_px),
            "must be 1 to 200 px",
        )?;
        check(
            "overlap_margin_px",
            self.overlap_margin_px,
            (0.0..=50.0).contains(&self.overlap_margin_px),
            "must be 0 to 50 px",
        )?;
        check(
            "guided_px",
            self.guided_px,
            (0.0..=self.band_px).contains(&self.guided_px),
            "must be 0 (off) to band_px",
        )?;
        check(
            "guided_metal_ratio",
            self.guided_metal_ratio,
            self.guided_metal_ratio > 0.0 && self.guided_metal_ratio < 1.0,
            "must lie in (0, 1)",
        )?;
        check(
            "along_edge_px",
            self.along_edge_px,
            self.along_edge_px == 0.0
                || (MIN_ALONG_EDGE_PX..=MAX_ALONG_EDGE_PX).contains(&self.along_edge_px),
            "must be 0 (off) or 1 to 20 px",
        )
    }
}

/// A float image over a rectangle of the frame.
struct Roi {
    x0: usize,
    y0: usize,
    w: usize,
    h: usize,
    data: Vec<f32>,
}

impl Roi {
    /// Bilinear sample at frame pixel position `p` (centres at `k + ½`), clamped.
    fn sample(&self, p: &Point2<f64>) -> f32 {
        let x = (p.x - 0.5 - self.x0 as f64).clamp(0.0, (self.w - 1) as f64);
        let y = (p.y - 0.5 - self.y0 as f64).clamp(0.0, (self.h - 1) as f64);
        let (i, j) = ((x as usize).min(self.w - 2), (y as usize).min(self.h - 2));
        let (fx, fy) = ((x - i as f64) as f32, (y - j as f64) as f32);
        let r = j * self.w + i;
        let top = self.data[r] + fx * (self.data[r + 1] - self.data[r]);
        let bottom =
            self.data[r + self.w] + fx * (self.data[r + self.w + 1] - self.data[r + self.w]);
        top + fy * (bottom - top)
    }

    /// The metal test's two samples at `pixel` with outward normal `n`: the darkest within
    /// `side_px` on the dark side (a strip thinner than `side_px`, a flange tip or a rim seen
    /// edge-on, is still metal) and the one `side_px` out on the bright side.
    fn sides(&self, pixel: &Point2<f64>, n: &Vector2<f64>, side_px: f64) -> (f64, f64) {
        let dark = (1..=side_px.ceil() as usize)
            .map(|k| self.sample(&(pixel - (k as f64).min(side_px) * n)) as f64)
            .fold(f64::INFINITY, f64::min);
        let bright = self.sample(&(pixel + side_px * n)) as f64;
        (dark, bright)
    }
}

/// Detects contour points in a distortion-corrected frame.
///
/// With `predictions` empty the whole frame is searched and accepted points are returned
/// unassigned; with predictions (one per component) only the band around the predicted
/// silhouettes is searched and points are assigned. An empty result is not an error: it comes
/// with [`ContourSet::empty_reason`].
pub fn detect_contours<'f>(
    frame: impl Into<FrameRef<'f>>,
    scope: &Fluoroscope,
    params: &DetectorParams,
    predictions: &[Prediction],
) -> Result<ContourSet, ContourError> {
    detect_contours_preparing(frame, scope, params, &[], predictions)
}

/// [`detect_contours_prepared`] with `prepared` and, prepared on the frame, `predictions`:
/// their outlines first (they fix the region), then the frame's filtering beside the rest of
/// their preparation (bands and rim offsets, ~60 % of it), three jobs on the cores rather
/// than preparing first and filtering after. The same contours as preparing them with
/// [`PreparedPrediction::new`] and detecting with all of them.
pub fn detect_contours_preparing<'f>(
    frame: impl Into<FrameRef<'f>>,
    scope: &Fluoroscope,
    params: &DetectorParams,
    prepared: &[&PreparedPrediction],
    predictions: &[Prediction],
) -> Result<ContourSet, ContourError> {
    let frame: FrameRef<'f> = frame.into();
    check_frame(&frame, scope, params)?;
    if predictions.is_empty() {
        return detect_banded(frame, scope, params, prepared, Cores::DETECTOR);
    }
    check_prepared(prepared, params)?;
    let outlines = on_own_threads(predictions, |p| Outline::render(p, scope, params))
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?;
    let boxes: Vec<(Component, [f64; 4])> = prepared
        .iter()
        .map(|p| (p.component, p.bbox_px))
        .chain(
            predictions
                .iter()
                .zip(&outlines)
                .map(|(p, o)| (p.component, o.bbox_px)),
        )
        .collect();
    let roi_box = region_of(&frame, params, &boxes)?;
    let jobs: Vec<(&Prediction, &Outline)> = predictions.iter().zip(&outlines).collect();
    let (pass, made) = std::thread::scope(|s| {
        let pass = s.spawn(|| {
            FramePass::filter(&frame, params, roi_box, true, Cores::DETECTOR.filter_min_px)
        });
        let made = on_own_threads(&jobs, |(p, o)| o.prepare(p, scope, params));
        (joined(pass), made)
    });
    let all: Vec<&PreparedPrediction> = prepared.iter().copied().chain(&made).collect();
    detect_in(
        pass,
        &frame,
        scope,
        params,
        &all,
        Cores::DETECTOR.scan_min_px,
    )
}

/// Refuses preparations made with other settings than the detection's.
fn check_prepared(
    prepared: &[&PreparedPrediction],
    params: &DetectorParams,
) -> Result<(), ContourError> {
    match prepared.iter().find(|p| p.params != *params) {
        Some(p) => Err(ContourError::Prediction {
            component: p.component.name(),
            why: "it was prepared with other detector settings".into(),
        }),
        None => Ok(()),
    }
}

/// [`PreparedPrediction::new`] of every prediction, in order, each on its own core (~4–6 ms
/// each on the rise).
pub fn prepare_predictions(
    predictions: &[Prediction],
    scope: &Fluoroscope,
    params: &DetectorParams,
) -> Vec<Result<PreparedPrediction, ContourError>> {
    on_own_threads(predictions, |p| PreparedPrediction::new(p, scope, params))
}

/// [`prepare_predictions`] as background work, on `BACKGROUND_THREADS` threads at a lower
/// scheduling priority (`nice` +`BACKGROUND_NICE`), so that a stage with a frame to finish
/// takes the core first. The contour stage prepares the next frame's starts the moment the
/// poses of the last one arrive, which is when the recorder has them to record: at equal
/// priority the preparation's threads held the recorder off both cores for up to 20 ms in one
/// frame of ten (60-s soak). A thread per start (up to eight) still held it off for 10–20 ms
/// in one frame of twenty: each fresh thread, once picked, ran out its 4-ms tick (`perf sched
/// timehist`), so two threads take the starts in turn. The idle scheduling class would yield
/// at once, but a busy machine starves it: with two CPU hogs beside a 60-s soak it dropped
/// 184 of 431 frames where `nice` +10 dropped 2.
pub fn prepare_predictions_in_background(
    predictions: &[Prediction],
    scope: &Fluoroscope,
    params: &DetectorParams,
) -> Vec<Result<PreparedPrediction, ContourError>> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let work = || {
        lower_this_threads_priority();
        let mut done = Vec::new();
        loop {
            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let Some(p) = predictions.get(i) else {
                return done;
            };
            done.push((i, PreparedPrediction::new(p, scope, params)));
        }
    };
    let threads = BACKGROUND_THREADS.min(predictions.len());
    let mut made: Vec<(usize, Result<PreparedPrediction, ContourError>)> =
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads).map(|_| s.spawn(work)).collect();
            handles.into_iter().flat_map(joined).collect()
        });
    made.sort_by_key(|(i, _)| *i);
    made.into_iter().map(|(_, r)| r).collect()
}

/// Threads the background preparation uses: one per core of the machine it was tuned on.
const BACKGROUND_THREADS: usize = 2;

/// How much lower (nice) background threads run.
const BACKGROUND_NICE: libc::c_int = 10;

/// Lowers the calling thread's priority by `BACKGROUND_NICE` (on Linux `setpriority` with a
/// thread id applies to that thread alone). A thread cannot raise it again without
/// privileges, so only threads that end with their work call this. Failing, it leaves the
/// priority as it was: the work is the same, only less polite.
fn lower_this_threads_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority take no pointers; the thread id is the caller's own.
    unsafe {
        let tid = libc::gettid();
        let now = libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t);
        libc::setpriority(
            libc::PRIO_PROCESS,
            tid as libc::id_t,
            now.saturating_add(BACKGROUND_NICE).min(19),
        );
    }
}

/// [`detect_contours`] around predictions prepared beforehand ([`PreparedPrediction::new`],
/// with the same `params`): the frame's own work only. The contour stage prepares the next
/// frame's most likely start while it waits for that frame.
pub fn detect_contours_prepared<'f>(
    frame: impl Into<FrameRef<'f>>,
    scope: &Fluoroscope,
    params: &DetectorParams,
    prepared: &[&PreparedPrediction],
) -> Result<ContourSet, ContourError> {
    detect_banded(frame.into(), scope, params, prepared, Cores::DETECTOR)
}

/// [`detect_contours_prepared`], on two cores where `cores` says.
fn detect_banded(
    frame: FrameRef<'_>,
    scope: &Fluoroscope,
    params: &DetectorParams,
    prepared: &[&PreparedPrediction],
    cores: Cores,
) -> Result<ContourSet, ContourError> {
    check_frame(&frame, scope, params)?;
    check_prepared(prepared, params)?;
    let boxes: Vec<(Component, [f64; 4])> =
        prepared.iter().map(|p| (p.component, p.bbox_px)).collect();
    let roi_box = region_of(&frame, params, &boxes)?;
    let pass = FramePass::filter(
        &frame,
        params,
        roi_box,
        !prepared.is_empty(),
        cores.filter_min_px,
    );
    detect_in(pass, &frame, scope, params, prepared, cores.scan_min_px)
}

/// The region a detection filters (`[x0, x1, y0, y1]`): the whole frame without
/// predictions, else the predicted silhouettes' boxes (`boxes`) padded by the band and the
/// filter's reach.
fn region_of(
    frame: &FrameRef<'_>,
    params: &DetectorParams,
    boxes: &[(Component, [f64; 4])],
) -> Result<[usize; 4], ContourError> {
    let (w, h) = (frame.width as usize, frame.height as usize);
    let Some(&(first, _)) = boxes.first() else {
        return Ok([0, w, 0, h]);
    };
    let b = boxes.iter().fold(
        [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ],
        |b, (_, p)| {
            [
                b[0].min(p[0]),
                b[1].max(p[1]),
                b[2].min(p[2]),
                b[3].max(p[3]),
            ]
        },
    );
    let pad = params.band_px + filter_radius_px(params) as f64 + 2.0;
    let roi_box = [
        ((b[0] - pad).floor().max(0.0) as usize).min(w),
        ((b[1] + pad).ceil().max(0.0) as usize).min(w),
        ((b[2] - pad).floor().max(0.0) as usize).min(h),
        ((b[3] + pad).ceil().max(0.0) as usize).min(h),
    ];
    if roi_box[1] < roi_box[0] + 8 || roi_box[3] < roi_box[2] + 8 {
        return Err(ContourError::Prediction {
            component: first.name(),
            why: "the predicted silhouettes fall outside the image".into(),
        });
    }
    Ok(roi_box)
}

/// The reach of the detector's Gaussian and LoG (pixels): what the region is padded by, and
/// the border margin at least.
fn filter_radius_px(params: &DetectorParams) -> usize {
    (3.0 * params.sigma_px).ceil() as usize + 2
}

/// The frame's own filtering over a detection's region (steps 1–2 and the levels the tests
/// compare with): it needs no prediction but the region, so a detection that prepares its
/// predictions on the frame does it beside them ([`detect_contours`]).
struct FramePass {
    /// `[x0, x1, y0, y1]`.
    roi_box: [usize; 4],
    linear: Roi,
    smooth: Roi,
    lap: Vec<f32>,
    gradient2: Vec<f32>,
    threshold: f64,
    bright_min: f64,
    outside: OutsideField,
    screen: MetalScreen,
}

impl FramePass {
    /// Filters `roi_box` of `frame`; `with_predictions` decides the metal screen's ratio (the
    /// guided crossings' where [`DetectorParams::guided_px`] is on).
    fn filter(
        frame: &FrameRef<'_>,
        params: &DetectorParams,
        roi_box: [usize; 4],
        with_predictions: bool,
        parallel_min_px: usize,
    ) -> Self {
        let (w, h) = (frame.width as usize, frame.height as usize);
        // 1. Linearise and 2. smooth over the region of interest.
        let full = frame.max_value() as f64;
        let inv_gamma = 1.0 / params.response_gamma;
        let lut: Vec<f32> = (0..=frame.max_value() as u32)
            .map(|v| {
                let x = ((v as f64 - params.offset_dn).max(0.0) / full).min(1.0);
                x.powf(inv_gamma) as f32
            })
            .collect();
        let [x0, x1, y0, y1] = roi_box;
        let roi_w = x1 - x0;
        let roi_h = y1 - y0;
        let mut linear = Roi {
            x0,
            y0,
            w: roi_w,
            h: roi_h,
            data: Vec::with_capacity(roi_w * roi_h),
        };
        for j in y0..y1 {
            linear.data.extend(
                frame.pixels[j * w + x0..j * w + x1]
                    .iter()
                    .map(|&v| lut.get(v as usize).copied().unwrap_or(1.0)),
            );
        }
        let smooth = gaussian(&linear, params.sigma_px, parallel_min_px);

        // LoG of the smoothed image; gradients only where needed.
        let mut lap = vec![0.0f32; roi_w * roi_h];
        for j in 1..roi_h.saturating_sub(1) {
            let (up, row, down) = (
                &smooth.data[(j - 1) * roi_w..j * roi_w],
                &smooth.data[j * roi_w..(j + 1) * roi_w],
                &smooth.data[(j + 1) * roi_w..(j + 2) * roi_w],
            );
            let out = &mut lap[j * roi_w..(j + 1) * roi_w];
            for i in 1..roi_w - 1 {
                out[i] = row[i - 1] + row[i + 1] + up[i] + down[i] - 4.0 * row[i];
            }
        }
        // Squared gradient magnitude of the smoothed image (central differences; 0 on the ROI's
        // border): read twice per candidate crossing, and a whole pass over the region vectorises.
        let mut gradient2 = vec![0.0f32; roi_w * roi_h];
        for j in 1..roi_h.saturating_sub(1) {
            let (up, row, down) = (
                &smooth.data[(j - 1) * roi_w + 1..j * roi_w - 1],
                &smooth.data[j * roi_w..(j + 1) * roi_w],
                &smooth.data[(j + 1) * roi_w + 1..(j + 2) * roi_w - 1],
            );
            let out = &mut gradient2[j * roi_w + 1..(j + 1) * roi_w - 1];
            for ((((o, &u), &d), &l), &r) in out
                .iter_mut()
                .zip(up)
                .zip(down)
                .zip(&row[..roi_w - 2])
                .zip(&row[2..])
            {
                let gx = 0.5 * (r - l);
                let gy = 0.5 * (d - u);
                *o = gx * gx + gy * gy;
            }
        }
        let grad_at = |i: usize, j: usize| -> f32 { gradient2[j * roi_w + i].sqrt() };
        // Robust noise level of the gradient: its median over a sparse sample of the region
        // (mostly background).
        let mut sample: Vec<f32> = Vec::new();
        for j in (1..roi_h.saturating_sub(1)).step_by(5) {
            for i in (1 + j % 3..roi_w - 1).step_by(5) {
                let g = grad_at(i, j);
                if g > 0.0 {
                    sample.push(g);
                }
            }
        }
        let median = if sample.is_empty() {
            0.0
        } else {
            let mid = sample.len() / 2;
            *sample.select_nth_unstable_by(mid, f32::total_cmp).1
        };
        let threshold = (params.threshold_factor * median as f64).max(params.threshold_floor);
        // Brightness levels of the region: metal (a low percentile) and typical (the median).
        // The bright side of a silhouette edge is tissue, so it must clear the metal level by a
        // good part of the way to the typical level: edges *inside* the metal (one thickness
        // against another) fail this even though their contrast ratio is high.
        let mut levels: Vec<f32> = smooth.data.iter().step_by(23).copied().collect();
        let bright_min = if levels.is_empty() {
            0.0
        } else {
            let n = levels.len();
            let low = *levels.select_nth_unstable_by(n / 100, f32::total_cmp).1 as f64;
            let mid = *levels.select_nth_unstable_by(n / 2, f32::total_cmp).1 as f64;
            low + params.bright_fraction * (mid - low)
        };

        // 5. Border-connected dark regions (field stop, shutters) on a coarse grid.
        let outside = OutsideField::find(&smooth, w, h);
        // With predictions the guided crossings pass the metal test at their own ratio.
        let screen_ratio = if params.guided_px > 0.0 && with_predictions {
            params.guided_metal_ratio.max(params.metal_ratio)
        } else {
            params.metal_ratio
        };
        let screen = MetalScreen::new(&smooth, params.side_px, screen_ratio);
        Self {
            roi_box,
            linear,
            smooth,
            lap,
            gradient2,
            threshold,
            bright_min,
            outside,
            screen,
        }
    }
}

/// Steps 3–9 of a detection on its filtered frame: crossings, tests, chains, the bands of
/// `prepared`, the assignment, the corrections and the refit along the edge.
fn detect_in(
    pass: FramePass,
    frame: &FrameRef<'_>,
    scope: &Fluoroscope,
    params: &DetectorParams,
    prepared: &[&PreparedPrediction],
    scan_min_px: usize,
) -> Result<ContourSet, ContourError> {
    let (w, h) = (frame.width as usize, frame.height as usize);
    let FramePass {
        roi_box: [x0, x1, y0, y1],
        linear,
        smooth,
        lap,
        gradient2,
        threshold,
        bright_min,
        outside,
        screen,
    } = pass;
    let (roi_w, roi_h) = (x1 - x0, y1 - y0);
    let band = params.band_px;
    let normal_cos = params.normal_tolerance_deg.to_radians().cos();
    let radius = filter_radius_px(params);
    let guide: &[&PreparedPrediction] = if params.guided_px > 0.0 {
        prepared
    } else {
        &[]
    };
    // 7 (first part). With predictions, only crossings near a predicted boundary can be kept:
    // a mask of the band spares the metal and border tests (a dozen interpolated samples per
    // crossing) the rest of the region, where most crossings are background noise.
    let in_band = (!prepared.is_empty()).then(|| {
        let mut mask = vec![false; roi_w * roi_h];
        for p in prepared {
            p.mark_band(&mut mask, [x0, y0, roi_w, roi_h]);
        }
        mask
    });

    // 3. Zero crossings, 4. metal test, 5. border: a large region in two bands of rows on
    // two cores, their points joined in row order (the same points as one pass).
    let scan = Crossings {
        roi_w,
        frame_w: w,
        frame_h: h,
        lap: &lap,
        gradient2: &gradient2,
        smooth: &smooth,
        linear: &linear,
        in_band: in_band.as_deref(),
        screen: &screen,
        outside: &outside,
        params,
        threshold,
        bright_min,
        margin: params.border_margin_px.max(radius as f64),
        background: params.rim_correction.then(|| {
            rim::BackgroundSlope::new(rim::crossing_sigma_px(
                params.sigma_px,
                params.system_blur_px,
            ))
        }),
        scope,
        weakest2: (params.hysteresis_low * threshold * (1.0 - 1e-5)).powi(2) as f32,
        guide,
    };
    let mut stats = DetectionStats::default();
    let mut points: Vec<ContourPoint> = Vec::new();
    // Per point: passed the metal test only as a guided crossing.
    let mut relaxed: Vec<bool> = Vec::new();
    for (found, found_relaxed, counts) in on_own_threads(
        &scan_bands(
            1..roi_h.saturating_sub(2),
            roi_w,
            scan_min_px,
            in_band.as_deref(),
        ),
        |rows| scan.rows(rows.clone()),
    ) {
        points.extend(found);
        relaxed.extend(found_relaxed);
        stats += counts;
    }

    // 6. Chains.
    let kept = chains(&points, params.min_chain_points, threshold);
    stats.short_chains = points.len() - kept.iter().filter(|&&k| k).count();
    let (points, relaxed): (Vec<ContourPoint>, Vec<bool>) = points
        .into_iter()
        .zip(relaxed)
        .zip(kept)
        .filter_map(|(p, k)| k.then_some(p))
        .unzip();

    // Internal edges (one metal thickness against another, e.g. a tray's rim inside its
    // plate) have another edge of the same polarity a few pixels further out along their
    // normal; a silhouette edge has none. A guided point is the predicted boundary: what
    // lies beyond it is not metal, by the model, unless the same prediction guides the edge
    // beyond too (another component's boundary beyond it says nothing of this one's). A
    // prediction a pixel or two off can lie between a silhouette edge and the internal edge
    // just inside it (a tray's rim seen edge-on lets about half the open level through, and
    // its outer edge lies 3–4 px beyond the platform's), and guide both: the outer one is
    // then the boundary. Exempting both put the internal edge into the fit (the tracker on the
    // resected-tibia phantom with `guided_px` 2: tibial depth RMSE 0.83 → 0.71 mm over ten
    // realisations).
    // The per-point tests below take a point and read the others: two halves on two cores
    // for a region large enough to be scanned on both, their results in point order.
    let parallel = roi_w * roi_h >= scan_min_px;
    let shadows = shadowed(&points, params.shadow_px, parallel);
    let mut kept_points = Vec::with_capacity(points.len());
    for (k, (shadow, relaxed)) in shadows.iter().zip(relaxed).enumerate() {
        let p = points[k];
        let exempt = shadow.is_some_and(|o| {
            let own = point_guided_by(guide, &p, params);
            own.is_some() && point_guided_by(guide, &points[o], params) != own
        });
        if shadow.is_some() && !exempt {
            stats.internal += 1;
            continue;
        }
        stats.guided += usize::from(relaxed || exempt);
        kept_points.push(p);
    }
    let points = kept_points;

    // 7. Band and assignment.
    let mut set = ContourSet {
        threshold,
        ..ContourSet::default()
    };
    if prepared.is_empty() {
        set.unassigned = points;
    } else {
        let verdicts = map_in_halves(&points, parallel, |p| {
            let mut dists: Vec<(&PreparedPrediction, f64)> = prepared
                .iter()
                .map(|c| (*c, c.boundary.nearest(&p.pixel)))
                .collect();
            dists.sort_by(|a, b| a.1.total_cmp(&b.1));
            let (best, d_best) = dists[0];
            if d_best > band {
                return Verdict::OutsideBand;
            }
            if let Some(&(_, d_second)) = dists.get(1)
                && d_second - d_best < params.overlap_margin_px
            {
                return Verdict::Overlap;
            }
            if params.normal_tolerance_deg < 180.0
                && !best.faces_like(p, d_best + NORMAL_SLACK_PX, normal_cos)
            {
                return Verdict::Facing;
            }
            Verdict::Of(best.component)
        });
        for (p, verdict) in points.into_iter().zip(verdicts) {
            match verdict {
                Verdict::OutsideBand => stats.outside_band += 1,
                Verdict::Overlap => stats.overlap += 1,
                Verdict::Facing => stats.facing += 1,
                Verdict::Of(Component::Femoral) => set.femoral.push(p),
                Verdict::Of(Component::Tibial) => set.tibial.push(p),
            }
        }
        // 8. Edge corrections, then 9. the refit along the edge, per component. With the
        // profile fit (~100 samples and ~7 fits of 21 per point) or the refit (~25
        // neighbours a point, ~0.5 ms for a femoral outline) the two components run on two
        // threads; the corrections alone take ~0.1 ms, less than starting a thread.
        let rim_of = |component| {
            prepared
                .iter()
                .find(|p| p.component == component)
                .and_then(|p| p.rim.as_ref())
        };
        let mut jobs: Vec<(Option<&RimTable>, &mut Vec<ContourPoint>)> = [
            (rim_of(Component::Femoral), &mut set.femoral),
            (rim_of(Component::Tibial), &mut set.tibial),
        ]
        .into_iter()
        .filter(|(_, points)| !points.is_empty())
        .collect();
        let finish = |(rim, points): &mut (Option<&RimTable>, &mut Vec<ContourPoint>)| {
            let dropped = rim.map_or(0, |rim| rim.correct(points, &linear, scope));
            refit_along_edge(points, params.along_edge_px, scope);
            dropped
        };
        stats.faint_rim += if params.profile_fit || params.along_edge_px > 0.0 {
            on_own_threads_mut(&mut jobs, finish)
                .into_iter()
                .sum::<usize>()
        } else {
            jobs.iter_mut().map(finish).sum::<usize>()
        };
    }
    stats.accepted = set.femoral.len() + set.tibial.len() + set.unassigned.len();
    set.stats = stats;
    if stats.accepted == 0 {
        set.empty_reason = Some(if stats.crossings == 0 {
            format!(
                "no edge above the gradient threshold {threshold:.4} (a blank or uniform frame?)"
            )
        } else if stats.not_metal + stats.near_border == stats.crossings {
            "edges were found, but none borders a dark metal region (no implant in view?)".into()
        } else if stats.outside_band > 0 {
            "no edge near the predicted silhouettes (the prediction may be far off)".into()
        } else {
            "only short, isolated edge fragments were found".into()
        });
    }
    Ok(set)
}

/// Smallest [`DetectorParams::along_edge_px`] other than 0 (pixels): a refit needs two
/// neighbours more than half a pixel to either side, and the neighbour grid's cells are half
/// the width (a tiny width would ask for billions of them).
const MIN_ALONG_EDGE_PX: f64 = 1.0;
/// Largest [`DetectorParams::along_edge_px`] (pixels): widths up to 8 px were measured; one
/// parabola over 40 px of an implant's outline would cut its corners.
const MAX_ALONG_EDGE_PX: f64 = 20.0;
/// A neighbour is on the same edge as a point if their normals agree within ~26°: a corner's
/// other side, or the far side of a thin part, is not.
const ALONG_EDGE_MIN_COS: f64 = 0.9;
/// …and it lies within this distance of the point's tangent (pixels), which leaves out a
/// second edge of the same polarity alongside (a thin part's inner edge) and stray points:
/// 6 px along an outline of radius 15 px, the edge itself lies 1.2 px off the tangent, and
/// tighter turns are corners, whose other side the normals leave out.
const ALONG_EDGE_MAX_OFF_PX: f64 = 1.5;
/// A point is refitted only with at least this many neighbours more than half a pixel to
/// either side along the edge: at a chain's end the parabola would be extrapolated.
const ALONG_EDGE_MIN_SIDE: usize = 2;
/// A refit that would move a point further than this (pixels) is not made: its neighbours do
/// not describe one smooth edge through it.
const ALONG_EDGE_MAX_MOVE_PX: f64 = 1.0;

/// Moves each point onto the parabola `h = a + b·u + c·u²` that the points within `half_px`
/// of it along the same edge fit by least squares (`u` along the tangent, `h` along the
/// normal, both from the point; the normal is the mean of the neighbours' normals, and the
/// point moves along it). The parabola keeps the outline's curvature, which a mean of the
/// neighbours would flatten. The LoG's zero crossings carry the frame's noise, correlated
/// only over its Gaussian's σ along the edge (at dose 1000 their errors' correlation falls
/// from 0.31 at 1.5–3 px to 0.03 at 3–5 px): that is what the fit averages. An error shared
/// by a stretch of edge (a bias the corrections leave, such as the tray's underside against
/// the cut bone) stays. A point without enough neighbours on both sides (a chain's end, a
/// corner) keeps its place; every point keeps its own normal and strength. Every fit reads
/// the points as they were.
pub fn refit_along_edge(points: &mut [ContourPoint], half_px: f64, scope: &Fluoroscope) {
    if points.is_empty() || half_px <= 0.0 {
        return;
    }
    let bins = PointBins::new(points.iter().map(|p| p.pixel).collect(), 0.5 * half_px);
    let original = points.to_vec();
    // Each neighbour's offset from the point.
    let mut near: Vec<Vector2<f64>> = Vec::new();
    for (p, o) in points.iter_mut().zip(&original) {
        near.clear();
        let mut normal_sum = Vector2::zeros();
        bins.for_each_within_px(&o.pixel, half_px, |k| {
            let q = &original[k];
            let d = q.pixel - o.pixel;
            if d.norm_squared() <= half_px * half_px
                && q.normal_px.dot(&o.normal_px) >= ALONG_EDGE_MIN_COS
            {
                normal_sum += q.normal_px;
                near.push(d);
            }
        });
        let Some(n) = normal_sum.try_normalize(1e-9) else {
            continue;
        };
        let t = Vector2::new(-n.y, n.x);
        // The normal equations' sums: Σuᵏ (k = 0…4) and Σuᵏh (k = 0…2).
        let (mut su, mut suh) = ([0.0f64; 5], [0.0f64; 3]);
        let (mut before, mut after) = (0, 0);
        for d in &near {
            let (u, h) = (d.dot(&t), d.dot(&n));
            if h.abs() > ALONG_EDGE_MAX_OFF_PX {
                continue;
            }
            before += usize::from(u < -0.5);
            after += usize::from(u > 0.5);
            let u2 = u * u;
            su[0] += 1.0;
            su[1] += u;
            su[2] += u2;
            su[3] += u2 * u;
            su[4] += u2 * u2;
            suh[0] += h;
            suh[1] += u * h;
            suh[2] += u2 * h;
        }
        if before < ALONG_EDGE_MIN_SIDE || after < ALONG_EDGE_MIN_SIDE {
            continue;
        }
        // Cramer's rule for the parabola's value at the point, `a`.
        let det3 = |c0: [f64; 3], c1: [f64; 3], c2: [f64; 3]| {
            c0[0] * (c1[1] * c2[2] - c1[2] * c2[1]) - c1[0] * (c0[1] * c2[2] - c0[2] * c2[1])
                + c2[0] * (c0[1] * c1[2] - c0[2] * c1[1])
        };
        let (c1, c2) = ([su[1], su[2], su[3]], [su[2], su[3], su[4]]);
        // The point itself and two neighbours on either side keep the determinant ≥ 1/16; a
        // non-finite `a` (from non-finite input) is no move.
        let a = det3(suh, c1, c2) / det3([su[0], su[1], su[2]], c1, c2);
        if a.is_finite() && a.abs() <= ALONG_EDGE_MAX_MOVE_PX {
            *p = ContourPoint::from_pixel(scope, o.pixel + a * n, o.normal_px, o.strength);
        }
    }
}

/// Step 7's verdict on one point: which component it is assigned to, or why none.
enum Verdict {
    OutsideBand,
    Overlap,
    Facing,
    Of(Component),
}

/// `f` of every item, in order; in two halves on two cores when `parallel`.
fn map_in_halves<T: Sync, R: Send>(
    items: &[T],
    parallel: bool,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let mid = if parallel { items.len() / 2 } else { 0 };
    let halves: Vec<&[T]> = [&items[..mid], &items[mid..]]
        .into_iter()
        .filter(|h| !h.is_empty())
        .collect();
    on_own_threads(&halves, |half| half.iter().map(&f).collect::<Vec<R>>())
        .into_iter()
        .flatten()
        .collect()
}

/// What the crossing scan (steps 3–5) reads: the region's images and the frame's settings.
struct Crossings<'a> {
    roi_w: usize,
    frame_w: usize,
    frame_h: usize,
    lap: &'a [f32],
    /// Squared gradient magnitude of `smooth`.
    gradient2: &'a [f32],
    smooth: &'a Roi,
    linear: &'a Roi,
    in_band: Option<&'a [bool]>,
    screen: &'a MetalScreen,
    outside: &'a OutsideField,
    params: &'a DetectorParams,
    threshold: f64,
    bright_min: f64,
    margin: f64,
    background: Option<rim::BackgroundSlope>,
    scope: &'a Fluoroscope,
    /// Below this squared gradient at both pixels a pair cannot clear the hysteresis
    /// threshold: its crossing's gradient is interpolated between theirs (the margin covers
    /// f32 rounding).
    weakest2: f32,
    /// The predictions that guide crossings ([`DetectorParams::guided_px`]; empty: none).
    guide: &'a [&'a PreparedPrediction],
}

impl Crossings<'_> {
    /// The points of ROI rows `rows`, in order (pixel by pixel, the horizontal pair first).
    /// Also returns, per point, whether it passed the metal test only as a guided crossing.
    fn rows(&self, rows: std::ops::Range<usize>) -> (Vec<ContourPoint>, Vec<bool>, DetectionStats) {
        let w = self.roi_w;
        let mut found = Found::default();
        let mut stats = DetectionStats::default();
        let end = w.saturating_sub(2);
        let mark = |j: usize, out: &mut [u8]| {
            for (o, &g2) in out.iter_mut().zip(&self.gradient2[j * w..(j + 1) * w]) {
                *o = u8::from(g2 >= self.weakest2);
            }
        };
        let (mut strong, mut strong_below) = (vec![0u8; w], vec![0u8; w]);
        let mut candidates = vec![0u8; w];
        if let Some(first) = rows.clone().next() {
            mark(first, &mut strong_below);
        }
        for j in rows {
            std::mem::swap(&mut strong, &mut strong_below);
            mark(j + 1, &mut strong_below);
            // Bit 0: the pair with the right neighbour may clear the threshold; bit 1: the
            // pair with the one below. Most of a frame is neither (one branch-free pass), and
            // eight such pixels at a time are passed over.
            for i in 1..end {
                candidates[i] = (strong[i] | strong[i + 1]) | ((strong[i] | strong_below[i]) << 1);
            }
            for (c, chunk) in candidates[..end].chunks(8).enumerate() {
                if chunk.iter().all(|&b| b == 0) {
                    continue;
                }
                for (k, &b) in chunk.iter().enumerate() {
                    let i = c * 8 + k;
                    if i == 0 {
                        continue;
                    }
                    if b & 1 != 0 {
                        self.crossing(i, j, 1, 0, &mut found, &mut stats);
                    }
                    if b & 2 != 0 {
                        self.crossing(i, j, 0, 1, &mut found, &mut stats);
                    }
                }
            }
        }
        (found.points, found.relaxed, stats)
    }

    /// The zero crossing between ROI pixel (`i`, `j`) and (`i + di`, `j + dj`), if any, through
    /// the hysteresis, band, metal, internal and border tests, and its background correction.
    fn crossing(
        &self,
        i: usize,
        j: usize,
        di: usize,
        dj: usize,
        found: &mut Found,
        stats: &mut DetectionStats,
    ) {
        let roi_w = self.roi_w;
        let (p, q) = (j * roi_w + i, (j + dj) * roi_w + i + di);
        let (g2p, g2q, lp, lq) = (
            self.gradient2[p],
            self.gradient2[q],
            self.lap[p],
            self.lap[q],
        );
        if !((lp > 0.0 && lq <= 0.0) || (lp < 0.0 && lq >= 0.0)) {
            return;
        }
        let t = lp / (lp - lq);
        let (gp, gq) = (g2p.sqrt(), g2q.sqrt());
        let g = gp + t * (gq - gp);
        // Hysteresis: weak crossings are kept here and survive only in a chain that
        // also holds a strong one.
        if (g as f64) < self.params.hysteresis_low * self.threshold {
            return;
        }
        stats.crossings += 1;
        if self.in_band.is_some_and(|m| !m[p]) {
            stats.outside_band += 1;
            return;
        }
        if !self.screen.may_border_metal(i, j) {
            stats.not_metal += 1;
            return;
        }
        let pixel = Point2::new(
            (self.smooth.x0 + i) as f64 + 0.5 + t as f64 * di as f64,
            (self.smooth.y0 + j) as f64 + 0.5 + t as f64 * dj as f64,
        );
        // Outward normal: towards brighter.
        let e = 0.5;
        let gx = self.smooth.sample(&Point2::new(pixel.x + e, pixel.y))
            - self.smooth.sample(&Point2::new(pixel.x - e, pixel.y));
        let gy = self.smooth.sample(&Point2::new(pixel.x, pixel.y + e))
            - self.smooth.sample(&Point2::new(pixel.x, pixel.y - e));
        let n = Vector2::new(gx as f64, gy as f64);
        let norm = n.norm();
        if norm <= 0.0 {
            return;
        }
        let n = n / norm;
        let (dark, bright) = self.smooth.sides(&pixel, &n, self.params.side_px);
        let metal = dark < self.params.metal_ratio * bright;
        let guided = !metal
            && !self.guide.is_empty()
            && dark < self.params.guided_metal_ratio.max(self.params.metal_ratio) * bright
            && is_guided_at(self.guide, &pixel, &n, self.params);
        if !((metal || guided) && bright > self.bright_min) {
            stats.not_metal += 1;
            return;
        }
        // A thinner metal step beyond (see `internal_rise`): internal.
        if self.params.internal_rise > 0.0 {
            let beyond = INTERNAL_RISE_SAMPLES_PX
                .iter()
                .map(|&k| self.smooth.sample(&(pixel + k * n)) as f64)
                .fold(f64::NEG_INFINITY, f64::max);
            if beyond > self.params.internal_rise * bright {
                stats.internal += 1;
                return;
            }
        }
        let near_image_border = pixel.x < self.margin
            || pixel.y < self.margin
            || pixel.x > self.frame_w as f64 - self.margin
            || pixel.y > self.frame_h as f64 - self.margin;
        if near_image_border
            || self
                .outside
                .near(self.linear, &pixel, self.params.border_margin_px)
        {
            stats.near_border += 1;
            return;
        }
        // The background's slope shifts the crossing (see `rim`): undone here, from
        // the image, so that points found without predictions are corrected too.
        let pixel = match &self.background {
            Some(b) => {
                let near = self.smooth.sample(&(pixel + b.near_px * n)) as f64;
                let far = self.smooth.sample(&(pixel + b.far_px() * n)) as f64;
                pixel - b.offset_px(near, far) * n
            }
            None => pixel,
        };
        found
            .points
            .push(ContourPoint::from_pixel(self.scope, pixel, n, g as f64));
        found.relaxed.push(guided);
    }
}

/// The crossings a scan keeps, in order, and for each whether it passed the metal test only
/// as a guided crossing.
#[derive(Default)]
struct Found {
    points: Vec<ContourPoint>,
    relaxed: Vec<bool>,
}

/// Largest angle (degrees) between a guided crossing's normal and the predicted boundary's
/// there ([`DetectorParams::guided_px`]): tighter than the assignment's
/// `normal_tolerance_deg`, since the model's word replaces a test of the image.
pub const GUIDED_NORMAL_DEG: f64 = 30.0;

/// The first prediction of `guide` on whose predicted boundary a crossing at `pixel` with
/// unit normal `n` lies ([`DetectorParams::guided_px`]).
fn guided_by(
    guide: &[&PreparedPrediction],
    pixel: &Point2<f64>,
    n: &Vector2<f64>,
    params: &DetectorParams,
) -> Option<usize> {
    let min_cos = GUIDED_NORMAL_DEG.to_radians().cos();
    guide
        .iter()
        .position(|p| p.faces(pixel, n, params.guided_px, min_cos))
}

/// Whether a crossing lies on a predicted boundary of `guide` ([`guided_by`]).
fn is_guided_at(
    guide: &[&PreparedPrediction],
    pixel: &Point2<f64>,
    n: &Vector2<f64>,
    params: &DetectorParams,
) -> bool {
    guided_by(guide, pixel, n, params).is_some()
}

/// [`guided_by`] for a point.
fn point_guided_by(
    guide: &[&PreparedPrediction],
    p: &ContourPoint,
    params: &DetectorParams,
) -> Option<usize> {
    if guide.is_empty() {
        return None;
    }
    guided_by(guide, &p.pixel, &p.normal_px, params)
}

/// Row bands of a region of `width` pixels: two halves (one per core) when it holds at
/// least `min_px` pixels, else one.
fn row_bands(
    rows: std::ops::Range<usize>,
    width: usize,
    min_px: usize,
) -> Vec<std::ops::Range<usize>> {
    if rows.len() * width < min_px {
        return vec![rows];
    }
    let mid = rows.start + rows.len() / 2;
    vec![rows.start..mid, mid..rows.end]
}

/// [`row_bands`] for the crossing scan: with a band mask (`in_band`, row-major, `width`
/// wide), split where half of its cells lie above, since only band cells cost more than a
/// glance (the femoral silhouette fills more of the region than the tibial one below it).
fn scan_bands(
    rows: std::ops::Range<usize>,
    width: usize,
    min_px: usize,
    in_band: Option<&[bool]>,
) -> Vec<std::ops::Range<usize>> {
    let bands = row_bands(rows.clone(), width, min_px);
    let Some(mask) = in_band.filter(|_| bands.len() == 2 && rows.len() >= 2) else {
        return bands;
    };
    let per_row: Vec<usize> = rows
        .clone()
        .map(|j| {
            mask[j * width..(j + 1) * width]
                .iter()
                .filter(|&&b| b)
                .count()
        })
        .collect();
    let half = per_row.iter().sum::<usize>() / 2;
    let mut above = 0;
    let Some(k) = per_row.iter().position(|&n| {
        above += n;
        above > half
    }) else {
        return bands;
    };
    let mid = (rows.start + k).clamp(rows.start + 1, rows.end - 1);
    vec![rows.start..mid, mid..rows.end]
}

/// [`row_bands`] of an image buffer of `width` × `height`: each band's first row and its
/// pixels.
fn row_bands_mut(
    data: &mut [f32],
    width: usize,
    height: usize,
    min_px: usize,
) -> Vec<(usize, &mut [f32])> {
    let bands = row_bands(0..height, width, min_px);
    let mut out = Vec::with_capacity(bands.len());
    let mut rest = data;
    for rows in bands {
        let (band, tail) = rest.split_at_mut(rows.len() * width);
        out.push((rows.start, band));
        rest = tail;
    }
    out
}

/// Regions of fewer pixels are filtered on one thread: a scoped thread costs ~50 µs, and the
/// box around two predicted silhouettes (~0.16 Mpx on the rise) took longer in two halves
/// (its Gaussian 1.0 ms in halves against 0.7 on one thread). A full frame (1 Mpx) takes
/// ~0.6 of its one-core time on two (16–22 ms against 26–37 ms, pinned to one core, on the
/// 2-core development machine).
const PARALLEL_MIN_PX: usize = 250_000;

/// Regions of fewer pixels are scanned, and their points tested, on one thread. The box
/// around two predicted silhouettes is scanned on two: its crossing scan went from 3.0–3.1
/// to 2.0–2.2 ms, the internal-edge test from 1.0–1.1 to 0.8–0.9 ms (15 frames of the rise
/// at dose 1000, four interleaved rounds).
const SCAN_PARALLEL_MIN_PX: usize = 50_000;

/// Where a detection uses two cores: regions of at least so many pixels.
#[derive(Debug, Clone, Copy)]
struct Cores {
    /// Linearising and smoothing ([`FramePass::filter`]).
    filter_min_px: usize,
    /// The crossing scan and the per-point tests ([`detect_in`]).
    scan_min_px: usize,
}

impl Cores {
    /// The detector's own choice.
    const DETECTOR: Self = Self {
        filter_min_px: PARALLEL_MIN_PX,
        scan_min_px: SCAN_PARALLEL_MIN_PX,
    };
}

/// The settings, and the frame against the calibration.
fn check_frame(
    frame: &FrameRef<'_>,
    scope: &Fluoroscope,
    params: &DetectorParams,
) -> Result<(), ContourError> {
    params.validate()?;
    let (w, h) = (frame.width as usize, frame.height as usize);
    if frame.pixels.len() != w * h {
        return Err(ContourError::BadBuffer {
            got: frame.pixels.len(),
            width: frame.width,
            height: frame.height,
        });
    }
    if (frame.width, frame.height) != (scope.width_px, scope.height_px) || w < 16 || h < 16 {
        return Err(ContourError::SizeMismatch {
            frame_w: frame.width,
            frame_h: frame.height,
            scope_w: scope.width_px,
            scope_h: scope.height_px,
        });
    }
    Ok(())
}

/// `f` of every item, the first on this thread and each other on its own scoped thread, in
/// order: the detector's per-component work (two components, two cores) and its halves of a
/// large region.
fn on_own_threads<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let mut refs: Vec<&T> = items.iter().collect();
    on_own_threads_mut(&mut refs, |item| f(item))
}

/// `f` of every item, the first on this thread and each other on its own scoped thread, over
/// mutable items ([`on_own_threads`] lends it shared ones).
fn on_own_threads_mut<T: Send, R: Send>(items: &mut [T], f: impl Fn(&mut T) -> R + Sync) -> Vec<R> {
    match items {
        [] => Vec::new(),
        [only] => vec![f(only)],
        [first, rest @ ..] => std::thread::scope(|s| {
            let f = &f;
            let others: Vec<_> = rest
                .iter_mut()
                .map(|item| s.spawn(move || f(item)))
                .collect();
            let mut out = vec![f(first)];
            out.extend(others.into_iter().map(joined));
            out
        }),
    }
}

/// What a band-limited detection needs of one prediction, before the frame: the predicted
/// silhouette's boundary (for the band and the assignment) and the rim-correction offsets
/// along it. It depends on the pose and the settings only, so the contour stage can prepare
/// the next frame's likely start while it waits for that frame, taking about half of the
/// detection's work off the frame's latency.
pub struct PreparedPrediction {
    component: Component,
    camera_from_model: Pose,
    params: DetectorParams,
    /// Predicted boundary pixels, binned for nearest queries.
    boundary: PointBins,
    /// Their unit outward normals.
    boundary_normals: Vec<Vector2<f64>>,
    /// Their bounding box `[x_min, x_max, y_min, y_max]` (pixels).
    bbox_px: [f64; 4],
    /// The band: which cells of `band_region` `[x0, y0, w, h]` lie near the boundary.
    band_region: [usize; 4],
    band: Vec<bool>,
    /// `None` without rim correction (off, or the model does not project).
    rim: Option<RimTable>,
}

/// The first part of a [`PreparedPrediction`]: the predicted silhouette's sub-pixel boundary
/// and its box, which fix the detection's region ([`region_of`]).
struct Outline {
    boundary: Vec<ContourPoint>,
    /// `[x_min, x_max, y_min, y_max]` (pixels).
    bbox_px: [f64; 4],
}

impl Outline {
    fn render(
        prediction: &Prediction,
        scope: &Fluoroscope,
        params: &DetectorParams,
    ) -> Result<Self, ContourError> {
        params.validate()?;
        let boundary = Silhouette::render(prediction.mesh, &prediction.camera_from_model, scope)
            .map(|sil| sil.contour_points(scope, ContourPrecision::Subpixel))
            .map_err(|e| ContourError::Prediction {
                component: prediction.component.name(),
                why: e.to_string(),
            })?;
        let bbox_px = box_of(&boundary);
        Ok(Self { boundary, bbox_px })
    }

    /// The rest of the preparation of `prediction`, whose outline this is: its band, rim
    /// offsets and binned boundary.
    fn prepare(
        &self,
        prediction: &Prediction,
        scope: &Fluoroscope,
        params: &DetectorParams,
    ) -> PreparedPrediction {
        let Self { boundary, bbox_px } = self;
        let bbox_px = *bbox_px;
        let (band_region, band) = band_mask(boundary, bbox_px, scope, params.band_px);
        let rim = params
            .rim_correction
            .then(|| RimTable::new(prediction, boundary, params, scope))
            .flatten();
        PreparedPrediction {
            component: prediction.component,
            camera_from_model: prediction.camera_from_model,
            params: *params,
            boundary: PointBins::new(
                boundary.iter().map(|c| c.pixel).collect(),
                params.band_px.max(4.0),
            ),
            boundary_normals: boundary
                .iter()
                .map(|c| {
                    c.normal_px
                        .try_normalize(1e-12)
                        .unwrap_or_else(Vector2::zeros)
                })
                .collect(),
            bbox_px,
            band_region,
            band,
            rim,
        }
    }
}

impl PreparedPrediction {
    /// Renders the predicted silhouette and prepares its band and rim offsets for detections
    /// with `params` on frames of `scope`.
    pub fn new(
        prediction: &Prediction,
        scope: &Fluoroscope,
        params: &DetectorParams,
    ) -> Result<Self, ContourError> {
        Ok(Outline::render(prediction, scope, params)?.prepare(prediction, scope, params))
    }

    /// The component.
    pub fn component(&self) -> Component {
        self.component
    }

    /// Whether this is the preparation of `pose` of `component` for `params`.
    pub fn is_for(&self, component: Component, pose: &Pose, params: &DetectorParams) -> bool {
        self.component == component && self.camera_from_model == *pose && self.params == *params
    }

    /// This preparation moved by a whole-pixel `shift_px` (columns, rows), as the preparation
    /// of `camera_from_model`: this pose moved parallel to the image plane by that shift
    /// ([`crate::registration::frame::shifted_in_plane`]). It stands in for preparing the
    /// moved pose on the frame's path (~6.5 ms a component, `fluorotrack experiment
    /// contour-check`): within the contour stage's ±32 px shifts the view direction turns by
    /// under 0.5°, and a silhouette point at depth Δz from the centroid moves by shift·Δz/z,
    /// under 0.7 px for a 20-px shift of a 70-mm implant a metre from the focus; the band is
    /// 10–15 px wide and the rim offsets change slowly along the outline. `None` where the band was cut by the frame's border
    /// or the moved one would be (its cells there are unknown): prepare the pose instead.
    pub fn translated(
        &self,
        camera_from_model: Pose,
        shift_px: [i32; 2],
        scope: &Fluoroscope,
    ) -> Option<Self> {
        let [dx, dy] = shift_px;
        let by = Vector2::new(f64::from(dx), f64::from(dy));
        let [x0, y0, w, h] = self.band_region;
        let (fw, fh) = (scope.width_px as i64, scope.height_px as i64);
        let whole = band_region_unclipped(self.bbox_px, self.params.band_px);
        let moved = [
            x0 as i64 + i64::from(dx),
            y0 as i64 + i64::from(dy),
            w as i64,
            h as i64,
        ];
        let [mx, my, mw, mh] = moved;
        // The stored band is the whole one only if the border did not cut it.
        let cut = whole != [x0 as i64, y0 as i64, w as i64, h as i64];
        if cut || mx < 0 || my < 0 || mx + mw > fw || my + mh > fh {
            return None;
        }
        let b = self.bbox_px;
        Some(Self {
            component: self.component,
            camera_from_model,
            params: self.params,
            boundary: self.boundary.translated(&by),
            boundary_normals: self.boundary_normals.clone(),
            bbox_px: [b[0] + by.x, b[1] + by.x, b[2] + by.y, b[3] + by.y],
            band_region: moved.map(|v| v as usize),
            band: self.band.clone(),
            rim: self.rim.as_ref().map(|rim| RimTable {
                cells: rim.cells.translated(&by),
                normals: rim.normals.clone(),
                offsets_px: rim.offsets_px.clone(),
                profiles: rim.profiles.clone(),
            }),
        })
    }

    /// Whether a predicted boundary point within `reach_px` of `p` has a normal within the
    /// angle whose cosine is `min_cos` of `p`'s.
    fn faces_like(&self, p: &ContourPoint, reach_px: f64, min_cos: f64) -> bool {
        self.faces(&p.pixel, &p.normal_px, reach_px, min_cos)
    }

    /// [`faces_like`](Self::faces_like) for a position and normal.
    fn faces(&self, pixel: &Point2<f64>, n: &Vector2<f64>, reach_px: f64, min_cos: f64) -> bool {
        let mut found = false;
        self.boundary.for_each_near(pixel, |k| {
            if !found
                && (self.boundary.points[k] - pixel).norm_squared() <= reach_px * reach_px
                && self.boundary_normals[k].dot(n) >= min_cos * n.norm()
            {
                found = true;
            }
        });
        found
    }

    /// Sets the cells of `mask` (over the region `[x0, y0, w, h]`) that lie in the band.
    fn mark_band(&self, mask: &mut [bool], region: [usize; 4]) {
        let [x0, y0, w, h] = region;
        let [bx0, by0, bw, bh] = self.band_region;
        for j in by0.max(y0)..(by0 + bh).min(y0 + h) {
            for i in bx0.max(x0)..(bx0 + bw).min(x0 + w) {
                if self.band[(j - by0) * bw + i - bx0] {
                    mask[(j - y0) * w + i - x0] = true;
                }
            }
        }
    }
}

/// Which cells near a predicted boundary lie within `band_px` of it, with a margin of two
/// pixels (a crossing's cell and its sub-pixel position differ by up to a pixel; the exact
/// distance is tested later): the cells within chamfer distance (steps 1 and √2) `band_px + 2`
/// of a boundary point's cell, over the boundary's box grown by the reach (the cells beyond
/// are all farther). Returns the region `[x0, y0, w, h]` and its cells. The union of two
/// components' bands is the band of both boundaries together.
///
/// The set is the chamfer transform's thresholded at the reach, dilated row span by row span
/// from each boundary cell instead: the transform's two sweeps over the whole box were an
/// eighth of a preparation, and a band is ~30 spans for each of ~1000 cells.
fn band_mask(
    boundary: &[ContourPoint],
    bbox_px: [f64; 4],
    scope: &Fluoroscope,
    band_px: f64,
) -> ([usize; 4], Vec<bool>) {
    let reach = (band_px + 2.0) as f32;
    let (fw, fh) = (scope.width_px as i64, scope.height_px as i64);
    let [x0, y0, w, h] = band_region_unclipped(bbox_px, band_px);
    let (x1, y1) = ((x0 + w).clamp(0, fw), (y0 + h).clamp(0, fh));
    let (x0, y0) = (x0.clamp(0, fw), y0.clamp(0, fh));
    let (x0, y0, x1, y1) = (x0 as usize, y0 as usize, x1 as usize, y1 as usize);
    let (w, h) = (x1.saturating_sub(x0), y1.saturating_sub(y0));
    let mut cells: Vec<(usize, usize)> = boundary
        .iter()
        .filter_map(|p| {
            let (i, j) = (p.pixel.x.floor() - x0 as f64, p.pixel.y.floor() - y0 as f64);
            (i >= 0.0 && j >= 0.0 && (i as usize) < w && (j as usize) < h)
                .then_some((j as usize, i as usize))
        })
        .collect();
    cells.sort_unstable();
    cells.dedup();
    let spans = chamfer_ball_half_widths(reach);
    let r = spans.len() as i64 - 1;
    // Per row, +1 where a span starts and −1 after it ends; a running sum over the row then
    // counts the spans covering each cell.
    let mut marks = vec![0i32; (w + 1) * h];
    for &(j, i) in &cells {
        for dy in -r..=r {
            let row = j as i64 + dy;
            let half = spans[dy.unsigned_abs() as usize];
            if row < 0 || row >= h as i64 || half < 0 {
                continue;
            }
            let lo = (i as i64 - half).max(0) as usize;
            let hi = ((i as i64 + half) as usize).min(w - 1);
            let at = row as usize * (w + 1);
            marks[at + lo] += 1;
            marks[at + hi + 1] -= 1;
        }
    }
    let mut band = vec![false; w * h];
    for (row_marks, row) in marks
        .chunks_exact(w + 1)
        .zip(band.chunks_exact_mut(w.max(1)))
    {
        let mut covering = 0;
        for (m, cell) in row_marks.iter().zip(row.iter_mut()) {
            covering += m;
            *cell = covering > 0;
        }
    }
    ([x0, y0, w, h], band)
}

/// For each row offset `dy` from 0 to the reach, the largest column offset `dx` whose cell
/// lies within chamfer distance `reach` of the centre (`−1` if none): `|dx| − |dy|` straight
/// steps and `|dy|` diagonal ones, or the other way round. Such a length `a + b√2` (whole `a`,
/// `b`) lies ≥ 0.005 px from any whole-pixel reach up to 200 px, far beyond the rounding of
/// the sweeps' f32 sums, so the ball is the transform's exactly; with a fractional band a
/// cell might differ where its length is within ~1e-4 px of the reach, inside the 2-px margin.
fn chamfer_ball_half_widths(reach: f32) -> Vec<i64> {
    let reach = f64::from(reach);
    let r = reach.max(0.0).floor() as i64;
    let length = |dx: i64, dy: i64| {
        let (long, short) = (dx.max(dy), dx.min(dy));
        (long - short) as f64 + short as f64 * std::f64::consts::SQRT_2
    };
    (0..=r)
        .map(|dy| {
            (0..=r)
                .rev()
                .find(|&dx| length(dx, dy) <= reach)
                .unwrap_or(-1)
        })
        .collect()
}

/// The box `[x_min, x_max, y_min, y_max]` (pixels) of `points` (infinite, inside out, for none).
fn box_of(points: &[ContourPoint]) -> [f64; 4] {
    points.iter().fold(
        [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ],
        |b, q| {
            [
                b[0].min(q.pixel.x),
                b[1].max(q.pixel.x),
                b[2].min(q.pixel.y),
                b[3].max(q.pixel.y),
            ]
        },
    )
}

/// The region `[x0, y0, w, h]` (pixels) a band of `band_px` around a boundary with this
/// bounding box covers before the frame's border cuts it: the box grown by the band's reach
/// and its margin.
fn band_region_unclipped(bbox_px: [f64; 4], band_px: f64) -> [i64; 4] {
    let grow = band_px + 4.0;
    let x0 = (bbox_px[0] - grow).floor() as i64;
    let x1 = (bbox_px[1] + grow).ceil() as i64;
    let y0 = (bbox_px[2] - grow).floor() as i64;
    let y1 = (bbox_px[3] + grow).ceil() as i64;
    [x0, y0, (x1 - x0).max(0), (y1 - y0).max(0)]
}

/// How much farther than the nearest predicted boundary point the normal test looks for one
/// that faces a point's way (pixels): round a corner of the silhouette the nearest point may
/// lie on the other side.
const NORMAL_SLACK_PX: f64 = 3.0;

/// Where the internal-edge test looks beyond a point's bright side (pixels along the normal):
/// past the metal test's `side_px`, across a thin part of the metal to the tissue beyond.
pub const INTERNAL_RISE_SAMPLES_PX: [f64; 4] = [6.0, 9.0, 12.0, 15.0];

/// Cell side (pixels) of the grid that thins the predicted boundary for the rim correction:
/// one boundary point per cell carries the offset for the detected points nearest to it (the
/// profile changes slowly along the boundary). The boundary list is in scan order, so
/// neighbours in the list can lie on opposite sides of the silhouette: the thinning must be
/// spatial.
const RIM_CELL_PX: f64 = 5.0;

/// The rim-correction offsets along one predicted boundary, thinned to one boundary point per
/// [`RIM_CELL_PX`] cell: each is the offset of the detected edge predicted there, along that
/// point's normal, namely the rim offset of the metal's profile (see [`rim`]; a zero
/// attenuation leaves it out) plus the curvature offset of the LoG zero crossing
/// ([`rim::curvature_offset_px`]); `None` where the profile shows no edge near the silhouette
/// (metal too thin there, e.g. a titanium stem tip: what was detected lies pixels inside and
/// would pull the model in).
struct RimTable {
    /// The thinned boundary points, binned.
    cells: PointBins,
    normals: Vec<Vector2<f64>>,
    offsets_px: Vec<Option<f64>>,
    /// With [`DetectorParams::profile_fit`]: the edge profile at each thinned point and the
    /// boundary's curvature there (1/px).
    profiles: Vec<Option<(rim::EdgeProfile, f64)>>,
}

/// The profile fit's samples across an edge reach this far to each side of the start
/// (pixels): far enough for the levels on both sides to be read through the noise. Measured on
/// the tibial tray before the fit had its blur levels, at the default dose / noise-free: ±4 px
/// 0.31 / 0.139 px RMS, ±5 px 0.29 / 0.147, ±6 px 0.275 / 0.153 (one point's profile then
/// stands for a longer stretch of a changing edge)…
const FIT_HALF_WIDTH_PX: f64 = 5.0;
/// …every this many pixels…
const FIT_STEP_PX: f64 = 0.5;
/// …on this many lines to each side of the point, one pixel apart along the edge: about the
/// stretch the LoG's Gaussian averages (with ±4 px, three lines each side gave 0.283 px at dose
/// but 0.151 px noise-free on the tray, where its outline turns within them).
const FIT_ALONG_LINES: i32 = 2;

impl RimTable {
    /// `None` if the model does not project (no correction, nothing dropped).
    fn new(
        prediction: &Prediction,
        boundary: &[ContourPoint],
        params: &DetectorParams,
        scope: &Fluoroscope,
    ) -> Option<Self> {
        let model = rim::EdgeModel {
            mu_per_mm: match prediction.component {
                Component::Femoral => params.femoral_mu_per_mm,
                Component::Tibial => params.tibial_mu_per_mm,
            },
            blur_px: params.system_blur_px,
            log_sigma_px: params.sigma_px,
        };
        let lengths = if model.mu_per_mm > 0.0 {
            Some(rim::PathLengths::new(
                prediction.mesh,
                &prediction.camera_from_model,
                scope,
            )?)
        } else {
            None
        };
        let tracer = rim::EdgeTracer::new(&model);
        let sigma_px = rim::crossing_sigma_px(model.log_sigma_px, model.blur_px);
        let reach_px = rim::curvature_reach_px(sigma_px);
        let boundary_bins = PointBins::new(boundary.iter().map(|b| b.pixel).collect(), reach_px);
        type Entry = (Option<f64>, Option<(rim::EdgeProfile, f64)>);
        let entry_at = |b: &ContourPoint| -> Entry {
            let (rim_px, profile) = match &lengths {
                Some(lengths) if params.profile_fit => {
                    match tracer.edge_offset_and_profile(lengths, &b.pixel, &b.normal_px) {
                        Some((offset, profile)) => (offset, Some(profile)),
                        None => return (None, None),
                    }
                }
                Some(lengths) => match tracer.edge_offset_px(lengths, &b.pixel, &b.normal_px) {
                    Some(offset) => (offset, None),
                    None => return (None, None),
                },
                None => (0.0, None),
            };
            let mut near = Vec::new();
            boundary_bins.for_each_near(&b.pixel, |k| {
                if (boundary[k].pixel - b.pixel).norm_squared() <= reach_px * reach_px {
                    near.push(&boundary[k]);
                }
            });
            let kappa = rim::curvature_per_px(&b.pixel, &b.normal_px, near);
            let curvature_px = kappa.map_or(0.0, |k| rim::curvature_offset_px(k, sigma_px));
            (
                Some(rim_px + curvature_px),
                profile.map(|p| (p, kappa.unwrap_or(0.0))),
            )
        };
        let mut seen = std::collections::HashSet::new();
        let thinned: Vec<&ContourPoint> = boundary
            .iter()
            .filter(|b| {
                seen.insert((
                    (b.pixel.x / RIM_CELL_PX).floor() as i64,
                    (b.pixel.y / RIM_CELL_PX).floor() as i64,
                ))
            })
            .collect();
        let (offsets_px, profiles) = thinned.iter().map(|b| entry_at(b)).unzip();
        Some(Self {
            cells: PointBins::new(thinned.iter().map(|b| b.pixel).collect(), 4.0 * RIM_CELL_PX),
            normals: thinned.iter().map(|b| b.normal_px).collect(),
            offsets_px,
            profiles,
        })
    }

    /// Moves each point by minus the offset at its nearest thinned boundary point, along that
    /// point's normal, and then, where that point has a profile, to where the profile fits
    /// `linear` (the linearised frame) best; drops the points where the profile shows no
    /// edge. Returns how many it dropped.
    fn correct(&self, points: &mut Vec<ContourPoint>, linear: &Roi, scope: &Fluoroscope) -> usize {
        let before = points.len();
        let samples = (2.0 * FIT_HALF_WIDTH_PX / FIT_STEP_PX).round() as usize + 1;
        let mut observed = vec![0.0; samples];
        points.retain_mut(|p| {
            let Some(k) = self.cells.nearest_index(&p.pixel) else {
                return true;
            };
            let Some(delta) = self.offsets_px[k] else {
                return false;
            };
            let n = self.normals[k];
            let mut pixel = p.pixel - delta * n;
            if let Some((profile, kappa)) = &self.profiles[k] {
                // Lines across the edge at `u` along it, each shifted by the boundary's sag
                // −κu²/2 there so that all sample the profile at the same offsets.
                let t = Vector2::new(-n.y, n.x);
                observed.iter_mut().for_each(|o| *o = 0.0);
                for u in -FIT_ALONG_LINES..=FIT_ALONG_LINES {
                    let u = u as f64;
                    let base = pixel + u * t - 0.5 * kappa * u * u * n;
                    for (i, o) in observed.iter_mut().enumerate() {
                        let s = -FIT_HALF_WIDTH_PX + i as f64 * FIT_STEP_PX;
                        *o += linear.sample(&(base + s * n)) as f64;
                    }
                }
                if let Some(d) =
                    rim::fit_edge_offset_px(profile, &observed, -FIT_HALF_WIDTH_PX, FIT_STEP_PX)
                {
                    pixel += d * n;
                }
            }
            *p = ContourPoint::from_pixel(scope, pixel, p.normal_px, p.strength);
            true
        });
        before - points.len()
    }
}

/// Separable Gaussian smoothing with clamped borders.
fn gaussian(src: &Roi, sigma: f64, parallel_min_px: usize) -> Roi {
    let radius = (3.0 * sigma).ceil() as usize;
    let mut k: Vec<f32> = (0..=2 * radius)
        .map(|i| {
            let x = i as f64 - radius as f64;
            (-0.5 * x * x / (sigma * sigma)).exp() as f32
        })
        .collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    let (w, h) = (src.w, src.h);
    // Each pass writes its rows in two bands on two cores when the region is large.
    let mut tmp = vec![0.0f32; w * h];
    // Rows: tap-major over the interior so the inner loop runs along the row (vectorises),
    // clamped sums only at the two ends.
    let interior = w.saturating_sub(2 * radius);
    on_own_threads_mut(
        &mut row_bands_mut(&mut tmp, w, h, parallel_min_px),
        |(j0, band)| {
            for (j, out) in (*j0..).zip(band.chunks_mut(w)) {
                let row = &src.data[j * w..(j + 1) * w];
                if interior > 0 {
                    for (t, &kv) in k.iter().enumerate() {
                        for (o, &v) in out[radius..radius + interior]
                            .iter_mut()
                            .zip(&row[t..t + interior])
                        {
                            *o += kv * v;
                        }
                    }
                }
                for i in (0..w).filter(|&i| interior == 0 || i < radius || i >= radius + interior) {
                    let mut acc = 0.0;
                    for (t, kv) in k.iter().enumerate() {
                        let x = (i + t).saturating_sub(radius).min(w - 1);
                        acc += kv * row[x];
                    }
                    out[i] = acc;
                }
            }
        },
    );
    let mut data = vec![0.0f32; w * h];
    on_own_threads_mut(
        &mut row_bands_mut(&mut data, w, h, parallel_min_px),
        |(j0, band)| {
            for (j, out) in (*j0..).zip(band.chunks_mut(w)) {
                for (t, kv) in k.iter().enumerate() {
                    let y = (j + t).saturating_sub(radius).min(h - 1);
                    let row = &tmp[y * w..(y + 1) * w];
                    for (o, v) in out.iter_mut().zip(row) {
                        *o += kv * v;
                    }
                }
            }
        },
    );
    Roi {
        x0: src.x0,
        y0: src.y0,
        w,
        h,
        data,
    }
}

/// Where the metal test (step 4) can pass at all, on coarse cells: its samples are bilinear
/// in the smoothed image, so they lie between the least and the greatest pixel near the
/// crossing, and where even those two are within `metal_ratio` of each other no sample pair
/// can be. Most crossings of a full frame are noise in tissue (~95 % fail the metal test at
/// the default dose), and this spares them the test's dozen samples: an exact screen, the
/// points kept are the same.
struct MetalScreen {
    cell_px: usize,
    cells_w: usize,
    /// Per cell, whether the 3 × 3 cells around it hold a pixel below `metal_ratio` × their
    /// brightest.
    open: Vec<bool>,
}

impl MetalScreen {
    fn new(img: &Roi, side_px: f64, metal_ratio: f64) -> Self {
        // A crossing's samples reach `side_px` from a point within a pixel of it, and each
        // reads the pixel beyond: all within `reach` of the crossing's pixel, hence within
        // the 3 × 3 cells around its cell when a cell is at least `reach` wide.
        let reach = side_px.ceil() as usize + 2;
        let c = reach.max(8);
        let (cw, ch) = (img.w.div_ceil(c), img.h.div_ceil(c));
        let mut lo = vec![f32::INFINITY; cw * ch];
        let mut hi = vec![f32::NEG_INFINITY; cw * ch];
        for j in 0..img.h {
            let row = &img.data[j * img.w..(j + 1) * img.w];
            let (lo, hi) = (
                &mut lo[(j / c) * cw..(j / c + 1) * cw],
                &mut hi[(j / c) * cw..(j / c + 1) * cw],
            );
            for ((chunk, l), u) in row.chunks(c).zip(lo.iter_mut()).zip(hi.iter_mut()) {
                for &v in chunk {
                    *l = l.min(v);
                    *u = u.max(v);
                }
            }
        }
        // Rounding of the bilinear weights can take a sample an ulp past its pixels; the
        // margin keeps the screen exact.
        let slack = 1.0 + 1e-5;
        let mut open = vec![false; cw * ch];
        for cy in 0..ch {
            for cx in 0..cw {
                let (mut l, mut u) = (f32::INFINITY, f32::NEG_INFINITY);
                for y in cy.saturating_sub(1)..(cy + 2).min(ch) {
                    for x in cx.saturating_sub(1)..(cx + 2).min(cw) {
                        l = l.min(lo[y * cw + x]);
                        u = u.max(hi[y * cw + x]);
                    }
                }
                open[cy * cw + cx] = (l as f64) < metal_ratio * u as f64 * slack * slack;
            }
        }
        Self {
            cell_px: c,
            cells_w: cw,
            open,
        }
    }

    /// Whether the metal test can pass at the crossing of ROI pixel (`i`, `j`).
    fn may_border_metal(&self, i: usize, j: usize) -> bool {
        self.open[(j / self.cell_px) * self.cells_w + i / self.cell_px]
    }
}

/// Coarse cells (of [`OUTSIDE_CELL_PX`]) that belong to dark regions connected to the border
/// of the region searched.
struct OutsideField {
    cells_w: usize,
    cells_h: usize,
    outside: Vec<bool>,
}

/// Cell size of the border flood fill (pixels).
const OUTSIDE_CELL_PX: usize = 4;

impl OutsideField {
    fn find(img: &Roi, image_w: usize, image_h: usize) -> Self {
        let c = OUTSIDE_CELL_PX;
        let (cw, ch) = (img.w.div_ceil(c), img.h.div_ceil(c));
        let mut mean = vec![0.0f32; cw * ch];
        for j in 0..img.h {
            let row = &img.data[j * img.w..(j + 1) * img.w];
            for (m, chunk) in mean[(j / c) * cw..(j / c + 1) * cw]
                .iter_mut()
                .zip(row.chunks(c))
            {
                for &v in chunk {
                    *m += v;
                }
            }
        }
        for (k, m) in mean.iter_mut().enumerate() {
            // Cells on the right and bottom edges may be partial.
            let (cx, cy) = (k % cw, k / cw);
            let n = (img.w - cx * c).min(c) * (img.h - cy * c).min(c);
            *m /= n.max(1) as f32;
        }
        let mut sorted: Vec<f32> = mean.clone();
        let mid = sorted.len() / 2;
        let median = if sorted.is_empty() {
            0.0
        } else {
            *sorted.select_nth_unstable_by(mid, f32::total_cmp).1
        };
        // "Dark" relative to the typical cell: far below the median brightness.
        let dark_level = 0.1 * median;
        let dark: Vec<bool> = mean.iter().map(|&m| m < dark_level).collect();
        let mut outside = vec![false; cw * ch];
        let mut stack: Vec<usize> = Vec::new();
        for cy in 0..ch {
            for cx in 0..cw {
                // Seeds only where the region touches the image border: a dark region that
                // merely reaches the edge of the searched box (the metal itself, when the
                // prediction is off) is not outside the field.
                let on_border = (cx == 0 && img.x0 == 0)
                    || (cy == 0 && img.y0 == 0)
                    || (cx == cw - 1 && img.x0 + img.w == image_w)
                    || (cy == ch - 1 && img.y0 + img.h == image_h);
                if on_border && dark[cy * cw + cx] {
                    outside[cy * cw + cx] = true;
                    stack.push(cy * cw + cx);
                }
            }
        }
        while let Some(k) = stack.pop() {
            let (cx, cy) = (k % cw, k / cw);
            let mut visit = |x: usize, y: usize| {
                let n = y * cw + x;
                if dark[n] && !outside[n] {
                    outside[n] = true;
                    stack.push(n);
                }
            };
            if cx > 0 {
                visit(cx - 1, cy);
            }
            if cx + 1 < cw {
                visit(cx + 1, cy);
            }
            if cy > 0 {
                visit(cx, cy - 1);
            }
            if cy + 1 < ch {
                visit(cx, cy + 1);
            }
        }
        Self {
            cells_w: cw,
            cells_h: ch,
            outside,
        }
    }

    /// True when a border-connected dark cell lies within `margin_px` of the point.
    fn near(&self, img: &Roi, p: &Point2<f64>, margin_px: f64) -> bool {
        let c = OUTSIDE_CELL_PX as f64;
        let reach = (margin_px / c).ceil() as i64 + 1;
        let cx = ((p.x - img.x0 as f64) / c).floor() as i64;
        let cy = ((p.y - img.y0 as f64) / c).floor() as i64;
        for y in cy - reach..=cy + reach {
            for x in cx - reach..=cx + reach {
                if x < 0 || y < 0 || x >= self.cells_w as i64 || y >= self.cells_h as i64 {
                    continue;
                }
                if self.outside[y as usize * self.cells_w + x as usize] {
                    // Distance from the point to the cell's box.
                    let (bx0, by0) = (img.x0 as f64 + x as f64 * c, img.y0 as f64 + y as f64 * c);
                    let dx = (bx0 - p.x).max(p.x - (bx0 + c)).max(0.0);
                    let dy = (by0 - p.y).max(p.y - (by0 + c)).max(0.0);
                    if dx.hypot(dy) <= margin_px {
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// Which points belong to chains of at least `min_points` (points within 1.5 px linked) that
/// contain a point of strength at least `strong`.
fn chains(points: &[ContourPoint], min_points: usize, strong: f64) -> Vec<bool> {
    let n = points.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut k: usize) -> usize {
        while parent[k] != k {
            parent[k] = parent[parent[k]];
            k = parent[k];
        }
        k
    }
    let bins = PointBins::new(points.iter().map(|p| p.pixel).collect(), 2.0);
    let link2 = 1.5f64 * 1.5;
    for (a, p) in points.iter().enumerate() {
        bins.for_each_near(&p.pixel, |b| {
            if b > a && (points[b].pixel - p.pixel).norm_squared() <= link2 {
                let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
                if ra != rb {
                    parent[ra] = rb;
                }
            }
        });
    }
    let mut size = vec![0usize; n];
    let mut has_strong = vec![false; n];
    let roots: Vec<usize> = (0..n).map(|k| root(&mut parent, k)).collect();
    for (k, &r) in roots.iter().enumerate() {
        size[r] += 1;
        has_strong[r] |= points[k].strength >= strong;
    }
    roots
        .iter()
        .map(|&r| size[r] >= min_points && has_strong[r])
        .collect()
}

/// For each point, another point of about the same normal within 1 px of the ray from
/// 1.5 px to `reach_px` along its outward normal: one at the nearest 1-px step along the ray
/// that has any (the first there in bin order), on two cores when `parallel`.
fn shadowed(points: &[ContourPoint], reach_px: f64, parallel: bool) -> Vec<Option<usize>> {
    if reach_px < 1.5 {
        return vec![None; points.len()];
    }
    let bins = PointBins::new(points.iter().map(|p| p.pixel).collect(), 2.0);
    map_in_halves(points, parallel, |p| {
        let n = p.normal_px;
        let mut hit = None;
        let mut s = 1.5;
        while s <= reach_px && hit.is_none() {
            let q = p.pixel + s * n;
            let mut crossed_back = false;
            bins.for_each_within_px(&q, 1.0, |k| {
                let o = &points[k];
                if (o.pixel - q).norm_squared() <= 1.0 {
                    let d = o.normal_px.dot(&n);
                    if d > 0.5 {
                        hit = hit.or(Some(k));
                    } else if d < -0.5 {
                        crossed_back = true;
                    }
                }
            });
            // Past an edge of the opposite polarity the ray has left the metal: what lies
            // beyond (another part, a screw) does not make this edge internal.
            if crossed_back && hit.is_none() {
                break;
            }
            s += 1.0;
        }
        hit
    })
}

/// Points binned on a square grid for neighbour and nearest queries.
struct PointBins {
    points: Vec<Point2<f64>>,
    cell: f64,
    origin: Point2<f64>,
    cols: usize,
    rows: usize,
    start: Vec<usize>,
    order: Vec<usize>,
}

impl PointBins {
    fn new(points: Vec<Point2<f64>>, cell: f64) -> Self {
        let mut lo = Point2::new(f64::INFINITY, f64::INFINITY);
        let mut hi = Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in &points {
            lo = Point2::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = Point2::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        if points.is_empty() {
            lo = Point2::origin();
            hi = Point2::origin();
        }
        let cols = (((hi.x - lo.x) / cell).floor() as usize + 1).min(1 << 16);
        let rows = (((hi.y - lo.y) / cell).floor() as usize + 1).min(1 << 16);
        let cell_of = |p: &Point2<f64>| {
            let cx = (((p.x - lo.x) / cell) as usize).min(cols - 1);
            let cy = (((p.y - lo.y) / cell) as usize).min(rows - 1);
            cy * cols + cx
        };
        let mut count = vec![0usize; cols * rows + 1];
        for p in &points {
            count[cell_of(p) + 1] += 1;
        }
        for k in 1..count.len() {
            count[k] += count[k - 1];
        }
        let mut fill = count.clone();
        let mut order = vec![0usize; points.len()];
        for (k, p) in points.iter().enumerate() {
            let c = cell_of(p);
            order[fill[c]] = k;
            fill[c] += 1;
        }
        Self {
            points,
            cell,
            origin: lo,
            cols,
            rows,
            start: count,
            order,
        }
    }

    /// The same bins with every point moved by `by`.
    fn translated(&self, by: &Vector2<f64>) -> Self {
        Self {
            points: self.points.iter().map(|p| p + by).collect(),
            origin: self.origin + by,
            start: self.start.clone(),
            order: self.order.clone(),
            ..*self
        }
    }

    /// Calls `f` with the index of every point in the 3 × 3 cells around `p`.
    fn for_each_near(&self, p: &Point2<f64>, mut f: impl FnMut(usize)) {
        self.for_each_within_cells(p, 1, &mut f);
    }

    /// Calls `f` with the index of every point in the cells that the square of half-side
    /// `radius_px` around `p` touches: each point within `radius_px` of `p`, and some farther. With
    /// a radius of half a cell, 4 cells rather than [`for_each_near`](Self::for_each_near)'s
    /// 9 (the internal-edge test's ~9 queries a point were a sixth of a band detection).
    fn for_each_within_px(&self, p: &Point2<f64>, radius_px: f64, mut f: impl FnMut(usize)) {
        let cell_range = |lo: f64, hi: f64, origin: f64, n: usize| {
            let first = ((lo - origin) / self.cell).floor();
            let last = ((hi - origin) / self.cell).floor();
            if !(last >= 0.0 && first < n as f64) {
                return 0..0;
            }
            (first.max(0.0) as usize)..((last as usize).min(n - 1) + 1)
        };
        let ys = cell_range(p.y - radius_px, p.y + radius_px, self.origin.y, self.rows);
        let xs = cell_range(p.x - radius_px, p.x + radius_px, self.origin.x, self.cols);
        if xs.is_empty() {
            return;
        }
        // A row's cells are consecutive in `order`: one slice a row.
        for y in ys {
            let row = y * self.cols;
            for &k in &self.order[self.start[row + xs.start]..self.start[row + xs.end]] {
                f(k);
            }
        }
    }

    fn for_each_within_cells(&self, p: &Point2<f64>, reach: i64, f: &mut impl FnMut(usize)) {
        let cx = ((p.x - self.origin.x) / self.cell).floor() as i64;
        let cy = ((p.y - self.origin.y) / self.cell).floor() as i64;
        for y in cy - reach..=cy + reach {
            for x in cx - reach..=cx + reach {
                if x < 0 || y < 0 || x >= self.cols as i64 || y >= self.rows as i64 {
                    continue;
                }
                let c = y as usize * self.cols + x as usize;
                for &k in &self.order[self.start[c]..self.start[c + 1]] {
                    f(k);
                }
            }
        }
    }

    /// Index of the nearest point within one cell ring.
    fn nearest_index(&self, p: &Point2<f64>) -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        self.for_each_within_cells(p, 1, &mut |k| {
            let d = (self.points[k] - p).norm_squared();
            if best.is_none_or(|(_, b)| d < b) {
                best = Some((k, d));
            }
        });
        best.map(|(k, _)| k)
    }

    /// Distance to the nearest point within one cell ring (∞ if none is that near).
    fn nearest(&self, p: &Point2<f64>) -> f64 {
        let mut best = f64::INFINITY;
        self.for_each_within_cells(p, 1, &mut |k| {
            best = best.min((self.points[k] - p).norm());
        });
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::GrayFrame;
    use crate::imaging::distortion::DistortionModel;
    use crate::model::test_meshes::cuboid;
    use crate::rng::Rng;
    use crate::synthetic::xray::{SceneMesh, XrayRenderer, XrayScene, XraySettings};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn scope() -> Fluoroscope {
        Fluoroscope {
            pixel_pitch_mm: 0.6,
            width_px: 512,
            height_px: 512,
            ..Fluoroscope::paper_simulation()
        }
    }

    /// One mesh of attenuation `mu_per_mm` on a soft-tissue slab, rendered noise-free or at
    /// the default dose.
    fn render_one(mesh: &TriMesh, pose: Pose, mu_per_mm: f64, noise: bool, seed: u64) -> GrayFrame {
        let settings = XraySettings {
            noise,
            ..XraySettings::default()
        };
        let mut r = XrayRenderer::new(scope(), settings, DistortionModel::identity(256.0)).unwrap();
        let scene = XrayScene {
            meshes: vec![SceneMesh {
                name: "test object",
                mesh,
                camera_from_model: pose,
                mu_per_mm,
            }],
            uniform_optical_depth: 2.0,
            ..XrayScene::default()
        };
        r.render(&scene, &mut Rng::seed_from_u64(seed)).unwrap()
    }

    /// A metal box on a soft-tissue slab, rendered noise-free or at the default dose.
    fn box_frame(noise: bool) -> (GrayFrame, TriMesh, Pose) {
        let mesh = cuboid(Vector3::new(25.0, 18.0, 10.0));
        let pose = Pose::from_parts(
            Translation3::new(3.0, -2.0, -850.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.4),
        );
        let frame = render_one(&mesh, pose, 1.0, noise, 3);
        (frame, mesh, pose)
    }

    /// `mesh` predicted as the femoral component at `femoral` and the tibial at `tibial`.
    fn box_pair(mesh: &TriMesh, femoral: Pose, tibial: Pose) -> [Prediction<'_>; 2] {
        [(Component::Femoral, femoral), (Component::Tibial, tibial)].map(
            |(component, camera_from_model)| Prediction {
                component,
                mesh,
                camera_from_model,
            },
        )
    }

    /// A 12-bit frame linear in transmission: `value(col, row)` plus noise of 0.002, times
    /// `full` counts.
    fn linear_frame(
        w: usize,
        h: usize,
        full: f64,
        rng: &mut Rng,
        value: impl Fn(usize, usize) -> f64,
    ) -> GrayFrame {
        let mut pixels = vec![0u16; w * h];
        for j in 0..h {
            for i in 0..w {
                pixels[j * w + i] = ((value(i, j) + 0.002 * rng.normal()) * full).round() as u16;
            }
        }
        GrayFrame {
            width: w as u32,
            height: h as u32,
            bits: 12,
            pixels,
        }
    }

    fn params() -> DetectorParams {
        DetectorParams {
            response_gamma: 0.5,
            offset_dn: 40.0,
            ..DetectorParams::default()
        }
    }

    fn distances(points: &[ContourPoint], mesh: &TriMesh, pose: &Pose) -> Vec<f64> {
        let sil = Silhouette::render(mesh, pose, &scope()).unwrap();
        let truth = sil.contour_points(&scope(), ContourPrecision::Subpixel);
        points
            .iter()
            .filter_map(|p| {
                let t = truth.iter().min_by(|a, b| {
                    (a.pixel - p.pixel)
                        .norm_squared()
                        .total_cmp(&(b.pixel - p.pixel).norm_squared())
                })?;
                Some((p.pixel - t.pixel).dot(&t.normal_px.normalize()))
            })
            .collect()
    }

    /// Preparing on the frame, beside its filtering, finds what preparing first does, whichever
    /// of the predictions were prepared before.
    #[test]
    fn preparing_beside_the_filtering_finds_the_same_points() {
        let (frame, mesh, pose) = box_frame(true);
        let predictions = box_pair(&mesh, pose, Pose::translation(9.0, 30.0, 0.0) * pose);
        let p = params();
        let [f, t] =
            [0, 1].map(|i| PreparedPrediction::new(&predictions[i], &scope(), &p).unwrap());
        let key = |set: &ContourSet| -> (DetectionStats, Vec<[u64; 4]>) {
            let points = set
                .femoral
                .iter()
                .chain(&set.tibial)
                .map(|q| [q.pixel.x, q.pixel.y, q.normal_px.y, q.strength].map(f64::to_bits))
                .collect();
            (set.stats, points)
        };
        let first = key(&detect_contours_prepared(&frame, &scope(), &p, &[&f, &t]).unwrap());
        assert!(first.0.accepted > 100, "{:?}", first.0);
        let beside = [
            detect_contours(&frame, &scope(), &p, &predictions).unwrap(),
            detect_contours_preparing(&frame, &scope(), &p, &[&f], &predictions[1..]).unwrap(),
            detect_contours_preparing(&frame, &scope(), &p, &[&t], &predictions[..1]).unwrap(),
            detect_contours_preparing(&frame, &scope(), &p, &[&f, &t], &[]).unwrap(),
        ];
        for (k, set) in beside.iter().enumerate() {
            assert_eq!(key(set), first, "case {k}");
        }
        // A prediction off the image is named; so is one prepared with other settings.
        let off = Prediction {
            camera_from_model: Pose::translation(400.0, 0.0, 0.0) * pose,
            ..predictions[1]
        };
        match detect_contours_preparing(&frame, &scope(), &p, &[&f], &[off]) {
            Err(ContourError::Prediction { component, .. }) => assert_eq!(component, "tibial"),
            other => panic!("{other:?}"),
        }
        let wider = DetectorParams {
            band_px: p.band_px + 1.0,
            ..p
        };
        match detect_contours_preparing(&frame, &scope(), &wider, &[&f], &predictions[1..]) {
            Err(ContourError::Prediction { component, why }) => {
                assert_eq!(component, "femoral");
                assert!(why.contains("other detector settings"), "{why}");
            }
            other => panic!("{other:?}"),
        }
    }

    /// Splitting the region into two bands of rows on two cores changes nothing.
    #[test]
    fn two_cores_find_the_same_points_as_one() {
        let (frame, mesh, pose) = box_frame(true);
        let prepared = PreparedPrediction::new(
            &Prediction {
                component: Component::Femoral,
                mesh: &mesh,
                camera_from_model: pose,
            },
            &scope(),
            &params(),
        )
        .unwrap();
        for predictions in [vec![], vec![&prepared]] {
            let [one, two] = [usize::MAX, 0].map(|min_px| {
                let cores = Cores {
                    filter_min_px: min_px,
                    scan_min_px: min_px,
                };
                detect_banded((&frame).into(), &scope(), &params(), &predictions, cores).unwrap()
            });
            assert!(one.stats.accepted > 100, "{:?}", one.stats);
            assert_eq!(one.stats, two.stats);
            let key = |set: &ContourSet| -> Vec<[u64; 4]> {
                set.femoral
                    .iter()
                    .chain(&set.unassigned)
                    .map(|p| [p.pixel.x, p.pixel.y, p.normal_px.x, p.strength].map(f64::to_bits))
                    .collect()
            };
            assert_eq!(key(&one), key(&two));
        }
    }

    /// The scan's two bands of rows split the band's cells, not the rows, in half; a single
    /// row or no mask keeps the halves of the rows.
    #[test]
    fn the_scan_splits_the_band_cells_in_half() {
        let (w, h) = (10, 100);
        let mut mask = vec![false; w * h];
        // Rows 10..30 hold 3 band cells each, rows 30..90 one each: 60 + 60.
        for j in 10..90 {
            for i in 0..if j < 30 { 3 } else { 1 } {
                mask[j * w + i] = true;
            }
        }
        assert_eq!(scan_bands(0..h, w, 0, Some(&mask)), vec![0..30, 30..h]);
        assert_eq!(scan_bands(0..h, w, 0, None), vec![0..50, 50..h]);
        assert_eq!(scan_bands(0..h, w, usize::MAX, Some(&mask)), vec![0..h]);
        let one_row: Vec<usize> = scan_bands(5..6, w, 0, Some(&mask))
            .into_iter()
            .flatten()
            .collect();
        assert_eq!(one_row, vec![5]);
        let empty = vec![false; w * h];
        assert_eq!(scan_bands(0..h, w, 0, Some(&empty)), vec![0..50, 50..h]);
    }

    /// Wherever the metal test passes, for any direction of the normal, the coarse screen
    /// lets the crossing through: it only spares the test where it must fail.
    #[test]
    fn the_metal_screen_never_hides_a_metal_edge() {
        let (frame, _, _) = box_frame(true);
        let params = params();
        let (w, h) = (frame.width as usize, frame.height as usize);
        let linear = Roi {
            x0: 0,
            y0: 0,
            w,
            h,
            data: frame.pixels.iter().map(|&v| v as f32 / 4095.0).collect(),
        };
        let smooth = gaussian(&linear, params.sigma_px, usize::MAX);
        let screen = MetalScreen::new(&smooth, params.side_px, params.metal_ratio);
        let (mut passed, mut screened) = (0, 0);
        for j in (1..h - 2).step_by(2) {
            for i in 1..w - 2 {
                let open = screen.may_border_metal(i, j);
                screened += usize::from(!open);
                for k in 0..8 {
                    let a = k as f64 * std::f64::consts::FRAC_PI_4 + 0.1;
                    let n = Vector2::new(a.cos(), a.sin());
                    // The crossing lies within a pixel of (i, j), towards the next one.
                    let pixel = Point2::new(i as f64 + 0.5 + 0.9 * (k % 2) as f64, j as f64 + 0.5);
                    let (dark, bright) = smooth.sides(&pixel, &n, params.side_px);
                    if dark < params.metal_ratio * bright {
                        passed += 1;
                        assert!(open, "({i}, {j}): dark {dark}, bright {bright}, screened");
                    }
                }
            }
        }
        // The test means something: both outcomes occur, and most of the frame is screened.
        assert!(passed > 1000 && screened > w * h / 4, "{passed} {screened}");
    }

    /// The signed distances to the exact outline of the points `params` detect on the metal
    /// box at the default dose, predicted at its pose.
    fn noisy_box_distances(params: DetectorParams) -> Vec<f64> {
        let (frame, mesh, pose) = box_frame(true);
        let prediction = [Prediction {
            component: Component::Femoral,
            mesh: &mesh,
            camera_from_model: pose,
        }];
        let set = detect_contours(&frame, &scope(), &params, &prediction).unwrap();
        distances(&set.femoral, &mesh, &pose)
    }

    /// Points one pixel apart on a circle of radius 20 px, each moved along its normal by
    /// `noise(k)`; with their radial errors after the refit.
    fn refitted_circle(half_px: f64, mut noise: impl FnMut(usize) -> f64) -> (Vec<f64>, Vec<f64>) {
        let (centre, radius_px) = (Point2::new(256.0, 256.0), 20.0);
        let count = (2.0 * std::f64::consts::PI * radius_px).round() as usize;
        let mut points: Vec<ContourPoint> = (0..count)
            .map(|k| {
                let angle = k as f64 / count as f64 * std::f64::consts::TAU;
                let n = Vector2::new(angle.cos(), angle.sin());
                let pixel = centre + (radius_px + noise(k)) * n;
                ContourPoint::from_pixel(&scope(), pixel, n, 1.0)
            })
            .collect();
        let radial = |points: &[ContourPoint]| -> Vec<f64> {
            points
                .iter()
                .map(|p| (p.pixel - centre).norm() - radius_px)
                .collect()
        };
        let before = radial(&points);
        refit_along_edge(&mut points, half_px, &scope());
        (before, radial(&points))
    }

    fn rms(values: &[f64]) -> f64 {
        (values.iter().map(|v| v * v).sum::<f64>() / values.len() as f64).sqrt()
    }

    /// The refit averages independent errors along the edge and keeps a round outline round:
    /// a mean of the neighbours (no parabola) would pull a 20-px circle in by 0.3 px.
    #[test]
    fn refitting_along_the_edge_averages_noise_and_keeps_a_circle_round() {
        let (_, exact) = refitted_circle(6.0, |_| 0.0);
        assert!(exact.iter().all(|e| e.abs() < 0.01), "{exact:?}");
        let mut rng = Rng::seed_from_u64(7);
        let (before, after) = refitted_circle(6.0, |_| 0.3 * rng.normal());
        assert!(
            rms(&after) < 0.5 * rms(&before),
            "{} → {}",
            rms(&before),
            rms(&after)
        );
        let bias = after.iter().sum::<f64>() / after.len() as f64;
        let bias_before = before.iter().sum::<f64>() / before.len() as f64;
        assert!((bias - bias_before).abs() < 0.02, "{bias_before} → {bias}");
        let (_, off) = refitted_circle(0.0, |k| if k % 2 == 0 { 0.2 } else { -0.2 });
        assert!(
            off.iter().all(|e| (e.abs() - 0.2).abs() < 1e-9),
            "0 px is off"
        );
    }

    /// On a detected frame, the metal box at the default dose: the refit takes the points
    /// nearer the box's exact outline (measured 0.136 → 0.113 px RMS) without moving their
    /// mean.
    #[test]
    fn refitting_along_the_edge_brings_a_noisy_box_nearer_its_outline() {
        let detect = |along_edge_px| {
            noisy_box_distances(DetectorParams {
                along_edge_px,
                ..params()
            })
        };
        let (raw, refitted) = (detect(0.0), detect(DetectorParams::default().along_edge_px));
        assert_eq!(
            raw.len(),
            refitted.len(),
            "the refit moves points, never drops them"
        );
        assert!(
            rms(&refitted) < 0.9 * rms(&raw),
            "{} → {}",
            rms(&raw),
            rms(&refitted)
        );
        let mean = |d: &[f64]| d.iter().sum::<f64>() / d.len() as f64;
        assert!(
            (mean(&refitted) - mean(&raw)).abs() < 0.02,
            "{} → {}",
            mean(&raw),
            mean(&refitted)
        );
    }

    /// A refit half-width is off (0) or at least a pixel: a tiny one would ask the neighbour
    /// grid for billions of cells.
    #[test]
    fn a_tiny_refit_width_is_refused_by_name() {
        for (along_edge_px, ok) in [
            (0.0, true),
            (1.0, true),
            (6.0, true),
            (0.01, false),
            (25.0, false),
            (f64::NAN, false),
        ] {
            let p = DetectorParams {
                along_edge_px,
                ..DetectorParams::default()
            };
            match p.validate() {
                Ok(()) => assert!(ok, "{along_edge_px} accepted"),
                Err(e) => {
                    assert!(!ok, "{along_edge_px} refused: {e}");
                    assert!(e.to_string().contains("along_edge_px"), "{e}");
                }
            }
        }
    }

    /// A corner's two sides are separate edges, and a chain's ends are not extrapolated: on
    /// an L of exact points no point moves by more than rounding (a point near the corner
    /// fitted with the other side's points would); with a step of 0.4 px at one end, that end
    /// keeps its place and its neighbours share the step.
    #[test]
    fn refitting_along_the_edge_keeps_corners_and_chain_ends() {
        let up = Vector2::new(0.0, -1.0);
        let right = Vector2::new(1.0, 0.0);
        let mut points: Vec<ContourPoint> = (0..30)
            .map(|k| {
                ContourPoint::from_pixel(&scope(), Point2::new(100.0 + k as f64, 100.0), up, 1.0)
            })
            .chain((1..30).map(|k| {
                ContourPoint::from_pixel(&scope(), Point2::new(129.5, 100.5 + k as f64), right, 1.0)
            }))
            .collect();
        let exact = points.clone();
        refit_along_edge(&mut points, 6.0, &scope());
        for (p, e) in points.iter().zip(&exact) {
            assert!(
                (p.pixel - e.pixel).norm() < 1e-9,
                "{:?} moved to {:?}",
                e.pixel,
                p.pixel
            );
        }
        // A chain end sees its neighbours on one side only.
        let mut stepped = exact.clone();
        stepped[0].pixel.y += 0.4;
        refit_along_edge(&mut stepped, 6.0, &scope());
        assert_eq!(stepped[0].pixel.y, 100.4);
        assert!(
            stepped[3].pixel.y > 100.01,
            "the step is shared by its neighbours"
        );
    }

    #[test]
    fn straight_metal_edges_are_found_without_bias() {
        let (frame, mesh, pose) = box_frame(false);
        let set = detect_contours(&frame, &scope(), &params(), &[]).unwrap();
        assert!(set.unassigned.len() > 300, "{:?}", set.stats);
        let d = distances(&set.unassigned, &mesh, &pose);
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let rms = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
        eprintln!(
            "box: {} points, bias {mean:+.4} px, rms {rms:.4} px",
            d.len()
        );
        assert!(mean.abs() < 0.05 && rms < 0.15, "bias {mean}, rms {rms}");
    }

    #[test]
    fn a_radius_query_visits_every_point_within_the_radius() {
        let mut rng = Rng::seed_from_u64(7);
        let points: Vec<Point2<f64>> = (0..2000)
            .map(|_| Point2::new(rng.uniform_range(10.0, 90.0), rng.uniform_range(-5.0, 40.0)))
            .collect();
        let bins = PointBins::new(points.clone(), 2.0);
        for _ in 0..500 {
            // Queries inside, at and beyond the bins' edges.
            let q = Point2::new(
                rng.uniform_range(0.0, 100.0),
                rng.uniform_range(-15.0, 50.0),
            );
            let radius = rng.uniform_range(0.0, 1.0);
            let mut seen = vec![false; points.len()];
            bins.for_each_within_px(&q, radius, |k| seen[k] = true);
            for (k, p) in points.iter().enumerate() {
                if (p - q).norm() <= radius {
                    assert!(seen[k], "{p:?} within {radius} of {q:?} not visited");
                }
            }
        }
        let mut none = true;
        bins.for_each_within_px(&Point2::new(f64::NAN, 3.0), 1.0, |_| none = false);
        bins.for_each_within_px(&Point2::new(500.0, 3.0), 1.0, |_| none = false);
        assert!(none);
    }

    /// The band, dilated span by span, is the chamfer transform's thresholded at the reach,
    /// cell for cell: scattered and clustered boundary cells, a box the frame's border cuts,
    /// whole and fractional band widths.
    #[test]
    fn band_mask_is_the_thresholded_chamfer_transform() {
        let scope = scope();
        let mut rng = crate::rng::Rng::seed_from_u64(7);
        for (case, band_px) in [10.0, 15.0, 3.0, 7.5, 0.0].into_iter().enumerate() {
            let centre = if case == 2 {
                (5.0, 12.0)
            } else {
                (120.0, 90.0)
            };
            let boundary: Vec<ContourPoint> = (0..300)
                .map(|k| {
                    let spread = if k % 3 == 0 { 60.0 } else { 8.0 };
                    let pixel = Point2::new(
                        centre.0 + spread * (rng.uniform() - 0.5),
                        centre.1 + spread * (rng.uniform() - 0.5),
                    );
                    ContourPoint::from_pixel(&scope, pixel, Vector2::new(1.0, 0.0), 1.0)
                })
                .collect();
            let bbox = box_of(&boundary);
            let ([x0, y0, w, h], band) = band_mask(&boundary, bbox, &scope, band_px);
            let reach = (band_px + 2.0) as f32;
            let mut d = vec![reach + 2.0; w * h];
            for p in &boundary {
                let (i, j) = (p.pixel.x.floor() - x0 as f64, p.pixel.y.floor() - y0 as f64);
                if i >= 0.0 && j >= 0.0 && (i as usize) < w && (j as usize) < h {
                    d[j as usize * w + i as usize] = 0.0;
                }
            }
            crate::imaging::chamfer::chamfer(&mut d, w, h, |v, n, diagonal| {
                *v = v.min(
                    n + if diagonal {
                        std::f32::consts::SQRT_2
                    } else {
                        1.0
                    },
                );
            });
            let swept: Vec<bool> = d.iter().map(|&v| v <= reach).collect();
            assert_eq!(band.len(), swept.len());
            let differ = band.iter().zip(&swept).filter(|(a, b)| a != b).count();
            assert_eq!(differ, 0, "band {band_px} px: {differ} cells differ");
            assert!(band.iter().any(|&b| b) && band.iter().any(|&b| !b));
        }
    }

    /// The band of two predictions, each prepared on its own and marked into one mask, is
    /// the band of both boundaries together: every cell within `band_px + 2` of a boundary
    /// cell (Euclidean, with the chamfer metric's 8 % excess) is in it, none beyond.
    #[test]
    fn prepared_bands_mark_the_cells_near_either_boundary() {
        let (_, mesh, pose) = box_frame(false);
        let params = params();
        let other = Pose::translation(4.0, 3.0, 0.0) * pose;
        let prepared: Vec<PreparedPrediction> =
            [(Component::Femoral, pose), (Component::Tibial, other)]
                .into_iter()
                .map(|(component, camera_from_model)| {
                    let prediction = Prediction {
                        component,
                        mesh: &mesh,
                        camera_from_model,
                    };
                    PreparedPrediction::new(&prediction, &scope(), &params).unwrap()
                })
                .collect();
        assert!(prepared[1].is_for(Component::Tibial, &other, &params));
        assert!(!prepared[1].is_for(Component::Tibial, &pose, &params));
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        for p in &prepared {
            let [bx, by, bw, bh] = p.band_region;
            (x0, y0, x1, y1) = (x0.min(bx), y0.min(by), x1.max(bx + bw), y1.max(by + bh));
        }
        let (w, h) = (x1 - x0, y1 - y0);
        let mut mask = vec![false; w * h];
        for p in &prepared {
            p.mark_band(&mut mask, [x0, y0, w, h]);
        }
        let seeds: Vec<(f64, f64)> = prepared
            .iter()
            .flat_map(|p| p.boundary.points.iter())
            .map(|q| (q.x.floor(), q.y.floor()))
            .collect();
        let reach = params.band_px + 2.0;
        let (mut inside, mut outside) = (0, 0);
        for j in 0..h {
            for i in 0..w {
                let (x, y) = ((x0 + i) as f64, (y0 + j) as f64);
                let d = seeds
                    .iter()
                    .map(|(sx, sy)| (x - sx).hypot(y - sy))
                    .fold(f64::INFINITY, f64::min);
                let marked = mask[j * w + i];
                if d * 1.0824 <= reach {
                    assert!(
                        marked,
                        "cell ({x}, {y}) {d:.2} px from a boundary is not in the band"
                    );
                    inside += 1;
                } else if d > reach {
                    assert!(
                        !marked,
                        "cell ({x}, {y}) {d:.2} px from the boundaries is in the band"
                    );
                    outside += 1;
                }
            }
        }
        assert!(
            inside > 1000 && outside > 1000,
            "{inside} in, {outside} out"
        );
        // A preparation is used only with the settings it was made for.
        let (frame, _, _) = box_frame(false);
        let wider = DetectorParams {
            band_px: 20.0,
            ..params
        };
        let refs: Vec<&PreparedPrediction> = prepared.iter().collect();
        assert!(matches!(
            detect_contours_prepared(&frame, &scope(), &wider, &refs),
            Err(ContourError::Prediction { .. })
        ));
    }

    /// Edges of unpredicted metal that run across the band (a bar joined to the side of the
    /// predicted box) are dropped by the normal test, and only they are.
    #[test]
    fn edges_running_across_the_predicted_silhouette_are_dropped() {
        let boxed = cuboid(Vector3::new(25.0, 18.0, 10.0));
        let bar = cuboid(Vector3::new(20.0, 4.0, 10.0));
        let pose = Pose::translation(0.0, 0.0, -850.0);
        let settings = XraySettings {
            noise: false,
            ..XraySettings::default()
        };
        let mut r = XrayRenderer::new(scope(), settings, DistortionModel::identity(256.0)).unwrap();
        let mesh = |mesh, camera_from_model| SceneMesh {
            name: "test object",
            mesh,
            camera_from_model,
            mu_per_mm: 1.0,
        };
        let scene = XrayScene {
            meshes: vec![
                mesh(&boxed, pose),
                mesh(&bar, Pose::translation(22.5, 0.0, -850.0)),
            ],
            uniform_optical_depth: 2.0,
            ..XrayScene::default()
        };
        let frame = r.render(&scene, &mut Rng::seed_from_u64(5)).unwrap();
        let predictions = [Prediction {
            component: Component::Femoral,
            mesh: &boxed,
            camera_from_model: pose,
        }];
        let detect = |normal_tolerance_deg| {
            let params = DetectorParams {
                normal_tolerance_deg,
                ..params()
            };
            detect_contours(&frame, &scope(), &params, &predictions).unwrap()
        };
        // The bar's edges: along x, within 20 px of the image centre's row (the box's own edges
        // along x lie ~38 px from it).
        let centre = scope().image_mm_to_pixel(&Point2::origin());
        let across = |set: &ContourSet| {
            set.femoral
                .iter()
                .filter(|p| p.normal_px.normalize().y.abs() > 0.9)
                .filter(|p| (p.pixel.y - centre.y).abs() < 20.0)
                .count()
        };
        let off = detect(180.0);
        let on = detect(DetectorParams::default().normal_tolerance_deg);
        assert!(
            across(&off) >= 8,
            "the bar's edges reach the band: {:?}",
            off.stats
        );
        assert_eq!(across(&on), 0, "{:?}", on.stats);
        assert_eq!(on.stats.facing, off.femoral.len() - on.femoral.len());
        assert!(on.femoral.len() > 300, "{:?}", on.stats);
    }

    #[test]
    fn predictions_assign_points_and_a_blank_frame_says_why() {
        let (frame, mesh, pose) = box_frame(true);
        // Two "components": the same box predicted 3 px apart would overlap everywhere; a
        // second box far away gets nothing.
        let far = Pose::translation(-60.0, 40.0, -850.0) * Pose::identity();
        let predictions = box_pair(&mesh, pose, far);
        let set = detect_contours(&frame, &scope(), &params(), &predictions).unwrap();
        assert!(set.femoral.len() > 300, "{:?}", set.stats);
        assert!(set.tibial.is_empty() && set.unassigned.is_empty());
        let d = distances(&set.femoral, &mesh, &pose);
        let rms = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
        assert!(rms < 0.3, "rms {rms} px at the default dose");
        // Normals point outwards, away from the box centre.
        let c = scope()
            .project_to_pixel(&nalgebra::Point3::from(pose.translation.vector))
            .unwrap();
        let outward = set
            .femoral
            .iter()
            .filter(|p| (p.pixel - c).dot(&p.normal_px) > 0.0)
            .count();
        assert!(outward as f64 > 0.99 * set.femoral.len() as f64);

        // A frame with no implant: empty, with a reason, not an error.
        let mut r = XrayRenderer::new(
            scope(),
            XraySettings::default(),
            DistortionModel::identity(256.0),
        )
        .unwrap();
        let blank = r
            .render(
                &XrayScene {
                    uniform_optical_depth: 2.0,
                    ..XrayScene::default()
                },
                &mut Rng::seed_from_u64(1),
            )
            .unwrap();
        let none = detect_contours(&blank, &scope(), &params(), &[]).unwrap();
        assert_eq!(none.stats.accepted, 0);
        assert!(none.empty_reason.is_some());
    }

    #[test]
    fn frames_that_do_not_fit_are_refused() {
        let (frame, _, _) = box_frame(false);
        let other = Fluoroscope {
            width_px: 1024,
            height_px: 1024,
            ..scope()
        };
        assert!(matches!(
            detect_contours(&frame, &other, &params(), &[]),
            Err(ContourError::SizeMismatch { .. })
        ));
        let mut short = frame.clone();
        short.pixels.truncate(100);
        assert!(matches!(
            detect_contours(&short, &scope(), &params(), &[]),
            Err(ContourError::BadBuffer { .. })
        ));
        let bad = DetectorParams {
            sigma_px: f64::NAN,
            ..params()
        };
        assert!(detect_contours(&frame, &scope(), &bad, &[]).is_err());
    }

    /// Mean signed offset (pixels, + outward) of the points whose normal is within 37° of
    /// `direction`.
    fn offset_along(
        points: &[ContourPoint],
        mesh: &TriMesh,
        pose: &Pose,
        direction: Vector2<f64>,
    ) -> f64 {
        let facing: Vec<ContourPoint> = points
            .iter()
            .filter(|p| p.normal_px.dot(&direction) > 0.8)
            .copied()
            .collect();
        let d = distances(&facing, mesh, pose);
        assert!(d.len() > 20, "{} points facing {direction:?}", d.len());
        d.iter().sum::<f64>() / d.len() as f64
    }

    #[test]
    fn a_sloping_background_does_not_move_the_edges() {
        // The box frame with tissue whose optical depth falls to the right (transmission
        // × e^{β·x}): the right edge's crossing moves out by σ²β, the left one's in.
        let (mut frame, mesh, pose) = box_frame(false);
        let p = params();
        let full = frame.max_value() as f64;
        let beta = 0.02;
        for (k, v) in frame.pixels.iter_mut().enumerate() {
            let x = (k % frame.width as usize) as f64 + 0.5 - 256.0;
            let linear = ((*v as f64 - p.offset_dn).max(0.0) / full).powf(1.0 / p.response_gamma);
            let sloped = (linear * (beta * x).exp()).min(1.0);
            *v = (p.offset_dn + full * sloped.powf(p.response_gamma)).round() as u16;
        }
        let prediction = [Prediction {
            component: Component::Femoral,
            mesh: &mesh,
            camera_from_model: pose,
        }];
        let spread = |rim_correction: bool| {
            let q = DetectorParams {
                rim_correction,
                ..p
            };
            let set = detect_contours(&frame, &scope(), &q, &prediction).unwrap();
            // The box is turned by 0.4 rad: the sides facing ±x are 0.4 rad off it.
            let right = Vector2::new(1.0, 0.0);
            let r = offset_along(&set.femoral, &mesh, &pose, right);
            let l = offset_along(&set.femoral, &mesh, &pose, -right);
            eprintln!("rim correction {rim_correction}: right edge {r:+.4} px, left {l:+.4} px");
            r - l
        };
        let sigma2 = p.sigma_px.powi(2) + p.system_blur_px.powi(2);
        let expected = 2.0 * sigma2 * beta * 0.4f64.cos();
        let raw = spread(false);
        assert!(
            (raw - expected).abs() < 0.3 * expected,
            "uncorrected {raw:+.4} px, expected {expected:+.4}"
        );
        let corrected = spread(true);
        // What is left is the box's own rim (its side walls seen obliquely, modelled for the
        // wrong attenuation here): a few hundredths of a pixel.
        assert!(
            corrected.abs() < 0.25 * expected,
            "corrected {corrected:+.4} px"
        );
    }

    #[test]
    fn the_curvature_shift_of_a_round_silhouette_is_corrected() {
        // An opaque ball: a round silhouette of radius ~16 px, whose LoG zero crossing lies
        // σ²/(2R) ≈ 0.09 px outside it; the rim itself is sharp (attenuation 3/mm).
        let mesh = crate::model::test_meshes::uv_sphere(8.0, 96, 192);
        let pose = Pose::translation(4.0, -3.0, -850.0) * Pose::identity();
        let frame = render_one(&mesh, pose, 3.0, false, 3);
        let prediction = [Prediction {
            component: Component::Femoral,
            mesh: &mesh,
            camera_from_model: pose,
        }];
        let bias = |rim_correction: bool| {
            let q = DetectorParams {
                rim_correction,
                femoral_mu_per_mm: 3.0,
                ..params()
            };
            let set = detect_contours(&frame, &scope(), &q, &prediction).unwrap();
            let d = distances(&set.femoral, &mesh, &pose);
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            eprintln!(
                "rim correction {rim_correction}: {} points, bias {mean:+.4} px",
                d.len()
            );
            mean
        };
        let raw = bias(false);
        assert!(
            raw > 0.05,
            "uncorrected bias {raw:+.4} px should lie outside"
        );
        let corrected = bias(true);
        assert!(corrected.abs() < 0.02, "corrected bias {corrected:+.4} px");
    }

    /// A block of metal at `block` (columns 80–160, rows 80–240 of a 320² linear frame; tissue
    /// 1.0) with an 8-px strip at `strip` on its right, and the unassigned points each
    /// `internal_rise` finds there: a little noise gives the gradient threshold a noise level
    /// to scale from.
    struct BlockWithStrip {
        frame: GrayFrame,
        scope: Fluoroscope,
    }

    impl BlockWithStrip {
        fn new(seed: u64, block: f64, strip: f64) -> Self {
            let (w, h) = (320usize, 320usize);
            let mut rng = Rng::seed_from_u64(seed);
            let frame = linear_frame(w, h, 4000.0, &mut rng, |i, j| {
                let inside = (80..240).contains(&j);
                match i {
                    80..160 if inside => block,
                    160..168 if inside => strip,
                    _ => 1.0,
                }
            });
            let scope = Fluoroscope {
                width_px: w as u32,
                height_px: h as u32,
                ..scope()
            };
            Self { frame, scope }
        }

        /// The points within 2 px of column `x` (away from the block's ends) found with
        /// `internal_rise`.
        fn points_at(&self, internal_rise: f64, x: f64) -> usize {
            let p = DetectorParams {
                internal_rise,
                ..DetectorParams::default()
            };
            detect_contours(&self.frame, &self.scope, &p, &[])
                .unwrap()
                .unassigned
                .iter()
                .filter(|p| (p.pixel.x - x).abs() < 2.0 && (100.0..220.0).contains(&p.pixel.y))
                .count()
        }
    }

    #[test]
    fn an_edge_onto_thinner_metal_is_internal_even_when_the_thin_part_has_no_edge() {
        // A thick block (0.15) with a strip of thin metal (0.47) whose own edge onto tissue is
        // too weak for the metal test.
        let plate = BlockWithStrip::new(7, 0.15, 0.47);
        let on = DetectorParams::default().internal_rise;
        // The block's left side (onto tissue) is kept either way.
        let left = plate.points_at(0.0, 80.0);
        assert!(left > 100 && plate.points_at(on, 80.0) == left);
        // Its right side (onto the thin strip) passes the metal test, and only the rise
        // test finds it internal.
        assert!(
            plate.points_at(0.0, 160.0) > 100,
            "{}",
            plate.points_at(0.0, 160.0)
        );
        assert_eq!(plate.points_at(on, 160.0), 0);
    }

    /// A resected tray's top edge: the platform (0.10) meets metal that passes about half the
    /// tissue level (0.52, the tray's rim seen edge-on; 8 px wide here, so that without a
    /// system blur its two edges give separate crossings), whose own edge onto the tissue
    /// fails the metal test. Beyond the platform's edge the image rises ~1.9×: internal at
    /// the default `internal_rise` (1.7), not at the 2.0 it was.
    #[test]
    fn the_platform_edge_inside_a_rim_seen_edge_on_is_internal() {
        let rim = BlockWithStrip::new(11, 0.10, 0.52);
        assert!(
            rim.points_at(2.0, 160.0) > 100,
            "{}",
            rim.points_at(2.0, 160.0)
        );
        assert_eq!(
            rim.points_at(DetectorParams::default().internal_rise, 160.0),
            0
        );
    }

    /// A plate seen face on whose right side ends in a strip of thinner metal, and its
    /// detection around a prediction moved sideways: the frame's columns are the thick part,
    /// then `strip_px` of the strip at `strip_level`, tissue (1.0) and, from 7 px beyond the
    /// strip, `beyond` (linear units). A little noise scales the threshold.
    struct StripPlate {
        scope: Fluoroscope,
        mesh: TriMesh,
        frame: GrayFrame,
        /// The strip's outer edge (column, pixels).
        x_strip_px: f64,
    }

    impl StripPlate {
        fn new(strip_px: usize, strip_level: f64, beyond: f64) -> Self {
            let scope = Fluoroscope {
                width_px: 320,
                height_px: 320,
                ..scope()
            };
            let mesh = cuboid(Vector3::new(21.4, 38.9, 0.5));
            let sil = Silhouette::render(&mesh, &Self::pose(0.0), &scope).unwrap();
            let (w, h) = (320usize, 320usize);
            let right_edge: Vec<Option<usize>> = (0..h)
                .map(|j| (0..w).rev().find(|&i| sil.is_inside(i, j)))
                .collect();
            let Some(edge_col) = right_edge[h / 2] else {
                panic!("the plate is not in view")
            };
            let mut rng = Rng::seed_from_u64(11);
            let frame = linear_frame(w, h, 3000.0, &mut rng, |i, j| match right_edge[j] {
                Some(e) if sil.is_inside(i, j) && i + strip_px <= e => 0.15,
                Some(_) if sil.is_inside(i, j) => strip_level,
                Some(e) if i >= e + 7 => beyond,
                _ => 1.0,
            });
            Self {
                scope,
                mesh,
                frame,
                x_strip_px: edge_col as f64 + 1.0,
            }
        }

        /// The plate's pose moved sideways by `shift_px` (0.6 mm pixels, 1050/850 magnified).
        fn pose(shift_px: f64) -> Pose {
            let dx_mm = shift_px * 0.6 * 850.0 / 1050.0;
            Pose::from_parts(
                Translation3::new(-17.5 + dx_mm, 0.0, -850.0),
                UnitQuaternion::identity(),
            )
        }

        fn detect(&self, params: &DetectorParams, shift_px: f64) -> ContourSet {
            let prediction = Prediction {
                component: Component::Tibial,
                mesh: &self.mesh,
                camera_from_model: Self::pose(shift_px),
            };
            detect_contours(&self.frame, &self.scope, params, &[prediction]).unwrap()
        }

        /// Points within 1.5 px of column `x` along the plate's middle rows.
        fn near(points: &[ContourPoint], x: f64) -> usize {
            points
                .iter()
                .filter(|p| (p.pixel.x - x).abs() < 1.5 && (110.0..210.0).contains(&p.pixel.y))
                .count()
        }
    }

    /// A faint edge on the predicted boundary is kept by the model's word, and only there.
    #[test]
    fn a_faint_thin_part_on_the_predicted_boundary_is_kept_by_the_guidance() {
        // An 8 px fin of thin metal (0.88: too faint for the metal test at 0.8) and, beyond
        // it, a brighter band (1.35) whose edge shadows the fin's.
        let plate = StripPlate::new(8, 0.88, 1.35);
        let x_fin_px = plate.x_strip_px;
        let near = StripPlate::near;
        let detect = |guided_px: f64, shift_px: f64| {
            let p = DetectorParams {
                metal_ratio: 0.8,
                guided_px,
                ..DetectorParams::default()
            };
            plate.detect(&p, shift_px)
        };
        let off = detect(0.0, 0.0);
        let on = detect(2.0, 0.0);
        // Without the guidance the fin's edge is lost (not metal at 0.8), and the edge where
        // the thick part meets the fin passes the metal test: the outline ends 8 px inside.
        assert_eq!(near(&off.tibial, x_fin_px), 0, "{:?}", off.stats);
        assert!(near(&off.tibial, x_fin_px - 8.0) > 60, "{:?}", off.stats);
        // With it the fin's edge is kept along its length, and the thick part's edge inside
        // it is internal (the fin's edge shadows it).
        assert!(near(&on.tibial, x_fin_px) > 60, "{:?}", on.stats);
        assert_eq!(near(&on.tibial, x_fin_px - 8.0), 0, "{:?}", on.stats);
        assert!(on.stats.guided > 60, "{:?}", on.stats);
        // A prediction 4 px off does not vouch for the edge.
        let shifted = detect(2.0, 4.0);
        assert_eq!(near(&shifted.tibial, x_fin_px), 0, "{:?}", shifted.stats);
    }

    /// A prediction between a silhouette edge and the internal edge just inside it (a tray's
    /// rim seen edge-on) guides both; the outer one is the boundary, the inner one stays
    /// internal.
    #[test]
    fn an_internal_edge_stays_internal_where_the_edge_beyond_it_is_guided_too() {
        // A 4 px strip at half the open level: its outer edge is the silhouette, the edge
        // where the thick part meets it is internal.
        let plate = StripPlate::new(4, 0.5, 1.0);
        let x_rim_px = plate.x_strip_px;
        let near = StripPlate::near;
        let detect = |guided_px: f64| {
            let p = DetectorParams {
                guided_px,
                ..DetectorParams::default()
            };
            // Predicted 1.5 px inside the strip's edge: within 2 px of both edges.
            plate.detect(&p, -1.5)
        };
        for set in [detect(0.0), detect(2.0)] {
            assert!(near(&set.tibial, x_rim_px) > 60, "{:?}", set.stats);
            assert_eq!(near(&set.tibial, x_rim_px - 3.5), 0, "{:?}", set.stats);
        }
    }

    /// A 2 mm plate turned 45° about the image's vertical axis.
    fn tilted_plate() -> (TriMesh, Pose) {
        let mesh = cuboid(Vector3::new(20.0, 15.0, 1.0));
        let pose = Pose::from_parts(
            Translation3::new(2.0, -1.0, -850.0),
            UnitQuaternion::from_euler_angles(0.0, 45f64.to_radians(), 0.2),
        );
        (mesh, pose)
    }

    /// The signed distances of the points detected on the noise-free [`tilted_plate`] of
    /// titanium, predicted at its pose, with `p` (its attenuation and a metal ratio for
    /// titanium set).
    fn tilted_plate_distances(p: DetectorParams) -> Vec<f64> {
        let (mesh, pose) = tilted_plate();
        let mu = crate::synthetic::xray::mu_per_mm::TITANIUM;
        let frame = render_one(&mesh, pose, mu, false, 5);
        let prediction = [Prediction {
            component: Component::Tibial,
            mesh: &mesh,
            camera_from_model: pose,
        }];
        let p = DetectorParams {
            tibial_mu_per_mm: mu,
            metal_ratio: 0.8,
            ..p
        };
        let set = detect_contours(&frame, &scope(), &p, &prediction).unwrap();
        assert!(set.tibial.len() > 100, "{:?}", set.stats);
        distances(&set.tibial, &mesh, &pose)
    }

    #[test]
    fn rim_correction_removes_most_of_the_bias_of_a_thin_tilted_plate() {
        // A 2 mm titanium plate turned 45° about the image's vertical axis: at its left and
        // right ends the path grows from 0 over ~3 px, so the visible edge lies inside.
        let bias = |rim_correction: bool| {
            let d = tilted_plate_distances(DetectorParams {
                rim_correction,
                ..params()
            });
            d.iter().sum::<f64>() / d.len() as f64
        };
        let (off, on) = (bias(false), bias(true));
        eprintln!("tilted plate: bias {off:+.3} px without, {on:+.3} px with the rim correction");
        assert!(off < -0.15, "the plate's rims should be seen inside: {off}");
        assert!(on.abs() < 0.5 * off.abs(), "{on} vs {off}");
    }

    #[test]
    fn the_profile_fit_locates_a_tilted_plate_better_and_a_noisy_box_as_well() {
        // The thin tilted titanium plate, noise-free: the rim the zero crossing's correction
        // models only through its offset.
        // The two locators alone, without the refit along the edge that follows either.
        let plate = |profile_fit: bool| {
            tilted_plate_distances(DetectorParams {
                profile_fit,
                along_edge_px: 0.0,
                ..params()
            })
        };
        let (zero_crossing, fitted) = (plate(false), plate(true));
        let mean = |d: &[f64]| d.iter().sum::<f64>() / d.len() as f64;
        eprintln!(
            "tilted plate: zero crossing bias {:+.3} RMS {:.3} px; fit bias {:+.3} RMS {:.3} px",
            mean(&zero_crossing),
            rms(&zero_crossing),
            mean(&fitted),
            rms(&fitted)
        );
        assert_eq!(
            zero_crossing.len(),
            fitted.len(),
            "the fit moves points, never drops them"
        );
        assert!(
            mean(&fitted).abs() < 0.05,
            "fit bias {:+.3} px",
            mean(&fitted)
        );
        assert!(rms(&fitted) < rms(&zero_crossing));
        // The metal box at the default dose: a sharp step, which the zero crossing already
        // locates without bias; the fit's noise is no smaller (measured 0.140 against 0.136 px).
        let boxed = |profile_fit: bool| {
            noisy_box_distances(DetectorParams {
                profile_fit,
                along_edge_px: 0.0,
                ..params()
            })
        };
        let (zero_crossing, fitted) = (boxed(false), boxed(true));
        eprintln!(
            "noisy box: zero crossing RMS {:.3} px, fit {:.3} px",
            rms(&zero_crossing),
            rms(&fitted)
        );
        assert!(rms(&fitted) < 1.05 * rms(&zero_crossing));
    }

    /// The background preparation (two threads taking the starts in turn) gives, in the
    /// order asked, what preparing each start on its own thread gives.
    #[test]
    fn background_preparation_keeps_the_order_of_the_starts() {
        let (mesh, pose) = tilted_plate();
        let p = DetectorParams {
            tibial_mu_per_mm: crate::synthetic::xray::mu_per_mm::TITANIUM,
            ..params()
        };
        // Five starts (more than the threads), each a different in-plane position.
        let poses: Vec<Pose> = (0..5)
            .map(|i| {
                let shift_px = Vector2::new(12.0 * f64::from(i), -7.0 * f64::from(i));
                let centroid = pose * mesh.volume_centroid();
                crate::registration::frame::shifted_in_plane(&pose, &centroid, &shift_px, &scope())
            })
            .collect();
        let predictions: Vec<Prediction> = poses
            .iter()
            .map(|&camera_from_model| Prediction {
                component: Component::Tibial,
                mesh: &mesh,
                camera_from_model,
            })
            .collect();
        let background = prepare_predictions_in_background(&predictions, &scope(), &p);
        let own = prepare_predictions(&predictions, &scope(), &p);
        assert_eq!(background.len(), 5);
        for (i, (b, o)) in background.iter().zip(&own).enumerate() {
            let (b, o) = (b.as_ref().unwrap(), o.as_ref().unwrap());
            assert!(b.is_for(Component::Tibial, &poses[i], &p), "start {i}");
            assert_eq!(b.bbox_px, o.bbox_px, "start {i}");
            assert_eq!(b.boundary.points, o.boundary.points, "start {i}");
            assert_eq!(b.band, o.band, "start {i}");
        }
        assert!(prepare_predictions_in_background(&[], &scope(), &p).is_empty());
    }

    /// A preparation moved by a whole-pixel shift stands in for preparing the moved pose: the
    /// same points, the same rim correction; and it is refused where the frame's border cuts
    /// the band.
    #[test]
    fn a_translated_preparation_detects_what_a_fresh_one_does() {
        // A tilted titanium plate: its outline spans ±7 mm in depth and its rim offsets
        // are large, so what changes with the view direction shows.
        let (mesh, pose) = tilted_plate();
        let shift = [14, -9];
        let shift_px = Vector2::new(f64::from(shift[0]), f64::from(shift[1]));
        let centroid = pose * mesh.volume_centroid();
        let moved =
            crate::registration::frame::shifted_in_plane(&pose, &centroid, &shift_px, &scope());
        let mu = crate::synthetic::xray::mu_per_mm::TITANIUM;
        let frame = render_one(&mesh, moved, mu, true, 7);
        let p = DetectorParams {
            tibial_mu_per_mm: mu,
            metal_ratio: 0.8,
            ..params()
        };
        let prepare = |pose: Pose| {
            let prediction = Prediction {
                component: Component::Tibial,
                mesh: &mesh,
                camera_from_model: pose,
            };
            PreparedPrediction::new(&prediction, &scope(), &p).unwrap()
        };
        let fresh = prepare(moved);
        let translated = prepare(pose).translated(moved, shift, &scope()).unwrap();
        assert!(translated.is_for(Component::Tibial, &moved, &p));
        // The outlines agree to a fraction of a pixel, across them (their points sample
        // each outline at other places along it).
        let apart = fresh
            .boundary
            .points
            .iter()
            .filter_map(|q| {
                let k = translated.boundary.nearest_index(q)?;
                let n = translated.boundary_normals[k];
                Some((q - translated.boundary.points[k]).dot(&n).abs())
            })
            .fold(0.0, f64::max);
        assert!(apart < 0.3, "outlines {apart:.2} px apart");
        let a = detect_contours_prepared(&frame, &scope(), &p, &[&fresh]).unwrap();
        let b = detect_contours_prepared(&frame, &scope(), &p, &[&translated]).unwrap();
        assert!(a.tibial.len() > 100, "{:?}", a.stats);
        let (na, nb) = (a.tibial.len() as f64, b.tibial.len() as f64);
        assert!((na - nb).abs() <= 0.02 * na, "{na} vs {nb} points");
        let mean = |set: &ContourSet| {
            let d = distances(&set.tibial, &mesh, &moved);
            d.iter().sum::<f64>() / d.len() as f64
        };
        let (bias_fresh, bias_translated) = (mean(&a), mean(&b));
        eprintln!(
            "{na} / {nb} points, bias {bias_fresh:+.3} / {bias_translated:+.3} px, outlines {apart:.2} px apart"
        );
        assert!(
            (bias_fresh - bias_translated).abs() < 0.03,
            "bias {bias_fresh:+.3} px fresh, {bias_translated:+.3} px translated"
        );
        // Moved up to the border, the band would be cut: no stand-in.
        assert!(
            prepare(pose)
                .translated(moved, [0, -230], &scope())
                .is_none()
        );
    }
}
