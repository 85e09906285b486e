//! Contour points: the 2-D edge points of an implant silhouette that registration fits.
//!
//! Each point is kept both in pixels (for drawing and for the detector) and in image-plane
//! millimetres relative to the principal point (for back-projection, Sec. II-D1).

pub mod detect;
pub mod rim;
pub mod support;

use nalgebra::{Point2, Unit, Vector2, Vector3};

use crate::imaging::Fluoroscope;

/// One edge point of a silhouette.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContourPoint {
    /// Continuous pixel position (pixel centres at `i + 0.5`).
    pub pixel: Point2<f64>,
    /// Image-plane position (mm, relative to the principal point, y up).
    pub image_mm: Point2<f64>,
    /// Outward unit normal of the silhouette in pixel coordinates (rows down), if known.
    pub normal_px: Vector2<f64>,
    /// Edge strength (detector units; 1 for synthetic contours).
    pub strength: f64,
}

impl ContourPoint {
    /// A point at a pixel position, with its image-plane position from `scope`.
    pub fn from_pixel(
        scope: &Fluoroscope,
        pixel: Point2<f64>,
        normal_px: Vector2<f64>,
        strength: f64,
    ) -> Self {
        Self {
            pixel,
            image_mm: scope.pixel_to_image_mm(&pixel),
            normal_px,
            strength,
        }
    }
}

/// The back-projected ray directions (camera frame, unit) of a set of contour points.
pub fn ray_directions(scope: &Fluoroscope, points: &[ContourPoint]) -> Vec<Unit<Vector3<f64>>> {
    points
        .iter()
        .map(|p| scope.ray_direction(&p.image_mm))
        .collect()
}
