//! f32 compute kernels: row-major, caller-provided outputs, no allocation
//! inside a kernel call (only constructors such as [`PackedB::from_nk`],
//! [`Scratch::new`] and the `*Plan`s allocate, at load/plan time).
//!
//! Every kernel validates its slice lengths against the given dimensions up
//! front, with checked arithmetic, and returns [`KernelError`] instead of
//! panicking. Inputs and outputs must have *exactly* the length the
//! dimensions imply (strided operands: at least what they span); scratch
//! buffers must be *at least* as long as required.
//!
//! * [`exec`]: how kernels run: [`KernelMode`] (`Auto`, `Portable`,
//!   `Reference`), the host-stated [`CpuFeatures`], the [`Parallel`] hook
//!   and per-thread [`Scratch`], bundled as an [`Exec`].
//! * [`packed`]: the packed, blocked, threaded GEMM ([`gemm()`]) with weights
//!   prepacked at load ([`PackedA`], [`PackedB`]), convolutions as GEMM
//!   over an implicit patch matrix ([`Patches`]), bias / residual / ReLU
//!   fused into the store; `micro` holds its microkernels (6 x 32
//!   AVX-512F, 6 x 16 AVX2 + FMA, and portable Rust).
//! * [`sample`]: multi-scale bilinear sampling with a weighted sum (the core
//!   of deformable attention); [`softmax`]: libm-exact and fast-`exp` paths.
//! * [`gemm`](mod@gemm), [`conv`]: the earlier stand-alone scalar/blocked
//!   GEMM and im2col convolution with their naive `*_reference` versions:
//!   the model never runs them; they are the named test oracles the fast
//!   kernels are checked against (tested against PyTorch values).
//!
//! The module is public only with the crate's `internals` feature.
//! * [`attention`](mod@attention): unmasked multi-head attention (the decoder's self-
//!   attention), both products on the packed GEMM, each task's block of
//!   score rows kept in L2 through every head.
//! * [`winograd`]: Winograd F(2x2, 3x3) for 3x3 stride-1 convolutions
//!   (filters transformed at load, products on the packed GEMM; safe
//!   code).
//! * norms, pooling, resize, activations.
//!
//! `unsafe` lives only in `exec` (scratch slots and disjoint output parts
//! shared across threads), `micro`, `packed` and `attention` (tile stores
//! from parallel tasks), `sample`, `softmax` and `f16` (SIMD), each block
//! with its `SAFETY` argument.

// Without `internals` the module is private and the model uses a subset of
// it: the oracles and the benchmarks' entry points are then unused.
#![cfg_attr(not(feature = "internals"), allow(dead_code, unused_imports))]

pub mod activation;
pub mod attention;
pub mod conv;
pub mod exec;
pub(crate) mod f16;
pub mod gemm;
mod micro;
pub mod norm;
mod pack;
pub mod packed;
pub mod pool;
mod prepack;
pub mod resize;
pub mod sample;
pub mod softmax;
pub mod winograd;

pub use activation::{add_inplace, add_into, add_relu_inplace, relu_inplace};
pub use attention::{attention, attention_panels_len, Strided};
pub use conv::{
    conv2d, conv2d_out_dims, conv2d_reference, conv2d_scratch_len, conv2d_scratch_len_for_tile, CONV_TILE_PIXELS,
};
pub use exec::{CpuFeatures, Exec, KernelMode, Parallel, Path, Scratch, Sequential, MAX_SLOTS, SLOT_FLOATS};
pub use gemm::{gemm_nn, gemm_nn_reference, gemm_nt, gemm_nt_reference, linear};
pub(crate) use micro::{MR, NR};
pub use norm::{group_norm, layer_norm_rows, layer_norm_rows_into};
pub use packed::{
    gemm, panels_from_kn, panels_from_nk, panels_len, AOp, BOp, Bias, Epilogue, PackedA, PackedB, Patches,
};
pub use pool::{max_pool2d_3x3_s2_p1, max_pool2d_out_dim};
#[cfg(feature = "alloc")]
pub(crate) use prepack::try_collect;
pub use prepack::StoreView;
pub use resize::resize_bilinear;
#[cfg(feature = "alloc")]
pub use resize::{resize_bilinear_planned, ResizeAxis, ResizePlan};
pub use sample::{sample_sum, Level};
pub use softmax::{exp_fast, sigmoid, sigmoid_inplace, softmax_inplace, softmax_rows, softmax_rows_with, softmax_with};
pub use winograd::{conv3x3_winograd, winograd_scratch_lens, Winograd3x3};

use core::fmt;

/// Why a kernel refused to run. Kernels never panic on bad input; they
/// return one of these before touching the output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelError {
    /// A slice length (or a dimension) does not match what the other
    /// dimensions require. For buffers, `expected` is the required length
    /// (exact for inputs/outputs, a minimum for scratch); for a parameter
    /// constraint (`what` says which), `expected` is the bound it violates.
    Shape { kernel: &'static str, what: &'static str, expected: usize, got: usize },
    /// A size computed from the dimensions does not fit in `usize`.
    Overflow { kernel: &'static str },
    /// The allocator could not give `bytes` (a constructor packing a
    /// plain weight file's operand at load; kernel calls never allocate).
    OutOfMemory { bytes: usize },
}

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            KernelError::Shape { kernel, what, expected, got } => {
                write!(f, "{kernel}: {what}: expected {expected}, got {got}")
            }
            KernelError::Overflow { kernel } => {
                write!(f, "{kernel}: size computation overflows usize")
            }
            KernelError::OutOfMemory { bytes } => write!(f, "out of memory: cannot allocate {bytes} bytes"),
        }
    }
}

impl core::error::Error for KernelError {}

/// `a * b`, or `Overflow` for `kernel`.
#[inline]
pub(crate) fn mul(kernel: &'static str, a: usize, b: usize) -> Result<usize, KernelError> {
    a.checked_mul(b).ok_or(KernelError::Overflow { kernel })
}

/// `a + b`, or `Overflow` for `kernel`.
#[inline]
pub(crate) fn add(kernel: &'static str, a: usize, b: usize) -> Result<usize, KernelError> {
    a.checked_add(b).ok_or(KernelError::Overflow { kernel })
}

/// A buffer that must have exactly `expected` elements.
#[inline]
pub(crate) fn exact(kernel: &'static str, what: &'static str, expected: usize, got: usize) -> Result<(), KernelError> {
    if expected == got {
        Ok(())
    } else {
        Err(KernelError::Shape { kernel, what, expected, got })
    }
}

/// A buffer that must have at least `expected` elements.
#[inline]
pub(crate) fn at_least(
    kernel: &'static str,
    what: &'static str,
    expected: usize,
    got: usize,
) -> Result<(), KernelError> {
    if got >= expected {
        Ok(())
    } else {
        Err(KernelError::Shape { kernel, what, expected, got })
    }
}
