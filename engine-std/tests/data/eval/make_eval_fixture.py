#!/usr/bin/env python3
"""Make the `gaze-detr eval` fixture and its pycocotools expectations.

Developer tooling only (CI reads the committed JSON files; it needs no
Python). Writes, next to this script:

  annotations.json  COCO ground truth: 14 images (4 without targets, several
                    with many), 3 categories (one without ground truth),
                    boxes of every area bin (10x10 = 100 and 20x20 = 400
                    exactly on the bin edges), a crowd box, image-level and
                    annotation-level `attributes`
  detections.json   COCO results: near and far hits, duplicates, false
                    positives on empty images, detections of the category
                    without ground truth, scores <= 0.001 (dropped by the
                    protocol), tied scores
  expected.json     pycocotools' AP at IoU 0.5 (COCOeval, iouThrs [0.5],
                    maxDets [10000], 101 recall points), per category, per
                    area bin, per image-level attribute, plus the pooled
                    precision / recall / F1 computed here from COCOeval's own
                    per-image matches (evalImgs)

Usage (pycocotools from PyPI):

    python -m pip install pycocotools numpy
    python engine-std/tests/data/eval/make_eval_fixture.py
"""

import contextlib
import io
import json
import os
import random

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

HERE = os.path.dirname(os.path.abspath(__file__))
MIN_SCORE = 0.001
FIXED_THRESHOLD = 0.3
# The tool's bins are a < 100, 100 <= a <= 400, a > 400; pycocotools'
# ranges are closed, so the open ends are nudged (no area in the fixture lies
# within 1e-6 of an edge other than exactly on it).
AREA_BINS = {"small": [0.0, 100.0 - 1e-6], "medium": [100.0, 400.0], "large": [400.0 + 1e-6, 1e10]}
IMAGE_TAGS = ["occlusion", "fast_motion", "sky", "thermal_crossover"]


def make(rng):
    W, H = 640, 512
    images, anns, dets = [], [], []
    n_images = 14
    empty = {3, 7, 11, 14}
    ann_id = 1
    sizes = [(6, 5), (8, 9), (10, 10), (12, 11), (15, 18), (20, 20), (22, 25), (40, 30), (7.5, 13.3), (3, 4), (31.2, 17.9)]
    for i in range(1, n_images + 1):
        tags = sorted(rng.sample(IMAGE_TAGS, rng.randint(0, 2)))
        img = {"id": i, "file_name": f"img_{i:02d}.png", "width": W, "height": H}
        if tags:
            img["attributes"] = tags
        images.append(img)
        if i in empty:
            n = 0
        else:
            n = rng.choice([1, 1, 2, 3, 5, 7])
        for _ in range(n):
            w, h = rng.choice(sizes)
            x = round(rng.uniform(0, W - w - 1), 2)
            y = round(rng.uniform(0, H - h - 1), 2)
            cat = rng.choice([0, 0, 0, 1])
            a = {"id": ann_id, "image_id": i, "category_id": cat, "bbox": [x, y, w, h], "area": w * h, "iscrowd": 0}
            if rng.random() < 0.3:
                a["attributes"] = ["truncated"]
            anns.append(a)
            ann_id += 1
    # One crowd region: detections inside it are ignored, not false positives.
    anns.append({"id": ann_id, "image_id": 5, "category_id": 0, "bbox": [400, 300, 120, 80], "area": 9600, "iscrowd": 1})
    ann_id += 1
    for _ in range(3):
        dets.append({"image_id": 5, "category_id": 0, "bbox": [round(rng.uniform(400, 480), 2), round(rng.uniform(300, 350), 2), 20, 15],
                     "score": round(rng.uniform(0.2, 0.9), 4)})

    for a in anns:
        if a["iscrowd"]:
            continue
        x, y, w, h = a["bbox"]
        r = rng.random()
        if r < 0.15:
            continue  # missed
        # Jitter: mostly good hits, some borderline, some misses by IoU.
        s = rng.choice([0.05, 0.1, 0.2, 0.3, 0.45])
        dx, dy = rng.uniform(-s, s) * w, rng.uniform(-s, s) * h
        sw, sh = 1 + rng.uniform(-s, s), 1 + rng.uniform(-s, s)
        cat = a["category_id"] if rng.random() < 0.9 else 1 - a["category_id"]
        score = round(rng.uniform(0.05, 0.99), 4)
        dets.append({"image_id": a["image_id"], "category_id": cat,
                     "bbox": [round(x + dx, 2), round(y + dy, 2), round(w * sw, 2), round(h * sh, 2)], "score": score})
        if rng.random() < 0.25:
            # A duplicate: a false positive once the first one matched.
            dets.append({"image_id": a["image_id"], "category_id": cat,
                         "bbox": [round(x + dx * 0.5, 2), round(y - dy * 0.5, 2), w, h], "score": round(score * rng.uniform(0.3, 1.0), 4)})
    for i in range(1, n_images + 1):
        for _ in range(rng.randint(0, 4)):
            w, h = rng.choice(sizes)
            dets.append({"image_id": i, "category_id": rng.choice([0, 1, 2]),
                         "bbox": [round(rng.uniform(0, W - w), 2), round(rng.uniform(0, H - h), 2), w, h],
                         "score": round(rng.uniform(0.0, 0.7), 4)})
    # Scores at or below the protocol's floor, and exact ties.
    dets.append({"image_id": 1, "category_id": 0, "bbox": [1, 1, 10, 10], "score": 0.001})
    dets.append({"image_id": 2, "category_id": 0, "bbox": [5, 5, 12, 12], "score": 0.0005})
    dets.append({"image_id": 4, "category_id": 0, "bbox": [50, 60, 9, 9], "score": 0.5})
    dets.append({"image_id": 6, "category_id": 0, "bbox": [70, 80, 9, 9], "score": 0.5})
    rng.shuffle(dets)
    cats = [{"id": 0, "name": "uav"}, {"id": 1, "name": "bird"}, {"id": 2, "name": "unlabelled"}]
    gt = {"info": {"description": "gaze-detr eval fixture (synthetic)"}, "images": images, "annotations": anns, "categories": cats}
    return gt, dets


