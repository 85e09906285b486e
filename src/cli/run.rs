//! `fluorotrack run`, `stage`, `replay`: the streaming tracker from the command line.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::ProgressBar;

use fluorotrack::evaluate::evaluate_recording;
use fluorotrack::pipeline::capture::{CaptureConfig, Pacing};
use fluorotrack::pipeline::messages::{ProgressHeader, StageId, monotonic_ns};
use fluorotrack::pipeline::session::{
    DistortionSource, PipelineConfig, SessionPlan, prepare, run_in_process_with, run_stage_process,
};
use fluorotrack::pipeline::supervisor::{
    StageLogSink, SupervisorObserver, clean_stale_sessions, runtime_root, supervise_with,
};
use fluorotrack::recording::track::{ResponseOrigin, TrackedRecording};
use fluorotrack::recording::{SessionReader, names, topics};

/// A repository config built into the binary: what `run`, `soak`, `replay` and `track` take
/// without `--config`, so they behave the same from any directory (an installed binary, a
/// shell outside the checkout). Editing the file in `configs/` changes it at the next build.
pub struct BuiltInConfig {
    /// The file it was built from (for messages).
    pub name: &'static str,
    /// Its text.
    pub text: &'static str,
}

/// The synthetic default: the live chair rise.
pub const LIVE_CONFIG: BuiltInConfig = BuiltInConfig {
    name: "configs/chair_rise_live.toml",
    text: include_str!("../../configs/chair_rise_live.toml"),
};

/// The replay default (tracking settings; the capture is the input recording).
pub const REPLAY_CONFIG: BuiltInConfig = BuiltInConfig {
    name: "configs/replay.toml",
    text: include_str!("../../configs/replay.toml"),
};

/// The image-sequence default of `track`.
pub const IMAGE_SEQUENCE_CONFIG: BuiltInConfig = BuiltInConfig {
    name: "configs/image_sequence.toml",
    text: include_str!("../../configs/image_sequence.toml"),
};

/// The config file `given`, else the built-in `default`, parsed and checked: where it came
/// from (for messages), its text (recorded with the session) and the config.
pub fn load_config(
    given: Option<&Path>,
    default: &BuiltInConfig,
) -> Result<(PathBuf, String, PipelineConfig)> {
    let (path, text) = match given {
        Some(path) => (
            path.to_path_buf(),
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
        ),
        None => (
            PathBuf::from(format!("built-in {}", default.name)),
            default.text.to_owned(),
        ),
    };
    let config = PipelineConfig::parse(&text, &path)?;
    Ok((path, text, config))
}

