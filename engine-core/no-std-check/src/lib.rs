//! Links engine-core into a `#![no_std]` artifact (see Cargo.toml).
#![no_std]

use core::alloc::{GlobalAlloc, Layout};
use core::panic::PanicInfo;
use core::sync::atomic::{AtomicUsize, Ordering};

/// A fixed arena bump allocator: enough to show the crate links; firmware
/// brings its own allocator.
struct Bump;

const ARENA: usize = 1 << 20;
static mut HEAP: [u8; ARENA] = [0; ARENA];
static NEXT: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Bump {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let align = layout.align();
        let mut cur = NEXT.load(Ordering::Relaxed);
        loop {
            let start = (cur + align - 1) & !(align - 1);
            let end = match start.checked_add(layout.size()) {
                Some(e) if e <= ARENA => e,
                _ => return core::ptr::null_mut(),
            };
            match NEXT.compare_exchange(cur, end, Ordering::Relaxed, Ordering::Relaxed) {
                // SAFETY: start..end lies inside HEAP and is handed out once.
                Ok(_) => return unsafe { core::ptr::addr_of_mut!(HEAP).cast::<u8>().add(start) },
                Err(c) => cur = c,
            }
        }
    }
    unsafe fn dealloc(&self, _ptr: *mut u8, _layout: Layout) {}
}

#[global_allocator]
static ALLOC: Bump = Bump;

#[panic_handler]
fn panic(_: &PanicInfo<'_>) -> ! {
    loop {}
}

/// Load a model from bytes; returns 0 on success, 1 on a typed error.
///
/// # Safety
/// `ptr` must point to `len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn gaze_detr_check_load(ptr: *const u8, len: usize) -> i32 {
    // SAFETY: the caller guarantees ptr/len describe readable memory.
    let bytes = unsafe { core::slice::from_raw_parts(ptr, len) };
    match engine_core::Model::from_bytes(bytes) {
        Ok(model) => {
            let ws = engine_core::Workspace::new(&model);
            i32::from(ws.bytes() == 0)
        }
        Err(_) => 1,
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
