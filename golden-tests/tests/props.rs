//! Property tests (issue 8), fixed case counts and a fixed seed
//! (`PROPTEST_RNG_SEED=<u64>` explores another sequence):
//!
//! * `random_valid_models_load_and_run`: random valid small configurations
//!   (every structural rule of `ModelConfig::validate` respected, module sets
//!   M0..M4, f32 and f16, shared and per-layer heads) get a weight file built
//!   straight from `format::tensor_specs` with random small finite weights;
//!   it must load, and inference on random frames of random size and pixel
//!   format must succeed with every stage finite, the documented number of
//!   detections, finite boxes and a priority map summing to 1 (1e-4), the
//!   same result twice and in a fresh workspace, and zero heap allocations in `infer` (f32 and f16
//!   weights, PAQI gate accepting and rejecting).
//! * `fast_kernels_match_reference_on_random_models`: 64 random valid models
//!   run with `KernelMode::Reference` (the naive loops), then with the
//!   portable packed kernels, the AVX2 + FMA ones and the host's fastest
//!   (the AVX-512 GEMM when detected, which must give the AVX2 path's bits
//!   in every stage): every stage within `MODE_RTOL` of the reference, the same
//!   top-K set and PAQI peaks/gate (or a near tie in the reference), the same
//!   detections.
//! * `mutated_files_never_panic`: byte flips, truncations, inserted and
//!   overwritten bytes (biased to the JSON header) of every tiny case's
//!   converted file: `Model::from_bytes` returns (never panics), and a file
//!   that still loads runs a frame.
//! * `mutated_configs_are_typed_errors`: the config JSON in the metadata
//!   with a value replaced (0, -1, huge, fractional, wrong type, null), a key
//!   removed or added, arrays resized, or the text cut: a typed error, never
//!   a panic, never `LoadError::Kernel`; a config that still loads is within
//!   `format::limits`, and neither loading nor planning its workspace makes a
//!   huge allocation (a tracking allocator measures the largest one).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: failures should stop with their message

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::OnceLock;

use engine_core::format::{
    self, limits, ModelConfig, Modules, PaqiConfig, WeightDtype, FORMAT_NAME, META_CONFIG, META_FORMAT,
};
use engine_core::{infer, infer_with, Frame, InferOptions, LoadError, Model, Pixels, StageSink, Workspace};
use golden_tests::engine_check::{convert_case, Captured, Collect};
use golden_tests::fixtures::{list_cases, Suite};
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::{Config, RngSeed};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde_json::Value;

/// Output invariants shared with the fuzz targets.
#[allow(dead_code)]
#[path = "../../fuzz/src/harness.rs"]
mod harness;

// ---------------------------------------------------------------------------
// A global allocator that records, per thread and only while asked, the
// largest single allocation (zeroed allocations stay lazy: forwarded to
// `alloc_zeroed`).

struct Tracking;

thread_local! {
    static TRACK: Cell<bool> = const { Cell::new(false) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    if TRACK.try_with(Cell::get).unwrap_or(false) {
        let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
    }
}

// SAFETY: forwards every call unchanged to the system allocator; only notes sizes.
unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Tracking = Tracking;

/// Runs `f` on this thread and returns its result with the largest single
/// allocation and the number of allocations it made.
fn tracked<T>(f: impl FnOnce() -> T) -> (T, usize, usize) {
    LARGEST.with(|l| l.set(0));
    COUNT.with(|c| c.set(0));
    TRACK.with(|t| t.set(true));
    let r = f();
    TRACK.with(|t| t.set(false));
    (r, LARGEST.with(Cell::get), COUNT.with(Cell::get))
}

// ---------------------------------------------------------------------------

/// Case counts (fixed; the whole file runs in a few seconds in release).
const CASES_MODELS: u32 = 128;
const CASES_FILES: u32 = 256;
const CASES_CONFIGS: u32 = 384;

fn config(cases: u32) -> Config {
    let seed = std::env::var("PROPTEST_RNG_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(0x6a7e_de72);
    Config { cases, rng_seed: RngSeed::Fixed(seed), failure_persistence: None, ..Config::default() }
}

/// Deterministic uniform values in [-1, 1).
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1)
    }
    fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

fn serialize(tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, md: HashMap<String, String>) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> =
        tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(md)).unwrap()
}

/// A converted weight file for `cfg`, built straight from the format's tensor
/// table: weights uniform in +-1/sqrt(fan_in), vectors in +-0.1 (norm scales
/// around 1).
fn weight_file(cfg: &ModelConfig, seed: u64) -> Vec<u8> {
    let mut rng = Rng::new(seed);
    let tensors = format::tensor_specs(cfg)
        .into_iter()
        .map(|s| {
            let fan_in: usize = s.shape.iter().skip(1).product();
            let is_norm_scale = s.shape.len() == 1
                && s.name.ends_with(".weight")
                && (s.name.contains("norm") || s.name.ends_with(".1.weight"));
            let values: Vec<f32> = (0..s.numel())
                .map(|_| {
                    let u = rng.uniform();
                    if s.shape.len() >= 2 {
                        u / (fan_in.max(1) as f32).sqrt()
                    } else if is_norm_scale {
                        1.0 + 0.1 * u
                    } else {
                        0.1 * u
                    }
                })
                .collect();
            let (dtype, bytes) = match cfg.dtype {
                WeightDtype::F32 => (Dtype::F32, values.iter().flat_map(|v| v.to_le_bytes()).collect()),
                WeightDtype::F16 => (
                    Dtype::F16,
                    values
                        .iter()
                        .flat_map(|&v| converters::f64_to_f16_bits(f64::from(v)).unwrap().to_le_bytes())
                        .collect(),
                ),
            };
            (s.name.to_string(), dtype, s.shape.to_vec(), bytes)
        })
        .collect();
    let md = HashMap::from([
        (META_FORMAT.to_owned(), FORMAT_NAME.to_owned()),
        (META_CONFIG.to_owned(), format::config_json(cfg)),
    ]);
    serialize(tensors, md)
}

