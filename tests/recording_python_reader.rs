//! Cross-check with the official Python MCAP reader: a session we write must pass its CRC
//! validation, decode message by message against the embedded protobuf schemas, and carry the
//! values we meant (pixel bytes, poses in metres, metadata, attachments).
//!
//! Needs `python3` with `mcap` and `mcap-protobuf-support` (`.ci/run` installs them). This test
//! fails, never skips, when they are missing: a silently skipped cross-check checks nothing.

mod support;

use std::collections::BTreeMap;

use fluorotrack::pose::pose_from_euler312;
use fluorotrack::recording::{GrayFrame, SessionWriter, topics};
use nalgebra::Vector3;
use serde_json::Value;

const FRAMES: u64 = 4;

#[test]
fn the_official_python_reader_validates_and_decodes_our_sessions() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("session.mcap");
    let mut w = SessionWriter::create(&path).expect("create");
    let pose = pose_from_euler312(Vector3::new(10.0, -20.0, -900.0), 0.1, 0.2, 0.3);
    for k in 0..FRAMES {
        let frame = GrayFrame {
            width: 64,
            height: 48,
            bits: 12,
            pixels: (0..64 * 48)
                .map(|i| ((i * 7 + k as u32) % 4096) as u16)
                .collect(),
        };
        let t = 1_000_000_000 + k * 40_000_000;
        w.write_frame(topics::RAW_FRAMES, t, "detector", &frame)
            .expect("frame");
        w.write_pose(topics::GROUND_TRUTH_FEMORAL_POSE, t, "camera", &pose)
            .expect("pose");
        w.write_pose(topics::GROUND_TRUTH_TIBIAL_POSE, t, "camera", &pose)
            .expect("pose");
    }
    w.write_frame(
        topics::CALIBRATION_BEAD_GRID,
        5,
        "detector",
        &GrayFrame {
            width: 3,
            height: 2,
            bits: 16,
            pixels: vec![0, 1, 2, 65535, 4, 5],
        },
    )
    .expect("calibration frame");
    w.write_metadata(
        "session",
        &BTreeMap::from([("seed".to_owned(), "7".to_owned())]),
    )
    .expect("metadata");
    w.attach("implants/femoral.stl", "model/stl", 0, &[1u8; 300])
        .expect("attach");
    w.finish().expect("finish");

    let report = support::official_reader(
        &path,
        &[
            (topics::RAW_FRAMES, FRAMES),
            (topics::GROUND_TRUTH_FEMORAL_POSE, FRAMES),
            (topics::GROUND_TRUTH_TIBIAL_POSE, FRAMES),
            (topics::CALIBRATION_BEAD_GRID, 1),
        ],
    );
    assert_eq!(report["problems"], Value::Array(vec![]), "{report:#}");
    assert_eq!(report["profile"], "", "header profile must stay empty");
    let topics_found = report["topics"].as_object().expect("topics");
    assert_eq!(topics_found.len(), 4, "{report:#}");

    let raw = &report["topics"][topics::RAW_FRAMES];
    assert_eq!(raw["schema"], "foxglove.RawImage");
    assert_eq!(raw["message_encoding"], "protobuf");
    let first = &raw["first"];
    assert_eq!(first["width"], 64);
    assert_eq!(first["height"], 48);
    assert_eq!(first["step"], 128);
    assert_eq!(first["encoding"], "mono16");
    assert_eq!(first["frame_id"], "detector");
    // The embedded schema uses google.protobuf.Timestamp (seconds, nanos).
    assert_eq!(first["timestamp"]["seconds"], 1);
    assert_eq!(first["data"]["len"], 64 * 48 * 2);
    // Pixels 0, 7, 14, 21 ... little-endian.
    assert!(
        first["data"]["head_hex"]
            .as_str()
            .is_some_and(|h| h.starts_with("000007000e001500")),
        "{first:#}"
    );
    let grid = &report["topics"][topics::CALIBRATION_BEAD_GRID]["first"];
    assert_eq!(grid["data"]["head_hex"], "000001000200ffff04000500");

    let pose_msg = &report["topics"][topics::GROUND_TRUTH_FEMORAL_POSE];
    assert_eq!(pose_msg["schema"], "foxglove.PoseInFrame");
    let position = &pose_msg["first"]["pose"]["position"];
    let metres = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    assert!((metres(&position["x"]) - 0.010).abs() < 1e-12, "{position}");
    assert!((metres(&position["y"]) + 0.020).abs() < 1e-12, "{position}");
    assert!((metres(&position["z"]) + 0.900).abs() < 1e-12, "{position}");
    let q = &pose_msg["first"]["pose"]["orientation"];
    let norm: f64 = ["x", "y", "z", "w"]
        .iter()
        .map(|c| metres(&q[*c]).powi(2))
        .sum();
    assert!((norm - 1.0).abs() < 1e-12, "{q}");

    assert_eq!(report["metadata"]["session"]["seed"], "7");
    assert_eq!(report["attachments"]["implants/femoral.stl"]["size"], 300);
    assert_eq!(
        report["attachments"]["implants/femoral.stl"]["media_type"],
        "model/stl"
    );
}

#[test]
fn the_python_checker_rejects_a_corrupt_file() {
    // Guards the guard: a checker that passes everything would make the test above worthless.
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("corrupt.mcap");
    let mut w = SessionWriter::create(&path).expect("create");
    // Noisy pixels, so the compressed chunk fills most of the file and the flipped byte
    // lands in it.
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let pixels = (0..256 * 256)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 52) as u16
        })
        .collect();
    let frame = GrayFrame {
        width: 256,
        height: 256,
        bits: 12,
        pixels,
    };
    w.write_frame(topics::RAW_FRAMES, 1, "detector", &frame)
        .expect("frame");
    w.finish().expect("finish");
    let mut bytes = std::fs::read(&path).expect("read");
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xff;
    std::fs::write(&path, &bytes).expect("write");
    assert!(fluorotrack::recording::SessionReader::open(&path).is_err());

    let out = support::run_mcap_check(&path, &[]);
    assert_eq!(
        out.status.code(),
        Some(1),
        "checker should report the corruption:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
