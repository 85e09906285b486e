//! The synthetic fluoroscopy world: a chair-rise trial of a right TKA under a fluoroscope with
//! an image intensifier, its calibration phantoms, and the ground truth of every frame.
//!
//! Everything is a deterministic function of [`SynthSettings`]: frame `k`'s noise comes from
//! a stream derived from `(seed, k)` alone, so frames can be rendered in any order, one at a
//! time (a live capture adapter) or all at once (a recording), with identical results.

use serde::{Deserialize, Serialize};

use crate::imaging::distortion::DistortionModel;
use crate::imaging::{Fluoroscope, GrayFrame};
use crate::model::TriMesh;
use crate::model::parametric::{Detail, femoral_component, tibial_component};
use crate::rng::Rng;
use crate::synthetic::anatomy::Anatomy;
use crate::synthetic::phantoms::{self, Phantom};
use crate::synthetic::trajectory::{ChairRise, TrajectoryError, TruthFrame};
use crate::synthetic::xray::{
    SceneMesh, XrayError, XrayRenderer, XrayScene, XraySettings, mu_per_mm,
};

/// 2026-01-01T00:00:00Z: synthetic sessions start at a fixed instant so that the same
/// settings give byte-identical recordings.
pub const DEFAULT_START_TIME_NS: u64 = 1_767_225_600_000_000_000;

/// The calibration phantoms are imaged this long before the trial's first frame (ns).
pub const PHANTOM_LEAD_NS: u64 = 2_000_000_000;

/// Slowest frame rate accepted (frames/s).
pub const MIN_FPS: f64 = 0.01;

/// Names used in errors and file names.
pub const FEMORAL_NAME: &str = "femoral component";
/// Names used in errors and file names.
pub const TIBIAL_NAME: &str = "tibial component";

/// Everything that defines a synthetic session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SynthSettings {
    /// Number of trial frames.
    pub frames: usize,
    /// Frame rate (frames/s).
    pub fps: f64,
    /// Seed of the noise and jitter streams.
    pub seed: u64,
    /// Apply image-intensifier distortion.
    pub distortion: bool,
    /// Scale of the typical distortion ([`DistortionModel::typical`]).
    pub distortion_strength: f64,
    /// Render bone and soft tissue around the implants.
    pub anatomy: bool,
    /// Cut the tibia flat under the tibial tray, as the resection for a knee replacement
    /// leaves it, instead of letting its metaphysis reach 4 mm above the tray's platform.
    pub resected_tibia: bool,
    /// Capture time of the first calibration frame (ns since the Unix epoch); the trial's
    /// first frame follows [`PHANTOM_LEAD_NS`] later.
    pub start_time_ns: u64,
    /// The ideal (distortion-free) imaging geometry.
    pub fluoroscope: Fluoroscope,
    /// The imaging chain.
    pub xray: XraySettings,
    /// The motion.
    pub chair_rise: ChairRise,
}

impl Default for SynthSettings {
    fn default() -> Self {
        Self {
            frames: 29,
            fps: 7.5,
            seed: 1,
            distortion: true,
            distortion_strength: 1.0,
            anatomy: true,
            resected_tibia: true,
            start_time_ns: DEFAULT_START_TIME_NS,
            fluoroscope: Fluoroscope::paper_simulation(),
            xray: XraySettings::default(),
            chair_rise: ChairRise::default(),
        }
    }
}

/// A synthetic session that cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// A setting is out of range.
    #[error("synthetic setting {name} = {value} is not valid: {why}")]
    Setting {
        /// Setting name.
        name: &'static str,
        /// Its value.
        value: String,
        /// What it must satisfy.
        why: &'static str,
    },
    /// An implant model is not a closed, outward-wound mesh (path lengths would be wrong).
    #[error("{message}")]
    Model {
        /// What is wrong, naming the component.
        message: String,
    },
    /// The motion cannot be generated.
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    /// A frame cannot be rendered (named).
    #[error("frame {frame}: {source}")]
    Frame {
        /// Frame number.
        frame: usize,
        /// Why.
        source: XrayError,
    },
    /// A calibration phantom cannot be rendered.
    #[error("{kind} phantom: {source}")]
    Phantom {
        /// Which phantom.
        kind: String,
        /// Why.
        source: XrayError,
    },
    /// The renderer cannot be built.
    #[error(transparent)]
    Renderer(#[from] XrayError),
}

/// The world: settings, implant models, ground truth and a renderer.
#[derive(Debug)]
pub struct SyntheticWorld {
    settings: SynthSettings,
    femoral: TriMesh,
    tibial: TriMesh,
    truth: Vec<TruthFrame>,
    renderer: XrayRenderer,
}

impl SyntheticWorld {
    /// Builds the world with the built-in implant models and checks, before anything is
    /// rendered, that both components stay inside the field of view in every frame.
    pub fn new(settings: SynthSettings) -> Result<Self, WorldError> {
        Self::with_models(
            settings,
            femoral_component(Detail::default()),
            tibial_component(Detail::default()),
        )
    }

