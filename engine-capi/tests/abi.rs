//! The C functions called from Rust: every documented failure gives its
//! status and a message, results equal the library's, and the workspace
//! path (init in caller memory at any alignment, infer, read) allocates
//! nothing (counted by this binary's global allocator).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, reason = "test code: a failure is the report")]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::ffi::CStr;
use std::ptr::{null, null_mut};

use gaze_detr::*;

/// Counts the allocations of the thread that asked (the test harness's
/// other threads do not disturb a test).
struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: forwarded.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: forwarded.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: forwarded.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn allocs() -> usize {
    ALLOCS.with(Cell::get)
}

fn last_error() -> String {
    // SAFETY: a NUL-terminated thread-local buffer.
    unsafe { CStr::from_ptr(gd_last_error()) }.to_string_lossy().into_owned()
}

fn weights() -> Vec<u8> {
    std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../engine-std/assets/demo/gaze-detr-demo-m4.safetensors"))
        .unwrap()
}

fn open(bytes: &[u8]) -> *mut gd_model {
    let mut m = null_mut();
    // SAFETY: a valid buffer and out pointer.
    assert_eq!(
        unsafe { gd_model_open(bytes.as_ptr(), bytes.len(), null(), &mut m) },
        gd_status::GD_OK,
        "{}",
        last_error()
    );
    m
}

/// A gray frame with a bright square (something to detect).
fn frame8(w: usize, h: usize) -> Vec<u8> {
    let mut px = vec![40u8; w * h];
    for y in h / 3..h / 3 + 12 {
        for x in w / 2..w / 2 + 12 {
            px[y * w + x] = 220;
        }
    }
    px
}

fn gray8(px: &[u8], w: u32, h: u32) -> gd_frame {
    gd_frame { pixels: px.as_ptr().cast(), len: px.len(), width: w, height: h, format: GD_PIXELS_GRAY8 }
}

#[test]
fn open_rejects_bad_input_with_a_status_and_a_message() {
    let mut m = std::ptr::dangling_mut::<gd_model>();
    // SAFETY (all calls below): pointers valid or deliberately NULL.
    unsafe {
        assert_eq!(gd_model_open(null(), 10, null(), &mut m), gd_status::GD_ERR_NULL_POINTER);
        assert!(m.is_null(), "the out handle is cleared on failure");
        assert!(last_error().contains("bytes is NULL"), "{}", last_error());
        assert_eq!(gd_model_open(b"nonsense".as_ptr(), 8, null(), null_mut()), gd_status::GD_ERR_NULL_POINTER);
        assert_eq!(gd_model_open(b"nonsense".as_ptr(), 8, null(), &mut m), gd_status::GD_ERR_MODEL);
        assert!(m.is_null());
        assert!(
            last_error().starts_with("weight file rejected: ") && last_error().contains("safetensors"),
            "{}",
            last_error()
        );
        // A truncated real file.
        let w = weights();
        assert_eq!(gd_model_open(w.as_ptr(), w.len() / 2, null(), &mut m), gd_status::GD_ERR_MODEL);
        assert_eq!(gd_model_free(null_mut()), gd_status::GD_OK);
        // Not a model: the tag check.
        let mut fake = [0u64; 64];
        assert_eq!(gd_model_free(fake.as_mut_ptr().cast()), gd_status::GD_ERR_BAD_HANDLE);
        let mut info = gd_model_info::default();
        assert_eq!(gd_model_query(fake.as_ptr().cast(), &mut info), gd_status::GD_ERR_BAD_HANDLE);
        assert!(last_error().contains("not a live gd_model"), "{}", last_error());
    }
}

