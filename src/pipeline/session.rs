//! A tracking session: the run config (`configs/*.toml`), its preparation into a
//! [`SessionPlan`] (calibration, models, start poses, all resolved once, written to the
//! session directory so every stage process reads the same), the construction of each stage
//! from the plan, and the in-process run (all stages as threads over crossbeam).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::capture::{CaptureConfig, FrameSource, OpenOptions, StopSignal, open_source};
use super::messages::{COMPONENTS, PoseWire, ProgressHeader, StageId};
use super::runner::{
    LoopContext, StageError, run_capture, run_contours, run_correction, run_depth, run_recorder,
    run_registration,
};
use super::services::Topics;
use super::stages::contours::ContourStage;
use super::stages::correction::CorrectionStage;
use super::stages::depth::{DepthStage, LateralShiftPrior, MIRROR_PRIOR_GAIN_MM};
use super::stages::predictor::Predictor;
use super::stages::recorder::{RecorderStage, RecorderTotals};
use super::stages::registration::{DivergenceLimits, RegistrationStage, Schedules};
use super::supervisor::SupervisorObserver;
use super::transport::Bus;
use super::transport::local::LocalBus;
use crate::contours::detect::DetectorParams;
use crate::imaging::Fluoroscope;
use crate::imaging::calibration::distortion_fit::{
    DistortionCalibration, DistortionFitParams, calibrate_distortion,
};
use crate::imaging::correction::Undistorter;
use crate::imaging::jointtrack;
use crate::kinematics::{ImplantFrames, KinematicsFilterParams, KneeJoint, Side};
use crate::model::{Component, TriMesh, stl};
use crate::pose::{Pose, pose_from_euler312};
use crate::recording::track::{
    RESPONSE_METADATA_KEY, RESPONSE_ORIGIN_METADATA_KEY, RecordedCorrection, ResponseOrigin,
    TrackSessionInfo, TrackWriter, response_metadata,
};
use crate::registration::distance_map::{DistanceMap, DistanceMapParams};
use crate::registration::lm::Robust;
use crate::registration::{RegistrationParams, TRACKING_MIRROR_MAX_DEG};

/// Why a session could not be set up or run. Every variant names the file or setting.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The config file.
    #[error("{}: {detail}", .path.display())]
    Config {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// Something the session needs is missing or unusable.
    #[error("{0}")]
    Setup(String),
    /// A stage failed.
    #[error(transparent)]
    Stage(#[from] StageError),
}

fn setup(e: impl std::fmt::Display) -> SessionError {
    SessionError::Setup(e.to_string())
}

/// A start pose in the config: translation (mm) and JointTrack Euler 3-1-2 angles (degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseSpec {
    /// Translation (mm), camera frame.
    pub translation_mm: [f64; 3],
    /// Rotations z, x, y (degrees), `JT_EULER_312`.
    pub euler312_deg: [f64; 3],
}

impl PoseSpec {
    /// As a pose.
    pub fn pose(&self) -> Pose {
        let [z, x, y] = self.euler312_deg.map(f64::to_radians);
        pose_from_euler312(Vector3::from(self.translation_mm), z, x, y)
    }
}

/// Where the first frame's start poses come from: the config, pose files (`JT_EULER_312`,
/// first row), or the source (pose files it names, a recording's first tracked poses).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialPoses {
    /// The source's start poses, where it has them, come before these: the built-in replay
    /// config's poses are the synthetic chair rise's start, for a recording never tracked,
    /// while a tracked recording replays from where its own tracking began.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub source_first: bool,
    /// Femoral start pose.
    pub femoral: Option<PoseSpec>,
    /// Tibial start pose.
    pub tibial: Option<PoseSpec>,
    /// Femoral `JT_EULER_312` file.
    pub femoral_jts: Option<PathBuf>,
    /// Tibial `JT_EULER_312` file.
    pub tibial_jts: Option<PathBuf>,
}

/// Default [`TrackingParams::max_fit_points`].
pub const MAX_FIT_POINTS: usize = 1000;

/// Tracking settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingParams {
    /// Search band around a tracked prediction (pixels).
    pub band_px: f64,
    /// Search band around the prediction after a lost track (pixels).
    pub recover_band_px: f64,
    /// Constant-velocity prediction from the last two poses (else the last pose), and with
    /// it the alternative starts the contour stage chooses from by edge support (the last
    /// pose, half the step, constant acceleration from the last three poses).
    pub constant_velocity: bool,
    /// Re-centre an uncertain prediction (first frame, after a gap or a lost track) in the
    /// image plane on the frame's edges before detecting in the band around it.
    pub recentre: bool,
    /// LM iterations of a fit that recovers a lost track (from the last good pose,
    /// re-centred): bounded so that one recovery cannot stall a live stream.
    pub recover_iterations: usize,
    /// Robust weights of the tracking and recovery fits. Huber then Tukey by default: the
    /// paper erased spurious edges by hand, an automatic detector leaves a few percent of
    /// them (bone edges beside a stem, a tray's inner plate edge), each pixels off, and in
    /// plain least squares they pull the poorly observed tibial depth by several mm (measured:
    /// frames-check-style fits of the mid-rise tibia 5.9 → 1.3 mm). The first frame's cold
    /// fit stays plain least squares: with the cold schedule on synthetic frames it is the
    /// more accurate (`fluorotrack experiment frames-check [--robust huber-then-tukey]`:
    /// tibial depth RMSE 0.98 against 1.64 mm, build 3134769).
    pub robust: Robust,
    /// Before its depth curve, the depth stage restarts LM from a mirror pose within this
    /// many degrees of the fit and keeps it if it fits 10 % better
    /// ([`crate::depth::DepthParams::mirror_max_deg`]); 0 turns the restart off.
    pub mirror_restart_deg: f64,
    /// When the tibial fit's knee lateral shift strays from the median of the last frames' by
    /// more than this (mm), the depth stage looks for another minimum: one that fits the
    /// contours clearly better (by 10 %) replaces the fit, and of fits the image cannot tell
    /// apart (within 10 % of the start's RMSD, or of the best fit's where several beat it) the
    /// one whose shift is at least this much nearer ([`super::stages::depth::LateralShiftPrior`],
    /// [`crate::depth::choose_mirror`]); 0 turns this off.
    pub mirror_prior_gain_mm: f64,
    /// Fewest contour points to register a component.
    pub min_points: usize,
    /// Most contour points a tracked fit (not the first frame's, not a recovery) uses per
    /// component: every k-th point along the contours, k the smallest step that gets there;
    /// 0 for all. The femoral outline gives ~1350 points at the synthetic chair rise's
    /// magnification, where half of them fit its depth as well (0.203 → 0.209 mm over ten
    /// realisations; its spread within a cycle phase is 0.045 mm, the rest is systematic)
    /// and take 8 ms less at p50 of the fit and 2.6 ms less of the depth stage; the tray's
    /// ~800, whose depth is the poorly observed one, stay whole.
    pub max_fit_points: usize,
    /// Threads the tibial depth stage splits its ray searches over (1 for none). That stage
    /// ends every frame, after the femoral chain has finished and left a core idle; with 2,
    /// p99 latency fell from 73.1 / 73.9 to 65.5 / 67.4 ms over two alternating pairs of 90-s
    /// soaks, the poses bit-identical.
    pub tibial_depth_threads: usize,
    /// LM iterations per fit while tracking.
    pub max_iterations: usize,
    /// How long contours wait for the previous frame's poses (ms).
    pub result_timeout_ms: u64,
    /// How long a replay capture waits for a stalled pipeline (ms).
    pub stall_timeout_ms: u64,
    /// When a fit counts as a slip.
    pub divergence: DivergenceLimits,
}

