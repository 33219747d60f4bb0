//! Every activation buffer of one model, planned from its configuration at
//! load and allocated once (spec section 6): inference writes only here.
//!
//! Buffers that carry a value from one stage to a later one have their own
//! field; each stage's temporaries are a named scratch struct (see
//! [`super::scratch`]) carved in turn from one shared arena.

use alloc::vec;
use alloc::vec::Vec;

use super::decoder::DecoderScratch;
use super::encoder::EncoderScratch;
use super::paqi::{GateStats, Peak};
use super::postprocess::Detection;
use super::preprocess::Tap;
use super::resnet::ResNetScratch;
use super::two_stage::TwoStageScratch;
use super::{layers, Model};
use crate::format::ModelConfig;
use crate::kernels::Scratch;

/// Fewest rows of the encoder FFN computed at once. Its hidden activations
/// (`rows x dim_feedforward`) are the largest encoder buffer; the planner
/// gives it as many rows (a multiple of the GEMM's 72-row block) as fit
/// beside the other encoder buffers in the arena the other stages need
/// anyway, and at least this many. Any split gives the same bits (the GEMM's
/// results do not depend on its row blocking).
pub(crate) const FFN_ROWS: usize = 576;

/// The scratch of each stage, carved in turn from the arena: the arena is
/// as large as the largest stage, not their sum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ArenaPlan {
    pub backbone: ResNetScratch<usize>,
    pub encoder: EncoderScratch<usize>,
    pub two_stage: TwoStageScratch<usize>,
    pub decoder: DecoderScratch<usize>,
}

impl ArenaPlan {
    fn new(model: &Model) -> Self {
        let cfg = &model.cfg;
        let (s, nq) = (model.plan.valid.len(), cfg.max_queries());
        let wino = if model.has_winograd() { layers::WINOGRAD_SCRATCH_FLOATS } else { 0 };
        let mut plan = Self {
            backbone: model.backbone_plan.scratch(wino),
            encoder: EncoderScratch::plan(cfg, s, nq, 0),
            two_stage: TwoStageScratch::plan(cfg, s),
            decoder: DecoderScratch::plan(cfg, s, nq),
        };
        // The FFN's token block: as many rows as the arena the other stages
        // need anyway leaves beside the encoder's other buffers.
        let others = plan.floats();
        let ffn = cfg.dim_feedforward.max(1);
        let fit = others.saturating_sub(plan.encoder.floats()) / ffn / 72 * 72;
        plan.encoder = EncoderScratch::plan(cfg, s, nq, fit.max(FFN_ROWS).min(s));
        plan
    }

    fn floats(&self) -> usize {
        let stages = [self.backbone.floats(), self.encoder.floats(), self.two_stage.floats(), self.decoder.floats()];
        stages.into_iter().max().unwrap_or(0)
    }
}

/// Every activation buffer of one model, allocated once.
#[derive(Debug)]
pub struct Workspace {
    /// Per-thread kernel scratch (lent to the kernels' [`crate::kernels::Exec`]).
    pub(crate) slots: Scratch,
    /// Everything the stages read and write.
    pub(crate) bufs: Buffers,
}

/// The model's buffers: what crosses stages, and the stages' arena.
#[derive(Debug)]
pub(crate) struct Buffers {
    /// The configuration planned for.
    pub(crate) cfg: ModelConfig,
    /// Stage scratch (see [`ArenaPlan`]).
    pub(crate) arena: Vec<f32>,
    pub(crate) plan: ArenaPlan,
    /// Resize taps of the frame -> input resize: [H], [W].
    pub(crate) taps_y: Vec<Tap>,
    pub(crate) taps_x: Vec<Tap>,
    /// [3, H, W] normalized input.
    pub(crate) input: Vec<f32>,
    /// layer2/3/4 outputs [C_l, H_l, W_l].
    pub(crate) feats: [Vec<f32>; 3],
    /// Projected features [d, H_l, W_l] per level (RPFM modulates them in
    /// place).
    pub(crate) srcs: Vec<Vec<f32>>,
    /// Priority head: hidden [d, H0, W0], logits at level 0 [H0 * W0],
    /// logits and P on the grid [Hp * Wp].
    pub(crate) prio_hidden: Vec<f32>,
    pub(crate) prio_logits0: Vec<f32>,
    pub(crate) prio_logits: Vec<f32>,
    pub(crate) prio_map: Vec<f32>,
    /// RPFM: P resized to one level [max H_l * W_l].
    pub(crate) rpfm_pl: Vec<f32>,
    /// Encoder tokens / memory [S, d].
    pub(crate) memory: Vec<f32>,
    /// Two-stage: class logits [S, classes], boxes [S, 4], ranking scratch
    /// [S], max-class logits [S].
    pub(crate) ts_class: Vec<f32>,
    pub(crate) ts_coord: Vec<f32>,
    pub(crate) ts_order: Vec<u32>,
    pub(crate) ts_scores: Vec<f32>,
    /// The N_d selected tokens (and as i64 for the taps), their scores.
    pub(crate) topk: Vec<u32>,
    pub(crate) topk_i64: Vec<i64>,
    pub(crate) topk_scores: Vec<f32>,
    /// PAQI: peaks [K], suppression mask [Hp * Wp], gate.
    pub(crate) peaks: Vec<Peak>,
    pub(crate) suppressed: Vec<bool>,
    pub(crate) gate: GateStats,
    /// Decoder queries [N_q, d], initial references (unsigmoided) [N_q, 4],
    /// references before each layer and the last [layers + 1, N_q, 4],
    /// normed outputs [layers, N_q, d].
    pub(crate) tgt: Vec<f32>,
    pub(crate) ref_unsig: Vec<f32>,
    pub(crate) refs: Vec<f32>,
    pub(crate) hs: Vec<f32>,
    /// Heads: [N_q, classes], [N_q, 4].
    pub(crate) pred_logits: Vec<f32>,
    pub(crate) pred_boxes: Vec<f32>,
    /// Post-processing scratch [N_q * classes] x 2, the detections, and
    /// their tap copies.
    pub(crate) post_prob: Vec<f32>,
    pub(crate) post_order: Vec<u32>,
    pub(crate) dets: Vec<Detection>,
    pub(crate) post_f32: Vec<f32>,
    pub(crate) post_i64: Vec<i64>,
}

