//! The soak test (`fluorotrack soak`, issue 5 item 10): the multi-process pipeline on a live
//! synthetic stream for a set time, with the figures that show whether it can run for hours —
//! frames in, tracked, dropped and lost, capture → pose latency, and the resident memory of
//! every stage process at the start and at the end of the stream.
//!
//! The CLI drives [`supervise_with`](super::supervisor::supervise_with); this module holds
//! what can be tested without processes: the live capture config, `/proc/PID/status`
//! parsing, the memory book and the frame figures of a recording.

use std::collections::BTreeMap;

use serde::Serialize;

use super::capture::CaptureConfig;
use super::messages::StageId;
use super::session::latency_summary;
use crate::recording::track::RecordedFrame;
use crate::synthetic::world::MIN_FPS;

/// How much longer than the soak the synthetic source may run (s). The soak ends the stream
/// itself when its time is up (like Ctrl-C); this bound only keeps a soak whose supervisor
/// never got to stop it from streaming forever.
pub const SOURCE_SLACK_S: f64 = 30.0;

/// Why a soak cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    /// `--duration` or `--fps` out of range.
    #[error("{name} = {value}: {why}")]
    Argument {
        /// The argument.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What is wrong.
        why: &'static str,
    },
    /// The config's capture is not the synthetic adapter.
    #[error(
        "the soak runs on the synthetic adapter, the config's capture is `{adapter}` (use configs/chair_rise_live.toml or another `adapter = \"synthetic\"` config)"
    )]
    NotSynthetic {
        /// The config's adapter.
        adapter: &'static str,
    },
}

/// The capture section of a soak: `capture` (which must be the synthetic adapter) paced live
/// for `duration_s` (+ [`SOURCE_SLACK_S`]; the trial repeats), at `fps` if given. A new frame
/// rate keeps the trial's span in time — the trial's frame count scales with it — so the knee
/// moves as fast as at the configured rate and only the sampling changes.
pub fn live_capture(
    capture: &CaptureConfig,
    duration_s: f64,
    fps: Option<f64>,
) -> Result<CaptureConfig, SoakError> {
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err(SoakError::Argument {
            name: "--duration",
            value: duration_s,
            why: "must be a positive number of seconds",
        });
    }
    let CaptureConfig::Synthetic { world, .. } = capture else {
        return Err(SoakError::NotSynthetic {
            adapter: adapter_name(capture),
        });
    };
    let mut world = world.clone();
    if let Some(f) = fps {
        if !(f.is_finite() && (MIN_FPS..=1000.0).contains(&f)) {
            return Err(SoakError::Argument {
                name: "--fps",
                value: f,
                why: "must be 0.01 to 1000 frames/s",
            });
        }
        let span_frames = world.frames as f64 * f / world.fps;
        world.frames = (span_frames.round() as usize).max(2);
        world.fps = f;
    }
    Ok(CaptureConfig::Synthetic {
        world,
        frames: None,
        duration_s: Some(duration_s + SOURCE_SLACK_S),
        paced: true,
    })
}

fn adapter_name(c: &CaptureConfig) -> &'static str {
    match c {
        CaptureConfig::Synthetic { .. } => "synthetic",
        CaptureConfig::Images { .. } => "images",
        CaptureConfig::Mcap { .. } => "mcap",
        CaptureConfig::Watch { .. } => "watch",
    }
}

/// `VmRSS` (KiB) of a `/proc/PID/status` text.
pub fn parse_vm_rss_kib(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

/// Resident memory of process `pid` (KiB); `None` if it is gone (or not Linux).
pub fn vm_rss_kib(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    parse_vm_rss_kib(&text)
}

/// One memory reading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RssSample {
    /// The process.
    pub pid: u32,
    /// `VmRSS` (KiB).
    pub rss_kib: u64,
    /// Seconds since the stream started (the stages were ready).
    pub at_s: f64,
}

#[derive(Debug, Clone, Default)]
struct ProcessRss {
    pids: Vec<u32>,
    start: Option<RssSample>,
    warm: Option<RssSample>,
    end: Option<RssSample>,
    peak_kib: u64,
}

