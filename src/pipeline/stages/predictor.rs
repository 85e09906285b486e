//! Warm start: where each component should be in the next frame.
//!
//! Frame k starts from a constant-velocity step from the refined poses of frames k−1 and
//! k−2 when both were tracked, from k−1 alone when only it was, and from the last good pose
//! (no velocity, wider search band) once the track was lost: a failed frame's pose is never
//! carried forward. A lost component whose partner has been tracked since is moved with the
//! partner: its own last orientation, placed so that the knee's joint centre sits where the
//! partner now puts it (the knee flexes, it does not come apart; during a chair rise the knee
//! travels ~75 mm while the shank turns by ~10°). The first frame starts from the configured
//! initial pose.
//!
//! A constant-velocity step misses where the patient starts, stops or turns (by up to
//! ~35 px at 7.5 fps) and lags a steady acceleration (~8 px mid-rise), so the predictor also
//! offers alternatives, [`Predictor::alternatives`]: the last pose (a stop), half the step (a
//! slowing), and a constant-acceleration step from the last three poses (mid-rise: within
//! ~3 px). The contour stage keeps whichever lies best on the frame's edges.
//!
//! A component's first good pose (fitted from the configured start, or recovered after its
//! confirmation failed) is confirmed on the next frame ([`PredictionWire::confirm`]): that
//! frame starts from it and is registered with the cold schedule (restarts). The first frame's
//! contours were detected around the configured pose, a person's rough alignment, and where it
//! is several degrees off the edge corrections computed at it favour a wrong fit; on the
//! synthetic rise a tray's second minimum (3–3.5 mm farther, 1.3–2.7° out of plane) fitted them
//! best from 12 of 45 rough starts (`experiment acquisition`), and the track stayed in it.
//! Around the first fit the next frame's contours tell the two apart (0.095 mm against
//! 0.129 mm). The confirmed pose then starts the motion model afresh: a velocity across the
//! confirmation would carry its correction on.

use nalgebra::{Point3, Translation3, UnitQuaternion};

use crate::model::Component;
use crate::pipeline::messages::{PoseHeader, PoseWire, PredictionWire, Status, component_index};
use crate::pose::Pose;

/// Longest gap (frames) a velocity is extrapolated across.
const MAX_EXTRAPOLATION_FRAMES: u64 = 2;

#[derive(Debug, Clone, Copy)]
struct Good {
    frame_index: u64,
    pose: Pose,
}

#[derive(Debug, Clone)]
struct Track {
    initial: Pose,
    /// Last three good refined poses, newest last.
    good: Vec<Good>,
    /// Newest frame a result (good or not) was seen for, and whether it was good.
    last_result: Option<(u64, bool)>,
    /// Frame of a first good pose (fitted from the configured start, or recovered after its
    /// confirmation failed), until a confirming frame's result replaces it.
    unconfirmed: Option<u64>,
}

impl Track {
    /// Whether the newest result was not a good pose (the track is lost).
    fn lost(&self) -> bool {
        self.last_result.is_some_and(|(_, good)| !good)
    }
}

/// The warm-start predictor of both components.
#[derive(Debug, Clone)]
pub struct Predictor {
    tracks: [Track; 2],
    constant_velocity: bool,
    /// The knee's joint centre in femoral coordinates (the femoral component's centroid:
    /// the condyles, which the flexion axis passes through).
    joint_in_femoral: Point3<f64>,
    /// The joint centre in tibial coordinates on the newest frame both components were
    /// tracked on.
    joint_in_tibial: Option<Point3<f64>>,
}

/// [`PredictionWire::recovering`]: the lost track starts from its own last good pose.
pub const RECOVER_FROM_LAST: u32 = 1;
/// [`PredictionWire::recovering`]: the lost track starts from its own last orientation at the
/// joint centre its partner's newer pose gives.
pub const RECOVER_FROM_PARTNER: u32 = 2;

