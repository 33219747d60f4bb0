//! Format-level validation of a converted file: the same rules as the
//! engine's loader (metadata, configuration, exactly the tensors of
//! `tensor_specs` with their shapes and dtype, finite values), reported as
//! [`ConvertError::Invalid`] naming the problem.

use std::collections::{BTreeMap, HashSet};

use engine_core::format::{self, limits, ModelConfig, WeightDtype, FORMAT_NAME, META_CONFIG, META_FORMAT};
use safetensors::{Dtype, SafeTensors};

use crate::error::{list, ConvertError};

/// One tensor of a file: name, shape, dtype.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    /// Name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Dtype, lower case (`f32`, `f16`, `i64`, ...).
    pub dtype: String,
}

/// A converted file that passed validation.
#[derive(Clone, Debug)]
pub struct ConvertedFile {
    /// Its configuration.
    pub config: ModelConfig,
    /// All of its `__metadata__`.
    pub metadata: BTreeMap<String, String>,
    /// Its tensors in file order.
    pub tensors: Vec<TensorInfo>,
}

fn invalid(reason: impl Into<String>) -> ConvertError {
    ConvertError::Invalid { reason: reason.into() }
}

/// Validates a converted file completely (including every value).
pub fn check_converted(bytes: &[u8]) -> Result<ConvertedFile, ConvertError> {
    check(bytes, true)
}

/// Validates the header only: metadata, configuration, names, shapes, dtypes.
pub fn check_converted_header(bytes: &[u8]) -> Result<ConvertedFile, ConvertError> {
    check(bytes, false)
}

fn check(bytes: &[u8], values: bool) -> Result<ConvertedFile, ConvertError> {
    let header_len = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .ok_or_else(|| invalid("shorter than the 8-byte safetensors header length"))?;
    if header_len > limits::MAX_HEADER_BYTES as u64 {
        return Err(invalid(format!("header of {header_len} bytes exceeds the limit of {}", limits::MAX_HEADER_BYTES)));
    }
    let st = SafeTensors::deserialize(bytes).map_err(|e| invalid(format!("not a valid safetensors file: {e}")))?;
    let (_, meta) =
        SafeTensors::read_metadata(bytes).map_err(|e| invalid(format!("not a valid safetensors file: {e}")))?;
    let metadata: BTreeMap<String, String> =
        meta.metadata().as_ref().map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect()).unwrap_or_default();
    match metadata.get(META_FORMAT) {
        Some(v) if v == FORMAT_NAME => {}
        Some(v) => return Err(invalid(format!("{META_FORMAT} is `{v}`, expected `{FORMAT_NAME}`"))),
        None => return Err(invalid(format!("no `{META_FORMAT}` metadata (not a converted gaze-detr file)"))),
    }
    let json = metadata.get(META_CONFIG).ok_or_else(|| invalid(format!("no `{META_CONFIG}` metadata")))?;
    let config = format::parse_config(json).map_err(|e| invalid(format!("{META_CONFIG}: {e}")))?;
    if st.len() > limits::MAX_TENSORS {
        return Err(invalid(format!("{} tensors exceed the limit of {}", st.len(), limits::MAX_TENSORS)));
    }
    let specs = format::tensor_specs(&config);
    let wanted: HashSet<&str> = specs.iter().map(|s| s.name.as_str()).collect();
    let mut extra: Vec<String> = st.names().into_iter().filter(|n| !wanted.contains(n)).map(str::to_owned).collect();
    extra.sort();
    if !extra.is_empty() {
        return Err(invalid(format!("tensors not part of this model: {}", list(&extra))));
    }
    let missing: Vec<String> =
        specs.iter().filter(|s| st.tensor(&s.name).is_err()).map(|s| s.name.to_string()).collect();
    if !missing.is_empty() {
        return Err(invalid(format!("missing tensors: {}", list(&missing))));
    }
    let want = match config.dtype {
        WeightDtype::F32 => Dtype::F32,
        WeightDtype::F16 => Dtype::F16,
    };
    let mut tensors: Vec<(usize, TensorInfo)> = Vec::with_capacity(specs.len());
    for spec in &specs {
        let v = st.tensor(&spec.name).map_err(|e| invalid(format!("tensor `{}`: {e}", spec.name)))?;
        if v.shape() != spec.shape.as_slice() {
            return Err(invalid(format!(
                "tensor `{}` has shape {:?}, expected {:?}",
                spec.name,
                v.shape(),
                spec.shape
            )));
        }
        if v.dtype() != want {
            return Err(invalid(format!(
                "tensor `{}` has dtype {:?}, the file declares {:?}",
                spec.name,
                v.dtype(),
                config.dtype
            )));
        }
        if values {
            let finite = match config.dtype {
                WeightDtype::F32 => {
                    v.data().chunks_exact(4).all(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite())
                }
                WeightDtype::F16 => {
                    v.data().chunks_exact(2).all(|c| half::f16::from_le_bytes([c[0], c[1]]).is_finite())
                }
            };
            if !finite {
                return Err(invalid(format!("tensor `{}` holds NaN or infinite values", spec.name)));
            }
        }
        tensors.push((
            v.data().as_ptr() as usize,
            TensorInfo {
                name: spec.name.to_string(),
                shape: spec.shape.to_vec(),
                dtype: format!("{:?}", v.dtype()).to_lowercase(),
            },
        ));
    }
    tensors.sort_by_key(|(p, _)| *p);
    Ok(ConvertedFile { config, metadata, tensors: tensors.into_iter().map(|(_, t)| t).collect() })
}
