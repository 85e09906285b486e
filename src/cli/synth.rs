//! `fluorotrack synth` (synthetic sessions) and `fluorotrack experiment render-check`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use fluorotrack::experiment::render_check;
use fluorotrack::synthetic::export::{self, ImageFormat};
use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};

/// A progress bar on stderr in the style the other long commands use, below the log lines
/// ([`super::console`]).
pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = super::console::show(ProgressBar::new(len));
    if let Ok(style) =
        ProgressStyle::with_template("{msg} {bar:40} {pos}/{len} [{elapsed_precise} / ~{eta}]")
    {
        bar.set_style(style);
    }
    bar.set_message(what.to_string());
    bar
}

/// Options of `experiment render-check`.
#[derive(Args)]
pub struct RenderCheckArgs {
    /// Trial frames to render for timing (default: the 29-frame chair rise).
    #[arg(long, default_value_t = 29)]
    pub frames: usize,
    /// Compare boundaries on every k-th frame.
    #[arg(long, default_value_t = 4)]
    pub compare_every: usize,
    /// Samples per pixel side of the renderer.
    #[arg(long, default_value_t = 4)]
    pub supersample: u32,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `experiment render-check`.
pub fn render_check_cmd(args: RenderCheckArgs) -> Result<()> {
    let mut settings = SynthSettings {
        frames: args.frames,
        ..SynthSettings::default()
    };
    settings.xray.supersample = args.supersample;
    let bar = progress_bar(args.frames as u64, "rendering");
    let report = render_check::render_check(&settings, args.compare_every, || bar.inc(1))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "render time, {}×{} frame with both implants, anatomy, blur, distortion and noise, one thread \
         ({} frames): median {:.1} ms, p90 {:.1} ms, max {:.1} ms",
        report.width_px,
        report.height_px,
        report.frames_timed,
        report.render_ms.median,
        report.render_ms.p90,
        report.render_ms.max
    );
    println!(
        "silhouette boundary vs the registration core's exact silhouette ({} frames, {}×{} samples per pixel):",
        report.frames_compared, report.supersample, report.supersample
    );
    for b in &report.boundary {
        println!(
            "  {:<18} {:>6} points  geometric RMS {:.4} px (max {:.3})  image edge RMS {:.4} px ({} unbracketed)",
            b.component,
            b.points,
            b.rms_px,
            b.max_px,
            b.image_edge_rms_px,
            b.image_edge_unbracketed
        );
    }
    Ok(())
}

/// On or off (for `--distortion`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Switch {
    /// Enabled.
    On,
    /// Disabled.
    Off,
}

fn positive_fps(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of frames per second"))?;
    if v.is_finite() && (fluorotrack::synthetic::world::MIN_FPS..=1000.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "{s} frames/s is not a usable frame rate: it must be 0.01 to 1000"
        ))
    }
}

fn positive_dose(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of quanta per pixel"))?;
    if v.is_finite() && (1.0..=1e7).contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "a dose of {s} quanta per pixel is out of range: it must be 1 to 10^7"
        ))
    }
}

/// Options of `synth`.
#[derive(Args)]
pub struct SynthArgs {
    /// Write an MCAP recording here (`.mcap`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the same session as an image-sequence directory (16-bit frames, JT_INTCALIB,
    /// JT_EULER_312 ground truth, phantom frames and truth).
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Image format of `--images`.
    #[arg(long, value_enum, default_value_t = ImageFormat::Tiff)]
    pub image_format: ImageFormat,
    /// Write a preview of one frame (8-bit PNG) and its ground-truth overlay into this
    /// directory.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Frame shown by `--preview` (default: the middle one).
    #[arg(long)]
    pub preview_frame: Option<usize>,
    /// Session settings (TOML, the `SynthSettings` fields); options below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Trial frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Frame rate (frames/s).
    #[arg(long, value_parser = positive_fps, allow_negative_numbers = true)]
    pub fps: Option<f64>,
    /// Seed of noise and jitter.
    #[arg(long)]
    pub seed: Option<u64>,
    /// X-ray quanta per pixel in the open field.
    #[arg(long, value_parser = positive_dose, allow_negative_numbers = true)]
    pub dose: Option<f64>,
    /// Image-intensifier distortion.
    #[arg(long, value_enum)]
    pub distortion: Option<Switch>,
    /// Strength of the distortion (1 = a typical 9-inch intensifier).
    #[arg(long)]
    pub distortion_strength: Option<f64>,
    /// Leave out bone and soft tissue (implants on an open field).
    #[arg(long)]
    pub no_anatomy: bool,
    /// Replace existing outputs.
    #[arg(long)]
    pub force: bool,
}

