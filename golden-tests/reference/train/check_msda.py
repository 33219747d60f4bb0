#!/usr/bin/env python3
"""Checks msda_cpu's fused kernel against the grid_sample path of train.msda (developer tooling:
run by hand after changing either; CI runs no Python).

1. torch.autograd.gradcheck of the kernel in float64 (value, locations, attention weights), with
   locations that fall outside the levels and on their borders (the zero-padding rule);
2. the kernel against the grid_sample formulation, values and the three gradients, float64 at
   small shapes (agreement to rounding) and float32 at the encoder's shapes of a 512x640 input;
3. the same bits at 1 and 2 threads.

Usage: python check_msda.py  (prints the differences, exits 1 on a failure)"""
import sys

import torch

import msda_cpu
from train import grid_sample_core as grid_sample_path  # the formulation --msda torch trains with


def inputs(B, Q, nh, hd, shapes, npt, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, nh, hd, generator=g, dtype=dtype)
    # locations from -0.3 to 1.3: outside the level, across its border, inside
    loc = torch.rand(B, Q, nh, len(shapes), npt, 2, generator=g, dtype=dtype) * 1.6 - 0.3
    attn = torch.softmax(torch.randn(B, Q, nh, len(shapes) * npt, generator=g, dtype=dtype), -1)
    return value, loc, attn.view(B, Q, nh, len(shapes), npt)


def compare(value, shapes, loc, attn, skip_loc=None):
    """Max |difference| relative to max |reference| of the output and of each gradient; `skip_loc`
    (a mask of loc's shape) leaves taps out of the location gradient: on a pixel centre bilinear
    interpolation has a kink, and which one-sided derivative each path takes depends on the last
    bit of the computed coordinate."""
    res = []
    outs = []
    for f in (msda_cpu.msda_core, grid_sample_path):
        v, lc, a = (t.clone().requires_grad_(True) for t in (value, loc, attn))
        o = f(v, shapes, lc, a)
        go = torch.cos(torch.arange(o.numel(), dtype=o.dtype)).view_as(o)
        (o * go).sum().backward()
        outs.append((o.detach(), v.grad, lc.grad, a.grad))
    if skip_loc is not None:
        for o in outs:
            o[2][skip_loc] = 0
    for name, x, y in zip(("out", "d value", "d loc", "d attn"), outs[0], outs[1]):
        res.append((name, float((x - y).abs().max() / y.abs().max().clamp(min=1e-30))))
    return res


