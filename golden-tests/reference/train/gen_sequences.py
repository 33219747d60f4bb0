#!/usr/bin/env python3
"""Deterministic synthetic thermal-IR *sequences* with COCO annotations (issue 9).

Builds on ../frames.py (same noise primitives and scene units 0..1, same 16-bit counts
20000..34000) but renders short video sequences:

  * per sequence: a display polarity (white-hot, or black-hot for a quarter of the sequences),
    a cloud cover from overcast to clear, a sensor-noise and a fixed-pattern level, and a panorama background (sky with a zenith->horizon gradient, wavy horizon
    at a random height, hills, perspective ground clutter, a warm road, buildings with warm
    windows, trees), a cloud layer that drifts, fixed-pattern noise (column offsets, bad
    columns, per-column gain), a global gain/offset, and a bit depth (8 or 16);
  * per frame: camera motion (smooth pan + jitter, integer crop of the panorama), temporal
    sensor noise, 1-3 UAV targets of 2-20 px (kinds: warm/bright, faint, cold-on-warm)
    moving smoothly (constant velocity + slow turn; some fast), mostly against the sky, a fifth of the
    warm ones against ground clutter, occluded by trees and
    buildings (foreground occluder mask) and leaving the view, plus distractors (warm birds
    drifting in the sky, hot spots on the ground) that are not annotated;
  * about 3% target-absent frames (forced blank frames plus targets that are out of view).

Annotations (COCO): bbox [x, y, w, h] in pixel-edge coordinates = bounding box of the
pixels where the target's visible contribution is >= 10% of its peak contribution (spec
section 9; clipped to the frame, occluded pixels excluded), area = w*h, category 1 "uav",
`attributes` per annotation: occlusion (>= 20% of the blob hidden), out_of_view (cut by
the frame border), fast_motion (>= 6 px/frame), distractor (a distractor within 48 px);
images carry `seq`, `frame`, `bit_depth` and the image-level tag `target_absent` when empty.
The paper's size bins (< 100, 100-400, > 400 px^2) come from `area` in the evaluator.

Deterministic: numpy PCG64 streams seeded by (seed, split, sequence), no time or OS input.

Usage: python gen_sequences.py --out DIR [--seed N] [--train-seqs 60] [--test-seqs 8] [--frames 20] [--optics]
(--optics adds a Gaussian optics PSF, quadcopter / fixed-wing / disc target shapes and motion smear, from a
random stream of their own: without it the output is unchanged)
(the first demo model, issue 9, was trained on --seed 20261214 --train-seqs 30 --test-seqs 6 of the
previous version, without polarity, cover, noise-level and ground-target variety)
Writes DIR/{train,test}/*.png and DIR/{train,test}.json.
"""
import argparse
import json
import os
import sys

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from frames import bump, fractal, smoothstep, value_noise  # noqa: E402

DEFAULT_SEED = 20261218
H, W = 512, 640
MARGIN = 56
COUNTS_LO, COUNTS_HI = 20000, 34000
SPLIT_ID = {"train": 0, "test": 1}


