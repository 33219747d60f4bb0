//! The prepacked weight file (issue 17): the tensors of a converted file in
//! exactly the layout the kernels read, so that a model borrows every
//! weight from the caller's bytes (`include_bytes!`, flash, a mapped file)
//! and copies or allocates none of them.
//!
//! A prepacked file is a safetensors file like a plain one (same
//! `gaze_detr.format` and `gaze_detr.config`) with one more metadata key,
//! [`META_LAYOUT`]: the JSON of [`Layout`] (layout version, the kernels'
//! panel geometry, the alignment, the Winograd tile, the dtype and which
//! convolutions carry Winograd filters). Its tensors are [`packed_specs`]:
//! derived by one rule from [`super::tensor_specs`] and the tensors' roles,
//! in the order the model's loaders take them:
//!
//! * a convolution weight `X.weight` becomes `X.weight.packed`, the GEMM's
//!   `A` in 6-row panels (`kernels::PackedA`, BN folded by the converter
//!   already); in an f16 file the panels are half bits and
//!   `X.weight.scales` holds their power-of-two factor; convolutions where
//!   the engine builds Winograd F(2x2, 3x3) filters also get
//!   `X.weight.winograd` (the 16 transformed packings, f32). The bias
//!   follows under its own name.
//! * a linear weight becomes `X.weight.packed`, the GEMM's `B` in 16-column
//!   panels (`kernels::PackedB`; f16: with `X.weight.scales`, one factor
//!   per panel column); layers the model stacks into one GEMM (the
//!   deformable attention's offsets and logits) are one operand under the
//!   first member's name, with the biases side by side in
//!   `X.bias.stacked`; attention's `in_proj` is split into
//!   `X.packed.0` (q and k) and `X.packed.1` (v), biases `X.0` / `X.1`.
//! * the level embedding becomes `transformer.level_embed.pos`: the
//!   `[S, d]` position table the engine would compute at load from it.
//! * every other tensor (norms, biases, embeddings) is stored as f32 values
//!   (in an f16 file: the widened and scaled values, exact).
//!
//! Every tensor is a 1-D array whose data starts on a [`ALIGN`]-byte
//! boundary of the file: the header is padded with spaces to a multiple of
//! [`ALIGN`] and every tensor's length is rounded up to one with zeros
//! (the stored length is the rule's; the loader checks that the padding is
//! zero). Bytes given to the loader must start on an [`ALIGN`]-byte
//! boundary too, else [`LoadError::Misaligned`] (never a silent copy).

// Validation of untrusted files: no unchecked indexing or arithmetic.
#![deny(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;
use core::ops::RangeInclusive;

use serde::{Deserialize, Serialize};

use super::{tensor_specs, ModelConfig, Role, WeightDtype};
use crate::error::{name, LoadError};
use crate::kernels::{PackedA, PackedB, Winograd3x3};

/// Metadata key of a prepacked file: the JSON of its [`Layout`].
pub const META_LAYOUT: &str = "gaze_detr.layout";
/// Version of the prepacked layout described here.
pub const LAYOUT_VERSION: u32 = 1;
/// Alignment of every tensor's data, in the file and in memory: a cache
/// line, what the SIMD kernels' loads of packed panels want.
pub const ALIGN: usize = 64;
/// Rows of a `PackedA` panel (the microkernel's MR).
pub const MR: usize = crate::kernels::MR;
/// Columns of a `PackedB` panel (the microkernel's NR).
pub const NR: usize = crate::kernels::NR;
/// The Winograd tile: F(2x2, 3x3), output tile 2, filter 3.
pub const WINOGRAD_TILE: [usize; 2] = [2, 3];

/// Input channels of the 3x3 stride-1 convolutions that get Winograd
/// F(2x2, 3x3) filters (f32 weight files only). With 64 channels the
/// transforms cost about what the saved products do; the 512-channel
/// layer4 convolutions would gain as much per convolution as the others,
/// but their transformed filters (16/9 of their weights) cost more memory
/// than the small share of a frame they take is worth. The measurements
/// behind both: benches/README.md ("Design decisions").
pub const WINOGRAD_C_IN: RangeInclusive<usize> = 128..=256;

