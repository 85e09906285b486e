//! Evaluation curves: RMSD (Eq. 3) against the error given to one DOF, the other five at the
//! truth (Fig. 4, Sec. III-A1; Fig. 5, Sec. III-A2).
//!
//! The contours are rendered once at the known pose; every sample moves the *model* by one
//! DOF error and scores it against those fixed contours with a global search on every ray, so
//! each curve contains, besides the given error, the pixel quantisation of the contours and
//! the distance map's error — the jag the paper points out on the depth curve (Sec. III-A1).
//!
//! DOF errors are camera-frame increments about the model centroid
//! ([`apply_camera_increment`]): `tx`, `ty` translate across the image, `tz` along the optical
//! axis (depth), `rx`, `ry`, `rz` rotate about camera axes through the centroid. Offsets are mm
//! for translations and degrees for rotations at the edges (CSV, plots, summary); radians
//! inside.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Vector3;
use plotters::prelude::*;
use plotters::style::FontStyle;
use serde::Serialize;

use super::paper_sim::{ComponentInput, view_pose};
use crate::imaging::Fluoroscope;
use crate::model::Component;
use crate::pose::{Pose, apply_camera_increment};
use crate::registration::cost::RayCost;
use crate::synthetic::silhouette::{ContourPrecision, Silhouette, SilhouetteError};

/// The font embedded for plot text (DejaVu Sans, Bitstream Vera licence: see
/// `fonts/LICENSE-DejaVu.txt`). The ab_glyph backend of plotters has no system fonts.
static FONT_TTF: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");

/// Offset (mm or deg) at which [`CurveSummary`] reports the RMSD rise: the scale of the
/// paper's ±1 mm depth sampling (Sec. III-A3) and of a typical final error.
pub const PROBE_OFFSET: f64 = 1.0;

/// RMSD level (mm) at which [`CurveSummary`] reports the half-width of a curve.
pub const HALF_WIDTH_LEVEL_MM: f64 = 0.5;

/// One of the six pose parameters, as a camera-frame error about the model centroid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Dof {
    /// Translation along camera x (across the image, mm).
    Tx,
    /// Translation along camera y (across the image, mm).
    Ty,
    /// Translation along camera z, the optical axis: depth (mm).
    Tz,
    /// Rotation about camera x through the centroid (deg at the edges).
    Rx,
    /// Rotation about camera y through the centroid.
    Ry,
    /// Rotation about camera z (in the image plane) through the centroid.
    Rz,
}

impl Dof {
    /// All six, translations first (the paper's panel order, Fig. 5(a)–(f)).
    pub const ALL: [Dof; 6] = [Dof::Tx, Dof::Ty, Dof::Tz, Dof::Rx, Dof::Ry, Dof::Rz];

    /// Name used in files and tables.
    pub fn name(self) -> &'static str {
        match self {
            Dof::Tx => "tx",
            Dof::Ty => "ty",
            Dof::Tz => "tz",
            Dof::Rx => "rx",
            Dof::Ry => "ry",
            Dof::Rz => "rz",
        }
    }

    /// Unit of the offset at the edges.
    pub fn unit(self) -> &'static str {
        if self.is_rotation() { "deg" } else { "mm" }
    }

    /// Whether this is a rotation.
    pub fn is_rotation(self) -> bool {
        matches!(self, Dof::Rx | Dof::Ry | Dof::Rz)
    }

    /// Camera axis index (0 = x, 1 = y, 2 = z).
    fn axis(self) -> usize {
        match self {
            Dof::Tx | Dof::Rx => 0,
            Dof::Ty | Dof::Ry => 1,
            Dof::Tz | Dof::Rz => 2,
        }
    }

    /// Legend/axis label.
    fn label(self) -> &'static str {
        match self {
            Dof::Tx => "tx (X translation)",
            Dof::Ty => "ty (Y translation)",
            Dof::Tz => "tz (Z translation, depth)",
            Dof::Rx => "rx (rotation about X)",
            Dof::Ry => "ry (rotation about Y)",
            Dof::Rz => "rz (rotation about Z)",
        }
    }

    /// The truth moved by `offset` (mm, or deg for rotations) of this DOF about the centroid.
    pub fn perturb(
        self,
        truth: &Pose,
        centroid_camera: &nalgebra::Point3<f64>,
        offset: f64,
    ) -> Pose {
        let mut v_mm = Vector3::zeros();
        let mut omega_rad = Vector3::zeros();
        if self.is_rotation() {
            omega_rad[self.axis()] = offset.to_radians();
        } else {
            v_mm[self.axis()] = offset;
        }
        apply_camera_increment(truth, centroid_camera, &omega_rad, &v_mm)
    }
}

