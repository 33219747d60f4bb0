//! Gaze-DETR inference core (`#![no_std]`).
//!
//! The contract this crate implements is `shared/spec/gaze-detr-inference.md`.
//! Kernels (`kernels/`) know nothing of the model; the model graph (`model/`)
//! composes them one stage per file; the weight-file format lives in `format`.
//!
//! Allocation happens only while loading a model and planning its workspace;
//! inference itself allocates nothing.
#![no_std]

extern crate alloc;
#[cfg(test)]
extern crate std;

pub mod error;
pub mod format;
pub mod kernels;
pub mod model;
pub mod tracker;

pub use error::{InferError, LoadError};
pub use tracker::{Observation, Tracker, TrackerConfig};
pub use kernels::{CpuFeatures, KernelMode, Parallel, Sequential};
pub use model::{
    infer, infer_with, Detection, Frame, GateStats, InferOptions, LoadOptions, Model, Output, Peak, Pixels, Stage, StageSink, StageTimer, Workspace,
};

/// Spec version of the inference contract this crate implements.
pub const SPEC_VERSION: &str = "gaze-detr-inference/1";
