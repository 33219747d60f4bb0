//! Golden fixtures for the Gaze-DETR engine.
//!
//! - [`weightgen`]: the deterministic weight generator that regenerates the
//!   full-size fixtures' weights from `weights.manifest.json` (bit-exact twin
//!   of `reference/weightgen.py`).
//! - [`fixtures`]: the on-disk layout under `data/` and loaders for
//!   `config.json`, `expected.<frame>.safetensors` and
//!   `tolerances.<frame>.json`.
//! - [`compare`]: tolerance comparisons (spec section 7): per-tensor
//!   `atol + rtol * |b|`, exact integer tensors, top-K sets with boundary
//!   margins, and matching of queries / detections before comparing them.
//! - [`stages`]: the stage names of spec section 8 and a plausibility check
//!   of a fixture's stage set and shapes.

pub mod compare;
pub mod engine_check;
pub mod error;
pub mod fixtures;
pub mod stages;
pub mod weightgen;

pub use error::{Error, Result};