/// Settings of the evaluation curves. Defaults follow Figs. 4 and 5.
#[derive(Debug, Clone, Serialize)]
pub struct CurveSettings {
    /// Focus-to-centroid distances along the optical axis (mm): Fig. 5 uses 500, 650, 850.
    pub distances_mm: Vec<f64>,
    /// Which of [`CurveSettings::views`] lateral views of [`view_pose`] gives the orientation.
    pub view: usize,
    /// Number of views the orientation sweep of [`view_pose`] is divided into.
    pub views: usize,
    /// Half-range of the in-plane translation errors tx, ty (mm).
    pub translation_range_mm: f64,
    /// Step of tx, ty (mm).
    pub translation_step_mm: f64,
    /// Half-range of the depth error tz (mm); wider, since the depth curve is flat (Fig. 4).
    pub depth_range_mm: f64,
    /// Step of tz (mm).
    pub depth_step_mm: f64,
    /// Half-range of the rotation errors (deg).
    pub rotation_range_deg: f64,
    /// Step of the rotation errors (deg).
    pub rotation_step_deg: f64,
    /// How the fixed contours are placed on the pixel grid.
    pub precision: ContourPrecision,
    /// Imaging geometry.
    pub fluoroscope: Fluoroscope,
    /// Worker threads.
    pub threads: usize,
}

impl Default for CurveSettings {
    fn default() -> Self {
        Self {
            distances_mm: vec![500.0, 650.0, 850.0],
            view: 4,
            views: 10,
            translation_range_mm: 5.0,
            translation_step_mm: 0.1,
            depth_range_mm: 20.0,
            depth_step_mm: 0.25,
            rotation_range_deg: 5.0,
            rotation_step_deg: 0.1,
            precision: ContourPrecision::Pixel,
            fluoroscope: Fluoroscope::paper_simulation(),
            threads: 2,
        }
    }
}

impl CurveSettings {
    /// Half-range and step of a DOF (mm or deg).
    pub fn range_and_step(&self, dof: Dof) -> (f64, f64) {
        match dof {
            Dof::Tx | Dof::Ty => (self.translation_range_mm, self.translation_step_mm),
            Dof::Tz => (self.depth_range_mm, self.depth_step_mm),
            Dof::Rx | Dof::Ry | Dof::Rz => (self.rotation_range_deg, self.rotation_step_deg),
        }
    }

    /// The sampled offsets of a DOF, ascending, symmetric, with 0 exactly among them (so that
    /// every curve has its truth sample).
    pub fn offsets(&self, dof: Dof) -> Vec<f64> {
        let (range, step) = self.range_and_step(dof);
        // The small slack keeps e.g. 5.0 / 0.1 = 49.999… from dropping the end sample.
        let n = (range / step + 1e-9).floor() as i64;
        (-n..=n).map(|i| i as f64 * step).collect()
    }

    /// Samples per (component, distance): the sum over the six DOF.
    pub fn samples_per_case(&self) -> usize {
        Dof::ALL.iter().map(|&d| self.offsets(d).len()).sum()
    }

    /// The largest distance asked for (Fig. 4 is drawn there; the paper's is 850 mm).
    pub fn fig4_distance_mm(&self) -> Option<f64> {
        self.distances_mm.iter().copied().reduce(f64::max)
    }

    fn validate(&self) -> Result<(), CurvesError> {
        let bad = |m: String| Err(CurvesError::Settings(m));
        if self.distances_mm.is_empty() {
            return bad("at least one distance is needed".into());
        }
        if let Some(d) = self
            .distances_mm
            .iter()
            .find(|d| !(d.is_finite() && **d > 0.0))
        {
            return bad(format!("distance {d} mm is not a positive number"));
        }
        if self.views == 0 || self.view >= self.views {
            return bad(format!(
                "view {} must be below the number of views {}",
                self.view, self.views
            ));
        }
        for (name, range, step) in [
            (
                "translation",
                self.translation_range_mm,
                self.translation_step_mm,
            ),
            ("depth", self.depth_range_mm, self.depth_step_mm),
            ("rotation", self.rotation_range_deg, self.rotation_step_deg),
        ] {
            if !(range.is_finite() && range >= 0.0 && step.is_finite() && step > 0.0) {
                return bad(format!(
                    "{name} range {range} and step {step} must be finite, the range ≥ 0 and the step > 0"
                ));
            }
            if range / step > 1e6 {
                return bad(format!(
                    "{name} range {range} / step {step} gives more than a million samples"
                ));
            }
        }
        Ok(())
    }
}

/// One evaluation curve.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    /// Component.
    pub component: Component,
    /// Focus-to-centroid distance (mm).
    pub distance_mm: f64,
    /// The DOF given the error.
    pub dof: Dof,
    /// Errors given (mm, or deg for rotations), ascending, 0 included.
    pub offsets: Vec<f64>,
    /// RMSD at each offset (mm).
    pub rmsd_mm: Vec<f64>,
}

