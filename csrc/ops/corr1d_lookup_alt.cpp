// Schemas of the 1-D (stereo) on-the-fly lookup and its backward (contracts: corr1d_ops.h).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("corr1d_lookup_alt(Tensor fmap1, Tensor fmap2, Tensor coords, int num_levels, int radius, float scale) -> Tensor");
  m.def(
      "_corr1d_lookup_alt_backward(Tensor grad, Tensor fmap1, Tensor fmap2, Tensor coords, int num_levels, "
      "int radius, float scale, bool need_fmap1, bool need_fmap2, bool need_coords) -> (Tensor, Tensor, Tensor)");
}