#[test]
fn model_info_is_the_demo_models() {
    let w = weights();
    let m = open(&w);
    let mut info = gd_model_info::default();
    // SAFETY: live model, valid out pointer.
    unsafe {
        assert_eq!(gd_model_query(m, &mut info), gd_status::GD_OK);
        assert_eq!(gd_model_free(m), gd_status::GD_OK);
    }
    // engine-std/assets/demo/README.md: M4, input 512x640 (the frames' native size), num_select 50.
    assert_eq!((info.input_width, info.input_height, info.max_detections), (640, 512, 50));
    assert_eq!((info.has_priority_head, info.has_rpfm, info.has_paqi), (1, 1, 1));
    assert!(info.priority_width > 0 && info.priority_height > 0 && info.max_peaks > 0);
}

#[test]
fn workspace_in_caller_memory_at_any_alignment_allocates_nothing_and_matches_the_library() {
    let w = weights();
    let m = open(&w);
    let (fw, fh) = (200usize, 150usize);
    let px = frame8(fw, fh);
    let frame = gray8(&px, fw as u32, fh as u32);
    let mut bytes = 0;
    // SAFETY: live model, valid out pointer.
    assert_eq!(unsafe { gd_workspace_bytes(m, 1, &mut bytes) }, gd_status::GD_OK);

    // The library directly, as the reference.
    let model = engine_core::Model::from_bytes(&w).unwrap();
    let mut ws_ref = engine_core::Workspace::new(&model);
    let opts = engine_core::InferOptions { cpu: engine_std::threads::host_cpu(), ..Default::default() };
    let f = engine_core::Frame { width: fw, height: fh, pixels: engine_core::Pixels::Gray8(&px) };
    let want = engine_core::infer_with(&model, &mut ws_ref, &f, &opts, None).unwrap();
    let want_dets: Vec<gd_detection> = want
        .detections
        .iter()
        .map(|d| gd_detection { score: d.score, label: d.label, query: d.query, bbox: d.bbox })
        .collect();
    let want_map = want.priority_map.unwrap().to_vec();
    let want_gate = want.gate.unwrap();
    assert_eq!(want_dets.len(), 50, "threshold 0 keeps num_select");

    let mut mem = vec![0u8; bytes + 8];
    for off in [0usize, 1, 3, 8] {
        let region = &mut mem[off..off + bytes];
        let mut ws = null_mut();
        let mut n = 0usize;
        let mut dets = vec![gd_detection::default(); 64];
        let mut map = vec![0f32; want_map.len()];
        let (mut gw, mut gh) = (0u32, 0u32);
        let mut gate = gd_gate::default();
        let before = allocs();
        // SAFETY: `region` is ours for the workspace's life; all other
        // pointers are valid.
        unsafe {
            assert_eq!(
                gd_workspace_init(m, 1, region.as_mut_ptr(), region.len(), &mut ws),
                gd_status::GD_OK,
                "{}",
                last_error()
            );
            assert!(
                ws.cast::<u8>() >= region.as_mut_ptr() && ws.cast::<u8>() < region.as_mut_ptr().add(region.len()),
                "the handle lies in caller memory"
            );
            assert_eq!(gd_detection_count(ws, &mut n), gd_status::GD_ERR_NO_RESULT);
            assert_eq!(gd_infer(m, ws, &frame, null()), gd_status::GD_OK, "{}", last_error());
            assert_eq!(gd_detections_copy(ws, dets.as_mut_ptr(), dets.len(), &mut n), gd_status::GD_OK);
            assert_eq!(gd_priority_map(ws, map.as_mut_ptr(), map.len(), &mut gw, &mut gh), gd_status::GD_OK);
            assert_eq!(gd_gate_stats(ws, &mut gate), gd_status::GD_OK);
        }
        assert_eq!(allocs() - before, 0, "init + infer + reads allocated (offset {off})");
        assert_eq!(&dets[..n], &want_dets[..], "offset {off}");
        assert_eq!(map, want_map);
        assert_eq!(gw as usize * gh as usize, want_map.len());
        assert_eq!(
            (gate.max, gate.entropy, gate.ratio, gate.accepted == 1),
            (want_gate.max, want_gate.entropy, want_gate.ratio, want_gate.accepted)
        );
        // SAFETY: live workspace.
        unsafe {
            let mut d = gd_detection::default();
            assert_eq!(gd_detection_get(ws, 49, &mut d), gd_status::GD_OK);
            assert_eq!(d, want_dets[49]);
            assert_eq!(gd_detection_get(ws, 50, &mut d), gd_status::GD_ERR_INDEX);
            assert!(last_error().contains("detection 50 of 50"), "{}", last_error());
            // A threshold keeps the best ones only.
            let mut o = gd_infer_options::default();
            assert_eq!(gd_infer_options_default(&mut o), gd_status::GD_OK);
            o.score_threshold = want_dets[2].score;
            assert_eq!(gd_infer(m, ws, &frame, &o), gd_status::GD_OK);
            assert_eq!(gd_detection_count(ws, &mut n), gd_status::GD_OK);
            assert_eq!(n, want_dets.iter().filter(|d| d.score >= o.score_threshold).count());
            assert!(n >= 3);
            assert_eq!(gd_workspace_release(ws), gd_status::GD_OK);
            // Released: the handle is dead (its memory not yet reused).
            assert_eq!(gd_detection_count(ws, &mut n), gd_status::GD_ERR_BAD_HANDLE);
            assert_eq!(gd_infer(m, ws, &frame, null()), gd_status::GD_ERR_BAD_HANDLE);
        }
    }
    // SAFETY: live model.
    assert_eq!(unsafe { gd_model_free(m) }, gd_status::GD_OK);
}