/// Whether a convolution gets Winograd filters (when they are wanted,
/// `LoadOptions::winograd`): 3x3 stride 1 pad 1 with [`WINOGRAD_C_IN`]
/// input channels, in an f32 file (transformed filters are not f16 values:
/// an f16 file would store them in f32, 3.6x its bytes).
pub fn winograd_eligible(c_in: usize, k: usize, stride: usize, pad: usize, dtype: WeightDtype) -> bool {
    k == 3 && stride == 1 && pad == 1 && WINOGRAD_C_IN.contains(&c_in) && dtype == WeightDtype::F32
}

/// Suffix of a GEMM operand's panels.
const PACKED: &str = ".packed";
/// Suffix of an f16 operand's factors.
const SCALES: &str = ".scales";
/// Suffix of a convolution's Winograd filters.
const WINOGRAD: &str = ".winograd";
/// Suffix of a stacked layer's biases.
const STACKED: &str = ".stacked";
/// Suffix of the position table (on the level embedding's name).
const POS: &str = ".pos";

/// The layout and kernel geometry of a prepacked file, stored as JSON under
/// [`META_LAYOUT`] and checked field by field at load against this engine's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    /// [`LAYOUT_VERSION`].
    pub version: u32,
    /// [`MR`].
    pub mr: usize,
    /// [`NR`].
    pub nr: usize,
    /// [`ALIGN`].
    pub align: usize,
    /// [`WINOGRAD_TILE`].
    pub winograd_tile: [usize; 2],
    /// The weights' dtype (the configuration's).
    pub dtype: WeightDtype,
    /// Whether the converter built Winograd filters where they apply.
    pub winograd: bool,
    /// The convolution weights that carry them (the rule's list).
    pub winograd_tensors: Vec<String>,
}

impl Layout {
    /// This engine's layout for `cfg`, with or without Winograd filters.
    pub fn new(cfg: &ModelConfig, winograd: bool) -> Self {
        let winograd_tensors = tensor_specs(cfg)
            .into_iter()
            .filter(|s| match (s.role, s.shape.as_slice()) {
                (Role::Conv { stride, pad }, &[_, c_in, k, _]) => {
                    winograd && winograd_eligible(c_in, k, stride, pad, cfg.dtype)
                }
                _ => false,
            })
            .map(|s| s.name)
            .collect();
        Self {
            version: LAYOUT_VERSION,
            mr: MR,
            nr: NR,
            align: ALIGN,
            winograd_tile: WINOGRAD_TILE,
            dtype: cfg.dtype,
            winograd,
            winograd_tensors,
        }
    }

    /// The JSON stored under [`META_LAYOUT`].
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Parse and check a file's layout against this engine and `cfg`.
    pub fn parse(json: &str, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let l: Self = serde_json::from_str(json).map_err(|_| LoadError::Layout {
            what: "gaze_detr.layout is not a layout object (or has unknown fields)",
        })?;
        let bad = |what| Err(LoadError::Layout { what });
        if l.version != LAYOUT_VERSION {
            return bad("layout version is not the one this engine reads (1)");
        }
        if l.mr != MR || l.nr != NR {
            return bad("panel geometry (mr, nr) differs from this engine's kernels (6, 16)");
        }
        if l.align != ALIGN {
            return bad("alignment differs from this engine's (64)");
        }
        if l.winograd_tile != WINOGRAD_TILE {
            return bad("Winograd tile differs from this engine's F(2x2, 3x3)");
        }
        if l.dtype != cfg.dtype {
            return bad("layout dtype differs from the configuration's");
        }
        Ok(l)
    }

    /// [`parse`](Self::parse), and the Winograd list checked against the
    /// rule (what the loader checks, in one call).
    pub fn check(json: &str, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let l = Self::parse(json, cfg)?;
        l.check_winograd_list(&packed_specs(cfg, l.winograd)?)?;
        Ok(l)
    }

