//! The `images` adapter: TIFF/PNG frames (8- or 16-bit) from a directory or a glob, in
//! natural name order (`frame_2` before `frame_10`), delivered as fast as asked.
//!
//! A directory that holds a `frames.csv` (what `fluorotrack synth --images` writes) is read
//! as that session: its frames are the files the index lists, their capture times the
//! index's, and the calibration, bead-grid frame and pitch, camera response and implant
//! models are taken from the session's side files unless the config names others. Any other
//! directory contributes every `.tif/.tiff/.png` file that is not hidden. Without
//! `frames.csv` (or with `fps` set) frame k is captured at k/fps (default 7.5 fps): file
//! modification times are not used, so a copied sequence replays identically.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::imaging::GrayFrame;
use crate::imaging::jointtrack::read_euler312;
use crate::model::TriMesh;
use crate::model::stl::parse_stl;
use crate::pipeline::capture::{
    CaptureError, CaptureItem, CapturedFrame, DetectorResponse, FrameSource, GridShot, OpenOptions,
    ShapeCheck, SourceContext, is_frame_file_name, natural_cmp, read_scope,
};
use crate::pose::Pose;
use crate::synthetic::phantoms::PhantomTruth;
use crate::synthetic::world::SynthSettings;

/// Frame rate assumed when neither the config nor a `frames.csv` gives capture times.
pub const DEFAULT_FPS: f64 = 7.5;

/// Name of the capture-time index beside an image sequence.
pub const FRAMES_INDEX: &str = "frames.csv";

/// The `images` settings (see [`super::CaptureConfig::Images`]).
pub(super) struct ImageOptions<'a> {
    pub path: &'a str,
    pub fps: Option<f64>,
    pub bits: Option<u8>,
    pub calibration: Option<&'a Path>,
    pub grid_frame: Option<&'a Path>,
    pub grid_pitch_mm: Option<f64>,
    pub femoral: Option<&'a Path>,
    pub tibial: Option<&'a Path>,
    pub init_femoral: Option<&'a Path>,
    pub init_tibial: Option<&'a Path>,
}

/// See the module doc.
pub(super) struct ImageSource {
    files: Vec<PathBuf>,
    times_ns: Vec<u64>,
    next: usize,
    shape: ShapeCheck,
    options: OpenOptions,
    context: SourceContext,
    description: String,
}

