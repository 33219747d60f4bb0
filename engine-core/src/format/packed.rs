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

#[cfg(feature = "alloc")]
use alloc::{string::String, vec::Vec};
use core::ops::RangeInclusive;

use serde::{Deserialize, Serialize};

use super::header::TensorEntry;
use super::{nm, ModelConfig, Role, SpecIter, TensorSpec, WeightDtype};
use crate::error::{dims, Dims, LoadError, Name};
use crate::kernels::{PackedA, PackedB, Winograd3x3};

/// Metadata key of a prepacked file: the JSON of its [`Layout`].
pub const META_LAYOUT: &str = "gaze_detr.layout";
/// Version of the prepacked layout described here.
/// 2: the header lists the tensors in the rule's order, their data
/// tiling the data section in that order (what lets a loader without an
/// allocator read the file in one pass); 1 had the header's keys sorted.
pub const LAYOUT_VERSION: u32 = 2;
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

/// Most convolutions with Winograd filters in one model: 3x3 stride-1
/// convolutions with [`WINOGRAD_C_IN`] input channels can only be the
/// second convolutions of two adjacent ResNet stages (at most 64 blocks
/// each, `ModelConfig::validate`) and the priority head's.
pub const MAX_WINOGRAD: usize = 129;

/// Longest `gaze_detr.layout` JSON a loader reads (unescaped onto the
/// stack: every Winograd name listed, about 60 bytes each).
pub const MAX_LAYOUT_JSON: usize = 12 << 10;

/// The layout and kernel geometry of a prepacked file, stored as JSON under
/// [`META_LAYOUT`] and checked field by field at load against this engine's
/// (the list of Winograd convolutions, stored beside these fields as
/// `winograd_tensors`, is checked against the rule).
#[derive(Clone, Copy, Debug, PartialEq)]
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
}

/// The JSON form of a [`Layout`]: its fields and the names of the
/// convolution weights that carry Winograd filters (`S`: borrowed when
/// read, owned when written).
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LayoutJson<S> {
    version: u32,
    mr: usize,
    nr: usize,
    align: usize,
    winograd_tile: [usize; 2],
    dtype: WeightDtype,
    winograd: bool,
    winograd_tensors: heapless::Vec<S, MAX_WINOGRAD>,
}

impl Layout {
    /// This engine's layout for `cfg`, with or without Winograd filters.
    pub fn new(cfg: &ModelConfig, winograd: bool) -> Self {
        Self {
            version: LAYOUT_VERSION,
            mr: MR,
            nr: NR,
            align: ALIGN,
            winograd_tile: WINOGRAD_TILE,
            dtype: cfg.dtype,
            winograd,
        }
    }

    /// The names of the convolution weights that get Winograd filters
    /// under this layout (the rule's list, in table order).
    pub fn winograd_tensors(&self, cfg: &ModelConfig) -> Result<heapless::Vec<Name, MAX_WINOGRAD>, LoadError> {
        let mut v = heapless::Vec::new();
        let mut it = SpecIter::new(cfg);
        while let Some(s) = it.next_spec()? {
            if let (Role::Conv { stride, pad }, &[_, c_in, k, _]) = (s.role, s.shape.as_slice()) {
                if self.winograd && winograd_eligible(c_in, k, stride, pad, cfg.dtype) {
                    v.push(s.name)
                        .map_err(|_| LoadError::Layout { what: "more Winograd convolutions than MAX_WINOGRAD" })?;
                }
            }
        }
        Ok(v)
    }

    /// The JSON stored under [`META_LAYOUT`].
    #[cfg(feature = "alloc")]
    pub fn to_json(&self, cfg: &ModelConfig) -> Result<String, LoadError> {
        let j = LayoutJson {
            version: self.version,
            mr: self.mr,
            nr: self.nr,
            align: self.align,
            winograd_tile: self.winograd_tile,
            dtype: self.dtype,
            winograd: self.winograd,
            winograd_tensors: self.winograd_tensors(cfg)?,
        };
        serde_json::to_string(&j).map_err(|_| LoadError::Metadata { what: "prepacking: the layout does not serialize" })
    }

