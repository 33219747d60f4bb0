//! Operands packed once at load: convolution weights as the GEMM's `A`
//! ([`PackedA`]: 6-row panels) and linear weights as its `B` ([`PackedB`]:
//! 16-column panels), in f32 or as IEEE half with power-of-two factors (an
//! f16 weight file's weights, widened block by block by the driver in
//! [`super::packed`]). The panel layout here is the one the microkernels
//! read; the driver asks for micro-panels through `micro`.

#[cfg(feature = "alloc")]
use alloc::vec::Vec;

use crate::mem::Buf;

use super::f16::pow2;
use super::micro::{MR, NR};
use super::{exact, mul, KernelError};

/// A float buffer whose first element is 64-byte aligned.
#[cfg(feature = "alloc")]
#[derive(Clone)]
struct Aligned {
    buf: Vec<f32>,
    off: usize,
    len: usize,
}

#[cfg(feature = "alloc")]
impl Aligned {
    /// `len` zeros; a typed error, not an abort, when the allocator has
    /// not that much (issue 17: plain files still allocate at load).
    fn zeros(len: usize) -> Result<Self, KernelError> {
        let buf = try_zeroed::<f32>(len.checked_add(16).ok_or(KernelError::Overflow { kernel: "Aligned::zeros" })?)?;
        let off = buf.as_ptr().align_offset(64).min(15);
        Ok(Self { buf, off, len })
    }
    fn as_slice(&self) -> &[f32] {
        &self.buf[self.off..self.off + self.len]
    }
    fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.buf[self.off..self.off + self.len]
    }
}

/// `n` zeroed values, allocated fallibly ([`KernelError::OutOfMemory`]).
#[cfg(feature = "alloc")]
pub(crate) fn try_zeroed<T: Clone + Default>(n: usize) -> Result<Vec<T>, KernelError> {
    let mut v = Vec::new();
    v.try_reserve_exact(n)
        .map_err(|_| KernelError::OutOfMemory { bytes: n.saturating_mul(core::mem::size_of::<T>()) })?;
    v.resize(n, T::default());
    Ok(v)
}

/// The values of `it` (exactly `n` of them) collected fallibly.
#[cfg(feature = "alloc")]
pub(crate) fn try_collect<T>(n: usize, it: impl Iterator<Item = T>) -> Result<Vec<T>, KernelError> {
    let mut v = Vec::new();
    v.try_reserve_exact(n)
        .map_err(|_| KernelError::OutOfMemory { bytes: n.saturating_mul(core::mem::size_of::<T>()) })?;
    v.extend(it.take(n));
    Ok(v)
}

/// The values of a packed operand: f32, or IEEE half bits (an f16 weight
/// file's weights, kept in half precision and widened block by block into
/// the scratch by the driver, see [`super::f16`]) with power-of-two factors:
/// one for a [`PackedA`], one per column for a [`PackedB`] (whose columns may
/// come from several tensors, each with its own exponent). Packed at load
/// from a plain file (owned), or borrowed in place from a prepacked file
/// (`format::packed`), whose tensors hold exactly these layouts.
#[derive(Clone)]
enum Store<'a> {
    /// Panels packed at load (a plain file).
    #[cfg(feature = "alloc")]
    F32(Aligned),
    /// A prepacked file's panels, borrowed.
    F32Ref(&'a [f32]),
    /// `value = half * scale`.
    F16 { bits: Buf<'a, u16>, scales: Buf<'a, f32> },
}

/// The stored values of a packed operand, as they lie in memory (what a
/// prepacked file holds, see `format::packed`).
#[derive(Clone, Copy, Debug)]
pub enum StoreView<'s> {
    /// f32 panels.
    F32(&'s [f32]),
    /// Half bits and their power-of-two factors.
    F16 { bits: &'s [u16], scales: &'s [f32] },
}

