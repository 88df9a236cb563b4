// Vectorised float32 convex_upsample forward and backward, one copy per ISA (cpu_capability.h);
// plain structs and declarations only (see corr_lookup_isa.h for why).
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

// The backward's per-pixel pass (the x gradient is then gathered per pixel of x by the caller).
// Per pixel and sub-pixel block (lanes), from the same softmax w_k as the forward:
//   dw_k = sum_c g_c v_ck,  grad_mask_k = w_k (dw_k - sum_j w_j dw_j),  gpatch_ck = sum_s g_c[s] w_k[s]
// with g_c the pixel's f x f block of the upstream gradient. Each pixel's sums run in a fixed
// order (lanes, then the vector's horizontal sum), so the result does not depend on the row
// split or the thread count; it does depend on the ISA (the lane count).
struct UpsampleBackwardProblem {
  UpsampleProblem fwd;  // x, mask, layout, sizes (fwd.out unused)
  const float* grad;    // (B, C, f * h, f * w) contiguous: dL/dout
  float* grad_mask;     // (B, 9 f^2, h, w) contiguous: dL/dmask
  float* gpatch;        // (B, h, w, C, 9): dL/d(neighbour value) per pixel, channel and neighbour
};

// Pixels per transposed chunk of a contiguous mask's row (a multiple of the widest vector).
constexpr int64_t kUpsampleChunk = 64;

// Most logits per pixel (9 f^2) that go through a chunk buffer of kUpsampleChunk pixel rows
// (factor 21; the buffer then stays within 1 MiB): the forward's logits of a contiguous mask
// and the backward's logit gradients. Beyond it the forward reads a channels-last copy of the
// mask and the backward writes each pixel's gradients straight to the (strided) output.
constexpr int64_t kMaxTransposedLogits = 4096;

// Floats per pixel row of the transposed-logits buffer: 9 f^2 rounded up to whole 16-float blocks.
int64_t convex_upsample_logit_stride(const UpsampleProblem& p);

// Floats of per-thread scratch the entry points need (the caller allocates it).
int64_t convex_upsample_scratch_floats(const UpsampleProblem& p);
int64_t convex_upsample_backward_scratch_floats(const UpsampleProblem& p);

#define RAFT_MSF_DECLARE_UPSAMPLE_ISA(NS)                                                                     \
  namespace NS {                                                                                            \
  void convex_upsample_forward(const UpsampleProblem& p, int64_t row_begin, int64_t row_end, float* scratch); \
  void convex_upsample_backward_pixels(const UpsampleBackwardProblem& p, int64_t row_begin, int64_t row_end,   \
                                       float* scratch);                                                    \
  }

RAFT_MSF_DECLARE_UPSAMPLE_ISA(baseline)
RAFT_MSF_DECLARE_UPSAMPLE_ISA(avx2)
RAFT_MSF_DECLARE_UPSAMPLE_ISA(avx512)

#undef RAFT_MSF_DECLARE_UPSAMPLE_ISA

}  // namespace isa
}  // namespace raft_msf
