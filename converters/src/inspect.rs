//! `inspect`: what a `.pth`, a safetensors state dict or a converted file
//! holds, the configuration it implies and whether it converts / validates.

use std::collections::BTreeMap;
use std::fmt;

use engine_core::format::{self, ModelConfig, META_CONFIG};

use crate::convert::{check_state_dict, is_converted, sha256_hex, ConvertOptions, Dropped};
use crate::error::ConvertError;
use crate::source::{read_pth, read_safetensors, InputKind, StateDict};
use crate::validate::{check_converted, TensorInfo};

/// What kind of file was inspected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileKind {
    /// A PyTorch checkpoint.
    Pth,
    /// A plain safetensors state dict.
    StateDict,
    /// A converted gaze-detr weight file.
    Converted,
}

impl fmt::Display for FileKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Pth => "PyTorch checkpoint (.pth)",
            Self::StateDict => "safetensors state dict",
            Self::Converted => "converted gaze-detr weight file",
        })
    }
}

/// The result of [`inspect`].
#[derive(Debug)]
pub struct Inspection {
    /// File kind.
    pub kind: FileKind,
    /// SHA-256 of the file.
    pub sha256: String,
    /// Every tensor (state dicts: source names after `module.` stripping
    /// and the key map).
    pub tensors: Vec<TensorInfo>,
    /// The configuration: derived from the shapes (state dicts) or stored
    /// in the metadata (converted files).
    pub config: Result<ModelConfig, ConvertError>,
    /// State dicts: whether `convert` succeeds (the conversion run with
    /// its output discarded: every check `convert` makes).
    pub convertible: Option<Result<(), ConvertError>>,
    /// State dicts: tensors `convert` would drop.
    pub dropped: Vec<Dropped>,
    /// Converted files: their metadata.
    pub metadata: BTreeMap<String, String>,
    /// Converted files: the result of the format validation.
    pub validation: Option<Result<(), ConvertError>>,
    /// Converted files: whether the engine loads it (`engine_core::Model::from_bytes`).
    pub engine_load: Option<Result<(), String>>,
    /// Notes (selected key, stripped prefix, assumptions).
    pub notes: Vec<String>,
}

impl Inspection {
    /// The module set (M0..M4) of the configuration, if it is known.
    pub fn module_set(&self) -> Option<&'static str> {
        self.config.as_ref().ok().map(|c| c.modules.module_set())
    }
}

fn infos(sd: &StateDict<'_>) -> Vec<TensorInfo> {
    sd.tensors()
        .iter()
        .map(|t| TensorInfo { name: t.name.clone(), shape: t.shape.clone(), dtype: t.dtype.to_string() })
        .collect()
}

/// Inspects a file held in memory.
pub fn inspect(bytes: &[u8], kind: InputKind, opts: &ConvertOptions) -> Result<Inspection, ConvertError> {
    let sha256 = sha256_hex(bytes);
    let mut sd = match kind {
        InputKind::Pth => read_pth(bytes, &opts.select, &opts.pth_limits)?,
        InputKind::Safetensors => read_safetensors(bytes)?,
    };
    let mut notes = Vec::new();
    if let Some(s) = &sd.selected {
        notes.push(format!("state dict under `{s}`"));
    }
    if !sd.stripped_prefix.is_empty() {
        notes.push(format!("`{}` prefix stripped from every key", sd.stripped_prefix));
    }
    if is_converted(&sd) {
        let metadata: BTreeMap<String, String> = sd.metadata.clone().unwrap_or_default().into_iter().collect();
        let tensors = infos(&sd);
        let (config, validation) = match check_converted(bytes) {
            Ok(f) => (Ok(f.config), Ok(())),
            Err(e) => {
                let cfg = metadata
                    .get(META_CONFIG)
                    .ok_or_else(|| ConvertError::Invalid { reason: format!("no `{META_CONFIG}` metadata") })
                    .and_then(|j| format::parse_config(j).map_err(ConvertError::from));
                (cfg, Err(e))
            }
        };
        let engine_load = Some(engine_core::Model::from_bytes(bytes).map(|_| ()).map_err(|e| e.to_string()));
        return Ok(Inspection {
            kind: FileKind::Converted,
            engine_load,
            sha256,
            tensors,
            config,
            convertible: None,
            dropped: Vec::new(),
            metadata,
            validation: Some(validation),
            notes,
        });
    }
    sd.apply_key_map(&opts.key_map)?;
    if !opts.key_map.is_empty() {
        notes.push(format!("key map applied ({} rules)", opts.key_map.len()));
    }
    if opts.nheads.is_none() {
        notes.push(format!("nheads not derivable from shapes: assumed {} (--nheads)", crate::convert::DEFAULT_NHEADS));
    }
    let tensors = infos(&sd);
    let file_kind = if kind == InputKind::Pth { FileKind::Pth } else { FileKind::StateDict };
    let (config, convertible, dropped) = match crate::convert::derive_config(&sd, opts) {
        Err(e) => (Err(crate::convert::explain_missing(e, &sd)), None, Vec::new()),
        // The key map is applied already.
        Ok(cfg) => {
            match check_state_dict(sd, &ConvertOptions { key_map: crate::keymap::KeyMap::default(), ..opts.clone() }) {
                Ok((_, report)) => (Ok(cfg), Some(Ok(())), report.dropped),
                Err(e) => (Ok(cfg), Some(Err(e)), Vec::new()),
            }
        }
    };
    Ok(Inspection {
        kind: file_kind,
        sha256,
        tensors,
        config,
        convertible,
        dropped,
        metadata: BTreeMap::new(),
        validation: None,
        engine_load: None,
        notes,
    })
}

