//! The conversion: derive the configuration from the shapes, plan every
//! output tensor from [`engine_core::format::tensor_specs`], check that every
//! source tensor is used (or known to be droppable), fold frozen BatchNorm in
//! f64, and write the safetensors file.

use std::collections::{BTreeMap, HashSet};
use std::fmt;
use std::io::Write;

use engine_core::format::{
    self, names, tensor_specs, ModelConfig, Modules, PaqiConfig, TensorSpec, WeightDtype, FORMAT_NAME, META_CONFIG,
    META_FORMAT,
};

use crate::origin::{origin, Origin, BN_EPS};
use sha2::{Digest, Sha256};

use crate::error::ConvertError;
use crate::keymap::KeyMap;
use crate::pth::PthLimits;
use crate::source::{read_pth, read_safetensors, InputKind, SourceSelect, SrcTensor, StateDict};
use crate::validate::check_converted_header;

/// Metadata key: file name of the checkpoint the file was converted from.
pub const META_SOURCE: &str = "gaze_detr.source";
/// Metadata key: comma-separated names of the source tensors that were dropped.
pub const META_DROPPED: &str = "gaze_detr.dropped";
/// Metadata key: the converter that wrote the file.
pub const META_CONVERTER: &str = "gaze_detr.converter";

/// Attention heads assumed when `--nheads` is not given (DINO's default):
/// the shapes only determine heads * levels * points.
pub const DEFAULT_NHEADS: usize = 8;

/// Everything the shapes do not determine, plus how to read the input.
#[derive(Clone, Debug)]
pub struct ConvertOptions {
    /// Output weight dtype.
    pub dtype: WeightDtype,
    /// Model input (H, W).
    pub input_size: [usize; 2],
    /// Detections kept by post-processing.
    pub num_select: usize,
    /// Which dict of a `.pth` is the state dict.
    pub select: SourceSelect,
    /// Attention heads; `None`: [`DEFAULT_NHEADS`], with a warning.
    pub nheads: Option<usize>,
    /// PAQI suppression radius.
    pub paqi_radius: usize,
    /// PAQI gate on/off.
    pub paqi_gate: bool,
    /// Gate: minimum max(P).
    pub gate_max: f32,
    /// Gate: maximum normalized entropy.
    pub gate_entropy: f32,
    /// Gate: minimum top1/top2.
    pub gate_ratio: f32,
    /// Priority grid (Hp, Wp).
    pub priority_grid: [usize; 2],
    /// Normalization mean.
    pub mean: [f32; 3],
    /// Normalization std.
    pub std: [f32; 3],
    /// 16-bit frames: `(lo, hi)` mapped to 0..1.
    pub u16_window: Option<[f32; 2]>,
    /// GroupNorm groups (not derivable from shapes; DINO: 32).
    pub gn_groups: usize,
    /// Sine position-embedding temperature (DINO: 20).
    pub pe_temperature: f32,
    /// Source key renaming, applied before anything else.
    pub key_map: KeyMap,
    /// Ignore (and report) unknown source tensors instead of failing.
    pub allow_unknown: bool,
    /// Name of the input file, stored in the metadata.
    pub source_name: Option<String>,
    /// Caps of the `.pth` reader.
    pub pth_limits: PthLimits,
    /// Tensor layout of the output (`--layout`).
    pub layout: WeightLayout,
}

/// How the output file stores its tensors.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WeightLayout {
    /// PyTorch layouts (OIHW, `[out, in]`), decoded and packed at load.
    #[default]
    Plain,
    /// Prepacked (`engine_core::format::packed`): the kernels' panels,
    /// read in place by the engine (no weight copied or allocated at load);
    /// `winograd`: with the Winograd filters where the engine uses them
    /// (f32 files; 16/9 of those convolutions' bytes more).
    Packed { winograd: bool },
}

impl Default for ConvertOptions {
    fn default() -> Self {
        let p = ModelConfig::paper(Modules::default());
        let q = PaqiConfig::default();
        Self {
            dtype: WeightDtype::F32,
            input_size: p.input_size,
            num_select: p.num_select,
            select: SourceSelect::Auto,
            nheads: None,
            paqi_radius: q.radius,
            paqi_gate: q.gate,
            gate_max: q.gate_max,
            gate_entropy: q.gate_entropy,
            gate_ratio: q.gate_ratio,
            priority_grid: p.priority_grid,
            mean: p.mean,
            std: p.std,
            u16_window: p.u16_window,
            gn_groups: p.gn_groups,
            pe_temperature: p.pe_temperature,
            key_map: KeyMap::default(),
            allow_unknown: false,
            source_name: None,
            pth_limits: PthLimits::default(),
            layout: WeightLayout::Plain,
        }
    }
}