    /// Check [`winograd_tensors`](Self::winograd_tensors) against the
    /// rule's tensors of the file (`specs`, from [`packed_specs`]).
    fn check_winograd_list(&self, specs: &[PackedSpec]) -> Result<(), LoadError> {
        let mut rule = specs.iter().filter(|s| matches!(s.kind, Kind::Winograd { .. })).map(|s| &s.name);
        let mut listed = self.winograd_tensors.iter();
        loop {
            match (rule.next(), listed.next()) {
                (None, None) => return Ok(()),
                (Some(r), Some(l)) if r.strip_suffix(WINOGRAD) == Some(l.as_str()) => {}
                _ => {
                    return Err(LoadError::Layout {
                        what: "winograd_tensors differs from the convolutions that get Winograd filters",
                    })
                }
            }
        }
    }
}

/// What one tensor of a prepacked file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// `len` f32 values.
    Values { len: usize },
    /// A `PackedA` of an `[m, k]` matrix (f32, or half bits in an f16 file).
    PanelsA { m: usize, k: usize },
    /// A `PackedB` of an `[n, k]` matrix `W` (f32, or half bits).
    PanelsB { n: usize, k: usize },
    /// The `len` power-of-two factors of the half operand before it (f32).
    Scales { len: usize },
    /// The 16 packed `[c_out, c_in]` Winograd matrices (f32).
    Winograd { c_out: usize, c_in: usize },
}

/// One tensor of a prepacked file.
#[derive(Clone, Debug, PartialEq)]
pub struct PackedSpec {
    /// Name in the file.
    pub name: String,
    /// What it holds.
    pub kind: Kind,
    /// The shape the model sees: the plain tensor's for values, `[c_out,
    /// c_in, k, k]` for a convolution's panels, `[n, k]` for a linear's.
    pub shape: Vec<usize>,
    /// Stored as half bits (`F16`), else f32.
    pub half: bool,
    /// A convolution's stride and pad (panels of a convolution only).
    pub conv: Option<(usize, usize)>,
}

fn overflow() -> LoadError {
    LoadError::Layout { what: "a tensor size overflows" }
}

impl PackedSpec {
    /// Bytes of one element.
    pub fn elem_bytes(&self) -> usize {
        if self.half {
            2
        } else {
            4
        }
    }
    /// Elements the kernels read.
    pub fn payload(&self) -> Result<usize, LoadError> {
        Ok(match self.kind {
            Kind::Values { len } | Kind::Scales { len } => len,
            Kind::PanelsA { m, k } => PackedA::packed_len(m, k)?,
            Kind::PanelsB { n, k } => PackedB::packed_len(n, k)?,
            Kind::Winograd { c_out, c_in } => Winograd3x3::packed_len(c_out, c_in)?,
        })
    }
    /// Elements stored: the payload rounded up to [`ALIGN`] bytes (zeros).
    pub fn stored(&self) -> Result<usize, LoadError> {
        let per = ALIGN.checked_div(self.elem_bytes()).ok_or_else(overflow)?;
        let p = self.payload()?;
        p.checked_next_multiple_of(per).ok_or_else(overflow)
    }
    /// The safetensors dtype name.
    pub fn dtype_name(&self) -> &'static str {
        if self.half {
            "F16"
        } else {
            "F32"
        }
    }
}

/// Builds the list, one rule per role.
struct Out {
    v: Vec<PackedSpec>,
    half: bool,
}

impl Out {
    fn values(&mut self, name: String, shape: &[usize]) {
        let len = shape.iter().product();
        self.v.push(PackedSpec { name, kind: Kind::Values { len }, shape: shape.to_vec(), half: false, conv: None });
    }
    /// A `B` operand (with its factors in an f16 file) and its bias.
    fn linear(&mut self, w: String, n: usize, k: usize, bias: String) {
        self.v.push(PackedSpec {
            name: format!("{w}{PACKED}"),
            kind: Kind::PanelsB { n, k },
            shape: alloc::vec![n, k],
            half: self.half,
            conv: None,
        });
        if self.half {
            self.scales(format!("{w}{SCALES}"), PackedB::scales_len(n));
        }
        self.values(bias, &[n]);
    }
    fn scales(&mut self, name: String, len: usize) {
        self.v.push(PackedSpec { name, kind: Kind::Scales { len }, shape: alloc::vec![len], half: false, conv: None });
    }
}

