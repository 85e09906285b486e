//! 2-D/3-D registration of one implant component (Sec. II-D).
//!
//! * [`distance_map`]: the precomputed signed distance map (Sec. II-D1);
//! * [`ray_search`]: `d_i`, the signed minimum distance along each back-projected ray (Eq. 2);
//! * [`cost`]: `E` and `RMSD` (Eq. 1, 3) with the envelope-theorem Jacobian;
//! * [`lm`]: Levenberg–Marquardt over 6 DOF ("conventional", Step 1);
//! * [`crate::depth`]: depth refinement (Step 2), after which LM runs once more;
//! * [`simplex_sa`]: the downhill-simplex/simulated-annealing baseline of Table I.

pub mod cost;
pub mod distance_map;
pub mod frame;
pub mod geometry;
pub mod lm;
pub mod ray_search;
pub mod silhouette_aid;
pub mod simplex_sa;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::depth::{
    DepthOutcome, DepthParams, MirrorPrior, Replacement, near_mirror_fits_of, prior_choice,
    refine_depth, refine_depth_around_start, refine_depth_from, refine_depth_with_fits,
};
use crate::parallel::joined;
use crate::pose::Pose;
use cost::{Evaluation, Hints, RayCost};
use lm::{LmParams, Robust};
use simplex_sa::SimplexSaParams;

/// Optimisation method (the three of Table I).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Levenberg–Marquardt over all 6 DOF (Sec. II-D1).
    Conventional,
    /// LM, then depth refinement, then LM again (Sec. II-D2).
    Proposed,
    /// Downhill simplex modified by simulated annealing.
    #[value(name = "simplex_sa", alias = "simplex-sa")]
    SimplexSa,
}

impl Method {
    /// Name used in tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Method::Conventional => "conventional",
            Method::Proposed => "proposed",
            Method::SimplexSa => "simplex_sa",
        }
    }
}

/// Everything that controls one registration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegistrationParams {
    /// Levenberg–Marquardt settings.
    pub lm: LmParams,
    /// Depth refinement settings.
    pub depth: DepthParams,
    /// Simplex–annealing settings.
    pub simplex_sa: SimplexSaParams,
    /// Fewest contour points accepted (6 DOF need at least 6).
    pub min_points: usize,
    /// Largest final RMSD (mm) accepted as a match; above it the contours do not fit the model.
    pub max_rmsd_mm: f64,
    /// With robust weights, the smallest fraction of points that must remain inliers.
    pub min_inlier_fraction: f64,
    /// Restarts from mirror poses and out-of-plane rotations of a suspect fit.
    pub restarts: RestartParams,
    /// Expected RMS noise of the contour points, in mm at the model (e.g. pixel quantisation
    /// `pitch/√12` scaled by depth/principal distance: about 0.07 mm for pixel-level contours
    /// in the paper's geometry). Sets what RMSD counts as a fit.
    pub contour_noise_mm: f64,
}

impl Default for RegistrationParams {
    fn default() -> Self {
        Self {
            lm: LmParams::default(),
            depth: DepthParams::default(),
            simplex_sa: SimplexSaParams::default(),
            min_points: 6,
            max_rmsd_mm: 1.0,
            min_inlier_fraction: 0.5,
            restarts: RestartParams::default(),
            contour_noise_mm: 0.07,
        }
    }
}

/// How near a mirror pose must be for the tracking settings to try it before the depth
/// curve (deg; [`DepthParams::mirror_max_deg`]). On the synthetic chair rise the tibial tray's
/// near mirror lies 0.3–2° from the fit and the femoral component's 7–9°, where it fits 15
/// times worse: 6° tries the one and spares the other.
pub const TRACKING_MIRROR_MAX_DEG: f64 = 6.0;

impl RegistrationParams {
    /// Settings for frame-to-frame tracking from the previous frame's pose: LM without its
    /// coarse stage or global confirmation ([`LmParams::tracking`]), no restarts, the near
    /// mirror pose tried before the depth curve ([`TRACKING_MIRROR_MAX_DEG`]), and the curve
    /// sampled on at most 500 rays.
    pub fn tracking() -> Self {
        let d = Self::default();
        Self {
            lm: LmParams::tracking(),
            restarts: RestartParams {
                max_rounds: 0,
                ..d.restarts
            },
            depth: DepthParams {
                max_rays: Some(500),
                mirror_max_deg: Some(TRACKING_MIRROR_MAX_DEG),
                ..d.depth
            },
            ..d
        }
    }
}

/// Restarts against false minima.
///
/// Lateral views leave the rotations about the two image-plane axes (varus–valgus and
/// internal–external rotation) poorly constrained for near-symmetric components: a start
/// 10° off can settle where the condyle outlines overlap wrongly, with an RMSD of 0.5–2 mm
/// instead of the contour noise. The paper notes such "false poses" from large initial errors
/// (Sec. IV) and corrected them by hand; here the fit is restarted from rotations about those
/// axes and the lowest RMSD kept.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RestartParams {
    /// Restart when the RMSD exceeds this multiple of the expected floor
    /// `sqrt(contour_noise² + map_error²)`.
    pub rmsd_factor: f64,
    /// …or when the 99th percentile of |d_i| exceeds `p99_factor·contour_noise + 0.1 mm`:
    /// a false minimum leaves a stretch of contour unmatched, which raises the tail first.
    pub p99_factor: f64,
    /// Rotation of the restart candidates about the image-plane axes (deg).
    pub rotation_deg: f64,
    /// Coarse-stage RMSD (mm, silhouette-aided, depth held) beyond which the fit is taken as
    /// lost, so coarse stages also run from the start pose's mirrors and in-plane shifts.
    pub gross_rmsd_mm: f64,
    /// In-plane shift of those restarts (mm).
    pub translation_mm: f64,
    /// Best coarse candidates finished per round.
    pub finish_per_round: usize,
    /// Rounds of candidates for a suspect fine fit (mirrors and rotations, then wider rotations).
    pub max_rounds: usize,
}

