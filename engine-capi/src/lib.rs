//! The C ABI of the Gaze-DETR engine: `libgaze_detr.a` / `libgaze_detr.so`
//! with the header `include/gaze_detr.h` (generated from these sources by
//! cbindgen; the test `header_matches` checks the committed copy).
//!
//! # Contract (repeated in the header)
//!
//! * **Status codes.** Every function that can fail returns a
//!   [`gd_status`]; `GD_OK` is 0. Outputs are written only on success
//!   (except that handle outputs are set to NULL on failure and
//!   `gd_priority_map` reports its grid with `GD_ERR_BUFFER_TOO_SMALL`).
//!   Every pointer is checked for NULL, every handle for its type tag,
//!   every size and enumerated value for its range before anything is read.
//! * **Errors as text.** The failing call leaves a message in a
//!   *per-thread* buffer, read with [`gd_last_error`]; successful calls leave
//!   it as it was. No allocation: the text is truncated at
//!   [`GD_ERROR_CAPACITY`] bytes.
//! * **No panic crosses the boundary.** Every entry point runs under
//!   `catch_unwind`; a panic (a bug) becomes `GD_ERR_INTERNAL`.
//! * **Weights.** [`gd_model_open`] reads the weight file from the caller's
//!   memory, which must stay valid and unchanged until [`gd_model_free`]
//!   (a later version borrows the weights in place instead of copying them).
//! * **Workspace.** [`gd_workspace_init`] places the workspace, its handle
//!   included, in caller memory and allocates nothing; that memory belongs
//!   to the workspace until [`gd_workspace_release`]. One thread at a time
//!   per workspace; a model and a pool may be shared by threads.
//! * **Results.** What [`gd_infer`] produced is read from the workspace
//!   (`gd_detection_*`, `gd_priority_map`, `gd_peaks_copy`, `gd_gate_stats`) and
//!   stays valid until the next `gd_infer` on it or its release.

#![allow(non_camel_case_types)] // C names: gd_model, gd_status, ...

mod entry;
mod error;
mod infer;
mod model;
mod pool;
mod results;
mod version;
mod workspace;

pub use error::{gd_last_error, gd_status, gd_status_str, GD_ERROR_CAPACITY};
pub use infer::{
    gd_frame, gd_infer, gd_infer_options, gd_infer_options_default, GD_CPU_AVX2_FMA_F16C, GD_CPU_AVX512F, GD_CPU_HOST,
    GD_CPU_STATED, GD_KERNELS_AUTO, GD_KERNELS_AVX2, GD_KERNELS_PORTABLE, GD_KERNELS_REFERENCE, GD_PIXELS_GRAY16,
    GD_PIXELS_GRAY8, GD_PIXELS_RGB8,
};
pub use model::{gd_load_options, gd_model, gd_model_free, gd_model_info, gd_model_open, gd_model_query};
pub use pool::{gd_pool, gd_pool_free, gd_pool_new, gd_pool_threads};
pub use results::{
    gd_detection, gd_detection_count, gd_detection_get, gd_detections_copy, gd_gate, gd_gate_stats, gd_peak,
    gd_peaks_copy, gd_priority_map,
};
pub use version::{gd_abi_version, gd_spec_version, gd_version, GD_ABI_VERSION};
pub use workspace::{gd_workspace, gd_workspace_bytes, gd_workspace_init, gd_workspace_release, GD_MAX_THREADS};
