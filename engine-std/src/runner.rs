//! Frames in parallel: N std threads, each with its own [`Workspace`], the
//! model shared by reference, results returned in input order.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use engine_core::{Model, Workspace};

/// Run `work(workspace, i)` for every `i` in `0..n` on `threads` threads
/// (at least 1, at most `n`). `on_done` sees each result on the calling
/// thread as soon as it is ready (in completion order, e.g. for progress);
/// the returned vector is in input order.
pub fn run_indexed<T, F, D>(model: &Model, n: usize, threads: usize, work: F, mut on_done: D) -> Vec<T>
where
    T: Send,
    F: Fn(&mut Workspace, usize) -> T + Sync,
    D: FnMut(usize, &T),
{
    let threads = threads.clamp(1, n.max(1));
    let next = AtomicUsize::new(0);
    let mut slots: Vec<Option<T>> = (0..n).map(|_| None).collect();
    std::thread::scope(|s| {
        let (tx, rx) = mpsc::channel::<(usize, T)>();
        for _ in 0..threads {
            let tx = tx.clone();
            let (next, work) = (&next, &work);
            s.spawn(move || {
                let mut ws = Workspace::new(model);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let r = work(&mut ws, i);
                    if tx.send((i, r)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        for (i, r) in rx {
            on_done(i, &r);
            if let Some(slot) = slots.get_mut(i) {
                *slot = Some(r);
            }
        }
    });
    slots.into_iter().flatten().collect()
}
