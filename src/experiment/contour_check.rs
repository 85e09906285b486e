//! Accuracy and speed of automatic contour detection on synthetic frames, against the exact
//! silhouettes at the true poses (distortion off, so the detector sees ideal geometry). The
//! predictions are the true poses too, or with [`CheckOptions::prediction_error`] a fixed
//! error off them.
//!
//! For every accepted point the signed distance to the true boundary is measured along the
//! exact boundary's normal at the nearest true boundary point (the registration core's
//! sub-pixel silhouette gives both). A point more than [`SPURIOUS_PX`] from the true boundary
//! of its component is *spurious*; a true boundary point with an accepted point of the same
//! component within [`FOUND_PX`] is *found*. RMS is over the non-spurious points.

use std::time::{Duration, Instant};

use nalgebra::{Point2, Point3, Translation3, UnitQuaternion};
use serde::Serialize;

use crate::contours::ContourPoint;
use crate::contours::detect::{
    ContourError, DetectorParams, Prediction, PreparedPrediction, detect_contours,
    detect_contours_prepared, prepare_predictions,
};
use crate::model::Component;
use crate::pose::Pose;
use crate::synthetic::silhouette::{ContourPrecision, Silhouette, SilhouetteError};
use crate::synthetic::world::{SynthSettings, SyntheticWorld, WorldError};

use super::stats::Summary;

/// Farther than this from the true boundary, a point is spurious (pixels).
pub const SPURIOUS_PX: f64 = 1.5;
/// A true boundary point counts as found with a detected point this near (pixels).
pub const FOUND_PX: f64 = 1.0;

