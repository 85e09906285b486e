//! The tracking recorder and `fluorotrack evaluate` end to end: a tracked session built from
//! the synthetic world's truth plus known offsets must evaluate to exactly those offsets, pass
//! the official Python MCAP reader, come out byte-identical from identical calls, survive a
//! crash after a flush (salvage), and bad files must give errors that name them.

mod support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use fluorotrack::evaluate::{EvaluateError, evaluate_recording};
use fluorotrack::imaging::jointtrack::read_euler312_rows;
use fluorotrack::kinematics::{ImplantFrames, KneeJoint, KneeKinematics, Side, knee_kinematics};
use fluorotrack::pipeline::capture::{CaptureConfig, OpenOptions, Pacing, open_source};
use fluorotrack::pose::Pose;
use fluorotrack::recording::{
    ComponentResult, FrameDiagnostics, FrameResult, LogLevel, SessionReader, SessionWriter,
    TrackSessionInfo, TrackWriter, TrackedRecording, topics,
};
use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};
use nalgebra::{Point2, Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

const FRAMES: usize = 6;
/// Frame whose tibial registration "fails" (no poses, a reason).
const FAILED_TIBIAL_FRAME: usize = 4;

/// Known errors given to the estimates: translation (mm) and rotation vector (rad), camera
/// frame; `[femoral, tibial]`.
const REFINED_T_MM: [[f64; 3]; 2] = [[0.05, -0.08, 0.40], [-0.03, 0.02, -0.70]];
const REFINED_R_RAD: [[f64; 3]; 2] = [[0.002, 0.0, -0.001], [0.0, 0.003, 0.0]];
const CONVENTIONAL_T_MM: [[f64; 3]; 2] = [[0.10, 0.00, 3.00], [0.00, -0.10, -4.00]];
const CONVENTIONAL_R_RAD: [[f64; 3]; 2] = [[0.0, 0.004, 0.0], [0.005, 0.0, 0.0]];
/// Offset given to the recorded kinematics: flexion, varus, rotation (rad), translations (mm).
const KINEMATICS_OFFSET: [f64; 6] = [0.01, -0.004, 0.002, 0.3, -0.2, 0.1];
/// Lateral-shift offset (mm) of the recorded filtered kinematics (the rest as `/kinematics`).
const FILTERED_LATERAL_OFFSET_MM: f64 = -0.15;

fn tmp() -> tempfile::TempDir {
    match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => panic!("no temporary directory: {e}"),
    }
}

fn new_world() -> SyntheticWorld {
    let settings = SynthSettings {
        frames: FRAMES,
        anatomy: false,
        ..SynthSettings::default()
    };
    match SyntheticWorld::new(settings) {
        Ok(w) => w,
        Err(e) => panic!("synthetic world: {e}"),
    }
}

/// `truth` moved by a camera-frame error: `t + dt`, `R = exp(dr) · R_true`, so
/// `PoseError::between(result, truth)` is exactly `(dt, dr)`.
fn offset(truth: &Pose, dt: [f64; 3], dr: [f64; 3]) -> Pose {
    let r = UnitQuaternion::from_scaled_axis(Vector3::from(dr)) * truth.rotation;
    Pose::from_parts(
        Translation3::from(truth.translation.vector + Vector3::from(dt)),
        r,
    )
}

fn with_offset(k: &KneeKinematics) -> KneeKinematics {
    let o = KINEMATICS_OFFSET;
    KneeKinematics {
        flexion_rad: k.flexion_rad + o[0],
        varus_rad: k.varus_rad + o[1],
        internal_rotation_rad: k.internal_rotation_rad + o[2],
        lateral_shift_mm: k.lateral_shift_mm + o[3],
        anterior_drawer_mm: k.anterior_drawer_mm + o[4],
        distraction_mm: k.distraction_mm + o[5],
    }
}

fn info<'a>(world: &'a SyntheticWorld, outlines: bool) -> TrackSessionInfo<'a> {
    info_of_knee(world, outlines, Side::Right, ImplantFrames::default())
}

fn info_of_knee<'a>(
    world: &'a SyntheticWorld,
    outlines: bool,
    side: Side,
    implant_frames: ImplantFrames,
) -> TrackSessionInfo<'a> {
    TrackSessionInfo {
        scope: world.renderer().scope(),
        distortion: None,
        femoral_mesh: world.femoral_mesh(),
        tibial_mesh: world.tibial_mesh(),
        side,
        implant_frames,
        config_toml: "[tracker]\nwarm_start = \"constant_velocity\"\n",
        source: "synthetic",
        metadata: BTreeMap::from([("test".to_owned(), "track_recording".to_owned())]),
        start_time_ns: world.capture_time_ns(0),
        annotate_outlines: outlines,
    }
}

/// The result the fake tracker reports for frame `k`: truth plus the known offsets, contour
/// points from the true outline's neighbourhood, one tibial failure.
fn result(world: &SyntheticWorld, k: usize) -> FrameResult {
    result_of_knee(world, k, &KneeJoint::in_model_frames(Side::Right))
}