impl Default for TrackingParams {
    fn default() -> Self {
        Self {
            band_px: 15.0,
            recover_band_px: 30.0,
            constant_velocity: true,
            recentre: true,
            recover_iterations: 120,
            robust: Robust::HuberThenTukey,
            mirror_restart_deg: TRACKING_MIRROR_MAX_DEG,
            mirror_prior_gain_mm: MIRROR_PRIOR_GAIN_MM,
            min_points: 30,
            max_fit_points: MAX_FIT_POINTS,
            tibial_depth_threads: 2,
            max_iterations: 60,
            result_timeout_ms: 1500,
            stall_timeout_ms: 3000,
            divergence: DivergenceLimits::default(),
        }
    }
}

/// What the recording holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingParams {
    /// Output file (overridden by `--out`).
    pub out: Option<PathBuf>,
    /// Also record the corrected frames.
    pub corrected: bool,
    /// Draw the projected model outlines in the annotations.
    pub outlines: bool,
    /// Free space (MB) to keep beside the recording: below it the recorder stops recording
    /// the frames' images (raw and corrected, ~1.5 MB a frame) and goes on recording
    /// everything else (~0.1 MB a frame, nearly all of it the two annotation topics), until
    /// twice as much is free again. A full disk would stop the recording, and the session
    /// with it; 1000 MB keeps ~20 minutes of 7.5-fps results. 0 turns it off.
    pub keep_free_mb: u64,
}

impl RecordingParams {
    /// [`keep_free_mb`](Self::keep_free_mb) in bytes.
    pub fn keep_free_bytes(&self) -> u64 {
        self.keep_free_mb.saturating_mul(1_000_000)
    }
}

impl Default for RecordingParams {
    fn default() -> Self {
        Self {
            out: None,
            corrected: false,
            outlines: true,
            keep_free_mb: 1000,
        }
    }
}

/// The distortion correction: calibrated from the source's bead-grid frame (`"grid"`), none
/// (`"none"`: frames are already corrected), or a `DistortionCalibration` TOML file, given as
/// `{ file = "PATH" }` or as the path itself (`"calib/distortion.toml"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase", try_from = "DistortionSourceText")]
pub enum DistortionSource {
    /// Calibrate from the source's grid frame; a tracked recording without one (`track`,
    /// `run` and `replay` keep the correction, not the frame) is corrected as it was tracked.
    #[default]
    Grid,
    /// No correction.
    None,
    /// A calibration file.
    File(PathBuf),
}

/// How a config may spell a [`DistortionSource`].
#[derive(Deserialize)]
#[serde(untagged)]
enum DistortionSourceText {
    Word(String),
    File { file: PathBuf },
}

impl TryFrom<DistortionSourceText> for DistortionSource {
    type Error = String;

    fn try_from(text: DistortionSourceText) -> Result<Self, String> {
        match text {
            DistortionSourceText::File { file } => Ok(Self::File(file)),
            DistortionSourceText::Word(w) => match w.as_str() {
                "grid" => Ok(Self::Grid),
                "none" => Ok(Self::None),
                // A path, not a misspelt keyword: a misspelling should be told as such, not
                // as a missing file.
                _ if w.contains('/') || w.ends_with(".toml") => Ok(Self::File(w.into())),
                _ => Err(format!(
                    "distortion = \"{w}\": expected \"grid\", \"none\" or the path of a `calibrate distortion` TOML"
                )),
            },
        }
    }
}

/// A run config (`fluorotrack run --config FILE`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// The capture adapter.
    pub capture: CaptureConfig,
    /// Which knee. Unset: the source's (a replayed recording's; the synthetic world's right
    /// knee), else right.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub side: Option<Side>,
    /// Each model's anatomical frame (`[implant_frames.femoral]`, `[implant_frames.tibial]`),
    /// the axes of the kinematics. Unset: the source's (a replayed recording's), else the
    /// models' own coordinates (right for the built-in components).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub implant_frames: Option<ImplantFrames>,
    /// Start poses of the first frame.
    #[serde(default)]
    pub initial: InitialPoses,
    /// Distortion correction.
    #[serde(default)]
    pub distortion: DistortionSource,
    /// Contour detector settings (the response is taken from the source when it knows it: a
    /// recording knows it where its own session's source gave it, `ResponseOrigin`).
    #[serde(default)]
    pub detector: DetectorParams,
    /// Tracking settings.
    #[serde(default)]
    pub tracking: TrackingParams,
    /// Recording settings.
    #[serde(default)]
    pub recording: RecordingParams,
    /// The causal filter behind `/kinematics/filtered`.
    #[serde(default)]
    pub kinematics_filter: KinematicsFilterParams,
}

impl PipelineConfig {
    /// Reads a config file.
    pub fn load(path: &Path) -> Result<Self, SessionError> {
        let text =
            crate::files::read_text_bounded(path, crate::files::MAX_TEXT_BYTES).map_err(|e| {
                SessionError::Config {
                    path: path.to_path_buf(),
                    detail: format!("cannot read: {e}"),
                }
            })?;
        Self::parse(&text, path)
    }

    /// Parses a config's `text`; errors name `path`, where the text came from.
    pub fn parse(text: &str, path: &Path) -> Result<Self, SessionError> {
        let config: Self = toml::from_str(text).map_err(|e| SessionError::Config {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })?;
        config.check().map_err(|detail| SessionError::Config {
            path: path.to_path_buf(),
            detail,
        })?;
        Ok(config)
    }

    /// Settings out of range that the parser cannot refuse by type.
    pub fn check(&self) -> Result<(), String> {
        let mirror_deg = self.tracking.mirror_restart_deg;
        if !(mirror_deg.is_finite() && (0.0..=45.0).contains(&mirror_deg)) {
            return Err(format!(
                "tracking.mirror_restart_deg = {mirror_deg} must lie in 0..=45 (degrees; 0 for no mirror restart)"
            ));
        }
        let gain_mm = self.tracking.mirror_prior_gain_mm;
        if !(gain_mm.is_finite() && gain_mm >= 0.0) {
            return Err(format!(
                "tracking.mirror_prior_gain_mm = {gain_mm} must be a millimetre figure ≥ 0 (0 for no lateral-shift prior)"
            ));
        }
        // Checked here, a bad setting would fail every frame of the session instead.
        self.detector
            .validate()
            .map_err(|e| format!("[detector]: {e}"))?;
        // The bands become the detector's `band_px` frame by frame.
        for (name, band_px) in [
            ("tracking.band_px", self.tracking.band_px),
            ("tracking.recover_band_px", self.tracking.recover_band_px),
        ] {
            let detector = DetectorParams {
                band_px,
                ..self.detector
            };
            detector.validate().map_err(|e| {
                format!(
                    "{name} = {band_px}: {e} (the band is the detector's `band_px` on those frames)"
                )
            })?;
        }
        let threads = self.tracking.tibial_depth_threads;
        if !(1..=16).contains(&threads) {
            return Err(format!(
                "tracking.tibial_depth_threads = {threads} must lie in 1..=16 (1 for no split)"
            ));
        }
        for (name, n) in [
            ("tracking.max_iterations", self.tracking.max_iterations),
            (
                "tracking.recover_iterations",
                self.tracking.recover_iterations,
            ),
        ] {
            if n == 0 {
                return Err(format!(
                    "{name} = 0: every fit would end before its first step"
                ));
            }
        }
        self.kinematics_filter.check()?;
        let (cap, floor) = (self.tracking.max_fit_points, self.tracking.min_points);
        if cap != 0 && cap < floor.max(6) {
            return Err(format!(
                "tracking.max_fit_points = {cap} is below tracking.min_points = {floor}: no tracked fit could use enough points (0 for all)"
            ));
        }
        for (name, spec) in [
            ("initial.femoral", &self.initial.femoral),
            ("initial.tibial", &self.initial.tibial),
        ] {
            let Some(p) = spec else { continue };
            if !p
                .translation_mm
                .iter()
                .chain(&p.euler312_deg)
                .all(|v| v.is_finite())
            {
                return Err(format!(
                    "{name}: translation_mm {:?} and euler312_deg {:?} must be finite numbers",
                    p.translation_mm, p.euler312_deg
                ));
            }
            if p.translation_mm[2] >= 0.0 {
                return Err(format!(
                    "{name}: translation_mm z = {} mm puts the component behind the X-ray focus (the camera looks along −z: z is negative, about minus the source–object distance)",
                    p.translation_mm[2]
                ));
            }
        }
        Ok(())
    }
}

