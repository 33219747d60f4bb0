//! Priority-supervision targets: the paper's three schemes (section III-C,
//! "Priority-Supervision Schemes") as maps `G_i` on the `Hp x Wp` priority
//! grid plus per-image weights `w_i^pri`, written for the PyTorch training
//! (`golden-tests/reference/train/train.py --priority-targets FILE`).
//!
//! * [`box_derived`]: the size-adaptive anisotropic Gaussian of each box;
//! * [`real_gaze`]: fixation-density maps or fixation points ([`fixations`]
//!   is the input format);
//! * [`pseudo_gaze`]: stage I pools of gaze-box offsets and reliabilities
//!   from paired data, stage II sampling, temporal smoothing, rendering.
//!
//! Conventions shared by all three (README "Priority supervision targets"):
//!
//! * Frame coordinates are pixel-edge coordinates, as COCO boxes: pixel
//!   (i, j) covers [i, i+1) x [j, j+1), a frame spans [0, W] x [0, H].
//! * Grid coordinates: cell (u, v) (row, column) covers
//!   [v, v+1) x [u, u+1) of the grid; the paper's (u, v) in its Gaussian
//!   equations are cell indices, so a frame point (x, y) maps to
//!   `v = x * Wp / W - 0.5`, `u = y * Hp / H - 0.5` (cell centres at
//!   half-integers in edge coordinates). This is also what train.py's
//!   built-in `gaussian_target` does, and what the engine's resize of the
//!   full frame to the model input (spec section 5, a pure scale) followed
//!   by the priority grid amounts to.
//! * Maps are in the un-augmented frame geometry. A horizontal flip of the
//!   frame is the map flipped along its columns (`v -> Wp - 1 - v` is
//!   exactly `x -> W - x` under the mapping above), which the training
//!   script applies itself.
//! * Weight 0 frames (target-absent, no valid gaze) carry the uniform map
//!   `1 / (Hp * Wp)`: the loss ignores them through the weight, and a
//!   uniform map stays a distribution (no `log 0` or `0 / 0` for a
//!   consumer that does not mask), as train.py's built-in target does.

pub mod box_derived;
pub mod fixations;
pub mod pseudo_gaze;
pub mod real_gaze;

use std::collections::HashMap;
use std::fmt;
use std::path::Path;

use safetensors::tensor::Dtype;
use serde_json::{json, Value};

use crate::coco::ImageId;
use crate::dump::{write_stages, Stage};

/// Why targets could not be made: bad input, never a panic.
#[derive(Clone, Debug, PartialEq)]
pub enum TargetError {
    /// The annotations hold no image.
    EmptyAnnotations,
    /// A field is missing or has the wrong type.
    Malformed(String),
    /// A coordinate, size or parameter is NaN or infinite.
    NonFinite { image: String, what: String },
    /// A box does not overlap its frame.
    BoxOutsideFrame { image: String, bbox: [f64; 4], width: f64, height: f64 },
    /// An option out of its range.
    BadParameter(String),
    /// The fixation file is malformed or does not match the annotations.
    Fixations(String),
    /// Pseudo-gaze stage I found no valid paired observation at all.
    EmptyPool,
}

impl fmt::Display for TargetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::EmptyAnnotations => f.write_str("the annotations hold no image"),
            Self::Malformed(m) => write!(f, "malformed annotations: {m}"),
            Self::NonFinite { image, what } => write!(f, "image {image}: {what} is not a finite number"),
            Self::BoxOutsideFrame { image, bbox, width, height } => {
                write!(f, "image {image}: box {bbox:?} (x, y, w, h) does not overlap the {width}x{height} frame")
            }
            Self::BadParameter(m) => f.write_str(m),
            Self::Fixations(m) => write!(f, "fixations: {m}"),
            Self::EmptyPool => {
                f.write_str("pseudo-gaze stage I: the paired data hold no frame with a box and a valid gaze descriptor")
            }
        }
    }
}

impl std::error::Error for TargetError {}

impl From<TargetError> for crate::Error {
    fn from(e: TargetError) -> Self {
        match e {
            TargetError::BadParameter(m) => crate::Error::usage(m),
            other => crate::Error::failed(other.to_string()),
        }
    }
}

/// Shorthand.
pub type TResult<T> = std::result::Result<T, TargetError>;

/// The priority grid, `h` rows x `w` columns (the model's: 64 x 64).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    pub h: usize,
    pub w: usize,
}

/// Largest grid side accepted (a 1024 x 1024 map is 4 MiB per image).
pub const MAX_GRID: usize = 1024;

