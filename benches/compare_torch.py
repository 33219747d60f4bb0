#!/usr/bin/env python3
"""Time the same full-size Gaze-DETR checkpoint in PyTorch eager, ONNX Runtime
(when installed and the export works) and the Rust engine, in one run, and
print seconds per frame and the ratios.

Developer tool (not CI). Needs the reference venv (golden-tests/reference,
torch) and, optionally, `pip install onnxruntime onnx`.

    cargo build --release -p engine-std --bin gaze-detr
    cargo run --release -p benches --bin full-weights      # writes target/gaze-bench/*
    python3 -m venv golden-tests/.venv && golden-tests/.venv/bin/pip install -r golden-tests/reference/requirements.txt
    golden-tests/.venv/bin/python benches/compare_torch.py [--threads 1,2] [--iters 5] [--no-onnx]
    golden-tests/.venv/bin/python benches/compare_torch.py --flops PEAK   # the frame's FLOP floor

The checkpoint is the golden generator's full-size M4 state dict
(`full_m4.source.safetensors`); the engine runs its conversion
(`full_m4.gaze.safetensors`). All runtimes get the same 16-bit 640x512 frame
and the same thread count; each is warmed up once, then timed `--iters`
times; the median is reported. Runs of the three are interleaved per
thread count, so a busy machine slows them alike.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "golden-tests" / "reference"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

import gaze_detr_ref as ref  # noqa: E402


def median_time(fn, iters: int) -> tuple[float, list[float]]:
    fn()  # warm-up
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), ts


def engine_time(gaze: Path, weights: Path, frame: Path, threads: int, iters: int, kernels: str = "auto") -> dict:
    cmd = [str(gaze), "bench", "--weights", str(weights), "--threads", str(threads), "--iters", str(iters),
           "--image", str(frame), "--kernels", kernels, "--json"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def export_onnx(model, x, orig, path: Path, timeout_s: int) -> str | None:
    """Export with the TorchScript exporter; returns an error text or None."""
    import signal

    def alarm(*_):
        raise TimeoutError(f"export took over {timeout_s} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(timeout_s)
    try:
        with torch.no_grad():
            torch.onnx.export(model, (x, orig), str(path), opset_version=17, dynamo=False)
        return None
    except Exception as e:  # noqa: BLE001 - any failure means "skip ONNX"
        return f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def count_flops(model, x, orig, peak: float) -> int:
    """The frame's multiply-adds (x2) by operator (torch's FLOP counter on the reference forward),
    the share the engine runs as Winograd F(2x2, 3x3) (its rule, `winograd_eligible` in
    engine-core/src/format/packed.rs: 3x3 stride 1 pad 1 with 128..256 input channels, 4/9 of the
    multiply-adds), and the seconds that work takes at `peak` GFLOP/s:
    a floor for one thread, before any memory-bound work (sampling, norms, softmax)."""
    from torch.utils.flop_counter import FlopCounterMode

    wino = []

    def hook(mod, inp, out):
        if mod.kernel_size == (3, 3) and mod.stride == (1, 1) and mod.padding == (1, 1) and 128 <= mod.in_channels <= 256:
            wino.append(2 * out.numel() * mod.in_channels // mod.groups * 9)

    hooks = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    try:
        with torch.inference_mode(), FlopCounterMode(display=False) as fc:
            model(x, orig)
    finally:
        for h in hooks:
            h.remove()
    by_op = {str(k).split(".")[-1]: v for k, v in fc.get_flop_counts()["Global"].items()}
    total = fc.get_total_flops()
    executed = total - sum(wino) * 5 / 9
    print(f"FLOPs per frame (multiply-add = 2): {total / 1e9:.1f} G ("
          + ", ".join(f"{k} {v / 1e9:.1f}" for k, v in sorted(by_op.items(), key=lambda kv: -kv[1])) + ")")
    print(f"Winograd F(2x2,3x3) in the engine: {len(wino)} convolutions, {sum(wino) / 1e9:.1f} G direct -> "
          f"{sum(wino) * 4 / 9 / 1e9:.1f} G; the engine executes {executed / 1e9:.1f} G")
    print(f"at {peak:.1f} GFLOP/s: {executed / peak / 1e9:.3f} s for the engine's products alone "
          f"({total / peak / 1e9:.3f} s for the direct ones)")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench_dir = ROOT / "target" / "gaze-bench"
    ap.add_argument("--source", type=Path, default=bench_dir / "full_m4.source.safetensors")
    ap.add_argument("--weights", type=Path, default=bench_dir / "full_m4.gaze.safetensors")
    ap.add_argument("--gaze", type=Path, default=ROOT / "target" / "release" / "gaze-detr")
    ap.add_argument("--frame", type=Path, default=ROOT / "golden-tests" / "data" / "frames" / "thermal16_640x512.png")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--rounds", type=int, default=1,
                    help="after the table, repeat ORT-then-engine pairs this many more times per thread count and "
                         "print each pair's ratio and their median (the machine's load drifts between runs)")
    ap.add_argument("--flops", type=float, metavar="PEAK", default=None,
                    help="count the frame's floating-point work instead of timing (PEAK: one thread's FMA peak in "
                         "GFLOP/s, the first line of `gemm-rates`) and print the time it takes at that peak")
    ap.add_argument("--avx2", action="store_true",
                    help="also time the engine with --kernels avx2 (the deployment CPU's kernels on an AVX-512 machine)")
    a = ap.parse_args()

    # --flops runs only the reference: it needs neither the engine binary nor its weight file
    for p in (a.source, a.frame) if a.flops is not None else (a.source, a.weights, a.gaze, a.frame):
        if not p.exists():
            print(f"missing {p} (see the usage at the top of this script)", file=sys.stderr)
            return 2
    model = ref.load_checkpoint(str(a.source)).eval()
    cfg = model.cfg
    pix = np.array(Image.open(a.frame))
    x = ref.preprocess(pix, cfg, torch.float32)
    orig = (pix.shape[0], pix.shape[1])
    if a.flops is not None:
        return count_flops(model, x, orig, a.flops)

    ort_sess_for = None
    onnx_note = "skipped (--no-onnx)"
    if not a.no_onnx:
        try:
            import onnxruntime as ort

            onnx_path = bench_dir / "full_m4.onnx"
            err = None if onnx_path.exists() else export_onnx(model, x, orig, onnx_path, 600)
            if err is None:
                def ort_sess_for(threads: int):
                    so = ort.SessionOptions()
                    so.intra_op_num_threads = threads
                    so.inter_op_num_threads = 1
                    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
                    return ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
                onnx_note = f"onnxruntime {ort.__version__}"
            else:
                onnx_note = f"skipped: export failed ({err})"
        except ImportError:
            onnx_note = "skipped: onnxruntime not installed"

    rows = []
    ort_check = None
    for n in [int(t) for t in a.threads.split(",") if t.strip()]:
        torch.set_num_threads(n)
        with torch.inference_mode():
            t_torch, _ = median_time(lambda: model(x, orig), a.iters)
        t_ort = None
        if ort_sess_for is not None:
            sess = ort_sess_for(n)
            feed = {sess.get_inputs()[0].name: x.numpy()}
            if ort_check is None:
                # The exported graph returns the reference's output dict in
                # order. Scores are compared, not per-query tensors: the
                # frame's top-900 has near-ties (margin 1.2e-4), which ONNX
                # Runtime may order differently, pairing queries with other
                # tgt_embed rows (spec section 7).
                with torch.inference_mode():
                    o = model(x, orig)
                got = dict(zip(o.keys(), sess.run(None, feed)))
                ort_check = max(float(np.abs(np.sort(got[k]) - np.sort(o[k].numpy())).max()) for k in ("enc.topk_scores", "post.scores"))
                print(f"ONNX Runtime vs PyTorch: max |diff| of the sorted two-stage and final scores {ort_check:.2e}", flush=True)
            t_ort, _ = median_time(lambda: sess.run(None, feed), a.iters)
        eng = engine_time(a.gaze, a.weights, a.frame, n, a.iters)
        t_eng = eng["median_ms"] / 1e3
        t_avx2 = engine_time(a.gaze, a.weights, a.frame, n, a.iters, "avx2")["median_ms"] / 1e3 if a.avx2 else None
        rows.append({"threads": n, "torch_s": t_torch, "onnxruntime_s": t_ort, "engine_s": t_eng,
                     "engine_avx2_s": t_avx2,
                     "engine_stages_ms": eng.get("stages", {}), "engine_kernels": eng.get("kernels")})

    print(f"machine: {os.cpu_count()} CPUs; torch {torch.__version__}; ONNX Runtime: {onnx_note}")
    print(f"model: full-size M4 (DINO-4scale R50 + priority head, RPFM, PAQI), input {cfg.input_size}, "
          f"frame {a.frame.name}, median of {a.iters}")
    print(f"engine kernels: {rows[0]['engine_kernels'] if rows else '-'}")
    hdr = f"{'threads':>7} {'torch s':>9} {'ORT s':>9} {'engine s':>9} {'torch/eng':>10} {'ORT/eng':>9}"
    if a.avx2:
        hdr += f" {'eng avx2 s':>10} {'ORT/avx2':>9}"
    print(hdr)
    for r in rows:
        ort_s = f"{r['onnxruntime_s']:9.3f}" if r["onnxruntime_s"] else f"{'-':>9}"
        ort_r = f"{r['onnxruntime_s'] / r['engine_s']:8.2f}x" if r["onnxruntime_s"] else f"{'-':>9}"
        line = (f"{r['threads']:>7} {r['torch_s']:9.3f} {ort_s} {r['engine_s']:9.3f} "
                f"{r['torch_s'] / r['engine_s']:9.2f}x {ort_r}")
        if r["engine_avx2_s"]:
            line += f" {r['engine_avx2_s']:10.3f}"
            line += f" {r['onnxruntime_s'] / r['engine_avx2_s']:8.2f}x" if r["onnxruntime_s"] else f" {'-':>9}"
        print(line)
    if len(rows) > 1:
        print(f"engine scaling {rows[0]['threads']} -> {rows[-1]['threads']} threads: "
              f"{rows[0]['engine_s'] / rows[-1]['engine_s']:.2f}x")
    pairs = {}
    if a.rounds > 1 and ort_sess_for is not None:
        print(f"ORT/engine over {a.rounds} more back-to-back pairs (median of {a.iters} each):")
        for n in [r["threads"] for r in rows]:
            sess = ort_sess_for(n)
            feed = {sess.get_inputs()[0].name: x.numpy()}
            ratios = []
            for _ in range(a.rounds):
                t_ort, _ = median_time(lambda: sess.run(None, feed), a.iters)
                t_eng = engine_time(a.gaze, a.weights, a.frame, n, a.iters)["median_ms"] / 1e3
                ratios.append((t_ort, t_eng, t_ort / t_eng))
                print(f"  {n} thread(s): ORT {t_ort:.3f} s, engine {t_eng:.3f} s, ORT/engine {t_ort / t_eng:.2f}x", flush=True)
            med = statistics.median(r[2] for r in ratios)
            print(f"  {n} thread(s): median ORT/engine {med:.2f}x (min {min(r[2] for r in ratios):.2f}x)")
            pairs[n] = ratios
    if a.json:
        a.json.write_text(json.dumps({"onnx": onnx_note, "rows": rows, "pairs": pairs}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
