//! What the core needs from the host to run fast: the CPU's features
//! ([`host_cpu`], detected at run time) and a parallel-for ([`Pool`], a
//! small persistent thread pool implementing [`engine_core::Parallel`]).
//!
//! ```no_run
//! # fn demo(model: &engine_core::Model, frame: &engine_core::Frame<'_>) -> Result<(), engine_core::InferError> {
//! use engine_std::threads::{host_options, Pool};
//! let pool = Pool::new(2);
//! let mut ws = engine_core::Workspace::with_threads(model, pool.threads());
//! let opts = host_options(Some(&pool));
//! let out = engine_core::infer_with(model, &mut ws, frame, &opts, None)?;
//! # let _ = out; Ok(()) }
//! ```

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use engine_core::{CpuFeatures, InferOptions, KernelMode, Parallel};

/// The CPU features of the machine this runs on (AVX2 + FMA + F16C, and
/// AVX-512F, on x86-64 when present; NEON on AArch64) and its data cache
/// sizes ([`crate::cpu_caches`]).
pub fn host_cpu() -> CpuFeatures {
    #[allow(unused_mut)]
    let mut cpu = CpuFeatures::compiled();
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2")
        && std::is_x86_feature_detected!("fma")
        && std::is_x86_feature_detected!("f16c")
    {
        // SAFETY: the three features were just detected on this CPU (which also
        // checks that the OS saves the YMM state).
        cpu = unsafe { cpu.with_avx2_fma_f16c() };
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: detected just now (the check includes the OS saving
            // the ZMM state).
            cpu = unsafe { cpu.with_avx512f() };
        }
    }
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("neon") {
        // SAFETY: Advanced SIMD was just detected on this CPU (already in
        // the baseline of every aarch64 Linux target, so this states
        // nothing new there).
        cpu = unsafe { cpu.with_neon() };
    }
    // Read once: the sizes choose the GEMM's blocking (never its results).
    static CACHES: std::sync::OnceLock<[usize; 3]> = std::sync::OnceLock::new();
    let [l1d, l2, l3] = *CACHES.get_or_init(crate::cpu_caches::host_caches);
    cpu.with_caches(l1d, l2, l3)
}

/// A words description of the kernels `mode` runs on this CPU.
pub fn kernels_name(mode: KernelMode) -> &'static str {
    match engine_core::Path::select(mode, host_cpu()) {
        engine_core::Path::Avx2Fma => "avx2+fma",
        engine_core::Path::Avx512 => "avx512f+avx2+fma",
        engine_core::Path::Neon => "neon",
        engine_core::Path::Portable => "portable",
        engine_core::Path::Reference => "reference",
    }
}

/// Inference options for this machine: detected CPU features, automatic
/// kernels, and `parallel` (None: the calling thread only).
pub fn host_options(parallel: Option<&dyn Parallel>) -> InferOptions<'_> {
    InferOptions { cpu: host_cpu(), kernels: KernelMode::Auto, parallel, ..InferOptions::default() }
}

/// A job published to the workers: the closure with its lifetime erased
/// and the shared index counter.
#[derive(Clone, Copy)]
struct Job {
    f: *const (dyn Fn(usize) + Sync + 'static),
    n: usize,
    next: *const AtomicUsize,
}

// SAFETY: the pointers are only dereferenced while `Pool::for_each` (which
// owns the pointees on its stack) waits for every worker to finish; the
// closure is `Sync` and the counter atomic.
unsafe impl Send for Job {}

#[derive(Default)]
struct State {
    job: Option<Job>,
    epoch: u64,
    running: usize,
    panicked: bool,
    quit: bool,
}

#[derive(Default)]
struct Shared {
    state: Mutex<State>,
    work: Condvar,
    done: Condvar,
    /// Mirrors `State::epoch` and `State::running`, for spinning without
    /// the lock: a frame makes a few hundred parallel calls, and waking a
    /// sleeping thread costs tens of microseconds on a VM.
    epoch: AtomicU64,
    running: AtomicUsize,
}

/// How long a thread polls for the next job (or for the workers to finish)
/// before sleeping on the condition variable.
const SPIN: std::time::Duration = std::time::Duration::from_micros(200);

/// Poll `ready` for up to [`SPIN`]; whether it became true.
fn spin_until(ready: impl Fn() -> bool) -> bool {
    let t0 = std::time::Instant::now();
    loop {
        for _ in 0..64 {
            if ready() {
                return true;
            }
            std::hint::spin_loop();
        }
        if t0.elapsed() >= SPIN {
            return ready();
        }
    }
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A worker never panics while holding the lock (closures run
        // outside it), so poisoning only means "keep going".
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A persistent pool of `threads - 1` workers; the calling thread works
/// too. `for_each` hands out indices through an atomic counter, so a
/// worker that is descheduled (a busy core) just takes fewer.
pub struct Pool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    threads: usize,
    /// Serializes concurrent `for_each` calls from several threads.
    call: Mutex<()>,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool").field("threads", &self.threads).finish()
    }
}

impl Pool {
    /// A pool of `threads` threads in all (at least 1; 1 spawns nothing).
    /// If the OS refuses a thread, the pool is smaller.
    pub fn new(threads: usize) -> Self {
        let shared = Arc::new(Shared::default());
        let mut workers = Vec::new();
        for i in 1..threads.max(1) {
            let sh = Arc::clone(&shared);
            match std::thread::Builder::new().name(format!("gaze-detr-{i}")).spawn(move || worker(&sh)) {
                Ok(h) => workers.push(h),
                Err(_) => break,
            }
        }
        let threads = workers.len() + 1;
        Self { shared, workers, threads, call: Mutex::new(()) }
    }

