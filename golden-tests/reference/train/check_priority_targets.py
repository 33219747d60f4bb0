#!/usr/bin/env python3
"""Check `gaze-detr priority-targets --scheme box` against train.py's own box-derived G (issue 20).

For every image of a COCO training split (in the file's order, as train.py reads it), compare the
Rust tool's map with train.gaussian_target (the paper's box-derived Gaussian, mean over boxes), the
weights with train.py's (1 with a box, 0 without), and the flip train.py applies to a loaded map
(columns reversed) with gaussian_target on the flipped boxes. Needs no images (only the JSON).

Usage (repository root):
  cargo run --release -p engine-std --bin gaze-detr -- priority-targets --annotations DIR/train.json \\
      --out target/box.safetensors
  python golden-tests/reference/train/check_priority_targets.py --annotations DIR/train.json \\
      --targets target/box.safetensors
Exit status 1 when the largest difference exceeds --tol.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train  # noqa: E402


def boxes_cxcywh(coco):
    """Per image (file order) the boxes as train.load_split builds them: normalized cxcywh."""
    boxes = {im["id"]: [] for im in coco["images"]}
    for a in coco["annotations"]:
        boxes[a["image_id"]].append(a["bbox"])
    out = []
    for im in coco["images"]:
        b = np.array(boxes[im["id"]], dtype=np.float32).reshape(-1, 4)
        W0, H0 = im["width"], im["height"]
        out.append(torch.from_numpy(np.stack([(b[:, 0] + b[:, 2] / 2) / W0, (b[:, 1] + b[:, 3] / 2) / H0,
                                              b[:, 2] / W0, b[:, 3] / H0], 1)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--annotations", required=True)
    ap.add_argument("--targets", required=True)
    ap.add_argument("--grid", default="64x64")
    ap.add_argument("--tol", type=float, default=1e-6, help="largest |difference| allowed (maps sum to 1)")
    a = ap.parse_args()
    hp, wp = (int(v) for v in a.grid.split("x"))
    coco = json.load(open(a.annotations))
    maps, weights, scheme = train.load_priority_targets(a.targets, coco, hp, wp)
    T = boxes_cxcywh(coco)
    G = torch.stack([train.gaussian_target(t, hp, wp) for t in T])
    Wt = torch.tensor([1.0 if len(t) else 0.0 for t in T])
    d = (maps - G).abs()
    rel = float(d.max() / G.max())
    flipped = []
    for t in T:
        t = t.clone()
        if len(t):
            t[:, 0] = 1 - t[:, 0]
        flipped.append(train.gaussian_target(t, hp, wp))
    dflip = float((maps.flip(-1) - torch.stack(flipped)).abs().max())
    n_multi = sum(1 for t in T if len(t) > 1)
    print(f"{scheme}: {len(T)} frames ({int(Wt.sum())} with boxes, {n_multi} with several), grid {hp}x{wp}")
    print(f"max |rust - train.py G| = {float(d.max()):.3e} (largest G value {float(G.max()):.3e}, relative {rel:.2e}); "
          f"mean |diff| {float(d.mean()):.3e}")
    print(f"max |flip(rust) - G(flipped boxes)| = {dflip:.3e}; weights equal: {bool(torch.equal(weights, Wt))}")
    ok = float(d.max()) <= a.tol and dflip <= a.tol and torch.equal(weights, Wt)
    print("OK" if ok else "MISMATCH")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