impl Default for RestartParams {
    fn default() -> Self {
        Self {
            rmsd_factor: 1.25,
            p99_factor: 2.5,
            rotation_deg: 8.0,
            gross_rmsd_mm: 0.35,
            translation_mm: 6.0,
            finish_per_round: 2,
            max_rounds: 2,
        }
    }
}

/// Residual left by the distance map's interpolation at a perfect fit (mm, RMS).
const MAP_ERROR_MM: f64 = 0.015;
/// Tail allowance for the 99th percentile (mm): at sharp implant edges the 0.25 mm map
/// overestimates grazing distances by up to about 0.1 mm even at the true pose.
const P99_SLACK_MM: f64 = 0.1;

impl RegistrationParams {
    /// Checks the settings whose bad values would make a solve meaningless or endless.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{name} = {v} must be finite and positive"))
            }
        };
        let d = &self.depth;
        positive("depth.step_mm", d.step_mm)?;
        positive("depth.max_offset_mm", d.max_offset_mm)?;
        if !(d.widen_factor.is_finite() && d.widen_factor >= 1.0) {
            return Err(format!(
                "depth.widen_factor = {} must be at least 1",
                d.widen_factor
            ));
        }
        if !(2..=8).contains(&d.order) {
            return Err(format!("depth.order = {} must lie in 2..=8", d.order));
        }
        let l = &self.lm;
        positive("lm.min_focus_distance_mm", l.min_focus_distance_mm)?;
        positive("lm.max_step_mm", l.max_step_mm)?;
        positive("lm.max_step_rad", l.max_step_rad)?;
        positive("max_rmsd_mm", self.max_rmsd_mm)?;
        if !(self.contour_noise_mm.is_finite() && self.contour_noise_mm >= 0.0) {
            return Err(format!(
                "contour_noise_mm = {} must be finite and non-negative",
                self.contour_noise_mm
            ));
        }
        Ok(())
    }

    /// Whether a fit leaves more misfit than contour noise explains (see [`RestartParams`]).
    pub fn fit_is_suspect(&self, ev: &Evaluation) -> bool {
        self.fit_is_suspect_weighted(ev, &[])
    }

    /// The RMSD a fit at the true pose leaves (mm): the contour noise and the distance map's
    /// interpolation error together.
    fn fit_floor_mm(&self) -> f64 {
        let noise = self.contour_noise_mm.max(0.0);
        (noise * noise + MAP_ERROR_MM * MAP_ERROR_MM).sqrt()
    }

    /// [`Self::fit_is_suspect`] over the points the robust `weights` keep as inliers
    /// (weight ≥ 0.5; all points when `weights` is empty or all ones): a robust fit has set
    /// its outliers aside, and judging it by them would send every fit with a few spurious
    /// contour points through the restarts to the iteration limit.
    pub fn fit_is_suspect_weighted(&self, ev: &Evaluation, weights: &[f64]) -> bool {
        let noise = self.contour_noise_mm.max(0.0);
        let floor = self.fit_floor_mm();
        let inlier = |i: usize| weights.get(i).copied().unwrap_or(1.0) >= 0.5;
        let mut a: Vec<f64> = ev
            .residuals
            .iter()
            .enumerate()
            .filter(|&(i, _)| inlier(i))
            .map(|(_, r)| r.abs())
            .collect();
        let rmsd = if weights.is_empty() {
            ev.rmsd_mm()
        } else {
            inlier_rmsd(ev, weights)
        };
        if rmsd > self.restarts.rmsd_factor * floor {
            return true;
        }
        if a.is_empty() {
            return false;
        }
        a.sort_by(f64::total_cmp);
        a[(a.len() * 99 / 100).min(a.len() - 1)] > self.restarts.p99_factor * noise + P99_SLACK_MM
    }
}

/// A finished registration.
#[derive(Debug, Clone)]
pub struct Registration {
    /// Final pose, `camera_from_model`.
    pub pose: Pose,
    /// The pose after the first LM (before depth refinement): the "conventional" estimate.
    pub conventional_pose: Pose,
    /// Final RMSD (Eq. 3), mm, over all points.
    pub rmsd_mm: f64,
    /// RMSD over the points the robust weights keep (equals `rmsd_mm` without robust weights).
    pub inlier_rmsd_mm: f64,
    /// Fraction of points with weight ≥ 0.5.
    pub inlier_fraction: f64,
    /// Optimiser iterations in total.
    pub iterations: usize,
    /// Cost evaluations in total.
    pub evaluations: usize,
    /// Whether the last optimiser ended at a stationary point.
    pub converged: bool,
    /// Why the last LM stopped (`None` for the simplex baseline).
    pub termination: Option<lm::Termination>,
    /// Depth refinement details (proposed method only).
    pub depth: Option<DepthOutcome>,
    /// Final evaluation (residuals and ray minimisers) for warm starts and display.
    pub evaluation: Evaluation,
}

