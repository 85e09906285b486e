//! Levenberg–Marquardt over the 6 DOF (Sec. II-D1), with optional robust reweighting.
//!
//! Steps are local SE(3) increments `(ω, v)` about the model centroid in camera axes (see
//! [`crate::pose::apply_camera_increment`]); the damping uses Marquardt's diagonal scaling
//! `D = diag(JᵀWJ)`, which puts the weakly observed depth on the same footing as the rest
//! without a hand-tuned weight, and the gain-ratio update of Madsen, Nielsen & Tingleff.
//! The paper's plain least squares is `Robust::None`; `Robust::HuberThenTukey` runs IRLS with
//! Huber weights to convergence and then a few Tukey steps, for outliers and occlusion.

use nalgebra::{Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use super::cost::{Evaluation, Hints, RayCost};
use crate::pose::{Pose, apply_camera_increment};

/// Robust loss used by the solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Robust {
    /// Plain least squares (the paper).
    #[default]
    None,
    /// Huber (k = 1.345 σ̂) to convergence, then Tukey (c = 4.685 σ̂).
    HuberThenTukey,
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LmParams {
    /// Maximum accepted-or-rejected iterations.
    pub max_iterations: usize,
    /// Stop when the relative decrease of E in an accepted step falls below this.
    pub relative_decrease_tol: f64,
    /// Stop when the step is below this translation (mm)…
    pub step_tol_mm: f64,
    /// …and this rotation (rad).
    pub step_tol_rad: f64,
    /// Robust reweighting.
    pub robust: Robust,
    /// Tukey reweighting rounds (each run to convergence) after Huber converges.
    pub tukey_iterations: usize,
    /// Floor of the robust scale estimate (mm), so a perfect fit does not zero every weight.
    pub min_sigma_mm: f64,
    /// Absolute residual cap (mm) applied before weighting; `None` for none.
    pub residual_cap_mm: Option<f64>,
    /// Steps larger than this (mm or rad·100 mm) trigger a global ray search next time.
    pub global_search_step_mm: f64,
    /// Largest translation per step (mm). Marquardt scaling alone lets the weakly observed
    /// depth take steps of tens of mm from a poor start, which end in false minima.
    pub max_step_mm: f64,
    /// Largest rotation per step (rad).
    pub max_step_rad: f64,
    /// Hold the depth (motion along the focus→centroid line) fixed until the other five DOF
    /// have converged, then free all six.
    ///
    /// From a poor start the cost of Eq. (1) pulls a thin shell towards the focus: rays that
    /// miss the model cost their full distance, while rays that cross it cost at most half the
    /// shell's thickness, so growing the silhouette always pays. Left free, depth runs off by
    /// tens of mm into a false minimum; held until the silhouette fits, it is then well posed.
    pub lock_depth_first: bool,
    /// Keep depth held for the whole solve (a 5-DOF fit at the start's depth).
    pub lock_depth_always: bool,
    /// In the coarse stage, score crossing rays by their depth inside the projected
    /// silhouette (see [`super::silhouette_aid`]) when the cost has the mesh to render it.
    pub silhouette_aid: bool,
    /// Closest the model's centroid may come to the focus (mm). Nearer, every ray starts
    /// inside or beside the model and Eq. (1) has degenerate minima (all rays equally close).
    pub min_focus_distance_mm: f64,
    /// Farthest the centroid may travel from where this solve started (mm); `None` for no
    /// limit. A fine stage refines, it does not relocate: from a poor coarse fit Eq. (1)
    /// would otherwise carry a thin shell steadily towards the focus.
    pub max_travel_mm: Option<f64>,
    /// Initial damping μ₀ (dimensionless: the damping term is `μ·diag(JᵀJ)`). Small, so that
    /// the first steps are nearly Gauss–Newton: a large μ₀ spends iterations shrinking μ before
    /// any real progress along the weakly curved depth valley, and failed steps raise μ quickly.
    pub initial_damping: f64,
    /// Confirm the final minimisers with a (sparse) global ray search, [`Hints::Sparse`], and
    /// continue if any ray's true minimum had moved elsewhere. Off for intermediate stages, whose result the next stage
    /// re-examines anyway.
    pub final_global_check: bool,
    /// End the solve when the coarse stage ends (the caller runs the fine stage, e.g. on all
    /// contour points after a coarse stage on a subset).
    pub stop_after_coarse: bool,
}

impl Default for LmParams {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            relative_decrease_tol: 1e-9,
            step_tol_mm: 1e-5,
            step_tol_rad: 1e-7,
            robust: Robust::None,
            tukey_iterations: 1,
            min_sigma_mm: 0.02,
            residual_cap_mm: None,
            global_search_step_mm: 2.0,
            max_step_mm: 3.0,
            max_step_rad: 3f64.to_radians(),
            lock_depth_first: true,
            lock_depth_always: false,
            silhouette_aid: true,
            stop_after_coarse: false,
            min_focus_distance_mm: 150.0,
            max_travel_mm: None,
            final_global_check: true,
            initial_damping: 1e-3,
        }
    }
}

