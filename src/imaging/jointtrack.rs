//! JointTrack file formats: `JT_INTCALIB` calibrations and `JT_EULER_312` pose files.
//!
//! `JT_INTCALIB` holds four numbers, one per line after the tag: principal distance, principal
//! point x and y offsets from the image centre (mm, x right, y up), pixel pitch (mm).
//! `JT_EULER_312` holds one comma-separated row per frame after the tag and a column-header
//! line: `x_tran, y_tran, z_tran` (mm), `z_rot, x_rot, y_rot` (degrees), rotation
//! `Rz·Rx·Ry` mapping model to camera (see [`crate::pose`]). Row k is frame k; a frame
//! without a pose is the row `NOT_OPTIMIZED,0,0,0,0,0` ([`NOT_OPTIMIZED`]), the marker
//! JointTrack Auto writes and skips on load without shifting the frames after it.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use super::{CalibrationToml, Fluoroscope, GeometryError};
use crate::pose::{Pose, euler312_from_pose, pose_from_euler312};

/// A JointTrack or TOML file that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum JointTrackError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// File path.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The content is malformed at a given line (1-based).
    #[error("{path}:{line}: {message}")]
    Parse {
        /// File path.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The values parse but do not describe a usable fluoroscope.
    #[error("{path}: {source}")]
    Geometry {
        /// File path.
        path: PathBuf,
        /// What is wrong with the geometry.
        source: GeometryError,
    },
}

fn parse_err(path: &Path, line: usize, message: impl Into<String>) -> JointTrackError {
    JointTrackError::Parse {
        path: path.to_path_buf(),
        line,
        message: message.into(),
    }
}

fn read_text(path: &Path) -> Result<String, JointTrackError> {
    crate::files::read_text_bounded(path, crate::files::MAX_TEXT_BYTES).map_err(|source| {
        JointTrackError::Io {
            path: path.to_path_buf(),
            source,
        }
    })
}

/// Writes `text` to `path` through a temporary file and a rename, so a reader never sees a
/// half-written file.
pub fn write_atomically(path: &Path, text: &str) -> Result<(), JointTrackError> {
    let io = |source| JointTrackError::Io {
        path: path.to_path_buf(),
        source,
    };
    crate::files::write_atomically(path, text.as_bytes()).map_err(io)
}

/// Parses `JT_INTCALIB` text; `width_px`/`height_px` come from the frames, not the file.
pub fn parse_intcalib(
    text: &str,
    path: &Path,
    width_px: u32,
    height_px: u32,
) -> Result<Fluoroscope, JointTrackError> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    match lines.next() {
        Some((_, "JT_INTCALIB")) => {}
        Some((n, other)) => {
            return Err(parse_err(
                path,
                n,
                format!("expected the tag JT_INTCALIB, found {other:?}"),
            ));
        }
        None => return Err(parse_err(path, 1, "empty file, expected JT_INTCALIB")),
    }
    const NAMES: [&str; 4] = [
        "principal distance (mm)",
        "principal point x offset (mm)",
        "principal point y offset (mm)",
        "pixel pitch (mm)",
    ];
    let mut values = [0.0f64; 4];
    let mut value_lines = [0usize; 4];
    let mut last_line = 1;
    for (k, name) in NAMES.iter().enumerate() {
        let (n, l) = lines
            .next()
            .ok_or_else(|| parse_err(path, last_line + 1, format!("missing line: {name}")))?;
        last_line = n;
        value_lines[k] = n;
        values[k] = l
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| parse_err(path, n, format!("{name}: {l:?} is not a number")))?;
    }
    let f = Fluoroscope {
        principal_distance_mm: values[0],
        principal_offset_x_mm: values[1],
        principal_offset_y_mm: values[2],
        pixel_pitch_mm: values[3],
        width_px,
        height_px,
    };
    f.validate().map_err(|source| {
        // A value read from the file is reported at its line; the image size, which comes
        // from the caller, has none.
        let GeometryError::OutOfRange { name, .. } = &source;
        const FIELDS: [&str; 4] = [
            "principal_distance_mm",
            "principal_offset_x_mm",
            "principal_offset_y_mm",
            "pixel_pitch_mm",
        ];
        match FIELDS.iter().position(|f| f == name) {
            Some(k) => parse_err(path, value_lines[k], source.to_string()),
            None => JointTrackError::Geometry {
                path: path.to_path_buf(),
                source,
            },
        }
    })?;
    Ok(f)
}

