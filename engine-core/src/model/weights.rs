//! Reading a converted weight file: checked header, metadata, and every
//! tensor validated against `format::tensor_specs` (names, dtype, shape,
//! finiteness), with a check that every tensor in the file is used.

// Parsing code: every index and every size read from a file is checked.
#![deny(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use alloc::borrow::Cow;
use alloc::string::String;
use alloc::vec::Vec;

use safetensors::tensor::{Dtype, SafeTensors};

use crate::error::{self, dims, name, LoadError};
use crate::format::packed::{self, Item, Kind, Layout};
use crate::format::{self, limits, ModelConfig, Role, WeightDtype};
use crate::kernels::{try_collect, PackedA, PackedB, StoreView, Winograd3x3};

/// The tensors of a validated file (borrowed from the caller's bytes) in
/// the order of [`format::tensor_specs`], the one table of names and
/// shapes: the model's loaders walk it in that order and take their sizes
/// from the shapes it gives, so no loader spells a name or a shape. Each
/// tensor of a plain file is decoded to f32 only when taken, so loading
/// holds at most one decoded tensor beside the model being built; a
/// prepacked file's tensors ([`format::packed`]) are handed out borrowed,
/// already in the kernels' layout. Whatever is left at the end means the
/// loaders and the table disagree, reported as an error.
#[derive(Debug)]
pub(crate) struct TensorStore<'f, 'a> {
    src: Src<'f, 'a>,
    /// The next tensor to take.
    next: usize,
    dtype: WeightDtype,
    /// Build (plain file) or use (prepacked file) Winograd filters where a
    /// convolution qualifies ([`crate::model::LoadOptions::winograd`]).
    pub(crate) winograd: bool,
    /// Prepacking a plain file (`Model::prepack`): the payload of every
    /// tensor of [`packed::packed_specs`], in order, as the loaders built it.
    pub(crate) record: Option<Payloads>,
}

/// `'f`: the file's bytes; `'a`: what the model may borrow (a plain
/// file's model borrows nothing, so `'a` may outlive `'f`).
#[derive(Debug)]
enum Src<'f, 'a> {
    /// Table order: name, shape, role, bytes and (f16 files) the exponent.
    Plain(Vec<PlainTensor<'f>>),
    /// A prepacked file's tensors in the rule's order.
    Packed(Vec<Item<'a>>),
}

/// The payloads recorded for a prepacked file, in rule order.
pub(crate) type Payloads = Vec<Vec<u8>>;

/// A plain file's tensor: name, shape, role, bytes and the f16 exponent.
type PlainTensor<'f> = (String, Vec<usize>, Role, &'f [u8], i32);

/// The next prepacked operand: panels (with factors), kind, shape and a
/// convolution's stride and pad.
type PackedOperand<'a> = (StoreView<'a>, Kind, error::Dims, Option<(usize, usize)>);

/// One tensor taken from the store as f32 values: decoded (plain file) or
/// borrowed (prepacked file).
#[derive(Debug)]
pub(crate) struct Tensor<'a> {
    /// Kept for errors (fixed capacity: taking a tensor allocates nothing
    /// but a plain file's decoded values).
    pub name: error::Name,
    pub shape: error::Dims,
    pub data: Cow<'a, [f32]>,
    /// f16 files: `data * 2^e` are exactly the stored halves (0 for f32),
    /// for keeping them half in memory (`PackedA::into_f16`).
    pub e: i32,
}

impl Tensor<'_> {
    /// The shape as `N` dimensions, or a shape error naming the tensor.
    pub(crate) fn dims<const N: usize>(&self) -> Result<[usize; N], LoadError> {
        <[usize; N]>::try_from(self.shape.as_slice()).map_err(|_| self.shape_error(&[0; N]))
    }

    /// Check the shape, or a shape error naming the tensor.
    pub(crate) fn expect(self, shape: &[usize]) -> Result<Self, LoadError> {
        if self.shape == shape {
            Ok(self)
        } else {
            Err(self.shape_error(shape))
        }
    }

    pub(crate) fn shape_error(&self, expected: &[usize]) -> LoadError {
        LoadError::Shape { name: self.name.clone(), expected: dims(expected), found: self.shape.clone() }
    }
}

