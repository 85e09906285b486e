//! Contour stage: corrected frame + warm-start predictions → contour points of both
//! components (Sec. II-C, automated: `contours::detect`).

use crate::contours::ContourPoint;
use crate::contours::detect::{DetectorParams, Prediction, detect_contours};
use crate::imaging::{Fluoroscope, FrameRef};
use crate::model::TriMesh;
use crate::pipeline::messages::{
    COMPONENTS, ContourHeader, ContourPointWire, FrameHeader, PoseWire, PredictionWire, Reason,
    Status,
};
use crate::pose::Pose;
use crate::registration::frame::{ALIGN_BAND_PX, align_in_plane};

/// The contour stage.
pub struct ContourStage {
    scope: Fluoroscope,
    params: DetectorParams,
    meshes: [TriMesh; 2],
    recover_band_px: f64,
    recentre: bool,
}

/// Whether a prediction may be far from where the component is: the configured start pose,
/// a step over dropped or failed frames, or the last good pose of a lost track. The chair
/// rise moves a component by up to 12 mm (about 30 px) per frame at 7.5 fps and a
/// constant-velocity step misses by up to 8 mm over one frame but 19 mm over two (measured on
/// the synthetic trial's truth), past what a band that keeps neighbouring edges out covers.
pub fn uncertain(p: &PredictionWire, frame_index: u64) -> bool {
    p.recovering != 0 || p.from_frame == u64::MAX || frame_index > p.from_frame.saturating_add(1)
}

impl ContourStage {
    /// A stage detecting with `params` (its `band_px` while tracking) and `recover_band_px`
    /// around a prediction from a lost track; with `recentre`, [`uncertain`] predictions are
    /// re-centred on the frame's edges first ([`align_in_plane`]).
    pub fn new(
        scope: Fluoroscope,
        params: DetectorParams,
        meshes: [TriMesh; 2],
        recover_band_px: f64,
        recentre: bool,
    ) -> Self {
        Self {
            scope,
            params,
            meshes,
            recover_band_px,
            recentre,
        }
    }

    fn predictions<'a>(&'a self, starts: &[Pose]) -> Vec<Prediction<'a>> {
        COMPONENTS
            .iter()
            .zip(&self.meshes)
            .zip(starts)
            .map(|((&component, mesh), pose)| Prediction {
                component,
                mesh,
                camera_from_model: *pose,
            })
            .collect()
    }

    /// Moves the uncertain starts parallel to the image plane onto the edges of a wide band
    /// around all predictions (the registration then fits all six DOF from there). A wide
    /// detection that fails leaves the starts as they were: the narrow one reports why.
    fn recentre(
        &self,
        view: FrameRef<'_>,
        frame_index: u64,
        predictions: &mut [PredictionWire; 2],
        starts: &mut [Pose],
    ) {
        let which: Vec<usize> = (0..2)
            .filter(|&i| uncertain(&predictions[i], frame_index))
            .collect();
        if which.is_empty() {
            return;
        }
        let search = DetectorParams {
            band_px: self.params.band_px.max(ALIGN_BAND_PX),
            ..self.params
        };
        let set = match detect_contours(view, &self.scope, &search, &self.predictions(starts)) {
            Ok(set) => set,
            Err(e) => {
                tracing::debug!("frame {frame_index}: no re-centring, wide detection failed: {e}");
                return;
            }
        };
        let edges: Vec<ContourPoint> = set
            .femoral
            .iter()
            .chain(&set.tibial)
            .chain(&set.unassigned)
            .copied()
            .collect();
        for i in which {
            let moved = align_in_plane(&edges, &self.meshes[i], &starts[i], &self.scope);
            if moved != starts[i] {
                starts[i] = moved;
                predictions[i].start = PoseWire::from(&moved);
                predictions[i].recentred = 1;
            }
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
        let view = FrameRef {
            width: frame.width,
            height: frame.height,
            bits: frame.bits as u8,
            pixels,
        };
        if self.recentre {
            self.recentre(
                view,
                frame.frame_index,
                &mut header.predictions,
                &mut starts,
            );
        }
        match detect_contours(view, &self.scope, &params, &self.predictions(&starts)) {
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
