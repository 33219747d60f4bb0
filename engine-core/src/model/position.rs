//! Everything that depends only on shapes (spec section 6): the sine
//! position embedding plus the level embedding, computed once at load and
//! kept by the model; the encoder reference points, the two-stage proposal grid with its validity
//! mask and the frequency table of the decoder's 4-d sine embedding, written
//! into the workspace's own buffers when it is built ([`write_tables`]),
//! so that a model loaded from a prepacked file allocates none of them.
//!
//! Values are computed in f64 and rounded once, which is at least as close
//! to the exact value as the reference's own f32 arithmetic.

#[cfg(feature = "alloc")]
use alloc::vec::Vec;
#[cfg(feature = "alloc")]
use core::f64::consts::PI;

use crate::mem::Buf;

use super::weights::PosSource;
use crate::error::LoadError;
use crate::format::limits::MAX_LEVELS;

/// Shape-only tables the model keeps.
#[derive(Debug)]
pub(crate) struct PositionPlan<'w> {
    /// [S, d]: sine embedding (pos_y then pos_x) + level_embed[l], row-major
    /// over tokens (level by level, row-major inside a level); a prepacked
    /// file stores it (`format::packed`), borrowed then.
    pub pos: Buf<'w, f32>,
    /// S: tokens over every level.
    pub tokens: usize,
    /// Level (H, W) and first token of each level.
    pub shapes: heapless::Vec<(usize, usize), MAX_LEVELS>,
    pub starts: heapless::Vec<usize, MAX_LEVELS>,
}

/// The workspace's shape-only tables (see [`write_tables`]).
pub(crate) struct Tables<'a> {
    /// [S, 2]: encoder reference points ((j + 0.5) / W_l, (i + 0.5) / H_l).
    pub enc_ref: &'a mut [f32],
    /// [S, 4]: proposals log(p / (1 - p)), +inf where invalid.
    pub proposals: &'a mut [f32],
    /// [S]: proposal validity, 1 where all four are in (0.01, 0.99), else 0.
    pub valid: &'a mut [u8],
    /// [d / 2]: temperature-10000 frequencies of the decoder sine embedding.
    pub dec_dim_t: &'a mut [f32],
}

/// Write the tables of levels `shapes` into `t`, whose slices the
/// workspace plan sized ([S, 2], [S, 4], [S], [d / 2]); writes nothing
/// past a slice's end and allocates nothing.
pub(crate) fn write_tables(shapes: &[(usize, usize)], t: Tables<'_>) {
    let Tables { enc_ref, proposals, valid, dec_dim_t } = t;
    let mut cells = enc_ref.chunks_exact_mut(2).zip(proposals.chunks_exact_mut(4)).zip(valid.iter_mut());
    for (l, &(h, w)) in shapes.iter().enumerate() {
        let wh = 0.05 * libm::pow(2.0, l as f64);
        for i in 0..h {
            for j in 0..w {
                let Some(((er, pr), ok_out)) = cells.next() else {
                    break;
                };
                // f32 exactly as the reference: (index + 0.5) / size.
                let rx = (j as f32 + 0.5) / w as f32;
                let ry = (i as f32 + 0.5) / h as f32;
                er.copy_from_slice(&[rx, ry]);
                let p = [f64::from(rx), f64::from(ry), wh, wh];
                let ok = p.iter().all(|&v| v > 0.01 && v < 0.99);
                *ok_out = u8::from(ok);
                for (o, v) in pr.iter_mut().zip(p) {
                    // The reference computes these in f32; `p` rounded to f32 first.
                    let v32 = f64::from(v as f32);
                    *o = if ok { libm::log(v32 / (1.0 - v32)) as f32 } else { f32::INFINITY };
                }
            }
        }
    }
    let npf = dec_dim_t.len();
    for (k, o) in dec_dim_t.iter_mut().enumerate() {
        *o = libm::pow(10000.0, (2 * (k / 2)) as f64 / npf as f64) as f32;
    }
}

#[cfg(feature = "alloc")]
/// DINO's PositionEmbeddingSineHW for an unpadded level: channel block
/// [pos_y | pos_x], each `npf` channels with sin at even and cos at odd
/// index, argument (i + 1) / (H + 1e-6) * 2pi / T^(2 floor(k/2) / npf).
fn sine_embed_level(h: usize, w: usize, npf: usize, temperature: f64, level_embed: &[f32], out: &mut Vec<f32>) {
    let dim_t: Vec<f64> = (0..npf).map(|k| libm::pow(temperature, (2 * (k / 2)) as f64 / npf as f64)).collect();
    let eps = 1e-6;
    for i in 0..h {
        let y = (i + 1) as f64 / (h as f64 + eps) * 2.0 * PI;
        for j in 0..w {
            let x = (j + 1) as f64 / (w as f64 + eps) * 2.0 * PI;
            for (part, v) in [(0usize, y), (1, x)] {
                for (k, dt) in dim_t.iter().enumerate() {
                    let a = v / dt;
                    let e = if k % 2 == 0 { libm::sin(a) } else { libm::cos(a) };
                    let c = part * npf + k;
                    let le = level_embed.get(c).copied().unwrap_or(0.0);
                    // The reference adds level_embed to the f32 embedding.
                    out.push(e as f32 + le);
                }
            }
        }
    }
}

