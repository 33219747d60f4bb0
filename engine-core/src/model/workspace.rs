//! Every activation buffer of one model, planned from its configuration at
//! load and allocated once (spec section 6): inference writes only here. It
//! also holds the shape-only tables the stages read (reference points,
//! proposals, frequencies: `position::write_tables`), written when it is
//! built, so that they live in the caller's memory with the rest.
//!
//! Buffers that carry a value from one stage to a later one have their own
//! field; each stage's temporaries are a named scratch struct (see
//! [`super::scratch`]) carved in turn from one shared arena.

use super::decoder::DecoderScratch;
use super::encoder::EncoderScratch;
use super::paqi::{GateStats, Peak};
use super::position::{write_tables, PositionPlan, Tables};
use super::postprocess::Detection;
use super::preprocess::Tap;
use super::resnet::{ResNetPlan, ResNetScratch};
use super::two_stage::TwoStageScratch;
use super::{layers, Model};
use crate::error::LoadError;
use crate::format::limits::MAX_LEVELS;
use crate::format::ModelConfig;
use crate::kernels::Scratch;
use crate::mem::{carved_bytes, Carver, Mem};

/// Fewest rows of the encoder FFN computed at once. Its hidden activations
/// (`rows x dim_feedforward`) are the largest encoder buffer; the planner
/// gives it as many rows (a multiple of the GEMM's 72-row block) as fit
/// beside the other encoder buffers in the arena the other stages need
/// anyway, and at least this many. Any split gives the same bits (the GEMM's
/// results do not depend on its row blocking).
pub(crate) const FFN_ROWS: usize = 576;

/// The scratch of each stage, carved in turn from the arena: the arena is
/// as large as the largest stage, not their sum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct ArenaPlan {
    pub backbone: ResNetScratch<usize>,
    pub encoder: EncoderScratch<usize>,
    pub two_stage: TwoStageScratch<usize>,
    pub decoder: DecoderScratch<usize>,
}

