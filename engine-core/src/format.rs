//! The engine's weight file: one place for tensor names, metadata and checks.
//!
//! A converted file is a safetensors file. Its `__metadata__` holds
//! `gaze_detr.format` = [`FORMAT_NAME`] and `gaze_detr.config` = the JSON of
//! [`ModelConfig`]. Tensor names are the official DINO state-dict names
//! (spec section 1) with three changes made by the converter:
//!
//! * Frozen BatchNorm is folded into the convolution before it: the conv keeps
//!   its name, gains a `.bias`, and the `bn*` / `downsample.1` tensors vanish.
//! * The decoder's box and class heads, registered by DINO under several alias
//!   names, are stored once: `bbox_embed.{i}` / `class_embed.{i}` (see
//!   [`ModelConfig::shared_heads`]).
//! * Training-only tensors (`label_enc.*`) are dropped.
//!
//! Layouts are PyTorch's: convolutions OIHW, linears `[out, in]`, row-major.
//! [`tensor_specs`] is the one table of the file: for a configuration, every
//! tensor (name, shape) in file order. The loader checks a file against it
//! (nothing missing, nothing extra, every shape and dtype right) and the
//! model's stage loaders walk it in that order, taking their sizes from its
//! shapes; the converter builds files from it (where each tensor comes from
//! in a PyTorch checkpoint is the converter's business: `converters::origin`).
//! No name or shape is spelled anywhere else.
//!
//! A prepacked file ([`packed`]) holds the same model in the kernels' own
//! layout, its tensors derived from this table by one rule.

// Validation of untrusted metadata: no unchecked indexing. Size arithmetic
// in the helpers saturates; `tensor_specs` runs on validated configurations
// only (every factor capped by `limits`, so no product reaches 2^50).
#![deny(clippy::indexing_slicing)]

#[cfg(feature = "alloc")]
use alloc::{string::String, vec::Vec};
use core::fmt;

use serde::{Deserialize, Serialize};

use crate::error::{dims, Dims, LoadError, Name};

pub mod header;
pub mod packed;

/// Value of the `gaze_detr.format` metadata key.
pub const FORMAT_NAME: &str = "gaze-detr-weights";
/// Version of the file layout described here.
pub const FORMAT_VERSION: u32 = 1;
/// Metadata key holding [`FORMAT_NAME`].
pub const META_FORMAT: &str = "gaze_detr.format";
/// Metadata key holding the configuration JSON.
pub const META_CONFIG: &str = "gaze_detr.config";
/// Metadata key of f16 files: a JSON array of integer exponents, one per
/// tensor in [`tensor_specs`] order, each in `-F16_EXP_MAX..=F16_EXP_MAX`;
/// a tensor's values are its stored halves times `2^-e` (an absent key:
/// every `e = 0`, plain IEEE half). The converter picks `e` per tensor with
/// [`f16_exponent`], which scales tensors of small (or huge) magnitude so
/// that their largest value lands in `[2^14, 2^15)`: BatchNorm folding
/// leaves many convolution weights below half's smallest normal (2^-14),
/// where half keeps fewer than 11 significant bits. The scale is a power
/// of two, so undoing it in f32 is exact.
pub const META_F16_EXPONENTS: &str = "gaze_detr.f16_exponents";
/// Largest |exponent| in [`META_F16_EXPONENTS`].
pub const F16_EXP_MAX: i32 = 40;

/// The exponent `e` for a tensor whose largest |value| is `max_abs`: 0 when
/// `max_abs` is in `[2^-4, 2^15)` (plain half: values down to `max_abs *
/// 2^-10` are normal, smaller ones barely move a dot product, and the
/// kernels skip the factor), else the `e` that puts `max_abs * 2^e` in
/// `[2^14, 2^15)`, clamped to `+-F16_EXP_MAX` (0 for an all-zero or
/// non-finite maximum).
pub fn f16_exponent(max_abs: f64) -> i32 {
    if !(max_abs.is_finite() && max_abs > 0.0) || (0.0625..32768.0).contains(&max_abs) {
        return 0;
    }
    // floor(log2(max_abs)) from the f64 exponent field (subnormal maxima
    // clamp anyway).
    let biased = ((max_abs.to_bits() >> 52) & 0x7ff) as i32;
    let floor_log2 = biased - 1023;
    (14 - floor_log2).clamp(-F16_EXP_MAX, F16_EXP_MAX)
}

