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
mod neck;
mod paqi;
mod position;
mod postprocess;
mod preprocess;
mod priority_head;
mod resnet;
mod rpfm;
mod scratch;
mod two_stage;
pub(crate) mod weights;
mod workspace;

#[cfg(feature = "alloc")]
use alloc::vec::Vec;

use crate::mem::Buf;

pub use paqi::{GateStats, Peak, TemporalError, TemporalPriority};
pub use postprocess::Detection;
use workspace::Buffers;
pub use workspace::Workspace;

use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::{CpuFeatures, Exec, KernelMode, Parallel, Sequential};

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
    pub const TOP: [Stage; 7] =
        [Stage::Preprocess, Stage::Backbone, Stage::Neck, Stage::Encoder, Stage::TwoStage, Stage::Decoder, Stage::Post];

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
    /// Temporal priority (issue 19): anchors from earlier frames and the
    /// previous priority map, for PAQI only. Off by default, and off the
    /// forward pass is the spec's, bit for bit.
    pub temporal: TemporalPriority<'a>,
}

impl core::fmt::Debug for InferOptions<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("InferOptions")
            .field("score_threshold", &self.score_threshold)
            .field("kernels", &self.kernels)
            .field("cpu", &self.cpu)
            .field("threads", &self.parallel.map_or(1, |p| p.threads()))
            .field("timer", &self.timer.is_some())
            .field("temporal", &self.temporal)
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
    /// How many of [`TemporalPriority::anchors`] took a PAQI slot of their
    /// own (0 when temporal priority is off).
    pub temporal_anchors: usize,
}

impl Output<'_> {
    /// The best `N` detections (best first) copied into a fixed-capacity
    /// list the caller keeps after the workspace is reused for the next
    /// frame: no allocation (issue 17). Beyond `N` the lowest-scoring ones
    /// are left out; [`detections`](Self::detections)`.len()` says how many
    /// there were.
    pub fn detections_owned<const N: usize>(&self) -> heapless::Vec<Detection, N> {
        self.detections.iter().copied().take(N).collect()
    }

    /// [`peaks`](Self::peaks) likewise (PAQI's `K` peaks, best first).
    pub fn peaks_owned<const N: usize>(&self) -> heapless::Vec<Peak, N> {
        self.peaks.iter().copied().take(N).collect()
    }
}

/// A loaded model: configuration, weights and shape-only tables. From a
/// prepacked file (`format::packed`) it borrows every weight from the
/// caller's bytes (`'a`); from a plain file it owns them, decoded and
/// packed at load.
#[derive(Debug)]
pub struct Model<'a> {
    cfg: ModelConfig,
    backbone: resnet::ResNet<'a>,
    backbone_plan: resnet::ResNetPlan,
    neck: neck::Neck<'a>,
    encoder: heapless::Vec<encoder::EncoderLayer<'a>, { crate::format::limits::MAX_LAYERS }>,
    two_stage: two_stage::TwoStage<'a>,
    tgt_embed: Buf<'a, f32>,
    paqi: Option<paqi::Paqi<'a>>,
    decoder: decoder::Decoder<'a>,
    plan: position::PositionPlan<'a>,
    /// The workspace plan (every buffer's length), fixed at load.
    lens: workspace::Lens,
}

/// Choices made when a model is loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// Winograd F(2x2, 3x3) filters for the 128- and 256-channel 3x3
    /// stride-1 convolutions of f32 files (default: on). They take 16/9 of
    /// those filters' bytes on top of the direct ones and
    /// 4 MiB of workspace scratch, and run
    /// those convolutions faster (benches/README.md); off, every
    /// convolution is direct (the memory of a board that cannot spare it).
    /// A prepacked file carries the filters its converter built (or none):
    /// on, they are used; off, they stay unused in the file.
    pub winograd: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { winograd: true }
    }
}

impl<'a> Model<'a> {
    /// Parse and validate a converted weight file (see `format`), with
    /// the default [`LoadOptions`]. A prepacked file's weights are borrowed
    /// from `bytes` (which must then start on a 64-byte boundary,
    /// [`LoadError::Misaligned`] otherwise).
    pub fn from_bytes(bytes: &'a [u8]) -> Result<Self, LoadError> {
        Self::from_bytes_with(bytes, &LoadOptions::default())
    }

    /// [`from_bytes`](Self::from_bytes) with the given options.
    pub fn from_bytes_with(bytes: &'a [u8], opts: &LoadOptions) -> Result<Self, LoadError> {
        let (cfg, mut st) = weights::read(bytes)?;
        st.winograd = opts.winograd;
        // Returned as it is built: the model is large (fixed-capacity
        // layer lists), and every copy of it is stack a firmware pays.
        Self::load(cfg, &mut st)
    }