/// Raw choices; [`build_config`] turns them into a valid configuration.
#[derive(Clone, Debug)]
struct Choices {
    d_model: usize,
    nheads: usize,
    gn_groups: usize,
    layers: (usize, usize),
    dim_feedforward: usize,
    num_levels: usize,
    points: (usize, usize),
    classes: usize,
    input: (usize, usize),
    backbone_width: usize,
    blocks: [usize; 4],
    modules: usize,
    grid: (usize, usize),
    paqi: (usize, usize, usize, bool, f32, f32, f32),
    queries: Index,
    num_select: usize,
    shared_heads: bool,
    f16: bool,
    u16_window: Option<(f32, f32)>,
    pe_temperature: f32,
    mean_std: ([f32; 3], [f32; 3]),
}

fn choices() -> impl Strategy<Value = Choices> {
    let a = (
        prop::sample::select(vec![32usize, 64]),
        prop::sample::select(vec![1usize, 2, 4, 8]),
        prop::sample::select(vec![1usize, 2, 4, 8, 16, 32]),
        (1usize..=2, 1usize..=2),
        prop::sample::select(vec![16usize, 32, 64, 128]),
        3usize..=5,
        (1usize..=4, 1usize..=4),
        1usize..=4,
        (64usize..=160, 64usize..=160),
        2usize..=4,
        prop::array::uniform4(1usize..=2),
        0usize..5,
    );
    let b = (
        (8usize..=64, 8usize..=64),
        (
            1usize..=3,
            1usize..=3,
            0usize..=3,
            any::<bool>(),
            prop::sample::select(vec![0.0f32, 0.005, 0.02]),
            0.5f32..1.0,
            1.0f32..1.5,
        ),
        any::<Index>(),
        1usize..=400,
        any::<bool>(),
        any::<bool>(),
        prop::option::of((0.0f32..30000.0, 100.0f32..30000.0)),
        5.0f32..100.0,
        (prop::array::uniform3(0.0f32..1.0), prop::array::uniform3(0.1f32..1.0)),
    );
    (a, b).prop_map(|(a, b)| Choices {
        d_model: a.0,
        nheads: a.1,
        gn_groups: a.2,
        layers: a.3,
        dim_feedforward: a.4,
        num_levels: a.5,
        points: a.6,
        classes: a.7,
        input: a.8,
        backbone_width: a.9,
        blocks: a.10,
        modules: a.11,
        grid: b.0,
        paqi: b.1,
        queries: b.2,
        num_select: b.3,
        shared_heads: b.4,
        f16: b.5,
        u16_window: b.6,
        pe_temperature: b.7,
        mean_std: b.8,
    })
}

const MODULE_SETS: [(bool, bool, bool); 5] =
    [(false, false, false), (true, false, false), (true, true, false), (true, false, true), (true, true, true)];

fn build_config(c: &Choices) -> ModelConfig {
    let (priority_head, rpfm, paqi) = MODULE_SETS[c.modules];
    let (k, r, radius, gate, gate_max, gate_entropy, gate_ratio) = c.paqi;
    let mut cfg = ModelConfig {
        d_model: c.d_model,
        nheads: c.nheads,
        enc_layers: c.layers.0,
        dec_layers: c.layers.1,
        dim_feedforward: c.dim_feedforward,
        num_levels: c.num_levels,
        enc_points: c.points.0,
        dec_points: c.points.1,
        num_queries: 1,
        num_classes: c.classes,
        backbone_width: c.backbone_width,
        backbone_blocks: c.blocks,
        input_size: [c.input.0, c.input.1],
        pe_temperature: c.pe_temperature,
        num_select: c.num_select,
        mean: c.mean_std.0,
        std: c.mean_std.1,
        u16_window: c.u16_window.map(|(lo, span)| [lo, lo + span]),
        modules: Modules { priority_head, rpfm, paqi },
        priority_grid: [c.grid.0, c.grid.1],
        paqi: PaqiConfig { k, r, radius, gate, gate_max, gate_entropy, gate_ratio },
        gn_groups: c.gn_groups,
        shared_heads: c.shared_heads,
        dtype: if c.f16 { WeightDtype::F16 } else { WeightDtype::F32 },
        ..ModelConfig::paper(Modules::default())
    };
    // Queries <= tokens (and at most 64 to keep the decoder small).
    cfg.num_queries = 1 + c.queries.index(cfg.num_tokens().min(64));
    cfg
}

