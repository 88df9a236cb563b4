// One ISA copy of the float32 corr_lookup kernels (corr_lookup_isa.h). CMake compiles this
// file once per capability with RAFT_MSF_ISA_NS set to its namespace and that ISA's flags.
//
// Per query and level, with the window's lattice rows R_j (j = 0..K, y) read along x:
//   H_j[a]  = (1 - fx) R_j[a] + fx R_j[a + 1]                (horizontal blend, a = 0..K-1)
//   out[a][b] = (1 - fy) H_b[a] + fy H_{b+1}[a]              (vertical blend, b = 0..K-1)
// and in the backward, with G[a][b] the output gradient of the window,
//   d/dx = sum_ab G[a][b] ((1 - fy) Dx_b[a] + fy Dx_{b+1}[a]),  Dx_j[a] = R_j[a + 1] - R_j[a]
//   d/dy = sum_ab G[a][b] (H_{b+1}[a] - H_b[a])
//   lattice gradient row j: (1 - fy) X_j + fy X_{j-1},  X_b[i] = (1 - fx) G[i][b] + fx G[i-1][b]
// (G zero outside [0, K)^2). Lattice points outside the map read as zero and receive no
// gradient (masked loads and stores at borders).
//
// Full-width stores wherever the values allow them: AVX2's masked store (vmaskmovps to memory)
// is microcoded on AMD Zen, many times a plain store (issue 29: on the AVX2-only AMD EPYC host
// it took half the lookup's time, benchmarks/README.md). Where K >= kLanes a row's K taps are blocks of kLanes starting at
// 0, kLanes, ... and the last block ends at K (it overlaps the one before and writes the same
// values again), so no store in the forward and no lattice store of an interior window in the
// backward is masked. A border window's loads are masked to the points inside the map, with
// each block's masks fixed before its rows are read.
#include <cstdint>
#include <cstring>
#include <new>

#include "ops/cpu/isa/corr_lookup_isa.h"
#include "ops/cpu/isa/tile_transpose.h"
#include "ops/cpu/isa/vec.h"

#ifndef RAFT_MSF_ISA_NS
#error "RAFT_MSF_ISA_NS must name the ISA namespace (set by CMakeLists.txt)"
#endif

