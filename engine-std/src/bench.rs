//! `gaze-detr bench`: latency of one frame on this machine (median, min,
//! max over `--iters` runs after one warm-up) and where it goes, per stage.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use engine_core::{infer_with, Frame, KernelMode, Pixels, Stage, StageTimer, Workspace};
use serde_json::{json, Map, Value};

use crate::error::{Error, Result};
use crate::frames::FramePixels;
use crate::json::f64_value;
use crate::model_file::{WeightFile, Weights};
use crate::threads::{host_options, kernels_name, Pool};

/// Usage of `gaze-detr bench`.
pub const USAGE: &str = "\
gaze-detr bench --weights W [--threads N] [--iters N] [--kernels auto|avx2|portable|reference]
                [--image IMAGE] [--no-winograd] [--json]

Times inference of one frame: one warm-up run, then N runs (default 5),
reporting the median, min and max milliseconds per frame and the median per
stage (preprocess, backbone, neck, encoder, two_stage, decoder, post, and
`sampling`: the deformable-attention sampling inside encoder and decoder).
--kernels avx2 runs the AVX2 kernels on an AVX-512 CPU (same results).
--threads N splits each frame over N threads (default and 0: one per core).
Without --image the frame is a synthetic 16-bit 640x512 thermal pattern.
--no-winograd loads the model without Winograd filters (every convolution
direct: less memory, slower 3x3 convolutions; see `gaze-detr info`).
--json prints one JSON object (keys median_ms, min_ms, max_ms, stages, ...).";

/// What `bench` was asked to do.
#[derive(Clone, Debug)]
pub struct BenchArgs {
    pub weights: Weights,
    pub threads: usize,
    pub iters: usize,
    pub kernels: KernelMode,
    pub image: Option<PathBuf>,
    pub json: bool,
    /// Load with Winograd filters (`--no-winograd`: false).
    pub winograd: bool,
}

/// Parse `--kernels`.
pub fn parse_kernels(v: Option<&str>) -> Result<KernelMode> {
    match v {
        None | Some("auto") => Ok(KernelMode::Auto),
        Some("portable") => Ok(KernelMode::Portable),
        Some("reference") => Ok(KernelMode::Reference),
        Some("avx2") => Ok(KernelMode::Avx2),
        Some(o) => Err(Error::usage(format!("--kernels: `{o}` is not auto, avx2, portable or reference"))),
    }
}

/// Stage times of one run (a stage may be entered several times).
#[derive(Default)]
struct Timer {
    open: RefCell<Vec<(Stage, Instant)>>,
    total: RefCell<BTreeMap<Stage, Duration>>,
}

impl StageTimer for Timer {
    fn begin(&self, stage: Stage) {
        self.open.borrow_mut().push((stage, Instant::now()));
    }
    fn end(&self, stage: Stage) {
        let mut open = self.open.borrow_mut();
        if let Some(pos) = open.iter().rposition(|(s, _)| *s == stage) {
            let (_, t0) = open.remove(pos);
            *self.total.borrow_mut().entry(stage).or_default() += t0.elapsed();
        }
    }
}

/// A deterministic 16-bit 640x512 "thermal" frame: a smooth background
/// with a few small warm blobs.
pub fn synthetic_frame() -> (usize, usize, Vec<u16>) {
    let (w, h) = (640usize, 512usize);
    let mut px = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
            let mut v = 20_000.0 + 6_000.0 * (fx * 3.1).sin() * (fy * 2.3).cos();
            for (cx, cy) in [(0.3f32, 0.4f32), (0.7, 0.25), (0.55, 0.7)] {
                let d2 = ((fx - cx) * w as f32).powi(2) + ((fy - cy) * h as f32).powi(2);
                v += 15_000.0 * (-d2 / 18.0).exp();
            }
            px.push(v.clamp(0.0, 65_535.0) as u16);
        }
    }
    (w, h, px)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Run the benchmark; prints the report on stdout.
