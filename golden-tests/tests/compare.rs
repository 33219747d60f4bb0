//! The comparison helpers must fail on perturbed data and pass within
//! tolerance; the fixture loaders must reject malformed files.

// Tests: a failed unwrap / panic is a failed test, with its message.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::HashMap;

use golden_tests::compare::{
    box_iou_xyxy, compare_close, compare_exact_i64, compare_ranked, compare_topk_sets, decoder_query_keys,
    detection_keys, match_detections, match_rows_by_key, select_along_axis, unravel_index, Detections,
};
use golden_tests::fixtures::Modules;
use golden_tests::fixtures::{CaseConfig, Expected, TensorData, Tolerances};
use golden_tests::stages::{check_stages, stage_names, StageDtype};
use safetensors::tensor::{Dtype, TensorView};

fn ramp(n: usize) -> Vec<f32> {
    (0..n).map(|i| (i as f32 - 7.0) * 0.37).collect()
}

#[test]
fn identical_tensors_pass() {
    let b = ramp(24);
    let r = compare_close("t", &b, &b, &[2, 3, 4], 0.0, 0.0);
    assert!(r.passed, "{r}");
    assert_eq!(r.violations, 0);
    assert_eq!(r.max_abs_err, 0.0);
}

#[test]
fn one_element_beyond_tolerance_fails_within_passes() {
    let b = ramp(24);
    let (atol, rtol) = (1e-5, 1e-3);
    let k = 17; // multi-index [1, 1, 1] in [2, 3, 4]
    let bound = atol + rtol * f64::from(b[k].abs());

    let mut within = b.clone();
    within[k] += (0.5 * bound) as f32;
    let r = compare_close("t", &within, &b, &[2, 3, 4], atol, rtol);
    assert!(r.passed, "{r}");
    assert_eq!(r.worst_index, Some(k));

    let mut beyond = b.clone();
    beyond[k] += (2.0 * bound) as f32;
    let r = compare_close("t", &beyond, &b, &[2, 3, 4], atol, rtol);
    assert!(!r.passed, "{r}");
    assert_eq!(r.violations, 1);
    assert_eq!(r.worst_index, Some(k));
    assert_eq!(r.worst_multi_index, [1, 1, 1]);
    assert!(r.max_abs_err > bound);
    // The line names the tensor, the verdict and the worst element.
    let line = r.to_string();
    assert!(line.starts_with("FAIL t [2, 3, 4]"), "{line}");
    assert!(line.contains("[1, 1, 1]"), "{line}");
    assert!(!line.contains('\n'));
}

#[test]
fn rtol_scales_with_the_expected_magnitude() {
    let b = [1000.0f32, 0.001];
    // 0.05 off on 1000 is within rtol 1e-4 (bound 0.1) ...
    assert!(compare_close("t", &[1000.05, 0.001], &b, &[2], 0.0, 1e-4).passed);
    // ... but the same absolute error on 0.001 is not.
    assert!(!compare_close("t", &[1000.0, 0.051], &b, &[2], 0.0, 1e-4).passed);
}

#[test]
fn non_finite_values_must_match_exactly() {
    let shape = [3];
    let b = [1.0f32, f32::NAN, f32::INFINITY];
    assert!(compare_close("t", &b, &b, &shape, 0.0, 0.0).passed);
    // NaN vs a number fails, whatever the tolerance.
    assert!(!compare_close("t", &[f32::NAN, f32::NAN, f32::INFINITY], &b, &shape, 1e9, 1e9).passed);
    assert!(!compare_close("t", &[1.0, 0.0, f32::INFINITY], &b, &shape, 1e9, 1e9).passed);
    // +inf vs -inf and inf vs a number fail.
    assert!(!compare_close("t", &[1.0, f32::NAN, f32::NEG_INFINITY], &b, &shape, 1e9, 1e9).passed);
    assert!(!compare_close("t", &[1.0, f32::NAN, f32::MAX], &b, &shape, 1e9, 1e9).passed);
}

