//! PAQI: priority-guided anchor query injection (spec section 4).
//!
//! Peaks are always computed: K times the argmax of the not-yet-suppressed
//! cells (ties: smallest row-major index), then a square window of
//! half-width `radius` is suppressed. The gate accepts P when max(P) >=
//! gate_max, the normalized entropy <= gate_entropy and (K >= 2) top1/top2
//! of the *selected* peaks >= gate_ratio. Accepted peaks become K*R anchor
//! queries: box (x, y, w_r, h_r), reference inverse_sigmoid(box), content
//! anchor_embed[m*R + r] + type_embed[0].
//!
//! [`TemporalPriority`] (issue 19, the paper's future work; off by default)
//! adds two caller-driven changes, both confined to this stage: the peaks
//! may be taken on a blend of this frame's map with the previous frame's,
//! and grid cells (confirmed tracks' predicted centres) may take the slots
//! of the lowest-ranked peaks, as anchors built exactly like a peak's.

use crate::mem::Buf;

use super::decoder::inverse_sigmoid;

use super::weights::TensorStore;
use super::{fit, shape_err, Buffers, Taps};
use crate::error::{InferError, LoadError};
use crate::format::limits::MAX_PAQI;
use crate::format::{ModelConfig, PaqiConfig};

/// One selected peak.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Peak {
    /// Grid row u and column v.
    pub row: u32,
    pub col: u32,
    /// Normalized centre x = (v + 0.5) / Wp, y = (u + 0.5) / Hp.
    pub x: f32,
    pub y: f32,
    /// P at the peak.
    pub value: f32,
}

/// The gate's statistics and decision.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GateStats {
    pub max: f32,
    pub entropy: f32,
    /// top1/top2 of the selected peaks (infinity when K < 2).
    pub ratio: f32,
    pub accepted: bool,
}

/// Temporal priority for one frame (issue 19; the paper's future work):
/// inputs from the frames before, for PAQI only. The default, no anchors
/// and no blend, runs the spec's section 4 unchanged.
///
/// Both change PAQI's peak selection and nothing else: RPFM, the encoder
/// and the two-stage queries see this frame's own P (the model was trained
/// with RPFM on P_t alone, and RPFM reweights every feature every query
/// attends to, while PAQI only seeds K*R of the N_q queries, which the
/// decoder then refines or scores down). The workspace's buffers are
/// planned for N_d + K*R queries, so at most K slots are ever filled.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TemporalPriority<'a> {
    /// Extra anchors: priority-grid cells `[row u, col v]` (`u < Hp`,
    /// `v < Wp`; [`crate::Model::priority_cell`] maps a frame pixel to its
    /// cell), most important first. Each becomes an anchor exactly as a
    /// peak at that cell would (centre ((v + 0.5) / Wp, (u + 0.5) / Hp),
    /// the R size priors, inverse_sigmoid, the slot's learned content).
    /// A cell within the suppression window (`radius`, square) of a peak
    /// or anchor already kept is covered by it (that peak is then kept);
    /// otherwise it takes the slot of the lowest-ranked peak not kept,
    /// never the frame's top peak (a target the tracks do not know yet must
    /// still get its anchor), and cells beyond the free slots are ignored.
    /// The gate decides the frame's own peaks only: when it rejects, the
    /// cells take all K slots (from the lowest rank up), as they come from
    /// confirmed tracks, the evidence a flat map lacks.
    pub anchors: &'a [[u32; 2]],
    /// Blend the previous frame's priority map into this frame's before the
    /// peaks and the gate: P' = (1 - alpha) P_t + alpha P_{t-1}, with
    /// `(P_{t-1}, alpha)`, P_{t-1} of Hp * Wp finite values (the previous
    /// [`crate::Output::priority_map`], which stays this frame's own P_t),
    /// alpha in [0, 1]. Both maps are softmaxes, so P' sums to 1 and the
    /// gate's thresholds keep their meaning.
    pub blend: Option<(&'a [f32], f32)>,
}

