//! `gaze-detr eval`: the paper's protocol on COCO-format annotations.
//!
//! * Detections with score > 0.001 are kept ([`MIN_SCORE`]); IoU 0.5.
//! * Matching is pycocotools' `evaluateImg` at one IoU threshold: per image
//!   and category, detections by descending score (stable) each take the
//!   unmatched ground truth of highest IoU >= 0.5 (non-ignored ground truth
//!   first); crowd boxes (`iscrowd`) are ignored ground truth that may absorb
//!   any number of detections, with IoU = intersection / detection area.
//! * AP50 per category is COCO's 101-point interpolated precision (the
//!   precision envelope sampled at recall 0, 0.01, ..., 1 with
//!   `searchsorted(left)`, 0 beyond the reached recall); mAP50 is the mean
//!   over the categories that have ground truth. The categories are those of
//!   `categories` when the file lists them, otherwise those of the
//!   annotations; detections of other categories are not evaluated.
//! * Precision, recall and F1 pool all categories: P = TP / (TP + FP) over
//!   the detections with score >= t, R = TP / (number of ground-truth
//!   boxes), at the F1-maximising t (the highest such t) and at
//!   `--threshold`. Images without targets are evaluated too, so their
//!   detections are false positives.
//! * Area bins (< 100, 100..=400, > 400 px^2, area = the annotation's `area`
//!   or w*h) follow COCO's area ranges: ground truth outside the bin is
//!   ignored (a detection matched to it neither counts nor hurts), and so is
//!   an unmatched detection whose own area (w*h) is outside the bin.
//! * Attribute tags (`attributes` of an image or of an annotation: a list of
//!   strings, a string, or an object whose `true` members / string values
//!   become `name` / `name=value`): an image-level tag evaluates the images
//!   that carry it; an annotation-level tag ignores the ground truth without
//!   it (its matches neither count nor hurt) and keeps every unmatched
//!   detection as a false positive.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use serde_json::{json, Map, Value};

use crate::coco::{Annotations, DetBox, GtBox};
use crate::error::{Error, Result};
use crate::json::f64_value;
use crate::pr_curve::{pr_csv, Curve, OpPoint};

/// Detections with a score at or below this are dropped (the paper).
pub const MIN_SCORE: f64 = 0.001;
/// Matching IoU.
pub const IOU_THRESHOLD: f64 = 0.5;
/// Area bins: name, description, lower bound, upper bound, whether the
/// bounds are inclusive.
pub const AREA_BINS: [(&str, &str); 3] =
    [("small", "< 100 px^2"), ("medium", "100..400 px^2"), ("large", "> 400 px^2")];

fn in_area_bin(bin: usize, a: f64) -> bool {
    match bin {
        0 => a < 100.0,
        1 => (100.0..=400.0).contains(&a),
        _ => a > 400.0,
    }
}

/// Detections read from a results file.
#[derive(Clone, Debug, Default)]
pub struct LoadedDetections {
    pub kept: Vec<DetBox>,
    /// Dropped because score <= [`MIN_SCORE`].
    pub low_score: usize,
}

impl LoadedDetections {
    /// Keep the detections with score > [`MIN_SCORE`], count the others.
    pub fn new(all: Vec<DetBox>) -> Self {
        let n = all.len();
        let kept: Vec<DetBox> = all.into_iter().filter(|d| d.score > MIN_SCORE).collect();
        Self { low_score: n - kept.len(), kept }
    }
}

/// Parse COCO results, keeping those the protocol evaluates.
pub fn parse_detections(v: &Value, gt: &Annotations, src: &str) -> Result<LoadedDetections> {
    Ok(LoadedDetections::new(crate::coco::parse_results(v, gt, src)?))
}

/// Read a COCO results file, keeping the detections the protocol evaluates.
pub fn load_detections(path: &Path, gt: &Annotations) -> Result<LoadedDetections> {
    Ok(LoadedDetections::new(crate::coco::load_results(path, gt)?))
}

