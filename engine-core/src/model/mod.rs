//! The Gaze-DETR forward pass, in the paper's order:
//!
//! frame -> preprocess -> ResNet-50 -> input projections (-> priority head
//! -> RPFM) -> deformable encoder -> two-stage selection (+ PAQI) ->
//! decoder -> heads -> post-processing.
//!
//! [`Model::from_bytes`] validates a converted file and assembles the
//! weights; [`Workspace::new`] plans every activation buffer for the model's
//! fixed input size (its byte size is known before anything runs);
//! [`infer`] runs one frame without allocating. [`infer_with`] also reports
//! every stage under the spec's section-8 names to a [`StageSink`].

mod decoder;
mod deformable_attention;
mod encoder;
mod layers;
mod paqi;
mod position;
mod postprocess;
mod preprocess;
mod priority_head;
mod resnet;
mod rpfm;
mod two_stage;
pub(crate) mod weights;

use alloc::vec;
use alloc::vec::Vec;
use core::sync::atomic::{AtomicBool, Ordering};

pub use paqi::{GateStats, Peak};
pub use postprocess::Detection;

use crate::error::{InferError, LoadError};
use crate::format::{names, ModelConfig};
use crate::kernels::{CpuFeatures, Exec, KernelMode, Parallel, Scratch, Sequential};
use deformable_attention::AttnBufs;
use layers::{Conv, Norm};
use preprocess::Tap;

/// Pixels of one frame, row-major.
#[derive(Clone, Copy, Debug)]
pub enum Pixels<'a> {
    /// 8-bit gray, one value per pixel.
    Gray8(&'a [u8]),
    /// 8-bit RGB, interleaved.
    Rgb8(&'a [u8]),
    /// 16-bit gray (raw thermal counts).
    Gray16(&'a [u16]),
}

/// A frame of any size.
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    pub width: usize,
    pub height: usize,
    pub pixels: Pixels<'a>,
}

/// Receives stage outputs (spec section 8 names, no batch dimension).
pub trait StageSink {
    /// An f32 tensor.
    fn f32(&mut self, name: &str, shape: &[usize], data: &[f32]);
    /// An i64 tensor (indices, labels, the gate decision).
    fn i64(&mut self, name: &str, shape: &[usize], data: &[i64]);
}

/// The stages [`StageTimer`] reports, in pipeline order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stage {
    /// Frame to normalized input.
    Preprocess,
    /// ResNet-50 body.
    Backbone,
    /// Input projections, priority head, RPFM, flattening to tokens.
    Neck,
    /// The deformable encoder.
    Encoder,
    /// Two-stage query selection and PAQI.
    TwoStage,
    /// The decoder and the final heads.
    Decoder,
    /// Post-processing (top-k, boxes).
    Post,
    /// Nested inside Encoder / Decoder: the deformable-attention sampling
    /// loops (softmax of the attention weights, bilinear sampling and the
    /// weighted sum), all layers.
    Sampling,
}

impl Stage {
    /// The top-level stages (everything but [`Stage::Sampling`]).
    pub const TOP: [Stage; 7] = [
        Stage::Preprocess,
        Stage::Backbone,
        Stage::Neck,
        Stage::Encoder,
        Stage::TwoStage,
        Stage::Decoder,
        Stage::Post,
    ];

    /// A short lowercase name (`"backbone"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Stage::Preprocess => "preprocess",
            Stage::Backbone => "backbone",
            Stage::Neck => "neck",
            Stage::Encoder => "encoder",
            Stage::TwoStage => "two_stage",
            Stage::Decoder => "decoder",
            Stage::Post => "post",
            Stage::Sampling => "sampling",
        }
    }
}

/// A per-stage timing hook (the core has no clock): `begin` and `end` are
/// called on the inferring thread around each [`Stage`] (and around each
/// sampling loop, nested in its stage). Absent, it costs nothing.
pub trait StageTimer {
    /// `stage` starts now.
    fn begin(&self, stage: Stage);
    /// `stage` ends now.
    fn end(&self, stage: Stage);
}

