"""A fused CPU kernel for multi-scale deformable attention in training (issue 20: the compute is
two CPU cores).

The batched `train.msda` samples every level with `F.grid_sample` and then weights and sums the
points with broadcast tensor products. At the encoder's shapes (6800 tokens at a 512x640 input,
8 heads of 8 channels, 4 levels x 4 points) those products, their backward, and the zero-filled
gradients of the per-level slices take most of a training step: each is a pass over a
[B*heads, 8, tokens, 4] tensor. This module computes the same function in one pass per
(frame, head): for every query the bilinear taps of all levels and points, weighted by the
attention weight, summed into the output; the backward accumulates the value, location and
attention gradients in the same loop. It is compiled once with `torch.utils.cpp_extension`
(a C++ compiler and `ninja`, see train-requirements.txt) and cached by torch.

Semantics: exactly those of `grid_sample(mode="bilinear", padding_mode="zeros",
align_corners=False)` at grid = 2 * loc - 1, i.e. pixel coordinates x = loc_x * W_l - 0.5,
y = loc_y * H_l - 0.5, taps outside the level contribute 0 (and no gradient); the sum runs over
levels and points for each query. Only the rounding differs from the grid_sample path (the
products are summed in another order); `check_msda.py` compares the two, values and gradients.

Work is split over (frame, head) pairs: each writes only its own slice of the output and of the
value gradient, so the result does not depend on the thread count.
"""
from __future__ import annotations

import torch