impl ImageSource {
    pub(super) fn open(o: ImageOptions<'_>, options: OpenOptions) -> Result<Self, CaptureError> {
        if let Some(fps) = o.fps
            && !(fps.is_finite() && fps > 0.0 && fps <= 10_000.0)
        {
            return Err(CaptureError::Config {
                name: "fps",
                value: fps.to_string(),
                why: "must be above 0 and at most 10000 frames/s".into(),
            });
        }
        let shape = ShapeCheck::new(o.bits)?;
        let as_dir = Path::new(o.path);
        let (files, session_dir, index) = if as_dir.is_dir() {
            let index_path = as_dir.join(FRAMES_INDEX);
            if index_path.is_file() {
                let index = read_index(&index_path)?;
                let mut files: Vec<PathBuf> = index.keys().map(|name| as_dir.join(name)).collect();
                sort_natural(&mut files);
                (files, Some(as_dir.to_path_buf()), Some(index))
            } else {
                (list_dir(as_dir)?, None, None)
            }
        } else {
            (glob_files(o.path)?, None, None)
        };
        if files.is_empty() {
            return Err(CaptureError::NoFrames {
                what: o.path.to_string(),
                detail: if index.is_some() {
                    format!(
                        "its {FRAMES_INDEX} lists no frames (without it every .tif, .tiff or .png file in the directory is taken)"
                    )
                } else if as_dir.is_dir() {
                    "the directory holds no .tif, .tiff or .png files".into()
                } else {
                    "the pattern matches no .tif, .tiff or .png files".into()
                },
            });
        }
        let times_ns: Vec<u64> = match (&index, o.fps) {
            (Some(index), None) => files
                .iter()
                .map(|f| {
                    let name = f.file_name().map(|n| n.to_string_lossy().into_owned());
                    name.and_then(|n| index.get(&n).copied()).unwrap_or(0)
                })
                .collect(),
            (_, fps) => {
                let period_ns = 1e9 / fps.unwrap_or(DEFAULT_FPS);
                (0..files.len())
                    .map(|k| (k as f64 * period_ns).round() as u64)
                    .collect()
            }
        };
        // Results are filed by capture time, and frames are taken in name order.
        if let (Some(dir), Some(_), None) = (&session_dir, &index, o.fps) {
            for (w, t) in files.windows(2).zip(times_ns.windows(2)) {
                if t[1] <= t[0] {
                    let name =
                        |f: &PathBuf| f.file_name().map(|n| n.to_string_lossy().into_owned());
                    return Err(CaptureError::File {
                        path: dir.join(FRAMES_INDEX),
                        detail: format!(
                            "{} is taken after {} (name order) but its capture time {} ns is not later than {} ns (give `fps` to time the frames at a fixed rate instead)",
                            name(&w[1]).unwrap_or_default(),
                            name(&w[0]).unwrap_or_default(),
                            t[1],
                            t[0]
                        ),
                    });
                }
            }
        }
        let context = lab_context(&o, session_dir.as_deref(), &files)?;
        let shape = shape.with_size(context.scope.map(|s| (s.width_px, s.height_px)));
        let description = format!(
            "images: {} ({} frames{})",
            o.path,
            files.len(),
            if index.is_some() && o.fps.is_none() {
                ", times from frames.csv".to_string()
            } else {
                format!(", {} fps", o.fps.unwrap_or(DEFAULT_FPS))
            }
        );
        Ok(Self {
            files,
            times_ns,
            next: 0,
            shape,
            options,
            context: SourceContext {
                nominal_fps: o.fps.or(if index.is_some() {
                    None
                } else {
                    Some(DEFAULT_FPS)
                }),
                ..context
            },
            description,
        })
    }
}

impl FrameSource for ImageSource {
    fn next_item(&mut self) -> Result<Option<CaptureItem>, CaptureError> {
        if self.options.stop.is_stopped() {
            return Ok(None);
        }
        let k = self.next;
        let Some(path) = self.files.get(k) else {
            return Ok(None);
        };
        self.next += 1;
        let capture_time_ns = self.times_ns.get(k).copied().unwrap_or(0);
        let source = path.display().to_string();
        let loaded = GrayFrame::load(path)
            .map_err(|e| e.why)
            .and_then(|f| self.shape.check(f));
        Ok(Some(match loaded {
            Ok(frame) => CaptureItem::Frame(CapturedFrame {
                frame_index: k as u64,
                capture_time_ns,
                arrival_ns: self.options.clock.now_ns(),
                frame,
                source,
                truth: None,
            }),
            Err(reason) => {
                tracing::warn!("{source}: frame {k} skipped: {reason}");
                CaptureItem::Bad {
                    frame_index: k as u64,
                    capture_time_ns,
                    source,
                    reason,
                }
            }
        }))
    }

    fn is_live(&self) -> bool {
        false
    }

    fn describe(&self) -> String {
        self.description.clone()
    }

    fn session_context(&self) -> &SourceContext {
        &self.context
    }
}

fn sort_natural(files: &mut [PathBuf]) {
    files.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
}

/// Every frame file of a directory, in natural order.
pub(super) fn list_dir(dir: &Path) -> Result<Vec<PathBuf>, CaptureError> {
    let io = |source| CaptureError::Io {
        path: dir.to_path_buf(),
        action: "cannot list the directory".into(),
        source,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let entry = entry.map_err(io)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if is_frame_file_name(&name) && !entry.path().is_dir() {
            files.push(entry.path());
        }
    }
    sort_natural(&mut files);
    Ok(files)
}

fn glob_files(pattern: &str) -> Result<Vec<PathBuf>, CaptureError> {
    let paths = glob::glob(pattern).map_err(|e| CaptureError::Config {
        name: "path",
        value: pattern.to_string(),
        why: format!("neither a directory nor a valid glob pattern: {e}"),
    })?;
    let mut files = Vec::new();
    for p in paths {
        match p {
            Ok(p) => {
                let name = p
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                if is_frame_file_name(&name) && !p.is_dir() {
                    files.push(p);
                }
            }
            // A directory on the way that cannot be read: say so, but take what can be.
            Err(e) => tracing::warn!("{pattern}: {e}"),
        }
    }
    sort_natural(&mut files);
    Ok(files)
}

