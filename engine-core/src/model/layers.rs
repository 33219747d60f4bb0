//! Weight-holding building blocks (convolution, linear, norm, MLP) and their
//! loading from the tensor store under the format's names.

use crate::mem::Buf;

use super::fit;
use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::kernels::{
    conv3x3_winograd, gemm, norm, winograd_scratch_lens, AOp, BOp, Epilogue, Exec, PackedA, PackedB, Patches, Path,
    Winograd3x3,
};

/// Floats (4 MiB) of Winograd scratch planned for the convolutions that
/// have Winograd filters (see [`Conv::forward_ws`]): their tile rows run
/// in groups that fit, so the image size does not grow it.
pub(crate) const WINOGRAD_SCRATCH_FLOATS: usize = 1 << 20;

/// A 2-D convolution with bias (BN already folded in by the converter).
/// The weight is packed at load as the GEMM's `A` operand; the patch
/// matrix is packed straight from the input into the GEMM's panels.
#[derive(Debug)]
pub(crate) struct Conv<'a> {
    /// [c_out, c_in * k * k] (OIHW), packed.
    pub w: PackedA<'a>,
    /// [c_out].
    pub b: Buf<'a, f32>,
    pub c_in: usize,
    pub c_out: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    /// Winograd F(2x2, 3x3) filters (3x3 stride-1 pad-1 convolutions with
    /// `format::packed::WINOGRAD_C_IN` input channels, f32 weights), used
    /// by [`Conv::forward_ws`] on the fast paths.
    pub wino: Option<Winograd3x3<'a>>,
}

impl<'a> Conv<'a> {
    /// The next two tensors of the table: weight [c_out, c_in, k, k] (its
    /// sizes are the convolution's) and bias [c_out] (packed, or borrowed
    /// from a prepacked file).
    pub(crate) fn load(st: &mut TensorStore<'_, 'a>, stride: usize, pad: usize) -> Result<Self, LoadError> {
        let p = st.conv(stride, pad)?;
        Ok(Self { w: p.w, b: p.b, c_in: p.c_in, c_out: p.c_out, k: p.k, stride, pad, wino: p.wino })
    }

    /// Output side for an input side (torch's floor rule).
    pub(crate) fn out_side(&self, n: usize) -> usize {
        (n + 2 * self.pad).saturating_sub(self.k) / self.stride + 1
    }

    /// `out` = relu?(conv(input) + residual). input [c_in, h, w], out and
    /// residual [c_out, h', w']. Always the direct convolution (see
    /// [`forward_ws`](Self::forward_ws)).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        input: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        relu: bool,
        residual: Option<&[f32]>,
    ) -> Result<(usize, usize), InferError> {
        self.forward_ws(ex, input, h, w, out, relu, residual, &mut [])
    }

    /// [`forward`](Self::forward), through the Winograd filters where the
    /// convolution has them and the path is not `Reference` (the direct
    /// convolution stays the oracle), with `scratch` for the transformed
    /// input and the products ([`WINOGRAD_SCRATCH_FLOATS`] planned; tile
    /// rows run in groups that fit; an image too wide for even one tile
    /// row in `scratch`, or no scratch, runs the direct convolution).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_ws(
        &self,
        ex: &Exec<'_>,
        input: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        relu: bool,
        residual: Option<&[f32]>,
        scratch: &mut [f32],
    ) -> Result<(usize, usize), InferError> {
        let (oh, ow) = (self.out_side(h), self.out_side(w));
        let npix = oh * ow;
        let input = fit!(input, ..self.c_in * h * w)?;
        let out = fit!(mut out, ..self.c_out * npix)?;
        let mut epi = Epilogue::rows(&self.b).relu(relu);
        if let Some(r) = residual {
            epi = epi.residual(fit!(r, ..self.c_out * npix)?, npix);
        }
        if let (Some(wt), false) = (&self.wino, ex.path() == Path::Reference) {
            let (vl, ml) = winograd_scratch_lens(self.c_in, self.c_out, h, w, scratch.len())?;
            if vl + ml <= scratch.len() {
                let (v, m) = scratch.split_at_mut(vl);
                let m = fit!(mut m, ..ml)?;
                conv3x3_winograd(ex, wt, input, h, w, out, epi, v, m)?;
                return Ok((oh, ow));
            }
        }
        let kdim = self.c_in * self.k * self.k;
        let b = if self.k == 1 && self.stride == 1 && self.pad == 0 {
            // The input already is the [c_in, h*w] patch matrix.
            BOp::Kn { b: input, ldb: npix }
        } else {
            BOp::Patches(Patches {
                input,
                c_in: self.c_in,
                h,
                w,
                kh: self.k,
                kw: self.k,
                stride: self.stride,
                pad: self.pad,
                h_out: oh,
                w_out: ow,
            })
        };
        gemm(ex, self.c_out, npix, kdim, AOp::Packed(&self.w), b, out, npix, epi)?;
        Ok((oh, ow))
    }
}

