//! A bounds-checked little reader over a byte slice.

use super::PthError;

/// Reads fixed-size fields from a byte slice; every read is checked against
/// the bytes that remain and fails with [`PthError::Truncated`].
#[derive(Debug, Clone)]
pub(crate) struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
    /// Added to `pos` in error reports (position of `data` in the file).
    base: u64,
}

impl<'a> Cursor<'a> {
    pub(crate) fn new(data: &'a [u8], base: u64) -> Self {
        Self { data, pos: 0, base }
    }

    pub(crate) fn pos(&self) -> usize {
        self.pos
    }

    pub(crate) fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    fn truncated(&self, what: &'static str, needed: u64) -> PthError {
        PthError::Truncated {
            what,
            offset: self.base.saturating_add(self.pos as u64),
            needed,
            available: self.remaining() as u64,
        }
    }

    /// Takes `n` bytes; `n` may be any value read from the file.
    pub(crate) fn take(&mut self, n: u64, what: &'static str) -> Result<&'a [u8], PthError> {
        let len = usize::try_from(n).map_err(|_| self.truncated(what, n))?;
        let end = self.pos.checked_add(len).ok_or_else(|| self.truncated(what, n))?;
        let out = self.data.get(self.pos..end).ok_or_else(|| self.truncated(what, n))?;
        self.pos = end;
        Ok(out)
    }

    pub(crate) fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], PthError> {
        let s = self.take(N as u64, what)?;
        <[u8; N]>::try_from(s).map_err(|_| self.truncated(what, N as u64))
    }

    pub(crate) fn u8(&mut self, what: &'static str) -> Result<u8, PthError> {
        Ok(u8::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn u16(&mut self, what: &'static str) -> Result<u16, PthError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn u32(&mut self, what: &'static str) -> Result<u32, PthError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    pub(crate) fn u64(&mut self, what: &'static str) -> Result<u64, PthError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    /// Bytes up to (not including) the next `\n`, which is consumed.
    pub(crate) fn line(&mut self, what: &'static str) -> Result<&'a [u8], PthError> {
        let rest = self.data.get(self.pos..).unwrap_or_default();
        match rest.iter().position(|&b| b == b'\n') {
            Some(n) => {
                let out = self.take(n as u64, what)?;
                self.take(1, what)?;
                Ok(out)
            }
            None => Err(self.truncated(what, rest.len().saturating_add(1) as u64)),
        }
    }
}
