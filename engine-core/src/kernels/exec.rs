//! How kernels run: which code path ([`KernelMode`] and [`CpuFeatures`]),
//! on how many threads ([`Parallel`]), with which per-thread scratch
//! ([`Scratch`]). An [`Exec`] bundles the three for one call.
//!
//! # CPU features
//!
//! The core is `no_std` and does not probe the CPU. The host states what
//! the CPU can do: `engine-std` detects it at run time
//! (`is_x86_feature_detected!`, `is_aarch64_feature_detected!`) and
//! firmware knows its part. The fast
//! kernels are compiled with `#[target_feature(enable = "avx2,fma")]` (and
//! F16C for f16 weights; `avx512f` for the AVX-512 GEMM, sampling and
//! softmax), so one binary built for baseline x86-64 serves CPUs with and
//! without them; they run only when [`CpuFeatures`] says the CPU has them.
//! Stating a feature the CPU lacks is undefined behaviour (an illegal
//! instruction at best), which is why [`CpuFeatures::with_avx2_fma_f16c`]
//! and [`CpuFeatures::with_avx512f`] are `unsafe`; the safe
//! constructors never claim more than the compiler was told
//! ([`CpuFeatures::compiled`]).
//!
//! On AArch64, NEON (Advanced SIMD, with fused multiply-add and the
//! half-to-single `fcvtl`) is part of the base architecture for every
//! `aarch64-*-linux` / `-android` / `-darwin` target, so
//! [`CpuFeatures::compiled`] already states it there and the NEON kernels
//! ([`Path::Neon`]) run by default; [`CpuFeatures::with_neon`] is for
//! targets built without it (`aarch64-unknown-none-softfloat` and the
//! like, whose host knows better).
//!
//! # Kernel modes
//!
//! * [`KernelMode::Auto`] (default): the fastest path the stated features
//!   allow (the AVX-512F GEMM with AVX2 + FMA elsewhere when both are
//!   stated, AVX2 + FMA microkernels when only those are; NEON on
//!   AArch64; otherwise the portable path).
//! * [`KernelMode::Portable`]: the same packed, blocked algorithms with plain
//!   Rust microkernels that LLVM vectorises for the compile target (no
//!   `unsafe` SIMD, no FMA contraction).
//! * [`KernelMode::Reference`]: the naive loops (`*_reference`), exact libm
//!   `expf`, scalar sampling: slow, obviously correct, the oracle for tests.
//!
//! Results differ between modes by rounding only (FMA vs. multiply-add, a
//! polynomial `exp` vs. libm). Within one mode, results are bit-identical for
//! any thread count and any [`Parallel`] implementation: work is split over
//! outputs only, never over a reduction, and every output element is
//! computed by the same instruction sequence wherever its tile falls.
//!
//! # Threads
//!
//! [`Parallel`] is the host's parallel-for. The core never trusts it for
//! memory safety: tasks are claimed through an atomic counter (so a task
//! runs exactly once even if the host calls the closure too often, in any
//! order, on any thread), tasks the host never got to are run on the calling
//! thread afterwards, and each running task holds one of the
//! [`Scratch`] slots through an atomic flag. The atomic counter is also
//! what balances load: a worker that is descheduled (a busy core) simply
//! claims fewer tasks.

use super::KernelError;
use crate::mem::Mem;
#[cfg(feature = "alloc")]
use alloc::vec;
use core::fmt;
use core::marker::PhantomData;
use core::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// What the CPU running the inference can do, as stated by the host.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct CpuFeatures {
    avx2_fma: bool,
    avx512f: bool,
    neon: bool,
    /// Data cache sizes in bytes (L1d, L2, L3 per core or shared), 0 where
    /// unknown: they choose the GEMM's blocking ([`super::packed::Blocking`]),
    /// never its results.
    caches: [u32; 3],
}

impl CpuFeatures {
    /// No optional feature: the portable path.
    pub const fn none() -> Self {
        Self { avx2_fma: false, avx512f: false, neon: false, caches: [0; 3] }
    }

