//! `fluorotrack track --images …`: the streaming tracker over a folder of lab frames, with
//! JointTrack files in and out (issue 5, item 7).
//!
//! The frames are checked before anything runs (every file must decode and have the
//! calibration's size), the pipeline then runs with back-pressure (nothing dropped, poses
//! independent of timing), and the finished recording is read back into one
//! `JT_EULER_312` row per frame and component. A frame whose refined pose is missing — the
//! registration or the depth refinement was refused, the track was lost, the frame was
//! skipped — is written as JointTrack Auto's `NOT_OPTIMIZED` row, never as the conventional
//! pose or the prediction, so row k stays frame k and a reader can tell which are measured.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::Serialize;

use fluorotrack::evaluate::evaluate_recording;
use fluorotrack::files::write_atomically;
use fluorotrack::imaging::jointtrack::{read_euler312_rows, write_euler312_rows};
use fluorotrack::kinematics::{ImplantFrames, KinematicsRow, KneeKinematics, Side, kinematics_csv};
use fluorotrack::model::{self, Component, LengthUnit, Winding, stl};
use fluorotrack::pipeline::capture::{CaptureConfig, CaptureItem, OpenOptions, open_source};
use fluorotrack::pipeline::session::{DistortionSource, prepare, run_in_process_with};
use fluorotrack::pipeline::supervisor::{clean_stale_sessions, runtime_root, supervise_with};
use fluorotrack::pose::{Pose, euler312_from_pose};
use fluorotrack::recording::track::{RecordedComponent, TrackedRecording};

use super::run::{IMAGE_SEQUENCE_CONFIG, RunProgress, load_config, out_stem, refuse_existing};

