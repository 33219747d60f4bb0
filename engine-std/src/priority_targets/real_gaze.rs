//! Real-gaze priority-supervision map `G_i^real` (paper section III-C,
//! "Real-Gaze Priority-Supervision Map").
//!
//! Per image, in this order:
//! 1. its fixation-density map `M_i`, resized to the grid and normalised as
//!    the paper's equation: `max(M~, 0) / (sum max(M~, 0) + eps)`. The
//!    paper's `Resize` is unspecified; this is an area-weighted resize (each
//!    cell is the mass of `M` over its footprint, the map being constant on
//!    its own cells), which keeps a sparse density's mass where a bilinear
//!    640 -> 64 sampling would skip most of it;
//! 2. else its fixation points: the duration-weighted sum of Gaussians of
//!    spread `sigma_g` (grid cells) at each point mapped to the grid (a
//!    fixation-density map built on the grid; with one point it is exactly
//!    the paper's gaze-coordinate equation), normalised alike. Points
//!    outside the frame are dropped;
//! 3. else its valid gaze descriptor's point, rendered the same way.
//!
//! Weight 1; 0 (uniform map) on target-absent frames, frames the fixation
//! file does not list, and frames with no usable gaze (paper: invalid gaze
//! and target-absent frames are excluded from positive supervision).
//!
//! The maps are frame-aligned: the geometric transform from frame to grid
//! is the engine's full-frame resize (a scale, module docs of
//! [`super`]); a training-time flip is the map flipped along columns.
//! `sigma_g` is not given by the paper; the default is the paper's
//! pseudo-gaze spread `sigma_p = 8` cells, so that real and pseudo-gaze
//! maps of the same gaze are alike.

use super::fixations::{Density, Fixations, FrameGaze};
use super::{to_grid, Frame, Grid, TResult, TargetError, Targets};

/// Default `sigma_g`, grid cells (see the module docs).
pub const DEFAULT_SIGMA_G: f64 = 8.0;

/// The paper's epsilon in the normalisation.
pub const EPS: f64 = 1e-12;

/// For each of `n_dst` cells, the source cells it overlaps and by how much
/// (in source cells), when `n_src` source cells span the same extent.
fn overlaps(n_src: usize, n_dst: usize) -> Vec<Vec<(usize, f64)>> {
    let scale = n_src as f64 / n_dst as f64;
    (0..n_dst)
        .map(|d| {
            let (a, b) = (d as f64 * scale, (d + 1) as f64 * scale);
            let (lo, hi) = (a.floor() as usize, (b.ceil() as usize).min(n_src));
            (lo..hi)
                .filter_map(|s| {
                    let o = b.min(s as f64 + 1.0) - a.max(s as f64);
                    (o > 0.0).then_some((s, o))
                })
                .collect()
        })
        .collect()
}

/// Area-weighted resize of a density map spanning the frame to the grid.
pub fn resize_density(d: &Density, grid: Grid) -> Vec<f64> {
    let (oy, ox) = (overlaps(d.height, grid.h), overlaps(d.width, grid.w));
    let mut out = Vec::with_capacity(grid.cells());
    for row in &oy {
        for col in &ox {
            let mut s = 0.0;
            for &(i, wy) in row {
                for &(j, wx) in col {
                    s += d.values.get(i * d.width + j).copied().unwrap_or(0.0) * wy * wx;
                }
            }
            out.push(s);
        }
    }
    out
}

/// The paper's normalisation `max(m, 0) / (sum max(m, 0) + eps)`; None when
/// nothing is positive (no usable map).
pub fn normalise(mut m: Vec<f64>) -> Option<Vec<f64>> {
    m.iter_mut().for_each(|v| *v = v.max(0.0));
    let s: f64 = m.iter().sum();
    if !(s > 0.0 && s.is_finite()) {
        return None;
    }
    m.iter_mut().for_each(|v| *v /= s + EPS);
    Some(m)
}

