//! The paper's computer-simulation test (Sec. III-B1, Tables I and II).
//!
//! For each component, `views` synthetic contour images at typical lateral-view orientations
//! about 850 mm from the focus, without distortion or noise; from `trials` random starts within
//! ±10 mm and ±10° of the truth per view, each method registers the component, and the final
//! pose is compared to the truth. The same starts are used for every method and contour
//! precision, so the comparison is paired.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use nalgebra::{Point3, Rotation3, UnitQuaternion, Vector3};
use serde::Serialize;

use super::stats::{ErrorStats, PerDof, mean, median};
use crate::contours::ContourPoint;
use crate::imaging::Fluoroscope;
use crate::model::{Component, TriMesh};
use crate::pose::{Pose, PoseError, apply_camera_increment};
use crate::registration::cost::RayCost;
use crate::registration::distance_map::DistanceMap;
use crate::registration::{Method, RegistrationError, RegistrationParams, register};
use crate::rng::Rng;
use crate::synthetic::silhouette::{ContourPrecision, Silhouette, SilhouetteError};

/// Settings of the simulation test.
#[derive(Debug, Clone, Serialize)]
pub struct PaperSimSettings {
    /// Views per component (the paper: 10).
    pub views: usize,
    /// Random starts per view.
    pub trials: usize,
    /// Focus-to-model distance (mm; the paper: 850).
    pub distance_mm: f64,
    /// Half-range of the start's translation error per axis (mm).
    pub start_translation_mm: f64,
    /// Half-range of the start's rotation error per axis (deg).
    pub start_rotation_deg: f64,
    /// Seed of the random starts.
    pub seed: u64,
    /// Worker threads (each registration runs on one thread).
    pub threads: usize,
    /// Methods compared.
    pub methods: Vec<Method>,
    /// Contour precisions tried.
    pub precisions: Vec<ContourPrecision>,
    /// Imaging geometry.
    pub fluoroscope: Fluoroscope,
    /// Registration settings.
    pub registration: RegistrationParams,
    /// In-plane error (mm) beyond which a registration counts as failed.
    pub failure_in_plane_mm: f64,
    /// Rotation error (deg) beyond which a registration counts as failed.
    pub failure_rotation_deg: f64,
}

impl Default for PaperSimSettings {
    fn default() -> Self {
        Self {
            views: 10,
            trials: 10,
            distance_mm: 850.0,
            start_translation_mm: 10.0,
            start_rotation_deg: 10.0,
            seed: 2004,
            threads: 2,
            methods: vec![Method::Conventional, Method::Proposed, Method::SimplexSa],
            precisions: vec![ContourPrecision::Pixel, ContourPrecision::Subpixel],
            fluoroscope: Fluoroscope::paper_simulation(),
            registration: RegistrationParams::default(),
            failure_in_plane_mm: 2.0,
            failure_rotation_deg: 2.0,
        }
    }
}

/// One component's model and distance map.
pub struct ComponentInput<'a> {
    /// Which component.
    pub component: Component,
    /// Its mesh.
    pub mesh: &'a TriMesh,
    /// Its distance map.
    pub map: &'a DistanceMap,
}

/// The simulation could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum PaperSimError {
    /// A view's silhouette could not be rendered.
    #[error("{component} view {view}: {source}")]
    Silhouette {
        /// Component name.
        component: &'static str,
        /// View index.
        view: usize,
        /// Why.
        source: SilhouetteError,
    },
    /// Bad settings.
    #[error("paper-sim settings: {0}")]
    Settings(String),
    /// A registration refused its input (bad settings or start): a setup fault.
    #[error("{component} view {view} start {trial}: {source}")]
    Registration {
        /// Component name.
        component: &'static str,
        /// View index.
        view: usize,
        /// Start index.
        trial: usize,
        /// Why.
        source: RegistrationError,
    },
}