/// Options of `track`.
#[derive(Args)]
pub struct TrackArgs {
    /// Frames: a directory (its `frames.csv` files if it has one, else every .tif/.tiff/.png
    /// in natural name order) or a glob such as `trial3/*.tif`.
    #[arg(long)]
    pub images: String,
    /// `JT_INTCALIB` (or TOML `[fluoroscope]`) calibration of the frames.
    #[arg(long)]
    pub calibration: PathBuf,
    /// Femoral component STL.
    #[arg(long)]
    pub femoral: PathBuf,
    /// Tibial component STL.
    #[arg(long)]
    pub tibial: PathBuf,
    /// Femoral start pose of the first frame (`JT_EULER_312`, first row).
    #[arg(long)]
    pub init_femoral: PathBuf,
    /// Tibial start pose of the first frame (`JT_EULER_312`, first row).
    #[arg(long)]
    pub init_tibial: PathBuf,
    /// Output recording (MCAP).
    #[arg(long)]
    pub out: PathBuf,
    /// Write `DIR/femoral.jts` and `DIR/tibial.jts` (one row per frame) and
    /// `DIR/kinematics.csv` (per-frame and filtered knee kinematics) here.
    #[arg(long)]
    pub jts_dir: PathBuf,
    /// Which knee (default: the config's).
    #[arg(long, value_enum)]
    pub side: Option<Side>,
    /// The models' anatomical frames, the axes of the kinematics: a TOML file with tables
    /// `[femoral]` and `[tibial]`, each with `origin_mm`, `anterior` and `proximal` in model
    /// coordinates (mm after `--units`), e.g. `configs/jtml_kneel1_frames.toml`. X is not
    /// given: it is anterior × proximal, lateral on a right knee and medial on a left one (set
    /// `--side left`; never flip an axis). The origins set the translations. Default: the
    /// config's `[implant_frames]`, else the models' own axes (X medio-lateral, Y anterior,
    /// Z proximal). The JTS poses are in model coordinates either way.
    #[arg(long)]
    pub implant_frames: Option<PathBuf>,
    /// Tracking settings (default: the built-in `configs/image_sequence.toml`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Distortion correction: `none` (frames already corrected), `grid` (from the folder's
    /// bead-grid frame) or a `calibrate distortion` TOML file (default: the config's).
    #[arg(long)]
    pub distortion: Option<String>,
    /// Units of the STL files.
    #[arg(long, value_enum, default_value_t = LengthUnit::Mm)]
    pub units: LengthUnit,
    /// Triangle winding of the STL files (the JTML models need `reverse`).
    #[arg(long, value_enum, default_value_t = Winding::Outward)]
    pub winding: Winding,
    /// Reference femoral poses (`JT_EULER_312`, row k = frame k) to compare with.
    #[arg(long)]
    pub reference_femoral: Option<PathBuf>,
    /// Reference tibial poses.
    #[arg(long)]
    pub reference_tibial: Option<PathBuf>,
    /// Track the readable frames when some files cannot be read (their rows are
    /// `NOT_OPTIMIZED`) instead of refusing the folder.
    #[arg(long)]
    pub skip_unreadable: bool,
    /// Threads instead of processes.
    #[arg(long)]
    pub in_process: bool,
    /// Replace existing outputs (the MCAP and both JTS files).
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// A pose as the JointTrack files spell it.
#[derive(Debug, Clone, Copy, Serialize)]
struct JtPose {
    translation_mm: [f64; 3],
    /// z, x, y (degrees), `JT_EULER_312`.
    euler312_deg: [f64; 3],
}

impl From<&Pose> for JtPose {
    fn from(p: &Pose) -> Self {
        let (t, z, x, y) = euler312_from_pose(p);
        Self {
            translation_mm: [t.x, t.y, t.z],
            euler312_deg: [z.to_degrees(), x.to_degrees(), y.to_degrees()],
        }
    }
}

/// A tracked pose against the reference pose of its frame.
#[derive(Debug, Clone, Copy, Serialize)]
struct PoseDifference {
    /// In-plane (camera x, y) translation difference (mm).
    in_plane_mm: f64,
    /// Depth difference, tracked − reference distance from the focus (mm; + = farther).
    depth_mm: f64,
    /// Euler angle differences z, x, y (degrees, wrapped to ±180).
    euler312_deg: [f64; 3],
    /// Angle of the relative rotation (degrees).
    rotation_deg: f64,
}

fn difference(tracked: &Pose, reference: &Pose) -> PoseDifference {
    let (a, b) = (JtPose::from(tracked), JtPose::from(reference));
    let d = tracked.translation.vector - reference.translation.vector;
    let wrap = |x: f64| (x + 180.0).rem_euclid(360.0) - 180.0;
    PoseDifference {
        in_plane_mm: d.x.hypot(d.y),
        // Objects lie at negative z: farther from the focus is more negative.
        depth_mm: -d.z,
        euler312_deg: [0, 1, 2].map(|i| wrap(a.euler312_deg[i] - b.euler312_deg[i])),
        rotation_deg: tracked.rotation.angle_to(&reference.rotation).to_degrees(),
    }
}

/// One component of one frame.
#[derive(Debug, Clone, Serialize)]
struct ComponentRow {
    /// The refined pose written to the JTS file (None: a `NOT_OPTIMIZED` row).
    pose: Option<JtPose>,
    /// RMSD of the refined fit (mm).
    rmsd_mm: Option<f64>,
    /// Contour points registered.
    points: u32,
    /// Why there is no pose.
    failure: Option<String>,
    /// Against the reference row of the frame, when given.
    vs_reference: Option<PoseDifference>,
}

/// One frame.
#[derive(Debug, Clone, Serialize)]
struct FrameRow {
    frame: u64,
    file: String,
    femoral: ComponentRow,
    tibial: ComponentRow,
}

/// Accuracy of one component over the frames with both a pose and a reference row.
#[derive(Debug, Clone, Serialize)]
struct ReferenceSummary {
    component: &'static str,
    reference: PathBuf,
    frames_compared: usize,
    in_plane_rmse_mm: f64,
    depth_rmse_mm: f64,
    depth_mean_mm: f64,
    euler312_rmse_deg: [f64; 3],
    rotation_max_deg: f64,
}

/// Per-frame kinematics against those of the reference poses (both components' rows), in the
/// recording's implant frames.
#[derive(Debug, Clone, Serialize)]
struct KinematicsReference {
    frames_compared: usize,
    /// One per quantity, in [`KneeKinematics::COLUMNS`] order.
    quantities: Vec<QuantityDifference>,
}

/// Tracked − reference of one kinematic quantity over the frames compared.
#[derive(Debug, Clone, Serialize)]
struct QuantityDifference {
    /// Column name, with its unit (`flexion_deg`, `lateral_shift_mm`, …).
    quantity: &'static str,
    rmse: f64,
    mean: f64,
}

/// What `track --json` prints.
#[derive(Debug, Serialize)]
struct TrackSummary {
    recording: PathBuf,
    femoral_jts: PathBuf,
    tibial_jts: PathBuf,
    kinematics_csv: PathBuf,
    frames: usize,
    femoral_tracked: usize,
    tibial_tracked: usize,
    wall_s: f64,
    pipeline: serde_json::Value,
    rows: Vec<FrameRow>,
    reference: Vec<ReferenceSummary>,
    /// With both reference files.
    kinematics_vs_reference: Option<KinematicsReference>,
}

/// A frame file as the capture adapter lists it.
struct ScannedFrame {
    index: u64,
    path: String,
    problem: Option<String>,
    size_px: Option<(u32, u32)>,
}

/// What [`scan_frames`] found.
struct Scan {
    frames: Vec<ScannedFrame>,
    /// The calibration's frame size (JointTrack files carry none: the first frame's).
    scope: Option<(u32, u32)>,
}

/// Opens the source the way the pipeline will and reads every item once: the files in the
/// adapter's order, and every one that cannot be read or has another size. Side files
/// (calibration, models, start poses) are checked by the same open.
fn scan_frames(capture: &CaptureConfig) -> Result<Scan> {
    let mut source =
        open_source(capture, &OpenOptions::default()).context("opening the image sequence")?;
    let scope = source
        .session_context()
        .scope
        .map(|s| (s.width_px, s.height_px));
    let bar = super::synth::progress_bar(
        source.session_context().frame_count.unwrap_or(0),
        "checking frames",
    );
    let mut frames = Vec::new();
    while let Some(item) = source.next_item().context("reading the image sequence")? {
        bar.inc(1);
        frames.push(match item {
            CaptureItem::Frame(f) => ScannedFrame {
                index: f.frame_index,
                path: f.source,
                problem: None,
                size_px: Some((f.frame.width, f.frame.height)),
            },
            CaptureItem::Bad {
                frame_index,
                source,
                reason,
                ..
            } => ScannedFrame {
                index: frame_index,
                path: source,
                problem: Some(reason),
                size_px: None,
            },
        });
    }
    bar.finish_and_clear();
    Ok(Scan { frames, scope })
}

/// The meshes as the pipeline takes them (mm, outward-wound), written as binary STL into
/// `dir`; errors name the file.
fn normalised_models(args: &TrackArgs, dir: &Path) -> Result<[PathBuf; 2]> {
    let mut out = Vec::new();
    for (c, path) in [
        (Component::Femoral, &args.femoral),
        (Component::Tibial, &args.tibial),
    ] {
        let (mesh, _) = model::load_implant(path, args.units, args.winding).with_context(|| {
            format!(
                "loading the {} model {} (--units {:?}, --winding {:?})",
                c.name(),
                path.display(),
                args.units,
                args.winding
            )
        })?;
        let p = dir.join(format!("{}.stl", c.name()));
        stl::write_binary(&p, &mesh, &format!("{} from {}", c.name(), path.display()))
            .with_context(|| format!("writing {}", p.display()))?;
        out.push(p);
    }
    Ok([out[0].clone(), out[1].clone()])
}

fn distortion_source(s: &str) -> DistortionSource {
    match s {
        "none" => DistortionSource::None,
        "grid" => DistortionSource::Grid,
        path => DistortionSource::File(PathBuf::from(path)),
    }
}

/// Removes the work directory however the command ends.
struct WorkDir(PathBuf);

impl Drop for WorkDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Runs `track`.
pub fn track_cmd(args: TrackArgs) -> Result<()> {
    let started = Instant::now();
    let (_, _, mut config) = load_config(args.config.as_deref(), &IMAGE_SEQUENCE_CONFIG)?;
    let jts = [
        args.jts_dir.join("femoral.jts"),
        args.jts_dir.join("tibial.jts"),
    ];
    let kinematics_csv_path = args.jts_dir.join("kinematics.csv");
    refuse_existing(&args.out, args.force)?;
    if args.jts_dir.exists() && !args.jts_dir.is_dir() {
        bail!(
            "--jts-dir {} is not a directory (the pose files go into it)",
            args.jts_dir.display()
        );
    }
    // Read now, not after the whole sequence is tracked: a bad reference file is an error
    // before any work, not after it.
    let references = [&args.reference_femoral, &args.reference_tibial].map(|r| {
        r.as_ref()
            .map(|p| read_euler312_rows(p).map(|rows| (p.clone(), rows)))
            .transpose()
    });
    let [ref_femoral, ref_tibial] = references;
    let references = [ref_femoral?, ref_tibial?];
    for p in jts.iter().chain([&kinematics_csv_path]) {
        if p.exists() && !args.force {
            bail!("{} exists; pass --force to replace it", p.display());
        }
    }
    for (what, p) in [
        ("calibration", &args.calibration),
        ("femoral start pose", &args.init_femoral),
        ("tibial start pose", &args.init_tibial),
    ] {
        if !p.is_file() {
            bail!("{what} {}: no such file", p.display());
        }
    }
    if let Some(side) = args.side {
        config.side = Some(side);
    }
    if let Some(p) = &args.implant_frames {
        let text = fluorotrack::files::read_text_bounded(p, fluorotrack::files::MAX_TEXT_BYTES)
            .with_context(|| format!("reading the implant frames {}", p.display()))?;
        let frames = ImplantFrames::parse_toml(&text)
            .map_err(|e| anyhow::anyhow!("implant frames {}: {e}", p.display()))?;
        config.implant_frames = Some(frames);
    }
    if config.implant_frames.is_none() {
        tracing::info!(
            "kinematics in the models' own axes (X medio-lateral, Y anterior, Z proximal); \
             give --implant-frames if the models are built in other coordinates"
        );
    }
    if let Some(d) = &args.distortion {
        config.distortion = distortion_source(d);
    }
    let root = runtime_root();
    let cleaned = clean_stale_sessions(&root);
    if cleaned > 0 {
        tracing::info!("removed {cleaned} stale session(s) of dead runs");
    }
    let work = WorkDir(root.join(format!(
        "track-{}-{}",
        std::process::id(),
        out_stem(&args.out)
    )));
    std::fs::create_dir_all(&work.0).with_context(|| format!("creating {}", work.0.display()))?;
    let [femoral_stl, tibial_stl] = normalised_models(&args, &work.0)?;
    let (fps, bits, grid_frame, grid_pitch_mm) = match &config.capture {
        CaptureConfig::Images {
            fps,
            bits,
            grid_frame,
            grid_pitch_mm,
            ..
        } => (*fps, *bits, grid_frame.clone(), *grid_pitch_mm),
        _ => (None, None, None, None),
    };
    config.capture = CaptureConfig::Images {
        path: args.images.clone(),
        fps,
        bits,
        calibration: Some(args.calibration.clone()),
        grid_frame,
        grid_pitch_mm,
        femoral: Some(femoral_stl),
        tibial: Some(tibial_stl),
        init_femoral: Some(args.init_femoral.clone()),
        init_tibial: Some(args.init_tibial.clone()),
    };
    // Start poses come from the pose files the flags name, never from the config.
    config.initial = Default::default();

    let Scan {
        frames,
        scope: scope_size,
    } = scan_frames(&config.capture)?;
    let bad: Vec<&ScannedFrame> = frames.iter().filter(|f| f.problem.is_some()).collect();
    if !bad.is_empty() && !args.skip_unreadable {
        let list: Vec<String> = bad
            .iter()
            .map(|f| format!("{}: {}", f.path, f.problem.as_deref().unwrap_or("")))
            .collect();
        bail!(
            "{} of {} frames cannot be used (pass --skip-unreadable to track the others):\n  {}",
            bad.len(),
            frames.len(),
            list.join("\n  ")
        );
    }
    let Some(first) = frames.iter().find(|f| f.size_px.is_some()) else {
        bail!("{}: no frame can be read", args.images);
    };
    let frame_size = first.size_px.unwrap_or_default();
    if let Some(size) = scope_size
        && size != frame_size
    {
        bail!(
            "{}: the calibration is for {}×{} pixel frames but {} is {}×{}",
            args.calibration.display(),
            size.0,
            size.1,
            first.path,
            frame_size.0,
            frame_size.1
        );
    }

    // The recording carries the settings it ran with, flags applied.
    let config_toml = toml::to_string(&config).context("serialising the run config")?;
    let session_dir = work.0.join("session");
    let plan =
        prepare(&config, &config_toml, &args.out, &session_dir).context("preparing the session")?;
    let stop = Arc::new(AtomicBool::new(false));
    super::console::stop_on_signals(&stop)?;
    tracing::info!(
        "session {}: {} → {} ({})",
        plan.id,
        plan.source,
        args.out.display(),
        if args.in_process {
            "threads"
        } else {
            "processes"
        }
    );
    let mut progress = RunProgress::new(Some(frames.len() as u64), "tracking");
    let result = if args.in_process {
        run_in_process_with(&plan, stop, &mut progress).map(|s| serde_json::json!({ "session": s }))
    } else {
        let exe = std::env::current_exe().context("locating the fluorotrack binary")?;
        supervise_with(&plan, &exe, stop, &mut progress)
            .map(|r| serde_json::json!({ "supervisor": r }))
    };
    let _ = progress.finish();
    let pipeline = result.context("running the pipeline")?;
    if !args.out.is_file() {
        bail!("the recorder did not finish {}", args.out.display());
    }

    let recording = TrackedRecording::open(&args.out)
        .with_context(|| format!("reading back {}", args.out.display()))?;
    let recorded: HashMap<u64, _> = recording
        .frames()
        .with_context(|| format!("reading back {}", args.out.display()))?
        .into_iter()
        .map(|f| (f.frame_index, f))
        .collect();

    let component_row = |k: usize, c: Option<&RecordedComponent>, i: usize| -> ComponentRow {
        let Some(c) = c else {
            return ComponentRow {
                pose: None,
                rmsd_mm: None,
                points: 0,
                failure: Some("not in the recording".into()),
                vs_reference: None,
            };
        };
        let reference = references[i]
            .as_ref()
            .and_then(|(_, rows)| rows.get(k).copied().flatten());
        ComponentRow {
            pose: c.refined.as_ref().map(JtPose::from),
            rmsd_mm: c.refined.map(|_| c.rmsd_mm),
            points: c.points,
            failure: if c.refined.is_some() {
                None
            } else {
                Some(
                    c.failure
                        .clone()
                        .unwrap_or_else(|| "no refined pose".into()),
                )
            },
            vs_reference: c
                .refined
                .as_ref()
                .zip(reference.as_ref())
                .map(|(t, r)| difference(t, r)),
        }
    };
    // The references' kinematics read in the same implant frames as the tracker's.
    let knee = recording
        .knee_joint()
        .with_context(|| format!("reading back {}", args.out.display()))?;
    let mut kinematics_errors: Vec<[f64; 6]> = Vec::new();
    let mut rows = Vec::new();
    let mut kinematics_rows = Vec::new();
    let mut poses: [Vec<Option<Pose>>; 2] = [Vec::new(), Vec::new()];
    for (k, f) in frames.iter().enumerate() {
        let rec = recorded.get(&f.index);
        let file = fluorotrack::files::frame_file_name(&f.path);
        let mut femoral = component_row(k, rec.map(|r| &r.femoral), 0);
        let mut tibial = component_row(k, rec.map(|r| &r.tibial), 1);
        if let Some(why) = &f.problem {
            femoral.failure = Some(format!("unreadable: {why}"));
            tibial.failure = Some(format!("unreadable: {why}"));
        }
        poses[0].push(rec.and_then(|r| r.femoral.refined));
        poses[1].push(rec.and_then(|r| r.tibial.refined));
        let reference_of = |i: usize| {
            references[i]
                .as_ref()
                .and_then(|(_, rows)| rows.get(k).copied().flatten())
        };
        if let (Some(measured), Some(f_ref), Some(t_ref)) = (
            rec.and_then(|r| r.kinematics),
            reference_of(0),
            reference_of(1),
        ) {
            let truth = knee.kinematics(&f_ref, &t_ref).as_deg_mm();
            let mut e = measured.as_deg_mm();
            for (q, (v, t)) in e.iter_mut().zip(truth).enumerate() {
                *v -= t;
                if q < 3 {
                    *v = (*v + 180.0).rem_euclid(360.0) - 180.0;
                }
            }
            kinematics_errors.push(e);
        }
        kinematics_rows.push(KinematicsRow {
            frame: f.index,
            file: file.clone(),
            measured: rec.and_then(|r| r.kinematics),
            filtered: rec.and_then(|r| r.kinematics_filtered),
        });
        rows.push(FrameRow {
            frame: f.index,
            file,
            femoral,
            tibial,
        });
    }
    std::fs::create_dir_all(&args.jts_dir)
        .with_context(|| format!("creating {}", args.jts_dir.display()))?;
    for (p, rows) in jts.iter().zip(&poses) {
        write_euler312_rows(p, rows).with_context(|| format!("writing {}", p.display()))?;
    }
    write_atomically(
        &kinematics_csv_path,
        kinematics_csv(&kinematics_rows).as_bytes(),
    )
    .with_context(|| format!("writing {}", kinematics_csv_path.display()))?;

    let reference: Vec<ReferenceSummary> = [Component::Femoral, Component::Tibial]
        .into_iter()
        .enumerate()
        .filter_map(|(i, c)| {
            let (path, _) = references[i].as_ref()?;
            let diffs: Vec<PoseDifference> = rows
                .iter()
                .filter_map(|r| {
                    if i == 0 {
                        r.femoral.vs_reference
                    } else {
                        r.tibial.vs_reference
                    }
                })
                .collect();
            Some(summarise(c, path, &diffs))
        })
        .collect();
    let tracked = |i: usize| poses[i].iter().filter(|p| p.is_some()).count();
    let summary = TrackSummary {
        recording: args.out.clone(),
        femoral_jts: jts[0].clone(),
        tibial_jts: jts[1].clone(),
        kinematics_csv: kinematics_csv_path,
        frames: frames.len(),
        femoral_tracked: tracked(0),
        tibial_tracked: tracked(1),
        wall_s: started.elapsed().as_secs_f64(),
        pipeline,
        rows,
        reference,
        kinematics_vs_reference: (!kinematics_errors.is_empty()).then(|| {
            let n = kinematics_errors.len() as f64;
            KinematicsReference {
                frames_compared: kinematics_errors.len(),
                quantities: KneeKinematics::COLUMNS
                    .iter()
                    .enumerate()
                    .map(|(q, &quantity)| QuantityDifference {
                        quantity,
                        rmse: rms(kinematics_errors.iter().map(|e| e[q])),
                        mean: kinematics_errors.iter().map(|e| e[q]).sum::<f64>() / n,
                    })
                    .collect(),
            }
        }),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary);
        // Frames with ground truth (rare for lab folders) also get the evaluate table.
        if let Ok(report) = evaluate_recording(&args.out) {
            println!("{}", report.to_table());
        }
    }
    Ok(())
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x * x;
        n += 1;
    }
    if n == 0 {
        f64::NAN
    } else {
        (s / n as f64).sqrt()
    }
}

