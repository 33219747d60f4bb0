//! Caps on everything a checkpoint can make the reader count, allocate or walk.

/// Caps applied while reading a checkpoint. Every count and size read from
/// the file is checked against the bytes that remain *and* against these
/// caps before anything is allocated for it.
///
/// The defaults comfortably fit real detection checkpoints (a DINO-4scale
/// checkpoint with optimizer state has a few thousand zip entries, a pickle
/// of a few hundred KiB and well under a million pickle values) while keeping
/// a hostile file's worst case to a bounded amount of work and memory. Raise
/// a field for an unusually large checkpoint:
///
/// ```
/// let mut limits = converters::pth::PthLimits::default();
/// limits.max_tensor_bytes = 16 << 30;
/// ```
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub struct PthLimits {
    /// Most entries the zip central directory may list. Default 262 144.
    pub max_file_entries: usize,
    /// Largest `data.pkl` accepted, in bytes. Default 128 MiB.
    pub max_pickle_bytes: usize,
    /// Most distinct memo entries (BINPUT/LONG_BINPUT/MEMOIZE). Default 4 194 304.
    pub max_memo: usize,
    /// Most items on the unpickler's value stack at once; this also bounds
    /// how deeply a pickle can nest containers on the stack. Default 65 536.
    pub max_stack_depth: usize,
    /// Most MARKs open at once (nesting of MARK-delimited tuples, lists,
    /// dicts). Default 1 024.
    pub max_mark_depth: usize,
    /// Most value units the unpickler may create: one per value, one per
    /// container element (a dict entry counts two), a few more for each
    /// storage and tensor. The unpickler's memory stays within about 48
    /// bytes per unit plus the memo. Default 4 194 304.
    pub max_values: usize,
    /// Most tensors in the selected state dict. Default 65 536.
    pub max_tensors: usize,
    /// Most dimensions of one tensor. Default 64.
    pub max_tensor_rank: usize,
    /// Largest materialised tensor, in bytes (strided views can make this
    /// larger than the storage). Default 4 GiB.
    pub max_tensor_bytes: u64,
    /// Largest sum of materialised tensor bytes over the state dict (shared
    /// storages are copied once per key). Default 16 GiB.
    pub max_total_bytes: u64,
    /// Deflated entries: most inflated bytes per compressed byte of one
    /// entry (entries inflating to at most 1 MiB are exempt). Deflate's
    /// own maximum is about 1032; a trained model's weights compress to
    /// about 1.1. Default 256.
    pub max_inflate_ratio: u64,
    /// Deflated entries: most bytes inflated from one archive in all.
    /// Default 16 GiB.
    pub max_inflated_bytes: u64,
    /// Verify the CRC-32 of every zip entry that is read (`data.pkl`,
    /// `byteorder` and the storages the state dict references). Default `true`.
    pub verify_crc32: bool,
}

impl Default for PthLimits {
    fn default() -> Self {
        Self {
            max_file_entries: 1 << 18,
            max_pickle_bytes: 128 << 20,
            max_memo: 1 << 22,
            max_stack_depth: 1 << 16,
            max_mark_depth: 1 << 10,
            max_values: 1 << 22,
            max_tensors: 1 << 16,
            max_tensor_rank: 64,
            max_tensor_bytes: 4 << 30,
            max_total_bytes: 16 << 30,
            max_inflate_ratio: 256,
            max_inflated_bytes: 16 << 30,
            verify_crc32: true,
        }
    }
}
