//! Operands packed once at load: convolution weights as the GEMM's `A`
//! ([`PackedA`]: 6-row panels) and linear weights as its `B` ([`PackedB`]:
//! 16-column panels), in f32 or as IEEE half with power-of-two factors (an
//! f16 weight file's weights, widened block by block by the driver in
//! [`super::packed`]). The panel layout here is the one the microkernels
//! read; the driver asks for micro-panels through `micro`.

use alloc::vec;
use alloc::vec::Vec;

use super::f16::pow2;
use super::micro::{MR, NR};
use super::{exact, mul, KernelError};

/// A float buffer whose first element is 64-byte aligned.
#[derive(Clone)]
struct Aligned {
    buf: Vec<f32>,
    off: usize,
    len: usize,
}

impl Aligned {
    fn zeros(len: usize) -> Self {
        let buf = vec![0.0f32; len + 16];
        let off = buf.as_ptr().align_offset(64).min(15);
        Self { buf, off, len }
    }
    fn as_slice(&self) -> &[f32] {
        &self.buf[self.off..self.off + self.len]
    }
    fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.buf[self.off..self.off + self.len]
    }
}

/// The values of a packed operand: f32, or IEEE half bits (an f16 weight
/// file's weights, kept in half precision and widened block by block into
/// the scratch by the driver, see [`super::f16`]) with power-of-two factors:
/// one for a [`PackedA`], one per column for a [`PackedB`] (whose columns may
/// come from several tensors, each with its own exponent).
#[derive(Clone)]
enum Store {
    F32(Aligned),
    /// `value = half * scale`.
    F16 {
        bits: Vec<u16>,
        scales: Vec<f32>,
    },
}

impl Store {
    fn bytes(&self) -> usize {
        match self {
            Store::F32(a) => a.len * 4,
            Store::F16 { bits, scales } => bits.len() * 2 + scales.len() * 4,
        }
    }
    /// Element `i` of the packed layout, scaled by `scales[si]`. Only the
    /// reference loop reads single elements, after `gemm` checked the
    /// operand's rows and depth against the call: every `i` it forms lies
    /// inside the packing (which covers whole panels) and `si` inside the
    /// scales, as in the plain-slice operands it indexes beside this one.
    fn get(&self, i: usize, si: usize) -> f32 {
        match self {
            Store::F32(a) => a.as_slice()[i],
            Store::F16 { bits, scales } => half::f16::from_bits(bits[i]).to_f32() * scales[si],
        }
    }
    /// `len` elements from `start`, with the scales `sc` (a range of
    /// `scales`) of an f16 store.
    fn slice(&self, start: usize, len: usize, sc: core::ops::Range<usize>) -> Micro<'_> {
        match self {
            Store::F32(a) => Micro::F32(a.as_slice().get(start..start + len).unwrap_or(&[])),
            Store::F16 { bits, scales } => {
                Micro::F16(bits.get(start..start + len).unwrap_or(&[]), scales.get(sc).unwrap_or(&[]))
            }
        }
    }
    /// Store `value * 2^e(i)` rounded to half (nearest, ties to even), where
    /// `e(i)` = `exps[si(i)]`, and the factors `2^-e`: exact for values read
    /// from an f16 file with those exponents (`format::META_F16_EXPONENTS`).
    fn into_f16(self, exps: &[i32], si: impl Fn(usize) -> usize) -> Self {
        match self {
            Store::F32(a) => {
                let up: Vec<f32> = exps.iter().map(|&e| pow2(e)).collect();
                let bits = a
                    .as_slice()
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| half::f16::from_f32(v * up.get(si(i)).copied().unwrap_or(1.0)).to_bits())
                    .collect();
                Store::F16 { bits, scales: exps.iter().map(|&e| pow2(-e)).collect() }
            }
            h => h,
        }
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
pub struct PackedB {
    data: Store,
    n: usize,
    k: usize,
}

impl core::fmt::Debug for PackedB {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "PackedB({} x {})", self.n, self.k)
    }
}

impl PackedB {
    /// Pack `w` `[n, k]` row-major (`B[p][j] = w[j*k + p]`).
    pub fn from_nk(w: &[f32], n: usize, k: usize) -> Result<Self, KernelError> {
        const K: &str = "PackedB::from_nk";
        exact(K, "w (n*k)", mul(K, n, k)?, w.len())?;
        let panels = n.div_ceil(NR);
        let mut data = Aligned::zeros(mul(K, mul(K, panels, k)?, NR)?);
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

    /// The same operand with its values stored as IEEE half: `value * 2^e`
    /// rounded to nearest (ties to even) and the factor `2^-e` applied when
    /// the driver widens a block; exact for weights read from an f16 file
    /// with exponent `e` (`format::META_F16_EXPONENTS`; 0: plain half).
    /// Products still accumulate in f32.
    #[must_use]
    pub fn into_f16(self, e: i32) -> Self {
        let n = self.n;
        self.into_f16_cols(&alloc::vec![e; n])
    }

    /// [`into_f16`](Self::into_f16) with an exponent per column of `B`
    /// (row of `W`): stacked layers from tensors with different exponents.
    /// Missing entries count as 0.
    #[must_use]
    pub fn into_f16_cols(self, col_exps: &[i32]) -> Self {
        let (k, panels) = (self.k, self.n.div_ceil(NR));
        let exps: Vec<i32> = (0..panels * NR).map(|j| col_exps.get(j).copied().unwrap_or(0)).collect();
        // Packed element i is column (i / (k*16))*16 + i % 16.
        let data = self.data.into_f16(&exps, |i| (i / (k * NR).max(1)) * NR + i % NR);
        Self { data, ..self }
    }

    /// Whether the values are stored as half.
    pub fn is_f16(&self) -> bool {
        matches!(self.data, Store::F16 { .. })
    }

    /// Stack the rows of several `[n_i, k]` matrices (e.g. two linear
    /// layers that read the same input) into one `[sum n_i, k]` operand.
    pub fn from_nk_stacked(parts: &[(&[f32], usize)], k: usize) -> Result<Self, KernelError> {
        const K: &str = "PackedB::from_nk_stacked";
        let mut all = Vec::new();
        let mut n = 0;
        for &(w, ni) in parts {
            exact(K, "part (n_i*k)", mul(K, ni, k)?, w.len())?;
            all.extend_from_slice(w);
            n += ni;
        }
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
pub struct PackedA {
    data: Store,
    m: usize,
    k: usize,
}

impl core::fmt::Debug for PackedA {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "PackedA({} x {})", self.m, self.k)
    }
}

impl PackedA {
    /// Pack `w` `[m, k]` row-major.
    pub fn from_rows(w: &[f32], m: usize, k: usize) -> Result<Self, KernelError> {
        const K: &str = "PackedA::from_rows";
        exact(K, "w (m*k)", mul(K, m, k)?, w.len())?;
        let panels = m.div_ceil(MR);
        let mut data = Aligned::zeros(mul(K, mul(K, panels, k)?, MR)?);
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
    /// The same operand stored as IEEE half (see [`PackedB::into_f16`]).
    #[must_use]
    pub fn into_f16(self, e: i32) -> Self {
        Self { data: self.data.into_f16(&[e], |_| 0), ..self }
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
