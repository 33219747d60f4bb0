//! Deformable transformer encoder layer (DINO, post-norm):
//! src = LN1(src + MSDeformAttn(src + pos, ref, src)); src = LN2(src + FFN(src)).

use super::deformable_attention::{AttnBufs, DeformableAttention, Refs};
use super::fit;
use super::layers::{Linear, Norm};
use super::position::PositionPlan;
use super::scratch::scratch;
use super::weights::TensorStore;
use super::StageTimer;
use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::{add_into, Exec};

#[derive(Debug)]
pub(crate) struct EncoderLayer<'w> {
    pub attn: DeformableAttention<'w>,
    norm1: Norm<'w>,
    linear1: Linear<'w>,
    linear2: Linear<'w>,
    norm2: Norm<'w>,
}

scratch! {
    /// Scratch of one encoder layer (S tokens): query = src + pos [S, d],
    /// tmp [S, d], the FFN hidden of a block of tokens [rows, ffn], then
    /// the attention's value [S, d], fused offset/weight projection
    /// [Q, 3 * heads * levels * points] and sampled values [Q, d] (sized
    /// for Q = max(S, N_q): the decoder's cross-attention has the same
    /// three at the start of its scratch).
    pub(crate) struct EncoderScratch { query, tmp, hidden, value, proj, sampled }
}

impl EncoderScratch<usize> {
    /// The plan for S tokens, N_q decoder queries and an FFN block of
    /// `ffn_rows` tokens.
    pub(crate) fn plan(cfg: &ModelConfig, s: usize, nq: usize, ffn_rows: usize) -> Self {
        let d = cfg.d_model;
        let [value, proj, sampled] = attention_plan(cfg, s, nq);
        Self { query: s * d, tmp: s * d, hidden: ffn_rows * cfg.dim_feedforward.max(1), value, proj, sampled }
    }
}

/// The deformable attention's three buffers, shared in size by the encoder
/// and the decoder: value [S, d], projection [Q, 3 * heads * levels *
/// points], sampled [Q, d], Q = max(S, N_q), points the larger of the two.
pub(crate) fn attention_plan(cfg: &ModelConfig, s: usize, nq: usize) -> [usize; 3] {
    let d = cfg.d_model;
    let hlp = cfg.nheads * cfg.num_levels * cfg.enc_points.max(cfg.dec_points);
    let rows = s.max(nq);
    [s * d, rows * hlp * 3, rows * d]
}

impl<'w> EncoderLayer<'w> {
    pub(crate) fn load(st: &mut TensorStore<'_, 'w>, cfg: &ModelConfig) -> Result<Self, LoadError> {
        Ok(Self {
            attn: DeformableAttention::load(st, cfg.nheads, cfg.num_levels, cfg.enc_points)?,
            norm1: Norm::load(st)?,
            linear1: Linear::load(st)?,
            linear2: Linear::load(st)?,
            norm2: Norm::load(st)?,
        })
    }

    /// One layer over src [S, d], in place, with the reference points
    /// `enc_ref` [S, 2] (the workspace's). The residual adds are fused
    /// into the output projection and linear2, ReLU into linear1.
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        src: &mut [f32],
        plan: &PositionPlan,
        enc_ref: &[f32],
        scratch: EncoderScratch<&mut [f32]>,
        timer: Option<&dyn StageTimer>,
    ) -> Result<(), InferError> {
        let s = plan.tokens;
        let EncoderScratch { query, tmp, hidden, value, proj, sampled } = scratch;
        let attn = AttnBufs { value, proj, sampled, timer };
        let n = src.len();
        let query = fit!(mut query, ..n)?;
        add_into(ex, src, fit!(plan.pos, ..n)?, query)?;
        // tmp = src + attn(src + pos); src = LN1(tmp).
        self.attn.forward(
            ex,
            query,
            s,
            Refs::Points(fit!(enc_ref, ..s * 2)?),
            src,
            &plan.shapes,
            &plan.starts,
            attn,
            Some(src),
            tmp,
        )?;
        self.norm1.layer_norm_into(ex, tmp, src, s)?;
        // tmp = src + FFN(src), as many tokens at a time as the hidden
        // buffer holds (see `FFN_ROWS`); src = LN2(tmp).
        let d = self.linear1.inp;
        let block = (hidden.len() / self.linear1.out.max(1)).max(1);
        let mut r0 = 0;
        while r0 < s {
            let rows = block.min(s - r0);
            let x = fit!(src, r0 * d..(r0 + rows) * d)?;
            let y = fit!(mut tmp, r0 * d..(r0 + rows) * d)?;
            self.linear1.forward_with(ex, x, rows, hidden, true, None)?;
            self.linear2.forward_with(ex, hidden, rows, y, false, Some(x))?;
            r0 += rows;
        }
        self.norm2.layer_norm_into(ex, tmp, src, s)
    }
}
