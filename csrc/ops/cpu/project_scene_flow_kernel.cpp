// CPU kernels of project_scene_flow and _project_scene_flow_backward (contracts in
// csrc/ops/project_scene_flow.cpp). Every pixel is independent: parallel over B*H rows.
#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <tuple>
#include <vector>

#include "ops/cpu/warp_common.h"

namespace raft_msf {
namespace {

using warp::Camera;
using warp::Projected;
using warp::load_cameras;

template <typename scalar_t>
void project_forward_impl(const at::Tensor& disp, const at::Tensor& sf, const std::vector<Camera<at::opmath_type<scalar_t>>>& cams,
                          double min_depth_d, double max_depth_d, at::Tensor& coords, at::Tensor& flow) {
  using T = at::opmath_type<scalar_t>;
  const int64_t batch = disp.size(0), height = disp.size(2), width = disp.size(3);
  const int64_t hw = height * width;
  const scalar_t* d_ptr = disp.const_data_ptr<scalar_t>();
  const scalar_t* s_ptr = sf.const_data_ptr<scalar_t>();
  scalar_t* c_ptr = coords.mutable_data_ptr<scalar_t>();
  scalar_t* f_ptr = flow.mutable_data_ptr<scalar_t>();
  const T min_depth = static_cast<T>(min_depth_d), max_depth = static_cast<T>(max_depth_d);
  const T w_t = static_cast<T>(width);
  at::parallel_for(0, batch * height, warp::row_grain(width), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / height;
      const int64_t v = row % height;
      const Camera<T>& cam = cams[static_cast<size_t>(b)];
      const scalar_t* d_row = d_ptr + b * hw + v * width;
      const scalar_t* s_row = s_ptr + b * 3 * hw + v * width;
      scalar_t* c_row = c_ptr + b * 2 * hw + v * width;
      scalar_t* f_row = f_ptr + b * 2 * hw + v * width;
      const T vt = static_cast<T>(v);
      for (int64_t u = 0; u < width; ++u) {
        Projected<T> p;
        const T ut = static_cast<T>(u);
        warp::project_pixel<T>(d_row[u], s_row[u], s_row[u + hw], s_row[u + 2 * hw], ut, vt, w_t, cam, min_depth,
                               max_depth, p);
        c_row[u] = static_cast<scalar_t>(p.x);
        c_row[u + hw] = static_cast<scalar_t>(p.y);
        f_row[u] = static_cast<scalar_t>(p.x - ut);
        f_row[u + hw] = static_cast<scalar_t>(p.y - vt);
      }
    }
  });
}

