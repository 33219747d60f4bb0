//! A small RGB canvas: rectangles, lines, crosses, a built-in 5x7 bitmap
//! font, the turbo colormap and PNG output. Everything is clipped to the
//! canvas, so coordinates from a model (or anywhere) cannot index outside.

use std::path::Path;

use crate::error::{Error, Result};

/// An RGB colour.
pub type Rgb = [u8; 3];

/// Colours for labels 0, 1, 2, ... (cycled).
pub const LABEL_COLOURS: [Rgb; 8] = [
    [255, 64, 64],
    [64, 220, 64],
    [64, 160, 255],
    [255, 200, 0],
    [255, 64, 255],
    [0, 230, 230],
    [255, 140, 0],
    [180, 120, 255],
];

/// White.
pub const WHITE: Rgb = [255, 255, 255];
/// Black.
pub const BLACK: Rgb = [0, 0, 0];

/// An 8-bit RGB image, row-major, interleaved.
#[derive(Clone, Debug)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with one colour.
    pub fn new(width: usize, height: usize, fill: Rgb) -> Self {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&fill);
        }
        Self { width, height, data }
    }

    /// Wrap RGB pixels (`data.len()` must be `width * height * 3`).
    pub fn from_rgb(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != width * height * 3 {
            return Err(Error::failed("internal: canvas size does not match its pixels"));
        }
        Ok(Self { width, height, data })
    }

    /// Set one pixel (ignored outside the canvas).
    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        if let Some(p) = self.data.get_mut(i..i + 3) {
            p.copy_from_slice(&c);
        }
    }

    /// Read one pixel (black outside).
    pub fn get(&self, x: usize, y: usize) -> Rgb {
        let i = (y * self.width + x) * 3;
        match self.data.get(i..i + 3) {
            Some(p) => [p[0], p[1], p[2]],
            None => BLACK,
        }
    }

    /// Blend `c` over one pixel with opacity `a` in 0..=1.
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, a: f32) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        if let Some(p) = self.data.get_mut(i..i + 3) {
            for (o, &v) in p.iter_mut().zip(&c) {
                *o = (f32::from(*o) * (1.0 - a) + f32::from(v) * a).round().clamp(0.0, 255.0) as u8;
            }
        }
    }

    /// Fill `[x0, x1) x [y0, y1)`.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb, alpha: f32) {
        let (x0, x1) = (x0.max(0), x1.min(self.width as i64));
        let (y0, y1) = (y0.max(0), y1.min(self.height as i64));
        for y in y0..y1 {
            for x in x0..x1 {
                if alpha >= 1.0 {
                    self.put(x, y, c);
                } else {
                    self.blend(x, y, c, alpha);
                }
            }
        }
    }

    /// Outline of the box with corners (x0, y0) and (x1, y1) (inclusive),
    /// `thick` pixels wide, drawn inwards.
    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, thick: i64, c: Rgb) {
        let (x0, x1) = (x0.min(x1), x0.max(x1));
        let (y0, y1) = (y0.min(y1), y0.max(y1));
        let t = thick.max(1);
        self.fill_rect(x0, y0, x1 + 1, (y0 + t).min(y1 + 1), c, 1.0);
        self.fill_rect(x0, (y1 + 1 - t).max(y0), x1 + 1, y1 + 1, c, 1.0);
        self.fill_rect(x0, y0, (x0 + t).min(x1 + 1), y1 + 1, c, 1.0);
        self.fill_rect((x1 + 1 - t).max(x0), y0, x1 + 1, y1 + 1, c, 1.0);
    }

    /// A line (Bresenham) of square dots `thick` pixels wide, clipped to
    /// the canvas first (so absurd coordinates cost nothing).
    pub fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, thick: i64, c: Rgb) {
        let t = thick.max(1);
        let m = t as f64;
        let Some((x0, y0, x1, y1)) = clip_line(
            [x0 as f64, y0 as f64, x1 as f64, y1 as f64],
            [-m, -m, self.width as f64 + m, self.height as f64 + m],
        ) else {
            return;
        };
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        let h = t / 2;
        for _ in 0..=(dx - dy) {
            self.fill_rect(x - h, y - h, x - h + t, y - h + t, c, 1.0);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// An X-shaped cross of half-size `r` centred on (x, y), with an outline.
    pub fn cross(&mut self, x: i64, y: i64, r: i64, thick: i64, c: Rgb, outline: Rgb) {
        for (t, col) in [(thick + 2, outline), (thick, c)] {
            self.line(x - r, y - r, x + r, y + r, t, col);
            self.line(x - r, y + r, x + r, y - r, t, col);
        }
    }

    /// Draw `text` with its top-left corner at (x, y), glyphs scaled by
    /// `scale`, optionally on a translucent background box.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, c: Rgb, bg: Option<Rgb>) {
        let s = scale.max(1);
        let (w, h) = text_size(text, s);
        if let Some(b) = bg {
            self.fill_rect(x - s, y - s, x + w + s, y + h + s, b, 0.65);
        }
        let mut cx = x;
        for ch in text.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        let px = cx + col * s;
                        let py = y + row as i64 * s;
                        self.fill_rect(px, py, px + s, py + s, c, 1.0);
                    }
                }
            }
            cx += 6 * s;
        }
    }

    /// Write as PNG.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let (w, h) = (
            u32::try_from(self.width).map_err(|_| Error::failed("image too wide"))?,
            u32::try_from(self.height).map_err(|_| Error::failed("image too tall"))?,
        );
        let img = image::RgbImage::from_raw(w, h, self.data.clone())
            .ok_or_else(|| Error::failed("internal: canvas size does not match its pixels"))?;
        img.save_with_format(path, image::ImageFormat::Png)
            .map_err(|e| Error::failed(format!("cannot write {}: {e}", path.display())))
    }
}

