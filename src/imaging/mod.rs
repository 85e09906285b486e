//! Imaging geometry: the single-plane fluoroscope as a pinhole camera, and its files.
//!
//! Conventions are JointTrack's (see `../shared/data/jtml-kneel1/README.md` and the JointTrack
//! calibration notes), so lab files work unchanged:
//!
//! * the X-ray focus is the origin of the camera frame and objects lie at negative z;
//! * the image plane is `z = -principal_distance_mm`; a camera point `X` projects to image-plane
//!   millimetres `x = -PD·X/Z`, `y = -PD·Y/Z` (x right, y up), relative to the principal point;
//! * the principal point sits at `offset_x_mm, offset_y_mm` from the image centre (x right,
//!   y up, in mm), as in `JT_INTCALIB`;
//! * pixel column `i` covers `u ∈ [i, i+1)` with its centre at `u = i + 0.5`; rows grow
//!   downwards, so `u = W/2 + (x + offset_x)/pitch` and `v = H/2 - (y + offset_y)/pitch`.

pub mod calibration;
pub mod chamfer;
pub mod correction;
pub mod distortion;
pub mod jointtrack;

use nalgebra::{Point2, Point3, Unit, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Intrinsic geometry of a fluoroscope (after distortion correction).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fluoroscope {
    /// Distance from the X-ray focus to the image plane along the principal ray (mm).
    pub principal_distance_mm: f64,
    /// Principal point relative to the image centre, x to the right (mm).
    #[serde(default)]
    pub principal_offset_x_mm: f64,
    /// Principal point relative to the image centre, y upwards (mm).
    #[serde(default)]
    pub principal_offset_y_mm: f64,
    /// Pixel pitch on the image plane (mm), square pixels.
    pub pixel_pitch_mm: f64,
    /// Image width (pixels).
    #[serde(default = "default_size_px")]
    pub width_px: u32,
    /// Image height (pixels).
    #[serde(default = "default_size_px")]
    pub height_px: u32,
}

fn default_size_px() -> u32 {
    1024
}

/// A fluoroscope description that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    /// A parameter is out of its physical range.
    #[error("{name} = {value} is not valid: {why}")]
    OutOfRange {
        /// Parameter name.
        name: &'static str,
        /// The offending value.
        value: f64,
        /// What the value must satisfy.
        why: &'static str,
    },
}

impl Fluoroscope {
    /// The simulation geometry of the paper's computer tests (Sec. III-B1): 1024² pixels of
    /// 0.3 mm, principal distance 1050 mm, principal point at the image centre.
    pub fn paper_simulation() -> Self {
        Self {
            principal_distance_mm: 1050.0,
            principal_offset_x_mm: 0.0,
            principal_offset_y_mm: 0.0,
            pixel_pitch_mm: 0.3,
            width_px: 1024,
            height_px: 1024,
        }
    }

