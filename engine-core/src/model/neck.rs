//! The neck between the backbone and the encoder: DINO's input projections
//! (1x1 conv + GroupNorm per backbone level, 3x3 stride-2 conv + GroupNorm
//! for each extra level), then, when present, the priority head on the
//! unmodulated level 0 (spec section 2) and RPFM on every level (section 3),
//! and the flattening of the levels into the encoder's `[S, d]` tokens.

use super::layers::{Conv, Norm};
use super::position::PositionPlan;
use super::priority_head::{PriorityBufs, PriorityHead};
use super::resnet::ResNetPlan;
use super::rpfm::Rpfm;
use super::weights::TensorStore;
use super::{fit, Buffers, Taps};
use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::{Exec, KernelError};
use crate::mem::Mem;

const SRCS: [&str; 6] = ["srcs.0", "srcs.1", "srcs.2", "srcs.3", "srcs.4", "srcs.5"];
const RPFM: [&str; 6] = ["rpfm.0", "rpfm.1", "rpfm.2", "rpfm.3", "rpfm.4", "rpfm.5"];

/// Tokens per task of [`flatten_tokens`]: a 64 x 256 block of the output
/// (64 KB) stays in L1/L2 while each channel's 64 values are read in one run.
const FLATTEN_TOKENS: usize = 64;

/// `input_proj.{l}`: the convolution and its GroupNorm.
#[derive(Debug)]
struct InputProj<'w> {
    conv: Conv<'w>,
    gn: Norm<'w>,
}

/// Projections, priority head and RPFM.
#[derive(Debug)]
pub(crate) struct Neck<'w> {
    input_proj: heapless::Vec<InputProj<'w>, { crate::format::limits::MAX_LEVELS }>,
    pub(crate) priority: Option<PriorityHead<'w>>,
    rpfm: Option<Rpfm<'w>>,
    groups: usize,
}

impl<'w> Neck<'w> {
    pub(crate) fn load(
        st: &mut TensorStore<'_, 'w>,
        cfg: &ModelConfig,
        shapes: &[(usize, usize)],
    ) -> Result<Self, LoadError> {
        // 1x1 for the backbone levels, 3x3 stride 2 for the extra ones.
        let mut input_proj = heapless::Vec::new();
        for l in 0..cfg.num_levels {
            let conv = if l < 3 { Conv::load(st, 1, 0)? } else { Conv::load(st, 2, 1)? };
            let p = InputProj { conv, gn: Norm::load(st)? };
            input_proj.push(p).map_err(|_| LoadError::Limit {
                what: "feature levels",
                value: cfg.num_levels,
                limit: crate::format::limits::MAX_LEVELS,
            })?;
        }
        let priority = if cfg.modules.priority_head { Some(PriorityHead::load(st, cfg)?) } else { None };
        let rpfm = if cfg.modules.rpfm { Some(Rpfm::load(st, cfg, shapes)?) } else { None };
        Ok(Self { input_proj, priority, rpfm, groups: cfg.gn_groups })
    }

    /// Bytes of the priority head's Winograd filters.
    pub(crate) fn winograd_bytes(&self) -> usize {
        self.priority.as_ref().map_or(0, |p| p.winograd_bytes())
    }

