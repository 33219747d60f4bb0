//! Comparisons under the golden tolerance policy (spec section 7).
//!
//! - [`compare_close`]: per tensor, every element must satisfy
//!   `|a - b| <= atol + rtol * |b|` (`a` actual, `b` expected); non-finite
//!   values must match exactly (same infinity, or both NaN).
//! - [`compare_exact_i64`]: integer tensors, equal element by element.
//! - [`compare_topk_sets`] / [`compare_ranked`]: discrete choices must match
//!   wherever the reference's own margin exceeds the tolerance; the reports
//!   say which margins were relied on.
//! - [`match_rows_by_key`] + [`select_along_axis`]: compare per-query tensors
//!   after pairing queries by their key (`enc.topk_indices`), never by row
//!   position alone (spec section 8, last paragraph).
//! - [`match_detections`]: pair detections by label and box IoU.

use std::collections::HashMap;
use std::fmt;

use crate::error::{Error, Result};
use crate::fixtures::StageTolerance;

/// Multi-dimensional (row-major) index of flat index `flat` in `shape`.
/// Returns `[]` for a 0-d shape.
pub fn unravel_index(mut flat: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for (i, &d) in shape.iter().enumerate().rev() {
        if d > 0 {
            idx[i] = flat % d;
            flat /= d;
        }
    }
    idx
}

/// The outcome of comparing one tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// Stage / tensor name.
    pub name: String,
    /// Expected shape.
    pub shape: Vec<usize>,
    /// Absolute tolerance used.
    pub atol: f64,
    /// Relative tolerance used.
    pub rtol: f64,
    /// Number of elements compared.
    pub len: usize,
    /// max |a - b| over elements where both are finite.
    pub max_abs_err: f64,
    /// max |a - b| / |b| over elements where both are finite and b != 0.
    pub max_rel_err: f64,
    /// The element closest to (or furthest beyond) its bound: the largest
    /// `|a - b| / (atol + rtol * |b|)`, a non-finite mismatch counting as
    /// infinitely bad. `None` when there are no elements.
    pub worst_index: Option<usize>,
    /// `worst_index` as a multi-dimensional index into `shape`.
    pub worst_multi_index: Vec<usize>,
    /// Actual value at `worst_index` (NaN when none).
    pub worst_actual: f64,
    /// Expected value at `worst_index` (NaN when none).
    pub worst_expected: f64,
    /// Number of elements outside tolerance.
    pub violations: usize,
    /// Set when the tensors could not be compared at all (length or shape
    /// mismatch); the report then fails.
    pub mismatch: Option<String>,
    /// True iff there is no mismatch and no violation.
    pub passed: bool,
}

impl Report {
    fn unusable(name: &str, shape: &[usize], atol: f64, rtol: f64, why: String) -> Report {
        Report {
            name: name.to_string(),
            shape: shape.to_vec(),
            atol,
            rtol,
            len: 0,
            max_abs_err: f64::NAN,
            max_rel_err: f64::NAN,
            worst_index: None,
            worst_multi_index: Vec::new(),
            worst_actual: f64::NAN,
            worst_expected: f64::NAN,
            violations: 0,
            mismatch: Some(why),
            passed: false,
        }
    }

    /// `Ok(())` when passed, else an error carrying the report line.
    pub fn check(&self) -> Result<()> {
        if self.passed {
            Ok(())
        } else {
            Err(Error::invalid(self.to_string()))
        }
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.passed { "PASS" } else { "FAIL" };
        write!(f, "{verdict} {} {:?}", self.name, self.shape)?;
        if let Some(why) = &self.mismatch {
            return write!(f, ": {why}");
        }
        write!(
            f,
            ": {}/{} outside atol={:e} rtol={:e}; max_abs={:e} max_rel={:e}",
            self.violations, self.len, self.atol, self.rtol, self.max_abs_err, self.max_rel_err
        )?;
        if let Some(i) = self.worst_index {
            write!(
                f,
                "; worst at {:?} (flat {i}): actual={:e} expected={:e}",
                self.worst_multi_index, self.worst_actual, self.worst_expected
            )?;
        }
        Ok(())
    }
}

