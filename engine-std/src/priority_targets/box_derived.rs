//! Box-derived priority-supervision map `G_i^box` (paper section III-C,
//! "Box-Derived Priority-Supervision Map"): per box, a size-adaptive
//! anisotropic Gaussian centred at the box centre mapped to the grid, with
//! `sigma_x = max(1.5, 0.5 * Wp * w / W)`, `sigma_y = max(1.5, 0.5 * Hp * h / H)`
//! (in grid cells), normalised to sum 1. The paper defines one box per
//! frame; several boxes are combined as train.py always has: the mean of the
//! per-box normalised maps, normalised again. Weight 1 on target-present
//! frames, 0 (uniform map) on target-absent ones.

use super::{gaussian, mean_map, to_grid, Frame, FrameBox, Grid, TResult, Targets};

/// The smallest spread, in grid cells (the paper's 1.5).
pub const MIN_SIGMA: f64 = 1.5;

/// The spreads (sigma_x, sigma_y) in grid cells of a box in a W x H frame.
pub fn sigmas(grid: Grid, width: f64, height: f64, b: &FrameBox) -> (f64, f64) {
    let sx = (0.5 * grid.w as f64 * b.bbox[2] / width).max(MIN_SIGMA);
    let sy = (0.5 * grid.h as f64 * b.bbox[3] / height).max(MIN_SIGMA);
    (sx, sy)
}

/// The map of one box.
pub fn box_map(grid: Grid, width: f64, height: f64, b: &FrameBox) -> TResult<Vec<f64>> {
    let (cx, cy) = b.centre();
    gaussian(grid, to_grid(grid, width, height, cx, cy), sigmas(grid, width, height, b))
}

/// One frame's map and weight.
pub fn frame_map(grid: Grid, f: &Frame) -> TResult<(Vec<f64>, f64)> {
    f.validate()?;
    if f.boxes.is_empty() {
        return Ok((grid.uniform(), 0.0));
    }
    let maps = f.boxes.iter().map(|b| box_map(grid, f.width, f.height, b)).collect::<TResult<Vec<_>>>()?;
    Ok((mean_map(grid, &maps), 1.0))
}

/// The targets of every frame, in order.
pub fn targets(frames: &[Frame], grid: Grid) -> TResult<Targets> {
    let mut t = Targets::new(grid);
    for f in frames {
        let (m, w) = frame_map(grid, f)?;
        t.push(f.id.clone(), &m, w);
    }
    Ok(t)
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failure stops with its message
    use super::*;
    use crate::coco::ImageId;

    pub(crate) fn frame(boxes: &[[f64; 4]]) -> Frame {
        Frame {
            id: ImageId::Int(1),
            width: 640.0,
            height: 512.0,
            seq: None,
            frame: None,
            boxes: boxes.iter().map(|&bbox| FrameBox { bbox, track: None }).collect(),
        }
    }

    /// (mean v, mean u, var v, var u) of a map.
    pub(crate) fn moments(grid: Grid, m: &[f64]) -> (f64, f64, f64, f64) {
        let (mut mv, mut mu, mut s) = (0.0, 0.0, 0.0);
        for (i, &p) in m.iter().enumerate() {
            mu += p * (i / grid.w) as f64;
            mv += p * (i % grid.w) as f64;
            s += p;
        }
        let (mut vv, mut vu) = (0.0, 0.0);
        for (i, &p) in m.iter().enumerate() {
            vu += p * ((i / grid.w) as f64 - mu).powi(2);
            vv += p * ((i % grid.w) as f64 - mv).powi(2);
        }
        (mv / s, mu / s, vv / s, vu / s)
    }

    pub(crate) fn argmax(m: &[f64]) -> usize {
        let mut best = 0;
        for (i, &v) in m.iter().enumerate() {
            if v > m[best] {
                best = i;
            }
        }
        best
    }

    #[test]
    fn one_box_sum_peak_and_spreads() {
        let g = Grid::DEFAULT;
        // A 64 x 20 px box centred at (205, 261) in 640 x 512: grid centre
        // v = 205 * 64 / 640 - 0.5 = 20, u = 261 * 64 / 512 - 0.5 = 32.125;
        // sigma_x = 0.5 * 64 * 64 / 640 = 3.2, sigma_y = 0.5 * 64 * 20 / 512
        // = 1.25 -> clamped to 1.5.
        let f = frame(&[[173.0, 251.0, 64.0, 20.0]]);
        let (m, w) = frame_map(g, &f).unwrap();
        assert_eq!(w, 1.0);
        assert!((m.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert_eq!(argmax(&m), 32 * 64 + 20);
        // The sampled Gaussian's moments equal the continuous ones to far
        // below 1e-6 for sigma >= 1.5 (the aliasing term is exp(-2 pi^2 s^2)).
        let (mv, mu, vv, vu) = moments(g, &m);
        assert!((mv - 20.0).abs() < 1e-8 && (mu - 32.125).abs() < 1e-8, "{mv} {mu}");
        assert!((vv - 3.2 * 3.2).abs() < 1e-6 && (vu - 1.5 * 1.5).abs() < 1e-6, "{vv} {vu}");
    }

    #[test]
    fn two_boxes_are_the_mean_and_absent_frames_weigh_zero() {
        let g = Grid::DEFAULT;
        // A small box (sigma 1.5) at grid column 10 and an 80 px wide one
        // (sigma 0.5 * 64 * 80 / 640 = 4) at column 52, both at row 20: each
        // per-box map is normalised before the mean, so each holds half the
        // mass, whatever its size (the big one's tail left of column 31.5 is
        // 20.5 / 4 = 5.1 spreads away: under 1e-6).
        let px = |c: f64| (c + 0.5) * 10.0;
        let f = frame(&[[px(10.0) - 1.0, 160.0, 2.0, 4.0], [px(52.0) - 40.0, 160.0, 80.0, 4.0]]);
        let (m, w) = frame_map(g, &f).unwrap();
        assert_eq!(w, 1.0);
        let left: f64 = m.iter().enumerate().filter(|(i, _)| i % 64 < 32).map(|(_, v)| v).sum();
        assert!((left - 0.5).abs() < 1e-6, "{left}");
        assert!((m.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let (mu, w) = frame_map(g, &frame(&[])).unwrap();
        assert_eq!(w, 0.0);
        assert!(mu.iter().all(|&v| (v - 1.0 / 4096.0).abs() < 1e-15));
    }

    #[test]
    fn flipped_frame_is_the_mirrored_map() {
        let g = Grid::DEFAULT;
        let f = frame(&[[101.0, 40.0, 13.0, 7.0]]);
        let fl = frame(&[[640.0 - 101.0 - 13.0, 40.0, 13.0, 7.0]]);
        let (a, b) = (frame_map(g, &f).unwrap().0, frame_map(g, &fl).unwrap().0);
        for u in 0..64 {
            for v in 0..64 {
                assert!((a[u * 64 + v] - b[u * 64 + 63 - v]).abs() < 1e-15);
            }
        }
    }
}