impl LmParams {
    /// Settings for frame-to-frame tracking, where the start is the previous frame's pose
    /// (within a millimetre or a degree or so): no coarse stage, and no global confirmation of
    /// the minimisers (warm searches follow up to two basins per ray; a tracker confirms
    /// periodically or when the fit degrades).
    pub fn tracking() -> Self {
        Self {
            lock_depth_first: false,
            silhouette_aid: false,
            final_global_check: false,
            max_iterations: 30,
            // Steps of 5 µm / 0.003° and a 1e-4 relative decrease are far below the contour
            // noise (~0.05 mm); the cold settings polish well past that.
            relative_decrease_tol: 1e-4,
            step_tol_mm: 5e-3,
            step_tol_rad: 5e-5,
            ..Self::default()
        }
    }
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The step became negligible.
    SmallStep,
    /// The cost stopped decreasing.
    SmallDecrease,
    /// The iteration limit was reached first.
    MaxIterations,
    /// The normal equations were singular (contours do not constrain all 6 DOF).
    Singular,
    /// The solve ended pressed against a limit (focus distance or travel), not at a minimum.
    AtBound,
}

/// Result of one LM solve.
#[derive(Debug, Clone)]
pub struct LmOutcome {
    /// Final pose.
    pub pose: Pose,
    /// Plain (unweighted) RMSD at the final pose (mm).
    pub rmsd_mm: f64,
    /// Iterations (steps tried).
    pub iterations: usize,
    /// Cost evaluations with Jacobian.
    pub evaluations: usize,
    /// Why it stopped.
    pub termination: Termination,
    /// Final evaluation (residuals, minimisers) for warm starts and diagnostics.
    pub evaluation: Evaluation,
    /// Final robust weights (all 1 for plain least squares).
    pub weights: Vec<f64>,
}

impl LmOutcome {
    /// Whether the solve ended at a stationary point rather than at a limit.
    pub fn converged(&self) -> bool {
        matches!(
            self.termination,
            Termination::SmallStep | Termination::SmallDecrease
        )
    }
}

/// Damping beyond which no step can be taken any more (it would only shrink towards zero).
const MAX_DAMPING: f64 = 1e12;

/// Iterations over which the cost must fall by at least [`STALL_RELATIVE_DECREASE`]; else the
/// stage has stalled. Eq. (1) is piecewise smooth (ray minima switch basins, kinks between
/// cells) and robust weights are re-fitted after every step, so near its minimum the cost
/// dithers at the 10⁻⁷ level: each step is accepted or refused on noise, never small enough
/// for the step or decrease tolerances, and the solve used to run into its iteration limit
/// at a fit that was already final (measured: tibial tray, RMSD 0.13–0.4 mm, ~100 iterations of
/// 10⁻⁵–10⁻³ mm steps). A weakly observed depth crawling below this rate is left to the depth
/// refinement (Sec. II-D2), which is what it is for.
const STALL_WINDOW: usize = 10;
/// See [`STALL_WINDOW`].
const STALL_RELATIVE_DECREASE: f64 = 1e-5;

/// Robust scale: 1.4826 × median absolute deviation from the median.
fn robust_sigma(r: &[f64], floor: f64) -> f64 {
    if r.is_empty() {
        return floor;
    }
    let mut v: Vec<f64> = r.to_vec();
    v.sort_by(f64::total_cmp);
    let med = v[v.len() / 2];
    let mut dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    (1.4826 * dev[dev.len() / 2]).max(floor)
}

#[derive(Clone, Copy, PartialEq)]
enum Phase {
    Plain,
    Huber,
    Tukey(usize),
}

fn weights_for(phase: Phase, r: &[f64], floor: f64, out: &mut Vec<f64>) {
    out.clear();
    match phase {
        Phase::Plain => out.resize(r.len(), 1.0),
        Phase::Huber => {
            let k = 1.345 * robust_sigma(r, floor);
            out.extend(
                r.iter()
                    .map(|x| if x.abs() <= k { 1.0 } else { k / x.abs() }),
            );
        }
        Phase::Tukey(_) => {
            let c = 4.685 * robust_sigma(r, floor);
            out.extend(r.iter().map(|x| {
                let u = x / c;
                if u.abs() < 1.0 {
                    (1.0 - u * u).powi(2)
                } else {
                    0.0
                }
            }));
        }
    }
}

