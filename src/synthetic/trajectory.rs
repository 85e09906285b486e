//! A chair rise seen in a lateral fluoroscopic view: knee kinematics of a total knee
//! replacement and the motion of the leg through the field (`../shared/notes/algorithms.md`
//! §8).
//!
//! * Flexion falls from about 90° to near 0° along a minimum-jerk profile
//!   `s(τ) = 10τ³ − 15τ⁴ + 6τ⁵` over the rise, with short holds before and after (sit-to-stand
//!   after TKA starts at ≈ 82–84°, Farquhar et al. 2009).
//! * Tibial internal rotation follows flexion with a screw-home at the end, varus stays near
//!   1°, the femur rolls back on the tibia in flexion (medial-pivot/roll-back pattern), with a
//!   medio-lateral shift (by default a small arc over the rise; settable, so that a trial can
//!   move across the knee by millimetres) and 2 Hz-limited jitter of 0.2°/0.1 mm.
//! * The femur rests on the insert: the distraction along the tibial axis is set each frame
//!   so that the lowest point of the femoral component touches the insert surface.
//! * World motion: the ankle is fixed, the shank tilts forward towards seat-off and back to
//!   vertical; the whole leg wobbles out of plane (±3° axial turn, ±1.5° abduction) so the
//!   components' depth changes by about ±10 mm through the trial.
//!
//! Femur pose = tibia pose ∘ the relative pose from the joint coordinate system
//! ([`crate::kinematics::tibial_from_femoral`]).

use std::f64::consts::PI;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::kinematics::{KneeKinematics, Side, tibial_from_femoral};
use crate::model::TriMesh;
use crate::pose::Pose;
use crate::rng::Rng;

/// Settings of the synthetic chair rise (angles in degrees: this is an input file's view).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChairRise {
    /// Knee flexion while seated (degrees).
    pub flexion_start_deg: f64,
    /// Knee flexion when standing (degrees).
    pub flexion_end_deg: f64,
    /// Duration of the rise itself (s).
    pub rise_duration_s: f64,
    /// Still time before the rise starts (s); the same hold follows it.
    pub hold_s: f64,
    /// Distance from the focus to the knee (mm).
    pub knee_distance_mm: f64,
    /// Ankle-to-knee length of the shank (mm).
    pub shank_length_mm: f64,
    /// Thickness of the polyethylene insert above the tray platform (mm).
    pub insert_thickness_mm: f64,
    /// Peak-to-zero amplitude of the leg's out-of-plane axial wobble (degrees).
    pub axial_wobble_deg: f64,
    /// Amplitude of the leg's abduction wobble, which moves the knee in depth (degrees).
    pub abduction_wobble_deg: f64,
    /// Peak of the lateral shift's arc over the rise, zero seated and standing (mm).
    pub lateral_shift_arc_mm: f64,
    /// Change of the lateral shift from seated to standing, along the flexion's profile (mm).
    /// Zero by default: the benchmark's knee hardly moves across itself, which a trial that
    /// tests how the tracker follows mediolateral motion sets otherwise.
    pub lateral_shift_change_mm: f64,
    /// RMS of the lateral shift's 2 Hz-limited jitter (mm), when `jitter` is on.
    pub lateral_shift_jitter_mm: f64,
    /// Add 2 Hz-limited kinematic jitter.
    pub jitter: bool,
}

impl Default for ChairRise {
    fn default() -> Self {
        Self {
            flexion_start_deg: 90.0,
            flexion_end_deg: 2.0,
            rise_duration_s: 3.3,
            hold_s: 0.2,
            knee_distance_mm: 850.0,
            shank_length_mm: 400.0,
            insert_thickness_mm: 10.0,
            axial_wobble_deg: 3.0,
            abduction_wobble_deg: 1.5,
            lateral_shift_arc_mm: 0.5,
            lateral_shift_change_mm: 0.0,
            lateral_shift_jitter_mm: 0.1,
            jitter: true,
        }
    }
}

