//! Fuzz target `prepacked`: see `fuzz/src/harness.rs` (`harness::prepacked`) for what
//! is checked. Crashes found here are kept under
//! `golden-tests/tests/data/fuzz/prepacked/` and replayed on stable by
//! `golden-tests/tests/fuzz_regressions.rs`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    gaze_detr_fuzz::harness::prepacked(data);
});
