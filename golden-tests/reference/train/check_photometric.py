#!/usr/bin/env python3
"""Check train.py --photometric (issue 20): the random display / sensor chain keeps the labels true.

Hand-computed values and properties, no data needed:
1. P = 0 returns the frame itself and draws nothing from the stream;
2. tone_map: without equalization, gamma 1 and no quantization the frame's min and max land on
   offset and offset + span; with every option on, no pixel changes rank (sorted input -> non-decreasing
   output) and quantized values are multiples of 1/255;
3. unsharp3 of a constant frame is the frame; of a unit impulse (amount a): 1 + a * 8/9 at the impulse,
   -a/9 at its 8 neighbours, 0 further away;
4. smooth_field: vignette alone is 1 at the centre of an odd frame, 0.5 at the side centres, 0 at the
   corners; a constant grid c alone is amp * c everywhere;
5. outside_boxes: a box over pixel columns 10..13 and rows 20..23, margin 3: columns 7..16 and rows
   17..26 are inside, 6, 17, 16 and 27 outside;
6. photometric over 400 draws with P = 1 on a frame with two targets: the shape, the dtype and [0, 1]
   kept; no pixel of a box grown by 3 px is stuck at 0 or 1 (a defect), while defects do appear outside.
Usage: golden-tests/.venv/bin/python golden-tests/reference/train/check_photometric.py
Exit status 1 when a check fails.
"""
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train  # noqa: E402


def main():
    torch.set_num_threads(1)
    fails = []

    def check(name, ok, detail=""):
        print(f"{'ok  ' if ok else 'FAIL'} {name} {detail}")
        if not ok:
            fails.append(name)

    g = torch.Generator().manual_seed(0)
    x = (torch.rand(1, 64, 80, generator=g) * 0.4 + 0.3).float()
    boxes = torch.tensor([[0.5, 0.5, 0.05, 0.0625]])
    # 1
    rng = np.random.default_rng(1)
    before = rng.bit_generator.state
    check("1 P=0 identity", train.photometric(x, boxes, rng, 0.0) is x and rng.bit_generator.state == before)
    # 2
    v = x[0].double()
    u = train.tone_map(v, None, 1.0, 0.2, 0.5, False)
    check("2 min/max to offset/offset+span", abs(float(u.min()) - 0.2) < 1e-12 and abs(float(u.max()) - 0.7) < 1e-12,
          f"{float(u.min()):.12f} {float(u.max()):.12f}")
    vs = torch.sort(v.flatten()).values.reshape(v.shape)
    uq = train.tone_map(vs, 0.6, 1.3, 0.1, 0.8, True).flatten()
    check("2 rank kept", bool((uq[1:] >= uq[:-1]).all()))
    check("2 8-bit levels", bool(((uq * 255 - (uq * 255).round()).abs() < 1e-9).all()))
    # 3
    c = torch.full((9, 9), 0.37, dtype=torch.float64)
    check("3 unsharp constant", float((train.unsharp3(c, 0.7) - c).abs().max()) < 1e-15)
    imp = torch.zeros(9, 9, dtype=torch.float64)
    imp[4, 4] = 1.0
    us = train.unsharp3(imp, 0.6)
    want = torch.zeros(9, 9, dtype=torch.float64)
    want[3:6, 3:6] = -0.6 / 9
    want[4, 4] = 1 + 0.6 * 8 / 9
    check("3 unsharp impulse", float((us - want).abs().max()) < 1e-12, f"{float((us - want).abs().max()):.1e}")
    # 4
    f = train.smooth_field(9, 11, np.zeros((3, 4)), 0.0, 1.0)
    check("4 vignette centre/side/corner", abs(float(f[4, 5]) - 1) < 1e-12 and abs(float(f[0, 5]) - 0.5) < 1e-12
          and abs(float(f[4, 0]) - 0.5) < 1e-12 and abs(float(f[0, 0])) < 1e-12)
    f = train.smooth_field(9, 11, np.full((3, 4), -0.4), 0.25, 0.0)
    check("4 constant grid", float((f + 0.1).abs().max()) < 1e-12)
    # 5: box x 10..14 (exclusive), y 20..24 in a 64 x 80 frame
    b = torch.tensor([[12 / 80, 22 / 64, 4 / 80, 4 / 64]])
    ys = np.array([22, 22, 22, 22, 17, 16, 26, 27])
    xs = np.array([7, 6, 16, 17, 12, 12, 12, 12])
    ok = train.outside_boxes(ys, xs, b, 64, 80, 3)
    check("5 grown box edges", ok.tolist() == [False, True, False, True, False, True, False, True], str(ok.tolist()))
    # 6
    H, W = 96, 128
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    frame = 0.45 + 0.05 * torch.sin(xx / 9) * torch.cos(yy / 13)
    tb = torch.tensor([[40.5 / W, 30.5 / H, 5 / W, 5 / H], [90.5 / W, 70.5 / H, 7 / W, 7 / H]])
    for cx, cy, s in ((40.5, 30.5, 1.0), (90.5, 70.5, 1.5)):
        frame = frame + 0.1 * torch.exp(-((xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2) / (2 * s * s))
    frame[0, 0], frame[H - 1, W - 1] = 0.1, 0.9  # the extremes, far from the boxes
    frame = frame.float()[None]
    grown = ~torch.from_numpy(train.outside_boxes(yy.long().flatten().numpy(), xx.long().flatten().numpy(), tb, H, W, 3)
                              ).reshape(H, W)
    rng = np.random.default_rng(5)
    shape_ok = in_box_stuck = outside_stuck = 0
    for _ in range(400):
        o = train.photometric(frame, tb, rng, 1.0)
        shape_ok += o.shape == frame.shape and o.dtype == frame.dtype and float(o.min()) >= 0 and float(o.max()) <= 1
        stuck = (o[0] == 0) | (o[0] == 1)
        stuck[0, 0] = stuck[H - 1, W - 1] = False
        in_box_stuck += int((stuck & grown).sum())
        outside_stuck += int((stuck & ~grown).sum())
    check("6 shape/dtype/range", shape_ok == 400, f"{shape_ok}/400")
    check("6 no defect in a grown box", in_box_stuck == 0, f"{in_box_stuck} stuck pixels in boxes")
    check("6 defects outside", outside_stuck > 0, f"{outside_stuck} stuck pixels outside")
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
