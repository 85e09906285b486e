//! `fluorotrack synth` end to end: the recording and the image sequence it writes hold exactly
//! the frames and truth of the synthetic world, open with our reader and the official Python
//! MCAP reader, and bad options end in a clear error with nothing left behind.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use fluorotrack::imaging::Fluoroscope;
use fluorotrack::imaging::jointtrack::{read_calibration, read_euler312};
use fluorotrack::model::Component;
use fluorotrack::recording::{RecordedSession, names, topics};
use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};

fn fluorotrack(args: &[&str], dir: &Path) -> Output {
    match Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
        .args(args)
        .current_dir(dir)
        .output()
    {
        Ok(out) => out,
        Err(e) => panic!("cannot run fluorotrack: {e}"),
    }
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn tmp() -> tempfile::TempDir {
    match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => panic!("no temporary directory: {e}"),
    }
}

/// Names of everything in `dir` (to prove nothing was left behind).
fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn max_pose_difference_mm(a: &nalgebra::Isometry3<f64>, b: &nalgebra::Isometry3<f64>) -> f64 {
    let d = a.inverse() * b;
    // Translation plus the rotation angle as arc length at 100 mm.
    d.translation.vector.norm() + 100.0 * d.rotation.angle()
}

#[test]
fn recording_and_image_sequence_hold_the_world_exactly() {
    let dir = tmp();
    let out = fluorotrack(
        &[
            "synth",
            "--out",
            "s.mcap",
            "--images",
            "seq",
            "--image-format",
            "png",
            "--frames",
            "3",
            "--seed",
            "4",
        ],
        dir.path(),
    );
    assert!(out.status.success(), "synth failed: {}", stderr(&out));

    let settings = SynthSettings {
        frames: 3,
        seed: 4,
        ..SynthSettings::default()
    };
    let mut world = match SyntheticWorld::new(settings) {
        Ok(w) => w,
        Err(e) => panic!("{e}"),
    };
    let session = match RecordedSession::open_default(&dir.path().join("s.mcap")) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    assert_eq!(session.frame_count(), 3);

    // Frames: bit-identical to a fresh render, in order, stamped with the capture times.
    let frames: Vec<_> = match session.frames() {
        Ok(it) => it.map(|f| f.map_err(|e| e.to_string())).collect(),
        Err(e) => panic!("{e}"),
    };
    for (k, f) in frames.iter().enumerate() {
        let f = match f {
            Ok(f) => f,
            Err(e) => panic!("frame {k}: {e}"),
        };
        let fresh = match world.render_frame(k) {
            Ok(x) => x,
            Err(e) => panic!("{e}"),
        };
        assert_eq!(f.frame.bits, 12);
        assert!(f.frame == fresh, "frame {k} differs from a fresh render");
        assert_eq!(f.log_time_ns, world.capture_time_ns(k));
        // The same frame in the image sequence, 16-bit PNG with the 12-bit values unscaled.
        let png = match image::open(dir.path().join(format!("seq/frame_{k:04}.png"))) {
            Ok(i) => i.into_luma16(),
            Err(e) => panic!("frame_{k:04}.png: {e}"),
        };
        assert_eq!(png.as_raw(), &fresh.pixels, "frame_{k:04}.png differs");
    }

    // Ground truth, calibration, distortion and models travel with the recording.
    for (component, truth) in [
        (
            Component::Femoral,
            world
                .truth()
                .iter()
                .map(|t| t.camera_from_femoral)
                .collect::<Vec<_>>(),
        ),
        (
            Component::Tibial,
            world.truth().iter().map(|t| t.camera_from_tibial).collect(),
        ),
    ] {
        let recorded = match session.ground_truth(component) {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        assert_eq!(recorded.len(), 3);
        for (r, t) in recorded.iter().zip(&truth) {
            assert!(max_pose_difference_mm(&r.pose, t) < 1e-9);
        }
        let jts = dir.path().join(if component == Component::Femoral {
            "seq/fem.jts"
        } else {
            "seq/tib.jts"
        });
        let from_file = match read_euler312(&jts) {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        for (r, t) in from_file.iter().zip(&truth) {
            // JT_EULER_312 keeps six decimals of mm and degrees.
            assert!(max_pose_difference_mm(r, t) < 1e-3);
        }
        let mesh = match session.implant(component) {
            Ok(Some(m)) => m,
            other => panic!("no {component:?} model: {other:?}"),
        };
        let built_in = match component {
            Component::Femoral => world.femoral_mesh(),
            Component::Tibial => world.tibial_mesh(),
        };
        assert_eq!(mesh.triangles.len(), built_in.triangles.len());
    }
    match session.calibration() {
        Ok(Some(c)) => assert_eq!(c, Fluoroscope::paper_simulation()),
        other => panic!("no calibration: {other:?}"),
    }
    match read_calibration(&dir.path().join("seq/calibration.txt"), (1024, 1024)) {
        Ok(c) => assert_eq!(c, Fluoroscope::paper_simulation()),
        Err(e) => panic!("{e}"),
    }
    match session.distortion() {
        Ok(Some(d)) => {
            assert!(d.applied);
            assert_eq!(&d.model, world.renderer().distortion());
        }
        other => panic!("no distortion model: {other:?}"),
    }
    for name in [
        names::BEAD_GRID_TRUTH_ATTACHMENT,
        names::CAGE_TRUTH_ATTACHMENT,
    ] {
        match session.reader().attachment(name) {
            Ok(Some(bytes)) => {
                let v: serde_json::Value = match serde_json::from_slice(&bytes) {
                    Ok(v) => v,
                    Err(e) => panic!("{name}: {e}"),
                };
                assert!(
                    v["beads"].as_array().is_some_and(|b| b.len() > 100),
                    "{name}"
                );
            }
            other => panic!("{name}: {other:?}"),
        }
    }

    // The official Python reader: CRCs, every message decoded against its schema, counts.
    support::official_reader(
        &dir.path().join("s.mcap"),
        &[
            (topics::RAW_FRAMES, 3),
            (topics::GROUND_TRUTH_FEMORAL_POSE, 3),
            (topics::GROUND_TRUTH_TIBIAL_POSE, 3),
            (topics::CALIBRATION_BEAD_GRID, 1),
            (topics::CALIBRATION_CAGE, 1),
        ],
    );
}

#[test]
fn the_shipped_sample_is_what_the_code_renders() {
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/sample_chair_rise.mcap");
    let session = match RecordedSession::open_default(&sample) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    let settings_toml = match session.reader().attachment(names::SETTINGS_ATTACHMENT) {
        Ok(Some(b)) => String::from_utf8_lossy(&b).into_owned(),
        other => panic!("no settings attachment: {other:?}"),
    };
    let settings: SynthSettings = match toml::from_str(&settings_toml) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    let mut world = match SyntheticWorld::new(settings) {
        Ok(w) => w,
        Err(e) => panic!("{e}"),
    };
    let frames = match session.frames() {
        Ok(f) => f,
        Err(e) => panic!("{e}"),
    };
    let mut n = 0;
    for (k, f) in frames.enumerate() {
        let f = match f {
            Ok(f) => f,
            Err(e) => panic!("{e}"),
        };
        let fresh = match world.render_frame(k) {
            Ok(x) => x,
            Err(e) => panic!("{e}"),
        };
        assert!(
            f.frame == fresh,
            "frame {k} of {} is not what the renderer makes now; regenerate it with the \
             command in recordings/README.md",
            sample.display()
        );
        n += 1;
    }
    assert_eq!(n, world.truth().len());
}

#[test]
fn bad_options_fail_clearly_and_leave_nothing() {
    let dir = tmp();
    let cases: &[(&[&str], &str)] = &[
        (&["synth", "--out", "a.mcap", "--fps", "-7.5"], "frame rate"),
        (&["synth", "--out", "a.mcap", "--fps", "fast"], "fast"),
        (
            &["synth", "--out", "a.mcap", "--distortion", "maybe"],
            "maybe",
        ),
        (&["synth", "--out", "a.mcap", "--dose", "0"], "dose"),
        (&["synth", "--out", "a.mcap", "--frames", "0"], "frames"),
        (&["synth"], "nothing to write"),
        (
            &["synth", "--out", "no/such/dir/a.mcap", "--frames", "1"],
            "no/such/dir",
        ),
        (
            &["synth", "--out", "a.mcap", "--config", "missing.toml"],
            "missing.toml",
        ),
    ];
    for (args, needle) in cases {
        let out = fluorotrack(args, dir.path());
        let err = stderr(&out);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(
            err.contains(needle),
            "{args:?}: stderr does not mention {needle:?}:\n{err}"
        );
        assert!(!err.contains("panicked"), "{args:?} panicked:\n{err}");
        assert!(
            entries(dir.path()).is_empty(),
            "{args:?} left {:?}",
            entries(dir.path())
        );
    }

    // A knee so close to the focus that it is magnified out of the field: refused up front.
    let config = dir.path().join("close.toml");
    if let Err(e) = std::fs::write(&config, "[chair_rise]\nknee_distance_mm = 300.0\n") {
        panic!("{e}");
    }
    let out = fluorotrack(
        &[
            "synth",
            "--out",
            "a.mcap",
            "--images",
            "seq",
            "--config",
            "close.toml",
        ],
        dir.path(),
    );
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("does not fit in the field of view"), "{err}");
    assert!(err.contains("frame 0"), "the frame is not named: {err}");
    assert_eq!(entries(dir.path()), vec!["close.toml".to_string()]);

    // An existing output is not overwritten without --force.
    let existing: PathBuf = dir.path().join("a.mcap");
    if let Err(e) = std::fs::write(&existing, b"keep me") {
        panic!("{e}");
    }
    let out = fluorotrack(&["synth", "--out", "a.mcap", "--frames", "1"], dir.path());
    assert!(!out.status.success());
    assert!(stderr(&out).contains("already exists"), "{}", stderr(&out));
    assert_eq!(
        std::fs::read(&existing).ok().as_deref(),
        Some(&b"keep me"[..])
    );
}

#[test]
fn force_replaces_only_what_is_a_session() {
    let dir = tmp();
    let run = |args: &[&str]| fluorotrack(args, dir.path());
    // A first session of 3 frames, then 1 frame over it with --force: no stale frames.
    let out = run(&["synth", "--images", "seq", "--frames", "3", "--no-anatomy"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = run(&[
        "synth",
        "--images",
        "seq",
        "--frames",
        "1",
        "--no-anatomy",
        "--force",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let frames: Vec<String> = entries(&dir.path().join("seq"))
        .into_iter()
        .filter(|n| n.starts_with("frame_"))
        .collect();
    assert_eq!(frames, vec!["frame_0000.tif".to_string()]);
    assert_eq!(
        entries(dir.path()),
        vec!["seq".to_string()],
        "temporary directories left"
    );

    // Never the working directory itself, nor a directory that holds something else.
    let keep = dir.path().join("notes");
    if let Err(e) = std::fs::create_dir(&keep).and_then(|_| std::fs::write(keep.join("a.txt"), "x"))
    {
        panic!("{e}");
    }
    for target in [".", "notes"] {
        let out = run(&["synth", "--images", target, "--frames", "1", "--force"]);
        assert!(!out.status.success(), "--images {target} --force succeeded");
        assert!(!stderr(&out).contains("panicked"));
    }
    assert!(keep.join("a.txt").is_file());
    assert!(dir.path().join("seq/frame_0000.tif").is_file());
}