/// Liang-Barsky: the part of the segment inside `[xmin, ymin, xmax, ymax]`,
/// rounded to integers.
fn clip_line(p: [f64; 4], b: [f64; 4]) -> Option<(i64, i64, i64, i64)> {
    let [x0, y0, x1, y1] = p;
    let (dx, dy) = (x1 - x0, y1 - y0);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (pk, qk) in [(-dx, x0 - b[0]), (dx, b[2] - x0), (-dy, y0 - b[1]), (dy, b[3] - y0)] {
        if pk == 0.0 {
            if qk < 0.0 {
                return None;
            }
        } else {
            let r = qk / pk;
            if pk < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if t0 > t1 || !(t0.is_finite() && t1.is_finite()) {
        return None;
    }
    let r = |v: f64| v.round() as i64;
    Some((r(x0 + t0 * dx), r(y0 + t0 * dy), r(x0 + t1 * dx), r(y0 + t1 * dy)))
}

/// Width and height in pixels of `text` at `scale` (one line).
pub fn text_size(text: &str, scale: i64) -> (i64, i64) {
    let n = text.chars().count() as i64;
    ((6 * n - 1).max(0) * scale, 7 * scale)
}

/// A text scale that reads well on a frame of this size.
pub fn text_scale(width: usize, height: usize) -> i64 {
    ((width.min(height) as f64 / 320.0).round() as i64).clamp(1, 8)
}

/// The 5x7 glyph of `ch`: seven rows, bit 4 = leftmost column. Lower case
/// is drawn as upper case; characters without a glyph as `?`.
pub fn glyph(ch: char) -> [u8; 7] {
    match ch.to_ascii_uppercase() {
        ' ' => [0, 0, 0, 0, 0, 0, 0],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        ';' => [0, 0x0C, 0x0C, 0, 0x0C, 0x04, 0x08],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '#' => [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A],
        '!' => [0x04, 0x04, 0x04, 0x04, 0x04, 0, 0x04],
        '*' => [0, 0x04, 0x15, 0x0E, 0x15, 0x04, 0],
        '\'' => [0x04, 0x04, 0x08, 0, 0, 0, 0],
        '"' => [0x0A, 0x0A, 0, 0, 0, 0, 0],
        '|' => [0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        '^' => [0x04, 0x0A, 0x11, 0, 0, 0, 0],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0, 0x04],
    }
}

/// The turbo colormap (Google, 2019) at `x` in 0..=1, from its published
/// degree-5 polynomial fit (a few percent off the table at the very ends):
/// near-black, blue, cyan, green and yellow to dark red.
pub fn turbo(x: f32) -> Rgb {
    let x = f64::from(if x.is_finite() { x.clamp(0.0, 1.0) } else { 0.0 });
    let p = |c: [f64; 6]| -> u8 {
        let v = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))));
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    [
        p([0.135_721_38, 4.615_392_60, -42.660_322_58, 132.131_082_34, -152.942_393_96, 59.286_379_43]),
        p([0.091_402_61, 2.194_188_39, 4.842_966_58, -14.185_033_33, 4.277_298_57, 2.829_566_04]),
        p([0.106_673_30, 12.641_946_08, -60.582_048_36, 110.362_767_71, -89.903_109_12, 27.348_249_73]),
    ]
}