/// Everything a stage needs, resolved once by [`prepare`] and written to
/// `DIR/session.json` for the stage processes.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SessionPlan {
    /// Session id (unique on the machine while it runs).
    pub id: String,
    /// iceoryx2 domain prefix of the session.
    pub prefix: String,
    /// Session directory (plan, calibration, models).
    pub dir: PathBuf,
    /// The config as given.
    pub config: PipelineConfig,
    /// The config text (attached to the recording).
    pub config_toml: String,
    /// Geometry of the corrected frames.
    pub scope: Fluoroscope,
    /// Significant bits of the frames.
    pub bits: u32,
    /// Distortion calibration file in `dir` (None: no correction).
    pub distortion: Option<PathBuf>,
    /// Femoral model (binary STL in `dir`).
    pub femoral_stl: PathBuf,
    /// Tibial model.
    pub tibial_stl: PathBuf,
    /// The models' anatomical frames the kinematics use (the config's, else the source's).
    pub implant_frames: ImplantFrames,
    /// Which knee (the config's, else the source's, else right).
    pub side: Side,
    /// Start poses (femoral, tibial) as translation (mm) + quaternion `[i, j, k, w]`.
    pub initial: [[f64; 7]; 2],
    /// Detector settings with the source's response applied.
    pub detector: DetectorParams,
    /// Whether that response is the source's or the config's (recorded: a replay keeps only
    /// a source's).
    #[serde(default)]
    pub response_origin: ResponseOrigin,
    /// The recording.
    pub out: PathBuf,
    /// Distance-map cache directory.
    pub cache_dir: Option<PathBuf>,
    /// One line describing the source.
    pub source: String,
    /// Frames the source will deliver, when it knows in advance (the progress display's
    /// length).
    #[serde(default)]
    pub frame_count: Option<u64>,
}

fn wire(p: &Pose) -> [f64; 7] {
    let w = PoseWire::from(p);
    let [x, y, z] = w.translation_mm;
    let [i, j, k, r] = w.rotation_ijkw;
    [x, y, z, i, j, k, r]
}

fn unwire(a: &[f64; 7]) -> Option<Pose> {
    PoseWire {
        translation_mm: [a[0], a[1], a[2]],
        rotation_ijkw: [a[3], a[4], a[5], a[6]],
    }
    .to_pose()
}

/// The distance-map cache: `$FLUOROTRACK_CACHE_DIR`, else `~/.cache/fluorotrack`.
pub fn default_cache_dir() -> Option<PathBuf> {
    std::env::var_os("FLUOROTRACK_CACHE_DIR")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/fluorotrack")))
}