/// Formats a fluoroscope as `JT_INTCALIB` text.
pub fn format_intcalib(f: &Fluoroscope) -> String {
    format!(
        "JT_INTCALIB\n{}\n{}\n{}\n{}\n",
        f.principal_distance_mm, f.principal_offset_x_mm, f.principal_offset_y_mm, f.pixel_pitch_mm
    )
}

/// Reads a calibration file in either form: `JT_INTCALIB` text or the TOML form with a
/// `[fluoroscope]` table. JointTrack files carry no image size, so `default_size_px` is used.
pub fn read_calibration(
    path: &Path,
    default_size_px: (u32, u32),
) -> Result<Fluoroscope, JointTrackError> {
    let text = read_text(path)?;
    if text.trim_start().starts_with("JT_INTCALIB") {
        return parse_intcalib(&text, path, default_size_px.0, default_size_px.1);
    }
    let parsed: CalibrationToml = toml::from_str(&text).map_err(|e| {
        let line = e
            .span()
            .map(|s| {
                text.as_bytes()[..s.start.min(text.len())]
                    .iter()
                    .filter(|&&b| b == b'\n')
                    .count()
                    + 1
            })
            .unwrap_or(1);
        parse_err(
            path,
            line,
            format!(
                "neither JT_INTCALIB nor a TOML [fluoroscope] table: {}",
                e.message()
            ),
        )
    })?;
    parsed
        .fluoroscope
        .validate()
        .map_err(|source| JointTrackError::Geometry {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(parsed.fluoroscope)
}

/// Writes `JT_INTCALIB` text.
pub fn write_intcalib(path: &Path, f: &Fluoroscope) -> Result<(), JointTrackError> {
    write_atomically(path, &format_intcalib(f))
}

/// Writes the TOML form.
pub fn write_calibration_toml(path: &Path, f: &Fluoroscope) -> Result<(), JointTrackError> {
    let text = toml::to_string(&CalibrationToml { fluoroscope: *f })
        .map_err(|e| parse_err(path, 0, format!("cannot serialise: {e}")))?;
    write_atomically(path, &text)
}

/// First field of a `JT_EULER_312` row for a frame without a pose (JointTrack Auto's
/// marker: the row keeps its place, so row k stays frame k).
pub const NOT_OPTIMIZED: &str = "NOT_OPTIMIZED";

/// Parses `JT_EULER_312` text into one pose per row; a `NOT_OPTIMIZED` row is an error
/// naming its line (use [`parse_euler312_rows`] where frames may lack a pose).
pub fn parse_euler312(text: &str, path: &Path) -> Result<Vec<Pose>, JointTrackError> {
    let rows = parse_rows(text, path)?;
    rows.into_iter()
        .map(|(line, pose)| {
            pose.ok_or_else(|| {
                parse_err(
                    path,
                    line,
                    format!("{NOT_OPTIMIZED} row: this frame has no pose"),
                )
            })
        })
        .collect()
}

/// Parses `JT_EULER_312` text into one entry per row (frame), `None` for a
/// `NOT_OPTIMIZED` row.
pub fn parse_euler312_rows(text: &str, path: &Path) -> Result<Vec<Option<Pose>>, JointTrackError> {
    Ok(parse_rows(text, path)?
        .into_iter()
        .map(|(_, pose)| pose)
        .collect())
}

/// Reads a `JT_EULER_312` file whose rows may be `NOT_OPTIMIZED`.
pub fn read_euler312_rows(path: &Path) -> Result<Vec<Option<Pose>>, JointTrackError> {
    parse_euler312_rows(&read_text(path)?, path)
}

/// Rows with their 1-based line numbers.
fn parse_rows(text: &str, path: &Path) -> Result<Vec<(usize, Option<Pose>)>, JointTrackError> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    match lines.next() {
        Some((_, "JT_EULER_312")) => {}
        Some((n, other)) => {
            return Err(parse_err(
                path,
                n,
                format!("expected the tag JT_EULER_312, found {other:?}"),
            ));
        }
        None => return Err(parse_err(path, 1, "empty file, expected JT_EULER_312")),
    }
    let mut poses = Vec::new();
    for (n, l) in lines {
        let fields: Vec<&str> = l.split(',').map(str::trim).collect();
        if fields.first().is_some_and(|f| f.starts_with("x_tran")) {
            continue; // column header
        }
        // JointTrack Auto writes `NOT_OPTIMIZED,\t0,\t0,\t0,\t0,\t0,` (a trailing comma).
        let fields: Vec<&str> = match fields.split_last() {
            Some((last, rest)) if last.is_empty() && rest.len() == 6 => rest.to_vec(),
            _ => fields,
        };
        if fields.first() == Some(&NOT_OPTIMIZED) {
            poses.push((n, None));
            continue;
        }
        if fields.len() != 6 {
            return Err(parse_err(
                path,
                n,
                format!(
                    "expected 6 comma-separated columns (x_tran, y_tran, z_tran, z_rot, x_rot, y_rot), found {}",
                    fields.len()
                ),
            ));
        }
        let mut v = [0.0f64; 6];
        for (k, f) in fields.iter().enumerate() {
            v[k] = f
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    parse_err(path, n, format!("column {}: {f:?} is not a number", k + 1))
                })?;
        }
        poses.push((
            n,
            Some(pose_from_euler312(
                Vector3::new(v[0], v[1], v[2]),
                v[3].to_radians(),
                v[4].to_radians(),
                v[5].to_radians(),
            )),
        ));
    }
    if poses.is_empty() {
        return Err(parse_err(path, 2, "no pose rows"));
    }
    Ok(poses)
}