impl Grid {
    /// The model's priority grid (spec section 2).
    pub const DEFAULT: Self = Self { h: 64, w: 64 };

    /// A grid of `h x w` cells, both within 1..=[`MAX_GRID`].
    pub fn new(h: usize, w: usize) -> TResult<Self> {
        if !(1..=MAX_GRID).contains(&h) || !(1..=MAX_GRID).contains(&w) {
            return Err(TargetError::BadParameter(format!("grid {h}x{w}: each side must be within 1..={MAX_GRID}")));
        }
        Ok(Self { h, w })
    }

    /// Parse `HxW`.
    pub fn parse(s: &str) -> TResult<Self> {
        let bad = || TargetError::BadParameter(format!("--grid: `{s}` is not HxW (e.g. 64x64)"));
        let (a, b) = s.trim().split_once(['x', 'X']).ok_or_else(bad)?;
        Self::new(a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?)
    }

    /// Cells in the grid.
    pub fn cells(&self) -> usize {
        self.h * self.w
    }

    /// The uniform map (weight-0 frames).
    pub fn uniform(&self) -> Vec<f64> {
        vec![1.0 / self.cells() as f64; self.cells()]
    }
}

/// A frame point (x, y), pixel-edge coordinates, in grid cell-index
/// coordinates (v, u): `v = x * Wp / W - 0.5` (module docs).
pub fn to_grid(grid: Grid, width: f64, height: f64, x: f64, y: f64) -> (f64, f64) {
    (x * grid.w as f64 / width - 0.5, y * grid.h as f64 / height - 0.5)
}

/// The normalised anisotropic Gaussian on the grid (the paper's G^box,
/// G^real and G^pseudo equations): `exp(-(v - cv)^2 / (2 sv^2) - (u - cu)^2
/// / (2 su^2)) / Z`, centre (cv, cu) in cell-index coordinates, spreads in
/// cells. Computed in f64. A centre so far off the grid that every cell
/// underflows is an error (never a 0/0 map).
pub fn gaussian(grid: Grid, (cv, cu): (f64, f64), (sv, su): (f64, f64)) -> TResult<Vec<f64>> {
    if !(cv.is_finite() && cu.is_finite() && sv.is_finite() && su.is_finite()) || sv <= 0.0 || su <= 0.0 {
        return Err(TargetError::BadParameter(format!(
            "Gaussian centre ({cv}, {cu}) and spreads ({sv}, {su}) must be finite, spreads > 0"
        )));
    }
    // Separable: the 2-D map is the outer product of two 1-D profiles.
    let prof = |n: usize, c: f64, s: f64| -> Vec<f64> {
        (0..n).map(|i| (-(i as f64 - c).powi(2) / (2.0 * s * s)).exp()).collect()
    };
    let (pv, pu) = (prof(grid.w, cv, sv), prof(grid.h, cu, su));
    let z: f64 = pv.iter().sum::<f64>() * pu.iter().sum::<f64>();
    if !(z.is_finite() && z > 0.0) {
        return Err(TargetError::BadParameter(format!(
            "Gaussian centre ({cv:.1}, {cu:.1}) lies too far off the {}x{} grid for spread ({sv}, {su})",
            grid.h, grid.w
        )));
    }
    Ok(pu.iter().flat_map(|a| pv.iter().map(move |b| a * b / z)).collect())
}

/// Several normalised maps combined the way train.py combines boxes: the
/// mean of the maps, normalised again (the paper defines one box per frame
/// and is silent on several; the mean gives each target the same mass).
pub fn mean_map(grid: Grid, maps: &[Vec<f64>]) -> Vec<f64> {
    if maps.is_empty() {
        return grid.uniform();
    }
    let mut out = vec![0.0; grid.cells()];
    for m in maps {
        for (o, v) in out.iter_mut().zip(m) {
            *o += v;
        }
    }
    let s: f64 = out.iter().sum();
    if s > 0.0 && s.is_finite() {
        out.iter_mut().for_each(|v| *v /= s);
        out
    } else {
        grid.uniform()
    }
}

/// One ground-truth box of a frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameBox {
    /// COCO [x, y, w, h], pixel-edge coordinates.
    pub bbox: [f64; 4],
    /// The annotation's `track_id`, if any (pseudo-gaze smoothing state).
    pub track: Option<i64>,
}

