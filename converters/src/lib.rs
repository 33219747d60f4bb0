//! Checkpoint readers and the converter to the engine's weight file.
//!
//! * [`pth`]: a hardened reader for PyTorch zip checkpoints.
//! * [`source`]: `.pth` / `.safetensors` state dicts as named raw tensors.
//! * [`convert()`]: derive the [`ModelConfig`](engine_core::format::ModelConfig)
//!   from the shapes, fold frozen BatchNorm (f64), merge DINO's shared-head
//!   aliases, drop training-only tensors, and write the safetensors weight
//!   file described in [`engine_core::format`].
//! * [`validate`]: format-level validation of a converted file.
//! * [`inspect()`]: what a file holds and implies.
//!
//! ```no_run
//! use converters::{convert, ConvertOptions, InputKind};
//! let bytes = std::fs::read("checkpoint.pth")?;
//! let opts = ConvertOptions { nheads: Some(8), ..ConvertOptions::default() };
//! let out = convert(&bytes, InputKind::Pth, &opts)?;
//! std::fs::write("model.gdw.safetensors", &out.bytes)?;
//! println!("{}\n{}", out.config.modules.module_set(), out.report);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod convert;
pub mod error;
pub mod inspect;
pub mod keymap;
pub mod origin;
pub mod pth;
pub mod source;
pub mod validate;

pub use convert::{
    check_state_dict, convert, convert_state_dict, convert_state_dict_to, derive_config, f64_to_f16_bits, prepack,
    read_source, sha256_hex, ConvertOptions, Converted, Dropped, Report, WeightLayout,
};
pub use error::ConvertError;
pub use inspect::{inspect, FileKind, Inspection};
pub use keymap::KeyMap;
pub use source::{InputKind, SourceSelect, StateDict};
pub use validate::{check_converted, ConvertedFile, TensorInfo};
