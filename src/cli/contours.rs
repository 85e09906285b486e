//! `fluorotrack contours` (what the tracker sees in a frame) and `experiment contour-check`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;

use fluorotrack::contours::ContourPoint;
use fluorotrack::contours::detect::{DetectorParams, Prediction, detect_contours};
use fluorotrack::experiment::contour_check;
use fluorotrack::imaging::calibration::distortion_fit::DistortionCalibration;
use fluorotrack::imaging::correction::Undistorter;
use fluorotrack::imaging::jointtrack::{read_calibration, read_euler312, write_atomically};
use fluorotrack::imaging::{Fluoroscope, GrayFrame};
use fluorotrack::model::parametric::{Detail, femoral_component, tibial_component};
use fluorotrack::model::{Component, LengthUnit, TriMesh, Winding, load_implant};
use fluorotrack::pose::Pose;
use fluorotrack::recording::{RecordedSession, names};
use fluorotrack::synthetic::export::save_png_atomically;
use fluorotrack::synthetic::world::SynthSettings;

use super::synth::progress_bar;

/// Options of `experiment contour-check`.
#[derive(Args)]
pub struct ContourCheckArgs {
    /// Frames of the synthetic chair rise.
    #[arg(long, default_value_t = 29)]
    pub frames: usize,
    /// Evaluate every k-th frame.
    #[arg(long, default_value_t = 2)]
    pub every: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Locate the points by the profile fit ([`DetectorParams::profile_fit`]).
    #[arg(long)]
    pub profile_fit: bool,
    /// Predict each component off its true pose (0.6, −0.4 and 3 mm along the camera's x, y,
    /// z; 0.57°, −0.46°, 0.29° about them, at its centroid) rather than at the truth.
    #[arg(long)]
    pub prediction_error: bool,
    /// Guide the detection by the predictions within this distance (pixels;
    /// `DetectorParams::guided_px`; 0 = off).
    #[arg(long, default_value_t = fluorotrack::contours::detect::DetectorParams::default().guided_px)]
    pub guided_px: f64,
    /// Refit each assigned point to its neighbours within this distance along the edge
    /// (pixels; `DetectorParams::along_edge_px`; 0 = off).
    #[arg(long, default_value_t = fluorotrack::contours::detect::DetectorParams::default().along_edge_px)]
    pub along_edge_px: f64,
    /// Time each detection this many times on its frame (all the times enter the medians).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub repeats: u32,
    /// Sleep this many milliseconds before each timed detection, as the contour stage waits
    /// between live frames (7.5 fps leaves ~100 ms idle): a detection after an idle spell is
    /// slower than one in a tight loop, by how much depends on the machine.
    #[arg(long, default_value_t = 0)]
    pub idle_ms: u64,
    /// Let the tibia's metaphysis reach 4 mm above the tray's platform, instead of cutting
    /// it flat under the tray as a knee replacement's resection leaves it (`resected_tibia =
    /// false` of the synthetic settings; pair it with `--guided-px 0`).
    #[arg(long)]
    pub bone_above_tray: bool,
    /// Also write every accepted point of the predicted bands (with its signed distance to
    /// the true boundary) and every true boundary point not found, one per row.
    #[arg(long)]
    pub points_csv: Option<PathBuf>,
}

/// Runs `experiment contour-check`.
pub fn contour_check_cmd(args: ContourCheckArgs) -> Result<()> {
    let n = args.frames.div_ceil(args.every.max(1)) as u64 * 2;
    let bar = progress_bar(n, "detecting");
    let mut points = args.points_csv.as_ref().map(|_| Vec::new());
    let options = contour_check::CheckOptions {
        frames: args.frames,
        every: args.every,
        profile_fit: args.profile_fit,
        prediction_error: args.prediction_error,
        guided_px: args.guided_px,
        along_edge_px: args.along_edge_px,
        repeats: args.repeats as usize,
        idle: std::time::Duration::from_millis(args.idle_ms),
        resected_tibia: !args.bone_above_tray,
    };
    let report = contour_check::contour_check(&options, points.as_mut(), || bar.inc(1))?;
    bar.finish_and_clear();
    if let (Some(path), Some(points)) = (&args.points_csv, &points) {
        write_point_records(path, points)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "contour detection on {} synthetic chair-rise frames (no distortion{}), against the exact silhouettes{}:",
        report.frames,
        if report.resected_tibia {
            ""
        } else {
            ", the tibia's bone reaching above the tray"
        },
        if args.idle_ms > 0 {
            format!(" (each timed detection after {} ms idle)", args.idle_ms)
        } else {
            String::new()
        }
    );
    for c in &report.conditions {
        println!(
            "  {}: full frame {:.1} ms median (p90 {:.1}), within the predicted band {:.1} ms (p90 {:.1}): preparing the predictions {:.1} ms, the frame's own part {:.1} ms (p90 {:.1})",
            c.name,
            c.full_frame_ms.median,
            c.full_frame_ms.p90,
            c.band_ms.median,
            c.band_ms.p90,
            c.band_prepare_ms.median,
            c.band_prepared_ms.median,
            c.band_prepared_ms.p90
        );
        for a in c.per_component.iter().chain(std::iter::once(&c.full_frame)) {
            println!(
                "    {:<18} {:>6} points  RMS {:.3} px  bias {:+.3} px  spurious {:.2} %  boundary found {:.1} %",
                a.component,
                a.accepted,
                a.rms_px,
                a.bias_px,
                100.0 * a.spurious_fraction,
                100.0 * a.found_fraction
            );
        }
    }
    Ok(())
}

