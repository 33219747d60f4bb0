//! Loading a converted weight file with messages a user can act on: what a
//! wrong file is (a checkpoint, an image, an unconverted state dict) and the
//! command that converts it, told from its first bytes; never more read
//! than the file's header declares.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use engine_core::format::limits;
use engine_core::{LoadOptions, Model};

use crate::error::{Error, Result};
use crate::safetensors_header;

/// A loaded model and what its file says about itself (borrowing its
/// weights from the [`WeightFile`] when the file is prepacked).
#[derive(Debug)]
pub struct LoadedModel<'a> {
    /// The engine model.
    pub model: Model<'a>,
    /// Where it came from.
    pub path: PathBuf,
    /// Size of the file.
    pub file_bytes: usize,
    /// Number of tensors in the file.
    pub tensors: usize,
    /// Bytes of tensor data (the weights as stored).
    pub weight_bytes: usize,
    /// The safetensors `__metadata__`.
    pub metadata: HashMap<String, String>,
}

/// A weight file named on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Weights {
    pub path: PathBuf,
    /// Read it even when it is not a regular file (a pipe, a device):
    /// `--allow-special-weights`.
    pub allow_special: bool,
}

impl Weights {
    /// A regular file at `path`.
    pub fn file(path: impl Into<PathBuf>) -> Self {
        Self { path: path.into(), allow_special: false }
    }
}

/// The torch legacy (non-zip) serialization opens with `PROTO 2`, `LONG1
/// 10` and this magic number (torch/serialization.py `MAGIC_NUMBER`).
const TORCH_LEGACY_MAGIC: [u8; 14] =
    [0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

/// What the first bytes say a file is, when it is not a safetensors file.
pub fn sniff_foreign(head: &[u8]) -> Option<&'static str> {
    let what = if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        "a PyTorch checkpoint (zip archive, as torch.save writes) or another zip file"
    } else if head.starts_with(&TORCH_LEGACY_MAGIC) {
        "a PyTorch checkpoint in torch's legacy (non-zip) format, as torch.save writes with \
         _use_new_zipfile_serialization=False"
    } else if head.first() == Some(&0x80) && head.get(1).is_some_and(|p| (2..=5).contains(p)) {
        "a Python pickle (a pickled checkpoint or object)"
    } else if head.starts_with(b"\x89PNG\r\n\x1a\n") {
        "a PNG image"
    } else if head.starts_with(&[0xff, 0xd8, 0xff]) {
        "a JPEG image"
    } else if head.starts_with(b"II*\0") || head.starts_with(b"MM\0*") {
        "a TIFF image"
    } else if head.starts_with(&[0x1f, 0x8b]) {
        "a gzip file"
    } else {
        return None;
    };
    Some(what)
}

fn convert_hint(path: &Path) -> String {
    format!("convert it first: gaze-detr-convert convert {} model.safetensors", path.display())
}

/// 64 bytes aligned to 64: the unit of [`AlignedBytes`].
#[derive(Clone, Copy, bytemuck::Zeroable, bytemuck::Pod)]
#[repr(C, align(64))]
struct Block([u8; 64]);

/// Bytes whose first one lies on a 64-byte boundary (what a prepacked
/// file's model needs to borrow its weights, `format::packed::ALIGN`).
pub struct AlignedBytes {
    blocks: Vec<Block>,
    len: usize,
}

impl std::fmt::Debug for AlignedBytes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AlignedBytes({} bytes)", self.len)
    }
}

impl AlignedBytes {
    /// `len` zero bytes, or `None` when the allocator has not that much.
    pub fn zeroed(len: usize) -> Option<Self> {
        let n = len.div_ceil(64);
        let mut blocks = Vec::new();
        blocks.try_reserve_exact(n).ok()?;
        blocks.resize(n, Block([0; 64]));
        Some(Self { blocks, len })
    }
    /// A copy of `b`, aligned.
    pub fn copy_of(b: &[u8]) -> Option<Self> {
        let mut a = Self::zeroed(b.len())?;
        a.as_mut().copy_from_slice(b);
        Some(a)
    }
    fn as_mut(&mut self) -> &mut [u8] {
        let len = self.len;
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut self.blocks);
        &mut all[..len]
    }
}

impl std::ops::Deref for AlignedBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        let all: &[u8] = bytemuck::cast_slice(&self.blocks);
        &all[..self.len]
    }
}

/// A weight file read into aligned memory; [`WeightFile::load`] gives the
/// model, which borrows from it (a prepacked file) or not (a plain one).
#[derive(Debug)]
pub struct WeightFile {
    /// Where it came from.
    pub weights: Weights,
    /// The whole file.
    pub bytes: AlignedBytes,
}