    /// Parse a file's layout (unescaped JSON) and check it against this
    /// engine and `cfg`, its Winograd list against the rule.
    pub fn check(json: &str, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let not_layout = LoadError::Layout { what: "gaze_detr.layout is not a layout object (or has unknown fields)" };
        let (l, used): (LayoutJson<&str>, usize) = serde_json_core::from_str(json).map_err(|_| not_layout.clone())?;
        if !json.get(used..).is_some_and(|r| r.trim().is_empty()) {
            return Err(not_layout);
        }
        let bad = |what| Err(LoadError::Layout { what });
        if l.version != LAYOUT_VERSION {
            return bad("layout version is not the one this engine reads (2): prepack the plain file again");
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
        let layout = Self {
            version: l.version,
            mr: l.mr,
            nr: l.nr,
            align: l.align,
            winograd_tile: l.winograd_tile,
            dtype: l.dtype,
            winograd: l.winograd,
        };
        let rule = layout.winograd_tensors(cfg)?;
        if rule.len() != l.winograd_tensors.len() || rule.iter().zip(&l.winograd_tensors).any(|(r, n)| r.as_str() != *n)
        {
            return bad("winograd_tensors differs from the convolutions that get Winograd filters");
        }
        Ok(layout)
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
    pub name: Name,
    /// What it holds.
    pub kind: Kind,
    /// The shape the model sees: the plain tensor's for values, `[c_out,
    /// c_in, k, k]` for a convolution's panels, `[n, k]` for a linear's.
    pub shape: Dims,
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

/// Most prepacked tensors one group of the table becomes (a decoder
/// layer: 30 in an f16 file).
pub const PACKED_GROUP_CAP: usize = 40;

/// The prepacked tensors of one group of the table.
pub type PackedGroup = heapless::Vec<PackedSpec, PACKED_GROUP_CAP>;

/// Builds a group's list, one rule per role.
struct Out<'o> {
    v: &'o mut PackedGroup,
    half: bool,
    overflow: bool,
}

impl Out<'_> {
    fn put(&mut self, s: PackedSpec) {
        self.overflow |= self.v.push(s).is_err();
    }
    fn values(&mut self, name: Name, shape: &[usize]) {
        let len = shape.iter().product();
        self.put(PackedSpec { name, kind: Kind::Values { len }, shape: dims(shape), half: false, conv: None });
    }
    /// A `B` operand (with its factors in an f16 file) and its bias.
    fn linear(&mut self, w: &str, n: usize, k: usize, bias: Name) {
        let half = self.half;
        self.put(PackedSpec {
            name: nm(format_args!("{w}{PACKED}")),
            kind: Kind::PanelsB { n, k },
            shape: dims(&[n, k]),
            half,
            conv: None,
        });
        if half {
            self.scales(nm(format_args!("{w}{SCALES}")), PackedB::scales_len(n));
        }
        self.values(bias, &[n]);
    }
    fn scales(&mut self, name: Name, len: usize) {
        self.put(PackedSpec { name, kind: Kind::Scales { len }, shape: dims(&[len]), half: false, conv: None });
    }
}

/// The prepacked tensors of one group of the table (`specs`), in the order
/// the model's loaders take them. Errors only on a table that breaks its
/// own role rules (an internal inconsistency).
fn packed_group(
    cfg: &ModelConfig,
    winograd: bool,
    specs: &[TensorSpec],
    out: &mut PackedGroup,
) -> Result<(), LoadError> {
    out.clear();
    let half = cfg.dtype == WeightDtype::F16;
    let mut o = Out { v: out, half, overflow: false };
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
                o.values(nm(format_args!("{}{POS}", s.name)), &[cfg.num_tokens(), d]);
                i = i.saturating_add(1);
            }
            (Role::Conv { stride, pad }, &[c_out, c_in, k, _]) => {
                let kdim = c_in.checked_mul(k).and_then(|v| v.checked_mul(k)).ok_or_else(overflow)?;
                o.put(PackedSpec {
                    name: nm(format_args!("{}{PACKED}", s.name)),
                    kind: Kind::PanelsA { m: c_out, k: kdim },
                    shape: s.shape.clone(),
                    half,
                    conv: Some((stride, pad)),
                });
                if half {
                    o.scales(nm(format_args!("{}{SCALES}", s.name)), 1);
                }
                if winograd && winograd_eligible(c_in, k, stride, pad, cfg.dtype) {
                    o.put(PackedSpec {
                        name: nm(format_args!("{}{WINOGRAD}", s.name)),
                        kind: Kind::Winograd { c_out, c_in },
                        shape: dims(&[c_out, c_in, 3, 3]),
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
                let b = if stack > 1 { nm(format_args!("{b}{STACKED}")) } else { b };
                o.linear(&s.name, n, k, b);
                i = stack.checked_mul(2).and_then(|v| v.checked_add(i)).ok_or_else(overflow)?;
            }
            (Role::Split { first }, &[out, k]) if first <= out => {
                let b = bias(i.saturating_add(1))?;
                o.linear(&nm(format_args!("{}.0", s.name)), first, k, nm(format_args!("{b}.0")));
                o.linear(&nm(format_args!("{}.1", s.name)), out.saturating_sub(first), k, nm(format_args!("{b}.1")));
                i = i.saturating_add(2);
            }
            _ => return Err(broken("tensor table: a tensor's role does not fit its shape or place")),
        }
    }
    if o.overflow {
        return Err(broken("tensor table: a group has more prepacked tensors than PACKED_GROUP_CAP"));
    }
    Ok(())
}

/// The tensors of a prepacked file one at a time, without an allocator:
/// [`packed_specs`] as an iterator holding one group.
#[derive(Debug, Clone)]
pub struct PackedIter {
    winograd: bool,
    specs: SpecIter,
    buf: PackedGroup,
    pos: usize,
}

impl PackedIter {
    /// The prepacked tensors of `cfg` (validated), with or without the
    /// Winograd filters.
    pub fn new(cfg: &ModelConfig, winograd: bool) -> Self {
        Self { winograd, specs: SpecIter::new(cfg), buf: PackedGroup::new(), pos: 0 }
    }

