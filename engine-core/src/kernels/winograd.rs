//! Winograd F(2x2, 3x3) convolution (Lavin & Gray, "Fast Algorithms for
//! Convolutional Neural Networks", 2016) for the model's 3x3 stride-1
//! pad-1 convolutions: 16 products per 2x2 output tile and input channel
//! instead of 36, i.e. 4/9 of the multiply-adds of the direct convolution.
//!
//! With `d` a 4x4 input tile (rows and columns `2t-1 ..= 2t+2`, zero
//! outside the image), `g` a 3x3 filter and
//!
//! ```text
//! B^T = [1  0 -1  0]     G = [ 1    0    0 ]     A^T = [1  1  1  0]
//!       [0  1  1  0]         [1/2  1/2  1/2]           [0  1 -1 -1]
//!       [0 -1  1  0]         [1/2 -1/2  1/2]
//!       [0  1  0 -1]         [ 0    0    1 ]
//! ```
//!
//! the output tile is `A^T [sum_ci (G g G^T) . (B^T d B)] A` (`.`: element
//! by element). The filters are transformed once at load (in f64, rounded
//! once) into 16 `c_out x c_in` matrices `U_xi`; per call the input becomes
//! 16 `c_in x tiles` matrices `V_xi` (`xi = 4i + j`), the 16 products
//! `M_xi = U_xi V_xi` run on the packed GEMM ([`gemm()`](super::gemm())), and the
//! output transform adds the bias and the residual and applies ReLU.
//!
//! Results differ from the direct convolution by rounding only (the
//! transforms add and subtract; the filter factors 1/2 are exact), within
//! a few units of the direct sum's own error (tested against
//! [`super::conv2d_reference`]); they do not depend on the thread count or
//! on the AVX2 / AVX-512 choice (the GEMM's bits do not, the transforms are
//! the same code on every path).
//!
//! Layouts: `V` is written straight in the GEMM's panel layout,
//! `[tile panel][xi][c_in][16 tiles]` ([`BOp::Panels`]: no packing pass;
//! the input transform splits by panels of 16 tiles), `M` is
//! `[xi][c_out][tiles]` (each product a plain row-major matrix; the output
//! transform splits by output channel and reads 16 rows, one per `xi`).

#[cfg(feature = "alloc")]
use alloc::vec::Vec;

use super::exec::Exec;
use super::micro::NR;
use super::packed::{gemm_batch, AOp, BOp, Bias, Epilogue, PackedA};
use super::prepack::StoreView;
#[cfg(feature = "alloc")]
use super::prepack::{try_collect, try_zeroed};
use super::{exact, mul, KernelError};
use crate::mem::Buf;

/// Transformed 3x3 filters: `U_xi` `[c_out, c_in]` for `xi < 16`, packed
/// as GEMM `A` operands (built at load, or borrowed from a prepacked file:
/// the 16 packings one after the other).
#[derive(Clone)]
pub struct Winograd3x3<'a> {
    /// The 16 packings one after the other ([`PackedA`] layout each).
    u: Buf<'a, f32>,
    c_out: usize,
    c_in: usize,
}

impl core::fmt::Debug for Winograd3x3<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Winograd3x3({} x {})", self.c_out, self.c_in)
    }
}

/// `G g G^T` for one 3x3 filter (row-major), in f64.
fn filter_transform(g: &[f64; 9]) -> [f64; 16] {
    // Rows: (G g) is 4 x 3.
    let mut gg = [[0.0f64; 3]; 4];
    for c in 0..3 {
        let (a, b, d) = (g[c], g[3 + c], g[6 + c]);
        gg[0][c] = a;
        gg[1][c] = 0.5 * (a + b + d);
        gg[2][c] = 0.5 * (a - b + d);
        gg[3][c] = d;
    }
    let mut u = [0.0f64; 16];
    for (i, r) in gg.iter().enumerate() {
        let (a, b, d) = (r[0], r[1], r[2]);
        u[4 * i] = a;
        u[4 * i + 1] = 0.5 * (a + b + d);
        u[4 * i + 2] = 0.5 * (a - b + d);
        u[4 * i + 3] = d;
    }
    u
}

impl<'a> Winograd3x3<'a> {
    /// Values of the 16 packed `U_xi` of a `c_in -> c_out` convolution.
    pub fn packed_len(c_out: usize, c_in: usize) -> Result<usize, KernelError> {
        mul("Winograd3x3::packed_len", PackedA::packed_len(c_out, c_in)?, 16)
    }

