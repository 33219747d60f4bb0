//! std layer over `engine-core` and the `gaze-detr` command-line tool:
//! frame decoding, files, threads, pictures and the evaluation protocol.
//!
//! * [`detect`]: frames in, COCO results JSON, pictures ([`visual`]) out;
//!   [`runner`] runs frames on N threads, one workspace each.
//! * [`eval`]: the paper's protocol (mAP50 with COCO 101-point
//!   interpolation, P/R/F1, area and attribute breakdowns) over [`coco`]
//!   files; [`pr_curve`] holds its operating points, [`plot`] draws them.
//! * [`dump`]: every stage of a frame into a safetensors file.
//! * [`info`]: what a weight file holds.
//! * [`bench`](mod@bench): latency per frame and per stage; [`threads`]: CPU feature
//!   detection and the thread pool behind `--threads` within a frame.
//! * [`watch`]: the warning mode: a frame stream ([`frame_source`]) through
//!   the engine and the tracker, alarm events; [`alarm_eval`] scores it on
//!   annotated sequences ([`synth_sequences`] makes some).
//! * [`priority_targets`]: the paper's three priority-supervision schemes
//!   as training targets; [`simulated_observers`] makes simulated fixations
//!   to exercise the gaze schemes.
//! * [`cli`]: the argument parsing behind `src/bin/gaze-detr.rs`.

// Every message goes through `out` (a closed stdout must not panic).
#![deny(clippy::print_stdout, clippy::print_stderr)]

pub mod alarm_eval;
pub mod bench;
pub mod cli;
pub mod coco;
pub mod cpu_caches;
pub mod detect;
pub mod draw;
pub mod dump;
pub mod error;
pub mod eval;
pub mod frame_source;
pub mod frames;
pub mod info;
pub mod json;
pub mod model_file;
pub mod out;
pub mod plot;
pub mod pr_curve;
pub mod priority_targets;
pub mod progress;
pub mod runner;
pub mod safetensors_header;
pub mod simulated_observers;
pub mod synth_sequences;
pub mod threads;
pub mod visual;
pub mod watch;
pub mod writable;

pub use error::{Error, Result};
