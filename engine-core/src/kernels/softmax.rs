//! Softmax and sigmoid.

use super::exec::Path;
use super::{exact, mul, KernelError};

const LANES: usize = 8;

/// Maximum of a non-empty slice, ignoring NaN (a NaN input still makes the
/// softmax NaN through the sum).
fn max_of(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = x.chunks_exact(LANES);
    let rem = chunks.remainder();
    for ch in chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a = a.max(v);
        }
    }
    let mut m = f32::NEG_INFINITY;
    for &v in acc.iter().chain(rem) {
        m = m.max(v);
    }
    m
}

/// `x = softmax(x)` in place: `exp(x - max) / sum`, with `libm::expf` and
/// an f32 sum. An empty slice is left alone; a row of all `-inf` (or with a
/// NaN, or `+inf`) becomes NaN, as in torch.
pub fn softmax_inplace(x: &mut [f32]) {
    if x.is_empty() {
        return;
    }
    let m = max_of(x);
    let mut sum = 0.0f32;
    for v in x.iter_mut() {
        let e = libm::expf(*v - m);
        *v = e;
        sum += e;
    }
    let inv = 1.0 / sum;
    for v in x.iter_mut() {
        *v *= inv;
    }
}

/// Softmax over the last dimension of `x` `[rows, cols]`, in place.
pub fn softmax_rows(x: &mut [f32], rows: usize, cols: usize) -> Result<(), KernelError> {
    const K: &str = "softmax_rows";
    exact(K, "x (rows*cols)", mul(K, rows, cols)?, x.len())?;
    if cols == 0 {
        return Ok(());
    }
    for row in x.chunks_exact_mut(cols) {
        softmax_inplace(row);
    }
    Ok(())
}

/// Logistic sigmoid `1 / (1 + exp(-x))`: `sigmoid(+inf) = 1`,
/// `sigmoid(-inf) = 0` (exp overflows to +inf, 1/inf = 0), NaN -> NaN.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

/// [`sigmoid`] applied to every element in place.
pub fn sigmoid_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = sigmoid(*v);
    }
}

// ------------------------------------------------------------ fast path --

/// Below this `exp` is a subnormal; the fast path returns 0 there (an
/// absolute error under 1.2e-38).
const EXP_LO: f32 = -87.336_54;
/// Above this the fast path returns +inf (libm is finite up to 88.72; the
/// reduction below needs n <= 127). Softmax arguments are never positive.
const EXP_HI: f32 = 88.0;
const LOG2E: f32 = core::f32::consts::LOG2_E;
/// ln 2 split so that `n * LN2_HI` is exact for |n| < 2^9.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Cephes `expf` minimax coefficients on [-ln2/2, ln2/2] (about 1 ulp).
const P: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];