impl TemporalPriority<'_> {
    /// Neither anchors nor a blend: the spec's PAQI.
    pub fn is_off(&self) -> bool {
        self.anchors.is_empty() && self.blend.is_none()
    }
}

/// Why [`TemporalPriority`] was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TemporalError {
    /// The model has no PAQI stage (no priority map, no anchor queries).
    NoPaqi,
    /// The previous map holds `got` values; the grid has `expected` cells.
    MapLength { expected: usize, got: usize },
    /// The previous map's value at `index` is not finite.
    MapValue { index: usize },
    /// alpha is not a number in [0, 1].
    Alpha,
    /// Anchor `index` names cell (`row`, `col`) outside the `rows` x `cols` grid.
    AnchorOutsideGrid { index: usize, row: u32, col: u32, rows: usize, cols: usize },
}

impl core::fmt::Display for TemporalError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::NoPaqi => write!(f, "temporal priority needs a model with PAQI"),
            Self::MapLength { expected, got } => {
                write!(f, "the previous priority map holds {got} values, the grid has {expected} cells")
            }
            Self::MapValue { index } => write!(f, "the previous priority map's value {index} is not finite"),
            Self::Alpha => write!(f, "the priority blend's alpha is not in [0, 1]"),
            Self::AnchorOutsideGrid { index, row, col, rows, cols } => {
                write!(f, "temporal anchor {index} at cell ({row}, {col}) is outside the {rows}x{cols} priority grid")
            }
        }
    }
}

impl core::error::Error for TemporalError {}

/// Cell `i` of the map whose value is `v`: v itself, or with `blend = (P_prev,
/// alpha)` (1 - alpha) v + alpha P_prev[i].
fn blended(v: f32, blend: Option<(&[f32], f32)>, i: usize) -> f32 {
    match blend {
        None => v,
        Some((q, a)) => (1.0 - a) * v + a * q.get(i).copied().unwrap_or(0.0),
    }
}

#[derive(Debug)]
pub(crate) struct Paqi<'w> {
    anchor_embed: Buf<'w, f32>, // [K*R, d]
    type_embed: Buf<'w, f32>,   // [d]
    size_priors: Buf<'w, f32>,  // [R, 2]
    cfg: PaqiConfig,
    grid: [usize; 2],
    d: usize,
}

impl<'w> Paqi<'w> {
    pub(crate) fn load(st: &mut TensorStore<'_, 'w>, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let (k, r, d) = (cfg.paqi.k, cfg.paqi.r, cfg.d_model);
        Ok(Self {
            anchor_embed: st.next_shaped(&[k * r, d])?.data,
            type_embed: st.next_shaped(&[1, d])?.data,
            size_priors: st.next_shaped(&[r, 2])?.data,
            cfg: cfg.paqi,
            grid: cfg.priority_grid,
            d,
        })
    }

    /// Greedy peaks and the gate. `suppressed` is [Hp*Wp] scratch.
    #[cfg(test)]
    pub(crate) fn peaks(&self, p: &[f32], suppressed: &mut [u8], peaks: &mut [Peak]) -> Result<GateStats, InferError> {
        self.peaks_blended(p, None, suppressed, peaks)
    }

    /// The peak at cell (u, v) holding `value` (spec section 4, step 3).
    fn peak_at(&self, u: usize, v: usize, value: f32) -> Peak {
        let [hp, wp] = self.grid;
        Peak { row: u as u32, col: v as u32, x: (v as f32 + 0.5) / wp as f32, y: (u as f32 + 0.5) / hp as f32, value }
    }

