// Operand checks of the fused CorrBlock lookup (_corr_lookup_fused and its backward), shared by
// corr_lookup_kernel.cpp (forward) and corr_lookup_alt_kernel.cpp (backward): the backward
// reads fmap1_cl row n for every query n < B*H1*W1 and fmap2_cl[l] at every window cell, so
// both ops check every operand they (or their autograd) read. Messages follow checks.h.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include "checks.h"

namespace raft_msf {
namespace corr {

// coords (B, 2, H1, W1), fmap1_cl (B, H1*W1, C), fmap2_cl: 1..16 tensors (B, h_l, w_l, C) with
// h_l, w_l >= 1; one floating dtype; CPU; radius in [0, 64]. With `pyramid`, fmap2_cl[l] must
// also have the target dims of pyramid[l].
inline void check_fused_operands(const at::Tensor& fmap1_cl, at::TensorList fmap2_cl, const at::Tensor& coords,
                                 int64_t radius, const at::TensorList* pyramid = nullptr) {
  RAFT_MSF_CHECK_DIM(coords, 4, "coords", "(B, 2, H1, W1)");
  RAFT_MSF_CHECK_SIZE(coords, 1, 2, "coords", "size(1) (x, y)");
  RAFT_MSF_CHECK_FLOATING(coords, "coords");
  RAFT_MSF_CHECK_CPU(coords, "coords");
  TORCH_CHECK(radius >= 0, "radius must be >= 0, got ", radius);
  TORCH_CHECK(radius <= 64, "radius must be <= 64, got ", radius);
  RAFT_MSF_CHECK_DIM(fmap1_cl, 3, "fmap1_cl", "(B, H1*W1, C)");
  TORCH_CHECK(fmap1_cl.size(0) == coords.size(0) && fmap1_cl.size(1) == coords.size(2) * coords.size(3),
              "fmap1_cl must have shape (B, H1*W1, C) with B, H1, W1 of coords ", shape_str(coords), ", got ",
              shape_str(fmap1_cl));
  RAFT_MSF_CHECK_SAME_DTYPE(fmap1_cl, coords, "fmap1_cl", "coords");
  RAFT_MSF_CHECK_CPU(fmap1_cl, "fmap1_cl");
  TORCH_CHECK(!fmap2_cl.empty(), "fmap2_cl must hold at least one level, got an empty list");
  TORCH_CHECK(fmap2_cl.size() <= 16, "fmap2_cl must hold at most 16 levels, got ", fmap2_cl.size());
  if (pyramid != nullptr)
    TORCH_CHECK(fmap2_cl.size() == pyramid->size(), "fmap2_cl must hold one tensor per pyramid level (",
                pyramid->size(), "), got ", fmap2_cl.size());
  for (size_t l = 0; l < fmap2_cl.size(); ++l) {
    const at::Tensor& t = fmap2_cl[l];
    TORCH_CHECK(t.dim() == 4 && t.size(0) == fmap1_cl.size(0) && t.size(3) == fmap1_cl.size(2) && t.size(1) >= 1 &&
                    t.size(2) >= 1,
                "fmap2_cl[", l, "] must be a 4-D (B, h_l, w_l, C) tensor with B = ", fmap1_cl.size(0), ", C = ",
                fmap1_cl.size(2), " and h_l, w_l >= 1, got shape ", shape_str(t));
    if (pyramid != nullptr)
      TORCH_CHECK(t.size(1) == (*pyramid)[l].size(1) && t.size(2) == (*pyramid)[l].size(2), "fmap2_cl[", l,
                  "] must have the target dims (h_l, w_l) = (", (*pyramid)[l].size(1), ", ", (*pyramid)[l].size(2),
                  ") of pyramid[", l, "], got shape ", shape_str(t));
    TORCH_CHECK(t.scalar_type() == coords.scalar_type(), "fmap2_cl[", l, "] and coords must have the same dtype, got ",
                t.scalar_type(), " and ", coords.scalar_type());
    TORCH_CHECK(t.device().is_cpu(), "fmap2_cl[", l, "] must be a CPU tensor, got device ", t.device());
  }
}

}  // namespace corr
}  // namespace raft_msf
