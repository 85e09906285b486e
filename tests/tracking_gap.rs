//! The stages of the streaming tracker, driven in one thread without a transport, across a
//! gap in the stream: frames the pipeline lost while a stage restarted (issue 5, item 10). The
//! chair rise moves the knee by up to 12 mm and turns the thigh by up to 7° per frame, so
//! after a few missed frames the last poses are tens of millimetres and degrees off: the
//! contour stage must search for the components, and a search that settles on the wrong
//! edges must give no pose rather than a wrong one.

mod support;

use fluorotrack::model::Component;
use fluorotrack::pipeline::messages::{
    COMPONENTS, ContourHeader, ContourPointWire, FrameHeader, PoseHeader, Status,
};
use fluorotrack::pipeline::session::{PipelineConfig, SessionPlan, prepare};
use fluorotrack::pipeline::stages::contours::ContourStage;
use fluorotrack::pipeline::stages::correction::CorrectionStage;
use fluorotrack::pipeline::stages::depth::DepthStage;
use fluorotrack::pipeline::stages::predictor::Predictor;
use fluorotrack::pipeline::stages::registration::RegistrationStage;
use fluorotrack::pose::PoseError;
use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};

const FRAMES: usize = 29;

/// What happened to one component on one frame.
#[derive(Debug)]
struct Row {
    frame: u64,
    component: Component,
    /// Pose error (x, y, z mm; rotations deg) when a pose was accepted.
    error: Option<[f64; 6]>,
    reason: String,
}

fn plan(dir: &std::path::Path) -> SessionPlan {
    plan_of(dir, &support::unpaced_synthetic_config(FRAMES as u64, ""))
}

fn plan_of(dir: &std::path::Path, text: &str) -> SessionPlan {
    let config: PipelineConfig = toml::from_str(text).expect("config parses");
    // Distance maps of the built-in models: built once per test binary run.
    let cache = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("tracking_gap_cache");
    // SAFETY: set before any thread of this test reads the environment; every test of this
    // file sets the same value.
    unsafe { std::env::set_var("FLUOROTRACK_CACHE_DIR", &cache) };
    prepare(&config, text, &dir.join("unused.mcap"), dir).expect("session prepared")
}

/// A session's per-frame stages, from the contour stage on, fresh.
struct Stages {
    contours: ContourStage,
    predictor: Predictor,
    registrations: Vec<RegistrationStage>,
    depths: Vec<DepthStage>,
}

fn stages(plan: &SessionPlan) -> Stages {
    let (contours, predictor) = plan.contour_stage().expect("contour stage");
    Stages {
        contours,
        predictor,
        registrations: COMPONENTS
            .iter()
            .map(|&c| plan.registration_stage(c).expect("registration stage"))
            .collect(),
        depths: COMPONENTS
            .iter()
            .map(|&c| plan.depth_stage(c).expect("depth stage"))
            .collect(),
    }
}

impl Stages {
    /// One frame through the stages, as the pipeline runs it: predict, detect, register and
    /// refine each component, and feed the refined poses back to the predictor.
    fn track(
        &mut self,
        header: &FrameHeader,
        pixels: &[u16],
    ) -> (ContourHeader, Vec<ContourPointWire>, Vec<PoseHeader>) {
        let k = header.frame_index;
        let predictions = COMPONENTS.map(|c| self.predictor.predict(c, k));
        let alternatives = COMPONENTS.map(|c| self.predictor.alternatives(c, k));
        let (contour_header, points) =
            self.contours
                .process(header, pixels, predictions, &alternatives);
        let mut refined = Vec::new();
        for (registration, depth) in self.registrations.iter_mut().zip(&mut self.depths) {
            let (conventional, rays) = registration.process(&contour_header, &points);
            // The tibial stage's mirror prior reads the femoral pose of the frame, refined
            // just before (in the pipeline it waits for it).
            for partner in &refined {
                depth.observe_partner(partner);
            }
            let pose = depth.process(&conventional, &rays, &mut |_| Vec::new());
            self.predictor.observe(&pose);
            refined.push(pose);
        }
        (contour_header, points, refined)
    }
}

/// The synthetic chair rise the tests track.
fn chair_rise() -> SyntheticWorld {
    SyntheticWorld::new(SynthSettings {
        frames: FRAMES,
        ..SynthSettings::default()
    })
    .expect("synthetic world")
}

