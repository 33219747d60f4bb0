//! The fixture layout under `golden-tests/data/` and its loaders.
//!
//! ```text
//! data/
//!   frames/<frame>.png
//!   tiny/<case>/config.json, model.pth, model.safetensors,
//!               expected.<frame>.safetensors, tolerances.<frame>.json
//!   full/<case>/config.json, weights.manifest.json,
//!               expected.<frame>.safetensors, tolerances.<frame>.json
//! ```
//!
//! JSON keys this module relies on:
//!
//! - `config.json`: `"modules": {"priority_head": bool, "rpfm": bool, "paqi": bool}`;
//!   the rest of the document is kept as raw JSON ([`CaseConfig::raw`]).
//! - `tolerances.<frame>.json`: `"stages": {"<stage>": {"atol": f, "rtol": f,
//!   "f64_max_abs": f, "f64_max_rel": f}}` (the two `f64_*` keys are
//!   optional, other keys are ignored), `"margins": {"<name>": f}`
//!   (free-form, optional), `"frame": "<file name under data/frames>"`
//!   (optional) and `"omitted": ["<stage>", ...]` (stages deliberately not
//!   stored, optional).
//!   JSON has no infinities: write finite numbers only (Python:
//!   `json.dump(..., allow_nan=False)`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use serde_json::Value;

use crate::error::{read_file, read_text, Error, Result};

/// `golden-tests/data` (from `CARGO_MANIFEST_DIR`, so it works from any
/// working directory).
pub fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data")
}

/// `data/frames`.
pub fn frames_dir() -> PathBuf {
    data_dir().join("frames")
}

/// The two fixture suites.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Suite {
    /// Small random models, weights shipped (`model.safetensors`, `model.pth`).
    Tiny,
    /// Full-size models, weights regenerated from `weights.manifest.json`.
    Full,
}

impl Suite {
    /// Directory name under `data/`.
    pub fn dir_name(self) -> &'static str {
        match self {
            Suite::Tiny => "tiny",
            Suite::Full => "full",
        }
    }

    /// `data/<suite>`.
    pub fn dir(self) -> PathBuf {
        data_dir().join(self.dir_name())
    }
}

/// One fixture case directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Case {
    /// Which suite it belongs to.
    pub suite: Suite,
    /// Directory name.
    pub name: String,
    /// Full path of the directory.
    pub dir: PathBuf,
}

/// The case directories of `suite`, sorted by name; empty when the suite
/// directory does not exist.
pub fn list_cases(suite: Suite) -> Result<Vec<Case>> {
    list_cases_in(suite, &suite.dir())
}

/// Like [`list_cases`] but under an explicit directory.
pub fn list_cases_in(suite: Suite, dir: &Path) -> Result<Vec<Case>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut cases = Vec::new();
    for entry in read_dir(dir)? {
        if entry.path.is_dir() {
            cases.push(Case { suite, name: entry.name, dir: entry.path });
        }
    }
    cases.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(cases)
}

struct DirEntry {
    name: String,
    path: PathBuf,
}

/// Directory entries with UTF-8 names (others are skipped), unsorted.
fn read_dir(dir: &Path) -> Result<Vec<DirEntry>> {
    let io = |source| Error::Io { path: dir.to_path_buf(), source };
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let entry = entry.map_err(io)?;
        if let Ok(name) = entry.file_name().into_string() {
            out.push(DirEntry { name, path: entry.path() });
        }
    }
    Ok(out)
}

impl Case {
    /// `<case>/config.json`.
    pub fn config_path(&self) -> PathBuf {
        self.dir.join("config.json")
    }

    /// Loads `config.json`.
    pub fn config(&self) -> Result<CaseConfig> {
        CaseConfig::load(&self.config_path())
    }

    /// `<case>/model.safetensors` (tiny cases).
    pub fn model_safetensors_path(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }

    /// `<case>/model.pth` (tiny cases).
    pub fn model_pth_path(&self) -> PathBuf {
        self.dir.join("model.pth")
    }

