//! Inference allocates nothing (issue 4 / 8): a counting global allocator
//! wraps the system one; after loading and planning, `infer` must perform
//! zero allocations, for M0 (no extensions), M4 with the PAQI gate
//! accepting, and M4 with it rejecting, and for the full-size M4 (its
//! 128- and 256-channel 3x3 convolutions run Winograd F(2x2, 3x3), which
//! the tiny configurations' narrow layers do not).
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failure should stop with its message

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use engine_core::{infer, infer_with, InferOptions, LoadOptions, Model, TemporalPriority, Workspace};
use golden_tests::engine_check::{convert_case, write_full_source, FramePixels};
use golden_tests::fixtures::{list_cases, Case, Suite};

struct Counting;

thread_local! {
    /// Whether this thread's allocations are counted: only the test's own
    /// thread, so libtest's threads (its "running for over 60 seconds"
    /// notice allocates) never count. Const-initialised: reading it
    /// allocates nothing.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

/// Count (or stop counting) this thread's allocations.
fn counting(on: bool) {
    COUNTING.with(|c| c.set(on));
}

fn counted() -> bool {
    COUNTING.try_with(Cell::get).unwrap_or(false)
}
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
/// Bytes asked for by the counted allocations (a realloc counts its new size).
static BYTES: AtomicUsize = AtomicUsize::new(0);
/// The largest counted allocation (what dominates a load's bytes).
static LARGEST: AtomicUsize = AtomicUsize::new(0);
/// Bytes live from counted allocations (frees of them subtracted), and
/// its peak: the heap a loader needs at once.
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn live_add(n: usize) {
    let now = LIVE.fetch_add(n, Ordering::SeqCst) + n;
    PEAK.fetch_max(now, Ordering::SeqCst);
}

// SAFETY: forwards every call unchanged to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if counted() {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
            BYTES.fetch_add(layout.size(), Ordering::SeqCst);
            LARGEST.fetch_max(layout.size(), Ordering::SeqCst);
            live_add(layout.size());
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if counted() {
            // Saturating: a free of memory allocated before counting began.
            let _ = LIVE.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |l| Some(l.saturating_sub(layout.size())));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if counted() {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
            BYTES.fetch_add(new_size, Ordering::SeqCst);
            LARGEST.fetch_max(new_size, Ordering::SeqCst);
            let _ = LIVE.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |l| Some(l.saturating_sub(layout.size())));
            live_add(new_size);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The counter is global: tests that count run one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn case(name: &str) -> Case {
    list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == name).unwrap()
}

/// The converted weight file of a case: tiny ones are committed, the
/// full-size one is regenerated.
fn weights(c: &Case) -> Vec<u8> {
    if c.name.starts_with("full") {
        let path = std::env::temp_dir()
            .join(format!("gaze-noalloc-{}", std::process::id()))
            .join(format!("{}.safetensors", c.name));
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
    counting(true);
    let gate = {
        let out = infer(model, &mut ws, &f).unwrap();
        out.gate.map(|g| g.accepted)
    };
    counting(false);
    (ALLOCS.load(Ordering::SeqCst), gate)
}

#[test]
fn inference_performs_no_heap_allocation() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // Sanity check that the counter works at all.
    counting(true);
    let v: Vec<u8> = Vec::with_capacity(16);
    counting(false);
    drop(v);
    assert!(ALLOCS.load(Ordering::SeqCst) >= 1, "the counting allocator does not count");

    let load = |c: &Case| Model::from_plain_bytes(&weights(c), &LoadOptions::default()).unwrap();
    let (n, gate) = allocations_of_infer(&load(&case("tiny_m0")), "thermal8");
    assert_eq!((n, gate), (0, None), "M0: allocations during infer");
    let (n, gate) = allocations_of_infer(&load(&case("tiny_m4")), "thermal8");
    assert_eq!((n, gate), (0, Some(true)), "M4, gate accepting: allocations during infer");
    let (n, gate) = allocations_of_infer(&load(&case("tiny_m4_reject")), "thermal8");
    assert_eq!((n, gate), (0, Some(false)), "M4, gate rejecting: allocations during infer");
    // Under emulation (.ci/aarch64) the full-size model takes most of an
    // hour; GAZE_NO_ALLOC_TINY_ONLY=1 leaves it to the native run.
    if std::env::var_os("GAZE_NO_ALLOC_TINY_ONLY").is_none() {
        let full = list_cases(Suite::Full).unwrap();
        let full = full.first().expect("the full-size case is missing");
        let model = load(full);
        assert!(model.winograd_bytes() > 0, "the full-size model should have Winograd filters");
        let (n, _) = allocations_of_infer(&model, "thermal8");
        assert_eq!(n, 0, "full-size M4 (Winograd convolutions): allocations during infer");
    }

    caller_memory_workspace_allocates_nothing(&load(&case("tiny_m4")));
    for name in ["tiny_m4", "tiny_m4_reject"] {
        let (n, anchors) = allocations_of_temporal_infer(&load(&case(name)));
        assert_eq!(n, 0, "{name}, temporal priority on: allocations during infer");
        assert!(anchors >= 1, "{name}: the temporal anchors should have been injected");
    }
}