/// Frames: (width, height, format 0..3, pixel seed).
fn frames() -> impl Strategy<Value = Vec<(usize, usize, u8, u64)>> {
    prop::collection::vec((1usize..=200, 1usize..=200, 0u8..3, any::<u64>()), 1..=2)
}

enum Px {
    G8(Vec<u8>),
    Rgb(Vec<u8>),
    G16(Vec<u16>),
}

fn make_pixels(w: usize, h: usize, fmt: u8, seed: u64) -> Px {
    let mut rng = Rng::new(seed);
    match fmt {
        0 => Px::G8((0..w * h).map(|_| rng.next_u64() as u8).collect()),
        1 => Px::Rgb((0..w * h * 3).map(|_| rng.next_u64() as u8).collect()),
        _ => Px::G16((0..w * h).map(|_| rng.next_u64() as u16).collect()),
    }
}

fn frame_of(px: &Px, width: usize, height: usize) -> Frame<'_> {
    let pixels = match px {
        Px::G8(p) => Pixels::Gray8(p),
        Px::Rgb(p) => Pixels::Rgb8(p),
        Px::G16(p) => Pixels::Gray16(p),
    };
    Frame { width, height, pixels }
}

/// Names of f32 stages holding a non-finite value. `paqi.gate_stats` is
/// exempt: its ratio is documented as infinity when K < 2 (or top2 is 0).
#[derive(Default)]
struct NonFinite(Vec<String>);

impl StageSink for NonFinite {
    fn f32(&mut self, name: &str, _shape: &[usize], data: &[f32]) {
        if name != "paqi.gate_stats" && data.iter().any(|v| !v.is_finite()) {
            self.0.push(name.to_owned());
        }
    }
    fn i64(&mut self, _name: &str, _shape: &[usize], _data: &[i64]) {}
}

#[test]
fn random_valid_models_load_and_run() {
    static RUNS: [AtomicUsize; 3] = [AtomicUsize::new(0), AtomicUsize::new(0), AtomicUsize::new(0)];
    proptest!(config(CASES_MODELS), |(c in choices(), seed in any::<u64>(), frames in frames())| {
        let cfg = build_config(&c);
        prop_assert!(cfg.validate().is_ok(), "generator made an invalid config: {:?}", cfg.validate());
        let file = weight_file(&cfg, seed);
        let model = Model::from_bytes(&file).map_err(|e| TestCaseError::fail(format!("valid file rejected: {e}")))?;
        prop_assert_eq!(model.config(), &cfg);
        let mut ws = Workspace::new(&model);
        for &(w, h, fmt, pseed) in &frames {
            let px = make_pixels(w, h, fmt, pseed);
            let frame = frame_of(&px, w, h);
            let mut sink = NonFinite::default();
            let first: Vec<_> = {
                let out = infer_with(&model, &mut ws, &frame, &InferOptions::default(), Some(&mut sink))
                    .map_err(|e| TestCaseError::fail(format!("infer failed on {w}x{h}: {e}")))?;
                harness::check_output(&model, &out, true);
                // Frames run without PAQI / with the gate accepting / rejecting.
                RUNS[out.gate.map_or(0, |g| if g.accepted { 1 } else { 2 })].fetch_add(1, Relaxed);
                out.detections.iter().map(|d| (d.score.to_bits(), d.label, d.query, d.bbox.map(f32::to_bits))).collect()
            };
            prop_assert!(sink.0.is_empty(), "non-finite stages: {:?}", sink.0);
            // Again, counting allocations: there must be none (f32 and f16
            // weights, PAQI gate accepting or rejecting).
            let (out, _, allocs) = tracked(|| infer(&model, &mut ws, &frame));
            let out = out.map_err(|e| TestCaseError::fail(format!("{e}")))?;
            prop_assert_eq!(allocs, 0, "allocations during infer");
            let again: Vec<_> = out.detections.iter().map(|d| (d.score.to_bits(), d.label, d.query, d.bbox.map(f32::to_bits))).collect();
            prop_assert_eq!(&first, &again, "inference is not deterministic");
            // A workspace that ran other frames (its shared stage arena
            // holds their leftovers) gives the bits of a fresh one.
            let mut fresh_ws = Workspace::new(&model);
            let fresh = infer(&model, &mut fresh_ws, &frame).map_err(|e| TestCaseError::fail(format!("{e}")))?;
            let fresh: Vec<_> = fresh.detections.iter().map(|d| (d.score.to_bits(), d.label, d.query, d.bbox.map(f32::to_bits))).collect();
            prop_assert_eq!(&first, &fresh, "a used workspace changed the result");
        }
    });
    let [none, accepted, rejected] = RUNS.each_ref().map(|r| r.load(Relaxed));
    eprintln!("frames run: {none} without PAQI, {accepted} with the gate accepting, {rejected} rejecting");
    assert!(none > 0 && accepted > 0 && rejected > 0, "the generator missed a PAQI path");
}