impl FrameBox {
    /// Centre (x, y).
    pub fn centre(&self) -> (f64, f64) {
        (self.bbox[0] + 0.5 * self.bbox[2], self.bbox[1] + 0.5 * self.bbox[3])
    }
}

/// The frames grouped into sequences by their `seq` (a frame without one is
/// a sequence of its own), in order of first appearance: (key, [(time,
/// frame index)]) sorted by time, then index; the time is the image's
/// `frame`, else its position among its sequence's frames.
pub fn sequences(frames: &[Frame]) -> Vec<(String, Vec<(i64, usize)>)> {
    let mut seqs: Vec<(String, Vec<(i64, usize)>)> = Vec::new();
    let mut by_key: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    for (i, f) in frames.iter().enumerate() {
        let key = f.seq.clone().unwrap_or_else(|| format!("image:{i}"));
        let k = *by_key.entry(key.clone()).or_insert_with(|| {
            seqs.push((key, Vec::new()));
            seqs.len() - 1
        });
        if let Some(s) = seqs.get_mut(k) {
            let t = f.frame.unwrap_or(s.1.len() as i64);
            s.1.push((t, i));
        }
    }
    for (_, list) in &mut seqs {
        list.sort_by_key(|&(t, i)| (t, i));
    }
    seqs
}

/// One image of the annotations with what the targets need.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub id: ImageId,
    pub width: f64,
    pub height: f64,
    /// The image's `seq` (sequence), if any: number or string.
    pub seq: Option<String>,
    /// The image's `frame` index within its sequence, if any.
    pub frame: Option<i64>,
    /// In annotation order.
    pub boxes: Vec<FrameBox>,
}

impl Frame {
    /// The id as text (messages).
    pub fn name(&self) -> String {
        self.id.to_value().to_string()
    }

    /// Finite sizes, finite boxes with w, h >= 0, each overlapping the frame.
    pub fn validate(&self) -> TResult<()> {
        let nf = |what: &str| TargetError::NonFinite { image: self.name(), what: what.to_string() };
        if !(self.width.is_finite() && self.height.is_finite()) {
            return Err(nf("width/height"));
        }
        if self.width <= 0.0 || self.height <= 0.0 {
            return Err(TargetError::Malformed(format!("image {}: width and height must be > 0", self.name())));
        }
        for b in &self.boxes {
            if !b.bbox.iter().all(|v| v.is_finite()) {
                return Err(nf("bbox"));
            }
            let [x, y, w, h] = b.bbox;
            if w < 0.0 || h < 0.0 {
                return Err(TargetError::Malformed(format!("image {}: bbox {:?} has w or h < 0", self.name(), b.bbox)));
            }
            // A box must overlap the frame (a degenerate w = 0 or h = 0 box
            // inside it counts): its centre then lies at most half a box
            // outside, one spread from the grid, so no map underflows.
            if x > self.width || y > self.height || x + w < 0.0 || y + h < 0.0 {
                return Err(TargetError::BoxOutsideFrame {
                    image: self.name(),
                    bbox: b.bbox,
                    width: self.width,
                    height: self.height,
                });
            }
        }
        Ok(())
    }
}

fn malformed(what: impl Into<String>) -> TargetError {
    TargetError::Malformed(what.into())
}

/// `seq` as text: an integer or a string (anything else is malformed).
fn seq_key(v: Option<&Value>, i: usize) -> TResult<Option<String>> {
    match v {
        None | Some(Value::Null) => Ok(None),
        Some(Value::Number(n)) if n.is_i64() => Ok(Some(n.to_string())),
        Some(Value::String(s)) => Ok(Some(format!("s:{s}"))),
        Some(other) => Err(malformed(format!("images[{i}].seq = {other} is not an integer or string"))),
    }
}

