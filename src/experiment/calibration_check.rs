//! `experiment calibration-check`: calibrate the synthetic world's fluoroscope from its
//! bead-grid and cage frames alone and score the result against the truth the world knows
//! (issue 4's figures: residual after correction ≤ 0.2 px RMS, principal distance within
//! 2 mm, principal point within 1 mm, frame correction ≤ 5 ms).
//!
//! * **Bead residual**: `|C(bead.distorted_pixel) − bead.ideal_pixel|` over the grid's truth
//!   beads, `C` the fitted correction.
//! * **Dense residual**: the same over a 4-pixel grid of ideal positions, distorted by the
//!   world's own model ([`crate::imaging::distortion::DistortionModel::distort_px`]), inside
//!   the disk the calibration covers.
//! * **Shape residual**: the dense residual after removing the best similarity (what a
//!   different choice of the corrected frame's scale/rotation could not change).
//! * **Intrinsics** vs [`crate::synthetic::xray::XrayRenderer::scope`].
//! * **Undistortion time**: median over 30 full frames on one thread.

use std::time::Instant;

use nalgebra::{Matrix2, Point2, Vector2};
use serde::Serialize;

use crate::imaging::calibration::distortion_fit::OrderScore;
use crate::imaging::calibration::{
    CageGeometry, CalibrationError, IntrinsicsParams, calibrate_distortion, calibrate_intrinsics,
};
use crate::imaging::correction::{CorrectionError, Undistorter};
use crate::imaging::{Fluoroscope, GrayFrame};
use crate::synthetic::world::{SynthSettings, SyntheticWorld, WorldError};

use super::stats::{median, percentile};

/// Why the check could not run.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationCheckError {
    /// The world could not be built or rendered.
    #[error(transparent)]
    World(#[from] WorldError),
    /// A calibration failed.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// The correction could not be built or applied.
    #[error(transparent)]
    Correction(#[from] CorrectionError),
}

/// The figures of one check.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationCheckReport {
    /// Seed of the world.
    pub seed: u64,
    /// Open-field quanta per pixel.
    pub dose_quanta: f64,
    /// Frame size.
    pub width_px: u32,
    /// Frame size.
    pub height_px: u32,
    /// Grid beads in the truth / detected / used in the fit.
    pub grid_beads: [usize; 3],
    /// Fitted order.
    pub order: u32,
    /// Held-out residual per order.
    pub order_scores: Vec<OrderScore>,
    /// Fit residual (pixels): RMS, max.
    pub fit_residual_px: [f64; 2],
    /// Truth-bead residual after correction (pixels): RMS, max.
    pub bead_residual_px: [f64; 2],
    /// Dense residual after correction (pixels): RMS, max; and the number of points.
    pub dense_residual_px: [f64; 2],
    /// Points of the dense check.
    pub dense_points: usize,
    /// Dense residual with the best similarity removed (pixels): RMS, max.
    pub shape_residual_px: [f64; 2],
    /// Round trip `C⁻¹(C(x)) − x` (pixels): RMS, max.
    pub round_trip_px: [f64; 2],
    /// True geometry.
    pub truth: Fluoroscope,
    /// Calibrated geometry.
    pub calibrated: Fluoroscope,
    /// Calibrated geometry from the DLT alone.
    pub dlt: Fluoroscope,
    /// Principal distance error (mm, calibrated − truth).
    pub principal_distance_error_mm: f64,
    /// Principal point error (mm, distance).
    pub principal_point_error_mm: f64,
    /// Cage reprojection RMS (pixels).
    pub reprojection_rms_px: f64,
    /// Cage beads used per plate.
    pub cage_beads_used: [usize; 2],
    /// Undistortion of one full frame, one thread (ms): median, p90.
    pub undistort_ms: [f64; 2],
    /// The same on two threads, as the correction stage runs it (ms): median, p90.
    pub undistort_two_threads_ms: [f64; 2],
    /// Building the remap table (ms).
    pub remap_build_ms: f64,
}