impl Predictor {
    /// Starts from `initial` poses (femoral, tibial).
    pub fn new(initial: [Pose; 2], constant_velocity: bool) -> Self {
        let track = |p| Track {
            initial: p,
            good: Vec::new(),
            last_result: None,
            unconfirmed: None,
        };
        Self {
            tracks: [track(initial[0]), track(initial[1])],
            constant_velocity,
            joint_in_femoral: Point3::origin(),
            joint_in_tibial: None,
        }
    }

    /// Takes the knee's joint centre at `joint_in_femoral` (femoral coordinates; the
    /// component's centroid) instead of the femoral origin.
    pub fn with_joint_centre(mut self, joint_in_femoral: Point3<f64>) -> Self {
        self.joint_in_femoral = joint_in_femoral;
        self
    }

    /// Takes a refined-pose message into account (out of order and repeated messages are
    /// ignored).
    pub fn observe(&mut self, msg: &PoseHeader) {
        let status = msg.status();
        if status == Status::End {
            return;
        }
        let ci = component_index(msg.component());
        let t = &mut self.tracks[ci];
        if t.last_result.is_some_and(|(k, _)| k >= msg.frame_index) {
            return;
        }
        let pose = (status == Status::Ok).then(|| msg.pose.to_pose()).flatten();
        t.last_result = Some((msg.frame_index, pose.is_some()));
        if let Some(pose) = pose {
            // What the fit started from says what the pose is (a restarted contour stage
            // replays tracked results through here too).
            let start = &msg.start;
            if start.confirm != 0 {
                // The confirmation may have left the first pose's minimum: no velocity
                // across it.
                t.good.clear();
                t.unconfirmed = None;
            } else if start.from_configured_pose()
                || (start.recovering != 0 && t.unconfirmed.is_some())
            {
                // A first pose: from the configured start, or found again after its
                // confirmation failed.
                t.good.clear();
                t.unconfirmed = Some(msg.frame_index);
            }
            t.good.push(Good {
                frame_index: msg.frame_index,
                pose,
            });
            if t.good.len() > 3 {
                t.good.remove(0);
            }
            let partner = self.tracks[1 - ci].good.last().copied();
            if let Some(other) = partner.filter(|o| o.frame_index == msg.frame_index) {
                let [femoral, tibial] = if ci == 0 {
                    [pose, other.pose]
                } else {
                    [other.pose, pose]
                };
                self.joint_in_tibial = Some(tibial.inverse() * (femoral * self.joint_in_femoral));
            }
        }
    }

    /// A lost component's start from its partner, if the partner has a good pose newer than
    /// `last`, this component's last good one: `last`'s orientation, moved so that the joint
    /// centre lands where the partner's pose puts it.
    fn carried_by_partner(&self, ci: usize, last: &Pose, last_frame: u64) -> Option<Pose> {
        let joint_in_tibial = self.joint_in_tibial?;
        let partner = self.tracks[1 - ci].good.last()?;
        if partner.frame_index <= last_frame {
            return None;
        }
        let (joint_in_camera, joint_in_own) = if ci == 0 {
            (partner.pose * joint_in_tibial, self.joint_in_femoral)
        } else {
            (partner.pose * self.joint_in_femoral, joint_in_tibial)
        };
        let t = joint_in_camera.coords - last.rotation * joint_in_own.coords;
        Some(Pose::from_parts(Translation3::from(t), last.rotation))
    }

    /// Treats every component without a result as lost: a stage restarted mid-session that
    /// did not get the last poses must search for the components (re-centring on the whole
    /// frame, the bounded recovery fit) rather than start from the configured first-frame
    /// pose as if the session were beginning.
    pub fn assume_lost(&mut self) {
        for t in &mut self.tracks {
            if t.last_result.is_none() {
                t.last_result = Some((0, false));
            }
        }
    }

    /// Whether both components have reported a result for `frame_index` (or later).
    pub fn has_results_for(&self, frame_index: u64) -> bool {
        self.tracks
            .iter()
            .all(|t| t.last_result.is_some_and(|(k, _)| k >= frame_index))
    }

