//! Runs the engine on a fixture case and compares every stage with the
//! reference under the spec's tolerance policy (section 7).
//!
//! Two runs: the engine's own run checks the discrete choices against the
//! reference margins (two-stage top-K set and rank order, PAQI gate and
//! peaks); a second run with the reference's top-K ranking forced (query i
//! is paired with `tgt_embed[i]`, so near-tied scores that rank differently
//! make decoder outputs incomparable) compares every stage tensor. When the
//! engine's ranking already equals the reference's, one run does both.

use std::collections::BTreeMap;
use std::path::Path;

use engine_core::{infer_with, CpuFeatures, Frame, InferOptions, KernelMode, Model, Pixels, StageSink, Workspace};

use crate::compare::{compare_exact_i64, compare_ranked, compare_stage, compare_topk_sets, match_rows_by_key};
use crate::fixtures::{Case, Expected, Tolerances};
use crate::{Error, Result};

/// A stage tensor captured from the engine.
#[derive(Debug, Clone)]
pub enum Captured {
    F32(Vec<usize>, Vec<f32>),
    I64(Vec<usize>, Vec<i64>),
}

/// Collects every stage the engine reports.
#[derive(Debug, Default)]
pub struct Collect {
    pub stages: BTreeMap<String, Captured>,
}

impl StageSink for Collect {
    fn f32(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        self.stages.insert(name.to_string(), Captured::F32(shape.to_vec(), data.to_vec()));
    }
    fn i64(&mut self, name: &str, shape: &[usize], data: &[i64]) {
        self.stages.insert(name.to_string(), Captured::I64(shape.to_vec(), data.to_vec()));
    }
}

impl Collect {
    /// An f32 stage.
    pub fn f32(&self, name: &str) -> Result<(&[usize], &[f32])> {
        match self.stages.get(name) {
            Some(Captured::F32(s, d)) => Ok((s, d)),
            _ => Err(Error::invalid(format!("engine did not report f32 stage `{name}`"))),
        }
    }
    /// An i64 stage.
    pub fn i64(&self, name: &str) -> Result<(&[usize], &[i64])> {
        match self.stages.get(name) {
            Some(Captured::I64(s, d)) => Ok((s, d)),
            _ => Err(Error::invalid(format!("engine did not report i64 stage `{name}`"))),
        }
    }
}

/// Decoded frame pixels.
#[derive(Debug)]
pub enum FramePixels {
    Gray8(u32, u32, Vec<u8>),
    Rgb8(u32, u32, Vec<u8>),
    Gray16(u32, u32, Vec<u16>),
}

impl FramePixels {
    /// Load a PNG (8-bit gray / RGB, 16-bit gray).
    pub fn load(path: &Path) -> Result<Self> {
        let img = image::open(path).map_err(|e| Error::invalid(format!("{}: {e}", path.display())))?;
        let (w, h) = (img.width(), img.height());
        Ok(match img {
            image::DynamicImage::ImageLuma8(b) => Self::Gray8(w, h, b.into_raw()),
            image::DynamicImage::ImageLuma16(b) => Self::Gray16(w, h, b.into_raw()),
            image::DynamicImage::ImageRgb8(b) => Self::Rgb8(w, h, b.into_raw()),
            other => Self::Rgb8(w, h, other.to_rgb8().into_raw()),
        })
    }

    /// Borrow as an engine frame.
    pub fn frame(&self) -> Frame<'_> {
        match self {
            Self::Gray8(w, h, p) => Frame { width: *w as usize, height: *h as usize, pixels: Pixels::Gray8(p) },
            Self::Rgb8(w, h, p) => Frame { width: *w as usize, height: *h as usize, pixels: Pixels::Rgb8(p) },
            Self::Gray16(w, h, p) => Frame { width: *w as usize, height: *h as usize, pixels: Pixels::Gray16(p) },
        }
    }
}

/// The outcome of checking one (case, frame).
#[derive(Debug, Default)]
pub struct CheckOutcome {
    /// One line per comparison (PASS/FAIL ...).
    pub lines: Vec<String>,
    /// The failing lines.
    pub failures: Vec<String>,
    /// Whether the forced-ranking run was needed.
    pub forced: bool,
}

impl CheckOutcome {
    fn push(&mut self, passed: bool, line: String) {
        if !passed {
            self.failures.push(line.clone());
        }
        self.lines.push(line);
    }
}

/// The kernels the checks run: the fastest this CPU has (as
/// `engine_std::threads::host_cpu` detects it), or
/// `GAZE_KERNELS=portable|reference|avx2|auto` to pick one (an unknown name
/// means `auto`).
pub fn host_kernels() -> (KernelMode, CpuFeatures) {
    let mode =
        engine_std::bench::parse_kernels(std::env::var("GAZE_KERNELS").ok().as_deref()).unwrap_or(KernelMode::Auto);
    (mode, engine_std::threads::host_cpu())
}

