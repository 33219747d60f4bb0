//! Bilinear resize with PyTorch's `F.interpolate(size=(oh, ow),
//! mode='bilinear', align_corners=False, antialias=False)` semantics.
//!
//! Per axis (ATen `area_pixel_compute_scale` / `area_pixel_compute_source_index`
//! / `guard_index_and_lambda`, all in f32): `scale = in as f32 / out as f32`;
//! if `in == out` the tap is `(d, d, 1, 0)`; otherwise
//! `src = scale * (d as f32 + 0.5) - 0.5`, clamped below at 0,
//! `i0 = min(floor(src), in - 1)`, `i1 = i0 + 1` unless `i0 == in - 1`,
//! `l1 = clamp(src - i0, 0, 1)`, `l0 = 1 - l1`.
//!
//! ATen's CPU code combines the four taps in one of two orders, picked by
//! output size (`_use_vectorized_kernel_cond_2d`), and this module does the
//! same so that results match torch bit for bit on builds without FMA
//! (`ATEN_CPU_CAPABILITY=default`); AVX2/AVX-512 builds of torch contract
//! some of these into FMAs and differ by ~1-3 ulp.
//! * `oh + ow > 128` (the generic separable kernel):
//!   `(x00*l0x + x01*l1x) * l0y + (x10*l0x + x11*l1x) * l1y`;
//! * `oh + ow <= 128` (the channels-last kernel; exact for fewer than 8
//!   channels — with 8+ channels torch's vector loop sums right to left):
//!   `((x00*w00 + x01*w01) + x10*w10) + x11*w11` with `w00 = l0y*l0x` etc.

#[cfg(feature = "alloc")]
use alloc::vec::Vec;

use super::{at_least, exact, mul, KernelError};

/// Outputs up to this `oh + ow` use the four-weight combination.
const FOUR_WEIGHT_MAX_OUT_SUM: usize = 128;

/// One axis tap: source indices and their weights.
#[derive(Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    l0: f32,
    l1: f32,
}

/// The tap of output coordinate `d` for an `inp -> out` axis (`inp >= 1`).
#[inline]
fn tap(inp: usize, out: usize, d: usize) -> Tap {
    if inp == out {
        return Tap { i0: d, i1: d, l0: 1.0, l1: 0.0 };
    }
    let scale = inp as f32 / out as f32;
    let src = scale * (d as f32 + 0.5) - 0.5;
    let src = if src < 0.0 { 0.0 } else { src };
    let i0 = (libm::floorf(src) as usize).min(inp - 1);
    let l1 = (src - i0 as f32).clamp(0.0, 1.0);
    let i1 = if i0 < inp - 1 { i0 + 1 } else { i0 };
    Tap { i0, i1, l0: 1.0 - l1, l1 }
}

#[cfg(feature = "alloc")]
/// Precomputed taps of one axis (`out` entries each). Built at plan time;
/// read-only afterwards so the indices are always in range.
#[derive(Debug, Clone, PartialEq)]
pub struct ResizeAxis {
    i0: Vec<u32>,
    i1: Vec<u32>,
    l0: Vec<f32>,
    l1: Vec<f32>,
}

#[cfg(feature = "alloc")]
impl ResizeAxis {
    /// Taps for resizing an axis of `input` samples to `output` samples.
    /// `input` must be >= 1 (unless `output == 0`) and fit in `u32`.
    pub fn new(input: usize, output: usize) -> Result<Self, KernelError> {
        const K: &str = "ResizeAxis::new";
        if output > 0 {
            at_least(K, "input size (minimum)", 1, input)?;
        }
        if u32::try_from(input).is_err() || u32::try_from(output).is_err() {
            return Err(KernelError::Overflow { kernel: K });
        }
        let mut ax = ResizeAxis {
            i0: Vec::with_capacity(output),
            i1: Vec::with_capacity(output),
            l0: Vec::with_capacity(output),
            l1: Vec::with_capacity(output),
        };
        for d in 0..output {
            let t = tap(input, output, d);
            // Both indices are < input <= u32::MAX (checked above).
            ax.i0.push(t.i0 as u32);
            ax.i1.push(t.i1 as u32);
            ax.l0.push(t.l0);
            ax.l1.push(t.l1);
        }
        Ok(ax)
    }

    /// Number of output samples.
    pub fn len(&self) -> usize {
        self.i0.len()
    }

    /// Whether the axis has no output samples.
    pub fn is_empty(&self) -> bool {
        self.i0.is_empty()
    }

    /// First source index per output sample.
    pub fn i0(&self) -> &[u32] {
        &self.i0
    }

    /// Second source index per output sample (`i0 + 1`, or `i0` at the edge).
    pub fn i1(&self) -> &[u32] {
        &self.i1
    }

    /// Weight of `i0` (`1 - l1`).
    pub fn l0(&self) -> &[f32] {
        &self.l0
    }

    /// Weight of `i1`.
    pub fn l1(&self) -> &[f32] {
        &self.l1
    }
}

#[cfg(feature = "alloc")]
/// A planned `[C, h, w] -> [C, oh, ow]` bilinear resize: both axes' taps,
/// computed once (allocates); [`resize_bilinear_planned`] then runs without
/// allocating. The model does not keep plans: it resizes single planes
/// (the priority map and logits), for which [`resize_bilinear`]'s taps
/// computed on the fly cost nothing and need no memory.
#[derive(Debug, Clone, PartialEq)]
pub struct ResizePlan {
    h: usize,
    w: usize,
    y: ResizeAxis,
    x: ResizeAxis,
    four_weight: bool,
}

