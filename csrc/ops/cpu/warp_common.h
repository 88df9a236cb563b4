// Shared pieces of the warping kernels (project_scene_flow, bilinear_sample, warp_by_scene_flow,
// forward_splat): argument checks, the bilinear tap computation (per point, and per row of points
// applied channel plane by channel plane), the scene-flow projection with its chain rule, and a
// deterministic scatter scheduler that zeroes and reduces only the rows a chunk can touch. Everything here mirrors
// raft_msf/ops/reference.py, which is the written semantics; see the contracts below.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

#include "ops/cpu/checks.h"

// ---------------------------------------------------------------------------------------------
// Checks (in addition to checks.h; kept here so the correlation kernels' header stays untouched).
// ---------------------------------------------------------------------------------------------

// Size `dim` of `a` and `b` must agree (e.g. the batch size of two inputs).
#define RAFT_MSF_CHECK_SAME_SIZE(a, b, dim, name_a, name_b, what)                              \
  TORCH_CHECK((a).size(dim) == (b).size(dim), name_a " and " name_b " must have the same ", what, \
              ", got ", (a).size(dim), " and ", (b).size(dim), " (shapes ",                    \
              ::raft_msf::shape_str(a), " and ", ::raft_msf::shape_str(b), ")")

// `a` and `b` must live on the same device.
#define RAFT_MSF_CHECK_SAME_DEVICE(a, b, name_a, name_b)                                       \
  TORCH_CHECK((a).device() == (b).device(), name_a " and " name_b                              \
              " must be on the same device, got ", (a).device(), " and ", (b).device())