/// A chair-rise setting that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("chair-rise setting {name} = {value} is not valid: {why}")]
pub struct TrajectoryError {
    /// Setting name.
    pub name: &'static str,
    /// Its value.
    pub value: f64,
    /// What it must satisfy.
    pub why: &'static str,
}

/// One frame's ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthFrame {
    /// Frame number from 0.
    pub index: usize,
    /// Time since the first frame (s).
    pub time_s: f64,
    /// Femoral component pose.
    pub camera_from_femoral: Pose,
    /// Tibial component pose.
    pub camera_from_tibial: Pose,
    /// Knee kinematics between them (right knee).
    pub kinematics: KneeKinematics,
}

/// Minimum-jerk position profile on `[0, 1]`.
fn minimum_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

/// Band-limited jitter: a few sinusoids below 2 Hz with random phases, unit RMS.
#[derive(Debug, Clone)]
struct Jitter {
    terms: Vec<(f64, f64)>,
}

impl Jitter {
    fn new(rng: &mut Rng) -> Self {
        let terms = (0..4)
            .map(|k| {
                (
                    0.4 + 0.45 * k as f64 + 0.1 * rng.uniform(),
                    rng.uniform() * 2.0 * PI,
                )
            })
            .collect();
        Self { terms }
    }

    fn at(&self, time_s: f64) -> f64 {
        // Each term has RMS 1/√2; four of them sum to RMS √2, scaled back to 1.
        self.terms
            .iter()
            .map(|&(hz, phase)| (2.0 * PI * hz * time_s + phase).sin())
            .sum::<f64>()
            / 2f64.sqrt()
    }
}

