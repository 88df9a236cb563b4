// Vectorised float32 passes of gru_gates_ and gru_update_, one copy per ISA (cpu_capability.h);
// plain declarations only (see corr_lookup_isa.h for why). Contract: ../../gru_gates.cpp.
//
// Rows are pixels whose channels are contiguous; each function vectorises over the channels of
// a row, so every element gets the same operations whatever the vector width.
#pragma once

#include <cstdint>

namespace raft_msf {
namespace isa {

#define RAFT_MSF_DECLARE_GRU_ISA(NS)                                                                   \
  namespace NS {                                                                                      \
  /* per pixel p < pixels: zr[p][0, 2 hidden) = sigmoid(zr[p][...]); x[p][c] *= zr[p][hidden + c] for */ \
  /* c < hidden. zr rows are 2 hidden floats apart, x rows x_stride floats. */                        \
  void gru_gates_rows(float* zr, float* x, int64_t x_stride, int64_t hidden, int64_t pixels);          \
  /* per pixel: q[p][c] = h[p][c] + z[p][c] * (tanh(q[p][c]) - h[p][c]), c < hidden; q rows hidden */  \
  /* floats apart, h rows h_stride, z rows z_stride. */                                                \
  void gru_update_rows(float* q, const float* h, int64_t h_stride, const float* z, int64_t z_stride,    \
                       int64_t hidden, int64_t pixels);                                                \
  }

RAFT_MSF_DECLARE_GRU_ISA(baseline)
RAFT_MSF_DECLARE_GRU_ISA(avx2)
RAFT_MSF_DECLARE_GRU_ISA(avx512)

#undef RAFT_MSF_DECLARE_GRU_ISA

}  // namespace isa
}  // namespace raft_msf
