//! The pictures `detect` writes: boxes with labels and scores, and the
//! priority map as a heat-map overlay with the PAQI peaks and the gate.

use engine_core::format::ModelConfig;
use engine_core::{Detection, GateStats, Peak};

use crate::draw::{resize_bilinear, text_scale, text_size, turbo, Canvas, BLACK, LABEL_COLOURS, WHITE};

/// Boxes, `label score` tags and a header line over `base`.
pub fn render_detections(base: &Canvas, dets: &[Detection], header: &str) -> Canvas {
    let mut c = base.clone();
    let s = text_scale(c.width, c.height);
    let thick = s.max(1);
    for d in dets.iter().rev() {
        // Worst first, so the best boxes end on top.
        let col = LABEL_COLOURS[d.label as usize % LABEL_COLOURS.len()];
        let [x0, y0, x1, y1] = d.bbox.map(|v| if v.is_finite() { f64::from(v) } else { 0.0 });
        let (bx0, by0) = (x0.floor() as i64, y0.floor() as i64);
        let (bx1, by1) = ((x1.ceil() as i64 - 1).max(bx0), (y1.ceil() as i64 - 1).max(by0));
        // Keep a box at least 3 px wide so tiny targets stay visible.
        let (bx1, by1) = (bx1.max(bx0 + 2), by1.max(by0 + 2));
        c.rect(bx0 - thick, by0 - thick, bx1 + thick, by1 + thick, thick, col);
        let tag = format!("{} {:.2}", d.label, d.score);
        let (_, th) = text_size(&tag, s);
        let ty = if by0 - thick - th - 2 * s >= 0 { by0 - thick - th - s } else { by1 + thick + 2 * s };
        c.text(bx0, ty, &tag, s, col, Some(BLACK));
    }
    let hs = fit_scale(header, s, c.width as i64 - 4 * s);
    c.text(2 * s, c.height as i64 - 9 * hs, header, hs, WHITE, Some(BLACK));
    c
}

/// `P` (`[hp, wp]`) bilinearly upsampled to the frame, min-max normalised,
/// in the turbo colormap at 50% over `base`; peaks as crosses
/// numbered in selection order; gate decision and statistics as text; a
/// colour bar on the right.
pub fn render_priority(
    base: &Canvas,
    map: &[f32],
    cfg: &ModelConfig,
    peaks: &[Peak],
    gate: Option<GateStats>,
    header: &str,
) -> Canvas {
    let mut c = base.clone();
    let (w, h) = (c.width, c.height);
    let [hp, wp] = cfg.priority_grid;
    let up = resize_bilinear(map, hp, wp, h, w);
    let finite = || map.iter().copied().filter(|v| v.is_finite());
    let pmax = finite().fold(0.0f32, f32::max);
    let pmin = finite().fold(pmax, f32::min);
    let span = if pmax > pmin { pmax - pmin } else { 1.0 };
    for (i, &v) in up.iter().enumerate() {
        let (x, y) = ((i % w) as i64, (i / w) as i64);
        c.blend(x, y, turbo((v - pmin) / span), 0.5);
    }
    let s = text_scale(w, h);
    // Colour bar.
    let bar_h = (h as i64 / 3).max(16);
    let bar_w = (4 * s).max(4);
    let bx = w as i64 - bar_w - 3 * s - text_size("0.0000", s).0;
    let by = 2 * s;
    for j in 0..bar_h {
        let v = 1.0 - j as f32 / (bar_h - 1).max(1) as f32;
        c.fill_rect(bx, by + j, bx + bar_w, by + j + 1, turbo(v), 1.0);
    }
    c.rect(bx - 1, by - 1, bx + bar_w, by + bar_h, 1, WHITE);
    c.text(bx + bar_w + 2 * s, by, &format!("{pmax:.4}"), s, WHITE, Some(BLACK));
    c.text(bx + bar_w + 2 * s, by + bar_h - 7 * s, &format!("{pmin:.4}"), s, WHITE, Some(BLACK));

    let mut lines = vec![String::from(header), format!("PRIORITY MAP {hp}X{wp}, MAX P {pmax:.4}")];
    match gate {
        Some(g) => lines.extend(gate_lines(&g, cfg)),
        None => lines.push(String::from("NO PAQI IN THIS MODEL (NO PEAKS, NO GATE)")),
    }
    // Text at the bottom left (targets are usually up in the sky).
    let mut y = h as i64 - 2 * s - lines.iter().map(|l| 10 * fit_scale(l, s, bx - 4 * s)).sum::<i64>();
    for l in &lines {
        let ls = fit_scale(l, s, bx - 4 * s);
        c.text(2 * s, y + ls, l, ls, WHITE, Some(BLACK));
        y += 10 * ls;
    }
    // Peaks last, on top of everything.
    for (m, p) in peaks.iter().enumerate() {
        let px = (f64::from(p.x) * w as f64).round() as i64;
        let py = (f64::from(p.y) * h as f64).round() as i64;
        let r = 4 * s + 2;
        c.cross(px, py, r, s, WHITE, BLACK);
        c.text(px + r + s, py - r, &format!("#{} {:.4}", m + 1, p.value), s, WHITE, Some(BLACK));
    }
    c
}

/// The largest scale up to `s` at which `text` is at most `width` wide.
fn fit_scale(text: &str, s: i64, width: i64) -> i64 {
    let mut ls = s;
    while ls > 1 && text_size(text, ls).0 > width {
        ls -= 1;
    }
    ls
}

/// The gate decision and its three statistics against their thresholds.
pub fn gate_lines(g: &GateStats, cfg: &ModelConfig) -> Vec<String> {
    let p = &cfg.paqi;
    let mut failed = Vec::new();
    if g.max < p.gate_max {
        failed.push("MAX");
    }
    if g.entropy > p.gate_entropy {
        failed.push("ENTROPY");
    }
    if cfg.paqi.k >= 2 && g.ratio < p.gate_ratio {
        failed.push("TOP1/TOP2");
    }
    let decision = if !p.gate {
        String::from("GATE OFF: PEAKS ALWAYS USED")
    } else if g.accepted {
        format!("GATE ACCEPTED: {} QUERIES ADDED", cfg.paqi_queries())
    } else {
        format!("GATE REJECTED: {}", failed.join(", "))
    };
    let ratio = if g.ratio.is_finite() { format!("{:.3}", g.ratio) } else { String::from("INF") };
    let ok = |pass: bool| if pass { "OK" } else { "FAIL" };
    let mut out = vec![
        decision,
        format!("MAX P {:.4} (>= {}) {}", g.max, p.gate_max, ok(g.max >= p.gate_max)),
        format!("ENTROPY {:.3} (<= {}) {}", g.entropy, p.gate_entropy, ok(g.entropy <= p.gate_entropy)),
    ];
    if cfg.paqi.k >= 2 {
        out.push(format!("TOP1/TOP2 {ratio} (>= {}) {}", p.gate_ratio, ok(g.ratio >= p.gate_ratio)));
    }
    out
}
