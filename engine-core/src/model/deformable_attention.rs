//! Multi-scale deformable attention (Deformable DETR / DINO `MSDeformAttn`).
//!
//! For query q, head h, level l, point p: a location is predicted around the
//! query's reference (encoder: a point, offsets in pixels of level l;
//! decoder: a box, offsets scaled by `w, h / n_points * 0.5`), the value map
//! of head h at level l is sampled there with bilinear interpolation and
//! zero padding under `grid_sample(align_corners=False)` conventions (pixel
//! (i, j) has its centre at ((j + 0.5) / W, (i + 0.5) / H)), and the samples
//! are summed with softmax weights over (level, point).

use super::layers::Linear;
use super::weights::TensorStore;
use super::{fit, shape_err};
use super::{Stage, StageTimer};
use crate::error::{InferError, LoadError};
use crate::format::limits::{MAX_LEVELS, MAX_POINTS};
use crate::kernels::{sample_sum, softmax_with, Exec, Level};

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
pub(crate) struct DeformableAttention<'w> {
    /// `sampling_offsets` and `attention_weights` fused into one linear
    /// layer (one GEMM over the queries): columns `0 .. 2*hlp` are the
    /// offsets, `2*hlp .. 3*hlp` the attention logits.
    query_proj: Linear<'w>,
    value_proj: Linear<'w>,
    output_proj: Linear<'w>,
    pub heads: usize,
    pub levels: usize,
    pub points: usize,
    d: usize,
}

/// Scratch for one call, Q = queries, S = tokens.
pub(crate) struct AttnBufs<'a> {
    /// [S, d] projected values.
    pub value: &'a mut [f32],
    /// [Q, heads * levels * points * 3]: offsets (x, y) then logits.
    pub proj: &'a mut [f32],
    /// [Q, d] sampled values before the output projection.
    pub sampled: &'a mut [f32],
    /// Told about the sampling loop ([`Stage::Sampling`]).
    pub timer: Option<&'a dyn StageTimer>,
}

/// Queries per parallel task of the sampling loop.
const QUERY_CHUNK: usize = 32;

impl<'w> DeformableAttention<'w> {
    /// The next four linears of the table: `sampling_offsets` [2 * hlp,
    /// d], `attention_weights` [hlp, d] (hlp = heads * levels * points),
    /// `value_proj` and `output_proj` [d, d].
    pub(crate) fn load(
        st: &mut TensorStore<'_, 'w>,
        heads: usize,
        levels: usize,
        points: usize,
    ) -> Result<Self, LoadError> {
        let hlp = heads * levels * points;
        // sampling_offsets [2 * hlp, d] and attention_weights [hlp, d]: one
        // stack in the table (both read the query).
        let query_proj = Linear::load(st)?;
        if query_proj.out != hlp * 3 {
            return Err(LoadError::Config { what: "sampling_offsets + attention_weights != 3 * heads*levels*points" });
        }
        let d = query_proj.inp;
        Ok(Self { query_proj, value_proj: Linear::load(st)?, output_proj: Linear::load(st)?, heads, levels, points, d })
    }

    /// Projection outputs per query (heads * levels * points * 3).
    pub(crate) fn proj_per_query(&self) -> usize {
        self.query_proj.out
    }

