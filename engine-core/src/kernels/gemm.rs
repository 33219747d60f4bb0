//! Single-precision matrix multiply, row-major.
//!
//! * [`gemm_nt`]: `C[m,n] = A[m,k] * B[n,k]^T (+ bias per column)` — `B` is a
//!   PyTorch `Linear` weight `[out, in]`.
//! * [`gemm_nn`]: `C[m,n] = A[m,k] * B[k,n] (+ bias per row)` — the im2col
//!   convolution form (`A` = OIHW weight, bias per output channel).
//!
//! The fast path packs a `KC x NC` block of `B` (as `NR`-wide panels, zero
//! padded at the right edge) into a 32 KiB stack buffer, then runs every
//! `MR`-row sliver of `A` over all panels of the block with an `MR x NR`
//! register tile (`micro_4`): the packed block stays in L1/L2 and each
//! `A` sliver is read once per `NC` columns. Within each output element the
//! products are added in increasing `p`, starting from the bias, exactly
//! like the `*_reference` loops, so today the two agree bit for bit (a later
//! SIMD/FMA version will not, which is why the tests use a tolerance).

use super::{exact, mul, KernelError};

/// Rows of the register tile.
const MR: usize = 4;
/// Columns of the register tile (and of a packed `B` panel). 8 with
/// baseline x86-64 SSE (2 vectors per row: 8 of the 16 XMM registers hold
/// the tile); 16 with AVX (2 YMM per row) or on AArch64 (4 NEON vectors per
/// row, 16 of its 32 registers). Measured: 4x16 spills on SSE.
#[cfg(any(target_feature = "avx", target_arch = "aarch64"))]
const NR: usize = 16;
#[cfg(not(any(target_feature = "avx", target_arch = "aarch64")))]
const NR: usize = 8;
/// Depth of a packed `B` block.
const KC: usize = 256;
/// Width of a packed `B` block (a multiple of `NR`). The block, `KC * NC`
/// floats = 32 KiB of stack, stays in L1/L2 while each `MR x KC` sliver of
/// `A` is reused across all its `NC / NR` panels.
const NC: usize = 32;
const _: () = assert!(NC.is_multiple_of(NR) && NC >= NR);

/// Where the bias goes.
#[derive(Clone, Copy)]
enum Bias<'a> {
    None,
    /// One value per output column `j` (linear layers).
    Cols(&'a [f32]),
    /// One value per output row `i` (convolution output channels).
    Rows(&'a [f32]),
}

/// How `B` is stored.
#[derive(Clone, Copy)]
enum BLayout {
    /// `B[p][j]` at `b[p * ldb + j]` (k x n).
    Kn,
    /// `B[p][j]` at `b[j * ldb + p]` (n x k, i.e. transposed).
    Nk,
}

/// Validated strided problem description for the shared driver. All index
/// arithmetic below stays within the lengths checked by the public entry
/// points.
struct Problem<'a> {
    m: usize,
    n: usize,
    k: usize,
    a: &'a [f32],
    lda: usize,
    b: &'a [f32],
    ldb: usize,
    b_layout: BLayout,
    bias: Bias<'a>,
    ldc: usize,
}

/// `c[i][j] = bias[j] + sum_p a[i][p] * b[j][p]`.
///
/// `a`: m x k, `b`: n x k (a PyTorch Linear weight `[out, in]`), `bias`: n,
/// `c`: m x n (overwritten). Lengths must match exactly.
pub fn gemm_nt(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    c: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "gemm_nt";
    check_common(K, m, n, k, a, b, c)?;
    let bias = match bias {
        Some(v) => {
            exact(K, "bias (n)", n, v.len())?;
            Bias::Cols(v)
        }
        None => Bias::None,
    };
    let p = Problem { m, n, k, a, lda: k, b, ldb: k, b_layout: BLayout::Nk, bias, ldc: n };
    drive(&p, c);
    Ok(())
}

/// `c[i][j] = bias_rows[i] + sum_p a[i][p] * b[p][j]`.
///
/// `a`: m x k, `b`: k x n, `bias_rows`: m (one value per output row, as for a
/// convolution's output channel), `c`: m x n (overwritten).
pub fn gemm_nn(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    bias_rows: Option<&[f32]>,
    c: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "gemm_nn";
    check_common(K, m, n, k, a, b, c)?;
    let bias = match bias_rows {
        Some(v) => {
            exact(K, "bias_rows (m)", m, v.len())?;
            Bias::Rows(v)
        }
        None => Bias::None,
    };
    let p = Problem { m, n, k, a, lda: k, b, ldb: n, b_layout: BLayout::Kn, bias, ldc: n };
    drive(&p, c);
    Ok(())
}

