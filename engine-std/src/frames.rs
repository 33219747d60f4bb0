//! Frames from files: decoding (PNG, JPEG, TIFF, PGM/PNM through `image`),
//! the 16-bit window, and the list of inputs (files and folders).

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use engine_core::{Frame, Pixels};

use crate::error::Error;

/// File extensions taken from a folder (case-insensitive).
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "tif", "tiff", "pgm", "ppm", "pnm", "pbm", "pam"];

/// Most pixels of a picture `detect` draws: a larger frame is drawn shrunk
/// by the smallest whole factor that fits (so a hostile 16384x16384 frame
/// costs a 4096x4096 canvas, not sixteen times that, per picture).
pub const MAX_DRAW_PIXELS: usize = 4096 * 4096;

/// The whole factor a `width` x `height` frame is shrunk by for drawing.
pub fn draw_scale(width: usize, height: usize) -> usize {
    let mut k = 1;
    while width.div_ceil(k).saturating_mul(height.div_ceil(k)) > MAX_DRAW_PIXELS {
        k += 1;
    }
    k
}

/// Decoded pixels in one of the engine's three frame formats.
#[derive(Clone, Debug)]
pub enum FramePixels {
    /// 8-bit gray.
    Gray8 { width: usize, height: usize, data: Vec<u8> },
    /// 8-bit RGB, interleaved.
    Rgb8 { width: usize, height: usize, data: Vec<u8> },
    /// 16-bit gray (raw thermal counts).
    Gray16 { width: usize, height: usize, data: Vec<u16> },
}

impl FramePixels {
    /// Decode an image file. The format is recognised from the content
    /// (falling back to the extension). 8-bit gray, 16-bit gray and 8-bit
    /// RGB are kept as they are; gray+alpha drops its alpha (keeping 8 or 16
    /// bits); RGBA, 16-bit RGB(A) and float images become 8-bit RGB.
    pub fn load(path: &Path) -> Result<Self, Error> {
        let shown = path.display();
        let reader = image::ImageReader::open(path).map_err(|e| Error::failed(format!("{shown}: cannot open: {e}")))?;
        let reader = reader.with_guessed_format().map_err(|e| Error::failed(format!("{shown}: cannot read: {e}")))?;
        if reader.format().is_none() {
            return Err(Error::failed(format!(
                "{shown}: unsupported or unrecognised image format (PNG, JPEG, TIFF and PGM/PNM are read)"
            )));
        }
        let img = reader.decode().map_err(|e| Error::failed(format!("{shown}: cannot decode: {e}")))?;
        Ok(Self::from_dynamic(img))
    }