/// A convolution's operands as the model keeps them.
pub(crate) struct ConvParts<'a> {
    pub w: PackedA<'a>,
    pub b: Cow<'a, [f32]>,
    pub wino: Option<Winograd3x3<'a>>,
    pub c_out: usize,
    pub c_in: usize,
    pub k: usize,
}

/// A linear layer's (or a stack's) operands.
pub(crate) struct LinearParts<'a> {
    pub w: PackedB<'a>,
    pub b: Cow<'a, [f32]>,
    /// Outputs (all members of a stack together), inputs.
    pub out: usize,
    pub inp: usize,
}

/// The position table's source: the level embedding (plain file) or the
/// table itself (prepacked file).
pub(crate) enum PosSource<'a> {
    LevelEmbed(Vec<f32>),
    Table(&'a [f32]),
}

fn table_error(what: &'static str) -> LoadError {
    LoadError::Config { what }
}

fn f32_bytes(v: &[f32]) -> Result<Vec<u8>, LoadError> {
    Ok(try_collect(v.len().saturating_mul(4), v.iter().flat_map(|x| x.to_le_bytes()))?)
}

fn u16_bytes(v: &[u16]) -> Result<Vec<u8>, LoadError> {
    Ok(try_collect(v.len().saturating_mul(2), v.iter().flat_map(|x| x.to_le_bytes()))?)
}

/// A prepacked tensor's payload as f32 (aligned, checked at read).
fn as_f32<'b>(it: &Item<'b>) -> Result<&'b [f32], LoadError> {
    bytemuck::try_cast_slice(it.bytes).map_err(|_| LoadError::Misaligned { name: name(&it.spec.name), align: 4 })
}

fn as_u16<'b>(it: &Item<'b>) -> Result<&'b [u16], LoadError> {
    bytemuck::try_cast_slice(it.bytes).map_err(|_| LoadError::Misaligned { name: name(&it.spec.name), align: 2 })
}

