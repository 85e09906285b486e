//! The baseline of Table I: the downhill simplex method (Nelder & Mead, the paper's ref. 20)
//! modified by simulated annealing (ref. 21).
//!
//! As in the paper (Sec. III-B1): a transition that lowers the cost is always accepted, one
//! that raises it by ΔE with probability `exp(-ΔE/T)`, and the temperature falls as
//! `T ← 0.9 T` every iteration. The acceptance is realised the Numerical-Recipes way (`amebsa`):
//! stored vertex costs are raised and trial costs lowered by thermal fluctuations `−T ln u`,
//! which reproduces that Metropolis rule within the simplex moves.

use nalgebra::{SVector, Vector3};
use serde::{Deserialize, Serialize};

use super::cost::{Evaluation, Hints, RayCost};
use crate::pose::{Pose, apply_camera_increment};
use crate::rng::Rng;

type V6 = SVector<f64, 6>;

/// Settings of the simplex–annealing search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimplexSaParams {
    /// Initial simplex edge along translations (mm).
    pub initial_step_mm: f64,
    /// Initial simplex edge along rotations (rad).
    pub initial_step_rad: f64,
    /// Initial temperature as a fraction of the starting mean squared distance (mm²).
    pub initial_temperature_fraction: f64,
    /// Cooling factor per iteration (the paper: 0.9).
    pub cooling: f64,
    /// Iteration limit.
    pub max_iterations: usize,
    /// Stop when the simplex's relative spread of costs falls below this (once cold).
    pub relative_tol: f64,
    /// Seed of the thermal fluctuations.
    pub seed: u64,
}

impl Default for SimplexSaParams {
    fn default() -> Self {
        Self {
            initial_step_mm: 2.0,
            initial_step_rad: 2f64.to_radians(),
            initial_temperature_fraction: 0.1,
            cooling: 0.9,
            max_iterations: 400,
            relative_tol: 1e-7,
            seed: 1,
        }
    }
}

/// Result of a simplex–annealing search.
#[derive(Debug, Clone)]
pub struct SimplexSaOutcome {
    /// Best pose found.
    pub pose: Pose,
    /// RMSD there (mm, global ray search).
    pub rmsd_mm: f64,
    /// Simplex iterations.
    pub iterations: usize,
    /// Cost evaluations.
    pub evaluations: usize,
    /// Whether the simplex collapsed before the iteration limit.
    pub converged: bool,
    /// Final evaluation at the best pose.
    pub evaluation: Evaluation,
}

/// Minimises the mean squared distance `E/N` from `start`.
///
/// With the silhouette aid available (see [`super::silhouette_aid`]) the search runs as the LM
/// does: first on about 400 rays with crossing rays scored by their depth in the silhouette,
/// then on all rays with Eq. (1) alone from the best point found, with a smaller simplex and a
/// cooler start; so both optimisers are compared on the same objective.
pub fn solve(cost: &mut RayCost<'_>, start: &Pose, params: &SimplexSaParams) -> SimplexSaOutcome {
    if !cost.has_silhouette_aid() {
        return anneal(cost, start, params, false);
    }
    let mut sub = cost.subset(cost.len().div_ceil(400).max(1));
    let coarse = anneal(&mut sub, start, params, true);
    let fine_params = SimplexSaParams {
        initial_step_mm: 0.25 * params.initial_step_mm,
        initial_step_rad: 0.25 * params.initial_step_rad,
        initial_temperature_fraction: 0.1 * params.initial_temperature_fraction,
        seed: params.seed ^ 0x5A5A,
        ..*params
    };
    let mut fine = anneal(cost, &coarse.pose, &fine_params, false);
    fine.iterations += coarse.iterations;
    fine.evaluations += coarse.evaluations;
    fine
}