impl<'a> Store<'a> {
    fn bytes(&self) -> usize {
        match self {
            #[cfg(feature = "alloc")]
            Store::F32(a) => a.len * 4,
            Store::F32Ref(a) => a.len() * 4,
            Store::F16 { bits, scales } => bits.len() * 2 + scales.len() * 4,
        }
    }
    fn view(&self) -> StoreView<'_> {
        match self {
            #[cfg(feature = "alloc")]
            Store::F32(a) => StoreView::F32(a.as_slice()),
            Store::F32Ref(a) => StoreView::F32(a),
            Store::F16 { bits, scales } => StoreView::F16 { bits, scales },
        }
    }
    /// Borrowed panels of `len` values (`scales`: `n_scales` factors for
    /// half bits), checked against the layout.
    fn borrowed(view: StoreView<'a>, len: usize, n_scales: usize) -> Result<Self, KernelError> {
        const K: &str = "prepacked operand";
        match view {
            StoreView::F32(d) => {
                exact(K, "panel values", len, d.len())?;
                Ok(Store::F32Ref(d))
            }
            StoreView::F16 { bits, scales } => {
                exact(K, "panel halves", len, bits.len())?;
                exact(K, "scales", n_scales, scales.len())?;
                Ok(Store::F16 { bits: Buf::Borrowed(bits), scales: Buf::Borrowed(scales) })
            }
        }
    }
    fn is_borrowed(&self) -> bool {
        match self {
            #[cfg(feature = "alloc")]
            Store::F32(_) => false,
            Store::F32Ref(_) => true,
            Store::F16 { bits, scales } => matches!(bits, Buf::Borrowed(_)) && matches!(scales, Buf::Borrowed(_)),
        }
    }
    /// Element `i` of the packed layout, scaled by `scales[si]`. Only the
    /// reference loop reads single elements, after `gemm` checked the
    /// operand's rows and depth against the call: every `i` it forms lies
    /// inside the packing (which covers whole panels) and `si` inside the
    /// scales, as in the plain-slice operands it indexes beside this one.
    fn get(&self, i: usize, si: usize) -> f32 {
        match self {
            #[cfg(feature = "alloc")]
            Store::F32(a) => a.as_slice()[i],
            Store::F32Ref(a) => a[i],
            Store::F16 { bits, scales } => half::f16::from_bits(bits[i]).to_f32() * scales[si],
        }
    }
    /// `len` elements from `start`, with the scales `sc` (a range of
    /// `scales`) of an f16 store.
    fn slice(&self, start: usize, len: usize, sc: core::ops::Range<usize>) -> Micro<'_> {
        match self {
            #[cfg(feature = "alloc")]
            Store::F32(a) => Micro::F32(a.as_slice().get(start..start + len).unwrap_or(&[])),
            Store::F32Ref(a) => Micro::F32(a.get(start..start + len).unwrap_or(&[])),
            Store::F16 { bits, scales } => {
                Micro::F16(bits.get(start..start + len).unwrap_or(&[]), scales.get(sc).unwrap_or(&[]))
            }
        }
    }
    /// Store `value * 2^e(i)` rounded to half (nearest, ties to even), where
    /// `e(i)` = `exps[si(i)]`, and the factors `2^-e`: exact for values read
    /// from an f16 file with those exponents (`format::META_F16_EXPONENTS`).
    #[cfg(feature = "alloc")]
    fn into_f16(self, exps: &[i32], si: impl Fn(usize) -> usize) -> Result<Self, KernelError> {
        let src = match &self {
            #[cfg(feature = "alloc")]
            Store::F32(a) => a.as_slice(),
            Store::F32Ref(a) => a,
            Store::F16 { .. } => return Ok(self),
        };
        let up = try_collect(exps.len(), exps.iter().map(|&e| pow2(e)))?;
        let bits = try_collect(
            src.len(),
            src.iter()
                .enumerate()
                .map(|(i, &v)| half::f16::from_f32(v * up.get(si(i)).copied().unwrap_or(1.0)).to_bits()),
        )?;
        let scales = try_collect(exps.len(), exps.iter().map(|&e| pow2(-e)))?;
        Ok(Store::F16 { bits: Buf::Owned(bits), scales: Buf::Owned(scales) })
    }
}

/// A micro-panel of a packed operand (halves with their factors: one, or
/// one per column of a 16-wide `B` panel).
pub(super) enum Micro<'a> {
    F32(&'a [f32]),
    F16(&'a [u16], &'a [f32]),
}

/// A matrix `W` `[n, k]` (a PyTorch `Linear` weight `[out, in]`) packed as
/// the `B = W^T` operand: `ceil(n / 16)` panels of `k x 16` (zero padded).
#[derive(Clone)]
pub struct PackedB<'a> {
    data: Store<'a>,
    n: usize,
    k: usize,
}

impl core::fmt::Debug for PackedB<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "PackedB({} x {})", self.n, self.k)
    }
}

