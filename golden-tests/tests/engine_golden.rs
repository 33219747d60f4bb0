//! The engine against the golden fixtures, stage by stage (issue 4):
//! every tiny case (M0-M4 and the gate-rejects case), converted from both
//! the `.pth` and the `.safetensors` checkpoint, on both frames; and the
//! full-size case with its weights regenerated from the manifest.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failure should stop with its message

use engine_core::{LoadOptions, Model, Workspace};
use golden_tests::engine_check::{check_case, convert_case, write_full_source};
use golden_tests::fixtures::{list_cases, Suite};

fn check_all_frames(model: &Model, case: &golden_tests::fixtures::Case, label: &str) -> usize {
    let mut ws = Workspace::new(model);
    let mut failures = 0;
    for frame in case.frames().unwrap() {
        let out = check_case(model, &mut ws, case, &frame).unwrap();
        println!(
            "== {label} / {frame}: {} checks, {} failures, reference ranking forced: {}",
            out.lines.len(),
            out.failures.len(),
            out.forced
        );
        for l in &out.lines {
            println!("   {l}");
        }
        failures += out.failures.len();
    }
    failures
}

#[test]
fn tiny_cases_match_reference_stage_by_stage() {
    let cases = list_cases(Suite::Tiny).unwrap();
    assert!(cases.len() >= 6, "expected the six tiny cases, found {}", cases.len());
    let mut failures = 0;
    for case in &cases {
        let from_pth = convert_case(case, &case.model_pth_path()).unwrap();
        let from_st = convert_case(case, &case.model_safetensors_path()).unwrap();
        for (what, bytes) in [("pth", &from_pth), ("safetensors", &from_st)] {
            let model = Model::from_bytes(bytes).unwrap();
            failures += check_all_frames(&model, case, &format!("{} ({what})", case.name));
        }
    }
    assert_eq!(failures, 0, "stage comparisons failed (see the report above)");
}

#[test]
fn full_size_case_matches_reference_stage_by_stage() {
    let cases = list_cases(Suite::Full).unwrap();
    assert!(!cases.is_empty(), "the full-size case is missing");
    let mut failures = 0;
    for case in &cases {
        let path = std::env::temp_dir()
            .join(format!("gaze-golden-{}", std::process::id()))
            .join(format!("{}.safetensors", case.name));
        write_full_source(case, &path).unwrap();
        let bytes = convert_case(case, &path).unwrap();
        std::fs::remove_file(&path).ok();
        let model = Model::from_bytes(&bytes).unwrap();
        let ws = Workspace::new(&model);
        println!(
            "{}: weight file {:.1} MB, workspace {:.1} MB",
            case.name,
            bytes.len() as f64 / 1e6,
            ws.bytes() as f64 / 1e6
        );
        drop(ws);
        failures += check_all_frames(&model, case, &case.name);
        // The same file loaded without Winograd filters (every convolution
        // direct, `LoadOptions::winograd = false`): the same goldens hold,
        // and the filters and their scratch are gone.
        let direct = Model::from_bytes_with(&bytes, &LoadOptions { winograd: false }).unwrap();
        assert!(model.winograd_bytes() > 0, "the full-size model should have Winograd filters");
        assert_eq!(direct.winograd_bytes(), 0);
        assert_eq!(
            Workspace::new(&model).bytes() - Workspace::new(&direct).bytes(),
            4 << 20,
            "the Winograd scratch is 4 MiB"
        );
        drop(model);
        failures += check_all_frames(&direct, case, &format!("{} (no Winograd)", case.name));
    }
    assert_eq!(failures, 0, "stage comparisons failed (see the report above)");
}
