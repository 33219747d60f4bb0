//! Reading a converted weight file: checked header, metadata, and every
//! tensor validated against `format::tensor_specs` (names, dtype, shape,
//! finiteness), with a check that every tensor in the file is used.

// Parsing code: every index and every size read from a file is checked.
#![deny(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use alloc::string::String;
use alloc::vec::Vec;

use safetensors::tensor::{Dtype, SafeTensors};

use crate::error::{self, dims, name, LoadError};
use crate::format::{self, limits, ModelConfig, WeightDtype};

/// The tensors of a validated file (borrowed from the caller's bytes) in
/// the order of [`format::tensor_specs`], the one table of names and
/// shapes: the model's loaders walk it in that order and take their sizes
/// from the shapes it gives, so no loader spells a name or a shape. Each
/// tensor is decoded to f32 only when taken, so loading holds at most one
/// decoded tensor beside the model being built. Whatever is left at the end
/// means the loaders and the table disagree, reported as an error.
#[derive(Debug)]
pub(crate) struct TensorStore<'a> {
    /// Table order: name, shape, bytes and (f16 files) the exponent `e`.
    tensors: Vec<(String, Vec<usize>, &'a [u8], i32)>,
    /// The next tensor to take.
    next: usize,
    dtype: WeightDtype,
    /// Build Winograd filters where a convolution qualifies
    /// ([`crate::model::LoadOptions::winograd`]).
    pub(crate) winograd: bool,
}

/// One tensor taken from the store, decoded to f32.
#[derive(Debug)]
pub(crate) struct Tensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    /// f16 files: `data * 2^e` are exactly the stored halves (0 for f32),
    /// for keeping them half in memory (`PackedA::into_f16`).
    pub e: i32,
}

impl Tensor {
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
        LoadError::Shape { name: name(&self.name), expected: dims(expected), found: dims(&self.shape) }
    }
}

impl TensorStore<'_> {
    /// The next tensor of the table, decoded to f32 (f16 widened exactly,
    /// then scaled by `2^-e`).
    pub(crate) fn next(&mut self) -> Result<Tensor, LoadError> {
        let (name, shape, bytes, e) = self
            .tensors
            .get(self.next)
            .ok_or(LoadError::Config { what: "the model reads past the end of its tensor table" })?;
        self.next = self.next.saturating_add(1);
        let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let data = n.and_then(|n| decode(bytes, self.dtype, n, *e));
        let data = data.ok_or_else(|| LoadError::Shape {
            name: error::name(name),
            expected: dims(shape),
            found: dims(shape),
        })?;
        Ok(Tensor { name: name.clone(), shape: shape.clone(), data, e: *e })
    }

    /// The next tensor, which must have `shape` (a size the model derived
    /// from an earlier tensor of the table).
    pub(crate) fn next_shaped(&mut self, shape: &[usize]) -> Result<Tensor, LoadError> {
        self.next()?.expect(shape)
    }

    /// Whether the file stores half-precision weights (the GEMM weights
    /// then stay half in memory, see `kernels::f16`).
    pub(crate) fn half_weights(&self) -> bool {
        self.dtype == WeightDtype::F16
    }

    /// Error if anything was not taken.
    pub(crate) fn finish(self) -> Result<(), LoadError> {
        match self.tensors.into_iter().nth(self.next) {
            Some((n, ..)) => Err(LoadError::UnexpectedTensor { name: name(&n) }),
            None => Ok(()),
        }
    }
}

fn dtype_name(d: Dtype) -> heapless::String<16> {
    let mut s = heapless::String::new();
    let _ = core::fmt::Write::write_fmt(&mut s, format_args!("{d:?}"));
    s
}

/// Parse and validate a converted file. Returns the configuration and the
/// tensors; nothing is trusted from the file before it is checked.
pub(crate) fn read(bytes: &[u8]) -> Result<(ModelConfig, TensorStore<'_>), LoadError> {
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
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|_| LoadError::Safetensors {
        reason: "malformed header (JSON, offsets or sizes do not match the bytes)",
    })?;
    let st = SafeTensors::deserialize(bytes).map_err(|_| LoadError::Safetensors {
        reason: "malformed header (JSON, offsets or sizes do not match the bytes)",
    })?;
    let md = meta
        .metadata()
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
        tensors.push((spec.name.clone(), spec.shape.clone(), data, e));
    }
    let dtype = cfg.dtype;
    Ok((cfg, TensorStore { tensors, next: 0, dtype, winograd: true }))
}

/// Whether every little-endian value is finite (no NaN, no infinity): an
/// f16 value with all exponent bits set, or such an f32.
fn all_finite(bytes: &[u8], dtype: WeightDtype) -> bool {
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
/// exact). `None` if the byte length does not match `n` elements.
fn decode(bytes: &[u8], dtype: WeightDtype, n: usize, e: i32) -> Option<Vec<f32>> {
    match dtype {
        WeightDtype::F32 => {
            if bytes.len() != n.checked_mul(4)? {
                return None;
            }
            bytes.chunks_exact(4).map(|c| <[u8; 4]>::try_from(c).ok().map(f32::from_le_bytes)).collect()
        }
        WeightDtype::F16 => {
            if bytes.len() != n.checked_mul(2)? {
                return None;
            }
            let scale = crate::kernels::f16::pow2(e.checked_neg()?);
            bytes
                .chunks_exact(2)
                .map(|c| <[u8; 2]>::try_from(c).ok().map(|b| f16_to_f32(u16::from_le_bytes(b)) * scale))
                .collect()
        }
    }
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