/// Why a registration gave no usable pose.
#[derive(Debug, thiserror::Error)]
pub enum RegistrationError {
    /// Too few contour points to constrain 6 DOF.
    #[error("{found} contour points; at least {needed} are needed to register 6 DOF")]
    TooFewPoints {
        /// Points given.
        found: usize,
        /// Points needed.
        needed: usize,
    },
    /// The start pose is not a finite rigid motion (NaN or infinite numbers, or a rotation
    /// that is not a unit quaternion); nothing was optimised.
    #[error("invalid start pose: {reason}")]
    InvalidStart {
        /// What is wrong with it.
        reason: String,
    },
    /// A contour point is not a finite image position, or the settings are out of range;
    /// nothing was optimised.
    #[error("invalid input: {reason}")]
    InvalidInput {
        /// What is wrong.
        reason: String,
    },
    /// The optimiser did not reach an acceptable fit; the last pose is kept for diagnosis only.
    #[error("registration did not converge: {reason}")]
    NotConverged {
        /// What went wrong.
        reason: String,
        /// The state it ended in (do not use its pose as a result).
        registration: Box<Registration>,
    },
}

/// Registers one component from `start` with `method`.
///
/// Returns `Err(NotConverged)` rather than a silently bad pose when the optimiser stops at a
/// limit, or the fit leaves the contours far from the model (RMSD above `max_rmsd_mm`, or too
/// few robust inliers).
pub fn register(
    cost: &mut RayCost<'_>,
    start: &Pose,
    method: Method,
    params: &RegistrationParams,
) -> Result<Registration, RegistrationError> {
    register_warm(cost, start, Hints::Global, method, params)
}

/// As [`register`], with ray-search hints for the first evaluation (e.g. the previous frame's
/// minimisers when tracking).
pub fn register_warm(
    cost: &mut RayCost<'_>,
    start: &Pose,
    hints: Hints<'_>,
    method: Method,
    params: &RegistrationParams,
) -> Result<Registration, RegistrationError> {
    // A non-finite start would otherwise reach `mirror_candidates`, whose rotation projection
    // never terminates on NaN.
    if !pose_is_finite(start) {
        let (t, q) = (start.translation.vector, start.rotation.coords);
        return Err(RegistrationError::InvalidStart {
            reason: format!(
                "the start pose is not a finite rigid motion (translation [{}, {}, {}] mm, rotation quaternion [{}, {}, {}, {}])",
                t.x, t.y, t.z, q.x, q.y, q.z, q.w
            ),
        });
    }
    if let Some(i) = cost
        .directions()
        .iter()
        .position(|d| !d.iter().all(|x| x.is_finite()))
    {
        return Err(RegistrationError::InvalidInput {
            reason: format!("contour point {i} is not a finite image position"),
        });
    }
    params
        .validate()
        .map_err(|reason| RegistrationError::InvalidInput { reason })?;
    if cost.len() < params.min_points.max(6) {
        return Err(RegistrationError::TooFewPoints {
            found: cost.len(),
            needed: params.min_points.max(6),
        });
    }
    let registration = match method {
        Method::Conventional => {
            let out = lm_with_restarts(cost, start, hints, params, true);
            Registration {
                pose: out.pose,
                conventional_pose: out.pose,
                rmsd_mm: out.rmsd_mm,
                inlier_rmsd_mm: inlier_rmsd(&out.evaluation, &out.weights),
                inlier_fraction: inlier_fraction(&out.weights),
                iterations: out.iterations,
                evaluations: out.evaluations,
                converged: out.converged(),
                termination: Some(out.termination),
                depth: None,
                evaluation: out.evaluation,
            }
        }
        Method::Proposed => {
            // The LM after depth refinement confirms the minimisers globally; the first need not.
            let first = lm_with_restarts(cost, start, hints, params, false);
            refined_after(
                cost,
                &first.pose,
                &first.evaluation.lambdas,
                first.iterations,
                first.evaluations,
                params,
                None,
            )
        }
        Method::SimplexSa => {
            let out = simplex_sa::solve(cost, start, &params.simplex_sa);
            let ones = vec![1.0; out.evaluation.residuals.len()];
            Registration {
                pose: out.pose,
                conventional_pose: out.pose,
                rmsd_mm: out.rmsd_mm,
                inlier_rmsd_mm: inlier_rmsd(&out.evaluation, &ones),
                inlier_fraction: 1.0,
                iterations: out.iterations,
                evaluations: out.evaluations,
                converged: out.converged,
                termination: None,
                depth: None,
                evaluation: out.evaluation,
            }
        }
    };
    accept(registration, method, params)
}

/// Depth refinement (Sec. II-D2) and the final LM from a conventional fit, then the same
/// acceptance as [`register`]: `register(.., Method::Proposed, ..)` is a conventional fit
/// followed by this. The streaming tracker runs the two halves in separate stages, so the
/// conventional pose is published (and recorded) before the refinement.
///
/// `lambdas` are the conventional fit's ray minimisers (hints for the depth samples);
/// `conventional_iterations`/`_evaluations` are carried into the totals; `prior` chooses
/// between the fit and a mirror pose that fits as well ([`MirrorPrior`]).
pub fn refine_registration(
    cost: &mut RayCost<'_>,
    conventional_pose: &Pose,
    lambdas: &[[f64; 2]],
    conventional_iterations: usize,
    conventional_evaluations: usize,
    params: &RegistrationParams,
    prior: Option<&MirrorPrior<'_>>,
) -> Result<Registration, RegistrationError> {
    if !pose_is_finite(conventional_pose) {
        return Err(RegistrationError::InvalidStart {
            reason: "the conventional pose is not a finite rigid motion".into(),
        });
    }
    params
        .validate()
        .map_err(|reason| RegistrationError::InvalidInput { reason })?;
    if cost.len() < params.min_points.max(6) {
        return Err(RegistrationError::TooFewPoints {
            found: cost.len(),
            needed: params.min_points.max(6),
        });
    }
    let registration = refined_after(
        cost,
        conventional_pose,
        lambdas,
        conventional_iterations,
        conventional_evaluations,
        params,
        prior,
    );
    accept(registration, Method::Proposed, params)
}

