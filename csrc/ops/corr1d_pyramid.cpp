// Schemas of the 1-D (stereo) correlation pyramid, its backward and CorrBlock1D's deferred
// backward (contracts: corr1d_ops.h).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("corr1d_pyramid(Tensor fmap1, Tensor fmap2, int num_levels, float scale) -> Tensor[]");
  m.def(
      "_corr1d_pyramid_backward(Tensor?[] grads, Tensor? fmap1, Tensor? fmap2, SymInt[] fmap1_size, "
      "SymInt[] fmap2_size, float scale) -> (Tensor, Tensor)");
  m.def(
      "_corr1d_block_backward(Tensor[] grads, Tensor[] coords, Tensor fmap1, Tensor fmap2, int num_levels, "
      "int radius, float scale, bool need_fmap1, bool need_fmap2) -> (Tensor, Tensor)");
}
