//! Reading a converted weight file: checked header, metadata, and every
//! tensor validated against `format::tensor_specs` (names, dtype, shape,
//! finiteness), with a check that every tensor in the file is used.

// Parsing code: every index and every size read from a file is checked.
#![deny(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

#[cfg(feature = "alloc")]
use alloc::vec::Vec;

#[cfg(feature = "alloc")]
use safetensors::tensor::{Dtype, SafeTensors};

use crate::error::{self, dims, name, LoadError};
use crate::format::header::Header;
use crate::format::packed::{self, Item, Kind, Layout, PackedIter};
#[cfg(feature = "alloc")]
use crate::format::Role;
use crate::format::{self, limits, ModelConfig, WeightDtype};
#[cfg(feature = "alloc")]
use crate::kernels::try_collect;
use crate::kernels::{PackedA, PackedB, StoreView, Winograd3x3};
use crate::mem::Buf;

/// Longest `gaze_detr.config` JSON a loader reads (unescaped onto the
/// stack; a paper configuration takes under 1 KiB).
pub const MAX_CONFIG_JSON: usize = 4 << 10;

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
    #[cfg(feature = "alloc")]
    pub(crate) record: Option<Payloads>,
}

/// `'f`: the file's bytes; `'a`: what the model may borrow (a plain
/// file's model borrows nothing, so `'a` may outlive `'f`).
#[derive(Debug)]
enum Src<'f, 'a> {
    /// Table order: name, shape, role, bytes and (f16 files) the exponent.
    #[cfg(feature = "alloc")]
    Plain(Vec<PlainTensor<'f>>),
    /// A prepacked file: the rule's tensors generated one at a time, each
    /// the next `stored_bytes` of the data section (`read` checked that
    /// the header lists exactly the rule's tensors, in the rule's order,
    /// tiling the data section); nothing is allocated.
    Packed { rule: PackedIter, data: &'a [u8], off: usize, _file: core::marker::PhantomData<&'f [u8]> },
}

/// The payloads recorded for a prepacked file, in rule order.
#[cfg(feature = "alloc")]
pub(crate) type Payloads = Vec<Vec<u8>>;

/// A plain file's tensor: name, shape, role, bytes and the f16 exponent.
#[cfg(feature = "alloc")]
type PlainTensor<'f> = (error::Name, error::Dims, Role, &'f [u8], i32);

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
    pub data: Buf<'a, f32>,
    /// f16 files: `data * 2^e` are exactly the stored halves (0 for f32),
    /// for keeping them half in memory (`PackedA::into_f16`; plain files).
    #[cfg_attr(not(feature = "alloc"), allow(dead_code))]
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
    pub b: Buf<'a, f32>,
    pub wino: Option<Winograd3x3<'a>>,
    pub c_out: usize,
    pub c_in: usize,
    pub k: usize,
}

/// A linear layer's (or a stack's) operands.
pub(crate) struct LinearParts<'a> {
    pub w: PackedB<'a>,
    pub b: Buf<'a, f32>,
    /// Outputs (all members of a stack together), inputs.
    pub out: usize,
    pub inp: usize,
}

/// The position table's source: the level embedding (plain file) or the
/// table itself (prepacked file).
pub(crate) enum PosSource<'a> {
    #[cfg(feature = "alloc")]
    LevelEmbed(Vec<f32>),
    Table(&'a [f32]),
}

fn table_error(what: &'static str) -> LoadError {
    LoadError::Config { what }
}

#[cfg(feature = "alloc")]
fn f32_bytes(v: &[f32]) -> Result<Vec<u8>, LoadError> {
    Ok(try_collect(v.len().saturating_mul(4), v.iter().flat_map(|x| x.to_le_bytes()))?)
}

