// Schemas of the all-pairs correlation pyramid and its backward (contracts: corr_ops.h).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("corr_pyramid(Tensor fmap1, Tensor fmap2, int num_levels, float scale) -> Tensor[]");
  m.def(
      "_corr_pyramid_backward(Tensor?[] grads, Tensor? fmap1, Tensor? fmap2, SymInt[] fmap1_size, "
      "SymInt[] fmap2_size, float scale) -> (Tensor, Tensor)");
}