/// A linear layer y = x W^T + b, W [out, in] (PyTorch layout), packed at
/// load as the GEMM's `B` operand.
#[derive(Debug)]
pub(crate) struct Linear<'a> {
    pub w: PackedB<'a>,
    pub b: Buf<'a, f32>,
    pub inp: usize,
    pub out: usize,
}

impl<'a> Linear<'a> {
    /// The next two tensors of the table: weight [out, in] and bias [out]
    /// (or, where the table stacks layers over the same input, all of the
    /// stack's: their outputs side by side).
    pub(crate) fn load(st: &mut TensorStore<'_, 'a>) -> Result<Self, LoadError> {
        Ok(Self::of(st.linear()?))
    }

    pub(crate) fn of(p: super::weights::LinearParts<'a>) -> Self {
        Self { w: p.w, b: p.b, inp: p.inp, out: p.out }
    }

    /// y[rows, out] = x[rows, in] W^T + b.
    pub(crate) fn forward(&self, ex: &Exec<'_>, x: &[f32], rows: usize, y: &mut [f32]) -> Result<(), InferError> {
        self.forward_with(ex, x, rows, y, false, None)
    }

    /// y = relu?(x W^T + b + residual), residual [rows, out].
    pub(crate) fn forward_with(
        &self,
        ex: &Exec<'_>,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        relu: bool,
        residual: Option<&[f32]>,
    ) -> Result<(), InferError> {
        let x = fit!(x, ..rows * self.inp)?;
        let y = fit!(mut y, ..rows * self.out)?;
        let mut epi = Epilogue::cols(&self.b).relu(relu);
        if let Some(r) = residual {
            epi = epi.residual(fit!(r, ..rows * self.out)?, self.out);
        }
        gemm(ex, rows, self.out, self.inp, AOp::Rows { a: x, lda: self.inp }, BOp::Packed(&self.w), y, self.out, epi)?;
        Ok(())
    }
}

/// LayerNorm / GroupNorm affine parameters.
#[derive(Debug)]
pub(crate) struct Norm<'a> {
    pub g: Buf<'a, f32>,
    pub b: Buf<'a, f32>,
}

/// PyTorch LayerNorm / GroupNorm default epsilon.
pub(crate) const NORM_EPS: f32 = 1e-5;

/// Rows per parallel task of a LayerNorm.
const LN_ROWS: usize = 64;

impl<'a> Norm<'a> {
    /// The next two tensors of the table: weight [d] and bias [d].
    pub(crate) fn load(st: &mut TensorStore<'_, 'a>) -> Result<Self, LoadError> {
        let g = st.next()?;
        let [d] = g.dims()?;
        let b = st.next_shaped(&[d])?;
        Ok(Self { g: g.data, b: b.data })
    }

    /// LayerNorm over the last dimension of x [rows, d], in place (rows
    /// split over threads; each row's arithmetic is the same either way).
    pub(crate) fn layer_norm(&self, ex: &Exec<'_>, x: &mut [f32], rows: usize) -> Result<(), InferError> {
        let d = self.g.len();
        let x = fit!(mut x, ..rows * d)?;
        if d == 0 {
            return Ok(());
        }
        ex.try_for_chunks(x, LN_ROWS * d, &|_, part| {
            norm::layer_norm_rows(part, part.len() / d, d, &self.g, &self.b, NORM_EPS)
        })?;
        Ok(())
    }