impl Curve {
    /// RMSD at the truth (offset 0).
    pub fn rmsd_at_zero_mm(&self) -> Option<f64> {
        self.offsets
            .iter()
            .position(|&o| o == 0.0)
            .map(|i| self.rmsd_mm[i])
    }

    /// RMSD at any offset within the sampled range, linearly interpolated.
    pub fn rmsd_at(&self, offset: f64) -> Option<f64> {
        let (first, last) = (*self.offsets.first()?, *self.offsets.last()?);
        let tol = 1e-9 * (1.0 + offset.abs());
        if offset < first - tol || offset > last + tol {
            return None;
        }
        let offset = offset.clamp(first, last);
        let k = self.offsets.partition_point(|&o| o < offset);
        if k == 0 {
            return Some(self.rmsd_mm[0]);
        }
        let (x0, x1) = (self.offsets[k - 1], self.offsets[k]);
        let (y0, y1) = (self.rmsd_mm[k - 1], self.rmsd_mm[k]);
        Some(y0 + (y1 - y0) * (offset - x0) / (x1 - x0))
    }

    /// Where the curve first reaches `level_mm` walking outwards from 0 on each side
    /// (`(negative side, positive side)`, linearly interpolated; `None` if not within range).
    pub fn crossings(&self, level_mm: f64) -> (Option<f64>, Option<f64>) {
        let Some(z) = self.offsets.iter().position(|&o| o == 0.0) else {
            return (None, None);
        };
        let cross = |a: usize, b: usize| {
            let (x0, x1) = (self.offsets[a], self.offsets[b]);
            let (y0, y1) = (self.rmsd_mm[a], self.rmsd_mm[b]);
            if y1 == y0 {
                x1
            } else {
                x0 + (x1 - x0) * (level_mm - y0) / (y1 - y0)
            }
        };
        if self.rmsd_mm[z] >= level_mm {
            return (Some(0.0), Some(0.0));
        }
        let minus = (0..z)
            .rev()
            .find(|&i| self.rmsd_mm[i] >= level_mm)
            .map(|i| cross(i + 1, i));
        let plus = (z + 1..self.offsets.len())
            .find(|&i| self.rmsd_mm[i] >= level_mm)
            .map(|i| cross(i - 1, i));
        (minus, plus)
    }
}

/// Every curve of a run, with what was used to make them.
#[derive(Debug, Clone, Serialize)]
pub struct CurveSet {
    /// The settings.
    pub settings: CurveSettings,
    /// Contour points per `component/distance`.
    pub contour_points: BTreeMap<String, usize>,
    /// Curves in (component, distance, DOF) order.
    #[serde(skip)]
    pub curves: Vec<Curve>,
}

/// The curves could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum CurvesError {
    /// The model does not fit in the image at this distance (Fig. 5's nearest distance is
    /// the one at risk: magnification grows as the model nears the focus).
    #[error(
        "{component} component at {distance_mm} mm from the focus: the silhouette leaves the image \
         (choose a larger distance or a larger detector)"
    )]
    OutsideImage {
        /// Component name.
        component: &'static str,
        /// Focus-to-centroid distance (mm).
        distance_mm: f64,
        /// The renderer's report.
        source: SilhouetteError,
    },
    /// The silhouette at the truth could not be rendered for another reason.
    #[error("{component} component at {distance_mm} mm from the focus: no usable silhouette")]
    Silhouette {
        /// Component name.
        component: &'static str,
        /// Focus-to-centroid distance (mm).
        distance_mm: f64,
        /// The renderer's report.
        source: SilhouetteError,
    },
    /// Bad settings.
    #[error("curve settings: {0}")]
    Settings(String),
    /// A worker thread panicked.
    #[error("a curve worker thread panicked")]
    Worker,
    /// A file could not be written.
    #[error("writing {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A figure could not be drawn or encoded.
    #[error("plotting {path}: {message}")]
    Plot {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
}

/// The known pose for a component at `distance_mm`: the orientation and lateral position of
/// [`view_pose`]`(component, view, views, ·)`, moved along the optical axis so the centroid
/// G is exactly `distance_mm` in front of the focus ("a distance of 850 mm between the X-ray
/// focus and the implant CAD model", Sec. III-A1) — `view_pose` adds up to ±20 mm of depth
/// scatter, which would blur the distance comparison of Fig. 5.
pub fn true_pose(
    component: Component,
    centroid_model: &nalgebra::Point3<f64>,
    settings: &CurveSettings,
    distance_mm: f64,
) -> Pose {
    let mut pose = view_pose(component, settings.view, settings.views, distance_mm);
    let g = pose * centroid_model;
    pose.translation.vector.z += -distance_mm - g.z;
    pose
}