/// `fluorotrack run`.
#[derive(Args)]
pub struct RunArgs {
    /// Run config (TOML) [default: the built-in configs/chair_rise_live.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output recording (default: the config's `recording.out`, else `session.mcap`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run every stage as a thread over crossbeam channels instead of processes over iceoryx2.
    #[arg(long)]
    pub in_process: bool,
    /// Replace an existing output file.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `fluorotrack replay`.
#[derive(Args)]
pub struct ReplayArgs {
    /// Recording to re-track (frames on `/fluoro/raw`).
    pub input: PathBuf,
    /// Output recording.
    #[arg(long)]
    pub out: PathBuf,
    /// Run config for the tracking settings (its capture section is replaced by the input)
    /// [default: the settings a tracked recording records, else the built-in
    /// configs/replay.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Reproduce the recorded frame intervals instead of running as fast as possible.
    #[arg(long)]
    pub paced: bool,
    /// Threads instead of processes.
    #[arg(long)]
    pub in_process: bool,
    /// Replace an existing output file.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `fluorotrack stage NAME --session DIR` (started by the supervisor).
#[derive(Args)]
pub struct StageArgs {
    /// Stage name: capture, correction, contours, registration-femoral, registration-tibial,
    /// depth-femoral, depth-tibial, recorder.
    pub name: String,
    /// Session directory written by the supervisor.
    #[arg(long)]
    pub session: PathBuf,
    /// A restart mid-session: the recorder salvages the file of the recorder that died, the
    /// contour stage waits for the last poses before its first frame.
    #[arg(long)]
    pub resume: bool,
}

pub(super) fn refuse_existing(out: &Path, force: bool) -> Result<()> {
    if out.is_dir() {
        bail!(
            "{} is a directory; name the recording file itself (e.g. {}/session.mcap)",
            out.display(),
            out.display()
        );
    }
    if out.exists() && !force {
        bail!("{} exists; pass --force to replace it", out.display());
    }
    // Another run writing the same file leaves its temporary `.NAME.partial-PID`.
    if let (Some(dir), Some(name)) = (out.parent(), out.file_name()) {
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        let prefix = format!(".{}.partial-", name.to_string_lossy());
        if let Ok(entries) = std::fs::read_dir(dir) {
            for e in entries.flatten() {
                let n = e.file_name().to_string_lossy().into_owned();
                if let Some(pid) = n.strip_prefix(&prefix).and_then(|p| p.parse::<i32>().ok()) {
                    // SAFETY: signal 0 only checks that the process exists.
                    if unsafe { libc::kill(pid, 0) } == 0 {
                        bail!(
                            "{} is being written by another run (process {pid}); choose another --out",
                            out.display()
                        );
                    }
                }
            }
        }
    }
    Ok(())
}

fn run_session(
    config: &PipelineConfig,
    config_toml: &str,
    out: &Path,
    in_process: bool,
    json: bool,
) -> Result<()> {
    let root = runtime_root();
    let cleaned = clean_stale_sessions(&root);
    if cleaned > 0 {
        tracing::info!("removed {cleaned} stale session(s) of dead runs");
    }
    let dir = root.join(format!("session-{}-{}", std::process::id(), out_stem(out)));
    let plan = prepare(config, config_toml, out, &dir).context("preparing the session")?;
    let stop = Arc::new(AtomicBool::new(false));
    super::console::stop_on_signals(&stop)?;
    tracing::info!(
        "session {}: {} → {} ({})",
        plan.id,
        plan.source,
        out.display(),
        if in_process { "threads" } else { "processes" }
    );
    let mut progress = RunProgress::new(plan.frame_count, "tracking");
    let result = if in_process {
        run_in_process_with(&plan, stop, &mut progress).map(|s| serde_json::json!({ "session": s }))
    } else {
        let exe = std::env::current_exe().context("locating the fluorotrack binary")?;
        supervise_with(&plan, &exe, stop, &mut progress)
            .map(|r| serde_json::json!({ "supervisor": r }))
    };
    let ended_ns = progress.finish();
    let _ = std::fs::remove_dir_all(&dir);
    let mut summary = result.context("running the pipeline")?;
    if !out.is_file() {
        bail!("the recorder did not finish {}", out.display());
    }
    let recorded = TrackedRecording::open(out).map_or(0, |r| r.message_count(topics::DIAGNOSTICS));
    if let Some(t) = progress.throughput(recorded, ended_ns) {
        if json {
            summary["throughput"] = serde_json::to_value(t)?;
        } else {
            println!("{}", t.line());
        }
    }
    match evaluate_recording(out) {
        Ok(report) => {
            if json {
                summary["evaluation"] = serde_json::to_value(&report)?;
            } else {
                println!("{}", report.to_table());
            }
        }
        Err(e) => tracing::warn!("no accuracy summary: {e}"),
    }
    // With --json stdout holds the one JSON object, so a consumer can parse it whole.
    if json {
        summary["recording"] = serde_json::json!(out);
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("recording: {}", out.display());
    }
    Ok(())
}

/// Frames through the whole pipeline per second, as `run` and `replay` report them.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Throughput {
    /// Frames in the finished recording.
    pub frames: u64,
    /// From every stage ready (threads: every stage built, its models and maps loaded) to
    /// the finished recording, without preparing the session before or the evaluation after.
    pub seconds: f64,
    /// `frames / seconds`.
    pub fps: f64,
    /// From every stage ready to the first frame recorded: the first frame's cold fit, which
    /// the frames behind it wait for.
    pub first_frame_s: Option<f64>,
    /// From the first frame recorded to the last: the rate the pipeline keeps once it runs.
    pub streaming_fps: Option<f64>,
}

impl Throughput {
    /// The one-line summary.
    pub fn line(&self) -> String {
        let mut s = format!(
            "pipeline: {} frames in {:.2} s from the stages' readiness to the finished recording ({:.1} frames/s)",
            self.frames, self.seconds, self.fps
        );
        if let (Some(first), Some(fps)) = (self.first_frame_s, self.streaming_fps) {
            s += &format!(
                "; the first frame recorded after {first:.2} s, then {fps:.1} frames/s to the last"
            );
        }
        s
    }
}

/// What `run`, `replay` and `track` show while the pipeline runs: a bar of the frames
/// recorded (of the source's length, when it knows it), with the tracked and lost counts,
/// driven by the recorder's progress messages; and the times [`Throughput`] needs, on the
/// clock the recorder stamps its messages with ([`monotonic_ns`]).
pub struct RunProgress {
    bar: ProgressBar,
    what: String,
    ready_ns: Option<u64>,
    /// When the first and the latest frame were recorded, with the frames recorded then.
    first: Option<(u64, u64)>,
    last: Option<(u64, u64)>,
}

impl RunProgress {
    /// A bar of `frame_count` frames (a counter without a length when `None`), labelled
    /// `what`. It draws only where stderr is a terminal.
    pub fn new(frame_count: Option<u64>, what: &str) -> Self {
        let bar = match frame_count {
            Some(n) => super::synth::progress_bar(n, what),
            None => {
                let bar = super::console::show(ProgressBar::new_spinner());
                bar.set_message(what.to_owned());
                bar
            }
        };
        bar.enable_steady_tick(Duration::from_millis(200));
        Self {
            bar,
            what: what.to_owned(),
            ready_ns: None,
            first: None,
            last: None,
        }
    }

