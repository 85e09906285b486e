//! Accuracy of a tracked recording against its ground truth, in the style of the paper's
//! Tables I and II (Sec. III-B): per component, conventional (first LM) and refined (depth
//! refinement + LM, Sec. II-D2) poses, per DOF — x, y, z translation of the model origin in
//! the camera frame (mm; z is depth) and rotations about the camera's x, y, z axes (deg) —
//! mean ± SD of the error and RMSE; and the Grood–Suntay kinematics against the kinematics
//! of the truth poses with the recording's side (issue 5, item 9).
//!
//! Estimates and truth are matched by capture time (the log time of both). This is what
//! `fluorotrack evaluate` prints and what `run`/`soak` summarise.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::experiment::stats::{ErrorStats, PerDof, percentile};
use crate::kinematics::{KneeKinematics, Side};
use crate::model::Component;
use crate::pose::{Pose, PoseError};
use crate::recording::track::RecordedFrame;
use crate::recording::{RecordingError, TrackedRecording, poses_by_time, topics};

/// Why a recording cannot be evaluated. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    /// The file cannot be read as a recording.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// No tracking results at all.
    #[error(
        "{}: no tracking results ({} is missing or empty): not a tracked session",
        .path.display(), topics::DIAGNOSTICS
    )]
    NoResults {
        /// The file.
        path: PathBuf,
    },
    /// Results but not a single pose.
    #[error(
        "{}: no poses on {}, {}, {} or {}: the tracker found no pose in any of its {frames} frames",
        .path.display(), topics::FEMORAL_POSE, topics::TIBIAL_POSE,
        topics::FEMORAL_POSE_CONVENTIONAL, topics::TIBIAL_POSE_CONVENTIONAL
    )]
    NoPoses {
        /// The file.
        path: PathBuf,
        /// Frames with results.
        frames: usize,
    },
    /// Nothing to compare with.
    #[error(
        "{}: no ground truth ({} and {} are missing or empty): evaluate needs a tracked synthetic or replayed session",
        .path.display(), topics::GROUND_TRUTH_FEMORAL_POSE, topics::GROUND_TRUTH_TIBIAL_POSE
    )]
    NoGroundTruth {
        /// The file.
        path: PathBuf,
    },
}

/// Error statistics of one kind of pose (refined or conventional) of one component.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DofErrors {
    /// Frames with both the pose and its truth.
    pub frames: usize,
    /// Mean error per DOF (mm, deg).
    pub mean: PerDof,
    /// Sample SD per DOF.
    pub sd: PerDof,
    /// RMSE per DOF.
    pub rmse: PerDof,
}

impl DofErrors {
    fn of(stats: &ErrorStats) -> Option<Self> {
        (!stats.is_empty()).then(|| Self {
            frames: stats.len(),
            mean: stats.mean(),
            sd: stats.sd(),
            rmse: stats.rmse(),
        })
    }
}

/// One component's accuracy.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ComponentEvaluation {
    /// `femoral` or `tibial`.
    pub component: &'static str,
    /// Frames with a refined pose.
    pub frames_tracked: usize,
    /// Frames with a result but no refined pose.
    pub frames_failed: usize,
    /// Frames with a refined pose but no truth at their capture time (not scored).
    pub frames_without_truth: usize,
    /// Refined poses against the truth (`None`: no frame to score).
    pub refined: Option<DofErrors>,
    /// Conventional poses against the truth.
    pub conventional: Option<DofErrors>,
}

/// Six kinematics quantities, in [`KneeKinematics::COLUMNS`] order (deg, mm).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct KinematicsDof {
    /// Flexion (deg).
    pub flexion_deg: f64,
    /// Varus (deg).
    pub varus_deg: f64,
    /// Internal rotation (deg).
    pub internal_rotation_deg: f64,
    /// Lateral shift (mm).
    pub lateral_shift_mm: f64,
    /// Anterior drawer (mm).
    pub anterior_drawer_mm: f64,
    /// Distraction (mm).
    pub distraction_mm: f64,
}

