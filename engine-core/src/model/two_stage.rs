//! Two-stage "standard" query selection (DINO `gen_encoder_output_proposals`
//! and the top-K that follows): invalid tokens' memory is zeroed, the
//! encoder output head scores every token, and the N_d best (by max-class
//! logit) become the decoder's initial references. Invalid tokens keep
//! their scores (DINO does not mask them) and get +inf box coordinates.

use super::layers::{Linear, Mlp, Norm};
use super::position::PositionPlan;
use super::scratch::scratch;
use super::weights::TensorStore;
use super::{fit, shape_err, Buffers, Taps};
use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::Exec;

#[derive(Debug)]
pub(crate) struct TwoStage<'w> {
    enc_output: Linear<'w>,
    enc_output_norm: Norm<'w>,
    class_embed: Linear<'w>,
    bbox_embed: Mlp<'w>,
}

scratch! {
    /// Scratch of the selection (S tokens): the masked output memory and
    /// the two MLP hidden buffers, all [S, d].
    pub(crate) struct TwoStageScratch { out_mem, h1, h2 }
}

impl TwoStageScratch<usize> {
    pub(crate) fn plan(cfg: &ModelConfig, s: usize) -> Self {
        let n = s * cfg.d_model;
        Self { out_mem: n, h1: n, h2: n }
    }
}

/// The selection's outputs (S tokens), which outlive it.
pub(crate) struct TwoStageBufs<'a> {
    pub class: &'a mut [f32],  // [S, classes]
    pub coord: &'a mut [f32],  // [S, 4]
    pub order: &'a mut [u32],  // [S] token ranking scratch
    pub scores: &'a mut [f32], // [S] max-class logit per token
}

impl<'w> TwoStage<'w> {
    pub(crate) fn load(st: &mut TensorStore<'_, 'w>) -> Result<Self, LoadError> {
        Ok(Self {
            enc_output: Linear::load(st)?,
            enc_output_norm: Norm::load(st)?,
            class_embed: Linear::load(st)?,
            bbox_embed: Mlp::load(st, 3)?,
        })
    }

    /// Score every token and select the top `topk.len()` into `topk` (rank
    /// order, ties broken by the smaller token index) unless `forced` gives
    /// the order (for comparisons with a reference whose near-ties resolved
    /// differently). `tables` are the workspace's proposal validity flags
    /// [S] and proposals [S, 4]. Returns nothing; results live in `bufs`
    /// and `topk`.
    #[allow(clippy::too_many_arguments)] // scratch and outputs are separate borrows of the workspace
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        memory: &[f32],
        tables: (&[u8], &[f32]),
        scratch: TwoStageScratch<&mut [f32]>,
        bufs: TwoStageBufs<'_>,
        topk: &mut [u32],
        forced: Option<&[u32]>,
    ) -> Result<(), InferError> {
        let (valid, proposals) = tables;
        let s = valid.len();
        let d = self.enc_output.inp;
        let TwoStageScratch { out_mem, h1, h2 } = scratch;
        let TwoStageBufs { class, coord, order, scores } = bufs;
        let out_mem = fit!(mut out_mem, ..s * d)?;
        let memory = fit!(memory, ..s * d)?;
        for ((o, m), ok) in out_mem.chunks_exact_mut(d).zip(memory.chunks_exact(d)).zip(valid) {
            if *ok != 0 {
                o.copy_from_slice(m);
            } else {
                o.fill(0.0);
            }
        }
        self.enc_output.forward(ex, out_mem, s, h1)?;
        let h1 = fit!(mut h1, ..s * d)?;
        self.enc_output_norm.layer_norm(ex, h1, s)?;
        self.class_embed.forward(ex, h1, s, class)?;
        self.bbox_embed.forward(ex, h1, s, out_mem, h2, coord)?;
        let coord = fit!(mut coord, ..s * 4)?;
        for (c, p) in coord.iter_mut().zip(fit!(proposals, ..s * 4)?) {
            *c += p;
        }
        let nc = self.class_embed.out;
        let class = fit!(class, ..s * nc)?;
        let scores = fit!(mut scores, ..s)?;
        for (sc, row) in scores.iter_mut().zip(class.chunks_exact(nc)) {
            *sc = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
        let k = topk.len();
        if let Some(f) = forced {
            if f.len() != k {
                return Err(shape_err!("forced ranking (N_d indices)", k, f.len()).into());
            }
            if let Some(&t) = f.iter().find(|&&t| t as usize >= s) {
                return Err(shape_err!("forced ranking index (below S)", s, t as usize).into());
            }
            topk.copy_from_slice(f);
            return Ok(());
        }
        rank(scores, fit!(mut order, ..s)?, topk)
    }
}