/// [`result`] with the kinematics (and their offsets) read in `knee`'s implant frames, as the
/// recorder would.
fn result_of_knee(world: &SyntheticWorld, k: usize, knee: &KneeJoint) -> FrameResult {
    let truth = world.truth()[k];
    let t = world.capture_time_ns(k);
    let component = |i: usize, pose: &Pose| ComponentResult {
        contour_pixels: (0..50)
            .map(|j| Point2::new(400.0 + j as f64, 300.0 + (i * 200) as f64))
            .collect(),
        conventional: Some(offset(pose, CONVENTIONAL_T_MM[i], CONVENTIONAL_R_RAD[i])),
        refined: Some(offset(pose, REFINED_T_MM[i], REFINED_R_RAD[i])),
        conventional_rmsd_mm: 0.3,
        rmsd_mm: 0.1 + 0.01 * k as f64,
        iterations: 7 + k as u32,
        points: 900 - i as u32 * 300,
        failure: None,
        start: Some("constant acceleration (by edge support)".to_owned()),
    };
    let femoral = component(0, &truth.camera_from_femoral);
    let mut tibial = component(1, &truth.camera_from_tibial);
    if k == FAILED_TIBIAL_FRAME {
        tibial = ComponentResult {
            conventional: None,
            refined: None,
            rmsd_mm: f64::NAN,
            conventional_rmsd_mm: f64::NAN,
            failure: Some("too few contour points (12 < 100)".to_owned()),
            ..tibial
        };
    }
    let kinematics = (tibial.refined.is_some()).then(|| {
        with_offset(&knee.kinematics(&truth.camera_from_femoral, &truth.camera_from_tibial))
    });
    FrameResult {
        frame_index: k as u64,
        capture_time_ns: t,
        femoral,
        tibial,
        kinematics,
        kinematics_filtered: kinematics.map(|k| KneeKinematics {
            lateral_shift_mm: k.lateral_shift_mm - KINEMATICS_OFFSET[3]
                + FILTERED_LATERAL_OFFSET_MM,
            ..k
        }),
        diagnostics: FrameDiagnostics {
            stage_latency_ns: vec![
                ("correction".to_owned(), 2_000_000),
                ("contours".to_owned(), 9_000_000 + k as u64),
                ("registration/femoral".to_owned(), 12_000_000),
            ],
            capture_to_record_ns: 30_000_000 + 1_000_000 * k as u64,
            dropped_frames_total: k as u64 / 3,
            // A running total, as the recorder keeps it.
            lost_frames_total: k as u64 / 2,
            note: (k == 2).then(|| "warm start re-initialised".to_owned()),
            // A frame from a file; frame 1 as from a recorder that kept no sources.
            source: (k != 1).then(|| format!("/lab/trial, 3/frame_{k:04}.tif")),
        },
    }
}

/// Writes frames `range` (results, truth, a log line each; raw frames if `raw`).
fn write_frames(
    w: &mut TrackWriter,
    world: &mut SyntheticWorld,
    range: std::ops::Range<usize>,
    raw: bool,
) {
    let knee = KneeJoint::in_model_frames(Side::Right);
    write_frames_of_knee(w, world, range, raw, &knee);
}

fn write_frames_of_knee(
    w: &mut TrackWriter,
    world: &mut SyntheticWorld,
    range: std::ops::Range<usize>,
    raw: bool,
    knee: &KneeJoint,
) {
    for k in range {
        let t = world.capture_time_ns(k);
        if raw {
            let frame = match world.render_frame(k) {
                Ok(f) => f,
                Err(e) => panic!("frame {k}: {e}"),
            };
            ok(w.write_raw_frame(k as u64, t, frame.view()));
        }
        let truth = world.truth()[k];
        ok(w.write_ground_truth(
            k as u64,
            t,
            &truth.camera_from_femoral,
            &truth.camera_from_tibial,
        ));
        ok(w.write_frame_result(&result_of_knee(world, k, knee)));
        ok(w.write_log(
            t,
            LogLevel::Info,
            "recorder",
            &format!("frame {k} recorded"),
        ));
    }
}

fn ok<T, E: std::fmt::Display>(r: Result<T, E>) -> T {
    match r {
        Ok(v) => v,
        Err(e) => panic!("{e}"),
    }
}

fn write_session(path: &Path, raw: bool, outlines: bool) -> PathBuf {
    let mut world = new_world();
    let world_info = new_world();
    let mut w = ok(TrackWriter::create(path, &info(&world_info, outlines)));
    write_frames(&mut w, &mut world, 0..FRAMES, raw);
    ok(w.finish())
}

fn python_check(file: &Path, expect: &[(&str, usize)]) -> Value {
    let expect: Vec<(&str, u64)> = expect.iter().map(|&(t, n)| (t, n as u64)).collect();
    support::official_reader(file, &expect)
}

/// Message counts of a complete session of `FRAMES` frames (one tibial failure).
fn expected_counts(raw: bool) -> Vec<(&'static str, usize)> {
    let mut v = vec![
        (topics::FEMORAL_POSE, FRAMES),
        (topics::TIBIAL_POSE, FRAMES - 1),
        (topics::FEMORAL_POSE_CONVENTIONAL, FRAMES),
        (topics::TIBIAL_POSE_CONVENTIONAL, FRAMES - 1),
        (topics::GROUND_TRUTH_FEMORAL_POSE, FRAMES),
        (topics::GROUND_TRUTH_TIBIAL_POSE, FRAMES),
        (topics::GROUND_TRUTH_KINEMATICS, FRAMES),
        (topics::TRANSFORMS, FRAMES),
        (topics::KINEMATICS, FRAMES - 1),
        (topics::KINEMATICS_FILTERED, FRAMES - 1),
        (topics::DIAGNOSTICS, FRAMES),
        (topics::CORRECTED_ANNOTATIONS, FRAMES),
        (topics::RAW_ANNOTATIONS, FRAMES),
        (topics::IMPLANTS, 1),
        (topics::LOG, FRAMES),
    ];
    if raw {
        v.push((topics::RAW_FRAMES, FRAMES));
    }
    v
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() < 1e-9, "{what}: {a} vs {b}");
}