def make_background(rng, ph, pw):
    """Panorama (ph, pw): scene without clouds, sky mask, occluder alpha, horizon, cold-target zone."""
    yy, xx = np.mgrid[0:ph, 0:pw].astype(np.float64)
    hfrac = rng.uniform(0.35, 0.75)
    hx = np.arange(pw, dtype=np.float64)
    horizon = hfrac * ph + 10.0 * (value_noise(rng, np.zeros(pw), hx / 90.0) - 0.5)
    hills = 4.0 + rng.uniform(6, 22) * fractal(rng, np.zeros(pw) + 3.0, hx / 60.0, 3)
    ground = yy >= horizon[None, :]
    hill = (yy >= horizon[None, :] - hills[None, :]) & ~ground
    t_sky = np.clip(yy / horizon[None, :], 0.0, 1.0)
    sky_lo, sky_hi = rng.uniform(0.06, 0.16), rng.uniform(0.14, 0.26)
    sky = sky_lo + sky_hi * t_sky * t_sky
    scene = np.where(hill, 0.34 + rng.uniform(0, 0.06) + 0.04 * fractal(rng, yy / 6.0, xx / 6.0, 2), sky)
    d = np.clip(yy - horizon[None, :], 0.0, None) + 10.0
    t_gnd = np.clip((yy - horizon[None, :]) / np.maximum(ph - horizon[None, :], 1.0), 0.0, 1.0)
    v = 2800.0 / d
    u = (xx - 0.5 * pw) * (290.0 / 45.0) / d
    u, v = u - u.min(), v - v.min()
    fields = np.floor(4.0 * value_noise(rng, v / 6.0, u / 4.0)) / 4.0
    clutter = fractal(rng, v, u, 4) - 0.5
    texture = value_noise(rng, yy / 1.7, xx / 1.7) - 0.5
    gnd = 0.38 + rng.uniform(0, 0.06) + 0.16 * t_gnd + 0.07 * fields + 0.14 * clutter + 0.03 * texture
    if rng.random() < 0.7:
        road_x = rng.uniform(0.2, 0.8) * pw + (yy - hfrac * ph) * rng.uniform(-1.2, 1.2)
        gnd = np.where(np.abs(xx - road_x) < 2.0 + 30.0 * t_gnd, 0.62 + 0.02 * texture, gnd)
    scene = np.where(ground, gnd, scene)
    occ = np.zeros((ph, pw))
    buildings = []
    for _ in range(int(rng.integers(1, 6))):
        bw, bh = int(rng.integers(30, 100)), int(rng.integers(20, 90))
        x0 = int(rng.integers(10, pw - bw - 10))
        base = int(min(horizon[x0:x0 + bw].max() + rng.integers(2, 30), ph - 2))
        y0 = max(base - bh, 0)
        buildings.append((x0, y0, x0 + bw, base))
        scene[y0:base, x0:x0 + bw] = 0.48 + 0.08 * rng.random() + 0.01 * texture[y0:base, x0:x0 + bw]
        scene[y0:y0 + 2, x0:x0 + bw] = 0.42
        occ[y0:base, x0:x0 + bw] = 1.0
        for wy in range(y0 + 5, base - 6, 9):
            for wx in range(x0 + 4, x0 + bw - 5, 8):
                if rng.random() < 0.55:
                    scene[wy:wy + 4, wx:wx + 3] = 0.68 + 0.17 * rng.random()
    for _ in range(int(rng.integers(3, 12))):
        cx = rng.uniform(10, pw - 10)
        base = horizon[int(cx)] + rng.uniform(0, 40)
        y_lo = int(max(base - 60, 0))
        y_hi = int(min(base + 5, ph))
        sl = (slice(y_lo, y_hi), slice(max(int(cx) - 40, 0), min(int(cx) + 40, pw)))
        canopy = np.zeros((y_hi - y_lo, sl[1].stop - sl[1].start))
        sy, sx = yy[sl], xx[sl]
        for _ in range(int(rng.integers(3, 7))):
            r = rng.uniform(5, 16)
            canopy = np.maximum(canopy, bump(sy, sx, base - r * rng.uniform(0.6, 1.6), cx + rng.uniform(-14, 14), r, r * 0.9))
        alpha = np.clip(canopy * 4.0, 0.0, 1.0)
        scene[sl] = scene[sl] * (1 - alpha) + alpha * (0.29 + 0.06 * (texture[sl] + 0.5))
        occ[sl] = np.maximum(occ[sl], alpha)
    return scene, ~ground & ~hill, occ, horizon


def quad_blob(yy, xx, cy, cx, ry, rx):
    """A small UAV: a body blob, plus four arm blobs when it is large enough to resolve."""
    b = bump(yy, xx, cy, cx, ry, rx)
    if min(rx, ry) >= 4.0:
        b = 0.8 * bump(yy, xx, cy, cx, 0.45 * ry, 0.45 * rx)
        for sy in (-1, 1):
            for sx in (-1, 1):
                b = np.maximum(b, bump(yy, xx, cy + sy * 0.6 * ry, cx + sx * 0.6 * rx, 0.4 * ry, 0.4 * rx))
    return b



def wing_blob(yy, xx, cy, cx, ry, rx, heading):
    """A fixed-wing UAV: a fuselage bar along the heading and a wing bar across it, a little ahead
    of the middle (bump's polynomial profile on each bar)."""
    c, s = np.cos(heading), np.sin(heading)
    u = (xx - cx) * c + (yy - cy) * s
    v = -(xx - cx) * s + (yy - cy) * c
    r = max(rx, ry)
    fuselage = bump(v, u, 0.0, 0.0, max(0.22 * r, 0.7), r)
    wing = bump(v, u, 0.0, 0.15 * r, r, max(0.2 * r, 0.7))
    return np.maximum(fuselage, 0.9 * wing)