#[test]
fn bad_sizes_frames_and_options_are_errors() {
    let w = weights();
    let m = open(&w);
    let mut bytes = 0;
    // SAFETY (all calls below): pointers valid or deliberately wrong, as
    // each line says.
    unsafe {
        assert_eq!(gd_workspace_bytes(m, 0, &mut bytes), gd_status::GD_ERR_INVALID_ARGUMENT);
        assert_eq!(gd_workspace_bytes(m, GD_MAX_THREADS + 1, &mut bytes), gd_status::GD_ERR_INVALID_ARGUMENT);
        assert_eq!(gd_workspace_bytes(m, 1, &mut bytes), gd_status::GD_OK);
        let mut two = 0;
        assert_eq!(gd_workspace_bytes(m, 2, &mut two), gd_status::GD_OK);
        assert_eq!(two - bytes, engine_core::SLOT_FLOATS * 4, "one more thread, one more scratch slot");
        let mut mem = vec![0u8; bytes];
        let mut ws = null_mut();
        // Short by one byte (the worst alignment needs every byte).
        assert_eq!(gd_workspace_init(m, 1, mem.as_mut_ptr(), bytes - 1, &mut ws), gd_status::GD_ERR_BUFFER_TOO_SMALL);
        assert!(ws.is_null());
        assert!(last_error().contains("gd_workspace_bytes"), "{}", last_error());
        assert_eq!(gd_workspace_init(m, 1, null_mut(), bytes, &mut ws), gd_status::GD_ERR_NULL_POINTER);
        assert_eq!(gd_workspace_init(m, 1, mem.as_mut_ptr(), bytes, &mut ws), gd_status::GD_OK);

        let px = frame8(64, 48);
        let mut f = gray8(&px, 64, 48);
        f.len -= 1;
        assert_eq!(gd_infer(m, ws, &f, null()), gd_status::GD_ERR_FRAME);
        assert!(last_error().contains("needs 3072 bytes, len is 3071"), "{}", last_error());
        let f0 = gd_frame { pixels: null(), len: 0, width: 0, height: 0, format: GD_PIXELS_GRAY8 };
        assert_eq!(gd_infer(m, ws, &f0, null()), gd_status::GD_ERR_FRAME, "empty frame");
        let f1 = gd_frame { format: 7, ..gray8(&px, 64, 48) };
        assert_eq!(gd_infer(m, ws, &f1, null()), gd_status::GD_ERR_INVALID_ARGUMENT);
        assert_eq!(gd_infer(m, ws, null(), null()), gd_status::GD_ERR_NULL_POINTER);
        // 16-bit pixels off their 2-byte boundary.
        let wide = vec![0u16; 64 * 48 + 1];
        let odd = gd_frame {
            pixels: wide.as_ptr().cast::<u8>().add(1).cast(),
            len: 64 * 48 * 2,
            width: 64,
            height: 48,
            format: GD_PIXELS_GRAY16,
        };
        assert_eq!(gd_infer(m, ws, &odd, null()), gd_status::GD_ERR_ALIGNMENT);
        let good16 = gd_frame { pixels: wide.as_ptr().cast(), ..odd };
        assert_eq!(gd_infer(m, ws, &good16, null()), gd_status::GD_OK, "{}", last_error());
        let rgb = vec![90u8; 64 * 48 * 3];
        let frgb =
            gd_frame { pixels: rgb.as_ptr().cast(), len: rgb.len(), width: 64, height: 48, format: GD_PIXELS_RGB8 };
        assert_eq!(gd_infer(m, ws, &frgb, null()), gd_status::GD_OK, "{}", last_error());

        let good = gray8(&px, 64, 48);
        let mut o = gd_infer_options::default();
        for (field, v) in [("threshold", -0.5f32), ("threshold", f32::NAN), ("threshold", 1.5)] {
            o.score_threshold = v;
            assert_eq!(gd_infer(m, ws, &good, &o), gd_status::GD_ERR_INVALID_ARGUMENT, "{field} {v}");
        }
        o = gd_infer_options { kernels: 9, ..Default::default() };
        assert_eq!(gd_infer(m, ws, &good, &o), gd_status::GD_ERR_INVALID_ARGUMENT);
        for cpu in [GD_CPU_AVX2_FMA_F16C, GD_CPU_STATED | GD_CPU_AVX512F, GD_CPU_STATED | 0x40] {
            o = gd_infer_options { cpu, ..Default::default() };
            assert_eq!(gd_infer(m, ws, &good, &o), gd_status::GD_ERR_INVALID_ARGUMENT, "cpu {cpu:#x}");
        }
        // A failed inference leaves no result behind.
        let mut n = 0;
        assert_eq!(gd_detection_count(ws, &mut n), gd_status::GD_ERR_NO_RESULT);
        // Stated: no features (the portable kernels) and the reference loops
        // agree with the host's kernels up to rounding.
        let mut runs = Vec::new();
        for (kernels, cpu) in
            [(GD_KERNELS_AUTO, GD_CPU_HOST), (GD_KERNELS_AUTO, GD_CPU_STATED), (GD_KERNELS_REFERENCE, GD_CPU_HOST)]
        {
            o = gd_infer_options { kernels, cpu, ..Default::default() };
            assert_eq!(gd_infer(m, ws, &good, &o), gd_status::GD_OK, "{}", last_error());
            let mut d = gd_detection::default();
            assert_eq!(gd_detection_get(ws, 0, &mut d), gd_status::GD_OK);
            runs.push(d);
        }
        for d in &runs[1..] {
            assert!((d.score - runs[0].score).abs() < 1e-3 && d.label == runs[0].label, "{d:?} vs {:?}", runs[0]);
        }
        // The priority map: grid query with capacity 0, too small a buffer.
        let (mut gw, mut gh) = (0, 0);
        assert_eq!(gd_priority_map(ws, null_mut(), 0, &mut gw, &mut gh), gd_status::GD_OK);
        let mut small = vec![0f32; (gw * gh) as usize - 1];
        assert_eq!(
            gd_priority_map(ws, small.as_mut_ptr(), small.len(), &mut gw, &mut gh),
            gd_status::GD_ERR_BUFFER_TOO_SMALL
        );
        let mut peaks = [gd_peak::default(); 2];
        assert_eq!(gd_peaks_copy(ws, peaks.as_mut_ptr(), 1, &mut n), gd_status::GD_OK);
        assert!(n >= 1 && peaks[1] == gd_peak::default(), "only capacity peaks are written");
        assert_eq!(gd_workspace_release(ws), gd_status::GD_OK);
        assert_eq!(gd_model_free(m), gd_status::GD_OK);
    }
}

