//! The distortion-correction stage: frames and points from the distorted (raw) pixel frame
//! to the corrected one of a [`DistortionCalibration`] (convention in
//! [`crate::imaging::calibration::distortion_fit`]).
//!
//! * Whole frames ([`Undistorter::undistort_into`]) through a remap table built once: for
//!   every corrected pixel centre the distorted source position from the inverse polynomial,
//!   stored as the index of its top-left neighbour and two bilinear weights, so a frame costs
//!   four loads and three interpolations per pixel and no polynomial evaluation. For looking
//!   at frames and for detectors that need a corrected image.
//! * Single points ([`Undistorter::correct_point`], [`Undistorter::distort_point`]): the
//!   tracker corrects only its contour points (`notes/algorithms.md` §3: "correct only edge
//!   points; never resample frames"), which is both cheaper and free of interpolation blur.
//!
//! Pixels whose source lies outside the frame or outside the disk the calibration covered
//! are set to 0 (the field stop is dark anyway).

use nalgebra::Point2;

use crate::imaging::calibration::DistortionCalibration;
use crate::imaging::{FrameRef, GrayFrame};

/// A frame that does not fit the correction, or a calibration that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CorrectionError {
    /// The frame's size differs from the calibration's.
    #[error(
        "frame is {frame_width}×{frame_height} pixels, but the distortion calibration is for {width}×{height}"
    )]
    SizeMismatch {
        /// Frame width.
        frame_width: u32,
        /// Frame height.
        frame_height: u32,
        /// Calibration width.
        width: u32,
        /// Calibration height.
        height: u32,
    },
    /// The frame buffer does not hold `width × height` samples.
    #[error("frame buffer holds {len} samples, but {width}×{height} needs {needed}")]
    BadBuffer {
        /// Samples present.
        len: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Samples needed.
        needed: usize,
    },
    /// The calibration itself is unusable.
    #[error("distortion calibration is not usable: {0}")]
    Calibration(String),
}

/// Marks a corrected pixel with no source.
const NO_SOURCE: u32 = u32::MAX;

/// One corrected pixel's source: top-left sample index and bilinear weights.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Remap {
    index: u32,
    fx: f32,
    fy: f32,
}

/// Resamples `src` (rows of `w`) into `out` through `table`, entry for entry.
fn remap(src: &[u16], w: usize, out: &mut [u16], table: &[Remap]) {
    for (o, r) in out.iter_mut().zip(table) {
        if r.index == NO_SOURCE {
            *o = 0;
            continue;
        }
        let k = r.index as usize;
        // The table only holds indices with a right and a lower neighbour.
        let (Some(top), Some(bottom)) = (src.get(k..k + 2), src.get(k + w..k + w + 2)) else {
            *o = 0;
            continue;
        };
        let t = top[0] as f32 + r.fx * (top[1] as f32 - top[0] as f32);
        let b = bottom[0] as f32 + r.fx * (bottom[1] as f32 - bottom[0] as f32);
        *o = (t + r.fy * (b - t) + 0.5) as u16;
    }
}

/// Distortion correction of frames and points; the identity when built without a calibration.
#[derive(Debug, Clone)]
pub struct Undistorter {
    width: u32,
    height: u32,
    calibration: Option<DistortionCalibration>,
    table: Vec<Remap>,
}

impl Undistorter {
    /// No correction (frames are copied, points returned unchanged).
    pub fn identity(width_px: u32, height_px: u32) -> Self {
        Self {
            width: width_px,
            height: height_px,
            calibration: None,
            table: Vec::new(),
        }
    }

    /// Builds the remap table of `calibration` (about 12 bytes per pixel).
    pub fn new(calibration: &DistortionCalibration) -> Result<Self, CorrectionError> {
        calibration
            .validate()
            .map_err(CorrectionError::Calibration)?;
        let (w, h) = (calibration.width_px, calibration.height_px);
        let mut table = Vec::with_capacity(w as usize * h as usize);
        let (wf, hf) = (w as f64, h as f64);
        for j in 0..h {
            for i in 0..w {
                let corrected = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
                let s = calibration.distort(&corrected);
                let inside = s.x >= 0.0 && s.y >= 0.0 && s.x <= wf && s.y <= hf;
                let entry = if !(inside && calibration.is_calibrated_at(&s)) {
                    Remap {
                        index: NO_SOURCE,
                        fx: 0.0,
                        fy: 0.0,
                    }
                } else {
                    // Sample coordinates (centres at integers), clamped to the outer centres.
                    let sx = (s.x - 0.5).clamp(0.0, wf - 1.0);
                    let sy = (s.y - 0.5).clamp(0.0, hf - 1.0);
                    let i0 = (sx.floor() as u32).min(w - 2);
                    let j0 = (sy.floor() as u32).min(h - 2);
                    Remap {
                        index: j0 * w + i0,
                        fx: (sx - i0 as f64) as f32,
                        fy: (sy - j0 as f64) as f32,
                    }
                };
                table.push(entry);
            }
        }
        Ok(Self {
            width: w,
            height: h,
            calibration: Some(calibration.clone()),
            table,
        })
    }