struct Case<'a> {
    input: &'a ComponentInput<'a>,
    distance_mm: f64,
    truth: Pose,
    centroid_camera: nalgebra::Point3<f64>,
    points: Vec<crate::contours::ContourPoint>,
}

/// Computes every curve: for each component and distance, renders the contours at the true
/// pose once, then samples the RMSD of each DOF's offsets on `settings.threads` threads.
/// `tick` is called after every sample (progress display).
pub fn compute(
    inputs: &[ComponentInput<'_>],
    settings: &CurveSettings,
    tick: &(dyn Fn() + Sync),
) -> Result<CurveSet, CurvesError> {
    settings.validate()?;
    if inputs.is_empty() {
        return Err(CurvesError::Settings("no component given".into()));
    }
    let scope = &settings.fluoroscope;
    let mut cases = Vec::new();
    let mut contour_points = BTreeMap::new();
    for input in inputs {
        let centroid_model = input.map.centroid_model();
        for &distance_mm in &settings.distances_mm {
            let truth = true_pose(input.component, &centroid_model, settings, distance_mm);
            let component = input.component.name();
            let sil = Silhouette::render(input.mesh, &truth, scope).map_err(|source| {
                if matches!(source, SilhouetteError::OutsideImage { .. }) {
                    CurvesError::OutsideImage {
                        component,
                        distance_mm,
                        source,
                    }
                } else {
                    CurvesError::Silhouette {
                        component,
                        distance_mm,
                        source,
                    }
                }
            })?;
            let points = sil.contour_points(scope, settings.precision);
            let [c0, c1, r0, r1] = sil.bbox_px();
            tracing::info!(
                component,
                distance_mm,
                contour_points = points.len(),
                bbox_px = ?[c0, c1, r0, r1],
                "contours at the true pose"
            );
            contour_points.insert(format!("{component}/{distance_mm}"), points.len());
            cases.push(Case {
                input,
                distance_mm,
                centroid_camera: truth * centroid_model,
                truth,
                points,
            });
        }
    }
    // One job per sample, so both threads stay busy to the end and the bar moves smoothly.
    let offsets: Vec<(Dof, Vec<f64>)> =
        Dof::ALL.iter().map(|&d| (d, settings.offsets(d))).collect();
    let mut jobs = Vec::new();
    for c in 0..cases.len() {
        for (k, (_, offs)) in offsets.iter().enumerate() {
            for i in 0..offs.len() {
                jobs.push((c, k, i));
            }
        }
    }
    let next = AtomicUsize::new(0);
    let results: Vec<Vec<(usize, f64)>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..settings.threads.max(1))
            .map(|_| {
                s.spawn(|| {
                    // Each thread keeps its own cost per case: RayCost holds search scratch.
                    let mut costs: Vec<Option<RayCost<'_>>> =
                        (0..cases.len()).map(|_| None).collect();
                    let mut out = Vec::new();
                    loop {
                        let j = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&(c, k, i)) = jobs.get(j) else {
                            break;
                        };
                        let case = &cases[c];
                        let cost = costs[c].get_or_insert_with(|| {
                            RayCost::new(case.input.map, scope, &case.points)
                        });
                        let (dof, offs) = &offsets[k];
                        let pose = dof.perturb(&case.truth, &case.centroid_camera, offs[i]);
                        out.push((j, cost.rmsd_mm(&pose)));
                        tick();
                    }
                    out
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().map_err(|_| CurvesError::Worker))
            .collect::<Result<Vec<_>, _>>()
    })?;
    let mut rmsd = vec![f64::NAN; jobs.len()];
    for (j, v) in results.into_iter().flatten() {
        rmsd[j] = v;
    }
    let mut curves = Vec::new();
    let mut j = 0;
    for case in &cases {
        for (dof, offs) in &offsets {
            let values = rmsd[j..j + offs.len()].to_vec();
            j += offs.len();
            curves.push(Curve {
                component: case.input.component,
                distance_mm: case.distance_mm,
                dof: *dof,
                offsets: offs.clone(),
                rmsd_mm: values,
            });
        }
    }
    Ok(CurveSet {
        settings: settings.clone(),
        contour_points,
        curves,
    })
}

