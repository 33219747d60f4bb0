#!/usr/bin/env python3
"""Train a small Gaze-DETR (M4: priority head + RPFM + PAQI) or plain DINO (M0) on the
synthetic sequences of gen_sequences.py, on CPU (issue 9).

The model is gaze_detr_ref.GazeDETR (unmodified); this file adds a *batched training
forward* that reuses its modules (the reference forward is batch-1 inference only) and
the DINO / Gaze-DETR losses:

  * Hungarian matching per output set, cost = 2 * focal class cost + 5 * L1 + 2 * (-GIoU);
  * sigmoid focal loss (alpha 0.25, gamma 2) / num_boxes, L1 (x5) and GIoU (x2) losses,
    on every decoder layer (auxiliary) and on the two-stage encoder proposals (interm);
  * with --dn-number N > 0, DINO's contrastive denoising queries (training only): groups of a
    positive and a negative noised copy of every ground-truth box (box noise up to half the box
    size for positives, between half and one box size for negatives; label noise flips a label with
    probability ratio / 2), content from the `label_enc` embedding (kept in the checkpoint as DINO's
    are: the engine's converter drops it as training-only), masked so the matching queries never see
    them and the groups never see each other; positives learn their box, negatives "no object";
  * priority loss (paper eq.): KL(G || P) + lambda_sim * (1 - SIM(G, P)), lambda_sim = 1,
    weighted per sample (weight 0 on target-absent frames), total += lambda_p * it,
    lambda_p = 0.5; G is the paper's box-derived anisotropic Gaussian on the Hp x Wp grid,
    sigma = max(1.5, 0.5 * Hp * h / H) per axis; for several boxes the mean of the
    per-box normalized Gaussians (normalized again); or, with --priority-targets FILE, the maps
    and weights of `gaze-detr priority-targets` (box-derived, real-gaze or pseudo-gaze);
  * RPFM gammas start at 0 (the reference's init); PAQI queries (peaks of the *detached*
    P, the spec's gate, the training-box size priors) are injected after a warm-up
    (--paqi-warmup fraction of the steps); gate-rejected frames get no extra queries
    (their slots are masked out of self-attention and matching, so the valid queries see
    exactly what the inference forward computes).

Backbone: ResNet-50 topology at a reduced stem width, trained from scratch with ordinary
BatchNorm2d (a from-scratch ResNet with identity FrozenBN does not train); at export the
BN statistics become the FrozenBatchNorm2d buffers (weight, bias, running_mean,
running_var; no num_batches_tracked), so the checkpoint loads strictly into the reference.

Input pipeline = the engine's: u8 / 255 or u16 through the window (20000, 34000), bilinear
resize (align_corners=False, no antialias) of the full frame to the model input,
ImageNet mean/std on the gray value replicated to 3 channels. Augmentation: horizontal flip;
with --invert P also a polarity switch (white-hot <-> black-hot: the unit frame x becomes 1 - x,
exactly the frame the camera's other display polarity gives through the same 8-bit scale or
16-bit window) with probability P per frame, from a random stream of its own (seed + 2), so
P = 0 leaves every other draw, and so the run, as it was. With --photometric P a random display /
sensor chain (photometric(): sharpening, a smooth non-uniformity, a tone map with partial histogram
equalization, gamma and span, 8-bit levels, defect pixels away from the boxes) is re-applied to a
frame with probability P, from a stream of its own (seed + 3); check_photometric.py checks it.

Crop training (--crop HxW, issue 20: the compute here is two CPU cores): most steps train on HxW
windows cut from the model-input frames at their native pixel scale (no resize, so a 3 px target
stays 3 px), a window around one of the frame's targets for most frames that have any, re-drawn
when it would cut a box (boxes cut anyway are clipped, kept when at least half is inside). A
256x320 window costs about a quarter of a 512x640 frame in the backbone and the encoder. The
geometry the model sees at inference is restored where it matters: the PAQI anchors' size priors
(normalized to the full frame) and the two-stage proposals' sizes (0.05 * 2^l of the input, DINO's
rule) are rescaled to the window during crop steps, so both keep their pixel size (the proposals
were not until 2026-12-18: see Static); with --crop-geometry frame (not the default, which keeps
the earlier runs reproducible) the encoder's position embedding and the decoder's embedding of its
reference boxes are computed in frame coordinates from the window's place in the frame
(frame_position_embedding; check_crop_geometry.py), so a window's token at frame position p gets
the embedding the frame's token at p gets; every --full-every-th step and every step after the LR
drop run on whole frames; and the priority target is the paper's
box-derived G of the window (the built-in G; --priority-targets maps are whole-frame maps and are
refused with --crop).

Device (--device, default cpu): on a CUDA GPU (the project's lent `device` machine, README.md here)
everything runs there: torch.set_default_device makes the factory calls of this file and of the
reference model allocate on it, the frames, boxes and maps move there once after loading, the
random streams stay on the CPU (the denoising noise is drawn there and moved, so a run draws the
same noise on either device), the Hungarian assignment copies its cost matrix back (scipy), the
fused CPU kernel gives way to the grid_sample formulation, and the saved states and the export are
written as CPU tensors. Results differ from a CPU run by rounding (other kernels), so a GPU run is
its own run, not a bit-identical copy of a CPU one.

Usage (see README.md here):
  nice -n 19 python train.py --data DIR --modules m4 --out m4.pth --steps 1400
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import gaze_detr_ref as ref  # noqa: E402
from gaze_detr_ref import (Config, GazeDETR, inverse_sigmoid, sine_embed_4d, sine_grid_embedding,  # noqa: E402
                            sine_position_embedding)
import msda_cpu  # noqa: E402

U16_WINDOW = (20000.0, 34000.0)


# --modules m0..m4: the reference's ablation rows (priority head, RPFM, PAQI)
MODULE_ROWS = {name.lower(): mods for name, mods in ref.MODULE_SETS.items()}


def make_config(modules: str, input_size=(256, 320), width=16, dn=False) -> Config:
    head, rpfm, paqi = MODULE_ROWS[modules]
    return Config(label_enc_rows=3 if dn else None,
        num_classes=2, d_model=64, nheads=8, enc_layers=2, dec_layers=2, dim_feedforward=256, num_levels=4,
        enc_points=4, dec_points=4, num_queries=50, backbone_width=width, input_size=tuple(input_size),
        num_select=50, u16_window=U16_WINDOW, priority_head=head, rpfm=rpfm, paqi=paqi, priority_grid=(64, 64),
        paqi_k=2, paqi_r=3, paqi_radius=2, gn_groups=32,
    )


# --------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------


def load_split(data_dir: str, split: str, cfg: Config, min_contrast: float = 0.0, max_sat_frac: float = 1.0):
    """Frames as [N, 1, H, W] float32 in [0, 1] at the model input size (the engine's resize),
    boxes normalized cxcywh per frame. Cached next to the data. min_contrast > 0: boxes whose
    annotation states a `contrast` (gen_sequences.py --variety, gen_train4.py: in units of the temporal
    noise std) below it in magnitude are left out (see --min-contrast); likewise boxes whose `sat_frac`
    (gen_train4.py: the fraction of the box's pixels at the display's floor or ceiling) is above
    max_sat_frac (see --max-sat-frac)."""
    coco = json.load(open(os.path.join(data_dir, f"{split}.json")))
    h, w = cfg.input_size
    cache = os.path.join(data_dir, f"{split}_cache_{h}x{w}.npy")
    if os.path.exists(cache):
        x = np.load(cache)
    else:
        xs = []
        for im in coco["images"]:
            pix = np.array(Image.open(os.path.join(data_dir, split, im["file_name"])))
            t = ref.frame_to_unit(pix, cfg, torch.float32)[:, :1]
            t = F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False, antialias=False)
            xs.append(t[0].numpy())
        x = np.stack(xs).astype(np.float32)
        np.save(cache, x)
    boxes = {im["id"]: [] for im in coco["images"]}
    for a in coco["annotations"]:
        if min_contrast > 0 and abs(a.get("contrast", math.inf)) < min_contrast:
            continue
        if a.get("sat_frac", 0.0) > max_sat_frac:
            continue
        boxes[a["image_id"]].append(a["bbox"])
    targets = []
    for im in coco["images"]:
        b = np.array(boxes[im["id"]], dtype=np.float32).reshape(-1, 4)
        W0, H0 = im["width"], im["height"]
        cxcywh = np.stack([(b[:, 0] + b[:, 2] / 2) / W0, (b[:, 1] + b[:, 3] / 2) / H0, b[:, 2] / W0, b[:, 3] / H0], 1)
        targets.append(torch.from_numpy(cxcywh))
    return torch.from_numpy(x), targets, coco


def crop_sample(x: torch.Tensor, t: torch.Tensor, ch: int, cw: int, rng, tries: int = 8):
    """An ch x cw window of the model-input frame x [1, H, W] and its boxes (t: normalized cxcywh of the
    frame; returned normalized to the window). With probability 0.85 a frame with targets gets a window
    around one of them (the target anywhere in its central 80 %); a window that cuts a box is re-drawn up
    to `tries` times; boxes still cut are clipped to the window and kept when at least half of their area
    is inside (a sliver of a target is neither a target nor background: dropped with the rest)."""
    H, W = x.shape[-2:]
    px = pixel_edges(t, H, W)
    area = ((px[:, 2] - px[:, 0]) * (px[:, 3] - px[:, 1])).clamp(min=1e-6)
    for _ in range(tries):
        if len(t) and rng.random() < 0.85:
            i = int(rng.integers(len(t)))
            cx, cy = float(px[i, 0] + px[i, 2]) / 2, float(px[i, 1] + px[i, 3]) / 2
            x0 = int(np.clip(round(cx - rng.uniform(0.1, 0.9) * cw), 0, W - cw))
            y0 = int(np.clip(round(cy - rng.uniform(0.1, 0.9) * ch), 0, H - ch))
        else:
            x0, y0 = int(rng.integers(0, W - cw + 1)), int(rng.integers(0, H - ch + 1))
        c = torch.stack([px[:, 0].clamp(x0, x0 + cw), px[:, 1].clamp(y0, y0 + ch),
                         px[:, 2].clamp(x0, x0 + cw), px[:, 3].clamp(y0, y0 + ch)], 1)
        inside = ((c[:, 2] - c[:, 0]) * (c[:, 3] - c[:, 1])) / area
        if not ((inside > 1e-6) & (inside < 1 - 1e-6)).any():
            break
    c = c[inside >= 0.5]
    boxes = torch.stack([((c[:, 0] + c[:, 2]) / 2 - x0) / cw, ((c[:, 1] + c[:, 3]) / 2 - y0) / ch,
                         (c[:, 2] - c[:, 0]) / cw, (c[:, 3] - c[:, 1]) / ch], 1)
    return x[:, y0:y0 + ch, x0:x0 + cw], boxes, (x0, y0)


def photometric(x: torch.Tensor, boxes, rng, p: float) -> torch.Tensor:
    """--photometric P (issue 20, for scene models training never saw): with probability P per frame a
    random display / sensor chain is re-applied to the unit frame x [1, H, W], from rng (a stream of its
    own). The boxes (normalized cxcywh of x) stay exact: no step moves a target or widens its blur (no
    resampling, no blur; the sharpening is a 3x3 unsharp mask, which narrows a profile, at most by a
    pixel's fraction), and the defect pixels avoid every box by 3 px. In this order, each with its own
    probability:
      * unsharp mask (0.25): x + a * (x - box3(x)), a in [0.2, 0.8] (the halos of a sharpening camera);
      * a smooth non-uniformity (0.5): a bilinear 3x4 random field, peak-to-peak up to 15 % of the frame's
        range, plus a radial vignette or its inverse (narcissus) up to 10 %;
      * tone (always): the frame's range [min, max] to [0, 1] (nothing clipped), blended with its own
        histogram equalization (0.5 of frames, weight in [0.1, 0.7]: plateau-equalization AGC), a gamma in
        [0.7, 1.4], then put on a random span [o, o + s] of the unit scale, s log-uniform in [0.08, 1] (a
        16-bit window the scene fills a part of, or an 8-bit AGC's output range);
      * 8-bit quantization (0.6 of the frames whose span s is at least 0.3): round(255 x) / 255;
      * defect pixels (0.4): 5 to 40 single pixels stuck at 0 or 1.
    What it cannot do honestly is left out: more noise (it would push the faint labelled targets under
    the noise floor) and blur (it widens the spec's 10 %-of-peak box)."""
    if p <= 0 or rng.random() >= p:
        return x
    v = x[0].double()
    H, W = v.shape
    if rng.random() < 0.25:
        v = unsharp3(v, rng.uniform(0.2, 0.8))
    lo, hi = float(v.min()), float(v.max())
    rngv = max(hi - lo, 1e-6)
    if rng.random() < 0.5:
        grid = rng.uniform(-1, 1, (3, 4))
        v = v + smooth_field(H, W, grid, rng.uniform(0, 0.075) * rngv, rng.uniform(-0.1, 0.1) * rngv)
    eq_mix = rng.uniform(0.1, 0.7) if rng.random() < 0.5 else None
    gamma = rng.uniform(0.7, 1.4)
    span = math.exp(rng.uniform(math.log(0.08), 0.0))
    offset = rng.uniform(0, 1 - span)
    quantize = span >= 0.3 and rng.random() < 0.6
    u = tone_map(v, eq_mix, gamma, offset, span, quantize)
    if rng.random() < 0.4:
        n = int(rng.integers(5, 41))
        ys, xs = rng.integers(0, H, n), rng.integers(0, W, n)
        ok = outside_boxes(ys, xs, boxes, H, W, 3)
        u[torch.from_numpy(ys[ok]), torch.from_numpy(xs[ok])] = torch.from_numpy(
            rng.integers(0, 2, int(ok.sum())).astype(np.float64))
    return u.to(x.dtype)[None]


def unsharp3(v: torch.Tensor, amount: float) -> torch.Tensor:
    """v + amount * (v - the 3x3 box mean of v, edges replicated) for a [H, W] frame."""
    box3 = F.avg_pool2d(F.pad(v[None, None], (1, 1, 1, 1), mode="replicate"), 3, 1)[0, 0]
    return v + amount * (v - box3)


def smooth_field(H: int, W: int, grid: np.ndarray, amp: float, vignette: float) -> torch.Tensor:
    """amp * (the grid in [-1, 1], bilinear over the frame, corners on the corners) + vignette * (1 - r^2 / 2),
    r the distance from the centre in half-sides (1 at the side centres): a vignette > 0 is brightest in the
    middle, < 0 is its inverse (narcissus)."""
    f = F.interpolate(torch.from_numpy(grid)[None, None], size=(H, W), mode="bilinear", align_corners=True)[0, 0]
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, H, dtype=f.dtype), torch.linspace(-1, 1, W, dtype=f.dtype),
                            indexing="ij")
    return amp * f + vignette * (1 - 0.5 * (xx * xx + yy * yy))


def tone_map(v: torch.Tensor, eq_mix, gamma: float, offset: float, span: float, quantize: bool) -> torch.Tensor:
    """The frame's [min, max] onto [0, 1], blended with its histogram equalization (weight eq_mix; None:
    none), raised to gamma, put on [offset, offset + span], then rounded to 8-bit levels if quantize. Every
    step is non-decreasing in the input value, so no pixel changes rank (a target stays above or below its
    background)."""
    lo, hi = float(v.min()), float(v.max())
    u = (v - lo) / max(hi - lo, 1e-6)
    if eq_mix is not None:
        hist = torch.histc(u.float(), bins=256, min=0.0, max=1.0).double()
        cdf = torch.cumsum(hist, 0) / hist.sum()
        u = (1 - eq_mix) * u + eq_mix * cdf[(u * 255).round().long().clamp(0, 255)]
    u = offset + span * u.clamp(0, 1) ** gamma
    return (u * 255).round() / 255 if quantize else u


def outside_boxes(ys: np.ndarray, xs: np.ndarray, boxes: torch.Tensor, H: int, W: int, margin: float) -> np.ndarray:
    """Which pixels (ys[i], xs[i]) lie outside every box (normalized cxcywh of an H x W frame) grown by
    margin pixels on each side: pixel (y, x) is the square [x, x + 1) x [y, y + 1); the box edges are
    rounded to 1e-3 px first (the data's edges are whole pixels; their normalized float32 form is off by up to
    about 1e-4 px)."""
    ok = np.ones(len(ys), bool)
    for x0, y0, x1, y1 in pixel_edges(boxes, H, W).tolist():
        x0, y0, x1, y1 = round(x0, 3) - margin, round(y0, 3) - margin, round(x1, 3) + margin, round(y1, 3) + margin
        ok &= ~((xs + 1 > x0) & (xs < x1) & (ys + 1 > y0) & (ys < y1))
    return ok


def pixel_edges(t: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Normalized cxcywh boxes [N, 4] of an H x W frame as pixel-edge x0, y0, x1, y1 [N, 4]."""
    if not len(t):
        return torch.zeros(0, 4)
    return torch.stack([(t[:, 0] - t[:, 2] / 2) * W, (t[:, 1] - t[:, 3] / 2) * H,
                        (t[:, 0] + t[:, 2] / 2) * W, (t[:, 1] + t[:, 3] / 2) * H], 1)


def frame_position_embedding(shapes, geom: torch.Tensor, num_pos_feats: int, temperature: float) -> torch.Tensor:
    """sine_position_embedding of each level as the whole frame gives it, for inputs that are windows
    of the frame (--crop-geometry frame). geom [B, 4] = (ox, oy, sx, sy): frame-normalized coordinate =
    o + s * window-normalized coordinate (o: the window's origin / frame side, s: window side / frame
    side). DINO normalizes row index + 1 by the map's height; with window height h = s * H (the crop
    sides are multiples of the largest stride), oy + sy * (r + 1) / h = (y0 / stride + r + 1) / (H /
    stride), the frame's value at that feature row. Returns [B, sum h*w, 2 * num_pos_feats], the
    layout of Static.pos ([pos_y, pos_x], sin / cos interleaved)."""
    eps = 1e-6
    scale = 2 * math.pi
    ox, oy, sx, sy = (geom[:, i][:, None, None] for i in range(4))
    out = []
    for h, w in shapes:
        yw = (torch.arange(1, h + 1, dtype=torch.float32) / (h + eps))[None, :, None]
        xw = (torch.arange(1, w + 1, dtype=torch.float32) / (w + eps))[None, None, :]
        y = ((oy + sy * yw) * scale).expand(-1, h, w)
        x = ((ox + sx * xw) * scale).expand(-1, h, w)
        out.append(sine_grid_embedding(y, x, num_pos_feats, temperature).flatten(1, 2))
    return torch.cat(out, 1)


def window_geometry(origins, flipped, crop, frame) -> torch.Tensor:
    """geom [B, 4] of frame_position_embedding for windows of size crop (h, w) cut at origins [(x0, y0)]
    from frames of size frame (H, W), flipped[k]: window k was flipped left-right after the cut, which
    makes it the window of the flipped frame at the mirrored origin W - x0 - w."""
    (ch, cw), (H, W) = crop, frame
    return torch.tensor([[(W - x0 - cw if f else x0) / W, y0 / H, cw / W, ch / H]
                         for (x0, y0), f in zip(origins, flipped)], dtype=torch.float32)


def to_frame_boxes(b: torch.Tensor, geom: torch.Tensor) -> torch.Tensor:
    """Window-normalized cxcywh [B, N, 4] -> frame-normalized (geom as in frame_position_embedding)."""
    o = torch.cat((geom[:, None, :2], torch.zeros_like(geom[:, None, :2])), -1)
    s = torch.cat((geom[:, None, 2:], geom[:, None, 2:]), -1)
    return o + s * b


def normalize(x1: torch.Tensor, cfg: Config) -> torch.Tensor:
    mean = torch.tensor(cfg.mean)[None, :, None, None]
    std = torch.tensor(cfg.std)[None, :, None, None]
    return (x1.expand(-1, 3, -1, -1) - mean) / std


def size_priors(targets, r: int) -> torch.Tensor:
    """R normalized (w, h) priors: mean w, h of the R area-quantile groups of the training boxes."""
    allb = torch.cat([t for t in targets if len(t)], 0)
    order = torch.argsort(allb[:, 2] * allb[:, 3])
    groups = torch.tensor_split(allb[order], r)
    return torch.stack([g[:, 2:].mean(0) for g in groups]).float()


def gaussian_target(boxes: torch.Tensor, hp: int, wp: int) -> torch.Tensor:
    """The paper's G_box on the Hp x Wp grid (cell (u, v) centred at ((v+.5)/Wp, (u+.5)/Hp))."""
    if len(boxes) == 0:
        return torch.full((hp, wp), 1.0 / (hp * wp))
    u = torch.arange(hp, dtype=torch.float32)[:, None]
    v = torch.arange(wp, dtype=torch.float32)[None, :]
    g = torch.zeros(hp, wp)
    for cx, cy, bw, bh in boxes.tolist():
        sx = max(1.5, 0.5 * wp * bw)
        sy = max(1.5, 0.5 * hp * bh)
        e = torch.exp(-((v - (cx * wp - 0.5)) ** 2) / (2 * sx * sx) - ((u - (cy * hp - 0.5)) ** 2) / (2 * sy * sy))
        g = g + e / e.sum()
    return g / g.sum()


def load_priority_targets(path: str, coco, hp: int, wp: int):
    """Maps [N, Hp, Wp] and weights [N] written by `gaze-detr priority-targets` (any of the paper's
    three schemes, README "Priority supervision targets"), checked against the annotations' image
    order and the model's priority grid. The maps are in the un-flipped frame geometry."""
    from safetensors import safe_open

    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
        maps, weights = f.get_tensor("maps").float(), f.get_tensor("weights").float()
    if meta.get("format") != "gaze-detr-priority-targets/1":
        raise SystemExit(f"{path}: not a gaze-detr priority-targets file (format {meta.get('format')!r})")
    if meta.get("grid") != f"{hp}x{wp}" or tuple(maps.shape[1:]) != (hp, wp):
        raise SystemExit(f"{path}: grid {meta.get('grid')} / {tuple(maps.shape)} is not the model's {hp}x{wp}")
    ids = json.loads(meta.get("image_ids", "[]"))
    want = [im["id"] for im in coco["images"]]
    if ids != want:
        raise SystemExit(f"{path}: its {len(ids)} image ids are not the annotations' {len(want)} images in order")
    return maps, weights, meta.get("scheme", "?")


# --------------------------------------------------------------------------
# Model: train-time BN in the backbone, batched forward reusing the reference modules
# --------------------------------------------------------------------------


def build_model(cfg: Config, priors=None, seed=42) -> GazeDETR:
    torch.manual_seed(seed)
    model = GazeDETR(cfg)
    body = model.backbone[0].body

    def swap(mod):
        for name, ch in mod.named_children():
            if isinstance(ch, ref.FrozenBatchNorm2d):
                setattr(mod, name, nn.BatchNorm2d(ch.weight.numel(), eps=1e-5))
            else:
                swap(ch)

    swap(body)
    for m in body.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        if isinstance(m, ref.Bottleneck):
            nn.init.zeros_(m.bn3.weight)  # zero-init residual
    # DETR-style inits
    prior = -math.log((1 - 0.01) / 0.01)
    nn.init.constant_(model.class_embed[0].bias, prior)
    nn.init.constant_(model.transformer.enc_out_class_embed.bias, prior)
    for mlp in (model.bbox_embed[0], model.transformer.enc_out_bbox_embed):
        nn.init.zeros_(mlp.layers[-1].weight)
        nn.init.zeros_(mlp.layers[-1].bias)
    for m in model.modules():
        if isinstance(m, ref.MSDeformAttn):
            nn.init.zeros_(m.sampling_offsets.weight)
            th = torch.arange(m.n_heads, dtype=torch.float32) * (2.0 * math.pi / m.n_heads)
            grid = torch.stack([th.cos(), th.sin()], -1)
            grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(m.n_heads, 1, 1, 2).repeat(1, m.n_levels, m.n_points, 1)
            for i in range(m.n_points):
                grid[:, :, i, :] *= i + 1
            with torch.no_grad():
                m.sampling_offsets.bias.copy_(grid.view(-1))
            nn.init.zeros_(m.attention_weights.weight)
            nn.init.zeros_(m.attention_weights.bias)
            nn.init.xavier_uniform_(m.value_proj.weight)
            nn.init.zeros_(m.value_proj.bias)
            nn.init.xavier_uniform_(m.output_proj.weight)
            nn.init.zeros_(m.output_proj.bias)
    nn.init.normal_(model.transformer.level_embed)
    for p in model.input_proj:
        nn.init.xavier_uniform_(p[0].weight, gain=1)
        nn.init.zeros_(p[0].bias)
    if cfg.paqi and priors is not None:
        model.paqi.size_priors.copy_(priors)
    return model


def on_cpu(obj):
    """obj (tensors in dicts / lists) with every tensor on the CPU: what a state written on another
    device must be to load anywhere (the identity for CPU tensors)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(on_cpu(v) for v in obj)
    return obj


def export_state_dict(model: GazeDETR):
    """State dict in the reference's (DINO) key layout: BN -> FrozenBN buffers."""
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}


class Static:
    """Shape-only tensors (spec 6), computed once."""

    def __init__(self, model: GazeDETR, shapes, wh_scale=(1.0, 1.0)):
        """wh_scale: (sx, sy) the two-stage proposals' normalized size 0.05 * 2^l is multiplied by. For a
        window of the frame it is frame side / window side, so a level-l proposal keeps its pixel size
        (0.05 * 2^l of the frame, as at inference). Without it a proposal in a 256x320 window is half
        as many pixels wide as on the whole frame, and the same encoder output (the features of a
        target do not know whether they are in a window) would mean a box of half the size: a model
        trained mostly on windows then draws its boxes too large on whole frames. The embeddings of
        absolute position (the encoder's sine position embedding, the decoder's embedding of its
        reference boxes) are normalized to the input, so they span the window, not the frame, unless
        forward_train is given the window's geometry (--crop-geometry frame)."""
        cfg = model.cfg
        d = cfg.d_model
        self.shapes = shapes
        self.pos = [sine_position_embedding(h, w, d // 2, cfg.pe_temperature, torch.float32).flatten(1).t() for h, w in shapes]
        refs, props = [], []
        for l, (h, w) in enumerate(shapes):
            yy, xx = torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w, indexing="ij")
            c = torch.stack((xx.reshape(-1), yy.reshape(-1)), -1)
            refs.append(c)
            wh = torch.tensor([0.05 * 2.0**l * wh_scale[0], 0.05 * 2.0**l * wh_scale[1]]).expand_as(c)
            props.append(torch.cat((c, wh), -1))
        self.enc_ref = torch.cat(refs, 0)
        props = torch.cat(props, 0)
        self.valid = ((props > 0.01) & (props < 0.99)).all(-1, keepdim=True)
        self.props_unsig = torch.log(props / (1 - props)).masked_fill(~self.valid, math.inf)


# --msda fused (default): msda_cpu's one-pass kernel; --msda torch: the grid_sample formulation below
# (the same function up to rounding: check_msda.py).
FUSED_MSDA = True


def msda(mod: ref.MSDeformAttn, query, refp, value_in, shapes):
    """Batched MSDeformAttn with the reference module's weights and semantics."""
    B, Q, C = query.shape
    nh, nl, npt = mod.n_heads, mod.n_levels, mod.n_points
    hd = C // nh
    value = mod.value_proj(value_in)
    off = mod.sampling_offsets(query).view(B, Q, nh, nl, npt, 2)
    attn = F.softmax(mod.attention_weights(query).view(B, Q, nh, nl * npt), -1).view(B, Q, nh, nl, npt)
    if FUSED_MSDA and refp.shape[-1] == 2:
        # the kernel adds the pixel offsets to the reference points itself
        out = msda_cpu.msda_core(value.view(B, -1, nh, hd), shapes, off, attn, ref=refp.expand(B, -1, -1))
        return mod.output_proj(out)
    if refp.shape[-1] == 2:
        # refp + off / (w_l, h_l) element by element, laid out with an inner dimension of
        # heads * levels * points * 2 (a broadcast over an inner dimension of 2 is slow on CPU)
        norm = torch.tensor([[w, h] for (h, w) in shapes], dtype=query.dtype)
        div = norm[None, :, None, :].expand(nh, nl, npt, 2).reshape(-1)
        loc = (refp.repeat(1, 1, nh * nl * npt) + off.reshape(B, Q, -1) / div).view(B, Q, nh, nl, npt, 2)
    else:
        loc = refp[:, :, None, None, None, :2] + off / npt * refp[:, :, None, None, None, 2:] * 0.5
    core = msda_cpu.msda_core if FUSED_MSDA else grid_sample_core
    return mod.output_proj(core(value.view(B, -1, nh, hd), shapes, loc, attn))


def grid_sample_core(value, shapes, loc, attn):
    """msda_cpu.msda_core's function with F.grid_sample per level (value [B, S, heads, hd], loc
    [B, Q, heads, L, P, 2] in [0, 1], attn [B, Q, heads, L, P]; returns [B, Q, heads * hd])."""
    B, S, nh, hd = value.shape
    Q, npt = loc.shape[1], loc.shape[4]
    out = 0
    start = 0
    for l, (h, w) in enumerate(shapes):
        v = value[:, start:start + h * w].reshape(B, h, w, nh, hd).permute(0, 3, 4, 1, 2).reshape(B * nh, hd, h, w)
        start += h * w
        grid = (2 * loc[:, :, :, l] - 1).permute(0, 2, 1, 3, 4).reshape(B * nh, Q, npt, 2)
        s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        a = attn[:, :, :, l].permute(0, 2, 1, 3).reshape(B * nh, 1, Q, npt)
        out = out + (s * a).sum(-1)
    return out.view(B, nh, hd, Q).permute(0, 3, 1, 2).reshape(B, Q, nh * hd)


def prepare_dn(model: GazeDETR, tgt_boxes, dn_number: int, label_noise: float, box_noise: float, gen: torch.Generator):
    """DINO-style contrastive denoising queries for a batch (training only).

    Returns a dict (content [B, P, d], ref_unsig [B, P, 4], P, S, groups, pos = the positive rows as
    (frame, row, box index)), or None when the batch has no boxes; `dn_attn_mask` builds the mask. Group g occupies rows [2*g*S, 2*(g+1)*S) (S = the batch's largest box
    count): S positive rows, then S negative rows; rows past a frame's box count are padding (zero
    content, reference box at the frame centre) and count as background in the loss."""
    B = len(tgt_boxes)
    counts = [len(t) for t in tgt_boxes]
    S = max(counts)
    if S == 0 or dn_number <= 0:
        return None
    groups = max(dn_number // (2 * S), 1)
    P = 2 * S * groups
    d = model.cfg.d_model
    labels = torch.zeros(B, P, dtype=torch.long)
    boxes = torch.full((B, P, 4), 0.5)
    real = torch.zeros(B, P, dtype=torch.bool)
    pos = []  # (b, row, gt index)
    for b, t in enumerate(tgt_boxes):
        n = len(t)
        if n == 0:
            continue
        for g in range(groups):
            for neg in (0, 1):
                rows = torch.arange(n) + 2 * g * S + neg * S
                xyxy = cxcywh_to_xyxy(t)
                half = torch.cat((t[:, 2:], t[:, 2:]), 1) * 0.5
                sign = torch.randint(0, 2, (n, 4), generator=gen, device=gen.device).to(t.device).float() * 2 - 1
                part = torch.rand(n, 4, generator=gen, device=gen.device).to(t.device) + float(neg)
                nb = (xyxy + sign * part * half * box_noise).clamp(0.0, 1.0)
                cxcy = (nb[:, :2] + nb[:, 2:]) * 0.5
                wh = (nb[:, 2:] - nb[:, :2]).clamp(min=1e-4)
                boxes[b, rows] = torch.cat((cxcy, wh), 1)
                lab = torch.full((n,), UAV_LABEL, dtype=torch.long)
                flip = torch.rand(n, generator=gen, device=gen.device).to(t.device) < label_noise * 0.5
                lab[flip] = torch.randint(0, model.cfg.num_classes, (int(flip.sum()),), generator=gen,
                                          device=gen.device).to(t.device)
                labels[b, rows] = lab
                real[b, rows] = True
                if not neg:
                    pos.extend((b, int(r), k) for k, r in enumerate(rows.tolist()))
    content = model.label_enc(labels) * real[..., None]
    ref_unsig = inverse_sigmoid(boxes.clamp(1e-4, 1 - 1e-4))
    return dict(content=content, ref_unsig=ref_unsig, P=P, S=S, groups=groups, pos=pos)


def dn_attn_mask(dn, nq: int):
    """True = may not attend: the matching (and PAQI) queries never see the denoising rows, and each
    denoising group sees only itself and the matching queries."""
    P, S = dn["P"], dn["S"]
    m = torch.zeros(P + nq, P + nq, dtype=torch.bool)
    m[P:, :P] = True
    for g in range(dn["groups"]):
        lo, hi = 2 * g * S, 2 * (g + 1) * S
        m[lo:hi, :lo] = True
        m[lo:hi, hi:P] = True
    return m


def forward_train(model: GazeDETR, st: Static, x, paqi_on: bool, dn=None, prior_scale=(1.0, 1.0), geom=None):
    """prior_scale: (sx, sy) the PAQI size priors (normalized to the whole frame) are multiplied by, for an
    input that is a window of the frame (frame width / window width, height alike). geom [B, 4] (None:
    the input is the frame): where each window lies in its frame (frame_position_embedding); the two
    embeddings of absolute position, the encoder's sine position embedding and the decoder queries'
    sine embedding of their reference boxes, are then computed in frame coordinates, as at inference.
    Sampling locations and boxes stay window-normalized (they address the window's feature maps)."""
    cfg = model.cfg
    d = cfg.d_model
    B = x.shape[0]
    out = {}
    feats, srcs = model._feature_levels(x)
    if cfg.priority_head:
        hp, wp = cfg.priority_grid
        z = model.priority_head(srcs[0])
        if z.shape[-2:] != (hp, wp):
            z = F.interpolate(z, size=(hp, wp), mode="bilinear", align_corners=False, antialias=False)
        logp = F.log_softmax(z.reshape(B, -1), -1)
        p = logp.exp().view(B, 1, hp, wp)
        out["priority_logp"] = logp
        out["priority_p"] = p[:, 0]
    if cfg.rpfm:
        srcs = [s + model.rpfm.gamma[l] * (F.interpolate(p, size=s.shape[-2:], mode="bilinear", align_corners=False,
                                                          antialias=False) * s) for l, s in enumerate(srcs)]
    shapes = st.shapes
    src_flat = torch.cat([s.flatten(2).transpose(1, 2) for s in srcs], 1)  # B, S, C
    if geom is None:
        pos = torch.cat([st.pos[l] + model.transformer.level_embed[l] for l in range(len(shapes))], 0)[None]
    else:
        lvl = torch.cat([model.transformer.level_embed[l].expand(h * w, -1) for l, (h, w) in enumerate(shapes)], 0)
        pos = frame_position_embedding(shapes, geom, d // 2, cfg.pe_temperature) + lvl[None]
    enc_ref = st.enc_ref[None].expand(B, -1, -1)
    memory = src_flat
    for layer in model.transformer.encoder.layers:
        memory = layer.norm1(memory + msda(layer.self_attn, memory + pos, enc_ref, memory, shapes))
        memory = layer.norm2(memory + layer.linear2(F.relu(layer.linear1(memory))))
    tr = model.transformer
    out_mem = tr.enc_output_norm(tr.enc_output(memory.masked_fill(~st.valid[None], 0.0)))
    enc_cls = tr.enc_out_class_embed(out_mem)
    enc_coord = tr.enc_out_bbox_embed(out_mem) + st.props_unsig[None]
    nd = cfg.num_queries
    topk = torch.topk(enc_cls.max(-1)[0], nd, dim=1)[1]
    ref_unsig = torch.gather(enc_coord, 1, topk[..., None].expand(-1, -1, 4))
    out["enc"] = (torch.gather(enc_cls, 1, topk[..., None].expand(-1, -1, cfg.num_classes)), ref_unsig.sigmoid())
    ref_unsig = ref_unsig.detach()
    tgt = tr.tgt_embed.weight[None].expand(B, -1, -1)
    valid = torch.ones(B, nd, dtype=torch.bool)
    if cfg.paqi and paqi_on:
        kr = cfg.paqi_k * cfg.paqi_r
        anchors = torch.zeros(B, kr, 4)
        acc = torch.zeros(B, kr, dtype=torch.bool)
        pd = out["priority_p"].detach()
        hp, wp = cfg.priority_grid
        for b in range(B):
            peaks, _, _, accepted = model._paqi_peaks(pd[b])
            if accepted:
                acc[b] = True
                rows = []
                for (u, v, _s) in peaks:
                    for r in range(cfg.paqi_r):
                        pw = min(float(model.paqi.size_priors[r, 0]) * prior_scale[0], 0.99)
                        ph = min(float(model.paqi.size_priors[r, 1]) * prior_scale[1], 0.99)
                        rows.append(torch.tensor([(v + 0.5) / wp, (u + 0.5) / hp, pw, ph]))
                anchors[b] = inverse_sigmoid(torch.stack(rows))
        ref_unsig = torch.cat((ref_unsig, anchors), 1)
        a_tgt = (model.paqi.anchor_embed.weight + model.paqi.type_embed.weight[0])[None].expand(B, -1, -1)
        tgt = torch.cat((tgt, a_tgt), 1)
        valid = torch.cat((valid, acc), 1)
        out["paqi_accept_rate"] = float(acc[:, 0].float().mean())
    attn_mask = None
    if dn is not None:
        attn_mask = dn_attn_mask(dn, tgt.shape[1])
        tgt = torch.cat((dn["content"], tgt), 1)
        ref_unsig = torch.cat((dn["ref_unsig"], ref_unsig), 1)
        valid = torch.cat((torch.ones(B, dn["P"], dtype=torch.bool), valid), 1)
    kpm = ~valid
    dec = tr.decoder
    refb = ref_unsig.sigmoid()
    references = [refb]
    hs = []
    output = tgt
    nq = output.shape[1]
    for lid, layer in enumerate(dec.layers):
        refe = refb if geom is None else to_frame_boxes(refb, geom)
        query_pos = dec.ref_point_head(sine_embed_4d(refe.reshape(-1, 4), d).view(B, nq, 2 * d))
        q = (output + query_pos).transpose(0, 1)
        sa = layer.self_attn(q, q, output.transpose(0, 1), key_padding_mask=kpm, attn_mask=attn_mask,
                             need_weights=False)[0].transpose(0, 1)
        output = layer.norm2(output + sa)
        output = layer.norm1(output + msda(layer.cross_attn, output + query_pos, refb, memory, shapes))
        output = layer.norm3(output + layer.linear2(F.relu(layer.linear1(output))))
        new_ref = (dec.bbox_embed[lid](output) + inverse_sigmoid(refb)).sigmoid()
        hs.append(dec.norm(output))
        references.append(new_ref)
        refb = new_ref.detach()
    layers = [
        (model.class_embed[l](hs[l]), (model.bbox_embed[l](hs[l]) + inverse_sigmoid(references[l])).sigmoid())
        for l in range(cfg.dec_layers)
    ]
    P = dn["P"] if dn is not None else 0
    out["layers"] = [(lg[:, P:], bx[:, P:]) for lg, bx in layers]
    out["dn_layers"] = [(lg[:, :P], bx[:, :P]) for lg, bx in layers] if P else []
    out["valid"] = valid[:, P:]
    return out


# --------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------


def cxcywh_to_xyxy(b):
    cx, cy, w, h = b.unbind(-1)
    return torch.stack((cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), -1)


def giou(a, b):
    """Pairwise GIoU of xyxy boxes a [N,4], b [M,4] -> [N,M]."""
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None] - inter
    iou = inter / union.clamp(min=1e-12)
    lt2 = torch.min(a[:, None, :2], b[None, :, :2])
    rb2 = torch.max(a[:, None, 2:], b[None, :, 2:])
    wh2 = (rb2 - lt2).clamp(min=0)
    area = wh2[..., 0] * wh2[..., 1]
    return iou - (area - union) / area.clamp(min=1e-12)


ALPHA, GAMMA = 0.25, 2.0
W_CLS, W_L1, W_GIOU = 1.0, 5.0, 2.0
C_CLS, C_L1, C_GIOU = 2.0, 5.0, 2.0
UAV_LABEL = 1


@torch.no_grad()
def hungarian(logits, boxes, tgt_boxes, valid):
    """Per sample (row indices into the valid queries' positions, gt indices)."""
    res = []
    for b in range(logits.shape[0]):
        t = tgt_boxes[b]
        if len(t) == 0:
            res.append((torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)))
            continue
        vi = torch.nonzero(valid[b])[:, 0]
        prob = logits[b, vi, UAV_LABEL].sigmoid()
        neg = (1 - ALPHA) * prob**GAMMA * (-(1 - prob + 1e-8).log())
        pos = ALPHA * (1 - prob) ** GAMMA * (-(prob + 1e-8).log())
        c_cls = (pos - neg)[:, None].expand(-1, len(t))
        c_l1 = torch.cdist(boxes[b, vi], t, p=1)
        c_g = -giou(cxcywh_to_xyxy(boxes[b, vi]), cxcywh_to_xyxy(t))
        c = C_L1 * c_l1 + C_CLS * c_cls + C_GIOU * c_g
        r, g = linear_sum_assignment(c.cpu().numpy())
        res.append((vi[torch.as_tensor(r, dtype=torch.long)], torch.as_tensor(g, dtype=torch.long)))
    return res


def set_loss(logits, boxes, tgt_boxes, valid, num_boxes):
    match = hungarian(logits.detach(), boxes.detach(), tgt_boxes, valid)
    onehot = torch.zeros_like(logits)
    for b, (qi, _) in enumerate(match):
        onehot[b, qi, UAV_LABEL] = 1.0
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, onehot, reduction="none")
    p_t = p * onehot + (1 - p) * (1 - onehot)
    fl = ce * (1 - p_t) ** GAMMA * (ALPHA * onehot + (1 - ALPHA) * (1 - onehot))
    l_cls = (fl * valid[..., None]).sum() / num_boxes
    src = torch.cat([boxes[b, qi] for b, (qi, _) in enumerate(match)], 0)
    tgt = torch.cat([tgt_boxes[b][gi] for b, (_, gi) in enumerate(match)], 0)
    if len(src):
        l_l1 = (src - tgt).abs().sum() / num_boxes
        l_g = (1 - torch.diag(giou(cxcywh_to_xyxy(src), cxcywh_to_xyxy(tgt)))).sum() / num_boxes
    else:
        l_l1 = l_g = logits.sum() * 0
    return l_cls, l_l1, l_g


def dn_loss(logits, boxes, dn, tgt_boxes, num_boxes):
    """Denoising loss: positives are matched to their own box by construction; every other
    denoising row (negatives, padding) is background."""
    onehot = torch.zeros_like(logits)
    bi = torch.tensor([p[0] for p in dn["pos"]], dtype=torch.long)
    ri = torch.tensor([p[1] for p in dn["pos"]], dtype=torch.long)
    onehot[bi, ri, UAV_LABEL] = 1.0
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, onehot, reduction="none")
    p_t = p * onehot + (1 - p) * (1 - onehot)
    fl = ce * (1 - p_t) ** GAMMA * (ALPHA * onehot + (1 - ALPHA) * (1 - onehot))
    norm = num_boxes * dn["groups"]
    l_cls = fl.sum() / norm
    src = boxes[bi, ri]
    tgt = torch.stack([tgt_boxes[b][k] for b, _, k in dn["pos"]])
    l_l1 = (src - tgt).abs().sum() / norm
    l_g = (1 - torch.diag(giou(cxcywh_to_xyxy(src), cxcywh_to_xyxy(tgt)))).sum() / norm
    return l_cls, l_l1, l_g


