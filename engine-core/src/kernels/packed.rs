//! Packed, blocked, multi-threaded GEMM: `C = A B (+ bias) (+ residual)
//! (ReLU)`, with `C` row-major (`m x n`, row stride `ldc`).
//!
//! Blocking (BLIS order): for each `KC`-deep slab of `k`, a block of `B`
//! (`KC x NC`, as 16-wide panels) and a block of `A` (`MC x KC`, as 6-row
//! panels) are packed, and every 6 x 16 tile of the block product is one
//! microkernel call (the private `micro` module) with the `B` micro-panel in L1 and
//! the `A` block in L2. Weights are packed once at load ([`PackedA`] for
//! convolution weights, [`PackedB`] for linear weights); activations are
//! packed per call into the [`Scratch`](super::Scratch) slot of the thread
//! doing the work, so a call never allocates.
//!
//! Operands: `A` is a row-major matrix ([`AOp::Rows`]) or prepacked;
//! `B` is row-major `k x n` ([`BOp::Kn`]), `n x k` ([`BOp::Nk`], i.e. a
//! transposed matrix such as a `Linear` weight), prepacked, or the implicit
//! patch matrix of a convolution ([`BOp::Patches`], packed straight from
//! the image: no im2col buffer).
//!
//! Threads: tasks split the *output* (row blocks when `B` is prepacked,
//! column blocks when `A` is, both otherwise); the `k` loop and its order
//! are the same for every task, so results do not depend on the split.
//! [`Path::Reference`] runs a naive triple loop instead (bias first, then
//! products in increasing `p`, then the residual, then ReLU).

use super::exec::{Exec, Path, SharedMut};
use super::micro::{self, APanel, Fin, Init, MR, NR};
use super::pack::{pack_a, pack_b};
use super::prepack::Micro;
pub use super::prepack::{PackedA, PackedB};
use super::{at_least, exact, mul, KernelError};

/// Depth of a packed slab.
pub(crate) const KC: usize = 256;
/// Rows of a packed `A` block (a multiple of `MR`).
pub(crate) const MC: usize = 72;
/// Columns of a packed `B` block (a multiple of `NR`).
pub(crate) const NC: usize = 256;
/// Floats of one scratch slot: an `A` block and a `B` block.
pub(crate) const SLOT_FLOATS: usize = MC * KC + KC * NC;
const _: () = assert!(MC.is_multiple_of(MR) && NC.is_multiple_of(NR) && SLOT_FLOATS.is_multiple_of(16));

/// Block sizes of the driver, chosen from the host's caches
/// ([`CpuFeatures::with_caches`](super::CpuFeatures::with_caches)). They
/// never change a result: every output element gets its products in
/// increasing `p` whatever the blocking (a `KC` slab ends by storing the
/// exact f32 accumulators to `C` and the next reloads them), and the blocks
/// only reorder which independent tiles run when. Unstated caches give
/// [`Blocking::DEFAULT`]; stated ones can only shrink what the scratch slot
/// holds (`KC`, the packed `NC`), and widen the column blocks of prepacked
/// weights, which need no slot.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Blocking {
    /// Depth of a slab (at most [`KC`]).
    pub kc: usize,
    /// Columns of a `B` block packed into the scratch slot (at most [`NC`]).
    pub nc: usize,
    /// Columns of a block of a prepacked `B` (a weight read in place).
    pub nc_packed: usize,
}

impl Blocking {
    /// The blocking measured on AMD Zen 3 (32 KiB L1d, 512 KiB L2): a
    /// `256 x 16` micro-panel of `B` is 16 KiB, half of L1; a `256 x 256`
    /// block is 256 KiB, half of L2, beside the 72 KiB `A` block.
    pub const DEFAULT: Self = Self { kc: KC, nc: NC, nc_packed: NC };

    /// Widest block of a prepacked weight (8 MiB of f32 at `KC` = 256 would
    /// need a 16 MiB L2; wider gains nothing but longer tasks).
    const NC_PACKED_MAX: usize = 2048;

    /// The `B` micro-panel (`kc x 16` floats) in half of L1d and a `kc x nc`
    /// block in half of L2, in whole 16-deep steps and whole 32-column tile
    /// pairs, never below 64 (deep or wide) nor above the slot for what the
    /// slot holds. An unknown level (0) keeps the default for what it sizes.
    pub(crate) fn for_cpu(cpu: super::CpuFeatures) -> Self {
        let [l1d, l2, _] = cpu.caches();
        let kc = if l1d == 0 { Self::DEFAULT.kc } else { (l1d / 2 / (NR * 4) / 16 * 16).clamp(64, KC) };
        let nc_for = |cap: usize| {
            if l2 == 0 {
                Self::DEFAULT.nc.min(cap)
            } else {
                (l2 / 2 / (kc * 4) / (2 * NR) * (2 * NR)).clamp(4 * NR, cap)
            }
        };
        Self { kc, nc: nc_for(NC), nc_packed: nc_for(Self::NC_PACKED_MAX) }
    }

