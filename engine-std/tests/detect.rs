//! `gaze-detr detect` and `info` on the committed fixture frames with tiny
//! converted models: the JSON equals the engine's own detections, the
//! pictures exist with the frame's size, threads keep input order, every
//! input format decodes, and `--window` equals the engine's window.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;

use common::*;
use engine_core::{infer, infer_with, Frame, InferOptions, Model, Pixels, Workspace};

/// Decode a frame like golden-tests' engine check (independently of the tool).
enum Px {
    G8(u32, u32, Vec<u8>),
    G16(u32, u32, Vec<u16>),
    Rgb(u32, u32, Vec<u8>),
}

fn decode(p: &Path) -> Px {
    let img = image::open(p).unwrap();
    let (w, h) = (img.width(), img.height());
    match img {
        image::DynamicImage::ImageLuma8(b) => Px::G8(w, h, b.into_raw()),
        image::DynamicImage::ImageLuma16(b) => Px::G16(w, h, b.into_raw()),
        other => Px::Rgb(w, h, other.to_rgb8().into_raw()),
    }
}

fn as_frame(p: &Px) -> Frame<'_> {
    match p {
        Px::G8(w, h, d) => Frame { width: *w as usize, height: *h as usize, pixels: Pixels::Gray8(d) },
        Px::G16(w, h, d) => Frame { width: *w as usize, height: *h as usize, pixels: Pixels::Gray16(d) },
        Px::Rgb(w, h, d) => Frame { width: *w as usize, height: *h as usize, pixels: Pixels::Rgb8(d) },
    }
}

fn load(p: &Path) -> Model<'static> {
    Model::from_plain_bytes(&std::fs::read(p).unwrap(), &engine_core::LoadOptions::default()).unwrap()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

