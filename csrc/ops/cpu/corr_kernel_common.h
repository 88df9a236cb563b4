// Shared pieces of the correlation CPU kernels (corr_lookup, corr_lookup_alt, the fused
// CorrBlock lookup): the bilinear window on the integer lattice, and the vector loops.
//
// The lattice trick. A lookup at centre (x, y) of level l with radius r samples the K x K
// points (x + a - r, y + b - r), a, b in [0, K), K = 2r + 1. All of them share the fractional
// parts (fx, fy) of (x, y), so every tap lies on the (K + 1) x (K + 1) integer lattice
// (floor(x) - r + i, floor(y) - r + j), i, j in [0, K]. A kernel reads (or computes) the
// lattice values v[i][j] once and combines them:
//   out[a][b] = (1-fx)(1-fy) v[a][b] + fx (1-fy) v[a+1][b] + (1-fx) fy v[a][b+1] + fx fy v[a+1][b+1]
// Lattice points outside the map hold 0 (zero padding). Output index a*K + b: a is the
// x-offset (slow), b the y-offset (fast): RAFT's channel order.
#pragma once

#include <ATen/ATen.h>
#include <ATen/OpMathType.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "buffer_cache.h"

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
// Runtime-dispatched clones of the hot vector loops (no -march flag is needed, so the
// library stays portable to any x86-64).
#define RAFT_MSF_VECTOR_CLONES __attribute__((target_clones("arch=skylake-avx512", "arch=haswell", "default")))
#else
#define RAFT_MSF_VECTOR_CLONES
#endif

