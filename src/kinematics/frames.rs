//! The implant coordinate frames (issue 5, item 5): where each component's anatomical axes
//! lie in its model's coordinates.
//!
//! Grood–Suntay kinematics need anatomical axes in each component: medio-lateral X, anterior
//! Y, proximal Z (module doc of [`crate::kinematics`]). The built-in parametric components are
//! modelled in those axes, but a lab's CAD models are not: the JTML models, for one, have Y
//! proximal, −X anterior and Z medio-lateral, and read as 107° of internal rotation in
//! kneeling until their frames are given. The poses stay in model coordinates everywhere
//! (JointTrack's JTS files, the recording's `/femoral/pose`): only the kinematics see the
//! anatomical frame, as `camera_from_anatomical = camera_from_model · model_from_anatomical`.
//!
//! A frame is given as the model-coordinate directions of the anterior and proximal axes and
//! the origin. X is not given: it is `anterior × proximal`, lateral on a right knee and medial
//! on a left one, as for the built-in components, and the knee's side (`side = "left"`) turns
//! the signs of varus, internal rotation and lateral shift into anatomical ones. (Flipping an
//! axis to make X lateral on a left knee would turn the frame 180° and misread rotation.)
//! Proximal is kept as given (it becomes the tibial axial-rotation axis `e3`) and anterior is
//! made perpendicular to it; directions more than [`MAX_SKEW_DEG`] from perpendicular are
//! refused as a mistake rather than silently bent. The origins set the translations (lateral
//! shift, drawer, distraction) and nothing else.

use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::{KneeKinematics, Side, knee_kinematics};
use crate::model::Component;
use crate::pose::Pose;

/// How far from perpendicular the anterior and proximal directions may be (degrees): enough
/// for axes read off landmarks, too little for a swapped or mistyped axis.
pub const MAX_SKEW_DEG: f64 = 5.0;

/// Largest origin offset accepted (mm): an implant is some 100 mm across; a larger offset is
/// a unit mistake (m for mm) or another model's frame.
pub const MAX_ORIGIN_MM: f64 = 1000.0;

/// One component's anatomical frame in its model's coordinates, as given (validated: finite
/// origin, non-zero axes near perpendicular). The given numbers are kept and the unit axes
/// derived from them, so the frame survives a round trip through `session.json` or a
/// recording's metadata bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "AxesSpec", into = "AxesSpec")]
pub struct AnatomicalAxes {
    spec: AxesSpec,
}

/// The config form of [`AnatomicalAxes`]; missing fields take the model's own axes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AxesSpec {
    #[serde(default)]
    origin_mm: [f64; 3],
    #[serde(default = "model_y")]
    anterior: [f64; 3],
    #[serde(default = "model_z")]
    proximal: [f64; 3],
}

fn model_y() -> [f64; 3] {
    [0.0, 1.0, 0.0]
}

fn model_z() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

impl Default for AnatomicalAxes {
    /// The model's own axes: Y anterior, Z proximal, origin at the model origin.
    fn default() -> Self {
        Self {
            spec: AxesSpec {
                origin_mm: [0.0; 3],
                anterior: model_y(),
                proximal: model_z(),
            },
        }
    }
}

impl TryFrom<AxesSpec> for AnatomicalAxes {
    type Error = String;
    fn try_from(s: AxesSpec) -> Result<Self, String> {
        Self::new(s.origin_mm, s.anterior, s.proximal)
    }
}

impl From<AnatomicalAxes> for AxesSpec {
    fn from(a: AnatomicalAxes) -> Self {
        a.spec
    }
}

