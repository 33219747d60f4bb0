//! Max pooling (the ResNet stem's `MaxPool2d(3, stride=2, padding=1)`).
//!
//! Fast paths pool each channel plane on its own task, separably: the
//! three-tap horizontal maximum of the (at most three) input rows of an
//! output row, then the vertical maximum of those. With the same "take `v`
//! if `v > m` or `v` is NaN" step in row-major window order, the result is
//! the reference's bit for bit: the first maximal element in row-major
//! order (which of `-0.0` / `0.0` wins) and the last NaN. `Path::Reference`
//! runs the plain window loop.

use super::exec::{Exec, Path};
use super::{at_least, exact, mul, KernelError};

/// Output side of a 3x3 stride-2 pad-1 max pool over `n` (torch:
/// `floor((n + 2 - 3) / 2) + 1`); `n` must be at least 1.
pub fn max_pool2d_out_dim(n: usize) -> usize {
    n.saturating_sub(1) / 2 + 1
}

/// One step of the maximum: torch takes `v` if `v > m` or `v` is NaN (a NaN
/// sticks).
#[inline(always)]
fn step(m: f32, v: f32) -> f32 {
    if v > m || v.is_nan() {
        v
    } else {
        m
    }
}

/// `out = F.max_pool2d(input, 3, stride=2, padding=1)` for `input`
/// `[c, h, w]` into `out` `[c, (h-1)/2+1, (w-1)/2+1]`, channel planes split
/// over `ex`'s threads. Padding is `-inf` (never selected: every window
/// holds at least one real pixel); a NaN in a window makes that output NaN,
/// as in torch. `h` and `w` must be >= 1.
pub fn max_pool2d_3x3_s2_p1(
    ex: &Exec<'_>,
    input: &[f32],
    c: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "max_pool2d_3x3_s2_p1";
    at_least(K, "input height (minimum)", 1, h)?;
    at_least(K, "input width (minimum)", 1, w)?;
    let (oh, ow) = (max_pool2d_out_dim(h), max_pool2d_out_dim(w));
    let plane = mul(K, h, w)?;
    let oplane = mul(K, oh, ow)?;
    exact(K, "input (c*h*w)", mul(K, c, plane)?, input.len())?;
    exact(K, "out (c*h_out*w_out)", mul(K, c, oplane)?, out.len())?;
    if c == 0 {
        return Ok(());
    }
    let reference = ex.path() == Path::Reference;
    ex.for_chunks(out, oplane, &|ci, dst| {
        if let Some(src) = input.get(ci * plane..(ci + 1) * plane) {
            if reference {
                plane_reference(src, h, w, ow, dst);
            } else {
                plane_separable(src, h, w, ow, dst);
            }
        }
    });
    Ok(())
}

/// The window loop over one plane `src` `[h, w]` into `dst` `[oh, ow]`.
fn plane_reference(src: &[f32], h: usize, w: usize, ow: usize, dst: &mut [f32]) {
    for (oy, orow) in dst.chunks_exact_mut(ow).enumerate() {
        // Input rows 2*oy-1 ..= 2*oy+1, clipped to the image.
        let y0 = (2 * oy).saturating_sub(1);
        let y1 = (2 * oy + 1).min(h - 1);
        for (ox, o) in orow.iter_mut().enumerate() {
            let x0 = (2 * ox).saturating_sub(1);
            let x1 = (2 * ox + 1).min(w - 1);
            let mut m = f32::NEG_INFINITY;
            for y in y0..=y1 {
                for &v in src.get(y * w + x0..=y * w + x1).unwrap_or(&[]) {
                    m = step(m, v);
                }
            }
            *o = m;
        }
    }
}

/// Output columns pooled at a time (three rows of this many on the stack).
const CHUNK: usize = 64;

/// Separable pooling of one plane (same bits as [`plane_reference`]).
fn plane_separable(src: &[f32], h: usize, w: usize, ow: usize, dst: &mut [f32]) {
    let mut rows = [[0.0f32; CHUNK]; 3];
    for (oy, orow) in dst.chunks_exact_mut(ow).enumerate() {
        let y0 = (2 * oy).saturating_sub(1);
        let y1 = (2 * oy + 1).min(h - 1);
        let nrows = y1 + 1 - y0;
        let mut c0 = 0;
        while c0 < ow {
            let n = CHUNK.min(ow - c0);
            for (k, buf) in rows.iter_mut().enumerate().take(nrows) {
                let y = y0 + k;
                if let Some(r) = src.get(y * w..(y + 1) * w) {
                    row_max(r, c0, &mut buf[..n]);
                }
            }
            let [r0, r1, r2] = &rows;
            let o = &mut orow[c0..c0 + n];
            match nrows {
                3 => {
                    for (((o, &a), &b), &c) in o.iter_mut().zip(&r0[..n]).zip(&r1[..n]).zip(&r2[..n]) {
                        *o = step(step(a, b), c);
                    }
                }
                2 => {
                    for ((o, &a), &b) in o.iter_mut().zip(&r0[..n]).zip(&r1[..n]) {
                        *o = step(a, b);
                    }
                }
                _ => o.copy_from_slice(&r0[..n]),
            }
            c0 += n;
        }
    }
}

/// `out[i]` = the maximum of `r[2x-1 ..= 2x+1]` (clipped) for `x = c0 + i`,
/// in increasing `x`.
#[inline]
fn row_max(r: &[f32], c0: usize, out: &mut [f32]) {
    let w = r.len();
    let mut i = 0;
    // Column 0 has no left neighbour.
    if c0 == 0 {
        if let Some(o) = out.first_mut() {
            *o = match r {
                [a, b, ..] => step(*a, *b),
                [a] => *a,
                [] => f32::NEG_INFINITY,
            };
        }
        i = 1;
    }
    // Interior columns: all three taps inside the row (1 <= x, 2x + 1 < w,
    // i.e. x < w / 2).
    let interior = (w / 2).saturating_sub(c0).min(out.len()).max(i);
    if let Some(taps) = r.get(2 * (c0 + i) - 1..) {
        for (o, t) in out[i..interior].iter_mut().zip(taps.windows(3).step_by(2)) {
            *o = step(step(t[0], t[1]), t[2]);
        }
    }
    // The last column may lack its right neighbour.
    for (k, o) in out.iter_mut().enumerate().skip(interior) {
        let x = c0 + k;
        let mut m = r.get(2 * x - 1).copied().unwrap_or(f32::NEG_INFINITY);
        if let Some(&v) = r.get(2 * x) {
            m = step(m, v);
        }
        if let Some(&v) = r.get(2 * x + 1) {
            m = step(m, v);
        }
        *o = m;
    }
}
