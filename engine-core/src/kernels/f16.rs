//! IEEE half (binary16) weights widened to f32 for the f32 kernels.
//!
//! f16 weight files keep their weights in half precision in memory (half
//! the bytes of f32, spec section on dtypes); the GEMM driver widens the
//! block it is about to use into its per-thread scratch, where the block is
//! reused by many microkernel calls (see [`super::packed`]), so the
//! arithmetic and accumulation stay f32 and the conversion costs a few
//! percent of the block's multiply-adds at most.
//!
//! * [`Path::Avx2Fma`]: F16C `vcvtph2ps`, 8 values per instruction (the
//!   host states F16C together with AVX2 + FMA, see
//!   [`super::CpuFeatures::with_avx2_fma_f16c`]).
//! * [`Path::Neon`]: `fcvtl` / `fcvtl2` (AArch64 Advanced SIMD, base
//!   architecture), 8 values per pair; `vcvt_f32_f16` needs Rust's
//!   unstable `f16` vector types, so the instructions are written as
//!   inline assembly.
//! * Otherwise: `half::f16::to_f32` (exact; LLVM lowers it to F16C only
//!   where the compile target has it).
//!
//! Each tensor's halves carry a power-of-two factor (the file's
//! per-tensor exponent, `format::META_F16_EXPONENTS`), applied here. Both
//! paths are exact (every half value times a power of two within +-2^40 is
//! an f32 value), so they agree bit for bit; NaN payloads are never met (the
//! loader rejects non-finite weights).

use super::exec::Path;

/// `2^k` as f32 (exact), `k` clamped to the normal range `-126..=127`: the
/// factor of a tensor exponent (`format::META_F16_EXPONENTS`).
pub(crate) fn pow2(k: i32) -> f32 {
    let biased = k.clamp(-126, 127) + 127; // 1..=254
    f32::from_bits(biased.unsigned_abs() << 23)
}

/// `dst[i] = src[i]` widened, times its factor (a power of two: exact),
/// for `i < min(src.len(), dst.len())`: `scales[0]` for every element when
/// `scales` has one entry, `scales[i % 16]` when it has 16 (the columns of
/// a 16-wide panel), 0 otherwise.
pub(crate) fn widen(path: Path, src: &[u16], scales: &[f32], dst: &mut [f32]) {
    // Most tensors have exponent 0: then no multiply at all.
    let (one, cols) = match scales.len() {
        1 => (scales.first().copied().unwrap_or(0.0), None),
        16 if scales.iter().all(|&s| s == 1.0) => (1.0, None),
        16 => (1.0, <&[f32; 16]>::try_from(scales).ok()),
        _ => (0.0, None),
    };
    #[cfg(target_arch = "x86_64")]
    if path.avx2() {
        // SAFETY: `Path::Avx2Fma` is only selected when the host stated
        // AVX2 + FMA + F16C (`CpuFeatures::with_avx2_fma_f16c`, an unsafe
        // claim whose contract is that the CPU has them).
        unsafe {
            match cols {
                Some(c) => widen_f16c_cols(src, c, dst),
                None => widen_f16c(src, one, dst),
            }
        }
        return;
    }
    #[cfg(target_arch = "aarch64")]
    if path == Path::Neon {
        // SAFETY: `Path::Neon` is only selected when NEON was stated
        // (`CpuFeatures::with_neon`, an unsafe claim) or is in the compile
        // target's baseline (`CpuFeatures::compiled`).
        unsafe {
            match cols {
                Some(c) => widen_neon_cols(src, c, dst),
                None => widen_neon(src, one, dst),
            }
        }
        return;
    }
    let _ = path;
    match cols {
        Some(c) => widen_portable_cols(src, c, dst),
        None => widen_portable(src, one, dst),
    }
}

/// The portable conversion, one factor.
pub(crate) fn widen_portable(src: &[u16], scale: f32, dst: &mut [f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = half::f16::from_bits(s).to_f32() * scale;
    }
}

/// The portable conversion, a factor per column of 16.
pub(crate) fn widen_portable_cols(src: &[u16], cols: &[f32; 16], dst: &mut [f32]) {
    for (i, (d, &s)) in dst.iter_mut().zip(src).enumerate() {
        *d = half::f16::from_bits(s).to_f32() * cols[i % 16];
    }
}

