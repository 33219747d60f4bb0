#!/usr/bin/env python3
"""Generates the .pth fixtures for converters/tests/pth.rs.

Run from anywhere with a Python that has torch and safetensors:

    python converters/tests/data/pth/make_pth.py

For each fixture `NAME.pth` it writes `NAME.expected.safetensors` holding the
tensors the Rust reader must return (values computed here, by torch, as
contiguous copies), and `manifest.json` records for each fixture the expected
tensor names in state-dict order. Fixtures that must fail have no expected
file. The outputs are committed; regenerating changes their bytes (torch
writes a random serialization id) but not their meaning.
"""

import argparse
import io
import json
import os
import pickle
import struct
import zipfile
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn
from safetensors.torch import save_file

OUT = Path(__file__).resolve().parent
# The hostile fixtures would run this if a reader ever executed the pickle.
PWNED_MARKER = "/tmp/gaze_pth_pwned_marker"

manifest = {}


def expected(name, tensors):
    """Writes NAME.expected.safetensors and records the key order."""
    flat = OrderedDict((k, v.detach().clone().contiguous()) for k, v in tensors.items())
    save_file(dict(flat), str(OUT / f"{name}.expected.safetensors"))
    manifest[f"{name}.pth"] = list(flat.keys())


def save_path(obj, name, **kw):
    """torch.save to a path: the archive folder is the file's stem."""
    torch.save(obj, str(OUT / f"{name}.pth"), **kw)


def save_buffer(obj, name, **kw):
    """torch.save to a buffer: the archive folder is 'archive'."""
    buf = io.BytesIO()
    torch.save(obj, buf, **kw)
    (OUT / f"{name}.pth").write_bytes(buf.getvalue())
    return buf.getvalue()


class Small(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3)
        self.bn = nn.BatchNorm2d(4)
        self.fc = nn.Linear(4, 2)


class Aliased(nn.Module):
    """DINO-style aliasing: the decoder holds the same heads as the model."""

    def __init__(self):
        super().__init__()
        self.bbox_embed = nn.ModuleList([nn.Linear(4, 4), nn.Linear(4, 4)])
        self.class_embed = nn.ModuleList([nn.Linear(4, 3)])
        self.decoder = nn.Module()
        self.decoder.bbox_embed = self.bbox_embed
        self.decoder.class_embed = self.class_embed


class Evil:
    """Pickles as a call of os.system: must never run in the reader."""

    def __reduce__(self):
        return (os.system, (f"touch {PWNED_MARKER}",))


def storage_keys_under(data_pkl, top_key):
    """Storage keys referenced under checkpoint[top_key], found by a
    trusted unpickle of our own fixture (find_class stubs torch's rebuild)."""

    class Ref:
        def __init__(self, key):
            self.key = key

    class U(pickle.Unpickler):
        def persistent_load(self, pid):
            return Ref(pid[2])

        def find_class(self, module, name):
            if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
                return lambda storage, *a: storage
            if (module, name) == ("collections", "OrderedDict"):
                return OrderedDict
            if module == "argparse":
                return argparse.Namespace
            if module == "torch":
                return lambda *a: None
            return super().find_class(module, name)

    obj = U(io.BytesIO(data_pkl)).load()
    keys, todo = set(), [obj[top_key]]
    while todo:
        o = todo.pop()
        if isinstance(o, Ref):
            keys.add(o.key)
        elif isinstance(o, dict):
            todo.extend(o.values())
        elif isinstance(o, (list, tuple)):
            todo.extend(o)
    return keys


def entry_data_range(blob, info):
    """(start, end) of a stored entry's data in the zip bytes."""
    off = info.header_offset
    name_len, extra_len = struct.unpack("<HH", blob[off + 26 : off + 30])
    start = off + 30 + name_len + extra_len
    return start, start + info.file_size


def overwrite_entries(blob, names, fill):
    out = bytearray(blob)
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        for info in z.infolist():
            if info.filename in names:
                s, e = entry_data_range(blob, info)
                out[s:e] = bytes([fill]) * (e - s)
    return bytes(out)