/// One-paragraph summary of a configuration.
pub fn describe_config(c: &ModelConfig) -> String {
    let mut s = format!(
        "modules {} (priority_head {}, rpfm {}, paqi {})\n",
        c.modules.module_set(),
        c.modules.priority_head,
        c.modules.rpfm,
        c.modules.paqi
    );
    s += &format!(
        "d_model {}, nheads {}, enc_layers {}, dec_layers {}, dim_feedforward {}, levels {}, enc_points {}, dec_points {}\n",
        c.d_model, c.nheads, c.enc_layers, c.dec_layers, c.dim_feedforward, c.num_levels, c.enc_points, c.dec_points
    );
    s += &format!(
        "queries {}, classes {}, backbone width {} blocks {:?} (channels {:?}), shared heads {}\n",
        c.num_queries,
        c.num_classes,
        c.backbone_width,
        c.backbone_blocks,
        c.backbone_channels(),
        c.shared_heads
    );
    s += &format!(
        "input {}x{}, num_select {}, mean {:?}, std {:?}, u16 window {:?}, priority grid {}x{}, gn_groups {}, dtype {:?}",
        c.input_size[0],
        c.input_size[1],
        c.num_select,
        c.mean,
        c.std,
        c.u16_window,
        c.priority_grid[0],
        c.priority_grid[1],
        c.gn_groups,
        c.dtype
    );
    if c.modules.paqi {
        let p = &c.paqi;
        s += &format!(
            "\nPAQI K {} R {} radius {} gate {} (max >= {}, entropy <= {}, ratio >= {})",
            p.k, p.r, p.radius, p.gate, p.gate_max, p.gate_entropy, p.gate_ratio
        );
    }
    s
}

impl fmt::Display for Inspection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "file: {}, sha256 {}", self.kind, self.sha256)?;
        for n in &self.notes {
            writeln!(f, "note: {n}")?;
        }
        let total: usize = self.tensors.iter().map(|t| t.shape.iter().product::<usize>()).sum();
        writeln!(f, "tensors: {} ({} values)", self.tensors.len(), total)?;
        for t in &self.tensors {
            writeln!(f, "  {:<70} {:<5} {:?}", t.name, t.dtype, t.shape)?;
        }
        if !self.metadata.is_empty() {
            writeln!(f, "metadata:")?;
            for (k, v) in &self.metadata {
                writeln!(f, "  {k} = {v}")?;
            }
        }
        match &self.config {
            Ok(c) => {
                writeln!(f, "module set: {}", c.modules.module_set())?;
                writeln!(f, "configuration:")?;
                for line in describe_config(c).lines() {
                    writeln!(f, "  {line}")?;
                }
            }
            Err(e) => writeln!(f, "module set: unknown\nconfiguration: cannot be derived: {e}")?,
        }
        for d in &self.dropped {
            writeln!(f, "would drop `{}`: {}", d.name, d.reason)?;
        }
        match &self.convertible {
            Some(Ok(())) => writeln!(f, "convertible: yes")?,
            Some(Err(e)) => writeln!(f, "convertible: no: {e}")?,
            None => {}
        }
        match &self.validation {
            Some(Ok(())) => {
                writeln!(f, "validation: ok (metadata, configuration, tensor names, shapes, dtypes, finite values)")?
            }
            Some(Err(e)) => writeln!(f, "validation: FAILED: {e}")?,
            None => {}
        }
        match &self.engine_load {
            Some(Ok(())) => writeln!(f, "engine: loads (engine_core::Model::from_bytes)")?,
            Some(Err(e)) => writeln!(f, "engine: does NOT load: {e}")?,
            None => {}
        }
        Ok(())
    }
}