    /// Convert a decoded image.
    pub fn from_dynamic(img: image::DynamicImage) -> Self {
        let (width, height) = (img.width() as usize, img.height() as usize);
        match img {
            image::DynamicImage::ImageLuma8(b) => Self::Gray8 { width, height, data: b.into_raw() },
            image::DynamicImage::ImageLumaA8(_) => Self::Gray8 { width, height, data: img.to_luma8().into_raw() },
            image::DynamicImage::ImageLuma16(b) => Self::Gray16 { width, height, data: b.into_raw() },
            image::DynamicImage::ImageLumaA16(_) => Self::Gray16 { width, height, data: img.to_luma16().into_raw() },
            image::DynamicImage::ImageRgb8(b) => Self::Rgb8 { width, height, data: b.into_raw() },
            other => Self::Rgb8 { width, height, data: other.to_rgb8().into_raw() },
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        match self {
            Self::Gray8 { width, .. } | Self::Rgb8 { width, .. } | Self::Gray16 { width, .. } => *width,
        }
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        match self {
            Self::Gray8 { height, .. } | Self::Rgb8 { height, .. } | Self::Gray16 { height, .. } => *height,
        }
    }

    /// "gray8", "rgb8" or "gray16".
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Gray8 { .. } => "gray8",
            Self::Rgb8 { .. } => "rgb8",
            Self::Gray16 { .. } => "gray16",
        }
    }

    /// Borrow as an engine frame.
    pub fn frame(&self) -> Frame<'_> {
        match self {
            Self::Gray8 { width, height, data } => {
                Frame { width: *width, height: *height, pixels: Pixels::Gray8(data) }
            }
            Self::Rgb8 { width, height, data } => Frame { width: *width, height: *height, pixels: Pixels::Rgb8(data) },
            Self::Gray16 { width, height, data } => {
                Frame { width: *width, height: *height, pixels: Pixels::Gray16(data) }
            }
        }
    }

    /// Apply a `--window` to a 16-bit frame (8-bit frames are unchanged).
    ///
    /// The engine maps a 16-bit value `v` to `clamp((v - lo_m) / (hi_m -
    /// lo_m), 0, 1)` with the model's `u16_window` `[lo_m, hi_m]` (or `v /
    /// 65535` without one), per pixel, before the resize. To make it see the
    /// window `[lo, hi]` instead, each value is replaced by `round(lo_m + t *
    /// (hi_m - lo_m))` with `t = clamp((v - lo) / (hi - lo), 0, 1)`: the
    /// engine then computes `t` itself, exactly up to the 16-bit rounding of
    /// the stored value (at most half a count of the model's range, 7.6e-6
    /// of full scale for the default range).
    pub fn apply_window(&mut self, window: Window, model_window: Option<[f32; 2]>) {
        if let Self::Gray16 { data, .. } = self {
            let [mlo, mhi] = match model_window {
                Some([a, b]) => [f64::from(a).clamp(0.0, 65535.0), f64::from(b).clamp(0.0, 65535.0)],
                None => [0.0, 65535.0],
            };
            let (lo, span) = (window.lo, window.hi - window.lo);
            for v in data.iter_mut() {
                let t = ((f64::from(*v) - lo) / span).clamp(0.0, 1.0);
                *v = (mlo + t * (mhi - mlo)).round().clamp(0.0, 65535.0) as u16;
            }
        }
    }

    /// [`display_rgb`](Self::display_rgb) shrunk by the whole factor `k`:
    /// each output pixel is the mean of its `k` x `k` block (clipped at the
    /// right and bottom edges); `k <= 1` is `display_rgb` itself. Returns
    /// (width, height, pixels); nothing of the full size is allocated.
    pub fn display_rgb_scaled(&self, window: Option<Window>, k: usize) -> (usize, usize, Vec<u8>) {
        let (w, h) = (self.width(), self.height());
        if k <= 1 {
            return (w, h, self.display_rgb(window));
        }
        let (ow, oh) = (w.div_ceil(k), h.div_ceil(k));
        let (lo, span) = self.gray16_range(window);
        let g16 = |v: u16| (((f64::from(v) - lo) / span).clamp(0.0, 1.0) * 255.0).round() as u8;
        let px = |i: usize| -> [u8; 3] {
            match self {
                Self::Gray8 { data, .. } => {
                    let v = data.get(i).copied().unwrap_or(0);
                    [v, v, v]
                }
                Self::Rgb8 { data, .. } => match data.get(3 * i..3 * i + 3) {
                    Some(p) => [p[0], p[1], p[2]],
                    None => [0; 3],
                },
                Self::Gray16 { data, .. } => {
                    let g = g16(data.get(i).copied().unwrap_or(0));
                    [g, g, g]
                }
            }
        };
        let mut out = Vec::with_capacity(ow * oh * 3);
        for oy in 0..oh {
            let ys = oy * k..((oy + 1) * k).min(h);
            for ox in 0..ow {
                let xs = ox * k..((ox + 1) * k).min(w);
                let mut sum = [0u64; 3];
                for y in ys.clone() {
                    for x in xs.clone() {
                        for (s, v) in sum.iter_mut().zip(px(y * w + x)) {
                            *s += u64::from(v);
                        }
                    }
                }
                let n = (ys.len() * xs.len()).max(1) as u64;
                out.extend(sum.map(|s| ((s + n / 2) / n) as u8));
            }
        }
        (ow, oh, out)
    }

    /// The 16-bit display range: `window`, else the frame's minimum to
    /// maximum; (lo, span) with span > 0.
    fn gray16_range(&self, window: Option<Window>) -> (f64, f64) {
        let (lo, hi) = match (window, self) {
            (Some(w), _) => (w.lo, w.hi),
            (None, Self::Gray16 { data, .. }) => {
                let lo = data.iter().copied().min().unwrap_or(0);
                let hi = data.iter().copied().max().unwrap_or(0);
                (f64::from(lo), f64::from(hi))
            }
            (None, _) => (0.0, 1.0),
        };
        (lo, if hi > lo { hi - lo } else { 1.0 })
    }

    /// An 8-bit RGB view for drawing. 16-bit frames are shown through
    /// `window` when given, else stretched from their minimum to maximum.
    pub fn display_rgb(&self, window: Option<Window>) -> Vec<u8> {
        match self {
            Self::Gray8 { data, .. } => data.iter().flat_map(|&v| [v, v, v]).collect(),
            Self::Rgb8 { data, .. } => data.clone(),
            Self::Gray16 { data, .. } => {
                let (lo, span) = self.gray16_range(window);
                data.iter()
                    .flat_map(|&v| {
                        let g = (((f64::from(v) - lo) / span).clamp(0.0, 1.0) * 255.0).round() as u8;
                        [g, g, g]
                    })
                    .collect()
            }
        }
    }
}

/// A linear window `LO:HI` for 16-bit frames (LO maps to 0, HI to 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Window {
    pub lo: f64,
    pub hi: f64,
}

impl Window {
    /// Parse `LO:HI` (also `LO,HI`).
    pub fn parse(s: &str) -> Result<Self, Error> {
        let bad = || Error::usage(format!("--window: `{s}` is not LO:HI with finite numbers and HI > LO"));
        let (a, b) = s.split_once(':').or_else(|| s.split_once(',')).ok_or_else(bad)?;
        let lo: f64 = a.trim().parse().map_err(|_| bad())?;
        let hi: f64 = b.trim().parse().map_err(|_| bad())?;
        if !(lo.is_finite() && hi.is_finite() && hi > lo) {
            return Err(bad());
        }
        Ok(Self { lo, hi })
    }
}

