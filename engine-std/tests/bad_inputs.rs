//! Bad input gives a clear message and a non-zero exit, never a panic:
//! missing / unreadable / corrupt / unsupported images, empty folders,
//! missing or wrong weights, malformed annotations and detections, bad
//! options. A batch with some bad files finishes, skips and counts them.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::*;

fn detect(w: &str, inputs: &[String], out: &std::path::Path) -> Run {
    let mut a: Vec<String> = vec!["detect".into(), "--weights".into(), w.into(), "--out-dir".into(), s(out)];
    a.extend(inputs.iter().cloned());
    gaze_detr(&a)
}

#[test]
fn bad_images() {
    let d = tmp("bad_images");
    let w = s(&weights("tiny_m4"));
    let out = d.join("out");
    // Missing file.
    detect(&w, &[s(&d.join("missing.png"))], &out).fails(1, "missing.png: cannot open");
    // Corrupt PNG: a real header, then garbage.
    let png = std::fs::read(frame(THERMAL8)).unwrap();
    let mut corrupt = png[..64].to_vec();
    corrupt.extend(std::iter::repeat_n(0xA5u8, 500));
    std::fs::write(d.join("corrupt.png"), &corrupt).unwrap();
    detect(&w, &[s(&d.join("corrupt.png"))], &out).fails(1, "corrupt.png: cannot decode");
    // Truncated PNG.
    std::fs::write(d.join("truncated.png"), &png[..png.len() / 2]).unwrap();
    detect(&w, &[s(&d.join("truncated.png"))], &out).fails(1, "truncated.png: cannot decode");
    // Unsupported format: a valid BMP (the tool reads PNG, JPEG, TIFF, PNM).
    let mut bmp = vec![b'B', b'M'];
    bmp.extend_from_slice(&70u32.to_le_bytes());
    bmp.extend_from_slice(&[0, 0, 0, 0]);
    bmp.extend_from_slice(&54u32.to_le_bytes());
    bmp.extend_from_slice(&40u32.to_le_bytes());
    bmp.extend_from_slice(&2i32.to_le_bytes());
    bmp.extend_from_slice(&2i32.to_le_bytes());
    bmp.extend_from_slice(&1u16.to_le_bytes());
    bmp.extend_from_slice(&24u16.to_le_bytes());
    bmp.extend_from_slice(&[0; 24]);
    bmp.extend_from_slice(&[255; 16]);
    std::fs::write(d.join("frame.bmp"), &bmp).unwrap();
    detect(&w, &[s(&d.join("frame.bmp"))], &out).fails(1, "frame.bmp: cannot decode");
    // Not an image at all, under an image name.
    std::fs::write(d.join("notes.png"), b"hello, not a picture").unwrap();
    detect(&w, &[s(&d.join("notes.png"))], &out).fails(1, "notes.png");
    // Empty file with an unknown extension.
    std::fs::write(d.join("blank.xyz"), b"").unwrap();
    detect(&w, &[s(&d.join("blank.xyz"))], &out).fails(1, "unsupported or unrecognised image format");
    // A folder without images.
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("readme.txt"), b"no frames here").unwrap();
    detect(&w, &[s(&empty)], &out).fails(1, "the folder holds no image files");
}

#[test]
fn a_batch_skips_and_counts_bad_files() {
    let d = tmp("bad_batch");
    let seq = d.join("seq");
    std::fs::create_dir_all(&seq).unwrap();
    std::fs::copy(frame(THERMAL8), seq.join("f1.png")).unwrap();
    std::fs::write(seq.join("f2.png"), b"\x89PNG\r\n\x1a\nbroken").unwrap();
    std::fs::copy(frame(THERMAL16), seq.join("f3.png")).unwrap();
    let out = d.join("out");
    let r = detect(&s(&weights("tiny_m4")), &[s(&seq), s(&d.join("gone.png"))], &out).fails(3, "skipped");
    assert!(r.stderr.contains("f2.png") && r.stderr.contains("gone.png"), "{}", r.stderr);
    assert!(r.stdout.contains("2 frame(s) done, 2 skipped"), "{}", r.stdout);
    let rec = read_json(&out.join("frames.json"));
    assert_eq!(rec["frames"].as_array().unwrap().len(), 2);
    assert_eq!(rec["skipped"].as_array().unwrap().len(), 2);
    let res = read_json(&out.join("detections.json"));
    assert!(res.as_array().unwrap().iter().all(|e| e["image_id"] == "f1" || e["image_id"] == "f3"));
    // Progress stays quiet when stderr is not a terminal.
    assert!(!r.stderr.contains("fps"), "{}", r.stderr);
}

#[test]
fn bad_weights() {
    let d = tmp("bad_weights");
    let out = d.join("out");
    let img = vec![s(&frame(THERMAL8))];
    detect(&s(&d.join("nope.safetensors")), &img, &out).fails(1, "cannot read weights");
    // An unconverted state dict: the converter's hint.
    let raw = root().join("golden-tests/data/tiny/tiny_m4/model.safetensors");
    detect(&s(&raw), &img, &out).fails(1, "gaze-detr-convert");
    // Random bytes, a truncated converted file, a folder.
    std::fs::write(d.join("random.bin"), [7u8; 1000]).unwrap();
    detect(&s(&d.join("random.bin")), &img, &out).fails(1, "not a usable gaze-detr weight file");
    let good = std::fs::read(weights("tiny_m4")).unwrap();
    std::fs::write(d.join("truncated.safetensors"), &good[..good.len() - 1000]).unwrap();
    detect(&s(&d.join("truncated.safetensors")), &img, &out).fails(1, "not a usable gaze-detr weight file");
    detect(&s(&d), &img, &out).fails(1, "is a folder");
    gaze_detr(&["info", &s(&d.join("random.bin"))]).fails(1, "not a usable gaze-detr weight file");
    gaze_detr(&["dump", "--weights", &s(&raw), &img[0], "--out", &s(&d.join("x.safetensors"))])
        .fails(1, "gaze-detr-convert");
}

