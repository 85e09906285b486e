//! The `fluorotrack` command line.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use fluorotrack::depth::DepthStrategy;
use fluorotrack::experiment::paper_sim::{self, ComponentInput, PaperSimSettings};
use fluorotrack::model::{self, Component, LengthUnit, TriMesh, Winding};
use fluorotrack::registration::Method;
use fluorotrack::registration::distance_map::{DistanceMap, DistanceMapParams};
use fluorotrack::registration::lm::Robust;
use fluorotrack::synthetic::silhouette::ContourPrecision;

mod cli;

#[derive(Parser)]
#[command(
    name = "fluorotrack",
    version,
    about = "6-DOF knee-implant tracking from single-plane fluoroscopy (Yamazaki et al. 2004)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once at start-up: the size of the largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Reproduce the paper's experiments.
    #[command(subcommand)]
    Experiment(ExperimentCommand),
    /// Synthetic fluoroscopy: a chair-rise session with ground truth, as an MCAP recording
    /// and/or an image sequence.
    Synth(cli::synth::SynthArgs),
    /// Calibrate the imaging chain from phantom frames (distortion, intrinsics).
    #[command(subcommand)]
    Calibrate(cli::calibrate::CalibrateCommand),
    /// Show what an MCAP recording holds and check that its frames decode.
    Inspect(cli::synth::InspectArgs),
    /// Detect the implant contours in one frame (what the tracker sees) and draw them.
    Contours(cli::contours::ContoursArgs),
    /// Register both components on one frame from initial poses; print and write the poses.
    Register(cli::register::RegisterArgs),
    /// Accuracy of a tracked recording against its ground truth (Tables I/II style).
    Evaluate(cli::evaluate::EvaluateArgs),
    /// Write a tracked recording's lab files: JT_EULER_312 poses, kinematics.csv and a
    /// per-frame fits.csv (a live run, replay or soak gets what `track` writes).
    Export(cli::export::ExportArgs),
    /// Finish a session whose writer died with it (supervisor killed, power lost) from its
    /// temporary file, so that it can be evaluated, replayed and exported.
    Recover(cli::recover::RecoverArgs),
    /// Track a session: every stage as a process over iceoryx2 (or threads), MCAP out.
    Run(cli::run::RunArgs),
    /// Re-track a recorded session.
    Replay(cli::run::ReplayArgs),
    /// Track a folder of lab frames (JT_INTCALIB, STLs, JT_EULER_312 start poses) through the
    /// pipeline; write the MCAP and one JT_EULER_312 row per frame and component.
    Track(cli::track::TrackArgs),
    /// One pipeline stage as a process (started by `run`).
    Stage(cli::run::StageArgs),
    /// Soak test: the multi-process pipeline on a live synthetic stream for a set time;
    /// frames, latency, memory of every process, depth accuracy.
    Soak(cli::soak::SoakArgs),
    /// Built-in implant models.
    #[command(subcommand)]
    Implants(ImplantsCommand),
    /// Check an implant STL file: closed, oriented, plausible size; print its figures.
    CheckModel {
        /// STL file (ASCII or binary).
        stl: PathBuf,
        /// Units the file is written in.
        #[arg(long, value_enum, default_value_t = LengthUnit::Mm)]
        units: LengthUnit,
        /// Triangle winding of the file.
        #[arg(long, value_enum, default_value_t = Winding::Outward)]
        winding: Winding,
    },
}