    /// Columns of one block of `b`.
    fn nc_for(&self, b: &BOp<'_>) -> usize {
        if matches!(b, BOp::Packed(_) | BOp::Panels { .. }) {
            self.nc_packed
        } else {
            self.nc
        }
    }
}

/// Floats of a `k x n` operand in the panel layout ([`BOp::Panels`] with
/// stride `k * 16`): `ceil(n / 16)` panels of `k x 16`.
pub fn panels_len(k: usize, n: usize) -> Result<usize, KernelError> {
    const K: &str = "panels_len";
    mul(K, mul(K, n.div_ceil(NR), k)?, NR)
}

/// Write `B[p][j] = src[j * ld + p]` (`n` rows of `k` values with row
/// stride `ld`, i.e. `B` transposed: attention keys) into `dst` in the
/// panel layout of [`BOp::Panels`] with stride `k * 16`; padding columns
/// are zero. For a `B` that many GEMM tasks would each pack again.
pub fn panels_from_nk(src: &[f32], ld: usize, n: usize, k: usize, dst: &mut [f32]) -> Result<(), KernelError> {
    const K: &str = "panels_from_nk";
    at_least(K, "src (n rows of ld)", span(K, n, k, ld)?, src.len())?;
    pack_panels(K, &BOp::Nk { b: src, ldb: ld }, k, n, dst)
}

/// Write `B[p][j] = src[p * ld + j]` (`k` rows of `n` values with row
/// stride `ld`: attention values) into `dst` in the panel layout of
/// [`BOp::Panels`] with stride `k * 16`; padding columns are zero.
pub fn panels_from_kn(src: &[f32], ld: usize, k: usize, n: usize, dst: &mut [f32]) -> Result<(), KernelError> {
    const K: &str = "panels_from_kn";
    at_least(K, "src (k rows of ld)", span(K, k, n, ld)?, src.len())?;
    pack_panels(K, &BOp::Kn { b: src, ldb: ld }, k, n, dst)
}

/// The whole `k x n` operand `b` (its span checked by the caller) into
/// `dst` in the panel layout: the driver's own packing of one block (it
/// needs `k > 0`).
fn pack_panels(kernel: &'static str, b: &BOp<'_>, k: usize, n: usize, dst: &mut [f32]) -> Result<(), KernelError> {
    let len = panels_len(k, n)?;
    at_least(kernel, "dst (panels)", len, dst.len())?;
    if k > 0 && n > 0 {
        pack_b(b, 0, k, 0, n, &mut dst[..len]);
    }
    Ok(())
}

/// The geometry of a convolution whose patch matrix is `B`
/// (`k = c_in*kh*kw` rows, `n = h_out*w_out` columns).
#[derive(Clone, Copy, Debug)]
pub struct Patches<'a> {
    /// `[c_in, h, w]`.
    pub input: &'a [f32],
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub h_out: usize,
    pub w_out: usize,
}

impl Patches<'_> {
    /// `B[p][j]`: input pixel for patch row `p = (ci*kh + dy)*kw + dx` and
    /// output pixel `j = oy*w_out + ox` (0 in the padding).
    pub fn at(&self, p: usize, j: usize) -> f32 {
        let khw = self.kh * self.kw;
        let (ci, r) = (p / khw, p % khw);
        let (dy, dx) = (r / self.kw, r % self.kw);
        let (oy, ox) = (j / self.w_out, j % self.w_out);
        let (iy, ix) = (oy * self.stride + dy, ox * self.stride + dx);
        if iy < self.pad || ix < self.pad || iy - self.pad >= self.h || ix - self.pad >= self.w {
            return 0.0;
        }
        self.input.get((ci * self.h + iy - self.pad) * self.w + ix - self.pad).copied().unwrap_or(0.0)
    }
}

/// The `A` operand.
#[derive(Clone, Copy, Debug)]
pub enum AOp<'a> {
    /// `A[i][p] = a[i*lda + p]`.
    Rows { a: &'a [f32], lda: usize },
    /// Prepacked.
    Packed(&'a PackedA<'a>),
}