    /// Whether the model borrows its weights from a prepacked file.
    pub fn is_prepacked(&self) -> bool {
        self.backbone.stem_borrowed()
    }

    /// The model's loaders over the store, in table order (recording the
    /// prepacked payloads when the store asks them to).
    fn load(cfg: ModelConfig, st: &mut weights::TensorStore<'_, 'a>) -> Result<Self, LoadError> {
        let shapes = cfg.level_shapes();
        let [ih, iw] = cfg.input_size;
        let backbone = resnet::ResNet::load(st, &cfg)?;
        let backbone_plan = backbone.plan(ih, iw);
        let neck = neck::Neck::load(st, &cfg, &shapes)?;
        let src = st.position(cfg.num_levels, cfg.d_model, cfg.num_tokens())?;
        let plan = position::PositionPlan::build(&shapes, cfg.d_model, cfg.pe_temperature, src)?;
        #[cfg(feature = "alloc")]
        st.record_position(&plan.pos)?;
        let mut encoder = heapless::Vec::new();
        for _ in 0..cfg.enc_layers {
            let layer = encoder::EncoderLayer::load(st, &cfg)?;
            encoder.push(layer).map_err(|_| LoadError::Limit {
                what: "encoder layers",
                value: cfg.enc_layers,
                limit: crate::format::limits::MAX_LAYERS,
            })?;
        }
        let two_stage = two_stage::TwoStage::load(st)?;
        let tgt_embed = st.next_shaped(&[cfg.num_queries, cfg.d_model])?.data;
        let paqi = if cfg.modules.paqi { Some(paqi::Paqi::load(st, &cfg)?) } else { None };
        let decoder = decoder::Decoder::load(st, &cfg)?;
        // Every tensor of the file must have been used.
        st.finish()?;
        let winograd = backbone.winograd_bytes() + neck.winograd_bytes() > 0;
        let planned = workspace::Planned { cfg: &cfg, plan: &plan, backbone_plan: &backbone_plan, winograd };
        let lens = workspace::Lens::new(&planned);
        // Built where it is returned (no copy of the large struct).
        Ok(Self { cfg, backbone, backbone_plan, neck, encoder, two_stage, tgt_embed, paqi, decoder, plan, lens })
    }
}

#[cfg(feature = "alloc")]
impl Model<'static> {
    /// [`from_bytes_with`](Model::from_bytes_with) for a plain file, whose
    /// model owns its weights and so outlives `bytes`; a prepacked file is
    /// [`LoadError::Layout`] (it is read in place, never copied: use
    /// `from_bytes`).
    pub fn from_plain_bytes(bytes: &[u8], opts: &LoadOptions) -> Result<Self, LoadError> {
        let (cfg, st) = weights::read(bytes)?;
        let mut st = st.into_plain().ok_or(LoadError::Layout {
            what: "a prepacked file is read in place (Model::from_bytes), not copied into an owned model",
        })?;
        st.winograd = opts.winograd;
        Model::load(cfg, &mut st)
    }
}

impl Model<'_> {
    /// A plain weight file prepacked (`format::packed`): the same model's
    /// weights in the layout its kernels read, BN folded, Winograd filters
    /// where the engine builds them (`winograd`), every tensor aligned to
    /// 64 bytes. Built by the loaders of the plain file themselves, so a
    /// model from the result computes exactly what one from `plain` does.
    /// Errors: those of loading `plain`; a prepacked `plain` is rejected
    /// ([`LoadError::Layout`]).
    #[cfg(feature = "alloc")]
    pub fn prepack(plain: &[u8], winograd: bool) -> Result<Vec<u8>, LoadError> {
        let (cfg, mut st) = weights::read(plain)?;
        if st.is_packed() {
            return Err(LoadError::Layout { what: "the file is prepacked already" });
        }
        st.winograd = winograd;
        st.record = Some(Vec::new());
        let model = Model::load(cfg, &mut st)?;
        let record = st.take_record();
        let cfg = model.cfg.clone();
        drop(model);
        let layout = crate::format::packed::Layout::new(&cfg, winograd);
        crate::format::packed::write(&cfg, &layout, &record.unwrap_or_default())
    }

    /// The model's configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Bytes of the Winograd F(2x2, 3x3) filters that the fast paths use
    /// for the 128- and 256-channel 3x3 convolutions of f32 weight files
    /// (kept besides the direct filters, which the reference path uses).
    pub fn winograd_bytes(&self) -> usize {
        self.backbone.winograd_bytes() + self.neck.winograd_bytes()
    }

    /// The priority-grid cell `[row u, col v]` holding frame pixel (`x`,
    /// `y`) of a `width` x `height` frame, for
    /// [`TemporalPriority::anchors`]: the frame is resized whole to the
    /// model input (spec section 5), so u = floor(y / height * Hp), v =
    /// floor(x / width * Wp). None outside the frame, for a non-finite
    /// point or an empty frame.
    pub fn priority_cell(&self, x: f32, y: f32, width: f32, height: f32) -> Option<[u32; 2]> {
        let [hp, wp] = self.cfg.priority_grid;
        let inside = |p: f32, side: f32| p.is_finite() && side > 0.0 && (0.0..side).contains(&p);
        if hp == 0 || wp == 0 || !inside(x, width) || !inside(y, height) {
            return None;
        }
        let cell = |p: f32, side: f32, n: usize| (libm::floorf(p / side * n as f32) as usize).min(n - 1) as u32;
        Some([cell(y, height, hp), cell(x, width, wp)])
    }
}