def target_profile(yy, xx, cy, cx, tg, smear):
    """The target's emission before the optics: its shape, averaged over the positions it passes
    during the exposure (motion smear, the displacement `smear` = (dy, dx) in px)."""
    n = max(int(np.ceil(np.hypot(*smear))) + 1, 1)
    acc = 0.0
    for k in range(n):
        f = k / (n - 1) - 0.5 if n > 1 else 0.0
        y, x = cy + f * smear[0], cx + f * smear[1]
        if tg["shape"] == "wing":
            acc = acc + wing_blob(yy, xx, y, x, tg["ry"], tg["rx"], tg["heading"])
        elif tg["shape"] == "disc":
            acc = acc + bump(yy, xx, y, x, tg["ry"], tg["rx"])
        else:
            acc = acc + quad_blob(yy, xx, y, x, tg["ry"], tg["rx"])
    return acc / n

def make_targets(rng, n_frames, horizon_frame):
    targets = []
    for _ in range(int(rng.choice([1, 1, 2, 2, 3]))):
        kind = str(rng.choice(["warm", "warm", "faint", "cold"]))
        r = float(rng.uniform(1.0, 10.0) ** 1.0) if rng.random() < 0.5 else float(rng.uniform(1.0, 4.5))
        aspect = rng.uniform(0.7, 1.3)
        rx, ry = max(r * aspect, 1.0), max(r / aspect, 1.0)
        rx, ry = min(rx, 10.0), min(ry, 10.0)
        amp = {"warm": rng.uniform(0.18, 0.5), "faint": rng.uniform(0.05, 0.09), "cold": -rng.uniform(0.14, 0.3)}[kind]
        fast = rng.random() < 0.2
        speed = rng.uniform(6.0, 11.0) if fast else rng.uniform(0.5, 4.0)
        ang = rng.uniform(0, 2 * np.pi)
        if kind == "cold":  # cold-on-warm: over the (warmer) ground
            cy0 = rng.uniform(min(horizon_frame + 30, H - 40), H - 20)
        elif rng.random() < 0.2:  # a flying target seen against the ground clutter
            cy0 = rng.uniform(min(horizon_frame + 10, H - 40), H - 20)
        else:
            cy0 = rng.uniform(20, min(horizon_frame + 20, H - 20))
        cx0 = rng.uniform(20, W - 20)
        if rng.random() < 0.25:  # enters or leaves the view during the sequence
            cx0 = float(rng.choice([-5.0, W + 5.0])) + rng.uniform(-20, 20)
            ang = 0.0 if cx0 < 0 else np.pi
            ang += rng.uniform(-0.4, 0.4)
        turn = rng.uniform(-0.05, 0.05)
        path = []
        cx, cy = cx0, cy0
        for t in range(n_frames):
            path.append((cx, cy))
            cx += speed * np.cos(ang + turn * t)
            cy += 0.5 * speed * np.sin(ang + turn * t)
            cy = float(np.clip(cy, 8, H - 8))
        targets.append(dict(kind=kind, rx=rx, ry=ry, amp=amp, speed=speed, path=path))
    return targets



