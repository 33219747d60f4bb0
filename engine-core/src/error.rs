//! Typed errors of the core. Every failure names what was wrong; nothing in
//! the core panics on bad input.

use core::fmt;

/// Longest tensor name an error keeps, in bytes (longer names, e.g. from a
/// hostile file, are cut on a character boundary and end in `...`).
pub const NAME_CAP: usize = 128;
/// Most dimensions an error keeps of a shape (the engine's tensors have at
/// most 4; a longer shape from a file keeps its first 8).
pub const DIMS_CAP: usize = 8;

/// A tensor name held by an error: fixed capacity, so errors need no
/// allocator (a firmware without a heap can still report them).
pub type Name = heapless::String<NAME_CAP>;
/// A shape held by an error.
pub type Dims = heapless::Vec<usize, DIMS_CAP>;

/// `s` as a [`Name`] (cut to [`NAME_CAP`] bytes, marked with `...`).
pub fn name(s: &str) -> Name {
    let mut n = Name::new();
    if n.push_str(s).is_err() {
        let mut end = NAME_CAP - 3;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let _ = n.push_str(&s[..end]);
        let _ = n.push_str("...");
    }
    n
}

/// `shape` as [`Dims`] (its first [`DIMS_CAP`] dimensions).
pub fn dims(shape: &[usize]) -> Dims {
    shape.iter().copied().take(DIMS_CAP).collect()
}

