//! Synthetic thermal-IR *sequences* with moving targets, for the warning
//! mode's evaluation (issue 19) and its tests; CI has no Python, so this is
//! the Rust counterpart of `golden-tests/reference/train/gen_sequences.py`
//! (the generator the demo model was trained on), reduced to what matters
//! for tracking: the same scene units (0..1, 16-bit counts 20000..34000),
//! sky gradient over a wavy horizon, ground clutter, drifting clouds,
//! fixed-pattern and temporal noise, the same target blob and box rule
//! (spec section 9: 10% of the target's peak contribution), and
//! static warm spots on the ground as distractors. Targets move at constant
//! velocity with jitter, enter and leave the field of view; target-free
//! sequences have the same scenes without targets.
//!
//! Deterministic: a SplitMix64 stream seeded by (seed, sequence index); no
//! time or OS input, integer and f64 arithmetic only.

/// 16-bit counts for scene values 0 and 1 (as the Python generators).
pub const COUNTS: [f64; 2] = [20000.0, 34000.0];

/// SplitMix64: a small, fast, well-mixed generator (enough for scenes).
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A stream for `seed` and `stream`.
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut r = Self(seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03));
        r.next_u64();
        r
    }
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.unit().max(1e-300);
        let v = self.unit();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Value noise on a random lattice, sampled at lattice coordinates.
#[derive(Clone, Debug)]
struct Noise {
    w: usize,
    h: usize,
    g: Vec<f64>,
}

impl Noise {
    fn new(rng: &mut Rng, h: usize, w: usize) -> Self {
        Self { w: w + 2, h: h + 2, g: (0..(w + 2) * (h + 2)).map(|_| rng.unit()).collect() }
    }
    fn at(&self, y: f64, x: f64) -> f64 {
        let (y, x) = (y.clamp(0.0, (self.h - 2) as f64), x.clamp(0.0, (self.w - 2) as f64));
        let (y0, x0) = (y.floor() as usize, x.floor() as usize);
        let (ty, tx) = (smoothstep(0.0, 1.0, y - y0 as f64), smoothstep(0.0, 1.0, x - x0 as f64));
        let g = |yy: usize, xx: usize| self.g.get(yy * self.w + xx).copied().unwrap_or(0.5);
        let top = g(y0, x0) * (1.0 - tx) + g(y0, x0 + 1) * tx;
        let bot = g(y0 + 1, x0) * (1.0 - tx) + g(y0 + 1, x0 + 1) * tx;
        top * (1.0 - ty) + bot * ty
    }
}

/// Octaves of value noise (each twice the frequency, half the amplitude),
/// normalised to about 0..1; lattices sized for `y < ymax`, `x < xmax`.
#[derive(Clone, Debug)]
struct Fractal(Vec<Noise>);

impl Fractal {
    fn new(rng: &mut Rng, ymax: f64, xmax: f64, octaves: u32) -> Self {
        Self(
            (0..octaves)
                .map(|o| {
                    Noise::new(
                        rng,
                        (ymax * f64::from(1u32 << o)) as usize + 1,
                        (xmax * f64::from(1u32 << o)) as usize + 1,
                    )
                })
                .collect(),
        )
    }
    fn at(&self, y: f64, x: f64) -> f64 {
        let (mut out, mut amp, mut total, mut f) = (0.0, 1.0, 0.0, 1.0);
        for n in &self.0 {
            out += amp * n.at(y * f, x * f);
            total += amp;
            amp *= 0.5;
            f *= 2.0;
        }
        out / total
    }
}

/// The compact polynomial blob of the Python generators: `(1 - d^2)^2`
/// inside the ellipse of radii (rx, ry), 0 outside.
pub fn bump(y: f64, x: f64, cy: f64, cx: f64, ry: f64, rx: f64) -> f64 {
    let d2 = ((y - cy) / ry).powi(2) + ((x - cx) / rx).powi(2);
    let v = (1.0 - d2).max(0.0);
    v * v
}