/// A source tensor that is not in the output, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Dropped {
    /// Source name (after the key map).
    pub name: String,
    /// Why it is not needed for inference.
    pub reason: &'static str,
}

/// What a conversion did.
#[derive(Clone, Debug, Default)]
pub struct Report {
    /// Input kind.
    pub input_kind: Option<InputKind>,
    /// Top-level key the state dict came from (`.pth`), when chosen by name.
    pub selected: Option<String>,
    /// The wrapper prefixes stripped from every key (empty: none).
    pub stripped_prefix: String,
    /// Tensors in the source state dict.
    pub source_tensors: usize,
    /// Tensors written.
    pub output_tensors: usize,
    /// BatchNorms folded into their convolution.
    pub folded_batchnorms: usize,
    /// `(kept, alias)` pairs found identical and stored once.
    pub merged_aliases: Vec<(String, String)>,
    /// Known non-inference tensors left out.
    pub dropped: Vec<Dropped>,
    /// Unknown tensors ignored under `allow_unknown`.
    pub ignored_unknown: Vec<String>,
    /// Anything else worth telling the user.
    pub warnings: Vec<String>,
    /// Size of the written file.
    pub output_bytes: usize,
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(k) = self.input_kind {
            write!(f, "input: {k}")?;
            if let Some(s) = &self.selected {
                write!(f, ", state dict under `{s}`")?;
            }
            if !self.stripped_prefix.is_empty() {
                write!(f, ", `{}` prefix stripped", self.stripped_prefix)?;
            }
            writeln!(f)?;
        }
        writeln!(
            f,
            "tensors: {} in the source, {} written ({} BatchNorms folded, {} alias copies merged, {} dropped)",
            self.source_tensors,
            self.output_tensors,
            self.folded_batchnorms,
            self.merged_aliases.len(),
            self.dropped.len()
        )?;
        for d in &self.dropped {
            writeln!(f, "  dropped `{}`: {}", d.name, d.reason)?;
        }
        for n in &self.ignored_unknown {
            writeln!(f, "  warning: ignored unknown tensor `{n}`")?;
        }
        for w in &self.warnings {
            writeln!(f, "  warning: {w}")?;
        }
        write!(f, "output: {} bytes", self.output_bytes)
    }
}

/// The result of a conversion.
#[derive(Clone, Debug)]
pub struct Converted {
    /// The converted safetensors file.
    pub bytes: Vec<u8>,
    /// Its configuration (also in its metadata).
    pub config: ModelConfig,
    /// What happened.
    pub report: Report,
}

/// Hex SHA-256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// Reads any supported input into a state dict (no key map applied yet).
pub fn read_source<'a>(input: &'a [u8], kind: InputKind, opts: &ConvertOptions) -> Result<StateDict<'a>, ConvertError> {
    match kind {
        InputKind::Pth => read_pth(input, &opts.select, &opts.pth_limits),
        InputKind::Safetensors => read_safetensors(input),
    }
}

/// Converts a checkpoint held in memory.
pub fn convert(input: &[u8], kind: InputKind, opts: &ConvertOptions) -> Result<Converted, ConvertError> {
    let sha = sha256_hex(input);
    let sd = read_source(input, kind, opts)?;
    convert_state_dict(sd, sha, opts)
}

/// Converts an already read state dict (lets a caller free the input bytes
/// of a `.pth` before the output is built). `source_sha256` is the hex
/// SHA-256 of the input file.
pub fn convert_state_dict(
    sd: StateDict<'_>,
    source_sha256: String,
    opts: &ConvertOptions,
) -> Result<Converted, ConvertError> {
    let (config, report, bytes) = convert_with(sd, source_sha256, opts, |total| {
        let mut v = Vec::new();
        v.try_reserve_exact(total)
            .map_err(|_| ConvertError::Io { reason: format!("cannot allocate {total} bytes for the output") })?;
        Ok(v)
    })?;
    // Cheap self-check of what was written (header, names, shapes, dtypes).
    check_converted_header(&bytes)?;
    let bytes = match opts.layout {
        WeightLayout::Plain => bytes,
        WeightLayout::Packed { winograd } => prepack(&bytes, winograd)?,
    };
    Ok(Converted { bytes, config, report })
}

/// A converted (plain) weight file prepacked: the same weights in the
/// layout the engine's kernels read, so the engine borrows them in place
/// (`engine_core::format::packed`). Built by the engine's own loaders
/// (`engine_core::Model::prepack`), so a model from the result computes
/// bit for bit what one from `plain` computes.
pub fn prepack(plain: &[u8], winograd: bool) -> Result<Vec<u8>, ConvertError> {
    Ok(engine_core::Model::prepack(plain, winograd)?)
}