/// The unit anterior axis made perpendicular to the unit proximal one, and that.
fn unit_axes(
    anterior: [f64; 3],
    proximal: [f64; 3],
) -> Result<(Vector3<f64>, Vector3<f64>), String> {
    let unit = |name: &str, v: [f64; 3]| {
        let n = Vector3::from(v).norm();
        if n.is_finite() && n > 1e-9 {
            Ok(Vector3::from(v) / n)
        } else {
            Err(format!(
                "{name} = {v:?} must be a finite, non-zero direction"
            ))
        }
    };
    let proximal = unit("proximal", proximal)?;
    let anterior = unit("anterior", anterior)?;
    let cos = anterior.dot(&proximal).clamp(-1.0, 1.0);
    if cos.asin().abs().to_degrees() > MAX_SKEW_DEG {
        return Err(format!(
            "anterior and proximal are {:.1}° apart; they must be perpendicular (within {MAX_SKEW_DEG}°)",
            cos.acos().to_degrees()
        ));
    }
    // Gram–Schmidt with proximal fixed: the tibial proximal axis is the JCS's e3.
    Ok(((anterior - proximal * cos).normalize(), proximal))
}

impl AnatomicalAxes {
    /// A frame from its origin (mm) and the model-coordinate directions of its anterior and
    /// proximal axes (any length). Refuses non-finite or zero vectors, an origin farther than
    /// [`MAX_ORIGIN_MM`], and directions more than [`MAX_SKEW_DEG`] from perpendicular.
    pub fn new(
        origin_mm: [f64; 3],
        anterior: [f64; 3],
        proximal: [f64; 3],
    ) -> Result<Self, String> {
        let origin = Vector3::from(origin_mm);
        if !origin.iter().all(|v| v.is_finite()) || origin.norm() > MAX_ORIGIN_MM {
            return Err(format!(
                "origin_mm = {origin_mm:?} must be finite and within {MAX_ORIGIN_MM} mm of the model origin"
            ));
        }
        unit_axes(anterior, proximal)?;
        Ok(Self {
            spec: AxesSpec {
                origin_mm,
                anterior,
                proximal,
            },
        })
    }

    /// Whether this is the model's own frame exactly (so no transform need be applied).
    pub fn is_model_frame(&self) -> bool {
        *self == Self::default()
    }

    /// `model_from_anatomical`: maps anatomical coordinates (X medio-lateral, Y anterior,
    /// Z proximal) into the model's.
    pub fn model_from_anatomical(&self) -> Pose {
        // Checked when the frame was made.
        let (anterior, proximal) = unit_axes(self.spec.anterior, self.spec.proximal)
            .unwrap_or((Vector3::y(), Vector3::z()));
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
            anterior.cross(&proximal),
            anterior,
            proximal,
        ]));
        Pose::from_parts(
            Translation3::from(Vector3::from(self.spec.origin_mm)),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }
}

/// Both components' anatomical frames (`[implant_frames.femoral]`, `[implant_frames.tibial]`
/// in a run config, or the tables `[femoral]` and `[tibial]` of `track --implant-frames`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImplantFrames {
    /// The femoral component's frame.
    #[serde(default)]
    pub femoral: AnatomicalAxes,
    /// The tibial component's frame.
    #[serde(default)]
    pub tibial: AnatomicalAxes,
}

impl ImplantFrames {
    /// Parses the TOML form (tables `[femoral]` and `[tibial]`).
    pub fn parse_toml(text: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    /// One line of JSON, as the recording's metadata keeps it.
    pub fn to_json(&self) -> Result<String, String> {
        serde_json::to_string(self).map_err(|e| e.to_string())
    }

    /// The inverse of [`ImplantFrames::to_json`].
    pub fn from_json(text: &str) -> Result<Self, String> {
        serde_json::from_str(text).map_err(|e| e.to_string())
    }
}

/// The knee as the kinematics see it: the side and each component's anatomical frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KneeJoint {
    side: Side,
    /// `femoral_model_from_anatomical`, `None` for the model's own frame.
    femoral: Option<Pose>,
    /// `tibial_model_from_anatomical`.
    tibial: Option<Pose>,
}

impl KneeJoint {
    /// A knee whose models are modelled in their anatomical frames (the built-in components).
    pub fn in_model_frames(side: Side) -> Self {
        Self {
            side,
            femoral: None,
            tibial: None,
        }
    }

    /// A knee with the given frames.
    pub fn new(side: Side, frames: &ImplantFrames) -> Self {
        let pose = |a: &AnatomicalAxes| (!a.is_model_frame()).then(|| a.model_from_anatomical());
        Self {
            side,
            femoral: pose(&frames.femoral),
            tibial: pose(&frames.tibial),
        }
    }