/// Frame `k` of the rise, distortion-corrected into `corrected`, with its header.
fn corrected_frame(
    world: &mut SyntheticWorld,
    correction: &CorrectionStage,
    k: u64,
    corrected: &mut [u16],
) -> FrameHeader {
    let raw = world.render_frame(k as usize).expect("frame renders");
    let header = FrameHeader {
        frame_index: k,
        width: raw.width,
        height: raw.height,
        bits: raw.bits as u32,
        status: Status::Ok as u32,
        ..Default::default()
    };
    correction.process(&header, &raw.pixels, corrected)
}

/// A fresh session over the synthetic chair rise: its stages and a frame source that renders
/// and corrects frame `k` into its buffer.
struct Rig {
    _dir: tempfile::TempDir,
    correction: CorrectionStage,
    stages: Stages,
    world: SyntheticWorld,
    corrected: Vec<u16>,
}

impl Rig {
    fn new() -> Self {
        Self::with_config(&support::unpaced_synthetic_config(FRAMES as u64, ""))
    }

    fn with_config(text: &str) -> Self {
        let dir = tempfile::tempdir().expect("temp dir");
        let plan = plan_of(dir.path(), text);
        let correction = plan.correction_stage().expect("correction stage");
        let stages = stages(&plan);
        let corrected = vec![0u16; correction.output_len()];
        Self {
            _dir: dir,
            correction,
            stages,
            world: chair_rise(),
            corrected,
        }
    }

    /// Frame `k` through the stages ([`Stages::track`]).
    fn track(&mut self, k: u64) -> (ContourHeader, Vec<ContourPointWire>, Vec<PoseHeader>) {
        let header = corrected_frame(&mut self.world, &self.correction, k, &mut self.corrected);
        self.stages.track(&header, &self.corrected)
    }
}

/// Runs the stages over the synthetic chair rise without the frames in `lost`.
fn track_without(lost: std::ops::RangeInclusive<u64>) -> Vec<Row> {
    let mut rig = Rig::new();
    let mut rows = Vec::new();
    for k in (0..FRAMES as u64).filter(|k| !lost.contains(k)) {
        let (_, _, refined) = rig.track(k);
        let truth = rig.world.truth()[k as usize];
        for (&c, refined) in COMPONENTS.iter().zip(&refined) {
            let truth = match c {
                Component::Femoral => truth.camera_from_femoral,
                Component::Tibial => truth.camera_from_tibial,
            };
            let error = (refined.status() == Status::Ok)
                .then(|| refined.pose.to_pose())
                .flatten()
                .map(|p| PoseError::between(&p, &truth).as_mm_deg());
            rows.push(Row {
                frame: k,
                component: c,
                error,
                reason: refined.reason.as_str().to_owned(),
            });
        }
    }
    rows
}

/// Every accepted pose is near the truth (no silently wrong pose: the wrong matches seen while
/// this was built were 30–60 mm and 20–90° off), and both components are tracked again from
/// frame `back_by` on. The first pose after a long gap may still be a few millimetres off in
/// depth and turned out of plane with it (the poorly observed DOF, Sec. II-D2, from a start
/// tens of millimetres away); the next frames converge.
fn check(rows: &[Row], back_by: u64) {
    for r in rows {
        if let Some(e) = r.error {
            // Camera axes: x, y in the image plane, z along the beam (depth).
            let in_plane = e[0].hypot(e[1]);
            let out_of_plane = e[3].abs().max(e[4].abs());
            assert!(
                in_plane < 1.0 && e[2].abs() < 10.0 && out_of_plane < 5.0 && e[5].abs() < 1.0,
                "frame {} {:?}: accepted a pose {e:.2?} off",
                r.frame,
                r.component
            );
        }
    }
    let missed: Vec<String> = rows
        .iter()
        .filter(|r| r.frame >= back_by && r.error.is_none())
        .map(|r| format!("frame {} {:?}: {}", r.frame, r.component, r.reason))
        .collect();
    assert!(
        missed.is_empty(),
        "not tracked after the gap:\n{}",
        missed.join("\n")
    );
}

#[test]
fn after_five_lost_frames_of_the_rise_both_components_are_found_again_at_once() {
    // The fastest part of the rise: the knee travels ~55 mm and the thigh turns ~18°.
    let rows = track_without(3..=7);
    check(&rows, 8);
}

#[test]
fn after_twelve_lost_frames_the_thigh_turned_by_60_degrees_is_found_again_at_once() {
    // What a live stream loses while a stage restarts (~1.6 s at 7.5 fps).
    let rows = track_without(3..=14);
    check(&rows, 15);
}