#[cfg(feature = "alloc")]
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
    #[cfg(feature = "alloc")]
    pub(crate) fn into_plain<'o>(self) -> Option<TensorStore<'f, 'o>> {
        match self.src {
            Src::Plain(t) => Some(TensorStore {
                src: Src::Plain(t),
                next: self.next,
                dtype: self.dtype,
                winograd: self.winograd,
                record: self.record,
            }),
            Src::Packed { .. } => None,
        }
    }

    /// Whether the file is prepacked.
    #[cfg(feature = "alloc")]
    pub(crate) fn is_packed(&self) -> bool {
        matches!(self.src, Src::Packed { .. })
    }

    /// Record a prepacked payload (prepacking only).
    #[cfg(feature = "alloc")]
    fn rec(&mut self, bytes: impl FnOnce() -> Result<Vec<u8>, LoadError>) -> Result<(), LoadError> {
        if let Some(r) = self.record.as_mut() {
            r.try_reserve(1).map_err(|_| LoadError::OutOfMemory { bytes: core::mem::size_of::<Vec<u8>>() })?;
            r.push(bytes()?);
        }
        Ok(())
    }

    /// The role of the next tensor of a plain file.
    #[cfg(feature = "alloc")]
    fn plain_role(&self) -> Option<Role> {
        match &self.src {
            Src::Plain(t) => t.get(self.next).map(|t| t.2),
            Src::Packed { .. } => None,
        }
    }

    /// The next tensor of a plain file, decoded to f32 (f16 widened
    /// exactly, then scaled by `2^-e`).
    #[cfg(feature = "alloc")]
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
        Ok(Tensor { name: error::name(name), shape: dims(shape), data: Buf::Owned(data), e: *e })
    }

    /// The next prepacked tensor, which must be of the kind `ok` accepts:
    /// the rule's next tensor, checked against the header's next entry.
    // Without `alloc` a store is always prepacked (the pattern is then
    // irrefutable).
    #[allow(irrefutable_let_patterns)]
    fn item(&mut self, ok: impl Fn(&Kind) -> bool) -> Result<Item<'a>, LoadError> {
        let Src::Packed { rule, data, off, .. } = &mut self.src else {
            return Err(table_error("a prepacked tensor taken from a plain file"));
        };
        let spec = rule.next_spec()?.ok_or(table_error("the model reads past the end of its tensor table"))?;
        self.next = self.next.saturating_add(1);
        if !ok(&spec.kind) {
            return Err(table_error("the model's loaders and the prepacked rule disagree on a tensor's kind"));
        }
        let end = off.checked_add(packed::stored_bytes(&spec)?);
        let bytes = end.and_then(|e| data.get(*off..e)).ok_or(LoadError::MissingTensor { name: spec.name.clone() })?;
        *off = end.unwrap_or(usize::MAX);
        packed::check_payload(spec, bytes)
    }

    /// The kind of the prepacked rule's next tensor.
    fn peek_kind(&mut self) -> Result<Option<Kind>, LoadError> {
        match &mut self.src {
            Src::Packed { rule, .. } => Ok(rule.peek()?.map(|s| s.kind)),
            #[cfg(feature = "alloc")]
            Src::Plain(_) => Ok(None),
        }
    }

    /// The next tensor of the table as f32 values: a plain file's decoded,
    /// a prepacked file's borrowed.
    pub(crate) fn next(&mut self) -> Result<Tensor<'a>, LoadError> {
        #[cfg(feature = "alloc")]
        if !self.is_packed() {
            return self.plain_values();
        }
        let it = self.item(|k| matches!(k, Kind::Values { .. }))?;
        let data = as_f32(&it)?;
        Ok(Tensor { name: it.spec.name, shape: it.spec.shape, data: Buf::Borrowed(data), e: 0 })
    }

    #[cfg(feature = "alloc")]
    fn plain_values(&mut self) -> Result<Tensor<'a>, LoadError> {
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
        #[cfg(feature = "alloc")]
        if !self.is_packed() {
            if self.plain_role() != Some(Role::LevelEmbed) {
                return Err(table_error("the model reads the level embedding where the table has another tensor"));
            }
            let t = self.plain_next()?.expect(&[levels, d])?;
            return Ok(PosSource::LevelEmbed(t.data.into_vec()));
        }
        let _ = levels;
        let it = self.item(|k| matches!(k, Kind::Values { .. }))?;
        if it.spec.shape != [tokens, d] {
            return Err(table_error("the prepacked position table has another shape than the model's"));
        }
        Ok(PosSource::Table(as_f32(&it)?))
    }

    /// Record the position table built from the level embedding.
    #[cfg(feature = "alloc")]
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
        #[cfg(feature = "alloc")]
        if !self.is_packed() {
            return self.plain_conv(stride, pad);
        }
        self.packed_conv(stride, pad)
    }

    #[cfg(feature = "alloc")]
    fn plain_conv(&mut self, stride: usize, pad: usize) -> Result<ConvParts<'a>, LoadError> {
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
            self.rec(|| f32_bytes(wn.values()))?;
        }
        self.rec(|| f32_bytes(&b))?;
        Ok(ConvParts { w, b, wino, c_out, c_in, k })
    }

    /// Record an operand's panels (and an f16 operand's factors).
    #[cfg(feature = "alloc")]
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
        let (kind, conv) = (it.spec.kind, it.spec.conv);
        if !half {
            return Ok((StoreView::F32(as_f32(&it)?), kind, it.spec.shape, conv));
        }
        let bits = as_u16(&it)?;
        let sc = self.item(|k| matches!(k, Kind::Scales { .. }))?;
        Ok((StoreView::F16 { bits, scales: as_f32(&sc)? }, kind, it.spec.shape, conv))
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
        if matches!(self.peek_kind()?, Some(Kind::Winograd { .. })) {
            let it = self.item(|k| matches!(k, Kind::Winograd { .. }))?;
            let u = as_f32(&it)?;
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
        #[cfg(feature = "alloc")]
        if !self.is_packed() {
            return self.plain_linear();
        }
        self.packed_linear()
    }

    #[cfg(feature = "alloc")]
    fn plain_linear(&mut self) -> Result<LinearParts<'a>, LoadError> {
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
        Ok(LinearParts { w, b: Buf::Owned(b), out, inp })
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
        #[cfg(feature = "alloc")]
        if !self.is_packed() {
            return self.plain_split_linear();
        }
        Ok([self.packed_linear()?, self.packed_linear()?])
    }

    #[cfg(feature = "alloc")]
    fn plain_split_linear(&mut self) -> Result<[LinearParts<'a>; 2], LoadError> {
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
            Ok(LinearParts { w: pw, b: Buf::Owned(bias), out: n, inp })
        };
        Ok([make(0..first)?, make(first..out)?])
    }

    /// Error if anything was not taken.
    pub(crate) fn finish(&mut self) -> Result<(), LoadError> {
        match &mut self.src {
            #[cfg(feature = "alloc")]
            Src::Plain(t) => match t.get(self.next) {
                Some(t) => Err(LoadError::UnexpectedTensor { name: name(&t.0) }),
                None => Ok(()),
            },
            Src::Packed { rule, data, off, .. } => {
                if let Some(s) = rule.next_spec()? {
                    return Err(LoadError::UnexpectedTensor { name: s.name });
                }
                if *off != data.len() {
                    return Err(table_error("the model's loaders left prepacked data unread"));
                }
                Ok(())
            }
        }
    }

    /// The payloads recorded while prepacking (taken once).
    #[cfg(feature = "alloc")]
    pub(crate) fn take_record(&mut self) -> Option<Payloads> {
        self.record.take()
    }
}

