//! `fluorotrack soak`: the multi-process pipeline on a live synthetic stream for a set time
//! (issue 5, item 10), with frames in / tracked / dropped / lost, capture → pose latency, the
//! resident memory of every process at the start and the end of the stream, and the depth
//! accuracy against the ground truth.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use fluorotrack::evaluate::{EvaluationReport, evaluate_recording};
use fluorotrack::pipeline::messages::StageId;
use fluorotrack::pipeline::session::prepare;
use fluorotrack::pipeline::soak::{
    FrameFigures, RssBook, RssReport, frame_figures, live_capture, vm_rss_kib,
};
use fluorotrack::pipeline::supervisor::{
    Restart, StageLogSink, SupervisorObserver, clean_stale_sessions, runtime_root, supervise_with,
};
use fluorotrack::recording::TrackedRecording;

use super::run::{LIVE_CONFIG, load_config};

/// How often the memory of every process is read during the soak (for the peak).
const SAMPLE_INTERVAL: Duration = Duration::from_secs(2);

/// The warm reference reading is taken this far into the stream (s), or at a tenth of a
/// shorter soak: by then every stage has its per-frame buffers.
const WARMUP_S: f64 = 30.0;

/// `fluorotrack soak`.
#[derive(Args)]
pub struct SoakArgs {
    /// Length of the stream (seconds, counted from when every stage is ready).
    #[arg(long, allow_negative_numbers = true)]
    pub duration: f64,
    /// Frame rate (default: the config's world, 7.5 fps); the trial keeps its span in time.
    #[arg(long, allow_negative_numbers = true)]
    pub fps: Option<f64>,
    /// Run config; its capture must be the synthetic adapter (made live and repeating)
    /// [default: the built-in configs/chair_rise_live.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output recording (default: `$TMPDIR/fluorotrack-soak-PID.mcap`, removed after the
    /// summary unless `--keep`; about 1.5 MB per frame).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Keep the default recording.
    #[arg(long)]
    pub keep: bool,
    /// Replace an existing `--out` file.
    #[arg(long)]
    pub force: bool,
    /// Print one JSON object on stdout instead of the text summary.
    #[arg(long)]
    pub json: bool,
}

/// What the soak prints (`--json`: this object).
#[derive(Serialize)]
struct SoakSummary {
    /// Requested stream length (s).
    duration_s: f64,
    /// From every stage ready to the end of the stream being sent (s).
    streamed_s: f64,
    /// Frame rate of the stream.
    fps: f64,
    /// Ctrl-C / SIGTERM ended the soak before its time.
    ended_early: bool,
    /// The recording, and whether it was kept.
    recording: PathBuf,
    recording_kept: bool,
    #[serde(flatten)]
    frames: FrameFigures,
    /// Refined depth (camera z) RMSE against the ground truth (mm): femoral, tibial.
    depth_rmse_mm: [Option<f64>; 2],
    /// Memory of every stage process and of the supervisor.
    rss: Vec<RssReport>,
    /// Stage restarts the supervisor made.
    restarts: Vec<Restart>,
    /// `fluorotrack evaluate`'s full report (`None`: the recording has no poses).
    evaluation: Option<EvaluationReport>,
}

/// Shared between the supervisor's thread (observer) and the progress thread.
struct Shared {
    book: RssBook<fn(u32) -> Option<u64>>,
    ready_at: Option<Instant>,
    stopping_at: Option<Instant>,
}

