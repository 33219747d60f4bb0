//! A minimal, strict reader for the zip archives `torch.save` writes:
//! stored (uncompressed) entries, optional ZIP64 records, one disk; and
//! deflated entries of re-zipped checkpoints, within the caps of
//! [`super::inflate`].
//!
//! Only the central directory is parsed eagerly; an entry's local header and
//! data are looked at (and CRC-checked) only when the entry is read.

use std::borrow::Cow;
use std::cell::Cell;
use std::collections::HashMap;

use super::cursor::Cursor;
use super::inflate;
use super::{PthError, PthLimits};

const EOCD_SIG: u32 = 0x0605_4b50;
const EOCD_LEN: usize = 22;
const ZIP64_LOCATOR_SIG: u32 = 0x0706_4b50;
const ZIP64_LOCATOR_LEN: usize = 20;
const ZIP64_EOCD_SIG: u32 = 0x0606_4b50;
const ZIP64_EOCD_LEN: u64 = 56;
const CENTRAL_SIG: u32 = 0x0201_4b50;
const CENTRAL_LEN: u64 = 46;
const LOCAL_SIG: u32 = 0x0403_4b50;
const ZIP64_EXTRA_ID: u16 = 0x0001;
const MAX_COMMENT: usize = 0xFFFF;

const METHOD_STORED: u16 = 0;
const METHOD_DEFLATE: u16 = 8;

const FLAG_ENCRYPTED: u16 = 0x0001;
const FLAG_DATA_DESCRIPTOR: u16 = 0x0008;
const FLAG_STRONG_ENCRYPTION: u16 = 0x0040;

/// One central-directory record.
#[derive(Debug, Clone, Copy)]
struct CentralEntry {
    flags: u16,
    method: u16,
    crc32: u32,
    compressed_size: u64,
    uncompressed_size: u64,
    local_offset: u64,
}

/// A parsed archive borrowing the file's bytes.
#[derive(Debug)]
pub(crate) struct Archive<'a> {
    file: &'a [u8],
    entries: HashMap<&'a [u8], CentralEntry>,
    /// Where the central directory starts: entry data must end before it.
    cd_offset: u64,
    /// Bytes inflated from deflated entries so far (`max_inflated_bytes`).
    inflated: Cell<u64>,
}

fn bad_zip(reason: impl Into<String>) -> PthError {
    PthError::BadZip { reason: reason.into() }
}

fn bad_entry(name: &[u8], reason: impl Into<String>) -> PthError {
    PthError::BadEntry { name: String::from_utf8_lossy(name).into_owned(), reason: reason.into() }
}

/// `file[offset..]` as a cursor whose error offsets are file offsets.
fn cursor_at<'a>(file: &'a [u8], offset: u64, what: &'static str) -> Result<Cursor<'a>, PthError> {
    let start = usize::try_from(offset).ok().filter(|&s| s <= file.len()).ok_or(PthError::Truncated {
        what,
        offset,
        needed: 1,
        available: 0,
    })?;
    Ok(Cursor::new(file.get(start..).unwrap_or_default(), offset))
}

/// Finds the end-of-central-directory record: the last signature whose
/// comment length makes the record end exactly at the end of the file.
fn find_eocd(file: &[u8]) -> Option<usize> {
    let last = file.len().checked_sub(EOCD_LEN)?;
    let first = last.saturating_sub(MAX_COMMENT);
    (first..=last).rev().find(|&pos| {
        let Some(rec) = file.get(pos..) else {
            return false;
        };
        let sig = rec.get(0..4).and_then(|s| <[u8; 4]>::try_from(s).ok()).map(u32::from_le_bytes);
        let comment = rec.get(20..22).and_then(|s| <[u8; 2]>::try_from(s).ok()).map(u16::from_le_bytes);
        match (sig, comment) {
            (Some(EOCD_SIG), Some(c)) => pos
                .checked_add(EOCD_LEN)
                .and_then(|e| e.checked_add(usize::from(c)))
                .is_some_and(|end| end == file.len()),
            _ => false,
        }
    })
}

/// The directory geometry from the (ZIP64) end record.
struct Directory {
    entries: u64,
    cd_size: u64,
    cd_offset: u64,
    /// Where the end records start: the central directory must end before.
    records_start: u64,
}

