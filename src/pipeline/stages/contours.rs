//! Contour stage: corrected frame + warm-start predictions → contour points of both
//! components (Sec. II-C, automated: `contours::detect`).

use crate::contours::detect::{DetectorParams, Prediction, detect_contours};
use crate::imaging::{Fluoroscope, FrameRef};
use crate::model::TriMesh;
use crate::pipeline::messages::{
    COMPONENTS, ContourHeader, ContourPointWire, FrameHeader, PredictionWire, Reason, Status,
};

/// The contour stage.
pub struct ContourStage {
    scope: Fluoroscope,
    params: DetectorParams,
    meshes: [TriMesh; 2],
    recover_band_px: f64,
}

impl ContourStage {
    /// A stage detecting with `params` (its `band_px` while tracking) and `recover_band_px`
    /// around a prediction from a lost track.
    pub fn new(
        scope: Fluoroscope,
        params: DetectorParams,
        meshes: [TriMesh; 2],
        recover_band_px: f64,
    ) -> Self {
        Self {
            scope,
            params,
            meshes,
            recover_band_px,
        }
    }

    /// Detects the contours of a corrected frame around `predictions` (femoral, tibial). A
    /// skipped frame, a detector error (e.g. a prediction outside the image) or an empty set
    /// gives a message without points and the reason; tracking goes on with the next frame.
    pub fn process(
        &self,
        frame: &FrameHeader,
        pixels: &[u16],
        predictions: [PredictionWire; 2],
    ) -> (ContourHeader, Vec<ContourPointWire>) {
        let mut header = ContourHeader {
            frame_index: frame.frame_index,
            capture_time_ns: frame.capture_time_ns,
            captured_mono_ns: frame.captured_mono_ns,
            status: Status::Ok as u32,
            _pad: 0,
            dropped_total: frame.dropped_total,
            predictions,
            stamps: frame.stamps,
            reason: Reason::default(),
        };
        if frame.status() != Status::Ok {
            header.status = Status::Skipped as u32;
            header.reason = frame.reason;
            return (header, Vec::new());
        }
        let mut starts = Vec::with_capacity(2);
        for (p, c) in predictions.iter().zip(COMPONENTS) {
            let Some(pose) = p.start.to_pose() else {
                header.status = Status::Skipped as u32;
                header.reason = Reason::new(&format!(
                    "frame {}: the {} start pose is not a rigid motion",
                    frame.frame_index,
                    c.name()
                ));
                return (header, Vec::new());
            };
            starts.push(pose);
        }
        let recovering = predictions.iter().any(|p| p.recovering != 0);
        let params = DetectorParams {
            band_px: if recovering {
                self.params.band_px.max(self.recover_band_px)
            } else {
                self.params.band_px
            },
            ..self.params
        };
        let preds: Vec<Prediction> = COMPONENTS
            .iter()
            .zip(&self.meshes)
            .zip(&starts)
            .map(|((&component, mesh), pose)| Prediction {
                component,
                mesh,
                camera_from_model: *pose,
            })
            .collect();
        let view = FrameRef {
            width: frame.width,
            height: frame.height,
            bits: frame.bits as u8,
            pixels,
        };
        match detect_contours(view, &self.scope, &params, &preds) {
            Ok(set) => {
                let mut points = Vec::new();
                for (i, c) in COMPONENTS.into_iter().enumerate() {
                    let of = set.of(c);
                    header.predictions[i].points = of.len() as u32;
                    points.extend(of.iter().map(|p| ContourPointWire::new(p, c)));
                }
                if let Some(why) = &set.empty_reason {
                    header.reason = Reason::new(why);
                }
                (header, points)
            }
            Err(e) => {
                header.status = Status::Skipped as u32;
                header.reason = Reason::new(&format!("frame {}: {e}", frame.frame_index));
                (header, Vec::new())
            }
        }
    }
}
