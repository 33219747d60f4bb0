//! The fixation JSON format (README "Priority supervision targets"): per
//! annotated image, fixation points, an optional frame-level gaze descriptor
//! (the paper's `g_i = (x, y, v, s)`) and an optional fixation-density map,
//! all frame-aligned (the frame's pixel-edge coordinates, before any
//! resize or flip).
//!
//! ```json
//! {"format": "gaze-detr-fixations/1", "simulated": false, "frame_ms": 300,
//!  "frames": [{"image_id": 17,
//!              "fixations": [{"x": 312.5, "y": 140.0, "duration_ms": 180}],
//!              "gaze": {"x": 312.5, "y": 140.0, "valid": true, "strength": 0.6},
//!              "density": {"width": 64, "height": 51, "values": [0.0, ...]}}]}
//! ```
//!
//! Every key of a frame but `image_id` is optional. Without `gaze`, the
//! descriptor is derived from the fixations (the paper does not say how its
//! descriptor is made): the longest fixation's point, valid, strength = its
//! duration / `frame_ms` (1 when either is unknown). A frame listed with
//! nothing usable, or not listed, has no valid gaze.

use std::collections::HashMap;
use std::path::Path;

use serde_json::Value;

use super::{TResult, TargetError};
use crate::coco::ImageId;

/// The `format` value written (and accepted when present).
pub const FORMAT: &str = "gaze-detr-fixations/1";

/// Largest density map accepted (cells), so a bad file cannot ask for
/// unbounded memory (a 4096 x 4096 map).
pub const MAX_DENSITY_CELLS: usize = 1 << 24;

/// One fixation: frame point and dwell duration (ms), if known.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fixation {
    pub x: f64,
    pub y: f64,
    pub duration_ms: Option<f64>,
}

/// The paper's frame-level gaze descriptor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Descriptor {
    pub x: f64,
    pub y: f64,
    /// The validity flag `v`.
    pub valid: bool,
    /// The gaze strength `s`.
    pub strength: f64,
}

impl Descriptor {
    /// The paper's reliability `r = clip(v * s, 0, 1)`.
    pub fn reliability(&self) -> f64 {
        (if self.valid { self.strength } else { 0.0 }).clamp(0.0, 1.0)
    }
}

/// A fixation-density map spanning the whole frame, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Density {
    pub width: usize,
    pub height: usize,
    pub values: Vec<f64>,
}

/// What the fixation file holds for one image.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameGaze {
    pub fixations: Vec<Fixation>,
    /// The explicit descriptor, if the file has one.
    pub gaze: Option<Descriptor>,
    pub density: Option<Density>,
}

impl FrameGaze {
    /// The explicit descriptor, else the one derived from the fixations
    /// (module docs), else none.
    pub fn descriptor(&self, frame_ms: Option<f64>) -> Option<Descriptor> {
        if self.gaze.is_some() {
            return self.gaze;
        }
        let mut best: Option<Fixation> = None;
        for f in &self.fixations {
            let d = f.duration_ms.unwrap_or(0.0);
            if best.is_none_or(|b| d > b.duration_ms.unwrap_or(0.0)) {
                best = Some(*f);
            }
        }
        let b = best?;
        let strength = match (b.duration_ms, frame_ms) {
            (Some(d), Some(t)) if t > 0.0 => d / t,
            _ => 1.0,
        };
        Some(Descriptor { x: b.x, y: b.y, valid: true, strength })
    }
}

/// A fixation file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Fixations {
    /// True when the file says its gaze is simulated (informational).
    pub simulated: bool,
    pub frame_ms: Option<f64>,
    pub frames: HashMap<ImageId, FrameGaze>,
}

impl Fixations {
    /// The descriptor of an image (see [`FrameGaze::descriptor`]).
    pub fn descriptor(&self, id: &ImageId) -> Option<Descriptor> {
        self.frames.get(id).and_then(|g| g.descriptor(self.frame_ms))
    }
}

fn bad(m: impl Into<String>) -> TargetError {
    TargetError::Fixations(m.into())
}

fn finite(v: Option<&Value>, what: &str) -> TResult<f64> {
    match v {
        Some(x) => x.as_f64().filter(|x| x.is_finite()).ok_or_else(|| bad(format!("{what} is not a finite number"))),
        None => Err(bad(format!("{what} is missing"))),
    }
}

fn image_id(v: Option<&Value>, at: &str) -> TResult<ImageId> {
    match v {
        Some(Value::Number(n)) if n.is_i64() => Ok(ImageId::Int(n.as_i64().unwrap_or_default())),
        Some(Value::String(s)) => Ok(ImageId::Str(s.clone())),
        _ => Err(bad(format!("{at} has no integer or string `image_id`"))),
    }
}

