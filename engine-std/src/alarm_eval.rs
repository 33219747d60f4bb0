//! The warning mode's evaluation (issue 19): per-frame thresholding against
//! confirmed tracks on annotated sequences.
//!
//! Small targets' boxes rarely reach IoU 0.5 (README, "Demo model"), and an
//! operator is warned by a box *at* the target, so a box counts as on a
//! target when its centre lies within `max(MATCH_MIN_PX, larger side of the
//! target's box)` of the target's centre. Within a frame, boxes are matched
//! to targets one to one, best score first, each to its nearest free
//! target.
//!
//! * per frame: every detection with score >= the threshold is an alarm;
//!   TP / FP / FN over frames give P, R, F1; each FP is a false alarm;
//! * tracks: the confirmed tracks' boxes of each frame (alarm and update
//!   events) are matched the same way (frame-level P and R of the tracks);
//!   an alarm event (a track's confirmation) is true when its box is on a
//!   target of that frame, else a false alarm; a target is alarmed once a
//!   confirmed track's box is on it, and its delay is the number of frames
//!   from its first annotated frame to that frame.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde_json::{json, Value};

use crate::error::{Error, Result};
use crate::json::{f64_value, read};

/// Smallest match radius, pixels (a 2-3 px target's detection may sit a
/// few pixels off and still points the operator at it).
pub const MATCH_MIN_PX: f64 = 8.0;

/// A target's key: (sequence, track id).
pub type TargetKey = (i64, i64);

/// An annotated frame.
#[derive(Clone, Debug)]
pub struct TruthFrame {
    pub seq: i64,
    pub frame: i64,
    /// (target, x0, y0, x1, y1).
    pub boxes: Vec<(TargetKey, [f64; 4])>,
}

/// Annotations of sequences: COCO with `images[].seq`, `images[].frame` and
/// `annotations[].track_id` (as written by `gen_sequences.py` and the
/// `gen_sequences` example), by file name.
#[derive(Clone, Debug)]
pub struct SequenceTruth {
    pub by_file: HashMap<String, TruthFrame>,
}

fn int(v: &Value, k: &str, what: &str) -> Result<i64> {
    v.get(k).and_then(Value::as_i64).ok_or_else(|| Error::failed(format!("{what}: `{k}` missing or not an integer")))
}

impl SequenceTruth {
    /// Read `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let v = read(path, "annotations")?;
        Self::parse(&v).map_err(|e| e.context(path.display()))
    }

    /// Parse the JSON.
    pub fn parse(v: &Value) -> Result<Self> {
        let images = v.get("images").and_then(Value::as_array).ok_or_else(|| Error::failed("no `images` array"))?;
        let mut by_id: HashMap<i64, String> = HashMap::new();
        let mut by_file = HashMap::new();
        for (i, im) in images.iter().enumerate() {
            let what = format!("images[{i}]");
            let id = int(im, "id", &what)?;
            let file = im
                .get("file_name")
                .and_then(Value::as_str)
                .ok_or_else(|| Error::failed(format!("{what}: no file_name")))?;
            let (seq, frame) = (int(im, "seq", &what)?, int(im, "frame", &what)?);
            by_id.insert(id, file.to_string());
            by_file.insert(file.to_string(), TruthFrame { seq, frame, boxes: Vec::new() });
        }
        let anns =
            v.get("annotations").and_then(Value::as_array).ok_or_else(|| Error::failed("no `annotations` array"))?;
        for (i, a) in anns.iter().enumerate() {
            let what = format!("annotations[{i}]");
            let image = int(a, "image_id", &what)?;
            let track = int(a, "track_id", &what)?;
            let b: Vec<f64> = a
                .get("bbox")
                .and_then(Value::as_array)
                .map(|b| b.iter().filter_map(Value::as_f64).collect())
                .unwrap_or_default();
            let [x, y, w, h] = b.as_slice() else {
                return Err(Error::failed(format!("{what}: bbox is not [x, y, w, h]")));
            };
            let file = by_id
                .get(&image)
                .ok_or_else(|| Error::failed(format!("{what}: image_id {image} is not among the images")))?;
            if let Some(tf) = by_file.get_mut(file) {
                tf.boxes.push(((tf.seq, track), [*x, *y, x + w, y + h]));
            }
        }
        Ok(Self { by_file })
    }
}

/// What one processed frame produced.
#[derive(Clone, Debug, Default)]
pub struct FrameRecord {
    /// Index in the source.
    pub index: usize,
    /// Raw detections with score >= the threshold: (x0, y0, x1, y1, score).
    pub detections: Vec<([f64; 4], f64)>,
    /// Confirmed tracks' boxes: (track, box, score, this frame's event is
    /// the alarm).
    pub tracks: Vec<(u32, [f64; 4], f64, bool)>,
}

fn centre(b: &[f64; 4]) -> (f64, f64) {
    (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]))
}

