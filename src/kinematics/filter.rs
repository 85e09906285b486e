//! Causal smoothing of the knee kinematics, for `/kinematics/filtered` beside the per-frame
//! `/kinematics`.
//!
//! Why one quantity and not all six: in a single-plane view the knee's medio-lateral axis
//! lies along the camera's line of sight, so the lateral shift is the difference of the two
//! components' depths, the poorly observed DOF of Sec. III. Its per-frame noise (0.55 mm RMS
//! on the synthetic chair rise, nearly white: lag-1 autocorrelation 0.13) exceeds the knee's
//! own motion between frames (the truth's frame-to-frame steps: SD 0.31 mm on the moving-knee
//! trial), so averaging frames gains more than the filter's lag costs. The other five come
//! from in-plane observations, and their noise is a fraction of their motion between frames
//! (internal rotation 0.18° against 0.37°, flexion 0.03° against 4°): there the lag costs
//! about what the averaging gains. Over both trials (`configs/chair_rise_cycles.toml`,
//! `configs/chair_rise_ml_motion.toml`) a constant-velocity filter takes the lateral shift's
//! RMSE from 0.55 to 0.43 mm and from 0.57 to 0.47 mm, and no setting tried improved any other
//! quantity by more than 0.004 (internal rotation, the moving knee); `docs/kinematics_filters.py`
//! repeats that analysis, and prints this filter's responses, on any recording.
//!
//! The filter per quantity is the constant-velocity Kalman filter with piecewise-constant
//! white acceleration (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to
//! Tracking and Navigation*, 2001, §6.3.3): state `[x, ẋ]`, transition over the real
//! interval `Δt` between the frames' capture times, process noise `σ_a² g gᵀ` with
//! `g = [Δt²/2, Δt]`. A ramp is followed without lag; an acceleration `a` leaves a
//! steady-state offset (about `0.033 s² · a` at 7.5 fps with the default settings).

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::KneeKinematics;

/// Noise model of one filtered quantity, in the config's units (degrees for an angle,
/// millimetres for a translation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DofFilterParams {
    /// SD of one frame's measurement (deg or mm).
    pub measurement_sd: f64,
    /// SD of the quantity's acceleration (deg/s² or mm/s²): how fast it may change course.
    /// Larger follows faster motion with less smoothing.
    pub acceleration_sd: f64,
}

/// Default per-frame SD of the lateral shift (mm): its error SD on the synthetic chair rise
/// (0.54 mm over ten realisations).
pub const LATERAL_SHIFT_SD_MM: f64 = 0.5;

/// Default acceleration SD of the lateral shift (mm/s²). Chosen between the still knee of
/// `chair_rise_cycles` (which a smaller value serves better: 3 mm/s² gives 0.37 mm) and the
/// knee moving across itself of `chair_rise_ml_motion` (best near 8–10 mm/s², 0.47 mm); it
/// follows a 2 mm step to within 10 % in 5 frames and a 3 mm shift over 0.5 s to within
/// 0.6 mm.
pub const LATERAL_SHIFT_ACCELERATION_MM_S2: f64 = 10.0;

/// `[kinematics_filter]` of a run config: which quantities `/kinematics/filtered` smooths.
/// The lateral shift is filtered with the defaults above unless its table says otherwise;
/// any other quantity only with a table of its own, and passes through unchanged without
/// one. `filtered = [...]` names the quantities to filter instead (each with settings: the
/// lateral shift's defaults, or a table), so that one can be filtered without the lateral
/// shift, whose defaults a table cannot remove. `enabled = false` writes no filtered channel
/// (without the lateral shift's filter it would repeat `/kinematics`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KinematicsFilterParams {
    /// Write `/kinematics/filtered` at all.
    pub enabled: bool,
    /// The quantities to filter, by their column names ([`KneeKinematics::COLUMNS`]); the
    /// others pass through whatever their tables say. `None`: every quantity with settings.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub filtered: Option<Vec<String>>,
    /// A gap between two frames with kinematics longer than this (s) restarts the filter
    /// from the next measurement rather than bridging it.
    pub max_gap_s: f64,
    /// Flexion (deg, deg/s²).
    pub flexion_deg: Option<DofFilterParams>,
    /// Varus–valgus (deg, deg/s²).
    pub varus_deg: Option<DofFilterParams>,
    /// Internal–external rotation (deg, deg/s²).
    pub internal_rotation_deg: Option<DofFilterParams>,
    /// Lateral shift (mm, mm/s²).
    pub lateral_shift_mm: Option<DofFilterParams>,
    /// Anterior drawer (mm, mm/s²).
    pub anterior_drawer_mm: Option<DofFilterParams>,
    /// Distraction (mm, mm/s²).
    pub distraction_mm: Option<DofFilterParams>,
}

