//! `gaze-detr dump`: every stage under the spec's names, with the golden
//! fixtures' shapes and dtypes, the frame in the metadata.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::*;
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;

fn f32s(st: &SafeTensors<'_>, name: &str) -> Vec<f32> {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(t.dtype(), Dtype::F32, "{name}");
    t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

#[test]
fn dump_writes_every_stage_with_the_fixture_shapes() {
    for case in ["tiny_m0", "tiny_m1", "tiny_m2", "tiny_m3", "tiny_m4", "tiny_m4_reject"] {
        for (frame_name, key, w, h) in [(THERMAL8, "thermal8", 640, 480), (THERMAL16, "thermal16", 640, 512)] {
            let out = tmp(&format!("dump_{case}_{key}")).join("stages.safetensors");
            let run = gaze_detr(&[
                "dump".into(),
                "--weights".into(),
                s(&weights(case)),
                s(&frame(frame_name)),
                "--out".into(),
                s(&out),
            ])
            .ok();
            let bytes = std::fs::read(&out).unwrap();
            let st = SafeTensors::deserialize(&bytes).unwrap();
            let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
            let meta = meta.metadata().clone().unwrap();
            assert_eq!(meta["frame.path"], s(&frame(frame_name)));
            assert_eq!(meta["frame.width"], w.to_string());
            assert_eq!(meta["frame.height"], h.to_string());

            // Every tensor of the reference fixture, same dtype and shape.
            let exp_path = root().join("golden-tests/data/tiny").join(case).join(format!("expected.{key}.safetensors"));
            let exp_bytes = std::fs::read(&exp_path).unwrap();
            let exp = SafeTensors::deserialize(&exp_bytes).unwrap();
            let mut names: Vec<String> = exp.names().into_iter().map(str::to_string).collect();
            names.sort();
            for name in &names {
                let e = exp.tensor(name).unwrap();
                let a = st.tensor(name).unwrap_or_else(|_| panic!("{case}/{key}: dump lacks `{name}`\n{}", run.stdout));
                assert_eq!(a.dtype(), e.dtype(), "{case}/{key}: {name} dtype");
                assert_eq!(a.shape(), e.shape(), "{case}/{key}: {name} shape");
            }
            // Module-dependent stages are there exactly when the module is.
            let has = |n: &str| st.names().contains(&n);
            let m0 = case == "tiny_m0";
            assert_eq!(has("priority.map"), !m0, "{case}");
            assert_eq!(has("rpfm.0"), matches!(case, "tiny_m2" | "tiny_m4" | "tiny_m4_reject"), "{case}");
            assert_eq!(has("paqi.accepted"), matches!(case, "tiny_m3" | "tiny_m4" | "tiny_m4_reject"), "{case}");
            for n in [
                "input",
                "memory",
                "enc.topk_indices",
                "dec.hs",
                "pred_logits",
                "post.scores",
                "post.labels",
                "post.boxes",
            ] {
                assert!(has(n), "{case}/{key}: {n}");
            }

            // The tool decodes the frame as the reference did: the model input
            // and the priority map agree with the fixture.
            for (name, tol) in [("input", 1e-5f32), ("priority.map", 1e-4)] {
                if !has(name) {
                    continue;
                }
                let a = f32s(&st, name);
                let e = f32s(&exp, name);
                let worst = a.iter().zip(&e).map(|(x, y)| (x - y).abs() / (1.0 + y.abs())).fold(0.0f32, f32::max);
                assert!(worst <= tol, "{case}/{key}: {name} differs by {worst}");
            }
        }
    }
}

#[test]
fn dump_kernels_choose_the_path_and_agree_within_tolerance() {
    // Default: the path `detect` takes on this CPU, named in the metadata;
    // --kernels reference: the naive loops. Same stages, within the f32
    // tolerance of the golden tests (spec section 7).
    let d = tmp("dump_kernels");
    let mut runs = Vec::new();
    for k in [None, Some("reference"), Some("portable")] {
        let out = d.join(format!("{}.safetensors", k.unwrap_or("default")));
        let mut args = vec!["dump".to_string(), "--weights".into(), s(&weights("tiny_m4")), s(&frame(THERMAL16))];
        args.extend(["--out".to_string(), s(&out)]);
        if let Some(k) = k {
            args.extend(["--kernels".to_string(), k.to_string()]);
        }
        gaze_detr(&args).ok();
        runs.push(std::fs::read(&out).unwrap());
    }
    let meta = |b: &[u8]| SafeTensors::read_metadata(b).unwrap().1.metadata().clone().unwrap()["kernels"].clone();
    assert_eq!(meta(&runs[1]), "reference");
    assert_eq!(meta(&runs[2]), "portable");
    let host = meta(&runs[0]);
    assert!(["avx2+fma", "avx512f+avx2+fma", "neon", "portable"].contains(&host.as_str()), "{host}");
    let [a, r, _] = [&runs[0], &runs[1], &runs[2]].map(|b| SafeTensors::deserialize(b).unwrap());
    for (name, tol) in [("memory", 1e-3f32), ("pred_logits", 1e-3), ("post.scores", 1e-4)] {
        let (x, y) = (f32s(&a, name), f32s(&r, name));
        assert_eq!(x.len(), y.len(), "{name}");
        let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs() / (1.0 + q.abs())).fold(0.0f32, f32::max);
        assert!(worst <= tol, "{name}: {host} vs reference differ by {worst}");
    }
    gaze_detr(&[
        "dump",
        "--weights",
        &s(&weights("tiny_m4")),
        &s(&frame(THERMAL16)),
        "--out",
        &s(&d.join("x.st")),
        "--kernels",
        "fast",
    ])
    .fails(2, "is not auto");
}

#[test]
fn dump_rejects_bad_arguments() {
    let w = weights("tiny_m4");
    gaze_detr(&["dump", "--weights", &s(&w), &s(&frame(THERMAL8))]).fails(2, "needs --out");
    gaze_detr(&["dump", "--weights", &s(&w), "--out", "x.safetensors"]).fails(2, "needs an IMAGE");
    let d = tmp("dump_bad");
    gaze_detr(&["dump", "--weights", &s(&w), &s(&d.join("nope.png")), "--out", &s(&d.join("o.safetensors"))])
        .fails(1, "cannot open");
    assert!(!d.join("o.safetensors").exists());
}
