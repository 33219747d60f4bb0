#!/usr/bin/env python3
"""Assemble engine-std/assets/demo/: the example frames (copied from the synthetic test
split), their COCO annotations, and the PyTorch reference model's detections on them
(`expected.torch.json`, for the golden test "engine detections == PyTorch detections").

The converted weight file itself is written by the converter (see README.md here).

Usage: python make_demo.py --data DIR --ckpt m4.pth --out engine-std/assets/demo
"""
import argparse
import json
import os
import shutil
import sys

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import gaze_detr_ref as ref  # noqa: E402

U16_WINDOW = (20000.0, 34000.0)
# frames of the synthetic test split (gen_sequences.py, seed 20261218): 8-bit: a black-hot frame with a
# cold target, a warm target, two cold ones (one 4x3 px), a target-absent frame; 16-bit: three targets,
# a faint and a cold one, a black-hot frame with a 2x2 px and an 8x6 px target, a target-absent frame
FRAMES = ["test_s00_f10_8bit.png", "test_s04_f10_8bit.png", "test_s06_f10_8bit.png", "test_s00_f16_8bit.png",
          "test_s01_f10_16bit.png", "test_s03_f10_16bit.png", "test_s07_f10_16bit.png", "test_s05_f04_16bit.png"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--input-size", default="512x640")
    ap.add_argument("--num-select", type=int, default=50)
    a = ap.parse_args()
    torch.set_num_threads(2)
    fdir = os.path.join(a.out, "frames")
    os.makedirs(fdir, exist_ok=True)
    gt = json.load(open(os.path.join(a.data, "test.json")))
    ims = [im for im in gt["images"] if im["file_name"] in FRAMES]
    ids = {im["id"] for im in ims}
    sub = dict(info=dict(gt["info"], note="subset of the synthetic test split (gen_sequences.py)"), images=ims,
               annotations=[x for x in gt["annotations"] if x["image_id"] in ids], categories=gt["categories"])
    with open(os.path.join(a.out, "annotations.json"), "w") as f:
        json.dump(sub, f, indent=1)
    for im in ims:
        shutil.copyfile(os.path.join(a.data, "test", im["file_name"]), os.path.join(fdir, im["file_name"]))
    h, w = (int(v) for v in a.input_size.split("x"))
    model = ref.load_checkpoint(a.ckpt, input_size=(h, w), num_select=a.num_select, u16_window=U16_WINDOW)
    exp = dict(ckpt=os.path.basename(a.ckpt), module_set=model.cfg.module_set(), frames={})
    for im in ims:
        pix = np.array(Image.open(os.path.join(fdir, im["file_name"])))
        o = model(ref.preprocess(pix, model.cfg, torch.float32), pix.shape[:2])
        exp["frames"][im["file_name"]] = dict(
            scores=o["post.scores"].tolist(), labels=o["post.labels"].tolist(), boxes_xyxy=o["post.boxes"].tolist(),
            paqi_accepted=int(o["paqi.accepted"]) if "paqi.accepted" in o else None,
            paqi_peaks=o["paqi.peaks"].tolist() if "paqi.peaks" in o else None)
        top = o["post.scores"][0].item()
        print(im["file_name"], "GT", sum(1 for x in sub["annotations"] if x["image_id"] == im["id"]), "top score", round(top, 3))
    with open(os.path.join(a.out, "expected.torch.json"), "w") as f:
        json.dump(exp, f)


if __name__ == "__main__":
    main()