    /// Greedy peaks and the gate on P, or with `blend = (P_prev, alpha)` on
    /// (1 - alpha) P + alpha P_prev (never materialized: each cell is
    /// blended where it is read, so no buffer is needed).
    pub(crate) fn peaks_blended(
        &self,
        p: &[f32],
        blend: Option<(&[f32], f32)>,
        suppressed: &mut [u8],
        peaks: &mut [Peak],
    ) -> Result<GateStats, InferError> {
        let [hp, wp] = self.grid;
        let n = hp * wp;
        let p = fit!(p, ..n)?;
        let blend = match blend {
            Some((q, a)) => Some((fit!(q, ..n)?, a)),
            None => None,
        };
        let at = |i: usize, v: f32| blended(v, blend, i);
        let suppressed = fit!(mut suppressed, ..n)?;
        if peaks.len() != self.cfg.k {
            return Err(shape_err!("peaks (K)", self.cfg.k, peaks.len()).into());
        }
        suppressed.fill(0);
        let r = self.cfg.radius;
        for pk in peaks.iter_mut() {
            let mut best: Option<(usize, f32)> = None;
            for (i, (&v, &s)) in p.iter().zip(suppressed.iter()).enumerate() {
                let v = at(i, v);
                // Strictly greater keeps the smallest index on ties.
                if s == 0 && best.is_none_or(|(_, bv)| v > bv) {
                    best = Some((i, v));
                }
            }
            // K <= Hp*Wp is validated, but a window may cover the grid: then
            // repeat the last cell (never reached with the paper's sizes).
            let (i, v) = best.unwrap_or((0, p.first().map_or(0.0, |&v| at(0, v))));
            let (u, c) = (i / wp, i % wp);
            *pk = self.peak_at(u, c, v);
            for uu in u.saturating_sub(r)..=(u + r).min(hp - 1) {
                for vv in c.saturating_sub(r)..=(c + r).min(wp - 1) {
                    suppressed[uu * wp + vv] = 1;
                }
            }
        }
        let vals = p.iter().enumerate().map(|(i, &v)| at(i, v));
        let max = vals.clone().fold(f32::NEG_INFINITY, f32::max);
        // Entropy in f64: terms with p = 0 skipped.
        let h: f64 = vals.filter(|&v| v > 0.0).map(|v| -f64::from(v) * libm::log(f64::from(v))).sum();
        let entropy = (h / libm::log(n as f64)) as f32;
        let ratio = match peaks {
            [a, b, ..] => a.value / b.value,
            _ => f32::INFINITY,
        };
        let mut accepted = true;
        if self.cfg.gate {
            accepted = max >= self.cfg.gate_max && entropy <= self.cfg.gate_entropy;
            if self.cfg.k >= 2 {
                accepted = accepted && ratio >= self.cfg.gate_ratio;
            }
        }
        Ok(GateStats { max, entropy, ratio, accepted })
    }

    /// Write the R anchor queries of `pk` in slot `m` as queries
    /// `q..q + R` of `refs_unsig` ([n, 4], unsigmoided) and `contents`
    /// ([n, d]).
    fn anchor(
        &self,
        m: usize,
        pk: &Peak,
        q: usize,
        refs_unsig: &mut [f32],
        contents: &mut [f32],
    ) -> Result<(), InferError> {
        let (rr, d) = (self.cfg.r, self.d);
        let refs_unsig = fit!(mut refs_unsig, q * 4..(q + rr) * 4)?;
        let contents = fit!(mut contents, q * d..(q + rr) * d)?;
        for r in 0..rr {
            let a = m * rr + r;
            let (w, h) = (self.size_priors[2 * r], self.size_priors[2 * r + 1]);
            let b = [pk.x, pk.y, w, h];
            for (o, v) in refs_unsig[r * 4..r * 4 + 4].iter_mut().zip(b) {
                *o = inverse_sigmoid(v);
            }
            let dst = &mut contents[r * d..(r + 1) * d];
            for ((o, e), t) in
                dst.iter_mut().zip(fit!(self.anchor_embed, a * d..(a + 1) * d)?).zip(self.type_embed.iter())
            {
                *o = e + t;
            }
        }
        Ok(())
    }

    /// Write the K*R injected references (unsigmoided) and contents.
    pub(crate) fn anchors(
        &self,
        peaks: &[Peak],
        refs_unsig: &mut [f32],
        contents: &mut [f32],
    ) -> Result<(), InferError> {
        let rr = self.cfg.r;
        for (m, pk) in peaks.iter().enumerate() {
            self.anchor(m, pk, m * rr, refs_unsig, contents)?;
        }
        Ok(())
    }

