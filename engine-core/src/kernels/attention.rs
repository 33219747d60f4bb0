//! Unmasked multi-head scaled dot-product attention over `n` tokens:
//! for every head `h` (columns `h*hd .. (h+1)*hd` of `q`, `k`, `v` and
//! the output), `out_h = softmax(q_h k_h^T) v_h`, the softmax over each
//! row of the `n x n` scores (`q` comes already scaled by `1/sqrt(hd)`,
//! as PyTorch's `MultiheadAttention` scales it before the product).
//!
//! Why one kernel instead of two GEMMs and a softmax per head: the `n x n`
//! scores of a head (900 decoder queries: 3.2 MB) do not fit in L2, so
//! per head they went to memory three times (written by `q k^T`, read and
//! written by the softmax, read by the product with `v`), and each head
//! cost five parallel regions. Here the keys and values of every head are
//! first written once into the GEMM's panel layout (one parallel region),
//! then each task takes a block of at most 72 query rows through every
//! head: its `rows x n` scores stay in L2 between the three steps.
//!
//! Every element is computed exactly as by the unfused sequence (the same
//! GEMM tiles and `k` slabs, the same softmax per row), so the result has
//! the same bits for any row blocking and thread count. [`Path::Reference`]
//! runs the unfused sequence itself on the reference GEMM and softmax.

use core::sync::atomic::{AtomicBool, Ordering};

use super::exec::{Exec, Path, SharedMut, SLOT_FLOATS};
use super::micro::MR;
use super::packed::{self, check, gemm, panels_from_kn, panels_from_nk, panels_len, span, AOp, BOp, Epilogue, MC};
use super::softmax::softmax_with;
use super::{at_least, mul, KernelError};

/// Floats of the `panels` scratch of [`attention`]: every head's `k_h^T`
/// (`hd x n`) and `v_h` (`n x hd`) in the GEMM's panel layout.
pub fn attention_panels_len(n: usize, heads: usize, hd: usize) -> Result<usize, KernelError> {
    const K: &str = "attention_panels_len";
    mul(K, heads, super::add(K, panels_len(hd, n)?, panels_len(n, hd)?)?)
}

/// A strided matrix operand: element `(i, c)` is `data[i * ld + c]`.
#[derive(Clone, Copy, Debug)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub ld: usize,
}

impl<'a> Strided<'a> {
    /// The operand from column `c0` on (empty past the end).
    fn col(self, c0: usize) -> &'a [f32] {
        self.data.get(c0..).unwrap_or(&[])
    }
}