/// The images of COCO annotations (in file order: the order of the output)
/// with their boxes (every category; crowd boxes too).
pub fn frames_from_coco(v: &Value) -> TResult<Vec<Frame>> {
    let imgs = v.get("images").and_then(Value::as_array).ok_or_else(|| malformed("no `images` list"))?;
    let anns = v.get("annotations").and_then(Value::as_array).ok_or_else(|| malformed("no `annotations` list"))?;
    if imgs.is_empty() {
        return Err(TargetError::EmptyAnnotations);
    }
    let mut frames = Vec::with_capacity(imgs.len());
    let mut index = HashMap::new();
    for (i, im) in imgs.iter().enumerate() {
        let id = match im.get("id") {
            Some(Value::Number(n)) if n.is_i64() => ImageId::Int(n.as_i64().unwrap_or_default()),
            Some(Value::String(s)) => ImageId::Str(s.clone()),
            _ => return Err(malformed(format!("images[{i}] has no integer or string `id`"))),
        };
        let dim = |k: &str| {
            im.get(k).and_then(Value::as_f64).ok_or_else(|| malformed(format!("images[{i}] has no numeric `{k}`")))
        };
        let (width, height) = (dim("width")?, dim("height")?);
        let frame = match im.get("frame") {
            None | Some(Value::Null) => None,
            Some(f) => Some(f.as_i64().ok_or_else(|| malformed(format!("images[{i}].frame is not an integer")))?),
        };
        if index.insert(id.clone(), frames.len()).is_some() {
            return Err(malformed(format!("image id {} appears twice", id.to_value())));
        }
        frames.push(Frame { id, width, height, seq: seq_key(im.get("seq"), i)?, frame, boxes: Vec::new() });
    }
    for (i, a) in anns.iter().enumerate() {
        let id = match a.get("image_id") {
            Some(Value::Number(n)) if n.is_i64() => ImageId::Int(n.as_i64().unwrap_or_default()),
            Some(Value::String(s)) => ImageId::Str(s.clone()),
            _ => return Err(malformed(format!("annotations[{i}] has no integer or string `image_id`"))),
        };
        let k = *index
            .get(&id)
            .ok_or_else(|| malformed(format!("annotations[{i}]: image_id {} is not in `images`", id.to_value())))?;
        let arr = a
            .get("bbox")
            .and_then(Value::as_array)
            .filter(|b| b.len() == 4)
            .ok_or_else(|| malformed(format!("annotations[{i}]: `bbox` is not [x, y, w, h]")))?;
        let mut bbox = [0.0; 4];
        for (o, e) in bbox.iter_mut().zip(arr) {
            *o = e.as_f64().ok_or_else(|| malformed(format!("annotations[{i}]: `bbox` holds a non-number")))?;
        }
        let track = a.get("track_id").and_then(Value::as_i64);
        if let Some(f) = frames.get_mut(k) {
            f.boxes.push(FrameBox { bbox, track });
        }
    }
    for f in &frames {
        f.validate()?;
    }
    Ok(frames)
}

/// Read COCO annotations from a file.
pub fn load_frames(path: &Path) -> crate::Result<Vec<Frame>> {
    let v = crate::json::read(path, "annotations")?;
    frames_from_coco(&v).map_err(|e| crate::Error::from(e).context(path.display()))
}

/// The targets of a set of frames, in the frames' order.
#[derive(Clone, Debug, PartialEq)]
pub struct Targets {
    pub grid: Grid,
    pub ids: Vec<ImageId>,
    /// `[N, Hp, Wp]` row-major, each map summing to 1.
    pub maps: Vec<f32>,
    /// `[N]` in 0..=1.
    pub weights: Vec<f32>,
}

impl Targets {
    /// Empty targets on `grid`.
    pub fn new(grid: Grid) -> Self {
        Self { grid, ids: Vec::new(), maps: Vec::new(), weights: Vec::new() }
    }

    /// Append one image's map (f64, converted to f32) and weight.
    pub fn push(&mut self, id: ImageId, map: &[f64], weight: f64) {
        self.ids.push(id);
        self.maps.extend(map.iter().map(|&v| v as f32));
        self.weights.push(weight.clamp(0.0, 1.0) as f32);
    }

    /// Map `i` (a slice of `Hp * Wp`).
    pub fn map(&self, i: usize) -> &[f32] {
        let n = self.grid.cells();
        self.maps.get(i * n..(i + 1) * n).unwrap_or(&[])
    }

