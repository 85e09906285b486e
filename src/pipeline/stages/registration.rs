//! Registration stage (one per component): contour points + warm start → conventional pose
//! (LM over all 6 DOF, Sec. II-D1), published with its rays so that the depth stage can
//! refine it without the contour message.

use crate::contours::ContourPoint;
use crate::imaging::Fluoroscope;
use crate::model::{Component, TriMesh};
use crate::pipeline::messages::{
    ContourHeader, ContourPointWire, PoseHeader, PoseWire, RayWire, Reason, Status, component_index,
};
use crate::pose::Pose;
use crate::registration::cost::{Hints, RayCost};
use crate::registration::distance_map::DistanceMap;
use crate::registration::{Method, RegistrationParams, register_warm};
use crate::synthetic::silhouette::{ContourPrecision, Silhouette};

/// Fraction of the fitted silhouette's outline (pixels) the contour points must cover when the
/// component was searched for: a search that settled on the wrong edges gives a fit with a
/// low RMSD on a few hundred points of a ~1000-pixel outline (measured 5–41 %), while right
/// fits cover 65–100 % even with the other component's overlap taken out.
const MIN_SEARCH_COVERAGE: f64 = 0.5;

/// When a result counts as diverged from its start (the track is then lost, not moved).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DivergenceLimits {
    /// Largest translation from a tracked start (mm).
    pub max_translation_mm: f64,
    /// Largest rotation from a tracked start (degrees in the config).
    pub max_rotation_deg: f64,
    /// Largest translation from the configured first-frame pose (mm), while the component
    /// has no good pose in the contour stage's history
    /// ([`crate::pipeline::messages::PredictionWire::from_configured_pose`]: the session's
    /// start, or a restarted contour stage without the last poses, when that pose is stale
    /// too). In-plane only: the depth is the alignment's weakest part, and after a search it
    /// may have moved by more than a frame's motion.
    pub initial_max_translation_mm: f64,
    /// Largest rotation from the configured first-frame pose (degrees in the config).
    pub initial_max_rotation_deg: f64,
}

impl Default for DivergenceLimits {
    fn default() -> Self {
        // A knee at 7.5 fps moves its components by < 10 mm and < 10° between frames; a fit
        // that lands farther from a constant-velocity start has slipped to another minimum.
        // The configured pose is a person's alignment of the first frame instead, which is
        // off by what the eye misses: the depth, seen only as a few per cent of scale, by
        // tens of millimetres, the rotations by several degrees about each axis. Held to the
        // tracking limits, a start 10 mm / 8° per axis / 28 mm in depth off lost both
        // components' right fits on frame 0 (26 mm / 15.0° and 15.6° from the start) and the
        // recovery from that start then accepted wrong ones for frames after it.
        Self {
            max_translation_mm: 15.0,
            max_rotation_deg: 15.0,
            initial_max_translation_mm: 60.0,
            initial_max_rotation_deg: 30.0,
        }
    }
}

impl DivergenceLimits {
    /// Why `pose` is too far from `start`, if it is: `start` is the configured first-frame
    /// pose when `configured`, else a tracked start.
    pub fn check(&self, start: &Pose, pose: &Pose, configured: bool) -> Option<String> {
        let (max_mm, max_deg) = if configured {
            (
                self.initial_max_translation_mm,
                self.initial_max_rotation_deg,
            )
        } else {
            (self.max_translation_mm, self.max_rotation_deg)
        };
        let dt = (pose.translation.vector - start.translation.vector).norm();
        let da = pose.rotation.angle_to(&start.rotation).to_degrees();
        (dt > max_mm || da > max_deg).then(|| {
            let from = if configured {
                "a start from the configured first-frame pose"
            } else {
                "its start"
            };
            format!("diverged: {dt:.1} mm / {da:.1}° from {from} (limits {max_mm} mm / {max_deg}°)")
        })
    }
}