/// Writes `experiment contour-check --points-csv`.
fn write_point_records(path: &Path, points: &[contour_check::PointRecord]) -> Result<()> {
    let mut csv = String::from(
        "condition,frame,component,kind,x_px,y_px,normal_x,normal_y,strength,error_px\n",
    );
    for p in points {
        let error = p.error_px.map(|e| format!("{e:.5}")).unwrap_or_default();
        csv.push_str(&format!(
            "{},{},{},{},{:.4},{:.4},{:.5},{:.5},{:.6},{}\n",
            p.condition,
            p.frame,
            p.component,
            p.kind,
            p.x_px,
            p.y_px,
            p.normal_x,
            p.normal_y,
            p.strength,
            error
        ));
    }
    // The error names the file.
    Ok(write_atomically(path, &csv)?)
}

/// Options of `contours`.
#[derive(Args)]
pub struct ContoursArgs {
    #[command(flatten)]
    pub source: FrameSourceArgs,
    /// Predicted femoral pose (`JT_EULER_312`, row --pose-row): search a band around it and
    /// assign points.
    #[arg(long)]
    pub predict_femoral: Option<PathBuf>,
    /// Predicted tibial pose (`JT_EULER_312`).
    #[arg(long)]
    pub predict_tibial: Option<PathBuf>,
    /// Row of the pose files to use.
    #[arg(long, default_value_t = 0)]
    pub pose_row: usize,
    /// Femoral model for the prediction (default: a recording's, else the built-in one).
    #[arg(long)]
    pub femoral: Option<PathBuf>,
    /// Tibial model for the prediction.
    #[arg(long)]
    pub tibial: Option<PathBuf>,
    /// Triangle winding of the STL files (JointTrack's wind inward: `reverse`).
    #[arg(long, value_enum, default_value_t = Winding::Outward)]
    pub winding: Winding,
    /// Draw the frame and the points of each component in its own colour.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Write the points as CSV (component, pixel, image-plane mm, normal, strength).
    #[arg(long)]
    pub csv: Option<PathBuf>,
}

/// Where a frame comes from and how to read it: shared by `contours` and `register`.
#[derive(Args)]
pub struct FrameSourceArgs {
    /// The frame: an 8/16-bit TIFF or PNG, or an `.mcap` recording (see --frame-index, --topic).
    pub frame: PathBuf,
    /// Frame number within a recording.
    #[arg(long, default_value_t = 0)]
    pub frame_index: usize,
    /// Frames topic within a recording.
    #[arg(long, default_value = fluorotrack::recording::topics::RAW_FRAMES)]
    pub topic: String,
    /// Calibration (`JT_INTCALIB` or TOML); a recording's own is used when omitted.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Distortion calibration (`fluorotrack calibrate distortion`): the frame is corrected
    /// before detection.
    #[arg(long)]
    pub distortion: Option<PathBuf>,
    /// Camera response exponent to undo (0.5 for `fluorotrack synth` frames; a recording's
    /// own is used when omitted).
    #[arg(long)]
    pub response_gamma: Option<f64>,
    /// Dark level of the frame (counts).
    #[arg(long)]
    pub offset_dn: Option<f64>,
    /// σ of the LoG (pixels).
    #[arg(long)]
    pub sigma_px: Option<f64>,
    /// Half-width of the band around the predictions (pixels).
    #[arg(long)]
    pub band_px: Option<f64>,
    /// Metal test: the dark side must be below this fraction of the bright side (real
    /// frames with a display curve need more than the default, e.g. 0.6).
    #[arg(long)]
    pub metal_ratio: Option<f64>,
    /// Take a faint edge within this distance (pixels) of a predicted boundary, facing its
    /// way, as that boundary (`DetectorParams::guided_px`; default 2, 0 = off).
    #[arg(long)]
    pub guided_px: Option<f64>,
    /// The metal test's ratio for such guided edges (`DetectorParams::guided_metal_ratio`).
    #[arg(long)]
    pub guided_metal_ratio: Option<f64>,
    /// Refit each assigned point to its neighbours within this distance along the edge
    /// (pixels; `DetectorParams::along_edge_px`; default 6, 0 = off).
    #[arg(long)]
    pub along_edge_px: Option<f64>,
    /// Turn off the model-based rim correction (e.g. for frames whose grey levels are not
    /// linear in transmission after `--response-gamma`).
    #[arg(long)]
    pub no_rim_correction: bool,
    /// Locate the points by a fit of the predicted edge profile rather than by the corrected
    /// LoG zero crossing (with predictions and the rim correction).
    #[arg(long)]
    pub profile_fit: bool,
    /// Attenuation of the femoral material for the rim correction (mm⁻¹; CoCr 1.12).
    #[arg(long)]
    pub femoral_mu_per_mm: Option<f64>,
    /// Attenuation of the tibial material for the rim correction (mm⁻¹; Ti-6Al-4V 0.34).
    #[arg(long)]
    pub tibial_mu_per_mm: Option<f64>,
    /// Gaussian σ of the imaging system's blur for the rim correction (pixels).
    #[arg(long)]
    pub system_blur_px: Option<f64>,
}

