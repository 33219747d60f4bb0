//! Transferred pseudo-gaze priority-supervision map `G_t^pseudo` (paper
//! section III-C, "Transferred Pseudo-Gaze Priority-Supervision Map").
//!
//! Stage I ([`Pools::build`]), on paired data (boxes + gaze): each frame
//! with a box and a valid gaze descriptor `g = (x^g, y^g, v, s)` gives one
//! observation, the normalised offset `Delta = ((x^g - c^x) / W,
//! (y^g - c^y) / H)` from the box centre and the reliability
//! `r = clip(v * s, 0, 1)`, pooled by the box's area (px^2) into intervals
//! `[0, a1), [a1, a2), .., [ak, inf)`; a bin with fewer than `min_pool`
//! observations falls back to the pool of all of them.
//!
//! Stage II ([`targets`]), per training box: one observation drawn
//! uniformly from its size bin's pool (offset and reliability together, so
//! their joint distribution transfers), the offset smoothed along its
//! sequence, `Delta~_t = rho * Delta~_{t-1} + (1 - rho) * Delta_t` with
//! `rho = 0.45`, initialised with the sample on a sequence's first eligible
//! frame and again whenever the gap from the previous eligible frame is more
//! than `max_gap = 5` frames ([`Smoother`]). The pseudo-gaze centre
//! `(c^x + W Delta~^x, c^y + H Delta~^y)`, clipped to the frame, is rendered
//! as an isotropic Gaussian of `sigma_p = 8` grid cells, normalised; the
//! weight is `clip(r, 0, 1)`; 0 (uniform map) on target-absent frames.
//!
//! Where the paper is silent (it has one box per frame):
//! * the paired frame's gaze goes with the box whose centre is nearest;
//! * the size intervals default to the paper's evaluation bins (100, 400
//!   px^2) and `min_pool` to 10;
//! * the smoothing state is kept per (sequence, `track_id`) (per box index
//!   within the frame without track ids), a sequence is the COCO image's
//!   `seq` and time its `frame` (file order within the sequence without
//!   `frame`); an image without `seq` is a sequence of its own;
//! * a frame with several boxes gets the mean of their maps (as box-derived)
//!   and the mean of their reliabilities as weight;
//! * the paired frame's descriptor is the file's `gaze`, else derived from
//!   its fixations ([`super::fixations`]);
//! * draws come from SplitMix64 ([`crate::synth_sequences::Rng`], already in
//!   the tree), one stream per (sequence, track) seeded by `seed` and an
//!   FNV-1a hash of the two, so a map does not depend on the other
//!   sequences; index = floor(u * n) for u uniform in [0, 1).

use std::collections::HashMap;

use super::fixations::Fixations;
use super::{gaussian, mean_map, to_grid, Frame, Grid, TResult, TargetError, Targets};
use crate::synth_sequences::Rng;

/// Stage I options.
#[derive(Clone, Debug, PartialEq)]
pub struct PoolParams {
    /// Ascending area edges (px^2) between size bins.
    pub edges: Vec<f64>,
    /// Fewer observations than this in a bin: use the global pool.
    pub min_pool: usize,
}

impl Default for PoolParams {
    fn default() -> Self {
        Self { edges: vec![100.0, 400.0], min_pool: 10 }
    }
}

impl PoolParams {
    /// Parse `--size-bins A1,A2,..` (an empty string: one bin).
    pub fn parse_edges(s: &str) -> TResult<Vec<f64>> {
        if s.trim().is_empty() {
            return Ok(Vec::new());
        }
        s.split(',')
            .map(|t| {
                t.trim().parse::<f64>().map_err(|_| {
                    TargetError::BadParameter(format!("--size-bins: `{t}` is not a number (e.g. 100,400)"))
                })
            })
            .collect()
    }

    fn check(&self) -> TResult<()> {
        let ok = self.edges.iter().all(|e| e.is_finite() && *e > 0.0)
            && self.edges.windows(2).all(|w| w[0] < w[1])
            && self.edges.len() <= 64;
        if ok {
            Ok(())
        } else {
            Err(TargetError::BadParameter(format!(
                "size-bin edges must be at most 64 finite, positive, strictly ascending areas, got {:?}",
                self.edges
            )))
        }
    }
}

/// One paired observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// (dx / W, dy / H) of the gaze from the box centre.
    pub offset: [f64; 2],
    /// `clip(v * s, 0, 1)`.
    pub reliability: f64,
}

/// Stage I's empirical pools.
#[derive(Clone, Debug, PartialEq)]
pub struct Pools {
    pub edges: Vec<f64>,
    /// One pool per size bin (`edges.len() + 1`).
    pub bins: Vec<Vec<Observation>>,
    pub global: Vec<Observation>,
    pub min_pool: usize,
}

