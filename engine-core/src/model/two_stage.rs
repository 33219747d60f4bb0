//! Two-stage "standard" query selection (DINO `gen_encoder_output_proposals`
//! and the top-K that follows): invalid tokens' memory is zeroed, the
//! encoder output head scores every token, and the N_d best (by max-class
//! logit) become the decoder's initial references. Invalid tokens keep
//! their scores (DINO does not mask them) and get +inf box coordinates.

use super::layers::{Linear, Mlp, Norm};
use super::position::PositionPlan;
use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::Exec;

#[derive(Debug)]
pub(crate) struct TwoStage {
    enc_output: Linear,
    enc_output_norm: Norm,
    class_embed: Linear,
    bbox_embed: Mlp,
}

/// Outputs and scratch of the selection (S tokens).
pub(crate) struct TwoStageBufs<'a> {
    pub out_mem: &'a mut [f32], // [S, d]
    pub class: &'a mut [f32],   // [S, classes]
    pub coord: &'a mut [f32],   // [S, 4]
    pub h1: &'a mut [f32],      // [S, d]
    pub h2: &'a mut [f32],      // [S, d]
    pub order: &'a mut [u32],   // [S] token ranking scratch
    pub scores: &'a mut [f32],  // [S] max-class logit per token
}

impl TwoStage {
    pub(crate) fn load(st: &mut TensorStore, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let d = cfg.d_model;
        Ok(Self {
            enc_output: Linear::load(st, "transformer.enc_output", d, d)?,
            enc_output_norm: Norm::load(st, "transformer.enc_output_norm", d)?,
            class_embed: Linear::load(st, "transformer.enc_out_class_embed", cfg.num_classes, d)?,
            bbox_embed: Mlp::load(st, "transformer.enc_out_bbox_embed", &[d, d, d, 4])?,
        })
    }

    /// Score every token and select the top `topk.len()` into `topk` (rank
    /// order, ties broken by the smaller token index) unless `forced` gives
    /// the order (for comparisons with a reference whose near-ties resolved
    /// differently). Returns nothing; results live in `bufs` and `topk`.
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        memory: &[f32],
        plan: &PositionPlan,
        bufs: TwoStageBufs<'_>,
        topk: &mut [u32],
        forced: Option<&[u32]>,
    ) -> Result<(), InferError> {
        let s = plan.valid.len();
        let d = self.enc_output.inp;
        let TwoStageBufs { out_mem, class, coord, h1, h2, order, scores } = bufs;
        let out_mem = out_mem.get_mut(..s * d).ok_or(InferError::WorkspaceMismatch)?;
        let memory = memory.get(..s * d).ok_or(InferError::WorkspaceMismatch)?;
        for ((o, m), ok) in out_mem.chunks_exact_mut(d).zip(memory.chunks_exact(d)).zip(&plan.valid) {
            if *ok {
                o.copy_from_slice(m);
            } else {
                o.fill(0.0);
            }
        }
        self.enc_output.forward(ex, out_mem, s, h1)?;
        let h1 = h1.get_mut(..s * d).ok_or(InferError::WorkspaceMismatch)?;
        self.enc_output_norm.layer_norm(ex, h1, s)?;
        self.class_embed.forward(ex, h1, s, class)?;
        self.bbox_embed.forward(ex, h1, s, out_mem, h2, coord)?;
        let coord = coord.get_mut(..s * 4).ok_or(InferError::WorkspaceMismatch)?;
        for (c, p) in coord.iter_mut().zip(&plan.proposals) {
            *c += p;
        }
        let nc = self.class_embed.out;
        let class = class.get(..s * nc).ok_or(InferError::WorkspaceMismatch)?;
        let scores = scores.get_mut(..s).ok_or(InferError::WorkspaceMismatch)?;
        for (sc, row) in scores.iter_mut().zip(class.chunks_exact(nc)) {
            *sc = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
        let k = topk.len();
        if let Some(f) = forced {
            if f.len() != k || f.iter().any(|&t| t as usize >= s) {
                return Err(InferError::WorkspaceMismatch);
            }
            topk.copy_from_slice(f);
            return Ok(());
        }
        let order = order.get_mut(..s).ok_or(InferError::WorkspaceMismatch)?;
        for (i, o) in order.iter_mut().enumerate() {
            *o = i as u32;
        }
        let cmp = |a: &u32, b: &u32| {
            let (sa, sb) = (scores[*a as usize], scores[*b as usize]);
            sb.total_cmp(&sa).then(a.cmp(b))
        };
        if k < s {
            order.select_nth_unstable_by(k, cmp);
        }
        let head = order.get_mut(..k).ok_or(InferError::WorkspaceMismatch)?;
        head.sort_unstable_by(cmp);
        topk.copy_from_slice(head);
        Ok(())
    }
}