/// The F16C conversion, a factor per column of 16.
///
/// # Safety
/// The CPU must support AVX and F16C.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
unsafe fn widen_f16c_cols(src: &[u16], cols: &[f32; 16], dst: &mut [f32]) {
    use core::arch::x86_64::{
        __m128i, _mm256_cvtph_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_storeu_ps, _mm_loadu_si128,
    };
    let n = src.len().min(dst.len());
    let full = n / 16 * 16;
    // SAFETY: `cols` holds 16 floats.
    let (c0, c1) = unsafe { (_mm256_loadu_ps(cols.as_ptr()), _mm256_loadu_ps(cols.as_ptr().add(8))) };
    let mut i = 0;
    while i < full {
        // SAFETY: i + 16 <= n <= both lengths: two 16-byte loads and two
        // 32-byte stores inside `src` and `dst` (unaligned accesses).
        unsafe {
            let h0 = _mm_loadu_si128(src.as_ptr().add(i).cast::<__m128i>());
            let h1 = _mm_loadu_si128(src.as_ptr().add(i + 8).cast::<__m128i>());
            _mm256_storeu_ps(dst.as_mut_ptr().add(i), _mm256_mul_ps(_mm256_cvtph_ps(h0), c0));
            _mm256_storeu_ps(dst.as_mut_ptr().add(i + 8), _mm256_mul_ps(_mm256_cvtph_ps(h1), c1));
        }
        i += 16;
    }
    for (j, (d, &s)) in dst[full..n].iter_mut().zip(&src[full..n]).enumerate() {
        *d = half::f16::from_bits(s).to_f32() * cols[j % 16];
    }
}

/// The F16C conversion.
///
/// # Safety
/// The CPU must support AVX and F16C.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
unsafe fn widen_f16c(src: &[u16], scale: f32, dst: &mut [f32]) {
    use core::arch::x86_64::{
        __m128i, _mm256_cvtph_ps, _mm256_mul_ps, _mm256_set1_ps, _mm256_storeu_ps, _mm_loadu_si128,
    };
    let n = src.len().min(dst.len());
    let full = n / 8 * 8;
    let sc = _mm256_set1_ps(scale);
    let unit = scale == 1.0;
    let mut i = 0;
    while i < full {
        // SAFETY: i + 8 <= n <= both lengths, so the 16-byte load and the
        // 32-byte store stay inside `src` and `dst` (unaligned accesses).
        unsafe {
            let h = _mm_loadu_si128(src.as_ptr().add(i).cast::<__m128i>());
            let v = _mm256_cvtph_ps(h);
            _mm256_storeu_ps(dst.as_mut_ptr().add(i), if unit { v } else { _mm256_mul_ps(v, sc) });
        }
        i += 8;
    }
    widen_portable(&src[full..n], scale, &mut dst[full..n]);
}

/// Eight halves widened exactly: `fcvtl` (low four) and `fcvtl2` (high
/// four).
///
/// # Safety
/// The CPU must support NEON.
#[cfg(target_arch = "aarch64")]
#[inline]
#[target_feature(enable = "neon")]
unsafe fn fcvtl8(h: core::arch::aarch64::uint16x8_t) -> [core::arch::aarch64::float32x4_t; 2] {
    use core::arch::aarch64::float32x4_t;
    let (lo, hi): (float32x4_t, float32x4_t);
    // SAFETY: register-only conversions (no memory, stack or flags
    // touched). Half -> single is exact for every finite half, subnormals
    // included, with flush-to-zero off (the FPCR's reset and Linux value;
    // the test below checks every half).
    unsafe {
        core::arch::asm!(
            "fcvtl {lo:v}.4s, {h:v}.4h",
            "fcvtl2 {hi:v}.4s, {h:v}.8h",
            h = in(vreg) h,
            lo = out(vreg) lo,
            hi = out(vreg) hi,
            options(pure, nomem, nostack, preserves_flags)
        );
    }
    [lo, hi]
}

/// The NEON conversion, one factor.
///
/// # Safety
/// The CPU must support NEON.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
unsafe fn widen_neon(src: &[u16], scale: f32, dst: &mut [f32]) {
    use core::arch::aarch64::{vdupq_n_f32, vld1q_u16, vmulq_f32, vst1q_f32};
    let n = src.len().min(dst.len());
    let full = n / 8 * 8;
    let sc = vdupq_n_f32(scale);
    let unit = scale == 1.0;
    let mut i = 0;
    while i < full {
        // SAFETY: i + 8 <= n <= both lengths: the 16-byte load and the two
        // 16-byte stores stay inside `src` and `dst`; NEON (contract).
        unsafe {
            let [lo, hi] = fcvtl8(vld1q_u16(src.as_ptr().add(i)));
            let d = dst.as_mut_ptr().add(i);
            vst1q_f32(d, if unit { lo } else { vmulq_f32(lo, sc) });
            vst1q_f32(d.add(4), if unit { hi } else { vmulq_f32(hi, sc) });
        }
        i += 8;
    }
    widen_portable(&src[full..n], scale, &mut dst[full..n]);
}