/// Run the engine with the host's kernels (see [`host_kernels`]), every
/// stage collected; `forced`: the two-stage ranking to use.
pub fn run(model: &Model, ws: &mut Workspace, frame: &Frame<'_>, forced: Option<&[u32]>) -> Result<Collect> {
    let mut sink = Collect::default();
    let (kernels, cpu) = host_kernels();
    let opts = InferOptions { kernels, cpu, ..InferOptions::default() };
    let out = match forced {
        Some(r) => engine_core::infer_ranked(model, ws, frame, &opts, Some(&mut sink), r),
        None => infer_with(model, ws, frame, &opts, Some(&mut sink)),
    };
    out.map_err(|e| Error::invalid(format!("inference failed: {e}")))?;
    Ok(sink)
}

/// Compare the engine with the fixture `case` on `frame` ("thermal8", ...).
pub fn check_case(model: &Model, ws: &mut Workspace, case: &Case, frame_name: &str) -> Result<CheckOutcome> {
    let expected = Expected::load(&case.expected_path(frame_name))?;
    let tol = Tolerances::load(&case.tolerances_path(frame_name))?;
    let png = Case::frame_png_path(frame_name, Some(&tol))?;
    let pixels = FramePixels::load(&png)?;
    let frame = pixels.frame();
    let mut out = CheckOutcome::default();

    // Run 1: the engine's own discrete choices.
    let natural = run(model, ws, &frame, None)?;
    let (_, exp_idx) = expected.i64("enc.topk_indices")?;
    let (_, exp_scores) = expected.f32("enc.topk_scores")?;
    let (_, act_idx) = natural.i64("enc.topk_indices")?;
    let score_tol = tol.stage("enc.topk_scores")?;
    let max_score = exp_scores.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    let tol_scores = score_tol.atol + score_tol.rtol * max_score;
    let margin = tol.margin("enc.topk_boundary").unwrap_or(f64::INFINITY);
    let r = compare_topk_sets("enc.topk_indices", act_idx, exp_idx, exp_scores, margin, tol_scores);
    out.push(r.passed, r.to_string());
    let rr = compare_ranked("enc.topk_indices", act_idx, exp_idx, exp_scores, tol_scores, margin <= tol_scores);
    out.push(rr.passed, rr.to_string());
    if let Some(t) = expected.get("paqi.accepted") {
        let _ = t;
        let (_, e) = expected.i64("paqi.accepted")?;
        let (_, a) = natural.i64("paqi.accepted")?;
        let r = compare_exact_i64("paqi.accepted", a, e, &[]);
        out.push(r.passed, r.to_string());
        // Peak cells must be the same (their coordinates are exact f32).
        let (shape, ep) = expected.f32("paqi.peaks")?;
        let (_, ap) = natural.f32("paqi.peaks")?;
        let same_cells =
            ep.len() == ap.len() && ep.chunks(3).zip(ap.chunks(3)).all(|(e, a)| e[0] == a[0] && e[1] == a[1]);
        let m = tol.margin("paqi.peak_relative_margin_min").unwrap_or(f64::INFINITY);
        out.push(
            same_cells,
            format!(
                "{} paqi.peaks cells {shape:?} (relative peak margin {m:e})",
                if same_cells { "PASS" } else { "FAIL" }
            ),
        );
    }

    // Run 2 (if needed): the reference ranking forced, then every stage.
    let forced_idx: Vec<u32> = exp_idx.iter().map(|&i| i as u32).collect();
    let full = if act_idx == exp_idx {
        natural
    } else {
        out.forced = true;
        run(model, ws, &frame, Some(&forced_idx))?
    };
    for (name, t) in &expected.tensors {
        if tol.omitted.iter().any(|o| o == name) {
            continue;
        }
        match name.as_str() {
            "post.scores" | "post.boxes" | "post.labels" | "post.query_index" | "enc.topk_indices"
            | "paqi.accepted" => continue,
            _ => {}
        }
        if t.data.dtype_name() == "I64" {
            let (_, e) = expected.i64(name)?;
            let (_, a) = full.i64(name)?;
            let r = compare_exact_i64(name, a, e, &t.shape);
            out.push(r.passed, r.to_string());
            continue;
        }
        let (shape, e) = expected.f32(name)?;
        let (ashape, a) = full.f32(name)?;
        if ashape != shape {
            out.push(false, format!("FAIL {name}: engine shape {ashape:?} vs expected {shape:?}"));
            continue;
        }
        let r = compare_stage(name, a, e, shape, &tol.stage(name)?);
        out.push(r.passed, r.to_string());
    }

    // Detections: pair by (query, label); with the ranking forced, query rows agree.
    let (_, eq) = expected.i64("post.query_index")?;
    let (_, el) = expected.i64("post.labels")?;
    let (_, aq) = full.i64("post.query_index")?;
    let (_, al) = full.i64("post.labels")?;
    let classes = full.f32("pred_logits")?.0.get(1).copied().unwrap_or(1) as i64;
    let ek: Vec<i64> = eq.iter().zip(el).map(|(q, l)| q * classes + l).collect();
    let ak: Vec<i64> = aq.iter().zip(al).map(|(q, l)| q * classes + l).collect();
    let post_margin = tol.margin("post.topk_boundary").unwrap_or(f64::INFINITY);
    let ps_tol = tol.stage("post.scores")?;
    let m = match_rows_by_key(&ak, &ek)?;
    let (ei, ai) = m.pairs();
    let unmatched = m.unmatched_expected();
    let set_ok = unmatched == 0 || post_margin <= ps_tol.atol + ps_tol.rtol;
    out.push(
        set_ok,
        format!(
            "{} post detections: {} of {} matched by (query, label); boundary margin {post_margin:e}",
            if set_ok { "PASS" } else { "FAIL" },
            ai.len(),
            ek.len()
        ),
    );
    let (_, es) = expected.f32("post.scores")?;
    let (_, asc) = full.f32("post.scores")?;
    let (_, eb) = expected.f32("post.boxes")?;
    let (_, ab) = full.f32("post.boxes")?;
    let pick = |v: &[f32], idx: &[usize], w: usize| -> Vec<f32> {
        idx.iter().flat_map(|&i| v[i * w..(i + 1) * w].to_vec()).collect()
    };
    let n = ai.len();
    let r = compare_stage("post.scores (matched)", &pick(asc, &ai, 1), &pick(es, &ei, 1), &[n], &ps_tol);
    out.push(r.passed, r.to_string());
    let r =
        compare_stage("post.boxes (matched)", &pick(ab, &ai, 4), &pick(eb, &ei, 4), &[n, 4], &tol.stage("post.boxes")?);
    out.push(r.passed, r.to_string());
    Ok(out)
}