template <typename scalar_t>
void project_backward_impl(const at::Tensor& grad, const at::Tensor& disp, const at::Tensor& sf,
                           const std::vector<Camera<at::opmath_type<scalar_t>>>& cams, double min_depth_d,
                           double max_depth_d, at::Tensor& grad_disp, at::Tensor& grad_sf) {
  using T = at::opmath_type<scalar_t>;
  const int64_t batch = disp.size(0), height = disp.size(2), width = disp.size(3);
  const int64_t hw = height * width;
  const scalar_t* g_ptr = grad.const_data_ptr<scalar_t>();
  const scalar_t* d_ptr = disp.const_data_ptr<scalar_t>();
  const scalar_t* s_ptr = sf.const_data_ptr<scalar_t>();
  scalar_t* gd_ptr = grad_disp.mutable_data_ptr<scalar_t>();
  scalar_t* gs_ptr = grad_sf.mutable_data_ptr<scalar_t>();
  const T min_depth = static_cast<T>(min_depth_d), max_depth = static_cast<T>(max_depth_d);
  const T w_t = static_cast<T>(width);
  at::parallel_for(0, batch * height, warp::row_grain(width), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / height;
      const int64_t v = row % height;
      const Camera<T>& cam = cams[static_cast<size_t>(b)];
      const int64_t o1 = b * hw + v * width;
      const int64_t o2 = b * 2 * hw + v * width;
      const int64_t o3 = b * 3 * hw + v * width;
      const T vt = static_cast<T>(v);
      for (int64_t u = 0; u < width; ++u) {
        Projected<T> p;
        const T ut = static_cast<T>(u);
        const scalar_t* s = s_ptr + o3 + u;
        warp::project_pixel<T>(d_ptr[o1 + u], s[0], s[hw], s[2 * hw], ut, vt, w_t, cam, min_depth, max_depth, p);
        T gd, gs0, gs1, gs2;
        warp::project_pixel_backward<T>(g_ptr[o2 + u], g_ptr[o2 + u + hw], ut, vt, w_t, cam, p, gd, gs0, gs1, gs2);
        gd_ptr[o1 + u] = static_cast<scalar_t>(gd);
        gs_ptr[o3 + u] = static_cast<scalar_t>(gs0);
        gs_ptr[o3 + u + hw] = static_cast<scalar_t>(gs1);
        gs_ptr[o3 + u + 2 * hw] = static_cast<scalar_t>(gs2);
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> project_scene_flow_forward_kernel(const at::Tensor& disp_in, const at::Tensor& sf_in,
                                                                     const at::Tensor& K_in, double baseline,
                                                                     double min_depth, double max_depth) {
  warp::check_geometry_inputs(disp_in, sf_in, K_in);
  warp::check_depth_args(baseline, min_depth, max_depth);
  const at::Tensor disp = disp_in.contiguous(), sf = sf_in.contiguous(), K = K_in.contiguous();
  const int64_t batch = disp.size(0), height = disp.size(2), width = disp.size(3);
  at::Tensor coords = at::empty({batch, 2, height, width}, disp.options());
  at::Tensor flow = at::empty({batch, 2, height, width}, disp.options());
  AT_DISPATCH_FLOATING_TYPES(disp.scalar_type(), "project_scene_flow", [&] {
    using T = at::opmath_type<scalar_t>;
    const auto cams = load_cameras<scalar_t, T>(K, baseline);
    if (coords.numel() == 0) return;
    project_forward_impl<scalar_t>(disp, sf, cams, min_depth, max_depth, coords, flow);
  });
  return {coords, flow};
}

std::tuple<at::Tensor, at::Tensor> project_scene_flow_backward_kernel(const at::Tensor& grad_in, const at::Tensor& disp_in,
                                                                      const at::Tensor& sf_in, const at::Tensor& K_in,
                                                                      double baseline, double min_depth,
                                                                      double max_depth) {
  warp::check_geometry_inputs(disp_in, sf_in, K_in);
  warp::check_depth_args(baseline, min_depth, max_depth);
  RAFT_MSF_CHECK_DIM(grad_in, 4, "grad_coords", "(B, 2, H, W)");
  TORCH_CHECK(grad_in.size(0) == disp_in.size(0) && grad_in.size(1) == 2 && grad_in.size(2) == disp_in.size(2) &&
                  grad_in.size(3) == disp_in.size(3),
              "grad_coords must have shape (B, 2, H, W) = (", disp_in.size(0), ", 2, ", disp_in.size(2), ", ",
              disp_in.size(3), "), got ", shape_str(grad_in));
  RAFT_MSF_CHECK_SAME_DTYPE(grad_in, disp_in, "grad_coords", "disp");
  RAFT_MSF_CHECK_CPU(grad_in, "grad_coords");
  const at::Tensor grad = grad_in.contiguous(), disp = disp_in.contiguous(), sf = sf_in.contiguous(),
                   K = K_in.contiguous();
  at::Tensor grad_disp = at::empty(disp.sizes(), disp.options());
  at::Tensor grad_sf = at::empty(sf.sizes(), sf.options());
  AT_DISPATCH_FLOATING_TYPES(disp.scalar_type(), "_project_scene_flow_backward", [&] {
    using T = at::opmath_type<scalar_t>;
    const auto cams = load_cameras<scalar_t, T>(K, baseline);
    if (grad_disp.numel() == 0) return;
    project_backward_impl<scalar_t>(grad, disp, sf, cams, min_depth, max_depth, grad_disp, grad_sf);
  });
  return {grad_disp, grad_sf};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("project_scene_flow", &project_scene_flow_forward_kernel);
  m.impl("_project_scene_flow_backward", &project_scene_flow_backward_kernel);
}

}  // namespace raft_msf