#[test]
fn length_or_shape_mismatch_fails() {
    let r = compare_close("t", &[1.0, 2.0], &[1.0, 2.0, 3.0], &[3], 1.0, 1.0);
    assert!(!r.passed && r.mismatch.is_some(), "{r}");
    let r = compare_close("t", &[1.0, 2.0], &[1.0, 2.0], &[3], 1.0, 1.0);
    assert!(!r.passed && r.mismatch.is_some(), "{r}");
    // 0-d scalars and empty tensors compare fine.
    assert!(compare_close("s", &[1.0], &[1.0], &[], 0.0, 0.0).passed);
    assert!(compare_close("e", &[], &[], &[0, 4], 0.0, 0.0).passed);
}

#[test]
fn exact_i64() {
    let b = [3i64, 1, 4, 1, 5, 9];
    assert!(compare_exact_i64("i", &b, &b, &[2, 3]).passed);
    let r = compare_exact_i64("i", &[3, 1, 4, 1, 5, 8], &b, &[2, 3]);
    assert!(!r.passed);
    assert_eq!(r.violations, 1);
    assert_eq!(r.worst_multi_index, [1, 2]);
    // Differences that f64 cannot see are still caught.
    let big = [i64::MAX];
    assert!(!compare_exact_i64("i", &[i64::MAX - 1], &big, &[1]).passed);
}

#[test]
fn unravel() {
    assert_eq!(unravel_index(0, &[]), Vec::<usize>::new());
    assert_eq!(unravel_index(23, &[2, 3, 4]), [1, 2, 3]);
    assert_eq!(unravel_index(5, &[6]), [5]);
}

#[test]
fn topk_sets() {
    let expected = [10i64, 20, 30, 40];
    let scores = [5.0f32, 4.0, 3.0, 2.0];
    // Same set, other order: passes either way.
    let r = compare_topk_sets("k", &[20, 10, 40, 30], &expected, &scores, 0.5, 1e-3);
    assert!(r.passed && r.whole_set_required, "{r}");
    // Wrong set, large margin: fails, and says the margin it relied on.
    let r = compare_topk_sets("k", &[10, 20, 30, 99], &expected, &scores, 0.5, 1e-3);
    assert!(!r.passed, "{r}");
    assert_eq!(r.missing_required, [40]);
    assert_eq!(r.unexpected, [99]);
    assert!(r.to_string().contains("margin=5e-1"), "{r}");
    // Same wrong set, margin below tol: the last one is near the boundary.
    let r = compare_topk_sets("k", &[10, 20, 30, 99], &expected, &scores, 1e-4, 1e-3);
    assert!(r.passed && !r.whole_set_required, "{r}");
    assert_eq!(r.near_boundary, 1);
    // ... but swapping a well-separated member still fails.
    let r = compare_topk_sets("k", &[99, 20, 30, 40], &expected, &scores, 1e-4, 1e-3);
    assert!(!r.passed, "{r}");
    assert_eq!(r.missing_required, [10]);
    // Size mismatch and duplicates fail.
    assert!(!compare_topk_sets("k", &[10, 20, 30], &expected, &scores, 1.0, 0.0).passed);
    assert!(!compare_topk_sets("k", &[10, 10, 30, 40], &expected, &scores, 1.0, 0.0).passed);
}

#[test]
fn ranked_order() {
    let expected = [1i64, 2, 3, 4, 5];
    // 2 and 3 are tied within tol; the rest are separated.
    let scores = [0.9f32, 0.8, 0.80001, 0.5, 0.1];
    let r = compare_ranked("post", &[1, 3, 2, 4, 5], &expected, &scores, 1e-3, false);
    assert!(r.passed, "{r}");
    assert_eq!(r.groups, 4);
    let r = compare_ranked("post", &[2, 1, 3, 4, 5], &expected, &scores, 1e-3, false);
    assert!(!r.passed, "{r}");
    assert_eq!(r.first_bad_position, Some(0));
    // A different last element fails unless the last group is the boundary.
    assert!(!compare_ranked("post", &[1, 2, 3, 4, 6], &expected, &scores, 1e-3, false).passed);
    assert!(compare_ranked("post", &[1, 2, 3, 4, 6], &expected, &scores, 1e-3, true).passed);
}