/// pycocotools' bbox IoU (crowd: intersection over the detection's area).
pub fn iou_xywh(d: &[f64; 4], g: &[f64; 4], crowd: bool) -> f64 {
    let iw = (d[0] + d[2]).min(g[0] + g[2]) - d[0].max(g[0]);
    let ih = (d[1] + d[3]).min(g[1] + g[3]) - d[1].max(g[1]);
    if iw <= 0.0 || ih <= 0.0 {
        return 0.0;
    }
    let inter = iw * ih;
    let u = if crowd { d[2] * d[3] } else { d[2] * d[3] + g[2] * g[3] - inter };
    if u > 0.0 {
        inter / u
    } else {
        0.0
    }
}

/// Which ground truth and detections a figure is computed over.
#[derive(Clone, Copy, Debug)]
pub enum Subset<'a> {
    /// Everything.
    All,
    /// An area bin (index into [`AREA_BINS`]).
    Area(usize),
    /// Images that carry the tag.
    ImageTag(&'a str),
    /// Ground truth that carries the tag.
    BoxTag(&'a str),
}

/// One evaluated detection.
#[derive(Clone, Copy, Debug)]
pub struct Scored {
    pub score: f64,
    pub tp: bool,
    /// Ignored (matched to ignored ground truth, or out of the area bin).
    pub ignored: bool,
}

/// The matches of one subset, per category (in `Annotations::categories`
/// order), each in pycocotools' accumulation order.
#[derive(Clone, Debug)]
pub struct Matched {
    pub per_category: Vec<(Vec<Scored>, usize)>,
}

/// Match `dets` to `gt` under `subset`.
pub fn match_subset(gt: &Annotations, dets: &[DetBox], subset: Subset<'_>) -> Matched {
    let cat_index: HashMap<i64, usize> = gt.categories.iter().enumerate().map(|(i, c)| (c.0, i)).collect();
    let nc = gt.categories.len();
    let image_ok = |i: usize| match subset {
        Subset::ImageTag(t) => gt.images.get(i).is_some_and(|im| im.tags.iter().any(|x| x == t)),
        _ => true,
    };
    // (image, category) -> gt / det indices; BTreeMap iterates images in id
    // order, categories in id order within each.
    let mut cells: BTreeMap<(usize, usize), (Vec<usize>, Vec<usize>)> = BTreeMap::new();
    for (i, g) in gt.boxes.iter().enumerate() {
        if let (true, Some(&c)) = (image_ok(g.image), cat_index.get(&g.category)) {
            cells.entry((g.image, c)).or_default().0.push(i);
        }
    }
    for (i, d) in dets.iter().enumerate() {
        if let (true, Some(&c)) = (image_ok(d.image), cat_index.get(&d.category)) {
            cells.entry((d.image, c)).or_default().1.push(i);
        }
    }
    let gt_ignored = |g: &GtBox| -> bool {
        g.crowd
            || match subset {
                Subset::Area(b) => !in_area_bin(b, g.area),
                Subset::BoxTag(t) => !g.tags.iter().any(|x| x == t),
                Subset::All | Subset::ImageTag(_) => false,
            }
    };
    let det_out = |d: &DetBox| -> bool {
        match subset {
            Subset::Area(b) => !in_area_bin(b, d.bbox[2] * d.bbox[3]),
            _ => false,
        }
    };
    let mut per_cat: Vec<(Vec<Scored>, usize)> = (0..nc).map(|_| (Vec::new(), 0)).collect();
    // pycocotools accumulates category by category, images in order.
    for ((_, c), (gis, dis)) in &cells {
        let mut g: Vec<usize> = gis.clone();
        g.sort_by_key(|&i| gt_ignored(&gt.boxes[i]));
        let g_ig: Vec<bool> = g.iter().map(|&i| gt_ignored(&gt.boxes[i])).collect();
        let mut d: Vec<usize> = dis.clone();
        d.sort_by(|&a, &b| dets[b].score.total_cmp(&dets[a].score));
        let mut gt_matched = vec![false; g.len()];
        let Some(entry) = per_cat.get_mut(*c) else { continue };
        entry.1 += g_ig.iter().filter(|&&x| !x).count();
        for &di in &d {
            let det = &dets[di];
            let mut best = IOU_THRESHOLD.min(1.0 - 1e-10);
            let mut m: Option<usize> = None;
            for (k, &gi) in g.iter().enumerate() {
                let gb = &gt.boxes[gi];
                if gt_matched[k] && !gb.crowd {
                    continue;
                }
                if let Some(mi) = m {
                    if !g_ig[mi] && g_ig[k] {
                        break;
                    }
                }
                let iou = iou_xywh(&det.bbox, &gb.bbox, gb.crowd);
                if iou < best {
                    continue;
                }
                best = iou;
                m = Some(k);
            }
            let s = match m {
                Some(k) => {
                    gt_matched[k] = true;
                    Scored { score: det.score, tp: !g_ig[k], ignored: g_ig[k] }
                }
                None => Scored { score: det.score, tp: false, ignored: det_out(det) },
            };
            entry.0.push(s);
        }
    }
    // Within a category the accumulation sorts by score, stable over the
    // (image, per-image rank) order built above.
    for (v, _) in &mut per_cat {
        v.sort_by(|a, b| b.score.total_cmp(&a.score));
    }
    Matched { per_category: per_cat }
}

/// COCO 101-point interpolated AP of one category's sorted detections with
/// `npig` non-ignored ground-truth boxes; `None` when `npig == 0`.
pub fn coco_ap(scored: &[Scored], npig: usize) -> Option<f64> {
    if npig == 0 {
        return None;
    }
    let (mut tp, mut fp) = (0.0f64, 0.0f64);
    let mut rc = Vec::with_capacity(scored.len());
    let mut pr = Vec::with_capacity(scored.len());
    for s in scored {
        if !s.ignored {
            if s.tp {
                tp += 1.0;
            } else {
                fp += 1.0;
            }
        }
        rc.push(tp / npig as f64);
        pr.push(tp / (fp + tp + f64::EPSILON));
    }
    for i in (1..pr.len()).rev() {
        if pr[i] > pr[i - 1] {
            pr[i - 1] = pr[i];
        }
    }
    let mut sum = 0.0;
    for r in 0..101 {
        let thr = if r == 100 { 1.0 } else { r as f64 * 0.01 };
        let idx = rc.partition_point(|&x| x < thr);
        match pr.get(idx) {
            Some(&p) => sum += p,
            None => break,
        }
    }
    Some(sum / 101.0)
}

/// Figures of one subset.
#[derive(Clone, Debug)]
pub struct SubsetReport {
    /// AP50 per category (None: no ground truth in the subset).
    pub ap: Vec<Option<f64>>,
    /// Mean over the categories with ground truth.
    pub map50: Option<f64>,
    pub gt: usize,
    pub curve: Curve,
}

/// Evaluate one subset.
pub fn evaluate_subset(gt: &Annotations, dets: &[DetBox], subset: Subset<'_>) -> SubsetReport {
    let m = match_subset(gt, dets, subset);
    let ap: Vec<Option<f64>> = m.per_category.iter().map(|(v, n)| coco_ap(v, *n)).collect();
    let with_gt: Vec<f64> = ap.iter().flatten().copied().collect();
    let map50 = if with_gt.is_empty() { None } else { Some(with_gt.iter().sum::<f64>() / with_gt.len() as f64) };
    let gt_boxes = m.per_category.iter().map(|c| c.1).sum();
    let pooled =
        m.per_category.iter().flat_map(|(v, _)| v.iter().filter(|s| !s.ignored).map(|s| (s.score, s.tp))).collect();
    let curve = Curve::new(pooled, gt_boxes);
    SubsetReport { ap, map50, gt: curve.gt, curve }
}

/// The whole evaluation.
#[derive(Clone, Debug)]
pub struct EvalReport {
    pub all: SubsetReport,
    pub best: OpPoint,
    pub fixed: OpPoint,
    pub report: Value,
}

/// Evaluate `dets` against `gt`; `threshold` is the fixed operating point.
pub fn evaluate(gt: &Annotations, dets: &LoadedDetections, threshold: f64) -> EvalReport {
    let d = &dets.kept;
    let all = evaluate_subset(gt, d, Subset::All);
    let best = all.curve.best_f1();
    let fixed = all.curve.at(threshold);
    let best_t = best.threshold.unwrap_or(f64::INFINITY);
    let subset_json = |r: &SubsetReport, extra: Map<String, Value>| -> Value {
        let b = r.curve.at(best_t);
        let mut m = extra;
        m.insert("gt".into(), Value::from(r.gt));
        m.insert("map50".into(), r.map50.map_or(Value::Null, f64_value));
        m.insert("precision".into(), f64_value(b.precision));
        m.insert("recall".into(), f64_value(b.recall));
        m.insert("f1".into(), f64_value(b.f1));
        m.insert("at_best_f1_threshold".into(), b.to_json());
        m.insert("at_threshold".into(), r.curve.at(threshold).to_json());
        m.insert("best_f1".into(), r.curve.best_f1().to_json());
        Value::Object(m)
    };
    let mut by_area = Map::new();
    for (b, (name, range)) in AREA_BINS.iter().enumerate() {
        let r = evaluate_subset(gt, d, Subset::Area(b));
        let mut extra = Map::new();
        extra.insert("range".into(), Value::from(*range));
        by_area.insert((*name).to_string(), subset_json(&r, extra));
    }
    let image_tags: BTreeSet<&str> = gt.images.iter().flat_map(|i| i.tags.iter().map(String::as_str)).collect();
    let box_tags: BTreeSet<&str> = gt.boxes.iter().flat_map(|b| b.tags.iter().map(String::as_str)).collect();
    let mut by_attr = Map::new();
    for t in &image_tags {
        let r = evaluate_subset(gt, d, Subset::ImageTag(t));
        let mut extra = Map::new();
        extra.insert("level".into(), Value::from("image"));
        extra.insert("images".into(), Value::from(gt.images.iter().filter(|i| i.tags.iter().any(|x| x == t)).count()));
        by_attr.insert((*t).to_string(), subset_json(&r, extra));
    }
    for t in &box_tags {
        let r = evaluate_subset(gt, d, Subset::BoxTag(t));
        let mut extra = Map::new();
        extra.insert("level".into(), Value::from("annotation"));
        let key = if image_tags.contains(t) { format!("{t} [annotation]") } else { (*t).to_string() };
        by_attr.insert(key, subset_json(&r, extra));
    }
    let per_category: Vec<Value> = gt
        .categories
        .iter()
        .zip(&all.ap)
        .zip(&all_gt_counts(gt))
        .map(
            |(((id, name), ap), n)| json!({"id": id, "name": name, "gt": n, "ap50": ap.map_or(Value::Null, f64_value)}),
        )
        .collect();
    let empty_images = {
        let mut has = vec![false; gt.images.len()];
        for b in &gt.boxes {
            if let Some(h) = has.get_mut(b.image) {
                *h = true;
            }
        }
        has.iter().filter(|&&h| !h).count()
    };
    let report = json!({
        "protocol": {
            "iou_threshold": IOU_THRESHOLD,
            "min_score": MIN_SCORE,
            "ap": "COCO 101-point interpolation per category, mean over categories with ground truth",
            "operating_points": "pooled over categories; counting detections with score >= threshold",
        },
        "images": gt.images.len(),
        "images_without_targets": empty_images,
        "gt": all.gt,
        "detections": d.len(),
        "detections_dropped_low_score": dets.low_score,
        "map50": all.map50.map_or(Value::Null, f64_value),
        "precision": f64_value(best.precision),
        "recall": f64_value(best.recall),
        "f1": f64_value(best.f1),
        "threshold": best.threshold.map_or(Value::Null, f64_value),
        "best_f1": best.to_json(),
        "at_threshold": fixed.to_json(),
        "per_category": per_category,
        "by_area": Value::Object(by_area),
        "by_attribute": Value::Object(by_attr),
    });
    EvalReport { all, best, fixed, report }
}

fn all_gt_counts(gt: &Annotations) -> Vec<usize> {
    gt.categories.iter().map(|(id, _)| gt.boxes.iter().filter(|b| b.category == *id && !b.crowd).count()).collect()
}

/// What `eval` was asked to do.
#[derive(Clone, Debug)]
pub struct EvalArgs {
    pub annotations: PathBuf,
    pub source: DetSource,
    pub threshold: f32,
    pub report: Option<PathBuf>,
    pub pr_csv: Option<PathBuf>,
    pub pr_png: Option<PathBuf>,
    /// Threads working within one frame (with `--weights`).
    pub threads: usize,
    /// Frames run at once, each on `threads` threads.
    pub parallel_frames: usize,
    pub window: Option<crate::frames::Window>,
}

/// Where the detections come from.
#[derive(Clone, Debug)]
pub enum DetSource {
    /// A COCO results file.
    File(PathBuf),
    /// Run the model on the annotated images of a folder.
    Model { weights: crate::model_file::Weights, images: PathBuf },
}

/// Detect on the annotated images (`images[].file_name` under `dir`).
fn detect_for_eval(
    gt: &Annotations,
    weights: &crate::model_file::Weights,
    dir: &Path,
    args: &EvalArgs,
) -> Result<LoadedDetections> {
    let mut wf = crate::model_file::WeightFile::open(weights)?;
    let lm = wf.load()?;
    let mut jobs: Vec<(usize, PathBuf)> = Vec::new();
    let mut missing = Vec::new();
    for (i, im) in gt.images.iter().enumerate() {
        match &im.file_name {
            Some(f) => {
                let p = dir.join(f);
                if p.is_file() {
                    jobs.push((i, p));
                } else {
                    missing.push(p.display().to_string());
                }
            }
            None => missing.push(format!("image {} (no file_name)", im.id.to_value())),
        }
    }
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(5).map(String::as_str).collect();
        return Err(Error::failed(format!(
            "{} annotated image(s) not found under {}: {}{}",
            missing.len(),
            dir.display(),
            shown.join(", "),
            if missing.len() > 5 { ", ..." } else { "" }
        )));
    }
    let opts = crate::detect::FrameOptions { threshold: 0.0, window: args.window, draw_dir: None, priority_dir: None };
    let mut progress = crate::progress::Progress::new(jobs.len());
    let model = &lm.model;
    let results = crate::runner::run_indexed(
        model,
        jobs.len(),
        args.parallel_frames,
        args.threads,
        |worker, i| match jobs.get(i) {
            Some((_, p)) => crate::detect::process_frame(model, worker, p, "eval", &opts),
            None => Err(Error::failed("internal: frame index out of range")),
        },
        |_, _| progress.tick(),
    );
    progress.finish();
    let mut out = LoadedDetections::default();
    for ((image, _), r) in jobs.iter().zip(results) {
        let f = r?;
        for d in &f.detections {
            let [x0, y0, x1, y1] = d.bbox.map(f64::from);
            let score = f64::from(d.score);
            if score > MIN_SCORE {
                out.kept.push(DetBox {
                    image: *image,
                    category: i64::from(d.label),
                    bbox: [x0, y0, x1 - x0, y1 - y0],
                    score,
                });
            } else {
                out.low_score += 1;
            }
        }
    }
    Ok(out)
}

