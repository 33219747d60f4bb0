//! The fixtures under `golden-tests/data/` are present and coherent.
//!
//! For every case directory under `data/tiny` and `data/full`:
//! - `config.json` parses and names its modules;
//! - the model's weights agree with those modules (tiny: `model.safetensors`
//!   and `model.pth` exist; full: `weights.manifest.json` regenerates with
//!   every hash verified);
//! - each `expected.<frame>.safetensors` holds exactly the spec section-8
//!   stages of those modules with plausible, mutually consistent shapes, has
//!   its `tolerances.<frame>.json` with a tolerance for every f32 stage and
//!   the boundary margins of the discrete choices, and its frame exists
//!   under `data/frames/`.
//!
//! The fixtures are required: with no tiny case at all this test fails.

// Tests: a failed unwrap / panic is a failed test, with its message.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use golden_tests::fixtures::{
    data_dir, list_cases, safetensors_names, Case, Expected, Modules, Suite, TensorData, Tolerances,
};
use golden_tests::stages::{check_stages, count_levels};
use golden_tests::weightgen::Manifest;

/// Margins every tolerances file must record (spec section 7: a test
/// reports the margins it relied on). PAQI cases must also record at least
/// one `paqi.*` margin (peaks, gate).
const REQUIRED_MARGINS: &[&str] = &["enc.topk_boundary", "post.topk_boundary"];

/// Checks one case; returns its problems (empty when fine).
fn check_case(case: &Case) -> Vec<String> {
    let mut problems = Vec::new();
    let mut fail = |p: String| problems.push(format!("{}/{}: {p}", case.suite.dir_name(), case.name));

    let config = match case.config() {
        Ok(c) => c,
        Err(e) => {
            fail(format!("config.json: {e}"));
            return problems;
        }
    };
    let modules = config.modules;
    if (modules.rpfm || modules.paqi) && !modules.priority_head {
        fail(format!("{modules:?}: RPFM and PAQI need the priority map"));
    }

    // The weights, and the modules they imply.
    let weight_names: Option<Vec<String>> = match case.suite {
        Suite::Tiny => {
            if !case.model_pth_path().is_file() {
                fail("model.pth is missing".into());
            }
            match safetensors_names(&case.model_safetensors_path()) {
                Ok(n) => Some(n),
                Err(e) => {
                    fail(format!("model.safetensors: {e}"));
                    None
                }
            }
        }
        Suite::Full => {
            let path = case.manifest_path();
            match Manifest::load(&path).and_then(|m| m.generate()) {
                Ok(ts) => Some(ts.into_iter().map(|t| t.name).collect()),
                Err(e) => {
                    fail(format!("{}: {e}", path.display()));
                    None
                }
            }
        }
    };
    if let Some(names) = weight_names {
        let from_weights = Modules::from_weight_names(names.iter().map(String::as_str));
        if from_weights != modules {
            fail(format!("config.json says {modules:?} but the weights have {from_weights:?}"));
        }
    }

    let frames = match case.frames() {
        Ok(f) => f,
        Err(e) => {
            fail(format!("listing frames: {e}"));
            return problems;
        }
    };
    if frames.is_empty() {
        fail("no expected.<frame>.safetensors".into());
    }
    for frame in &frames {
        let tol = match Tolerances::load(&case.tolerances_path(frame)) {
            Ok(t) => t,
            Err(e) => {
                fail(format!("frame {frame}: {e}"));
                continue;
            }
        };
        match Case::frame_png_path(frame, Some(&tol)) {
            Ok(png) if png.is_file() => {}
            Ok(png) => fail(format!("frame {frame}: {} is missing", png.display())),
            Err(e) => fail(e.to_string()),
        }
        let expected = match Expected::load(&case.expected_path(frame)) {
            Ok(e) => e,
            Err(e) => {
                fail(format!("frame {frame}: {e}"));
                continue;
            }
        };
        for p in check_stages(&expected, modules, &tol.omitted) {
            fail(format!("frame {frame}: {p}"));
        }
        let levels = count_levels(&expected, &tol.omitted);
        if let Some(n) = config.raw.get("num_levels").and_then(|v| v.as_u64()) {
            if n != levels as u64 {
                fail(format!("frame {frame}: config.json has num_levels {n}, the stages {levels}"));
            }
        }
        for (name, t) in &expected.tensors {
            if matches!(t.data, TensorData::F32(_)) && !tol.stages.contains_key(name) {
                fail(format!("frame {frame}: no tolerance for f32 stage `{name}`"));
            }
        }
        for (name, t) in &tol.stages {
            if !expected.tensors.contains_key(name) {
                fail(format!("frame {frame}: tolerance for absent stage `{name}`"));
            }
            // Spec section 7: the bound must cover the reference's own
            // f32-vs-f64 spread, or a perfect engine could fail.
            if let Some(spread) = t.f64_max_abs {
                if t.atol < spread {
                    fail(format!("frame {frame}: `{name}` atol {:e} is below the f64 spread {spread:e}", t.atol));
                }
            }
        }
        for m in REQUIRED_MARGINS {
            if !tol.margins.contains_key(*m) {
                fail(format!("frame {frame}: margins has no `{m}`"));
            }
        }
        if modules.paqi && !tol.margins.keys().any(|k| k.starts_with("paqi.")) {
            fail(format!("frame {frame}: PAQI case without any `paqi.*` margin"));
        }
    }
    problems
}

#[test]
fn fixtures_are_present_and_coherent() {
    let tiny = list_cases(Suite::Tiny).unwrap();
    let full = list_cases(Suite::Full).unwrap();
    assert!(
        !tiny.is_empty(),
        "no golden fixtures: expected at least one case directory under {}/tiny \
         (generate them with the reference in golden-tests/reference/)",
        data_dir().display()
    );
    let mut problems = Vec::new();
    for case in tiny.iter().chain(&full) {
        problems.extend(check_case(case));
    }
    assert!(
        problems.is_empty(),
        "{} fixture problem(s) in {} tiny and {} full case(s):\n  {}",
        problems.len(),
        tiny.len(),
        full.len(),
        problems.join("\n  ")
    );
    eprintln!("checked {} tiny and {} full fixture case(s)", tiny.len(), full.len());
}
