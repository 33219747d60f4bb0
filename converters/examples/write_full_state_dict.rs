//! Writes the full-size `full_m4` state dict (regenerated bit-exactly by
//! golden-tests' weight generator) as a `.safetensors` file, to benchmark
//! `gaze-detr-convert` on a paper-size checkpoint:
//!
//! ```text
//! cargo run --release -p converters --example write_full_state_dict -- /tmp/full_m4.safetensors
//! /usr/bin/time -v target/release/gaze-detr-convert convert /tmp/full_m4.safetensors /tmp/full_m4.gdw
//! ```

use std::process::ExitCode;

fn main() -> ExitCode {
    let Some(out) = std::env::args().nth(1) else {
        eprintln!("usage: write_full_state_dict OUT.safetensors");
        return ExitCode::from(2);
    };
    let manifest = golden_tests::fixtures::data_dir().join("full/full_m4/weights.manifest.json");
    let result = golden_tests::weightgen::Manifest::load(&manifest)
        .and_then(|m| m.generate())
        .and_then(|t| golden_tests::weightgen::to_safetensors_bytes(&t, None));
    match result {
        Ok(bytes) => match std::fs::write(&out, bytes) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("{out}: {e}");
                ExitCode::from(1)
            }
        },
        Err(e) => {
            eprintln!("{e}");
            ExitCode::from(1)
        }
    }
}