/// One target of a sequence.
#[derive(Clone, Debug)]
struct Target {
    rx: f64,
    ry: f64,
    amp: f64,
    /// Centre per frame.
    path: Vec<(f64, f64)>,
}

/// A ground-truth box of one frame: the target's id within the sequence
/// and x0, y0, x1, y1 (pixel edges, x1/y1 exclusive, clipped to the frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthBox {
    pub target: u32,
    pub bbox: [f64; 4],
}

/// One rendered frame.
#[derive(Clone, Debug)]
pub struct SeqFrame {
    /// 16-bit counts, row-major.
    pub pixels: Vec<u16>,
    pub truth: Vec<TruthBox>,
}

/// A sequence: its scene and targets, frames rendered on demand.
#[derive(Clone, Debug)]
pub struct Sequence {
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    base: Vec<f64>,
    sky: Vec<bool>,
    clouds: Fractal,
    cloud_amp: f64,
    cloud_v: f64,
    cover: f64,
    cols: Vec<f64>,
    gain: f64,
    offset: f64,
    tnoise: f64,
    targets: Vec<Target>,
    seed: u64,
    index: u64,
}

impl Sequence {
    /// Sequence `index` of `seed`: `frames` frames of `width` x `height`;
    /// no targets when `with_targets` is false.
    pub fn new(seed: u64, index: u64, width: usize, height: usize, frames: usize, with_targets: bool) -> Self {
        let mut rng = Rng::new(seed, index);
        let (w, h) = (width as f64, height as f64);
        let hfrac = rng.uniform(0.5, 0.75);
        let wave = Noise::new(&mut rng, 1, width / 90 + 1);
        let horizon: Vec<f64> = (0..width).map(|x| hfrac * h + 10.0 * (wave.at(0.0, x as f64 / 90.0) - 0.5)).collect();
        let ground_noise = Fractal::new(&mut rng, h / 8.0 + 1.0, w / 8.0 + 1.0, 3);
        let texture = Noise::new(&mut rng, height / 2 + 1, width / 2 + 1);
        let (sky_lo, sky_hi) = (rng.uniform(0.06, 0.16), rng.uniform(0.14, 0.26));
        let gnd0 = 0.38 + rng.uniform(0.0, 0.06);
        let mut base = vec![0.0; width * height];
        let mut sky = vec![false; width * height];
        for y in 0..height {
            for x in 0..width {
                let hz = horizon.get(x).copied().unwrap_or(hfrac * h);
                let (yf, xf) = (y as f64, x as f64);
                let i = y * width + x;
                if yf < hz {
                    let t = (yf / hz).clamp(0.0, 1.0);
                    base[i] = sky_lo + sky_hi * t * t;
                    sky[i] = true;
                } else {
                    let t = ((yf - hz) / (h - hz).max(1.0)).clamp(0.0, 1.0);
                    base[i] = gnd0
                        + 0.16 * t
                        + 0.14 * (ground_noise.at(yf / 8.0, xf / 8.0) - 0.5)
                        + 0.03 * (texture.at(yf / 2.0, xf / 2.0) - 0.5);
                }
            }
        }
        // Static warm spots on the ground: distractors, not annotated.
        for _ in 0..(rng.next_u64() % 4) {
            let (cx, r, amp) = (rng.uniform(0.0, w), rng.uniform(1.5, 4.0), rng.uniform(0.15, 0.35));
            let cy = rng.uniform((hfrac * h + 15.0).min(h - 5.0), h - 5.0);
            stamp(&mut base, width, height, (cy, cx), (r, r), amp);
        }
        let frames_f = frames as f64;
        let cloud_v = rng.uniform(-1.5, 1.5);
        let clouds = Fractal::new(&mut rng, h / 28.0 + 1.0, (w + cloud_v.abs() * frames_f + 0.6 * h) / 110.0 + 1.0, 4);
        let cover = rng.uniform(0.35, 0.6);
        let cloud_amp = rng.uniform(0.05, 0.18);
        let cols: Vec<f64> = (0..width).map(|_| 0.008 * rng.normal()).collect();
        let (gain, offset) = (rng.uniform(0.85, 1.1), rng.uniform(-0.05, 0.08));
        let tnoise = rng.uniform(0.004, 0.012);
        let mut targets = Vec::new();
        if with_targets {
            let n = 1 + rng.next_u64() % 2;
            for _ in 0..n {
                targets.push(make_target(&mut rng, w, hfrac * h, frames));
            }
        }
        Self {
            width,
            height,
            frames,
            base,
            sky,
            clouds,
            cloud_amp,
            cloud_v,
            cover,
            cols,
            gain,
            offset,
            tnoise,
            targets,
            seed,
            index,
        }
    }