/// Allocations during one `infer_with` with temporal priority on (anchors
/// and the previous map blended), and how many anchors it injected.
fn allocations_of_temporal_infer(model: &Model) -> (usize, usize) {
    let mut ws = Workspace::new(model);
    let png = Case::frame_png_path("thermal8", None).unwrap();
    let pixels = FramePixels::load(&png).unwrap();
    let f = pixels.frame();
    let prev = infer(model, &mut ws, &f).unwrap().priority_map.unwrap().to_vec();
    let [hp, wp] = model.config().priority_grid;
    // Far corners of the grid, away from each other.
    let cells = [[hp as u32 - 1, wp as u32 - 1], [hp as u32 - 1, 0], [0, wp as u32 - 1]];
    let temporal = TemporalPriority { anchors: &cells, blend: Some((&prev, 0.5)) };
    let opts = InferOptions { temporal, ..InferOptions::default() };
    infer_with(model, &mut ws, &f, &opts, None).unwrap();
    ALLOCS.store(0, Ordering::SeqCst);
    counting(true);
    let anchors = infer_with(model, &mut ws, &f, &opts, None).unwrap().temporal_anchors;
    counting(false);
    (ALLOCS.load(Ordering::SeqCst), anchors)
}

/// `bytes` copied to a 64-byte boundary (what a prepacked file needs).
fn aligned(bytes: &[u8]) -> (Vec<u8>, usize) {
    let mut buf = vec![0u8; bytes.len() + 64];
    let start = buf.as_ptr().align_offset(64);
    buf[start..start + bytes.len()].copy_from_slice(bytes);
    (buf, start)
}

/// Heap bytes (and allocations) of loading `bytes`, the model kept.
fn load_counted(bytes: &[u8]) -> (Model<'_>, usize, usize) {
    ALLOCS.store(0, Ordering::SeqCst);
    BYTES.store(0, Ordering::SeqCst);
    LARGEST.store(0, Ordering::SeqCst);
    LIVE.store(0, Ordering::SeqCst);
    PEAK.store(0, Ordering::SeqCst);
    counting(true);
    let m = Model::from_bytes(bytes);
    counting(false);
    (m.unwrap(), BYTES.load(Ordering::SeqCst), ALLOCS.load(Ordering::SeqCst))
}