/// The six tiny cases converted from `.safetensors` (once).
fn tiny_files() -> &'static [(String, Vec<u8>)] {
    static FILES: OnceLock<Vec<(String, Vec<u8>)>> = OnceLock::new();
    FILES.get_or_init(|| {
        list_cases(Suite::Tiny)
            .unwrap()
            .into_iter()
            .map(|c| {
                let bytes = convert_case(&c, &c.model_safetensors_path()).unwrap();
                (c.name, bytes)
            })
            .collect()
    })
}

fn header_end(f: &[u8]) -> usize {
    usize::try_from(u64::from_le_bytes(f[..8].try_into().unwrap())).unwrap() + 8
}

#[derive(Clone, Debug)]
enum Mutation {
    Flip { at: Index, mask: u8 },
    Truncate { at: Index },
    Insert { at: Index, bytes: Vec<u8> },
    Overwrite { at: Index, bytes: Vec<u8> },
}

fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    let one = prop_oneof![
        4 => (any::<Index>(), 1u8..=255).prop_map(|(at, mask)| Mutation::Flip { at, mask }),
        1 => any::<Index>().prop_map(|at| Mutation::Truncate { at }),
        2 => (any::<Index>(), prop::collection::vec(any::<u8>(), 1..8)).prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        2 => (any::<Index>(), prop::collection::vec(any::<u8>(), 1..8)).prop_map(|(at, bytes)| Mutation::Overwrite { at, bytes }),
    ];
    prop::collection::vec(one, 1..=3)
}

/// Apply mutations; positions fall in the header (length + JSON) when
/// `in_header`, anywhere otherwise.
fn mutate(f: &[u8], muts: &[Mutation], in_header: bool) -> Vec<u8> {
    let mut g = f.to_vec();
    for m in muts {
        let span = if in_header { header_end(f).min(g.len()) } else { g.len() }.max(1);
        match m {
            Mutation::Flip { at, mask } => {
                let i = at.index(span).min(g.len().saturating_sub(1));
                if let Some(b) = g.get_mut(i) {
                    *b ^= mask;
                }
            }
            Mutation::Truncate { at } => g.truncate(at.index(span)),
            Mutation::Insert { at, bytes } => {
                let i = at.index(span).min(g.len());
                g.splice(i..i, bytes.iter().copied());
            }
            Mutation::Overwrite { at, bytes } => {
                let i = at.index(span);
                for (j, &b) in bytes.iter().enumerate() {
                    if let Some(x) = g.get_mut(i + j) {
                        *x = b;
                    }
                }
            }
        }
    }
    g
}

fn run_small_frame(model: &Model) {
    let mut ws = Workspace::new(model);
    let px = vec![77u8; 20 * 15];
    match infer(model, &mut ws, &Frame { width: 20, height: 15, pixels: Pixels::Gray8(&px) }) {
        // Mutated weights may be huge (finite) and overflow: structure only.
        Ok(out) => harness::check_output(model, &out, false),
        Err(e) => panic!("a file that loads failed on a valid frame: {e}"),
    }
}

#[test]
fn mutated_files_never_panic() {
    let files = tiny_files();
    assert_eq!(files.len(), 6);
    static LOADED: AtomicUsize = AtomicUsize::new(0);
    proptest!(config(CASES_FILES), |(case in 0usize..6, in_header in prop::bool::weighted(0.7), muts in mutations())| {
        let (name, f) = &files[case];
        let g = mutate(f, &muts, in_header);
        match Model::from_bytes(&g) {
            Ok(model) => {
                LOADED.fetch_add(1, Relaxed);
                run_small_frame(&model);
            }
            Err(e) => {
                prop_assert!(!e.to_string().is_empty());
                prop_assert!(!matches!(e, LoadError::Kernel(_)), "{name}: internal error {e}");
            }
        };
    });
    eprintln!("mutated files: {} of {CASES_FILES} still loaded (and ran a frame)", LOADED.load(Relaxed));
}

/// Rebuild a converted file with another config JSON (tensors unchanged).
fn with_config_json(f: &[u8], json: &str) -> Vec<u8> {
    let st = SafeTensors::deserialize(f).unwrap();
    let (_, meta) = SafeTensors::read_metadata(f).unwrap();
    let mut md = meta.metadata().clone().unwrap();
    md.insert(META_CONFIG.to_owned(), json.to_owned());
    let tensors =
        st.tensors().into_iter().map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec())).collect();
    serialize(tensors, md)
}

/// Every value position in a JSON document, as a path of object keys /
/// array indices.
#[derive(Clone, Debug)]
enum Key {
    Field(String),
    Item(usize),
}

fn paths(v: &Value, prefix: &mut Vec<Key>, out: &mut Vec<Vec<Key>>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                prefix.push(Key::Field(k.clone()));
                out.push(prefix.clone());
                paths(x, prefix, out);
                prefix.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                prefix.push(Key::Item(i));
                out.push(prefix.clone());
                paths(x, prefix, out);
                prefix.pop();
            }
        }
        _ => {}
    }
}

fn parent_and_key<'v>(root: &'v mut Value, path: &[Key]) -> Option<(&'v mut Value, Key)> {
    let (last, init) = path.split_last()?;
    let mut cur = root;
    for k in init {
        cur = match k {
            Key::Field(f) => cur.get_mut(f.as_str())?,
            Key::Item(i) => cur.get_mut(*i)?,
        };
    }
    Some((cur, last.clone()))
}

