//! Element types and strided-view materialisation.

use std::fmt;

/// Element type of a tensor, from its storage class (`torch.FloatStorage`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum DType {
    /// `torch.float64` (`DoubleStorage`).
    F64,
    /// `torch.float32` (`FloatStorage`).
    F32,
    /// `torch.float16` (`HalfStorage`).
    F16,
    /// `torch.bfloat16` (`BFloat16Storage`).
    BF16,
    /// `torch.int64` (`LongStorage`).
    I64,
    /// `torch.int32` (`IntStorage`).
    I32,
    /// `torch.int16` (`ShortStorage`).
    I16,
    /// `torch.int8` (`CharStorage`).
    I8,
    /// `torch.uint8` (`ByteStorage`, and untyped storages).
    U8,
    /// `torch.bool` (`BoolStorage`), one byte per element.
    Bool,
}

impl DType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }

    /// The torch name, e.g. `"float32"`.
    pub const fn name(self) -> &'static str {
        match self {
            Self::F64 => "float64",
            Self::F32 => "float32",
            Self::F16 => "float16",
            Self::BF16 => "bfloat16",
            Self::I64 => "int64",
            Self::I32 => "int32",
            Self::I16 => "int16",
            Self::I8 => "int8",
            Self::U8 => "uint8",
            Self::Bool => "bool",
        }
    }

    /// The dtype of a storage class named by a pickle GLOBAL, if supported.
    pub(crate) fn from_storage_class(module: &str, name: &str) -> Option<Self> {
        if module != "torch" && module != "torch.cuda" {
            return None;
        }
        Some(match name {
            "DoubleStorage" => Self::F64,
            "FloatStorage" => Self::F32,
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "LongStorage" => Self::I64,
            "IntStorage" => Self::I32,
            "ShortStorage" => Self::I16,
            "CharStorage" => Self::I8,
            "ByteStorage" | "UntypedStorage" => Self::U8,
            "BoolStorage" => Self::Bool,
            _ => return None,
        })
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One tensor of the state dict, materialised.
#[derive(Clone, PartialEq, Eq)]
pub struct PthTensor {
    /// State-dict key, with a DataParallel `module.` prefix removed.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Shape; empty for a 0-d (scalar) tensor.
    pub shape: Vec<usize>,
    /// Elements in row-major (C-contiguous) order, little-endian;
    /// `data.len() == numel() * dtype.size()`.
    pub data: Vec<u8>,
}

impl PthTensor {
    /// Number of elements (1 for a 0-d tensor).
    pub fn numel(&self) -> usize {
        self.shape.iter().copied().try_fold(1usize, usize::checked_mul).unwrap_or(0)
    }
}

impl fmt::Debug for PthTensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PthTensor")
            .field("name", &self.name)
            .field("dtype", &self.dtype)
            .field("shape", &self.shape)
            .field("data_len", &self.data.len())
            .finish()
    }
}

/// A validated request to copy a strided view out of a storage.
#[derive(Debug)]
pub(crate) struct View<'v> {
    pub(crate) elem: usize,
    pub(crate) offset: usize,
    pub(crate) shape: &'v [usize],
    pub(crate) stride: &'v [usize],
}

/// Why a view cannot be materialised (turned into `BadTensor` by the caller).
pub(crate) type ViewError = String;

impl View<'_> {
    /// Number of elements, checked.
    pub(crate) fn numel(&self) -> Result<usize, ViewError> {
        self.shape
            .iter()
            .copied()
            .try_fold(1usize, usize::checked_mul)
            .ok_or_else(|| format!("shape {:?} has more elements than fit in memory", self.shape))
    }

    /// Checks that every element of the view lies inside a storage of
    /// `storage_numel` elements.
    pub(crate) fn check_bounds(&self, storage_numel: usize) -> Result<(), ViewError> {
        if self.shape.len() != self.stride.len() {
            return Err(format!("size has {} dims but stride has {}", self.shape.len(), self.stride.len()));
        }
        if self.numel()? == 0 {
            return if self.offset <= storage_numel {
                Ok(())
            } else {
                Err(format!("storage offset {} is past the storage's {storage_numel} elements", self.offset))
            };
        }
        let mut last = self.offset;
        for (&n, &s) in self.shape.iter().zip(self.stride) {
            let reach = n
                .checked_sub(1)
                .and_then(|m| m.checked_mul(s))
                .and_then(|r| last.checked_add(r))
                .ok_or_else(|| "view extent overflows".to_owned())?;
            last = reach;
        }
        if last >= storage_numel {
            return Err(format!(
                "view (offset {}, size {:?}, stride {:?}) reaches element {last} of a storage of {storage_numel} elements",
                self.offset, self.shape, self.stride
            ));
        }
        Ok(())
    }

    /// True when the view is the row-major layout of `numel` consecutive
    /// elements (dims of size 1 may have any stride).
    fn is_contiguous(&self) -> bool {
        let mut expected = 1usize;
        for (&n, &s) in self.shape.iter().zip(self.stride).rev() {
            if n != 1 && s != expected {
                return false;
            }
            match expected.checked_mul(n) {
                Some(e) => expected = e,
                None => return false,
            }
        }
        true
    }

    /// Appends the view's elements, row-major, to `out`. `storage` must hold
    /// exactly the elements [`check_bounds`](Self::check_bounds) was given.
    pub(crate) fn copy_into(&self, storage: &[u8], out: &mut Vec<u8>) -> Result<(), ViewError> {
        let oob = || "view outside storage".to_owned();
        let numel = self.numel()?;
        if numel == 0 {
            return Ok(());
        }
        let byte = |el: usize| el.checked_mul(self.elem).ok_or_else(oob);
        if self.is_contiguous() {
            let start = byte(self.offset)?;
            let end = byte(self.offset.checked_add(numel).ok_or_else(oob)?)?;
            out.extend_from_slice(storage.get(start..end).ok_or_else(oob)?);
            return Ok(());
        }
        let (&inner_n, outer_shape) = self.shape.split_last().ok_or_else(oob)?;
        let (&inner_s, outer_stride) = self.stride.split_last().ok_or_else(oob)?;
        let rows = numel.checked_div(inner_n).ok_or_else(oob)?;
        let mut idx = vec![0usize; outer_shape.len()];
        for _ in 0..rows {
            let mut base = self.offset;
            for (&i, &s) in idx.iter().zip(outer_stride) {
                base = i.checked_mul(s).and_then(|d| base.checked_add(d)).ok_or_else(oob)?;
            }
            if inner_s == 1 {
                let end = base.checked_add(inner_n).ok_or_else(oob)?;
                out.extend_from_slice(storage.get(byte(base)?..byte(end)?).ok_or_else(oob)?);
            } else {
                let mut el = base;
                for j in 0..inner_n {
                    if j > 0 {
                        el = el.checked_add(inner_s).ok_or_else(oob)?;
                    }
                    let start = byte(el)?;
                    let end = start.checked_add(self.elem).ok_or_else(oob)?;
                    out.extend_from_slice(storage.get(start..end).ok_or_else(oob)?);
                }
            }
            // Advance the odometer over the outer dims, last fastest.
            for (i, &n) in idx.iter_mut().zip(outer_shape).rev() {
                *i = i.checked_add(1).ok_or_else(oob)?;
                if *i < n {
                    break;
                }
                *i = 0;
            }
        }
        Ok(())
    }
}
