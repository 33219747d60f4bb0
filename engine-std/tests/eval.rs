//! `gaze-detr eval` against pycocotools (committed fixture made by
//! tests/data/eval/make_eval_fixture.py), its output files, and the
//! agreement of `--weights --images` with `detect` + `--detections`.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::*;
use serde_json::{json, Value};

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn near(what: &str, got: &Value, want: &Value) {
    match (got.as_f64(), want.as_f64()) {
        (Some(g), Some(w)) => assert!((g - w).abs() <= 1e-4, "{what}: {g} vs pycocotools {w}"),
        _ => assert!(got.is_null() && want.is_null(), "{what}: {got} vs pycocotools {want}"),
    }
}

#[test]
fn matches_pycocotools() {
    let d = eval_dir();
    let exp = read_json(&d.join("expected.json"));
    let out = tmp("eval_pycoco");
    let (report, csv, png) = (out.join("report.json"), out.join("pr.csv"), out.join("pr.png"));
    let run = gaze_detr(&[
        "eval".into(),
        "--annotations".into(),
        s(&d.join("annotations.json")),
        "--detections".into(),
        s(&d.join("detections.json")),
        "--threshold".into(),
        exp["fixed_threshold"].to_string(),
        "--report".into(),
        s(&report),
        "--pr-csv".into(),
        s(&csv),
        "--pr-png".into(),
        s(&png),
    ])
    .ok();
    assert!(run.stdout.contains("mAP50"), "{}", run.stdout);
    let r = read_json(&report);
    near("map50", &r["map50"], &exp["map50"]);
    for c in r["per_category"].as_array().unwrap() {
        let id = c["id"].to_string();
        near(&format!("category {id} AP50"), &c["ap50"], &exp["per_category"][&id]);
    }
    assert_eq!(r["gt"], exp["gt"]);
    assert_eq!(r["detections"], exp["detections_kept"]);
    assert_eq!(r["detections_dropped_low_score"], exp["detections_dropped_low_score"]);
    // Operating points (pycocotools' matches, pooled).
    for k in ["threshold", "precision", "recall", "f1"] {
        near(&format!("best F1 {k}"), &r["best_f1"][k], &exp["best_f1"][k]);
        near(&format!("{k} (top level)"), &r[k], &exp["best_f1"][k]);
        near(&format!("at --threshold {k}"), &r["at_threshold"][k], &exp["at_threshold"][k]);
    }
    for k in ["tp", "fp"] {
        assert_eq!(r["best_f1"][k], exp["best_f1"][k], "best F1 {k}");
        assert_eq!(r["at_threshold"][k], exp["at_threshold"][k], "at threshold {k}");
    }
    // Area bins.
    for bin in ["small", "medium", "large"] {
        let (g, w) = (&r["by_area"][bin], &exp["by_area"][bin]);
        near(&format!("{bin} mAP50"), &g["map50"], &w["map50"]);
        assert_eq!(g["gt"], w["gt"], "{bin} gt");
        for k in ["precision", "recall", "f1"] {
            near(&format!("{bin} {k}"), &g["at_best_f1_threshold"][k], &w["at_best_f1_threshold"][k]);
        }
        assert_eq!(g["at_best_f1_threshold"]["tp"], w["at_best_f1_threshold"]["tp"], "{bin} tp");
        assert_eq!(g["at_best_f1_threshold"]["fp"], w["at_best_f1_threshold"]["fp"], "{bin} fp");
    }
    // Image-level attributes.
    let attrs = exp["by_attribute"].as_object().unwrap();
    assert!(!attrs.is_empty());
    for (tag, w) in attrs {
        let g = &r["by_attribute"][tag];
        near(&format!("{tag} mAP50"), &g["map50"], &w["map50"]);
        assert_eq!(g["gt"], w["gt"], "{tag} gt");
        assert_eq!(g["images"], w["images"], "{tag} images");
        assert_eq!(g["level"], "image");
    }
    // The annotation-level tag is reported too.
    assert_eq!(r["by_attribute"]["truncated"]["level"], "annotation");
    // The fixture exercises what it says it does.
    assert!(num(&r["images_without_targets"]) >= 3.0);

    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("threshold,precision,recall,f1,tp,fp"));
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|x| x.parse().unwrap()).collect()).collect();
    assert!(rows.len() > 10);
    assert!(rows.windows(2).all(|w| w[0][0] > w[1][0]), "thresholds strictly decreasing");
    let best = rows.iter().map(|r| r[3]).fold(0.0, f64::max);
    near("CSV best F1", &json!(best), &exp["best_f1"]["f1"]);
    assert_eq!(image::image_dimensions(&png).unwrap(), (720, 600));
}

