#!/usr/bin/env python3
"""A classical, untrained baseline for the demo model's test splits (issue 20): how far does local
contrast alone get on a split? It knows no generator and learns nothing, so it is a floor that a
trained detector should clear on every split, the unseen scene models included.

Per frame (the engine's unit scale: u8 / 255, u16 through the window 20000..34000):
  * band-pass: Gaussian(sigma 1) - Gaussian(sigma 5), so a 2-10 px target stands out of a smooth
    background whether it is warm or cold;
  * SNR map: |band-pass| / its local RMS over 33 x 33 px (clutter and noise vary over a frame);
  * detections: the local maxima (9 x 9) with SNR > 3, the 50 strongest; score = SNR / (SNR + 10);
  * box: the connected half-maximum region of the peak (same sign, within 12 px), its extent times
    1.8 around its centre (for a Gaussian profile the 10 % contour of the spec's section 9 box rule
    lies 2.15 sigma out, the half maximum 1.18 sigma).

Writes COCO results JSON for `gaze-detr eval --annotations A --detections OUT`.

    $PY golden-tests/reference/train/baseline_lcm.py target/gaze-unseen3/unseen3.json target/gaze-unseen3/unseen3 OUT.json
"""
import argparse
import json
import os
import sys
import types

import numpy as np
import torch
from PIL import Image
from scipy import ndimage as nd

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import gaze_detr_ref as ref  # noqa: E402

# the demo model's input conversion (the reference's frame_to_unit reads only the window from its config)
UNIT_CFG = types.SimpleNamespace(u16_window=(20000.0, 34000.0))


def unit(pix: np.ndarray) -> np.ndarray:
    return ref.frame_to_unit(pix, UNIT_CFG, torch.float64)[0, 0].numpy()


def detect(u: np.ndarray, top: int = 50):
    bp = nd.gaussian_filter(u, 1.0) - nd.gaussian_filter(u, 5.0)
    rms = np.sqrt(np.maximum(nd.uniform_filter(bp * bp, size=33, mode="reflect"), 0)) + 1e-6
    snr = np.abs(bp) / rms
    ys, xs = np.nonzero((snr == nd.maximum_filter(snr, size=9)) & (snr > 3))
    out = []
    for i in np.argsort(-snr[ys, xs])[:top]:
        y, x = ys[i], xs[i]
        pk = bp[y, x]
        y0, y1, x0, x1 = max(0, y - 12), min(u.shape[0], y + 13), max(0, x - 12), min(u.shape[1], x + 13)
        lab, _ = nd.label(bp[y0:y1, x0:x1] * np.sign(pk) >= 0.5 * abs(pk))
        yy, xx = np.nonzero(lab == lab[y - y0, x - x0])
        cy, cx = yy.mean() + y0 + 0.5, xx.mean() + x0 + 0.5
        h, w = (yy.max() - yy.min() + 1) * 1.8, (xx.max() - xx.min() + 1) * 1.8
        s = float(snr[y, x])
        out.append(([float(cx - w / 2), float(cy - h / 2), float(w), float(h)], s / (s + 10)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("annotations")
    ap.add_argument("images")
    ap.add_argument("out")
    a = ap.parse_args()
    coco = json.load(open(a.annotations))
    dets = []
    for im in coco["images"]:
        u = unit(np.array(Image.open(os.path.join(a.images, im["file_name"]))))
        dets += [dict(image_id=im["id"], category_id=1, bbox=b, score=s) for b, s in detect(u)]
    with open(a.out, "w") as f:
        json.dump(dets, f)
    print(f"{len(dets)} detections on {len(coco['images'])} frames -> {a.out}")


if __name__ == "__main__":
    main()