/// A prepacked file (issue 17): loading it allocates nothing (the plain
/// file's load allocates hundreds of MiB for the paper-size model), and a
/// workspace in caller memory plus a frame allocate nothing: the whole
/// firmware path.
#[test]
fn prepacked_load_allocates_no_weights_and_infer_nothing() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut cases = vec![case("tiny_m4")];
    if std::env::var_os("GAZE_NO_ALLOC_TINY_ONLY").is_none() {
        cases.extend(list_cases(Suite::Full).unwrap());
    }
    for c in &cases {
        for dtype in [engine_core::format::WeightDtype::F32, engine_core::format::WeightDtype::F16] {
            let plain = if c.name.starts_with("full") {
                let path = std::env::temp_dir()
                    .join(format!("gaze-noalloc-packed-{}", std::process::id()))
                    .join(format!("{}.safetensors", c.name));
                write_full_source(c, &path).unwrap();
                let b = golden_tests::engine_check::convert_case_as(c, &path, dtype).unwrap();
                std::fs::remove_file(&path).ok();
                b
            } else {
                golden_tests::engine_check::convert_case_as(c, &c.model_safetensors_path(), dtype).unwrap()
            };
            let packed = converters::prepack(&plain, true).unwrap();
            let (buf, start) = aligned(&packed);
            let bytes = &buf[start..start + packed.len()];
            let (plain_model, plain_bytes, _) = load_counted(&plain);
            drop(plain_model);
            let (model, heap, n) = load_counted(bytes);
            let (peak, kept) = (PEAK.load(Ordering::SeqCst), LIVE.load(Ordering::SeqCst));
            assert!(model.is_prepacked());
            eprintln!("size of Model: {} bytes", std::mem::size_of::<Model<'_>>());
            eprintln!(
                "{} {dtype:?}: prepacked load: {heap} bytes allocated in {n} allocations (largest {}, peak live \
                 {peak}, kept by the model {kept}), file {} bytes; plain load: {plain_bytes} bytes allocated",
                c.name,
                LARGEST.load(Ordering::SeqCst),
                packed.len()
            );
            // No heap at all (what lets a firmware without an allocator
            // load it, see engine-core/no-std-check): the header is read in
            // place, the tensor table generated group by group on the
            // stack, the layer lists have fixed capacity and the shape-only
            // tables live in the workspace.
            assert_eq!((heap, n, peak), (0, 0, 0), "{} {dtype:?}: loading a prepacked file allocated", c.name);
            if c.name.starts_with("full") {
                // The plain file's load allocates at least its weights.
                assert!(plain_bytes > packed.len() / 2, "{plain_bytes}");
            }
            // Caller-memory workspace + one frame: no allocation at all.
            let pixels = FramePixels::load(&Case::frame_png_path("thermal8", None).unwrap()).unwrap();
            let f = pixels.frame();
            let need = Workspace::required_bytes(&model, 1);
            let mut wbuf = vec![0u8; need];
            ALLOCS.store(0, Ordering::SeqCst);
            counting(true);
            let got = {
                let mut ws = Workspace::in_buffer(&model, 1, &mut wbuf).unwrap();
                let out = infer(&model, &mut ws, &f).unwrap();
                counting(false);
                out.detections.len()
            };
            assert_eq!(
                ALLOCS.load(Ordering::SeqCst),
                0,
                "{}: in_buffer + infer on a prepacked model allocated",
                c.name
            );
            assert!(got > 0);
        }
    }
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
    let want: Vec<(u32, [u32; 4], u32)> =
        want.detections.iter().map(|d| (d.score.to_bits(), d.bbox.map(f32::to_bits), d.label)).collect();
    let need = Workspace::required_bytes(model, 2);
    // One spare byte, used to start the workspace off the 64-byte grid.
    let mut buf = vec![0xa5u8; need + 1];
    ALLOCS.store(0, Ordering::SeqCst);
    counting(true);
    let got = {
        let mut ws = Workspace::in_buffer(model, 2, &mut buf[1..]).unwrap();
        let out = infer(model, &mut ws, &f).unwrap();
        // Stop counting before the test's own Vec.
        counting(false);
        out.detections.iter().map(|d| (d.score.to_bits(), d.bbox.map(f32::to_bits), d.label)).collect::<Vec<_>>()
    };
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "Workspace::in_buffer + infer allocated");
    assert_eq!(got, want, "caller-memory workspace: detections differ from an allocated workspace's");
    let e = Workspace::in_buffer(model, 2, &mut buf[..need - 64]).unwrap_err();
    assert_eq!(e, engine_core::LoadError::BufferTooSmall { needed: need, found: need - 64 });
}