    /// y = LayerNorm(x), both [rows, d] (rows split over threads).
    pub(crate) fn layer_norm_into(
        &self,
        ex: &Exec<'_>,
        x: &[f32],
        y: &mut [f32],
        rows: usize,
    ) -> Result<(), InferError> {
        let d = self.g.len();
        let x = fit!(x, ..rows * d)?;
        let y = fit!(mut y, ..rows * d)?;
        if d == 0 {
            return Ok(());
        }
        ex.try_for_chunks(y, LN_ROWS * d, &|i, part| {
            let r0 = i * LN_ROWS * d;
            let src = x.get(r0..r0 + part.len()).unwrap_or(&[]);
            norm::layer_norm_rows_into(src, part, part.len() / d, d, &self.g, &self.b, NORM_EPS)
        })?;
        Ok(())
    }

    /// GroupNorm of x [c, hw] in place, one task per group (a group's
    /// arithmetic is the same whichever thread runs it).
    pub(crate) fn group_norm(&self, ex: &Exec<'_>, x: &mut [f32], hw: usize, groups: usize) -> Result<(), InferError> {
        let c = self.g.len();
        let x = fit!(mut x, ..c * hw)?;
        if groups == 0 || !c.is_multiple_of(groups) || hw == 0 {
            // The kernel names what is wrong (or, for hw = 0, does nothing).
            norm::group_norm(x, c, hw, groups, &self.g, &self.b, NORM_EPS)?;
            return Ok(());
        }
        let cpg = c / groups;
        // Task i normalizes group i with its channels' affine parameters
        // (a short gamma or beta is the kernel's own length error).
        ex.try_for_chunks(x, cpg * hw, &|i, part| {
            let (g, b) = (self.g.get(i * cpg..).unwrap_or(&[]), self.b.get(i * cpg..).unwrap_or(&[]));
            norm::group_norm(part, cpg, hw, 1, g.get(..cpg).unwrap_or(g), b.get(..cpg).unwrap_or(b), NORM_EPS)
        })?;
        Ok(())
    }
}

/// DINO's MLP: linears with ReLU between them (not after the last).
#[derive(Debug)]
pub(crate) struct Mlp<'a> {
    pub layers: heapless::Vec<Linear<'a>, MLP_LAYERS>,
}

/// Most layers of a DINO MLP (the box heads have 3).
pub(crate) const MLP_LAYERS: usize = 3;

impl<'a> Mlp<'a> {
    /// The next `n` linear layers of the table, each reading the one
    /// before's output.
    pub(crate) fn load(st: &mut TensorStore<'_, 'a>, n: usize) -> Result<Self, LoadError> {
        let mut layers: heapless::Vec<Linear, MLP_LAYERS> = heapless::Vec::new();
        for _ in 0..n {
            let l = Linear::load(st)?;
            if let Some(prev) = layers.last() {
                if l.inp != prev.out {
                    return Err(LoadError::Config {
                        what: "an MLP layer's input width differs from the previous layer's output",
                    });
                }
            }
            layers.push(l).map_err(|_| LoadError::Config { what: "an MLP with more than 3 layers" })?;
        }
        Ok(Self { layers })
    }

    /// y[rows, out] = MLP(x[rows, in]), with two ping-pong scratch buffers of
    /// rows * hidden_width floats each (ReLU fused into the hidden layers).
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        x: &[f32],
        rows: usize,
        s1: &mut [f32],
        s2: &mut [f32],
        y: &mut [f32],
    ) -> Result<(), InferError> {
        let n = self.layers.len();
        let mut cur_in_s1 = false;
        for (i, layer) in self.layers.iter().enumerate() {
            let last = i + 1 == n;
            match (i == 0, last) {
                (true, true) => layer.forward(ex, x, rows, y)?,
                (true, false) => {
                    layer.forward_with(ex, x, rows, s1, true, None)?;
                    cur_in_s1 = true;
                }
                (false, _) => {
                    let (src, dst): (&[f32], &mut [f32]) = if cur_in_s1 { (&*s1, &mut *s2) } else { (&*s2, &mut *s1) };
                    if last {
                        layer.forward(ex, src, rows, y)?;
                    } else {
                        layer.forward_with(ex, src, rows, dst, true, None)?;
                        cur_in_s1 = !cur_in_s1;
                    }
                }
            }
        }
        Ok(())
    }
}
