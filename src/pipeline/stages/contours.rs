//! Contour stage: corrected frame + warm-start predictions → contour points of both
//! components (Sec. II-C, automated: `contours::detect`).

use nalgebra::Vector2;

use crate::contours::ContourPoint;
use crate::contours::detect::{
    ContourError, ContourSet, DetectorParams, Prediction, PreparedPrediction, detect_contours,
    detect_contours_prepared, detect_contours_preparing, prepare_predictions,
    prepare_predictions_in_background,
};
use crate::contours::support::{OutlineEdges, ShiftFit, ShiftPeak};
use crate::imaging::{Fluoroscope, FrameRef};
use crate::model::TriMesh;
use crate::parallel::joined;
use crate::pipeline::messages::{
    COMPONENTS, ContourHeader, ContourPointWire, FrameHeader, PoseWire, PredictionWire, Reason,
    Status,
};
use crate::pose::Pose;
use crate::registration::frame::{
    ALIGN_BAND_PX, AlignSearch, align_in_plane, align_in_plane_rotating_scored, edges_off_outline,
    shifted_in_plane,
};

/// The contour stage.
pub struct ContourStage {
    scope: Fluoroscope,
    params: DetectorParams,
    meshes: [TriMesh; 2],
    recover_band_px: f64,
    recentre: bool,
    /// Points each component had on the last frame it was detected on (0: none yet).
    last_points: [usize; 2],
    /// The meshes' edges, for scoring warm starts by edge support.
    outlines: [OutlineEdges; 2],
    /// Edge support of each tracked component's start on the last frame (after any
    /// re-centring): what the next frame's best start is compared with.
    last_support: [Option<f64>; 2],
    /// Each component's image motion since its last pose on this frame, where its start was
    /// shifted ([`OutlineEdges::best_shift`]).
    moved_px: [Option<Vector2<f64>>; 2],
    /// Each component's start on this frame where it was shifted: the start it was shifted
    /// from, by how many pixels (columns, rows) and the shifted start. Its detection moves
    /// the preparation of the first, if there is one, instead of preparing the second.
    shifted_from: [Option<(Pose, [i32; 2], Pose)>; 2],
    /// Predictions prepared ahead of their frame ([`prepare`](Self::prepare)).
    prepared: Vec<PreparedPrediction>,
    /// Detections that found their prediction prepared, per component.
    prepared_hits: u64,
}

/// A chosen start whose edge support is below this fraction of the last frame's is off its
/// silhouette: every motion model missed (a turn, a jerk). Measured on the synthetic rise
/// (noisy frames, the four motion models): starts within ~5 px keep ≥ 0.8 of the true pose's
/// support, starts 10–30 px off mostly ≤ 0.4 of it (0–0.54: a start off mainly by a turn
/// keeps part of its outline on the edges).
const LOW_SUPPORT_FRACTION: f64 = 0.6;

/// How far (pixels, each image axis) a tracked start whose edge support is low is shifted
/// to find its edges before the search is called: where the synthetic rise starts and stops
/// (the recipe's shank tilt, `12°·sin(πτ)`, starts and stops at full speed) every motion
/// model misses by 10–30 px.
const SHIFT_SEARCH_PX: i32 = 32;

/// [`PredictionWire::recentred`] of a start the search ([`align_in_plane`]) moved.
pub const RECENTRED: u32 = 1;

/// [`PredictionWire::recentred`] of a start moved by its outline's best shift
/// ([`OutlineEdges::best_shift`]).
pub const SHIFTED: u32 = 2;

/// A component whose contour has shrunk below this fraction of the last frame's was predicted
/// off its silhouette (a constant-velocity step overshoots by up to 8 mm, ~25 px, where the
/// chair rise stops): its start is re-centred and the frame detected again.
const SHRUNK_FRACTION: f64 = 0.6;

