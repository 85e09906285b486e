//! `fluorotrack register`: both components on one frame, from contours detected around the
//! initial poses to the registered poses (Sec. II-D), written as `JT_EULER_312`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;

use fluorotrack::imaging::jointtrack::{read_euler312, write_euler312};
use fluorotrack::model::Component;
use fluorotrack::pose::euler312_from_pose;
use fluorotrack::registration::cost::RayCost;
use fluorotrack::registration::frame::{ComponentInput, FrameRegistrationError, register_frame};
use fluorotrack::registration::{RegistrationParams, mirror_ambiguity};

use super::contours::{FrameInput, FrameSourceArgs};

/// Options of `register`.
#[derive(Args)]
pub struct RegisterArgs {
    #[command(flatten)]
    pub source: FrameSourceArgs,
    #[command(flatten)]
    pub models: crate::ModelArgs,
    /// Initial femoral pose (`JT_EULER_312`, row --pose-row).
    #[arg(long)]
    pub init_femoral: PathBuf,
    /// Initial tibial pose (`JT_EULER_312`).
    #[arg(long)]
    pub init_tibial: PathBuf,
    /// Row of the pose files to use.
    #[arg(long, default_value_t = 0)]
    pub pose_row: usize,
    /// Write `DIR/femoral.jts` and `DIR/tibial.jts` (one row each).
    #[arg(long)]
    pub jts_dir: Option<PathBuf>,
    /// Robust weights of the fits: Huber→Tukey, as the tracker uses, or `none` for the
    /// paper's plain least squares. Real frames hold edges the model does not explain (bone,
    /// a wire across the knee): on the three JTML frames plain least squares puts frame
    /// 0180's tibia 31° off, Huber→Tukey registers all six components within 0.5 mm / 1° of
    /// the reference (`fluorotrack experiment jtml-frames`).
    #[arg(long, value_enum, default_value_t = fluorotrack::registration::lm::Robust::HuberThenTukey)]
    pub robust: fluorotrack::registration::lm::Robust,
}

/// Runs `register`.
pub fn register_cmd(args: RegisterArgs) -> Result<()> {
    let FrameInput {
        frame,
        scope,
        params,
        models: mut recorded,
    } = args.source.load()?;
    let mut inputs = Vec::new();
    for (component, file) in [
        (Component::Femoral, &args.init_femoral),
        (Component::Tibial, &args.init_tibial),
    ] {
        let poses = read_euler312(file)?;
        let Some(start) = poses.get(args.pose_row).copied() else {
            bail!(
                "{}: has {} poses, no row {}",
                file.display(),
                poses.len(),
                args.pose_row
            );
        };
        // A recording's own model, unless an STL is given.
        let given = match component {
            Component::Femoral => &args.models.femoral,
            Component::Tibial => &args.models.tibial,
        };
        let stored = recorded[if component == Component::Femoral {
            0
        } else {
            1
        }]
        .take();
        let (mesh, name) = match (given, stored) {
            (None, Some(m)) => (
                m,
                format!(
                    "{} model of {}",
                    component.name(),
                    args.source.frame.display()
                ),
            ),
            _ => crate::component_mesh(component, &args.models)?,
        };
        let map = crate::load_map(&mesh, &name, &args.models)?;
        inputs.push((component, mesh, map, start));
    }
    let components: Vec<ComponentInput> = inputs
        .iter()
        .map(|(component, mesh, map, start)| ComponentInput {
            component: *component,
            mesh,
            map,
            start: *start,
        })
        .collect();
    let mut registration = RegistrationParams::default();
    registration.lm.robust = args.robust;
    let t0 = Instant::now();
    let (outcomes, contours) = register_frame(&frame, &scope, &params, &components, &registration)
        .with_context(|| format!("registration on {}", args.source.frame.display()))?;
    println!(
        "{}: contours femoral {} points, tibial {}; {:.0} ms",
        args.source.frame.display(),
        contours.femoral.len(),
        contours.tibial.len(),
        t0.elapsed().as_secs_f64() * 1e3
    );
    let mut failures = Vec::new();
    let mut too_few_points = false;
    for (outcome, (_, mesh, map, _)) in outcomes.into_iter().zip(&inputs) {
        let name = outcome.component.name();
        match outcome.result {
            Ok(r) => {
                let (t, z, x, y) = euler312_from_pose(&r.pose);
                println!(
                    "  {name:<8} x {:9.3}  y {:9.3}  z {:9.3} mm   z_rot {:8.3}  x_rot {:8.3}  y_rot {:8.3} deg   RMSD {:.3} mm  ({} points)",
                    t.x,
                    t.y,
                    t.z,
                    z.to_degrees(),
                    x.to_degrees(),
                    y.to_degrees(),
                    r.rmsd_mm,
                    outcome.points,
                );
                if let Some(dir) = &args.jts_dir {
                    std::fs::create_dir_all(dir)
                        .with_context(|| format!("cannot create {}", dir.display()))?;
                    write_euler312(&dir.join(format!("{name}.jts")), &[r.pose])?;
                }
                let mut cost = RayCost::new(map, &scope, contours.of(outcome.component))
                    .with_silhouette_aid(mesh);
                if let Some(m) = mirror_ambiguity(&mut cost, &r, &registration) {
                    println!("    {}", mirror_note(&m));
                }
            }
            Err(e) => {
                too_few_points |= matches!(e, FrameRegistrationError::TooFewPoints { .. });
                failures.push(format!("{name}: not registered: {e}"));
            }
        }
    }
    for f in &failures {
        eprintln!("{f}");
    }
    if let Some(hint) = metal_ratio_hint(too_few_points, frame.bits, &params, &contours.stats) {
        eprintln!("hint: {hint}");
    }
    if !failures.is_empty() {
        bail!("{} of 2 components could not be registered", failures.len());
    }
    Ok(())
}