    /// Filters over the 16 packings stored one after the other (a
    /// prepacked file's tensor, borrowed): [`packed_len`](Self::packed_len)
    /// values.
    pub fn from_packed(u: &'a [f32], c_out: usize, c_in: usize) -> Result<Self, KernelError> {
        const K: &str = "Winograd3x3::from_packed";
        exact(K, "u (16 packings)", Self::packed_len(c_out, c_in)?, u.len())?;
        Ok(Self { u: Buf::Borrowed(u), c_out, c_in })
    }

    /// The 16 packed `U_xi` in order, as operands over the stored values
    /// (built per call: a few words each, nothing allocated).
    pub fn packings(&self) -> Result<heapless::Vec<PackedA<'_>, 16>, KernelError> {
        let one = PackedA::packed_len(self.c_out, self.c_in)?;
        let mut v = heapless::Vec::new();
        for xi in 0..16 {
            let part = self.u.get(xi * one..(xi + 1) * one).unwrap_or(&[]);
            let _ = v.push(PackedA::from_packed(StoreView::F32(part), self.c_out, self.c_in)?);
        }
        Ok(v)
    }

    /// The 16 packings' values one after the other (what a prepacked file
    /// stores).
    pub fn values(&self) -> &[f32] {
        &self.u
    }

    /// Transform `w` `[c_out, c_in, 3, 3]` (OIHW, a PyTorch conv weight).
    #[cfg(feature = "alloc")]
    pub fn from_oihw(w: &[f32], c_out: usize, c_in: usize) -> Result<Self, KernelError> {
        const K: &str = "Winograd3x3::from_oihw";
        let pairs = mul(K, c_out, c_in)?;
        exact(K, "w (c_out*c_in*9)", mul(K, pairs, 9)?, w.len())?;
        let mut mats = try_collect(16, core::iter::repeat_with(Vec::new))?;
        for m in &mut mats {
            *m = try_zeroed::<f32>(pairs)?;
        }
        for (pair, g) in w.chunks_exact(9).enumerate() {
            let mut g64 = [0.0f64; 9];
            for (d, &s) in g64.iter_mut().zip(g) {
                *d = f64::from(s);
            }
            for (m, &u) in mats.iter_mut().zip(&filter_transform(&g64)) {
                m[pair] = u as f32;
            }
        }
        let mut u = try_collect(Self::packed_len(c_out, c_in)?, core::iter::empty())?;
        for m in &mats {
            if let StoreView::F32(p) = PackedA::from_rows(m, c_out, c_in)?.view() {
                u.extend_from_slice(p);
            }
        }
        Ok(Self { u: Buf::Owned(u), c_out, c_in })
    }
    /// Output channels.
    pub fn c_out(&self) -> usize {
        self.c_out
    }
    /// Input channels.
    pub fn c_in(&self) -> usize {
        self.c_in
    }
    /// Bytes of the transformed filters.
    pub fn bytes(&self) -> usize {
        self.u.len() * core::mem::size_of::<f32>()
    }
}

/// 2x2 output tiles over an `h x w` output.
fn tiles(h: usize, w: usize) -> (usize, usize) {
    (h.div_ceil(2), w.div_ceil(2))
}

/// Floats of `V` and `M` for `rows` tile rows of `tw` tiles.
fn lens_for_rows(c_in: usize, c_out: usize, rows: usize, tw: usize) -> Result<(usize, usize), KernelError> {
    const K: &str = "winograd_scratch_lens";
    let nt = mul(K, rows, tw)?;
    let v = mul(K, mul(K, nt.div_ceil(NR), 16 * NR)?, c_in)?;
    Ok((v, mul(K, mul(K, nt, 16)?, c_out)?))
}

/// Floats of the transformed input `V` and of the products `M` for a
/// `c_in -> c_out` convolution over `h x w`, for as many tile rows at a
/// time as fit in `max_floats` (the two together; at least one tile row,
/// at most all). The convolution runs in groups of tile rows that fit the
/// scratch it is given, so the scratch bounds its memory, not the image.
pub fn winograd_scratch_lens(
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    max_floats: usize,
) -> Result<(usize, usize), KernelError> {
    let (th, tw) = tiles(h, w);
    let (v1, m1) = lens_for_rows(c_in, c_out, 1, tw)?;
    let rows = (max_floats / (v1 + m1).max(1)).clamp(1, th.max(1));
    lens_for_rows(c_in, c_out, rows, tw)
}

