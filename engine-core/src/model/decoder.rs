//! DINO deformable decoder with iterative box refinement.
//!
//! Per layer (module_seq sa, ca, ffn, each post-norm):
//!   query_pos = ref_point_head(sine_embed(ref))            (4-d sine, 2d wide)
//!   tgt = LN2(tgt + MHA(q = k = tgt + query_pos, v = tgt))  (unmasked)
//!   tgt = LN1(tgt + MSDeformAttn(tgt + query_pos, ref box, memory))
//!   tgt = LN3(tgt + FFN(tgt))
//!   ref' = sigmoid(bbox_head(tgt) + inverse_sigmoid(ref))   (un-normed tgt)
//!   hs   = LN_dec(tgt)
//! The final heads read the normed hs with the reference *before* the last
//! layer (DINO's `outputs_coord_list`), which differs from ref' above.

use super::deformable_attention::{AttnBufs, DeformableAttention, Refs};
use super::encoder::attention_plan;
use super::layers::{Linear, Mlp, Norm};
use super::position::PositionPlan;
use super::scratch::scratch;
use super::weights::TensorStore;
use super::StageTimer;
use super::{fit, Buffers, Taps};
use crate::error::{InferError, LoadError};
use crate::format::{limits, ModelConfig};
use crate::kernels::{add_into, attention, softmax, Exec, KernelError, Strided};

/// DINO's inverse_sigmoid: log(max(x, eps) / max(1 - x, eps)), x in [0, 1].
pub(crate) fn inverse_sigmoid(x: f32) -> f32 {
    const EPS: f32 = 1e-3;
    let x = x.clamp(0.0, 1.0);
    libm::logf(x.max(EPS) / (1.0 - x).max(EPS))
}

#[derive(Debug)]
pub(crate) struct DecoderLayer<'w> {
    cross_attn: DeformableAttention<'w>,
    norm1: Norm<'w>,
    /// W_q and W_k of in_proj as one linear (both read tgt + query_pos):
    /// output columns 0..d = q, d..2d = k.
    qk_proj: Linear<'w>,
    /// W_v of in_proj (reads tgt).
    v_proj: Linear<'w>,
    out_proj: Linear<'w>,
    norm2: Norm<'w>,
    linear1: Linear<'w>,
    linear2: Linear<'w>,
    norm3: Norm<'w>,
}

/// Decoder weights.
#[derive(Debug)]
pub(crate) struct Decoder<'w> {
    pub layers: heapless::Vec<DecoderLayer<'w>, { limits::MAX_LAYERS }>,
    pub norm: Norm<'w>,
    pub ref_point_head: Mlp<'w>,
    /// One per layer, or one shared by all.
    pub bbox_heads: heapless::Vec<Mlp<'w>, { limits::MAX_LAYERS }>,
    pub class_head: Linear<'w>,
    heads: usize,
    d: usize,
}

scratch! {
    /// Scratch of one decoder layer (N = N_q queries, S = tokens): the
    /// cross-attention's value, projection and sampled buffers (sized as
    /// the encoder's, see [`attention_plan`]), then sine [N, 2d], qpos,
    /// qk_in [N, d], qk [N, 2d] (q | k), v [N, d], scores [N, N], attn_out,
    /// tmp [N, d], hidden [N, max(ffn, d)], hidden2 [N, d], delta [N, 4]
    /// and every head's k^T and v in GEMM panels.
    pub(crate) struct DecoderScratch {
        value, proj, sampled, sine, qpos, qk_in, qk, v, scores, attn_out, tmp, hidden, hidden2, delta, panels,
    }
}

impl DecoderScratch<usize> {
    pub(crate) fn plan(cfg: &ModelConfig, s: usize, nq: usize) -> Self {
        let d = cfg.d_model;
        let [value, proj, sampled] = attention_plan(cfg, s, nq);
        let hd = d / cfg.nheads.max(1);
        Self {
            value,
            proj,
            sampled,
            sine: nq * 2 * d,
            qpos: nq * d,
            qk_in: nq * d,
            qk: nq * 2 * d,
            v: nq * d,
            scores: nq * nq,
            attn_out: nq * d,
            tmp: nq * d,
            hidden: nq * cfg.dim_feedforward.max(d),
            hidden2: nq * d,
            delta: nq * 4,
            panels: crate::kernels::attention_panels_len(nq, cfg.nheads, hd).unwrap_or(0),
        }
    }
}