/// The outcome of one registration.
#[derive(Debug, Clone, Serialize)]
pub struct TrialRecord {
    /// Component.
    pub component: Component,
    /// View index.
    pub view: usize,
    /// Start index within the view.
    pub trial: usize,
    /// Method.
    pub method: Method,
    /// Contour precision.
    pub precision: ContourPrecision,
    /// Error per DOF `[tx, ty, tz (mm), rx, ry, rz (deg)]`.
    pub error: [f64; 6],
    /// Start error per DOF, same layout.
    pub start_error: [f64; 6],
    /// Final RMSD (mm).
    pub rmsd_mm: f64,
    /// Optimiser iterations.
    pub iterations: usize,
    /// Wall time of the registration on one thread (ms).
    pub time_ms: f64,
    /// Whether the registration reported success.
    pub converged: bool,
    /// Whether the error exceeds the failure thresholds.
    pub failed: bool,
    /// Contour points used.
    pub contour_points: usize,
}

/// Aggregate of one (precision, method, component) cell of Tables I/II.
#[derive(Debug, Clone, Serialize)]
pub struct CellSummary {
    /// RMSE per DOF (Table II).
    pub rmse: PerDof,
    /// Mean error per DOF (Table I).
    pub mean: PerDof,
    /// SD of the error per DOF (Table I).
    pub sd: PerDof,
    /// Mean final RMSD (mm).
    pub rmsd_mm: f64,
    /// Mean iterations.
    pub iterations: f64,
    /// Mean time per registration (ms).
    pub time_ms: f64,
    /// Median time per registration (ms).
    pub time_ms_median: f64,
    /// Registrations ending beyond the failure thresholds.
    pub failures: usize,
    /// Registrations that reported non-convergence.
    pub not_converged: usize,
    /// Registrations in this cell.
    pub registrations: usize,
}

/// Full result: every registration and the table cells.
#[derive(Debug, Clone, Serialize)]
pub struct PaperSimReport {
    /// The settings used.
    pub settings: PaperSimSettings,
    /// Contour points per component and view, per precision.
    pub contour_points: BTreeMap<String, Vec<usize>>,
    /// `contours → precision → methods → method → component → summary`.
    pub contours: BTreeMap<String, MethodsTable>,
    /// Every registration.
    #[serde(skip)]
    pub records: Vec<TrialRecord>,
}

/// One precision's table.
#[derive(Debug, Clone, Serialize)]
pub struct MethodsTable {
    /// `method → component → summary`.
    pub methods: BTreeMap<String, BTreeMap<String, CellSummary>>,
}

/// The known pose of view `view` of `views` for a component (lateral fluoroscopy).
///
/// Model frames are X medio-lateral, Y anterior, Z proximal; in a lateral view the beam runs
/// along X, anterior is to the right and proximal up. Femoral views sweep flexion 0–90°, the
/// typical range of a chair rise, tibial views a shank tilt of −5° to 15°; both get a few
/// degrees of out-of-plane rotation and are spread over the central field at about
/// `distance_mm` from the focus.
pub fn view_pose(component: Component, view: usize, views: usize, distance_mm: f64) -> Pose {
    let s = if views > 1 {
        view as f64 / (views - 1) as f64
    } else {
        0.5
    };
    let k = view as f64;
    // Camera x = model Y (anterior), camera y = model Z (proximal), camera z = model X.
    let lateral = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
        0.0, 1.0, 0.0, //
        0.0, 0.0, 1.0, //
        1.0, 0.0, 0.0,
    ));
    let in_plane_deg = match component {
        Component::Femoral => 90.0 * s,
        Component::Tibial => -5.0 + 20.0 * s,
    };
    let about_model_x = Rotation3::from_axis_angle(&Vector3::x_axis(), in_plane_deg.to_radians());
    let out_of_plane =
        Rotation3::from_axis_angle(&Vector3::y_axis(), (4.0 * (1.3 * k).sin()).to_radians())
            * Rotation3::from_axis_angle(
                &Vector3::x_axis(),
                (3.0 * (0.9 * k + 0.4).cos()).to_radians(),
            );
    let r = out_of_plane * lateral * about_model_x;
    let t = Vector3::new(
        15.0 * (0.7 * k).sin(),
        12.0 * (1.1 * k + 0.5).cos(),
        -distance_mm + 20.0 * (0.5 * k).sin(),
    );
    Pose::from_parts(t.into(), UnitQuaternion::from_rotation_matrix(&r))
}

