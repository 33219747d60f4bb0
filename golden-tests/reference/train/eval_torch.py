#!/usr/bin/env python3
"""Run the PyTorch reference model (gaze_detr_ref, unmodified) on a COCO split and write
its detections as COCO results JSON (for `gaze-detr eval --detections`), plus this
script's own figures of the paper's protocol (a cross-check of the Rust evaluator):
score > 0.001, IoU 0.5, greedy matching by descending score (pycocotools evaluateImg),
AP50 with COCO 101-point interpolation, P/R/F1 at the F1-maximising threshold.

Usage:
  nice -n 19 python eval_torch.py --ckpt m4.pth --annotations DIR/test.json --images DIR/test \
      --out m4.torch.dets.json [--report m4.torch.report.json]
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import gaze_detr_ref as ref  # noqa: E402

U16_WINDOW = (20000.0, 34000.0)


def iou_xywh(a, b):
    ax1, ay1, bx1, by1 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = max(0.0, min(ax1, bx1) - max(a[0], b[0]))
    ih = max(0.0, min(ay1, by1) - max(a[1], b[1]))
    inter = iw * ih
    u = a[2] * a[3] + b[2] * b[3] - inter
    return inter / u if u > 0 else 0.0


def evaluate(gt, dets, min_score=0.001, iou_thr=0.5):
    cats = [c["id"] for c in gt["categories"]]
    gts = {}
    for a in gt["annotations"]:
        gts.setdefault(a["image_id"], []).append(a)
    by_img = {}
    for d in dets:
        if d["score"] > min_score and d["category_id"] in cats:
            by_img.setdefault(d["image_id"], []).append(d)
    scored = []
    npos = len(gt["annotations"])
    for im in gt["images"]:
        ds = sorted(by_img.get(im["id"], []), key=lambda d: -d["score"])
        g = gts.get(im["id"], [])
        used = [False] * len(g)
        for d in ds:
            best, bi = iou_thr, -1
            for k, a in enumerate(g):
                if used[k]:
                    continue
                v = iou_xywh(d["bbox"], a["bbox"])
                if v >= best:
                    best, bi = v, k
            if bi >= 0:
                used[bi] = True
            scored.append((d["score"], bi >= 0))
    scored.sort(key=lambda s: -s[0])
    tp = np.cumsum([s[1] for s in scored]) if scored else np.zeros(0)
    fp = np.cumsum([not s[1] for s in scored]) if scored else np.zeros(0)
    rec = tp / max(npos, 1)
    prec = tp / np.maximum(tp + fp, 1e-12)
    env = prec.copy()
    for i in range(len(env) - 2, -1, -1):
        env[i] = max(env[i], env[i + 1])
    rs = np.linspace(0, 1, 101)
    idx = np.searchsorted(rec, rs, side="left")
    q = np.array([env[i] if i < len(env) else 0.0 for i in idx])
    ap = float(q.mean()) if npos else float("nan")
    # F1-max threshold (over distinct scores; ties in score are taken together)
    best = (0.0, 0.0, 0.0, 1.0)
    scores = np.array([s[0] for s in scored])
    for i in range(len(scored)):
        if i + 1 < len(scored) and scores[i + 1] == scores[i]:
            continue
        p, r = prec[i], rec[i]
        f1 = 2 * p * r / (p + r) if p + r > 0 else 0.0
        if f1 > best[0]:
            best = (f1, p, r, scores[i])
    return dict(map50=ap, f1=best[0], precision=best[1], recall=best[2], threshold=best[3], gt=npos, dets=len(scored))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--annotations", required=True)
    ap.add_argument("--images", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--report")
    ap.add_argument("--input-size", default="256x320")
    ap.add_argument("--num-select", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    h, w = (int(v) for v in a.input_size.split("x"))
    model = ref.load_checkpoint(a.ckpt, input_size=(h, w), num_select=a.num_select, u16_window=U16_WINDOW)
    cfg = model.cfg
    gt = json.load(open(a.annotations))
    dets = []
    accepted = 0
    t0 = time.time()
    for im in gt["images"]:
        pix = np.array(Image.open(os.path.join(a.images, im["file_name"])))
        o = model(ref.preprocess(pix, cfg, torch.float32), pix.shape[:2])
        if cfg.paqi:
            accepted += int(o["paqi.accepted"])
        for s, l, b in zip(o["post.scores"].tolist(), o["post.labels"].tolist(), o["post.boxes"].tolist()):
            dets.append(dict(image_id=im["id"], category_id=int(l), bbox=[b[0], b[1], b[2] - b[0], b[3] - b[1]],
                             score=float(s)))
    with open(a.out, "w") as f:
        json.dump(dets, f)
    rep = evaluate(gt, dets)
    rep.update(ckpt=a.ckpt, module_set=cfg.module_set(), frames=len(gt["images"]), seconds=round(time.time() - t0, 1))
    if cfg.paqi:
        rep["paqi_accepted_frames"] = accepted
    print(json.dumps(rep))
    if a.report:
        with open(a.report, "w") as f:
            json.dump(rep, f, indent=1)


if __name__ == "__main__":
    main()