/// Like [`convert_state_dict`], but streams the file into `out` tensor by
/// tensor instead of building it in memory (peak memory: the source plus
/// one tensor). Nothing is written before every name and shape checked out;
/// on a later error (a value check) `out` holds a partial file.
pub fn convert_state_dict_to<W: Write>(
    sd: StateDict<'_>,
    source_sha256: String,
    opts: &ConvertOptions,
    out: W,
) -> Result<(ModelConfig, Report, W), ConvertError> {
    convert_with(sd, source_sha256, opts, |_| Ok(out))
}

fn convert_with<W: Write>(
    mut sd: StateDict<'_>,
    source_sha256: String,
    opts: &ConvertOptions,
    open: impl FnOnce(usize) -> Result<W, ConvertError>,
) -> Result<(ModelConfig, Report, W), ConvertError> {
    if is_converted(&sd) {
        return Err(ConvertError::AlreadyConverted);
    }
    sd.apply_key_map(&opts.key_map)?;
    let mut report = Report {
        input_kind: sd.kind,
        selected: sd.selected.clone(),
        stripped_prefix: sd.stripped_prefix.clone(),
        source_tensors: sd.len(),
        ..Default::default()
    };
    if sd.kind == Some(InputKind::Safetensors) && opts.select != SourceSelect::Auto {
        report.warnings.push("--select only applies to .pth checkpoints; ignored".into());
    }
    if opts.nheads.is_none() {
        report.warnings.push(format!(
            "nheads is not derivable from the shapes; assumed {DEFAULT_NHEADS} (DINO default); pass --nheads if the model differs"
        ));
    }
    let mut cfg = derive_config(&sd, opts).map_err(|e| explain_missing(e, &sd))?;
    cfg.source_sha256 = source_sha256.as_str().try_into().ok();
    let specs = tensor_specs(&cfg);
    let plan = plan(&sd, &cfg, &specs, opts, &mut report).map_err(|e| explain_missing(e, &sd))?;
    // f16: each tensor's exponent from its largest magnitude (a first pass
    // over the values; the header that records them precedes the data).
    let exps = match cfg.dtype {
        WeightDtype::F32 => Vec::new(),
        WeightDtype::F16 => {
            let mut scratch = Report::default();
            plan.iter()
                .map(|step| {
                    Ok(format::f16_exponent(values(step, &mut scratch)?.iter().fold(0.0f64, |m, v| m.max(v.abs()))))
                })
                .collect::<Result<Vec<i32>, ConvertError>>()?
        }
    };
    let head = header(&cfg, &specs, &exps, opts, &report)?;
    let data_len: usize = specs.iter().map(|s| s.numel() * dtype_tag(cfg.dtype).1).sum();
    let total = 8 + head.len() + data_len;
    let mut out = open(total)?;
    write_data(&cfg, &specs, &plan, &exps, &head, &mut out, &mut report)?;
    report.output_tensors = specs.len();
    report.output_bytes = total;
    Ok((cfg, report, out))
}

/// Everything `convert` checks, with the output thrown away: names,
/// shapes, dtypes, finite values, identical aliases, BatchNorm folding and
/// the f16 range (the conversion itself, written to [`std::io::sink`]), so
/// `inspect` says "convertible" exactly when `convert` succeeds. The key
/// map is applied first.
pub fn check_state_dict(sd: StateDict<'_>, opts: &ConvertOptions) -> Result<(ModelConfig, Report), ConvertError> {
    let (cfg, report, _) = convert_state_dict_to(sd, String::new(), opts, std::io::sink())?;
    Ok((cfg, report))
}

/// Whether a state dict is a converted gaze-detr file.
pub fn is_converted(sd: &StateDict<'_>) -> bool {
    sd.metadata.as_ref().is_some_and(|m| m.contains_key(META_FORMAT))
}

fn need<'s, 'a>(sd: &'s StateDict<'a>, name: &str) -> Result<&'s SrcTensor<'a>, ConvertError> {
    sd.get(name).ok_or_else(|| ConvertError::missing(vec![name.to_owned()]))
}

/// The first path component of every name a gaze-detr checkpoint uses
/// (every module on, aliases and training-only tensors included).
fn known_roots() -> HashSet<String> {
    let cfg = ModelConfig::paper(Modules { priority_head: true, rpfm: true, paqi: true });
    let root = |n: &str| n.split('.').next().unwrap_or_default().to_owned();
    let mut roots: HashSet<String> = crate::origin::TRAINING_ONLY_PREFIXES.iter().map(|p| root(p)).collect();
    for s in tensor_specs(&cfg) {
        roots.insert(root(&s.name));
        match &origin(&s, &cfg) {
            Origin::Copy { name, aliases } => roots.extend(std::iter::once(name).chain(aliases).map(|n| root(n))),
            Origin::FoldedConvWeight { conv, bn } => roots.extend([root(conv), root(bn)]),
            Origin::FoldedConvBias { bn } => {
                roots.insert(root(bn));
            }
        }
    }
    roots
}

