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

use crate::error::{Error, Result};
use crate::json::f64_value;

/// Detections with a score at or below this are dropped (the paper).
pub const MIN_SCORE: f64 = 0.001;
/// Matching IoU.
pub const IOU_THRESHOLD: f64 = 0.5;
/// Area bins: name, description, lower bound, upper bound, whether the
/// bounds are inclusive.
pub const AREA_BINS: [(&str, &str); 3] = [("small", "< 100 px^2"), ("medium", "100..400 px^2"), ("large", "> 400 px^2")];

fn in_area_bin(bin: usize, a: f64) -> bool {
    match bin {
        0 => a < 100.0,
        1 => (100.0..=400.0).contains(&a),
        _ => a > 400.0,
    }
}

/// An image id as the annotations spell it.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ImageId {
    Int(i64),
    Str(String),
}

impl ImageId {
    fn from_value(v: &Value) -> Option<Self> {
        match v {
            Value::Number(n) => n.as_i64().map(Self::Int),
            Value::String(s) => Some(Self::Str(s.clone())),
            _ => None,
        }
    }

    /// As JSON.
    pub fn to_value(&self) -> Value {
        match self {
            Self::Int(i) => Value::from(*i),
            Self::Str(s) => Value::from(s.clone()),
        }
    }
}

/// One image of the annotations.
#[derive(Clone, Debug)]
pub struct Image {
    pub id: ImageId,
    pub file_name: Option<String>,
    pub tags: Vec<String>,
}

/// One ground-truth box.
#[derive(Clone, Debug)]
pub struct GtBox {
    /// Index into [`Annotations::images`].
    pub image: usize,
    pub category: i64,
    /// [x, y, w, h].
    pub bbox: [f64; 4],
    pub area: f64,
    pub crowd: bool,
    pub tags: Vec<String>,
}

/// One detection.
#[derive(Clone, Debug)]
pub struct DetBox {
    /// Index into [`Annotations::images`].
    pub image: usize,
    pub category: i64,
    /// [x, y, w, h].
    pub bbox: [f64; 4],
    pub score: f64,
}

/// COCO-format ground truth.
#[derive(Clone, Debug)]
pub struct Annotations {
    /// Sorted by id (the order pycocotools evaluates them in).
    pub images: Vec<Image>,
    pub boxes: Vec<GtBox>,
    /// (id, name), sorted by id: the evaluated categories.
    pub categories: Vec<(i64, String)>,
    index: HashMap<ImageId, usize>,
    by_file: HashMap<String, usize>,
}

fn malformed(src: &str, what: impl std::fmt::Display) -> Error {
    Error::failed(format!("malformed annotations {src}: {what}"))
}

fn parse_tags(v: Option<&Value>) -> std::result::Result<Vec<String>, String> {
    let mut out = Vec::new();
    match v {
        None | Some(Value::Null) => {}
        Some(Value::String(s)) => out.push(s.clone()),
        Some(Value::Array(a)) => {
            for t in a {
                match t {
                    Value::String(s) => out.push(s.clone()),
                    other => return Err(format!("attribute {other} is not a string")),
                }
            }
        }
        Some(Value::Object(m)) => {
            for (k, v) in m {
                match v {
                    Value::Bool(true) => out.push(k.clone()),
                    Value::Number(n) if n.as_f64().is_some_and(|x| x != 0.0) => out.push(k.clone()),
                    Value::String(s) => out.push(format!("{k}={s}")),
                    Value::Bool(false) | Value::Number(_) | Value::Null => {}
                    other => return Err(format!("attribute `{k}` = {other} is not a boolean, number or string")),
                }
            }
        }
        Some(other) => return Err(format!("`attributes` = {other} is not a list, string or object")),
    }
    out.sort();
    out.dedup();
    Ok(out)
}

fn num(v: &Value) -> Option<f64> {
    v.as_f64().filter(|x| x.is_finite())
}

fn bbox4(v: Option<&Value>) -> Option<[f64; 4]> {
    let a = v?.as_array()?;
    if a.len() != 4 {
        return None;
    }
    let b = [num(&a[0])?, num(&a[1])?, num(&a[2])?, num(&a[3])?];
    (b[2] >= 0.0 && b[3] >= 0.0).then_some(b)
}

fn basename(s: &str) -> &str {
    s.rsplit(['/', '\\']).next().unwrap_or(s)
}

fn stem(s: &str) -> &str {
    let b = basename(s);
    match b.rfind('.') {
        Some(i) if i > 0 => &b[..i],
        _ => b,
    }
}

