//! `fluorotrack track --images …` on a short synthetic image sequence (written by
//! `fluorotrack synth --images`): the JTS files hold one row per frame near the truth,
//! threads and processes write the same rows, an unreadable frame keeps its row as
//! `NOT_OPTIMIZED`, bad inputs are refused with an error naming the file, and a replay
//! with another config corrects a camera response the tracked session's config gave.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use fluorotrack::imaging::jointtrack::{read_euler312, read_euler312_rows};
use fluorotrack::model::Component;
use fluorotrack::pipeline::capture::CaptureConfig;
use fluorotrack::pipeline::session::{DistortionSource, PipelineConfig};
use fluorotrack::pose::Pose;
use fluorotrack::recording::track::{ResponseOrigin, TrackedRecording, recorded_response};
use fluorotrack::synthetic::world::SynthSettings;

const FRAMES: usize = 3;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_fluorotrack")
}

fn fluorotrack(dir: &Path, args: &[&str]) -> Output {
    Command::new(bin())
        .args(args)
        .env("FLUOROTRACK_RUNTIME_DIR", dir.join("runtime"))
        .env("FLUOROTRACK_CACHE_DIR", dir.join("cache"))
        .output()
        .expect("fluorotrack runs")
}

fn ok(out: Output, what: &str) -> Output {
    assert!(
        out.status.success(),
        "{what} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn failed(out: &Output, what: &str) -> String {
    assert!(!out.status.success(), "{what} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

const JTS_HEADER: &str = "JT_EULER_312\n          x_tran,          y_tran,          z_tran,                   z_rot,           x_rot,           y_rot\n";

/// A synthetic sequence, start poses a few mm / degrees from its first frame (what a manual
/// alignment gives: the values of configs/chair_rise_live.toml), and a run config for
/// synthetic 12-bit frames (the shipped one is for 8-bit lab frames) with the distortion
/// calibrated from the session's grid frame.
struct Fixture {
    dir: tempfile::TempDir,
    images: PathBuf,
}

impl Fixture {
    fn new() -> Self {
        let dir = tempfile::tempdir().expect("temp dir");
        let images = dir.path().join("seq");
        ok(
            fluorotrack(
                dir.path(),
                &[
                    "synth",
                    "--images",
                    images.to_str().unwrap(),
                    "--frames",
                    &FRAMES.to_string(),
                ],
            ),
            "synth --images",
        );
        std::fs::write(
            dir.path().join("init_fem.jts"),
            format!("{JTS_HEADER}-15.0,49.0,-842.0,-3.0,1.5,-93.0\n"),
        )
        .unwrap();
        std::fs::write(
            dir.path().join("init_tib.jts"),
            format!("{JTS_HEADER}-15.0,7.0,-842.0,-93.0,2.0,-87.0\n"),
        )
        .unwrap();
        let shipped = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/image_sequence.toml"),
        )
        .unwrap();
        let synthetic = shipped
            .replace("metal_ratio = 0.8", "")
            .replace("distortion = \"none\"", "distortion = \"grid\"");
        assert_ne!(synthetic, shipped);
        // The synthetic frames are tracked as the synthetic configs track them: at the
        // default metal ratio (they carry no display curve).
        assert!(!synthetic.contains("metal_ratio = 0.8"), "{synthetic}");
        std::fs::write(dir.path().join("synthetic.toml"), synthetic).unwrap();
        Self { dir, images }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// `export` of `recording` into the fixture's directory `dir`.
    fn export(&self, recording: &Path, dir: &str) -> Output {
        fluorotrack(
            self.dir.path(),
            &[
                "export",
                recording.to_str().unwrap(),
                "--out-dir",
                self.path(dir).to_str().unwrap(),
            ],
        )
    }

    /// `replay --in-process` of `recording` into `out`, with `extra` flags.
    fn replay(&self, recording: &Path, out: &Path, extra: &[&str]) -> Output {
        let mut args = vec![
            "replay",
            recording.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--in-process",
        ];
        args.extend_from_slice(extra);
        fluorotrack(self.dir.path(), &args)
    }

    /// `track` on `images` with the fixture's files, writing `NAME.mcap` and `NAME/`; `extra`
    /// adds flags or replaces the fixture's.
    fn track(&self, images: &Path, name: &str, extra: &[&str]) -> Output {
        let s = |p: PathBuf| p.to_str().unwrap().to_owned();
        let mut args = vec![
            "track".to_owned(),
            "--images".to_owned(),
            s(images.to_path_buf()),
            "--calibration".to_owned(),
            s(self.images.join("calibration.txt")),
            "--femoral".to_owned(),
            s(self.images.join("femoral.stl")),
            "--tibial".to_owned(),
            s(self.images.join("tibial.stl")),
            "--init-femoral".to_owned(),
            s(self.path("init_fem.jts")),
            "--init-tibial".to_owned(),
            s(self.path("init_tib.jts")),
            "--out".to_owned(),
            s(self.path(&format!("{name}.mcap"))),
            "--jts-dir".to_owned(),
            s(self.path(name)),
            "--config".to_owned(),
            s(self.path("synthetic.toml")),
        ];
        // A flag the fixture already gives takes the value in `extra` instead.
        let mut i = 0;
        while i < extra.len() {
            match args.iter().position(|a| a == extra[i]) {
                Some(at) if i + 1 < extra.len() => {
                    args[at + 1] = extra[i + 1].to_owned();
                    i += 2;
                }
                _ => {
                    args.push(extra[i].to_owned());
                    i += 1;
                }
            }
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        fluorotrack(self.dir.path(), &args)
    }

    fn truth(&self, file: &str) -> Vec<Pose> {
        read_euler312(&self.images.join(file)).expect("truth")
    }
}

fn errors(tracked: &Pose, truth: &Pose) -> (f64, f64, f64) {
    let d = tracked.translation.vector - truth.translation.vector;
    (
        d.x.hypot(d.y),
        d.z.abs(),
        tracked.rotation.angle_to(&truth.rotation).to_degrees(),
    )
}

#[test]
fn track_writes_one_row_per_frame_near_the_truth_with_threads_and_processes() {
    let f = Fixture::new();
    let out = ok(
        f.track(&f.images, "threads", &["--in-process", "--json"]),
        "track --in-process",
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("--json prints JSON");
    assert_eq!(summary["frames"], FRAMES);
    ok(f.track(&f.images, "processes", &[]), "track (processes)");

    for (file, truth, max) in [
        // (in-plane mm, depth mm, rotation °): the femoral component is tracked to the
        // synthetic figures of the README; the tibial depth is the known weak DOF.
        ("femoral.jts", "fem.jts", (0.3, 2.5, 0.5)),
        ("tibial.jts", "tib.jts", (0.5, 8.0, 2.0)),
    ] {
        let truth = f.truth(truth);
        let rows = read_euler312_rows(&f.path("threads").join(file)).expect("JTS reads back");
        assert_eq!(rows.len(), FRAMES, "{file}: one row per frame");
        let tracked: Vec<(usize, Pose)> = rows
            .iter()
            .enumerate()
            .filter_map(|(k, p)| p.map(|p| (k, p)))
            .collect();
        assert!(
            tracked.len() + 1 >= FRAMES,
            "{file}: only {} of {FRAMES} frames tracked",
            tracked.len()
        );
        for (k, p) in tracked {
            let (in_plane, depth, rot) = errors(&p, &truth[k]);
            assert!(
                in_plane < max.0 && depth < max.1 && rot < max.2,
                "{file} frame {k}: in-plane {in_plane:.3} mm, depth {depth:.3} mm, rotation {rot:.3}°"
            );
        }
        // Same frames, same stage code: processes write the same file.
        assert_eq!(
            std::fs::read_to_string(f.path("threads").join(file)).unwrap(),
            std::fs::read_to_string(f.path("processes").join(file)).unwrap(),
            "{file}: threads and processes differ"
        );
    }
    let femoral_rows = read_euler312_rows(&f.path("threads/femoral.jts")).unwrap();
    assert!(
        femoral_rows.iter().all(Option::is_some),
        "femoral lost a frame"
    );
    // kinematics.csv: a row per frame, flexion near the truth's (the synthetic folder's own
    // kinematics.csv: frame, time, then the same six columns), the same from processes.
    let csv = std::fs::read_to_string(f.path("threads/kinematics.csv")).expect("kinematics.csv");
    assert_eq!(
        csv,
        std::fs::read_to_string(f.path("processes/kinematics.csv")).unwrap(),
        "kinematics.csv: threads and processes differ"
    );
    let truth = std::fs::read_to_string(f.images.join("kinematics.csv")).expect("truth CSV");
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), FRAMES + 1, "{csv}");
    assert!(
        lines[0].starts_with("frame,file,flexion_deg,")
            && lines[0].contains("filtered_lateral_shift_mm")
    );
    for (row, truth) in lines[1..].iter().zip(truth.lines().skip(1)) {
        let cells: Vec<&str> = row.split(',').collect();
        let truth: Vec<&str> = truth.split(',').collect();
        assert_eq!(cells[0], truth[0], "{row}");
        if cells[2].is_empty() {
            continue; // a frame without both poses (at most one, as above)
        }
        let flexion: f64 = cells[2].parse().expect("flexion");
        let true_flexion: f64 = truth[2].parse().expect("true flexion");
        assert!(
            (flexion - true_flexion).abs() < 1.0,
            "{row} against {truth:?}"
        );
        // Filtered cells wherever there are per-frame ones; flexion passes through.
        assert!(cells[8..14].iter().all(|c| !c.is_empty()), "{row}");
        assert_eq!(cells[2], cells[8], "{row}");
    }
    // The lateral shift is filtered: once the filter has a rate, it differs from the frame's.
    let differs = lines[1..]
        .iter()
        .map(|r| r.split(',').collect::<Vec<_>>())
        .filter(|c| !c[5].is_empty() && c[5] != c[11])
        .count();
    assert!(
        differs > 0,
        "no filtered lateral shift differs from its frame's: {csv}"
    );
    let rec = TrackedRecording::open(&f.path("threads.mcap")).expect("recording opens");
    assert_eq!(rec.frames().unwrap().len(), FRAMES);
    // The folder's session.toml gives the camera's response, and the recording says so.
    let response = recorded_response(rec.reader())
        .unwrap()
        .expect("a recorded response");
    let camera = SynthSettings::default().xray;
    assert_eq!(
        (response.gamma, response.offset_dn, response.origin),
        (camera.gamma, camera.offset_dn, ResponseOrigin::Source)
    );
    // `export` reads the same lab files back out of the recording, file names included.
    let threads_mcap = f.path("threads.mcap");
    ok(f.export(&threads_mcap, "exported"), "export");
    for file in ["femoral.jts", "tibial.jts"] {
        assert_eq!(
            std::fs::read_to_string(f.path("exported").join(file)).unwrap(),
            std::fs::read_to_string(f.path("threads").join(file)).unwrap(),
            "{file}: exported and tracked differ"
        );
    }
    // The recording keeps each frame's file: the same kinematics.csv, file names included.
    assert_eq!(
        std::fs::read_to_string(f.path("exported/kinematics.csv")).unwrap(),
        csv,
        "kinematics.csv: exported and tracked differ"
    );
    // A replay of the recording without --config (with the settings it records) keeps the
    // frames' files too, corrects them as they were tracked (the recording keeps the
    // correction, not the bead-grid frame) and starts from the recording's first tracked
    // poses: it re-finds the tracked poses.
    let replayed = f.path("replayed.mcap");
    ok(f.replay(&threads_mcap, &replayed, &[]), "replay");
    let replay_rec = TrackedRecording::open(&replayed).expect("replay opens");
    // With the settings the recording was tracked with, not the built-in replay config's.
    let settings = replay_rec
        .reader()
        .attachment("config/run.toml")
        .unwrap()
        .expect("the replay records its settings");
    let settings = PipelineConfig::parse(&String::from_utf8(settings).unwrap(), &replayed)
        .expect("the recorded settings parse");
    assert_eq!(
        settings.tracking.recover_band_px, 15.0,
        "the built-in has 30"
    );
    assert!(matches!(settings.capture, CaptureConfig::Mcap { .. }));
    for c in [Component::Femoral, Component::Tibial] {
        let (tracked, again) = (
            rec.refined_poses(c).unwrap(),
            replay_rec.refined_poses(c).unwrap(),
        );
        assert_eq!(tracked.len(), FRAMES, "{c:?}");
        assert_eq!(again.len(), FRAMES, "{c:?}");
        // The first frame is fitted again from another start (the tibial depth, the least
        // observed, moves by ~0.5 mm); the rest follow the same contours.
        for (k, (a, b)) in tracked.iter().zip(&again).enumerate() {
            assert_eq!(a.log_time_ns, b.log_time_ns);
            let d = a.pose.inverse() * b.pose;
            let (mm, deg) = (d.translation.vector.norm(), d.rotation.angle().to_degrees());
            let (max_mm, max_deg) = if k == 0 { (1.0, 0.5) } else { (0.2, 0.2) };
            assert!(
                mm < max_mm && deg < max_deg,
                "{c:?} frame {k}: replayed {mm:.3} mm / {deg:.3}° from the tracked pose"
            );
        }
    }
    ok(
        f.export(&replayed, "replay-exported"),
        "export of the replay",
    );
    let file_column = |text: &str| -> Vec<String> {
        text.lines()
            .map(|l| l.split(',').nth(1).unwrap_or("").to_owned())
            .collect()
    };
    let replay_csv = std::fs::read_to_string(f.path("replay-exported/kinematics.csv")).unwrap();
    assert_eq!(file_column(&replay_csv), file_column(&csv), "{replay_csv}");
    assert_eq!(file_column(&csv)[1], "frame_0000.tif", "{csv}");

    // --implant-frames: the tibial origin 5 mm up its proximal axis leaves the poses alone and
    // reads 5 mm less distraction, every other column as before.
    let frames = f.path("frames.toml");
    std::fs::write(&frames, "[tibial]\norigin_mm = [0.0, 0.0, 5.0]\n").unwrap();
    let (ref_fem, ref_tib) = (f.images.join("fem.jts"), f.images.join("tib.jts"));
    let out = ok(
        f.track(
            &f.images,
            "framed",
            &[
                "--in-process",
                "--json",
                "--implant-frames",
                frames.to_str().unwrap(),
                "--reference-femoral",
                ref_fem.to_str().unwrap(),
                "--reference-tibial",
                ref_tib.to_str().unwrap(),
            ],
        ),
        "track --implant-frames",
    );
    // The references' kinematics are read in the same frames: the 5 mm do not show as error.
    let summary: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("--json prints JSON");
    let vs = &summary["kinematics_vs_reference"];
    assert!(
        vs["frames_compared"].as_u64().unwrap_or(0) + 1 >= FRAMES as u64,
        "{vs}"
    );
    let (flexion, distraction) = (&vs["quantities"][0], &vs["quantities"][5]);
    assert_eq!(
        (
            flexion["quantity"].as_str(),
            distraction["quantity"].as_str()
        ),
        (Some("flexion_deg"), Some("distraction_mm"))
    );
    let (flexion_rmse, distraction_mean) = (flexion["rmse"].as_f64(), distraction["mean"].as_f64());
    assert!(flexion_rmse.is_some_and(|r| r < 1.0), "{vs}");
    assert!(distraction_mean.is_some_and(|m| m.abs() < 2.0), "{vs}");
    for file in ["femoral.jts", "tibial.jts"] {
        assert_eq!(
            std::fs::read_to_string(f.path("framed").join(file)).unwrap(),
            std::fs::read_to_string(f.path("threads").join(file)).unwrap(),
            "{file}: the implant frames changed the poses"
        );
    }
    let framed = std::fs::read_to_string(f.path("framed/kinematics.csv")).unwrap();
    assert_eq!(framed.lines().count(), lines.len(), "{framed}");
    for (row, plain) in framed.lines().skip(1).zip(lines[1..].iter()) {
        let cells: Vec<&str> = row.split(',').collect();
        let plain: Vec<&str> = plain.split(',').collect();
        for (col, (a, b)) in cells.iter().zip(&plain).enumerate().skip(2) {
            if b.is_empty() {
                assert!(a.is_empty(), "{row}");
                continue;
            }
            let (a, b): (f64, f64) = (a.parse().unwrap(), b.parse().unwrap());
            // Columns 7 and 13: distraction and filtered distraction.
            let want = if col == 7 || col == 13 { b - 5.0 } else { b };
            assert!(
                (a - want).abs() < 1e-5,
                "column {col}: {row} against {plain:?}"
            );
        }
    }
    assert_eq!(
        TrackedRecording::open(&f.path("framed.mcap"))
            .and_then(|r| r.implant_frames())
            .ok()
            .flatten()
            .map(|fr| fr.tibial.model_from_anatomical().translation.vector.z),
        Some(5.0)
    );
}

#[test]
fn a_response_the_config_gave_is_corrected_by_a_replay_with_another_config() {
    let f = Fixture::new();
    // Without the folder's session.toml the camera response is the config's, and the
    // synthetic config gives none: the detector's default, not the camera's square root.
    std::fs::remove_file(f.images.join("session.toml")).unwrap();
    ok(f.track(&f.images, "default", &["--in-process"]), "track");
    let tracked_mcap = f.path("default.mcap");
    let tracked = TrackedRecording::open(&tracked_mcap).expect("recording opens");
    let response = recorded_response(tracked.reader())
        .unwrap()
        .expect("a recorded response");
    let camera = SynthSettings::default().xray;
    assert_eq!(response.origin, ResponseOrigin::Config);
    assert_ne!(response.gamma, camera.gamma);

    // A replay whose config gives the camera's response re-tracks with it.
    let shipped =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/replay.toml"))
            .unwrap();
    let config = f.path("corrected.toml");
    std::fs::write(
        &config,
        format!(
            "{shipped}\n[detector]\nresponse_gamma = {}\noffset_dn = {}\n",
            camera.gamma, camera.offset_dn
        ),
    )
    .unwrap();
    let corrected = f.path("corrected.mcap");
    let out = ok(
        f.replay(
            &tracked_mcap,
            &corrected,
            &["--config", config.to_str().unwrap()],
        ),
        "replay --config",
    );
    // And says that it replaces the response the recorded config gave.
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(
        log.contains("replaces the one the recorded session's config gave"),
        "{log}"
    );
    let replayed = TrackedRecording::open(&corrected).expect("replay opens");
    let again = recorded_response(replayed.reader())
        .unwrap()
        .expect("a recorded response");
    assert_eq!(
        (again.gamma, again.offset_dn, again.origin),
        (camera.gamma, camera.offset_dn, ResponseOrigin::Config)
    );
    // With the right response the tibial depth, the DOF it skews most, is found again.
    let truth = f.truth("tib.jts");
    let (before, after) = (
        tracked.refined_poses(Component::Tibial).unwrap(),
        replayed.refined_poses(Component::Tibial).unwrap(),
    );
    assert_eq!(after.len(), FRAMES);
    for (k, (b, a)) in before.iter().zip(&after).enumerate() {
        let (in_plane, depth, rot) = errors(&a.pose, &truth[k]);
        assert!(
            in_plane < 0.3 && depth < 2.0 && rot < 1.0,
            "frame {k}: replayed in-plane {in_plane:.3} mm, depth {depth:.3} mm, rotation {rot:.3}° (tracked: depth {:.3} mm)",
            errors(&b.pose, &truth[k]).1
        );
    }
}

#[test]
fn unreadable_frames_are_refused_or_kept_as_not_optimized_rows() {
    let f = Fixture::new();
    // The middle frame of the session is damaged (frames.csv still lists it).
    let broken = f.images.join("frame_0001.tif");
    std::fs::write(&broken, b"II*\0 not really a TIFF").unwrap();
    let err = failed(&f.track(&f.images, "refused", &["--in-process"]), "track");
    assert!(
        err.contains("frame_0001.tif") && err.contains("--skip-unreadable"),
        "{err}"
    );
    assert!(!f.path("refused.mcap").exists());
    assert!(!f.path("refused").exists());

    ok(
        f.track(&f.images, "skipped", &["--in-process", "--skip-unreadable"]),
        "track --skip-unreadable",
    );
    let rows = read_euler312_rows(&f.path("skipped/femoral.jts")).unwrap();
    assert_eq!(rows.len(), FRAMES, "the damaged frame keeps its row");
    assert!(rows[0].is_some());
    assert!(rows[1].is_none(), "the damaged frame has no pose");
    let text = std::fs::read_to_string(f.path("skipped/tibial.jts")).unwrap();
    assert!(
        text.lines()
            .nth(3)
            .unwrap()
            .trim_start()
            .starts_with("NOT_OPTIMIZED,"),
        "{text}"
    );
    let csv = std::fs::read_to_string(f.path("skipped/kinematics.csv")).unwrap();
    let frame1 = csv.lines().nth(2).unwrap();
    assert_eq!(frame1, "1,frame_0001.tif,,,,,,,,,,,,", "{csv}");
}

#[test]
fn bad_inputs_are_refused_with_an_error_naming_the_file() {
    let f = Fixture::new();
    // A calibration for frames of another size.
    let small = f.path("calibration_512.toml");
    std::fs::write(
        &small,
        "[fluoroscope]\nprincipal_distance_mm = 1050.0\nprincipal_offset_x_mm = 0.0\n\
         principal_offset_y_mm = 0.0\npixel_pitch_mm = 0.6\nwidth_px = 512\nheight_px = 512\n",
    )
    .unwrap();
    let err = failed(
        &f.track(
            &f.images,
            "size",
            &["--in-process", "--calibration", small.to_str().unwrap()],
        ),
        "track with a 512² calibration",
    );
    assert!(
        err.contains("calibration_512.toml")
            && err.contains("512×512")
            && err.contains("1024×1024"),
        "{err}"
    );
    // A model that is not there.
    let err = failed(
        &f.track(
            &f.images,
            "nostl",
            &["--in-process", "--femoral", "/nonexistent/fem.stl"],
        ),
        "track without the femoral STL",
    );
    assert!(err.contains("/nonexistent/fem.stl"), "{err}");
    // A folder without frames.
    let empty = f.path("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = failed(&f.track(&empty, "empty", &["--in-process"]), "empty folder");
    assert!(err.contains("empty") && err.contains("no frames"), "{err}");
    // Implant frames whose axes are not perpendicular.
    let skewed = f.path("skewed_frames.toml");
    std::fs::write(&skewed, "[femoral]\nanterior = [0, 1, 1]\n").unwrap();
    let err = failed(
        &f.track(
            &f.images,
            "skewed",
            &["--in-process", "--implant-frames", skewed.to_str().unwrap()],
        ),
        "track with skewed implant frames",
    );
    assert!(
        err.contains("skewed_frames.toml") && err.contains("perpendicular"),
        "{err}"
    );
    // Existing outputs are kept unless --force.
    let dir = f.path("existing");
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(dir.join("tibial.jts"), "keep me").unwrap();
    let err = failed(
        &f.track(&f.images, "existing", &["--in-process"]),
        "existing",
    );
    assert!(
        err.contains("tibial.jts") && err.contains("--force"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("tibial.jts")).unwrap(),
        "keep me"
    );
}

#[test]
fn the_image_sequence_config_loads_as_the_lab_case() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/image_sequence.toml");
    let config = PipelineConfig::load(&path).expect("configs/image_sequence.toml loads");
    assert!(matches!(config.capture, CaptureConfig::Images { .. }));
    // Lab frames are stored corrected; start poses come from the pose files, not the config.
    assert_eq!(config.distortion, DistortionSource::None);
    assert!(config.initial.femoral.is_none() && config.initial.femoral_jts.is_none());
    // Replayed with back-pressure: no frame waits less than its poses need.
    assert!(config.tracking.result_timeout_ms >= 60_000);
    assert!(config.tracking.stall_timeout_ms >= 60_000);
    assert!((config.detector.metal_ratio - 0.8).abs() < 1e-12);
    // Real frames are guided by the predictions, as by default.
    assert!((config.detector.guided_px - 2.0).abs() < 1e-12);
    assert_eq!(
        fluorotrack::contours::detect::DetectorParams::default().guided_px,
        config.detector.guided_px
    );
}
