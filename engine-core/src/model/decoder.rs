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

use alloc::format;
use alloc::vec::Vec;

use super::deformable_attention::{AttnBufs, DeformableAttention, Refs};
use super::layers::{Linear, Mlp, Norm};
use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::format::{names, ModelConfig};
use crate::kernels::{activation, gemm, softmax};

/// DINO's inverse_sigmoid: log(max(x, eps) / max(1 - x, eps)), x in [0, 1].
pub(crate) fn inverse_sigmoid(x: f32) -> f32 {
    const EPS: f32 = 1e-3;
    let x = x.clamp(0.0, 1.0);
    libm::logf(x.max(EPS) / (1.0 - x).max(EPS))
}

#[derive(Debug)]
pub(crate) struct DecoderLayer {
    cross_attn: DeformableAttention,
    norm1: Norm,
    /// in_proj [3d, d]: rows 0..d = W_q, d..2d = W_k, 2d..3d = W_v.
    in_proj_w: Vec<f32>,
    in_proj_b: Vec<f32>,
    out_proj: Linear,
    norm2: Norm,
    linear1: Linear,
    linear2: Linear,
    norm3: Norm,
}

/// Decoder weights.
#[derive(Debug)]
pub(crate) struct Decoder {
    pub layers: Vec<DecoderLayer>,
    pub norm: Norm,
    pub ref_point_head: Mlp,
    /// One per layer, or one shared by all.
    pub bbox_heads: Vec<Mlp>,
    pub class_head: Linear,
    heads: usize,
    d: usize,
}

/// Scratch for the decoder (N = max queries, S = tokens).
pub(crate) struct DecoderBufs<'a> {
    pub sine: &'a mut [f32],     // [N, 2d]
    pub qpos: &'a mut [f32],     // [N, d]
    pub qk_in: &'a mut [f32],    // [N, d]
    pub q: &'a mut [f32],        // [N, d]
    pub k: &'a mut [f32],        // [N, d]
    pub v: &'a mut [f32],        // [N, d]
    pub head_q: &'a mut [f32],   // [N, hd]
    pub head_k: &'a mut [f32],   // [N, hd]
    pub head_v: &'a mut [f32],   // [N, hd]
    pub head_o: &'a mut [f32],   // [N, hd]
    pub scores: &'a mut [f32],   // [N, N]
    pub attn_out: &'a mut [f32], // [N, d]
    pub tmp: &'a mut [f32],      // [N, d]
    pub hidden: &'a mut [f32],   // [N, max(ffn, d)]
    pub hidden2: &'a mut [f32],  // [N, d]
    pub delta: &'a mut [f32],    // [N, 4]
    pub attn: AttnBufs<'a>,
}

impl Decoder {
    pub(crate) fn load(st: &mut TensorStore, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let d = cfg.d_model;
        let mut layers = Vec::new();
        for i in 0..cfg.dec_layers {
            let p = names::dec_layer(i);
            layers.push(DecoderLayer {
                cross_attn: DeformableAttention::load(st, &format!("{p}.cross_attn"), d, cfg.nheads, cfg.num_levels, cfg.dec_points)?,
                norm1: Norm::load(st, &format!("{p}.norm1"), d)?,
                in_proj_w: st.take(&format!("{p}.self_attn.in_proj_weight"), &[3 * d, d])?,
                in_proj_b: st.take(&format!("{p}.self_attn.in_proj_bias"), &[3 * d])?,
                out_proj: Linear::load(st, &format!("{p}.self_attn.out_proj"), d, d)?,
                norm2: Norm::load(st, &format!("{p}.norm2"), d)?,
                linear1: Linear::load(st, &format!("{p}.linear1"), cfg.dim_feedforward, d)?,
                linear2: Linear::load(st, &format!("{p}.linear2"), d, cfg.dim_feedforward)?,
                norm3: Norm::load(st, &format!("{p}.norm3"), d)?,
            });
        }
        let norm = Norm::load(st, "transformer.decoder.norm", d)?;
        let ref_point_head = Mlp::load(st, "transformer.decoder.ref_point_head", &[2 * d, d, d])?;
        let n_heads = if cfg.shared_heads { 1 } else { cfg.dec_layers };
        let mut bbox_heads = Vec::new();
        for i in 0..n_heads {
            bbox_heads.push(Mlp::load(st, &names::bbox_head(i, cfg.shared_heads), &[d, d, d, 4])?);
        }
        let class_head = Linear::load(st, &names::class_head(cfg.dec_layers, cfg.shared_heads), cfg.num_classes, d)?;
        Ok(Self { layers, norm, ref_point_head, bbox_heads, class_head, heads: cfg.nheads, d })
    }

    /// Box head of layer `i`.
    pub(crate) fn bbox_head(&self, i: usize) -> Option<&Mlp> {
        if self.bbox_heads.len() == 1 {
            self.bbox_heads.first()
        } else {
            self.bbox_heads.get(i)
        }
    }