/// `curves.csv`: `component,distance_mm,dof,offset,rmsd_mm`, one row per sample; `offset` is
/// mm for tx/ty/tz and degrees for rx/ry/rz.
pub fn write_csv(path: &Path, set: &CurveSet) -> Result<(), CurvesError> {
    let mut s = String::from("component,distance_mm,dof,offset,rmsd_mm\n");
    for c in &set.curves {
        for (o, r) in c.offsets.iter().zip(&c.rmsd_mm) {
            let _ = writeln!(
                s,
                "{},{},{},{:.4},{:.6}",
                c.component.name(),
                c.distance_mm,
                c.dof.name(),
                o,
                r
            );
        }
    }
    std::fs::write(path, s).map_err(|source| CurvesError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// How sharply one curve rises about the truth.
#[derive(Debug, Clone, Serialize)]
pub struct CurveSummary {
    /// Component.
    pub component: Component,
    /// Focus-to-centroid distance (mm).
    pub distance_mm: f64,
    /// DOF.
    pub dof: Dof,
    /// Unit of the offsets ("mm" or "deg").
    pub unit: &'static str,
    /// RMSD at the truth (mm): the floor set by pixel quantisation and the distance map.
    pub rmsd_at_zero_mm: Option<f64>,
    /// RMSD rise from the truth to offset −[`PROBE_OFFSET`] (mm).
    pub rise_minus_mm: Option<f64>,
    /// RMSD rise from the truth to offset +[`PROBE_OFFSET`] (mm).
    pub rise_plus_mm: Option<f64>,
    /// Smallest RMSD of the curve (mm).
    pub min_rmsd_mm: f64,
    /// Offset of that minimum (mm or deg).
    pub argmin_offset: f64,
    /// Offset where the RMSD first reaches [`HALF_WIDTH_LEVEL_MM`] on the negative side.
    pub crossing_minus: Option<f64>,
    /// Same on the positive side.
    pub crossing_plus: Option<f64>,
    /// Half the width between the two crossings (mm or deg); `None` if either side stays
    /// below the level within the sampled range.
    pub half_width: Option<f64>,
}

/// Curvature figures of every curve (the stdout table / JSON).
pub fn summarise(set: &CurveSet) -> Vec<CurveSummary> {
    set.curves
        .iter()
        .map(|c| {
            let zero = c.rmsd_at_zero_mm();
            let rise = |x: f64| Some(c.rmsd_at(x)? - zero?);
            let (min_i, min_rmsd_mm) = c
                .rmsd_mm
                .iter()
                .copied()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((0, f64::NAN));
            let (crossing_minus, crossing_plus) = c.crossings(HALF_WIDTH_LEVEL_MM);
            CurveSummary {
                component: c.component,
                distance_mm: c.distance_mm,
                dof: c.dof,
                unit: c.dof.unit(),
                rmsd_at_zero_mm: zero,
                rise_minus_mm: rise(-PROBE_OFFSET),
                rise_plus_mm: rise(PROBE_OFFSET),
                min_rmsd_mm,
                argmin_offset: c.offsets.get(min_i).copied().unwrap_or(f64::NAN),
                crossing_minus,
                crossing_plus,
                half_width: match (crossing_minus, crossing_plus) {
                    (Some(a), Some(b)) => Some(0.5 * (b - a)),
                    _ => None,
                },
            }
        })
        .collect()
}

/// The summary as a text table.
pub fn summary_table(summaries: &[CurveSummary]) -> String {
    let opt = |v: Option<f64>, p: usize| v.map_or_else(|| "-".to_string(), |x| format!("{x:.p$}"));
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Evaluation curves (Figs. 4/5): RMSD rise at ±{PROBE_OFFSET} mm / ±{PROBE_OFFSET}° and half-width at RMSD = {HALF_WIDTH_LEVEL_MM} mm"
    );
    let _ = writeln!(
        s,
        "{:<8} {:>8} {:<4} {:>9} {:>10} {:>10} {:>9} {:>9} {:>11}",
        "comp",
        "dist mm",
        "dof",
        "RMSD0 mm",
        "rise(-1)",
        "rise(+1)",
        "min mm",
        "@offset",
        "half-width"
    );
    for r in summaries {
        let hw = match r.half_width {
            Some(h) => format!("{h:.2} {}", r.unit),
            None => "> range".to_string(),
        };
        let _ = writeln!(
            s,
            "{:<8} {:>8.0} {:<4} {:>9} {:>10} {:>10} {:>9.4} {:>5.2} {:<3} {:>11}",
            r.component.name(),
            r.distance_mm,
            r.dof.name(),
            opt(r.rmsd_at_zero_mm, 4),
            opt(r.rise_minus_mm, 4),
            opt(r.rise_plus_mm, 4),
            r.min_rmsd_mm,
            r.argmin_offset,
            r.unit,
            hw
        );
    }
    s
}

/// Registers the embedded font once; plotters' ab_glyph backend draws no text without it.
fn ensure_font() -> Result<(), String> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font("sans-serif", FontStyle::Normal, FONT_TTF)
                .map_err(|_| "the embedded DejaVu Sans font could not be parsed".to_string())
        })
        .clone()
}

