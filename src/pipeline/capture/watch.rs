//! The `watch` adapter: frames a frame grabber writes into a folder, picked up as they
//! appear.
//!
//! The folder is polled every `poll_interval_ms` (a directory listing, then a sleep: no
//! spinning; inotify would save the listing but not the completeness check below, and polling
//! works on network and container file systems alike). A file is taken when it matches the
//! pattern, is a `.tif/.tiff/.png` that is not hidden, and appeared after the start (or was
//! there, with `existing`). It is delivered once, in natural name order (an earlier name still
//! being written holds back later ones), and only when complete: its size and modification
//! time unchanged across two listings, and the file decoding. A file renamed into place
//! complete is therefore taken one poll after it appears. A file that looks complete but
//! stays undecodable for `unreadable_timeout_s` is [`CaptureItem::Bad`]. The stream ends
//! after `idle_timeout_s` without a new file, on a stop request, or with an error if the
//! folder itself goes away.
//!
//! Polling and timeouts run on the real clock (the files are real); `arrival_ns` is read from
//! the configured [`Clock`], `capture_time_ns` is the wall-clock time (ns since the Unix epoch)
//! at pick-up.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use crate::imaging::GrayFrame;
use crate::pipeline::capture::{
    CaptureError, CaptureItem, CapturedFrame, FrameSource, OpenOptions, ShapeCheck, SourceContext,
    is_frame_file_name, natural_cmp, read_scope,
};

/// The `watch` settings (see [`super::CaptureConfig::Watch`]).
pub(super) struct WatchOptions<'a> {
    pub dir: PathBuf,
    pub pattern: &'a str,
    pub existing: bool,
    pub poll_interval_ms: u64,
    pub idle_timeout_s: f64,
    pub unreadable_timeout_s: f64,
    pub bits: Option<u8>,
    pub calibration: Option<&'a Path>,
    pub models: [Option<&'a Path>; 2],
    pub init: [Option<&'a Path>; 2],
}

/// A name ordered naturally, so a `BTreeMap` of them is in delivery order.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Name(String);

impl Ord for Name {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        natural_cmp(&self.0, &other.0)
    }
}

impl PartialOrd for Name {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

/// A file seen but not delivered yet.
#[derive(Debug)]
struct Pending {
    size: u64,
    modified: Option<SystemTime>,
    /// Listings in a row that found size and time unchanged.
    stable: u32,
    /// When decoding first failed after the file looked complete, and why.
    failing: Option<(Instant, String)>,
}

/// See the module doc.
pub(super) struct WatchSource {
    dir: PathBuf,
    pattern: glob::Pattern,
    poll: Duration,
    idle_timeout: Duration,
    unreadable_timeout: Duration,
    /// Names delivered, found bad, or there before the start.
    done: HashSet<String>,
    pending: BTreeMap<Name, Pending>,
    last_news: Instant,
    next_index: u64,
    /// Capture time of the last item delivered (ns since the epoch).
    last_capture_ns: Option<u64>,
    shape: ShapeCheck,
    options: OpenOptions,
    context: SourceContext,
    description: String,
}

fn seconds(name: &'static str, value: f64) -> Result<Duration, CaptureError> {
    if value.is_finite() && value > 0.0 && value <= 1e6 {
        Ok(Duration::from_secs_f64(value))
    } else {
        Err(CaptureError::Config {
            name,
            value: value.to_string(),
            why: "must be a positive number of seconds (at most 1e6)".into(),
        })
    }
}

impl WatchSource {
    pub(super) fn open(o: WatchOptions<'_>, options: OpenOptions) -> Result<Self, CaptureError> {
        if !(1..=10_000).contains(&o.poll_interval_ms) {
            return Err(CaptureError::Config {
                name: "poll_interval_ms",
                value: o.poll_interval_ms.to_string(),
                why: "must be 1 to 10000 ms".into(),
            });
        }
        let idle_timeout = seconds("idle_timeout_s", o.idle_timeout_s)?;
        let unreadable_timeout = seconds("unreadable_timeout_s", o.unreadable_timeout_s)?;
        let pattern = glob::Pattern::new(o.pattern).map_err(|e| CaptureError::Config {
            name: "pattern",
            value: o.pattern.to_string(),
            why: format!("not a glob pattern: {e}"),
        })?;
        if !o.dir.is_dir() {
            return Err(CaptureError::Io {
                path: o.dir.clone(),
                action: "cannot watch the folder".into(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "not a directory"),
            });
        }
        let mut source = Self {
            dir: o.dir.clone(),
            pattern,
            poll: Duration::from_millis(o.poll_interval_ms),
            idle_timeout,
            unreadable_timeout,
            done: HashSet::new(),
            pending: BTreeMap::new(),
            last_news: Instant::now(),
            next_index: 0,
            last_capture_ns: None,
            shape: ShapeCheck::new(o.bits)?,
            options,
            context: SourceContext::default(),
            description: format!(
                "watch: {}/{} ({}, polled every {} ms, ends after {} s idle)",
                o.dir.display(),
                o.pattern,
                if o.existing {
                    "files there and new"
                } else {
                    "new files"
                },
                o.poll_interval_ms,
                o.idle_timeout_s
            ),
        };
        if !o.existing {
            for (name, _) in source.list()? {
                source.done.insert(name);
            }
        }
        if let Some(path) = o.calibration {
            // The frames are not there yet: a JointTrack calibration is sized 1024² (the TOML
            // form carries its size).
            source.context.scope = Some(read_scope(path, (1024, 1024))?);
        }
        super::images::implants_context(&mut source.context, o.models, o.init)?;
        Ok(source)
    }