impl Annotations {
    /// Read a COCO annotations file.
    pub fn load(path: &Path) -> Result<Self> {
        let v = crate::json::read(path, "annotations")?;
        Self::parse(&v, &path.display().to_string())
    }

    /// Parse COCO annotations (`images`, `annotations`, optional `categories`).
    pub fn parse(v: &Value, src: &str) -> Result<Self> {
        let obj = v.as_object().ok_or_else(|| malformed(src, "the top level is not an object"))?;
        let imgs = obj.get("images").and_then(Value::as_array).ok_or_else(|| malformed(src, "no `images` list"))?;
        let anns = obj
            .get("annotations")
            .and_then(Value::as_array)
            .ok_or_else(|| malformed(src, "no `annotations` list"))?;
        let mut images = Vec::with_capacity(imgs.len());
        for (i, im) in imgs.iter().enumerate() {
            let id = im.get("id").and_then(ImageId::from_value).ok_or_else(|| malformed(src, format!("images[{i}] has no integer or string `id`")))?;
            let file_name = match im.get("file_name") {
                None | Some(Value::Null) => None,
                Some(Value::String(s)) => Some(s.clone()),
                Some(_) => return Err(malformed(src, format!("images[{i}].file_name is not a string"))),
            };
            let tags = parse_tags(im.get("attributes")).map_err(|e| malformed(src, format!("images[{i}]: {e}")))?;
            images.push(Image { id, file_name, tags });
        }
        images.sort_by(|a, b| a.id.cmp(&b.id));
        let mut index = HashMap::new();
        for (i, im) in images.iter().enumerate() {
            if index.insert(im.id.clone(), i).is_some() {
                return Err(malformed(src, format!("image id {} appears twice", im.id.to_value())));
            }
        }
        let mut by_file = HashMap::new();
        for (i, im) in images.iter().enumerate() {
            if let Some(f) = &im.file_name {
                by_file.entry(basename(f).to_string()).or_insert(i);
                by_file.entry(stem(f).to_string()).or_insert(i);
            }
        }
        let mut boxes = Vec::with_capacity(anns.len());
        for (i, a) in anns.iter().enumerate() {
            let at = |what: &str| malformed(src, format!("annotations[{i}]: {what}"));
            let img_id = a.get("image_id").and_then(ImageId::from_value).ok_or_else(|| at("no integer or string `image_id`"))?;
            let image = *index.get(&img_id).ok_or_else(|| at(&format!("image_id {} is not in `images`", img_id.to_value())))?;
            let category = a.get("category_id").and_then(Value::as_i64).ok_or_else(|| at("no integer `category_id`"))?;
            let bbox = bbox4(a.get("bbox")).ok_or_else(|| at("`bbox` is not [x, y, w, h] with finite numbers and w, h >= 0"))?;
            let area = match a.get("area") {
                None | Some(Value::Null) => bbox[2] * bbox[3],
                Some(v) => num(v).ok_or_else(|| at("`area` is not a finite number"))?,
            };
            let crowd = match a.get("iscrowd") {
                None | Some(Value::Null) => false,
                Some(Value::Bool(b)) => *b,
                Some(v) => v.as_i64().ok_or_else(|| at("`iscrowd` is not 0/1"))? != 0,
            };
            let tags = parse_tags(a.get("attributes")).map_err(|e| at(&e))?;
            boxes.push(GtBox { image, category, bbox, area, crowd, tags });
        }
        let mut categories: Vec<(i64, String)> = Vec::new();
        match obj.get("categories") {
            Some(Value::Array(cats)) => {
                for (i, c) in cats.iter().enumerate() {
                    let id = c.get("id").and_then(Value::as_i64).ok_or_else(|| malformed(src, format!("categories[{i}] has no integer `id`")))?;
                    let name = c.get("name").and_then(Value::as_str).map_or_else(|| id.to_string(), str::to_string);
                    categories.push((id, name));
                }
            }
            None | Some(Value::Null) => {
                let ids: BTreeSet<i64> = boxes.iter().map(|b| b.category).collect();
                categories = ids.into_iter().map(|i| (i, i.to_string())).collect();
            }
            Some(_) => return Err(malformed(src, "`categories` is not a list")),
        }
        categories.sort_by_key(|c| c.0);
        categories.dedup_by_key(|c| c.0);
        Ok(Self { images, boxes, categories, index, by_file })
    }

    /// `file name -> image_id` (base names), for `detect --annotations`.
    pub fn file_ids(&self) -> HashMap<String, Value> {
        self.images
            .iter()
            .filter_map(|im| im.file_name.as_ref().map(|f| (basename(f).to_string(), im.id.to_value())))
            .collect()
    }