def optical_target(scene, occ_f, horizon_frame, tg, k, t, psf, distract):
    """Adds target `tg` at frame t to `scene` through the optics; returns its annotation or None.

    The emission (shape, motion smear) is occluded where it passes behind trees and buildings, then
    blurred by the PSF (occlusion happens in the scene, the blur in the lens). Box (spec section 9):
    the pixels where this rendered contribution is >= 10% of the peak of the unoccluded one."""
    from scipy.ndimage import gaussian_filter

    path = tg["path"]
    cx, cy = path[t]
    nx, ny = path[t + 1] if t + 1 < len(path) else (2 * cx - path[t - 1][0], 2 * cy - path[t - 1][1])
    smear = (tg["exposure"] * (ny - cy), tg["exposure"] * (nx - cx))
    m = int(np.ceil(max(tg["rx"], tg["ry"]) + 3.0 * psf + 0.5 * np.hypot(*smear))) + 2
    x0, y0 = int(np.floor(cx)) - m, int(np.floor(cy)) - m
    n = 2 * m + 1
    yy, xx = np.mgrid[y0:y0 + n, x0:x0 + n].astype(np.float64)
    sharp = target_profile(yy, xx, cy, cx, tg, smear)
    fy0, fy1, fx0, fx1 = max(y0, 0), min(y0 + n, H), max(x0, 0), min(x0 + n, W)
    if fy0 >= fy1 or fx0 >= fx1:
        return None
    inside = (slice(fy0 - y0, fy1 - y0), slice(fx0 - x0, fx1 - x0))
    behind = np.zeros((n, n))
    if tg["kind"] == "cold" or cy > horizon_frame - 40:
        behind[inside] = occ_f[fy0:fy1, fx0:fx1]
    full = gaussian_filter(sharp, psf, mode="constant")
    vis = gaussian_filter(sharp * (1.0 - behind), psf, mode="constant")
    scene[fy0:fy1, fx0:fx1] += tg["amp"] * vis[inside]
    peak = float(full.max())
    if peak <= 0.0:
        return None
    mask = vis[inside] >= 0.1 * peak
    if not mask.any():
        return None
    ys, xs = np.nonzero(mask)
    box = [fx0 + int(xs.min()), fy0 + int(ys.min()), fx0 + int(xs.max()) + 1, fy0 + int(ys.max()) + 1]
    tags = []
    total = max(float(full.sum()), 1e-9)
    in_view = float(full[inside].sum())
    if in_view / total < 0.98:
        tags.append("out_of_view")
    if 1.0 - float(vis[inside].sum()) / max(in_view, 1e-9) >= 0.2:
        tags.append("occlusion")
    if tg["speed"] >= 6.0:
        tags.append("fast_motion")
    if any((dx - cx) ** 2 + (dy - cy) ** 2 < 48 ** 2 for dx, dy in distract):
        tags.append("distractor")
    hidden = 1.0 - float(vis.sum()) / total
    return dict(box=box, kind=tg["kind"], target=k, tags=tags, hidden=round(hidden, 3), shape=tg["shape"])

