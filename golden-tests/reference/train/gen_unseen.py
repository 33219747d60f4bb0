#!/usr/bin/env python3
"""A second, independent thermal-IR scene model, for testing only (issue 20).

The demo model is trained on gen_sequences.py. To measure how it does on frames it has never
seen the like of, this generator shares no code and no scene primitives with gen_sequences.py
or ../frames.py: its own noise (spectrally shaped Gaussian noise through the FFT), its own
scenes, its own optics and sensor model, its own target shapes.

  * scenes (one per frame, drawn uniformly): a sea horizon (wave texture growing towards the
    camera, a warm glint band), a city skyline (flat-roofed blocks with hot vents and lit
    windows, a warm haze above), a mountain ridge (two ridges, cold snow cap patches, forest
    texture), a low overcast (a nearly uniform warm sky with slow banding, no ground);
  * sky: a horizon-to-zenith gradient of a random direction (some scenes are colder at the
    horizon), cirrus streaks (anisotropic noise) of random strength;
  * optics: the scene and the targets are blurred by a Gaussian PSF (sigma 0.5-1.3 px);
    vignetting (cos^4-like fall-off, 0-18 %);
  * sensor: a low-frequency gain non-uniformity, row banding, a few dead and hot pixels,
    temporal noise (0.3-2.5 % of the range), 8-bit, or 16-bit counts with a random offset and
    span inside 20000..34000 (the demo model's window), white-hot or black-hot;
  * targets (0-4 per frame, 8 % of frames without any): a quadcopter (body + four rotor
    discs), a fixed-wing (a fuselage bar and a wing bar at a random heading) or a plain disc,
    2-20 px across, bright / faint / dark, some smeared by motion blur, mostly in the sky,
    some against the ground or the skyline; distractors: birds (flapping, elongated),
    sun glint specks on the sea, hot vents.

Boxes follow the spec's rule (section 9): the bounding box, in pixel-edge coordinates, of the
pixels where the target's rendered contribution (after the PSF and the motion blur, before the
noise) is at least 10 % of its peak contribution, clipped to the frame. Nothing occludes targets
here.

Deterministic: numpy PCG64 seeded by (seed, frame index).
Usage: python gen_unseen.py --out DIR [--seed 77] [--frames 120]
Writes DIR/unseen/*.png and DIR/unseen.json (COCO, category 1 "uav"; images carry `scene`,
`bit_depth`, `polarity` and the same as tags, plus `target_absent` when empty; annotations carry the
tags kind (bright / faint / dark), shape (quad / wing / disc) and `against_ground`).
"""
import argparse
import json
import os

import numpy as np
from PIL import Image

H, W = 512, 640
SCENES = ("sea", "city", "mountain", "overcast")