namespace raft_msf {
namespace isa {
namespace RAFT_MSF_ISA_NS {
namespace {

constexpr int kLanes = Vec::kLanes;
// Queries ahead whose window rows are prefetched (their pyramid rows lie far apart).
constexpr int kPrefetchAhead = 4;

// The window of one centre in one level (corr_kernel_common.h's make_window, same rules:
// NaN/Inf and centres further than r + 2 outside the map are inactive).
struct Win {
  bool active;
  bool interior;  // the whole (K+1)^2 lattice is inside the map
  int64_t x0, y0;
  float fx, fy;
};

inline Win make_win(float x, float y, int64_t h, int64_t w, int64_t r, int64_t K1) {
  Win win{false, false, 0, 0, 0.f, 0.f};
  const float margin = static_cast<float>(r + 2);
  if (!(x >= -margin && x <= static_cast<float>(w) + margin && y >= -margin && y <= static_cast<float>(h) + margin))
    return win;
  const float xf = __builtin_floorf(x), yf = __builtin_floorf(y);
  win.active = true;
  win.fx = x - xf;
  win.fy = y - yf;
  win.x0 = static_cast<int64_t>(xf) - r;
  win.y0 = static_cast<int64_t>(yf) - r;
  win.interior = win.x0 >= 0 && win.y0 >= 0 && win.x0 + K1 <= w && win.y0 + K1 <= h;
  return win;
}

// The lattice of one window in its level: lattice point (i, j) is origin[j * stride + i]
// when i in [ilo, ihi) and j in [jlo, jhi) (inside the map), else zero. Only inside points
// are ever dereferenced (masked loads and stores), so origin may lie before the map row.
template <typename T>
struct Lattice {
  T* origin;
  int64_t stride;
  int64_t ilo, ihi, jlo, jhi;
};

template <typename T>
inline Lattice<T> lattice_of(T* row, int64_t h, int64_t w, const Win& win, int64_t K1) {
  Lattice<T> lat;
  lat.origin = row + (win.y0 * w + win.x0);
  lat.stride = w;
  lat.ilo = max64(0, -win.x0);
  lat.ihi = min64(K1, w - win.x0);
  lat.jlo = max64(0, -win.y0);
  lat.jhi = min64(K1, h - win.y0);
  return lat;
}

// Lanes k < n: lattice points (i0 + k, j).
template <bool kBorder>
inline Vec lattice_load(const Lattice<const float>& lat, int64_t j, int64_t i0, int n) {
  const float* p = lat.origin + j * lat.stride + i0;
  if (!kBorder) return Vec::load(p, n);
  if (j < lat.jlo || j >= lat.jhi) return Vec::zero();
  const int lo = static_cast<int>(max64(0, lat.ilo - i0)), hi = static_cast<int>(min64(n, lat.ihi - i0));
  return lo < hi ? Vec::load_range(p, lo, hi) : Vec::zero();
}

// Writes lanes k < n to the inside lattice points (i0 + k, j).
inline void lattice_store(const Lattice<float>& lat, int64_t j, int64_t i0, int n, Vec v) {
  float* p = lat.origin + j * lat.stride + i0;
  if (j < lat.jlo || j >= lat.jhi) return;
  const int lo = static_cast<int>(max64(0, lat.ilo - i0)), hi = static_cast<int>(min64(n, lat.ihi - i0));
  if (lo < hi) v.store_range(p, lo, hi);
}

inline void prefetch_window(const float* row, int64_t h, int64_t w, const Win& win, int64_t K1) {
  if (!win.active) return;
  const int64_t ilo = max64(0, -win.x0), ihi = min64(K1, w - win.x0);
  const int64_t jlo = max64(0, -win.y0), jhi = min64(K1, h - win.y0);
  if (ilo >= ihi) return;
  for (int64_t j = jlo; j < jhi; ++j) {
    const float* r = row + (win.y0 + j) * w + win.x0;
    __builtin_prefetch(r + ilo);
    __builtin_prefetch(r + ihi - 1);
  }
}

struct TileCtx {
  int64_t b, p0, nq;  // image, first pixel, queries in this tile
};

inline TileCtx tile_ctx(const LookupProblem& p, int64_t t) {
  const int64_t per_image = (p.hw1 + p.tile - 1) / p.tile;
  TileCtx c;
  c.b = t / per_image;
  c.p0 = (t - c.b * per_image) * p.tile;
  c.nq = min64(p.tile, p.hw1 - c.p0);
  return c;
}

inline void tile_windows(const LookupProblem& p, const TileCtx& c, int64_t l, Win* wins) {
  const LookupLevel& lv = p.levels[l];
  const float inv = 1.f / static_cast<float>(int64_t(1) << l);
  const float* cx = p.coords + (2 * c.b) * p.hw1 + c.p0;
  const float* cy = cx + p.hw1;
  const int64_t K1 = 2 * p.radius + 2;
  for (int64_t q = 0; q < c.nq; ++q) wins[q] = make_win(cx[q] * inv, cy[q] * inv, lv.h, lv.w, p.radius, K1);
}

// The per-query buffer of a tile: row q (stride lookup_query_stride) holds one query's K^2
// values of a level at positions pos = b * S + off + a (a, b < K; S = K in the forward, K + 2
// in the backward with off = 1: a zero lane before and after each of the backward's rows).
// chan[pos] is the output channel a * K + b of a position, -1 for the padding.
inline void channel_table(int64_t K, int64_t S, int64_t off, int64_t QS, int32_t* chan) {
  for (int64_t pos = 0; pos < QS; ++pos) {
    const int64_t b = pos / S, a = pos - b * S - off;
    chan[pos] = (b < K && a >= 0 && a < K) ? static_cast<int32_t>(a * K + b) : -1;
  }
}

// Scratch layout (lookup_scratch_floats): the per-query buffer (lookup_buffer_rows x QS), then
// the two channel tables (QS int32 each, stored in float slots).
struct Scratch {
  float* buf;
  int32_t* chan_fwd;
  int32_t* chan_bwd;
  int64_t QS;
};

inline Scratch carve(const LookupProblem& p, float* s) {
  const int64_t K = 2 * p.radius + 1;
  Scratch r;
  r.QS = lookup_query_stride(p.radius);
  r.buf = s;
  static_assert(sizeof(int32_t) == sizeof(float), "the channel tables reuse float slots of the scratch");
  r.chan_fwd = new (r.buf + lookup_buffer_rows(p) * r.QS) int32_t[r.QS];  // placement: the slots become int32
  r.chan_bwd = new (r.chan_fwd + r.QS) int32_t[r.QS];
  channel_table(K, K, 0, r.QS, r.chan_fwd);
  channel_table(K, K + 2, 1, r.QS, r.chan_bwd);
  return r;
}

// First tap of the block of kLanes taps that starts at a (a = 0, kLanes, ...; a < K): the last
// block is moved back to end at tap K - 1, overlapping the one before. 0 when K < kLanes.
inline int64_t block_start(int64_t a, int64_t K) { return min64(a, max64(0, K - kLanes)); }

inline int clamp_lanes(int64_t v, int n) { return static_cast<int>(min64(n, max64(0, v))); }

// out rows of one window: rows[b * S + a] = out[a][b] (a < K). Each block of taps reads its
// lattice rows at columns a0 and a0 + 1; at a border only the lanes inside the map, rows
// outside it read as zero.
template <bool kBorder>
inline void window_forward(const Lattice<const float>& lat, const Win& win, int64_t K, float* rows, int64_t S) {
  const Vec wx0 = Vec::set1(1.f - win.fx), wx1 = Vec::set1(win.fx);
  const Vec wy0 = Vec::set1(1.f - win.fy), wy1 = Vec::set1(win.fy);
  const int n = static_cast<int>(min64(kLanes, K));
  for (int64_t a = 0; a < K; a += kLanes) {
    const int64_t a0 = block_start(a, K);
    // lanes [lo0, hi0) of the load at column a0, [lo1, hi1) of the one at a0 + 1, are in the map
    const int lo0 = clamp_lanes(lat.ilo - a0, n), hi0 = clamp_lanes(lat.ihi - a0, n);
    const int lo1 = clamp_lanes(lat.ilo - a0 - 1, n), hi1 = clamp_lanes(lat.ihi - a0 - 1, n);
    const auto blend_row = [&](int64_t j) {  // H_j at taps a0 ..
      const float* p = lat.origin + j * lat.stride + a0;
      if (!kBorder) return fmadd(load_lanes(p + 1, n), wx1, load_lanes(p, n) * wx0);
      if (j < lat.jlo || j >= lat.jhi) return Vec::zero();
      const Vec r0 = lo0 < hi0 ? Vec::load_range(p, lo0, hi0) : Vec::zero();
      const Vec r1 = lo1 < hi1 ? Vec::load_range(p + 1, lo1, hi1) : Vec::zero();
      return fmadd(r1, wx1, r0 * wx0);
    };
    Vec h_prev = blend_row(0);
    for (int64_t j = 1; j <= K; ++j) {
      const Vec h_cur = blend_row(j);
      store_lanes(rows + (j - 1) * S + a0, n, fmadd(h_cur, wy1, h_prev * wy0));
      h_prev = h_cur;
    }
  }
}

// (d/dx, d/dy) of sum_ab G[a][b] out[a][b] for one window; G rows at grows[b * KP + 1 + a].
template <bool kBorder>
inline void window_coords_grad(const Lattice<const float>& lat, const Win& win, int64_t K, const float* grows,
                               int64_t KP, float& gx, float& gy) {
  const Vec wx0 = Vec::set1(1.f - win.fx), wx1 = Vec::set1(win.fx);
  const Vec wy0 = Vec::set1(1.f - win.fy), wy1 = Vec::set1(win.fy);
  Vec sx = Vec::zero(), sy = Vec::zero();
  for (int64_t a0 = 0; a0 < K; a0 += kLanes) {
    const int n = static_cast<int>(min64(kLanes, K - a0));
    Vec r0 = lattice_load<kBorder>(lat, 0, a0, n), r1 = lattice_load<kBorder>(lat, 0, a0 + 1, n);
    Vec d_prev = r1 - r0, h_prev = fmadd(r1, wx1, r0 * wx0);
    for (int64_t j = 1; j <= K; ++j) {
      r0 = lattice_load<kBorder>(lat, j, a0, n);
      r1 = lattice_load<kBorder>(lat, j, a0 + 1, n);
      const Vec d_cur = r1 - r0, h_cur = fmadd(r1, wx1, r0 * wx0);
      const Vec g = Vec::load(grows + (j - 1) * KP + 1 + a0, n);
      sx = fmadd(g, fmadd(d_cur, wy1, d_prev * wy0), sx);
      sy = fmadd(g, h_cur - h_prev, sy);
      d_prev = d_cur;
      h_prev = h_cur;
    }
  }
  gx = sx.sum();
  gy = sy.sum();
}

// Lattice gradient of one window, written to the inside points of lat. An interior window
// with K + 1 >= kLanes is written in full-width blocks (block_start over the K + 1 points).
template <bool kBorder>
inline void window_lattice_grad(const Win& win, int64_t K, const float* grows, int64_t KP, const Lattice<float>& lat) {
  const int64_t K1 = K + 1;
  const Vec wx0 = Vec::set1(1.f - win.fx), wx1 = Vec::set1(win.fx);
  const Vec wy0 = Vec::set1(1.f - win.fy), wy1 = Vec::set1(win.fy);
  const bool full = !kBorder && K1 >= kLanes;
  for (int64_t i = 0; i < K1; i += kLanes) {
    const int64_t i0 = full ? block_start(i, K1) : i;
    const int n = full ? kLanes : static_cast<int>(min64(kLanes, K1 - i0));
    Vec x_prev = Vec::zero();  // X_{j-1}
    for (int64_t j = 0; j <= K; ++j) {
      Vec x_cur = Vec::zero();
      if (j < K) {
        const float* g = grows + j * KP + i0;  // g[1 + k] = G[i0 + k][j], g[k] = G[i0 + k - 1][j]
        x_cur = fmadd(load_lanes(g, n), wx1, load_lanes(g + 1, n) * wx0);
      }
      const Vec v = fmadd(x_prev, wy1, x_cur * wy0);
      if (kBorder) {
        lattice_store(lat, j, i0, n, v);
      } else {
        store_lanes(lat.origin + j * lat.stride + i0, n, v);
      }
      x_prev = x_cur;
    }
  }
}

}  // namespace

void lookup_forward(const LookupProblem& p, int64_t tile_begin, int64_t tile_end, float* scratch) {
  const int64_t L = p.num_levels, K = 2 * p.radius + 1, K1 = K + 1, KK = K * K;
  const Scratch s = carve(p, scratch);
  Win wins[kLookupMaxTile];
  for (int64_t t = tile_begin; t < tile_end; ++t) {
    const TileCtx c = tile_ctx(p, t);
    const int64_t n0 = c.b * p.hw1 + c.p0;
    for (int64_t l = 0; l < L; ++l) {
      const LookupLevel& lv = p.levels[l];
      const int64_t hw = lv.h * lv.w;
      tile_windows(p, c, l, wins);
      for (int64_t q = 0; q < min64(kPrefetchAhead, c.nq); ++q)
        prefetch_window(lv.data + (n0 + q) * hw, lv.h, lv.w, wins[q], K1);
      for (int64_t q = 0; q < c.nq; ++q) {
        if (q + kPrefetchAhead < c.nq)
          prefetch_window(lv.data + (n0 + q + kPrefetchAhead) * hw, lv.h, lv.w, wins[q + kPrefetchAhead], K1);
        const Win& win = wins[q];
        float* rows = s.buf + q * s.QS;
        if (!win.active) {
          std::memset(rows, 0, sizeof(float) * KK);
          continue;
        }
        const auto lat = lattice_of(lv.data + (n0 + q) * hw, lv.h, lv.w, win, K1);
        if (win.interior) {
          window_forward<false>(lat, win, K, rows, K);
        } else {
          window_forward<true>(lat, win, K, rows, K);
        }
      }
      // All of the tile's rows are written before they are read back (no store-to-load stall).
      if (p.out_channels_last) {  // each query's KK channels of this level, contiguous: row position pos -> chan_fwd[pos]
        for (int64_t q = 0; q < c.nq; ++q) {
          const float* row = s.buf + q * s.QS;
          float* o = p.out + (n0 + q) * L * KK + l * KK;
          for (int64_t pos = 0; pos < KK; ++pos) o[s.chan_fwd[pos]] = row[pos];
        }
      } else {
        buffer_to_channels(s.buf, s.QS, KK, s.chan_fwd, c.nq, p.out + (c.b * L + l) * KK * p.hw1 + c.p0, p.hw1);
      }
    }
  }
}

void lookup_backward(const LookupProblem& p, int64_t tile_begin, int64_t tile_end, float* scratch) {
  const int64_t L = p.num_levels, K = 2 * p.radius + 1, K1 = K + 1, KK = K * K, KP = K + 2;
  const Scratch s = carve(p, scratch);
  Win wins[kLookupMaxTile];
  float gx[kLookupMaxTile], gy[kLookupMaxTile];
  for (int64_t t = tile_begin; t < tile_end; ++t) {
    const TileCtx c = tile_ctx(p, t);
    const int64_t n0 = c.b * p.hw1 + c.p0;
    for (int64_t q = 0; q < c.nq; ++q) gx[q] = gy[q] = 0.f;
    for (int64_t l = 0; l < L; ++l) {
      const LookupLevel& lv = p.levels[l];
      const int64_t hw = lv.h * lv.w;
      const float inv = 1.f / static_cast<float>(int64_t(1) << l);
      tile_windows(p, c, l, wins);
      channels_to_buffer(p.grad_out + (c.b * L + l) * KK * p.hw1 + c.p0, p.hw1, s.chan_bwd, K * KP, c.nq, s.buf, s.QS);
      for (int64_t q = 0; q < c.nq; ++q) {
        const int64_t n = n0 + q;
        float* grow = p.need_pyramid ? lv.grad + n * hw : nullptr;
        if (grow) std::memset(grow, 0, sizeof(float) * hw);
        const Win& win = wins[q];
        if (!win.active) continue;
        const float* rows = s.buf + q * s.QS;  // G[a][b] at rows[b * KP + 1 + a]
        if (p.need_coords) {
          if (q + 1 < c.nq) prefetch_window(lv.data + (n + 1) * hw, lv.h, lv.w, wins[q + 1], K1);
          const auto lat = lattice_of(lv.data + n * hw, lv.h, lv.w, win, K1);
          float dx, dy;
          if (win.interior) {
            window_coords_grad<false>(lat, win, K, rows, KP, dx, dy);
          } else {
            window_coords_grad<true>(lat, win, K, rows, KP, dx, dy);
          }
          gx[q] += dx * inv;
          gy[q] += dy * inv;
        }
        if (grow) {
          const auto lat = lattice_of(grow, lv.h, lv.w, win, K1);
          if (win.interior) {
            window_lattice_grad<false>(win, K, rows, KP, lat);
          } else {
            window_lattice_grad<true>(win, K, rows, KP, lat);
          }
        }
      }
    }
    if (p.need_coords) {
      float* ox = p.grad_coords + (2 * c.b) * p.hw1 + c.p0;
      for (int64_t q = 0; q < c.nq; ++q) {
        ox[q] = gx[q];
        ox[q + p.hw1] = gy[q];
      }
    }
  }
}

}  // namespace RAFT_MSF_ISA_NS
}  // namespace isa
}  // namespace raft_msf
