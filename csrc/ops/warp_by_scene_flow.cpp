// Schemas of warp_by_scene_flow (projection + bilinear sampling fused in one pass) and its backward.
//
// warp_by_scene_flow(image, disp, sf, K, baseline, min_depth, max_depth) -> (warped, mask)
//   Args:
//     image (B, C, Hi, Wi): map of the target frame to sample (usually Hi, Wi = H, W).
//     disp (B, 1, H, W), sf (B, 3, H, W), K (B, 3, 3), baseline, min_depth, max_depth: as in
//       project_scene_flow (csrc/ops/project_scene_flow.cpp); all of one dtype (float32 / float64).
//   Returns:
//     warped (B, C, H, W) = bilinear_sample(image, project_scene_flow(disp, sf, K, ...).coords),
//     mask (B, 1, H, W): its validity mask (not differentiable). The coordinates are never stored.
//
// _warp_by_scene_flow_backward(grad_warped, image?, disp, sf, K, height, width, baseline, min_depth,
//                              max_depth, image_grad, geometry_grad) -> (grad_image, grad_disp, grad_sf)
//   grad_warped (B, C, H, W); image is needed only when geometry_grad; (height, width) = (Hi, Wi).
//   grad_image (B, C, Hi, Wi) when image_grad (a scatter reduced deterministically), grad_disp
//   (B, 1, H, W) and grad_sf (B, 3, H, W) when geometry_grad; the others are empty (0,) tensors.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def(
      "warp_by_scene_flow(Tensor image, Tensor disp, Tensor sf, Tensor K, float baseline=0.54, "
      "float min_depth=0.001, float max_depth=80.0) -> (Tensor, Tensor)");
  m.def(
      "_warp_by_scene_flow_backward(Tensor grad_warped, Tensor? image, Tensor disp, Tensor sf, Tensor K, "
      "SymInt height, SymInt width, float baseline, float min_depth, float max_depth, bool image_grad, "
      "bool geometry_grad) -> (Tensor, Tensor, Tensor)");
}
