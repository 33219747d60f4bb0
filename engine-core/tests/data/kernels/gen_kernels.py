"""Expected outputs for engine-core/tests/kernels.rs, computed with PyTorch.

Run from this directory with the reference environment (repository root:
python3 -m venv golden-tests/.venv && golden-tests/.venv/bin/pip install -r golden-tests/reference/requirements.txt):
    ../../../../golden-tests/.venv/bin/python gen_kernels.py
Writes one <case>.f32 file (raw little-endian float32, row-major) per case.

Inputs are not stored: both sides build them from the same formula,
    gen(n, a, b, s, o)[i] = float32(o + s * sin(a * i + b))   (sin in float64)
which tests/kernels.rs reimplements (`gen`). Python's math.sin and Rust's
f64::sin both call the C library's sin, and the float32 rounding hides any
last-bit difference in any case.

torch is pinned to its non-FMA scalar CPU kernels (ATEN_CPU_CAPABILITY=default)
and one thread so the bilinear-resize outputs are reproducible bit for bit on
any x86 machine; AVX2/AVX-512 builds contract some products into FMAs and
differ by 1-3 ulp.
"""
import os

os.environ["ATEN_CPU_CAPABILITY"] = "default"

import math  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

torch.set_num_threads(1)


def gen(n, a=0.37, b=0.1, s=1.0, o=0.0):
    return torch.tensor(np.array([o + s * math.sin(a * i + b) for i in range(n)], dtype=np.float64).astype(np.float32))


def save(name, t):
    arr = t.detach().contiguous().numpy().astype("<f4")
    arr.tofile(name + ".f32")
    print(f"{name}: {arr.size} floats")


# -- conv2d: (name, c_in, h, w, c_out, k, stride, pad) ------------------------
# x = gen(c_in*h*w), weight = gen(c_out*c_in*k*k, 0.73, 0.5, 0.2), bias = gen(c_out, 1.3, 0.2, 0.1)
CONVS = [
    ("conv_7x7_s2_p3", 3, 19, 21, 4, 7, 2, 3),
    ("conv_3x3_s1_p1", 5, 9, 8, 6, 3, 1, 1),
    ("conv_3x3_s2_p1", 4, 11, 10, 3, 3, 2, 1),
    ("conv_1x1_s2_p0", 6, 9, 7, 5, 1, 2, 0),
    ("conv_1x1_s1_p0", 7, 5, 6, 3, 1, 1, 0),
    ("conv_3x3_s1_p1_wide", 16, 20, 23, 8, 3, 1, 1),
]
for name, ci, h, w, co, k, s, p in CONVS:
    x = gen(ci * h * w).view(1, ci, h, w)
    wt = gen(co * ci * k * k, 0.73, 0.5, 0.2).view(co, ci, k, k)
    b = gen(co, 1.3, 0.2, 0.1)
    save(name, F.conv2d(x, wt, b, stride=s, padding=p)[0])

# -- max_pool2d 3x3 s2 p1: (name, c, h, w), x = gen(c*h*w, 0.91, 0.3) ---------
for name, c, h, w in [("maxpool_3x17x12", 3, 17, 12), ("maxpool_2x1x1", 2, 1, 1), ("maxpool_1x2x5", 1, 2, 5), ("maxpool_2x8x9", 2, 8, 9)]:
    x = gen(c * h * w, 0.91, 0.3).view(1, c, h, w)
    save(name, F.max_pool2d(x, 3, stride=2, padding=1)[0])

# -- group_norm: x = gen(c*hw, 0.37, 0.1, s, o), gamma = gen(c, 0.5, 0.3, 0.5, 1), beta = gen(c, 0.9, 0.7, 0.1)
x = gen(8 * 100, 0.37, 0.1, 2.0, 3.0).view(1, 8, 10, 10)
save("group_norm_8x100_g4", F.group_norm(x, 4, gen(8, 0.5, 0.3, 0.5, 1.0), gen(8, 0.9, 0.7, 0.1), 1e-5)[0])
# 32 channels x 64x64, 8 groups; only every 97th output is stored.
x = gen(32 * 4096, 0.37, 0.1, 1.0, 0.5).view(1, 32, 64, 64)
y = F.group_norm(x, 8, gen(32, 0.5, 0.3, 0.5, 1.0), gen(32, 0.9, 0.7, 0.1), 1e-5)[0].reshape(-1)
save("group_norm_32x4096_g8_every97", y[::97])

# -- layer_norm: rows 7, d 256, x = gen(7*256, 0.37, 0.1, 3, 1), gamma/beta as above (d entries)
x = gen(7 * 256, 0.37, 0.1, 3.0, 1.0).view(7, 256)
save("layer_norm_7x256", F.layer_norm(x, (256,), gen(256, 0.5, 0.3, 0.5, 1.0), gen(256, 0.9, 0.7, 0.1), 1e-5))

# -- softmax ------------------------------------------------------------------
save("softmax_rows_5x37", torch.softmax(gen(5 * 37, 0.37, 0.1, 30.0).view(5, 37), -1))
save("softmax_1000", torch.softmax(gen(1000, 0.37, 0.1, 10.0), 0))

# -- sigmoid: specials followed by gen(64, 0.37, 0.1, 12) ----------------------
SPECIAL = [-math.inf, -100.0, -20.0, -5.0, -1.0, -1e-3, 0.0, 1e-3, 1.0, 5.0, 20.0, 100.0, math.inf]
save("sigmoid", torch.sigmoid(torch.cat([torch.tensor(SPECIAL, dtype=torch.float32), gen(64, 0.37, 0.1, 12.0)])))

# -- bilinear resize: (name, c, h, w, oh, ow), x = gen(c*h*w, 0.37, 0.1) -------
RESIZES = [
    ("resize_1x480x640_to_128x128", 1, 480, 640, 128, 128),
    ("resize_2x16x16_to_64x64", 2, 16, 16, 64, 64),
    ("resize_3x64x64_to_8x8", 3, 64, 64, 8, 8),
    ("resize_2x37x23_to_50x17", 2, 37, 23, 50, 17),
    ("resize_1x20x30_to_70x61", 1, 20, 30, 70, 61),
    ("resize_1x12x20_to_12x7", 1, 12, 20, 12, 7),
]
for name, c, h, w, oh, ow in RESIZES:
    x = gen(c * h * w).view(1, c, h, w)
    save(name, F.interpolate(x, size=(oh, ow), mode="bilinear", align_corners=False, antialias=False)[0])
