//! Lab files from any tracked recording: the `JT_EULER_312` pose files and `kinematics.csv`
//! that `fluorotrack track` writes beside its MCAP, and a per-frame table of how each fit
//! went, for a session tracked live (`run`), replayed or soaked, afterwards.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::read::{RecordedComponent, RecordedFrame, TrackedRecording};
use crate::files::{csv_field, frame_file_name};
use crate::imaging::jointtrack::format_euler312_rows;
use crate::kinematics::{KinematicsRow, kinematics_csv};
use crate::model::Component;
use crate::recording::RecordingError;

/// A recording may ask for this many rows per frame it holds (plus [`SPARE_ROWS`]): row `k`
/// is frame `k`, so rows stand in for frames that were dropped or lost, but a frame index far
/// beyond what was recorded (a damaged file) must not make gigabytes of empty rows.
const MAX_ROWS_PER_FRAME: u64 = 16;

/// See [`MAX_ROWS_PER_FRAME`].
const SPARE_ROWS: u64 = 1024;

/// The failure written for a frame index the recording has no result for (dropped by a live
/// capture, lost to a stage restart, or never reached).
pub const NOT_RECORDED: &str = "not in the recording";

/// The lab files of one recording, as text. Row `k` of every file is frame `k`, from frame 0
/// to the last recorded one, so the files line up with each other and with the frames.
#[derive(Debug, Clone, PartialEq)]
pub struct LabFiles {
    /// `femoral.jts`: the refined femoral poses (`JT_EULER_312`), `NOT_OPTIMIZED` where none.
    pub femoral_jts: String,
    /// `tibial.jts`.
    pub tibial_jts: String,
    /// `kinematics.csv` ([`kinematics_csv`]); the `file` column is the frame's file name
    /// ([`frame_file_name`] of [`FrameDiagnostics::source`]), empty where the recording does
    /// not say (a skipped frame, a recording made before sources were kept).
    ///
    /// [`FrameDiagnostics::source`]: crate::recording::track::FrameDiagnostics::source
    pub kinematics_csv: String,
    /// `fits.csv`: per frame its file (as in `kinematics.csv`), capture time (ns as recorded,
    /// and seconds since the first recorded frame) and latency, and per component the RMSD
    /// of the refined and conventional fits, LM iterations, points used and assigned, where
    /// the start came from and why there is no pose.
    pub fits_csv: String,
    /// Rows in each file (frames 0 to the last recorded one).
    pub rows: usize,
    /// Frames the recording holds results for.
    pub recorded: usize,
    /// Rows with a refined pose: femoral, tibial.
    pub tracked: [usize; 2],
}

impl TrackedRecording {
    /// The recording's [`LabFiles`]. Refuses a recording whose frame indices run far past the
    /// frames it holds (more than 16 rows per frame, beyond 1024).
    pub fn lab_files(&self) -> Result<LabFiles, RecordingError> {
        let mut by_index: BTreeMap<u64, RecordedFrame> = BTreeMap::new();
        for f in self.frames()? {
            // A frame index recorded twice (a replay of a replay) keeps its first result.
            by_index.entry(f.frame_index).or_insert(f);
        }
        let Some(&last) = by_index.keys().next_back() else {
            return Ok(LabFiles::from_rows(&[]));
        };
        let limit = MAX_ROWS_PER_FRAME * by_index.len() as u64 + SPARE_ROWS;
        if last >= limit {
            return Err(RecordingError::InvalidInput {
                path: self.reader().path().to_path_buf(),
                detail: format!(
                    "frame indices run to {last} for {} recorded frames; a row per frame would be \
                     mostly empty (is the file damaged?)",
                    by_index.len()
                ),
            });
        }
        let rows: Vec<Option<&RecordedFrame>> = (0..=last).map(|k| by_index.get(&k)).collect();
        Ok(LabFiles::from_rows(&rows))
    }
}

