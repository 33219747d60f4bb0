//! Loading a converted weight file with messages a user can act on.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use engine_core::{LoadOptions, Model};

use crate::error::{Error, Result};

/// A loaded model and what its file says about itself.
#[derive(Debug)]
pub struct LoadedModel {
    /// The engine model.
    pub model: Model,
    /// Where it came from.
    pub path: PathBuf,
    /// Size of the file.
    pub file_bytes: usize,
    /// Number of tensors in the file.
    pub tensors: usize,
    /// Bytes of tensor data (the weights as stored).
    pub weight_bytes: usize,
    /// The safetensors `__metadata__`.
    pub metadata: HashMap<String, String>,
}

/// Read and validate a converted weight file (default load options).
pub fn load_model(path: &Path) -> Result<LoadedModel> {
    load_model_with(path, &LoadOptions::default())
}

/// [`load_model`] with the given load options (`--no-winograd`).
pub fn load_model_with(path: &Path, opts: &LoadOptions) -> Result<LoadedModel> {
    let shown = path.display();
    if path.is_dir() {
        return Err(Error::failed(format!("weights {shown}: is a folder, expected a converted .safetensors file")));
    }
    let bytes = std::fs::read(path).map_err(|e| Error::failed(format!("cannot read weights {shown}: {e}")))?;
    let model = Model::from_bytes_with(&bytes, opts).map_err(|e| {
        let hint = match e {
            engine_core::LoadError::Metadata { .. } | engine_core::LoadError::Safetensors { .. } => {
                " (expected a file written by `gaze-detr-convert convert CHECKPOINT OUT`; a PyTorch \
                 checkpoint or state dict must be converted first)"
            }
            _ => "",
        };
        Error::failed(format!("weights {shown}: not a usable gaze-detr weight file: {e}{hint}"))
    })?;
    let (mut tensors, mut weight_bytes, mut metadata) = (0, 0, HashMap::new());
    if let Ok((_, meta)) = safetensors::SafeTensors::read_metadata(&bytes) {
        let infos = meta.tensors();
        tensors = infos.len();
        weight_bytes = infos.values().map(|t| t.data_offsets.1.saturating_sub(t.data_offsets.0)).sum();
        if let Some(m) = meta.metadata() {
            metadata = m.clone();
        }
    }
    Ok(LoadedModel { model, path: path.to_path_buf(), file_bytes: bytes.len(), tensors, weight_bytes, metadata })
}

/// Human-readable byte count.
pub fn human_bytes(n: usize) -> String {
    let n = n as f64;
    if n >= 1024.0 * 1024.0 * 1024.0 {
        format!("{:.2} GiB", n / (1024.0 * 1024.0 * 1024.0))
    } else if n >= 1024.0 * 1024.0 {
        format!("{:.2} MiB", n / (1024.0 * 1024.0))
    } else if n >= 1024.0 {
        format!("{:.1} KiB", n / 1024.0)
    } else {
        format!("{n} B")
    }
}