/// A `Missing` error with the source keys no known name accounts for and,
/// when one of them is a missing name under a prefix, the `--key-map` rule
/// that strips it.
pub(crate) fn explain_missing(e: ConvertError, sd: &StateDict<'_>) -> ConvertError {
    let ConvertError::Missing { names, .. } = e else { return e };
    let roots = known_roots();
    let unrecognised: Vec<String> = sd
        .tensors()
        .iter()
        .map(|t| t.name.clone())
        .filter(|n| !roots.contains(n.split('.').next().unwrap_or_default()))
        .collect();
    let suggested_map = names.first().and_then(|m| {
        unrecognised.iter().find_map(|k| {
            let prefix = k.strip_suffix(m.as_str())?;
            (prefix.ends_with('.') && prefix.len() > 1).then(|| (prefix.to_owned(), String::new()))
        })
    });
    ConvertError::Missing { names, unrecognised, suggested_map }
}

/// The shape of `name`, which must have `rank` dimensions.
fn dims(sd: &StateDict<'_>, name: &str, rank: usize) -> Result<Vec<usize>, ConvertError> {
    let t = need(sd, name)?;
    if t.shape.len() != rank {
        return Err(ConvertError::Rank { name: name.to_owned(), expected: rank, found: t.shape.clone() });
    }
    Ok(t.shape.clone())
}

/// 1 + the largest index `i` of keys `{prefix}{i}.…` (0 when none).
fn count_indexed(sd: &StateDict<'_>, prefix: &str) -> usize {
    sd.tensors()
        .iter()
        .filter_map(|t| t.name.strip_prefix(prefix))
        .filter_map(|rest| rest.split('.').next())
        .filter_map(|i| i.parse::<usize>().ok())
        .map(|i| i.saturating_add(1))
        .max()
        .unwrap_or(0)
}

/// `rows / (nheads * levels)`, which must divide exactly.
fn points(sd: &StateDict<'_>, name: &str, nheads: usize, levels: usize) -> Result<usize, ConvertError> {
    let rows = dims(sd, name, 2)?[0];
    let hl = nheads.checked_mul(levels).filter(|&x| x > 0).ok_or_else(|| ConvertError::Derive {
        reason: format!("nheads ({nheads}) * levels ({levels}) is zero or overflows"),
    })?;
    if rows % hl != 0 || rows == 0 {
        return Err(ConvertError::Derive {
            reason: format!(
                "`{name}` has {rows} rows, not a positive multiple of nheads * levels = {nheads} * {levels}; is --nheads right?"
            ),
        });
    }
    Ok(rows / hl)
}

/// The copy of decoder head `{head}.{i}.{tail}` under either DINO name.
fn head_copy<'s, 'a>(sd: &'s StateDict<'a>, head: &str, i: usize, tail: &str) -> Option<&'s SrcTensor<'a>> {
    sd.get(&format!("{head}.{i}.{tail}")).or_else(|| sd.get(&format!("transformer.decoder.{head}.{i}.{tail}")))
}

/// True when every decoder layer's box and class head equals layer 0's
/// (where both copies exist).
fn detect_shared_heads(sd: &StateDict<'_>, dec_layers: usize) -> Result<bool, ConvertError> {
    let mut tails: Vec<(&str, String)> = Vec::new();
    for j in 0..3 {
        for wb in ["weight", "bias"] {
            tails.push(("bbox_embed", format!("layers.{j}.{wb}")));
        }
    }
    for wb in ["weight", "bias"] {
        tails.push(("class_embed", wb.to_owned()));
    }
    for i in 1..dec_layers {
        for (head, tail) in &tails {
            if let (Some(a), Some(b)) = (head_copy(sd, head, 0, tail), head_copy(sd, head, i, tail)) {
                if !a.same_values(b)? {
                    return Ok(false);
                }
            }
        }
    }
    Ok(true)
}

