//! Depth refinement stage (one per component): conventional pose + its rays → refined pose
//! (Eq. (4) along F→G, Durand–Kerner minimum, LM again; Sec. II-D2).
//!
//! The tibial stage also reads the femoral stage's refined poses: where its tray's fit and
//! the near mirror pose fit the contours equally well, the knee's lateral shift on the frames
//! before chooses between them ([`LateralShiftPrior`]).

use std::cell::{OnceCell, RefCell};
use std::collections::VecDeque;

use nalgebra::{Point2, Vector2};

use crate::contours::ContourPoint;
use crate::depth::{MirrorChoice, MirrorPrior};
use crate::imaging::Fluoroscope;
use crate::kinematics::KneeJoint;
use crate::model::Component;
use crate::pipeline::messages::{PoseHeader, PoseWire, RayWire, Reason, Status};
use crate::pipeline::stages::registration::DivergenceLimits;
use crate::pose::Pose;
use crate::registration::cost::RayCost;
use crate::registration::distance_map::DistanceMap;
use crate::registration::{RegistrationParams, refine_registration};

/// Default [`LateralShiftPrior`] gain (mm): the tray's mirror poses lie 3–6 mm apart across
/// the knee, and on the synthetic chair rise a tracked tibia's lateral shift strays from the
/// median of the frames before by up to 1.7 mm (99th percentile; measured over ten noise
/// realisations), so a mirror that gains less than this is not clearly the more plausible.
pub const MIRROR_PRIOR_GAIN_MM: f64 = 1.5;

/// Frames back the prior looks for frames with both components' poses.
const PRIOR_HISTORY_FRAMES: u64 = 16;
/// Frames (with both poses) whose median lateral shift is the reference.
const PRIOR_REFERENCE_FRAMES: usize = 8;
/// Fewest such frames for a reference.
const PRIOR_MIN_FRAMES: usize = 3;

/// The knee's recent lateral shift, the prior of the tibial mirror choice
/// ([`crate::depth::MirrorPrior`]).
///
/// In a lateral view the tray's two mirror poses lie 3–6 mm apart in depth, which is across
/// the knee: they differ by that much in the Grood–Suntay lateral shift against the same
/// frame's femoral component, whose depth is well observed (its outline is not symmetric).
/// A knee replacement's insert holds the lateral shift to within a millimetre or two, and it
/// changes slowly, so the pose whose shift lies nearer the median of the frames before is the
/// plausible one. Only poses the image cannot separate are chosen this way.
#[derive(Debug, Clone)]
pub struct LateralShiftPrior {
    knee: KneeJoint,
    min_gain_mm: f64,
    /// Good refined poses of the femoral component and of this stage's tibia, newest last.
    femoral: VecDeque<(u64, Pose)>,
    tibial: VecDeque<(u64, Pose)>,
}

impl LateralShiftPrior {
    /// A prior for `knee` that replaces a fit by its mirror when the mirror's lateral
    /// shift lies at least `min_gain_mm` nearer the reference.
    pub fn new(knee: KneeJoint, min_gain_mm: f64) -> Self {
        Self {
            knee,
            min_gain_mm,
            femoral: VecDeque::new(),
            tibial: VecDeque::new(),
        }
    }

    fn keep(history: &mut VecDeque<(u64, Pose)>, frame_index: u64, pose: Pose) {
        if history.back().is_some_and(|(k, _)| *k >= frame_index) {
            return;
        }
        history.push_back((frame_index, pose));
        while history
            .front()
            .is_some_and(|(k, _)| k + PRIOR_HISTORY_FRAMES < frame_index)
        {
            history.pop_front();
        }
    }

    /// Takes a femoral refined-pose message into account (only good poses count).
    pub fn observe_femoral(&mut self, msg: &PoseHeader) {
        if msg.status() == Status::Ok
            && let Some(pose) = msg.pose.to_pose()
        {
            Self::keep(&mut self.femoral, msg.frame_index, pose);
        }
    }

    /// Takes this stage's own good tibial pose of a frame into account.
    pub fn observe_tibial(&mut self, frame_index: u64, pose: Pose) {
        Self::keep(&mut self.tibial, frame_index, pose);
    }

    /// The femoral pose of `frame_index`, if it has arrived.
    pub fn femoral_of(&self, frame_index: u64) -> Option<Pose> {
        self.femoral
            .iter()
            .rev()
            .find(|(k, _)| *k == frame_index)
            .map(|(_, p)| *p)
    }

    /// Whether a femoral result of `frame_index` or later has arrived.
    fn has_femoral_for(&self, frame_index: u64) -> bool {
        self.femoral.back().is_some_and(|(k, _)| *k >= frame_index)
    }

    /// The lateral shift (mm) of `tibial` against `femoral`.
    pub fn lateral_shift_mm(&self, femoral: &Pose, tibial: &Pose) -> f64 {
        self.knee.kinematics(femoral, tibial).lateral_shift_mm
    }