impl<'w> TwoStage<'w> {
    /// Select the N_d queries from `ws.memory` (into `ws.topk`) and set up
    /// the decoder's first N_d queries: references from the selected
    /// tokens' boxes, contents from `tgt_embed` (spec section 8:
    /// `enc.output_proposals` .. `enc.refpoints_unsig`).
    pub(crate) fn select(
        &self,
        ex: &Exec<'_>,
        ws: &mut Buffers,
        plan: &PositionPlan,
        tgt_embed: &[f32],
        forced: Option<&[u32]>,
        taps: &mut Taps<'_>,
    ) -> Result<(), InferError> {
        let (s, nd, d, classes) = (plan.tokens, ws.topk.len(), self.enc_output.inp, self.class_embed.out);
        let scratch = ws.plan.two_stage.carve(&mut ws.arena);
        let bufs = TwoStageBufs {
            class: &mut ws.ts_class,
            coord: &mut ws.ts_coord,
            order: &mut ws.ts_order,
            scores: &mut ws.ts_scores,
        };
        let tables = (fit!(ws.valid, ..s)?, &ws.proposals[..]);
        self.forward(ex, &ws.memory, tables, scratch, bufs, &mut ws.topk, forced)?;
        let ref_unsig = fit!(mut ws.ref_unsig, ..nd * 4)?;
        let (coord, scores) = (fit!(ws.ts_coord, ..s * 4)?, fit!(ws.ts_scores, ..s)?);
        for (i, &t) in ws.topk.iter().enumerate() {
            let t = t as usize;
            ws.topk_i64[i] = t as i64;
            ws.topk_scores[i] = scores[t];
            ref_unsig[i * 4..i * 4 + 4].copy_from_slice(&coord[t * 4..t * 4 + 4]);
        }
        fit!(mut ws.tgt, ..nd * d)?.copy_from_slice(fit!(tgt_embed, ..nd * d)?);
        taps.f32("enc.output_proposals", &[s, 4], &ws.proposals);
        taps.f32("enc.outputs_class", &[s, classes], &ws.ts_class);
        taps.f32("enc.outputs_coord_unsig", &[s, 4], &ws.ts_coord);
        taps.i64("enc.topk_indices", &[nd], &ws.topk_i64);
        taps.f32("enc.topk_scores", &[nd], &ws.topk_scores);
        taps.f32("enc.refpoints_unsig", &[nd, 4], ref_unsig);
        Ok(())
    }
}

/// The `topk.len()` best tokens by score into `topk`, best first, ties to
/// the smaller token index (`order` is [S] scratch, S = `scores.len()`).
fn rank(scores: &[f32], order: &mut [u32], topk: &mut [u32]) -> Result<(), InferError> {
    let (s, k) = (scores.len(), topk.len());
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
    let head = fit!(mut order, ..k)?;
    head.sort_unstable_by(cmp);
    topk.copy_from_slice(head);
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn ranking_is_torchs_stable_descending_sort() {
        // torch.sort(scores, descending=True, stable=True).indices[:6]
        // (golden-tests/reference/model_unit_values.py): equal scores keep
        // the smaller token first, -inf ranks last.
        let scores = [0.5, 2.0, -1.0, 2.0, 0.5, 3.0, f32::NEG_INFINITY, 2.0, 0.0, 0.5];
        let (mut order, mut top) = ([0u32; 10], [0u32; 6]);
        super::rank(&scores, &mut order, &mut top).unwrap_or_else(|e| unreachable!("{e}"));
        assert_eq!(top, [5, 1, 3, 7, 0, 4]);
        let mut all = [0u32; 10];
        super::rank(&scores, &mut order, &mut all).unwrap_or_else(|e| unreachable!("{e}"));
        assert_eq!(all, [5, 1, 3, 7, 0, 4, 9, 8, 2, 6]);
    }
}