#[test]
fn a_tracked_session_evaluates_to_the_offsets_it_was_given_and_passes_the_python_reader() {
    let dir = tmp();
    let path = write_session(&dir.path().join("tracked.mcap"), true, true);
    let report = ok(evaluate_recording(&path));
    assert_eq!(report.frames_with_results, FRAMES);
    assert_eq!(report.frames_with_ground_truth, FRAMES);
    assert_eq!(report.frames_without_result, 0);
    assert_eq!(report.side, Side::Right);
    for (i, c) in report.components.iter().enumerate() {
        let failed = usize::from(i == 1);
        assert_eq!(c.frames_tracked, FRAMES - failed, "{}", c.component);
        assert_eq!(c.frames_failed, failed, "{}", c.component);
        for (errors, t, r) in [
            (c.refined, REFINED_T_MM[i], REFINED_R_RAD[i]),
            (c.conventional, CONVENTIONAL_T_MM[i], CONVENTIONAL_R_RAD[i]),
        ] {
            let Some(e) = errors else {
                panic!("{}: no errors", c.component)
            };
            assert_eq!(e.frames, FRAMES - failed);
            let expected = [
                t[0],
                t[1],
                t[2],
                r[0].to_degrees(),
                r[1].to_degrees(),
                r[2].to_degrees(),
            ];
            for (k, x) in expected.iter().enumerate() {
                close(e.mean.to_array()[k], *x, "mean");
                close(e.rmse.to_array()[k], x.abs(), "rmse");
                close(e.sd.to_array()[k], 0.0, "sd");
            }
        }
    }
    let Some(kin) = report.kinematics else {
        panic!("no kinematics evaluation")
    };
    assert_eq!(kin.frames, FRAMES - 1);
    // The offsets in the report's units (degrees, mm).
    let expected = KneeKinematics::from_rad_mm(KINEMATICS_OFFSET).as_deg_mm();
    for (k, x) in expected.iter().enumerate() {
        close(kin.mean.to_array()[k], *x, "kinematics mean");
        close(kin.max_abs.to_array()[k], x.abs(), "kinematics max");
    }
    // The filtered channel is evaluated on its own: its lateral shift has its own offset.
    let Some(filtered) = report.kinematics_filtered else {
        panic!("no filtered kinematics evaluation")
    };
    assert_eq!(filtered.frames, FRAMES - 1);
    let mut expected_filtered = expected;
    expected_filtered[3] = FILTERED_LATERAL_OFFSET_MM;
    for (k, x) in expected_filtered.iter().enumerate() {
        close(filtered.mean.to_array()[k], *x, "filtered kinematics mean");
    }
    assert!(
        report
            .to_table()
            .contains("filtered kinematics (/kinematics/filtered)")
    );
    let Some(latency) = report.pipeline.latency_ms else {
        panic!("no latency")
    };
    close(latency.max, 30.0 + (FRAMES - 1) as f64, "latency max");
    assert_eq!(
        report.pipeline.dropped_frames_total,
        (FRAMES as u64 - 1) / 3
    );

    // Read back: everything the results said, per frame.
    let rec = ok(TrackedRecording::open(&path));
    let frames = ok(rec.frames());
    assert_eq!(frames.len(), FRAMES);
    let world = new_world();
    for (k, f) in frames.iter().enumerate() {
        let r = result(&world, k);
        assert_eq!(f.frame_index, k as u64);
        assert_eq!(f.diagnostics, r.diagnostics);
        assert_eq!(f.femoral.iterations, r.femoral.iterations);
        assert_eq!(f.femoral.contour_points, 50);
        assert_eq!(f.tibial.failure, r.tibial.failure);
        assert_eq!(f.femoral.start, r.femoral.start);
        assert_eq!(f.tibial.refined.is_some(), r.tibial.refined.is_some());
        assert_eq!(
            f.kinematics_filtered.is_some(),
            r.kinematics_filtered.is_some()
        );
        if let (Some(a), Some(b)) = (f.kinematics_filtered, r.kinematics_filtered) {
            close(
                a.lateral_shift_mm,
                b.lateral_shift_mm,
                "filtered lateral shift",
            );
        }
        if let (Some(a), Some(b)) = (f.femoral.refined, r.femoral.refined) {
            close(
                (a.translation.vector - b.translation.vector).norm(),
                0.0,
                "pose",
            );
        }
    }

    // The official reader: CRCs, every message decoded against its embedded schema, counts.
    let checked = python_check(&path, &expected_counts(true));
    let first = &checked["topics"][topics::KINEMATICS]["first"];
    assert!(first["flexion_deg"].as_f64().is_some(), "{first}");
    // The truth's kinematics, frame 0: those of the truth poses, in the same units and
    // fields as /kinematics (which the results above hold with an offset).
    let truth = &checked["topics"][topics::GROUND_TRUTH_KINEMATICS]["first"];
    let t0 = world.truth()[0];
    let expected = knee_kinematics(&t0.camera_from_femoral, &t0.camera_from_tibial, Side::Right);
    // (proto3 leaves frame_index 0 out of the decoded fields; the capture time says which.)
    assert_eq!(
        truth["capture_time_ns"].as_u64(),
        Some(world.capture_time_ns(0)),
        "{truth}"
    );
    for (name, value) in KneeKinematics::COLUMNS.iter().zip(expected.as_deg_mm()) {
        let got = truth[*name].as_f64();
        assert!(
            got.is_some_and(|g| (g - value).abs() < 1e-9),
            "{name}: {got:?} against {value}: {truth}"
        );
    }
    let diag = &checked["topics"][topics::DIAGNOSTICS]["first"];
    assert_eq!(diag["stages"].as_array().map(Vec::len), Some(3), "{diag}");
    let ann = &checked["topics"][topics::CORRECTED_ANNOTATIONS]["first"];
    // Enum values come back as numbers: POINTS = 1, LINE_LOOP = 2.
    let kinds: Vec<i64> = ann["points"]
        .as_array()
        .map(|v| v.iter().filter_map(|p| p["type"].as_i64()).collect())
        .unwrap_or_default();
    assert_eq!(kinds.iter().filter(|&&k| k == 1).count(), 2, "{kinds:?}");
    let attachments = &checked["attachments"];
    for name in [
        "calibration/jt_intcalib.txt",
        "calibration/fluoroscope.toml",
        "config/run.toml",
        "implants/femoral.stl",
        "implants/tibial.stl",
    ] {
        assert!(attachments.get(name).is_some(), "{name}: {attachments}");
    }
    assert_eq!(checked["metadata"]["fluorotrack.track"]["side"], "right");

    // The CLI prints the same report.
    let out = Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
        .arg("evaluate")
        .arg(&path)
        .arg("--json")
        .output();
    let out = ok(out);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The same text as the library's report (parsed both ways: serde_json's float parsing
    // may round the last digit, identically for identical text).
    let json: Value = ok(serde_json::from_slice(&out.stdout));
    let text = ok(serde_json::to_string_pretty(&report));
    assert_eq!(json, ok(serde_json::from_str::<Value>(&text)));
}