#[test]
fn a_pool_gives_the_same_bits() {
    let w = weights();
    let m = open(&w);
    let px = frame8(320, 256);
    let frame = gray8(&px, 320, 256);
    let mut results = Vec::new();
    // SAFETY: live handles, valid pointers, memory ours until release.
    unsafe {
        let mut pool = null_mut();
        assert_eq!(gd_pool_new(0, &mut pool), gd_status::GD_ERR_INVALID_ARGUMENT);
        assert_eq!(gd_pool_new(3, &mut pool), gd_status::GD_OK);
        let mut t = 0;
        assert_eq!(gd_pool_threads(pool, &mut t), gd_status::GD_OK);
        assert!((1..=3).contains(&t));
        for (threads, p) in [(1usize, null()), (3, pool.cast_const())] {
            let mut bytes = 0;
            assert_eq!(gd_workspace_bytes(m, threads, &mut bytes), gd_status::GD_OK);
            let mut mem = vec![0u8; bytes];
            let mut ws = null_mut();
            assert_eq!(gd_workspace_init(m, threads, mem.as_mut_ptr(), bytes, &mut ws), gd_status::GD_OK);
            let o = gd_infer_options { pool: p, ..Default::default() };
            assert_eq!(gd_infer(m, ws, &frame, &o), gd_status::GD_OK, "{}", last_error());
            let mut dets = vec![gd_detection::default(); 50];
            let mut n = 0;
            assert_eq!(gd_detections_copy(ws, dets.as_mut_ptr(), 50, &mut n), gd_status::GD_OK);
            results.push(dets);
            assert_eq!(gd_workspace_release(ws), gd_status::GD_OK);
        }
        let o = gd_infer_options { pool: m.cast::<gd_pool>().cast_const(), ..Default::default() };
        let mut bytes = 0;
        assert_eq!(gd_workspace_bytes(m, 1, &mut bytes), gd_status::GD_OK);
        let mut mem = vec![0u8; bytes];
        let mut ws = null_mut();
        assert_eq!(gd_workspace_init(m, 1, mem.as_mut_ptr(), bytes, &mut ws), gd_status::GD_OK);
        assert_eq!(gd_infer(m, ws, &frame, &o), gd_status::GD_ERR_BAD_HANDLE, "a model is not a pool");
        assert_eq!(gd_pool_free(pool), gd_status::GD_OK);
        assert_eq!(gd_model_free(m), gd_status::GD_OK);
    }
    assert_eq!(results[0], results[1]);
}