/// Eq. (4) depth refinement along F→G from `pose`, then LM once more (Sec. II-D2); `prior`
/// chooses between near minima the image cannot tell apart ([`MirrorPrior`]).
///
/// The refinement runs without the prior first, and its result stands unless the prior finds
/// it implausible (by more than its gain; nothing could replace a plausible one): then the
/// prior's second look ([`prior_choice`]) may replace it. The first refinement's curve is
/// sampled around `pose` before the near mirror fits are made, beside them, and made again
/// only where they replace `pose` on the image ([`refine_depth_around_start`]). The look
/// starts from `pose` and its near mirror fits, not from the first result, so it runs beside
/// the first refinement,
/// on the core the other component's chain has usually left idle by then, instead of after
/// it: its LM runs only where the prior finds `pose` itself implausible, which on the
/// synthetic chair rise is exactly where it finds the first result so (14 of 560 tibial
/// frames, 10–18 ms each). A tracker's prior may wait for the partner component's pose of the
/// frame; that wait now also overlaps the first refinement. The result is the same, to the
/// bit, as running the two one after the other.
fn refined_after(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    iterations: usize,
    evaluations: usize,
    params: &RegistrationParams,
    prior: Option<&MirrorPrior<'_>>,
) -> Registration {
    let Some(prior) = prior else {
        return curve_then_lm(cost, pose, lambdas, iterations, evaluations, params, None);
    };
    let mut own = cost.clone();
    let (speculative, fits, found) = std::thread::scope(|s| {
        // The curve around the start and the LM after it, before the near mirror fits are
        // known, beside them: they replace the start on the image only rarely (then the
        // refinement is made again below), and until now they came first, 5–9 ms on most
        // tibial frames of the synthetic chair rise.
        let speculative = s.spawn(move || {
            let depth =
                refine_depth_around_start(&mut own, pose, lambdas, &params.depth, &params.lm);
            lm_after_depth(&mut own, pose, depth, iterations, evaluations, params)
        });
        let fits = near_mirror_fits_of(cost, pose, lambdas, &params.depth, &params.lm);
        let found = prior_choice(
            cost,
            pose,
            lambdas,
            &params.depth,
            &params.lm,
            prior,
            fits.as_ref(),
        );
        (joined(speculative), fits, found)
    });
    let first = match fits {
        Some(f) if f.replace_start(&params.depth) => {
            let depth =
                refine_depth_with_fits(cost, pose, lambdas, &params.depth, &params.lm, Some(f));
            lm_after_depth(cost, pose, depth, iterations, evaluations, params)
        }
        Some(f) => {
            let mut r = speculative;
            if let Some(d) = r.depth.as_mut() {
                r.evaluations += d.attach_fits(f);
            }
            r
        }
        None => speculative,
    };
    let deviation_mm = (prior.deviation_mm)(&first.pose);
    if deviation_mm.is_none_or(|d| d.abs() <= prior.min_gain_mm) {
        return first;
    }
    tracing::debug!(
        deviation_mm,
        replaced = found.better.is_some(),
        "refined pose implausible to the prior: the second look's result taken"
    );
    let evaluations = first.evaluations + found.evaluations;
    match found.better {
        Some(chosen) => curve_then_lm(
            cost,
            pose,
            lambdas,
            iterations,
            evaluations,
            params,
            Some(chosen),
        ),
        None => Registration {
            evaluations,
            ..first
        },
    }
}

/// Eq. (4) depth refinement along F→G from `pose` (or around `chosen`, a fit taken instead of
/// it), then LM once more (Sec. II-D2).
fn curve_then_lm(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    iterations: usize,
    evaluations: usize,
    params: &RegistrationParams,
    chosen: Option<Replacement>,
) -> Registration {
    let depth = match chosen {
        Some(c) => refine_depth_from(cost, pose, lambdas, &params.depth, &params.lm, c),
        None => refine_depth(cost, pose, lambdas, &params.depth, &params.lm),
    };
    lm_after_depth(cost, pose, depth, iterations, evaluations, params)
}

/// LM once more from the refined depth (Sec. II-D2).
fn lm_after_depth(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    depth: DepthOutcome,
    iterations: usize,
    evaluations: usize,
    params: &RegistrationParams,
) -> Registration {
    let second = lm::solve(
        cost,
        &depth.pose,
        Hints::From(&depth.lambdas),
        &fine_only(&params.lm),
    );
    Registration {
        pose: second.pose,
        conventional_pose: *pose,
        rmsd_mm: second.rmsd_mm,
        inlier_rmsd_mm: inlier_rmsd(&second.evaluation, &second.weights),
        inlier_fraction: inlier_fraction(&second.weights),
        iterations: iterations + second.iterations,
        evaluations: evaluations + depth.evaluations + second.evaluations,
        converged: second.converged(),
        termination: Some(second.termination),
        depth: Some(depth),
        evaluation: second.evaluation,
    }
}