/// `exp(x)` by range reduction and a degree-5 polynomial: max relative
/// error about 2e-7 for -87.3 <= x <= 88; 0 below (where libm is subnormal)
/// and +inf above 88; NaN stays NaN. The portable and AVX2 softmax paths use
/// this formula; the reference path uses libm.
#[inline]
pub fn exp_fast(x: f32) -> f32 {
    if x.is_nan() {
        return x;
    }
    if x < EXP_LO {
        return 0.0;
    }
    if x > EXP_HI {
        return f32::INFINITY;
    }
    let n = libm::floorf(x * LOG2E + 0.5);
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = P[0];
    for &c in &P[1..] {
        p = p * r + c;
    }
    let y = p * r * r + r + 1.0;
    // 2^n for n in [-126, 127] (guaranteed by the clamps).
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// [`softmax_inplace`] on the given path: [`Path::Reference`] is exactly
/// [`softmax_inplace`] (libm `expf`, sequential sum); the other paths use
/// [`exp_fast`] and lane-parallel sums (AVX2 with FMA). Within 1e-6
/// relative of the reference for ordinary rows; the same special cases
/// (empty, NaN, all `-inf`, `+inf`).
pub fn softmax_with(path: Path, x: &mut [f32]) {
    match path {
        Path::Reference => softmax_inplace(x),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Path::Avx2Fma is only selected when the host stated
        // AVX2 + FMA.
        Path::Avx2Fma => unsafe {
            match <&mut [f32; 16]>::try_from(&mut *x) {
                Ok(x16) => avx2::softmax16(x16),
                Err(_) => avx2::softmax(x),
            }
        },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Path::Avx512 is only selected when the host stated
        // AVX-512F and AVX2 + FMA.
        Path::Avx512 => unsafe {
            match <&mut [f32; 16]>::try_from(&mut *x) {
                Ok(x16) => avx512::softmax16(x16),
                Err(_) => avx512::softmax(x),
            }
        },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: Path::Neon is only selected when NEON was stated or is in
        // the compile target's baseline.
        Path::Neon => unsafe {
            match <&mut [f32; 16]>::try_from(&mut *x) {
                Ok(x16) => neon::softmax16(x16),
                Err(_) => neon::softmax(x),
            }
        },
        _ => softmax_portable(x),
    }
}

/// [`softmax_rows`] on the given path (see [`softmax_with`]).
pub fn softmax_rows_with(path: Path, x: &mut [f32], rows: usize, cols: usize) -> Result<(), KernelError> {
    const K: &str = "softmax_rows_with";
    exact(K, "x (rows*cols)", mul(K, rows, cols)?, x.len())?;
    if cols == 0 {
        return Ok(());
    }
    for row in x.chunks_exact_mut(cols) {
        softmax_with(path, row);
    }
    Ok(())
}

/// A NaN sum (a NaN or +inf in the row, or -inf everywhere) makes every
/// output `1 / sum`, one NaN, on the x86 and NEON paths: which of two NaN
/// operands a multiply returns is the compiler's choice, so it is not left
/// to it. Whether it did.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
fn nan_sum(x: &mut [f32], sum: f32) -> bool {
    if sum.is_nan() {
        x.fill(1.0 / sum);
    }
    sum.is_nan()
}

fn softmax_portable(x: &mut [f32]) {
    if x.is_empty() {
        return;
    }
    let m = max_of(x);
    let mut acc = [0.0f32; LANES];
    let mut chunks = x.chunks_exact_mut(LANES);
    for ch in &mut chunks {
        for (a, v) in acc.iter_mut().zip(ch.iter_mut()) {
            let e = exp_fast(*v - m);
            *v = e;
            *a += e;
        }
    }
    let mut sum: f32 = acc.iter().sum();
    for v in chunks.into_remainder() {
        let e = exp_fast(*v - m);
        *v = e;
        sum += e;
    }
    let inv = 1.0 / sum;
    for v in x.iter_mut() {
        *v *= inv;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{nan_sum, EXP_HI, EXP_LO, LN2_HI, LN2_LO, LOG2E, P};
    use core::arch::x86_64::*;

    /// Eight [`super::exp_fast`]s (with FMA in the polynomial).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn exp8(x: __m256) -> __m256 {
        let lo = _mm256_set1_ps(EXP_LO);
        let hi = _mm256_set1_ps(EXP_HI);
        // Clamp (NaN passes: max/min return the second operand on NaN).
        let xc = _mm256_min_ps(_mm256_set1_ps(EXP_HI), _mm256_max_ps(lo, x));
        let n = _mm256_floor_ps(_mm256_fmadd_ps(xc, _mm256_set1_ps(LOG2E), _mm256_set1_ps(0.5)));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), xc);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let mut p = _mm256_set1_ps(P[0]);
        for &c in &P[1..] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let r2 = _mm256_mul_ps(r, r);
        let y = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
        let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
        let y = _mm256_mul_ps(y, _mm256_castsi256_ps(e));
        // x < lo -> 0, x > hi -> inf (the clamp made them finite).
        let y = _mm256_andnot_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(x, lo), y);
        let inf = _mm256_set1_ps(f32::INFINITY);
        let y = _mm256_blendv_ps(y, inf, _mm256_cmp_ps::<_CMP_GT_OQ>(x, hi));
        // NaN in, NaN out.
        _mm256_blendv_ps(y, x, _mm256_cmp_ps::<_CMP_UNORD_Q>(x, x))
    }

    fn hmax(v: __m256) -> [f32; 8] {
        let mut o = [0.0f32; 8];
        // SAFETY: `o` holds 8 floats; storeu has no alignment need.
        unsafe { _mm256_storeu_ps(o.as_mut_ptr(), v) };
        o
    }

    /// Softmax in place with [`exp8`]; the tail (len % 8) goes through a
    /// masked-off vector so every element uses the same formula.
    ///
    /// # Safety
    /// AVX2 + FMA available.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn softmax(x: &mut [f32]) {
        if x.is_empty() {
            return;
        }
        let n = x.len();
        let full = n / 8 * 8;
        // Max ignoring NaN (a NaN still poisons the sum below).
        let mut mv = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut c = 0;
        while c < full {
            // SAFETY: c + 8 <= n.
            let v = unsafe { _mm256_loadu_ps(x.as_ptr().add(c)) };
            mv = _mm256_max_ps(v, mv);
            c += 8;
        }
        let mut m = f32::NEG_INFINITY;
        for v in hmax(mv).into_iter().chain(x[full..].iter().copied()) {
            m = m.max(v);
        }
        let mb = _mm256_set1_ps(m);
        let mut sv = _mm256_setzero_ps();
        let mut c = 0;
        while c < full {
            // SAFETY: c + 8 <= n.
            unsafe {
                let p = x.as_mut_ptr().add(c);
                let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(p), mb));
                _mm256_storeu_ps(p, e);
                sv = _mm256_add_ps(sv, e);
            }
            c += 8;
        }
        let mut sum = 0.0f32;
        if full < n {
            let mut t = [f32::NEG_INFINITY; 8];
            t[..n - full].copy_from_slice(&x[full..]);
            // SAFETY: `t` holds 8 floats.
            let e = unsafe { exp8(_mm256_sub_ps(_mm256_loadu_ps(t.as_ptr()), mb)) };
            let e = hmax(e);
            for (o, &v) in x[full..].iter_mut().zip(&e) {
                *o = v;
                sum += v;
            }
        }
        for v in hmax(sv) {
            sum += v;
        }
        if nan_sum(x, sum) {
            return;
        }
        let inv = _mm256_set1_ps(1.0 / sum);
        let mut c = 0;
        while c < full {
            // SAFETY: c + 8 <= n.
            unsafe {
                let p = x.as_mut_ptr().add(c);
                _mm256_storeu_ps(p, _mm256_mul_ps(_mm256_loadu_ps(p), inv));
            }
            c += 8;
        }
        let inv = 1.0 / sum;
        for v in &mut x[full..] {
            *v *= inv;
        }
    }

    /// [`softmax`] of exactly 16 values (a deformable-attention head's
    /// weights over 4 levels x 4 points, once per head and query: about
    /// 300 000 rows a frame), the same operations on every element in the
    /// same order, so the same bits; only the maximum is taken as a tree
    /// over the lanes instead of a scalar fold (the maximum of values
    /// without NaN does not depend on the order, up to the sign of a zero,
    /// and `x - (+0)` and `x - (-0)` give the same `exp`).
    ///
    /// # Safety
    /// AVX2 + FMA available.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn softmax16(x: &mut [f32; 16]) {
        let p = x.as_mut_ptr();
        // SAFETY: 16 floats.
        let (v0, v1) = unsafe { (_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))) };
        // As in `softmax`: NaN lanes fall to -inf (second operand).
        let mv = _mm256_max_ps(v1, _mm256_max_ps(v0, _mm256_set1_ps(f32::NEG_INFINITY)));
        let mb = _mm256_set1_ps(hmax8(mv));
        let e0 = exp8(_mm256_sub_ps(v0, mb));
        let e1 = exp8(_mm256_sub_ps(v1, mb));
        let sv = _mm256_add_ps(_mm256_add_ps(_mm256_setzero_ps(), e0), e1);
        let mut sum = 0.0f32;
        for v in hmax(sv) {
            sum += v;
        }
        if nan_sum(x, sum) {
            return;
        }
        let inv = _mm256_set1_ps(1.0 / sum);
        let p = x.as_mut_ptr();
        // SAFETY: 16 floats.
        unsafe {
            _mm256_storeu_ps(p, _mm256_mul_ps(e0, inv));
            _mm256_storeu_ps(p.add(8), _mm256_mul_ps(e1, inv));
        }
    }

    /// The largest of eight lanes without NaN, as a tree.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn hmax8(v: __m256) -> f32 {
        let m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
        let m = _mm_max_ss(m, _mm_shuffle_ps::<0b01>(m, m));
        _mm_cvtss_f32(m)
    }
}

