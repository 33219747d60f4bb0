//! `gaze-detr dump`: every stage of one frame into a safetensors file, under
//! the spec's section-8 names (f32 or i64, batch dimension removed), so a
//! converted model can be diffed against PyTorch.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use engine_core::{infer_with, InferOptions, KernelMode, StageSink, Workspace};
use safetensors::tensor::{Dtype, TensorView};

use crate::error::{Error, Result};
use crate::frames::{FramePixels, Window};
use crate::model_file::{WeightFile, Weights};

/// One captured stage.
#[derive(Clone, Debug)]
pub struct Stage {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// Little-endian element bytes.
    pub bytes: Vec<u8>,
}

/// A [`StageSink`] that keeps every stage in report order.
#[derive(Debug, Default)]
pub struct StageRecorder {
    pub stages: Vec<Stage>,
}

impl StageRecorder {
    fn push(&mut self, name: &str, dtype: Dtype, shape: &[usize], bytes: Vec<u8>) {
        // A stage reported twice keeps its last value (and its first place).
        if let Some(s) = self.stages.iter_mut().find(|s| s.name == name) {
            *s = Stage { name: name.to_string(), dtype, shape: shape.to_vec(), bytes };
        } else {
            self.stages.push(Stage { name: name.to_string(), dtype, shape: shape.to_vec(), bytes });
        }
    }
}

impl StageSink for StageRecorder {
    fn f32(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        self.push(name, Dtype::F32, shape, data.iter().flat_map(|v| v.to_le_bytes()).collect());
    }
    fn i64(&mut self, name: &str, shape: &[usize], data: &[i64]) {
        self.push(name, Dtype::I64, shape, data.iter().flat_map(|v| v.to_le_bytes()).collect());
    }
}

/// What `dump` was asked to do.
#[derive(Clone, Debug)]
pub struct DumpArgs {
    pub weights: Weights,
    pub image: PathBuf,
    pub out: PathBuf,
    pub window: Option<Window>,
    /// Which kernels run (`--kernels`; default `Auto` on the host's CPU
    /// features, the path `detect` takes).
    pub kernels: KernelMode,
}

/// Serialize stages with `metadata`.
pub fn write_stages(stages: &[Stage], metadata: HashMap<String, String>, out: &Path) -> Result<()> {
    let mut views = Vec::with_capacity(stages.len());
    for s in stages {
        let v = TensorView::new(s.dtype, s.shape.clone(), &s.bytes)
            .map_err(|e| Error::failed(format!("internal: stage `{}` {:?}: {e}", s.name, s.shape)))?;
        views.push((s.name.clone(), v));
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .map_err(|e| Error::failed(format!("cannot create {}: {e}", parent.display())))?;
    }
    // `safetensors::serialize_to_file` writes through a temporary file that
    // keeps its owner-only mode (0600), so a dump or a targets file made for
    // a training job under another account could not be read there. The
    // bytes go to `OUT.partial` (created like any file, under the umask) and
    // are renamed when complete, as the converter does: OUT is never partial.
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| Error::failed(format!("cannot write {}: {e}", out.display())))?;
    let mut partial = out.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    std::fs::write(&partial, &bytes).and_then(|()| std::fs::rename(&partial, out)).map_err(|e| {
        // Best effort: a leftover partial file is only clutter.
        let _ = std::fs::remove_file(&partial);
        Error::failed(format!("cannot write {}: {e}", out.display()))
    })
}

/// Run `dump`; returns the stages written.
pub fn dump(args: &DumpArgs) -> Result<Vec<Stage>> {
    let mut wf = WeightFile::open(&args.weights)?;
    let lm = wf.load()?;
    let model = &lm.model;
    let mut pixels = FramePixels::load(&args.image)?;
    if let Some(w) = args.window {
        pixels.apply_window(w, model.config().u16_window);
    }
    let mut ws = Workspace::new(model);
    let mut rec = StageRecorder::default();
    let frame = pixels.frame();
    // The host's features, as `detect` runs: a discrete choice whose margin is
    // below the f32 tolerance (spec section 7) may fall one way on one code
    // path and the other way on another (AVX-512 against AVX2 and portable,
    // seen on a trained model), so a dump meant to explain a `detect` result
    // must take the same path (`--kernels` picks another).
    // One thread: results do not depend on the thread count.
    let iopts = InferOptions { kernels: args.kernels, ..crate::threads::host_options(None) };
    let ndet = infer_with(model, &mut ws, &frame, &iopts, Some(&mut rec))
        .map_err(|e| Error::failed(format!("{}: inference failed: {e}", args.image.display())))?
        .detections
        .len();
    let cfg = model.config();
    let mut meta = HashMap::new();
    meta.insert("frame.path".to_string(), args.image.display().to_string());
    meta.insert("frame.width".to_string(), pixels.width().to_string());
    meta.insert("frame.height".to_string(), pixels.height().to_string());
    meta.insert("frame.format".to_string(), pixels.kind().to_string());
    if let Some(w) = args.window {
        meta.insert("frame.window".to_string(), format!("{}:{}", w.lo, w.hi));
    }
    meta.insert("weights".to_string(), args.weights.path.display().to_string());
    meta.insert("module_set".to_string(), cfg.modules.module_set().to_string());
    // Named from the options the engine ran with, so the file says what ran.
    let kernels = crate::threads::kernels_name(iopts.kernels);
    meta.insert("kernels".to_string(), kernels.to_string());
    meta.insert("spec".to_string(), engine_core::SPEC_VERSION.to_string());
    meta.insert("writer".to_string(), format!("gaze-detr dump {}", env!("CARGO_PKG_VERSION")));
    write_stages(&rec.stages, meta, &args.out)?;
    crate::outln!(
        "gaze-detr dump: {} stages of {} ({}x{} {}, {} detections, {} kernels) -> {}",
        rec.stages.len(),
        args.image.display(),
        pixels.width(),
        pixels.height(),
        pixels.kind(),
        ndet,
        kernels,
        args.out.display()
    );
    for s in &rec.stages {
        crate::outln!("  {:<26} {:<4} {:?}", s.name, if s.dtype == Dtype::I64 { "i64" } else { "f32" }, s.shape);
    }
    Ok(rec.stages)
}

/// Usage of `dump`.
pub const USAGE: &str = "\
usage: gaze-detr dump --weights W IMAGE --out stages.safetensors [--window LO:HI]
                      [--kernels auto|avx2|portable|reference]

Runs one frame and writes every stage the engine reports (spec section 8
names and shapes, f32 or i64, no batch dimension, post.* before any score
threshold) to a safetensors file; its metadata holds frame.path,
frame.width, frame.height, frame.format, weights, module_set and kernels.
--kernels: auto (default) runs the kernels `detect` runs on this CPU;
portable / reference run the plain-Rust / naive paths. They agree within
the spec's f32 tolerance, but a near-tie (for instance two tokens of the
two-stage top-K within 1e-5) may rank differently on two paths.";
