//! `gaze-detr info`: what a weight file holds and what running it costs.

use std::fmt::Write as _;

use engine_core::Workspace;

use crate::error::Result;
use crate::model_file::{human_bytes, LoadedModel, WeightFile, Weights};

/// The paper's name for a module set.
pub fn module_set_meaning(set: &str) -> &'static str {
    match set {
        "M0" => "plain DINO",
        "M1" => "DINO + priority head (priority loss only)",
        "M2" => "DINO + priority head + RPFM",
        "M3" => "DINO + priority head + PAQI",
        "M4" => "DINO + priority head + RPFM + PAQI (full Gaze-DETR)",
        _ => "unknown combination",
    }
}

/// The `info` text of a loaded model.
pub fn describe(lm: &LoadedModel<'_>) -> String {
    let cfg = lm.model.config();
    let ws = Workspace::new(&lm.model);
    let m = &cfg.modules;
    let set = m.module_set();
    let yes = |b: bool| if b { "yes" } else { "no" };
    let mut s = String::new();
    // Writing to a String cannot fail.
    let _ = writeln!(s, "file: {} ({} bytes)", lm.path.display(), lm.file_bytes);
    let _ = writeln!(s, "modules: {set} = {}", module_set_meaning(set));
    let _ = writeln!(s, "  priority head: {}  RPFM: {}  PAQI: {}", yes(m.priority_head), yes(m.rpfm), yes(m.paqi));
    let _ = writeln!(
        s,
        "weights: {} tensors, {} ({} bytes), dtype {:?}",
        lm.tensors,
        human_bytes(lm.weight_bytes),
        lm.weight_bytes,
        cfg.dtype
    );
    let wb = lm.model.winograd_bytes();
    if wb > 0 {
        let _ =
            writeln!(s, "winograd filters: {} ({wb} bytes), for the 128/256-channel 3x3 convolutions", human_bytes(wb));
    }
    let _ = writeln!(s, "workspace: {} ({} bytes) per concurrent frame", human_bytes(ws.bytes()), ws.bytes());
    let [ih, iw] = cfg.input_size;
    let _ = writeln!(s, "input: {iw}x{ih} (W x H), mean {:?}, std {:?}", cfg.mean, cfg.std);
    let _ = writeln!(
        s,
        "16-bit frames: {}",
        cfg.u16_window.map_or_else(|| String::from("value / 65535"), |[lo, hi]| format!("window {lo}..{hi}"))
    );
    let _ = writeln!(
        s,
        "backbone: ResNet, stem width {}, blocks {:?}, channels {:?}",
        cfg.backbone_width,
        cfg.backbone_blocks,
        cfg.backbone_channels()
    );
    let shapes: Vec<String> = cfg.level_shapes().iter().map(|(h, w)| format!("{w}x{h}")).collect();
    let _ = writeln!(s, "levels: {} ({}), {} encoder tokens", cfg.num_levels, shapes.join(", "), cfg.num_tokens());
    let _ = writeln!(
        s,
        "transformer: d_model {}, {} heads, FFN {}, encoder {} layers x {} points, decoder {} layers x {} points",
        cfg.d_model, cfg.nheads, cfg.dim_feedforward, cfg.enc_layers, cfg.enc_points, cfg.dec_layers, cfg.dec_points
    );
    let _ = writeln!(
        s,
        "queries: {} two-stage + {} PAQI, {} classes, num_select {}, shared heads {}",
        cfg.num_queries,
        cfg.paqi_queries(),
        cfg.num_classes,
        cfg.num_select,
        yes(cfg.shared_heads)
    );
    if m.priority_head {
        let [hp, wp] = cfg.priority_grid;
        let _ = writeln!(s, "priority grid: {wp}x{hp}, GroupNorm groups {}", cfg.gn_groups);
    }
    if m.paqi {
        let p = &cfg.paqi;
        let _ = writeln!(
            s,
            "PAQI: K {} peaks x R {} priors, radius {}, gate {} (max P >= {}, entropy <= {}, top1/top2 >= {})",
            p.k,
            p.r,
            p.radius,
            if p.gate { "on" } else { "off" },
            p.gate_max,
            p.gate_entropy,
            p.gate_ratio
        );
    }
    if let Some(h) = &cfg.source_sha256 {
        let _ = writeln!(s, "source sha256: {h}");
    }
    let mut keys: Vec<&String> =
        lm.metadata.keys().filter(|k| k.as_str() != engine_core::format::META_CONFIG).collect();
    keys.sort();
    for k in keys {
        if let Some(v) = lm.metadata.get(k) {
            let v = if v.len() > 120 { format!("{}...", &v[..v.floor_char_boundary_compat(117)]) } else { v.clone() };
            let _ = writeln!(s, "meta {k}: {v}");
        }
    }
    s
}

trait FloorCharBoundary {
    fn floor_char_boundary_compat(&self, i: usize) -> usize;
}

impl FloorCharBoundary for String {
    fn floor_char_boundary_compat(&self, i: usize) -> usize {
        let mut i = i.min(self.len());
        while i > 0 && !self.is_char_boundary(i) {
            i -= 1;
        }
        i
    }
}

/// Run `info`.
pub fn info(weights: &Weights) -> Result<()> {
    let mut wf = WeightFile::open(weights)?;
    let lm = wf.load()?;
    crate::out!("{}", describe(&lm));
    Ok(())
}

/// Usage of `info`.
pub const USAGE: &str = "\
usage: gaze-detr info W

Prints the configuration, the module set (M0..M4), the weight bytes and the
workspace bytes one frame in flight needs.";