/// The NEON conversion, a factor per column of 16.
///
/// # Safety
/// The CPU must support NEON.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
unsafe fn widen_neon_cols(src: &[u16], cols: &[f32; 16], dst: &mut [f32]) {
    use core::arch::aarch64::{float32x4_t, vld1q_f32, vld1q_u16, vmulq_f32, vst1q_f32};
    let n = src.len().min(dst.len());
    let full = n / 16 * 16;
    // SAFETY: `cols` holds 16 floats.
    let c: [float32x4_t; 4] = core::array::from_fn(|q| unsafe { vld1q_f32(cols.as_ptr().add(4 * q)) });
    let mut i = 0;
    while i < full {
        // SAFETY: i + 16 <= n <= both lengths: two 16-byte loads and four
        // 16-byte stores inside `src` and `dst`; NEON (contract).
        unsafe {
            let [h0, h1] = fcvtl8(vld1q_u16(src.as_ptr().add(i)));
            let [h2, h3] = fcvtl8(vld1q_u16(src.as_ptr().add(i + 8)));
            let d = dst.as_mut_ptr().add(i);
            vst1q_f32(d, vmulq_f32(h0, c[0]));
            vst1q_f32(d.add(4), vmulq_f32(h1, c[1]));
            vst1q_f32(d.add(8), vmulq_f32(h2, c[2]));
            vst1q_f32(d.add(12), vmulq_f32(h3, c[3]));
        }
        i += 16;
    }
    for (j, (d, &s)) in dst[full..n].iter_mut().zip(&src[full..n]).enumerate() {
        *d = half::f16::from_bits(s).to_f32() * cols[j % 16];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn portable_matches_known_values() {
        let src = [0x3c00u16, 0xc000, 0x7bff, 0x0001, 0x03ff, 0x0400, 0x8000, 0x3555];
        let mut dst = [0.0f32; 8];
        widen_portable(&src, 1.0, &mut dst);
        assert_eq!(dst[..6], [1.0, -2.0, 65504.0, 5.960_464_5e-8, 6.097_555e-5, 6.103_515_6e-5]);
        assert_eq!(dst[6].to_bits(), 0x8000_0000);
        assert_eq!(dst[7], 0.333_251_95); // 0x3555 = 1365/4096
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn f16c_matches_portable_on_every_finite_half() {
        if !(std::is_x86_feature_detected!("avx") && std::is_x86_feature_detected!("f16c")) {
            return;
        }
        // Every bit pattern whose exponent is not all ones, at every
        // offset mod 8 (tails included).
        let all: alloc::vec::Vec<u16> = (0..=u16::MAX).filter(|b| b & 0x7c00 != 0x7c00).collect();
        for start in 0..8 {
            let src = &all[start..];
            let mut a = alloc::vec![0.0f32; src.len()];
            let mut b = alloc::vec![0.0f32; src.len()];
            for scale in [1.0f32, 0.5f32.powi(40), 2.0f32.powi(40)] {
                widen_portable(src, scale, &mut a);
                // SAFETY: AVX and F16C were detected just above.
                unsafe { widen_f16c(src, scale, &mut b) };
                assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
            }
            let cols: [f32; 16] = core::array::from_fn(|j| 2.0f32.powi(j as i32 * 5 - 40));
            widen_portable_cols(src, &cols, &mut a);
            // SAFETY: as above.
            unsafe { widen_f16c_cols(src, &cols, &mut b) };
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }

    /// `fcvtl` against `half`'s exact conversion on every finite half, at
    /// every offset mod 16 (tails included), with the factors of f16
    /// files (run under qemu in CI, .ci/aarch64).
    #[cfg(target_arch = "aarch64")]
    #[test]
    fn neon_matches_portable_on_every_finite_half() {
        if !std::arch::is_aarch64_feature_detected!("neon") {
            return;
        }
        let all: alloc::vec::Vec<u16> = (0..=u16::MAX).filter(|b| b & 0x7c00 != 0x7c00).collect();
        for start in 0..16 {
            let src = &all[start..];
            let mut a = alloc::vec![0.0f32; src.len()];
            let mut b = alloc::vec![0.0f32; src.len()];
            for scale in [1.0f32, 0.5f32.powi(40), 2.0f32.powi(40)] {
                widen_portable(src, scale, &mut a);
                // SAFETY: NEON was detected just above.
                unsafe { widen_neon(src, scale, &mut b) };
                assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "start {start} scale {scale}");
            }
            let cols: [f32; 16] = core::array::from_fn(|j| 2.0f32.powi(j as i32 * 5 - 40));
            widen_portable_cols(src, &cols, &mut a);
            // SAFETY: as above.
            unsafe { widen_neon_cols(src, &cols, &mut b) };
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "start {start} cols");
        }
    }
}