/// The AVX2 softmax with 16-wide `exp`: every element gets the same
/// operations as in [`avx2::exp8`], and the sum keeps the AVX2 path's eight
/// lanes and their order (each 16-block is added as its low then its high
/// half), so the results are the AVX2 path's bits.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{nan_sum, EXP_HI, EXP_LO, LN2_HI, LN2_LO, LOG2E, P};
    use core::arch::x86_64::*;

    /// Sixteen [`super::avx2::exp8`]s.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    fn exp16(x: __m512) -> __m512 {
        let lo = _mm512_set1_ps(EXP_LO);
        let hi = _mm512_set1_ps(EXP_HI);
        // Clamp (NaN passes: max/min return the second operand on NaN).
        let xc = _mm512_min_ps(hi, _mm512_max_ps(lo, x));
        const FLOOR: i32 = _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC;
        let n = _mm512_roundscale_ps::<FLOOR>(_mm512_fmadd_ps(xc, _mm512_set1_ps(LOG2E), _mm512_set1_ps(0.5)));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), xc);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let mut p = _mm512_set1_ps(P[0]);
        for &c in &P[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let r2 = _mm512_mul_ps(r, r);
        let y = _mm512_add_ps(_mm512_fmadd_ps(p, r2, r), _mm512_set1_ps(1.0));
        let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)));
        let y = _mm512_mul_ps(y, _mm512_castsi512_ps(e));
        // x < lo -> 0, x > hi -> inf, NaN in -> NaN out.
        let y = _mm512_maskz_mov_ps(!_mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, lo), y);
        let y = _mm512_mask_mov_ps(y, _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, hi), _mm512_set1_ps(f32::INFINITY));
        _mm512_mask_mov_ps(y, _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(x, x), x)
    }

    /// The two eight-lane halves of `v`.
    #[inline]
    #[target_feature(enable = "avx512f,avx2")]
    fn halves(v: __m512) -> (__m256, __m256) {
        let hi = _mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v));
        (_mm512_castps512_ps256(v), _mm256_castpd_ps(hi))
    }

    /// # Safety
    /// AVX-512F and AVX2 + FMA available.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn softmax(x: &mut [f32]) {
        if x.is_empty() {
            return;
        }
        let n = x.len();
        let full16 = n / 16 * 16;
        let full = n / 8 * 8;
        // Max ignoring NaN, as the AVX2 path (max is exact: the order of
        // the comparisons only matters for +-0, whose difference x - m
        // then rounds the same).
        let mut mv = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut c = 0;
        while c < full16 {
            // SAFETY: c + 16 <= n.
            let v = unsafe { _mm512_loadu_ps(x.as_ptr().add(c)) };
            mv = _mm512_max_ps(v, mv);
            c += 16;
        }
        let mut lanes = [0.0f32; 16];
        // SAFETY: `lanes` holds 16 floats.
        unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), mv) };
        let mut m = f32::NEG_INFINITY;
        for v in lanes.into_iter().chain(x[full16..].iter().copied()) {
            m = m.max(v);
        }
        let mb = _mm512_set1_ps(m);
        let mut sv = _mm256_setzero_ps();
        let mut c = 0;
        while c < full16 {
            // SAFETY: c + 16 <= n.
            unsafe {
                let p = x.as_mut_ptr().add(c);
                let e = exp16(_mm512_sub_ps(_mm512_loadu_ps(p), mb));
                _mm512_storeu_ps(p, e);
                let (l, h) = halves(e);
                sv = _mm256_add_ps(sv, l);
                sv = _mm256_add_ps(sv, h);
            }
            c += 16;
        }
        if full > full16 {
            // One more block of 8 (masked 16-wide).
            // SAFETY: full16 + 8 == full <= n: the 8 masked lanes are in `x`.
            unsafe {
                let p = x.as_mut_ptr().add(full16);
                let e = exp16(_mm512_sub_ps(_mm512_maskz_loadu_ps(0xff, p), mb));
                _mm512_mask_storeu_ps(p, 0xff, e);
                sv = _mm256_add_ps(sv, halves(e).0);
            }
        }
        let mut sum = 0.0f32;
        if full < n {
            let mut t = [f32::NEG_INFINITY; 16];
            t[..n - full].copy_from_slice(&x[full..]);
            // SAFETY: `t` holds 16 floats.
            let e = unsafe { exp16(_mm512_sub_ps(_mm512_loadu_ps(t.as_ptr()), mb)) };
            let mut eo = [0.0f32; 16];
            // SAFETY: `eo` holds 16 floats.
            unsafe { _mm512_storeu_ps(eo.as_mut_ptr(), e) };
            for (o, &v) in x[full..].iter_mut().zip(&eo) {
                *o = v;
                sum += v;
            }
        }
        let mut sl = [0.0f32; 8];
        // SAFETY: `sl` holds 8 floats.
        unsafe { _mm256_storeu_ps(sl.as_mut_ptr(), sv) };
        for v in sl {
            sum += v;
        }
        if nan_sum(x, sum) {
            return;
        }
        let inv = _mm512_set1_ps(1.0 / sum);
        let mut c = 0;
        while c < full16 {
            // SAFETY: c + 16 <= n.
            unsafe {
                let p = x.as_mut_ptr().add(c);
                _mm512_storeu_ps(p, _mm512_mul_ps(_mm512_loadu_ps(p), inv));
            }
            c += 16;
        }
        let inv = 1.0 / sum;
        for v in &mut x[full16..] {
            *v *= inv;
        }
    }

    /// [`softmax`] of exactly 16 values: the same operations on every
    /// element in the same order (so the same bits as it, and as the AVX2
    /// path), the maximum as a tree (see `avx2::softmax16`).
    ///
    /// # Safety
    /// AVX-512F and AVX2 + FMA available.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn softmax16(x: &mut [f32; 16]) {
        let p = x.as_mut_ptr();
        // SAFETY: 16 floats.
        let v = unsafe { _mm512_loadu_ps(p) };
        // As in `softmax`: NaN lanes fall to -inf (second operand).
        let mv = _mm512_max_ps(v, _mm512_set1_ps(f32::NEG_INFINITY));
        let mb = _mm512_set1_ps(_mm512_reduce_max_ps(mv));
        let e = exp16(_mm512_sub_ps(v, mb));
        let (l, h) = halves(e);
        let sv = _mm256_add_ps(_mm256_add_ps(_mm256_setzero_ps(), l), h);
        let mut sl = [0.0f32; 8];
        // SAFETY: `sl` holds 8 floats.
        unsafe { _mm256_storeu_ps(sl.as_mut_ptr(), sv) };
        let mut sum = 0.0f32;
        for v in sl {
            sum += v;
        }
        if nan_sum(x, sum) {
            return;
        }
        // SAFETY: 16 floats.
        unsafe { _mm512_storeu_ps(x.as_mut_ptr(), _mm512_mul_ps(e, _mm512_set1_ps(1.0 / sum))) };
    }
}

