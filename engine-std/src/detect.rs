//! `gaze-detr detect`: frames in, COCO results JSON, pictures and a summary
//! out.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use engine_core::{infer_with, Detection, GateStats, InferOptions, Model, Peak};
use serde_json::{json, Value};

use crate::coco::result_entry;
use crate::draw::Canvas;
use crate::error::{Error, Result, EXIT_PARTIAL};
use crate::frames::{collect_inputs, draw_scale, FramePixels, Window};
use crate::json::{f32_value, write_pretty};
use crate::model_file::{human_bytes, WeightFile, Weights};
use crate::progress::Progress;
use crate::runner::{run_indexed, Worker};
use crate::visual::{render_detections, render_priority};

/// Default score threshold of `detect` and `eval`'s fixed operating point.
pub const DEFAULT_THRESHOLD: f32 = 0.3;
/// Default output folder.
pub const DEFAULT_OUT_DIR: &str = "gaze-detr-out";

/// What `detect` was asked to do.
#[derive(Clone, Debug)]
pub struct DetectArgs {
    pub weights: Weights,
    pub inputs: Vec<PathBuf>,
    pub out_dir: PathBuf,
    pub threshold: f32,
    pub draw: bool,
    pub priority_map: bool,
    /// Threads working within one frame.
    pub threads: usize,
    /// Frames run at once, each on `threads` threads.
    pub parallel_frames: usize,
    pub json: Option<PathBuf>,
    pub window: Option<Window>,
    /// COCO annotations whose `images[].file_name` give the `image_id`s.
    pub annotations: Option<PathBuf>,
    /// Load with Winograd filters (`--no-winograd`: false).
    pub winograd: bool,
}

/// Per-frame settings.
#[derive(Clone, Debug)]
pub struct FrameOptions {
    /// Engine score threshold (0 keeps `num_select`).
    pub threshold: f32,
    pub window: Option<Window>,
    /// Write `<name>.det.png` here.
    pub draw_dir: Option<PathBuf>,
    /// Write `<name>.prio.png` here.
    pub priority_dir: Option<PathBuf>,
}

/// One frame's results.
#[derive(Clone, Debug)]
pub struct FrameResult {
    pub path: PathBuf,
    /// Unique name of the frame in this run (file stem, `-2`... on clashes).
    pub name: String,
    pub width: usize,
    pub height: usize,
    /// "gray8", "rgb8" or "gray16".
    pub kind: &'static str,
    pub detections: Vec<Detection>,
    pub peaks: Vec<Peak>,
    pub gate: Option<GateStats>,
    /// Seconds spent in the engine.
    pub infer_s: f64,
    /// Pictures written.
    pub written: Vec<PathBuf>,
    /// The pictures show the frame shrunk by this factor (1: full size; see
    /// [`crate::frames::MAX_DRAW_PIXELS`]).
    pub draw_scale: usize,
}

