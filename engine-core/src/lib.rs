//! Gaze-DETR inference core (`#![no_std]`).
//!
//! The contract this crate implements is `shared/spec/gaze-detr-inference.md`.
//! Kernels (`kernels/`) know nothing of the model; the model graph (`model/`)
//! composes them one stage per file; the weight-file format lives in `format`.
//!
//! Inference allocates nothing. With the default feature `alloc`, loading a
//! plain weight file and [`Workspace::new`] allocate; without it (a firmware
//! without a heap) the crate links no allocator at all and runs on a
//! prepacked file borrowed in place ([`format::packed`]) with a workspace in
//! caller memory ([`Workspace::in_buffer`]).
#![no_std]

#[cfg(feature = "alloc")]
extern crate alloc;
#[cfg(test)]
extern crate std;

pub mod error;
pub mod format;
// The compute kernels, public with the `internals` feature only (the engine's
// own tests, benchmarks and reference oracles; see kernels/mod.rs). A
// firmware uses the model API re-exported below.
#[cfg(feature = "internals")]
pub mod kernels;
#[cfg(not(feature = "internals"))]
mod kernels;
mod mem;
pub mod model;
pub mod tracker;

pub use error::{InferError, LoadError};
pub use kernels::{CpuFeatures, KernelError, KernelMode, Parallel, Path, Sequential, SLOT_FLOATS};
pub use mem::ALIGN;
#[cfg(feature = "test-hooks")]
pub use model::infer_ranked;
pub use model::{
    infer, infer_with, Detection, Frame, GateStats, InferOptions, LoadOptions, Model, Output, Peak, Pixels, Stage,
    StageSink, StageTimer, TemporalError, TemporalPriority, Workspace,
};
pub use tracker::{Observation, Tracker, TrackerConfig};

/// Spec version of the inference contract this crate implements.
pub const SPEC_VERSION: &str = "gaze-detr-inference/1";