    /// The start pose of `component` for frame `frame_index`.
    pub fn predict(&self, component: Component, frame_index: u64) -> PredictionWire {
        let ci = component_index(component);
        let t = &self.tracks[ci];
        let lost = t.lost();
        let Some(last) = t.good.last().copied() else {
            return PredictionWire {
                start: PoseWire::from(&t.initial),
                from_frame: u64::MAX,
                constant_velocity: 0,
                recovering: if lost { RECOVER_FROM_LAST } else { 0 },
                points: 0,
                recentred: 0,
                chosen: 0,
                confirm: 0,
            };
        };
        if lost && let Some(start) = self.carried_by_partner(ci, &last.pose, last.frame_index) {
            return PredictionWire {
                start: PoseWire::from(&start),
                from_frame: last.frame_index,
                constant_velocity: 0,
                recovering: RECOVER_FROM_PARTNER,
                points: 0,
                recentred: 0,
                chosen: 0,
                confirm: 0,
            };
        }
        let (start, cv) = match self.velocity_step(t, frame_index) {
            Some((prev, s)) => (extrapolate(&prev.pose, &last.pose, s), true),
            None => (last.pose, false),
        };
        PredictionWire {
            start: PoseWire::from(&start),
            from_frame: last.frame_index,
            constant_velocity: cv as u32,
            recovering: if lost { RECOVER_FROM_LAST } else { 0 },
            points: 0,
            recentred: 0,
            chosen: 0,
            confirm: u32::from(!lost && t.unconfirmed == Some(last.frame_index)),
        }
    }

    /// The pose before the last good one and the step fraction `s` of a constant-velocity
    /// prediction for `frame_index`, if one applies: tracking (not lost), two good poses at
    /// most [`MAX_EXTRAPOLATION_FRAMES`] apart and `frame_index` at most that far on.
    fn velocity_step(&self, t: &Track, frame_index: u64) -> Option<(Good, f64)> {
        let n = t.good.len();
        if !self.constant_velocity || t.lost() || n < 2 {
            return None;
        }
        let (prev, last) = (t.good[n - 2], t.good[n - 1]);
        let ahead = frame_index.checked_sub(last.frame_index)?;
        let span = last.frame_index - prev.frame_index;
        let within = |d: u64| d > 0 && d <= MAX_EXTRAPOLATION_FRAMES;
        (within(ahead) && within(span)).then(|| (prev, ahead as f64 / span as f64))
    }

    /// Other starts for `component` on `frame_index` when [`Self::predict`] gives a
    /// constant-velocity step: the last good pose (the motion stops), half the step (it
    /// slows), and, from three good poses on consecutive frames, a constant-acceleration step
    /// (it speeds up or slows steadily). Empty otherwise: a lost or new track is searched for
    /// by the contour stage instead.
    pub fn alternatives(&self, component: Component, frame_index: u64) -> Vec<Pose> {
        let t = &self.tracks[component_index(component)];
        let Some((prev, s)) = self.velocity_step(t, frame_index) else {
            return Vec::new();
        };
        let n = t.good.len();
        let last = t.good[n - 1];
        let mut out = vec![last.pose, extrapolate(&prev.pose, &last.pose, 0.5 * s)];
        let consecutive = |a: &Good, b: &Good| b.frame_index == a.frame_index + 1;
        if n == 3
            && consecutive(&t.good[0], &prev)
            && consecutive(&prev, &last)
            && frame_index == last.frame_index + 1
        {
            out.push(accelerate(&t.good[0].pose, &prev.pose, &last.pose));
        }
        out
    }
}

