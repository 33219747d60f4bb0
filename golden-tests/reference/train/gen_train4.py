#!/usr/bin/env python3
"""gen_train4.py -- domain-randomized synthetic LWIR frames for training a tiny-UAV detector.

Independent generator (own scene, optics and sensor models).  Every frame is a
640 x 512 single-channel image of an uncooled LWIR microbolometer camera
(FLIR Boson / Tau class) with 0..4 labelled small UAVs (COCO category 1 "uav").

Usage
-----
    python gen_train4.py --out DIR [--seed 4444] [--frames 1200] [--jobs N]

writes DIR/train/train_00000.png ... and DIR/train.json (COCO), then prints
timing and dataset statistics.

Determinism
-----------
Frame i uses only ``numpy.random.default_rng([seed, i])``; frames are
independent of each other and of --jobs (N worker processes give identical
bytes).  Only numpy, scipy and pillow are used.

Pipeline (one function per concept; all scene quantities are apparent
temperatures in kelvin until the sensor/display stage)
-------------------------------------------------------------------------------
1. Camera geometry: horizontal FOV 12-50 deg (IFOV = FOV/640), roll
   N(0, 3 deg) clipped to +-10 deg, pitch such that the horizon is anywhere:
   inside the frame, below it (all sky, looking up to 80 deg) or above it
   (mostly / all ground, looking down to -60 deg).
2. Scene (one named scene per frame, all parameters random):
   clear_sky, cumulus, stratus, cirrus, haze, fog, night_sky, looking_up,
   mountains, desert, snow, forest, farmland, river_lake, sea, harbour,
   industrial, wind_turbines, urban, road, airfield, power_lines, looking_down.
   * Sky: horizon 250-292 K, zenith 15-70 K colder (night: 1-5 K, nearly
     uniform) with exponential elevation profile (scale 4-20 deg) and faint
     large-scale structure.
   * Clouds: broken cumulus (thresholded 1/f^3 noise, cover 10-75 %, warm
     sunlit rims), stratus deck (warm, low-contrast texture, 80-100 % cover),
     cirrus (anisotropic streaks, semi-transparent).
   * Mountains: 1-3 ridgeline layers (1-D fractal profiles), aerial
     perspective (far layers closer to the horizon-sky temperature), snow caps.
   * Ground: a 512x512 procedural texture (grass, desert dunes, snow with
     rocks/trees, forest canopy, farmland fields with furrows, river/lake with
     cold water and warm banks, road with hot vehicles, airfield runway,
     urban blocks, sea waves) mapped through a flat-earth perspective model
     (camera height 3-800 m), mip-blended against aliasing and faded to the
     horizon temperature by atmospheric extinction (visibility 0.3-20 km).
     Sea: grazing-angle emissivity drop (sky reflection) and sun glint.
   * Structures in image space (follow the roll): skylines with window grids,
     industrial chimneys with hot tops and warm plumes, tanks, hot pipes,
     ships with hot funnels and cranes, wind turbines (tower, nacelle,
     3 blades), power-line masts with sagging wires, distant tree lines.
   * Weather / sky objects: haze (contrast compression toward the horizon),
     fog (strong uniform compression), rain/sleet streaks, stars (night),
     sun or moon with halo, glare and lens-flare ghosts.
3. Optics: per-frame PSF -- Gaussian (sigma 0.5-1.5 px), Airy-like
   diffraction (first dark ring 0.7-1.5 px) or defocus pillbox (radius
   0.7-2.0 px) -- built 4x supersampled and integrated to pixels; camera
   motion blur (line 2-9 px, random angle) on 15 % of frames.  Whole-frame
   blur = PSF (*) motion.  Vignetting / narcissus (60 % of frames): additive radial term of
   -10..+10 % of the scene range (centre brighter or darker).
4. Sensor: scene range R = p99 - p1 of the scene; temporal noise sigma =
   0.3-3 % of R (log-uniform); column FPN (0-1.2 sigma), row FPN (0-0.6 sigma),
   1/f structured noise (0-1.5 sigma, half the frames), low-frequency gain
   non-uniformity (0-4 %), 0-40 dead / hot pixels, DDE-like unsharp sharpening
   halos on 30 % of frames.
5. Unlabelled distractors (never annotated): single birds and flocks
   (flapping elongated blobs, 2-16 px), insects near the lens (large blurry
   blobs), hot spots on the ground (vehicles, vents, people), contrails,
   distant airliners (clearly long: 25-70 px), stars, dead/hot pixels,
   power-line wires, turbine nacelles.
6. Targets (category 1 "uav"): 10 % of frames none, otherwise 1-4
   (45/30/15/10 %).  Shapes: multirotor (body, 2-8 arms with hot motors,
   faint rotor disks), fixed_wing (fuselage, possibly swept wing, tail, hot
   engine; or flying wing), vtol (fixed wing + 4 lift rotors on booms),
   helicopter (fuselage, tail boom, rotor disk, hot exhaust), blob.  Random
   heading, view foreshortening (0.25-1) and tilt.  Overall extent 2-20 px
   (80 % in 3-10 px).  Rendered 4x supersampled at a sub-pixel position,
   box-integrated to pixels, convolved with the frame's PSF (incl. motion
   blur) and scaled so that its signed peak contribution is:
   bright +6..+40 sigma, faint +2..+5 sigma, dark -4..-25 sigma (cold
   silhouette).  Placement: sky (most), clouds, ground, clutter, near frame
   borders; never overlapping each other or distractors; never occluded.
7. Display / output: half the frames 16-bit raw counts (the scene's p0.05 ..
   p99.95 range mapped to a random span of 250-13500 counts at a random offset
   inside 20000..34000, clipped to that window), half 8-bit after an AGC
   (percentile linear stretch, plateau histogram equalisation, or a blend;
   optional hot-object clipping, gamma, reduced output range).  25-35 % of
   frames (exact rate drawn once per frame set from the seed: each frame is
   black-hot with probability p, p in [0.25, 0.35]) are black-hot:
   8-bit -> 255 - v, 16-bit -> 54000 - counts.

Box rule (project spec)
-----------------------
A target's box is the bounding box, in pixel-edge coordinates, of the pixels
where the target's own rendered contribution (after optics blur and motion
blur, before noise) is at least 10 % of its peak |contribution|, clipped to
the frame (targets are placed fully inside).  COCO bbox = [x1, y1, x2-x1,
y2-y1] with integers; area = w*h.

COCO JSON
---------
info {seed, frames, generator}, images {id, file_name, width, height,
bit_depth, polarity, scene, target_absent}, annotations {id, image_id,
category_id=1, bbox, area, iscrowd=0, kind, shape, contrast, ...} where contrast
is the signed peak of the target contribution divided by the frame's
temporal noise sigma (before display mapping).  Extra annotation fields:
placement (sky/cloud/ground/clutter/border/any), center (sub-pixel, px),
extent_px, sat_frac (fraction of box pixels at the output image's min/max
code, i.e. likely clipped by the AGC / 16-bit window -- such a target may be
invisible despite a large contrast).  Extra image fields: noise_sigma_K,
scene_range_K, roll_deg, fov_deg, psf, psf_p, motion_px.
"""
import argparse
import json
import math
import os
import time
from multiprocessing import Pool

import numpy as np
from PIL import Image
from scipy import ndimage, signal, special

W, H = 640, 512
SS = 4                      # supersampling factor for targets and PSF
WIN_LO, WIN_HI = 20000, 34000
GENERATOR = "gen_train4.py"


# ----------------------------------------------------------------------------
# random helpers
# ----------------------------------------------------------------------------
def logu(rng, lo, hi):
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def noise_field(rng, shape, beta=2.0, aniso=1.0, angle=0.0):
    """Zero-mean unit-std Gaussian noise with power spectrum ~ k^-beta (FFT synthesis)."""
    h, w = shape
    ky = np.fft.fftfreq(h)[:, None]
    kx = np.fft.rfftfreq(w)[None, :]
    c, s = math.cos(angle), math.sin(angle)
    ka = kx * c + ky * s
    kb = -kx * s + ky * c
    k2 = (ka * aniso) ** 2 + (kb / aniso) ** 2
    k2[0, 0] = np.inf
    amp = k2 ** (-beta / 4.0)
    spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
    f = np.fft.irfft2(spec, s=shape)
    f -= f.mean()
    f /= f.std() + 1e-12
    return f.astype(np.float32)


def smooth_noise(rng, shape, beta, down=4, aniso=1.0, angle=0.0):
    """Low-frequency noise synthesised at 1/down resolution then upsampled."""
    if down <= 1:
        return noise_field(rng, shape, beta, aniso, angle)
    h, w = shape[0] // down, shape[1] // down
    f = noise_field(rng, (h, w), beta, aniso, angle)
    return ndimage.zoom(f, (shape[0] / h, shape[1] / w), order=1)