    /// As [`Self::new`] with given implant meshes (closed, outward-wound, mm, implant frames).
    pub fn with_models(
        settings: SynthSettings,
        femoral: TriMesh,
        tibial: TriMesh,
    ) -> Result<Self, WorldError> {
        if settings.frames == 0 || settings.frames > 1_000_000 {
            return Err(WorldError::Setting {
                name: "frames",
                value: settings.frames.to_string(),
                why: "must be 1 to 1000000",
            });
        }
        if !(settings.distortion_strength.is_finite()
            && (0.0..=3.0).contains(&settings.distortion_strength))
        {
            return Err(WorldError::Setting {
                name: "distortion_strength",
                value: settings.distortion_strength.to_string(),
                why: "must be 0 to 3",
            });
        }
        if !(settings.fps.is_finite() && (MIN_FPS..=1000.0).contains(&settings.fps)) {
            return Err(WorldError::Setting {
                name: "fps",
                value: settings.fps.to_string(),
                why: "must be 0.01 to 1000 frames/s",
            });
        }
        let last_ns = PHANTOM_LEAD_NS as f64 + (settings.frames - 1) as f64 * 1e9 / settings.fps;
        if settings.start_time_ns as f64 + last_ns >= u64::MAX as f64 {
            return Err(WorldError::Setting {
                name: "start_time_ns",
                value: settings.start_time_ns.to_string(),
                why: "the last frame's capture time would not fit in 64-bit nanoseconds",
            });
        }
        for (mesh, name) in [(&femoral, FEMORAL_NAME), (&tibial, TIBIAL_NAME)] {
            mesh.validate(name).map_err(|e| WorldError::Model {
                message: e.to_string(),
            })?;
        }
        let scope = settings.fluoroscope;
        let distortion = if settings.distortion {
            DistortionModel::typical(
                scope.width_px,
                scope.height_px,
                settings.distortion_strength,
            )
        } else {
            DistortionModel::identity(0.5 * scope.width_px.min(scope.height_px) as f64)
        };
        let renderer = XrayRenderer::new(scope, settings.xray, distortion)?;
        let truth =
            settings
                .chair_rise
                .frames(settings.frames, settings.fps, settings.seed, &femoral)?;
        let world = Self {
            settings,
            femoral,
            tibial,
            truth,
            renderer,
        };
        for k in 0..world.truth.len() {
            world
                .renderer
                .check_scene_fits(&world.implants(k))
                .map_err(|source| WorldError::Frame { frame: k, source })?;
        }
        Ok(world)
    }

    /// The settings the world was built from.
    pub fn settings(&self) -> &SynthSettings {
        &self.settings
    }

    /// Ground truth of every trial frame.
    pub fn truth(&self) -> &[TruthFrame] {
        &self.truth
    }

    /// The femoral component model.
    pub fn femoral_mesh(&self) -> &TriMesh {
        &self.femoral
    }

    /// The tibial component model.
    pub fn tibial_mesh(&self) -> &TriMesh {
        &self.tibial
    }

    /// The renderer (geometry, imaging chain, distortion).
    pub fn renderer(&self) -> &XrayRenderer {
        &self.renderer
    }

    /// Capture time of trial frame `k` (ns since the Unix epoch).
    pub fn capture_time_ns(&self, k: usize) -> u64 {
        self.settings.start_time_ns
            + PHANTOM_LEAD_NS
            + (k as f64 * 1e9 / self.settings.fps).round() as u64
    }