namespace raft_msf {
namespace corr {

// Dot product of two length-n rows, accumulated in 16 independent lanes (vectorisable
// without -ffast-math), then summed in a fixed order: deterministic for a given build.
RAFT_MSF_VECTOR_CLONES inline float dot(const float* a, const float* b, int64_t n) {
  float acc[16] = {0};
  int64_t i = 0;
  for (; i + 16 <= n; i += 16)
    for (int k = 0; k < 16; ++k) acc[k] += a[i + k] * b[i + k];
  float s = 0;
  for (; i < n; ++i) s += a[i] * b[i];
  for (int k = 0; k < 16; ++k) s += acc[k];
  return s;
}

RAFT_MSF_VECTOR_CLONES inline double dot(const double* a, const double* b, int64_t n) {
  double acc[8] = {0};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int k = 0; k < 8; ++k) acc[k] += a[i + k] * b[i + k];
  double s = 0;
  for (; i < n; ++i) s += a[i] * b[i];
  for (int k = 0; k < 8; ++k) s += acc[k];
  return s;
}

// y[0:n] += alpha * x[0:n]
RAFT_MSF_VECTOR_CLONES inline void axpy(float alpha, const float* x, float* y, int64_t n) {
  for (int64_t i = 0; i < n; ++i) y[i] += alpha * x[i];
}

RAFT_MSF_VECTOR_CLONES inline void axpy(double alpha, const double* x, double* y, int64_t n) {
  for (int64_t i = 0; i < n; ++i) y[i] += alpha * x[i];
}

// The window of one lookup centre in one level.
template <typename acc_t>
struct Window {
  bool active = false;  // false: every tap is outside the map (or the centre is NaN/Inf)
  int64_t x0 = 0;       // lattice origin floor(x) - r (column)
  int64_t y0 = 0;       // lattice origin floor(y) - r (row)
  acc_t fx = 0, fy = 0; // fractional parts shared by the whole window
};

// Window of centre (x, y) (already in this level's pixels) in an h x w map.
// A centre further than r + 2 outside the map has no tap inside it; the comparison is
// written so that NaN takes the inactive branch before any integer cast (torchvision's
// roi_align trick), and the bounds keep huge values from overflowing int64.
template <typename acc_t>
inline Window<acc_t> make_window(acc_t x, acc_t y, int64_t h, int64_t w, int64_t r) {
  Window<acc_t> win;
  const acc_t margin = static_cast<acc_t>(r + 2);
  if (!(x >= -margin && x <= static_cast<acc_t>(w) + margin && y >= -margin &&
        y <= static_cast<acc_t>(h) + margin))
    return win;
  const acc_t xf = std::floor(x);
  const acc_t yf = std::floor(y);
  win.active = true;
  win.fx = x - xf;
  win.fy = y - yf;
  win.x0 = static_cast<int64_t>(xf) - r;
  win.y0 = static_cast<int64_t>(yf) - r;
  return win;
}

// out[a*K + b] = bilinear combination of the lattice values v[i*(K+1) + j].
template <typename acc_t, typename out_t>
inline void combine_window(const acc_t* v, const Window<acc_t>& win, int64_t K, out_t* out, int64_t out_stride) {
  const int64_t K1 = K + 1;
  const acc_t w00 = (1 - win.fx) * (1 - win.fy), w10 = win.fx * (1 - win.fy);
  const acc_t w01 = (1 - win.fx) * win.fy, w11 = win.fx * win.fy;
  for (int64_t a = 0; a < K; ++a) {
    const acc_t* va = v + a * K1;
    const acc_t* vb = va + K1;
    for (int64_t b = 0; b < K; ++b) {
      const acc_t s = w00 * va[b] + w10 * vb[b] + w01 * va[b + 1] + w11 * vb[b + 1];
      out[(a * K + b) * out_stride] = static_cast<out_t>(s);
    }
  }
}

// Adjoint of combine_window: lattice coefficients g[i*(K+1) + j] (overwritten) from the
// output gradient G[(a*K + b) * stride]. Returns false when G is zero on the whole window.
template <typename acc_t, typename in_t>
inline bool scatter_window(const in_t* G, int64_t G_stride, const Window<acc_t>& win, int64_t K, acc_t* g) {
  const int64_t K1 = K + 1;
  for (int64_t i = 0; i < K1 * K1; ++i) g[i] = 0;
  const acc_t w00 = (1 - win.fx) * (1 - win.fy), w10 = win.fx * (1 - win.fy);
  const acc_t w01 = (1 - win.fx) * win.fy, w11 = win.fx * win.fy;
  bool any = false;
  for (int64_t a = 0; a < K; ++a) {
    acc_t* ga = g + a * K1;
    acc_t* gb = ga + K1;
    for (int64_t b = 0; b < K; ++b) {
      const acc_t gv = static_cast<acc_t>(G[(a * K + b) * G_stride]);
      if (gv == 0) continue;
      any = true;
      ga[b] += w00 * gv;
      gb[b] += w10 * gv;
      ga[b + 1] += w01 * gv;
      gb[b + 1] += w11 * gv;
    }
  }
  return any;
}

// Gradient of sum_ab G[ab] out[ab] with respect to the centre (x, y) of this level, given
// the lattice values v (the derivative of the bilinear weights).
template <typename acc_t, typename in_t>
inline void window_coords_grad(const in_t* G, int64_t G_stride, const acc_t* v, const Window<acc_t>& win, int64_t K,
                               acc_t& gx, acc_t& gy) {
  const int64_t K1 = K + 1;
  acc_t sx = 0, sy = 0;
  for (int64_t a = 0; a < K; ++a) {
    const acc_t* va = v + a * K1;
    const acc_t* vb = va + K1;
    for (int64_t b = 0; b < K; ++b) {
      const acc_t gv = static_cast<acc_t>(G[(a * K + b) * G_stride]);
      sx += gv * ((1 - win.fy) * (vb[b] - va[b]) + win.fy * (vb[b + 1] - va[b + 1]));
      sy += gv * ((1 - win.fx) * (va[b + 1] - va[b]) + win.fx * (vb[b + 1] - vb[b]));
    }
  }
  gx = sx;
  gy = sy;
}

// Valid lattice index range [lo, hi) along one axis: origin + i in [0, size).
inline void lattice_range(int64_t origin, int64_t size, int64_t K1, int64_t& lo, int64_t& hi) {
  lo = origin < 0 ? -origin : 0;
  hi = size - origin < K1 ? size - origin : K1;
  if (hi < lo) hi = lo;
}

}  // namespace corr
}  // namespace raft_msf

