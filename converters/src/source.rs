//! Source state dicts: `.pth` (through [`crate::pth`]) or plain
//! `.safetensors`, as one list of named tensors with their raw bytes.

use std::borrow::Cow;
use std::collections::HashMap;
use std::fmt;

use safetensors::{Dtype, SafeTensors};

use crate::error::ConvertError;
use crate::keymap::KeyMap;
use crate::pth::{self, DType, PthLimits, Select};

/// Prefixes that wrappers put in front of every key, stripped (repeatedly,
/// for nested wrappers) while every key carries the same one:
/// DataParallel / DistributedDataParallel and EMA wrappers (`module.`),
/// `torch.compile` (`_orig_mod.`) and a LightningModule holding the model
/// as `self.model` (`model.`; Lightning saves it under `state_dict`, which
/// the `.pth` reader selects).
pub const WRAPPER_PREFIXES: [&str; 3] = ["module.", "_orig_mod.", "model."];

/// What kind of file a byte buffer holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputKind {
    /// A PyTorch zip checkpoint (`torch.save`, torch >= 1.6).
    Pth,
    /// A safetensors file: a plain state dict or an already converted file.
    Safetensors,
}

impl InputKind {
    /// Guess from the first bytes: a zip local-file or end-of-directory
    /// signature is a `.pth`, an 8-byte length followed by `{` a safetensors
    /// file.
    pub fn detect(bytes: &[u8]) -> Option<Self> {
        if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06") {
            return Some(Self::Pth);
        }
        let len = bytes.get(..8).and_then(|b| <[u8; 8]>::try_from(b).ok()).map(u64::from_le_bytes)?;
        let first = bytes.get(8).copied()?;
        if first == b'{' && len >= 2 && len <= bytes.len() as u64 - 8 {
            return Some(Self::Safetensors);
        }
        None
    }
}

impl fmt::Display for InputKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Pth => "PyTorch checkpoint (.pth)",
            Self::Safetensors => "safetensors",
        })
    }
}

/// Element type of a source tensor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SrcDtype {
    /// IEEE double.
    F64,
    /// IEEE single.
    F32,
    /// IEEE half.
    F16,
    /// bfloat16.
    BF16,
    /// Anything else (integers, bool, fp8, ...), by name: an error wherever a
    /// float is expected.
    Other(String),
}

impl SrcDtype {
    /// Bytes per element of the float types.
    fn float_size(&self) -> Option<usize> {
        match self {
            Self::F64 => Some(8),
            Self::F32 => Some(4),
            Self::F16 | Self::BF16 => Some(2),
            Self::Other(_) => None,
        }
    }
}

impl fmt::Display for SrcDtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::F64 => f.write_str("f64"),
            Self::F32 => f.write_str("f32"),
            Self::F16 => f.write_str("f16"),
            Self::BF16 => f.write_str("bf16"),
            Self::Other(s) => f.write_str(s),
        }
    }
}

/// One tensor of a source state dict.
#[derive(Clone, Debug)]
pub struct SrcTensor<'a> {
    /// Name after `module.` stripping and the key map.
    pub name: String,
    /// Element type.
    pub dtype: SrcDtype,
    /// Shape, row-major.
    pub shape: Vec<usize>,
    /// Little-endian row-major bytes (borrowed from a safetensors buffer,
    /// owned for a `.pth`).
    pub data: Cow<'a, [u8]>,
}

impl SrcTensor<'_> {
    /// Elements in the tensor.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// The values widened to f64 (exact for every accepted float type).
    /// Non-float dtypes and non-finite values are errors naming the tensor.
    pub fn to_f64(&self) -> Result<Vec<f64>, ConvertError> {
        let size = self
            .dtype
            .float_size()
            .ok_or_else(|| ConvertError::Dtype { name: self.name.clone(), dtype: self.dtype.to_string() })?;
        if Some(self.data.len()) != self.numel().checked_mul(size) {
            return Err(ConvertError::Source {
                reason: format!(
                    "tensor `{}`: {} bytes do not hold {:?} {}",
                    self.name,
                    self.data.len(),
                    self.shape,
                    self.dtype
                ),
            });
        }
        let d = &self.data;
        let v: Vec<f64> = match self.dtype {
            SrcDtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
            SrcDtype::F32 => {
                d.chunks_exact(4).map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect()
            }
            SrcDtype::F16 => d.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f64()).collect(),
            SrcDtype::BF16 => d.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f64()).collect(),
            SrcDtype::Other(_) => Vec::new(),
        };
        if v.iter().any(|x| !x.is_finite()) {
            return Err(ConvertError::NonFinite { name: self.name.clone() });
        }
        Ok(v)
    }

    /// Whether two tensors hold the same values (bitwise for equal dtypes,
    /// as f64 values otherwise).
    pub fn same_values(&self, other: &SrcTensor<'_>) -> Result<bool, ConvertError> {
        if self.shape != other.shape {
            return Ok(false);
        }
        if self.dtype == other.dtype {
            return Ok(self.data == other.data);
        }
        let (a, b) = (self.to_f64()?, other.to_f64()?);
        Ok(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()))
    }
}

