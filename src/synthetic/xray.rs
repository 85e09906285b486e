//! Synthetic X-ray frames: line integrals of attenuation through implants, bone, soft tissue and
//! calibration beads, then the imaging chain of an image-intensifier fluoroscope.
//!
//! # Line integrals
//!
//! * **Meshes** (implants) are rasterised exactly on a supersampled grid: for a closed, outward
//!   wound mesh the path length along a ray is `Σ_exits s − Σ_entries s`, so every projected
//!   triangle adds `±μ·s·|d|` at the samples it covers, where `s = (n·v₀)/(n·d)` is the ray
//!   parameter of its plane and the sign is that of `n·d` (exit when the ray leaves along the
//!   outward normal). No BVH and no visibility are needed. Coverage uses integer edge functions
//!   on vertices snapped to 1/256 of a sample with a top-left tie rule, so a sample on an edge
//!   shared by two triangles is counted exactly once: a double count would add ~800 mm of metal.
//!   Transmission is averaged over the samples of each pixel (partial-volume edges), not the
//!   path length, because `exp` is not linear.
//! * **Anatomy** is built from quadrics (ellipsoids and finite elliptic cylinders) whose chord
//!   lengths are analytic. Bone primitives add; soft-tissue primitives (thigh, shank, knee
//!   capsule) are combined with `max`, an approximate union that avoids a bright seam where
//!   they overlap. Anatomy has no detail finer than the blur, so it is evaluated on a coarser
//!   grid (`background_cell_px`) and interpolated.
//! * **Beads** (calibration phantoms) are spheres with exact chords, supersampled like meshes.
//!
//! # Imaging chain (in the order the physics applies it)
//!
//! 1. Ideal transmission image `T = exp(−Σμ·L)` on the undistorted detector grid.
//! 2. Gaussian blur: focal-spot penumbra `f·(SID − SOD)/SOD` (focal spot FWHM `f`, object at
//!    `SOD`) combined in quadrature with the intensifier/detector blur.
//! 3. Image-intensifier distortion ([`DistortionModel`]): every output pixel samples the
//!    blurred ideal image at its undistorted position (precomputed table, bilinear).
//! 4. Vignetting `1 − v·ρ²` and the intensifier's circular field stop (soft edge).
//! 5. Quantum noise: Poisson counts at `dose_quanta` per pixel in the open field (normal
//!    approximation above 30 quanta); the noise is white in the output image, where a real
//!    intensifier correlates it slightly through its output optics.
//! 6. Camera response `offset + (full − offset)·(N/N₀)^γ`, Gaussian read noise, 12-bit clamp.
//!
//! Everything is deterministic for a given [`Rng`] state.

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::imaging::distortion::{DistortionError, DistortionModel};
use crate::imaging::{Fluoroscope, GeometryError, GrayFrame};
use crate::model::TriMesh;
use crate::pose::Pose;
use crate::rng::Rng;
use crate::synthetic::silhouette::{SilhouetteError, check_pose, project_vertices};

/// Linear attenuation coefficients at an effective energy of about 60 keV (mm⁻¹), from NIST
/// XCOM mass attenuation coefficients times density (`../shared/notes/algorithms.md` §6).
pub mod mu_per_mm {
    /// Cobalt–chromium–molybdenum alloy (femoral components): μ/ρ ≈ 1.35 cm²/g, ρ = 8.3 g/cm³.
    pub const COBALT_CHROMIUM: f64 = 1.12;
    /// Ti-6Al-4V (tibial trays): μ/ρ ≈ 0.77 cm²/g, ρ = 4.4 g/cm³.
    pub const TITANIUM: f64 = 0.34;
    /// Stainless-steel calibration beads: μ/ρ ≈ 1.2 cm²/g, ρ = 7.9 g/cm³.
    pub const STEEL: f64 = 0.95;
    /// Cortical bone.
    pub const CORTICAL_BONE: f64 = 0.060;
    /// Cancellous (trabecular) bone of the metaphyses and the patella.
    pub const CANCELLOUS_BONE: f64 = 0.032;
    /// Bone marrow in the medullary canal.
    pub const MARROW: f64 = 0.020;
    /// Muscle, fat and skin averaged.
    pub const SOFT_TISSUE: f64 = 0.021;
    /// Acrylic (the calibration plates).
    pub const PMMA: f64 = 0.023;
}

/// A frame that cannot be rendered, with what is wrong.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum XrayError {
    /// Unusable fluoroscope geometry.
    #[error("invalid fluoroscope: {0}")]
    Geometry(#[from] GeometryError),
    /// Unusable distortion model.
    #[error("invalid distortion model: {0}")]
    Distortion(#[from] DistortionError),
    /// A mesh or pose that cannot be projected.
    #[error("{name}: {source}")]
    Mesh {
        /// Which object (e.g. `femoral component`).
        name: String,
        /// What is wrong with it.
        source: SilhouetteError,
    },
    /// A mesh reaches outside the intensifier's circular field of view.
    #[error(
        "the {name} does not fit in the field of view: it reaches {reach_px:.1} px from the field \
         centre, but the field radius is {field_radius_px:.1} px (move it towards the image centre \
         or further from the detector)"
    )]
    OutsideField {
        /// Which object.
        name: String,
        /// Largest distance of a projected vertex from the field centre (output pixels).
        reach_px: f64,
        /// Radius of the usable field (output pixels).
        field_radius_px: f64,
    },
    /// A mesh projects (partly) outside the detector.
    #[error(
        "the {name} does not fit in the field of view: it projects outside the {width_px}×{height_px} \
         detector (pixels {min_x_px:.0}…{max_x_px:.0} × {min_y_px:.0}…{max_y_px:.0}); move it towards \
         the image centre or further from the detector"
    )]
    OutsideImage {
        /// Which object.
        name: String,
        /// Detector size.
        width_px: u32,
        /// Detector size.
        height_px: u32,
        /// Projected extent.
        min_x_px: f64,
        /// Projected extent.
        max_x_px: f64,
        /// Projected extent.
        min_y_px: f64,
        /// Projected extent.
        max_y_px: f64,
    },
    /// A renderer setting is out of range.
    #[error("render setting {name} = {value} is not valid: {why}")]
    Setting {
        /// Setting name.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must satisfy.
        why: &'static str,
    },
}

/// Settings of the imaging chain (see the module documentation for the order of effects).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct XraySettings {
    /// Samples per pixel side for meshes and beads (4 → 16 samples per pixel).
    pub supersample: u32,
    /// Grid spacing (pixels) on which anatomy is evaluated before interpolation.
    pub background_cell_px: u32,
    /// Focal spot size, FWHM (mm).
    pub focal_spot_mm: f64,
    /// Intensifier + camera blur, Gaussian σ on the output image (pixels).
    pub detector_blur_px: f64,
    /// Relative brightness loss at the rim of the field (0.3 → 30 % darker).
    pub vignetting: f64,
    /// Radius of the intensifier's circular field stop on the output image, as a fraction of
    /// half the smaller image side.
    pub field_radius_fraction: f64,
    /// Mean detected X-ray quanta per pixel in the open field at the image centre.
    pub dose_quanta: f64,
    /// Camera read noise, σ (output counts).
    pub read_noise_dn: f64,
    /// Camera response exponent (0.5 ≈ the square-root response of fluoroscopy video chains).
    pub gamma: f64,
    /// Dark level (output counts).
    pub offset_dn: f64,
    /// Output bit depth.
    pub bits: u8,
    /// Add quantum and read noise (off for noise-free tests).
    pub noise: bool,
}

impl Default for XraySettings {
    fn default() -> Self {
        Self {
            supersample: 4,
            background_cell_px: 2,
            focal_spot_mm: 0.6,
            detector_blur_px: 0.7,
            vignetting: 0.3,
            field_radius_fraction: 0.98,
            dose_quanta: 1000.0,
            read_noise_dn: 3.0,
            gamma: 0.5,
            offset_dn: 40.0,
            bits: 12,
            noise: true,
        }
    }
}