/// Parse [`META_F16_EXPONENTS`] for a file of `n` tensors: `n` integers,
/// each within `+-F16_EXP_MAX` (plain f16 files, read with `alloc`).
#[cfg(feature = "alloc")]
pub fn parse_f16_exponents(json: &str, n: usize) -> Result<Vec<i32>, LoadError> {
    let v: Vec<i64> = serde_json::from_str(json)
        .map_err(|_| LoadError::Metadata { what: "gaze_detr.f16_exponents is not an array of integers" })?;
    if v.len() != n {
        return Err(LoadError::Metadata { what: "gaze_detr.f16_exponents: not one exponent per tensor" });
    }
    v.into_iter()
        .map(|e| match i32::try_from(e) {
            Ok(e) if (-F16_EXP_MAX..=F16_EXP_MAX).contains(&e) => Ok(e),
            _ => Err(LoadError::Metadata { what: "gaze_detr.f16_exponents: an exponent is beyond +-40" }),
        })
        .collect()
}

/// Documented resource caps (issue 8). A file or configuration beyond any of
/// them is rejected with [`LoadError::Limit`] before anything is allocated.
pub mod limits {
    /// Largest safetensors JSON header accepted.
    pub const MAX_HEADER_BYTES: usize = 16 << 20;
    /// Most tensors in one file.
    pub const MAX_TENSORS: usize = 4096;
    /// Largest single tensor, in elements.
    pub const MAX_TENSOR_ELEMS: usize = 1 << 28;
    /// Model width, FFN width.
    pub const MAX_DIM: usize = 8192;
    /// Encoder or decoder layers.
    pub const MAX_LAYERS: usize = 32;
    /// ResNet bottleneck blocks, all stages together (ResNet-152 has 50):
    /// the model keeps them in a fixed-capacity list.
    pub const MAX_BACKBONE_BLOCKS: usize = 64;
    /// Two-stage queries.
    pub const MAX_QUERIES: usize = 10_000;
    /// Classes.
    pub const MAX_CLASSES: usize = 4096;
    /// Model input side (pixels).
    pub const MAX_INPUT_SIDE: usize = 4096;
    /// Smallest model input side: the stride-64 level must exist.
    pub const MIN_INPUT_SIDE: usize = 64;
    /// Feature levels (3 from the backbone + extra stride-2 convs).
    pub const MAX_LEVELS: usize = 6;
    /// Sampling points per head and level.
    pub const MAX_POINTS: usize = 32;
    /// Priority grid side.
    pub const MAX_GRID_SIDE: usize = 1024;
    /// PAQI peaks K and size priors R.
    pub const MAX_PAQI: usize = 64;
    /// Frame side accepted by inference (pixels).
    pub const MAX_FRAME_SIDE: usize = 16384;
}

/// Storage dtype of the weights in a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WeightDtype {
    /// IEEE single.
    F32,
    /// IEEE half (weights only; activations stay f32).
    F16,
}

/// Which extensions the model has (spec sections 2-4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Modules {
    /// Priority head (M1+).
    pub priority_head: bool,
    /// Residual priority-guided feature modulation.
    pub rpfm: bool,
    /// Priority-guided anchor query injection.
    pub paqi: bool,
}

impl Modules {
    /// Name of the paper's ablation row.
    pub fn module_set(&self) -> &'static str {
        match (self.priority_head, self.rpfm, self.paqi) {
            (false, false, false) => "M0",
            (true, false, false) => "M1",
            (true, true, false) => "M2",
            (true, false, true) => "M3",
            (true, true, true) => "M4",
            _ => "invalid",
        }
    }
}

/// PAQI settings (spec section 4).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PaqiConfig {
    /// Peaks per frame.
    pub k: usize,
    /// Size priors per peak.
    pub r: usize,
    /// Suppression half-width (square window).
    pub radius: usize,
    /// Whether the gate is applied.
    pub gate: bool,
    /// Gate: minimum max(P).
    pub gate_max: f32,
    /// Gate: maximum normalized entropy.
    pub gate_entropy: f32,
    /// Gate: minimum top1/top2 of the selected peaks (K >= 2).
    pub gate_ratio: f32,
}

impl Default for PaqiConfig {
    fn default() -> Self {
        Self { k: 2, r: 3, radius: 2, gate: true, gate_max: 0.005, gate_entropy: 0.85, gate_ratio: 1.05 }
    }
}

