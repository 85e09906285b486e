//! Depth refinement (Sec. II-D2, III-A3): the poorly observed depth is optimised alone.
//!
//! After the 6-DOF fit, the model is moved along the line from the X-ray focus F to its
//! centroid G; RMSD is sampled at evenly spaced positions (10 at 1 mm in the paper), the
//! samples are fitted with the 4th-order polynomial of Eq. (4), the extrema are the real roots
//! of its derivative (found with Durand–Kerner), and the lowest minimum inside the window is the
//! new depth. Where no minimum lies inside the window the best sample is taken.
//!
//! [`DepthStrategy::Published`] does exactly that. [`DepthStrategy::Bracketed`] goes further:
//! while the best sample sits at an end of the window — the minimum is outside it — the window
//! is moved to that end and widened, until the minimum is bracketed, so that starts 10–30 mm
//! off in depth (typical of real initial guesses) still converge.
//!
//! Either may first restart LM from the start's near mirror pose
//! ([`DepthParams::mirror_max_deg`]), the depth–tilt ambiguity of a near-symmetric component
//! that the curve, sampled with the tilt frozen, cannot resolve. Where the image cannot tell
//! the two apart either, a [`MirrorPrior`] from outside the image (a tracker: the knee's
//! kinematics) may choose between them.

pub mod polynomial;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::parallel::joined;
use crate::pose::Pose;
use crate::registration::cost::{Hints, RayCost};
use crate::registration::lm::{LmOutcome, LmParams, solve};
use crate::registration::mirror_candidates;

/// How the depth window is handled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum DepthStrategy {
    /// One window centred on the current depth, as published.
    Published,
    /// Move and widen the window until the minimum is bracketed.
    #[default]
    Bracketed,
    /// As `Bracketed`, but each sample is the *profile* RMSD: the other five DOF re-fitted
    /// (depth held) at every depth, so the curve follows the depth valley instead of cutting
    /// across it. This finds minima where depth and an out-of-plane tilt trade off, which a
    /// curve with the other DOF frozen cannot see.
    Profile,
}

/// Depth refinement settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthParams {
    /// RMSD samples per window (the paper: 10).
    pub samples: usize,
    /// Spacing of the samples along the F→G line (mm; the paper: 1 mm).
    pub step_mm: f64,
    /// Polynomial order (the paper: 4, Sec. III-A3).
    pub order: usize,
    /// Window handling.
    pub strategy: DepthStrategy,
    /// Most windows tried by the bracketed strategy.
    pub max_windows: usize,
    /// Step growth per moved window.
    pub widen_factor: f64,
    /// Largest total move along the line (mm).
    pub max_offset_mm: f64,
    /// LM iterations per profile sample.
    pub profile_iterations: usize,
    /// Before the curve, LM is restarted from each mirror pose of the start
    /// ([`mirror_candidates`]: the proper rotations a single view can hardly tell from it for
    /// a near mirror-symmetric model) that lies within this angle (deg) of it, and the curve
    /// is sampled around the lowest fit. `None` for none (the paper's curve alone).
    ///
    /// A tibial tray seen a few degrees off edge-on has a near mirror pose, tilted the other
    /// way with its depth a few mm off to make up the perspective. A track that enters it (at
    /// a reversal of the motion, where the prediction is poor) stays there, because every
    /// later start is predicted from it, and a curve sampled with the tilt frozen cannot leave.
    pub mirror_max_deg: Option<f64>,
    /// LM iterations of each mirror restart.
    pub mirror_iterations: usize,
    /// A mirror fit replaces the start only when its RMSD is lower by this fraction. Near
    /// edge-on the two poses fit equally well within the contour noise (the tibial tray of the
    /// synthetic chair rise near standing: within 7 %, either way), and jumping on every small
    /// gain would flip the track between them; a track caught in the wrong one fits 11–36 %
    /// worse than the mirror (measured on the way back down).
    pub mirror_margin: f64,
    /// Most rays the RMSD curve samples (every k-th contour point beyond that); `None` for
    /// all. The curve is compared with itself, so a uniform subset changes its noise, not its
    /// minimum; a tracker uses this to stay within its frame budget.
    pub max_rays: Option<usize>,
}

impl Default for DepthParams {
    fn default() -> Self {
        Self {
            samples: 10,
            step_mm: 1.0,
            order: 4,
            strategy: DepthStrategy::Bracketed,
            max_windows: 6,
            widen_factor: 1.5,
            max_offset_mm: 60.0,
            profile_iterations: 8,
            max_rays: None,
            mirror_max_deg: None,
            mirror_iterations: 20,
            mirror_margin: 0.1,
        }
    }
}