/// The AVX2 softmax on AArch64 NEON: each AVX2 8-lane vector is a pair of
/// Q registers (lanes 0-3, 4-7), and every element gets the operations of
/// [`avx2::exp8`] in its order (FMA where it has FMA: `vfmaq` / `vfmsq`
/// are fused too), the eight-lane sum keeps its lanes and order, the tail
/// and the horizontal steps are the same scalar code. So the results are
/// the AVX2 path's bits. The maximum uses `v > m ? v : m` (x86 `maxps`
/// semantics, NaN lanes fall to the running maximum) rather than `fmax`
/// / `fmaxnm`, which treat NaN and the zeros differently.
#[cfg(target_arch = "aarch64")]
mod neon {
    use super::{nan_sum, EXP_HI, EXP_LO, LN2_HI, LN2_LO, LOG2E, P};
    use core::arch::aarch64::*;

    /// Four [`super::exp_fast`]s with the FMAs of the AVX2 `exp8`.
    #[inline]
    #[target_feature(enable = "neon")]
    fn exp4(x: float32x4_t) -> float32x4_t {
        let lo = vdupq_n_f32(EXP_LO);
        let hi = vdupq_n_f32(EXP_HI);
        // Clamp (NaN lanes stay NaN here and are replaced at the end).
        let xc = vminq_f32(hi, vmaxq_f32(lo, x));
        let n = vrndmq_f32(vfmaq_f32(vdupq_n_f32(0.5), xc, vdupq_n_f32(LOG2E)));
        let r = vfmsq_f32(xc, n, vdupq_n_f32(LN2_HI));
        let r = vfmsq_f32(r, n, vdupq_n_f32(LN2_LO));
        let mut p = vdupq_n_f32(P[0]);
        for &c in &P[1..] {
            p = vfmaq_f32(vdupq_n_f32(c), p, r);
        }
        let r2 = vmulq_f32(r, r);
        let y = vaddq_f32(vfmaq_f32(r, p, r2), vdupq_n_f32(1.0));
        // n is an integer in [-126, 127]: truncation is exact.
        let e = vshlq_n_s32::<23>(vaddq_s32(vcvtq_s32_f32(n), vdupq_n_s32(127)));
        let y = vmulq_f32(y, vreinterpretq_f32_s32(e));
        // x < lo -> +0, x > hi -> inf, NaN in -> the same NaN out.
        let y = vbslq_f32(vcltq_f32(x, lo), vdupq_n_f32(0.0), y);
        let y = vbslq_f32(vcgtq_f32(x, hi), vdupq_n_f32(f32::INFINITY), y);
        vbslq_f32(vceqq_f32(x, x), y, x)
    }