/// The (H, W) of every feature level, at most [`limits::MAX_LEVELS`].
pub type LevelShapes = heapless::Vec<(usize, usize), { limits::MAX_LEVELS }>;

/// Every size and setting of a model. Stored as JSON in the file metadata;
/// the converter derives the sizes from tensor shapes, never assumes them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// [`FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Transformer width C.
    pub d_model: usize,
    /// Attention heads (encoder, decoder self- and cross-attention).
    pub nheads: usize,
    /// Encoder layers.
    pub enc_layers: usize,
    /// Decoder layers.
    pub dec_layers: usize,
    /// FFN hidden width.
    pub dim_feedforward: usize,
    /// Feature levels L.
    pub num_levels: usize,
    /// Encoder sampling points per head and level.
    pub enc_points: usize,
    /// Decoder sampling points per head and level.
    pub dec_points: usize,
    /// Two-stage queries N_d.
    pub num_queries: usize,
    /// Classes.
    pub num_classes: usize,
    /// ResNet stem width (64 for ResNet-50).
    pub backbone_width: usize,
    /// Bottleneck blocks per stage (3, 4, 6, 3 for ResNet-50).
    pub backbone_blocks: [usize; 4],
    /// Model input (H, W).
    pub input_size: [usize; 2],
    /// Sine position embedding temperature (DINO: 20).
    pub pe_temperature: f32,
    /// Detections kept by post-processing (capped at N_q * classes).
    pub num_select: usize,
    /// Normalization mean per channel.
    pub mean: [f32; 3],
    /// Normalization std per channel.
    pub std: [f32; 3],
    /// 16-bit frames: `(lo, hi)` mapped to 0..1; `None`: value / 65535.
    pub u16_window: Option<[f32; 2]>,
    /// Enabled extensions.
    pub modules: Modules,
    /// Priority grid (Hp, Wp).
    pub priority_grid: [usize; 2],
    /// PAQI settings.
    pub paqi: PaqiConfig,
    /// GroupNorm groups in the projections and the priority head.
    pub gn_groups: usize,
    /// The decoder layers share one box head and one class head (DINO's
    /// default): the file holds `bbox_embed.0` / `class_embed.0` only.
    /// Otherwise it holds `bbox_embed.{i}` for every layer and
    /// `class_embed.{dec_layers-1}` (the others feed training losses only).
    pub shared_heads: bool,
    /// Weight storage dtype.
    pub dtype: WeightDtype,
    /// SHA-256 (hex) of the checkpoint this file was converted from
    /// (64 hex digits: fixed capacity, so reading a config allocates nothing).
    #[serde(default)]
    pub source_sha256: Option<heapless::String<64>>,
}