    /// Clears the bar (the summary follows on stdout) and notes the end of the run.
    pub fn finish(&mut self) -> u64 {
        self.bar.finish_and_clear();
        monotonic_ns()
    }

    /// The figures of a run that ended at `ended_ns` with `recorded` frames in its file.
    pub fn throughput(&self, recorded: u64, ended_ns: u64) -> Option<Throughput> {
        let ready = self.ready_ns?;
        let s = |from: u64, to: u64| to.saturating_sub(from) as f64 * 1e-9;
        let seconds = s(ready, ended_ns);
        if seconds <= 0.0 {
            return None;
        }
        let streaming_fps = match (self.first, self.last) {
            (Some((t0, n0)), Some((t1, n1))) if n1 > n0 && t1 > t0 => {
                Some((n1 - n0) as f64 / s(t0, t1))
            }
            _ => None,
        };
        Some(Throughput {
            frames: recorded,
            seconds,
            fps: recorded as f64 / seconds,
            first_frame_s: self.first.map(|(t, _)| s(ready, t)),
            streaming_fps,
        })
    }
}

impl SupervisorObserver for RunProgress {
    fn ready(&mut self) {
        self.ready_ns.get_or_insert_with(monotonic_ns);
    }

    fn progress(&mut self, p: &ProgressHeader) {
        if p.finished != 0 {
            return;
        }
        let at = (p.recorded_mono_ns, p.frames_recorded);
        self.first.get_or_insert(at);
        self.last = Some(at);
        self.bar.set_position(p.frames_recorded);
        self.bar.set_message(format!(
            "{} ({} tracked, {} lost)",
            self.what, p.frames_tracked, p.frames_lost
        ));
    }

