//! The README's first command: the shipped demo model on the shipped frames.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::*;

#[test]
fn demo_model_runs_the_readme_command() {
    let demo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo-tiny-m4.safetensors");
    let demo_bytes = std::fs::read(&demo).unwrap();
    let model = engine_core::Model::from_bytes(&demo_bytes).unwrap_or_else(|e| {
        panic!(
            "{}: {e}\nregenerate it: gaze-detr-convert convert golden-tests/data/tiny/tiny_m4/model.safetensors \
             engine-std/assets/demo-tiny-m4.safetensors --nheads 4 --input-size 128x128 --num-select 40",
            demo.display()
        )
    });
    // It is tiny_m4 as the converter writes it today.
    let fresh_bytes = convert_case("tiny_m4", &tiny_options());
    let fresh = engine_core::Model::from_bytes(&fresh_bytes).unwrap();
    assert_eq!(model.config(), fresh.config(), "the demo model is stale: regenerate it (see above)");
    assert_eq!(model.config().modules.module_set(), "M4");

    // Run from the workspace root exactly as the README says (relative paths).
    let out = tmp("demo_out");
    let run = gaze_detr_in(
        &root(),
        &[
            "detect".into(),
            "--weights".into(),
            "engine-std/assets/demo-tiny-m4.safetensors".into(),
            "golden-tests/data/frames/thermal16_640x512.png".into(),
            "golden-tests/data/frames/thermal8_640x480.png".into(),
            "--draw".into(),
            "--priority-map".into(),
            "--out-dir".into(),
            s(&out),
        ],
    )
    .ok();
    for f in [
        "detections.json",
        "frames.json",
        "thermal8_640x480.det.png",
        "thermal8_640x480.prio.png",
        "thermal16_640x512.det.png",
        "thermal16_640x512.prio.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing; stdout:\n{}", run.stdout);
    }
    assert!(run.stdout.contains("pictures: 4 in"), "{}", run.stdout);
}

#[test]
fn trained_demo_model_runs_the_readme_command() {
    // README: gaze-detr detect --weights engine-std/assets/demo/gaze-detr-demo-m4.safetensors
    //         engine-std/assets/demo/frames/*.png --draw --priority-map --out-dir gaze-detr-out
    let frames_dir = root().join("engine-std/assets/demo/frames");
    let mut frames: Vec<String> = std::fs::read_dir(&frames_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png"))
        .collect();
    frames.sort();
    assert!(frames.len() >= 6, "example frames missing");
    let out = tmp("trained_demo_out");
    let mut args: Vec<String> =
        vec!["detect".into(), "--weights".into(), "engine-std/assets/demo/gaze-detr-demo-m4.safetensors".into()];
    args.extend(frames.iter().map(|f| format!("engine-std/assets/demo/frames/{f}")));
    args.extend(["--draw".into(), "--priority-map".into(), "--out-dir".into(), s(&out)]);
    let run = gaze_detr_in(&root(), &args).ok();
    assert!(out.join("detections.json").is_file(), "stdout:\n{}", run.stdout);
    for f in &frames {
        let stem = f.trim_end_matches(".png");
        for kind in ["det", "prio"] {
            let p = out.join(format!("{stem}.{kind}.png"));
            assert!(p.is_file(), "{} missing; stdout:\n{}", p.display(), run.stdout);
        }
    }
}