/// Annotations for the two fixture frames from frames.json (their targets),
/// plus an image without targets (a copy of the 8-bit frame).
fn frames_annotations(dir: &std::path::Path) -> std::path::PathBuf {
    let meta = read_json(&frames_dir().join("frames.json"));
    let images_dir = dir.join("images");
    std::fs::create_dir_all(&images_dir).unwrap();
    let mut images = Vec::new();
    let mut anns = Vec::new();
    for (i, f) in meta["frames"].as_array().unwrap().iter().enumerate() {
        let file = f["file"].as_str().unwrap();
        std::fs::copy(frames_dir().join(file), images_dir.join(file)).unwrap();
        let id = i as i64 + 1;
        images.push(json!({"id": id, "file_name": file, "width": f["width"], "height": f["height"],
                           "attributes": if i == 0 { json!(["sky"]) } else { json!([]) }}));
        for t in f["targets"].as_array().unwrap() {
            let b: Vec<f64> = t["box"].as_array().unwrap().iter().map(num).collect();
            let (w, h) = (b[2] - b[0], b[3] - b[1]);
            anns.push(json!({"id": anns.len() + 1, "image_id": id, "category_id": 1, "bbox": [b[0], b[1], w, h],
                             "area": w * h, "iscrowd": 0, "attributes": [t["kind"]]}));
        }
    }
    std::fs::copy(frame(THERMAL8), images_dir.join("empty.png")).unwrap();
    images.push(json!({"id": 100, "file_name": "empty.png"}));
    let gt = json!({"images": images, "annotations": anns, "categories": [{"id": 0, "name": "c0"}, {"id": 1, "name": "uav"}]});
    let p = dir.join("gt.json");
    std::fs::write(&p, gt.to_string()).unwrap();
    p
}

#[test]
fn weights_and_images_equal_detect_then_detections() {
    let dir = tmp("eval_model");
    let gt = frames_annotations(&dir);
    let w = weights("tiny_m4");
    let images = dir.join("images");
    let direct = dir.join("direct.json");
    gaze_detr(&[
        "eval".into(),
        "--annotations".into(),
        s(&gt),
        "--weights".into(),
        s(&w),
        "--images".into(),
        s(&images),
        "--report".into(),
        s(&direct),
        "--threads".into(),
        "2".into(),
    ])
    .ok();
    // detect at the protocol's floor, image ids as file stems (no --annotations).
    let dets = dir.join("dets.json");
    gaze_detr(&[
        "detect".into(),
        "--weights".into(),
        s(&w),
        s(&images),
        "--threshold".into(),
        "0.001".into(),
        "--json".into(),
        s(&dets),
        "--out-dir".into(),
        s(&dir.join("out")),
    ])
    .ok();
    let via = dir.join("via.json");
    gaze_detr(&[
        "eval".into(),
        "--annotations".into(),
        s(&gt),
        "--detections".into(),
        s(&dets),
        "--report".into(),
        s(&via),
    ])
    .ok();
    let (a, b) = (read_json(&direct), read_json(&via));
    for k in ["map50", "precision", "recall", "f1", "threshold", "gt", "detections", "images", "images_without_targets"]
    {
        assert_eq!(a[k], b[k], "{k}");
    }
    assert_eq!(a["by_area"], b["by_area"]);
    assert_eq!(a["by_attribute"], b["by_attribute"]);
    assert_eq!(a["images"], 3);
    assert_eq!(a["images_without_targets"], 1);
    assert!(a["by_attribute"]["sky"]["level"] == "image" && a["by_attribute"]["warm"]["level"] == "annotation");
}