#[cfg(feature = "alloc")]
pub(crate) fn dtype_name(d: Dtype) -> heapless::String<16> {
    let mut s = heapless::String::new();
    let _ = core::fmt::Write::write_fmt(&mut s, format_args!("{d:?}"));
    s
}

/// Parse and validate a converted file. Returns the configuration and the
/// tensors; nothing is trusted from the file before it is checked. A
/// prepacked file is read without allocating; a plain one needs `alloc`.
pub(crate) fn read(bytes: &[u8]) -> Result<(ModelConfig, TensorStore<'_, '_>), LoadError> {
    let header = Header::parse(bytes)?;
    match header.meta(format::META_FORMAT) {
        Some(v) if v.eq_str(format::FORMAT_NAME) => {}
        Some(_) => return Err(LoadError::Metadata { what: "gaze_detr.format names another format" }),
        None => return Err(LoadError::Metadata { what: "gaze_detr.format missing (not a converted gaze-detr file)" }),
    }
    let cfg_json = header.meta(format::META_CONFIG).ok_or(LoadError::Metadata { what: "gaze_detr.config missing" })?;
    let mut buf = [0u8; MAX_CONFIG_JSON];
    let cfg = format::parse_config(cfg_json.unescape(&mut buf)?)?;
    if header.tensor_count() > limits::MAX_TENSORS {
        return Err(LoadError::Limit {
            what: "tensor count",
            value: header.tensor_count(),
            limit: limits::MAX_TENSORS,
        });
    }
    if let Some(l) = header.meta(packed::META_LAYOUT) {
        if cfg!(target_endian = "big") {
            // The stored values are little-endian; a big-endian CPU would
            // have to convert them, i.e. copy.
            return Err(LoadError::Layout { what: "prepacked files are read in place by little-endian CPUs only" });
        }
        let mut buf = [0u8; packed::MAX_LAYOUT_JSON];
        let layout = Layout::check(l.unescape(&mut buf)?, &cfg)?;
        if header.meta(format::META_F16_EXPONENTS).is_some() {
            // A prepacked f16 file keeps its factors in `.scales` tensors.
            return Err(LoadError::Metadata { what: "gaze_detr.f16_exponents in a prepacked file" });
        }
        if !header.contiguous_in_order() {
            return Err(LoadError::Layout {
                what: "the tensors' data does not follow the header's order (layout version 2 lists them in order)",
            });
        }
        check_packed_entries(&header, &cfg, layout.winograd)?;
        let src = Src::Packed {
            rule: PackedIter::new(&cfg, layout.winograd),
            data: header.data(),
            off: 0,
            _file: core::marker::PhantomData,
        };
        let store = TensorStore {
            src,
            next: 0,
            dtype: cfg.dtype,
            winograd: layout.winograd,
            #[cfg(feature = "alloc")]
            record: None,
        };
        return Ok((cfg, store));
    }
    read_plain(bytes, &header, cfg)
}