    /// Exactly what this crate was compiled for (`-C target-feature` /
    /// `-C target-cpu`): always true of the CPU the binary runs on.
    pub const fn compiled() -> Self {
        Self {
            avx2_fma: cfg!(all(
                target_arch = "x86_64",
                target_feature = "avx2",
                target_feature = "fma",
                target_feature = "f16c"
            )),
            avx512f: cfg!(all(
                target_arch = "x86_64",
                target_feature = "avx2",
                target_feature = "fma",
                target_feature = "f16c",
                target_feature = "avx512f"
            )),
            neon: cfg!(all(target_arch = "aarch64", target_feature = "neon")),
            caches: [0; 3],
        }
    }

    /// Also claim AVX2, FMA and F16C (x86-64; ignored on other
    /// architectures). The three come together on every x86-64 CPU with
    /// AVX2 (F16C widens f16 weights, see `kernels::f16`).
    ///
    /// # Safety
    /// The CPU that runs inference with these features must support AVX2,
    /// FMA and F16C (and the OS must save the YMM registers), e.g. as
    /// reported by `is_x86_feature_detected!` for "avx2", "fma" and "f16c".
    #[must_use]
    pub const unsafe fn with_avx2_fma_f16c(self) -> Self {
        Self { avx2_fma: cfg!(target_arch = "x86_64"), ..self }
    }

    /// Also claim AVX-512F (x86-64; ignored on other architectures). It
    /// is used only together with AVX2 + FMA + F16C
    /// ([`with_avx2_fma_f16c`](Self::with_avx2_fma_f16c)): the GEMM then
    /// runs 6 x 32 ZMM tiles and the sampling and softmax 16 lanes, with
    /// the AVX2 path's bits; every other kernel stays on AVX2.
    ///
    /// # Safety
    /// The CPU that runs inference with these features must support
    /// AVX-512F (and the OS must save the ZMM and mask registers), e.g. as
    /// reported by `is_x86_feature_detected!("avx512f")`.
    #[must_use]
    pub const unsafe fn with_avx512f(self) -> Self {
        Self { avx512f: cfg!(target_arch = "x86_64"), ..self }
    }

    /// Also claim NEON (AArch64 Advanced SIMD; ignored on other
    /// architectures): the GEMM microkernel, the f16 widening (`fcvtl`),
    /// the sampling and the softmax then run as 128-bit vector code with
    /// fused multiply-adds, giving the AVX2 path's bits (see
    /// [`Path::Neon`]). Already stated by [`compiled`](Self::compiled) on
    /// every AArch64 target that has NEON in its baseline.
    ///
    /// # Safety
    /// The CPU that runs inference with this feature must implement
    /// Advanced SIMD and floating point (and the OS must enable them), e.g.
    /// as reported by `is_aarch64_feature_detected!("neon")`.
    #[must_use]
    pub const unsafe fn with_neon(self) -> Self {
        Self { neon: cfg!(target_arch = "aarch64"), ..self }
    }

    /// State the data cache sizes in bytes: the level-1 data cache and the
    /// level-2 cache of one core, and the level-3 cache (0 for a level the
    /// CPU lacks or the host does not know). They choose the GEMM's block
    /// sizes (issue 21: a `KC x 16` micro-panel of `B` in half of L1, a
    /// `KC x NC` block of a weight in half of L2); results never depend on
    /// them, so a wrong statement costs speed only. Unstated, the blocking
    /// is the one measured best on a 32 KiB L1d / 512 KiB L2 core (AMD Zen 3),
    /// which also suits larger caches. `engine_std::threads::host_cpu` reads
    /// them with CPUID (x86-64) or from sysfs (Linux).
    #[must_use]
    pub const fn with_caches(self, l1d: usize, l2: usize, l3: usize) -> Self {
        Self { caches: [sat_u32(l1d), sat_u32(l2), sat_u32(l3)], ..self }
    }

    /// The stated cache sizes in bytes `[L1d, L2, L3]` (0: unknown).
    pub const fn caches(&self) -> [usize; 3] {
        [self.caches[0] as usize, self.caches[1] as usize, self.caches[2] as usize]
    }

    /// Whether AVX2 + FMA may be used.
    pub const fn avx2_fma(&self) -> bool {
        self.avx2_fma
    }

