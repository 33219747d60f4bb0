//! 2-D convolution (PyTorch `Conv2d` semantics: zero padding, no dilation,
//! groups = 1), via im2col + [`gemm_nn`](super::gemm::gemm_nn).
//!
//! Layouts: input `[C_in, H, W]`, weight OIHW `[C_out, C_in, kh, kw]`,
//! output `[C_out, H_out, W_out]` with `H_out = (H + 2*pad - kh) / stride + 1`.
//!
//! * 1x1, stride 1, pad 0: the input already is the `[C_in, H*W]` matrix, so
//!   this is one `gemm_nn` with no scratch.
//! * everything else (including 1x1 stride 2, which just subsamples): the
//!   output pixels are processed in tiles of consecutive (row-major) pixels;
//!   for each tile the patch matrix `[C_in*kh*kw, tile]` is built in
//!   `scratch` and multiplied by the weight into the tile's output columns.
//!   The tile is the largest that fits in `scratch`, so the scratch size
//!   bounds the memory used (see [`conv2d_scratch_len`]).

use super::gemm::gemm_nn_strided;
use super::{add, at_least, exact, mul, KernelError};

/// Default tile, in output pixels, that [`conv2d_scratch_len`] sizes the
/// scratch for (ResNet-50 layer1 3x3 over 64 channels: 576 x 1024 floats =
/// 2.25 MiB instead of 576 x 16384 = 36 MiB at 512x512 input).
pub const CONV_TILE_PIXELS: usize = 1024;

/// Smallest tile (output pixels) conv2d accepts scratch for, unless the
/// whole output is smaller.
const MIN_TILE: usize = 16;

/// Column alignment of tiles (the gemm's panel width).
const TILE_ALIGN: usize = 16;

/// Output spatial size `(H_out, W_out)` of a convolution (or a pooling with
/// the same window arithmetic), torch's floor rule.
pub fn conv2d_out_dims(
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
) -> Result<(usize, usize), KernelError> {
    out_dims("conv2d", h, w, kh, kw, stride, pad)
}

fn out_dims(
    kernel: &'static str,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
) -> Result<(usize, usize), KernelError> {
    at_least(kernel, "stride (minimum)", 1, stride)?;
    at_least(kernel, "kernel height (minimum)", 1, kh)?;
    at_least(kernel, "kernel width (minimum)", 1, kw)?;
    let pad2 = mul(kernel, pad, 2)?;
    let hp = add(kernel, h, pad2)?;
    let wp = add(kernel, w, pad2)?;
    if kh > hp {
        return Err(KernelError::Shape {
            kernel,
            what: "kernel height (at most padded input height)",
            expected: hp,
            got: kh,
        });
    }
    if kw > wp {
        return Err(KernelError::Shape {
            kernel,
            what: "kernel width (at most padded input width)",
            expected: wp,
            got: kw,
        });
    }
    Ok(((hp - kh) / stride + 1, (wp - kw) / stride + 1))
}

/// Scratch floats [`conv2d`] needs to use tiles of up to
/// [`CONV_TILE_PIXELS`] output pixels: `C_in*kh*kw * min(H_out*W_out, 1024)`.
///
/// A 1x1 stride-1 pad-0 convolution needs none (passing this much anyway is
/// fine). Saturates at `usize::MAX` instead of overflowing (such a size can
/// never be allocated, and conv2d reports the overflow itself).
pub fn conv2d_scratch_len(c_in: usize, kh: usize, kw: usize, h_out: usize, w_out: usize) -> usize {
    conv2d_scratch_len_for_tile(c_in, kh, kw, h_out, w_out, CONV_TILE_PIXELS)
}