/// Parse a fixation file's JSON.
pub fn parse(v: &Value) -> TResult<Fixations> {
    let obj = v.as_object().ok_or_else(|| bad("the top level is not an object"))?;
    if let Some(f) = obj.get("format") {
        if f.as_str() != Some(FORMAT) {
            return Err(bad(format!("format {f} is not \"{FORMAT}\"")));
        }
    }
    let simulated = obj.get("simulated").and_then(Value::as_bool).unwrap_or(false);
    let frame_ms = match obj.get("frame_ms") {
        None | Some(Value::Null) => None,
        Some(x) => Some(finite(Some(x), "frame_ms")?).filter(|&t| t > 0.0),
    };
    let list = obj.get("frames").and_then(Value::as_array).ok_or_else(|| bad("no `frames` list"))?;
    let mut frames = HashMap::with_capacity(list.len());
    for (i, fr) in list.iter().enumerate() {
        let at = format!("frames[{i}]");
        let id = image_id(fr.get("image_id"), &at)?;
        let mut g = FrameGaze::default();
        if let Some(fx) = fr.get("fixations") {
            let arr = fx.as_array().ok_or_else(|| bad(format!("{at}.fixations is not a list")))?;
            for (j, p) in arr.iter().enumerate() {
                let at = format!("{at}.fixations[{j}]");
                let duration_ms = match p.get("duration_ms") {
                    None | Some(Value::Null) => None,
                    d => {
                        let d = finite(d, &format!("{at}.duration_ms"))?;
                        if d < 0.0 {
                            return Err(bad(format!("{at}.duration_ms is negative")));
                        }
                        Some(d)
                    }
                };
                g.fixations.push(Fixation {
                    x: finite(p.get("x"), &format!("{at}.x"))?,
                    y: finite(p.get("y"), &format!("{at}.y"))?,
                    duration_ms,
                });
            }
        }
        if let Some(d) = fr.get("gaze").filter(|d| !d.is_null()) {
            let at = format!("{at}.gaze");
            let valid = d.get("valid").and_then(Value::as_bool).unwrap_or(true);
            // An invalid descriptor may carry no point at all.
            let (x, y) = if valid {
                (finite(d.get("x"), &format!("{at}.x"))?, finite(d.get("y"), &format!("{at}.y"))?)
            } else {
                (0.0, 0.0)
            };
            let strength = match d.get("strength") {
                None | Some(Value::Null) => 1.0,
                s => finite(s, &format!("{at}.strength"))?,
            };
            g.gaze = Some(Descriptor { x, y, valid, strength });
        }
        if let Some(d) = fr.get("density").filter(|d| !d.is_null()) {
            let at = format!("{at}.density");
            let dim = |k: &str| {
                d.get(k)
                    .and_then(Value::as_u64)
                    .filter(|&n| n > 0)
                    .map(|n| n as usize)
                    .ok_or_else(|| bad(format!("{at}.{k} is not a positive integer")))
            };
            let (w, h) = (dim("width")?, dim("height")?);
            if w.saturating_mul(h) > MAX_DENSITY_CELLS {
                return Err(bad(format!("{at}: {w}x{h} is more than {MAX_DENSITY_CELLS} cells")));
            }
            let vals =
                d.get("values").and_then(Value::as_array).ok_or_else(|| bad(format!("{at}.values is not a list")))?;
            if vals.len() != w * h {
                return Err(bad(format!("{at}: {} values for {w}x{h}", vals.len())));
            }
            let values = vals
                .iter()
                .map(|x| x.as_f64().filter(|x| x.is_finite()))
                .collect::<Option<Vec<f64>>>()
                .ok_or_else(|| bad(format!("{at}.values holds a non-number")))?;
            g.density = Some(Density { width: w, height: h, values });
        }
        if frames.insert(id.clone(), g).is_some() {
            return Err(bad(format!("image_id {} is listed twice", id.to_value())));
        }
    }
    Ok(Fixations { simulated, frame_ms, frames })
}

/// Read a fixation file.
pub fn load(path: &Path) -> crate::Result<Fixations> {
    let v = crate::json::read(path, "fixations")?;
    parse(&v).map_err(|e| crate::Error::from(e).context(path.display()))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failure stops with its message
    use super::*;
    use serde_json::json;

    #[test]
    fn parse_and_derive_the_descriptor() {
        let f = parse(&json!({"format": FORMAT, "frame_ms": 300, "frames": [
            {"image_id": 1, "fixations": [{"x": 10, "y": 5, "duration_ms": 100}, {"x": 40, "y": 8, "duration_ms": 150}]},
            {"image_id": "b", "gaze": {"valid": false}},
            {"image_id": 3, "gaze": {"x": 1, "y": 2, "strength": 1.7}}]}))
        .unwrap();
        let d = f.descriptor(&ImageId::Int(1)).unwrap();
        assert_eq!((d.x, d.y, d.valid), (40.0, 8.0, true));
        assert!((d.strength - 0.5).abs() < 1e-12 && (d.reliability() - 0.5).abs() < 1e-12);
        assert_eq!(f.descriptor(&ImageId::Str("b".into())).unwrap().reliability(), 0.0);
        assert_eq!(f.descriptor(&ImageId::Int(3)).unwrap().reliability(), 1.0);
        assert_eq!(f.descriptor(&ImageId::Int(9)), None);
    }

    #[test]
    fn bad_files_are_typed_errors() {
        for v in [
            json!([]),
            json!({"frames": 3}),
            json!({"format": "other", "frames": []}),
            json!({"frames": [{"fixations": []}]}),
            json!({"frames": [{"image_id": 1, "fixations": [{"x": 1}]}]}),
            json!({"frames": [{"image_id": 1, "fixations": [{"x": 1, "y": 1, "duration_ms": -3}]}]}),
            json!({"frames": [{"image_id": 1, "density": {"width": 2, "height": 2, "values": [1, 2, 3]}}]}),
            json!({"frames": [{"image_id": 1, "density": {"width": 100000, "height": 100000, "values": []}}]}),
            json!({"frames": [{"image_id": 1}, {"image_id": 1}]}),
        ] {
            assert!(matches!(parse(&v), Err(TargetError::Fixations(_))), "{v}");
        }
    }
}
