//! Replays every input the fuzzers ever crashed on (issue 8), on stable and
//! without a fuzzer: `golden-tests/tests/data/fuzz/<target>/*` through the
//! same harness the libFuzzer targets run (`fuzz/src/harness.rs`, included
//! here), so each fixed crash stays fixed. Also checks that the committed
//! seeds in `fuzz/seeds/` still are what they claim to be (valid inputs of
//! the current format), so the fuzzers keep starting from deep inputs.
//!
//! A new crash: copy `fuzz/artifacts/<target>/crash-*` to
//! `golden-tests/tests/data/fuzz/<target>/<short-name>` and fix the bug.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: failures should stop with their message

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use engine_core::Model;

#[allow(dead_code)]
#[path = "../../fuzz/src/harness.rs"]
mod harness;

type Target = fn(&[u8]);

/// Every fuzz target and its harness entry point (`fuzz/fuzz_targets/*.rs`).
const TARGETS: [(&str, Target); 7] = [
    ("load_model", harness::model_bytes),
    ("prepacked", harness::prepacked),
    ("safetensors_convert", harness::safetensors),
    ("pth_reader", harness::pth),
    ("pth_pickle", |d| {
        harness::pth_pickle(d);
    }),
    ("frames", harness::frame),
    ("tracker", harness::tracker),
];

fn files_in(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = rd.map(|e| e.unwrap().path()).filter(|p| p.is_file()).collect();
    v.sort();
    v
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs `target` on every file of `dir`; returns how many ran and the
/// failures (file: panic message).
fn replay(target: Target, dir: &Path) -> (usize, Vec<String>) {
    let files = files_in(dir);
    let mut failures = Vec::new();
    for f in &files {
        let bytes = std::fs::read(f).unwrap();
        if let Err(p) = catch_unwind(AssertUnwindSafe(|| target(&bytes))) {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_owned()))
                .unwrap_or_default();
            failures.push(format!("{}: {msg}", f.display()));
        }
    }
    (files.len(), failures)
}

#[test]
fn committed_crash_inputs_do_not_crash() {
    let root = repo().join("golden-tests/tests/data/fuzz");
    let mut failures = Vec::new();
    for (name, target) in TARGETS {
        let (n, f) = replay(target, &root.join(name));
        eprintln!("{name}: {n} regression inputs replayed");
        failures.extend(f);
    }
    assert!(failures.is_empty(), "regressions:\n{}", failures.join("\n"));
}

#[test]
fn committed_seeds_are_valid_and_do_not_crash() {
    let seeds = repo().join("fuzz/seeds");
    let mut failures = Vec::new();
    for (name, target) in TARGETS {
        let (n, f) = replay(target, &seeds.join(name));
        assert!(n > 0 || name == "pth_reader", "no committed seeds for {name}");
        failures.extend(f);
    }
    assert!(failures.is_empty(), "seeds:\n{}", failures.join("\n"));
    // The weight-file seeds must load with this engine and the state-dict
    // seeds must convert: otherwise regenerate them
    // (`cargo run --manifest-path fuzz/Cargo.toml --example gen_seeds`).
    for f in files_in(&seeds.join("load_model")) {
        let e = Model::from_bytes(&std::fs::read(&f).unwrap()).err();
        assert!(e.is_none(), "{}: {e:?} (stale seed?)", f.display());
    }
    // The prepacked seeds are what `Model::prepack` makes of the
    // `load_model` seeds today (regenerate with gen_seeds otherwise).
    for f in files_in(&seeds.join("prepacked")) {
        let plain = seeds.join("load_model").join(f.file_name().unwrap());
        let want = Model::prepack(&std::fs::read(&plain).unwrap(), true).unwrap();
        assert!(std::fs::read(&f).unwrap() == want, "{}: stale prepacked seed", f.display());
    }
    for f in files_in(&seeds.join("safetensors_convert")) {
        let r = converters::convert(
            &std::fs::read(&f).unwrap(),
            converters::InputKind::Safetensors,
            &harness::convert_options(),
        );
        assert!(r.is_ok(), "{}: {:?} (stale seed?)", f.display(), r.err());
    }
    // The unzipped .pth test files read as state dicts again.
    for (name, tensors) in [("plain_f32", 9), ("views", 0), ("dino_like", 0)] {
        let n = harness::pth_pickle(&std::fs::read(seeds.join(format!("pth_pickle/{name}.pieces"))).unwrap());
        eprintln!("pth_pickle/{name}.pieces: {n} tensors");
        assert!(n > 0 && (tensors == 0 || n == tensors), "pth_pickle/{name}.pieces read {n} tensors");
    }
}

/// `load_model/huge_finite_weights.safetensors` (what `load_model` first
/// flagged, when its harness still demanded finite scores): finite weights
/// of magnitude 2.5e38 load, overflow to non-finite activations, and
/// inference still returns normally (the README's "Safety and limits").
#[test]
fn huge_finite_weights_run_to_non_finite_scores_without_panicking() {
    let f = repo().join("golden-tests/tests/data/fuzz/load_model/huge_finite_weights.safetensors");
    let bytes = std::fs::read(f).unwrap();
    let model = Model::from_bytes(&bytes).unwrap();
    let mut ws = engine_core::Workspace::new(&model);
    let px = [97u8; 16 * 12];
    let out = engine_core::infer(
        &model,
        &mut ws,
        &engine_core::Frame { width: 16, height: 12, pixels: engine_core::Pixels::Gray8(&px) },
    )
    .unwrap();
    harness::check_output(&model, &out, false);
    assert!(out.detections.iter().any(|d| !d.score.is_finite()), "expected overflowed (NaN) scores");
}