    /// Matching frame files in the folder with their size and modification time.
    fn list(&self) -> Result<Vec<(String, std::fs::Metadata)>, CaptureError> {
        let io = |source| CaptureError::Io {
            path: self.dir.clone(),
            action: "cannot list the watched folder".into(),
            source,
        };
        let mut out = Vec::new();
        for entry in std::fs::read_dir(&self.dir).map_err(io)? {
            // An entry that vanished between listing and stat (a writer's temporary file).
            let Ok(entry) = entry else { continue };
            let name = entry.file_name().to_string_lossy().into_owned();
            if !is_frame_file_name(&name) || !self.pattern.matches(&name) {
                continue;
            }
            if let Ok(meta) = entry.metadata()
                && meta.is_file()
            {
                out.push((name, meta));
            }
        }
        Ok(out)
    }

    fn scan(&mut self) -> Result<(), CaptureError> {
        for (name, meta) in self.list()? {
            if self.done.contains(&name) {
                continue;
            }
            let (size, modified) = (meta.len(), meta.modified().ok());
            match self.pending.get_mut(&Name(name.clone())) {
                Some(p) if p.size == size && p.modified == modified => p.stable += 1,
                Some(p) => {
                    // Still being written: whatever failed to decode before is not final.
                    p.size = size;
                    p.modified = modified;
                    p.stable = 0;
                    p.failing = None;
                }
                None => {
                    self.last_news = Instant::now();
                    self.pending.insert(
                        Name(name),
                        Pending {
                            size,
                            modified,
                            stable: 0,
                            failing: None,
                        },
                    );
                }
            }
        }
        Ok(())
    }

    /// Tries the earliest pending file: an item if it is complete (or given up on).
    fn try_first(&mut self) -> Option<CaptureItem> {
        let (name, p) = self.pending.iter_mut().next()?;
        if p.stable == 0 {
            return None;
        }
        let path = self.dir.join(&name.0);
        let source = path.display().to_string();
        // Results are filed by capture time, so times must be distinct: a wall clock stepped
        // back (NTP) or too coarse must not give two frames one time.
        let now_ns = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let capture_time_ns = self
            .last_capture_ns
            .map_or(now_ns, |t| now_ns.max(t.saturating_add(1)));
        let item = match GrayFrame::load(&path) {
            Ok(frame) => match self.shape.check(frame) {
                Ok(frame) => CaptureItem::Frame(CapturedFrame {
                    frame_index: self.next_index,
                    capture_time_ns,
                    arrival_ns: self.options.clock.now_ns(),
                    frame,
                    source,
                    truth: None,
                }),
                Err(reason) => CaptureItem::Bad {
                    frame_index: self.next_index,
                    capture_time_ns,
                    source,
                    reason,
                },
            },
            Err(e) => {
                let (since, _) = p
                    .failing
                    .get_or_insert_with(|| (Instant::now(), e.why.clone()));
                if since.elapsed() < self.unreadable_timeout {
                    return None;
                }
                CaptureItem::Bad {
                    frame_index: self.next_index,
                    capture_time_ns,
                    source,
                    reason: format!(
                        "still unreadable {:.1} s after it stopped changing: {}",
                        self.unreadable_timeout.as_secs_f64(),
                        e.why
                    ),
                }
            }
        };
        if let CaptureItem::Bad { source, reason, .. } = &item {
            tracing::warn!("{source}: frame skipped: {reason}");
        }
        let name = name.clone();
        self.pending.remove(&name);
        self.done.insert(name.0);
        self.next_index += 1;
        self.last_capture_ns = Some(capture_time_ns);
        self.last_news = Instant::now();
        Some(item)
    }
}

impl FrameSource for WatchSource {
    fn next_item(&mut self) -> Result<Option<CaptureItem>, CaptureError> {
        loop {
            if self.options.stop.is_stopped() {
                return Ok(None);
            }
            self.scan()?;
            if let Some(item) = self.try_first() {
                return Ok(Some(item));
            }
            if self.pending.is_empty() && self.last_news.elapsed() >= self.idle_timeout {
                tracing::info!(
                    "{}: no new frame for {:.1} s; end of stream",
                    self.dir.display(),
                    self.idle_timeout.as_secs_f64()
                );
                return Ok(None);
            }
            std::thread::sleep(self.poll);
        }
    }

    fn is_live(&self) -> bool {
        true
    }

    fn describe(&self) -> String {
        self.description.clone()
    }

    fn session_context(&self) -> &SourceContext {
        &self.context
    }
}