/// The header of a prepacked file lists exactly the rule's tensors, in the
/// rule's order (layout version 2), each with the rule's stored length and
/// dtype: one pass over the header beside the rule, nothing allocated.
fn check_packed_entries(header: &Header<'_>, cfg: &ModelConfig, winograd: bool) -> Result<(), LoadError> {
    let mut rule = PackedIter::new(cfg, winograd);
    header.for_each_tensor(|entry| {
        let Some(spec) = rule.next_spec()? else {
            return Err(LoadError::UnexpectedTensor { name: name(entry.name) });
        };
        if entry.name != spec.name.as_str() {
            // Out of the rule's order: a tensor the rule has later (this
            // one is then missing here), or one it does not have at all.
            let mut ahead = rule.clone();
            while let Some(later) = ahead.next_spec()? {
                if later.name.as_str() == entry.name {
                    return Err(LoadError::MissingTensor { name: spec.name });
                }
            }
            return Err(LoadError::UnexpectedTensor { name: name(entry.name) });
        }
        packed::check_entry(&spec, &entry)
    })?;
    match rule.next_spec()? {
        Some(s) => Err(LoadError::MissingTensor { name: s.name }),
        None => Ok(()),
    }
}

#[cfg(not(feature = "alloc"))]
fn read_plain<'f>(
    _: &'f [u8],
    _: &Header<'f>,
    _: ModelConfig,
) -> Result<(ModelConfig, TensorStore<'f, 'f>), LoadError> {
    Err(LoadError::Metadata {
        what: "a plain (not prepacked) weight file needs the `alloc` feature: prepack it (gaze-detr-convert prepack)",
    })
}

/// A plain file: every tensor checked against the table, decoded when the
/// loaders take it.
#[cfg(feature = "alloc")]
fn read_plain<'f>(
    bytes: &'f [u8],
    header: &Header<'f>,
    cfg: ModelConfig,
) -> Result<(ModelConfig, TensorStore<'f, 'f>), LoadError> {
    let st = SafeTensors::deserialize(bytes).map_err(|_| LoadError::Safetensors {
        reason: "malformed header (JSON, offsets or sizes do not match the bytes)",
    })?;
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
    let exponents = match (cfg.dtype, header.meta(format::META_F16_EXPONENTS)) {
        (WeightDtype::F16, Some(j)) => {
            let mut buf = alloc::vec![0u8; j.raw().len()];
            format::parse_f16_exponents(j.unescape(&mut buf)?, specs.len())?
        }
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
#[cfg(feature = "alloc")]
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
#[cfg(feature = "alloc")]
pub(crate) fn f16_to_f32(h: u16) -> f32 {
    half::f16::from_bits(h).to_f32()
}

#[cfg(all(test, feature = "alloc"))]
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
