//! Multi-scale bilinear sampling with a weighted sum (the core of
//! multi-scale deformable attention, `grid_sample` semantics).
//!
//! The value maps are token-major: level `l` holds `h_l * w_l` rows of a
//! matrix with row stride `ld`, starting at row `start_l`; a sample reads
//! the channel group `ch0 .. ch0 + out.len()` of a row. A location
//! `(lx, ly)` is normalized (`[0, 1]` across the map) and unnormalized as
//! `grid_sample(align_corners=False)` does: `x = ((2 lx - 1 + 1) w - 1) / 2`;
//! corners outside the map count as zero.
//!
//! `out = sum_i a_i * bilinear(map_{l(i)}, loc_i)`, samples in order, the
//! four corners of each in the order (x0, y0), (x1, y0), (x0, y1), (x1, y1).
//! The AVX2 path keeps the channel group in registers across all samples
//! and gathers each corner's channels with vector loads and FMAs; the
//! AVX-512 path does the same with 16-wide corner tables and ZMM
//! accumulators, in the same order with the same operations (the same
//! bits); the NEON path computes each sample's corners with the scalar
//! formula (the AVX2 table's arithmetic) and accumulates the channel group
//! in Q registers with the same FMAs in the same order (the same bits
//! again); the other paths add `(a * w_corner) * v` in scalar order.

use super::exec::Path;
use super::{exact, KernelError};

/// One level's map inside the value matrix.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Level {
    /// First row of the level.
    pub start: usize,
    pub h: usize,
    pub w: usize,
}

/// The four corners of one sample: token indices (`usize::MAX` when
/// outside) and bilinear weights already multiplied by the sample weight.
#[derive(Clone, Copy)]
struct Corners {
    tok: [usize; 4],
    f: [f32; 4],
}

#[inline(always)]
fn corners(lv: &Level, lx: f32, ly: f32, a: f32) -> Option<Corners> {
    let (w, h) = (lv.w as f32, lv.h as f32);
    let gx = 2.0 * lx - 1.0;
    let gy = 2.0 * ly - 1.0;
    let x = ((gx + 1.0) * w - 1.0) / 2.0;
    let y = ((gy + 1.0) * h - 1.0) / 2.0;
    if !(x.is_finite() && y.is_finite()) {
        return None;
    }
    let x0 = libm::floorf(x);
    let y0 = libm::floorf(y);
    let (x1, y1) = (x0 + 1.0, y0 + 1.0);
    let cs = [
        (x0, y0, (x1 - x) * (y1 - y)),
        (x1, y0, (x - x0) * (y1 - y)),
        (x0, y1, (x1 - x) * (y - y0)),
        (x1, y1, (x - x0) * (y - y0)),
    ];
    let mut out = Corners { tok: [usize::MAX; 4], f: [0.0; 4] };
    for (i, (cx, cy, wgt)) in cs.into_iter().enumerate() {
        if cx < 0.0 || cy < 0.0 || cx >= w || cy >= h {
            continue;
        }
        out.tok[i] = lv.start + cy as usize * lv.w + cx as usize;
        out.f[i] = a * wgt;
    }
    Some(out)
}