impl XraySettings {
    /// Checks every setting, naming the first bad one.
    pub fn validate(&self) -> Result<(), XrayError> {
        let check = |name: &'static str, value: f64, ok: bool, why: &'static str| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(XrayError::Setting { name, value, why })
            }
        };
        check(
            "supersample",
            self.supersample as f64,
            (1..=8).contains(&self.supersample),
            "must be 1 to 8",
        )?;
        check(
            "background_cell_px",
            self.background_cell_px as f64,
            (1..=16).contains(&self.background_cell_px),
            "must be 1 to 16",
        )?;
        check(
            "focal_spot_mm",
            self.focal_spot_mm,
            (0.0..=3.0).contains(&self.focal_spot_mm),
            "must be 0 to 3 mm",
        )?;
        check(
            "detector_blur_px",
            self.detector_blur_px,
            (0.0..=10.0).contains(&self.detector_blur_px),
            "must be 0 to 10 px",
        )?;
        check(
            "vignetting",
            self.vignetting,
            (0.0..0.95).contains(&self.vignetting),
            "must be at least 0 and below 0.95",
        )?;
        check(
            "field_radius_fraction",
            self.field_radius_fraction,
            self.field_radius_fraction > 0.2 && self.field_radius_fraction <= 1.5,
            "must lie in (0.2, 1.5]",
        )?;
        check(
            "dose_quanta",
            self.dose_quanta,
            self.dose_quanta >= 1.0 && self.dose_quanta <= 1e7,
            "must be 1 to 10^7 quanta per pixel",
        )?;
        check(
            "read_noise_dn",
            self.read_noise_dn,
            (0.0..=1000.0).contains(&self.read_noise_dn),
            "must be 0 to 1000",
        )?;
        check(
            "gamma",
            self.gamma,
            self.gamma >= 0.2 && self.gamma <= 2.0,
            "must be 0.2 to 2",
        )?;
        check(
            "bits",
            self.bits as f64,
            (8..=16).contains(&self.bits),
            "must be 8 to 16",
        )?;
        let full = ((1u32 << self.bits) - 1) as f64;
        check(
            "offset_dn",
            self.offset_dn,
            self.offset_dn >= 0.0 && self.offset_dn < 0.5 * full,
            "must be at least 0 and below half the full scale",
        )
    }
}

/// A triangle mesh in the scene with its pose and attenuation.
#[derive(Debug, Clone, Copy)]
pub struct SceneMesh<'a> {
    /// Name used in errors (`femoral component`).
    pub name: &'a str,
    /// The closed, outward-wound mesh (mm).
    pub mesh: &'a TriMesh,
    /// Its pose.
    pub camera_from_model: Pose,
    /// Linear attenuation coefficient (mm⁻¹).
    pub mu_per_mm: f64,
}

/// The shape of a quadric primitive in its local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QuadricShape {
    /// The unit ball `|p| ≤ 1`.
    Ball,
    /// The unit ball cut flat: `|p| ≤ 1, z ≤ top` (a resected bone end).
    BallBelow {
        /// The cut plane's local `z`.
        top: f64,
    },
    /// The unit cylinder `x² + y² ≤ 1, 0 ≤ z ≤ 1`.
    Cylinder,
}

/// An ellipsoid or finite elliptic cylinder, stored as the affine map from the camera frame
/// to the primitive's unit shape (chords are ray parameters, equal in both frames).
#[derive(Debug, Clone, Copy)]
pub struct Quadric {
    /// Unit shape.
    pub shape: QuadricShape,
    /// Linear part of `local_from_camera`.
    pub local_from_camera_linear: Matrix3<f64>,
    /// `local_from_camera` applied to the focus (the camera origin).
    pub focus_in_local: Vector3<f64>,
    /// Linear attenuation coefficient (mm⁻¹); negative values carve (e.g. a medullary canal
    /// inside a cortical shaft).
    pub mu_per_mm: f64,
}

impl Quadric {
    /// An ellipsoid with semi-axes `semi_axes_mm` along the columns of `camera_from_axes`'s
    /// rotation, centred at its origin.
    pub fn ellipsoid(camera_from_axes: &Pose, semi_axes_mm: Vector3<f64>, mu_per_mm: f64) -> Self {
        Self::from_scaled(
            QuadricShape::Ball,
            camera_from_axes,
            semi_axes_mm,
            mu_per_mm,
        )
    }

    /// The part of [`ellipsoid`](Self::ellipsoid) at or below `top_mm` along its z axis (mm
    /// from its centre): a bone end cut flat, as the tibia is under a tibial tray.
    pub fn ellipsoid_below(
        camera_from_axes: &Pose,
        semi_axes_mm: Vector3<f64>,
        top_mm: f64,
        mu_per_mm: f64,
    ) -> Self {
        Self::from_scaled(
            QuadricShape::BallBelow {
                top: top_mm / semi_axes_mm.z,
            },
            camera_from_axes,
            semi_axes_mm,
            mu_per_mm,
        )
    }

    /// A finite elliptic cylinder from `camera_from_axes`'s origin along its z axis for
    /// `length_mm`, with semi-axes `radius_x_mm`, `radius_y_mm`.
    pub fn cylinder(
        camera_from_axes: &Pose,
        radius_x_mm: f64,
        radius_y_mm: f64,
        length_mm: f64,
        mu_per_mm: f64,
    ) -> Self {
        Self::from_scaled(
            QuadricShape::Cylinder,
            camera_from_axes,
            Vector3::new(radius_x_mm, radius_y_mm, length_mm),
            mu_per_mm,
        )
    }

    fn from_scaled(
        shape: QuadricShape,
        camera_from_axes: &Pose,
        scale_mm: Vector3<f64>,
        mu_per_mm: f64,
    ) -> Self {
        let axes_from_camera = camera_from_axes.inverse();
        let inv_scale = Matrix3::from_diagonal(&scale_mm.map(|s| 1.0 / s));
        let r = axes_from_camera.rotation.to_rotation_matrix().into_inner();
        Self {
            shape,
            local_from_camera_linear: inv_scale * r,
            focus_in_local: inv_scale * axes_from_camera.translation.vector,
            mu_per_mm,
        }
    }

    /// Ray-parameter length of the chord along `d_local` from the focus (multiply by the
    /// camera-frame length of the direction for millimetres).
    fn chord(&self, d: &Vector3<f64>) -> f64 {
        let o = &self.focus_in_local;
        match self.shape {
            QuadricShape::Ball => {
                let a = d.norm_squared();
                let b = o.dot(d);
                let c = o.norm_squared() - 1.0;
                let disc = b * b - a * c;
                if disc <= 0.0 {
                    0.0
                } else {
                    2.0 * disc.sqrt() / a
                }
            }
            QuadricShape::BallBelow { top } => {
                let a = d.norm_squared();
                let b = o.dot(d);
                let c = o.norm_squared() - 1.0;
                let disc = b * b - a * c;
                if disc <= 0.0 {
                    return 0.0;
                }
                let root = disc.sqrt();
                let (mut lo, mut hi) = ((-b - root) / a, (-b + root) / a);
                if d.z > 0.0 {
                    hi = hi.min((top - o.z) / d.z);
                } else if d.z < 0.0 {
                    lo = lo.max((top - o.z) / d.z);
                } else if o.z > top {
                    return 0.0;
                }
                (hi - lo).max(0.0)
            }
            QuadricShape::Cylinder => {
                let a = d.x * d.x + d.y * d.y;
                let b = o.x * d.x + o.y * d.y;
                let c = o.x * o.x + o.y * o.y - 1.0;
                let (mut lo, mut hi) = if a > 0.0 {
                    let disc = b * b - a * c;
                    if disc <= 0.0 {
                        return 0.0;
                    }
                    let root = disc.sqrt();
                    ((-b - root) / a, (-b + root) / a)
                } else if c <= 0.0 {
                    // Along the axis, inside the tube: only the end caps bound the chord.
                    (f64::NEG_INFINITY, f64::INFINITY)
                } else {
                    return 0.0;
                };
                if d.z.abs() > 0.0 {
                    let (s0, s1) = ((0.0 - o.z) / d.z, (1.0 - o.z) / d.z);
                    lo = lo.max(s0.min(s1));
                    hi = hi.min(s0.max(s1));
                } else if !(0.0..=1.0).contains(&o.z) {
                    return 0.0;
                }
                (hi - lo).max(0.0)
            }
        }
    }

