//! GEMM microkernels: one `MR x NR` = 6 x 16 tile of `C` from a packed `A`
//! micro-panel (`kc x 6`, `a[p*6 + r]`) and a packed `B` micro-panel
//! (`kc x 16`, `b[p*16 + j]`).
//!
//! * [`avx2`]: 12 YMM accumulators, two `B` loads and six broadcasts per
//!   `p`, `vfmadd231ps` (compiled with `#[target_feature]`, called only when
//!   the host stated AVX2 + FMA).
//! * [`avx512`]: a 6 x 32 tile over two adjacent `B` panels ([`tile_pair`]):
//!   12 ZMM accumulators, two `B` loads and six broadcasts per `p`. Every
//!   element is the same FMA chain as in the AVX2 tile, so both give the
//!   same bits.
//! * [`neon`]: the 6 x 16 tile on AArch64 in 24 of the 32 Q registers
//!   (four per row), four `B` loads and one 6-float `A` load per `p`
//!   (`fmla` by element), the AVX2 tile's FMA chain per element, so the
//!   same bits.
//! * [`portable`]: the same tile as two 6 x 8 halves in plain Rust (12
//!   vectors of 4 on baseline SSE2, fits its 16 registers), separate
//!   multiply and add.
//!
//! [`tile`] is the driver's entry: full tiles of the AVX2 and NEON paths
//! go straight to `C`; partial tiles (and every portable tile) go through a 6 x 16 local
//! tile, with the same arithmetic, so an element's bits do not depend on
//! where the tile boundaries fall.

use super::exec::Path;

/// Rows of the register tile.
pub(crate) const MR: usize = 6;
/// Columns of the register tile (and of a packed `B` panel).
pub(crate) const NR: usize = 16;

/// How the accumulators start (first `KC` slab: zero or the bias; later
/// slabs: the partial sums already in `C`).
#[derive(Clone, Copy)]
pub(crate) enum Init<'a> {
    Zero,
    Load,
    /// Bias per column: `bias[j]` for the tile's columns (at least `cols`).
    Cols(&'a [f32]),
    /// Bias per row: `bias[r]` for the tile's rows (at least `rows`).
    Rows(&'a [f32]),
}

/// What happens before the last store: `+ residual`, then ReLU.
#[derive(Clone, Copy)]
pub(crate) struct Fin<'a> {
    /// Residual tile origin and row stride (same layout as `C`).
    pub residual: Option<(&'a [f32], usize)>,
    pub relu: bool,
}

impl Fin<'_> {
    pub(crate) const NONE: Fin<'static> = Fin { residual: None, relu: false };
}

/// The `A` micro-panel of a tile.
#[derive(Clone, Copy)]
pub(crate) enum APanel<'a> {
    /// Packed: `a[p*6 + r]`, `kc * 6` floats.
    Packed(&'a [f32]),
    /// Straight from a row-major matrix: row `r` of the tile at
    /// `a[r*lda ..][..kc]` (the slice starts at the tile's first row and
    /// depth `pc`); rows past the tile's `rows` are never read.
    Rows(&'a [f32], usize),
}

impl APanel<'_> {
    /// Whether the panel holds what a `rows`-row, `kc`-deep tile reads.
    fn fits(&self, kc: usize, rows: usize) -> bool {
        match *self {
            APanel::Packed(a) => a.len() >= kc * MR,
            APanel::Rows(a, lda) => kc == 0 || (lda >= kc && a.len() >= (rows - 1) * lda + kc),
        }
    }
    /// Row base pointers and the step between consecutive depths. Rows past
    /// `rows` repeat the last row (read, computed, never stored).
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    fn pointers(&self, rows: usize) -> ([*const f32; MR], usize) {
        match *self {
            APanel::Packed(a) => {
                let p = a.as_ptr();
                (core::array::from_fn(|r| p.wrapping_add(r)), MR)
            }
            APanel::Rows(a, lda) => {
                let p = a.as_ptr();
                (core::array::from_fn(|r| p.wrapping_add(r.min(rows - 1) * lda)), 1)
            }
        }
    }
    /// `A[r][p]` (portable path).
    fn at(&self, r: usize, p: usize, rows: usize) -> f32 {
        match *self {
            APanel::Packed(a) => a.get(p * MR + r).copied().unwrap_or(0.0),
            APanel::Rows(a, lda) => a.get(r.min(rows - 1) * lda + p).copied().unwrap_or(0.0),
        }
    }
}