impl WeightFile {
    /// Read `w` (see [`read_weight_bytes`]).
    pub fn open(w: &Weights) -> Result<Self> {
        Ok(Self { weights: w.clone(), bytes: read_weight_bytes(w)? })
    }
    /// Validate and load the model (default options).
    pub fn load(&mut self) -> Result<LoadedModel<'_>> {
        self.load_with(&LoadOptions::default())
    }
    /// [`load`](Self::load) with the given options (`--no-winograd`). A
    /// prepacked file's model borrows its weights from these bytes; a plain
    /// file's model owns decoded copies, so its bytes are freed once it is
    /// loaded (the file's weights are not held twice while frames run).
    pub fn load_with(&mut self, opts: &LoadOptions) -> Result<LoadedModel<'_>> {
        let prepacked = safetensors::SafeTensors::read_metadata(&self.bytes).ok().is_some_and(|(_, m)| {
            m.metadata().as_ref().is_some_and(|m| m.contains_key(engine_core::format::packed::META_LAYOUT))
        });
        if prepacked {
            return load_from(&self.weights.path, &self.bytes, opts);
        }
        let path = &self.weights.path;
        let model = Model::from_plain_bytes(&self.bytes, opts).map_err(|e| load_error(path, &e))?;
        let (tensors, weight_bytes, metadata) = file_info(&self.bytes);
        let file_bytes = self.bytes.len();
        self.bytes = AlignedBytes { blocks: Vec::new(), len: 0 };
        Ok(LoadedModel { model, path: path.clone(), file_bytes, tensors, weight_bytes, metadata })
    }
}

/// Read the whole of `r` into `buf` up to `len` bytes; fewer is an error.
fn read_exact_into(r: &mut impl Read, buf: &mut Vec<u8>, len: u64, shown: &dyn std::fmt::Display) -> Result<()> {
    let want = usize::try_from(len)
        .map_err(|_| Error::failed(format!("weights {shown}: {len} bytes do not fit in memory")))?;
    buf.try_reserve_exact(want.saturating_sub(buf.len()))
        .map_err(|_| Error::failed(format!("weights {shown}: cannot allocate {len} bytes")))?;
    let before = buf.len() as u64;
    r.take(len - before.min(len))
        .read_to_end(buf)
        .map_err(|e| Error::failed(format!("cannot read weights {shown}: {e}")))?;
    if (buf.len() as u64) < len {
        return Err(Error::failed(format!(
            "weights {shown}: not a usable gaze-detr weight file: the file ends after {} bytes, its header declares {len}",
            buf.len()
        )));
    }
    Ok(())
}