/// The re-centring search for a lost track or one predicted across more than two frames,
/// per component: the chair rise moves a component by up to 12 mm (~30 px) per frame and
/// over the rise by ~75 mm (~300 px); the thigh turns from horizontal to upright (the femoral
/// silhouette by ~90° in the image plane) while the shank leans forward and back by ~10–30°.
/// The edges are then taken from the whole frame.
const RECOVER_SEARCH: [AlignSearch; 2] = [
    AlignSearch {
        max_shift_px: 320,
        coarse_step_px: 8,
        cap_px: 12.0,
        max_turn_deg: 90.0,
        turn_step_deg: 5.0,
    },
    AlignSearch {
        max_shift_px: 320,
        coarse_step_px: 8,
        cap_px: 12.0,
        max_turn_deg: 30.0,
        turn_step_deg: 5.0,
    },
];

/// Edges within this distance (pixels) of the placed femoral outline are left out of a lost
/// tray's search ([`edges_off_outline`]): the femoral search places its outline to a pixel,
/// but drawn at the last pose turned in the image plane, its silhouette differs from the
/// frame's by a few pixels where the thigh turned out of plane.
const PLACED_OUTLINE_REACH_PX: f64 = 4.0;

/// The femoral and tibial components' indices in [`COMPONENTS`] and the per-component arrays.
const FEMORAL: usize = 0;
const TIBIAL: usize = 1;

/// A femoral recovery search placed its outline well enough to take its edges out of a lost
/// tray's search when its mean truncated distance to the edges is at most this (pixels, of the
/// search's 12-px cap): the femoral searches of the gap tests (`tests/tracking_gap`) found the
/// right places at 3.5–6.2 px (6.2 with the thigh turned 45° since its last pose), while the
/// tray's outline drawn at its last pose after a long gap scored 7.9–8.9 px, at the right
/// place or not: an outline that explains the edges no better than that takes none away.
const PLACED_MAX_SCORE_PX: f32 = 7.0;

/// The components touch at the knee, so where the rise starts or stops, faster than a
/// motion model predicts, both move by nearly the same image shift since their last poses:
/// a component's move this close (pixels) to its partner's agrees with it.
const PARTNER_SHIFT_PX: f64 = 6.0;

