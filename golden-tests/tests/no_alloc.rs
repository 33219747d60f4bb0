//! Inference allocates nothing (issue 4 / 8): a counting global allocator
//! wraps the system one; after loading and planning, `infer` must perform
//! zero allocations, for M0 (no extensions), M4 with the PAQI gate
//! accepting, and M4 with it rejecting, and for the full-size M4 (its
//! 128- and 256-channel 3x3 convolutions run Winograd F(2x2, 3x3), which
//! the tiny configurations' narrow layers do not).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failure should stop with its message

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use engine_core::{infer, Model, Workspace};
use golden_tests::engine_check::{convert_case, write_full_source, FramePixels};
use golden_tests::fixtures::{list_cases, Case, Suite};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call unchanged to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::SeqCst) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::SeqCst) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn case(name: &str) -> Case {
    list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == name).unwrap()
}

/// The converted weight file of a case: tiny ones are committed, the
/// full-size one is regenerated.
fn weights(c: &Case) -> Vec<u8> {
    if c.name.starts_with("full") {
        let path = std::env::temp_dir().join(format!("gaze-noalloc-{}", std::process::id())).join(format!("{}.safetensors", c.name));
        write_full_source(c, &path).unwrap();
        let bytes = convert_case(c, &path).unwrap();
        std::fs::remove_file(&path).ok();
        bytes
    } else {
        convert_case(c, &c.model_safetensors_path()).unwrap()
    }
}

/// Allocations during one `infer` (the test binary runs this test alone
/// in its process, so no other thread allocates meanwhile).
fn allocations_of_infer(model: &Model, frame: &str) -> (usize, Option<bool>) {
    let mut ws = Workspace::new(model);
    let png = Case::frame_png_path(frame, None).unwrap();
    let pixels = FramePixels::load(&png).unwrap();
    let f = pixels.frame();
    // Warm-up run outside the counted window (nothing is lazily allocated,
    // but this keeps the measurement about steady state too).
    infer(model, &mut ws, &f).unwrap();
    ALLOCS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    let gate = {
        let out = infer(model, &mut ws, &f).unwrap();
        out.gate.map(|g| g.accepted)
    };
    COUNTING.store(false, Ordering::SeqCst);
    (ALLOCS.load(Ordering::SeqCst), gate)
}

#[test]
fn inference_performs_no_heap_allocation() {
    // Sanity check that the counter works at all.
    COUNTING.store(true, Ordering::SeqCst);
    let v: Vec<u8> = Vec::with_capacity(16);
    COUNTING.store(false, Ordering::SeqCst);
    drop(v);
    assert!(ALLOCS.load(Ordering::SeqCst) >= 1, "the counting allocator does not count");

    let load = |c: &Case| Model::from_bytes(&weights(c)).unwrap();
    let (n, gate) = allocations_of_infer(&load(&case("tiny_m0")), "thermal8");
    assert_eq!((n, gate), (0, None), "M0: allocations during infer");
    let (n, gate) = allocations_of_infer(&load(&case("tiny_m4")), "thermal8");
    assert_eq!((n, gate), (0, Some(true)), "M4, gate accepting: allocations during infer");
    let (n, gate) = allocations_of_infer(&load(&case("tiny_m4_reject")), "thermal8");
    assert_eq!((n, gate), (0, Some(false)), "M4, gate rejecting: allocations during infer");
    let full = list_cases(Suite::Full).unwrap();
    let full = full.first().expect("the full-size case is missing");
    let model = load(full);
    assert!(model.winograd_bytes() > 0, "the full-size model should have Winograd filters");
    let (n, _) = allocations_of_infer(&model, "thermal8");
    assert_eq!(n, 0, "full-size M4 (Winograd convolutions): allocations during infer");

    caller_memory_workspace_allocates_nothing(&load(&case("tiny_m4")));
}

/// A workspace in caller memory (issue 17): planning it in the caller's
/// bytes and running a frame allocate nothing, a buffer that starts off
/// the alignment works the same, a short one is a typed error, and the
/// outputs are bit-identical to an allocated workspace's.
fn caller_memory_workspace_allocates_nothing(model: &Model) {
    let pixels = FramePixels::load(&Case::frame_png_path("thermal8", None).unwrap()).unwrap();
    let f = pixels.frame();
    let mut owned = Workspace::with_threads(model, 2);
    let want = infer(model, &mut owned, &f).unwrap();
    let want: Vec<(u32, [u32; 4], u32)> = want.detections.iter().map(|d| (d.score.to_bits(), d.bbox.map(f32::to_bits), d.label)).collect();
    let need = Workspace::required_bytes(model, 2);
    // One spare byte, used to start the workspace off the 64-byte grid.
    let mut buf = vec![0xa5u8; need + 1];
    ALLOCS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    let got = {
        let mut ws = Workspace::in_buffer(model, 2, &mut buf[1..]).unwrap();
        let out = infer(model, &mut ws, &f).unwrap();
        // Stop counting before the test's own Vec.
        COUNTING.store(false, Ordering::SeqCst);
        out.detections.iter().map(|d| (d.score.to_bits(), d.bbox.map(f32::to_bits), d.label)).collect::<Vec<_>>()
    };
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "Workspace::in_buffer + infer allocated");
    assert_eq!(got, want, "caller-memory workspace: detections differ from an allocated workspace's");
    let e = Workspace::in_buffer(model, 2, &mut buf[..need - 64]).unwrap_err();
    assert_eq!(e, engine_core::LoadError::BufferTooSmall { needed: need, found: need - 64 });
}
