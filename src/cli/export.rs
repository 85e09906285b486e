//! `fluorotrack export`: the lab files of any tracked recording (a live `run`, a `replay`, a
//! `soak`, a `track`), for JointTrack and a spreadsheet.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use fluorotrack::files::write_atomically;
use fluorotrack::recording::track::TrackedRecording;

/// Arguments of `fluorotrack export`.
#[derive(Args)]
pub struct ExportArgs {
    /// A tracked recording.
    pub file: PathBuf,
    /// Write `femoral.jts`, `tibial.jts` (`JT_EULER_312`, one row per frame, `NOT_OPTIMIZED`
    /// where there is no refined pose), `kinematics.csv` and `fits.csv` (per frame: its file,
    /// RMSD, iterations, points, start, why a fit failed, latency) here.
    #[arg(long)]
    pub out_dir: PathBuf,
    /// Replace files of those names in the directory.
    #[arg(long)]
    pub force: bool,
}

/// Runs `fluorotrack export`.
pub fn export_cmd(args: ExportArgs) -> Result<()> {
    if args.out_dir.exists() && !args.out_dir.is_dir() {
        bail!(
            "--out-dir {} is not a directory (the lab files go into it)",
            args.out_dir.display()
        );
    }
    let names = ["femoral.jts", "tibial.jts", "kinematics.csv", "fits.csv"];
    let paths = names.map(|n| args.out_dir.join(n));
    if let Some(p) = paths.iter().find(|p| p.exists() && !args.force) {
        bail!("{} exists; pass --force to replace it", p.display());
    }
    let recording = TrackedRecording::open(&args.file)
        .with_context(|| format!("cannot open {}", args.file.display()))?;
    let files = recording
        .lab_files()
        .with_context(|| format!("cannot read the results of {}", args.file.display()))?;
    if files.recorded == 0 {
        bail!(
            "{}: the recording holds no tracked frames",
            args.file.display()
        );
    }
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("creating {}", args.out_dir.display()))?;
    let texts = [
        &files.femoral_jts,
        &files.tibial_jts,
        &files.kinematics_csv,
        &files.fits_csv,
    ];
    for (p, text) in paths.iter().zip(texts) {
        write_atomically(p, text.as_bytes()).with_context(|| format!("writing {}", p.display()))?;
    }
    println!(
        "{}: {} rows (frames 0–{}), {} recorded; refined poses: femoral {}, tibial {}",
        args.file.display(),
        files.rows,
        files.rows - 1,
        files.recorded,
        files.tracked[0],
        files.tracked[1]
    );
    for p in &paths {
        println!("  wrote {}", p.display());
    }
    Ok(())
}