/// `golden-tests/data/tiny/tiny_m0` (no priority head, no RPFM, no PAQI)
/// converted, with the options its fixture needs.
fn tiny_m0() -> Vec<u8> {
    let src = concat!(env!("CARGO_MANIFEST_DIR"), "/../golden-tests/data/tiny/tiny_m0/model.safetensors");
    let opts =
        converters::ConvertOptions { nheads: Some(4), input_size: [128, 128], num_select: 40, ..Default::default() };
    converters::convert(&std::fs::read(src).unwrap(), converters::InputKind::Safetensors, &opts).unwrap().bytes
}

#[test]
fn a_workspace_fits_only_its_model_and_absent_modules_have_no_result() {
    let (wd, wt) = (weights(), tiny_m0());
    let (demo, tiny) = (open(&wd), open(&wt));
    let px = frame8(64, 48);
    let frame = gray8(&px, 64, 48);
    // SAFETY: live handles, valid pointers, memory ours until release.
    unsafe {
        let mut info = gd_model_info::default();
        assert_eq!(gd_model_query(tiny, &mut info), gd_status::GD_OK);
        assert_eq!((info.input_width, info.input_height, info.max_detections), (128, 128, 40));
        assert_eq!((info.has_priority_head, info.has_paqi, info.priority_width, info.max_peaks), (0, 0, 0, 0));
        let mut bytes = 0;
        assert_eq!(gd_workspace_bytes(tiny, 1, &mut bytes), gd_status::GD_OK);
        let mut mem = vec![0u8; bytes];
        let mut ws = null_mut();
        assert_eq!(gd_workspace_init(tiny, 1, mem.as_mut_ptr(), mem.len(), &mut ws), gd_status::GD_OK);
        assert_eq!(gd_infer(demo, ws, &frame, null()), gd_status::GD_ERR_WORKSPACE_MISMATCH);
        assert!(last_error().contains("different model"), "{}", last_error());
        assert_eq!(gd_infer(tiny, ws, &frame, null()), gd_status::GD_OK, "{}", last_error());
        let mut n = 0;
        assert_eq!(gd_detection_count(ws, &mut n), gd_status::GD_OK);
        assert_eq!(n, 40);
        let (mut gw, mut gh) = (1, 1);
        assert_eq!(gd_priority_map(ws, null_mut(), 0, &mut gw, &mut gh), gd_status::GD_ERR_NO_RESULT);
        assert!(last_error().contains("no priority head"), "{}", last_error());
        let mut g = gd_gate::default();
        assert_eq!(gd_gate_stats(ws, &mut g), gd_status::GD_ERR_NO_RESULT);
        assert_eq!(gd_peaks_copy(ws, null_mut(), 0, &mut n), gd_status::GD_OK);
        assert_eq!(n, 0);
        assert_eq!(gd_workspace_release(ws), gd_status::GD_OK);
        assert_eq!(gd_model_free(demo), gd_status::GD_OK);
        assert_eq!(gd_model_free(tiny), gd_status::GD_OK);
    }
}

