//! Multi-target tracking for the warning mode (issue 19): per-frame
//! detections in, tracks and alarm / update / lost events out.
//!
//! A UAV warning does not come from one frame: a target is confirmed when it
//! is seen `k` times within the last `n` frames along a physically plausible
//! path, and a track ends after `m` frames without a detection. Each track is
//! a constant-velocity Kalman filter on the box centre in image coordinates
//! (state `[cx, cy, vx, vy]`, pixels and pixels per frame; the box size is
//! smoothed separately, since it carries little motion information for 2-20
//! px targets).
//!
//! Association gates every (track, detection) pair by the squared
//! Mahalanobis distance of the detection's centre under the track's
//! predicted covariance, with a measurement noise that grows with the box
//! (so the gate is a distance scaled to the box and to the prediction's
//! uncertainty); overlapping boxes (IoU at least [`TrackerConfig::gate_iou`])
//! are also admitted. IoU alone cannot associate a 3 px target that moves 4
//! px per frame: its boxes never overlap. Pairs are then assigned greedily,
//! cheapest first (ties: lower track slot, then lower detection index).
//!
//! Everything is fixed-capacity: at most `N` tracks (a `heapless::Vec`), the
//! filter in `nalgebra` fixed-size matrices on the stack, events handed to a
//! callback. [`Tracker::update`] allocates nothing, never panics, and its
//! result depends only on its inputs (f32 arithmetic in a fixed order).

use heapless::Vec as HVec;
use nalgebra::{Matrix2, Matrix2x4, Matrix4, Vector2, Vector4};

/// Coordinates beyond this magnitude (pixels) are not from any frame: such a
/// detection is ignored, so that squares of coordinates stay finite in f32.
pub const MAX_COORD: f32 = 1.0e6;

/// Tracker parameters. [`TrackerConfig::default`] documents each default
/// and its reason.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerConfig {
    /// Detections scoring below this are ignored (0.3: `gaze-detr detect`'s
    /// default threshold, so tracks see what a per-frame user would).
    pub min_score: f32,
    /// An unmatched detection starts a track only with at least this score
    /// (0.3: the same as `min_score`; raising it keeps weak clutter from
    /// occupying track slots while still letting weak detections extend
    /// existing tracks).
    pub birth_score: f32,
    /// `k`: hits needed within the last `confirm_window` frames to confirm a
    /// track and raise its alarm (3: a random false detection recurring at
    /// the same predicted place three times in five frames is rare, and a
    /// real target detected in most frames is confirmed on its 3rd frame).
    pub confirm_hits: u8,
    /// `n`: the window of `confirm_hits`, 1..=32 frames (5: tolerates two
    /// missed detections while a target is being confirmed).
    pub confirm_window: u8,
    /// `m`: a track is deleted after this many consecutive frames without a
    /// detection (3: a target hidden for two frames, e.g. behind a tree or
    /// missed by the detector, keeps its track and identity; a target gone
    /// for good is reported lost on the 3rd frame).
    pub max_misses: u8,
    /// Gate on the squared Mahalanobis distance of a detection's centre
    /// from the predicted centre (13.8: the 99.9 % quantile of chi-square
    /// with 2 degrees of freedom, so a track's own detection is rejected
    /// once in a thousand frames).
    pub gate_chi2: f32,
    /// A pair whose boxes overlap at least this much is admitted whatever
    /// its distance (0.3: large boxes whose centres jitter by more than the
    /// gate but plainly cover the same object).
    pub gate_iou: f32,
    /// Smallest standard deviation of a detection's centre, pixels (1.0:
    /// the box regression of 2-20 px targets is rarely better than a
    /// pixel, and a zero noise would make the gate of a tiny box vanish).
    pub meas_sigma_min: f32,
    /// Standard deviation of a detection's centre as a fraction of its
    /// larger side (0.15: centres of larger boxes wander with their shape;
    /// with `meas_sigma_min` this scales the gate to the box).
    pub meas_sigma_frac: f32,
    /// Standard deviation of the acceleration, pixels per frame squared
    /// (0.5: constant velocity with jitter and slow turns; the camera's
    /// own jitter of a pixel or so is absorbed by `meas_sigma_min`).
    pub accel_sigma: f32,
    /// Standard deviation of the unknown velocity of a new track, pixels
    /// per frame (5.0: small UAVs cross a 640 px frame in a few seconds,
    /// 0.5-4 px per frame at 25-30 fps, fast ones up to about 11; a new
    /// track's second detection lands within its gate up to about 18 px away).
    pub init_speed_sigma: f32,
    /// Weight of a new measurement in the smoothed box size, 0..=1 (0.5:
    /// follows a target that grows or shrinks within two or three frames,
    /// halves the jitter of single boxes).
    pub size_smoothing: f32,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            min_score: 0.3,
            birth_score: 0.3,
            confirm_hits: 3,
            confirm_window: 5,
            max_misses: 3,
            gate_chi2: 13.8,
            gate_iou: 0.3,
            meas_sigma_min: 1.0,
            meas_sigma_frac: 0.15,
            accel_sigma: 0.5,
            init_speed_sigma: 5.0,
            size_smoothing: 0.5,
        }
    }
}