/// A source state dict, in file order, with a name index.
#[derive(Clone, Debug, Default)]
pub struct StateDict<'a> {
    tensors: Vec<SrcTensor<'a>>,
    index: HashMap<String, usize>,
    /// Where it came from.
    pub kind: Option<InputKind>,
    /// The `__metadata__` of a safetensors input (a converted file has
    /// `gaze_detr.format`).
    pub metadata: Option<HashMap<String, String>>,
    /// The wrapper prefixes stripped from every key, outermost first (e.g.
    /// `module._orig_mod.`); empty when none.
    pub stripped_prefix: String,
    /// The top-level key the state dict was found under, if chosen by name.
    pub selected: Option<String>,
}

impl<'a> StateDict<'a> {
    /// Builds a state dict; duplicate names are an error.
    pub fn new(tensors: Vec<SrcTensor<'a>>) -> Result<Self, ConvertError> {
        let mut sd = StateDict { tensors, ..Default::default() };
        sd.reindex()?;
        Ok(sd)
    }

    fn reindex(&mut self) -> Result<(), ConvertError> {
        self.index.clear();
        self.index.reserve(self.tensors.len());
        for (i, t) in self.tensors.iter().enumerate() {
            if self.index.insert(t.name.clone(), i).is_some() {
                return Err(ConvertError::DuplicateKey { name: t.name.clone() });
            }
        }
        Ok(())
    }

    /// Tensors in source order.
    pub fn tensors(&self) -> &[SrcTensor<'a>] {
        &self.tensors
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// The tensor with this name.
    pub fn get(&self, name: &str) -> Option<&SrcTensor<'a>> {
        self.index.get(name).and_then(|&i| self.tensors.get(i))
    }

    /// Whether a tensor with this name exists.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Strips [`WRAPPER_PREFIXES`] while every key carries the same one.
    fn strip_wrapper_prefixes(&mut self) -> Result<(), ConvertError> {
        let mut stripped = false;
        while let Some(p) = WRAPPER_PREFIXES
            .iter()
            .find(|p| !self.tensors.is_empty() && self.tensors.iter().all(|t| t.name.starts_with(*p)))
        {
            for t in &mut self.tensors {
                t.name = t.name.split_off(p.len());
            }
            self.stripped_prefix.push_str(p);
            stripped = true;
        }
        if stripped {
            self.reindex()?;
        }
        Ok(())
    }

    /// Renames every key through the map; two keys landing on one name are
    /// an error.
    pub fn apply_key_map(&mut self, map: &KeyMap) -> Result<(), ConvertError> {
        if map.is_empty() {
            return Ok(());
        }
        let mut origin: HashMap<String, String> = HashMap::with_capacity(self.tensors.len());
        for t in &mut self.tensors {
            let new = map.apply(&t.name).into_owned();
            if let Some(first) = origin.insert(new.clone(), t.name.clone()) {
                return Err(ConvertError::KeyMapCollision { name: new, from: vec![first, t.name.clone()] });
            }
            t.name = new;
        }
        self.reindex()
    }
}

/// Which dict of a `.pth` holds the state dict (`--select`).
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub enum SourceSelect {
    /// The top level if it is a state dict, else `model`, else `state_dict`.
    #[default]
    Auto,
    /// The dict under `model`.
    Model,
    /// The EMA weights: the first of `ema_model` (DINO), `model_ema`, `ema`.
    Ema,
    /// The dict under this top-level key; `a/b` walks a path of keys.
    Key(String),
}

impl SourceSelect {
    /// Parses a `--select` value.
    pub fn parse(s: &str) -> Self {
        match s {
            "auto" => Self::Auto,
            "model" => Self::Model,
            "ema" => Self::Ema,
            other => Self::Key(other.to_owned()),
        }
    }
}