#[test]
fn the_annotations_carry_the_projected_outlines() {
    let dir = tmp();
    let path = write_session(&dir.path().join("outlines.mcap"), false, true);
    let checked = python_check(&path, &expected_counts(false));
    let ann = &checked["topics"][topics::CORRECTED_ANNOTATIONS]["first"];
    let loops: Vec<usize> = ann["points"]
        .as_array()
        .map(|v| {
            v.iter()
                .filter(|p| p["type"] == 2)
                .filter_map(|p| p["points"].as_array().map(Vec::len))
                .collect()
        })
        .unwrap_or_default();
    assert!(loops.len() >= 2, "an outline per component: {loops:?}");
    assert!(
        loops.iter().sum::<usize>() <= 2 * 300 + 20,
        "decimated: {loops:?}"
    );
}

#[test]
fn identical_calls_write_identical_bytes() {
    let dir = tmp();
    let a = write_session(&dir.path().join("a.mcap"), false, true);
    let b = write_session(&dir.path().join("b.mcap"), false, true);
    let (a, b) = (ok(std::fs::read(a)), ok(std::fs::read(b)));
    assert!(a.len() > 1000);
    assert!(
        a == b,
        "two identical sessions differ ({} vs {} bytes)",
        a.len(),
        b.len()
    );
}

/// Every hidden temporary file of `name` in `dir`.
fn temporaries(dir: &Path, name: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = ok(std::fs::read_dir(dir))
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with(&format!(".{name}.")))
        })
        .collect();
    v.sort();
    v
}

/// A pid that is not running: a child that has exited and been reaped.
fn dead_pid() -> u32 {
    let mut child = ok(Command::new("true").spawn());
    let pid = child.id();
    ok(child.wait());
    pid
}

/// How a writer ends without finishing.
#[derive(Clone, Copy)]
enum Ending {
    /// A crash: no finish, no Drop.
    Crash,
    /// A failure: the writer is dropped unfinished (a write error, a stage that gives up).
    Failure,
}

/// A writer of `path` that ends (`ending`) after flushing frames 0–4 (the failed tibial fit
/// among them) and writing frame 5 unflushed; with `in_another_process`, its temporary file
/// is renamed as a dead process's. Returns `world` after frame 5.
fn crash_after_flush(path: &Path, in_another_process: bool, ending: Ending) -> SyntheticWorld {
    let mut world = new_world();
    let world_info = new_world();
    let mut w = ok(TrackWriter::create(path, &info(&world_info, false)));
    write_frames(&mut w, &mut world, 0..5, false);
    ok(w.flush());
    // Frame 5 is written but not flushed: the crash loses it.
    write_frames(&mut w, &mut world, 5..6, false);
    let temp = w.temp_path().to_path_buf();
    match ending {
        Ending::Crash => std::mem::forget(w),
        // A session's writer keeps its temporary file when dropped unfinished.
        Ending::Failure => drop(w),
    }
    assert!(
        !path.exists(),
        "an unfinished session must not look finished"
    );
    if in_another_process {
        let name = ok(path.file_name().ok_or("no name"))
            .to_string_lossy()
            .into_owned();
        let dir = ok(path.parent().ok_or("no directory"));
        let dead = dir.join(format!(".{name}.partial-{}", dead_pid()));
        ok(std::fs::rename(&temp, &dead));
    }
    world
}