def fractal_1d(rng, n, beta=2.0):
    spec = (rng.standard_normal(n // 2 + 1) + 1j * rng.standard_normal(n // 2 + 1))
    k = np.arange(n // 2 + 1, dtype=float)
    k[0] = np.inf
    f = np.fft.irfft(spec * k ** (-beta / 2), n)
    f -= f.mean()
    return f / (np.abs(f).max() + 1e-12)


# ----------------------------------------------------------------------------
# camera geometry
# ----------------------------------------------------------------------------
class Geo:
    """Pixel grids in the rolled frame: u (px along horizon, from centre), d (px above horizon)."""

    def __init__(self, rng, elev_range):
        self.fov = rng.uniform(12.0, 50.0)
        self.ifov = self.fov / W                      # deg per pixel
        vfov = self.ifov * H
        lo, hi = elev_range
        self.elev_c = rng.uniform(lo * vfov if abs(lo) < 2 else lo, hi * vfov if abs(hi) < 2 else hi)
        self.roll = math.radians(float(np.clip(rng.normal(0, 3.0), -10, 10)))
        self.c, self.s = math.cos(self.roll), math.sin(self.roll)
        self.hy = self.elev_c / self.ifov
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        xc = xx - W / 2 + 0.5
        yc = yy - H / 2 + 0.5
        self.u = xc * self.c + yc * self.s
        self.d = self.hy - (-xc * self.s + yc * self.c)
        self.elev = self.d * self.ifov

    def to_xy(self, u, d):
        u = np.asarray(u, float)
        vp = self.hy - np.asarray(d, float)
        x = u * self.c - vp * self.s + W / 2 - 0.5
        y = u * self.s + vp * self.c + H / 2 - 0.5
        return x, y

    def window(self, us, ds, pad=2.0):
        x, y = self.to_xy(us, ds)
        x0 = max(0, int(math.floor(x.min() - pad)))
        x1 = min(W, int(math.ceil(x.max() + pad)) + 1)
        y0 = max(0, int(math.floor(y.min() - pad)))
        y1 = min(H, int(math.ceil(y.max() + pad)) + 1)
        if x0 >= x1 or y0 >= y1:
            return None
        return (slice(y0, y1), slice(x0, x1))


# ----------------------------------------------------------------------------
# image-space painting helpers (rolled coordinates)
# ----------------------------------------------------------------------------
def _blend(img, sl, cov, val, mask):
    img[sl] += cov * (val - img[sl])
    if mask is not None:
        mask[sl] |= cov > 0.5


def paint_rect(img, geo, u0, u1, d0, d1, val, mask=None):
    sl = geo.window([u0, u1, u0, u1], [d0, d0, d1, d1])
    if sl is None:
        return
    U, D = geo.u[sl], geo.d[sl]
    cov = np.clip(np.minimum(U - u0, u1 - U) + 0.5, 0, 1) * np.clip(np.minimum(D - d0, d1 - D) + 0.5, 0, 1)
    _blend(img, sl, cov, val, mask)


def paint_seg(img, geo, ua, da, ub, db, width, val, mask=None):
    sl = geo.window([ua, ub], [da, db], pad=width + 2)
    if sl is None:
        return
    U, D = geo.u[sl], geo.d[sl]
    du, dd = ub - ua, db - da
    t = np.clip(((U - ua) * du + (D - da) * dd) / (du * du + dd * dd + 1e-9), 0, 1)
    dist = np.hypot(U - ua - t * du, D - da - t * dd)
    cov = np.clip(width / 2 + 0.5 - dist, 0, 1) * min(width, 1.0)
    _blend(img, sl, cov, val, mask)


def paint_disk(img, geo, uc, dc, r, val, mask=None):
    sl = geo.window([uc - r, uc + r], [dc - r, dc + r])
    if sl is None:
        return
    dist = np.hypot(geo.u[sl] - uc, geo.d[sl] - dc)
    cov = np.clip(r + 0.5 - dist, 0, 1)
    _blend(img, sl, cov, val, mask)


# ----------------------------------------------------------------------------
# sky, clouds, mountains
# ----------------------------------------------------------------------------
def sky_layer(rng, geo, ctx):
    t_hor = rng.uniform(250, 292)
    dt = rng.uniform(1, 5) if ctx["night"] else rng.uniform(15, 70)
    e0 = rng.uniform(4, 20)
    e = np.clip(geo.elev, 0, None)
    sky = (t_hor - dt) + dt * np.exp(-e / e0)
    sky += rng.uniform(0.0, 0.08 * dt) * smooth_noise(rng, (H, W), 3.0, down=8)
    ctx["t_hor"] = t_hor
    ctx["sky_dt"] = dt
    return sky.astype(np.float32)


def _above(geo, soft=6.0):
    return np.clip(geo.d / soft, 0, 1)


def clouds_cumulus(rng, img, geo, ctx):
    n = smooth_noise(rng, (H, W), rng.uniform(2.8, 3.6), down=4, aniso=rng.uniform(1, 1.6),
                     angle=rng.uniform(0, np.pi))
    cover = rng.uniform(0.1, 0.75)
    t = np.quantile(n[::8, ::8], 1 - cover)
    m = np.clip((n - t) / rng.uniform(0.08, 0.6), 0, 1) * _above(geo)
    base = ctx["t_hor"] - rng.uniform(-3, 25)
    tex = base + rng.uniform(0.5, 4) * smooth_noise(rng, (H, W), 2.0, down=2)
    if rng.random() < 0.6:        # warm sunlit rims
        rim = 4 * m * (1 - m)
        tex = tex + rng.uniform(2, 10) * rim
    op = rng.uniform(0.7, 1.0)
    img += op * m * (tex - img)
    ctx["cloud"] = np.maximum(ctx["cloud"], m * op)


def clouds_stratus(rng, img, geo, ctx):
    n = smooth_noise(rng, (H, W), rng.uniform(2.6, 3.4), down=4, aniso=rng.uniform(1, 2),
                     angle=rng.uniform(0, np.pi))
    cover = rng.uniform(0.8, 1.0)
    t = np.quantile(n[::8, ::8], 1 - cover)
    m = np.clip((n - t) / rng.uniform(0.8, 2.0), 0, 1) * _above(geo, rng.uniform(4.0, 20.0))
    deck = ctx["t_hor"] - rng.uniform(0, 12) + rng.uniform(0.3, 2.5) * n
    img += m * (deck - img)
    ctx["cloud"] = np.maximum(ctx["cloud"], m)


def clouds_cirrus(rng, img, geo, ctx):
    n = smooth_noise(rng, (H, W), rng.uniform(2.5, 3.5), down=2, aniso=rng.uniform(1.8, 4),
                     angle=rng.uniform(0, np.pi))
    t = np.quantile(n[::8, ::8], 1 - rng.uniform(0.2, 0.6))
    m = np.clip((n - t) / rng.uniform(0.3, 1.2), 0, 1) * _above(geo, 10.0)
    img += m * rng.uniform(0.15, 0.6) * (ctx["t_hor"] - rng.uniform(0, 25) - img).clip(0, None)
    ctx["cloud"] = np.maximum(ctx["cloud"], m * 0.5)


def mountains(rng, img, geo, ctx):
    nl = int(rng.integers(1, 4))
    ugrid = np.linspace(-1200, 1200, 2048)
    for layer in range(nl):
        near = (layer + 1) / nl
        base = rng.uniform(3, 0.3 * H) * (0.5 + 0.5 * near)
        prof = base * (0.55 + 0.45 * fractal_1d(rng, 2048, rng.uniform(1.6, 2.4)))
        ridge = np.interp(geo.u, ugrid, prof).astype(np.float32)
        m = np.clip(ridge - geo.d + 0.5, 0, 1) * (geo.d > -2)
        if not m.any():
            continue
        tm = ctx["t_hor"] + near * rng.uniform(-12, 20)
        tex = tm + near * rng.uniform(0.5, 5) * smooth_noise(rng, (H, W), 2.2, down=2)
        if rng.random() < 0.35:     # snow caps: colder near the ridge top
            cap = np.clip((geo.d - 0.6 * ridge) / (0.2 * ridge + 1), 0, 1)
            tex = tex - cap * rng.uniform(3, 12)
        img += m * (tex - img)
        ctx["clutter"] |= (m > 0.5) & (np.abs(ridge - geo.d) < 4)
        ctx["solid"] |= m > 0.5


# ----------------------------------------------------------------------------
# ground textures (512 x 512 texels, wrap-around) and perspective mapping
# ----------------------------------------------------------------------------
TEX = 512


def _tex_noise(rng, beta, aniso=1.0, angle=0.0):
    return noise_field(rng, (TEX, TEX), beta, aniso, angle)


def tex_grass(rng, ctx):
    t0 = ctx["t_hor"] + (rng.uniform(-4, 6) if ctx["night"] else rng.uniform(5, 30))
    return t0 + rng.uniform(0.8, 5) * _tex_noise(rng, rng.uniform(1.8, 3.0)), rng.uniform(0.5, 3)


def tex_desert(rng, ctx):
    t0 = ctx["t_hor"] + (rng.uniform(-6, 4) if ctx["night"] else rng.uniform(20, 50))
    yy, xx = np.mgrid[0:TEX, 0:TEX]
    a = rng.uniform(0, np.pi)
    lam = rng.integers(1, 8) * TEX / rng.integers(8, 24)
    ph = (xx * math.cos(a) + yy * math.sin(a)) * 2 * np.pi / lam
    warp = 3 * _tex_noise(rng, 3.0)
    dunes = np.sin(ph + warp) ** 3
    return t0 + rng.uniform(1, 6) * dunes + rng.uniform(0.3, 2) * _tex_noise(rng, 2.0), rng.uniform(1, 6)


def tex_snow(rng, ctx):
    t0 = rng.uniform(252, 272)
    tex = t0 + rng.uniform(0.2, 1.5) * _tex_noise(rng, 2.5)
    n = _tex_noise(rng, 0.8)
    spots = n > np.quantile(n, 1 - rng.uniform(0.003, 0.04))   # rocks / trees
    tex = tex + ndimage.gaussian_filter(spots.astype(np.float32), 0.8, mode="wrap") * rng.uniform(5, 25)
    return tex, rng.uniform(0.5, 3)


def tex_forest(rng, ctx):
    t0 = ctx["t_hor"] + (rng.uniform(-2, 5) if ctx["night"] else rng.uniform(2, 18))
    crowns = _tex_noise(rng, rng.uniform(0.6, 1.2))
    crowns = ndimage.gaussian_filter(crowns, rng.uniform(0.8, 2.0), mode="wrap")
    crowns /= crowns.std() + 1e-9
    tex = t0 + rng.uniform(1.0, 4.0) * crowns + rng.uniform(1, 4) * _tex_noise(rng, 3.0)
    if rng.random() < 0.5:        # clearings
        cl = _tex_noise(rng, 3.0) > 1.2
        tex = np.where(cl, tex + rng.uniform(2, 10), tex)
    return tex, rng.uniform(0.3, 1.5)


def tex_farmland(rng, ctx):
    t0 = ctx["t_hor"] + (rng.uniform(-3, 6) if ctx["night"] else rng.uniform(5, 28))
    yy, xx = np.mgrid[0:TEX, 0:TEX].astype(np.float32)
    a = rng.uniform(0, np.pi)
    p = xx * math.cos(a) + yy * math.sin(a)
    q = -xx * math.sin(a) + yy * math.cos(a)
    w1, w2 = rng.uniform(25, 90), rng.uniform(25, 90)
    i = np.floor(p / w1).astype(np.int64)
    jitter = rng.uniform(0, w2, size=64)
    j = np.floor((q + jitter[i % 64]) / w2).astype(np.int64)
    lut = rng.normal(0, rng.uniform(2, 8), size=4096)
    tex = t0 + lut[(i * 131 + j * 71) % 4096]
    furrow = np.sin(2 * np.pi * (q if rng.random() < 0.5 else p) / rng.uniform(2.5, 6))
    tex += rng.uniform(0.2, 2) * furrow * (lut[(i * 17 + j * 29) % 4096] > 0)
    edge = (np.minimum(p % w1, w1 - p % w1) < 1.0)
    tex = np.where(edge, tex + rng.uniform(-4, 4), tex)
    return tex + rng.uniform(0.3, 1.5) * _tex_noise(rng, 2.5), rng.uniform(0.5, 3)


def tex_river(rng, ctx):
    tex, ts = tex_grass(rng, ctx) if rng.random() < 0.6 else tex_forest(rng, ctx)
    yy, xx = np.mgrid[0:TEX, 0:TEX].astype(np.float32)
    if rng.random() < 0.5:            # meandering river
        amp, lam = rng.uniform(10, 80), TEX / rng.integers(1, 4)
        c0 = rng.uniform(0, TEX)
        dist = np.abs(yy - (c0 + amp * np.sin(2 * np.pi * xx / lam + rng.uniform(0, 6))))
        dist = np.minimum(dist, TEX - dist)
        wdt = rng.uniform(4, 40)
    else:                             # lake (blob)
        n = ndimage.gaussian_filter(_tex_noise(rng, 3.5), 2, mode="wrap")
        dist = (np.quantile(n, 0.7) - n) * 40
        dist = np.where(dist < 0, 0, dist) + 0.0
        wdt = 0.5
    t_water = ctx["t_hor"] + (rng.uniform(2, 10) if ctx["night"] else rng.uniform(-8, 6))
    water = dist < wdt
    bank = (dist >= wdt) & (dist < wdt + rng.uniform(2, 8))
    tex = np.where(bank, tex + rng.uniform(2, 10), tex)
    tex = np.where(water, t_water + rng.uniform(0.1, 0.8) * _tex_noise(rng, 2.5, 4.0), tex)
    return tex, ts


def tex_sea(rng, ctx):
    t_w = ctx["t_hor"] + (rng.uniform(0, 12) if ctx["night"] else rng.uniform(-2, 15))
    waves = _tex_noise(rng, rng.uniform(2.5, 3.5), aniso=rng.uniform(2, 6), angle=rng.uniform(-0.3, 0.3))
    return t_w + rng.uniform(0.2, 1.5) * waves, rng.uniform(0.3, 2)


def tex_road(rng, ctx):
    tex, ts = (tex_grass if rng.random() < 0.6 else tex_desert)(rng, ctx)
    yy, xx = np.mgrid[0:TEX, 0:TEX].astype(np.float32)
    a = rng.uniform(-0.5, 0.5) if rng.random() < 0.6 else rng.uniform(0, np.pi)
    c0 = rng.uniform(0, TEX)
    q = (-xx * math.sin(a) + yy * math.cos(a) - c0) % TEX
    wdt = rng.uniform(6, 14) / ts
    road = q < wdt
    t_road = tex.mean() + (rng.uniform(-2, 6) if ctx["night"] else rng.uniform(5, 20))
    tex = np.where(road, t_road, tex)
    tex = np.where(np.abs(q - wdt / 2) < 0.08 / ts + 0.4, tex - rng.uniform(0, 3), tex)
    for _ in range(int(rng.integers(3, 20))):      # hot vehicles on the road
        s = rng.uniform(0, TEX)
        off = rng.uniform(0.2, 0.8) * wdt
        px = s * math.cos(a) - (off + c0) * math.sin(a)
        py = s * math.sin(a) + (off + c0) * math.cos(a)
        L = max(4.5 / ts, 1.5)
        yy0, xx0 = int(py) % TEX, int(px) % TEX
        tex[yy0:yy0 + max(2, int(L * 0.5)), xx0:xx0 + max(2, int(L))] += rng.uniform(8, 35)
    return tex, ts


def tex_airfield(rng, ctx):
    tex, ts = tex_grass(rng, ctx)
    yy, xx = np.mgrid[0:TEX, 0:TEX].astype(np.float32)
    a = rng.uniform(0, np.pi)
    q = (-xx * math.sin(a) + yy * math.cos(a) - rng.uniform(0, TEX)) % TEX
    p = xx * math.cos(a) + yy * math.sin(a)
    wdt = rng.uniform(30, 60) / ts
    rw = q < wdt
    t_c = tex.mean() + (rng.uniform(-3, 4) if ctx["night"] else rng.uniform(3, 18))
    tex = np.where(rw, t_c + 0.5 * _tex_noise(rng, 2.0), tex)
    marks = rw & (np.abs(q - wdt / 2) < max(0.5, 0.5 / ts)) & ((p % (60 / ts)) < 30 / ts)
    tex = np.where(marks, tex - rng.uniform(1, 5), tex)
    taxi = (np.abs(q - wdt - 60 / ts) < 10 / ts)
    tex = np.where(taxi, t_c, tex)
    return tex, ts


def tex_urban(rng, ctx):
    t0 = ctx["t_hor"] + (rng.uniform(0, 8) if ctx["night"] else rng.uniform(5, 25))
    yy, xx = np.mgrid[0:TEX, 0:TEX]
    b = int(rng.integers(12, 40))
    st = int(rng.integers(2, 6))
    i, j = xx // b, yy // b
    lut = rng.normal(0, rng.uniform(3, 10), size=4096)
    tex = t0 + lut[(i * 37 + j * 91) % 4096]
    street = ((xx % b) < st) | ((yy % b) < st)
    tex = np.where(street, t0 + rng.uniform(2, 10), tex).astype(np.float32)
    return tex + 0.8 * _tex_noise(rng, 2.0), rng.uniform(0.5, 2)


GROUND_TEX = {"grass": tex_grass, "desert": tex_desert, "snow": tex_snow, "forest": tex_forest,
              "farmland": tex_farmland, "river": tex_river, "sea": tex_sea, "road": tex_road,
              "airfield": tex_airfield, "urban": tex_urban}


def ground_layer(rng, img, geo, ctx, kind):
    """Map a ground texture through a flat-earth perspective onto pixels below the horizon."""
    gm = geo.d < 0.5
    if not gm.any():
        return
    tex, ts = GROUND_TEX[kind](rng, ctx)
    tex = tex.astype(np.float32)
    ifr = math.radians(geo.ifov)
    dep = np.clip((0.5 - geo.d[gm]) * ifr, 2e-4, None)
    hcam = logu(rng, 3, 800)
    z = hcam / np.tan(dep)
    gx = z * np.tan(geo.u[gm] * ifr)
    coords = np.stack([z / ts, gx / ts + rng.uniform(0, TEX)])
    val = ndimage.map_coordinates(tex, coords, order=1, mode="grid-wrap")
    texb = ndimage.gaussian_filter(tex, 3.0, mode="wrap")
    valb = ndimage.map_coordinates(texb, coords, order=1, mode="grid-wrap")
    foot = z * ifr / ts
    wb = np.clip((foot - 1.0) / 3.0, 0, 1)
    val = val * (1 - wb) + valb * wb
    vis = logu(rng, 300, 20000)
    t_far = ctx["t_hor"] + rng.uniform(-1, 3)
    val = t_far + (val - t_far) * np.exp(-z / vis)
    if kind == "sea":
        dep_deg = np.degrees(dep)
        eps = 0.98 - 0.45 * np.exp(-dep_deg / 3.0)
        t_refl = ctx["t_hor"] - rng.uniform(0, 0.5) * ctx["sky_dt"]
        val = eps * val + (1 - eps) * t_refl
        if ctx.get("sun_u") is not None or rng.random() < 0.3:   # sun glint
            su = ctx.get("sun_u") if ctx.get("sun_u") is not None else rng.uniform(-W / 2, W / 2)
            lobe = np.exp(-((geo.u[gm] - su) / rng.uniform(15, 80)) ** 2) * np.exp(-dep_deg / rng.uniform(2, 15))
            spark = rng.random(val.shape) < 0.08 * lobe
            val = val + spark * rng.uniform(5, 40, size=val.shape) * lobe
    cov = np.clip(0.5 - geo.d[gm], 0, 1)
    img[gm] += cov * (val - img[gm])
    ctx["ground"] |= geo.d < -1


# ----------------------------------------------------------------------------
# structures (image space, roll-aligned)
# ----------------------------------------------------------------------------
def _ground_base(rng):
    return -rng.uniform(0, 6)


def skyline(rng, img, geo, ctx, windows=True):
    u = -W * 0.7 + rng.uniform(-20, 0)
    scale = rng.uniform(0.4, 1.6)
    while u < W * 0.7:
        bw = rng.uniform(8, 60) * scale
        bh = rng.uniform(5, 130) * scale
        d0 = _ground_base(rng)
        tw = ctx["t_hor"] + (rng.uniform(2, 10) if ctx["night"] else rng.uniform(3, 25))
        paint_rect(img, geo, u, u + bw, d0, d0 + bh, tw, ctx["clutter"])
        if windows and rng.random() < 0.7 and bw > 6:
            sl = geo.window([u, u + bw], [d0, d0 + bh])
            if sl is not None:
                U, D = geo.u[sl] - u, geo.d[sl] - d0
                pu, pd = rng.uniform(3, 7) * scale + 1, rng.uniform(3, 8) * scale + 1
                win = ((U % pu) < 0.5 * pu) & ((D % pd) < 0.45 * pd) & (U > 1) & (U < bw - 1) & (D > 1) & (D < bh - 1)
                dt = rng.uniform(2, 10) * (1 if ctx["night"] else rng.choice([-1, 1]))
                img[sl] += win * dt
        u += bw + rng.uniform(-3, 15) * scale
    ctx["solid"] |= ctx["clutter"]


def industrial(rng, img, geo, ctx):
    skyline(rng, img, geo, ctx, windows=rng.random() < 0.3)
    for _ in range(int(rng.integers(1, 6))):
        uc = rng.uniform(-W * 0.55, W * 0.55)
        w = rng.uniform(2, 10)
        h = rng.uniform(30, 220)
        d0 = _ground_base(rng)
        paint_rect(img, geo, uc - w / 2, uc + w / 2, d0, d0 + h, ctx["t_hor"] + rng.uniform(0, 15), ctx["clutter"])
        paint_rect(img, geo, uc - w / 2, uc + w / 2, d0 + h * 0.93, d0 + h, ctx["t_hor"] + rng.uniform(20, 80), ctx["clutter"])
        if rng.random() < 0.7:          # warm plume drifting from the top
            sl = geo.window([uc - 4 * h, uc + 4 * h], [d0 + h, d0 + 4 * h], pad=0)
            if sl is not None:
                U, D = geo.u[sl] - uc, geo.d[sl] - (d0 + h)
                drift = rng.uniform(-1.5, 1.5)
                spread = 2 + 0.3 * np.clip(D, 0, None)
                plume = np.exp(-((U - drift * D) / (w + spread)) ** 2) * np.exp(-D / (0.5 * h)) * (D > 0)
                img[sl] += plume * rng.uniform(3, 20)
    for _ in range(int(rng.integers(0, 4))):    # tanks
        uc, r = rng.uniform(-W / 2, W / 2), rng.uniform(6, 30)
        d0 = _ground_base(rng)
        t = ctx["t_hor"] + rng.uniform(-5, 20)
        paint_rect(img, geo, uc - r, uc + r, d0, d0 + r, t, ctx["clutter"])
        paint_disk(img, geo, uc, d0 + r, r * 0.98, t, ctx["clutter"])
    for _ in range(int(rng.integers(0, 5))):    # hot pipes
        u0 = rng.uniform(-W / 2, W / 2)
        dd = rng.uniform(-15, 20)
        paint_seg(img, geo, u0, dd, u0 + rng.uniform(30, 250), dd + rng.uniform(-3, 3), rng.uniform(1, 3),
                  ctx["t_hor"] + rng.uniform(15, 60), ctx["clutter"])
    ctx["solid"] |= ctx["clutter"]


def ships(rng, img, geo, ctx):
    quay = rng.random() < 0.6
    if quay:
        paint_rect(img, geo, -W, W, -rng.uniform(8, 60), -rng.uniform(1, 5), ctx["t_hor"] + rng.uniform(5, 20), ctx["clutter"])
    for _ in range(int(rng.integers(1, 6))):
        uc = rng.uniform(-W / 2, W / 2)
        L = rng.uniform(20, 200)
        hh = L * rng.uniform(0.06, 0.15)
        d0 = -rng.uniform(0, 8)
        t = ctx["t_hor"] + rng.uniform(2, 15)
        paint_rect(img, geo, uc - L / 2, uc + L / 2, d0, d0 + hh, t, ctx["clutter"])
        su = uc + rng.uniform(-0.3, 0.3) * L
        paint_rect(img, geo, su - L * 0.12, su + L * 0.12, d0 + hh, d0 + hh * 2.2, t + rng.uniform(-3, 5), ctx["clutter"])
        paint_rect(img, geo, su - L * 0.03, su + L * 0.03, d0 + hh * 2.2, d0 + hh * 2.9, t + rng.uniform(20, 60), ctx["clutter"])
        if rng.random() < 0.4:      # crane
            cu = uc + rng.uniform(-0.4, 0.4) * L
            paint_seg(img, geo, cu, d0 + hh, cu, d0 + hh + L * 0.5, 1.5, t, ctx["clutter"])
            paint_seg(img, geo, cu, d0 + hh + L * 0.5, cu + L * 0.4, d0 + hh + L * 0.3, 1.2, t, ctx["clutter"])
    ctx["solid"] |= ctx["clutter"]


def wind_turbines(rng, img, geo, ctx):
    for _ in range(int(rng.integers(1, 9))):
        uc = rng.uniform(-W * 0.6, W * 0.6)
        h = logu(rng, 20, 300)
        d0 = _ground_base(rng)
        tt = ctx["t_hor"] + rng.uniform(-3, 8)
        paint_seg(img, geo, uc, d0, uc, d0 + h, max(0.8, h * 0.025), tt, ctx["clutter"])
        hub_d = d0 + h
        paint_disk(img, geo, uc, hub_d, max(0.8, h * 0.025), tt + rng.uniform(3, 20), ctx["clutter"])
        a0 = rng.uniform(0, 2 * np.pi)
        bl = h * rng.uniform(0.4, 0.6)
        tb = ctx["t_hor"] + rng.uniform(-6, 4)
        for k in range(3):
            a = a0 + k * 2 * np.pi / 3
            paint_seg(img, geo, uc, hub_d, uc + bl * math.cos(a) * rng.uniform(0.3, 1), hub_d + bl * math.sin(a),
                      max(0.6, h * 0.012), tb, ctx["clutter"])
    ctx["solid"] |= ctx["clutter"]


def power_lines(rng, img, geo, ctx):
    masts = np.sort(rng.uniform(-W * 0.8, W * 0.8, size=int(rng.integers(2, 5))))
    h = rng.uniform(40, 250)
    d0 = _ground_base(rng) - rng.uniform(0, 40)
    tm = ctx["t_hor"] + rng.uniform(-4, 10)
    for m in masts:
        paint_seg(img, geo, m - h * 0.08, d0, m, d0 + h, max(0.8, h * 0.01), tm, ctx["clutter"])
        paint_seg(img, geo, m + h * 0.08, d0, m, d0 + h, max(0.8, h * 0.01), tm, ctx["clutter"])
        for f in (0.75, 0.9):
            paint_seg(img, geo, m - h * 0.15, d0 + h * f, m + h * 0.15, d0 + h * f, max(0.8, h * 0.008), tm, ctx["clutter"])
    tw = ctx["t_hor"] + rng.uniform(-8, 8)
    width = rng.uniform(0.5, 2.0)
    for k in range(int(rng.integers(1, 5))):
        off = (k - 1.5) * h * 0.08
        level = d0 + h * 0.85 + off * 0.3
        pts_u = np.linspace(-W * 0.8, W * 0.8, 33)
        idx = np.clip(np.searchsorted(masts, pts_u), 1, len(masts) - 1)
        a, b = masts[idx - 1], masts[idx]
        t = np.clip((pts_u - a) / (b - a + 1e-6), 0, 1)
        sag = rng.uniform(0.05, 0.2) * (b - a)
        pts_d = level - sag * 4 * t * (1 - t)
        for i in range(len(pts_u) - 1):
            paint_seg(img, geo, pts_u[i] + off, pts_d[i], pts_u[i + 1] + off, pts_d[i + 1], width, tw, ctx["clutter"])
    ctx["solid"] |= ctx["clutter"]


def tree_line(rng, img, geo, ctx):
    ugrid = np.linspace(-1200, 1200, 4096)
    prof = rng.uniform(2, 25) * (0.6 + 0.4 * fractal_1d(rng, 4096, 1.2))
    top = np.interp(geo.u, ugrid, prof).astype(np.float32)
    m = np.clip(top - geo.d + 0.5, 0, 1) * (geo.d > -3)
    t = ctx["t_hor"] + (rng.uniform(-2, 4) if ctx["night"] else rng.uniform(3, 15))
    img += m * (t + rng.uniform(0.5, 2) * smooth_noise(rng, (H, W), 1.5, down=2) - img)
    ctx["clutter"] |= (m > 0.5) & (np.abs(top - geo.d) < 3)
    ctx["solid"] |= m > 0.5


# ----------------------------------------------------------------------------
# atmosphere, weather, sky objects
# ----------------------------------------------------------------------------
def haze(rng, img, geo, ctx, strength):
    t_h = ctx["t_hor"] + rng.uniform(-2, 3)
    e = np.abs(geo.elev)
    h = strength * np.exp(-e / rng.uniform(3, 15))
    img += h.astype(np.float32) * (t_h - img)


def fog(rng, img, geo, ctx):
    t_f = ctx["t_hor"] + rng.uniform(-1, 2)
    f = rng.uniform(0.6, 0.95) + 0.04 * smooth_noise(rng, (H, W), 3.0, down=8)
    img += np.clip(f, 0, 1) * (t_f - img)


def sun_glare(rng, img, geo, ctx, R):
    """Sun or moon disk with halo and lens-flare ghosts (added before the optics blur)."""
    moon = ctx["night"] or rng.random() < 0.3
    x = rng.uniform(-0.1 * W, 1.1 * W)
    y = rng.uniform(-0.1 * H, 1.1 * H)
    yy, xx = np.ogrid[0:H, 0:W]
    r = np.hypot(xx - x, yy - y).astype(np.float32)
    rad = rng.uniform(2, 12) * (0.6 if moon else 1.0)
    amp = R * (rng.uniform(0.2, 1.0) if moon else rng.uniform(1.5, 6))
    img += amp * np.clip(rad + 0.5 - r, 0, 1)
    img += amp * rng.uniform(0.03, 0.3) * np.exp(-r / rng.uniform(8, 80))
    for _ in range(int(rng.integers(0, 5))):     # ghosts along the line through the image centre
        t = rng.uniform(-1.2, 1.0)
        gx, gy = W / 2 + t * (x - W / 2), H / 2 + t * (y - H / 2)
        gr = rng.uniform(5, 45)
        rr = np.hypot(xx - gx, yy - gy)
        img += R * rng.uniform(0.01, 0.08) * np.clip((gr - rr) / 3, 0, 1)
    # record the sun's azimuth for glint
    ctx["sun_u"] = (x - W / 2 + 0.5) * geo.c + (y - H / 2 + 0.5) * geo.s


def rain(rng, layer, sigma):
    n = int(rng.integers(50, 400))
    ang = rng.normal(math.pi / 2, 0.3)
    amp = rng.uniform(0.5, 3.0) * sigma * rng.choice([-1, 1])
    for _ in range(n):
        L = rng.uniform(4, 30)
        x0, y0 = rng.uniform(0, W), rng.uniform(0, H)
        x1, y1 = x0 + L * math.cos(ang), y0 + L * math.sin(ang)
        xs0, xs1 = int(max(0, min(x0, x1) - 2)), int(min(W, max(x0, x1) + 3))
        ys0, ys1 = int(max(0, min(y0, y1) - 2)), int(min(H, max(y0, y1) + 3))
        if xs0 >= xs1 or ys0 >= ys1:
            continue
        yy, xx = np.mgrid[ys0:ys1, xs0:xs1]
        dx, dy = x1 - x0, y1 - y0
        t = np.clip(((xx - x0) * dx + (yy - y0) * dy) / (dx * dx + dy * dy), 0, 1)
        dist = np.hypot(xx - x0 - t * dx, yy - y0 - t * dy)
        layer[ys0:ys1, xs0:xs1] += amp * rng.uniform(0.3, 1) * np.clip(1.0 - dist, 0, 1)


def stars(rng, layer, psf, sky, sigma):
    kh = psf.shape[0] // 2
    pts = np.flatnonzero(sky[kh:H - kh:2, kh:W - kh:2].ravel())
    if pts.size == 0:
        return
    wsub = (W - 2 * kh + 1) // 2
    for p in rng.choice(pts, size=min(pts.size, int(rng.integers(5, 120)))):
        y, x = kh + 2 * (p // wsub), kh + 2 * (p % wsub)
        layer[y - kh:y + kh + 1, x - kh:x + kh + 1] += psf / psf.max() * sigma * logu(rng, 0.8, 8)


# ----------------------------------------------------------------------------
# optics
# ----------------------------------------------------------------------------
def make_psf(rng):
    """Per-frame PSF (Gaussian / Airy / defocus, 4x supersampled and integrated) with optional motion blur."""
    kind = rng.choice(["gauss", "airy", "defocus"], p=[0.55, 0.25, 0.2])
    if kind == "gauss":
        p = rng.uniform(0.5, 1.5)
        R = int(math.ceil(3 * p))
    elif kind == "airy":
        p = rng.uniform(0.7, 1.5)     # radius of the first dark ring in px
        R = int(math.ceil(2.3 * p)) + 1
    else:
        p = rng.uniform(0.7, 2.0)
        R = int(math.ceil(p + 1.5))
    n = 2 * R + 1
    g = (np.arange(n * SS) + 0.5) / SS - (R + 0.5)
    yy, xx = np.meshgrid(g, g, indexing="ij")
    r = np.hypot(xx, yy)
    if kind == "gauss":
        k = np.exp(-0.5 * (r / p) ** 2)
    elif kind == "airy":
        v = 3.8317 * r / p
        v[v == 0] = 1e-9
        k = (2 * special.j1(v) / v) ** 2 * np.exp(-0.5 * (r / (2.2 * p)) ** 2)
    else:
        k = np.clip(p + 0.5 / SS - r, 0, 1 / SS) * SS
        k = ndimage.gaussian_filter(k, 0.4 * SS)
    k = k.reshape(n, SS, n, SS).sum(axis=(1, 3))
    desc = {"psf": str(kind), "psf_p": round(float(p), 3)}
    if rng.random() < 0.15:
        L = rng.uniform(2, 9)
        a = rng.uniform(0, np.pi)
        M = int(math.ceil(L / 2)) + 1
        m = 2 * M + 1
        gm = (np.arange(m * SS) + 0.5) / SS - (M + 0.5)
        my, mx = np.meshgrid(gm, gm, indexing="ij")
        along = mx * math.cos(a) + my * math.sin(a)
        across = -mx * math.sin(a) + my * math.cos(a)
        mk = ((np.abs(along) <= L / 2) & (np.abs(across) <= 0.5 / SS + 1e-6)).astype(float)
        mk = mk.reshape(m, SS, m, SS).sum(axis=(1, 3))
        k = signal.convolve2d(k, mk)
        desc["motion_px"] = round(float(L), 2)
    k = k / k.sum()
    return k.astype(np.float64), desc


def blur_frame(img, psf):
    r = psf.shape[0] // 2
    pad = np.pad(img, r, mode="reflect")
    return signal.fftconvolve(pad, psf, mode="valid").astype(np.float32)


def optics_field(rng, R):
    """Vignetting / narcissus: additive radial term (centre darker or brighter)."""
    if rng.random() > 0.6:
        return None
    yy, xx = np.ogrid[0:H, 0:W]
    r2 = ((xx - W / 2 + rng.normal(0, 20)) ** 2 + (yy - H / 2 + rng.normal(0, 20)) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    return (rng.uniform(-0.1, 0.1) * R * (r2 - 0.5)).astype(np.float32)


# ----------------------------------------------------------------------------
# small objects: UAV targets and flying distractors (supersampled)
# ----------------------------------------------------------------------------
def _disk(bx, by, x, y, r):
    return ((bx - x) ** 2 + (by - y) ** 2) <= r * r


def _ell(bx, by, x, y, a, b):
    return ((bx - x) / a) ** 2 + ((by - y) / b) ** 2 <= 1.0


def _seg(bx, by, x0, y0, x1, y1, w):
    dx, dy = x1 - x0, y1 - y0
    t = np.clip(((bx - x0) * dx + (by - y0) * dy) / (dx * dx + dy * dy + 1e-12), 0, 1)
    return (bx - x0 - t * dx) ** 2 + (by - y0 - t * dy) ** 2 <= (w / 2) ** 2


def _put(img, m, v):
    np.maximum(img, m * v, out=img)


def shape_multirotor(rng, bx, by, wmin):
    img = np.zeros_like(bx)
    n = int(rng.choice([2, 3, 4, 4, 4, 4, 6, 6, 8]))
    rr = rng.uniform(0.1, 0.2)
    R = 0.5 - rr
    a0 = rng.choice([0.0, math.pi / n])
    rot = rng.uniform(0.1, 0.45)
    for k in range(n):
        a = a0 + 2 * math.pi * k / n
        cx, cy = R * math.cos(a), R * math.sin(a)
        _put(img, _disk(bx, by, cx, cy, rr), rot)
    armv = rng.uniform(0.35, 0.6)
    motv = rng.uniform(0.8, 1.0)
    mr = max(rng.uniform(0.04, 0.07), wmin / 2)
    for k in range(n):
        a = a0 + 2 * math.pi * k / n
        cx, cy = R * math.cos(a), R * math.sin(a)
        _put(img, _seg(bx, by, 0, 0, cx, cy, max(rng.uniform(0.03, 0.06), wmin)), armv)
        _put(img, _disk(bx, by, cx, cy, mr), motv)
    _put(img, _ell(bx, by, 0, 0, max(rng.uniform(0.1, 0.18), wmin), max(rng.uniform(0.07, 0.14), wmin)),
         rng.uniform(0.5, 1.0))
    if rng.random() < 0.4:
        _put(img, _disk(bx, by, rng.uniform(0.05, 0.12), 0, max(0.05, wmin / 2)), rng.uniform(0.5, 0.9))
    return img


def shape_fixed_wing(rng, bx, by, wmin, vtol=False):
    img = np.zeros_like(bx)
    L = rng.uniform(0.55, 0.95)
    if rng.random() < 0.2 and not vtol:            # flying wing / delta
        sweep = rng.uniform(0.15, 0.4)
        for s in (-1, 1):
            _put(img, _seg(bx, by, 0.2, 0, 0.2 - sweep, 0.5 * s, max(rng.uniform(0.1, 0.2), wmin)), rng.uniform(0.35, 0.6))
        _put(img, _ell(bx, by, 0.05, 0, max(0.2, wmin), max(0.07, wmin)), rng.uniform(0.5, 0.8))
        _put(img, _disk(bx, by, -0.1, 0, max(0.05, wmin / 2)), 1.0)
        return img
    xw = rng.uniform(-0.05, 0.15)
    sweep = rng.uniform(0, 0.15)
    chord = max(rng.uniform(0.07, 0.16), wmin)
    wv = rng.uniform(0.25, 0.55)
    for s in (-1, 1):
        _put(img, _seg(bx, by, xw, 0, xw - sweep, 0.5 * s, chord), wv)
    ht = rng.uniform(0.2, 0.35)
    xt = -L / 2 + 0.04
    for s in (-1, 1):
        _put(img, _seg(bx, by, xt, 0, xt - 0.03, ht / 2 * s, max(0.06, wmin)), wv)
    _put(img, _ell(bx, by, 0, 0, L / 2, max(rng.uniform(0.04, 0.06), wmin / 2)), rng.uniform(0.5, 0.8))
    ex = L / 2 - 0.03 if rng.random() < 0.5 else -L / 2 + 0.12
    _put(img, _disk(bx, by, ex, 0, max(rng.uniform(0.04, 0.07), wmin / 2)), 1.0)
    if vtol:
        yb = rng.uniform(0.18, 0.3)
        rr = rng.uniform(0.08, 0.13)
        for s in (-1, 1):
            _put(img, _seg(bx, by, -0.35, yb * s, 0.35, yb * s, max(0.03, wmin)), 0.45)
            for xm in (-0.35, 0.35):
                _put(img, _disk(bx, by, xm, yb * s, rr), rng.uniform(0.1, 0.3))
        for s in (-1, 1):
            for xm in (-0.35, 0.35):
                _put(img, _disk(bx, by, xm, yb * s, max(0.05, wmin / 2)), rng.uniform(0.8, 1.0))
    return img


def shape_vtol(rng, bx, by, wmin):
    return shape_fixed_wing(rng, bx, by, wmin, vtol=True)


def shape_helicopter(rng, bx, by, wmin):
    img = np.zeros_like(bx)
    _put(img, _disk(bx, by, 0.05, 0, rng.uniform(0.35, 0.5)), rng.uniform(0.08, 0.25))
    _put(img, _seg(bx, by, -0.05, 0, -0.5, 0, max(0.04, wmin)), 0.45)
    _put(img, _ell(bx, by, 0.1, 0, 0.22, max(rng.uniform(0.08, 0.12), wmin)), rng.uniform(0.5, 0.75))
    _put(img, _disk(bx, by, -0.5, 0.03, max(0.07, wmin / 2)), 0.25)
    _put(img, _disk(bx, by, 0.0, 0, max(0.06, wmin / 2)), 1.0)
    return img


def shape_blob(rng, bx, by, wmin):
    b = rng.uniform(0.5, 1.0)
    return np.exp(-0.5 * ((bx / 0.25) ** 2 + (by / (0.25 * b)) ** 2)).astype(bx.dtype)


def shape_bird(rng, bx, by, wmin):
    img = np.zeros_like(bx)
    flap = rng.uniform(0.25, 1.0)
    tipx = rng.uniform(-0.25, 0.1)
    ww = max(0.08, wmin)
    for s in (-1, 1):
        ex, ey = 0.0, 0.22 * s * flap
        _put(img, _seg(bx, by, 0.05, 0, ex, ey, ww), 0.7)
        _put(img, _seg(bx, by, ex, ey, tipx, 0.5 * s * flap, ww * 0.8), 0.6)
    _put(img, _ell(bx, by, 0, 0, 0.28, max(0.06, wmin / 2)), 1.0)
    _put(img, _disk(bx, by, 0.3, 0, max(0.05, wmin / 2)), 0.9)
    return img


def shape_airliner(rng, bx, by, wmin):
    img = np.zeros_like(bx)
    _put(img, _seg(bx, by, -0.5, 0, 0.5, 0, max(0.07, wmin)), 0.6)
    for s in (-1, 1):
        _put(img, _seg(bx, by, 0.08, 0, -0.15, 0.45 * s, max(0.1, wmin)), 0.4)
        _put(img, _seg(bx, by, -0.42, 0, -0.5, 0.15 * s, max(0.05, wmin)), 0.4)
    eng = [0.15, 0.28] if rng.random() < 0.4 else [0.17]
    for e in eng:
        for s in (-1, 1):
            _put(img, _disk(bx, by, 0.05 - 0.4 * e, e * s, max(0.035, wmin / 2)), 1.0)
    return img


SHAPES = {"multirotor": shape_multirotor, "fixed_wing": shape_fixed_wing, "vtol": shape_vtol,
          "helicopter": shape_helicopter, "blob": shape_blob, "bird": shape_bird, "airliner": shape_airliner}


def render_object(rng, shape, size, cx, cy, psf):
    """Object of extent `size` px centred at sub-pixel (cx, cy): 4x supersampled, integrated, PSF-blurred.

    Returns (patch, ox, oy): patch normalised to peak 1, top-left pixel (ox, oy) in frame coordinates."""
    half = int(math.ceil(0.6 * size)) + 1
    ox, oy = int(math.floor(cx)) - half, int(math.floor(cy)) - half
    n = 2 * half + 1
    g = (np.arange(n * SS, dtype=np.float64) + 0.5) / SS
    px = (ox + g - cx)[None, :]
    py = (oy + g - cy)[:, None]
    phi = rng.uniform(-0.3, 0.3)
    q = rng.uniform(0.25, 1.0) if shape not in ("blob",) else 1.0
    psi = rng.uniform(0, 2 * math.pi)
    x1 = px * math.cos(phi) + py * math.sin(phi)
    y1 = (-px * math.sin(phi) + py * math.cos(phi)) / q
    bx = (x1 * math.cos(psi) + y1 * math.sin(psi)) / size
    by = (-x1 * math.sin(psi) + y1 * math.cos(psi)) / size
    inten = SHAPES[shape](rng, bx, by, 0.35 / size)
    pix = inten.reshape(n, SS, n, SS).mean(axis=(1, 3))
    out = signal.convolve2d(pix, psf)
    k = psf.shape[0] // 2
    peak = np.abs(out).max()
    if peak <= 0:
        return None
    return out / peak, ox - k, oy - k


def box_of(contrib, ox, oy):
    """Box rule: bbox (pixel edges) of pixels with |contribution| >= 10 % of the peak, clipped."""
    a = np.abs(contrib)
    m = a >= 0.1 * a.max()
    rows = np.flatnonzero(m.any(axis=1))
    cols = np.flatnonzero(m.any(axis=0))
    x1, y1 = ox + cols[0], oy + rows[0]
    x2, y2 = ox + cols[-1] + 1, oy + rows[-1] + 1
    inside = x1 >= 0 and y1 >= 0 and x2 <= W and y2 <= H
    return (max(0, x1), max(0, y1), min(W, x2), min(H, y2)), inside


def add_patch(layer, patch, ox, oy):
    h, w = patch.shape
    x0, y0 = max(0, ox), max(0, oy)
    x1, y1 = min(W, ox + w), min(H, oy + h)
    if x0 >= x1 or y0 >= y1:
        return
    layer[y0:y1, x0:x1] += patch[y0 - oy:y1 - oy, x0 - ox:x1 - ox]


def _overlaps(box, occupied, margin=2):
    x1, y1, x2, y2 = box
    for (a1, b1, a2, b2) in occupied:
        if x1 < a2 + margin and a1 < x2 + margin and y1 < b2 + margin and b1 < y2 + margin:
            return True
    return False


def sample_point(rng, mask, border=0):
    sub = mask[::4, ::4]
    idx = np.flatnonzero(sub)
    if idx.size == 0:
        return None
    p = int(rng.choice(idx))
    y, x = 4 * (p // sub.shape[1]), 4 * (p % sub.shape[1])
    return x + rng.uniform(0, 4), y + rng.uniform(0, 4)


def target_size(rng):
    r = rng.random()
    if r < 0.1:
        return rng.uniform(2, 3)
    if r < 0.9:
        return rng.uniform(3, 10)
    return rng.uniform(10, 20)


def place_targets(rng, layer, psf, sigma, masks, occupied):
    """0-4 labelled UAVs; returns annotation dicts (bbox, kind, shape, contrast)."""
    r = rng.random()
    if r < 0.1:
        n = 0
    else:
        n = 1 + int(np.searchsorted(np.cumsum([0.45, 0.30, 0.15, 0.10]), rng.random() * 0.9999))
    anns = []
    for _ in range(n):
        shape = str(rng.choice(["multirotor", "fixed_wing", "vtol", "helicopter", "blob"], p=[0.4, 0.22, 0.12, 0.1, 0.16]))
        place = str(rng.choice(["sky", "cloud", "ground", "clutter", "border", "any"], p=[0.45, 0.13, 0.14, 0.08, 0.12, 0.08]))
        kind = str(rng.choice(["bright", "faint", "dark"], p=[0.5, 0.2, 0.3]))
        if kind == "bright":
            k = logu(rng, 6, 40)
        elif kind == "faint":
            k = rng.uniform(2, 5)
        else:
            k = -logu(rng, 4, 25)
        for _try in range(25):
            size = target_size(rng)
            if place == "border":
                e = int(rng.integers(0, 4))
                off = rng.uniform(0.6 * size + 3, 0.6 * size + 22)
                pt = [(off, rng.uniform(0, H)), (W - off, rng.uniform(0, H)),
                      (rng.uniform(0, W), off), (rng.uniform(0, W), H - off)][e]
            else:
                m = masks.get(place)
                pt = sample_point(rng, m) if m is not None else None
                if pt is None:
                    pt = sample_point(rng, masks["sky"]) or (rng.uniform(0, W), rng.uniform(0, H))
            res = render_object(rng, shape, size, pt[0], pt[1], psf)
            if res is None:
                continue
            patch, ox, oy = res
            box, inside = box_of(patch, ox, oy)
            if not inside or _overlaps(box, occupied):
                continue
            contrib = patch * (k * sigma)
            add_patch(layer, contrib, ox, oy)
            occupied.append(box)
            peak = contrib.ravel()[np.argmax(np.abs(contrib))]
            anns.append({"bbox": [int(box[0]), int(box[1]), int(box[2] - box[0]), int(box[3] - box[1])],
                         "kind": kind, "shape": shape, "contrast": round(float(peak / sigma), 3),
                         "placement": place, "center": [round(pt[0], 3), round(pt[1], 3)],
                         "extent_px": round(size, 3)})
            break
    return anns


def add_flying_distractors(rng, layer, psf, sigma, masks, occupied):
    """Birds, flocks, airliners (long), insects near the lens, ground hot spots, contrails. Unlabelled."""
    def put(shape, size, x, y, amp):
        res = render_object(rng, shape, size, x, y, psf)
        if res is None:
            return
        patch, ox, oy = res
        box, _ = box_of(patch, ox, oy)
        add_patch(layer, patch * amp, ox, oy)
        occupied.append(box)

    if rng.random() < 0.3:
        for _ in range(int(rng.integers(1, 4))):
            pt = sample_point(rng, masks["sky"]) or (rng.uniform(0, W), rng.uniform(0, H))
            put("bird", rng.uniform(2, 16), pt[0], pt[1], sigma * logu(rng, 3, 25) * rng.choice([1, 1, 1, -1]))
    if rng.random() < 0.1:          # flock
        pt = sample_point(rng, masks["sky"]) or (W / 2, H / 2)
        spread = rng.uniform(15, 90)
        size0 = rng.uniform(2, 8)
        amp0 = sigma * logu(rng, 3, 20)
        for _ in range(int(rng.integers(5, 31))):
            put("bird", size0 * rng.uniform(0.7, 1.3), pt[0] + rng.normal(0, spread), pt[1] + rng.normal(0, spread * 0.5),
                amp0 * rng.uniform(0.6, 1.3))
    if rng.random() < 0.05:         # far airliner: clearly long
        pt = sample_point(rng, masks["sky"]) or (W / 2, H / 4)
        put("airliner", rng.uniform(25, 70), pt[0], pt[1], sigma * logu(rng, 5, 30))
    if masks["ground"].any() and rng.random() < 0.45:   # vehicles, vents, people
        for _ in range(int(rng.integers(2, 16))):
            pt = sample_point(rng, masks["ground"])
            if pt is None:
                break
            put("blob", rng.uniform(1, 5), pt[0], pt[1], sigma * logu(rng, 3, 40))
    if rng.random() < 0.1:          # insect near the lens: large blurry blob
        yy, xx = np.ogrid[0:H, 0:W]
        x, y = rng.uniform(0, W), rng.uniform(0, H)
        s1, s2 = rng.uniform(6, 30), rng.uniform(6, 30)
        layer += (sigma * rng.uniform(2, 15) * rng.choice([-1, 1]) *
                  np.exp(-0.5 * (((xx - x) / s1) ** 2 + ((yy - y) / s2) ** 2))).astype(np.float32)
        occupied.append((int(x - 2 * s1), int(y - 2 * s2), int(x + 2 * s1), int(y + 2 * s2)))
    if rng.random() < 0.12:         # contrail
        tl = np.zeros((H, W), np.float32)
        x0, y0 = rng.uniform(-100, W + 100), rng.uniform(-50, H * 0.7)
        a = rng.uniform(0, 2 * np.pi)
        L = rng.uniform(100, 700)
        n = int(L // 4) + 2
        for i in range(n):
            t = i / (n - 1)
            x, y = x0 + t * L * math.cos(a), y0 + t * L * math.sin(a)
            if 0 <= x < W and 0 <= y < H:
                tl[int(y), int(x)] = 1.0
        tl = ndimage.gaussian_filter(ndimage.maximum_filter(tl, 3), rng.uniform(1, 3))
        if tl.max() > 0:
            layer += tl / tl.max() * sigma * rng.uniform(2, 10) * rng.choice([-1, 1]) * (masks["sky"] | (rng.random() < 0.3))
            ys, xs = np.nonzero(tl > 0.05 * tl.max())
            # mark its footprint coarsely so targets avoid it
            for yb in range(0, H, 32):
                for xb in range(0, W, 32):
                    if tl[yb:yb + 32, xb:xb + 32].max() > 0.1 * tl.max():
                        occupied.append((xb, yb, xb + 32, yb + 32))


# ----------------------------------------------------------------------------
# sensor
# ----------------------------------------------------------------------------
def sensor(rng, img, sigma, R):
    img = img + sigma * rng.standard_normal((H, W)).astype(np.float32)
    if rng.random() < 0.8:
        img += sigma * rng.uniform(0, 1.2) * rng.standard_normal(W).astype(np.float32)[None, :]
    if rng.random() < 0.6:
        img += sigma * rng.uniform(0, 0.6) * rng.standard_normal(H).astype(np.float32)[:, None]
    if rng.random() < 0.5:       # 1/f-like structured noise
        img += sigma * rng.uniform(0.2, 1.5) * noise_field(rng, (H, W), rng.uniform(0.8, 2.0))
    if rng.random() < 0.6:       # low-frequency gain non-uniformity
        m = float(img.mean())
        img = m + (img - m) * (1 + rng.uniform(0, 0.04) * smooth_noise(rng, (H, W), 3.0, down=8))
    nb = int(rng.integers(0, 41))
    if nb:
        ys, xs = rng.integers(0, H, nb), rng.integers(0, W, nb)
        lo, hi = np.percentile(img[::8, ::8], [1, 99])
        vals = np.where(rng.random(nb) < 0.5, lo - rng.uniform(0, 0.5, nb) * R, hi + rng.uniform(0, 1, nb) * R)
        img[ys, xs] = vals
    if rng.random() < 0.3:       # DDE-like sharpening -> halos
        img = img + rng.uniform(0.3, 1.5) * (img - ndimage.gaussian_filter(img, rng.uniform(1, 2.5)))
    return img.astype(np.float32)


# ----------------------------------------------------------------------------
# display / output mapping
# ----------------------------------------------------------------------------
def to_16bit(rng, img, R, black_hot):
    sub = img[::2, ::2]
    lo, hi = np.percentile(sub, [0.05, 99.95])
    hi = max(hi, lo + 1e-3)
    span = logu(rng, 250, 3000) if R < 5 else logu(rng, 300, 13500)
    off = rng.uniform(WIN_LO + 50, WIN_HI - 50 - span)
    c = off + span * (img - lo) / (hi - lo)
    c = np.clip(np.rint(c), WIN_LO, WIN_HI)
    if black_hot:
        c = 54000 - c
    return c.astype(np.uint16)


def to_8bit(rng, img, black_hot):
    """AGC: percentile linear stretch, plateau histogram equalisation, or a blend."""
    sub = img[::2, ::2]
    clip_hot = rng.random() < 0.25
    plo = rng.uniform(0, 1.5)
    phi = rng.uniform(94, 99) if clip_hot else rng.uniform(99, 100)
    lo, hi = np.percentile(sub, [plo, phi])
    hi = max(hi, lo + 1e-3)
    lin = np.clip((img - lo) / (hi - lo), 0, 1)
    mode = rng.choice(["linear", "plateau", "blend"], p=[0.35, 0.25, 0.4])
    if mode == "linear":
        out = lin
    else:
        mn, mx = float(sub.min()), float(sub.max())
        hist, edges = np.histogram(sub, bins=1024, range=(mn, mx + 1e-6))
        nz = hist[hist > 0]
        plateau = max(1.0, rng.uniform(0.3, 5.0) * nz.mean())
        hist = np.minimum(hist, plateau)
        cdf = np.cumsum(hist)
        cdf = cdf / cdf[-1]
        he = np.interp(img, edges[1:], cdf).astype(np.float32)
        out = he if mode == "plateau" else (lambda a: a * he + (1 - a) * lin)(rng.uniform(0.2, 0.8))
    if rng.random() < 0.3:
        out = np.clip(out, 0, 1) ** rng.uniform(0.75, 1.3)
    o_lo = rng.uniform(0, 30) if rng.random() < 0.3 else 0.0
    o_hi = rng.uniform(215, 255) if rng.random() < 0.3 else 255.0
    v = np.clip(np.rint(o_lo + (o_hi - o_lo) * out), 0, 255).astype(np.uint8)
    if black_hot:
        v = 255 - v
    return v


# ----------------------------------------------------------------------------
# scenes
# ----------------------------------------------------------------------------
# name: (weight, elevation range of the frame centre, in units of the vertical FOV when |v| < 2, else degrees)
SCENES = {
    "clear_sky": (6, (-0.3, 1.2)), "cumulus": (8, (-0.4, 1.5)), "stratus": (5, (-0.4, 1.2)),
    "cirrus": (4, (-0.2, 1.5)), "haze": (4, (-0.5, 0.8)), "fog": (2, (-0.5, 0.6)),
    "night_sky": (5, (-0.3, 1.5)), "looking_up": (5, (0.6, 80.0)), "mountains": (6, (-0.3, 0.6)),
    "desert": (4, (-0.45, 0.45)), "snow": (4, (-0.45, 0.45)), "forest": (4, (-0.45, 0.45)),
    "farmland": (4, (-0.45, 0.45)), "river_lake": (4, (-0.5, 0.4)), "sea": (5, (-0.45, 0.45)),
    "harbour": (3, (-0.3, 0.4)), "industrial": (4, (-0.3, 0.45)), "wind_turbines": (3, (-0.2, 0.5)),
    "urban": (4, (-0.3, 0.45)), "road": (3, (-0.5, 0.3)), "airfield": (3, (-0.5, 0.3)),
    "power_lines": (3, (-0.2, 0.5)), "looking_down": (4, (-60.0, -0.6)),
}
GROUND_FOR = {"desert": "desert", "snow": "snow", "forest": "forest", "farmland": "farmland",
              "river_lake": "river", "sea": "sea", "harbour": "sea", "road": "road", "airfield": "airfield",
              "urban": "urban", "industrial": "urban"}


def build_scene(rng, name):
    geo = Geo(rng, SCENES[name][1])
    ctx = {"night": name == "night_sky" or rng.random() < 0.2, "cloud": np.zeros((H, W), np.float32),
           "clutter": np.zeros((H, W), bool), "solid": np.zeros((H, W), bool),
           "ground": np.zeros((H, W), bool), "sun_u": None}
    img = sky_layer(rng, geo, ctx)
    # clouds
    cl = {"cumulus": "cumulus", "stratus": "stratus", "cirrus": "cirrus"}.get(name)
    if cl is None and name not in ("clear_sky", "night_sky") and rng.random() < 0.45:
        cl = str(rng.choice(["cumulus", "stratus", "cirrus"], p=[0.5, 0.2, 0.3]))
    if name == "looking_up" and rng.random() < 0.7:
        cl = str(rng.choice(["cumulus", "stratus", "cirrus"]))
    if cl:
        {"cumulus": clouds_cumulus, "stratus": clouds_stratus, "cirrus": clouds_cirrus}[cl](rng, img, geo, ctx)
        if cl == "cirrus" and rng.random() < 0.3:
            clouds_cumulus(rng, img, geo, ctx)
    if name == "mountains" or (name in ("desert", "snow", "forest", "river_lake", "clear_sky", "cumulus")
                               and rng.random() < 0.3):
        mountains(rng, img, geo, ctx)
    # ground
    kind = GROUND_FOR.get(name)
    if kind is None:
        kind = str(rng.choice(["grass", "desert", "snow", "forest", "farmland", "river", "road", "urban"]))
    ground_layer(rng, img, geo, ctx, kind)
    if name in ("forest", "farmland", "river_lake") or (kind in ("grass", "farmland") and rng.random() < 0.3):
        tree_line(rng, img, geo, ctx)
    if name == "haze" or rng.random() < 0.15:
        haze(rng, img, geo, ctx, rng.uniform(0.3, 0.85))
    # structures
    if name == "urban" or (name == "road" and rng.random() < 0.3):
        skyline(rng, img, geo, ctx)
    if name == "industrial":
        industrial(rng, img, geo, ctx)
    if name == "harbour":
        ships(rng, img, geo, ctx)
    if name == "wind_turbines" or rng.random() < 0.04:
        wind_turbines(rng, img, geo, ctx)
    if name == "power_lines" or rng.random() < 0.06:
        power_lines(rng, img, geo, ctx)
    if name == "fog":
        fog(rng, img, geo, ctx)
    return img, geo, ctx


# ----------------------------------------------------------------------------
# one frame
# ----------------------------------------------------------------------------
def render_frame(seed, idx):
    rng = np.random.default_rng([seed, idx])
    names = list(SCENES)
    wts = np.array([SCENES[n][0] for n in names], float)
    name = str(rng.choice(names, p=wts / wts.sum()))
    img, geo, ctx = build_scene(rng, name)

    p1, p99 = np.percentile(img[::4, ::4], [1, 99])
    R = max(float(p99 - p1), 0.3)
    if (not ctx["night"] or rng.random() < 0.5) and rng.random() < 0.12:
        sun_glare(rng, img, geo, ctx, R)

    psf, psf_desc = make_psf(rng)
    img = blur_frame(img, psf)
    sigma = R * logu(rng, 0.003, 0.03)

    sky = (geo.d > 2) & ~ctx["solid"]
    masks = {"sky": sky, "cloud": sky & (ctx["cloud"] > 0.5), "ground": ctx["ground"] & ~ctx["solid"],
             "clutter": ndimage.binary_dilation(ctx["clutter"][::2, ::2], iterations=3).repeat(2, 0).repeat(2, 1),
             "any": np.ones((H, W), bool)}
    for k in ("cloud", "ground", "clutter"):
        if not masks[k].any():
            masks[k] = None
    if not sky.any():
        masks["sky"] = masks["any"]

    layer = np.zeros((H, W), np.float32)
    occupied = []
    if ctx["night"] and rng.random() < 0.7:
        stars(rng, layer, psf, sky, sigma)
    if rng.random() < 0.07:
        rl = np.zeros((H, W), np.float32)
        rain(rng, rl, sigma)
        layer += ndimage.gaussian_filter(rl, 0.7)
    add_flying_distractors(rng, layer, psf, sigma, {k: (v if v is not None else np.zeros((H, W), bool))
                                                     for k, v in masks.items()}, occupied)
    anns = place_targets(rng, layer, psf, sigma, masks, occupied)

    img = img + layer
    of = optics_field(rng, R)
    if of is not None:
        img += of
    img = sensor(rng, img, sigma, R)

    black_hot = rng.random() < ctx_black_hot_p(seed)
    bits = 16 if rng.random() < 0.5 else 8
    out = to_16bit(rng, img, R, black_hot) if bits == 16 else to_8bit(rng, img, black_hot)
    lo_code, hi_code = int(out.min()), int(out.max())
    for an in anns:           # fraction of box pixels at the display clip levels (AGC / window saturation)
        x, y, w, h = an["bbox"]
        b = out[y:y + h, x:x + w]
        an["sat_frac"] = round(float(np.mean((b == lo_code) | (b == hi_code))), 3)
    meta = {"bit_depth": bits, "polarity": "black_hot" if black_hot else "white_hot", "scene": name,
            "target_absent": len(anns) == 0, "noise_sigma_K": round(float(sigma), 5),
            "scene_range_K": round(R, 3), "roll_deg": round(math.degrees(geo.roll), 2),
            "fov_deg": round(geo.fov, 2), **psf_desc}
    return out, meta, anns


def ctx_black_hot_p(seed):
    """Black-hot probability for the whole set: drawn from the seed only, in [0.25, 0.35]."""
    return float(np.random.default_rng([seed, 987654321]).uniform(0.25, 0.35))


def _work(args):
    seed, idx, outdir = args
    arr, meta, anns = render_frame(seed, idx)
    fn = f"train_{idx:05d}.png"
    Image.fromarray(arr).save(os.path.join(outdir, "train", fn))
    return idx, fn, meta, anns


def print_stats(coco, dt):
    imgs, anns = coco["images"], coco["annotations"]
    n = len(imgs)
    print(f"frames {n}, time {dt:.1f} s, {dt / max(n, 1):.3f} s/frame (wall)")
    per = np.bincount([a["image_id"] for a in anns], minlength=n + 1)[1:]
    print("boxes/frame: mean %.2f, hist %s, target_absent %.1f %%" %
          (per.mean(), np.bincount(per).tolist(), 100 * np.mean([i["target_absent"] for i in imgs])))
    if anns:
        w = np.array([a["bbox"][2] for a in anns])
        h = np.array([a["bbox"][3] for a in anns])
        c = np.array([a["contrast"] for a in anns])
        m = np.maximum(w, h)
        print("box max-side percentiles (5,25,50,75,95):", np.percentile(m, [5, 25, 50, 75, 95]).round(1).tolist())
        print("box area percentiles (5,25,50,75,95):", np.percentile(w * h, [5, 25, 50, 75, 95]).round(1).tolist())
        for key in ("kind", "shape", "placement"):
            vals, cnt = np.unique([a[key] for a in anns], return_counts=True)
            print(f"{key}:", dict(zip(vals.tolist(), cnt.tolist())))
        print("fraction |contrast| >= 5: %.3f" % np.mean(np.abs(c) >= 5))
    for key in ("bit_depth", "polarity", "scene"):
        vals, cnt = np.unique([str(i[key]) for i in imgs], return_counts=True)
        print(f"{key}:", dict(zip(vals.tolist(), cnt.tolist())))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=4444)
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--jobs", type=int, default=1)
    a = ap.parse_args()
    os.makedirs(os.path.join(a.out, "train"), exist_ok=True)
    t0 = time.time()
    tasks = [(a.seed, i, a.out) for i in range(a.frames)]
    if a.jobs > 1:
        with Pool(a.jobs) as pool:
            results = list(pool.imap(_work, tasks, chunksize=4))
    else:
        results = [_work(t) for t in tasks]
    images, annotations = [], []
    for idx, fn, meta, anns in sorted(results, key=lambda r: r[0]):
        images.append({"id": idx + 1, "file_name": fn, "width": W, "height": H, **meta})
        for an in anns:
            x, y, w, h = an["bbox"]
            annotations.append({"id": len(annotations) + 1, "image_id": idx + 1, "category_id": 1,
                                "bbox": [x, y, w, h], "area": w * h, "iscrowd": 0, **{k: v for k, v in an.items() if k != "bbox"}})
    coco = {"info": {"seed": a.seed, "frames": a.frames, "generator": GENERATOR,
                     "description": "synthetic LWIR tiny-UAV training frames (domain randomized)",
                     "black_hot_p": round(ctx_black_hot_p(a.seed), 4)},
            "images": images, "annotations": annotations, "categories": [{"id": 1, "name": "uav"}]}
    with open(os.path.join(a.out, "train.json"), "w") as f:
        json.dump(coco, f)
    print_stats(coco, time.time() - t0)


if __name__ == "__main__":
    main()
