//! The typed error of the `.pth` reader.

use core::fmt;

/// Everything that can go wrong while reading a PyTorch zip checkpoint.
///
/// Offsets in zip errors are byte offsets into the whole file; offsets in
/// pickle errors are byte offsets into the `data.pkl` entry.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum PthError {
    /// No end-of-central-directory record: the bytes are not a zip archive.
    NotAZip,
    /// The file is in torch's legacy (non-zip) serialization: a bare pickle
    /// stream with torch's legacy magic number, as `torch.save` wrote before
    /// torch 1.6 and still writes with `_use_new_zipfile_serialization=False`.
    /// This reader does not accept it; re-save it in the zip format
    /// (`torch.save(torch.load(f), g)` with the default serialization).
    LegacyFormat,
    /// A structure of the zip archive is malformed or inconsistent.
    BadZip {
        /// What is wrong.
        reason: String,
    },
    /// A structure extends past the end of the data it lives in.
    Truncated {
        /// The structure being read.
        what: &'static str,
        /// Where it starts.
        offset: u64,
        /// How many bytes it needs.
        needed: u64,
        /// How many bytes remain from `offset`.
        available: u64,
    },
    /// A zip entry is malformed (bad local header, inconsistent sizes,
    /// encryption, ...).
    BadEntry {
        /// The entry's name (lossily decoded).
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// A zip entry needed by the reader is neither stored nor deflated
    /// (`torch.save` stores entries; a re-zipped checkpoint may deflate
    /// them; other methods are not read).
    UnsupportedCompression {
        /// The entry's name.
        name: String,
        /// The zip compression method (8 is deflate).
        method: u16,
    },
    /// A zip entry's CRC-32 does not match its data.
    CrcMismatch {
        /// The entry's name.
        name: String,
    },
    /// A required archive member is absent (e.g. `*/data.pkl`).
    MissingEntry {
        /// What was looked for.
        name: String,
    },
    /// `*/byteorder` says the tensor data is not little-endian.
    UnsupportedByteOrder {
        /// What the entry holds.
        found: String,
    },
    /// The pickle holds an opcode the restricted unpickler does not accept.
    PickleOpcode {
        /// The opcode byte.
        op: u8,
        /// Its offset in `data.pkl`.
        offset: u64,
    },
    /// The pickle stream is malformed (stack underflow, missing MARK,
    /// unknown memo index, ...).
    Pickle {
        /// Offset of the opcode at fault in `data.pkl`.
        offset: u64,
        /// What is wrong.
        reason: &'static str,
    },
    /// A count or size exceeded one of the caps in [`PthLimits`](super::PthLimits).
    LimitExceeded {
        /// Which limit (the `PthLimits` field name).
        what: &'static str,
        /// The limit's value.
        limit: u64,
    },
    /// Memory for a tensor could not be reserved.
    OutOfMemory {
        /// The size that was asked for.
        bytes: u64,
    },
    /// The selected object is not a state dict (a dict of string keys to
    /// tensors).
    NotAStateDict {
        /// Why not.
        reason: String,
    },
    /// [`Select::Key`](super::Select::Key) or
    /// [`Select::Path`](super::Select::Path) named a key the checkpoint lacks.
    SelectKeyMissing {
        /// The key that was asked for.
        key: String,
        /// String keys present in the dict searched (at most 64).
        available: Vec<String>,
    },
    /// A key appears twice in a dict the reader looks up (or twice in the
    /// state dict after stripping a `module.` prefix).
    DuplicateKey {
        /// The repeated key.
        key: String,
    },
    /// A tensor refers to a storage whose `*/data/<key>` entry is absent.
    MissingStorage {
        /// The storage key from the persistent id.
        key: String,
    },
    /// A state-dict value is not a valid dense tensor, or its view does not
    /// fit its storage.
    BadTensor {
        /// The state-dict key (after prefix stripping).
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// A tensor's storage type is not one this reader decodes.
    UnsupportedDtype {
        /// The state-dict key.
        name: String,
        /// The storage type as written in the pickle, e.g. `torch.ComplexFloatStorage`.
        dtype: String,
    },
}

impl fmt::Display for PthError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotAZip => f.write_str("not a zip archive (no end-of-central-directory record)"),
            Self::LegacyFormat => f.write_str(
                "torch's legacy (non-zip) serialization, as torch.save writes before torch 1.6 and with \
                 _use_new_zipfile_serialization=False; re-save it in the zip format: \
                 torch.save(torch.load(f), g) with the default serialization",
            ),
            Self::BadZip { reason } => write!(f, "malformed zip archive: {reason}"),
            Self::Truncated { what, offset, needed, available } => {
                write!(f, "truncated {what} at offset {offset}: needs {needed} bytes, {available} remain")
            }
            Self::BadEntry { name, reason } => write!(f, "bad zip entry {name:?}: {reason}"),
            Self::UnsupportedCompression { name, method } => write!(
                f,
                "zip entry {name:?} uses compression method {method}; only stored (0) and deflated (8) entries are read"
            ),
            Self::CrcMismatch { name } => write!(f, "CRC-32 mismatch in zip entry {name:?}"),
            Self::MissingEntry { name } => write!(f, "archive member {name} is missing"),
            Self::UnsupportedByteOrder { found } => {
                write!(f, "unsupported byte order {found:?} (only \"little\" is supported)")
            }
            Self::PickleOpcode { op, offset } => {
                write!(f, "unsupported pickle opcode 0x{op:02x} ({:?}) at offset {offset}", char::from(*op))
            }
            Self::Pickle { offset, reason } => {
                write!(f, "malformed pickle at offset {offset}: {reason}")
            }
            Self::LimitExceeded { what, limit } => {
                write!(f, "limit exceeded: {what} (limit {limit}; converters::pth::PthLimits::{what} raises it)")
            }
            Self::OutOfMemory { bytes } => write!(f, "could not allocate {bytes} bytes"),
            Self::NotAStateDict { reason } => write!(f, "not a state dict: {reason}"),
            Self::SelectKeyMissing { key, available } => {
                write!(f, "checkpoint has no key {key:?}; keys present: {available:?}")
            }
            Self::DuplicateKey { key } => write!(f, "duplicate key {key:?}"),
            Self::MissingStorage { key } => write!(f, "storage {key:?} is missing from the archive"),
            Self::BadTensor { name, reason } => write!(f, "bad tensor {name:?}: {reason}"),
            Self::UnsupportedDtype { name, dtype } => {
                write!(f, "tensor {name:?} has unsupported storage type {dtype}")
            }
        }
    }
}

impl std::error::Error for PthError {}
