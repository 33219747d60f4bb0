//! `gaze-detr priority-targets` and `gaze-detr simulate-fixations` end to
//! end on synthetic sequences (engine-std `synth_sequences`): box-derived
//! targets, SIMULATED observers' fixations through the real-gaze and the
//! pseudo-gaze schemes, the output file's layout, determinism, and bad
//! input as error messages with the right exit status.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;

use common::*;
use engine_std::synth_sequences::Sequence;
use serde_json::{json, Value};

const W: usize = 320;
const H: usize = 256;
const FRAMES: usize = 20;

/// COCO annotations of sequences `seqs` of seed 11 (boxes from the
/// generator's truth, `seq`, `frame` and `track_id` as gen_sequences writes).
fn annotations(seqs: std::ops::Range<u64>) -> Value {
    let (mut images, mut anns) = (Vec::new(), Vec::new());
    for s in seqs {
        let seq = Sequence::new(11, s, W, H, FRAMES, true);
        for t in 0..FRAMES {
            let id = images.len() + 1;
            images.push(
                json!({"id": id, "file_name": format!("s{s}_f{t}.png"), "width": W, "height": H, "seq": s, "frame": t}),
            );
            for b in seq.frame(t).truth {
                let [x0, y0, x1, y1] = b.bbox;
                anns.push(json!({"id": anns.len() + 1, "image_id": id, "category_id": 1,
                                 "bbox": [x0, y0, x1 - x0, y1 - y0], "track_id": s * 10 + u64::from(b.target)}));
            }
        }
    }
    json!({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "uav"}]})
}

/// (maps [N][64*64], weights, image ids, metadata) of an output file.
type TargetsFile = (Vec<Vec<f32>>, Vec<f32>, Vec<Value>, std::collections::HashMap<String, String>);

fn read_targets(p: &Path) -> TargetsFile {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let maps = st.tensor("maps").unwrap();
    assert_eq!(maps.dtype(), safetensors::Dtype::F32);
    let shape = maps.shape().to_vec();
    assert_eq!(&shape[1..], &[64, 64]);
    let f32s = |b: &[u8]| b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<f32>>();
    let all = f32s(maps.data());
    let maps: Vec<Vec<f32>> = all.chunks(64 * 64).map(<[f32]>::to_vec).collect();
    let weights = f32s(st.tensor("weights").unwrap().data());
    assert_eq!(weights.len(), shape[0]);
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let ids: Vec<Value> = serde_json::from_str::<Value>(&meta["image_ids"]).unwrap().as_array().unwrap().clone();
    (maps, weights, ids, meta)
}

/// (row, column) of a map's largest cell.
fn peak(m: &[f32]) -> (f64, f64) {
    let mut best = 0;
    for (i, &v) in m.iter().enumerate() {
        if v > m[best] {
            best = i;
        }
    }
    ((best / 64) as f64, (best % 64) as f64)
}