/// The registration settings of the three situations a frame can be in.
#[derive(Debug, Clone, Copy)]
pub struct Schedules {
    /// Predicted from a tracked pose: a short warm LM.
    pub tracking: RegistrationParams,
    /// Recovering a lost track from the last good pose (re-centred by the contour stage):
    /// the warm LM with more iterations and fresh ray searches, bounded so that a live
    /// stream is not stalled by it; a failure is retried on the next frame.
    pub recovery: RegistrationParams,
    /// The very first frame, from the configured pose, which may be several millimetres
    /// and degrees off, and the next one, which confirms its pose (`PredictionWire::confirm`):
    /// the cold schedule with coarse stages and restarts (per component, a session's first
    /// two frames, and again after a confirmation that failed). From a tray's second minimum
    /// left by the first frame, on contours detected around it, the cold fit reached the true
    /// one (0.095 mm against 0.129) where the tracking LM stayed; without its restarts 8 of
    /// 45 rough starts (`experiment acquisition`) ended wrong, with them none.
    pub cold: RegistrationParams,
    /// Most contour points a tracked fit uses (`[tracking] max_fit_points`); `None` for all.
    pub tracking_max_points: Option<usize>,
}

/// Previous frame's rays, for ray-search hints.
struct Previous {
    frame_index: u64,
    points: Vec<ContourPoint>,
    lambdas: Vec<[f64; 2]>,
}

/// The registration stage of one component.
pub struct RegistrationStage {
    component: Component,
    scope: Fluoroscope,
    mesh: TriMesh,
    map: DistanceMap,
    schedules: Schedules,
    limits: DivergenceLimits,
    min_points: usize,
    previous: Option<Previous>,
}

impl RegistrationStage {
    /// A stage for `component` (its mesh and distance map) with the [`Schedules`] of
    /// tracked, recovering and first frames.
    pub fn new(
        component: Component,
        scope: Fluoroscope,
        mesh: TriMesh,
        map: DistanceMap,
        schedules: Schedules,
        limits: DivergenceLimits,
        min_points: usize,
    ) -> Self {
        Self {
            component,
            scope,
            mesh,
            map,
            schedules,
            limits,
            min_points,
            previous: None,
        }
    }

    /// The component.
    pub fn component(&self) -> Component {
        self.component
    }

    /// Why `points` contour points are too few for the silhouette of `pose`, if they are.
    fn uncovered(&self, pose: &Pose, points: usize) -> Option<String> {
        let outline_px = Silhouette::render(&self.mesh, pose, &self.scope)
            .ok()?
            .contour_points(&self.scope, ContourPrecision::Pixel)
            .len();
        let coverage = points as f64 / outline_px.max(1) as f64;
        (coverage < MIN_SEARCH_COVERAGE).then(|| {
            format!(
                "the {points} contour points cover {:.0} % of the fitted silhouette's {outline_px}-pixel outline (need {:.0} %): the search found other edges",
                coverage * 100.0,
                MIN_SEARCH_COVERAGE * 100.0
            )
        })
    }