def run_eval(gt, dets, img_ids=None, area=(0.0, 1e10)):
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = json.loads(json.dumps(gt))
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(json.loads(json.dumps(dets)))
        e = COCOeval(coco_gt, coco_dt, "bbox")
        e.params.iouThrs = np.array([0.5])
        e.params.maxDets = [10000]
        e.params.areaRng = [list(area)]
        e.params.areaRngLbl = ["bin"]
        if img_ids is not None:
            e.params.imgIds = sorted(img_ids)
        e.evaluate()
        e.accumulate()
    prec = e.eval["precision"]  # [T, R, K, A, M]
    per_cat = []
    for k in range(prec.shape[2]):
        p = prec[0, :, k, 0, 0]
        per_cat.append(float(np.mean(p)) if (p > -1).all() else None)
    valid = [a for a in per_cat if a is not None]
    map50 = float(np.mean(valid)) if valid else None
    # Pooled operating points from COCOeval's own matches.
    pooled, n_gt = [], 0
    for ev in e.evalImgs:
        if ev is None:
            continue
        n_gt += int(np.sum(np.logical_not(ev["gtIgnore"].astype(bool))))
        for s, m, ig in zip(ev["dtScores"], ev["dtMatches"][0], ev["dtIgnore"][0]):
            if not ig:
                pooled.append((float(s), bool(m > 0)))
    pooled.sort(key=lambda t: -t[0])
    return per_cat, map50, pooled, n_gt


def op_point(pooled, n_gt, t):
    tp = sum(1 for s, hit in pooled if s >= t and hit)
    fp = sum(1 for s, hit in pooled if s >= t and not hit)
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / n_gt if n_gt else 0.0
    f1 = 2 * p * r / (p + r) if p + r else 0.0
    return {"threshold": t, "precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp}


def best_f1(pooled, n_gt):
    best = {"threshold": None, "precision": 0.0, "recall": 0.0, "f1": 0.0, "tp": 0, "fp": 0}
    for t in sorted({s for s, _ in pooled}, reverse=True):
        o = op_point(pooled, n_gt, t)
        if o["f1"] > best["f1"]:
            best = o
    return best


def main():
    rng = random.Random(20240611)
    gt, dets = make(rng)
    kept = [d for d in dets if d["score"] > MIN_SCORE]
    per_cat, map50, pooled, n_gt = run_eval(gt, kept)
    best = best_f1(pooled, n_gt)
    expected = {
        "generator": "make_eval_fixture.py with pycocotools COCOeval (iouThrs [0.5], maxDets [10000])",
        "fixed_threshold": FIXED_THRESHOLD,
        "map50": map50,
        "per_category": {str(c["id"]): a for c, a in zip(gt["categories"], per_cat)},
        "gt": n_gt,
        "detections_kept": len(kept),
        "detections_dropped_low_score": len(dets) - len(kept),
        "best_f1": best,
        "at_threshold": op_point(pooled, n_gt, FIXED_THRESHOLD),
        "by_area": {},
        "by_attribute": {},
    }
    for name, rng_ in AREA_BINS.items():
        pc, m, pl, ng = run_eval(gt, kept, area=rng_)
        expected["by_area"][name] = {"map50": m, "gt": ng, "at_best_f1_threshold": op_point(pl, ng, best["threshold"])}
    for tag in IMAGE_TAGS:
        ids = [im["id"] for im in gt["images"] if tag in im.get("attributes", [])]
        if not ids:
            continue
        pc, m, pl, ng = run_eval(gt, kept, img_ids=ids)
        expected["by_attribute"][tag] = {"map50": m, "gt": ng, "images": len(ids)}
    with open(os.path.join(HERE, "annotations.json"), "w") as f:
        json.dump(gt, f, indent=1)
    with open(os.path.join(HERE, "detections.json"), "w") as f:
        json.dump(dets, f, indent=1)
    with open(os.path.join(HERE, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)
        f.write("\n")
    print(json.dumps({k: expected[k] for k in ("map50", "per_category", "gt", "best_f1")}, indent=1))


if __name__ == "__main__":
    main()