#[test]
fn tracker_performs_no_heap_allocation() {
    use engine_core::tracker::EventKind;
    use engine_core::{Observation, Tracker, TrackerConfig};
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // 120 frames: two crossing targets, one vanishing for two frames, one
    // leaving the frame at frame 100, clutter once every 7 frames and more detections
    // than slots in frame 50 (refused births); prepared before counting.
    let frames: Vec<Vec<Observation>> = (0..120)
        .map(|i| {
            let f = i as f32;
            let b = |cx: f32, cy: f32, s: f32| Observation { bbox: [cx - 2.0, cy - 2.0, cx + 2.0, cy + 2.0], score: s };
            let mut v = Vec::with_capacity(40);
            v.push(b(10.0 + 3.0 * f, 100.0, 0.6));
            if !(40..42).contains(&i) && 300.0 - 3.0 * f >= 0.0 {
                v.push(b(300.0 - 3.0 * f, 104.0, 0.5));
            }
            if i % 7 == 3 {
                v.push(b(500.0 - 2.0 * f, 400.0, 0.9));
            }
            if i == 50 {
                v.extend((0..30).map(|k| b(20.0 * k as f32, 300.0, 0.4)));
            }
            v
        })
        .collect();
    let mut t = Tracker::<8>::new(TrackerConfig::default()).unwrap();
    let mut kinds = [0usize; 3];
    counting(true);
    ALLOCS.store(0, Ordering::SeqCst);
    for d in &frames {
        t.update(d, 1.0, 640.0, 512.0, |e| {
            kinds[match e.kind {
                EventKind::Alarm => 0,
                EventKind::Update => 1,
                EventKind::Lost => 2,
            }] += 1;
        });
    }
    t.finish(|_| {});
    counting(false);
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "allocations during tracker updates");
    // The stream did exercise the tracker: alarms, updates, losses, refused births.
    assert!(kinds.iter().all(|&k| k > 0), "events {kinds:?}");
    assert!(t.stats().births_refused > 0);
}

/// A firmware keeps a frame's detections and peaks after reusing the
/// workspace for the next frame (issue 17, point 3): the fixed-capacity
/// copies allocate nothing, hold the best `N` in order, and stay what the
/// first frame gave while the workspace computes another one.
#[test]
fn owned_detections_outlive_the_workspace_and_allocate_nothing() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let c = case("tiny_m4");
    let bytes = weights(&c);
    let model = Model::from_bytes(&bytes).unwrap();
    let first = FramePixels::load(&Case::frame_png_path("thermal8", None).unwrap()).unwrap();
    let second = FramePixels::load(&Case::frame_png_path("thermal16", None).unwrap()).unwrap();
    // What the first frame gives, from a workspace of its own.
    let (want, want_peaks) = {
        let mut ws = Workspace::new(&model);
        let out = infer(&model, &mut ws, &first.frame()).unwrap();
        (out.detections.to_vec(), out.peaks.to_vec())
    };
    assert!(want.len() > 3 && want_peaks.len() >= 2, "{} detections, {} peaks", want.len(), want_peaks.len());
    let mut ws = Workspace::new(&model);
    infer(&model, &mut ws, &first.frame()).unwrap();
    ALLOCS.store(0, Ordering::SeqCst);
    counting(true);
    let (kept, peaks, all) = {
        let out = infer(&model, &mut ws, &first.frame()).unwrap();
        (out.detections_owned::<3>(), out.peaks_owned::<8>(), out.detections_owned::<512>())
    };
    counting(false);
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "the owned copies allocated");
    let other = infer(&model, &mut ws, &second.frame()).unwrap().detections.to_vec();
    assert_ne!(other, want, "the second frame should give other detections");
    assert_eq!(kept.as_slice(), &want[..3]);
    assert_eq!(all.as_slice(), &want[..]);
    assert_eq!(peaks.as_slice(), &want_peaks[..]);
}
