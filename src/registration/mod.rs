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
pub mod geometry;
pub mod lm;
pub mod ray_search;
pub mod simplex_sa;

use serde::{Deserialize, Serialize};

use crate::depth::{DepthOutcome, DepthParams, refine_depth};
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
        }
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
    if cost.len() < params.min_points.max(6) {
        return Err(RegistrationError::TooFewPoints {
            found: cost.len(),
            needed: params.min_points.max(6),
        });
    }
    let registration = match method {
        Method::Conventional => {
            let out = lm::solve(cost, start, hints, &params.lm);
            Registration {
                pose: out.pose,
                conventional_pose: out.pose,
                rmsd_mm: out.rmsd_mm,
                inlier_rmsd_mm: inlier_rmsd(&out.evaluation, &out.weights),
                inlier_fraction: inlier_fraction(&out.weights),
                iterations: out.iterations,
                evaluations: out.evaluations,
                converged: out.converged(),
                depth: None,
                evaluation: out.evaluation,
            }
        }
        Method::Proposed => {
            let first = lm::solve(cost, start, hints, &params.lm);
            let depth = refine_depth(cost, &first.pose, &first.evaluation.lambdas, &params.depth);
            let shift = depth.direction * depth.offset_mm;
            let second = lm::solve(
                cost,
                &depth.pose,
                Hints::Shifted(&first.evaluation.lambdas, shift),
                &params.lm,
            );
            Registration {
                pose: second.pose,
                conventional_pose: first.pose,
                rmsd_mm: second.rmsd_mm,
                inlier_rmsd_mm: inlier_rmsd(&second.evaluation, &second.weights),
                inlier_fraction: inlier_fraction(&second.weights),
                iterations: first.iterations + second.iterations,
                evaluations: first.evaluations + depth.evaluations + second.evaluations,
                converged: second.converged(),
                depth: Some(depth),
                evaluation: second.evaluation,
            }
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
                depth: None,
                evaluation: out.evaluation,
            }
        }
    };
    let robust = params.lm.robust != Robust::None && method != Method::SimplexSa;
    let fit_rmsd = if robust {
        registration.inlier_rmsd_mm
    } else {
        registration.rmsd_mm
    };
    let reason = if !registration.converged && method != Method::SimplexSa {
        Some(format!(
            "the optimiser stopped at its iteration limit ({} iterations, RMSD {:.3} mm)",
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