impl FrameSourceArgs {
    /// Loads the frame, its calibration and the detector settings with the overrides given.
    pub fn load(&self) -> Result<FrameInput> {
        let mut input = load_frame_input(
            &self.frame,
            self.frame_index,
            &self.topic,
            self.calibration.as_deref(),
            self.distortion.as_deref(),
        )?;
        let p = &mut input.params;
        for (target, value) in [
            (&mut p.response_gamma, self.response_gamma),
            (&mut p.offset_dn, self.offset_dn),
            (&mut p.sigma_px, self.sigma_px),
            (&mut p.band_px, self.band_px),
            (&mut p.metal_ratio, self.metal_ratio),
            (&mut p.guided_px, self.guided_px),
            (&mut p.guided_metal_ratio, self.guided_metal_ratio),
            (&mut p.along_edge_px, self.along_edge_px),
            (&mut p.femoral_mu_per_mm, self.femoral_mu_per_mm),
            (&mut p.tibial_mu_per_mm, self.tibial_mu_per_mm),
            (&mut p.system_blur_px, self.system_blur_px),
        ] {
            if let Some(v) = value {
                *target = v;
            }
        }
        if self.no_rim_correction {
            p.rim_correction = false;
        }
        if self.profile_fit {
            p.profile_fit = true;
        }
        Ok(input)
    }
}

/// A frame to work on, with what its source says about it.
pub struct FrameInput {
    /// The frame.
    pub frame: GrayFrame,
    /// Its calibration.
    pub scope: Fluoroscope,
    /// Detector settings with the frame's camera response (from a synthetic session's
    /// settings when it has them).
    pub params: DetectorParams,
    /// Implant models stored with a recording (femoral, tibial).
    pub models: [Option<TriMesh>; 2],
}

/// Loads frame `frame_index` of a recording (topic `topic`) or an image file, and its
/// calibration (`calibration`, else the recording's own).
pub fn load_frame_input(
    path: &Path,
    frame_index: usize,
    topic: &str,
    calibration: Option<&Path>,
    distortion: Option<&Path>,
) -> Result<FrameInput> {
    let mut input = load_raw_frame_input(path, frame_index, topic, calibration)?;
    if let Some(d) = distortion {
        // Detection, predictions and registration all work in the corrected (ideal) image.
        let calibration = DistortionCalibration::load(d)?;
        let undistorter = Undistorter::new(&calibration)
            .with_context(|| format!("distortion calibration {}", d.display()))?;
        input.frame = undistorter
            .undistort(&input.frame)
            .with_context(|| format!("correcting {} with {}", path.display(), d.display()))?;
    }
    Ok(input)
}

fn load_raw_frame_input(
    path: &Path,
    frame_index: usize,
    topic: &str,
    calibration: Option<&Path>,
) -> Result<FrameInput> {
    let is_mcap = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"));
    let mut params = DetectorParams::default();
    if !is_mcap {
        let frame = GrayFrame::load(path)?;
        let Some(c) = calibration else {
            bail!("{}: an image file needs --calibration", path.display());
        };
        let scope = read_calibration(c, (frame.width, frame.height))?;
        return Ok(FrameInput {
            frame,
            scope,
            params,
            models: [None, None],
        });
    }
    let session = RecordedSession::open(path, topic)?;
    let frame = session
        .frame(frame_index)
        .with_context(|| format!("frame {frame_index} of {}", path.display()))?
        .frame;
    let scope = match calibration {
        Some(c) => read_calibration(c, (frame.width, frame.height))?,
        None => session.calibration()?.with_context(|| {
            format!(
                "{} holds no calibration: give --calibration",
                path.display()
            )
        })?,
    };
    if let Some(settings) = session
        .reader()
        .attachment(names::SETTINGS_ATTACHMENT)?
        .and_then(|b| toml::from_str::<SynthSettings>(&String::from_utf8_lossy(&b)).ok())
    {
        params.response_gamma = settings.xray.gamma;
        params.offset_dn = settings.xray.offset_dn;
    }
    let models = [
        session.implant(Component::Femoral)?,
        session.implant(Component::Tibial)?,
    ];
    Ok(FrameInput {
        frame,
        scope,
        params,
        models,
    })
}

