//! Fuzz target `pth_pickle`: see `fuzz/src/harness.rs` (`harness::pth_pickle`)
//! for what is checked. Crashes found here are kept under
//! `golden-tests/tests/data/fuzz/pth_pickle/` and replayed on stable by
//! `golden-tests/tests/fuzz_regressions.rs`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = gaze_detr_fuzz::harness::pth_pickle(data);
});
