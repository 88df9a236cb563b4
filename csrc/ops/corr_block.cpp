// Schema of CorrBlock's deferred (one-pass) feature backward (contracts: corr_ops.h).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def(
      "_corr_block_backward(Tensor[] grads, Tensor[] coords, Tensor fmap1, Tensor fmap2, int num_levels, "
      "int radius, float scale, bool need_fmap1, bool need_fmap2) -> (Tensor, Tensor)");
}
