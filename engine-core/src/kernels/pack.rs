//! The GEMM driver's block packers: a block of `A` into 6-row panels, a
//! block of `B` (row-major, transposed, prepacked panels or a
//! convolution's implicit patch matrix) into 16-column panels, in the
//! layout the microkernels read (see [`super::packed`]).

use super::micro::{MR, NR};
use super::packed::{BOp, Patches};

/// Pack rows `i0..i0+mb`, depth `pc..pc+kc` of a row-major `A` as
/// `ceil(mb/6)` panels of `kc x 6` (rows past `mb` zero).
pub(super) fn pack_a(a: &[f32], lda: usize, i0: usize, mb: usize, pc: usize, kc: usize, dst: &mut [f32]) {
    for (q, panel) in dst.chunks_exact_mut(kc * MR).enumerate() {
        let ib = i0 + q * MR;
        let rows = MR.min(i0 + mb - ib);
        if rows < MR {
            panel.fill(0.0);
        }
        for r in 0..rows {
            let Some(src) = a.get((ib + r) * lda + pc..(ib + r) * lda + pc + kc) else {
                continue;
            };
            for (d, &v) in panel.chunks_exact_mut(MR).zip(src) {
                d[r] = v;
            }
        }
    }
}

/// Pack depth `pc..pc+kc`, columns `j0..j0+nb` of `B` as `ceil(nb/16)`
/// panels of `kc x 16` (columns past `nb` zero).
pub(super) fn pack_b(b: &BOp<'_>, pc: usize, kc: usize, j0: usize, nb: usize, dst: &mut [f32]) {
    if !nb.is_multiple_of(NR) {
        // Zero the padding columns of the last panel.
        let q = nb / NR;
        let panel = &mut dst[q * kc * NR..(q + 1) * kc * NR];
        for row in panel.chunks_exact_mut(NR) {
            row[nb % NR..].fill(0.0);
        }
    }
    match *b {
        BOp::Kn { b, ldb } => {
            for p in 0..kc {
                let Some(src) = b.get((pc + p) * ldb + j0..(pc + p) * ldb + j0 + nb) else {
                    continue;
                };
                write_run(dst, kc, p, 0, Run::Copy(src));
            }
        }
        BOp::Nk { b, ldb } => {
            for (q, panel) in dst.chunks_exact_mut(kc * NR).enumerate() {
                let jb = q * NR;
                for jj in 0..NR.min(nb - jb) {
                    let j = j0 + jb + jj;
                    let Some(src) = b.get(j * ldb + pc..j * ldb + pc + kc) else {
                        continue;
                    };
                    for (row, &v) in panel.chunks_exact_mut(NR).zip(src) {
                        row[jj] = v;
                    }
                }
            }
        }
        BOp::Patches(g) => pack_patches(&g, pc, kc, j0, nb, dst),
        BOp::Packed(_) | BOp::Panels { .. } => {}
    }
}

