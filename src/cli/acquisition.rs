//! `fluorotrack experiment acquisition`: the first frame registered from rough starts.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use fluorotrack::experiment::acquisition::{
    AcquisitionOptions, AcquisitionRow, ComponentOutcome, Outcome, OutcomeCounts, WRONG_DEPTH_MM,
    WRONG_IN_PLANE_MM, WRONG_ROTATION_DEG, acquisition,
};
use fluorotrack::pipeline::supervisor::runtime_root;

use super::run::{LIVE_CONFIG, load_config};

/// Options of `experiment acquisition`.
#[derive(Args)]
pub struct AcquisitionArgs {
    /// Session settings (default: the built-in live default); its capture and start poses
    /// are replaced.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Frames of the synthetic rise each run tracks.
    #[arg(long, default_value_t = 6)]
    pub frames: u64,
    /// Start shifts in the image plane (mm, along x and y each).
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 5.0, 10.0])]
    pub in_plane_mm: Vec<f64>,
    /// Start turns about each camera axis (deg).
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 5.0, 10.0])]
    pub rotation_deg: Vec<f64>,
    /// Start shifts in depth (mm).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true, default_values_t = [-40.0, -20.0, 0.0, 20.0, 40.0])]
    pub depth_mm: Vec<f64>,
    /// Keep each start's recording in this directory (`start-K.mcap`, K the row's number
    /// from 0); it must not hold such files already.
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn cell(c: &ComponentOutcome) -> String {
    let figure = |v: Option<f64>| v.map_or_else(|| "–".to_owned(), |v| format!("{v:.2}"));
    let label = match (c.outcome, c.acquired_on_frame) {
        (Outcome::AcquiredLate, Some(k)) => format!("on frame {k}"),
        (o, _) => o.label().to_owned(),
    };
    format!(
        "{:<13} {}/{} {:>6} {:>5} {:>5}",
        label,
        c.frames_tracked,
        c.frames_tracked + c.frames_failed,
        figure(c.depth_rmse_mm),
        figure(c.in_plane_rmse_mm),
        figure(c.rotation_rmse_deg),
    )
}

fn row_line(r: &AcquisitionRow) -> String {
    let o = &r.offset;
    format!(
        "{:>+6.1} {:>+6.1} {:>+6.1} {:>+6.1} {:>+6.1} | {} | {}",
        o.in_plane_mm[0],
        o.in_plane_mm[1],
        o.rotation_deg[0],
        o.rotation_deg[1],
        o.depth_mm,
        cell(&r.components[0]),
        cell(&r.components[1]),
    )
}

/// `fluorotrack experiment acquisition`.
pub fn acquisition_cmd(args: AcquisitionArgs) -> Result<()> {
    let (path, _, config) = load_config(args.config.as_deref(), &LIVE_CONFIG)?;
    let options = AcquisitionOptions {
        frames: args.frames,
        in_plane_mm: args.in_plane_mm,
        rotation_deg: args.rotation_deg,
        depth_mm: args.depth_mm,
        keep: args.keep.clone(),
    };
    let runs = options.in_plane_mm.len() * options.rotation_deg.len() * options.depth_mm.len();
    if let Some(keep) = &options.keep
        && let Some(k) = (0..runs).find(|k| keep.join(format!("start-{k}.mcap")).exists())
    {
        bail!(
            "{} already holds start-{k}.mcap: keep the recordings in an empty directory",
            keep.display()
        );
    }
    // Named as a session's directory, so that the next session cleans it up if this
    // process dies before it does.
    let dir = runtime_root().join(format!("session-{}-acquisition", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let bar = super::synth::progress_bar(runs as u64, "starts");
    let result = acquisition(&config, &options, &dir, |_| bar.inc(1));
    bar.finish_and_clear();
    // Scratch only: what is left is the runs' session directories.
    let _ = std::fs::remove_dir_all(&dir);
    let report = result.with_context(|| format!("acquisition with {}", path.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{} starts off frame 0's truth (settings: {}), {} frames each (the turn about z is the one about x); outcome (a frame is wrong beyond {WRONG_DEPTH_MM} mm depth, {WRONG_IN_PLANE_MM} mm in-plane or {WRONG_ROTATION_DEG}° about an axis; acquired on frame k: every frame right from k on), frames tracked, RMSE depth / in-plane (mm) / largest rotation (deg):",
        report.rows.len(),
        path.display(),
        report.frames
    );
    println!(
        "{:>6} {:>6} {:>6} {:>6} {:>6} | {:<36} | {:<36}",
        "x mm", "y mm", "rx°", "ry°", "z mm", "femoral", "tibial"
    );
    for r in &report.rows {
        println!("{}", row_line(r));
    }
    let counts = |name: &str, c: &OutcomeCounts| {
        println!(
            "{name}: {} acquired on frame 0, {} on a later frame, {} wrong at the end",
            c.acquired, c.acquired_late, c.wrong
        );
    };
    counts("femoral", &report.femoral);
    counts("tibial", &report.tibial);
    println!(
        "both components right on every frame: {} of {}",
        report.both_acquired,
        report.rows.len()
    );
    Ok(())
}