/// Reads a `JT_EULER_312` file.
pub fn read_euler312(path: &Path) -> Result<Vec<Pose>, JointTrackError> {
    parse_euler312(&read_text(path)?, path)
}

/// Formats poses as `JT_EULER_312` text, one row per pose.
pub fn format_euler312(poses: &[Pose]) -> String {
    let rows: Vec<Option<Pose>> = poses.iter().copied().map(Some).collect();
    format_euler312_rows(&rows)
}

/// Formats one row per frame as `JT_EULER_312` text; a frame without a pose (`None`) is a
/// `NOT_OPTIMIZED` row, so later rows keep their frame.
pub fn format_euler312_rows(rows: &[Option<Pose>]) -> String {
    let mut s = String::from(
        "JT_EULER_312\n          x_tran,          y_tran,          z_tran,                   z_rot,           x_rot,           y_rot\n",
    );
    for row in rows {
        let Some(p) = row else {
            let _ = writeln!(
                s,
                "{NOT_OPTIMIZED:>16},{:>16},{:>16},{:>24},{:>16},{:>16}",
                0, 0, 0, 0, 0
            );
            continue;
        };
        let (t, z, x, y) = euler312_from_pose(p);
        let _ = writeln!(
            s,
            "{:>16.6},{:>16.6},{:>16.6},{:>24.6},{:>16.6},{:>16.6}",
            t.x,
            t.y,
            t.z,
            z.to_degrees(),
            x.to_degrees(),
            y.to_degrees()
        );
    }
    s
}

/// Writes a `JT_EULER_312` file.
pub fn write_euler312(path: &Path, poses: &[Pose]) -> Result<(), JointTrackError> {
    write_atomically(path, &format_euler312(poses))
}