#[test]
fn after_the_standing_up_frames_lost_both_components_are_found_again_at_once() {
    // Standing up, the tray's stem over the dark bone: the whole-frame edges miss half of its
    // outline, and before the femoral outline's edges were left out of its search it settled
    // elsewhere and was found again two frames late.
    let rows = track_without(10..=16);
    check(&rows, 17);
}

#[test]
fn after_most_of_the_rise_lost_the_components_are_found_again_at_once() {
    let rows = track_without(1..=20);
    check(&rows, 21);
}

/// A tracked component starts from whichever motion model's pose lies on its silhouette: with
/// the predictor's own start 8 mm off (a missed stop) and the true pose among the
/// alternatives, the contour stage takes the true pose, says so in `chosen`, and finds the
/// whole outline; with the predictor's start on the silhouette it keeps it.
#[test]
fn the_contour_stage_starts_from_the_alternative_on_the_silhouette() {
    use fluorotrack::pipeline::messages::{PoseWire, PredictionWire};
    use nalgebra::Translation3;
    let dir = tempfile::tempdir().expect("temp dir");
    let plan = plan(dir.path());
    let correction = plan.correction_stage().expect("correction stage");
    let (mut contours, _) = plan.contour_stage().expect("contour stage");
    let mut world = chair_rise();
    let k = 12u64;
    let mut corrected = vec![0u16; correction.output_len()];
    let header = corrected_frame(&mut world, &correction, k, &mut corrected);
    let truth = world.truth()[k as usize];
    let truths = [truth.camera_from_femoral, truth.camera_from_tibial];
    let tracked = |start: &fluorotrack::pose::Pose| PredictionWire {
        start: PoseWire::from(start),
        from_frame: k - 1,
        constant_velocity: 1,
        ..Default::default()
    };
    let off = |p: &fluorotrack::pose::Pose, mm: f64| Translation3::new(mm, 0.0, 0.0) * p;
    // The predictor's start 8 mm off; alternatives 25 mm off and exact.
    let predictions = truths.map(|t| tracked(&off(&t, 8.0)));
    let alternatives = truths.map(|t| vec![off(&t, -25.0), t]);
    let (chosen, _) = contours.process(&header, &corrected, predictions, &alternatives);
    // On the exact pose the same frame again: the predictor's start is kept.
    let predictions = truths.map(|t| tracked(&t));
    let alternatives = truths.map(|t| vec![off(&t, 8.0), off(&t, -8.0)]);
    let (kept, _) = contours.process(&header, &corrected, predictions, &alternatives);
    for (i, t) in truths.iter().enumerate() {
        let p = chosen.predictions[i];
        assert_eq!(p.chosen, 2, "component {i}: the exact alternative");
        assert_eq!(p.start, PoseWire::from(t));
        assert_eq!(kept.predictions[i].chosen, 0, "component {i}: kept");
        let (found, all) = (p.points, kept.predictions[i].points);
        assert!(
            found as f64 > 0.95 * all as f64,
            "component {i}: {found} points from the chosen start, {all} from the exact one"
        );
    }
}

/// Preparing a frame's likely starts while waiting for it (what the live stage does between
/// frames) changes nothing the stages put out, and the preparations are used: over the
/// first frames of the rise every contour message and pose is the same with and without.
#[test]
fn preparing_the_next_frame_changes_no_result_and_is_used() {
    let dir = tempfile::tempdir().expect("temp dir");
    let plan = plan(dir.path());
    let correction = plan.correction_stage().expect("correction stage");
    let mut world = chair_rise();
    let mut corrected = vec![0u16; correction.output_len()];
    let frames: Vec<(FrameHeader, Vec<u16>)> = (0..10u64)
        .map(|k| {
            let header = corrected_frame(&mut world, &correction, k, &mut corrected);
            (header, corrected.clone())
        })
        .collect();
    let run = |prepare_next: bool| {
        let mut stages = stages(&plan);
        let mut out = Vec::new();
        for (header, pixels) in &frames {
            let k = header.frame_index;
            let (contour_header, points, refined) = stages.track(header, pixels);
            let poses: Vec<_> = refined.iter().map(|r| r.pose).collect();
            if prepare_next {
                let predictions = COMPONENTS.map(|c| stages.predictor.predict(c, k + 1));
                let alternatives = COMPONENTS.map(|c| stages.predictor.alternatives(c, k + 1));
                stages.contours.prepare(k + 1, &predictions, &alternatives);
            }
            out.push((contour_header, points, poses));
        }
        (out, stages.contours.prepared_hits())
    };
    let (plain, no_hits) = run(false);
    let (prepared, hits) = run(true);
    assert_eq!(no_hits, 0);
    for (a, b) in plain.iter().zip(&prepared) {
        let k = a.0.frame_index;
        assert_eq!(a.0, b.0, "frame {k}: contour header");
        assert!(a.1 == b.1, "frame {k}: contour points");
        assert_eq!(a.2, b.2, "frame {k}: refined poses");
    }
    // Frames 1–9 of both components could use a preparation (every start a tracked
    // component may take is prepared; the first steps are from the configured pose, searched
    // for, and a shifted start uses its unshifted one's, moved, prepared or not).
    assert!(
        hits >= 10,
        "{hits} of 18 component detections used a preparation"
    );
}