impl ChairRise {
    /// Checks the settings, naming the first bad one.
    pub fn validate(&self) -> Result<(), TrajectoryError> {
        let check = |name: &'static str, value: f64, ok: bool, why: &'static str| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(TrajectoryError { name, value, why })
            }
        };
        check(
            "flexion_start_deg",
            self.flexion_start_deg,
            (0.0..=140.0).contains(&self.flexion_start_deg),
            "must be 0 to 140°",
        )?;
        check(
            "flexion_end_deg",
            self.flexion_end_deg,
            (-10.0..=140.0).contains(&self.flexion_end_deg),
            "must be −10 to 140°",
        )?;
        check(
            "rise_duration_s",
            self.rise_duration_s,
            self.rise_duration_s > 0.1 && self.rise_duration_s < 600.0,
            "must be 0.1 to 600 s",
        )?;
        check(
            "hold_s",
            self.hold_s,
            (0.0..600.0).contains(&self.hold_s),
            "must be 0 to 600 s",
        )?;
        check(
            "knee_distance_mm",
            self.knee_distance_mm,
            self.knee_distance_mm > 100.0 && self.knee_distance_mm < 5000.0,
            "must be 100 to 5000 mm",
        )?;
        check(
            "shank_length_mm",
            self.shank_length_mm,
            self.shank_length_mm > 100.0 && self.shank_length_mm < 1000.0,
            "must be 100 to 1000 mm",
        )?;
        check(
            "insert_thickness_mm",
            self.insert_thickness_mm,
            (0.0..40.0).contains(&self.insert_thickness_mm),
            "must be 0 to 40 mm",
        )?;
        check(
            "axial_wobble_deg",
            self.axial_wobble_deg,
            (0.0..=20.0).contains(&self.axial_wobble_deg),
            "must be 0 to 20°",
        )?;
        check(
            "abduction_wobble_deg",
            self.abduction_wobble_deg,
            (0.0..=20.0).contains(&self.abduction_wobble_deg),
            "must be 0 to 20°",
        )?;
        // A knee replacement's insert holds the femur on the tibia to within millimetres
        // across the knee; more would take the condyles off the insert.
        check(
            "lateral_shift_arc_mm",
            self.lateral_shift_arc_mm,
            (-10.0..=10.0).contains(&self.lateral_shift_arc_mm),
            "must be −10 to 10 mm",
        )?;
        check(
            "lateral_shift_change_mm",
            self.lateral_shift_change_mm,
            (-10.0..=10.0).contains(&self.lateral_shift_change_mm),
            "must be −10 to 10 mm",
        )?;
        check(
            "lateral_shift_jitter_mm",
            self.lateral_shift_jitter_mm,
            (0.0..=2.0).contains(&self.lateral_shift_jitter_mm),
            "must be 0 to 2 mm",
        )
    }

    /// Ground truth for `frames` frames at `fps`, jitter drawn from `seed`, with the femur
    /// resting on the insert (`femoral_mesh` finds its lowest point).
    pub fn frames(
        &self,
        frames: usize,
        fps: f64,
        seed: u64,
        femoral_mesh: &TriMesh,
    ) -> Result<Vec<TruthFrame>, TrajectoryError> {
        self.validate()?;
        if !(fps.is_finite() && fps > 0.0 && fps <= 1000.0) {
            return Err(TrajectoryError {
                name: "fps",
                value: fps,
                why: "must be above 0 and at most 1000 frames/s",
            });
        }
        let mut rng = Rng::seed_from_u64(seed ^ 0x6368_6169_7272_6973);
        let jitters: Vec<Jitter> = (0..6).map(|_| Jitter::new(&mut rng)).collect();
        let jitter_scale = if self.jitter { 1.0 } else { 0.0 };
        let deg = |d: f64| d.to_radians();

        let lateral = Rotation3::from_matrix_unchecked(Matrix3::new(
            0.0, 1.0, 0.0, //
            0.0, 0.0, 1.0, //
            1.0, 0.0, 0.0,
        ));
        let lateral = UnitQuaternion::from_rotation_matrix(&lateral);
        // Tibial pose with the ankle at the origin (shank 5° forward seated, ≈ 15° near
        // seat-off, vertical standing; out-of-plane wobble). The ankle is placed afterwards so
        // that the middle of the knee's path sits on the principal ray at the requested distance.
        let leg_at = |time_s: f64| -> Pose {
            let tau = (time_s - self.hold_s) / self.rise_duration_s;
            let s = minimum_jerk(tau);
            let arc = (PI * tau.clamp(0.0, 1.0)).sin();
            let tilt_rad = deg(5.0 * (1.0 - s) + 12.0 * arc);
            let axial_rad = deg(self.axial_wobble_deg) * (2.0 * PI * 0.35 * time_s).sin();
            let abduction_rad =
                deg(self.abduction_wobble_deg) * (2.0 * PI * 0.27 * time_s + 0.6).sin();
            let leg = lateral
                * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), abduction_rad)
                * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -tilt_rad)
                * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), axial_rad);
            Isometry3::from_parts(Translation3::identity(), leg)
                * Isometry3::from_parts(
                    Translation3::new(0.0, 0.0, self.shank_length_mm),
                    UnitQuaternion::identity(),
                )
        };
        let raw: Vec<(f64, Pose, KneeKinematics)> = (0..frames)
            .map(|k| {
                let time_s = k as f64 / fps;
                let tau = (time_s - self.hold_s) / self.rise_duration_s;
                let s = minimum_jerk(tau);
                let j = |n: usize| jitter_scale * jitters[n].at(time_s);
                let flexion_rad =
                    deg(self.flexion_start_deg
                        + (self.flexion_end_deg - self.flexion_start_deg) * s)
                        + deg(0.2) * j(0);
                let flexion_deg = flexion_rad.to_degrees();
                let arc = (PI * tau.clamp(0.0, 1.0)).sin();
                let internal_rotation_rad = deg(5.0 * flexion_deg / 90.0)
                    - deg(2.0 * ((20.0 - flexion_deg) / 20.0).max(0.0))
                    + deg(0.2) * j(1);
                let varus_rad = deg(1.0 + 0.5 * arc) + deg(0.2) * j(2);
                let kin = KneeKinematics {
                    flexion_rad,
                    varus_rad,
                    internal_rotation_rad,
                    lateral_shift_mm: self.lateral_shift_arc_mm * arc
                        + self.lateral_shift_change_mm * s
                        + self.lateral_shift_jitter_mm * j(3),
                    // Roll-back: the femur sits posterior on the tibia in flexion, i.e. the
                    // tibia is anterior of the femur.
                    anterior_drawer_mm: 4.0 * flexion_deg / 90.0 + 0.1 * j(4),
                    distraction_mm: 0.0,
                };
                (time_s, leg_at(time_s), kin)
            })
            .collect();
        // Frame the whole motion, whatever part of it is sampled, so that a short or
        // slow-rate session shows the knee where the full one does.
        let span_s = 2.0 * self.hold_s + self.rise_duration_s;
        let samples = 200;
        let (lo, hi) = (0..=samples)
            .map(|i| {
                leg_at(span_s * i as f64 / samples as f64)
                    .translation
                    .vector
            })
            .fold(
                (
                    Vector3::repeat(f64::INFINITY),
                    Vector3::repeat(f64::NEG_INFINITY),
                ),
                |(lo, hi), p| (lo.inf(&p), hi.sup(&p)),
            );
        // The middle of the range the knee sweeps (not its mean, which the holds pull
        // towards the ends), so the extremes have equal room.
        let mean_knee = 0.5 * (lo + hi);
        let ankle = Vector3::new(0.0, 0.0, -self.knee_distance_mm) - mean_knee;
        let lowest_femoral_point = |tibial_from_femoral: &Pose| {
            femoral_mesh
                .vertices
                .iter()
                .map(|v| (tibial_from_femoral * v).z)
                .fold(f64::INFINITY, f64::min)
        };
        Ok(raw
            .into_iter()
            .enumerate()
            .map(|(index, (time_s, at_ankle, mut kin))| {
                let camera_from_tibial =
                    Isometry3::from_parts(Translation3::from(ankle), UnitQuaternion::identity())
                        * at_ankle;
                // Distraction moves the femur along the tibial axis one for one: one
                // evaluation at zero gives the contact value exactly.
                let low = lowest_femoral_point(&tibial_from_femoral(&kin, Side::Right));
                kin.distraction_mm = self.insert_thickness_mm - low;
                let tibial_from_femoral = tibial_from_femoral(&kin, Side::Right);
                TruthFrame {
                    index,
                    time_s,
                    camera_from_femoral: camera_from_tibial * tibial_from_femoral,
                    camera_from_tibial,
                    kinematics: kin,
                }
            })
            .collect())
    }
}

