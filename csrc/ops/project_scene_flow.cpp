// Schemas of project_scene_flow and its backward.
//
// project_scene_flow(disp, sf, K, baseline, min_depth, max_depth) -> (coords, flow)
//   Args:
//     disp (B, 1, H, W): disparity as a fraction of the width W (disparity in pixels = disp * W).
//     sf   (B, 3, H, W): scene flow in metres, camera frame of the source image.
//     K    (B, 3, 3):    intrinsics of this H x W grid (same dtype as disp; f_x, f_y > 0).
//     baseline > 0 (metres), 0 < min_depth < max_depth (metres).
//   Returns:
//     coords (B, 2, H, W): p' = pi(K (Z K^-1 p~ + s)) in pixels, x first, with
//       Z = clamp(f_x b / (d W + 1e-8), min_depth, max_depth) and pi dividing by max(z', min_depth);
//     flow (B, 2, H, W): p' - p.
//   float32 / float64, contiguous outputs.
//
// _project_scene_flow_backward(grad_coords, disp, sf, K, ...) -> (grad_disp, grad_sf)
//   grad_coords (B, 2, H, W) is dL/dcoords + dL/dflow; returns dL/ddisp (B, 1, H, W) and
//   dL/dsf (B, 3, H, W), zero where the depth clamp or the z' clamp is active.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def(
      "project_scene_flow(Tensor disp, Tensor sf, Tensor K, float baseline=0.54, float min_depth=0.001, "
      "float max_depth=80.0) -> (Tensor, Tensor)");
  m.def(
      "_project_scene_flow_backward(Tensor grad_coords, Tensor disp, Tensor sf, Tensor K, float baseline, "
      "float min_depth, float max_depth) -> (Tensor, Tensor)");
}