/// A tracked fit uses at most `[tracking] max_fit_points` of a component's contour points,
/// every k-th; the first frame's cold fit and the next frame's confirmation of it use them
/// all, and a component with fewer keeps them all.
#[test]
fn a_tracked_fit_uses_at_most_the_configured_points_and_the_first_frame_all() {
    use fluorotrack::pipeline::session::MAX_FIT_POINTS;
    let mut rig = Rig::new();
    let mut femoral_capped = 0;
    for k in 0..4u64 {
        let (contours, points, _) = rig.track(k);
        for (ci, &c) in COMPONENTS.iter().enumerate() {
            let n = points.iter().filter(|p| p.component as usize == ci).count();
            let (conventional, _) = rig.stages.registrations[ci].process(&contours, &points);
            let used = conventional.points as usize;
            let expected = if k <= 1 || n <= MAX_FIT_POINTS {
                n
            } else {
                n.div_ceil(n.div_ceil(MAX_FIT_POINTS))
            };
            assert_eq!(used, expected, "frame {k} {c:?}: {n} contour points");
            if c == Component::Femoral && k > 0 && used < n {
                femoral_capped += 1;
            }
        }
    }
    // The built-in femoral component's outline has more points than the cap.
    assert_eq!(
        femoral_capped, 2,
        "the tracked femoral fits were not capped"
    );
}

/// The configured first-frame poses are a person's alignment, off most in depth (seen only as
/// scale) and by several degrees: here 14 mm in-plane, 28 mm in depth and 8° about each axis
/// for both components, 14–16° in all. Frame 0 is registered from there, not refused as a fit
/// that "diverged" from its start by more than a tracked frame may move (15 mm / 15°: before,
/// both right fits were refused, 26 mm / 15.0° and 15.6° away, and the recovery from that
/// start accepted wrong ones for frames after it).
#[test]
fn a_rough_first_frame_alignment_is_registered_on_the_first_frame() {
    let rough = support::unpaced_synthetic_config(FRAMES as u64, "")
        .replace(
            "translation_mm = [-15.0, 49.0, -842.0]\neuler312_deg = [-3.0, 1.5, -93.0]",
            "translation_mm = [-5.0, 39.0, -870.0]\neuler312_deg = [5.0, -6.5, -85.0]",
        )
        .replace(
            "translation_mm = [-15.0, 7.0, -842.0]\neuler312_deg = [-93.0, 2.0, -87.0]",
            "translation_mm = [-25.0, 17.0, -815.0]\neuler312_deg = [-85.0, 10.0, -95.0]",
        );
    assert_eq!(
        rough.matches("870.0").count() + rough.matches("815.0").count(),
        2
    );
    let mut rig = Rig::with_config(&rough);
    let (_, _, refined) = rig.track(0);
    let truth = rig.world.truth()[0];
    for (&c, pose) in COMPONENTS.iter().zip(&refined) {
        let truth = match c {
            Component::Femoral => truth.camera_from_femoral,
            Component::Tibial => truth.camera_from_tibial,
        };
        let start = pose.start.start.to_pose().expect("a start");
        let moved_mm = (start.translation.vector - truth.translation.vector).norm();
        assert!(
            moved_mm > 20.0,
            "{}: the start is only {moved_mm:.1} mm off",
            c.name()
        );
        assert_eq!(
            pose.status(),
            Status::Ok,
            "{}: {}",
            c.name(),
            pose.reason.as_str()
        );
        let e = PoseError::between(&pose.pose.to_pose().expect("a pose"), &truth).as_mm_deg();
        assert!(
            e[0].hypot(e[1]) < 0.3 && e[2].abs() < 2.0 && e[3..].iter().all(|a| a.abs() < 1.0),
            "{}: error {e:?} (mm, deg)",
            c.name()
        );
    }
}