/// `y[rows, out_dim] = x[rows, in_dim] * w[out_dim, in_dim]^T + bias` — a
/// PyTorch `nn.Linear` (thin wrapper over [`gemm_nt`]).
pub fn linear(
    x: &[f32],
    rows: usize,
    in_dim: usize,
    w: &[f32],
    bias: Option<&[f32]>,
    out_dim: usize,
    y: &mut [f32],
) -> Result<(), KernelError> {
    gemm_nt(rows, out_dim, in_dim, x, w, bias, y)
}

/// Naive triple loop for [`gemm_nt`] (same contract, same checks).
pub fn gemm_nt_reference(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    c: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "gemm_nt_reference";
    check_common(K, m, n, k, a, b, c)?;
    if let Some(v) = bias {
        exact(K, "bias (n)", n, v.len())?;
    }
    for i in 0..m {
        for j in 0..n {
            let mut s = bias.map_or(0.0, |v| v[j]);
            for p in 0..k {
                s += a[i * k + p] * b[j * k + p];
            }
            c[i * n + j] = s;
        }
    }
    Ok(())
}

/// Naive triple loop for [`gemm_nn`] (same contract, same checks).
pub fn gemm_nn_reference(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    bias_rows: Option<&[f32]>,
    c: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "gemm_nn_reference";
    check_common(K, m, n, k, a, b, c)?;
    if let Some(v) = bias_rows {
        exact(K, "bias_rows (m)", m, v.len())?;
    }
    for i in 0..m {
        for j in 0..n {
            let mut s = bias_rows.map_or(0.0, |v| v[i]);
            for p in 0..k {
                s += a[i * k + p] * b[p * n + j];
            }
            c[i * n + j] = s;
        }
    }
    Ok(())
}

fn check_common(
    kernel: &'static str,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    c: &[f32],
) -> Result<(), KernelError> {
    exact(kernel, "a (m*k)", mul(kernel, m, k)?, a.len())?;
    exact(kernel, "b (n*k)", mul(kernel, n, k)?, b.len())?;
    exact(kernel, "c (m*n)", mul(kernel, m, n)?, c.len())
}

/// Crate-internal strided `gemm_nn` for the convolution: `c` holds `m` rows
/// of stride `ldc`, of which columns `0..n` are written; `b` is `k` rows of
/// stride `ldb`. The caller guarantees (and has checked) that
/// `a.len() >= m*k`, `b.len() >= (k-1)*ldb + n`, `c.len() >= (m-1)*ldc + n`,
/// `n <= ldb`, `n <= ldc` and `bias_rows.len() == m`.
#[allow(clippy::too_many_arguments)] // strided BLAS-style signature
pub(crate) fn gemm_nn_strided(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    ldb: usize,
    bias_rows: Option<&[f32]>,
    c: &mut [f32],
    ldc: usize,
) {
    let p = Problem {
        m,
        n,
        k,
        a,
        lda: k,
        b,
        ldb,
        b_layout: BLayout::Kn,
        bias: bias_rows.map_or(Bias::None, Bias::Rows),
        ldc,
    };
    drive(&p, c);
}

/// Blocked driver: for each `NC`-column block and `KC`-deep slab, pack that
/// block of `B` once (as `NR`-wide panels), then run every `MR`-row sliver
/// of `A` over all its panels.
fn drive(p: &Problem<'_>, c: &mut [f32]) {
    let (m, n, k) = (p.m, p.n, p.k);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        for i in 0..m {
            let row = &mut c[i * p.ldc..i * p.ldc + n];
            for (j, v) in row.iter_mut().enumerate() {
                *v = match p.bias {
                    Bias::None => 0.0,
                    Bias::Cols(b) => b[j],
                    Bias::Rows(b) => b[i],
                };
            }
        }
        return;
    }
    let mut block = [0.0f32; KC * NC];
    let mut jb = 0;
    while jb < n {
        let nb = NC.min(n - jb);
        let mut pc = 0;
        while pc < k {
            let kc = KC.min(k - pc);
            let first = pc == 0;
            // Pack the nb columns as ceil(nb / NR) panels of kc x NR.
            let npanels = nb.div_ceil(NR);
            for (q, panel) in block.chunks_exact_mut(KC * NR).take(npanels).enumerate() {
                let jc = jb + q * NR;
                pack_b(p, pc, kc, jc, NR.min(n - jc), &mut panel[..kc * NR]);
            }
            let mut ic = 0;
            while ic + MR <= m {
                let a0 = &p.a[ic * p.lda + pc..][..kc];
                let a1 = &p.a[(ic + 1) * p.lda + pc..][..kc];
                let a2 = &p.a[(ic + 2) * p.lda + pc..][..kc];
                let a3 = &p.a[(ic + 3) * p.lda + pc..][..kc];
                for (q, panel) in block.chunks_exact(KC * NR).take(npanels).enumerate() {
                    let jc = jb + q * NR;
                    let nr = NR.min(n - jc);
                    let mut acc = [[0.0f32; NR]; MR];
                    for (r, acc_r) in acc.iter_mut().enumerate() {
                        load_c(p, c, ic + r, jc, nr, first, acc_r);
                    }
                    micro_4(a0, a1, a2, a3, &panel[..kc * NR], &mut acc);
                    for (r, acc_r) in acc.iter().enumerate() {
                        store_c(c, p.ldc, ic + r, jc, nr, acc_r);
                    }
                }
                ic += MR;
            }
            while ic < m {
                let a0 = &p.a[ic * p.lda + pc..][..kc];
                for (q, panel) in block.chunks_exact(KC * NR).take(npanels).enumerate() {
                    let jc = jb + q * NR;
                    let nr = NR.min(n - jc);
                    let mut acc = [0.0f32; NR];
                    load_c(p, c, ic, jc, nr, first, &mut acc);
                    micro_1(a0, &panel[..kc * NR], &mut acc);
                    store_c(c, p.ldc, ic, jc, nr, &acc);
                }
                ic += 1;
            }
            pc += kc;
        }
        jb += nb;
    }
}