impl Default for KinematicsFilterParams {
    fn default() -> Self {
        Self {
            enabled: true,
            filtered: None,
            max_gap_s: 1.0,
            flexion_deg: None,
            varus_deg: None,
            internal_rotation_deg: None,
            lateral_shift_mm: Some(DofFilterParams {
                measurement_sd: LATERAL_SHIFT_SD_MM,
                acceleration_sd: LATERAL_SHIFT_ACCELERATION_MM_S2,
            }),
            anterior_drawer_mm: None,
            distraction_mm: None,
        }
    }
}

impl KinematicsFilterParams {
    /// The six quantities' settings in [`KneeKinematics::COLUMNS`] order, as given.
    fn tables(&self) -> [Option<DofFilterParams>; 6] {
        [
            self.flexion_deg,
            self.varus_deg,
            self.internal_rotation_deg,
            self.lateral_shift_mm,
            self.anterior_drawer_mm,
            self.distraction_mm,
        ]
    }

    /// The settings of the quantities filtered ([`Self::filtered`]), `None` for the ones that
    /// pass through, in [`KneeKinematics::COLUMNS`] order.
    fn per_dof(&self) -> [Option<DofFilterParams>; 6] {
        let mut per_dof = self.tables();
        if let Some(names) = &self.filtered {
            for (name, p) in KneeKinematics::COLUMNS.iter().zip(per_dof.iter_mut()) {
                if !names.iter().any(|n| n == name) {
                    *p = None;
                }
            }
        }
        per_dof
    }