/// Is box `d` on target box `g`?
pub fn on_target(d: &[f64; 4], g: &[f64; 4]) -> bool {
    let ((dx, dy), (gx, gy)) = (centre(d), centre(g));
    let r = MATCH_MIN_PX.max((g[2] - g[0]).max(g[3] - g[1]));
    (dx - gx).hypot(dy - gy) <= r
}

/// One-to-one matching, best score first, each box to its nearest free
/// target on which it lies. Returns for each box the matched target index.
pub fn match_frame(boxes: &[([f64; 4], f64)], truth: &[[f64; 4]]) -> Vec<Option<usize>> {
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|&a, &b| boxes[b].1.total_cmp(&boxes[a].1).then(a.cmp(&b)));
    let mut used = vec![false; truth.len()];
    let mut out = vec![None; boxes.len()];
    for i in order {
        let (d, _) = &boxes[i];
        let (dx, dy) = centre(d);
        let best = truth
            .iter()
            .enumerate()
            .filter(|&(j, g)| !used[j] && on_target(d, g))
            .map(|(j, g)| {
                let (gx, gy) = centre(g);
                (j, (dx - gx).hypot(dy - gy))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        if let Some((j, _)) = best {
            used[j] = true;
            out[i] = Some(j);
        }
    }
    out
}

/// Counts of a frame-level matching.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    pub tp: usize,
    pub fp: usize,
    pub fn_: usize,
}