/// Convert a fixture checkpoint with the project's converter, taking the
/// non-derivable settings (input size, heads, num_select, grid) from the
/// case's config.json.
pub fn convert_case(case: &Case, source: &Path) -> Result<Vec<u8>> {
    convert_case_as(case, source, engine_core::format::WeightDtype::F32)
}

/// Regenerate a full-size case's source state dict from its weight
/// manifest (bit-exact, see `weightgen`) and write it to `path` as
/// safetensors, ready for [`convert_case`] / [`convert_case_as`].
pub fn write_full_source(case: &Case, path: &Path) -> Result<()> {
    let tensors = crate::weightgen::Manifest::load(&case.manifest_path())?.generate()?;
    let sd = crate::weightgen::to_safetensors_bytes(&tensors, None)?;
    drop(tensors);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::invalid(format!("{}: {e}", dir.display())))?;
    }
    std::fs::write(path, &sd).map_err(|e| Error::invalid(format!("{}: {e}", path.display())))
}

/// [`convert_case`] writing weights of `dtype`.
pub fn convert_case_as(case: &Case, source: &Path, dtype: engine_core::format::WeightDtype) -> Result<Vec<u8>> {
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(case.config_path()).map_err(|e| Error::invalid(format!("config: {e}")))?,
    )
    .map_err(|e| Error::invalid(format!("config: {e}")))?;
    let num = |k: &str| cfg.get(k).and_then(serde_json::Value::as_u64).map(|v| v as usize);
    let pair = |k: &str| -> Option<[usize; 2]> {
        let a = cfg.get(k)?.as_array()?;
        Some([a.first()?.as_u64()? as usize, a.get(1)?.as_u64()? as usize])
    };
    let mut opts = converters::ConvertOptions { dtype, ..converters::ConvertOptions::default() };
    if let Some(v) = pair("input_size") {
        opts.input_size = v;
    }
    if let Some(v) = pair("priority_grid") {
        opts.priority_grid = v;
    }
    opts.num_select = num("num_select").unwrap_or(opts.num_select);
    opts.nheads = num("nheads");
    opts.paqi_radius = num("paqi_radius").unwrap_or(opts.paqi_radius);
    let bytes = std::fs::read(source).map_err(|e| Error::invalid(format!("{}: {e}", source.display())))?;
    let kind = if source.extension().is_some_and(|e| e == "pth") {
        converters::InputKind::Pth
    } else {
        converters::InputKind::Safetensors
    };
    let out = converters::convert(&bytes, kind, &opts)
        .map_err(|e| Error::invalid(format!("convert {}: {e}", source.display())))?;
    Ok(out.bytes)
}