#[test]
fn permuted_rows_match_after_matching_by_key() {
    // Expected: 3 queries x 2 values, keyed by token index.
    let keys_e = [7i64, 3, 5];
    let rows_e = [7.0f32, 7.5, 3.0, 3.5, 5.0, 5.5];
    // Actual: same queries in another order.
    let keys_a = [5i64, 7, 3];
    let rows_a = [5.0f32, 5.5, 7.0, 7.5, 3.0, 3.5];
    assert!(!compare_close("q", &rows_a, &rows_e, &[3, 2], 1e-6, 0.0).passed);

    let m = match_rows_by_key(&keys_a, &keys_e).unwrap();
    let perm = m.permutation().unwrap();
    assert_eq!(perm, [1, 2, 0]);
    let (aligned, shape) = select_along_axis(&rows_a, &[3, 2], 0, &perm).unwrap();
    assert_eq!(shape, [3, 2]);
    assert!(compare_close("q", &aligned, &rows_e, &shape, 1e-6, 0.0).passed);

    // The query axis need not be the first: [layers=2, N_q=3, C=1].
    let hs_e = [7.0f32, 3.0, 5.0, 17.0, 13.0, 15.0];
    let hs_a = [5.0f32, 7.0, 3.0, 15.0, 17.0, 13.0];
    let (aligned, shape) = select_along_axis(&hs_a, &[2, 3, 1], 1, &perm).unwrap();
    assert!(compare_close("dec.hs", &aligned, &hs_e, &shape, 0.0, 0.0).passed);

    // A swapped-in query leaves both sides with an unmatched row.
    let m = match_rows_by_key(&[5, 7, 9], &keys_e).unwrap();
    assert!(m.permutation().is_none());
    assert_eq!(m.unmatched_expected(), 1);
    assert_eq!(m.unmatched_actual, [2]);
    let (e_rows, a_rows) = m.pairs();
    assert_eq!(e_rows, [0, 2]);
    assert_eq!(a_rows, [1, 0]);

    // Duplicate keys are an error.
    assert!(match_rows_by_key(&[1, 1], &[1, 2]).is_err());
    // PAQI queries appended after the two-stage ones get negative keys.
    assert_eq!(decoder_query_keys(&[7, 3], 2), [7, 3, -1, -2]);

    // Detections keyed by (query token, label), 2 classes: the actual run
    // ordered its two-stage queries differently.
    let keys_e = decoder_query_keys(&[7, 3], 2); // query 0 = token 7, ...
    let keys_a = decoder_query_keys(&[3, 7], 2);
    let det_e = detection_keys(&[0, 2, 1], &[1, 0, 1], &keys_e, 2).unwrap();
    let det_a = detection_keys(&[1, 0, 2], &[1, 1, 0], &keys_a, 2).unwrap();
    assert_eq!(det_e, [15, -2, 7]);
    let m = match_rows_by_key(&det_a, &det_e).unwrap();
    assert_eq!(m.permutation().unwrap(), [0, 2, 1]);
    assert!(detection_keys(&[4], &[0], &keys_e, 2).is_err());
    assert!(detection_keys(&[0], &[2], &keys_e, 2).is_err());
}

#[test]
fn select_along_axis_rejects_bad_input() {
    assert!(select_along_axis(&[1.0f32; 6], &[3, 2], 2, &[0]).is_err());
    assert!(select_along_axis(&[1.0f32; 5], &[3, 2], 0, &[0]).is_err());
    assert!(select_along_axis(&[1.0f32; 6], &[3, 2], 0, &[3]).is_err());
}