/// Compute one tile of `C`: rows `0..rows`, columns `0..cols` (at most
/// 6 x 16) of `C` at `c` with row stride `ldc`.
///
/// # Safety
/// `c` must be valid for reads and writes of `C[r*ldc + j]`, `r < rows`,
/// `j < cols`, with no other thread accessing those elements meanwhile.
/// `a` and `b` (`kc * 16` floats) are checked; a short slice computes
/// nothing.
#[allow(clippy::too_many_arguments)] // a BLAS microkernel's signature
#[inline]
pub(crate) unsafe fn tile(
    path: Path,
    kc: usize,
    a: APanel<'_>,
    b: &[f32],
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    init: Init<'_>,
    fin: Fin<'_>,
) {
    if rows == 0 || cols == 0 || rows > MR || cols > NR || b.len() < kc * NR || !a.fits(kc, rows) {
        return;
    }
    let full = rows == MR && cols == NR && ldc >= NR;
    #[cfg(target_arch = "x86_64")]
    if path.avx2() && full && bias_fits(init, rows, cols) && residual_fits(fin, rows, cols) {
        // SAFETY: the caller stated AVX2 + FMA (the AVX2 paths are only
        // selected then); `a`/`b` lengths are checked above; `c` covers the full
        // 6 x 16 tile per this function's contract (rows == 6, cols == 16);
        // bias and residual lengths are checked by `bias_fits` /
        // `residual_fits`.
        let (ap, step) = a.pointers(rows);
        unsafe { avx2::kernel(kc, &ap, step, b.as_ptr(), c, ldc, init, fin) };
        return;
    }
    #[cfg(target_arch = "aarch64")]
    if path == Path::Neon && full && bias_fits(init, rows, cols) && residual_fits(fin, rows, cols) {
        // SAFETY: Path::Neon is only selected when NEON was stated (or is
        // in the compile target's baseline); `a`/`b` lengths are checked
        // above; `c` covers the full 6 x 16 tile (contract); bias and
        // residual lengths are checked by `bias_fits` / `residual_fits`.
        let (ap, step) = a.pointers(rows);
        unsafe { neon::kernel(kc, &ap, step, b.as_ptr(), c, ldc, init, fin) };
        return;
    }
    let _ = full;
    // Local tile: the same arithmetic, then a masked store.
    let mut t = [[0.0f32; NR]; MR];
    match init {
        Init::Zero => {}
        Init::Load => {
            for (r, tr) in t.iter_mut().enumerate().take(rows) {
                for (j, v) in tr.iter_mut().enumerate().take(cols) {
                    // SAFETY: r < rows, j < cols: inside the caller's tile.
                    *v = unsafe { *c.add(r * ldc + j) };
                }
            }
        }
        Init::Cols(bias) => {
            for tr in t.iter_mut() {
                for (v, &bv) in tr.iter_mut().zip(bias.iter().take(cols)) {
                    *v = bv;
                }
            }
        }
        Init::Rows(bias) => {
            for (tr, &bv) in t.iter_mut().zip(bias.iter().take(rows)) {
                tr.fill(bv);
            }
        }
    }
    match path {
        #[cfg(target_arch = "x86_64")]
        Path::Avx2Fma | Path::Avx512 => {
            let (ap, step) = a.pointers(rows);
            // SAFETY: as above; the local tile is 6 x 16 with stride 16.
            unsafe { avx2::kernel(kc, &ap, step, b.as_ptr(), t.as_mut_ptr().cast(), NR, Init::Load, Fin::NONE) }
        }
        #[cfg(target_arch = "aarch64")]
        Path::Neon => {
            let (ap, step) = a.pointers(rows);
            // SAFETY: as above; the local tile is 6 x 16 with stride 16.
            unsafe { neon::kernel(kc, &ap, step, b.as_ptr(), t.as_mut_ptr().cast(), NR, Init::Load, Fin::NONE) }
        }
        _ => match a {
            APanel::Packed(ap) => portable::kernel(kc, ap, b, &mut t),
            APanel::Rows(..) => {
                // Gather the panel (the portable path packs here instead
                // of in the driver); 256 x 6 floats on the stack.
                let mut buf = [0.0f32; 256 * MR];
                let mut p0 = 0;
                while p0 < kc {
                    let kk = (kc - p0).min(256);
                    for p in 0..kk {
                        for r in 0..MR {
                            buf[p * MR + r] = a.at(r, p0 + p, rows);
                        }
                    }
                    portable::kernel(kk, &buf[..kk * MR], &b[p0 * NR..], &mut t);
                    p0 += kk;
                }
            }
        },
    }
    for (r, tr) in t.iter().enumerate().take(rows) {
        for (j, &v) in tr.iter().enumerate().take(cols) {
            let mut v = v;
            if let Some((res, ldr)) = fin.residual {
                v += res.get(r * ldr + j).copied().unwrap_or(0.0);
            }
            if fin.relu && v < 0.0 {
                v = 0.0;
            }
            // SAFETY: r < rows, j < cols: inside the caller's tile.
            unsafe { *c.add(r * ldc + j) = v };
        }
    }
}

