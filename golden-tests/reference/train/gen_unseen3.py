"""Third, independent thermal-IR scene model: test frames for the small-UAV detector (test only).

Purpose
-------
Frames that no training run has seen, from a scene model written without
looking at the project's other two generators (the training generator and
the first "unseen" one) or at their images. Nothing here is meant for
training: it measures generalisation. Variety matters more than realism;
every frame draws its own scene, sensor and targets.

Usage
-----
    python gen_unseen3.py --out DIR [--seed 31337] [--frames 120]

Output
------
- ``DIR/unseen3/u3_{index:03d}_{scene}_{8bit|16bit}.png``: 640 x 512 single
  channel; about half 8-bit (PIL mode "L", after the camera's AGC) and half
  16-bit (uint16 raw counts, PIL "I;16"). 16-bit counts lie inside
  20000..34000 (the detector's fixed window) with a random offset and span
  per frame. White-hot: hotter = larger value; black-hot: the inverse.
- ``DIR/unseen3.json``: COCO. Images: ``id`` (1..N), ``file_name``, ``width``,
  ``height``, ``scene``, ``bit_depth`` (8/16), ``polarity``
  ("white_hot"/"black_hot"), ``attributes`` = [scene, polarity, "8bit"/"16bit"]
  (+ "target_absent"), and ``render`` (the drawn sensor/optics parameters,
  for diagnosis). Annotations: ``id``, ``image_id``, ``category_id`` 1,
  ``bbox`` [x, y, w, h] in integer pixel-edge coordinates, ``area`` = w*h,
  ``iscrowd`` 0, ``attributes`` = [kind, shape], ``kind`` (bright / faint /
  dark), ``shape``, plus ``occluded`` (partly behind a foreground occluder)
  and ``contrast_sigma`` (signed peak contribution / temporal noise std).
  One category: {"id": 1, "name": "uav", "supercategory": "uav"}.

Scene model (apparent temperature in degC, before the sensor)
-------------------------------------------------------------
A camera with a random vertical field of view (10-30 deg), horizon row
(often outside the frame), small roll and mild barrel/pincushion distortion
(the scene is drawn in distorted coordinates, so horizons and wires bend).
Sky: exponential profile from a horizon temperature a few K under the air
temperature to a zenith 10-55 K colder, with faint turbulence texture.
Scenes (round-robin over the frames, every parameter drawn per frame):

- ``clear_sky``: sky over low rolling hills and a sun-heated ground strip.
- ``cumulus``: sunlit cumulus (warmer than the sky, sharp edges, a warm rim
  on the sun side, flat bases), hill line; dark targets in front of clouds.
- ``powerline``: catenary wires (warm thin lines against the sky) and
  lattice pylons, tree line; wires and pylons occlude targets behind them.
- ``rooftops``: skyline of buildings (flat / pitched roofs, cold glass or
  warm lit windows, hot chimneys and exhaust vents, antennas), lamp posts.
- ``road``: elevated view down a road in perspective: sun-heated asphalt,
  lane marks, warm vehicles (hot engine, cold windscreen) down to 1-3 px,
  verges, lamp posts, a tree line at the horizon.
- ``hedgerow``: steep view of a field patchwork (per-field temperature and
  furrow texture, Voronoi fields in ground-plane coordinates), hedgerows,
  single trees with cool shadows; targets seen against the ground.
- ``coast``: sky, sea (cold, reflecting the sky, elongated wave texture,
  occasional glints), warm beach and a headland; boats as distractors.
- ``dusk``: night / dusk: a few K of contrast in the whole scene, warm lit
  windows and lamps, more noise after the AGC.
- ``contrail``: looking up into a hazy or clear sky with contrails (thin,
  spreading, broken) and thin cirrus.
- ``treeline``: a close forest edge high in the frame with branches reaching
  into the sky; targets partly behind tree tops.

Modifiers: drizzle / rain (near-lens streaks, lower contrast, higher noise,
about 12 % of frames), birds (single or flocks, warm against the sky: the
main distractor), insects close to the lens (large defocused discs or
streaks), all unlabelled.

Optics
------
One PSF per frame: Airy pattern (first-zero radius 0.6-1.3 px), or a defocus
pillbox (radius 0.8-3 px) convolved with an Airy pattern, or an Airy pattern
with a short camera-jitter line. The PSF is integrated over the pixel
aperture. Targets are rendered on a supersampled grid (x4 or x8), blurred
there with the PSF (and a microbolometer lag trail for moving targets:
exponential smear behind the target), then binned to pixels, so the
optics are exact at sub-pixel sizes.

Sensor
------
In this order: additive vignetting / narcissus (radial), slow non-uniformity
(low-frequency field), NUC residual blotches, column and row fixed-pattern
noise, temporal Gaussian noise (std = 0.4-3.5 % of the scene's robust range),
optional edge sharpening (unsharp mask: dark halos and ringing around hot
objects), then either
- 8-bit: histogram AGC (plateau-clipped equalisation blended with a linear
  percentile stretch, sometimes clipping the hottest pixels; the stretch
  keeps every labelled target's background off the clip points, and the
  equalisation share is lowered until each labelled target keeps at least
  half the grey levels a linear stretch would give it), or
- 16-bit: a linear map of the scene's robust range (widened to hold the
  labelled targets) into a random part of a random window inside
  20000..34000, clipped to that window,
then the palette (white- / black-hot) and a few defect pixels (stuck hot or
cold, sometimes a dead column segment).

Targets
-------
0-5 per frame (about 9 % of frames without any). Shapes: ``quad``, ``hexa``
(hot motors and battery as sub-blobs, cooler arms), ``fixed_wing`` (hot
engine point, cooler fuselage and wings), ``vtol`` (fixed wing + four lift
motors on booms), ``heli`` (fuselage, hot exhaust, tail boom, faint rotor
disc), seen from below / the side (random yaw, foreshortening), 1.5-20 px
across (log-uniform; boxes 2-22 px). Kinds: ``bright`` (peak 6-40 x the
temporal noise std, and at least 2.5-5 x the local clutter std of the
background), ``faint`` (2-4 x, only placed where the local clutter, plane
removed, is below the noise std: mostly the sky), ``dark`` (colder than the
warm cloud, ground, building or trees behind it, 4-15 x the noise and
2.5-5 x the clutter). The contrast is set on the blurred contribution, so
"2-4 x noise" is what the pixels show. Some are partly outside the frame,
some placed on the skyline of a tree, roof, pylon or wire and partly behind
it, some against clouds, tree lines, buildings or the ground.

Box rule (spec section 9)
-------------------------
Each target's contribution (its excess over the background it hides, after
occlusion, the lag trail and the PSF, before any sensor effect) is rendered
on its own. The box is the bounding box, in pixel-edge coordinates (x1, y1
exclusive), of the in-frame pixels whose |contribution| is at least 10 % of
the peak |contribution|, leaving out pixels that a foreground occluder
covers by half or more. Targets whose box would be under 2 px in either
side, whose contribution lies mostly outside the frame, or that are mostly
occluded are neither labelled nor rendered. Boxes of two targets never
overlap (they are placed apart). The sharpening halo and the AGC come after
the box rule, as the spec says.

Determinism
-----------
Frame i draws everything from ``np.random.default_rng([seed, i])``; the same
arguments give byte-identical PNGs and JSON.
"""

import argparse
import json
import math
import os

import numpy as np
from PIL import Image
from scipy import ndimage
from scipy.signal import fftconvolve
from scipy.special import j1

H, W = 512, 640
SCENES = (
    "clear_sky",
    "cumulus",
    "powerline",
    "rooftops",
    "road",
    "hedgerow",
    "coast",
    "dusk",
    "contrail",
    "treeline",
)
SHAPES = ("quad", "hexa", "fixed_wing", "vtol", "heli")
U16_LO, U16_HI = 20000, 34000