    /// Whether the AVX-512 GEMM may be used (AVX-512F and AVX2 + FMA + F16C
    /// stated).
    pub const fn avx512f(&self) -> bool {
        self.avx512f && self.avx2_fma
    }

    /// Whether the NEON kernels may be used (AArch64).
    pub const fn neon(&self) -> bool {
        self.neon
    }
}

/// `v`, or `u32::MAX` for larger values (cache sizes past 4 GiB).
const fn sat_u32(v: usize) -> u32 {
    if v > u32::MAX as usize {
        u32::MAX
    } else {
        v as u32
    }
}

impl Default for CpuFeatures {
    /// [`CpuFeatures::compiled`].
    fn default() -> Self {
        Self::compiled()
    }
}

impl fmt::Debug for CpuFeatures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CpuFeatures")
            .field("avx2_fma", &self.avx2_fma)
            .field("avx512f", &self.avx512f)
            .field("neon", &self.neon)
            .field("caches", &self.caches)
            .finish()
    }
}

/// Which kernels run (see the module documentation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum KernelMode {
    /// The fastest path the stated [`CpuFeatures`] allow.
    #[default]
    Auto,
    /// Packed/blocked kernels with plain-Rust microkernels (no explicit SIMD).
    Portable,
    /// The AVX2 + FMA kernels even where AVX-512F is stated (the same bits
    /// as `Auto` there, slower); the portable path without AVX2.
    Avx2,
    /// The naive reference loops (the test oracle).
    Reference,
}

/// The code path an [`Exec`] resolved to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Path {
    /// AVX2 + FMA microkernels.
    Avx2Fma,
    /// The AVX2 + FMA path with the GEMM on 6 x 32 AVX-512F tiles and
    /// 16-lane sampling and softmax. Bit for bit the same results as
    /// [`Path::Avx2Fma`]: every output element gets the same operations in
    /// the same order (the GEMM's FMA chains, the softmax's eight-lane sum),
    /// only more of them per instruction.
    Avx512,
    /// AArch64 NEON: the 6 x 16 GEMM tile in 24 Q-register accumulators,
    /// f16 weights widened with `fcvtl`, 4-lane sampling and softmax. Every
    /// output element gets the operations of the AVX2 path in its order
    /// (the GEMM's and the sampling's FMA chains, the softmax's `exp` with
    /// its FMAs and its eight-lane sum), so the same bits as
    /// [`Path::Avx2Fma`] on x86-64; not the bits of [`Path::Portable`],
    /// which multiplies and adds separately (the difference is rounding).
    Neon,
    /// Plain-Rust microkernels.
    Portable,
    /// Naive loops.
    Reference,
}

impl Path {
    /// Resolve a mode against the stated features.
    pub fn select(mode: KernelMode, cpu: CpuFeatures) -> Self {
        match mode {
            KernelMode::Reference => Self::Reference,
            KernelMode::Portable => Self::Portable,
            KernelMode::Avx2 if cpu.avx2_fma() => Self::Avx2Fma,
            KernelMode::Avx2 => Self::Portable,
            KernelMode::Auto if cpu.avx512f() => Self::Avx512,
            KernelMode::Auto if cpu.avx2_fma() => Self::Avx2Fma,
            KernelMode::Auto if cpu.neon() => Self::Neon,
            KernelMode::Auto => Self::Portable,
        }
    }

    /// Whether the GEMM runs an explicit-SIMD FMA microkernel (AVX2,
    /// AVX-512 or NEON), which reads a row-major `A` in place; the
    /// portable one reads it packed.
    pub(crate) const fn simd_gemm(self) -> bool {
        matches!(self, Self::Avx2Fma | Self::Avx512 | Self::Neon)
    }

    /// Whether the AVX2 + FMA (+ F16C) kernels may run: [`Path::Avx2Fma`]
    /// and [`Path::Avx512`], which uses them outside the GEMM.
    pub const fn avx2(self) -> bool {
        matches!(self, Self::Avx2Fma | Self::Avx512)
    }
}