/// A result that stopped at a limit or does not fit is an error carrying its state, never a
/// pose.
fn accept(
    registration: Registration,
    method: Method,
    params: &RegistrationParams,
) -> Result<Registration, RegistrationError> {
    let robust = params.lm.robust != Robust::None && method != Method::SimplexSa;
    let fit_rmsd = if robust {
        registration.inlier_rmsd_mm
    } else {
        registration.rmsd_mm
    };
    let reason = if !registration.converged && method != Method::SimplexSa {
        let why = match registration.termination {
            Some(lm::Termination::Singular) => {
                "the contours do not constrain all six DOF (singular normal equations)"
            }
            Some(lm::Termination::AtBound) => {
                "the fit is held at a limit (too near the focus, or beyond the travel a fine stage allows)"
            }
            _ => "the optimiser stopped at its iteration limit",
        };
        Some(format!(
            "{why} ({} iterations, RMSD {:.3} mm)",
            registration.iterations, registration.rmsd_mm
        ))
    } else if !fit_rmsd.is_finite() || fit_rmsd > params.max_rmsd_mm {
        Some(format!(
            "RMSD {fit_rmsd:.3} mm exceeds the acceptance limit {:.3} mm: the contours do not match the model at any nearby pose",
            params.max_rmsd_mm
        ))
    } else if robust && registration.inlier_fraction < params.min_inlier_fraction {
        Some(format!(
            "only {:.0} % of the contour points fit the model (at least {:.0} % required)",
            100.0 * registration.inlier_fraction,
            100.0 * params.min_inlier_fraction
        ))
    } else {
        None
    };
    match reason {
        Some(reason) => Err(RegistrationError::NotConverged {
            reason,
            registration: Box::new(registration),
        }),
        None => Ok(registration),
    }
}

/// LM settings without the coarse stage.
fn fine_only(p: &LmParams) -> LmParams {
    LmParams {
        lock_depth_first: false,
        silhouette_aid: false,
        stop_after_coarse: false,
        max_travel_mm: Some(FINE_STAGE_TRAVEL_MM),
        ..*p
    }
}

/// Farthest a fine stage may move the model (mm): ample for the depth a coarse stage leaves
/// open, far short of the drift of a fine stage started from a false coarse fit.
const FINE_STAGE_TRAVEL_MM: f64 = 25.0;

/// Contour points used in the coarse stage: the silhouette is already well sampled by a few
/// hundred, and the stage only has to reach the right basin.
const COARSE_STAGE_POINTS: usize = 400;

/// The coarse stage (Sec. "coarse stage" of [`lm::solve`]) on a subset of the rays.
fn coarse_stage(sub: &mut RayCost<'_>, start: &Pose, params: &LmParams) -> lm::LmOutcome {
    lm::solve(
        sub,
        start,
        Hints::Global,
        &LmParams {
            stop_after_coarse: true,
            final_global_check: false,
            ..*params
        },
    )
}

/// From a coarse fit to the final fit on all rays: with the silhouette aid, first free the
/// depth while still scoring crossing rays by their depth in the silhouette (released
/// straight into Eq. (1) from a poor coarse fit, the thin-shell bias of the residual walks the
/// model towards the focus), then Eq. (1) alone.
fn finish_stages(
    cost: &mut RayCost<'_>,
    sub: &mut RayCost<'_>,
    coarse: &lm::LmOutcome,
    params: &LmParams,
) -> lm::LmOutcome {
    let (mid_pose, mid_iterations, mid_evaluations) =
        if params.silhouette_aid && sub.has_silhouette_aid() {
            let mid = lm::solve(
                sub,
                &coarse.pose,
                Hints::Global,
                &LmParams {
                    lock_depth_first: false,
                    stop_after_coarse: true,
                    final_global_check: false,
                    ..*params
                },
            );
            (mid.pose, mid.iterations, mid.evaluations)
        } else {
            (coarse.pose, 0, 0)
        };
    let mut fine = lm::solve(cost, &mid_pose, Hints::Global, &fine_only(params));
    tracing::debug!(
        coarse_rmsd_mm = coarse.rmsd_mm,
        coarse_iterations = coarse.iterations,
        mid_iterations,
        fine_rmsd_mm = fine.rmsd_mm,
        fine_iterations = fine.iterations,
        "staged lm"
    );
    // The coarse stage's work is counted by the caller, which may run several.
    fine.iterations += mid_iterations;
    fine.evaluations += mid_evaluations;
    fine
}

/// A pose that fits a registration's contours about as well as the registration itself:
/// the near-mirror ambiguity of a single view ([`mirror_candidates`]), which the image alone
/// cannot settle. On the real JTML frames the tibial tray's mirror lies 31–33° away (mostly
/// about the camera's x axis) and, with plain least squares, fits within 2–8 %; which of the
/// two a fit from a start 2° off ends in depends on details of the contours.
#[derive(Debug, Clone, Serialize)]
pub struct MirrorAmbiguity {
    /// The fit from the mirror pose.
    #[serde(skip)]
    pub pose: Pose,
    /// Its RMSD (mm; over the robust inliers when the registration was robust).
    pub rmsd_mm: f64,
    /// The registration's RMSD, measured the same way (mm).
    pub registered_rmsd_mm: f64,
    /// Rotation between the two (deg).
    pub angle_deg: f64,
    /// Distance between the two centroids (mm).
    pub centroid_distance_mm: f64,
}

/// A mirror fit within this fraction of the registration's RMSD (floored at the contour
/// noise, [`RegistrationParams::contour_noise_mm`]) counts as fitting about as well.
pub const MIRROR_AMBIGUITY_MARGIN: f64 = 0.1;

/// Fits farther than this from the registration (deg) are another minimum, not the same one
/// reached again.
const MIRROR_AMBIGUITY_MIN_DEG: f64 = 1.0;