#[test]
fn bad_options() {
    let w = s(&weights("tiny_m4"));
    let f = s(&frame(THERMAL8));
    gaze_detr::<&str>(&[]).fails(2, "no command given");
    gaze_detr(&["frobnicate"]).fails(2, "unknown command");
    gaze_detr(&["detect", &f]).fails(2, "needs --weights");
    gaze_detr(&["detect", "--weights", &w]).fails(2, "at least one IMAGE");
    gaze_detr(&["detect", "--weights", &w, &f, "--bogus"]).fails(2, "unknown option --bogus");
    gaze_detr(&["detect", "--weights", &w, &f, "--threshold", "high"]).fails(2, "--threshold");
    gaze_detr(&["detect", "--weights", &w, &f, "--threshold", "1.5"]).fails(2, "within 0..1");
    gaze_detr(&["detect", "--weights", &w, &f, "--threads", "-1"]).fails(2, "--threads");
    gaze_detr(&["detect", "--weights", &w, &f, "--window", "9:3"]).fails(2, "--window");
    gaze_detr(&["detect", "--weights", &w, &f, "--out-dir"]).fails(2, "--out-dir needs a value");
    gaze_detr(&["detect", "--weights", &w, &f, "--draw=yes"]).fails(2, "takes no value");
    gaze_detr(&["eval", "--annotations", "a.json"]).fails(2, "needs --detections");
    gaze_detr(&["eval", "--annotations", "a.json", "--detections", "d.json", "--weights", &w]).fails(2, "not both");
    gaze_detr(&["info"]).fails(2, "needs a weight file");
    let help = gaze_detr(&["detect", "--help"]).ok();
    assert!(help.stdout.contains("--priority-map"));
    gaze_detr(&["--help"]).ok();
}

#[test]
fn malformed_annotations_and_detections() {
    let d = tmp("bad_eval");
    let dets = d.join("dets.json");
    std::fs::write(&dets, "[]").unwrap();
    let gt = d.join("gt.json");
    let eval = |gt: &std::path::Path, dets: &std::path::Path| {
        gaze_detr(&["eval", "--annotations", &s(gt), "--detections", &s(dets)])
    };
    eval(&d.join("missing.json"), &dets).fails(1, "cannot read annotations");
    for (text, needle) in [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "the top level is not an object"),
        (r#"{"annotations": []}"#, "no `images` list"),
        (r#"{"images": []}"#, "no `annotations` list"),
        (r#"{"images": [{"file_name": "a.png"}], "annotations": []}"#, "images[0] has no integer or string `id`"),
        (r#"{"images": [{"id": 1}, {"id": 1}], "annotations": []}"#, "appears twice"),
        (
            r#"{"images": [{"id": 1}], "annotations": [{"image_id": 2, "category_id": 0, "bbox": [0, 0, 1, 1]}]}"#,
            "image_id 2 is not in `images`",
        ),
        (
            r#"{"images": [{"id": 1}], "annotations": [{"image_id": 1, "category_id": 0, "bbox": [0, 0, 1]}]}"#,
            "`bbox` is not [x, y, w, h]",
        ),
        (
            r#"{"images": [{"id": 1}], "annotations": [{"image_id": 1, "category_id": "x", "bbox": [0, 0, 1, 1]}]}"#,
            "no integer `category_id`",
        ),
        (r#"{"images": [{"id": 1, "attributes": 5}], "annotations": []}"#, "`attributes`"),
        (r#"{"images": [], "annotations": [], "categories": {}}"#, "`categories` is not a list"),
    ] {
        std::fs::write(&gt, text).unwrap();
        eval(&gt, &dets).fails(1, needle);
    }
    std::fs::write(
        &gt,
        r#"{"images": [{"id": 1, "file_name": "a.png"}], "annotations": [], "categories": [{"id": 0}]}"#,
    )
    .unwrap();
    for (text, needle) in [
        ("{}", "the top level is not a list"),
        (r#"[{"image_id": 5, "category_id": 0, "bbox": [0, 0, 1, 1], "score": 0.5}]"#, "image_id 5 is not an image"),
        (r#"[{"image_id": 1, "category_id": 0, "bbox": [0, 0, 1, 1]}]"#, "no finite `score`"),
        (r#"[{"image_id": 1, "category_id": 0, "bbox": [0, 0, -1, 1], "score": 0.5}]"#, "`bbox`"),
    ] {
        std::fs::write(&dets, text).unwrap();
        eval(&gt, &dets).fails(1, needle);
    }
    // By file stem works, and an image set without any ground truth gives
    // mAP "n/a" rather than a failure.
    std::fs::write(&dets, r#"[{"image_id": "a", "category_id": 0, "bbox": [0, 0, 1, 1], "score": 0.5}]"#).unwrap();
    let r = eval(&gt, &dets).ok();
    assert!(r.stdout.contains("mAP50 n/a"), "{}", r.stdout);
    // --images with annotated files that are not there.
    gaze_detr(&["eval", "--annotations", &s(&gt), "--weights", &s(&weights("tiny_m4")), "--images", &s(&d)])
        .fails(1, "annotated image(s) not found");
}