impl Pools {
    /// Pools from (box area, observation) pairs.
    pub fn from_observations(obs: &[(f64, Observation)], params: &PoolParams) -> TResult<Self> {
        params.check()?;
        if obs.is_empty() {
            return Err(TargetError::EmptyPool);
        }
        let mut p = Self {
            edges: params.edges.clone(),
            bins: vec![Vec::new(); params.edges.len() + 1],
            global: Vec::with_capacity(obs.len()),
            min_pool: params.min_pool,
        };
        for &(area, o) in obs {
            let b = p.bin_of(area);
            if let Some(bin) = p.bins.get_mut(b) {
                bin.push(o);
            }
            p.global.push(o);
        }
        Ok(p)
    }

    /// Stage I on paired frames and their gaze (module docs).
    pub fn build(frames: &[Frame], fix: &Fixations, params: &PoolParams) -> TResult<Self> {
        let mut obs = Vec::new();
        for f in frames {
            f.validate()?;
            let Some(d) = fix.descriptor(&f.id) else { continue };
            if !d.valid || !(0.0..=f.width).contains(&d.x) || !(0.0..=f.height).contains(&d.y) {
                continue;
            }
            let nearest = f.boxes.iter().min_by(|a, b| {
                let da = (a.centre().0 - d.x).powi(2) + (a.centre().1 - d.y).powi(2);
                let db = (b.centre().0 - d.x).powi(2) + (b.centre().1 - d.y).powi(2);
                da.total_cmp(&db)
            });
            let Some(b) = nearest else { continue };
            let (cx, cy) = b.centre();
            let o = Observation { offset: [(d.x - cx) / f.width, (d.y - cy) / f.height], reliability: d.reliability() };
            obs.push((b.bbox[2] * b.bbox[3], o));
        }
        Self::from_observations(&obs, params)
    }

    /// The size bin of a box area.
    pub fn bin_of(&self, area: f64) -> usize {
        self.edges.iter().filter(|&&e| area >= e).count()
    }

    /// The pool a box of `area` draws from: its bin's, or the global one
    /// when that has fewer than `min_pool` observations.
    pub fn pool_for(&self, area: f64) -> &[Observation] {
        match self.bins.get(self.bin_of(area)) {
            Some(b) if !b.is_empty() && b.len() >= self.min_pool => b,
            _ => &self.global,
        }
    }

    /// Observations per bin.
    pub fn sizes(&self) -> Vec<usize> {
        self.bins.iter().map(Vec::len).collect()
    }
}

/// Stage II options.
#[derive(Clone, Debug, PartialEq)]
pub struct PseudoParams {
    /// The paper's rho (0.45).
    pub rho: f64,
    /// Largest gap (frames) across which the smoothing state is kept (5).
    pub max_gap: i64,
    /// The paper's sigma_p, grid cells (8).
    pub sigma_p: f64,
    pub seed: u64,
}

impl Default for PseudoParams {
    fn default() -> Self {
        Self { rho: 0.45, max_gap: 5, sigma_p: 8.0, seed: 0 }
    }
}

impl PseudoParams {
    fn check(&self) -> TResult<()> {
        if !(self.rho.is_finite() && (0.0..1.0).contains(&self.rho)) {
            return Err(TargetError::BadParameter(format!("--rho must be within [0, 1), got {}", self.rho)));
        }
        if self.max_gap < 0 {
            return Err(TargetError::BadParameter(format!("--max-gap must be >= 0, got {}", self.max_gap)));
        }
        super::real_gaze::check_sigma(self.sigma_p)
    }
}

/// The paper's within-sequence smoothing of sampled offsets.
#[derive(Clone, Debug)]
pub struct Smoother {
    rho: f64,
    max_gap: i64,
    /// Frame and smoothed offset of the last eligible frame.
    last: Option<(i64, [f64; 2])>,
}

impl Smoother {
    /// A fresh state.
    pub fn new(rho: f64, max_gap: i64) -> Self {
        Self { rho, max_gap, last: None }
    }

    /// The smoothed offset at eligible frame `t` given the sample `delta`:
    /// `rho * prev + (1 - rho) * delta` when the previous eligible frame is
    /// 1..=max_gap frames back, else `delta` (state reinitialised).
    pub fn step(&mut self, t: i64, delta: [f64; 2]) -> [f64; 2] {
        let out = match self.last {
            Some((tp, p)) if t > tp && t - tp <= self.max_gap => {
                [self.rho * p[0] + (1.0 - self.rho) * delta[0], self.rho * p[1] + (1.0 - self.rho) * delta[1]]
            }
            _ => delta,
        };
        self.last = Some((t, out));
        out
    }
}