namespace raft_msf {
namespace warp {

// Depth-range arguments of the projection: baseline > 0, 0 < min_depth < max_depth.
inline void check_depth_args(double baseline, double min_depth, double max_depth) {
  TORCH_CHECK(std::isfinite(baseline) && baseline > 0, "baseline must be a positive finite number (metres), got ",
              baseline);
  TORCH_CHECK(std::isfinite(min_depth) && min_depth > 0, "min_depth must be a positive finite number (metres), got ",
              min_depth);
  TORCH_CHECK(std::isfinite(max_depth) && max_depth > min_depth, "max_depth must be finite and greater than min_depth = ",
              min_depth, ", got ", max_depth);
}

// disp (B, 1, H, W), sf (B, 3, H, W), K (B, 3, 3): ranks, channels, sizes, dtypes, devices.
inline void check_geometry_inputs(const at::Tensor& disp, const at::Tensor& sf, const at::Tensor& K) {
  RAFT_MSF_CHECK_DIM(disp, 4, "disp", "(B, 1, H, W)");
  RAFT_MSF_CHECK_DIM(sf, 4, "sf", "(B, 3, H, W)");
  RAFT_MSF_CHECK_DIM(K, 3, "K", "(B, 3, 3)");
  RAFT_MSF_CHECK_SIZE(disp, 1, 1, "disp", "channels (dim 1)");
  RAFT_MSF_CHECK_SIZE(sf, 1, 3, "sf", "channels (dim 1)");
  TORCH_CHECK(K.size(1) == 3 && K.size(2) == 3, "K must be a (B, 3, 3) intrinsics tensor, got shape ",
              shape_str(K));
  RAFT_MSF_CHECK_SAME_SIZE(disp, sf, 0, "disp", "sf", "batch size");
  RAFT_MSF_CHECK_SAME_SIZE(disp, K, 0, "disp", "K", "batch size");
  TORCH_CHECK(disp.size(2) == sf.size(2) && disp.size(3) == sf.size(3),
              "disp and sf must have the same spatial size (H, W), got shapes ", shape_str(disp), " and ",
              shape_str(sf));
  RAFT_MSF_CHECK_FLOATING(disp, "disp");
  RAFT_MSF_CHECK_SAME_DTYPE(disp, sf, "disp", "sf");
  RAFT_MSF_CHECK_SAME_DTYPE(disp, K, "disp", "K");
  RAFT_MSF_CHECK_CPU(disp, "disp");
  RAFT_MSF_CHECK_SAME_DEVICE(disp, sf, "disp", "sf");
  RAFT_MSF_CHECK_SAME_DEVICE(disp, K, "disp", "K");
}

// Margin outside the map to which coordinates are clamped before the integer cast (reference.py
// _OUTSIDE_MARGIN): taps further out have zero weight anyway; the clamp keeps int64 safe.
constexpr double kOutsideMargin = 2.0;
// Guard of the division by disparity (geometry.DISP_EPS).
constexpr double kDispEps = 1e-8;

// The bilinear taps of a point that fall inside the map, in the reference's order
// (dx, dy) = (0,0), (0,1), (1,0), (1,1) with taps outside the map left out (zero padding: they
// contribute exactly nothing, not even a NaN of a border pixel). n is their number (0..4);
// off[k] is the flat index into an (H, W) plane, w[k] the weight, gx[k], gy[k] are d w[k] / dx
// and d w[k] / dy.
template <typename T>
struct Taps {
  int n;
  int64_t off[4];
  T w[4];
  T gx[4];
  T gy[4];
};

// Taps of the point (x, y) of a (height, width) map. Non-finite points behave as a point at
// (-2, -2) (no tap inside), and points are clamped to [-2, W+2] x [-2, H+2] before the integer
// cast, exactly as the reference does, so any input (NaN, Inf, 1e30) is safe.
template <typename T>
inline void compute_taps(T x, T y, int64_t height, int64_t width, Taps<T>& t) {
  // Fast path, the common case: all four taps inside (0 <= x < W-1, 0 <= y < H-1; false for NaN).
  // There floor is the truncating cast, and the result is the general path's bit for bit.
  if (x >= T(0) && y >= T(0) && x < static_cast<T>(width - 1) && y < static_cast<T>(height - 1)) {
    const int64_t ix0 = static_cast<int64_t>(x);
    const int64_t iy0 = static_cast<int64_t>(y);
    const T wx1 = x - static_cast<T>(ix0);
    const T wy1 = y - static_cast<T>(iy0);
    const T wx0 = T(1) - wx1;
    const T wy0 = T(1) - wy1;
    const int64_t o = iy0 * width + ix0;
    t.n = 4;
    t.off[0] = o;
    t.off[1] = o + width;
    t.off[2] = o + 1;
    t.off[3] = o + width + 1;
    t.w[0] = wx0 * wy0;
    t.w[1] = wx0 * wy1;
    t.w[2] = wx1 * wy0;
    t.w[3] = wx1 * wy1;
    t.gx[0] = -wy0;
    t.gx[1] = -wy1;
    t.gx[2] = wy0;
    t.gx[3] = wy1;
    t.gy[0] = -wx0;
    t.gy[1] = wx0;
    t.gy[2] = -wx1;
    t.gy[3] = wx1;
    return;
  }
  const T margin = static_cast<T>(kOutsideMargin);
  if (!(std::isfinite(x) && std::isfinite(y))) {
    t.n = 0;
    return;
  }
  x = std::min(std::max(x, -margin), static_cast<T>(width) + margin);
  y = std::min(std::max(y, -margin), static_cast<T>(height) + margin);
  const T fx0 = std::floor(x);
  const T fy0 = std::floor(y);
  const T wx1 = x - fx0;
  const T wy1 = y - fy0;
  const T wx0 = T(1) - wx1;
  const T wy0 = T(1) - wy1;
  const int64_t ix0 = static_cast<int64_t>(fx0);
  const int64_t iy0 = static_cast<int64_t>(fy0);
  const bool in_x[2] = {ix0 >= 0 && ix0 <= width - 1, ix0 + 1 >= 0 && ix0 + 1 <= width - 1};
  const bool in_y[2] = {iy0 >= 0 && iy0 <= height - 1, iy0 + 1 >= 0 && iy0 + 1 <= height - 1};
  const T wx[2] = {wx0, wx1};
  const T wy[2] = {wy0, wy1};
  int n = 0;
  for (int dx = 0; dx < 2; ++dx) {
    if (!in_x[dx]) continue;
    for (int dy = 0; dy < 2; ++dy) {
      if (!in_y[dy]) continue;
      t.off[n] = (iy0 + dy) * width + (ix0 + dx);
      t.w[n] = wx[dx] * wy[dy];
      t.gx[n] = dx ? wy[dy] : -wy[dy];
      t.gy[n] = dy ? wx[dx] : -wx[dx];
      ++n;
    }
  }
  t.n = n;
}

// The validity mask of bilinear_sample: finite and inside [0, W-1] x [0, H-1].
template <typename T>
inline bool inside_map(T x, T y, int64_t height, int64_t width) {
  return std::isfinite(x) && std::isfinite(y) && x >= T(0) && x <= static_cast<T>(width - 1) && y >= T(0) &&
         y <= static_cast<T>(height - 1);
}

// The taps of one row of points, computed once and then applied channel by channel (so each
// pass over a channel plane touches only its two source rows and one output row, and the tap
// arithmetic is not repeated per channel). Points whose four taps are all inside (the common
// case) are kept as structure-of-arrays (flat offset of the top-left tap and the four weights);
// the others keep their full Taps (only those taps inside the map: zero padding, so a NaN of a
// border pixel cannot leak). Per output element the products and the order of the additions are
// those of a per-pixel loop over the taps k = 0..n-1 (and over the channels, for the coords
// gradient), so the results do not depend on this layout.
template <typename T>
class RowTaps {
 public:
  RowTaps(int64_t height, int64_t width, int64_t count) : height_(height), width_(width), count_(count) {
    const size_t n = static_cast<size_t>(std::max<int64_t>(count, 0));
    fast_.resize(n);
    off_.resize(n);
    wx1_.resize(n);
    wy1_.resize(n);
    for (auto& w : w_) w.resize(n);
    slow_.reset(new Taps<T>[n]);  // default-initialised: only the slow points' entries are written and read
  }