    /// Camera-frame corners of the local bounding box, for culling.
    fn corners_in_camera(&self) -> Option<[Point3<f64>; 8]> {
        let inv = self.local_from_camera_linear.try_inverse()?;
        let (z0, z1) = match self.shape {
            QuadricShape::Ball => (-1.0, 1.0),
            QuadricShape::BallBelow { top } => (-1.0, top.clamp(-1.0, 1.0)),
            QuadricShape::Cylinder => (0.0, 1.0),
        };
        let mut out = [Point3::origin(); 8];
        for (k, c) in out.iter_mut().enumerate() {
            let local = Vector3::new(
                if k & 1 == 0 { -1.0 } else { 1.0 },
                if k & 2 == 0 { -1.0 } else { 1.0 },
                if k & 4 == 0 { z0 } else { z1 },
            );
            *c = Point3::from(inv * (local - self.focus_in_local));
        }
        Some(out)
    }
}

/// A spherical bead (calibration phantoms).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bead {
    /// Centre in the camera frame (mm).
    pub centre_in_camera_mm: Point3<f64>,
    /// Radius (mm).
    pub radius_mm: f64,
    /// Linear attenuation coefficient (mm⁻¹).
    pub mu_per_mm: f64,
}

/// Everything that attenuates the beam in one frame.
#[derive(Debug, Clone, Default)]
pub struct XrayScene<'a> {
    /// Exactly rasterised meshes (implants).
    pub meshes: Vec<SceneMesh<'a>>,
    /// Additive quadrics (bones).
    pub bones: Vec<Quadric>,
    /// Soft-tissue quadrics, combined by `max` of their chords, attenuating with
    /// [`mu_per_mm::SOFT_TISSUE`].
    pub soft_tissue: Vec<Quadric>,
    /// Beads.
    pub beads: Vec<Bead>,
    /// Uniform optical depth over the whole field (a phantom's acrylic plate).
    pub uniform_optical_depth: f64,
    /// Distance of the imaged object from the focus (mm), which sets the focal-spot penumbra;
    /// `None` takes the mean depth of the meshes, else of the beads.
    pub object_distance_mm: Option<f64>,
}

/// The renderer: fluoroscope geometry, imaging-chain settings, the distortion table, and
/// reusable buffers (one renderer per thread).
#[derive(Debug)]
pub struct XrayRenderer {
    scope: Fluoroscope,
    settings: XraySettings,
    distortion: DistortionModel,
    /// Undistorted (ideal) sampling position per output pixel, `None` without distortion.
    ideal_at_output: Option<Vec<[f32; 2]>>,
    /// Open-field expected quanta per output pixel: dose × vignetting × field stop.
    quanta_open_field: Vec<f32>,
    field_centre_px: Point2<f64>,
    field_radius_px: f64,
    /// Scratch: the ideal transmission image.
    transmission: Vec<f32>,
    /// Scratch: a second full-size image.
    scratch: Vec<f32>,
    /// Scratch: supersampled optical depth of the meshes.
    depth_samples: Vec<f32>,
}

/// Integer sub-sample fixed point: vertices are snapped to 1/256 of a sample.
const FIXED_SHIFT: i64 = 8;

/// Largest Gaussian blur applied (pixels σ).
const MAX_BLUR_SIGMA_PX: f64 = 10.0;

/// Most supersamples a renderer may need for one frame (`width × height × s²`): 2²⁸ samples
/// are 1 GiB of `f32`.
const MAX_SAMPLES: u64 = 1 << 28;

/// Open-field quanta that map to full scale, relative to the dose: headroom so that noise on
/// the brightest pixels is not clipped.
const FULL_SCALE_HEADROOM: f64 = 1.2;

/// Width (output pixels) of the soft edge of the field stop.
const FIELD_EDGE_PX: f64 = 3.0;

impl XrayRenderer {
    /// A renderer for `scope` with these settings and image-intensifier distortion (use
    /// [`DistortionModel::identity`] for none).
    pub fn new(
        scope: Fluoroscope,
        settings: XraySettings,
        distortion: DistortionModel,
    ) -> Result<Self, XrayError> {
        scope.validate()?;
        settings.validate()?;
        distortion.validate_for(scope.width_px, scope.height_px)?;
        let samples =
            scope.width_px as u64 * scope.height_px as u64 * (settings.supersample as u64).pow(2);
        if samples > MAX_SAMPLES {
            return Err(XrayError::Setting {
                name: "supersample",
                value: settings.supersample as f64,
                why: "with this detector size a frame would need more than 2^28 samples",
            });
        }
        let (w, h) = (scope.width_px as usize, scope.height_px as usize);
        let field_centre_px = Point2::new(
            0.5 * w as f64 + distortion.centre_x_px,
            0.5 * h as f64 + distortion.centre_y_px,
        );
        let field_radius_px = settings.field_radius_fraction * 0.5 * w.min(h) as f64;
        let ideal_at_output = if distortion.is_identity() {
            None
        } else {
            let mut table = Vec::with_capacity(w * h);
            for j in 0..h {
                for i in 0..w {
                    let p = Point2::new(i as f64 + 0.5, j as f64 + 0.5);
                    let q = distortion.undistort_px(&p, scope.width_px, scope.height_px);
                    table.push([q.x as f32, q.y as f32]);
                }
            }
            Some(table)
        };
        let mut quanta_open_field = Vec::with_capacity(w * h);
        for j in 0..h {
            for i in 0..w {
                let r = ((i as f64 + 0.5 - field_centre_px.x)
                    .hypot(j as f64 + 0.5 - field_centre_px.y))
                    / field_radius_px;
                let vignette = 1.0 - settings.vignetting * (r * r).min(1.0);
                let stop = (0.5 - (r - 1.0) * field_radius_px / FIELD_EDGE_PX).clamp(0.0, 1.0);
                quanta_open_field.push((settings.dose_quanta * vignette * stop) as f32);
            }
        }
        Ok(Self {
            scope,
            settings,
            distortion,
            ideal_at_output,
            quanta_open_field,
            field_centre_px,
            field_radius_px,
            transmission: vec![1.0; w * h],
            scratch: vec![0.0; w * h],
            depth_samples: Vec::new(),
        })
    }

    /// The fluoroscope geometry (ideal, after distortion correction).
    pub fn scope(&self) -> &Fluoroscope {
        &self.scope
    }

    /// The imaging-chain settings.
    pub fn settings(&self) -> &XraySettings {
        &self.settings
    }

    /// The distortion model applied to every frame.
    pub fn distortion(&self) -> &DistortionModel {
        &self.distortion
    }

    /// Radius of the usable circular field (output pixels) and its centre.
    pub fn field(&self) -> (Point2<f64>, f64) {
        (self.field_centre_px, self.field_radius_px)
    }

