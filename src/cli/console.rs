//! The terminal that progress bars and log lines share.
//!
//! A bar redraws itself in place on stderr; a log line written past it (by `tracing` in
//! this process, or by a stage process on the same stderr) lands inside the bar's line and
//! is drawn over at the next tick. Every bar of the binary is therefore shown through one
//! [`MultiProgress`], and every line on stderr is written above it, with the bars cleared
//! and redrawn around it. Where stderr is not a terminal the bars are hidden and lines go
//! straight through.

use std::io::{self, Write};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, OnceLock};

use anyhow::Context;

use indicatif::{MultiProgress, ProgressBar};

use fluorotrack::pipeline::supervisor::StageLogSink;

fn bars() -> &'static MultiProgress {
    static BARS: OnceLock<MultiProgress> = OnceLock::new();
    BARS.get_or_init(MultiProgress::new)
}

/// Sets `stop` on SIGTERM, SIGINT and SIGHUP: a session ends its stream, finishes its
/// recording and says how it went. SIGHUP is a closed terminal (a dropped ssh session
/// mid-trial): stdout and stderr are pointed at `/dev/null` at once, so that the summary and
/// log lines that terminal can no longer take do not fail the run (a write to a hung-up
/// terminal fails, and `println!` panics on it).
pub fn stop_on_signals(stop: &Arc<AtomicBool>) -> anyhow::Result<()> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    for sig in [SIGTERM, SIGINT, SIGHUP] {
        signal_hook::flag::register(sig, Arc::clone(stop)).context("installing signal handlers")?;
    }
    // SAFETY: the handler calls only open, dup2 and close, which are async-signal-safe, and
    // touches no memory of the program.
    unsafe {
        signal_hook::low_level::register(SIGHUP, || {
            let fd = libc::open(c"/dev/null".as_ptr(), libc::O_WRONLY);
            if fd >= 0 {
                libc::dup2(fd, 1);
                libc::dup2(fd, 2);
                libc::close(fd);
            }
        })
    }
    .context("installing the hang-up handler")?;
    Ok(())
}

/// Shows `bar` on the console, below the log lines.
pub fn show(bar: ProgressBar) -> ProgressBar {
    bars().add(bar)
}

/// Writes `text` (whole lines) to stderr above the bars.
pub fn write_stderr(text: &[u8]) {
    bars().suspend(|| {
        let mut err = io::stderr().lock();
        // A log line that cannot be written has nowhere else to go.
        let _ = err.write_all(text);
        let _ = err.flush();
    });
}

/// stderr for `tracing`: each event is written in one call, above the bars.
pub struct Stderr;

impl Write for Stderr {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        write_stderr(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// The stage processes' lines, passed on above the bars.
pub fn stage_log() -> StageLogSink {
    Arc::new(write_stderr)
}
