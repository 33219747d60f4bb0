//! The tool's error: a message for the user and the exit status it implies.

use std::fmt;

/// Exit status of a usage error (bad arguments).
pub const EXIT_USAGE: u8 = 2;
/// Exit status of a failed run.
pub const EXIT_FAILED: u8 = 1;
/// Exit status of a run that completed but skipped some inputs.
pub const EXIT_PARTIAL: u8 = 3;

/// What went wrong, in words for the user.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Error {
    /// The message (no trailing newline).
    pub message: String,
    /// The process exit status it implies.
    pub exit_code: u8,
}

impl Error {
    /// A usage error (exit status 2).
    pub fn usage(message: impl Into<String>) -> Self {
        Self { message: message.into(), exit_code: EXIT_USAGE }
    }

    /// A failure (exit status 1).
    pub fn failed(message: impl Into<String>) -> Self {
        Self { message: message.into(), exit_code: EXIT_FAILED }
    }

    /// The same error with `context: ` in front.
    pub fn context(self, context: impl fmt::Display) -> Self {
        Self { message: format!("{context}: {}", self.message), exit_code: self.exit_code }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Error {}

/// Shorthand.
pub type Result<T> = std::result::Result<T, Error>;
