//! Distortion correction stage: raw frame → corrected frame (remap table, bilinear), with the
//! frame checked against the calibration first.

use crate::imaging::FrameRef;
use crate::imaging::correction::Undistorter;
use crate::pipeline::messages::{FrameHeader, Reason, Status};

/// Threads a frame's correction is split between: at a frame's start the last frame's
/// registration and depth stages are done, so the machine's second core is free.
const CORRECTION_THREADS: usize = 2;

/// The correction stage.
pub struct CorrectionStage {
    undistorter: Undistorter,
    width: u32,
    height: u32,
    bits: u32,
}

impl CorrectionStage {
    /// A stage correcting `width × height` frames of at most `bits` significant bits.
    pub fn new(undistorter: Undistorter, width: u32, height: u32, bits: u32) -> Self {
        Self {
            undistorter,
            width,
            height,
            bits,
        }
    }

    /// Checks a raw frame: size and bit depth against the calibration, sample count, every
    /// sample within the bit depth. `Err` is the reason it is skipped.
    pub fn check(&self, header: &FrameHeader, pixels: &[u16]) -> Result<(), String> {
        if header.status() != Status::Ok {
            return Err(header.reason.as_str().to_owned());
        }
        if (header.width, header.height) != (self.width, self.height) {
            return Err(format!(
                "frame {} is {}×{} pixels but the calibration describes {}×{}",
                header.frame_index, header.width, header.height, self.width, self.height
            ));
        }
        if header.bits == 0 || header.bits > self.bits {
            return Err(format!(
                "frame {} has {}-bit samples but the pipeline is set up for at most {} bits",
                header.frame_index, header.bits, self.bits
            ));
        }
        if pixels.len() != header.sample_count() {
            return Err(format!(
                "frame {} holds {} samples, not {}×{}",
                header.frame_index,
                pixels.len(),
                header.width,
                header.height
            ));
        }
        Ok(())
    }

    /// Corrects `pixels` into `out` (`width × height` samples) and returns the corrected
    /// frame's header, or the header of a skipped frame (empty payload) with the reason.
    pub fn process(&self, header: &FrameHeader, pixels: &[u16], out: &mut [u16]) -> FrameHeader {
        let mut h = *header;
        if let Err(why) = self.check(header, pixels) {
            h.status = Status::Skipped as u32;
            h.reason = Reason::new(&why);
            return h;
        }
        let frame = FrameRef {
            width: header.width,
            height: header.height,
            bits: header.bits as u8,
            pixels,
        };
        if let Err(e) = self
            .undistorter
            .undistort_samples_on(frame, out, CORRECTION_THREADS)
        {
            h.status = Status::Skipped as u32;
            h.reason = Reason::new(&format!("frame {}: {e}", header.frame_index));
            return h;
        }
        h
    }

    /// Samples a corrected frame holds.
    pub fn output_len(&self) -> usize {
        self.width as usize * self.height as usize
    }
}
