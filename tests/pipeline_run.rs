//! The streaming tracker end to end on a short synthetic stream: threads over crossbeam and
//! processes over iceoryx2 give a valid recording the official Python reader opens, and a
//! replay of one recording twice gives bit-identical poses.

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;

use fluorotrack::kinematics::{KinematicsFilter, KinematicsFilterParams};
use fluorotrack::model::Component;
use fluorotrack::recording::track::TrackedRecording;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_fluorotrack")
}

/// Timeouts long enough for any machine, and the model outlines recorded.
const CONFIG_REST: &str = r#"
[tracking]
result_timeout_ms = 600000
stall_timeout_ms = 600000
[recording]
outlines = true
"#;

fn run(dir: &Path, args: &[&str]) -> std::process::Output {
    let out = Command::new(bin())
        .args(args)
        .env(
            "RUST_LOG",
            "warn,fluorotrack::pipeline::stages::recorder=info",
        )
        .env("FLUOROTRACK_RUNTIME_DIR", dir.join("runtime"))
        .env("FLUOROTRACK_CACHE_DIR", dir.join("cache"))
        .output()
        .expect("fluorotrack runs");
    assert!(
        out.status.success(),
        "fluorotrack {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Replays `input` into `out` with the test config, through the processes.
fn replay(dir: &Path, input: &Path, out: &Path, config: &Path) {
    run(
        dir,
        &[
            "replay",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
        ],
    );
}

fn poses(file: &Path) -> Vec<(u64, [f64; 7])> {
    let rec = TrackedRecording::open(file).expect("recording opens");
    let mut v = Vec::new();
    for c in [Component::Femoral, Component::Tibial] {
        for p in rec.refined_poses(c).expect("poses") {
            let t = p.pose.translation.vector;
            let q = p.pose.rotation.coords;
            v.push((p.log_time_ns, [t.x, t.y, t.z, q.x, q.y, q.z, q.w]));
        }
    }
    v
}

fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("temp dir");
    let config = dir.path().join("run.toml");
    let text = support::unpaced_synthetic_config(4, CONFIG_REST);
    std::fs::write(&config, text).expect("config written");
    (dir, config)
}

#[test]
fn threads_and_processes_track_a_short_stream_into_a_valid_recording() {
    let (dir, config) = setup();
    let threads = dir.path().join("threads.mcap");
    let processes = dir.path().join("processes.mcap");
    let c = config.to_str().unwrap();
    let summaries = [
        run(
            dir.path(),
            &[
                "run",
                "--config",
                c,
                "--out",
                threads.to_str().unwrap(),
                "--in-process",
                "--json",
            ],
        ),
        run(
            dir.path(),
            &[
                "run",
                "--config",
                c,
                "--out",
                processes.to_str().unwrap(),
                "--json",
            ],
        ),
    ];
    // The recorder's progress reached the command (the bar, and the time to the first
    // frame recorded) in both transports, and so did its log: in processes through the
    // supervisor, which passes each stage's lines on above its bar, to the last line.
    for out in &summaries {
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("recording finished"), "{stderr}");
        let summary: serde_json::Value =
            serde_json::from_slice(&out.stdout).expect("one JSON object on stdout");
        let t = &summary["throughput"];
        assert_eq!(t["frames"], 4, "{t}");
        // Times from the recorder's stamps: the first frame's, and a rate over the others.
        let first = t["first_frame_s"].as_f64().unwrap_or(-1.0);
        let seconds = t["seconds"].as_f64().unwrap_or(0.0);
        assert!(first > 0.0 && first < seconds, "{t}");
        let streaming = t["streaming_fps"].as_f64().unwrap_or(0.0);
        assert!(streaming > 0.0 && streaming.is_finite(), "{t}");
    }
    for f in [&threads, &processes] {
        support::official_reader(f, &[("/fluoro/raw", 4), ("/diagnostics", 4)]);
        let rec = TrackedRecording::open(f).unwrap();
        let frames = rec.frames().unwrap();
        assert_eq!(frames.len(), 4, "{}", f.display());
        // Where each start came from is recorded: the configured pose searched for on the
        // first frame, the first frame's pose confirmed on the second, the confirmed pose on
        // the third (no velocity across the confirmation), then the motion model.
        let starts: Vec<Option<&str>> = frames.iter().map(|r| r.femoral.start.as_deref()).collect();
        assert_eq!(starts[0], Some("configured pose, re-centred"), "{starts:?}");
        assert_eq!(starts[1], Some("first pose, confirmed"), "{starts:?}");
        assert!(
            starts[2].is_some_and(|s| s.starts_with("last pose")),
            "{starts:?}"
        );
        assert!(
            starts[3]
                .is_some_and(|s| s.contains("constant velocity") || s.contains("by edge support")),
            "{starts:?}"
        );
        // The femoral component is tracked on every frame of the short stream.
        assert_eq!(rec.refined_poses(Component::Femoral).unwrap().len(), 4);
        // `/kinematics/filtered` is the default filter run over `/kinematics`, frame by frame
        // (the recorded degrees give back the radians to ~1e-15).
        let measured = rec.kinematics().unwrap();
        let filtered = rec.kinematics_filtered().unwrap();
        assert!(!measured.is_empty());
        assert_eq!(measured.len(), filtered.len(), "{}", f.display());
        let mut filter = KinematicsFilter::new(&KinematicsFilterParams::default());
        for ((k, t, m), (kf, tf, got)) in measured.iter().zip(&filtered) {
            assert_eq!((k, t), (kf, tf));
            let want = filter.update(*t, m).as_rad_mm();
            for (w, g) in want.iter().zip(got.as_rad_mm()) {
                assert!((w - g).abs() < 1e-9, "frame {k}: {want:?} against {got:?}");
            }
        }
    }
    // Same inputs, same stage code: threads and processes agree exactly.
    assert_eq!(poses(&threads), poses(&processes));
    // A replay without --config re-tracks with the settings the run recorded (its detector's
    // response, its distortion correction, its start poses): the run's poses again, exactly.
    let replayed = dir.path().join("replayed.mcap");
    run(
        dir.path(),
        &[
            "replay",
            threads.to_str().unwrap(),
            "--out",
            replayed.to_str().unwrap(),
        ],
    );
    assert_eq!(poses(&replayed), poses(&threads));
    // Nothing of the session is left in shared memory or the runtime directory.
    let runtime = dir.path().join("runtime");
    let left: Vec<_> = std::fs::read_dir(&runtime)
        .map(|r| r.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn replaying_a_recording_twice_gives_bit_identical_poses() {
    let (dir, config) = setup();
    let input = Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/sample_chair_rise.mcap");
    let a = dir.path().join("a.mcap");
    let b = dir.path().join("b.mcap");
    for out in [&a, &b] {
        replay(dir.path(), &input, out, &config);
    }
    let (pa, pb) = (poses(&a), poses(&b));
    assert!(!pa.is_empty());
    assert_eq!(pa, pb);
}

/// A 2-frame synthetic recording in `dir`.
fn two_frame_recording(dir: &Path) -> PathBuf {
    let input = dir.join("two.mcap");
    run(
        dir,
        &["synth", "--frames", "2", "--out", input.to_str().unwrap()],
    );
    input
}

#[test]
fn replaying_a_very_short_recording_loses_no_frame() {
    // A 2-frame replay is over before the recorder has read its first frame: the capture
    // must keep its frames deliverable until the recorder has finished (it used to exit,
    // and about one run in three the recorder never saw the frames and waited 20 s).
    let (dir, config) = setup();
    let input = two_frame_recording(dir.path());
    for k in 0..5 {
        let out = dir.path().join(format!("replay{k}.mcap"));
        replay(dir.path(), &input, &out, &config);
        let rec = TrackedRecording::open(&out).expect("recording opens");
        assert_eq!(rec.frames().unwrap().len(), 2, "run {k}: frames recorded");
        assert_eq!(
            rec.refined_poses(Component::Femoral).unwrap().len(),
            2,
            "run {k}: femoral poses"
        );
    }
}

#[test]
fn replay_without_a_config_uses_the_recorded_or_built_in_settings_outside_the_checkout() {
    // Without --config, a recording never tracked replays with the built-in copy of
    // configs/replay.toml, wherever it runs (here a directory without configs/), and a
    // tracked one with the settings it records.
    let (dir, _) = setup();
    let input = two_frame_recording(dir.path());
    assert!(!dir.path().join("configs").exists());
    let replay_default = |input: &Path, out: &str| {
        let run = Command::new(bin())
            .arg("replay")
            .arg(input)
            .args(["--out", out])
            .current_dir(dir.path())
            .env(
                "RUST_LOG",
                "warn,fluorotrack::pipeline::session=info,fluorotrack::cli::run=info",
            )
            .env("FLUOROTRACK_RUNTIME_DIR", dir.path().join("runtime"))
            .env("FLUOROTRACK_CACHE_DIR", dir.path().join("cache"))
            .output()
            .unwrap();
        let log = String::from_utf8_lossy(&run.stderr).into_owned();
        assert!(run.status.success(), "{log}");
        let rec = TrackedRecording::open(&dir.path().join(out)).expect("recording opens");
        assert_eq!(rec.refined_poses(Component::Femoral).unwrap().len(), 2);
        log
    };
    // A recording never tracked starts from the config's poses (the synthetic chair rise's
    // start); a tracked one, this replay, from its own first tracked poses.
    let log = replay_default(&input, "replayed.mcap");
    assert!(
        log.contains("the femoral start pose from [initial.femoral]"),
        "{log}"
    );
    let log = replay_default(&dir.path().join("replayed.mcap"), "again.mcap");
    assert!(log.contains("replaying with the settings"), "{log}");
    // A replay keeps the correction, not the bead-grid frame: corrected as it was tracked.
    assert!(log.contains("corrected as when it was tracked"), "{log}");
    let first_tracked = format!(
        "{}: its first tracked pose",
        dir.path().join("replayed.mcap").display()
    );
    for c in ["femoral", "tibial"] {
        assert!(
            log.contains(&format!("the {c} start pose from {first_tracked}")),
            "{log}"
        );
    }
    // A config named but missing is an error that names it, not the default.
    let missing = Command::new(bin())
        .args([
            "replay",
            "two.mcap",
            "--out",
            "missing.mcap",
            "--config",
            "mine.toml",
        ])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("mine.toml"));
}

#[test]
fn bad_configs_and_busy_outputs_are_refused_with_the_reason() {
    let (dir, config) = setup();
    // A directory as the recording: refused before any stage starts (it used to run the
    // whole session, then fail to rename the file into place, and wait out the timeouts).
    let out_dir = dir.path().join("recordings");
    std::fs::create_dir(&out_dir).unwrap();
    for mode in [&["--in-process"][..], &[]] {
        let started = std::time::Instant::now();
        let out = Command::new(bin())
            .args([
                "run",
                "--config",
                config.to_str().unwrap(),
                "--force",
                "--out",
            ])
            .arg(&out_dir)
            .args(mode)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{mode:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("recordings") && err.contains("is a directory"),
            "{err}"
        );
        assert!(
            started.elapsed().as_secs() < 30,
            "{mode:?}: {:?}",
            started.elapsed()
        );
    }
    // An unknown key, and a value out of range that parses: each refused with the file and
    // the setting.
    for (name, text, setting) in [
        (
            "bad.toml",
            "[capture]\nadapter = \"synthetic\"\nframs = 3\n",
            "frams",
        ),
        (
            "range.toml",
            "[capture]\nadapter = \"synthetic\"\nframes = 3\n[tracking]\nmirror_restart_deg = -2.0\n",
            "mirror_restart_deg",
        ),
        (
            "gain.toml",
            "[capture]\nadapter = \"synthetic\"\nframes = 3\n[tracking]\nmirror_prior_gain_mm = -1.0\n",
            "mirror_prior_gain_mm",
        ),
        (
            "filter.toml",
            "[capture]\nadapter = \"synthetic\"\nframes = 3\n[kinematics_filter.lateral_shift_mm]\nmeasurement_sd = 0.5\nacceleration_sd = -10.0\n",
            "lateral_shift_mm.acceleration_sd",
        ),
    ] {
        let config = dir.path().join(name);
        std::fs::write(&config, text).unwrap();
        let out = Command::new(bin())
            .args(["run", "--config", config.to_str().unwrap(), "--out"])
            .arg(dir.path().join("x.mcap"))
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(name) && err.contains(setting), "{err}");
    }
    let missing = Command::new(bin())
        .args(["replay", "/nonexistent/in.mcap", "--out"])
        .arg(dir.path().join("y.mcap"))
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/in.mcap"));
}

#[test]
fn the_default_configs_start_near_the_synthetic_first_frame() {
    use fluorotrack::pipeline::session::PipelineConfig;
    use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};
    let world = SyntheticWorld::new(SynthSettings::default()).unwrap();
    let truth = world.truth()[0];
    for name in [
        "configs/chair_rise_live.toml",
        "configs/chair_rise_cycles.toml",
        "configs/replay.toml",
    ] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(name);
        let config = PipelineConfig::load(&path).unwrap();
        for (spec, t) in [
            (config.initial.femoral, truth.camera_from_femoral),
            (config.initial.tibial, truth.camera_from_tibial),
        ] {
            let start = spec.expect("the default configs give start poses").pose();
            let dt = (start.translation.vector - t.translation.vector).norm();
            let da = start.rotation.angle_to(&t.rotation).to_degrees();
            // A manual alignment's accuracy: a few mm / degrees, never the truth itself.
            assert!(
                dt < 4.0 && da < 4.0 && (dt > 0.5 || da > 0.5),
                "{name}: {dt} mm, {da}°"
            );
        }
    }
}
