// Shared pieces of the 1-D (stereo) correlation CPU kernels, on top of the 2-D ones
// (corr_kernel_common.h: the NaN-safe window, the lattice range; buffer_cache.h: empty_big).
//
// A 1-D lookup is RAFT-Stereo's: a volume row of width w viewed as an (1, w) map sampled at
// y = 0, so its window is exactly the 2-D window of a height-1 map (make_window with y = 0;
// only x0 and fx are used). The K taps at x + a - r share the fractional part fx, so they lie
// on the K + 1 lattice points x0 + i, i in [0, K], x0 = floor(x) - r:
//   out[a] = (1 - fx) v[a] + fx v[a + 1], lattice points outside the row hold 0.
#pragma once

#include <ATen/ATen.h>
#include <ATen/OpMathType.h>

#include <cstdint>
#include <tuple>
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

// Adjoint of the pooling chain for one query row: level-l entry q is the mean of the level-0
// entries [q 2^l, (q + 1) 2^l), so each of them gets src[q] / 2^l (added to row0).
template <typename scalar_t>
inline void unpool_row_add(const scalar_t* src, int64_t w, int64_t level, scalar_t* row0) {
  const int64_t s = int64_t(1) << level;
  const scalar_t inv = scalar_t(1) / static_cast<scalar_t>(s);
  for (int64_t q = 0; q < w; ++q) {
    const scalar_t v = src[q] * inv;
    scalar_t* d = row0 + q * s;
    for (int64_t k = 0; k < s; ++k) d[k] += v;
  }
}

// Coarser levels of `count` consecutive query rows: level l row j = mean of level l-1 entries
// 2j, 2j+1 (RAFT-Stereo's avg_pool2d([1, 2]), floor). lv[l] points at the first row's level l.
template <typename scalar_t>
inline void pool_query_rows(const std::vector<scalar_t*>& lv, const std::vector<int64_t>& ws, int64_t count) {
  using acc_t = at::opmath_type<scalar_t>;
  for (int64_t n = 0; n < count; ++n) {
    for (size_t l = 1; l < lv.size(); ++l) {
      const scalar_t* src = lv[l - 1] + n * ws[l - 1];
      scalar_t* d = lv[l] + n * ws[l];
      for (int64_t j = 0; j < ws[l]; ++j)
        d[j] = static_cast<scalar_t>((static_cast<acc_t>(src[2 * j]) + static_cast<acc_t>(src[2 * j + 1])) * acc_t(0.5));
    }
  }
}

// Lattice values v[i] = row[x0 + i], i in [0, K], zero outside [0, w).
template <typename scalar_t, typename acc_t>
inline void read_lattice(const scalar_t* row, int64_t w, const Window<acc_t>& win, int64_t K1, acc_t* v) {
  if (win.x0 >= 0 && win.x0 + K1 <= w) {
    const scalar_t* r = row + win.x0;
    for (int64_t i = 0; i < K1; ++i) v[i] = static_cast<acc_t>(r[i]);
    return;
  }
  int64_t lo, hi;
  corr::lattice_range(win.x0, w, K1, lo, hi);
  for (int64_t i = 0; i < K1; ++i) v[i] = (i >= lo && i < hi) ? static_cast<acc_t>(row[win.x0 + i]) : acc_t(0);
}

// The lookup of one query at centre x: rows[l] is its level-l row (width ws[l]); writes
// out[(l*K + a) * stride]. v: K+1 scratch values.
template <typename scalar_t, typename acc_t>
inline void lookup_query(const scalar_t* const* rows, const int64_t* ws, int64_t L, acc_t x, int64_t radius,
                         scalar_t* out, int64_t stride, acc_t* v) {
  const int64_t K = 2 * radius + 1;
  for (int64_t l = 0; l < L; ++l) {
    const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
    const auto win = corr1d::make_window<acc_t>(x * inv, ws[l], radius);
    scalar_t* o = out + l * K * stride;
    if (!win.active) {
      for (int64_t a = 0; a < K; ++a) o[a * stride] = scalar_t(0);
      continue;
    }
    corr1d::read_lattice(rows[l], ws[l], win, K + 1, v);
    corr1d::combine_window(v, win, K, o, stride);
  }
}

// d/dx of sum_c G[c * stride] out[c] for one query (the coords gradient), rows as in lookup_query.
template <typename scalar_t, typename acc_t>
inline acc_t lookup_query_coords_grad(const scalar_t* const* rows, const int64_t* ws, int64_t L, acc_t x,
                                      int64_t radius, const scalar_t* G, int64_t stride, acc_t* v) {
  const int64_t K = 2 * radius + 1;
  acc_t gx = 0;
  for (int64_t l = 0; l < L; ++l) {
    const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
    const auto win = corr1d::make_window<acc_t>(x * inv, ws[l], radius);
    if (!win.active) continue;
    corr1d::read_lattice(rows[l], ws[l], win, K + 1, v);
    gx += corr1d::window_coords_grad(G + l * K * stride, stride, v, K) * inv;
  }
  return gx;
}

// dst (W1, W2) = scale * fmap1[b, :, h, :]^T fmap2[b, :, h, :]: the volume slice of image row
// (b, h), one GEMM (fmap1 read through a transposed view, scale as alpha). Call inside a
// parallel region under an at::ThreadLocalStateGuard.
inline void row_correlation(const at::Tensor& fmap1, const at::Tensor& fmap2, int64_t b, int64_t h, double scale,
                            at::Tensor& dst) {
  at::addmm_out(dst, dst, fmap1.select(0, b).select(1, h).t(), fmap2.select(0, b).select(1, h), /*beta=*/0,
                /*alpha=*/scale);
}

// CorrBlock1D's deferred backward (contract: ../corr1d_ops.h, _corr1d_block_backward);
// also the feature backward of the on-the-fly lookup (one lookup). In corr1d_pyramid_kernel.cpp.
std::tuple<at::Tensor, at::Tensor> block_backward(at::TensorList grads, at::TensorList coords, const at::Tensor& fmap1,
                                                  const at::Tensor& fmap2, int64_t num_levels, int64_t radius,
                                                  double scale, bool need_fmap1, bool need_fmap2);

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

}  // namespace corr1d
}  // namespace raft_msf