/// Looks for a [`MirrorAmbiguity`] of `registration` on the contours of `cost`: runs LM
/// from each mirror pose of the registration and reports the best converged fit that is
/// another minimum and fits about as well ([`MIRROR_AMBIGUITY_MARGIN`]). `None` when every
/// mirror fit is clearly worse, stops at a limit, or falls back into the registration's own
/// minimum. Costs an LM per mirror pose (three): for single frames, not tracking.
pub fn mirror_ambiguity(
    cost: &mut RayCost<'_>,
    registration: &Registration,
    params: &RegistrationParams,
) -> Option<MirrorAmbiguity> {
    let robust = params.lm.robust != Robust::None;
    let own = if robust {
        registration.inlier_rmsd_mm
    } else {
        registration.rmsd_mm
    };
    let limit = own.max(params.fit_floor_mm()) * (1.0 + MIRROR_AMBIGUITY_MARGIN);
    // LM alone from each mirror: a coarse stage from there re-centres the silhouette and
    // walks back into the registration's own minimum (measured on the built-in tray, views
    // 0 and 7 of the lateral sweep), as the depth stage's mirror restart found too.
    let lm = fine_only(&params.lm);
    let centroid = cost.map().centroid_model();
    let own_centroid = registration.pose * centroid;
    mirror_candidates(&registration.pose, &centroid)
        .iter()
        .map(|m| lm::solve(cost, m, Hints::Global, &lm))
        .filter(|out| out.converged())
        .filter_map(|out| {
            let rmsd_mm = fit_score(&out, robust);
            let angle_deg = out
                .pose
                .rotation
                .angle_to(&registration.pose.rotation)
                .to_degrees();
            tracing::debug!(
                angle_deg,
                rmsd_mm,
                own_mm = own,
                limit_mm = limit,
                "mirror fit"
            );
            (angle_deg > MIRROR_AMBIGUITY_MIN_DEG && rmsd_mm <= limit).then(|| MirrorAmbiguity {
                rmsd_mm,
                registered_rmsd_mm: own,
                angle_deg,
                centroid_distance_mm: (out.pose * centroid - own_centroid).norm(),
                pose: out.pose,
            })
        })
        .min_by(|a, b| a.rmsd_mm.total_cmp(&b.rmsd_mm))
}

/// The mirror poses of `pose` that a single view cannot tell apart from it for a model that
/// is nearly mirror-symmetric about a plane through its origin normal to a model axis.
///
/// Reflecting the model through the plane normal to the line of sight leaves its (orthographic)
/// silhouette unchanged, and so does the model's own mirror symmetry; together they make the
/// proper rotation `F_u · R · M_a` (`F_u` the reflection along the focus→centroid direction
/// `u`, `M_a` the model reflection along axis `a`) a near-duplicate of `R`, told apart only by
/// perspective. Lateral views of a tibial tray tilted a few degrees are the typical case.
pub fn mirror_candidates(pose: &Pose, centroid_model: &nalgebra::Point3<f64>) -> Vec<Pose> {
    // `Rotation3::from_matrix` iterates until convergence, which NaN never reaches.
    if !pose_is_finite(pose) || !centroid_model.iter().all(|x| x.is_finite()) {
        return Vec::new();
    }
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let c_cam = pose * centroid_model;
    let r_mm = c_cam.coords.norm();
    if r_mm.is_nan() || r_mm <= 1e-9 {
        return Vec::new();
    }
    let u = c_cam.coords.normalize();
    let f_u = nalgebra::Matrix3::identity() - 2.0 * u * u.transpose();
    (0..3)
        .filter_map(|a| {
            let mut m = nalgebra::Matrix3::identity();
            m[(a, a)] = -1.0;
            let r2 = nalgebra::Rotation3::from_matrix_eps(
                &(f_u * r * m),
                1e-12,
                100,
                nalgebra::Rotation3::identity(),
            );
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r2);
            let t = c_cam.coords - q * centroid_model.coords;
            t.iter()
                .all(|x| x.is_finite())
                .then(|| Pose::from_parts(t.into(), q))
        })
        .collect()
}

/// `fit` with its minimisers confirmed by a (sparse) global search, re-solved if that found
/// better ones. The outcome's iteration and evaluation counts are the new work only.
fn confirmed(cost: &mut RayCost<'_>, fit: lm::LmOutcome, params: &LmParams) -> lm::LmOutcome {
    let check = cost.evaluate(
        &fit.pose,
        Hints::Sparse(Some(&fit.evaluation.lambdas)),
        true,
    );
    let better = check
        .residuals
        .iter()
        .zip(&fit.evaluation.residuals)
        .any(|(g, l)| *g < l - 1e-3);
    if !better {
        return lm::LmOutcome {
            evaluation: check,
            iterations: 0,
            evaluations: 1,
            ..fit
        };
    }
    let mut again = lm::solve(
        cost,
        &fit.pose,
        Hints::From(&check.lambdas),
        &LmParams {
            final_global_check: true,
            ..fine_only(params)
        },
    );
    again.evaluations += 1;
    again
}

/// How well an LM outcome fits, as fits are ranked and compared: the RMSD over the robust
/// inliers with robust weights (a robust fit has set its outliers aside), else the RMSD.
fn fit_score(o: &lm::LmOutcome, robust: bool) -> f64 {
    if robust {
        inlier_rmsd(&o.evaluation, &o.weights)
    } else {
        o.rmsd_mm
    }
}

/// Rays in the coarse stage: every `step`-th.
fn coarse_step(cost: &RayCost<'_>) -> usize {
    cost.len().div_ceil(COARSE_STAGE_POINTS).max(1)
}