fn summarise(c: Component, path: &Path, d: &[PoseDifference]) -> ReferenceSummary {
    let n = d.len();
    ReferenceSummary {
        component: c.name(),
        reference: path.to_path_buf(),
        frames_compared: n,
        in_plane_rmse_mm: rms(d.iter().map(|x| x.in_plane_mm)),
        depth_rmse_mm: rms(d.iter().map(|x| x.depth_mm)),
        depth_mean_mm: if n == 0 {
            f64::NAN
        } else {
            d.iter().map(|x| x.depth_mm).sum::<f64>() / n as f64
        },
        euler312_rmse_deg: [0, 1, 2].map(|k| rms(d.iter().map(|x| x.euler312_deg[k]))),
        rotation_max_deg: d.iter().map(|x| x.rotation_deg).fold(f64::NAN, f64::max),
    }
}

fn print_component(name: &str, c: &ComponentRow) {
    match (&c.pose, &c.failure) {
        (Some(p), _) => {
            let [x, y, z] = p.translation_mm;
            let [rz, rx, ry] = p.euler312_deg;
            let vs = c
                .vs_reference
                .map(|d| {
                    format!(
                        "   vs reference: in-plane {:.2} mm, depth {:+.2} mm, rotation {:.2}°",
                        d.in_plane_mm, d.depth_mm, d.rotation_deg
                    )
                })
                .unwrap_or_default();
            println!(
                "    {name:<8} x {x:9.3} y {y:9.3} z {z:10.3} mm  z_rot {rz:8.3} x_rot {rx:8.3} y_rot {ry:8.3}°  RMSD {:.3} mm ({} points){vs}",
                c.rmsd_mm.unwrap_or(f64::NAN),
                c.points
            );
        }
        (None, why) => println!(
            "    {name:<8} NOT_OPTIMIZED: {}",
            why.as_deref().unwrap_or("no refined pose")
        ),
    }
}