impl KinematicsDof {
    fn from_array(a: [f64; 6]) -> Self {
        Self {
            flexion_deg: a[0],
            varus_deg: a[1],
            internal_rotation_deg: a[2],
            lateral_shift_mm: a[3],
            anterior_drawer_mm: a[4],
            distraction_mm: a[5],
        }
    }

    /// As an array in [`KneeKinematics::COLUMNS`] order.
    pub fn to_array(&self) -> [f64; 6] {
        [
            self.flexion_deg,
            self.varus_deg,
            self.internal_rotation_deg,
            self.lateral_shift_mm,
            self.anterior_drawer_mm,
            self.distraction_mm,
        ]
    }
}

/// Recorded kinematics against the kinematics of the truth poses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct KinematicsEvaluation {
    /// Frames with recorded kinematics and truth for both components.
    pub frames: usize,
    /// Mean error.
    pub mean: KinematicsDof,
    /// Sample SD of the error.
    pub sd: KinematicsDof,
    /// RMSE.
    pub rmse: KinematicsDof,
    /// Largest absolute error.
    pub max_abs: KinematicsDof,
}

/// End-to-end figures from `/diagnostics`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PipelineSummary {
    /// Capture → recorded latency (ms): median, 99th percentile, maximum (`None`: no frames).
    pub latency_ms: Option<LatencySummary>,
    /// Frames the capture adapter dropped (the last frame's running total).
    pub dropped_frames_total: u64,
    /// Frames lost in the pipeline (the last frame's running total).
    pub lost_frames_total: u64,
}

/// Latency percentiles (ms).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencySummary {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// The whole evaluation of one recording.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvaluationReport {
    /// The recording.
    pub file: PathBuf,
    /// Side the kinematics refer to (from the recording's metadata; right if it has none).
    pub side: Side,
    /// Whether the kinematics are read in given implant frames (`false`: the models' own
    /// axes), from the recording's metadata.
    pub implant_frames_given: bool,
    /// Frames with tracking results.
    pub frames_with_results: usize,
    /// Frames with ground truth for both components.
    pub frames_with_ground_truth: usize,
    /// Frames with ground truth but no result at all (lost in the pipeline or not tracked).
    pub frames_without_result: usize,
    /// Femoral, then tibial.
    pub components: Vec<ComponentEvaluation>,
    /// Kinematics accuracy (`None`: no frame with kinematics and truth).
    pub kinematics: Option<KinematicsEvaluation>,
    /// Accuracy of `/kinematics/filtered` (`None`: the recording has none with truth).
    pub kinematics_filtered: Option<KinematicsEvaluation>,
    /// Pipeline figures.
    pub pipeline: PipelineSummary,
    /// What the figures cannot show: result topics the recording lacks altogether (a
    /// component whose refined poses are missing counts every frame as failed).
    pub notes: Vec<String>,
}