/// LM from `start` with the staged schedule and restarts.
///
/// 1. Coarse stage from the start. If its RMSD says the fit is lost (above
///    `gross_rmsd_mm`), coarse stages also run from the start's mirror poses and in-plane
///    shifts, and from the coarse fit's mirrors; the best coarse fit goes on.
/// 2. Fine stages on all rays. With robust weights, LM on Eq. (1) alone from the start too,
///    which goes on instead where its inlier RMSD is lower by more than
///    [`MIRROR_AMBIGUITY_MARGIN`]: the coarse stage weighs every
///    point fully, and clutter can lead it where the robust fine stage would not have gone.
/// 3. If the fine fit is suspect ([`RegistrationParams::fit_is_suspect`]), coarse stages run
///    from its mirror poses and from rotations about the image-plane axes, and the best coarse
///    candidates are finished; the lowest RMSD wins.
///
/// Candidates are ranked by their cheap coarse stage and only the best are finished, since
/// finishing a false candidate costs as much as the whole registration.
fn lm_with_restarts(
    cost: &mut RayCost<'_>,
    start: &Pose,
    hints: Hints<'_>,
    params: &RegistrationParams,
    confirm: bool,
) -> lm::LmOutcome {
    let lmp = &LmParams {
        final_global_check: params.lm.final_global_check && confirm,
        ..params.lm
    };
    let staged = lmp.lock_depth_first || (lmp.silhouette_aid && cost.has_silhouette_aid());
    if !staged || lmp.lock_depth_always {
        return lm::solve(cost, start, hints, lmp);
    }
    let r = &params.restarts;
    let robust = lmp.robust != lm::Robust::None;
    // A robust fit is judged and ranked by its inliers.
    let suspect = |o: &lm::LmOutcome| {
        params.fit_is_suspect_weighted(&o.evaluation, if robust { &o.weights } else { &[] })
    };
    let score = |o: &lm::LmOutcome| fit_score(o, robust);
    let centroid = cost.map().centroid_model();
    let mut sub = cost.subset(coarse_step(cost));
    let mut extra = (0usize, 0usize);
    let run_coarse =
        |sub: &mut RayCost<'_>, p: &Pose, extra: &mut (usize, usize)| -> Option<lm::LmOutcome> {
            if sub.centroid_camera(p).z > -lmp.min_focus_distance_mm {
                return None;
            }
            let out = coarse_stage(sub, p, lmp);
            extra.0 += out.iterations;
            extra.1 += out.evaluations;
            Some(out)
        };
    let Some(first) = run_coarse(&mut sub, start, &mut extra) else {
        return lm::solve(cost, start, hints, &fine_only(lmp));
    };
    let mut best_coarse = first;
    if best_coarse.rmsd_mm > r.gross_rmsd_mm {
        let s = r.translation_mm;
        let mut candidates = mirror_candidates(start, &centroid);
        candidates.extend(
            [(s, 0.0), (-s, 0.0), (0.0, s), (0.0, -s)]
                .iter()
                .map(|&(x, y)| {
                    Pose::from_parts(
                        (start.translation.vector + Vector3::new(x, y, 0.0)).into(),
                        start.rotation,
                    )
                }),
        );
        candidates.extend(mirror_candidates(&best_coarse.pose, &centroid));
        for c in candidates {
            if let Some(out) = run_coarse(&mut sub, &c, &mut extra) {
                tracing::debug!(
                    rmsd_mm = out.rmsd_mm,
                    best_mm = best_coarse.rmsd_mm,
                    "coarse restart"
                );
                if out.rmsd_mm < best_coarse.rmsd_mm {
                    best_coarse = out;
                    if best_coarse.rmsd_mm <= r.gross_rmsd_mm {
                        break;
                    }
                }
            }
        }
    }
    let mut best = finish_stages(cost, &mut sub, &best_coarse, lmp);
    extra.0 += best.iterations;
    extra.1 += best.evaluations;
    if robust {
        // The coarse stage scores every point at full weight in the silhouette's terms, so
        // clutter beside the silhouette pulls it, and the fine stages after it settle in the
        // minimum it leads to. Measured (test
        // `robust_fits_under_heavy_clutter_are_not_led_off_by_the_coarse_stage`): with a third
        // of the contour a second outline 3–6 px outside, fits from 3 mm / 3° off ended 157°
        // or 5.8 mm / 7.6° off with inlier RMSDs of 0.4–0.6 mm, while LM with the robust
        // weights from the same start found the truth (0.06 mm). The direct fit replaces the
        // staged one only where it fits the contours clearly better by the score the restarts
        // rank by.
        let direct = lm::solve(cost, start, hints, &fine_only(lmp));
        extra.0 += direct.iterations;
        extra.1 += direct.evaluations;
        tracing::debug!(
            direct_mm = score(&direct),
            staged_mm = score(&best),
            "direct fine fit"
        );
        // Clearly better, not merely as good: within the margin two fits fit about as well
        // (as for the mirror check), and on real frames the two often land a few per cent
        // apart either way in different poses (measured on the JTML frames: 12 of 16 pairs
        // within ±1.5 %, one 8 % the other way, three tray fits 30–32 % better direct).
        let clearly = score(&direct) < (1.0 - MIRROR_AMBIGUITY_MARGIN) * score(&best);
        if direct.converged() && (!best.converged() || clearly) {
            best = direct;
        }
    }
    for round in 0..r.max_rounds {
        if !suspect(&best) {
            break;
        }
        if round == 0 && !lmp.final_global_check {
            // Unconfirmed residuals can look suspect only because a warm search missed a
            // ray's better basin: confirm before paying for restarts.
            best = confirmed(cost, best, lmp);
            extra.0 += best.iterations;
            extra.1 += best.evaluations;
            if !suspect(&best) {
                break;
            }
        }
        let mut candidates = if round == 0 {
            mirror_candidates(&best.pose, &centroid)
        } else {
            Vec::new()
        };
        let centre = cost.centroid_camera(&best.pose);
        let a = r.rotation_deg.to_radians() * (round + 1) as f64 / r.max_rounds.max(1) as f64;
        candidates.extend(
            [
                (1.0, 0.0),
                (-1.0, 0.0),
                (0.0, 1.0),
                (0.0, -1.0),
                (1.0, 1.0),
                (1.0, -1.0),
                (-1.0, 1.0),
                (-1.0, -1.0),
            ]
            .iter()
            .map(|&(sx, sy)| {
                crate::pose::apply_camera_increment(
                    &best.pose,
                    &centre,
                    &Vector3::new(sx * a, sy * a, 0.0),
                    &Vector3::zeros(),
                )
            }),
        );
        let mut ranked: Vec<lm::LmOutcome> = candidates
            .iter()
            .filter_map(|c| run_coarse(&mut sub, c, &mut extra))
            .collect();
        ranked.sort_by(|x, y| x.rmsd_mm.total_cmp(&y.rmsd_mm));
        let mut improved = false;
        for c in ranked.iter().take(r.finish_per_round.max(1)) {
            let out = finish_stages(cost, &mut sub, c, lmp);
            extra.0 += out.iterations;
            extra.1 += out.evaluations;
            tracing::debug!(
                round,
                rmsd_mm = out.rmsd_mm,
                best_mm = best.rmsd_mm,
                "restart"
            );
            if score(&out) < score(&best) {
                best = out;
                improved = true;
                if !suspect(&best) {
                    break;
                }
            }
        }
        if !improved && round > 0 {
            break;
        }
    }
    // Report all the work done, counted once: every coarse stage, finish and confirmation.
    best.iterations = extra.0;
    best.evaluations = extra.1;
    best
}

