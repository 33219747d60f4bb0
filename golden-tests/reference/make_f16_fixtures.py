"""Reference outputs for f16 weight files (issue 7): every case's model with
its weights prepared exactly as `gaze-detr-convert --dtype f16` prepares them
(FrozenBatchNorm folded into the preceding convolution in float64, then every
tensor scaled by its power-of-two exponent, rounded to IEEE half, nearest-even,
and scaled back), run in float32 by the unmodified
reference. Writes `expected_f16w.<frame>.safetensors` (detections, heads,
two-stage choice, PAQI, priority map) beside each case's fixtures, and prints
how far those detections are from the float32 weights' (the spec's f16
agreement criterion, measured on the reference itself).

    python make_f16_fixtures.py --data ../data [--only tiny_m0 ...]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch
from safetensors.numpy import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import make_fixtures as mf  # noqa: E402
from gaze_detr_ref import FrozenBatchNorm2d  # noqa: E402

KEEP = ["post.scores", "post.labels", "post.boxes", "post.query_index", "pred_logits", "pred_boxes",
        "enc.topk_indices", "enc.topk_scores", "priority.map", "paqi.accepted", "paqi.peaks", "paqi.gate_stats"]
BN_EPS = 1e-5  # format.rs BN_EPS, the converter's folding epsilon


F16_EXP_MAX = 40  # format.rs F16_EXP_MAX


def f16_exponent(max_abs: float) -> int:
    """format.rs f16_exponent: 0 for max |value| in [2^-4, 2^15), else the e
    that puts max |value| * 2^e in [2^14, 2^15)."""
    if not (np.isfinite(max_abs) and max_abs > 0) or 0.0625 <= max_abs < 32768.0:
        return 0
    return int(np.clip(14 - np.floor(np.log2(max_abs)), -F16_EXP_MAX, F16_EXP_MAX))


def half(a: np.ndarray) -> np.ndarray:
    """What an f16 file holds for a tensor (from float64 or float32): scaled
    by its exponent 2^e, rounded to half (nearest-even), scaled back (exact),
    as float32."""
    a = np.asarray(a, dtype=np.float64)
    e = f16_exponent(float(np.abs(a).max()) if a.size else 0.0)
    return ((a * 2.0 ** e).astype(np.float16).astype(np.float64) * 2.0 ** -e).astype(np.float32)


def conv_of(bn_name: str) -> str:
    head, last = bn_name.rsplit(".", 1)
    if last.startswith("bn"):
        return f"{head}.conv{last[2:]}"
    if last == "1" and head.endswith("downsample"):
        return f"{head}.0"
    raise ValueError(f"no convolution for {bn_name}")


@torch.no_grad()
def to_f16_weights(model: torch.nn.Module) -> None:
    mods = dict(model.named_modules())
    folded = set()
    for name, bn in mods.items():
        if not isinstance(bn, FrozenBatchNorm2d):
            continue
        conv = mods[conv_of(name)]
        w = conv.weight.double().numpy()
        scale = bn.weight.double().numpy() / np.sqrt(bn.running_var.double().numpy() + BN_EPS)
        bias = bn.bias.double().numpy() - bn.running_mean.double().numpy() * scale
        conv.weight.copy_(torch.from_numpy(half(w * scale[:, None, None, None])))
        # The folded bias, then an identity BN (scale = rsqrt((1 - eps) + eps)
        # is 1 within one float32 ulp).
        bn.bias.copy_(torch.from_numpy(half(bias)))
        bn.weight.fill_(1.0)
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - 1e-5)
        folded.update(id(t) for t in (conv.weight, bn.weight, bn.bias, bn.running_mean, bn.running_var))
    seen = set()
    for t in list(model.parameters()) + list(model.buffers()):
        if id(t) in folded or id(t) in seen or not t.dtype.is_floating_point:
            continue
        seen.add(id(t))
        t.copy_(torch.from_numpy(half(t.double().numpy())))


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def agreement(o32, o16, top: int = 10):
    """Spec section 7's criterion: each of the float32 weights' top detections
    has a same-label detection of the half weights with IoU >= 0.95 and
    |score diff| <= 0.01 (greedy, best IoU first)."""
    s32, l32, b32 = (o32[k].numpy() for k in ("post.scores", "post.labels", "post.boxes"))
    s16, l16, b16 = (o16[k].numpy() for k in ("post.scores", "post.labels", "post.boxes"))
    taken = np.zeros(len(s16), bool)
    ok, worst_iou, worst_ds = 0, 1.0, 0.0
    for j in range(min(top, len(s32))):
        best = None
        for i in range(len(s16)):
            if taken[i] or l16[i] != l32[j]:
                continue
            iou = box_iou(b16[i], b32[j])
            if iou >= 0.95 and (best is None or iou > best[1]):
                best = (i, iou)
        if best:
            taken[best[0]] = True
            ds = abs(float(s16[best[0]]) - float(s32[j]))
            ok += ds <= 0.01
            worst_iou, worst_ds = min(worst_iou, best[1]), max(worst_ds, ds)
    return ok, min(top, len(s32)), worst_iou, worst_ds


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--only", nargs="*", default=None)
    a = ap.parse_args()
    frames_dir = os.path.join(a.data, "frames")
    for name in a.only or list(mf.CASES):
        _, model, _, _ = mf.build_case(name)
        model = model.float().eval()
        frames = {f: mf.load_frame(os.path.join(frames_dir, p)) for f, p in mf.FRAMES.items()}
        ref32 = {f: mf.run(model, fr, torch.float32) for f, fr in frames.items()}
        to_f16_weights(model)
        cdir = os.path.join(a.data, "tiny" if name.startswith("tiny") else "full", name)
        for f, fr in frames.items():
            o = mf.run(model, fr, torch.float32)
            out = {k: np.ascontiguousarray(o[k].numpy()) for k in KEEP if k in o}
            save_file(out, os.path.join(cdir, f"expected_f16w.{f}.safetensors"),
                      metadata={"case": name, "frame": mf.FRAMES[f], "weights": "f16 (BN folded in f64, then rounded)"})
            ok, n, wi, ds = agreement(ref32[f], o)
            gate = ""
            if "paqi.accepted" in o:
                same_gate = int(o["paqi.accepted"]) == int(ref32[f]["paqi.accepted"])
                same_cells = torch.equal(o["paqi.peaks"][:, :2], ref32[f]["paqi.peaks"][:, :2])
                gate = f"; PAQI gate same {same_gate}, peak cells same {same_cells}"
            print(f"{name}/{f}: reference f16 weights vs f32 weights: {ok}/{n} top detections agree "
                  f"(min IoU {wi:.4f}, max |score diff| {ds:.2e}){gate}", flush=True)


if __name__ == "__main__":
    main()