/// How bad one element is: `|a - b| / bound`, infinite for a non-finite
/// mismatch, 0 for an exact (or identical non-finite) match.
fn badness(a: f64, b: f64, atol: f64, rtol: f64) -> (f64, bool) {
    if !a.is_finite() || !b.is_finite() {
        let same = (a.is_nan() && b.is_nan()) || a == b;
        return if same { (0.0, true) } else { (f64::INFINITY, false) };
    }
    let err = (a - b).abs();
    let bound = atol + rtol * b.abs();
    let ok = err <= bound;
    let ratio = if err == 0.0 {
        0.0
    } else if bound > 0.0 {
        err / bound
    } else {
        f64::INFINITY
    };
    (ratio, ok)
}

/// Shared loop of [`compare_close`] and [`compare_exact_i64`].
fn compare_values(
    name: &str,
    actual: impl ExactSizeIterator<Item = f64>,
    expected: impl ExactSizeIterator<Item = f64>,
    shape: &[usize],
    atol: f64,
    rtol: f64,
) -> Report {
    let (na, nb) = (actual.len(), expected.len());
    let n_shape: usize = shape.iter().product();
    if na != nb || nb != n_shape {
        return Report::unusable(
            name,
            shape,
            atol,
            rtol,
            format!("{na} actual vs {nb} expected elements for shape {shape:?}"),
        );
    }
    let mut max_abs: f64 = 0.0;
    let mut max_rel: f64 = 0.0;
    let mut worst: Option<(usize, f64, f64, f64)> = None;
    let mut violations = 0;
    for (i, (a, b)) in actual.zip(expected).enumerate() {
        if a.is_finite() && b.is_finite() {
            let err = (a - b).abs();
            max_abs = max_abs.max(err);
            if b != 0.0 {
                max_rel = max_rel.max(err / b.abs());
            }
        }
        let (ratio, ok) = badness(a, b, atol, rtol);
        if !ok {
            violations += 1;
        }
        if worst.is_none_or(|(_, r, _, _)| ratio > r) {
            worst = Some((i, ratio, a, b));
        }
    }
    let (worst_index, worst_actual, worst_expected) = match worst {
        Some((i, _, a, b)) => (Some(i), a, b),
        None => (None, f64::NAN, f64::NAN),
    };
    Report {
        name: name.to_string(),
        shape: shape.to_vec(),
        atol,
        rtol,
        len: nb,
        max_abs_err: max_abs,
        max_rel_err: max_rel,
        worst_index,
        worst_multi_index: worst_index.map_or_else(Vec::new, |i| unravel_index(i, shape)),
        worst_actual,
        worst_expected,
        violations,
        mismatch: None,
        passed: violations == 0,
    }
}

/// Compares an f32 tensor against its expected value: passes iff for every
/// element `|a - b| <= atol + rtol * |b|` (computed in f64), and non-finite
/// values match exactly (the same infinity, or NaN against NaN). `shape` is
/// the expected shape; its element count must equal both lengths.
pub fn compare_close(name: &str, actual: &[f32], expected: &[f32], shape: &[usize], atol: f64, rtol: f64) -> Report {
    compare_values(
        name,
        actual.iter().map(|&x| f64::from(x)),
        expected.iter().map(|&x| f64::from(x)),
        shape,
        atol,
        rtol,
    )
}

/// [`compare_close`] with the atol / rtol of a fixture's [`StageTolerance`].
pub fn compare_stage(name: &str, actual: &[f32], expected: &[f32], shape: &[usize], tol: &StageTolerance) -> Report {
    compare_close(name, actual, expected, shape, tol.atol, tol.rtol)
}