static SESSION_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Resolves a config into a plan: opens the source once for what it knows (geometry, grid
/// frame, response, models, start poses), calibrates the distortion, writes models and
/// calibration into `dir`, and builds the distance maps into the cache so stage processes
/// start fast.
pub fn prepare(
    config: &PipelineConfig,
    config_toml: &str,
    out: &Path,
    dir: &Path,
) -> Result<SessionPlan, SessionError> {
    // A config built in code (`fluorotrack track`) has not been through `load`.
    config.check().map_err(setup)?;
    std::fs::create_dir_all(dir)
        .map_err(|e| setup(format!("cannot create {}: {e}", dir.display())))?;
    let source = open_source(&config.capture, &OpenOptions::default()).map_err(setup)?;
    let ctx = source.session_context().clone();
    let describe = source.describe();
    drop(source);
    let scope = ctx.scope.ok_or_else(|| {
        setup(format!(
            "{describe}: the source has no calibration (give the adapter's `calibration` file)"
        ))
    })?;
    let distortion = match &config.distortion {
        DistortionSource::None => None,
        DistortionSource::File(p) => {
            DistortionCalibration::load(p).map_err(setup)?;
            Some(p.clone())
        }
        DistortionSource::Grid
            if ctx.distortion_grid.is_none() && ctx.recorded_correction.is_some() =>
        {
            // A tracked recording keeps the correction, not the grid frame it came from.
            match &ctx.recorded_correction {
                Some(RecordedCorrection::Corrected(calibration)) => {
                    tracing::info!(
                        "{describe}: no bead-grid frame; corrected as when it was tracked ({:.3} px RMS)",
                        calibration.rms_residual_px
                    );
                    let p = dir.join("distortion.toml");
                    calibration.save(&p).map_err(setup)?;
                    Some(p)
                }
                _ => {
                    tracing::info!(
                        "{describe}: no bead-grid frame; not corrected, as when it was tracked"
                    );
                    None
                }
            }
        }
        DistortionSource::Grid => {
            let grid = ctx.distortion_grid.as_ref().ok_or_else(|| {
                setup(format!(
                    "{describe}: no bead-grid frame to calibrate the distortion from (set `distortion = \"none\"` or a calibration file)"
                ))
            })?;
            let fit = calibrate_distortion(
                &grid.frame,
                &grid.source,
                grid.pitch_mm,
                &DistortionFitParams::default(),
            )
            .map_err(setup)?;
            tracing::info!(
                "distortion calibrated from {}: {:.3} px RMS",
                grid.source,
                fit.calibration.rms_residual_px
            );
            let p = dir.join("distortion.toml");
            fit.calibration.save(&p).map_err(setup)?;
            Some(p)
        }
    };
    let mesh = |m: &Option<TriMesh>, c: Component| -> Result<TriMesh, SessionError> {
        m.clone().ok_or_else(|| {
            setup(format!(
                "{describe}: no {} model (give the adapter's model file)",
                c.name()
            ))
        })
    };
    let meshes = [
        mesh(&ctx.femoral_mesh, Component::Femoral)?,
        mesh(&ctx.tibial_mesh, Component::Tibial)?,
    ];
    let stls = [dir.join("femoral.stl"), dir.join("tibial.stl")];
    for (m, p) in meshes.iter().zip(&stls) {
        stl::write_binary(p, m, "fluorotrack session model").map_err(setup)?;
    }
    let starts = initial_poses(config, &ctx.initial_poses)?;
    for ((c, (pose, from)), mesh) in Component::BOTH.iter().zip(&starts).zip(&meshes) {
        start_in_view(&scope, mesh, pose)
            .map_err(|why| setup(format!("{from}: the {} start pose {why}", c.name())))?;
        tracing::info!("{describe}: the {} start pose from {from}", c.name());
    }
    let initial = [starts[0].0, starts[1].0];
    // The config describes the knee where it says so; a replay otherwise keeps the
    // recording's description, so its kinematics read as the original's.
    for (what, differs) in [
        (
            "implant_frames",
            config
                .implant_frames
                .zip(ctx.implant_frames)
                .is_some_and(|(a, b)| a != b),
        ),
        (
            "side",
            config.side.zip(ctx.side).is_some_and(|(a, b)| a != b),
        ),
    ] {
        if differs {
            tracing::warn!("{describe}: the config's {what} replaces the one the source records");
        }
    }
    let implant_frames = config
        .implant_frames
        .or(ctx.implant_frames)
        .unwrap_or_default();
    let side = config.side.or(ctx.side).unwrap_or_default();
    let cache_dir = default_cache_dir();
    for m in &meshes {
        DistanceMap::load_or_build(m, &DistanceMapParams::default(), cache_dir.as_deref())
            .map_err(setup)?;
    }
    let mut detector = config.detector;
    let response_origin = match ctx.response {
        Some(r) => {
            detector.response_gamma = r.gamma;
            detector.offset_dn = r.offset_dn;
            ResponseOrigin::Source
        }
        None => {
            if let Some(r) = ctx.config_response
                && (r.gamma, r.offset_dn) != (detector.response_gamma, detector.offset_dn)
            {
                tracing::warn!(
                    "{describe}: the config's camera response ({} {}) replaces the one the recorded session's config gave ({} {})",
                    detector.response_gamma,
                    detector.offset_dn,
                    r.gamma,
                    r.offset_dn
                );
            }
            ResponseOrigin::Config
        }
    };
    detector.band_px = config.tracking.band_px;
    // The source's response (a recording's metadata, a session's settings) is checked here,
    // once, rather than failing every frame.
    detector.validate().map_err(|e| {
        setup(format!(
            "{describe}: with the source's camera response: {e}"
        ))
    })?;
    let id = format!(
        "{}-{}",
        std::process::id(),
        SESSION_COUNTER.fetch_add(1, Ordering::Relaxed)
    );
    let plan = SessionPlan {
        prefix: format!("ft{}_", id.replace('-', "_")),
        id,
        dir: dir.to_path_buf(),
        config: config.clone(),
        config_toml: config_toml.to_owned(),
        scope,
        // Frames keep their own significant bits (8-bit grabs, 12-bit digital); this is
        // the bound the correction stage checks.
        bits: 16,
        distortion,
        femoral_stl: stls[0].clone(),
        tibial_stl: stls[1].clone(),
        implant_frames,
        side,
        initial: [wire(&initial[0]), wire(&initial[1])],
        detector,
        response_origin,
        out: out.to_path_buf(),
        cache_dir,
        source: describe,
        frame_count: ctx.frame_count,
    };
    if let Some(frames) = ctx.frame_count
        && let Some(free) = crate::files::free_bytes(out)
        && let Some(why) = short_of_room(
            free,
            frames,
            config.recording.corrected,
            config.recording.keep_free_bytes(),
        )
    {
        tracing::warn!("{}: {why}", out.display());
    }
    let json = serde_json::to_string_pretty(&plan).map_err(setup)?;
    jointtrack::write_atomically(&dir.join("session.json"), &json).map_err(setup)?;
    Ok(plan)
}

/// What a tracked frame takes in the recording with its raw frame (a 10-minute synthetic soak:
/// 6.7 GB for 4490 frames); the corrected frame, when recorded too, about as much again.
const RECORDED_BYTES_PER_FRAME: u64 = 1_500_000;

/// Why `free_bytes` are short of a recording of `frames` (with the corrected frames too if
/// `corrected`) that keeps `keep_free_bytes` free, or `None`. Past that the recorder leaves the
/// images out (with no reserve, a full disk stops the recording), so the user is told before
/// the session starts.
fn short_of_room(
    free_bytes: u64,
    frames: u64,
    corrected: bool,
    keep_free_bytes: u64,
) -> Option<String> {
    let per_frame = RECORDED_BYTES_PER_FRAME * if corrected { 2 } else { 1 };
    let needed = frames.saturating_mul(per_frame);
    let gb = |bytes: u64| bytes as f64 / 1e9;
    let then = if keep_free_bytes > 0 {
        format!(
            "and {:.1} GB to keep free: once only that is left, the frames' images are no longer recorded (`[recording] keep_free_mb`)",
            gb(keep_free_bytes)
        )
    } else {
        "(no room is kept free, `[recording] keep_free_mb = 0`): a full disk stops the recording (what it holds is kept; `fluorotrack recover` finishes it)".to_owned()
    };
    (free_bytes < needed.saturating_add(keep_free_bytes)).then(|| {
        format!(
            "{:.1} GB free beside it, about {:.1} GB needed for {frames} frames (≈ {:.1} MB each) {then}",
            gb(free_bytes),
            gb(needed),
            per_frame as f64 / 1e6,
        )
    })
}

/// Whether a start pose puts the model where the fluoroscope sees it: its centre between the
/// focus and the detector, and some of its bounding box projected into the image (a component
/// may start partly out of view), the whole box in front of the focus. A start elsewhere (a
/// JTS file in metres, or of another session) would fail every frame with nothing to find.
fn start_in_view(scope: &Fluoroscope, mesh: &TriMesh, pose: &Pose) -> Result<(), String> {
    let (lo, hi) = mesh.bounding_box();
    let centre = pose * nalgebra::center(&lo, &hi);
    let distance_mm = -centre.z;
    if distance_mm <= 0.0 {
        return Err(format!(
            "puts the model's centre {:.0} mm behind the X-ray focus (camera z must be negative)",
            -distance_mm
        ));
    }
    if distance_mm >= scope.principal_distance_mm {
        return Err(format!(
            "puts the model's centre {distance_mm:.0} mm from the focus, beyond the detector at {:.0} mm (a pose of another session, or in other units?)",
            scope.principal_distance_mm
        ));
    }
    let corners = (0..8).map(|i| {
        let pick = |bit: usize, a: f64, b: f64| if i & bit == 0 { a } else { b };
        Point3::new(
            pick(1, lo.x, hi.x),
            pick(2, lo.y, hi.y),
            pick(4, lo.z, hi.z),
        )
    });
    let (mut min, mut max) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for corner in corners {
        // An implant a metre from the source lies wholly in front of the focus; a box reaching
        // behind it is a pose in metres (centre ~1 mm away) or otherwise not this session's.
        let Some(px) = scope.project_to_pixel(&(pose * corner)) else {
            return Err(format!(
                "puts part of the model behind the X-ray focus, its centre {distance_mm:.1} mm in front of it (a translation in metres?)"
            ));
        };
        for (k, v) in [px.x, px.y].into_iter().enumerate() {
            min[k] = min[k].min(v);
            max[k] = max[k].max(v);
        }
    }
    let (w, h) = (scope.width_px as f64, scope.height_px as f64);
    if max[0] < 0.0 || min[0] > w || max[1] < 0.0 || min[1] > h {
        let px = scope.project_to_pixel(&centre).unwrap_or_default();
        return Err(format!(
            "puts the whole model outside the {w}×{h} image (its centre at pixel ({:.0}, {:.0}))",
            px.x, px.y
        ));
    }
    Ok(())
}

fn initial_poses(
    config: &PipelineConfig,
    from_source: &[Option<Pose>; 2],
) -> Result<[(Pose, String); 2], SessionError> {
    let i = &config.initial;
    // Each start pose with where it came from, for the error that refuses it.
    let one = |spec: &Option<PoseSpec>, jts: &Option<PathBuf>, c: Component, src: Option<Pose>| {
        let given = match (&config.capture, c) {
            (
                CaptureConfig::Images { init_femoral, .. }
                | CaptureConfig::Watch { init_femoral, .. },
                Component::Femoral,
            ) => init_femoral.as_ref().map(|p| p.display().to_string()),
            (
                CaptureConfig::Images { init_tibial, .. }
                | CaptureConfig::Watch { init_tibial, .. },
                Component::Tibial,
            ) => init_tibial.as_ref().map(|p| p.display().to_string()),
            (CaptureConfig::Mcap { path, .. }, _) => {
                Some(format!("{}: its first tracked pose", path.display()))
            }
            _ => None,
        };
        let from_source = || {
            given
                .clone()
                .unwrap_or_else(|| "the source's start pose".to_owned())
        };
        if i.source_first
            && let Some(pose) = src
        {
            return Ok((pose, from_source()));
        }
        if let Some(s) = spec {
            return Ok((s.pose(), format!("[initial.{}]", c.name())));
        }
        if let Some(p) = jts {
            let text =
                std::fs::read_to_string(p).map_err(|e| setup(format!("{}: {e}", p.display())))?;
            let poses = jointtrack::parse_euler312(&text, p).map_err(setup)?;
            return poses
                .first()
                .map(|pose| (*pose, p.display().to_string()))
                .ok_or_else(|| setup(format!("{}: no pose rows", p.display())));
        }
        src.map(|pose| (pose, from_source())).ok_or_else(|| {
            let why = match &config.capture {
                CaptureConfig::Mcap { path, .. } => format!(
                    " ({} holds no tracked {} pose to start from; give --config)",
                    path.display(),
                    c.name()
                ),
                _ => String::new(),
            };
            setup(format!(
                "no start pose for the {} component{why}: give [initial] {0} or {0}_jts in the config",
                c.name()
            ))
        })
    };
    Ok([
        one(
            &i.femoral,
            &i.femoral_jts,
            Component::Femoral,
            from_source[0],
        )?,
        one(&i.tibial, &i.tibial_jts, Component::Tibial, from_source[1])?,
    ])
}

impl SessionPlan {
    /// Reads `DIR/session.json`.
    pub fn load(dir: &Path) -> Result<Self, SessionError> {
        let p = dir.join("session.json");
        let text =
            std::fs::read_to_string(&p).map_err(|e| setup(format!("{}: {e}", p.display())))?;
        serde_json::from_str(&text).map_err(|e| setup(format!("{}: {e}", p.display())))
    }

    /// The topics of the session.
    pub fn topics(&self) -> Topics {
        Topics::new(
            self.scope.width_px,
            self.scope.height_px,
            self.config.recording.corrected,
        )
    }

    /// The knee the kinematics refer to: the session's side and implant frames.
    pub fn knee_joint(&self) -> KneeJoint {
        KneeJoint::new(self.side, &self.implant_frames)
    }

    /// A mesh of the session.
    pub fn mesh(&self, c: Component) -> Result<TriMesh, SessionError> {
        let p = match c {
            Component::Femoral => &self.femoral_stl,
            Component::Tibial => &self.tibial_stl,
        };
        stl::read_stl(p).map_err(setup)
    }

    fn map(&self, mesh: &TriMesh) -> Result<DistanceMap, SessionError> {
        DistanceMap::load_or_build(
            mesh,
            &DistanceMapParams::default(),
            self.cache_dir.as_deref(),
        )
        .map(|(m, _)| m)
        .map_err(setup)
    }

    fn distortion_calibration(&self) -> Result<Option<DistortionCalibration>, SessionError> {
        self.distortion
            .as_ref()
            .map(|p| DistortionCalibration::load(p).map_err(setup))
            .transpose()
    }

    /// The correction stage.
    pub fn correction_stage(&self) -> Result<CorrectionStage, SessionError> {
        let undistorter = match self.distortion_calibration()? {
            Some(c) => Undistorter::new(&c).map_err(setup)?,
            None => Undistorter::identity(self.scope.width_px, self.scope.height_px),
        };
        Ok(CorrectionStage::new(
            undistorter,
            self.scope.width_px,
            self.scope.height_px,
            self.bits,
        ))
    }

    /// The contour stage and its predictor.
    pub fn contour_stage(&self) -> Result<(ContourStage, Predictor), SessionError> {
        let meshes = [
            self.mesh(Component::Femoral)?,
            self.mesh(Component::Tibial)?,
        ];
        let initial = [
            unwire(&self.initial[0]).ok_or_else(|| setup("femoral start pose is not rigid"))?,
            unwire(&self.initial[1]).ok_or_else(|| setup("tibial start pose is not rigid"))?,
        ];
        let t = &self.config.tracking;
        let joint = meshes[0].volume_centroid();
        Ok((
            ContourStage::new(
                self.scope,
                self.detector,
                meshes,
                t.recover_band_px,
                t.recentre,
            ),
            Predictor::new(initial, t.constant_velocity).with_joint_centre(joint),
        ))
    }

    fn registration_schedules(&self) -> Schedules {
        let t = &self.config.tracking;
        let mut tracking = RegistrationParams::tracking();
        tracking.lm.max_iterations = t.max_iterations;
        tracking.lm.robust = t.robust;
        tracking.depth.mirror_max_deg =
            (t.mirror_restart_deg > 0.0).then_some(t.mirror_restart_deg);
        let mut recovery = tracking;
        recovery.lm.max_iterations = t.recover_iterations;
        Schedules {
            tracking,
            recovery,
            cold: RegistrationParams::default(),
            tracking_max_points: (t.max_fit_points > 0).then_some(t.max_fit_points),
        }
    }

    /// The registration stage of a component.
    pub fn registration_stage(&self, c: Component) -> Result<RegistrationStage, SessionError> {
        let mesh = self.mesh(c)?;
        let map = self.map(&mesh)?;
        Ok(RegistrationStage::new(
            c,
            self.scope,
            mesh,
            map,
            self.registration_schedules(),
            self.config.tracking.divergence,
            self.config.tracking.min_points,
        ))
    }

    /// The depth stage of a component.
    pub fn depth_stage(&self, c: Component) -> Result<DepthStage, SessionError> {
        let mesh = self.mesh(c)?;
        let map = self.map(&mesh)?;
        let tracking = self.registration_schedules().tracking;
        let t = &self.config.tracking;
        let mut stage = DepthStage::new(c, self.scope, map, tracking, t.divergence);
        if c == Component::Tibial {
            stage = stage.with_ray_threads(t.tibial_depth_threads);
        }
        let gain_mm = t.mirror_prior_gain_mm;
        Ok(
            if c == Component::Tibial && gain_mm > 0.0 && tracking.depth.mirror_max_deg.is_some() {
                stage.with_prior(LateralShiftPrior::new(self.knee_joint(), gain_mm))
            } else {
                stage
            },
        )
    }

    /// The recorder stage; `resume` salvages an earlier (crashed) recorder's file.
    pub fn recorder_stage(&self, resume: bool) -> Result<RecorderStage, SessionError> {
        let femoral = self.mesh(Component::Femoral)?;
        let tibial = self.mesh(Component::Tibial)?;
        let distortion = self.distortion_calibration()?;
        let info = TrackSessionInfo {
            scope: &self.scope,
            distortion: distortion.as_ref(),
            femoral_mesh: &femoral,
            tibial_mesh: &tibial,
            side: self.side,
            implant_frames: self.implant_frames,
            config_toml: &self.config_toml,
            source: &self.source,
            // The detector's response (the source's where it gives one, else the config's)
            // and which it was: a replay of the recording needs a source's to detect the
            // same contours, and takes a config's from its own config.
            metadata: [
                ("session".to_owned(), self.id.clone()),
                (
                    RESPONSE_METADATA_KEY.to_owned(),
                    response_metadata(self.detector.response_gamma, self.detector.offset_dn),
                ),
                (
                    RESPONSE_ORIGIN_METADATA_KEY.to_owned(),
                    self.response_origin.name().to_owned(),
                ),
            ]
            .into_iter()
            .collect(),
            start_time_ns: 0,
            annotate_outlines: self.config.recording.outlines,
        };
        let recorder = if resume {
            let (w, report) = TrackWriter::create_resuming(&self.out, &info).map_err(setup)?;
            if !report.salvaged_files.is_empty() {
                tracing::warn!(
                    "recorder: salvaged {} messages of {} frames from {:?}",
                    report.messages,
                    report.frame_indices.len(),
                    report.salvaged_files
                );
            }
            RecorderStage::resuming(w, self.knee_joint(), &report)
        } else {
            let writer = TrackWriter::create(&self.out, &info).map_err(setup)?;
            RecorderStage::new(writer, self.knee_joint(), None)
        };
        let out = self.out.clone();
        Ok(recorder
            .with_kinematics_filter(&self.config.kinematics_filter)
            .with_disk_reserve(
                self.config.recording.keep_free_bytes(),
                Box::new(move || crate::files::free_bytes(&out)),
            ))
    }

    /// Opens the capture source.
    pub fn open_source(&self, stop: StopSignal) -> Result<Box<dyn FrameSource>, SessionError> {
        open_source(
            &self.config.capture,
            &OpenOptions {
                stop,
                ..OpenOptions::default()
            },
        )
        .map_err(setup)
    }
}

/// What a finished session reports.
#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    /// The recording.
    pub recording: PathBuf,
    /// Frames the capture stage published.
    pub frames_in: u64,
    /// Recorder totals.
    pub totals: RecorderTotals,
    /// Capture → recorded latency (ms): median, p99, max.
    pub latency_ms: [f64; 3],
}