#[derive(Subcommand)]
enum ExperimentCommand {
    /// The computer-simulation test of Sec. III-B1: Tables I and II.
    PaperSim(PaperSimArgs),
    /// Render the real JTML models at their reference poses and compare with the label masks.
    JtmlSilhouettes {
        /// The jtml-kneel1 data directory.
        #[arg(long, default_value = "../shared/data/jtml-kneel1")]
        data: PathBuf,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Contours and registration on the real JTML frames, scored against the label masks and
    /// the reference poses.
    JtmlFrames(cli::register::JtmlFramesArgs),
    /// Evaluation curves of Figs. 4 and 5: RMSD against the error given to each DOF.
    Curves(CurvesArgs),
    /// Synthetic renderer: frame time on one core, and its silhouette edges against the
    /// registration core's exact silhouette.
    RenderCheck(cli::synth::RenderCheckArgs),
    /// Automatic contour detection on synthetic frames: accuracy against the exact
    /// silhouettes, found and spurious fractions, speed.
    ContourCheck(cli::contours::ContourCheckArgs),
    /// End to end on synthetic frames: calibration, correction, contours, registration of
    /// both components from a perturbed previous pose, scored against the truth.
    FramesCheck(cli::register::FramesCheckArgs),
    /// Calibrate the synthetic world's fluoroscope from its phantom frames and score the
    /// distortion correction, principal distance and point against the truth.
    CalibrationCheck(cli::calibrate::CalibrationCheckArgs),
    /// The streaming tracker from rough first-frame starts (a person's alignment): which
    /// starts it registers on frame 0 and tracks, scored against the synthetic truth.
    Acquisition(cli::acquisition::AcquisitionArgs),
}

#[derive(Subcommand)]
enum ImplantsCommand {
    /// Write the built-in femoral and tibial models as binary STL.
    Export {
        /// Output directory.
        #[arg(long, default_value = "configs/implants")]
        dir: PathBuf,
    },
}

#[derive(Args)]
pub(crate) struct ModelArgs {
    /// Femoral component STL (default: the built-in parametric model).
    #[arg(long)]
    femoral: Option<PathBuf>,
    /// Tibial component STL (default: the built-in parametric model).
    #[arg(long)]
    tibial: Option<PathBuf>,
    /// Units of the STL files.
    #[arg(long, value_enum, default_value_t = LengthUnit::Mm)]
    units: LengthUnit,
    /// Triangle winding of the STL files.
    #[arg(long, value_enum, default_value_t = Winding::Outward)]
    winding: Winding,
    /// Distance-map cache directory (default: $FLUOROTRACK_CACHE_DIR, else ~/.cache/fluorotrack).
    #[arg(long)]
    cache_dir: Option<PathBuf>,
    /// Build distance maps afresh and do not cache them.
    #[arg(long)]
    no_cache: bool,
    /// Fine distance-map spacing (mm).
    #[arg(long, default_value_t = 0.25)]
    map_spacing_mm: f64,
}

#[derive(Args)]
struct PaperSimArgs {
    #[command(flatten)]
    models: ModelArgs,
    /// Views per component.
    #[arg(long, default_value_t = 10)]
    views: usize,
    /// Random starts per view (views × trials registrations per component and method).
    #[arg(long, default_value_t = 10)]
    trials: usize,
    /// Seed of the random starts.
    #[arg(long, default_value_t = 2004)]
    seed: u64,
    /// Worker threads (each registration runs on one).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Methods to compare.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Method::Conventional, Method::Proposed, Method::SimplexSa])]
    methods: Vec<Method>,
    /// Contour precisions.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Precision::Pixel, Precision::Subpixel])]
    contours: Vec<Precision>,
    /// Components.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Component::Femoral, Component::Tibial])]
    components: Vec<Component>,
    /// Depth-refinement window handling of the proposed method.
    #[arg(long, value_enum, default_value_t = DepthStrategy::Bracketed)]
    depth_strategy: DepthStrategy,
    /// Robust weights in LM.
    #[arg(long, value_enum, default_value_t = Robust::None)]
    robust: Robust,
    /// Focus-to-model distance (mm).
    #[arg(long, default_value_t = 850.0)]
    distance_mm: f64,
    /// Half-range of the start error per translation axis (mm).
    #[arg(long, default_value_t = 10.0)]
    start_translation_mm: f64,
    /// Half-range of the start error per rotation axis (deg).
    #[arg(long, default_value_t = 10.0)]
    start_rotation_deg: f64,
    /// Print one JSON object (the tables' numbers) on stdout.
    #[arg(long)]
    json: bool,
    /// Also write every registration as CSV.
    #[arg(long)]
    records_csv: Option<PathBuf>,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Precision {
    Pixel,
    Subpixel,
}

impl From<Precision> for ContourPrecision {
    fn from(p: Precision) -> Self {
        match p {
            Precision::Pixel => ContourPrecision::Pixel,
            Precision::Subpixel => ContourPrecision::Subpixel,
        }
    }
}

fn main() {
    // Behave like other Unix tools when the reader goes away (`fluorotrack ... | head`):
    // end quietly on SIGPIPE instead of panicking in println!.
    #[cfg(unix)]
    // SAFETY: resetting a signal disposition to its default before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // Each frame's images (2–4 MB apiece, several per frame and stage) would otherwise go
    // back to the kernel when freed (glibc trims its heap beyond twice a threshold that
    // follows the largest freed block) and be faulted in afresh on the next frame: ~6600
    // page faults, 10–25 ms, per full-frame contour detection, worst with two threads
    // faulting at once. Held in the heap, they are reused; the memory a stage holds is its
    // high-water mark, as it would be with buffers kept across frames.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc settings changed before any thread is started or anything allocated on
    // another thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
    // iceoryx2 warns in every process that it runs on its built-in defaults (we configure it
    // in code): only its errors by default; RUST_LOG overrides.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,iceoryx2_bb_loggers=error"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(|| cli::console::Stderr)
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {}", error_chain(&e));
        std::process::exit(1);
    }
}

/// The error and its causes on one line. Library errors already spell out their cause in
/// their message (`path: what went wrong`), so a cause whose text the previous message
/// contains is not repeated.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    let mut previous = out.clone();
    for cause in e.chain().skip(1) {
        let text = cause.to_string();
        if !previous.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        previous = text;
    }
    out
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Experiment(ExperimentCommand::PaperSim(args)) => paper_sim_cmd(args),
        Command::Experiment(ExperimentCommand::JtmlSilhouettes { data, json }) => {
            jtml_cmd(&data, json)
        }
        Command::Experiment(ExperimentCommand::Curves(args)) => curves_cmd(args),
        Command::Experiment(ExperimentCommand::RenderCheck(args)) => {
            cli::synth::render_check_cmd(args)
        }
        Command::Experiment(ExperimentCommand::ContourCheck(args)) => {
            cli::contours::contour_check_cmd(args)
        }
        Command::Experiment(ExperimentCommand::JtmlFrames(args)) => {
            cli::register::jtml_frames_cmd(args)
        }
        Command::Experiment(ExperimentCommand::FramesCheck(args)) => {
            cli::register::frames_check_cmd(args)
        }
        Command::Experiment(ExperimentCommand::CalibrationCheck(args)) => {
            cli::calibrate::calibration_check_cmd(args)
        }
        Command::Experiment(ExperimentCommand::Acquisition(args)) => {
            cli::acquisition::acquisition_cmd(args)
        }
        Command::Calibrate(cmd) => cli::calibrate::calibrate_cmd(cmd),
        Command::Synth(args) => cli::synth::synth_cmd(args),
        Command::Inspect(args) => cli::synth::inspect_cmd(args),
        Command::Contours(args) => cli::contours::contours_cmd(args),
        Command::Register(args) => cli::register::register_cmd(args),
        Command::Evaluate(args) => cli::evaluate::evaluate_cmd(args),
        Command::Export(args) => cli::export::export_cmd(args),
        Command::Recover(args) => cli::recover::recover_cmd(args),
        Command::Run(args) => cli::run::run_cmd(args),
        Command::Replay(args) => cli::run::replay_cmd(args),
        Command::Track(args) => cli::track::track_cmd(args),
        Command::Stage(args) => cli::run::stage_cmd(args),
        Command::Soak(args) => cli::soak::soak_cmd(args),
        Command::Implants(ImplantsCommand::Export { dir }) => export_cmd(&dir),
        Command::CheckModel {
            stl,
            units,
            winding,
        } => {
            let (mesh, report) = model::load_implant(&stl, units, winding)?;
            let c = mesh.volume_centroid();
            println!("{}: valid implant model", stl.display());
            println!(
                "  triangles {}  vertices {}",
                report.triangles, report.vertices
            );
            println!(
                "  extent {:.1} × {:.1} × {:.1} mm  volume {:.0} mm³  area {:.0} mm²",
                report.extent_mm[0],
                report.extent_mm[1],
                report.extent_mm[2],
                report.volume_mm3,
                report.area_mm2
            );
            println!("  centroid ({:.2}, {:.2}, {:.2}) mm", c.x, c.y, c.z);
            Ok(())
        }
    }
}