/// Compares integer tensors exactly. The report's errors are the integer
/// differences as f64; `worst_index` is the first largest difference, `None`
/// when everything is equal.
pub fn compare_exact_i64(name: &str, actual: &[i64], expected: &[i64], shape: &[usize]) -> Report {
    let n_shape: usize = shape.iter().product();
    if actual.len() != expected.len() || expected.len() != n_shape {
        return Report::unusable(
            name,
            shape,
            0.0,
            0.0,
            format!("{} actual vs {} expected elements for shape {shape:?}", actual.len(), expected.len()),
        );
    }
    let mut violations = 0;
    let mut worst: Option<(usize, u128)> = None;
    let mut max_rel: f64 = 0.0;
    for (i, (&a, &b)) in actual.iter().zip(expected).enumerate() {
        let diff = (i128::from(a) - i128::from(b)).unsigned_abs();
        if diff > 0 {
            violations += 1;
            if worst.is_none_or(|(_, w)| diff > w) {
                worst = Some((i, diff));
            }
            if b != 0 {
                max_rel = max_rel.max(diff as f64 / (b as f64).abs());
            }
        }
    }
    Report {
        name: name.to_string(),
        shape: shape.to_vec(),
        atol: 0.0,
        rtol: 0.0,
        len: expected.len(),
        max_abs_err: worst.map_or(0.0, |(_, d)| d as f64),
        max_rel_err: max_rel,
        worst_index: worst.map(|(i, _)| i),
        worst_multi_index: worst.map_or_else(Vec::new, |(i, _)| unravel_index(i, shape)),
        worst_actual: worst.map_or(f64::NAN, |(i, _)| actual[i] as f64),
        worst_expected: worst.map_or(f64::NAN, |(i, _)| expected[i] as f64),
        violations,
        mismatch: None,
        passed: violations == 0,
    }
}

/// The outcome of a top-K set comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct TopkReport {
    /// Name of the choice (e.g. `enc.topk_indices`).
    pub name: String,
    /// The reference's boundary margin relied on: score of the last
    /// selected minus the best unselected.
    pub margin: f64,
    /// Tolerance on the scores.
    pub tol: f64,
    /// True when `margin > tol`, i.e. the whole set had to match.
    pub whole_set_required: bool,
    /// Expected indices that had to be selected (score more than `tol`
    /// above the best unselected) but are not in `actual`.
    pub missing_required: Vec<i64>,
    /// Selected in `actual` but not in `expected`.
    pub unexpected: Vec<i64>,
    /// Expected indices whose score is within `tol` of the best unselected
    /// (allowed to be swapped for unselected ones).
    pub near_boundary: usize,
    /// Set for a size mismatch or duplicate indices.
    pub mismatch: Option<String>,
    /// Verdict.
    pub passed: bool,
}

impl fmt::Display for TopkReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.passed { "PASS" } else { "FAIL" };
        write!(
            f,
            "{verdict} {} top-k set: margin={:e} tol={:e} ({})",
            self.name,
            self.margin,
            self.tol,
            if self.whole_set_required {
                "whole set must match"
            } else {
                "margin below tol: near-boundary swaps allowed"
            }
        )?;
        if let Some(why) = &self.mismatch {
            return write!(f, ": {why}");
        }
        write!(
            f,
            "; {} near boundary, {} required missing {:?}, {} unexpected {:?}",
            self.near_boundary,
            self.missing_required.len(),
            first(&self.missing_required),
            self.unexpected.len(),
            first(&self.unexpected)
        )
    }
}

/// At most the first 8 elements, for printing.
fn first(v: &[i64]) -> &[i64] {
    &v[..v.len().min(8)]
}

fn duplicates(v: &[i64]) -> Option<i64> {
    let mut seen = std::collections::HashSet::new();
    v.iter().copied().find(|x| !seen.insert(*x))
}

