//! Temporal priority (issue 19, `InferOptions::temporal`): off, and on with
//! inputs that change nothing, the forward pass is the spec's bit for bit;
//! an anchor cell shows up as the expected decoder query with the reference
//! box the spec's anchor construction gives (computed here from the
//! formula, not by the engine); a cell a peak already covers changes
//! nothing; the gate's rejection leaves the anchors; bad inputs are typed
//! errors.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: failures should stop with their message

use engine_core::{infer_with, InferError, InferOptions, Model, TemporalError, TemporalPriority, Workspace};
use golden_tests::engine_check::{convert_case, Collect, FramePixels};
use golden_tests::fixtures::{list_cases, Case, Suite};

fn model(name: &str) -> Model<'static> {
    let c = list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == name).unwrap();
    Model::from_plain_bytes(&convert_case(&c, &c.model_safetensors_path()).unwrap(), &Default::default()).unwrap()
}

fn frame() -> FramePixels {
    FramePixels::load(&Case::frame_png_path("thermal8", None).unwrap()).unwrap()
}

/// Every stage, the detections and the count of track anchors of one run.
struct Run {
    stages: Collect,
    dets: Vec<(f32, [f32; 4])>,
    priority_map: Vec<f32>,
    peaks: Vec<(u32, u32)>,
    accepted: bool,
    temporal_anchors: usize,
}

fn run(model: &Model, temporal: TemporalPriority<'_>) -> Run {
    let px = frame();
    let mut ws = Workspace::new(model);
    let mut stages = Collect::default();
    let opts = InferOptions { temporal, ..InferOptions::default() };
    let out = infer_with(model, &mut ws, &px.frame(), &opts, Some(&mut stages)).unwrap();
    Run {
        dets: out.detections.iter().map(|d| (d.score, d.bbox)).collect(),
        priority_map: out.priority_map.unwrap().to_vec(),
        peaks: out.peaks.iter().map(|p| (p.row, p.col)).collect(),
        accepted: out.gate.unwrap().accepted,
        temporal_anchors: out.temporal_anchors,
        stages,
    }
}

/// Every stage of `a` and `b` bit-identical (f32 compared by bits).
fn assert_same(a: &Run, b: &Run, what: &str) {
    use golden_tests::engine_check::Captured;
    assert_eq!(a.stages.stages.keys().collect::<Vec<_>>(), b.stages.stages.keys().collect::<Vec<_>>(), "{what}");
    for (name, x) in &a.stages.stages {
        match (x, &b.stages.stages[name]) {
            (Captured::F32(s, d), Captured::F32(t, e)) => {
                assert_eq!(s, t, "{what}: {name} shape");
                let same = d.iter().zip(e).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(same, "{what}: {name} differs");
            }
            (Captured::I64(s, d), Captured::I64(t, e)) => assert_eq!((s, d), (t, e), "{what}: {name}"),
            _ => panic!("{what}: {name} changed type"),
        }
    }
    let bits = |r: &Run| r.dets.iter().map(|(s, b)| (s.to_bits(), b.map(f32::to_bits))).collect::<Vec<_>>();
    assert_eq!(bits(a), bits(b), "{what}: detections");
    assert_eq!(a.temporal_anchors, b.temporal_anchors, "{what}");
}

/// Row `q` of layer 0 of `dec.references` ([layers + 1, N_q, 4], sigmoid
/// space) and N_q.
fn reference(r: &Run, q: usize) -> ([f32; 4], usize) {
    let (shape, d) = r.stages.f32("dec.references").unwrap();
    let nq = shape[1];
    (d[q * 4..q * 4 + 4].try_into().unwrap(), nq)
}

/// A grid cell off the diagonal (so that x and y differ) at Chebyshev
/// distance > radius + 1 from every peak.
fn far_cell(m: &Model, peaks: &[(u32, u32)]) -> [u32; 2] {
    let [hp, wp] = m.config().priority_grid;
    let r = m.config().paqi.radius as u32 + 1;
    for u in (0..hp as u32).rev() {
        for v in (0..wp as u32).rev() {
            if u != v && peaks.iter().all(|&(pu, pv)| pu.abs_diff(u).max(pv.abs_diff(v)) > r) {
                return [u, v];
            }
        }
    }
    panic!("no cell away from the peaks");
}

/// ln(x / (1 - x)) with the decoder's clamp (eps 1e-3), in f64: the spec's
/// inverse_sigmoid, written out here independently of the engine.
fn inverse_sigmoid(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    (x.max(1e-3) / (1.0 - x).max(1e-3)).ln()
}