fn read_end_records(file: &[u8]) -> Result<Directory, PthError> {
    let eocd_pos = find_eocd(file).ok_or(PthError::NotAZip)?;
    let mut c = cursor_at(file, eocd_pos as u64, "end of central directory")?;
    let _sig = c.u32("end of central directory")?;
    let disk = c.u16("end of central directory")?;
    let cd_disk = c.u16("end of central directory")?;
    let entries_disk = c.u16("end of central directory")?;
    let entries = c.u16("end of central directory")?;
    let cd_size = c.u32("end of central directory")?;
    let cd_offset = c.u32("end of central directory")?;

    let locator_pos = eocd_pos.checked_sub(ZIP64_LOCATOR_LEN);
    let locator = locator_pos.and_then(|p| {
        let s = file.get(p..p.checked_add(4)?)?;
        (u32::from_le_bytes(<[u8; 4]>::try_from(s).ok()?) == ZIP64_LOCATOR_SIG).then_some(p)
    });
    let Some(locator_pos) = locator else {
        if disk != 0 || cd_disk != 0 || entries_disk != entries {
            return Err(bad_zip("multi-disk archives are not supported"));
        }
        return Ok(Directory {
            entries: u64::from(entries),
            cd_size: u64::from(cd_size),
            cd_offset: u64::from(cd_offset),
            records_start: eocd_pos as u64,
        });
    };

    let mut l = cursor_at(file, locator_pos as u64, "ZIP64 locator")?;
    let _sig = l.u32("ZIP64 locator")?;
    let z64_disk = l.u32("ZIP64 locator")?;
    let z64_offset = l.u64("ZIP64 locator")?;
    let total_disks = l.u32("ZIP64 locator")?;
    if z64_disk != 0 || total_disks > 1 {
        return Err(bad_zip("multi-disk archives are not supported"));
    }
    let z64_end = z64_offset.checked_add(ZIP64_EOCD_LEN).ok_or_else(|| bad_zip("ZIP64 record offset overflows"))?;
    if z64_end > locator_pos as u64 {
        return Err(bad_zip("ZIP64 end record overlaps its locator"));
    }
    let mut z = cursor_at(file, z64_offset, "ZIP64 end of central directory")?;
    if z.u32("ZIP64 end of central directory")? != ZIP64_EOCD_SIG {
        return Err(bad_zip("bad ZIP64 end-of-central-directory signature"));
    }
    let _record_size = z.u64("ZIP64 end of central directory")?;
    let _made_by = z.u16("ZIP64 end of central directory")?;
    let _needed = z.u16("ZIP64 end of central directory")?;
    let z_disk = z.u32("ZIP64 end of central directory")?;
    let z_cd_disk = z.u32("ZIP64 end of central directory")?;
    let z_entries_disk = z.u64("ZIP64 end of central directory")?;
    let z_entries = z.u64("ZIP64 end of central directory")?;
    let z_cd_size = z.u64("ZIP64 end of central directory")?;
    let z_cd_offset = z.u64("ZIP64 end of central directory")?;
    if z_disk != 0 || z_cd_disk != 0 || z_entries_disk != z_entries {
        return Err(bad_zip("multi-disk archives are not supported"));
    }
    // Where the classic record holds a real value (not the 0xFF.. sentinel),
    // it must agree with the ZIP64 record: two readers must not see two
    // different archives in one file.
    let agree16 = |v: u16, w: u64| v == u16::MAX || u64::from(v) == w;
    let agree32 = |v: u32, w: u64| v == u32::MAX || u64::from(v) == w;
    if !(agree16(entries, z_entries) && agree32(cd_size, z_cd_size) && agree32(cd_offset, z_cd_offset)) {
        return Err(bad_zip("end-of-central-directory record disagrees with the ZIP64 record"));
    }
    Ok(Directory { entries: z_entries, cd_size: z_cd_size, cd_offset: z_cd_offset, records_start: z64_offset })
}