#[derive(Clone, Debug)]
enum ConfigEdit {
    /// Replace the value at a path.
    Set(Index, Value),
    /// Remove an object key (or array element) at a path.
    Remove(Index),
    /// Add an unknown key at the top level.
    AddKey(String),
    /// Cut the JSON text.
    Cut(Index),
}

fn replacement() -> impl Strategy<Value = Value> {
    use serde_json::json;
    prop_oneof![
        Just(json!(0)),
        Just(json!(-1)),
        Just(json!(1)),
        Just(json!(2)),
        Just(json!(u64::MAX)),
        Just(json!(i64::MIN)),
        Just(json!(1u64 << 53)),
        Just(json!(1u64 << 32)),
        Just(json!(4096)),
        Just(json!(4097)),
        Just(json!(16385)),
        Just(json!(1e300)),
        Just(json!(-1e-300)),
        Just(json!(0.5)),
        Just(json!("x")),
        Just(json!(null)),
        Just(json!(true)),
        Just(json!([])),
        Just(json!([1, 2, 3, 4, 5])),
        Just(json!({})),
        (0u64..=10_000).prop_map(|n| json!(n)),
    ]
}

fn config_edits() -> impl Strategy<Value = Vec<ConfigEdit>> {
    let one = prop_oneof![
        6 => (any::<Index>(), replacement()).prop_map(|(i, v)| ConfigEdit::Set(i, v)),
        2 => any::<Index>().prop_map(ConfigEdit::Remove),
        1 => "[a-z_]{1,12}".prop_map(ConfigEdit::AddKey),
        1 => any::<Index>().prop_map(ConfigEdit::Cut),
    ];
    prop::collection::vec(one, 1..=2)
}

fn edit_config(json: &str, edits: &[ConfigEdit]) -> String {
    let mut v: Value = serde_json::from_str(json).unwrap();
    let mut text = None;
    for e in edits {
        let mut all = Vec::new();
        paths(&v, &mut Vec::new(), &mut all);
        match e {
            ConfigEdit::Set(i, new) if !all.is_empty() => {
                if let Some((parent, key)) = parent_and_key(&mut v, &all[i.index(all.len())]) {
                    match key {
                        Key::Field(f) => parent[f.as_str()] = new.clone(),
                        Key::Item(n) => parent[n] = new.clone(),
                    }
                }
            }
            ConfigEdit::Remove(i) if !all.is_empty() => {
                if let Some((parent, key)) = parent_and_key(&mut v, &all[i.index(all.len())]) {
                    match (parent, key) {
                        (Value::Object(m), Key::Field(f)) => {
                            m.remove(&f);
                        }
                        (Value::Array(a), Key::Item(n)) => {
                            a.remove(n);
                        }
                        _ => {}
                    }
                }
            }
            ConfigEdit::AddKey(k) => {
                if let Value::Object(m) = &mut v {
                    m.insert(k.clone(), Value::from(1));
                }
            }
            ConfigEdit::Cut(i) => {
                let s = serde_json::to_string(&v).unwrap();
                text = Some(s[..i.index(s.len())].to_owned());
            }
            _ => {}
        }
    }
    text.unwrap_or_else(|| serde_json::to_string(&v).unwrap())
}

/// Largest single allocation accepted while loading a tiny case with a
/// mutated config (the files are 0.9-1.9 MB): the biggest legitimate one is
/// a shape-only table of the encoder tokens (S x d_model floats) at the
/// largest input side `MAX_INPUT_SIDE` (4096: S = 348,160 tokens x 32).
const MAX_LOAD_ALLOCATION: usize = 128 << 20;
/// Workspace bound for the same: the tiny cases planned at 4096x4096 (the
/// largest input `format::limits` allows for weights of these shapes).
const MAX_TINY_WORKSPACE: usize = 2 << 30;

fn within_limits(cfg: &ModelConfig) -> bool {
    cfg.validate().is_ok()
        && cfg.d_model <= limits::MAX_DIM
        && cfg.dim_feedforward <= limits::MAX_DIM
        && cfg.enc_layers <= limits::MAX_LAYERS
        && cfg.dec_layers <= limits::MAX_LAYERS
        && cfg.num_queries <= limits::MAX_QUERIES
        && cfg.num_classes <= limits::MAX_CLASSES
        && cfg.input_size.iter().all(|&s| (limits::MIN_INPUT_SIDE..=limits::MAX_INPUT_SIDE).contains(&s))
        && cfg.num_levels <= limits::MAX_LEVELS
        && cfg.enc_points.max(cfg.dec_points) <= limits::MAX_POINTS
        && cfg.priority_grid.iter().all(|&s| s <= limits::MAX_GRID_SIDE)
        && (!cfg.modules.paqi || cfg.paqi.k.max(cfg.paqi.r) <= limits::MAX_PAQI)
}