    /// Write the safetensors file train.py reads: `maps` f32 `[N, Hp, Wp]`,
    /// `weights` f32 `[N]`; metadata `format`, `scheme`, `grid` ("HxW"),
    /// `image_ids` (a JSON list, the annotation file's image order),
    /// `params` (JSON) and `absent_map` ("uniform").
    pub fn write(&self, path: &Path, scheme: &str, params: &Value) -> crate::Result<()> {
        let n = self.ids.len();
        let stages = [
            Stage {
                name: "maps".into(),
                dtype: Dtype::F32,
                shape: vec![n, self.grid.h, self.grid.w],
                bytes: self.maps.iter().flat_map(|v| v.to_le_bytes()).collect(),
            },
            Stage {
                name: "weights".into(),
                dtype: Dtype::F32,
                shape: vec![n],
                bytes: self.weights.iter().flat_map(|v| v.to_le_bytes()).collect(),
            },
        ];
        let ids: Vec<Value> = self.ids.iter().map(ImageId::to_value).collect();
        let meta: HashMap<String, String> = [
            ("format", FORMAT.to_string()),
            ("scheme", scheme.to_string()),
            ("grid", format!("{}x{}", self.grid.h, self.grid.w)),
            ("image_ids", Value::from(ids).to_string()),
            ("params", params.to_string()),
            ("absent_map", "uniform".to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        write_stages(&stages, meta, path)
    }
}

/// The output file's `format` metadata.
pub const FORMAT: &str = "gaze-detr-priority-targets/1";

/// Which scheme (paper section III-C).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scheme {
    Box,
    RealGaze,
    PseudoGaze,
}

impl Scheme {
    /// Parse `box` / `real-gaze` / `pseudo-gaze`.
    pub fn parse(s: &str) -> TResult<Self> {
        match s {
            "box" | "box-derived" => Ok(Self::Box),
            "real-gaze" | "gaze" => Ok(Self::RealGaze),
            "pseudo-gaze" | "pseudo" => Ok(Self::PseudoGaze),
            other => {
                Err(TargetError::BadParameter(format!("--scheme: `{other}` is not box, real-gaze or pseudo-gaze")))
            }
        }
    }

    /// The name written into the output's metadata.
    pub fn name(self) -> &'static str {
        match self {
            Self::Box => "box-derived",
            Self::RealGaze => "real-gaze",
            Self::PseudoGaze => "pseudo-gaze",
        }
    }
}

/// What `gaze-detr priority-targets` was asked to do.
#[derive(Clone, Debug)]
pub struct PriorityArgs {
    pub annotations: std::path::PathBuf,
    pub scheme: Scheme,
    pub out: std::path::PathBuf,
    pub grid: Grid,
    /// Real-gaze: fixations of the annotated frames.
    pub fixations: Option<std::path::PathBuf>,
    pub sigma_g: f64,
    /// Pseudo-gaze stage I: paired annotations + fixations.
    pub paired: Option<(std::path::PathBuf, std::path::PathBuf)>,
    pub pseudo: pseudo_gaze::PseudoParams,
    pub pool: pseudo_gaze::PoolParams,
}

/// Run `priority-targets`: read, build, write; returns the targets.
pub fn run(args: &PriorityArgs) -> crate::Result<Targets> {
    let frames = load_frames(&args.annotations)?;
    let (targets, params) = match args.scheme {
        Scheme::Box => (box_derived::targets(&frames, args.grid)?, json!({})),
        Scheme::RealGaze => {
            let path = args
                .fixations
                .as_ref()
                .ok_or_else(|| crate::Error::usage("--scheme real-gaze needs --fixations FILE.json"))?;
            let fix = fixations::load(path)?;
            let t = real_gaze::targets(&frames, &fix, args.grid, args.sigma_g)?;
            (t, json!({"sigma_g": args.sigma_g, "fixations_simulated": fix.simulated}))
        }
        Scheme::PseudoGaze => {
            let (pa, pf) = args.paired.as_ref().ok_or_else(|| {
                crate::Error::usage(
                    "--scheme pseudo-gaze needs --paired-annotations A.json and --paired-fixations F.json",
                )
            })?;
            let pframes = load_frames(pa)?;
            let pfix = fixations::load(pf)?;
            let pools = pseudo_gaze::Pools::build(&pframes, &pfix, &args.pool)?;
            let t = pseudo_gaze::targets(&frames, &pools, args.grid, &args.pseudo)?;
            (
                t,
                json!({
                    "rho": args.pseudo.rho, "max_gap": args.pseudo.max_gap, "sigma_p": args.pseudo.sigma_p,
                    "seed": args.pseudo.seed, "size_bins": args.pool.edges, "min_pool": args.pool.min_pool,
                    "pool_sizes": pools.sizes(), "global_pool": pools.global.len(),
                    "paired_fixations_simulated": pfix.simulated,
                }),
            )
        }
    };
    targets.write(&args.out, args.scheme.name(), &params)?;
    let present = targets.weights.iter().filter(|&&w| w > 0.0).count();
    crate::outln!(
        "{}: {} maps ({}x{}), {} with weight > 0 -> {}",
        args.scheme.name(),
        targets.ids.len(),
        args.grid.h,
        args.grid.w,
        present,
        args.out.display()
    );
    Ok(targets)
}