  int64_t count() const { return count_; }

  // Taps of point u of the row: the fast path of compute_taps, stored as arrays, else compute_taps.
  inline void set(int64_t u, T x, T y) {
    if (x >= T(0) && y >= T(0) && x < static_cast<T>(width_ - 1) && y < static_cast<T>(height_ - 1)) {
      const int64_t ix0 = static_cast<int64_t>(x);
      const int64_t iy0 = static_cast<int64_t>(y);
      const T wx1 = x - static_cast<T>(ix0);
      const T wy1 = y - static_cast<T>(iy0);
      const T wx0 = T(1) - wx1;
      const T wy0 = T(1) - wy1;
      fast_[u] = 1;
      off_[u] = iy0 * width_ + ix0;
      wx1_[u] = wx1;
      wy1_[u] = wy1;
      w_[0][u] = wx0 * wy0;
      w_[1][u] = wx0 * wy1;
      w_[2][u] = wx1 * wy0;
      w_[3][u] = wx1 * wy1;
      return;
    }
    fast_[u] = 0;
    compute_taps<T>(x, y, height_, width_, slow_[u]);
  }

  // out[u] = sum_k w_k plane[off_k] for the row's points (one channel plane of the sampled map).
  template <typename scalar_t>
  void sample(const scalar_t* plane, scalar_t* out) const {
    const int64_t w = width_;
    for (int64_t u = 0; u < count_; ++u) {
      T acc = T(0);
      if (fast_[u]) {
        const scalar_t* p = plane + off_[u];
        acc += static_cast<T>(p[0]) * w_[0][u];
        acc += static_cast<T>(p[w]) * w_[1][u];
        acc += static_cast<T>(p[1]) * w_[2][u];
        acc += static_cast<T>(p[w + 1]) * w_[3][u];
      } else {
        const Taps<T>& t = slow_[u];
        for (int k = 0; k < t.n; ++k) acc += static_cast<T>(plane[t.off[k]]) * t.w[k];
      }
      out[u] = static_cast<scalar_t>(acc);
    }
  }

