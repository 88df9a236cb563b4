// Shared pieces of the 1-D (stereo) correlation CPU kernels, on top of the 2-D ones
// (corr_kernel_common.h: the NaN-safe window, the lattice range, dot/axpy, empty_big).
//
// A 1-D lookup is RAFT-Stereo's: a volume row of width w viewed as an (1, w) map sampled at
// y = 0, so its window is exactly the 2-D window of a height-1 map (make_window with y = 0;
// only x0 and fx are used). The K taps at x + a - r share the fractional part fx, so they lie
// on the K + 1 lattice points x0 + i, i in [0, K], x0 = floor(x) - r:
//   out[a] = (1 - fx) v[a] + fx v[a + 1], lattice points outside the row hold 0.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <vector>

#include "checks.h"
#include "corr_kernel_common.h"

namespace raft_msf {
namespace corr1d {

using corr::Window;

// Window of centre x (this level's pixels) in a row of width w.
template <typename acc_t>
inline Window<acc_t> make_window(acc_t x, int64_t w, int64_t r) {
  return corr::make_window<acc_t>(x, acc_t(0), /*h=*/1, w, r);
}

// out[a * out_stride] = linear combination of the lattice values v[0..K].
template <typename acc_t, typename out_t>
inline void combine_window(const acc_t* v, const Window<acc_t>& win, int64_t K, out_t* out, int64_t out_stride) {
  const acc_t w0 = 1 - win.fx, w1 = win.fx;
  for (int64_t a = 0; a < K; ++a) out[a * out_stride] = static_cast<out_t>(w0 * v[a] + w1 * v[a + 1]);
}

// Adjoint of combine_window: g[0..K] (overwritten) from the output gradient G[a * stride].
// Returns false when G is zero on the whole window.
template <typename acc_t, typename in_t>
inline bool scatter_window(const in_t* G, int64_t G_stride, const Window<acc_t>& win, int64_t K, acc_t* g) {
  const acc_t w0 = 1 - win.fx, w1 = win.fx;
  for (int64_t i = 0; i <= K; ++i) g[i] = 0;
  bool any = false;
  for (int64_t a = 0; a < K; ++a) {
    const acc_t gv = static_cast<acc_t>(G[a * G_stride]);
    if (gv == 0) continue;
    any = true;
    g[a] += w0 * gv;
    g[a + 1] += w1 * gv;
  }
  return any;
}

// d/dx of sum_a G[a] out[a] for this level's centre x, given the lattice values v.
template <typename acc_t, typename in_t>
inline acc_t window_coords_grad(const in_t* G, int64_t G_stride, const acc_t* v, int64_t K) {
  acc_t s = 0;
  for (int64_t a = 0; a < K; ++a) s += static_cast<acc_t>(G[a * G_stride]) * (v[a + 1] - v[a]);
  return s;
}

// Adds the lattice gradient g[i] (level l, origin x0, lattice points [lo, hi)) to the level-0
// row `row0` through the adjoint of the pooling chain: level-l point q is the mean of the
// level-0 points [q 2^l, (q + 1) 2^l), each of which gets g / 2^l.
template <typename acc_t, typename scalar_t>
inline void unpool_lattice_add(const acc_t* g, int64_t x0, int64_t lo, int64_t hi, int64_t level, scalar_t* row0) {
  const int64_t s = int64_t(1) << level;
  const acc_t inv = acc_t(1) / static_cast<acc_t>(s);
  for (int64_t i = lo; i < hi; ++i) {
    if (g[i] == 0) continue;
    const scalar_t v = static_cast<scalar_t>(g[i] * inv);
    scalar_t* d = row0 + (x0 + i) * s;
    for (int64_t k = 0; k < s; ++k) d[k] += v;
  }
}

// Shape checks of a feature-map pair (B, C, H, W1), (B, C, H, W2) for num_levels levels.
inline void check_fmaps(const at::Tensor& fmap1, const at::Tensor& fmap2, int64_t num_levels) {
  RAFT_MSF_CHECK_DIM(fmap1, 4, "fmap1", "(B, C, H, W1)");
  RAFT_MSF_CHECK_DIM(fmap2, 4, "fmap2", "(B, C, H, W2)");
  RAFT_MSF_CHECK_FLOATING(fmap1, "fmap1");
  RAFT_MSF_CHECK_SAME_DTYPE(fmap1, fmap2, "fmap1", "fmap2");
  RAFT_MSF_CHECK_CPU(fmap1, "fmap1");
  RAFT_MSF_CHECK_CPU(fmap2, "fmap2");
  TORCH_CHECK(fmap1.size(0) == fmap2.size(0), "fmap1 and fmap2 must have the same batch size, got ", fmap1.size(0),
              " and ", fmap2.size(0));
  TORCH_CHECK(fmap1.size(1) == fmap2.size(1), "fmap1 and fmap2 must have the same channel count, got ",
              fmap1.size(1), " and ", fmap2.size(1));
  TORCH_CHECK(fmap1.size(2) == fmap2.size(2),
              "fmap1 and fmap2 must have the same height H (rectified rows), got ", fmap1.size(2), " and ",
              fmap2.size(2));
  TORCH_CHECK(num_levels >= 1, "num_levels must be >= 1, got ", num_levels);
  TORCH_CHECK(num_levels <= 16, "num_levels must be <= 16, got ", num_levels);
  TORCH_CHECK((fmap2.size(3) >> (num_levels - 1)) >= 1, "fmap2 is too narrow for num_levels = ", num_levels,
              ": its W2 = ", fmap2.size(3), " must be at least ", int64_t(1) << (num_levels - 1));
}

// coords (B, 1 or 2, H, W1), floating, CPU, same dtype as `like`.
inline void check_coords(const at::Tensor& coords, const at::Tensor& like, const char* like_name) {
  RAFT_MSF_CHECK_DIM(coords, 4, "coords", "(B, 1 or 2, H, W1)");
  TORCH_CHECK(coords.size(1) == 1 || coords.size(1) == 2, "coords must have size(1) = 1 (x) or 2 (x, y), got ",
              coords.size(1), " (shape ", shape_str(coords), ")");
  RAFT_MSF_CHECK_FLOATING(coords, "coords");
  RAFT_MSF_CHECK_CPU(coords, "coords");
  TORCH_CHECK(coords.scalar_type() == like.scalar_type(), like_name, " and coords must have the same dtype, got ",
              like.scalar_type(), " and ", coords.scalar_type());
}

inline void check_radius(int64_t radius) {
  TORCH_CHECK(radius >= 0, "radius must be >= 0, got ", radius);
  TORCH_CHECK(radius <= 64, "radius must be <= 64, got ", radius);
}

// fmap2 (B, C, H, W) average-pooled by 2 along W (floor) l times, l = 0..num_levels-1,
// each as channels-last (B, H, W >> l, C) contiguous.
inline std::vector<at::Tensor> pooled_rows_channels_last(const at::Tensor& fmap2, int64_t num_levels) {
  std::vector<at::Tensor> out;
  out.reserve(num_levels);
  at::Tensor cur = fmap2;
  for (int64_t l = 0; l < num_levels; ++l) {
    if (l) cur = at::avg_pool2d(cur, {1, 2}, {1, 2});
    out.push_back(cur.permute({0, 2, 3, 1}).contiguous());
  }
  return out;
}

// grad_fmap2 (B, C, H, W) += adjoint of "pool by 2 along W, l times" of grad_pooled (B, C, H, W >> l):
// each of the 2^l source columns of a pooled column gets its gradient / 2^l (floor-dropped ones none).
inline void unpool_rows_add(at::Tensor& grad_fmap2, const at::Tensor& grad_pooled, int64_t level) {
  if (level == 0) {
    grad_fmap2.add_(grad_pooled);
    return;
  }
  const int64_t s = int64_t(1) << level;
  const int64_t B = grad_pooled.size(0), C = grad_pooled.size(1), H = grad_pooled.size(2), w = grad_pooled.size(3);
  at::Tensor up = grad_pooled.reshape({B, C, H, w, 1}).expand({B, C, H, w, s}).reshape({B, C, H, w * s});
  grad_fmap2.narrow(3, 0, w * s).add_(up, 1.0 / static_cast<double>(s));
}

}  // namespace corr1d
}  // namespace raft_msf