def render_sequence(rng, n_frames, bits, absent_frames, optics=None):
    ph, pw = H + 2 * MARGIN, W + 2 * MARGIN
    bg, skymask, occ, horizon = make_background(rng, ph, pw)
    # drifting clouds: a wider layer, cropped at an offset growing with time
    cv = rng.uniform(-1.5, 1.5)
    cw = pw + int(abs(cv) * n_frames) + 4
    yy, xx = np.mgrid[0:ph, 0:cw].astype(np.float64)
    # cloud cover from overcast (low threshold: the fractal is above it almost everywhere) to clear
    cover = rng.uniform(0.1, 0.9)
    clouds = smoothstep(cover, cover + 0.3, fractal(rng, yy / 28.0, (xx + 0.6 * yy) / 110.0, 4))
    cloud_amp = rng.uniform(0.03, 0.22)
    # camera: smooth pan + jitter
    pan = rng.uniform(-1.2, 1.2, size=2)
    jit = rng.uniform(0, 1.2)
    # fixed-pattern noise, gain, offset
    fpn = rng.uniform(0.3, 2.0)  # fixed-pattern level, from a well-calibrated to a poorly calibrated core
    cols = fpn * 0.008 * rng.standard_normal(W)
    bad = rng.choice(W, size=5, replace=False)
    cols[bad] += rng.choice([-0.025, 0.025], size=5)
    rows = fpn * 0.002 * rng.standard_normal(H)
    colgain = 1.0 + fpn * 0.01 * rng.standard_normal(W)
    gain, offset = rng.uniform(0.85, 1.1), rng.uniform(-0.05, 0.08)
    tnoise = rng.uniform(0.003, 0.02)
    black_hot = rng.random() < 0.25  # display polarity: black-hot inverts the scene (targets and all)
    oy0 = MARGIN + int(rng.integers(-8, 9))
    horizon_frame = float(np.mean(horizon)) - oy0
    targets = make_targets(rng, n_frames, horizon_frame)
    psf = None
    if optics is not None:
        # --optics: a Gaussian PSF over the whole scene and the targets, target shapes (quadcopter,
        # fixed-wing, plain disc) and motion smear, drawn from a stream of their own, so the frames
        # without --optics stay what they were
        from scipy.ndimage import gaussian_filter

        psf = optics.uniform(0.4, 1.3)
        for tg in targets:
            tg["shape"] = str(optics.choice(["quad", "quad", "wing", "disc"]))
            tg["heading"] = optics.uniform(0, np.pi)
            tg["exposure"] = optics.uniform(0.3, 0.7)
    # distractors: birds in the sky (frame coordinates, moving) and hot spots (panorama, static)
    birds = []
    for _ in range(int(rng.integers(0, 5))):
        birds.append(dict(cx=rng.uniform(0, W), cy=rng.uniform(10, max(horizon_frame - 20, 30)), vx=rng.uniform(-3, 3),
                          vy=rng.uniform(-1, 1), r=rng.uniform(1.0, 3.0), amp=rng.uniform(0.08, 0.3), ph=rng.uniform(0, 6)))
    spots = []
    for _ in range(int(rng.integers(0, 4))):
        spots.append(dict(cx=rng.uniform(0, pw), cy=rng.uniform(min(np.max(horizon) + 10, ph - 10), ph - 5),
                          r=rng.uniform(1.5, 4.0), amp=rng.uniform(0.15, 0.35)))
    fy, fx = np.mgrid[0:H, 0:W].astype(np.float64)
    frames = []
    for t in range(n_frames):
        ox = int(round(MARGIN + pan[0] * t + jit * rng.uniform(-1, 1)))
        oy = int(round(oy0 + pan[1] * 0.5 * t + jit * rng.uniform(-1, 1)))
        ox = int(np.clip(ox, 0, pw - W))
        oy = int(np.clip(oy, 0, ph - H))
        crop = (slice(oy, oy + H), slice(ox, ox + W))
        coff = int(round(abs(cv) * t)) if cv > 0 else int(round(abs(cv) * (n_frames - t)))
        cl = clouds[oy:oy + H, ox + coff:ox + coff + W]
        scene = bg[crop] + cloud_amp * cl * skymask[crop]
        occ_f = occ[crop]
        distract = []
        for s in spots:
            cx, cy = s["cx"] - ox, s["cy"] - oy
            if -10 < cx < W + 10 and -10 < cy < H + 10:
                scene = scene + s["amp"] * bump(fy, fx, cy, cx, s["r"], s["r"])
                distract.append((cx, cy))
        for b in birds:
            cx, cy = b["cx"] + b["vx"] * t, b["cy"] + b["vy"] * t
            flap = 0.6 + 0.4 * abs(np.sin(b["ph"] + 1.3 * t))
            if -10 < cx < W + 10 and -10 < cy < H + 10:
                scene = scene + b["amp"] * flap * bump(fy, fx, cy, cx, b["r"] * 0.6, b["r"] * 1.6)
                distract.append((cx, cy))
        anns = []
        if psf is not None:
            scene = gaussian_filter(scene, psf, mode="nearest")
        if t not in absent_frames and psf is not None:
            for k, tg in enumerate(targets):
                ann = optical_target(scene, occ_f, horizon_frame, tg, k, t, psf, distract)
                if ann is not None:
                    anns.append(ann)
        elif t not in absent_frames:
            for k, tg in enumerate(targets):
                cx, cy = tg["path"][t]
                rx, ry = tg["rx"], tg["ry"]
                x0, x1 = int(np.floor(cx - rx)) - 1, int(np.ceil(cx + rx)) + 2
                y0, y1 = int(np.floor(cy - ry)) - 1, int(np.ceil(cy + ry)) + 2
                cx0, cx1, cy0, cy1 = max(x0, 0), min(x1, W), max(y0, 0), min(y1, H)
                if cx0 >= cx1 or cy0 >= cy1:
                    continue
                sl = (slice(cy0, cy1), slice(cx0, cx1))
                b = quad_blob(fy[sl], fx[sl], cy, cx, ry, rx)
                full = quad_blob(np.mgrid[y0:y1, x0:x1][0].astype(float), np.mgrid[y0:y1, x0:x1][1].astype(float), cy, cx, ry, rx)
                # a flying target passes in front of the sky but behind trees/buildings when low
                behind = occ_f[sl] if (tg["kind"] == "cold" or cy > horizon_frame - 40) else np.zeros_like(b)
                vis = b * (1.0 - behind)
                scene[sl] = scene[sl] + tg["amp"] * vis
                # Box (spec section 9): the pixels whose contribution (this generator has no optics blur; before
                # noise) is >= 10% of the target's peak contribution, the peak of its unoccluded, unclipped profile
                # on the pixel grid; a pixel partly behind an occluder counts with its visible contribution.
                peak = float(full.max())
                if peak <= 0.0:
                    continue
                m = vis >= 0.1 * peak
                if m.sum() == 0:
                    continue
                ys, xs = np.nonzero(m)
                box = [cx0 + int(xs.min()), cy0 + int(ys.min()), cx0 + int(xs.max()) + 1, cy0 + int(ys.max()) + 1]
                tags = []
                hidden = 1.0 - float(vis.sum()) / max(float(full.sum()), 1e-9)
                in_frame = float(b.sum()) / max(float(full.sum()), 1e-9)
                if in_frame < 0.98:
                    tags.append("out_of_view")
                if 1.0 - float(vis.sum()) / max(float(b.sum()), 1e-9) >= 0.2:
                    tags.append("occlusion")
                if tg["speed"] >= 6.0:
                    tags.append("fast_motion")
                if any((dx - cx) ** 2 + (dy - cy) ** 2 < 48 ** 2 for dx, dy in distract):
                    tags.append("distractor")
                anns.append(dict(box=box, kind=tg["kind"], target=k, tags=tags, hidden=round(hidden, 3)))
        noisy = (scene * colgain[None, :] + cols[None, :] + rows[:, None]) * gain + offset
        noisy = noisy + tnoise * rng.standard_normal((H, W))
        noisy = np.clip(noisy, 0.0, 1.0)
        if black_hot:
            noisy = 1.0 - noisy
        if bits == 8:
            pix = np.round(noisy * 255.0).astype(np.uint8)
        else:
            pix = np.round(COUNTS_LO + noisy * (COUNTS_HI - COUNTS_LO)).astype(np.uint16)
        frames.append((pix, anns))
    return frames, black_hot