/// `out[i][h*hd + c] = sum_j softmax_j(q_h[i] . k_h[j]) v_h[j][c]` for
/// `i < n`, every head `h < heads`, `c < hd` (other elements of `out`
/// untouched). `panels`: at least [`attention_panels_len`] floats;
/// `scores`: at least `n * n` (the score rows of the tasks' blocks).
/// Validates every length first; never panics.
#[allow(clippy::too_many_arguments)] // three operands, two scratch buffers, the output
pub fn attention(
    ex: &Exec<'_>,
    n: usize,
    heads: usize,
    hd: usize,
    q: Strided<'_>,
    k: Strided<'_>,
    v: Strided<'_>,
    panels: &mut [f32],
    scores: &mut [f32],
    out: &mut [f32],
    ldo: usize,
) -> Result<(), KernelError> {
    const K: &str = "attention";
    let (kl, vl) = (panels_len(hd, n)?, panels_len(n, hd)?);
    let per_head = super::add(K, kl, vl)?;
    at_least(K, "panels", attention_panels_len(n, heads, hd)?, panels.len())?;
    let nn = mul(K, n, n)?;
    at_least(K, "scores (n*n)", nn, scores.len())?;
    if n == 0 || heads == 0 || hd == 0 {
        return Ok(());
    }
    // Every head's operands, validated as the two GEMMs of the unfused
    // sequence would validate them.
    let scores = &mut scores[..nn];
    for h in 0..heads {
        let c0 = mul(K, h, hd)?;
        let (qh, oh) = (q.col(c0), out.get(c0..).unwrap_or(&[]));
        let kp = &panels[..kl];
        check(
            n,
            n,
            hd,
            &AOp::Rows { a: qh, lda: q.ld },
            &BOp::Panels { b: kp, stride: hd * 16 },
            scores,
            n,
            &Epilogue::NONE,
        )?;
        let vp = &panels[kl..per_head];
        check(
            n,
            hd,
            n,
            &AOp::Rows { a: scores, lda: n },
            &BOp::Panels { b: vp, stride: n * 16 },
            oh,
            ldo,
            &Epilogue::NONE,
        )?;
        // The packers check that k and v span n rows of hd at this column.
        at_least(K, "k (n rows of ld at the head's column)", span(K, n, hd, k.ld)?, k.col(c0).len())?;
        at_least(K, "v (n rows of ld at the head's column)", span(K, n, hd, v.ld)?, v.col(c0).len())?;
    }
    let (path, bl) = (ex.path(), ex.blocking());
    if path == Path::Reference {
        // The oracle: two GEMMs and a softmax per head, unfused.
        for h in 0..heads {
            let c0 = h * hd;
            let (kp, rest) = panels.split_at_mut(kl);
            let vp = &mut rest[..vl];
            panels_from_nk(k.col(c0), k.ld, n, hd, kp)?;
            gemm(
                ex,
                n,
                n,
                hd,
                AOp::Rows { a: q.col(c0), lda: q.ld },
                BOp::Panels { b: kp, stride: hd * 16 },
                scores,
                n,
                Epilogue::NONE,
            )?;
            for row in scores.chunks_exact_mut(n) {
                softmax_with(path, row);
            }
            panels_from_kn(v.col(c0), v.ld, n, hd, vp)?;
            gemm(
                ex,
                n,
                hd,
                n,
                AOp::Rows { a: scores, lda: n },
                BOp::Panels { b: vp, stride: n * 16 },
                out.get_mut(c0..).unwrap_or(&mut []),
                ldo,
                Epilogue::NONE,
            )?;
        }
        return Ok(());
    }

    // 1. Every head's k_h^T and v_h into panels, one task per head.
    let failed = AtomicBool::new(false);
    ex.for_chunks(&mut panels[..heads * per_head], per_head, &|h, chunk| {
        let c0 = h * hd;
        let (kp, vp) = chunk.split_at_mut(kl.min(chunk.len()));
        let ok =
            panels_from_nk(k.col(c0), k.ld, n, hd, kp).is_ok() && panels_from_kn(v.col(c0), v.ld, n, hd, vp).is_ok();
        if !ok {
            failed.store(true, Ordering::Relaxed);
        }
    });
    if failed.load(Ordering::Relaxed) {
        // Unreachable after the checks above; reported, not assumed.
        return Err(KernelError::Shape { kernel: K, what: "k / v panels", expected: per_head, got: 0 });
    }
    let panels: &[f32] = panels;

    // 2. Row blocks through every head.
    let rows_per = block_rows(n, ex.threads());
    let tasks = n.div_ceil(rows_per);
    let sc = SharedMut::new(scores);
    let dst = SharedMut::new(out);
    let none = Epilogue::NONE;
    ex.run(tasks, &|t, slot| {
        if slot.len() < SLOT_FLOATS {
            // Every Scratch slot has SLOT_FLOATS; reported, not assumed.
            failed.store(true, Ordering::Relaxed);
            return;
        }
        let i0 = t * rows_per;
        let rows = rows_per.min(n - i0);
        for h in 0..heads {
            let c0 = h * hd;
            let kp = &panels[h * per_head..h * per_head + kl];
            let vp = &panels[h * per_head + kl..(h + 1) * per_head];
            // scores[i0..i0+rows] = q_h k_h^T (rows i0.. of the n x n
            // product; this task's rows of `scores`).
            let a = AOp::Rows { a: q.col(c0), lda: q.ld };
            let b = BOp::Panels { b: kp, stride: hd * 16 };
            packed::block(path, bl, n, n, hd, &a, &b, &sc, n, &none, i0, rows, 0, n, slot);
            // SAFETY: rows i0..i0+rows of `scores` belong to this task only
            // (tasks partition the rows and each runs once); the GEMM above
            // has finished writing them.
            let part = unsafe { sc.part(i0 * n, rows * n) };
            for row in part.chunks_exact_mut(n) {
                softmax_with(path, row);
            }
            // out[i0.., c0..c0+hd] = softmax(scores) v_h: the block's rows
            // as a `rows x n` product whose row 0 is query i0.
            let a = AOp::Rows { a: part, lda: n };
            let b = BOp::Panels { b: vp, stride: n * 16 };
            let o = dst.offset(i0 * ldo + c0);
            packed::block(path, bl, rows, hd, n, &a, &b, &o, ldo, &none, 0, rows, 0, hd, slot);
        }
    });
    if failed.load(Ordering::Relaxed) {
        return Err(KernelError::Shape { kernel: K, what: "scratch slot", expected: SLOT_FLOATS, got: 0 });
    }
    Ok(())
}

/// Query rows per task: at most one 72-row GEMM block (a block's scores,
/// 72 x 900 floats for the decoder, stay in L2), equal blocks, and on
/// several threads a whole number of tasks per thread.
fn block_rows(n: usize, threads: usize) -> usize {
    let tasks = packed::whole_per_thread(n.div_ceil(MC).max(1), 1, threads, n.div_ceil(MR));
    n.div_ceil(tasks).div_ceil(MR).max(1) * MR
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_blocks() {
        // 900 queries: 13 blocks of 72 on one thread, 14 of 66 on two.
        assert_eq!(block_rows(900, 1), 72);
        assert_eq!(block_rows(900, 2), 66);
        assert_eq!(900usize.div_ceil(block_rows(900, 2)), 14);
        for n in 1..400 {
            for threads in 1..5 {
                let r = block_rows(n, threads);
                assert!(r.is_multiple_of(MR) && r <= MC && r > 0, "{n}/{threads}: {r}");
                assert!((n.div_ceil(r) - 1) * r < n, "{n}/{threads}: empty task");
            }
        }
    }
}
