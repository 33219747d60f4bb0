//! Links engine-core into a `#![no_std]` artifact without a global
//! allocator (see Cargo.toml): what a firmware without a heap links. The
//! exported functions are the whole embedding: a prepacked weight file
//! borrowed in place, the workspace carved from caller memory, one frame,
//! the detections read back, and the warning-mode tracker.
#![no_std]

use core::panic::PanicInfo;

use engine_core::{infer, Frame, Model, Pixels, Workspace};

#[panic_handler]
fn panic(_: &PanicInfo<'_>) -> ! {
    loop {}
}

/// Bytes of workspace a prepacked model needs for one thread, or 0 when the
/// file does not load.
///
/// # Safety
/// `model` must point to `len` readable bytes (64-byte aligned for a
/// prepacked file).
#[no_mangle]
pub unsafe extern "C" fn gaze_detr_check_workspace_bytes(model: *const u8, len: usize) -> usize {
    // SAFETY: the caller guarantees model/len describe readable memory.
    let bytes = unsafe { core::slice::from_raw_parts(model, len) };
    match Model::from_bytes(bytes) {
        Ok(m) => Workspace::required_bytes(&m, 1),
        Err(_) => 0,
    }
}

/// Load a prepacked model, carve its workspace from `ws`, run one 8-bit
/// gray frame; returns the number of detections, or -1 (the file does not
/// load), -2 (the workspace is too small), -3 (inference failed).
///
/// # Safety
/// `model`, `ws` and `pixels` must point to `len`, `ws_len` and
/// `width * height` bytes, readable (`ws`: writable), and not overlap.
#[no_mangle]
pub unsafe extern "C" fn gaze_detr_check_infer(
    model: *const u8,
    len: usize,
    ws: *mut u8,
    ws_len: usize,
    pixels: *const u8,
    width: usize,
    height: usize,
) -> i32 {
    // SAFETY: the caller guarantees the three regions (see above).
    let (bytes, ws, px) = unsafe {
        (
            core::slice::from_raw_parts(model, len),
            core::slice::from_raw_parts_mut(ws, ws_len),
            core::slice::from_raw_parts(pixels, width.saturating_mul(height)),
        )
    };
    let Ok(m) = Model::from_bytes(bytes) else { return -1 };
    let Ok(mut w) = Workspace::in_buffer(&m, 1, ws) else { return -2 };
    let frame = Frame { width, height, pixels: Pixels::Gray8(px) };
    match infer(&m, &mut w, &frame) {
        Ok(out) => out.detections.len() as i32,
        Err(_) => -3,
    }
}

/// Track one detection box for `frames` frames with the warning-mode
/// tracker; returns the number of alarms raised (1 once `frames >= 3`).
#[no_mangle]
pub extern "C" fn gaze_detr_check_track(frames: u32) -> u32 {
    let mut t = match engine_core::Tracker::<8>::new(engine_core::TrackerConfig::default()) {
        Ok(t) => t,
        Err(_) => return u32::MAX,
    };
    let mut alarms = 0;
    for i in 0..frames {
        let x = i as f32;
        let o = engine_core::Observation { bbox: [x, 10.0, x + 3.0, 13.0], score: 0.5 };
        t.update(&[o], 1.0, 640.0, 512.0, |e| alarms += u32::from(e.kind == engine_core::tracker::EventKind::Alarm));
    }
    alarms
}
