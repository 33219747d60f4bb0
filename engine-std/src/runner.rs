//! Frames in parallel (`--parallel-frames`): N std threads, each with its
//! own [`Worker`] (a workspace and a pool of `--threads` threads working
//! within its frames), the model shared by reference, results returned in
//! input order.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use engine_core::{InferOptions, Model, Parallel, Workspace};

use crate::threads::{host_options, Pool};

/// What one frame at a time needs: a workspace planned for `threads`
/// threads and the pool that runs them.
#[derive(Debug)]
pub struct Worker {
    pub ws: Workspace<'static>,
    pool: Pool,
}

impl Worker {
    /// A worker whose frames each run on `threads` threads (at least 1).
    pub fn new(model: &Model, threads: usize) -> Self {
        let pool = Pool::new(threads.max(1));
        Self { ws: Workspace::with_threads(model, pool.threads()), pool }
    }

    /// Threads working within a frame.
    pub fn threads(&self) -> usize {
        self.pool.threads()
    }

    /// The workspace and the host's inference options (this worker's pool
    /// when it has more than one thread).
    pub fn split(&mut self) -> (&mut Workspace<'static>, InferOptions<'_>) {
        let parallel: Option<&dyn Parallel> = if self.pool.threads() > 1 { Some(&self.pool) } else { None };
        (&mut self.ws, host_options(parallel))
    }
}

/// Run `work(worker, i)` for every `i` in `0..n` on `frames` threads (at
/// least 1, at most `n`), each with a [`Worker`] of `threads` threads.
/// `on_done` sees each result on the calling thread as soon as it is ready
/// (in completion order, e.g. for progress); the returned vector is in
/// input order.
pub fn run_indexed<T, F, D>(model: &Model, n: usize, frames: usize, threads: usize, work: F, mut on_done: D) -> Vec<T>
where
    T: Send,
    F: Fn(&mut Worker, usize) -> T + Sync,
    D: FnMut(usize, &T),
{
    let frames = frames.clamp(1, n.max(1));
    let next = AtomicUsize::new(0);
    let mut slots: Vec<Option<T>> = (0..n).map(|_| None).collect();
    std::thread::scope(|s| {
        let (tx, rx) = mpsc::channel::<(usize, T)>();
        for _ in 0..frames {
            let tx = tx.clone();
            let (next, work) = (&next, &work);
            s.spawn(move || {
                let mut worker = Worker::new(model, threads);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let r = work(&mut worker, i);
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