/// The next pose after `a`, `b`, `c` (consecutive frames) at constant acceleration: the
/// in-plane translation steps by `2(c − b) − (b − a)` and the rotation by `2ω₁ − ω₀`, with
/// `ω₀`, `ω₁` the rotation vectors of the last two steps. The depth stays at `c`'s, as in
/// [`extrapolate`]: frame-to-frame depth is the noisiest DOF (Sec. III), and differencing it
/// twice would carry that noise into the start.
pub fn accelerate(a: &Pose, b: &Pose, c: &Pose) -> Pose {
    let w0 = (b.rotation * a.rotation.inverse()).scaled_axis();
    let w1 = (c.rotation * b.rotation.inverse()).scaled_axis();
    let rotation = UnitQuaternion::from_scaled_axis(2.0 * w1 - w0) * c.rotation;
    let [ta, tb, tc] = [a, b, c].map(|p| p.translation.vector);
    let mut t = tc + 2.0 * (tc - tb) - (tb - ta);
    t.z = tc.z;
    Pose::from_parts(Translation3::from(t), rotation)
}

/// `b` moved on by `s` times the motion from `a` to `b` (rotation about the camera axes
/// through the model origin, translation of the model origin), except in depth: single-plane
/// depth is the poorly observed DOF (Sec. II-D2), its frame-to-frame error is larger than its
/// motion, and extrapolating it would double that error, so the depth stays `b`'s.
pub fn extrapolate(a: &Pose, b: &Pose, s: f64) -> Pose {
    let step = b.rotation * a.rotation.inverse();
    let rotation = UnitQuaternion::from_scaled_axis(step.scaled_axis() * s) * b.rotation;
    let mut t = b.translation.vector + (b.translation.vector - a.translation.vector) * s;
    t.z = b.translation.vector.z;
    Pose::from_parts(Translation3::from(t), rotation)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::stages::pose_message;
    use nalgebra::Vector3;

    fn pose_at(k: f64) -> Pose {
        Pose::from_parts(
            Translation3::new(1.0 * k, -2.0 * k, -900.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.02 * k, 0.0, -0.01 * k)),
        )
    }

    /// A result whose fit started from `start`.
    fn started(mut msg: PoseHeader, start: PredictionWire) -> PoseHeader {
        msg.start = start;
        msg
    }

    /// A configured first-frame start.
    fn configured() -> PredictionWire {
        PredictionWire {
            from_frame: u64::MAX,
            ..Default::default()
        }
    }

    /// A start confirming the pose of `frame`.
    fn confirming(frame: u64) -> PredictionWire {
        PredictionWire {
            from_frame: frame,
            confirm: 1,
            ..Default::default()
        }
    }

    /// Frame 0's pose from the configured start, then frame 1 confirming it.
    fn confirmed(p: &mut Predictor, component: Component, at: impl Fn(u64) -> Pose) {
        p.observe(&started(
            pose_message(component, 0, Some(at(0))),
            configured(),
        ));
        p.observe(&started(
            pose_message(component, 1, Some(at(1))),
            confirming(0),
        ));
    }

    #[test]
    fn constant_velocity_continues_a_uniform_in_plane_motion_exactly() {
        let mut p = Predictor::new([pose_at(0.0), pose_at(0.0)], true);
        for k in 0..3 {
            p.observe(&pose_message(
                Component::Femoral,
                k,
                Some(pose_at(k as f64)),
            ));
            p.observe(&pose_message(Component::Tibial, k, Some(pose_at(k as f64))));
        }
        assert!(p.has_results_for(2) && !p.has_results_for(3));
        let pred = p.predict(Component::Femoral, 3);
        assert_eq!((pred.constant_velocity, pred.confirm), (1, 0));
        let got = pred.start.to_pose().unwrap();
        let want = pose_at(3.0);
        assert!((got.translation.vector - want.translation.vector).norm() < 1e-9);
        assert!(got.rotation.angle_to(&want.rotation) < 1e-9);
    }

    /// Along `pose_at(k²)` (uniform acceleration in the image plane and in turn) the
    /// constant-acceleration alternative lands on the next pose; with only two poses, or
    /// across a gap, it is not offered.
    #[test]
    fn the_alternatives_include_a_constant_acceleration_step() {
        let mut p = Predictor::new([pose_at(0.0), pose_at(0.0)], true);
        let at = |k: u64| {
            let mut pose = pose_at((k * k) as f64);
            pose.translation.vector.z = -900.0;
            pose
        };
        confirmed(&mut p, Component::Femoral, at);
        p.observe(&pose_message(Component::Femoral, 2, Some(at(2))));
        let two = p.alternatives(Component::Femoral, 3);
        assert_eq!(two.len(), 2, "last pose and half step only");
        assert_eq!(two[0], at(2));
        p.observe(&pose_message(Component::Femoral, 3, Some(at(3))));
        let three = p.alternatives(Component::Femoral, 4);
        assert_eq!(three.len(), 3);
        let (got, want) = (three[2], at(4));
        assert!((got.translation.vector - want.translation.vector).norm() < 1e-9);
        assert!(got.rotation.angle_to(&want.rotation) < 1e-9);
        // The constant-velocity start itself misses by the acceleration.
        let cv = p.predict(Component::Femoral, 4).start.to_pose().unwrap();
        assert!((cv.translation.vector - want.translation.vector).norm() > 1.0);
        assert_eq!(
            p.alternatives(Component::Femoral, 5).len(),
            2,
            "across a gap"
        );
        assert!(
            p.alternatives(Component::Tibial, 4).is_empty(),
            "no track yet"
        );
        p.observe(&pose_message(Component::Femoral, 4, None));
        assert!(p.alternatives(Component::Femoral, 5).is_empty(), "lost");
    }

    /// The frame after a component's first good pose starts from it, marked for
    /// confirmation, and no velocity is carried across the confirmation: it may have moved the
    /// fit out of the first pose's minimum. A pose recovered after a failed confirmation is
    /// confirmed again; tracked results (as a restarted contour stage replays them) are not.
    #[test]
    fn the_first_good_pose_is_confirmed_on_the_next_frame_before_any_velocity() {
        let femoral = |k, pose: Option<Pose>, start| {
            started(pose_message(Component::Femoral, k, pose), start)
        };
        let mut p = Predictor::new([pose_at(0.0), pose_at(0.0)], true);
        assert_eq!(p.predict(Component::Femoral, 0).confirm, 0, "configured");
        p.observe(&femoral(0, Some(pose_at(0.0)), configured()));
        let first = p.predict(Component::Femoral, 1);
        assert_eq!(
            (first.confirm, first.constant_velocity, first.from_frame),
            (1, 0, 0)
        );
        assert_eq!(first.start, PoseWire::from(&pose_at(0.0)));
        // The confirmation jumped (a second minimum left): frame 2 starts from it alone.
        p.observe(&femoral(1, Some(pose_at(4.0)), first));
        let next = p.predict(Component::Femoral, 2);
        assert_eq!((next.confirm, next.constant_velocity), (0, 0));
        assert_eq!(next.start, PoseWire::from(&pose_at(4.0)));
        assert!(p.alternatives(Component::Femoral, 2).is_empty());
        p.observe(&femoral(2, Some(pose_at(5.0)), next));
        let tracked = p.predict(Component::Femoral, 3);
        assert_eq!((tracked.confirm, tracked.constant_velocity), (0, 1));
        // The tibia: its first pose's confirmation fails; the pose recovered after it is
        // confirmed in turn.
        let tibial =
            |k, pose: Option<Pose>, start| started(pose_message(Component::Tibial, k, pose), start);
        p.observe(&tibial(0, Some(pose_at(0.0)), configured()));
        let confirm = p.predict(Component::Tibial, 1);
        assert_eq!(confirm.confirm, 1);
        p.observe(&tibial(1, None, confirm));
        let lost = p.predict(Component::Tibial, 2);
        assert_eq!((lost.confirm, lost.recovering), (0, RECOVER_FROM_LAST));
        p.observe(&tibial(2, Some(pose_at(2.0)), lost));
        assert_eq!(p.predict(Component::Tibial, 3).confirm, 1);
        // Tracked results replayed into a fresh predictor keep their velocity, unconfirmed.
        let mut q = Predictor::new([pose_at(0.0), pose_at(0.0)], true);
        for k in 7..9u64 {
            q.observe(&pose_message(
                Component::Femoral,
                k,
                Some(pose_at(k as f64)),
            ));
        }
        let resumed = q.predict(Component::Femoral, 9);
        assert_eq!((resumed.confirm, resumed.constant_velocity), (0, 1));
    }

    #[test]
    fn a_lost_track_restarts_from_the_last_good_pose_without_velocity() {
        let mut p = Predictor::new([pose_at(0.0), pose_at(0.0)], true);
        p.observe(&pose_message(Component::Tibial, 0, Some(pose_at(0.0))));
        p.observe(&pose_message(Component::Tibial, 1, Some(pose_at(1.0))));
        p.observe(&pose_message(Component::Tibial, 2, None));
        let pred = p.predict(Component::Tibial, 3);
        assert_eq!(
            (pred.recovering, pred.constant_velocity, pred.from_frame),
            (1, 0, 1)
        );
        assert_eq!(pred.start, PoseWire::from(&pose_at(1.0)));
        // The femoral track has seen nothing: the initial pose.
        let f = p.predict(Component::Femoral, 3);
        assert_eq!(f.from_frame, u64::MAX);
        // Old or repeated results change nothing.
        p.observe(&pose_message(Component::Tibial, 1, Some(pose_at(5.0))));
        assert_eq!(p.predict(Component::Tibial, 3), pred);
    }

    #[test]
    fn a_lost_component_moves_with_its_tracked_partner_keeping_its_own_orientation() {
        let joint = Point3::new(0.0, 0.0, 0.0);
        let mut p = Predictor::new([pose_at(0.0), pose_at(0.0)], true).with_joint_centre(joint);
        let femoral = Pose::from_parts(
            Translation3::new(0.0, 40.0, -900.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.3)),
        );
        let tibial = pose_at(0.0);
        p.observe(&pose_message(Component::Femoral, 0, Some(femoral)));
        p.observe(&pose_message(Component::Tibial, 0, Some(tibial)));
        // The femur is lost on frame 1; the tibia moves on 30 mm and turns.
        p.observe(&pose_message(Component::Femoral, 1, None));
        let moved = Pose::from_parts(
            Translation3::new(30.0, -5.0, -900.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, -0.2)),
        );
        p.observe(&pose_message(Component::Tibial, 1, Some(moved)));
        let f = p.predict(Component::Femoral, 2);
        assert_eq!(f.recovering, RECOVER_FROM_PARTNER);
        let start = f.start.to_pose().unwrap();
        // The joint centre sits where the tibia now carries it; the femur keeps its own turn.
        let want = moved * (tibial.inverse() * (femoral * joint));
        assert!((start * joint - want).norm() < 1e-9);
        assert!(start.rotation.angle_to(&femoral.rotation) < 1e-12);
        // Without a newer partner pose the lost track starts from its own last pose.
        let mut q = Predictor::new([pose_at(0.0), pose_at(0.0)], true);
        q.observe(&pose_message(Component::Femoral, 0, Some(femoral)));
        q.observe(&pose_message(Component::Femoral, 1, None));
        assert_eq!(
            q.predict(Component::Femoral, 2).recovering,
            RECOVER_FROM_LAST
        );
    }

    #[test]
    fn a_restart_without_the_last_poses_searches_instead_of_starting_over() {
        let mut p = Predictor::new([pose_at(0.0), pose_at(0.0)], true);
        p.observe(&pose_message(Component::Tibial, 4, Some(pose_at(4.0))));
        p.assume_lost();
        let f = p.predict(Component::Femoral, 9);
        assert_eq!((f.recovering, f.from_frame), (1, u64::MAX));
        // A component that has its last pose keeps tracking from it.
        let t = p.predict(Component::Tibial, 5);
        assert_eq!((t.recovering, t.from_frame), (0, 4));
    }
}