    /// Renders one 12-bit frame (or the configured bit depth) of `scene`, drawing noise from
    /// `rng`.
    pub fn render(&mut self, scene: &XrayScene, rng: &mut Rng) -> Result<GrayFrame, XrayError> {
        self.render_ideal_transmission(scene)?;
        let sigma = self.blur_sigma_px(scene);
        let (w, h) = (self.scope.width_px as usize, self.scope.height_px as usize);
        gaussian_blur(&mut self.transmission, &mut self.scratch, w, h, sigma);
        // `scratch` receives the distorted transmission.
        match &self.ideal_at_output {
            Some(table) => {
                for (out, q) in self.scratch.iter_mut().zip(table) {
                    *out = bilinear(&self.transmission, w, h, q[0] - 0.5, q[1] - 0.5);
                }
            }
            None => self.scratch.copy_from_slice(&self.transmission),
        }
        Ok(self.detect(rng))
    }

    /// The ideal transmission image (undistorted, unblurred, noise-free), row-major; valid
    /// until the next render.
    pub fn ideal_transmission(&mut self, scene: &XrayScene) -> Result<&[f32], XrayError> {
        self.render_ideal_transmission(scene)?;
        Ok(&self.transmission)
    }

    /// Fraction of each pixel's samples that a mesh covers, over the pixel box
    /// `[col0, col1) × [row0, row1)` it returns with it: the renderer's own partial-volume
    /// silhouette, for checking it against the registration core's.
    pub fn coverage(&self, mesh: &SceneMesh) -> Result<(Vec<f32>, [usize; 4]), XrayError> {
        let footprint = self.mesh_footprint(mesh)?;
        let s = self.settings.supersample as usize;
        let [c0, c1, r0, r1] = footprint.box_px;
        let ws = (c1 - c0) * s;
        let mut samples = vec![0.0f32; ws * (r1 - r0) * s];
        rasterise(
            &footprint,
            mesh,
            &self.scope,
            [s, s],
            [c0, r0],
            ws,
            &mut samples,
        );
        let inv = 1.0 / (s * s) as f32;
        let mut cover = Vec::with_capacity((c1 - c0) * (r1 - r0));
        for j in r0..r1 {
            for i in c0..c1 {
                let mut n = 0usize;
                for b in 0..s {
                    let row = ((j - r0) * s + b) * ws + (i - c0) * s;
                    n += samples[row..row + s].iter().filter(|&&x| x != 0.0).count();
                }
                cover.push(n as f32 * inv);
            }
        }
        Ok((cover, footprint.box_px))
    }

    /// Where the rasteriser puts a mesh's silhouette along pixel rows or columns, to
    /// `1/fine` px: samples `fine` per pixel along x at every row's centre line (`along_rows`)
    /// or along y at every column's centre line, over the pixel box it returns. `fine` must be
    /// odd so that one sample along the line falls on every pixel centre. Entry
    /// `[line][k]` is true when sample `k` along that line is inside the mesh.
    pub fn silhouette_lines(
        &self,
        mesh: &SceneMesh,
        fine: usize,
        along_rows: bool,
    ) -> Result<(Vec<bool>, usize, [usize; 4]), XrayError> {
        if fine.is_multiple_of(2) || fine > 255 {
            return Err(XrayError::Setting {
                name: "fine",
                value: fine as f64,
                why: "must be odd (a sample on every pixel centre) and below 256",
            });
        }
        let footprint = self.mesh_footprint(mesh)?;
        let [c0, c1, r0, r1] = footprint.box_px;
        let steps = if along_rows { [fine, 1] } else { [1, fine] };
        let ws = (c1 - c0) * steps[0];
        let mut samples = vec![0.0f32; ws * (r1 - r0) * steps[1]];
        rasterise(
            &footprint,
            mesh,
            &self.scope,
            steps,
            [c0, r0],
            ws,
            &mut samples,
        );
        Ok((
            samples.iter().map(|&x| x != 0.0).collect(),
            ws,
            footprint.box_px,
        ))
    }

    /// Checks that every mesh can be projected and stays inside the field of view, without
    /// rendering (to refuse a whole trial before any frame is written).
    pub fn check_scene_fits(&self, meshes: &[SceneMesh]) -> Result<(), XrayError> {
        for m in meshes {
            let f = self.mesh_footprint(m)?;
            self.check_in_field(m, &f)?;
        }
        Ok(())
    }

    fn blur_sigma_px(&self, scene: &XrayScene) -> f64 {
        let pd = self.scope.principal_distance_mm;
        let depth = scene.object_distance_mm.unwrap_or_else(|| {
            if !scene.meshes.is_empty() {
                scene
                    .meshes
                    .iter()
                    .map(|m| -m.camera_from_model.translation.vector.z)
                    .sum::<f64>()
                    / scene.meshes.len() as f64
            } else if !scene.beads.is_empty() {
                scene
                    .beads
                    .iter()
                    .map(|b| -b.centre_in_camera_mm.z)
                    .sum::<f64>()
                    / scene.beads.len() as f64
            } else {
                pd
            }
        });
        let magnified_spot_mm = self.settings.focal_spot_mm * ((pd - depth) / depth).max(0.0);
        let penumbra_sigma_px = magnified_spot_mm / 2.3548 / self.scope.pixel_pitch_mm;
        // An object near the focus would magnify the spot without bound; no real geometry
        // blurs more than this.
        penumbra_sigma_px
            .hypot(self.settings.detector_blur_px)
            .min(MAX_BLUR_SIGMA_PX)
    }

    fn render_ideal_transmission(&mut self, scene: &XrayScene) -> Result<(), XrayError> {
        let (w, h) = (self.scope.width_px as usize, self.scope.height_px as usize);
        let uniform = (-scene.uniform_optical_depth).exp() as f32;
        self.render_anatomy(scene, uniform);
        // Meshes: one supersampled optical-depth buffer over the union of their footprints.
        let mut footprints = Vec::with_capacity(scene.meshes.len());
        for m in &scene.meshes {
            let f = self.mesh_footprint(m)?;
            self.check_in_field(m, &f)?;
            footprints.push(f);
        }
        if let Some(first) = footprints.first() {
            let mut b = first.box_px;
            for f in &footprints[1..] {
                b = [
                    b[0].min(f.box_px[0]),
                    b[1].max(f.box_px[1]),
                    b[2].min(f.box_px[2]),
                    b[3].max(f.box_px[3]),
                ];
            }
            let s = self.settings.supersample as usize;
            let [c0, c1, r0, r1] = b;
            let ws = (c1 - c0) * s;
            self.depth_samples.clear();
            self.depth_samples.resize(ws * (r1 - r0) * s, 0.0);
            for (m, f) in scene.meshes.iter().zip(&footprints) {
                rasterise(
                    f,
                    m,
                    &self.scope,
                    [s, s],
                    [c0, r0],
                    ws,
                    &mut self.depth_samples,
                );
            }
            let inv = 1.0 / (s * s) as f32;
            for j in r0..r1 {
                for i in c0..c1 {
                    // |d| at the pixel centre: it varies by < 1e-4 across a pixel.
                    let q = self
                        .scope
                        .pixel_to_image_mm(&Point2::new(i as f64 + 0.5, j as f64 + 0.5));
                    let dn = (q.x * q.x + q.y * q.y + self.scope.principal_distance_mm.powi(2))
                        .sqrt() as f32;
                    let (mut lo, mut hi, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0.0f32);
                    let mut any = false;
                    for b in 0..s {
                        let row = ((j - r0) * s + b) * ws + (i - c0) * s;
                        for &x in &self.depth_samples[row..row + s] {
                            any |= x != 0.0;
                            lo = lo.min(x);
                            hi = hi.max(x);
                            sum += x;
                        }
                    }
                    if !any {
                        continue;
                    }
                    // Inside a component the samples of a pixel differ little, and the mean of
                    // the exponentials equals the exponential of the mean to
                    // O(spread²) < 1e-6: one exp instead of s².
                    let t = if (hi - lo) * dn < 2e-3 {
                        (-(sum * inv * dn).max(0.0)).exp()
                    } else {
                        let mut t = 0.0f32;
                        for b in 0..s {
                            let row = ((j - r0) * s + b) * ws + (i - c0) * s;
                            for &x in &self.depth_samples[row..row + s] {
                                t += (-(x * dn).max(0.0)).exp();
                            }
                        }
                        t * inv
                    };
                    self.transmission[j * w + i] *= t;
                }
            }
        }
        for bead in &scene.beads {
            self.render_bead(bead);
        }
        debug_assert_eq!(self.transmission.len(), w * h);
        Ok(())
    }