/// The host's parallel-for.
///
/// `for_each(n, f)` must call `f(i)` for `i` in `0..n` and return when every
/// call has returned; calls may run concurrently on up to
/// [`threads`](Parallel::threads) threads (the calling thread included), in
/// any order. The core stays memory-safe and correct even if an
/// implementation calls `f` fewer or more times (see the module docs), but
/// only a faithful one gives the speed-up.
pub trait Parallel: Sync {
    /// How many calls may run at once (at least 1).
    fn threads(&self) -> usize;
    /// Run `f(0) .. f(n-1)`, possibly in parallel; return when all are done.
    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync));
}

/// The calling thread only.
#[derive(Clone, Copy, Debug, Default)]
pub struct Sequential;

impl Parallel for Sequential {
    fn threads(&self) -> usize {
        1
    }
    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
        for i in 0..n {
            f(i);
        }
    }
}

/// Floats of one scratch slot: one packed `A` block (`MC x KC`) and one
/// packed `B` block (`KC x NC`) of the GEMM driver, 64-byte aligned.
pub const SLOT_FLOATS: usize = super::packed::SLOT_FLOATS;

/// Most threads one [`Scratch`] serves (its busy flags are a fixed array,
/// so scratch in caller memory needs no allocation).
pub const MAX_SLOTS: usize = 256;

/// Per-thread scratch for the packed kernels: `slots` regions of
/// [`SLOT_FLOATS`] floats, planned once (allocated, or in caller memory).
pub struct Scratch<'m> {
    buf: Mem<'m, f32>,
    /// First 64-byte-aligned float of `buf`.
    base: usize,
    busy: [AtomicBool; MAX_SLOTS],
    slots: usize,
}

#[cfg(feature = "alloc")]
impl Scratch<'static> {
    /// Scratch for up to `threads` concurrent tasks (at least one slot, at
    /// most [`MAX_SLOTS`]).
    pub fn new(threads: usize) -> Self {
        let slots = threads.clamp(1, MAX_SLOTS);
        Self::over(Mem::Owned(vec![0.0f32; Self::floats(slots)]), slots)
    }
}

impl<'m> Scratch<'m> {
    /// Floats the scratch of `threads` threads takes (slots plus 16 floats
    /// of alignment slack).
    pub fn floats(threads: usize) -> usize {
        threads.clamp(1, MAX_SLOTS) * SLOT_FLOATS + 16
    }

    /// Scratch for up to `threads` tasks in `buf` (at least
    /// [`floats`](Self::floats)`(threads)` long).
    pub fn in_slice(threads: usize, buf: &'m mut [f32]) -> Result<Self, KernelError> {
        let slots = threads.clamp(1, MAX_SLOTS);
        super::at_least("scratch", "buffer (slots * SLOT_FLOATS + 16)", Self::floats(slots), buf.len())?;
        Ok(Self::over(Mem::Borrowed(buf), slots))
    }

    pub(crate) fn over(buf: Mem<'m, f32>, slots: usize) -> Self {
        let base = buf.as_ptr().align_offset(64).min(15);
        Self { buf, base, busy: [const { AtomicBool::new(false) }; MAX_SLOTS], slots }
    }

    /// Number of slots (the most threads that can work at once).
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.buf.len() * 4 + MAX_SLOTS
    }
}

impl fmt::Debug for Scratch<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Scratch").field("slots", &self.slots()).finish()
    }
}

/// Shared handle on the scratch slots of one [`Exec`].
struct Slots<'a> {
    ptr: *mut f32,
    busy: &'a [AtomicBool],
    _m: PhantomData<&'a mut [f32]>,
}

// SAFETY: the raw pointer is only turned into a slice while the slot's
// `busy` flag is held (acquired with a compare-exchange, released after the
// slice is dropped), so at most one thread touches a slot at a time.
unsafe impl Sync for Slots<'_> {}