#[test]
fn detections_match_by_label_and_box() {
    assert!((box_iou_xyxy([0.0, 0.0, 2.0, 2.0], [1.0, 0.0, 3.0, 2.0]) - 1.0 / 3.0).abs() < 1e-12);
    assert_eq!(box_iou_xyxy([0.0, 0.0, 1.0, 1.0], [2.0, 2.0, 3.0, 3.0]), 0.0);

    let expected = Detections {
        scores: &[0.9, 0.8, 0.7],
        labels: &[1, 2, 1],
        boxes: &[0.0, 0.0, 10.0, 10.0, 20.0, 20.0, 30.0, 30.0, 50.0, 50.0, 60.0, 60.0],
    };
    // Same detections, rows 1 and 2 swapped (tied scores), boxes jittered.
    let actual = Detections {
        scores: &[0.9, 0.7, 0.8005],
        labels: &[1, 1, 2],
        boxes: &[0.0, 0.0, 10.0, 10.1, 50.0, 50.0, 60.0, 60.0, 20.0, 20.0, 30.0, 30.0],
    };
    let m = match_detections(actual, expected, 0.95).unwrap();
    assert!(m.unmatched_expected.is_empty() && m.unmatched_actual.is_empty(), "{m}");
    assert_eq!(m.pairs.iter().map(|p| p.actual).collect::<Vec<_>>(), [0, 2, 1]);
    assert!(m.min_iou() > 0.98);
    assert!(m.max_score_diff() < 0.001);

    // A wrong label is not matched.
    let wrong = Detections { labels: &[1, 1, 3], ..actual };
    let m = match_detections(wrong, expected, 0.95).unwrap();
    assert_eq!(m.unmatched_expected, [1]);
    assert_eq!(m.unmatched_actual, [2]);
    // Inconsistent lengths are an error.
    let broken = Detections { boxes: &[0.0; 8], ..actual };
    assert!(match_detections(broken, expected, 0.5).is_err());
}

/// A small safetensors file with an F32, an I64 scalar and an empty tensor.
fn sample_safetensors() -> Vec<u8> {
    let f: Vec<u8> = [1.5f32, -2.0, 3.25, 0.0, 4.0, 5.0].iter().flat_map(|x| x.to_le_bytes()).collect();
    let i = 1i64.to_le_bytes();
    let views = vec![
        ("enc.refpoints_unsig", TensorView::new(Dtype::F32, vec![2, 3], &f).unwrap()),
        ("paqi.accepted", TensorView::new(Dtype::I64, vec![], &i).unwrap()),
        ("paqi.refpoints_unsig", TensorView::new(Dtype::F32, vec![0, 4], &[]).unwrap()),
    ];
    let meta: HashMap<String, String> = [("frame".to_string(), "f0".to_string())].into();
    safetensors::tensor::serialize(views, Some(meta)).unwrap()
}

#[test]
fn expected_loader_reads_f32_i64_scalars_and_empty() {
    let e = Expected::from_bytes(&sample_safetensors(), "sample").unwrap();
    let (shape, d) = e.f32("enc.refpoints_unsig").unwrap();
    assert_eq!(shape, [2, 3]);
    assert_eq!(d, [1.5, -2.0, 3.25, 0.0, 4.0, 5.0]);
    let (shape, d) = e.i64("paqi.accepted").unwrap();
    assert!(shape.is_empty());
    assert_eq!(d, [1]);
    let t = e.get("paqi.refpoints_unsig").unwrap();
    assert_eq!(t.shape, [0, 4]);
    assert_eq!(t.data, TensorData::F32(vec![]));
    assert_eq!(e.metadata.get("frame").map(String::as_str), Some("f0"));
    // Wrong-dtype and missing accessors are errors.
    assert!(e.i64("enc.refpoints_unsig").is_err());
    assert!(e.f32("nope").is_err());
}

#[test]
fn expected_loader_rejects_truncated_files() {
    let bytes = sample_safetensors();
    for cut in [0, 4, 8, 20, bytes.len() - 1] {
        let err = Expected::from_bytes(&bytes[..cut], "truncated");
        assert!(err.is_err(), "accepted a file cut to {cut} of {} bytes", bytes.len());
    }
    // Trailing garbage is rejected too.
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(Expected::from_bytes(&longer, "padded").is_err());
}

