"""Expected values for the unit tests inside engine-core/src/model/ (issue 22
point 6): the reference's own functions on small hand-made inputs, printed
as Rust literals. Developer tooling; the values are committed in the tests.

    golden-tests/.venv/bin/python golden-tests/reference/model_unit_values.py
"""
import math
import types

import torch

import gaze_detr_ref as ref


def lit(xs):
    return "[" + ", ".join(repr(float(x)) if math.isfinite(float(x)) else ("f32::INFINITY" if x > 0 else "f32::NEG_INFINITY") for x in xs) + "]"


def position():
    # Levels 2x3 and 1x1, d = 8 (4 features per axis), temperature 20,
    # level_embed[l][c] = 0.1 * l + 0.01 * c; float64 reference.
    d, temp = 8, 20.0
    shapes = [(2, 3), (1, 1)]
    le = torch.tensor([[0.1 * l + 0.01 * c for c in range(d)] for l in range(len(shapes))], dtype=torch.float64)
    pos = torch.cat([ref.sine_position_embedding(h, w, d // 2, temp, torch.float64).flatten(1).t() + le[l] for l, (h, w) in enumerate(shapes)], 0)
    print("// position: shapes [(2, 3), (1, 1)], d 8, temperature 20, level_embed 0.1 l + 0.01 c")
    print("const POS:", f"[f32; {pos.numel()}]", "=", lit(pos.reshape(-1).tolist()) + ";")
    # Proposals and validity on a 1x60 level (l = 0) and a 2x2 level (l = 1):
    # DINO's grid, wh = 0.05 * 2^l, valid inside (0.01, 0.99).
    props = []
    for l, (h, w) in enumerate([(1, 60), (2, 2)]):
        yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
        grid = torch.stack(((xx.reshape(-1) + 0.5) / w, (yy.reshape(-1) + 0.5) / h), -1)
        props.append(torch.cat((grid, torch.full_like(grid, 0.05 * (2.0**l))), -1))
    props = torch.cat(props, 0)
    valid = ((props > 0.01) & (props < 0.99)).all(-1)
    unsig = torch.log(props / (1 - props)).masked_fill(~valid[:, None], math.inf)
    print("// proposals: levels [(1, 60), (2, 2)]; invalid tokens:", [i for i, v in enumerate(valid.tolist()) if not v])
    print("const INVALID: [usize; %d] = %s;" % (int((~valid).sum()), [i for i, v in enumerate(valid.tolist()) if not v]))
    print("const PROPOSALS_1_30_60_61: [f32; 16] =", lit(torch.cat([unsig[1], unsig[30], unsig[60], unsig[61]]).tolist()) + ";")


def paqi():
    # A 6x6 map with a tie between (0, 0) and (0, 5), a third peak at the
    # border (5, 2), radius 1, K = 3.
    p = torch.full((6, 6), 0.01, dtype=torch.float32)
    p[0, 0] = p[0, 5] = 0.2
    p[0, 1] = 0.19  # inside (0, 0)'s window: suppressed
    p[5, 2] = 0.1
    p[4, 3] = 0.05
    p = p / p.sum()
    cfg = types.SimpleNamespace(paqi_k=3, paqi_radius=1, paqi_gate=True, gate_max=0.005, gate_entropy=0.85, gate_ratio=1.05)
    peaks, peak_t, stats, accepted = ref.GazeDETR._paqi_peaks(types.SimpleNamespace(cfg=cfg), p)
    print("// paqi: 6x6 map, K 3, radius 1")
    print("const P:", "[f32; 36]", "=", lit(p.reshape(-1).tolist()) + ";")
    print("const PEAKS_UV:", [(u, v) for (u, v, _) in peaks])
    print("const PEAKS_XYV: [f32; 9] =", lit(peak_t.reshape(-1).tolist()) + ";")
    print("const STATS: [f32; 3] =", lit(stats.tolist()) + ";", "accepted =", accepted)
    # The same map with the second peak lower: the gate accepts.
    q = p.clone()
    q[0, 5] = q[0, 5] * 0.5
    q = q / q.sum()
    peaks, peak_t, stats, accepted = ref.GazeDETR._paqi_peaks(types.SimpleNamespace(cfg=cfg), q)
    print("// (0, 5) halved, renormalized")
    print("const Q:", "[f32; 36]", "=", lit(q.reshape(-1).tolist()) + ";")
    print("const Q_PEAKS_UV:", [(u, v) for (u, v, _) in peaks])
    print("const Q_PEAKS_XYV: [f32; 9] =", lit(peak_t.reshape(-1).tolist()) + ";")
    print("const Q_STATS: [f32; 3] =", lit(stats.tolist()) + ";", "accepted =", accepted)


def ranking():
    # Two-stage top-k: descending max-class logit, ties to the smaller token
    # (torch's stable sort gives exactly that order).
    scores = torch.tensor([0.5, 2.0, -1.0, 2.0, 0.5, 3.0, -float("inf"), 2.0, 0.0, 0.5], dtype=torch.float32)
    order = torch.sort(scores, descending=True, stable=True).indices[:6]
    print("// ranking: scores", scores.tolist())
    print("const TOP6:", order.tolist())


if __name__ == "__main__":
    torch.set_printoptions(precision=10)
    position()
    paqi()
    ranking()