#[test]
fn off_or_with_inputs_that_change_nothing_is_the_spec_path_bit_for_bit() {
    let m = model("tiny_m4");
    let off = run(&m, TemporalPriority::default());
    assert!(off.accepted, "tiny_m4 on thermal8 should pass the gate");
    assert_same(&off, &run(&m, TemporalPriority::default()), "off twice");
    // The temporal branch with a blend of alpha 0 (any previous map) and no
    // anchors: P' = 1 * P + 0 * P_prev = P exactly.
    let other: Vec<f32> = (0..off.priority_map.len()).map(|i| (i % 7) as f32 * 0.01).collect();
    assert_same(&off, &run(&m, TemporalPriority { anchors: &[], blend: Some((&other, 0.0)) }), "blend alpha 0");
    // Blending the map with itself (alpha 0.5): 0.5 p + 0.5 p = p.
    let pm = off.priority_map.clone();
    assert_same(&off, &run(&m, TemporalPriority { anchors: &[], blend: Some((&pm, 0.5)) }), "blend with itself");
    // An anchor at the top peak's cell is covered by that peak: nothing changes.
    let (u, v) = off.peaks[0];
    let covered = run(&m, TemporalPriority { anchors: &[[u, v]], blend: None });
    assert_same(&off, &covered, "anchor on the top peak");
    assert_eq!(covered.temporal_anchors, 0);
}

#[test]
fn an_anchor_cell_becomes_the_lowest_ranked_slot_with_the_spec_reference() {
    let m = model("tiny_m4");
    let cfg = m.config();
    let ([hp, wp], k, r, nd) = (cfg.priority_grid, cfg.paqi.k, cfg.paqi.r, cfg.num_queries);
    assert!(k >= 2, "the test needs a kept peak and a replaced one");
    let off = run(&m, TemporalPriority::default());
    let cell = far_cell(&m, &off.peaks);
    let on = run(&m, TemporalPriority { anchors: &[cell], blend: None });
    assert_eq!(on.temporal_anchors, 1);
    // Same query count: the anchor took slot K-1 within the K*R budget.
    let (_, nq) = reference(&on, 0);
    assert_eq!(nq, nd + k * r);
    // By the spec: centre ((v + 0.5) / Wp, (u + 0.5) / Hp), size prior r.
    let (x, y) = ((f64::from(cell[1]) + 0.5) / wp as f64, (f64::from(cell[0]) + 0.5) / hp as f64);
    let (_, unsig) = on.stages.f32("paqi.refpoints_unsig").unwrap();
    for rr in 0..r {
        let q = nd + (k - 1) * r + rr;
        let (b, _) = reference(&on, q);
        assert!(
            (f64::from(b[0]) - x).abs() < 1e-5 && (f64::from(b[1]) - y).abs() < 1e-5,
            "query {q}: {b:?} vs ({x}, {y})"
        );
        let a = (k - 1) * r + rr;
        assert!((f64::from(unsig[a * 4]) - inverse_sigmoid(x)).abs() < 1e-5, "{}", unsig[a * 4]);
        assert!((f64::from(unsig[a * 4 + 1]) - inverse_sigmoid(y)).abs() < 1e-5, "{}", unsig[a * 4 + 1]);
        // The slot's size prior is the one the frame's own peak K-1 had.
        let (b_off, _) = reference(&off, q);
        assert_eq!(b[2..], b_off[2..], "query {q}: size prior r = {rr}");
    }
    // The higher-ranked peaks' queries and every two-stage query are untouched.
    for q in 0..nd + (k - 1) * r {
        assert_eq!(reference(&on, q).0.map(f32::to_bits), reference(&off, q).0.map(f32::to_bits), "query {q}");
    }
    // More cells than slots: the rest are ignored, the budget holds.
    let many: Vec<[u32; 2]> = (0..hp as u32).map(|u| [u, (u * 7) % wp as u32]).collect();
    let full = run(&m, TemporalPriority { anchors: &many, blend: None });
    assert_eq!(reference(&full, 0).1, nd + k * r);
    assert!(full.temporal_anchors < k, "the frame's top peak keeps slot 0");
    assert_eq!(reference(&full, 0).0.map(f32::to_bits), reference(&off, 0).0.map(f32::to_bits));
    let top = nd;
    for rr in 0..r {
        assert_eq!(reference(&full, top + rr).0.map(f32::to_bits), reference(&off, top + rr).0.map(f32::to_bits));
    }
}

