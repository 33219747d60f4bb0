//! The one error type of this crate.

use std::fmt;
use std::path::PathBuf;

/// Result alias used throughout the crate.
pub type Result<T> = std::result::Result<T, Error>;

/// Everything that can go wrong while loading fixtures or regenerating weights.
#[derive(Debug)]
pub enum Error {
    /// Reading a file failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON document did not parse.
    Json {
        /// What was being parsed (usually a path).
        what: String,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// A safetensors buffer did not parse (truncated, bad header, ...).
    SafeTensors {
        /// What was being parsed (usually a path).
        what: String,
        /// The underlying error.
        source: safetensors::SafeTensorError,
    },
    /// A document parsed but its content is not what this crate expects
    /// (missing key, wrong type, unsupported dtype, inconsistent shape, ...).
    Invalid(String),
    /// A regenerated tensor (or the whole state dict) does not hash to the
    /// value recorded in the manifest.
    HashMismatch {
        /// Tensor name, or `<state dict>`.
        name: String,
        /// sha256 from the manifest.
        expected: String,
        /// sha256 of the generated data.
        actual: String,
    },
}

impl Error {
    /// Shorthand for [`Error::Invalid`].
    pub(crate) fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Error::Json { what, source } => write!(f, "{what}: invalid JSON: {source}"),
            Error::SafeTensors { what, source } => {
                write!(f, "{what}: invalid safetensors data: {source}")
            }
            Error::Invalid(msg) => f.write_str(msg),
            Error::HashMismatch { name, expected, actual } => {
                write!(f, "{name}: sha256 mismatch: manifest says {expected}, generated {actual}")
            }
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            Error::Json { source, .. } => Some(source),
            Error::SafeTensors { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Reads a whole file, attaching the path to the error.
pub(crate) fn read_file(path: &std::path::Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })
}

/// Reads a whole UTF-8 file, attaching the path to the error.
pub(crate) fn read_text(path: &std::path::Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })
}