/// The stage taps: stages report their outputs under the spec's section-8
/// names to the caller's [`StageSink`], when there is one.
pub(crate) struct Taps<'s>(Option<&'s mut dyn StageSink>);

impl Taps<'_> {
    fn f32(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        if let Some(k) = self.0.as_deref_mut() {
            k.f32(name, shape, data);
        }
    }
    fn i64(&mut self, name: &str, shape: &[usize], data: &[i64]) {
        if let Some(k) = self.0.as_deref_mut() {
            k.i64(name, shape, data);
        }
    }
    /// Whether anyone listens (taps that need copies first check this).
    fn on(&self) -> bool {
        self.0.is_some()
    }
}

/// Runs each stage between the [`StageTimer`]'s `begin` and `end`.
#[derive(Clone, Copy)]
struct Clock<'t>(Option<&'t dyn StageTimer>);

impl Clock<'_> {
    fn time<T>(self, stage: Stage, f: impl FnOnce() -> Result<T, InferError>) -> Result<T, InferError> {
        if let Some(t) = self.0 {
            t.begin(stage);
        }
        let r = f();
        if let Some(t) = self.0 {
            t.end(stage);
        }
        r
    }
}

/// `&buf[range]` (`fit!(mut buf, range)`: `&mut`), or a
/// [`crate::kernels::KernelError::Shape`] naming the stage's module and the
/// buffer. Stages slice the workspace's buffers through it, so a plan that
/// ever disagreed with a stage would say which buffer, never panic.
macro_rules! fit {
    (mut $buf:expr, $r:expr) => {{
        let (r, len) = ($r, $buf.len());
        let expected = $crate::model::RangeNeed::need(&r, len);
        let what = stringify!($buf);
        $buf.get_mut(r).ok_or($crate::kernels::KernelError::Shape { kernel: module_path!(), what, expected, got: len })
    }};
    ($buf:expr, $r:expr) => {{
        let (r, len) = ($r, $buf.len());
        let expected = $crate::model::RangeNeed::need(&r, len);
        let what = stringify!($buf);
        $buf.get(r).ok_or($crate::kernels::KernelError::Shape { kernel: module_path!(), what, expected, got: len })
    }};
}
pub(crate) use fit;

/// A [`crate::kernels::KernelError::Shape`] for the calling module: `what`
/// has `got` where the stage needs `expected`.
macro_rules! shape_err {
    ($what:expr, $expected:expr, $got:expr) => {
        $crate::kernels::KernelError::Shape { kernel: module_path!(), what: $what, expected: $expected, got: $got }
    };
}
pub(crate) use shape_err;

/// The length a range needs of a slice (for [`fit!`]'s error).
pub(crate) trait RangeNeed {
    fn need(&self, len: usize) -> usize;
}
impl RangeNeed for core::ops::Range<usize> {
    fn need(&self, _: usize) -> usize {
        self.end.max(self.start)
    }
}
impl RangeNeed for core::ops::RangeTo<usize> {
    fn need(&self, _: usize) -> usize {
        self.end
    }
}
impl RangeNeed for usize {
    fn need(&self, _: usize) -> usize {
        self + 1
    }
}
impl RangeNeed for core::ops::RangeFrom<usize> {
    fn need(&self, len: usize) -> usize {
        self.start.max(len)
    }
}

/// Run one frame.
pub fn infer<'w>(model: &Model<'_>, ws: &'w mut Workspace<'_>, frame: &Frame<'_>) -> Result<Output<'w>, InferError> {
    infer_with(model, ws, frame, &InferOptions::default(), None)
}

/// Run one frame, reporting every stage to `sink` when given.
pub fn infer_with<'w>(
    model: &Model<'_>,
    ws: &'w mut Workspace<'_>,
    frame: &Frame<'_>,
    opts: &InferOptions<'_>,
    sink: Option<&mut dyn StageSink>,
) -> Result<Output<'w>, InferError> {
    forward(model, ws, frame, opts, sink, None)
}