/// Duration-weighted Gaussians of spread `sigma` at grid points
/// (v, u, weight), unnormalised.
pub fn points_map(grid: Grid, points: &[(f64, f64, f64)], sigma: f64) -> Vec<f64> {
    let mut m = vec![0.0; grid.cells()];
    for &(cv, cu, w) in points {
        let pv: Vec<f64> = (0..grid.w).map(|v| (-(v as f64 - cv).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
        for u in 0..grid.h {
            let a = w * (-(u as f64 - cu).powi(2) / (2.0 * sigma * sigma)).exp();
            if let Some(row) = m.get_mut(u * grid.w..(u + 1) * grid.w) {
                for (o, b) in row.iter_mut().zip(&pv) {
                    *o += a * b;
                }
            }
        }
    }
    m
}

fn inside(f: &Frame, x: f64, y: f64) -> bool {
    (0.0..=f.width).contains(&x) && (0.0..=f.height).contains(&y)
}

/// One frame's map and weight from what the fixation file holds for it.
pub fn frame_map(
    grid: Grid,
    f: &Frame,
    g: Option<&FrameGaze>,
    frame_ms: Option<f64>,
    sigma_g: f64,
) -> TResult<(Vec<f64>, f64)> {
    f.validate()?;
    check_sigma(sigma_g)?;
    let none = || Ok((grid.uniform(), 0.0));
    let Some(g) = g else { return none() };
    if f.boxes.is_empty() {
        return none();
    }
    if let Some(m) = g.density.as_ref().and_then(|d| normalise(resize_density(d, grid))) {
        return Ok((m, 1.0));
    }
    let pts: Vec<(f64, f64, f64)> = g
        .fixations
        .iter()
        .filter(|p| inside(f, p.x, p.y))
        .map(|p| {
            let (v, u) = to_grid(grid, f.width, f.height, p.x, p.y);
            (v, u, p.duration_ms.unwrap_or(1.0))
        })
        .filter(|p| p.2 > 0.0)
        .collect();
    if let Some(m) = normalise(points_map(grid, &pts, sigma_g)) {
        return Ok((m, 1.0));
    }
    match g.descriptor(frame_ms) {
        Some(d) if d.valid && inside(f, d.x, d.y) => {
            let (v, u) = to_grid(grid, f.width, f.height, d.x, d.y);
            normalise(points_map(grid, &[(v, u, 1.0)], sigma_g)).map_or_else(none, |m| Ok((m, 1.0)))
        }
        _ => none(),
    }
}

/// A spread must be a finite number of cells > 0.
pub fn check_sigma(s: f64) -> TResult<()> {
    if s.is_finite() && s > 0.0 {
        Ok(())
    } else {
        Err(TargetError::BadParameter(format!("a Gaussian spread must be finite and > 0, got {s}")))
    }
}

/// The targets of every frame, in order. Images of the fixation file that
/// are not in the annotations are an error (a mismatched pair of files).
pub fn targets(frames: &[Frame], fix: &Fixations, grid: Grid, sigma_g: f64) -> TResult<Targets> {
    let ids: std::collections::HashSet<_> = frames.iter().map(|f| &f.id).collect();
    if let Some(extra) = fix.frames.keys().find(|k| !ids.contains(k)) {
        return Err(TargetError::Fixations(format!(
            "image_id {} is not an image of the annotations",
            extra.to_value()
        )));
    }
    let mut t = Targets::new(grid);
    for f in frames {
        let (m, w) = frame_map(grid, f, fix.frames.get(&f.id), fix.frame_ms, sigma_g)?;
        t.push(f.id.clone(), &m, w);
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failure stops with its message
    use super::super::box_derived::tests::{argmax, frame, moments};
    use super::super::fixations::{Descriptor, Fixation};
    use super::*;

    fn fix(x: f64, y: f64, d: Option<f64>) -> Fixation {
        Fixation { x, y, duration_ms: d }
    }

    #[test]
    fn area_resize_by_hand() {
        // 3 x 2 source -> 2 x 1 grid: cell 0 covers source columns [0, 1.5),
        // cell 1 [1.5, 3); both rows.
        let d = Density { width: 3, height: 2, values: vec![1.0, 2.0, 4.0, 0.0, 2.0, -8.0] };
        let r = resize_density(&d, Grid::new(1, 2).unwrap());
        assert_eq!(r, vec![1.0 + 0.0 + 0.5 * (2.0 + 2.0), 0.5 * (2.0 + 2.0) + 4.0 - 8.0]);
        // Negative after the resize -> 0, then normalised.
        let n = normalise(r).unwrap();
        assert!((n[0] - 3.0 / (3.0 + EPS)).abs() < 1e-15 && n[1] == 0.0);
        assert_eq!(normalise(vec![-1.0, 0.0]), None);
    }

    #[test]
    fn density_comes_first_and_is_normalised() {
        let g = Grid::new(4, 4).unwrap();
        let mut values = vec![0.0; 64];
        values[8 * 5 + 6] = 2.0; // source (row 5, col 6) of 8x8 -> grid (2, 3)
        values[0] = -1.0;
        let fg = FrameGaze {
            fixations: vec![fix(10.0, 10.0, None)],
            gaze: None,
            density: Some(Density { width: 8, height: 8, values }),
        };
        let (m, w) = frame_map(g, &frame(&[[0.0, 0.0, 4.0, 4.0]]), Some(&fg), None, 3.0).unwrap();
        assert_eq!((w, argmax(&m)), (1.0, 2 * 4 + 3));
        assert!((m.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn fixations_peak_spread_and_durations() {
        let g = Grid::DEFAULT;
        // (205, 163.2) -> grid (v 20, u 19.9); spread 3 cells.
        let f = frame(&[[100.0, 100.0, 8.0, 8.0]]);
        let one = FrameGaze { fixations: vec![fix(205.0, 163.2, Some(200.0))], ..Default::default() };
        let (m, w) = frame_map(g, &f, Some(&one), None, 3.0).unwrap();
        assert_eq!((w, argmax(&m)), (1.0, 20 * 64 + 20));
        let (mv, mu, vv, vu) = moments(g, &m);
        assert!((mv - 20.0).abs() < 1e-9 && (mu - 19.9).abs() < 1e-9);
        assert!((vv - 9.0).abs() < 1e-6 && (vu - 9.0).abs() < 1e-6, "{vv} {vu}");
        // Two fixations of 100 and 300 ms at grid columns 16 and 47 (over 5
        // spreads from the edges and the middle): mass 1/4 and 3/4 per half;
        // one outside the frame is dropped.
        let two = FrameGaze {
            fixations: vec![
                fix(165.0, 256.0, Some(100.0)),
                fix(475.0, 256.0, Some(300.0)),
                fix(-50.0, 9.0, Some(900.0)),
            ],
            ..Default::default()
        };
        let (m, _) = frame_map(g, &f, Some(&two), None, 3.0).unwrap();
        let left: f64 = m.iter().enumerate().filter(|(i, _)| i % 64 < 32).map(|(_, v)| v).sum();
        assert!((left - 0.25).abs() < 1e-6, "{left}");
    }

    #[test]
    fn no_gaze_or_no_target_weighs_zero() {
        let g = Grid::new(8, 8).unwrap();
        let present = frame(&[[100.0, 100.0, 8.0, 8.0]]);
        let some = FrameGaze { fixations: vec![fix(50.0, 50.0, Some(100.0))], ..Default::default() };
        assert_eq!(frame_map(g, &frame(&[]), Some(&some), None, 2.0).unwrap().1, 0.0);
        assert_eq!(frame_map(g, &present, None, None, 2.0).unwrap().1, 0.0);
        let invalid =
            FrameGaze { gaze: Some(Descriptor { x: 1.0, y: 1.0, valid: false, strength: 1.0 }), ..Default::default() };
        let (m, w) = frame_map(g, &present, Some(&invalid), None, 2.0).unwrap();
        assert_eq!(w, 0.0);
        assert!(m.iter().all(|&v| v == 1.0 / 64.0));
        // A valid descriptor alone is rendered (the paper's fallback).
        let desc = FrameGaze {
            gaze: Some(Descriptor { x: 600.0, y: 30.0, valid: true, strength: 0.2 }),
            ..Default::default()
        };
        let (m, w) = frame_map(g, &present, Some(&desc), None, 1.5).unwrap();
        assert_eq!((w, argmax(&m)), (1.0, 7));
        assert!(frame_map(g, &present, Some(&desc), None, f64::NAN).is_err());
    }
}