fn lock(m: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    // A panic elsewhere leaves the figures readable.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

struct Observer(Arc<Mutex<Shared>>);

impl SupervisorObserver for Observer {
    fn started(&mut self, stage: StageId, pid: u32) {
        let mut s = lock(&self.0);
        s.book.started(stage, pid);
        if s.ready_at.is_some() {
            tracing::warn!("soak: stage {} restarted (pid {pid})", stage.name());
        }
    }

    fn ready(&mut self) {
        let mut s = lock(&self.0);
        s.ready_at = Some(Instant::now());
        s.book.sample_start(0.0);
    }

    fn stopping(&mut self) {
        let mut s = lock(&self.0);
        let now = Instant::now();
        let at = s.ready_at.map_or(0.0, |t| (now - t).as_secs_f64());
        s.stopping_at = Some(now);
        s.book.sample_end(at);
    }

    fn stage_log(&self) -> Option<StageLogSink> {
        Some(super::console::stage_log())
    }
}

fn read_rss(pid: u32) -> Option<u64> {
    vm_rss_kib(pid)
}

/// `fluorotrack soak`.
pub fn soak_cmd(args: SoakArgs) -> Result<()> {
    let (path, _, mut config) = load_config(args.config.as_deref(), &LIVE_CONFIG)?;
    config.capture = live_capture(&config.capture, args.duration, args.fps)
        .with_context(|| format!("soak with {}", path.display()))?;
    let fps = match &config.capture {
        fluorotrack::pipeline::capture::CaptureConfig::Synthetic { world, .. } => world.fps,
        _ => bail!("internal: the soak capture is not synthetic"),
    };
    let (out, default_out) = match &args.out {
        Some(p) => {
            super::run::refuse_existing(p, args.force)?;
            (p.clone(), false)
        }
        None => (
            std::env::temp_dir().join(format!("fluorotrack-soak-{}.mcap", std::process::id())),
            true,
        ),
    };
    // The recording carries the settings the soak actually ran with.
    let config_toml = toml::to_string(&config).context("writing the soak's config as TOML")?;

    let interrupted = Arc::new(AtomicBool::new(false));
    super::console::stop_on_signals(&interrupted)?;
    let root = runtime_root();
    let cleaned = clean_stale_sessions(&root);
    if cleaned > 0 {
        tracing::info!("removed {cleaned} stale session(s) of dead runs");
    }
    let dir = root.join(format!("session-{}-soak", std::process::id()));
    let plan = prepare(&config, &config_toml, &out, &dir).context("preparing the session")?;
    if interrupted.load(Ordering::Relaxed) {
        let _ = std::fs::remove_dir_all(&dir);
        bail!("interrupted before the stream started");
    }
    let exe = std::env::current_exe().context("locating the fluorotrack binary")?;
    tracing::info!(
        "soak {}: {} s of {} → {}",
        plan.id,
        args.duration,
        plan.source,
        out.display()
    );

    let shared = Arc::new(Mutex::new(Shared {
        book: RssBook::new(std::process::id(), read_rss as fn(u32) -> Option<u64>),
        ready_at: None,
        stopping_at: None,
    }));
    let stop = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    let ticker = spawn_ticker(
        args.duration,
        shared.clone(),
        stop.clone(),
        interrupted.clone(),
        done.clone(),
    );
    let result = supervise_with(&plan, &exe, stop, &mut Observer(shared.clone()));
    done.store(true, Ordering::Relaxed);
    let _ = ticker.join();
    let _ = std::fs::remove_dir_all(&dir);
    let report = result.context("running the pipeline")?;
    if !out.exists() {
        bail!("the recorder did not finish {}", out.display());
    }

    let rec = TrackedRecording::open(&out)?;
    let frames = frame_figures(&rec.frames()?);
    drop(rec);
    let evaluation = match evaluate_recording(&out) {
        Ok(e) => Some(e),
        Err(e) => {
            tracing::warn!("no accuracy summary: {e}");
            None
        }
    };
    let depth_rmse_mm = [0, 1].map(|i| {
        evaluation
            .as_ref()
            .and_then(|e| e.components.get(i))
            .and_then(|c| c.refined)
            .map(|r| r.rmse.tz_mm)
    });
    let (rss, streamed_s) = {
        let s = lock(&shared);
        let streamed = match (s.ready_at, s.stopping_at) {
            (Some(a), Some(b)) => (b - a).as_secs_f64(),
            _ => 0.0,
        };
        (s.book.report(), streamed)
    };
    let keep = !default_out || args.keep;
    let summary = SoakSummary {
        duration_s: args.duration,
        streamed_s,
        fps,
        ended_early: interrupted.load(Ordering::Relaxed),
        recording: out.clone(),
        recording_kept: keep,
        frames,
        depth_rmse_mm,
        rss,
        restarts: report.restarts,
        evaluation,
    };
    if !keep {
        std::fs::remove_file(&out).with_context(|| format!("removing {}", out.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", to_text(&summary));
    }
    Ok(())
}

/// The progress bar, the soak's clock (sets `stop` when the time is up or on Ctrl-C) and the
/// periodic memory readings.
fn spawn_ticker(
    duration_s: f64,
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    interrupted: Arc<AtomicBool>,
    done: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let bar = super::console::show(ProgressBar::new((duration_s * 1e3).ceil() as u64));
        bar.set_style(
            ProgressStyle::with_template("{spinner} soak {msg} [{bar:40}] {percent}%")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_message("starting the stages");
        let mut last_sample = Instant::now();
        let mut warm = false;
        let warmup_s = WARMUP_S.min(duration_s / 10.0);
        while !done.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(200));
            let ready_at = lock(&shared).ready_at;
            if interrupted.load(Ordering::Relaxed) && !stop.load(Ordering::Relaxed) {
                bar.set_message("interrupted: ending the stream");
                stop.store(true, Ordering::Relaxed);
            }
            let Some(t0) = ready_at else { continue };
            let elapsed = t0.elapsed().as_secs_f64();
            if !stop.load(Ordering::Relaxed) {
                bar.set_position((elapsed.min(duration_s) * 1e3) as u64);
                bar.set_message(format!("{elapsed:.0} / {duration_s:.0} s"));
                if elapsed >= duration_s {
                    bar.set_message("time is up: ending the stream");
                    stop.store(true, Ordering::Relaxed);
                }
            }
            if !warm && elapsed >= warmup_s {
                warm = true;
                lock(&shared).book.sample_warm(elapsed);
            } else if last_sample.elapsed() >= SAMPLE_INTERVAL {
                last_sample = Instant::now();
                lock(&shared).book.sample(elapsed);
            }
        }
        bar.finish_and_clear();
    })
}