/// Why a [`TrackerConfig`] was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackerConfigError {
    /// `confirm_window` is 0 or more than 32, or `confirm_hits` is 0 or
    /// more than `confirm_window`.
    Confirmation,
    /// `max_misses` is 0.
    Misses,
    /// A float parameter is not finite or out of its range (named).
    Parameter(&'static str),
}

impl core::fmt::Display for TrackerConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Confirmation => f.write_str("confirmation needs 1 <= hits <= window <= 32"),
            Self::Misses => f.write_str("max_misses must be at least 1"),
            Self::Parameter(p) => write!(f, "tracker parameter {p} is not finite or out of range"),
        }
    }
}

impl TrackerConfig {
    /// Check the ranges: scores within 0..=1, noises and the gate positive
    /// and finite, `1 <= confirm_hits <= confirm_window <= 32`,
    /// `max_misses >= 1`.
    pub fn validate(&self) -> Result<(), TrackerConfigError> {
        if self.confirm_window == 0
            || self.confirm_window > 32
            || self.confirm_hits == 0
            || self.confirm_hits > self.confirm_window
        {
            return Err(TrackerConfigError::Confirmation);
        }
        if self.max_misses == 0 {
            return Err(TrackerConfigError::Misses);
        }
        let unit = |v: f32| v.is_finite() && (0.0..=1.0).contains(&v);
        let positive = |v: f32| v.is_finite() && v > 0.0 && v <= MAX_COORD;
        let checks: [(&'static str, bool); 9] = [
            ("min_score", unit(self.min_score)),
            ("birth_score", unit(self.birth_score)),
            ("gate_chi2", positive(self.gate_chi2)),
            ("gate_iou", self.gate_iou.is_finite() && self.gate_iou > 0.0 && self.gate_iou <= 1.0),
            ("meas_sigma_min", positive(self.meas_sigma_min)),
            ("meas_sigma_frac", self.meas_sigma_frac.is_finite() && (0.0..=10.0).contains(&self.meas_sigma_frac)),
            ("accel_sigma", positive(self.accel_sigma)),
            ("init_speed_sigma", positive(self.init_speed_sigma)),
            ("size_smoothing", unit(self.size_smoothing) && self.size_smoothing > 0.0),
        ];
        for (name, ok) in checks {
            if !ok {
                return Err(TrackerConfigError::Parameter(name));
            }
        }
        Ok(())
    }
}

/// One detection given to the tracker.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// x0, y0, x1, y1 in frame pixels (as [`crate::Detection::bbox`]).
    pub bbox: [f32; 4],
    /// Detection score in 0..=1.
    pub score: f32,
}

impl Observation {
    /// The engine's detection as an observation.
    pub fn from_detection(d: &crate::Detection) -> Self {
        Self { bbox: d.bbox, score: d.score }
    }

    /// Centre and size, or None when the box or score is unusable (not
    /// finite, beyond [`MAX_COORD`]). Reversed corners are put in order.
    fn centre_size(&self) -> Option<([f32; 2], [f32; 2])> {
        let [a, b, c, d] = self.bbox;
        let ok = |v: f32| v.is_finite() && v.abs() <= MAX_COORD;
        if !(ok(a) && ok(b) && ok(c) && ok(d) && self.score.is_finite()) {
            return None;
        }
        let (x0, x1) = if a <= c { (a, c) } else { (c, a) };
        let (y0, y1) = if b <= d { (b, d) } else { (d, b) };
        Some(([0.5 * (x0 + x1), 0.5 * (y0 + y1)], [x1 - x0, y1 - y0]))
    }
}

/// What happened to a track in a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    /// The track was confirmed in this frame: raise the alarm.
    Alarm,
    /// A confirmed track's estimate in a later frame (`matched` tells
    /// whether a detection supported it or it was predicted).
    Update,
    /// A confirmed track was deleted (its last estimate).
    Lost,
}