impl<'f, 'a> TensorStore<'f, 'a> {
    /// The same plain file's store for a model of any lifetime (it
    /// borrows nothing from the file); `None` for a prepacked file.
    pub(crate) fn into_plain<'o>(self) -> Option<TensorStore<'f, 'o>> {
        match self.src {
            Src::Plain(t) => Some(TensorStore {
                src: Src::Plain(t),
                next: self.next,
                dtype: self.dtype,
                winograd: self.winograd,
                record: self.record,
            }),
            Src::Packed(_) => None,
        }
    }

    /// Whether the file is prepacked.
    pub(crate) fn is_packed(&self) -> bool {
        matches!(self.src, Src::Packed(_))
    }

    /// Record a prepacked payload (prepacking only).
    fn rec(&mut self, bytes: impl FnOnce() -> Result<Vec<u8>, LoadError>) -> Result<(), LoadError> {
        if let Some(r) = self.record.as_mut() {
            r.try_reserve(1).map_err(|_| LoadError::OutOfMemory { bytes: core::mem::size_of::<Vec<u8>>() })?;
            r.push(bytes()?);
        }
        Ok(())
    }

    /// The role of the next tensor of a plain file.
    fn plain_role(&self) -> Option<Role> {
        match &self.src {
            Src::Plain(t) => t.get(self.next).map(|t| t.2),
            Src::Packed(_) => None,
        }
    }

    /// The next tensor of a plain file, decoded to f32 (f16 widened
    /// exactly, then scaled by `2^-e`).
    fn plain_next(&mut self) -> Result<Tensor<'a>, LoadError> {
        let Src::Plain(t) = &self.src else {
            return Err(table_error("a plain tensor taken from a prepacked file"));
        };
        let (name, shape, _, bytes, e) =
            t.get(self.next).ok_or(table_error("the model reads past the end of its tensor table"))?;
        self.next = self.next.saturating_add(1);
        let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let shape_err = || LoadError::Shape { name: error::name(name), expected: dims(shape), found: dims(shape) };
        let data = decode(bytes, self.dtype, n.ok_or_else(shape_err)?, *e)?.ok_or_else(shape_err)?;
        Ok(Tensor { name: error::name(name), shape: dims(shape), data: Cow::Owned(data), e: *e })
    }

    /// The next prepacked tensor, which must be of the kind `ok` accepts.
    fn item(&mut self, ok: impl Fn(&Kind) -> bool) -> Result<&Item<'a>, LoadError> {
        let Src::Packed(items) = &self.src else {
            return Err(table_error("a prepacked tensor taken from a plain file"));
        };
        let it = items.get(self.next).ok_or(table_error("the model reads past the end of its tensor table"))?;
        self.next = self.next.saturating_add(1);
        if ok(&it.spec.kind) {
            Ok(it)
        } else {
            Err(table_error("the model's loaders and the prepacked rule disagree on a tensor's kind"))
        }
    }

    /// The next tensor of the table as f32 values: a plain file's decoded,
    /// a prepacked file's borrowed.
    pub(crate) fn next(&mut self) -> Result<Tensor<'a>, LoadError> {
        if self.is_packed() {
            let it = self.item(|k| matches!(k, Kind::Values { .. }))?;
            let (n, shape) = (error::name(&it.spec.name), dims(&it.spec.shape));
            let data = as_f32(it)?;
            return Ok(Tensor { name: n, shape, data: Cow::Borrowed(data), e: 0 });
        }
        let role = self.plain_role();
        let t = self.plain_next()?;
        if role == Some(Role::Values) {
            self.rec(|| f32_bytes(&t.data))?;
        }
        Ok(t)
    }

    /// The next tensor, which must have `shape` (a size the model derived
    /// from an earlier tensor of the table).
    pub(crate) fn next_shaped(&mut self, shape: &[usize]) -> Result<Tensor<'a>, LoadError> {
        self.next()?.expect(shape)
    }

    /// The level embedding `[levels, d]` (plain file), or the position
    /// table `[S, d]` it becomes (prepacked file).
    pub(crate) fn position(&mut self, levels: usize, d: usize, tokens: usize) -> Result<PosSource<'a>, LoadError> {
        if self.is_packed() {
            let it = self.item(|k| matches!(k, Kind::Values { .. }))?;
            if it.spec.shape != [tokens, d] {
                return Err(table_error("the prepacked position table has another shape than the model's"));
            }
            return Ok(PosSource::Table(as_f32(it)?));
        }
        if self.plain_role() != Some(Role::LevelEmbed) {
            return Err(table_error("the model reads the level embedding where the table has another tensor"));
        }
        let t = self.plain_next()?.expect(&[levels, d])?;
        Ok(PosSource::LevelEmbed(t.data.into_owned()))
    }

    /// Record the position table built from the level embedding.
    pub(crate) fn record_position(&mut self, pos: &[f32]) -> Result<(), LoadError> {
        self.rec(|| f32_bytes(pos))
    }

    /// Whether the file stores half-precision weights (the GEMM weights
    /// then stay half in memory, see `kernels::f16`).
    pub(crate) fn half_weights(&self) -> bool {
        self.dtype == WeightDtype::F16
    }

    /// The next convolution (weight `[c_out, c_in, k, k]` and bias) of a
    /// layer with `stride` and `pad`: packed as the GEMM's `A` (plain file)
    /// or borrowed (prepacked), with its Winograd filters where the engine
    /// uses them.
    pub(crate) fn conv(&mut self, stride: usize, pad: usize) -> Result<ConvParts<'a>, LoadError> {
        if self.is_packed() {
            return self.packed_conv(stride, pad);
        }
        if self.plain_role() != Some(Role::Conv { stride, pad }) {
            return Err(table_error("a convolution's stride or pad differs from the tensor table's"));
        }
        let wt = self.plain_next()?;
        let [c_out, c_in, k, kw] = wt.dims()?;
        if k != kw || k == 0 || stride == 0 {
            return Err(wt.shape_error(&[c_out, c_in, k, k]));
        }
        let b = self.plain_next()?.expect(&[c_out])?.data;
        let (w, e) = (wt.data, wt.e);
        let wino = if self.winograd && packed::winograd_eligible(c_in, k, stride, pad, self.dtype) {
            Some(Winograd3x3::from_oihw(&w, c_out, c_in)?)
        } else {
            None
        };
        let mut w = PackedA::from_rows(&w, c_out, c_in.saturating_mul(k).saturating_mul(k))?;
        if self.half_weights() {
            w = w.into_f16(e)?;
        }
        self.rec_view(w.view())?;
        if let Some(wn) = &wino {
            let u = wn.packings();
            let n: usize = u.iter().map(PackedA::bytes).sum();
            self.rec(|| {
                let mut all = Vec::new();
                all.try_reserve_exact(n).map_err(|_| LoadError::OutOfMemory { bytes: n })?;
                for p in u {
                    if let StoreView::F32(v) = p.view() {
                        all.extend(v.iter().flat_map(|x| x.to_le_bytes()));
                    }
                }
                Ok(all)
            })?;
        }
        self.rec(|| f32_bytes(&b))?;
        Ok(ConvParts { w, b, wino, c_out, c_in, k })
    }

    /// Record an operand's panels (and an f16 operand's factors).
    fn rec_view(&mut self, v: StoreView<'_>) -> Result<(), LoadError> {
        match v {
            StoreView::F32(d) => self.rec(|| f32_bytes(d)),
            StoreView::F16 { bits, scales } => {
                self.rec(|| u16_bytes(bits))?;
                self.rec(|| f32_bytes(scales))
            }
        }
    }

    /// The panels (and an f16 operand's factors) of the next prepacked
    /// operand.
    fn packed_view(&mut self, ok: impl Fn(&Kind) -> bool) -> Result<PackedOperand<'a>, LoadError> {
        let half = self.half_weights();
        let it = self.item(ok)?;
        let (kind, shape, conv) = (it.spec.kind, dims(&it.spec.shape), it.spec.conv);
        if !half {
            return Ok((StoreView::F32(as_f32(it)?), kind, shape, conv));
        }
        let bits = as_u16(it)?;
        let sc = self.item(|k| matches!(k, Kind::Scales { .. }))?;
        Ok((StoreView::F16 { bits, scales: as_f32(sc)? }, kind, shape, conv))
    }

    fn packed_conv(&mut self, stride: usize, pad: usize) -> Result<ConvParts<'a>, LoadError> {
        let (view, _, shape, conv) = self.packed_view(|k| matches!(k, Kind::PanelsA { .. }))?;
        let &[c_out, c_in, k, _] = shape.as_slice() else {
            return Err(table_error("a prepacked convolution without a 4-d shape"));
        };
        if conv != Some((stride, pad)) {
            return Err(table_error("a convolution's stride or pad differs from the tensor table's"));
        }
        let w = PackedA::from_packed(view, c_out, c_in.saturating_mul(k).saturating_mul(k))?;
        let mut wino = None;
        let next_is_wino = match &self.src {
            Src::Packed(items) => items.get(self.next).is_some_and(|i| matches!(i.spec.kind, Kind::Winograd { .. })),
            Src::Plain(_) => false,
        };
        if next_is_wino {
            let it = self.item(|k| matches!(k, Kind::Winograd { .. }))?;
            let u = as_f32(it)?;
            // LoadOptions::winograd off: the filters stay unused in the file.
            if self.winograd {
                wino = Some(Winograd3x3::from_packed(u, c_out, c_in)?);
            }
        }
        let b = self.next_shaped(&[c_out])?.data;
        Ok(ConvParts { w, b, wino, c_out, c_in, k })
    }

    /// The next linear layer (weight `[out, in]` and bias), or the stack of
    /// layers it heads in the table (outputs side by side): packed as the
    /// GEMM's `B` (plain file) or borrowed (prepacked).
    pub(crate) fn linear(&mut self) -> Result<LinearParts<'a>, LoadError> {
        if self.is_packed() {
            return self.packed_linear();
        }
        let Some(Role::Linear { stack }) = self.plain_role() else {
            return Err(table_error("the model reads a linear layer where the table has another tensor"));
        };
        if stack == 0 {
            return Err(table_error("the model reads a stacked linear layer's member on its own"));
        }
        let mut parts = try_collect(stack, core::iter::empty())?;
        for j in 0..stack {
            if j > 0 && self.plain_role() != Some(Role::Linear { stack: 0 }) {
                return Err(table_error("a linear stack's members do not follow it in the table"));
            }
            let w = self.plain_next()?;
            let [out, _] = w.dims()?;
            let b = self.plain_next()?.expect(&[out])?;
            parts.push((w, b));
        }
        let inp = parts.first().and_then(|(w, _)| w.shape.get(1).copied()).unwrap_or(0);
        let ws: Vec<(&[f32], usize)> =
            try_collect(stack, parts.iter().map(|(w, _)| (&*w.data, w.shape.first().copied().unwrap_or(0))))?;
        let mut w = PackedB::from_nk_stacked(&ws, inp)?;
        let out = w.n();
        if self.half_weights() {
            let cols = try_collect(
                out,
                parts.iter().flat_map(|(w, _)| core::iter::repeat_n(w.e, w.shape.first().copied().unwrap_or(0))),
            )?;
            w = w.into_f16_cols(&cols)?;
        }
        let b = try_collect(out, parts.iter().flat_map(|(_, b)| b.data.iter().copied()))?;
        self.rec_view(w.view())?;
        self.rec(|| f32_bytes(&b))?;
        Ok(LinearParts { w, b: Cow::Owned(b), out, inp })
    }

    fn packed_linear(&mut self) -> Result<LinearParts<'a>, LoadError> {
        let (view, kind, _, _) = self.packed_view(|k| matches!(k, Kind::PanelsB { .. }))?;
        let Kind::PanelsB { n, k } = kind else {
            return Err(table_error("a prepacked linear layer without its geometry"));
        };
        let w = PackedB::from_packed(view, n, k)?;
        let b = self.next_shaped(&[n])?.data;
        Ok(LinearParts { w, b, out: n, inp: k })
    }

    /// The next weight `[out, in]` with its bias, split by rows into two
    /// linear layers as the table says (`Role::Split`: attention's
    /// `in_proj`, q and k together, v apart).
    pub(crate) fn split_linear(&mut self) -> Result<[LinearParts<'a>; 2], LoadError> {
        if self.is_packed() {
            return Ok([self.packed_linear()?, self.packed_linear()?]);
        }
        let Some(Role::Split { first }) = self.plain_role() else {
            return Err(table_error("the model splits a weight the table does not split"));
        };
        let w = self.plain_next()?;
        let [out, inp] = w.dims()?;
        let b = self.plain_next()?.expect(&[out])?;
        let rows = |r: core::ops::Range<usize>| -> Result<(&[f32], &[f32]), LoadError> {
            let ws = w.data.get(r.start.saturating_mul(inp)..r.end.saturating_mul(inp));
            match (ws, b.data.get(r)) {
                (Some(ws), Some(bs)) => Ok((ws, bs)),
                _ => Err(w.shape_error(&[out, inp])),
            }
        };
        let mut make = |r: core::ops::Range<usize>| -> Result<LinearParts<'a>, LoadError> {
            let (ws, bs) = rows(r)?;
            let n = bs.len();
            let mut pw = PackedB::from_nk(ws, n, inp)?;
            if self.dtype == WeightDtype::F16 {
                pw = pw.into_f16(w.e)?;
            }
            let bias = try_collect(n, bs.iter().copied())?;
            self.rec_view(pw.view())?;
            self.rec(|| f32_bytes(&bias))?;
            Ok(LinearParts { w: pw, b: Cow::Owned(bias), out: n, inp })
        };
        Ok([make(0..first)?, make(first..out)?])
    }

    /// Error if anything was not taken.
    pub(crate) fn finish(self) -> Result<Option<Payloads>, LoadError> {
        let left = match self.src {
            Src::Plain(t) => t.into_iter().nth(self.next).map(|t| t.0),
            Src::Packed(t) => t.into_iter().nth(self.next).map(|t| t.spec.name),
        };
        match left {
            Some(n) => Err(LoadError::UnexpectedTensor { name: name(&n) }),
            None => Ok(self.record),
        }
    }
}

