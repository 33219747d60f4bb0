//! Checkpoint readers and the converter to the engine's weight file.

pub mod pth;