/// An event of a confirmed track. Tentative tracks never produce events.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Event {
    pub kind: EventKind,
    /// The track's id (unique within a tracker's life, from 1).
    pub track: u32,
    /// x0, y0, x1, y1 of the track's estimate in frame pixels.
    pub bbox: [f32; 4],
    /// The track's score: mean of its detections' scores.
    pub score: f32,
    /// A detection was associated with the track in this frame.
    pub matched: bool,
}

/// One track: the filter state and its bookkeeping.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Track {
    id: u32,
    /// [cx, cy, vx, vy].
    x: Vector4<f32>,
    p: Matrix4<f32>,
    /// Smoothed [w, h].
    size: [f32; 2],
    /// Bit i set: a hit i updates ago (bit 0: the latest update).
    history: u32,
    hits: u32,
    misses: u8,
    age: u32,
    score_sum: f32,
    confirmed: bool,
    /// Set during an update: associated with a detection in this update.
    matched: bool,
}

impl Track {
    /// The track's id.
    pub fn id(&self) -> u32 {
        self.id
    }
    /// Estimated centre [cx, cy] in pixels.
    pub fn centre(&self) -> [f32; 2] {
        [self.x[0], self.x[1]]
    }
    /// Estimated velocity [vx, vy] in pixels per frame.
    pub fn velocity(&self) -> [f32; 2] {
        [self.x[2], self.x[3]]
    }
    /// The centre the constant-velocity model predicts `dt` frames ahead,
    /// centre + dt * velocity (the position part of the filter's predict
    /// step x = F x), without changing the track; a non-finite or
    /// non-positive `dt` counts as 1, as in [`Tracker::update`]. For
    /// temporal priority: where the next frame should look.
    pub fn predicted_centre(&self, dt: f32) -> [f32; 2] {
        let dt = if dt.is_finite() && dt > 0.0 { dt.min(1.0e3) } else { 1.0 };
        [self.x[0] + dt * self.x[2], self.x[1] + dt * self.x[3]]
    }
    /// Estimated box x0, y0, x1, y1.
    pub fn bbox(&self) -> [f32; 4] {
        let [cx, cy] = self.centre();
        let [w, h] = self.size;
        [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h]
    }
    /// Mean score of the detections associated with it.
    pub fn score(&self) -> f32 {
        if self.hits == 0 {
            0.0
        } else {
            self.score_sum / self.hits as f32
        }
    }
    /// Confirmed (its alarm was raised).
    pub fn confirmed(&self) -> bool {
        self.confirmed
    }
    /// Detections associated with it so far.
    pub fn hits(&self) -> u32 {
        self.hits
    }
    /// Consecutive updates without a detection.
    pub fn misses(&self) -> u8 {
        self.misses
    }
    /// Updates since its birth (0 in its first frame).
    pub fn age(&self) -> u32 {
        self.age
    }
    /// Associated with a detection in the latest update.
    pub fn matched(&self) -> bool {
        self.matched
    }
}

/// Counters over a tracker's life.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TrackerStats {
    /// Updates run.
    pub updates: u64,
    /// Detections ignored as unusable (not finite, out of range).
    pub rejected: u64,
    /// Births refused because all `N` slots were taken.
    pub births_refused: u64,
    /// Tracks started.
    pub born: u64,
    /// Tracks confirmed (alarms raised).
    pub confirmed: u64,
}

/// A tracker of at most `N` tracks (tentative and confirmed together).
#[derive(Clone, Debug)]
pub struct Tracker<const N: usize> {
    cfg: TrackerConfig,
    tracks: HVec<Track, N>,
    next_id: u32,
    stats: TrackerStats,
}

/// Default capacity of the tracks of `gaze-detr watch` (32: a handful of
/// real targets plus tentative tracks of clutter; the demo model proposes
/// at most a few detections above the default threshold per frame).
pub const DEFAULT_CAPACITY: usize = 32;

/// Measurement matrix: the centre of the state.
fn h_matrix() -> Matrix2x4<f32> {
    Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)
}

/// IoU of two x0, y0, x1, y1 boxes (0 when either is empty).
pub fn iou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |r: [f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 && inter.is_finite() {
        inter / union
    } else {
        0.0
    }
}

impl<const N: usize> Tracker<N> {
    /// A tracker with `cfg` (checked by [`TrackerConfig::validate`]).
    pub fn new(cfg: TrackerConfig) -> Result<Self, TrackerConfigError> {
        cfg.validate()?;
        Ok(Self { cfg, tracks: HVec::new(), next_id: 1, stats: TrackerStats::default() })
    }