/// A start pose: the truth displaced by uniform translations (camera axes) and a rotation
/// vector with uniform components, about the model centroid.
pub fn random_start(
    truth: &Pose,
    centroid_model: &Point3<f64>,
    rng: &mut Rng,
    translation_mm: f64,
    rotation_deg: f64,
) -> Pose {
    let v = Vector3::new(
        rng.uniform_range(-translation_mm, translation_mm),
        rng.uniform_range(-translation_mm, translation_mm),
        rng.uniform_range(-translation_mm, translation_mm),
    );
    let r = rotation_deg.to_radians();
    let w = Vector3::new(
        rng.uniform_range(-r, r),
        rng.uniform_range(-r, r),
        rng.uniform_range(-r, r),
    );
    apply_camera_increment(truth, &(truth * centroid_model), &w, &v)
}

struct ViewData {
    truth: Pose,
    contours: Vec<Vec<ContourPoint>>, // per precision
}

/// Runs the simulation. `tick` is called after every registration (for progress display).
pub fn run(
    inputs: &[ComponentInput<'_>],
    settings: &PaperSimSettings,
    tick: &(dyn Fn() + Sync),
) -> Result<PaperSimReport, PaperSimError> {
    if settings.views == 0
        || settings.trials == 0
        || settings.methods.is_empty()
        || settings.precisions.is_empty()
    {
        return Err(PaperSimError::Settings(
            "views, trials, methods and precisions must be non-empty".into(),
        ));
    }
    for (name, v) in [
        ("distance_mm", settings.distance_mm),
        ("start_translation_mm", settings.start_translation_mm),
        ("start_rotation_deg", settings.start_rotation_deg),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(PaperSimError::Settings(format!(
                "{name} = {v} must be finite and non-negative"
            )));
        }
    }
    // Contours of every view, once.
    let mut views: Vec<Vec<ViewData>> = Vec::new();
    let mut contour_points = BTreeMap::new();
    for input in inputs {
        let mut per = Vec::new();
        for v in 0..settings.views {
            let truth = view_pose(input.component, v, settings.views, settings.distance_mm);
            let sil = Silhouette::render(input.mesh, &truth, &settings.fluoroscope).map_err(
                |source| PaperSimError::Silhouette {
                    component: input.component.name(),
                    view: v,
                    source,
                },
            )?;
            let contours: Vec<Vec<ContourPoint>> = settings
                .precisions
                .iter()
                .map(|&p| sil.contour_points(&settings.fluoroscope, p))
                .collect();
            for (p, c) in settings.precisions.iter().zip(&contours) {
                contour_points
                    .entry(format!("{}/{}", input.component.name(), precision_name(*p)))
                    .or_insert_with(Vec::new)
                    .push(c.len());
            }
            per.push(ViewData { truth, contours });
        }
        views.push(per);
    }
    // Jobs: every (component, view, trial, precision, method).
    let mut jobs = Vec::new();
    for c in 0..inputs.len() {
        for v in 0..settings.views {
            for t in 0..settings.trials {
                for p in 0..settings.precisions.len() {
                    for &m in &settings.methods {
                        jobs.push((c, v, t, p, m));
                    }
                }
            }
        }
    }
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let setup_error: Mutex<Option<PaperSimError>> = Mutex::new(None);
    let records = Mutex::new(Vec::with_capacity(jobs.len()));
    std::thread::scope(|scope| {
        for _ in 0..settings.threads.max(1) {
            scope.spawn(|| {
                loop {
                    if abort.load(Ordering::Relaxed) {
                        break;
                    }
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&(c, v, t, p, method)) = jobs.get(i) else {
                        break;
                    };
                    let input = &inputs[c];
                    let view = &views[c][v];
                    let mut rng = Rng::seed_from_u64(
                        settings.seed ^ ((c as u64) << 40) ^ ((v as u64) << 20) ^ t as u64,
                    );
                    let start = random_start(
                        &view.truth,
                        &input.map.centroid_model(),
                        &mut rng,
                        settings.start_translation_mm,
                        settings.start_rotation_deg,
                    );
                    let points = &view.contours[p];
                    let mut cost = RayCost::new(input.map, &settings.fluoroscope, points)
                        .with_silhouette_aid(input.mesh);
                    let mut params = settings.registration;
                    params.simplex_sa.seed = rng.next_u64();
                    params.contour_noise_mm = contour_noise_mm(settings, settings.precisions[p]);
                    let started = Instant::now();
                    let result = register(&mut cost, &start, method, &params);
                    let time_ms = started.elapsed().as_secs_f64() * 1e3;
                    let (reg, converged) = match result {
                        Ok(r) => (r, true),
                        Err(RegistrationError::NotConverged { registration, .. }) => {
                            (*registration, false)
                        }
                        Err(e) => {
                            // A setup fault (bad settings or start), not a result: stop the run
                            // rather than silently shrink the statistics.
                            if let Ok(mut slot) = setup_error.lock() {
                                slot.get_or_insert_with(|| PaperSimError::Registration {
                                    component: input.component.name(),
                                    view: v,
                                    trial: t,
                                    source: e,
                                });
                            }
                            abort.store(true, Ordering::Relaxed);
                            break;
                        }
                    };
                    let err = PoseError::between(&reg.pose, &view.truth);
                    let failed = err.in_plane_mm() > settings.failure_in_plane_mm
                        || err.angle_rad().to_degrees() > settings.failure_rotation_deg;
                    let rec = TrialRecord {
                        component: input.component,
                        view: v,
                        trial: t,
                        method,
                        precision: settings.precisions[p],
                        error: err.as_mm_deg(),
                        start_error: PoseError::between(&start, &view.truth).as_mm_deg(),
                        rmsd_mm: reg.rmsd_mm,
                        iterations: reg.iterations,
                        time_ms,
                        converged,
                        failed,
                        contour_points: points.len(),
                    };
                    if let Ok(mut r) = records.lock() {
                        r.push(rec);
                    }
                    tick();
                }
            });
        }
    });
    if let Some(e) = setup_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let mut records = records.into_inner().unwrap_or_default();
    records.sort_by_key(|r| (r.component, r.precision as u8, r.method, r.view, r.trial));
    let contours = summarise(&records, settings);
    Ok(PaperSimReport {
        settings: settings.clone(),
        contour_points,
        contours,
        records,
    })
}

