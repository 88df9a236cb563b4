// One ISA copy of the float32 corr1d_lookup forward (corr1d_lookup_isa.h). CMake compiles this
// file once per capability with RAFT_MSF_ISA_NS set to its namespace and that ISA's flags.
//
// Per query and level, with the window's lattice v[i] = row[x0 + i] (i = 0..K, zero outside
// the row): out[a] = (1 - fx) v[a] + fx v[a + 1], as vectors along a (masked loads at borders:
// points outside the row are never read). Where K >= kLanes the taps are blocks of kLanes whose
// last one ends at tap K - 1 (overlapping the one before, same values written twice), so every
// load of an interior window and every store is full-width: AVX2's masked store is microcoded
// on AMD Zen (corr_lookup_isa.cpp).
#include <cstdint>
#include <cstring>
#include <new>

#include "ops/cpu/isa/corr1d_lookup_isa.h"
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

// Lanes k < n of the lattice points i0 + k (each in [lo, hi) read from p[i0 + k], else 0).
inline Vec lattice_load(const float* p, int64_t i0, int n, int64_t lo, int64_t hi, bool interior) {
  if (interior) return n == kLanes ? Vec::loadu(p + i0) : Vec::load(p + i0, n);
  const int a = static_cast<int>(max64(0, lo - i0)), b = static_cast<int>(min64(n, hi - i0));
  return a < b ? Vec::load_range(p + i0, a, b) : Vec::zero();
}

// The K outputs of one query's window at x (this level's pixels) in a row of width w.
inline void window_forward(const float* row, int64_t w, float x, int64_t r, float* dst) {
  const int64_t K = 2 * r + 1, K1 = K + 1;
  const float margin = static_cast<float>(r + 2);
  if (!(x >= -margin && x <= static_cast<float>(w) + margin)) {  // also NaN: corr1d::make_window's rule
    std::memset(dst, 0, sizeof(float) * K);
    return;
  }
  const float xf = __builtin_floorf(x);
  const int64_t x0 = static_cast<int64_t>(xf) - r;
  const Vec w1 = Vec::set1(x - xf), w0 = Vec::set1(1.f - (x - xf));
  const int64_t lo = max64(0, -x0), hi = min64(K1, w - x0);  // lattice points inside the row
  const bool interior = x0 >= 0 && x0 + K1 <= w;
  const float* p = row + x0;  // only points in [lo, hi) are dereferenced
  const int n = static_cast<int>(min64(kLanes, K));
  for (int64_t a = 0; a < K; a += kLanes) {
    const int64_t a0 = min64(a, max64(0, K - kLanes));  // the last block ends at tap K - 1
    const Vec v0 = lattice_load(p, a0, n, lo, hi, interior), v1 = lattice_load(p, a0 + 1, n, lo, hi, interior);
    const Vec out = fmadd(v1, w1, v0 * w0);
    if (n == kLanes) {
      out.storeu(dst + a0);
    } else {
      out.store(dst + a0, n);
    }
  }
}

// Queries ahead whose windows are prefetched (the rows are far apart in the coarse levels'
// tiles and in the fine level's pages).
constexpr int64_t kPrefetchAhead = 8;

inline void prefetch_window(const float* row, int64_t w, float x, int64_t r) {
  const float margin = static_cast<float>(r + 2);
  if (!(x >= -margin && x <= static_cast<float>(w) + margin)) return;
  const int64_t x0 = static_cast<int64_t>(__builtin_floorf(x)) - r;
  const int64_t lo = max64(0, x0), hi = min64(w, x0 + 2 * r + 2);
  if (lo >= hi) return;
  __builtin_prefetch(row + lo);
  __builtin_prefetch(row + hi - 1);
}

}  // namespace

void lookup1d_forward(const Lookup1DProblem& p, int64_t tile_begin, int64_t tile_end, float* scratch) {
  const int64_t L = p.num_levels, K = 2 * p.radius + 1, QS = lookup1d_query_stride(p.radius);
  float* buf = scratch;
  int32_t* chan = new (buf + lookup1d_buffer_rows(p) * QS) int32_t[QS];  // placement: the slots become int32
  for (int64_t pos = 0; pos < QS; ++pos) chan[pos] = pos < K ? static_cast<int32_t>(pos) : -1;
  const int64_t per_image = (p.hw1 + p.tile - 1) / p.tile;
  for (int64_t t = tile_begin; t < tile_end; ++t) {
    const int64_t b = t / per_image, p0 = (t - b * per_image) * p.tile, nq = min64(p.tile, p.hw1 - p0);
    const int64_t n0 = b * p.hw1 + p0;
    const float* cx = p.coords + b * p.cc * p.hw1 + p0;
    for (int64_t l = 0; l < L; ++l) {
      const int64_t w = p.ws[l];
      const float inv = 1.f / static_cast<float>(int64_t(1) << l);
      const float* rows = p.levels[l] + n0 * w;
      for (int64_t q = 0; q < nq; ++q) {
        if (q + kPrefetchAhead < nq) prefetch_window(rows + (q + kPrefetchAhead) * w, w, cx[q + kPrefetchAhead] * inv, p.radius);
        window_forward(rows + q * w, w, cx[q] * inv, p.radius, buf + q * QS);
      }
      // All of the tile's rows are written before they are read back (no store-to-load stall).
      buffer_to_channels(buf, QS, K, chan, nq, p.out + (b * L + l) * K * p.hw1 + p0, p.hw1);
    }
  }
}

}  // namespace RAFT_MSF_ISA_NS
}  // namespace isa
}  // namespace raft_msf
