//! The stage names of spec section 8 and a plausibility check of a fixture.
//!
//! Shapes are without the batch dimension. Sizes (C, S, classes, N_d, N_q,
//! layers, levels) are not hard-coded: [`check_stages`] reads them from the
//! tensors themselves and checks that the stages agree with each other.

use crate::fixtures::{Expected, Modules, TensorData};

/// Element type of a stage tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageDtype {
    /// f32 (the default).
    F32,
    /// i64 (indices, labels, flags).
    I64,
}

/// The stage names a dump / fixture of a model with `modules` and `levels`
/// feature levels must contain, with their dtypes, in table order.
pub fn stage_names(modules: Modules, levels: usize) -> Vec<(String, StageDtype)> {
    use StageDtype::{F32, I64};
    let mut v: Vec<(String, StageDtype)> = Vec::new();
    let mut push = |name: &str, dtype| v.push((name.to_string(), dtype));
    push("input", F32);
    push("backbone.layer2", F32);
    push("backbone.layer3", F32);
    push("backbone.layer4", F32);
    for l in 0..levels {
        push(&format!("srcs.{l}"), F32);
    }
    if modules.priority_head {
        push("priority.logits", F32);
        push("priority.map", F32);
    }
    if modules.rpfm {
        for l in 0..levels {
            push(&format!("rpfm.{l}"), F32);
        }
    }
    push("memory", F32);
    push("enc.output_proposals", F32);
    push("enc.outputs_class", F32);
    push("enc.outputs_coord_unsig", F32);
    push("enc.topk_indices", I64);
    push("enc.topk_scores", F32);
    push("enc.refpoints_unsig", F32);
    if modules.paqi {
        push("paqi.accepted", I64);
        push("paqi.peaks", F32);
        push("paqi.refpoints_unsig", F32);
        push("paqi.gate_stats", F32);
    }
    push("dec.hs", F32);
    push("dec.references", F32);
    push("pred_logits", F32);
    push("pred_boxes", F32);
    push("post.scores", F32);
    push("post.labels", I64);
    push("post.boxes", F32);
    v
}

/// Stages outside the section-8 table that fixtures may carry, with their
/// dtypes. `post.query_index` (`[n]` i64): the decoder query of each
/// detection (flat top-`num_select` index div classes).
pub const AUXILIARY_STAGES: &[(&str, StageDtype)] = &[("post.query_index", StageDtype::I64)];

/// Stages whose values may be +inf (invalid proposals, spec section 8);
/// every other f32 stage must be finite.
const MAY_BE_INF: &[&str] = &["enc.output_proposals", "enc.outputs_coord_unsig"];

/// Number of feature levels of a fixture: the count of levels `l = 0, 1, ...`
/// for which `srcs.{l}` or `rpfm.{l}` is stored or listed in `omitted`.
pub fn count_levels(expected: &Expected, omitted: &[String]) -> usize {
    let known = |name: String| expected.get(&name).is_some() || omitted.contains(&name);
    (0..).take_while(|l| known(format!("srcs.{l}")) || known(format!("rpfm.{l}"))).count()
}

