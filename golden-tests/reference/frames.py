#!/usr/bin/env python3
"""Deterministic synthetic thermal-IR frames for the golden tests.

Writes, from a fixed seed (numpy default_rng, no time/OS input):
  thermal8_640x480.png   8-bit grayscale  (Pillow mode 'L')
  thermal16_640x512.png  16-bit grayscale (Pillow mode 'I;16'), raw-thermal counts 20000..34000
  frames.json            sidecar: file, size, bit depth, pixel sha256, targets (box + kind)

Scene: cold sky with soft drifting clouds, a wavy horizon with distant hills, textured ground
clutter with a warm road, buildings with warm windows, trees (blobs), then 4 small targets
(2..12 px: two warm, one faint warm, one cold-on-warm), sensor noise and fixed-pattern column
noise. The scene is built in float "temperature" units 0..1 and quantized per bit depth.
Pixel math is plain + - * / floor on float64 (no exp/sin/log), fed by numpy's PCG64 stream, so the
output is bit-identical across runs (frames.json records a sha256 of each frame's pixels).

Box convention (spec section 9): pixel-edge coordinates [x0, y0, x1, y1); pixel (x, y) spans
[x, x+1) x [y, y+1); the box is the bounding box of the pixels where the target's contribution is
at least 10% of its peak contribution (x1/y1 exclusive). The committed golden-tests/data/frames
were first written under an earlier rule (every pixel the blob changes); frames.json has since been
regenerated under this one (the pixels, and their sha256, are unchanged).

Usage: python frames.py --out DIR [--seed N]
"""
import argparse
import hashlib
import json
import os
import re

import numpy as np
from PIL import Image

DEFAULT_SEED = 20240611
FRAMES = [  # (file, height, width, bit depth)
    ("thermal8_640x480.png", 480, 640, 8),
    ("thermal16_640x512.png", 512, 640, 16),
]
COUNTS_LO, COUNTS_HI = 20000, 34000  # 16-bit raw counts for scene values 0..1


def smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def value_noise(rng, yy, xx):
    """Smooth value noise in [0,1] sampled at float grid coordinates (yy, xx) (in cell units, >= 0)."""
    g = rng.random((int(yy.max()) + 2, int(xx.max()) + 2))
    y0, x0 = np.floor(yy).astype(np.int64), np.floor(xx).astype(np.int64)
    ty, tx = smoothstep(0.0, 1.0, yy - y0), smoothstep(0.0, 1.0, xx - x0)
    top = g[y0, x0] * (1 - tx) + g[y0, x0 + 1] * tx
    bot = g[y0 + 1, x0] * (1 - tx) + g[y0 + 1, x0 + 1] * tx
    return top * (1 - ty) + bot * ty


def fractal(rng, yy, xx, octaves):
    """Sum of value-noise octaves (each twice the frequency, half the amplitude), normalized to ~[0,1]."""
    out, amp, total = np.zeros_like(yy), 1.0, 0.0
    for o in range(octaves):
        out += amp * value_noise(rng, yy * 2 ** o, xx * 2 ** o)
        total += amp
        amp *= 0.5
    return out / total


def bump(yy, xx, cy, cx, ry, rx):
    """Compact polynomial blob: (1 - d^2)^2 inside the ellipse, 0 outside."""
    d2 = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2
    return np.clip(1.0 - d2, 0.0, None) ** 2