#[test]
fn mutated_configs_are_typed_errors() {
    let files = tiny_files();
    static LOADED: AtomicUsize = AtomicUsize::new(0);
    static LARGEST_WS: AtomicUsize = AtomicUsize::new(0);
    proptest!(config(CASES_CONFIGS), |(case in 0usize..6, edits in config_edits())| {
        let (name, f) = &files[case];
        let st = SafeTensors::read_metadata(f).unwrap().1;
        let json = st.metadata().as_ref().unwrap()[META_CONFIG].clone();
        let edited = edit_config(&json, &edits);
        let g = with_config_json(f, &edited);
        let (loaded, largest, _) = tracked(|| Model::from_bytes(&g));
        prop_assert!(largest <= MAX_LOAD_ALLOCATION, "{name}: loading allocated {largest} bytes at once ({edited})");
        match loaded {
            Ok(model) => {
                LOADED.fetch_add(1, Relaxed);
                // Only configurations within the documented caps reach
                // `Workspace::new`.
                prop_assert!(within_limits(model.config()), "{name}: loaded beyond the limits: {edited}");
                let (ws, largest, _) = tracked(|| Workspace::new(&model));
                prop_assert!(largest <= MAX_TINY_WORKSPACE && ws.bytes() <= MAX_TINY_WORKSPACE,
                    "{name}: workspace {} bytes, largest buffer {largest} ({edited})", ws.bytes());
                LARGEST_WS.fetch_max(ws.bytes(), Relaxed);
                drop(ws);
                let [h, w] = model.config().input_size;
                if h * w <= harness::MAX_RUN_INPUT_AREA {
                    run_small_frame(&model);
                }
            }
            Err(e) => {
                prop_assert!(!e.to_string().is_empty());
                prop_assert!(!matches!(e, LoadError::Kernel(_)), "{name}: internal error {e} ({edited})");
            }
        }
    });
    eprintln!(
        "mutated configs: {} of {CASES_CONFIGS} still loaded; largest workspace planned {} MiB",
        LOADED.load(Relaxed),
        LARGEST_WS.load(Relaxed) >> 20
    );
}

/// The corner the random edits rarely reach: every shape-neutral size of a
/// tiny case pushed to its cap (input 4096x4096, priority grid 1024x1024,
/// num_select unbounded) still loads and plans a bounded workspace, and one
/// step beyond a cap is a `LoadError::Limit`.
#[test]
fn shape_neutral_sizes_at_their_caps() {
    let (_, f) = tiny_files().iter().find(|(n, _)| n == "tiny_m4").unwrap();
    let st = SafeTensors::read_metadata(f).unwrap().1;
    let json: Value = serde_json::from_str(&st.metadata().as_ref().unwrap()[META_CONFIG]).unwrap();
    let with = |edit: &dyn Fn(&mut Value)| {
        let mut v = json.clone();
        edit(&mut v);
        with_config_json(f, &serde_json::to_string(&v).unwrap())
    };
    let side = limits::MAX_INPUT_SIDE;
    let grid = limits::MAX_GRID_SIDE;
    let at_caps = with(&|v| {
        v["input_size"] = serde_json::json!([side, side]);
        v["priority_grid"] = serde_json::json!([grid, grid]);
        v["num_select"] = serde_json::json!(u32::MAX);
    });
    let ((model, load_largest, _), load_s) = {
        let t = std::time::Instant::now();
        let r = tracked(|| Model::from_bytes(&at_caps).unwrap());
        (r, t.elapsed().as_secs_f64())
    };
    let (ws, ws_largest, _) = tracked(|| Workspace::new(&model));
    eprintln!(
        "tiny_m4 at input {side}x{side}, grid {grid}x{grid}: load {load_s:.1} s, largest load allocation {} MiB, workspace {} MiB (largest buffer {} MiB)",
        load_largest >> 20,
        ws.bytes() >> 20,
        ws_largest >> 20
    );
    assert!(load_largest <= MAX_LOAD_ALLOCATION);
    assert!(ws.bytes() <= MAX_TINY_WORKSPACE);
    for (key, value) in
        [("input_size", serde_json::json!([side + 1, 64])), ("priority_grid", serde_json::json!([grid + 1, 8]))]
    {
        let e = Model::from_bytes(&with(&|v| v[key] = value.clone())).unwrap_err();
        assert!(matches!(e, LoadError::Limit { .. }), "{key}: {e}");
    }
}

// ---------------------------------------------------------------------------
// Fast kernels against the reference kernels, whole models.

/// A collected f32 stage (empty when not reported).
fn f<'c>(c: &'c Collect, name: &str) -> &'c [f32] {
    c.f32(name).map_or(&[], |(_, d)| d)
}

/// A collected i64 stage (empty when not reported).
fn i<'c>(c: &'c Collect, name: &str) -> &'c [i64] {
    c.i64(name).map_or(&[], |(_, d)| d)
}

/// Relative tolerance of the fast paths against the reference, on the scale
/// `1 + max |reference|` of each stage. The modes differ by rounding only
/// (FMA contraction, summation order inside a GEMM panel, a polynomial
/// `exp`): about 1e-7 relative per operation, grown through up to 16
/// residual blocks, 2 + 2 transformer layers and the normalizations of a
/// random (untrained, so poorly conditioned) model. Measured worst over the
/// 64 cases: 1.0e-5 (`memory`, AVX2 + FMA); printed by the test.
const MODE_RTOL: f64 = 2e-4;