def priority_loss(logp, gts, weights, lam_sim=1.0, eps=1e-8):
    p = logp.exp()
    g = gts.reshape(gts.shape[0], -1)
    kl = (g * (torch.log(g + eps) - torch.log(p + eps))).sum(-1)
    sim = torch.min(g, p).sum(-1)
    per = kl + lam_sim * (1 - sim)
    # kl and sim are only logged: detached, so float() neither warns nor keeps the graph
    wsum = weights.sum() + 1e-8
    return (weights * per).sum() / wsum, float((weights * kl).detach().sum() / wsum.detach()), \
        float((weights * sim).detach().sum() / wsum.detach())


# --------------------------------------------------------------------------
# Training loop
# --------------------------------------------------------------------------


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, nargs="+", metavar="DIR",
                    help="one or more gen_sequences.py outputs; several are one training set (their train "
                         "frames in the order given), e.g. the plain and the --variety frames mixed")
    ap.add_argument("--modules", choices=sorted(MODULE_ROWS), default="m4",
                    help="the paper's ablation row: m0 plain DINO, m1 + priority loss, m2 + RPFM, m3 + PAQI, m4 all")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=100000)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--lr-backbone", type=float, default=1e-4)
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--input-size", default="256x320", help="HxW")
    ap.add_argument("--paqi-warmup", type=float, default=0.3)
    ap.add_argument("--lr-drop", type=float, default=0.85)
    ap.add_argument("--lambda-p", type=float, default=0.5)
    ap.add_argument("--lambda-sim", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-minutes", type=float, default=1e9, help="safety stop: save and exit after this wall time")
    ap.add_argument("--log-every", type=int, default=25)
    ap.add_argument("--dn-number", type=int, default=0, help="denoising queries per batch frame (DINO: 100); 0: none")
    ap.add_argument("--dn-label-noise", type=float, default=0.5)
    ap.add_argument("--dn-box-noise", type=float, default=1.0)
    ap.add_argument("--resume", default=None, metavar="STATE.pt",
                    help="continue a run from its resumable state (written every --save-every-min to OUT.resume.pt)")
    ap.add_argument("--save-every-min", type=float, default=10.0)
    ap.add_argument("--stop-after-min", type=float, default=1e9,
                    help="save the resumable state and export after this wall time; unlike --max-minutes the "
                         "phases stay defined by --steps, so a resumed run is the same recipe")
    ap.add_argument("--priority-targets", default=None, metavar="FILE.safetensors",
                    help="priority maps and weights from `gaze-detr priority-targets` (box-derived, real-gaze or "
                         "pseudo-gaze) instead of the built-in box-derived G")
    ap.add_argument("--msda", choices=["fused", "torch"], default=None,
                    help="deformable attention: msda_cpu's fused kernel (the default on the CPU), or the "
                         "grid_sample formulation (the default, and the only choice, on another device)")
    ap.add_argument("--device", default="cpu", help="cpu, or a torch device such as cuda (module docstring)")
    ap.add_argument("--crop", default=None, metavar="HxW",
                    help="train most steps on HxW windows of the frames at native scale (module docstring)")
    ap.add_argument("--invert", type=float, default=0.0, metavar="P",
                    help="polarity augmentation: each frame x -> 1 - x with probability P (module docstring)")
    ap.add_argument("--photometric", type=float, default=0.0, metavar="P",
                    help="re-apply a random display / sensor chain to a frame with probability P (photometric())")
    ap.add_argument("--crop-batch", type=int, default=None, help="frames per crop step (default --batch)")
    ap.add_argument("--min-contrast", type=float, default=0.0, metavar="C",
                    help="leave out training boxes whose annotation gives |contrast| < C (noise std units; "
                         "--variety data: a third of its boxes are below 4, many invisible in their frame); "
                         "a frame left without boxes trains as target-absent. Boxes without the field stay")
    ap.add_argument("--max-sat-frac", type=float, default=1.0, metavar="F",
                    help="leave out of training the boxes whose annotation's sat_frac (gen_train4.py: clipped by the "
                         "display, often invisible) is above F")
    ap.add_argument("--crop-geometry", choices=["window", "frame"], default="window",
                    help="with --crop: the encoder's position embedding and the decoder's reference-box "
                         "embedding normalized to the window (window: the runs until 2026-12-25) or to the "
                         "frame, as at inference (frame: forward_train)")
    ap.add_argument("--full-every", type=int, default=4,
                    help="with --crop: every N-th step (and every step after the LR drop) on whole frames")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    if dev.type != "cpu":
        if a.msda == "fused":
            raise SystemExit("--msda fused is msda_cpu's CPU kernel: on another device use --msda torch")
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise SystemExit(f"--device {a.device}: this torch sees no CUDA device")
        torch.set_default_device(dev)
    a.msda = a.msda or ("fused" if dev.type == "cpu" else "torch")
    global FUSED_MSDA  # noqa: PLW0603
    FUSED_MSDA = a.msda == "fused"
    if FUSED_MSDA:
        try:
            msda_cpu.extension()  # compiled on first use (about a minute), cached by torch
        except Exception as e:  # noqa: BLE001 (compiler, ninja or headers missing: say so, do not crash later)
            raise SystemExit(f"--msda fused: could not build msda_cpu ({type(e).__name__}: {e}); it needs a C++ "
                             "compiler and ninja (train-requirements.txt), or run with --msda torch") from e
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    hin, win = (int(v) for v in a.input_size.split("x"))
    cfg = make_config(a.modules, (hin, win), a.width, dn=a.dn_number > 0)
    t0 = time.time()
    if a.priority_targets and len(a.data) > 1:
        raise SystemExit("--priority-targets: the maps of one --data directory's train.json (give only that one)")
    parts = [load_split(d_, "train", cfg, a.min_contrast, a.max_sat_frac) for d_ in a.data]
    X = torch.cat([p_[0] for p_ in parts]) if len(parts) > 1 else parts[0][0]
    T = [t for p_ in parts for t in p_[1]]
    coco_train = parts[0][2]
    del parts
    priors = size_priors(T, cfg.paqi_r)
    print(f"data: {len(X)} frames {tuple(X.shape[-2:])}, {sum(len(t) for t in T)} boxes, priors {priors.tolist()}, "
          f"load {time.time() - t0:.1f}s", flush=True)
    model = build_model(cfg, priors, a.seed).to(dev)
    # the frames, boxes and maps live where the model does (no-ops on the CPU)
    X, T = X.to(dev), [t.to(dev) for t in T]
    model.train()
    with torch.no_grad():
        _, srcs = model._feature_levels(normalize(X[:1], cfg))
    st = Static(model, [tuple(s.shape[-2:]) for s in srcs])
    crop = st_crop = None
    if a.crop:
        ch, cw = (int(v) for v in a.crop.split("x"))
        if not (0 < ch <= hin and 0 < cw <= win) or ch % 32 or cw % 32:
            raise SystemExit(f"--crop {a.crop}: a window inside the {hin}x{win} input, sides multiples of 32")
        if a.priority_targets:
            raise SystemExit("--crop uses the built-in box-derived G of each window; --priority-targets maps "
                             "are whole-frame maps")
        if a.full_every < 1:
            raise SystemExit("--full-every: at least 1")
        if a.crop_geometry == "frame" and (ch % 64 or cw % 64 or hin % 64 or win % 64):
            # the last level has stride 64: only then is a window's feature row r the frame's row y0/64 + r
            raise SystemExit(f"--crop-geometry frame: window and input sides multiples of 64 (--crop {a.crop})")
        crop = (ch, cw)
        with torch.no_grad():
            _, srcs_c = model._feature_levels(normalize(X[:1, :, :ch, :cw], cfg))
        st_crop = Static(model, [tuple(s.shape[-2:]) for s in srcs_c], wh_scale=(win / cw, hin / ch))
        print(f"crop training: {ch}x{cw} windows, {a.crop_batch or a.batch} a step; whole frames every "
              f"{a.full_every}th step and after the LR drop", flush=True)
    bb = [p for n, p in model.named_parameters() if n.startswith("backbone.")]
    rest = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    opt = torch.optim.AdamW([{"params": rest, "lr": a.lr}, {"params": bb, "lr": a.lr_backbone}], weight_decay=1e-4)
    nparam = sum(p.numel() for p in model.parameters())
    print(f"config {a.modules}: {json.dumps(cfg.to_json())}\nparams {nparam}", flush=True)
    hp, wp = cfg.priority_grid
    G = torch.stack([gaussian_target(t, hp, wp) for t in T]) if cfg.priority_head else None
    Wt = torch.tensor([1.0 if len(t) else 0.0 for t in T])
    if a.priority_targets and cfg.priority_head:
        G, Wt, scheme = load_priority_targets(a.priority_targets, coco_train, hp, wp)
        G, Wt = G.to(dev), Wt.to(dev)
        print(f"priority targets: {scheme} from {a.priority_targets}, {int((Wt > 0).sum())} of {len(Wt)} frames "
              f"weighted, mean weight {float(Wt.mean()):.3f}", flush=True)
    warm = drop = None
    dropped = paqi_started = False
    order = []
    hist = []
    dn_gen = torch.Generator().manual_seed(a.seed + 1)
    if not 0.0 <= a.invert <= 1.0:
        raise SystemExit(f"--invert {a.invert}: a probability in [0, 1]")
    inv_rng = np.random.default_rng(a.seed + 2)
    if not 0.0 <= a.photometric <= 1.0:
        raise SystemExit(f"--photometric {a.photometric}: a probability in [0, 1]")
    pho_rng = np.random.default_rng(a.seed + 3)
    start, done_s = 0, 0.0
    if a.resume:
        rs = torch.load(a.resume, weights_only=False, map_location="cpu")
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in rs["model"].items()})
        osd = rs["opt"]
        for st_ in osd["state"].values():
            for k in ("exp_avg", "exp_avg_sq"):
                st_[k] = st_[k].float()
        opt.load_state_dict(osd)
        rng.bit_generator.state = rs["np_rng"]
        torch.set_rng_state(rs["torch_rng"])
        dn_gen.set_state(rs["dn_rng"])
        if "inv_rng" in rs:  # states written before --invert existed start its stream fresh
            inv_rng.bit_generator.state = rs["inv_rng"]
        if "pho_rng" in rs:  # likewise for --photometric
            pho_rng.bit_generator.state = rs["pho_rng"]
        start, order, hist, done_s = rs["step"], rs["order"], rs["hist"], rs["train_seconds"]
        warm, drop, dropped, paqi_started = rs["paqi_from_step"], rs["lr_drop_step"], rs["dropped"], rs["paqi_started"]
        if rs.get("n_frames", len(X)) != len(X):
            # resumed on another data set (e.g. more varied frames): start a fresh epoch over it
            print(f"resume: the data has {len(X)} frames, the state's epoch order {rs.get('n_frames')}: new order", flush=True)
            order = []
        print(f"resumed {a.resume} at step {start} ({done_s / 60:.1f} min trained)", flush=True)

    def save_resume(path, next_step, compact=False):
        # Everything the loop's next step depends on: weights (train-time BN), AdamW moments, the three
        # random streams, the epoch order, phases. compact: moments in bfloat16 (f32's range, so the
        # second moments do not underflow), small enough to commit; resuming from it is not bit-exact.
        osd = opt.state_dict()
        if compact:
            osd = dict(osd, state={i: {k: (v.bfloat16() if k in ("exp_avg", "exp_avg_sq") else v) for k, v in st_.items()}
                                   for i, st_ in osd["state"].items()})
        torch.save(dict(model=on_cpu(model.state_dict()), opt=on_cpu(osd), np_rng=rng.bit_generator.state, torch_rng=torch.get_rng_state(),
                        dn_rng=dn_gen.get_state(), inv_rng=inv_rng.bit_generator.state,
                        pho_rng=pho_rng.bit_generator.state, step=next_step, order=list(order), hist=hist,
                        train_seconds=done_s + time.time() - t_start, paqi_from_step=warm, lr_drop_step=drop,
                        dropped=dropped, paqi_started=paqi_started, args=vars(a), n_frames=len(X)), path + ".tmp")
        os.replace(path + ".tmp", path)

    t_start = time.time()
    last_save = t_start
    step = start
    for step in range(start, a.steps):
        # Phases by step count, or by elapsed fraction of --max-minutes when that is the budget.
        frac = (time.time() - t_start) / 60 / a.max_minutes if a.max_minutes < 1e8 else step / a.steps
        if not dropped and frac >= a.lr_drop:
            dropped, drop = True, step
        elif dropped and frac < a.lr_drop and a.max_minutes >= 1e8:
            # a resumed run given a longer --steps: the drop moves to 85% of the new length, so the
            # learning rate goes back up until then (a warm restart of the schedule)
            dropped, drop = False, None
            print(f"step {step}: --steps {a.steps} puts the LR drop at step {int(a.lr_drop * a.steps)}", flush=True)
        if not paqi_started and frac >= a.paqi_warmup and cfg.paqi:
            paqi_started, warm = True, step
            print(f"PAQI on from step {step}", flush=True)
        lin = min(1.0, (step + 1) / 50)  # short linear LR warm-up
        for g, base in zip(opt.param_groups, (a.lr, a.lr_backbone)):
            g["lr"] = base * lin * (0.1 if dropped else 1.0)
        cropped = crop is not None and not dropped and step % a.full_every != 0
        bs = (a.crop_batch or a.batch) if cropped else a.batch
        if len(order) < bs:
            order = list(rng.permutation(len(X)))
        idx = [order.pop() for _ in range(bs)]
        if cropped:
            pairs = [crop_sample(X[i], T[i], crop[0], crop[1], rng) for i in idx]
            xb = torch.stack([p[0] for p in pairs]).clone()
            tb = [p[1] for p in pairs]
            origins = [p[2] for p in pairs]
            gb = torch.stack([gaussian_target(t, hp, wp) for t in tb]) if G is not None else None
        else:
            xb = X[idx].clone()
            tb = [T[i].clone() for i in idx]
            gb = G[idx].clone() if G is not None else None
        flip = rng.random(bs) < 0.5
        for k in range(bs):
            if flip[k]:
                xb[k] = xb[k].flip(-1)
                if len(tb[k]):
                    tb[k][:, 0] = 1 - tb[k][:, 0]
                if gb is not None:
                    # A loaded map is flipped along its columns: exactly the map of the flipped frame (the
                    # grid's cell centres are symmetric, x -> W - x is v -> Wp - 1 - v).
                    gb[k] = gb[k].flip(-1) if a.priority_targets else gaussian_target(tb[k], hp, wp)
        if a.photometric > 0:
            # after the flip (its boxes), before the polarity switch
            for k in range(bs):
                xb[k] = photometric(xb[k], tb[k], pho_rng, a.photometric)
        if a.invert > 0:
            # boxes and priority maps are those of the un-inverted frame: polarity moves no target
            inv = torch.from_numpy(inv_rng.random(bs) < a.invert).to(xb.device)
            xb = torch.where(inv[:, None, None, None], 1.0 - xb, xb)
        x = normalize(xb, cfg)
        paqi_on = paqi_started
        dn = prepare_dn(model, tb, a.dn_number, a.dn_label_noise, a.dn_box_noise, dn_gen) if a.dn_number > 0 else None
        if cropped:
            geom = window_geometry(origins, flip, crop, (hin, win)) if a.crop_geometry == "frame" else None
            out = forward_train(model, st_crop, x, paqi_on, dn, (win / crop[1], hin / crop[0]), geom)
        else:
            out = forward_train(model, st, x, paqi_on, dn)
        num_boxes = max(float(sum(len(t) for t in tb)), 1.0)
        losses = {}
        total = 0
        nq_valid = out["valid"]
        for l, (lg, bx) in enumerate(out["layers"]):
            c, l1, g = set_loss(lg, bx, tb, nq_valid, num_boxes)
            losses[f"d{l}"] = (c.item(), l1.item(), g.item())
            total = total + W_CLS * c + W_L1 * l1 + W_GIOU * g
        for l, (lg, bx) in enumerate(out["dn_layers"]):
            c, l1, g = dn_loss(lg, bx, dn, tb, num_boxes)
            losses[f"dn{l}"] = (c.item(), l1.item(), g.item())
            total = total + W_CLS * c + W_L1 * l1 + W_GIOU * g
        ev = torch.ones(bs, cfg.num_queries, dtype=torch.bool)
        c, l1, g = set_loss(out["enc"][0], out["enc"][1], tb, ev, num_boxes)
        losses["enc"] = (c.item(), l1.item(), g.item())
        total = total + W_CLS * c + W_L1 * l1 + W_GIOU * g
        if cfg.priority_head:
            # a window without a target is a target-absent frame: weight 0 (paper III-C)
            wb = torch.tensor([1.0 if len(t) else 0.0 for t in tb]) if cropped else Wt[idx]
            lp, kl, sim = priority_loss(out["priority_logp"], gb, wb, a.lambda_sim)
            losses["pri"] = (lp.item(), kl, sim)
            total = total + a.lambda_p * lp
        opt.zero_grad(set_to_none=True)
        total.backward()
        gn = float(torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1))
        opt.step()
        rec = dict(step=step, total=float(total.detach()), gnorm=gn, **{k: v for k, v in losses.items()})
        if "paqi_accept_rate" in out:
            rec["paqi_accept"] = out["paqi_accept_rate"]
        hist.append(rec)
        if step % a.log_every == 0 or step == a.steps - 1:
            el = time.time() - t_start
            last = hist[-a.log_every:]
            avg = lambda key, i: np.mean([h[key][i] for h in last])  # noqa: E731
            msg = (f"step {step} {el / 60:.1f}min total {np.mean([h['total'] for h in last]):.3f} "
                   f"dec(cls/l1/giou) {avg(f'd{cfg.dec_layers - 1}', 0):.3f}/{avg(f'd{cfg.dec_layers - 1}', 1):.4f}/"
                   f"{avg(f'd{cfg.dec_layers - 1}', 2):.3f} enc {avg('enc', 0):.3f}/{avg('enc', 1):.4f}/{avg('enc', 2):.3f}")
            if cfg.priority_head:
                msg += f" pri {avg('pri', 0):.3f} kl {avg('pri', 1):.3f} sim {avg('pri', 2):.3f}"
            if cfg.rpfm:
                msg += f" gamma {[round(float(v), 3) for v in model.rpfm.gamma.detach()]}"
            if "paqi_accept" in rec:
                msg += f" paqi_acc {np.mean([h.get('paqi_accept', 0) for h in last]):.2f}"
            print(msg, flush=True)
        if (time.time() - t_start) / 60 > a.max_minutes:
            print(f"max-minutes reached at step {step}: stopping", flush=True)
            break
        if (time.time() - t_start) / 60 > a.stop_after_min:
            print(f"stop-after-min reached at step {step}: saving (resume with --resume)", flush=True)
            break
        if (time.time() - last_save) / 60 > a.save_every_min:
            save_resume(a.out + ".resume.pt", step + 1)
            last_save = time.time()
    save_resume(a.out + ".resume.pt", step + 1)
    save_resume(a.out + ".resume-compact.pt", step + 1, compact=True)
    train_s = done_s + time.time() - t_start
    model.eval()
    sd = export_state_dict(model)
    args = dict(vars(a), steps_done=step + 1, train_seconds=round(train_s, 1), paqi_from_step=warm, lr_drop_step=drop,
                config=cfg.to_json())
    torch.save({"model": sd, "epoch": step + 1, "args": args}, a.out)
    with open(os.path.splitext(a.out)[0] + ".log.json", "w") as f:
        json.dump(dict(args=args, history=hist), f)
    # strict reload into the unmodified reference + agreement with the training forward
    if dev.type != "cpu":
        # the reference runs on the CPU (it is built under the default device): so does this check
        torch.set_default_device("cpu")
        model, X = model.cpu(), X.cpu()
        st = Static(model, st.shapes)
    m2 = ref.load_checkpoint(a.out, input_size=(hin, win), num_select=cfg.num_select, u16_window=U16_WINDOW)
    with torch.no_grad():
        x = normalize(X[:1], cfg)
        o_ref = m2(x, (512, 640))
        o_tr = forward_train(model, st, x, cfg.paqi)
    n_ok = o_tr["valid"][0].sum()
    diff = float((o_ref["pred_logits"] - o_tr["layers"][-1][0][0, :n_ok]).abs().max())
    print(f"saved {a.out}: {step + 1} steps in {train_s / 60:.1f} min; reference reload strict OK, "
          f"max |logit diff| train-forward vs reference = {diff:.2e}", flush=True)


if __name__ == "__main__":
    main()
