"""Deterministic counter-based weight generator ("gaze-detr-weightgen/1").

The full-size golden fixtures do not ship their ~200 MB of weights. Instead
every tensor is regenerated from a seed and its name by this generator, which
is implemented bit-exactly both here (numpy) and in Rust
(``golden-tests/src/weightgen.rs``). Any change here must be mirrored there
and bumps the generator version string.

Specification (all integer arithmetic is on u64, wrapping mod 2^64)::

    mix(z)     = splitmix64 finalizer:
                 z ^= z >> 30; z *= 0xBF58476D1CE4E5B9
                 z ^= z >> 27; z *= 0x94D049BB133111EB
                 z ^= z >> 31
    key(name)  = FNV-1a 64 over the UTF-8 bytes of the tensor name
                 (offset basis 0xcbf29ce484222325, prime 0x100000001b3)
    base       = mix(seed ^ key(name))
    h_i        = mix(base + (i + 1) * 0x9E3779B97F4A7C15)
                 i = flat row-major (C order) element index, starting at 0
    u_i        = f32(h_i >> 40) * 2^-24       exact, in [0, 1)
    v_i        = 2 * u_i - 1                  exact in f32, in [-1, 1)
    x_i        = center + halfwidth * v_i     f32: one rounded multiply, then
                                              one rounded add (no FMA)

``center`` and ``halfwidth`` are cast to float32 before use. The random
stream depends only on (seed, name); the shape only decides how many elements
are drawn, so an alias can reuse another tensor's stream by passing that
tensor's name.
"""

from __future__ import annotations

import hashlib

import numpy as np

GENERATOR = "gaze-detr-weightgen/1"

_U64 = np.uint64
_M1 = _U64(0xBF58476D1CE4E5B9)
_M2 = _U64(0x94D049BB133111EB)
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_FNV_OFFSET = 0xCBF29CE484222325
_FNV_PRIME = 0x100000001B3
_MASK64 = (1 << 64) - 1


def _mix_int(z: int) -> int:
    """splitmix64 finalizer on a Python int (scalar path)."""
    z &= _MASK64
    z ^= z >> 30
    z = (z * 0xBF58476D1CE4E5B9) & _MASK64
    z ^= z >> 27
    z = (z * 0x94D049BB133111EB) & _MASK64
    z ^= z >> 31
    return z


def _mix_array(z: np.ndarray) -> np.ndarray:
    """splitmix64 finalizer on a uint64 array (wraps like the Rust side)."""
    z = z ^ (z >> _U64(30))
    z = z * _M1
    z = z ^ (z >> _U64(27))
    z = z * _M2
    z = z ^ (z >> _U64(31))
    return z


def fnv1a64(name: str) -> int:
    """FNV-1a 64-bit hash of the UTF-8 bytes of ``name``."""
    h = _FNV_OFFSET
    for b in name.encode("utf-8"):
        h ^= b
        h = (h * _FNV_PRIME) & _MASK64
    return h


def uniform_tensor(
    seed: int, name: str, shape: tuple, center: float, halfwidth: float
) -> np.ndarray:
    """The float32 tensor of ``shape`` drawn from the stream of (seed, name)."""
    shape = tuple(int(d) for d in shape)
    n = 1
    for d in shape:
        n *= d
    base = _U64(_mix_int((int(seed) & _MASK64) ^ fnv1a64(name)))
    # Counter i+1 for i in 0..n; multiplication and addition wrap mod 2^64.
    counter = np.arange(1, n + 1, dtype=np.uint64)
    with np.errstate(over="ignore"):
        h = _mix_array(base + counter * _GOLDEN)
    # Top 24 bits -> exactly representable float32 in [0, 2^24).
    u = (h >> _U64(40)).astype(np.float32) * np.float32(2.0**-24)
    v = np.float32(2.0) * u - np.float32(1.0)
    c = np.float32(center)
    hw = np.float32(halfwidth)
    # numpy float32 * float32 and float32 + float32 stay float32, each rounded
    # once (no fused multiply-add in numpy's elementwise ufuncs).
    x = np.add(c, np.multiply(hw, v, dtype=np.float32), dtype=np.float32)
    assert x.dtype == np.float32
    return x.reshape(shape)


def tensor_sha256(arr: np.ndarray) -> str:
    """sha256 hex digest of the little-endian float32 bytes, C order."""
    a = np.ascontiguousarray(arr, dtype="<f4")
    return hashlib.sha256(a.tobytes(order="C")).hexdigest()


def state_dict_sha256(named_tensors) -> str:
    """sha256 over (name UTF-8 bytes, a 0 byte, LE f32 bytes) per tensor, in order.

    ``named_tensors`` is an iterable of (name, array) in manifest order.
    """
    h = hashlib.sha256()
    for name, arr in named_tensors:
        h.update(name.encode("utf-8"))
        h.update(b"\x00")
        h.update(np.ascontiguousarray(arr, dtype="<f4").tobytes(order="C"))
    return h.hexdigest()