    /// Checks that every parameter is finite and physically meaningful.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let check = |name: &'static str, value: f64, ok: bool, why: &'static str| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(GeometryError::OutOfRange { name, value, why })
            }
        };
        check(
            "principal_distance_mm",
            self.principal_distance_mm,
            self.principal_distance_mm > 10.0 && self.principal_distance_mm < 10_000.0,
            "must lie between 10 and 10000 mm",
        )?;
        check(
            "pixel_pitch_mm",
            self.pixel_pitch_mm,
            self.pixel_pitch_mm > 1e-3 && self.pixel_pitch_mm < 10.0,
            "must lie between 0.001 and 10 mm",
        )?;
        let half_w = 0.5 * self.width_px as f64 * self.pixel_pitch_mm;
        let half_h = 0.5 * self.height_px as f64 * self.pixel_pitch_mm;
        check(
            "principal_offset_x_mm",
            self.principal_offset_x_mm,
            self.principal_offset_x_mm.abs() <= half_w,
            "the principal point must lie on the image",
        )?;
        check(
            "principal_offset_y_mm",
            self.principal_offset_y_mm,
            self.principal_offset_y_mm.abs() <= half_h,
            "the principal point must lie on the image",
        )?;
        check(
            "width_px",
            self.width_px as f64,
            self.width_px >= 16 && self.width_px <= 16384,
            "must lie between 16 and 16384",
        )?;
        check(
            "height_px",
            self.height_px as f64,
            self.height_px >= 16 && self.height_px <= 16384,
            "must lie between 16 and 16384",
        )
    }

    /// Image-plane position (mm, relative to the principal point, y up) of a continuous pixel
    /// position `(u, v)` (pixel centres at `i + 0.5`).
    pub fn pixel_to_image_mm(&self, pixel: &Point2<f64>) -> Point2<f64> {
        let p = self.pixel_pitch_mm;
        Point2::new(
            (pixel.x - 0.5 * self.width_px as f64) * p - self.principal_offset_x_mm,
            (0.5 * self.height_px as f64 - pixel.y) * p - self.principal_offset_y_mm,
        )
    }

    /// Continuous pixel position of an image-plane point (inverse of [`Self::pixel_to_image_mm`]).
    pub fn image_mm_to_pixel(&self, image_mm: &Point2<f64>) -> Point2<f64> {
        let p = self.pixel_pitch_mm;
        Point2::new(
            0.5 * self.width_px as f64 + (image_mm.x + self.principal_offset_x_mm) / p,
            0.5 * self.height_px as f64 - (image_mm.y + self.principal_offset_y_mm) / p,
        )
    }

    /// Image-plane projection (mm) of a camera-frame point, `None` unless it lies in front of
    /// the focus (z < 0).
    pub fn project_to_image_mm(&self, point_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if point_in_camera.z >= -1e-9 {
            return None;
        }
        let s = -self.principal_distance_mm / point_in_camera.z;
        Some(Point2::new(point_in_camera.x * s, point_in_camera.y * s))
    }

    /// Continuous pixel position of a camera-frame point.
    pub fn project_to_pixel(&self, point_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        self.project_to_image_mm(point_in_camera)
            .map(|q| self.image_mm_to_pixel(&q))
    }

    /// Unit direction (camera frame) of the ray from the focus through an image-plane point.
    pub fn ray_direction(&self, image_mm: &Point2<f64>) -> Unit<Vector3<f64>> {
        Unit::new_normalize(Vector3::new(
            image_mm.x,
            image_mm.y,
            -self.principal_distance_mm,
        ))
    }

    /// Image-plane size in mm (width, height).
    pub fn image_size_mm(&self) -> Vector2<f64> {
        Vector2::new(
            self.width_px as f64 * self.pixel_pitch_mm,
            self.height_px as f64 * self.pixel_pitch_mm,
        )
    }
}

/// A grey detector frame: row-major samples without padding, of which the low `bits` are
/// significant (12 for the lab's digital fluoroscopy frames, 8 for video grabs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayFrame {
    /// Width (pixels).
    pub width: u32,
    /// Height (pixels).
    pub height: u32,
    /// Significant bits per sample (1–16).
    pub bits: u8,
    /// `width × height` samples, row-major, top row first.
    pub pixels: Vec<u16>,
}

/// A borrowed view of a frame's samples: what the stages read, so a frame held in shared
/// memory is processed where it lies instead of being copied into a [`GrayFrame`] first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameRef<'a> {
    /// Width (pixels).
    pub width: u32,
    /// Height (pixels).
    pub height: u32,
    /// Significant bits per sample (1–16).
    pub bits: u8,
    /// `width × height` samples, row-major, top row first.
    pub pixels: &'a [u16],
}

impl FrameRef<'_> {
    /// The largest sample value the frame's bit depth allows.
    pub fn max_value(&self) -> u16 {
        max_value_for_bits(self.bits)
    }

    /// A copy as an owned frame.
    pub fn to_owned_frame(&self) -> GrayFrame {
        GrayFrame {
            width: self.width,
            height: self.height,
            bits: self.bits,
            pixels: self.pixels.to_vec(),
        }
    }
}

impl<'a> From<&'a GrayFrame> for FrameRef<'a> {
    fn from(frame: &'a GrayFrame) -> Self {
        frame.view()
    }
}

fn max_value_for_bits(bits: u8) -> u16 {
    if bits >= 16 {
        u16::MAX
    } else {
        (1u16 << bits.min(15)) - 1
    }
}

