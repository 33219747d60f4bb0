//! SIMULATED observers: fixations made up from the ground-truth boxes, so
//! the real-gaze and pseudo-gaze schemes of [`crate::priority_targets`] can
//! run end to end where no eye-tracking data exists (none does here). They
//! are not human gaze and say nothing about how people search thermal
//! frames; files written here carry `"simulated": true`.
//!
//! The model, one observer per sequence (COCO `seq`; an image without one
//! is a sequence of its own), frames viewed in `frame` order for
//! `frame_ms` each:
//! * the observer is *searching* or *tracking* one target (its `track_id`,
//!   else its box index);
//! * searching: search saccades to points uniform over the frame, dwell
//!   `search_ms + Exp(search_extra_ms)`; after each search fixation the
//!   observer finds one of the frame's targets (chosen uniformly) with
//!   probability `p_find + p_find_size * min(1, sqrt(w h) / 16)` (larger
//!   targets are found sooner) and tracks it from the next fixation;
//! * tracking: fixations at the box centre plus a per-sequence bias
//!   (`N(0, bias)` box widths / heights, drawn once per observer) plus
//!   scatter `N(0, 0.15 max(w, h) + scatter_px)`, dwell `target_ms +
//!   Exp(target_extra_ms)`; the target is lost when it is absent from a
//!   frame, or with probability `p_lose` at the start of a frame;
//! * a saccade takes `saccade_ms`; the last fixation of a frame is cut at
//!   the frame's end; points are clipped to the frame;
//! * with probability `p_blink` a frame has no gaze (`valid: false`);
//! * the frame-level descriptor is the longest fixation, strength = its
//!   duration / `frame_ms` (long on-target dwells are reliable, short
//!   search fixations are not).
//!
//! Deterministic from the seed: SplitMix64 ([`crate::synth_sequences::Rng`])
//! with one stream per sequence (FNV-1a of its key), exponential draws by
//! inversion, normal draws by Box-Muller.

use serde_json::{json, Value};

use crate::json::f64_value;
use crate::priority_targets::fixations::FORMAT;
use crate::priority_targets::{Frame, FrameBox};
use crate::synth_sequences::Rng;

/// The observer model's parameters (module docs; times in ms, sizes px).
#[derive(Clone, Debug, PartialEq)]
pub struct ObserverModel {
    pub frame_ms: f64,
    pub saccade_ms: f64,
    pub search_ms: f64,
    pub search_extra_ms: f64,
    pub target_ms: f64,
    pub target_extra_ms: f64,
    pub p_find: f64,
    pub p_find_size: f64,
    pub p_lose: f64,
    pub p_blink: f64,
    /// Per-sequence bias, in box sizes.
    pub bias: f64,
    pub scatter_px: f64,
}

impl Default for ObserverModel {
    fn default() -> Self {
        Self {
            frame_ms: 300.0,
            saccade_ms: 30.0,
            search_ms: 80.0,
            search_extra_ms: 100.0,
            target_ms: 150.0,
            target_extra_ms: 150.0,
            p_find: 0.15,
            p_find_size: 0.35,
            p_lose: 0.05,
            p_blink: 0.03,
            bias: 0.25,
            scatter_px: 1.5,
        }
    }
}

fn exp(rng: &mut Rng, mean: f64) -> f64 {
    -mean * (1.0 - rng.unit()).ln()
}

/// FNV-1a (64-bit) of a key: the sequence's stream id.
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

fn track_of(k: usize, b: &FrameBox) -> i64 {
    b.track.unwrap_or(k as i64)
}

/// One fixation: x, y, duration.
type Fix = (f64, f64, f64);