/// The `__metadata__` of a safetensors header; the tensor entries are
/// skipped (`serde` ignores unknown fields without building them).
#[derive(serde::Deserialize)]
struct OnlyMetadata {
    #[serde(rename = "__metadata__")]
    metadata: Option<alloc::collections::BTreeMap<String, String>>,
}

pub(crate) fn dtype_name(d: Dtype) -> heapless::String<16> {
    let mut s = heapless::String::new();
    let _ = core::fmt::Write::write_fmt(&mut s, format_args!("{d:?}"));
    s
}

/// Parse and validate a converted file. Returns the configuration and the
/// tensors; nothing is trusted from the file before it is checked.
pub(crate) fn read(bytes: &[u8]) -> Result<(ModelConfig, TensorStore<'_, '_>), LoadError> {
    // Cap the JSON header before the parser sees it (the crate's own cap is
    // 100 MB).
    let len_bytes: [u8; 8] = bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or(LoadError::Safetensors { reason: "file shorter than the 8-byte header length" })?;
    let header_len = u64::from_le_bytes(len_bytes);
    if header_len > limits::MAX_HEADER_BYTES as u64 {
        return Err(LoadError::Limit {
            what: "safetensors header bytes",
            value: usize::try_from(header_len).unwrap_or(usize::MAX),
            limit: limits::MAX_HEADER_BYTES,
        });
    }
    let st = SafeTensors::deserialize(bytes).map_err(|_| LoadError::Safetensors {
        reason: "malformed header (JSON, offsets or sizes do not match the bytes)",
    })?;
    // The crate keeps `__metadata__` to itself once deserialized; reading
    // the header a second time for it only (every tensor entry skipped
    // unparsed) costs far fewer allocations than a second full parse.
    let header = usize::try_from(header_len)
        .ok()
        .and_then(|n| bytes.get(8..n.checked_add(8)?))
        .and_then(|h| core::str::from_utf8(h).ok())
        .ok_or(LoadError::Safetensors { reason: "malformed header (JSON, offsets or sizes do not match the bytes)" })?;
    let meta: OnlyMetadata = serde_json::from_str(header).map_err(|_| LoadError::Safetensors {
        reason: "malformed header (JSON, offsets or sizes do not match the bytes)",
    })?;
    let md = meta
        .metadata
        .as_ref()
        .ok_or(LoadError::Metadata { what: "no __metadata__ (not a converted gaze-detr file)" })?;
    match md.get(format::META_FORMAT) {
        Some(v) if v == format::FORMAT_NAME => {}
        Some(_) => return Err(LoadError::Metadata { what: "gaze_detr.format names another format" }),
        None => return Err(LoadError::Metadata { what: "gaze_detr.format missing (not a converted gaze-detr file)" }),
    }
    let cfg_json = md.get(format::META_CONFIG).ok_or(LoadError::Metadata { what: "gaze_detr.config missing" })?;
    let cfg = format::parse_config(cfg_json)?;

    if st.len() > limits::MAX_TENSORS {
        return Err(LoadError::Limit { what: "tensor count", value: st.len(), limit: limits::MAX_TENSORS });
    }
    if let Some(l) = md.get(packed::META_LAYOUT) {
        let layout = Layout::parse(l, &cfg)?;
        if md.contains_key(format::META_F16_EXPONENTS) {
            // A prepacked f16 file keeps its factors in `.scales` tensors.
            return Err(LoadError::Metadata { what: "gaze_detr.f16_exponents in a prepacked file" });
        }
        let items = packed::items(&st, &cfg, &layout)?;
        let dtype = cfg.dtype;
        return Ok((
            cfg,
            TensorStore { src: Src::Packed(items), next: 0, dtype, winograd: layout.winograd, record: None },
        ));
    }
    let specs = format::tensor_specs(&cfg);
    // Anything in the file that the configuration does not use is an error
    // (never silently ignored).
    for name in st.names() {
        if !specs.iter().any(|s| s.name == name) {
            return Err(LoadError::UnexpectedTensor { name: error::name(name) });
        }
    }
    let (want, want_name) = match cfg.dtype {
        WeightDtype::F32 => (Dtype::F32, "F32"),
        WeightDtype::F16 => (Dtype::F16, "F16"),
    };
    // f16 files: the per-tensor exponents, in spec order (absent: plain half).
    let exponents = match (cfg.dtype, md.get(format::META_F16_EXPONENTS)) {
        (WeightDtype::F16, Some(j)) => format::parse_f16_exponents(j, specs.len())?,
        (WeightDtype::F32, Some(_)) => {
            return Err(LoadError::Metadata { what: "gaze_detr.f16_exponents in an f32 file" })
        }
        (_, None) => alloc::vec![0; specs.len()],
    };
    let mut tensors = Vec::with_capacity(specs.len());
    for (spec, &e) in specs.iter().zip(&exponents) {
        let view = st.tensor(&spec.name).map_err(|_| LoadError::MissingTensor { name: name(&spec.name) })?;
        if view.shape() != spec.shape.as_slice() {
            return Err(LoadError::Shape {
                name: name(&spec.name),
                expected: dims(&spec.shape),
                found: dims(view.shape()),
            });
        }
        if view.dtype() != want {
            return Err(LoadError::DType {
                name: name(&spec.name),
                expected: want_name,
                found: dtype_name(view.dtype()),
            });
        }
        let n = spec.numel();
        if n > limits::MAX_TENSOR_ELEMS {
            return Err(LoadError::Limit { what: "tensor elements", value: n, limit: limits::MAX_TENSOR_ELEMS });
        }
        let data = view.data();
        let width = match cfg.dtype {
            WeightDtype::F32 => 4,
            WeightDtype::F16 => 2,
        };
        if n.checked_mul(width) != Some(data.len()) {
            return Err(LoadError::Shape {
                name: name(&spec.name),
                expected: dims(&spec.shape),
                found: dims(view.shape()),
            });
        }
        if !all_finite(data, cfg.dtype) {
            return Err(LoadError::NonFinite { name: name(&spec.name) });
        }
        tensors.push((spec.name.clone(), spec.shape.clone(), spec.role, data, e));
    }
    let dtype = cfg.dtype;
    Ok((cfg, TensorStore { src: Src::Plain(tensors), next: 0, dtype, winograd: true, record: None }))
}