_SRC = r"""
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <vector>

// The first of the two bilinear taps along one axis of a level with n pixels, at pixel coordinate
// x, and the second tap's weight; false when neither tap is inside (x < -1, x >= n, NaN), where
// grid_sample's zero padding gives no value and no gradient. floor by truncation (-O3 on the x86-64
// baseline has no rounding instruction: std::floor would be a call per tap).
template <typename T>
static inline bool tap(T x, int64_t n, int64_t& i0, T& frac) {
  if (!(x >= (T)-1 && x < (T)n)) return false;
  int64_t i = (int64_t)x;
  if ((T)i > x) --i;
  i0 = i;
  frac = x - (T)i;
  return true;
}

// The pixel coordinate of tap i along axis c (0: x, 1: y) of a level n pixels long: from a location
// in [0, 1] of the level (ref null: x = loc * n - 0.5, grid_sample's align_corners=False), or from
// the query's reference point ref[bq] in [0, 1] plus an offset in level pixels (x = ref * n + off
// - 0.5: the encoder's refp + off / (W_l, H_l) without forming it).
template <typename T>
static inline T coord(const T* loc, const T* ref, int64_t i, int64_t bq, int64_t n, int c) {
  return ref ? ref[2 * bq + c] * (T)n + loc[2 * i + c] - (T)0.5 : loc[2 * i + c] * (T)n - (T)0.5;
}

// Sample i's 2x2 neighbourhood: its top-left pixel (x0, y0) and the bilinear weights along each
// axis; false when no pixel of it is inside the level.
template <typename T>
static inline bool taps(const T* loc, const T* ref, int64_t i, int64_t bq, int64_t hl, int64_t wl,
                        int64_t& x0, int64_t& y0, T wx[2], T wy[2]) {
  T dx, dy;
  if (!tap(coord(loc, ref, i, bq, wl, 0), wl, x0, dx) || !tap(coord(loc, ref, i, bq, hl, 1), hl, y0, dy))
    return false;
  wx[0] = (T)1 - dx;
  wx[1] = dx;
  wy[0] = (T)1 - dy;
  wy[1] = dy;
  return true;
}

// value [B, H, S, D] (head-major: one (frame, head) slice is contiguous and stays in L2);
// shapes [L, 2] (h, w) int64; starts [L] int64; loc [B, Q, H, L, P, 2] (see coord);
// ref [B, Q, 2] or null; attn [B, Q, H, L, P]. Writes out [B, Q, H, D].
// DC > 0: the channel count known at compile time (the accumulators stay in registers); 0: any.
template <typename T, int DC>
static void fwd(const T* v, const int64_t* shp, const int64_t* st, const T* loc, const T* ref, const T* at, T* out,
                int64_t B, int64_t S, int64_t H, int64_t Dr, int64_t Q, int64_t L, int64_t P) {
  const int64_t D = DC > 0 ? DC : Dr;
  at::parallel_for(0, B * H, 1, [&](int64_t lo, int64_t hi) {
    std::vector<T> accv(D);
    T* acc = accv.data();
    T accr[DC > 0 ? DC : 1];
    if (DC > 0) acc = accr;
    for (int64_t bh = lo; bh < hi; ++bh) {
      const int64_t b = bh / H, h = bh % H;
      for (int64_t q = 0; q < Q; ++q) {
        for (int64_t d = 0; d < D; ++d) acc[d] = 0;
        const int64_t base = ((b * Q + q) * H + h) * L * P;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t hl = shp[2 * l], wl = shp[2 * l + 1];
          const T* vl = v + ((b * H + h) * S + st[l]) * D;
          for (int64_t p = 0; p < P; ++p) {
            const int64_t i = base + l * P + p;
            const T a = at[i];
            int64_t x0, y0;
            T wx[2], wy[2];
            if (!taps(loc, ref, i, b * Q + q, hl, wl, x0, y0, wx, wy)) continue;
            for (int cy = 0; cy < 2; ++cy) {
              const int64_t yy = y0 + cy;
              if (yy < 0 || yy >= hl) continue;
              for (int cx = 0; cx < 2; ++cx) {
                const int64_t xx = x0 + cx;
                if (xx < 0 || xx >= wl) continue;
                const T w = a * wy[cy] * wx[cx];
                const T* src = vl + (yy * wl + xx) * D;
                for (int64_t d = 0; d < D; ++d) acc[d] += w * src[d];
              }
            }
          }
        }
        T* o = out + ((b * Q + q) * H + h) * D;
        for (int64_t d = 0; d < D; ++d) o[d] = acc[d];
      }
    }
  });
}

template <typename T, int DC>
static void bwd(const T* v, const int64_t* shp, const int64_t* st, const T* loc, const T* ref, const T* at, const T* go,
                T* gv, T* gloc, T* gat,
                int64_t B, int64_t S, int64_t H, int64_t Dr, int64_t Q, int64_t L, int64_t P) {
  const int64_t D = DC > 0 ? DC : Dr;
  at::parallel_for(0, B * H, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t bh = lo; bh < hi; ++bh) {
      const int64_t b = bh / H, h = bh % H;
      for (int64_t q = 0; q < Q; ++q) {
        const T* g = go + ((b * Q + q) * H + h) * D;
        const int64_t base = ((b * Q + q) * H + h) * L * P;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t hl = shp[2 * l], wl = shp[2 * l + 1];
          const int64_t off = ((b * H + h) * S + st[l]) * D;
          for (int64_t p = 0; p < P; ++p) {
            const int64_t i = base + l * P + p;
            const T a = at[i];
            int64_t x0, y0;
            T wx[2], wy[2];
            if (!taps(loc, ref, i, b * Q + q, hl, wl, x0, y0, wx, wy)) continue;
            T ga = 0, gx = 0, gy = 0;
            for (int cy = 0; cy < 2; ++cy) {
              const int64_t yy = y0 + cy;
              if (yy < 0 || yy >= hl) continue;
              for (int cx = 0; cx < 2; ++cx) {
                const int64_t xx = x0 + cx;
                if (xx < 0 || xx >= wl) continue;
                const int64_t k = off + (yy * wl + xx) * D;
                T dot = 0;
                const T w = a * wy[cy] * wx[cx];
                for (int64_t d = 0; d < D; ++d) {
                  dot += v[k + d] * g[d];
                  gv[k + d] += w * g[d];
                }
                ga += wy[cy] * wx[cx] * dot;
                // d wx[cx] / dx = (cx ? 1 : -1), d wy[cy] / dy alike
                gx += (cx ? (T)1 : (T)-1) * wy[cy] * a * dot;
                gy += (cy ? (T)1 : (T)-1) * wx[cx] * a * dot;
              }
            }
            gat[i] = ga;
            // d x / d loc_x = W_l; d x / d off_x = 1 (pixel offsets)
            gloc[2 * i] = ref ? gx : gx * (T)wl;
            gloc[2 * i + 1] = ref ? gy : gy * (T)hl;
          }
        }
      }
    }
  });
}

static void check(const torch::Tensor& value, const torch::Tensor& shapes, const torch::Tensor& starts,
                  const torch::Tensor& loc, const torch::Tensor& attn, const torch::Tensor& ref) {
  // ref: empty (loc holds locations) or [B, Q, 2] (loc holds pixel offsets)
  TORCH_CHECK(ref.numel() == 0 || (ref.dim() == 3 && ref.is_contiguous() && ref.size(0) == loc.size(0) &&
              ref.size(1) == loc.size(1) && ref.size(2) == 2 && ref.scalar_type() == value.scalar_type()),
              "msda_cpu: reference points");
  TORCH_CHECK(value.dim() == 4 && loc.dim() == 6 && attn.dim() == 5, "msda_cpu: ranks");
  TORCH_CHECK(value.is_contiguous() && loc.is_contiguous() && attn.is_contiguous(), "msda_cpu: contiguous inputs");
  TORCH_CHECK(shapes.scalar_type() == torch::kLong && starts.scalar_type() == torch::kLong, "msda_cpu: int64 shapes");
  TORCH_CHECK(loc.scalar_type() == value.scalar_type() && attn.scalar_type() == value.scalar_type(), "msda_cpu: dtypes");
  const int64_t L = shapes.size(0);
  TORCH_CHECK(loc.size(3) == L && attn.size(3) == L && loc.size(5) == 2, "msda_cpu: levels");
  auto s = shapes.accessor<int64_t, 2>();
  auto t = starts.accessor<int64_t, 1>();
  for (int64_t l = 0; l < L; ++l)
    TORCH_CHECK(t[l] >= 0 && t[l] + s[l][0] * s[l][1] <= value.size(2), "msda_cpu: level outside value");
  TORCH_CHECK(loc.size(0) == value.size(0) && loc.size(2) == value.size(1), "msda_cpu: frames / heads");
}

torch::Tensor forward(torch::Tensor value, torch::Tensor shapes, torch::Tensor starts, torch::Tensor loc,
                      torch::Tensor attn, torch::Tensor ref) {
  check(value, shapes, starts, loc, attn, ref);
  const int64_t B = value.size(0), H = value.size(1), S = value.size(2), D = value.size(3);
  const int64_t Q = loc.size(1), L = loc.size(3), P = loc.size(4);
  auto out = torch::empty({B, Q, H, D}, value.options());
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "msda_fwd", [&] {
    auto f = D == 8 ? fwd<scalar_t, 8> : fwd<scalar_t, 0>;
    f(value.data_ptr<scalar_t>(), shapes.data_ptr<int64_t>(), starts.data_ptr<int64_t>(),
      loc.data_ptr<scalar_t>(), ref.numel() ? ref.data_ptr<scalar_t>() : nullptr, attn.data_ptr<scalar_t>(),
      out.data_ptr<scalar_t>(), B, S, H, D, Q, L, P);
  });
  return out;
}

std::vector<torch::Tensor> backward(torch::Tensor value, torch::Tensor shapes, torch::Tensor starts,
                                    torch::Tensor loc, torch::Tensor attn, torch::Tensor ref, torch::Tensor grad_out) {
  check(value, shapes, starts, loc, attn, ref);
  grad_out = grad_out.contiguous();
  const int64_t B = value.size(0), H = value.size(1), S = value.size(2), D = value.size(3);
  const int64_t Q = loc.size(1), L = loc.size(3), P = loc.size(4);
  auto gv = torch::zeros_like(value);
  // zeros: a tap with no pixel inside the level is skipped and has gradient 0
  auto gl = torch::zeros_like(loc);
  auto ga = torch::zeros_like(attn);
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "msda_bwd", [&] {
    auto f = D == 8 ? bwd<scalar_t, 8> : bwd<scalar_t, 0>;
    f(value.data_ptr<scalar_t>(), shapes.data_ptr<int64_t>(), starts.data_ptr<int64_t>(),
      loc.data_ptr<scalar_t>(), ref.numel() ? ref.data_ptr<scalar_t>() : nullptr, attn.data_ptr<scalar_t>(),
      grad_out.data_ptr<scalar_t>(),
      gv.data_ptr<scalar_t>(), gl.data_ptr<scalar_t>(), ga.data_ptr<scalar_t>(), B, S, H, D, Q, L, P);
  });
  return {gv, gl, ga};
}
"""