    /// The slots after temporal anchors (see [`TemporalPriority::anchors`]):
    /// `slots[m]` is Some(peak) for each slot m that injects, and the count
    /// of cells that took a slot of their own. `frame` is the frame's K
    /// peaks, `accepted` the gate's decision on them, `map` the map they
    /// were taken on (for the anchors' values).
    fn merge(
        &self,
        frame: &[Peak],
        accepted: bool,
        cells: &[[u32; 2]],
        map: impl Fn(usize) -> f32,
        slots: &mut [Option<Peak>; MAX_PAQI],
    ) -> usize {
        let wp = self.grid[1];
        let r = self.cfg.radius as u32;
        let k = frame.len().min(MAX_PAQI);
        let mut kept = [false; MAX_PAQI];
        for (s, pk) in slots.iter_mut().zip(frame) {
            *s = if accepted { Some(*pk) } else { None };
        }
        let window = |pk: &Peak, c: [u32; 2]| pk.row.abs_diff(c[0]).max(pk.col.abs_diff(c[1])) <= r;
        // An accepted frame keeps its top peak (slot 0).
        let first = usize::from(accepted);
        let mut own = 0;
        for &c in cells {
            if let Some(m) = (0..k).find(|&m| slots[m].is_some_and(|pk| window(&pk, c))) {
                kept[m] = true;
                continue;
            }
            let Some(m) = (first..k).rev().find(|&m| !kept[m]) else { break };
            let (u, v) = (c[0] as usize, c[1] as usize);
            slots[m] = Some(self.peak_at(u, v, map(u * wp + v)));
            kept[m] = true;
            own += 1;
        }
        own
    }
}

impl<'w> Paqi<'w> {
    /// Peaks and gate on `ws.prio_map`; when the gate accepts, the K*R
    /// anchor queries are appended after the `nd` two-stage queries (spec
    /// section 4). With `temporal` on (checked by the caller), the peaks
    /// and gate are taken on the blended map and the anchor cells take
    /// their slots. Returns the decoder's query count N_q and how many
    /// anchor cells took a slot of their own.
    pub(crate) fn inject(
        &self,
        ws: &mut Buffers,
        nd: usize,
        temporal: &TemporalPriority<'_>,
        taps: &mut Taps<'_>,
    ) -> Result<(usize, usize), InferError> {
        let d = self.d;
        let (g, n_inj, own) = if temporal.is_off() {
            let g = self.peaks_blended(&ws.prio_map, None, &mut ws.suppressed, &mut ws.peaks)?;
            let n_inj = if g.accepted { ws.peaks.len() * self.cfg.r } else { 0 };
            if g.accepted {
                self.anchors(&ws.peaks, fit!(mut ws.ref_unsig, nd * 4..)?, fit!(mut ws.tgt, nd * d..)?)?;
            }
            (g, n_inj, 0)
        } else {
            let g = self.peaks_blended(&ws.prio_map, temporal.blend, &mut ws.suppressed, &mut ws.peaks)?;
            let p = &ws.prio_map;
            let map = |i: usize| blended(p.get(i).copied().unwrap_or(0.0), temporal.blend, i);
            let mut slots = [None; MAX_PAQI];
            let own = self.merge(&ws.peaks, g.accepted, temporal.anchors, map, &mut slots);
            let mut q = nd;
            for (m, pk) in slots.iter().enumerate().take(ws.peaks.len()) {
                if let Some(pk) = pk {
                    self.anchor(m, pk, q, &mut ws.ref_unsig, &mut ws.tgt)?;
                    q += self.cfg.r;
                }
            }
            (g, q - nd, own)
        };
        ws.gate = g;
        if taps.on() {
            let k = ws.peaks.len();
            let mut pk = [0.0f32; 3 * MAX_PAQI];
            for (i, p) in ws.peaks.iter().enumerate() {
                pk[3 * i..3 * i + 3].copy_from_slice(&[p.x, p.y, p.value]);
            }
            taps.i64("paqi.accepted", &[], &[i64::from(g.accepted)]);
            taps.f32("paqi.peaks", &[k, 3], &pk[..3 * k]);
            taps.f32("paqi.gate_stats", &[3], &[g.max, g.entropy, g.ratio]);
            taps.f32("paqi.refpoints_unsig", &[n_inj, 4], fit!(ws.ref_unsig, nd * 4..(nd + n_inj) * 4)?);
        }
        Ok((nd + n_inj, own))
    }