    /// Its configuration.
    pub fn config(&self) -> &TrackerConfig {
        &self.cfg
    }

    /// Live tracks, tentative and confirmed, oldest first.
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// Counters since creation.
    pub fn stats(&self) -> TrackerStats {
        self.stats
    }

    /// Forget every track (a new sequence); ids keep counting.
    pub fn clear(&mut self) {
        self.tracks.clear();
    }

    /// Standard deviation of a detection's centre for a box of `size`.
    fn meas_sigma(&self, size: [f32; 2]) -> f32 {
        (self.cfg.meas_sigma_frac * size[0].max(size[1])).max(self.cfg.meas_sigma_min)
    }

    /// Advance `t` by `dt` frames: x = F x, P = F P F' + Q, with Q the
    /// white-noise-acceleration covariance of a constant-velocity model.
    fn predict(cfg: &TrackerConfig, t: &mut Track, dt: f32) {
        let f = Matrix4::new(1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let q2 = cfg.accel_sigma * cfg.accel_sigma;
        let (a, b, c) = (0.25 * dt * dt * dt * dt * q2, 0.5 * dt * dt * dt * q2, dt * dt * q2);
        let q = Matrix4::new(a, 0.0, b, 0.0, 0.0, a, 0.0, b, b, 0.0, c, 0.0, 0.0, b, 0.0, c);
        t.x = f * t.x;
        t.p = f * t.p * f.transpose() + q;
    }

    /// Gating cost of observation `o` for predicted track `t`: the squared
    /// Mahalanobis distance of its centre, or None outside the gate.
    fn cost(&self, t: &Track, o: &Observation) -> Option<f32> {
        let (c, size) = o.centre_size()?;
        let s2 = {
            let s = self.meas_sigma(size);
            s * s
        };
        let h = h_matrix();
        let s = h * t.p * h.transpose() + Matrix2::new(s2, 0.0, 0.0, s2);
        let y = Vector2::new(c[0] - t.x[0], c[1] - t.x[1]);
        let d2 = s.try_inverse().map(|si| (y.transpose() * si * y)[0]).filter(|d| d.is_finite())?;
        if d2 <= self.cfg.gate_chi2 || iou(t.bbox(), o.bbox) >= self.cfg.gate_iou {
            Some(d2)
        } else {
            None
        }
    }

    /// Kalman update of `t` with observation `o` (Joseph form, which keeps
    /// P symmetric positive semi-definite in f32).
    fn correct(&self, t: &mut Track, o: &Observation) {
        let Some((c, size)) = o.centre_size() else { return };
        let s2 = {
            let s = self.meas_sigma(size);
            s * s
        };
        let h = h_matrix();
        let r = Matrix2::new(s2, 0.0, 0.0, s2);
        let s = h * t.p * h.transpose() + r;
        let Some(si) = s.try_inverse() else { return };
        let k = t.p * h.transpose() * si;
        let y = Vector2::new(c[0] - t.x[0], c[1] - t.x[1]);
        t.x += k * y;
        let ikh = Matrix4::identity() - k * h;
        let p = ikh * t.p * ikh.transpose() + k * r * k.transpose();
        t.p = 0.5 * (p + p.transpose());
        let a = self.cfg.size_smoothing;
        t.size = [t.size[0] + a * (size[0] - t.size[0]), t.size[1] + a * (size[1] - t.size[1])];
        t.history |= 1;
        t.hits = t.hits.saturating_add(1);
        t.score_sum += o.score.clamp(0.0, 1.0);
        t.misses = 0;
        t.matched = true;
    }

    /// A new tentative track on observation `o`.
    fn birth(&mut self, o: &Observation) -> bool {
        let Some((c, size)) = o.centre_size() else { return false };
        let s = self.meas_sigma(size);
        let v = self.cfg.init_speed_sigma;
        let t = Track {
            id: self.next_id,
            x: Vector4::new(c[0], c[1], 0.0, 0.0),
            p: Matrix4::from_diagonal(&Vector4::new(s * s, s * s, v * v, v * v)),
            size,
            history: 1,
            hits: 1,
            misses: 0,
            age: 0,
            score_sum: o.score.clamp(0.0, 1.0),
            confirmed: false,
            matched: true,
        };
        if self.tracks.push(t).is_err() {
            self.stats.births_refused += 1;
            return false;
        }
        self.next_id = self.next_id.wrapping_add(1).max(1);
        self.stats.born += 1;
        true
    }

    /// One frame: `dets` (any order; only the first detections of a slice
    /// sorted by score matter when slots run out), `dt` frames after the
    /// previous update (1 for consecutive frames, more when frames were
    /// dropped; a non-finite or non-positive `dt` counts as 1), and the
    /// frame's `width` and `height` in pixels (a coasting track whose
    /// predicted centre leaves the frame is deleted at once: the target
    /// flew out of view). `on_event` receives, in track order, an
    /// [`EventKind::Lost`] for each confirmed track deleted, an
    /// [`EventKind::Alarm`] for each track confirmed in this frame and an
    /// [`EventKind::Update`] for each other confirmed track.
    pub fn update(&mut self, dets: &[Observation], dt: f32, width: f32, height: f32, mut on_event: impl FnMut(Event)) {
        let dt = if dt.is_finite() && dt > 0.0 { dt.min(1.0e3) } else { 1.0 };
        self.stats.updates += 1;
        let cfg = self.cfg;
        for t in self.tracks.iter_mut() {
            Self::predict(&cfg, t, dt);
            t.history <<= 1;
            t.age = t.age.saturating_add(1);
            t.matched = false;
        }
        let usable = |o: &Observation| o.score >= cfg.min_score && o.centre_size().is_some();
        self.stats.rejected += dets.iter().filter(|o| o.centre_size().is_none()).count() as u64;

        // Greedy assignment, cheapest admitted pair first. `taken[i]` is the
        // detection index given to track slot i.
        let mut taken: [Option<usize>; N] = [None; N];
        loop {
            let mut best: Option<(f32, usize, usize)> = None;
            for (ti, t) in self.tracks.iter().enumerate() {
                if taken.get(ti).is_none_or(Option::is_some) {
                    continue;
                }
                for (di, o) in dets.iter().enumerate() {
                    if !usable(o) || taken.contains(&Some(di)) {
                        continue;
                    }
                    if let Some(c) = self.cost(t, o) {
                        if best.is_none_or(|(bc, _, _)| c < bc) {
                            best = Some((c, ti, di));
                        }
                    }
                }
            }
            let Some((_, ti, di)) = best else { break };
            if let Some(slot) = taken.get_mut(ti) {
                *slot = Some(di);
            }
        }
        for ti in 0..self.tracks.len() {
            let Some(Some(di)) = taken.get(ti).copied() else { continue };
            let (Some(o), Some(mut t)) = (dets.get(di).copied(), self.tracks.get(ti).copied()) else { continue };
            self.correct(&mut t, &o);
            if let Some(slot) = self.tracks.get_mut(ti) {
                *slot = t;
            }
        }

        // Misses, confirmation, deletion and the events, in track order.
        let window = if cfg.confirm_window >= 32 { u32::MAX } else { (1u32 << cfg.confirm_window) - 1 };
        let (w, h) =
            (if width.is_finite() { width } else { f32::MAX }, if height.is_finite() { height } else { f32::MAX });
        self.tracks.retain_mut(|t| {
            if !t.matched {
                t.misses = t.misses.saturating_add(1);
            }
            let [cx, cy] = [t.x[0], t.x[1]];
            let outside = !(cx >= 0.0 && cy >= 0.0 && cx <= w && cy <= h);
            let gone = t.misses >= cfg.max_misses || (!t.matched && outside) || !t.x.iter().all(|v| v.is_finite());
            let kind = if gone {
                t.confirmed.then_some(EventKind::Lost)
            } else if t.confirmed {
                Some(EventKind::Update)
            } else if (t.history & window).count_ones() >= u32::from(cfg.confirm_hits) {
                t.confirmed = true;
                self.stats.confirmed += 1;
                Some(EventKind::Alarm)
            } else {
                None
            };
            if let Some(kind) = kind {
                on_event(Event { kind, track: t.id, bbox: t.bbox(), score: t.score(), matched: t.matched });
            }
            if gone {
                return false;
            }
            true
        });

        // Births from the unassigned usable detections, in their order.
        for (di, o) in dets.iter().enumerate() {
            if o.score >= cfg.birth_score
                && usable(o)
                && !taken.contains(&Some(di))
                && self.birth(o)
                && cfg.confirm_hits == 1
            {
                // k = 1: a detection is its own confirmation.
                if let Some(t) = self.tracks.last_mut() {
                    t.confirmed = true;
                    self.stats.confirmed += 1;
                    on_event(Event {
                        kind: EventKind::Alarm,
                        track: t.id,
                        bbox: t.bbox(),
                        score: t.score(),
                        matched: true,
                    });
                }
            }
        }
    }

    /// End of the stream: every confirmed track is reported lost (in track
    /// order) and all tracks are forgotten.
    pub fn finish(&mut self, mut on_event: impl FnMut(Event)) {
        for t in self.tracks.iter().filter(|t| t.confirmed) {
            on_event(Event { kind: EventKind::Lost, track: t.id, bbox: t.bbox(), score: t.score(), matched: false });
        }
        self.tracks.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec;
    use std::vec::Vec;

    /// A `w` x `w` box centred at (cx, cy).
    fn det(cx: f32, cy: f32, w: f32, score: f32) -> Observation {
        Observation { bbox: [cx - 0.5 * w, cy - 0.5 * w, cx + 0.5 * w, cy + 0.5 * w], score }
    }

    fn tracker() -> Tracker<8> {
        match Tracker::new(TrackerConfig::default()) {
            Ok(t) => t,
            Err(e) => unreachable!("default config refused: {e}"),
        }
    }

    /// Run frames of detections through a fresh tracker on a 100 x 80
    /// frame; (frame, kind, track) of every event.
    fn run(frames: &[Vec<Observation>]) -> Vec<(usize, EventKind, u32)> {
        let mut t = tracker();
        let mut out = Vec::new();
        for (i, d) in frames.iter().enumerate() {
            t.update(d, 1.0, 100.0, 80.0, |e| out.push((i, e.kind, e.track)));
        }
        out
    }

    #[test]
    fn first_kalman_update_matches_a_hand_computation() {
        // Birth at (10, 10), box 4 px: sigma_m = max(0.15 * 4, 1) = 1, so
        // P0 = diag(1, 1, 25, 25). Predict by one frame (accel sigma 0.5,
        // q = 0.25): P_xx = 1 + 25 + q/4 = 26.0625, P_xv = 25 + q/2 =
        // 25.125. Update with the centre at x = 12: S = 27.0625,
        // K = (26.0625, 25.125) / 27.0625, innovation 2, so
        // x = 10 + 2 * 0.963049 = 11.926097, vx = 2 * 0.928406 = 1.856813;
        // y has zero innovation and stays 10, vy 0.
        let mut t = tracker();
        t.update(&[det(10.0, 10.0, 4.0, 0.5)], 1.0, 100.0, 80.0, |_| {});
        t.update(&[det(12.0, 10.0, 4.0, 0.7)], 1.0, 100.0, 80.0, |_| {});
        let tr = t.tracks()[0];
        assert!((tr.centre()[0] - 11.926_097).abs() < 1e-4, "{:?}", tr.centre());
        assert!((tr.velocity()[0] - 1.856_813).abs() < 1e-4, "{:?}", tr.velocity());
        assert!((tr.centre()[1] - 10.0).abs() < 1e-6 && tr.velocity()[1].abs() < 1e-6);
        // Posterior: P_xx = 26.0625 * 1 / 27.0625 = 0.963049.
        assert!((tr.p[(0, 0)] - 0.963_049).abs() < 1e-4, "{}", tr.p[(0, 0)]);
        assert!((tr.score() - 0.6).abs() < 1e-6);
        assert_eq!((tr.hits(), tr.misses(), tr.age(), tr.confirmed()), (2, 0, 1, false));
    }

    #[test]
    fn steady_target_alarms_on_its_third_frame_and_is_lost_three_frames_after_it_goes() {
        // 3 px target at 2 px per frame for 6 frames, then nothing.
        let mut frames: Vec<Vec<Observation>> =
            (0..6).map(|i| vec![det(20.0 + 2.0 * i as f32, 30.0, 3.0, 0.5)]).collect();
        frames.extend((0..4).map(|_| Vec::new()));
        let ev = run(&frames);
        use EventKind::*;
        let want = [
            (2, Alarm, 1),
            (3, Update, 1),
            (4, Update, 1),
            (5, Update, 1),
            (6, Update, 1),
            (7, Update, 1),
            (8, Lost, 1),
        ];
        assert_eq!(ev, want);
    }

    #[test]
    fn target_vanishing_for_two_frames_keeps_its_track() {
        // 4 px/frame (boxes of 3 px never overlap between frames: IoU 0);
        // frames 4 and 5 have no detection.
        let frames: Vec<Vec<Observation>> = (0..10)
            .map(|i| if i == 4 || i == 5 { vec![] } else { vec![det(10.0 + 4.0 * i as f32, 40.0, 3.0, 0.6)] })
            .collect();
        let mut t = tracker();
        let mut ev = Vec::new();
        for (i, d) in frames.iter().enumerate() {
            t.update(d, 1.0, 100.0, 80.0, |e| ev.push((i, e)));
            if i == 5 {
                // Coasted twice: predicted at about 10 + 4 * 5 = 30 (the
                // velocity estimate after 4 hits is close to 4).
                let c = t.tracks()[0].centre();
                assert!((c[0] - 30.0).abs() < 1.0, "{c:?}");
            }
        }
        assert!(ev.iter().all(|(_, e)| e.track == 1), "one identity throughout");
        assert!(!ev.iter().any(|(_, e)| e.kind == EventKind::Lost));
        let matched: Vec<(usize, bool)> = ev.iter().map(|(i, e)| (*i, e.matched)).collect();
        assert_eq!(matched, [(2, true), (3, true), (4, false), (5, false), (6, true), (7, true), (8, true), (9, true)]);
        assert_eq!(t.tracks().len(), 1);
    }

    #[test]
    fn crossing_targets_keep_their_ids() {
        // A from (10, 20) at +3 px/frame, B from (46, 24) at -3 px/frame:
        // they cross at x = 28 in frame 6, 4 px apart vertically.
        let a = |i: usize| det(10.0 + 3.0 * i as f32, 20.0, 4.0, 0.5);
        let b = |i: usize| det(46.0 - 3.0 * i as f32, 24.0, 4.0, 0.5);
        // B is listed first from frame 6 on, so a greedy-by-order
        // association would swap them.
        let frames: Vec<Vec<Observation>> =
            (0..12).map(|i| if i < 6 { vec![a(i), b(i)] } else { vec![b(i), a(i)] }).collect();
        let mut t = tracker();
        for d in &frames {
            t.update(d, 1.0, 100.0, 80.0, |_| {});
        }
        let tr = t.tracks();
        assert_eq!(tr.len(), 2);
        // Track 1 was born on A: at frame 11 A is at x = 43, moving right.
        assert_eq!(tr[0].id(), 1);
        assert!((tr[0].centre()[0] - 43.0).abs() < 0.5 && tr[0].velocity()[0] > 2.5, "{:?}", tr[0].centre());
        assert!((tr[1].centre()[0] - 13.0).abs() < 0.5 && tr[1].velocity()[0] < -2.5, "{:?}", tr[1].centre());
        assert_eq!(t.stats().born, 2);
    }

    #[test]
    fn target_at_the_border_is_tracked_and_lost_when_it_leaves() {
        // A 6 px target moving left at 3 px/frame to the left border:
        // centres 14.5, 11.5, ... -0.5; its boxes are clipped at x = 0 in
        // frames 4 and 5 ([0, 5.5] and [0, 2.5]: measured centres 2.75 and
        // 1.25), and it is gone from frame 6.
        let clip = |cx: f32| Observation { bbox: [(cx - 3.0).max(0.0), 37.0, cx + 3.0, 43.0], score: 0.6 };
        let mut frames: Vec<Vec<Observation>> = (0..6).map(|i| vec![clip(14.5 - 3.0 * i as f32)]).collect();
        frames.extend((0..3).map(|_| Vec::new()));
        let ev = run(&frames);
        use EventKind::*;
        // Confirmed at frame 2, followed while clipped; in frame 6 the
        // prediction (centre < 0) has left the frame: lost at once, not
        // after 3 misses.
        assert_eq!(ev, [(2, Alarm, 1), (3, Update, 1), (4, Update, 1), (5, Update, 1), (6, Lost, 1)]);
    }

    #[test]
    fn clutter_appearing_once_raises_nothing_and_is_forgotten() {
        let mut frames: Vec<Vec<Observation>> = (0..8).map(|i| vec![det(20.0 + i as f32, 20.0, 4.0, 0.5)]).collect();
        frames[3].push(det(80.0, 60.0, 3.0, 0.9));
        let mut t = tracker();
        let mut ev = Vec::new();
        let mut live = Vec::new();
        for (i, d) in frames.iter().enumerate() {
            t.update(d, 1.0, 100.0, 80.0, |e| ev.push((i, e.kind, e.track)));
            live.push(t.tracks().len());
        }
        assert!(ev.iter().all(|&(_, _, id)| id == 1), "{ev:?}");
        // Clutter's tentative track lives in frames 3, 4, 5 and is deleted
        // at its 3rd miss, in frame 6.
        assert_eq!(live, [1, 1, 1, 2, 2, 2, 1, 1]);
        assert_eq!(t.stats().born, 2);
        assert_eq!(t.stats().confirmed, 1);
    }

    #[test]
    fn low_scores_and_bad_boxes_are_ignored_and_capacity_is_a_hard_limit() {
        let mut t: Tracker<4> = match Tracker::new(TrackerConfig::default()) {
            Ok(t) => t,
            Err(e) => unreachable!("{e}"),
        };
        let mut dets: Vec<Observation> = (0..10).map(|i| det(10.0 * i as f32, 10.0, 3.0, 0.9)).collect();
        dets.push(det(50.0, 50.0, 3.0, 0.29));
        dets.push(Observation { bbox: [f32::NAN, 0.0, 1.0, 1.0], score: 0.9 });
        dets.push(Observation { bbox: [0.0, 0.0, 1.0e9, 1.0], score: 0.9 });
        t.update(&dets, 1.0, 100.0, 80.0, |_| unreachable!("no event in a first frame"));
        assert_eq!(t.tracks().len(), 4);
        let s = t.stats();
        assert_eq!((s.born, s.births_refused, s.rejected), (4, 6, 2));
        // The first four detections (the order given) got the slots.
        let xs: Vec<f32> = t.tracks().iter().map(|t| t.centre()[0]).collect();
        assert_eq!(xs, [0.0, 10.0, 20.0, 30.0]);
    }

    #[test]
    fn predicted_centre_is_where_the_next_coasting_update_puts_the_track() {
        // From the hand computation above: after two updates the track is
        // at x = 11.926097 with vx = 1.856813, so one frame ahead it
        // predicts 13.782910 and three frames ahead 17.496536; y stays 10.
        let mut t = tracker();
        t.update(&[det(10.0, 10.0, 4.0, 0.5)], 1.0, 100.0, 80.0, |_| {});
        t.update(&[det(12.0, 10.0, 4.0, 0.7)], 1.0, 100.0, 80.0, |_| {});
        let before = t.tracks()[0];
        let p1 = before.predicted_centre(1.0);
        assert!((p1[0] - 13.782_91).abs() < 1e-4 && (p1[1] - 10.0).abs() < 1e-6, "{p1:?}");
        let p3 = before.predicted_centre(3.0);
        assert!((p3[0] - 17.496_536).abs() < 1e-4, "{p3:?}");
        assert_eq!(before.predicted_centre(f32::NAN), p1, "a bad dt counts as 1, as in update");
        assert_eq!(t.tracks()[0], before, "predicting changes nothing");
        // A coasting update (no detection) moves the track exactly there.
        t.update(&[], 1.0, 100.0, 80.0, |_| {});
        assert_eq!(t.tracks()[0].centre(), p1);
    }

    #[test]
    fn dropped_frames_advance_the_prediction() {
        // 2 px/frame; frames 3 and 4 dropped: the update at frame 5 has dt 3
        // and the detection 6 px further is associated.
        let mut t = tracker();
        for i in 0..3 {
            t.update(&[det(10.0 + 2.0 * i as f32, 10.0, 3.0, 0.5)], 1.0, 100.0, 80.0, |_| {});
        }
        let mut kinds = Vec::new();
        t.update(&[det(20.0, 10.0, 3.0, 0.5)], 3.0, 100.0, 80.0, |e| kinds.push((e.kind, e.matched)));
        assert_eq!(kinds, [(EventKind::Update, true)]);
        assert_eq!(t.tracks().len(), 1);
    }

    #[test]
    fn configs_out_of_range_are_refused() {
        let d = TrackerConfig::default();
        assert_eq!(d.validate(), Ok(()));
        assert_eq!(TrackerConfig { confirm_hits: 6, ..d }.validate(), Err(TrackerConfigError::Confirmation));
        assert_eq!(TrackerConfig { confirm_window: 33, ..d }.validate(), Err(TrackerConfigError::Confirmation));
        assert_eq!(TrackerConfig { max_misses: 0, ..d }.validate(), Err(TrackerConfigError::Misses));
        assert_eq!(
            TrackerConfig { gate_chi2: f32::NAN, ..d }.validate(),
            Err(TrackerConfigError::Parameter("gate_chi2"))
        );
        assert_eq!(TrackerConfig { min_score: 1.5, ..d }.validate(), Err(TrackerConfigError::Parameter("min_score")));
        assert!(Tracker::<2>::new(TrackerConfig { size_smoothing: 0.0, ..d }).is_err());
    }

    #[test]
    fn iou_of_known_boxes() {
        assert_eq!(iou([0.0, 0.0, 2.0, 2.0], [1.0, 1.0, 3.0, 3.0]), 1.0 / 7.0);
        assert_eq!(iou([0.0, 0.0, 3.0, 3.0], [3.0, 0.0, 6.0, 3.0]), 0.0);
        assert_eq!(iou([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]), 0.0);
    }
}