    /// The image a result's `image_id` names: the id itself, or for a
    /// string, an image whose file name (or its stem) it is.
    pub fn resolve(&self, id: &Value) -> Option<usize> {
        let key = ImageId::from_value(id)?;
        if let Some(&i) = self.index.get(&key) {
            return Some(i);
        }
        match &key {
            ImageId::Str(s) => self.by_file.get(basename(s)).or_else(|| self.by_file.get(stem(s))).copied(),
            ImageId::Int(_) => None,
        }
    }

    /// Index of an image by its id.
    pub fn image_index(&self, id: &ImageId) -> Option<usize> {
        self.index.get(id).copied()
    }
}

/// Detections read from a results file.
#[derive(Clone, Debug, Default)]
pub struct LoadedDetections {
    pub kept: Vec<DetBox>,
    /// Dropped because score <= [`MIN_SCORE`].
    pub low_score: usize,
}

/// Parse COCO results (a list of `{image_id, category_id, bbox, score}`).
pub fn parse_detections(v: &Value, gt: &Annotations, src: &str) -> Result<LoadedDetections> {
    let bad = |what: String| Error::failed(format!("malformed detections {src}: {what}"));
    let list = v.as_array().ok_or_else(|| bad(String::from("the top level is not a list of results")))?;
    let mut out = LoadedDetections::default();
    for (i, d) in list.iter().enumerate() {
        let idv = d.get("image_id").ok_or_else(|| bad(format!("[{i}] has no `image_id`")))?;
        let image = gt
            .resolve(idv)
            .ok_or_else(|| bad(format!("[{i}]: image_id {idv} is not an image of the annotations (by id or file name)")))?;
        let category = d.get("category_id").and_then(Value::as_i64).ok_or_else(|| bad(format!("[{i}] has no integer `category_id`")))?;
        let bbox = bbox4(d.get("bbox")).ok_or_else(|| bad(format!("[{i}]: `bbox` is not [x, y, w, h] with finite numbers and w, h >= 0")))?;
        let score = d.get("score").and_then(num).ok_or_else(|| bad(format!("[{i}] has no finite `score`")))?;
        if score > MIN_SCORE {
            out.kept.push(DetBox { image, category, bbox, score });
        } else {
            out.low_score += 1;
        }
    }
    Ok(out)
}

/// Read a COCO results file.
pub fn load_detections(path: &Path, gt: &Annotations) -> Result<LoadedDetections> {
    let v = crate::json::read(path, "detections")?;
    parse_detections(&v, gt, &path.display().to_string())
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

/// Precision, recall and F1 at a threshold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OpPoint {
    /// Detections with score >= this are counted (None: none at all).
    pub threshold: Option<f64>,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    pub tp: usize,
    pub fp: usize,
    pub gt: usize,
}

impl OpPoint {
    fn new(threshold: Option<f64>, tp: usize, fp: usize, gt: usize) -> Self {
        let precision = if tp + fp > 0 { tp as f64 / (tp + fp) as f64 } else { 0.0 };
        let recall = if gt > 0 { tp as f64 / gt as f64 } else { 0.0 };
        let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
        Self { threshold, precision, recall, f1, tp, fp, gt }
    }

    /// As JSON.
    pub fn to_json(&self) -> Value {
        json!({
            "threshold": self.threshold.map_or(Value::Null, f64_value),
            "precision": f64_value(self.precision),
            "recall": f64_value(self.recall),
            "f1": f64_value(self.f1),
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.gt.saturating_sub(self.tp),
            "gt": self.gt,
        })
    }
}

/// The pooled (all categories) operating curve of a subset: one point per
/// distinct score, from the highest.
#[derive(Clone, Debug)]
pub struct Curve {
    pub points: Vec<OpPoint>,
    pub gt: usize,
    /// (score, tp) of the non-ignored detections, by descending score.
    pooled: Vec<(f64, bool)>,
}

impl Curve {
    /// Pool the categories of `m`.
    pub fn new(m: &Matched) -> Self {
        let gt = m.per_category.iter().map(|c| c.1).sum();
        let mut pooled: Vec<(f64, bool)> =
            m.per_category.iter().flat_map(|(v, _)| v.iter().filter(|s| !s.ignored).map(|s| (s.score, s.tp))).collect();
        pooled.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut points = Vec::new();
        let (mut tp, mut fp) = (0usize, 0usize);
        for (i, &(s, t)) in pooled.iter().enumerate() {
            if t {
                tp += 1;
            } else {
                fp += 1;
            }
            let last_of_score = pooled.get(i + 1).is_none_or(|n| n.0 != s);
            if last_of_score {
                points.push(OpPoint::new(Some(s), tp, fp, gt));
            }
        }
        Self { points, gt, pooled }
    }