impl<'w> Decoder<'w> {
    pub(crate) fn load(st: &mut TensorStore<'_, 'w>, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let d = cfg.d_model;
        let too_many = || LoadError::Limit { what: "decoder layers", value: cfg.dec_layers, limit: limits::MAX_LAYERS };
        let mut layers = heapless::Vec::new();
        for _ in 0..cfg.dec_layers {
            let cross_attn = DeformableAttention::load(st, cfg.nheads, cfg.num_levels, cfg.dec_points)?;
            let norm1 = Norm::load(st)?;
            // in_proj [3d, d] (q | k | v rows): q and k as one linear (both
            // read tgt + query_pos), v apart (reads tgt); the table's split.
            let [qk, v] = st.split_linear()?;
            if qk.out != 2 * d || v.out != d || qk.inp != d || v.inp != d {
                return Err(LoadError::Config { what: "in_proj does not split into [2d, d] and [d, d]" });
            }
            let layer = DecoderLayer {
                cross_attn,
                norm1,
                qk_proj: Linear::of(qk),
                v_proj: Linear::of(v),
                out_proj: Linear::load(st)?,
                norm2: Norm::load(st)?,
                linear1: Linear::load(st)?,
                linear2: Linear::load(st)?,
                norm3: Norm::load(st)?,
            };
            layers.push(layer).map_err(|_| too_many())?;
        }
        let norm = Norm::load(st)?;
        let ref_point_head = Mlp::load(st, 2)?;
        let n_heads = if cfg.shared_heads { 1 } else { cfg.dec_layers };
        let mut bbox_heads = heapless::Vec::new();
        for _ in 0..n_heads {
            bbox_heads.push(Mlp::load(st, 3)?).map_err(|_| too_many())?;
        }
        let class_head = Linear::load(st)?;
        Ok(Self { layers, norm, ref_point_head, bbox_heads, class_head, heads: cfg.nheads, d })
    }

    /// Box head of layer `i` (the shared one, or layer i's: the loader
    /// builds one or `dec_layers`).
    pub(crate) fn bbox_head(&self, i: usize) -> Result<&Mlp<'w>, KernelError> {
        let at = if self.bbox_heads.len() == 1 { 0 } else { i };
        self.bbox_heads.get(at).ok_or(KernelError::Shape {
            kernel: module_path!(),
            what: "box heads (one shared, or one per layer)",
            expected: i + 1,
            got: self.bbox_heads.len(),
        })
    }

    /// One decoder layer. `tgt` [N, d] in place; `refs` [N, 4] sigmoid-space
    /// reference boxes of this layer; writes the new references into
    /// `new_refs` [N, 4] and the normed output into `hs` [N, d].
    #[allow(clippy::too_many_arguments)] // the decoder's state is exactly these arrays
    pub(crate) fn layer(
        &self,
        ex: &Exec<'_>,
        i: usize,
        tgt: &mut [f32],
        n: usize,
        refs: &[f32],
        memory: &[f32],
        shapes: &[(usize, usize)],
        starts: &[usize],
        dim_t: &[f32],
        scratch: DecoderScratch<&mut [f32]>,
        timer: Option<&dyn StageTimer>,
        new_refs: &mut [f32],
        hs: &mut [f32],
    ) -> Result<(), InferError> {
        let layer = self.layers.get(i).ok_or(KernelError::Shape {
            kernel: module_path!(),
            what: "decoder layers",
            expected: i + 1,
            got: self.layers.len(),
        })?;
        let d = self.d;
        let nd = n * d;
        let DecoderScratch {
            value,
            proj,
            sampled,
            sine,
            qpos,
            qk_in,
            qk,
            v,
            scores,
            attn_out,
            tmp,
            hidden,
            hidden2,
            delta,
            panels,
        } = scratch;
        let attn = AttnBufs { value, proj, sampled, timer };
        let tgt = fit!(mut tgt, ..nd)?;
        let refs = fit!(refs, ..n * 4)?;

        // Conditional query position from the 4-d sine embedding.
        let sine = fit!(mut sine, ..n * 2 * d)?;
        // Per-row sines and cosines, rows split over threads.
        const ROWS: usize = 32;
        ex.for_chunks(sine, ROWS * 2 * d, &|i, part| {
            let r0 = i * ROWS;
            let rows = part.len() / (2 * d).max(1);
            super::position::sine_embed_boxes(refs.get(r0 * 4..(r0 + rows) * 4).unwrap_or(&[]), dim_t, part);
        });
        self.ref_point_head.forward(ex, sine, n, hidden, hidden2, qpos)?;
        let qpos = fit!(qpos, ..nd)?;

        // Self-attention: q = k = tgt + query_pos, v = tgt.
        let qk_in = fit!(mut qk_in, ..nd)?;
        add_into(ex, tgt, qpos, qk_in)?;
        let qk = fit!(mut qk, ..2 * nd)?;
        let v = fit!(mut v, ..nd)?;
        layer.qk_proj.forward(ex, qk_in, n, qk)?;
        layer.v_proj.forward(ex, tgt, n, v)?;
        let hd = d / self.heads;
        let scale = 1.0 / libm::sqrtf(hd as f32);
        for row in qk.chunks_exact_mut(2 * d) {
            for x in &mut row[..d] {
                *x *= scale; // torch scales q before q k^T
            }
        }
        let scores = fit!(mut scores, ..n * n)?;
        let attn_out = fit!(mut attn_out, ..nd)?;
        // attn_out[:, head h] = softmax(q_h k_h^T) v_h for every head, q and
        // k read in place from the q | k rows (see `kernels::attention`).
        let (q, k) = (Strided { data: qk, ld: 2 * d }, Strided { data: qk.get(d..).unwrap_or(&[]), ld: 2 * d });
        attention(ex, n, self.heads, hd, q, k, Strided { data: v, ld: d }, panels, scores, attn_out, d)?;
        layer.out_proj.forward_with(ex, attn_out, n, tmp, false, Some(tgt))?;
        layer.norm2.layer_norm_into(ex, tmp, tgt, n)?;

        // Deformable cross-attention over the memory, reference boxes.
        add_into(ex, tgt, qpos, qk_in)?;
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        let memory = fit!(memory, ..s * d)?;
        layer.cross_attn.forward(ex, qk_in, n, Refs::Boxes(refs), memory, shapes, starts, attn, Some(tgt), tmp)?;
        layer.norm1.layer_norm_into(ex, tmp, tgt, n)?;

        // FFN.
        layer.linear1.forward_with(ex, tgt, n, hidden, true, None)?;
        layer.linear2.forward_with(ex, hidden, n, tmp, false, Some(tgt))?;
        layer.norm3.layer_norm_into(ex, tmp, tgt, n)?;

        // Iterative refinement from the un-normed output.
        let head = self.bbox_head(i)?;
        head.forward(ex, tgt, n, hidden, hidden2, delta)?;
        let new_refs = fit!(mut new_refs, ..n * 4)?;
        for ((o, &dl), &r) in new_refs.iter_mut().zip(delta.iter()).zip(refs) {
            *o = softmax::sigmoid(dl + inverse_sigmoid(r));
        }
        let hs = fit!(mut hs, ..nd)?;
        hs.copy_from_slice(tgt);
        self.norm.layer_norm(ex, hs, n)
    }
}