  // gx[u] += g[u] * d sample / dx, gy[u] likewise, for one channel (plane of the sampled map, g
  // the row of that channel's incoming gradient). Start from gx = gy = 0 and call it for the
  // channels in order: the sums are sample_coords_grad's.
  template <typename scalar_t>
  void accumulate_coords_grad(const scalar_t* plane, const scalar_t* g, T* gx, T* gy, int64_t g_step = 1) const {
    const int64_t w = width_;
    for (int64_t u = 0; u < count_; ++u) {
      if (fast_[u]) {
        const scalar_t* p = plane + off_[u];
        const T v0 = static_cast<T>(p[0]), v1 = static_cast<T>(p[w]);
        const T v2 = static_cast<T>(p[1]), v3 = static_cast<T>(p[w + 1]);
        const T wx1 = wx1_[u], wy1 = wy1_[u];
        const T wx0 = T(1) - wx1, wy0 = T(1) - wy1;
        T dx = T(0), dy = T(0);
        dx += -wy0 * v0;
        dy += -wx0 * v0;
        dx += -wy1 * v1;
        dy += wx0 * v1;
        dx += wy0 * v2;
        dy += -wx1 * v2;
        dx += wy1 * v3;
        dy += wx1 * v3;
        const T gc = static_cast<T>(g[u * g_step]);
        gx[u] += gc * dx;
        gy[u] += gc * dy;
      } else {
        const Taps<T>& t = slow_[u];
        if (t.n == 0) continue;
        T dx = T(0), dy = T(0);
        for (int k = 0; k < t.n; ++k) {
          const T val = static_cast<T>(plane[t.off[k]]);
          dx += t.gx[k] * val;
          dy += t.gy[k] * val;
        }
        const T gc = static_cast<T>(g[u * g_step]);
        gx[u] += gc * dx;
        gy[u] += gc * dy;
      }
    }
  }

  // target[off_k] += w_k g[u * g_step] for the row's points (one channel plane of the gradient).
  template <typename scalar_t>
  void scatter(T* target, const scalar_t* g, int64_t g_step = 1) const {
    const int64_t w = width_;
    for (int64_t u = 0; u < count_; ++u) {
      const T gc = static_cast<T>(g[u * g_step]);
      if (fast_[u]) {
        T* p = target + off_[u];
        p[0] += gc * w_[0][u];
        p[w] += gc * w_[1][u];
        p[1] += gc * w_[2][u];
        p[w + 1] += gc * w_[3][u];
      } else {
        const Taps<T>& t = slow_[u];
        for (int k = 0; k < t.n; ++k) target[t.off[k]] += gc * t.w[k];
      }
    }
  }