    /// Frame size this corrector takes.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The calibration, unless this is the identity.
    pub fn calibration(&self) -> Option<&DistortionCalibration> {
        self.calibration.as_ref()
    }

    /// Corrected position of a distorted (raw-frame) pixel position.
    pub fn correct_point(&self, distorted: &Point2<f64>) -> Point2<f64> {
        match &self.calibration {
            Some(c) => c.correct(distorted),
            None => *distorted,
        }
    }

    /// Distorted (raw-frame) position of a corrected pixel position.
    pub fn distort_point(&self, corrected: &Point2<f64>) -> Point2<f64> {
        match &self.calibration {
            Some(c) => c.distort(corrected),
            None => *corrected,
        }
    }

    /// Checks a frame against the corrector's size.
    fn check(&self, frame: &FrameRef<'_>) -> Result<(), CorrectionError> {
        if (frame.width, frame.height) != (self.width, self.height) {
            return Err(CorrectionError::SizeMismatch {
                frame_width: frame.width,
                frame_height: frame.height,
                width: self.width,
                height: self.height,
            });
        }
        let needed = self.width as usize * self.height as usize;
        if frame.pixels.len() != needed {
            return Err(CorrectionError::BadBuffer {
                len: frame.pixels.len(),
                width: frame.width,
                height: frame.height,
                needed,
            });
        }
        Ok(())
    }

    /// Undistorts `frame` into `out` (resized as needed and reused between frames).
    pub fn undistort_into(
        &self,
        frame: &GrayFrame,
        out: &mut GrayFrame,
    ) -> Result<(), CorrectionError> {
        self.check(&frame.view())?;
        out.width = frame.width;
        out.height = frame.height;
        out.bits = frame.bits;
        out.pixels.resize(frame.pixels.len(), 0);
        self.undistort_samples(frame.view(), &mut out.pixels)
    }

    /// Undistorts `frame` into `out`, a buffer of exactly `width × height` samples (e.g. a
    /// sample loaned from shared memory); the bit depth is the input's.
    pub fn undistort_samples(
        &self,
        frame: FrameRef<'_>,
        out: &mut [u16],
    ) -> Result<(), CorrectionError> {
        self.undistort_samples_on(frame, out, 1)
    }

    /// As [`Self::undistort_samples`], the rows split between `threads` threads (the same
    /// samples: each corrected pixel is computed alone), as the correction stage runs it.
    pub fn undistort_samples_on(
        &self,
        frame: FrameRef<'_>,
        out: &mut [u16],
        threads: usize,
    ) -> Result<(), CorrectionError> {
        self.check(&frame)?;
        if out.len() != frame.pixels.len() {
            return Err(CorrectionError::BadBuffer {
                len: out.len(),
                width: frame.width,
                height: frame.height,
                needed: frame.pixels.len(),
            });
        }
        if self.calibration.is_none() {
            out.copy_from_slice(frame.pixels);
            return Ok(());
        }
        let (src, w) = (frame.pixels, self.width as usize);
        let threads = threads.clamp(1, 8);
        // Whole rows per part, so that the parts are contiguous in `out` and in the table.
        let part = (self.height as usize).div_ceil(threads).max(1) * w;
        if threads == 1 || part >= out.len() {
            remap(src, w, out, &self.table);
            return Ok(());
        }
        std::thread::scope(|s| {
            let mut parts = out.chunks_mut(part).zip(self.table.chunks(part));
            let first = parts.next();
            for (o, t) in parts {
                s.spawn(move || remap(src, w, o, t));
            }
            if let Some((o, t)) = first {
                remap(src, w, o, t);
            }
        });
        Ok(())
    }