def make_scene(h, w, rng):
    """Return (scene float64 [h,w] in ~0..1, list of targets)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    # --- horizon: wavy line around 42% of the height, distant hills just above it
    hx = np.arange(w, dtype=np.float64)
    horizon = 0.42 * h + 8.0 * (value_noise(rng, np.zeros(w), hx / 90.0) - 0.5)
    hills = 4.0 + 14.0 * fractal(rng, np.zeros(w) + 3.0, hx / 60.0, 3)
    ground = yy >= horizon[None, :]
    hill = (yy >= horizon[None, :] - hills[None, :]) & ~ground
    # --- sky: cold at the zenith, warmer towards the horizon; clouds sheared to look like drift
    t_sky = np.clip(yy / (0.42 * h), 0.0, 1.0)
    sky = 0.10 + 0.20 * t_sky * t_sky
    clouds = smoothstep(0.42, 0.72, fractal(rng, yy / 28.0, (xx + 0.6 * yy) / 110.0, 4))
    sky = sky + 0.13 * clouds * (0.4 + 0.6 * t_sky)
    scene = sky
    scene = np.where(hill, 0.36 + 0.04 * fractal(rng, yy / 6.0, xx / 6.0, 2), scene)
    # --- ground: warmer towards the viewer, multi-scale clutter (fields, bushes) + fine texture
    # perspective: ground texture coordinates (u, v) shrink towards the horizon (v ~ 1/distance below it)
    d = np.clip(yy - horizon[None, :], 0.0, None) + 10.0
    t_gnd = np.clip((yy - horizon[None, :]) / (h - horizon[None, :]), 0.0, 1.0)
    v = 2800.0 / d
    u = (xx - 0.5 * w) * (290.0 / 45.0) / d
    u, v = u - u.min(), v - v.min()
    fields = np.floor(4.0 * value_noise(rng, v / 6.0, u / 4.0)) / 4.0  # patchwork of fields, hard edges
    clutter = fractal(rng, v, u, 4) - 0.5  # bushes, furrows, ...
    texture = value_noise(rng, yy / 1.7, xx / 1.7) - 0.5  # fine sensor-scale texture
    gnd = 0.40 + 0.16 * t_gnd + 0.07 * fields + 0.14 * clutter + 0.03 * texture
    # a warm road (asphalt) running from the horizon towards the bottom
    road_x = 0.55 * w + (yy - 0.42 * h) * 0.9
    gnd = np.where(np.abs(xx - road_x) < 2.0 + 30.0 * t_gnd, 0.62 + 0.02 * texture, gnd)
    scene = np.where(ground, gnd, scene)
    # --- buildings standing on the horizon: warm walls, cooler roof edge, grid of (partly lit) windows
    buildings = []
    for _ in range(4):
        bw, bh = int(rng.integers(40, 95)), int(rng.integers(25, 75))
        x0 = int(rng.integers(20, w - bw - 20))
        base = int(horizon[x0:x0 + bw].max()) + int(rng.integers(2, 10))
        y0 = base - bh
        buildings.append((x0, y0, x0 + bw, base))
        scene[y0:base, x0:x0 + bw] = 0.50 + 0.06 * rng.random() + 0.01 * texture[y0:base, x0:x0 + bw]
        scene[y0:y0 + 2, x0:x0 + bw] = 0.42  # roof edge
        for wy in range(y0 + 5, base - 6, 9):
            for wx in range(x0 + 4, x0 + bw - 5, 8):
                if rng.random() < 0.55:
                    scene[wy:wy + 4, wx:wx + 3] = 0.70 + 0.15 * rng.random()
    # --- trees: clusters of overlapping discs along the horizon, cooler than the ground
    for _ in range(7):
        cx = rng.uniform(10, w - 10)
        base = horizon[int(cx)] + rng.uniform(0, 12)
        canopy = np.zeros((h, w))
        for _ in range(int(rng.integers(3, 7))):
            r = rng.uniform(6, 16)
            canopy = np.maximum(canopy, bump(yy, xx, base - r * rng.uniform(0.6, 1.6),
                                             cx + rng.uniform(-14, 14), r, r * 0.9))
        alpha = np.clip(canopy * 4.0, 0.0, 1.0)
        scene = scene * (1 - alpha) + alpha * (0.31 + 0.06 * (texture + 0.5))
    # --- small targets: additive polynomial blobs; boxes by the 10%-of-peak rule (spec section 9)
    specs = [  # (kind, amplitude, half-size range, zone) zone: 'sky', 'horizon', 'ground'
        ("warm", 0.45, (2.0, 6.0), "sky"),
        ("warm", 0.30, (1.5, 3.5), "horizon"),
        ("faint", 0.045, (1.5, 3.0), "sky"),
        ("cold", -0.24, (2.5, 5.5), "ground"),
    ]
    targets, taken = [], []
    for kind, amp, (rmin, rmax), zone in specs:
        while True:  # rejection-sample a free spot (deterministic: same rng stream)
            ry, rx = rng.uniform(rmin, rmax), rng.uniform(rmin, rmax)
            cx = rng.uniform(24, w - 24)
            hy = horizon[int(cx)]
            lo, hi = {"sky": (24, hy - 40), "horizon": (hy - 30, hy - 8), "ground": (hy + 40, h - 24)}[zone]
            cy = rng.uniform(lo, hi)
            free = all((cx - tx) ** 2 + (cy - ty) ** 2 > 60 ** 2 for tx, ty in taken)
            if free and all(not (bx0 - 12 < cx < bx1 + 12 and by0 - 12 < cy < by1 + 12)
                            for bx0, by0, bx1, by1 in buildings):
                break
        taken.append((cx, cy))
        b = bump(yy, xx, cy, cx, ry, rx)
        ys, xs = np.nonzero(b > 0)
        support = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]
        background = float(np.median(scene[support[1]:support[3], support[0]:support[2]]))
        # Box (spec section 9): pixels whose contribution (no optics blur here, no occluder over the targets,
        # before noise) is >= 10% of the target's peak contribution on the pixel grid.
        ys, xs = np.nonzero(b >= 0.1 * float(b.max()))
        box = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]
        scene = scene + amp * b
        targets.append({"kind": kind, "box": box, "center": [round(cx, 3), round(cy, 3)],
                        "amplitude": amp, "background": round(background, 4)})
    return scene, targets


def add_sensor_noise(scene, rng):
    """Fixed-pattern column noise (smooth + a few bad columns), slight row noise, temporal noise."""
    h, w = scene.shape
    cols = 0.008 * rng.standard_normal(w)
    bad = rng.choice(w, size=5, replace=False)
    cols[bad] += rng.choice([-0.025, 0.025], size=5)
    rows = 0.002 * rng.standard_normal(h)
    gain = 1.0 + 0.01 * rng.standard_normal(w)  # per-column gain non-uniformity
    noisy = scene * gain[None, :] + cols[None, :] + rows[:, None] + 0.006 * rng.standard_normal((h, w))
    return np.clip(noisy, 0.0, 1.0)


def quantize(v, bits):
    if bits == 8:
        return np.round(v * 255.0).astype(np.uint8)
    return np.round(COUNTS_LO + v * (COUNTS_HI - COUNTS_LO)).astype(np.uint16)


def write_png(path, pix):
    """Write with Pillow, then read back and require the exact same values and PNG bit depth."""
    img = Image.fromarray(pix)  # uint8 -> 'L', uint16 -> 'I;16'
    assert img.mode == ("L" if pix.dtype == np.uint8 else "I;16"), img.mode
    img.save(path, format="PNG")
    with open(path, "rb") as f:
        head = f.read(33)
    assert head[12:16] == b"IHDR" and head[24] == pix.itemsize * 8 and head[25] == 0, "not gray PNG"
    with Image.open(path) as im:
        back = np.array(im)
    assert back.shape == pix.shape and np.array_equal(back.astype(np.int64), pix.astype(np.int64)), \
        f"{path}: PNG round trip changed pixel values"


def generate(out_dir, seed=DEFAULT_SEED):
    """Write all frames + frames.json into out_dir; return the sidecar dict."""
    os.makedirs(out_dir, exist_ok=True)
    meta = {"generator": "golden-tests/reference/frames.py", "seed": seed,
            "box_format": "x0,y0,x1,y1 in pixel-edge coordinates, x1/y1 exclusive",
            "target_units": "amplitude (peak) and background (median in box, before noise) are scene units: "
                            "0..1 maps linearly onto value_range", "frames": []}
    for index, (name, h, w, bits) in enumerate(FRAMES):
        rng = np.random.default_rng([seed, index])
        scene, targets = make_scene(h, w, rng)
        pix = quantize(add_sensor_noise(scene, rng), bits)
        write_png(os.path.join(out_dir, name), pix)
        vr = [0, 255] if bits == 8 else [COUNTS_LO, COUNTS_HI]
        meta["frames"].append({
            "file": name, "width": w, "height": h, "bit_depth": bits, "channels": 1,
            "value_range": vr, "min": int(pix.min()), "max": int(pix.max()),
            "pixels_sha256": hashlib.sha256(pix.astype("<u%d" % pix.itemsize).tobytes()).hexdigest(),
            "targets": targets,
        })
    text = json.dumps(meta, indent=1, sort_keys=True)
    text = re.sub(r"\[\s*([-0-9.,\s]+?)\s*\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)
    with open(os.path.join(out_dir, "frames.json"), "w") as f:
        f.write(text + "\n")
    return meta


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = ap.parse_args()
    meta = generate(args.out, args.seed)
    for fr in meta["frames"]:
        print(fr["file"], f'{fr["width"]}x{fr["height"]}', f'{fr["bit_depth"]}-bit',
              [(t["kind"], t["box"]) for t in fr["targets"]])


if __name__ == "__main__":
    main()