    /// Anatomy on the coarse grid, interpolated to every pixel; resets `transmission`.
    fn render_anatomy(&mut self, scene: &XrayScene, uniform: f32) {
        let (w, h) = (self.scope.width_px as usize, self.scope.height_px as usize);
        if scene.bones.is_empty() && scene.soft_tissue.is_empty() {
            self.transmission.fill(uniform);
            return;
        }
        let cell = self.settings.background_cell_px as usize;
        let (gw, gh) = (w.div_ceil(cell) + 1, h.div_ceil(cell) + 1);
        // Coarse node (gi, gj) sits at pixel position (gi·cell, gj·cell).
        let pd = self.scope.principal_distance_mm;
        let node_dir = |gi: usize, gj: usize| {
            let q = self
                .scope
                .pixel_to_image_mm(&Point2::new((gi * cell) as f64, (gj * cell) as f64));
            Vector3::new(q.x, q.y, -pd)
        };
        let boxes = |q: &Quadric| -> [usize; 4] {
            let Some(corners) = q.corners_in_camera() else {
                return [0, gw, 0, gh];
            };
            let mut b = [
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ];
            for c in &corners {
                match self.scope.project_to_pixel(c) {
                    Some(p) => {
                        b = [b[0].min(p.x), b[1].max(p.x), b[2].min(p.y), b[3].max(p.y)];
                    }
                    None => return [0, gw, 0, gh],
                }
            }
            let to_node = |x: f64, hi: usize| ((x / cell as f64).max(0.0) as usize).min(hi);
            [
                to_node(b[0] - 1.0, gw),
                to_node(b[1] + cell as f64 + 1.0, gw),
                to_node(b[2] - 1.0, gh),
                to_node(b[3] + cell as f64 + 1.0, gh),
            ]
        };
        let mut bone = vec![0.0f64; gw * gh];
        let mut tissue = vec![0.0f64; gw * gh];
        for (list, target, combine_max) in [
            (&scene.bones, &mut bone, false),
            (&scene.soft_tissue, &mut tissue, true),
        ] {
            for q in list.iter() {
                let [i0, i1, j0, j1] = boxes(q);
                for gj in j0..j1 {
                    for gi in i0..i1 {
                        let d = node_dir(gi, gj);
                        let chord = q.chord(&(q.local_from_camera_linear * d));
                        if chord <= 0.0 {
                            continue;
                        }
                        let len_mm = chord * d.norm();
                        let cell_value = &mut target[gj * gw + gi];
                        if combine_max {
                            *cell_value = cell_value.max(len_mm);
                        } else {
                            *cell_value += q.mu_per_mm * len_mm;
                        }
                    }
                }
            }
        }
        let grid: Vec<f32> = bone
            .iter()
            .zip(&tissue)
            .map(|(b, t)| uniform * (-(b.max(0.0) + mu_per_mm::SOFT_TISSUE * t)).exp() as f32)
            .collect();
        let inv_cell = 1.0 / cell as f32;
        for j in 0..h {
            let y = (j as f32 + 0.5) * inv_cell;
            for i in 0..w {
                let x = (i as f32 + 0.5) * inv_cell;
                self.transmission[j * w + i] = bilinear(&grid, gw, gh, x, y);
            }
        }
    }

    fn render_bead(&mut self, bead: &Bead) {
        let scope = &self.scope;
        let (w, h) = (scope.width_px as usize, scope.height_px as usize);
        let c = bead.centre_in_camera_mm.coords;
        let Some(centre_px) = scope.project_to_pixel(&bead.centre_in_camera_mm) else {
            return;
        };
        let depth = -c.z;
        if depth <= bead.radius_mm {
            return;
        }
        let radius_px = bead.radius_mm * scope.principal_distance_mm / depth / scope.pixel_pitch_mm
            * 1.05
            + 1.0;
        let lo = |x: f64, n: usize| ((x - radius_px).floor().max(0.0) as usize).min(n);
        let hi = |x: f64, n: usize| ((x + radius_px).ceil().max(0.0) as usize).min(n);
        let s = self.settings.supersample as usize;
        let r2 = bead.radius_mm * bead.radius_mm;
        let c2 = c.norm_squared();
        for j in lo(centre_px.y, h)..hi(centre_px.y, h) {
            for i in lo(centre_px.x, w)..hi(centre_px.x, w) {
                let mut t = 0.0;
                for b in 0..s {
                    for a in 0..s {
                        let p = Point2::new(
                            i as f64 + (a as f64 + 0.5) / s as f64,
                            j as f64 + (b as f64 + 0.5) / s as f64,
                        );
                        let q = scope.pixel_to_image_mm(&p);
                        let e = Vector3::new(q.x, q.y, -scope.principal_distance_mm).normalize();
                        let along = c.dot(&e);
                        let miss2 = c2 - along * along;
                        let chord = if miss2 < r2 {
                            2.0 * (r2 - miss2).sqrt()
                        } else {
                            0.0
                        };
                        t += (-bead.mu_per_mm * chord).exp();
                    }
                }
                self.transmission[j * w + i] *= (t / (s * s) as f64) as f32;
            }
        }
    }

    /// The imaging chain after distortion: `scratch` holds the distorted transmission.
    fn detect(&self, rng: &mut Rng) -> GrayFrame {
        let st = &self.settings;
        let full = ((1u32 << st.bits) - 1) as f64;
        let span = full - st.offset_dn;
        let inv_n0 = 1.0 / (FULL_SCALE_HEADROOM * st.dose_quanta);
        let mut frame = GrayFrame::zeros(self.scope.width_px, self.scope.height_px, st.bits);
        // The square-root response is the default; `powf` costs ~20 ns a pixel.
        let response = |x: f64| {
            if st.gamma == 0.5 {
                x.sqrt()
            } else {
                x.powf(st.gamma)
            }
        };
        for ((out, &t), &n_open) in frame
            .pixels
            .iter_mut()
            .zip(&self.scratch)
            .zip(&self.quanta_open_field)
        {
            let mean = (t.max(0.0) * n_open) as f64;
            let quanta = if st.noise { poisson(rng, mean) } else { mean };
            let mut dn = st.offset_dn + span * response(quanta * inv_n0);
            if st.noise && st.read_noise_dn > 0.0 {
                dn += st.read_noise_dn * rng.normal_fast();
            }
            *out = dn.round().clamp(0.0, full) as u16;
        }
        frame
    }

    fn mesh_footprint(&self, m: &SceneMesh) -> Result<Footprint, XrayError> {
        let wrap = |source| XrayError::Mesh {
            name: m.name.to_string(),
            source,
        };
        check_pose(&m.camera_from_model).map_err(wrap)?;
        if m.mesh.triangles.is_empty() {
            return Err(wrap(SilhouetteError::InvalidMesh(
                "the mesh has no triangles".into(),
            )));
        }
        let n = m.mesh.vertices.len();
        if let Some(t) = m
            .mesh
            .triangles
            .iter()
            .find(|t| t.iter().any(|&k| k as usize >= n))
        {
            return Err(wrap(SilhouetteError::InvalidMesh(format!(
                "triangle {t:?} indexes past the {n} vertices"
            ))));
        }
        let pixels = project_vertices(m.mesh, &m.camera_from_model, &self.scope).map_err(wrap)?;
        let (w, h) = (self.scope.width_px as f64, self.scope.height_px as f64);
        let mut b = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in &pixels {
            b = [b[0].min(p.x), b[1].max(p.x), b[2].min(p.y), b[3].max(p.y)];
        }
        if b[0] < 0.0 || b[2] < 0.0 || b[1] > w || b[3] > h {
            return Err(XrayError::OutsideImage {
                name: m.name.to_string(),
                width_px: self.scope.width_px,
                height_px: self.scope.height_px,
                min_x_px: b[0],
                max_x_px: b[1],
                min_y_px: b[2],
                max_y_px: b[3],
            });
        }
        let box_px = [
            b[0].floor() as usize,
            (b[1].ceil() as usize + 1).min(w as usize),
            b[2].floor() as usize,
            (b[3].ceil() as usize + 1).min(h as usize),
        ];
        Ok(Footprint { pixels, box_px })
    }

