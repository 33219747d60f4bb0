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
(--variety, domain randomisation, implies --optics and replaces the renderer with one that draws everything from
a stream of its own, [seed, split, sequence, 2]; without it the output is unchanged; see below)
(the first demo model, issue 9, was trained on --seed 20261214 --train-seqs 30 --test-seqs 6 of the
previous version, without polarity, cover, noise-level and ground-target variety)
Writes DIR/{train,test}/*.png and DIR/{train,test}.json.

--variety draws, per sequence unless said otherwise (scene units: 0..1 "temperature", as above):
  * scene: horizon at 0.2-0.85 of the panorama height (15% sky-dominant 0.88-1.25, 15% looking down -0.05-0.2),
    waviness 3-24 px, camera roll 0 or +-12 deg (half the sequences); ground: fields, forest, urban rooftops (hot
    vents), sea or coast (flat horizon); overlays: road (50%), buildings (50%, occluding or not), skyline trees (60%),
    a tree line close to the camera (25%, top at 0.45-0.95 of the height), pylons with catenary power lines (25%),
    lamp posts with hot heads (20%), a contrail (20%); day / dusk / night (dusk and night shrink the scene contrast
    to 0.35-0.7 / 0.15-0.45); clouds: clear, sunlit cumulus with warm rims, overcast, cirrus; drifting;
  * optics (the "psf" image field): Gaussian (sigma 0.4-1.6 px), Airy (first dark ring 0.8-2.4 px), defocus disc
    (radius 0.8-2.8 px + Gaussian 0.25-0.6) or astigmatic Gaussian (sigma 0.4-1.0 x 1.4-2.6, rotated), each
    integrated over the pixel; in 30% of the sequences 10-50% of the frames get a camera-shake line blur of
    1.5-6 px, the same kernel for scene and targets;
  * sensor ("noise" image field = temporal noise std, log-uniform 0.0025-0.03 of the scene scale): column offsets
    0.1-1.5x that std (log-uniform) plus 1-7 bad columns (half the sequences, 2-8x), row offsets 0-1x, column gain
    0-1.5x, a low-frequency non-uniformity of 0-0.05 drifting over the sequence with 0-5 NUC residual blotches,
    vignetting (gain 0-30% at the corners and an additive housing term -0.06..0.1), 0-60 dead or stuck pixels,
    an unsharp mask (35%, amount 0.3-1.5, sigma 0.8-2.5: halos; the "sharpen" field), black-hot 25%;
  * output: 16-bit counts through a random window ("counts" field) [lo, hi], lo 20000-25000, hi - lo >= 4000,
    hi <= 34000 (every count inside 20000..34000); 8-bit through an AGC ("agc" field): percentile linear stretch
    (p_lo 0-2%, p_hi 99.5-100%, or 96-99.5% in 30% of them: hot objects clip) or plateau histogram equalisation
    (4096 bins, plateau 0.5-20x the mean occupied bin, mixed with 0-50% linear), smoothed over frames (rate 0.3-1);
  * targets (1-3): multirotor (body, 2-6 hot motors on arms, rotor plane foreshortened 0.25-0.8), fixed-wing
    (fuselage, wings, tail, hot tractor or pusher engine, heading along its track), helicopter (body, boom, hot
    exhaust, faint rotor disc), VTOL (fixed-wing + 4 hot lift motors on booms), plain blob ("shape" per
    annotation); half-size 1-10 px log-uniform; sub-pixel rendered (3x3) with motion smear; contrast = peak of
    the blurred contribution / temporal noise std ("contrast" per annotation, as rendered): warm 6-40 (log-uniform),
    faint 2-4, cold -4..-25 placed on the warm part of the background (clouds, ground, buildings), slow, and no
    colder than the coldest 1% of the scene (left out, unlabelled and unrendered, where that leaves less than 2);
    placed in the sky, near the horizon / tree line / rooftops ("clutter"), over the ground, hugging a frame
    border, or entering the view; hovering (30% of the rotorcraft and blobs) with a 0-0.6 px wobble, fast (6-12 px/frame) 20%;
  * distractors, never labelled: single birds and flocks of 5-25 (flapping), insects near the lens (15%: 8-40 px
    blurred discs crossing the frame in 4 frames), hot spots on the ground, vehicles (hot body + engine).
  Boxes and attributes follow the rule above (the blurred contribution before the sensor model, >= 10% of the
  peak of the unoccluded one); the sensor artefacts, sharpening and AGC come after it.
"""
import argparse
import json
import multiprocessing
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



def box_record(vis, full, inside, fx0, fy0, peak, tg, k, cx, cy, distract):
    """A rendered target's annotation (spec section 9): the box of the pixels whose visible contribution
    `vis` is >= 10 % of the unoccluded peak `peak`, in frame pixel edges (the window starts at fx0, fy0;
    `inside` is its part within the frame), and the tags from the unoccluded contribution `full`.
    None when no pixel qualifies."""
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
    return box_record(vis, full, inside, fx0, fy0, peak, tg, k, cx, cy, distract)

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



# ---------------------------------------------------------------------------------------------------------------
# --variety: domain randomisation (a random stream of its own, [seed, split, sequence, 2]; without the flag nothing
# above reads it, so those frames stay what they were). Scene values are in the same "temperature" units 0..1.


def _lu(v, lo, hi):
    """Log-uniform draw in [lo, hi]."""
    return float(np.exp(v.uniform(np.log(lo), np.log(hi))))


def _seg_dist(yy, xx, ay, ax, by, bx):
    """Distance of the points (yy, xx) from the segment A-B."""
    dy, dx = by - ay, bx - ax
    t = np.clip(((yy - ay) * dy + (xx - ax) * dx) / max(dy * dy + dx * dx, 1e-9), 0.0, 1.0)
    return np.hypot(yy - ay - t * dy, xx - ax - t * dx)


def _bar(yy, xx, ay, ax, by, bx, half):
    d = _seg_dist(yy, xx, ay, ax, by, bx) / max(half, 0.3)
    return np.clip(1.0 - d * d, 0.0, None) ** 2


def variety_psf(v):
    """Per-sequence optics PSF (pixel-integrated, sum 1): Gaussian, Airy (diffraction of a circular aperture,
    first dark ring at r0 = 1.22 lambda F# / pitch, about 1-2.5 px for LWIR f/1-f/1.4 at 12-17 um pitch),
    defocus disc, or astigmatic (elongated, rotated) Gaussian."""
    from scipy.special import j1

    fam = str(v.choice(["gauss", "airy", "defocus", "astig"], p=[0.35, 0.25, 0.2, 0.2]))
    ss = 5
    if fam == "gauss":
        s = v.uniform(0.4, 1.6)
        par, R = dict(sigma=round(s, 3)), int(np.ceil(3.5 * s)) + 1
    elif fam == "airy":
        r0 = v.uniform(0.8, 2.4)
        par, R = dict(r0=round(r0, 3)), int(np.ceil(3.2 * r0)) + 1
    elif fam == "defocus":
        rd, s = v.uniform(0.8, 2.8), v.uniform(0.25, 0.6)
        par, R = dict(radius=round(rd, 3), sigma=round(s, 3)), int(np.ceil(rd + 3 * s)) + 1
    else:
        sx = v.uniform(0.4, 1.0)
        sy, ang = sx * v.uniform(1.4, 2.6), v.uniform(0, np.pi)
        par, R = dict(sigma_minor=round(sx, 3), sigma_major=round(sy, 3), angle=round(ang, 3)), int(np.ceil(3.5 * sy)) + 1
    g = (np.arange((2 * R + 1) * ss) + 0.5) / ss - (R + 0.5)
    yy, xx = np.meshgrid(g, g, indexing="ij")
    rr = np.hypot(yy, xx)
    if fam == "gauss":
        k = np.exp(-0.5 * (rr / par["sigma"]) ** 2)
    elif fam == "airy":
        z = 3.8317 * rr / par["r0"] + 1e-9
        k = (2.0 * j1(z) / z) ** 2 * (rr <= 3.2 * par["r0"])
    elif fam == "defocus":
        from scipy.ndimage import gaussian_filter

        k = gaussian_filter((rr <= par["radius"]).astype(np.float64), par["sigma"] * ss, mode="constant")
    else:
        c, s_ = np.cos(par["angle"]), np.sin(par["angle"])
        u, w = xx * c + yy * s_, -xx * s_ + yy * c
        k = np.exp(-0.5 * ((u / par["sigma_major"]) ** 2 + (w / par["sigma_minor"]) ** 2))
    k = k.reshape(2 * R + 1, ss, 2 * R + 1, ss).sum(axis=(1, 3))
    return fam, par, k / k.sum()


def jitter_kernel(psf, length, ang):
    """The PSF smeared along a line of `length` px at angle `ang` (camera shake during the exposure)."""
    from scipy.signal import convolve2d

    R = int(np.ceil(length / 2)) + 1
    line = np.zeros((2 * R + 1, 2 * R + 1))
    for f in np.linspace(-0.5, 0.5, max(int(4 * length), 2)):
        y, x = R + f * length * np.sin(ang), R + f * length * np.cos(ang)
        y0, x0 = int(np.floor(y)), int(np.floor(x))
        ty, tx = y - y0, x - x0
        line[y0, x0] += (1 - ty) * (1 - tx)
        line[y0 + 1, x0] += ty * (1 - tx)
        line[y0, x0 + 1] += (1 - ty) * tx
        line[y0 + 1, x0 + 1] += ty * tx
    k = convolve2d(psf, line)
    return k / k.sum()


def blur_frame(img, k):
    """The scene through the kernel (edge-extended borders)."""
    from scipy.signal import fftconvolve

    r = k.shape[0] // 2
    p = np.pad(img, r, mode="edge")
    return fftconvolve(p, k, mode="valid")


def variety_background(v, ph, pw):
    """Panorama for --variety: scene (without clouds), sky mask, occluder alpha, warm-background map, meta."""
    yy, xx = np.mgrid[0:ph, 0:pw].astype(np.float64)
    hx = np.arange(pw, dtype=np.float64)
    r = v.random()
    hfrac = v.uniform(0.2, 0.85) if r < 0.7 else (v.uniform(0.88, 1.25) if r < 0.85 else v.uniform(-0.05, 0.2))
    ground_type = str(v.choice(["fields", "fields", "forest", "urban", "sea", "coast"]))
    flat = ground_type in ("sea", "coast")
    wav = 1.5 if flat else v.uniform(3, 24)
    horizon = hfrac * ph + wav * (fractal(v, np.zeros(pw), hx / v.uniform(40, 140), 3) - 0.5)
    hills = np.zeros(pw) if flat else v.uniform(0, 30) * fractal(v, np.zeros(pw) + 3.0, hx / v.uniform(30, 90), 3)
    ground = yy >= horizon[None, :]
    hill = (yy >= horizon[None, :] - hills[None, :]) & ~ground
    t_sky = np.clip(yy / np.maximum(horizon[None, :], 1.0), 0.0, 1.0)
    zen = v.uniform(0.02, 0.16)
    sky = zen + v.uniform(0.04, 0.28) * t_sky ** v.uniform(1.0, 4.0)
    texture = value_noise(v, yy / 1.7, xx / 1.7) - 0.5
    scene = np.where(hill, v.uniform(0.25, 0.45) + 0.05 * fractal(v, yy / 6.0, xx / 6.0, 2), sky)
    d = np.clip(yy - horizon[None, :], 0.0, None) + 10.0
    t_gnd = np.clip((yy - horizon[None, :]) / np.maximum(ph - horizon[None, :], 1.0), 0.0, 1.0)
    pv = 2800.0 / d
    pu = (xx - 0.5 * pw) * (290.0 / 45.0) / d
    pu, pv = pu - pu.min(), pv - pv.min()
    feats = [ground_type]
    g0 = v.uniform(0.3, 0.55)
    if ground_type == "fields":
        fields = np.floor(v.integers(2, 6) * value_noise(v, pv / v.uniform(3, 9), pu / v.uniform(2, 6))) / 4.0
        gnd = g0 + v.uniform(0.05, 0.2) * t_gnd + v.uniform(0.03, 0.12) * fields
        gnd = gnd + v.uniform(0.05, 0.2) * (fractal(v, pv, pu, 4) - 0.5) + 0.03 * texture
    elif ground_type == "forest":
        gnd = g0 - 0.08 + 0.06 * t_gnd + 0.12 * (fractal(v, pv * 2.5, pu * 2.5, 4) - 0.5) + 0.05 * texture
    elif ground_type == "urban":
        gnd = g0 + 0.05 * t_gnd + 0.06 * (fractal(v, pv, pu, 3) - 0.5) + 0.02 * texture
        # rooftops seen from above the skyline: blocks of differing temperature (sun-heated tar, metal, vents)
        for _ in range(int(v.integers(20, 70))):
            cy = v.uniform(0, ph)
            if not (cy > horizon.min()):
                continue
            sc = 0.3 + 1.4 * float(np.clip((cy - horizon.mean()) / max(ph - horizon.mean(), 1.0), 0, 1))
            bh, bw = int(v.uniform(6, 30) * sc) + 2, int(v.uniform(10, 50) * sc) + 2
            y0, x0 = int(cy), int(v.uniform(0, pw - bw))
            gnd[y0:y0 + bh, x0:x0 + bw] = v.uniform(0.3, 0.75) + 0.02 * texture[y0:y0 + bh, x0:x0 + bw]
            if v.random() < 0.4:  # a hot vent / AC unit on the roof
                hy, hxx = y0 + int(v.integers(0, bh)), x0 + int(v.integers(0, bw))
                gnd[hy:hy + 2, hxx:hxx + 3] = v.uniform(0.7, 0.95)
    else:
        # sea: cool, smooth, wave streaks compressed by perspective; coast: land beyond a shore line
        sea = g0 - 0.12 + 0.05 * t_gnd + 0.04 * (fractal(v, pv * 3.0, pu / 3.0, 3) - 0.5)
        sea = sea + 0.015 * (value_noise(v, yy / 1.2, xx / 9.0) - 0.5)
        gnd = sea
        if ground_type == "coast":
            land = g0 + 0.05 + 0.1 * (fractal(v, pv, pu, 4) - 0.5)
            shore = v.uniform(0.2, 0.8) * pw + (yy - horizon.mean()) * v.uniform(-2.0, 2.0)
            shore = shore + v.uniform(10, 80) * (fractal(v, yy / 40.0, np.zeros_like(yy) + 5.0, 3) - 0.5)
            side = 1.0 if v.random() < 0.5 else -1.0
            gnd = np.where(side * (xx - shore) > 0, land, sea)
    scene = np.where(ground, gnd, scene)
    occ = np.zeros((ph, pw))
    fg = np.zeros((ph, pw))  # whatever stands in front of the sky (clouds are drawn only where it is 0)
    if not flat and v.random() < 0.5:
        feats.append("road")
        road_x = v.uniform(0.2, 0.8) * pw + (yy - horizon.mean()) * v.uniform(-1.2, 1.2)
        scene = np.where(ground & (np.abs(xx - road_x) < 2.0 + 30.0 * t_gnd), v.uniform(0.5, 0.7) + 0.02 * texture, scene)
    if not flat and v.random() < 0.5:
        feats.append("buildings")
        as_occ = v.random() < 0.5
        for _ in range(int(v.integers(1, 7))):
            bw, bh = int(v.integers(20, 110)), int(v.integers(15, 120))
            x0 = int(v.integers(0, pw - bw))
            base = int(min(horizon[x0:x0 + bw].max() + v.integers(2, 40), ph - 2))
            y0 = max(base - bh, 0)
            scene[y0:base, x0:x0 + bw] = v.uniform(0.38, 0.62) + 0.01 * texture[y0:base, x0:x0 + bw]
            fg[y0:base, x0:x0 + bw] = 1.0
            if as_occ:
                occ[y0:base, x0:x0 + bw] = 1.0
            for wy in range(y0 + 5, base - 6, int(v.integers(7, 12))):
                for wx in range(x0 + 4, x0 + bw - 5, 8):
                    if v.random() < 0.4:
                        scene[wy:wy + 4, wx:wx + 3] = v.uniform(0.6, 0.9)
    if not flat and v.random() < 0.6:
        for _ in range(int(v.integers(2, 12))):  # trees on the skyline
            cx = v.uniform(10, pw - 10)
            base = horizon[int(cx)] + v.uniform(0, 40)
            sl = (slice(int(max(base - 70, 0)), int(min(base + 5, ph))), slice(max(int(cx) - 45, 0), min(int(cx) + 45, pw)))
            if sl[0].stop <= sl[0].start:
                continue
            canopy = np.zeros((sl[0].stop - sl[0].start, sl[1].stop - sl[1].start))
            for _ in range(int(v.integers(3, 8))):
                rr = v.uniform(5, 18)
                canopy = np.maximum(canopy, bump(yy[sl], xx[sl], base - rr * v.uniform(0.6, 1.7), cx + v.uniform(-16, 16), rr, rr * 0.9))
            a = np.clip(canopy * 4.0, 0.0, 1.0)
            scene[sl] = scene[sl] * (1 - a) + a * (v.uniform(0.24, 0.42) + 0.06 * (texture[sl] + 0.5))
            occ[sl] = np.maximum(occ[sl], a)
    if v.random() < 0.25:
        # a tree line close to the camera: a dense canopy edge across the frame, textured, occluding
        feats.append("treeline")
        top = v.uniform(0.45, 0.95) * ph + v.uniform(8, 40) * (fractal(v, np.zeros(pw) + 7.0, hx / v.uniform(8, 25), 4) - 0.5)
        a = np.clip((yy - top[None, :]) / 1.5, 0.0, 1.0)
        leaf = v.uniform(0.22, 0.45) + 0.1 * (fractal(v, yy / 3.0, xx / 3.0, 3) - 0.5) + 0.03 * texture
        scene = scene * (1 - a) + a * leaf
        occ = np.maximum(occ, a)
    if v.random() < 0.25:
        # pylons (lattice towers) with power lines hanging between them (catenary sag), thin and warmer than the sky
        feats.append("powerline")
        n_p = int(v.integers(1, 4))
        xs = np.sort(v.uniform(0.05, 0.95, size=n_p)) * pw
        bases = [min(float(horizon[int(x)]) + v.uniform(5, 60), ph - 1) for x in xs]
        heights = [v.uniform(60, 260) for _ in xs]
        tower_t = v.uniform(0.25, 0.45)
        for x, b, h in zip(xs, bases, heights):
            wdt = h * v.uniform(0.08, 0.16)
            sl = (slice(int(max(b - h, 0)), int(b) + 1), slice(int(max(x - wdt - 2, 0)), int(min(x + wdt + 3, pw))))
            sy, sx = yy[sl], xx[sl]
            frac = np.clip((b - sy) / h, 0, 1)
            half = wdt * (1.0 - 0.75 * frac)
            m = (np.abs(np.abs(sx - x) - half) < 0.8) & (sy >= b - h)
            brace = (np.abs(np.mod((b - sy) + (sx - x) * 1.5, h / 6.0)) < 0.9) & (np.abs(sx - x) < half)
            m = (m | brace).astype(np.float64)
            scene[sl] = scene[sl] * (1 - m) + m * tower_t
            occ[sl] = np.maximum(occ[sl], m)
        wire_t = v.uniform(0.2, 0.45)
        tops = [(x, b - h) for x, b, h in zip(xs, bases, heights)]
        ends = [(-20.0, tops[0][1] + v.uniform(-30, 30))] + tops + [(pw + 20.0, tops[-1][1] + v.uniform(-30, 30))]
        for k in range(int(v.integers(1, 4))):
            dy = 6.0 * k
            for (xa, ya), (xb, yb) in zip(ends[:-1], ends[1:]):
                sag = v.uniform(5, 35)
                xw = np.arange(int(max(xa, 0)), int(min(xb, pw - 1)) + 1)
                if len(xw) == 0:
                    continue
                f = (xw - xa) / max(xb - xa, 1.0)
                yw = ya + dy + (yb - ya) * f + sag * 4 * f * (1 - f)
                yi = np.floor(yw).astype(int)
                ty = yw - yi
                ok = (yi >= 0) & (yi < ph - 1)
                scene[yi[ok], xw[ok]] += (wire_t - scene[yi[ok], xw[ok]]) * (1 - ty[ok]) * 0.8
                scene[yi[ok] + 1, xw[ok]] += (wire_t - scene[yi[ok] + 1, xw[ok]]) * ty[ok] * 0.8
    if v.random() < 0.2:
        # lamp posts: thin poles from the ground, a hot lamp head
        feats.append("lamps")
        for _ in range(int(v.integers(1, 6))):
            x = v.uniform(5, pw - 5)
            b = min(float(horizon[int(x)]) + v.uniform(20, 200), ph - 1)
            h = v.uniform(30, 160)
            x0 = int(x)
            y0 = int(max(b - h, 0))
            scene[y0:int(b), x0:x0 + 2] = v.uniform(0.3, 0.5)
            occ[y0:int(b), x0:x0 + 2] = 1.0
            if y0 > 3:
                sl = (slice(y0 - 3, y0 + 3), slice(max(x0 - 4, 0), x0 + 6))
                scene[sl] = np.maximum(scene[sl], v.uniform(0.5, 0.95) * bump(yy[sl], xx[sl], y0 - 0.5, x0 + 0.5, 2.5, 3.5))
    if v.random() < 0.2:
        # a contrail: a thin, straight, slightly warm streak across the sky
        feats.append("contrail")
        ang, c0 = v.uniform(-0.6, 0.6), v.uniform(0.05, 0.6) * ph
        dist = np.abs((yy - c0) - np.tan(ang) * (xx - 0.5 * pw)) * np.cos(ang)
        wd = v.uniform(0.8, 4.0)
        scene = scene + (~ground & ~hill) * (1 - np.maximum(fg, occ)) * v.uniform(0.02, 0.1) * np.exp(-0.5 * (dist / wd) ** 2) * smoothstep(0.2, 0.6, value_noise(v, yy / 50.0, xx / 50.0))
    fg = np.maximum(fg, occ)
    tod = str(v.choice(["day", "day", "day", "dusk", "night"]))
    if tod != "day":
        # dusk / night: the scene's temperature differences shrink (no solar load)
        c = v.uniform(0.35, 0.7) if tod == "dusk" else v.uniform(0.15, 0.45)
        m = float(np.mean(scene))
        scene = m + c * (scene - m)
    feats.append(tod)
    return scene, ~ground & ~hill & (fg < 0.5), occ, horizon, feats, tod


def variety_clouds(v, ph, cw, tod):
    """Cloud layer (wider than the panorama, it drifts): clear, sunlit cumulus with warm edges, overcast, cirrus."""
    yy, xx = np.mgrid[0:ph, 0:cw].astype(np.float64)
    kind = str(v.choice(["clear", "cumulus", "cumulus", "overcast", "cirrus"]))
    if kind == "clear":
        return np.zeros((ph, cw)), kind
    amp = v.uniform(0.05, 0.3) * (1.0 if tod == "day" else 0.5)
    if kind == "cumulus":
        s = v.uniform(12, 45)
        f = fractal(v, yy / s, xx / (1.4 * s), 5)
        th = v.uniform(0.45, 0.65)
        m = smoothstep(th, th + v.uniform(0.08, 0.3), f)
        edge = 4.0 * m * (1.0 - m)  # the sunlit rim is warmer than the cloud body
        return amp * (m * (0.6 + 1.5 * (f - th)) + v.uniform(0.1, 0.7) * edge), kind
    if kind == "overcast":
        f = fractal(v, yy / 60.0, xx / 120.0, 4)
        return amp * (0.7 + 0.5 * smoothstep(0.3, 0.7, f)), kind
    ang = v.uniform(-0.4, 0.4)
    f = fractal(v, (yy - np.tan(ang) * xx) / 4.0, xx / 90.0, 4)
    return amp * 0.6 * smoothstep(0.5, 0.8, f), kind


def variety_shape(yy, xx, cy, cx, tg):
    """Target emission (0..1) of one shape at (cy, cx): heading in the image plane, `elev` the foreshortening."""
    c, s = np.cos(tg["heading"]), np.sin(tg["heading"])
    u = (xx - cx) * c + (yy - cy) * s
    w = (-(xx - cx) * s + (yy - cy) * c) / tg["elev"]
    r, sh = tg["r"], tg["shape"]
    if sh == "blob":
        return bump(w, u, 0.0, 0.0, r * tg["aspect"], r)
    if sh == "multirotor":
        out = 0.6 * bump(w, u, 0.0, 0.0, 0.32 * r, 0.32 * r)
        n = tg["motors"]
        for k in range(n):
            a = tg["phase"] + 2 * np.pi * k / n
            my, mx = 0.78 * r * np.sin(a), 0.78 * r * np.cos(a)
            out = np.maximum(out, 0.45 * _bar(w, u, 0.0, 0.0, my, mx, max(0.08 * r, 0.35)))
            out = np.maximum(out, bump(w, u, my, mx, max(0.2 * r, 0.45), max(0.2 * r, 0.45)))
        return out
    if sh in ("fixedwing", "vtol"):
        hw = max(0.11 * r, 0.4)
        out = 0.55 * _bar(w, u, 0.0, -r, 0.0, 0.8 * r, hw)
        out = np.maximum(out, 0.42 * _bar(w, u, -r, 0.15 * r, r, 0.15 * r, max(0.1 * r, 0.4)))
        out = np.maximum(out, 0.35 * _bar(w, u, -0.35 * r, -0.9 * r, 0.35 * r, -0.9 * r, max(0.07 * r, 0.35)))
        eu = 0.85 * r if tg["tractor"] else -0.95 * r
        re = max(0.15 * r, 0.45)
        out = np.maximum(out, bump(w, u, 0.0, eu, re, re))
        if sh == "vtol":
            for sw in (-0.5 * r, 0.5 * r):
                out = np.maximum(out, 0.4 * _bar(w, u, sw, -0.6 * r, sw, 0.6 * r, max(0.06 * r, 0.35)))
                for su in (-0.6 * r, 0.6 * r):
                    out = np.maximum(out, 0.9 * bump(w, u, sw, su, re, re))
        return out
    # helicopter: body, tail boom, hot exhaust on top-rear; the rotor disc is faint (blurred blades)
    out = 0.7 * bump(w, u, 0.0, 0.2 * r, 0.28 * r + 0.3, 0.45 * r + 0.3)
    out = np.maximum(out, 0.4 * _bar(w, u, 0.0, -0.1 * r, 0.0, -r, max(0.07 * r, 0.35)))
    re = max(0.15 * r, 0.45)
    out = np.maximum(out, bump(w, u, -0.2 * r, 0.0, re, re))
    return out + 0.06 * bump(w, u, 0.0, 0.1 * r, r, r)


def variety_profile(yy, xx, cy, cx, tg, smear, ss=3):
    """Emission averaged over the exposure (motion smear) and over each pixel (ss x ss sub-samples)."""
    n = yy.shape
    off = (np.arange(ss) + 0.5) / ss - 0.5
    sy = (yy[:, None, :, None] + off[None, :, None, None]) + 0.0 * off[None, None, None, :]
    sx = (xx[:, None, :, None] + 0.0 * off[None, :, None, None]) + off[None, None, None, :]
    ns = max(int(np.ceil(1.5 * np.hypot(*smear))) + 1, 1)
    acc = 0.0
    for k in range(ns):
        f = k / (ns - 1) - 0.5 if ns > 1 else 0.0
        acc = acc + variety_shape(sy, sx, cy + f * smear[0], cx + f * smear[1], tg)
    return (acc / ns).mean(axis=(1, 3)).reshape(n)


def variety_targets(v, n_frames, sky_f, warm_f, horizon_col, occ_f):
    """1-3 targets: shape, size, kind and contrast (x temporal noise std), placement, path."""
    targets = []
    for _ in range(int(v.choice([1, 1, 2, 2, 3]))):
        kind = str(v.choice(["warm", "warm", "faint", "cold"]))
        shape = str(v.choice(["multirotor", "multirotor", "fixedwing", "helicopter", "vtol", "blob"]))
        r = _lu(v, 1.0, 10.0)
        contrast = {"warm": _lu(v, 6.0, 40.0), "faint": v.uniform(2.0, 4.0), "cold": -_lu(v, 4.0, 25.0)}[kind]
        tg = dict(kind=kind, shape=shape, r=r, contrast=contrast, heading=v.uniform(0, 2 * np.pi), elev=v.uniform(0.35, 1.0),
                  aspect=v.uniform(0.6, 1.0), motors=int(v.choice([2, 3, 4, 4, 4, 6, 6])), phase=v.uniform(0, np.pi),
                  tractor=bool(v.random() < 0.5), exposure=v.uniform(0.2, 0.8))
        if shape == "multirotor":
            tg["elev"] = v.uniform(0.25, 0.8)  # seen from the side or from below: the rotor plane foreshortened
        place = str(v.choice(["sky", "sky", "clutter", "ground", "edge", "enter"]))
        if kind == "cold":
            ys, xs = np.nonzero(warm_f[20:H - 20, 20:W - 20])
            place = "warm"
        elif place == "sky":
            ys, xs = np.nonzero(sky_f[20:H - 20, 20:W - 20])
        elif place == "clutter":
            # near the horizon / tree line / building edges / cloud edges: where the background has structure
            ys, xs = np.nonzero(np.abs(np.arange(H)[:, None] - horizon_col[None, :])[20:H - 20, 20:W - 20] < v.uniform(8, 40))
        elif place == "ground":
            ys, xs = np.nonzero(~sky_f[20:H - 20, 20:W - 20])
        else:
            ys = xs = np.zeros(0, dtype=int)
        if len(ys):
            i = int(v.integers(0, len(ys)))
            cy0, cx0 = float(ys[i] + 20) + v.uniform(-0.5, 0.5), float(xs[i] + 20) + v.uniform(-0.5, 0.5)
        else:
            cy0, cx0 = v.uniform(20, H - 20), v.uniform(20, W - 20)
        if place == "edge":  # hugging a frame border
            side = int(v.integers(0, 4))
            e = v.uniform(-0.5 * r, 14.0)
            cy0, cx0 = [(e, cx0), (H - e, cx0), (cy0, e), (cy0, W - e)][side]
        hover = shape in ("multirotor", "helicopter", "vtol", "blob") and v.random() < 0.3
        fast = not hover and v.random() < 0.2
        speed = v.uniform(0.0, 0.6) if hover else (v.uniform(6.0, 12.0) if fast else v.uniform(0.5, 4.0))
        if kind == "cold":  # slow enough to stay in front of the warm background it was placed on
            speed, fast = min(speed, v.uniform(0.0, 1.5)), False
        ang = v.uniform(0, 2 * np.pi)
        if place == "enter":
            cx0 = float(v.choice([-5.0, W + 5.0])) + v.uniform(-20, 20)
            ang = (0.0 if cx0 < 0 else np.pi) + v.uniform(-0.4, 0.4)
        if shape in ("fixedwing", "vtol") and not hover:
            tg["heading"] = ang + v.uniform(-0.3, 0.3)  # flies roughly where it points (crab angle aside)
        turn = v.uniform(-0.06, 0.06)
        wob = v.uniform(0.0, 0.6) if hover else 0.0
        path = []
        cx, cy = cx0, cy0
        for t in range(n_frames):
            path.append((cx + wob * v.standard_normal(), cy + wob * v.standard_normal()))
            cx += speed * np.cos(ang + turn * t)
            cy += v.uniform(0.3, 0.6) * speed * np.sin(ang + turn * t)
            cy = float(np.clip(cy, -8, H + 8))
        tg.update(speed=speed, path=path, place=place)
        targets.append(tg)
    return targets


def variety_target(scene, occ_f, tg, k, t, kern, tnoise, distract, floor):
    """Target `tg` at frame t through the frame's kernel; its contrast is `contrast` x the temporal noise std at the
    peak of its blurred, unoccluded contribution (a cold one no colder than `floor`, the coldest part of the scene:
    a drone is not colder than clear sky). Box: spec section 9, as optical_target."""
    from scipy.signal import fftconvolve

    path = tg["path"]
    cx, cy = path[t]
    nx, ny = path[t + 1] if t + 1 < len(path) else (2 * cx - path[t - 1][0], 2 * cy - path[t - 1][1])
    smear = (tg["exposure"] * (ny - cy), tg["exposure"] * (nx - cx))
    R = kern.shape[0] // 2
    m = int(np.ceil(1.1 * tg["r"] + 1.0 + 0.5 * np.hypot(*smear))) + R + 1
    x0, y0 = int(np.floor(cx)) - m, int(np.floor(cy)) - m
    n = 2 * m + 1
    fy0, fy1, fx0, fx1 = max(y0, 0), min(y0 + n, H), max(x0, 0), min(x0 + n, W)
    if fy0 >= fy1 or fx0 >= fx1:
        return None
    yy, xx = np.mgrid[y0:y0 + n, x0:x0 + n].astype(np.float64)
    sharp = variety_profile(yy, xx, cy, cx, tg, smear)
    inside = (slice(fy0 - y0, fy1 - y0), slice(fx0 - x0, fx1 - x0))
    behind = np.zeros((n, n))
    behind[inside] = occ_f[fy0:fy1, fx0:fx1]
    full = fftconvolve(sharp, kern, mode="same")
    vis = fftconvolve(sharp * (1.0 - behind), kern, mode="same")
    full[np.abs(full) < 1e-12] = 0.0
    vis[np.abs(vis) < 1e-12] = 0.0
    peak = float(full.max())
    if peak <= 0.0:
        return None
    # a small, hot target spread by a wide PSF may need more than the sensor's range at its core: it saturates there
    amp = float(np.clip(tg["contrast"] * tnoise / peak, -0.45, 3.0))
    if amp < 0:
        local = float(np.median(scene[fy0:fy1, fx0:fx1]))
        amp = max(amp, -max(local - floor, 0.0) / peak)
        if -amp * peak < 2.0 * tnoise:  # nothing warm enough behind it to show a cold target: leave it out
            return None
    scene[fy0:fy1, fx0:fx1] += amp * vis[inside]
    rec = box_record(vis, full, inside, fx0, fy0, peak, tg, k, cx, cy, distract)
    if rec is not None:
        rec["contrast"] = round(amp * peak / tnoise, 2)
    return rec


def _splat(img, cy, cx, ry, rx, amp, blur=0.0):
    """Adds amp * bump (optionally Gaussian-blurred) in a local window of img (frame coordinates)."""
    from scipy.ndimage import gaussian_filter

    m = int(np.ceil(max(ry, rx) + 3 * blur)) + 2
    y0, x0 = int(np.floor(cy)) - m, int(np.floor(cx)) - m
    fy0, fy1, fx0, fx1 = max(y0, 0), min(y0 + 2 * m + 1, H), max(x0, 0), min(x0 + 2 * m + 1, W)
    if fy0 >= fy1 or fx0 >= fx1:
        return False
    yy, xx = np.mgrid[y0:y0 + 2 * m + 1, x0:x0 + 2 * m + 1].astype(np.float64)
    b = bump(yy, xx, cy, cx, ry, rx)
    if blur > 0:
        b = gaussian_filter(b, blur, mode="constant")
    img[fy0:fy1, fx0:fx1] += amp * b[fy0 - y0:fy1 - y0, fx0 - x0:fx1 - x0]
    return True


def variety_agc(v):
    """Per-sequence 8-bit automatic gain control: percentile linear stretch (sometimes clipping hot objects) or
    plateau histogram equalisation (blended with a linear stretch), with a temporal smoothing of its state."""
    if v.random() < 0.5:
        clip_hot = v.random() < 0.3
        return dict(type="linear", p_lo=round(v.uniform(0.0, 2.0), 3),
                    p_hi=round(v.uniform(96.0, 99.5) if clip_hot else v.uniform(99.5, 100.0), 3),
                    smooth=round(v.uniform(0.3, 1.0), 3))
    return dict(type="plateau", plateau=round(_lu(v, 0.5, 20.0), 3), linear_mix=round(v.uniform(0.0, 0.5), 3),
                smooth=round(v.uniform(0.3, 1.0), 3))


def render_variety(rng, v, n_frames, bits, absent_frames):
    """One --variety sequence: frames (pixels, annotations) and the image-level meta data."""
    from scipy.ndimage import gaussian_filter, rotate

    ph, pw = H + 2 * MARGIN, W + 2 * MARGIN
    bg, skymask, occ, horizon, feats, tod = variety_background(v, ph, pw)
    cv = v.uniform(-1.5, 1.5)
    cw = pw + int(abs(cv) * n_frames) + 4
    clouds, cloud_kind = variety_clouds(v, ph, cw, tod)
    tilt = v.uniform(-12.0, 12.0) if v.random() < 0.5 else 0.0
    if tilt != 0.0:  # camera roll: the horizon tilts
        bg = rotate(bg, tilt, reshape=False, order=1, mode="nearest")
        occ = rotate(occ, tilt, reshape=False, order=1, mode="nearest")
        skymask = rotate(skymask.astype(np.float64), tilt, reshape=False, order=1, mode="nearest") > 0.5
        clouds = rotate(clouds, tilt, reshape=False, order=1, mode="nearest")
    pan = v.uniform(-1.5, 1.5, size=2)
    jit = v.uniform(0, 1.5)
    psf_fam, psf_par, psf = variety_psf(v)
    p_shake = v.uniform(0.1, 0.5) if v.random() < 0.3 else 0.0
    # sensor: temporal noise, column / row fixed pattern, column gain, drifting low-frequency non-uniformity,
    # NUC residual blotches, vignetting (gain and additive housing term), defect pixels, unsharp mask
    tnoise = _lu(v, 0.0025, 0.03)
    cols = _lu(v, 0.1, 1.5) * tnoise * v.standard_normal(W)
    if v.random() < 0.5:
        bad = v.choice(W, size=int(v.integers(1, 8)), replace=False)
        cols[bad] += v.choice([-1.0, 1.0], size=len(bad)) * v.uniform(2, 8) * tnoise
    rows = v.uniform(0.0, 1.0) * tnoise * v.standard_normal(H)
    colgain = 1.0 + v.uniform(0.0, 1.5) * tnoise * v.standard_normal(W)
    fy, fx = np.mgrid[0:H, 0:W].astype(np.float64)
    lf_amp = v.uniform(0.0, 0.05)
    lf_a = fractal(v, fy / 160.0, fx / 160.0, 2) - 0.5
    lf_b = fractal(v, fy / 160.0, fx / 160.0, 2) - 0.5
    for _ in range(int(v.integers(0, 6))):
        _splat(lf_a, v.uniform(0, H), v.uniform(0, W), v.uniform(20, 90), v.uniform(20, 90), v.uniform(-0.5, 0.5))
    lf_w = v.uniform(0.0, 0.15)
    rr2 = ((fy - H / 2 + v.uniform(-40, 40)) ** 2 + (fx - W / 2 + v.uniform(-40, 40)) ** 2) / ((H / 2) ** 2 + (W / 2) ** 2)
    vig_gain = 1.0 - v.uniform(0.0, 0.3) * rr2
    vig_add = v.uniform(-0.06, 0.1) * rr2
    n_def = int(v.integers(0, 60))
    def_y, def_x = v.integers(0, H, size=n_def), v.integers(0, W, size=n_def)
    def_v = v.choice([0.0, 1.0], size=n_def)
    sharpen = dict(amount=round(v.uniform(0.3, 1.5), 3), sigma=round(v.uniform(0.8, 2.5), 3)) if v.random() < 0.35 else None
    gain, offset = v.uniform(0.85, 1.1), v.uniform(-0.05, 0.08)
    black_hot = v.random() < 0.25
    oy0 = MARGIN + int(v.integers(-8, 9))
    sky0 = skymask[oy0:oy0 + H, MARGIN:MARGIN + W]
    bg0 = bg[oy0:oy0 + H, MARGIN:MARGIN + W] + clouds[oy0:oy0 + H, MARGIN:MARGIN + W] * sky0
    horizon_col = np.where(sky0.any(axis=0), H - np.argmax(sky0[::-1, :], axis=0), 0).astype(np.float64)
    warm0 = bg0 > np.percentile(bg0, v.uniform(60, 85))
    targets = variety_targets(v, n_frames, sky0, warm0, horizon_col, occ[oy0:oy0 + H, MARGIN:MARGIN + W])
    agc = variety_agc(v) if bits == 8 else None
    lo16 = int(v.integers(COUNTS_LO, 25001))
    hi16 = int(min(COUNTS_HI, lo16 + v.integers(4000, COUNTS_HI - COUNTS_LO + 1)))
    # distractors (never labelled): birds and flocks, an insect near the lens, hot spots, vehicles
    birds = []
    for _ in range(int(v.integers(0, 4))):
        n_b = int(v.integers(5, 25)) if v.random() < 0.3 else 1
        cy, cx = v.uniform(10, H - 10), v.uniform(0, W)
        vx, vy = v.uniform(-4, 4), v.uniform(-1.5, 1.5)
        for _ in range(n_b):
            birds.append(dict(cx=cx + (v.uniform(-60, 60) if n_b > 1 else 0), cy=cy + (v.uniform(-25, 25) if n_b > 1 else 0),
                              vx=vx + 0.2 * v.standard_normal(), vy=vy + 0.2 * v.standard_normal(),
                              r=v.uniform(0.7, 3.0), amp=v.uniform(0.04, 0.3), ph=v.uniform(0, 6), rate=v.uniform(0.8, 2.5)))
    insects = []
    if v.random() < 0.15:
        for _ in range(int(v.integers(1, 3))):
            insects.append(dict(cx=v.uniform(0, W), cy=v.uniform(0, H), vx=v.uniform(-30, 30), vy=v.uniform(-20, 20),
                                r=v.uniform(8, 40), amp=v.choice([-1.0, 1.0]) * v.uniform(0.01, 0.06), t0=int(v.integers(0, n_frames))))
    spots = []
    for _ in range(int(v.integers(0, 6))):
        spots.append(dict(cx=v.uniform(0, pw), cy=v.uniform(min(float(np.max(horizon)) + 10, ph - 10), ph - 5),
                          r=v.uniform(1.0, 4.0), amp=v.uniform(0.1, 0.5)))
    vehicles = []
    if "road" in feats or v.random() < 0.2:
        for _ in range(int(v.integers(0, 4))):
            vehicles.append(dict(cx=v.uniform(0, W), cy=v.uniform(min(float(horizon_col.max()) + 10, H - 10), H - 5),
                                 vx=v.uniform(-5, 5), vy=v.uniform(-1, 1), l=v.uniform(3, 14), amp=v.uniform(0.1, 0.4)))
    meta = dict(scene=feats + [cloud_kind], tilt=round(tilt, 2), psf=dict(family=psf_fam, **psf_par),
                noise=round(tnoise, 5), sharpen=sharpen)
    if agc is not None:
        meta["agc"] = agc
    else:
        meta["counts"] = [lo16, hi16]
    frames = []
    state = None
    for t in range(n_frames):
        ox = int(np.clip(round(MARGIN + pan[0] * t + jit * v.uniform(-1, 1)), 0, pw - W))
        oy = int(np.clip(round(oy0 + pan[1] * 0.5 * t + jit * v.uniform(-1, 1)), 0, ph - H))
        coff = int(round(abs(cv) * t)) if cv > 0 else int(round(abs(cv) * (n_frames - t)))
        scene = bg[oy:oy + H, ox:ox + W] + clouds[oy:oy + H, ox + coff:ox + coff + W] * skymask[oy:oy + H, ox:ox + W]
        occ_f = occ[oy:oy + H, ox:ox + W]
        distract = []
        for s in spots:
            cx, cy = s["cx"] - ox, s["cy"] - oy
            if _splat(scene, cy, cx, s["r"], s["r"], s["amp"]):
                distract.append((cx, cy))
        for b in vehicles:
            cx, cy = b["cx"] + b["vx"] * t, b["cy"] + b["vy"] * t
            if _splat(scene, cy, cx, 0.45 * b["l"], b["l"], b["amp"]):
                _splat(scene, cy, cx + 0.6 * b["l"] * np.sign(b["vx"] + 1e-9), 0.25 * b["l"], 0.25 * b["l"], b["amp"])
                distract.append((cx, cy))
        for b in birds:
            cx, cy = b["cx"] + b["vx"] * t, b["cy"] + b["vy"] * t
            flap = 0.5 + 0.5 * abs(np.sin(b["ph"] + b["rate"] * t))
            if _splat(scene, cy, cx, b["r"] * (0.4 + 0.4 * flap), b["r"] * 1.6, b["amp"]):
                distract.append((cx, cy))
        kern = psf
        if p_shake > 0 and v.random() < p_shake:
            kern = jitter_kernel(psf, v.uniform(1.5, 6.0), v.uniform(0, np.pi))
        scene = blur_frame(scene, kern)
        anns = []
        floor = float(np.percentile(scene[::8, ::8], 1.0))
        if t not in absent_frames:
            for k, tg in enumerate(targets):
                ann = variety_target(scene, occ_f, tg, k, t, kern, tnoise, distract, floor)
                if ann is not None:
                    anns.append(ann)
        for b in insects:  # out of focus near the lens: large, blurred, fast, for a few frames
            if 0 <= t - b["t0"] < 4:
                dt = t - b["t0"]
                _splat(scene, b["cy"] + b["vy"] * dt, b["cx"] + b["vx"] * dt, b["r"], b["r"], b["amp"], blur=0.4 * b["r"])
        ph_t = lf_w * t
        lf = lf_amp * (np.cos(ph_t) * lf_a + np.sin(ph_t) * lf_b)
        x = (scene * colgain[None, :] * vig_gain + cols[None, :] + rows[:, None] + lf + vig_add) * gain + offset
        x = x + tnoise * v.standard_normal((H, W))
        x[def_y, def_x] = def_v
        if sharpen is not None:
            x = x + sharpen["amount"] * (x - gaussian_filter(x, sharpen["sigma"], mode="nearest"))
        x = np.clip(x, 0.0, 1.0)
        if black_hot:
            x = 1.0 - x
        if bits == 16:
            pix = np.round(lo16 + x * (hi16 - lo16)).astype(np.uint16)
            sat = (lo16, hi16)
        else:
            pix, state = agc_8bit(x, agc, state)
            sat = (0, 255)
        # a target whose box and the 2 px around it sit at one clip level of the output (in front of a region the
        # AGC or the sensor saturates) cannot be seen: no label for it
        anns = [a for a in anns if not saturated(pix, a["box"], sat)]
        frames.append((pix, anns))
    return frames, black_hot, meta


def saturated(pix, box, sat):
    """Whether the box grown by 2 px is all at the low or all at the high clip level of the output."""
    x0, y0, x1, y1 = box
    win = pix[max(y0 - 2, 0):y1 + 2, max(x0 - 2, 0):x1 + 2]
    return bool(np.all(win == sat[0]) or np.all(win == sat[1]))


def agc_8bit(x, agc, state):
    """8-bit output of the frame x (0..1) through the sequence's AGC; `state` carries its smoothed parameters."""
    a = agc["smooth"]
    if agc["type"] == "linear":
        lo, hi = np.percentile(x, [agc["p_lo"], agc["p_hi"]])
        cur = np.array([lo, hi])
        state = cur if state is None else (1 - a) * state + a * cur
        lo, hi = state
        y = (x - lo) / max(hi - lo, 1e-4)
    else:
        nb = 4096
        q = np.clip((x * (nb - 1)).astype(np.int64), 0, nb - 1)
        hist = np.bincount(q.ravel(), minlength=nb).astype(np.float64)
        occupied = max(int((hist > 0).sum()), 1)
        hist = np.minimum(hist, agc["plateau"] * q.size / occupied)
        cdf = np.cumsum(hist)
        cdf = (cdf - cdf[0]) / max(cdf[-1] - cdf[0], 1e-9)
        state = cdf if state is None else (1 - a) * state + a * cdf
        lo, hi = np.percentile(x, [0.5, 99.9])
        y = (1 - agc["linear_mix"]) * state[q] + agc["linear_mix"] * (x - lo) / max(hi - lo, 1e-4)
    return np.round(np.clip(y, 0.0, 1.0) * 255.0).astype(np.uint8), state


def render_one(job):
    """Sequence `s` of `split`: renders it, writes its PNGs into `d` and returns, per frame, the
    image record's fields (file name included, no id yet) and the annotations. It depends on nothing
    but its arguments (every random stream is seeded by (seed, split, s)), so sequences can be
    rendered in any order or in parallel and give the same bytes."""
    d, seed, split, s, n_frames, optics, variety = job
    rng = np.random.default_rng([seed, SPLIT_ID[split], s])
    bits = 8 if s % 2 == 0 else 16
    absent = set()
    if rng.random() < 0.6:
        absent.add(int(rng.integers(0, n_frames)))
    meta = {}
    if variety:
        vrng = np.random.default_rng([seed, SPLIT_ID[split], s, 2])
        frames, black_hot, meta = render_variety(rng, vrng, n_frames, bits, absent)
    else:
        orng = np.random.default_rng([seed, SPLIT_ID[split], s, 1]) if optics else None
        frames, black_hot = render_sequence(rng, n_frames, bits, absent, orng)
    out = []
    for t, (pix, anns) in enumerate(frames):
        name = f"{split}_s{s:02d}_f{t:02d}_{bits}bit.png"
        Image.fromarray(pix).save(os.path.join(d, name), format="PNG")
        im = dict(file_name=name, width=W, height=H, seq=s, frame=t, bit_depth=bits,
                  polarity="black_hot" if black_hot else "white_hot", **meta)
        out.append((im, anns))
    return out


def generate(out, seed, n_train, n_test, n_frames, optics=False, variety=False, jobs=1):
    pool = multiprocessing.Pool(jobs) if jobs > 1 else None
    try:
        for split, nseq in (("train", n_train), ("test", n_test)):
            _generate_split(out, seed, split, nseq, n_frames, optics, variety, pool)
    finally:
        if pool is not None:
            pool.close()
            pool.join()


def _generate_split(out, seed, split, nseq, n_frames, optics, variety, pool):
    d = os.path.join(out, split)
    os.makedirs(d, exist_ok=True)
    coco = dict(info=dict(description="Gaze-DETR synthetic thermal-IR UAV sequences", generator=
                          "golden-tests/reference/train/gen_sequences.py", seed=seed, split=split,
                          u16_counts=[COUNTS_LO, COUNTS_HI]),
                images=[], annotations=[], categories=[dict(id=1, name="uav", supercategory="uav")])
    aid = 1
    jobs = [(d, seed, split, s, n_frames, optics, variety) for s in range(nseq)]
    # imap keeps the sequence order, so the ids below are those of a serial run
    for seq_frames in (pool.imap(render_one, jobs) if pool is not None else map(render_one, jobs)):
        for im, anns in seq_frames:
            s = im["seq"]
            iid = len(coco["images"]) + 1
            im = dict(id=iid, **im)
            if not anns:
                im["attributes"] = ["target_absent"]
            coco["images"].append(im)
            for a in anns:
                x0, y0, x1, y1 = a["box"]
                coco["annotations"].append(dict(id=aid, image_id=iid, category_id=1, bbox=[x0, y0, x1 - x0, y1 - y0],
                                                area=(x1 - x0) * (y1 - y0), iscrowd=0, attributes=a["tags"],
                                                kind=a["kind"], track_id=s * 10 + a["target"],
                                                **({"shape": a["shape"]} if "shape" in a else {}),
                                                **({"contrast": a["contrast"]} if "contrast" in a else {})))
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
    ap.add_argument("--variety", action="store_true",
                    help="domain randomisation (implies --optics): PSF families, sensor artefacts, 8-bit AGC and "
                         "16-bit count windows, five target shapes with contrast in units of the noise, more scene "
                         "types and distractors, from a random stream of its own (see the module docstring)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="render sequences in N processes (the same files and JSON as one process)")
    a = ap.parse_args()
    if a.jobs < 1:
        ap.error("--jobs: at least 1")
    generate(a.out, a.seed, a.train_seqs, a.test_seqs, a.frames, a.optics or a.variety, a.variety, a.jobs)


if __name__ == "__main__":
    main()