    /// Frame `k`'s two components, posed (`k` past the end: the last frame).
    pub fn implants(&self, k: usize) -> Vec<SceneMesh<'_>> {
        implants(
            &self.femoral,
            &self.tibial,
            &self.truth[k.min(self.truth.len() - 1)],
        )
    }

    /// Frame `k`'s whole scene: implants and, if enabled, the anatomy around them.
    pub fn scene(&self, k: usize) -> XrayScene<'_> {
        let t = &self.truth[k.min(self.truth.len() - 1)];
        scene(&self.femoral, &self.tibial, t, &self.settings)
    }

    /// Renders trial frame `k` (noise from the `(seed, k)` stream).
    pub fn render_frame(&mut self, k: usize) -> Result<GrayFrame, WorldError> {
        let Some(t) = self.truth.get(k) else {
            return Err(WorldError::Setting {
                name: "frame",
                value: k.to_string(),
                why: "is past the last frame of the trial",
            });
        };
        let mut rng = self.noise_stream(k as u64);
        let scene = scene(&self.femoral, &self.tibial, t, &self.settings);
        self.renderer
            .render(&scene, &mut rng)
            .map_err(|source| WorldError::Frame { frame: k, source })
    }

    /// The trial frame shown at frame `k` of a run longer than the trial: the patient rises,
    /// then sits back down the same way (forwards, then backwards, without repeating the
    /// turning frames), so a long run is one continuous motion, as a lab's repeated
    /// sit-to-stand trials are, rather than a jump from standing back to seated every cycle.
    pub fn trial_index(&self, k: u64) -> usize {
        let n = self.truth.len() as u64;
        if n <= 1 {
            return 0;
        }
        let i = k % (2 * n - 2);
        (if i < n { i } else { 2 * n - 2 - i }) as usize
    }

    /// Renders frame `k` of a run that repeats the trial: the pose of trial frame
    /// [`Self::trial_index`]`(k)`, the noise of stream `k`, so every frame of a long live run
    /// is distinct while `k < frames` gives exactly [`Self::render_frame`]'s frame.
    pub fn render_repeating(&mut self, k: u64) -> Result<GrayFrame, WorldError> {
        let i = self.trial_index(k);
        let t = &self.truth[i];
        let mut rng = self.noise_stream(k);
        let scene = scene(&self.femoral, &self.tibial, t, &self.settings);
        self.renderer
            .render(&scene, &mut rng)
            .map_err(|source| WorldError::Frame { frame: i, source })
    }

    /// The bead-grid and calibration-cage phantoms in this world's field.
    pub fn phantoms(&self) -> [Phantom; 2] {
        let scope = self.renderer.scope();
        let distortion = self.renderer.distortion();
        let (centre, radius) = self.renderer.field();
        [
            phantoms::bead_grid(scope, distortion, centre, radius),
            phantoms::calibration_cage(scope, distortion, centre, radius),
        ]
    }

    /// Renders a phantom (`which` = 0 grid, 1 cage selects its noise stream).
    pub fn render_phantom(
        &mut self,
        phantom: &Phantom,
        which: u64,
    ) -> Result<GrayFrame, WorldError> {
        let mut rng = self.noise_stream(u64::MAX - which);
        self.renderer
            .render(&phantom.scene, &mut rng)
            .map_err(|source| WorldError::Phantom {
                kind: phantom.truth.kind.clone(),
                source,
            })
    }

    fn noise_stream(&self, stream: u64) -> Rng {
        Rng::seed_from_u64(
            self.settings
                .seed
                .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add(stream.wrapping_mul(0xD1B5_4A32_D192_ED03)),
        )
    }
}

fn implants<'a>(femoral: &'a TriMesh, tibial: &'a TriMesh, t: &TruthFrame) -> Vec<SceneMesh<'a>> {
    vec![
        SceneMesh {
            name: FEMORAL_NAME,
            mesh: femoral,
            camera_from_model: t.camera_from_femoral,
            mu_per_mm: mu_per_mm::COBALT_CHROMIUM,
        },
        SceneMesh {
            name: TIBIAL_NAME,
            mesh: tibial,
            camera_from_model: t.camera_from_tibial,
            mu_per_mm: mu_per_mm::TITANIUM,
        },
    ]
}

fn scene<'a>(
    femoral: &'a TriMesh,
    tibial: &'a TriMesh,
    t: &TruthFrame,
    settings: &SynthSettings,
) -> XrayScene<'a> {
    let mut scene = XrayScene {
        meshes: implants(femoral, tibial, t),
        ..XrayScene::default()
    };
    if settings.anatomy {
        let a = Anatomy::knee(
            &t.camera_from_femoral,
            &t.camera_from_tibial,
            t.kinematics.flexion_rad,
            settings.resected_tibia,
        );
        scene.bones = a.bones;
        scene.soft_tissue = a.soft_tissue;
    }
    scene
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_settings_file_is_the_default() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/synth_chair_rise.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let parsed: SynthSettings = toml::from_str(&text).unwrap();
        assert_eq!(parsed, SynthSettings::default());
        // Partial files take the defaults for what they leave out.
        let partial: SynthSettings = toml::from_str("frames = 3\n[xray]\nnoise = false\n").unwrap();
        assert_eq!(partial.frames, 3);
        assert!(!partial.xray.noise);
        assert_eq!(partial.chair_rise, ChairRise::default());
        assert!(toml::from_str::<SynthSettings>("frame = 3\n").is_err());
    }

    #[test]
    fn frames_do_not_depend_on_render_order() {
        let settings = SynthSettings {
            frames: 3,
            fluoroscope: Fluoroscope {
                pixel_pitch_mm: 1.2,
                width_px: 256,
                height_px: 256,
                ..Fluoroscope::paper_simulation()
            },
            ..SynthSettings::default()
        };
        let mut a = SyntheticWorld::new(settings.clone()).unwrap();
        let mut b = SyntheticWorld::new(settings).unwrap();
        let a2 = a.render_frame(2).unwrap();
        let _ = b.render_frame(0).unwrap();
        let _ = b.render_frame(1).unwrap();
        assert_eq!(a2, b.render_frame(2).unwrap());
        assert_ne!(a2, a.render_frame(1).unwrap());
        assert!(a.render_frame(3).is_err());
    }
}