    fn check_in_field(&self, m: &SceneMesh, f: &Footprint) -> Result<(), XrayError> {
        let (w, h) = (self.scope.width_px, self.scope.height_px);
        let reach_px = f
            .pixels
            .iter()
            .map(|p| (self.distortion.distort_px(p, w, h) - self.field_centre_px).norm())
            .fold(0.0, f64::max);
        let usable = self.field_radius_px - FIELD_EDGE_PX - 2.0;
        if reach_px > usable {
            return Err(XrayError::OutsideField {
                name: m.name.to_string(),
                reach_px,
                field_radius_px: usable,
            });
        }
        Ok(())
    }
}

/// A mesh's projected vertices (ideal pixels) and pixel bounding box `[c0, c1, r0, r1)`.
struct Footprint {
    pixels: Vec<Point2<f64>>,
    box_px: [usize; 4],
}

/// Adds the mesh's signed plane-parameter sums `±μ·s` to `samples` (a `ws`-wide supersampled
/// buffer whose sample (0, 0) is the first sample of pixel `origin_px`). Multiplying by the
/// camera-frame length of the sample's direction gives the optical depth.
fn rasterise(
    f: &Footprint,
    m: &SceneMesh,
    scope: &Fluoroscope,
    [sx, sy]: [usize; 2],
    origin_px: [usize; 2],
    ws: usize,
    samples: &mut [f32],
) {
    let hs = samples.len() / ws.max(1);
    let one = 1i64 << FIXED_SHIFT;
    let fixed: Vec<[i64; 2]> = f
        .pixels
        .iter()
        .map(|p| {
            [
                ((p.x - origin_px[0] as f64) * sx as f64 * one as f64).round() as i64,
                ((p.y - origin_px[1] as f64) * sy as f64 * one as f64).round() as i64,
            ]
        })
        .collect();
    let pd = scope.principal_distance_mm;
    let pitch = scope.pixel_pitch_mm;
    // Sample (a, b) of the buffer is at pixel position origin + ((a + ½)/sx, (b + ½)/sy); its
    // image-plane mm are x = x0 + a·pitch/sx, y = y0 − b·pitch/sy.
    let first = scope.pixel_to_image_mm(&Point2::new(
        origin_px[0] as f64 + 0.5 / sx as f64,
        origin_px[1] as f64 + 0.5 / sy as f64,
    ));
    let pose = &m.camera_from_model;
    for tri in &m.mesh.triangles {
        let [ia, ib, ic] = tri.map(|k| k as usize);
        let (mut a, mut b, c) = (fixed[ia], fixed[ib], fixed[ic]);
        let area2 = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if area2 == 0 {
            continue;
        }
        // Entries and exits must cancel at every sample, so the sign of a triangle's
        // contribution follows the orientation of the *snapped* triangle that decides its
        // coverage: in pixel coordinates (rows down) an outward-wound triangle facing the focus
        // (where the ray enters) has area2 < 0. Taking the sign from n·d instead would break
        // the balance when snapping flips a sliver that is nearly edge-on.
        let exit_sign = if area2 > 0 { 1.0 } else { -1.0 };
        if area2 < 0 {
            std::mem::swap(&mut a, &mut b);
        }
        // The plane in the camera frame, from the original winding (outward normal).
        let pa = pose * m.mesh.vertices[ia];
        let pb = pose * m.mesh.vertices[ib];
        let pc = pose * m.mesh.vertices[ic];
        let n = (pb - pa).cross(&(pc - pa));
        let k = n.dot(&pa.coords);
        // n·d at sample (a, b) = nd0 + a·nd_da + b·nd_db.
        let nd0 = n.x * first.x + n.y * first.y - n.z * pd;
        let nd_da = n.x * pitch / sx as f64;
        let nd_db = -n.y * pitch / sy as f64;
        let numerator = exit_sign * m.mu_per_mm * k.abs();
        // Sample index range covering the triangle: centre of sample q is at q·one + one/2.
        let xs = [a[0], b[0], c[0]];
        let ys = [a[1], b[1], c[1]];
        let min_x = *xs.iter().min().unwrap_or(&0);
        let max_x = *xs.iter().max().unwrap_or(&0);
        let min_y = *ys.iter().min().unwrap_or(&0);
        let max_y = *ys.iter().max().unwrap_or(&0);
        let q0 = (min_x - one / 2 + one - 1).div_euclid(one).max(0);
        let q1 = ((max_x - one / 2).div_euclid(one)).min(ws as i64 - 1);
        let r0 = (min_y - one / 2 + one - 1).div_euclid(one).max(0);
        let r1 = ((max_y - one / 2).div_euclid(one)).min(hs as i64 - 1);
        if q0 > q1 || r0 > r1 {
            continue;
        }
        let edges = [edge(a, b), edge(b, c), edge(c, a)];
        for r in r0..=r1 {
            let py = r * one + one / 2;
            let px0 = q0 * one + one / 2;
            // The covered samples of this row form one interval; find it exactly from the
            // three integer edge functions, E(q) = E(q0) + (q − q0)·step, instead of testing
            // every sample of the bounding box (slivers would waste most of it).
            let (mut lo, mut hi) = (q0, q1);
            for ed in &edges {
                let e0 = ed.at(px0, py);
                let step = ed.step_x * one;
                if step > 0 {
                    // E ≥ 0 ⇔ q − q0 ≥ ⌈−e0 / step⌉.
                    lo = lo
                        .max(q0 + (-e0).div_euclid(step) + i64::from((-e0).rem_euclid(step) != 0));
                } else if step < 0 {
                    // E ≥ 0 ⇔ q − q0 ≤ ⌊e0 / −step⌋.
                    hi = hi.min(q0 + e0.div_euclid(-step));
                } else if e0 < 0 {
                    hi = lo - 1;
                }
            }
            if lo > hi {
                continue;
            }
            let row = r as usize * ws;
            let mut nd = nd0 + lo as f64 * nd_da + r as f64 * nd_db;
            for sample in &mut samples[row + lo as usize..=row + hi as usize] {
                if nd != 0.0 {
                    *sample += (numerator / nd.abs()) as f32;
                }
                nd += nd_da;
            }
        }
    }
}

/// An integer edge function `E(p) = (b − a) × (p − a) − bias`, positive inside a
/// positively oriented triangle; `bias` = 1 on edges that do not own their boundary samples
/// (top-left rule), so a sample on a shared edge belongs to exactly one triangle.
#[derive(Debug, Clone, Copy)]
struct Edge {
    a: [i64; 2],
    dx: i64,
    dy: i64,
    step_x: i64,
    bias: i64,
}

fn edge(a: [i64; 2], b: [i64; 2]) -> Edge {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    // Exactly one of (dx, dy) and (−dx, −dy) owns the edge.
    let owns = dy > 0 || (dy == 0 && dx < 0);
    Edge {
        a,
        dx,
        dy,
        step_x: -dy,
        bias: if owns { 0 } else { 1 },
    }
}

impl Edge {
    fn at(&self, px: i64, py: i64) -> i64 {
        self.dx * (py - self.a[1]) - self.dy * (px - self.a[0]) - self.bias
    }
}

