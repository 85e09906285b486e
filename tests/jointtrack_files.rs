//! JointTrack files through the public API: `JT_INTCALIB` ↔ TOML ↔ [`Fluoroscope`] round
//! trips, `JT_EULER_312` pose files of several rows, and bad files, whose errors must name the
//! file and the line (`path:line: message`) so a user can go straight to the fault.

use std::path::{Path, PathBuf};

use nalgebra::{Point3, Vector3};

use fluorotrack::imaging::Fluoroscope;
use fluorotrack::imaging::jointtrack::{
    JointTrackError, format_euler312, parse_euler312, read_calibration, read_euler312,
    write_calibration_toml, write_euler312, write_intcalib,
};
use fluorotrack::pose::{Pose, euler312_from_pose, pose_from_euler312};

/// A lab-like calibration with every field away from its default, including values that are
/// not exact in binary (0.373) so that a lossy number format would show.
fn lab_scope() -> Fluoroscope {
    Fluoroscope {
        principal_distance_mm: 1198.37,
        principal_offset_x_mm: 1.5,
        principal_offset_y_mm: -2.0625,
        pixel_pitch_mm: 0.373,
        width_px: 1024,
        height_px: 1024,
    }
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Asserts that `e` is a parse error at `line` of `path` whose text contains every `fault`.
fn assert_at_line(e: &JointTrackError, path: &Path, line: usize, faults: &[&str]) {
    let text = e.to_string();
    let prefix = format!("{}:{line}: ", path.display());
    assert!(
        text.starts_with(&prefix),
        "expected {prefix:?}…, got {text:?}"
    );
    assert!(
        matches!(e, JointTrackError::Parse { line: l, .. } if *l == line),
        "{e:?}"
    );
    for f in faults {
        assert!(text.contains(f), "{text:?} does not say {f:?}");
    }
}

#[test]
fn intcalib_toml_and_fluoroscope_round_trip_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let f = lab_scope();
    let jt = dir.path().join("calibration.txt");
    write_intcalib(&jt, &f).unwrap();
    // JointTrack's own layout: the tag, then one number per line.
    let text = std::fs::read_to_string(&jt).unwrap();
    assert_eq!(text, "JT_INTCALIB\n1198.37\n1.5\n-2.0625\n0.373\n");

    let from_jt = read_calibration(&jt, (1024, 1024)).unwrap();
    assert_eq!(from_jt, f);

    let tm = dir.path().join("calibration.toml");
    write_calibration_toml(&tm, &from_jt).unwrap();
    let from_toml = read_calibration(&tm, (1, 1)).unwrap();
    assert_eq!(from_toml, f, "TOML must not lose a digit");

    // And back to JT_INTCALIB from the TOML-read value: byte-identical file.
    let jt2 = dir.path().join("again.txt");
    write_intcalib(&jt2, &from_toml).unwrap();
    assert_eq!(std::fs::read_to_string(&jt2).unwrap(), text);
    // No temporary files are left by the atomic writes.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
}

#[test]
fn image_size_comes_from_toml_but_from_the_caller_for_intcalib() {
    // JT_INTCALIB carries no image size; the TOML form does, and keeps it.
    let dir = tempfile::tempdir().unwrap();
    let f = Fluoroscope {
        width_px: 960,
        height_px: 720,
        ..lab_scope()
    };
    let jt = dir.path().join("c.txt");
    let tm = dir.path().join("c.toml");
    write_intcalib(&jt, &f).unwrap();
    write_calibration_toml(&tm, &f).unwrap();
    let a = read_calibration(&jt, (640, 480)).unwrap();
    assert_eq!((a.width_px, a.height_px), (640, 480));
    let b = read_calibration(&tm, (640, 480)).unwrap();
    assert_eq!((b.width_px, b.height_px), (960, 720));
    assert_eq!(b, f);
}

#[test]
fn hand_written_toml_with_defaults_is_read() {
    // Offsets and image size are optional in the TOML form (defaults 0 and 1024).
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "c.toml",
        "# lab calibration\n[fluoroscope]\nprincipal_distance_mm = 1050\npixel_pitch_mm = 0.3\n",
    );
    assert_eq!(
        read_calibration(&p, (1, 1)).unwrap(),
        Fluoroscope::paper_simulation()
    );
}

#[test]
fn intcalib_with_blank_lines_and_crlf_is_read() {
    // Windows line ends and blank lines, as JointTrack and editors leave them.
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "c.txt",
        "JT_INTCALIB\r\n\r\n1198.37\r\n1.5\r\n-2.0625\r\n  0.373  \r\n\r\n",
    );
    assert_eq!(read_calibration(&p, (1024, 1024)).unwrap(), lab_scope());
}