impl ModelConfig {
    /// The paper's configuration with the given modules.
    pub fn paper(modules: Modules) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            d_model: 256,
            nheads: 8,
            enc_layers: 6,
            dec_layers: 6,
            dim_feedforward: 2048,
            num_levels: 4,
            enc_points: 4,
            dec_points: 4,
            num_queries: 900,
            num_classes: 2,
            backbone_width: 64,
            backbone_blocks: [3, 4, 6, 3],
            input_size: [512, 512],
            pe_temperature: 20.0,
            num_select: 300,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            u16_window: None,
            modules,
            priority_grid: [64, 64],
            paqi: PaqiConfig::default(),
            gn_groups: 32,
            shared_heads: true,
            dtype: WeightDtype::F32,
            source_sha256: None,
        }
    }

    /// Output channels of ResNet layer2, layer3, layer4.
    pub fn backbone_channels(&self) -> [usize; 3] {
        let w = self.backbone_width;
        [w.saturating_mul(8), w.saturating_mul(16), w.saturating_mul(32)]
    }

    /// Spatial size (H, W) of every feature level (strides 8, 16, 32, 64, ...),
    /// following the ResNet's own rounding: conv 7x7 s2 p3, max-pool 3x3 s2
    /// p1, then a stride-2 3x3 (p1) per stage and per extra level.
    pub fn level_shapes(&self) -> LevelShapes {
        // Every stride-2 op here (7x7 p3, 3x3 p1, 1x1 p0) maps n to ceil(n/2).
        let half = |n: usize| n.div_ceil(2);
        let [h, w] = self.input_size;
        // stem conv + max-pool (stride 4), layer1 (stride 4), layer2 (stride 8)
        let (mut h, mut w) = (half(half(half(h))), half(half(half(w))));
        let mut out = LevelShapes::new();
        // At most MAX_LEVELS (validated): a push beyond is dropped, and
        // `validate` rejects such a configuration before any use.
        let _ = out.push((h, w));
        for _ in 1..self.num_levels.min(limits::MAX_LEVELS) {
            h = half(h);
            w = half(w);
            let _ = out.push((h, w));
        }
        out
    }

    /// Number of encoder tokens S.
    pub fn num_tokens(&self) -> usize {
        self.level_shapes().iter().fold(0usize, |acc, (h, w)| acc.saturating_add(h.saturating_mul(*w)))
    }

    /// Injected PAQI queries K*R (0 without PAQI).
    pub fn paqi_queries(&self) -> usize {
        if self.modules.paqi {
            self.paqi.k.saturating_mul(self.paqi.r)
        } else {
            0
        }
    }

    /// Largest decoder query count N_d + K*R.
    pub fn max_queries(&self) -> usize {
        self.num_queries.saturating_add(self.paqi_queries())
    }

    /// Check every size against the caps and the structural rules.
    pub fn validate(&self) -> Result<(), LoadError> {
        use limits::*;
        let bad = |what: &'static str| Err(LoadError::Config { what });
        if self.format_version != FORMAT_VERSION {
            return Err(LoadError::Version { found: self.format_version, supported: FORMAT_VERSION });
        }
        let caps: [(&'static str, usize, usize, usize); 14] = [
            ("d_model", self.d_model, 4, MAX_DIM),
            ("nheads", self.nheads, 1, MAX_DIM),
            ("enc_layers", self.enc_layers, 0, MAX_LAYERS),
            ("dec_layers", self.dec_layers, 1, MAX_LAYERS),
            ("dim_feedforward", self.dim_feedforward, 1, MAX_DIM),
            ("num_levels", self.num_levels, 3, MAX_LEVELS),
            ("enc_points", self.enc_points, 1, MAX_POINTS),
            ("dec_points", self.dec_points, 1, MAX_POINTS),
            ("num_queries", self.num_queries, 1, MAX_QUERIES),
            ("num_classes", self.num_classes, 1, MAX_CLASSES),
            ("backbone_width", self.backbone_width, 1, 256),
            ("input height", self.input_size[0], MIN_INPUT_SIDE, MAX_INPUT_SIDE),
            ("input width", self.input_size[1], MIN_INPUT_SIDE, MAX_INPUT_SIDE),
            ("gn_groups", self.gn_groups, 1, MAX_DIM),
        ];
        for (what, v, lo, hi) in caps {
            if v < lo || v > hi {
                return Err(LoadError::Limit { what, value: v, limit: if v < lo { lo } else { hi } });
            }
        }
        for b in self.backbone_blocks {
            if b == 0 || b > 64 {
                return bad("backbone_blocks must be 1..=64 each");
            }
        }
        let blocks: usize = self.backbone_blocks.iter().sum();
        if blocks > MAX_BACKBONE_BLOCKS {
            return Err(LoadError::Limit {
                what: "ResNet blocks (all stages)",
                value: blocks,
                limit: MAX_BACKBONE_BLOCKS,
            });
        }
        if !self.d_model.is_multiple_of(self.nheads) {
            return bad("d_model must be a multiple of nheads");
        }
        if !self.d_model.is_multiple_of(4) {
            return bad("d_model must be a multiple of 4 (sine embeddings interleave sin/cos)");
        }
        if !self.d_model.is_multiple_of(self.gn_groups) {
            return bad("d_model must be a multiple of gn_groups");
        }
        if self.num_select == 0 {
            return bad("num_select must be at least 1");
        }
        let tokens = self.num_tokens();
        if self.num_queries > tokens {
            return bad("num_queries exceeds the number of encoder tokens");
        }
        if (self.modules.rpfm || self.modules.paqi) && !self.modules.priority_head {
            return bad("RPFM and PAQI need the priority head");
        }
        let [hp, wp] = self.priority_grid;
        if hp == 0 || wp == 0 || hp > MAX_GRID_SIDE || wp > MAX_GRID_SIDE {
            return Err(LoadError::Limit { what: "priority grid side", value: hp.max(wp), limit: MAX_GRID_SIDE });
        }
        if self.modules.paqi {
            let p = &self.paqi;
            if p.k == 0 || p.r == 0 || p.k > MAX_PAQI || p.r > MAX_PAQI {
                return Err(LoadError::Limit { what: "PAQI K or R", value: p.k.max(p.r), limit: MAX_PAQI });
            }
            if p.k > hp.saturating_mul(wp) {
                return bad("PAQI K exceeds the priority grid");
            }
            if !(p.gate_max.is_finite() && p.gate_entropy.is_finite() && p.gate_ratio.is_finite()) {
                return bad("PAQI gate thresholds must be finite");
            }
        }
        for s in self.std {
            if !(s.is_finite() && s != 0.0) {
                return bad("std must be finite and non-zero");
            }
        }
        if self.mean.iter().any(|m| !m.is_finite()) || !self.pe_temperature.is_finite() || self.pe_temperature <= 0.0 {
            return bad("mean and pe_temperature must be finite (temperature > 0)");
        }
        if let Some([lo, hi]) = self.u16_window {
            if !(lo.is_finite() && hi.is_finite() && hi > lo) {
                return bad("u16_window must be finite with hi > lo");
            }
        }
        Ok(())
    }
}