    /// The reference for `frame_index`: the median lateral shift of the newest
    /// `PRIOR_REFERENCE_FRAMES` earlier frames (within `PRIOR_HISTORY_FRAMES`) with both
    /// poses; `None` with fewer than `PRIOR_MIN_FRAMES` of them.
    pub fn reference_mm(&self, frame_index: u64) -> Option<f64> {
        let mut shifts: Vec<f64> = self
            .tibial
            .iter()
            .rev()
            .filter(|(k, _)| *k < frame_index && k + PRIOR_HISTORY_FRAMES >= frame_index)
            .filter_map(|(k, t)| self.femoral_of(*k).map(|f| self.lateral_shift_mm(&f, t)))
            .take(PRIOR_REFERENCE_FRAMES)
            .collect();
        if shifts.len() < PRIOR_MIN_FRAMES {
            return None;
        }
        shifts.sort_by(f64::total_cmp);
        let n = shifts.len();
        Some(if n % 2 == 1 {
            shifts[n / 2]
        } else {
            0.5 * (shifts[n / 2 - 1] + shifts[n / 2])
        })
    }
}

/// The depth stage of one component.
pub struct DepthStage {
    component: Component,
    scope: Fluoroscope,
    map: DistanceMap,
    params: RegistrationParams,
    limits: DivergenceLimits,
    prior: Option<LateralShiftPrior>,
    /// Threads each cost evaluation splits its rays over ([`Self::with_ray_threads`]).
    ray_threads: usize,
}

impl DepthStage {
    /// A stage for `component` with its distance map.
    pub fn new(
        component: Component,
        scope: Fluoroscope,
        map: DistanceMap,
        params: RegistrationParams,
        limits: DivergenceLimits,
    ) -> Self {
        Self {
            component,
            scope,
            map,
            params,
            limits,
            prior: None,
            ray_threads: 1,
        }
    }

    /// Splits each cost evaluation's ray searches over `threads` threads
    /// ([`RayCost::with_threads`]; the same results, bit for bit).
    pub fn with_ray_threads(mut self, threads: usize) -> Self {
        self.ray_threads = threads.max(1);
        self
    }

    /// Chooses between near mirror fits by the knee's lateral shift (the tibial stage; it
    /// then needs the femoral refined poses, [`Self::observe_partner`]).
    pub fn with_prior(mut self, prior: LateralShiftPrior) -> Self {
        self.prior = Some(prior);
        self
    }

    /// The component.
    pub fn component(&self) -> Component {
        self.component
    }

    /// The component whose refined poses this stage reads, if any.
    pub fn partner(&self) -> Option<Component> {
        self.prior.as_ref().map(|_| Component::Femoral)
    }

    /// Takes a refined pose of the partner component into account.
    pub fn observe_partner(&mut self, msg: &PoseHeader) {
        if let Some(p) = self.prior.as_mut() {
            p.observe_femoral(msg);
        }
    }

    /// Refines a conventional pose; a message without a pose passes through with its reason.
    ///
    /// `wait_partner(k)` is called at most once, when the prior needs the partner's pose of
    /// frame `k` (to judge the plain refinement) and it has not been observed yet: it returns
    /// the partner messages that arrived meanwhile (a transport waits for frame `k`'s, bounded).
    pub fn process(
        &mut self,
        conventional: &PoseHeader,
        rays: &[RayWire],
        wait_partner: &mut dyn FnMut(u64) -> Vec<PoseHeader>,
    ) -> PoseHeader {
        let out = self.refine(conventional, rays, wait_partner);
        if let Some(prior) = self.prior.as_mut()
            && out.status() == Status::Ok
            && let Some(pose) = out.pose.to_pose()
        {
            prior.observe_tibial(out.frame_index, pose);
        }
        out
    }