/// Writes a `JT_EULER_312` file with one row per frame, `NOT_OPTIMIZED` where `None`.
pub fn write_euler312_rows(path: &Path, rows: &[Option<Pose>]) -> Result<(), JointTrackError> {
    write_atomically(path, &format_euler312_rows(rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    const FEM: &str = "JT_EULER_312\n          x_tran,          y_tran,          z_tran,                   z_rot,           x_rot,           y_rot\n        18.52191,        19.69514,       -1027.713,               -26.69708,       -7.419319,      -0.2587041\n       19.152664,       20.487323,       -1055.649,\t\t          -27.40297,       -7.534504,       -0.414539\n         \n";

    #[test]
    fn reads_lab_pose_files_including_tabs_and_trailing_blank_lines() {
        let p = parse_euler312(FEM, Path::new("fem.jts")).unwrap();
        assert_eq!(p.len(), 2);
        assert!(
            (p[0].translation.vector - Vector3::new(18.52191, 19.69514, -1027.713)).norm() < 1e-9
        );
        let (_, z, x, y) = euler312_from_pose(&p[0]);
        assert!((z.to_degrees() + 26.69708).abs() < 1e-9);
        assert!((x.to_degrees() + 7.419319).abs() < 1e-9);
        assert!((y.to_degrees() + 0.2587041).abs() < 1e-9);
    }

    #[test]
    fn pose_file_round_trip() {
        let p = parse_euler312(FEM, Path::new("fem.jts")).unwrap();
        let back = parse_euler312(&format_euler312(&p), Path::new("x.jts")).unwrap();
        for (a, b) in p.iter().zip(&back) {
            assert!((a.translation.vector - b.translation.vector).norm() < 1e-5);
            assert!(a.rotation.angle_to(&b.rotation) < 1e-7);
        }
    }

    #[test]
    fn not_optimized_rows_keep_the_frames_after_them_in_place() {
        // JointTrack Auto's own form of the marker (tabs, trailing comma) and ours.
        let text = format!(
            "{}NOT_OPTIMIZED,\t0,\t0,\t0,\t0,\t0,\n{}",
            &FEM[..FEM.find("        18.52191").unwrap()],
            &FEM[FEM.find("        18.52191").unwrap()..]
        );
        let rows = parse_euler312_rows(&text, Path::new("gap.jts")).unwrap();
        assert_eq!(rows.len(), 3);
        assert!(rows[0].is_none());
        let first = rows[1].unwrap();
        assert!((first.translation.vector.x - 18.52191).abs() < 1e-9);
        // Strict readers (start poses) refuse the gap and name its line.
        let e = parse_euler312(&text, Path::new("gap.jts"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("gap.jts:3:") && e.contains("NOT_OPTIMIZED"),
            "{e}"
        );

        let written = format_euler312_rows(&[rows[1], None, rows[2]]);
        assert_eq!(written.lines().count(), 5);
        assert!(
            written
                .lines()
                .nth(3)
                .unwrap()
                .trim_start()
                .starts_with("NOT_OPTIMIZED,")
        );
        let back = parse_euler312_rows(&written, Path::new("w.jts")).unwrap();
        assert_eq!(back.len(), 3);
        assert!(back[1].is_none());
        for (a, b) in [(rows[1], back[0]), (rows[2], back[2])] {
            let (a, b) = (a.unwrap(), b.unwrap());
            assert!((a.translation.vector - b.translation.vector).norm() < 1e-5);
            assert!(a.rotation.angle_to(&b.rotation) < 1e-7);
        }
    }

    #[test]
    fn wrong_column_count_names_the_line() {
        let text = "JT_EULER_312\nx_tran, y_tran, z_tran, z_rot, x_rot, y_rot\n1, 2, 3, 4, 5\n";
        let e = parse_euler312(text, Path::new("bad.jts"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("bad.jts:3:"), "{e}");
        assert!(e.contains("6 comma-separated columns"), "{e}");
    }

    #[test]
    fn calibration_reads_and_rejects_bad_files() {
        let f = parse_intcalib(
            "JT_INTCALIB\n1198\n0\n0\n0.373\n",
            Path::new("c.txt"),
            1024,
            1024,
        )
        .unwrap();
        assert_eq!(f.principal_distance_mm, 1198.0);
        assert_eq!(f.pixel_pitch_mm, 0.373);
        let back = parse_intcalib(&format_intcalib(&f), Path::new("c.txt"), 1024, 1024).unwrap();
        assert_eq!(back, f);

        let e = parse_intcalib("JT_INTCALIB\n1198\n0\n", Path::new("short.txt"), 1024, 1024)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("short.txt:4") && e.contains("missing line"),
            "{e}"
        );
        let e = parse_intcalib(
            "JT_INTCALIB\n-1198\n0\n0\n0.373\n",
            Path::new("neg.txt"),
            1024,
            1024,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("neg.txt") && e.contains("principal_distance_mm"),
            "{e}"
        );
        let e = parse_intcalib(
            "JT_INTCALIB\n1198\nabc\n0\n0.373\n",
            Path::new("nan.txt"),
            1024,
            1024,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("nan.txt:3"), "{e}");
    }

    #[test]
    fn calibration_toml_and_jt_forms_agree() {
        let dir = tempfile::tempdir().unwrap();
        let f = Fluoroscope::paper_simulation();
        let jt = dir.path().join("c.txt");
        let tm = dir.path().join("c.toml");
        write_intcalib(&jt, &f).unwrap();
        write_calibration_toml(&tm, &f).unwrap();
        assert_eq!(read_calibration(&jt, (1024, 1024)).unwrap(), f);
        assert_eq!(read_calibration(&tm, (1, 1)).unwrap(), f);
        std::fs::write(&tm, "[fluoroscope]\nprincipal_distance_mm = 'x'\n").unwrap();
        let e = read_calibration(&tm, (1024, 1024)).unwrap_err().to_string();
        assert!(e.contains("c.toml:2"), "{e}");
    }

    #[test]
    fn shipped_paper_geometry_config_matches_the_built_in_one() {
        let text = include_str!("../../configs/paper_sim_fluoroscope.toml");
        let parsed: CalibrationToml = toml::from_str(text).unwrap();
        assert_eq!(parsed.fluoroscope, Fluoroscope::paper_simulation());
    }
}
