//! Deflate (zip method 8) entries: a checkpoint re-zipped by a tool that
//! compresses (`zip -r`, Python's `zipfile` with `ZIP_DEFLATED`) is read by
//! `torch.load`, so it is read here too, with the zip-bomb caps of
//! [`PthLimits`]: the declared size is checked against
//! `max_inflate_ratio` and the archive-wide `max_inflated_bytes` before
//! anything is allocated, exactly the declared size is allocated, and a
//! stream that inflates to more (or less) than declared is an error.
//!
//! The decoder is `miniz_oxide` (the one `png` already links for frame
//! decoding), called on one output buffer of the declared size.

use miniz_oxide::inflate::core::{decompress, inflate_flags, DecompressorOxide};
use miniz_oxide::inflate::TINFLStatus;

use super::{PthError, PthLimits};

/// Entries inflating to at most this many bytes pass the ratio cap
/// whatever their ratio (small all-zero buffers compress extremely well).
pub const RATIO_FLOOR_BYTES: u64 = 1 << 20;

fn bad(name: &[u8], reason: impl Into<String>) -> PthError {
    PthError::BadEntry { name: String::from_utf8_lossy(name).into_owned(), reason: reason.into() }
}

/// Check the caps for an entry of `compressed` bytes declaring `declared`
/// inflated bytes, `so_far` bytes having been inflated from the archive.
pub(crate) fn check_caps(compressed: u64, declared: u64, so_far: u64, limits: &PthLimits) -> Result<(), PthError> {
    let ratio_ok =
        declared <= RATIO_FLOOR_BYTES || compressed.checked_mul(limits.max_inflate_ratio).is_none_or(|m| declared <= m);
    if !ratio_ok {
        return Err(PthError::LimitExceeded { what: "max_inflate_ratio", limit: limits.max_inflate_ratio });
    }
    if so_far.checked_add(declared).is_none_or(|t| t > limits.max_inflated_bytes) {
        return Err(PthError::LimitExceeded { what: "max_inflated_bytes", limit: limits.max_inflated_bytes });
    }
    Ok(())
}

/// Inflate the raw deflate stream `data` of entry `name` into exactly
/// `declared` bytes (the caps already checked).
pub(crate) fn inflate(name: &[u8], data: &[u8], declared: u64) -> Result<Vec<u8>, PthError> {
    let len = usize::try_from(declared).map_err(|_| PthError::OutOfMemory { bytes: declared })?;
    let mut out = Vec::new();
    out.try_reserve_exact(len).map_err(|_| PthError::OutOfMemory { bytes: declared })?;
    out.resize(len, 0);
    let mut state = DecompressorOxide::new();
    // Raw deflate (no zlib header), all input given, one output buffer.
    let flags = inflate_flags::TINFL_FLAG_USING_NON_WRAPPING_OUTPUT_BUF;
    let (status, _read, written) = decompress(&mut state, data, &mut out, 0, flags);
    match status {
        TINFLStatus::Done if written == len => Ok(out),
        TINFLStatus::Done => Err(bad(name, format!("inflates to {written} bytes, its header declares {declared}"))),
        TINFLStatus::HasMoreOutput => {
            Err(bad(name, format!("inflates to more than the {declared} bytes its header declares")))
        }
        TINFLStatus::NeedsMoreInput | TINFLStatus::FailedCannotMakeProgress => {
            Err(bad(name, "deflate stream is truncated"))
        }
        _ => Err(bad(name, "corrupt deflate stream")),
    }
}