/// The distance-map cache directory, if caching is on.
fn cache_dir(args: &ModelArgs) -> Option<PathBuf> {
    if args.no_cache {
        return None;
    }
    args.cache_dir
        .clone()
        .or_else(|| std::env::var_os("FLUOROTRACK_CACHE_DIR").map(PathBuf::from))
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/fluorotrack")))
}

/// The mesh of a component: the given STL or the built-in model.
pub(crate) fn component_mesh(component: Component, args: &ModelArgs) -> Result<(TriMesh, String)> {
    let path = match component {
        Component::Femoral => &args.femoral,
        Component::Tibial => &args.tibial,
    };
    match path {
        Some(p) => {
            let (mesh, _) = model::load_implant(p, args.units, args.winding)
                .with_context(|| format!("loading the {} model", component.name()))?;
            Ok((mesh, p.display().to_string()))
        }
        None => {
            let mesh = match component {
                Component::Femoral => model::parametric::femoral_component(Default::default()),
                Component::Tibial => model::parametric::tibial_component(Default::default()),
            };
            mesh.validate(&format!("built-in {} model", component.name()))?;
            Ok((mesh, format!("built-in {}", component.name())))
        }
    }
}

/// Mesh and distance map of each component asked for.
fn load_components(
    components: &[Component],
    args: &ModelArgs,
) -> Result<Vec<(Component, TriMesh, DistanceMap)>> {
    components
        .iter()
        .map(|&c| {
            let (mesh, name) = component_mesh(c, args)?;
            let map = load_map(&mesh, &name, args)?;
            Ok((c, mesh, map))
        })
        .collect()
}