#[test]
fn expected_loader_rejects_unknown_dtypes() {
    let h = [0u8; 4];
    let views = vec![("x", TensorView::new(Dtype::F16, vec![2], &h).unwrap())];
    let bytes = safetensors::tensor::serialize(views, None).unwrap();
    let err = Expected::from_bytes(&bytes, "f16 file").unwrap_err().to_string();
    assert!(err.contains("F16"), "{err}");
}

#[test]
fn tolerances_parse_and_reject() {
    let doc = r#"{"stages": {"memory": {"atol": 1e-5, "rtol": 1e-4, "f64_max_abs": 2e-6, "f64_max_rel": 3e-5},
                             "input": {"atol": 0, "rtol": 0}},
                  "margins": {"enc.topk_boundary": 0.0123, "post.topk_boundary": 0.5}}"#;
    let t = Tolerances::from_json(doc, "tol").unwrap();
    let m = t.stage("memory").unwrap();
    assert_eq!((m.atol, m.rtol, m.f64_max_abs), (1e-5, 1e-4, Some(2e-6)));
    assert_eq!(t.stage("input").unwrap().f64_max_rel, None);
    assert_eq!(t.margin("enc.topk_boundary").unwrap(), 0.0123);
    assert!(t.stage("dec.hs").is_err());
    assert!(t.margin("nope").is_err());
    // Missing atol, negative tolerance, a non-number margin, no stages.
    for bad in [
        r#"{"stages": {"memory": {"rtol": 1e-4}}}"#,
        r#"{"stages": {"memory": {"atol": -1, "rtol": 1e-4}}}"#,
        r#"{"stages": {}, "margins": {"x": "big"}}"#,
        r#"{"margins": {}}"#,
        // Python's json.dump writes Infinity, which is not JSON.
        r#"{"stages": {}, "margins": {"x": Infinity}}"#,
    ] {
        assert!(Tolerances::from_json(bad, "bad").is_err(), "{bad}");
    }
}