# ----------------------------------------------------------------------------- helpers


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _noise_grid(rng, cell, shape, order):
    """Random grid with knots every `cell` px, spline-upsampled to `shape`."""
    gh = max(2, int(math.ceil(shape[0] / cell)) + 2)
    gw = max(2, int(math.ceil(shape[1] / cell)) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    z = ndimage.zoom(g, (cell, cell), order=order, mode="nearest", grid_mode=False)
    z = z[: shape[0], : shape[1]]
    if z.shape != shape:
        z = np.pad(z, ((0, shape[0] - z.shape[0]), (0, shape[1] - z.shape[1])), mode="edge")
    return z


def fbm(rng, cell, octaves=4, persistence=0.5, shape=(H, W)):
    """Band-limited fractal noise, coarsest knot spacing `cell` px, unit std. Octaves coarser than
    8 px are summed at quarter resolution (cubic) and upsampled once (linear): the cost is then
    one full-size interpolation instead of one per octave."""
    q = 4
    qs = (shape[0] // q + 2, shape[1] // q + 2)
    low = np.zeros(qs, np.float32)
    full = np.zeros(shape, np.float32)
    amp = 1.0
    for _ in range(octaves):
        if cell >= 2 * q:
            low += amp * _noise_grid(rng, cell / q, qs, 3)
        else:
            full += amp * _noise_grid(rng, cell, shape, 1)
        amp *= persistence
        cell = max(1.0, cell / 2.0)
    out = full
    if low.any():
        out = out + ndimage.zoom(low, q, order=1, grid_mode=False)[: shape[0], : shape[1]]
    s = out.std()
    return out / (s if s > 0 else 1.0)


def profile1d(rng, xs, cells, amps):
    """1-D fractal profile sampled at xs (sum of linearly interpolated random knots)."""
    out = np.zeros_like(xs)
    for c, a in zip(cells, amps):
        n = int((xs[-1] - xs[0]) / c) + 3
        knots = rng.standard_normal(n)
        kx = xs[0] + (np.arange(n) - 1) * c
        # cosine interpolation: smooth but cheap
        t = (xs - kx[0]) / c
        i = np.clip(np.floor(t).astype(int), 0, n - 2)
        f = t - i
        f = (1 - np.cos(np.pi * f)) / 2
        out += a * (knots[i] * (1 - f) + knots[i + 1] * f)
    return out


def seg_cov(X, Y, x1, y1, x2, y2, w):
    """Antialiased coverage of a segment of width w (px) at points X, Y."""
    dx, dy = x2 - x1, y2 - y1
    L2 = dx * dx + dy * dy
    if L2 < 1e-9:
        d = np.hypot(X - x1, Y - y1)
    else:
        t = np.clip(((X - x1) * dx + (Y - y1) * dy) / L2, 0.0, 1.0)
        d = np.hypot(X - (x1 + t * dx), Y - (y1 + t * dy))
    return np.clip(w / 2.0 + 0.5 - d, 0.0, 1.0)


def draw_segments(cov, segs, w):
    """Max-composite a list of segments (image px) of width w into cov, each in its own bbox."""
    for x1, y1, x2, y2 in segs:
        r = w / 2.0 + 2
        c0 = max(0, int(math.floor(min(x1, x2) - r)))
        c1 = min(W, int(math.ceil(max(x1, x2) + r)) + 1)
        r0 = max(0, int(math.floor(min(y1, y2) - r)))
        r1 = min(H, int(math.ceil(max(y1, y2) + r)) + 1)
        if c0 >= c1 or r0 >= r1:
            continue
        yy, xx = np.mgrid[r0:r1, c0:c1].astype(np.float32) + 0.5
        np.maximum(cov[r0:r1, c0:c1], seg_cov(xx, yy, x1, y1, x2, y2, w), out=cov[r0:r1, c0:c1])


def over(T, cov, temp):
    """Composite a layer of temperature `temp` with coverage `cov` over T (in place)."""
    T *= 1.0 - cov
    T += cov * temp


# ----------------------------------------------------------------------------- shapes (targets and distractors)


def parts_for(rng, shape):
    """Body-frame parts of a shape, span about 1: (kind, params..., heat). Heat: relative, max 1."""
    P = []
    if shape in ("quad", "hexa"):
        n = 4 if shape == "quad" else 6
        rad = 0.42 if n == 4 else 0.45
        motor = rng.uniform(0.6, 1.0)
        batt = rng.uniform(0.4, 1.0)
        arm = rng.uniform(0.15, 0.35)
        ph = rng.uniform(0, 2 * np.pi / n) if n == 6 else np.pi / 4
        for k in range(n):
            a = ph + 2 * np.pi * k / n
            mx, my = rad * np.cos(a), rad * np.sin(a)
            P.append(("seg", 0.0, 0.0, mx, my, 0.06, arm))
            P.append(("ell", mx, my, 0.085, 0.085, 0.0, motor * rng.uniform(0.8, 1.0)))
            if rng.random() < 0.5:  # spinning prop disc: barely different from the sky
                P.append(("ell", mx, my, 0.2, 0.2, 0.0, 0.06))
        P.append(("ell", 0.0, 0.0, 0.17, 0.11, 0.0, batt))
        if rng.random() < 0.5:  # gimbal camera, cooler
            P.append(("ell", 0.0, 0.1, 0.06, 0.06, 0.0, 0.3))
    elif shape in ("fixed_wing", "vtol"):
        body = rng.uniform(0.25, 0.45)
        P.append(("ell", 0.0, 0.0, 0.36, 0.055, 0.0, body))  # fuselage along x
        wx = rng.uniform(-0.05, 0.1)
        P.append(("seg", wx, -0.5, wx, 0.5, 0.075, body * 0.8))  # wing
        P.append(("seg", -0.33, -0.14, -0.33, 0.14, 0.05, body * 0.8))  # tail plane
        if rng.random() < 0.5:
            P.append(("ell", 0.36, 0.0, 0.06, 0.05, 0.0, 1.0))  # tractor engine
        else:
            P.append(("ell", -0.3, 0.0, 0.06, 0.05, 0.0, 1.0))  # pusher engine
        if shape == "vtol":
            hover = rng.random() < 0.5
            mh = rng.uniform(0.7, 1.0) if hover else rng.uniform(0.2, 0.4)
            for by in (-0.26, 0.26):
                P.append(("seg", -0.2, by, 0.25, by, 0.035, body * 0.7))
                P.append(("ell", -0.2, by, 0.05, 0.05, 0.0, mh))
                P.append(("ell", 0.25, by, 0.05, 0.05, 0.0, mh))
    elif shape == "heli":
        P.append(("ell", 0.1, 0.0, 0.24, 0.11, 0.0, rng.uniform(0.35, 0.6)))
        P.append(("seg", -0.1, 0.0, -0.5, -0.02, 0.04, 0.3))
        P.append(("ell", -0.02, -0.05, 0.08, 0.05, 0.0, 1.0))  # exhaust
        P.append(("ell", 0.05, -0.12, 0.5, 0.03, 0.0, 0.12))  # rotor disc, seen edge-on
        P.append(("seg", -0.05, 0.14, 0.25, 0.14, 0.025, 0.25))  # skid
    elif shape == "bird":
        flap = rng.uniform(-0.35, 0.35)
        P.append(("ell", 0.0, 0.0, 0.2, 0.06, 0.0, 1.0))
        P.append(("ell", 0.2, -0.02, 0.05, 0.04, 0.0, 0.9))
        P.append(("seg", 0.0, 0.0, -0.05 + flap, -0.5, 0.08, 0.7))  # wings, swept by the flap phase
        P.append(("seg", 0.0, 0.0, -0.05 + flap, 0.5, 0.08, 0.7))
        P.append(("seg", -0.2, 0.0, -0.3, 0.0, 0.06, 0.6))
    return P


def render_parts(parts, U, V, dark=False):
    """Heat map of body-frame parts at body-frame points (U, V): frontmost = hottest (max)."""
    heat = np.zeros(U.shape, np.float32)
    for p in parts:
        k = p[0]
        if k == "ell":
            _, cx, cy, a, b, ang, h = p
            ca, sa = math.cos(ang), math.sin(ang)
            du, dv = U - cx, V - cy
            r = ((du * ca + dv * sa) / a) ** 2 + ((-du * sa + dv * ca) / b) ** 2
            m = r <= 1.0
        else:
            _, x1, y1, x2, y2, w, h = p
            dx, dy = x2 - x1, y2 - y1
            L2 = dx * dx + dy * dy
            t = np.clip(((U - x1) * dx + (V - y1) * dy) / max(L2, 1e-12), 0, 1)
            m = np.hypot(U - (x1 + t * dx), V - (y1 + t * dy)) <= w / 2.0
        if dark:
            h = 1.0 if h > 0.2 else 0.0  # a cold body: every solid part about as cold
            if h == 0.0:
                continue
        np.maximum(heat, np.where(m, h, 0.0).astype(np.float32), out=heat)
    return heat


def body_affine(rng, size):
    """Image-plane (px) -> body frame: random yaw, foreshortening, scale `size` px per body unit."""
    yaw = rng.uniform(0, 2 * np.pi)
    e = rng.uniform(0.25, 1.0)
    roll = rng.uniform(0, 2 * np.pi)
    R1 = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    R2 = np.array([[math.cos(roll), -math.sin(roll)], [math.sin(roll), math.cos(roll)]])
    M = R2 @ np.diag([1.0, e]) @ R1 * size  # body -> image
    return np.linalg.inv(M)


# ----------------------------------------------------------------------------- optics


def airy(r, r0):
    x = 3.8317 * np.maximum(r, 1e-6) / r0
    return (2 * j1(x) / x) ** 2


def make_psf(rng):
    """Per-frame PSF description; fine kernels are built per supersampling factor."""
    t = rng.random()
    r0 = rng.uniform(0.6, 1.3)
    if t < 0.5:
        return {"type": "airy", "r0": r0}
    if t < 0.8:
        return {"type": "defocus", "r0": rng.uniform(0.6, 0.9), "rd": rng.uniform(0.8, 3.0)}
    return {"type": "jitter", "r0": r0, "len": rng.uniform(1.0, 4.0), "ang": rng.uniform(0, np.pi)}


def psf_fine(psf, ss, trail=None):
    """PSF (optionally with a lag trail) on a grid of 1/ss px, normalised to sum 1."""
    ext = 3.2 * psf["r0"] + psf.get("rd", 0.0) + psf.get("len", 0.0) / 2 + 1.0
    if trail is not None:
        ext += trail[0] * 3.0
    n = int(math.ceil(ext * ss)) * 2 + 1
    c = (np.arange(n) - n // 2) / ss
    yy, xx = np.meshgrid(c, c, indexing="ij")
    k = airy(np.hypot(xx, yy), psf["r0"])
    k[np.hypot(xx, yy) > 3.2 * psf["r0"]] = 0.0
    if psf["type"] == "defocus":
        disc = np.clip(psf["rd"] - np.hypot(xx, yy) + 0.5 / ss, 0, 1)
        k = fftconvolve(k, disc, mode="same")
    elif psf["type"] == "jitter":
        ln = seg_cov(
            xx, yy, -psf["len"] / 2 * math.cos(psf["ang"]), -psf["len"] / 2 * math.sin(psf["ang"]),
            psf["len"] / 2 * math.cos(psf["ang"]), psf["len"] / 2 * math.sin(psf["ang"]), 0.0,
        )
        ln = np.maximum(ln, (np.hypot(xx, yy) < 0.6 / ss).astype(float))
        k = fftconvolve(k, ln, mode="same")
    if trail is not None:  # microbolometer lag: exponential smear behind the target
        L, ang = trail
        d = np.arange(0, 4 * L, 1.0 / ss)
        w = np.exp(-d / L)
        tk = np.zeros_like(k)
        px = np.round(n // 2 - d * math.cos(ang) * ss).astype(int)
        py = np.round(n // 2 - d * math.sin(ang) * ss).astype(int)
        ok = (px >= 0) & (px < n) & (py >= 0) & (py < n)
        np.add.at(tk, (py[ok], px[ok]), w[ok])
        k = fftconvolve(k, tk, mode="same")
    k = np.maximum(k, 0)
    return (k / k.sum()).astype(np.float32)


def psf_native(psf):
    """Native-pixel kernel for the background: the fine PSF integrated over each pixel."""
    ss = 4
    k = psf_fine(psf, ss)
    n = k.shape[0]
    m = int(math.ceil(n / ss / 2.0)) * 2 + 1  # odd native size
    pad = m * ss - n
    k = np.pad(k, ((pad // 2, pad - pad // 2), (pad // 2, pad - pad // 2)))
    # centre of the fine kernel must land on the centre of the native centre pixel
    kn = k.reshape(m, ss, m, ss).sum(axis=(1, 3))
    return kn / kn.sum()


# ----------------------------------------------------------------------------- geometry and scenes


def camera(rng, horizon_range):
    ppd = H / rng.uniform(10.0, 30.0)  # px per degree
    yh = rng.uniform(*horizon_range)
    slope = math.tan(math.radians(rng.uniform(-3.0, 3.0)))
    k1 = rng.uniform(-0.08, 0.04)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32) + 0.5
    cx, cy = W / 2, H / 2
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (cx * cx + cy * cy)
    X = cx + (xx - cx) * (1 + k1 * r2)
    Y = cy + (yy - cy) * (1 + k1 * r2)
    hl = yh + slope * (X - cx)
    d = Y - hl  # px below the horizon
    return {"X": X, "Y": Y, "d": d, "ppd": ppd, "yh": yh, "slope": slope, "k1": k1, "cx": cx}


def sky(rng, G, air, humid=False):
    Th = air - rng.uniform(1.0, 8.0)
    Tz = air - (rng.uniform(10, 25) if humid else rng.uniform(25, 55))
    e0 = rng.uniform(4.0, 15.0)
    elev = np.maximum(-G["d"], 0) / G["ppd"]
    T = Tz + (Th - Tz) * np.exp(-elev / e0)
    T += fbm(rng, 120, 3) * rng.uniform(0.03, 0.3)
    return T.astype(np.float32), Th


def horizon_profile(rng, G, amp_px, cells=(160, 60, 20)):
    xs = np.arange(-80, W + 80, 0.5, dtype=np.float64)
    p = profile1d(rng, xs, cells, [amp_px, amp_px * 0.4, amp_px * 0.12])
    p = p - p.min()
    return np.interp(G["X"], xs, p).astype(np.float32)


def treeline_profile(rng, G, height, density=1.0, conifer=0.5, crown=None):
    """Canopy height above the horizon: crowns (semicircles or conifer triangles) of size `crown` px."""
    xs = np.arange(-80, W + 80, 0.5, dtype=np.float64)
    crown = height if crown is None else min(crown, height)
    n = int(density * (W + 160) / max(3.0, crown * 0.5)) + 1
    cx = rng.uniform(-80, W + 80, n)
    r = np.maximum(rng.uniform(0.25, 0.6, n) * crown, 1.5)
    h = (height - crown) * rng.uniform(0.85, 1.0, n) + rng.uniform(0.5, 1.0, n) * crown
    con = rng.random(n) < conifer
    dx = np.abs(xs[:, None] - cx[None, :])
    semi = h - r + np.sqrt(np.maximum(r * r - dx * dx, 0.0))
    semi[dx > r] = -1e9
    tri = h * (1 - dx / (r * 0.7))
    tri[dx > r * 0.7] = -1e9
    crowns = np.where(con[None, :], tri, semi)
    prof = np.maximum(crowns.max(axis=1), (height - crown) * 0.8)  # a closed canopy under the crowns
    prof += np.abs(profile1d(rng, xs, (3.0, 1.5), (0.6, 0.4)))  # ragged leaves
    return np.interp(G["X"], xs, prof).astype(np.float32)


def ground_temp(rng, G, air, warm=(0.0, 12.0), tex=(0.5, 3.0)):
    Tg = air + rng.uniform(*warm)
    T = Tg + fbm(rng, rng.uniform(30, 120), 5) * rng.uniform(*tex)
    # distance haze: near the horizon the ground fades to the horizon sky / air temperature
    near = np.clip(G["d"], 0, None)
    haze = np.exp(-near / rng.uniform(15, 80))
    return (T * (1 - haze) + (air - 1.0) * haze).astype(np.float32)


def base_sky_ground(rng, G, air, humid=False, hills=True):
    Ts, Th = sky(rng, G, air, humid)
    T = Ts.copy()
    hp = horizon_profile(rng, G, rng.uniform(3, 30)) if hills else np.zeros_like(T)
    ground = smoothstep(G["d"] + hp + 0.5)
    Tg = ground_temp(rng, G, air)
    over(T, ground, Tg)
    return T, ground, hp, Th


def add_clouds(rng, G, T, air, cover, warm_rim=True):
    """Cumulus: thresholded fractal field, flat bases, sharp edges, warm sun-side rim."""
    f = fbm(rng, rng.uniform(90, 220), 6, 0.55)
    th = np.quantile(f, 1 - cover)
    soft = rng.uniform(0.02, 0.15)
    m = ndimage.gaussian_filter(smoothstep((f - th) / soft), 0.7)
    # flat bases: clouds sit above a base line in the sky
    base = G["d"] + rng.uniform(10, 120)
    m *= smoothstep(-base / 6.0)
    elev = np.maximum(-G["d"], 0) / G["ppd"]
    Tc = air - rng.uniform(2, 15) - elev * rng.uniform(0.05, 0.3) + fbm(rng, 25, 3) * rng.uniform(0.3, 1.5)
    Tc += (f - th) * rng.uniform(0.5, 3.0)  # thicker = warmer
    if warm_rim:
        ang = rng.uniform(0, 2 * np.pi)
        sm = ndimage.gaussian_filter(m, 2.0)
        gy, gx = np.gradient(sm)
        rim = np.clip(-(gx * math.cos(ang) + gy * math.sin(ang)), 0, None) * 4
        Tc += rim * rng.uniform(1, 6)
    over(T, m.astype(np.float32), Tc.astype(np.float32))
    return m


def trees_layer(rng, G, T, air, height, density=1.0, offset=0.0, crown=None):
    prof = treeline_profile(rng, G, height, density, rng.uniform(0, 1), crown)
    cov = np.clip(G["d"] + offset + prof + 0.5, 0, 1)
    Tt = air + rng.uniform(-2.5, 2.5) + fbm(rng, max(4, height / 2), 3) * rng.uniform(0.4, 1.5)
    Tt += np.clip(G["d"] + offset, 0, None) / max(height, 1) * rng.uniform(-1, 1)
    over(T, cov.astype(np.float32), Tt.astype(np.float32))
    return cov


def scene_clear_sky(rng, G, air):
    T, ground, _, _ = base_sky_ground(rng, G, air, humid=rng.random() < 0.4)
    return T, np.zeros_like(T), 1 - ground, ground


def scene_cumulus(rng, G, air):
    T, ground, _, _ = base_sky_ground(rng, G, air)
    m = add_clouds(rng, G, T, air, rng.uniform(0.15, 0.6))
    return T, np.zeros_like(T), (1 - ground) * (1 - m), np.maximum(m, ground)


def catenary_segments(x0, x1, ya, yb, sag, n=40):
    xs = np.linspace(x0, x1, n)
    t = (xs - x0) / (x1 - x0)
    ys = ya + (yb - ya) * t + sag * 4 * t * (t - 1) * -1
    return [(xs[i], ys[i], xs[i + 1], ys[i + 1]) for i in range(n - 1)]


def pylon_segments(xb, yb, height, width):
    """Lattice tower: tapered legs, cross arms, X bracing (image px)."""
    segs = []
    top = yb - height
    wt = width * 0.25
    segs.append((xb - width / 2, yb, xb - wt / 2, top))
    segs.append((xb + width / 2, yb, xb + wt / 2, top))
    levels = 7
    for i in range(levels):
        f0, f1 = i / levels, (i + 1) / levels
        y0, y1 = yb - height * f0, yb - height * f1
        w0 = width + (wt - width) * f0
        w1 = width + (wt - width) * f1
        segs.append((xb - w0 / 2, y0, xb + w1 / 2, y1))
        segs.append((xb + w0 / 2, y0, xb - w1 / 2, y1))
        segs.append((xb - w1 / 2, y1, xb + w1 / 2, y1))
    for a in (0.05, 0.25):
        ya = top + height * a
        segs.append((xb - width * 1.1, ya, xb + width * 1.1, ya))
        segs.append((xb - width * 1.1, ya, xb - width * 1.1, ya + height * 0.04))
        segs.append((xb + width * 1.1, ya, xb + width * 1.1, ya + height * 0.04))
    return segs, top


def scene_powerline(rng, G, air):
    T, ground, _, _ = base_sky_ground(rng, G, air, humid=rng.random() < 0.3)
    trees = trees_layer(rng, G, T, air, rng.uniform(8, 40), offset=rng.uniform(0, 10))
    occ = np.zeros_like(T)
    tops = []
    npyl = rng.integers(1, 3)
    for _ in range(npyl):
        xb = rng.uniform(40, W - 40)
        yb = float(G["yh"] + rng.uniform(20, 200))
        height = rng.uniform(150, 420)
        segs, top = pylon_segments(xb, yb, height, height * rng.uniform(0.12, 0.2))
        draw_segments(occ, segs, rng.uniform(1.0, 2.5))
        tops.append((xb, top, height))
    wires = np.zeros_like(T)
    xb, top, height = tops[0]
    for j in range(rng.integers(2, 7)):
        ya = top + height * (0.05 if j % 2 == 0 else 0.25) + rng.uniform(-3, 3)
        span = rng.uniform(300, 900)
        x0 = xb - span if rng.random() < 0.5 else xb
        x0 = min(x0, -20)
        x1 = max(xb + span, W + 20)
        draw_segments(wires, catenary_segments(x0, x1, ya, ya + rng.uniform(-40, 40), rng.uniform(10, 90)),
                      rng.uniform(0.6, 2.0))
    wire_T = air + rng.uniform(-2, 6)
    over(T, wires, np.float32(wire_T))
    over(T, occ, np.float32(air + rng.uniform(-3, 8)))
    occ = np.maximum(occ, wires)
    fg = np.maximum(ground, trees)
    return T, occ, (1 - fg) * (1 - occ), fg


def scene_rooftops(rng, G, air, night=False):
    T, ground, _, _ = base_sky_ground(rng, G, air, hills=False)
    occ = np.zeros_like(T)
    X, Y = G["X"], G["Y"]
    base = G["yh"] + rng.uniform(0, 60)
    x = -20.0
    hot_pts = []
    while x < W + 20:
        bw = rng.uniform(30, 160)
        bh = rng.uniform(30, 300)
        top = base - bh
        m = (X >= x) & (X < x + bw) & (Y >= top)
        if rng.random() < 0.35:  # pitched roof
            ph = rng.uniform(5, 40)
            xc = x + bw / 2
            m |= (X >= x) & (X < x + bw) & (Y >= top - ph * (1 - np.abs(X - xc) / (bw / 2)))
        mf = m.astype(np.float32)
        Tb = air + rng.uniform(-2, 10) + fbm(rng, 40, 2) * 0.4
        if night:
            Tb = air + rng.uniform(0, 4) + fbm(rng, 40, 2) * 0.2
        over(T, mf, Tb.astype(np.float32))
        # windows: cold glass by day (reflects the sky), warm when lit
        ww, wh = rng.uniform(4, 12), rng.uniform(5, 14)
        gx, gy = ww * rng.uniform(1.6, 2.5), wh * rng.uniform(1.5, 2.2)
        inwin = (np.mod(X - x - 3, gx) < ww) & (np.mod(Y - top - 4, gy) < wh) & (X < x + bw - 3) & (Y > top + 4)
        lit = fbm(rng, 30, 1) > (0.3 if night else 1.2)
        wT = np.where(lit, air + rng.uniform(4, 12), air - rng.uniform(3, 15))
        over(T, (inwin & m).astype(np.float32), wT.astype(np.float32))
        occ = np.maximum(occ, mf)
        # chimneys / vents (hot spots) and antennas
        for _ in range(rng.integers(0, 3)):
            hx = x + rng.uniform(0.1, 0.9) * bw
            hot_pts.append((hx, top - rng.uniform(1, 6), rng.uniform(2, 6), air + rng.uniform(10, 45)))
        if rng.random() < 0.3:
            ax = x + rng.uniform(0.1, 0.9) * bw
            ah = rng.uniform(15, 70)
            a = np.zeros_like(T)
            segs = [(ax, top, ax, top - ah)]
            for k in range(rng.integers(0, 4)):
                yy = top - ah * rng.uniform(0.4, 1.0)
                segs.append((ax - ah * 0.15, yy, ax + ah * 0.15, yy))
            draw_segments(a, segs, rng.uniform(0.8, 1.6))
            over(T, a, np.float32(air + rng.uniform(-4, 3)))
            occ = np.maximum(occ, a)
        x += bw + rng.uniform(-5, 25)
    for hx, hy, r, ht in hot_pts:
        c = np.clip(r - np.hypot(X - hx, Y - hy) + 0.5, 0, 1).astype(np.float32)
        over(T, c, np.float32(ht))
    add_lamps(rng, G, T, occ, air, rng.integers(0, 4), night)
    return T, occ, (1 - ground) * (1 - occ), np.maximum(occ, ground)


def add_lamps(rng, G, T, occ, air, n, night):
    for _ in range(n):
        x = rng.uniform(10, W - 10)
        yb = rng.uniform(H * 0.6, H + 40)
        h = rng.uniform(60, 250)
        a = np.zeros_like(T)
        draw_segments(a, [(x, yb, x, yb - h), (x, yb - h, x + h * 0.12, yb - h)], max(1.0, h / 80))
        over(T, a, np.float32(air + rng.uniform(-2, 2)))
        np.maximum(occ, a, out=occ)
        c = np.clip(h / 40 - np.hypot(G["X"] - x - h * 0.12, G["Y"] - yb + h) + 0.5, 0, 1).astype(np.float32)
        over(T, c, np.float32(air + (rng.uniform(15, 40) if night else rng.uniform(2, 8))))


def stamp_shape(rng, T, shape, cx, cy, size, temp_fn, ss=4):
    """Paint a shape (distractor) into T at native resolution with supersampled coverage."""
    parts = parts_for(rng, shape)
    Minv = body_affine(rng, size)
    hp = int(math.ceil(size * 0.8)) + 2
    x0, y0 = int(math.floor(cx)) - hp, int(math.floor(cy)) - hp
    n = 2 * hp + 1
    f = (np.arange(n * ss) + 0.5) / ss
    yy, xx = np.meshgrid(y0 + f - cy, x0 + f - cx, indexing="ij")
    U = Minv[0, 0] * xx + Minv[0, 1] * yy
    V = Minv[1, 0] * xx + Minv[1, 1] * yy
    heat = render_parts(parts, U, V)
    cov = (heat > 0).astype(np.float32).reshape(n, ss, n, ss).mean(axis=(1, 3))
    hn = heat.reshape(n, ss, n, ss).mean(axis=(1, 3))
    r0, r1, c0, c1 = max(0, y0), min(H, y0 + n), max(0, x0), min(W, x0 + n)
    if r0 >= r1 or c0 >= c1:
        return
    sl = (slice(r0 - y0, r1 - y0), slice(c0 - x0, c1 - x0))
    tgt = T[r0:r1, c0:c1]
    cv = cov[sl]
    tv = temp_fn(np.where(cv > 0, hn[sl] / np.maximum(cv, 1e-6), 0))
    tgt *= 1 - cv
    tgt += cv * tv


def ground_plane(G):
    d = np.maximum(G["d"], 0.5)
    u = (G["X"] - G["cx"]) / d
    v = 1.0 / d
    return u, v


def scene_road(rng, G, air):
    T, ground, _, _ = base_sky_ground(rng, G, air, hills=rng.random() < 0.5)
    trees = trees_layer(rng, G, T, air, rng.uniform(4, 25), offset=rng.uniform(0, 6))
    u, v = ground_plane(G)
    u0, k, hw = rng.uniform(-1.0, 1.0), rng.uniform(-60, 60), rng.uniform(0.25, 0.6)
    uc = u - u0 - k * v
    road = (np.abs(uc) < hw) & (G["d"] > 0.5)
    Tr = air + rng.uniform(3, 18) + fbm(rng, 20, 3) * 0.5
    near = np.exp(-np.clip(G["d"], 0, None) / 40.0)
    Tr = Tr * (1 - near) + (air - 1) * near
    over(T, road.astype(np.float32), Tr.astype(np.float32))
    mark = road & (np.abs(uc) < 0.015) & (np.mod(v * 400, 2.0) < 1.0)
    over(T, mark.astype(np.float32), Tr - rng.uniform(1, 4))
    # vehicles: warm, hot engine at one end, cold windscreen; far ones are a few px
    ys, xs = np.nonzero(road)
    nveh = rng.integers(1, 8) if len(ys) else 0
    if nveh:
        wsel = 1.0 / np.maximum(G["d"][ys, xs], 1.0) ** 1.5  # favour distant (small) vehicles
        wsel /= wsel.sum()
    for _ in range(nveh):
        i = rng.choice(len(ys), p=wsel)
        dd = max(float(G["d"][ys[i], xs[i]]), 1.0)
        size = dd * rng.uniform(0.06, 0.15)
        if size < 1.0:
            continue
        eng = air + rng.uniform(15, 45)
        body = air + rng.uniform(2, 10)
        stamp_vehicle(rng, T, xs[i] + 0.5, ys[i] + 0.5, size, body, eng, air)
    occ = np.zeros_like(T)
    add_lamps(rng, G, T, occ, air, rng.integers(0, 4), False)
    fg = np.maximum(ground, trees)
    return T, occ, (1 - fg) * (1 - occ), fg


def stamp_vehicle(rng, T, cx, cy, size, body, eng, air):
    """Rectangle body (roughly along the road), hot end, cold windscreen; supersampled."""
    ss = 4
    hp = int(math.ceil(size)) + 2
    x0, y0 = int(math.floor(cx)) - hp, int(math.floor(cy)) - hp
    n = 2 * hp + 1
    f = (np.arange(n * ss) + 0.5) / ss
    yy, xx = np.meshgrid(y0 + f - cy, x0 + f - cx, indexing="ij")
    ang = rng.uniform(-0.4, 0.4) + (np.pi / 2 if rng.random() < 0.6 else 0)
    a = xx * math.cos(ang) + yy * math.sin(ang)
    b = -xx * math.sin(ang) + yy * math.cos(ang)
    L, Wd = size, size * rng.uniform(0.4, 0.6)
    m = (np.abs(a) < L / 2) & (np.abs(b) < Wd / 2)
    t = np.where(m, body, 0.0)
    t = np.where(m & (a > L * 0.3), eng, t)
    t = np.where(m & (a > 0.05 * L) & (a < 0.25 * L), air - rng.uniform(5, 15), t)
    cov = m.astype(np.float32).reshape(n, ss, n, ss).mean(axis=(1, 3))
    tn = t.reshape(n, ss, n, ss).mean(axis=(1, 3))
    r0, r1, c0, c1 = max(0, y0), min(H, y0 + n), max(0, x0), min(W, x0 + n)
    if r0 >= r1 or c0 >= c1:
        return
    sl = (slice(r0 - y0, r1 - y0), slice(c0 - x0, c1 - x0))
    cv = cov[sl]
    tv = np.where(cv > 0, tn[sl] / np.maximum(cv, 1e-6), 0)
    T[r0:r1, c0:c1] = T[r0:r1, c0:c1] * (1 - cv) + cv * tv


def scene_hedgerow(rng, G, air):
    T, ground, _, _ = base_sky_ground(rng, G, air, hills=True)
    u, v = ground_plane(G)
    below = G["d"] > 0.5
    ys, xs = np.nonzero(below)
    occ = np.zeros_like(T)
    if len(ys) > 100:
        ns = int(rng.integers(12, 40))
        pick = rng.integers(len(ys), size=ns)
        su, sv = u[ys[pick], xs[pick]], v[ys[pick], xs[pick]]
        vs = rng.uniform(2, 6)  # depth squeeze: fields are wider than deep in the image
        du = u[..., None] - su
        dv = (v[..., None] - sv) * vs * (W / 2)
        dist = np.sqrt(du * du + dv * dv)
        order = np.argsort(dist, axis=-1)[..., :2]
        idx = order[..., 0]
        d1 = np.take_along_axis(dist, order[..., :1], -1)[..., 0]
        d2 = np.take_along_axis(dist, order[..., 1:2], -1)[..., 0]
        base = air + rng.uniform(-3, 14, ns)
        theta = rng.uniform(0, np.pi, ns)
        period = rng.uniform(0.02, 0.08, ns)
        amp = rng.uniform(0.0, 2.0, ns)
        uu, vv = u, v * vs * (W / 2)
        rows = np.sin(2 * np.pi * (uu * np.cos(theta[idx]) + vv * np.sin(theta[idx])) / period[idx])
        Tf = base[idx] + amp[idx] * rows + fbm(rng, 60, 4) * 0.8
        near = np.exp(-np.clip(G["d"], 0, None) / 30.0)
        Tf = Tf * (1 - near) + (air - 1) * near
        over(T, (below & (G["d"] > 0)).astype(np.float32) * ground, Tf.astype(np.float32))
        hedge_w = rng.uniform(0.02, 0.06) * (1 + 0.5 * fbm(rng, 15, 2))
        hedge = smoothstep(((d2 - d1) - hedge_w) / -0.01) * below
        Th = air + rng.uniform(-3, 1) + fbm(rng, 6, 2) * 0.7
        over(T, hedge.astype(np.float32), Th.astype(np.float32))
        # single trees with a cool shadow on the away-from-sun side
        sa = rng.uniform(0, 2 * np.pi)
        for _ in range(rng.integers(0, 12)):
            i = rng.integers(len(ys))
            dd = float(G["d"][ys[i], xs[i]])
            r = max(1.0, dd * rng.uniform(0.01, 0.03))
            x, y = xs[i] + 0.5, ys[i] + 0.5
            sh = np.clip(r * 1.2 - np.hypot(G["X"] - x - 1.5 * r * math.cos(sa), G["Y"] - y - 1.5 * r * math.sin(sa)),
                         0, 1).astype(np.float32)
            over(T, sh * 0.7, np.float32(air - rng.uniform(1, 6)))
            c = np.clip(r - np.hypot(G["X"] - x, G["Y"] - y) + 0.5, 0, 1).astype(np.float32)
            over(T, c, np.float32(air + rng.uniform(-2, 2)))
    return T, occ, 1 - ground, ground


def scene_coast(rng, G, air):
    Ts, Th = sky(rng, G, air, humid=rng.random() < 0.5)
    T = Ts.copy()
    X, Y, d = G["X"], G["Y"], G["d"]
    sea = smoothstep(d + 0.5)
    # sea: reflects the sky (colder away from the horizon), long wave texture
    wave = ndimage.zoom(rng.standard_normal((80, 12)).astype(np.float32), (H / 80 + 0.01, W / 12 + 0.1), order=3)
    wave = wave[:H, :W]
    wave = wave + 0.5 * fbm(rng, 8, 2)
    dep = np.clip(d, 0, None) / G["ppd"]
    Tsea = Th - rng.uniform(0, 3) - dep * rng.uniform(0.1, 0.6) + wave * rng.uniform(0.1, 0.8)
    glint = (fbm(rng, 3, 1) > rng.uniform(2.5, 3.5)) & (d > 2)
    Tsea = np.where(glint, Tsea + rng.uniform(2, 8), Tsea)
    over(T, sea.astype(np.float32), Tsea.astype(np.float32))
    # beach at the bottom and a headland on one side
    xs = np.arange(-80, W + 80, 0.5, dtype=np.float64)
    beach_y = np.interp(X, xs, H - rng.uniform(-40, 120) + profile1d(rng, xs, (200, 50), (15, 4)))
    beach = smoothstep(Y - beach_y + 0.5)
    Tb = air + rng.uniform(3, 20) + fbm(rng, 20, 3) * 1.0
    over(T, beach.astype(np.float32), Tb.astype(np.float32))
    side = rng.random() < 0.5
    hx = rng.uniform(0.1, 0.5) * W
    xx = (X if side else W - X)
    hh = np.clip(hx - xx, 0, None) * rng.uniform(0.2, 0.8) + np.abs(profile1d(rng, xs, (40, 10), (6, 2)))[0]
    head = smoothstep(d + hh * (xx < hx) + 0.5) * (xx < hx + 2)
    Thd = air + rng.uniform(0, 12) + fbm(rng, 15, 3) * 1.5
    over(T, head.astype(np.float32), Thd.astype(np.float32))
    # boats: warm hull, hot engine
    ys_, xs_ = np.nonzero((sea > 0.5) & (head < 0.5) & (beach < 0.5) & (d > 3))
    for _ in range(rng.integers(0, 4) if len(ys_) else 0):
        i = rng.integers(len(ys_))
        size = max(1.5, float(d[ys_[i], xs_[i]]) * rng.uniform(0.05, 0.2))
        stamp_vehicle(rng, T, xs_[i] + 0.5, ys_[i] + 0.5, size, air + rng.uniform(0, 6), air + rng.uniform(10, 40), air)
    occ = np.zeros_like(T)
    warm = np.maximum(beach, head)
    return T, occ, 1 - np.maximum(sea, warm), np.maximum(warm, sea)


def scene_dusk(rng, G, air):
    Ts, Th = sky(rng, G, air, humid=True)
    # at night the sky-ground contrast collapses
    T = Th + (Ts - Th) * rng.uniform(0.1, 0.35)
    ground = smoothstep(G["d"] + horizon_profile(rng, G, rng.uniform(2, 15)) + 0.5)
    over(T, ground, (air - 1 + fbm(rng, 60, 4) * rng.uniform(0.2, 0.8)).astype(np.float32))
    occ = np.zeros_like(T)
    fg = ground.copy()
    if rng.random() < 0.5:
        Tr, o, _, f2 = scene_rooftops(rng, G, air, night=True)
        T = np.where(o > 0, Tr, T).astype(np.float32)
        occ = o
        fg = np.maximum(fg, o)
    else:
        trees = trees_layer(rng, G, T, air, rng.uniform(6, 40))
        fg = np.maximum(fg, trees)
        add_lamps(rng, G, T, occ, air, rng.integers(1, 5), True)
    return T, occ, (1 - fg) * (1 - occ), fg


def scene_contrail(rng, G, air):
    Ts, Th = sky(rng, G, air, humid=rng.random() < 0.5)
    T = Ts.copy()
    X, Y = G["X"], G["Y"]
    cir = fbm(rng, 150, 5, 0.6)
    cir = np.clip(cir - rng.uniform(0.5, 1.5), 0, None)
    T += cir * rng.uniform(0.5, 3.0)
    for _ in range(rng.integers(1, 5)):
        ang = rng.uniform(0, np.pi)
        px, py = rng.uniform(0, W), rng.uniform(0, H)
        nx, ny = -math.sin(ang), math.cos(ang)
        curv = rng.uniform(-4e-4, 4e-4)
        along = (X - px) * math.cos(ang) + (Y - py) * math.sin(ang)
        dist = (X - px) * nx + (Y - py) * ny + curv * along * along
        width = rng.uniform(1.0, 10.0)
        spread = 1 + np.clip(along, 0, None) / rng.uniform(100, 600)
        prof = np.exp(-0.5 * (dist / (width * spread)) ** 2) / spread
        breaks = smoothstep(profile1d(rng, np.arange(-900, 900, 1.0), (250, 60), (1.0, 0.3))[
            np.clip(along.astype(int) + 900, 0, 1799)] + 1.2)
        T += (prof * breaks * rng.uniform(0.5, 4.0)).astype(np.float32)
    ground = np.zeros_like(T)
    if G["yh"] < H:
        ground = smoothstep(G["d"] + horizon_profile(rng, G, rng.uniform(2, 20)) + 0.5)
        over(T, ground, ground_temp(rng, G, air))
    return T, np.zeros_like(T), 1 - ground, ground


def scene_treeline(rng, G, air):
    T, ground, _, _ = base_sky_ground(rng, G, air, hills=False)
    height = rng.uniform(60, 250)
    trees = trees_layer(rng, G, T, air, height, density=rng.uniform(0.8, 1.6), crown=rng.uniform(12, 60))
    # bare branches reaching into the sky: thin, near air temperature, occluding
    br = np.zeros_like(T)
    ys, xs = np.nonzero((trees > 0.5) & (np.roll(trees, 3, axis=0) < 0.5))
    segs = []
    for _ in range(rng.integers(0, 25) if len(ys) else 0):
        i = rng.integers(len(ys))
        x, y = xs[i] + 0.5, ys[i] + 0.5
        for _ in range(3):
            a = rng.uniform(-np.pi * 0.9, -np.pi * 0.1)
            ln = rng.uniform(5, 40)
            x2, y2 = x + ln * math.cos(a), y + ln * math.sin(a)
            segs.append((x, y, x2, y2))
            x, y = x2, y2
    draw_segments(br, segs, rng.uniform(0.7, 2.0))
    over(T, br, np.float32(air + rng.uniform(-3, 1)))
    fg = np.maximum(trees, ground)
    occ = np.maximum(trees, br)
    return T, occ, (1 - fg) * (1 - br), fg


SCENE_FN = {
    "clear_sky": (scene_clear_sky, (-200, 560)),
    "cumulus": (scene_cumulus, (250, 620)),
    "powerline": (scene_powerline, (330, 520)),
    "rooftops": (scene_rooftops, (380, 560)),
    "road": (scene_road, (-80, 140)),
    "hedgerow": (scene_hedgerow, (-400, 60)),
    "coast": (scene_coast, (150, 380)),
    "dusk": (scene_dusk, (300, 520)),
    "contrail": (scene_contrail, (380, 1200)),
    "treeline": (scene_treeline, (420, 600)),
}


# ----------------------------------------------------------------------------- modifiers (distractors)


def add_rain(rng, T, R):
    layer = np.zeros_like(T)
    ang = rng.uniform(-0.4, 0.4) + np.pi / 2
    n = int(rng.integers(200, 1500))
    segs = []
    for _ in range(n):
        x, y = rng.uniform(0, W), rng.uniform(0, H)
        ln = rng.uniform(4, 25)
        segs.append((x, y, x + ln * math.cos(ang), y + ln * math.sin(ang)))
    draw_segments(layer, segs, 1.0)
    layer = ndimage.gaussian_filter(layer, rng.uniform(0.7, 1.5))
    T -= layer * R * rng.uniform(0.01, 0.04)


def add_insects(rng, T, G, amp):
    for _ in range(rng.integers(1, 3)):
        x, y, r = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(8, 40)
        dist = np.hypot(G["X"] - x, G["Y"] - y)
        if rng.random() < 0.7:
            disc = smoothstep((r - dist) / 3.0)
        else:  # flew through the exposure: a defocused streak
            a = rng.uniform(0, np.pi)
            ln = rng.uniform(20, 80)
            m = np.zeros_like(T)
            draw_segments(m, [(x, y, x + ln * math.cos(a), y + ln * math.sin(a))], r * 0.8)
            disc = ndimage.gaussian_filter(m, 3.0)
        T += (disc * amp * rng.choice([-1, 1]) * rng.uniform(0.5, 1.0)).astype(np.float32)


def add_birds(rng, T, sky_mask, amp):
    ys, xs = np.nonzero(sky_mask > 0.9)
    if len(ys) == 0:
        return
    flock = rng.random() < 0.4
    n = int(rng.integers(3, 12)) if flock else 1
    i = rng.integers(len(ys))
    fx, fy = xs[i], ys[i]
    for _ in range(n):
        x = fx + (rng.normal(0, 40) if flock else 0) + 0.5
        y = fy + (rng.normal(0, 20) if flock else 0) + 0.5
        size = math.exp(rng.uniform(math.log(2.5), math.log(14)))
        bump = amp * rng.uniform(0.6, 1.2)
        base = float(T[int(np.clip(y, 0, H - 1)), int(np.clip(x, 0, W - 1))])
        stamp_shape(rng, T, "bird", x, y, size, lambda h, b=base, a=bump: b + a * h)


# ----------------------------------------------------------------------------- targets


def render_target(rng, shape, size, kind, cx, cy, psf, occ):
    """Contribution map (unit peak, sign by kind) of one target on the native grid, and its origin."""
    ss = 8 if size <= 10 else 4
    trail = None
    if rng.random() < 0.3:
        trail = (rng.uniform(0.3, 2.5), rng.uniform(0, 2 * np.pi))
    k = psf_fine(psf, ss, trail)
    kr = k.shape[0] // 2  # fine px
    hp = int(math.ceil(size * 0.75 + kr / ss)) + 2
    x0, y0 = int(math.floor(cx)) - hp, int(math.floor(cy)) - hp
    n = 2 * hp + 1
    parts = parts_for(rng, shape)
    Minv = body_affine(rng, size)
    f = (np.arange(n * ss) + 0.5) / ss
    yy, xx = np.meshgrid(y0 + f - cy, x0 + f - cx, indexing="ij")
    U = Minv[0, 0] * xx + Minv[0, 1] * yy
    V = Minv[1, 0] * xx + Minv[1, 1] * yy
    heat = render_parts(parts, U, V, dark=(kind == "dark"))
    free_heat = heat.sum()
    if free_heat <= 0:
        return None
    # occlusion by foreground layers, at pixel resolution (outside the frame: nothing in front)
    occ_p = np.zeros((n, n), np.float32)
    r0, r1, c0, c1 = max(0, y0), min(H, y0 + n), max(0, x0), min(W, x0 + n)
    if r0 < r1 and c0 < c1 and occ is not None:
        occ_p[r0 - y0 : r1 - y0, c0 - x0 : c1 - x0] = occ[r0:r1, c0:c1]
    heat = heat * (1 - np.repeat(np.repeat(occ_p, ss, 0), ss, 1))
    vis = heat.sum() / free_heat
    c = fftconvolve(heat, k, mode="same")
    c = c.reshape(n, ss, n, ss).mean(axis=(1, 3))
    peak = np.abs(c).max()
    if peak <= 0:
        return None
    c = c / peak
    return {"c": c.astype(np.float32), "x0": x0, "y0": y0, "n": n, "vis": vis, "occ": occ_p}


def box_of(t):
    """Spec section 9: >= 10 % of the peak |contribution|, in frame, not occluded (>= half covered)."""
    c, x0, y0, n = t["c"], t["x0"], t["y0"], t["n"]
    a = np.abs(c)
    m = a >= 0.1 * a.max()
    jj, ii = np.meshgrid(np.arange(n) + y0, np.arange(n) + x0, indexing="ij")
    inside = (jj >= 0) & (jj < H) & (ii >= 0) & (ii < W)
    tot = a.sum()
    frac_in = a[inside].sum() / tot if tot > 0 else 0
    m &= inside & (t["occ"] < 0.5)
    if not m.any():
        return None, frac_in
    rows = np.nonzero(m.any(axis=1))[0]
    cols = np.nonzero(m.any(axis=0))[0]
    x1, x2 = int(cols[0] + x0), int(cols[-1] + 1 + x0)
    y1, y2 = int(rows[0] + y0), int(rows[-1] + 1 + y0)
    return (x1, y1, x2 - x1, y2 - y1), frac_in


def detrended_std(win):
    """Std of a window after removing its best-fit plane (a smooth sky gradient is not clutter)."""
    if win.size < 9:
        return 0.0
    yy, xx = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    A = np.stack([np.ones(win.size), xx.ravel(), yy.ravel()], axis=1)
    coef, *_ = np.linalg.lstsq(A, win.ravel().astype(np.float64), rcond=None)
    return float((win.ravel() - A @ coef).std())


def choose_kind(rng, warm_frac):
    u = rng.random()
    if u < 0.5:
        return "bright"
    if u < 0.8:
        return "faint"
    return "dark" if warm_frac > 0.02 else "bright"


def sample_pos(rng, mask, size, edge):
    if edge:
        side = rng.integers(4)
        off = rng.uniform(-size * 0.3, size * 0.5)
        if side == 0:
            return off, rng.uniform(0, H)
        if side == 1:
            return W - off, rng.uniform(0, H)
        if side == 2:
            return rng.uniform(0, W), off
        return rng.uniform(0, W), H - off
    if mask is not None:
        ys, xs = np.nonzero(mask)
        if len(ys) > 50:
            i = rng.integers(len(ys))
            return xs[i] + rng.random(), ys[i] + rng.random()
    return rng.uniform(0, W), rng.uniform(0, H)


# ----------------------------------------------------------------------------- sensor


def agc8(rng, img, levels):
    """Histogram AGC. `levels`: (background, contrast) of each labelled target, which must stay visible:
    the stretch keeps their backgrounds off the clip points, and the equalisation share is lowered
    until each target keeps at least half the grey levels a linear stretch would give it."""
    clip_hot = rng.random() < 0.25
    plo = rng.uniform(0.0, 0.5)
    phi = rng.uniform(97.0, 99.7) if clip_hot else rng.uniform(99.8, 100.0)
    lo, hi = np.percentile(img, [plo, phi])
    for b, a in levels:
        lo = min(lo, b + 0.6 * min(a, 0.0))
        hi = max(hi, b + 0.6 * max(a, 0.0))
    hi = max(hi, lo + 1e-3)
    bins = 1024
    hist, edges = np.histogram(img, bins=bins, range=(lo, hi))
    plateau = rng.uniform(0.5, 5.0) * img.size / bins
    h = np.minimum(hist, plateau).astype(np.float64)
    cdf = np.cumsum(h)
    cdf = cdf / cdf[-1]
    w = rng.uniform(0.0, 0.8)

    def f(v, w):
        return w * np.interp(v, edges[1:], cdf) + (1 - w) * np.clip((v - lo) / (hi - lo), 0, 1)

    for _ in range(5):
        if all(abs(f(b + a * 0.6, w) - f(b, w)) >= 0.5 * abs(a * 0.6) / (hi - lo) for b, a in levels):
            break
        w *= 0.5
    out = np.clip(f(img, w), 0, 1) * 255.0
    return np.round(out), {"agc_equalise": round(float(w), 3), "agc_clip_pct": round(float(phi), 2)}


def sensor(rng, T, R, sigma, scene):
    """Microbolometer artefacts and noise (in degC), returns the float image before quantisation."""
    X = np.arange(W)[None, :] + 0.5
    Y = np.arange(H)[:, None] + 0.5
    r2 = ((X - W / 2) ** 2 + (Y - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    img = T + (rng.uniform(-4, 4) * sigma * r2).astype(np.float32)  # narcissus / vignetting
    img += fbm(rng, rng.uniform(150, 400), 2) * rng.uniform(0, 5) * sigma  # slow drift
    for _ in range(rng.integers(0, 6)):  # NUC residual blotches
        bx, by, br = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(8, 40)
        img += (rng.uniform(-3, 3) * sigma * np.exp(-((X - bx) ** 2 + (Y - by) ** 2) / (2 * br * br))).astype(
            np.float32)
    img += (rng.standard_normal((1, W)) * rng.uniform(0, 1.2) * sigma).astype(np.float32)  # column FPN
    img += (rng.standard_normal((H, 1)) * rng.uniform(0, 0.5) * sigma).astype(np.float32)  # row FPN
    img += (rng.standard_normal((H, W)) * sigma).astype(np.float32)  # temporal noise
    sharpen = 0.0
    if rng.random() < 0.5:
        sharpen = rng.uniform(0.3, 1.5)
        img += sharpen * (img - ndimage.gaussian_filter(img, rng.uniform(1.5, 4.0)))
    return img, sharpen


def defects(rng, out, lo, hi):
    n = int(rng.integers(0, 30))
    ys, xs = rng.integers(0, H, n), rng.integers(0, W, n)
    out[ys, xs] = np.where(rng.random(n) < 0.5, lo, hi)
    if rng.random() < 0.1:
        c = rng.integers(0, W)
        r0 = rng.integers(0, H - 50)
        out[r0 : r0 + rng.integers(10, 50), c] = lo if rng.random() < 0.5 else hi


# ----------------------------------------------------------------------------- frame


def make_frame(seed, index):
    rng = np.random.default_rng([seed, index])
    scene = SCENES[index % len(SCENES)]
    bit16 = (index + index // len(SCENES)) % 2 == 1  # half each, and every scene in both depths
    black = rng.random() < 0.3
    fn, hr = SCENE_FN[scene]
    G = camera(rng, hr)
    air = rng.uniform(-5, 20) if scene == "dusk" else rng.uniform(-5, 32)
    T, occ, skym, warm = fn(rng, G, air)
    T = T.astype(np.float32)
    rain = rng.random() < 0.12
    psf = make_psf(rng)
    Kn = psf_native(psf)

    R0 = float(np.subtract(*np.percentile(T, [99.0, 1.0])))
    R0 = max(R0, 0.5)
    lo_frac, hi_frac = (0.012, 0.035) if (scene == "dusk" or rain) else (0.004, 0.02)
    sigma = R0 * math.exp(rng.uniform(math.log(lo_frac), math.log(hi_frac)))

    if rain:
        add_rain(rng, T, R0)
    if rng.random() < 0.35:
        add_birds(rng, T, skym, sigma * rng.uniform(6, 30))
    if rng.random() < 0.15:
        add_insects(rng, T, G, sigma * rng.uniform(2, 8))

    # edge-padded so the frame border is not darkened by the convolution's zero padding
    pad = Kn.shape[0] // 2 + 1
    Tp = np.pad(T, pad, mode="edge")
    bg = fftconvolve(Tp, Kn, mode="same")[pad:-pad, pad:-pad].astype(np.float32)

    # targets
    bg0 = bg.copy()
    occ_edge = None
    if occ.max() > 0.5:
        oe = (occ > 0.5) & ~ndimage.binary_erosion(occ > 0.5, iterations=3)
        if oe.sum() > 50:
            occ_edge = oe
    u = rng.random()
    ntarget = 0 if u < 0.09 else int(rng.choice([1, 2, 3, 4, 5], p=[0.35, 0.27, 0.18, 0.12, 0.08]))
    warm_frac = float((warm > 0.5).mean())
    placed, anns, levels = [], [], []
    tries = 0
    while len(placed) < ntarget and tries < ntarget * 25:
        tries += 1
        shape = SHAPES[rng.integers(len(SHAPES))]
        size = math.exp(rng.uniform(math.log(1.5), math.log(20.0)))
        kind = choose_kind(rng, warm_frac)
        edge = rng.random() < 0.08
        at_occ = (not edge) and occ_edge is not None and rng.random() < 0.15
        if at_occ:  # just behind the skyline of a tree, roof, pylon or wire
            mask = occ_edge
        elif kind == "dark":
            mask = (warm > 0.5) & (occ < 0.1)
        elif rng.random() < (0.95 if kind == "faint" else 0.7) and (skym > 0.5).mean() > 0.05:
            mask = skym > 0.5
        else:
            mask = None
        cx, cy = sample_pos(rng, mask, size, edge)
        behind = at_occ or rng.random() < 0.4
        t = render_target(rng, shape, size, kind, cx, cy, psf, occ if behind else None)
        if t is None:
            continue
        if behind and t["vis"] < 0.45:
            continue
        box, frac_in = box_of(t)
        if box is None or frac_in < 0.5 or box[2] < 2 or box[3] < 2:
            continue
        x, y, w, h = box
        if any(x < px + pw + 3 and px < x + w + 3 and y < py + ph + 3 and py < y + h + 3 for px, py, pw, ph in placed):
            continue
        # local clutter of the clean background around the box
        win = bg0[max(0, y - 6) : y + h + 6, max(0, x - 6) : x + w + 6]
        clutter = detrended_std(win)
        if kind == "faint":
            if clutter > 1.0 * sigma:  # faint only where the noise, not the clutter, hides it
                continue
            mult = rng.uniform(2.0, 4.0)
        elif kind == "bright":
            mult = math.exp(rng.uniform(math.log(6.0), math.log(40.0)))
            mult = max(mult, rng.uniform(2.5, 5.0) * clutter / sigma)  # visible over the clutter too
        else:
            mult = -math.exp(rng.uniform(math.log(4.0), math.log(15.0)))
            mult = min(mult, -rng.uniform(2.5, 5.0) * clutter / sigma)
        c = t["c"] * (mult * sigma)
        n, x0, y0 = t["n"], t["x0"], t["y0"]
        r0, r1, c0, c1 = max(0, y0), min(H, y0 + n), max(0, x0), min(W, x0 + n)
        bg[r0:r1, c0:c1] += c[r0 - y0 : r1 - y0, c0 - x0 : c1 - x0]
        placed.append(box)
        levels.append((float(np.median(bg0[y : y + h, x : x + w])), mult * sigma))
        anns.append({"bbox": [x, y, w, h], "kind": kind, "shape": shape,
                     "occluded": bool(behind and t["vis"] < 0.999), "contrast_sigma": round(mult, 2)})

    img, sharpen = sensor(rng, bg, R0, sigma, scene)
    render = {"psf": psf["type"], "psf_r0": round(psf["r0"], 3), "noise_sigma_frac": round(sigma / R0, 4),
              "sharpen": round(sharpen, 3), "rain": bool(rain), "distortion_k1": round(G["k1"], 3)}
    if bit16:
        span = rng.uniform(1500, U16_HI - U16_LO)
        lo = rng.uniform(U16_LO, U16_HI - span)
        a, b = rng.uniform(0.02, 0.15), rng.uniform(0.6, 0.9)
        p0, p1 = np.percentile(bg, [0.5, 99.5])
        for lev, amp in levels:  # labelled targets and their backgrounds stay inside the window
            p0 = min(p0, lev + 1.2 * min(amp, 0.0))
            p1 = max(p1, lev + 1.2 * max(amp, 0.0))
        norm = a + (img - p0) / max(p1 - p0, 1e-6) * (b - a)
        norm = np.clip(norm, 0, 1)
        if black:
            norm = 1 - norm
        out = np.round(lo + norm * span)
        out = np.clip(out, math.ceil(lo), math.floor(lo + span))
        defects(rng, out, math.ceil(lo), math.floor(lo + span))
        arr = out.astype(np.uint16)
        render.update({"u16_lo": int(math.ceil(lo)), "u16_span": int(span)})
    else:
        out, info = agc8(rng, img, levels)
        if black:
            out = 255 - out
        defects(rng, out, 0, 255)
        arr = out.astype(np.uint8)
        render.update(info)
    return scene, bit16, black, arr, anns, render


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=31337)
    ap.add_argument("--frames", type=int, default=120)
    args = ap.parse_args()
    img_dir = os.path.join(args.out, "unseen3")
    os.makedirs(img_dir, exist_ok=True)
    images, annotations = [], []
    for i in range(args.frames):
        scene, bit16, black, arr, anns, render = make_frame(args.seed, i)
        depth = "16bit" if bit16 else "8bit"
        pol = "black_hot" if black else "white_hot"
        name = f"u3_{i:03d}_{scene}_{depth}.png"
        Image.fromarray(arr).save(os.path.join(img_dir, name))
        attrs = [scene, pol, depth] + (["target_absent"] if not anns else [])
        images.append({"id": i + 1, "file_name": name, "width": W, "height": H, "scene": scene,
                       "bit_depth": 16 if bit16 else 8, "polarity": pol, "attributes": attrs, "render": render})
        for a in anns:
            x, y, w, h = a["bbox"]
            annotations.append({"id": len(annotations) + 1, "image_id": i + 1, "category_id": 1, "bbox": [x, y, w, h],
                                "area": w * h, "iscrowd": 0, "attributes": [a["kind"], a["shape"]],
                                "kind": a["kind"], "shape": a["shape"], "occluded": a["occluded"],
                                "contrast_sigma": a["contrast_sigma"]})
    coco = {
        "info": {"description": "gen_unseen3.py: third independent thermal-IR scene model (test only)",
                 "seed": args.seed, "frames": args.frames, "width": W, "height": H},
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "uav", "supercategory": "uav"}],
    }
    with open(os.path.join(args.out, "unseen3.json"), "w") as f:
        json.dump(coco, f, indent=1)
    print(f"{len(images)} frames, {len(annotations)} targets -> {args.out}")


if __name__ == "__main__":
    main()
