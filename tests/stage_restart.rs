//! `kill -9` of one stage process mid-run (issue 5, item 10's figure): the supervisor restarts
//! it within 1 s, tracking resumes, the MCAP stays valid (our reader and the official Python
//! one) and says which frames were lost. One test per stage: the tibial registration, the
//! contour stage, and the recorder (which salvages its own file on restart).
//!
//! The test drives the binary (`fluorotrack run --json`) with its own runtime and cache
//! directories, finds the stage by its command line (`stage NAME --session DIR`, DIR inside
//! the test's runtime directory) and kills it. A guard kills the supervisor and every stage
//! of the test's session when the test ends, passing or not.
//!
//! The stream is the synthetic chair rise without pacing (the capture waits for the
//! pipeline, ~8 fps here): the frames around the kill are then lost only to the kill. Live at
//! 7.5 fps the capture also drops every frame that arrives while the stage restarts (12 in a
//! trial run), and the tracker does not find the knee again after such a gap yet.

mod support;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fluorotrack::kinematics::{KinematicsFilter, KinematicsFilterParams};
use fluorotrack::recording::topics;
use fluorotrack::recording::track::{RecordedFrame, TrackedRecording};

/// Frames of the stream: the 29-frame trial rise and the sit back down. Unpaced, a release
/// build tracks ~15 frames a second, so the stream still runs when the recorder is killed
/// 2 s in (with the rise alone it had ended by then).
const FRAMES: u64 = 58;

/// One session at a time: three sessions of eight processes on two cores would stall each
/// other past the tracking timeouts.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A stage the test kills stays stopped this long first (SIGSTOP, then SIGKILL), so that it
/// surely dies holding frames (its input queue fills while it is stopped).
const HOLD: Duration = Duration::from_millis(400);

/// Generous bounds for a loaded 2-core machine; a healthy run takes ~15 s.
const START_TIMEOUT: Duration = Duration::from_secs(180);
const RUN_TIMEOUT: Duration = Duration::from_secs(240);

fn config_text() -> String {
    support::unpaced_synthetic_config(
        FRAMES,
        r#"
[tracking]
# The contour stage waits this long for a killed stage's poses before it goes on.
result_timeout_ms = 1500
stall_timeout_ms = 4000
"#,
    )
}

/// The supervisor (`fluorotrack run`) of one test and everything it started.
struct Session {
    child: Child,
    runtime: PathBuf,
    stdout: Option<std::thread::JoinHandle<String>>,
    stderr_file: PathBuf,
}