/// Applies a ZIP64 extended-information extra field to the sentinel values.
fn apply_zip64_extra(
    name: &[u8],
    extra: &[u8],
    uncompressed: &mut u64,
    compressed: &mut u64,
    local_offset: &mut u64,
    disk: &mut u32,
) -> Result<(), PthError> {
    let mut c = Cursor::new(extra, 0);
    while c.remaining() >= 4 {
        let id = c.u16("extra field")?;
        let size = c.u16("extra field")?;
        let body = c.take(u64::from(size), "extra field").map_err(|_| bad_entry(name, "extra field overruns"))?;
        if id != ZIP64_EXTRA_ID {
            continue;
        }
        let mut b = Cursor::new(body, 0);
        let short = |_| bad_entry(name, "ZIP64 extra field too short");
        if *uncompressed == u64::from(u32::MAX) {
            *uncompressed = b.u64("ZIP64 extra").map_err(short)?;
        }
        if *compressed == u64::from(u32::MAX) {
            *compressed = b.u64("ZIP64 extra").map_err(short)?;
        }
        if *local_offset == u64::from(u32::MAX) {
            *local_offset = b.u64("ZIP64 extra").map_err(short)?;
        }
        if *disk == u32::from(u16::MAX) {
            *disk = b.u32("ZIP64 extra").map_err(short)?;
        }
    }
    Ok(())
}

impl<'a> Archive<'a> {
    /// Parses the end records and the whole central directory.
    pub(crate) fn parse(file: &'a [u8], limits: &PthLimits) -> Result<Self, PthError> {
        let dir = read_end_records(file)?;
        if dir.entries > limits.max_file_entries as u64 {
            return Err(PthError::LimitExceeded { what: "max_file_entries", limit: limits.max_file_entries as u64 });
        }
        let cd_end =
            dir.cd_offset.checked_add(dir.cd_size).ok_or_else(|| bad_zip("central directory size overflows"))?;
        if cd_end > dir.records_start {
            return Err(bad_zip("central directory overlaps the end records or the end of the file"));
        }
        let min_size = dir.entries.checked_mul(CENTRAL_LEN).ok_or_else(|| bad_zip("entry count overflows"))?;
        if min_size > dir.cd_size {
            return Err(bad_zip("central directory is too small for its entry count"));
        }
        let cd = usize::try_from(dir.cd_offset)
            .ok()
            .zip(usize::try_from(cd_end).ok())
            .and_then(|(s, e)| file.get(s..e))
            .ok_or_else(|| bad_zip("central directory lies outside the file"))?;
        let mut c = Cursor::new(cd, dir.cd_offset);
        // `entries` <= max_file_entries and <= cd_size / 46, so this is bounded.
        let mut entries = HashMap::with_capacity(usize::try_from(dir.entries).unwrap_or(0));
        for _ in 0..dir.entries {
            const W: &str = "central directory entry";
            if c.u32(W)? != CENTRAL_SIG {
                return Err(bad_zip(format!(
                    "bad central directory signature at offset {}",
                    dir.cd_offset.saturating_add(c.pos() as u64).saturating_sub(4)
                )));
            }
            let _made_by = c.u16(W)?;
            let _needed = c.u16(W)?;
            let flags = c.u16(W)?;
            let method = c.u16(W)?;
            let _time = c.u16(W)?;
            let _date = c.u16(W)?;
            let crc32 = c.u32(W)?;
            let mut compressed = u64::from(c.u32(W)?);
            let mut uncompressed = u64::from(c.u32(W)?);
            let name_len = c.u16(W)?;
            let extra_len = c.u16(W)?;
            let comment_len = c.u16(W)?;
            let mut disk = u32::from(c.u16(W)?);
            let _internal = c.u16(W)?;
            let _external = c.u32(W)?;
            let mut local_offset = u64::from(c.u32(W)?);
            let name = c.take(u64::from(name_len), W)?;
            let extra = c.take(u64::from(extra_len), W)?;
            let _comment = c.take(u64::from(comment_len), W)?;
            apply_zip64_extra(name, extra, &mut uncompressed, &mut compressed, &mut local_offset, &mut disk)?;
            if disk != 0 {
                return Err(bad_entry(name, "entry on another disk"));
            }
            if local_offset >= dir.cd_offset {
                return Err(bad_entry(name, "local header offset past the entry area"));
            }
            let entry = CentralEntry {
                flags,
                method,
                crc32,
                compressed_size: compressed,
                uncompressed_size: uncompressed,
                local_offset,
            };
            if entries.insert(name, entry).is_some() {
                return Err(bad_entry(name, "duplicate entry name"));
            }
        }
        Ok(Self { file, entries, cd_offset: dir.cd_offset, inflated: Cell::new(0) })
    }