/// torch-style bilinear upsampling (align_corners=False) of a `[h, w]` map to
/// `[oh, ow]`.
pub fn resize_bilinear(src: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    let taps = |inp: usize, out: usize| -> Vec<(usize, usize, f32)> {
        let scale = inp as f64 / out as f64;
        (0..out)
            .map(|d| {
                let s = (scale * (d as f64 + 0.5) - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(inp.saturating_sub(1));
                let l = (s - i0 as f64).clamp(0.0, 1.0) as f32;
                let i1 = if i0 + 1 < inp { i0 + 1 } else { i0 };
                (i0, i1, l)
            })
            .collect()
    };
    if h == 0 || w == 0 || src.len() < h * w {
        return vec![0.0; oh * ow];
    }
    let ty = taps(h, oh);
    let tx = taps(w, ow);
    let mut out = Vec::with_capacity(oh * ow);
    for &(y0, y1, ly) in &ty {
        for &(x0, x1, lx) in &tx {
            let a = src[y0 * w + x0] * (1.0 - lx) + src[y0 * w + x1] * lx;
            let b = src[y1 * w + x0] * (1.0 - lx) + src[y1 * w + x1] * lx;
            out.push(a * (1.0 - ly) + b * ly);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_ends() {
        let lo = turbo(0.0);
        let mid = turbo(0.5);
        let hi = turbo(1.0);
        assert!(lo.iter().map(|&v| u32::from(v)).sum::<u32>() < 120, "{lo:?}");
        assert!(turbo(0.15)[2] > 200, "{:?}", turbo(0.15));
        assert!(mid[1] > 200, "{mid:?}");
        assert!(hi[0] > hi[1] && hi[0] > hi[2], "{hi:?}");
    }

    #[test]
    fn clipped_drawing_never_panics() {
        let mut c = Canvas::new(10, 8, BLACK);
        c.rect(-5, -5, 100, 100, 3, WHITE);
        c.line(-1000, -1000, 1000, 1000, 2, WHITE);
        c.line(i64::from(i32::MIN), 0, i64::from(i32::MAX), 5, 1, WHITE);
        c.cross(9, 7, 4, 1, WHITE, BLACK);
        c.text(-3, 5, "GATE 0.5 x?", 2, WHITE, Some(BLACK));
        assert_eq!(c.get(0, 0), WHITE);
    }

    #[test]
    fn bilinear_identity_and_constant() {
        let src: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(resize_bilinear(&src, 3, 4, 3, 4), src);
        let up = resize_bilinear(&[2.0; 4], 2, 2, 7, 5);
        assert!(up.iter().all(|&v| (v - 2.0).abs() < 1e-6));
    }
}