/// Per-call options.
#[derive(Clone, Copy, Default)]
pub struct InferOptions<'a> {
    /// Keep only detections with score >= this (0: keep `num_select`).
    pub score_threshold: f32,
    /// Use this two-stage ranking instead of the computed one. For golden
    /// comparisons only: query i is paired with `tgt_embed[i]`, so scores
    /// closer than f32 noise must rank as the reference ranked them for the
    /// decoder outputs to be comparable (spec section 7).
    pub forced_topk: Option<&'a [u32]>,
    /// Which kernels run (default [`KernelMode::Auto`]; see
    /// [`crate::kernels::exec`]).
    pub kernels: KernelMode,
    /// What the CPU can do, as the host detected it (default: what the
    /// crate was compiled for, [`CpuFeatures::compiled`]).
    pub cpu: CpuFeatures,
    /// The host's parallel-for (default: the calling thread only). At most
    /// [`Workspace::threads`] threads work at once.
    pub parallel: Option<&'a dyn Parallel>,
    /// Per-stage timing hook.
    pub timer: Option<&'a dyn StageTimer>,
}

impl core::fmt::Debug for InferOptions<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("InferOptions")
            .field("score_threshold", &self.score_threshold)
            .field("forced_topk", &self.forced_topk.map(<[u32]>::len))
            .field("kernels", &self.kernels)
            .field("cpu", &self.cpu)
            .field("threads", &self.parallel.map_or(1, |p| p.threads()))
            .field("timer", &self.timer.is_some())
            .finish()
    }
}

/// The result of one frame, borrowed from the workspace.
#[derive(Debug)]
pub struct Output<'w> {
    /// Detections, best first, in original-frame pixels.
    pub detections: &'w [Detection],
    /// The priority map P [Hp * Wp] (row-major), when the model has the head.
    pub priority_map: Option<&'w [f32]>,
    /// PAQI peaks (always computed when the model has PAQI).
    pub peaks: &'w [Peak],
    /// PAQI gate statistics and decision.
    pub gate: Option<GateStats>,
}

#[derive(Debug)]
struct InputProj {
    conv: Conv,
    gn: Norm,
}

/// A loaded model: configuration, weights and shape-only tables.
#[derive(Debug)]
pub struct Model {
    cfg: ModelConfig,
    backbone: resnet::ResNet,
    backbone_plan: resnet::ResNetPlan,
    input_proj: Vec<InputProj>,
    priority: Option<priority_head::PriorityHead>,
    rpfm: Option<rpfm::Rpfm>,
    encoder: Vec<encoder::EncoderLayer>,
    two_stage: two_stage::TwoStage,
    tgt_embed: Vec<f32>,
    paqi: Option<paqi::Paqi>,
    decoder: decoder::Decoder,
    plan: position::PositionPlan,
}

const SRCS: [&str; 6] = ["srcs.0", "srcs.1", "srcs.2", "srcs.3", "srcs.4", "srcs.5"];
const RPFM: [&str; 6] = ["rpfm.0", "rpfm.1", "rpfm.2", "rpfm.3", "rpfm.4", "rpfm.5"];
const LAYERS: [&str; 3] = ["backbone.layer2", "backbone.layer3", "backbone.layer4"];

/// Choices made when a model is loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// Winograd F(2x2, 3x3) filters for the 128- and 256-channel 3x3
    /// stride-1 convolutions of f32 files (default: on). They take 16/9 of
    /// those filters' bytes on top of the direct ones (27.3 MiB for the
    /// paper model) and 4 MiB of workspace, and run those convolutions in
    /// 0.56-0.65x the time; off, every convolution is direct (the memory
    /// of a board that cannot spare it).
    pub winograd: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { winograd: true }
    }
}