    /// Render frame `t` (0-based; the temporal noise has its own stream per
    /// frame, so frames can be rendered in any order).
    pub fn frame(&self, t: usize) -> SeqFrame {
        let (w, h) = (self.width, self.height);
        let mut rng = Rng::new(self.seed ^ 0x5EED_F4A3, (self.index << 20) | t as u64);
        let off = if self.cloud_v > 0.0 { self.cloud_v * t as f64 } else { -self.cloud_v * (self.frames - t) as f64 };
        let mut scene = self.base.clone();
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if self.sky.get(i).copied().unwrap_or(false) {
                    let (yf, xf) = (y as f64, x as f64 + off);
                    let c =
                        smoothstep(self.cover, self.cover + 0.3, self.clouds.at(yf / 28.0, (xf + 0.6 * yf) / 110.0));
                    scene[i] += self.cloud_amp * c;
                }
            }
        }
        let mut truth = Vec::new();
        for (k, tg) in self.targets.iter().enumerate() {
            let Some(&(cx, cy)) = tg.path.get(t) else { continue };
            if let Some(bbox) = stamp(&mut scene, w, h, (cy, cx), (tg.ry, tg.rx), tg.amp) {
                truth.push(TruthBox { target: k as u32, bbox });
            }
        }
        let pixels = scene
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let col = self.cols.get(i % w).copied().unwrap_or(0.0);
                let n = ((v + col) * self.gain + self.offset + self.tnoise * rng.normal()).clamp(0.0, 1.0);
                (COUNTS[0] + n * (COUNTS[1] - COUNTS[0])).round() as u16
            })
            .collect();
        SeqFrame { pixels, truth }
    }
}

/// Add `amp * bump` at centre (cy, cx) with radii (ry, rx); returns the
/// target's ground-truth box ([`truth_box`]), or None when none of its
/// pixels is in the frame.
fn stamp(
    scene: &mut [f64],
    w: usize,
    h: usize,
    (cy, cx): (f64, f64),
    (ry, rx): (f64, f64),
    amp: f64,
) -> Option<[f64; 4]> {
    // The blob's support with a pixel of margin, unclipped.
    let xs = ((cx - rx).floor() as i64 - 1, (cx + rx).ceil() as i64 + 2);
    let ys = ((cy - ry).floor() as i64 - 1, (cy + ry).ceil() as i64 + 2);
    for y in ys.0.max(0)..ys.1.min(h as i64) {
        for x in xs.0.max(0)..xs.1.min(w as i64) {
            if let Some(p) = scene.get_mut(y as usize * w + x as usize) {
                *p += amp * bump(y as f64, x as f64, cy, cx, ry, rx);
            }
        }
    }
    truth_box(w, h, xs, ys, |y, x| amp * bump(y as f64, x as f64, cy, cx, ry, rx))
}