fn crash_after_flush_then_resume(dead_writer_is_another_process: bool, ending: Ending) {
    let dir = tmp();
    let path = dir.path().join("crashed.mcap");
    let mut world = crash_after_flush(&path, dead_writer_is_another_process, ending);
    let world_info = new_world();
    // The torn file is refused by the reader with a clear error.
    let torn = temporaries(dir.path(), "crashed.mcap");
    assert_eq!(torn.len(), 1, "{torn:?}");
    let err = match SessionReader::open(&torn[0]) {
        Ok(_) => panic!("a torn file opened"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("truncated"), "{err}");

    let (mut w, report) = ok(TrackWriter::create_resuming(
        &path,
        &info(&world_info, false),
    ));
    assert_eq!(
        report.frame_indices.iter().copied().collect::<Vec<_>>(),
        vec![0, 1, 2, 3, 4],
        "{report:?}"
    );
    assert_eq!(report.salvaged_files.len(), 1, "{report:?}");
    // What a resumed recorder's running totals go on from: the latest frame's lost total,
    // and the tracked frames (frame 4's tibial fit failed).
    assert_eq!(report.lost_frames_total, 2, "{report:?}");
    assert_eq!(report.frames_tracked, 4, "{report:?}");
    assert_eq!(report.lost_frames_in_file, 0, "{report:?}");
    assert_eq!(report.last_log_time_ns, Some(world.capture_time_ns(4)));
    write_frames(&mut w, &mut world, 5..FRAMES, false);
    ok(w.finish());
    assert_eq!(
        temporaries(dir.path(), "crashed.mcap"),
        Vec::<PathBuf>::new(),
        "the salvaged file is deleted"
    );
    let frames = ok(ok(TrackedRecording::open(&path)).frames());
    let indices: Vec<u64> = frames.iter().map(|f| f.frame_index).collect();
    assert_eq!(indices, (0..FRAMES as u64).collect::<Vec<_>>());
    python_check(&path, &expected_counts(false));
    let report = ok(evaluate_recording(&path));
    assert_eq!(report.frames_with_results, FRAMES);
}

#[test]
fn a_recorder_killed_after_a_flush_is_salvaged_by_the_next_writer_of_the_path() {
    crash_after_flush_then_resume(true, Ending::Crash);
}

#[test]
fn a_writer_abandoned_in_this_process_is_salvaged_too() {
    crash_after_flush_then_resume(false, Ending::Crash);
}

/// A recorder whose write fails (a full disk) exits with an error and drops its writer: the
/// frames it recorded stay for the restarted recorder to salvage.
#[test]
fn a_recorder_that_fails_keeps_its_file_for_the_next_writer() {
    crash_after_flush_then_resume(true, Ending::Failure);
}

#[test]
fn bad_recordings_give_errors_that_name_the_file_and_the_fault() {
    let dir = tmp();
    let run = |file: &Path| -> (bool, String) {
        let out = ok(Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
            .arg("evaluate")
            .arg(file)
            .output());
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };

    // Not an MCAP file.
    let text = dir.path().join("notes.mcap");
    ok(std::fs::write(&text, "not a recording\n"));
    let err = match evaluate_recording(&text) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a text file evaluated"),
    };
    assert!(
        err.contains("notes.mcap") && err.contains("not an MCAP file"),
        "{err}"
    );
    let (success, stderr) = run(&text);
    assert!(!success && stderr.contains("not an MCAP file"), "{stderr}");

    // Truncated: a finished session cut in half.
    let full = write_session(&dir.path().join("full.mcap"), false, false);
    let bytes = ok(std::fs::read(&full));
    let cut = dir.path().join("cut.mcap");
    ok(std::fs::write(&cut, &bytes[..bytes.len() / 2]));
    let err = match evaluate_recording(&cut) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a truncated file evaluated"),
    };
    assert!(
        err.contains("cut.mcap") && err.contains("truncated"),
        "{err}"
    );

    // A tracked session without ground truth.
    let world = new_world();
    let no_truth = dir.path().join("no_truth.mcap");
    let mut w = ok(TrackWriter::create(&no_truth, &info(&world, false)));
    ok(w.write_frame_result(&result(&world, 0)));
    ok(w.finish());
    match evaluate_recording(&no_truth) {
        Err(e @ EvaluateError::NoGroundTruth { .. }) => {
            let m = e.to_string();
            assert!(
                m.contains("no_truth.mcap") && m.contains(topics::GROUND_TRUTH_FEMORAL_POSE),
                "{m}"
            );
        }
        other => panic!("expected NoGroundTruth, got {other:?}"),
    }
    let (success, stderr) = run(&no_truth);
    assert!(!success && stderr.contains("no ground truth"), "{stderr}");

    // Ground truth but no tracking results (a synthetic session, never tracked).
    let untracked = dir.path().join("untracked.mcap");
    let mut w = ok(SessionWriter::create(&untracked));
    let truth = world.truth()[0];
    ok(w.write_pose(
        topics::GROUND_TRUTH_FEMORAL_POSE,
        1,
        "fluoroscope",
        &truth.camera_from_femoral,
    ));
    ok(w.finish());
    match evaluate_recording(&untracked) {
        Err(e @ EvaluateError::NoResults { .. }) => {
            assert!(e.to_string().contains("untracked.mcap"), "{e}")
        }
        other => panic!("expected NoResults, got {other:?}"),
    }

    // Results without a single pose.
    let no_poses = dir.path().join("no_poses.mcap");
    let mut w = ok(TrackWriter::create(&no_poses, &info(&world, false)));
    let mut r = result(&world, 0);
    for c in [&mut r.femoral, &mut r.tibial] {
        c.refined = None;
        c.conventional = None;
        c.failure = Some("lost".to_owned());
    }
    r.kinematics = None;
    r.kinematics_filtered = None;
    ok(w.write_frame_result(&r));
    ok(w.finish());
    match evaluate_recording(&no_poses) {
        Err(e @ EvaluateError::NoPoses { .. }) => {
            assert!(e.to_string().contains("no_poses.mcap"), "{e}")
        }
        other => panic!("expected NoPoses, got {other:?}"),
    }
}