/// Whether a pose is a finite rigid motion: finite numbers and a unit rotation quaternion.
fn pose_is_finite(pose: &Pose) -> bool {
    let q = pose.rotation.coords;
    pose.translation
        .vector
        .iter()
        .chain(q.iter())
        .all(|x| x.is_finite())
        && (q.norm() - 1.0).abs() <= 1e-6
}

fn inlier_fraction(w: &[f64]) -> f64 {
    if w.is_empty() {
        return 0.0;
    }
    w.iter().filter(|&&x| x >= 0.5).count() as f64 / w.len() as f64
}

fn inlier_rmsd(ev: &Evaluation, w: &[f64]) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for (i, r) in ev.residuals.iter().enumerate() {
        if w.get(i).copied().unwrap_or(1.0) >= 0.5 {
            s += r * r;
            n += 1;
        }
    }
    if n == 0 {
        f64::INFINITY
    } else {
        (s / n as f64).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::cuboid;
    use crate::registration::distance_map::{DistanceMap, DistanceMapParams};

    fn small_map() -> DistanceMap {
        let params = DistanceMapParams {
            fine_spacing_mm: 0.5,
            coarse_margin_mm: 10.0,
            ..Default::default()
        };
        DistanceMap::build(&cuboid(Vector3::new(20.0, 15.0, 10.0)), &params).unwrap()
    }

    fn start() -> Pose {
        Pose::from_parts(
            Vector3::new(0.0, 0.0, -850.0).into(),
            nalgebra::UnitQuaternion::identity(),
        )
    }

    #[test]
    fn a_non_finite_contour_point_is_refused_not_iterated_on() {
        let map = small_map();
        let mut dirs: Vec<Vector3<f64>> = (0..50)
            .map(|k| Vector3::new(0.001 * k as f64, 0.0, -1.0).normalize())
            .collect();
        dirs[7] = Vector3::new(f64::NAN, 0.0, -1.0);
        let mut cost = RayCost::from_directions(&map, dirs);
        for method in [Method::Conventional, Method::Proposed, Method::SimplexSa] {
            let e =
                register(&mut cost, &start(), method, &RegistrationParams::default()).unwrap_err();
            assert!(matches!(e, RegistrationError::InvalidInput { .. }), "{e}");
            assert!(e.to_string().contains("contour point 7"), "{e}");
        }
    }

    #[test]
    fn settings_that_would_never_finish_are_refused() {
        let map = small_map();
        let dirs: Vec<Vector3<f64>> = (0..50)
            .map(|k| Vector3::new(0.001 * k as f64, 0.0, -1.0).normalize())
            .collect();
        let mut cost = RayCost::from_directions(&map, dirs);
        for bad in [
            RegistrationParams {
                depth: DepthParams {
                    step_mm: 0.0,
                    ..Default::default()
                },
                ..Default::default()
            },
            RegistrationParams {
                depth: DepthParams {
                    widen_factor: f64::NAN,
                    ..Default::default()
                },
                ..Default::default()
            },
            RegistrationParams {
                depth: DepthParams {
                    order: 0,
                    ..Default::default()
                },
                ..Default::default()
            },
            RegistrationParams {
                lm: LmParams {
                    min_focus_distance_mm: 0.0,
                    ..Default::default()
                },
                ..Default::default()
            },
        ] {
            let e = register(&mut cost, &start(), Method::Proposed, &bad).unwrap_err();
            assert!(matches!(e, RegistrationError::InvalidInput { .. }), "{e}");
        }
    }

    #[test]
    fn mirror_candidates_of_a_pose_at_the_focus_are_empty() {
        let p = Pose::from_parts(
            Vector3::zeros().into(),
            nalgebra::UnitQuaternion::identity(),
        );
        assert!(mirror_candidates(&p, &nalgebra::Point3::origin()).is_empty());
        // A regular pose has three, each a proper rotation with the centroid kept in place.
        let q = start();
        let c = nalgebra::Point3::new(1.0, 2.0, 3.0);
        let m = mirror_candidates(&q, &c);
        assert_eq!(m.len(), 3);
        for p in m {
            assert!(((p * c) - (q * c)).norm() < 1e-9);
        }
    }
}