/// The memory of the supervised processes over a soak: per stage its pids in start order, the
/// first reading once the stream flows, the last one before the stream's end is sent, and the
/// peak of the readings in between (not of the drain after the end). `read` maps a pid to its `VmRSS` (KiB).
pub struct RssBook<R: Fn(u32) -> Option<u64>> {
    read: R,
    stages: BTreeMap<StageId, ProcessRss>,
    supervisor: (u32, ProcessRss),
    frozen: bool,
}

/// One process's memory over the soak, as reported.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RssReport {
    /// Stage name (or `supervisor`).
    pub process: String,
    /// Pids in start order (more than one: the stage was restarted).
    pub pids: Vec<u32>,
    /// Restarts during the session.
    pub restarts: usize,
    /// First reading after the stream started.
    pub start: Option<RssSample>,
    /// First reading after the warm-up (buffers of the first frames allocated).
    pub warm: Option<RssSample>,
    /// Last reading before the end of the stream was sent.
    pub end: Option<RssSample>,
    /// Largest reading.
    pub peak_kib: u64,
    /// `end / start − 1` in %, when both are readings of one process (`None` across a
    /// restart: a new process starts small).
    pub growth_pct: Option<f64>,
    /// `end / warm − 1` in %: the growth once the first frames' buffers exist, the figure
    /// that shows a leak (`None` across a restart or without a warm reading).
    pub growth_after_warmup_pct: Option<f64>,
}

impl<R: Fn(u32) -> Option<u64>> RssBook<R> {
    /// A book for a supervisor process `supervisor_pid`.
    pub fn new(supervisor_pid: u32, read: R) -> Self {
        Self {
            read,
            stages: BTreeMap::new(),
            supervisor: (supervisor_pid, ProcessRss::default()),
            frozen: false,
        }
    }

    /// A stage process started (first start or restart).
    pub fn started(&mut self, stage: StageId, pid: u32) {
        self.stages.entry(stage).or_default().pids.push(pid);
    }

    fn each(&mut self, at_s: f64, f: impl Fn(&mut ProcessRss, RssSample)) {
        let read = &self.read;
        let sample = |p: &mut ProcessRss, pid: u32| {
            if let Some(rss_kib) = read(pid) {
                p.peak_kib = p.peak_kib.max(rss_kib);
                f(p, RssSample { pid, rss_kib, at_s });
            }
        };
        for p in self.stages.values_mut() {
            if let Some(&pid) = p.pids.last() {
                sample(p, pid);
            }
        }
        let (pid, p) = &mut self.supervisor;
        sample(p, *pid);
    }

    /// The stream has started: the first reading of every process.
    pub fn sample_start(&mut self, at_s: f64) {
        self.each(at_s, |p, s| {
            p.start.get_or_insert(s);
            p.end = Some(s);
        });
    }

    /// A periodic reading (peak, latest end); nothing after [`Self::sample_end`]. A stage
    /// first started after the stream started gets its first reading here.
    pub fn sample(&mut self, at_s: f64) {
        if self.frozen {
            return;
        }
        self.each(at_s, |p, s| {
            p.start.get_or_insert(s);
            p.end = Some(s);
        });
    }

    /// The warm-up is over: a reading kept as the warm reference (once per process; a stage
    /// restarted later gets none, its growth is not comparable).
    pub fn sample_warm(&mut self, at_s: f64) {
        if self.frozen {
            return;
        }
        self.each(at_s, |p, s| {
            p.start.get_or_insert(s);
            p.warm.get_or_insert(s);
            p.end = Some(s);
        });
    }

    /// The end of the stream is about to be sent: the last reading counted as the end.
    pub fn sample_end(&mut self, at_s: f64) {
        if !self.frozen {
            self.sample(at_s);
            self.frozen = true;
        }
    }

