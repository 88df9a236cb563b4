// Vectorised float32 passes of instance_norm_, one copy per ISA (cpu_capability.h); plain
// declarations only (see corr_lookup_isa.h for why). Contract: ../../instance_norm.cpp.
//
// Both passes read channels-last pixels (C contiguous floats each) and vectorise over the
// channels, so every lane does the same float operations in the same order whatever the vector
// width: the AVX2 and AVX-512 copies give the same bits (the sums of squares by fused
// multiply-add), the baseline copy (a multiply and an add) differs from them by rounding only.
#pragma once

#include <cstdint>

namespace raft_msf {
namespace isa {

#define RAFT_MSF_DECLARE_INSTANCE_NORM_ISA(NS)                                                          \
  namespace NS {                                                                                       \
  /* s1[c] = sum_p (x[p][c] - shift[c]),  s2[c] = sum_p (x[p][c] - shift[c])^2 over the pixels */        \
  /* p in [0, pixels) of x (channels-last rows of `channels` floats), summed in pixel order. */          \
  void instance_norm_sums(const float* x, const float* shift, int64_t channels, int64_t pixels, float* s1, \
                          float* s2);                                                                  \
  /* x[p][c] <- act(act(((x[p][c] - shift[c]) - offset[c]) * rstd[c]) + residual[p][c]) for p in */     \
  /* [0, pixels), with mean = shift + offset; act = ReLU when relu (else the identity); residual may */  \
  /* be null (no add, one act). */                                                                     \
  void instance_norm_apply(float* x, const float* residual, const float* shift, const float* offset,    \
                           const float* rstd, int64_t channels, int64_t pixels, bool relu);           \
  }

RAFT_MSF_DECLARE_INSTANCE_NORM_ISA(baseline)
RAFT_MSF_DECLARE_INSTANCE_NORM_ISA(avx2)
RAFT_MSF_DECLARE_INSTANCE_NORM_ISA(avx512)

#undef RAFT_MSF_DECLARE_INSTANCE_NORM_ISA

}  // namespace isa
}  // namespace raft_msf