def main():
    ok = True
    shapes = [(5, 7), (3, 4), (2, 2)]
    value, loc, attn = inputs(2, 6, 2, 3, shapes, 2, torch.float64, 1)
    # a few taps exactly on pixel centres and on the level's edges
    loc[0, 0, 0, 0, 0] = torch.tensor([0.5 / 7, 0.5 / 5], dtype=torch.float64)
    loc[0, 1, 0, 0, 0] = torch.tensor([1.0, 1.0], dtype=torch.float64)
    loc[0, 2, 0, 0, 0] = torch.tensor([0.0, 0.0], dtype=torch.float64)
    sh = torch.tensor(shapes, dtype=torch.long)
    st = torch.tensor([0, 35, 47], dtype=torch.long)
    f = lambda v, lc, a: msda_cpu.MSDAFunction.apply(v, sh, st, lc, a, torch.zeros(0, dtype=v.dtype))  # noqa: E731
    # away from the kinks of bilinear interpolation (integer pixel coordinates) gradcheck's finite
    # differences are exact; the three pinned taps sit on kinks, so check them by value only
    gl = loc.clone()
    gl[0, :3, 0, 0, 0] = torch.tensor([0.31, 0.47], dtype=torch.float64)
    passed = torch.autograd.gradcheck(f, (value.requires_grad_(), gl.requires_grad_(), attn.requires_grad_()),
                                      eps=1e-6, atol=1e-7, raise_exception=False)
    print(f"gradcheck float64: {passed}")
    ok &= passed
    for dtype, tol, args in ((torch.float64, 1e-12, (2, 6, 2, 3, shapes, 2)),
                             (torch.float32, 2e-5, (2, 6800, 8, 8, [(64, 80), (32, 40), (16, 20), (8, 10)], 4))):
        v, lc, a = inputs(*args, dtype, 2)
        skip = None
        if dtype == torch.float64:
            lc[0, :3, 0, 0, 0] = loc[0, :3, 0, 0, 0].detach()
            skip = torch.zeros_like(lc, dtype=torch.bool)
            skip[0, 0, 0, 0, 0] = True  # the pixel-centre tap (the two border taps are compared)
        for name, d in compare(v, args[4], lc, a, skip):
            good = d <= tol
            ok &= good
            print(f"{str(dtype):14s} {name:8s} max |fused - grid_sample| / max |grid_sample| = {d:.2e} "
                  f"{'ok' if good else 'FAIL'} (<= {tol:g})")
    # the offset form (the encoder's): location = ref + off / (W_l, H_l), ref without gradient
    for dtype, tol, args in ((torch.float64, 1e-12, (2, 6, 2, 3, shapes, 2)),
                             (torch.float32, 2e-5, (2, 6800, 8, 8, [(64, 80), (32, 40), (16, 20), (8, 10)], 4))):
        v, lc, a = inputs(*args, dtype, 4)
        ref = torch.rand(args[0], args[1], 2, dtype=dtype, generator=torch.Generator().manual_seed(5))
        wh = torch.tensor([[w, h] for h, w in args[4]], dtype=dtype)[None, None, None, :, None, :]
        off = (lc - ref[:, :, None, None, None, :]) * wh
        outs = []
        for f in ("fused", "grid_sample"):
            vv, oo, aa = (t.clone().requires_grad_(True) for t in (v, off, a))
            if f == "fused":
                o = msda_cpu.msda_core(vv, args[4], oo, aa, ref=ref)
            else:
                o = grid_sample_path(vv, args[4], ref[:, :, None, None, None, :] + oo / wh, aa)
            go = torch.cos(torch.arange(o.numel(), dtype=o.dtype)).view_as(o)
            (o * go).sum().backward()
            outs.append((o.detach(), vv.grad, oo.grad, aa.grad))
        # the two forms round the pixel coordinate differently, so a tap within rounding of a pixel
        # centre may take the other one-sided derivative (see compare): leave those out of d off
        px = ref[:, :, None, None, None, :] * wh + off - 0.5
        kink = ((px - px.round()).abs() < 1e-4).any(-1, keepdim=True).expand_as(off)
        for o in outs:
            o[2][kink] = 0
        print(f"{str(dtype):14s} offset form: {int(kink[..., 0].sum())} of {kink[..., 0].numel()} taps "
              f"within 1e-4 px of a pixel centre left out of d off")
        for name, x, y in zip(("out", "d value", "d off", "d attn"), *outs):
            d = float((x - y).abs().max() / y.abs().max().clamp(min=1e-30))
            good = d <= (tol if dtype == torch.float64 else 1e-4)
            ok &= good
            print(f"{str(dtype):14s} {name:8s} offset form: {d:.2e} {'ok' if good else 'FAIL'}")
    v, lc, a = inputs(2, 6800, 8, 8, [(64, 80), (32, 40), (16, 20), (8, 10)], 4, torch.float32, 3)
    bits = []
    for t in (1, 2):
        torch.set_num_threads(t)
        vv, ll, aa = (x.clone().requires_grad_(True) for x in (v, lc, a))
        o = msda_cpu.msda_core(vv, [(64, 80), (32, 40), (16, 20), (8, 10)], ll, aa)
        o.sum().backward()
        bits.append((o.detach(), vv.grad, ll.grad, aa.grad))
    same = all(torch.equal(x, y) for x, y in zip(*bits))
    print(f"1 and 2 threads bit-identical: {same}")
    ok &= same
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