    /// The weights manifest of a full case: `<case>/weights.manifest.json`,
    /// or, when the case has none, a suite-wide `full/weights.manifest.json`.
    pub fn manifest_path(&self) -> PathBuf {
        let own = self.dir.join("weights.manifest.json");
        match self.dir.parent() {
            Some(parent) if !own.exists() => parent.join("weights.manifest.json"),
            _ => own,
        }
    }

    /// Frame names `<frame>` of the `expected.<frame>.safetensors` files, sorted.
    pub fn frames(&self) -> Result<Vec<String>> {
        let mut frames: Vec<String> = read_dir(&self.dir)?
            .into_iter()
            .filter_map(|e| {
                e.name
                    .strip_prefix("expected.")
                    .and_then(|rest| rest.strip_suffix(".safetensors"))
                    .filter(|frame| !frame.is_empty())
                    .map(str::to_string)
            })
            .collect();
        frames.sort();
        Ok(frames)
    }

    /// `<case>/expected.<frame>.safetensors`.
    pub fn expected_path(&self, frame: &str) -> PathBuf {
        self.dir.join(format!("expected.{frame}.safetensors"))
    }

    /// `<case>/tolerances.<frame>.json`.
    pub fn tolerances_path(&self, frame: &str) -> PathBuf {
        self.dir.join(format!("tolerances.{frame}.json"))
    }

    /// The PNG of frame `<frame>` under `data/frames/`: the file named by
    /// `tolerances.frame` when given, else `<frame>.png`, else the only
    /// `<frame>_*.png` (e.g. `thermal8` -> `thermal8_640x480.png`).
    pub fn frame_png_path(frame: &str, tolerances: Option<&Tolerances>) -> Result<PathBuf> {
        let dir = frames_dir();
        if let Some(file) = tolerances.and_then(|t| t.frame.as_deref()) {
            return Ok(dir.join(file));
        }
        let exact = dir.join(format!("{frame}.png"));
        if exact.is_file() || !dir.is_dir() {
            return Ok(exact);
        }
        let prefix = format!("{frame}_");
        let mut hits: Vec<PathBuf> = read_dir(&dir)?
            .into_iter()
            .filter(|e| e.name.starts_with(&prefix) && e.name.ends_with(".png"))
            .map(|e| e.path)
            .collect();
        match hits.len() {
            1 => Ok(hits.remove(0)),
            0 => Ok(exact),
            _ => Err(Error::invalid(format!("frame `{frame}`: several candidate PNGs under {}", dir.display()))),
        }
    }
}

/// Which optional Gaze-DETR modules a case's model has (spec sections 2-4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Modules {
    /// Priority head (`priority_head.*`).
    pub priority_head: bool,
    /// RPFM (`rpfm.gamma`).
    pub rpfm: bool,
    /// PAQI (`paqi.anchor_embed.weight`).
    pub paqi: bool,
}

impl Modules {
    /// The modules whose weights appear among `names` (the engine's rule:
    /// a module is enabled exactly when its weights are present).
    pub fn from_weight_names<'a>(names: impl IntoIterator<Item = &'a str>) -> Modules {
        let mut m = Modules::default();
        for n in names {
            m.priority_head |= n.starts_with("priority_head.");
            m.rpfm |= n == "rpfm.gamma";
            m.paqi |= n == "paqi.anchor_embed.weight";
        }
        m
    }
}

/// A parsed `config.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseConfig {
    /// `"modules"`.
    pub modules: Modules,
    /// The whole document.
    pub raw: Value,
}

impl CaseConfig {
    /// Reads and parses a `config.json`.
    pub fn load(path: &Path) -> Result<CaseConfig> {
        CaseConfig::from_json(&read_text(path)?, &path.display().to_string())
    }

    /// Parses a `config.json` document; `what` names it in errors.
    pub fn from_json(text: &str, what: &str) -> Result<CaseConfig> {
        let raw: Value = serde_json::from_str(text).map_err(|source| Error::Json { what: what.to_string(), source })?;
        let modules = raw.get("modules").ok_or_else(|| Error::invalid(format!("{what}: missing key `modules`")))?;
        let flag = |key: &str| {
            modules
                .get(key)
                .and_then(Value::as_bool)
                .ok_or_else(|| Error::invalid(format!("{what}: `modules.{key}` is not a bool")))
        };
        let modules = Modules { priority_head: flag("priority_head")?, rpfm: flag("rpfm")?, paqi: flag("paqi")? };
        Ok(CaseConfig { modules, raw })
    }
}

