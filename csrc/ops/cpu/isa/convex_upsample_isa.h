// Vectorised float32 convex_upsample forward, one copy per ISA (cpu_capability.h); plain
// structs and declarations only (see corr_lookup_isa.h for why).
//
// Work unit: one row y of one image's low-resolution grid. Per pixel, the 9 * f^2 logits are
// read as one contiguous run: straight from a channels-last mask, or, for a contiguous (NCHW)
// mask, from a per-thread buffer into which chunks of the row's pixels are transposed in
// registers (tile_transpose.h). For each block of sub-pixels (vector lanes) the 9 neighbours'
// logits are max-subtracted, exponentiated (vec.h's vexp), summed, and the C channels' 3x3
// neighbour values mixed with them and divided by the sum; the pixel's C x f x f block is then
// written as f runs of f floats per channel into the output rows f*y .. f*y+f-1. Every output
// depends only on its own pixel's inputs, so the result does not depend on the row split or
// the thread count, nor on the mask's layout.
#pragma once

#include <cstdint>

namespace raft_msf {
namespace isa {

struct UpsampleProblem {
  const float* x;       // (B, C, h, w) contiguous
  const float* mask;    // (B, 9 f^2, h, w) logits, channels-last or contiguous (mask_channels_last)
  bool mask_channels_last;
  const int32_t* chan;  // contiguous mask only: 0, 1, ..., 9 f^2 - 1 (tile_transpose.h's channel table)
  int64_t batch, channels, h, w, factor;
  bool replicate;       // neighbours outside the map: the nearest border value (else zero)
  float* out;           // (B, C, f * h, f * w) contiguous
};

// Pixels per transposed chunk of a contiguous mask's row (a multiple of the widest vector).
constexpr int64_t kUpsampleChunk = 64;

// Floats per pixel row of the transposed-logits buffer: 9 f^2 rounded up to whole 16-float blocks.
int64_t convex_upsample_logit_stride(const UpsampleProblem& p);

// Floats of per-thread scratch the entry point needs (the caller allocates it).
int64_t convex_upsample_scratch_floats(const UpsampleProblem& p);

#define RAFT_MSF_DECLARE_UPSAMPLE_ISA(NS)                                                                     \
  namespace NS {                                                                                            \
  void convex_upsample_forward(const UpsampleProblem& p, int64_t row_begin, int64_t row_end, float* scratch); \
  }

RAFT_MSF_DECLARE_UPSAMPLE_ISA(baseline)
RAFT_MSF_DECLARE_UPSAMPLE_ISA(avx2)
RAFT_MSF_DECLARE_UPSAMPLE_ISA(avx512)

#undef RAFT_MSF_DECLARE_UPSAMPLE_ISA

}  // namespace isa
}  // namespace raft_msf
