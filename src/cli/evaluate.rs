//! `fluorotrack evaluate`: accuracy of a tracked recording against its ground truth.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use fluorotrack::evaluate::evaluate_recording;
use fluorotrack::recording::track::{RecordedComponent, RecordedFrame, TrackedRecording};

/// Arguments of `fluorotrack evaluate`.
#[derive(Args)]
pub struct EvaluateArgs {
    /// A tracked recording with ground truth (a tracked synthetic or replayed session).
    pub file: PathBuf,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Also list every frame: RMSD, iterations, points, why a fit failed, stage times and
    /// end-to-end latency (works on recordings without ground truth too).
    #[arg(long)]
    pub frames: bool,
}

/// Runs `fluorotrack evaluate`.
pub fn evaluate_cmd(args: EvaluateArgs) -> Result<()> {
    if args.frames {
        let recording = TrackedRecording::open(&args.file)
            .with_context(|| format!("cannot open {}", args.file.display()))?;
        let frames = recording
            .frames()
            .with_context(|| format!("cannot read the frames of {}", args.file.display()))?;
        print!("{}", frames_table(&frames));
    }
    let report = evaluate_recording(&args.file)
        .with_context(|| format!("cannot evaluate {}", args.file.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.to_table());
    }
    Ok(())
}

/// One line per frame; stage times in ms, in pipeline order.
fn frames_table(frames: &[RecordedFrame]) -> String {
    let component = |c: &RecordedComponent| {
        let result = match &c.failure {
            Some(why) => format!("failed: {why}"),
            None => format!(
                "rmsd {:.3}→{:.3} mm, {} it, {}/{} pts",
                c.conventional_rmsd_mm, c.rmsd_mm, c.iterations, c.points, c.contour_points
            ),
        };
        match &c.start {
            Some(start) => format!("{result}; start: {start}"),
            None => result,
        }
    };
    let mut out = String::new();
    for f in frames {
        let stages = f
            .diagnostics
            .stage_latency_ns
            .iter()
            .map(|(stage, ns)| format!("{stage} {:.1}", *ns as f64 * 1e-6))
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(
            out,
            "frame {:>5}  latency {:>7.1} ms  dropped {:>3}  lost {:>3}\n  femoral: {}\n  tibial:  {}\n  stages (ms): {}{}",
            f.frame_index,
            f.diagnostics.capture_to_record_ns as f64 * 1e-6,
            f.diagnostics.dropped_frames_total,
            f.diagnostics.lost_frames_total,
            component(&f.femoral),
            component(&f.tibial),
            stages,
            f.diagnostics
                .note
                .as_ref()
                .map(|n| format!("\n  note: {n}"))
                .unwrap_or_default(),
        );
    }
    out
}