/// Derives every size from the tensor shapes (names after the key map) and
/// takes the rest from the options; the result is validated.
pub fn derive_config(sd: &StateDict<'_>, opts: &ConvertOptions) -> Result<ModelConfig, ConvertError> {
    let nheads = opts.nheads.unwrap_or(DEFAULT_NHEADS);
    if nheads == 0 {
        return Err(ConvertError::Option { reason: "--nheads must be at least 1".into() });
    }
    let tgt = dims(sd, "transformer.tgt_embed.weight", 2)?;
    let (num_queries, d_model) = (tgt[0], tgt[1]);
    let num_classes = dims(sd, "transformer.enc_out_class_embed.weight", 2)?[0];
    let num_levels = dims(sd, "transformer.level_embed", 2)?[0];
    let enc_layers = count_indexed(sd, "transformer.encoder.layers.");
    let dec_layers = count_indexed(sd, "transformer.decoder.layers.");
    if dec_layers == 0 {
        return Err(ConvertError::missing(vec!["transformer.decoder.layers.0.*".into()]));
    }
    let dim_feedforward = if enc_layers > 0 {
        dims(sd, "transformer.encoder.layers.0.linear1.weight", 2)?[0]
    } else {
        dims(sd, "transformer.decoder.layers.0.linear1.weight", 2)?[0]
    };
    let dec_points =
        points(sd, "transformer.decoder.layers.0.cross_attn.attention_weights.weight", nheads, num_levels)?;
    let enc_points = if enc_layers > 0 {
        points(sd, "transformer.encoder.layers.0.self_attn.attention_weights.weight", nheads, num_levels)?
    } else {
        dec_points
    };
    let backbone_width = dims(sd, &format!("{}.conv1.weight", names::BODY), 4)?[0];
    let mut backbone_blocks = [0usize; 4];
    for (s, b) in backbone_blocks.iter_mut().enumerate() {
        *b = count_indexed(sd, &format!("{}.layer{}.", names::BODY, s + 1));
        if *b == 0 {
            return Err(ConvertError::missing(vec![format!("{}.0.conv1.weight", names::block(s + 1, 0))]));
        }
    }
    let modules = Modules {
        priority_head: sd.contains("priority_head.0.weight"),
        rpfm: sd.contains("rpfm.gamma"),
        paqi: sd.contains("paqi.anchor_embed.weight"),
    };
    let mut paqi = PaqiConfig {
        radius: opts.paqi_radius,
        gate: opts.paqi_gate,
        gate_max: opts.gate_max,
        gate_entropy: opts.gate_entropy,
        gate_ratio: opts.gate_ratio,
        ..PaqiConfig::default()
    };
    if modules.paqi {
        let r = dims(sd, "paqi.size_priors", 2)?[0];
        let rows = dims(sd, "paqi.anchor_embed.weight", 2)?[0];
        if r == 0 || rows == 0 || rows % r != 0 {
            return Err(ConvertError::Derive {
                reason: format!("`paqi.anchor_embed.weight` has {rows} rows, not a positive multiple of R = {r} (rows of `paqi.size_priors`)"),
            });
        }
        paqi.r = r;
        paqi.k = rows / r;
    }
    let shared_heads = detect_shared_heads(sd, dec_layers)?;
    let cfg = ModelConfig {
        d_model,
        nheads,
        enc_layers,
        dec_layers,
        dim_feedforward,
        num_levels,
        enc_points,
        dec_points,
        num_queries,
        num_classes,
        backbone_width,
        backbone_blocks,
        input_size: opts.input_size,
        pe_temperature: opts.pe_temperature,
        num_select: opts.num_select,
        mean: opts.mean,
        std: opts.std,
        u16_window: opts.u16_window,
        modules,
        priority_grid: opts.priority_grid,
        paqi,
        gn_groups: opts.gn_groups,
        shared_heads,
        dtype: opts.dtype,
        source_sha256: None,
        ..ModelConfig::paper(modules)
    };
    cfg.validate()?;
    Ok(cfg)
}

/// A frozen BatchNorm's four tensors.
#[derive(Debug)]
struct Bn<'s, 'a> {
    prefix: String,
    weight: &'s SrcTensor<'a>,
    bias: &'s SrcTensor<'a>,
    mean: &'s SrcTensor<'a>,
    var: &'s SrcTensor<'a>,
}

impl Bn<'_, '_> {
    /// `gamma / sqrt(var + eps)` per channel, in f64.
    fn scale(&self) -> Result<Vec<f64>, ConvertError> {
        let (g, v) = (self.weight.to_f64()?, self.var.to_f64()?);
        g.iter()
            .zip(&v)
            .enumerate()
            .map(|(c, (&g, &v))| {
                let d = v + BN_EPS;
                if d > 0.0 {
                    Ok(g / d.sqrt())
                } else {
                    Err(ConvertError::BadBatchNorm {
                        name: self.prefix.clone(),
                        reason: format!("running_var[{c}] + eps = {d} is not positive"),
                    })
                }
            })
            .collect()
    }
}

/// Where one output tensor's values come from.
#[derive(Debug)]
enum Step<'s, 'a> {
    Copy { src: &'s SrcTensor<'a>, aliases: Vec<&'s SrcTensor<'a>> },
    FoldWeight { conv: &'s SrcTensor<'a>, bn: Bn<'s, 'a> },
    FoldBias { bn: Bn<'s, 'a> },
}

