//! Memory a buffer lives in: allocated by the engine when it plans a
//! workspace ([`Mem::Owned`]), or carved from memory the caller owns
//! ([`Mem::Borrowed`]: a static array, a linker section, a region the
//! firmware reserved), so a board without a heap can still run the model.

#[cfg(feature = "alloc")]
use alloc::vec::Vec;
use core::ops::{Deref, DerefMut};

use bytemuck::Pod;

/// Alignment of every carved buffer: a cache line, and what the SIMD
/// kernels' aligned loads of packed operands want.
pub const ALIGN: usize = 64;

/// A buffer the engine allocated, or one borrowed from the caller.
#[derive(Debug)]
pub(crate) enum Mem<'a, T> {
    #[cfg(feature = "alloc")]
    Owned(Vec<T>),
    Borrowed(&'a mut [T]),
}

/// Read-only values a model keeps: borrowed from the caller's weight bytes
/// (a prepacked file) or, with `alloc`, decoded / computed at load (a plain
/// file). What `Cow<[T]>` would be, without needing `alloc`.
#[derive(Debug, Clone)]
pub(crate) enum Buf<'a, T> {
    Borrowed(&'a [T]),
    #[cfg(feature = "alloc")]
    Owned(Vec<T>),
}

impl<T> Deref for Buf<'_, T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        match self {
            Buf::Borrowed(s) => s,
            #[cfg(feature = "alloc")]
            Buf::Owned(v) => v,
        }
    }
}

#[cfg(feature = "alloc")]
impl<T: Clone> Buf<'_, T> {
    /// The values as an owned vector (copied if borrowed).
    pub(crate) fn into_vec(self) -> Vec<T> {
        match self {
            Buf::Borrowed(s) => s.to_vec(),
            Buf::Owned(v) => v,
        }
    }
}

impl<T> Default for Buf<'_, T> {
    fn default() -> Self {
        Buf::Borrowed(&[])
    }
}

impl<T> Deref for Mem<'_, T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        match self {
            #[cfg(feature = "alloc")]
            Mem::Owned(v) => v,
            Mem::Borrowed(s) => s,
        }
    }
}

impl<T> DerefMut for Mem<'_, T> {
    fn deref_mut(&mut self) -> &mut [T] {
        match self {
            #[cfg(feature = "alloc")]
            Mem::Owned(v) => v,
            Mem::Borrowed(s) => s,
        }
    }
}

#[cfg(feature = "alloc")]
impl<T: Pod> Mem<'_, T> {
    /// `n` zeroed elements, allocated.
    pub(crate) fn zeroed(n: usize) -> Mem<'static, T> {
        Mem::Owned(alloc::vec![T::zeroed(); n])
    }
}

/// Bytes `n` elements of `T` take when carved: rounded up to [`ALIGN`].
pub(crate) fn carved_bytes<T>(n: usize) -> usize {
    n.saturating_mul(core::mem::size_of::<T>()).div_ceil(ALIGN).saturating_mul(ALIGN)
}

/// Hands out consecutive, [`ALIGN`]-aligned, zeroed typed regions of a
/// caller's byte buffer (safe casts through `bytemuck`: no `unsafe` here).
#[derive(Debug)]
pub(crate) struct Carver<'a> {
    rest: &'a mut [u8],
    /// Bytes asked for beyond the buffer, to report the whole shortfall.
    short: usize,
}

impl<'a> Carver<'a> {
    /// Carve from `buf`, starting at its first [`ALIGN`]-aligned byte.
    pub(crate) fn new(buf: &'a mut [u8]) -> Self {
        let skip = buf.as_ptr().align_offset(ALIGN).min(buf.len());
        let (_, rest) = buf.split_at_mut(skip);
        Self { rest, short: 0 }
    }

    /// The next `n` elements, zeroed (empty once the buffer is exhausted;
    /// [`finish`](Self::finish) then reports how many bytes were missing).
    pub(crate) fn take<T: Pod>(&mut self, n: usize) -> Mem<'a, T> {
        let bytes = carved_bytes::<T>(n);
        let rest = core::mem::take(&mut self.rest);
        if bytes > rest.len() {
            self.short = self.short.saturating_add(bytes - rest.len());
            return Mem::Borrowed(&mut []);
        }
        let (region, rest) = rest.split_at_mut(bytes);
        self.rest = rest;
        region.fill(0);
        let used = n * core::mem::size_of::<T>();
        // Aligned (every region starts on ALIGN, a multiple of T's
        // alignment) and of a whole number of T: the cast cannot fail.
        match bytemuck::try_cast_slice_mut::<u8, T>(&mut region[..used]) {
            Ok(s) => Mem::Borrowed(s),
            Err(_) => {
                self.short = self.short.saturating_add(bytes);
                Mem::Borrowed(&mut [])
            }
        }
    }

    /// Bytes the buffer lacked for everything taken (0: it all fit).
    pub(crate) fn short(&self) -> usize {
        self.short
    }
}