/// One tensor of a converted file.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorSpec {
    /// Name in the converted file (fixed capacity: the table is walked
    /// without an allocator, see [`SpecIter`]).
    pub name: Name,
    /// Shape, row-major.
    pub shape: Dims,
    /// How the model uses it (what a prepacked file stores in its place,
    /// see [`packed`]).
    pub role: Role,
}

/// How the model reads a tensor of the table: what decides its prepacked
/// form ([`packed::packed_specs`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Values read as they are (norms, embeddings, scalars).
    Values,
    /// A convolution weight `[c_out, c_in, k, k]` with the stride and pad
    /// of its layer: the GEMM's `A`; its bias follows.
    Conv { stride: usize, pad: usize },
    /// A linear weight `[out, in]` heading `stack` consecutive linear
    /// layers (weight, bias pairs) over the same input, packed as one
    /// GEMM `B` with their outputs side by side (1: alone); 0: a member
    /// of the stack before it. Its bias follows.
    Linear { stack: usize },
    /// A weight `[out, in]` split by rows into two GEMM `B` operands of
    /// `first` and `out - first` columns (attention's `in_proj`: q and k
    /// together, v apart); its bias follows and splits likewise.
    Split { first: usize },
    /// The bias of the weight before it.
    Bias,
    /// The level embedding `[L, d]`: read only to build the position
    /// table `[S, d]`, which a prepacked file stores instead.
    LevelEmbed,
}

impl TensorSpec {
    /// Elements in the tensor.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// `args` written into a fixed-capacity name (the table's names are far
/// shorter than [`crate::error::NAME_CAP`]).
pub(crate) fn nm(args: fmt::Arguments<'_>) -> Name {
    let mut n = Name::new();
    let _ = fmt::Write::write_fmt(&mut n, args);
    n
}

/// Most tensors in one [`Group`] (a decoder layer has 22).
pub const GROUP_CAP: usize = 24;

/// The tensors of one group of the table, in file order: a ResNet block, a
/// projection, an encoder or decoder layer, a head. A weight and its bias
/// (and a linear stack) never straddle two groups, so the prepacked rule
/// ([`packed`]) applies group by group, and the table is generated one
/// group at a time without an allocator ([`SpecIter`]).
pub type Group = heapless::Vec<TensorSpec, GROUP_CAP>;

/// Fills a [`Group`] (a push beyond [`GROUP_CAP`] marks it broken, reported
/// as an error by [`spec_group`]: the table's own layout, never a file's).
struct Specs<'g> {
    v: &'g mut Group,
    overflow: bool,
}