/// Run `eval`: prints the figures, writes the requested files.
pub fn eval(args: &EvalArgs) -> Result<EvalReport> {
    if !(args.threshold.is_finite() && (0.0..=1.0).contains(&args.threshold)) {
        return Err(Error::usage(format!("--threshold must be within 0..1, got {}", args.threshold)));
    }
    let gt = Annotations::load(&args.annotations)?;
    // Every requested output must be writable before any frame runs.
    for p in [&args.report, &args.pr_csv, &args.pr_png].into_iter().flatten() {
        crate::writable::check_file(p)?;
    }
    let dets = match &args.source {
        DetSource::File(p) => load_detections(p, &gt)?,
        DetSource::Model { weights, images } => {
            if !images.is_dir() {
                return Err(Error::failed(format!("--images {}: not a folder", images.display())));
            }
            detect_for_eval(&gt, weights, images, args)?
        }
    };
    let r = evaluate(&gt, &dets, f64::from(args.threshold));
    print_report(&gt, &r);
    if let Some(p) = &args.report {
        crate::json::write_pretty(p, &r.report)?;
        crate::outln!("report: {}", p.display());
    }
    if let Some(p) = &args.pr_csv {
        std::fs::write(p, pr_csv(&r.all.curve))
            .map_err(|e| Error::failed(format!("cannot write {}: {e}", p.display())))?;
        crate::outln!("PR curve (CSV): {}", p.display());
    }
    if let Some(p) = &args.pr_png {
        crate::plot::pr_plot(&r.all.curve, r.all.map50, &r.best, &r.fixed).save_png(p)?;
        crate::outln!("PR curve (PNG): {}", p.display());
    }
    Ok(r)
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(|| String::from("n/a"), |x| format!("{:.2}", 100.0 * x))
}