/// Results are joined to their frame by capture time. A replay skips a second frame recorded
/// at the same instant as the one before, but that frame's diagnostics still share the time:
/// the poses and kinematics there belong to the first frame, and the skipped one must neither
/// take them nor be counted as tracked.
#[test]
fn a_second_frame_at_one_capture_time_takes_none_of_the_first_frames_results() {
    let dir = tmp();
    let path = dir.path().join("same_instant.mcap");
    let world = new_world();
    let mut w = ok(TrackWriter::create(&path, &info(&world, false)));
    let first = result(&world, 0);
    let truth = world.truth()[0];
    ok(w.write_ground_truth(
        0,
        first.capture_time_ns,
        &truth.camera_from_femoral,
        &truth.camera_from_tibial,
    ));
    ok(w.write_frame_result(&first));
    let mut skipped = result(&world, 0);
    skipped.frame_index = 1;
    for c in [&mut skipped.femoral, &mut skipped.tibial] {
        c.refined = None;
        c.conventional = None;
        c.failure = Some("frame skipped: the same instant as frame 0".to_owned());
    }
    skipped.kinematics = None;
    skipped.kinematics_filtered = None;
    ok(w.write_frame_result(&skipped));
    ok(w.finish());

    let frames = ok(ok(TrackedRecording::open(&path)).frames());
    assert_eq!(frames.len(), 2);
    assert_eq!(frames[0].frame_index, 0);
    assert!(frames[0].femoral.refined.is_some() && frames[0].kinematics.is_some());
    assert_eq!(frames[1].frame_index, 1);
    for c in [&frames[1].femoral, &frames[1].tibial] {
        assert!(c.refined.is_none() && c.conventional.is_none());
    }
    assert!(frames[1].kinematics.is_none() && frames[1].kinematics_filtered.is_none());
    let report = ok(evaluate_recording(&path));
    for c in &report.components {
        assert_eq!(
            (c.frames_tracked, c.frames_failed),
            (1, 1),
            "{}",
            c.component
        );
    }
    assert_eq!(report.kinematics.map(|k| k.frames), Some(1));
    // The one filtered frame is frame 0's.
    assert_eq!(report.kinematics_filtered.map(|k| k.frames), Some(1));
}

/// A result topic missing from the whole recording (here the refined femoral poses) is named
/// beside the figures, which count its frames as failed.
#[test]
fn a_missing_result_topic_is_named_in_the_evaluation() {
    let dir = tmp();
    let path = dir.path().join("no_refined_femur.mcap");
    let world = new_world();
    let mut w = ok(TrackWriter::create(&path, &info(&world, false)));
    for k in 0..2 {
        let mut r = result(&world, k);
        r.femoral.refined = None;
        // Written with the kinematics filter off.
        r.kinematics_filtered = None;
        let truth = world.truth()[k];
        ok(w.write_ground_truth(
            k as u64,
            r.capture_time_ns,
            &truth.camera_from_femoral,
            &truth.camera_from_tibial,
        ));
        ok(w.write_frame_result(&r));
    }
    ok(w.finish());
    let report = ok(evaluate_recording(&path));
    assert_eq!(
        report.notes,
        [format!(
            "the recording has no {} messages: no refined femoral results (not recorded, or none came out)",
            topics::FEMORAL_POSE
        )]
    );
    assert_eq!(report.components[0].frames_failed, 2);
    assert!(report.to_table().contains(&report.notes[0]));
    // Without a filtered channel there is no filtered table (an absent channel is not an
    // empty one).
    assert!(report.kinematics_filtered.is_none());
    assert!(!report.to_table().contains("filtered kinematics"));
}