impl Specs<'_> {
    fn push(&mut self, name: Name, shape: &[usize], role: Role) {
        self.overflow |= self.v.push(TensorSpec { name, shape: dims(shape), role }).is_err();
    }
    fn copy(&mut self, name: Name, shape: &[usize]) {
        self.push(name, shape, Role::Values);
    }
    fn linear(&mut self, prefix: &str, out: usize, inp: usize) {
        self.linear_in(prefix, out, inp, 1);
    }
    /// A linear layer whose weight has role `Linear { stack }`.
    fn linear_in(&mut self, prefix: &str, out: usize, inp: usize, stack: usize) {
        self.push(nm(format_args!("{prefix}.weight")), &[out, inp], Role::Linear { stack });
        self.push(nm(format_args!("{prefix}.bias")), &[out], Role::Bias);
    }
    fn norm(&mut self, prefix: &str, d: usize) {
        self.copy(nm(format_args!("{prefix}.weight")), &[d]);
        self.copy(nm(format_args!("{prefix}.bias")), &[d]);
    }
    fn conv_bias(&mut self, prefix: &str, out: usize, inp: usize, k: usize, stride: usize, pad: usize) {
        self.push(nm(format_args!("{prefix}.weight")), &[out, inp, k, k], Role::Conv { stride, pad });
        self.push(nm(format_args!("{prefix}.bias")), &[out], Role::Bias);
    }
    /// Convolution (no bias in PyTorch) with its frozen BN folded in by
    /// the converter: the weight, and the bias the folding creates.
    fn conv_bn(&mut self, conv: &str, out: usize, inp: usize, k: usize, stride: usize, pad: usize) {
        self.conv_bias(conv, out, inp, k, stride, pad);
    }
    fn mlp(&mut self, prefix: &str, dims: &[usize]) {
        for (j, w) in dims.windows(2).enumerate() {
            if let [i, o] = *w {
                self.linear(&nm(format_args!("{prefix}.layers.{j}")), o, i);
            }
        }
    }
    /// Multi-scale deformable attention: the offsets and the attention
    /// logits read the same query, so the model stacks them into one GEMM.
    fn msda(&mut self, prefix: &str, d: usize, heads: usize, levels: usize, points: usize) {
        self.linear_in(&nm(format_args!("{prefix}.sampling_offsets")), heads * levels * points * 2, d, 2);
        self.linear_in(&nm(format_args!("{prefix}.attention_weights")), heads * levels * points, d, 0);
        self.linear(&nm(format_args!("{prefix}.value_proj")), d, d);
        self.linear(&nm(format_args!("{prefix}.output_proj")), d, d);
    }
}

/// Name helpers shared by the loader and the converter.
pub mod names {
    use super::nm;
    use crate::error::Name;

    /// ResNet body prefix.
    pub const BODY: &str = "backbone.0.body";

    /// `backbone.0.body.layer{stage}.{block}` (stage 1..=4).
    pub fn block(stage: usize, block: usize) -> Name {
        nm(format_args!("{BODY}.layer{stage}.{block}"))
    }
    /// Encoder layer prefix.
    pub fn enc_layer(i: usize) -> Name {
        nm(format_args!("transformer.encoder.layers.{i}"))
    }
    /// Decoder layer prefix.
    pub fn dec_layer(i: usize) -> Name {
        nm(format_args!("transformer.decoder.layers.{i}"))
    }
    /// Box head used by decoder layer `i` in the converted file.
    pub fn bbox_head(i: usize, shared: bool) -> Name {
        nm(format_args!("bbox_embed.{}", if shared { 0 } else { i }))
    }
    /// Class head applied to the last decoder layer in the converted file.
    pub fn class_head(dec_layers: usize, shared: bool) -> Name {
        nm(format_args!("class_embed.{}", if shared { 0 } else { dec_layers.saturating_sub(1) }))
    }
    /// Input projection `l`: `.0` conv, `.1` GroupNorm.
    pub fn input_proj(l: usize) -> Name {
        nm(format_args!("input_proj.{l}"))
    }
}

/// Every tensor a converted file with this configuration holds, in file
/// order. Config must be validated first.
#[cfg(feature = "alloc")]
pub fn tensor_specs(cfg: &ModelConfig) -> Vec<TensorSpec> {
    let mut v = Vec::new();
    let mut it = SpecIter::new(cfg);
    // The table's groups fit GROUP_CAP (a test walks every configuration
    // shape), so the walk does not fail on a validated configuration.
    while let Ok(Some(t)) = it.next_spec() {
        v.push(t);
    }
    v
}

/// The table one tensor at a time, without an allocator: [`tensor_specs`]
/// as an iterator holding one [`Group`].
#[derive(Debug, Clone)]
pub struct SpecIter {
    cfg: ModelConfig,
    /// The next group to generate.
    group: usize,
    buf: Group,
    pos: usize,
}

