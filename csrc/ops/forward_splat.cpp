// Schemas of forward_splat and its backward.
//
// forward_splat(flow, values?) -> out
//   Args:
//     flow (B, 2, H, W): displacement in pixels, x first (float32 / float64).
//     values (B, C, H, W) of flow's dtype, or None for ones (C = 1, the occlusion use).
//   Returns:
//     out (B, C, H, W): every source pixel p adds values[:, p] to the up-to-4 pixels around
//       p + flow[p] with bilinear weights; targets outside the map and non-finite flow vectors are
//       dropped. The scatter is reduced deterministically (the same bits on any thread
//       count).
//
// _forward_splat_backward(grad_out, flow, values?, flow_grad, values_grad) -> (grad_flow, grad_values)
//   grad_out (B, C, H, W); values is needed only for flow_grad (None = ones). Both gradients are gathers owned per source pixel (deterministic):
//   grad_values[c, p] = sum_k w_k grad_out[c, tap_k] (B, C, H, W) when values_grad, and
//   grad_flow[p] = sum_c values[c, p] sum_k dw_k/d(x, y) grad_out[c, tap_k] (B, 2, H, W) when
//   flow_grad; the others are empty (0,) tensors.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("forward_splat(Tensor flow, Tensor? values=None) -> Tensor");
  m.def(
      "_forward_splat_backward(Tensor grad_out, Tensor flow, Tensor? values, bool flow_grad, bool values_grad) "
      "-> (Tensor, Tensor)");
}