/// A lab model's anatomical frames (of a left knee here) are kept in the recording's metadata,
/// and `evaluate` reads the truth's kinematics in them: results recorded in those frames
/// evaluate to exactly their offsets, where the models' own axes read the same poses tens of
/// degrees apart. A replay's source hands the side and the frames on.
#[test]
fn the_implant_frames_are_recorded_and_the_truth_is_evaluated_in_them() {
    let dir = tmp();
    let path = dir.path().join("frames.mcap");
    let frames = ok(ImplantFrames::parse_toml(
        "[femoral]\norigin_mm = [2, -20, 1]\nanterior = [-1, 0, 0]\nproximal = [0, 1, 0]\n\
         [tibial]\norigin_mm = [0, 3, 0]\nanterior = [-1, 0, 0]\nproximal = [0, 1, 0]\n",
    ));
    let knee = KneeJoint::new(Side::Left, &frames);
    let mut world = new_world();
    let world_info = new_world();
    let mut w = ok(TrackWriter::create(
        &path,
        &info_of_knee(&world_info, false, Side::Left, frames),
    ));
    write_frames_of_knee(&mut w, &mut world, 0..FRAMES, true, &knee);
    let path = ok(w.finish());

    let rec = ok(TrackedRecording::open(&path));
    assert_eq!(ok(rec.implant_frames()), Some(frames));
    assert_eq!(ok(rec.knee_joint()), knee);
    // A replay of the recording is given the same frames by its source.
    let source = ok(open_source(
        &CaptureConfig::Mcap {
            path: path.clone(),
            topic: topics::RAW_FRAMES.into(),
            pacing: Pacing::Asap,
        },
        &OpenOptions::default(),
    ));
    assert_eq!(source.session_context().implant_frames, Some(frames));
    assert_eq!(source.session_context().side, Some(Side::Left));
    // /tf carries each component's anatomical frame below it, for a viewer.
    let checked = python_check(&path, &[(topics::TRANSFORMS, FRAMES)]);
    let tf = &checked["topics"][topics::TRANSFORMS]["first"]["transforms"];
    let children: Vec<&str> = tf
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|t| t["child_frame_id"].as_str())
                .collect()
        })
        .unwrap_or_default();
    assert_eq!(
        children,
        [
            "femoral",
            "femoral_anatomical",
            "tibial",
            "tibial_anatomical"
        ],
        "{tf}"
    );
    let tibial_origin_m = tf[3]["translation"]["y"].as_f64();
    assert!(
        tibial_origin_m.is_some_and(|y| (y - 0.003).abs() < 1e-12),
        "{tf}"
    );
    let report = ok(evaluate_recording(&path));
    assert!(report.implant_frames_given && report.side == Side::Left);
    assert!(
        report
            .to_table()
            .contains("left knee, kinematics in the recorded implant frames")
    );
    let Some(kin) = report.kinematics else {
        panic!("no kinematics evaluation")
    };
    // The offsets in the report's units (degrees, mm).
    let expected = KneeKinematics::from_rad_mm(KINEMATICS_OFFSET).as_deg_mm();
    for (k, x) in expected.iter().enumerate() {
        close(kin.mean.to_array()[k], *x, "kinematics mean");
    }
    // The control: the same truth in the models' own axes is another knee altogether.
    let t0 = world.truth()[0];
    let own = knee_kinematics(&t0.camera_from_femoral, &t0.camera_from_tibial, Side::Left);
    let anatomical = knee.kinematics(&t0.camera_from_femoral, &t0.camera_from_tibial);
    let apart = own
        .as_rad_mm()
        .iter()
        .zip(anatomical.as_rad_mm())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(apart > 0.2, "{own:?} vs {anatomical:?}");
    // A session in the models' own frames reads back as such.
    let plain = dir.path().join("plain.mcap");
    let plain = write_session(&plain, false, false);
    assert_eq!(
        ok(ok(TrackedRecording::open(&plain)).knee_joint()),
        KneeJoint::in_model_frames(Side::Right)
    );
    assert!(!ok(evaluate_recording(&plain)).implant_frames_given);
}

/// Frame left out of [`export_writes_one_row_per_frame_with_gaps_and_failures_kept`]'s
/// session, as a live capture drops one.
const DROPPED_FRAME: usize = 3;