impl Model {
    /// Parse and validate a converted weight file (see `format`), with
    /// the default [`LoadOptions`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, LoadError> {
        Self::from_bytes_with(bytes, &LoadOptions::default())
    }

    /// [`from_bytes`](Self::from_bytes) with the given options.
    pub fn from_bytes_with(bytes: &[u8], opts: &LoadOptions) -> Result<Self, LoadError> {
        let (cfg, mut st) = weights::read(bytes)?;
        st.winograd = opts.winograd;
        let shapes = cfg.level_shapes();
        let d = cfg.d_model;
        let [ih, iw] = cfg.input_size;
        let backbone = resnet::ResNet::load(&mut st, &cfg)?;
        let backbone_plan = backbone.plan(ih, iw);
        let chans = cfg.backbone_channels();
        let mut input_proj = Vec::new();
        let mut inc = chans[2];
        for l in 0..cfg.num_levels {
            let p = names::input_proj(l);
            let conv = match chans.get(l) {
                Some(&c) => Conv::load(&mut st, &alloc::format!("{p}.0"), d, c, 1, 1, 0)?,
                None => {
                    let c = Conv::load(&mut st, &alloc::format!("{p}.0"), d, inc, 3, 2, 1)?;
                    inc = d;
                    c
                }
            };
            let gn = Norm::load(&mut st, &alloc::format!("{p}.1"), d)?;
            input_proj.push(InputProj { conv, gn });
        }
        let level0 = shapes.first().copied().unwrap_or((0, 0));
        let priority = if cfg.modules.priority_head {
            Some(priority_head::PriorityHead::load(&mut st, &cfg, level0)?)
        } else {
            None
        };
        let rpfm = if cfg.modules.rpfm { Some(rpfm::Rpfm::load(&mut st, &cfg, &shapes)?) } else { None };
        let level_embed = st.take("transformer.level_embed", &[cfg.num_levels, d])?;
        let mut encoder = Vec::new();
        for i in 0..cfg.enc_layers {
            encoder.push(encoder::EncoderLayer::load(&mut st, &cfg, i)?);
        }
        let two_stage = two_stage::TwoStage::load(&mut st, &cfg)?;
        let tgt_embed = st.take("transformer.tgt_embed.weight", &[cfg.num_queries, d])?;
        let paqi = if cfg.modules.paqi { Some(paqi::Paqi::load(&mut st, &cfg)?) } else { None };
        let decoder = decoder::Decoder::load(&mut st, &cfg)?;
        // Every tensor of the file must have been used.
        st.finish()?;
        let plan = position::PositionPlan::new(&shapes, d, cfg.pe_temperature, &level_embed);
        Ok(Self {
            cfg,
            backbone,
            backbone_plan,
            input_proj,
            priority,
            rpfm,
            encoder,
            two_stage,
            tgt_embed,
            paqi,
            decoder,
            plan,
        })
    }

    /// The model's configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Bytes of the Winograd F(2x2, 3x3) filters that the fast paths use
    /// for the 128- and 256-channel 3x3 convolutions of f32 weight files
    /// (kept besides the direct filters, which the reference path uses).
    pub fn winograd_bytes(&self) -> usize {
        self.backbone.winograd_bytes() + self.priority.as_ref().map_or(0, |p| p.winograd_bytes())
    }

    fn has_winograd(&self) -> bool {
        self.winograd_bytes() > 0
    }

    /// (h, w) of the input of projection `l`: layer2/3/4 for the first
    /// three, layer4 for the first extra level, the previous level after.
    fn proj_input_side(&self, l: usize) -> (usize, usize) {
        let outs = self.backbone_plan.outs;
        match outs.get(l) {
            Some(&(_, h, w)) => (h, w),
            None if l == outs.len() => (outs[2].1, outs[2].2),
            None => self.plan.shapes.get(l.saturating_sub(1)).copied().unwrap_or((0, 0)),
        }
    }
}

/// Every activation buffer of one model, allocated once.
#[derive(Debug)]
pub struct Workspace {
    cfg: ModelConfig,
    taps_y: Vec<Tap>,
    taps_x: Vec<Tap>,
    input: Vec<f32>,
    /// Scratch shared by the stages in turn (see [`ArenaPlan`]).
    arena: Vec<f32>,
    plan: ArenaPlan,
    slots: Scratch,
    feats: [Vec<f32>; 3],
    srcs: Vec<Vec<f32>>,
    prio_hidden: Vec<f32>,
    prio_logits0: Vec<f32>,
    prio_logits: Vec<f32>,
    prio_map: Vec<f32>,
    rpfm_pl: Vec<f32>,
    memory: Vec<f32>,
    ts_class: Vec<f32>,
    ts_coord: Vec<f32>,
    ts_order: Vec<u32>,
    ts_scores: Vec<f32>,
    topk: Vec<u32>,
    topk_i64: Vec<i64>,
    topk_scores: Vec<f32>,
    peaks: Vec<Peak>,
    suppressed: Vec<bool>,
    gate: GateStats,
    tgt: Vec<f32>,
    ref_unsig: Vec<f32>,
    refs: Vec<f32>,
    hs: Vec<f32>,
    pred_logits: Vec<f32>,
    pred_boxes: Vec<f32>,
    post_prob: Vec<f32>,
    post_order: Vec<u32>,
    dets: Vec<Detection>,
    post_f32: Vec<f32>,
    post_i64: Vec<i64>,
}

/// Tokens per task of [`flatten_tokens`]: a 64 x 256 block of the output
/// (64 KB) stays in L1/L2 while each channel's 64 values are read in one run.
const FLATTEN_TOKENS: usize = 64;

