// Schemas of the pyramid lookup, its backward and the fused CorrBlock lookup (contracts: corr_ops.h).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("corr_lookup(Tensor[] pyramid, Tensor coords, int radius, bool channels_last=False) -> Tensor");
  m.def(
      "_corr_lookup_backward(Tensor grad, Tensor[] pyramid, Tensor coords, int radius, bool need_pyramid, "
      "bool need_coords) -> (Tensor[], Tensor)");
  m.def("_corr_lookup_fused(Tensor[] pyramid, Tensor fmap1_cl, Tensor[] fmap2_cl, Tensor coords, int radius) -> Tensor");
  m.def(
      "_corr_lookup_fused_backward(Tensor grad, Tensor fmap1_cl, Tensor[] fmap2_cl, Tensor coords, int radius, "
      "bool need_fmap1, bool need_fmap2, bool need_coords) -> (Tensor, Tensor[], Tensor)");
}
