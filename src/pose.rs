//! Rigid poses of implant models in the fluoroscope (camera) frame.
//!
//! A pose is `camera_from_model`: `point_in_camera = camera_from_model * point_in_model`.
//! Angles are radians everywhere inside the library; degrees appear only at file and CLI edges
//! (the JointTrack `JT_EULER_312` rows, printed tables).

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Rigid transform from model coordinates to the fluoroscope frame.
pub type Pose = Isometry3<f64>;

/// Rotation `Rz(z) * Rx(x) * Ry(y)` of the JointTrack `JT_EULER_312` convention (radians).
pub fn rotation_from_euler312(z_rad: f64, x_rad: f64, y_rad: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), z_rad)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), x_rad)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), y_rad)
}

/// Inverse of [`rotation_from_euler312`]: returns `(z, x, y)` in radians, x in [-π/2, π/2].
pub fn euler312_from_rotation(r: &Rotation3<f64>) -> (f64, f64, f64) {
    // R = Rz Rx Ry has R[2][1] = sin x, R[0][1] = -sin z cos x, R[1][1] = cos z cos x,
    // R[2][0] = -cos x sin y, R[2][2] = cos x cos y.
    let m = r.matrix();
    let sx = m[(2, 1)].clamp(-1.0, 1.0);
    let x = sx.asin();
    let cx = x.cos();
    if cx.abs() > 1e-9 {
        let z = (-m[(0, 1)]).atan2(m[(1, 1)]);
        let y = (-m[(2, 0)]).atan2(m[(2, 2)]);
        (z, x, y)
    } else {
        // Gimbal lock: only z + y (or z - y) is defined; put it all in z.
        let z = m[(1, 0)].atan2(m[(0, 0)]);
        (z, x, 0.0)
    }
}

/// Builds a pose from a JointTrack row: translation in mm, angles `(z, x, y)` in radians.
pub fn pose_from_euler312(
    translation_mm: Vector3<f64>,
    z_rad: f64,
    x_rad: f64,
    y_rad: f64,
) -> Pose {
    let r = rotation_from_euler312(z_rad, x_rad, y_rad);
    Isometry3::from_parts(
        Translation3::from(translation_mm),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// The six numbers of a JointTrack row: translation (mm) and `(z, x, y)` angles (radians).
pub fn euler312_from_pose(pose: &Pose) -> (Vector3<f64>, f64, f64, f64) {
    let (z, x, y) = euler312_from_rotation(&pose.rotation.to_rotation_matrix());
    (pose.translation.vector, z, x, y)
}

/// A small rigid motion in the camera frame about a centre point: rotate by the rotation
/// vector `omega_rad` about `centre_in_camera`, then translate by `v_mm`.
///
/// This is the local parametrisation the optimisers step in: rotating about the implant's
/// centroid rather than the focus keeps rotation and translation nearly decoupled
/// (notes §1, "rotate about the implant centroid").
pub fn apply_camera_increment(
    pose: &Pose,
    centre_in_camera: &Point3<f64>,
    omega_rad: &Vector3<f64>,
    v_mm: &Vector3<f64>,
) -> Pose {
    let dq = UnitQuaternion::from_scaled_axis(*omega_rad);
    let c = centre_in_camera.coords;
    let t = dq * (pose.translation.vector - c) + c + v_mm;
    Isometry3::from_parts(Translation3::from(t), dq * pose.rotation)
}

/// Error of an estimated pose against the truth, in the camera frame.
///
/// Translation error is `t_est - t_true` of the model origin (z is the depth axis). The
/// rotation error is the rotation vector of `R_est * R_trueᵀ`, whose components are the small
/// rotations about the camera's x, y and z axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseError {
    /// Translation error (mm), camera axes.
    pub translation_mm: Vector3<f64>,
    /// Rotation error (rad), camera axes.
    pub rotation_rad: Vector3<f64>,
}

impl PoseError {
    /// Error of `estimate` against `truth`.
    pub fn between(estimate: &Pose, truth: &Pose) -> Self {
        let translation_mm = estimate.translation.vector - truth.translation.vector;
        let rotation_rad = (estimate.rotation * truth.rotation.inverse()).scaled_axis();
        Self {
            translation_mm,
            rotation_rad,
        }
    }

    /// In-plane (x, y) translation error magnitude, mm.
    pub fn in_plane_mm(&self) -> f64 {
        self.translation_mm.xy().norm()
    }

    /// Total rotation error, rad.
    pub fn angle_rad(&self) -> f64 {
        self.rotation_rad.norm()
    }

    /// The six components as `[tx, ty, tz (mm), rx, ry, rz (deg)]`.
    pub fn as_mm_deg(&self) -> [f64; 6] {
        let t = self.translation_mm;
        let r = self.rotation_rad.map(f64::to_degrees);
        [t.x, t.y, t.z, r.x, r.y, r.z]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn euler312_round_trip() {
        for &(z, x, y) in &[
            (0.3, -0.2, 0.1),
            (-2.9, 1.2, 3.0),
            (1.0, -1.4, -0.7),
            (0.0, 0.0, 0.0),
        ] {
            let r = rotation_from_euler312(z, x, y);
            let (z2, x2, y2) = euler312_from_rotation(&r);
            let r2 = rotation_from_euler312(z2, x2, y2);
            assert!((r.matrix() - r2.matrix()).norm() < 1e-12);
            assert!((x - x2).abs() < 1e-12);
        }
    }

    #[test]
    fn euler312_order_is_z_then_x_then_y() {
        // Rz(90°) Rx(90°) applied to the model y axis: Rx takes y to z, Rz leaves z alone.
        let r = rotation_from_euler312(PI / 2.0, PI / 2.0, 0.0);
        let v = r * Vector3::y();
        assert!((v - Vector3::z()).norm() < 1e-12);
        // Ry acts first: Ry(90°) takes z to x, then Rz(90°) takes x to y.
        let r = rotation_from_euler312(PI / 2.0, 0.0, PI / 2.0);
        let v = r * Vector3::z();
        assert!((v - Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn increment_rotates_about_centre() {
        let pose = pose_from_euler312(Vector3::new(10.0, 5.0, -850.0), 0.2, 0.1, -0.3);
        let c_model = Point3::new(3.0, -2.0, 7.0);
        let c_cam = pose * c_model;
        let p = apply_camera_increment(
            &pose,
            &c_cam,
            &Vector3::new(0.01, -0.02, 0.03),
            &Vector3::zeros(),
        );
        assert!(
            ((p * c_model) - c_cam).norm() < 1e-9,
            "centre must stay fixed"
        );
        let p = apply_camera_increment(
            &pose,
            &c_cam,
            &Vector3::zeros(),
            &Vector3::new(1.0, 2.0, 3.0),
        );
        assert!(((p * c_model) - c_cam - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-9);
    }

    #[test]
    fn pose_error_components() {
        let truth = pose_from_euler312(Vector3::new(0.0, 0.0, -850.0), 0.5, 0.1, 0.2);
        let est = apply_camera_increment(
            &truth,
            &Point3::from(truth.translation.vector),
            &Vector3::new(0.0, 0.0, 0.01),
            &Vector3::new(0.1, -0.2, 1.5),
        );
        let e = PoseError::between(&est, &truth);
        assert!((e.translation_mm - Vector3::new(0.1, -0.2, 1.5)).norm() < 1e-9);
        assert!((e.rotation_rad - Vector3::new(0.0, 0.0, 0.01)).norm() < 1e-9);
    }
}
