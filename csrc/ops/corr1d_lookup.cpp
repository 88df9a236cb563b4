// Schemas of the 1-D (stereo) pyramid lookup and its backward (contracts: corr1d_ops.h).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("corr1d_lookup(Tensor[] pyramid, Tensor coords, int radius) -> Tensor");
  m.def(
      "_corr1d_lookup_backward(Tensor grad, Tensor[] pyramid, Tensor coords, int radius, bool need_pyramid, "
      "bool need_coords) -> (Tensor[], Tensor)");
}