    /// `v > m ? v : m` per lane (x86 `maxps v, m`).
    #[inline]
    #[target_feature(enable = "neon")]
    fn max_x86(v: float32x4_t, m: float32x4_t) -> float32x4_t {
        vbslq_f32(vcgtq_f32(v, m), v, m)
    }

    #[inline]
    #[target_feature(enable = "neon")]
    fn lanes(v: [float32x4_t; 2]) -> [f32; 8] {
        let mut o = [0.0f32; 8];
        // SAFETY: `o` holds 8 floats.
        unsafe {
            vst1q_f32(o.as_mut_ptr(), v[0]);
            vst1q_f32(o.as_mut_ptr().add(4), v[1]);
        }
        o
    }

    /// The AVX2 `softmax`.
    ///
    /// # Safety
    /// NEON available.
    #[target_feature(enable = "neon")]
    pub(super) unsafe fn softmax(x: &mut [f32]) {
        if x.is_empty() {
            return;
        }
        let n = x.len();
        let full = n / 8 * 8;
        let ninf = vdupq_n_f32(f32::NEG_INFINITY);
        let mut mv = [ninf, ninf];
        let mut c = 0;
        while c < full {
            // SAFETY: c + 8 <= n.
            unsafe {
                let p = x.as_ptr().add(c);
                mv[0] = max_x86(vld1q_f32(p), mv[0]);
                mv[1] = max_x86(vld1q_f32(p.add(4)), mv[1]);
            }
            c += 8;
        }
        let mut m = f32::NEG_INFINITY;
        for v in lanes(mv).into_iter().chain(x[full..].iter().copied()) {
            m = m.max(v);
        }
        let mb = vdupq_n_f32(m);
        let z = vdupq_n_f32(0.0);
        let mut sv = [z, z];
        let mut c = 0;
        while c < full {
            // SAFETY: c + 8 <= n.
            unsafe {
                let p = x.as_mut_ptr().add(c);
                let e0 = exp4(vsubq_f32(vld1q_f32(p), mb));
                let e1 = exp4(vsubq_f32(vld1q_f32(p.add(4)), mb));
                vst1q_f32(p, e0);
                vst1q_f32(p.add(4), e1);
                sv[0] = vaddq_f32(sv[0], e0);
                sv[1] = vaddq_f32(sv[1], e1);
            }
            c += 8;
        }
        let mut sum = 0.0f32;
        if full < n {
            let mut t = [f32::NEG_INFINITY; 8];
            t[..n - full].copy_from_slice(&x[full..]);
            // SAFETY: `t` holds 8 floats.
            let e = unsafe {
                [exp4(vsubq_f32(vld1q_f32(t.as_ptr()), mb)), exp4(vsubq_f32(vld1q_f32(t.as_ptr().add(4)), mb))]
            };
            for (o, v) in x[full..].iter_mut().zip(lanes(e)) {
                *o = v;
                sum += v;
            }
        }
        for v in lanes(sv) {
            sum += v;
        }
        if nan_sum(x, sum) {
            return;
        }
        let inv = vdupq_n_f32(1.0 / sum);
        let mut c = 0;
        while c < full {
            // SAFETY: c + 8 <= n.
            unsafe {
                let p = x.as_mut_ptr().add(c);
                vst1q_f32(p, vmulq_f32(vld1q_f32(p), inv));
                vst1q_f32(p.add(4), vmulq_f32(vld1q_f32(p.add(4)), inv));
            }
            c += 8;
        }
        let inv = 1.0 / sum;
        for v in &mut x[full..] {
            *v *= inv;
        }
    }