/// Normal equations `A = JᵀWJ`, `b = JᵀWr` and the weighted half-cost `F = ½ Σ w r²`.
fn normal_equations(
    ev: &Evaluation,
    w: &[f64],
    cap: Option<f64>,
) -> (Matrix6<f64>, Vector6<f64>, f64) {
    let mut a = Matrix6::zeros();
    let mut b = Vector6::zeros();
    let mut f = 0.0;
    for (i, (&r, j)) in ev.residuals.iter().zip(&ev.jacobian).enumerate() {
        let wi = w.get(i).copied().unwrap_or(1.0);
        if wi == 0.0 {
            continue;
        }
        let r = capped(r, cap);
        let jv = Vector6::from_row_slice(j);
        a += wi * jv * jv.transpose();
        b += wi * r * jv;
        f += 0.5 * wi * r * r;
    }
    (a, b, f)
}

#[inline]
fn capped(r: f64, cap: Option<f64>) -> f64 {
    match cap {
        Some(c) => r.clamp(-c, c),
        None => r,
    }
}

fn half_cost(ev: &Evaluation, w: &[f64], cap: Option<f64>) -> f64 {
    ev.residuals
        .iter()
        .enumerate()
        .map(|(i, &r)| 0.5 * w.get(i).copied().unwrap_or(1.0) * capped(r, cap).powi(2))
        .sum()
}

/// Minimises `E` from `start`. `hints` seeds the first evaluation's ray searches (use
/// `Hints::Global` for a cold start).
///
/// The solve runs in up to two stages. The coarse stage (when `lock_depth_first` or
/// `silhouette_aid` applies) holds depth and/or scores crossing rays by their distance inside
/// the projected silhouette, and ends when it stops making progress; the fine stage then
/// minimises Eq. (1) itself over all six DOF (or five with `lock_depth_always`).
pub fn solve(
    cost: &mut RayCost<'_>,
    start: &Pose,
    hints: Hints<'_>,
    params: &LmParams,
) -> LmOutcome {
    solve_confirming(cost, start, hints, params, None, MAX_CONFIRMED_RESTARTS)
}

/// How often a solve goes on after its final global check found better ray minima
/// ([`LmParams::final_global_check`]). A basin change is re-fitted at once; what the check
/// still finds after that is the two ray searches (the warm one LM iterates with and the
/// sparse global one) disagreeing on a few rays' minima by 1–30 µm (measured on the real
/// JTML frames). Going on for those ended each re-fit where the last one had, found the same
/// rays again, and ran every robust registration of those frames, and frames 3 and 9 of the
/// synthetic rise, into the iteration limit at a settled pose.
const MAX_CONFIRMED_RESTARTS: usize = 2;