/// `out = sum_i weights[i] * bilinear(levels[i / points], locs[i])` over the
/// channel group `ch0 .. ch0 + out.len()` of `value` (rows of stride `ld`).
/// `locs` holds `(lx, ly)` pairs, one per weight; `levels.len() * points`
/// samples. Rows outside `value` read as zero (never panics).
#[allow(clippy::too_many_arguments)] // the sampling problem is these arrays
pub fn sample_sum(
    path: Path,
    value: &[f32],
    ld: usize,
    ch0: usize,
    levels: &[Level],
    points: usize,
    locs: &[f32],
    weights: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "sample_sum";
    let n = levels.len() * points;
    exact(K, "weights (levels*points)", n, weights.len())?;
    exact(K, "locs (2*levels*points)", 2 * n, locs.len())?;
    if ch0 + out.len() > ld {
        return Err(KernelError::Shape {
            kernel: K,
            what: "channel group (within the row stride)",
            expected: ld,
            got: ch0 + out.len(),
        });
    }
    let rows = value.len() / ld.max(1);
    let hd = out.len();
    #[cfg(target_arch = "x86_64")]
    if path == Path::Avx512 && matches!(hd, 16 | 32 | 64) && i32::try_from(rows).is_ok() {
        // SAFETY: Path::Avx512 is only selected when the host stated
        // AVX-512F (and AVX2 + FMA). Every row read is checked against
        // `rows` (so `tok * ld + ch0 + hd <= value.len()`, ch0 + hd <= ld).
        unsafe {
            match hd {
                32 => avx512::sample::<2>(value, ld, ch0, rows, levels, points, locs, weights, out),
                16 => avx512::sample::<1>(value, ld, ch0, rows, levels, points, locs, weights, out),
                _ => avx512::sample::<4>(value, ld, ch0, rows, levels, points, locs, weights, out),
            }
        }
        return Ok(());
    }
    #[cfg(target_arch = "x86_64")]
    if path.avx2() && hd.is_multiple_of(8) && hd > 0 {
        // SAFETY: the caller stated AVX2 + FMA (Path::Avx2Fma is only
        // selected then). Every row read is checked against `rows` (so
        // `tok * ld + ch0 + hd <= value.len()`, with ch0 + hd <= ld).
        unsafe {
            match hd {
                32 => avx2::sample::<4>(value, ld, ch0, rows, levels, points, locs, weights, out),
                16 => avx2::sample::<2>(value, ld, ch0, rows, levels, points, locs, weights, out),
                64 => avx2::sample::<8>(value, ld, ch0, rows, levels, points, locs, weights, out),
                _ => avx2::sample_any(value, ld, ch0, rows, levels, points, locs, weights, out),
            }
        }
        return Ok(());
    }
    #[cfg(target_arch = "aarch64")]
    if path == Path::Neon && hd.is_multiple_of(4) && hd > 0 {
        // SAFETY: Path::Neon is only selected when NEON was stated or is
        // in the compile target's baseline. Every row read is checked
        // against `rows` (so `tok * ld + ch0 + hd <= value.len()`, with
        // ch0 + hd <= ld).
        unsafe {
            match hd {
                32 => neon::sample::<8>(value, ld, ch0, rows, levels, points, locs, weights, out),
                16 => neon::sample::<4>(value, ld, ch0, rows, levels, points, locs, weights, out),
                64 => neon::sample::<16>(value, ld, ch0, rows, levels, points, locs, weights, out),
                _ => neon::sample_any(value, ld, ch0, rows, levels, points, locs, weights, out),
            }
        }
        return Ok(());
    }
    let _ = path;
    out.fill(0.0);
    for (i, (&a, loc)) in weights.iter().zip(locs.chunks_exact(2)).enumerate() {
        let Some(lv) = levels.get(i / points.max(1)) else {
            break;
        };
        let Some(cs) = corners(lv, loc[0], loc[1], a) else {
            continue;
        };
        for (&tok, &f) in cs.tok.iter().zip(&cs.f) {
            if tok >= rows {
                continue;
            }
            let base = tok * ld + ch0;
            let Some(row) = value.get(base..base + hd) else {
                continue;
            };
            for (o, v) in out.iter_mut().zip(row) {
                *o += f * v;
            }
        }
    }
    Ok(())
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::{corners, Level};
    use core::arch::aarch64::*;

    /// Channel group of `4 * NV` floats in `NV` Q accumulators (16 at most,
    /// half the register file); per sample the scalar corners, per valid
    /// corner one broadcast weight and `NV` loads and FMAs, in the AVX2
    /// path's order.
    ///
    /// # Safety
    /// NEON available; `out.len() == 4 * NV`; `ch0 + out.len() <= ld`;
    /// `rows * ld <= value.len()`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "neon")]
    pub(super) unsafe fn sample<const NV: usize>(
        value: &[f32],
        ld: usize,
        ch0: usize,
        rows: usize,
        levels: &[Level],
        points: usize,
        locs: &[f32],
        weights: &[f32],
        out: &mut [f32],
    ) {
        let mut acc = [vdupq_n_f32(0.0); NV];
        let vp = value.as_ptr();
        for (i, (&a, loc)) in weights.iter().zip(locs.chunks_exact(2)).enumerate() {
            let Some(lv) = levels.get(i / points.max(1)) else {
                break;
            };
            let Some(cs) = corners(lv, loc[0], loc[1], a) else {
                continue;
            };
            for (&tok, &f) in cs.tok.iter().zip(&cs.f) {
                if tok >= rows {
                    continue;
                }
                let fv = vdupq_n_f32(f);
                let base = tok * ld + ch0;
                for (v, a) in acc.iter_mut().enumerate() {
                    // SAFETY: tok < rows, ch0 + 4*NV <= ld: the 4 floats at
                    // base + 4v lie inside `value`.
                    let x = unsafe { vld1q_f32(vp.add(base + 4 * v)) };
                    *a = vfmaq_f32(*a, fv, x);
                }
            }
        }
        for (v, a) in acc.iter().enumerate() {
            if let Some(dst) = out.get_mut(4 * v..4 * v + 4) {
                // SAFETY: `dst` holds 4 floats.
                unsafe { vst1q_f32(dst.as_mut_ptr(), *a) };
            }
        }
    }

    /// Any multiple of 4 channels, accumulating in `out` (the AVX2
    /// `sample_any` order).
    ///
    /// # Safety
    /// As [`sample`], with `out.len() % 4 == 0`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "neon")]
    pub(super) unsafe fn sample_any(
        value: &[f32],
        ld: usize,
        ch0: usize,
        rows: usize,
        levels: &[Level],
        points: usize,
        locs: &[f32],
        weights: &[f32],
        out: &mut [f32],
    ) {
        out.fill(0.0);
        let vp = value.as_ptr();
        let hd = out.len();
        for (i, (&a, loc)) in weights.iter().zip(locs.chunks_exact(2)).enumerate() {
            let Some(lv) = levels.get(i / points.max(1)) else {
                break;
            };
            let Some(cs) = corners(lv, loc[0], loc[1], a) else {
                continue;
            };
            for (&tok, &f) in cs.tok.iter().zip(&cs.f) {
                if tok >= rows {
                    continue;
                }
                let fv = vdupq_n_f32(f);
                let mut c = 0;
                while c + 4 <= hd {
                    // SAFETY: tok < rows and ch0 + hd <= ld keep the load in
                    // `value`; c + 4 <= hd keeps the store in `out`.
                    unsafe {
                        let x = vld1q_f32(vp.add(tok * ld + ch0 + c));
                        let o = out.as_mut_ptr().add(c);
                        vst1q_f32(o, vfmaq_f32(vld1q_f32(o), fv, x));
                    }
                    c += 4;
                }
            }
        }
    }
}