 private:
  int64_t height_, width_, count_;
  std::vector<uint8_t> fast_;
  std::vector<int64_t> off_;
  std::vector<T> wx1_, wy1_;
  std::vector<T> w_[4];
  std::unique_ptr<Taps<T>[]> slow_;
};

// Per-batch camera constants of the projection: K (row-major 3x3) and f_x * baseline.
template <typename T>
struct Camera {
  T k[9];
  T fxb;
};

// Reads K (B, 3, 3), contiguous, into per-batch cameras; checks f_x, f_y > 0 and det(K) != 0
// (the reference's torch.linalg.solve fails on a singular K).
template <typename scalar_t, typename T>
std::vector<Camera<T>> load_cameras(const at::Tensor& K, double baseline) {
  const int64_t batch = K.size(0);
  const scalar_t* k = K.const_data_ptr<scalar_t>();
  std::vector<Camera<T>> cams(static_cast<size_t>(batch));
  for (int64_t b = 0; b < batch; ++b) {
    const scalar_t* kb = k + b * 9;
    TORCH_CHECK(kb[0] > 0 && kb[4] > 0,
                "K must have positive focal lengths f_x = K[:, 0, 0] and f_y = K[:, 1, 1], got ", kb[0], " and ",
                kb[4], " in batch element ", b);
    double m[9];
    for (int i = 0; i < 9; ++i) m[i] = static_cast<double>(kb[i]);
    const double det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) +
                       m[2] * (m[3] * m[7] - m[4] * m[6]);
    TORCH_CHECK(std::isfinite(det) && det != 0.0, "K must be a finite invertible matrix, got det(K) = ", det,
                " in batch element ", b);
    Camera<T>& c = cams[static_cast<size_t>(b)];
    for (int i = 0; i < 9; ++i) c.k[i] = static_cast<T>(kb[i]);
    c.fxb = static_cast<T>(kb[0]) * static_cast<T>(baseline);
  }
  return cams;
}

// Intermediate values of one pixel's projection, kept for the chain rule.
//   denom = d W + 1e-8; raw = f_x b / denom; Z = clamp(raw, min_depth, max_depth)
//   q = K (Z K^-1 p~ + s) = Z p~ + K s     (K K^-1 = I, so no inverse is needed)
//   zc = max(q_z, min_depth); coords = (q_x, q_y) / zc
// depth_active / z_active: the clamp lets the gradient through (torch's clamp backward is
// inclusive at both bounds; NaN compares false, so NaN passes no gradient through the clamp).
template <typename T>
struct Projected {
  T x, y;
  T denom, raw, z, qx, qy, qz, zc;
  bool depth_active, z_active;
};

template <typename T>
inline void project_pixel(T d, T s0, T s1, T s2, T u, T v, T width, const Camera<T>& cam, T min_depth, T max_depth,
                          Projected<T>& p) {
  p.denom = d * width + static_cast<T>(kDispEps);
  const T raw = cam.fxb / p.denom;
  p.raw = raw;
  // clamp that keeps NaN (as torch.clamp does)
  p.z = raw < min_depth ? min_depth : (raw > max_depth ? max_depth : raw);
  p.depth_active = raw >= min_depth && raw <= max_depth;
  const T* k = cam.k;
  p.qx = p.z * u + (k[0] * s0 + k[1] * s1 + k[2] * s2);
  p.qy = p.z * v + (k[3] * s0 + k[4] * s1 + k[5] * s2);
  p.qz = p.z + (k[6] * s0 + k[7] * s1 + k[8] * s2);
  p.zc = p.qz < min_depth ? min_depth : p.qz;
  p.z_active = p.qz >= min_depth;
  p.x = p.qx / p.zc;
  p.y = p.qy / p.zc;
}

// Chain rule of project_pixel: from (dL/dx, dL/dy) to dL/dd and dL/ds.
template <typename T>
inline void project_pixel_backward(T gx, T gy, T u, T v, T width, const Camera<T>& cam, const Projected<T>& p, T& gd,
                                   T& gs0, T& gs1, T& gs2) {
  const T gqx = gx / p.zc;
  const T gqy = gy / p.zc;
  const T gqz = p.z_active ? -(gx * p.qx + gy * p.qy) / (p.zc * p.zc) : T(0);
  const T* k = cam.k;
  gs0 = k[0] * gqx + k[3] * gqy + k[6] * gqz;
  gs1 = k[1] * gqx + k[4] * gqy + k[7] * gqz;
  gs2 = k[2] * gqx + k[5] * gqy + k[8] * gqz;
  const T gz = gqx * u + gqy * v + gqz;
  // torch's division backward: d(a / b)/db = -(a / b) / b, with a / b = raw. Exactly zero where
  // the depth clamp is active (or raw is NaN): there raw / denom may be Inf or NaN (denom = 0).
  gd = p.depth_active ? -gz * (p.raw / p.denom) * width : T(0);
}

// Row grain for parallel_for over rows of `width` pixels (~4k pixels per task).
inline int64_t row_grain(int64_t width) { return std::max<int64_t>(1, 4096 / std::max<int64_t>(1, width)); }

// Rows of a map of `height` rows that the taps of a point with row coordinate y can touch, widened
// by one row on each side (so that a y rounded differently by the caller is still covered): lo and hi
// are lowered / raised to include them; non-finite y touches nothing.
template <typename T>
inline void tap_row_span(T y, int64_t height, int64_t& lo, int64_t& hi) {
  if (!std::isfinite(y)) return;
  const T margin = static_cast<T>(kOutsideMargin);
  y = std::min(std::max(y, -margin), static_cast<T>(height) + margin);
  const int64_t y0 = static_cast<int64_t>(std::floor(y));
  lo = std::min(lo, std::max<int64_t>(0, y0 - 1));
  hi = std::max(hi, std::min<int64_t>(height - 1, y0 + 2));
}

// Row splits per batch element of deterministic_scatter, from the problem size alone: about
// kTargetChunks chunks in all (so a few threads share the work of a small batch), at least
// kMinRows source rows per chunk, and at most kScratchBudget elements of scratch planes.
inline int64_t scatter_splits(int64_t batch, int64_t rows, int64_t plane) {
  constexpr int64_t kTargetChunks = 8, kMinRows = 8, kScratchBudget = int64_t(1) << 26;
  int64_t splits = (kTargetChunks + batch - 1) / std::max<int64_t>(1, batch);
  splits = std::min<int64_t>(splits, std::max<int64_t>(1, rows / kMinRows));
  splits = std::min<int64_t>(splits, kScratchBudget / std::max<int64_t>(1, batch * plane) + 1);
  return std::max<int64_t>(1, splits);
}

// Deterministic scatter into out (batch, channels, map_rows, row_len), plane = channels * map_rows *
// row_len target elements per batch element.
//
// The work is `batch` x `rows` source rows; body(b, row_begin, row_end, target) must add the
// contributions of those rows of batch b into `target` (one batch plane, zeroed beforehand).
// Work is cut into chunks (b, s), s < splits, each accumulating sequentially into its own plane:
// out itself for s = 0, a scratch plane otherwise; the scratch planes are then added to out in
// the order s = 1, 2, ... So the result depends only on `splits`, a function of the problem size
// alone (scatter_splits; never of the thread count): the same bits on any thread count and any
// scheduling. Scratch memory is (splits - 1) * batch * plane elements, capped;
// bounds(b, row_begin, row_end, lo, hi) gives (conservatively) the map rows [lo, hi] that a chunk
// can touch, and only those rows of its scratch plane are zeroed and added (the rest of the
// scratch is never written, nor even paged in).
template <typename T, typename Body, typename Bounds>
void deterministic_scatter(T* out, int64_t batch, int64_t rows, int64_t channels, int64_t map_rows, int64_t row_len,
                           const Body& body, const Bounds& bounds) {
  const int64_t plane = channels * map_rows * row_len;
  if (batch == 0 || plane == 0) return;
  const int64_t splits = scatter_splits(batch, rows, plane);
  std::unique_ptr<T[]> scratch;
  if (splits > 1) scratch.reset(new T[static_cast<size_t>((splits - 1) * batch * plane)]);
  T* scratch_ptr = scratch.get();
  if (splits == 1) {  // one chunk per batch element, straight into out
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        T* target = out + b * plane;
        std::fill(target, target + plane, T(0));
        if (rows > 0) body(b, 0, rows, target);
      }
    });
    return;
  }
  std::vector<int64_t> span(static_cast<size_t>(2 * batch * splits), 0);  // [lo, hi] per chunk
  at::parallel_for(0, batch * splits, 1, [&](int64_t begin, int64_t end) {
    for (int64_t chunk = begin; chunk < end; ++chunk) {
      const int64_t b = chunk / splits;
      const int64_t s = chunk % splits;
      const int64_t r0 = rows * s / splits;
      const int64_t r1 = rows * (s + 1) / splits;
      if (s == 0) {
        T* target = out + b * plane;
        std::fill(target, target + plane, T(0));
        if (r1 > r0) body(b, r0, r1, target);
        continue;
      }
      int64_t lo = map_rows, hi = -1;
      if (r1 > r0) bounds(b, r0, r1, lo, hi);
      span[static_cast<size_t>(2 * chunk)] = lo;
      span[static_cast<size_t>(2 * chunk + 1)] = hi;
      T* target = scratch_ptr + ((s - 1) * batch + b) * plane;
      for (int64_t c = 0; lo <= hi && c < channels; ++c) {
        T* first = target + (c * map_rows + lo) * row_len;
        std::fill(first, first + (hi - lo + 1) * row_len, T(0));
      }
      // always run: the body may also compute owned outputs (e.g. the coords gradient) of these rows
      if (r1 > r0) body(b, r0, r1, target);
    }
  });
  if (splits > 1) {
    // map row by map row, the chunks s = 1, 2, ... in order: the same sums as adding whole planes
    at::parallel_for(0, batch * channels * map_rows, std::max<int64_t>(1, 16384 / std::max<int64_t>(1, row_len)),
                     [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / (channels * map_rows);
        const int64_t y = r % map_rows;
        T* dst = out + r * row_len;
        for (int64_t s = 1; s < splits; ++s) {
          const int64_t chunk = b * splits + s;
          if (y < span[static_cast<size_t>(2 * chunk)] || y > span[static_cast<size_t>(2 * chunk + 1)]) continue;
          const T* src = scratch_ptr + (s - 1) * batch * plane + r * row_len;
          for (int64_t i = 0; i < row_len; ++i) dst[i] += src[i];
        }
      }
    });
  }
}

}  // namespace warp
}  // namespace raft_msf