    /// The AVX2 `softmax16`: the same operations on every element in the
    /// same order as [`softmax`] (so its bits), the maximum reduced with
    /// `fmaxv` after the NaN lanes fell to `-inf` (the maximum of values
    /// without NaN does not depend on the order, up to the sign of a zero,
    /// which gives the same `exp`).
    ///
    /// # Safety
    /// NEON available.
    #[target_feature(enable = "neon")]
    pub(super) unsafe fn softmax16(x: &mut [f32; 16]) {
        let p = x.as_ptr();
        // SAFETY: 16 floats.
        let v: [float32x4_t; 4] = core::array::from_fn(|q| unsafe { vld1q_f32(p.add(4 * q)) });
        let ninf = vdupq_n_f32(f32::NEG_INFINITY);
        let m0 = max_x86(v[2], max_x86(v[0], ninf));
        let m1 = max_x86(v[3], max_x86(v[1], ninf));
        let mb = vdupq_n_f32(vmaxvq_f32(vmaxq_f32(m0, m1)));
        let e: [float32x4_t; 4] = core::array::from_fn(|q| exp4(vsubq_f32(v[q], mb)));
        // The AVX2 lanes: (0 + e[l]) + e[8 + l].
        let z = vdupq_n_f32(0.0);
        let sv = [vaddq_f32(vaddq_f32(z, e[0]), e[2]), vaddq_f32(vaddq_f32(z, e[1]), e[3])];
        let mut sum = 0.0f32;
        for v in lanes(sv) {
            sum += v;
        }
        if nan_sum(x, sum) {
            return;
        }
        let inv = vdupq_n_f32(1.0 / sum);
        let p = x.as_mut_ptr();
        for (q, eq) in e.iter().enumerate() {
            // SAFETY: 16 floats.
            unsafe { vst1q_f32(p.add(4 * q), vmulq_f32(*eq, inv)) };
        }
    }
}

