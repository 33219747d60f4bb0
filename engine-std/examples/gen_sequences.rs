//! Write synthetic thermal-IR sequences with moving targets (and target-free
//! ones) for `gaze-detr watch --annotations` (issue 19):
//!
//!     cargo run --release -p engine-std --example gen_sequences -- \
//!         --out DIR [--seed N] [--seqs 12] [--empty 4] [--frames 60] [--raw]
//!
//! DIR/sNN_fMMM.png (16-bit, counts 20000..34000) and DIR/annotations.json
//! (COCO: images with `seq` and `frame`, annotations with `track_id`);
//! sequences 0..seqs-1 have targets, the next `empty` have none. With
//! --raw, also DIR/sNN.y16: the sequence as raw little-endian frames.

use std::path::PathBuf;

use engine_std::synth_sequences::Sequence;
use serde_json::json;

const W: usize = 640;
const H: usize = 512;

fn main() {
    if let Err(e) = run() {
        eprintln!("gen_sequences: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |k: &str| args.iter().position(|a| a == k).and_then(|i| args.get(i + 1)).cloned();
    let num =
        |k: &str, d: u64| get(k).map_or(Ok(d), |v| v.parse::<u64>().map_err(|_| format!("{k}: `{v}` is not a number")));
    let out = PathBuf::from(get("--out").ok_or("--out DIR is required")?);
    let (seed, seqs, empty, frames) =
        (num("--seed", 20261219)?, num("--seqs", 12)?, num("--empty", 4)?, num("--frames", 60)? as usize);
    let raw = args.iter().any(|a| a == "--raw");
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let (mut images, mut anns) = (Vec::new(), Vec::new());
    for s in 0..seqs + empty {
        let seq = Sequence::new(seed, s, W, H, frames, s < seqs);
        let mut raw_bytes = Vec::new();
        for t in 0..frames {
            let f = seq.frame(t);
            let name = format!("s{s:02}_f{t:03}.png");
            let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(W as u32, H as u32, f.pixels.clone())
                .ok_or("internal: frame size")?;
            img.save(out.join(&name)).map_err(|e| format!("{name}: {e}"))?;
            if raw {
                raw_bytes.extend(f.pixels.iter().flat_map(|v| v.to_le_bytes()));
            }
            let id = images.len() + 1;
            images.push(
                json!({"id": id, "file_name": name, "width": W, "height": H, "seq": s, "frame": t, "bit_depth": 16}),
            );
            for b in &f.truth {
                let [x0, y0, x1, y1] = b.bbox;
                anns.push(
                    json!({"id": anns.len() + 1, "image_id": id, "category_id": 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "area": (x1 - x0) * (y1 - y0), "iscrowd": 0, "track_id": s * 10 + u64::from(b.target)}),
                );
            }
        }
        if raw {
            std::fs::write(out.join(format!("s{s:02}.y16")), &raw_bytes).map_err(|e| format!("raw: {e}"))?;
        }
        eprintln!("sequence {s}: {frames} frames");
    }
    let coco = json!({
        "info": {"description": "Gaze-DETR synthetic thermal-IR sequences (engine-std synth_sequences)", "seed": seed, "u16_counts": [20000, 34000]},
        "images": images, "annotations": anns, "categories": [{"id": 1, "name": "uav", "supercategory": "uav"}],
    });
    std::fs::write(out.join("annotations.json"), coco.to_string()).map_err(|e| format!("annotations: {e}"))?;
    Ok(())
}