fn check_shape(t: &SrcTensor<'_>, expected: &[usize]) -> Result<(), ConvertError> {
    if t.shape != expected {
        return Err(ConvertError::Shape { name: t.name.clone(), expected: expected.to_vec(), found: t.shape.clone() });
    }
    Ok(())
}

/// The four tensors of BatchNorm `bn` with `c` channels; missing ones are
/// added to `missing` (and `None` returned).
fn lookup_bn<'s, 'a>(
    sd: &'s StateDict<'a>,
    bn: &str,
    c: usize,
    missing: &mut Vec<String>,
    used: &mut HashSet<&'s str>,
) -> Result<Option<Bn<'s, 'a>>, ConvertError> {
    let mut get = |field: &str| {
        let n = format!("{bn}.{field}");
        let t = sd.get(&n);
        if t.is_none() {
            missing.push(n);
        }
        t
    };
    let (w, b, m, v) = (get("weight"), get("bias"), get("running_mean"), get("running_var"));
    let (Some(w), Some(b), Some(m), Some(v)) = (w, b, m, v) else { return Ok(None) };
    for t in [w, b, m, v] {
        check_shape(t, &[c])?;
        used.insert(&t.name);
    }
    Ok(Some(Bn { prefix: bn.to_string(), weight: w, bias: b, mean: m, var: v }))
}

/// Checks names and shapes of everything before any value is touched.
fn plan<'s, 'a>(
    sd: &'s StateDict<'a>,
    cfg: &ModelConfig,
    specs: &'s [TensorSpec],
    opts: &ConvertOptions,
    report: &mut Report,
) -> Result<Vec<Step<'s, 'a>>, ConvertError> {
    let mut used: HashSet<&str> = HashSet::new();
    let mut missing: Vec<String> = Vec::new();
    let mut steps = Vec::with_capacity(specs.len());
    let mut folded_bns: Vec<String> = Vec::new();

    let out_channels = |spec: &TensorSpec| spec.shape.first().copied().unwrap_or(0);

    for spec in specs {
        match &origin(spec, cfg) {
            Origin::Copy { name, aliases } => {
                let mut present = std::iter::once(name).chain(aliases).filter_map(|n| sd.get(n));
                let Some(src) = present.next() else {
                    missing.push(name.clone());
                    continue;
                };
                check_shape(src, &spec.shape)?;
                used.insert(&src.name);
                let aliases: Vec<_> = present.collect();
                for a in &aliases {
                    if a.shape != src.shape {
                        return Err(ConvertError::Shape {
                            name: a.name.clone(),
                            expected: src.shape.clone(),
                            found: a.shape.clone(),
                        });
                    }
                    used.insert(&a.name);
                }
                steps.push(Step::Copy { src, aliases });
            }
            Origin::FoldedConvWeight { conv, bn } => {
                let name = format!("{conv}.weight");
                let ct = sd.get(&name);
                if ct.is_none() {
                    missing.push(name);
                }
                let bn_ = lookup_bn(sd, bn, out_channels(spec), &mut missing, &mut used)?;
                let (Some(ct), Some(bn_)) = (ct, bn_) else { continue };
                check_shape(ct, &spec.shape)?;
                used.insert(&ct.name);
                folded_bns.push(bn.clone());
                steps.push(Step::FoldWeight { conv: ct, bn: bn_ });
            }
            Origin::FoldedConvBias { bn } => {
                if let Some(bn_) = lookup_bn(sd, bn, out_channels(spec), &mut missing, &mut used)? {
                    steps.push(Step::FoldBias { bn: bn_ });
                }
            }
        }
    }
    if !missing.is_empty() {
        let mut seen = HashSet::new();
        missing.retain(|n| seen.insert(n.clone()));
        return Err(ConvertError::missing(missing));
    }
    report.folded_batchnorms = folded_bns.len();

    // Every other source tensor must be known to be droppable.
    let aux_class_heads: Vec<String> = if cfg.shared_heads {
        Vec::new()
    } else {
        (0..cfg.dec_layers.saturating_sub(1))
            .flat_map(|i| [format!("class_embed.{i}."), format!("transformer.decoder.class_embed.{i}.")])
            .collect()
    };
    let bn_counters: HashSet<String> = folded_bns.iter().map(|bn| format!("{bn}.num_batches_tracked")).collect();
    let mut unknown = Vec::new();
    for t in sd.tensors() {
        if used.contains(t.name.as_str()) {
            continue;
        }
        let n = &t.name;
        let reason = if crate::origin::TRAINING_ONLY_PREFIXES.iter().any(|p| n.starts_with(p)) {
            Some("training only (denoising label embedding)")
        } else if bn_counters.contains(n) {
            Some("BatchNorm batch counter (unused by frozen BN)")
        } else if aux_class_heads.iter().any(|p| n.starts_with(p.as_str())) {
            Some("class head of an intermediate decoder layer (training losses only)")
        } else {
            None
        };
        match reason {
            Some(reason) => report.dropped.push(Dropped { name: n.clone(), reason }),
            None => unknown.push(n.clone()),
        }
    }
    if !unknown.is_empty() {
        unknown.sort();
        if !opts.allow_unknown {
            return Err(ConvertError::Unknown { names: unknown });
        }
        report.ignored_unknown = unknown;
    }
    Ok(steps)
}