/// Element data of a loaded tensor.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorData {
    /// F32 tensor.
    F32(Vec<f32>),
    /// I64 tensor.
    I64(Vec<i64>),
}

impl TensorData {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::I64(v) => v.len(),
        }
    }

    /// True when there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `"F32"` or `"I64"`.
    pub fn dtype_name(&self) -> &'static str {
        match self {
            TensorData::F32(_) => "F32",
            TensorData::I64(_) => "I64",
        }
    }
}

/// A named tensor: shape (row-major) and data.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Shape; `[]` for a 0-d scalar (one element).
    pub shape: Vec<usize>,
    /// Elements.
    pub data: TensorData,
}

/// The stage tensors of one `expected.<frame>.safetensors`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Expected {
    /// Tensors by stage name.
    pub tensors: BTreeMap<String, Tensor>,
    /// The file's `__metadata__`, if any.
    pub metadata: BTreeMap<String, String>,
}

impl Expected {
    /// Reads and parses an expected-stages file.
    pub fn load(path: &Path) -> Result<Expected> {
        Expected::from_bytes(&read_file(path)?, &path.display().to_string())
    }

    /// Parses safetensors bytes; `what` names the buffer in errors. Only F32
    /// and I64 tensors are accepted; anything else is an error.
    pub fn from_bytes(bytes: &[u8], what: &str) -> Result<Expected> {
        let st =
            SafeTensors::deserialize(bytes).map_err(|source| Error::SafeTensors { what: what.to_string(), source })?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            let raw = view.data();
            let data = match view.dtype() {
                Dtype::F32 => {
                    TensorData::F32(raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
                }
                Dtype::I64 => TensorData::I64(
                    raw.chunks_exact(8)
                        .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                        .collect(),
                ),
                other => {
                    return Err(Error::invalid(format!(
                        "{what}: tensor `{name}` has unsupported dtype {other:?} (only F32 and I64)"
                    )))
                }
            };
            tensors.insert(name.to_string(), Tensor { shape: view.shape().to_vec(), data });
        }
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|source| Error::SafeTensors { what: what.to_string(), source })?;
        let metadata = header
            .metadata()
            .as_ref()
            .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
            .unwrap_or_default();
        Ok(Expected { tensors, metadata })
    }

    /// The tensor `name`, if present.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    /// Shape and data of the F32 tensor `name`.
    pub fn f32(&self, name: &str) -> Result<(&[usize], &[f32])> {
        match self.tensors.get(name) {
            Some(Tensor { shape, data: TensorData::F32(d) }) => Ok((shape, d)),
            Some(t) => Err(Error::invalid(format!("stage `{name}` is {}, expected F32", t.data.dtype_name()))),
            None => Err(Error::invalid(format!("stage `{name}` is missing"))),
        }
    }

    /// Shape and data of the I64 tensor `name`.
    pub fn i64(&self, name: &str) -> Result<(&[usize], &[i64])> {
        match self.tensors.get(name) {
            Some(Tensor { shape, data: TensorData::I64(d) }) => Ok((shape, d)),
            Some(t) => Err(Error::invalid(format!("stage `{name}` is {}, expected I64", t.data.dtype_name()))),
            None => Err(Error::invalid(format!("stage `{name}` is missing"))),
        }
    }
}

/// Tensor names in a safetensors file, whatever their dtypes (for checking
/// which modules a model file has). Sorted.
pub fn safetensors_names(path: &Path) -> Result<Vec<String>> {
    let bytes = read_file(path)?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|source| Error::SafeTensors { what: path.display().to_string(), source })?;
    let mut names: Vec<String> = header.tensors().into_keys().collect();
    names.sort();
    Ok(names)
}