#[cfg(feature = "alloc")]
impl ResizePlan {
    /// Plan a resize from `h x w` to `oh x ow`.
    pub fn new(h: usize, w: usize, oh: usize, ow: usize) -> Result<Self, KernelError> {
        Ok(ResizePlan {
            h,
            w,
            y: ResizeAxis::new(h, oh)?,
            x: ResizeAxis::new(w, ow)?,
            four_weight: four_weight(oh, ow),
        })
    }

    /// Input height.
    pub fn in_h(&self) -> usize {
        self.h
    }

    /// Input width.
    pub fn in_w(&self) -> usize {
        self.w
    }

    /// Output height.
    pub fn out_h(&self) -> usize {
        self.y.len()
    }

    /// Output width.
    pub fn out_w(&self) -> usize {
        self.x.len()
    }

    /// Row taps.
    pub fn y(&self) -> &ResizeAxis {
        &self.y
    }

    /// Column taps.
    pub fn x(&self) -> &ResizeAxis {
        &self.x
    }
}

fn four_weight(oh: usize, ow: usize) -> bool {
    oh.saturating_add(ow) <= FOUR_WEIGHT_MAX_OUT_SUM
}

/// Combine four taps in torch's order (see the module docs).
#[inline(always)]
fn combine(four: bool, r0: &[f32], r1: &[f32], ty: Tap, tx: Tap) -> f32 {
    let (x00, x01) = (r0[tx.i0], r0[tx.i1]);
    let (x10, x11) = (r1[tx.i0], r1[tx.i1]);
    if four {
        let w00 = ty.l0 * tx.l0;
        let w01 = ty.l0 * tx.l1;
        let w10 = ty.l1 * tx.l0;
        let w11 = ty.l1 * tx.l1;
        x00 * w00 + x01 * w01 + x10 * w10 + x11 * w11
    } else {
        let t0 = x00 * tx.l0 + x01 * tx.l1;
        let t1 = x10 * tx.l0 + x11 * tx.l1;
        t0 * ty.l0 + t1 * ty.l1
    }
}

#[allow(clippy::too_many_arguments)] // input dims + output dims
fn check_io(
    kernel: &'static str,
    input: &[f32],
    c: usize,
    h: usize,
    w: usize,
    out: &[f32],
    oh: usize,
    ow: usize,
) -> Result<(usize, usize), KernelError> {
    let plane = mul(kernel, h, w)?;
    let oplane = mul(kernel, oh, ow)?;
    exact(kernel, "input (c*h*w)", mul(kernel, c, plane)?, input.len())?;
    exact(kernel, "out (c*oh*ow)", mul(kernel, c, oplane)?, out.len())?;
    Ok((plane, oplane))
}

#[cfg(feature = "alloc")]
/// Resize with a precomputed [`ResizePlan`]: `input` `[c, h, w]` ->
/// `out` `[c, oh, ow]` (sizes from the plan). No allocation.
pub fn resize_bilinear_planned(plan: &ResizePlan, input: &[f32], c: usize, out: &mut [f32]) -> Result<(), KernelError> {
    const K: &str = "resize_bilinear_planned";
    let (h, w, oh, ow) = (plan.h, plan.w, plan.out_h(), plan.out_w());
    let (plane, oplane) = check_io(K, input, c, h, w, out, oh, ow)?;
    if c == 0 || oplane == 0 {
        return Ok(());
    }
    let (py, px) = (&plan.y, &plan.x);
    for (src, dst) in input.chunks_exact(plane).zip(out.chunks_exact_mut(oplane)) {
        for (oy, orow) in dst.chunks_exact_mut(ow).enumerate() {
            let ty = Tap { i0: py.i0[oy] as usize, i1: py.i1[oy] as usize, l0: py.l0[oy], l1: py.l1[oy] };
            let r0 = &src[ty.i0 * w..(ty.i0 + 1) * w];
            let r1 = &src[ty.i1 * w..(ty.i1 + 1) * w];
            let taps = px.i0.iter().zip(&px.i1).zip(px.l0.iter().zip(&px.l1));
            for (o, ((&i0, &i1), (&l0, &l1))) in orow.iter_mut().zip(taps) {
                let tx = Tap { i0: i0 as usize, i1: i1 as usize, l0, l1 };
                *o = combine(plan.four_weight, r0, r1, ty, tx);
            }
        }
    }
    Ok(())
}

/// Un-planned [`resize_bilinear_planned`]: computes the taps on the fly
/// (same values, bit for bit). `input` `[c, h, w]` -> `out` `[c, oh, ow]`;
/// `h` and `w` must be >= 1 unless the output is empty.
pub fn resize_bilinear(
    input: &[f32],
    c: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
    oh: usize,
    ow: usize,
) -> Result<(), KernelError> {
    const K: &str = "resize_bilinear";
    let (plane, oplane) = check_io(K, input, c, h, w, out, oh, ow)?;
    if c == 0 || oplane == 0 {
        return Ok(());
    }
    at_least(K, "input height (minimum)", 1, h)?;
    at_least(K, "input width (minimum)", 1, w)?;
    let four = four_weight(oh, ow);
    for (src, dst) in input.chunks_exact(plane).zip(out.chunks_exact_mut(oplane)) {
        for (oy, orow) in dst.chunks_exact_mut(ow).enumerate() {
            let ty = tap(h, oh, oy);
            let r0 = &src[ty.i0 * w..(ty.i0 + 1) * w];
            let r1 = &src[ty.i1 * w..(ty.i1 + 1) * w];
            for (ox, o) in orow.iter_mut().enumerate() {
                *o = combine(four, r0, r1, ty, tap(w, ow, ox));
            }
        }
    }
    Ok(())
}
