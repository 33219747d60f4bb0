//! Gaze-DETR inference core (`#![no_std]`).
//!
//! The contract this crate implements is `shared/spec/gaze-detr-inference.md`.
//! Kernels (`kernels/`) know nothing of the model; the model graph (`model/`)
//! composes them one stage per file; the weight-file format lives in `format`.
#![no_std]

/// Spec version of the inference contract this crate implements.
pub const SPEC_VERSION: &str = "gaze-detr-inference/1";