#[test]
fn config_modules() {
    let c = CaseConfig::from_json(
        r#"{"modules": {"priority_head": true, "rpfm": false, "paqi": true}, "d_model": 64}"#,
        "cfg",
    )
    .unwrap();
    assert!(c.modules.priority_head && !c.modules.rpfm && c.modules.paqi);
    assert_eq!(c.raw["d_model"], 64);
    assert!(CaseConfig::from_json(r#"{"modules": {"priority_head": true}}"#, "cfg").is_err());
    assert!(CaseConfig::from_json(r#"{}"#, "cfg").is_err());
    let m = Modules::from_weight_names(["priority_head.0.weight", "rpfm.gamma", "x"]);
    assert_eq!(m, Modules { priority_head: true, rpfm: true, paqi: false });
}

/// A synthetic, consistent stage set (2 levels, C=4, classes=3, N_d=2,
/// PAQI accepted with K=1, R=2, 2 layers, 2 detections).
fn synthetic_stages(modules: Modules) -> Expected {
    let mut e = Expected::default();
    let mut put = |name: &str, shape: Vec<usize>, dtype: StageDtype| {
        let n: usize = shape.iter().product();
        let data = match dtype {
            StageDtype::F32 => TensorData::F32(vec![0.25; n]),
            StageDtype::I64 => TensorData::I64(vec![0; n]),
        };
        e.tensors.insert(name.to_string(), golden_tests::fixtures::Tensor { shape, data });
    };
    let (c, s, classes, n_d, n_extra, layers) = (4, 4 * 4 + 2 * 2, 3, 2, 2, 2);
    let n_q = n_d + if modules.paqi { n_extra } else { 0 };
    for (name, dtype) in stage_names(modules, 2) {
        let shape = match name.as_str() {
            "input" => vec![3, 32, 32],
            "backbone.layer2" => vec![8, 4, 4],
            "backbone.layer3" => vec![16, 2, 2],
            "backbone.layer4" => vec![32, 1, 1],
            "srcs.0" | "rpfm.0" => vec![c, 4, 4],
            "srcs.1" | "rpfm.1" => vec![c, 2, 2],
            "priority.logits" | "priority.map" => vec![2, 2],
            "memory" => vec![s, c],
            "enc.output_proposals" | "enc.outputs_coord_unsig" => vec![s, 4],
            "enc.outputs_class" => vec![s, classes],
            "enc.topk_indices" | "enc.topk_scores" => vec![n_d],
            "enc.refpoints_unsig" => vec![n_d, 4],
            "paqi.accepted" => vec![],
            "paqi.peaks" => vec![1, 3],
            "paqi.refpoints_unsig" => vec![n_extra, 4],
            "paqi.gate_stats" => vec![3],
            "dec.hs" => vec![layers, n_q, c],
            "dec.references" => vec![layers + 1, n_q, 4],
            "pred_logits" => vec![n_q, classes],
            "pred_boxes" => vec![n_q, 4],
            "post.scores" | "post.labels" => vec![2],
            "post.boxes" => vec![2, 4],
            other => panic!("unknown stage {other}"),
        };
        put(&name, shape, dtype);
    }
    e.tensors.get_mut("enc.topk_indices").unwrap().data = TensorData::I64(vec![5, 1]);
    if modules.paqi {
        e.tensors.get_mut("paqi.accepted").unwrap().data = TensorData::I64(vec![1]);
    }
    e
}

#[test]
fn stage_check_accepts_consistent_and_rejects_broken_sets() {
    let all = Modules { priority_head: true, rpfm: true, paqi: true };
    for modules in [Modules::default(), all] {
        let e = synthetic_stages(modules);
        let problems = check_stages(&e, modules, &[]);
        assert!(problems.is_empty(), "{modules:?}: {problems:#?}");
    }
    // A priority map in a plain-DINO fixture is unexpected.
    let e = synthetic_stages(all);
    assert!(!check_stages(&e, Modules::default(), &[]).is_empty());
    // A missing stage, a wrong N_q, a wrong dtype.
    let mut e = synthetic_stages(all);
    e.tensors.remove("memory");
    assert!(check_stages(&e, all, &[]).iter().any(|p| p.contains("memory")));
    let mut e = synthetic_stages(all);
    e.tensors.get_mut("pred_boxes").unwrap().shape = vec![2, 4];
    e.tensors.get_mut("pred_boxes").unwrap().data = TensorData::F32(vec![0.0; 8]);
    assert!(check_stages(&e, all, &[]).iter().any(|p| p.contains("pred_boxes")));
    let mut e = synthetic_stages(all);
    e.tensors.get_mut("post.labels").unwrap().data = TensorData::F32(vec![0.0; 2]);
    assert!(check_stages(&e, all, &[]).iter().any(|p| p.contains("post.labels")));
    // A stage listed as omitted may be absent; an unknown omitted name is a problem.
    let mut e = synthetic_stages(all);
    e.tensors.remove("memory");
    assert!(check_stages(&e, all, &["memory".to_string()]).is_empty());
    assert!(!check_stages(&e, all, &["memory".to_string(), "nope".to_string()]).is_empty());
    // The auxiliary `post.query_index` is optional but checked when present.
    let mut e = synthetic_stages(all);
    e.tensors.insert(
        "post.query_index".to_string(),
        golden_tests::fixtures::Tensor { shape: vec![2], data: TensorData::I64(vec![0, 3]) },
    );
    assert!(check_stages(&e, all, &[]).is_empty());
    e.tensors.get_mut("post.query_index").unwrap().data = TensorData::I64(vec![0, 4]);
    assert!(!check_stages(&e, all, &[]).is_empty());
    // Rejected gate with injected queries is inconsistent.
    let mut e = synthetic_stages(all);
    e.tensors.get_mut("paqi.accepted").unwrap().data = TensorData::I64(vec![0]);
    assert!(!check_stages(&e, all, &[]).is_empty());
}