    /// Every process's figures: stages in pipeline order, then the supervisor.
    pub fn report(&self) -> Vec<RssReport> {
        let growth = |a: Option<RssSample>, b: Option<RssSample>| match (a, b) {
            (Some(a), Some(b)) if a.pid == b.pid && a.rss_kib > 0 => {
                Some((b.rss_kib as f64 / a.rss_kib as f64 - 1.0) * 100.0)
            }
            _ => None,
        };
        let one = |name: &str, p: &ProcessRss, pids: Vec<u32>| RssReport {
            process: name.to_owned(),
            restarts: pids.len().saturating_sub(1),
            pids,
            start: p.start,
            warm: p.warm,
            end: p.end,
            peak_kib: p.peak_kib,
            growth_pct: growth(p.start, p.end),
            growth_after_warmup_pct: growth(p.warm, p.end),
        };
        self.stages
            .iter()
            .map(|(s, p)| one(s.name(), p, p.pids.clone()))
            .chain(std::iter::once(one(
                "supervisor",
                &self.supervisor.1,
                vec![self.supervisor.0],
            )))
            .collect()
    }
}

/// Latency percentiles (ms).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencyMs {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// The frame counts and latency of a soak's recording.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameFigures {
    /// Frames the source produced: captured + dropped.
    pub frames_in: u64,
    /// Frames the capture stage published (each has a result in `/diagnostics`).
    pub frames_captured: u64,
    /// Frames with a refined pose of both components.
    pub frames_tracked: u64,
    /// Frames with a result but not both refined poses (lost track, refused fits; lost
    /// frames included).
    pub frames_not_tracked: u64,
    /// Frames the live capture dropped because the pipeline was busy or late.
    pub frames_dropped: u64,
    /// Frames lost inside the pipeline (a stage died with them).
    pub frames_lost: u64,
    /// Indices of the lost frames (from the frames' notes).
    pub lost_frame_indices: Vec<u64>,
    /// Capture → both refined poses recorded, over the tracked frames (`None`: none).
    pub latency_ms: Option<LatencyMs>,
}

/// Counts and latency from a recording's frames ([`TrackedRecording::frames`]).
///
/// [`TrackedRecording::frames`]: crate::recording::TrackedRecording::frames
pub fn frame_figures(frames: &[RecordedFrame]) -> FrameFigures {
    let tracked: Vec<&RecordedFrame> = frames
        .iter()
        .filter(|f| f.femoral.refined.is_some() && f.tibial.refined.is_some())
        .collect();
    let latencies: Vec<u64> = tracked
        .iter()
        .map(|f| f.diagnostics.capture_to_record_ns)
        .collect();
    let last = frames.last().map(|f| &f.diagnostics);
    let dropped = last.map_or(0, |d| d.dropped_frames_total);
    let captured = frames.len() as u64;
    let lost_frame_indices = frames
        .iter()
        .filter(|f| {
            [&f.femoral, &f.tibial]
                .iter()
                .any(|c| c.failure.as_deref().is_some_and(is_lost_failure))
        })
        .map(|f| f.frame_index)
        .collect();
    FrameFigures {
        frames_in: captured + dropped,
        frames_captured: captured,
        frames_tracked: tracked.len() as u64,
        frames_not_tracked: captured - tracked.len() as u64,
        frames_dropped: dropped,
        frames_lost: last.map_or(0, |d| d.lost_frames_total),
        lost_frame_indices,
        latency_ms: (!latencies.is_empty()).then(|| {
            let [p50, p99, max] = latency_summary(&latencies);
            LatencyMs { p50, p99, max }
        }),
    }
}

