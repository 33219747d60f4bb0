//! Deformable transformer encoder layer (DINO, post-norm):
//! src = LN1(src + MSDeformAttn(src + pos, ref, src)); src = LN2(src + FFN(src)).

use alloc::format;

use super::deformable_attention::{AttnBufs, DeformableAttention, Refs};
use super::layers::{Linear, Norm};
use super::position::PositionPlan;
use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::format::{names, ModelConfig};
use crate::kernels::{add_into, Exec};

#[derive(Debug)]
pub(crate) struct EncoderLayer {
    pub attn: DeformableAttention,
    norm1: Norm,
    linear1: Linear,
    linear2: Linear,
    norm2: Norm,
}

/// Scratch of one encoder layer (S tokens).
pub(crate) struct EncoderBufs<'a> {
    /// [S, d]
    pub query: &'a mut [f32],
    /// [S, d]
    pub tmp: &'a mut [f32],
    /// [rows, ffn]: a block of tokens (at least min(S, FFN_ROWS) rows)
    pub hidden: &'a mut [f32],
    pub attn: AttnBufs<'a>,
}

impl EncoderLayer {
    pub(crate) fn load(st: &mut TensorStore, cfg: &ModelConfig, i: usize) -> Result<Self, LoadError> {
        let p = names::enc_layer(i);
        let d = cfg.d_model;
        Ok(Self {
            attn: DeformableAttention::load(st, &format!("{p}.self_attn"), d, cfg.nheads, cfg.num_levels, cfg.enc_points)?,
            norm1: Norm::load(st, &format!("{p}.norm1"), d)?,
            linear1: Linear::load(st, &format!("{p}.linear1"), cfg.dim_feedforward, d)?,
            linear2: Linear::load(st, &format!("{p}.linear2"), d, cfg.dim_feedforward)?,
            norm2: Norm::load(st, &format!("{p}.norm2"), d)?,
        })
    }

    /// One layer over src [S, d], in place. The residual adds are fused
    /// into the output projection and linear2, ReLU into linear1.
    pub(crate) fn forward(&self, ex: &Exec<'_>, src: &mut [f32], plan: &PositionPlan, bufs: EncoderBufs<'_>) -> Result<(), InferError> {
        let s = plan.valid.len();
        let EncoderBufs { query, tmp, hidden, attn } = bufs;
        let n = src.len();
        let query = query.get_mut(..n).ok_or(InferError::WorkspaceMismatch)?;
        add_into(ex, src, plan.pos.get(..n).ok_or(InferError::WorkspaceMismatch)?, query)?;
        // tmp = src + attn(src + pos); src = LN1(tmp).
        self.attn.forward(ex, query, s, Refs::Points(&plan.enc_ref), src, &plan.shapes, &plan.starts, attn, Some(src), tmp)?;
        self.norm1.layer_norm_into(ex, tmp, src, s)?;
        // tmp = src + FFN(src), as many tokens at a time as the hidden
        // buffer holds (see `FFN_ROWS`); src = LN2(tmp).
        let d = self.linear1.inp;
        let block = (hidden.len() / self.linear1.out.max(1)).max(1);
        let mut r0 = 0;
        while r0 < s {
            let rows = block.min(s - r0);
            let x = src.get(r0 * d..(r0 + rows) * d).ok_or(InferError::WorkspaceMismatch)?;
            let y = tmp.get_mut(r0 * d..(r0 + rows) * d).ok_or(InferError::WorkspaceMismatch)?;
            self.linear1.forward_with(ex, x, rows, hidden, true, None)?;
            self.linear2.forward_with(ex, hidden, rows, y, false, Some(x))?;
            r0 += rows;
        }
        self.norm2.layer_norm_into(ex, tmp, src, s)
    }
}