_ext = None


def extension():
    """The compiled kernel (built on first use, then cached by torch under TORCH_EXTENSIONS_DIR)."""
    global _ext
    if _ext is None:
        import os
        import sys
        from torch.utils.cpp_extension import load_inline
        # torch looks for `ninja` on PATH; the pip package puts it beside this interpreter
        os.environ["PATH"] = os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")
        # -O3 without -march: the x86-64 baseline, so the bits do not depend on the build host's ISA
        _ext = load_inline("gaze_msda_cpu", cpp_sources=[_SRC], functions=["forward", "backward"],
                           extra_cflags=["-O3", "-fopenmp"], extra_ldflags=["-fopenmp"], verbose=False)
    return _ext


class MSDAFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, value, shapes, starts, loc, attn, ref):
        """value [B, S, heads, hd] as the caller has it (the kernel reads it head-major); ref: an
        empty tensor (loc: locations in [0, 1]) or [B, Q, 2] (loc: offsets in level pixels)."""
        value, loc, attn = value.transpose(1, 2).contiguous(), loc.contiguous(), attn.contiguous()
        ref = ref.detach().contiguous()
        ctx.save_for_backward(value, shapes, starts, loc, attn, ref)
        return extension().forward(value, shapes, starts, loc, attn, ref)

    @staticmethod
    def backward(ctx, grad_out):
        value, shapes, starts, loc, attn, ref = ctx.saved_tensors
        gv, gl, ga = extension().backward(value, shapes, starts, loc, attn, ref, grad_out)
        return gv.transpose(1, 2), None, None, gl, ga, None


def msda_core(value, shapes, loc, attn, ref=None):
    """value [B, S, heads, hd]; shapes [(h, w)] per level (levels stacked in `value` in order);
    loc [B, Q, heads, L, P, 2]: sampling locations in [0, 1] of each level (x, y), or, with ref
    [B, Q, 2] (reference points in [0, 1], no gradient), offsets from ref in level pixels (the
    encoder's form: location = ref + off / (W_l, H_l)); attn [B, Q, heads, L, P]. Returns
    [B, Q, heads * hd] (before output_proj)."""
    sh = torch.tensor(shapes, dtype=torch.long)
    starts = torch.tensor([0] + [h * w for h, w in shapes][:-1], dtype=torch.long).cumsum(0)
    r = torch.zeros(0, dtype=value.dtype) if ref is None else ref
    out = MSDAFunction.apply(value, sh, starts, loc, attn, r)
    B, Q = out.shape[:2]
    return out.reshape(B, Q, -1)