/// Pack `B[pc..pc+kc][jc..jc+nr]` into `dst` as `kc` rows of `NR` floats,
/// zero padding the columns `nr..NR`.
fn pack_b(p: &Problem<'_>, pc: usize, kc: usize, jc: usize, nr: usize, dst: &mut [f32]) {
    match p.b_layout {
        BLayout::Kn => {
            for (pp, row) in dst.chunks_exact_mut(NR).enumerate() {
                let src = &p.b[(pc + pp) * p.ldb + jc..][..nr];
                row[..nr].copy_from_slice(src);
                row[nr..].fill(0.0);
            }
        }
        BLayout::Nk => {
            if nr < NR {
                dst.fill(0.0);
            }
            for jj in 0..nr {
                let src = &p.b[(jc + jj) * p.ldb + pc..][..kc];
                for (row, &v) in dst.chunks_exact_mut(NR).zip(src) {
                    row[jj] = v;
                }
            }
        }
    }
}

/// Initialise one accumulator row: the bias on the first `KC` slab, the
/// partial sums already in `c` afterwards.
#[inline(always)]
fn load_c(p: &Problem<'_>, c: &[f32], i: usize, jc: usize, nr: usize, first: bool, acc: &mut [f32; NR]) {
    if first {
        match p.bias {
            Bias::None => {}
            Bias::Cols(b) => acc[..nr].copy_from_slice(&b[jc..jc + nr]),
            Bias::Rows(b) => acc.fill(b[i]),
        }
    } else {
        acc[..nr].copy_from_slice(&c[i * p.ldc + jc..][..nr]);
    }
}

#[inline(always)]
fn store_c(c: &mut [f32], ldc: usize, i: usize, jc: usize, nr: usize, acc: &[f32; NR]) {
    c[i * ldc + jc..][..nr].copy_from_slice(&acc[..nr]);
}

/// `acc[r][j] += sum_p a_r[p] * panel[p][j]` for four rows. Each step
/// broadcasts one value per row against one contiguous `NR`-wide panel row;
/// the fixed-size loops become vector multiplies and adds on a register
/// copy of the tile (kept out of line so LLVM keeps the tile in registers).
#[inline(never)]
fn micro_4(a0: &[f32], a1: &[f32], a2: &[f32], a3: &[f32], panel: &[f32], acc: &mut [[f32; NR]; MR]) {
    let mut t = *acc;
    let rows = a0.iter().zip(a1).zip(a2.iter().zip(a3));
    for (bv, ((&x0, &x1), (&x2, &x3))) in panel.chunks_exact(NR).zip(rows) {
        let Ok(bv) = <&[f32; NR]>::try_from(bv) else {
            continue;
        };
        for j in 0..NR {
            t[0][j] += x0 * bv[j];
            t[1][j] += x1 * bv[j];
            t[2][j] += x2 * bv[j];
            t[3][j] += x3 * bv[j];
        }
    }
    *acc = t;
}

/// One-row version of [`micro_4`] for the `m % MR` leftover rows.
#[inline(never)]
fn micro_1(a0: &[f32], panel: &[f32], acc: &mut [f32; NR]) {
    let mut t = *acc;
    for (bv, &x0) in panel.chunks_exact(NR).zip(a0) {
        let Ok(bv) = <&[f32; NR]>::try_from(bv) else {
            continue;
        };
        for j in 0..NR {
            t[j] += x0 * bv[j];
        }
    }
    *acc = t;
}