/// Bilinear sample of a `w × h` grid at continuous index position `(x, y)` (node (i, j) at
/// `(i, j)`), clamped at the borders.
fn bilinear(grid: &[f32], w: usize, h: usize, x: f32, y: f32) -> f32 {
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    let (i, j) = ((x as usize).min(w - 2), (y as usize).min(h - 2));
    let (fx, fy) = (x - i as f32, y - j as f32);
    let row = j * w + i;
    let top = grid[row] + fx * (grid[row + 1] - grid[row]);
    let bottom = grid[row + w] + fx * (grid[row + w + 1] - grid[row + w]);
    top + fy * (bottom - top)
}

/// Separable Gaussian blur with clamped borders; `scratch` must be as large as `image`.
fn gaussian_blur(image: &mut [f32], scratch: &mut [f32], w: usize, h: usize, sigma: f64) {
    if sigma < 0.05 {
        return;
    }
    let radius = (3.0 * sigma).ceil() as usize;
    let mut kernel: Vec<f32> = (0..=2 * radius)
        .map(|k| {
            let x = k as f64 - radius as f64;
            (-0.5 * x * x / (sigma * sigma)).exp() as f32
        })
        .collect();
    let sum: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= sum);
    let r = radius as isize;
    // Rows: image → scratch.
    for j in 0..h {
        let src = &image[j * w..(j + 1) * w];
        let dst = &mut scratch[j * w..(j + 1) * w];
        for (i, out) in dst.iter_mut().enumerate() {
            let mut acc = 0.0;
            if i >= radius && i + radius < w {
                for (k, &kv) in kernel.iter().enumerate() {
                    acc += kv * src[i + k - radius];
                }
            } else {
                for (k, &kv) in kernel.iter().enumerate() {
                    let x = (i as isize + k as isize - r).clamp(0, w as isize - 1) as usize;
                    acc += kv * src[x];
                }
            }
            *out = acc;
        }
    }
    // Columns: scratch → image, a row at a time for cache-friendly access.
    for j in 0..h {
        let dst = &mut image[j * w..(j + 1) * w];
        dst.fill(0.0);
        for (k, &kv) in kernel.iter().enumerate() {
            let y = (j as isize + k as isize - r).clamp(0, h as isize - 1) as usize;
            let src = &scratch[y * w..(y + 1) * w];
            for (o, &s) in dst.iter_mut().zip(src) {
                *o += kv * s;
            }
        }
    }
}