/// Decode, run and (optionally) draw one frame on `worker`'s threads.
pub fn process_frame(
    model: &Model,
    worker: &mut Worker,
    path: &Path,
    name: &str,
    opts: &FrameOptions,
) -> Result<FrameResult> {
    let mut pixels = FramePixels::load(path)?;
    if let Some(w) = opts.window {
        pixels.apply_window(w, model.config().u16_window);
    }
    let frame = pixels.frame();
    let (ws, host) = worker.split();
    let iopts = InferOptions { score_threshold: opts.threshold, ..host };
    let t0 = Instant::now();
    let out = infer_with(model, ws, &frame, &iopts, None)
        .map_err(|e| Error::failed(format!("{}: inference failed: {e}", path.display())))?;
    let infer_s = t0.elapsed().as_secs_f64();
    let detections = out.detections.to_vec();
    let peaks = out.peaks.to_vec();
    let gate = out.gate;
    let map = out.priority_map.map(<[f32]>::to_vec);
    let (width, height, kind) = (pixels.width(), pixels.height(), pixels.kind());
    let mut written = Vec::new();
    let draw_scale = draw_scale(width, height);
    if opts.draw_dir.is_some() || opts.priority_dir.is_some() {
        // The drawings are at most MAX_DRAW_PIXELS, whatever the frame's
        // size: a shrunk copy of the frame, the frame itself freed first.
        let (cw, ch, rgb) = pixels.display_rgb_scaled(opts.window, draw_scale);
        drop(pixels);
        let base = Canvas::from_rgb(cw, ch, rgb)?;
        let file = path.file_name().map_or_else(|| name.to_string(), |f| f.to_string_lossy().into_owned());
        let file = if draw_scale > 1 { format!("{file} (DRAWN AT 1/{draw_scale} SIZE)") } else { file };
        if let Some(dir) = &opts.draw_dir {
            let header = format!("{file}: {} DETECTIONS, SCORE >= {}", detections.len(), opts.threshold);
            let k = draw_scale as f32;
            let shown: Vec<Detection> =
                detections.iter().map(|d| Detection { bbox: d.bbox.map(|v| v / k), ..*d }).collect();
            let pic = render_detections(&base, &shown, &header);
            let p = dir.join(format!("{name}.det.png"));
            pic.save_png(&p)?;
            written.push(p);
        }
        if let (Some(dir), Some(map)) = (&opts.priority_dir, &map) {
            let pic = render_priority(&base, map, model.config(), &peaks, gate, &file);
            let p = dir.join(format!("{name}.prio.png"));
            pic.save_png(&p)?;
            written.push(p);
        }
    }
    Ok(FrameResult {
        path: path.to_path_buf(),
        name: name.to_string(),
        width,
        height,
        kind,
        detections,
        peaks,
        gate,
        infer_s,
        written,
        draw_scale,
    })
}

/// Unique output names: the file stem, with `-2`, `-3`... on clashes.
pub fn unique_names(paths: &[PathBuf]) -> Vec<String> {
    let mut next: HashMap<String, usize> = HashMap::new();
    let mut taken: std::collections::HashSet<String> = std::collections::HashSet::new();
    let mut out = Vec::with_capacity(paths.len());
    for p in paths {
        let stem = p.file_stem().map_or_else(|| String::from("frame"), |s| s.to_string_lossy().into_owned());
        let n = next.entry(stem.clone()).or_insert(1);
        let mut name = if *n == 1 { stem.clone() } else { format!("{stem}-{n}") };
        while taken.contains(&name) {
            *n += 1;
            name = format!("{stem}-{n}");
        }
        *n += 1;
        taken.insert(name.clone());
        out.push(name);
    }
    out
}

fn gate_json(g: &Option<GateStats>) -> Value {
    match g {
        Some(g) => json!({
            "accepted": g.accepted,
            "max": f32_value(g.max),
            "entropy": f32_value(g.entropy),
            "ratio": f32_value(g.ratio),
        }),
        None => Value::Null,
    }
}

/// Outcome of a `detect` run.
#[derive(Debug)]
pub struct DetectSummary {
    pub frames: Vec<FrameResult>,
    /// (path, message) of every skipped input.
    pub skipped: Vec<(PathBuf, String)>,
    pub json_path: PathBuf,
    pub wall_s: f64,
}

impl DetectSummary {
    /// 0, or [`EXIT_PARTIAL`] when some inputs were skipped.
    pub fn exit_code(&self) -> u8 {
        if self.skipped.is_empty() {
            0
        } else {
            EXIT_PARTIAL
        }
    }
}

