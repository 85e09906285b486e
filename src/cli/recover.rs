//! `fluorotrack recover`: finishes a session whose writer died with it (a supervisor killed,
//! a machine that lost power), so that it can be evaluated, replayed and exported.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use fluorotrack::recording::track::recover_session;

/// Arguments of `fluorotrack recover`.
#[derive(Args)]
pub struct RecoverArgs {
    /// The recording the crashed session was writing (its temporary `.NAME.partial-PID`
    /// lies beside it).
    pub file: PathBuf,
}

/// Runs `fluorotrack recover`.
pub fn recover_cmd(args: RecoverArgs) -> Result<()> {
    let report = recover_session(&args.file)
        .with_context(|| format!("cannot recover {}", args.file.display()))?;
    let frames = match (report.frame_indices.first(), report.frame_indices.last()) {
        (Some(first), Some(last)) => format!(
            "{} frames with results (frames {first}–{last}), {} with both poses",
            report.frame_indices.len(),
            report.frames_tracked
        ),
        _ => "no frame results".to_owned(),
    };
    println!(
        "{}: recovered from {} temporary file(s): {frames}; {} raw frames, {} messages",
        args.file.display(),
        report.salvaged_files.len(),
        report.raw_frames,
        report.messages
    );
    for note in &report.notes {
        println!("  {note}");
    }
    Ok(())
}