/// A run of consecutive columns to write into the panel layout.
enum Run<'s> {
    Zero(usize),
    Copy(&'s [f32]),
    /// `len` values `src[0], src[s], src[2s], ...`.
    Strided(&'s [f32], usize, usize),
}

/// Write `run` into row `p` of the packed block `dst` starting at block
/// column `col` (split at panel boundaries).
fn write_run(dst: &mut [f32], kc: usize, p: usize, col: usize, run: Run<'_>) {
    let len = match run {
        Run::Zero(l) => l,
        Run::Copy(s) => s.len(),
        Run::Strided(_, l, _) => l,
    };
    let mut done = 0;
    while done < len {
        let c = col + done;
        let (q, off) = (c / NR, c % NR);
        let take = (NR - off).min(len - done);
        let start = q * kc * NR + p * NR + off;
        let Some(d) = dst.get_mut(start..start + take) else {
            return;
        };
        match run {
            Run::Zero(_) => d.fill(0.0),
            // A whole panel row (the common case: output rows are
            // multiples of 16 wide): a fixed-size copy the compiler turns
            // into vector moves instead of a `memcpy` call per 64 bytes.
            Run::Copy(s) if take == NR => {
                let src = s.get(done..done + NR).and_then(|x| <&[f32; NR]>::try_from(x).ok());
                if let (Ok(dd), Some(ss)) = (<&mut [f32; NR]>::try_from(d), src) {
                    *dd = *ss;
                }
            }
            Run::Copy(s) => d.copy_from_slice(&s[done..done + take]),
            Run::Strided(s, _, st) => {
                // Stride 2 (the stem and the stride-2 3x3 and downsample
                // convolutions): the even elements of a pair run, a loop
                // the compiler vectorizes, instead of a checked load each.
                match s.get(2 * done..2 * (done + take)) {
                    Some(pairs) if st == 2 => {
                        for (o, p) in d.iter_mut().zip(pairs.chunks_exact(2)) {
                            *o = p[0];
                        }
                    }
                    _ => {
                        for (t, o) in d.iter_mut().enumerate() {
                            *o = s.get((done + t) * st).copied().unwrap_or(0.0);
                        }
                    }
                }
            }
        }
        done += take;
    }
}

/// Pack the patch matrix rows `pc..pc+kc`, output pixels `j0..j0+nb`
/// straight from the image, one output-row segment at a time.
fn pack_patches(g: &Patches<'_>, pc: usize, kc: usize, j0: usize, nb: usize, dst: &mut [f32]) {
    let (s, pad, w) = (g.stride, g.pad, g.w);
    let khw = g.kh * g.kw;
    let plane = g.h * w;
    // A 1x1 convolution's block is 16-float runs of `kc` channel planes, each
    // plane's run read once: with nothing else to overlap, the loads wait on
    // L3/memory. Fetch the run two channels ahead while this one is copied.
    let pointwise = khw == 1 && s == 1 && pad == 0;
    for p in 0..kc {
        let kidx = pc + p;
        if pointwise {
            prefetch_run(g.input, (kidx + 2) * plane + j0, nb);
        }
        let (ci, r) = (kidx / khw, kidx % khw);
        let (dy, dx) = (r / g.kw, r % g.kw);
        let Some(chan) = g.input.get(ci * plane..(ci + 1) * plane) else {
            continue;
        };
        // Output columns whose input column is inside the image:
        // pad <= ox*s + dx < pad + w.
        let ox_lo = if dx >= pad { 0 } else { (pad - dx).div_ceil(s) };
        let ox_hi = if dx >= pad + w { 0 } else { (pad + w - dx).div_ceil(s) }.min(g.w_out);
        let mut j = j0;
        while j < j0 + nb {
            let (oy, ox0) = (j / g.w_out, j % g.w_out);
            let seg = (g.w_out - ox0).min(j0 + nb - j);
            let col = j - j0;
            let iy = oy * s + dy;
            if iy < pad || iy - pad >= g.h {
                write_run(dst, kc, p, col, Run::Zero(seg));
            } else {
                let src = &chan[(iy - pad) * w..(iy - pad + 1) * w];
                let lo = ox_lo.clamp(ox0, ox0 + seg);
                let hi = ox_hi.clamp(lo, ox0 + seg);
                if lo > ox0 {
                    write_run(dst, kc, p, col, Run::Zero(lo - ox0));
                }
                if hi > lo {
                    let ix0 = lo * s + dx - pad;
                    let c0 = col + (lo - ox0);
                    if s == 1 {
                        write_run(dst, kc, p, c0, Run::Copy(&src[ix0..ix0 + (hi - lo)]));
                    } else {
                        write_run(dst, kc, p, c0, Run::Strided(&src[ix0..], hi - lo, s));
                    }
                }
                if ox0 + seg > hi {
                    write_run(dst, kc, p, col + (hi - ox0), Run::Zero(ox0 + seg - hi));
                }
            }
            j += seg;
        }
    }
}

/// Ask for the cache lines of `src[start..start + len]` (no effect past the
/// end, nor off x86-64). A hint only: nothing is read.
fn prefetch_run(src: &[f32], start: usize, len: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use core::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let Some(run) = src.get(start..start.saturating_add(len).min(src.len())) else {
            return;
        };
        for line in run.chunks(16) {
            // SAFETY: SSE is part of every x86-64 CPU; a prefetch is a hint
            // that never faults or reads into the program (and `line` is a
            // live slice anyway).
            unsafe { _mm_prefetch::<_MM_HINT_T0>(line.as_ptr().cast()) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (src, start, len);
}