    /// One decoder layer. `tgt` [N, d] in place; `refs` [N, 4] sigmoid-space
    /// reference boxes of this layer; writes the new references into
    /// `new_refs` [N, 4] and the normed output into `hs` [N, d].
    #[allow(clippy::too_many_arguments)] // the decoder's state is exactly these arrays
    pub(crate) fn layer(
        &self,
        i: usize,
        tgt: &mut [f32],
        n: usize,
        refs: &[f32],
        memory: &[f32],
        shapes: &[(usize, usize)],
        starts: &[usize],
        dim_t: &[f32],
        bufs: DecoderBufs<'_>,
        new_refs: &mut [f32],
        hs: &mut [f32],
    ) -> Result<(), InferError> {
        let layer = self.layers.get(i).ok_or(InferError::WorkspaceMismatch)?;
        let d = self.d;
        let nd = n * d;
        let DecoderBufs {
            sine,
            qpos,
            qk_in,
            q,
            k,
            v,
            head_q,
            head_k,
            head_v,
            head_o,
            scores,
            attn_out,
            tmp,
            hidden,
            hidden2,
            delta,
            attn,
        } = bufs;
        let tgt = tgt.get_mut(..nd).ok_or(InferError::WorkspaceMismatch)?;
        let refs = refs.get(..n * 4).ok_or(InferError::WorkspaceMismatch)?;

        // Conditional query position from the 4-d sine embedding.
        let sine = sine.get_mut(..n * 2 * d).ok_or(InferError::WorkspaceMismatch)?;
        super::position::sine_embed_boxes(refs, dim_t, sine);
        self.ref_point_head.forward(sine, n, hidden, hidden2, qpos)?;
        let qpos = qpos.get(..nd).ok_or(InferError::WorkspaceMismatch)?;

        // Self-attention: q = k = tgt + query_pos, v = tgt.
        let qk_in = qk_in.get_mut(..nd).ok_or(InferError::WorkspaceMismatch)?;
        for ((o, t), p) in qk_in.iter_mut().zip(tgt.iter()).zip(qpos) {
            *o = t + p;
        }
        let w = &layer.in_proj_w;
        let b = &layer.in_proj_b;
        let dd = d * d;
        let (q, k, v) = (
            q.get_mut(..nd).ok_or(InferError::WorkspaceMismatch)?,
            k.get_mut(..nd).ok_or(InferError::WorkspaceMismatch)?,
            v.get_mut(..nd).ok_or(InferError::WorkspaceMismatch)?,
        );
        gemm::gemm_nt(n, d, d, qk_in, &w[..dd], Some(&b[..d]), q)?;
        gemm::gemm_nt(n, d, d, qk_in, &w[dd..2 * dd], Some(&b[d..2 * d]), k)?;
        gemm::gemm_nt(n, d, d, tgt, &w[2 * dd..], Some(&b[2 * d..]), v)?;
        let hd = d / self.heads;
        let scale = 1.0 / libm::sqrtf(hd as f32);
        let nh = n * hd;
        let (head_q, head_k, head_v, head_o) = (
            head_q.get_mut(..nh).ok_or(InferError::WorkspaceMismatch)?,
            head_k.get_mut(..nh).ok_or(InferError::WorkspaceMismatch)?,
            head_v.get_mut(..nh).ok_or(InferError::WorkspaceMismatch)?,
            head_o.get_mut(..nh).ok_or(InferError::WorkspaceMismatch)?,
        );
        let scores = scores.get_mut(..n * n).ok_or(InferError::WorkspaceMismatch)?;
        let attn_out = attn_out.get_mut(..nd).ok_or(InferError::WorkspaceMismatch)?;
        for h in 0..self.heads {
            for r in 0..n {
                let src = r * d + h * hd..r * d + (h + 1) * hd;
                let dst = r * hd..(r + 1) * hd;
                for (o, x) in head_q[dst.clone()].iter_mut().zip(&q[src.clone()]) {
                    *o = x * scale; // torch scales q before q k^T
                }
                head_k[dst.clone()].copy_from_slice(&k[src.clone()]);
                head_v[dst].copy_from_slice(&v[src]);
            }
            gemm::gemm_nt(n, n, hd, head_q, head_k, None, scores)?;
            softmax::softmax_rows(scores, n, n)?;
            gemm::gemm_nn(n, hd, n, scores, head_v, None, head_o)?;
            for r in 0..n {
                attn_out[r * d + h * hd..r * d + (h + 1) * hd].copy_from_slice(&head_o[r * hd..(r + 1) * hd]);
            }
        }
        layer.out_proj.forward(attn_out, n, tmp)?;
        activation::add_inplace(tgt, tmp.get(..nd).ok_or(InferError::WorkspaceMismatch)?)?;
        layer.norm2.layer_norm(tgt, n)?;

        // Deformable cross-attention over the memory, reference boxes.
        for ((o, t), p) in qk_in.iter_mut().zip(tgt.iter()).zip(qpos) {
            *o = t + p;
        }
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        let memory = memory.get(..s * d).ok_or(InferError::WorkspaceMismatch)?;
        layer.cross_attn.forward(qk_in, n, Refs::Boxes(refs), memory, shapes, starts, attn, tmp)?;
        activation::add_inplace(tgt, tmp.get(..nd).ok_or(InferError::WorkspaceMismatch)?)?;
        layer.norm1.layer_norm(tgt, n)?;

        // FFN.
        layer.linear1.forward(tgt, n, hidden)?;
        activation::relu_inplace(hidden.get_mut(..n * layer.linear1.out).ok_or(InferError::WorkspaceMismatch)?);
        layer.linear2.forward(hidden, n, tmp)?;
        activation::add_inplace(tgt, tmp.get(..nd).ok_or(InferError::WorkspaceMismatch)?)?;
        layer.norm3.layer_norm(tgt, n)?;

        // Iterative refinement from the un-normed output.
        let head = self.bbox_head(i).ok_or(InferError::WorkspaceMismatch)?;
        head.forward(tgt, n, hidden, hidden2, delta)?;
        let new_refs = new_refs.get_mut(..n * 4).ok_or(InferError::WorkspaceMismatch)?;
        for ((o, &dl), &r) in new_refs.iter_mut().zip(delta.iter()).zip(refs) {
            *o = softmax::sigmoid(dl + inverse_sigmoid(r));
        }
        let hs = hs.get_mut(..nd).ok_or(InferError::WorkspaceMismatch)?;
        hs.copy_from_slice(tgt);
        self.norm.layer_norm(hs, n)
    }
}