/// Compares the *sets* of selected indices of a top-K choice.
///
/// `expected_scores_sorted[k]` is the reference's score of `expected_idx[k]`
/// (descending, e.g. `enc.topk_scores`); `margin` is the reference's boundary
/// margin, score of the last selected minus the best unselected (from the
/// fixture's margins, e.g. `enc.topk_boundary`), so the best unselected score
/// is `last - margin`.
///
/// Every expected index whose score exceeds the best unselected by more than
/// `tol` must be in `actual_idx`; the others are near the boundary and may be
/// replaced by unselected ones. When `margin > tol` this means the two sets
/// must be equal. Sizes must match and indices must be unique.
pub fn compare_topk_sets(
    name: &str,
    actual_idx: &[i64],
    expected_idx: &[i64],
    expected_scores_sorted: &[f32],
    margin: f64,
    tol: f64,
) -> TopkReport {
    let mut r = TopkReport {
        name: name.to_string(),
        margin,
        tol,
        whole_set_required: margin > tol,
        missing_required: Vec::new(),
        unexpected: Vec::new(),
        near_boundary: 0,
        mismatch: None,
        passed: false,
    };
    if actual_idx.len() != expected_idx.len() || expected_idx.len() != expected_scores_sorted.len() {
        r.mismatch = Some(format!(
            "{} actual vs {} expected indices ({} scores)",
            actual_idx.len(),
            expected_idx.len(),
            expected_scores_sorted.len()
        ));
        return r;
    }
    if let Some(d) = duplicates(actual_idx).or_else(|| duplicates(expected_idx)) {
        r.mismatch = Some(format!("index {d} selected twice"));
        return r;
    }
    let Some(&last) = expected_scores_sorted.last() else {
        r.passed = true;
        return r;
    };
    let best_unselected = f64::from(last) - margin;
    let actual: std::collections::HashSet<i64> = actual_idx.iter().copied().collect();
    let expected: std::collections::HashSet<i64> = expected_idx.iter().copied().collect();
    for (&idx, &score) in expected_idx.iter().zip(expected_scores_sorted) {
        let required = f64::from(score) - best_unselected > tol;
        if !required {
            r.near_boundary += 1;
        } else if !actual.contains(&idx) {
            r.missing_required.push(idx);
        }
    }
    r.unexpected = actual_idx.iter().copied().filter(|i| !expected.contains(i)).collect();
    // Sizes are equal, so #unexpected = #missing; all of them must come from
    // the near-boundary group.
    r.passed = r.missing_required.is_empty() && r.unexpected.len() <= r.near_boundary;
    r
}

/// The outcome of a rank-order comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct RankReport {
    /// Name of the choice.
    pub name: String,
    /// Tolerance on the scores.
    pub tol: f64,
    /// Smallest gap between consecutive expected scores that was larger than
    /// `tol` (the tightest margin relied on); `None` when all were tied.
    pub min_gap_relied_on: Option<f64>,
    /// Number of tie groups (runs of consecutive scores within `tol`).
    pub groups: usize,
    /// First rank position whose group holds different indices.
    pub first_bad_position: Option<usize>,
    /// Set for a size mismatch.
    pub mismatch: Option<String>,
    /// Verdict.
    pub passed: bool,
}

impl fmt::Display for RankReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.passed { "PASS" } else { "FAIL" };
        write!(
            f,
            "{verdict} {} rank order: tol={:e}, {} tie groups, tightest gap relied on {:?}",
            self.name, self.tol, self.groups, self.min_gap_relied_on
        )?;
        if let Some(why) = &self.mismatch {
            write!(f, ": {why}")?;
        }
        if let Some(p) = self.first_bad_position {
            write!(f, "; order differs in the group at rank {p}")?;
        }
        Ok(())
    }
}