#[cfg(feature = "alloc")]
fn oom(bytes: usize) -> LoadError {
    LoadError::OutOfMemory { bytes }
}

impl PositionPlan<'static> {
    /// `level_embed` is [L, d].
    #[cfg(test)]
    pub(crate) fn new(shapes: &[(usize, usize)], d: usize, temperature: f32, level_embed: &[f32]) -> Self {
        #[allow(clippy::unwrap_used)] // tests
        Self::build(shapes, d, temperature, PosSource::LevelEmbed(level_embed.to_vec())).unwrap()
    }
}

impl<'w> PositionPlan<'w> {
    /// The tables for levels of `shapes` (at most [`MAX_LEVELS`]), the
    /// position table computed from the level embedding or given (a
    /// prepacked file's, checked `[S, d]`).
    // Without `alloc` only a prepacked file's table is taken (the level
    // embedding's inputs stay unused).
    #[cfg_attr(not(feature = "alloc"), allow(unused_variables))]
    pub(crate) fn build(
        shapes: &[(usize, usize)],
        d: usize,
        temperature: f32,
        src: PosSource<'w>,
    ) -> Result<Self, LoadError> {
        const LEVELS: LoadError = LoadError::Config { what: "more feature levels than the engine supports" };
        let npf = d / 2;
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        #[cfg(feature = "alloc")]
        let mut pos = Vec::new();
        #[cfg(feature = "alloc")]
        if let PosSource::LevelEmbed(_) = src {
            pos.try_reserve_exact(s * d).map_err(|_| oom(s * d * core::mem::size_of::<f32>()))?;
        }
        let mut starts = heapless::Vec::new();
        let mut start = 0;
        for (l, &(h, w)) in shapes.iter().enumerate() {
            starts.push(start).map_err(|_| LEVELS)?;
            start += h * w;
            #[cfg(feature = "alloc")]
            if let PosSource::LevelEmbed(level_embed) = &src {
                let le = level_embed.get(l * d..(l + 1) * d).unwrap_or(&[]);
                sine_embed_level(h, w, npf, f64::from(temperature), le, &mut pos);
            }
        }
        let pos = match src {
            #[cfg(feature = "alloc")]
            PosSource::LevelEmbed(_) => Buf::Owned(pos),
            PosSource::Table(t) if t.len() == s * d => Buf::Borrowed(t),
            PosSource::Table(_) => {
                return Err(LoadError::Config { what: "the prepacked position table is not [S, d]" });
            }
        };
        let shapes = heapless::Vec::from_slice(shapes).map_err(|_| LEVELS)?;
        Ok(Self { pos, tokens: s, shapes, starts })
    }
}