/// `out = relu?(conv3x3(input, w, stride 1, pad 1) + bias + residual)` with
/// `input` `[c_in, h, w]` and `out` (and a residual) `[c_out, h, w]`;
/// `epi.bias` must be `None` or per row (output channel). `v` and `m` hold
/// at least [`winograd_scratch_lens`] floats. Validates every length;
/// never panics.
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_winograd(
    ex: &Exec<'_>,
    wt: &Winograd3x3<'_>,
    input: &[f32],
    h: usize,
    w: usize,
    out: &mut [f32],
    epi: Epilogue<'_>,
    v: &mut [f32],
    m: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "conv3x3_winograd";
    let (c_in, c_out) = (wt.c_in, wt.c_out);
    let plane = mul(K, h, w)?;
    exact(K, "input (c_in*h*w)", mul(K, c_in, plane)?, input.len())?;
    exact(K, "out (c_out*h*w)", mul(K, c_out, plane)?, out.len())?;
    let bias = match epi.bias {
        Bias::None => None,
        Bias::Rows(b) => {
            exact(K, "bias (c_out)", c_out, b.len())?;
            Some(b)
        }
        Bias::Cols(b) => {
            // A per-column bias has no meaning for a convolution.
            exact(K, "bias per column (none)", 0, b.len())?;
            None
        }
    };
    if let Some((r, ld)) = epi.residual {
        exact(K, "residual row stride (h*w)", plane, ld)?;
        exact(K, "residual (c_out*h*w)", mul(K, c_out, plane)?, r.len())?;
    }
    let (th, tw) = tiles(h, w);
    // Tile rows per group: as many as both scratch buffers hold.
    let (v1, m1) = lens_for_rows(c_in, c_out, 1, tw)?;
    super::at_least(K, "v (one tile row: panels*256*c_in)", v1, v.len())?;
    super::at_least(K, "m (one tile row: c_out*16*tiles)", m1, m.len())?;
    if plane == 0 || c_out == 0 {
        return Ok(());
    }
    let fit = |len: usize, one: usize| len.checked_div(one).unwrap_or(th);
    // V's panels may straddle tile rows, so check the lengths of the
    // chosen group, shrinking it until both fit.
    let mut rows = fit(v.len(), v1).min(fit(m.len(), m1)).clamp(1, th);
    while rows > 1 {
        let (vl, ml) = lens_for_rows(c_in, c_out, rows, tw)?;
        if vl <= v.len() && ml <= m.len() {
            break;
        }
        rows -= 1;
    }
    let (res, relu) = (epi.residual.map(|(r, _)| r), epi.relu);
    let mut ty0 = 0;
    while ty0 < th {
        let gr = rows.min(th - ty0);
        let nt = gr * tw;
        let (vl, ml) = lens_for_rows(c_in, c_out, gr, tw)?;
        let (v, m) = (&mut v[..vl], &mut m[..ml]);
        if c_in == 0 {
            m.fill(0.0);
        } else {
            let g = Geom { h, w, tw, nt, ty0, c_in };
            ex.for_chunks(v, 16 * NR * c_in, &|q, dst| input_panel(input, &g, q, dst));
            let v = &*v;
            // The 16 products M_xi = U_xi V_xi in one parallel region.
            let us = wt.packings()?;
            let a = |xi: usize| match us.get(xi) {
                Some(u) => AOp::Packed(u),
                None => AOp::Rows { a: &[], lda: c_in },
            };
            let b = |xi: usize| BOp::Panels { b: v.get(xi * NR * c_in..).unwrap_or(&[]), stride: 16 * NR * c_in };
            gemm_batch(ex, us.len(), c_out, nt, c_in, &a, &b, m, c_out * nt, nt)?;
        }
        let m = &*m;
        ex.for_chunks(out, plane, &|co, dst| {
            let b = bias.and_then(|b| b.get(co)).copied().unwrap_or(0.0);
            let r = res.and_then(|r| r.get(co * plane..(co + 1) * plane));
            output_transform(m, co * nt, c_out * nt, h, w, ty0, gr, tw, b, r, relu, dst);
        });
        ty0 += gr;
    }
    Ok(())
}

