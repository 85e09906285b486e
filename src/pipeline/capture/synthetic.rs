//! The `synthetic` adapter: the chair-rise world rendered one frame at a time.
//!
//! Paced, it is a live camera: instant k is `start + k/fps` on the [`Clock`] (start = the
//! first request). A request that comes after instant k+1 has passed does not catch up: it
//! renders the latest passed instant and counts the skipped ones as dropped. The frame is
//! rendered before its instant and handed over at it. Unpaced, it delivers every frame as
//! fast as asked, identically on every run.
//!
//! Paced, the frames of one trial cycle are rendered once, before the clock starts, and a run
//! longer than the trial shows them forwards and backwards (the patient sits back down; same
//! noise every cycle). A real camera costs the
//! tracker no CPU; rendering a 1024² frame takes ~90 ms, two thirds of a core at 7.5 fps on
//! the 2-core target machine, and would compete with the stages it is meant to feed.

use crate::imaging::GrayFrame;
use crate::kinematics::{ImplantFrames, Side};
use crate::pipeline::capture::{
    CaptureError, CaptureItem, CapturedFrame, DetectorResponse, FrameSource, FrameTruth, GridShot,
    OpenOptions, SourceContext, sleep_until,
};
use crate::synthetic::world::{PHANTOM_LEAD_NS, SynthSettings, SyntheticWorld};

/// Longest run accepted (frames): a week at 7.5 fps, far past any soak test.
const MAX_FRAMES: u64 = 7 * 24 * 3600 * 8;

/// See the module doc.
pub(super) struct SyntheticSource {
    world: SyntheticWorld,
    total: u64,
    paced: bool,
    options: OpenOptions,
    period_ns: f64,
    /// Clock reading of instant 0, set by the first request.
    start_ns: Option<u64>,
    next_k: u64,
    dropped: u64,
    context: SourceContext,
    description: String,
    /// Paced: the pre-rendered trial cycle (filled on the first request).
    cycle: Vec<GrayFrame>,
}

impl SyntheticSource {
    pub(super) fn open(
        settings: SynthSettings,
        frames: Option<u64>,
        duration_s: Option<f64>,
        paced: bool,
        options: OpenOptions,
    ) -> Result<Self, CaptureError> {
        let mut world = SyntheticWorld::new(settings)?;
        let fps = world.settings().fps;
        let trial = world.truth().len() as u64;
        let total = match (frames, duration_s) {
            (Some(_), Some(_)) => {
                return Err(CaptureError::Config {
                    name: "frames",
                    value: format!("{frames:?} with duration_s {duration_s:?}"),
                    why: "give frames or duration_s, not both".into(),
                });
            }
            (Some(n), None) => n,
            (None, Some(d)) if d.is_finite() && d > 0.0 => (d * fps).ceil() as u64,
            (None, Some(d)) => {
                return Err(CaptureError::Config {
                    name: "duration_s",
                    value: d.to_string(),
                    why: "must be a positive number of seconds".into(),
                });
            }
            (None, None) => trial,
        };
        if total == 0 || total > MAX_FRAMES {
            return Err(CaptureError::Config {
                name: "frames",
                value: total.to_string(),
                why: format!("the run must have 1 to {MAX_FRAMES} frames"),
            });
        }
        let last_ns = world.settings().start_time_ns as f64
            + PHANTOM_LEAD_NS as f64
            + (total - 1) as f64 * 1e9 / fps;
        if last_ns >= u64::MAX as f64 {
            return Err(CaptureError::Config {
                name: "frames",
                value: total.to_string(),
                why: "the last frame's capture time would not fit in 64-bit nanoseconds".into(),
            });
        }
        let [grid, _] = world.phantoms();
        let grid_frame = world.render_phantom(&grid, 0)?;
        let settings = world.settings().clone();
        let context = SourceContext {
            scope: Some(settings.fluoroscope),
            distortion_grid: Some(GridShot {
                frame: grid_frame,
                pitch_mm: grid.truth.pitch_mm,
                source: "synthetic bead grid".into(),
            }),
            response: Some(DetectorResponse {
                gamma: settings.xray.gamma,
                offset_dn: settings.xray.offset_dn,
            }),
            config_response: None,
            femoral_mesh: Some(world.femoral_mesh().clone()),
            tibial_mesh: Some(world.tibial_mesh().clone()),
            // The built-in components are modelled in their anatomical frames.
            implant_frames: Some(ImplantFrames::default()),
            side: Some(Side::Right),
            recorded_correction: None,
            initial_poses: [None; 2],
            nominal_fps: Some(fps),
            frame_count: Some(total),
        };
        let description = format!(
            "synthetic: chair rise, {total} frames ({trial}-frame trial{}) at {fps} fps, {}×{}, seed {}, {}",
            if total > trial {
                ", rising and sitting back down in turn"
            } else {
                ""
            },
            settings.fluoroscope.width_px,
            settings.fluoroscope.height_px,
            settings.seed,
            if paced {
                "paced live"
            } else {
                "unpaced (as fast as asked)"
            }
        );
        Ok(Self {
            world,
            total,
            paced,
            options,
            period_ns: 1e9 / fps,
            start_ns: None,
            next_k: 0,
            dropped: 0,
            context,
            description,
            cycle: Vec::new(),
        })
    }