def shaped_noise(rng, h, w, beta, aniso=1.0):
    """Gaussian noise with a 1/f^beta amplitude spectrum (aniso > 1 stretches it along x), unit std."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :] * aniso
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spec = (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)) / f**beta
    spec[0, 0] = 0.0
    n = np.fft.irfft2(spec, s=(h, w))
    return n / (n.std() + 1e-12)


def gauss_blur(img, sigma):
    """Separable Gaussian blur through the FFT (periodic edges are far from the targets' scale)."""
    h, w = img.shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    k = np.exp(-2.0 * (np.pi * sigma) ** 2 * (fx * fx + fy * fy))
    return np.fft.irfft2(np.fft.rfft2(img) * k, s=(h, w))


def ridge(rng, w, base, amp, rough):
    x = np.arange(w, dtype=np.float64)
    y = np.full(w, base)
    for k in range(1, 7):
        y += amp / k**rough * np.sin(2 * np.pi * x * k / w * rng.uniform(0.5, 2.5) + rng.uniform(0, 6.3))
    return y


def make_scene(rng, kind):
    """Scene in 0..1 'temperature' units plus a mask of where a flying target is seen against the ground."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    hor = rng.uniform(0.3, 0.7) * H
    t = np.clip(yy / max(hor, 1.0), 0.0, 1.0)
    cold_horizon = rng.random() < 0.3
    sky = rng.uniform(0.08, 0.2) + rng.uniform(0.05, 0.2) * ((1 - t) if cold_horizon else t) ** 1.5
    sky = sky + rng.uniform(0.0, 0.05) * shaped_noise(rng, H, W, 1.6, aniso=rng.uniform(2.0, 6.0))
    scene = sky.copy()
    ground = np.zeros((H, W), dtype=bool)
    if kind == "sea":
        line = hor + 2.0 * np.sin(xx[0] / rng.uniform(40, 120))
        ground = yy >= line[None, :]
        depth = np.clip((yy - line[None, :]) / (H - hor + 1), 0, 1)
        waves = shaped_noise(rng, H, W, 1.2, aniso=rng.uniform(3.0, 8.0))
        sea = 0.32 + 0.1 * depth + (0.01 + 0.04 * depth) * waves
        glint_x = rng.uniform(0.2, 0.8) * W
        glint = np.exp(-((xx - glint_x) / rng.uniform(30, 90)) ** 2) * (waves > 1.3) * rng.uniform(0.1, 0.3)
        scene = np.where(ground, sea + glint, scene)
    elif kind == "city":
        sky_line = np.full(W, hor)
        x = 0
        while x < W:
            bw = int(rng.integers(15, 70))
            sky_line[x:x + bw] = hor - rng.uniform(0, 0.35) * hor
            x += bw
        ground = yy >= sky_line[None, :]
        facade = 0.45 + 0.015 * shaped_noise(rng, H, W, 1.0)
        win = (yy % 9 < 3) & (xx % 7 < 3) & (shaped_noise(rng, H, W, 0.5) > 0.8)  # lit windows
        facade = facade + 0.2 * win
        scene = np.where(ground, facade, scene)
        scene = scene + rng.uniform(0.0, 0.06) * np.exp(-np.clip(sky_line[None, :] - yy, 0, None) / 25.0) * ~ground
        for _ in range(int(rng.integers(2, 8))):  # hot vents on the roofs
            vx = int(rng.integers(5, W - 5))
            vy = int(min(max(sky_line[vx] + rng.uniform(1, 6), 0), H - 4))
            scene[vy:vy + 3, vx:vx + 3] += rng.uniform(0.2, 0.4)
    elif kind == "mountain":
        far = ridge(rng, W, hor - 0.15 * H, 0.08 * H, 1.2)
        near = ridge(rng, W, hor, 0.05 * H, 1.5)
        far_m = yy >= far[None, :]
        ground = yy >= near[None, :]
        forest = 0.36 + 0.05 * shaped_noise(rng, H, W, 0.8)
        snow = (shaped_noise(rng, H, W, 2.0) > 0.6) & (yy < far[None, :] + 30)
        scene = np.where(far_m, 0.28 - 0.12 * snow, scene)
        scene = np.where(ground, forest, scene)
        ground = far_m
    else:  # overcast: no ground in view, a warm, banded cloud deck
        scene = rng.uniform(0.3, 0.45) + 0.02 * shaped_noise(rng, H, W, 2.2, aniso=8.0)
    return scene, ground


def target_shape(rng, size):
    """A target's emission on a fine local grid (px units), centred; returns (stamp, half-size)."""
    kind = str(rng.choice(["quad", "wing", "disc"]))
    r = size / 2.0
    half = int(np.ceil(r)) + 6
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1].astype(np.float64)
    if kind == "disc" or size < 5:
        s = ((yy / max(r * rng.uniform(0.7, 1.0), 0.5)) ** 2 + (xx / max(r, 0.5)) ** 2 <= 1.0).astype(float)
        if s.sum() == 0:
            s[half, half] = 1.0
    elif kind == "quad":
        s = ((yy / (0.35 * r)) ** 2 + (xx / (0.35 * r)) ** 2 <= 1.0).astype(float)
        for dy in (-0.65, 0.65):
            for dx in (-0.65, 0.65):
                s = np.maximum(s, 0.7 * (((yy - dy * r) ** 2 + (xx - dx * r) ** 2) <= (0.3 * r) ** 2))
    else:
        th = rng.uniform(0, np.pi)
        u = xx * np.cos(th) + yy * np.sin(th)
        v = -xx * np.sin(th) + yy * np.cos(th)
        s = ((np.abs(u) <= r) & (np.abs(v) <= max(0.12 * r, 0.5))) | ((np.abs(v) <= 0.7 * r) & (np.abs(u + 0.1 * r) <= max(0.12 * r, 0.5)))
        s = s.astype(float)
    return s, half, kind