fn has_image_extension(p: &Path) -> bool {
    p.extension().and_then(|e| e.to_str()).is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

/// Natural order: runs of digits compare as numbers ("f2" < "f10").
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return a.cmp(b),
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(p), Some(q)) if p.is_ascii_digit() && q.is_ascii_digit() => {
                let nx = x.iter().take_while(|c| c.is_ascii_digit()).count();
                let ny = y.iter().take_while(|c| c.is_ascii_digit()).count();
                let (dx, dy) = (&x[..nx], &y[..ny]);
                let tx = dx.iter().position(|&c| c != b'0').map_or(&dx[nx..], |i| &dx[i..]);
                let ty = dy.iter().position(|&c| c != b'0').map_or(&dy[ny..], |i| &dy[i..]);
                let o = tx.len().cmp(&ty.len()).then_with(|| tx.cmp(ty));
                if o != Ordering::Equal {
                    return o;
                }
                x = &x[nx..];
                y = &y[ny..];
            }
            (Some(p), Some(q)) => {
                if p != q {
                    return p.cmp(q);
                }
                x = &x[1..];
                y = &y[1..];
            }
        }
    }
}

/// Expand the command line's inputs: a folder contributes its image files
/// (by extension, not recursively) in natural order; a file is kept as given
/// (a missing or unreadable one fails later, per frame). An empty folder, or
/// no input at all, is an error.
pub fn collect_inputs(inputs: &[PathBuf]) -> Result<Vec<PathBuf>, Error> {
    if inputs.is_empty() {
        return Err(Error::usage("no input images or folders given"));
    }
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let rd =
                std::fs::read_dir(p).map_err(|e| Error::failed(format!("{}: cannot list folder: {e}", p.display())))?;
            let mut files: Vec<PathBuf> = Vec::new();
            for entry in rd {
                let entry = entry.map_err(|e| Error::failed(format!("{}: cannot list folder: {e}", p.display())))?;
                let path = entry.path();
                if path.is_file() && has_image_extension(&path) {
                    files.push(path);
                }
            }
            if files.is_empty() {
                return Err(Error::failed(format!(
                    "{}: the folder holds no image files ({})",
                    p.display(),
                    IMAGE_EXTENSIONS.join(", ")
                )));
            }
            files.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut v = vec!["f10.png", "f2.png", "f1.png", "f02.png", "a.png"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, ["a.png", "f1.png", "f02.png", "f2.png", "f10.png"]);
    }

    #[test]
    fn drawings_are_bounded_and_block_averaged() {
        assert_eq!(draw_scale(640, 512), 1);
        assert_eq!(draw_scale(4096, 4096), 1);
        assert_eq!(draw_scale(4097, 4096), 2);
        assert_eq!(draw_scale(16384, 16384), 4);
        assert_eq!(draw_scale(16384, 1), 1);
        for (w, h) in [(16384, 16384), (16384, 16383), (10000, 3), (5000, 5000)] {
            let k = draw_scale(w, h);
            assert!(w.div_ceil(k) * h.div_ceil(k) <= MAX_DRAW_PIXELS, "{w}x{h}");
            assert!(
                k == 1 || w.div_ceil(k - 1) * h.div_ceil(k - 1) > MAX_DRAW_PIXELS,
                "{w}x{h}: {k} is not the smallest"
            );
        }
        // 5x3 gray frame shrunk by 2: blocks [0,1;5,6], [2,3;7,8], [4;9], [10,11], [12,13], [14].
        let f = FramePixels::Gray8 { width: 5, height: 3, data: (0..15).map(|v| v * 10).collect() };
        let (w, h, rgb) = f.display_rgb_scaled(None, 2);
        assert_eq!((w, h), (3, 2));
        let gray: Vec<u8> = rgb.chunks(3).map(|p| p[0]).collect();
        assert_eq!(gray, [30, 50, 65, 105, 125, 140]);
        assert_eq!(f.display_rgb_scaled(None, 1).2, f.display_rgb(None));
    }

    #[test]
    fn window_parse_and_apply() {
        assert!(Window::parse("10:5").is_err());
        assert!(Window::parse("x:5").is_err());
        let w = Window::parse("1000:3000").unwrap_or(Window { lo: 0.0, hi: 1.0 });
        assert_eq!(w, Window { lo: 1000.0, hi: 3000.0 });
        let mut f = FramePixels::Gray16 { width: 4, height: 1, data: vec![0, 1000, 2000, 60000] };
        f.apply_window(w, None);
        match f {
            FramePixels::Gray16 { data, .. } => assert_eq!(data, vec![0, 0, 32768, 65535]),
            _ => unreachable!(),
        }
    }
}