/// Line colours (colour-blind-safe Okabe–Ito), one per curve in a panel.
const COLOURS: [RGBColor; 6] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
];

/// One panel: several labelled curves on shared axes.
struct Panel<'a> {
    title: String,
    x_label: String,
    x_range: (f64, f64),
    series: Vec<(String, &'a Curve)>,
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel<'_>,
    y_max_mm: f64,
) -> Result<(), String> {
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 26))
        .margin(14)
        .x_label_area_size(52)
        .y_label_area_size(70)
        .build_cartesian_2d(panel.x_range.0..panel.x_range.1, 0.0..y_max_mm)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc("RMSD (mm)")
        .label_style(("sans-serif", 17))
        .axis_desc_style(("sans-serif", 20))
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(200, 200, 200))
        .x_label_formatter(&|x| format!("{x}"))
        .y_label_formatter(&|y| format!("{y:.1}"))
        .draw()
        .map_err(|e| e.to_string())?;
    for (k, (label, curve)) in panel.series.iter().enumerate() {
        let colour = COLOURS[k % COLOURS.len()];
        chart
            .draw_series(LineSeries::new(
                curve
                    .offsets
                    .iter()
                    .copied()
                    .zip(curve.rmsd_mm.iter().copied())
                    .filter(|(_, y)| y.is_finite()),
                colour.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?
            .label(label.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 28, y)], colour.stroke_width(3))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperMiddle)
        .legend_area_size(40)
        .label_font(("sans-serif", 18))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(150, 150, 150))
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// Draws panels on a `rows × cols` grid under a title and writes the PNG. All panels share
/// the RMSD axis, so a flat curve (depth) looks flat next to the steep ones.
fn draw_figure(
    path: &Path,
    size_px: (u32, u32),
    title: &str,
    grid: (usize, usize),
    panels: &[Panel<'_>],
) -> Result<(), CurvesError> {
    let plot_err = |message: String| CurvesError::Plot {
        path: path.to_path_buf(),
        message,
    };
    ensure_font().map_err(plot_err)?;
    let y_max_mm = panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|(_, c)| c.rmsd_mm.iter().copied()))
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    // Headroom for the legend; a floor keeps an all-zero test curve drawable.
    let y_max_mm = (y_max_mm * 1.25).max(0.1);
    let (w, h) = size_px;
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot_err(e.to_string()))?;
        let body = root
            .margin(8, 0, 0, 0)
            .titled(title, ("sans-serif", 30))
            .map_err(|e| plot_err(e.to_string()))?;
        for (area, panel) in body.split_evenly(grid).iter().zip(panels) {
            draw_panel(area, panel, y_max_mm).map_err(plot_err)?;
        }
        root.present().map_err(|e| plot_err(e.to_string()))?;
    }
    let img = image::RgbImage::from_raw(w, h, buf)
        .ok_or_else(|| plot_err("image buffer size mismatch".into()))?;
    img.save(path).map_err(|e| plot_err(e.to_string()))
}

fn find(set: &CurveSet, component: Component, distance_mm: f64, dof: Dof) -> Option<&Curve> {
    set.curves
        .iter()
        .find(|c| c.component == component && c.distance_mm == distance_mm && c.dof == dof)
}

fn dof_range(set: &CurveSet, dofs: &[Dof]) -> (f64, f64) {
    let r = dofs
        .iter()
        .map(|&d| set.settings.range_and_step(d).0)
        .fold(0.0f64, f64::max)
        .max(1e-3);
    (-r, r)
}

/// Fig. 4 (Sec. III-A1): at `distance_mm`, (a) RMSD vs the translation errors tx, ty, tz and
/// (b) vs the rotation errors rx, ry, rz, side by side.
pub fn plot_fig4(
    path: &Path,
    set: &CurveSet,
    component: Component,
    distance_mm: f64,
) -> Result<(), CurvesError> {
    let group = |dofs: &[Dof]| -> Vec<(String, &Curve)> {
        dofs.iter()
            .filter_map(|&d| {
                find(set, component, distance_mm, d).map(|c| (d.label().to_string(), c))
            })
            .collect()
    };
    let translations = [Dof::Tx, Dof::Ty, Dof::Tz];
    let rotations = [Dof::Rx, Dof::Ry, Dof::Rz];
    let panels = [
        Panel {
            title: "(a) Translations".into(),
            x_label: "error given (mm)".into(),
            x_range: dof_range(set, &translations),
            series: group(&translations),
        },
        Panel {
            title: "(b) Rotations".into(),
            x_label: "error given (deg)".into(),
            x_range: dof_range(set, &rotations),
            series: group(&rotations),
        },
    ];
    if panels.iter().all(|p| p.series.is_empty()) {
        return Err(CurvesError::Plot {
            path: path.to_path_buf(),
            message: format!("no {} curves at {distance_mm} mm", component.name()),
        });
    }
    let title = format!(
        "Evaluation curves, {} component, {distance_mm} mm from the focus ({} contours)",
        component.name(),
        precision_word(set.settings.precision)
    );
    draw_figure(path, (1700, 720), &title, (1, 2), &panels)
}