def generate(out, seed, n_train, n_test, n_frames, optics=False):
    for split, nseq in (("train", n_train), ("test", n_test)):
        d = os.path.join(out, split)
        os.makedirs(d, exist_ok=True)
        coco = dict(info=dict(description="Gaze-DETR synthetic thermal-IR UAV sequences", generator=
                              "golden-tests/reference/train/gen_sequences.py", seed=seed, split=split,
                              u16_counts=[COUNTS_LO, COUNTS_HI]),
                    images=[], annotations=[], categories=[dict(id=1, name="uav", supercategory="uav")])
        aid = 1
        for s in range(nseq):
            rng = np.random.default_rng([seed, SPLIT_ID[split], s])
            bits = 8 if s % 2 == 0 else 16
            absent = set()
            if rng.random() < 0.6:
                absent.add(int(rng.integers(0, n_frames)))
            orng = np.random.default_rng([seed, SPLIT_ID[split], s, 1]) if optics else None
            frames, black_hot = render_sequence(rng, n_frames, bits, absent, orng)
            for t, (pix, anns) in enumerate(frames):
                name = f"{split}_s{s:02d}_f{t:02d}_{bits}bit.png"
                Image.fromarray(pix).save(os.path.join(d, name), format="PNG")
                iid = len(coco["images"]) + 1
                im = dict(id=iid, file_name=name, width=W, height=H, seq=s, frame=t, bit_depth=bits,
                          polarity="black_hot" if black_hot else "white_hot")
                if not anns:
                    im["attributes"] = ["target_absent"]
                coco["images"].append(im)
                for a in anns:
                    x0, y0, x1, y1 = a["box"]
                    coco["annotations"].append(dict(id=aid, image_id=iid, category_id=1, bbox=[x0, y0, x1 - x0, y1 - y0],
                                                    area=(x1 - x0) * (y1 - y0), iscrowd=0, attributes=a["tags"],
                                                    kind=a["kind"], track_id=s * 10 + a["target"],
                                                    **({"shape": a["shape"]} if "shape" in a else {})))
                    aid += 1
        with open(os.path.join(out, f"{split}.json"), "w") as f:
            json.dump(coco, f)
        n_abs = sum(1 for im in coco["images"] if im.get("attributes"))
        areas = np.array([a["area"] for a in coco["annotations"]])
        tags = {}
        for a in coco["annotations"]:
            for tg in a["attributes"]:
                tags[tg] = tags.get(tg, 0) + 1
        print(f"{split}: {len(coco['images'])} images, {len(coco['annotations'])} boxes, {n_abs} target-absent, "
              f"area bins <100/100-400/>400: {(areas < 100).sum()}/{((areas >= 100) & (areas <= 400)).sum()}/{(areas > 400).sum()}, tags {tags}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--train-seqs", type=int, default=60)
    ap.add_argument("--test-seqs", type=int, default=8)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--optics", action="store_true",
                    help="Gaussian PSF (0.4-1.3 px) over scene and targets, target shapes (quadcopter, fixed-wing, "
                         "disc) and motion smear; without it the frames are those the shipped model was trained on")
    a = ap.parse_args()
    generate(a.out, a.seed, a.train_seqs, a.test_seqs, a.frames, a.optics)


if __name__ == "__main__":
    main()
