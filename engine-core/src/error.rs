//! Typed errors of the core. Every failure names what was wrong; nothing in
//! the core panics on bad input.

use core::fmt;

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
    MissingTensor { name: alloc::string::String },
    /// The file holds a tensor the configuration does not use.
    UnexpectedTensor { name: alloc::string::String },
    /// A tensor has the wrong shape.
    Shape { name: alloc::string::String, expected: alloc::vec::Vec<usize>, found: alloc::vec::Vec<usize> },
    /// A tensor has a dtype other than the file's declared one.
    DType { name: alloc::string::String, expected: &'static str, found: alloc::string::String },
    /// A tensor holds NaN or infinity.
    NonFinite { name: alloc::string::String },
    /// A kernel rejected a planned shape (an internal inconsistency).
    Kernel(crate::kernels::KernelError),
    /// The caller's workspace memory is smaller than the plan
    /// (`Workspace::required_bytes`).
    BufferTooSmall { needed: usize, found: usize },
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
            Self::DType { name, expected, found } => write!(f, "tensor `{name}` has dtype {found}, expected {expected}"),
            Self::NonFinite { name } => write!(f, "tensor `{name}` holds NaN or infinite values"),
            Self::Kernel(e) => write!(f, "internal shape error while planning: {e}"),
            Self::BufferTooSmall { needed, found } => {
                write!(f, "workspace memory holds {found} bytes, the model needs {needed} (Workspace::required_bytes)")
            }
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
        Self::Kernel(e)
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