/// Fig. 5 (Sec. III-A2): one panel per DOF, one curve per distance.
pub fn plot_fig5(path: &Path, set: &CurveSet, component: Component) -> Result<(), CurvesError> {
    let letters = ["a", "b", "c", "d", "e", "f"];
    let panels: Vec<Panel<'_>> = Dof::ALL
        .iter()
        .zip(letters)
        .map(|(&dof, letter)| Panel {
            title: format!("({letter}) {}", dof.label()),
            x_label: format!("error given ({})", dof.unit()),
            x_range: dof_range(set, &[dof]),
            series: set
                .settings
                .distances_mm
                .iter()
                .filter_map(|&d| find(set, component, d, dof).map(|c| (format!("{d} mm"), c)))
                .collect(),
        })
        .collect();
    if panels.iter().all(|p| p.series.is_empty()) {
        return Err(CurvesError::Plot {
            path: path.to_path_buf(),
            message: format!("no {} curves", component.name()),
        });
    }
    let title = format!(
        "Evaluation curves of the {} component at several focus-to-model distances ({} contours)",
        component.name(),
        precision_word(set.settings.precision)
    );
    draw_figure(path, (1800, 1150), &title, (2, 3), &panels)
}

fn precision_word(p: ContourPrecision) -> &'static str {
    match p {
        ContourPrecision::Pixel => "pixel-level",
        ContourPrecision::Subpixel => "sub-pixel",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TriMesh;
    use crate::model::parametric::{Detail, femoral_component};
    use crate::registration::distance_map::{DistanceMap, DistanceMapParams};

    /// The built-in femoral component with a coarse (0.5 mm) map, built once for all tests.
    fn femoral() -> &'static (TriMesh, DistanceMap) {
        static F: OnceLock<(TriMesh, DistanceMap)> = OnceLock::new();
        F.get_or_init(|| {
            let mesh = femoral_component(Detail::default());
            let params = DistanceMapParams {
                fine_spacing_mm: 0.5,
                ..DistanceMapParams::default()
            };
            let map = DistanceMap::build(&mesh, &params).unwrap();
            (mesh, map)
        })
    }

    fn small_settings() -> CurveSettings {
        CurveSettings {
            distances_mm: vec![850.0],
            translation_range_mm: 1.0,
            translation_step_mm: 0.5,
            depth_range_mm: 4.0,
            depth_step_mm: 2.0,
            rotation_range_deg: 1.0,
            rotation_step_deg: 0.5,
            ..CurveSettings::default()
        }
    }

    fn run(settings: &CurveSettings) -> CurveSet {
        let (mesh, map) = femoral();
        let input = ComponentInput {
            component: Component::Femoral,
            mesh,
            map,
        };
        compute(&[input], settings, &|| {}).unwrap()
    }

    fn small_set() -> &'static CurveSet {
        static S: OnceLock<CurveSet> = OnceLock::new();
        S.get_or_init(|| run(&small_settings()))
    }

    #[test]
    fn offsets_are_symmetric_and_include_zero() {
        let s = CurveSettings::default();
        let tx = s.offsets(Dof::Tx);
        assert_eq!(tx.len(), 101);
        assert_eq!(tx[50], 0.0);
        assert!((tx[100] - 5.0).abs() < 1e-12 && (tx[0] + 5.0).abs() < 1e-12);
        assert_eq!(s.offsets(Dof::Tz).len(), 161);
        assert_eq!(s.samples_per_case(), 5 * 101 + 161);
    }

    #[test]
    fn true_pose_puts_the_centroid_at_the_distance() {
        let (_, map) = femoral();
        let g = map.centroid_model();
        let pose = true_pose(Component::Femoral, &g, &CurveSettings::default(), 650.0);
        assert!(((pose * g).z + 650.0).abs() < 1e-9);
    }

    #[test]
    fn zero_offset_is_the_minimum_of_every_curve() {
        let set = small_set();
        let s = &set.settings;
        // Pixel-level contours scatter by pitch/√12 on the detector; at the model that is
        // scaled by distance / principal distance (Sec. III-A1: "the error of the resolution").
        let quantum_mm = s.fluoroscope.pixel_pitch_mm / 12f64.sqrt() * 850.0
            / s.fluoroscope.principal_distance_mm;
        assert_eq!(set.curves.len(), 6);
        for c in &set.curves {
            let zero = c.rmsd_at_zero_mm().unwrap();
            assert!(zero < 2.0 * quantum_mm, "{:?}: RMSD at truth {zero}", c.dof);
            for (o, r) in c.offsets.iter().zip(&c.rmsd_mm) {
                assert!(
                    *r >= zero - quantum_mm,
                    "{:?}: RMSD {r} at {o} is below the truth's {zero}",
                    c.dof
                );
            }
            // And the curve does rise away from the truth.
            let ends = c.rmsd_mm[0].min(c.rmsd_mm[c.rmsd_mm.len() - 1]);
            assert!(ends > zero, "{:?}: flat curve {:?}", c.dof, c.rmsd_mm);
        }
    }

    #[test]
    fn depth_curve_is_flatter_than_in_plane() {
        let set = small_set();
        let curve = |d| set.curves.iter().find(|c| c.dof == d).unwrap();
        let rise = |d, x| curve(d).rmsd_at(x).unwrap() - curve(d).rmsd_at_zero_mm().unwrap();
        let depth = rise(Dof::Tz, 2.0);
        for d in [Dof::Tx, Dof::Ty] {
            let in_plane = rise(d, 0.5);
            assert!(
                depth < in_plane,
                "depth rise {depth} at +2 mm is not below the {d:?} rise {in_plane} at +0.5 mm"
            );
        }
    }

    #[test]
    fn csv_has_header_and_one_row_per_sample() {
        let set = small_set();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curves.csv");
        write_csv(&path, set).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("component,distance_mm,dof,offset,rmsd_mm")
        );
        let rows: Vec<&str> = lines.collect();
        assert_eq!(rows.len(), set.settings.samples_per_case());
        assert_eq!(rows.len(), 5 * 5 + 5);
        assert!(rows.iter().all(|r| r.split(',').count() == 5));
        assert!(
            rows.iter()
                .any(|r| r.starts_with("femoral,850,tz,-4.0000,"))
        );
    }

    #[test]
    fn plots_write_decodable_pngs() {
        let set = small_set();
        let dir = tempfile::tempdir().unwrap();
        let p4 = dir.path().join("fig4.png");
        let p5 = dir.path().join("fig5.png");
        plot_fig4(&p4, set, Component::Femoral, 850.0).unwrap();
        plot_fig5(&p5, set, Component::Femoral).unwrap();
        for (p, size) in [(&p4, (1700, 720)), (&p5, (1800, 1150))] {
            assert!(std::fs::metadata(p).unwrap().len() > 1000);
            let img = image::open(p).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), size);
            // Something besides the white background was drawn.
            assert!(img.pixels().any(|px| px.0 != [255, 255, 255]));
        }
        // No curves for an absent component: a clear error, not an empty figure.
        assert!(plot_fig5(&p5, set, Component::Tibial).is_err());
    }

    #[test]
    fn summary_reports_rises_and_crossings() {
        let c = Curve {
            component: Component::Femoral,
            distance_mm: 850.0,
            dof: Dof::Tx,
            offsets: vec![-2.0, -1.0, 0.0, 1.0, 2.0],
            rmsd_mm: vec![0.9, 0.4, 0.1, 0.3, 0.7],
        };
        assert!((c.rmsd_at(0.5).unwrap() - 0.2).abs() < 1e-12);
        assert_eq!(c.rmsd_at(2.5), None);
        let (m, p) = c.crossings(0.5);
        assert!((m.unwrap() + 1.2).abs() < 1e-12);
        assert!((p.unwrap() - 1.5).abs() < 1e-12);
        let set = CurveSet {
            settings: CurveSettings::default(),
            contour_points: BTreeMap::new(),
            curves: vec![c],
        };
        let s = &summarise(&set)[0];
        assert!((s.rise_minus_mm.unwrap() - 0.3).abs() < 1e-12);
        assert!((s.rise_plus_mm.unwrap() - 0.2).abs() < 1e-12);
        assert!((s.half_width.unwrap() - 1.35).abs() < 1e-12);
        assert_eq!(s.argmin_offset, 0.0);
        assert!(summary_table(&summarise(&set)).contains("femoral"));
    }

    #[test]
    fn too_near_a_distance_is_a_clear_error() {
        let (mesh, map) = femoral();
        let input = ComponentInput {
            component: Component::Femoral,
            mesh,
            map,
        };
        // At 150 mm the magnification is 7: the ~65 mm model spans ~450 mm on a 307 mm detector.
        let settings = CurveSettings {
            distances_mm: vec![150.0],
            ..small_settings()
        };
        let err = compute(&[input], &settings, &|| {}).unwrap_err();
        assert!(matches!(err, CurvesError::OutsideImage { .. }), "{err}");
        assert!(err.to_string().contains("150 mm"), "{err}");
    }
}