/// The ground-truth box of a target (spec section 9): the bounding box, in
/// pixel-edge coordinates (x1, y1 exclusive), of the in-frame pixels where
/// the target's rendered contribution `contrib(y, x)` (after any optics
/// blur, before noise; this generator has no blur and no occluders) is at
/// least 10% of its peak contribution, the peak taken over the whole
/// window `xs` x `ys` (half-open, in pixels, not clipped to the frame, so
/// a target leaving the view keeps its own peak); None when no pixel in the
/// frame qualifies. A pixel's contribution is sampled at its integer index,
/// as the generators render it.
pub fn truth_box(
    w: usize,
    h: usize,
    xs: (i64, i64),
    ys: (i64, i64),
    contrib: impl Fn(i64, i64) -> f64,
) -> Option<[f64; 4]> {
    let mut peak = 0.0f64;
    for y in ys.0..ys.1 {
        for x in xs.0..xs.1 {
            peak = peak.max(contrib(y, x).abs());
        }
    }
    if !(peak > 0.0 && peak.is_finite()) {
        return None;
    }
    let mut bb: Option<[f64; 4]> = None;
    for y in ys.0.max(0)..ys.1.min(h as i64) {
        for x in xs.0.max(0)..xs.1.min(w as i64) {
            if contrib(y, x).abs() >= 0.1 * peak {
                let (xf, yf) = (x as f64, y as f64);
                bb = Some(match bb {
                    None => [xf, yf, xf + 1.0, yf + 1.0],
                    Some([a, b, c, d]) => [a.min(xf), b.min(yf), c.max(xf + 1.0), d.max(yf + 1.0)],
                });
            }
        }
    }
    bb
}

