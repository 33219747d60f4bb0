//! The converter's typed error.

use std::fmt;

use engine_core::LoadError;

use crate::pth::PthError;

/// Most names quoted in one error message.
const MAX_LISTED: usize = 24;
/// Most unrecognised keys shown as examples beside missing tensors.
const MAX_HINTED: usize = 5;

/// Everything that can make a conversion (or a check of a converted file)
/// fail. Every variant names what was wrong.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum ConvertError {
    /// The bytes are neither a `.pth` zip nor a safetensors file.
    UnknownInput,
    /// The `.pth` reader failed.
    Pth(PthError),
    /// A safetensors input is malformed, or a source tensor is inconsistent.
    Source {
        /// What is wrong.
        reason: String,
    },
    /// The input already is a converted gaze-detr file.
    AlreadyConverted,
    /// Two source tensors have one name.
    DuplicateKey {
        /// The name.
        name: String,
    },
    /// The key map is malformed.
    KeyMap {
        /// 1-based line of the key-map file.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The key map renames two keys to one name.
    KeyMapCollision {
        /// The common new name.
        name: String,
        /// The source keys.
        from: Vec<String>,
    },
    /// Required tensors are absent.
    Missing {
        /// Their names (the first name of each, aliases not listed).
        names: Vec<String>,
        /// Source keys under no name this model knows (after the key map),
        /// in source order: often the missing tensors under a wrapper's
        /// prefix.
        unrecognised: Vec<String>,
        /// A `--key-map` rule `(from, to)` that makes the first missing
        /// name appear, when an unrecognised key ends with it.
        suggested_map: Option<(String, String)>,
    },
    /// Source tensors nobody uses (and not known training-only tensors).
    Unknown {
        /// Their names.
        names: Vec<String>,
    },
    /// A tensor has the wrong shape.
    Shape {
        /// Tensor name.
        name: String,
        /// Expected shape.
        expected: Vec<usize>,
        /// Shape found.
        found: Vec<usize>,
    },
    /// A tensor has the wrong number of dimensions for deriving a size.
    Rank {
        /// Tensor name.
        name: String,
        /// Expected rank.
        expected: usize,
        /// Shape found.
        found: Vec<usize>,
    },
    /// A tensor is not f32/f16/bf16/f64 where a float is expected.
    Dtype {
        /// Tensor name.
        name: String,
        /// Its dtype.
        dtype: String,
    },
    /// A tensor holds NaN or infinity.
    NonFinite {
        /// Tensor name.
        name: String,
    },
    /// Two names of one tensor (DINO's shared-head aliases) hold different
    /// values.
    AliasMismatch {
        /// The copy that is kept.
        primary: String,
        /// The differing copy.
        alias: String,
    },
    /// A model size cannot be derived from the shapes.
    Derive {
        /// What is inconsistent.
        reason: String,
    },
    /// A frozen BatchNorm cannot be folded (non-positive or non-finite
    /// `running_var + eps`).
    BadBatchNorm {
        /// BN prefix.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// A value does not fit the f16 range.
    F16Overflow {
        /// Tensor name.
        name: String,
        /// The value.
        value: f64,
    },
    /// The derived configuration breaks a format rule.
    Config(LoadError),
    /// A converted file does not pass validation.
    Invalid {
        /// What is wrong.
        reason: String,
    },
    /// Writing the output failed.
    Io {
        /// What failed.
        reason: String,
    },
    /// An option value is out of range.
    Option {
        /// What is wrong.
        reason: String,
    },
}

impl ConvertError {
    /// [`ConvertError::Missing`] of `names`, before the source keys are
    /// looked at (`convert` adds them).
    pub fn missing(names: Vec<String>) -> Self {
        Self::Missing { names, unrecognised: Vec::new(), suggested_map: None }
    }
}

/// `a`, `b`, ... and N more.
pub(crate) fn list(names: &[String]) -> String {
    let mut s = names.iter().take(MAX_LISTED).map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ");
    if names.len() > MAX_LISTED {
        s.push_str(&format!(" ... and {} more", names.len() - MAX_LISTED));
    }
    s
}

impl fmt::Display for ConvertError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UnknownInput => f.write_str("input is neither a PyTorch zip checkpoint (.pth) nor a safetensors file"),
            Self::Pth(e) => write!(f, "reading the .pth checkpoint: {e}"),
            Self::Source { reason } => f.write_str(reason),
            Self::AlreadyConverted => f.write_str("input is already a converted gaze-detr weight file (use `inspect`)"),
            Self::DuplicateKey { name } => write!(f, "tensor name `{name}` appears twice in the state dict"),
            Self::KeyMap { line, reason } => write!(f, "key map line {line}: {reason}"),
            Self::KeyMapCollision { name, from } => write!(f, "key map renames {} to the same name `{name}`", list(from)),
            Self::Missing { names, unrecognised, suggested_map } => {
                write!(f, "{} required tensor(s) missing: {}", names.len(), list(names))?;
                if !unrecognised.is_empty() {
                    let shown: Vec<String> = unrecognised.iter().take(MAX_HINTED).cloned().collect();
                    write!(f, "; {} key(s) of the checkpoint are not recognised, e.g. {}", unrecognised.len(), list(&shown))?;
                }
                if let Some((from, to)) = suggested_map {
                    write!(
                        f,
                        "; they carry the prefix `{from}`: a key-map file with the line `{from} -> {to}` \
                         (gaze-detr-convert ... --key-map FILE) renames them"
                    )?;
                }
                Ok(())
            }
            Self::Unknown { names } => write!(
                f,
                "{} unknown tensor(s) in the checkpoint (not part of this model; pass --allow-unknown to ignore them): {}",
                names.len(),
                list(names)
            ),
            Self::Shape { name, expected, found } => write!(f, "tensor `{name}` has shape {found:?}, expected {expected:?}"),
            Self::Rank { name, expected, found } => {
                write!(f, "tensor `{name}` has shape {found:?}, expected {expected} dimensions")
            }
            Self::Dtype { name, dtype } => write!(f, "tensor `{name}` has dtype {dtype}, expected a float (f32, f16, bf16, f64)"),
            Self::NonFinite { name } => write!(f, "tensor `{name}` holds NaN or infinite values"),
            Self::AliasMismatch { primary, alias } => {
                write!(f, "`{alias}` should be an identical copy of `{primary}` (shared head alias) but differs")
            }
            Self::Derive { reason } => write!(f, "cannot derive the model configuration: {reason}"),
            Self::BadBatchNorm { name, reason } => write!(f, "cannot fold BatchNorm `{name}`: {reason}"),
            Self::F16Overflow { name, value } => {
                write!(f, "tensor `{name}` holds {value}, beyond the f16 range (max 65504); convert with --dtype f32")
            }
            Self::Config(e) => write!(f, "derived configuration is invalid: {e}"),
            Self::Invalid { reason } => write!(f, "not a valid converted file: {reason}"),
            Self::Io { reason } => f.write_str(reason),
            Self::Option { reason } => write!(f, "invalid option: {reason}"),
        }
    }
}

impl std::error::Error for ConvertError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Pth(e) => Some(e),
            _ => None,
        }
    }
}

impl From<PthError> for ConvertError {
    fn from(e: PthError) -> Self {
        Self::Pth(e)
    }
}

impl From<LoadError> for ConvertError {
    fn from(e: LoadError) -> Self {
        Self::Config(e)
    }
}