/// Borrowed views of loaded components for the experiments.
fn component_inputs(models: &[(Component, TriMesh, DistanceMap)]) -> Vec<ComponentInput<'_>> {
    models
        .iter()
        .map(|(c, mesh, map)| ComponentInput {
            component: *c,
            mesh,
            map,
        })
        .collect()
}

pub(crate) fn load_map(mesh: &TriMesh, name: &str, args: &ModelArgs) -> Result<DistanceMap> {
    let params = DistanceMapParams {
        fine_spacing_mm: args.map_spacing_mm,
        ..DistanceMapParams::default()
    };
    let started = Instant::now();
    let dir = cache_dir(args);
    let (map, outcome) = DistanceMap::load_or_build(mesh, &params, dir.as_deref())
        .with_context(|| format!("distance map of the {name} model"))?;
    tracing::info!(
        model = name,
        ?outcome,
        ms = started.elapsed().as_secs_f64() * 1e3,
        "distance map ready"
    );
    Ok(map)
}

fn paper_sim_cmd(args: PaperSimArgs) -> Result<()> {
    if args.views == 0 || args.trials == 0 {
        bail!("--views and --trials must be at least 1");
    }
    let models = load_components(&args.components, &args.models)?;
    let inputs = component_inputs(&models);
    let mut settings = PaperSimSettings {
        views: args.views,
        trials: args.trials,
        seed: args.seed,
        threads: args.threads.max(1),
        methods: args.methods.clone(),
        precisions: args.contours.iter().map(|&p| p.into()).collect(),
        distance_mm: args.distance_mm,
        start_translation_mm: args.start_translation_mm,
        start_rotation_deg: args.start_rotation_deg,
        ..PaperSimSettings::default()
    };
    settings.registration.depth.strategy = args.depth_strategy;
    settings.registration.lm.robust = args.robust;
    let total = inputs.len()
        * args.views
        * args.trials
        * settings.methods.len()
        * settings.precisions.len();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} paper-sim [{elapsed_precise}] {bar:40} {pos}/{len} registrations (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let report = paper_sim::run(&inputs, &settings, &|| bar.inc(1))?;
    bar.finish_and_clear();
    if let Some(path) = &args.records_csv {
        write_records_csv(path, &report.records)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{}", report.tables());
    }
    Ok(())
}