def main():
    torch.manual_seed(1234)

    # 1. A real nn.Module state dict (OrderedDict + _metadata via BUILD,
    #    int64 num_batches_tracked scalar), saved to a path.
    small = Small()
    small.bn.running_mean.uniform_(-1, 1)
    sd = small.state_dict()
    save_path(sd, "plain_f32")
    expected("plain_f32", sd)

    # 1b. Same, with one byte of a model storage flipped (CRC now wrong).
    blob = (OUT / "plain_f32.pth").read_bytes()
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        info = z.getinfo("plain_f32/data/0")
    s, _ = entry_data_range(blob, info)
    bad = bytearray(blob)
    bad[s] ^= 0x40
    (OUT / "plain_f32_badcrc.pth").write_bytes(bytes(bad))

    # 2. A DINO-like training checkpoint: model + optimizer + scheduler +
    #    epoch + argparse.Namespace args, saved to a buffer ('archive/').
    model = Small()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=10)
    model.fc(torch.randn(2, 4)).sum().backward()
    model.conv(torch.randn(1, 3, 5, 5)).sum().backward()
    opt.step()
    sched.step()
    ckpt = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "lr_scheduler": sched.state_dict(),
        "epoch": 3,
        "args": argparse.Namespace(lr=1e-4, backbone="resnet50", dims=[256, 256], use_ema=False),
    }
    blob = save_buffer(ckpt, "dino_like")
    expected("dino_like", ckpt["model"])
    # 2b. Same bytes, with every optimizer storage overwritten (CRCs now
    #     wrong): reading the model must not touch them.
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        opt_keys = storage_keys_under(z.read("archive/data.pkl"), "optimizer")
    assert opt_keys, "optimizer should reference storages"
    corrupt = overwrite_entries(blob, {f"archive/data/{k}" for k in opt_keys}, 0xEE)
    (OUT / "dino_optim_corrupt.pth").write_bytes(corrupt)

    # 3. Other dtypes, a 0-d tensor and an empty tensor.
    dt = OrderedDict()
    dt["f16"] = torch.randn(3, 4).half()
    dt["bf16"] = torch.randn(5).bfloat16()
    dt["f64"] = torch.randn(2, 2).double()
    dt["i64"] = torch.arange(-2, 3, dtype=torch.int64)
    dt["i32"] = torch.tensor([1, -7, 2**30], dtype=torch.int32)
    dt["i16"] = torch.tensor([-300, 300], dtype=torch.int16)
    dt["i8"] = torch.tensor([-128, 127], dtype=torch.int8)
    dt["u8"] = torch.tensor([0, 200, 255], dtype=torch.uint8)
    dt["bool"] = torch.tensor([True, False, True])
    dt["scalar"] = torch.tensor(3.5)
    dt["empty"] = torch.zeros(0, 3)
    save_path(dt, "dtypes")
    expected("dtypes", dt)

    # 4. Non-contiguous views saved as they are.
    base = torch.arange(24.0).reshape(4, 6)
    views = OrderedDict()
    views["base"] = base
    views["transposed"] = base.t()
    views["rows"] = base[1:3]
    views["column"] = base[:, 2]
    views["strided"] = base[::2, 1::2]
    views["offset_slice"] = torch.arange(10.0)[3:7]
    views["expanded"] = torch.tensor([1.0, 2.0, 3.0]).expand(4, 3)
    views["permuted"] = torch.arange(24, dtype=torch.int64).reshape(2, 3, 4).permute(2, 0, 1)
    views["half_t"] = torch.randn(3, 5).half().t()
    save_path(views, "views")
    expected("views", views)

    # 5. Keys sharing storages (DINO's aliased box/class heads).
    aliased = Aliased().state_dict()
    assert aliased["bbox_embed.0.weight"].data_ptr() == aliased["decoder.bbox_embed.0.weight"].data_ptr()
    save_path(aliased, "shared")
    expected("shared", aliased)

    # 6. DataParallel 'module.' prefix, under 'model'.
    plain = Small().state_dict()
    save_path({"model": OrderedDict(("module." + k, v) for k, v in plain.items()), "epoch": 1}, "module_prefixed")
    expected("module_prefixed", plain)

    # 7. EMA layouts: 'ema' (flat), 'model_ema' ({'module': sd}).
    sd_a, sd_b, sd_c = Small().state_dict(), Small().state_dict(), Small().state_dict()
    save_path({"model": sd_a, "ema": sd_b, "model_ema": {"module": sd_c}, "epoch": 7}, "ema")
    exp = OrderedDict()
    for prefix, s in (("model/", sd_a), ("ema/", sd_b), ("model_ema/", sd_c)):
        for k, v in s.items():
            exp[prefix + k] = v
    expected("ema", exp)

    # 8. nn.Parameter values (torch._utils._rebuild_parameter).
    params = OrderedDict(w=nn.Parameter(torch.randn(2, 3)), b=nn.Parameter(torch.randn(3), requires_grad=False))
    save_path(params, "params")
    expected("params", params)

    # 9. Pickle protocol 4 (FRAME, SHORT_BINUNICODE, MEMOIZE, STACK_GLOBAL).
    p4 = Small().state_dict()
    save_path(p4, "proto4", pickle_protocol=4)
    expected("proto4", p4)

    # 10. The legacy (non-zip) format: must be a typed error.
    save_path(OrderedDict(w=torch.ones(2)), "legacy", _use_new_zipfile_serialization=False)

    # 11. Hostile: os.system via REDUCE inside the state dict, and as the
    #     whole checkpoint. Never executed by the reader.
    save_path({"model": OrderedDict(w=torch.ones(2), evil=Evil())}, "evil_in_state_dict")
    save_path(Evil(), "evil_top")

    # 12. A whole nn.Module pickled under 'model' (not a state dict).
    save_path({"model": nn.Linear(2, 2)}, "whole_module")

    # 13. plain_f32 re-zipped with deflate (as `zip -r` or Python's
    #     ZIP_DEFLATED do): torch.load reads it, so must the reader.
    with zipfile.ZipFile(OUT / "plain_f32.pth") as src, zipfile.ZipFile(
        OUT / "deflated.pth", "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9
    ) as out:
        for info in src.infolist():
            out.writestr(info.filename, src.read(info.filename))

    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    total = sum(p.stat().st_size for p in OUT.iterdir() if p.suffix in (".pth", ".safetensors", ".json"))
    print(f"wrote {len(list(OUT.glob('*.pth')))} fixtures, {total} bytes")


if __name__ == "__main__":
    main()