    /// Which knee.
    pub fn side(&self) -> Side {
        self.side
    }

    /// A component's `model_from_anatomical`; `None` where its model is built in its
    /// anatomical frame.
    pub fn model_from_anatomical(&self, component: Component) -> Option<Pose> {
        match component {
            Component::Femoral => self.femoral,
            Component::Tibial => self.tibial,
        }
    }

    /// Grood–Suntay kinematics from both components' model poses in one common frame.
    /// The model's own frame is used untouched, so kinematics of the built-in components are
    /// exactly [`knee_kinematics`] of their poses.
    pub fn kinematics(
        &self,
        camera_from_femoral: &Pose,
        camera_from_tibial: &Pose,
    ) -> KneeKinematics {
        let anatomical = |camera_from_model: &Pose, m: &Option<Pose>| match m {
            Some(model_from_anatomical) => camera_from_model * model_from_anatomical,
            None => *camera_from_model,
        };
        knee_kinematics(
            &anatomical(camera_from_femoral, &self.femoral),
            &anatomical(camera_from_tibial, &self.tibial),
            self.side,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The JTML models' frame: Y proximal, −X anterior, Z medio-lateral.
    fn jtml_like() -> AnatomicalAxes {
        AnatomicalAxes::new([0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]).unwrap()
    }

    #[test]
    fn the_anatomical_axes_map_to_the_given_model_directions() {
        let a = AnatomicalAxes::new([1.0, 2.0, 3.0], [-2.0, 0.0, 0.0], [0.0, 3.0, 0.0]).unwrap();
        let m = a.model_from_anatomical();
        let close =
            |u: Vector3<f64>, v: Vector3<f64>| assert!((u - v).norm() < 1e-12, "{u} vs {v}");
        close(m.rotation * Vector3::y(), Vector3::new(-1.0, 0.0, 0.0));
        close(m.rotation * Vector3::z(), Vector3::new(0.0, 1.0, 0.0));
        // X = anterior × proximal: −x × y = −z.
        close(m.rotation * Vector3::x(), Vector3::new(0.0, 0.0, -1.0));
        close(m.translation.vector, Vector3::new(1.0, 2.0, 3.0));
        assert!(!a.is_model_frame());
        assert!(AnatomicalAxes::default().is_model_frame());
    }

    #[test]
    fn a_slightly_skewed_anterior_is_made_perpendicular_and_a_wrong_one_refused() {
        let tilt = 3f64.to_radians();
        let a =
            AnatomicalAxes::new([0.0; 3], [0.0, tilt.cos(), tilt.sin()], [0.0, 0.0, 1.0]).unwrap();
        let m = a.model_from_anatomical();
        assert!((m.rotation * Vector3::y() - Vector3::y()).norm() < 1e-12);
        for (anterior, proximal, want) in [
            ([0.0, 0.3, 1.0], [0.0, 0.0, 1.0], "16.7° apart"),
            ([0.0, -1.0, -1.0], [0.0, 0.0, 1.0], "135.0° apart"),
            ([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], "anterior"),
            ([0.0, 1.0, 0.0], [0.0, f64::NAN, 1.0], "proximal"),
        ] {
            let e = AnatomicalAxes::new([0.0; 3], anterior, proximal).unwrap_err();
            assert!(e.contains(want), "{e}");
        }
        let e =
            AnatomicalAxes::new([0.0, 0.0, 2000.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]).unwrap_err();
        assert!(e.contains("origin_mm"), "{e}");
    }

    #[test]
    fn the_config_form_reads_defaults_refuses_bad_axes_and_round_trips_through_json() {
        let f = ImplantFrames::parse_toml(
            "[femoral]\nanterior = [-1, 0, 0]\nproximal = [0, 1, 0]\n\
             [tibial]\norigin_mm = [0, 3, 0]\nanterior = [-1, 0, 0]\nproximal = [0, 1, 0]\n",
        )
        .unwrap();
        assert_eq!(f.femoral, jtml_like());
        assert_eq!(f.tibial.model_from_anatomical().translation.vector.y, 3.0);
        assert_eq!(
            f.to_json().and_then(|j| ImplantFrames::from_json(&j)),
            Ok(f)
        );
        // Oblique axes come back bit for bit (the numbers given are kept, not re-normalised).
        let oblique = ImplantFrames {
            femoral: AnatomicalAxes::new([0.1, -2.3, 7.7], [0.3, 0.9, 0.01], [0.7, -0.2, 0.4])
                .unwrap_or_default(),
            tibial: AnatomicalAxes::new([1.0 / 3.0, 0.0, 0.0], [0.0, 1.0, 0.1], [0.0, -0.1, 1.0])
                .unwrap_or_default(),
        };
        assert!(!oblique.femoral.is_model_frame() && !oblique.tibial.is_model_frame());
        let back = oblique.to_json().and_then(|j| ImplantFrames::from_json(&j));
        assert_eq!(back, Ok(oblique));
        assert_eq!(
            back.map(|b| b.femoral.model_from_anatomical()),
            Ok(oblique.femoral.model_from_anatomical())
        );
        assert_eq!(ImplantFrames::parse_toml(""), Ok(ImplantFrames::default()));
        let e = ImplantFrames::parse_toml("[femoral]\nanterior = [0, 0, 1]\n").unwrap_err();
        assert!(e.contains("perpendicular"), "{e}");
        let e = ImplantFrames::parse_toml("[femoral]\nanterior_axis = [0, 1, 0]\n").unwrap_err();
        assert!(e.contains("anterior_axis"), "{e}");
    }

    /// Kinematics do not depend on which model coordinates the components were built in:
    /// the same knee with its models re-expressed in other axes and origins, and the frames
    /// given, reads the same.
    #[test]
    fn kinematics_are_the_same_whatever_coordinates_the_models_are_built_in() {
        let camera_from_femoral = Pose::from_parts(
            Translation3::new(10.0, 40.0, -840.0),
            UnitQuaternion::from_euler_angles(0.3, -1.2, 0.4),
        );
        let k = KneeKinematics {
            flexion_rad: 1.2,
            varus_rad: 0.05,
            internal_rotation_rad: -0.1,
            lateral_shift_mm: 1.5,
            anterior_drawer_mm: -2.0,
            distraction_mm: 13.0,
        };
        for side in [Side::Right, Side::Left] {
            let camera_from_tibial =
                camera_from_femoral * super::super::femoral_from_tibial(&k, side);
            let frames = ImplantFrames {
                femoral: AnatomicalAxes::new([5.0, -20.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
                    .unwrap(),
                tibial: AnatomicalAxes::new([0.0, 3.0, -2.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
                    .unwrap(),
            };
            // A model built in other coordinates: camera_from_model = camera_from_anatomical ·
            // anatomical_from_model.
            let model = |camera_from_anatomical: &Pose, a: &AnatomicalAxes| {
                camera_from_anatomical * a.model_from_anatomical().inverse()
            };
            let joint = KneeJoint::new(side, &frames);
            let got = joint.kinematics(
                &model(&camera_from_femoral, &frames.femoral),
                &model(&camera_from_tibial, &frames.tibial),
            );
            for (g, w) in got.as_rad_mm().iter().zip(k.as_rad_mm()) {
                assert!((g - w).abs() < 1e-9, "{side:?}: {got:?} vs {k:?}");
            }
            // Without the frames, the same poses read as something else altogether.
            let wrong = KneeJoint::in_model_frames(side).kinematics(
                &model(&camera_from_femoral, &frames.femoral),
                &model(&camera_from_tibial, &frames.tibial),
            );
            assert!((wrong.flexion_rad - k.flexion_rad).abs() > 0.1, "{wrong:?}");
            // The model's own frames leave the poses untouched, bit for bit.
            let plain = KneeJoint::new(side, &ImplantFrames::default());
            assert_eq!(
                plain.kinematics(&camera_from_femoral, &camera_from_tibial),
                knee_kinematics(&camera_from_femoral, &camera_from_tibial, side)
            );
        }
    }
}