namespace raft_msf {
namespace corr {

// fmap2 (B, C, H, W) average-pooled 2x2 (floor) l times, l = 0..num_levels-1. A map without
// elements (B = 0 or C = 0) pools to an empty map of the pooled shape (at::avg_pool2d refuses C = 0).
inline std::vector<at::Tensor> pooled_levels(const at::Tensor& fmap2, int64_t num_levels) {
  std::vector<at::Tensor> levels;
  levels.reserve(num_levels);
  at::Tensor cur = fmap2;
  levels.push_back(cur);
  for (int64_t l = 1; l < num_levels; ++l) {
    cur = cur.numel() == 0 ? at::empty({cur.size(0), cur.size(1), cur.size(2) / 2, cur.size(3) / 2}, cur.options())
                           : at::avg_pool2d(cur, {2, 2}, {2, 2});
    levels.push_back(cur);
  }
  return levels;
}

// grad_fmap2 (B, C, H, W) += adjoint of "pool l times" applied to grad_pooled (B, C, H >> l, W >> l):
// every target cell of a pooled cell gets its gradient / 4^l (cells dropped by floor get none).
inline void unpool_add(at::Tensor& grad_fmap2, const at::Tensor& grad_pooled, int64_t level) {
  if (level == 0) {
    grad_fmap2.add_(grad_pooled);
    return;
  }
  const int64_t s = int64_t(1) << level;
  const int64_t B = grad_pooled.size(0), C = grad_pooled.size(1), h = grad_pooled.size(2), w = grad_pooled.size(3);
  at::Tensor up = grad_pooled.reshape({B, C, h, 1, w, 1}).expand({B, C, h, s, w, s}).reshape({B, C, h * s, w * s});
  grad_fmap2.narrow(2, 0, h * s).narrow(3, 0, w * s).add_(up, 1.0 / static_cast<double>(s * s));
}


// Channels-last pooled levels of fmap2: (B, h_l, w_l, C) contiguous.
inline std::vector<at::Tensor> pooled_channels_last(const at::Tensor& fmap2, int64_t num_levels) {
  std::vector<at::Tensor> out;
  for (const auto& t : pooled_levels(fmap2, num_levels)) out.push_back(t.permute({0, 2, 3, 1}).contiguous());
  return out;
}

// scale * fmap1 as (B, H1*W1, C) contiguous, in one pass and one new buffer (never aliasing fmap1).
inline at::Tensor scaled_channels_last(const at::Tensor& fmap1, double scale) {
  at::Tensor view = fmap1.reshape({fmap1.size(0), fmap1.size(1), fmap1.size(2) * fmap1.size(3)}).transpose(1, 2);
  at::Tensor out = at::empty(view.sizes(), fmap1.options());
  at::mul_out(out, view, at::scalar_tensor(scale, fmap1.options()));
  return out;
}


// Chunk count of a deterministic scatter over N query rows into `total`-element buffers: a
// function of the problem size only, never of the thread count, so the reduction order (hence
// every bit of the result) is the same on any number of threads. At least kRowsPerChunk rows
// per chunk, at most kMaxChunks chunks, and at most kBufferBudget elements of buffers in all
// (one chunk whatever its size).
inline int64_t scatter_chunks(int64_t N, int64_t total) {
  constexpr int64_t kRowsPerChunk = 128, kMaxChunks = 8, kBufferBudget = int64_t(1) << 24;
  int64_t chunks = std::min<int64_t>(kMaxChunks, N / kRowsPerChunk);
  chunks = std::min<int64_t>(chunks, kBufferBudget / std::max<int64_t>(1, total));
  return std::max<int64_t>(1, chunks);
}

// Deterministic scatter over N query rows: `run(begin, end, buffer)` accumulates into the
// buffer of its chunk (`chunks` contiguous ranges of rows, each with its own `total`-element
// slice of `buffers`, zero-initialised by the caller); the slices are then summed into the
// first in chunk order. Chunk boundaries depend only on N and `chunks` (scatter_chunks), so
// the result does not depend on the thread count or the scheduling.
template <typename scalar_t, typename Run>
inline void chunked_scatter(int64_t N, int64_t chunks, int64_t total, scalar_t* buffers, const Run& run) {
  at::parallel_for(0, chunks, 1, [&](int64_t cb, int64_t ce) {
    for (int64_t c = cb; c < ce; ++c) run(N * c / chunks, N * (c + 1) / chunks, buffers + c * total);
  });
  if (chunks > 1) {
    at::parallel_for(0, total, 16384, [&](int64_t eb, int64_t ee) {
      for (int64_t c = 1; c < chunks; ++c) {
        const scalar_t* src = buffers + c * total;
        for (int64_t e = eb; e < ee; ++e) buffers[e] += src[e];
      }
    });
  }
}

}  // namespace corr
}  // namespace raft_msf
