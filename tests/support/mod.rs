//! Helpers shared by the integration tests.

// Each test binary that includes this module uses only some of its helpers.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A run config for `frames` frames of the built-in synthetic chair rise, unpaced (the
/// capture waits for the pipeline, so the results do not depend on the machine's speed), with
/// the right knee's start poses near frame 0's truth; `rest` adds sections (`[tracking]`, …).
pub fn unpaced_synthetic_config(frames: u64, rest: &str) -> String {
    format!(
        r#"
side = "right"
distortion = "grid"
[capture]
adapter = "synthetic"
paced = false
frames = {frames}
[initial.femoral]
translation_mm = [-15.0, 49.0, -842.0]
euler312_deg = [-3.0, 1.5, -93.0]
[initial.tibial]
translation_mm = [-15.0, 7.0, -842.0]
euler312_deg = [-93.0, 2.0, -87.0]
{rest}"#
    )
}

/// `tests/support/mcap_check.py`: the official Python `mcap` reader, validating CRCs and
/// decoding every message as a viewer would.
pub fn mcap_check_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/support/mcap_check.py")
}

/// Runs the official reader on `file` with `--expect TOPIC=N` for each of `expect`.
pub fn run_mcap_check(file: &Path, expect: &[(&str, u64)]) -> Output {
    let mut cmd = Command::new("python3");
    cmd.arg(mcap_check_script()).arg(file);
    for (topic, n) in expect {
        cmd.arg("--expect").arg(format!("{topic}={n}"));
    }
    match cmd.output() {
        Ok(out) => out,
        Err(e) => panic!(
            "cannot run python3 ({e}); the test suite needs Python 3 with `mcap` and \
             `mcap-protobuf-support` (see .ci/run)"
        ),
    }
}

/// [`run_mcap_check`] that must succeed; returns the reader's JSON report (Python writes
/// NaN and Infinity for missing figures, which JSON has not: they read as null).
pub fn official_reader(file: &Path, expect: &[(&str, u64)]) -> serde_json::Value {
    let out = run_mcap_check(file, expect);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the official MCAP reader refused {} ({}):\nstdout:\n{stdout}\nstderr:\n{}",
        file.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let text = stdout
        .replace("-Infinity", "null")
        .replace("Infinity", "null")
        .replace("NaN", "null");
    match serde_json::from_str(&text) {
        Ok(v) => v,
        Err(e) => panic!("mcap_check.py printed no JSON ({e}):\n{stdout}"),
    }
}