    /// Frame `k`: rendered now (unpaced) or taken from the pre-rendered cycle (paced).
    fn frame(&mut self, k: u64) -> Result<GrayFrame, CaptureError> {
        if !self.paced {
            return Ok(self.world.render_repeating(k)?);
        }
        let i = self.world.trial_index(k);
        match self.cycle.get(i) {
            Some(f) => Ok(f.clone()),
            None => Ok(self.world.render_repeating(k)?),
        }
    }

    /// Renders the frames of one cycle (or of the whole run, if shorter).
    fn prerender(&mut self) -> Result<(), CaptureError> {
        let n = (self.world.truth().len() as u64).min(self.total);
        tracing::info!("synthetic capture: rendering {n} frames before the clock starts");
        self.cycle = (0..n)
            .map(|k| self.world.render_repeating(k))
            .collect::<Result<_, _>>()?;
        Ok(())
    }

    fn instant_ns(&self, start_ns: u64, k: u64) -> u64 {
        start_ns + (k as f64 * self.period_ns).round() as u64
    }
}

impl FrameSource for SyntheticSource {
    fn next_item(&mut self) -> Result<Option<CaptureItem>, CaptureError> {
        if self.options.stop.is_stopped() {
            return Ok(None);
        }
        if self.paced && self.start_ns.is_none() && self.cycle.is_empty() {
            self.prerender()?;
        }
        let clock = std::sync::Arc::clone(&self.options.clock);
        let start_ns = *self.start_ns.get_or_insert_with(|| clock.now_ns());
        if self.paced {
            // The latest instant that has already passed: anything before it is gone.
            let elapsed = clock.now_ns().saturating_sub(start_ns) as f64;
            let due = ((elapsed / self.period_ns).floor() as u64).min(self.total);
            if due > self.next_k {
                let skipped = due - self.next_k;
                self.dropped += skipped;
                tracing::debug!(
                    "synthetic capture: asked late, {skipped} frame(s) from {} dropped",
                    self.next_k
                );
                self.next_k = due;
            }
        }
        let k = self.next_k;
        if k >= self.total {
            return Ok(None);
        }
        let frame = self.frame(k)?;
        if self.paced && !sleep_until(&*clock, self.instant_ns(start_ns, k), &self.options.stop) {
            return Ok(None);
        }
        self.next_k += 1;
        let t = self.world.truth()[self.world.trial_index(k)];
        Ok(Some(CaptureItem::Frame(CapturedFrame {
            frame_index: k,
            // The world's clock, continued past the trial (k ≤ MAX_FRAMES fits in usize).
            capture_time_ns: self.world.capture_time_ns(k as usize),
            arrival_ns: clock.now_ns(),
            frame,
            source: format!("synthetic frame {k}"),
            truth: Some(FrameTruth {
                camera_from_femoral: t.camera_from_femoral,
                camera_from_tibial: t.camera_from_tibial,
            }),
        })))
    }

    fn is_live(&self) -> bool {
        self.paced
    }

    fn describe(&self) -> String {
        self.description.clone()
    }

    fn session_context(&self) -> &SourceContext {
        &self.context
    }

    fn dropped(&self) -> u64 {
        self.dropped
    }
}