/// Why the check could not run.
#[derive(Debug, thiserror::Error)]
pub enum ContourCheckError {
    /// The synthetic world failed.
    #[error(transparent)]
    World(#[from] WorldError),
    /// Detection failed.
    #[error(transparent)]
    Contours(#[from] ContourError),
    /// A true silhouette failed.
    #[error(transparent)]
    Silhouette(#[from] SilhouetteError),
}

/// Accuracy for one component under one condition.
#[derive(Debug, Clone, Serialize)]
pub struct ComponentAccuracy {
    /// `femoral` / `tibial`.
    pub component: String,
    /// Accepted points over the frames.
    pub accepted: usize,
    /// RMS distance of the non-spurious points to the true boundary (pixels).
    pub rms_px: f64,
    /// Mean signed distance (pixels, + = outside the silhouette).
    pub bias_px: f64,
    /// Fraction of accepted points that are spurious.
    pub spurious_fraction: f64,
    /// Fraction of the true boundary found.
    pub found_fraction: f64,
}

/// One condition (noise-free or at a dose).
#[derive(Debug, Clone, Serialize)]
pub struct Condition {
    /// `noise-free` or `dose N`.
    pub name: String,
    /// With predictions (band + assignment) at the true poses.
    pub per_component: Vec<ComponentAccuracy>,
    /// Full-frame detection without predictions: points judged against both boundaries.
    pub full_frame: ComponentAccuracy,
    /// Detection time, full frame (ms).
    pub full_frame_ms: Summary,
    /// Detection time within the predicted band (ms).
    pub band_ms: Summary,
    /// Of that, preparing both predictions (silhouettes, bands, rim offsets: what depends on
    /// the poses only; the contour stage does it while it waits for the frame) (ms).
    pub band_prepare_ms: Summary,
    /// The frame's own part: detection within the band from prepared predictions (ms).
    pub band_prepared_ms: Summary,
}

/// What `experiment contour-check` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ContourCheckReport {
    /// Frames evaluated per condition.
    pub frames: usize,
    /// Times each detection was timed on its frame ([`CheckOptions::repeats`]).
    pub repeats: usize,
    /// The sleep before each timed detection ([`CheckOptions::idle`], ms).
    pub idle_ms: f64,
    /// Whether the phantom's tibia was cut flat under the tray
    /// ([`SynthSettings::resected_tibia`]).
    pub resected_tibia: bool,
    /// Detector settings used.
    pub params: DetectorParams,
    /// Results.
    pub conditions: Vec<Condition>,
}

/// One detected point, or one true boundary point that was not found, for a per-point look at
/// where the figures are lost (`experiment contour-check --points-csv`).
#[derive(Debug, Clone, Serialize)]
pub struct PointRecord {
    /// `noise-free` or `dose N`.
    pub condition: String,
    /// Frame of the chair rise.
    pub frame: usize,
    /// `femoral` / `tibial`.
    pub component: &'static str,
    /// `accepted` (a detected point) or `missed` (a true boundary point not found).
    pub kind: &'static str,
    /// Pixel position (detected, or the true point's).
    pub x_px: f64,
    /// Pixel position.
    pub y_px: f64,
    /// Outward normal (pixel coordinates, rows down).
    pub normal_x: f64,
    /// Outward normal.
    pub normal_y: f64,
    /// Edge strength (detector units; 1 for a missed true point).
    pub strength: f64,
    /// Signed distance to the true boundary (pixels, + outside; empty if no true point lies
    /// within 3 px, or for a missed point).
    pub error_px: Option<f64>,
}

/// Makes a [`PointRecord`] of a point of one frame and component: its kind, the point and
/// its signed distance to the true boundary.
type Recorder<'a> = &'a dyn Fn(&'static str, &ContourPoint, Option<f64>) -> PointRecord;

#[derive(Default)]
struct Tally {
    accepted: usize,
    spurious: usize,
    sum: f64,
    sum2: f64,
    good: usize,
    truth: usize,
    found: usize,
}

impl Tally {
    /// Adds one frame; with `records`, every accepted point and every missed true point
    /// (`record` fills in the rest of a record).
    fn add(
        &mut self,
        detected: &[ContourPoint],
        truth: &[ContourPoint],
        mut records: Option<(&mut Vec<PointRecord>, Recorder<'_>)>,
    ) {
        self.accepted += detected.len();
        for p in detected {
            let d = signed_distance(&p.pixel, truth);
            if let Some((out, record)) = records.as_mut() {
                out.push(record("accepted", p, d));
            }
            match d {
                Some(d) if d.abs() <= SPURIOUS_PX => {
                    self.sum += d;
                    self.sum2 += d * d;
                    self.good += 1;
                }
                _ => self.spurious += 1,
            }
        }
        self.truth += truth.len();
        for t in truth {
            let found = detected
                .iter()
                .any(|p| (p.pixel - t.pixel).norm_squared() <= FOUND_PX * FOUND_PX);
            if found {
                self.found += 1;
            } else if let Some((out, record)) = records.as_mut() {
                out.push(record("missed", t, None));
            }
        }
    }

    fn result(&self, component: &str) -> ComponentAccuracy {
        // No good point: no accuracy to report (NaN, printed as such), not a perfect 0.
        let good = if self.good == 0 {
            f64::NAN
        } else {
            self.good as f64
        };
        ComponentAccuracy {
            component: component.to_string(),
            accepted: self.accepted,
            rms_px: (self.sum2 / good).sqrt(),
            bias_px: self.sum / good,
            spurious_fraction: self.spurious as f64 / self.accepted.max(1) as f64,
            found_fraction: self.found as f64 / self.truth.max(1) as f64,
        }
    }
}

/// Distance from `p` to the true boundary along the boundary normal at the nearest true point
/// (`None` if no true point lies within 3 px).
fn signed_distance(p: &Point2<f64>, truth: &[ContourPoint]) -> Option<f64> {
    let nearest = truth
        .iter()
        .map(|t| ((t.pixel - p).norm_squared(), t))
        .filter(|(d2, _)| *d2 <= 9.0)
        .min_by(|a, b| a.0.total_cmp(&b.0))?;
    let t = nearest.1;
    let n = t.normal_px.try_normalize(1e-12)?;
    Some((p - t.pixel).dot(&n))
}

/// What [`contour_check`] runs.
#[derive(Debug, Clone, Copy)]
pub struct CheckOptions {
    /// Frames of the synthetic chair rise.
    pub frames: usize,
    /// Every this many frames are evaluated.
    pub every: usize,
    /// With [`DetectorParams::profile_fit`].
    pub profile_fit: bool,
    /// Predictions off the true poses by [`prediction_error`], not at them.
    pub prediction_error: bool,
    /// [`DetectorParams::guided_px`].
    pub guided_px: f64,
    /// [`DetectorParams::along_edge_px`].
    pub along_edge_px: f64,
    /// Each timed detection runs this many times on its frame (at least once); every run's
    /// time enters the summaries, so that a busy or slow moment weighs less.
    pub repeats: usize,
    /// Sleep this long before each timed detection, as the contour stage sleeps between live
    /// frames (0: back to back). On this 2-core VM a detection after 100 ms idle is slower
    /// than one in a tight loop: the frame's own part by 25–35 %, the full frame by 33–52 %
    /// (`docs/investigations.md`).
    pub idle: Duration,
    /// Render the tibia cut flat under the tray ([`SynthSettings::resected_tibia`]).
    pub resected_tibia: bool,
}

/// A fixed prediction error, to see the detector work from a pose that is not the truth, as a
/// warm start is not: 0.6, −0.4, 3 mm along the camera's axes and 0.57°, −0.46°, 0.29° about
/// them, applied about the component's centroid `centroid_in_camera`.
pub fn prediction_error(camera_from_model: &Pose, centroid_in_camera: &Point3<f64>) -> Pose {
    let c = Translation3::from(centroid_in_camera.coords);
    let about = c * UnitQuaternion::from_euler_angles(0.01, -0.008, 0.005) * c.inverse();
    Translation3::new(0.6, -0.4, 3.0) * about * camera_from_model
}

/// Runs `work` `repeats` times, each after sleeping `idle`, its times (ms) appended to `ms`,
/// and returns the last result.
fn timed<T, E>(
    repeats: usize,
    idle: Duration,
    ms: &mut Vec<f64>,
    mut work: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let mut run = || {
        if !idle.is_zero() {
            std::thread::sleep(idle);
        }
        let t0 = Instant::now();
        let result = work()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        Ok(result)
    };
    let mut result = run()?;
    for _ in 1..repeats {
        result = run()?;
    }
    Ok(result)
}

/// Runs the check on every `every`-th frame of the chair rise, noise-free and at the default
/// dose; with `points`, collects every accepted and missed point of the predicted bands.
pub fn contour_check(
    options: &CheckOptions,
    mut points: Option<&mut Vec<PointRecord>>,
    mut on_frame: impl FnMut(),
) -> Result<ContourCheckReport, ContourCheckError> {
    let CheckOptions { frames, every, .. } = *options;
    let base = SynthSettings {
        frames,
        distortion: false,
        resected_tibia: options.resected_tibia,
        ..SynthSettings::default()
    };
    let params = DetectorParams {
        response_gamma: base.xray.gamma,
        offset_dn: base.xray.offset_dn,
        profile_fit: options.profile_fit,
        guided_px: options.guided_px,
        along_edge_px: options.along_edge_px,
        ..DetectorParams::default()
    };
    let mut conditions = Vec::new();
    for noise in [false, true] {
        let mut settings = base.clone();
        settings.xray.noise = noise;
        let mut world = SyntheticWorld::new(settings.clone())?;
        let scope = *world.renderer().scope();
        let mut tallies = [Tally::default(), Tally::default()];
        let mut full = Tally::default();
        let (mut full_ms, mut band_ms) = (Vec::new(), Vec::new());
        let (mut prepare_ms, mut prepared_ms) = (Vec::new(), Vec::new());
        let condition = if noise {
            format!("dose {}", settings.xray.dose_quanta)
        } else {
            "noise-free".into()
        };
        for k in (0..frames).step_by(every.max(1)) {
            let frame = world.render_frame(k)?;
            let truth_pose = world.truth()[k];
            let mut t = truth_pose;
            if options.prediction_error {
                let predicted = |mesh: &crate::model::TriMesh, pose: &Pose| {
                    prediction_error(pose, &(pose * mesh.volume_centroid()))
                };
                t.camera_from_femoral = predicted(world.femoral_mesh(), &t.camera_from_femoral);
                t.camera_from_tibial = predicted(world.tibial_mesh(), &t.camera_from_tibial);
            }
            let predictions = [
                Prediction {
                    component: Component::Femoral,
                    mesh: world.femoral_mesh(),
                    camera_from_model: t.camera_from_femoral,
                },
                Prediction {
                    component: Component::Tibial,
                    mesh: world.tibial_mesh(),
                    camera_from_model: t.camera_from_tibial,
                },
            ];
            let mut truth_points = Vec::new();
            let true_poses = [
                truth_pose.camera_from_femoral,
                truth_pose.camera_from_tibial,
            ];
            for (p, pose) in predictions.iter().zip(true_poses) {
                let sil = Silhouette::render(p.mesh, &pose, &scope)?;
                truth_points.push(sil.contour_points(&scope, ContourPrecision::Subpixel));
            }
            let (repeats, idle) = (options.repeats, options.idle);
            let banded = timed(repeats, idle, &mut band_ms, || {
                detect_contours(&frame, &scope, &params, &predictions)
            })?;
            let prepared = timed(repeats, idle, &mut prepare_ms, || {
                prepare_predictions(&predictions, &scope, &params)
                    .into_iter()
                    .collect::<Result<Vec<PreparedPrediction>, _>>()
            })?;
            let refs: Vec<&PreparedPrediction> = prepared.iter().collect();
            let again = timed(repeats, idle, &mut prepared_ms, || {
                detect_contours_prepared(&frame, &scope, &params, &refs)
            })?;
            std::hint::black_box(again);
            for (c, tally) in [Component::Femoral, Component::Tibial]
                .iter()
                .zip(&mut tallies)
            {
                let truth = &truth_points[if *c == Component::Femoral { 0 } else { 1 }];
                let name = c.name();
                let record = |kind, p: &ContourPoint, error_px| PointRecord {
                    condition: condition.clone(),
                    frame: k,
                    component: name,
                    kind,
                    x_px: p.pixel.x,
                    y_px: p.pixel.y,
                    normal_x: p.normal_px.x,
                    normal_y: p.normal_px.y,
                    strength: p.strength,
                    error_px,
                };
                let records = points
                    .as_deref_mut()
                    .map(|out| (out, &record as Recorder<'_>));
                tally.add(banded.of(*c), truth, records);
            }
            let whole = timed(repeats, idle, &mut full_ms, || {
                detect_contours(&frame, &scope, &params, &[])
            })?;
            let both: Vec<ContourPoint> = truth_points.concat();
            full.add(&whole.unassigned, &both, None);
            on_frame();
        }
        conditions.push(Condition {
            name: condition,
            per_component: vec![tallies[0].result("femoral"), tallies[1].result("tibial")],
            full_frame: full.result("both (full frame)"),
            full_frame_ms: Summary::of(&full_ms),
            band_ms: Summary::of(&band_ms),
            band_prepare_ms: Summary::of(&prepare_ms),
            band_prepared_ms: Summary::of(&prepared_ms),
        });
    }
    Ok(ContourCheckReport {
        frames: frames.div_ceil(every.max(1)),
        repeats: options.repeats.max(1),
        idle_ms: options.idle.as_secs_f64() * 1e3,
        resected_tibia: options.resected_tibia,
        params,
        conditions,
    })
}