/// [`infer_with`] with the two-stage ranking given instead of computed
/// (feature `test-hooks`, for golden comparisons only): query i is paired
/// with `tgt_embed[i]`, so scores closer than f32 noise must rank as the
/// reference ranked them for the decoder outputs to be comparable (spec
/// section 7). `ranking` holds N_d token indices below S.
#[cfg(feature = "test-hooks")]
pub fn infer_ranked<'w>(
    model: &Model<'_>,
    ws: &'w mut Workspace<'_>,
    frame: &Frame<'_>,
    opts: &InferOptions<'_>,
    sink: Option<&mut dyn StageSink>,
    ranking: &[u32],
) -> Result<Output<'w>, InferError> {
    forward(model, ws, frame, opts, sink, Some(ranking))
}

/// The paper's pipeline, one call per stage; each stage reports its own
/// taps.
fn forward<'w>(
    model: &Model<'_>,
    ws: &'w mut Workspace<'_>,
    frame: &Frame<'_>,
    opts: &InferOptions<'_>,
    sink: Option<&mut dyn StageSink>,
    forced_topk: Option<&[u32]>,
) -> Result<Output<'w>, InferError> {
    if ws.lens != model.lens {
        return Err(InferError::WorkspaceMismatch);
    }
    if !opts.temporal.is_off() {
        let pq = model.paqi.as_ref().ok_or(InferError::Temporal(TemporalError::NoPaqi))?;
        pq.check_temporal(&opts.temporal).map_err(InferError::Temporal)?;
    }
    let Workspace { slots, bufs: ws, .. } = ws;
    let par: &dyn Parallel = opts.parallel.unwrap_or(&Sequential);
    let ex = &Exec::new(opts.kernels, opts.cpu, par, slots);
    let (clock, timer, mut taps) = (Clock(opts.timer), opts.timer, Taps(sink));
    let taps = &mut taps;
    let (cfg, plan) = (&model.cfg, &model.plan);
    let [ih, iw] = cfg.input_size;

    // 1. Frame -> normalized input.
    clock.time(Stage::Preprocess, || {
        preprocess::preprocess(cfg, frame, &mut ws.taps_y, &mut ws.taps_x, &mut ws.input)
    })?;
    taps.f32("input", &[3, ih, iw], &ws.input);
    // 2. ResNet-50 -> layer2/3/4.
    clock.time(Stage::Backbone, || {
        let scratch = ws.plan.backbone.carve(&mut ws.arena);
        model.backbone.forward(ex, &ws.input, ih, iw, scratch, &mut ws.feats)
    })?;
    model.backbone_plan.report(&ws.feats, taps);
    // 3. Projections (-> priority head -> RPFM) -> tokens.
    clock.time(Stage::Neck, || model.neck.forward(ex, ws, cfg, &model.backbone_plan, plan, taps))?;
    // 4. Deformable encoder.
    clock.time(Stage::Encoder, || {
        for layer in &model.encoder {
            layer.forward(ex, &mut ws.memory, plan, &ws.enc_ref, ws.plan.encoder.carve(&mut ws.arena), timer)?;
        }
        Ok(())
    })?;
    taps.f32("memory", &[plan.tokens, cfg.d_model], &ws.memory);
    // 5. Two-stage selection (+ PAQI anchor queries).
    let (nq, temporal_anchors) = clock.time(Stage::TwoStage, || {
        model.two_stage.select(ex, ws, plan, &model.tgt_embed, forced_topk, taps)?;
        match &model.paqi {
            Some(pq) => pq.inject(ws, cfg.num_queries, &opts.temporal, taps),
            None => Ok((cfg.num_queries, 0)),
        }
    })?;
    // 6. Decoder with iterative refinement, then the heads.
    clock.time(Stage::Decoder, || model.decoder.forward(ex, ws, plan, nq, timer, taps))?;
    // 7. Detections in frame pixels.
    let keep = clock.time(Stage::Post, || postprocess::run(ws, cfg, nq, frame.width, frame.height, taps))?;
    let dets = &ws.dets[..keep];
    let shown = if opts.score_threshold > 0.0 {
        dets.iter().take_while(|d| d.score >= opts.score_threshold).count()
    } else {
        keep
    };
    Ok(Output {
        detections: &ws.dets[..shown],
        priority_map: model.neck.priority.as_ref().map(|_| &ws.prio_map[..]),
        peaks: &ws.peaks,
        gate: model.paqi.as_ref().map(|_| ws.gate),
        temporal_anchors,
    })
}