/// The a-priori contour noise at the model (mm): pixel quantisation (`pitch/√12`, scaled from
/// the image plane to the model's depth) for pixel-level contours, none for exact ones.
pub fn contour_noise_mm(settings: &PaperSimSettings, precision: ContourPrecision) -> f64 {
    match precision {
        ContourPrecision::Pixel => {
            settings.fluoroscope.pixel_pitch_mm / 12f64.sqrt() * settings.distance_mm
                / settings.fluoroscope.principal_distance_mm
        }
        ContourPrecision::Subpixel => 0.0,
    }
}

/// JSON name of a precision.
pub fn precision_name(p: ContourPrecision) -> &'static str {
    match p {
        ContourPrecision::Pixel => "pixel",
        ContourPrecision::Subpixel => "subpixel",
    }
}

fn summarise(
    records: &[TrialRecord],
    settings: &PaperSimSettings,
) -> BTreeMap<String, MethodsTable> {
    let mut out: BTreeMap<String, MethodsTable> = BTreeMap::new();
    for &p in &settings.precisions {
        let mut methods = BTreeMap::new();
        for &m in &settings.methods {
            let mut comps = BTreeMap::new();
            for comp in Component::BOTH {
                let cell: Vec<&TrialRecord> = records
                    .iter()
                    .filter(|r| r.precision == p && r.method == m && r.component == comp)
                    .collect();
                if cell.is_empty() {
                    continue;
                }
                let mut stats = ErrorStats::default();
                for r in &cell {
                    stats.push(&PoseError {
                        translation_mm: Vector3::new(r.error[0], r.error[1], r.error[2]),
                        rotation_rad: Vector3::new(r.error[3], r.error[4], r.error[5])
                            .map(f64::to_radians),
                    });
                }
                let times: Vec<f64> = cell.iter().map(|r| r.time_ms).collect();
                comps.insert(
                    comp.name().to_string(),
                    CellSummary {
                        rmse: stats.rmse(),
                        mean: stats.mean(),
                        sd: stats.sd(),
                        rmsd_mm: mean(&cell.iter().map(|r| r.rmsd_mm).collect::<Vec<_>>()),
                        iterations: mean(
                            &cell.iter().map(|r| r.iterations as f64).collect::<Vec<_>>(),
                        ),
                        time_ms: mean(&times),
                        time_ms_median: median(&times),
                        failures: cell.iter().filter(|r| r.failed).count(),
                        not_converged: cell.iter().filter(|r| !r.converged).count(),
                        registrations: cell.len(),
                    },
                );
            }
            methods.insert(m.name().to_string(), comps);
        }
        out.insert(precision_name(p).to_string(), MethodsTable { methods });
    }
    out
}

