//! Frame -> normalized model input (spec section 5).
//!
//! Pixels scale to [0, 1] (u8: v / 255; u16: v / 65535 or a linear window),
//! gray is replicated to 3 channels, the frame is resized to the model input
//! with torch `F.interpolate(mode='bilinear', align_corners=False,
//! antialias=False)` semantics, then normalized per channel. The resize reads
//! the frame's integers directly, so no frame-sized float copy is ever made
//! and the memory used does not depend on the frame size.

use super::shape_err;
use super::{Frame, Pixels};
use crate::error::InferError;
use crate::format::{limits, ModelConfig};

/// One output coordinate of a bilinear axis: two source indices and weights.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Tap {
    pub i0: usize,
    pub i1: usize,
    pub w0: f32,
    pub w1: f32,
}

/// torch's linear-interpolation taps for `out` outputs from `inp` inputs
/// (scale = in / out in f32, src = scale * (dst + 0.5) - 0.5 clamped at 0,
/// i0 = min(floor(src), in - 1), lambda = clamp(src - i0, 0, 1)).
pub(crate) fn axis_taps(inp: usize, taps: &mut [Tap]) {
    let out = taps.len();
    if out == 0 || inp == 0 {
        return;
    }
    let scale = inp as f32 / out as f32;
    for (d, t) in taps.iter_mut().enumerate() {
        let src = scale * (d as f32 + 0.5) - 0.5;
        let src = if src < 0.0 { 0.0 } else { src };
        let i0 = (libm::floorf(src) as usize).min(inp - 1);
        let lambda = (src - i0 as f32).clamp(0.0, 1.0);
        let i1 = if i0 < inp - 1 { i0 + 1 } else { i0 };
        *t = Tap { i0, i1, w0: 1.0 - lambda, w1: lambda };
    }
}

/// Check a frame's dimensions and buffer length.
pub(crate) fn check_frame(frame: &Frame<'_>) -> Result<(), InferError> {
    let (w, h) = (frame.width, frame.height);
    if w == 0 || h == 0 {
        return Err(InferError::EmptyFrame);
    }
    if w > limits::MAX_FRAME_SIDE || h > limits::MAX_FRAME_SIDE {
        return Err(InferError::FrameTooLarge { width: w, height: h });
    }
    let (found, ch) = match frame.pixels {
        Pixels::Gray8(p) => (p.len(), 1),
        Pixels::Rgb8(p) => (p.len(), 3),
        Pixels::Gray16(p) => (p.len(), 1),
    };
    let expected = w * h * ch; // <= 16384^2 * 3, no overflow on 64-bit or 32-bit targets? 805M fits u32
    if found != expected {
        return Err(InferError::FrameSize { expected, found });
    }
    Ok(())
}

/// Write the normalized input [3, H, W] into `out`, using `ty` (H taps) and
/// `tx` (W taps) as scratch.
pub(crate) fn preprocess(
    cfg: &ModelConfig,
    frame: &Frame<'_>,
    ty: &mut [Tap],
    tx: &mut [Tap],
    out: &mut [f32],
) -> Result<(), InferError> {
    check_frame(frame)?;
    let [oh, ow] = cfg.input_size;
    let plane = oh * ow;
    if ty.len() != oh || tx.len() != ow {
        return Err(shape_err!("resize taps (H + W)", oh + ow, ty.len() + tx.len()).into());
    }
    if out.len() != 3 * plane {
        return Err(shape_err!("input (3 * H * W)", 3 * plane, out.len()).into());
    }
    axis_taps(frame.height, ty);
    axis_taps(frame.width, tx);
    let fw = frame.width;
    // Scale to [0, 1] exactly as the reference: one f32 division.
    let (lo, span) = match cfg.u16_window {
        Some([lo, hi]) => (lo, hi - lo),
        None => (0.0, 65535.0),
    };
    let windowed = cfg.u16_window.is_some();
    let unit16 = |v: u16| -> f32 {
        let x = (f32::from(v) - lo) / span;
        if windowed {
            x.clamp(0.0, 1.0)
        } else {
            x
        }
    };
    let sample = |c: usize, y: usize, x: usize| -> f32 {
        let i = y * fw + x;
        match frame.pixels {
            Pixels::Gray8(p) => p.get(i).map_or(0.0, |&v| f32::from(v) / 255.0),
            Pixels::Rgb8(p) => p.get(i * 3 + c).map_or(0.0, |&v| f32::from(v) / 255.0),
            Pixels::Gray16(p) => p.get(i).map_or(0.0, |&v| unit16(v)),
        }
    };
    let channels = if matches!(frame.pixels, Pixels::Rgb8(_)) { 3 } else { 1 };
    for c in 0..channels {
        let (first, rest) = out.split_at_mut(plane);
        let dst = if c == 0 { first } else { &mut rest[(c - 1) * plane..c * plane] };
        for (y, t) in ty.iter().enumerate() {
            let row = &mut dst[y * ow..(y + 1) * ow];
            for (x, s) in tx.iter().enumerate() {
                let top = s.w0 * sample(c, t.i0, s.i0) + s.w1 * sample(c, t.i0, s.i1);
                let bot = s.w0 * sample(c, t.i1, s.i0) + s.w1 * sample(c, t.i1, s.i1);
                row[x] = t.w0 * top + t.w1 * bot;
            }
        }
    }
    if channels == 1 {
        // Gray is replicated to 3 channels before normalization.
        let (first, rest) = out.split_at_mut(plane);
        rest[..plane].copy_from_slice(first);
        rest[plane..].copy_from_slice(first);
    }
    for c in 0..3 {
        let (m, s) = (cfg.mean[c], cfg.std[c]);
        for v in &mut out[c * plane..(c + 1) * plane] {
            *v = (*v - m) / s;
        }
    }
    Ok(())
}