/// Box centres of each image, in grid coordinates (u, v).
fn centres(coco: &Value) -> Vec<Vec<(f64, f64)>> {
    let n = coco["images"].as_array().unwrap().len();
    let mut out = vec![Vec::new(); n];
    for a in coco["annotations"].as_array().unwrap() {
        let b: Vec<f64> = a["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let (cx, cy) = (b[0] + b[2] / 2.0, b[1] + b[3] / 2.0);
        out[a["image_id"].as_u64().unwrap() as usize - 1]
            .push((cy * 64.0 / H as f64 - 0.5, cx * 64.0 / W as f64 - 0.5));
    }
    out
}

fn write(p: &Path, v: &Value) {
    std::fs::write(p, v.to_string()).unwrap();
}

#[test]
fn box_derived_maps_peak_at_the_box_centres() {
    let d = tmp("priority_box");
    let coco = annotations(0..3);
    write(&d.join("gt.json"), &coco);
    let out = d.join("box.safetensors");
    let r = gaze_detr(&["priority-targets", "--annotations", &s(&d.join("gt.json")), "--out", &s(&out)]).ok();
    assert!(r.stdout.contains("box-derived: 60 maps"), "{}", r.stdout);
    let (maps, weights, ids, meta) = read_targets(&out);
    assert_eq!(meta["format"], "gaze-detr-priority-targets/1");
    assert_eq!((meta["scheme"].as_str(), meta["grid"].as_str()), ("box-derived", "64x64"));
    assert_eq!(ids, (1..=60).map(Value::from).collect::<Vec<_>>(), "annotation order");
    let cs = centres(&coco);
    let mut single = 0;
    for (i, (m, &w)) in maps.iter().zip(&weights).enumerate() {
        let sum: f64 = m.iter().map(|&v| f64::from(v)).sum();
        assert!((sum - 1.0).abs() < 1e-4, "map {i} sums to {sum}");
        assert_eq!(w, if cs[i].is_empty() { 0.0 } else { 1.0 });
        if let [(cu, cv)] = cs[i][..] {
            let (pu, pv) = peak(m);
            let (eu, ev) = (cu.round().clamp(0.0, 63.0), cv.round().clamp(0.0, 63.0));
            assert!((pu - eu).abs() <= 1.0 && (pv - ev).abs() <= 1.0, "image {i}: peak {pu},{pv} centre {cu},{cv}");
            single += 1;
        }
    }
    assert!(single > 20, "{single} single-target frames");
    // The file is made like any other (under the umask), not owner-only as
    // a temporary file would leave it; and no partial file stays behind.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let plain = d.join("plain.txt");
        write(&plain, &json!(1));
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&out), mode(&plain), "targets file mode");
    }
    assert!(!d.join("box.safetensors.partial").exists());
}

#[test]
fn simulated_gaze_through_real_and_pseudo_gaze() {
    let d = tmp("priority_gaze");
    let paired = annotations(0..4);
    let train = annotations(4..8);
    let (pa, ta, fix) = (d.join("paired.json"), d.join("train.json"), d.join("fix.json"));
    write(&pa, &paired);
    write(&ta, &train);
    let r = gaze_detr(&["simulate-fixations", "--annotations", &s(&pa), "--out", &s(&fix), "--seed", "3"]).ok();
    assert!(r.stdout.contains("SIMULATED"), "{}", r.stdout);
    let fixv = read_json(&fix);
    assert_eq!(fixv["simulated"], true);

    // Real gaze on the paired frames themselves.
    let real = d.join("real.safetensors");
    gaze_detr(&[
        "priority-targets",
        "--annotations",
        &s(&pa),
        "--scheme",
        "real-gaze",
        "--fixations",
        &s(&fix),
        "--out",
        &s(&real),
    ])
    .ok();
    let (maps, weights, _, meta) = read_targets(&real);
    assert!(meta["params"].contains("\"fixations_simulated\":true"), "{}", meta["params"]);
    let cs = centres(&paired);
    let (mut on, mut n) = (0, 0);
    for (i, (m, &w)) in maps.iter().zip(&weights).enumerate() {
        let blink = fixv["frames"][i]["gaze"]["valid"] == false;
        if cs[i].is_empty() || blink {
            assert_eq!(w, 0.0, "image {i}: no target or no gaze");
            continue;
        }
        assert_eq!(w, 1.0);
        let sum: f64 = m.iter().map(|&v| f64::from(v)).sum();
        assert!((sum - 1.0).abs() < 1e-4);
        let (pu, pv) = peak(m);
        n += 1;
        on += usize::from(cs[i].iter().any(|&(cu, cv)| (pu - cu).abs() <= 4.0 && (pv - cv).abs() <= 4.0));
    }
    // The observers search first (peaks anywhere), then track (peaks on the target).
    assert!(n > 40 && on * 2 > n, "{on} of {n} real-gaze maps peak within 4 cells of a target");

    // Pseudo gaze: stage I on the paired set, stage II on the training set.
    let pseudo = d.join("pseudo.safetensors");
    let args = |seed: &str, out: &Path| {
        vec![
            "priority-targets".to_string(),
            "--annotations".into(),
            s(&ta),
            "--scheme".into(),
            "pseudo-gaze".into(),
            "--paired-annotations".into(),
            s(&pa),
            "--paired-fixations".into(),
            s(&fix),
            "--min-pool".into(),
            "5".into(),
            "--seed".into(),
            seed.into(),
            "--out".into(),
            s(out),
        ]
    };
    gaze_detr(&args("1", &pseudo)).ok();
    let (maps, weights, _, meta) = read_targets(&pseudo);
    assert!(
        meta["params"].contains("\"rho\":0.45") && meta["params"].contains("\"sigma_p\":8.0"),
        "{}",
        meta["params"]
    );
    let cs = centres(&train);
    let (mut on, mut n) = (0, 0);
    for (i, (m, &w)) in maps.iter().zip(&weights).enumerate() {
        if cs[i].is_empty() {
            assert_eq!(w, 0.0);
            continue;
        }
        assert!(w > 0.0 && w <= 1.0, "weight {w}");
        let (pu, pv) = peak(m);
        n += 1;
        on += usize::from(cs[i].iter().any(|&(cu, cv)| (pu - cu).abs() <= 6.0 && (pv - cv).abs() <= 6.0));
    }
    assert!(n > 40 && on * 2 > n, "{on} of {n} pseudo-gaze maps peak within 6 cells of a target");
    // Deterministic from the seed (the tensors; the header's metadata order
    // is the safetensors crate's HashMap order).
    let again = d.join("again.safetensors");
    gaze_detr(&args("1", &again)).ok();
    let (a, b) = (read_targets(&pseudo), read_targets(&again));
    assert!(a.0 == b.0 && a.1 == b.1 && a.2 == b.2);
    gaze_detr(&args("2", &again)).ok();
    assert_ne!(read_targets(&pseudo).1, read_targets(&again).1);
}