    /// The next tensor of the file without taking it.
    pub fn peek(&mut self) -> Result<Option<&PackedSpec>, LoadError> {
        self.fill()?;
        Ok(self.buf.get(self.pos))
    }

    /// The next tensor of the file (`None` after the last).
    pub fn next_spec(&mut self) -> Result<Option<PackedSpec>, LoadError> {
        self.fill()?;
        let s = self.buf.get(self.pos).cloned();
        self.pos = self.pos.saturating_add(1);
        Ok(s)
    }

    /// Generate groups until one has a tensor left (or the table ends).
    fn fill(&mut self) -> Result<(), LoadError> {
        while self.pos >= self.buf.len() {
            let Some(g) = self.specs.next_group()?.cloned() else { return Ok(()) };
            packed_group(self.specs.config(), self.winograd, &g, &mut self.buf)?;
            self.pos = 0;
        }
        Ok(())
    }
}

/// Every tensor of a prepacked file for `cfg` (validated), in the order the
/// model's loaders take them; `winograd`: with the Winograd filters of the
/// convolutions that get them ([`Layout::winograd`]). Errors only on a
/// table that breaks its own role rules (an internal inconsistency).
#[cfg(feature = "alloc")]
pub fn packed_specs(cfg: &ModelConfig, winograd: bool) -> Result<Vec<PackedSpec>, LoadError> {
    let mut v = Vec::new();
    let mut it = PackedIter::new(cfg, winograd);
    while let Some(s) = it.next_spec()? {
        v.push(s);
    }
    Ok(v)
}

/// One validated tensor of a prepacked file: its spec and its payload
/// (the padding cut off), borrowed from the file.
#[derive(Debug)]
pub(crate) struct Item<'a> {
    pub spec: PackedSpec,
    pub bytes: &'a [u8],
}