/// Poses spread over what a lab file holds: femoral-like depths, all three angles non-zero,
/// one with a large x rotation.
fn several_poses() -> Vec<Pose> {
    [
        (
            [18.52191, 19.69514, -1027.713],
            [-26.69708, -7.419319, -0.2587041],
        ),
        (
            [19.152664, 20.487323, -1055.649],
            [-27.40297, -7.534504, -0.414539],
        ),
        ([-3.25, 0.5, -900.0], [90.0, 0.0, 0.0]),
        ([0.0, -12.125, -850.5], [10.0, 75.0, -160.0]),
        ([5.0, 5.0, -700.0], [-179.5, -45.0, 30.0]),
    ]
    .iter()
    .map(|&(t, [z, x, y])| {
        pose_from_euler312(
            Vector3::from(t),
            f64::to_radians(z),
            f64::to_radians(x),
            f64::to_radians(y),
        )
    })
    .collect()
}

#[test]
fn euler312_file_with_several_rows_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fem.jts");
    let poses = several_poses();
    write_euler312(&path, &poses).unwrap();
    let back = read_euler312(&path).unwrap();
    assert_eq!(back.len(), poses.len());
    for (i, (a, b)) in poses.iter().zip(&back).enumerate() {
        // The file holds 6 decimals: 1e-6 mm and 1e-6° (≈ 2e-8 rad).
        let dt = (a.translation.vector - b.translation.vector).norm();
        let dr = a.rotation.angle_to(&b.rotation);
        assert!(dt < 2e-6 && dr < 1e-7, "row {i}: {dt} mm, {dr} rad");
    }
    // Writing what was read gives the same file.
    let again = format_euler312(&back);
    assert_eq!(again, std::fs::read_to_string(&path).unwrap());
}

#[test]
fn euler312_rows_follow_rz_rx_ry_in_degrees() {
    // A hand-written file: the header row is skipped, blank lines and tabs are tolerated, and
    // each row is x, y, z (mm), then z, x, y rotations (deg) composed as Rz·Rx·Ry.
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "t.jts",
        "JT_EULER_312\n x_tran, y_tran, z_tran, z_rot, x_rot, y_rot\n\
         1, 2, -900, 90, 0, 0\n\n\
         0,\t0, -800, 0, 90, 0\n\
         -1.5, 0.25, -700, 0, 0, 90\n",
    );
    let poses = read_euler312(&p).unwrap();
    assert_eq!(poses.len(), 3);
    assert_eq!(poses[0].translation.vector, Vector3::new(1.0, 2.0, -900.0));
    let model_x = Point3::new(1.0, 0.0, 0.0);
    let model_y = Point3::new(0.0, 1.0, 0.0);
    let model_z = Point3::new(0.0, 0.0, 1.0);
    let dir_of = |pose: &Pose, p: &Point3<f64>| pose.rotation * p.coords;
    // Rz(90°): model x → camera y.
    assert!((dir_of(&poses[0], &model_x) - Vector3::y()).norm() < 1e-12);
    // Rx(90°): model y → camera z.
    assert!((dir_of(&poses[1], &model_y) - Vector3::z()).norm() < 1e-12);
    // Ry(90°): model z → camera x.
    assert!((dir_of(&poses[2], &model_z) - Vector3::x()).norm() < 1e-12);
    let (t, z, x, y) = euler312_from_pose(&poses[2]);
    assert_eq!(t, Vector3::new(-1.5, 0.25, -700.0));
    assert!(z.abs() < 1e-12 && x.abs() < 1e-12 && (y.to_degrees() - 90.0).abs() < 1e-9);
}

#[test]
fn intcalib_missing_line_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "short.txt", "JT_INTCALIB\n1198\n0\n0\n");
    let e = read_calibration(&p, (1024, 1024)).unwrap_err();
    assert_at_line(&e, &p, 5, &["missing line", "pixel pitch"]);
    // Only the tag: the first value is missing, on line 2.
    let p = write(dir.path(), "tag_only.txt", "JT_INTCALIB\n");
    let e = read_calibration(&p, (1024, 1024)).unwrap_err();
    assert_at_line(&e, &p, 2, &["missing line", "principal distance"]);
}

#[test]
fn intcalib_negative_distance_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "neg.txt", "JT_INTCALIB\n-1198\n0\n0\n0.373\n");
    let e = read_calibration(&p, (1024, 1024)).unwrap_err();
    assert_at_line(
        &e,
        &p,
        2,
        &["principal_distance_mm", "-1198", "between 10 and 10000"],
    );
    // The same for the last value, after a blank line: the line count includes it.
    let p = write(dir.path(), "pitch.txt", "JT_INTCALIB\n1198\n0\n0\n\n0\n");
    let e = read_calibration(&p, (1024, 1024)).unwrap_err();
    assert_at_line(&e, &p, 6, &["pixel_pitch_mm"]);
}

#[test]
fn intcalib_principal_point_off_the_image_names_its_line() {
    // 600 mm is beyond the 1024 × 0.373 mm image's half width; the message says why.
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "off.txt", "JT_INTCALIB\n1198\n0\n600\n0.373\n");
    let e = read_calibration(&p, (1024, 1024)).unwrap_err();
    assert_at_line(&e, &p, 4, &["principal_offset_y_mm", "on the image"]);
}