impl Session {
    fn start(dir: &Path, out: &Path) -> Self {
        use std::os::unix::process::CommandExt;
        let config = dir.join("run.toml");
        std::fs::write(&config, config_text()).expect("config written");
        let runtime = dir.join("runtime");
        // The distance maps are shared by the tests of this file (built once).
        let cache = Path::new(env!("CARGO_TARGET_TMPDIR")).join("stage_restart_cache");
        let stderr_file = dir.join("stderr.txt");
        let mut child = Command::new(env!("CARGO_BIN_EXE_fluorotrack"))
            .args(["run", "--json", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(out)
            .env("FLUOROTRACK_RUNTIME_DIR", &runtime)
            .env("FLUOROTRACK_CACHE_DIR", &cache)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&stderr_file).expect("stderr file"))
            .process_group(0)
            .spawn()
            .expect("fluorotrack run starts");
        let mut pipe = child.stdout.take().expect("stdout piped");
        let stdout = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = pipe.read_to_string(&mut s);
            s
        });
        Self {
            child,
            runtime,
            stdout: Some(stdout),
            stderr_file,
        }
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_file).unwrap_or_default()
    }

    /// The pid of stage `name` of this session, if it runs (not a zombie).
    fn stage_pid(&self, name: &str) -> Option<u32> {
        session_processes(&self.runtime)
            .into_iter()
            .find(|(_, args)| stage_name(args) == Some(name))
            .map(|(pid, _)| pid)
    }

    /// Whether the capture stage has started the stream (its ready file exists: the source is
    /// open — a paced synthetic source renders its cycle first — and its ports too).
    fn streaming(&self) -> bool {
        session_processes(&self.runtime)
            .into_iter()
            .filter(|(_, args)| stage_name(args) == Some("capture"))
            .filter_map(|(_, args)| {
                let i = args.iter().position(|a| a == "--session")?;
                args.get(i + 1).cloned()
            })
            .any(|dir| Path::new(&dir).join("ready-capture").exists())
    }

    /// Waits until the stream flows: the capture stage starts last, once every other stage
    /// has its ports.
    fn wait_streaming(&mut self) {
        let deadline = Instant::now() + START_TIMEOUT;
        while !self.streaming() {
            assert!(
                self.child.try_wait().ok().flatten().is_none(),
                "the run ended before its stream started:\n{}",
                self.stderr()
            );
            assert!(
                Instant::now() < deadline,
                "no capture stage after {START_TIMEOUT:?}:\n{}",
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for the supervisor to exit; its JSON summary.
    fn wait(&mut self) -> serde_json::Value {
        let deadline = Instant::now() + RUN_TIMEOUT;
        let status = loop {
            if let Some(st) = self.child.try_wait().expect("waiting for the run") {
                break st;
            }
            assert!(
                Instant::now() < deadline,
                "the run did not finish within {RUN_TIMEOUT:?}:\n{}",
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        let stdout = self
            .stdout
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        assert!(
            status.success(),
            "fluorotrack run failed:\n{}",
            self.stderr()
        );
        // With --json stdout is the one JSON summary, nothing else.
        serde_json::from_str(&stdout)
            .unwrap_or_else(|e| panic!("stdout is not one JSON object ({e}):\n{stdout}"))
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        // SAFETY: kill(2) on process groups and pids this test started; a gone process only
        // gives ESRCH.
        unsafe {
            libc::kill(-(self.child.id() as i32), libc::SIGKILL);
        }
        let _ = self.child.wait();
        // The stages run in process groups of their own: find them by their session.
        for (pid, _) in session_processes(&self.runtime) {
            unsafe {
                libc::kill(-(pid as i32), libc::SIGKILL);
                libc::kill(pid as i32, libc::SIGKILL);
            }
        }
    }
}

/// Processes whose command line is `… stage NAME --session DIR` with DIR under `runtime`.
fn session_processes(runtime: &Path) -> Vec<(u32, Vec<String>)> {
    let runtime = runtime.to_string_lossy().into_owned();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|e| {
            let pid: u32 = e.file_name().to_str()?.parse().ok()?;
            let raw = std::fs::read(e.path().join("cmdline")).ok()?;
            let args: Vec<String> = raw
                .split(|&b| b == 0)
                .filter(|a| !a.is_empty())
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            let session = args.iter().position(|a| a == "--session")?;
            args.get(session + 1).filter(|d| d.starts_with(&runtime))?;
            // A zombie has an empty cmdline and is skipped above; a stopped one is still ours.
            Some((pid, args))
        })
        .collect()
}

fn stage_name(args: &[String]) -> Option<&str> {
    let i = args.iter().position(|a| a == "stage")?;
    args.get(i + 1).map(String::as_str)
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a stage process of this test's session.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

fn tracked(f: &RecordedFrame) -> bool {
    f.femoral.refined.is_some() && f.tibial.refined.is_some()
}

fn is_lost(f: &RecordedFrame) -> bool {
    [&f.femoral, &f.tibial].iter().any(|c| {
        c.failure
            .as_deref()
            .is_some_and(fluorotrack::pipeline::soak::is_lost_failure)
    })
}

/// `/kinematics/filtered` across the kill: the session's filter over `/kinematics`, bridging
/// the lost frames and restarted where a frame's note says its warm start was re-initialised
/// (the recorder ran throughout).
fn check_filtered_kinematics(frames: &[RecordedFrame]) {
    let mut filter = KinematicsFilter::new(&KinematicsFilterParams::default());
    let mut compared = 0;
    for f in frames {
        if f.diagnostics
            .note
            .as_deref()
            .is_some_and(|n| n.contains("re-initialised"))
        {
            filter.reset();
        }
        assert_eq!(
            f.kinematics.is_some(),
            f.kinematics_filtered.is_some(),
            "frame {}",
            f.frame_index
        );
        let (Some(measured), Some(got)) = (f.kinematics, f.kinematics_filtered) else {
            continue;
        };
        let want = filter.update(f.capture_time_ns, &measured).as_rad_mm();
        for (w, g) in want.iter().zip(got.as_rad_mm()) {
            assert!(
                (w - g).abs() < 1e-9,
                "frame {}: filtered {got:?}, expected {want:?}",
                f.frame_index
            );
        }
        compared += 1;
    }
    assert!(compared > 0, "no frame with filtered kinematics");
}

struct Outcome {
    frames: Vec<RecordedFrame>,
    /// Messages on the raw-frame topic.
    raw_frames: u64,
    python: serde_json::Value,
    _dir: tempfile::TempDir,
}

/// Runs a session, kills stage `name` once the stream has run for `after`, and checks what
/// every kill must give: a restart within 1 s, a valid recording, no process left.
fn kill_mid_run(name: &str, after: Duration) -> Outcome {
    let _one_at_a_time = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("killed.mcap");
    let mut session = Session::start(dir.path(), &out);
    session.wait_streaming();
    std::thread::sleep(after);
    let victim = session
        .stage_pid(name)
        .unwrap_or_else(|| panic!("no {name} stage process:\n{}", session.stderr()));
    signal(victim, libc::SIGSTOP);
    std::thread::sleep(HOLD);
    signal(victim, libc::SIGKILL);
    let summary = session.wait();
    drop(session);

    let restarts = summary["supervisor"]["restarts"]
        .as_array()
        .expect("restarts in the summary");
    let mine: Vec<_> = restarts.iter().filter(|r| r["stage"] == name).collect();
    assert_eq!(mine.len(), 1, "restarts: {restarts:?}");
    assert!(
        mine[0]["exit"].as_str().unwrap_or("").contains('9'),
        "{mine:?}"
    );
    let restart_ms = mine[0]["restart_ms"].as_f64().expect("restart_ms");
    assert!(restart_ms <= 1000.0, "restart took {restart_ms} ms");
    assert_eq!(summary["supervisor"]["recorder_finished"], true);

    let python = support::official_reader(&out, &[]);
    let recording = TrackedRecording::open(&out).expect("the recording opens");
    let frames = recording.frames().expect("its frames decode");
    let raw_frames = recording.message_count(topics::RAW_FRAMES);
    let left = session_processes(&dir.path().join("runtime"));
    assert!(left.is_empty(), "processes left behind: {left:?}");
    Outcome {
        frames,
        raw_frames,
        python,
        _dir: dir,
    }
}

/// A stage in the middle of the pipeline: its frames are lost, named in `/diagnostics` and
/// `/log`, and the frames after them are tracked again.
fn check_lost_and_resumed(o: &Outcome, name: &str) {
    let lost: Vec<u64> = o
        .frames
        .iter()
        .filter(|f| is_lost(f))
        .map(|f| f.frame_index)
        .collect();
    assert!(
        !lost.is_empty(),
        "no frame recorded as lost after killing {name}"
    );
    let total = o
        .frames
        .last()
        .map_or(0, |f| f.diagnostics.lost_frames_total);
    assert_eq!(total, lost.len() as u64, "lost frames {lost:?}");
    for f in o.frames.iter().filter(|f| is_lost(f)) {
        assert!(
            f.diagnostics
                .note
                .as_deref()
                .is_some_and(|n| n.contains("lost")),
            "frame {}: {:?}",
            f.frame_index,
            f.diagnostics.note
        );
    }
    // The recorder's log names the first lost frame.
    let log = &o.python["topics"]["/log"];
    assert!(
        log["count"].as_u64().unwrap_or(0) >= lost.len() as u64,
        "{log}"
    );
    let first_log = log["first"]["message"].as_str().unwrap_or("");
    assert!(
        first_log.contains(&format!("frame {}", lost[0])),
        "first log line {first_log:?}, lost {lost:?}"
    );
    // The recorder holds each raw frame until the frame's results are in: a frame lost in
    // the pipeline is still written with its image.
    assert_eq!(
        o.raw_frames,
        o.frames.len() as u64,
        "raw frames recorded, of {} frames ({} lost)",
        o.frames.len(),
        lost.len()
    );
    let last_lost = *lost.last().unwrap_or(&0);
    let after: Vec<&RecordedFrame> = o
        .frames
        .iter()
        .filter(|f| f.frame_index > last_lost)
        .collect();
    let tracked_after = after.iter().filter(|f| tracked(f)).count();
    assert!(
        tracked_after >= 3 && tracked_after * 10 >= after.len() * 8,
        "after the lost frames {lost:?}: {tracked_after} of {} frames tracked",
        after.len()
    );
    check_filtered_kinematics(&o.frames);
}

#[test]
fn killing_the_tibial_registration_loses_a_few_frames_and_tracking_resumes() {
    let o = kill_mid_run("registration-tibial", Duration::from_millis(1000));
    check_lost_and_resumed(&o, "registration-tibial");
}

/// The tibial depth stage waits for the femoral refined pose of a frame whose tibial fit its
/// lateral-shift prior doubts: a killed femoral depth stage must not stall it for good.
#[test]
fn killing_the_femoral_depth_stage_loses_a_few_frames_and_tracking_resumes() {
    let o = kill_mid_run("depth-femoral", Duration::from_millis(1000));
    check_lost_and_resumed(&o, "depth-femoral");
}

#[test]
fn killing_the_contour_stage_loses_a_few_frames_and_tracking_resumes() {
    let o = kill_mid_run("contours", Duration::from_millis(1000));
    check_lost_and_resumed(&o, "contours");
}

#[test]
fn a_killed_recorder_salvages_its_file_and_records_the_rest() {
    // Past the first flush (once a second), so the killed recorder's file holds frames.
    let o = kill_mid_run("recorder", Duration::from_millis(2000));
    let indices: Vec<u64> = o.frames.iter().map(|f| f.frame_index).collect();
    // Frames from before the kill survived the salvage, in order, each once.
    assert_eq!(indices.first(), Some(&0), "{indices:?}");
    assert!(indices.windows(2).all(|w| w[0] < w[1]), "{indices:?}");
    // The frames that died with the old recorder are named: in the first frame written after
    // them (note, running total) and in /log.
    let gap = indices.windows(2).find(|w| w[1] > w[0] + 1);
    if let Some(&[a, b]) = gap {
        let f = &o.frames[indices.iter().position(|&i| i == b).unwrap_or(0)];
        let named = format!("frames {}–{} lost", a + 1, b - 1);
        assert!(
            f.diagnostics
                .note
                .as_deref()
                .is_some_and(|n| n.contains(&named)),
            "frame {b}: {:?}",
            f.diagnostics.note
        );
        // The running total counts the gap, and also the first frame after it when that
        // frame is lost itself (results published before the new recorder subscribed).
        let lost_written_up_to_b = o
            .frames
            .iter()
            .filter(|g| g.frame_index <= b && is_lost(g))
            .count() as u64;
        assert_eq!(
            f.diagnostics.lost_frames_total,
            b - a - 1 + lost_written_up_to_b,
            "frame {b}: {:?}",
            f.diagnostics.note
        );
        let log = o.python["topics"]["/log"]["first"]["message"]
            .as_str()
            .unwrap_or("");
        assert!(log.contains(&named), "{log:?}");
    }
    // And the resumed recorder recorded the end of the stream, tracked.
    assert_eq!(indices.last(), Some(&(FRAMES - 1)), "{indices:?}");
    let resumed_at = gap.map_or(0, |w| w[1]);
    let after: Vec<&RecordedFrame> = o
        .frames
        .iter()
        .filter(|f| f.frame_index >= resumed_at)
        .collect();
    let tracked_after = after.iter().filter(|f| tracked(f)).count();
    assert!(
        tracked_after >= 3 && tracked_after * 10 >= after.len() * 8,
        "after the restart: {tracked_after} of {} frames tracked",
        after.len()
    );
    let raw = o.python["topics"]["/fluoro/raw"]["count"]
        .as_u64()
        .unwrap_or(0);
    assert!(raw >= 3, "{raw} raw frames");
}

/// `kill -9` of the supervisor itself: no one is left to stop the stages, which run in process
/// groups of their own. The capture ends the stream as Ctrl-C would, the recorder finishes the
/// file with every frame the pipeline held, and every stage leaves.
#[test]
fn a_killed_supervisor_leaves_a_finished_recording_and_no_stage_behind() {
    let _one_at_a_time = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("orphaned.mcap");
    let mut session = Session::start(dir.path(), &out);
    session.wait_streaming();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        session.child.try_wait().ok().flatten().is_none(),
        "the stream ended before the supervisor was killed: give it more frames"
    );
    signal(session.child.id(), libc::SIGKILL);
    let _ = session.child.wait();
    let runtime = dir.path().join("runtime");
    let gone_by = Instant::now() + Duration::from_secs(30);
    while !session_processes(&runtime).is_empty() {
        assert!(
            Instant::now() < gone_by,
            "stages still running 30 s after their supervisor died: {:?}",
            session_processes(&runtime)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let frames = stopped_early(&out);
    let tracked_frames = frames.iter().filter(|f| tracked(f)).count();
    assert!(
        tracked_frames * 10 >= frames.len() * 9,
        "{tracked_frames} of {} frames tracked",
        frames.len()
    );
    support::official_reader(&out, &[]);
}

/// SIGHUP (the terminal closed, an ssh session dropped mid-trial) ends the session as Ctrl-C
/// does: the stream stops, the recording is finished, the run succeeds although its summary
/// has nowhere to go, and no stage is left.
#[test]
fn a_hangup_ends_the_session_and_finishes_the_recording() {
    let _one_at_a_time = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("hung_up.mcap");
    let mut session = Session::start(dir.path(), &out);
    session.wait_streaming();
    std::thread::sleep(Duration::from_millis(1500));
    signal(session.child.id(), libc::SIGHUP);
    let deadline = Instant::now() + RUN_TIMEOUT;
    let status = loop {
        if let Some(st) = session.child.try_wait().expect("waiting for the run") {
            break st;
        }
        assert!(
            Instant::now() < deadline,
            "the run did not end after SIGHUP"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status}:\n{}", session.stderr());
    let left = session_processes(&dir.path().join("runtime"));
    assert!(left.is_empty(), "processes left behind: {left:?}");
    stopped_early(&out);
}

/// The frames of a finished recording whose stream was stopped early: every frame up to where
/// it stopped was recorded, from 0 without a gap.
fn stopped_early(out: &Path) -> Vec<RecordedFrame> {
    let frames = TrackedRecording::open(out)
        .expect("the recording is finished")
        .frames()
        .expect("its frames decode");
    let indices: Vec<u64> = frames.iter().map(|f| f.frame_index).collect();
    assert!(
        !indices.is_empty() && (indices.len() as u64) < FRAMES,
        "{indices:?}"
    );
    assert_eq!(
        indices,
        (0..indices.len() as u64).collect::<Vec<_>>(),
        "frames missing"
    );
    frames
}
