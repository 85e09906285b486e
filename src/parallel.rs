//! Scoped-thread helpers for the work a stage splits across the machine's cores.

/// The result of a scoped thread. A panic in it is a bug, not input: re-raised here as on one
/// thread.
pub fn joined<R>(handle: std::thread::ScopedJoinHandle<'_, R>) -> R {
    match handle.join() {
        Ok(r) => r,
        Err(panic) => std::panic::resume_unwind(panic),
    }
}

/// `f(k, item)` of every item, in order, the items dealt in turn to this thread and one
/// other scoped thread (neighbouring items often cost alike, so each thread gets half of the
/// work). Each result is computed as on one thread; only where it is computed differs.
pub fn map_on_two_threads<T: Sync, R: Send>(
    items: &[T],
    f: impl Fn(usize, &T) -> R + Sync,
) -> Vec<R> {
    if items.len() < 2 {
        return items.iter().enumerate().map(|(k, t)| f(k, t)).collect();
    }
    let f = &f;
    let dealt = |parity: usize| -> Vec<R> {
        items
            .iter()
            .enumerate()
            .skip(parity)
            .step_by(2)
            .map(|(k, t)| f(k, t))
            .collect()
    };
    let (even, odd) = std::thread::scope(|s| {
        let odd = s.spawn(|| dealt(1));
        (dealt(0), joined(odd))
    });
    let mut out = Vec::with_capacity(items.len());
    let mut odd = odd.into_iter();
    for r in even {
        out.push(r);
        out.extend(odd.next());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_threads_give_the_results_in_order() {
        for n in [0, 1, 2, 3, 8, 37] {
            let items: Vec<usize> = (0..n).map(|k| k * 10).collect();
            let got = map_on_two_threads(&items, |k, &v| (k, v + 1, std::thread::current().id()));
            assert_eq!(got.len(), n);
            for (k, &(i, v, _)) in got.iter().enumerate() {
                assert_eq!((i, v), (k, k * 10 + 1));
            }
            if n >= 2 {
                assert_ne!(got[0].2, got[1].2, "the odd items run on another thread");
            }
        }
    }
}