    /// out[Q, d] = MSDeformAttn(query [Q, d], refs, value_in [S, d])
    /// (+ residual [Q, d], fused into the output projection).
    #[allow(clippy::too_many_arguments)] // one call site per layer kind; a struct would only rename these
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        query: &[f32],
        nq: usize,
        refs: Refs<'_>,
        value_in: &[f32],
        shapes: &[(usize, usize)],
        starts: &[usize],
        bufs: AttnBufs<'_>,
        residual: Option<&[f32]>,
        out: &mut [f32],
    ) -> Result<(), InferError> {
        let d = self.d;
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        let (nl, np) = (self.levels, self.points);
        // Levels and points are capped by the validated configuration.
        if shapes.len() != nl || starts.len() != nl {
            return Err(shape_err!("level shapes and starts", nl, shapes.len().min(starts.len())).into());
        }
        if nl > MAX_LEVELS || np > MAX_POINTS || self.heads == 0 {
            return Err(shape_err!("levels x points (capped), heads (>= 1)", MAX_LEVELS * MAX_POINTS, nl * np).into());
        }
        let AttnBufs { value, proj, sampled, timer } = bufs;
        self.value_proj.forward(ex, value_in, s, value)?;
        self.query_proj.forward(ex, query, nq, proj)?;
        let pq = self.proj_per_query();
        let hlp = self.heads * nl * np;
        let proj = fit!(proj, ..nq * pq)?;
        let sampled = fit!(mut sampled, ..nq * d)?;
        let value = fit!(value, ..s * d)?;
        let (refs_len, per_query) = match refs {
            Refs::Points(r) => (r.len(), 2),
            Refs::Boxes(r) => (r.len(), 4),
        };
        if refs_len < nq * per_query {
            return Err(shape_err!("reference points / boxes", nq * per_query, refs_len).into());
        }
        let mut levels = [Level::default(); MAX_LEVELS];
        for (lv, (&(h, w), &start)) in levels.iter_mut().zip(shapes.iter().zip(starts)) {
            *lv = Level { start, h, w };
        }
        let levels = &levels[..nl];
        let hd = d / self.heads;
        let lp = nl * np;
        let npts = np as f32;
        let path = ex.path();
        if let Some(t) = timer {
            t.begin(Stage::Sampling);
        }
        // Encoder offsets are in pixels of their level: the divisor of
        // each (x, y) offset of a head, `(w_l, h_l)` per (level, point).
        let mut div = [1.0f32; 2 * MAX_LEVELS * MAX_POINTS];
        for (pair, j) in div.chunks_exact_mut(2).zip(0..lp) {
            let (lh, lw) = shapes[j / np];
            pair[0] = lw as f32;
            pair[1] = lh as f32;
        }
        let div = &div[..2 * lp];
        let sampling = ex.try_for_chunks(sampled, QUERY_CHUNK * d, &|chunk, out_rows| {
            let mut locs = [0.0f32; 2 * MAX_LEVELS * MAX_POINTS];
            let mut wts = [0.0f32; MAX_LEVELS * MAX_POINTS];
            // The reference (x, y) and, for boxes, (w, h), once per
            // (level, point), so a head's locations are one elementwise
            // loop over its 2 * levels * points offsets (vectorised).
            let mut base = [0.0f32; 2 * MAX_LEVELS * MAX_POINTS];
            let mut size = [0.0f32; 2 * MAX_LEVELS * MAX_POINTS];
            for (qi, out_q) in out_rows.chunks_exact_mut(d).enumerate() {
                let q = chunk * QUERY_CHUNK + qi;
                let (rx, ry, rw, rh, boxes) = match refs {
                    Refs::Points(r) => (r[q * 2], r[q * 2 + 1], 0.0, 0.0, false),
                    Refs::Boxes(r) => (r[q * 4], r[q * 4 + 1], r[q * 4 + 2], r[q * 4 + 3], true),
                };
                let (base, size) = (&mut base[..2 * lp], &mut size[..2 * lp]);
                for (b, s) in base.chunks_exact_mut(2).zip(size.chunks_exact_mut(2)) {
                    (b[0], b[1], s[0], s[1]) = (rx, ry, rw, rh);
                }
                let row = &proj[q * pq..(q + 1) * pq];
                let (off_q, logit_q) = row.split_at(2 * hlp);
                for h in 0..self.heads {
                    let w = &mut wts[..lp];
                    w.copy_from_slice(&logit_q[h * lp..(h + 1) * lp]);
                    softmax_with(path, w);
                    let loc = &mut locs[..2 * lp];
                    let off = &off_q[2 * h * lp..2 * (h + 1) * lp];
                    // Element by element what DINO computes: encoder
                    // `ref + off / (w_l, h_l)`, decoder `ref_xy + off /
                    // n_points * ref_wh * 0.5` (same operations, same
                    // order, so the same bits as one at a time).
                    if boxes {
                        for (((l, &o), &b), &s) in loc.iter_mut().zip(off).zip(&*base).zip(&*size) {
                            *l = b + o / npts * s * 0.5;
                        }
                    } else {
                        for (((l, &o), &b), &v) in loc.iter_mut().zip(off).zip(&*base).zip(div) {
                            *l = b + o / v;
                        }
                    }
                    let acc = &mut out_q[h * hd..(h + 1) * hd];
                    sample_sum(path, value, d, h * hd, levels, np, loc, w, acc)?;
                }
            }
            Ok(())
        });
        if let Some(t) = timer {
            t.end(Stage::Sampling);
        }
        sampling?;
        self.output_proj.forward_with(ex, sampled, nq, out, false, residual)
    }
}