/// Keys `SourceSelect::Ema` tries, in order.
pub const EMA_KEYS: [&str; 3] = ["ema_model", "model_ema", "ema"];

/// Reads a `.pth` state dict (owned data: the input bytes can be dropped
/// afterwards).
pub fn read_pth(bytes: &[u8], select: &SourceSelect, limits: &PthLimits) -> Result<StateDict<'static>, ConvertError> {
    let (tensors, selected) = match select {
        SourceSelect::Auto => (pth::read_state_dict(bytes, Select::Auto, limits)?, None),
        SourceSelect::Model => {
            (pth::read_state_dict(bytes, Select::Key("model".into()), limits)?, Some("model".to_owned()))
        }
        SourceSelect::Key(k) if k.contains('/') => {
            let path: Vec<String> = k.split('/').map(str::to_owned).collect();
            (pth::read_state_dict(bytes, Select::Path(path), limits)?, Some(k.clone()))
        }
        SourceSelect::Key(k) => (pth::read_state_dict(bytes, Select::Key(k.clone()), limits)?, Some(k.clone())),
        SourceSelect::Ema => {
            let mut found = None;
            let mut last_err = None;
            for key in EMA_KEYS {
                match pth::read_state_dict(bytes, Select::Key(key.into()), limits) {
                    Ok(t) => {
                        found = Some((t, Some(key.to_owned())));
                        break;
                    }
                    Err(e @ pth::PthError::SelectKeyMissing { .. }) => last_err = Some(e),
                    Err(e) => return Err(e.into()),
                }
            }
            match (found, last_err) {
                (Some(f), _) => f,
                (None, Some(pth::PthError::SelectKeyMissing { available, .. })) => {
                    return Err(ConvertError::Source {
                        reason: format!(
                            "no EMA weights: none of the keys {EMA_KEYS:?} is in the checkpoint (keys: {available:?})"
                        ),
                    })
                }
                (None, _) => return Err(ConvertError::Source { reason: "no EMA weights in the checkpoint".into() }),
            }
        }
    };
    let tensors = tensors
        .into_iter()
        .map(|t| SrcTensor {
            dtype: match t.dtype {
                DType::F64 => SrcDtype::F64,
                DType::F32 => SrcDtype::F32,
                DType::F16 => SrcDtype::F16,
                DType::BF16 => SrcDtype::BF16,
                other => SrcDtype::Other(other.name().to_owned()),
            },
            name: t.name,
            shape: t.shape,
            data: Cow::Owned(t.data),
        })
        .collect();
    // The reader already stripped a common `module.` prefix and rejected
    // duplicate keys; the other wrappers are stripped here, as for
    // safetensors inputs.
    let mut sd = StateDict::new(tensors)?;
    sd.kind = Some(InputKind::Pth);
    sd.selected = selected;
    sd.strip_wrapper_prefixes()?;
    Ok(sd)
}

fn st_dtype(d: Dtype) -> SrcDtype {
    match d {
        Dtype::F64 => SrcDtype::F64,
        Dtype::F32 => SrcDtype::F32,
        Dtype::F16 => SrcDtype::F16,
        Dtype::BF16 => SrcDtype::BF16,
        other => SrcDtype::Other(format!("{other:?}").to_lowercase()),
    }
}

/// Reads a safetensors file (a plain state dict, or a converted file for
/// `inspect`); tensor data stays borrowed from `bytes`. Common wrapper
/// prefixes ([`WRAPPER_PREFIXES`]) are stripped.
pub fn read_safetensors(bytes: &[u8]) -> Result<StateDict<'_>, ConvertError> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| ConvertError::Source { reason: format!("not a valid safetensors file: {e}") })?;
    let (_, meta) = SafeTensors::read_metadata(bytes)
        .map_err(|e| ConvertError::Source { reason: format!("not a valid safetensors file: {e}") })?;
    // File order (by data offset), so reports list tensors as stored.
    let mut views: Vec<_> = st.iter().collect();
    views.sort_by_key(|(_, v)| v.data().as_ptr() as usize);
    let tensors = views
        .into_iter()
        .map(|(name, v)| SrcTensor {
            name: name.to_owned(),
            dtype: st_dtype(v.dtype()),
            shape: v.shape().to_vec(),
            data: Cow::Borrowed(v.data()),
        })
        .collect();
    let mut sd = StateDict::new(tensors)?;
    sd.kind = Some(InputKind::Safetensors);
    sd.metadata = meta.metadata().clone();
    sd.strip_wrapper_prefixes()?;
    Ok(sd)
}