/// What to suggest when a component had too few contour points on an 8-bit frame whose edge
/// crossings mostly failed the metal test: such frames usually carry a display curve that
/// lifts the metal's grey levels, and the default ratio, made for linear 12-bit frames, then
/// rejects the implant's own edges (measured on the JTML frames: the tray keeps 18 points at
/// the default 0.45, 580 at 0.8).
fn metal_ratio_hint(
    too_few_points: bool,
    bits: u8,
    params: &fluorotrack::contours::detect::DetectorParams,
    stats: &fluorotrack::contours::detect::DetectionStats,
) -> Option<String> {
    let in_band = stats.crossings.saturating_sub(stats.outside_band);
    (too_few_points && bits <= 8 && params.metal_ratio < 0.8 && 2 * stats.not_metal > in_band).then(
        || {
            format!(
                "{} of the {} edge crossings near the predicted silhouettes failed the metal \
                 test (--metal-ratio {}); 8-bit frames with a display curve usually need more, \
                 e.g. --metal-ratio 0.8",
                stats.not_metal, in_band, params.metal_ratio
            )
        },
    )
}

/// Options of `experiment frames-check`.
#[derive(Args)]
pub struct FramesCheckArgs {
    /// Frames of the synthetic chair rise.
    #[arg(long, default_value_t = 29)]
    pub frames: usize,
    /// Register with the tracking settings (`RegistrationParams::tracking()`: no coarse
    /// stage, no restarts, no global confirmation, the near mirror pose tried before the depth
    /// curve), as the streaming tracker does.
    #[arg(long)]
    pub tracking: bool,
    /// Also print one line per frame and component (errors, points, why a fit was refused).
    #[arg(long)]
    pub per_frame: bool,
    /// Robust weights of the registration.
    #[arg(long, value_enum, default_value_t = fluorotrack::registration::lm::Robust::None)]
    pub robust: fluorotrack::registration::lm::Robust,
    /// Detect contours without the rim correction.
    #[arg(long)]
    pub no_rim_correction: bool,
    /// Locate contour points by the profile fit.
    #[arg(long)]
    pub profile_fit: bool,
    /// Guide the detection by the predictions within this distance (pixels;
    /// `DetectorParams::guided_px`; 0 = off).
    #[arg(long, default_value_t = fluorotrack::contours::detect::DetectorParams::default().guided_px)]
    pub guided_px: f64,
    /// Refit each assigned point to its neighbours within this distance along the edge
    /// (pixels; `DetectorParams::along_edge_px`; 0 = off).
    #[arg(long, default_value_t = fluorotrack::contours::detect::DetectorParams::default().along_edge_px)]
    pub along_edge_px: f64,
    /// Let the tibia's metaphysis reach 4 mm above the tray's platform, instead of cutting
    /// it flat under the tray as a knee replacement's resection leaves it (`resected_tibia =
    /// false` of the synthetic settings; pair it with `--guided-px 0`).
    #[arg(long)]
    pub bone_above_tray: bool,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `experiment frames-check`.
pub fn frames_check_cmd(args: FramesCheckArgs) -> Result<()> {
    let bar = super::synth::progress_bar(args.frames as u64, "registering");
    let options = fluorotrack::experiment::frames_check::FramesCheckOptions {
        frames: args.frames,
        tracking: args.tracking,
        robust: args.robust,
        rim_correction: !args.no_rim_correction,
        profile_fit: args.profile_fit,
        guided_px: args.guided_px,
        along_edge_px: args.along_edge_px,
        resected_tibia: !args.bone_above_tray,
    };
    let report = fluorotrack::experiment::frames_check::frames_check(&options, || bar.inc(1))
        .context("frames-check")?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "end to end on {} synthetic frames{} (distortion calibrated from the grid frame: fit {:.3} px RMS), \
         start = previous frame's truth + 2 mm / 2° per axis, {} registration settings ({:?} weights){}; {:.0} ms per frame (median, both components):",
        report.frames,
        if report.resected_tibia {
            ""
        } else {
            " with the tibia's bone reaching above the tray"
        },
        report.distortion_fit_rms_px,
        report.registration,
        report.robust,
        if report.guided_px > 0.0 {
            format!(", contours guided within {} px", report.guided_px)
        } else {
            String::new()
        },
        report.frame_ms.median
    );
    if args.per_frame {
        for r in &report.rows {
            match (&r.error, &r.failure) {
                (Some(e), _) => println!(
                    "  frame {:2} {:<8} {:4} points  RMSD {:.3} mm  error x {:+.3} y {:+.3} z {:+.3} mm, rot {:+.3}° {:+.3}° {:+.3}°",
                    r.frame,
                    r.component,
                    r.points,
                    r.rmsd_mm.unwrap_or(f64::NAN),
                    e[0],
                    e[1],
                    e[2],
                    e[3],
                    e[4],
                    e[5]
                ),
                (None, Some(f)) => println!(
                    "  frame {:2} {:<8} {:4} points  not registered: {f}",
                    r.frame, r.component, r.points
                ),
                (None, None) => {}
            }
        }
    }
    for c in &report.components {
        println!(
            "  {:<8} {} registered, {} failed, {:.0} points/frame: depth RMSE {:.3} mm (bias {:+.3}), \
             in-plane {:.3} mm, rotation RMSE x {:.3}° y {:.3}° z {:.3}°",
            c.component,
            c.registered,
            c.failed,
            c.points_median,
            c.depth_rmse_mm,
            c.depth_bias_mm,
            c.in_plane_rmse_mm,
            c.rotation_rmse_deg[0],
            c.rotation_rmse_deg[1],
            c.rotation_rmse_deg[2]
        );
    }
    Ok(())
}