impl<'a> PackedB<'a> {
    /// Values in the packing of an `[n, k]` matrix: `ceil(n / 16)` panels
    /// of `k x 16`.
    pub fn packed_len(n: usize, k: usize) -> Result<usize, KernelError> {
        const K: &str = "PackedB::packed_len";
        mul(K, mul(K, n.div_ceil(NR), k)?, NR)
    }

    /// Factors of a half operand: one per column of its panels.
    pub fn scales_len(n: usize) -> usize {
        n.div_ceil(NR).saturating_mul(NR)
    }

    /// An `[n, k]` operand over values already in its packed layout (a
    /// prepacked file's tensor, borrowed): [`packed_len`](Self::packed_len)
    /// values, and for half bits [`scales_len`](Self::scales_len) factors.
    pub fn from_packed(view: StoreView<'a>, n: usize, k: usize) -> Result<Self, KernelError> {
        Ok(Self { data: Store::borrowed(view, Self::packed_len(n, k)?, Self::scales_len(n))?, n, k })
    }

    /// The stored values (the layout a prepacked file holds).
    pub fn view(&self) -> StoreView<'_> {
        self.data.view()
    }

    /// Whether the values are borrowed (from a prepacked file).
    pub fn is_borrowed(&self) -> bool {
        self.data.is_borrowed()
    }

    #[cfg(feature = "alloc")]
    /// Pack `w` `[n, k]` row-major (`B[p][j] = w[j*k + p]`).
    pub fn from_nk(w: &[f32], n: usize, k: usize) -> Result<Self, KernelError> {
        const K: &str = "PackedB::from_nk";
        exact(K, "w (n*k)", mul(K, n, k)?, w.len())?;
        let mut data = Aligned::zeros(Self::packed_len(n, k)?)?;
        let d = data.as_mut_slice();
        for (j, row) in w.chunks_exact(k.max(1)).enumerate().take(n) {
            let (q, jj) = (j / NR, j % NR);
            let panel = &mut d[q * k * NR..(q + 1) * k * NR];
            for (p, &v) in row.iter().enumerate() {
                panel[p * NR + jj] = v;
            }
        }
        Ok(Self { data: Store::F32(data), n, k })
    }

    #[cfg(feature = "alloc")]
    /// The same operand with its values stored as IEEE half: `value * 2^e`
    /// rounded to nearest (ties to even) and the factor `2^-e` applied when
    /// the driver widens a block; exact for weights read from an f16 file
    /// with exponent `e` (`format::META_F16_EXPONENTS`; 0: plain half).
    /// Products still accumulate in f32.
    pub fn into_f16(self, e: i32) -> Result<Self, KernelError> {
        let n = self.n;
        self.into_f16_cols(&try_collect(n, core::iter::repeat(e))?)
    }

    #[cfg(feature = "alloc")]
    /// [`into_f16`](Self::into_f16) with an exponent per column of `B`
    /// (row of `W`): stacked layers from tensors with different exponents.
    /// Missing entries count as 0.
    pub fn into_f16_cols(self, col_exps: &[i32]) -> Result<Self, KernelError> {
        let (k, cols) = (self.k, Self::scales_len(self.n));
        let exps = try_collect(cols, (0..cols).map(|j| col_exps.get(j).copied().unwrap_or(0)))?;
        // Packed element i is column (i / (k*16))*16 + i % 16.
        let data = self.data.into_f16(&exps, |i| (i / (k * NR).max(1)) * NR + i % NR)?;
        Ok(Self { data, ..self })
    }

    /// Whether the values are stored as half.
    pub fn is_f16(&self) -> bool {
        matches!(self.data, Store::F16 { .. })
    }

    #[cfg(feature = "alloc")]
    /// Stack the rows of several `[n_i, k]` matrices (e.g. two linear
    /// layers that read the same input) into one `[sum n_i, k]` operand.
    pub fn from_nk_stacked(parts: &[(&[f32], usize)], k: usize) -> Result<Self, KernelError> {
        const K: &str = "PackedB::from_nk_stacked";
        let mut n = 0usize;
        for &(w, ni) in parts {
            exact(K, "part (n_i*k)", mul(K, ni, k)?, w.len())?;
            n = super::add(K, n, ni)?;
        }
        let all = try_collect(mul(K, n, k)?, parts.iter().flat_map(|&(w, _)| w.iter().copied()))?;
        Self::from_nk(&all, n, k)
    }

    /// Columns of `B` (rows of `W`).
    pub fn n(&self) -> usize {
        self.n
    }
    /// Depth.
    pub fn k(&self) -> usize {
        self.k
    }
    /// `B[p][j] = W[j][p]`.
    pub fn at(&self, p: usize, j: usize) -> f32 {
        self.data.get((j / NR) * self.k * NR + p * NR + j % NR, j)
    }
    /// Bytes of packed data.
    pub fn bytes(&self) -> usize {
        self.data.bytes()
    }
    /// The `kc x 16` micro-panel of columns `16q..16q+16` from depth `pc`.
    pub(super) fn micro(&self, q: usize, pc: usize, kc: usize) -> Micro<'_> {
        self.data.slice(q * self.k * NR + pc * NR, kc * NR, q * NR..(q + 1) * NR)
    }
}