fn scaled_err(a: &[f32], e: &[f32]) -> f64 {
    let scale = 1.0 + e.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    a.iter().zip(e).fold(0.0f64, |m, (&x, &y)| m.max((f64::from(x) - f64::from(y)).abs())) / scale
}

/// The reference's top-K margin: score of the last selected token minus the
/// best unselected (scores = max class logit, as two-stage selection ranks).
fn topk_margin(reference: &Collect, classes: usize) -> f64 {
    let logits = f(reference, "enc.outputs_class");
    let chosen: std::collections::HashSet<i64> = i(reference, "enc.topk_indices").iter().copied().collect();
    let best_unselected = logits
        .chunks(classes)
        .enumerate()
        .filter(|(t, _)| !chosen.contains(&(*t as i64)))
        .map(|(_, c)| c.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)))
        .fold(f32::NEG_INFINITY, f32::max);
    let last = f(reference, "enc.topk_scores").last().copied().unwrap_or(f32::INFINITY);
    f64::from(last) - f64::from(best_unselected)
}

#[test]
fn fast_kernels_match_reference_on_random_models() {
    const CASES: u32 = 64;
    static WORST: std::sync::Mutex<Vec<(String, f64)>> = std::sync::Mutex::new(Vec::new());
    static NEAR_TIES: AtomicUsize = AtomicUsize::new(0);
    static COMPARED: AtomicUsize = AtomicUsize::new(0);
    let (_, host_cpu) = golden_tests::engine_check::host_kernels();
    let modes = [
        ("portable", engine_core::KernelMode::Portable, engine_core::CpuFeatures::none()),
        ("avx2", engine_core::KernelMode::Avx2, host_cpu),
        ("auto", engine_core::KernelMode::Auto, host_cpu),
    ];
    let avx512 = engine_core::Path::select(engine_core::KernelMode::Auto, host_cpu) == engine_core::Path::Avx512;
    static BIT_EQUAL: AtomicUsize = AtomicUsize::new(0);
    proptest!(config(CASES), |(c in choices(), seed in any::<u64>(), frames in frames())| {
        let cfg = build_config(&c);
        let file = weight_file(&cfg, seed);
        let model = Model::from_bytes(&file).map_err(|e| TestCaseError::fail(format!("valid file rejected: {e}")))?;
        let mut ws = Workspace::new(&model);
        let (w, h, fmt, pseed) = frames[0];
        let px = make_pixels(w, h, fmt, pseed);
        let frame = frame_of(&px, w, h);
        let run = |ws: &mut Workspace, kernels, cpu, forced: Option<&[u32]>| -> Result<Collect, TestCaseError> {
            let mut s = Collect::default();
            let opts = InferOptions { kernels, cpu, ..InferOptions::default() };
            let out = match forced {
                Some(r) => engine_core::infer_ranked(&model, ws, &frame, &opts, Some(&mut s), r),
                None => infer_with(&model, ws, &frame, &opts, Some(&mut s)),
            };
            out.map_err(|e| TestCaseError::fail(format!("{e}")))?;
            Ok(s)
        };
        if avx512 {
            // The AVX-512 GEMM computes every element with the AVX2 tile's
            // FMA chain: the whole model must give the same bits.
            let (a2, a5) = (run(&mut ws, engine_core::KernelMode::Avx2, host_cpu, None)?, run(&mut ws, engine_core::KernelMode::Auto, host_cpu, None)?);
            prop_assert_eq!(a2.stages.len(), a5.stages.len());
            for ((name, x), (_, y)) in a2.stages.iter().zip(&a5.stages) {
                let same = match (x, y) {
                    (Captured::F32(_, x), Captured::F32(_, y)) => x.len() == y.len() && x.iter().zip(y.iter()).all(|(p, q)| p.to_bits() == q.to_bits()),
                    (Captured::I64(_, x), Captured::I64(_, y)) => x == y,
                    _ => false,
                };
                prop_assert!(same, "avx512 vs avx2: {} differs", name);
            }
            BIT_EQUAL.fetch_add(1, Relaxed);
        }
        let reference = run(&mut ws, engine_core::KernelMode::Reference, engine_core::CpuFeatures::none(), None)?;
        let forced: Vec<u32> = i(&reference, "enc.topk_indices").iter().map(|&i| i as u32).collect();
        let score_scale = 1.0 + f(&reference, "enc.topk_scores").iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
        let tol = |name: &str| MODE_RTOL * if name.starts_with("post.") { score_scale } else { 1.0 };
        for (mode_name, kernels, cpu) in modes {
            // The mode's own top-K must be the reference's unless the
            // reference's boundary margin is within rounding.
            let natural = run(&mut ws, kernels, cpu, None)?;
            let margin = topk_margin(&reference, cfg.num_classes);
            let mut a = i(&natural, "enc.topk_indices").to_vec();
            let mut e = i(&reference, "enc.topk_indices").to_vec();
            a.sort_unstable();
            e.sort_unstable();
            prop_assert!(a == e || margin <= MODE_RTOL * score_scale,
                "{mode_name}: top-K set differs with margin {margin:e}");
            let fast = run(&mut ws, kernels, cpu, Some(&forced))?;
            // PAQI's discrete choices: equal, or a near tie in the reference
            // (then the stages after it are not comparable).
            let mut comparable = true;
            if cfg.modules.paqi {
                let (rp, fp) = (f(&reference, "paqi.peaks"), f(&fast, "paqi.peaks"));
                let same_cells = rp.len() == fp.len() && rp.chunks(3).zip(fp.chunks(3)).all(|(r, f)| r[0] == f[0] && r[1] == f[1]);
                let same_gate = i(&reference, "paqi.accepted") == i(&fast, "paqi.accepted");
                if !(same_cells && same_gate) {
                    let map = f(&reference, "priority.map");
                    let peak_gap = rp.chunks(3).zip(fp.chunks(3)).fold(0.0f64, |m, (r, f)| m.max((f64::from(r[2]) - f64::from(f[2])).abs()));
                    let map_max = map.iter().fold(0.0f64, |m, &v| m.max(f64::from(v)));
                    let (rs, fs) = (f(&reference, "paqi.gate_stats"), f(&fast, "paqi.gate_stats"));
                    let gate_close = scaled_err(&fs[..2], &rs[..2]) <= MODE_RTOL;
                    prop_assert!(peak_gap <= MODE_RTOL * map_max.max(1e-30) * 10.0 || (same_cells && gate_close),
                        "{mode_name}: PAQI choice differs without a near tie (peaks {rp:?} vs {fp:?}, gate {rs:?} vs {fs:?})");
                    NEAR_TIES.fetch_add(1, Relaxed);
                    comparable = false;
                }
            }
            prop_assert_eq!(reference.stages.len(), fast.stages.len(), "{}: different stage lists", mode_name);
            for ((name, rc), (fname, fc)) in reference.stages.iter().zip(&fast.stages) {
                prop_assert_eq!(name, fname);
                let (re, fe): (&[f32], &[f32]) = match (rc, fc) {
                    (Captured::F32(_, r), Captured::F32(_, x)) => (r, x),
                    _ => (&[], &[]),
                };
                let after_paqi = name.starts_with("paqi.refpoints") || name.starts_with("dec.") || name.starts_with("pred_") || name.starts_with("post.");
                if !comparable && after_paqi {
                    continue;
                }
                if name.starts_with("post.") || name == "paqi.gate_stats" {
                    continue; // below: matched detections / the gate above
                }
                if let (Captured::I64(_, ri), Captured::I64(_, fi)) = (rc, fc) {
                    prop_assert_eq!(ri, fi, "{}: {} differs", mode_name, name);
                    continue;
                }
                prop_assert_eq!(re.len(), fe.len(), "{}: {} size", mode_name, name);
                let err = scaled_err(fe, re);
                {
                    let mut w = WORST.lock().unwrap();
                    let key = format!("{mode_name} {name}");
                    match w.iter_mut().find(|(k, _)| *k == key) {
                        Some(slot) => slot.1 = slot.1.max(err),
                        None => w.push((key, err)),
                    }
                }
                prop_assert!(err <= tol(name), "{mode_name}: {name} differs by {err:e} (scaled) > {:e}", tol(name));
            }
            if comparable {
                // Detections: pair by (query, label); unpaired ones must sit
                // at the selection boundary.
                let key = |s: &Collect| -> Vec<(i64, i64)> { i(s, "post.query_index").iter().copied().zip(i(s, "post.labels").iter().copied()).collect() };
                let (rk, fk) = (key(&reference), key(&fast));
                let (rs, fs) = (f(&reference, "post.scores"), f(&fast, "post.scores"));
                let (rb, fb) = (f(&reference, "post.boxes"), f(&fast, "post.boxes"));
                let last = rs.last().copied().unwrap_or(0.0);
                let box_scale = 1.0 + w.max(h) as f64;
                for (i, k) in rk.iter().enumerate() {
                    match fk.iter().position(|x| x == k) {
                        Some(j) => {
                            prop_assert!((f64::from(rs[i]) - f64::from(fs[j])).abs() <= MODE_RTOL, "{mode_name}: score of {k:?}");
                            let be = scaled_err(&fb[4 * j..4 * j + 4], &rb[4 * i..4 * i + 4]) * (1.0 + rb[4 * i..4 * i + 4].iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()))) / box_scale;
                            prop_assert!(be <= MODE_RTOL, "{mode_name}: box of {k:?} differs by {be:e} of the frame");
                        }
                        None => prop_assert!(f64::from(rs[i] - last) <= 2.0 * MODE_RTOL, "{mode_name}: detection {k:?} (score {}) lost", rs[i]),
                    }
                }
            }
            COMPARED.fetch_add(1, Relaxed);
        }
    });
    let mut worst = WORST.lock().unwrap().clone();
    worst.sort_by(|a, b| b.1.total_cmp(&a.1));
    eprintln!(
        "fast vs reference kernels: {} model runs compared, {} of them AVX-512 = AVX2 bit for bit, {} PAQI near ties; worst scaled errors (tolerance {MODE_RTOL:e}):",
        COMPARED.load(Relaxed),
        BIT_EQUAL.load(Relaxed),
        NEAR_TIES.load(Relaxed)
    );
    for (k, e) in worst.iter().take(12) {
        eprintln!("  {k}: {e:.3e}");
    }
}