#[test]
fn export_writes_one_row_per_frame_with_gaps_and_failures_kept() {
    let dir = tmp();
    let path = dir.path().join("gap.mcap");
    let mut world = new_world();
    let world_info = new_world();
    let mut w = ok(TrackWriter::create(&path, &info(&world_info, false)));
    write_frames(&mut w, &mut world, 0..DROPPED_FRAME, false);
    write_frames(&mut w, &mut world, DROPPED_FRAME + 1..FRAMES, false);
    let path = ok(w.finish());
    let out_dir = dir.path().join("lab");
    let export = |force: bool| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_fluorotrack"));
        cmd.arg("export").arg(&path).arg("--out-dir").arg(&out_dir);
        if force {
            cmd.arg("--force");
        }
        ok(cmd.output())
    };
    let out = export(false);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // The pose files: row k is frame k, NOT_OPTIMIZED for the dropped frame and the failed fit.
    let world = new_world();
    for (i, file) in ["femoral.jts", "tibial.jts"].into_iter().enumerate() {
        let rows = ok(read_euler312_rows(&out_dir.join(file)));
        assert_eq!(rows.len(), FRAMES, "{file}");
        for (k, row) in rows.iter().enumerate() {
            let missing = k == DROPPED_FRAME || (i == 1 && k == FAILED_TIBIAL_FRAME);
            let Some(pose) = row else {
                assert!(missing, "{file} row {k} is NOT_OPTIMIZED");
                continue;
            };
            assert!(!missing, "{file} row {k} has a pose");
            let truth = world.truth()[k];
            let truth = [truth.camera_from_femoral, truth.camera_from_tibial][i];
            let want = offset(&truth, REFINED_T_MM[i], REFINED_R_RAD[i]);
            let dt_mm = (pose.translation.vector - want.translation.vector).norm();
            let dr_rad = pose.rotation.angle_to(&want.rotation);
            assert!(
                dt_mm < 1e-5 && dr_rad < 1e-7,
                "{file} row {k}: {dt_mm} mm, {dr_rad} rad"
            );
        }
    }

    // kinematics.csv: a row per frame, empty cells where a frame has no kinematics.
    let csv = ok(std::fs::read_to_string(out_dir.join("kinematics.csv")));
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), FRAMES + 1, "{csv}");
    let knee = KneeJoint::in_model_frames(Side::Right);
    // The file column: the frame's file name, quoted if it must be; empty where the recording
    // has no source (frame 1) or no frame.
    let file_cell = |k: usize| match k {
        1 | DROPPED_FRAME => String::new(),
        _ => format!("frame_{k:04}.tif"),
    };
    for (k, line) in lines[1..].iter().enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        assert_eq!(cells.len(), 14, "{line}");
        assert_eq!(cells[0], k.to_string(), "{line}");
        assert_eq!(cells[1], file_cell(k), "{line}");
        if k == DROPPED_FRAME || k == FAILED_TIBIAL_FRAME {
            assert!(cells[2..].iter().all(|c| c.is_empty()), "{line}");
            continue;
        }
        let truth = world.truth()[k];
        let want =
            with_offset(&knee.kinematics(&truth.camera_from_femoral, &truth.camera_from_tibial))
                .as_deg_mm();
        for (q, want) in want.iter().enumerate() {
            let got: f64 = ok(cells[2 + q].parse::<f64>());
            assert!(
                (got - want).abs() < 1e-5,
                "column {q}: {line} against {want}"
            );
        }
        let filtered_shift: f64 = ok(cells[11].parse::<f64>());
        assert!(
            (filtered_shift - (want[3] - KINEMATICS_OFFSET[3] + FILTERED_LATERAL_OFFSET_MM)).abs()
                < 1e-5,
            "{line}"
        );
    }

    // fits.csv: how each fit went, the failure's reason, the note, the missing frame named.
    let fits = ok(std::fs::read_to_string(out_dir.join("fits.csv")));
    let lines: Vec<Vec<&str>> = fits.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(lines.len(), FRAMES + 1, "{fits}");
    let header = &lines[0];
    assert!(lines.iter().all(|l| l.len() == header.len()), "{fits}");
    let col = |name: &str| match header.iter().position(|h| *h == name) {
        Some(c) => c,
        None => panic!("no column {name}: {header:?}"),
    };
    assert_eq!(
        &header[..3],
        &["frame", "file", "capture_time_ns"],
        "{fits}"
    );
    for (k, row) in lines[1..].iter().enumerate() {
        assert_eq!(row[col("file")], file_cell(k), "{row:?}");
        if k == DROPPED_FRAME {
            assert_eq!(row[col("femoral_failure")], "not in the recording");
            assert_eq!(row[col("tibial_failure")], "not in the recording");
            assert_eq!(row[col("time_s")], "");
            continue;
        }
        let rmsd: f64 = ok(row[col("femoral_rmsd_mm")].parse::<f64>());
        assert!((rmsd - (0.1 + 0.01 * k as f64)).abs() < 1e-6, "{row:?}");
        let time_s: f64 = ok(row[col("time_s")].parse::<f64>());
        let want_s = (world.capture_time_ns(k) - world.capture_time_ns(0)) as f64 * 1e-9;
        assert!((time_s - want_s).abs() < 1e-6, "{row:?}");
        assert_eq!(
            row[col("femoral_start")],
            "constant acceleration (by edge support)"
        );
        assert_eq!(row[col("femoral_failure")], "");
        let tibial_failure = row[col("tibial_failure")];
        if k == FAILED_TIBIAL_FRAME {
            assert_eq!(tibial_failure, "too few contour points (12 < 100)");
            // Its RMSD (NaN as recorded) is an empty cell, not "NaN".
            assert_eq!(row[col("tibial_rmsd_mm")], "");
        } else {
            assert_eq!(tibial_failure, "");
        }
        assert_eq!(
            row[col("note")],
            if k == 2 {
                "warm start re-initialised"
            } else {
                ""
            }
        );
    }

    // The files are there: refused without --force, naming one, replaced with it.
    let again = export(false);
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("femoral.jts exists"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert!(export(true).status.success());
}

#[test]
fn export_refuses_a_recording_without_tracking_results() {
    let dir = tmp();
    let path = dir.path().join("raw.mcap");
    let w = ok(SessionWriter::create(&path));
    ok(w.finish());
    let out = ok(Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
        .arg("export")
        .arg(&path)
        .arg("--out-dir")
        .arg(dir.path().join("lab"))
        .output());
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("raw.mcap"), "{stderr}");
    assert!(!dir.path().join("lab").exists(), "{stderr}");
}

#[test]
fn recover_finishes_a_session_whose_writer_died_and_refuses_what_it_cannot() {
    let dir = tmp();
    let path = dir.path().join("trial.mcap");
    let recover = |p: &Path| {
        ok(Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
            .arg("recover")
            .arg(p)
            .output())
    };
    // Nothing to recover yet.
    let none = recover(&path);
    assert!(!none.status.success());
    let stderr = String::from_utf8_lossy(&none.stderr);
    assert!(
        stderr.contains("trial.mcap") && stderr.contains("no temporary file"),
        "{stderr}"
    );

    // A live session whose process died after flushing frames 0–4 (frame 5 unflushed).
    crash_after_flush(&path, true, Ending::Crash);

    let out = recover(&path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("5 frames with results (frames 0–4)"),
        "{stdout}"
    );
    assert_eq!(
        temporaries(dir.path(), "trial.mcap"),
        Vec::<PathBuf>::new(),
        "the temporary file is deleted once its data is in the recording"
    );
    // A finished recording: every frame that was flushed, its metadata and attachments, the
    // official reader's checks, and the lab files.
    let rec = ok(TrackedRecording::open(&path));
    let indices: Vec<u64> = ok(rec.frames()).iter().map(|f| f.frame_index).collect();
    assert_eq!(indices, vec![0, 1, 2, 3, 4]);
    assert_eq!(ok(rec.side()), Some(Side::Right));
    let lab = ok(rec.lab_files());
    assert_eq!((lab.rows, lab.tracked), (5, [5, 4]));
    python_check(
        &path,
        &[
            (topics::DIAGNOSTICS, 5),
            (topics::FEMORAL_POSE, 5),
            (topics::TIBIAL_POSE, 4),
            (topics::IMPLANTS, 1),
        ],
    );

    // Finished now: a second recover refuses it.
    let again = recover(&path);
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("nothing to recover"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
}