/// `frames.csv`: `frame,file,capture_time_ns` rows → file name → capture time.
fn read_index(path: &Path) -> Result<HashMap<String, u64>, CaptureError> {
    let text = std::fs::read_to_string(path).map_err(|source| CaptureError::Io {
        path: path.to_path_buf(),
        action: "cannot read the frame index".into(),
        source,
    })?;
    let mut index = HashMap::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if n == 0 || line.is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        let (Some(file), Some(Ok(time))) = (cols.get(1), cols.get(2).map(|t| t.parse::<u64>()))
        else {
            return Err(CaptureError::File {
                path: path.to_path_buf(),
                detail: format!(
                    "line {}: expected `frame,file,capture_time_ns`, found {line:?}",
                    n + 1
                ),
            });
        };
        if file.contains('/') || file.contains('\\') || file.starts_with('.') {
            return Err(CaptureError::File {
                path: path.to_path_buf(),
                detail: format!(
                    "line {}: {file:?} is not a file name in this directory",
                    n + 1
                ),
            });
        }
        if index.insert((*file).to_string(), time).is_some() {
            return Err(CaptureError::File {
                path: path.to_path_buf(),
                detail: format!("line {}: {file:?} is listed a second time", n + 1),
            });
        }
    }
    Ok(index)
}

