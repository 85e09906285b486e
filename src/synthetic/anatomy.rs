//! The patient around the implants: femur and tibia with cortical shafts, metaphyses, the
//! fibula and the patella, and the soft tissue of thigh, knee and shank, all posed with the
//! components so that the background moves with them.
//!
//! Shapes are quadrics in the component frames (X medio-lateral, +X lateral on the built-in
//! right knee; Y anterior; Z proximal; see [`crate::model::parametric`]). Sizes are those of an
//! average adult knee; the point is a realistic background (overlapping bone edges, a soft
//! tissue gradient, a patella crossing the femoral component in flexion) for the contour
//! stage, not an anatomical atlas.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::model::parametric::TIBIAL_PLATE_BOTTOM_Z_MM;
use crate::pose::Pose;
use crate::synthetic::xray::{Quadric, mu_per_mm};

/// Shaft length modelled above and below the joint (mm): beyond any fluoroscope's field.
const SHAFT_LENGTH_MM: f64 = 380.0;

/// Both bones' quadrics and the soft tissue for one frame.
#[derive(Debug, Clone, Default)]
pub struct Anatomy {
    /// Additive bone primitives (cortical shells carve their canal with a negative μ).
    pub bones: Vec<Quadric>,
    /// Soft tissue (combined by `max`).
    pub soft_tissue: Vec<Quadric>,
}

fn at(parent: &Pose, x: f64, y: f64, z: f64, rotation: UnitQuaternion<f64>) -> Pose {
    parent * Isometry3::from_parts(Translation3::new(x, y, z), rotation)
}

/// A cortical tube: outer cylinder of cortical bone minus a marrow canal.
fn shaft(bones: &mut Vec<Quadric>, axes: &Pose, outer_mm: [f64; 2], wall_mm: f64, length_mm: f64) {
    bones.push(Quadric::cylinder(
        axes,
        outer_mm[0],
        outer_mm[1],
        length_mm,
        mu_per_mm::CORTICAL_BONE,
    ));
    bones.push(Quadric::cylinder(
        axes,
        outer_mm[0] - wall_mm,
        outer_mm[1] - wall_mm,
        length_mm,
        mu_per_mm::MARROW - mu_per_mm::CORTICAL_BONE,
    ));
}

impl Anatomy {
    /// The anatomy of a right knee whose components are at these poses, flexed by
    /// `flexion_rad` (which places the patella on the trochlea).
    /// With `resected_tibia`, the tibial metaphysis ends flat at the tray's bottom face.
    pub fn knee(
        camera_from_femoral: &Pose,
        camera_from_tibial: &Pose,
        flexion_rad: f64,
        resected_tibia: bool,
    ) -> Self {
        let none = UnitQuaternion::identity();
        // Tibial shafts point distally: local z = −Z.
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let mut bones = Vec::new();
        let mut soft_tissue = Vec::new();

        // Femur: distal metaphysis inside and above the component, then the shaft.
        let f = camera_from_femoral;
        bones.push(Quadric::ellipsoid(
            &at(f, 0.0, -2.0, 36.0, none),
            Vector3::new(36.0, 27.0, 34.0),
            mu_per_mm::CANCELLOUS_BONE,
        ));
        shaft(
            &mut bones,
            &at(f, 0.0, 2.0, 45.0, none),
            [15.0, 14.0],
            5.5,
            SHAFT_LENGTH_MM,
        );
        // Patella: rides on the trochlea, turning about a centre above the condyles by ~0.85
        // of the flexion angle; its thin axis stays radial.
        let radial_rad = 0.28f64.atan2(0.96);
        let turn = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -0.85 * flexion_rad);
        let centre = Vector3::new(0.0, 5.0, 22.0)
            + turn * (42.0 * Vector3::new(0.0, radial_rad.cos(), radial_rad.sin()));
        let tilt = turn * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), radial_rad);
        bones.push(Quadric::ellipsoid(
            &at(f, centre.x, centre.y, centre.z, tilt),
            Vector3::new(22.0, 11.0, 20.0),
            0.045,
        ));

        // Tibia: proximal metaphysis around the stem, the shaft, the fibula and its head.
        let t = camera_from_tibial;
        let metaphysis_z_mm = -28.0;
        let metaphysis = at(t, 0.0, -3.0, metaphysis_z_mm, none);
        let metaphysis_mm = Vector3::new(36.0, 27.0, 32.0);
        bones.push(if resected_tibia {
            Quadric::ellipsoid_below(
                &metaphysis,
                metaphysis_mm,
                TIBIAL_PLATE_BOTTOM_Z_MM - metaphysis_z_mm,
                mu_per_mm::CANCELLOUS_BONE,
            )
        } else {
            Quadric::ellipsoid(&metaphysis, metaphysis_mm, mu_per_mm::CANCELLOUS_BONE)
        });
        shaft(
            &mut bones,
            &at(t, 0.0, 2.0, -42.0, down),
            [13.0, 12.0],
            5.0,
            SHAFT_LENGTH_MM,
        );
        bones.push(Quadric::ellipsoid(
            &at(t, 24.0, -17.0, -16.0, none),
            Vector3::new(11.0, 10.0, 12.0),
            mu_per_mm::CANCELLOUS_BONE,
        ));
        shaft(
            &mut bones,
            &at(t, 23.0, -18.0, -20.0, down),
            [7.0, 7.0],
            3.0,
            SHAFT_LENGTH_MM,
        );

        // Soft tissue: long ellipsoids for thigh and shank (they taper towards the knee and
        // end rounded, so their `max` union shows no seam) and the knee between them.
        soft_tissue.push(Quadric::ellipsoid(
            &at(f, 0.0, -15.0, 330.0, none),
            Vector3::new(74.0, 78.0, 360.0),
            mu_per_mm::SOFT_TISSUE,
        ));
        soft_tissue.push(Quadric::ellipsoid(
            &at(f, 0.0, -2.0, -8.0, none),
            Vector3::new(60.0, 64.0, 58.0),
            mu_per_mm::SOFT_TISSUE,
        ));
        soft_tissue.push(Quadric::ellipsoid(
            &at(t, 0.0, -14.0, -280.0, none),
            Vector3::new(56.0, 56.0, 310.0),
            mu_per_mm::SOFT_TISSUE,
        ));
        Self { bones, soft_tissue }
    }
}