/// [`solve`], in robust phase `phase` (the first of `params.robust` when `None`), going on
/// after the final check at most `restarts` more times.
fn solve_confirming(
    cost: &mut RayCost<'_>,
    start: &Pose,
    hints: Hints<'_>,
    params: &LmParams,
    phase: Option<Phase>,
    restarts: usize,
) -> LmOutcome {
    let aid_available = params.silhouette_aid && cost.has_silhouette_aid();
    let mut coarse = params.lock_depth_first || aid_available;
    let locked = |coarse: bool| params.lock_depth_always || (coarse && params.lock_depth_first);
    let aided = |coarse: bool| coarse && aid_available;

    let mut pose = *start;
    let start_centroid = cost.centroid_camera(start);
    let mut ev = Evaluation::default();
    cost.evaluate_stage_into(&pose, hints, aided(coarse), &mut ev);
    let mut evaluations = 1;
    let mut phase = phase.unwrap_or(match params.robust {
        Robust::None => Phase::Plain,
        Robust::HuberThenTukey => Phase::Huber,
    });
    let mut w = Vec::new();
    weights_for(phase, &ev.residuals, params.min_sigma_mm, &mut w);
    let (mut a, mut b, mut f) = normal_equations(&ev, &w, params.residual_cap_mm);
    let mut mu = params.initial_damping;
    let mut nu = 2.0;
    let mut termination = Termination::MaxIterations;
    let mut iterations = 0;
    let mut trial = Evaluation::default();
    let mut needs_global = false;
    let mut at_bound = false;
    // At a stationary point: go on in the next stage (or robust phase), or stop for `$why`.
    macro_rules! next_stage_or_stop {
        ($why:expr) => {{
            if next_stage(
                cost,
                &pose,
                &mut coarse,
                aid_available,
                &mut phase,
                params,
                &mut ev,
                &mut w,
            ) {
                evaluations += 1;
                (a, b, f) = normal_equations(&ev, &w, params.residual_cap_mm);
                continue;
            }
            termination = $why;
            break;
        }};
    }
    let mut window = (iterations, f, coarse, phase);
    while iterations < params.max_iterations {
        iterations += 1;
        if window.2 != coarse || window.3 != phase {
            window = (iterations, f, coarse, phase);
        } else if iterations >= window.0 + STALL_WINDOW {
            if window.1 - f < STALL_RELATIVE_DECREASE * window.1.abs() {
                window = (iterations, f, coarse, phase);
                next_stage_or_stop!(Termination::SmallDecrease);
            }
            window = (iterations, f, coarse, phase);
        }
        let max_diag = (0..6).map(|k| a[(k, k)]).fold(0.0f64, f64::max);
        if !(max_diag > 0.0 && max_diag.is_finite()) {
            termination = Termination::Singular;
            break;
        }
        let mut damped = a;
        for k in 0..6 {
            damped[(k, k)] += mu * a[(k, k)].max(1e-9 * max_diag);
        }
        if locked(coarse) {
            // A stiff penalty on translation along the focus→centroid line.
            let u = cost.centroid_camera(&pose).coords.normalize();
            let e = Vector6::new(0.0, 0.0, 0.0, u.x, u.y, u.z);
            damped += (1e8 * max_diag) * e * e.transpose();
        }
        let Some(chol) = damped.cholesky() else {
            mu *= nu;
            nu *= 2.0;
            continue;
        };
        let mut delta = chol.solve(&(-b));
        let limit = (delta.fixed_rows::<3>(3).norm() / params.max_step_mm)
            .max(delta.fixed_rows::<3>(0).norm() / params.max_step_rad);
        if limit > 1.0 {
            delta /= limit;
        }
        let omega = Vector3::new(delta[0], delta[1], delta[2]);
        let v = Vector3::new(delta[3], delta[4], delta[5]);
        let small = if coarse {
            v.norm() < 1e-3 && omega.norm() < 1e-5
        } else {
            v.norm() < params.step_tol_mm && omega.norm() < params.step_tol_rad
        };
        if small {
            next_stage_or_stop!(Termination::SmallStep);
        }
        let c = cost.centroid_camera(&pose);
        let candidate = apply_camera_increment(&pose, &c, &omega, &v);
        let c_new = cost.centroid_camera(&candidate);
        let travelled = (c_new - start_centroid).norm();
        if c_new.z > -params.min_focus_distance_mm
            || params.max_travel_mm.is_some_and(|m| travelled > m)
        {
            // Out of the physical range (in front of the focus, beyond the minimum distance):
            // treat as a failed step, and remember that a limit is holding the solve.
            at_bound = true;
            mu *= nu;
            nu *= 2.0;
            if mu > MAX_DAMPING {
                termination = Termination::AtBound;
                break;
            }
            continue;
        }
        // Large steps can move a ray's minimum to another part of the model: search globally.
        let big = v.norm().max(omega.norm() * 100.0) > params.global_search_step_mm;
        let hints = if big || needs_global {
            Hints::Global
        } else {
            Hints::From(&ev.lambdas)
        };
        cost.evaluate_stage_into(&candidate, hints, aided(coarse), &mut trial);
        evaluations += 1;
        let f_new = half_cost(&trial, &w, params.residual_cap_mm);
        // Predicted decrease of the Gauss–Newton model, −bᵀδ − ½δᵀAδ (valid for a clipped δ).
        let predicted = -b.dot(&delta) - 0.5 * delta.dot(&(a * delta));
        let rho = if predicted > 0.0 {
            (f - f_new) / predicted
        } else {
            -1.0
        };
        tracing::trace!(
            iteration = iterations,
            f,
            f_new,
            rho,
            mu,
            step_mm = v.norm(),
            step_rad = omega.norm(),
            coarse,
            global = big || needs_global,
            fine = trial.fine_rays,
            coarse_rays = trial.coarse_rays,
            "lm step"
        );
        if rho > 0.0 && f_new.is_finite() {
            let decrease = (f - f_new) / f.max(1e-300);
            at_bound = false;
            pose = candidate;
            std::mem::swap(&mut ev, &mut trial);
            needs_global = false;
            mu *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
            nu = 2.0;
            weights_for(phase, &ev.residuals, params.min_sigma_mm, &mut w);
            (a, b, f) = normal_equations(&ev, &w, params.residual_cap_mm);
            let stalled = if coarse {
                decrease < 1e-4
            } else {
                decrease < params.relative_decrease_tol
            };
            if stalled {
                next_stage_or_stop!(Termination::SmallDecrease);
            }
        } else {
            mu *= nu;
            nu *= 2.0;
            if big {
                needs_global = true;
            }
            if mu > MAX_DAMPING {
                termination = if at_bound {
                    Termination::AtBound
                } else {
                    Termination::SmallStep
                };
                break;
            }
        }
    }
    if at_bound
        && matches!(
            termination,
            Termination::SmallStep | Termination::SmallDecrease
        )
    {
        termination = Termination::AtBound;
    }
    if coarse && aid_available {
        // Stopped in the coarse stage: report Eq. (1) residuals, not the aided ones.
        cost.evaluate_stage_into(&pose, Hints::Global, false, &mut ev);
        evaluations += 1;
    }
    if !params.final_global_check {
        return LmOutcome {
            rmsd_mm: ev.rmsd_mm(),
            pose,
            iterations,
            evaluations,
            termination,
            evaluation: ev,
            weights: w,
        };
    }
    // Confirm the last warm evaluation: a ray whose true minimum moved to another part of
    // the model would otherwise go unnoticed.
    let check = cost.evaluate(&pose, Hints::Sparse(Some(&ev.lambdas)), true);
    evaluations += 1;
    let improved = check
        .residuals
        .iter()
        .zip(&ev.residuals)
        .any(|(g, l)| g < &(l - 1e-3));
    if improved {
        ev = check;
        if restarts == 0 {
            // The pose stands; its residuals are the check's (the lower minima, at the same
            // pose), and so are the weights.
            weights_for(phase, &ev.residuals, params.min_sigma_mm, &mut w);
        } else if iterations < params.max_iterations {
            let rest = LmParams {
                max_iterations: params.max_iterations - iterations,
                lock_depth_first: false,
                silhouette_aid: false,
                ..*params
            };
            let lambdas = ev.lambdas.clone();
            // Re-fitted in the robust phase it ended in: the earlier phases only led there.
            let mut again = solve_confirming(
                cost,
                &pose,
                Hints::From(&lambdas),
                &rest,
                Some(phase),
                restarts - 1,
            );
            again.iterations += iterations;
            again.evaluations += evaluations;
            return again;
        }
    }
    let rmsd_mm = ev.rmsd_mm();
    LmOutcome {
        pose,
        rmsd_mm,
        iterations,
        evaluations,
        termination,
        evaluation: ev,
        weights: w,
    }
}