/// `memory[starts[l] + t][c] = srcs[l][c][t]`: the levels' `[d, h*w]` maps
/// as one `[S, d]` token matrix, in blocks of tokens on the host's threads
/// (a pure copy: the split changes nothing).
fn flatten_tokens(ex: &Exec<'_>, srcs: &[Vec<f32>], shapes: &[(usize, usize)], starts: &[usize], d: usize, memory: &mut [f32]) -> Result<(), InferError> {
    let s: usize = shapes.iter().map(|&(h, w)| h * w).sum();
    let memory = memory.get_mut(..s * d).ok_or(InferError::WorkspaceMismatch)?;
    if d == 0 || srcs.len() < shapes.len() || starts.len() < shapes.len() {
        return Err(InferError::WorkspaceMismatch);
    }
    let failed = AtomicBool::new(false);
    ex.for_chunks(memory, FLATTEN_TOKENS * d, &|i, part| {
        let (t0, t1) = (i * FLATTEN_TOKENS, i * FLATTEN_TOKENS + part.len() / d);
        for (l, &(h, w)) in shapes.iter().enumerate() {
            let (hw, start) = (h * w, starts[l]);
            // The part of this level inside the block.
            let (a, b) = (t0.max(start), t1.min(start + hw));
            if a >= b {
                continue;
            }
            let Some(src) = srcs[l].get(..d * hw) else {
                failed.store(true, Ordering::Relaxed);
                return;
            };
            for (c, plane) in src.chunks_exact(hw).enumerate() {
                for (t, &v) in (a..b).zip(&plane[a - start..b - start]) {
                    part[(t - t0) * d + c] = v;
                }
            }
        }
    });
    if failed.load(Ordering::Relaxed) {
        return Err(InferError::WorkspaceMismatch);
    }
    Ok(())
}

/// Fewest rows of the encoder FFN computed at once. Its hidden activations
/// (`rows x dim_feedforward`) are the largest encoder buffer; the planner
/// gives it as many rows (a multiple of the GEMM's 72-row block) as fit
/// beside the other encoder buffers in the arena the other stages need
/// anyway, and at least this many. Any split gives the same bits (the GEMM's
/// results do not depend on its row blocking).
pub(crate) const FFN_ROWS: usize = 576;

/// The scratch each stage needs, carved in turn out of one arena: the
/// backbone's, the encoder's, the two-stage selection's and the decoder's
/// temporaries are never live at the same time (every value that crosses a
/// stage lives in its own buffer: `feats`, `srcs`, `memory`, `tgt`, ...),
/// so the arena is as large as the largest stage, not their sum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ArenaPlan {
    /// Backbone: two activation buffers, the bottleneck's two inner
    /// buffers, the downsample branch, the Winograd scratch (also the
    /// priority head's, in the neck, when the arena is otherwise free).
    bb: [usize; 6],
    /// Encoder layer: query [S, d], tmp [S, d], FFN hidden
    /// [min(S, FFN_ROWS), ffn], then the attention's value [S, d], the
    /// fused offset/weight projection [S, 3*H*L*P] and the sampled [S, d].
    enc: [usize; 6],
    /// Two-stage: output memory, two MLP hidden buffers, all [S, d].
    ts: [usize; 3],
    /// Decoder layer: the attention's three buffers (sized for the S
    /// tokens of the value), then the twelve of `decoder::DecoderBufs`.
    dec: [usize; 15],
}

impl ArenaPlan {
    fn floats(&self) -> usize {
        let sum = |v: &[usize]| v.iter().sum::<usize>();
        sum(&self.bb).max(sum(&self.enc)).max(sum(&self.ts)).max(sum(&self.dec))
    }
}