/// What chooses between a fit and a near mirror pose that fits as well (within
/// [`DepthParams::mirror_margin`] either way): a penalty from outside the image, which also
/// suggests where to look for the other pose ([`prior_choice`]).
///
/// A tibial tray seen edge-on has two poses, tilted either way, whose outlines differ only by
/// perspective; with detected contours the noise decides between them. A tracker knows more
/// than the one frame: the femoral component's pose of the same frame and how the knee moved
/// on the frames before, and the two poses put the tibia several millimetres apart across the
/// knee (medio-laterally, in a lateral view).
pub struct MirrorPrior<'a> {
    /// How far a pose lies from where the prior expects it (signed, mm; its magnitude is the
    /// penalty); `None` where it cannot be said (no partner pose).
    pub deviation_mm: &'a dyn Fn(&Pose) -> Option<f64>,
    /// A mirror fit replaces the start only when its penalty is lower by at least this much
    /// (mm), so that penalty noise does not flip a track the image left alone.
    pub min_gain_mm: f64,
}

/// Why a mirror fit replaced the start, if one did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MirrorChoice {
    /// It fits the contours better by [`DepthParams::mirror_margin`].
    Image,
    /// It fits about as well as the start, or as the best of several fits that beat the
    /// start, and the [`MirrorPrior`] prefers it ([`choose_mirror`]).
    Prior,
}

/// Why a window's result was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthChoice {
    /// The lowest minimum of the fitted polynomial inside the window.
    PolynomialMinimum,
    /// No polynomial minimum inside the window: the best sample.
    BestSample,
}

/// One sampled window of the depth evaluation curve.
#[derive(Debug, Clone, Serialize)]
pub struct DepthWindow {
    /// Offsets along F→G (mm, positive = away from the focus) and RMSD there (mm).
    pub samples: Vec<(f64, f64)>,
    /// Polynomial coefficients in the window's normalised coordinate `x ∈ [-1, 1]`.
    pub coefficients: Vec<f64>,
    /// The offset this window chose (mm).
    pub chosen_offset_mm: f64,
    /// How it was chosen.
    pub choice: DepthChoice,
    /// Whether the best sample lies strictly inside the window.
    pub bracketed: bool,
}

/// Result of a depth refinement.
#[derive(Debug, Clone, Serialize)]
pub struct DepthOutcome {
    /// Pose moved to the refined depth (other DOF untouched, unless a mirror restart or the
    /// profile strategy re-fitted them).
    #[serde(skip)]
    pub pose: Pose,
    /// Total move along F→G (mm), a mirror restart's included.
    pub offset_mm: f64,
    /// Whether a mirror restart replaced the start, and why (see
    /// [`DepthParams::mirror_max_deg`]).
    pub mirrored: Option<MirrorChoice>,
    /// Unit direction of the F→G line, camera frame.
    #[serde(skip)]
    pub direction: Vector3<f64>,
    /// Windows sampled, in order.
    pub windows: Vec<DepthWindow>,
    /// RMSD evaluations made.
    pub evaluations: usize,
    /// Ray minimisers near the chosen pose (hints for the final LM).
    #[serde(skip)]
    pub lambdas: Vec<[f64; 2]>,
    /// The mirror restart's fits from the start, for a second look with a prior
    /// ([`prior_choice`]), which would otherwise make them again.
    #[serde(skip)]
    pub mirror_fits: Option<MirrorFits>,
}

/// A converged fit: RMSD (mm), pose, ray minimisers.
type Fit = (f64, Pose, Vec<[f64; 2]>);

/// What the mirror restart fits from the near mirror poses of a start, on the curve's rays:
/// the same for the first look and a second one with a prior (same start, rays and hints).
#[derive(Debug, Clone)]
pub struct MirrorFits {
    /// RMSD of the start (mm): at the start, or, where a mirror fit beats that by the
    /// margin, of the start re-fitted with its rays searched afresh if that is lower.
    start_rmsd: f64,
    /// The converged fits no worse than the start by more than the margin.
    fits: Vec<Fit>,
    /// RMSD evaluations they took.
    evaluations: usize,
}

/// The pose translated by `offset_mm` along the unit vector `u`.
fn moved(pose: &Pose, u: &Vector3<f64>, offset_mm: f64) -> Pose {
    Pose::from_parts(
        (pose.translation.vector + u * offset_mm).into(),
        pose.rotation,
    )
}

/// Refines the depth of `pose` along the focus→centroid line. `lambdas` are the ray minimisers
/// at `pose` (from the LM outcome), used to warm-start each sample's ray searches; `lm` is used
/// for the profile samples.
pub fn refine_depth(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
) -> DepthOutcome {
    refine_depth_around(cost, pose, lambdas, params, lm, Around::Start(None))
}

/// [`refine_depth`] with the near mirror fits of `pose` already made ([`near_mirror_fits_of`]
/// with the same arguments; `None` makes them here): the same outcome, their evaluations
/// counted in it.
pub fn refine_depth_with_fits(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
    fits: Option<MirrorFits>,
) -> DepthOutcome {
    refine_depth_around(cost, pose, lambdas, params, lm, Around::Start(fits))
}