#[test]
fn json_matches_the_engine_and_pictures_have_the_frame_size() {
    for case in ["tiny_m4", "tiny_m0", "tiny_m2"] {
        let w = weights(case);
        let out = tmp(&format!("detect_json_{case}"));
        let run = gaze_detr(&[
            "detect".into(),
            "--weights".into(),
            s(&w),
            s(&frames_dir()),
            "--draw".into(),
            "--priority-map".into(),
            "--out-dir".into(),
            s(&out),
            "--threshold".into(),
            "0.2".into(),
        ])
        .ok();
        assert!(run.stdout.contains("2 frame(s) done, 0 skipped"), "{}", run.stdout);
        let results = read_json(&out.join("detections.json"));
        let results = results.as_array().unwrap();
        let model = load(&w);
        let mut ws = Workspace::new(&model);
        let mut n_total = 0;
        for name in [THERMAL16, THERMAL8] {
            let px = decode(&frame(name));
            let f = as_frame(&px);
            let opts = InferOptions { score_threshold: 0.2, ..InferOptions::default() };
            let o = infer_with(&model, &mut ws, &f, &opts, None).unwrap();
            let stem = name.trim_end_matches(".png");
            let mine: Vec<&serde_json::Value> = results.iter().filter(|r| r["image_id"] == stem).collect();
            assert_eq!(mine.len(), o.detections.len(), "{case} {name}: detection count");
            assert!(!mine.is_empty(), "{case} {name}: the tiny model should detect something at 0.2");
            for (r, d) in mine.iter().zip(o.detections) {
                assert_eq!(r["category_id"].as_u64(), Some(u64::from(d.label)));
                assert!(close(r["score"].as_f64().unwrap(), f64::from(d.score), 1e-6), "{r} vs {d:?}");
                let b: Vec<f64> = r["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
                let [x0, y0, x1, y1] = d.bbox.map(f64::from);
                for (got, want) in b.iter().zip([x0, y0, x1 - x0, y1 - y0]) {
                    assert!((got - want).abs() <= 1e-3, "{case} {name}: bbox {b:?} vs engine {:?}", d.bbox);
                }
            }
            n_total += mine.len();
            // Pictures.
            let (fw, fh) = (f.width as u32, f.height as u32);
            let det = out.join(format!("{stem}.det.png"));
            assert_eq!(image::image_dimensions(&det).unwrap(), (fw, fh), "{}", det.display());
            let prio = out.join(format!("{stem}.prio.png"));
            if model.config().modules.priority_head {
                assert_eq!(image::image_dimensions(&prio).unwrap(), (fw, fh), "{}", prio.display());
            } else {
                assert!(!prio.exists(), "M0 has no priority map");
                assert!(run.stderr.contains("no priority head"), "{}", run.stderr);
            }
        }
        assert_eq!(n_total, results.len());
        // The per-frame record carries the gate as the engine decides it.
        let rec = read_json(&out.join("frames.json"));
        for fr in rec["frames"].as_array().unwrap() {
            let px = decode(Path::new(fr["file"].as_str().unwrap()));
            let o = infer(&model, &mut ws, &as_frame(&px)).unwrap();
            match o.gate {
                Some(g) => assert_eq!(fr["gate"]["accepted"].as_bool(), Some(g.accepted)),
                None => assert!(fr["gate"].is_null()),
            }
            assert_eq!(fr["peaks"].as_array().unwrap().len(), o.peaks.len());
        }
    }
}

#[test]
fn gate_decisions_match_the_fixture_notes() {
    // golden-tests/data/README.md: tiny_m4 accepts on thermal8, rejects on thermal16.
    let out = tmp("detect_gate");
    gaze_detr(&[
        "detect".into(),
        "--weights".into(),
        s(&weights("tiny_m4")),
        s(&frames_dir()),
        "--out-dir".into(),
        s(&out),
    ])
    .ok();
    let rec = read_json(&out.join("frames.json"));
    let frames = rec["frames"].as_array().unwrap();
    let gate = |n: &str| frames.iter().find(|f| f["name"] == n).unwrap()["gate"]["accepted"].as_bool().unwrap();
    assert!(gate("thermal8_640x480"));
    assert!(!gate("thermal16_640x512"));
}

#[test]
fn threads_keep_input_order_and_results() {
    let dir = tmp("detect_threads_in");
    // Seven frames, names in natural order f1 < f2 < ... < f10.
    for (i, n) in [1, 2, 3, 5, 8, 9, 10].iter().enumerate() {
        let src = if i % 2 == 0 { THERMAL8 } else { THERMAL16 };
        std::fs::copy(frame(src), dir.join(format!("f{n}.png"))).unwrap();
    }
    let w = weights("tiny_m3");
    let mut outs = Vec::new();
    for t in ["1", "3"] {
        let out = tmp(&format!("detect_threads_{t}"));
        gaze_detr(&[
            "detect".into(),
            "--weights".into(),
            s(&w),
            s(&dir),
            "--threads".into(),
            t.into(),
            "--out-dir".into(),
            s(&out),
        ])
        .ok();
        outs.push(out);
    }
    let a = std::fs::read_to_string(outs[0].join("detections.json")).unwrap();
    let b = std::fs::read_to_string(outs[1].join("detections.json")).unwrap();
    assert_eq!(a, b, "--threads 3 must give the same results in the same order");
    let rec = read_json(&outs[1].join("frames.json"));
    let names: Vec<&str> = rec["frames"].as_array().unwrap().iter().map(|f| f["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["f1", "f2", "f3", "f5", "f8", "f9", "f10"]);
    assert_eq!(rec["threads"], 3);
}

#[test]
fn every_input_format_decodes() {
    let dir = tmp("detect_formats_in");
    let g8 = image::open(frame(THERMAL8)).unwrap();
    let g16 = image::open(frame(THERMAL16)).unwrap();
    g8.save_with_format(dir.join("a_gray8.jpg"), image::ImageFormat::Jpeg).unwrap();
    g8.save_with_format(dir.join("b_gray8.tif"), image::ImageFormat::Tiff).unwrap();
    g16.save_with_format(dir.join("c_gray16.tif"), image::ImageFormat::Tiff).unwrap();
    g8.save_with_format(dir.join("d_gray8.pgm"), image::ImageFormat::Pnm).unwrap();
    g16.save_with_format(dir.join("e_gray16.pgm"), image::ImageFormat::Pnm).unwrap();
    image::DynamicImage::ImageRgb8(g8.to_rgb8())
        .save_with_format(dir.join("f_rgb8.png"), image::ImageFormat::Png)
        .unwrap();
    image::DynamicImage::ImageRgba8(g8.to_rgba8())
        .save_with_format(dir.join("g_rgba8.png"), image::ImageFormat::Png)
        .unwrap();
    image::DynamicImage::ImageRgb16(g16.to_rgb16())
        .save_with_format(dir.join("h_rgb16.png"), image::ImageFormat::Png)
        .unwrap();
    image::DynamicImage::ImageLumaA16(g16.to_luma_alpha16())
        .save_with_format(dir.join("i_gray16a.png"), image::ImageFormat::Png)
        .unwrap();
    image::DynamicImage::ImageRgb8(g8.to_rgb8())
        .save_with_format(dir.join("j_rgb8.ppm"), image::ImageFormat::Pnm)
        .unwrap();
    // Named like a JPEG but holding a PNG: recognised by content.
    std::fs::copy(frame(THERMAL8), dir.join("k_png_named.jpeg")).unwrap();
    let out = tmp("detect_formats_out");
    let run = gaze_detr(&[
        "detect".into(),
        "--weights".into(),
        s(&weights("tiny_m1")),
        s(&dir),
        "--draw".into(),
        "--out-dir".into(),
        s(&out),
    ])
    .ok();
    let rec = read_json(&out.join("frames.json"));
    let got: Vec<(String, String)> = rec["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["name"].as_str().unwrap().to_string(), f["format"].as_str().unwrap().to_string()))
        .collect();
    let want = [
        ("a_gray8", "gray8"),
        ("b_gray8", "gray8"),
        ("c_gray16", "gray16"),
        ("d_gray8", "gray8"),
        ("e_gray16", "gray16"),
        ("f_rgb8", "rgb8"),
        ("g_rgba8", "rgb8"),
        ("h_rgb16", "rgb8"),
        ("i_gray16a", "gray16"),
        ("j_rgb8", "rgb8"),
        ("k_png_named", "gray8"),
    ];
    let want: Vec<(String, String)> = want.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect();
    assert_eq!(got, want, "{}", run.stdout);
    // Lossless re-encodings give the engine the same pixels as the PNGs.
    let model = load(&weights("tiny_m1"));
    let mut ws = Workspace::new(&model);
    let results = read_json(&out.join("detections.json"));
    for (name, src) in
        [("b_gray8", THERMAL8), ("c_gray16", THERMAL16), ("e_gray16", THERMAL16), ("i_gray16a", THERMAL16)]
    {
        let px = decode(&frame(src));
        let o = infer_with(
            &model,
            &mut ws,
            &as_frame(&px),
            &InferOptions { score_threshold: 0.3, ..InferOptions::default() },
            None,
        )
        .unwrap();
        let mine: Vec<f64> = results
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["image_id"] == name)
            .map(|r| r["score"].as_f64().unwrap())
            .collect();
        let engine: Vec<f64> = o.detections.iter().map(|d| f64::from(d.score)).collect();
        assert_eq!(mine.len(), engine.len(), "{name}");
        for (a, b) in mine.iter().zip(&engine) {
            assert!(close(*a, *b, 1e-6), "{name}: {a} vs {b}");
        }
    }
}

#[test]
fn window_equals_the_engines_window() {
    // The tool's --window on a model without a window must feed the engine
    // the same input as a model converted with that u16_window.
    let (lo, hi) = (21000.0f32, 30000.0f32);
    let plain = weights("tiny_m2");
    let mut opts = tiny_options();
    opts.u16_window = Some([lo, hi]);
    let windowed =
        Model::from_plain_bytes(&convert_case("tiny_m2", &opts), &engine_core::LoadOptions::default()).unwrap();
    let out = tmp("detect_window");
    let dump = out.join("stages.safetensors");
    gaze_detr(&[
        "dump".into(),
        "--weights".into(),
        s(&plain),
        s(&frame(THERMAL16)),
        "--out".into(),
        s(&dump),
        "--window".into(),
        format!("{lo}:{hi}"),
    ])
    .ok();
    let bytes = std::fs::read(&dump).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor("input").unwrap();
    let tool: Vec<f32> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();

    #[derive(Default)]
    struct Input(Vec<f32>);
    impl engine_core::StageSink for Input {
        fn f32(&mut self, name: &str, _: &[usize], data: &[f32]) {
            if name == "input" {
                self.0 = data.to_vec();
            }
        }
        fn i64(&mut self, _: &str, _: &[usize], _: &[i64]) {}
    }
    let px = decode(&frame(THERMAL16));
    let mut ws = Workspace::new(&windowed);
    let mut sink = Input::default();
    infer_with(&windowed, &mut ws, &as_frame(&px), &InferOptions::default(), Some(&mut sink)).unwrap();
    assert_eq!(tool.len(), sink.0.len());
    // 16-bit rounding of the remapped value: half a count of 65535, over std.
    let bound = 0.5 / 65535.0 / 0.224 + 1e-6;
    let worst = tool.iter().zip(&sink.0).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= bound, "max |input difference| {worst} > {bound}");
    // And the window really did something.
    let plain_model = load(&plain);
    let mut ws2 = Workspace::new(&plain_model);
    let mut raw = Input::default();
    infer_with(&plain_model, &mut ws2, &as_frame(&px), &InferOptions::default(), Some(&mut raw)).unwrap();
    let moved = tool.iter().zip(&raw.0).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(moved > 0.5, "--window should change the input ({moved})");
}

#[test]
fn info_reports_modules_and_sizes() {
    for (case, set) in [("tiny_m0", "M0"), ("tiny_m3", "M3"), ("tiny_m4", "M4")] {
        let w = weights(case);
        let run = gaze_detr(&["info".into(), s(&w)]).ok();
        let model = load(&w);
        let ws = Workspace::new(&model).bytes();
        assert!(run.stdout.contains(&format!("modules: {set} =")), "{}", run.stdout);
        assert!(run.stdout.contains(&format!("({ws} bytes) per concurrent frame")), "{}", run.stdout);
        assert!(run.stdout.contains("weights: "), "{}", run.stdout);
        assert!(run.stdout.contains("input: 128x128"), "{}", run.stdout);
    }
}

#[test]
fn annotations_give_integer_image_ids() {
    let dir = tmp("detect_ids");
    let gt = serde_json::json!({
        "images": [{"id": 7, "file_name": THERMAL8}, {"id": 9, "file_name": format!("sub/{THERMAL16}")}],
        "annotations": [],
        "categories": [{"id": 0, "name": "a"}, {"id": 1, "name": "b"}],
    });
    let gt_path = dir.join("gt.json");
    std::fs::write(&gt_path, gt.to_string()).unwrap();
    let json = dir.join("res.json");
    gaze_detr(&[
        "detect".into(),
        "--weights".into(),
        s(&weights("tiny_m4")),
        s(&frame(THERMAL8)),
        s(&frame(THERMAL16)),
        "--annotations".into(),
        s(&gt_path),
        "--json".into(),
        s(&json),
        "--out-dir".into(),
        s(&dir.join("out")),
    ])
    .ok();
    let r = read_json(&json);
    let ids: std::collections::BTreeSet<i64> =
        r.as_array().unwrap().iter().map(|e| e["image_id"].as_i64().unwrap()).collect();
    assert_eq!(ids.into_iter().collect::<Vec<_>>(), [7, 9]);
}

/// `--no-winograd` (load every convolution direct) is accepted by `detect`
/// and `bench` and gives the same detections as the default on a model
/// without Winograd-sized layers.
#[test]
fn no_winograd_flag_runs_detect_and_bench() {
    let w = weights("tiny_m4");
    let mut results = Vec::new();
    for extra in [None, Some("--no-winograd")] {
        let out = tmp(&format!("detect_no_winograd_{}", extra.is_some()));
        let mut args =
            vec!["detect".to_string(), "--weights".into(), s(&w), s(&frame(THERMAL8)), "--out-dir".into(), s(&out)];
        args.extend(extra.map(String::from));
        let run = gaze_detr(&args).ok();
        assert!(run.stdout.contains("1 frame(s) done, 0 skipped"), "{}", run.stdout);
        results.push(read_json(&out.join("detections.json")));
    }
    assert_eq!(results[0], results[1]);
    let run = gaze_detr(&["bench", "--weights", &s(&w), "--iters", "1", "--no-winograd", "--json"]).ok();
    let v: serde_json::Value = serde_json::from_str(run.stdout.trim()).unwrap();
    assert!(v["median_ms"].as_f64().is_some_and(|m| m > 0.0), "{}", run.stdout);
}