/// Scratch floats for tiles of up to `tile_pixels` output pixels:
/// `C_in*kh*kw * min(H_out*W_out, max(tile_pixels, 16))` (saturating).
/// Larger tiles mean fewer, bigger gemms; the result does not depend on the
/// tile.
pub fn conv2d_scratch_len_for_tile(
    c_in: usize,
    kh: usize,
    kw: usize,
    h_out: usize,
    w_out: usize,
    tile_pixels: usize,
) -> usize {
    let kdim = c_in.saturating_mul(kh).saturating_mul(kw);
    let npix = h_out.saturating_mul(w_out);
    kdim.saturating_mul(npix.min(tile_pixels.max(MIN_TILE)))
}

/// Checked geometry shared by [`conv2d`] and [`conv2d_reference`].
struct Geom {
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
    /// `c_in * kh * kw`.
    kdim: usize,
    /// `oh * ow`.
    npix: usize,
}

#[allow(clippy::too_many_arguments)] // mirrors the public positional API
fn geometry(
    kernel: &'static str,
    input: &[f32],
    c_in: usize,
    h: usize,
    w: usize,
    weight: &[f32],
    bias: Option<&[f32]>,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    out: &[f32],
) -> Result<Geom, KernelError> {
    let (oh, ow) = out_dims(kernel, h, w, kh, kw, stride, pad)?;
    let kdim = mul(kernel, mul(kernel, c_in, kh)?, kw)?;
    let npix = mul(kernel, oh, ow)?;
    exact(kernel, "input (c_in*h*w)", mul(kernel, mul(kernel, c_in, h)?, w)?, input.len())?;
    exact(kernel, "weight (c_out*c_in*kh*kw)", mul(kernel, c_out, kdim)?, weight.len())?;
    if let Some(b) = bias {
        exact(kernel, "bias (c_out)", c_out, b.len())?;
    }
    exact(kernel, "out (c_out*h_out*w_out)", mul(kernel, c_out, npix)?, out.len())?;
    Ok(Geom { c_in, h, w, c_out, kh, kw, stride, pad, oh, ow, kdim, npix })
}

