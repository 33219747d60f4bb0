//! The shipped (trained) demo model: the engine's detections on the shipped
//! example frames equal the PyTorch model's (`expected.torch.json`, written
//! by golden-tests/reference/train/make_demo.py from the checkpoint the file
//! was converted from): same PAQI gate decision and peak cells, every
//! detection paired by label with IoU >= 0.999 and |score diff| <= 1e-4.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: failures should stop with their message

use std::path::Path;

use engine_core::{infer, Model, Workspace};
use engine_std::frames::FramePixels;

fn iou(a: [f32; 4], b: [f32; 4]) -> f64 {
    let [ax0, ay0, ax1, ay1] = a.map(f64::from);
    let [bx0, by0, bx1, by1] = b.map(f64::from);
    let iw = (ax1.min(bx1) - ax0.max(bx0)).max(0.0);
    let ih = (ay1.min(by1) - ay0.max(by0)).max(0.0);
    let inter = iw * ih;
    let union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

#[test]
fn demo_model_matches_pytorch_on_the_example_frames() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let bytes = std::fs::read(dir.join("gaze-detr-demo-m4.safetensors")).unwrap();
    let model = Model::from_bytes(&bytes).unwrap();
    let mut ws = Workspace::new(&model);
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.torch.json")).unwrap()).unwrap();
    let frames = expected["frames"].as_object().unwrap();
    assert!(frames.len() >= 6, "expected at least 6 example frames");
    let (mut worst_iou, mut worst_score) = (1.0f64, 0.0f64);
    for (name, e) in frames {
        let pixels = FramePixels::load(&dir.join("frames").join(name)).unwrap();
        let out = infer(&model, &mut ws, &pixels.frame()).unwrap();
        let gate = out.gate.expect("the demo model has PAQI");
        assert_eq!(i64::from(gate.accepted), e["paqi_accepted"].as_i64().unwrap(), "{name}: gate decision");
        for (p, ep) in out.peaks.iter().zip(e["paqi_peaks"].as_array().unwrap()) {
            let ep: Vec<f64> = ep.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_eq!((f64::from(p.x), f64::from(p.y)), (ep[0], ep[1]), "{name}: PAQI peak cell");
            assert!((f64::from(p.value) - ep[2]).abs() <= 1e-6 + 1e-4 * ep[2], "{name}: peak value");
        }
        let scores = e["scores"].as_array().unwrap();
        let labels = e["labels"].as_array().unwrap();
        let boxes = e["boxes_xyxy"].as_array().unwrap();
        assert_eq!(out.detections.len(), scores.len(), "{name}: detection count");
        let mut used = vec![false; out.detections.len()];
        for ((s, l), b) in scores.iter().zip(labels).zip(boxes) {
            let s = s.as_f64().unwrap();
            let l = l.as_u64().unwrap() as u32;
            let b: Vec<f32> = b.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
            let b = [b[0], b[1], b[2], b[3]];
            let best = out
                .detections
                .iter()
                .enumerate()
                .filter(|(i, d)| !used[*i] && d.label == l)
                .map(|(i, d)| (i, iou(d.bbox, b), (f64::from(d.score) - s).abs()))
                .max_by(|a, b| (a.1 - a.2).total_cmp(&(b.1 - b.2)))
                .unwrap_or_else(|| panic!("{name}: no engine detection left for label {l}"));
            used[best.0] = true;
            worst_iou = worst_iou.min(best.1);
            worst_score = worst_score.max(best.2);
        }
    }
    println!("demo model vs PyTorch: min IoU {worst_iou}, max |score diff| {worst_score:e}");
    assert!(worst_iou >= 0.999, "min IoU {worst_iou}");
    assert!(worst_score <= 1e-4, "max score diff {worst_score}");
}