    fn stage_log(&self) -> Option<StageLogSink> {
        Some(super::console::stage_log())
    }
}

pub(super) fn out_stem(out: &Path) -> String {
    out.file_stem()
        .map(|s| {
            s.to_string_lossy()
                .chars()
                .filter(|c| c.is_ascii_alphanumeric())
                .collect()
        })
        .unwrap_or_default()
}

/// `fluorotrack run`.
pub fn run_cmd(args: RunArgs) -> Result<()> {
    let (_, text, config) = load_config(args.config.as_deref(), &LIVE_CONFIG)?;
    let out = args
        .out
        .clone()
        .or_else(|| config.recording.out.clone())
        .unwrap_or_else(|| PathBuf::from("session.mcap"));
    refuse_existing(&out, args.force)?;
    run_session(&config, &text, &out, args.in_process, args.json)
}

/// `fluorotrack replay`.
pub fn replay_cmd(args: ReplayArgs) -> Result<()> {
    let (_, mut text, mut config) = load_config(args.config.as_deref(), &REPLAY_CONFIG)?;
    let recorded = match args.config {
        Some(_) => None,
        None => recorded_settings(&args.input, &config)?,
    };
    let replaying = recorded.is_some();
    if let Some(recorded) = recorded {
        config = recorded;
    }
    config.capture = CaptureConfig::Mcap {
        path: args.input.clone(),
        topic: fluorotrack::recording::topics::RAW_FRAMES.to_owned(),
        pacing: if args.paced {
            Pacing::Recorded
        } else {
            Pacing::Asap
        },
    };
    if replaying {
        text = toml::to_string(&config).context("serialising the recorded settings")?;
    }
    refuse_existing(&args.out, args.force)?;
    run_session(&config, &text, &args.out, args.in_process, args.json)
}

/// The settings a tracked recording was tracked with (its `config/run.toml`), for a replay
/// without `--config` to re-track it as it ran rather than with the synthetic chair rise's
/// detector settings (a lab's frames need their own). The distortion is corrected as
/// recorded and the replay waits for every frame as `replay_defaults` does. `None` for a
/// recording without one (a `synth` recording) or with one this version cannot read (said),
/// unless its config gave the camera response: the built-in settings with that response
/// then, since nothing else knows the camera.
fn recorded_settings(
    input: &Path,
    replay_defaults: &PipelineConfig,
) -> Result<Option<PipelineConfig>> {
    let reader = SessionReader::open(input)?;
    let source = input.join(names::CONFIG_ATTACHMENT);
    let parsed = match reader.attachment(names::CONFIG_ATTACHMENT)? {
        None => None,
        Some(bytes) => match String::from_utf8(bytes)
            .map_err(|_| format!("{}: not UTF-8 text", source.display()))
            .and_then(|text| PipelineConfig::parse(&text, &source).map_err(|e| e.to_string()))
        {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!(
                    "{e}: replaying with the built-in {} instead",
                    REPLAY_CONFIG.name
                );
                None
            }
        },
    };
    let Some(mut config) = parsed else {
        let recorded = fluorotrack::recording::track::recorded_response(&reader)?;
        let Some(r) = recorded.filter(|r| r.origin == ResponseOrigin::Config) else {
            return Ok(None);
        };
        tracing::info!(
            "{}: replaying with the built-in {} and the camera response ({} {}) the recording's config gave",
            input.display(),
            REPLAY_CONFIG.name,
            r.gamma,
            r.offset_dn
        );
        let mut config = replay_defaults.clone();
        config.detector.response_gamma = r.gamma;
        config.detector.offset_dn = r.offset_dn;
        return Ok(Some(config));
    };
    // Without a bead-grid frame (a tracked recording keeps none), "grid" is the recorded
    // correction: a calibration file of the original session may be gone.
    config.distortion = DistortionSource::Grid;
    // Start-pose files named relative to the original session's directory may be gone or,
    // from here, be other files: the recording's own first tracked poses stand in for them.
    for (name, jts) in [
        ("femoral_jts", &mut config.initial.femoral_jts),
        ("tibial_jts", &mut config.initial.tibial_jts),
    ] {
        if let Some(p) = jts.take() {
            tracing::warn!(
                "{}: [initial] {name} = {} not used: the replay starts from the recording's own poses",
                source.display(),
                p.display()
            );
        }
    }
    let waits = &replay_defaults.tracking;
    config.tracking.result_timeout_ms = waits.result_timeout_ms;
    config.tracking.stall_timeout_ms = waits.stall_timeout_ms;
    tracing::info!("replaying with the settings {} records", source.display());
    Ok(Some(config))
}

/// `fluorotrack stage`.
pub fn stage_cmd(args: StageArgs) -> Result<()> {
    // A stage's stderr is a pipe to its supervisor's log. Should the supervisor die, the
    // stage's next log line must not kill it with SIGPIPE (the binary's default, set in
    // `main`): it has a stream to end and, for the recorder, a file to finish.
    // SAFETY: setting a signal's disposition; nothing in this process handles SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_IGN);
    }
    let stage = StageId::from_name(&args.name).with_context(|| {
        format!(
            "unknown stage {:?} (one of: {})",
            args.name,
            StageId::ALL.map(|s| s.name()).join(", ")
        )
    })?;
    let _ = SessionPlan::load(&args.session)?;
    run_stage_process(stage, &args.session, args.resume)
        .with_context(|| format!("stage {}", stage.name()))
}