/// `out = conv2d(input, weight, bias, stride, padding=pad)` as PyTorch.
///
/// `scratch` must hold at least `C_in*kh*kw * min(H_out*W_out, 16)` floats
/// except for 1x1 stride-1 pad-0 convolutions (any length, even empty);
/// give it [`conv2d_scratch_len`] for good speed. The largest tile (a
/// multiple of 16 pixels) that fits is used. Errors (never panics) on
/// mismatched lengths, `stride == 0`, a zero or oversized kernel, or
/// overflowing sizes.
#[allow(clippy::too_many_arguments)] // the positional API the model calls
pub fn conv2d(
    input: &[f32],
    c_in: usize,
    h: usize,
    w: usize,
    weight: &[f32],
    bias: Option<&[f32]>,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    scratch: &mut [f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "conv2d";
    let g = geometry(K, input, c_in, h, w, weight, bias, c_out, kh, kw, stride, pad, out)?;
    if g.c_out == 0 || g.npix == 0 {
        return Ok(());
    }
    if (g.kh == 1 && g.kw == 1 && g.stride == 1 && g.pad == 0) || g.kdim == 0 {
        // The input is already the [c_in, h*w] patch matrix (or there is
        // nothing to multiply and the output is the bias).
        gemm_nn_strided(g.c_out, g.npix, g.kdim, weight, input, g.npix, bias, out, g.npix);
        return Ok(());
    }
    let need = mul(K, g.kdim, g.npix.min(MIN_TILE))?;
    at_least(K, "scratch (c_in*kh*kw*min(h_out*w_out, 16))", need, scratch.len())?;
    let mut tile = g.npix.min(scratch.len() / g.kdim);
    if tile < g.npix {
        tile -= tile % TILE_ALIGN; // tile >= MIN_TILE = TILE_ALIGN here
    }
    let mut p0 = 0;
    while p0 < g.npix {
        let tn = tile.min(g.npix - p0);
        let col = &mut scratch[..g.kdim * tn];
        im2col(&g, input, p0, tn, col);
        gemm_nn_strided(g.c_out, tn, g.kdim, weight, col, tn, bias, &mut out[p0..], g.npix);
        p0 += tn;
    }
    Ok(())
}

/// Build the patch matrix for output pixels `p0..p0+tn` (row-major over
/// `(oy, ox)`): row `(ci*kh + dy)*kw + dx`, column `t` holds
/// `input[ci][oy*s + dy - pad][ox*s + dx - pad]` (0 outside the image).
fn im2col(g: &Geom, input: &[f32], p0: usize, tn: usize, col: &mut [f32]) {
    let (s, pad, w) = (g.stride, g.pad, g.w);
    let mut rows = col.chunks_exact_mut(tn);
    for ci in 0..g.c_in {
        let plane = &input[ci * g.h * w..(ci + 1) * g.h * w];
        for dy in 0..g.kh {
            for dx in 0..g.kw {
                let Some(dst) = rows.next() else { return };
                // Output columns whose input column lies inside the image:
                // pad <= ox*s + dx < pad + w.
                let ox_lo = if dx >= pad { 0 } else { (pad - dx).div_ceil(s) };
                let ox_hi = if dx >= pad + w { 0 } else { (pad + w - dx).div_ceil(s) };
                let mut p = p0;
                let mut off = 0;
                while off < tn {
                    let oy = p / g.ow;
                    let ox0 = p % g.ow;
                    let seg = (g.ow - ox0).min(tn - off);
                    let d = &mut dst[off..off + seg];
                    let iy = oy * s + dy; // padded coordinates
                    if iy < pad || iy - pad >= g.h {
                        d.fill(0.0);
                    } else {
                        let src = &plane[(iy - pad) * w..(iy - pad + 1) * w];
                        let lo = ox_lo.clamp(ox0, ox0 + seg);
                        let hi = ox_hi.clamp(lo, ox0 + seg);
                        let (left, rest) = d.split_at_mut(lo - ox0);
                        let (mid, right) = rest.split_at_mut(hi - lo);
                        left.fill(0.0);
                        right.fill(0.0);
                        if !mid.is_empty() {
                            let ix0 = lo * s + dx - pad;
                            if s == 1 {
                                mid.copy_from_slice(&src[ix0..ix0 + mid.len()]);
                            } else {
                                for (o, &v) in mid.iter_mut().zip(src[ix0..].iter().step_by(s)) {
                                    *o = v;
                                }
                            }
                        }
                    }
                    off += seg;
                    p += seg;
                }
            }
        }
    }
}

/// Direct seven-loop convolution (same contract and checks as [`conv2d`],
/// no scratch). Products are summed in `(ci, dy, dx)` order after the bias.
#[allow(clippy::too_many_arguments)] // same positional API as conv2d
pub fn conv2d_reference(
    input: &[f32],
    c_in: usize,
    h: usize,
    w: usize,
    weight: &[f32],
    bias: Option<&[f32]>,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    out: &mut [f32],
) -> Result<(), KernelError> {
    let g = geometry("conv2d_reference", input, c_in, h, w, weight, bias, c_out, kh, kw, stride, pad, out)?;
    for co in 0..g.c_out {
        for oy in 0..g.oh {
            for ox in 0..g.ow {
                let mut s = bias.map_or(0.0, |b| b[co]);
                for ci in 0..g.c_in {
                    for dy in 0..g.kh {
                        for dx in 0..g.kw {
                            let iy = oy * g.stride + dy;
                            let ix = ox * g.stride + dx;
                            if iy < g.pad || ix < g.pad || iy - g.pad >= g.h || ix - g.pad >= g.w {
                                continue;
                            }
                            let x = input[(ci * g.h + iy - g.pad) * g.w + ix - g.pad];
                            let wv = weight[((co * g.c_in + ci) * g.kh + dy) * g.kw + dx];
                            s += wv * x;
                        }
                    }
                }
                out[(co * g.oh + oy) * g.ow + ox] = s;
            }
        }
    }
    Ok(())
}