/// Moves from the coarse stage to the fine one, or on through the robust phases. Returns
/// whether the solve goes on (with `ev` and `w` refreshed for the new stage).
#[allow(clippy::too_many_arguments)]
fn next_stage(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    coarse: &mut bool,
    aid_available: bool,
    phase: &mut Phase,
    params: &LmParams,
    ev: &mut Evaluation,
    w: &mut Vec<f64>,
) -> bool {
    if *coarse {
        *coarse = false;
        if params.stop_after_coarse {
            return false;
        }
        if aid_available {
            let lambdas = ev.lambdas.clone();
            cost.evaluate_stage_into(pose, Hints::From(&lambdas), false, ev);
        }
        weights_for(*phase, &ev.residuals, params.min_sigma_mm, w);
        return true;
    }
    if advance_phase(phase, params) {
        weights_for(*phase, &ev.residuals, params.min_sigma_mm, w);
        return true;
    }
    false
}

/// Moves Huber → Tukey → done; returns whether another phase follows.
fn advance_phase(phase: &mut Phase, params: &LmParams) -> bool {
    match *phase {
        Phase::Plain => false,
        Phase::Huber if params.tukey_iterations > 0 => {
            *phase = Phase::Tukey(params.tukey_iterations);
            true
        }
        Phase::Huber => false,
        Phase::Tukey(n) if n > 1 => {
            *phase = Phase::Tukey(n - 1);
            true
        }
        Phase::Tukey(_) => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robust_sigma_is_mad_based() {
        let r = [0.0, 0.1, -0.1, 0.05, -0.05, 10.0];
        let s = robust_sigma(&r, 0.0);
        assert!(s > 0.05 && s < 0.2, "{s}");
        let mut w = Vec::new();
        weights_for(Phase::Tukey(1), &r, 0.0, &mut w);
        assert_eq!(w[5], 0.0);
        assert!(w[0] > 0.99);
        weights_for(Phase::Huber, &r, 0.0, &mut w);
        assert!(w[5] < 0.1 && w[5] > 0.0);
    }
}