impl PaperSimReport {
    /// Tables I and II as text.
    pub fn tables(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        for (precision, table) in &self.contours {
            let _ = writeln!(
                s,
                "\nTABLE I ({precision}-level contours): mean ± SD of the error, {} views × {} starts per component",
                self.settings.views, self.settings.trials
            );
            let _ = writeln!(
                s,
                "{:<13} {:<8} {:>15} {:>15} {:>15} {:>15} {:>15} {:>15} {:>9} {:>6} {:>9} {:>5}",
                "method",
                "comp",
                "X (mm)",
                "Y (mm)",
                "Z (mm)",
                "X (deg)",
                "Y (deg)",
                "Z (deg)",
                "RMSD mm",
                "Ni",
                "time ms",
                "fail"
            );
            for (method, comps) in &table.methods {
                for (comp, c) in comps {
                    let (m, sd) = (c.mean.to_array(), c.sd.to_array());
                    let cells: Vec<String> = (0..6)
                        .map(|k| format!("{:+.3}±{:.3}", m[k], sd[k]))
                        .collect();
                    let _ = writeln!(
                        s,
                        "{:<13} {:<8} {:>15} {:>15} {:>15} {:>15} {:>15} {:>15} {:>9.3} {:>6.1} {:>9.1} {:>5}",
                        method,
                        comp,
                        cells[0],
                        cells[1],
                        cells[2],
                        cells[3],
                        cells[4],
                        cells[5],
                        c.rmsd_mm,
                        c.iterations,
                        c.time_ms,
                        c.failures
                    );
                }
            }
            let _ = writeln!(s, "\nTABLE II ({precision}-level contours): RMSE");
            let _ = writeln!(
                s,
                "{:<13} {:<8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}",
                "method", "comp", "X mm", "Y mm", "Z mm", "X deg", "Y deg", "Z deg"
            );
            for (method, comps) in &table.methods {
                for (comp, c) in comps {
                    let r = c.rmse.to_array();
                    let _ = writeln!(
                        s,
                        "{:<13} {:<8} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
                        method, comp, r[0], r[1], r[2], r[3], r[4], r[5]
                    );
                }
            }
        }
        s
    }
}