pub use crate::recording::track::is_lost_failure;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::world::SynthSettings;
    use std::cell::RefCell;
    use std::collections::HashMap;

    fn synthetic() -> CaptureConfig {
        CaptureConfig::Synthetic {
            world: SynthSettings::default(),
            frames: Some(4),
            duration_s: None,
            paced: false,
        }
    }

    #[test]
    fn the_live_capture_is_paced_bounded_and_keeps_the_trial_span_at_another_rate() {
        let base = SynthSettings::default();
        let CaptureConfig::Synthetic {
            world,
            frames,
            duration_s,
            paced,
        } = live_capture(&synthetic(), 12.0, Some(base.fps * 2.0)).unwrap()
        else {
            panic!("not synthetic");
        };
        assert!(paced);
        assert_eq!(frames, None);
        assert_eq!(duration_s, Some(12.0 + SOURCE_SLACK_S));
        assert_eq!(world.fps, base.fps * 2.0);
        assert_eq!(world.frames, base.frames * 2);
        let trial_s = |w: &SynthSettings| w.frames as f64 / w.fps;
        assert!((trial_s(&world) - trial_s(&base)).abs() < 1.0 / world.fps);
        // Without --fps the world is left alone.
        let CaptureConfig::Synthetic { world, .. } = live_capture(&synthetic(), 1.0, None).unwrap()
        else {
            panic!("not synthetic");
        };
        assert_eq!(world, base);
    }

    #[test]
    fn bad_durations_rates_and_adapters_are_refused_by_name() {
        for d in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = live_capture(&synthetic(), d, None).unwrap_err().to_string();
            assert!(e.contains("--duration"), "{e}");
        }
        for f in [0.0, -7.5, f64::NAN, 5000.0] {
            let e = live_capture(&synthetic(), 10.0, Some(f))
                .unwrap_err()
                .to_string();
            assert!(e.contains("--fps"), "{e}");
        }
        let watch: CaptureConfig = toml::from_str("adapter = \"watch\"\ndir = \"in\"\n").unwrap();
        let e = live_capture(&watch, 10.0, None).unwrap_err().to_string();
        assert!(e.contains("`watch`"), "{e}");
    }

    #[test]
    fn vm_rss_is_read_from_proc_status() {
        let text = "Name:\tfluorotrack\nVmPeak:\t  200000 kB\nVmRSS:\t   123456 kB\nThreads:\t3\n";
        assert_eq!(parse_vm_rss_kib(text), Some(123456));
        assert_eq!(parse_vm_rss_kib("Name:\tx\n"), None);
        // This process is alive and resident.
        assert!(vm_rss_kib(std::process::id()).is_some_and(|k| k > 0));
    }

    #[test]
    fn the_book_keeps_start_end_and_peak_and_marks_restarts() {
        let rss = RefCell::new(HashMap::from([(10u32, 1000u64), (20, 500), (99, 300)]));
        let mut book = RssBook::new(99, |pid| rss.borrow().get(&pid).copied());
        book.started(StageId::Contours, 10);
        book.started(StageId::Recorder, 20);
        book.sample_start(0.0);
        rss.borrow_mut().insert(10, 1300);
        book.sample(1.0);
        rss.borrow_mut().insert(10, 1020);
        book.sample_warm(1.5);
        rss.borrow_mut().insert(10, 1040);
        // The recorder dies and comes back with a new pid.
        rss.borrow_mut().remove(&20);
        book.started(StageId::Recorder, 21);
        rss.borrow_mut().insert(21, 200);
        book.sample_end(2.0);
        // Readings after the end do not move it (the stages drain and exit).
        rss.borrow_mut().insert(10, 5000);
        book.sample(3.0);
        let r = book.report();
        let by = |n: &str| r.iter().find(|x| x.process == n).unwrap().clone();
        let c = by("contours");
        assert_eq!(
            (c.start.unwrap().rss_kib, c.end.unwrap().rss_kib),
            (1000, 1040)
        );
        assert_eq!(c.peak_kib, 1300);
        assert!((c.growth_pct.unwrap() - 4.0).abs() < 1e-9);
        assert_eq!(c.warm.unwrap().rss_kib, 1020);
        assert!(
            (c.growth_after_warmup_pct.unwrap() - (1040.0 / 1020.0 - 1.0) * 100.0).abs() < 1e-9
        );
        let rec = by("recorder");
        assert_eq!(rec.pids, vec![20, 21]);
        assert_eq!(rec.restarts, 1);
        assert_eq!(rec.start.unwrap().pid, 20);
        assert_eq!(rec.end.unwrap().pid, 21);
        assert_eq!(rec.growth_pct, None);
        let sup = by("supervisor");
        assert_eq!(sup.start.unwrap().rss_kib, 300);
        assert_eq!(sup.growth_pct, Some(0.0));
    }
}