/// Compares a ranked list (e.g. the final top-300 order) where it is
/// determined: consecutive expected scores closer than `tol` form tie groups
/// (chained), and within each group of positions `actual_idx` must hold the
/// same indices as `expected_idx`, in any order. The last group may touch
/// the selection boundary; check the set itself with [`compare_topk_sets`]
/// and pass `last_group_is_boundary = true` to skip it here.
pub fn compare_ranked(
    name: &str,
    actual_idx: &[i64],
    expected_idx: &[i64],
    expected_scores_sorted: &[f32],
    tol: f64,
    last_group_is_boundary: bool,
) -> RankReport {
    let mut r = RankReport {
        name: name.to_string(),
        tol,
        min_gap_relied_on: None,
        groups: 0,
        first_bad_position: None,
        mismatch: None,
        passed: false,
    };
    let n = expected_idx.len();
    if actual_idx.len() != n || expected_scores_sorted.len() != n {
        r.mismatch = Some(format!(
            "{} actual vs {} expected indices ({} scores)",
            actual_idx.len(),
            n,
            expected_scores_sorted.len()
        ));
        return r;
    }
    let mut start = 0;
    while start < n {
        let mut end = start + 1;
        while end < n {
            let gap = f64::from(expected_scores_sorted[end - 1]) - f64::from(expected_scores_sorted[end]);
            if gap.abs() > tol {
                r.min_gap_relied_on = Some(r.min_gap_relied_on.map_or(gap.abs(), |g: f64| g.min(gap.abs())));
                break;
            }
            end += 1;
        }
        r.groups += 1;
        let is_last = end == n;
        if !(is_last && last_group_is_boundary) {
            let mut a: Vec<i64> = actual_idx[start..end].to_vec();
            let mut e: Vec<i64> = expected_idx[start..end].to_vec();
            a.sort_unstable();
            e.sort_unstable();
            if a != e && r.first_bad_position.is_none() {
                r.first_bad_position = Some(start);
            }
        }
        start = end;
    }
    r.passed = r.first_bad_position.is_none();
    r
}

/// The pairing of actual rows with expected rows by key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RowMatch {
    /// For each expected row `j`, the actual row with the same key, if any.
    pub actual_row_for_expected: Vec<Option<usize>>,
    /// Actual rows whose key is not among the expected keys.
    pub unmatched_actual: Vec<usize>,
}

impl RowMatch {
    /// The permutation `p` with `actual[p[j]] ~ expected[j]` when every row
    /// matched, else `None`.
    pub fn permutation(&self) -> Option<Vec<usize>> {
        if !self.unmatched_actual.is_empty() {
            return None;
        }
        self.actual_row_for_expected.iter().copied().collect()
    }

    /// The matched pairs as two parallel lists of rows, (expected, actual),
    /// in expected order: select them with [`select_along_axis`] and compare.
    pub fn pairs(&self) -> (Vec<usize>, Vec<usize>) {
        self.actual_row_for_expected.iter().enumerate().filter_map(|(j, a)| a.map(|a| (j, a))).unzip()
    }

    /// Number of expected rows without a partner.
    pub fn unmatched_expected(&self) -> usize {
        self.actual_row_for_expected.iter().filter(|a| a.is_none()).count()
    }
}

/// Pairs rows by key (e.g. queries by `enc.topk_indices`): row `i` of the
/// actual tensor goes with the expected row that has the same key. Keys must
/// be unique on each side. Rows whose key appears on one side only are left
/// unmatched (near-boundary top-K swaps); the caller decides whether that is
/// allowed (see [`compare_topk_sets`]).
pub fn match_rows_by_key(actual_keys: &[i64], expected_keys: &[i64]) -> Result<RowMatch> {
    let mut by_key = HashMap::with_capacity(actual_keys.len());
    for (i, &k) in actual_keys.iter().enumerate() {
        if by_key.insert(k, i).is_some() {
            return Err(Error::invalid(format!("actual key {k} appears twice")));
        }
    }
    let mut used = vec![false; actual_keys.len()];
    let mut seen = std::collections::HashSet::with_capacity(expected_keys.len());
    let mut actual_row_for_expected = Vec::with_capacity(expected_keys.len());
    for &k in expected_keys {
        if !seen.insert(k) {
            return Err(Error::invalid(format!("expected key {k} appears twice")));
        }
        let a = by_key.get(&k).copied();
        if let Some(a) = a {
            used[a] = true;
        }
        actual_row_for_expected.push(a);
    }
    let unmatched_actual = used.iter().enumerate().filter(|(_, &u)| !u).map(|(i, _)| i).collect();
    Ok(RowMatch { actual_row_for_expected, unmatched_actual })
}