/// The input's geometry for the input transform: `nt` tiles from tile row
/// `ty0`.
struct Geom {
    h: usize,
    w: usize,
    tw: usize,
    nt: usize,
    ty0: usize,
    c_in: usize,
}

/// Lanes: the 16 tiles of one panel.
type L = [f32; NR];

/// `B^T x` for four lanes of 4-vectors: `x0 - x2, x1 + x2, x2 - x1, x1 - x3`.
#[inline(always)]
fn b_t([x0, x1, x2, x3]: [&L; 4]) -> [L; 4] {
    let mut o = [[0.0f32; NR]; 4];
    for l in 0..NR {
        let (a, b, e, f) = (x0[l], x1[l], x2[l], x3[l]);
        o[0][l] = a - e;
        o[1][l] = b + e;
        o[2][l] = e - b;
        o[3][l] = b - f;
    }
    o
}

/// `A^T x` for four lanes of 4-vectors: `x0 + x1 + x2, x1 - x2 - x3`.
#[inline(always)]
fn a_t([x0, x1, x2, x3]: [&L; 4]) -> [L; 2] {
    let mut o = [[0.0f32; NR]; 2];
    for l in 0..NR {
        o[0][l] = x0[l] + x1[l] + x2[l];
        o[1][l] = x1[l] - x2[l] - x3[l];
    }
    o
}

/// `V` for tile panel `q` (tiles `16q .. 16q+16`; lanes past the last
/// tile zero) of every input channel into `dst` `[16 xi][c_in][16]`.
fn input_panel(input: &[f32], g: &Geom, q: usize, dst: &mut [f32]) {
    let plane = g.h * g.w;
    // Top-left input pixel of each lane's 4x4 tile (-1: the padding).
    let mut y0 = [0isize; NR];
    let mut x0 = [0isize; NR];
    let mut live = 0;
    for l in 0..NR {
        let t = q * NR + l;
        if t < g.nt {
            y0[l] = 2 * (g.ty0 + t / g.tw) as isize - 1;
            x0[l] = 2 * (t % g.tw) as isize - 1;
            live = l + 1;
        }
    }
    // d[r][c][l]: row r, column c of lane l's tile (0 outside). Zeroed
    // once: every channel rewrites all live lanes; lanes past the last
    // tile stay 0.
    let mut d = [[[0.0f32; NR]; 4]; 4];
    for ci in 0..g.c_in {
        let Some(src) = input.get(ci * plane..(ci + 1) * plane) else {
            continue;
        };
        // Lanes in runs of one tile row each (one run when the tile rows
        // are multiples of 16 tiles wide).
        let mut l0 = 0;
        while l0 < live {
            let mut l1 = l0 + 1;
            while l1 < live && y0[l1] == y0[l0] {
                l1 += 1;
            }
            let n = l1 - l0;
            for (r, dr) in d.iter_mut().enumerate() {
                let y = y0[l0] + r as isize;
                if y < 0 || y as usize >= g.h {
                    for dc in dr.iter_mut() {
                        dc[l0..l1].fill(0.0);
                    }
                    continue;
                }
                let row = src.get(y as usize * g.w..(y as usize + 1) * g.w).unwrap_or(&[]);
                // The run's input columns x0[l0] .. x0[l0] + 2n + 2, zero
                // outside the row; lane l reads column 2(l - l0) + c.
                let xs = x0[l0];
                let window = usize::try_from(xs).ok().and_then(|x| row.get(x..x + 2 * NR + 2));
                let mut buf = [0.0f32; 2 * NR + 2];
                let cols: &[f32; 2 * NR + 2] = match window.and_then(|w| <&[f32; 2 * NR + 2]>::try_from(w).ok()) {
                    // Inside the row (the common case): read in place.
                    Some(win) => win,
                    None => {
                        // At the image's left or right edge: the part
                        // inside the row, zeros around it.
                        let lo = (-xs).max(0) as usize;
                        let hi = ((g.w as isize - xs).max(0) as usize).min(2 * n + 2);
                        if lo < hi {
                            let s0 = (xs + lo as isize) as usize;
                            if let Some(part) = row.get(s0..s0 + (hi - lo)) {
                                buf[lo..hi].copy_from_slice(part);
                            }
                        }
                        &buf
                    }
                };
                // Even and odd columns, then shifted by one for c = 2, 3.
                let (mut ev, mut od) = ([0.0f32; NR + 1], [0.0f32; NR + 1]);
                for ((e, o), pair) in ev.iter_mut().zip(od.iter_mut()).zip(cols.chunks_exact(2)) {
                    *e = pair[0];
                    *o = pair[1];
                }
                if n == NR {
                    // Fixed-size moves (the common case).
                    dr[0].copy_from_slice(&ev[..NR]);
                    dr[1].copy_from_slice(&od[..NR]);
                    dr[2].copy_from_slice(&ev[1..]);
                    dr[3].copy_from_slice(&od[1..]);
                } else {
                    dr[0][l0..l1].copy_from_slice(&ev[..n]);
                    dr[1][l0..l1].copy_from_slice(&od[..n]);
                    dr[2][l0..l1].copy_from_slice(&ev[1..=n]);
                    dr[3][l0..l1].copy_from_slice(&od[1..=n]);
                }
            }
            l0 = l1;
        }
        // B^T d, per column c: t[i][c] = (B^T applied to column c)[i].
        let mut t = [[[0.0f32; NR]; 4]; 4];
        for c in 0..4 {
            let col = b_t([&d[0][c], &d[1][c], &d[2][c], &d[3][c]]);
            for (ti, v) in t.iter_mut().zip(col) {
                ti[c] = v;
            }
        }
        // (B^T d) B: the same along each row; xi = 4i + j.
        for (i, ti) in t.iter().enumerate() {
            let o = b_t([&ti[0], &ti[1], &ti[2], &ti[3]]);
            for (j, oj) in o.iter().enumerate() {
                let at = ((4 * i + j) * g.c_in + ci) * NR;
                if let Some(dd) = dst.get_mut(at..at + NR) {
                    dd.copy_from_slice(oj);
                }
            }
        }
    }
}