impl Workspace {
    /// Plan and allocate every buffer for `model`, for one thread.
    pub fn new(model: &Model) -> Self {
        Self::with_threads(model, 1)
    }

    /// Plan and allocate every buffer for `model`, with kernel scratch for
    /// up to `threads` threads working on one frame at once (see
    /// [`super::InferOptions::parallel`]); bytes grow by
    /// [`crate::kernels::SLOT_FLOATS`] * 4 per thread.
    pub fn with_threads(model: &Model, threads: usize) -> Self {
        let cfg = &model.cfg;
        let d = cfg.d_model;
        let [ih, iw] = cfg.input_size;
        let s = model.plan.valid.len();
        let nq = cfg.max_queries();
        let [hp, wp] = cfg.priority_grid;
        let (h0, w0) = model.plan.shapes.first().copied().unwrap_or((0, 0));
        let max_hw = model.plan.shapes.iter().map(|(h, w)| h * w).max().unwrap_or(0);
        let has_prio = cfg.modules.priority_head;
        let classes = cfg.num_classes;
        let select = cfg.num_select.min(nq * classes);
        let plan = ArenaPlan::new(model);
        let z = |n: usize| vec![0.0f32; n];
        let prio = |n: usize| z(if has_prio { n } else { 0 });
        let paqi = |n: usize| if cfg.modules.paqi { n } else { 0 };
        let bufs = Buffers {
            cfg: cfg.clone(),
            arena: z(plan.floats()),
            plan,
            taps_y: vec![Tap::default(); ih],
            taps_x: vec![Tap::default(); iw],
            input: z(3 * ih * iw),
            feats: model.backbone_plan.outs.map(|(c, h, w)| z(c * h * w)),
            srcs: model.plan.shapes.iter().map(|(h, w)| z(d * h * w)).collect(),
            prio_hidden: prio(d * h0 * w0),
            prio_logits0: prio(h0 * w0),
            prio_logits: prio(hp * wp),
            prio_map: prio(hp * wp),
            rpfm_pl: z(if cfg.modules.rpfm { max_hw } else { 0 }),
            memory: z(s * d),
            ts_class: z(s * classes),
            ts_coord: z(s * 4),
            ts_order: vec![0; s],
            ts_scores: z(s),
            topk: vec![0; cfg.num_queries],
            topk_i64: vec![0; cfg.num_queries],
            topk_scores: z(cfg.num_queries),
            peaks: vec![Peak::default(); paqi(cfg.paqi.k)],
            suppressed: vec![false; paqi(hp * wp)],
            gate: GateStats::default(),
            tgt: z(nq * d),
            ref_unsig: z(nq * 4),
            refs: z((cfg.dec_layers + 1) * nq * 4),
            hs: z(cfg.dec_layers * nq * d),
            pred_logits: z(nq * classes),
            pred_boxes: z(nq * 4),
            post_prob: z(nq * classes),
            post_order: vec![0; nq * classes],
            dets: vec![Detection::default(); select],
            post_f32: z(select * 5),
            post_i64: vec![0; select * 2],
        };
        Self { slots: Scratch::new(threads), bufs }
    }

    /// Threads that can work on one frame at once.
    pub fn threads(&self) -> usize {
        self.slots.slots()
    }

    /// Bytes held by the workspace (all buffers).
    pub fn bytes(&self) -> usize {
        self.slots.bytes() + self.bufs.bytes()
    }
}

impl Buffers {
    fn bytes(&self) -> usize {
        use core::mem::size_of;
        let f32s = [
            &self.arena,
            &self.input,
            &self.prio_hidden,
            &self.prio_logits0,
            &self.prio_logits,
            &self.prio_map,
            &self.rpfm_pl,
            &self.memory,
            &self.ts_class,
            &self.ts_coord,
            &self.ts_scores,
            &self.topk_scores,
            &self.tgt,
            &self.ref_unsig,
            &self.refs,
            &self.hs,
            &self.pred_logits,
            &self.pred_boxes,
            &self.post_prob,
            &self.post_f32,
        ];
        let mut n = f32s.iter().map(|v| v.len()).sum::<usize>() * 4;
        n += self.feats.iter().chain(self.srcs.iter()).map(|v| v.len() * 4).sum::<usize>();
        n += (self.ts_order.len() + self.topk.len() + self.post_order.len()) * 4;
        n += (self.topk_i64.len() + self.post_i64.len()) * 8;
        n += (self.taps_y.len() + self.taps_x.len()) * size_of::<Tap>();
        n += self.peaks.len() * size_of::<Peak>() + self.suppressed.len() + self.dets.len() * size_of::<Detection>();
        n
    }
}