/// Options of `experiment jtml-frames`.
#[derive(Args)]
pub struct JtmlFramesArgs {
    /// The jtml-kneel1 data directory.
    #[arg(long, default_value = "../shared/data/jtml-kneel1")]
    pub data: PathBuf,
    /// Metal test ratio (the frames carry a display curve: the tray against dark tissue needs
    /// more than the default).
    #[arg(long, default_value_t = 0.8)]
    pub metal_ratio: f64,
    /// Guide the detection by the predictions within this distance (pixels; the default, as
    /// `configs/image_sequence.toml`, which these frames' lab case uses; 0 = off).
    #[arg(long, default_value_t = fluorotrack::contours::detect::DetectorParams::default().guided_px)]
    pub guided_px: f64,
    /// σ of the LoG (pixels; the detector's default when omitted).
    #[arg(long)]
    pub sigma_px: Option<f64>,
    /// Turn the model-based rim correction off (these 8-bit frames carry an unknown display
    /// curve, so the edge model only approximates them; measured: the tibial fits are closer
    /// to the reference with it).
    #[arg(long)]
    pub no_rim_correction: bool,
    /// Locate the contour points by a fit of the predicted edge profile.
    #[arg(long)]
    pub profile_fit: bool,
    /// Attenuation of the femoral material for the rim correction (mm⁻¹).
    #[arg(long)]
    pub femoral_mu_per_mm: Option<f64>,
    /// Attenuation of the tibial material for the rim correction (mm⁻¹).
    #[arg(long)]
    pub tibial_mu_per_mm: Option<f64>,
    /// Robust weights of the registration, as `register` and the tracker use them (measured
    /// on these frames: Huber→Tukey registers all six components within 0.5 mm / 1° of the
    /// reference; plain least squares, `none`, puts frame 0180's tibia 31° off).
    #[arg(long, value_enum, default_value_t = fluorotrack::registration::lm::Robust::HuberThenTukey)]
    pub robust: fluorotrack::registration::lm::Robust,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `experiment jtml-frames`.
pub fn jtml_frames_cmd(args: JtmlFramesArgs) -> Result<()> {
    let d = fluorotrack::contours::detect::DetectorParams::default();
    let params = fluorotrack::contours::detect::DetectorParams {
        metal_ratio: args.metal_ratio,
        guided_px: args.guided_px,
        sigma_px: args.sigma_px.unwrap_or(d.sigma_px),
        rim_correction: !args.no_rim_correction,
        profile_fit: args.profile_fit,
        femoral_mu_per_mm: args.femoral_mu_per_mm.unwrap_or(d.femoral_mu_per_mm),
        tibial_mu_per_mm: args.tibial_mu_per_mm.unwrap_or(d.tibial_mu_per_mm),
        ..d
    };
    let bar = super::synth::progress_bar(3, "frames");
    let mut registration = RegistrationParams::default();
    registration.lm.robust = args.robust;
    let report = fluorotrack::experiment::jtml_frames::jtml_frames(
        &args.data,
        &params,
        &registration,
        || bar.inc(1),
    )
    .with_context(|| format!("jtml-frames on {}", args.data.display()))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{}: contours at the reference poses (LoG σ {} px, metal ratio {}, guided within {} px, rim correction {}{}), registration ({:?} weights) from reference + 2 mm / 2° / 10 mm depth:",
        report.data_dir.display(),
        params.sigma_px,
        params.metal_ratio,
        params.guided_px,
        if params.rim_correction { "on" } else { "off" },
        if params.profile_fit {
            ", profile fit"
        } else {
            ""
        },
        args.robust,
    );
    for r in &report.results {
        let fit = match (&r.difference, &r.failure) {
            (Some(d), _) => format!(
                "in-plane {:.3} mm, depth {:+.2} mm, rot {:+.2}° {:+.2}° {:+.2}°, RMSD {:.3} mm ({} points)",
                r.in_plane_mm.unwrap_or(f64::NAN),
                d[2],
                d[3],
                d[4],
                d[5],
                r.rmsd_mm.unwrap_or(f64::NAN),
                r.fit_points
            ),
            (None, Some(f)) => format!("not registered: {f}"),
            (None, None) => String::new(),
        };
        let mirror = r
            .mirror
            .as_ref()
            .map(|m| format!("; {}", mirror_note(m)))
            .unwrap_or_default();
        println!(
            "  {} {:<8} {:4} points, label boundary within 2 px {:5.1} %, RMSD at the reference {:.3} mm;  {fit}{mirror}",
            r.frame,
            r.component,
            r.points,
            100.0 * r.boundary_found_fraction,
            r.rmsd_at_reference_mm
        );
    }
    Ok(())
}

