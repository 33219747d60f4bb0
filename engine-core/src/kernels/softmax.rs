//! Softmax and sigmoid.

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