    /// Check `t` against this model's grid (before anything runs).
    pub(crate) fn check_temporal(&self, t: &TemporalPriority<'_>) -> Result<(), TemporalError> {
        let [rows, cols] = self.grid;
        if let Some((q, a)) = t.blend {
            if !(0.0..=1.0).contains(&a) {
                return Err(TemporalError::Alpha);
            }
            if q.len() != rows * cols {
                return Err(TemporalError::MapLength { expected: rows * cols, got: q.len() });
            }
            if let Some(index) = q.iter().position(|v| !v.is_finite()) {
                return Err(TemporalError::MapValue { index });
            }
        }
        for (index, &[row, col]) in t.anchors.iter().enumerate() {
            if row as usize >= rows || col as usize >= cols {
                return Err(TemporalError::AnchorOutsideGrid { index, row, col, rows, cols });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::excessive_precision)] // the reference's values as it printed them
mod tests {
    use super::{Paqi, Peak};
    use crate::format::PaqiConfig;
    use alloc::vec;

    // From the PyTorch reference's `_paqi_peaks` (golden-tests/reference/
    // model_unit_values.py): a 6x6 map with a tie between (0, 0) and
    // (0, 5), a runner-up inside (0, 0)'s window, K 3, radius 1.
    const P: [f32; 36] = [
        0.1904761791229248,
        0.18095237016677856,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.1904761791229248,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.0476190447807312,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.0952380895614624,
        0.00952380895614624,
        0.00952380895614624,
        0.00952380895614624,
    ];
    const PEAKS_XYV: [f32; 9] = [
        0.0833333358168602,
        0.0833333358168602,
        0.1904761791229248,
        0.9166666865348816,
        0.0833333358168602,
        0.1904761791229248,
        0.4166666567325592,
        0.9166666865348816,
        0.0952380895614624,
    ];
    const STATS: [f32; 3] = [0.1904761791229248, 0.7489822506904602, 1.0];
    const Q: [f32; 36] = [
        0.21052631735801697,
        0.20000000298023224,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.10526315867900848,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.05263157933950424,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
        0.10526315867900848,
        0.010526316240429878,
        0.010526316240429878,
        0.010526316240429878,
    ];
    const Q_PEAKS_XYV: [f32; 9] = [
        0.0833333358168602,
        0.0833333358168602,
        0.21052631735801697,
        0.9166666865348816,
        0.0833333358168602,
        0.10526315867900848,
        0.4166666567325592,
        0.9166666865348816,
        0.10526315867900848,
    ];
    const Q_STATS: [f32; 3] = [0.21052631735801697, 0.7715451121330261, 2.0];

    fn paqi() -> Paqi<'static> {
        use crate::mem::Buf;
        let cfg = PaqiConfig { k: 3, r: 1, radius: 1, ..PaqiConfig::default() };
        let none = || Buf::Borrowed(&[]);
        Paqi { anchor_embed: none(), type_embed: none(), size_priors: none(), cfg, grid: [6, 6], d: 0 }
    }

    fn check(p: &[f32], uv: [(u32, u32); 3], xyv: &[f32; 9], stats: &[f32; 3], accepted: bool) {
        let (mut sup, mut peaks) = ([0u8; 36], [Peak::default(); 3]);
        let g = paqi().peaks(p, &mut sup, &mut peaks).unwrap_or_else(|e| unreachable!("{e}"));
        for (i, pk) in peaks.iter().enumerate() {
            assert_eq!((pk.row, pk.col), uv[i], "peak {i}");
            assert_eq!([pk.x, pk.y, pk.value], xyv[3 * i..3 * i + 3], "peak {i}");
        }
        assert_eq!(g.max, stats[0]);
        assert!((g.entropy - stats[1]).abs() <= 1e-6, "entropy {} vs {}", g.entropy, stats[1]);
        assert_eq!(g.ratio, stats[2]);
        assert_eq!(g.accepted, accepted);
    }

    #[test]
    fn peaks_break_ties_to_the_smaller_index_and_suppress_a_square_window() {
        // Equal top peaks: ratio 1 < 1.05, the gate rejects.
        check(&P, [(0, 0), (0, 5), (5, 2)], &PEAKS_XYV, &STATS, false);
    }

    #[test]
    fn the_gate_accepts_a_clear_first_peak() {
        // (0, 5) halved: ratio 2, and (0, 5) ties (5, 2) for second place.
        check(&Q, [(0, 0), (0, 5), (5, 2)], &Q_PEAKS_XYV, &Q_STATS, true);
    }

    /// A 4x4 map: 0.05 everywhere but `hot` (0.25); `cold` as P_prev:
    /// 0.04 everywhere but cell 10 (0.40). Both sum to 1.
    fn maps() -> ([f32; 16], [f32; 16]) {
        let (mut p, mut q) = ([0.05f32; 16], [0.04f32; 16]);
        p[5] = 0.25;
        q[10] = 0.40;
        (p, q)
    }

    fn paqi4() -> Paqi<'static> {
        use crate::mem::Buf;
        let cfg = PaqiConfig { k: 2, r: 1, radius: 0, ..PaqiConfig::default() };
        let none = || Buf::Borrowed(&[]);
        Paqi { anchor_embed: none(), type_embed: none(), size_priors: none(), cfg, grid: [4, 4], d: 0 }
    }