/// Every tensor of a prepacked file for `cfg` (validated), in the order the
/// model's loaders take them; `winograd`: with the Winograd filters of the
/// convolutions that get them ([`Layout::winograd`]). Errors only on a
/// table that breaks its own role rules (an internal inconsistency).
pub fn packed_specs(cfg: &ModelConfig, winograd: bool) -> Result<Vec<PackedSpec>, LoadError> {
    let specs = tensor_specs(cfg);
    let half = cfg.dtype == WeightDtype::F16;
    // At most two tensors per table entry more (panels, scales, Winograd,
    // bias for a weight and its bias): one allocation.
    let mut o = Out { v: Vec::with_capacity(specs.len().saturating_mul(2)), half };
    let broken = |what| LoadError::Config { what };
    let mut i = 0usize;
    while let Some(s) = specs.get(i) {
        let bias = |j: usize| match specs.get(j) {
            Some(b) if b.role == Role::Bias => Ok(b.name.clone()),
            _ => Err(broken("tensor table: a weight without its bias")),
        };
        match (s.role, s.shape.as_slice()) {
            (Role::Values, shape) => {
                o.values(s.name.clone(), shape);
                i = i.saturating_add(1);
            }
            (Role::LevelEmbed, &[_, d]) => {
                o.values(format!("{}{POS}", s.name), &[cfg.num_tokens(), d]);
                i = i.saturating_add(1);
            }
            (Role::Conv { stride, pad }, &[c_out, c_in, k, _]) => {
                let kdim = c_in.checked_mul(k).and_then(|v| v.checked_mul(k)).ok_or_else(overflow)?;
                o.v.push(PackedSpec {
                    name: format!("{}{PACKED}", s.name),
                    kind: Kind::PanelsA { m: c_out, k: kdim },
                    shape: s.shape.clone(),
                    half,
                    conv: Some((stride, pad)),
                });
                if half {
                    o.scales(format!("{}{SCALES}", s.name), 1);
                }
                if winograd && winograd_eligible(c_in, k, stride, pad, cfg.dtype) {
                    o.v.push(PackedSpec {
                        name: format!("{}{WINOGRAD}", s.name),
                        kind: Kind::Winograd { c_out, c_in },
                        shape: alloc::vec![c_out, c_in, 3, 3],
                        half: false,
                        conv: Some((stride, pad)),
                    });
                }
                o.values(bias(i.saturating_add(1))?, &[c_out]);
                i = i.saturating_add(2);
            }
            (Role::Linear { stack }, &[_, k]) if stack >= 1 => {
                // The stack's members: `stack` (weight, bias) pairs.
                let mut n = 0usize;
                for j in 0..stack {
                    let at = j.checked_mul(2).and_then(|v| v.checked_add(i)).ok_or_else(overflow)?;
                    match specs.get(at).map(|m| (m.role, m.shape.as_slice())) {
                        Some((Role::Linear { stack: st }, &[nj, kj])) if kj == k && (j == 0) == (st != 0) => {
                            n = n.checked_add(nj).ok_or_else(overflow)?;
                        }
                        _ => return Err(broken("tensor table: a linear stack's members do not follow it")),
                    }
                }
                let b = bias(i.saturating_add(1))?;
                let b = if stack > 1 { format!("{b}{STACKED}") } else { b };
                o.linear(s.name.clone(), n, k, b);
                i = stack.checked_mul(2).and_then(|v| v.checked_add(i)).ok_or_else(overflow)?;
            }
            (Role::Split { first }, &[out, k]) if first <= out => {
                let b = bias(i.saturating_add(1))?;
                o.linear(format!("{}.0", s.name), first, k, format!("{b}.0"));
                o.linear(format!("{}.1", s.name), out.saturating_sub(first), k, format!("{b}.1"));
                i = i.saturating_add(2);
            }
            _ => return Err(broken("tensor table: a tensor's role does not fit its shape or place")),
        }
    }
    Ok(o.v)
}