/// Keys for all N_q decoder queries: the N_d two-stage queries are keyed by
/// their token index (`enc.topk_indices`, >= 0) and the `n_extra` PAQI
/// queries appended after them by their fixed position, as -1, -2, ...
/// (cannot collide with a token index).
pub fn decoder_query_keys(topk_indices: &[i64], n_extra: usize) -> Vec<i64> {
    let mut keys = topk_indices.to_vec();
    keys.extend((1..=n_extra as i64).map(|m| -m));
    keys
}

/// Keys for detections, to pair them by (query, label) with
/// [`match_rows_by_key`]: detection `i` gets
/// `query_keys[query_index[i]] * classes + labels[i]`, where `query_keys`
/// comes from [`decoder_query_keys`] (so queries are identified by their
/// token, not by their unstable row). Distinct (query, label) pairs get
/// distinct keys.
pub fn detection_keys(query_index: &[i64], labels: &[i64], query_keys: &[i64], classes: usize) -> Result<Vec<i64>> {
    if query_index.len() != labels.len() {
        return Err(Error::invalid(format!("{} query indices vs {} labels", query_index.len(), labels.len())));
    }
    let classes = i64::try_from(classes).map_err(|_| Error::invalid("too many classes"))?;
    query_index
        .iter()
        .zip(labels)
        .map(|(&q, &l)| {
            let key = usize::try_from(q).ok().and_then(|q| query_keys.get(q));
            match key {
                Some(&k) if (0..classes).contains(&l) => k
                    .checked_mul(classes)
                    .and_then(|k| k.checked_add(l))
                    .ok_or_else(|| Error::invalid("detection key overflows")),
                _ => Err(Error::invalid(format!("detection with query {q} / label {l} is out of range"))),
            }
        })
        .collect()
}

/// Picks `indices` along `axis` of a row-major tensor of `shape`, in that
/// order; returns the data and its new shape. Use it to bring matched query
/// rows of `dec.hs` (axis 1), `pred_logits` (axis 0), ... into one order.
pub fn select_along_axis<T: Copy>(
    data: &[T],
    shape: &[usize],
    axis: usize,
    indices: &[usize],
) -> Result<(Vec<T>, Vec<usize>)> {
    if axis >= shape.len() {
        return Err(Error::invalid(format!("axis {axis} out of range for shape {shape:?}")));
    }
    if shape.iter().product::<usize>() != data.len() {
        return Err(Error::invalid(format!("{} elements do not fit shape {shape:?}", data.len())));
    }
    let dim = shape[axis];
    if let Some(&bad) = indices.iter().find(|&&i| i >= dim) {
        return Err(Error::invalid(format!("index {bad} out of range for axis of size {dim}")));
    }
    let outer: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    let mut out = Vec::with_capacity(outer * indices.len() * inner);
    for o in 0..outer {
        for &i in indices {
            let start = (o * dim + i) * inner;
            out.extend_from_slice(&data[start..start + inner]);
        }
    }
    let mut new_shape = shape.to_vec();
    new_shape[axis] = indices.len();
    Ok((out, new_shape))
}

/// IoU of two boxes in `[x0, y0, x1, y1]` form (0 when both are empty).
pub fn box_iou_xyxy(a: [f32; 4], b: [f32; 4]) -> f64 {
    let [ax0, ay0, ax1, ay1] = a.map(f64::from);
    let [bx0, by0, bx1, by1] = b.map(f64::from);
    let iw = (ax1.min(bx1) - ax0.max(bx0)).max(0.0);
    let ih = (ay1.min(by1) - ay0.max(by0)).max(0.0);
    let inter = iw * ih;
    let area_a = (ax1 - ax0).max(0.0) * (ay1 - ay0).max(0.0);
    let area_b = (bx1 - bx0).max(0.0) * (by1 - by0).max(0.0);
    let union = area_a + area_b - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// A borrowed set of detections (`post.scores`, `post.labels`, `post.boxes`).
#[derive(Debug, Clone, Copy)]
pub struct Detections<'a> {
    /// `[n]` scores.
    pub scores: &'a [f32],
    /// `[n]` labels.
    pub labels: &'a [i64],
    /// `[n, 4]` xyxy boxes, flat.
    pub boxes: &'a [f32],
}

