//! The pooled precision-recall curve: operating points (P, R, F1 at a
//! score threshold), the best-F1 point and the CSV form of `eval --pr-csv`.

use serde_json::{json, Value};

use crate::json::f64_value;

/// Precision, recall and F1 at a threshold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OpPoint {
    /// Detections with score >= this are counted (None: none at all).
    pub threshold: Option<f64>,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    pub tp: usize,
    pub fp: usize,
    pub gt: usize,
}

impl OpPoint {
    pub fn new(threshold: Option<f64>, tp: usize, fp: usize, gt: usize) -> Self {
        let precision = if tp + fp > 0 { tp as f64 / (tp + fp) as f64 } else { 0.0 };
        let recall = if gt > 0 { tp as f64 / gt as f64 } else { 0.0 };
        let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
        Self { threshold, precision, recall, f1, tp, fp, gt }
    }

    /// As JSON.
    pub fn to_json(&self) -> Value {
        json!({
            "threshold": self.threshold.map_or(Value::Null, f64_value),
            "precision": f64_value(self.precision),
            "recall": f64_value(self.recall),
            "f1": f64_value(self.f1),
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.gt.saturating_sub(self.tp),
            "gt": self.gt,
        })
    }
}

/// The pooled (all categories) operating curve of a subset: one point per
/// distinct score, from the highest.
#[derive(Clone, Debug)]
pub struct Curve {
    pub points: Vec<OpPoint>,
    pub gt: usize,
    /// (score, tp) of the non-ignored detections, by descending score.
    pooled: Vec<(f64, bool)>,
}

impl Curve {
    /// The curve of `pooled` (score, true positive) pairs, the non-ignored
    /// detections of every category, against `gt` ground-truth boxes.
    pub fn new(mut pooled: Vec<(f64, bool)>, gt: usize) -> Self {
        pooled.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut points = Vec::new();
        let (mut tp, mut fp) = (0usize, 0usize);
        for (i, &(s, t)) in pooled.iter().enumerate() {
            if t {
                tp += 1;
            } else {
                fp += 1;
            }
            let last_of_score = pooled.get(i + 1).is_none_or(|n| n.0 != s);
            if last_of_score {
                points.push(OpPoint::new(Some(s), tp, fp, gt));
            }
        }
        Self { points, gt, pooled }
    }

    /// The F1-maximising point (the highest threshold among equals).
    pub fn best_f1(&self) -> OpPoint {
        let mut best = OpPoint::new(None, 0, 0, self.gt);
        for p in &self.points {
            if p.f1 > best.f1 {
                best = *p;
            }
        }
        best
    }

    /// Counting the detections with score >= `t`.
    pub fn at(&self, t: f64) -> OpPoint {
        let (mut tp, mut fp) = (0, 0);
        for &(s, hit) in &self.pooled {
            if s < t {
                break;
            }
            if hit {
                tp += 1;
            } else {
                fp += 1;
            }
        }
        OpPoint::new(Some(t), tp, fp, self.gt)
    }
}

/// The PR curve as CSV: one row per distinct score.
pub fn pr_csv(curve: &Curve) -> String {
    let mut s = String::from("threshold,precision,recall,f1,tp,fp\n");
    for p in &curve.points {
        s.push_str(&format!(
            "{},{},{},{},{},{}\n",
            p.threshold.unwrap_or(f64::NAN),
            p.precision,
            p.recall,
            p.f1,
            p.tp,
            p.fp
        ));
    }
    s
}