/// The `B` operand.
#[derive(Clone, Copy, Debug)]
pub enum BOp<'a> {
    /// `B[p][j] = b[p*ldb + j]`.
    Kn { b: &'a [f32], ldb: usize },
    /// `B[p][j] = b[j*ldb + p]`.
    Nk { b: &'a [f32], ldb: usize },
    /// Prepacked.
    Packed(&'a PackedB<'a>),
    /// Already in the panel layout, written so by the caller (the Winograd
    /// input transform): panel `q` (columns `16q .. 16q+16`, zero past
    /// `n`) is `k` rows of 16 floats from `b[q * stride]`,
    /// `B[p][j] = b[(j / 16) * stride + p * 16 + j % 16]`.
    Panels { b: &'a [f32], stride: usize },
    /// A convolution's patch matrix.
    Patches(Patches<'a>),
}

/// Where the bias goes.
#[derive(Clone, Copy, Debug)]
pub enum Bias<'a> {
    None,
    /// One value per column (linear layers), length `n`.
    Cols(&'a [f32]),
    /// One value per row (convolution channels), length `m`.
    Rows(&'a [f32]),
}

/// What is fused into the store: `C = relu?(bias + A B + residual)`.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    pub bias: Bias<'a>,
    /// Added after the product; same shape as `C`, row stride given.
    pub residual: Option<(&'a [f32], usize)>,
    pub relu: bool,
}

impl<'a> Epilogue<'a> {
    /// Nothing but the product.
    pub const NONE: Epilogue<'static> = Epilogue { bias: Bias::None, residual: None, relu: false };
    /// Bias per column (a linear layer).
    pub fn cols(bias: &'a [f32]) -> Self {
        Self { bias: Bias::Cols(bias), residual: None, relu: false }
    }
    /// Bias per row (a convolution).
    pub fn rows(bias: &'a [f32]) -> Self {
        Self { bias: Bias::Rows(bias), residual: None, relu: false }
    }
    /// Also apply ReLU.
    #[must_use]
    pub fn relu(mut self, on: bool) -> Self {
        self.relu = on;
        self
    }
    /// Also add `residual` (row stride `ld`).
    #[must_use]
    pub fn residual(mut self, residual: &'a [f32], ld: usize) -> Self {
        self.residual = Some((residual, ld));
        self
    }
}

/// Elements a strided `rows x cols` matrix with row stride `ld` spans.
pub(crate) fn span(kernel: &'static str, rows: usize, cols: usize, ld: usize) -> Result<usize, KernelError> {
    if rows == 0 || cols == 0 {
        return Ok(0);
    }
    at_least(kernel, "row stride (at least the row length)", cols, ld)?;
    super::add(kernel, mul(kernel, rows - 1, ld)?, cols)
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn check(
    m: usize,
    n: usize,
    k: usize,
    a: &AOp<'_>,
    b: &BOp<'_>,
    c: &[f32],
    ldc: usize,
    epi: &Epilogue<'_>,
) -> Result<(), KernelError> {
    const K: &str = "gemm";
    match a {
        AOp::Rows { a, lda } => at_least(K, "a (rows*lda)", span(K, m, k, *lda)?, a.len())?,
        AOp::Packed(p) => {
            exact(K, "packed A rows (m)", m, p.m())?;
            exact(K, "packed A depth (k)", k, p.k())?;
        }
    }
    match b {
        BOp::Kn { b, ldb } => at_least(K, "b (k rows of ldb)", span(K, k, n, *ldb)?, b.len())?,
        BOp::Nk { b, ldb } => at_least(K, "b (n rows of ldb)", span(K, n, k, *ldb)?, b.len())?,
        BOp::Packed(p) => {
            exact(K, "packed B columns (n)", n, p.n())?;
            exact(K, "packed B depth (k)", k, p.k())?;
        }
        BOp::Panels { b, stride } => {
            let panel = mul(K, k, NR)?;
            at_least(K, "panel stride (k*16)", panel, *stride)?;
            let need = if n == 0 { 0 } else { super::add(K, mul(K, n.div_ceil(NR) - 1, *stride)?, panel)? };
            at_least(K, "b (panels of stride)", need, b.len())?;
        }
        BOp::Patches(g) => {
            exact(K, "patch rows (c_in*kh*kw)", mul(K, mul(K, g.c_in, g.kh)?, g.kw)?, k)?;
            exact(K, "patch columns (h_out*w_out)", mul(K, g.h_out, g.w_out)?, n)?;
            exact(K, "input (c_in*h*w)", mul(K, mul(K, g.c_in, g.h)?, g.w)?, g.input.len())?;
            at_least(K, "stride (minimum)", 1, g.stride)?;
            let (oh, ow) = super::conv::conv2d_out_dims(g.h, g.w, g.kh, g.kw, g.stride, g.pad)?;
            exact(K, "h_out", oh, g.h_out)?;
            exact(K, "w_out", ow, g.w_out)?;
        }
    }
    at_least(K, "c (m rows of ldc)", span(K, m, n, ldc)?, c.len())?;
    match epi.bias {
        Bias::None => {}
        Bias::Cols(v) => exact(K, "bias (n)", n, v.len())?,
        Bias::Rows(v) => exact(K, "bias (m)", m, v.len())?,
    }
    if let Some((r, ld)) = epi.residual {
        at_least(K, "residual (m rows of its stride)", span(K, m, n, ld)?, r.len())?;
    }
    Ok(())
}

/// `C[i][j] = relu?(bias + sum_p A[i][p] B[p][j] + residual[i][j])` for
/// `i < m`, `j < n` (other elements of `C` untouched). Validates every
/// length first; never panics.
#[allow(clippy::too_many_arguments)] // BLAS-style
pub fn gemm(
    ex: &Exec<'_>,
    m: usize,
    n: usize,
    k: usize,
    a: AOp<'_>,
    b: BOp<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: Epilogue<'_>,
) -> Result<(), KernelError> {
    check(m, n, k, &a, &b, c, ldc, &epi)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if ex.path() == Path::Reference {
        reference(m, n, k, &a, &b, c, ldc, &epi);
        return Ok(());
    }
    // Partition the output into tasks.
    let threads = ex.threads();
    let (mt, nt) = match (&a, &b) {
        (_, BOp::Packed(_) | BOp::Panels { .. }) => packed_b_tasks(m, n, threads),
        (AOp::Packed(_), _) => (m.div_ceil(MR) * MR, task_cols(n, threads, ex.blocking().nc)),
        _ => (MC, NC),
    };
    let (tm, tn) = (m.div_ceil(mt), n.div_ceil(nt));
    let out = SharedMut::new(c);
    let (path, bl) = (ex.path(), ex.blocking());
    let body = |task: usize, slot: &mut [f32]| {
        let (ti, tj) = (task / tn, task % tn);
        let i0 = ti * mt;
        let j0 = tj * nt;
        let rows = mt.min(m - i0);
        let cols = nt.min(n - j0);
        // SAFETY (of the tiles written below): this task writes only rows
        // i0..i0+rows and columns j0..j0+cols of C, a region no other task
        // touches (tasks partition the output and each runs once).
        block(path, bl, m, n, k, &a, &b, &out, ldc, &epi, i0, rows, j0, cols, slot);
    };
    ex.run(tm * tn, &body);
    Ok(())
}

/// `count` independent products of one shape in one parallel region:
/// product `x` is `C_x = A_x B_x` with `A_x = a(x)`, `B_x = b(x)` and
/// `C_x` at `c[x * c_step ..]` (row stride `ldc`), no epilogue; `B_x` is
/// prepacked or in panels (the Winograd products, 16 per tile group, each
/// too small to keep two threads busy alone: one region instead of 16
/// halves the synchronisation and lets the threads balance across
/// products). Same bits as `count` calls of [`gemm()`]. Validates every
/// product first; never panics.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_batch<'o>(
    ex: &Exec<'_>,
    count: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &(dyn Fn(usize) -> AOp<'o> + Sync),
    b: &(dyn Fn(usize) -> BOp<'o> + Sync),
    c: &mut [f32],
    c_step: usize,
    ldc: usize,
) -> Result<(), KernelError> {
    const K: &str = "gemm_batch";
    for x in 0..count {
        let bx = b(x);
        if !matches!(bx, BOp::Packed(_) | BOp::Panels { .. }) {
            return Err(KernelError::Shape { kernel: K, what: "B (prepacked or panels)", expected: 0, got: 1 });
        }
        let cx = c.get(mul(K, x, c_step)?..).unwrap_or(&[]);
        check(m, n, k, &a(x), &bx, cx, ldc, &Epilogue::NONE)?;
    }
    if count == 0 || m == 0 || n == 0 {
        return Ok(());
    }
    let threads = ex.threads();
    if ex.path() == Path::Reference || k == 0 {
        for x in 0..count {
            let cx = c.get_mut(x * c_step..).unwrap_or(&mut []);
            gemm(ex, m, n, k, a(x), b(x), cx, ldc, Epilogue::NONE)?;
        }
        return Ok(());
    }
    // Each product split as for the threads that would be left to it.
    let (mt, nt) = packed_b_tasks(m, n, threads.div_ceil(count));
    let (tm, tn) = (m.div_ceil(mt), n.div_ceil(nt));
    let per = tm * tn;
    let out = SharedMut::new(c);
    let (path, bl) = (ex.path(), ex.blocking());
    ex.run(count * per, &|task, slot| {
        let (x, t) = (task / per, task % per);
        let (ti, tj) = (t / tn, t % tn);
        let (i0, j0) = (ti * mt, tj * nt);
        let (ax, bx) = (a(x), b(x));
        // SAFETY (of the tiles `block` writes): product x's region of C
        // starts at x * c_step (validated above); this task writes rows
        // i0.. and columns j0.. of it only, which no other task touches.
        let cx = out.offset(x * c_step);
        block(path, bl, m, n, k, &ax, &bx, &cx, ldc, &Epilogue::NONE, i0, mt.min(m - i0), j0, nt.min(n - j0), slot);
    });
    Ok(())
}

/// Task shape `(rows, cols)` when `B` is prepacked (a weight): every task
/// streams the weight columns it covers, so row tasks are made tall
/// (several `MC` blocks, up to 8: each `KC x NC` block of `B` is then read
/// from memory once per task and from L2 for the task's other row blocks;
/// with one 72-row block per task the big GEMMs streamed B from L3 and
/// scaled poorly on 2 threads: benches/README.md). On several
/// threads about 4 tasks a thread: equal row tasks of at least 4 x 72 rows,
/// and when that leaves too few (the decoder's 900 queries), the columns
/// are split too, so each task streams only part of the weight instead of
/// every task all of it; a B too narrow for that gets finer row tasks.
fn packed_b_tasks(m: usize, n: usize, threads: usize) -> (usize, usize) {
    let all_cols = n.div_ceil(NR) * NR;
    let round = |rows: usize| rows.div_ceil(MR).saturating_mul(MR).clamp(MR, 8 * MC);
    if threads <= 1 {
        return (round(m), all_cols);
    }
    let want = 4 * threads;
    let row_tasks = (m / (4 * MC)).clamp(1, want);
    let col_tasks = want.div_ceil(row_tasks).min(n.div_ceil(2 * NR)).max(1);
    // A B too narrow to split its columns that far (the attention's
    // 32-wide v, small heads): finer row tasks instead, down to MC rows
    // (B is small, so streaming it per task costs little).
    let row_tasks = if row_tasks * col_tasks < want {
        want.div_ceil(col_tasks).min(m.div_ceil(MC)).max(row_tasks)
    } else {
        row_tasks
    };
    let cols = n.div_ceil(col_tasks).div_ceil(2 * NR) * (2 * NR);
    let col_tasks = n.div_ceil(cols.min(all_cols));
    // Equal tasks, a whole number per thread: the row cap (8 MC blocks)
    // would otherwise leave e.g. 9 full tasks and a short one for 2
    // threads, one thread idling for most of a task at the end.
    let tasks_r = whole_per_thread(m.div_ceil(round(m.div_ceil(row_tasks))), col_tasks, threads, m.div_ceil(MR));
    (round(m.div_ceil(tasks_r)), cols.min(all_cols))
}

/// The fewest row tasks from `rows` on (at most `max`, one 6-row panel
/// each) that, times `cols` column tasks, give every thread the same
/// number of tasks.
pub(crate) fn whole_per_thread(mut rows: usize, cols: usize, threads: usize, max: usize) -> usize {
    while !(rows * cols).is_multiple_of(threads.max(1)) && rows < max {
        rows += 1;
    }
    rows
}

/// Column block per task when only `B` is packed at run time: wide
/// (`NC`) on one thread; on several, narrow enough for ~4 tasks a thread,
/// but at least 64 columns (every task streams all of the weights `A`),
/// unless that leaves a thread without a task: the neck's 3x3 stride-2
/// projection to the 8 x 8 level (64 pixels, 302 M multiply-adds) ran as
/// one task.
fn task_cols(n: usize, threads: usize, nc: usize) -> usize {
    if threads <= 1 {
        return nc;
    }
    let want = n.div_ceil(4 * threads).div_ceil(NR) * NR;
    let cols = want.clamp(4 * NR, nc.max(4 * NR));
    if n.div_ceil(cols) < threads {
        // At least one 16-column panel a thread, in whole 32-column tile
        // pairs where there are two or more.
        let per = (n.div_ceil(NR) / threads).max(1);
        return if per >= 2 { per / 2 * 2 * NR } else { NR };
    }
    cols
}

/// One task: rows `i0..i0+rows`, columns `j0..j0+cols` of C, on the
/// calling thread. Also the entry of kernels that run their own tasks
/// ([`attention`](mod@super::attention)): the caller has validated the operands with
/// [`check`] for the whole `m x n` product, owns that region of `out`, and
/// hands a slot of [`SLOT_FLOATS`]; not for [`Path::Reference`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn block(
    path: Path,
    bl: Blocking,
    m: usize,
    n: usize,
    k: usize,
    a: &AOp<'_>,
    b: &BOp<'_>,
    out: &SharedMut<'_>,
    ldc: usize,
    epi: &Epilogue<'_>,
    i0: usize,
    rows: usize,
    j0: usize,
    cols: usize,
    slot: &mut [f32],
) {
    let (abuf, bbuf) = slot.split_at_mut(MC * KC);
    // Column panels one at a time, or two at a time for the 6 x 32
    // AVX-512 tiles (same bits either way).
    let step = if path == Path::Avx512 { 2 } else { 1 };
    let (cptr, clen) = out.raw();
    let _ = (m, n);
    if k == 0 {
        // The product is empty: C = relu?(bias + residual).
        for i in i0..i0 + rows {
            for j in j0..j0 + cols {
                let mut v = match epi.bias {
                    Bias::None => 0.0,
                    Bias::Cols(b) => b.get(j).copied().unwrap_or(0.0),
                    Bias::Rows(b) => b.get(i).copied().unwrap_or(0.0),
                };
                if let Some((res, ld)) = epi.residual {
                    v += res.get(i * ld + j).copied().unwrap_or(0.0);
                }
                if epi.relu && v < 0.0 {
                    v = 0.0;
                }
                let off = i * ldc + j;
                if off < clen {
                    // SAFETY: inside C (checked) and owned by this task.
                    unsafe { *cptr.add(off) = v };
                }
            }
        }
        return;
    }
    let mut pc = 0;
    loop {
        let kc = bl.kc.min(KC).min(k - pc);
        let first = pc == 0;
        let last = pc + kc >= k;
        // Column sub-blocks of at most NC.
        let mut jb = j0;
        while jb < j0 + cols {
            // NC columns of a prepacked B (KC x NC = 256 KB) stay in L2
            // while every MC-row block of the task passes over them.
            let nb = bl.nc_for(b).min(j0 + cols - jb);
            let npan = nb.div_ceil(NR);
            if !matches!(b, BOp::Packed(_) | BOp::Panels { .. }) {
                pack_b(b, pc, kc, jb, nb, &mut bbuf[..npan * kc * NR]);
            }
            let mut ib = i0;
            while ib < i0 + rows {
                let mb = MC.min(i0 + rows - ib);
                let mpan = mb.div_ceil(MR);
                // Half-precision weights as A: widen this block's panels
                // once; every B panel of the column block reuses them.
                if let AOp::Packed(p) = a {
                    for r in 0..mpan {
                        if let Micro::F16(h, sc) = p.micro((ib + r * MR) / MR, pc, kc) {
                            if let Some(d) = abuf.get_mut(r * kc * MR..(r + 1) * kc * MR) {
                                super::f16::widen(path, h, sc, d);
                            }
                        }
                    }
                }
                // The AVX2 and NEON kernels read a row-major A in place;
                // the portable one reads it packed.
                let pack = !path.simd_gemm();
                if let (AOp::Rows { a, lda }, true) = (a, pack) {
                    pack_a(a, *lda, ib, mb, pc, kc, &mut abuf[..mpan * kc * MR]);
                }
                let mut q = 0;
                while q < npan {
                    let qn = step.min(npan - q);
                    let j = jb + q * NR;
                    let nr = (qn * NR).min(jb + nb - j);
                    let (bp0, bp1): (&[f32], &[f32]) = match b {
                        BOp::Packed(p) => {
                            let (bl, br) = bbuf.split_at_mut(kc * NR);
                            let b0 = widened(path, p.micro(j / NR, pc, kc), bl);
                            let b1 = match br.get_mut(..kc * NR) {
                                Some(buf) if qn == 2 => widened(path, p.micro(j / NR + 1, pc, kc), buf),
                                _ => &[],
                            };
                            (b0, b1)
                        }
                        BOp::Panels { b, stride } => {
                            let panel =
                                |q: usize| b.get(q * stride + pc * NR..q * stride + (pc + kc) * NR).unwrap_or(&[]);
                            (panel(j / NR), if qn == 2 { panel(j / NR + 1) } else { &[] })
                        }
                        _ => {
                            let panel = |q: usize| bbuf.get(q * kc * NR..(q + 1) * kc * NR).unwrap_or(&[]);
                            (panel(q), if qn == 2 { panel(q + 1) } else { &[] })
                        }
                    };
                    for r in 0..mpan {
                        let i = ib + r * MR;
                        let mr = MR.min(ib + mb - i);
                        let ap = match a {
                            AOp::Packed(p) => match p.micro(i / MR, pc, kc) {
                                Micro::F32(s) => APanel::Packed(s),
                                Micro::F16(..) => {
                                    APanel::Packed(abuf.get(r * kc * MR..(r + 1) * kc * MR).unwrap_or(&[]))
                                }
                            },
                            AOp::Rows { .. } if pack => APanel::Packed(&abuf[r * kc * MR..(r + 1) * kc * MR]),
                            AOp::Rows { a, lda } => APanel::Rows(a.get(i * lda + pc..).unwrap_or(&[]), *lda),
                        };
                        let init = if first {
                            match epi.bias {
                                Bias::None => Init::Zero,
                                Bias::Cols(v) => Init::Cols(v.get(j..).unwrap_or(&[])),
                                Bias::Rows(v) => Init::Rows(v.get(i..).unwrap_or(&[])),
                            }
                        } else {
                            Init::Load
                        };
                        let fin = if last {
                            Fin {
                                residual: epi.residual.map(|(res, ld)| (res.get(i * ld + j..).unwrap_or(&[]), ld)),
                                relu: epi.relu,
                            }
                        } else {
                            Fin::NONE
                        };
                        let off = i * ldc + j;
                        if off < clen {
                            // SAFETY: `check` validated that C spans m rows
                            // of stride ldc with n columns, and i + mr <= m,
                            // j + nr <= n, so the tile lies inside C; the
                            // region belongs to this task only (see `gemm`).
                            unsafe { micro::tile_pair(path, kc, ap, bp0, bp1, cptr.add(off), ldc, mr, nr, init, fin) };
                        }
                    }
                    q += qn;
                }
                ib += mb;
            }
            jb += nb;
        }
        pc += kc;
        if pc >= k {
            break;
        }
    }
}

/// A prepacked `B` micro-panel as f32: the packed floats, or half bits
/// widened into `buf` (once per panel for the block's `MC / 6` row
/// panels).
fn widened<'b>(path: Path, m: Micro<'b>, buf: &'b mut [f32]) -> &'b [f32] {
    match m {
        Micro::F32(s) => s,
        Micro::F16(h, sc) => {
            super::f16::widen(path, h, sc, buf);
            buf
        }
    }
}

fn a_at(a: &AOp<'_>, i: usize, p: usize) -> f32 {
    match a {
        AOp::Rows { a, lda } => a[i * lda + p],
        AOp::Packed(pa) => pa.at(i, p),
    }
}

fn b_at(b: &BOp<'_>, p: usize, j: usize) -> f32 {
    match b {
        BOp::Kn { b, ldb } => b[p * ldb + j],
        BOp::Nk { b, ldb } => b[j * ldb + p],
        BOp::Packed(pb) => pb.at(p, j),
        BOp::Panels { b, stride } => b[(j / NR) * stride + p * NR + j % NR],
        BOp::Patches(g) => g.at(p, j),
    }
}

/// The naive loop (lengths already checked).
#[allow(clippy::too_many_arguments)]
fn reference(m: usize, n: usize, k: usize, a: &AOp<'_>, b: &BOp<'_>, c: &mut [f32], ldc: usize, epi: &Epilogue<'_>) {
    for i in 0..m {
        for j in 0..n {
            let mut s = match epi.bias {
                Bias::None => 0.0,
                Bias::Cols(v) => v[j],
                Bias::Rows(v) => v[i],
            };
            for p in 0..k {
                s += a_at(a, i, p) * b_at(b, p, j);
            }
            if let Some((r, ld)) = epi.residual {
                s += r[i * ld + j];
            }
            if epi.relu && s < 0.0 {
                s = 0.0;
            }
            c[i * ldc + j] = s;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
mod tests {
    use super::*;
    use alloc::vec;
    use alloc::vec::Vec;

    /// The prepacked-B split covers the output with tasks of at most
    /// 8 MC rows, and on several threads a whole number of tasks each
    /// (the model's shapes: encoder tokens, decoder queries, attention).
    #[test]
    fn packed_b_tasks_cover_the_output_evenly() {
        for &(m, n) in &[
            (5440, 256),
            (5440, 2048),
            (5440, 384),
            (900, 256),
            (900, 2048),
            (900, 32),
            (4096, 256),
            (7, 5),
            (301, 130),
        ] {
            for threads in 1..=4 {
                let (rows, cols) = packed_b_tasks(m, n, threads);
                assert!(rows.is_multiple_of(MR) && rows <= 8 * MC && rows > 0, "{m}x{n}/{threads}: rows {rows}");
                assert!(cols.is_multiple_of(NR) && cols > 0, "{m}x{n}/{threads}: cols {cols}");
                let (tm, tn) = (m.div_ceil(rows), n.div_ceil(cols));
                // No empty task: the last row and column blocks start inside C.
                assert!((tm - 1) * rows < m && (tn - 1) * cols < n, "{m}x{n}/{threads}: empty task");
                if threads > 1 && m >= 4 * MC * threads {
                    assert!((tm * tn).is_multiple_of(threads), "{m}x{n}/{threads}: {tm} x {tn} tasks");
                }
            }
        }
        // 5440 tokens on 2 threads: 10 tasks of 546 rows, not 9 x 576 + 256.
        assert_eq!(packed_b_tasks(5440, 256, 2), (546, 256));
    }

    /// `gemm_batch`: the same bits as one `gemm` per product (every
    /// path), a B that is neither prepacked nor in panels rejected, a
    /// short C rejected.
    #[test]
    fn gemm_batch_matches_separate_products() {
        use super::super::exec::{CpuFeatures, KernelMode, Scratch, Sequential};
        let (count, m, n, k) = (5, 13, 40, 19);
        let val = |i: usize| ((i * 37 % 101) as f32 - 50.0) / 32.0;
        let us: Vec<PackedA> = (0..count)
            .map(|x| PackedA::from_rows(&(0..m * k).map(|i| val(i + x)).collect::<Vec<_>>(), m, k).unwrap())
            .collect();
        let vs: Vec<PackedB> = (0..count)
            .map(|x| PackedB::from_nk(&(0..n * k).map(|i| val(3 * i + x)).collect::<Vec<_>>(), n, k).unwrap())
            .collect();
        let step = m * n + 3;
        for mode in [KernelMode::Reference, KernelMode::Portable, KernelMode::Auto] {
            let mut scratch = Scratch::new(1);
            let ex = Exec::new(mode, CpuFeatures::compiled(), &Sequential, &mut scratch);
            let mut one = vec![9.0f32; count * step];
            for x in 0..count {
                gemm(&ex, m, n, k, AOp::Packed(&us[x]), BOp::Packed(&vs[x]), &mut one[x * step..], n, Epilogue::NONE)
                    .unwrap();
            }
            let mut all = vec![9.0f32; count * step];
            let (a, b) = (|x: usize| AOp::Packed(&us[x]), |x: usize| BOp::Packed(&vs[x]));
            gemm_batch(&ex, count, m, n, k, &a, &b, &mut all, step, n).unwrap();
            assert!(one.iter().zip(&all).all(|(p, q)| p.to_bits() == q.to_bits()), "{mode:?}");
            let rows = vec![0.0f32; k * n];
            let kn = |_: usize| BOp::Kn { b: &rows, ldb: n };
            assert!(gemm_batch(&ex, count, m, n, k, &a, &kn, &mut all, step, n).is_err());
            assert!(gemm_batch(&ex, count, m, n, k, &a, &b, &mut all[..count * step - 4], step, n).is_err());
        }
    }

    /// Column tasks of a prepacked-A product (convolutions): 64 columns
    /// or more while there are enough of them for the threads, narrower
    /// (32-column tile pairs, else 16-column panels) when there are not.
    #[test]
    fn packed_a_column_tasks() {
        assert_eq!(task_cols(64, 1, NC), NC);
        assert_eq!(task_cols(16384, 2, NC), NC);
        assert_eq!(task_cols(256, 2, NC), 64);
        // The 8 x 8 projection: two tasks, not one.
        assert_eq!(task_cols(64, 2, NC), 32);
        assert_eq!(task_cols(64, 3, NC), 16);
        assert_eq!(task_cols(20, 2, NC), 16);
        for n in 1..300 {
            for threads in 2..5 {
                let c = task_cols(n, threads, NC);
                assert!(c.is_multiple_of(NR) && c > 0 && c <= NC, "{n}/{threads}: {c}");
                assert!(n.div_ceil(c) >= threads.min(n.div_ceil(NR)), "{n}/{threads}: {c}");
            }
        }
    }

    /// The blocking rule, values worked out by hand from the cache sizes.
    #[test]
    fn blocking_from_caches() {
        use super::super::CpuFeatures;
        let bl = |l1d: usize, l2: usize| Blocking::for_cpu(CpuFeatures::none().with_caches(l1d, l2, 0));
        assert_eq!(Blocking::for_cpu(CpuFeatures::none()), Blocking::DEFAULT);
        // Zen 3: 32 KiB / 2 / 64 B = 256 deep; 512 KiB / 2 / (256 * 4 B) = 256 wide.
        assert_eq!(bl(32 << 10, 512 << 10), Blocking { kc: 256, nc: 256, nc_packed: 256 });
        // A 48 KiB L1d allows 384, capped by the slot at 256; a 2 MiB L2:
        // 1 MiB / 1 KiB = 1024 columns of a prepacked weight, the packed
        // block stays at the slot's 256.
        assert_eq!(bl(48 << 10, 2 << 20), Blocking { kc: 256, nc: 256, nc_packed: 1024 });
        // Zen 4's 1 MiB L2: 512.
        assert_eq!(bl(32 << 10, 1 << 20), Blocking { kc: 256, nc: 256, nc_packed: 512 });
        // A small core, 16 KiB L1d and 128 KiB L2: 128 deep, 64 KiB / 512 B = 128 wide.
        assert_eq!(bl(16 << 10, 128 << 10), Blocking { kc: 128, nc: 128, nc_packed: 128 });
        // 1.25 MiB (Intel Ice Lake server): 640 KiB / 1 KiB = 640 columns, whole 32-column pairs.
        assert_eq!(bl(48 << 10, 1280 << 10), Blocking { kc: 256, nc: 256, nc_packed: 640 });
        // Tiny or absurd statements stay inside the floors and caps.
        assert_eq!(bl(1, 1), Blocking { kc: 64, nc: 64, nc_packed: 64 });
        assert_eq!(bl(usize::MAX, usize::MAX), Blocking { kc: 256, nc: 256, nc_packed: 2048 });
        // Only L1 known: the widths keep their defaults.
        assert_eq!(bl(8 << 10, 0), Blocking { kc: 64, nc: NC, nc_packed: NC });
    }
}
