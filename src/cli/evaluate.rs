//! `fluorotrack evaluate`: accuracy of a tracked recording against its ground truth.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use fluorotrack::evaluate::evaluate_recording;

/// Arguments of `fluorotrack evaluate`.
#[derive(Args)]
pub struct EvaluateArgs {
    /// A tracked recording with ground truth (a tracked synthetic or replayed session).
    pub file: PathBuf,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    pub json: bool,
}

/// Runs `fluorotrack evaluate`.
pub fn evaluate_cmd(args: EvaluateArgs) -> Result<()> {
    let report = evaluate_recording(&args.file)
        .with_context(|| format!("cannot evaluate {}", args.file.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.to_table());
    }
    Ok(())
}