/// [`refine_depth_with_fits`] made before the near mirror fits are known, for where they
/// will not replace the start ([`MirrorFits::replace_start`] false): the curve around the
/// start. [`DepthOutcome::attach_fits`] with the fits then makes it, to the bit, what
/// [`refine_depth_with_fits`] gives with them. (Where they replace it, refine again with them.)
pub fn refine_depth_around_start(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
) -> DepthOutcome {
    let none = MirrorFits {
        start_rmsd: f64::NAN,
        fits: Vec::new(),
        evaluations: 0,
    };
    refine_depth_around(cost, pose, lambdas, params, lm, Around::Start(Some(none)))
}

impl MirrorFits {
    /// Whether a fit replaces the start on the image alone (without a prior): one beats its
    /// RMSD by `params.mirror_margin` ([`choose_mirror`]'s first rule).
    pub fn replace_start(&self, params: &DepthParams) -> bool {
        self.fits
            .iter()
            .any(|f| f.0 < self.start_rmsd * (1.0 - params.mirror_margin))
    }
}

impl DepthOutcome {
    /// Completes an outcome of [`refine_depth_around_start`] with the near mirror fits that
    /// did not replace the start; returns the evaluations they add.
    pub fn attach_fits(&mut self, fits: MirrorFits) -> usize {
        let added = fits.evaluations;
        self.evaluations += added;
        self.mirror_fits = Some(fits);
        added
    }
}

/// [`refine_depth`] around `chosen`, a fit [`prior_choice`] took instead of `pose` (no mirror
/// restart then; the outcome's offset is from `pose`).
pub fn refine_depth_from(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
    chosen: Replacement,
) -> DepthOutcome {
    refine_depth_around(cost, pose, lambdas, params, lm, Around::Chosen(chosen))
}

/// The near mirror fits [`refine_depth`] makes from `pose` first (`None` with the mirror
/// restart off), for [`refine_depth_with_fits`] and [`prior_choice`] to share.
pub fn near_mirror_fits_of(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
) -> Option<MirrorFits> {
    let max_rad = params.mirror_max_rad()?;
    let (mut subset, hints) = curve_rays(cost, lambdas, params);
    let c = subset.as_mut().unwrap_or(&mut *cost);
    Some(near_mirror_fits(c, pose, &hints, max_rad, params, lm))
}

/// What a depth refinement starts around.
enum Around {
    /// The start itself (its near mirror fits, if already made).
    Start(Option<MirrorFits>),
    /// A fit that replaced the start.
    Chosen(Replacement),
}

/// The rays the fixed-pose curve (and the mirror restart) samples: every `k`-th ray of `cost`
/// so that at most `max_rays` remain (`None` when that is all of them), with their minimisers
/// from `lambdas`. The profile strategy re-fits with every ray.
fn curve_rays<'m>(
    cost: &RayCost<'m>,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
) -> (Option<RayCost<'m>>, Vec<[f64; 2]>) {
    let step = params
        .max_rays
        .filter(|&m| m > 0 && params.strategy != DepthStrategy::Profile)
        .map_or(1, |m| cost.len().div_ceil(m).max(1));
    let hints = lambdas.iter().step_by(step).copied().collect();
    ((step > 1).then(|| cost.subset(step)), hints)
}

impl DepthParams {
    /// [`Self::mirror_max_deg`] in radians, if the mirror restart is on.
    fn mirror_max_rad(&self) -> Option<f64> {
        self.mirror_max_deg
            .filter(|d| d.is_finite() && *d > 0.0)
            .map(f64::to_radians)
    }
}