/// Run `detect`.
pub fn detect(args: &DetectArgs) -> Result<DetectSummary> {
    if !(args.threshold.is_finite() && (0.0..=1.0).contains(&args.threshold)) {
        return Err(Error::usage(format!("--threshold must be within 0..1, got {}", args.threshold)));
    }
    let paths = collect_inputs(&args.inputs)?;
    // Every output must be writable before a frame runs.
    crate::writable::check_dir(&args.out_dir)?;
    let json_path = args.json.clone().unwrap_or_else(|| args.out_dir.join("detections.json"));
    let record_path = args.out_dir.join("frames.json");
    for p in [&json_path, &record_path] {
        crate::writable::check_file(p)?;
    }
    let mut wf = WeightFile::open(&args.weights)?;
    let lm = wf.load_with(&engine_core::LoadOptions { winograd: args.winograd })?;
    let model = &lm.model;
    let cfg = model.config();
    let ids: Option<HashMap<String, Value>> = match &args.annotations {
        Some(a) => Some(crate::coco::Annotations::load(a)?.file_ids()),
        None => None,
    };
    let mut priority_dir = None;
    let mut notes = Vec::new();
    if args.priority_map {
        if cfg.modules.priority_head {
            priority_dir = Some(args.out_dir.clone());
        } else {
            notes.push(format!(
                "--priority-map: the model is {} (no priority head), so there is no priority map to draw",
                cfg.modules.module_set()
            ));
        }
    }
    let opts = FrameOptions {
        threshold: args.threshold,
        window: args.window,
        draw_dir: args.draw.then(|| args.out_dir.clone()),
        priority_dir,
    };
    let names = unique_names(&paths);
    let mut progress = Progress::new(paths.len());
    for n in &notes {
        progress.warn(n);
    }
    let t0 = Instant::now();
    let results = run_indexed(
        model,
        paths.len(),
        args.parallel_frames,
        args.threads,
        |worker, i| match (paths.get(i), names.get(i)) {
            (Some(p), Some(n)) => process_frame(model, worker, p, n, &opts),
            _ => Err(Error::failed("internal: frame index out of range")),
        },
        |_, r| {
            if let Err(e) = r {
                progress.warn(&format!("skipped: {e}"));
            }
            progress.tick();
        },
    );
    progress.finish();
    let wall_s = t0.elapsed().as_secs_f64();
    let mut frames = Vec::new();
    let mut skipped = Vec::new();
    for (p, r) in paths.iter().zip(results) {
        match r {
            Ok(f) => frames.push(f),
            Err(e) => skipped.push((p.clone(), e.message)),
        }
    }

    // COCO results and the per-frame record.
    let mut results_json = Vec::new();
    let mut frames_json = Vec::new();
    for f in &frames {
        let id = match &ids {
            Some(m) => match f.path.file_name().and_then(|n| m.get(&*n.to_string_lossy())) {
                Some(id) => id.clone(),
                None => {
                    crate::errln!(
                        "warning: {} is not among the annotations' images; image_id = \"{}\"",
                        f.path.display(),
                        f.name
                    );
                    Value::from(f.name.clone())
                }
            },
            None => Value::from(f.name.clone()),
        };
        results_json.extend(f.detections.iter().map(|d| result_entry(&id, d)));
        let peaks: Vec<Value> = f
            .peaks
            .iter()
            .map(|p| json!({"row": p.row, "col": p.col, "x": f32_value(p.x), "y": f32_value(p.y), "value": f32_value(p.value)}))
            .collect();
        frames_json.push(json!({
            "file": f.path.to_string_lossy(),
            "name": f.name,
            "image_id": id,
            "width": f.width,
            "height": f.height,
            "format": f.kind,
            "detections": f.detections.len(),
            "gate": gate_json(&f.gate),
            "peaks": peaks,
            "infer_ms": f.infer_s * 1e3,
            "outputs": f.written.iter().map(|p| p.to_string_lossy().into_owned()).collect::<Vec<_>>(),
            "draw_scale": f.draw_scale,
        }));
    }
    // Written before the summary, which is printed whatever happened.
    let written_json = write_pretty(&json_path, &Value::Array(results_json));
    let skipped_json: Vec<Value> =
        skipped.iter().map(|(p, m)| json!({"file": p.to_string_lossy(), "error": m})).collect();
    let record = json!({
        "weights": lm.path.to_string_lossy(),
        "module_set": cfg.modules.module_set(),
        "threshold": f32_value(args.threshold),
        "threads": args.threads,
        "parallel_frames": args.parallel_frames,
        "wall_s": wall_s,
        "frames": frames_json,
        "skipped": skipped_json,
    });
    let written_record = write_pretty(&record_path, &record);

    let summary = DetectSummary { frames, skipped, json_path, wall_s };
    print_summary(args, &lm, &summary);
    written_json?;
    written_record?;
    if summary.frames.is_empty() {
        return Err(Error::failed(format!("no frame could be processed ({} skipped)", summary.skipped.len())));
    }
    Ok(summary)
}

