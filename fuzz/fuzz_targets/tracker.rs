//! Fuzz target `tracker`: random detection streams through the warning
//! mode's tracker; see `fuzz/src/harness.rs` (`harness::tracker`) for the
//! input layout and the properties checked.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    gaze_detr_fuzz::harness::tracker(data);
});