impl<'w> Decoder<'w> {
    /// Every layer over the `nq` queries in `ws.tgt` with the initial
    /// references `ws.ref_unsig`, then the final heads (spec section 8:
    /// `dec.hs`, `dec.references`, `pred_logits`, `pred_boxes`).
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        ws: &mut Buffers,
        plan: &PositionPlan,
        nq: usize,
        timer: Option<&dyn StageTimer>,
        taps: &mut Taps<'_>,
    ) -> Result<(), InferError> {
        let (d, layers, classes) = (self.d, self.layers.len(), self.class_head.out);
        let (nq4, nqd) = (nq * 4, nq * d);
        let refs = fit!(mut ws.refs, ..(layers + 1) * nq4)?;
        for (o, &u) in refs.iter_mut().zip(fit!(ws.ref_unsig, ..nq4)?) {
            *o = softmax::sigmoid(u);
        }
        for i in 0..layers {
            let (before, after) = refs.split_at_mut((i + 1) * nq4);
            let (refs_i, new_refs) = (&before[i * nq4..], &mut after[..nq4]);
            let scratch = ws.plan.decoder.carve(&mut ws.arena);
            let hs = fit!(mut ws.hs, i * nqd..(i + 1) * nqd)?;
            let (shapes, starts) = (&plan.shapes, &plan.starts);
            self.layer(
                ex,
                i,
                &mut ws.tgt,
                nq,
                refs_i,
                &ws.memory,
                shapes,
                starts,
                &ws.dec_dim_t,
                scratch,
                timer,
                new_refs,
                hs,
            )?;
        }
        taps.f32("dec.hs", &[layers, nq, d], fit!(ws.hs, ..layers * nqd)?);
        taps.f32("dec.references", &[layers + 1, nq, 4], refs);

        // Heads on the last normed hs, with the reference before the last
        // layer (DINO's `outputs_coord_list`).
        let last = layers - 1;
        let hs_last = fit!(ws.hs, last * nqd..layers * nqd)?;
        self.class_head.forward(ex, hs_last, nq, &mut ws.pred_logits)?;
        let DecoderScratch { hidden, hidden2, delta, .. } = ws.plan.decoder.carve(&mut ws.arena);
        self.bbox_head(last)?.forward(ex, hs_last, nq, hidden, hidden2, delta)?;
        let ref_last = fit!(refs, last * nq4..layers * nq4)?;
        for ((o, &dl), &r) in fit!(mut ws.pred_boxes, ..nq4)?.iter_mut().zip(delta.iter()).zip(ref_last) {
            *o = softmax::sigmoid(dl + inverse_sigmoid(r));
        }
        taps.f32("pred_logits", &[nq, classes], fit!(ws.pred_logits, ..nq * classes)?);
        taps.f32("pred_boxes", &[nq, 4], fit!(ws.pred_boxes, ..nq4)?);
        Ok(())
    }
}