/// Why a weight file could not be loaded.
#[derive(Debug, Clone, PartialEq)]
pub enum LoadError {
    /// The bytes are not a well-formed safetensors file.
    Safetensors { reason: &'static str },
    /// The `gaze_detr.*` metadata is missing or malformed.
    Metadata { what: &'static str },
    /// The file was written for another format version.
    Version { found: u32, supported: u32 },
    /// A configuration value breaks a structural rule.
    Config { what: &'static str },
    /// A size is beyond a documented cap (`format::limits`).
    Limit { what: &'static str, value: usize, limit: usize },
    /// A tensor the configuration needs is absent.
    MissingTensor { name: Name },
    /// The file holds a tensor the configuration does not use.
    UnexpectedTensor { name: Name },
    /// A tensor has the wrong shape.
    Shape { name: Name, expected: Dims, found: Dims },
    /// A tensor has a dtype other than the file's declared one.
    DType { name: Name, expected: &'static str, found: heapless::String<16> },
    /// A tensor holds NaN or infinity.
    NonFinite { name: Name },
    /// A kernel rejected a planned shape (an internal inconsistency).
    Kernel(crate::kernels::KernelError),
    /// The caller's workspace memory is smaller than the plan
    /// (`Workspace::required_bytes`).
    BufferTooSmall { needed: usize, found: usize },
    /// A prepacked file's layout (`format::packed::Layout`, a tensor's
    /// stored length) is not the one this engine's kernels read.
    Layout { what: &'static str },
    /// A prepacked file's tensor does not start on an `align`-byte
    /// boundary in memory (the bytes given to the loader must be aligned:
    /// README, "Firmware embedding"); never copied silently.
    Misaligned { name: Name, align: usize },
    /// A prepacked file's tensor has non-zero bytes in its alignment
    /// padding.
    Padding { name: Name },
    /// The allocator could not give `bytes` while loading (a plain file's
    /// weights are decoded and packed into allocated memory).
    OutOfMemory { bytes: usize },
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Safetensors { reason } => write!(f, "not a valid safetensors file: {reason}"),
            Self::Metadata { what } => write!(f, "bad gaze-detr metadata: {what}"),
            Self::Version { found, supported } => {
                write!(f, "weight-file format version {found} is not supported (this engine reads {supported})")
            }
            Self::Config { what } => write!(f, "invalid model configuration: {what}"),
            Self::Limit { what, value, limit } => write!(f, "{what} = {value} is beyond the limit {limit}"),
            Self::MissingTensor { name } => write!(f, "tensor `{name}` is missing"),
            Self::UnexpectedTensor { name } => write!(f, "tensor `{name}` is not part of this model"),
            Self::Shape { name, expected, found } => {
                write!(f, "tensor `{name}` has shape {found:?}, expected {expected:?}")
            }
            Self::DType { name, expected, found } => {
                write!(f, "tensor `{name}` has dtype {found}, expected {expected}")
            }
            Self::NonFinite { name } => write!(f, "tensor `{name}` holds NaN or infinite values"),
            Self::Kernel(e) => write!(f, "internal shape error while planning: {e}"),
            Self::BufferTooSmall { needed, found } => {
                write!(f, "workspace memory holds {found} bytes, the model needs {needed} (Workspace::required_bytes)")
            }
            Self::Layout { what } => write!(f, "bad prepacked layout: {what}"),
            Self::Misaligned { name, align } => write!(
                f,
                "tensor `{name}` of a prepacked file is not {align}-byte aligned in memory (load the file from \
                 {align}-byte aligned bytes)"
            ),
            Self::Padding { name } => write!(f, "tensor `{name}` has non-zero alignment padding"),
            Self::OutOfMemory { bytes } => write!(f, "out of memory: cannot allocate {bytes} bytes while loading"),
        }
    }
}

impl core::error::Error for LoadError {
    fn source(&self) -> Option<&(dyn core::error::Error + 'static)> {
        match self {
            Self::Kernel(e) => Some(e),
            _ => None,
        }
    }
}

impl From<crate::kernels::KernelError> for LoadError {
    fn from(e: crate::kernels::KernelError) -> Self {
        match e {
            crate::kernels::KernelError::OutOfMemory { bytes } => Self::OutOfMemory { bytes },
            e => Self::Kernel(e),
        }
    }
}

/// Why one inference failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InferError {
    /// A frame dimension is zero.
    EmptyFrame,
    /// A frame side is beyond `format::limits::MAX_FRAME_SIDE`.
    FrameTooLarge { width: usize, height: usize },
    /// The pixel slice does not hold width * height * channels values.
    FrameSize { expected: usize, found: usize },
    /// The workspace was planned for another model.
    WorkspaceMismatch,
    /// A kernel rejected a shape (an internal inconsistency).
    Kernel(crate::kernels::KernelError),
    /// `InferOptions::temporal` does not fit the model.
    Temporal(crate::model::TemporalError),
}

impl fmt::Display for InferError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::EmptyFrame => write!(f, "the frame is empty (zero width or height)"),
            Self::FrameTooLarge { width, height } => write!(
                f,
                "frame {width}x{height} exceeds the limit of {} pixels per side",
                crate::format::limits::MAX_FRAME_SIDE
            ),
            Self::FrameSize { expected, found } => {
                write!(f, "frame buffer holds {found} values, expected {expected}")
            }
            Self::WorkspaceMismatch => write!(f, "the workspace was planned for a different model"),
            Self::Kernel(e) => write!(f, "internal shape error: {e}"),
            Self::Temporal(e) => write!(f, "temporal priority: {e}"),
        }
    }
}

impl core::error::Error for InferError {
    fn source(&self) -> Option<&(dyn core::error::Error + 'static)> {
        match self {
            Self::Kernel(e) => Some(e),
            _ => None,
        }
    }
}

impl From<crate::kernels::KernelError> for InferError {
    fn from(e: crate::kernels::KernelError) -> Self {
        Self::Kernel(e)
    }
}

#[cfg(test)]
mod tests {
    use super::{dims, name, NAME_CAP};

    #[test]
    fn names_and_shapes_keep_a_fixed_capacity() {
        assert_eq!(name("transformer.level_embed").as_str(), "transformer.level_embed");
        // A hostile 300-byte name of 2-byte characters: cut on a character
        // boundary, marked.
        let long = "é".repeat(150);
        let n = name(&long);
        assert!(n.len() <= NAME_CAP && n.ends_with("...") && n.starts_with("éé"), "{n}");
        assert_eq!(n.len(), 124 + 3);
        assert_eq!(dims(&[1, 2, 3]).as_slice(), &[1, 2, 3]);
        assert_eq!(dims(&[7; 20]).len(), 8);
    }
}