    /// `ws.feats` -> `ws.srcs` (projected, then modulated), `ws.prio_map`
    /// and the tokens `ws.memory`.
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        ws: &mut Buffers,
        cfg: &ModelConfig,
        backbone: &ResNetPlan,
        plan: &PositionPlan,
        taps: &mut Taps<'_>,
    ) -> Result<(), InferError> {
        let d = cfg.d_model;
        // Projection l reads layer2/3/4 for the first three levels, layer4
        // for the first extra level and the previous level after it.
        let outs = backbone.outs;
        for (l, ip) in self.input_proj.iter().enumerate() {
            let (done, rest) = ws.srcs.split_at_mut(l);
            let (dst, prev) = (rest.first_mut(), done.last());
            let (input, (h, w)): (&[f32], _) = match (ws.feats.get(l), outs.get(l), prev) {
                (Some(f), Some(&(_, h, w)), _) => (f, (h, w)),
                (None, None, _) if l == outs.len() => (&ws.feats[2], (outs[2].1, outs[2].2)),
                (_, _, Some(p)) => (p, plan.shapes[l - 1]),
                _ => return Err(levels_error(l, ws.srcs.len()).into()),
            };
            let dst = dst.ok_or(levels_error(l, l))?;
            let (oh, ow) = ip.conv.forward(ex, input, h, w, dst, false, None)?;
            ip.gn.group_norm(ex, dst, oh * ow, self.groups)?;
        }
        for (l, &(h, w)) in plan.shapes.iter().enumerate() {
            taps.f32(SRCS[l], &[d, h, w], &ws.srcs[l]);
        }

        // The priority head reads the unmodulated level 0; RPFM then
        // modulates every level with P (whatever the PAQI gate decides).
        let [hp, wp] = cfg.priority_grid;
        if let Some(ph) = &self.priority {
            let (h0, w0) = plan.shapes[0];
            let wino = ws.plan.backbone.carve(&mut ws.arena).wino;
            let bufs = PriorityBufs { hidden: &mut ws.prio_hidden, logits0: &mut ws.prio_logits0, wino };
            ph.forward(ex, &ws.srcs[0], h0, w0, bufs, &mut ws.prio_logits, &mut ws.prio_map)?;
            taps.f32("priority.logits", &[hp, wp], &ws.prio_logits);
            taps.f32("priority.map", &[hp, wp], &ws.prio_map);
        }
        if let Some(rp) = &self.rpfm {
            for (l, &(h, w)) in plan.shapes.iter().enumerate() {
                rp.apply(ex, l, &ws.prio_map, &mut ws.srcs[l], (h, w), &mut ws.rpfm_pl)?;
                taps.f32(RPFM[l], &[d, h, w], &ws.srcs[l]);
            }
        }
        flatten_tokens(ex, &ws.srcs, &plan.shapes, &plan.starts, d, &mut ws.memory)
    }
}

fn levels_error(l: usize, got: usize) -> KernelError {
    KernelError::Shape { kernel: module_path!(), what: "projected feature levels", expected: l + 1, got }
}

/// `memory[starts[l] + t][c] = srcs[l][c][t]`: the levels' `[d, h*w]` maps
/// as one `[S, d]` token matrix, in blocks of tokens on the host's threads
/// (a pure copy: the split changes nothing).
fn flatten_tokens(
    ex: &Exec<'_>,
    srcs: &[Mem<'_, f32>],
    shapes: &[(usize, usize)],
    starts: &[usize],
    d: usize,
    memory: &mut [f32],
) -> Result<(), InferError> {
    let s: usize = shapes.iter().map(|&(h, w)| h * w).sum();
    let memory = fit!(mut memory, ..s * d)?;
    if srcs.len() < shapes.len() || starts.len() < shapes.len() {
        return Err(levels_error(shapes.len().saturating_sub(1), srcs.len().min(starts.len())).into());
    }
    for (src, &(h, w)) in srcs.iter().zip(shapes) {
        if src.len() < d * h * w {
            let what = "projected feature level";
            return Err(KernelError::Shape { kernel: module_path!(), what, expected: d * h * w, got: src.len() }.into());
        }
    }
    if d == 0 {
        return Ok(());
    }
    ex.for_chunks(memory, FLATTEN_TOKENS * d, &|i, part| {
        let (t0, t1) = (i * FLATTEN_TOKENS, i * FLATTEN_TOKENS + part.len() / d);
        for (l, &(h, w)) in shapes.iter().enumerate() {
            let (hw, start) = (h * w, starts[l]);
            // The part of this level inside the block.
            let (a, b) = (t0.max(start), t1.min(start + hw));
            if a >= b {
                continue;
            }
            for (c, plane) in srcs[l][..d * hw].chunks_exact(hw).enumerate() {
                for (t, &v) in (a..b).zip(&plane[a - start..b - start]) {
                    part[(t - t0) * d + c] = v;
                }
            }
        }
    });
    Ok(())
}
