//! The supervisor: starts every stage as a process (`fluorotrack stage NAME --session DIR`),
//! watches them, restarts a stage that dies (its warm start comes back from the refined-pose
//! history; a restarted recorder salvages its file), stops the session cleanly on request,
//! and reaps every child.
//!
//! Children run in their own process group, so a Ctrl-C in the terminal reaches only the
//! supervisor, which then ends the stream at the capture stage and lets the end travel
//! through the pipeline: the recorder finishes and indexes the MCAP before anything is
//! stopped.

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::messages::{ProgressHeader, StageId};
use super::session::{SessionError, SessionPlan, ended_file, ready_file};
use super::transport::ipc::{IpcBus, cleanup_dead_nodes, session_config};
use super::transport::{Bus, Subscriber};

/// How often the supervisor looks at its children (a `waitpid(WNOHANG)` per child).
const WATCH_INTERVAL: Duration = Duration::from_millis(20);

/// How long the stages get to open their ports at start.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(120);

/// How long the stages get to finish after the end of the stream before they are stopped,
/// at least: a session whose replay capture waits longer for a stalled pipeline
/// (`stall_timeout_ms`) gives the stages as long. The frames still in the pipeline when
/// they are stopped are recorded as lost, so a fixed 20 s on a heavily loaded machine (a
/// test suite's parallel sessions, a 2-frame replay whose first frame is a search) lost
/// frames that a session configured to wait would have tracked.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(20);

/// A stage that dies this many times within [`CRASH_LOOP_WINDOW`] is not restarted again:
/// its failure is not a crash a restart recovers from but one it repeats (a recording it
/// cannot write, a model it cannot load), and restarting it for ever would hold the session
/// open with nothing tracked. A `kill -9` now and then is far below this.
const CRASH_LOOP_DEATHS: usize = 3;
/// See [`CRASH_LOOP_DEATHS`].
const CRASH_LOOP_WINDOW: Duration = Duration::from_secs(30);

/// When each stage died recently, to tell a crash loop from a crash.
#[derive(Debug, Default)]
struct CrashLoop {
    deaths: BTreeMap<StageId, Vec<Instant>>,
}

impl CrashLoop {
    /// Notes that `stage` died `at`; the number of its deaths within [`CRASH_LOOP_WINDOW`]
    /// when that reaches [`CRASH_LOOP_DEATHS`] (do not restart it), else `None`.
    fn died(&mut self, stage: StageId, at: Instant) -> Option<usize> {
        let recent = self.deaths.entry(stage).or_default();
        recent.retain(|t| at.saturating_duration_since(*t) < CRASH_LOOP_WINDOW);
        recent.push(at);
        (recent.len() >= CRASH_LOOP_DEATHS).then_some(recent.len())
    }
}

/// [`SHUTDOWN_GRACE`], or the session's stall timeout if longer.
fn shutdown_grace(plan: &SessionPlan) -> Duration {
    SHUTDOWN_GRACE.max(Duration::from_millis(plan.config.tracking.stall_timeout_ms))
}

/// One stage restart.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Restart {
    /// The stage.
    pub stage: &'static str,
    /// How it ended.
    pub exit: String,
    /// Seconds since the session started.
    pub at_s: f64,
    /// Time from noticing the death to the new process running (ms).
    pub restart_ms: f64,
}

/// What the supervisor saw.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SupervisorReport {
    /// Restarts, in order.
    pub restarts: Vec<Restart>,
    /// Process ids of the stages at the end (for RSS reports).
    pub pids: BTreeMap<&'static str, u32>,
    /// Whether the recorder finished the file.
    pub recorder_finished: bool,
}

/// Where the stages' log lines go when the supervisor's own stderr is not theirs: it gets
/// each line, newline included, from the stage processes' threads that read their stderr.
pub type StageLogSink = Arc<dyn Fn(&[u8]) + Send + Sync>;

/// A running stage process.
struct StageProcess {
    stage: StageId,
    child: Child,
    /// The thread passing the stage's stderr to a [`StageLogSink`]; it ends when the stage
    /// has exited and its last line is passed on.
    log: Option<std::thread::JoinHandle<()>>,
}

impl StageProcess {
    /// Waits for the stage's last log lines to be passed on; only once the child has exited
    /// is its stderr sure to close, so a child still running (a failed wait) leaves its
    /// thread to end with it.
    fn finish_log(&mut self) {
        if self.log.is_none() {
            return;
        }
        if matches!(self.child.try_wait(), Ok(Some(_))) {
            if let Some(log) = self.log.take() {
                let _ = log.join();
            }
        } else {
            tracing::debug!(
                "stage {}: still running when reaped; its last log lines may be lost",
                self.stage.name()
            );
        }
    }
}