/// Latency percentiles (ms) of `ns`: median, p99, max.
pub fn latency_summary(ns: &[u64]) -> [f64; 3] {
    if ns.is_empty() {
        return [f64::NAN; 3];
    }
    let mut v: Vec<f64> = ns.iter().map(|&x| x as f64 / 1e6).collect();
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    [q(0.5), q(0.99), v[v.len() - 1]]
}

/// Runs every stage of `plan` as a thread over crossbeam channels (`run --in-process`,
/// tests), until the source ends or `stop` is set.
pub fn run_in_process(
    plan: &SessionPlan,
    stop: Arc<AtomicBool>,
) -> Result<SessionSummary, SessionError> {
    run_in_process_with(plan, stop, &mut NoObserver)
}

/// How often the in-process progress watcher looks (the supervisor's watch interval).
const MONITOR_INTERVAL: Duration = Duration::from_millis(20);

/// An observer that wants nothing.
struct NoObserver;

impl SupervisorObserver for NoObserver {}

/// [`run_in_process`], telling `observer` when the threads start and about the recorder's
/// progress, as [`super::supervisor::supervise_with`] does for processes.
pub fn run_in_process_with(
    plan: &SessionPlan,
    stop: Arc<AtomicBool>,
    observer: &mut (dyn SupervisorObserver + Send),
) -> Result<SessionSummary, SessionError> {
    let bus = Bus::Local(LocalBus::new());
    let ctx = LoopContext {
        topics: plan.topics(),
        stop: stop.clone(),
        ready_file: None,
    };
    // Every stage is built before any runs, so a setup error stops nothing half-way.
    let correction = plan.correction_stage()?;
    let (mut contours, mut predictor) = plan.contour_stage()?;
    let mut regs = COMPONENTS
        .iter()
        .map(|&c| plan.registration_stage(c))
        .collect::<Result<Vec<_>, _>>()?;
    let mut depths = COMPONENTS
        .iter()
        .map(|&c| plan.depth_stage(c))
        .collect::<Result<Vec<_>, _>>()?;
    let mut recorder = plan.recorder_stage(false)?;
    let mut source = plan.open_source(StopSignal::from_flag(stop.clone()))?;
    let t = &plan.config.tracking;
    let (w, h, bits) = (plan.scope.width_px, plan.scope.height_px, plan.bits);
    let result_timeout = Duration::from_millis(t.result_timeout_ms);
    let stall = Duration::from_millis(t.stall_timeout_ms);
    let record_corrected = plan.config.recording.corrected;
    // A stage thread that fails ends the session: threads are not restarted, and the others
    // would wait out their timeouts (the capture up to `stall_timeout_ms`, ten minutes for a
    // replay) for results that cannot come.
    let fatal = |r: Result<(), StageError>| {
        if r.is_err() {
            stop.store(true, Ordering::Relaxed);
        }
        r.map(|_| 0)
    };
    let fatal = &fatal;
    let recorder_done = AtomicBool::new(false);
    std::thread::scope(|s| -> Result<SessionSummary, SessionError> {
        let (bus, ctx) = (&bus, &ctx);
        let mut handles = Vec::new();
        handles.push(s.spawn(move || fatal(run_correction(bus, ctx, &correction))));
        handles.push(s.spawn(move || {
            fatal(run_contours(
                bus,
                ctx,
                &mut contours,
                &mut predictor,
                result_timeout,
                false,
            ))
        }));
        for r in regs.iter_mut() {
            handles.push(s.spawn(move || fatal(run_registration(bus, ctx, r))));
        }
        for d in depths.iter_mut() {
            handles.push(s.spawn(move || fatal(run_depth(bus, ctx, d, result_timeout))));
        }
        let rec = s.spawn(|| {
            fatal(run_recorder(bus, ctx, &mut recorder, record_corrected))?;
            Ok::<_, StageError>((recorder.totals(), recorder.latencies_ns().to_vec()))
        });
        // Set once the recorder has joined: `stop` is no end for the watcher, since Ctrl-C
        // sets it while the recorder still writes what is pending.
        let recorder_done = &recorder_done;
        let watcher = s.spawn(move || {
            // Publisher and monitor share one channel, made by whichever asks first: nothing
            // the recorder sends is missed.
            let Ok(mut progress) = bus.monitor::<ProgressHeader, u8>(&ctx.topics.progress) else {
                return;
            };
            observer.ready();
            // Until the recorder has joined; its last messages are in the channel by then.
            loop {
                let done = recorder_done.load(Ordering::Acquire);
                while let Ok(Some(p)) = progress.try_recv(|h, _| *h) {
                    observer.progress(&p);
                }
                if done {
                    break;
                }
                std::thread::sleep(MONITOR_INTERVAL);
            }
        });
        let frames_in = run_capture(bus, ctx, source.as_mut(), w, h, bits, stall);
        let recorded = rec.join();
        recorder_done.store(true, Ordering::Release);
        // The recorder has finished (or failed): nothing downstream is needed any more.
        stop.store(true, Ordering::Relaxed);
        let _ = watcher.join();
        let mut first_err: Option<StageError> = None;
        for hdl in handles {
            match hdl.join() {
                Ok(Err(e)) => {
                    first_err.get_or_insert(e);
                }
                Ok(Ok(_)) => {}
                Err(_) => {
                    first_err.get_or_insert(StageError::Stage {
                        stage: "thread",
                        detail: "a stage thread panicked".into(),
                    });
                }
            }
        }
        let frames_in = frames_in?;
        let (totals, lat) = match recorded {
            Ok(r) => r?,
            Err(_) => {
                return Err(SessionError::Stage(StageError::Stage {
                    stage: StageId::Recorder.name(),
                    detail: "the recorder thread panicked".into(),
                }));
            }
        };
        if let Some(e) = first_err {
            return Err(e.into());
        }
        Ok(SessionSummary {
            recording: plan.out.clone(),
            frames_in,
            totals,
            latency_ms: latency_summary(&lat),
        })
    })
}