/// Check a header entry against the rule's tensor at its place: the rule's
/// name, its stored length and dtype. Mismatched names are reported by the
/// caller, which knows what the rule has elsewhere.
pub(crate) fn check_entry(spec: &PackedSpec, entry: &TensorEntry<'_>) -> Result<(), LoadError> {
    let stored = spec.stored()?;
    if entry.shape.as_slice() != [stored] {
        return Err(LoadError::Shape {
            name: spec.name.clone(),
            expected: dims(&[stored]),
            found: entry.shape.clone(),
        });
    }
    let want = spec.dtype_name();
    if entry.dtype != want {
        let mut found = heapless::String::new();
        let _ = found.push_str(entry.dtype.get(..16).unwrap_or("(long)"));
        return Err(LoadError::DType { name: spec.name.clone(), expected: want, found });
    }
    if stored_bytes(spec)? != entry.data.len() {
        return Err(LoadError::Layout { what: "a tensor's bytes do not match its stored length" });
    }
    Ok(())
}

/// Bytes a tensor of the rule takes in the file (its stored length).
pub(crate) fn stored_bytes(spec: &PackedSpec) -> Result<usize, LoadError> {
    spec.stored()?.checked_mul(spec.elem_bytes()).ok_or_else(overflow)
}

/// Check a tensor's stored bytes (`data`, [`stored_bytes`] long, where the
/// checked header puts it): aligned to [`ALIGN`] in memory, zero padding
/// after the payload, finite values, and power-of-two factors within the
/// f16 exponent range. Returns the payload.
pub(crate) fn check_payload<'a>(spec: PackedSpec, data: &'a [u8]) -> Result<Item<'a>, LoadError> {
    let pay = spec.payload()?.checked_mul(spec.elem_bytes()).ok_or_else(overflow)?;
    if !(data.as_ptr() as usize).is_multiple_of(ALIGN) {
        return Err(LoadError::Misaligned { name: spec.name, align: ALIGN });
    }
    let (bytes, pad) = data.split_at_checked(pay).ok_or_else(overflow)?;
    if pad.iter().any(|&b| b != 0) {
        return Err(LoadError::Padding { name: spec.name });
    }
    let dtype = if spec.half { WeightDtype::F16 } else { WeightDtype::F32 };
    if !crate::model::weights::all_finite(bytes, dtype) {
        return Err(LoadError::NonFinite { name: spec.name });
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
    Ok(Item { spec, bytes })
}