impl CalibrationCheckReport {
    /// Whether each target is met: bead and dense residual ≤ 0.2 px RMS, PD ≤ 2 mm, PP ≤ 1 mm,
    /// correction ≤ 5 ms.
    pub fn targets_met(&self) -> [(&'static str, bool); 4] {
        [
            (
                "residual after correction ≤ 0.2 px RMS",
                self.bead_residual_px[0] <= 0.2 && self.dense_residual_px[0] <= 0.2,
            ),
            (
                "principal distance within 2 mm",
                self.principal_distance_error_mm.abs() <= 2.0,
            ),
            (
                "principal point within 1 mm",
                self.principal_point_error_mm <= 1.0,
            ),
            ("frame correction ≤ 5 ms", self.undistort_ms[0] <= 5.0),
        ]
    }

    /// The report as a text table.
    pub fn table(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "calibration check: synthetic world seed {}, dose {} quanta/px, {}×{} frames",
            self.seed, self.dose_quanta, self.width_px, self.height_px
        );
        let _ = writeln!(
            s,
            "distortion: grid beads truth {} / detected {} / used {}; order {} (held-out RMS: {})",
            self.grid_beads[0],
            self.grid_beads[1],
            self.grid_beads[2],
            self.order,
            self.order_scores
                .iter()
                .map(|o| format!("n={} {:.4} px", o.order, o.held_out_rms_px))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let row = |s: &mut String, what: &str, v: [f64; 2], unit: &str| {
            let _ = writeln!(s, "  {what:<44} {:>9.4} {:>9.4} {unit}", v[0], v[1]);
        };
        let _ = writeln!(s, "  {:<44} {:>9} {:>9}", "", "RMS", "max");
        row(
            &mut s,
            "fit residual (bead centroids)",
            self.fit_residual_px,
            "px",
        );
        row(
            &mut s,
            "|C(distorted) − ideal|, truth beads",
            self.bead_residual_px,
            "px",
        );
        row(
            &mut s,
            &format!(
                "|C(distorted) − ideal|, dense ({} points)",
                self.dense_points
            ),
            self.dense_residual_px,
            "px",
        );
        row(
            &mut s,
            "  same, best similarity removed",
            self.shape_residual_px,
            "px",
        );
        row(&mut s, "round trip C⁻¹(C(x)) − x", self.round_trip_px, "px");
        let _ = writeln!(
            s,
            "intrinsics ({} + {} cage beads, reprojection {:.4} px RMS):",
            self.cage_beads_used[0], self.cage_beads_used[1], self.reprojection_rms_px
        );
        let _ = writeln!(
            s,
            "  {:<22} {:>12} {:>12} {:>12}",
            "", "truth", "calibrated", "DLT only"
        );
        let f = |s: &mut String, what: &str, t: f64, c: f64, d: f64| {
            let _ = writeln!(s, "  {what:<22} {t:>12.3} {c:>12.3} {d:>12.3}");
        };
        f(
            &mut s,
            "principal distance mm",
            self.truth.principal_distance_mm,
            self.calibrated.principal_distance_mm,
            self.dlt.principal_distance_mm,
        );
        f(
            &mut s,
            "offset x mm",
            self.truth.principal_offset_x_mm,
            self.calibrated.principal_offset_x_mm,
            self.dlt.principal_offset_x_mm,
        );
        f(
            &mut s,
            "offset y mm",
            self.truth.principal_offset_y_mm,
            self.calibrated.principal_offset_y_mm,
            self.dlt.principal_offset_y_mm,
        );
        let _ = writeln!(
            s,
            "  principal distance error {:+.3} mm, principal point error {:.3} mm",
            self.principal_distance_error_mm, self.principal_point_error_mm
        );
        let _ = writeln!(
            s,
            "undistort one {}×{} frame, one thread: median {:.2} ms, p90 {:.2} ms; two threads (the correction stage): median {:.2} ms, p90 {:.2} ms (remap table built in {:.0} ms)",
            self.width_px,
            self.height_px,
            self.undistort_ms[0],
            self.undistort_ms[1],
            self.undistort_two_threads_ms[0],
            self.undistort_two_threads_ms[1],
            self.remap_build_ms
        );
        for (what, ok) in self.targets_met() {
            let _ = writeln!(s, "  [{}] {what}", if ok { "met" } else { "NOT met" });
        }
        s
    }
}

fn rms_max(v: &[f64]) -> [f64; 2] {
    if v.is_empty() {
        return [0.0, 0.0];
    }
    [
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt(),
        v.iter().copied().fold(0.0, f64::max),
    ]
}

/// Residuals of `a ≈ s·R·b + t` after the best similarity.
fn similarity_residuals(a: &[Point2<f64>], b: &[Point2<f64>]) -> Vec<f64> {
    let n = a.len().max(1) as f64;
    let ca = a.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / n;
    let cb = b.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / n;
    // Complex least squares: (a − ca) ≈ z (b − cb).
    let (mut re, mut im, mut den) = (0.0, 0.0, 0.0);
    for (p, q) in a.iter().zip(b) {
        let (x, y) = (p.coords - ca, q.coords - cb);
        re += x.x * y.x + x.y * y.y;
        im += x.y * y.x - x.x * y.y;
        den += y.norm_squared();
    }
    let (zr, zi) = (re / den.max(1e-300), im / den.max(1e-300));
    let m = Matrix2::new(zr, -zi, zi, zr);
    a.iter()
        .zip(b)
        .map(|(p, q)| ((p.coords - ca) - m * (q.coords - cb)).norm())
        .collect()
}

/// Runs the check on the default synthetic world with `seed` and, if given, `dose_quanta`.
pub fn run(
    seed: u64,
    dose_quanta: Option<f64>,
) -> Result<CalibrationCheckReport, CalibrationCheckError> {
    let mut settings = SynthSettings {
        frames: 1,
        seed,
        ..SynthSettings::default()
    };
    if let Some(d) = dose_quanta {
        settings.xray.dose_quanta = d;
    }
    let mut world = SyntheticWorld::new(settings)?;
    let [grid, cage] = world.phantoms();
    let grid_frame = world.render_phantom(&grid, 0)?;
    let cage_frame = world.render_phantom(&cage, 1)?;
    let truth = *world.renderer().scope();
    let model = *world.renderer().distortion();
    let (w, h) = (truth.width_px, truth.height_px);

    let fit = calibrate_distortion(
        &grid_frame,
        "synthetic bead grid",
        grid.truth.pitch_mm,
        &Default::default(),
    )?;
    let cal = &fit.calibration;
    let bead_res: Vec<f64> = grid
        .truth
        .beads
        .iter()
        .map(|b| {
            (cal.correct(&Point2::from(b.distorted_pixel)) - Point2::from(b.ideal_pixel)).norm()
        })
        .collect();
    let (mut ideal, mut corrected) = (Vec::new(), Vec::new());
    for j in (0..h).step_by(4) {
        for i in (0..w).step_by(4) {
            let p = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
            let d = model.distort_px(&p, w, h);
            if cal.is_calibrated_at(&d) {
                ideal.push(p);
                corrected.push(cal.correct(&d));
            }
        }
    }
    let dense: Vec<f64> = ideal
        .iter()
        .zip(&corrected)
        .map(|(a, b)| (a - b).norm())
        .collect();
    let shape = similarity_residuals(&ideal, &corrected);

    let started = Instant::now();
    let undistorter = Undistorter::new(cal)?;
    let remap_build_ms = started.elapsed().as_secs_f64() * 1e3;
    let mut out = GrayFrame::zeros(w, h, grid_frame.bits);
    let mut times = Vec::new();
    for _ in 0..31 {
        let t = Instant::now();
        undistorter.undistort_into(&cage_frame, &mut out)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.remove(0); // the first touches cold pages
    let mut two = Vec::new();
    for _ in 0..30 {
        let t = Instant::now();
        undistorter.undistort_samples_on(cage_frame.view(), &mut out.pixels, 2)?;
        two.push(t.elapsed().as_secs_f64() * 1e3);
    }

    let intr = calibrate_intrinsics(
        &cage_frame,
        "synthetic calibration cage",
        &CageGeometry::from_truth(&cage.truth),
        &undistorter,
        &IntrinsicsParams {
            pixel_pitch_mm: truth.pixel_pitch_mm,
            ..IntrinsicsParams::default()
        },
    )?;
    let c = intr.fluoroscope;
    Ok(CalibrationCheckReport {
        seed,
        dose_quanta: world.settings().xray.dose_quanta,
        width_px: w,
        height_px: h,
        grid_beads: [grid.truth.beads.len(), fit.beads.len(), cal.beads_used],
        order: cal.order,
        order_scores: fit.order_scores.clone(),
        fit_residual_px: [cal.rms_residual_px, cal.max_residual_px],
        bead_residual_px: rms_max(&bead_res),
        dense_residual_px: rms_max(&dense),
        dense_points: dense.len(),
        shape_residual_px: rms_max(&shape),
        round_trip_px: [fit.round_trip_rms_px, cal.round_trip_max_px],
        truth,
        calibrated: c,
        dlt: intr.dlt_fluoroscope,
        principal_distance_error_mm: c.principal_distance_mm - truth.principal_distance_mm,
        principal_point_error_mm: (c.principal_offset_x_mm - truth.principal_offset_x_mm)
            .hypot(c.principal_offset_y_mm - truth.principal_offset_y_mm),
        reprojection_rms_px: intr.reprojection_rms_px,
        cage_beads_used: intr.beads_used,
        undistort_ms: [median(&times), percentile(&times, 90.0)],
        undistort_two_threads_ms: [median(&two), percentile(&two, 90.0)],
        remap_build_ms,
    })
}