/// DINO's gen_sineembed_for_position for 4-d boxes: row [2d] = emb(y) |
/// emb(x) | emb(w) | emb(h), each d/2 channels, sin at even / cos at odd k of
/// (v * 2pi) / dim_t[k].
pub(crate) fn sine_embed_boxes(boxes: &[f32], dim_t: &[f32], out: &mut [f32]) {
    let npf = dim_t.len();
    let two_pi = 2.0 * core::f32::consts::PI;
    for (b, row) in boxes.chunks_exact(4).zip(out.chunks_exact_mut(4 * npf)) {
        for (part, &coord) in [b[1], b[0], b[2], b[3]].iter().enumerate() {
            let v = coord * two_pi;
            let dst = &mut row[part * npf..(part + 1) * npf];
            for (k, (o, dt)) in dst.iter_mut().zip(dim_t).enumerate() {
                let a = v / dt;
                *o = if k % 2 == 0 { libm::sinf(a) } else { libm::cosf(a) };
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::excessive_precision)] // the reference's values as it printed them
mod tests {
    use super::{write_tables, PositionPlan, Tables};
    use std::vec;
    use std::vec::Vec;

    /// The workspace tables of levels `shapes` at width `d`:
    /// (enc_ref, proposals, valid, dec_dim_t).
    fn tables(shapes: &[(usize, usize)], d: usize) -> (Vec<f32>, Vec<f32>, Vec<u8>, Vec<f32>) {
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        let (mut e, mut p, mut v, mut t) = (vec![f32::NAN; s * 2], vec![f32::NAN; s * 4], vec![7; s], vec![0.0; d / 2]);
        write_tables(shapes, Tables { enc_ref: &mut e, proposals: &mut p, valid: &mut v, dec_dim_t: &mut t });
        (e, p, v, t)
    }

    // Values from the PyTorch reference (golden-tests/reference/
    // model_unit_values.py: `sine_position_embedding` + level_embed, DINO's
    // proposal grid), in float64.
    const POS: [f32; 56] = [
        1.5707955417606774e-06,
        -0.9899999999987663,
        0.6661133690737279,
        0.7932414521658246,
        0.9060257528499619,
        -0.4499993954002913,
        0.5113885492756636,
        0.962327505786307,
        1.5707955417606774e-06,
        -0.9899999999987663,
        0.6661133690737279,
        0.7932414521658246,
        -0.826024705652126,
        -0.4500012091986863,
        0.8655728366313049,
        0.6624967551656238,
        1.5707955417606774e-06,
        -0.9899999999987663,
        0.6661133690737279,
        0.7932414521658246,
        0.039997905605595185,
        1.0499999999978067,
        1.0462810508051614,
        0.23507479766053546,
        -3.1415910835174788e-06,
        1.009999999995065,
        1.0062810121511707,
        0.19507502860839357,
        0.9060257528499619,
        -0.4499993954002913,
        0.5113885492756636,
        0.962327505786307,
        -3.1415910835174788e-06,
        1.009999999995065,
        1.0062810121511707,
        0.19507502860839357,
        -0.826024705652126,
        -0.4500012091986863,
        0.8655728366313049,
        0.6624967551656238,
        -3.1415910835174788e-06,
        1.009999999995065,
        1.0062810121511707,
        0.19507502860839357,
        0.039997905605595185,
        1.0499999999978067,
        1.0462810508051614,
        0.23507479766053546,
        0.0999937168209765,
        1.1099999999802608,
        1.1062808961889523,
        0.29507572145145167,
        0.13999371682097653,
        1.1499999999802608,
        1.1462808961889521,
        0.3350757214514517,
    ];
    const PROPOSALS_1_30_60_61: [f32; 16] = [
        -3.6635616461296463,
        0.0,
        -2.9444389791664403,
        -2.9444389791664403,
        0.03333642026759171,
        0.0,
        -2.9444389791664403,
        -2.9444389791664403,
        -1.0986122886681098,
        -1.0986122886681098,
        -2.197224577336219,
        -2.197224577336219,
        1.0986122886681098,
        -1.0986122886681098,
        -2.197224577336219,
        -2.197224577336219,
    ];

    #[test]
    fn position_embedding_matches_the_reference() {
        // Levels 2x3 and 1x1, d 8, temperature 20, level_embed 0.1 l + 0.01 c.
        let le: std::vec::Vec<f32> =
            (0..2).flat_map(|l| (0..8).map(move |c| 0.1 * l as f32 + 0.01 * c as f32)).collect();
        let plan = PositionPlan::new(&[(2, 3), (1, 1)], 8, 20.0, &le);
        assert_eq!(plan.pos.len(), POS.len());
        for (i, (&a, &b)) in plan.pos.iter().zip(&POS).enumerate() {
            assert!((a - b).abs() <= 1e-6, "pos[{i}]: {a} vs {b}");
        }
        assert_eq!(plan.starts[..], [0, 6]);
        assert_eq!(plan.tokens, 7);
        // Reference points: pixel centres, x then y.
        let (enc_ref, ..) = tables(&plan.shapes, 8);
        assert_eq!(enc_ref.len(), 14);
        assert_eq!(&enc_ref[..6], &[1.0 / 6.0, 0.25, 0.5, 0.25, 5.0 / 6.0, 0.25]);
        assert_eq!(&enc_ref[12..], &[0.5, 0.5]);
    }

    #[test]
    fn proposals_and_validity_match_the_reference() {
        // A 1x60 level (its first and last centres fall below 0.01 / above
        // 0.99) and a 2x2 level (wh 0.1).
        let (_, proposals, valid, _) = tables(&[(1, 60), (2, 2)], 8);
        assert!(valid.iter().all(|&v| v <= 1), "validity is a 0/1 flag");
        let invalid: Vec<usize> = valid.iter().enumerate().filter(|(_, v)| **v == 0).map(|(i, _)| i).collect();
        assert_eq!(invalid, [0, 59]);
        for t in [0, 59] {
            assert!(proposals[t * 4..t * 4 + 4].iter().all(|v| *v == f32::INFINITY));
        }
        for (k, t) in [1, 30, 60, 61].into_iter().enumerate() {
            for j in 0..4 {
                let (a, b) = (proposals[t * 4 + j], PROPOSALS_1_30_60_61[k * 4 + j]);
                assert!((a - b).abs() <= 1e-6, "proposal {t}[{j}]: {a} vs {b}");
            }
        }
    }

    #[test]
    fn decoder_frequencies_are_temperature_10000() {
        // d 8: dim_t[k] = 10000^(2 floor(k/2) / 4) = 1, 1, 100, 100.
        let (.., dim_t) = tables(&[(1, 1)], 8);
        assert_eq!(dim_t, [1.0, 1.0, 100.0, 100.0]);
    }

    #[test]
    fn more_levels_than_supported_is_a_config_error() {
        let shapes = [(1, 1); crate::format::limits::MAX_LEVELS + 1];
        let le = vec![0.0; shapes.len() * 8];
        let src = super::PosSource::LevelEmbed(le);
        let e = PositionPlan::build(&shapes, 8, 20.0, src).err();
        assert!(matches!(e, Some(crate::error::LoadError::Config { .. })), "{e:?}");
    }
}