/// The per-sample inputs of `N` SIMD lanes (samples `i0 .. i0 + cnt`,
/// `cnt <= N`): location, weight and level size / start; lanes past `cnt`
/// keep harmless defaults (location 0, weight 0, a 1 x 1 level).
#[cfg(target_arch = "x86_64")]
struct Lanes<const N: usize> {
    lx: [f32; N],
    ly: [f32; N],
    a: [f32; N],
    w: [f32; N],
    h: [f32; N],
    wi: [i32; N],
    st: [i32; N],
}

#[cfg(target_arch = "x86_64")]
impl<const N: usize> Lanes<N> {
    #[inline]
    fn gather(levels: &[Level], points: usize, locs: &[f32], weights: &[f32], i0: usize, cnt: usize) -> Self {
        let mut l = Self { lx: [0.0; N], ly: [0.0; N], a: [0.0; N], w: [1.0; N], h: [1.0; N], wi: [0; N], st: [0; N] };
        for k in 0..cnt.min(N) {
            let i = i0 + k;
            let lv = levels.get(i / points.max(1)).copied().unwrap_or_default();
            l.lx[k] = locs.get(2 * i).copied().unwrap_or(f32::NAN);
            l.ly[k] = locs.get(2 * i + 1).copied().unwrap_or(f32::NAN);
            l.a[k] = weights.get(i).copied().unwrap_or(0.0);
            l.w[k] = lv.w as f32;
            l.h[k] = lv.h as f32;
            l.wi[k] = lv.w as i32;
            l.st[k] = lv.start as i32;
        }
        l
    }
}

