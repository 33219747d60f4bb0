#!/usr/bin/env python3
"""Check train.py --crop-geometry frame (issue 20): windows get the frame's embeddings of position.

Compares, with tolerance --tol (float32 rounding of the sin / cos arguments):
1. frame_position_embedding of the whole frame with the identity geometry against Static.pos, which
   is gaze_detr_ref.sine_position_embedding (DINO's PositionEmbeddingSineHW);
2. frame_position_embedding of a 256x320 window at frame pixel (x0, y0) against the rows and columns
   of the frame's Static.pos that the window covers, level by level (feature row y0 / stride + r);
3. to_frame_boxes of the boxes crop_sample returns for windows of a frame with known boxes against
   those boxes as train.load_split normalizes them to the frame, for windows with and without the
   horizontal flip (window_geometry, which the training loop calls);
4. forward_train on a whole frame with the identity geometry against forward_train without one
   (the plumbing: level embeddings, batch broadcast), outputs of every decoder layer.
Needs no data. Usage: golden-tests/.venv/bin/python golden-tests/reference/train/check_crop_geometry.py
Exit status 1 when a difference exceeds --tol.
"""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tol", type=float, default=2e-5)
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    H, W, ch, cw = 512, 640, 256, 320
    cfg = train.make_config("m4", (H, W), 8, dn=True)
    model = train.build_model(cfg, torch.tensor([[0.005, 0.007], [0.01, 0.013], [0.02, 0.025]]), 0)
    model.eval()
    strides = (8, 16, 32, 64)
    full = [(H // s, W // s) for s in strides]
    win = [(ch // s, cw // s) for s in strides]
    npf, T = cfg.d_model // 2, cfg.pe_temperature
    worst = {}

    st = train.Static(model, full)
    ref = torch.cat(st.pos, 0)
    got = train.frame_position_embedding(full, torch.tensor([[0.0, 0.0, 1.0, 1.0]]), npf, T)[0]
    worst["1 frame, identity geometry vs Static.pos"] = float((got - ref).abs().max())

    d2 = 0.0
    for x0, y0 in ((0, 0), (192, 128), (320, 256), (64, 192)):
        g = torch.tensor([[x0 / W, y0 / H, cw / W, ch / H]])
        got = train.frame_position_embedding(win, g, npf, T)[0]
        start = 0
        for l, ((h, w), (hf, wf), s) in enumerate(zip(win, full, strides)):
            frame = st.pos[l].view(hf, wf, -1)[y0 // s:y0 // s + h, x0 // s:x0 // s + w].reshape(h * w, -1)
            d2 = max(d2, float((got[start:start + h * w] - frame).abs().max()))
            start += h * w
    worst["2 window vs the frame's rows and columns it covers"] = d2

    rng = np.random.default_rng(1)
    x = torch.rand(1, H, W)
    px = torch.tensor([[100.0, 40.0, 6.0, 4.0], [300.5, 260.0, 12.0, 9.0], [610.0, 480.0, 3.0, 3.0]])  # x, y, w, h
    t = torch.stack([(px[:, 0] + px[:, 2] / 2) / W, (px[:, 1] + px[:, 3] / 2) / H, px[:, 2] / W, px[:, 3] / H], 1)
    d3, n = 0.0, 0
    for trial in range(40):
        xw, boxes, (x0, y0) = train.crop_sample(x, t, ch, cw, rng)
        assert torch.equal(xw, x[:, y0:y0 + ch, x0:x0 + cw])
        for flip in (False, True):
            bw = boxes.clone()
            if flip:
                bw[:, 0] = 1 - bw[:, 0]
            g = train.window_geometry([(x0, y0)], [flip], (ch, cw), (H, W))
            fb = train.to_frame_boxes(bw[None], g)[0]
            tf = t.clone()
            if flip:
                tf[:, 0] = 1 - tf[:, 0]
            for b in fb:  # every returned box is one of the frame's boxes (the test boxes are never cut)
                d = (tf - b[None]).abs().max(1).values.min()
                d3, n = max(d3, float(d)), n + 1
    worst[f"3 to_frame_boxes vs the frame's boxes ({n} boxes, flipped and not)"] = d3

    xin = train.normalize(x[None], cfg)
    with torch.no_grad():
        _, srcs = model._feature_levels(xin)
        st = train.Static(model, [tuple(s.shape[-2:]) for s in srcs])
        o0 = train.forward_train(model, st, xin, True)
        o1 = train.forward_train(model, st, xin, True, geom=torch.tensor([[0.0, 0.0, 1.0, 1.0]]))
    d4 = 0.0
    for (l0, b0), (l1, b1) in zip(o0["layers"], o1["layers"]):
        d4 = max(d4, float((l0 - l1).abs().max()), float((b0 - b1).abs().max()))
    worst["4 forward_train, identity geometry vs none"] = d4

    bad = False
    for k, v in worst.items():
        ok = v <= a.tol
        bad |= not ok
        print(f"{'ok  ' if ok else 'FAIL'} {k}: max |diff| {v:.3g}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