#[test]
fn anchors_are_injected_when_the_gate_rejects_the_frames_peaks() {
    let m = model("tiny_m4_reject");
    let (r, nd) = (m.config().paqi.r, m.config().num_queries);
    let [hp, wp] = m.config().priority_grid;
    let off = run(&m, TemporalPriority::default());
    assert!(!off.accepted);
    assert_eq!(reference(&off, 0).1, nd, "rejected: no PAQI queries");
    let cell = [1, 2];
    let on = run(&m, TemporalPriority { anchors: &[cell], blend: None });
    assert!(!on.accepted, "the gate still rejects the frame's own peaks");
    assert_eq!((on.temporal_anchors, reference(&on, 0).1), (1, nd + r));
    let (x, y) = (2.5 / wp as f64, 1.5 / hp as f64);
    for q in nd..nd + r {
        let (b, _) = reference(&on, q);
        assert!((f64::from(b[0]) - x).abs() < 1e-5 && (f64::from(b[1]) - y).abs() < 1e-5, "{b:?}");
    }
    // Two cells in one suppression window count once.
    let rad = m.config().paqi.radius as u32;
    let two = run(&m, TemporalPriority { anchors: &[cell, [1 + rad, 2 + rad]], blend: None });
    assert_eq!((two.temporal_anchors, reference(&two, 0).1), (1, nd + r));
}

#[test]
fn bad_temporal_inputs_are_typed_errors() {
    let m = model("tiny_m4");
    let [hp, wp] = m.config().priority_grid;
    let px = frame();
    let mut ws = Workspace::new(&m);
    let mut err = |t: TemporalPriority<'_>| {
        let opts = InferOptions { temporal: t, ..InferOptions::default() };
        match infer_with(&m, &mut ws, &px.frame(), &opts, None) {
            Err(InferError::Temporal(e)) => e,
            other => panic!("{t:?}: {other:?}"),
        }
    };
    let short = vec![0.0f32; hp * wp - 1];
    assert_eq!(
        err(TemporalPriority { anchors: &[], blend: Some((&short, 0.5)) }),
        TemporalError::MapLength { expected: hp * wp, got: hp * wp - 1 }
    );
    let mut nan = vec![0.0f32; hp * wp];
    nan[3] = f32::NAN;
    assert_eq!(err(TemporalPriority { anchors: &[], blend: Some((&nan, 0.5)) }), TemporalError::MapValue { index: 3 });
    let ok = vec![0.0f32; hp * wp];
    for a in [-0.1, 1.5, f32::NAN] {
        assert_eq!(err(TemporalPriority { anchors: &[], blend: Some((&ok, a)) }), TemporalError::Alpha);
    }
    let (rows, cols) = (hp, wp);
    assert_eq!(
        err(TemporalPriority { anchors: &[[0, 0], [hp as u32, 0]], blend: None }),
        TemporalError::AnchorOutsideGrid { index: 1, row: hp as u32, col: 0, rows, cols }
    );
    assert_eq!(
        err(TemporalPriority { anchors: &[[0, wp as u32]], blend: None }),
        TemporalError::AnchorOutsideGrid { index: 0, row: 0, col: wp as u32, rows, cols }
    );
    // A model without PAQI has nothing to feed.
    let m0 = model("tiny_m0");
    let mut ws0 = Workspace::new(&m0);
    let opts =
        InferOptions { temporal: TemporalPriority { anchors: &[[0, 0]], blend: None }, ..InferOptions::default() };
    let e = infer_with(&m0, &mut ws0, &px.frame(), &opts, None).err();
    assert_eq!(e, Some(InferError::Temporal(TemporalError::NoPaqi)));
    // And the workspace still works afterwards.
    assert!(infer_with(&m, &mut ws, &px.frame(), &InferOptions::default(), None).is_ok());
}

#[test]
fn priority_cell_maps_frame_pixels_to_grid_cells() {
    let m = model("tiny_m4");
    let [hp, wp] = m.config().priority_grid;
    let (w, h) = (640.0f32, 512.0f32);
    // By hand: u = floor(y / h * Hp), v = floor(x / w * Wp).
    assert_eq!(m.priority_cell(0.0, 0.0, w, h), Some([0, 0]));
    let (x, y) = (639.9, 511.9);
    assert_eq!(m.priority_cell(x, y, w, h), Some([hp as u32 - 1, wp as u32 - 1]));
    let (x, y) = (w * 0.26, h * 0.74);
    let want = [(0.74 * hp as f64).floor() as u32, (0.26 * wp as f64).floor() as u32];
    assert_eq!(m.priority_cell(x, y, w, h), Some(want));
    for (x, y) in [(-0.1, 5.0), (5.0, 512.0), (f32::NAN, 1.0), (640.0, 1.0)] {
        assert_eq!(m.priority_cell(x, y, w, h), None, "({x}, {y})");
    }
    assert_eq!(m.priority_cell(1.0, 1.0, 0.0, h), None);
}
