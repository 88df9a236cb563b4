// One ISA copy of the float32 correlation GEMM (corr_gemm_isa.h). CMake compiles this file once
// per capability with RAFT_MSF_ISA_NS set to its namespace and that ISA's flags.
#include <algorithm>
#include <cstdint>
#include <cstring>

#include "ops/cpu/isa/corr_gemm_isa.h"
#include "ops/cpu/isa/vec.h"

#ifndef RAFT_MSF_ISA_NS
#error "RAFT_MSF_ISA_NS must name the ISA namespace (set by CMakeLists.txt)"
#endif

namespace raft_msf {
namespace isa {
namespace RAFT_MSF_ISA_NS {
namespace {

constexpr int kLanes = Vec::kLanes;
// Two vectors of columns per tile; rows so that the accumulators, the two b vectors and the
// broadcast a value fit the register file (AVX-512: 16 + 3 of 32; AVX2 and SSE2: 12 or 8 + 3 of 16).
constexpr int kNv = 2;
constexpr int kNr = kNv * kLanes;
constexpr int kMr = kLanes == 16 ? 8 : (kLanes == 8 ? 6 : 4);
// Packed a of the panels one pass over b reuses, kept within about 128 KiB (an L2's share).
constexpr int64_t kGroupBytes = 128 * 1024;

// acc[i][j] = sum_k pa[k][i] pb[k][j * kLanes ...], k in order.
inline void micro_kernel(const float* pa, const float* pb, int64_t depth, Vec (&acc)[kMr][kNv]) {
  for (int i = 0; i < kMr; ++i)
    for (int j = 0; j < kNv; ++j) acc[i][j] = Vec::zero();
  for (int64_t k = 0; k < depth; ++k) {
    Vec bv[kNv];
    for (int j = 0; j < kNv; ++j) bv[j] = Vec::loadu(pb + k * kNr + j * kLanes);
    for (int i = 0; i < kMr; ++i) {
      const Vec av = Vec::set1(pa[k * kMr + i]);
      for (int j = 0; j < kNv; ++j) acc[i][j] = fmadd(av, bv[j], acc[i][j]);
    }
  }
}

// Rows [p0, p0 + rows) and columns [q0, q0 + cols) of c from the tile, times scale.
inline void store_tile(const CorrGemmProblem& p, const Vec (&acc)[kMr][kNv], int64_t p0, int rows, int64_t q0,
                       int cols) {
  const Vec s = Vec::set1(p.scale);
  for (int i = 0; i < rows; ++i) {
    float* dst = p.c + (p0 + i) * p.n + q0;
    for (int j = 0; j < kNv; ++j) {
      const int left = cols - j * kLanes;
      if (left <= 0) break;
      const Vec v = acc[i][j] * s;
      if (left >= kLanes)
        v.storeu(dst + j * kLanes);
      else
        v.store(dst + j * kLanes, left);
    }
  }
}

// Columns [col0, col0 + width) of src (element (k, j) at k * depth_stride + j * col_stride) into
// panel[k][0..width), zeros after width up to panel_width.
void pack_panel(const float* src, int64_t depth_stride, int64_t col_stride, int64_t depth, int64_t col0,
                int64_t width, int panel_width, float* panel) {
  if (col_stride == 1) {  // rows of columns: contiguous runs
    for (int64_t k = 0; k < depth; ++k) {
      float* dst = panel + k * panel_width;
      std::memcpy(dst, src + k * depth_stride + col0, static_cast<size_t>(width) * sizeof(float));
      for (int64_t i = width; i < panel_width; ++i) dst[i] = 0.f;
    }
    return;
  }
  for (int64_t i = 0; i < panel_width; ++i) {  // channels-last: each column's depth run is contiguous
    if (i >= width) {
      for (int64_t k = 0; k < depth; ++k) panel[k * panel_width + i] = 0.f;
      continue;
    }
    const float* column = src + (col0 + i) * col_stride;
    for (int64_t k = 0; k < depth; ++k) panel[k * panel_width + i] = column[k * depth_stride];
  }
}

}  // namespace

CorrGemmTile corr_gemm_tile() { return {kMr, kNr}; }

void corr_gemm_pack_a(const CorrGemmProblem& p, int64_t begin, int64_t end, float* packed) {
  for (int64_t panel = begin; panel < end; ++panel) {
    const int64_t p0 = panel * kMr;
    pack_panel(p.a, p.a_depth_stride, p.a_col_stride, p.depth, p0, std::min<int64_t>(kMr, p.m - p0), kMr,
               packed + panel * p.depth * kMr);
  }
}

void corr_gemm_pack_b(const CorrGemmProblem& p, int64_t begin, int64_t end, float* packed) {
  for (int64_t panel = begin; panel < end; ++panel) {
    const int64_t q0 = panel * kNr;
    pack_panel(p.b, p.b_depth_stride, p.b_col_stride, p.depth, q0, std::min<int64_t>(kNr, p.n - q0), kNr,
               packed + panel * p.depth * kNr);
  }
}

void corr_gemm_rows(const CorrGemmProblem& p, const float* packed_a, const float* packed_b, int64_t begin,
                    int64_t end) {
  const int64_t n_panels = (p.n + kNr - 1) / kNr;
  const int64_t group = std::max<int64_t>(1, kGroupBytes / std::max<int64_t>(1, p.depth * kMr * 4));
  Vec acc[kMr][kNv];
  for (int64_t g0 = begin; g0 < end; g0 += group) {
    const int64_t g1 = std::min(end, g0 + group);
    for (int64_t qp = 0; qp < n_panels; ++qp) {
      const float* pb = packed_b + qp * p.depth * kNr;
      const int64_t q0 = qp * kNr;
      const int cols = static_cast<int>(std::min<int64_t>(kNr, p.n - q0));
      for (int64_t mp = g0; mp < g1; ++mp) {
        micro_kernel(packed_a + mp * p.depth * kMr, pb, p.depth, acc);
        const int64_t p0 = mp * kMr;
        store_tile(p, acc, p0, static_cast<int>(std::min<int64_t>(kMr, p.m - p0)), q0, cols);
      }
    }
  }
}

}  // namespace RAFT_MSF_ISA_NS
}  // namespace isa
}  // namespace raft_msf