    #[test]
    fn the_blend_is_taken_cell_by_cell_before_peaks_and_gate() {
        let (p, q) = maps();
        let (mut sup, mut peaks) = ([0u8; 16], [Peak::default(); 2]);
        // alpha 0.25, by hand: cell 5 = 0.75 * 0.25 + 0.25 * 0.04 = 0.1975,
        // cell 10 = 0.75 * 0.05 + 0.25 * 0.40 = 0.1375, the rest 0.0475;
        // entropy -(sum p ln p) / ln 16 = 0.944763, ratio 1.436364.
        let g =
            paqi4().peaks_blended(&p, Some((&q, 0.25)), &mut sup, &mut peaks).unwrap_or_else(|e| unreachable!("{e}"));
        assert_eq!([(peaks[0].row, peaks[0].col), (peaks[1].row, peaks[1].col)], [(1, 1), (2, 2)]);
        assert!((peaks[0].value - 0.1975).abs() < 1e-6 && (peaks[1].value - 0.1375).abs() < 1e-6, "{peaks:?}");
        assert!((g.max - 0.1975).abs() < 1e-6 && (g.entropy - 0.944_763).abs() < 1e-5, "{g:?}");
        assert!((g.ratio - 1.436_364).abs() < 1e-5, "{g:?}");
        // alpha 0.75: the previous frame's peak wins: cell 10 = 0.25 * 0.05
        // + 0.75 * 0.40 = 0.3125, cell 5 = 0.0925; entropy 0.888283.
        let g =
            paqi4().peaks_blended(&p, Some((&q, 0.75)), &mut sup, &mut peaks).unwrap_or_else(|e| unreachable!("{e}"));
        assert_eq!([(peaks[0].row, peaks[0].col), (peaks[1].row, peaks[1].col)], [(2, 2), (1, 1)]);
        assert!((peaks[0].value - 0.3125).abs() < 1e-6 && (peaks[1].value - 0.0925).abs() < 1e-6, "{peaks:?}");
        assert!((g.entropy - 0.888_283).abs() < 1e-5 && (g.ratio - 3.378_378).abs() < 1e-5, "{g:?}");
        // alpha 0 is the unblended map, bit for bit.
        let mut plain = [Peak::default(); 2];
        let g0 = paqi4().peaks(&p, &mut sup, &mut plain).unwrap_or_else(|e| unreachable!("{e}"));
        let g =
            paqi4().peaks_blended(&p, Some((&q, 0.0)), &mut sup, &mut peaks).unwrap_or_else(|e| unreachable!("{e}"));
        assert_eq!((g, peaks), (g0, plain));
        assert!((g0.entropy - 0.935_362).abs() < 1e-5, "{g0:?}");
    }