/// A matrix `[m, k]` (a convolution weight `[c_out, c_in*kh*kw]`) packed as
/// the `A` operand: `ceil(m / 6)` panels of `k x 6` (zero padded).
#[derive(Clone)]
pub struct PackedA<'a> {
    data: Store<'a>,
    m: usize,
    k: usize,
}

impl core::fmt::Debug for PackedA<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "PackedA({} x {})", self.m, self.k)
    }
}

impl<'a> PackedA<'a> {
    /// Values in the packing of an `[m, k]` matrix: `ceil(m / 6)` panels
    /// of `k x 6`.
    pub fn packed_len(m: usize, k: usize) -> Result<usize, KernelError> {
        const K: &str = "PackedA::packed_len";
        mul(K, mul(K, m.div_ceil(MR), k)?, MR)
    }

    /// An `[m, k]` operand over values already in its packed layout (a
    /// prepacked file's tensor, borrowed): [`packed_len`](Self::packed_len)
    /// values, and for half bits one factor.
    pub fn from_packed(view: StoreView<'a>, m: usize, k: usize) -> Result<Self, KernelError> {
        Ok(Self { data: Store::borrowed(view, Self::packed_len(m, k)?, 1)?, m, k })
    }

    /// The stored values (the layout a prepacked file holds).
    pub fn view(&self) -> StoreView<'_> {
        self.data.view()
    }

    /// Whether the values are borrowed (from a prepacked file).
    pub fn is_borrowed(&self) -> bool {
        self.data.is_borrowed()
    }

    #[cfg(feature = "alloc")]
    /// Pack `w` `[m, k]` row-major.
    pub fn from_rows(w: &[f32], m: usize, k: usize) -> Result<Self, KernelError> {
        const K: &str = "PackedA::from_rows";
        exact(K, "w (m*k)", mul(K, m, k)?, w.len())?;
        let mut data = Aligned::zeros(Self::packed_len(m, k)?)?;
        let d = data.as_mut_slice();
        for (i, row) in w.chunks_exact(k.max(1)).enumerate().take(m) {
            let (q, r) = (i / MR, i % MR);
            let panel = &mut d[q * k * MR..(q + 1) * k * MR];
            for (p, &v) in row.iter().enumerate() {
                panel[p * MR + r] = v;
            }
        }
        Ok(Self { data: Store::F32(data), m, k })
    }
    #[cfg(feature = "alloc")]
    /// The same operand stored as IEEE half (see [`PackedB::into_f16`]).
    pub fn into_f16(self, e: i32) -> Result<Self, KernelError> {
        Ok(Self { data: self.data.into_f16(&[e], |_| 0)?, ..self })
    }
    /// Whether the values are stored as half.
    pub fn is_f16(&self) -> bool {
        matches!(self.data, Store::F16 { .. })
    }
    /// Rows.
    pub fn m(&self) -> usize {
        self.m
    }
    /// Depth.
    pub fn k(&self) -> usize {
        self.k
    }
    /// `A[i][p]`.
    pub fn at(&self, i: usize, p: usize) -> f32 {
        self.data.get((i / MR) * self.k * MR + p * MR + i % MR, 0)
    }
    /// Bytes of packed data.
    pub fn bytes(&self) -> usize {
        self.data.bytes()
    }
    pub(super) fn micro(&self, q: usize, pc: usize, kc: usize) -> Micro<'_> {
        self.data.slice(q * self.k * MR + pc * MR, kc * MR, 0..1)
    }
}