impl SpecIter {
    /// The table of `cfg` (validated; a copy is kept).
    pub fn new(cfg: &ModelConfig) -> Self {
        Self { cfg: cfg.clone(), group: 0, buf: Group::new(), pos: 0 }
    }

    /// The configuration whose table this is.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The next group of the table (`None` after the last).
    pub fn next_group(&mut self) -> Result<Option<&Group>, LoadError> {
        self.buf.clear();
        self.pos = 0;
        // Groups may be empty (a module the configuration lacks).
        loop {
            let more = spec_group(&self.cfg, self.group, &mut self.buf)?;
            self.group = self.group.saturating_add(1);
            if !more {
                return Ok(None);
            }
            if !self.buf.is_empty() {
                return Ok(Some(&self.buf));
            }
        }
    }

    /// The next tensor of the table (`None` after the last).
    pub fn next_spec(&mut self) -> Result<Option<TensorSpec>, LoadError> {
        if self.pos >= self.buf.len() && self.next_group()?.is_none() {
            return Ok(None);
        }
        let t = self.buf.get(self.pos).cloned();
        self.pos = self.pos.saturating_add(1);
        Ok(t)
    }
}

/// Fill `out` with group `g` of the table; `false` when `g` is past the
/// last group. The groups, in file order: the ResNet stem, each bottleneck
/// block, each input projection, the priority head with RPFM's gamma and
/// the level embedding, each encoder layer, the two-stage heads with the
/// query embeddings (and PAQI's), each decoder layer, the decoder's norm
/// and reference-point head, each box head, the class head.
pub fn spec_group(cfg: &ModelConfig, g: usize, out: &mut Group) -> Result<bool, LoadError> {
    out.clear();
    let mut s = Specs { v: out, overflow: false };
    let d = cfg.d_model;
    let w = cfg.backbone_width;
    let blocks: usize = cfg.backbone_blocks.iter().sum();
    let heads = if cfg.shared_heads { 1 } else { cfg.dec_layers };
    // Group index -> (section, index within it).
    let sections = [1, blocks, cfg.num_levels, 1, cfg.enc_layers, 1, cfg.dec_layers, 1, heads, 1];
    let mut rest = g;
    let mut section = None;
    for (k, &n) in sections.iter().enumerate() {
        if rest < n {
            section = Some((k, rest));
            break;
        }
        rest -= n;
    }
    let Some((section, i)) = section else { return Ok(false) };
    match section {
        // ResNet-50 body with folded BN.
        0 => s.conv_bn(&nm(format_args!("{}.conv1", names::BODY)), w, 3, 7, 2, 3),
        1 => {
            // Block i: stage si, block b (the stride of a stage's first
            // block sits on its 3x3 and on the downsample branch, as in
            // torchvision's ResNet-50 v1.5).
            let (mut si, mut b) = (0usize, i);
            while cfg.backbone_blocks.get(si).is_some_and(|&nb| b >= nb) {
                b -= cfg.backbone_blocks.get(si).copied().unwrap_or(0);
                si += 1;
            }
            let planes = w << si;
            let inplanes = if b > 0 {
                planes * 4
            } else if si == 0 {
                w
            } else {
                planes * 2
            };
            let p = names::block(si + 1, b);
            let st = if b == 0 && si > 0 { 2 } else { 1 };
            s.conv_bn(&nm(format_args!("{p}.conv1")), planes, inplanes, 1, 1, 0);
            s.conv_bn(&nm(format_args!("{p}.conv2")), planes, planes, 3, st, 1);
            s.conv_bn(&nm(format_args!("{p}.conv3")), planes * 4, planes, 1, 1, 0);
            if b == 0 {
                s.conv_bn(&nm(format_args!("{p}.downsample.0")), planes * 4, inplanes, 1, st, 0);
            }
        }
        2 => {
            // Input projections: 1x1 for the backbone levels, 3x3 s2 for
            // extra ones (the first reads layer4, the next the one before).
            let chans = cfg.backbone_channels();
            let p = names::input_proj(i);
            if let Some(&c) = chans.get(i) {
                s.conv_bias(&nm(format_args!("{p}.0")), d, c, 1, 1, 0);
            } else {
                let inc = if i == chans.len() { chans.get(2).copied().unwrap_or(d) } else { d };
                s.conv_bias(&nm(format_args!("{p}.0")), d, inc, 3, 2, 1);
            }
            s.norm(&nm(format_args!("{p}.1")), d);
        }
        3 => {
            if cfg.modules.priority_head {
                s.conv_bias("priority_head.0", d, d, 3, 1, 1);
                s.norm("priority_head.1", d);
                s.conv_bias("priority_head.3", 1, d, 1, 1, 0);
            }
            if cfg.modules.rpfm {
                s.copy(nm(format_args!("rpfm.gamma")), &[cfg.num_levels]);
            }
            s.push(nm(format_args!("transformer.level_embed")), &[cfg.num_levels, d], Role::LevelEmbed);
        }
        4 => {
            let p = names::enc_layer(i);
            s.msda(&nm(format_args!("{p}.self_attn")), d, cfg.nheads, cfg.num_levels, cfg.enc_points);
            s.norm(&nm(format_args!("{p}.norm1")), d);
            s.linear(&nm(format_args!("{p}.linear1")), cfg.dim_feedforward, d);
            s.linear(&nm(format_args!("{p}.linear2")), d, cfg.dim_feedforward);
            s.norm(&nm(format_args!("{p}.norm2")), d);
        }
        5 => {
            s.linear("transformer.enc_output", d, d);
            s.norm("transformer.enc_output_norm", d);
            s.linear("transformer.enc_out_class_embed", cfg.num_classes, d);
            s.mlp("transformer.enc_out_bbox_embed", &[d, d, d, 4]);
            s.copy(nm(format_args!("transformer.tgt_embed.weight")), &[cfg.num_queries, d]);
            if cfg.modules.paqi {
                s.copy(nm(format_args!("paqi.anchor_embed.weight")), &[cfg.paqi.k * cfg.paqi.r, d]);
                s.copy(nm(format_args!("paqi.type_embed.weight")), &[1, d]);
                s.copy(nm(format_args!("paqi.size_priors")), &[cfg.paqi.r, 2]);
            }
        }
        6 => {
            let p = names::dec_layer(i);
            s.msda(&nm(format_args!("{p}.cross_attn")), d, cfg.nheads, cfg.num_levels, cfg.dec_points);
            s.norm(&nm(format_args!("{p}.norm1")), d);
            s.push(nm(format_args!("{p}.self_attn.in_proj_weight")), &[3 * d, d], Role::Split { first: 2 * d });
            s.push(nm(format_args!("{p}.self_attn.in_proj_bias")), &[3 * d], Role::Bias);
            s.linear(&nm(format_args!("{p}.self_attn.out_proj")), d, d);
            s.norm(&nm(format_args!("{p}.norm2")), d);
            s.linear(&nm(format_args!("{p}.linear1")), cfg.dim_feedforward, d);
            s.linear(&nm(format_args!("{p}.linear2")), d, cfg.dim_feedforward);
            s.norm(&nm(format_args!("{p}.norm3")), d);
        }
        7 => {
            s.norm("transformer.decoder.norm", d);
            s.mlp("transformer.decoder.ref_point_head", &[2 * d, d, d]);
        }
        // Decoder heads: the shared box head (or one per layer) and the
        // class head of the last layer (the converter merges DINO's alias
        // names).
        8 => s.mlp(&names::bbox_head(i, cfg.shared_heads), &[d, d, d, 4]),
        _ => s.linear(&names::class_head(cfg.dec_layers, cfg.shared_heads), cfg.num_classes, d),
    }
    if s.overflow {
        return Err(LoadError::Config { what: "tensor table: a group holds more than GROUP_CAP tensors" });
    }
    Ok(true)
}

/// Parse the config JSON stored in a file's metadata (unescaped), without
/// allocating: one JSON object, nothing but whitespace after it.
pub fn parse_config(json: &str) -> Result<ModelConfig, LoadError> {
    let bad = LoadError::Metadata { what: "config JSON does not parse" };
    let (cfg, used): (ModelConfig, usize) = serde_json_core::from_str(json).map_err(|_| bad.clone())?;
    if !json.get(used..).is_some_and(|rest| rest.trim().is_empty()) {
        return Err(bad);
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Serialize a config for a file's metadata.
#[cfg(feature = "alloc")]
pub fn config_json(cfg: &ModelConfig) -> String {
    // Serializing plain data with finite floats cannot fail; fall back to an
    // empty object (rejected at load) rather than panic.
    serde_json::to_string(cfg).unwrap_or_default()
}