#[cfg(all(test, any(target_arch = "x86_64", target_arch = "aarch64")))]
mod tests {
    use super::*;

    /// Rows of 16 with the values that make softmax's special cases: both
    /// zeros, infinities, NaN (with a payload), beyond exp's clamps, ties.
    fn rows16() -> impl Iterator<Item = [f32; 16]> {
        let specials =
            [0.0, -0.0, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, f32::from_bits(0xffc0_1234), 100.0, -100.0];
        (0..4000u32).map(move |r| {
            let mut s = r.wrapping_mul(0x9E37_79B9) | 1;
            core::array::from_fn(|i| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                let v = (s >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0;
                match r % 8 {
                    // Ordinary rows at a few scales, coarse ones for ties.
                    0 => v,
                    1 => 30.0 * v,
                    2 => (v * 4.0).round() * 0.25,
                    3 if (s >> 3) % 2 == 0 => -0.0,
                    3 => 0.0,
                    // One or two special values in an ordinary row, or a
                    // row made of them.
                    4 if i == (r as usize / 8) % 16 => specials[(r as usize / 128) % specials.len()],
                    5 if i % 5 == (r as usize / 8) % 5 => specials[(r as usize / 40) % specials.len()],
                    6 => specials[(s as usize >> 4) % specials.len()],
                    _ => 200.0 * v,
                }
            })
        })
    }