    /// The F1-maximising point (the highest threshold among equals).
    pub fn best_f1(&self) -> OpPoint {
        let mut best = OpPoint::new(None, 0, 0, self.gt);
        for p in &self.points {
            if p.f1 > best.f1 {
                best = *p;
            }
        }
        best
    }

    /// Counting the detections with score >= `t`.
    pub fn at(&self, t: f64) -> OpPoint {
        let (mut tp, mut fp) = (0, 0);
        for &(s, hit) in &self.pooled {
            if s < t {
                break;
            }
            if hit {
                tp += 1;
            } else {
                fp += 1;
            }
        }
        OpPoint::new(Some(t), tp, fp, self.gt)
    }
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
    let curve = Curve::new(&m);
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
        .map(|(((id, name), ap), n)| json!({"id": id, "name": name, "gt": n, "ap50": ap.map_or(Value::Null, f64_value)}))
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

/// The PR curve as CSV: one row per distinct score.
pub fn pr_csv(curve: &Curve) -> String {
    let mut s = String::from("threshold,precision,recall,f1,tp,fp\n");
    for p in &curve.points {
        s.push_str(&format!(
            "{},{},{},{},{},{}\n",
            p.threshold.unwrap_or(f64::NAN),
            p.precision,
            p.recall,
            p.f1,
            p.tp,
            p.fp
        ));
    }
    s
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
    pub threads: usize,
    pub window: Option<crate::frames::Window>,
}

/// Where the detections come from.
#[derive(Clone, Debug)]
pub enum DetSource {
    /// A COCO results file.
    File(PathBuf),
    /// Run the model on the annotated images of a folder.
    Model { weights: PathBuf, images: PathBuf },
}

/// Detect on the annotated images (`images[].file_name` under `dir`).
fn detect_for_eval(gt: &Annotations, weights: &Path, dir: &Path, args: &EvalArgs) -> Result<LoadedDetections> {
    let lm = crate::model_file::load_model(weights)?;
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
        args.threads,
        |ws, i| match jobs.get(i) {
            Some((_, p)) => crate::detect::process_frame(model, ws, p, "eval", &opts),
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
                out.kept.push(DetBox { image: *image, category: i64::from(d.label), bbox: [x0, y0, x1 - x0, y1 - y0], score });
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
        println!("report: {}", p.display());
    }
    if let Some(p) = &args.pr_csv {
        std::fs::write(p, pr_csv(&r.all.curve)).map_err(|e| Error::failed(format!("cannot write {}: {e}", p.display())))?;
        println!("PR curve (CSV): {}", p.display());
    }
    if let Some(p) = &args.pr_png {
        crate::plot::pr_plot(&r).save_png(p)?;
        println!("PR curve (PNG): {}", p.display());
    }
    Ok(r)
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(|| String::from("n/a"), |x| format!("{:.2}", 100.0 * x))
}

fn print_report(gt: &Annotations, r: &EvalReport) {
    let rep = &r.report;
    println!(
        "gaze-detr eval: {} images ({} without targets), {} ground-truth boxes, {} detections (score > {MIN_SCORE}), IoU {IOU_THRESHOLD}",
        gt.images.len(),
        rep["images_without_targets"],
        r.all.gt,
        rep["detections"]
    );
    println!("mAP50 {}", fmt_opt(r.all.map50));
    let op = |name: &str, p: &OpPoint| {
        println!(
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
        println!("  category {id} ({name}): AP50 {}", fmt_opt(*ap));
    }
    let row = |label: &str, v: &Value| {
        let pct = |k: &str| v[k].as_f64().map_or_else(|| String::from("n/a"), |x| format!("{:.2}", 100.0 * x));
        println!("  {label:<28} GT {:<6} mAP50 {:<6} P {:<6} R {:<6} F1 {}", v["gt"], pct("map50"), pct("precision"), pct("recall"), pct("f1"));
    };
    println!("by area (P/R/F1 at the best-F1 threshold):");
    if let Some(m) = rep["by_area"].as_object() {
        for (name, range) in AREA_BINS {
            if let Some(v) = m.get(name) {
                row(&format!("{name} ({range})"), v);
            }
        }
    }
    if let Some(m) = rep["by_attribute"].as_object().filter(|m| !m.is_empty()) {
        println!("by attribute:");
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
  --threads N        frames in parallel with --weights (1)
  --window LO:HI     16-bit frames: linear window (with --weights)";