#[test]
fn bad_input_is_an_error_message() {
    let d = tmp("priority_bad");
    let out = s(&d.join("t.safetensors"));
    let gt = d.join("gt.json");
    let run = |extra: &[&str]| {
        let mut a = vec!["priority-targets", "--annotations", gt.to_str().unwrap(), "--out", &out];
        a.extend_from_slice(extra);
        gaze_detr(&a)
    };
    write(&gt, &json!({"images": [], "annotations": []}));
    run(&[]).fails(1, "no image");
    write(
        &gt,
        &json!({"images": [{"id": 1, "width": 64, "height": 64}], "annotations": [{"image_id": 1, "bbox": [90, 9, 4, 4]}]}),
    );
    run(&[]).fails(1, "does not overlap");
    write(
        &gt,
        &json!({"images": [{"id": 1, "width": 64, "height": 64}], "annotations": [{"image_id": 1, "bbox": [9, 9, 4, 4]}]}),
    );
    run(&["--scheme", "real-gaze"]).fails(2, "needs --fixations");
    run(&["--scheme", "pseudo-gaze"]).fails(2, "--paired-annotations");
    run(&["--scheme", "gaze-of-god"]).fails(2, "is not box");
    run(&["--grid", "0x64"]).fails(2, "within 1..=");
    run(&["--sigma-g", "nan", "--scheme", "real-gaze", "--fixations", gt.to_str().unwrap()])
        .fails(1, "no `frames` list");
    let fix = d.join("fix.json");
    write(&fix, &json!({"frames": [{"image_id": 1, "fixations": [{"x": 3, "y": 3}]}]}));
    run(&["--sigma-g", "nan", "--scheme", "real-gaze", "--fixations", fix.to_str().unwrap()])
        .fails(2, "finite and > 0");
    write(&fix, &json!({"frames": [{"image_id": 2, "fixations": []}]}));
    run(&["--scheme", "real-gaze", "--fixations", fix.to_str().unwrap()]).fails(1, "not an image of the annotations");
    write(&fix, &json!({"frames": [{"image_id": 1, "gaze": {"valid": false}}]}));
    run(&[
        "--scheme",
        "pseudo-gaze",
        "--paired-annotations",
        gt.to_str().unwrap(),
        "--paired-fixations",
        fix.to_str().unwrap(),
    ])
    .fails(1, "no frame with a box and a valid gaze");
    gaze_detr(&["simulate-fixations", "--annotations", gt.to_str().unwrap()]).fails(2, "needs --out");
    let r = run(&[]).ok();
    assert!(r.stdout.contains("1 with weight > 0"), "{}", r.stdout);
}