/// Runs `contours`.
pub fn contours_cmd(args: ContoursArgs) -> Result<()> {
    let FrameInput {
        frame,
        scope,
        params,
        models: mut recorded_models,
    } = args.source.load()?;

    // Predictions: a pose file per component, with its model.
    let mut meshes: Vec<(Component, TriMesh, Pose)> = Vec::new();
    for (component, pose_file, stl, recorded) in [
        (
            Component::Femoral,
            &args.predict_femoral,
            &args.femoral,
            recorded_models[0].take(),
        ),
        (
            Component::Tibial,
            &args.predict_tibial,
            &args.tibial,
            recorded_models[1].take(),
        ),
    ] {
        let Some(pose_file) = pose_file else { continue };
        let poses = read_euler312(pose_file)?;
        let Some(pose) = poses.get(args.pose_row).copied() else {
            bail!(
                "{}: has {} poses, no row {}",
                pose_file.display(),
                poses.len(),
                args.pose_row
            );
        };
        let mesh = match (stl, recorded) {
            (Some(p), _) => load_implant(p, LengthUnit::Mm, args.winding)?.0,
            (None, Some(m)) => m,
            (None, None) => match component {
                Component::Femoral => femoral_component(Detail::default()),
                Component::Tibial => tibial_component(Detail::default()),
            },
        };
        meshes.push((component, mesh, pose));
    }
    let predictions: Vec<Prediction> = meshes
        .iter()
        .map(|(component, mesh, pose)| Prediction {
            component: *component,
            mesh,
            camera_from_model: *pose,
        })
        .collect();

    let t0 = Instant::now();
    let set = detect_contours(&frame, &scope, &params, &predictions)
        .with_context(|| format!("contour detection on {}", args.source.frame.display()))?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let s = set.stats;
    println!(
        "{}: femoral {} points, tibial {}, unassigned {} ({ms:.1} ms; {} crossings above {:.4}, \
         {} not metal, {} near the border, {} in short chains, {} internal, {} outside the band, \
         {} where both predictions meet, {} facing across the predicted silhouette; {} kept \
         by the predictions' word)",
        args.source.frame.display(),
        set.femoral.len(),
        set.tibial.len(),
        set.unassigned.len(),
        s.crossings,
        set.threshold,
        s.not_metal,
        s.near_border,
        s.short_chains,
        s.internal,
        s.outside_band,
        s.overlap,
        s.facing,
        s.guided
    );
    if let Some(reason) = &set.empty_reason {
        println!("no contour points: {reason}");
    }
    let groups: [(&str, &[ContourPoint], [u8; 3]); 3] = [
        ("femoral", &set.femoral, [255, 140, 0]),
        ("tibial", &set.tibial, [0, 220, 255]),
        ("unassigned", &set.unassigned, [255, 255, 0]),
    ];
    if let Some(png) = &args.png {
        let grey = frame.to_display8();
        let mut rgb = image::RgbImage::from_fn(grey.width(), grey.height(), |i, j| {
            let v = grey.get_pixel(i, j).0[0];
            image::Rgb([v, v, v])
        });
        for (_, points, colour) in &groups {
            for p in points.iter() {
                let (i, j) = (p.pixel.x.floor(), p.pixel.y.floor());
                if i >= 0.0 && j >= 0.0 && (i as u32) < rgb.width() && (j as u32) < rgb.height() {
                    rgb.put_pixel(i as u32, j as u32, image::Rgb(*colour));
                }
            }
        }
        save_png_atomically(&rgb, png)?;
        println!("{}", png.display());
    }
    if let Some(csv) = &args.csv {
        let mut text = String::from("component,u_px,v_px,x_mm,y_mm,normal_u,normal_v,strength\n");
        for (name, points, _) in &groups {
            for p in points.iter() {
                text.push_str(&format!(
                    "{name},{:.4},{:.4},{:.5},{:.5},{:.4},{:.4},{:.6}\n",
                    p.pixel.x,
                    p.pixel.y,
                    p.image_mm.x,
                    p.image_mm.y,
                    p.normal_px.x,
                    p.normal_px.y,
                    p.strength
                ));
            }
        }
        write_atomically(csv, &text)?;
        println!("{}", csv.display());
    }
    Ok(())
}