/// Checks that `expected` holds exactly the stages of `modules` with the
/// right dtypes, plausible and mutually consistent shapes, and plausible
/// values (finite, indices in range, `priority.map` sums to 1, ...).
///
/// `omitted` lists stages the fixture deliberately leaves out (the
/// tolerances file's `"omitted"`, to keep full-size fixtures small): they
/// need not be present, but must be stages of the table. Stages of
/// [`AUXILIARY_STAGES`] are optional. Returns the list of problems, empty
/// when everything is fine.
pub fn check_stages(expected: &Expected, modules: Modules, omitted: &[String]) -> Vec<String> {
    let mut problems = Vec::new();
    let levels = count_levels(expected, omitted);
    if levels == 0 {
        problems.push("neither `srcs.0` nor `rpfm.0` stored or omitted: cannot tell the number of levels".to_string());
    }
    let mut names = stage_names(modules, levels);
    for o in omitted {
        if !names.iter().any(|(n, _)| n == o) {
            problems.push(format!("`omitted` names `{o}`, not a stage of this model"));
        } else if expected.get(o).is_some() {
            problems.push(format!("stage `{o}` is listed as omitted but present"));
        }
    }
    let required: Vec<(String, StageDtype)> = names.iter().filter(|(n, _)| !omitted.contains(n)).cloned().collect();
    names.extend(AUXILIARY_STAGES.iter().map(|&(n, d)| (n.to_string(), d)));

    // Presence and dtypes.
    for (name, dtype) in &names {
        let is_required = required.iter().any(|(n, _)| n == name);
        match (expected.get(name), dtype) {
            (None, _) if is_required => problems.push(format!("missing stage `{name}`")),
            (None, _) => {}
            (Some(t), StageDtype::F32) if !matches!(t.data, TensorData::F32(_)) => {
                problems.push(format!("stage `{name}` is {}, expected F32", t.data.dtype_name()))
            }
            (Some(t), StageDtype::I64) if !matches!(t.data, TensorData::I64(_)) => {
                problems.push(format!("stage `{name}` is {}, expected I64", t.data.dtype_name()))
            }
            _ => {}
        }
    }
    for name in expected.tensors.keys() {
        if !names.iter().any(|(n, _)| n == name) {
            problems.push(format!("unexpected stage `{name}` for modules {modules:?} and {levels} levels"));
        }
    }

    // Values: f32 stages finite (or +inf where allowed).
    for (name, t) in &expected.tensors {
        if let TensorData::F32(d) = &t.data {
            let inf_ok = MAY_BE_INF.contains(&name.as_str());
            let bad = d.iter().filter(|x| !(x.is_finite() || (inf_ok && **x == f32::INFINITY))).count();
            if bad > 0 {
                problems.push(format!("stage `{name}` has {bad} non-finite values"));
            }
        }
    }

    let shape = |name: &str| expected.get(name).map(|t| t.shape.as_slice());
    let expect_shape = |name: &str, want: &[Option<usize>], problems: &mut Vec<String>| {
        if let Some(s) = shape(name) {
            let ok = s.len() == want.len() && s.iter().zip(want).all(|(&d, w)| w.is_none_or(|w| w == d));
            if !ok {
                let want: Vec<String> = want.iter().map(|w| w.map_or("?".to_string(), |w| w.to_string())).collect();
                problems.push(format!("stage `{name}` has shape {s:?}, expected [{}]", want.join(", ")));
            }
        }
    };
    let dim = |name: &str, axis: usize| shape(name).and_then(|s| s.get(axis).copied());

    expect_shape("input", &[Some(3), None, None], &mut problems);
    for b in ["backbone.layer2", "backbone.layer3", "backbone.layer4"] {
        expect_shape(b, &[None, None, None], &mut problems);
    }
    // C and S from the projected features (from `memory` when the
    // features are omitted).
    let c = dim("srcs.0", 0).or(dim("rpfm.0", 0)).or(dim("memory", 1));
    let mut s_tokens = Some(0usize);
    for l in 0..levels {
        let src = format!("srcs.{l}");
        let rpfm = format!("rpfm.{l}");
        expect_shape(&src, &[c, None, None], &mut problems);
        expect_shape(&rpfm, &[c, None, None], &mut problems);
        if let (Some(a), Some(b)) = (shape(&src), shape(&rpfm)) {
            if a != b {
                problems.push(format!("`{rpfm}` has shape {b:?}, `{src}` has {a:?}"));
            }
        }
        let hw = |name: &str| dim(name, 1).zip(dim(name, 2));
        s_tokens = match (s_tokens, hw(&src).or(hw(&rpfm))) {
            (Some(acc), Some((h, w))) => Some(acc + h * w),
            _ => None,
        };
    }
    let s_tokens = s_tokens.or(dim("memory", 0));
    if modules.priority_head {
        expect_shape("priority.logits", &[None, None], &mut problems);
        let grid = [dim("priority.logits", 0), dim("priority.logits", 1)];
        expect_shape("priority.map", &grid, &mut problems);
        if let Ok((_, p)) = expected.f32("priority.map") {
            let sum: f64 = p.iter().map(|&x| f64::from(x)).sum();
            if (sum - 1.0).abs() > 1e-3 || p.iter().any(|&x| x < 0.0) {
                problems.push(format!("`priority.map` is not a distribution (sum {sum})"));
            }
        }
    }
    expect_shape("memory", &[s_tokens, c], &mut problems);
    expect_shape("enc.output_proposals", &[s_tokens, Some(4)], &mut problems);
    expect_shape("enc.outputs_class", &[s_tokens, None], &mut problems);
    expect_shape("enc.outputs_coord_unsig", &[s_tokens, Some(4)], &mut problems);
    let classes = dim("enc.outputs_class", 1);

    expect_shape("enc.topk_indices", &[None], &mut problems);
    let n_d = dim("enc.topk_indices", 0);
    expect_shape("enc.topk_scores", &[n_d], &mut problems);
    expect_shape("enc.refpoints_unsig", &[n_d, Some(4)], &mut problems);
    if let (Ok((_, idx)), Some(s)) = (expected.i64("enc.topk_indices"), s_tokens) {
        if idx.iter().any(|&i| i < 0 || i as u64 >= s as u64) {
            problems.push(format!("`enc.topk_indices` has an index outside 0..{s}"));
        }
        let mut sorted = idx.to_vec();
        sorted.sort_unstable();
        if sorted.windows(2).any(|w| w[0] == w[1]) {
            problems.push("`enc.topk_indices` has a repeated index".to_string());
        }
    }
    if let Ok((_, sc)) = expected.f32("enc.topk_scores") {
        if sc.windows(2).any(|w| w[0] < w[1]) {
            problems.push("`enc.topk_scores` is not in descending order".to_string());
        }
    }

    // PAQI: N_q = N_d + injected queries (0 when the gate rejected P).
    let mut n_extra = Some(0usize);
    if modules.paqi {
        expect_shape("paqi.accepted", &[], &mut problems);
        expect_shape("paqi.peaks", &[None, Some(3)], &mut problems);
        expect_shape("paqi.refpoints_unsig", &[None, Some(4)], &mut problems);
        expect_shape("paqi.gate_stats", &[Some(3)], &mut problems);
        let k = dim("paqi.peaks", 0);
        let rows = dim("paqi.refpoints_unsig", 0);
        n_extra = rows;
        match expected.i64("paqi.accepted").map(|(_, v)| v.first().copied()) {
            Ok(Some(0)) => {
                if rows != Some(0) {
                    problems.push(format!("gate rejected but `paqi.refpoints_unsig` has {rows:?} rows (expected 0)"));
                }
            }
            Ok(Some(1)) => {
                if let (Some(k), Some(rows)) = (k, rows) {
                    if k == 0 || rows == 0 || rows % k != 0 {
                        problems.push(format!(
                            "gate accepted but `paqi.refpoints_unsig` has {rows} rows for K = {k} peaks"
                        ));
                    }
                }
            }
            Ok(other) => problems.push(format!("`paqi.accepted` is {other:?}, expected 0 or 1")),
            Err(_) => {}
        }
    }
    let n_q = match (n_d, n_extra) {
        (Some(a), Some(b)) => Some(a + b),
        _ => None,
    };

    expect_shape("dec.hs", &[None, n_q, c], &mut problems);
    let layers = dim("dec.hs", 0);
    expect_shape("dec.references", &[layers.map(|l| l + 1), n_q, Some(4)], &mut problems);
    expect_shape("pred_logits", &[n_q, classes], &mut problems);
    expect_shape("pred_boxes", &[n_q, Some(4)], &mut problems);

    expect_shape("post.scores", &[None], &mut problems);
    let n = dim("post.scores", 0);
    expect_shape("post.labels", &[n], &mut problems);
    expect_shape("post.boxes", &[n, Some(4)], &mut problems);
    expect_shape("post.query_index", &[n], &mut problems);
    if let (Ok((_, q)), Some(n_q)) = (expected.i64("post.query_index"), n_q) {
        if q.iter().any(|&i| i < 0 || i as u64 >= n_q as u64) {
            problems.push(format!("`post.query_index` has a query outside 0..{n_q}"));
        }
    }
    if let (Ok((_, labels)), Some(classes)) = (expected.i64("post.labels"), classes) {
        if labels.iter().any(|&l| l < 0 || l as u64 >= classes as u64) {
            problems.push(format!("`post.labels` has a label outside 0..{classes}"));
        }
    }
    if let Ok((_, sc)) = expected.f32("post.scores") {
        if sc.iter().any(|&x| !(0.0..=1.0).contains(&x)) {
            problems.push("`post.scores` has a score outside [0, 1]".to_string());
        }
        if sc.windows(2).any(|w| w[0] < w[1]) {
            problems.push("`post.scores` is not in descending order".to_string());
        }
    }
    problems
}