/// Whether every little-endian value is finite (no NaN, no infinity): an
/// f16 value with all exponent bits set, or such an f32.
pub(crate) fn all_finite(bytes: &[u8], dtype: WeightDtype) -> bool {
    match dtype {
        WeightDtype::F32 => bytes
            .chunks_exact(4)
            .all(|c| c.try_into().is_ok_and(|b| u32::from_le_bytes(b) & 0x7f80_0000 != 0x7f80_0000)),
        WeightDtype::F16 => {
            bytes.chunks_exact(2).all(|c| c.try_into().is_ok_and(|b| u16::from_le_bytes(b) & 0x7c00 != 0x7c00))
        }
    }
}

/// Little-endian bytes to f32 (f16 widened and scaled by `2^-e`, both
/// exact), allocated fallibly. `Ok(None)` if the byte length does not
/// match `n` elements.
fn decode(bytes: &[u8], dtype: WeightDtype, n: usize, e: i32) -> Result<Option<Vec<f32>>, LoadError> {
    let width = match dtype {
        WeightDtype::F32 => 4,
        WeightDtype::F16 => 2,
    };
    if Some(bytes.len()) != n.checked_mul(width) {
        return Ok(None);
    }
    let v = match dtype {
        WeightDtype::F32 => try_collect(
            n,
            bytes.chunks_exact(4).map(|c| <[u8; 4]>::try_from(c).map(f32::from_le_bytes).unwrap_or(f32::NAN)),
        )?,
        WeightDtype::F16 => {
            let Some(ne) = e.checked_neg() else { return Ok(None) };
            let scale = crate::kernels::f16::pow2(ne);
            try_collect(
                n,
                bytes.chunks_exact(2).map(|c| {
                    <[u8; 2]>::try_from(c).map(|b| f16_to_f32(u16::from_le_bytes(b)) * scale).unwrap_or(f32::NAN)
                }),
            )?
        }
    };
    Ok(Some(v))
}

/// IEEE half to single, exact (subnormals, inf and NaN included).
pub(crate) fn f16_to_f32(h: u16) -> f32 {
    half::f16::from_bits(h).to_f32()
}

#[cfg(test)]
mod tests {
    use super::f16_to_f32;

    #[test]
    fn f16_widening_matches_known_values() {
        // Bit patterns of IEEE half from the standard's tables.
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 5.960_464_5e-8); // smallest subnormal 2^-24
        assert_eq!(f16_to_f32(0x03ff), 6.097_555e-5); // largest subnormal
        assert_eq!(f16_to_f32(0x0400), 6.103_515_6e-5); // smallest normal 2^-14
        assert!(f16_to_f32(0x7c00).is_infinite());
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
    }
}