    /// Undistorts `frame` into a new frame.
    pub fn undistort(&self, frame: &GrayFrame) -> Result<GrayFrame, CorrectionError> {
        let mut out = GrayFrame::zeros(0, 0, frame.bits);
        self.undistort_into(frame, &mut out)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::calibration::beads::tests::render_phantom;
    use crate::imaging::calibration::calibrate_distortion;

    fn calibrated() -> (Undistorter, crate::imaging::distortion::DistortionModel) {
        let (frame, grid, model) = render_phantom(false, false, 1.0);
        let cal = calibrate_distortion(&frame, "grid", grid.truth.pitch_mm, &Default::default())
            .unwrap()
            .calibration;
        (Undistorter::new(&cal).unwrap(), model)
    }

    #[test]
    fn points_round_trip_and_match_the_true_inverse() {
        let (u, model) = calibrated();
        let cal = u.calibration().unwrap().clone();
        let mut worst_trip = 0.0f64;
        let mut worst_true = 0.0f64;
        for j in (20..500).step_by(13) {
            for i in (20..500).step_by(11) {
                let d = Point2::new(i as f64 + 0.3, j as f64 + 0.7);
                if !cal.is_calibrated_at(&d) {
                    continue;
                }
                let c = u.correct_point(&d);
                worst_trip = worst_trip.max((u.distort_point(&c) - d).norm());
                worst_true = worst_true.max((c - model.undistort_px(&d, 512, 512)).norm());
            }
        }
        assert!(worst_trip < 0.005, "round trip {worst_trip} px");
        assert!(worst_true < 0.3, "vs true inverse {worst_true} px");
    }

    #[test]
    fn undistorted_frame_matches_resampling_through_the_true_model() {
        let (u, model) = calibrated();
        // A smooth test pattern so that bilinear interpolation is nearly exact.
        let f = |x: f64, y: f64| 2000.0 + 800.0 * (x / 37.0).sin() * (y / 53.0).cos();
        let mut raw = GrayFrame::zeros(512, 512, 12);
        for j in 0..512 {
            for i in 0..512 {
                // The raw frame shows the ideal pattern distorted.
                let ideal =
                    model.undistort_px(&Point2::new(i as f64 + 0.5, j as f64 + 0.5), 512, 512);
                raw.pixels[j * 512 + i] = f(ideal.x, ideal.y).round() as u16;
            }
        }
        let mut out = GrayFrame::zeros(1, 1, 12);
        u.undistort_into(&raw, &mut out).unwrap();
        let mut worst = 0.0f64;
        let mut n = 0;
        for j in (100..412).step_by(7) {
            for i in (100..412).step_by(7) {
                let want = f(i as f64 + 0.5, j as f64 + 0.5);
                worst = worst.max((out.pixels[j * 512 + i] as f64 - want).abs());
                n += 1;
            }
        }
        // 0.1 px of position error is ≤ 2.5 counts on this pattern; interpolation ~1 count.
        assert!(n > 1000 && worst < 4.0, "worst {worst} counts");
        // Outside the calibrated disk the output is dark.
        assert_eq!(out.pixels[0], 0);
        // Split between threads (an odd count, so the parts differ in size): the same samples.
        for threads in [2, 3] {
            let mut split = vec![1u16; raw.pixels.len()];
            u.undistort_samples_on(raw.view(), &mut split, threads)
                .unwrap();
            assert!(split == out.pixels, "{threads} threads");
        }
    }

    #[test]
    fn wrong_sizes_are_refused_and_identity_copies() {
        let (u, _) = calibrated();
        let f = GrayFrame::zeros(256, 256, 12);
        let e = u.undistort(&f).unwrap_err();
        assert!(e.to_string().contains("256×256") && e.to_string().contains("512×512"));
        let mut bad = GrayFrame::zeros(512, 512, 12);
        bad.pixels.truncate(100);
        assert!(matches!(
            u.undistort(&bad),
            Err(CorrectionError::BadBuffer { .. })
        ));
        let id = Undistorter::identity(256, 256);
        let mut g = GrayFrame::zeros(256, 256, 12);
        g.pixels[1000] = 77;
        assert_eq!(id.undistort(&g).unwrap(), g);
        let p = Point2::new(3.25, 9.5);
        assert_eq!(id.correct_point(&p), p);
        assert_eq!(id.distort_point(&p), p);
    }
}