/// Tile rows `ty0 .. ty0 + th` of one output plane `dst` `[h, w]` from
/// their products, `m[off + xi * step + t]` for the group's tile `t`:
/// `relu?(A^T M A + bias + residual)`, tiles 16 at a time.
#[allow(clippy::too_many_arguments)]
fn output_transform(
    m: &[f32],
    off: usize,
    step: usize,
    h: usize,
    w: usize,
    ty0: usize,
    th: usize,
    tw: usize,
    bias: f32,
    res: Option<&[f32]>,
    relu: bool,
    dst: &mut [f32],
) {
    for ty in 0..th {
        let mut tx0 = 0;
        while tx0 < tw {
            let n = NR.min(tw - tx0);
            let t0 = ty * tw + tx0;
            let mut mm = [[0.0f32; NR]; 16];
            for (xi, row) in mm.iter_mut().enumerate() {
                let at = off + xi * step + t0;
                if let Some(s) = m.get(at..at + n) {
                    row[..n].copy_from_slice(s);
                }
            }
            // A^T M, per column j: s[a][j] = (A^T applied to column j)[a].
            let mut s = [[[0.0f32; NR]; 4]; 2];
            for j in 0..4 {
                let col = a_t([&mm[j], &mm[4 + j], &mm[8 + j], &mm[12 + j]]);
                for (sa, v) in s.iter_mut().zip(col) {
                    sa[j] = v;
                }
            }
            // (A^T M) A along each row.
            let y = s.map(|sa| a_t([&sa[0], &sa[1], &sa[2], &sa[3]]));
            for (a, ya) in y.iter().enumerate() {
                let oy = 2 * (ty0 + ty) + a;
                if oy >= h {
                    continue;
                }
                // Interleave the tiles' two columns into the output row.
                let mut row = [0.0f32; 2 * NR];
                for ((pair, &e), &o) in row.chunks_exact_mut(2).zip(&ya[0]).zip(&ya[1]) {
                    pair[0] = e;
                    pair[1] = o;
                }
                let x0 = 2 * tx0;
                let len = (2 * n).min(w - x0);
                let at = oy * w + x0;
                let Some(d) = dst.get_mut(at..at + len) else {
                    continue;
                };
                for (o, &v) in d.iter_mut().zip(&row) {
                    *o = v + bias;
                }
                if let Some(r) = res.and_then(|r| r.get(at..at + len)) {
                    for (o, &v) in d.iter_mut().zip(r) {
                        *o += v;
                    }
                }
                if relu {
                    // As the GEMM tiles: NaN passes, -0.0 stays.
                    for o in d.iter_mut() {
                        if *o < 0.0 {
                            *o = 0.0;
                        }
                    }
                }
            }
            tx0 += n;
        }
    }
}