fn refine_depth_around(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
    around: Around,
) -> DepthOutcome {
    let g = cost.centroid_camera(pose).coords;
    let u = if g.norm() > 0.0 {
        g / g.norm()
    } else {
        -Vector3::z()
    };
    let n = params.samples.max(params.order + 1);
    let mut step = params.step_mm;
    let mut centre = 0.0;
    let mut windows = Vec::new();
    let mut evaluations = 0;
    let mut chosen = 0.0;
    let max_windows = match params.strategy {
        DepthStrategy::Published => 1,
        DepthStrategy::Bracketed | DepthStrategy::Profile => params.max_windows.max(1),
    };
    let profile = params.strategy == DepthStrategy::Profile;
    let profile_lm = LmParams {
        max_iterations: params.profile_iterations.max(1),
        lock_depth_first: false,
        lock_depth_always: true,
        silhouette_aid: false,
        stop_after_coarse: false,
        relative_decrease_tol: 1e-6,
        ..*lm
    };
    // The fixed-pose curve may run on a uniform subset of the rays (`max_rays`).
    let (mut curve_cost, mut base_hints) = curve_rays(cost, lambdas, params);
    // The curve is sampled around `base`: the start, or the mirror fit that replaced it.
    let mut base = *pose;
    let mut base_offset = 0.0;
    let mut mirrored = None;
    let mut mirror_fits = None;
    let better = match (around, params.mirror_max_rad()) {
        (Around::Chosen(r), _) => Some(r),
        (Around::Start(made), Some(max_rad)) => {
            let c = curve_cost.as_mut().unwrap_or(&mut *cost);
            let first =
                made.unwrap_or_else(|| near_mirror_fits(c, pose, &base_hints, max_rad, params, lm));
            let found = mirror_restart(c, pose, &base_hints, params, lm, None, &first);
            evaluations += first.evaluations + found.evaluations;
            mirror_fits = Some(first);
            found.better
        }
        (Around::Start(_), None) => None,
    };
    if let Some((p, hints, why)) = better {
        base_offset = (cost.centroid_camera(&p) - cost.centroid_camera(pose)).dot(&u);
        base = p;
        base_hints = hints;
        mirrored = Some(why);
    }
    // Profile samples fitted so far: (offset, pose, minimisers).
    let mut fitted: Vec<(f64, Pose, Vec<[f64; 2]>)> = vec![(0.0, base, base_hints.clone())];
    let mut sample = |o: f64, evaluations: &mut usize| -> f64 {
        if !profile {
            *evaluations += 1;
            let c = curve_cost.as_mut().unwrap_or(&mut *cost);
            return c
                .evaluate(
                    &moved(&base, &u, o),
                    Hints::Shifted(&base_hints, u * o),
                    false,
                )
                .rmsd_mm();
        }
        let nearest = fitted
            .iter()
            .min_by(|a, b| (a.0 - o).abs().total_cmp(&(b.0 - o).abs()))
            .map(|(oo, p, l)| (*oo, *p, l.clone()));
        let (o0, p0, l0) = nearest.unwrap_or((0.0, base, base_hints.clone()));
        let start = moved(&p0, &u, o - o0);
        let out = solve(cost, &start, Hints::Shifted(&l0, u * (o - o0)), &profile_lm);
        *evaluations += out.evaluations;
        fitted.push((o, out.pose, out.evaluation.lambdas));
        out.rmsd_mm
    };
    for _ in 0..max_windows {
        let half_span = 0.5 * (n - 1) as f64 * step;
        let offsets: Vec<f64> = (0..n)
            .map(|k| centre - half_span + k as f64 * step)
            .collect();
        // Visit samples from the window centre outwards so each profile fit starts next to a
        // fitted neighbour.
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| {
            (offsets[a] - centre)
                .abs()
                .total_cmp(&(offsets[b] - centre).abs())
        });
        let mut rmsd = vec![0.0; n];
        for k in order {
            rmsd[k] = sample(offsets[k], &mut evaluations);
        }
        let xs: Vec<f64> = offsets.iter().map(|o| (o - centre) / half_span).collect();
        let best_k = (0..n)
            .min_by(|&a, &b| rmsd[a].total_cmp(&rmsd[b]))
            .unwrap_or(0);
        let bracketed = best_k > 0 && best_k + 1 < n;
        let coefficients = polynomial::fit(&xs, &rmsd, params.order).unwrap_or_default();
        let (choice, x) = match polynomial_minimum(&coefficients) {
            Some(x) => (DepthChoice::PolynomialMinimum, x),
            None => (DepthChoice::BestSample, xs[best_k]),
        };
        chosen = centre + x * half_span;
        windows.push(DepthWindow {
            samples: offsets.iter().copied().zip(rmsd.iter().copied()).collect(),
            coefficients,
            chosen_offset_mm: chosen,
            choice,
            bracketed,
        });
        if bracketed || params.strategy == DepthStrategy::Published {
            break;
        }
        // The minimum lies beyond the best end: move the window there and widen it.
        let next_centre = offsets[best_k];
        if next_centre.abs() > params.max_offset_mm {
            chosen = next_centre.clamp(-params.max_offset_mm, params.max_offset_mm);
            break;
        }
        centre = next_centre;
        step *= params.widen_factor;
        chosen = centre;
    }
    let (pose_out, lambdas_out) = if profile {
        let (o, p, l) = fitted
            .iter()
            .min_by(|a, b| (a.0 - chosen).abs().total_cmp(&(b.0 - chosen).abs()))
            .map(|(o, p, l)| (*o, *p, l.clone()))
            .unwrap_or((0.0, base, base_hints.clone()));
        (moved(&p, &u, chosen - o), l)
    } else {
        // Each minimiser moves about `offset·(u·d_i)` along its ray with the model.
        let offset = base_offset + chosen;
        let shifted: Vec<[f64; 2]> = lambdas
            .iter()
            .zip(cost.directions())
            .map(|(l, d)| l.map(|x| x + offset * u.dot(d)))
            .collect();
        let out = moved(&base, &u, chosen);
        if mirrored.is_some() {
            // A mirror fit is turned aside from the start, and a ray grazing a thin plate has
            // two minima a few mm apart along it: the start's minimisers, shifted, lie in the
            // start's, and the final LM seeded with them led back into its basin (on the
            // synthetic rise, a mirror fit of 0.168 mm beside a start of 0.198 mm ended at
            // 0.199). Searched afresh at the mirror's pose (sparse global search), the final
            // LM stays with the mirror (0.169).
            evaluations += 1;
            let fresh = cost.evaluate(&out, Hints::Sparse(Some(&shifted)), false);
            (out, fresh.lambdas)
        } else {
            (out, shifted)
        }
    };
    DepthOutcome {
        pose: pose_out,
        offset_mm: base_offset + chosen,
        mirrored,
        direction: u,
        windows,
        evaluations,
        lambdas: lambdas_out,
        mirror_fits,
    }
}