/// Usage of `gaze-detr priority-targets`.
pub const USAGE: &str = "\
usage: gaze-detr priority-targets --annotations GT.json --out TARGETS.safetensors
           [--scheme box|real-gaze|pseudo-gaze] [--grid HxW]
           [--fixations FIX.json] [--sigma-g S]                      (real-gaze)
           [--paired-annotations A.json --paired-fixations F.json]   (pseudo-gaze, stage I)
           [--size-bins A1,A2,..] [--min-pool N] [--rho R] [--max-gap N] [--sigma-p S] [--seed N]

Priority-supervision maps for training (paper section III-C), one per image of
GT.json in its order: TARGETS.safetensors holds `maps` f32 [N, Hp, Wp] (each
sums to 1) and `weights` f32 [N]; its metadata holds `image_ids` (JSON).
  box          size-adaptive anisotropic Gaussian per box, sigma = max(1.5,
               0.5 * Hp * h / H) (x alike), mean over boxes; weight 1, or 0 on
               target-absent frames (uniform map)
  real-gaze    from FIX.json (README: fixation JSON): its fixation-density map,
               else its fixations (Gaussian sigma_g per fixation, duration-
               weighted), else its gaze descriptor; weight 1, 0 without valid
               gaze or target
  pseudo-gaze  stage I: size-binned pools of gaze-box offsets and reliabilities
               from the paired data; stage II: one sample per box of GT.json,
               smoothed along each sequence (rho, state kept across gaps <=
               max-gap frames), Gaussian sigma_p; weight = sampled reliability
--grid 64x64 (the model's priority grid), --sigma-g 8 and --sigma-p 8 (grid
cells), --size-bins 100,400 (box area in px^2), --min-pool 10, --rho 0.45,
--max-gap 5, --seed 0. The horizontal flip of augmentation is the map flipped
along its columns (the training script's business).";

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failure stops with its message
    use super::*;

    #[test]
    fn grid_mapping_and_parse() {
        let g = Grid::parse("64x32").unwrap();
        assert_eq!((g.h, g.w), (64, 32));
        // x = W / 2 is the boundary between cells 15 and 16 of a 32-wide grid.
        assert_eq!(to_grid(g, 640.0, 512.0, 320.0, 0.0), (15.5, -0.5));
        assert!(Grid::parse("0x4").is_err() && Grid::parse("64").is_err() && Grid::parse("2000x4").is_err());
    }

    #[test]
    fn gaussian_is_normalised_and_centred() {
        let g = Grid::new(9, 11).unwrap();
        let m = gaussian(g, (5.0, 4.0), (1.5, 1.0)).unwrap();
        assert!((m.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        // Hand-computed: cell (4, 6) is one column from the centre:
        // ratio to the peak exp(-1 / (2 * 1.5^2)) = 0.800737.
        assert!((m[4 * 11 + 6] / m[4 * 11 + 5] - 0.800_737_4).abs() < 1e-6);
        assert!(gaussian(g, (f64::NAN, 0.0), (1.0, 1.0)).is_err());
        assert!(gaussian(g, (1e6, 0.0), (1.0, 1.0)).is_err());
    }

    #[test]
    fn coco_input_errors_are_typed() {
        let e = frames_from_coco(&json!({"images": [], "annotations": []}));
        assert_eq!(e, Err(TargetError::EmptyAnnotations));
        let one = |bbox: Value| {
            json!({"images": [{"id": 1, "width": 100, "height": 80}],
                   "annotations": [{"image_id": 1, "bbox": bbox}]})
        };
        assert!(matches!(frames_from_coco(&one(json!([200, 10, 5, 5]))), Err(TargetError::BoxOutsideFrame { .. })));
        assert!(matches!(frames_from_coco(&one(json!([10, 10, -5, 5]))), Err(TargetError::Malformed(_))));
        assert!(matches!(frames_from_coco(&one(json!([10, "a", 5, 5]))), Err(TargetError::Malformed(_))));
        assert!(matches!(
            frames_from_coco(&json!({"images": [{"id": 1}], "annotations": []})),
            Err(TargetError::Malformed(_))
        ));
        let ok = frames_from_coco(&one(json!([98, 10, 5, 5]))).unwrap();
        assert_eq!(ok[0].boxes[0].bbox, [98.0, 10.0, 5.0, 5.0]);
        // NaN cannot come from JSON; a library caller's frame is checked.
        let mut f = ok[0].clone();
        f.boxes[0].bbox[1] = f64::NAN;
        assert!(matches!(f.validate(), Err(TargetError::NonFinite { .. })));
    }
}