/// Evaluates the tracked recording at `path` against its ground truth.
pub fn evaluate_recording(path: &Path) -> Result<EvaluationReport, EvaluateError> {
    let rec = TrackedRecording::open(path)?;
    let file = path.to_path_buf();
    if !rec.has_messages(topics::DIAGNOSTICS) {
        return Err(EvaluateError::NoResults { path: file });
    }
    let frames = rec.frames()?;
    let any_pose = frames.iter().any(|f| {
        [&f.femoral, &f.tibial]
            .iter()
            .any(|c| c.refined.is_some() || c.conventional.is_some())
    });
    if !any_pose {
        return Err(EvaluateError::NoPoses {
            path: file,
            frames: frames.len(),
        });
    }
    let truth_of = |c| -> Result<HashMap<u64, Pose>, EvaluateError> {
        Ok(poses_by_time(rec.ground_truth(c)?))
    };
    let truth = [truth_of(Component::Femoral)?, truth_of(Component::Tibial)?];
    if truth.iter().all(HashMap::is_empty) {
        return Err(EvaluateError::NoGroundTruth { path: file });
    }
    // The truth's kinematics in the same implant frames as the tracker's.
    let knee = rec.knee_joint()?;
    let side = knee.side();
    let implant_frames_given = [Component::Femoral, Component::Tibial]
        .iter()
        .any(|&c| knee.model_from_anatomical(c).is_some());

    let mut components = Vec::new();
    for (i, component) in [Component::Femoral, Component::Tibial]
        .into_iter()
        .enumerate()
    {
        let (mut refined, mut conventional) = (ErrorStats::default(), ErrorStats::default());
        let (mut tracked, mut failed, mut without_truth) = (0, 0, 0);
        for f in &frames {
            let c = f.of(component);
            let t = truth[i].get(&f.capture_time_ns);
            match (&c.refined, t) {
                (Some(p), Some(t)) => {
                    tracked += 1;
                    refined.push(&PoseError::between(p, t));
                }
                (Some(_), None) => {
                    tracked += 1;
                    without_truth += 1;
                }
                (None, _) => failed += 1,
            }
            if let (Some(p), Some(t)) = (&c.conventional, t) {
                conventional.push(&PoseError::between(p, t));
            }
        }
        components.push(ComponentEvaluation {
            component: component.name(),
            frames_tracked: tracked,
            frames_failed: failed,
            frames_without_truth: without_truth,
            refined: DofErrors::of(&refined),
            conventional: DofErrors::of(&conventional),
        });
    }

    let errors_of = |pick: fn(&RecordedFrame) -> Option<KneeKinematics>| -> Vec<[f64; 6]> {
        frames
            .iter()
            .filter_map(|f| {
                let k = pick(f)?;
                let fem = truth[0].get(&f.capture_time_ns)?;
                let tib = truth[1].get(&f.capture_time_ns)?;
                Some(kinematics_error(&k, &knee.kinematics(fem, tib)))
            })
            .collect()
    };
    let errors = errors_of(|f| f.kinematics);
    let errors_filtered = errors_of(|f| f.kinematics_filtered);

    // A topic missing altogether turns every frame into a failure: say so beside the counts,
    // as the cause may be the recording (written without it, cut) as well as the tracker.
    let notes: Vec<String> = [
        (topics::FEMORAL_POSE, "refined femoral"),
        (topics::TIBIAL_POSE, "refined tibial"),
        (topics::FEMORAL_POSE_CONVENTIONAL, "conventional femoral"),
        (topics::TIBIAL_POSE_CONVENTIONAL, "conventional tibial"),
        (topics::KINEMATICS, "kinematics"),
    ]
    .into_iter()
    .filter(|(topic, _)| !rec.has_messages(topic))
    .map(|(topic, what)| {
        format!(
            "the recording has no {topic} messages: no {what} results (not recorded, or none came out)"
        )
    })
    .collect();

    let with_truth: Vec<u64> = truth[0]
        .keys()
        .filter(|t| truth[1].contains_key(t))
        .copied()
        .collect();
    let result_times: std::collections::HashSet<u64> =
        frames.iter().map(|f| f.capture_time_ns).collect();
    let latencies_ms: Vec<f64> = frames
        .iter()
        .map(|f| f.diagnostics.capture_to_record_ns as f64 * 1e-6)
        .collect();
    let last = frames.last().map(|f| &f.diagnostics);
    Ok(EvaluationReport {
        file,
        side,
        implant_frames_given,
        frames_with_results: frames.len(),
        frames_with_ground_truth: with_truth.len(),
        frames_without_result: with_truth
            .iter()
            .filter(|t| !result_times.contains(t))
            .count(),
        components,
        kinematics: kinematics_stats(&errors),
        kinematics_filtered: kinematics_stats(&errors_filtered),
        pipeline: PipelineSummary {
            latency_ms: (!latencies_ms.is_empty()).then(|| LatencySummary {
                p50: percentile(&latencies_ms, 50.0),
                p99: percentile(&latencies_ms, 99.0),
                max: percentile(&latencies_ms, 100.0),
            }),
            dropped_frames_total: last.map_or(0, |d| d.dropped_frames_total),
            lost_frames_total: last.map_or(0, |d| d.lost_frames_total),
        },
        notes,
    })
}

