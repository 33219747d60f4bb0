//! The committed C header is what cbindgen generates from the Rust
//! declarations (issue 17: "a header under version control, checked to
//! match the Rust side"). Set GD_BLESS_HEADER=1 to rewrite it after a
//! deliberate change of the interface.

#![allow(clippy::panic, reason = "test code: a failure is the report")]

use std::path::Path;

fn generate() -> String {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = match cbindgen::Config::from_file(dir.join("cbindgen.toml")) {
        Ok(c) => c,
        Err(e) => panic!("cbindgen.toml: {e}"),
    };
    // The crate root; cbindgen follows its `mod` declarations. Parsed
    // directly (no `cargo metadata`: no network, no lock on the build
    // directory).
    let builder = cbindgen::Builder::new().with_config(config).with_src(dir.join("src/lib.rs"));
    let bindings = match builder.generate() {
        Ok(b) => b,
        Err(e) => panic!("cbindgen: {e}"),
    };
    let mut out = Vec::new();
    bindings.write(&mut out);
    match String::from_utf8(out) {
        Ok(s) => s,
        Err(e) => panic!("header not UTF-8: {e}"),
    }
}

#[test]
fn header_matches() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("include/gaze_detr.h");
    let generated = generate();
    if std::env::var_os("GD_BLESS_HEADER").is_some() {
        std::fs::write(&path, &generated).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    if committed != generated {
        let first = committed
            .lines()
            .zip(generated.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(committed.lines().count().min(generated.lines().count()));
        panic!(
            "{} differs from the Rust declarations (first at line {}: committed {:?}, generated {:?}); \
             rerun with GD_BLESS_HEADER=1 after a deliberate interface change",
            path.display(),
            first + 1,
            committed.lines().nth(first),
            generated.lines().nth(first)
        );
    }
    // The header is C: every declaration the library exports is in it.
    for f in [
        "gd_model_open",
        "gd_workspace_init",
        "gd_infer",
        "gd_detections_copy",
        "gd_priority_map",
        "gd_gate_stats",
        "gd_last_error",
        "gd_spec_version",
    ] {
        assert!(generated.contains(&format!("{f}(")), "{f} missing from the header");
    }
}
