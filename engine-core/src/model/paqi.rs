//! PAQI: priority-guided anchor query injection (spec section 4).
//!
//! Peaks are always computed: K times the argmax of the not-yet-suppressed
//! cells (ties: smallest row-major index), then a square window of
//! half-width `radius` is suppressed. The gate accepts P when max(P) >=
//! gate_max, the normalized entropy <= gate_entropy and (K >= 2) top1/top2
//! of the *selected* peaks >= gate_ratio. Accepted peaks become K*R anchor
//! queries: box (x, y, w_r, h_r), reference inverse_sigmoid(box), content
//! anchor_embed[m*R + r] + type_embed[0].

use alloc::borrow::Cow;

use super::decoder::inverse_sigmoid;

use super::weights::TensorStore;
use super::{fit, shape_err, Buffers, Taps};
use crate::error::{InferError, LoadError};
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

#[derive(Debug)]
pub(crate) struct Paqi<'w> {
    anchor_embed: Cow<'w, [f32]>, // [K*R, d]
    type_embed: Cow<'w, [f32]>,   // [d]
    size_priors: Cow<'w, [f32]>,  // [R, 2]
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
    pub(crate) fn peaks(&self, p: &[f32], suppressed: &mut [u8], peaks: &mut [Peak]) -> Result<GateStats, InferError> {
        let [hp, wp] = self.grid;
        let n = hp * wp;
        let p = fit!(p, ..n)?;
        let suppressed = fit!(mut suppressed, ..n)?;
        if peaks.len() != self.cfg.k {
            return Err(shape_err!("peaks (K)", self.cfg.k, peaks.len()).into());
        }
        suppressed.fill(0);
        let r = self.cfg.radius;
        for pk in peaks.iter_mut() {
            let mut best: Option<(usize, f32)> = None;
            for (i, (&v, &s)) in p.iter().zip(suppressed.iter()).enumerate() {
                // Strictly greater keeps the smallest index on ties.
                if s == 0 && best.is_none_or(|(_, bv)| v > bv) {
                    best = Some((i, v));
                }
            }
            // K <= Hp*Wp is validated, but a window may cover the grid: then
            // repeat the last cell (never reached with the paper's sizes).
            let (i, v) = best.unwrap_or((0, p.first().copied().unwrap_or(0.0)));
            let (u, c) = (i / wp, i % wp);
            *pk = Peak {
                row: u as u32,
                col: c as u32,
                x: (c as f32 + 0.5) / wp as f32,
                y: (u as f32 + 0.5) / hp as f32,
                value: v,
            };
            for uu in u.saturating_sub(r)..=(u + r).min(hp - 1) {
                for vv in c.saturating_sub(r)..=(c + r).min(wp - 1) {
                    suppressed[uu * wp + vv] = 1;
                }
            }
        }
        let max = p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        // Entropy in f64: terms with p = 0 skipped.
        let h: f64 = p.iter().filter(|&&v| v > 0.0).map(|&v| -f64::from(v) * libm::log(f64::from(v))).sum();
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

    /// Write the K*R injected references (unsigmoided) and contents.
    pub(crate) fn anchors(
        &self,
        peaks: &[Peak],
        refs_unsig: &mut [f32],
        contents: &mut [f32],
    ) -> Result<(), InferError> {
        let (rr, d) = (self.cfg.r, self.d);
        let n = peaks.len() * rr;
        let refs_unsig = fit!(mut refs_unsig, ..n * 4)?;
        let contents = fit!(mut contents, ..n * d)?;
        for (m, pk) in peaks.iter().enumerate() {
            for r in 0..rr {
                let a = m * rr + r;
                let (w, h) = (self.size_priors[2 * r], self.size_priors[2 * r + 1]);
                let b = [pk.x, pk.y, w, h];
                for (o, v) in refs_unsig[a * 4..a * 4 + 4].iter_mut().zip(b) {
                    *o = inverse_sigmoid(v);
                }
                let dst = &mut contents[a * d..(a + 1) * d];
                for ((o, e), t) in dst.iter_mut().zip(&self.anchor_embed[a * d..(a + 1) * d]).zip(self.type_embed.iter()) {
                    *o = e + t;
                }
            }
        }
        Ok(())
    }
}

impl<'w> Paqi<'w> {
    /// Peaks and gate on `ws.prio_map`; when the gate accepts, the K*R
    /// anchor queries are appended after the `nd` two-stage queries (spec
    /// section 4). Returns the decoder's query count N_q.
    pub(crate) fn inject(&self, ws: &mut Buffers, nd: usize, taps: &mut Taps<'_>) -> Result<usize, InferError> {
        let g = self.peaks(&ws.prio_map, &mut ws.suppressed, &mut ws.peaks)?;
        ws.gate = g;
        let (n_inj, d) = (if g.accepted { ws.peaks.len() * self.cfg.r } else { 0 }, self.d);
        if g.accepted {
            self.anchors(&ws.peaks, fit!(mut ws.ref_unsig, nd * 4..)?, fit!(mut ws.tgt, nd * d..)?)?;
        }
        if taps.on() {
            let k = ws.peaks.len();
            let mut pk = [0.0f32; 3 * crate::format::limits::MAX_PAQI];
            for (i, p) in ws.peaks.iter().enumerate() {
                pk[3 * i..3 * i + 3].copy_from_slice(&[p.x, p.y, p.value]);
            }
            taps.i64("paqi.accepted", &[], &[i64::from(g.accepted)]);
            taps.f32("paqi.peaks", &[k, 3], &pk[..3 * k]);
            taps.f32("paqi.gate_stats", &[3], &[g.max, g.entropy, g.ratio]);
            taps.f32("paqi.refpoints_unsig", &[n_inj, 4], fit!(ws.ref_unsig, nd * 4..(nd + n_inj) * 4)?);
        }
        Ok(nd + n_inj)
    }
}

#[cfg(test)]
#[allow(clippy::excessive_precision)] // the reference's values as it printed them
mod tests {
    use super::{Paqi, Peak};
    use crate::format::PaqiConfig;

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
        let cfg = PaqiConfig { k: 3, r: 1, radius: 1, ..PaqiConfig::default() };
        let none = || alloc::borrow::Cow::Borrowed(&[][..]);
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
