//! Scoped-thread helpers for the work a stage splits across the machine's cores.

/// The result of a scoped thread. A panic in it is a bug, not input: re-raised here as on one
/// thread.
pub fn joined<R>(handle: std::thread::ScopedJoinHandle<'_, R>) -> R {
    match handle.join() {
        Ok(r) => r,
        Err(panic) => std::panic::resume_unwind(panic),
    }
}
