"""Generate the golden fixtures under golden-tests/data/ (see data/README.md).

    python make_fixtures.py --out ../data            # everything
    python make_fixtures.py --out ../data --only tiny_m4 full_m4

Deterministic: weights come from weightgen.py (seed + tensor name), frames from
frames.py (fixed seed). Each case runs the reference in float32 (the expected
outputs) and in float64 (the truth the f32 spread is measured against, which
sets the tolerances: spec section 7).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from typing import Dict, List, Tuple

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import frames as framegen  # noqa: E402
import weightgen  # noqa: E402
from gaze_detr_ref import Config, GazeDETR, preprocess  # noqa: E402

torch.set_num_threads(max(1, os.cpu_count() or 1))

# --------------------------------------------------------------------------
# Cases
# --------------------------------------------------------------------------

TINY = dict(
    d_model=32, nheads=4, enc_layers=2, dec_layers=2, dim_feedforward=64, num_levels=4,
    enc_points=4, dec_points=2, num_queries=50, num_classes=2, backbone_width=4,
    input_size=(128, 128), num_select=40, label_enc_rows=3,
)
FULL = dict(num_classes=2, label_enc_rows=3)  # paper configuration = Config defaults

# name: (base config, modules, seed, priority-logit std, case notes)
CASES = {
    "tiny_m0": (TINY, dict(), 101, 0.0, "plain DINO (M0)"),
    "tiny_m1": (TINY, dict(priority_head=True), 102, 6.0, "priority head only (M1)"),
    "tiny_m2": (TINY, dict(priority_head=True, rpfm=True), 103, 6.0, "priority head + RPFM (M2)"),
    "tiny_m3": (TINY, dict(priority_head=True, paqi=True), 104, 6.0, "priority head + PAQI (M3), gate accepts"),
    # d_model 64: GroupNorm(32) with 2 channels per group (the others have 1).
    "tiny_m4": (TINY, dict(d_model=64, dim_feedforward=128, priority_head=True, rpfm=True, paqi=True), 105, 6.0,
                "all extensions (M4), d_model 64, gate accepts on thermal8"),
    "tiny_m4_reject": (TINY, dict(priority_head=True, rpfm=True, paqi=True), 106, 0.05,
                       "all extensions (M4), near-flat priority map: the PAQI gate rejects"),
    "full_m4": (FULL, dict(priority_head=True, rpfm=True, paqi=True), 2024, 15.0,
                "paper configuration, all extensions"),
}

FRAMES = {
    "thermal8": "thermal8_640x480.png",
    "thermal16": "thermal16_640x512.png",
}

# Full-size stages not committed (size budget; data/README.md says why).
FULL_OMIT = {
    "thermal8": {"input", "backbone.layer2", "backbone.layer3", "rpfm.0", "rpfm.1", "rpfm.2", "rpfm.3"},
    "thermal16": {"input", "backbone.layer2", "backbone.layer3", "backbone.layer4", "srcs.0", "srcs.1",
                  "srcs.2", "srcs.3", "rpfm.0", "rpfm.1", "rpfm.2", "rpfm.3", "memory", "dec.hs"},
}

# --------------------------------------------------------------------------
# Weight recipe: (center, halfwidth) of the uniform draw for each tensor.
# Chosen so activations stay O(1) through every layer (printed by --stats)
# and so the discrete decisions have clear margins.
# --------------------------------------------------------------------------


def f32(x: float) -> float:
    """Round to an exactly representable float32 (so the manifest round-trips)."""
    return float(np.float32(x))


def recipe(name: str, shape: Tuple[int, ...], prio_std: float) -> Tuple[float, float]:
    fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    lin = math.sqrt(3.0 / max(fan_in, 1))  # unit-gain uniform
    he = math.sqrt(6.0 / max(fan_in, 1))  # ReLU-gain uniform
    if name.startswith("backbone."):
        if name.endswith("running_var"):
            return 1.0, 0.3
        if name.endswith("running_mean"):
            return 0.0, 0.1
        is_bn = ".bn" in name or ".downsample.1." in name
        if is_bn and name.endswith(".weight"):
            # Damp the residual branch (bn3) so the identity path dominates
            # and 16 blocks do not blow the variance up.
            return (0.25, 0.1) if ".bn3." in name else (1.0, 0.25)
        if is_bn and name.endswith(".bias"):
            return 0.0, 0.1
        return 0.0, he  # conv weights
    if name == "transformer.level_embed":
        return 0.0, 1.0
    if name in ("transformer.tgt_embed.weight", "paqi.anchor_embed.weight"):
        return 0.0, 1.5
    if name == "paqi.type_embed.weight":
        return 0.0, 1.0
    if name == "paqi.size_priors":
        return 0.035, 0.025  # normalized (w, h) in [0.01, 0.06]
    if name == "rpfm.gamma":
        return 60.0, 40.0  # P averages 1/4096: gamma ~ 60 makes RPFM visible
    if name == "label_enc.weight":
        return 0.0, 1.0
    if name == "priority_head.3.weight":
        return 0.0, prio_std * math.sqrt(6.0 / fan_in)
    if name == "priority_head.3.bias":
        return 0.0, 0.1
    if len(shape) == 1 and (".norm" in name or "enc_output_norm" in name or name.endswith(".1.weight")
                            or name.endswith(".1.bias") or ".decoder.norm." in name):
        # LayerNorm / GroupNorm affine
        return (1.0, 0.2) if name.endswith("weight") else (0.0, 0.2)
    if "sampling_offsets.weight" in name:
        return 0.0, 0.5 * lin
    if "sampling_offsets.bias" in name:
        return 0.0, 2.0
    if "attention_weights.bias" in name:
        return 0.0, 0.5
    if "class_embed" in name and name.endswith("weight"):
        return 0.0, 2.0 * lin
    if "class_embed" in name and name.endswith("bias"):
        return 0.0, 0.3
    if "bbox_embed" in name and ".layers.2." in name:
        return (0.0, 0.5 * lin) if name.endswith("weight") else (0.0, 0.3)
    if name.endswith("bias"):
        return 0.0, 0.1
    return 0.0, lin  # Linear / conv / MultiheadAttention weights


def build_case(name: str):
    base, mods, seed, prio_std, notes = CASES[name]
    cfg = Config(**{**base, **mods})
    model = GazeDETR(cfg).eval()
    sd = model.state_dict()  # includes aliases (shared modules) by every name
    # One stream per storage: the first name that refers to it.
    canon: Dict[int, str] = {}
    entries = []
    for key, t in sd.items():
        ptr = t.untyped_storage().data_ptr()
        stream = canon.setdefault(ptr, key)
        center, hw = recipe(stream, tuple(t.shape), prio_std)
        entries.append(dict(name=key, shape=list(t.shape), center=f32(center), halfwidth=f32(hw), stream=stream))
    generated: Dict[str, np.ndarray] = {}
    for e in entries:
        if e["stream"] not in generated:
            generated[e["stream"]] = weightgen.uniform_tensor(seed, e["stream"], tuple(e["shape"]), e["center"], e["halfwidth"])
        arr = generated[e["stream"]]
        e["sha256"] = weightgen.tensor_sha256(arr)
    with torch.no_grad():
        for key, t in sd.items():
            stream = canon[t.untyped_storage().data_ptr()]
            t.copy_(torch.from_numpy(generated[stream]))
    manifest = dict(
        generator=weightgen.GENERATOR, seed=seed, tensors=entries,
        state_dict_sha256=weightgen.state_dict_sha256((e["name"], generated[e["stream"]]) for e in entries),
    )
    return cfg, model, manifest, notes


# --------------------------------------------------------------------------
# Running and measuring
# --------------------------------------------------------------------------

PER_QUERY = {"dec.hs": 1, "dec.references": 1, "pred_logits": 0, "pred_boxes": 0, "enc.refpoints_unsig": 0,
             "enc.topk_scores": 0}


def load_frame(path: str) -> np.ndarray:
    im = Image.open(path)
    a = np.array(im)
    if im.mode.startswith("I;16") or a.dtype in (np.int32, np.uint16):
        a = a.astype(np.uint16)
    return a


def run(model: GazeDETR, frame: np.ndarray, dtype) -> Dict[str, torch.Tensor]:
    m = model.double() if dtype == torch.float64 else model.float()
    x = preprocess(frame, model.cfg, dtype)
    return m(x, frame.shape[:2])


def query_perm(o32, o64) -> np.ndarray:
    """Row permutation mapping f64 query order onto f32 (queries matched by
    their encoder token index; PAQI queries keep their position)."""
    i32 = o32["enc.topk_indices"].numpy()
    i64 = o64["enc.topk_indices"].numpy()
    pos = {int(v): k for k, v in enumerate(i32)}
    perm = [pos.get(int(v), -1) for v in i64]
    return np.array(perm)


def spread(name, a32: np.ndarray, a64: np.ndarray) -> Tuple[float, float]:
    fin = np.isfinite(a64)
    if not np.array_equal(np.isfinite(a32), fin):
        raise RuntimeError(f"{name}: f32 and f64 differ in finiteness")
    d = np.abs(a32[fin].astype(np.float64) - a64[fin])
    if d.size == 0:
        return 0.0, 0.0
    rel = d / np.maximum(np.abs(a64[fin]), 1e-3 * max(np.abs(a64[fin]).max(), 1e-30))
    return float(d.max()), float(rel.max())


def margins(cfg: Config, o64) -> Dict[str, float]:
    m: Dict[str, float] = {}
    s = np.sort(o64["enc.outputs_class"].numpy().max(-1))[::-1]
    nd = cfg.num_queries
    m["enc.topk_boundary"] = float(s[nd - 1] - s[nd]) if s.size > nd else math.inf
    m["enc.topk_min_adjacent_gap"] = float(np.min(s[: nd - 1] - s[1:nd])) if nd > 1 else math.inf
    prob = np.sort(torch.sigmoid(o64["pred_logits"]).numpy().reshape(-1))[::-1]
    k = min(cfg.num_select, prob.size)
    m["post.topk_boundary"] = float(prob[k - 1] - prob[k]) if prob.size > k else math.inf
    m["post.topk_min_adjacent_gap"] = float(np.min(prob[: k - 1] - prob[1:k])) if k > 1 else math.inf
    if cfg.priority_head:
        p = o64["priority.map"].numpy()
        hp, wp = p.shape
        supp = np.zeros_like(p, dtype=bool)
        peak_margins = []
        for _ in range(cfg.paqi_k):
            w = np.where(supp, -np.inf, p).reshape(-1)
            order = np.argsort(-w, kind="stable")
            top = w[order[0]]
            # Exact ties (bilinear upsampling repeats border cells) are settled
            # by the smallest-index rule, not by a margin: skip equal values.
            below = w[w < top]
            peak_margins.append(float((top - below.max()) / top) if below.size else math.inf)
            u, v = divmod(int(order[0]), wp)
            r = cfg.paqi_radius
            supp[max(0, u - r):u + r + 1, max(0, v - r):v + r + 1] = True
        m["paqi.peak_relative_margin_min"] = min(peak_margins)
    if cfg.paqi:
        st = o64["paqi.gate_stats"].numpy()
        m["paqi.gate_max_margin"] = float(abs(st[0] - cfg.gate_max) / cfg.gate_max)
        m["paqi.gate_entropy_margin"] = float(abs(st[1] - cfg.gate_entropy))
        m["paqi.gate_ratio_margin"] = float(abs(st[2] - cfg.gate_ratio))
    return m


def check_discrete(name: str, o32, o64):
    """The f32 run must take the same discrete decisions as the f64 run."""
    a, b = o32["enc.topk_indices"].numpy(), o64["enc.topk_indices"].numpy()
    if set(a.tolist()) != set(b.tolist()):
        raise RuntimeError(f"{name}: two-stage top-K sets differ between f32 and f64")
    for key in ("paqi.accepted",):
        if key in o64 and int(o32[key]) != int(o64[key]):
            raise RuntimeError(f"{name}: {key} differs between f32 and f64")
    if "paqi.peaks" in o64 and not np.array_equal(o32["paqi.peaks"][:, :2].numpy(), o64["paqi.peaks"][:, :2].numpy().astype(np.float32)):
        raise RuntimeError(f"{name}: PAQI peaks differ between f32 and f64")


def expected_and_tolerances(cfg: Config, o32, o64, omit) -> Tuple[Dict[str, np.ndarray], dict]:
    perm = query_perm(o32, o64)
    tensors, stages = {}, {}
    nd = cfg.num_queries
    for k, t32 in o32.items():
        if k in omit:
            continue
        a32 = t32.numpy()
        # np.array(..., order="C") keeps 0-d scalars 0-d (ascontiguousarray does not).
        if a32.dtype == np.int64:
            tensors[k] = np.array(a32, order="C", copy=True)
            continue
        a32 = a32.astype(np.float32)
        tensors[k] = np.array(a32, order="C", copy=True)
        a64 = o64[k].numpy()
        if k in PER_QUERY:
            ax = PER_QUERY[k]
            # Align the f64 rows onto the f32 order (first N_d rows are
            # two-stage queries; PAQI rows follow in a fixed order).
            idx = np.arange(a64.shape[ax])
            idx[: nd] = np.argsort(perm) if (perm >= 0).all() else idx[:nd]
            a64 = np.take(a64, idx, axis=ax)
        if k.startswith("post."):
            # Detections: compare in f64 order after matching (label, query).
            q32, q64 = o32["post.query_index"].numpy(), o64["post.query_index"].numpy()
            l32, l64 = o32["post.labels"].numpy(), o64["post.labels"].numpy()
            tok32 = o32["enc.topk_indices"].numpy()
            tok64 = o64["enc.topk_indices"].numpy()
            def key_of(tok, q, l, n):
                return [((int(tok[qq]) if qq < nd else -1 - qq), int(ll)) for qq, ll in zip(q, l)]
            k32 = key_of(tok32, q32, l32, nd)
            k64 = key_of(tok64, q64, l64, nd)
            pos = {kk: i for i, kk in enumerate(k64)}
            sel = [i for i, kk in enumerate(k32) if kk in pos]
            a64 = a64[[pos[k32[i]] for i in sel]]
            ma, mr = spread(k, a32[sel], a64)
        else:
            ma, mr = spread(k, a32, a64)
        scale = float(np.abs(a64[np.isfinite(a64)]).max()) if np.isfinite(a64).any() else 0.0
        atol = max(4.0 * ma, 1e-6 * scale, 1e-7)
        stages[k] = dict(atol=atol, rtol=1e-4, f64_max_abs=ma, f64_max_rel=mr, max_abs_value=scale)
    return tensors, stages


def activation_stats(o) -> Dict[str, float]:
    return {k: float(v.double().std()) for k, v in o.items() if v.dtype.is_floating_point and v.numel() > 1}


def write_case(name: str, out_dir: str, frames_dir: str, stats: bool):
    cfg, model, manifest, notes = build_case(name)
    cdir = os.path.join(out_dir, "tiny" if name.startswith("tiny") else "full", name)
    os.makedirs(cdir, exist_ok=True)
    cj = cfg.to_json()
    cj["case"] = name
    cj["notes"] = notes
    cj["seed"] = manifest["seed"]
    with open(os.path.join(cdir, "config.json"), "w") as f:
        json.dump(cj, f, indent=1)
    if name.startswith("tiny"):
        sd = model.state_dict()
        args = argparse.Namespace(**{k: v for k, v in dataclasses.asdict(cfg).items()})
        torch.save({"model": sd, "epoch": 0, "args": args}, os.path.join(cdir, "model.pth"))
        save_file({k: np.ascontiguousarray(v.numpy()) for k, v in sd.items()}, os.path.join(cdir, "model.safetensors"))
    else:
        # Full-size weights are not committed: the manifest regenerates them.
        with open(os.path.join(cdir, "weights.manifest.json"), "w") as f:
            json.dump(manifest, f, indent=0)
    summary = {}
    for fname, fpath in FRAMES.items():
        frame = load_frame(os.path.join(frames_dir, fpath))
        o32 = run(model, frame, torch.float32)
        o64 = run(model, frame, torch.float64)
        check_discrete(f"{name}/{fname}", o32, o64)
        omit = FULL_OMIT[fname] if name.startswith("full") else set()
        tensors, stages = expected_and_tolerances(cfg, o32, o64, omit)
        save_file(tensors, os.path.join(cdir, f"expected.{fname}.safetensors"),
                  metadata={"case": name, "frame": fpath, "omitted": ",".join(sorted(omit))})
        # Infinite margins (nothing beyond a boundary) are left out: JSON has no inf.
        marg = {k: v for k, v in margins(cfg, o64).items() if math.isfinite(v)}
        tol = dict(frame=fpath, stages=stages, margins=marg, omitted=sorted(omit))
        if stats:
            tol["activation_std"] = activation_stats(o64)
        with open(os.path.join(cdir, f"tolerances.{fname}.json"), "w") as f:
            json.dump(tol, f, indent=1, allow_nan=False)
        acc = int(o32["paqi.accepted"]) if "paqi.accepted" in o32 else None
        summary[fname] = dict(accepted=acc, **{k: marg[k] for k in marg})
        print(f"{name}/{fname}: accepted={acc} margins={json.dumps(marg)}", flush=True)
        if stats:
            print(json.dumps(tol["activation_std"], indent=0))
    return summary


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--stats", action="store_true", help="print activation std per stage")
    a = ap.parse_args()
    frames_dir = os.path.join(a.out, "frames")
    if not os.path.exists(os.path.join(frames_dir, FRAMES["thermal16"])):
        framegen.generate(frames_dir)
    for name in a.only or list(CASES):
        write_case(name, a.out, frames_dir, a.stats)


if __name__ == "__main__":
    main()