/// A fit that replaces a start: its pose, ray minimisers (on the curve's rays), and why.
pub type Replacement = (Pose, Vec<[f64; 2]>, MirrorChoice);

/// What a mirror restart found.
pub struct Restart {
    /// RMSD evaluations made.
    pub evaluations: usize,
    /// The fit that replaces the start, if one does.
    pub better: Option<Replacement>,
}

/// The fit `prior` would take instead of `pose`, from the mirror restart of
/// [`DepthParams::mirror_max_deg`] on the curve's rays with the prior's own starts added
/// (`mirror_restart`): one the prior prefers ([`MirrorChoice::Prior`]), or one of the prior's
/// starts that beats `pose` on the image ([`MirrorChoice::Image`]). What the near mirror fits
/// alone decide on the image, [`refine_depth`] finds itself. (A prior start that the image
/// preferred used to be dropped as if it were such a fit: on the resected-tibia phantom
/// standing, one at 0.090 mm beside a start at 0.103 mm 3.7 mm off in depth.) `lambdas` are
/// the ray minimisers at `pose`; `first`, the mirror fits [`refine_depth`] made from `pose`
/// ([`DepthOutcome::mirror_fits`]), made again if `None`.
/// Refine around the result with [`refine_depth_from`].
pub fn prior_choice(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    lambdas: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
    prior: &MirrorPrior<'_>,
    first: Option<&MirrorFits>,
) -> Restart {
    let Some(max_rad) = params.mirror_max_rad() else {
        return Restart {
            evaluations: 0,
            better: None,
        };
    };
    let (mut subset, hints) = curve_rays(cost, lambdas, params);
    let c = subset.as_mut().unwrap_or(&mut *cost);
    let made;
    let (first, made_evaluations) = match first {
        Some(f) => (f, 0),
        None => {
            made = near_mirror_fits(c, pose, &hints, max_rad, params, lm);
            (&made, made.evaluations)
        }
    };
    // Decided by the near mirror fits on the image, the refinement has its choice already;
    // undecided, an image choice here is one of the prior's starts.
    if first.replace_start(params) {
        return Restart {
            evaluations: made_evaluations,
            better: None,
        };
    }
    let found = mirror_restart(c, pose, &hints, params, lm, Some(prior), first);
    Restart {
        evaluations: made_evaluations + found.evaluations,
        better: found.better,
    }
}

/// Which of the converged mirror fits `fits` (RMSD, penalty) replaces a start of RMSD
/// `start_rmsd` and penalty `start_penalty`: the lowest one that beats it by `margin` (the
/// image decides), unless another that beats it too lies within `margin` of that one and has
/// a penalty lower by `min_gain` (the image cannot tell those two apart: the prior decides);
/// otherwise, among those within `margin` above the start, the one with the lowest penalty if
/// that is lower than the start's by `min_gain` (the prior decides). A fit worse by more than
/// `margin`, or an unknown penalty, never wins on the prior.
///
/// A start whose ray minimisers were left in a wrong minimum beats itself once they are
/// searched afresh: on the resected-tibia phantom standing, a restart in the start's own
/// basin (0.1052 mm, against the start's 0.1229) beat the mirror across the knee (0.1058 mm,
/// 3.3 mm nearer the prior) by 0.6 %, and the track stayed in the wrong minimum.
pub fn choose_mirror(
    start_rmsd: f64,
    start_penalty: Option<f64>,
    fits: &[(f64, Option<f64>)],
    margin: f64,
    min_gain: f64,
) -> Option<(usize, MirrorChoice)> {
    let clear: Vec<(usize, &(f64, Option<f64>))> = fits
        .iter()
        .enumerate()
        .filter(|(_, f)| f.0 < start_rmsd * (1.0 - margin))
        .collect();
    if let Some(&(best, b)) = clear.iter().min_by(|a, b| a.1.0.total_cmp(&b.1.0)) {
        let plausible = b.1.and_then(|best_penalty| {
            clear
                .iter()
                .filter(|(_, f)| f.0 <= b.0 * (1.0 + margin))
                .filter_map(|&(i, f)| f.1.map(|p| (i, p)))
                .filter(|(_, p)| *p <= best_penalty - min_gain)
                .min_by(|x, y| x.1.total_cmp(&y.1))
        });
        return Some(match plausible {
            Some((i, _)) => (i, MirrorChoice::Prior),
            None => (best, MirrorChoice::Image),
        });
    }
    let start_penalty = start_penalty?;
    fits.iter()
        .enumerate()
        .filter(|(_, f)| f.0 <= start_rmsd * (1.0 + margin))
        .filter_map(|(i, f)| f.1.map(|p| (i, p)))
        .filter(|(_, p)| *p <= start_penalty - min_gain)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| (i, MirrorChoice::Prior))
}