fn print_summary(s: &TrackSummary) {
    println!(
        "{} frames in {:.1} s: femoral {} tracked, tibial {} tracked",
        s.frames, s.wall_s, s.femoral_tracked, s.tibial_tracked
    );
    for r in &s.rows {
        println!("  frame {} ({})", r.frame, r.file);
        print_component("femoral", &r.femoral);
        print_component("tibial", &r.tibial);
    }
    let failed: Vec<String> = s
        .rows
        .iter()
        .flat_map(|r| {
            [("femoral", &r.femoral), ("tibial", &r.tibial)]
                .into_iter()
                .filter(|(_, c)| c.pose.is_none())
                .map(move |(n, _)| format!("{} {n}", r.file))
        })
        .collect();
    if !failed.is_empty() {
        println!(
            "written as NOT_OPTIMIZED rows (no refined pose): {}",
            failed.join(", ")
        );
    }
    for r in &s.reference {
        if r.frames_compared == 0 {
            println!(
                "{} vs {}: no frame with both a tracked pose and a reference row",
                r.component,
                r.reference.display()
            );
            continue;
        }
        println!(
            "{} vs {} ({} frames): in-plane RMSE {:.2} mm, depth RMSE {:.2} mm (mean {:+.2}, + = farther), \
             rotation RMSE z {:.2}° x {:.2}° y {:.2}°, largest rotation difference {:.2}°",
            r.component,
            r.reference.display(),
            r.frames_compared,
            r.in_plane_rmse_mm,
            r.depth_rmse_mm,
            r.depth_mean_mm,
            r.euler312_rmse_deg[0],
            r.euler312_rmse_deg[1],
            r.euler312_rmse_deg[2],
            r.rotation_max_deg
        );
    }
    if let Some(k) = &s.kinematics_vs_reference {
        let cells: Vec<String> = k
            .quantities
            .iter()
            .map(|q| format!("{} {:.2} ({:+.2})", q.quantity, q.rmse, q.mean))
            .collect();
        println!(
            "kinematics vs the references' ({} frames), RMSE (mean): {}",
            k.frames_compared,
            cells.join(", ")
        );
    }
    println!(
        "poses: {}, {}; kinematics: {}; recording: {}",
        s.femoral_jts.display(),
        s.tibial_jts.display(),
        s.kinematics_csv.display(),
        s.recording.display()
    );
}