/// The peak to take from `fit`: its best if that clearly wins; if two places fit about as
/// well (the tray's outline near standing), the one of them that agrees with the partner
/// component's move on this frame, if exactly one does, else the one of them covered by
/// clearly more of the outline's length ([`ShiftFit::better_covered`]); else none.
/// `partner` is the partner's image motion since its last pose and the offset of the
/// shifted start from this component's last pose (pixels).
fn clear_shift(fit: &ShiftFit, partner: Option<(Vector2<f64>, Vector2<f64>)>) -> Option<ShiftPeak> {
    if fit.is_clear() {
        return Some(fit.best);
    }
    let runner = fit.runner_up?;
    if let Some((partner_px, offset_px)) = partner {
        let agrees =
            |p: &ShiftPeak| (p.shift_px + offset_px - partner_px).norm() <= PARTNER_SHIFT_PX;
        match (agrees(&fit.best), agrees(&runner)) {
            (true, false) => return Some(fit.best),
            (false, true) => return Some(runner),
            _ => {}
        }
    }
    fit.better_covered()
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
            recover_band_px,
            recentre,
            last_points: [0; 2],
            outlines: [OutlineEdges::new(&meshes[0]), OutlineEdges::new(&meshes[1])],
            last_support: [None; 2],
            moved_px: [None; 2],
            shifted_from: [None; 2],
            prepared: Vec::new(),
            prepared_hits: 0,
            meshes,
        }
    }

    /// How many component detections found their prediction prepared by
    /// [`prepare`](Self::prepare) so far.
    pub fn prepared_hits(&self) -> u64 {
        self.prepared_hits
    }

    /// The detector settings of a frame with these predictions: a wider band while a track
    /// is recovering, and no guidance and no refit along the edge where a prediction is
    /// [`uncertain`]. They depend on the
    /// predictions alone, so that [`prepare`](Self::prepare) prepares with the settings the
    /// frame is detected with; a start moved on the frame itself (shifted onto its edges or
    /// re-centred after its contour shrank) keeps the frame's guidance.
    fn frame_params(&self, predictions: &[PredictionWire; 2], frame_index: u64) -> DetectorParams {
        let recovering = predictions.iter().any(|p| p.recovering != 0);
        // The guidance takes faint edges near a prediction as its boundary by the model's
        // word, which a start that was searched for (the configured first pose, a gap, a lost
        // track) has not earned: from rough first-frame starts (`experiment acquisition`, 45
        // starts) guided detection left 2 trays wrong at the end, unguided none.
        let searched = predictions.iter().any(|p| uncertain(p, frame_index));
        // The refit along the edge, likewise, only for tracked starts: on searched-for frames
        // it put both components right from frame 0 on 26 of the same 45 starts (31
        // without) and left one tray wrong at the end (none without).
        DetectorParams {
            band_px: if recovering {
                self.params.band_px.max(self.recover_band_px)
            } else {
                self.params.band_px
            },
            guided_px: if searched { 0.0 } else { self.params.guided_px },
            along_edge_px: if searched {
                0.0
            } else {
                self.params.along_edge_px
            },
            ..self.params
        }
    }

    /// Prepares, before frame `frame_index` arrives, the silhouettes, bands and rim offsets
    /// of the starts it may take ([`PreparedPrediction`]): for each tracked component its
    /// prediction and every alternative ([`Predictor::alternatives`]), up to four starts. One
    /// start of each component takes ~6.5 ms (`fluorotrack experiment contour-check`), four
    /// ~26 ms of the ~90 ms a live frame period leaves idle. [`process`](Self::process) uses
    /// them where they are the chosen starts, and detection on the frame then costs about
    /// half as much; a chosen start that is shifted onto its edges uses its preparation
    /// moved ([`PreparedPrediction::translated`]). Preparing only the last frame's kind of
    /// start and the constant-acceleration one left 10 of 28 shifted starts without one
    /// (30-s soak). Otherwise it changes no result: a start that was not prepared is
    /// prepared when the frame comes.
    ///
    /// [`Predictor::alternatives`]: crate::pipeline::stages::predictor::Predictor::alternatives
    pub fn prepare(
        &mut self,
        frame_index: u64,
        predictions: &[PredictionWire; 2],
        alternatives: &[Vec<Pose>; 2],
    ) {
        let params = self.frame_params(predictions, frame_index);
        let mut wanted: Vec<Prediction<'_>> = Vec::new();
        for i in 0..2 {
            if uncertain(&predictions[i], frame_index) {
                continue;
            }
            let Some(start) = predictions[i].start.to_pose() else {
                continue;
            };
            let mut poses = vec![start];
            for pose in &alternatives[i] {
                if !poses.contains(pose) {
                    poses.push(*pose);
                }
            }
            wanted.extend(poses.into_iter().map(|pose| Prediction {
                component: COMPONENTS[i],
                mesh: &self.meshes[i],
                camera_from_model: pose,
            }));
        }
        let held = |p: &PreparedPrediction, w: &Prediction<'_>| {
            p.is_for(w.component, &w.camera_from_model, &params)
        };
        self.prepared.retain(|p| wanted.iter().any(|w| held(p, w)));
        let missing: Vec<Prediction<'_>> = wanted
            .into_iter()
            .filter(|w| !self.prepared.iter().any(|p| held(p, w)))
            .collect();
        // A start that cannot be prepared fails again, with its reason, on its frame.
        let made = prepare_predictions_in_background(&missing, &self.scope, &params);
        self.prepared
            .extend(made.into_iter().filter_map(Result::ok));
    }

    /// Chooses component `i`'s start among the predictor's (`start`) and its `alternatives`
    /// by edge support ([`OutlineEdges::support`]), recorded in `prediction.chosen`; `true`
    /// if even the best lies well below the last frame's support: every motion model missed
    /// (a turn, a jerk), and the start needs re-centring.
    fn choose_start(
        &mut self,
        view: FrameRef<'_>,
        frame_index: u64,
        i: usize,
        alternatives: &[Pose],
        prediction: &mut PredictionWire,
        start: &mut Pose,
    ) -> bool {
        let mesh = &self.meshes[i];
        let outlines = &self.outlines[i];
        let scored = std::iter::once(*start)
            .chain(alternatives.iter().copied())
            .enumerate()
            .filter_map(|(k, pose)| {
                let support = outlines.support(mesh, &pose, &self.scope, view)?;
                Some((k, pose, support))
            })
            // Ties keep the earlier (the predictor's own start first).
            .fold(None, |best: Option<(usize, Pose, f64)>, c| match best {
                Some(b) if b.2 >= c.2 => Some(b),
                _ => Some(c),
            });
        let Some((k, mut pose, mut support)) = scored else {
            return false;
        };
        prediction.chosen = k as u32;
        let reference = self.last_support[i];
        let is_low = |support: f64| reference.is_some_and(|r| support < LOW_SUPPORT_FRACTION * r);
        let mut low = is_low(support);
        if low {
            tracing::debug!(
                "frame {frame_index}: {} start off its silhouette (edge support {support:.3}, last frame {:.3})",
                COMPONENTS[i].name(),
                reference.unwrap_or(0.0)
            );
            // A start a few millimetres off is moved onto its edges by the outline's best
            // shift; only one that no nearby shift brings back needs the search. A shift of
            // `pose` stands for this image motion since the last pose plus the shift:
            let last_pose = alternatives.first().copied().unwrap_or(*start);
            let image_of = |p: &Pose| self.scope.project_to_pixel(&(p * mesh.volume_centroid()));
            let offset_px = image_of(&pose)
                .zip(image_of(&last_pose))
                .map(|(a, b)| a - b);
            let partner = self.moved_px[1 - i].zip(offset_px);
            let fit = outlines.best_shift(mesh, &pose, &self.scope, view, SHIFT_SEARCH_PX);
            if let Some(fit) = fit
                && let Some(ShiftPeak {
                    shift_px,
                    support: shifted,
                    ..
                }) = clear_shift(&fit, partner)
                && !is_low(shifted)
                // A best shift on the search's edge may be the slope of a peak beyond it.
                && shift_px.amax() < SHIFT_SEARCH_PX as f64
            {
                self.moved_px[i] = offset_px.map(|o| o + shift_px);
                let centroid = pose * mesh.volume_centroid();
                let from = pose;
                pose = shifted_in_plane(&pose, &centroid, &shift_px, &self.scope);
                // Best shifts are whole pixels.
                let whole = [shift_px.x.round() as i32, shift_px.y.round() as i32];
                self.shifted_from[i] = Some((from, whole, pose));
                support = shifted;
                prediction.recentred = SHIFTED;
                low = false;
                tracing::debug!(
                    "frame {frame_index}: {} start shifted by ({:.0}, {:.0}) px onto its edges (edge support {support:.3})",
                    COMPONENTS[i].name(),
                    shift_px.x,
                    shift_px.y
                );
            } else if let Some(fit) = fit {
                // What the search is then called for, so that a frame it costs can be read.
                tracing::debug!(
                    "frame {frame_index}: {} start not shifted: best shift {:?} px (edge support {:.3}, coverage {:.2}), runner-up {:?}, partner's move and this start's offset {:?} px",
                    COMPONENTS[i].name(),
                    fit.best.shift_px.as_slice(),
                    fit.best.support,
                    fit.best.coverage,
                    fit.runner_up
                        .map(|r| ([r.shift_px.x, r.shift_px.y], r.support, r.coverage)),
                    partner.map(|(p, o)| ([p.x, p.y], [o.x, o.y]))
                );
            }
        }
        if k != 0 || prediction.recentred == SHIFTED {
            *start = pose;
            prediction.start = PoseWire::from(&pose);
        }
        self.last_support[i] = Some(support);
        low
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

    /// `start`, or, if component `i`'s centroid projects off the image (a lost track that went
    /// on moving with its partner, or a start predicted out of view), `start` moved parallel
    /// to the image plane so that it projects to the image centre: the search around it then
    /// covers the middle of the frame.
    fn in_view(&self, i: usize, start: &Pose) -> Pose {
        let centroid = start * self.meshes[i].volume_centroid();
        let (w, h) = (self.scope.width_px as f64, self.scope.height_px as f64);
        let inside = self
            .scope
            .project_to_pixel(&centroid)
            .is_some_and(|p| p.x >= 0.0 && p.y >= 0.0 && p.x < w && p.y < h);
        if inside || centroid.z >= 0.0 {
            return *start;
        }
        let centre_mm = self
            .scope
            .pixel_to_image_mm(&nalgebra::Point2::new(0.5 * w, 0.5 * h));
        // The point at the centroid's depth on the ray through the image centre.
        let s = -centroid.z / self.scope.principal_distance_mm;
        let mut moved = *start;
        moved.translation.vector.x += centre_mm.x * s - centroid.x;
        moved.translation.vector.y += centre_mm.y * s - centroid.y;
        moved
    }

    /// Detects around `starts`, from their prepared predictions where [`prepare`](Self::prepare)
    /// made them; a prediction that cannot be used (its silhouette off the image) drops that
    /// component for this frame, with the reason, instead of the frame.
    fn detect(
        &mut self,
        view: FrameRef<'_>,
        params: &DetectorParams,
        starts: &[Pose],
    ) -> Result<ContourSet, ContourError> {
        let mut parts: Vec<Option<Result<PreparedPrediction, ContourError>>> = COMPONENTS
            .iter()
            .zip(starts)
            .map(|(&c, pose)| {
                let k = self
                    .prepared
                    .iter()
                    .position(|p| p.is_for(c, pose, params))?;
                Some(Ok(self.prepared.swap_remove(k)))
            })
            .collect();
        self.prepared_hits += parts.iter().filter(|p| p.is_some()).count() as u64;
        // A shifted start: its unshifted start's preparation, moved, whether that was
        // prepared before the frame or is prepared now (both on their own cores), so that the
        // result does not depend on the timing.
        let shifted: Vec<(usize, Pose, [i32; 2], Pose)> = (0..2)
            .filter(|&i| parts[i].is_none())
            .filter_map(|i| {
                let (from, shift_px, to) = self.shifted_from[i]?;
                (to == starts[i]).then_some((i, from, shift_px, to))
            })
            .collect();
        let mut bases: Vec<Option<PreparedPrediction>> = shifted
            .iter()
            .map(|&(i, from, ..)| {
                let k = self
                    .prepared
                    .iter()
                    .position(|p| p.is_for(COMPONENTS[i], &from, params))?;
                Some(self.prepared.swap_remove(k))
            })
            .collect();
        let unprepared: Vec<Prediction<'_>> = shifted
            .iter()
            .zip(&bases)
            .filter(|(_, b)| b.is_none())
            .map(|(&(i, from, ..), _)| Prediction {
                component: COMPONENTS[i],
                mesh: &self.meshes[i],
                camera_from_model: from,
            })
            .collect();
        let mut fresh = prepare_predictions(&unprepared, &self.scope, params).into_iter();
        for (base, &(i, _, shift_px, to)) in bases.iter_mut().zip(&shifted) {
            let base = match base.take() {
                Some(b) => Some(b),
                None => fresh.next().and_then(Result::ok),
            };
            // Where the border cuts the band, or the unshifted start does not project,
            // the shifted start is prepared itself.
            parts[i] = base
                .and_then(|b| b.translated(to, shift_px, &self.scope))
                .map(Ok);
        }
        let missing: Vec<Prediction<'_>> = self
            .predictions(starts)
            .into_iter()
            .zip(&parts)
            .filter_map(|(p, part)| part.is_none().then_some(p))
            .collect();
        // Starts prepared now are prepared beside the frame's filtering. Where one cannot be
        // used, the detection is made again below, without it.
        if !missing.is_empty() {
            let have: Vec<&PreparedPrediction> = parts
                .iter()
                .flatten()
                .filter_map(|p| p.as_ref().ok())
                .collect();
            match detect_contours_preparing(view, &self.scope, params, &have, &missing) {
                Err(ContourError::Prediction { .. }) => {}
                done => return done,
            }
        }
        let mut made = prepare_predictions(&missing, &self.scope, params).into_iter();
        let parts: Vec<Result<PreparedPrediction, ContourError>> = parts
            .iter_mut()
            .filter_map(|part| part.take().or_else(|| made.next()))
            .collect();
        let mut ok = Vec::new();
        let mut errors = Vec::new();
        for part in parts {
            match part {
                Ok(p) => ok.push(p),
                Err(e) => errors.push(e),
            }
        }
        let mut errors = errors.into_iter();
        let (component, why) = match errors.next() {
            None => {
                let all: Vec<&PreparedPrediction> = ok.iter().collect();
                match detect_contours_prepared(view, &self.scope, params, &all) {
                    Err(ContourError::Prediction { component, why }) => (component, why),
                    other => return other,
                }
            }
            Some(ContourError::Prediction { component, why }) => (component, why),
            Some(e) => return Err(e),
        };
        // Both unusable: the frame has no prediction left.
        if let Some(e) = errors.next() {
            return Err(e);
        }
        let usable: Vec<&PreparedPrediction> = ok
            .iter()
            .filter(|p| p.component().name() != component)
            .collect();
        let mut set = detect_contours_prepared(view, &self.scope, params, &usable)?;
        let dropped = format!("the predicted {component} silhouette is unusable: {why}");
        set.empty_reason = Some(match set.empty_reason.take() {
            Some(r) => format!("{dropped}; {r}"),
            None => dropped,
        });
        Ok(set)
    }

    /// Moves the starts of components `which` parallel to the image plane onto the edges of a
    /// wide band around all predictions (the registration then fits all six DOF from there).
    /// A wide detection that fails leaves the starts as they were: the narrow one reports why.
    fn recentre(
        &self,
        view: FrameRef<'_>,
        frame_index: u64,
        which: &[usize],
        predictions: &mut [PredictionWire; 2],
        starts: &mut [Pose],
    ) {
        if which.is_empty() {
            return;
        }
        let lost = |p: &PredictionWire| p.needs_search(frame_index);
        let any_lost = which.iter().any(|&i| lost(&predictions[i]));
        // The wide detection only places the starts (to a pixel): no rim correction, no
        // refit along the edge (with it, 3 femurs of `experiment acquisition`'s 45 rough
        // starts ended wrong, 2 without), and no guidance (an uncertain start would vouch for
        // faint edges beside it).
        let search = DetectorParams {
            band_px: self.params.band_px.max(ALIGN_BAND_PX),
            rim_correction: false,
            guided_px: 0.0,
            along_edge_px: 0.0,
            ..self.params
        };
        // A lost component may be anywhere: the whole frame's edges (no predictions).
        let around = if any_lost {
            detect_contours(view, &self.scope, &search, &[])
        } else {
            detect_contours(view, &self.scope, &search, &self.predictions(starts))
        };
        let set = match around {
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
        // Each moved start, with whether it is placed well enough to explain its edges: the
        // recovery search's score ([`align_in_plane_rotating_scored`]) within
        // [`PLACED_MAX_SCORE_PX`]; a tracked start or a shift-only re-centring is taken as
        // placed.
        let align = |i: usize, edges: &[ContourPoint]| -> (Pose, bool) {
            if lost(&predictions[i]) {
                let from = self.in_view(i, &starts[i]);
                align_in_plane_rotating_scored(
                    edges,
                    &self.meshes[i],
                    &from,
                    &self.scope,
                    &RECOVER_SEARCH[i],
                )
                .map_or((from, false), |(pose, score_px)| {
                    (pose, score_px <= PLACED_MAX_SCORE_PX)
                })
            } else {
                (
                    align_in_plane(edges, &self.meshes[i], &starts[i], &self.scope),
                    true,
                )
            }
        };
        let moved: Vec<Pose> = if which.contains(&TIBIAL) && lost(&predictions[TIBIAL]) {
            // A lost tray is searched for once the femoral component is placed, among the
            // edges its outline leaves ([`edges_off_outline`]); a femoral search that found
            // no good place takes nothing away.
            let (femoral, placed) = if which.contains(&FEMORAL) {
                align(FEMORAL, &edges)
            } else {
                (starts[FEMORAL], true)
            };
            let rest = if placed {
                edges_off_outline(
                    &edges,
                    &self.meshes[FEMORAL],
                    &femoral,
                    &self.scope,
                    PLACED_OUTLINE_REACH_PX,
                )
            } else {
                edges.clone()
            };
            let (tibial, _) = align(TIBIAL, &rest);
            which
                .iter()
                .map(|&i| if i == TIBIAL { tibial } else { femoral })
                .collect()
        } else {
            match which {
                // Both components on their own cores (~3.5 ms each).
                [first, second] => std::thread::scope(|s| {
                    let other = s.spawn(|| align(*second, &edges).0);
                    let mine = align(*first, &edges).0;
                    vec![mine, joined(other)]
                }),
                _ => which.iter().map(|&i| align(i, &edges).0).collect(),
            }
        };
        for (&i, moved) in which.iter().zip(moved) {
            if moved != starts[i] {
                starts[i] = moved;
                predictions[i].start = PoseWire::from(&moved);
                predictions[i].recentred = RECENTRED;
            }
        }
    }

    /// Detects the contours of a corrected frame around `predictions` (femoral, tibial),
    /// each tracked component from whichever of its prediction and `alternatives`
    /// ([`crate::pipeline::stages::predictor::Predictor::alternatives`]) lies best on the
    /// frame's edges. A skipped frame, a detector error (e.g. a prediction outside the image)
    /// or an empty set gives a message without points and the reason; tracking goes on with
    /// the next frame.
    pub fn process(
        &mut self,
        frame: &FrameHeader,
        pixels: &[u16],
        predictions: [PredictionWire; 2],
        alternatives: &[Vec<Pose>; 2],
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
        let k = frame.frame_index;
        let params = self.frame_params(&predictions, k);
        let view = FrameRef {
            width: frame.width,
            height: frame.height,
            bits: frame.bits as u8,
            pixels,
        };
        // Uncertain predictions are searched for; tracked ones take the best-supported start
        // and are searched for only when even that misses.
        let mut which = Vec::new();
        self.moved_px = [None; 2];
        self.shifted_from = [None; 2];
        for i in 0..2 {
            if uncertain(&header.predictions[i], k) {
                // The reference support belongs to a track followed frame to frame.
                self.last_support[i] = None;
                which.push(i);
            } else if self.choose_start(
                view,
                k,
                i,
                &alternatives[i],
                &mut header.predictions[i],
                &mut starts[i],
            ) {
                which.push(i);
            }
        }
        if self.recentre {
            self.recentre(view, k, &which, &mut header.predictions, &mut starts);
            // The reference is the support where the search put the start, not where the
            // motion models did: a frame that is darker or partly out of view from now on
            // lowers it, instead of sending every later frame through the search.
            for &i in &which {
                if self.last_support[i].is_some() {
                    self.last_support[i] =
                        self.outlines[i].support(&self.meshes[i], &starts[i], &self.scope, view);
                }
            }
        }
        let mut detected = self.detect(view, &params, &starts);
        if self.recentre
            && let Ok(set) = &detected
        {
            let shrunk: Vec<usize> = (0..2)
                .filter(|&i| {
                    header.predictions[i].recentred != RECENTRED
                        && (set.of(COMPONENTS[i]).len() as f64)
                            < SHRUNK_FRACTION * self.last_points[i] as f64
                })
                .collect();
            if !shrunk.is_empty() {
                tracing::debug!("frame {k}: contour of {shrunk:?} shrank, re-centring");
                self.recentre(view, k, &shrunk, &mut header.predictions, &mut starts);
                if shrunk
                    .iter()
                    .any(|&i| header.predictions[i].recentred == RECENTRED)
                {
                    detected = self.detect(view, &params, &starts);
                }
            }
        }
        match detected {
            Ok(set) => {
                let mut points = Vec::new();
                for (i, c) in COMPONENTS.into_iter().enumerate() {
                    let of = set.of(c);
                    header.predictions[i].points = of.len() as u32;
                    self.last_points[i] = of.len();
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

#[cfg(test)]
mod tests {
    use super::*;

    fn prediction(from_frame: u64, recovering: u32) -> PredictionWire {
        PredictionWire {
            from_frame,
            recovering,
            ..Default::default()
        }
    }

    #[test]
    fn an_ambiguous_shift_is_taken_where_the_partner_agrees_or_it_is_better_covered() {
        let peak = |(x, y): (f64, f64), support: f64, coverage: f64| ShiftPeak {
            shift_px: Vector2::new(x, y),
            support,
            coverage,
        };
        // Best with support 1 and coverage 0.6; runner-up given.
        let fit = |best: (f64, f64), runner: Option<ShiftPeak>| ShiftFit {
            best: peak(best, 1.0, 0.6),
            runner_up: runner,
        };
        // The partner moved 22 px right since its last pose; this start is 10 px right of
        // this component's last pose.
        let partner = Some((Vector2::new(22.0, 0.0), Vector2::new(10.0, 0.0)));
        // A clear best is taken whatever the partner did.
        let clear = fit((9.0, 3.0), Some(peak((9.0, -6.0), 0.5, 0.9)));
        assert_eq!(clear_shift(&clear, None), Some(clear.best));
        // Two places: the one whose move agrees with the partner's, best or runner-up…
        let runner = peak((11.0, 2.0), 0.95, 0.6);
        let two = fit((10.0, 9.0), Some(runner));
        assert_eq!(clear_shift(&two, partner), Some(runner));
        let two = fit((11.0, 2.0), Some(peak((10.0, 12.0), 0.95, 0.6)));
        assert_eq!(clear_shift(&two, partner), Some(two.best));
        // …none without a partner move, or when both or neither agree, if both are
        // about as well covered…
        assert_eq!(clear_shift(&two, None), None);
        let both = fit((11.0, 2.0), Some(peak((12.0, -3.0), 0.95, 0.63)));
        assert_eq!(clear_shift(&both, partner), None);
        let neither = fit((21.0, 2.0), Some(peak((9.0, -6.0), 0.95, 0.57)));
        assert_eq!(clear_shift(&neither, partner), None);
        // …and else the better covered (the partner's agreement goes first).
        let covered = peak((12.0, -3.0), 0.95, 0.7);
        let both = fit((11.0, 2.0), Some(covered));
        assert_eq!(clear_shift(&both, partner), Some(covered));
        assert_eq!(clear_shift(&both, None), Some(covered));
        let neither = fit((21.0, 2.0), Some(peak((9.0, -6.0), 0.95, 0.5)));
        assert_eq!(clear_shift(&neither, partner), Some(neither.best));
        let agrees_less_covered = fit((10.0, 9.0), Some(peak((11.0, 2.0), 0.95, 0.4)));
        assert_eq!(
            clear_shift(&agrees_less_covered, partner),
            agrees_less_covered.runner_up
        );
    }

    #[test]
    fn a_prediction_is_uncertain_on_the_first_frame_across_a_gap_and_after_a_lost_track() {
        assert!(
            !uncertain(&prediction(9, 0), 10),
            "the previous frame's pose"
        );
        assert!(uncertain(&prediction(8, 0), 10), "a dropped frame between");
        assert!(
            uncertain(&prediction(u64::MAX, 0), 0),
            "the configured pose"
        );
        assert!(uncertain(&prediction(9, 1), 10), "a lost track");
    }
}
