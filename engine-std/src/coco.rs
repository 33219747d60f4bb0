//! COCO files: annotations (images, boxes, categories, attribute tags) and
//! results lists (`{image_id, category_id, bbox, score}`), read field by
//! field with a message naming what is wrong. `detect` writes results,
//! `eval` reads both.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use engine_core::Detection;
use serde_json::{json, Value};

use crate::error::{Error, Result};
use crate::json::f32_value;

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
        let anns =
            obj.get("annotations").and_then(Value::as_array).ok_or_else(|| malformed(src, "no `annotations` list"))?;
        let mut images = Vec::with_capacity(imgs.len());
        for (i, im) in imgs.iter().enumerate() {
            let id = im
                .get("id")
                .and_then(ImageId::from_value)
                .ok_or_else(|| malformed(src, format!("images[{i}] has no integer or string `id`")))?;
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
            let img_id =
                a.get("image_id").and_then(ImageId::from_value).ok_or_else(|| at("no integer or string `image_id`"))?;
            let image =
                *index.get(&img_id).ok_or_else(|| at(&format!("image_id {} is not in `images`", img_id.to_value())))?;
            let category =
                a.get("category_id").and_then(Value::as_i64).ok_or_else(|| at("no integer `category_id`"))?;
            let bbox = bbox4(a.get("bbox"))
                .ok_or_else(|| at("`bbox` is not [x, y, w, h] with finite numbers and w, h >= 0"))?;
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
                    let id = c
                        .get("id")
                        .and_then(Value::as_i64)
                        .ok_or_else(|| malformed(src, format!("categories[{i}] has no integer `id`")))?;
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

/// Parse COCO results (a list of `{image_id, category_id, bbox, score}`)
/// against the annotations they refer to.
pub fn parse_results(v: &Value, gt: &Annotations, src: &str) -> Result<Vec<DetBox>> {
    let bad = |what: String| Error::failed(format!("malformed detections {src}: {what}"));
    let list = v.as_array().ok_or_else(|| bad(String::from("the top level is not a list of results")))?;
    let mut out = Vec::with_capacity(list.len());
    for (i, d) in list.iter().enumerate() {
        let idv = d.get("image_id").ok_or_else(|| bad(format!("[{i}] has no `image_id`")))?;
        let image = gt.resolve(idv).ok_or_else(|| {
            bad(format!("[{i}]: image_id {idv} is not an image of the annotations (by id or file name)"))
        })?;
        let category = d
            .get("category_id")
            .and_then(Value::as_i64)
            .ok_or_else(|| bad(format!("[{i}] has no integer `category_id`")))?;
        let bbox = bbox4(d.get("bbox"))
            .ok_or_else(|| bad(format!("[{i}]: `bbox` is not [x, y, w, h] with finite numbers and w, h >= 0")))?;
        let score = d.get("score").and_then(num).ok_or_else(|| bad(format!("[{i}] has no finite `score`")))?;
        out.push(DetBox { image, category, bbox, score });
    }
    Ok(out)
}

/// Read a COCO results file.
pub fn load_results(path: &Path, gt: &Annotations) -> Result<Vec<DetBox>> {
    let v = crate::json::read(path, "detections")?;
    parse_results(&v, gt, &path.display().to_string())
}

/// One COCO result entry (`bbox` as [x, y, w, h] in frame pixels) of an
/// engine detection.
pub fn result_entry(image_id: &Value, d: &Detection) -> Value {
    let [x0, y0, x1, y1] = d.bbox;
    json!({
        "image_id": image_id,
        "category_id": d.label,
        "bbox": [f32_value(x0), f32_value(y0), f32_value(x1 - x0), f32_value(y1 - y0)],
        "score": f32_value(d.score),
    })
}
