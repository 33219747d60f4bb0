//! Fuzz targets of the Gaze-DETR engine and its loaders.
//!
//! * [`harness`]: what each target does with its input (shared with the
//!   regression replay in `golden-tests/tests/fuzz_regressions.rs`).
//! * [`seeds`]: small valid inputs for the seed corpora
//!   (`examples/gen_seeds.rs` writes them to `fuzz/seeds/`).

pub mod harness;
pub mod seeds;