impl ArenaPlan {
    pub(crate) fn new(m: &Planned<'_>) -> Self {
        let cfg = m.cfg;
        let (s, nq) = (m.plan.tokens, cfg.max_queries());
        let wino = if m.winograd { layers::WINOGRAD_SCRATCH_FLOATS } else { 0 };
        let mut plan = Self {
            backbone: m.backbone_plan.scratch(wino),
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

    pub(crate) fn floats(&self) -> usize {
        let stages = [self.backbone.floats(), self.encoder.floats(), self.two_stage.floats(), self.decoder.floats()];
        stages.into_iter().max().unwrap_or(0)
    }
}

/// The element count of every workspace buffer, planned from the model at
/// load: the same plan sizes an allocated workspace and one in caller
/// memory, and a workspace fits a model exactly when their plans agree.
macro_rules! buffers {
    ($( $(#[$m:meta])* $f:ident : $t:ty ),+ $(,)?) => {
        /// Element counts of the workspace's buffers.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
        pub(crate) struct Lens {
            $( pub $f: usize, )+
            /// layer2/3/4 outputs.
            pub feats: [usize; 3],
            /// Projected features per level (unused levels 0).
            pub srcs: [usize; MAX_LEVELS],
            /// The stages' scratch, see [`ArenaPlan`].
            pub plan: ArenaPlan,
            /// Level (H, W) (unused levels (0, 0)): the shape-only tables'
            /// values depend on them, not only their lengths.
            pub levels: [(usize, usize); MAX_LEVELS],
        }

        /// The model's buffers: what crosses stages, and the stages' arena.
        #[derive(Debug)]
        pub(crate) struct Buffers<'m> {
            $( $(#[$m])* pub(crate) $f: Mem<'m, $t>, )+
            pub(crate) feats: [Mem<'m, f32>; 3],
            pub(crate) srcs: [Mem<'m, f32>; MAX_LEVELS],
            /// The stages' scratch.
            pub(crate) arena: Mem<'m, f32>,
            pub(crate) plan: ArenaPlan,
            /// The PAQI gate of the last frame.
            pub(crate) gate: GateStats,
        }

        impl Lens {
            /// Bytes of every buffer carved from caller memory (each
            /// rounded up to [`crate::mem::ALIGN`]).
            fn carved_bytes(&self) -> usize {
                let mut n = 0usize;
                $( n = n.saturating_add(carved_bytes::<$t>(self.$f)); )+
                for &f in self.feats.iter().chain(&self.srcs) {
                    n = n.saturating_add(carved_bytes::<f32>(f));
                }
                n.saturating_add(carved_bytes::<f32>(self.plan.floats()))
            }

            /// Bytes the buffers hold.
            fn held_bytes(&self) -> usize {
                let mut n = 0usize;
                $( n += self.$f * core::mem::size_of::<$t>(); )+
                n + (self.feats.iter().sum::<usize>() + self.srcs.iter().sum::<usize>() + self.plan.floats()) * 4
            }

            /// Every buffer, allocated and zeroed.
            #[cfg(feature = "alloc")]
            fn alloc(&self) -> Buffers<'static> {
                Buffers {
                    $( $f: Mem::zeroed(self.$f), )+
                    feats: self.feats.map(Mem::zeroed),
                    srcs: self.srcs.map(Mem::zeroed),
                    arena: Mem::zeroed(self.plan.floats()),
                    plan: self.plan,
                    gate: GateStats::default(),
                }
            }

            /// Every buffer, zeroed, from `c` (short buffers when it runs
            /// out: the caller checks `c.short()`).
            fn carve<'m>(&self, c: &mut Carver<'m>) -> Buffers<'m> {
                Buffers {
                    $( $f: c.take(self.$f), )+
                    feats: self.feats.map(|n| c.take(n)),
                    srcs: self.srcs.map(|n| c.take(n)),
                    arena: c.take(self.plan.floats()),
                    plan: self.plan,
                    gate: GateStats::default(),
                }
            }
        }
    };
}

buffers! {
    /// Shape-only tables (spec section 6), written when the workspace is
    /// built (`position::write_tables`): encoder reference points [S, 2],
    /// two-stage proposals [S, 4] and their validity flags [S], the decoder
    /// sine embedding's frequencies [d / 2].
    enc_ref: f32,
    proposals: f32,
    valid: u8,
    dec_dim_t: f32,
    /// Resize taps of the frame -> input resize: [H], [W].
    taps_y: Tap,
    taps_x: Tap,
    /// [3, H, W] normalized input.
    input: f32,
    /// Priority head: hidden [d, H0, W0], logits at level 0 [H0 * W0],
    /// logits and P on the grid [Hp * Wp].
    prio_hidden: f32,
    prio_logits0: f32,
    prio_logits: f32,
    prio_map: f32,
    /// RPFM: P resized to one level [max H_l * W_l].
    rpfm_pl: f32,
    /// Encoder tokens / memory [S, d].
    memory: f32,
    /// Two-stage: class logits [S, classes], boxes [S, 4], ranking scratch
    /// [S], max-class logits [S].
    ts_class: f32,
    ts_coord: f32,
    ts_order: u32,
    ts_scores: f32,
    /// The N_d selected tokens (and as i64 for the taps), their scores.
    topk: u32,
    topk_i64: i64,
    topk_scores: f32,
    /// PAQI: peaks [K], suppression mask [Hp * Wp].
    peaks: Peak,
    suppressed: u8,
    /// Decoder queries [N_q, d], initial references (unsigmoided) [N_q, 4],
    /// references before each layer and the last [layers + 1, N_q, 4],
    /// normed outputs [layers, N_q, d].
    tgt: f32,
    ref_unsig: f32,
    refs: f32,
    hs: f32,
    /// Heads: [N_q, classes], [N_q, 4].
    pred_logits: f32,
    pred_boxes: f32,
    /// Post-processing scratch [N_q * classes] x 2, the detections, and
    /// their tap copies.
    post_prob: f32,
    post_order: u32,
    dets: Detection,
    post_f32: f32,
    post_i64: i64,
}

/// What the workspace plan depends on: the configuration, the shape-only
/// plans of the model and whether it runs Winograd convolutions (passed
/// apart from the model, which is planned before it is assembled).
pub(crate) struct Planned<'p> {
    pub cfg: &'p ModelConfig,
    pub plan: &'p PositionPlan<'p>,
    pub backbone_plan: &'p ResNetPlan,
    pub winograd: bool,
}

impl Lens {
    /// The plan for a model.
    pub(crate) fn new(model: &Planned<'_>) -> Self {
        let cfg = model.cfg;
        let d = cfg.d_model;
        let [ih, iw] = cfg.input_size;
        let s = model.plan.tokens;
        let nq = cfg.max_queries();
        let nd = cfg.num_queries;
        let [hp, wp] = cfg.priority_grid;
        let (h0, w0) = model.plan.shapes.first().copied().unwrap_or((0, 0));
        let max_hw = model.plan.shapes.iter().map(|(h, w)| h * w).max().unwrap_or(0);
        let prio = |n: usize| if cfg.modules.priority_head { n } else { 0 };
        let paqi = |n: usize| if cfg.modules.paqi { n } else { 0 };
        let classes = cfg.num_classes;
        let select = cfg.num_select.min(nq * classes);
        let mut srcs = [0; MAX_LEVELS];
        let mut levels = [(0, 0); MAX_LEVELS];
        for ((o, l), &(h, w)) in srcs.iter_mut().zip(&mut levels).zip(&model.plan.shapes) {
            *o = d * h * w;
            *l = (h, w);
        }
        Self {
            enc_ref: s * 2,
            proposals: s * 4,
            valid: s,
            dec_dim_t: d / 2,
            taps_y: ih,
            taps_x: iw,
            input: 3 * ih * iw,
            prio_hidden: prio(d * h0 * w0),
            prio_logits0: prio(h0 * w0),
            prio_logits: prio(hp * wp),
            prio_map: prio(hp * wp),
            rpfm_pl: if cfg.modules.rpfm { max_hw } else { 0 },
            memory: s * d,
            ts_class: s * classes,
            ts_coord: s * 4,
            ts_order: s,
            ts_scores: s,
            topk: nd,
            topk_i64: nd,
            topk_scores: nd,
            peaks: paqi(cfg.paqi.k),
            suppressed: paqi(hp * wp),
            tgt: nq * d,
            ref_unsig: nq * 4,
            refs: (cfg.dec_layers + 1) * nq * 4,
            hs: cfg.dec_layers * nq * d,
            pred_logits: nq * classes,
            pred_boxes: nq * 4,
            post_prob: nq * classes,
            post_order: nq * classes,
            dets: select,
            post_f32: select * 5,
            post_i64: select * 2,
            feats: model.backbone_plan.outs.map(|(c, h, w)| c * h * w),
            srcs,
            plan: ArenaPlan::new(model),
            levels,
        }
    }
}

impl Buffers<'_> {
    /// The shape-only tables of `model`'s levels into their buffers.
    fn write_tables(&mut self, model: &Model) {
        let t = Tables {
            enc_ref: &mut self.enc_ref,
            proposals: &mut self.proposals,
            valid: &mut self.valid,
            dec_dim_t: &mut self.dec_dim_t,
        };
        write_tables(&model.plan.shapes, t);
    }
}

/// Every activation buffer of one model, planned at load: allocated by
/// [`Workspace::new`], or in caller memory with [`Workspace::in_buffer`]
/// (no allocation at all).
#[derive(Debug)]
pub struct Workspace<'m> {
    /// Per-thread kernel scratch (lent to the kernels' `Exec`).
    pub(crate) slots: Scratch<'m>,
    /// Everything the stages read and write.
    pub(crate) bufs: Buffers<'m>,
    /// The plan the buffers follow (checked against the model's).
    pub(crate) lens: Lens,
}

#[cfg(feature = "alloc")]
impl Workspace<'static> {
    /// Plan and allocate every buffer for `model`, for one thread.
    pub fn new(model: &Model) -> Self {
        Self::with_threads(model, 1)
    }