    /// Fits the conventional pose of the frame's points of this component from its
    /// prediction. Returns the pose message and its rays (empty without a pose).
    pub fn process(
        &mut self,
        contours: &ContourHeader,
        points: &[ContourPointWire],
    ) -> (PoseHeader, Vec<RayWire>) {
        let ci = component_index(self.component);
        let prediction = contours.predictions[ci];
        let mut header = PoseHeader {
            frame_index: contours.frame_index,
            capture_time_ns: contours.capture_time_ns,
            captured_mono_ns: contours.captured_mono_ns,
            component: ci as u32,
            status: Status::Ok as u32,
            start: prediction,
            dropped_total: contours.dropped_total,
            stamps: contours.stamps,
            ..Default::default()
        };
        let fail = |mut h: PoseHeader, status: Status, why: String| {
            h.status = status as u32;
            h.reason = Reason::new(&why);
            (h, Vec::new())
        };
        if contours.status() != Status::Ok {
            return fail(header, Status::Skipped, contours.reason.as_str().to_owned());
        }
        let mine: Vec<ContourPoint> = points
            .iter()
            .filter(|p| p.component as usize == ci)
            .map(ContourPointWire::to_point)
            .collect();
        header.points = mine.len() as u32;
        if mine.len() < self.min_points {
            let detail = contours.reason.to_option().map(|r| format!(": {r}"));
            return fail(
                header,
                Status::Failed,
                format!(
                    "{} contour points, need {}{}",
                    mine.len(),
                    self.min_points,
                    detail.unwrap_or_default()
                ),
            );
        }
        let Some(start) = prediction.start.to_pose() else {
            return fail(
                header,
                Status::Failed,
                "the start pose is not a rigid motion".into(),
            );
        };
        let contour_points = mine.len();
        let recovering = prediction.recovering != 0;
        // The first frame, and the one that confirms its pose (`PredictionWire::confirm`).
        let cold = !recovering && (prediction.from_configured_pose() || prediction.confirm != 0);
        let mine = match self.schedules.tracking_max_points {
            Some(cap) if !recovering && !cold && mine.len() > cap => {
                // Evenly along the contours, which come chain by chain.
                let step = mine.len().div_ceil(cap);
                mine.into_iter().step_by(step).collect()
            }
            _ => mine,
        };
        header.points = mine.len() as u32;
        let mut cost = RayCost::new(&self.map, &self.scope, &mine).with_silhouette_aid(&self.mesh);
        // The previous frame's minimisers, mapped to this frame's rays by image proximity.
        let hints = self
            .previous
            .as_ref()
            .filter(|p| p.frame_index + 2 >= contours.frame_index)
            .map(|p| {
                let prev = RayCost::new(&self.map, &self.scope, &p.points);
                cost.hints_from_nearest(&prev, &p.lambdas)
            });
        let (params, hints) = if recovering {
            (&self.schedules.recovery, Hints::Global)
        } else if cold {
            (&self.schedules.cold, Hints::Global)
        } else {
            (&self.schedules.tracking, Hints::Sparse(hints.as_deref()))
        };
        let result = register_warm(&mut cost, &start, hints, Method::Conventional, params);
        match result {
            Ok(r) => {
                // Depth is the poorly observed DOF a conventional fit may get wrong by
                // several mm (the refinement's job); a jump in-plane or in rotation is a slip.
                let mut in_plane = r.pose;
                in_plane.translation.vector.z = start.translation.vector.z;
                if let Some(why) =
                    self.limits
                        .check(&start, &in_plane, prediction.from_configured_pose())
                {
                    self.previous = None;
                    return fail(header, Status::Failed, why);
                }
                if prediction.needs_search(contours.frame_index)
                    && let Some(why) = self.uncovered(&r.pose, contour_points)
                {
                    self.previous = None;
                    return fail(header, Status::Failed, why);
                }
                header.pose = PoseWire::from(&r.pose);
                header.conventional = header.pose;
                header.rmsd_mm = r.rmsd_mm;
                header.conventional_rmsd_mm = r.rmsd_mm;
                header.iterations = r.iterations as u32;
                let rays = mine
                    .iter()
                    .zip(&r.evaluation.lambdas)
                    .map(|(p, l)| RayWire {
                        pixel: [p.pixel.x, p.pixel.y],
                        image_mm: [p.image_mm.x, p.image_mm.y],
                        lambda: *l,
                    })
                    .collect();
                self.previous = Some(Previous {
                    frame_index: contours.frame_index,
                    points: mine,
                    lambdas: r.evaluation.lambdas,
                });
                (header, rays)
            }
            Err(e) => {
                self.previous = None;
                fail(header, Status::Failed, e.to_string())
            }
        }
    }
}