/// Prefetch every cache line of `bytes` bytes from `row` (prefetches never
/// fault, so the address need not be valid).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "sse")]
fn prefetch_group(row: *const i8, bytes: usize) {
    use core::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
    let mut off = 0;
    while off < bytes {
        _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(off));
        off += 64;
    }
    _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(bytes - 1));
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{corners, prefetch_group, Lanes, Level};
    use core::arch::x86_64::*;

    /// Corner table of up to 8 samples at a time: token index (or
    /// `usize::MAX`) and weight of each of the four corners, computed with
    /// vector arithmetic (the same formula as `corners`, FMA-free).
    struct Table {
        tok: [[usize; 8]; 4],
        f: [[f32; 8]; 4],
    }

    /// Fill the corner table for samples `i0 .. i0 + cnt` (cnt <= 8).
    ///
    /// # Safety
    /// AVX2 available.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn table(
        levels: &[Level],
        points: usize,
        locs: &[f32],
        weights: &[f32],
        i0: usize,
        cnt: usize,
        rows: usize,
        t: &mut Table,
    ) {
        let Lanes { lx, ly, a, w, h, wi, st } = Lanes::<8>::gather(levels, points, locs, weights, i0, cnt);
        // SAFETY (all loads/stores below): the arrays hold 8 values.
        let ld = |v: &[f32; 8]| unsafe { _mm256_loadu_ps(v.as_ptr()) };
        let ldi = |v: &[i32; 8]| unsafe { _mm256_loadu_si256(v.as_ptr().cast()) };
        let (vw, vh, va) = (ld(&w), ld(&h), ld(&a));
        let one = _mm256_set1_ps(1.0);
        let two = _mm256_set1_ps(2.0);
        let zero = _mm256_setzero_ps();
        // x = ((2 lx - 1 + 1) w - 1) / 2, as the scalar path rounds it.
        let gx = _mm256_sub_ps(_mm256_mul_ps(two, ld(&lx)), one);
        let gy = _mm256_sub_ps(_mm256_mul_ps(two, ld(&ly)), one);
        let x = _mm256_div_ps(_mm256_sub_ps(_mm256_mul_ps(_mm256_add_ps(gx, one), vw), one), two);
        let y = _mm256_div_ps(_mm256_sub_ps(_mm256_mul_ps(_mm256_add_ps(gy, one), vh), one), two);
        // Finite: x - x == 0 (NaN for NaN and +-inf).
        let fin = _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_EQ_OQ>(_mm256_sub_ps(x, x), zero),
            _mm256_cmp_ps::<_CMP_EQ_OQ>(_mm256_sub_ps(y, y), zero),
        );
        let x0 = _mm256_floor_ps(x);
        let y0 = _mm256_floor_ps(y);
        let x1 = _mm256_add_ps(x0, one);
        let y1 = _mm256_add_ps(y0, one);
        let (wx0, wx1) = (_mm256_sub_ps(x1, x), _mm256_sub_ps(x, x0));
        let (wy0, wy1) = (_mm256_sub_ps(y1, y), _mm256_sub_ps(y, y0));
        let corners = [(x0, y0, wx0, wy0), (x1, y0, wx1, wy0), (x0, y1, wx0, wy1), (x1, y1, wx1, wy1)];
        let (vwi, vst) = (ldi(&wi), ldi(&st));
        for (c, (cx, cy, wx, wy)) in corners.into_iter().enumerate() {
            let inside = _mm256_and_ps(
                _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(cx, zero), _mm256_cmp_ps::<_CMP_GE_OQ>(cy, zero)),
                _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(cx, vw), _mm256_cmp_ps::<_CMP_LT_OQ>(cy, vh)),
            );
            let ok = _mm256_and_ps(inside, fin);
            let f = _mm256_and_ps(_mm256_mul_ps(va, _mm256_mul_ps(wx, wy)), ok);
            // Clamp before converting so masked-off lanes stay in range.
            let cxi = _mm256_cvttps_epi32(_mm256_and_ps(cx, ok));
            let cyi = _mm256_cvttps_epi32(_mm256_and_ps(cy, ok));
            let tok = _mm256_add_epi32(vst, _mm256_add_epi32(_mm256_mullo_epi32(cyi, vwi), cxi));
            let mut fo = [0.0f32; 8];
            let mut to = [0i32; 8];
            let mut mo = [0.0f32; 8];
            // SAFETY: the arrays hold 8 values.
            unsafe {
                _mm256_storeu_ps(fo.as_mut_ptr(), f);
                _mm256_storeu_si256(to.as_mut_ptr().cast(), tok);
                _mm256_storeu_ps(mo.as_mut_ptr(), ok);
            }
            for k in 0..8 {
                let valid = k < cnt && mo[k].to_bits() != 0 && (to[k] as usize) < rows;
                t.tok[c][k] = if valid { to[k] as usize } else { usize::MAX };
                t.f[c][k] = if valid { fo[k] } else { 0.0 };
            }
        }
    }

    /// Channel group of `8 * NV` floats in `NV` YMM accumulators; corner
    /// tables for eight samples at a time, their rows prefetched before
    /// they are accumulated.
    ///
    /// # Safety
    /// AVX2 + FMA available; `out.len() == 8 * NV`; `ch0 + out.len() <= ld`;
    /// `rows * ld <= value.len()`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sample<const NV: usize>(
        value: &[f32],
        ld: usize,
        ch0: usize,
        rows: usize,
        levels: &[Level],
        points: usize,
        locs: &[f32],
        weights: &[f32],
        out: &mut [f32],
    ) {
        let mut acc = [_mm256_setzero_ps(); NV];
        let vp = value.as_ptr();
        let n = weights.len().min(locs.len() / 2);
        let mut t = Table { tok: [[usize::MAX; 8]; 4], f: [[0.0; 8]; 4] };
        let mut i0 = 0;
        while i0 < n {
            let cnt = (n - i0).min(8);
            // SAFETY: AVX2 available (contract).
            unsafe { table(levels, points, locs, weights, i0, cnt, rows, &mut t) };
            for c in 0..4 {
                for &tok in &t.tok[c][..cnt] {
                    if tok != usize::MAX {
                        // Every cache line of the channel group.
                        prefetch_group(vp.wrapping_add(tok * ld + ch0).cast::<i8>(), 32 * NV);
                    }
                }
            }
            for k in 0..cnt {
                for c in 0..4 {
                    let tok = t.tok[c][k];
                    if tok == usize::MAX {
                        continue;
                    }
                    let fv = _mm256_set1_ps(t.f[c][k]);
                    for (v, a) in acc.iter_mut().enumerate() {
                        // SAFETY: tok < rows, ch0 + 8*NV <= ld: the 8 floats
                        // at tok*ld + ch0 + 8v lie inside `value`.
                        let x = unsafe { _mm256_loadu_ps(vp.add(tok * ld + ch0 + 8 * v)) };
                        *a = _mm256_fmadd_ps(fv, x, *a);
                    }
                }
            }
            i0 += cnt;
        }
        for (v, a) in acc.iter().enumerate() {
            if let Some(dst) = out.get_mut(8 * v..8 * v + 8) {
                // SAFETY: `dst` holds 8 floats.
                unsafe { _mm256_storeu_ps(dst.as_mut_ptr(), *a) };
            }
        }
    }

    /// Any multiple of 8 channels, accumulating in `out`.
    ///
    /// # Safety
    /// As [`sample`], with `out.len() % 8 == 0`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sample_any(
        value: &[f32],
        ld: usize,
        ch0: usize,
        rows: usize,
        levels: &[Level],
        points: usize,
        locs: &[f32],
        weights: &[f32],
        out: &mut [f32],
    ) {
        out.fill(0.0);
        let vp = value.as_ptr();
        let hd = out.len();
        for (i, (&a, loc)) in weights.iter().zip(locs.chunks_exact(2)).enumerate() {
            let Some(lv) = levels.get(i / points.max(1)) else {
                break;
            };
            let Some(cs) = corners(lv, loc[0], loc[1], a) else {
                continue;
            };
            for (&tok, &f) in cs.tok.iter().zip(&cs.f) {
                if tok >= rows {
                    continue;
                }
                let fv = _mm256_set1_ps(f);
                let mut c = 0;
                while c + 8 <= hd {
                    // SAFETY: tok < rows and ch0 + hd <= ld keep the load in
                    // `value`; c + 8 <= hd keeps the store in `out`.
                    unsafe {
                        let x = _mm256_loadu_ps(vp.add(tok * ld + ch0 + c));
                        let o = out.as_mut_ptr().add(c);
                        _mm256_storeu_ps(o, _mm256_fmadd_ps(fv, x, _mm256_loadu_ps(o)));
                    }
                    c += 8;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{prefetch_group, Lanes, Level};
    use core::arch::x86_64::*;

    /// Corner table of up to 16 samples: token index (-1 when the corner
    /// is outside the map, the location is not finite, or the row is past
    /// `rows`) and weight (0 then) of each of the four corners.
    struct Table {
        tok: [[i32; 16]; 4],
        f: [[f32; 16]; 4],
    }

    /// Fill the table for samples `i0 .. i0 + cnt` (cnt <= 16): the AVX2
    /// table's arithmetic, lane for lane.
    ///
    /// # Safety
    /// AVX-512F available; `rows <= i32::MAX`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn table(
        levels: &[Level],
        points: usize,
        locs: &[f32],
        weights: &[f32],
        i0: usize,
        cnt: usize,
        rows: usize,
        t: &mut Table,
    ) {
        let Lanes { lx, ly, a, w, h, wi, st } = Lanes::<16>::gather(levels, points, locs, weights, i0, cnt);
        // SAFETY (all loads/stores below): the arrays hold 16 values.
        let ld = |v: &[f32; 16]| unsafe { _mm512_loadu_ps(v.as_ptr()) };
        let ldi = |v: &[i32; 16]| unsafe { _mm512_loadu_si512(v.as_ptr().cast()) };
        let (vw, vh, va) = (ld(&w), ld(&h), ld(&a));
        let one = _mm512_set1_ps(1.0);
        let two = _mm512_set1_ps(2.0);
        let zero = _mm512_setzero_ps();
        let gx = _mm512_sub_ps(_mm512_mul_ps(two, ld(&lx)), one);
        let gy = _mm512_sub_ps(_mm512_mul_ps(two, ld(&ly)), one);
        let x = _mm512_div_ps(_mm512_sub_ps(_mm512_mul_ps(_mm512_add_ps(gx, one), vw), one), two);
        let y = _mm512_div_ps(_mm512_sub_ps(_mm512_mul_ps(_mm512_add_ps(gy, one), vh), one), two);
        let lanes: __mmask16 = if cnt >= 16 { 0xffff } else { (1u16 << cnt) - 1 };
        let fin = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(_mm512_sub_ps(x, x), zero)
            & _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(_mm512_sub_ps(y, y), zero)
            & lanes;
        const FLOOR: i32 = _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC;
        let x0 = _mm512_roundscale_ps::<FLOOR>(x);
        let y0 = _mm512_roundscale_ps::<FLOOR>(y);
        let x1 = _mm512_add_ps(x0, one);
        let y1 = _mm512_add_ps(y0, one);
        let (wx0, wx1) = (_mm512_sub_ps(x1, x), _mm512_sub_ps(x, x0));
        let (wy0, wy1) = (_mm512_sub_ps(y1, y), _mm512_sub_ps(y, y0));
        let corners = [(x0, y0, wx0, wy0), (x1, y0, wx1, wy0), (x0, y1, wx0, wy1), (x1, y1, wx1, wy1)];
        let (vwi, vst) = (ldi(&wi), ldi(&st));
        let vrows = _mm512_set1_epi32(rows as i32);
        let izero = _mm512_setzero_si512();
        let minus1 = _mm512_set1_epi32(-1);
        for (c, (cx, cy, wx, wy)) in corners.into_iter().enumerate() {
            let inside = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(cx, zero)
                & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(cy, zero)
                & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(cx, vw)
                & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(cy, vh);
            let ok = inside & fin;
            // Masked-off lanes convert 0.0 (in range), as in the AVX2 table.
            let cxi = _mm512_cvttps_epi32(_mm512_maskz_mov_ps(ok, cx));
            let cyi = _mm512_cvttps_epi32(_mm512_maskz_mov_ps(ok, cy));
            let tok = _mm512_add_epi32(vst, _mm512_add_epi32(_mm512_mullo_epi32(cyi, vwi), cxi));
            // The AVX2 table's `(tok as usize) < rows`: 0 <= tok < rows.
            let valid = ok & _mm512_cmpge_epi32_mask(tok, izero) & _mm512_cmplt_epi32_mask(tok, vrows);
            let f = _mm512_maskz_mov_ps(valid, _mm512_mul_ps(va, _mm512_mul_ps(wx, wy)));
            // SAFETY: the table rows hold 16 values.
            unsafe {
                _mm512_storeu_ps(t.f[c].as_mut_ptr(), f);
                _mm512_storeu_si512(t.tok[c].as_mut_ptr().cast(), _mm512_mask_blend_epi32(valid, minus1, tok));
            }
        }
    }

    /// Channel group of `16 * NZ` floats in `NZ` ZMM accumulators; corner
    /// tables for 16 samples at a time, their rows prefetched first.
    ///
    /// # Safety
    /// AVX-512F available; `out.len() == 16 * NZ`; `ch0 + out.len() <= ld`;
    /// `rows * ld <= value.len()`; `rows <= i32::MAX`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn sample<const NZ: usize>(
        value: &[f32],
        ld: usize,
        ch0: usize,
        rows: usize,
        levels: &[Level],
        points: usize,
        locs: &[f32],
        weights: &[f32],
        out: &mut [f32],
    ) {
        let mut acc = [_mm512_setzero_ps(); NZ];
        let vp = value.as_ptr();
        let n = weights.len().min(locs.len() / 2);
        let mut t = Table { tok: [[-1; 16]; 4], f: [[0.0; 16]; 4] };
        let mut i0 = 0;
        while i0 < n {
            let cnt = (n - i0).min(16);
            // SAFETY: AVX-512F available, rows <= i32::MAX (contract).
            unsafe { table(levels, points, locs, weights, i0, cnt, rows, &mut t) };
            for row in &t.tok {
                for &tok in &row[..cnt] {
                    if tok >= 0 {
                        prefetch_group(vp.wrapping_add(tok as usize * ld + ch0).cast::<i8>(), 64 * NZ);
                    }
                }
            }
            for k in 0..cnt {
                for c in 0..4 {
                    let tok = t.tok[c][k];
                    if tok < 0 {
                        continue;
                    }
                    let fv = _mm512_set1_ps(t.f[c][k]);
                    let base = tok as usize * ld + ch0;
                    for (v, a) in acc.iter_mut().enumerate() {
                        // SAFETY: 0 <= tok < rows and ch0 + 16*NZ <= ld: the
                        // 16 floats at base + 16v lie inside `value`.
                        let x = unsafe { _mm512_loadu_ps(vp.add(base + 16 * v)) };
                        *a = _mm512_fmadd_ps(fv, x, *a);
                    }
                }
            }
            i0 += cnt;
        }
        for (v, a) in acc.iter().enumerate() {
            if let Some(dst) = out.get_mut(16 * v..16 * v + 16) {
                // SAFETY: `dst` holds 16 floats.
                unsafe { _mm512_storeu_ps(dst.as_mut_ptr(), *a) };
            }
        }
    }
}