/// The file a stage process creates once its ports exist.
pub fn ready_file(dir: &Path, stage: StageId) -> PathBuf {
    dir.join(format!("ready-{}", stage.name()))
}

/// The body of `fluorotrack stage NAME --session DIR`: one stage as a process on the
/// session's iceoryx2 domain, until the end of the stream has passed or SIGTERM/SIGINT.
pub fn run_stage_process(stage: StageId, dir: &Path, resume: bool) -> Result<(), SessionError> {
    use super::transport::ipc::IpcBus;
    let plan = SessionPlan::load(dir)?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone()).map_err(setup)?;
    }
    let orphaned = watch_for_orphaning(stage, &stop);
    let bus = Bus::Ipc(IpcBus::new(&plan.prefix, &plan.id, stage.name()).map_err(setup)?);
    let ctx = LoopContext {
        topics: plan.topics(),
        stop: stop.clone(),
        ready_file: Some(ready_file(dir, stage)),
    };
    let t = &plan.config.tracking;
    match stage {
        StageId::Capture => {
            let mut source = plan.open_source(StopSignal::from_flag(stop.clone()))?;
            run_capture(
                &bus,
                &ctx,
                source.as_mut(),
                plan.scope.width_px,
                plan.scope.height_px,
                plan.bits,
                Duration::from_millis(t.stall_timeout_ms),
            )?;
        }
        StageId::Correction => run_correction(&bus, &ctx, &plan.correction_stage()?)?,
        StageId::Contours => {
            let (mut stage, mut predictor) = plan.contour_stage()?;
            run_contours(
                &bus,
                &ctx,
                &mut stage,
                &mut predictor,
                Duration::from_millis(t.result_timeout_ms),
                resume,
            )?
        }
        StageId::RegistrationFemoral | StageId::RegistrationTibial => {
            let c = if stage == StageId::RegistrationFemoral {
                Component::Femoral
            } else {
                Component::Tibial
            };
            run_registration(&bus, &ctx, &mut plan.registration_stage(c)?)?
        }
        StageId::DepthFemoral | StageId::DepthTibial => {
            let c = if stage == StageId::DepthFemoral {
                Component::Femoral
            } else {
                Component::Tibial
            };
            run_depth(
                &bus,
                &ctx,
                &mut plan.depth_stage(c)?,
                Duration::from_millis(t.result_timeout_ms),
            )?
        }
        StageId::Recorder => {
            // A restarted recorder's file is not finished, whatever an earlier one marked.
            let _ = std::fs::remove_file(ended_file(dir, stage));
            let mut rec = plan.recorder_stage(resume)?;
            run_recorder(&bus, &ctx, &mut rec, plan.config.recording.corrected)?;
            // The file is finished: what a stage whose supervisor is gone waits for.
            if let Err(e) = std::fs::write(ended_file(dir, stage), b"ended") {
                tracing::warn!("recorder: cannot mark the finished recording: {e}");
            }
            return Ok(());
        }
    }
    // iceoryx2 drops what a subscriber has not yet received when its publisher goes away
    // (iceoryx2 issues #39, #337): a stage that has passed the end of the stream on stays,
    // ports open, until the supervisor ends it once the recorder has finished (or, should
    // the supervisor be gone, for at most `LINGER_MAX`).
    if let Err(e) = std::fs::write(ended_file(dir, stage), b"ended") {
        tracing::warn!("{}: cannot mark the end of its stream: {e}", stage.name());
    }
    let since = Instant::now();
    let recorded = ended_file(dir, StageId::Recorder);
    while !stop.load(Ordering::Relaxed) && since.elapsed() < LINGER_MAX {
        // Without a supervisor to end it, a stage goes once the recording is finished.
        if orphaned.load(Ordering::Relaxed) && recorded.exists() {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// How often a stage process looks whether its supervisor still runs.
const ORPHAN_CHECK: Duration = Duration::from_millis(200);

/// The supervisor's pid, as it hands it to the stage processes it starts: a stage that read
/// its parent's pid itself could read that of init, had the supervisor died before it looked.
pub const SUPERVISOR_PID_ENV: &str = "FLUOROTRACK_SUPERVISOR_PID";

/// How long an orphaned stage other than the capture waits for the end of the stream before
/// it stops all the same (the capture or a stage upstream died too, and no one restarts it):
/// the recorder then finishes the file with what it has.
const ORPHAN_GRACE: Duration = Duration::from_secs(60);

/// Watches, on a thread of its own, whether the supervisor that started this stage process
/// (its parent, whose pid it was handed in [`SUPERVISOR_PID_ENV`]) still runs, and returns
/// the flag set once it does not. A supervisor killed
/// outright (`kill -9`, a crash) cannot stop its stages, which run in process groups of their
/// own: a live capture would stream, and every stage run, unseen and forever. So the capture,
/// orphaned, stops the stream as Ctrl-C does; the recorder finishes the file at its end (and
/// nothing the pipeline held is lost); and every stage that has passed the end on leaves
/// once the recording is finished (`run_stage_process`), or stops after [`ORPHAN_GRACE`]
/// without an end.
fn watch_for_orphaning(stage: StageId, stop: &Arc<AtomicBool>) -> Arc<AtomicBool> {
    let orphaned = Arc::new(AtomicBool::new(false));
    let supervisor = std::env::var(SUPERVISOR_PID_ENV)
        .ok()
        .and_then(|v| v.parse::<u32>().ok())
        .unwrap_or_else(std::os::unix::process::parent_id);
    let (flag, stop) = (Arc::clone(&orphaned), Arc::clone(stop));
    let watch = std::thread::Builder::new()
        .name("orphan-watch".into())
        .spawn(move || {
            while std::os::unix::process::parent_id() == supervisor {
                std::thread::sleep(ORPHAN_CHECK);
            }
            tracing::warn!(
                "{}: the supervisor (process {supervisor}) is gone; {}",
                stage.name(),
                if stage == StageId::Capture {
                    "ending the stream"
                } else {
                    "leaving after the end of the stream"
                }
            );
            flag.store(true, Ordering::Relaxed);
            if stage != StageId::Capture {
                std::thread::sleep(ORPHAN_GRACE);
                tracing::warn!(
                    "{}: no end of the stream {} s after the supervisor died; stopping",
                    stage.name(),
                    ORPHAN_GRACE.as_secs()
                );
            }
            stop.store(true, Ordering::Relaxed);
        });
    if let Err(e) = watch {
        tracing::warn!("{}: cannot watch for the supervisor: {e}", stage.name());
    }
    orphaned
}

/// Longest a stage process stays after the end of its stream, waiting to be told to exit.
const LINGER_MAX: Duration = Duration::from_secs(60);

/// The file a stage process creates once it has passed the end of the stream on (the
/// capture's tells the supervisor the stream is over).
pub fn ended_file(dir: &Path, stage: StageId) -> PathBuf {
    dir.join(format!("ended-{}", stage.name()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_that_will_not_fit_is_said_before_the_session_starts() {
        // The soak that filled this machine's disk: 4.9 GB free for 4500 frames.
        const GB: u64 = 1_000_000_000;
        let short = short_of_room(4_900_000_000, 4500, false, GB).expect("short");
        assert!(
            short.contains("4.9 GB free") && short.contains("6.8 GB needed"),
            "{short}"
        );
        assert!(short_of_room(35 * GB, 4500, false, GB).is_none());
        // The corrected frames double it; the room to keep free counts too.
        assert!(short_of_room(8 * GB, 4500, true, GB).is_some());
        assert!(short_of_room(7 * GB, 4500, false, 0).is_none());
        assert!(short_of_room(7 * GB, 4500, false, GB).is_some());
        let no_reserve = short_of_room(GB, 4500, false, 0).expect("short");
        assert!(no_reserve.contains("a full disk stops"), "{no_reserve}");
        let dir = tempfile::tempdir().expect("temp dir");
        let free = crate::files::free_bytes(&dir.path().join("x.mcap")).expect("statvfs answers");
        assert!(free > 0);
    }

    /// A minimal config with `text` added: top-level keys before the first table, tables
    /// after `[capture]`.
    fn parse(text: &str) -> Result<PipelineConfig, SessionError> {
        let capture = "[capture]\nadapter = \"synthetic\"\nframes = 3\n";
        let full = if text.starts_with('[') {
            format!("{capture}{text}")
        } else {
            format!("{text}\n{capture}")
        };
        PipelineConfig::parse(&full, Path::new("test.toml"))
    }

    /// Every spelling the config's comments promise, and the plan's JSON round trip (how the
    /// stage processes read it).
    #[test]
    fn the_distortion_source_takes_a_keyword_a_table_or_a_path() {
        for (text, expected) in [
            ("distortion = \"grid\"", DistortionSource::Grid),
            ("distortion = \"none\"", DistortionSource::None),
            (
                "distortion = { file = \"d.toml\" }",
                DistortionSource::File("d.toml".into()),
            ),
            (
                "distortion = \"calib/distortion.toml\"",
                DistortionSource::File("calib/distortion.toml".into()),
            ),
        ] {
            let config = match parse(text) {
                Ok(c) => c,
                Err(e) => panic!("{text}: {e}"),
            };
            assert_eq!(config.distortion, expected, "{text}");
            let json = serde_json::to_string(&config.distortion).unwrap_or_default();
            let back: Result<DistortionSource, _> = serde_json::from_str(&json);
            assert_eq!(back.ok(), Some(expected), "{json}");
        }
        let err = parse("distortion = \"gird\"")
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(err.contains("test.toml") && err.contains("gird"), "{err}");
    }

    /// `[implant_frames]` reads into the config (and the shipped JTML frames file in the form
    /// `track --implant-frames` reads); a frame with skewed axes is refused naming the table.
    #[test]
    fn implant_frames_are_read_from_the_config_and_bad_ones_refused() {
        let config =
            match parse("[implant_frames.tibial]\nanterior = [-1, 0, 0]\nproximal = [0, 1, 0]\n") {
                Ok(c) => c,
                Err(e) => panic!("{e}"),
            };
        let frames = config.implant_frames.unwrap_or_default();
        assert!(frames.femoral.is_model_frame() && !frames.tibial.is_model_frame());
        assert_eq!(parse("").ok().and_then(|c| c.implant_frames), None);
        let err = parse("[implant_frames.femoral]\nproximal = [0, 1, 0]\n")
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("test.toml") && err.contains("perpendicular"),
            "{err}"
        );
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/jtml_kneel1_frames.toml");
        let text = std::fs::read_to_string(&shipped).unwrap_or_default();
        let jtml = ImplantFrames::parse_toml(&text);
        assert!(
            jtml.is_ok_and(|f| !f.femoral.is_model_frame() && !f.tibial.is_model_frame()),
            "{}",
            shipped.display()
        );
    }

    /// Every run config the repository ships parses and passes the load checks (a template's
    /// paths are the user's to fill in, so only their spelling is checked here).
    #[test]
    fn the_shipped_run_configs_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        for name in [
            "chair_rise_live.toml",
            "chair_rise_cycles.toml",
            "chair_rise_ml_motion.toml",
            "replay.toml",
            "image_sequence.toml",
            "watch_folder.toml",
        ] {
            let path = dir.join(name);
            if let Err(e) = PipelineConfig::load(&path) {
                panic!("{name}: {e}");
            }
        }
        let watch = PipelineConfig::load(&dir.join("watch_folder.toml")).ok();
        assert!(matches!(
            watch.map(|c| c.capture),
            Some(CaptureConfig::Watch {
                femoral: Some(_),
                init_tibial: Some(_),
                ..
            })
        ));
    }

    /// Settings that parse but would fail every frame, or put the start behind the focus,
    /// are refused when the config is read, naming the setting.
    #[test]
    fn settings_that_would_fail_every_frame_are_refused_at_load() {
        for (text, setting) in [
            ("[tracking]\nband_px = nan", "tracking.band_px"),
            (
                "[tracking]\nrecover_band_px = -5.0",
                "tracking.recover_band_px",
            ),
            ("[tracking]\nmax_iterations = 0", "tracking.max_iterations"),
            ("[tracking]\nmax_fit_points = 10", "tracking.max_fit_points"),
            ("[detector]\nsigma_px = 0.1", "sigma_px"),
            (
                "[initial.femoral]\ntranslation_mm = [0.0, nan, -840.0]\neuler312_deg = [0.0, 0.0, 0.0]",
                "initial.femoral",
            ),
            (
                "[initial.tibial]\ntranslation_mm = [0.0, 0.0, 840.0]\neuler312_deg = [0.0, 0.0, 0.0]",
                "behind the X-ray focus",
            ),
        ] {
            match parse(text) {
                Ok(_) => panic!("{text}: accepted"),
                Err(e) => {
                    let e = e.to_string();
                    assert!(
                        e.contains("test.toml") && e.contains(setting),
                        "{text}: {e}"
                    );
                }
            }
        }
        assert!(parse("[tracking]\nband_px = 20.0").is_ok());
        assert!(parse("[tracking]\nmax_fit_points = 0").is_ok());
    }

    /// A start pose must put the model where the fluoroscope sees it: between the focus and
    /// the detector, and inside the image.
    #[test]
    fn a_start_pose_out_of_the_fluoroscopes_view_is_refused() {
        let scope = Fluoroscope::paper_simulation();
        let mesh = TriMesh::cuboid(nalgebra::Vector3::new(30.0, 20.0, 10.0));
        let at = |x: f64, z: f64| {
            Pose::from_parts(
                nalgebra::Translation3::new(x, 0.0, z),
                nalgebra::UnitQuaternion::identity(),
            )
        };
        assert_eq!(start_in_view(&scope, &mesh, &at(10.0, -850.0)), Ok(()));
        // Partly in view: the centre beyond the image's right edge (at 850 mm the image's
        // half-width of 153.6 mm covers 124 mm), the box's left end inside it.
        assert_eq!(start_in_view(&scope, &mesh, &at(140.0, -850.0)), Ok(()));
        for (pose, expected) in [
            (
                at(0.0, -5000.0),
                "5000 mm from the focus, beyond the detector",
            ),
            (at(0.0, 5.0), "5 mm behind the X-ray focus"),
            (at(0.01, -0.85), "part of the model behind the X-ray focus"),
            (
                at(400.0, -850.0),
                "the whole model outside the 1024×1024 image",
            ),
        ] {
            match start_in_view(&scope, &mesh, &pose) {
                Ok(()) => panic!("{pose:?} accepted"),
                Err(e) => assert!(e.contains(expected), "{e}"),
            }
        }
    }

    /// The config's start poses win unless it says `source_first`, and the source's fill in
    /// where the config gives none; where each came from is named.
    #[test]
    fn the_start_poses_come_from_the_config_or_the_source_in_the_order_asked() {
        let at = |z: f64| {
            Pose::from_parts(
                nalgebra::Translation3::new(0.0, 0.0, z),
                nalgebra::UnitQuaternion::identity(),
            )
        };
        let recorded = [Some(at(-800.0)), Some(at(-810.0))];
        let mcap = "[capture]\nadapter = \"mcap\"\npath = \"in.mcap\"\n";
        let starts = "[initial.femoral]\ntranslation_mm = [0.0, 0.0, -840.0]\neuler312_deg = [0.0, 0.0, 0.0]\n\
                      [initial.tibial]\ntranslation_mm = [0.0, 0.0, -850.0]\neuler312_deg = [0.0, 0.0, 0.0]\n";
        let depths = |text: String, source: [Option<Pose>; 2]| {
            let config = PipelineConfig::parse(&text, Path::new("test.toml")).unwrap();
            initial_poses(&config, &source)
                .map(|[f, t]| ((f.0.translation.z, t.0.translation.z), f.1))
                .map_err(|e| e.to_string())
        };
        let config_first = depths(format!("{mcap}{starts}"), recorded);
        assert_eq!(
            config_first,
            Ok(((-840.0, -850.0), "[initial.femoral]".to_owned()))
        );
        let source_first = format!("{mcap}[initial]\nsource_first = true\n{starts}");
        assert_eq!(
            depths(source_first.clone(), recorded),
            Ok((
                (-800.0, -810.0),
                "in.mcap: its first tracked pose".to_owned()
            ))
        );
        // A recording never tracked: the config's poses after all; one tracked only in part:
        // each component where it has one.
        assert_eq!(
            depths(source_first.clone(), [None; 2]),
            Ok(((-840.0, -850.0), "[initial.femoral]".to_owned()))
        );
        assert_eq!(
            depths(source_first, [Some(at(-800.0)), None]).map(|d| d.0),
            Ok((-800.0, -850.0))
        );
        assert_eq!(
            depths(mcap.to_owned(), recorded).map(|d| d.0),
            Ok((-800.0, -810.0))
        );
        let none = depths(mcap.to_owned(), [Some(at(-800.0)), None]).unwrap_err();
        assert!(
            none.contains(
                "no start pose for the tibial component (in.mcap holds no tracked tibial pose"
            ),
            "{none}"
        );
    }
}