    /// Threads in all (workers + the caller).
    pub fn threads(&self) -> usize {
        self.threads
    }
}

fn run_indices(f: &(dyn Fn(usize) + Sync), n: usize, next: &AtomicUsize) {
    loop {
        let i = next.fetch_add(1, Ordering::Relaxed);
        if i >= n {
            break;
        }
        f(i);
    }
}

fn worker(sh: &Shared) {
    let mut seen = 0u64;
    loop {
        // The next job usually follows within microseconds.
        let _ = spin_until(|| sh.epoch.load(Ordering::Acquire) != seen);
        let job = {
            let mut st = sh.lock();
            loop {
                if st.quit {
                    return;
                }
                if st.epoch != seen {
                    seen = st.epoch;
                    if let Some(j) = st.job {
                        break j;
                    }
                }
                st = sh.work.wait(st).unwrap_or_else(|p| p.into_inner());
            }
        };
        // SAFETY: `for_each` published these pointers and does not return
        // (so the closure and counter stay alive) until `running` drops to
        // zero below.
        let (f, next) = unsafe { (&*job.f, &*job.next) };
        let ok = catch_unwind(AssertUnwindSafe(|| run_indices(f, job.n, next))).is_ok();
        let mut st = sh.lock();
        st.panicked |= !ok;
        st.running -= 1;
        sh.running.store(st.running, Ordering::Release);
        if st.running == 0 {
            sh.done.notify_all();
        }
    }
}

impl Parallel for Pool {
    fn threads(&self) -> usize {
        self.threads
    }

    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
        if self.workers.is_empty() || n <= 1 {
            for i in 0..n {
                f(i);
            }
            return;
        }
        let _call = self.call.lock().unwrap_or_else(|p| p.into_inner());
        let next = AtomicUsize::new(0);
        // SAFETY: only the lifetime is erased; the workers dereference the
        // pointer only until they decrement `running`, and this function
        // waits for `running == 0` before returning (also when the closure
        // panics: panics are caught on both sides first).
        let f_static =
            unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync), &'static (dyn Fn(usize) + Sync + 'static)>(f) };
        {
            let mut st = self.shared.lock();
            st.job = Some(Job { f: f_static, n, next: &next });
            st.epoch = st.epoch.wrapping_add(1);
            st.running = self.workers.len();
            st.panicked = false;
            self.shared.running.store(st.running, Ordering::Release);
            self.shared.epoch.store(st.epoch, Ordering::Release);
            self.shared.work.notify_all();
        }
        let mine = catch_unwind(AssertUnwindSafe(|| run_indices(f, n, &next)));
        let _ = spin_until(|| self.shared.running.load(Ordering::Acquire) == 0);
        let panicked = {
            let mut st = self.shared.lock();
            while st.running > 0 {
                st = self.shared.done.wait(st).unwrap_or_else(|p| p.into_inner());
            }
            st.job = None;
            st.panicked
        };
        if let Err(p) = mine {
            resume_unwind(p);
        }
        if panicked {
            // The closure panicked on a worker; the core never does (its
            // closures return errors), so this is a host-side bug.
            resume_unwind(Box::new("a gaze-detr pool task panicked"));
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shared.lock().quit = true;
        self.shared.work.notify_all();
        for h in self.workers.drain(..) {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_index_once_on_any_pool() {
        for threads in [1, 2, 3, 8] {
            let pool = Pool::new(threads);
            for n in [0, 1, 2, 7, 100] {
                let hits: Vec<AtomicUsize> = (0..n).map(|_| AtomicUsize::new(0)).collect();
                pool.for_each(n, &|i| {
                    hits[i].fetch_add(1, Ordering::Relaxed);
                });
                assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1), "threads {threads} n {n}");
            }
        }
    }
}
