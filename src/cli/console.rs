//! The terminal that progress bars and log lines share.
//!
//! A bar redraws itself in place on stderr; a log line written past it (by `tracing` in
//! this process, or by a stage process on the same stderr) lands inside the bar's line and
//! is drawn over at the next tick. Every bar of the binary is therefore shown through one
//! [`MultiProgress`], and every line on stderr is written above it, with the bars cleared
//! and redrawn around it. Where stderr is not a terminal the bars are hidden and lines go
//! straight through.

use std::io::{self, Write};
use std::sync::{Arc, OnceLock};

use indicatif::{MultiProgress, ProgressBar};

use fluorotrack::pipeline::supervisor::StageLogSink;

fn bars() -> &'static MultiProgress {
    static BARS: OnceLock<MultiProgress> = OnceLock::new();
    BARS.get_or_init(MultiProgress::new)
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