    fn refine(
        &mut self,
        conventional: &PoseHeader,
        rays: &[RayWire],
        wait_partner: &mut dyn FnMut(u64) -> Vec<PoseHeader>,
    ) -> PoseHeader {
        let mut h = *conventional;
        if conventional.status() != Status::Ok {
            return h;
        }
        let (Some(pose), Some(start)) = (
            conventional.pose.to_pose(),
            conventional.start.start.to_pose(),
        ) else {
            h.status = Status::Failed as u32;
            h.reason = Reason::new("the conventional pose is not a rigid motion");
            return h;
        };
        let points: Vec<ContourPoint> = rays
            .iter()
            .map(|r| ContourPoint {
                pixel: Point2::new(r.pixel[0], r.pixel[1]),
                image_mm: Point2::new(r.image_mm[0], r.image_mm[1]),
                normal_px: Vector2::zeros(),
                strength: 1.0,
            })
            .collect();
        let lambdas: Vec<[f64; 2]> = rays.iter().map(|r| r.lambda).collect();
        let mut cost = RayCost::new(&self.map, &self.scope, &points).with_threads(self.ray_threads);
        let k = conventional.frame_index;
        let state = self.prior.as_mut().map(RefCell::new);
        let reference = state.as_ref().and_then(|s| s.borrow().reference_mm(k));
        let wait = RefCell::new(wait_partner);
        // The partner's pose of this frame, fetched the first time a mirror choice needs it.
        let femoral: OnceCell<Option<Pose>> = OnceCell::new();
        let deviation = |tibial: &Pose| -> Option<f64> {
            let (state, reference) = (state.as_ref()?, reference?);
            let f = femoral.get_or_init(|| {
                if !state.borrow().has_femoral_for(k) {
                    for m in (wait.borrow_mut())(k) {
                        state.borrow_mut().observe_femoral(&m);
                    }
                }
                state.borrow().femoral_of(k)
            });
            let shift = state.borrow().lateral_shift_mm(f.as_ref()?, tibial);
            Some(shift - reference)
        };
        let prior = state.as_ref().map(|s| MirrorPrior {
            deviation_mm: &deviation,
            min_gain_mm: s.borrow().min_gain_mm,
        });
        match refine_registration(
            &mut cost,
            &pose,
            &lambdas,
            conventional.iterations as usize,
            0,
            &self.params,
            prior.as_ref(),
        ) {
            Ok(r) => {
                // A component searched for after a lost track or a gap may have moved in
                // depth by more than a frame's motion since its start's depth was measured,
                // and a configured start's depth is a person's guess: then only the in-plane
                // motion and the turn are held to the limits.
                let mut judged = r.pose;
                let configured = conventional.start.from_configured_pose();
                if configured || conventional.start.needs_search(conventional.frame_index) {
                    judged.translation.vector.z = start.translation.vector.z;
                }
                if let Some(why) = self.limits.check(&start, &judged, configured) {
                    h.status = Status::Failed as u32;
                    h.reason = Reason::new(&format!("depth refinement {why}"));
                    return h;
                }
                if let Some((d, why)) = r.depth.as_ref().and_then(|d| Some((d, d.mirrored?))) {
                    tracing::debug!(
                        frame = conventional.frame_index,
                        component = self.component.name(),
                        offset_mm = d.offset_mm,
                        by = match why {
                            MirrorChoice::Image => "the image",
                            MirrorChoice::Prior => "the knee's lateral shift",
                        },
                        "depth refinement started from the near mirror pose"
                    );
                }
                h.pose = PoseWire::from(&r.pose);
                h.rmsd_mm = r.rmsd_mm;
                h.iterations = r.iterations as u32;
            }
            Err(e) => {
                h.status = Status::Failed as u32;
                h.reason = Reason::new(&format!("depth refinement: {e}"));
            }
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::stages::pose_message;
    use nalgebra::{Translation3, UnitQuaternion};

    fn at(x_mm: f64) -> Pose {
        Pose::from_parts(
            Translation3::new(x_mm, 0.0, -900.0),
            UnitQuaternion::identity(),
        )
    }

    /// With both components unrotated the lateral shift of a right knee is the tibial
    /// origin's x minus the femoral one's.
    #[test]
    fn the_reference_is_the_median_shift_of_the_recent_frames_with_both_poses() {
        let mut prior = LateralShiftPrior::new(
            KneeJoint::in_model_frames(crate::kinematics::Side::Right),
            1.5,
        );
        assert!((prior.lateral_shift_mm(&at(10.0), &at(12.5)) - 2.5).abs() < 1e-12);
        // Frames 0–9: shifts 0.1·k, except a failed femur on frame 5 and a wild frame 7.
        for k in 0..10u64 {
            let femoral = (k != 5).then(|| at(k as f64));
            prior.observe_femoral(&pose_message(Component::Femoral, k, femoral));
            let shift = if k == 7 { 6.0 } else { 0.1 * k as f64 };
            prior.observe_tibial(k, at(k as f64 + shift));
        }
        assert!(prior.femoral_of(5).is_none() && prior.femoral_of(4).is_some());
        // Frame 10: the newest eight frames with both poses are 1–4 and 6–9 (shifts 0.1–0.9
        // and the wild 6.0): the median is (0.4 + 0.6) / 2, the wild frame does not move it.
        let reference = prior.reference_mm(10).expect("a reference");
        assert!((reference - 0.5).abs() < 1e-9, "{reference}");
        // Only frames before the one refined count.
        assert!((prior.reference_mm(3).expect("three frames") - 0.1).abs() < 1e-9);
        assert!(prior.reference_mm(2).is_none(), "fewer than three frames");
        // Long after the last frames there is no reference.
        assert!(prior.reference_mm(40).is_none());
    }
}