impl Slots<'_> {
    /// Run `f` with exclusive use of a free slot; `None` if every slot is
    /// taken.
    fn with_free<R>(&self, f: impl FnOnce(&mut [f32]) -> R) -> Option<R> {
        for (i, flag) in self.busy.iter().enumerate() {
            if flag.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).is_ok() {
                // SAFETY: slot i spans floats i*SLOT_FLOATS .. (i+1)*SLOT_FLOATS
                // past `ptr`, inside the buffer (`Scratch::new` allocated
                // slots * SLOT_FLOATS + 16 floats and `base` <= 15); holding
                // the flag makes this the only live reference to it; the
                // exclusive borrow of the `Scratch` in `Exec::new` keeps the
                // buffer alive and unaliased for 'a.
                let s = unsafe { core::slice::from_raw_parts_mut(self.ptr.add(i * SLOT_FLOATS), SLOT_FLOATS) };
                let r = f(s);
                flag.store(false, Ordering::Release);
                return Some(r);
            }
        }
        None
    }
}

/// Everything a kernel call needs to know about how to run.
pub struct Exec<'a> {
    path: Path,
    blocking: super::packed::Blocking,
    par: &'a dyn Parallel,
    slots: Slots<'a>,
}

impl fmt::Debug for Exec<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Exec").field("path", &self.path).field("threads", &self.threads()).finish()
    }
}

impl<'a> Exec<'a> {
    /// Resolve `mode` against `cpu`; run parallel loops through `par` on at
    /// most `scratch.slots()` threads at once.
    pub fn new(mode: KernelMode, cpu: CpuFeatures, par: &'a dyn Parallel, scratch: &'a mut Scratch<'_>) -> Self {
        let busy = &scratch.busy[..scratch.slots.min(MAX_SLOTS)];
        // SAFETY: `base` <= 15 < buf.len() (the buffer has 16 spare floats).
        let ptr = unsafe { scratch.buf.as_mut_ptr().add(scratch.base) };
        for f in busy {
            f.store(false, Ordering::Relaxed);
        }
        let blocking = super::packed::Blocking::for_cpu(cpu);
        Self { path: Path::select(mode, cpu), blocking, par, slots: Slots { ptr, busy, _m: PhantomData } }
    }

    /// The GEMM block sizes chosen from the stated caches.
    pub(crate) fn blocking(&self) -> super::packed::Blocking {
        self.blocking
    }

    /// The resolved code path.
    pub fn path(&self) -> Path {
        self.path
    }

    /// Threads that can work at once (host threads, capped by the slots).
    pub fn threads(&self) -> usize {
        self.par.threads().clamp(1, self.slots.busy.len())
    }

    /// Run `body(task, slot)` for every task in `0..n`, each exactly once,
    /// in parallel where the host allows; `slot` is [`SLOT_FLOATS`] floats
    /// of exclusive scratch.
    pub(crate) fn run(&self, n: usize, body: &(dyn Fn(usize, &mut [f32]) + Sync)) {
        if n == 0 {
            return;
        }
        let next = AtomicUsize::new(0);
        let work = |_: usize| {
            // A worker takes a slot, then claims tasks until none is left.
            let _ = self.slots.with_free(|slot| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                body(i, slot);
            });
        };
        let workers = self.threads().min(n);
        if workers > 1 {
            self.par.for_each(workers, &work);
        }
        // Whatever the host did not run (or everything, sequentially).
        work(0);
    }
}

impl Exec<'_> {
    /// Split `out` into consecutive chunks of `chunk` elements (the last
    /// may be shorter) and run `body(index, chunk)` for each, in parallel
    /// where the host allows.
    pub fn for_chunks(&self, out: &mut [f32], chunk: usize, body: &(dyn Fn(usize, &mut [f32]) + Sync)) {
        let chunk = chunk.max(1);
        let n = out.len().div_ceil(chunk);
        let shared = SharedMut::new(out);
        self.run(n, &|i, _slot| {
            // SAFETY: task i owns elements i*chunk .. (i+1)*chunk, disjoint
            // from every other task's, and each task runs once.
            let part = unsafe { shared.part(i * chunk, chunk) };
            body(i, part);
        });
    }
}

/// The body of [`Exec::try_for_chunks`]: chunk index and chunk in, the
/// kernel's error out.
pub type ChunkBody<'b> = dyn Fn(usize, &mut [f32]) -> Result<(), KernelError> + Sync + 'b;