/// The lowest point of the femoral component in the tibial frame (mm), for checks.
pub fn femoral_clearance_mm(mesh: &TriMesh, frame: &TruthFrame) -> f64 {
    let tibial_from_femoral = frame.camera_from_tibial.inverse() * frame.camera_from_femoral;
    mesh.vertices
        .iter()
        .map(|v: &Point3<f64>| (tibial_from_femoral * v).z)
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::knee_kinematics;
    use crate::model::parametric::{Detail, femoral_component};

    #[test]
    fn rise_goes_from_seated_to_standing_with_contact_and_depth_change() {
        let fem = femoral_component(Detail::default());
        let rise = ChairRise::default();
        let frames = rise.frames(29, 7.5, 1, &fem).unwrap();
        assert_eq!(frames.len(), 29);
        let first = frames[0].kinematics.flexion_rad.to_degrees();
        let last = frames[28].kinematics.flexion_rad.to_degrees();
        assert!((first - 90.0).abs() < 1.5 && last < 5.0, "{first} → {last}");
        let mut depths = Vec::new();
        for f in &frames {
            // The poses really have the stated kinematics…
            let k = knee_kinematics(&f.camera_from_femoral, &f.camera_from_tibial, Side::Right);
            assert!((k.flexion_rad - f.kinematics.flexion_rad).abs() < 1e-9);
            assert!((k.distraction_mm - f.kinematics.distraction_mm).abs() < 1e-9);
            // …and the femur rests on the insert.
            let clearance = femoral_clearance_mm(&fem, f);
            assert!((clearance - rise.insert_thickness_mm).abs() < 1e-9);
            depths.push(f.camera_from_tibial.translation.vector.z);
        }
        let spread = depths.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - depths.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(spread > 4.0, "depth varies by only {spread} mm");
        // Flexion never increases by more than jitter while rising.
        for w in frames.windows(2) {
            let d = w[1].kinematics.flexion_rad - w[0].kinematics.flexion_rad;
            assert!(d < 0.5f64.to_radians(), "flexion rose by {d} rad");
        }
    }

    /// The lateral shift follows its settings: the default trial's knee hardly moves across
    /// itself, a trial with a change moves by it from seated to standing, and a shift that
    /// would take the condyles off the insert is refused.
    #[test]
    fn the_lateral_shift_follows_its_arc_change_and_jitter_settings() {
        let fem = femoral_component(Detail::default());
        let shifts = |rise: ChairRise| -> Vec<f64> {
            rise.frames(29, 7.5, 1, &fem)
                .unwrap()
                .iter()
                .map(|f| f.kinematics.lateral_shift_mm)
                .collect()
        };
        let range = |v: &[f64]| {
            v.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
                - v.iter().cloned().fold(f64::INFINITY, f64::min)
        };
        let default = shifts(ChairRise::default());
        assert!(range(&default) < 1.0, "{default:?}");
        let still = ChairRise {
            jitter: false,
            ..ChairRise::default()
        };
        let moving = ChairRise {
            lateral_shift_change_mm: -2.5,
            ..still
        };
        let (a, b) = (shifts(still), shifts(moving));
        assert!(
            a[0].abs() < 1e-9 && b[0].abs() < 1e-9,
            "seated: {} {}",
            a[0],
            b[0]
        );
        assert!(
            (b[28] - a[28] + 2.5).abs() < 1e-3,
            "standing: {} {}",
            a[28],
            b[28]
        );
        let jittery = ChairRise {
            lateral_shift_jitter_mm: 0.3,
            ..ChairRise::default()
        };
        let smooth = shifts(ChairRise {
            lateral_shift_jitter_mm: 0.0,
            ..ChairRise::default()
        });
        let wobble: Vec<f64> = shifts(jittery)
            .iter()
            .zip(&smooth)
            .map(|(j, d)| j - d)
            .collect();
        let rms = (wobble.iter().map(|w| w * w).sum::<f64>() / wobble.len() as f64).sqrt();
        assert!(rms > 0.15 && rms < 0.45, "jitter adds {rms} mm RMS");
        // The other kinematics do not depend on the lateral shift's settings.
        let (fa, fb) = (
            still.frames(29, 7.5, 1, &fem).unwrap(),
            moving.frames(29, 7.5, 1, &fem).unwrap(),
        );
        assert!(fa.iter().zip(&fb).all(|(x, y)| {
            (x.kinematics.flexion_rad - y.kinematics.flexion_rad).abs() < 1e-12
                && x.camera_from_tibial == y.camera_from_tibial
        }));
        let off = ChairRise {
            lateral_shift_change_mm: 20.0,
            ..ChairRise::default()
        };
        let err = off.frames(5, 7.5, 1, &fem).unwrap_err();
        assert_eq!(err.name, "lateral_shift_change_mm");
    }

    #[test]
    fn same_seed_same_truth_and_bad_settings_refused() {
        let fem = femoral_component(Detail::default());
        let a = ChairRise::default().frames(5, 7.5, 9, &fem).unwrap();
        let b = ChairRise::default().frames(5, 7.5, 9, &fem).unwrap();
        assert_eq!(a, b);
        assert!(ChairRise::default().frames(5, -7.5, 9, &fem).is_err());
        let bad = ChairRise {
            rise_duration_s: f64::NAN,
            ..ChairRise::default()
        };
        assert!(bad.frames(5, 7.5, 9, &fem).is_err());
    }
}
