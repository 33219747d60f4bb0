//! A hardened reader for PyTorch zip checkpoints (`torch.save` since torch
//! 1.6) that never executes anything from the file.
//!
//! # What it reads
//!
//! A `.pth`/`.pt` checkpoint is a zip archive of entries (stored, as
//! `torch.save` writes them, or deflated) under one
//! top folder (`archive/`, or the stem of the file name it was saved to):
//!
//! * `<prefix>/data.pkl` — a pickle (protocol 2 by default) of the saved
//!   object; tensors appear as calls of `torch._utils._rebuild_tensor_v2`
//!   on storages that are *persistent ids* `('storage', torch.FloatStorage,
//!   '<key>', '<location>', numel)`;
//! * `<prefix>/data/<key>` — the raw little-endian bytes of each storage;
//! * `<prefix>/byteorder` (newer torch) — `little` or `big`.
//!
//! # Safety properties
//!
//! * The zip central directory, ZIP64 records and local headers are parsed
//!   here with checked arithmetic; every offset and length is checked
//!   against the file before use. Deflated entries (a re-zipped
//!   checkpoint) are inflated within `max_inflate_ratio` and
//!   `max_inflated_bytes`, to exactly their declared size; other
//!   compression methods and encrypted entries are a typed error.
//! * The unpickler is an interpreter of *data* opcodes only. `GLOBAL`
//!   produces an inert reference; `REDUCE` is interpreted structurally for
//!   `collections.OrderedDict()` and the torch tensor/parameter rebuild
//!   functions, and produces an inert opaque value for anything else
//!   (`argparse.Namespace`, `os.system`, ...). Nothing is imported or called.
//!   An opaque value is an error only where a tensor is expected.
//! * Every length, count and memo index read from the pickle is checked
//!   against the bytes that remain and the caps in [`PthLimits`]; nothing is
//!   allocated for a length before that check. The unpickler and everything
//!   after it are iterative (no recursion a file can drive), and the value
//!   graph lives in an arena so dropping it does not recurse either.
//! * Only the storages the selected state dict references are read (and
//!   CRC-checked); optimizer state is never copied.
//!
//! ```no_run
//! use converters::pth::{read_state_dict, PthLimits, Select};
//! let bytes = std::fs::read("checkpoint0011_4scale.pth")?;
//! let tensors = read_state_dict(&bytes, Select::Auto, &PthLimits::default())?;
//! for t in &tensors {
//!     println!("{} {} {:?}", t.name, t.dtype, t.shape);
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

mod cursor;
mod error;
mod inflate;
mod limits;
mod pickle;
mod select;
mod tensor;
mod zip;

pub use error::PthError;
pub use limits::PthLimits;
pub use tensor::{DType, PthTensor};

/// Which dict of the checkpoint is the state dict.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Select {
    /// The top-level dict if its values are tensors; else the dict under
    /// `'model'`, else under `'state_dict'` (the first of those keys present
    /// decides); else the top-level dict if at least one of its values is a
    /// tensor (so a non-tensor value is reported by its key). A chosen dict
    /// of the form `{'module': state_dict}` is unwrapped once.
    #[default]
    Auto,
    /// The dict under this top-level key (e.g. `"ema"`, `"model_ema"`),
    /// unwrapped once if it has the form `{'module': state_dict}`.
    Key(String),
    /// The dict reached by this exact sequence of keys from the top level,
    /// with no unwrapping.
    Path(Vec<String>),
}

/// The magic number torch's legacy (non-zip) serialization opens with,
/// after `PROTO 2` and `LONG1 10`: the default before torch 1.6, and what
/// current torch writes with `_use_new_zipfile_serialization=False`.
const LEGACY_MAGIC: [u8; 14] = [0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

/// Finds the unique `<prefix>/data.pkl` (prefix = one path component).
fn find_prefix<'a>(archive: &zip::Archive<'a>) -> Result<&'a str, PthError> {
    let mut found: Option<&'a str> = None;
    for name in archive.names() {
        let Some(prefix) = name.strip_suffix(b"/data.pkl") else {
            continue;
        };
        if prefix.is_empty() || prefix.contains(&b'/') {
            continue;
        }
        let prefix = core::str::from_utf8(prefix)
            .map_err(|_| PthError::BadZip { reason: "archive folder name is not UTF-8".into() })?;
        if found.is_some() {
            return Err(PthError::BadZip { reason: "more than one */data.pkl in the archive".into() });
        }
        found = Some(prefix);
    }
    found.ok_or(PthError::MissingEntry { name: "*/data.pkl".into() })
}

/// Reads the tensors of a state dict from the bytes of a torch zip
/// checkpoint. See the [module docs](self) for what is and isn't accepted.
///
/// Tensors are returned in the order of the state dict, named by their key
/// with a `module.` prefix removed when *every* key carries it
/// (DataParallel); data is materialised contiguous (row-major), so strided
/// views and storages shared by several keys each yield their own copy.
/// A value that is not a tensor is [`PthError::BadTensor`], except entries
/// named `_extra_state` (`nn.Module.get_extra_state`), which are skipped.
pub fn read_state_dict(bytes: &[u8], select: Select, limits: &PthLimits) -> Result<Vec<PthTensor>, PthError> {
    let archive = match zip::Archive::parse(bytes, limits) {
        Ok(a) => a,
        Err(PthError::NotAZip) if bytes.starts_with(&LEGACY_MAGIC) => return Err(PthError::LegacyFormat),
        Err(e) => return Err(e),
    };
    let prefix = find_prefix(&archive)?;

    let byteorder = format!("{prefix}/byteorder");
    if let Some(order) = archive.read(byteorder.as_bytes(), limits)? {
        let order = order.trim_ascii();
        if order != b"little" {
            return Err(PthError::UnsupportedByteOrder { found: String::from_utf8_lossy(order).into_owned() });
        }
    }

    let pkl_name = format!("{prefix}/data.pkl");
    // Check the declared size before touching the data.
    let pkl = archive
        .read_checked_len(pkl_name.as_bytes(), limits.max_pickle_bytes as u64, "max_pickle_bytes", limits)?
        .ok_or_else(|| PthError::MissingEntry { name: pkl_name.clone() })?;
    let graph = pickle::unpickle(&pkl, limits)?;
    select::materialise(&graph, &archive, prefix, &select, limits)
}