/// Simulate every frame; the fixation file's JSON (frames in the given order).
pub fn simulate(frames: &[Frame], model: &ObserverModel, seed: u64) -> Value {
    let mut out: Vec<Value> = vec![Value::Null; frames.len()];
    for (key, list) in &crate::priority_targets::sequences(frames) {
        let mut rng = Rng::new(seed, fnv1a(key));
        let bias = [model.bias * rng.normal(), model.bias * rng.normal()];
        let mut tracking: Option<i64> = None;
        for &(_, i) in list.iter() {
            let Some(f) = frames.get(i) else { continue };
            if rng.unit() < model.p_blink {
                out[i] = json!({"image_id": f.id.to_value(), "fixations": [], "gaze": {"valid": false}});
                continue;
            }
            if tracking.is_some() && rng.unit() < model.p_lose {
                tracking = None;
            }
            let mut fixes: Vec<Fix> = Vec::new();
            let mut time = 0.0;
            while time < model.frame_ms {
                let target = tracking.and_then(|tr| f.boxes.iter().enumerate().find(|(k, b)| track_of(*k, b) == tr));
                if target.is_none() {
                    tracking = None;
                }
                let (x, y, d) = match target {
                    Some((_, b)) => {
                        let (cx, cy) = b.centre();
                        let sd = 0.15 * b.bbox[2].max(b.bbox[3]) + model.scatter_px;
                        (
                            cx + bias[0] * b.bbox[2] + sd * rng.normal(),
                            cy + bias[1] * b.bbox[3] + sd * rng.normal(),
                            model.target_ms + exp(&mut rng, model.target_extra_ms),
                        )
                    }
                    None => (
                        rng.uniform(0.0, f.width),
                        rng.uniform(0.0, f.height),
                        model.search_ms + exp(&mut rng, model.search_extra_ms),
                    ),
                };
                let d = d.min(model.frame_ms - time);
                fixes.push((x.clamp(0.0, f.width), y.clamp(0.0, f.height), d));
                time += d + model.saccade_ms;
                if tracking.is_none() && !f.boxes.is_empty() {
                    let k = ((rng.unit() * f.boxes.len() as f64) as usize).min(f.boxes.len() - 1);
                    if let Some(b) = f.boxes.get(k) {
                        let p = model.p_find + model.p_find_size * ((b.bbox[2] * b.bbox[3]).sqrt() / 16.0).min(1.0);
                        if rng.unit() < p {
                            tracking = Some(track_of(k, b));
                        }
                    }
                }
            }
            let longest = fixes.iter().copied().fold(None::<Fix>, |a, x| match a {
                Some(a) if a.2 >= x.2 => Some(a),
                _ => Some(x),
            });
            let gaze = longest.map_or(json!({"valid": false}), |(x, y, d)| {
                json!({"x": f64_value(x), "y": f64_value(y), "valid": true, "strength": f64_value(d / model.frame_ms)})
            });
            let list: Vec<Value> = fixes
                .iter()
                .map(|&(x, y, d)| json!({"x": f64_value(x), "y": f64_value(y), "duration_ms": f64_value(d)}))
                .collect();
            out[i] = json!({"image_id": f.id.to_value(), "fixations": list, "gaze": gaze});
        }
    }
    json!({
        "format": FORMAT,
        "simulated": true,
        "observer_model": "engine-std simulated_observers (SIMULATED, not human gaze): search saccades uniform over \
                           the frame until a target is found, then biased, scattered fixations on it",
        "seed": seed,
        "frame_ms": f64_value(model.frame_ms),
        "frames": out,
    })
}

/// What `gaze-detr simulate-fixations` was asked to do.
#[derive(Clone, Debug)]
pub struct SimulateArgs {
    pub annotations: std::path::PathBuf,
    pub out: std::path::PathBuf,
    pub seed: u64,
    pub model: ObserverModel,
}

/// Run `simulate-fixations`.
pub fn run(args: &SimulateArgs) -> crate::Result<()> {
    let frames = crate::priority_targets::load_frames(&args.annotations)?;
    let v = simulate(&frames, &args.model, args.seed);
    let text = v.to_string();
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .map_err(|e| crate::Error::failed(format!("cannot create {}: {e}", parent.display())))?;
    }
    std::fs::write(&args.out, text + "\n")
        .map_err(|e| crate::Error::failed(format!("cannot write {}: {e}", args.out.display())))?;
    crate::outln!("SIMULATED fixations for {} images -> {}", frames.len(), args.out.display());
    Ok(())
}

/// Usage of `gaze-detr simulate-fixations`.
pub const USAGE: &str = "\
usage: gaze-detr simulate-fixations --annotations GT.json --out FIX.json [--seed N] [--frame-ms T]

SIMULATED observers (no real gaze): per sequence, search saccades over the
frame until a target is found, then biased, scattered fixations on it, with
dwell-time, loss and blink distributions (README \"Priority supervision
targets\"). Writes a fixation JSON file marked \"simulated\": true, for
`gaze-detr priority-targets --scheme real-gaze|pseudo-gaze`. Deterministic
from --seed (default 0); --frame-ms 300 is the viewing time per frame.";

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failure stops with its message
    use super::*;
    use crate::coco::ImageId;
    use crate::priority_targets::fixations::parse;

    fn seq(n: i64) -> Vec<Frame> {
        (0..n)
            .map(|t| Frame {
                id: ImageId::Int(t + 1),
                width: 640.0,
                height: 512.0,
                seq: Some("0".into()),
                frame: Some(t),
                boxes: if t == 3 {
                    vec![]
                } else {
                    vec![FrameBox { bbox: [300.0, 200.0, 20.0, 12.0], track: Some(4) }]
                },
            })
            .collect()
    }

    #[test]
    fn deterministic_labelled_and_mostly_on_target() {
        let frames = seq(60);
        let m = ObserverModel::default();
        let a = simulate(&frames, &m, 9);
        assert_eq!(a, simulate(&frames, &m, 9));
        assert_ne!(a, simulate(&frames, &m, 10));
        assert_eq!(a["simulated"], true);
        let fix = parse(&a).unwrap();
        assert_eq!(fix.frames.len(), 60);
        // Every frame's fixations fill at most its viewing time; after the
        // search phase most descriptors fall near the target (310, 206).
        let mut near = 0;
        for f in &frames {
            let g = &fix.frames[&f.id];
            let total: f64 = g.fixations.iter().map(|p| p.duration_ms.unwrap()).sum();
            assert!(total <= m.frame_ms + 1e-9);
            if let Some(d) = fix.descriptor(&f.id).filter(|d| d.valid) {
                assert!((0.0..=1.0).contains(&d.strength));
                near += usize::from((d.x - 310.0).abs() < 25.0 && (d.y - 206.0).abs() < 25.0);
            }
        }
        assert!(near > 30, "{near} of 60 frames fixate the target");
    }
}
