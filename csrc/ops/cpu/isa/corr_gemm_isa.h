// Vectorised float32 GEMM of the correlation volume's level 0, one copy per ISA (cpu_capability.h);
// plain structs and declarations only (see corr_lookup_isa.h for why).
//
//   c[p][q] = scale * sum_{k < depth} a[k][p] b[k][q]
//
// with a = fmap1 (C x HW1) and b = fmap2 (C x HW2) of one image, contiguous or channels-last
// (read through strides while packing), and c the (HW1 x HW2) volume, row-major.
//
// Why not the BLAS: PyTorch's x86 wheels call MKL for float32 GEMMs, and MKL runs its AVX2 code
// on AMD CPUs: on the AVX-512 AMD EPYC (Zen 5) this GEMM ran at about 230 GFLOP/s in MKL against
// 513-560 for oneDNN's 3x3 convolution and 480-490 here (benchmarks/README.md, issue 29).
//
// Layout (GotoBLAS style): a is packed into panels of kMr columns p (panel[k][i] = a[k][p0 + i]),
// b into panels of kNr columns q, both zero-padded at the tail, so the micro-kernel reads two
// contiguous runs. The micro-kernel holds a kMr x kNr tile of c in registers and runs k = 0,
// 1, ..., depth - 1 in that order for every element (one fused multiply-add per step, or a
// multiply and an add in the baseline copy), then scales: the bits of each element depend on
// the ISA only, never on the blocking, the row split or the thread count.
#pragma once

#include <cstdint>

namespace raft_msf {
namespace isa {

struct CorrGemmProblem {
  const float* a;  // a[k][p] at a[k * a_depth_stride + p * a_col_stride]
  const float* b;  // b[k][q] at b[k * b_depth_stride + q * b_col_stride]
  int64_t m, n, depth;
  // Element strides: (m, 1) / (n, 1) for contiguous (C, H, W) maps, (1, depth) for channels-last.
  int64_t a_depth_stride, a_col_stride, b_depth_stride, b_col_stride;
  float scale;
  float* c;        // (m, n) row-major
};

// The tile of one ISA copy: rows (p) and columns (q) of c a micro-kernel computes.
struct CorrGemmTile {
  int64_t mr, nr;
};

#define RAFT_MSF_DECLARE_CORR_GEMM_ISA(NS)                                                                   \
  namespace NS {                                                                                          \
  CorrGemmTile corr_gemm_tile();                                                                          \
  /* Panels [begin, end) of a (tile.mr columns each) into packed + panel * depth * tile.mr. */            \
  void corr_gemm_pack_a(const CorrGemmProblem& p, int64_t begin, int64_t end, float* packed);             \
  /* Panels [begin, end) of b (tile.nr columns each) into packed + panel * depth * tile.nr. */            \
  void corr_gemm_pack_b(const CorrGemmProblem& p, int64_t begin, int64_t end, float* packed);             \
  /* Rows of c of the a-panels [begin, end), every column, from the packed panels. */                      \
  void corr_gemm_rows(const CorrGemmProblem& p, const float* packed_a, const float* packed_b, int64_t begin, \
                      int64_t end);                                                                       \
  }

RAFT_MSF_DECLARE_CORR_GEMM_ISA(baseline)
RAFT_MSF_DECLARE_CORR_GEMM_ISA(avx2)
RAFT_MSF_DECLARE_CORR_GEMM_ISA(avx512)

#undef RAFT_MSF_DECLARE_CORR_GEMM_ISA

}  // namespace isa
}  // namespace raft_msf