/// Consecutive regions of `lens` floats at the start of `arena`.
fn carve<'a, const N: usize>(arena: &'a mut [f32], lens: &[usize; N]) -> Result<[&'a mut [f32]; N], InferError> {
    let mut out: [&'a mut [f32]; N] = core::array::from_fn(|_| <&mut [f32]>::default());
    let mut rest = arena;
    for (o, &len) in out.iter_mut().zip(lens) {
        if len > rest.len() {
            return Err(InferError::WorkspaceMismatch);
        }
        let (a, b) = core::mem::take(&mut rest).split_at_mut(len);
        *o = a;
        rest = b;
    }
    Ok(out)
}

impl Workspace {
    /// Plan and allocate every buffer for `model`, for one thread.
    pub fn new(model: &Model) -> Self {
        Self::with_threads(model, 1)
    }

    /// Plan and allocate every buffer for `model`, with kernel scratch for
    /// up to `threads` threads working on one frame at once (see
    /// [`InferOptions::parallel`]); bytes grow by
    /// [`crate::kernels::SLOT_FLOATS`] * 4 per thread.
    pub fn with_threads(model: &Model, threads: usize) -> Self {
        let cfg = &model.cfg;
        let d = cfg.d_model;
        let [ih, iw] = cfg.input_size;
        let bp = model.backbone_plan;
        let s = model.plan.valid.len();
        let nq = cfg.max_queries();
        let [hp, wp] = cfg.priority_grid;
        let hlp = cfg.nheads * cfg.num_levels * cfg.enc_points.max(cfg.dec_points);
        let rows = s.max(nq);
        let (h0, w0) = model.plan.shapes.first().copied().unwrap_or((0, 0));
        let max_hw = model.plan.shapes.iter().map(|(h, w)| h * w).max().unwrap_or(0);
        let has_prio = cfg.modules.priority_head;
        let classes = cfg.num_classes;
        let select = cfg.num_select.min(nq * classes);
        let z = |n: usize| vec![0.0f32; n];
        let attn = [s * d, rows * hlp * 3, rows * d];
        let [av, ap, asm] = attn;
        // Every head's k^T (hd x nq) and v (nq x hd) in GEMM panels.
        let hd = d / cfg.nheads.max(1);
        let attn_panels = crate::kernels::attention_panels_len(nq, cfg.nheads, hd).unwrap_or(0);
        let mut plan = ArenaPlan {
            bb: [bp.act, bp.act, bp.t1, bp.t2, bp.ds, if model.has_winograd() { layers::WINOGRAD_SCRATCH_FLOATS } else { 0 }],
            enc: [s * d, s * d, 0, av, ap, asm],
            ts: [s * d, s * d, s * d],
            dec: [
                av,
                ap,
                asm,
                nq * 2 * d,                      // sine
                nq * d,                          // qpos
                nq * d,                          // qk_in
                nq * 2 * d,                      // qk
                nq * d,                          // v
                nq * nq,                         // scores
                nq * d,                          // attn_out
                nq * d,                          // tmp
                nq * cfg.dim_feedforward.max(d), // hidden
                nq * d,                          // hidden2
                nq * 4,                          // delta
                attn_panels,                     // panels
            ],
        };
        let ffn = cfg.dim_feedforward.max(1);
        let others = plan.floats();
        let fixed: usize = plan.enc.iter().sum();
        let fit = others.saturating_sub(fixed) / ffn / 72 * 72;
        plan.enc[2] = fit.max(FFN_ROWS).min(s) * ffn;
        Self {
            cfg: cfg.clone(),
            taps_y: vec![Tap::default(); ih],
            taps_x: vec![Tap::default(); iw],
            input: z(3 * ih * iw),
            arena: z(plan.floats()),
            plan,
            slots: Scratch::new(threads),
            feats: bp.outs.map(|(c, h, w)| z(c * h * w)),
            srcs: model.plan.shapes.iter().map(|(h, w)| z(d * h * w)).collect(),
            prio_hidden: z(if has_prio { d * h0 * w0 } else { 0 }),
            prio_logits0: z(if has_prio { h0 * w0 } else { 0 }),
            prio_logits: z(if has_prio { hp * wp } else { 0 }),
            prio_map: z(if has_prio { hp * wp } else { 0 }),
            rpfm_pl: z(if cfg.modules.rpfm { max_hw } else { 0 }),
            memory: z(s * d),
            ts_class: z(s * classes),
            ts_coord: z(s * 4),
            ts_order: vec![0; s],
            ts_scores: z(s),
            topk: vec![0; cfg.num_queries],
            topk_i64: vec![0; cfg.num_queries],
            topk_scores: z(cfg.num_queries),
            peaks: vec![Peak::default(); if cfg.modules.paqi { cfg.paqi.k } else { 0 }],
            suppressed: vec![false; if cfg.modules.paqi { hp * wp } else { 0 }],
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
        }
    }

    /// Threads that can work on one frame at once.
    pub fn threads(&self) -> usize {
        self.slots.slots()
    }

    /// Bytes held by the workspace (all buffers).
    pub fn bytes(&self) -> usize {
        use core::mem::size_of;
        let f = |v: &Vec<f32>| v.len() * 4;
        let mut n = f(&self.input) + f(&self.arena) + self.slots.bytes() + f(&self.prio_hidden) + f(&self.prio_logits0);
        n += self.feats.iter().chain(self.srcs.iter()).map(f).sum::<usize>();
        for v in [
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
        ] {
            n += f(v);
        }
        n += (self.ts_order.len() + self.topk.len() + self.post_order.len()) * 4;
        n += (self.topk_i64.len() + self.post_i64.len()) * 8;
        n += (self.taps_y.len() + self.taps_x.len()) * size_of::<Tap>();
        n += self.peaks.len() * size_of::<Peak>() + self.suppressed.len() + self.dets.len() * size_of::<Detection>();
        n
    }
}

fn put(sink: &mut Option<&mut dyn StageSink>, name: &str, shape: &[usize], data: &[f32]) {
    if let Some(k) = sink.as_deref_mut() {
        k.f32(name, shape, data);
    }
}

/// Run one frame.
pub fn infer<'w>(model: &Model, ws: &'w mut Workspace, frame: &Frame<'_>) -> Result<Output<'w>, InferError> {
    infer_with(model, ws, frame, &InferOptions::default(), None)
}

/// Run one frame, reporting every stage to `sink` when given.
pub fn infer_with<'w>(
    model: &Model,
    ws: &'w mut Workspace,
    frame: &Frame<'_>,
    opts: &InferOptions<'_>,
    mut sink: Option<&mut dyn StageSink>,
) -> Result<Output<'w>, InferError> {
    if ws.cfg != model.cfg {
        return Err(InferError::WorkspaceMismatch);
    }
    let seq = Sequential;
    let par: &dyn Parallel = opts.parallel.unwrap_or(&seq);
    let ex = Exec::new(opts.kernels, opts.cpu, par, &mut ws.slots);
    let ex = &ex;
    let timer = opts.timer;
    let begin = |st: Stage| {
        if let Some(t) = timer {
            t.begin(st);
        }
    };
    let end = |st: Stage| {
        if let Some(t) = timer {
            t.end(st);
        }
    };
    let cfg = &model.cfg;
    let d = cfg.d_model;
    let [ih, iw] = cfg.input_size;
    let plan = &model.plan;
    let s = plan.valid.len();

    // 1. Preprocess.
    begin(Stage::Preprocess);
    preprocess::preprocess(cfg, frame, &mut ws.taps_y, &mut ws.taps_x, &mut ws.input)?;
    end(Stage::Preprocess);
    put(&mut sink, "input", &[3, ih, iw], &ws.input);

    // 2. Backbone.
    begin(Stage::Backbone);
    {
        let [a, b, t1, t2, ds, wino] = carve(&mut ws.arena, &ws.plan.bb)?;
        let [f2, f3, f4] = &mut ws.feats;
        let bufs = resnet::ResNetBufs { a, b, t1, t2, ds, wino, outs: [f2, f3, f4] };
        model.backbone.forward(ex, &ws.input, ih, iw, bufs)?;
    }
    end(Stage::Backbone);
    for (i, &(c, h, w)) in model.backbone_plan.outs.iter().enumerate() {
        put(&mut sink, LAYERS[i], &[c, h, w], &ws.feats[i]);
    }

    // 3. Input projections (+ GroupNorm), levels 0..L.
    begin(Stage::Neck);
    let outs = model.backbone_plan.outs;
    for (l, ip) in model.input_proj.iter().enumerate() {
        let (done, rest) = ws.srcs.split_at_mut(l);
        let dst = rest.first_mut().ok_or(InferError::WorkspaceMismatch)?;
        let (h, w) = model.proj_input_side(l);
        let input: &[f32] = match ws.feats.get(l) {
            Some(f) => f,
            None if l == outs.len() => &ws.feats[2],
            None => done.last().ok_or(InferError::WorkspaceMismatch)?,
        };
        let (oh, ow) = ip.conv.forward(ex, input, h, w, dst, false, None)?;
        ip.gn.group_norm(ex, dst, oh * ow, cfg.gn_groups)?;
    }
    for (l, &(h, w)) in plan.shapes.iter().enumerate() {
        put(&mut sink, SRCS[l], &[d, h, w], &ws.srcs[l]);
    }

    // 4. Priority head on the unmodulated level-0 feature, then RPFM.
    let [hp, wp] = cfg.priority_grid;
    if let Some(ph) = &model.priority {
        let (h0, w0) = plan.shapes[0];
        let [wino] = carve(&mut ws.arena, &[ws.plan.bb[5]])?;
        let bufs = priority_head::PriorityBufs { hidden: &mut ws.prio_hidden, logits0: &mut ws.prio_logits0, wino };
        ph.forward(ex, &ws.srcs[0], h0, w0, bufs, &mut ws.prio_logits, &mut ws.prio_map)?;
        put(&mut sink, "priority.logits", &[hp, wp], &ws.prio_logits);
        put(&mut sink, "priority.map", &[hp, wp], &ws.prio_map);
    }
    if let Some(rp) = &model.rpfm {
        for (l, &(h, w)) in plan.shapes.iter().enumerate() {
            rp.apply(ex, l, &ws.prio_map, &mut ws.srcs[l], h * w, &mut ws.rpfm_pl)?;
            put(&mut sink, RPFM[l], &[d, h, w], &ws.srcs[l]);
        }
    }

    // 5. Flatten to tokens [S, d] (level by level, row-major) and encode.
    flatten_tokens(ex, &ws.srcs, &plan.shapes, &plan.starts, d, &mut ws.memory)?;
    end(Stage::Neck);
    begin(Stage::Encoder);
    for layer in &model.encoder {
        let [query, tmp, hidden, value, proj, sampled] = carve(&mut ws.arena, &ws.plan.enc)?;
        let bufs = encoder::EncoderBufs { query, tmp, hidden, attn: AttnBufs { value, proj, sampled, timer } };
        layer.forward(ex, &mut ws.memory, plan, bufs)?;
    }
    end(Stage::Encoder);
    put(&mut sink, "memory", &[s, d], &ws.memory);

    // 6. Two-stage selection.
    begin(Stage::TwoStage);
    let nd = cfg.num_queries;
    let classes = cfg.num_classes;
    {
        let [out_mem, h1, h2] = carve(&mut ws.arena, &ws.plan.ts)?;
        let bufs = two_stage::TwoStageBufs {
            out_mem,
            class: &mut ws.ts_class,
            coord: &mut ws.ts_coord,
            h1,
            h2,
            order: &mut ws.ts_order,
            scores: &mut ws.ts_scores,
        };
        model.two_stage.forward(ex, &ws.memory, plan, bufs, &mut ws.topk, opts.forced_topk)?;
    }
    for (i, &t) in ws.topk.iter().enumerate() {
        let t = t as usize;
        ws.topk_i64[i] = t as i64;
        ws.topk_scores[i] = ws.ts_scores[t];
        ws.ref_unsig[i * 4..i * 4 + 4].copy_from_slice(&ws.ts_coord[t * 4..t * 4 + 4]);
    }
    ws.tgt[..nd * d].copy_from_slice(&model.tgt_embed);
    put(&mut sink, "enc.output_proposals", &[s, 4], &plan.proposals);
    put(&mut sink, "enc.outputs_class", &[s, classes], &ws.ts_class);
    put(&mut sink, "enc.outputs_coord_unsig", &[s, 4], &ws.ts_coord);
    if let Some(k) = sink.as_deref_mut() {
        k.i64("enc.topk_indices", &[nd], &ws.topk_i64);
    }
    put(&mut sink, "enc.topk_scores", &[nd], &ws.topk_scores);
    put(&mut sink, "enc.refpoints_unsig", &[nd, 4], &ws.ref_unsig[..nd * 4]);

    // 7. PAQI: peaks + gate, then inject K*R anchor queries if accepted.
    let mut nq = nd;
    let mut gate = None;
    if let Some(pq) = &model.paqi {
        let g = pq.peaks(&ws.prio_map, &mut ws.suppressed, &mut ws.peaks)?;
        ws.gate = g;
        gate = Some(g);
        let extra = cfg.paqi_queries();
        if g.accepted {
            pq.anchors(&ws.peaks, &mut ws.ref_unsig[nd * 4..], &mut ws.tgt[nd * d..])?;
            nq = nd + extra;
        }
        let k = ws.peaks.len();
        let mut pk = [0.0f32; 3 * crate::format::limits::MAX_PAQI];
        for (i, p) in ws.peaks.iter().enumerate() {
            pk[3 * i..3 * i + 3].copy_from_slice(&[p.x, p.y, p.value]);
        }
        if let Some(sk) = sink.as_deref_mut() {
            sk.i64("paqi.accepted", &[], &[i64::from(g.accepted)]);
            sk.f32("paqi.peaks", &[k, 3], &pk[..3 * k]);
            sk.f32("paqi.gate_stats", &[3], &[g.max, g.entropy, g.ratio]);
            let n_inj = nq - nd;
            sk.f32("paqi.refpoints_unsig", &[n_inj, 4], &ws.ref_unsig[nd * 4..nq * 4]);
        }
    }

    end(Stage::TwoStage);

    // 8. Decoder with iterative refinement.
    begin(Stage::Decoder);
    let layers = cfg.dec_layers;
    let (nq4, nqd) = (nq * 4, nq * d);
    for (o, &u) in ws.refs[..nq4].iter_mut().zip(&ws.ref_unsig[..nq4]) {
        *o = crate::kernels::softmax::sigmoid(u);
    }
    for i in 0..layers {
        let (before, after) = ws.refs.split_at_mut((i + 1) * nq4);
        let refs = &before[i * nq4..];
        let new_refs = &mut after[..nq4];
        let [value, proj, sampled, sine, qpos, qk_in, qk, v, scores, attn_out, tmp, hidden, hidden2, delta, panels] =
            carve(&mut ws.arena, &ws.plan.dec)?;
        let bufs = decoder::DecoderBufs {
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
            attn: AttnBufs { value, proj, sampled, timer },
        };
        let hs = &mut ws.hs[i * nqd..(i + 1) * nqd];
        model.decoder.layer(
            ex,
            i,
            &mut ws.tgt,
            nq,
            refs,
            &ws.memory,
            &plan.shapes,
            &plan.starts,
            &plan.dec_dim_t,
            bufs,
            new_refs,
            hs,
        )?;
    }
    put(&mut sink, "dec.hs", &[layers, nq, d], &ws.hs[..layers * nqd]);
    put(&mut sink, "dec.references", &[layers + 1, nq, 4], &ws.refs[..(layers + 1) * nq4]);

    // 9. Heads on the last normed hs, with the reference before the last layer.
    let last = layers - 1;
    let hs_last = &ws.hs[last * nqd..(last + 1) * nqd];
    model.decoder.class_head.forward(ex, hs_last, nq, &mut ws.pred_logits)?;
    {
        let head = model.decoder.bbox_head(last).ok_or(InferError::WorkspaceMismatch)?;
        let [_, _, _, _, _, _, _, _, _, _, _, hidden, hidden2, delta, _] = carve(&mut ws.arena, &ws.plan.dec)?;
        head.forward(ex, hs_last, nq, hidden, hidden2, delta)?;
        let ref_last = &ws.refs[last * nq4..(last + 1) * nq4];
        for ((o, &dl), &r) in ws.pred_boxes[..nq4].iter_mut().zip(delta.iter()).zip(ref_last) {
            *o = crate::kernels::softmax::sigmoid(dl + decoder::inverse_sigmoid(r));
        }
    }
    put(&mut sink, "pred_logits", &[nq, classes], &ws.pred_logits[..nq * classes]);
    put(&mut sink, "pred_boxes", &[nq, 4], &ws.pred_boxes[..nq4]);

    end(Stage::Decoder);

    // 10. Post-processing.
    begin(Stage::Post);
    let keep = cfg.num_select.min(nq * classes);
    let dets = &mut ws.dets[..keep];
    postprocess::postprocess(
        &ws.pred_logits,
        &ws.pred_boxes,
        nq,
        classes,
        frame.width,
        frame.height,
        &mut ws.post_prob,
        &mut ws.post_order,
        dets,
    )?;
    if let Some(sk) = sink {
        let (sc, bx) = ws.post_f32.split_at_mut(keep);
        let (lb, qi) = ws.post_i64.split_at_mut(keep);
        for (i, det) in dets.iter().enumerate() {
            sc[i] = det.score;
            bx[i * 4..i * 4 + 4].copy_from_slice(&det.bbox);
            lb[i] = i64::from(det.label);
            qi[i] = i64::from(det.query);
        }
        sk.f32("post.scores", &[keep], sc);
        sk.i64("post.labels", &[keep], lb);
        sk.f32("post.boxes", &[keep, 4], &bx[..keep * 4]);
        sk.i64("post.query_index", &[keep], &qi[..keep]);
    }
    end(Stage::Post);
    let shown = if opts.score_threshold > 0.0 {
        dets.iter().take_while(|d| d.score >= opts.score_threshold).count()
    } else {
        keep
    };
    Ok(Output {
        detections: &ws.dets[..shown],
        priority_map: if model.priority.is_some() { Some(&ws.prio_map) } else { None },
        peaks: &ws.peaks,
        gate,
    })
}