/// The mirror poses of `pose` ([`mirror_candidates`]) within `max_rad` of it. The other mirror
/// poses of a model (half-turns for a tibial tray, 7–9° away for the femoral component of the
/// synthetic chair rise, where they fit 15 times worse) are not tried.
fn near_mirrors(cost: &RayCost<'_>, pose: &Pose, max_rad: f64) -> Vec<Pose> {
    mirror_candidates(pose, &cost.map().centroid_model())
        .into_iter()
        .filter(|m| m.rotation.angle_to(&pose.rotation) <= max_rad)
        .collect()
}

/// LM (`iterations`) from each of `starts`, a pose and the shift of the start's ray
/// minimisers `hints` that goes with it: the converged fits (RMSD, pose, minimisers) no worse
/// than `start_rmsd` by more than the margin — no other can matter.
#[allow(clippy::too_many_arguments)]
fn restart_fits(
    cost: &mut RayCost<'_>,
    starts: &[(Pose, Vector3<f64>)],
    hints: &[[f64; 2]],
    start_rmsd: f64,
    params: &DepthParams,
    lm: &LmParams,
    iterations: usize,
    evaluations: &mut usize,
) -> Vec<Fit> {
    let restart_lm = restart_lm(iterations, lm);
    let run = |cost: &mut RayCost<'_>, starts: &[(Pose, Vector3<f64>)]| -> Vec<LmOutcome> {
        starts
            .iter()
            .map(|(start, shift)| solve(cost, start, Hints::Shifted(hints, *shift), &restart_lm))
            .collect()
    };
    // The restarts are independent: with several (the prior's four), half go to a second
    // core, which the other component's chain has usually left idle by the time its depth
    // stage gets here. Each LM is the same either way; the fits keep the starts' order.
    let outcomes: Vec<LmOutcome> = if starts.len() >= 2 {
        let (mine, theirs) = starts.split_at(starts.len().div_ceil(2));
        let mut other = cost.clone();
        std::thread::scope(|s| {
            let handle = s.spawn(|| run(&mut other, theirs));
            let mut outcomes = run(cost, mine);
            outcomes.extend(joined(handle));
            outcomes
        })
    } else {
        run(cost, starts)
    };
    let mut fits = Vec::new();
    for out in outcomes {
        *evaluations += out.evaluations;
        if out.converged() && out.rmsd_mm <= start_rmsd * (1.0 + params.mirror_margin) {
            fits.push((out.rmsd_mm, out.pose, out.evaluation.lambdas));
        }
    }
    fits
}

/// The LM of a restart: `iterations`, all six DOF, no coarse stage.
fn restart_lm(iterations: usize, lm: &LmParams) -> LmParams {
    LmParams {
        max_iterations: iterations.max(1),
        lock_depth_first: false,
        lock_depth_always: false,
        silhouette_aid: false,
        stop_after_coarse: false,
        ..*lm
    }
}

/// Largest depth move (mm) of a start the prior suggests: the mirror poses of the synthetic
/// tray lie 3–6 mm apart; a suggestion beyond this comes from a prior that is itself off.
const PRIOR_MAX_MOVE_MM: f64 = 10.0;

/// LM iterations of a start the prior suggests, as a multiple of
/// [`DepthParams::mirror_iterations`]: it lies farther from a minimum (a few mm in depth, a
/// degree in tilt) than a near mirror pose of the start. On the resected-tibia phantom
/// standing (frame 419 of the ten cycles), none of them ended in the other minimum within 20
/// iterations, one did within 40. Such starts are made on a few frames in a hundred.
const PRIOR_ITERATIONS_FACTOR: usize = 2;

/// Tilt (about the camera's x and y axes through the centroid, either way) of the starts at
/// the prior's depth: the two minima of the synthetic tray near standing lie 0.8° apart.
const PRIOR_TILT_RAD: f64 = 1.0 * std::f64::consts::PI / 180.0;