/// What a user is told of a [`MirrorAmbiguity`].
fn mirror_note(m: &fluorotrack::registration::MirrorAmbiguity) -> String {
    format!(
        "a near-mirror pose {:.1}° away ({:.1} mm) fits about as well (RMSD {:.3} against {:.3} mm): this frame alone cannot tell them apart",
        m.angle_deg, m.centroid_distance_mm, m.rmsd_mm, m.registered_rmsd_mm
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use fluorotrack::contours::detect::{DetectionStats, DetectorParams};

    #[test]
    fn the_metal_ratio_hint_is_given_only_for_an_8_bit_frame_whose_edges_failed_the_metal_test() {
        let params = DetectorParams::default();
        let stats = DetectionStats {
            crossings: 9108,
            outside_band: 7586,
            not_metal: 1190,
            ..Default::default()
        };
        let hint = metal_ratio_hint(true, 8, &params, &stats).unwrap_or_default();
        assert!(
            hint.contains("1190 of the 1522") && hint.contains("--metal-ratio 0.8"),
            "{hint}"
        );
        // Enough points, a 12-bit frame, a ratio already raised, or edges mostly metal: none.
        assert!(metal_ratio_hint(false, 8, &params, &stats).is_none());
        assert!(metal_ratio_hint(true, 12, &params, &stats).is_none());
        let raised = DetectorParams {
            metal_ratio: 0.8,
            ..params
        };
        assert!(metal_ratio_hint(true, 8, &raised, &stats).is_none());
        let metal = DetectionStats {
            not_metal: 300,
            ..stats
        };
        assert!(metal_ratio_hint(true, 8, &params, &metal).is_none());
    }
}