/// The tolerance of one stage (spec section 7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageTolerance {
    /// Absolute tolerance.
    pub atol: f64,
    /// Relative tolerance (times |expected|).
    pub rtol: f64,
    /// Measured max |f32 - f64| of the reference, if recorded.
    pub f64_max_abs: Option<f64>,
    /// Measured max relative f32-vs-f64 difference of the reference, if recorded.
    pub f64_max_rel: Option<f64>,
}

/// A parsed `tolerances.<frame>.json`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Tolerances {
    /// Per-stage tolerances.
    pub stages: BTreeMap<String, StageTolerance>,
    /// Boundary margins of discrete choices, e.g. `enc.topk_boundary`,
    /// `post.topk_boundary`, `paqi.peak_relative_margin_min`.
    pub margins: BTreeMap<String, f64>,
    /// The frame's file name under `data/frames/`, if recorded.
    pub frame: Option<String>,
    /// Stages the fixture deliberately does not store.
    pub omitted: Vec<String>,
}

impl Tolerances {
    /// Reads and parses a tolerances file.
    pub fn load(path: &Path) -> Result<Tolerances> {
        Tolerances::from_json(&read_text(path)?, &path.display().to_string())
    }

    /// Parses a tolerances document; `what` names it in errors.
    pub fn from_json(text: &str, what: &str) -> Result<Tolerances> {
        let root: Value =
            serde_json::from_str(text).map_err(|source| Error::Json { what: what.to_string(), source })?;
        let number = |v: &Value, key: &str, ctx: &str| -> Result<Option<f64>> {
            match v.get(key) {
                None | Some(Value::Null) => Ok(None),
                Some(x) => x
                    .as_f64()
                    .filter(|x| x.is_finite())
                    .map(Some)
                    .ok_or_else(|| Error::invalid(format!("{what}: {ctx}.{key} is not a finite number"))),
            }
        };
        let stages_obj = root
            .get("stages")
            .and_then(Value::as_object)
            .ok_or_else(|| Error::invalid(format!("{what}: missing object `stages`")))?;
        let mut stages = BTreeMap::new();
        for (name, v) in stages_obj {
            let ctx = format!("stages[{name:?}]");
            let required = |key: &str| {
                number(v, key, &ctx)?.ok_or_else(|| Error::invalid(format!("{what}: {ctx} is missing `{key}`")))
            };
            let tol = StageTolerance {
                atol: required("atol")?,
                rtol: required("rtol")?,
                f64_max_abs: number(v, "f64_max_abs", &ctx)?,
                f64_max_rel: number(v, "f64_max_rel", &ctx)?,
            };
            if tol.atol < 0.0 || tol.rtol < 0.0 {
                return Err(Error::invalid(format!("{what}: {ctx} has a negative tolerance")));
            }
            stages.insert(name.clone(), tol);
        }
        let mut margins = BTreeMap::new();
        if let Some(m) = root.get("margins") {
            let m = m.as_object().ok_or_else(|| Error::invalid(format!("{what}: `margins` is not an object")))?;
            for (name, v) in m {
                let x = v
                    .as_f64()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| Error::invalid(format!("{what}: margins[{name:?}] is not a finite number")))?;
                margins.insert(name.clone(), x);
            }
        }
        let frame = match root.get("frame") {
            None | Some(Value::Null) => None,
            Some(Value::String(f)) => Some(f.clone()),
            Some(_) => return Err(Error::invalid(format!("{what}: `frame` is not a string"))),
        };
        let omitted = match root.get("omitted") {
            None | Some(Value::Null) => Vec::new(),
            Some(v) => v
                .as_array()
                .and_then(|a| a.iter().map(|s| s.as_str().map(str::to_string)).collect())
                .ok_or_else(|| Error::invalid(format!("{what}: `omitted` is not an array of strings")))?,
        };
        Ok(Tolerances { stages, margins, frame, omitted })
    }

    /// The tolerance of `stage`.
    pub fn stage(&self, stage: &str) -> Result<StageTolerance> {
        self.stages.get(stage).copied().ok_or_else(|| Error::invalid(format!("no tolerance for stage `{stage}`")))
    }

    /// The margin `name`.
    pub fn margin(&self, name: &str) -> Result<f64> {
        self.margins.get(name).copied().ok_or_else(|| Error::invalid(format!("no margin `{name}`")))
    }
}