/// The f16 conversion of the same checkpoint (`gaze-detr-demo-m4.f16.safetensors`)
/// against the f32 file, engine against engine (spec section 7's f16
/// criterion on a trained model): the same PAQI gate decision and peak
/// cells on every frame, and each of the f32 path's top detections (its best
/// 3, and every one above the CLI's 0.3 threshold: what a user is shown) has
/// an f16 detection of the same label with IoU >= 0.95 and |score
/// difference| <= 0.01.
#[test]
fn demo_model_f16_matches_f32_on_the_example_frames() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let f32_bytes = std::fs::read(dir.join("gaze-detr-demo-m4.safetensors")).unwrap();
    let f16_bytes = std::fs::read(dir.join("gaze-detr-demo-m4.f16.safetensors")).unwrap();
    assert!(
        f16_bytes.len() as f64 <= 0.52 * f32_bytes.len() as f64,
        "f16 file {} vs f32 {}",
        f16_bytes.len(),
        f32_bytes.len()
    );
    let m32 = Model::from_bytes(&f32_bytes).unwrap();
    let m16 = Model::from_bytes(&f16_bytes).unwrap();
    assert_eq!(m16.config().dtype, engine_core::format::WeightDtype::F16);
    let (mut w32, mut w16) = (Workspace::new(&m32), Workspace::new(&m16));
    let mut names: Vec<_> = std::fs::read_dir(dir.join("frames")).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    let (mut worst_iou, mut worst_score, mut checked) = (1.0f64, 0.0f64, 0usize);
    for path in &names {
        let pixels = FramePixels::load(path).unwrap();
        let a = infer(&m32, &mut w32, &pixels.frame()).unwrap();
        let a_dets = a.detections.to_vec();
        let (a_gate, a_peaks) = (a.gate, a.peaks.to_vec());
        let b = infer(&m16, &mut w16, &pixels.frame()).unwrap();
        let name = path.file_name().unwrap().to_string_lossy();
        assert_eq!(a_gate.map(|g| g.accepted), b.gate.map(|g| g.accepted), "{name}: gate decision");
        let cells = |p: &[engine_core::Peak]| p.iter().map(|p| (p.x, p.y)).collect::<Vec<_>>();
        assert_eq!(cells(&a_peaks), cells(b.peaks), "{name}: PAQI peak cells");
        let mut used = vec![false; b.detections.len()];
        for (k, d) in a_dets.iter().enumerate().take_while(|(k, d)| *k < 3 || d.score >= 0.3) {
            let best = b
                .detections
                .iter()
                .enumerate()
                .filter(|(i, e)| !used[*i] && e.label == d.label)
                .map(|(i, e)| (i, iou(e.bbox, d.bbox), (f64::from(e.score) - f64::from(d.score)).abs()))
                .filter(|m| m.1 >= 0.95 && m.2 <= 0.01)
                .max_by(|x, y| x.1.total_cmp(&y.1))
                .unwrap_or_else(|| panic!("{name}: f32 detection {k} (score {}) has no f16 partner with IoU >= 0.95 and |score diff| <= 0.01", d.score));
            used[best.0] = true;
            worst_iou = worst_iou.min(best.1);
            worst_score = worst_score.max(best.2);
            checked += 1;
        }
    }
    println!(
        "demo model f16 vs f32: {checked} top detections, min IoU {worst_iou:.4}, max |score diff| {worst_score:.2e}"
    );
}

/// The shipped model detects (issue 20): on the example frames, against
/// their COCO ground truth (`annotations.json`, boxes by the generator's
/// 10%-of-peak rule, independent of the model), the detections a user is
/// shown (score >= the CLI's 0.3) find most targets at IoU >= 0.5, and the
/// target-absent frames stay quiet. The bounds are below what the model
/// does (README "Demo model"), so a retrained model that detects as well
/// passes, and a model that does not detect fails (the first demo model,
/// issue 9's, finds 1 of these 11 targets with 8 false detections).
/// Bounds of `demo_model_finds_the_annotated_targets`: the shipped model
/// finds 7 of the 11 targets with 2 false detections, none on a
/// target-absent frame (the three models shipped before it: 6, 2 and none;
/// 6, 2 and one; 5, 3 and none).
const MIN_RECALL_PERCENT: usize = 40;
const MAX_FALSE: usize = 5;
const MAX_FALSE_ON_ABSENT: usize = 1;

#[test]
fn demo_model_finds_the_annotated_targets() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
    let bytes = std::fs::read(dir.join("gaze-detr-demo-m4.safetensors")).unwrap();
    let model = Model::from_bytes(&bytes).unwrap();
    let mut ws = Workspace::new(&model);
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("annotations.json")).unwrap()).unwrap();
    let (mut targets, mut found, mut false_dets, mut absent_false) = (0usize, 0usize, 0usize, 0usize);
    for im in gt["images"].as_array().unwrap() {
        let id = im["id"].as_u64().unwrap();
        let name = im["file_name"].as_str().unwrap();
        let boxes: Vec<[f32; 4]> = gt["annotations"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|a| a["image_id"].as_u64() == Some(id))
            .map(|a| {
                let b: Vec<f32> = a["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
                [b[0], b[1], b[0] + b[2], b[1] + b[3]]
            })
            .collect();
        let pixels = FramePixels::load(&dir.join("frames").join(name)).unwrap();
        let out = infer(&model, &mut ws, &pixels.frame()).unwrap();
        let mut matched = vec![false; boxes.len()];
        for d in out.detections.iter().filter(|d| d.score >= 0.3) {
            let best = (0..boxes.len())
                .filter(|&k| !matched[k])
                .max_by(|&a, &b| iou(d.bbox, boxes[a]).total_cmp(&iou(d.bbox, boxes[b])));
            match best {
                Some(k) if iou(d.bbox, boxes[k]) >= 0.5 => matched[k] = true,
                _ => {
                    false_dets += 1;
                    if boxes.is_empty() {
                        absent_false += 1;
                    }
                }
            }
        }
        targets += boxes.len();
        found += matched.iter().filter(|m| **m).count();
        println!("{name}: {} of {} targets found", matched.iter().filter(|m| **m).count(), boxes.len());
    }
    println!("demo model: {found} of {targets} targets found, {false_dets} false detections ({absent_false} on target-absent frames)");
    assert!(targets >= 8, "the example frames carry {targets} targets");
    assert!(found * 100 >= targets * MIN_RECALL_PERCENT, "{found} of {targets} targets found");
    assert!(false_dets <= MAX_FALSE, "{false_dets} false detections");
    assert!(absent_false <= MAX_FALSE_ON_ABSENT, "{absent_false} false detections on target-absent frames");
}
