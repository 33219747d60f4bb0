//! Multi-scale deformable attention (Deformable DETR / DINO `MSDeformAttn`).
//!
//! For query q, head h, level l, point p: a location is predicted around the
//! query's reference (encoder: a point, offsets in pixels of level l;
//! decoder: a box, offsets scaled by `w, h / n_points * 0.5`), the value map
//! of head h at level l is sampled there with bilinear interpolation and
//! zero padding under `grid_sample(align_corners=False)` conventions (pixel
//! (i, j) has its centre at ((j + 0.5) / W, (i + 0.5) / H)), and the samples
//! are summed with softmax weights over (level, point).

use alloc::format;

use super::layers::Linear;
use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::kernels::softmax;

/// Reference points of the queries.
#[derive(Clone, Copy)]
pub(crate) enum Refs<'a> {
    /// [Q, 2] (x, y), the same at every level (valid ratios are 1).
    Points(&'a [f32]),
    /// [Q, 4] (cx, cy, w, h).
    Boxes(&'a [f32]),
}

/// Weights of one `MSDeformAttn`.
#[derive(Debug)]
pub(crate) struct DeformableAttention {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
    pub heads: usize,
    pub levels: usize,
    pub points: usize,
    d: usize,
}

/// Scratch for one call, Q = queries, S = tokens.
pub(crate) struct AttnBufs<'a> {
    /// [S, d] projected values.
    pub value: &'a mut [f32],
    /// [Q, heads * levels * points * 2].
    pub offsets: &'a mut [f32],
    /// [Q, heads * levels * points].
    pub weights: &'a mut [f32],
    /// [Q, d] sampled values before the output projection.
    pub sampled: &'a mut [f32],
}

impl DeformableAttention {
    pub(crate) fn load(
        st: &mut TensorStore,
        prefix: &str,
        d: usize,
        heads: usize,
        levels: usize,
        points: usize,
    ) -> Result<Self, LoadError> {
        let hlp = heads * levels * points;
        Ok(Self {
            sampling_offsets: Linear::load(st, &format!("{prefix}.sampling_offsets"), hlp * 2, d)?,
            attention_weights: Linear::load(st, &format!("{prefix}.attention_weights"), hlp, d)?,
            value_proj: Linear::load(st, &format!("{prefix}.value_proj"), d, d)?,
            output_proj: Linear::load(st, &format!("{prefix}.output_proj"), d, d)?,
            heads,
            levels,
            points,
            d,
        })
    }

    /// Offsets per query (heads * levels * points * 2).
    pub(crate) fn offsets_per_query(&self) -> usize {
        self.sampling_offsets.out
    }

    /// out[Q, d] = MSDeformAttn(query [Q, d], refs, value_in [S, d]).
    #[allow(clippy::too_many_arguments)] // one call site per layer kind; a struct would only rename these
    pub(crate) fn forward(
        &self,
        query: &[f32],
        nq: usize,
        refs: Refs<'_>,
        value_in: &[f32],
        shapes: &[(usize, usize)],
        starts: &[usize],
        bufs: AttnBufs<'_>,
        out: &mut [f32],
    ) -> Result<(), InferError> {
        let d = self.d;
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        if shapes.len() != self.levels || starts.len() != self.levels {
            return Err(InferError::WorkspaceMismatch);
        }
        let AttnBufs { value, offsets, weights, sampled } = bufs;
        self.value_proj.forward(value_in, s, value)?;
        self.sampling_offsets.forward(query, nq, offsets)?;
        self.attention_weights.forward(query, nq, weights)?;
        let lp = self.levels * self.points;
        let weights = weights.get_mut(..nq * self.heads * lp).ok_or(InferError::WorkspaceMismatch)?;
        softmax::softmax_rows(weights, nq * self.heads, lp)?;
        let sampled = sampled.get_mut(..nq * d).ok_or(InferError::WorkspaceMismatch)?;
        sampled.fill(0.0);
        let value = value.get(..s * d).ok_or(InferError::WorkspaceMismatch)?;
        let hd = d / self.heads;
        let npts = self.points as f32;
        for q in 0..nq {
            let (rx, ry, rw, rh, boxes) = match refs {
                Refs::Points(r) => {
                    let p = r.get(q * 2..q * 2 + 2).ok_or(InferError::WorkspaceMismatch)?;
                    (p[0], p[1], 0.0, 0.0, false)
                }
                Refs::Boxes(r) => {
                    let b = r.get(q * 4..q * 4 + 4).ok_or(InferError::WorkspaceMismatch)?;
                    (b[0], b[1], b[2], b[3], true)
                }
            };
            let off_q = offsets.get(q * self.offsets_per_query()..(q + 1) * self.offsets_per_query()).ok_or(InferError::WorkspaceMismatch)?;
            let w_q = &weights[q * self.heads * lp..(q + 1) * self.heads * lp];
            let out_q = &mut sampled[q * d..(q + 1) * d];
            for h in 0..self.heads {
                let acc = &mut out_q[h * hd..(h + 1) * hd];
                for (l, (&(lh, lw), &start)) in shapes.iter().zip(starts).enumerate() {
                    for p in 0..self.points {
                        let i = (h * self.levels + l) * self.points + p;
                        let (ox, oy) = (off_q[2 * i], off_q[2 * i + 1]);
                        let (lx, ly) = if boxes {
                            (rx + ox / npts * rw * 0.5, ry + oy / npts * rh * 0.5)
                        } else {
                            (rx + ox / lw as f32, ry + oy / lh as f32)
                        };
                        let a = w_q[i];
                        sample_bilinear(value, d, h * hd, hd, start, lh, lw, lx, ly, a, acc);
                    }
                }
            }
        }
        self.output_proj.forward(sampled, nq, out)
    }
}

/// acc += a * bilinear(value map of one head at one level, (lx, ly)), zero
/// outside the map. The pixel coordinate follows torch's grid_sample
/// unnormalization with align_corners=False: ((2 lx - 1 + 1) W - 1) / 2.
#[allow(clippy::too_many_arguments)] // hot inner routine; plain scalars keep it inlinable
#[inline]
fn sample_bilinear(
    value: &[f32],
    d: usize,
    ch0: usize,
    hd: usize,
    start: usize,
    h: usize,
    w: usize,
    lx: f32,
    ly: f32,
    a: f32,
    acc: &mut [f32],
) {
    let gx = 2.0 * lx - 1.0;
    let gy = 2.0 * ly - 1.0;
    let x = ((gx + 1.0) * w as f32 - 1.0) / 2.0;
    let y = ((gy + 1.0) * h as f32 - 1.0) / 2.0;
    if !(x.is_finite() && y.is_finite()) {
        return;
    }
    let x0 = libm::floorf(x);
    let y0 = libm::floorf(y);
    let (x1, y1) = (x0 + 1.0, y0 + 1.0);
    let corners = [
        (x0, y0, (x1 - x) * (y1 - y)),
        (x1, y0, (x - x0) * (y1 - y)),
        (x0, y1, (x1 - x) * (y - y0)),
        (x1, y1, (x - x0) * (y - y0)),
    ];
    for (cx, cy, wgt) in corners {
        if cx < 0.0 || cy < 0.0 || cx >= w as f32 || cy >= h as f32 {
            continue;
        }
        let tok = start + cy as usize * w + cx as usize;
        let base = tok * d + ch0;
        if let Some(row) = value.get(base..base + hd) {
            let f = a * wgt;
            for (o, v) in acc.iter_mut().zip(row) {
                *o += f * v;
            }
        }
    }
}
