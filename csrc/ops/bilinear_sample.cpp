// Schemas of bilinear_sample and its backward.
//
// bilinear_sample(image, coords) -> (samples, mask)
//   Args:
//     image  (B, C, H, W): map to sample (float32 / float64).
//     coords (B, 2, Ho, Wo): sample points in pixels of image, x (column) first, same dtype.
//   Returns:
//     samples (B, C, Ho, Wo): bilinear with align_corners=True pixel semantics (pixel centres at
//       integers), zero outside the map; NaN / Inf points sample 0.
//     mask (B, 1, Ho, Wo): 1 where the point is finite and inside [0, W-1] x [0, H-1], else 0,
//       in image's dtype (not differentiable).
//
// _bilinear_sample_backward(grad_samples, image?, coords, height, width, image_grad, coords_grad)
//     -> (grad_image, grad_coords)
//   grad_samples (B, C, Ho, Wo); image is needed only when coords_grad; (height, width) are the
//   image's. grad_image (B, C, height, width) when image_grad, else an empty (0,) tensor;
//   grad_coords (B, 2, Ho, Wo) when coords_grad, else empty. grad_image is a scatter reduced
//   deterministically (the same bits on any thread count).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("bilinear_sample(Tensor image, Tensor coords) -> (Tensor, Tensor)");
  m.def(
      "_bilinear_sample_backward(Tensor grad_samples, Tensor? image, Tensor coords, SymInt height, SymInt width, "
      "bool image_grad, bool coords_grad) -> (Tensor, Tensor)");
}