impl Counts {
    pub fn precision(&self) -> f64 {
        ratio(self.tp, self.tp + self.fp)
    }
    pub fn recall(&self) -> f64 {
        ratio(self.tp, self.tp + self.fn_)
    }
    pub fn f1(&self) -> f64 {
        let (p, r) = (self.precision(), self.recall());
        if p + r > 0.0 {
            2.0 * p * r / (p + r)
        } else {
            0.0
        }
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

/// The evaluation's numbers.
#[derive(Clone, Debug, Default)]
pub struct AlarmReport {
    pub frames: usize,
    pub target_free_frames: usize,
    pub per_frame: Counts,
    pub tracks: Counts,
    pub alarms: usize,
    pub false_alarms: usize,
    pub targets: usize,
    pub targets_alarmed: usize,
    /// Alarm delay of each alarmed target, frames.
    pub delays: Vec<i64>,
}

impl AlarmReport {
    /// False alarms per 1000 frames of per-frame thresholding.
    pub fn per_frame_fa_per_1000(&self) -> f64 {
        1000.0 * ratio(self.per_frame.fp, self.frames)
    }
    /// False alarms (false confirmations) per 1000 frames of the tracker.
    pub fn track_fa_per_1000(&self) -> f64 {
        1000.0 * ratio(self.false_alarms, self.frames)
    }
    /// Share of the targets' frames found per frame but not by confirmed
    /// tracks: `1 - track recall / per-frame recall`.
    pub fn recall_lost(&self) -> f64 {
        let (rf, rt) = (self.per_frame.recall(), self.tracks.recall());
        if rf > 0.0 {
            1.0 - rt / rf
        } else {
            0.0
        }
    }
    /// Median alarm delay (frames), None without alarmed targets.
    pub fn median_delay(&self) -> Option<f64> {
        let mut d = self.delays.clone();
        d.sort_unstable();
        let n = d.len();
        match n {
            0 => None,
            _ if n % 2 == 1 => d.get(n / 2).map(|&v| v as f64),
            _ => Some(0.5 * (d[n / 2 - 1] + d[n / 2]) as f64),
        }
    }

    /// As JSON.
    pub fn to_json(&self) -> Value {
        let c = |c: &Counts| json!({"tp": c.tp, "fp": c.fp, "fn": c.fn_, "precision": c.precision(), "recall": c.recall(), "f1": c.f1()});
        json!({
            "match": format!("box centre within max({MATCH_MIN_PX} px, target's larger side) of the target's centre"),
            "frames": self.frames,
            "target_free_frames": self.target_free_frames,
            "per_frame": c(&self.per_frame),
            "per_frame_false_alarms_per_1000_frames": self.per_frame_fa_per_1000(),
            "tracks": c(&self.tracks),
            "alarms": self.alarms,
            "false_alarms": self.false_alarms,
            "alarm_precision": ratio(self.alarms - self.false_alarms, self.alarms),
            "track_false_alarms_per_1000_frames": self.track_fa_per_1000(),
            "targets": self.targets,
            "targets_alarmed": self.targets_alarmed,
            "target_alarm_recall": ratio(self.targets_alarmed, self.targets),
            "recall_lost_share": self.recall_lost(),
            "median_alarm_delay_frames": self.median_delay().map_or(Value::Null, f64_value),
            "alarm_delays_frames": self.delays,
        })
    }
}

/// Evaluate `records` (each with the truth of its frame, None for frames
/// the annotations do not list, which are skipped).
pub fn evaluate(records: &[(FrameRecord, Option<&TruthFrame>)]) -> AlarmReport {
    let mut r = AlarmReport::default();
    // First annotated frame of each target, and its alarm frame.
    let mut first: BTreeMap<TargetKey, i64> = BTreeMap::new();
    let mut alarmed: BTreeMap<TargetKey, i64> = BTreeMap::new();
    for (rec, truth) in records {
        let Some(tf) = truth else { continue };
        r.frames += 1;
        if tf.boxes.is_empty() {
            r.target_free_frames += 1;
        }
        let gt: Vec<[f64; 4]> = tf.boxes.iter().map(|b| b.1).collect();
        for (k, _) in &tf.boxes {
            let e = first.entry(*k).or_insert(tf.frame);
            *e = (*e).min(tf.frame);
        }
        let m = match_frame(&rec.detections, &gt);
        let tp = m.iter().flatten().count();
        r.per_frame.tp += tp;
        r.per_frame.fp += m.len() - tp;
        r.per_frame.fn_ += gt.len() - tp;
        let tb: Vec<([f64; 4], f64)> = rec.tracks.iter().map(|t| (t.1, t.2)).collect();
        let m = match_frame(&tb, &gt);
        let tp = m.iter().flatten().count();
        r.tracks.tp += tp;
        r.tracks.fp += m.len() - tp;
        r.tracks.fn_ += gt.len() - tp;
        for (t, j) in rec.tracks.iter().zip(&m) {
            if let Some((key, _)) = j.and_then(|j| tf.boxes.get(j)) {
                let e = alarmed.entry(*key).or_insert(tf.frame);
                *e = (*e).min(tf.frame);
            }
            if t.3 {
                r.alarms += 1;
                // A confirmation on a target, matched or not (two tracks on
                // one target are one alarm too many, but not a false one).
                if !gt.iter().any(|g| on_target(&t.1, g)) {
                    r.false_alarms += 1;
                }
            }
        }
    }
    r.targets = first.len();
    r.targets_alarmed = alarmed.len();
    r.delays = alarmed.iter().filter_map(|(k, &a)| first.get(k).map(|&f| a - f)).collect();
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_counted_sequence() {
        // One target (seq 0, track 5) in frames 1..=4 at x 20..23; a
        // detection on it in frames 1, 2, 4 and a false one in frame 0;
        // a track confirmed on it in frame 3 (alarm) and updated in 4, plus
        // a false track confirmed in frame 4.
        let g = |x: f64| [x, 10.0, x + 3.0, 13.0];
        let tf = |f: i64| TruthFrame {
            seq: 0,
            frame: f,
            boxes: if f >= 1 { vec![((0, 5), g(19.0 + f as f64))] } else { vec![] },
        };
        let truths: Vec<TruthFrame> = (0..5).map(tf).collect();
        let rec = |i: usize, dets: Vec<([f64; 4], f64)>, tracks: Vec<(u32, [f64; 4], f64, bool)>| FrameRecord {
            index: i,
            detections: dets,
            tracks,
        };
        let recs = vec![
            rec(0, vec![([60.0, 60.0, 63.0, 63.0], 0.4)], vec![]),
            rec(1, vec![(g(20.5), 0.5)], vec![]),
            rec(2, vec![(g(21.0), 0.5)], vec![]),
            rec(3, vec![], vec![(1, g(22.0), 0.5, true)]),
            rec(4, vec![(g(23.0), 0.6)], vec![(1, g(23.0), 0.5, false), (2, [90.0, 90.0, 93.0, 93.0], 0.4, true)]),
        ];
        let pairs: Vec<(FrameRecord, Option<&TruthFrame>)> = recs.into_iter().zip(truths.iter().map(Some)).collect();
        let r = evaluate(&pairs);
        assert_eq!((r.frames, r.target_free_frames), (5, 1));
        assert_eq!(r.per_frame, Counts { tp: 3, fp: 1, fn_: 1 });
        assert_eq!(r.tracks, Counts { tp: 2, fp: 1, fn_: 2 });
        assert_eq!((r.alarms, r.false_alarms, r.targets, r.targets_alarmed), (2, 1, 1, 1));
        assert_eq!(r.delays, [2]);
        assert_eq!(r.per_frame_fa_per_1000(), 200.0);
        assert_eq!(r.track_fa_per_1000(), 200.0);
        // per-frame recall 3/4, track recall 2/4: a third lost.
        assert!((r.recall_lost() - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.median_delay(), Some(2.0));
    }

    #[test]
    fn matching_is_one_to_one_best_score_first() {
        let t = [[10.0, 10.0, 13.0, 13.0]];
        let m = match_frame(&[([10.0, 10.0, 13.0, 13.0], 0.4), ([11.0, 10.0, 14.0, 13.0], 0.9)], &t);
        assert_eq!(m, [None, Some(0)]);
        // 8 px radius for a 3 px target: 8 px off matches, 9 px does not.
        assert!(on_target(&[18.0, 10.0, 21.0, 13.0], &t[0]));
        assert!(!on_target(&[19.0, 10.0, 22.0, 13.0], &t[0]));
    }
}
