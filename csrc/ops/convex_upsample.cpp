// Schema of convex_upsample (RAFT's convex upsampling, fused).
//
// convex_upsample(x, mask, factor=8, replicate=False) -> out
//   Args:
//     x    (B, C, h, w):          low-resolution map, float32 or float64.
//     mask (B, 9 * f * f, h, w):  logits, same dtype; channel k * f^2 + i * f + j weighs
//                                 neighbour k = (ky, kx) (row-major 3x3, offsets ky - 1, kx - 1)
//                                 for sub-pixel (i, j). Any layout; channels-last is read as is,
//                                 others are made channels-last first.
//     factor f >= 1; replicate: neighbours outside the map take the nearest border value
//     (else zero).
//   Returns:
//     out (B, C, f * h, f * w), contiguous:
//       out[b, c, f y + i, f x + j] = sum_k softmax_k(mask[b, k f^2 + i f + j, y, x]) x[b, c, y + ky - 1, x + kx - 1]
//     NaN in a logit gives NaN at its sub-pixel; NaN in x reaches every output that mixes it.
//   float32 runs the vectorised copy of the active ISA (isa/convex_upsample_isa.h), float64 a
//   scalar loop; both parallel over the B * h low-resolution rows, results independent of the
//   thread count.
//
// _convex_upsample_backward(grad, x, mask, factor, replicate) -> (grad_x, grad_mask)
//   grad (B, C, f h, f w) is dL/dout; returns dL/dx (B, C, h, w) and dL/dmask (B, 9 f^2, h, w),
//   both contiguous. Per pixel, with w_k = softmax_k and v_ck its neighbour values:
//     dL/dw_k[s] = sum_c g_c[s] v_ck,   dL/dmask_k[s] = w_k (dL/dw_k - sum_j w_j dL/dw_j)[s],
//     dL/dv_ck = sum_s g_c[s] w_k[s], which goes to the neighbour's pixel of x (its border
//     pixel, for a replicated neighbour outside the map). The x gradient is gathered per pixel
//     of x in a fixed order, so both gradients have the same bits on any thread count. float32
//     runs the per-pixel pass (softmax, dL/dmask, dL/dv) vectorised over the sub-pixels in the
//     copy of the active ISA and gathers dL/dx with a scalar loop; float64 runs scalar loops.
//     First order only (registered in raft_msf/ops/upsampling.py).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("convex_upsample(Tensor x, Tensor mask, int factor=8, bool replicate=False) -> Tensor");
  m.def(
      "_convex_upsample_backward(Tensor grad, Tensor x, Tensor mask, int factor, bool replicate) -> "
      "(Tensor, Tensor)");
}