impl Detections<'_> {
    /// Number of detections (checked consistent).
    pub fn len(&self) -> Result<usize> {
        let n = self.scores.len();
        if self.labels.len() != n || self.boxes.len() != 4 * n {
            return Err(Error::invalid(format!(
                "detections: {} scores, {} labels, {} box values",
                n,
                self.labels.len(),
                self.boxes.len()
            )));
        }
        Ok(n)
    }

    /// True when there are no detections.
    pub fn is_empty(&self) -> bool {
        self.scores.is_empty()
    }

    fn box_at(&self, i: usize) -> [f32; 4] {
        [self.boxes[4 * i], self.boxes[4 * i + 1], self.boxes[4 * i + 2], self.boxes[4 * i + 3]]
    }
}

/// One matched pair of detections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectionPair {
    /// Row in the expected detections.
    pub expected: usize,
    /// Row in the actual detections.
    pub actual: usize,
    /// Box IoU.
    pub iou: f64,
    /// actual score - expected score.
    pub score_diff: f64,
}

/// The outcome of [`match_detections`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DetectionMatch {
    /// Matched pairs, in expected order.
    pub pairs: Vec<DetectionPair>,
    /// Expected rows without a partner.
    pub unmatched_expected: Vec<usize>,
    /// Actual rows without a partner.
    pub unmatched_actual: Vec<usize>,
}

impl DetectionMatch {
    /// Smallest IoU among the pairs (1 when none).
    pub fn min_iou(&self) -> f64 {
        self.pairs.iter().map(|p| p.iou).fold(1.0, f64::min)
    }

    /// Largest |score difference| among the pairs (0 when none).
    pub fn max_score_diff(&self) -> f64 {
        self.pairs.iter().map(|p| p.score_diff.abs()).fold(0.0, f64::max)
    }
}

impl fmt::Display for DetectionMatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} detection pairs (min IoU {:.4}, max |score diff| {:e}), {} expected and {} actual unmatched",
            self.pairs.len(),
            self.min_iou(),
            self.max_score_diff(),
            self.unmatched_expected.len(),
            self.unmatched_actual.len()
        )
    }
}

/// Pairs detections greedily: expected detections in their order (highest
/// score first), each with the not-yet-taken actual detection of the same
/// label and the highest box IoU, if that IoU is at least `min_iou`.
/// Compare `score_diff` of the pairs against the score tolerance.
pub fn match_detections(actual: Detections<'_>, expected: Detections<'_>, min_iou: f64) -> Result<DetectionMatch> {
    let na = actual.len()?;
    let ne = expected.len()?;
    let mut taken = vec![false; na];
    let mut m = DetectionMatch::default();
    for j in 0..ne {
        let eb = expected.box_at(j);
        let mut best: Option<(usize, f64)> = None;
        for (i, &is_taken) in taken.iter().enumerate() {
            if is_taken || actual.labels[i] != expected.labels[j] {
                continue;
            }
            let iou = box_iou_xyxy(actual.box_at(i), eb);
            if iou >= min_iou && best.is_none_or(|(_, b)| iou > b) {
                best = Some((i, iou));
            }
        }
        match best {
            Some((i, iou)) => {
                taken[i] = true;
                m.pairs.push(DetectionPair {
                    expected: j,
                    actual: i,
                    iou,
                    score_diff: f64::from(actual.scores[i]) - f64::from(expected.scores[j]),
                });
            }
            None => m.unmatched_expected.push(j),
        }
    }
    m.unmatched_actual = (0..na).filter(|&i| !taken[i]).collect();
    Ok(m)
}