fn write_records_csv(path: &Path, records: &[paper_sim::TrialRecord]) -> Result<()> {
    use std::fmt::Write as _;
    let mut s = String::from(
        "component,view,trial,method,contours,tx_mm,ty_mm,tz_mm,rx_deg,ry_deg,rz_deg,start_tx_mm,start_ty_mm,start_tz_mm,start_rx_deg,start_ry_deg,start_rz_deg,rmsd_mm,iterations,time_ms,converged,failed,contour_points\n",
    );
    for r in records {
        let _ = write!(
            s,
            "{},{},{},{},{}",
            r.component.name(),
            r.view,
            r.trial,
            r.method.name(),
            paper_sim::precision_name(r.precision)
        );
        for v in r.error.iter().chain(&r.start_error) {
            let _ = write!(s, ",{v:.6}");
        }
        let _ = writeln!(
            s,
            ",{:.6},{},{:.3},{},{},{}",
            r.rmsd_mm, r.iterations, r.time_ms, r.converged, r.failed, r.contour_points
        );
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

fn jtml_cmd(data: &Path, json: bool) -> Result<()> {
    let report = fluorotrack::experiment::jtml::check_silhouettes(data)
        .with_context(|| format!("JTML silhouette check in {}", data.display()))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{}: models at their reference poses vs the label masks ({} / {} triangles{})",
        report.data_dir.display(),
        report.model_triangles[0],
        report.model_triangles[1],
        if report.winding_reversed.iter().any(|&r| r) {
            "; inward-wound STL reversed"
        } else {
            ""
        }
    );
    println!(
        "{:<16} {:<8} {:>8} {:>10} {:>12} {:>10} {:>10}",
        "frame", "comp", "IoU", "diff px", "centroid px", "bnd≤1px", "bnd≤2px"
    );
    for c in &report.checks {
        println!(
            "{:<16} {:<8} {:>8.5} {:>10} {:>12.3} {:>10.3} {:>10.3}",
            c.frame,
            c.component,
            c.iou,
            c.differing_px,
            c.centroid_offset_norm_px,
            c.boundary_within_1px_fraction,
            c.boundary_within_2px_fraction
        );
    }
    Ok(())
}

fn export_cmd(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for c in Component::BOTH {
        let mesh = match c {
            Component::Femoral => model::parametric::femoral_component(Default::default()),
            Component::Tibial => model::parametric::tibial_component(Default::default()),
        };
        let report = mesh.validate(&format!("built-in {} model", c.name()))?;
        let path = dir.join(format!("{}.stl", c.name()));
        model::stl::write_binary(
            &path,
            &mesh,
            &format!("fluorotrack built-in {} component", c.name()),
        )?;
        println!(
            "{}: {} triangles, {:.1} × {:.1} × {:.1} mm",
            path.display(),
            report.triangles,
            report.extent_mm[0],
            report.extent_mm[1],
            report.extent_mm[2]
        );
    }
    Ok(())
}

/// Options of `experiment curves` (Figs. 4 and 5, Sec. III-A1/A2).
#[derive(Args)]
struct CurvesArgs {
    /// Output directory for curves.csv, fig4_<component>.png and fig5_<component>.png.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    models: ModelArgs,
    /// Components.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Component::Femoral])]
    components: Vec<Component>,
    /// Focus-to-centroid distances (mm); Fig. 4 is drawn at the largest.
    #[arg(long, value_delimiter = ',', default_values_t = [500.0, 650.0, 850.0])]
    distances: Vec<f64>,
    /// Contour precision of the fixed contours rendered at the truth.
    #[arg(long, value_enum, default_value_t = Precision::Pixel)]
    contours: Precision,
    /// Which lateral view of the paper-sim sweep gives the orientation.
    #[arg(long, default_value_t = 4)]
    view: usize,
    /// Number of views in that sweep.
    #[arg(long, default_value_t = 10)]
    views: usize,
    /// Half-range of the tx, ty errors (mm).
    #[arg(long, default_value_t = 5.0)]
    translation_range_mm: f64,
    /// Step of the tx, ty errors (mm).
    #[arg(long, default_value_t = 0.1)]
    translation_step_mm: f64,
    /// Half-range of the depth (tz) error (mm).
    #[arg(long, default_value_t = 20.0)]
    depth_range_mm: f64,
    /// Step of the depth (tz) error (mm).
    #[arg(long, default_value_t = 0.25)]
    depth_step_mm: f64,
    /// Half-range of the rotation errors (deg).
    #[arg(long, default_value_t = 5.0)]
    rotation_range_deg: f64,
    /// Step of the rotation errors (deg).
    #[arg(long, default_value_t = 0.1)]
    rotation_step_deg: f64,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Print the summary as one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

fn curves_cmd(args: CurvesArgs) -> Result<()> {
    use fluorotrack::experiment::curves::{self, CurveSettings};
    let started = Instant::now();
    let settings = CurveSettings {
        distances_mm: args.distances.clone(),
        view: args.view,
        views: args.views,
        translation_range_mm: args.translation_range_mm,
        translation_step_mm: args.translation_step_mm,
        depth_range_mm: args.depth_range_mm,
        depth_step_mm: args.depth_step_mm,
        rotation_range_deg: args.rotation_range_deg,
        rotation_step_deg: args.rotation_step_deg,
        precision: args.contours.into(),
        threads: args.threads.max(1),
        ..CurveSettings::default()
    };
    let models = load_components(&args.components, &args.models)?;
    let inputs = component_inputs(&models);
    let total = inputs.len() * settings.distances_mm.len() * settings.samples_per_case();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} curves [{elapsed_precise}] {bar:40} {pos}/{len} RMSD samples (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let set = curves::compute(&inputs, &settings, &|| bar.inc(1))?;
    bar.finish_and_clear();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut written = vec![args.out.join("curves.csv")];
    curves::write_csv(&written[0], &set)?;
    let fig4_mm = settings
        .fig4_distance_mm()
        .context("no distance given for Fig. 4")?;
    for &c in &args.components {
        let p4 = args.out.join(format!("fig4_{}.png", c.name()));
        curves::plot_fig4(&p4, &set, c, fig4_mm)?;
        let p5 = args.out.join(format!("fig5_{}.png", c.name()));
        curves::plot_fig5(&p5, &set, c)?;
        written.extend([p4, p5]);
    }
    let summaries = curves::summarise(&set);
    let elapsed_s = started.elapsed().as_secs_f64();
    tracing::info!(elapsed_s, samples = total, "curves done");
    if args.json {
        let report = serde_json::json!({
            "settings": set.settings,
            "contour_points": set.contour_points,
            "probe_offset": curves::PROBE_OFFSET,
            "half_width_level_mm": curves::HALF_WIDTH_LEVEL_MM,
            "summary": summaries,
            "files": written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "elapsed_s": elapsed_s,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", curves::summary_table(&summaries));
        for p in &written {
            println!("wrote {}", p.display());
        }
        println!("{total} RMSD samples in {elapsed_s:.1} s");
    }
    Ok(())
}