/// Read a weight file, checking before each step what the bytes so far
/// allow: a regular file (unless `allow_special`), a safetensors length
/// prefix within the header cap (else: what the file is and how to convert
/// it), a header whose tensors tile the data (each fault named), and then
/// exactly the declared bytes, never more.
pub fn read_weight_bytes(w: &Weights) -> Result<AlignedBytes> {
    let path = &w.path;
    let shown = path.display();
    let meta = std::fs::metadata(path).map_err(|e| Error::failed(format!("cannot read weights {shown}: {e}")))?;
    if meta.is_dir() {
        return Err(Error::failed(format!("weights {shown}: is a folder, expected a converted .safetensors file")));
    }
    if !meta.is_file() && !w.allow_special {
        return Err(Error::failed(format!(
            "weights {shown}: not a regular file (a pipe, device or socket); pass --allow-special-weights to read it \
             anyway (at most the size its header declares)"
        )));
    }
    let file_len = meta.is_file().then_some(meta.len());
    let mut f = std::fs::File::open(path).map_err(|e| Error::failed(format!("cannot read weights {shown}: {e}")))?;
    let bad = |what: String| Error::failed(format!("weights {shown}: not a usable gaze-detr weight file: {what}"));
    let mut bytes = Vec::new();
    // The 8-byte header length and the first header byte.
    (&mut f)
        .take(16)
        .read_to_end(&mut bytes)
        .map_err(|e| Error::failed(format!("cannot read weights {shown}: {e}")))?;
    if let Some(what) = sniff_foreign(&bytes) {
        let hint = match what {
            w if w.contains("PyTorch") || w.contains("pickle") => convert_hint(path),
            w if w.contains("image") => String::from("was an image given as --weights?"),
            _ => String::from("expected a file written by `gaze-detr-convert convert CHECKPOINT OUT`"),
        };
        return Err(bad(format!("it is {what}; {hint}")));
    }
    let header_len = bytes.get(..8).and_then(|b| <[u8; 8]>::try_from(b).ok()).map(u64::from_le_bytes);
    let Some(header_len) = header_len.filter(|_| bytes.get(8) == Some(&b'{')) else {
        let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
        return Err(bad(format!(
            "not a safetensors file (it opens with bytes {}; expected an 8-byte header length and a JSON header), \
             expected a file written by `gaze-detr-convert convert CHECKPOINT OUT`",
            head.join(" ")
        )));
    };
    if header_len > limits::MAX_HEADER_BYTES as u64 {
        return Err(bad(format!(
            "its safetensors header declares {header_len} bytes, beyond the limit {} (a damaged file?)",
            limits::MAX_HEADER_BYTES
        )));
    }
    read_exact_into(&mut f, &mut bytes, 8 + header_len, &shown)?;
    let json = bytes.get(8..).unwrap_or_default();
    let data_len = file_len.map(|l| l.saturating_sub(8 + header_len));
    let header = safetensors_header::check(json, data_len).map_err(|e| bad(e.to_string()))?;
    let converted = header.metadata.as_ref().is_some_and(|m| m.contains_key(engine_core::format::META_FORMAT));
    if !converted {
        return Err(bad(format!(
            "it is a safetensors state dict that was not converted (no {} metadata); {}",
            engine_core::format::META_FORMAT,
            convert_hint(path)
        )));
    }
    // The rest straight into aligned memory (the header bytes copied first).
    let total = 8 + header_len + header.data_len;
    let want = usize::try_from(total)
        .map_err(|_| Error::failed(format!("weights {shown}: {total} bytes do not fit in memory")))?;
    let mut out = AlignedBytes::zeroed(want)
        .ok_or_else(|| Error::failed(format!("weights {shown}: cannot allocate {total} bytes")))?;
    let dst = out.as_mut();
    let have = bytes.len().min(want);
    dst[..have].copy_from_slice(&bytes[..have]);
    let mut at = have;
    while at < want {
        match f.read(&mut dst[at..]) {
            Ok(0) => {
                return Err(Error::failed(format!(
                    "weights {shown}: not a usable gaze-detr weight file: the file ends after {at} bytes, its header \
                     declares {total}"
                )))
            }
            Ok(n) => at += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(Error::failed(format!("cannot read weights {shown}: {e}"))),
        }
    }
    Ok(out)
}

/// Validate and load a converted weight file read into `bytes` (a
/// prepacked file's model borrows its weights from them).
pub fn load_from<'a>(path: &Path, bytes: &'a [u8], opts: &LoadOptions) -> Result<LoadedModel<'a>> {
    let model = Model::from_bytes_with(bytes, opts).map_err(|e| load_error(path, &e))?;
    let (tensors, weight_bytes, metadata) = file_info(bytes);
    Ok(LoadedModel { model, path: path.to_path_buf(), file_bytes: bytes.len(), tensors, weight_bytes, metadata })
}

/// What a rejected file is, with a hint.
fn load_error(path: &Path, e: &engine_core::LoadError) -> Error {
    let hint = match e {
        engine_core::LoadError::Metadata { .. } | engine_core::LoadError::Safetensors { .. } => {
            " (expected a file written by `gaze-detr-convert convert CHECKPOINT OUT`; a PyTorch \
             checkpoint or state dict must be converted first)"
        }
        _ => "",
    };
    Error::failed(format!("weights {}: not a usable gaze-detr weight file: {e}{hint}", path.display()))
}

/// Tensor count, tensor bytes and metadata of a (validated) file.
fn file_info(bytes: &[u8]) -> (usize, usize, HashMap<String, String>) {
    let (mut tensors, mut weight_bytes, mut metadata) = (0, 0, HashMap::new());
    if let Ok((_, meta)) = safetensors::SafeTensors::read_metadata(bytes) {
        let infos = meta.tensors();
        tensors = infos.len();
        weight_bytes = infos.values().map(|t| t.data_offsets.1.saturating_sub(t.data_offsets.0)).sum();
        if let Some(m) = meta.metadata() {
            metadata = m.clone();
        }
    }
    (tensors, weight_bytes, metadata)
}

/// Human-readable byte count.
pub fn human_bytes(n: usize) -> String {
    let n = n as f64;
    if n >= 1024.0 * 1024.0 * 1024.0 {
        format!("{:.2} GiB", n / (1024.0 * 1024.0 * 1024.0))
    } else if n >= 1024.0 * 1024.0 {
        format!("{:.2} MiB", n / (1024.0 * 1024.0))
    } else if n >= 1024.0 {
        format!("{:.1} KiB", n / 1024.0)
    } else {
        format!("{n} B")
    }
}