fn dtype_tag(d: WeightDtype) -> (&'static str, usize) {
    match d {
        WeightDtype::F32 => ("F32", 4),
        WeightDtype::F16 => ("F16", 2),
    }
}

/// Appends `values` to `out` in the file dtype.
fn encode(name: &str, values: &[f64], dtype: WeightDtype, out: &mut Vec<u8>) -> Result<(), ConvertError> {
    match dtype {
        WeightDtype::F32 => {
            for &v in values {
                let x = v as f32;
                if !x.is_finite() {
                    return Err(ConvertError::NonFinite { name: name.to_owned() });
                }
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        WeightDtype::F16 => {
            for &v in values {
                let bits =
                    f64_to_f16_bits(v).ok_or_else(|| ConvertError::F16Overflow { name: name.to_owned(), value: v })?;
                out.extend_from_slice(&bits.to_le_bytes());
            }
        }
    }
    Ok(())
}

/// `2^k` for `k` in the normal f64 exponent range.
fn pow2(k: i32) -> f64 {
    f64::from_bits(((k + 1023).clamp(1, 2046) as u64) << 52)
}

/// The f16 nearest to a finite `v` (ties to even), rounded once, straight
/// from f64; `None` when it rounds beyond the f16 range (|v| >= 65520).
///
/// `half::f16::from_f64` is not used: it truncates the f64 mantissa to 20
/// bits before rounding, so a value just above a halfway point between two
/// f16 values can round down (measured on the tiny fixtures' folded BN).
pub fn f64_to_f16_bits(v: f64) -> Option<u16> {
    if !v.is_finite() {
        return None;
    }
    let sign: u16 = if v.is_sign_negative() { 0x8000 } else { 0 };
    let a = v.abs();
    let mag = if a < pow2(-14) {
        // Subnormal (or zero): units of 2^-24; 1024 is the smallest normal.
        (a * pow2(24)).round_ties_even() as u16
    } else {
        // a = q * 2^(e-10) with q in [1024, 2048): both steps are exact
        // (power-of-two scaling); the rounded q may carry into the exponent.
        let e = ((a.to_bits() >> 52) & 0x7ff) as i32 - 1023;
        if e > 15 {
            return None;
        }
        let q = (a * pow2(10 - e)).round_ties_even() as u32;
        let bits = (((e + 14) as u32) << 10) + q;
        if bits >= 0x7c00 {
            return None;
        }
        bits as u16
    };
    Some(sign | mag)
}

/// Values of one planned tensor, in f64.
fn values(step: &Step<'_, '_>, report: &mut Report) -> Result<Vec<f64>, ConvertError> {
    match step {
        Step::Copy { src, aliases } => {
            for a in aliases {
                if !src.same_values(a)? {
                    return Err(ConvertError::AliasMismatch { primary: src.name.clone(), alias: a.name.clone() });
                }
                report.merged_aliases.push((src.name.clone(), a.name.clone()));
            }
            src.to_f64()
        }
        Step::FoldWeight { conv, bn } => {
            let scale = bn.scale()?;
            let mut w = conv.to_f64()?;
            let per = w.len().checked_div(scale.len()).unwrap_or(0);
            if per == 0 {
                return Ok(w);
            }
            for (row, s) in w.chunks_exact_mut(per).zip(&scale) {
                for x in row {
                    *x *= s;
                }
            }
            Ok(w)
        }
        Step::FoldBias { bn } => {
            let scale = bn.scale()?;
            let (beta, mean) = (bn.bias.to_f64()?, bn.mean.to_f64()?);
            Ok(beta.iter().zip(&mean).zip(&scale).map(|((b, m), s)| b - m * s).collect())
        }
    }
}

/// The safetensors JSON header (tensors in spec order), padded to 8 bytes.
fn header(
    cfg: &ModelConfig,
    specs: &[TensorSpec],
    exps: &[i32],
    opts: &ConvertOptions,
    report: &Report,
) -> Result<Vec<u8>, ConvertError> {
    let (tag, esize) = dtype_tag(cfg.dtype);
    let mut meta = BTreeMap::new();
    meta.insert(META_FORMAT.to_owned(), FORMAT_NAME.to_owned());
    meta.insert(META_CONFIG.to_owned(), format::config_json(cfg));
    meta.insert(META_CONVERTER.to_owned(), format!("gaze-detr-convert {}", env!("CARGO_PKG_VERSION")));
    if let Some(s) = &opts.source_name {
        meta.insert(META_SOURCE.to_owned(), s.clone());
    }
    meta.insert(META_DROPPED.to_owned(), report.dropped.iter().map(|d| d.name.as_str()).collect::<Vec<_>>().join(","));
    if cfg.dtype == WeightDtype::F16 {
        let json = serde_json::to_string(exps)
            .map_err(|e| ConvertError::Io { reason: format!("serializing the header: {e}") })?;
        meta.insert(format::META_F16_EXPONENTS.to_owned(), json);
    }

    let json_err = |e: serde_json::Error| ConvertError::Io { reason: format!("serializing the header: {e}") };
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".to_owned(), serde_json::to_value(&meta).map_err(json_err)?);
    let mut offset = 0usize;
    for spec in specs {
        let end = offset + spec.numel() * esize;
        header.insert(
            spec.name.to_string(),
            serde_json::json!({ "dtype": tag, "shape": spec.shape.as_slice(), "data_offsets": [offset, end] }),
        );
        offset = end;
    }
    let mut head = serde_json::to_vec(&serde_json::Value::Object(header)).map_err(json_err)?;
    head.resize(head.len().next_multiple_of(8), b' ');
    Ok(head)
}

/// Writes the header length, the header, then every tensor in spec order.
fn write_data<W: Write>(
    cfg: &ModelConfig,
    specs: &[TensorSpec],
    plan: &[Step<'_, '_>],
    exps: &[i32],
    head: &[u8],
    out: &mut W,
    report: &mut Report,
) -> Result<(), ConvertError> {
    let io = |e: std::io::Error| ConvertError::Io { reason: format!("writing the output: {e}") };
    out.write_all(&(head.len() as u64).to_le_bytes()).map_err(io)?;
    out.write_all(head).map_err(io)?;
    if plan.len() != specs.len() {
        return Err(ConvertError::Io { reason: "internal: plan and tensor list differ".into() });
    }
    let mut buf = Vec::new();
    for (i, (spec, step)) in specs.iter().zip(plan).enumerate() {
        let mut v = values(step, report)?;
        if v.len() != spec.numel() {
            return Err(ConvertError::Shape {
                name: spec.name.to_string(),
                expected: spec.shape.to_vec(),
                found: vec![v.len()],
            });
        }
        if let Some(&e) = exps.get(i) {
            // Exact in f64: a power of two within +-2^40.
            let up = pow2(e);
            v.iter_mut().for_each(|x| *x *= up);
        }
        buf.clear();
        encode(&spec.name, &v, cfg.dtype, &mut buf)?;
        out.write_all(&buf).map_err(io)?;
    }
    out.flush().map_err(io)
}

#[cfg(test)]
mod tests {
    use super::f64_to_f16_bits;

    #[test]
    fn f16_rounding_is_correct_to_nearest_even() {
        // Every f32 is exact in f64: compare with half's f32 path over a
        // sweep of bit patterns covering subnormals, normals and overflow.
        let mut s = 0x1234_5678_u32;
        for i in 0..200_000u32 {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let bits = if i < 70_000 { (i << 14) | (s & 0x3fff) } else { s };
            let x = f32::from_bits(bits & 0x7fff_ffff);
            if !x.is_finite() {
                continue;
            }
            let want = half::f16::from_f32(x);
            let got = f64_to_f16_bits(f64::from(x));
            if want.is_infinite() {
                assert_eq!(got, None, "{x}");
            } else {
                assert_eq!(got, Some(want.to_bits()), "{x:e}");
            }
            assert_eq!(f64_to_f16_bits(-f64::from(x)).map(|b| b & 0x7fff), got);
        }
        // Just above a halfway point (beyond f32 precision) rounds up.
        let (lo, hi) = (half::f16::from_bits(0x3c00).to_f64(), half::f16::from_bits(0x3c01).to_f64());
        let mid = (lo + hi) / 2.0;
        assert_eq!(f64_to_f16_bits(mid), Some(0x3c00));
        assert_eq!(f64_to_f16_bits(mid + 1e-12), Some(0x3c01));
        assert_eq!(f64_to_f16_bits(65504.0), Some(0x7bff));
        assert_eq!(f64_to_f16_bits(65519.99), Some(0x7bff));
        assert_eq!(f64_to_f16_bits(65520.0), None);
        assert_eq!(f64_to_f16_bits(1e-9), Some(0));
        assert_eq!(f64_to_f16_bits(-0.0), Some(0x8000));
    }
}
