#!/usr/bin/env python3
"""Compare two COCO results files (engine vs PyTorch) detection by detection: per image,
each detection of A is matched to the unused detection of B with the same label and the
highest IoU; reports the worst IoU and score difference over the detections of A with
score >= --min-score, and how many had no partner.

Usage: python compare_dets.py A.json B.json [--min-score 0.01]"""
import argparse
import json
import sys
import os

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from eval_torch import iou_xywh  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--min-score", type=float, default=0.01)
    x = ap.parse_args()
    A, B = json.load(open(x.a)), json.load(open(x.b))
    byb = {}
    for d in B:
        byb.setdefault(d["image_id"], []).append(d)
    worst_iou, worst_ds, n, miss = 1.0, 0.0, 0, 0
    for d in sorted(A, key=lambda d: -d["score"]):
        if d["score"] < x.min_score:
            continue
        n += 1
        cands = [e for e in byb.get(d["image_id"], []) if e["category_id"] == d["category_id"] and not e.get("_used")]
        if not cands:
            miss += 1
            continue
        e = max(cands, key=lambda e: iou_xywh(d["bbox"], e["bbox"]) - abs(d["score"] - e["score"]))
        e["_used"] = True
        worst_iou = min(worst_iou, iou_xywh(d["bbox"], e["bbox"]))
        worst_ds = max(worst_ds, abs(d["score"] - e["score"]))
    print(json.dumps(dict(compared=n, unmatched=miss, min_iou=worst_iou, max_score_diff=worst_ds)))


if __name__ == "__main__":
    main()