/// Assemble a prepacked file: `cfg`'s configuration, `layout`, and the
/// payload bytes of every tensor of [`packed_specs`] in order (as the
/// loaders of a plain file built them, see `Model::prepack`). The header
/// lists the tensors in that order (layout version 2) and is padded with
/// spaces, every tensor with zeros, to [`ALIGN`] bytes.
#[cfg(feature = "alloc")]
pub fn write(cfg: &ModelConfig, layout: &Layout, payloads: &[Vec<u8>]) -> Result<Vec<u8>, LoadError> {
    let specs = packed_specs(cfg, layout.winograd)?;
    if specs.len() != payloads.len() {
        return Err(LoadError::Config {
            what: "prepacking: the loaders built another number of tensors than the rule",
        });
    }
    let config = super::config_json(cfg);
    let layout_json = layout.to_json(cfg)?;
    let meta = [
        (super::META_FORMAT, super::FORMAT_NAME),
        (super::META_CONFIG, config.as_str()),
        (META_LAYOUT, layout_json.as_str()),
    ];
    let mut entries = Vec::new();
    entries
        .try_reserve_exact(specs.len())
        .map_err(|_| LoadError::OutOfMemory { bytes: specs.len().saturating_mul(64) })?;
    let mut lens = Vec::new();
    lens.try_reserve_exact(specs.len()).map_err(|_| LoadError::OutOfMemory { bytes: specs.len().saturating_mul(8) })?;
    let mut off = 0usize;
    for (spec, p) in specs.iter().zip(payloads) {
        let pay = spec.payload()?.checked_mul(spec.elem_bytes()).ok_or_else(overflow)?;
        if p.len() != pay {
            return Err(LoadError::Shape { name: spec.name.clone(), expected: dims(&[pay]), found: dims(&[p.len()]) });
        }
        lens.push([spec.stored()?]);
        let end = stored_bytes(spec)?.checked_add(off).ok_or_else(overflow)?;
        entries.push((off, end));
        off = end;
    }
    let tensors: Vec<(&str, &str, &[usize], [usize; 2])> = specs
        .iter()
        .zip(&lens)
        .zip(&entries)
        .map(|((s, l), &(a, b))| (s.name.as_str(), s.dtype_name(), &l[..], [a, b]))
        .collect();
    let head = super::header::write_header(&meta, &tensors, ALIGN)?;
    let size = head.len().checked_add(off).ok_or_else(overflow)?;
    let mut out = Vec::new();
    out.try_reserve_exact(size).map_err(|_| LoadError::OutOfMemory { bytes: size })?;
    out.extend_from_slice(&head);
    for (spec, p) in specs.iter().zip(payloads) {
        out.extend_from_slice(p);
        out.extend(core::iter::repeat_n(0u8, stored_bytes(spec)?.saturating_sub(p.len())));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing, clippy::arithmetic_side_effects)] // tests

    use super::*;
    use crate::format::{ModelConfig, Modules};
    use alloc::format;
    use alloc::string::ToString;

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
        assert!(Layout::new(&cfg, true).winograd_tensors(&cfg).unwrap().is_empty());
    }

    #[test]
    fn layout_fields_are_checked() {
        let cfg = paper();
        let good = Layout::new(&cfg, true);
        let json = good.to_json(&cfg).unwrap();
        assert_eq!(Layout::check(&json, &cfg).unwrap(), good);
        // The paper model's 9 Winograd convolutions: layer2.{1,2,3} and
        // layer3.{1..5} conv2 (128 and 256 channels) and the priority head.
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["winograd_tensors"].as_array().unwrap().len(), 9);
        assert_eq!(v["winograd_tensors"][0], "backbone.0.body.layer2.1.conv2.weight");
        assert_eq!(v["winograd_tensors"][8], "priority_head.0.weight");
        let edits: [(&str, serde_json::Value); 8] = [
            ("version", 1.into()),
            ("version", 3.into()),
            ("mr", 8.into()),
            ("nr", 8.into()),
            ("align", 32.into()),
            ("winograd_tile", serde_json::json!([4, 3])),
            ("dtype", "f16".into()),
            ("winograd", false.into()),
        ];
        for (k, val) in edits {
            let mut e = v.clone();
            e[k] = val;
            let r = Layout::check(&e.to_string(), &cfg);
            assert!(matches!(r, Err(LoadError::Layout { .. })), "{k}: {r:?}");
        }
        let mut e = v.clone();
        e["winograd_tensors"].as_array_mut().unwrap().pop();
        assert!(matches!(Layout::check(&e.to_string(), &cfg), Err(LoadError::Layout { .. })));
        let mut e = v.clone();
        e["winograd_tensors"].as_array_mut().unwrap().swap(0, 1);
        assert!(matches!(Layout::check(&e.to_string(), &cfg), Err(LoadError::Layout { .. })));
        assert!(Layout::check("{\"version\":2}", &cfg).is_err());
        let extra = json.replacen('{', "{\"pad\":0,", 1);
        assert!(Layout::check(&extra, &cfg).is_err());
        assert!(Layout::check(&(json.clone() + "x"), &cfg).is_err());
        // Without Winograd filters: an empty list.
        let off = Layout::new(&cfg, false);
        assert_eq!(Layout::check(&off.to_json(&cfg).unwrap(), &cfg).unwrap(), off);
    }
}
