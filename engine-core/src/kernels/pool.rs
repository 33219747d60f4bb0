//! Max pooling (the ResNet stem's `MaxPool2d(3, stride=2, padding=1)`).

use super::{at_least, exact, mul, KernelError};

/// Output side of a 3x3 stride-2 pad-1 max pool over `n` (torch:
/// `floor((n + 2 - 3) / 2) + 1`); `n` must be at least 1.
pub fn max_pool2d_out_dim(n: usize) -> usize {
    n.saturating_sub(1) / 2 + 1
}

/// `out = F.max_pool2d(input, 3, stride=2, padding=1)` for `input`
/// `[c, h, w]` into `out` `[c, (h-1)/2+1, (w-1)/2+1]`. Padding is `-inf`
/// (never selected: every window holds at least one real pixel); a NaN in a
/// window makes that output NaN, as in torch. `h` and `w` must be >= 1.
pub fn max_pool2d_3x3_s2_p1(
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
    for (src, dst) in input.chunks_exact(plane).zip(out.chunks_exact_mut(oplane)) {
        for (oy, orow) in dst.chunks_exact_mut(ow).enumerate() {
            // Input rows 2*oy-1 ..= 2*oy+1, clipped to the image.
            let y0 = (2 * oy).saturating_sub(1);
            let y1 = (2 * oy + 1).min(h - 1);
            for (ox, o) in orow.iter_mut().enumerate() {
                let x0 = (2 * ox).saturating_sub(1);
                let x1 = (2 * ox + 1).min(w - 1);
                let mut m = f32::NEG_INFINITY;
                for y in y0..=y1 {
                    for &v in &src[y * w + x0..=y * w + x1] {
                        // torch: take v if v > m or v is NaN (NaN sticks).
                        if v > m || v.is_nan() {
                            m = v;
                        }
                    }
                }
                *o = m;
            }
        }
    }
    Ok(())
}