impl LabFiles {
    /// The files for `rows`, row `k` being frame `k` (`None`: not recorded).
    fn from_rows(rows: &[Option<&RecordedFrame>]) -> Self {
        let poses = |c: Component| -> Vec<_> {
            rows.iter()
                .map(|f| f.and_then(|f| f.of(c).refined))
                .collect()
        };
        let [femoral, tibial] = [Component::Femoral, Component::Tibial].map(poses);
        let kinematics: Vec<KinematicsRow> = rows
            .iter()
            .enumerate()
            .map(|(k, f)| KinematicsRow {
                frame: k as u64,
                file: file_of(*f),
                measured: f.and_then(|f| f.kinematics),
                filtered: f.and_then(|f| f.kinematics_filtered),
            })
            .collect();
        let count = |p: &[Option<_>]| p.iter().filter(|p| p.is_some()).count();
        Self {
            femoral_jts: format_euler312_rows(&femoral),
            tibial_jts: format_euler312_rows(&tibial),
            kinematics_csv: kinematics_csv(&kinematics),
            fits_csv: fits_csv(rows),
            rows: rows.len(),
            recorded: rows.iter().flatten().count(),
            tracked: [count(&femoral), count(&tibial)],
        }
    }
}

/// The `file` cell of a frame: see [`LabFiles::kinematics_csv`].
fn file_of(frame: Option<&RecordedFrame>) -> String {
    frame
        .and_then(|f| f.diagnostics.source.as_deref())
        .map(frame_file_name)
        .unwrap_or_default()
}

/// Columns of `fits.csv` for one component, after its name and `_`.
const FIT_COLUMNS: [&str; 7] = [
    "rmsd_mm",
    "conventional_rmsd_mm",
    "iterations",
    "points",
    "contour_points",
    "start",
    "failure",
];

/// See [`LabFiles::fits_csv`]. A frame that is not recorded keeps its row: empty cells and
/// [`NOT_RECORDED`] as each component's failure.
fn fits_csv(rows: &[Option<&RecordedFrame>]) -> String {
    let mut s = String::from("frame,file,capture_time_ns,time_s,latency_ms");
    for c in [Component::Femoral, Component::Tibial] {
        for col in FIT_COLUMNS {
            let _ = write!(s, ",{}_{col}", c.name());
        }
    }
    s.push_str(",note\n");
    // A failed fit's RMSD is recorded as NaN: an empty cell, as for a missing frame.
    let mm = |v: f64| {
        if v.is_finite() {
            format!("{v:.6}")
        } else {
            String::new()
        }
    };
    let component = |c: &RecordedComponent| {
        format!(
            "{},{},{},{},{},{},{}",
            mm(c.rmsd_mm),
            mm(c.conventional_rmsd_mm),
            c.iterations,
            c.points,
            c.contour_points,
            csv_field(c.start.as_deref().unwrap_or("")),
            csv_field(c.failure.as_deref().unwrap_or(""))
        )
    };
    let t0_ns = rows
        .iter()
        .flatten()
        .next()
        .map_or(0, |f| f.capture_time_ns);
    for (k, f) in rows.iter().enumerate() {
        let _ = match f {
            Some(f) => writeln!(
                s,
                "{k},{},{},{:.6},{:.3},{},{},{}",
                csv_field(&file_of(Some(f))),
                f.capture_time_ns,
                (i128::from(f.capture_time_ns) - i128::from(t0_ns)) as f64 * 1e-9,
                f.diagnostics.capture_to_record_ns as f64 * 1e-6,
                component(&f.femoral),
                component(&f.tibial),
                csv_field(f.diagnostics.note.as_deref().unwrap_or(""))
            ),
            None => {
                let empty = ",".repeat(FIT_COLUMNS.len() - 1);
                writeln!(s, "{k},,,,,{empty}{NOT_RECORDED},{empty}{NOT_RECORDED},")
            }
        };
    }
    s
}