fn print_summary(args: &DetectArgs, lm: &crate::model_file::LoadedModel<'_>, s: &DetectSummary) {
    let cfg = lm.model.config();
    let n = s.frames.len();
    let infer: f64 = s.frames.iter().map(|f| f.infer_s).sum();
    let dets: usize = s.frames.iter().map(|f| f.detections.len()).sum();
    let [ih, iw] = cfg.input_size;
    crate::outln!(
        "gaze-detr detect: {} model {}x{} ({} weights), {} thread(s) per frame, {} frame(s) at once, score >= {}",
        cfg.modules.module_set(),
        iw,
        ih,
        human_bytes(lm.weight_bytes),
        args.threads.max(1),
        args.parallel_frames.max(1),
        args.threshold
    );
    let per_frame = if n > 0 { infer / n as f64 * 1e3 } else { 0.0 };
    let fps = if s.wall_s > 0.0 { n as f64 / s.wall_s } else { 0.0 };
    crate::outln!(
        "{n} frame(s) done, {} skipped, {dets} detection(s); {:.2} s wall ({fps:.2} frames/s), {per_frame:.1} ms inference per frame",
        s.skipped.len(),
        s.wall_s
    );
    const LIST: usize = 20;
    for f in s.frames.iter().take(LIST) {
        let best =
            f.detections.first().map_or_else(String::new, |d| format!(", best {:.3} (label {})", d.score, d.label));
        let gate = match f.gate {
            Some(g) if g.accepted => ", gate accepted",
            Some(_) => ", gate rejected",
            None => "",
        };
        crate::outln!(
            "  {}  {}x{} {}  {} det{best}{gate}  {:.1} ms",
            f.path.display(),
            f.width,
            f.height,
            f.kind,
            f.detections.len(),
            f.infer_s * 1e3
        );
    }
    if n > LIST {
        crate::outln!("  ... and {} more (see frames.json)", n - LIST);
    }
    for (p, m) in &s.skipped {
        crate::outln!("  skipped {}: {m}", p.display());
    }
    crate::outln!("results: {}", s.json_path.display());
    crate::outln!("per-frame record: {}", args.out_dir.join("frames.json").display());
    let pics: usize = s.frames.iter().map(|f| f.written.len()).sum();
    if pics > 0 {
        crate::outln!("pictures: {pics} in {}", args.out_dir.display());
    }
}

/// Usage of `detect`.
pub const USAGE: &str = "\
usage: gaze-detr detect --weights W IMAGE|DIR... [options]

Runs the model on each frame (PNG, JPEG, TIFF, PGM/PNM; 8-bit gray, 16-bit
gray or RGB) and writes COCO results JSON. A folder contributes its image
files in natural order (f2 before f10); files run in the order given.

options:
  --weights W        converted weight file (gaze-detr-convert)
  --out-dir D        output folder (gaze-detr-out)
  --json FILE        COCO results file (D/detections.json)
  --threshold T      keep detections with score >= T (0.3)
  --draw             write D/<name>.det.png: boxes, labels, scores (frames
                     above 4096x4096 pixels are drawn shrunk by a whole
                     factor to at most that many pixels)
  --priority-map     write D/<name>.prio.png: priority map over the frame,
                     PAQI peaks and the gate decision
  --window LO:HI     16-bit frames: map counts LO..HI to 0..1 (clamped)
  --threads N        threads working within one frame, for latency (default
                     and 0: one per core); results do not depend on it
  --parallel-frames N  run N frames at once, each with its own workspace
                     and --threads threads (1); for throughput on many
                     frames, at N times the workspace memory
  --annotations GT   take image_id from GT's images[].file_name (default:
                     the file stem, as a string)
  --allow-special-weights  read W even if it is a pipe or device
  --no-winograd      every convolution direct: no Winograd filters (27 MiB
                     less for the paper model, slower 3x3 convolutions)

D/frames.json records every frame (size, format, gate, peaks, timing) and
every skipped input. Exit status: 0 ok, 1 failed, 2 usage, 3 some inputs
skipped.";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unique_names_never_clash() {
        let p: Vec<PathBuf> = ["a/x.png", "b/x.png", "x-2.png", "c/x.tif", "y.png"].iter().map(PathBuf::from).collect();
        assert_eq!(unique_names(&p), ["x", "x-2", "x-2-2", "x-3", "y"]);
    }
}