/// A prepacked file (issue 17) opens in place from 64-byte aligned bytes,
/// describes the same model as the plain file, and from bytes off the
/// boundary is `GD_ERR_ALIGNMENT` naming the tensor (never a copy).
#[test]
fn prepacked_file_opens_in_place_and_misaligned_is_an_alignment_error() {
    let plain = weights();
    let packed = converters::prepack(&plain, true).unwrap();
    let mut buf = vec![0u8; packed.len() + 128];
    let start = buf.as_ptr().align_offset(64);
    buf[start..start + packed.len()].copy_from_slice(&packed);
    let (mp, mq) = (open(&buf[start..start + packed.len()]), open(&plain));
    let (mut ip, mut iq) = (gd_model_info::default(), gd_model_info::default());
    // SAFETY: live models, writable infos.
    unsafe {
        assert_eq!(gd_model_query(mp, &mut ip), gd_status::GD_OK);
        assert_eq!(gd_model_query(mq, &mut iq), gd_status::GD_OK);
    }
    assert_eq!(format!("{ip:?}"), format!("{iq:?}"));
    buf.copy_within(start..start + packed.len(), start + 4);
    let mut m = null_mut();
    // SAFETY: a valid buffer and out pointer.
    let s = unsafe { gd_model_open(buf[start + 4..].as_ptr(), packed.len(), null(), &mut m) };
    assert_eq!(s, gd_status::GD_ERR_ALIGNMENT);
    assert!(m.is_null() && last_error().contains("64-byte aligned"), "{}", last_error());
    // SAFETY: models from gd_model_open, freed once.
    unsafe {
        assert_eq!(gd_model_free(mp), gd_status::GD_OK);
        assert_eq!(gd_model_free(mq), gd_status::GD_OK);
    }
}