/// LM from each near mirror pose of `pose` within `max_rad` ([`near_mirrors`]), on `cost`
/// (the curve's rays) with the start's ray minimisers `hints`; where one beats the start by
/// the margin, the start is first re-fitted with its rays searched afresh (below), so that
/// a mirror wins on the image only against the start's own minimum.
fn near_mirror_fits(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    hints: &[[f64; 2]],
    max_rad: f64,
    params: &DepthParams,
    lm: &LmParams,
) -> MirrorFits {
    let mirrors: Vec<_> = near_mirrors(cost, pose, max_rad)
        .into_iter()
        .map(|m| (m, Vector3::zeros()))
        .collect();
    let mut evaluations = 1;
    let mut start_rmsd = cost
        .evaluate(pose, Hints::Shifted(hints, Vector3::zeros()), false)
        .rmsd_mm();
    let mut fits = restart_fits(
        cost,
        &mirrors,
        hints,
        start_rmsd,
        params,
        lm,
        params.mirror_iterations,
        &mut evaluations,
    );
    if fits
        .iter()
        .any(|f| f.0 < start_rmsd * (1.0 - params.mirror_margin))
    {
        // Before a mirror replaces the start, the start gets the same chance: LM from it
        // with the ray minimisers searched afresh (sparse global search). A tracking fit
        // follows each ray's minimisers from the frame before and ends at a loose tolerance;
        // near standing, where the tray is seen edge-on and a ray grazing the thin plate has
        // two minima close together, some of them can be left in the wrong one, and the
        // start's RMSD then overstates its basin's (measured on the synthetic chair rise: a
        // start at 0.179 mm whose minimum, searched afresh, is 0.145 mm, beside its mirror
        // at 0.149 mm, 4.2 mm away in depth). LM with the old minimisers does not find it
        // (0.179 after 20 iterations). The result is only compared, not taken: converged or
        // not, it bounds the start's own minimum from above.
        let own = solve(
            cost,
            pose,
            Hints::Sparse(Some(hints)),
            &restart_lm(params.mirror_iterations, lm),
        );
        evaluations += own.evaluations;
        tracing::debug!(
            start_rmsd_mm = start_rmsd,
            searched_afresh_mm = own.rmsd_mm,
            mirror_rmsd_mm = ?fits.iter().map(|f| f.0).collect::<Vec<_>>(),
            "a mirror fit beats the start: the start re-fitted with its rays searched afresh"
        );
        if own.rmsd_mm < start_rmsd {
            start_rmsd = own.rmsd_mm;
            fits.retain(|f| f.0 <= start_rmsd * (1.0 + params.mirror_margin));
        }
    }
    MirrorFits {
        start_rmsd,
        fits,
        evaluations,
    }
}

/// The fit [`choose_mirror`] takes instead of `pose` among the near mirror fits `first`
/// ([`near_mirror_fits`]) and, with a `prior`, the prior's own starts (below): the lowest if
/// its RMSD beats the start's by `params.mirror_margin`, unless the prior prefers another
/// within that margin of it; else one about as good as the start that the prior prefers. The
/// evaluations counted are this call's, not `first`'s.
///
/// A prior that finds the start implausible (by more than its gain) also gets LM started from
/// where it would have the pose: `pose` moved along F→G until the prior's deviation vanishes,
/// tilted by [`PRIOR_TILT_RAD`] either way about the camera's x and y axes. Seen exactly
/// edge-on a tray is its own mirror, and its second minimum lies a few mm away in depth with a
/// slight tilt the other way: LM from the mirror pose at the start's depth falls back into the
/// start's minimum (measured on the synthetic chair rise near standing, mirrors 0.5–1.7°
/// away), from the prior's depth and a tilt it reaches the other (0.8° away).
///
/// With a prior, the prior is asked only if the mirror fits leave the choice open.
fn mirror_restart(
    cost: &mut RayCost<'_>,
    pose: &Pose,
    hints: &[[f64; 2]],
    params: &DepthParams,
    lm: &LmParams,
    prior: Option<&MirrorPrior<'_>>,
    first: &MirrorFits,
) -> Restart {
    if first.fits.is_empty() && prior.is_none() {
        return Restart {
            evaluations: 0,
            better: None,
        };
    }
    let mut evaluations = 0;
    let start_rmsd = first.start_rmsd;
    let margin = params.mirror_margin;
    let mut fits = first.fits.clone();
    let decided = first.replace_start(params);
    let deviation = |p: &Pose| prior.and_then(|pr| (pr.deviation_mm)(p));
    let start_deviation = if decided { None } else { deviation(pose) };
    if let (Some(pr), Some(d0)) = (prior, start_deviation)
        && d0.abs() > pr.min_gain_mm
    {
        let starts = starts_by_prior(cost, pose, d0, &deviation);
        let more = restart_fits(
            cost,
            &starts,
            hints,
            start_rmsd,
            params,
            lm,
            params.mirror_iterations * PRIOR_ITERATIONS_FACTOR,
            &mut evaluations,
        );
        fits.extend(more);
    }
    let start_penalty = start_deviation.map(f64::abs);
    let scored: Vec<_> = fits
        .iter()
        .map(|f| {
            (
                f.0,
                start_penalty.and_then(|_| deviation(&f.1)).map(f64::abs),
            )
        })
        .collect();
    let min_gain = prior.map_or(0.0, |p| p.min_gain_mm);
    let better =
        choose_mirror(start_rmsd, start_penalty, &scored, margin, min_gain).map(|(i, why)| {
            let (_, p, l) = fits.swap_remove(i);
            (p, l, why)
        });
    Restart {
        evaluations,
        better,
    }
}