impl Drop for StageProcess {
    fn drop(&mut self) {
        self.finish_log();
    }
}

fn spawn(
    exe: &Path,
    stage: StageId,
    dir: &Path,
    resume: bool,
    log: Option<&StageLogSink>,
) -> Result<StageProcess, SessionError> {
    let mut cmd = Command::new(exe);
    cmd.arg("stage").arg(stage.name()).arg("--session").arg(dir);
    if resume {
        cmd.arg("--resume");
    }
    cmd.stdin(Stdio::null()).process_group(0).env(
        super::session::SUPERVISOR_PID_ENV,
        std::process::id().to_string(),
    );
    if log.is_some() {
        cmd.stderr(Stdio::piped());
    }
    let mut child = cmd.spawn().map_err(|e| {
        SessionError::Setup(format!(
            "cannot start stage {} ({}): {e}",
            stage.name(),
            exe.display()
        ))
    })?;
    let log = match (log, child.stderr.take()) {
        (Some(sink), Some(stderr)) => {
            let sink = Arc::clone(sink);
            std::thread::Builder::new()
                .name(format!("{}-log", stage.name()))
                .spawn(move || forward_lines(stderr, &*sink))
                .ok()
        }
        _ => None,
    };
    Ok(StageProcess { stage, child, log })
}

/// Passes `from`'s lines to `sink` until it closes (a partial last line too).
fn forward_lines(from: impl std::io::Read, sink: &dyn Fn(&[u8])) {
    use std::io::BufRead;
    let mut from = std::io::BufReader::new(from);
    let mut line = Vec::new();
    loop {
        line.clear();
        match from.read_until(b'\n', &mut line) {
            Ok(0) | Err(_) => break,
            Ok(_) => sink(&line),
        }
    }
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a child's pid; an already-exited child only gives ESRCH.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

/// Removes what crashed earlier sessions left: session directories under `runtime_root`
/// whose supervisor is gone and none of whose stages still runs, with their iceoryx2
/// domain's dead nodes and shared memory.
pub fn clean_stale_sessions(runtime_root: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(runtime_root) else {
        return 0;
    };
    let mut cleaned = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix("session-")
            .and_then(|s| s.split('-').next())
            .and_then(|p| p.parse::<i32>().ok())
        else {
            continue;
        };
        // SAFETY: kill with signal 0 only checks that the process exists.
        let alive = unsafe { libc::kill(pid, 0) } == 0;
        // Stages whose supervisor died end the stream and finish the recording on their own
        // (`session::watch_for_orphaning`): their directory and shared memory are still theirs.
        if alive || has_live_stages(&entry.path()) {
            continue;
        }
        if let Ok(plan) = SessionPlan::load(&entry.path()) {
            if let Ok(config) = session_config(&plan.prefix) {
                let _ = cleanup_dead_nodes(&config);
            }
            remove_shm(&plan.prefix);
        }
        let _ = std::fs::remove_dir_all(entry.path());
        cleaned += 1;
    }
    cleaned
}

/// Whether a process runs with `--session DIR` on its command line (a stage of the session in
/// `dir`, as [`spawn`] starts it).
fn has_live_stages(dir: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return false;
    };
    entries.flatten().any(|e| {
        if !e.file_name().as_bytes().iter().all(u8::is_ascii_digit) {
            return false;
        }
        let Ok(raw) = std::fs::read(e.path().join("cmdline")) else {
            return false;
        };
        let mut args = raw.split(|&b| b == 0);
        while let Some(a) = args.next() {
            if a == b"--session" {
                return args
                    .next()
                    .is_some_and(|d| Path::new(std::ffi::OsStr::from_bytes(d)) == dir);
            }
        }
        false
    })
}