/// `estimate − truth` per quantity, angles wrapped into (−180°, 180°] (deg, mm).
fn kinematics_error(estimate: &KneeKinematics, truth: &KneeKinematics) -> [f64; 6] {
    let wrap_deg = |a: f64, b: f64| {
        let d = (a - b).rem_euclid(std::f64::consts::TAU);
        let d = if d > std::f64::consts::PI {
            d - std::f64::consts::TAU
        } else {
            d
        };
        d.to_degrees()
    };
    [
        wrap_deg(estimate.flexion_rad, truth.flexion_rad),
        wrap_deg(estimate.varus_rad, truth.varus_rad),
        wrap_deg(estimate.internal_rotation_rad, truth.internal_rotation_rad),
        estimate.lateral_shift_mm - truth.lateral_shift_mm,
        estimate.anterior_drawer_mm - truth.anterior_drawer_mm,
        estimate.distraction_mm - truth.distraction_mm,
    ]
}

fn kinematics_stats(errors: &[[f64; 6]]) -> Option<KinematicsEvaluation> {
    if errors.is_empty() {
        return None;
    }
    let n = errors.len() as f64;
    let column = |k: usize| errors.iter().map(move |e| e[k]);
    let mean: [f64; 6] = std::array::from_fn(|k| column(k).sum::<f64>() / n);
    let sd: [f64; 6] = std::array::from_fn(|k| {
        if errors.len() < 2 {
            0.0
        } else {
            (column(k).map(|v| (v - mean[k]).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        }
    });
    let rmse: [f64; 6] =
        std::array::from_fn(|k| (column(k).map(|v| v * v).sum::<f64>() / n).sqrt());
    let max_abs: [f64; 6] = std::array::from_fn(|k| column(k).fold(0.0_f64, |m, v| m.max(v.abs())));
    Some(KinematicsEvaluation {
        frames: errors.len(),
        mean: KinematicsDof::from_array(mean),
        sd: KinematicsDof::from_array(sd),
        rmse: KinematicsDof::from_array(rmse),
        max_abs: KinematicsDof::from_array(max_abs),
    })
}

impl EvaluationReport {
    /// The report as text tables (Tables I/II layout: rows component × pose kind, columns
    /// DOF; mean ± SD, then RMSE).
    pub fn to_table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{}: {} frames with results, {} with ground truth ({} without a result), {} knee, kinematics in {}",
            self.file.display(),
            self.frames_with_results,
            self.frames_with_ground_truth,
            self.frames_without_result,
            crate::recording::track::side_name(self.side),
            if self.implant_frames_given {
                "the recorded implant frames"
            } else {
                "the models' own axes"
            }
        );
        for note in &self.notes {
            let _ = writeln!(s, "note: {note}");
        }
        let header = |s: &mut String, cols: &[&str]| {
            let _ = write!(
                s,
                "{:<10} {:<13} {:>6} {:>6} |",
                "component", "poses", "frames", "failed"
            );
            for c in cols {
                let _ = write!(s, " {c:>17}");
            }
            s.push('\n');
        };
        let dof = [
            "tx mm",
            "ty mm",
            "tz mm (depth)",
            "rx deg",
            "ry deg",
            "rz deg",
        ];
        for (title, pick) in [("mean ± SD of the error", 0), ("RMSE", 1)] {
            let _ = writeln!(s, "\n{title}");
            header(&mut s, &dof);
            for c in &self.components {
                for (kind, e) in [("conventional", &c.conventional), ("refined", &c.refined)] {
                    let _ = write!(
                        s,
                        "{:<10} {:<13} {:>6} {:>6} |",
                        c.component,
                        kind,
                        e.map_or(0, |e| e.frames),
                        c.frames_failed
                    );
                    for k in 0..6 {
                        let cell = match e {
                            None => "n/a".to_owned(),
                            Some(e) if pick == 0 => {
                                format!("{:+.3} ± {:.3}", e.mean.to_array()[k], e.sd.to_array()[k])
                            }
                            Some(e) => format!("{:.3}", e.rmse.to_array()[k]),
                        };
                        let _ = write!(s, " {cell:>17}");
                    }
                    s.push('\n');
                }
            }
        }
        let _ = writeln!(
            s,
            "\nkinematics (Grood–Suntay, /kinematics) against the truth poses' kinematics"
        );
        kinematics_table(&mut s, &self.kinematics);
        // Only where the session wrote the channel (older recordings, the filter off).
        if self.kinematics_filtered.is_some() {
            let _ = writeln!(
                s,
                "\nfiltered kinematics (/kinematics/filtered) against the truth poses' kinematics"
            );
            kinematics_table(&mut s, &self.kinematics_filtered);
        }
        let p = &self.pipeline;
        match &p.latency_ms {
            Some(l) => {
                let _ = writeln!(
                    s,
                    "\npipeline: capture → recorded p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; dropped {}, lost {}",
                    l.p50, l.p99, l.max, p.dropped_frames_total, p.lost_frames_total
                );
            }
            None => s.push_str("\npipeline: no frames\n"),
        }
        s
    }
}