    /// Plan and allocate every buffer for `model`, with kernel scratch for
    /// up to `threads` threads working on one frame at once (see
    /// [`super::InferOptions::parallel`]); bytes grow by
    /// [`crate::SLOT_FLOATS`] * 4 per thread.
    pub fn with_threads(model: &Model, threads: usize) -> Self {
        let lens = model.lens;
        let mut bufs = lens.alloc();
        bufs.write_tables(model);
        Self { slots: Scratch::new(threads), bufs, lens }
    }
}

impl<'m> Workspace<'m> {
    /// Bytes [`in_buffer`](Self::in_buffer) needs for `model` and
    /// `threads`, known before anything is allocated (every buffer
    /// [`crate::ALIGN`]-aligned, plus the slack to align the start).
    pub fn required_bytes(model: &Model, threads: usize) -> usize {
        let scratch = carved_bytes::<f32>(Scratch::floats(threads));
        model.lens.carved_bytes().saturating_add(scratch).saturating_add(crate::mem::ALIGN)
    }

    /// Every buffer for `model` (and scratch for `threads` threads) in the
    /// caller's `buf`, which must hold [`required_bytes`](Self::required_bytes):
    /// nothing is allocated, the buffers are zeroed (the shape-only tables
    /// written), and the workspace borrows `buf` for as long as it lives.
    pub fn in_buffer(model: &Model, threads: usize, buf: &'m mut [u8]) -> Result<Self, LoadError> {
        let needed = Self::required_bytes(model, threads);
        if buf.len() < needed {
            return Err(LoadError::BufferTooSmall { needed, found: buf.len() });
        }
        let mut c = Carver::new(buf);
        let lens = model.lens;
        let scratch = c.take::<f32>(Scratch::floats(threads));
        let mut bufs = lens.carve(&mut c);
        if c.short() > 0 {
            return Err(LoadError::BufferTooSmall { needed: needed.saturating_add(c.short()), found: needed });
        }
        bufs.write_tables(model);
        Ok(Self { slots: Scratch::over(scratch, threads.clamp(1, crate::kernels::MAX_SLOTS)), bufs, lens })
    }

    /// Threads that can work on one frame at once.
    pub fn threads(&self) -> usize {
        self.slots.slots()
    }

    /// Bytes held by the workspace (all buffers).
    pub fn bytes(&self) -> usize {
        self.slots.bytes() + self.lens.held_bytes()
    }
}

#[cfg(test)]
mod tests {
    use super::Lens;

    #[test]
    fn the_shape_tables_take_their_own_aligned_bytes() {
        // Levels 2x3 and 1x1 (S = 7), d = 8: reference points 14 f32 (56
        // bytes), proposals 28 f32 (112), validity 7 u8, decoder
        // frequencies 4 f32 (16); carved, each rounded up to 64 bytes.
        let base = Lens::default();
        let lens = Lens { enc_ref: 14, proposals: 28, valid: 7, dec_dim_t: 4, ..base };
        assert_eq!(lens.carved_bytes() - base.carved_bytes(), 64 + 128 + 64 + 64);
        assert_eq!(lens.held_bytes() - base.held_bytes(), 56 + 112 + 7 + 16);
        // Other level shapes with the same lengths are another plan.
        let other = Lens { levels: [(1, 1); crate::format::limits::MAX_LEVELS], ..lens };
        assert_ne!(lens, other);
    }
}