    /// (row, col) of the filled slots after merging `cells`.
    fn merged(accepted: bool, cells: &[[u32; 2]]) -> (std::vec::Vec<Option<(u32, u32)>>, usize) {
        // The frame's peaks of `Q` (K 3, radius 1): (0, 0), (0, 5), (5, 2).
        let frame = [(0, 0), (0, 5), (5, 2)].map(|(u, v)| Peak { row: u, col: v, ..Peak::default() });
        let mut slots = [None; super::MAX_PAQI];
        let own = paqi().merge(&frame, accepted, cells, |i| i as f32, &mut slots);
        (slots[..3].iter().map(|s| s.map(|p| (p.row, p.col))).collect(), own)
    }

    #[test]
    fn anchor_cells_take_the_lowest_free_slots_unless_covered() {
        // (0, 1) is in (0, 0)'s window; (3, 3) takes slot 2 from (5, 2);
        // (3, 4) is then in (3, 3)'s window; (1, 5) keeps (0, 5); (5, 0)
        // finds no free slot (slot 0 is the frame's top peak's).
        let (s, own) = merged(true, &[[0, 1], [3, 3], [3, 4], [1, 5], [5, 0]]);
        assert_eq!((s, own), (vec![Some((0, 0)), Some((0, 5)), Some((3, 3))], 1));
        // (4, 4) takes slot 2, (2, 2) slot 1; (0, 1) is covered by the top peak.
        let (s, own) = merged(true, &[[4, 4], [2, 2], [0, 1]]);
        assert_eq!((s, own), (vec![Some((0, 0)), Some((2, 2)), Some((4, 4))], 2));
        // More uncovered cells than free slots: (5, 5) is left out rather
        // than taking the frame's top peak's slot.
        let (s, own) = merged(true, &[[3, 3], [2, 0], [5, 5]]);
        assert_eq!((s, own), (vec![Some((0, 0)), Some((2, 0)), Some((3, 3))], 2));
        // A cell covered by a peak keeps it from being replaced: (5, 3)
        // keeps (5, 2), so (3, 3) takes slot 1.
        let (s, own) = merged(true, &[[5, 3], [3, 3]]);
        assert_eq!((s, own), (vec![Some((0, 0)), Some((3, 3)), Some((5, 2))], 1));
        // The gate rejected the frame's peaks: cells fill from slot K-1 down,
        // all K slots, and no frame peak covers anything.
        let (s, own) = merged(false, &[[0, 1], [3, 3], [5, 5], [2, 0]]);
        assert_eq!((s, own), (vec![Some((5, 5)), Some((3, 3)), Some((0, 1))], 3));
        let (s, own) = merged(false, &[]);
        assert_eq!((s, own), (vec![None, None, None], 0));
        // The anchor's value is the map's at its cell (here the index).
        let frame = [Peak::default(); 3];
        let mut slots = [None; super::MAX_PAQI];
        paqi().merge(&frame, false, &[[2, 3]], |i| i as f32 * 0.5, &mut slots);
        let a = slots[2].unwrap_or_default();
        assert_eq!((a.row, a.col, a.x, a.y, a.value), (2, 3, 3.5 / 6.0, 2.5 / 6.0, 7.5));
    }

    #[test]
    fn a_short_peak_buffer_is_a_named_error() {
        let (mut sup, mut peaks) = ([0u8; 36], [Peak::default(); 2]);
        let e = paqi().peaks(&P, &mut sup, &mut peaks).err();
        assert!(
            matches!(e, Some(crate::InferError::Kernel(crate::KernelError::Shape { expected: 3, got: 2, .. }))),
            "{e:?}"
        );
    }
}
