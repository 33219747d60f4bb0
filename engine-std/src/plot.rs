//! The PR-curve picture of `eval --pr-png`.

use crate::draw::{text_size, Canvas, BLACK, WHITE};
use crate::pr_curve::{Curve, OpPoint};

const W: usize = 720;
const H: usize = 600;

/// Precision (y) against recall (x) of the pooled curve, with the best-F1
/// and the fixed-threshold points marked and mAP50 in the title.
pub fn pr_plot(curve: &Curve, map50: Option<f64>, best: &OpPoint, fixed: &OpPoint) -> Canvas {
    let mut c = Canvas::new(W, H, WHITE);
    let s = 2;
    let (left, right, top, bottom) = (90i64, W as i64 - 40, 70i64, H as i64 - 80);
    let px = |x: f64| left + ((right - left) as f64 * x.clamp(0.0, 1.0)).round() as i64;
    let py = |y: f64| bottom - ((bottom - top) as f64 * y.clamp(0.0, 1.0)).round() as i64;
    let grid = [220, 220, 220];
    for i in 0..=5 {
        let v = i as f64 / 5.0;
        c.line(px(v), top, px(v), bottom, 1, grid);
        c.line(left, py(v), right, py(v), 1, grid);
        let label = format!("{v:.1}");
        let (tw, th) = text_size(&label, s);
        c.text(px(v) - tw / 2, bottom + 8, &label, s, BLACK, None);
        c.text(left - tw - 8, py(v) - th / 2, &label, s, BLACK, None);
    }
    c.rect(left, top, right, bottom, 2, BLACK);
    let (tw, _) = text_size("RECALL", s);
    c.text((left + right) / 2 - tw / 2, bottom + 36, "RECALL", s, BLACK, None);
    c.text(8, top - 24, "PRECISION", s, BLACK, None);
    let map = map50.map_or_else(|| String::from("N/A"), |m| format!("{:.2}", 100.0 * m));
    c.text(left, 16, &format!("PR CURVE (IOU 0.5, POOLED)  MAP50 {map}"), s, BLACK, None);

    let blue = [30, 90, 200];
    // The curve starts at recall 0 with the first point's precision.
    let mut prev: Option<(i64, i64)> = curve.points.first().map(|p| (px(0.0), py(p.precision)));
    for p in &curve.points {
        let q = (px(p.recall), py(p.precision));
        if let Some((x0, y0)) = prev {
            c.line(x0, y0, q.0, q.1, 2, blue);
        }
        prev = Some(q);
    }
    let mark = |c: &mut Canvas, p: &OpPoint, col: [u8; 3], name: &str, row: i64| {
        let (x, y) = (px(p.recall), py(p.precision));
        c.cross(x, y, 7, 2, col, WHITE);
        let t = p.threshold.map_or_else(|| String::from("-"), |t| format!("{t:.3}"));
        let text = format!("{name} T {t}: P {:.3} R {:.3} F1 {:.3}", p.precision, p.recall, p.f1);
        c.cross(left + 16, bottom - 20 - row * 22, 5, 2, col, WHITE);
        c.text(left + 30, bottom - 27 - row * 22, &text, s, col, None);
    };
    mark(&mut c, fixed, [20, 150, 40], "FIXED", 0);
    mark(&mut c, best, [210, 40, 40], "BEST F1", 1);
    c
}