    /// Settings a filter cannot run with, named as the config spells them. The bounds keep
    /// every variance the filter forms finite (a measurement SD of 1e200 would square to
    /// infinity and turn the output into NaN mid-session).
    pub fn check(&self) -> Result<(), String> {
        if !(self.max_gap_s.is_finite() && self.max_gap_s > 0.0 && self.max_gap_s <= MAX_GAP_S) {
            return Err(format!(
                "kinematics_filter.max_gap_s = {} must be a number of seconds in (0, {MAX_GAP_S}]",
                self.max_gap_s
            ));
        }
        if let Some(names) = &self.filtered {
            let columns = KneeKinematics::COLUMNS.join(", ");
            if names.is_empty() {
                return Err(
                    "kinematics_filter.filtered = [] filters nothing: set enabled = false for no filtered channel"
                        .to_owned(),
                );
            }
            for (i, n) in names.iter().enumerate() {
                let Some(k) = KneeKinematics::COLUMNS.iter().position(|c| c == n) else {
                    return Err(format!(
                        "kinematics_filter.filtered names {n:?}, which is not one of {columns}"
                    ));
                };
                if names[..i].contains(n) {
                    return Err(format!("kinematics_filter.filtered names {n:?} twice"));
                }
                if self.tables()[k].is_none() {
                    return Err(format!(
                        "kinematics_filter.filtered names {n}, which has no settings: add a [kinematics_filter.{n}] table (measurement_sd, acceleration_sd)"
                    ));
                }
            }
        }
        for (name, p) in KneeKinematics::COLUMNS.iter().zip(self.tables()) {
            let Some(p) = p else { continue };
            for (what, v, max) in [
                ("measurement_sd", p.measurement_sd, MAX_MEASUREMENT_SD),
                ("acceleration_sd", p.acceleration_sd, MAX_ACCELERATION_SD),
            ] {
                if !(v.is_finite() && v > 0.0 && v <= max) {
                    return Err(format!(
                        "kinematics_filter.{name}.{what} = {v} must lie in (0, {max}]"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Largest `max_gap_s` (s): an hour; beyond it a session has ended.
const MAX_GAP_S: f64 = 3600.0;
/// Largest measurement SD (deg or mm): far beyond any tracker's noise.
const MAX_MEASUREMENT_SD: f64 = 100.0;
/// Largest acceleration SD (deg/s² or mm/s²): beyond it the filter passes measurements
/// through (gain ≈ 1), so more means nothing.
const MAX_ACCELERATION_SD: f64 = 1e5;

/// One quantity's constant-velocity Kalman filter (module doc), in internal units (rad, mm).
#[derive(Debug, Clone, Copy)]
struct ConstantVelocity {
    measurement_var: f64,
    acceleration_var: f64,
    /// Angles are filtered on the circle: the innovation is wrapped into (−π, π].
    angle: bool,
    /// `[value, rate]` and its covariance; `None` until the first measurement.
    state: Option<(Vector2<f64>, Matrix2<f64>)>,
}

/// Velocity variance of a fresh state, per measurement variance and s²: large enough that
/// the second measurement sets the rate (a two-point start), small enough to stay finite.
const FRESH_RATE_VAR_PER_S2: f64 = 1e4;

impl ConstantVelocity {
    fn new(p: DofFilterParams, angle: bool) -> Self {
        let scale = if angle { 1f64.to_radians() } else { 1.0 };
        Self {
            measurement_var: (p.measurement_sd * scale).powi(2),
            acceleration_var: (p.acceleration_sd * scale).powi(2),
            angle,
            state: None,
        }
    }

    fn reset(&mut self) {
        self.state = None;
    }

    /// Takes measurement `z`, `dt_s` after the previous one, and returns the filtered value.
    fn update(&mut self, z: f64, dt_s: f64) -> f64 {
        let Some((x, p)) = self.state else {
            let x = Vector2::new(z, 0.0);
            let p = Matrix2::new(
                self.measurement_var,
                0.0,
                0.0,
                FRESH_RATE_VAR_PER_S2 * self.measurement_var,
            );
            self.state = Some((x, p));
            return z;
        };
        let f = Matrix2::new(1.0, dt_s, 0.0, 1.0);
        let g = Vector2::new(0.5 * dt_s * dt_s, dt_s);
        let x = f * x;
        let p = f * p * f.transpose() + g * g.transpose() * self.acceleration_var;
        let mut innovation = z - x[0];
        if self.angle {
            innovation = wrap_pi(innovation);
        }
        let s = p[(0, 0)] + self.measurement_var;
        let k = p.column(0) / s;
        let mut x = x + k * innovation;
        let p = p - k * p.row(0);
        if self.angle {
            x[0] = wrap_pi(x[0]);
        }
        self.state = Some((x, p));
        x[0]
    }
}

/// `a` wrapped into (−π, π].
fn wrap_pi(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// The causal filter behind `/kinematics/filtered`: fed each frame's kinematics in capture
/// order, returns the filtered kinematics of that frame (quantities without settings pass
/// through).
#[derive(Debug, Clone)]
pub struct KinematicsFilter {
    dofs: [Option<ConstantVelocity>; 6],
    max_gap_ns: u64,
    last_time_ns: Option<u64>,
}

impl KinematicsFilter {
    /// A filter with `params`, which [`KinematicsFilterParams::check`] should have passed: a
    /// setting it refuses gives non-finite output (never a panic), and a `max_gap_s` it
    /// refuses restarts the filter on every frame.
    pub fn new(params: &KinematicsFilterParams) -> Self {
        let per_dof = params.per_dof();
        let dofs = std::array::from_fn(|i| {
            let angle = KneeKinematics::COLUMNS[i].ends_with("_deg");
            per_dof[i].map(|p| ConstantVelocity::new(p, angle))
        });
        Self {
            dofs,
            max_gap_ns: (params.max_gap_s * 1e9) as u64,
            last_time_ns: None,
        }
    }

    /// Forgets the past: the next measurement starts the filter afresh. For a track that was
    /// lost and re-initialised, whose new poses the old state must not pull back.
    pub fn reset(&mut self) {
        self.last_time_ns = None;
        for d in self.dofs.iter_mut().flatten() {
            d.reset();
        }
    }

    /// The filtered kinematics of the frame captured at `time_ns` whose per-frame kinematics
    /// are `measured`. A frame earlier than the last one (a new session in one stream), or
    /// after a gap longer than the settings' `max_gap_s`, restarts the filter; one at the
    /// same instant is a second measurement of it.
    pub fn update(&mut self, time_ns: u64, measured: &KneeKinematics) -> KneeKinematics {
        let dt_ns = match self.last_time_ns {
            Some(last) if time_ns >= last && time_ns - last <= self.max_gap_ns => time_ns - last,
            _ => {
                self.reset();
                0
            }
        };
        self.last_time_ns = Some(time_ns);
        let dt_s = dt_ns as f64 * 1e-9;
        let mut values = measured.as_rad_mm();
        for (v, d) in values.iter_mut().zip(self.dofs.iter_mut()) {
            if let Some(d) = d {
                *v = d.update(*v, dt_s);
            }
        }
        KneeKinematics::from_rad_mm(values)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FRAME_NS: u64 = 133_333_333;

    fn lateral(shift_mm: f64) -> KneeKinematics {
        KneeKinematics {
            flexion_rad: 0.3,
            lateral_shift_mm: shift_mm,
            ..Default::default()
        }
    }

    /// Deterministic zero-mean noise of unit variance (a fixed LCG; no test RNG needed).
    fn noise(n: usize) -> Vec<f64> {
        let mut s: u64 = 0x2545_f491_4f6c_dd1d;
        (0..n)
            .map(|_| {
                // Sum of 12 uniforms − 6: near-Gaussian, unit variance.
                (0..12)
                    .map(|_| {
                        s = s
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        (s >> 11) as f64 / (1u64 << 53) as f64
                    })
                    .sum::<f64>()
                    - 6.0
            })
            .collect()
    }

    #[test]
    fn the_filter_averages_lateral_shift_noise_and_passes_the_rest_through() {
        let mut f = KinematicsFilter::new(&KinematicsFilterParams::default());
        let e = noise(400);
        let mut sq = (0.0, 0.0);
        for (k, e) in e.iter().enumerate() {
            let measured = lateral(1.0 + LATERAL_SHIFT_SD_MM * e);
            let out = f.update(k as u64 * FRAME_NS, &measured);
            assert_eq!(out.flexion_rad, measured.flexion_rad);
            assert_eq!(out.distraction_mm, measured.distraction_mm);
            if k >= 50 {
                sq.0 += (measured.lateral_shift_mm - 1.0).powi(2);
                sq.1 += (out.lateral_shift_mm - 1.0).powi(2);
            }
        }
        let (raw, filtered) = (sq.0.sqrt(), sq.1.sqrt());
        // The default settings' steady state is the α–β filter with α ≈ 0.57, β ≈ 0.23, which
        // takes white noise's SD to 0.69 of itself.
        let ratio = filtered / raw;
        assert!(
            (0.62..0.76).contains(&ratio),
            "filtered {filtered:.3} against raw {raw:.3}: ratio {ratio:.3}, expected ≈ 0.69"
        );
    }

    #[test]
    fn a_ramp_is_followed_without_lag_and_a_step_settles_within_five_frames() {
        let mut f = KinematicsFilter::new(&KinematicsFilterParams::default());
        // 4 mm/s for 40 frames: no steady-state offset on a ramp.
        let mut out = 0.0;
        for k in 0..40u64 {
            let shift = 4.0 * k as f64 / 7.5;
            out = f.update(k * FRAME_NS, &lateral(shift)).lateral_shift_mm - shift;
        }
        assert!(out.abs() < 1e-3, "ramp offset {out:.4} mm");

        let mut f = KinematicsFilter::new(&KinematicsFilterParams::default());
        let outs: Vec<f64> = (0..30u64)
            .map(|k| {
                let shift = if k >= 10 { 2.0 } else { 0.0 };
                f.update(k * FRAME_NS, &lateral(shift)).lateral_shift_mm
            })
            .collect();
        let settled = (10..30)
            .find(|&k| outs[k..].iter().all(|v| (v - 2.0).abs() < 0.2))
            .map(|k| k - 10);
        assert!(
            settled.is_some_and(|n| n <= 5),
            "a 2 mm step settled within 10 % after {settled:?} frames: {outs:?}"
        );
        assert!(
            outs[10] > 0.5,
            "the step's first frame moved only {}",
            outs[10]
        );
    }

    #[test]
    fn a_long_gap_or_a_reset_restarts_from_the_measurement() {
        let mut f = KinematicsFilter::new(&KinematicsFilterParams::default());
        for k in 0..20u64 {
            f.update(k * FRAME_NS, &lateral(0.0));
        }
        // 1.2 s later (beyond max_gap_s): the new value is taken as it is.
        let t = 19 * FRAME_NS + 1_200_000_000;
        assert_eq!(f.update(t, &lateral(3.0)).lateral_shift_mm, 3.0);
        // From there on it is filtered again: a settled state is not thrown by one frame.
        let mut t = t;
        for _ in 0..10 {
            t += FRAME_NS;
            f.update(t, &lateral(3.0));
        }
        t += FRAME_NS;
        assert!(f.update(t, &lateral(0.0)).lateral_shift_mm > 0.5);
        f.reset();
        assert_eq!(
            f.update(t + FRAME_NS, &lateral(-2.0)).lateral_shift_mm,
            -2.0
        );
        // Time going backwards (a new session in one stream) restarts it too.
        assert_eq!(f.update(0, &lateral(5.0)).lateral_shift_mm, 5.0);
        // A second measurement of the same instant is averaged in, not a restart.
        let same = f.update(0, &lateral(7.0)).lateral_shift_mm;
        assert!(same > 5.0 && same < 7.0, "{same}");
    }

    #[test]
    fn a_filtered_angle_crosses_the_half_turn_on_the_circle() {
        let params = KinematicsFilterParams {
            internal_rotation_deg: Some(DofFilterParams {
                measurement_sd: 1.0,
                acceleration_sd: 50.0,
            }),
            ..Default::default()
        };
        let mut f = KinematicsFilter::new(&params);
        let pi = std::f64::consts::PI;
        for k in 0..10u64 {
            // Alternating just either side of ±180°: the mean is 180°, not 0°.
            let a = if k % 2 == 0 { pi - 0.01 } else { -pi + 0.01 };
            let k_in = KneeKinematics {
                internal_rotation_rad: a,
                ..Default::default()
            };
            let out = f.update(k * FRAME_NS, &k_in).internal_rotation_rad;
            assert!(out.abs() > pi - 0.05, "frame {k}: {out}");
        }
    }

    #[test]
    fn settings_that_cannot_filter_are_refused_by_name() {
        let mut p = KinematicsFilterParams::default();
        assert!(p.check().is_ok());
        p.lateral_shift_mm = Some(DofFilterParams {
            measurement_sd: 0.0,
            acceleration_sd: 10.0,
        });
        let e = p.check().unwrap_err();
        assert!(e.contains("lateral_shift_mm.measurement_sd"), "{e}");
        // Large enough to square to infinity: refused rather than NaN later.
        p.lateral_shift_mm = Some(DofFilterParams {
            measurement_sd: 1e200,
            acceleration_sd: 10.0,
        });
        assert!(p.check().is_err());
        let p = KinematicsFilterParams {
            max_gap_s: f64::NAN,
            ..Default::default()
        };
        assert!(p.check().unwrap_err().contains("max_gap_s"));
    }

    /// `filtered` names what is smoothed: here flexion alone, the lateral shift (which has
    /// settings by default) passing through as measured; names it cannot use are refused.
    #[test]
    fn the_filtered_list_picks_the_quantities_and_names_its_errors() {
        let table: KinematicsFilterParams = match toml::from_str(
            "filtered = [\"flexion_deg\"]\n[flexion_deg]\nmeasurement_sd = 0.5\nacceleration_sd = 10.0\n",
        ) {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        assert_eq!(table.check(), Ok(()));
        let mut f = KinematicsFilter::new(&table);
        let e = noise(200);
        let mut smoothed = false;
        for (k, e) in e.iter().enumerate() {
            let measured = KneeKinematics {
                flexion_rad: (20.0 + 0.5 * e).to_radians(),
                lateral_shift_mm: 1.0 + 0.5 * e,
                ..Default::default()
            };
            let out = f.update(k as u64 * FRAME_NS, &measured);
            assert_eq!(out.lateral_shift_mm, measured.lateral_shift_mm, "frame {k}");
            smoothed |= (out.flexion_rad - measured.flexion_rad).abs() > 1e-6;
        }
        assert!(smoothed, "flexion passed through unfiltered");

        let refused = |names: &[&str]| -> String {
            let p = KinematicsFilterParams {
                filtered: Some(names.iter().map(|n| n.to_string()).collect()),
                ..Default::default()
            };
            p.check().err().unwrap_or_default()
        };
        assert!(refused(&["flexion"]).contains("\"flexion\", which is not one of flexion_deg"));
        assert!(refused(&["lateral_shift_mm", "lateral_shift_mm"]).contains("twice"));
        assert!(refused(&["varus_deg"]).contains("add a [kinematics_filter.varus_deg] table"));
        assert!(refused(&[]).contains("enabled = false"));
        assert_eq!(refused(&["lateral_shift_mm"]), "");
    }
}