/// Starts where the prior would have `pose` (its deviation there `d0`): moved along F→G until
/// the deviation vanishes, and tilted either way about the camera's x and y axes; each with
/// the shift of the ray minimisers that goes with it. None if the deviation does not change
/// with depth.
fn starts_by_prior(
    cost: &RayCost<'_>,
    pose: &Pose,
    d0: f64,
    deviation: &dyn Fn(&Pose) -> Option<f64>,
) -> Vec<(Pose, Vector3<f64>)> {
    let g = cost.centroid_camera(pose).coords;
    let u = g / g.norm().max(1e-9);
    let Some(per_mm) = deviation(&moved(pose, &u, 1.0)).map(|d1| d1 - d0) else {
        return Vec::new();
    };
    if per_mm.abs() <= 0.1 {
        return Vec::new();
    }
    let offset = (-d0 / per_mm).clamp(-PRIOR_MAX_MOVE_MM, PRIOR_MAX_MOVE_MM);
    let there = moved(pose, &u, offset);
    let centroid = cost.map().centroid_model();
    let c = there * centroid;
    let mut starts = Vec::new();
    for axis in [Vector3::x_axis(), Vector3::y_axis()] {
        for sign in [-1.0, 1.0] {
            let rotation =
                UnitQuaternion::from_axis_angle(&axis, sign * PRIOR_TILT_RAD) * there.rotation;
            let t = c.coords - rotation * centroid.coords;
            starts.push((Pose::from_parts(t.into(), rotation), u * offset));
        }
    }
    starts
}

/// The lowest local minimum of a polynomial on [-1, 1]: a real root of the derivative with a
/// positive second derivative (Durand–Kerner on the derivative, Sec. II-D2).
pub fn polynomial_minimum(c: &[f64]) -> Option<f64> {
    if c.len() < 3 {
        return None;
    }
    let d1 = polynomial::derivative(c);
    let d2 = polynomial::derivative(&d1);
    polynomial::real_roots(&d1, 1e-8)
        .into_iter()
        .filter(|x| (-1.0..=1.0).contains(x) && polynomial::eval(&d2, *x) > 0.0)
        .min_by(|a, b| polynomial::eval(c, *a).total_cmp(&polynomial::eval(c, *b)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_image_decides_a_clear_mirror_and_the_prior_only_between_close_ones() {
        let (m, gain) = (0.1, 1.5);
        // 15 % better, and alone: taken on the image, whatever the penalties say.
        let clear = [(0.85, Some(9.0))];
        assert_eq!(
            choose_mirror(1.0, Some(0.0), &clear, m, gain),
            Some((0, MirrorChoice::Image))
        );
        // Within the margin either way: the prior decides, by at least the gain.
        for rmsd in [0.95, 1.05] {
            let close = [(rmsd, Some(0.4))];
            assert_eq!(
                choose_mirror(1.0, Some(3.5), &close, m, gain),
                Some((0, MirrorChoice::Prior))
            );
            assert_eq!(choose_mirror(1.0, Some(1.5), &close, m, gain), None);
            assert_eq!(choose_mirror(1.0, None, &close, m, gain), None);
            assert_eq!(
                choose_mirror(1.0, Some(3.5), &[(rmsd, None)], m, gain),
                None
            );
        }
        // Worse by more than the margin: never, however plausible.
        assert_eq!(
            choose_mirror(1.0, Some(9.0), &[(1.2, Some(0.0))], m, gain),
            None
        );
        // Of two close fits the prior takes the more plausible one.
        let two = [(0.97, Some(2.0)), (1.02, Some(0.5))];
        assert_eq!(
            choose_mirror(1.0, Some(4.0), &two, m, gain),
            Some((1, MirrorChoice::Prior))
        );
        // Of two fits that both beat the start clearly and lie within the margin of each
        // other, the prior takes the more plausible one, by at least the gain; one beyond the
        // margin of the best is not a candidate.
        let both = [(0.856, Some(4.4)), (0.861, Some(1.1)), (0.87, Some(4.4))];
        assert_eq!(
            choose_mirror(1.0, Some(4.6), &both, m, gain),
            Some((1, MirrorChoice::Prior))
        );
        let near = [(0.856, Some(2.0)), (0.861, Some(1.1))];
        assert_eq!(
            choose_mirror(1.0, Some(4.6), &near, m, gain),
            Some((0, MirrorChoice::Image))
        );
        let beyond = [(0.75, Some(4.4)), (0.861, Some(0.0))];
        assert_eq!(
            choose_mirror(1.0, Some(4.6), &beyond, m, gain),
            Some((0, MirrorChoice::Image))
        );
        assert_eq!(
            choose_mirror(1.0, None, &[(0.856, None), (0.861, None)], m, gain),
            Some((0, MirrorChoice::Image))
        );
    }

    #[test]
    fn polynomial_minimum_picks_the_lower_interior_minimum() {
        // f(x) = (x² - 0.25)² + 0.1x: minima near ±0.5, the one at -0.5 lower.
        let c = [0.0625, 0.1, -0.5, 0.0, 1.0];
        let x = polynomial_minimum(&c).unwrap();
        assert!((x + 0.52).abs() < 0.05, "{x}");
        // Monotonic on the window: no interior minimum.
        assert!(polynomial_minimum(&[0.0, 1.0, 0.1, 0.0, 0.0]).is_none());
    }
}