/// One validated tensor of a prepacked file: its spec and its payload
/// (the padding cut off), borrowed from the file.
#[derive(Debug)]
pub(crate) struct Item<'a> {
    pub spec: PackedSpec,
    pub bytes: &'a [u8],
}

/// Check every tensor of a prepacked file against the rule and return them
/// in the rule's order: nothing missing or extra, each with the rule's
/// dtype and stored length, its data aligned to [`ALIGN`] in memory, zero
/// padding, finite values, and power-of-two factors within the f16
/// exponent range.
pub(crate) fn items<'a>(
    st: &safetensors::SafeTensors<'a>,
    cfg: &ModelConfig,
    layout: &Layout,
) -> Result<Vec<Item<'a>>, LoadError> {
    if cfg!(target_endian = "big") {
        // The stored values are little-endian; a big-endian CPU would have
        // to convert them, i.e. copy.
        return Err(LoadError::Layout { what: "prepacked files are read in place by little-endian CPUs only" });
    }
    let specs = packed_specs(cfg, layout.winograd)?;
    layout.check_winograd_list(&specs)?;
    for n in st.names() {
        if !specs.iter().any(|s| s.name == n) {
            return Err(LoadError::UnexpectedTensor { name: name(n) });
        }
    }
    let mut out = Vec::new();
    out.try_reserve_exact(specs.len())
        .map_err(|_| LoadError::OutOfMemory { bytes: specs.len().saturating_mul(core::mem::size_of::<Item<'_>>()) })?;
    for spec in specs {
        let view = st.tensor(&spec.name).map_err(|_| LoadError::MissingTensor { name: name(&spec.name) })?;
        let stored = spec.stored()?;
        if view.shape() != [stored] {
            return Err(LoadError::Shape {
                name: name(&spec.name),
                expected: crate::error::dims(&[stored]),
                found: crate::error::dims(view.shape()),
            });
        }
        let want = if spec.half { safetensors::Dtype::F16 } else { safetensors::Dtype::F32 };
        if view.dtype() != want {
            return Err(LoadError::DType {
                name: name(&spec.name),
                expected: spec.dtype_name(),
                found: super::super::model::weights::dtype_name(view.dtype()),
            });
        }
        let data = view.data();
        let pay = spec.payload()?.checked_mul(spec.elem_bytes()).ok_or_else(overflow)?;
        if stored.checked_mul(spec.elem_bytes()) != Some(data.len()) {
            return Err(LoadError::Layout { what: "a tensor's bytes do not match its stored length" });
        }
        if !(data.as_ptr() as usize).is_multiple_of(ALIGN) {
            return Err(LoadError::Misaligned { name: name(&spec.name), align: ALIGN });
        }
        let (bytes, pad) = data.split_at_checked(pay).ok_or_else(overflow)?;
        if pad.iter().any(|&b| b != 0) {
            return Err(LoadError::Padding { name: name(&spec.name) });
        }
        let finite = if spec.half {
            super::super::model::weights::all_finite(bytes, WeightDtype::F16)
        } else {
            super::super::model::weights::all_finite(bytes, WeightDtype::F32)
        };
        if !finite {
            return Err(LoadError::NonFinite { name: name(&spec.name) });
        }
        if let Kind::Scales { .. } = spec.kind {
            let pow2 = |c: &[u8]| {
                let b = <[u8; 4]>::try_from(c).map(u32::from_le_bytes).unwrap_or(1);
                let e = i32::try_from((b >> 23) & 0xff).unwrap_or(0).saturating_sub(127);
                b & 0x807f_ffff == 0 && (-super::F16_EXP_MAX..=super::F16_EXP_MAX).contains(&e)
            };
            if !bytes.chunks_exact(4).all(pow2) {
                return Err(LoadError::Layout { what: "an f16 factor is not a power of two within 2^-40..2^40" });
            }
        }
        out.push(Item { spec, bytes });
    }
    Ok(out)
}

/// Assemble a prepacked file: `cfg`'s configuration, `layout`, and the
/// payload bytes of every tensor of [`packed_specs`] in order (as the
/// loaders of a plain file built them, see `Model::prepack`). The header
/// is padded with spaces and every tensor with zeros to [`ALIGN`] bytes.
pub fn write(cfg: &ModelConfig, layout: &Layout, payloads: &[Vec<u8>]) -> Result<Vec<u8>, LoadError> {
    let specs = packed_specs(cfg, layout.winograd)?;
    if specs.len() != payloads.len() {
        return Err(LoadError::Config {
            what: "prepacking: the loaders built another number of tensors than the rule",
        });
    }
    let mut meta = serde_json::Map::new();
    meta.insert(String::from(super::META_FORMAT), super::FORMAT_NAME.into());
    meta.insert(String::from(super::META_CONFIG), super::config_json(cfg).into());
    meta.insert(String::from(META_LAYOUT), layout.to_json().into());
    let mut header = serde_json::Map::new();
    header.insert(String::from("__metadata__"), meta.into());
    let mut off = 0usize;
    for (spec, p) in specs.iter().zip(payloads) {
        let pay = spec.payload()?.checked_mul(spec.elem_bytes()).ok_or_else(overflow)?;
        if p.len() != pay {
            return Err(LoadError::Shape {
                name: name(&spec.name),
                expected: crate::error::dims(&[pay]),
                found: crate::error::dims(&[p.len()]),
            });
        }
        let stored = spec.stored()?;
        let end = stored.checked_mul(spec.elem_bytes()).and_then(|b| b.checked_add(off)).ok_or_else(overflow)?;
        let mut t = serde_json::Map::new();
        t.insert(String::from("dtype"), spec.dtype_name().into());
        t.insert(String::from("shape"), serde_json::Value::from(alloc::vec![stored]));
        t.insert(String::from("data_offsets"), serde_json::Value::from(alloc::vec![off, end]));
        header.insert(spec.name.clone(), t.into());
        off = end;
    }
    let mut json = serde_json::to_string(&serde_json::Value::Object(header))
        .map_err(|_| LoadError::Metadata { what: "prepacking: the header does not serialize" })?;
    // 8 + header bytes: a multiple of ALIGN, so data offsets aligned in the
    // data section are aligned in the file.
    let total = json.len().checked_add(8).ok_or_else(overflow)?;
    let padded = total.checked_next_multiple_of(ALIGN).ok_or_else(overflow)?;
    json.extend(core::iter::repeat_n(' ', padded.saturating_sub(total)));
    let size = padded.checked_add(off).ok_or_else(overflow)?;
    let mut out = Vec::new();
    out.try_reserve_exact(size).map_err(|_| LoadError::OutOfMemory { bytes: size })?;
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(json.as_bytes());
    for (spec, p) in specs.iter().zip(payloads) {
        out.extend_from_slice(p);
        let stored = spec.stored()?.saturating_mul(spec.elem_bytes());
        out.extend(core::iter::repeat_n(0u8, stored.saturating_sub(p.len())));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing, clippy::arithmetic_side_effects)] // tests

    use super::*;
    use crate::format::{ModelConfig, Modules};

    fn paper() -> ModelConfig {
        ModelConfig::paper(Modules { priority_head: true, rpfm: true, paqi: true })
    }

    #[test]
    fn rule_derives_names_geometry_and_winograd_from_the_table() {
        let cfg = paper();
        let specs = packed_specs(&cfg, true).unwrap();
        let by = |n: &str| specs.iter().find(|s| s.name == n).unwrap_or_else(|| panic!("{n} missing")).clone();
        // Stem 64 x 3 x 7 x 7: 11 panels of 6 rows x 147 (hand-computed).
        let stem = by("backbone.0.body.conv1.weight.packed");
        assert_eq!(stem.kind, Kind::PanelsA { m: 64, k: 147 });
        assert_eq!(stem.payload().unwrap(), 11 * 147 * 6);
        assert_eq!(stem.stored().unwrap(), 9712); // 9702 rounded up to 16
                                                  // layer2.0.conv2 has stride 2: no Winograd; layer2.1.conv2 (128 ch) has.
        assert!(specs.iter().all(|s| s.name != "backbone.0.body.layer2.0.conv2.weight.winograd"));
        assert_eq!(by("backbone.0.body.layer2.1.conv2.weight.winograd").kind, Kind::Winograd { c_out: 128, c_in: 128 });
        // 64- and 512-channel 3x3s: none.
        assert!(specs.iter().all(|s| !s.name.starts_with("backbone.0.body.layer1.") || !s.name.ends_with(".winograd")));
        assert!(specs.iter().all(|s| !s.name.starts_with("backbone.0.body.layer4.") || !s.name.ends_with(".winograd")));
        // The deformable attention's offsets and logits: one operand of
        // 256 + 128 columns, biases side by side.
        let q = by("transformer.encoder.layers.0.self_attn.sampling_offsets.weight.packed");
        assert_eq!(q.kind, Kind::PanelsB { n: 384, k: 256 });
        assert_eq!(
            by("transformer.encoder.layers.0.self_attn.sampling_offsets.bias.stacked").kind,
            Kind::Values { len: 384 }
        );
        assert!(specs.iter().all(|s| !s.name.contains("attention_weights")));
        // in_proj split into q|k and v.
        let p = "transformer.decoder.layers.0.self_attn.in_proj_weight";
        assert_eq!(by(&format!("{p}.0.packed")).kind, Kind::PanelsB { n: 512, k: 256 });
        assert_eq!(by(&format!("{p}.1.packed")).kind, Kind::PanelsB { n: 256, k: 256 });
        // The position table replaces the level embedding: S = 64^2 + 32^2 + 16^2 + 8^2.
        assert_eq!(by("transformer.level_embed.pos").kind, Kind::Values { len: 5440 * 256 });
        // Names are unique.
        let mut names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), specs.len());
        // Without Winograd: no such tensor at all.
        assert!(packed_specs(&cfg, false).unwrap().iter().all(|s| !matches!(s.kind, Kind::Winograd { .. })));
    }

    #[test]
    fn f16_rule_has_half_panels_and_scales_and_no_winograd() {
        let mut cfg = paper();
        cfg.dtype = WeightDtype::F16;
        let specs = packed_specs(&cfg, true).unwrap();
        assert!(specs.iter().all(|s| !matches!(s.kind, Kind::Winograd { .. })));
        let i = specs.iter().position(|s| s.name == "class_embed.0.weight.packed").unwrap();
        assert!(specs[i].half);
        assert_eq!(specs[i + 1].kind, Kind::Scales { len: 16 });
        assert_eq!(specs[i + 1].name, "class_embed.0.weight.scales");
        // 32 halves per 64 bytes.
        assert_eq!(specs[i].stored().unwrap() % 32, 0);
        assert!(Layout::new(&cfg, true).winograd_tensors.is_empty());
    }

    #[test]
    fn layout_fields_are_checked() {
        let cfg = paper();
        let good = Layout::new(&cfg, true);
        assert_eq!(Layout::check(&good.to_json(), &cfg).unwrap(), good);
        let cases: [fn(&mut Layout); 7] = [
            |l| l.version = 2,
            |l| l.mr = 8,
            |l| l.nr = 8,
            |l| l.align = 32,
            |l| l.winograd_tile = [4, 3],
            |l| l.dtype = WeightDtype::F16,
            |l| {
                l.winograd_tensors.pop();
            },
        ];
        for f in cases {
            let mut l = good.clone();
            f(&mut l);
            assert!(matches!(Layout::check(&l.to_json(), &cfg), Err(LoadError::Layout { .. })), "{l:?}");
        }
        let mut l = good.clone();
        l.winograd = false;
        assert!(Layout::check(&l.to_json(), &cfg).is_err());
        assert!(Layout::check("{\"version\":1}", &cfg).is_err());
        let extra = good.to_json().replacen('{', "{\"pad\":0,", 1);
        assert!(Layout::check(&extra, &cfg).is_err());
    }
}