fn print_report(gt: &Annotations, r: &EvalReport) {
    let rep = &r.report;
    crate::outln!(
        "gaze-detr eval: {} images ({} without targets), {} ground-truth boxes, {} detections (score > {MIN_SCORE}), IoU {IOU_THRESHOLD}",
        gt.images.len(),
        rep["images_without_targets"],
        r.all.gt,
        rep["detections"]
    );
    crate::outln!("mAP50 {}", fmt_opt(r.all.map50));
    let op = |name: &str, p: &OpPoint| {
        crate::outln!(
            "{name:<22} threshold {:<8} P {:.2}  R {:.2}  F1 {:.2}  (TP {} FP {} FN {})",
            p.threshold.map_or_else(|| String::from("-"), |t| format!("{t:.4}")),
            100.0 * p.precision,
            100.0 * p.recall,
            100.0 * p.f1,
            p.tp,
            p.fp,
            p.gt.saturating_sub(p.tp)
        );
    };
    op("best F1", &r.best);
    op("at --threshold", &r.fixed);
    for ((id, name), ap) in gt.categories.iter().zip(&r.all.ap) {
        crate::outln!("  category {id} ({name}): AP50 {}", fmt_opt(*ap));
    }
    let row = |label: &str, v: &Value| {
        let pct = |k: &str| v[k].as_f64().map_or_else(|| String::from("n/a"), |x| format!("{:.2}", 100.0 * x));
        crate::outln!(
            "  {label:<28} GT {:<6} mAP50 {:<6} P {:<6} R {:<6} F1 {}",
            v["gt"],
            pct("map50"),
            pct("precision"),
            pct("recall"),
            pct("f1")
        );
    };
    crate::outln!("by area (P/R/F1 at the best-F1 threshold):");
    if let Some(m) = rep["by_area"].as_object() {
        for (name, range) in AREA_BINS {
            if let Some(v) = m.get(name) {
                row(&format!("{name} ({range})"), v);
            }
        }
    }
    if let Some(m) = rep["by_attribute"].as_object().filter(|m| !m.is_empty()) {
        crate::outln!("by attribute:");
        for (name, v) in m {
            row(&format!("{name} ({})", v["level"].as_str().unwrap_or("")), v);
        }
    }
}

/// Usage of `eval`.
pub const USAGE: &str = "\
usage: gaze-detr eval --annotations GT.json (--weights W --images DIR | --detections DETS.json) [options]

The paper's protocol: detections with score > 0.001, IoU 0.5, mAP50 with
COCO 101-point interpolation (per category, mean over categories with ground
truth), precision/recall/F1 at the F1-maximising threshold and at
--threshold, breakdowns by target area (< 100, 100..400, > 400 px^2) and by
attribute tags. Images without targets count for false positives.

options:
  --annotations GT   COCO annotations (images, annotations, categories)
  --detections F     COCO results (image_id = an image id, or a file name /
                     stem as `detect` writes without --annotations)
  --weights W        run the model on GT's images[].file_name under
  --images DIR       DIR instead
  --threshold T      the fixed operating point (0.3)
  --report FILE      every figure as JSON
  --pr-csv FILE      pooled PR curve, one row per distinct score
  --pr-png FILE      PR curve plot
  --threads N        with --weights: threads working within one frame
                     (default and 0: one per core)
  --parallel-frames N  with --weights: frames run at once, each with
                     --threads threads (1)
  --window LO:HI     16-bit frames: linear window (with --weights)";