pub fn bench(args: &BenchArgs) -> Result<Value> {
    let mut wf = WeightFile::open(&args.weights)?;
    let lm = wf.load_with(&engine_core::LoadOptions { winograd: args.winograd })?;
    let model = &lm.model;
    let pool = Pool::new(args.threads.max(1));
    let mut ws = Workspace::with_threads(model, pool.threads());
    let loaded = match &args.image {
        Some(p) => Some(FramePixels::load(p)?),
        None => None,
    };
    let synth = synthetic_frame();
    let frame: Frame<'_> = match &loaded {
        Some(fp) => fp.frame(),
        None => Frame { width: synth.0, height: synth.1, pixels: Pixels::Gray16(&synth.2) },
    };
    let iters = args.iters.max(1);
    let mut totals = Vec::with_capacity(iters);
    let mut stages: BTreeMap<Stage, Vec<f64>> = BTreeMap::new();
    for it in 0..=iters {
        let timer = Timer::default();
        let mut opts = host_options(if pool.threads() > 1 { Some(&pool) } else { None });
        opts.kernels = args.kernels;
        opts.timer = Some(&timer);
        let t0 = Instant::now();
        infer_with(model, &mut ws, &frame, &opts, None).map_err(|e| Error::failed(format!("inference failed: {e}")))?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if it == 0 {
            continue; // warm-up
        }
        totals.push(ms);
        for (s, d) in timer.total.borrow().iter() {
            stages.entry(*s).or_default().push(d.as_secs_f64() * 1e3);
        }
    }
    let min = totals.iter().copied().fold(f64::INFINITY, f64::min);
    let max = totals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let med = median(&mut totals.clone());
    let mut st = Map::new();
    for s in Stage::TOP.iter().chain([Stage::Sampling].iter()) {
        if let Some(v) = stages.get_mut(s) {
            st.insert(s.name().to_string(), f64_value(median(v)));
        }
    }
    let report = json!({
        "weights": args.weights.path.display().to_string(),
        "threads": pool.threads(),
        "kernels": kernels_name(args.kernels),
        "caches_bytes": crate::threads::host_cpu().caches(),
        "iters": iters,
        "frame": format!("{}x{}", frame.width, frame.height),
        "input": model.config().input_size,
        "median_ms": f64_value(med),
        "min_ms": f64_value(min),
        "max_ms": f64_value(max),
        "fps": f64_value(1e3 / med),
        "stages": Value::Object(st.clone()),
    });
    if args.json {
        crate::outln!("{report}");
    } else {
        let [l1, l2, l3] = crate::threads::host_cpu().caches().map(|b| b >> 10);
        crate::outln!(
            "{}: {} thread(s), {} kernels, {} iters, input {:?}, caches L1d {l1} KiB, L2 {l2} KiB, L3 {l3} KiB",
            args.weights.path.display(),
            pool.threads(),
            kernels_name(args.kernels),
            iters,
            model.config().input_size
        );
        crate::outln!("per frame: median {med:.1} ms, min {min:.1} ms, max {max:.1} ms ({:.2} frames/s)", 1e3 / med);
        for (k, v) in &st {
            let ms = v.as_f64().unwrap_or(f64::NAN);
            crate::outln!("  {k:<10} {ms:9.1} ms  {:5.1}%", 100.0 * ms / med);
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn medians_frames_and_kernel_names() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&mut []).is_nan());
        let (w, h, a) = synthetic_frame();
        assert_eq!((w, h, a.len()), (640, 512, 640 * 512));
        assert_eq!(a, synthetic_frame().2, "deterministic");
        assert_eq!(parse_kernels(None), Ok(KernelMode::Auto));
        assert_eq!(parse_kernels(Some("reference")), Ok(KernelMode::Reference));
        assert!(parse_kernels(Some("fast")).is_err());
    }

    #[test]
    fn timer_sums_nested_stages() {
        let t = Timer::default();
        t.begin(Stage::Encoder);
        t.begin(Stage::Sampling);
        t.end(Stage::Sampling);
        t.begin(Stage::Sampling);
        t.end(Stage::Sampling);
        t.end(Stage::Encoder);
        t.end(Stage::Decoder); // never begun: ignored
        let total = t.total.borrow();
        assert!(total.contains_key(&Stage::Encoder) && total.contains_key(&Stage::Sampling));
        assert!(!total.contains_key(&Stage::Decoder));
        assert!(total[&Stage::Sampling] <= total[&Stage::Encoder]);
    }
}