/// One kinematics accuracy table (mean ± SD, RMSE, max |error| per quantity) into `s`.
fn kinematics_table(s: &mut String, kinematics: &Option<KinematicsEvaluation>) {
    use std::fmt::Write;
    match kinematics {
        None => s.push_str("  no frame with kinematics and ground truth\n"),
        Some(k) => {
            let _ = write!(s, "{:<14} {:>6} |", "", "frames");
            for c in KneeKinematics::COLUMNS {
                let _ = write!(s, " {c:>22}");
            }
            s.push('\n');
            for (name, row) in [
                ("mean ± SD", None),
                ("RMSE", Some(k.rmse)),
                ("max |error|", Some(k.max_abs)),
            ] {
                let _ = write!(s, "{name:<14} {:>6} |", k.frames);
                for i in 0..6 {
                    let cell = match row {
                        None => {
                            format!("{:+.3} ± {:.3}", k.mean.to_array()[i], k.sd.to_array()[i])
                        }
                        Some(r) => format!("{:.3}", r.to_array()[i]),
                    };
                    let _ = write!(s, " {cell:>22}");
                }
                s.push('\n');
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_errors_wrap_across_the_half_turn() {
        let mut a = KneeKinematics::default();
        let mut b = KneeKinematics::default();
        a.internal_rotation_rad = 179f64.to_radians();
        b.internal_rotation_rad = -179f64.to_radians();
        a.distraction_mm = 5.0;
        b.distraction_mm = 4.5;
        let e = kinematics_error(&a, &b);
        assert!((e[2] + 2.0).abs() < 1e-9, "{e:?}");
        assert!((e[5] - 0.5).abs() < 1e-12, "{e:?}");
    }

    #[test]
    fn kinematics_stats_are_mean_sd_rmse_per_column() {
        let errors = [
            [1.0, 0.0, 0.0, 0.0, 0.0, -2.0],
            [3.0, 0.0, 0.0, 0.0, 0.0, 2.0],
        ];
        let k = kinematics_stats(&errors).expect("two frames");
        assert_eq!(k.frames, 2);
        assert!((k.mean.flexion_deg - 2.0).abs() < 1e-12);
        assert!((k.sd.flexion_deg - 2f64.sqrt()).abs() < 1e-12);
        assert!((k.rmse.flexion_deg - 5f64.sqrt()).abs() < 1e-12);
        assert!((k.mean.distraction_mm).abs() < 1e-12);
        assert!((k.rmse.distraction_mm - 2.0).abs() < 1e-12);
        assert!((k.max_abs.distraction_mm - 2.0).abs() < 1e-12);
        assert!(kinematics_stats(&[]).is_none());
    }
}