fn side_err(path: &Path, detail: impl std::fmt::Display) -> CaptureError {
    CaptureError::File {
        path: path.to_path_buf(),
        detail: detail.to_string(),
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, CaptureError> {
    std::fs::read(path).map_err(|source| CaptureError::Io {
        path: path.to_path_buf(),
        action: "cannot read".into(),
        source,
    })
}

/// A bead-grid phantom truth's pitch (`bead_grid.json`).
pub(super) fn grid_pitch_mm(json: &[u8], path: &Path) -> Result<f64, CaptureError> {
    let truth: PhantomTruth = serde_json::from_slice(json).map_err(|e| side_err(path, e))?;
    if !(truth.pitch_mm.is_finite() && truth.pitch_mm > 0.0) {
        return Err(side_err(
            path,
            format!("bead pitch {} mm is not positive", truth.pitch_mm),
        ));
    }
    Ok(truth.pitch_mm)
}

/// The camera response of a synthetic session's settings (`session.toml`).
pub(super) fn settings_response(
    toml_text: &str,
    path: &Path,
) -> Result<DetectorResponse, CaptureError> {
    let s: SynthSettings = toml::from_str(toml_text).map_err(|e| side_err(path, e))?;
    Ok(DetectorResponse {
        gamma: s.xray.gamma,
        offset_dn: s.xray.offset_dn,
    })
}

/// An implant model from STL bytes, validated (closed, outward-wound, mm).
pub(super) fn mesh(bytes: &[u8], path: &Path) -> Result<TriMesh, CaptureError> {
    let mesh = parse_stl(bytes, path).map_err(|e| side_err(path, e))?;
    mesh.validate(&path.display().to_string())
        .map_err(|e| side_err(path, e))?;
    Ok(mesh)
}

fn first_pose(path: &Path) -> Result<Pose, CaptureError> {
    let poses = read_euler312(path).map_err(|e| side_err(path, e))?;
    poses
        .first()
        .copied()
        .ok_or_else(|| side_err(path, "holds no pose row"))
}

/// Calibration, grid, response, models and start poses: the config's files, else a synthetic
/// session directory's side files.
fn lab_context(
    o: &ImageOptions<'_>,
    session_dir: Option<&Path>,
    files: &[PathBuf],
) -> Result<SourceContext, CaptureError> {
    let beside = |name: &str| session_dir.map(|d| d.join(name)).filter(|p| p.is_file());
    let pick = |given: Option<&Path>, name: &str| given.map(Path::to_path_buf).or(beside(name));
    let mut context = SourceContext {
        frame_count: Some(files.len() as u64),
        ..SourceContext::default()
    };
    if let Some(path) = pick(o.calibration, "calibration.txt") {
        let common = common_frame_size(files);
        let scope = read_scope(&path, common.unwrap_or((1024, 1024)))?;
        // A calibration that states a size no frame has is the file at fault, not the frames.
        if let Some((w, h)) = common
            && (scope.width_px, scope.height_px) != (w, h)
        {
            return Err(CaptureError::File {
                path,
                detail: format!(
                    "the calibration is for {}×{} pixel frames but the frames are {w}×{h}",
                    scope.width_px, scope.height_px
                ),
            });
        }
        context.scope = Some(scope);
    }
    let grid_path = o.grid_frame.map(Path::to_path_buf).or_else(|| {
        ["bead_grid.tif", "bead_grid.tiff", "bead_grid.png"]
            .iter()
            .find_map(|n| beside(n))
    });
    if let Some(grid_path) = grid_path {
        let pitch = match (o.grid_pitch_mm, beside("bead_grid.json")) {
            (Some(p), _) if p.is_finite() && p > 0.0 => Some(p),
            (Some(p), _) => {
                return Err(CaptureError::Config {
                    name: "grid_pitch_mm",
                    value: p.to_string(),
                    why: "must be a positive length".into(),
                });
            }
            (None, Some(json)) => Some(grid_pitch_mm(&read_bytes(&json)?, &json)?),
            (None, None) => None,
        };
        match pitch {
            Some(pitch_mm) => {
                let frame = GrayFrame::load(&grid_path).map_err(|e| side_err(&grid_path, e.why))?;
                context.distortion_grid = Some(GridShot {
                    frame,
                    pitch_mm,
                    source: grid_path.display().to_string(),
                });
            }
            None if o.grid_frame.is_some() => {
                return Err(CaptureError::Config {
                    name: "grid_pitch_mm",
                    value: "missing".into(),
                    why: format!(
                        "the bead pitch of {} is needed to calibrate from it",
                        grid_path.display()
                    ),
                });
            }
            None => tracing::warn!(
                "{}: no bead_grid.json beside it; not used for calibration",
                grid_path.display()
            ),
        }
    }
    if let Some(settings) = beside("session.toml") {
        let text = String::from_utf8_lossy(&read_bytes(&settings)?).into_owned();
        context.response = Some(settings_response(&text, &settings)?);
    }
    implants_context(
        &mut context,
        [
            pick(o.femoral, "femoral.stl").as_deref(),
            pick(o.tibial, "tibial.stl").as_deref(),
        ],
        [o.init_femoral, o.init_tibial],
    )?;
    Ok(context)
}

/// The implant models (binary or ASCII STL) and first-frame start poses (the first row of
/// each `JT_EULER_312` file, both or neither) a lab source names, into `context`.
pub(super) fn implants_context(
    context: &mut SourceContext,
    [femoral, tibial]: [Option<&Path>; 2],
    [init_femoral, init_tibial]: [Option<&Path>; 2],
) -> Result<(), CaptureError> {
    if let Some(path) = femoral {
        context.femoral_mesh = Some(mesh(&read_bytes(path)?, path)?);
    }
    if let Some(path) = tibial {
        context.tibial_mesh = Some(mesh(&read_bytes(path)?, path)?);
    }
    match (init_femoral, init_tibial) {
        (Some(f), Some(t)) => context.initial_poses = [Some(first_pose(f)?), Some(first_pose(t)?)],
        (None, None) => {}
        (Some(_), None) | (None, Some(_)) => {
            return Err(CaptureError::Config {
                name: "init_femoral / init_tibial",
                value: "only one given".into(),
                why: "give both start poses or neither".into(),
            });
        }
    }
    Ok(())
}

/// The size most of the frames have (the first such on a tie; read from the file headers;
/// `None` if no header reads), which a `JT_INTCALIB` calibration, which states none, is taken
/// for: one odd or unreadable first frame is then the one reported, not every frame after it.
fn common_frame_size(files: &[PathBuf]) -> Option<(u32, u32)> {
    crate::imaging::most_common_size(files.iter().filter_map(|f| image::image_dimensions(f).ok()))
}