#[test]
fn intcalib_non_numeric_value_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    for (value, line) in [("abc", 3), ("nan", 3), ("inf", 3), ("1,5", 3)] {
        let p = write(
            dir.path(),
            "bad.txt",
            &format!("JT_INTCALIB\n1198\n{value}\n0\n0.373\n"),
        );
        let e = read_calibration(&p, (1024, 1024)).unwrap_err();
        assert_at_line(
            &e,
            &p,
            line,
            &[
                "principal point x offset",
                &format!("{value:?}"),
                "not a number",
            ],
        );
    }
}

#[test]
fn intcalib_with_extra_columns_is_rejected_at_that_line() {
    // Two numbers on one line (e.g. a pasted "x y" offset) are not one number.
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "cols.txt",
        "JT_INTCALIB\n1198\n1.5 -2\n0\n0.373\n",
    );
    let e = read_calibration(&p, (1024, 1024)).unwrap_err();
    assert_at_line(&e, &p, 3, &["not a number"]);
}

#[test]
fn toml_calibration_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    // Non-numeric value: the TOML parser's position gives the line.
    let p = write(
        dir.path(),
        "c.toml",
        "[fluoroscope]\npixel_pitch_mm = 0.3\nprincipal_distance_mm = 'far'\n",
    );
    let e = read_calibration(&p, (1024, 1024)).unwrap_err();
    assert_at_line(&e, &p, 3, &["TOML"]);
    // A misspelt key is refused, not ignored.
    let p = write(
        dir.path(),
        "typo.toml",
        "[fluoroscope]\nprincipal_distance_mm = 1050\npixel_pich_mm = 0.3\n",
    );
    let e = read_calibration(&p, (1024, 1024)).unwrap_err().to_string();
    assert!(
        e.starts_with(&format!("{}:", p.display())) && e.contains("pixel_pich_mm"),
        "{e}"
    );
    // Out-of-range values parse, then fail validation: the file and the field are named.
    let p = write(
        dir.path(),
        "neg.toml",
        "[fluoroscope]\nprincipal_distance_mm = -1050\npixel_pitch_mm = 0.3\n",
    );
    let e = read_calibration(&p, (1024, 1024)).unwrap_err().to_string();
    assert!(
        e.starts_with(&format!("{}: ", p.display())) && e.contains("principal_distance_mm"),
        "{e}"
    );
}

#[test]
fn missing_calibration_and_pose_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nope.txt");
    for e in [
        read_calibration(&p, (1024, 1024)).unwrap_err(),
        read_euler312(&p).map(|_| ()).unwrap_err(),
    ] {
        assert!(matches!(e, JointTrackError::Io { .. }), "{e:?}");
        assert!(
            e.to_string().starts_with(&format!("{}: ", p.display())),
            "{e}"
        );
    }
}

#[test]
fn euler312_wrong_column_count_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    for (row, found) in [("1, 2, 3, 4, 5", 5), ("1, 2, 3, 4, 5, 6, 7", 7)] {
        // The bad row is the third data row, after a blank line: line 6.
        let text = format!(
            "JT_EULER_312\nx_tran, y_tran, z_tran, z_rot, x_rot, y_rot\n\
             1, 2, -900, 0, 0, 0\n1, 2, -901, 0, 0, 0\n\n{row}\n1, 2, -902, 0, 0, 0\n"
        );
        let p = write(dir.path(), "cols.jts", &text);
        let e = read_euler312(&p).unwrap_err();
        assert_at_line(
            &e,
            &p,
            6,
            &["6 comma-separated columns", &format!("found {found}")],
        );
    }
}

#[test]
fn euler312_non_numeric_value_names_file_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "nan.jts",
        "JT_EULER_312\nx_tran, y_tran, z_tran, z_rot, x_rot, y_rot\n\
         1, 2, -900, 0, 0, 0\n1, 2, -900, 0, abc, 0\n",
    );
    let e = read_euler312(&p).unwrap_err();
    assert_at_line(&e, &p, 4, &["column 5", "\"abc\"", "not a number"]);
    let p = write(
        dir.path(),
        "nan2.jts",
        "JT_EULER_312\n1, NaN, -900, 0, 0, 0\n",
    );
    let e = read_euler312(&p).unwrap_err();
    assert_at_line(&e, &p, 2, &["column 2", "not a number"]);
}

#[test]
fn euler312_without_rows_or_tag_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "empty.jts",
        "JT_EULER_312\nx_tran, y_tran, z_tran, z_rot, x_rot, y_rot\n",
    );
    let e = read_euler312(&p).unwrap_err();
    assert_at_line(&e, &p, 2, &["no pose rows"]);
    let p = write(dir.path(), "calib.jts", "JT_INTCALIB\n1198\n0\n0\n0.373\n");
    let e = read_euler312(&p).unwrap_err();
    assert_at_line(&e, &p, 1, &["expected the tag JT_EULER_312", "JT_INTCALIB"]);
    // Nothing at all.
    let p = write(dir.path(), "blank.jts", "\n\n");
    let e = parse_euler312(&std::fs::read_to_string(&p).unwrap(), &p).unwrap_err();
    assert_at_line(&e, &p, 1, &["empty file"]);
}