fn mib(kib: u64) -> f64 {
    kib as f64 / 1024.0
}

fn kib(s: Option<fluorotrack::pipeline::soak::RssSample>) -> String {
    s.map_or("n/a".into(), |x| format!("{:.1}", mib(x.rss_kib)))
}

fn pct(g: Option<f64>) -> String {
    g.map_or("n/a".into(), |g| format!("{g:+.1} %"))
}

fn to_text(s: &SoakSummary) -> String {
    use std::fmt::Write;
    let mut t = String::new();
    let f = &s.frames;
    let _ = writeln!(
        t,
        "soak: {:.1} s streamed of {} s requested at {} fps{}",
        s.streamed_s,
        s.duration_s,
        s.fps,
        if s.ended_early {
            " (ended early by a signal)"
        } else {
            ""
        }
    );
    let _ = writeln!(
        t,
        "frames in {} (captured {} + dropped {}), tracked {}, not tracked {}, lost in the pipeline {}{}",
        f.frames_in,
        f.frames_captured,
        f.frames_dropped,
        f.frames_tracked,
        f.frames_not_tracked,
        f.frames_lost,
        if f.lost_frame_indices.is_empty() {
            String::new()
        } else {
            format!(" (frames {:?})", f.lost_frame_indices)
        }
    );
    match &f.latency_ms {
        Some(l) => {
            let _ = writeln!(
                t,
                "latency capture → pose recorded (tracked frames): p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
                l.p50, l.p99, l.max
            );
        }
        None => t.push_str("latency: no tracked frame\n"),
    }
    let depth = |d: Option<f64>| d.map_or("n/a".to_owned(), |v| format!("{v:.3} mm"));
    let _ = writeln!(
        t,
        "refined depth RMSE vs ground truth: femoral {}, tibial {}",
        depth(s.depth_rmse_mm[0]),
        depth(s.depth_rmse_mm[1])
    );
    let _ = writeln!(
        t,
        "{:<22} {:>9} {:>9} {:>9} {:>9} {:>12} {:>9}  pids",
        "RSS (MiB)", "start", "warm", "end", "growth", "after warm", "peak"
    );
    for r in &s.rss {
        let _ = writeln!(
            t,
            "{:<22} {:>9} {:>9} {:>9} {:>9} {:>12} {:>9.1}  {:?}{}",
            r.process,
            kib(r.start),
            kib(r.warm),
            kib(r.end),
            pct(r.growth_pct),
            pct(r.growth_after_warmup_pct),
            mib(r.peak_kib),
            r.pids,
            if r.restarts > 0 {
                format!(" ({} restart(s))", r.restarts)
            } else {
                String::new()
            }
        );
    }
    for r in &s.restarts {
        let _ = writeln!(
            t,
            "restart: {} at {:.1} s ({}), running again after {:.0} ms",
            r.stage, r.at_s, r.exit, r.restart_ms
        );
    }
    let _ = writeln!(
        t,
        "recording: {}{}",
        s.recording.display(),
        if s.recording_kept {
            ""
        } else {
            " (removed; --keep or --out to keep it)"
        }
    );
    t
}