/// A target of the training generator's kinds flying in the sky (warm, or
/// faint one time in four): 2-20 px, 0.5-4 px per frame (fast ones, one in
/// five, 6-11), constant velocity plus a jitter of 0.3 px per frame; one in
/// three enters from the left or right edge, the others start inside and
/// may leave.
fn make_target(rng: &mut Rng, w: f64, horizon: f64, frames: usize) -> Target {
    let faint = rng.unit() < 0.25;
    let r = if rng.unit() < 0.5 { rng.uniform(1.0, 10.0) } else { rng.uniform(1.0, 4.5) };
    let aspect = rng.uniform(0.7, 1.3);
    let (rx, ry) = ((r * aspect).clamp(1.0, 10.0), (r / aspect).clamp(1.0, 10.0));
    let amp = if faint { rng.uniform(0.05, 0.09) } else { rng.uniform(0.18, 0.5) };
    let speed = if rng.unit() < 0.2 { rng.uniform(6.0, 11.0) } else { rng.uniform(0.5, 4.0) };
    let mut ang = rng.uniform(0.0, std::f64::consts::TAU);
    let ytop = 20.0;
    let ybot = (horizon - 25.0).max(ytop + 10.0);
    let mut cy = rng.uniform(ytop, ybot);
    let mut cx = rng.uniform(20.0, w - 20.0);
    if rng.unit() < 1.0 / 3.0 {
        let left = rng.unit() < 0.5;
        cx = if left { -8.0 - rng.uniform(0.0, 30.0) } else { w + 8.0 + rng.uniform(0.0, 30.0) };
        ang = if left { 0.0 } else { std::f64::consts::PI } + rng.uniform(-0.4, 0.4);
    }
    let (vx, vy) = (speed * ang.cos(), 0.5 * speed * ang.sin());
    let mut path = Vec::with_capacity(frames);
    for _ in 0..frames {
        path.push((cx + 0.3 * rng.normal(), cy + 0.3 * rng.normal()));
        cx += vx;
        cy = (cy + vy).clamp(ytop, ybot);
    }
    Target { rx, ry, amp, path }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_boxes_follow_the_targets() {
        let s = Sequence::new(7, 3, 160, 128, 6, true);
        let (a, b) = (s.frame(2), Sequence::new(7, 3, 160, 128, 6, true).frame(2));
        assert_eq!(a.pixels, b.pixels);
        assert_eq!(a.truth, b.truth);
        let empty = Sequence::new(7, 3, 160, 128, 6, false);
        assert!((0..6).all(|t| empty.frame(t).truth.is_empty()));
        // A blob of radius 8 centred on pixel (y 20, x 30), peak 1: pixels
        // with (1 - d^2)^2 >= 0.1, i.e. d^2 <= 1 - sqrt(0.1) = 0.68377,
        // |d| <= 0.82691 radii = 6.615 px: x in 24..=36, y in 14..=26 (the
        // old 2% rule gave 23..=37).
        let mut sc = vec![0.0; 64 * 64];
        let bb = stamp(&mut sc, 64, 64, (20.0, 30.0), (8.0, 8.0), 1.0);
        assert_eq!(bb, Some([24.0, 14.0, 37.0, 27.0]));
        // Cold targets (negative amplitude) by their magnitude.
        assert_eq!(stamp(&mut sc, 64, 64, (20.0, 30.0), (8.0, 8.0), -0.3), bb);
    }

    /// exp(-(dx^2 / (2 sx^2) + dy^2 / (2 sy^2))) of amplitude `a`.
    fn gauss(a: f64, (cy, cx): (f64, f64), (sy, sx): (f64, f64)) -> impl Fn(i64, i64) -> f64 {
        move |y, x| a * (-((x as f64 - cx).powi(2) / (2.0 * sx * sx) + (y as f64 - cy).powi(2) / (2.0 * sy * sy))).exp()
    }

    #[test]
    fn box_is_ten_percent_of_the_peak_of_a_gaussian_target() {
        // A Gaussian centred on pixel (10, 20), sigma_x 2, sigma_y 1: along
        // an axis exp(-d^2 / (2 s^2)) >= 0.1 <=> |d| <= s sqrt(2 ln 10) =
        // 2.1460 s: |dx| <= 4.292 -> x in 16..=24, |dy| <= 2.146 -> y in
        // 8..=12, so [16, 8, 25, 13) (the corners do not widen it: the
        // bounding box of an ellipse is its axes).
        let win = ((0, 64), (0, 64));
        assert_eq!(
            truth_box(64, 64, win.0, win.1, gauss(0.4, (10.0, 20.0), (1.0, 2.0))),
            Some([16.0, 8.0, 25.0, 13.0])
        );
        // Off the pixel grid: centre (10.5, 20.5), sigma 2 both; the peak over
        // pixels is exp(-0.25 / 8 * 2) = 0.93941; threshold 0.093941:
        // d^2 <= 8 ln(1 / 0.093941) = 18.921 -> along a row at dy 0.5:
        // dx^2 <= 18.671, |dx| <= 4.321 -> x in 17..=24 (dx -3.5..3.5, 4.5 is
        // too far); y alike in 7..=14.
        assert_eq!(
            truth_box(64, 64, win.0, win.1, gauss(1.0, (10.5, 20.5), (2.0, 2.0))),
            Some([17.0, 7.0, 25.0, 15.0])
        );
        // Clipped at the left edge; the peak (x -2, outside the frame) still
        // sets the threshold 0.1: x in -6..=2 -> 0..=2 in the frame; rows
        // from the widest in-frame column x 0 (dx 2): dy^2 / 2 <= ln 10 -
        // 4 / 8 = 1.8026, |dy| <= 1.899 -> y in 9..=11.
        let outside = gauss(1.0, (10.0, -2.0), (1.0, 2.0));
        assert_eq!(truth_box(64, 64, (-10, 10), (0, 30), outside), Some([0.0, 9.0, 3.0, 12.0]));
        assert_eq!(truth_box(64, 64, (-30, -10), (0, 30), gauss(1.0, (10.0, -20.0), (1.0, 2.0))), None);
        assert_eq!(truth_box(64, 64, win.0, win.1, |_, _| 0.0), None);
    }
}
