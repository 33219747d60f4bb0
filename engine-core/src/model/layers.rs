//! Weight-holding building blocks (convolution, linear, norm, MLP) and their
//! loading from the tensor store under the format's names.

use alloc::format;
use alloc::vec::Vec;

use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::kernels::{activation, conv, gemm, norm};

/// A 2-D convolution with bias (BN already folded in by the converter).
#[derive(Debug)]
pub(crate) struct Conv {
    /// [c_out, c_in, k, k] (OIHW).
    pub w: Vec<f32>,
    /// [c_out].
    pub b: Vec<f32>,
    pub c_in: usize,
    pub c_out: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Conv {
    pub(crate) fn load(
        st: &mut TensorStore,
        prefix: &str,
        c_out: usize,
        c_in: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Result<Self, LoadError> {
        let w = st.take(&format!("{prefix}.weight"), &[c_out, c_in, k, k])?;
        let b = st.take(&format!("{prefix}.bias"), &[c_out])?;
        Ok(Self { w, b, c_in, c_out, k, stride, pad })
    }

    /// Output side for an input side (torch's floor rule).
    pub(crate) fn out_side(&self, n: usize) -> usize {
        (n + 2 * self.pad).saturating_sub(self.k) / self.stride + 1
    }

    /// Scratch floats this convolution needs for an (h, w) input.
    pub(crate) fn scratch_len(&self, h: usize, w: usize) -> usize {
        conv::conv2d_scratch_len(self.c_in, self.k, self.k, self.out_side(h), self.out_side(w))
    }

    /// `out` = conv(input) (+ ReLU). input [c_in, h, w], out [c_out, h', w'].
    pub(crate) fn forward(
        &self,
        input: &[f32],
        h: usize,
        w: usize,
        scratch: &mut [f32],
        out: &mut [f32],
        relu: bool,
    ) -> Result<(usize, usize), InferError> {
        let (oh, ow) = (self.out_side(h), self.out_side(w));
        let input = input.get(..self.c_in * h * w).ok_or(InferError::WorkspaceMismatch)?;
        let out = out.get_mut(..self.c_out * oh * ow).ok_or(InferError::WorkspaceMismatch)?;
        conv::conv2d(
            input,
            self.c_in,
            h,
            w,
            &self.w,
            Some(&self.b),
            self.c_out,
            self.k,
            self.k,
            self.stride,
            self.pad,
            scratch,
            out,
        )?;
        if relu {
            activation::relu_inplace(out);
        }
        Ok((oh, ow))
    }
}

/// A linear layer y = x W^T + b, W [out, in] (PyTorch layout).
#[derive(Debug)]
pub(crate) struct Linear {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub inp: usize,
    pub out: usize,
}

impl Linear {
    pub(crate) fn load(st: &mut TensorStore, prefix: &str, out: usize, inp: usize) -> Result<Self, LoadError> {
        let w = st.take(&format!("{prefix}.weight"), &[out, inp])?;
        let b = st.take(&format!("{prefix}.bias"), &[out])?;
        Ok(Self { w, b, inp, out })
    }

    /// y[rows, out] = x[rows, in] W^T + b.
    pub(crate) fn forward(&self, x: &[f32], rows: usize, y: &mut [f32]) -> Result<(), InferError> {
        let x = x.get(..rows * self.inp).ok_or(InferError::WorkspaceMismatch)?;
        let y = y.get_mut(..rows * self.out).ok_or(InferError::WorkspaceMismatch)?;
        gemm::linear(x, rows, self.inp, &self.w, Some(&self.b), self.out, y)?;
        Ok(())
    }
}

/// LayerNorm / GroupNorm affine parameters.
#[derive(Debug)]
pub(crate) struct Norm {
    pub g: Vec<f32>,
    pub b: Vec<f32>,
}

/// PyTorch LayerNorm / GroupNorm default epsilon.
pub(crate) const NORM_EPS: f32 = 1e-5;

impl Norm {
    pub(crate) fn load(st: &mut TensorStore, prefix: &str, d: usize) -> Result<Self, LoadError> {
        let g = st.take(&format!("{prefix}.weight"), &[d])?;
        let b = st.take(&format!("{prefix}.bias"), &[d])?;
        Ok(Self { g, b })
    }

    /// LayerNorm over the last dimension of x [rows, d], in place.
    pub(crate) fn layer_norm(&self, x: &mut [f32], rows: usize) -> Result<(), InferError> {
        let d = self.g.len();
        let x = x.get_mut(..rows * d).ok_or(InferError::WorkspaceMismatch)?;
        norm::layer_norm_rows(x, rows, d, &self.g, &self.b, NORM_EPS)?;
        Ok(())
    }

    /// GroupNorm of x [c, hw] in place.
    pub(crate) fn group_norm(&self, x: &mut [f32], hw: usize, groups: usize) -> Result<(), InferError> {
        let c = self.g.len();
        let x = x.get_mut(..c * hw).ok_or(InferError::WorkspaceMismatch)?;
        norm::group_norm(x, c, hw, groups, &self.g, &self.b, NORM_EPS)?;
        Ok(())
    }
}

/// DINO's MLP: linears with ReLU between them (not after the last).
#[derive(Debug)]
pub(crate) struct Mlp {
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// dims = [in, hidden..., out].
    pub(crate) fn load(st: &mut TensorStore, prefix: &str, dims: &[usize]) -> Result<Self, LoadError> {
        let mut layers = Vec::new();
        for (j, pair) in dims.windows(2).enumerate() {
            if let [i, o] = *pair {
                layers.push(Linear::load(st, &format!("{prefix}.layers.{j}"), o, i)?);
            }
        }
        Ok(Self { layers })
    }

    /// y[rows, out] = MLP(x[rows, in]), with two ping-pong scratch buffers of
    /// rows * hidden_width floats each.
    pub(crate) fn forward(
        &self,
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
                (true, true) => layer.forward(x, rows, y)?,
                (true, false) => {
                    layer.forward(x, rows, s1)?;
                    cur_in_s1 = true;
                }
                (false, _) => {
                    let (src, dst): (&[f32], &mut [f32]) = if cur_in_s1 { (&*s1, &mut *s2) } else { (&*s2, &mut *s1) };
                    if last {
                        layer.forward(src, rows, y)?;
                    } else {
                        layer.forward(src, rows, dst)?;
                        cur_in_s1 = !cur_in_s1;
                    }
                }
            }
            if !last {
                let buf: &mut [f32] = if cur_in_s1 { s1 } else { s2 };
                activation::relu_inplace(buf.get_mut(..rows * layer.out).ok_or(InferError::WorkspaceMismatch)?);
            }
        }
        Ok(())
    }
}