    /// All entry names (in no particular order).
    pub(crate) fn names(&self) -> impl Iterator<Item = &'a [u8]> + '_ {
        self.entries.keys().copied()
    }

    /// Like [`read`](Self::read), but first fails with `LimitExceeded { what }`
    /// when the entry's declared size exceeds `max`.
    pub(crate) fn read_checked_len(
        &self,
        name: &[u8],
        max: u64,
        what: &'static str,
        limits: &PthLimits,
    ) -> Result<Option<Cow<'a, [u8]>>, PthError> {
        if let Some(e) = self.entries.get(name) {
            if e.uncompressed_size > max || e.compressed_size > max {
                return Err(PthError::LimitExceeded { what, limit: max });
            }
        }
        self.read(name, limits)
    }

    /// The data of entry `name` (borrowed when stored, inflated when
    /// deflated), or `Ok(None)` if there is no such entry. Checks the local
    /// header against the central record, the inflate caps and, when asked,
    /// the CRC-32 (of the inflated data).
    pub(crate) fn read(&self, name: &[u8], limits: &PthLimits) -> Result<Option<Cow<'a, [u8]>>, PthError> {
        let Some(e) = self.entries.get(name).copied() else {
            return Ok(None);
        };
        if e.flags & (FLAG_ENCRYPTED | FLAG_STRONG_ENCRYPTION) != 0 {
            return Err(bad_entry(name, "encrypted entries are not supported"));
        }
        if e.method != METHOD_STORED && e.method != METHOD_DEFLATE {
            return Err(PthError::UnsupportedCompression {
                name: String::from_utf8_lossy(name).into_owned(),
                method: e.method,
            });
        }
        if e.method == METHOD_STORED && e.compressed_size != e.uncompressed_size {
            return Err(bad_entry(name, "stored entry with different compressed and uncompressed sizes"));
        }
        const W: &str = "local file header";
        let mut c = cursor_at(self.file, e.local_offset, W)?;
        if c.u32(W)? != LOCAL_SIG {
            return Err(bad_entry(name, "bad local header signature"));
        }
        let _needed = c.u16(W)?;
        let flags = c.u16(W)?;
        let method = c.u16(W)?;
        let _time = c.u16(W)?;
        let _date = c.u16(W)?;
        let crc32 = c.u32(W)?;
        let compressed = c.u32(W)?;
        let uncompressed = c.u32(W)?;
        let name_len = c.u16(W)?;
        let extra_len = c.u16(W)?;
        let local_name = c.take(u64::from(name_len), W)?;
        let _extra = c.take(u64::from(extra_len), W)?;
        if local_name != name {
            return Err(bad_entry(name, "local header names a different file"));
        }
        if method != e.method {
            return Err(bad_entry(name, "local header disagrees on the compression method"));
        }
        if flags & FLAG_DATA_DESCRIPTOR == 0 && compressed != u32::MAX {
            let agrees = crc32 == e.crc32
                && u64::from(compressed) == e.compressed_size
                && u64::from(uncompressed) == e.uncompressed_size;
            if !agrees {
                return Err(bad_entry(name, "local header disagrees with the central directory"));
            }
        }
        let data_start = e.local_offset.saturating_add(c.pos() as u64);
        let data = c.take(e.compressed_size, "zip entry data")?;
        let data_end = data_start.checked_add(e.compressed_size).ok_or_else(|| bad_entry(name, "size overflows"))?;
        if data_end > self.cd_offset {
            return Err(bad_entry(name, "entry data overlaps the central directory"));
        }
        let data = if e.method == METHOD_DEFLATE {
            inflate::check_caps(e.compressed_size, e.uncompressed_size, self.inflated.get(), limits)?;
            let out = inflate::inflate(name, data, e.uncompressed_size)?;
            self.inflated.set(self.inflated.get().saturating_add(e.uncompressed_size));
            Cow::Owned(out)
        } else {
            Cow::Borrowed(data)
        };
        if limits.verify_crc32 && crc32fast::hash(&data) != e.crc32 {
            return Err(PthError::CrcMismatch { name: String::from_utf8_lossy(name).into_owned() });
        }
        Ok(Some(data))
    }
}