/// Compute a 6 x 32 tile of `C` from one `A` micro-panel and two adjacent
/// `B` micro-panels (`b0`: columns `0..16`, `b1`: `16..32`), on
/// [`Path::Avx512`]: one AVX-512 call for a tile of 32 columns and 1 to 6
/// rows (the last row panel of a convolution's 64, 128, 256... output
/// channels has 4 or 2; on the 6 x 16 local tile of [`tile`] those ran at
/// half the rate), otherwise (and on every other path) two [`tile`]
/// calls. `cols` counts both panels (at most 32); the bias and residual
/// are given as for one 32-wide tile.
///
/// # Safety
/// As [`tile`], for the `rows x cols` tile.
#[allow(clippy::too_many_arguments)] // a BLAS microkernel's signature
#[inline]
pub(crate) unsafe fn tile_pair(
    path: Path,
    kc: usize,
    a: APanel<'_>,
    b0: &[f32],
    b1: &[f32],
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    init: Init<'_>,
    fin: Fin<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    if path == Path::Avx512
        && (1..=MR).contains(&rows)
        && cols == 2 * NR
        && ldc >= 2 * NR
        && b0.len() >= kc * NR
        && b1.len() >= kc * NR
        && a.fits(kc, rows)
        && bias_fits(init, rows, cols)
        && residual_fits(fin, rows, cols)
    {
        // SAFETY: Path::Avx512 is only selected when the host stated
        // AVX-512F and AVX2 + FMA; panel lengths, bias and residual are
        // checked just above; `c` covers the rows x 32 tile (contract);
        // A rows past `rows` repeat the last one (`pointers`).
        let (ap, step) = a.pointers(rows);
        unsafe { avx512::kernel(kc, &ap, step, b0.as_ptr(), b1.as_ptr(), c, ldc, rows, init, fin) };
        return;
    }
    let c1 = cols.saturating_sub(NR).min(NR);
    let init1 = match init {
        Init::Cols(bias) => Init::Cols(bias.get(NR..).unwrap_or(&[])),
        other => other,
    };
    let fin1 = Fin { residual: fin.residual.map(|(res, ldr)| (res.get(NR..).unwrap_or(&[]), ldr)), relu: fin.relu };
    // SAFETY: the two halves are inside the caller's tile.
    unsafe {
        tile(path, kc, a, b0, c, ldc, rows, cols.min(NR), init, fin);
        if c1 > 0 {
            tile(path, kc, a, b1, c.wrapping_add(NR), ldc, rows, c1, init1, fin1);
        }
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
fn bias_fits(init: Init<'_>, rows: usize, cols: usize) -> bool {
    match init {
        Init::Zero | Init::Load => true,
        Init::Cols(b) => b.len() >= cols,
        Init::Rows(b) => b.len() >= rows,
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
fn residual_fits(fin: Fin<'_>, rows: usize, cols: usize) -> bool {
    match fin.residual {
        None => true,
        Some((res, ldr)) => ldr >= cols && res.len() >= (rows - 1) * ldr + cols,
    }
}

pub(crate) mod portable {
    use super::{MR, NR};

    /// `t[r][j] += sum_p a[p*6 + r] * b[p*16 + j]` (lengths checked by the
    /// caller), as two 6 x 8 halves so the accumulators stay in registers.
    pub(crate) fn kernel(kc: usize, a: &[f32], b: &[f32], t: &mut [[f32; NR]; MR]) {
        const H: usize = NR / 2;
        for half in 0..2 {
            let mut acc = [[0.0f32; H]; MR];
            for (r, row) in acc.iter_mut().enumerate() {
                row.copy_from_slice(&t[r][half * H..(half + 1) * H]);
            }
            for (ap, bp) in a.chunks_exact(MR).zip(b.chunks_exact(NR)).take(kc) {
                let Ok(bv) = <&[f32; H]>::try_from(&bp[half * H..(half + 1) * H]) else {
                    continue;
                };
                for (row, &x) in acc.iter_mut().zip(ap) {
                    for j in 0..H {
                        row[j] += x * bv[j];
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                t[r][half * H..(half + 1) * H].copy_from_slice(row);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use super::{Fin, Init, MR, NR};
    use core::arch::x86_64::*;

    /// The 6 x 16 AVX2/FMA tile, stored to `c` (row stride `ldc`). Row `r`
    /// of `A` at depth `p` is `*a[r].add(p * step)`.
    ///
    /// # Safety
    /// The CPU supports AVX2 and FMA; `a[r].add(p * step)` is readable for
    /// `r < 6`, `p < kc`; `b` holds `kc * 16` floats; `c` is valid for reads
    /// (when `init` is `Load`) and writes of a full 6 x 16 tile with stride
    /// `ldc`; a `Cols` bias holds 16 floats, a `Rows` bias 6; a residual
    /// covers a full tile with its stride.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn kernel(
        kc: usize,
        a: &[*const f32; MR],
        step: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        init: Init<'_>,
        fin: Fin<'_>,
    ) {
        let z = _mm256_setzero_ps();
        let mut acc = [[z; 2]; MR];
        // Start fetching the C tile now; it is stored after the k loop.
        for r in 0..MR {
            let row = c.wrapping_add(r * ldc).cast::<i8>();
            _mm_prefetch::<_MM_HINT_T0>(row);
            _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(60));
        }
        match init {
            Init::Zero => {}
            Init::Load => {
                for (r, row) in acc.iter_mut().enumerate() {
                    // SAFETY: full tile readable (contract).
                    unsafe {
                        row[0] = _mm256_loadu_ps(c.add(r * ldc));
                        row[1] = _mm256_loadu_ps(c.add(r * ldc + 8));
                    }
                }
            }
            Init::Cols(bias) => {
                // SAFETY: 16 bias values (contract).
                let (b0, b1) = unsafe { (_mm256_loadu_ps(bias.as_ptr()), _mm256_loadu_ps(bias.as_ptr().add(8))) };
                for row in acc.iter_mut() {
                    *row = [b0, b1];
                }
            }
            Init::Rows(bias) => {
                for (row, &v) in acc.iter_mut().zip(bias) {
                    let x = _mm256_set1_ps(v);
                    *row = [x, x];
                }
            }
        }
        let mut bp = b;
        let mut off = 0;
        for _ in 0..kc {
            // SAFETY: p < kc: a[r] + p*step and b[p*16 .. p*16+16] are in
            // bounds (contract); `bp` advances by one panel row.
            unsafe {
                let b0 = _mm256_loadu_ps(bp);
                let b1 = _mm256_loadu_ps(bp.add(8));
                for (row, &ar) in acc.iter_mut().zip(a) {
                    let x = _mm256_broadcast_ss(&*ar.add(off));
                    row[0] = _mm256_fmadd_ps(x, b0, row[0]);
                    row[1] = _mm256_fmadd_ps(x, b1, row[1]);
                }
                off += step;
                bp = bp.add(NR);
            }
        }
        if let Some((res, ldr)) = fin.residual {
            let rp = res.as_ptr();
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: the residual covers a full tile (contract).
                unsafe {
                    row[0] = _mm256_add_ps(row[0], _mm256_loadu_ps(rp.add(r * ldr)));
                    row[1] = _mm256_add_ps(row[1], _mm256_loadu_ps(rp.add(r * ldr + 8)));
                }
            }
        }
        if fin.relu {
            for row in acc.iter_mut() {
                // max(0, x) returns x when x is NaN (second operand), like
                // torch.relu; -0.0 stays -0.0 as in the scalar path.
                row[0] = _mm256_max_ps(z, row[0]);
                row[1] = _mm256_max_ps(z, row[1]);
            }
        }
        for (r, row) in acc.iter().enumerate() {
            // SAFETY: full tile writable (contract).
            unsafe {
                _mm256_storeu_ps(c.add(r * ldc), row[0]);
                _mm256_storeu_ps(c.add(r * ldc + 8), row[1]);
            }
        }
        let _ = NR;
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use super::{Fin, Init, MR, NR};
    use core::arch::x86_64::*;

    /// The 6 x 32 AVX-512F tile over two `B` panels, its first `rows`
    /// rows (1 to 6) stored to `c` (row stride `ldc`; the other rows are
    /// computed from whatever `A` rows `a` points them at, and dropped).
    /// Row `r` of `A` at depth `p` is `*a[r].add(p * step)`. Per element:
    /// the initial value, `fma(a, b, acc)` for `p` in order, `+ residual`,
    /// ReLU: the AVX2 tile's sequence (also its local-tile sequence for
    /// partial tiles, so a 4-row tile gives the bits of those rows of a
    /// 6-row one).
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `a[r].add(p * step)` is readable for
    /// `r < 6`, `p < kc`; `b0` and `b1` hold `kc * 16` floats each; `c` is
    /// valid for reads (when `init` is `Load`) and writes of a `rows x 32`
    /// tile with stride `ldc`; a `Cols` bias holds 32 floats, a `Rows`
    /// bias `rows`; a residual covers a `rows x 32` tile with its stride.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn kernel(
        kc: usize,
        a: &[*const f32; MR],
        step: usize,
        b0: *const f32,
        b1: *const f32,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        init: Init<'_>,
        fin: Fin<'_>,
    ) {
        let z = _mm512_setzero_ps();
        let mut acc = [[z; 2]; MR];
        let rows = rows.min(MR);
        for r in 0..rows {
            let row = c.wrapping_add(r * ldc).cast::<i8>();
            _mm_prefetch::<_MM_HINT_T0>(row);
            _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(64));
        }
        match init {
            Init::Zero => {}
            Init::Load => {
                for (r, row) in acc.iter_mut().enumerate().take(rows) {
                    // SAFETY: the tile's rows are readable (contract).
                    unsafe {
                        row[0] = _mm512_loadu_ps(c.add(r * ldc));
                        row[1] = _mm512_loadu_ps(c.add(r * ldc + NR));
                    }
                }
            }
            Init::Cols(bias) => {
                // SAFETY: 32 bias values (contract).
                let (v0, v1) = unsafe { (_mm512_loadu_ps(bias.as_ptr()), _mm512_loadu_ps(bias.as_ptr().add(NR))) };
                for row in acc.iter_mut() {
                    *row = [v0, v1];
                }
            }
            Init::Rows(bias) => {
                for (row, &v) in acc.iter_mut().zip(bias) {
                    let x = _mm512_set1_ps(v);
                    *row = [x, x];
                }
            }
        }
        let (mut p0, mut p1) = (b0, b1);
        let mut off = 0;
        for _ in 0..kc {
            // SAFETY: p < kc: a[r] + p*step, b0/b1[p*16 .. p*16+16] are in
            // bounds (contract); the panel pointers advance by one row.
            unsafe {
                let v0 = _mm512_loadu_ps(p0);
                let v1 = _mm512_loadu_ps(p1);
                for (row, &ar) in acc.iter_mut().zip(a) {
                    let x = _mm512_set1_ps(*ar.add(off));
                    row[0] = _mm512_fmadd_ps(x, v0, row[0]);
                    row[1] = _mm512_fmadd_ps(x, v1, row[1]);
                }
                off += step;
                p0 = p0.add(NR);
                p1 = p1.add(NR);
            }
        }
        if let Some((res, ldr)) = fin.residual {
            let rp = res.as_ptr();
            for (r, row) in acc.iter_mut().enumerate().take(rows) {
                // SAFETY: the residual covers the tile's rows (contract).
                unsafe {
                    row[0] = _mm512_add_ps(row[0], _mm512_loadu_ps(rp.add(r * ldr)));
                    row[1] = _mm512_add_ps(row[1], _mm512_loadu_ps(rp.add(r * ldr + NR)));
                }
            }
        }
        if fin.relu {
            for row in acc.iter_mut() {
                // As in the AVX2 tile: NaN passes (second operand), -0.0
                // stays.
                row[0] = _mm512_max_ps(z, row[0]);
                row[1] = _mm512_max_ps(z, row[1]);
            }
        }
        for (r, row) in acc.iter().enumerate().take(rows) {
            // SAFETY: the tile's rows are writable (contract).
            unsafe {
                _mm512_storeu_ps(c.add(r * ldc), row[0]);
                _mm512_storeu_ps(c.add(r * ldc + NR), row[1]);
            }
        }
    }
}

#[cfg(target_arch = "aarch64")]
pub(crate) mod neon {
    use super::{Fin, Init, MR, NR};
    use core::arch::aarch64::*;

    /// Q registers per tile row (16 columns of 4 lanes).
    const QR: usize = NR / 4;

    /// The 6 x 16 NEON tile, stored to `c` (row stride `ldc`). Row `r` of
    /// `A` at depth `p` is `*a[r].add(p * step)`. Per element: the initial
    /// value, `fma(a, b, acc)` for `p` in order, `+ residual`, ReLU (`x <
    /// 0 ? 0 : x`, so NaN and -0.0 pass as in the scalar epilogue): the
    /// AVX2 tile's sequence.
    ///
    /// A packed panel (`step == 6`, rows at `a[0] + r`) is read as three
    /// Q loads per two depths and multiplied by element (`fmla v.4s, v.4s,
    /// v.s[i]`): 48 FMAs for 11 loads, at most 31 of the 32 registers
    /// live. A row-major `A` read in place broadcasts each row's
    /// value instead (`ld1r`): the same arithmetic.
    ///
    /// # Safety
    /// The CPU supports NEON; `a[r].add(p * step)` is readable for `r <
    /// 6`, `p < kc`; `b` holds `kc * 16` floats; `c` is valid for reads
    /// (when `init` is `Load`) and writes of a full 6 x 16 tile with stride
    /// `ldc`; a `Cols` bias holds 16 floats, a `Rows` bias 6; a residual
    /// covers a full tile with its stride.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "neon")]
    pub(crate) unsafe fn kernel(
        kc: usize,
        a: &[*const f32; MR],
        step: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        init: Init<'_>,
        fin: Fin<'_>,
    ) {
        let z = vdupq_n_f32(0.0);
        let mut acc = [[z; QR]; MR];
        match init {
            Init::Zero => {}
            Init::Load => {
                for (r, row) in acc.iter_mut().enumerate() {
                    for (q, v) in row.iter_mut().enumerate() {
                        // SAFETY: full tile readable (contract).
                        *v = unsafe { vld1q_f32(c.add(r * ldc + 4 * q)) };
                    }
                }
            }
            Init::Cols(bias) => {
                // SAFETY: 16 bias values (contract).
                let bv: [float32x4_t; QR] = core::array::from_fn(|q| unsafe { vld1q_f32(bias.as_ptr().add(4 * q)) });
                for row in acc.iter_mut() {
                    *row = bv;
                }
            }
            Init::Rows(bias) => {
                // Six rows whatever `bias.len()` (6 by contract): a fixed
                // trip count keeps every accumulator in a register (with
                // `zip` the count is dynamic, the tile an array in memory
                // stored back on every `p`).
                for (r, row) in acc.iter_mut().enumerate() {
                    if let Some(&v) = bias.get(r) {
                        *row = [vdupq_n_f32(v); QR];
                    }
                }
            }
        }
        let packed = step == MR && (0..MR).all(|r| a[r] == a[0].wrapping_add(r));
        let mut bp = b;
        // The k loop works on its own copy, indexed only by constants, so
        // it lives in 24 registers for the whole loop.
        let mut t = acc;
        if packed {
            let mut ap = a[0];
            let mut left = kc;
            // Two depths at a time: their 12 A floats in three Q loads
            // (rows 0-3 of p in a0, 4-5 in a1[0..2]; rows 0-1 of p+1 in
            // a1[2..4], 2-5 in a2), so per 48 FMAs 11 loads and one loop
            // step (LLVM's Neoverse N1 model is then FMA-bound, not
            // dispatch-bound; benches/README.md). Per element the same
            // FMAs in the same order.
            while left >= 2 {
                // SAFETY: p + 1 < kc: the panel's 12 floats at ap and its
                // 32 B values at bp are in bounds (contract); both advance
                // by two panel rows.
                unsafe {
                    let a0 = vld1q_f32(ap);
                    let a1 = vld1q_f32(ap.add(4));
                    let a2 = vld1q_f32(ap.add(8));
                    let bv: [float32x4_t; QR] = core::array::from_fn(|q| vld1q_f32(bp.add(4 * q)));
                    for q in 0..QR {
                        t[0][q] = vfmaq_laneq_f32::<0>(t[0][q], bv[q], a0);
                        t[1][q] = vfmaq_laneq_f32::<1>(t[1][q], bv[q], a0);
                        t[2][q] = vfmaq_laneq_f32::<2>(t[2][q], bv[q], a0);
                        t[3][q] = vfmaq_laneq_f32::<3>(t[3][q], bv[q], a0);
                        t[4][q] = vfmaq_laneq_f32::<0>(t[4][q], bv[q], a1);
                        t[5][q] = vfmaq_laneq_f32::<1>(t[5][q], bv[q], a1);
                    }
                    let bv: [float32x4_t; QR] = core::array::from_fn(|q| vld1q_f32(bp.add(NR + 4 * q)));
                    for q in 0..QR {
                        t[0][q] = vfmaq_laneq_f32::<2>(t[0][q], bv[q], a1);
                        t[1][q] = vfmaq_laneq_f32::<3>(t[1][q], bv[q], a1);
                        t[2][q] = vfmaq_laneq_f32::<0>(t[2][q], bv[q], a2);
                        t[3][q] = vfmaq_laneq_f32::<1>(t[3][q], bv[q], a2);
                        t[4][q] = vfmaq_laneq_f32::<2>(t[4][q], bv[q], a2);
                        t[5][q] = vfmaq_laneq_f32::<3>(t[5][q], bv[q], a2);
                    }
                    ap = ap.add(2 * MR);
                    bp = bp.add(2 * NR);
                }
                left -= 2;
            }
            if left == 1 {
                // SAFETY: the last depth: the panel's 6 floats at ap and
                // its 16 B values at bp are in bounds (contract).
                unsafe {
                    let a03 = vld1q_f32(ap);
                    let a45 = vld1_f32(ap.add(4));
                    let bv: [float32x4_t; QR] = core::array::from_fn(|q| vld1q_f32(bp.add(4 * q)));
                    for q in 0..QR {
                        t[0][q] = vfmaq_laneq_f32::<0>(t[0][q], bv[q], a03);
                        t[1][q] = vfmaq_laneq_f32::<1>(t[1][q], bv[q], a03);
                        t[2][q] = vfmaq_laneq_f32::<2>(t[2][q], bv[q], a03);
                        t[3][q] = vfmaq_laneq_f32::<3>(t[3][q], bv[q], a03);
                        t[4][q] = vfmaq_lane_f32::<0>(t[4][q], bv[q], a45);
                        t[5][q] = vfmaq_lane_f32::<1>(t[5][q], bv[q], a45);
                    }
                }
            }
        } else {
            let mut off = 0;
            for _ in 0..kc {
                // SAFETY: p < kc: a[r] + p*step and b[p*16 .. p*16+16] are
                // in bounds (contract); `bp` advances by one panel row.
                unsafe {
                    let bv: [float32x4_t; QR] = core::array::from_fn(|q| vld1q_f32(bp.add(4 * q)));
                    for (row, &ar) in t.iter_mut().zip(a) {
                        let x = vld1q_dup_f32(ar.add(off));
                        for (v, &bq) in row.iter_mut().zip(&bv) {
                            *v = vfmaq_f32(*v, bq, x);
                        }
                    }
                    off += step;
                    bp = bp.add(NR);
                }
            }
        }
        acc = t;
        if let Some((res, ldr)) = fin.residual {
            let rp = res.as_ptr();
            for (r, row) in acc.iter_mut().enumerate() {
                for (q, v) in row.iter_mut().enumerate() {
                    // SAFETY: the residual covers a full tile (contract).
                    *v = vaddq_f32(*v, unsafe { vld1q_f32(rp.add(r * ldr + 4 * q)) });
                }
            }
        }
        if fin.relu {
            for row in acc.iter_mut() {
                for v in row.iter_mut() {
                    // x < 0 ? 0 : x: NaN (compare false) and -0.0 pass, as
                    // in the scalar epilogue and the AVX2 `max(0, x)`.
                    *v = vbslq_f32(vcltq_f32(*v, z), z, *v);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (q, v) in row.iter().enumerate() {
                // SAFETY: full tile writable (contract).
                unsafe { vst1q_f32(c.add(r * ldc + 4 * q), *v) };
            }
        }
    }
}