/// FNV-1a (64-bit) of bytes: a stable stream id for (sequence, track).
fn fnv1a(bytes: impl IntoIterator<Item = u8>) -> u64 {
    bytes.into_iter().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// Stage II for every frame (module docs), in the frames' order.
pub fn targets(frames: &[Frame], pools: &Pools, grid: Grid, params: &PseudoParams) -> TResult<Targets> {
    params.check()?;
    for f in frames {
        f.validate()?;
    }
    let mut out: Vec<Option<(Vec<f64>, f64)>> = vec![None; frames.len()];
    for (key, list) in &super::sequences(frames) {
        let mut state: HashMap<i64, (Smoother, Rng)> = HashMap::new();
        for &(t, i) in list.iter() {
            let Some(f) = frames.get(i) else { continue };
            let mut maps = Vec::with_capacity(f.boxes.len());
            let mut rel = 0.0;
            for (k, b) in f.boxes.iter().enumerate() {
                let track = b.track.unwrap_or(k as i64);
                let (sm, rng) = state.entry(track).or_insert_with(|| {
                    let id = fnv1a(key.bytes().chain(track.to_le_bytes()));
                    (Smoother::new(params.rho, params.max_gap), Rng::new(params.seed, id))
                });
                let pool = pools.pool_for(b.bbox[2] * b.bbox[3]);
                let n = pool.len();
                let j = ((rng.unit() * n as f64) as usize).min(n.saturating_sub(1));
                let Some(o) = pool.get(j) else { return Err(TargetError::EmptyPool) };
                let d = sm.step(t, o.offset);
                let (cx, cy) = b.centre();
                let gx = (cx + f.width * d[0]).clamp(0.0, f.width);
                let gy = (cy + f.height * d[1]).clamp(0.0, f.height);
                let c = to_grid(grid, f.width, f.height, gx, gy);
                maps.push(gaussian(grid, c, (params.sigma_p, params.sigma_p))?);
                rel += o.reliability.clamp(0.0, 1.0);
            }
            out[i] = Some(if maps.is_empty() {
                (grid.uniform(), 0.0)
            } else {
                (mean_map(grid, &maps), rel / maps.len() as f64)
            });
        }
    }
    let mut t = Targets::new(grid);
    for (f, o) in frames.iter().zip(out) {
        let (m, w) = o.unwrap_or_else(|| (grid.uniform(), 0.0));
        t.push(f.id.clone(), &m, w);
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failure stops with its message
    use super::super::box_derived::tests::{argmax, frame, moments};
    use super::*;
    use crate::coco::ImageId;

    fn obs(dx: f64, dy: f64, r: f64) -> Observation {
        Observation { offset: [dx, dy], reliability: r }
    }

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12
    }

    #[test]
    fn smoothing_recursion_by_hand() {
        // rho 0.45: s1 = d1 = (0.1, -0.2);
        // s2 = 0.45 s1 + 0.55 (0.3, 0) = (0.21, -0.09);
        // s3 = 0.45 s2 + 0.55 (-0.1, 0.4) = (0.0395, 0.1795).
        let mut s = Smoother::new(0.45, 5);
        assert!(close(s.step(0, [0.1, -0.2]), [0.1, -0.2]));
        assert!(close(s.step(1, [0.3, 0.0]), [0.21, -0.09]));
        assert!(close(s.step(2, [-0.1, 0.4]), [0.0395, 0.1795]));
    }

    #[test]
    fn gap_of_five_keeps_the_state_six_resets_it() {
        let mut s = Smoother::new(0.45, 5);
        s.step(10, [1.0, 0.0]);
        assert!(close(s.step(15, [0.0, 1.0]), [0.45, 0.55]));
        let mut s = Smoother::new(0.45, 5);
        s.step(10, [1.0, 0.0]);
        assert!(close(s.step(16, [0.0, 1.0]), [0.0, 1.0]));
    }

    #[test]
    fn empty_bins_fall_back_to_the_global_pool() {
        let p = PoolParams { edges: vec![100.0, 400.0], min_pool: 2 };
        let pools = Pools::from_observations(
            &[(50.0, obs(0.0, 0.0, 0.9)), (100.0, obs(0.1, 0.0, 0.3)), (399.0, obs(0.2, 0.0, 0.3))],
            &p,
        )
        .unwrap();
        assert_eq!(pools.sizes(), vec![1, 2, 0]);
        assert_eq!(pools.pool_for(10.0).len(), 3, "1 < min_pool: global");
        assert_eq!(pools.pool_for(250.0), &pools.bins[1][..]);
        assert_eq!(pools.pool_for(1e6).len(), 3, "empty: global");
        assert_eq!(Pools::from_observations(&[], &p), Err(TargetError::EmptyPool));
        let bad = PoolParams { edges: vec![400.0, 100.0], min_pool: 2 };
        assert!(matches!(
            Pools::from_observations(&[(1.0, obs(0.0, 0.0, 1.0))], &bad),
            Err(TargetError::BadParameter(_))
        ));
    }

    #[test]
    fn stage_one_offsets_and_reliability() {
        use super::super::fixations::{Descriptor, FrameGaze};
        let mut f = frame(&[[100.0, 100.0, 10.0, 10.0], [400.0, 300.0, 20.0, 20.0]]);
        f.id = ImageId::Int(5);
        let mut fix = Fixations::default();
        let gaze = Descriptor { x: 442.0, y: 284.4, valid: true, strength: 1.6 };
        fix.frames.insert(ImageId::Int(5), FrameGaze { gaze: Some(gaze), ..Default::default() });
        let pools = Pools::build(&[f], &fix, &PoolParams::default()).unwrap();
        // Nearest box: the second (centre 410, 310, area 400 -> bin 2);
        // offset (32 / 640, -25.6 / 512) = (0.05, -0.05); r = clip(1.6) = 1.
        assert_eq!(pools.sizes(), vec![0, 0, 1]);
        assert!(close(pools.global[0].offset, [0.05, -0.05]) && pools.global[0].reliability == 1.0);
    }

    #[test]
    fn stage_two_renders_the_smoothed_centre_with_the_sampled_weight() {
        // One observation: every draw is (0.05, -0.05), r 0.7; smoothing a
        // constant keeps it. Box centre (200, 300) -> gaze (232, 274.4) ->
        // grid (22.7, 33.8); spread 8 cells -> peak at (34, 23).
        let pools = Pools::from_observations(&[(1.0, obs(0.05, -0.05, 0.7))], &PoolParams::default()).unwrap();
        let g = Grid::DEFAULT;
        let mk = |t: i64, boxes: &[[f64; 4]]| Frame {
            id: ImageId::Int(t),
            seq: Some("7".into()),
            frame: Some(t),
            ..frame(boxes)
        };
        let frames = [mk(0, &[[195.0, 295.0, 10.0, 10.0]]), mk(1, &[]), mk(2, &[[195.0, 295.0, 10.0, 10.0]])];
        let params = PseudoParams { sigma_p: 3.0, ..Default::default() };
        let t = targets(&frames, &pools, g, &params).unwrap();
        assert_eq!(t.weights, vec![0.7, 0.0, 0.7]);
        let m: Vec<f64> = t.map(2).iter().map(|&v| f64::from(v)).collect();
        assert_eq!(argmax(&m), 34 * 64 + 23);
        let (mv, mu, vv, _) = moments(g, &m);
        assert!((mv - 22.7).abs() < 1e-5 && (mu - 33.8).abs() < 1e-5 && (vv - 9.0).abs() < 1e-4, "{mv} {mu} {vv}");
        assert!(t.map(1).iter().all(|&v| v == 1.0 / 4096.0));
        // Deterministic; another seed draws from a two-element pool differently.
        let two =
            Pools::from_observations(&[(1.0, obs(0.1, 0.0, 0.2)), (1.0, obs(-0.1, 0.0, 0.9))], &PoolParams::default())
                .unwrap();
        let many: Vec<Frame> = (0..40).map(|i| mk(i, &[[195.0, 295.0, 10.0, 10.0]])).collect();
        let a = targets(&many, &two, g, &params).unwrap();
        assert_eq!(a, targets(&many, &two, g, &params).unwrap());
        let b = targets(&many, &two, g, &PseudoParams { seed: 1, ..params.clone() }).unwrap();
        assert_ne!(a.weights, b.weights);
        assert!(a.weights.iter().all(|&w| w == 0.2 || w == 0.9));
    }

    #[test]
    fn bad_parameters_are_typed_errors() {
        let pools = Pools::from_observations(&[(1.0, obs(0.0, 0.0, 1.0))], &PoolParams::default()).unwrap();
        for p in [
            PseudoParams { rho: 1.0, ..Default::default() },
            PseudoParams { rho: f64::NAN, ..Default::default() },
            PseudoParams { max_gap: -1, ..Default::default() },
            PseudoParams { sigma_p: 0.0, ..Default::default() },
        ] {
            assert!(matches!(targets(&[frame(&[])], &pools, Grid::DEFAULT, &p), Err(TargetError::BadParameter(_))));
        }
    }
}