/// The settings `synth` runs with: defaults, then `--config`, then the options.
pub fn synth_settings(args: &SynthArgs) -> Result<SynthSettings> {
    let mut s = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read the session settings {}", p.display()))?;
            toml::from_str::<SynthSettings>(&text)
                .with_context(|| format!("{}: not a valid session settings file", p.display()))?
        }
        None => SynthSettings::default(),
    };
    if let Some(n) = args.frames {
        s.frames = n;
    }
    if let Some(f) = args.fps {
        s.fps = f;
    }
    if let Some(seed) = args.seed {
        s.seed = seed;
    }
    if let Some(d) = args.dose {
        s.xray.dose_quanta = d;
    }
    if let Some(d) = args.distortion {
        s.distortion = d == Switch::On;
    }
    if let Some(k) = args.distortion_strength {
        s.distortion_strength = k;
    }
    if args.no_anatomy {
        s.anatomy = false;
    }
    Ok(s)
}

/// Runs `synth`.
pub fn synth_cmd(args: SynthArgs) -> Result<()> {
    if args.out.is_none() && args.images.is_none() && args.preview.is_none() {
        bail!("nothing to write: give --out FILE.mcap, --images DIR and/or --preview DIR");
    }
    let settings = synth_settings(&args)?;
    let mut world = SyntheticWorld::new(settings).context("cannot set up the synthetic session")?;
    let frames = world.truth().len();
    if let Some(path) = &args.out {
        let t0 = Instant::now();
        let bar = progress_bar(frames as u64, "recording");
        let written = export::write_recording(&mut world, path, args.force, || bar.inc(1))
            .with_context(|| format!("cannot write the recording {}", path.display()))?;
        bar.finish_and_clear();
        let bytes = std::fs::metadata(&written).map(|m| m.len()).unwrap_or(0);
        println!(
            "{}: {frames} frames at {} frames/s, 2 calibration frames, ground truth, metadata; \
             {:.1} MB in {:.1} s",
            written.display(),
            world.settings().fps,
            bytes as f64 / 1e6,
            t0.elapsed().as_secs_f64()
        );
    }
    if let Some(dir) = &args.images {
        let t0 = Instant::now();
        let bar = progress_bar(frames as u64, "images");
        export::write_image_sequence(&mut world, dir, args.image_format, args.force, || {
            bar.inc(1)
        })
        .with_context(|| format!("cannot write the image sequence {}", dir.display()))?;
        bar.finish_and_clear();
        println!(
            "{}: {frames} frames ({}), calibration.txt, fem.jts, tib.jts, phantoms; {:.1} s",
            dir.display(),
            args.image_format.extension(),
            t0.elapsed().as_secs_f64()
        );
    }
    if let Some(dir) = &args.preview {
        let k = args.preview_frame.unwrap_or(frames / 2);
        if k >= frames {
            bail!(
                "--preview-frame {k}: the session has frames 0 to {}",
                frames - 1
            );
        }
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let frame = world.render_frame(k)?;
        // Noisy 1024² PNGs are ~1 MB each: the whole frame at half size, the overlay as a
        // full-resolution crop around the knee.
        let plain = dir.join(format!("synthetic_frame_{k:02}.png"));
        export::save_png_atomically(
            &image::imageops::resize(
                &frame.to_display8(),
                frame.width / 2,
                frame.height / 2,
                image::imageops::FilterType::Triangle,
            ),
            &plain,
        )?;
        let overlay = dir.join(format!("synthetic_frame_{k:02}_truth.png"));
        let full = export::truth_overlay(&world, k, &frame)?;
        let [bx0, by0, bx1, by1] = export::implants_box_px(&world, k);
        let (cx, cy) = (0.5 * (bx0 + bx1), 0.5 * (by0 + by1));
        let side = ((bx1 - bx0).max(by1 - by0) + 48.0).clamp(256.0, 1024.0) as u32;
        let side = side.min(frame.width).min(frame.height);
        let x0 = (cx as i64 - side as i64 / 2).clamp(0, (frame.width - side) as i64) as u32;
        let y0 = (cy as i64 - side as i64 / 2).clamp(0, (frame.height - side) as i64) as u32;
        export::save_png_atomically(
            &image::imageops::crop_imm(&full, x0, y0, side, side).to_image(),
            &overlay,
        )?;
        let [grid, _] = world.phantoms();
        let grid_png = dir.join("synthetic_bead_grid.png");
        let grid_frame = world.render_phantom(&grid, 0)?;
        export::save_png_atomically(
            &image::imageops::resize(
                &grid_frame.to_display8(),
                grid_frame.width / 2,
                grid_frame.height / 2,
                image::imageops::FilterType::Triangle,
            ),
            &grid_png,
        )?;
        println!(
            "{}, {}, {}",
            plain.display(),
            overlay.display(),
            grid_png.display()
        );
    }
    Ok(())
}