    /// The NEON 16-value path gives the NEON general path's bits, NaN
    /// payloads included, on the same 4000 rows (under qemu in CI).
    #[cfg(target_arch = "aarch64")]
    #[test]
    fn neon_softmax16_gives_the_general_bits() {
        if !std::arch::is_aarch64_feature_detected!("neon") {
            std::eprintln!("neon_softmax16_gives_the_general_bits: no NEON here, skipped");
            return;
        }
        let mut checked = 0;
        for row in rows16() {
            let (mut a, mut b) = (row, row);
            // SAFETY: NEON detected above.
            unsafe {
                neon::softmax(&mut a);
                neon::softmax16(&mut b);
            }
            assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "NEON, row {row:?}");
            checked += 1;
        }
        assert_eq!(checked, 4000);
    }

    /// The 16-value paths give the general paths' bits, NaN payloads
    /// included, on 4000 rows of every kind.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn softmax16_gives_the_general_bits() {
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        let avx512 = avx2 && std::is_x86_feature_detected!("avx512f");
        if !avx2 {
            std::eprintln!("softmax16_gives_the_general_bits: no AVX2 + FMA here, skipped");
            return;
        }
        let mut checked = 0;
        for row in rows16() {
            let (mut a, mut b) = (row, row);
            // SAFETY: AVX2 + FMA detected above.
            unsafe {
                avx2::softmax(&mut a);
                avx2::softmax16(&mut b);
            }
            assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "AVX2, row {row:?}");
            if avx512 {
                let (mut c, mut d) = (row, row);
                // SAFETY: AVX-512F (and AVX2 + FMA) detected above.
                unsafe {
                    avx512::softmax(&mut c);
                    avx512::softmax16(&mut d);
                }
                assert_eq!(c.map(f32::to_bits), d.map(f32::to_bits), "AVX-512, row {row:?}");
            }
            checked += 1;
        }
        assert_eq!(checked, 4000);
    }
}