/// The frame size that occurs most often in `sizes` (the first such on a tie), `None` for
/// none: what a session is sized by, so that one odd frame is the odd one out.
pub fn most_common_size(sizes: impl IntoIterator<Item = (u32, u32)>) -> Option<(u32, u32)> {
    let mut counts: Vec<((u32, u32), usize)> = Vec::new();
    for size in sizes {
        match counts.iter_mut().find(|(s, _)| *s == size) {
            Some((_, n)) => *n += 1,
            None => counts.push((size, 1)),
        }
    }
    // `max_by_key` keeps the last of equal counts: from the back, that is the first seen.
    counts.iter().rev().max_by_key(|(_, n)| *n).map(|(s, _)| *s)
}

impl GrayFrame {
    /// A borrowed view of the samples.
    pub fn view(&self) -> FrameRef<'_> {
        FrameRef {
            width: self.width,
            height: self.height,
            bits: self.bits,
            pixels: &self.pixels,
        }
    }

    /// An all-zero frame.
    pub fn zeros(width: u32, height: u32, bits: u8) -> Self {
        Self {
            width,
            height,
            bits,
            pixels: vec![0; width as usize * height as usize],
        }
    }

    /// The largest sample value the frame's bit depth allows.
    pub fn max_value(&self) -> u16 {
        max_value_for_bits(self.bits)
    }

    /// The sample at column `i`, row `j` (`None` outside the frame).
    pub fn get(&self, i: u32, j: u32) -> Option<u16> {
        if i < self.width && j < self.height {
            self.pixels
                .get(j as usize * self.width as usize + i as usize)
                .copied()
        } else {
            None
        }
    }

    /// Reads an 8- or 16-bit greyscale TIFF or PNG. A 16-bit file's significant bits are
    /// taken from its largest sample (a 12-bit detector's frames stay 12-bit).
    pub fn load(path: &std::path::Path) -> Result<Self, FrameError> {
        let err = |why: String| FrameError {
            path: path.to_path_buf(),
            why,
        };
        let img = image::open(path).map_err(|e| err(describe_image_error(e)))?;
        let (width, height) = (img.width(), img.height());
        if width < 16 || height < 16 {
            return Err(err(format!(
                "{width}×{height} pixels is too small for a frame"
            )));
        }
        match img {
            image::DynamicImage::ImageLuma8(g) => Ok(Self {
                width,
                height,
                bits: 8,
                pixels: g.into_raw().into_iter().map(u16::from).collect(),
            }),
            image::DynamicImage::ImageLuma16(g) => {
                let pixels = g.into_raw();
                let max = pixels.iter().copied().max().unwrap_or(0);
                let bits = (16 - max.leading_zeros()).clamp(8, 16) as u8;
                Ok(Self {
                    width,
                    height,
                    bits,
                    pixels,
                })
            }
            other => Err(err(format!(
                "{:?} images are not greyscale frames (expected 8- or 16-bit grey)",
                other.color()
            ))),
        }
    }

    /// The frame as a 16-bit image with the samples unchanged (for TIFF/PNG files).
    pub fn to_image16(&self) -> Option<image::ImageBuffer<image::Luma<u16>, Vec<u16>>> {
        image::ImageBuffer::from_raw(self.width, self.height, self.pixels.clone())
    }

    /// An 8-bit view for looking at: the bit depth's full range mapped to 0–255.
    pub fn to_display8(&self) -> image::GrayImage {
        let scale = 255.0 / self.max_value() as f64;
        image::GrayImage::from_fn(self.width, self.height, |i, j| {
            let v = self.get(i, j).unwrap_or(0) as f64 * scale;
            image::Luma([v.round().clamp(0.0, 255.0) as u8])
        })
    }
}

/// A frame file that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {why}")]
pub struct FrameError {
    /// The file.
    pub path: std::path::PathBuf,
    /// What is wrong.
    pub why: String,
}

/// The TOML form of a fluoroscope calibration (`configs/*.toml`, table `[fluoroscope]`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationToml {
    /// The calibrated geometry.
    pub fluoroscope: Fluoroscope,
}