/// Options of `inspect`.
#[derive(Args)]
pub struct InspectArgs {
    /// The MCAP recording.
    pub file: PathBuf,
    /// Topic whose `foxglove.RawImage` frames to decode and summarise.
    #[arg(long, default_value = fluorotrack::recording::topics::RAW_FRAMES)]
    pub frames_topic: String,
}

/// Runs `inspect`: what a recording holds, and whether every frame decodes.
pub fn inspect_cmd(args: InspectArgs) -> Result<()> {
    use fluorotrack::recording::RecordedSession;
    let session = RecordedSession::open(&args.file, &args.frames_topic)?;
    let reader = session.reader();
    println!("{}", args.file.display());
    println!("topics:");
    for t in reader.topics() {
        println!(
            "  {:<32} {:<24} {:>6} messages",
            t.topic, t.schema_name, t.message_count
        );
    }
    let metadata = reader.metadata()?;
    if !metadata.is_empty() {
        println!("metadata:");
        for (name, entries) in &metadata {
            let kv: Vec<String> = entries.iter().map(|(k, v)| format!("{k}={v}")).collect();
            println!("  {name}: {}", kv.join(" "));
        }
    }
    let attachments = reader.attachments();
    if !attachments.is_empty() {
        println!("attachments:");
        for a in &attachments {
            println!(
                "  {:<36} {:<18} {:>9} bytes",
                a.name, a.media_type, a.size_bytes
            );
        }
    }
    let bar = progress_bar(session.frame_count(), "decoding");
    let (mut good, mut bad) = (0usize, 0usize);
    let (mut lo, mut hi) = (u16::MAX, 0u16);
    let mut span_ns: Option<(u64, u64)> = None;
    for item in session.frames()? {
        match item {
            Ok(f) => {
                good += 1;
                lo = lo.min(f.frame.pixels.iter().copied().min().unwrap_or(lo));
                hi = hi.max(f.frame.pixels.iter().copied().max().unwrap_or(hi));
                let t = f.log_time_ns;
                span_ns = Some(span_ns.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
            }
            Err(e) => {
                bad += 1;
                bar.suspend(|| eprintln!("skipped: {e}"));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let seconds = span_ns.map_or(0.0, |(a, b)| (b - a) as f64 / 1e9);
    println!(
        "{}: {good} frames decoded over {seconds:.3} s, {bad} skipped; sample values {lo}–{hi}",
        args.frames_topic
    );
    if let Some(c) = session.calibration()? {
        println!(
            "calibration: principal distance {} mm, offsets ({}, {}) mm, pitch {} mm, {}×{} px",
            c.principal_distance_mm,
            c.principal_offset_x_mm,
            c.principal_offset_y_mm,
            c.pixel_pitch_mm,
            c.width_px,
            c.height_px
        );
    }
    if bad > 0 {
        bail!(
            "{bad} frame(s) on {} could not be decoded",
            args.frames_topic
        );
    }
    Ok(())
}