/// Deletes the shared-memory files of a domain prefix (the FAQ's last resort, for a domain
/// whose every process is known dead).
fn remove_shm(prefix: &str) {
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Where session directories live: `$FLUOROTRACK_RUNTIME_DIR`, else
/// `$TMPDIR/fluorotrack`.
pub fn runtime_root() -> PathBuf {
    std::env::var_os("FLUOROTRACK_RUNTIME_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("fluorotrack"))
}

/// What a caller of [`supervise_with`] is told while the session runs (`fluorotrack soak`
/// samples the stages' memory at these moments). Every method runs on the supervisor's
/// thread between two looks at the children, so it must return quickly.
pub trait SupervisorObserver {
    /// A stage process was started (at start-up, or as a restart: a new pid).
    fn started(&mut self, _stage: StageId, _pid: u32) {}
    /// Every stage, the capture included, has its ports: the stream is about to flow.
    fn ready(&mut self) {}
    /// Called once, just before the supervisor ends the stream at the capture stage because
    /// `stop` was set, or when the capture stage has ended the stream by itself.
    fn stopping(&mut self) {}
    /// The recorder has written a frame (or, with `finished` set, the file). Messages may be
    /// skipped when the observer falls behind; the counts in each are running totals.
    fn progress(&mut self, _progress: &ProgressHeader) {}
    /// Where the stages' log lines go: `None` (the default) lets them write to the
    /// supervisor's stderr themselves; a sink gets every line instead, so that a display on
    /// the same terminal (a progress bar) can keep its drawing and the lines apart.
    fn stage_log(&self) -> Option<StageLogSink> {
        None
    }
}

/// The supervisor's subscriber on the recorder's progress ([`Bus::monitor`]): a node of its
/// own in the session's domain, dropped before the session's resources are cleaned.
struct ProgressMonitor {
    // Field order: the port goes before its node.
    progress: Subscriber<ProgressHeader, u8>,
    _bus: Bus,
}

impl ProgressMonitor {
    /// `None` (with a debug line) when it cannot be opened: the display is not worth
    /// failing a session for.
    fn open(plan: &SessionPlan) -> Option<Self> {
        let opened = IpcBus::new(&plan.prefix, &plan.id, "supervisor").and_then(|b| {
            let bus = Bus::Ipc(b);
            let progress = bus.monitor(&plan.topics().progress)?;
            Ok(Self {
                progress,
                _bus: bus,
            })
        });
        match opened {
            Ok(m) => Some(m),
            Err(e) => {
                tracing::debug!("supervisor: no progress display: {e}");
                None
            }
        }
    }

    /// Hands every waiting progress message to `observer`.
    fn drain(&mut self, observer: &mut dyn SupervisorObserver) {
        loop {
            match self.progress.try_recv(|h, _| *h) {
                Ok(Some(p)) => observer.progress(&p),
                Ok(None) => break,
                Err(e) => {
                    tracing::debug!("supervisor: reading progress: {e}");
                    break;
                }
            }
        }
    }
}

/// Adapts an `on_start` callback to a [`SupervisorObserver`].
struct OnStart<F>(F);

impl<F: FnMut(StageId, u32)> SupervisorObserver for OnStart<F> {
    fn started(&mut self, stage: StageId, pid: u32) {
        (self.0)(stage, pid)
    }
}

/// Runs the session's stages as processes until the recorder has finished the file (the
/// source ended, or `stop` was set and the end travelled through), restarting any stage that
/// dies. `on_start` is told each stage's pid (tests kill one).
pub fn supervise(
    plan: &SessionPlan,
    exe: &Path,
    stop: Arc<AtomicBool>,
    on_start: impl FnMut(StageId, u32),
) -> Result<SupervisorReport, SessionError> {
    supervise_with(plan, exe, stop, &mut OnStart(on_start))
}

/// [`supervise`], telling `observer` about starts, readiness and the end of the stream.
pub fn supervise_with(
    plan: &SessionPlan,
    exe: &Path,
    stop: Arc<AtomicBool>,
    observer: &mut dyn SupervisorObserver,
) -> Result<SupervisorReport, SessionError> {
    let started = Instant::now();
    let mut report = SupervisorReport::default();
    tracing::info!(
        "shared memory: {:.0} MiB preallocated by the session's publishers",
        plan.topics().shared_memory_bytes() as f64 / (1u64 << 20) as f64
    );
    // Downstream first, so every subscriber exists before the first frame is sent.
    let order = [
        StageId::Recorder,
        StageId::DepthFemoral,
        StageId::DepthTibial,
        StageId::RegistrationFemoral,
        StageId::RegistrationTibial,
        StageId::Contours,
        StageId::Correction,
        StageId::Capture,
    ];
    let log = observer.stage_log();
    let mut children: Vec<StageProcess> = Vec::new();
    let kill_all = |children: &mut Vec<StageProcess>| {
        for c in children.iter_mut() {
            let _ = c.child.kill();
            let _ = c.child.wait();
        }
    };
    for &s in &order {
        match spawn(exe, s, &plan.dir, false, log.as_ref()) {
            Ok(p) => {
                observer.started(s, p.child.id());
                children.push(p);
            }
            Err(e) => {
                kill_all(&mut children);
                return Err(e);
            }
        }
        // The capture starts only when every other stage has its ports: a frame sent before
        // a subscriber exists would be lost, and the next stage would wait for it.
        if s == StageId::Correction {
            let deadline = Instant::now() + STARTUP_TIMEOUT;
            loop {
                let missing: Vec<&str> = order
                    .iter()
                    .filter(|&&x| x != StageId::Capture)
                    .filter(|&&x| !ready_file(&plan.dir, x).exists())
                    .map(|x| x.name())
                    .collect();
                if missing.is_empty() {
                    break;
                }
                let died = children.iter_mut().find_map(|c| match c.child.try_wait() {
                    Ok(Some(st)) => Some(format!(
                        "stage {} exited during start-up ({st})",
                        c.stage.name()
                    )),
                    _ => None,
                });
                if died.is_some() || Instant::now() > deadline {
                    kill_all(&mut children);
                    return Err(SessionError::Setup(died.unwrap_or_else(|| {
                        format!(
                            "stages not ready after {} s: {}",
                            STARTUP_TIMEOUT.as_secs(),
                            missing.join(", ")
                        )
                    })));
                }
                std::thread::sleep(WATCH_INTERVAL);
            }
        }
    }
    let mut stop_sent = false;
    let mut ready_told = false;
    let mut stopping_told = false;
    let mut stream_done_at: Option<Instant> = None;
    let grace = shutdown_grace(plan);
    let mut deaths = CrashLoop::default();
    let mut gave_up: Option<String> = None;
    let mut monitor: Option<ProgressMonitor> = None;
    'watch: loop {
        if !ready_told && ready_file(&plan.dir, StageId::Capture).exists() {
            ready_told = true;
            observer.ready();
            monitor = ProgressMonitor::open(plan);
        }
        if let Some(m) = monitor.as_mut() {
            m.drain(observer);
        }
        if stop.load(Ordering::Relaxed) && !stop_sent {
            if !stopping_told {
                stopping_told = true;
                observer.stopping();
            }
            if let Some(c) = children.iter().find(|c| c.stage == StageId::Capture) {
                signal(c.child.id(), libc::SIGTERM);
            }
            stop_sent = true;
        }
        if stream_done_at.is_none() && ended_file(&plan.dir, StageId::Capture).exists() {
            stream_done_at = Some(Instant::now());
            if !stopping_told {
                stopping_told = true;
                observer.stopping();
            }
        }
        let mut i = 0;
        while i < children.len() {
            let status = match children[i].child.try_wait() {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!("supervisor: waiting for {}: {e}", children[i].stage.name());
                    None
                }
            };
            let Some(status) = status else {
                i += 1;
                continue;
            };
            // Its last lines (a panic's message) go out before what is said about its end.
            children[i].finish_log();
            let stage = children[i].stage;
            if status.success() {
                // A stage that ends by itself has passed the end of the stream on.
                tracing::debug!("stage {} finished", stage.name());
                if stage == StageId::Recorder {
                    report.recorder_finished = true;
                }
                if stage == StageId::Capture {
                    stream_done_at.get_or_insert_with(Instant::now);
                    if !stopping_told {
                        stopping_told = true;
                        observer.stopping();
                    }
                }
                children.remove(i);
                continue;
            }
            let noticed = Instant::now();
            let exit = format!("{status}");
            if let Some(n) = deaths.died(stage, noticed) {
                tracing::error!(
                    "stage {} died {n} times within {} s ({exit}); not restarting it",
                    stage.name(),
                    CRASH_LOOP_WINDOW.as_secs()
                );
                children.remove(i);
                gave_up = Some(format!(
                    "stage {} died {n} times within {} s (last: {exit}); its log above says why",
                    stage.name(),
                    CRASH_LOOP_WINDOW.as_secs()
                ));
                break 'watch;
            }
            tracing::warn!("stage {} died ({exit}); restarting it", stage.name());
            // A restart: the recorder salvages its file, the contour stage waits for the
            // last poses.
            match spawn(exe, stage, &plan.dir, true, log.as_ref()) {
                Ok(p) => {
                    observer.started(stage, p.child.id());
                    children[i] = p;
                    report.restarts.push(Restart {
                        stage: stage.name(),
                        exit,
                        at_s: started.elapsed().as_secs_f64(),
                        restart_ms: noticed.elapsed().as_secs_f64() * 1e3,
                    });
                }
                Err(e) => {
                    kill_all(&mut children);
                    return Err(e);
                }
            }
            i += 1;
        }
        if report.recorder_finished {
            break;
        }
        if stream_done_at.is_some_and(|t| t.elapsed() > grace) {
            tracing::error!(
                "supervisor: the pipeline did not finish within {:.0} s of the end of the stream",
                grace.as_secs_f64()
            );
            break;
        }
        std::thread::sleep(WATCH_INTERVAL);
    }
    if let Some(mut m) = monitor.take() {
        // The recorder's last message (the finished file) arrived after the last look.
        m.drain(observer);
    }
    for c in &children {
        report.pids.insert(c.stage.name(), c.child.id());
        signal(c.child.id(), libc::SIGTERM);
    }
    let deadline = Instant::now() + Duration::from_secs(3);
    for c in children.iter_mut() {
        loop {
            match c.child.try_wait() {
                Ok(Some(_)) | Err(_) => break,
                Ok(None) if Instant::now() > deadline => {
                    let _ = c.child.kill();
                    let _ = c.child.wait();
                    break;
                }
                Ok(None) => std::thread::sleep(WATCH_INTERVAL),
            }
        }
    }
    if let Ok(config) = session_config(&plan.prefix) {
        let _ = cleanup_dead_nodes(&config);
    }
    remove_shm(&plan.prefix);
    match gave_up {
        Some(why) => Err(SessionError::Setup(why)),
        None => Ok(report),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A session whose supervisor is dead is cleaned only once none of its stages runs.
    #[test]
    fn a_dead_supervisors_session_is_kept_while_a_stage_of_it_runs() {
        let root = tempfile::tempdir().unwrap();
        let mut gone = Command::new("true").spawn().unwrap();
        let dead = gone.id();
        gone.wait().unwrap();
        let dir = root.path().join(format!("session-{dead}-test"));
        std::fs::create_dir(&dir).unwrap();
        // Stands in for an orphaned stage: `… --session DIR` on its command line (the `; true`
        // keeps the shell from exec-ing sleep in its place).
        let mut stage = Command::new("sh")
            .args(["-c", "sleep 30; true", "sh", "--session"])
            .arg(&dir)
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while !has_live_stages(&dir) {
            assert!(Instant::now() < deadline, "the stand-in stage is not seen");
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(clean_stale_sessions(root.path()), 0);
        assert!(dir.exists());
        stage.kill().unwrap();
        stage.wait().unwrap();
        assert_eq!(clean_stale_sessions(root.path()), 1);
        assert!(!dir.exists());
    }

    /// Every line reaches the sink whole and in order, the last one without its newline too.
    #[test]
    fn forwarded_stage_output_arrives_line_by_line() {
        let text = b"first line\nsecond, longer line\n\nno newline at the end";
        let lines = std::sync::Mutex::new(Vec::new());
        forward_lines(&text[..], &|l: &[u8]| {
            lines.lock().unwrap().push(l.to_vec())
        });
        let got = lines.into_inner().unwrap();
        let want: [&[u8]; 4] = [
            b"first line\n",
            b"second, longer line\n",
            b"\n",
            b"no newline at the end",
        ];
        assert_eq!(got, want);
    }

    /// A stage killed now and then is restarted every time; one that dies again and again
    /// within the window is given up on, and each stage is counted on its own.
    #[test]
    fn only_repeated_deaths_within_the_window_are_a_crash_loop() {
        let t0 = Instant::now();
        let at = |s: u64| t0 + Duration::from_secs(s);
        let mut deaths = CrashLoop::default();
        let spaced = CRASH_LOOP_WINDOW.as_secs() + 1;
        for k in 0..5 {
            assert_eq!(
                deaths.died(StageId::Recorder, at(k * spaced)),
                None,
                "death {k}"
            );
        }
        let late = 10 * spaced;
        for k in 0..CRASH_LOOP_DEATHS as u64 - 1 {
            assert_eq!(deaths.died(StageId::Recorder, at(late + k)), None);
            assert_eq!(deaths.died(StageId::Contours, at(late + k)), None);
        }
        assert_eq!(
            deaths.died(StageId::Recorder, at(late + 5)),
            Some(CRASH_LOOP_DEATHS)
        );
    }
}