/// What a decoder's failure means for a frame file, in the reader's terms: the decoders speak
/// of buffers and colour types ("failed to fill whole buffer" is a file cut short).
fn describe_image_error(e: image::ImageError) -> String {
    use image::ImageError;
    match e {
        ImageError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => format!(
            "the file ends before its image data does (cut short, or its header is wrong): {io}"
        ),
        ImageError::Unsupported(u) => format!(
            "not a frame this reader takes ({u}); frames are 8- or 16-bit greyscale TIFF or PNG"
        ),
        ImageError::Decoding(d) => format!("not a readable TIFF or PNG image: {d}"),
        ImageError::Limits(l) => format!("the image is larger than this reader allows: {l}"),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame file cut short, or not an image at all, is reported in the reader's terms with
    /// the file's name, not only as the decoder's "failed to fill whole buffer".
    #[test]
    fn a_cut_or_foreign_frame_file_says_what_is_wrong_with_it()
    -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let frame = GrayFrame {
            width: 32,
            height: 32,
            bits: 16,
            pixels: (0..1024u16).map(|v| v * 60).collect(),
        };
        let whole = dir.path().join("whole.png");
        frame.to_image16().ok_or("a 16-bit image")?.save(&whole)?;
        let bytes = std::fs::read(&whole)?;
        let cut = dir.path().join("cut.png");
        std::fs::write(&cut, &bytes[..bytes.len() / 2])?;
        let text = dir.path().join("notes.tif");
        std::fs::write(&text, b"not an image")?;
        assert_eq!(GrayFrame::load(&whole)?.pixels, frame.pixels);
        for (path, expected) in [
            (&cut, "the file ends before its image data does"),
            (&text, "not a readable TIFF or PNG image"),
        ] {
            match GrayFrame::load(path) {
                Ok(_) => panic!("{} loaded", path.display()),
                Err(e) => {
                    let m = e.to_string();
                    assert!(
                        m.contains(expected) && m.contains(&*path.to_string_lossy()),
                        "{m}"
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn the_most_common_size_wins_and_a_tie_goes_to_the_first() {
        let (a, b) = ((700, 500), (1024, 1024));
        assert_eq!(most_common_size([a, b, b, b]), Some(b));
        assert_eq!(most_common_size([a, b, b, a]), Some(a));
        assert_eq!(most_common_size([]), None);
    }

    fn scope() -> Fluoroscope {
        Fluoroscope {
            principal_distance_mm: 1198.0,
            principal_offset_x_mm: 1.5,
            principal_offset_y_mm: -2.0,
            pixel_pitch_mm: 0.373,
            width_px: 1024,
            height_px: 1024,
        }
    }

    #[test]
    fn centre_of_image_is_between_middle_pixels() {
        let mut f = scope();
        f.principal_offset_x_mm = 0.0;
        f.principal_offset_y_mm = 0.0;
        let q = f.pixel_to_image_mm(&Point2::new(512.0, 512.0));
        assert!(q.coords.norm() < 1e-12);
        // Pixel centre (0.5, 0.5) is up and to the left.
        let q = f.pixel_to_image_mm(&Point2::new(0.5, 0.5));
        assert!(q.x < 0.0 && q.y > 0.0);
    }

    #[test]
    fn projection_matches_jointtrack_formula_and_inverts() {
        let f = scope();
        let x = Point3::new(18.5, 19.7, -1027.7);
        let px = f.project_to_pixel(&x).unwrap();
        let u = 512.0 + (-1198.0 * x.x / x.z + 1.5) / 0.373;
        let v = 512.0 - (-1198.0 * x.y / x.z - 2.0) / 0.373;
        assert!((px.x - u).abs() < 1e-9 && (px.y - v).abs() < 1e-9);
        // The back-projected ray through that pixel passes through the point.
        let d = f.ray_direction(&f.pixel_to_image_mm(&px));
        let along = x.coords.dot(&d);
        assert!((x.coords - d.into_inner() * along).norm() < 1e-9);
        assert!(f.project_to_pixel(&Point3::new(0.0, 0.0, 5.0)).is_none());
    }

    #[test]
    fn validation_rejects_nonsense() {
        let mut f = scope();
        assert!(f.validate().is_ok());
        f.principal_distance_mm = -1000.0;
        assert!(f.validate().is_err());
        let mut f = scope();
        f.pixel_pitch_mm = f64::NAN;
        assert!(f.validate().is_err());
    }

    #[test]
    fn toml_round_trip() {
        let c = CalibrationToml {
            fluoroscope: scope(),
        };
        let s = toml::to_string(&c).unwrap();
        let back: CalibrationToml = toml::from_str(&s).unwrap();
        assert_eq!(back.fluoroscope, c.fluoroscope);
    }
}
