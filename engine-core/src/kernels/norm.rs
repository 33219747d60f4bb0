//! GroupNorm and LayerNorm (PyTorch semantics: biased variance, `eps`
//! inside the square root, per-channel / per-feature affine).
//!
//! Statistics are two-pass in f64 (mean, then mean squared deviation), with
//! eight independent partial sums so the loops vectorise; the result is
//! accurate to f32 rounding even for large groups or a large mean. The
//! normalisation itself is `((x - mean_hi) - mean_lo) * (rstd * gamma) + beta`
//! in f32, where `mean_hi + mean_lo` is the f64 mean split into two f32s, so
//! a mean that is large against the spread costs no accuracy.

use super::{at_least, exact, mul, KernelError};

const LANES: usize = 8;

/// Sum of `x` in f64.
fn sum_f64(x: &[f32]) -> f64 {
    let mut acc = [0.0f64; LANES];
    let chunks = x.chunks_exact(LANES);
    let rem = chunks.remainder();
    for ch in chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a += f64::from(v);
        }
    }
    let mut s: f64 = acc.iter().sum();
    for &v in rem {
        s += f64::from(v);
    }
    s
}

/// Sum of `(x - mean)^2` in f64.
fn sum_sq_dev_f64(x: &[f32], mean: f64) -> f64 {
    let mut acc = [0.0f64; LANES];
    let chunks = x.chunks_exact(LANES);
    let rem = chunks.remainder();
    for ch in chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            let d = f64::from(v) - mean;
            *a += d * d;
        }
    }
    let mut s: f64 = acc.iter().sum();
    for &v in rem {
        let d = f64::from(v) - mean;
        s += d * d;
    }
    s
}

/// Statistics of one group / row.
#[derive(Clone, Copy)]
struct Moments {
    /// The f64 mean as `hi + lo`.
    hi: f32,
    lo: f32,
    /// `1 / sqrt(var + eps)`.
    rstd: f64,
}

/// Moments of a non-empty slice.
fn moments(x: &[f32], eps: f32) -> Moments {
    let n = x.len() as f64;
    let mean = sum_f64(x) / n;
    let var = sum_sq_dev_f64(x, mean) / n;
    let hi = mean as f32;
    Moments { hi, lo: (mean - f64::from(hi)) as f32, rstd: 1.0 / libm::sqrt(var + f64::from(eps)) }
}

/// `torch.nn.GroupNorm(groups, c, eps)` on `x` `[c, hw]` in place: each
/// group of `c / groups` consecutive channels is normalised over its
/// `(c / groups) * hw` values, then channel `ch` is scaled by `gamma[ch]`
/// and shifted by `beta[ch]`. `groups` must divide `c`.
pub fn group_norm(
    x: &mut [f32],
    c: usize,
    hw: usize,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) -> Result<(), KernelError> {
    const K: &str = "group_norm";
    at_least(K, "groups (minimum)", 1, groups)?;
    exact(K, "channels % groups", 0, c % groups)?;
    exact(K, "x (c*hw)", mul(K, c, hw)?, x.len())?;
    exact(K, "gamma (c)", c, gamma.len())?;
    exact(K, "beta (c)", c, beta.len())?;
    let cpg = c / groups;
    let glen = cpg * hw; // <= c * hw, checked above
    if glen == 0 {
        return Ok(());
    }
    let params = gamma.chunks_exact(cpg).zip(beta.chunks_exact(cpg));
    for (grp, (g, b)) in x.chunks_exact_mut(glen).zip(params) {
        let mo = moments(grp, eps);
        for ((chan, &gv), &bv) in grp.chunks_exact_mut(hw).zip(g).zip(b) {
            let scale = (mo.rstd * f64::from(gv)) as f32;
            for v in chan.iter_mut() {
                *v = ((*v - mo.hi) - mo.lo) * scale + bv;
            }
        }
    }
    Ok(())
}

/// `torch.nn.LayerNorm(d, eps)` over each row of `x` `[rows, d]`, in place
/// (PyTorch's default `eps` is `1e-5`).
pub fn layer_norm_rows(
    x: &mut [f32],
    rows: usize,
    d: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) -> Result<(), KernelError> {
    const K: &str = "layer_norm_rows";
    exact(K, "x (rows*d)", mul(K, rows, d)?, x.len())?;
    exact(K, "gamma (d)", d, gamma.len())?;
    exact(K, "beta (d)", d, beta.len())?;
    if d == 0 {
        return Ok(());
    }
    for row in x.chunks_exact_mut(d) {
        let mo = moments(row, eps);
        let rstd = mo.rstd as f32;
        for ((v, &g), &b) in row.iter_mut().zip(gamma).zip(beta) {
            *v = ((*v - mo.hi) - mo.lo) * (rstd * g) + b;
        }
    }
    Ok(())
}

/// Out-of-place [`layer_norm_rows`]: `y = LayerNorm(x)`, both `[rows, d]`.
pub fn layer_norm_rows_into(
    x: &[f32],
    y: &mut [f32],
    rows: usize,
    d: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) -> Result<(), KernelError> {
    const K: &str = "layer_norm_rows_into";
    let len = mul(K, rows, d)?;
    exact(K, "x (rows*d)", len, x.len())?;
    exact(K, "y (rows*d)", len, y.len())?;
    exact(K, "gamma (d)", d, gamma.len())?;
    exact(K, "beta (d)", d, beta.len())?;
    if d == 0 {
        return Ok(());
    }
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let mo = moments(xr, eps);
        let rstd = mo.rstd as f32;
        for (((o, &v), &g), &b) in yr.iter_mut().zip(xr).zip(gamma).zip(beta) {
            *o = ((v - mo.hi) - mo.lo) * (rstd * g) + b;
        }
    }
    Ok(())
}