impl Exec<'_> {
    /// [`for_chunks`](Self::for_chunks) for a body that can fail: returns
    /// the error of the failing chunk with the lowest index. Parallel tasks
    /// only record which chunks failed; that chunk's body is then run once
    /// more on the calling thread to obtain its error (kernels check their
    /// shapes before they write, so the second run fails the same way
    /// without touching the output).
    pub fn try_for_chunks(&self, out: &mut [f32], chunk: usize, body: &ChunkBody<'_>) -> Result<(), KernelError> {
        let first = core::sync::atomic::AtomicUsize::new(usize::MAX);
        self.for_chunks(out, chunk, &|i, part| {
            if body(i, part).is_err() {
                first.fetch_min(i, core::sync::atomic::Ordering::Relaxed);
            }
        });
        let i = first.into_inner();
        match out.chunks_mut(chunk.max(1)).nth(i) {
            Some(part) => body(i, part),
            None => Ok(()),
        }
    }
}

/// Disjoint mutable access to parts of one slice from parallel tasks.
pub(crate) struct SharedMut<'a> {
    ptr: *mut f32,
    len: usize,
    _m: PhantomData<&'a mut [f32]>,
}

// SAFETY: only hands out slices through `part`, whose contract requires the
// callers to request disjoint ranges.
unsafe impl Sync for SharedMut<'_> {}

impl<'a> SharedMut<'a> {
    pub(crate) fn new(s: &'a mut [f32]) -> Self {
        Self { ptr: s.as_mut_ptr(), len: s.len(), _m: PhantomData }
    }

    /// The raw base pointer and length (for kernels writing strided tiles).
    pub(crate) fn raw(&self) -> (*mut f32, usize) {
        (self.ptr, self.len)
    }

    /// The same slice from element `start` on (clamped to its end): for a
    /// kernel whose tile offsets count from a block's origin. Creates no
    /// reference; the disjointness contract of the writes carries over.
    pub(crate) fn offset(&self, start: usize) -> SharedMut<'a> {
        let start = start.min(self.len);
        SharedMut { ptr: self.ptr.wrapping_add(start), len: self.len - start, _m: PhantomData }
    }

    /// `start..start+len` of the slice (clamped to its end).
    ///
    /// # Safety
    /// No two live results may overlap (tasks claim disjoint ranges).
    #[allow(clippy::mut_from_ref)] // the point of the type; see the contract
    pub(crate) unsafe fn part(&self, start: usize, len: usize) -> &'a mut [f32] {
        let start = start.min(self.len);
        let len = len.min(self.len - start);
        // SAFETY: start + len <= self.len, inside the borrowed slice;
        // disjointness is the caller's contract.
        unsafe { core::slice::from_raw_parts_mut(self.ptr.add(start), len) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs tasks in reverse order, so "first failing" cannot mean "first
    /// run".
    struct Backwards;
    impl Parallel for Backwards {
        fn threads(&self) -> usize {
            2
        }
        fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
            for i in (0..n).rev() {
                f(i);
            }
        }
    }

    #[test]
    fn try_for_chunks_returns_the_lowest_failing_chunks_error() {
        let mut slots = Scratch::new(2);
        let ex = Exec::new(KernelMode::Portable, CpuFeatures::compiled(), &Backwards, &mut slots);
        let mut data = [0.0f32; 10];
        // Chunks 1 and 3 fail with errors that name them; chunk 0, 2, 4 write.
        let body = |i: usize, part: &mut [f32]| -> Result<(), KernelError> {
            if i % 2 == 1 {
                return Err(KernelError::Shape { kernel: "test", what: "odd chunk", expected: i, got: part.len() });
            }
            part.fill(i as f32 + 1.0);
            Ok(())
        };
        let e = ex.try_for_chunks(&mut data, 2, &body);
        assert_eq!(e, Err(KernelError::Shape { kernel: "test", what: "odd chunk", expected: 1, got: 2 }));
        assert_eq!(data, [1.0, 1.0, 0.0, 0.0, 3.0, 3.0, 0.0, 0.0, 5.0, 5.0]);
        assert_eq!(ex.try_for_chunks(&mut data, 2, &|_, _| Ok(())), Ok(()));
    }
}