/// One simplex–annealing run on `cost` (silhouette-aided or Eq. (1)).
fn anneal(
    cost: &mut RayCost<'_>,
    start: &Pose,
    params: &SimplexSaParams,
    aided: bool,
) -> SimplexSaOutcome {
    let centre = cost.centroid_camera(start);
    let pose_of = |x: &V6| {
        apply_camera_increment(
            start,
            &centre,
            &Vector3::new(x[0], x[1], x[2]),
            &Vector3::new(x[3], x[4], x[5]),
        )
    };
    let n_rays = cost.len().max(1) as f64;
    let mut first = Evaluation::default();
    cost.evaluate_stage_into(start, Hints::Global, aided, &mut first);
    let mut best_lambdas = first.lambdas.clone();
    let mut evaluations = 1usize;
    let mut scratch = Evaluation::default();
    let mut f = |x: &V6, hints: &[[f64; 2]], evals: &mut usize| -> (f64, Vec<[f64; 2]>) {
        *evals += 1;
        cost.evaluate_stage_into(&pose_of(x), Hints::From(hints), aided, &mut scratch);
        (scratch.sum_squares() / n_rays, scratch.lambdas.clone())
    };
    let mut rng = Rng::seed_from_u64(params.seed);
    let mut simplex: Vec<V6> = vec![V6::zeros()];
    for k in 0..6 {
        let mut x = V6::zeros();
        x[k] = if k < 3 {
            params.initial_step_rad
        } else {
            params.initial_step_mm
        };
        simplex.push(x);
    }
    let mut values: Vec<f64> = Vec::with_capacity(7);
    values.push(first.sum_squares() / n_rays);
    for x in simplex.iter().skip(1) {
        let (v, _) = f(x, &best_lambdas, &mut evaluations);
        values.push(v);
    }
    let mut best = (V6::zeros(), values[0]);
    for (x, &v) in simplex.iter().zip(&values) {
        if v < best.1 {
            best = (*x, v);
        }
    }
    let mut temperature = params.initial_temperature_fraction * values[0].max(1e-6);
    let mut iterations = 0;
    let mut converged = false;
    let fluct = |t: f64, rng: &mut Rng| -t * (1.0 - rng.uniform()).ln();
    while iterations < params.max_iterations {
        iterations += 1;
        // Thermally perturbed vertex costs (raised), so worse moves can win.
        let yf: Vec<f64> = values
            .iter()
            .map(|v| v + fluct(temperature, &mut rng))
            .collect();
        let mut order: Vec<usize> = (0..7).collect();
        order.sort_by(|&a, &b| yf[a].total_cmp(&yf[b]));
        let (lo, hi, next_hi) = (order[0], order[6], order[5]);
        let spread = 2.0 * (yf[hi] - yf[lo]).abs() / (yf[hi].abs() + yf[lo].abs() + 1e-300);
        if spread < params.relative_tol && temperature < 1e-9 * values[lo].max(1e-12) {
            converged = true;
            break;
        }
        let mut c = V6::zeros();
        for (k, x) in simplex.iter().enumerate() {
            if k != hi {
                c += x;
            }
        }
        c /= 6.0;
        let mut try_point = |alpha: f64,
                             simplex: &mut Vec<V6>,
                             values: &mut Vec<f64>,
                             yf_hi: &mut f64,
                             evals: &mut usize,
                             rng: &mut Rng|
         -> f64 {
            let x = c + (simplex[hi] - c) * alpha;
            let (v, lambdas) = f(&x, &best_lambdas, evals);
            if v < best.1 {
                best = (x, v);
                best_lambdas = lambdas;
            }
            // Trial cost lowered by a fluctuation: accepted if it beats the perturbed worst.
            let y = v - fluct(temperature, rng);
            if y < *yf_hi {
                simplex[hi] = x;
                values[hi] = v;
                *yf_hi = y;
            }
            y
        };
        let mut yf_hi = yf[hi];
        let yr = try_point(
            -1.0,
            &mut simplex,
            &mut values,
            &mut yf_hi,
            &mut evaluations,
            &mut rng,
        );
        if yr <= yf[lo] {
            try_point(
                2.0,
                &mut simplex,
                &mut values,
                &mut yf_hi,
                &mut evaluations,
                &mut rng,
            );
        } else if yr >= yf[next_hi] {
            let saved = yf_hi;
            let yc = try_point(
                0.5,
                &mut simplex,
                &mut values,
                &mut yf_hi,
                &mut evaluations,
                &mut rng,
            );
            if yc >= saved {
                // Shrink towards the best vertex.
                let xl = simplex[lo];
                for k in 0..7 {
                    if k != lo {
                        simplex[k] = xl + (simplex[k] - xl) * 0.5;
                        let (v, lambdas) = f(&simplex[k], &best_lambdas, &mut evaluations);
                        values[k] = v;
                        if v < best.1 {
                            best = (simplex[k], v);
                            best_lambdas = lambdas;
                        }
                    }
                }
            }
        }
        temperature *= params.cooling;
    }
    let pose = pose_of(&best.0);
    let evaluation = cost.evaluate(&pose, Hints::Global, false);
    evaluations += 1;
    SimplexSaOutcome {
        pose,
        rmsd_mm: evaluation.rmsd_mm(),
        iterations,
        evaluations,
        converged,
        evaluation,
    }
}