def render(rng, idx):
    kind = SCENES[int(rng.integers(0, len(SCENES)))]
    scene, ground = make_scene(rng, kind)
    psf = rng.uniform(0.5, 1.3)
    n_t = 0 if rng.random() < 0.08 else int(rng.choice([1, 1, 2, 2, 3, 4]))
    contrib = []
    for _ in range(n_t):
        size = float(np.exp(rng.uniform(np.log(2.0), np.log(20.0))))
        stamp, half, shape = target_shape(rng, size)
        polarity = str(rng.choice(["bright", "bright", "faint", "dark"]))
        amp = {"bright": rng.uniform(0.15, 0.5), "faint": rng.uniform(0.04, 0.08), "dark": -rng.uniform(0.1, 0.25)}[polarity]
        on_ground = rng.random() < 0.2 and ground.any()
        for _ in range(50):
            cx, cy = rng.uniform(10, W - 10), rng.uniform(10, H - 10)
            if ground[int(cy), int(cx)] == on_ground:
                break
        layer = np.zeros((H, W))
        x0, y0 = int(round(cx)) - half, int(round(cy)) - half
        ys, xs = slice(max(y0, 0), min(y0 + 2 * half + 1, H)), slice(max(x0, 0), min(x0 + 2 * half + 1, W))
        layer[ys, xs] = stamp[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0]
        if rng.random() < 0.2:  # motion blur: a box kernel along a random direction
            L = int(rng.integers(3, 9))
            ang = rng.uniform(0, np.pi)
            acc = np.zeros_like(layer)
            for k in range(L):
                acc += np.roll(np.roll(layer, int(round((k - L / 2) * np.sin(ang))), 0), int(round((k - L / 2) * np.cos(ang))), 1)
            layer = acc / L
        layer = gauss_blur(layer, psf)
        contrib.append((amp * layer, shape, polarity, on_ground, size))
    # distractors (not annotated): birds in the sky, glint specks, all through the same optics
    distract = np.zeros((H, W))
    for _ in range(int(rng.integers(0, 4))):
        bx, by = rng.uniform(0, W), rng.uniform(0, H * 0.5)
        yy, xx = np.mgrid[-6:7, -6:7].astype(np.float64)
        wing = ((np.abs(yy - 0.3 * np.abs(xx)) <= 0.8) & (np.abs(xx) <= rng.uniform(2, 6))).astype(float)
        x0, y0 = int(bx) - 6, int(by) - 6
        if 0 <= x0 < W - 13 and 0 <= y0 < H - 13:
            distract[y0:y0 + 13, x0:x0 + 13] += rng.uniform(0.08, 0.25) * wing
    scene = gauss_blur(scene + distract, psf)
    for c in contrib:
        scene = scene + c[0]
    vig = rng.uniform(0.0, 0.18)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    r2 = ((xx - W / 2) / (W / 2)) ** 2 + ((yy - H / 2) / (H / 2)) ** 2
    gainmap = (1 - vig * r2 / 2) * (1 + 0.02 * shaped_noise(rng, H, W, 3.0))
    img = scene * gainmap + 0.004 * rng.standard_normal(H)[:, None]
    img = img + rng.uniform(0.003, 0.025) * rng.standard_normal((H, W))
    bad = rng.integers(0, H * W, size=int(rng.integers(0, 12)))
    img.flat[bad] = rng.choice([0.0, 1.0], size=len(bad))
    img = np.clip(img, 0.0, 1.0)
    black_hot = rng.random() < 0.3
    if black_hot:
        img = 1.0 - img
    bits = 8 if rng.random() < 0.5 else 16
    if bits == 8:
        pix = np.round(img * 255).astype(np.uint8)
    else:
        lo = rng.uniform(20000, 23000)
        hi = rng.uniform(max(lo + 7000, 29000), 34000)
        pix = np.round(lo + img * (hi - lo)).astype(np.uint16)
    anns = []
    for layer, shape, pol, on_ground, size in contrib:
        a = np.abs(layer)
        peak = a.max()
        if peak <= 0:
            continue
        ys, xs = np.nonzero(a >= 0.1 * peak)
        anns.append(dict(bbox=[int(xs.min()), int(ys.min()), int(xs.max()) + 1 - int(xs.min()), int(ys.max()) + 1 - int(ys.min())],
                         shape=shape, kind=pol, against_ground=bool(on_ground)))
    return pix, anns, dict(scene=kind, bit_depth=bits, polarity="black_hot" if black_hot else "white_hot")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=77)
    ap.add_argument("--frames", type=int, default=120)
    a = ap.parse_args()
    d = os.path.join(a.out, "unseen")
    os.makedirs(d, exist_ok=True)
    coco = dict(info=dict(description="Gaze-DETR unseen scene model (test only)", generator="golden-tests/reference/train/gen_unseen.py",
                          seed=a.seed), images=[], annotations=[], categories=[dict(id=1, name="uav", supercategory="uav")])
    for i in range(a.frames):
        rng = np.random.default_rng([a.seed, i])
        pix, anns, info = render(rng, i)
        name = f"unseen_{i:03d}_{info['scene']}_{info['bit_depth']}bit.png"
        Image.fromarray(pix).save(os.path.join(d, name), format="PNG")
        im = dict(id=i + 1, file_name=name, width=W, height=H, **info)
        # image tags, so `gaze-detr eval` breaks the scores down by scene, polarity and bit depth
        im["attributes"] = [info["scene"], info["polarity"], f"{info['bit_depth']}bit"] + ([] if anns else ["target_absent"])
        coco["images"].append(im)
        for an in anns:
            x, y, w, h = an["bbox"]
            coco["annotations"].append(dict(id=len(coco["annotations"]) + 1, image_id=i + 1, category_id=1, bbox=[x, y, w, h],
                                            area=w * h, iscrowd=0,
                                            attributes=[an["kind"], an["shape"]] + (["against_ground"] if an["against_ground"] else []),
                                            shape=an["shape"], kind=an["kind"],
                                            against_ground=an["against_ground"]))
    with open(os.path.join(a.out, "unseen.json"), "w") as f:
        json.dump(coco, f)
    areas = np.array([x["area"] for x in coco["annotations"]])
    print(f"unseen: {len(coco['images'])} images, {len(areas)} boxes, area <100/100-400/>400: "
          f"{(areas < 100).sum()}/{((areas >= 100) & (areas <= 400)).sum()}/{(areas > 400).sum()}")


if __name__ == "__main__":
    main()