/// A Poisson deviate with mean `mean`: exact (Knuth) below 30, normal approximation above.
fn poisson(rng: &mut Rng, mean: f64) -> f64 {
    if mean <= 0.0 {
        0.0
    } else if mean < 30.0 {
        let limit = (-mean).exp();
        let mut k = 0.0;
        let mut p = rng.uniform();
        while p > limit {
            k += 1.0;
            p *= rng.uniform();
        }
        k
    } else {
        (mean + mean.sqrt() * rng.normal_fast()).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::{cuboid, uv_sphere};
    use nalgebra::{Translation3, UnitQuaternion};

    /// A 160² detector with the paper's field of view.
    fn small_scope() -> Fluoroscope {
        Fluoroscope {
            principal_distance_mm: 1050.0,
            principal_offset_x_mm: 1.2,
            principal_offset_y_mm: -0.7,
            pixel_pitch_mm: 1.92,
            width_px: 160,
            height_px: 160,
        }
    }

    fn clean() -> XraySettings {
        XraySettings {
            noise: false,
            detector_blur_px: 0.0,
            focal_spot_mm: 0.0,
            vignetting: 0.0,
            field_radius_fraction: 1.5,
            ..XraySettings::default()
        }
    }

    fn tilted(z_mm: f64) -> Pose {
        Pose::from_parts(
            Translation3::new(4.0, -3.0, z_mm),
            UnitQuaternion::from_euler_angles(0.5, -0.3, 0.8),
        )
    }

    /// Chord of the ray from the focus along `d` through the box `|x| ≤ half` at `pose`.
    fn box_chord(pose: &Pose, half: &Vector3<f64>, d: &Vector3<f64>) -> f64 {
        let inv = pose.inverse();
        let o = inv.translation.vector;
        let dl = inv.rotation * d;
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        for k in 0..3 {
            let (a, b) = ((-half[k] - o[k]) / dl[k], (half[k] - o[k]) / dl[k]);
            lo = lo.max(a.min(b));
            hi = hi.min(a.max(b));
        }
        (hi - lo).max(0.0) * d.norm()
    }

    #[test]
    fn mesh_path_lengths_are_exact_and_every_sample_is_counted_once() {
        let scope = small_scope();
        let half = Vector3::new(30.0, 20.0, 12.0);
        let mesh = cuboid(half);
        let pose = tilted(-800.0);
        let mu = 0.05;
        let mut r = XrayRenderer::new(scope, clean(), DistortionModel::identity(80.0)).unwrap();
        let scene = XrayScene {
            meshes: vec![SceneMesh {
                name: "box",
                mesh: &mesh,
                camera_from_model: pose,
                mu_per_mm: mu,
            }],
            ..XrayScene::default()
        };
        let t = r.ideal_transmission(&scene).unwrap().to_vec();
        let s = r.settings().supersample as usize;
        let mut interior = 0;
        for j in 0..160 {
            for i in 0..160 {
                // Reference: the average over the same samples of the exact box chord.
                let mut expected = 0.0;
                for b in 0..s {
                    for a in 0..s {
                        let q = scope.pixel_to_image_mm(&Point2::new(
                            i as f64 + (a as f64 + 0.5) / s as f64,
                            j as f64 + (b as f64 + 0.5) / s as f64,
                        ));
                        let d = Vector3::new(q.x, q.y, -scope.principal_distance_mm);
                        expected += (-mu * box_chord(&pose, &half, &d)).exp();
                    }
                }
                expected /= (s * s) as f64;
                let got = t[j * 160 + i] as f64;
                // Samples exactly on an edge may go either way between the reference and the
                // rasteriser; a double count would be off by orders of magnitude.
                assert!(
                    (got - expected).abs() < 2e-3,
                    "pixel ({i}, {j}): {got} vs {expected}"
                );
                if expected < 0.999 {
                    interior += 1;
                }
            }
        }
        assert!(interior > 500, "the box covers only {interior} pixels");
    }

    #[test]
    fn samples_exactly_on_shared_edges_and_vertices_are_counted_once() {
        // Magnification 1 at the front face (z = −PD), 1 mm pixels, no offsets: the front
        // face's corners and its diagonal land exactly on sample centres (i + 1/8, ...), where
        // only the tie rule decides which triangle owns them.
        let scope = Fluoroscope {
            principal_distance_mm: 1000.0,
            principal_offset_x_mm: 0.0,
            principal_offset_y_mm: 0.0,
            pixel_pitch_mm: 1.0,
            width_px: 160,
            height_px: 160,
        };
        let half = Vector3::new(20.125, 20.125, 15.0);
        let mesh = cuboid(half);
        let pose = Pose::translation(0.0, 0.0, -1000.0 - half.z);
        let mu = 0.02;
        let mut r = XrayRenderer::new(scope, clean(), DistortionModel::identity(80.0)).unwrap();
        let scene = XrayScene {
            meshes: vec![SceneMesh {
                name: "box",
                mesh: &mesh,
                camera_from_model: pose,
                mu_per_mm: mu,
            }],
            ..XrayScene::default()
        };
        let t = r.ideal_transmission(&scene).unwrap().to_vec();
        // Along the principal axis the chord is the box depth, 30 mm; off axis a little more.
        let full = (-mu * 2.0 * half.z).exp() as f32;
        let mut on_diagonal = 0;
        for j in 62..98 {
            for i in 62..98 {
                let v = t[j * 160 + i];
                // Interior pixels (well inside the front face): every sample sees the whole
                // depth once; a double count or a miss would be off by ~1000 mm of material.
                assert!(
                    (v / full - 1.0).abs() < 2e-3,
                    "pixel ({i}, {j}): {v} vs {full}"
                );
                if i == j {
                    on_diagonal += 1;
                }
            }
        }
        assert!(on_diagonal > 30);
        // Nothing is ever darker than the thickest chord or brighter than open field.
        let thickest = (-mu * 2.0 * half.z * 1.01).exp() as f32;
        assert!(t.iter().all(|&v| v >= thickest * 0.999 && v <= 1.0 + 1e-6));
    }

    #[test]
    fn bead_centre_chord_is_its_diameter() {
        let scope = small_scope();
        let mut r = XrayRenderer::new(scope, clean(), DistortionModel::identity(80.0)).unwrap();
        let centre = Point3::new(0.0, 0.0, -900.0);
        let scene = XrayScene {
            beads: vec![Bead {
                centre_in_camera_mm: centre,
                radius_mm: 6.0,
                mu_per_mm: 0.1,
            }],
            ..XrayScene::default()
        };
        let px = scope.project_to_pixel(&centre).unwrap();
        let t = r.ideal_transmission(&scene).unwrap();
        let v = t[px.y as usize * 160 + px.x as usize] as f64;
        // The pixel spans ±0.82 mm at the bead: the chord drops by < 2 % there.
        assert!(
            v > (-0.1f64 * 12.0).exp() * 0.99 && v < (-0.1f64 * 11.7).exp(),
            "{v}"
        );
        assert_eq!(t[0], 1.0);
    }

    #[test]
    fn quadric_chords_match_geometry() {
        let pose = tilted(-700.0);
        let ball = Quadric::ellipsoid(&pose, Vector3::new(10.0, 10.0, 10.0), 1.0);
        let c = pose.translation.vector;
        let along_centre = ball.chord(&(ball.local_from_camera_linear * c)) * c.norm();
        assert!((along_centre - 20.0).abs() < 1e-9);
        let cyl = Quadric::cylinder(&Pose::translation(0.0, 0.0, -600.0), 5.0, 5.0, 50.0, 1.0);
        // Straight down the axis: the full length.
        let d = Vector3::new(0.0, 0.0, -1.0);
        assert!((cyl.chord(&(cyl.local_from_camera_linear * d)) * 1.0 - 50.0).abs() < 1e-9);
        // A ball of radius 10 cut 4 mm above its centre, seen along its axis: from its
        // bottom to the cut, 14 mm; across, below the cut, its full width; above, nothing.
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let along = Pose::from_parts(Translation3::new(0.0, 0.0, -700.0), down);
        let cut = Quadric::ellipsoid_below(&along, Vector3::new(10.0, 10.0, 10.0), 4.0, 1.0);
        let d = Vector3::new(0.0, 0.0, -1.0);
        assert!((cut.chord(&(cut.local_from_camera_linear * d)) - 14.0).abs() < 1e-9);
        // Its axis towards the focus: the ray enters above the cut, which then starts the chord.
        let facing = Quadric::ellipsoid_below(
            &Pose::translation(0.0, 0.0, -700.0),
            Vector3::new(10.0, 10.0, 10.0),
            4.0,
            1.0,
        );
        assert!((facing.chord(&(facing.local_from_camera_linear * d)) - 14.0).abs() < 1e-9);
        let side = Pose::from_parts(
            Translation3::new(0.0, 0.0, -700.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
        );
        let across = Quadric::ellipsoid_below(&side, Vector3::new(10.0, 10.0, 10.0), 4.0, 1.0);
        // Local z is the camera's −y here: rays that pass the centre 2 mm below the cut and
        // 6 mm on the other side cross the ball's full chord, one 2 mm above the cut none.
        let ball_chord_mm = |y_mm: f64| {
            let miss_mm = 700.0 * y_mm.abs() / (700.0f64.powi(2) + y_mm * y_mm).sqrt();
            2.0 * (100.0 - miss_mm * miss_mm).sqrt()
        };
        for (y_mm, expected_mm) in [
            (-2.0, ball_chord_mm(-2.0)),
            (6.0, ball_chord_mm(6.0)),
            (-6.0, 0.0),
        ] {
            let d = Vector3::new(0.0, y_mm, -700.0);
            let len_mm = across.chord(&(across.local_from_camera_linear * d)) * d.norm();
            assert!((len_mm - expected_mm).abs() < 1e-6, "{y_mm}: {len_mm}");
        }
    }

    #[test]
    fn noise_follows_the_dose_and_frames_are_deterministic() {
        let scope = small_scope();
        let settings = XraySettings {
            vignetting: 0.0,
            field_radius_fraction: 1.5,
            detector_blur_px: 0.0,
            ..XraySettings::default()
        };
        let mut r = XrayRenderer::new(scope, settings, DistortionModel::identity(80.0)).unwrap();
        let scene = XrayScene {
            uniform_optical_depth: 1.0,
            ..XrayScene::default()
        };
        let a = r.render(&scene, &mut Rng::seed_from_u64(5)).unwrap();
        let b = r.render(&scene, &mut Rng::seed_from_u64(5)).unwrap();
        let c = r.render(&scene, &mut Rng::seed_from_u64(6)).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        // Mean quanta N = 1000·e⁻¹; full scale is 1.2 × the dose, so DN = 40 + 4055·√(N/1200);
        // with σ_N = √N the square-root response makes σ_DN = 4055/(2√1200) whatever N, plus
        // 3 DN read noise.
        let n = 1000.0 * (-1.0f64).exp();
        let expect_mean = 40.0 + 4055.0 * (n / 1200.0).sqrt();
        let expect_sd = (0.5 * 4055.0 / 1200.0f64.sqrt()).hypot(3.0);
        let px: Vec<f64> = a.pixels.iter().map(|&p| p as f64).collect();
        let mean = px.iter().sum::<f64>() / px.len() as f64;
        let sd = (px.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / px.len() as f64).sqrt();
        assert!(
            (mean - expect_mean).abs() < 2.0,
            "mean {mean} vs {expect_mean}"
        );
        assert!(
            (sd / expect_sd - 1.0).abs() < 0.05,
            "sd {sd} vs {expect_sd}"
        );
        assert!(a.pixels.iter().all(|&p| p <= 4095));
    }

    #[test]
    fn a_mesh_outside_the_field_is_refused_by_name() {
        let scope = small_scope();
        let mesh = uv_sphere(20.0, 8, 12);
        let r = XrayRenderer::new(
            scope,
            XraySettings::default(),
            DistortionModel::identity(80.0),
        )
        .unwrap();
        let far_off = Pose::translation(120.0, 0.0, -800.0);
        let m = SceneMesh {
            name: "tibial component",
            mesh: &mesh,
            camera_from_model: far_off,
            mu_per_mm: 0.3,
        };
        let err = r.check_scene_fits(&[m]).unwrap_err();
        assert!(matches!(err, XrayError::OutsideImage { .. }), "{err}");
        assert!(err.to_string().contains("tibial component"));
        // Inside the image rectangle but outside the circular field (radius 0.98 × 80 px).
        let corner = SceneMesh {
            camera_from_model: Pose::translation(-70.0, 70.0, -800.0),
            ..m
        };
        let err = r.check_scene_fits(&[corner]).unwrap_err();
        assert!(matches!(err, XrayError::OutsideField { .. }), "{err}");
        let behind = SceneMesh {
            camera_from_model: Pose::translation(0.0, 0.0, 5.0),
            ..m
        };
        assert!(matches!(
            r.check_scene_fits(&[behind]),
            Err(XrayError::Mesh { .. })
        ));
        let bad = XraySettings {
            dose_quanta: -3.0,
            ..XraySettings::default()
        };
        assert!(XrayRenderer::new(scope, bad, DistortionModel::identity(80.0)).is_err());
    }
}
