// CPU kernels of warp_by_scene_flow and _warp_by_scene_flow_backward (contracts in
// csrc/ops/warp_by_scene_flow.cpp). Each pixel is projected and sampled in registers: no
// coordinate tensor is materialised. Forward and geometry gradients are owned per pixel
// (parallel over B*H rows); the image gradient scatters through warp::deterministic_scatter.
#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <optional>
#include <tuple>
#include <vector>

#include "ops/cpu/warp_common.h"

namespace raft_msf {
namespace {

using warp::Camera;
using warp::Projected;

void check_image(const at::Tensor& image, const at::Tensor& disp, const char* name) {
  TORCH_CHECK(image.dim() == 4, name, " must be a 4-D (B, C, H, W) tensor, got ", image.dim(), "-D with shape ",
              shape_str(image));
  TORCH_CHECK(image.size(0) == disp.size(0), name, " and disp must have the same batch size, got ", image.size(0),
              " and ", disp.size(0), " (shapes ", shape_str(image), " and ", shape_str(disp), ")");
  TORCH_CHECK(image.scalar_type() == disp.scalar_type(), name, " and disp must have the same dtype, got ",
              image.scalar_type(), " and ", disp.scalar_type());
  TORCH_CHECK(image.device() == disp.device(), name, " and disp must be on the same device, got ", image.device(),
              " and ", disp.device());
}

template <typename scalar_t>
void warp_forward_impl(const at::Tensor& image, const at::Tensor& disp, const at::Tensor& sf,
                       const std::vector<Camera<at::opmath_type<scalar_t>>>& cams, double min_depth_d,
                       double max_depth_d, at::Tensor& warped, at::Tensor& mask) {
  using T = at::opmath_type<scalar_t>;
  const int64_t batch = disp.size(0), height = disp.size(2), width = disp.size(3);
  const int64_t channels = image.size(1), img_h = image.size(2), img_w = image.size(3);
  const int64_t hw = height * width, img_plane = img_h * img_w;
  const scalar_t* img_ptr = image.const_data_ptr<scalar_t>();
  const scalar_t* d_ptr = disp.const_data_ptr<scalar_t>();
  const scalar_t* s_ptr = sf.const_data_ptr<scalar_t>();
  scalar_t* out_ptr = warped.mutable_data_ptr<scalar_t>();
  scalar_t* mask_ptr = mask.mutable_data_ptr<scalar_t>();
  const T min_depth = static_cast<T>(min_depth_d), max_depth = static_cast<T>(max_depth_d);
  const T w_t = static_cast<T>(width);
  at::parallel_for(0, batch * height, warp::row_grain(width), [&](int64_t begin, int64_t end) {
    warp::RowTaps<T> taps(img_h, img_w, width);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / height;
      const int64_t v = row % height;
      const Camera<T>& cam = cams[static_cast<size_t>(b)];
      const scalar_t* d_row = d_ptr + b * hw + v * width;
      const scalar_t* s_row = s_ptr + b * 3 * hw + v * width;
      const scalar_t* img = img_ptr + b * channels * img_plane;
      scalar_t* out = out_ptr + b * channels * hw + v * width;
      scalar_t* msk = mask_ptr + b * hw + v * width;
      const T vt = static_cast<T>(v);
      // project the row and keep its taps, then sample channel plane by channel plane
      for (int64_t u = 0; u < width; ++u) {
        Projected<T> p;
        warp::project_pixel<T>(d_row[u], s_row[u], s_row[u + hw], s_row[u + 2 * hw], static_cast<T>(u), vt, w_t, cam,
                               min_depth, max_depth, p);
        // round to scalar_t as the unfused pair (project, then sample) would
        const T x = static_cast<T>(static_cast<scalar_t>(p.x)), y = static_cast<T>(static_cast<scalar_t>(p.y));
        taps.set(u, x, y);
        msk[u] = warp::inside_map<T>(x, y, img_h, img_w) ? scalar_t(1) : scalar_t(0);
      }
      for (int64_t c = 0; c < channels; ++c) taps.sample(img + c * img_plane, out + c * hw);
    }
  });
}

std::tuple<at::Tensor, at::Tensor> warp_forward_kernel(const at::Tensor& image_in, const at::Tensor& disp_in,
                                                       const at::Tensor& sf_in, const at::Tensor& K_in,
                                                       double baseline, double min_depth, double max_depth) {
  warp::check_geometry_inputs(disp_in, sf_in, K_in);
  warp::check_depth_args(baseline, min_depth, max_depth);
  check_image(image_in, disp_in, "image");
  const at::Tensor image = image_in.contiguous(), disp = disp_in.contiguous(), sf = sf_in.contiguous(),
                   K = K_in.contiguous();
  const int64_t batch = disp.size(0), height = disp.size(2), width = disp.size(3), channels = image.size(1);
  at::Tensor warped = at::empty({batch, channels, height, width}, disp.options());
  at::Tensor mask = at::empty({batch, 1, height, width}, disp.options());
  AT_DISPATCH_FLOATING_TYPES(disp.scalar_type(), "warp_by_scene_flow", [&] {
    using T = at::opmath_type<scalar_t>;
    const auto cams = warp::load_cameras<scalar_t, T>(K, baseline);
    if (mask.numel() == 0) return;
    warp_forward_impl<scalar_t>(image, disp, sf, cams, min_depth, max_depth, warped, mask);
  });
  return {warped, mask};
}

template <typename scalar_t>
void warp_backward_impl(const at::Tensor& grad, const at::Tensor* image, const at::Tensor& disp, const at::Tensor& sf,
                        const std::vector<Camera<at::opmath_type<scalar_t>>>& cams, int64_t img_h, int64_t img_w,
                        double min_depth_d, double max_depth_d, at::Tensor* grad_image, at::Tensor* grad_disp,
                        at::Tensor* grad_sf) {
  using T = at::opmath_type<scalar_t>;
  static_assert(std::is_same<T, scalar_t>::value, "the scatter accumulates in scalar_t (float32 / float64 only)");
  const int64_t batch = disp.size(0), height = disp.size(2), width = disp.size(3);
  const int64_t channels = grad.size(1);
  const int64_t hw = height * width, img_plane = img_h * img_w;
  const scalar_t* g_ptr = grad.const_data_ptr<scalar_t>();
  const scalar_t* img_ptr = image ? image->const_data_ptr<scalar_t>() : nullptr;
  const scalar_t* d_ptr = disp.const_data_ptr<scalar_t>();
  const scalar_t* s_ptr = sf.const_data_ptr<scalar_t>();
  scalar_t* gd_ptr = grad_disp ? grad_disp->mutable_data_ptr<scalar_t>() : nullptr;
  scalar_t* gs_ptr = grad_sf ? grad_sf->mutable_data_ptr<scalar_t>() : nullptr;
  const T min_depth = static_cast<T>(min_depth_d), max_depth = static_cast<T>(max_depth_d);
  const T w_t = static_cast<T>(width);

  // Rows [r0, r1) of batch b. Per row: 1. project every pixel, keep its projection and its taps;
  // 2. (geometry_grad) the coords gradient channel plane by channel plane, then the chain rule
  // into the owned disp / sf gradients; 3. (target) the image-gradient scatter, plane by plane.
  auto rows = [&](int64_t b, int64_t r0, int64_t r1, T* target) {
    const Camera<T>& cam = cams[static_cast<size_t>(b)];
    warp::RowTaps<T> taps(img_h, img_w, width);
    std::vector<Projected<T>> proj(static_cast<size_t>(gd_ptr ? width : 0));
    std::vector<T> acc(static_cast<size_t>(gd_ptr ? 2 * width : 0));
    T* ax = acc.data();
    T* ay = ax + (gd_ptr ? width : 0);
    const scalar_t* img = img_ptr ? img_ptr + b * channels * img_plane : nullptr;
    for (int64_t v = r0; v < r1; ++v) {
      const int64_t o1 = b * hw + v * width;
      const int64_t o3 = b * 3 * hw + v * width;
      const scalar_t* g = g_ptr + b * channels * hw + v * width;
      const T vt = static_cast<T>(v);
      for (int64_t u = 0; u < width; ++u) {
        Projected<T> p;
        const scalar_t* s = s_ptr + o3 + u;
        warp::project_pixel<T>(d_ptr[o1 + u], s[0], s[hw], s[2 * hw], static_cast<T>(u), vt, w_t, cam, min_depth,
                               max_depth, p);
        // round to scalar_t as the unfused pair (project, then sample) would
        taps.set(u, static_cast<T>(static_cast<scalar_t>(p.x)), static_cast<T>(static_cast<scalar_t>(p.y)));
        if (gd_ptr) proj[static_cast<size_t>(u)] = p;
      }
      if (gd_ptr) {
        std::fill(acc.begin(), acc.end(), T(0));
        for (int64_t c = 0; c < channels; ++c) taps.accumulate_coords_grad(img + c * img_plane, g + c * hw, ax, ay);
        for (int64_t u = 0; u < width; ++u) {
          T gd, gs0, gs1, gs2;
          warp::project_pixel_backward<T>(ax[u], ay[u], static_cast<T>(u), vt, w_t, cam, proj[static_cast<size_t>(u)],
                                          gd, gs0, gs1, gs2);
          gd_ptr[o1 + u] = static_cast<scalar_t>(gd);
          gs_ptr[o3 + u] = static_cast<scalar_t>(gs0);
          gs_ptr[o3 + u + hw] = static_cast<scalar_t>(gs1);
          gs_ptr[o3 + u + 2 * hw] = static_cast<scalar_t>(gs2);
        }
      }
      if (target) {
        for (int64_t c = 0; c < channels; ++c) taps.scatter(target + c * img_plane, g + c * hw);
      }
    }
  };
  if (grad_image) {
    auto bounds = [&](int64_t b, int64_t r0, int64_t r1, int64_t& lo, int64_t& hi) {
      const Camera<T>& cam = cams[static_cast<size_t>(b)];
      for (int64_t v = r0; v < r1; ++v) {
        const int64_t o1 = b * hw + v * width;
        const int64_t o3 = b * 3 * hw + v * width;
        const T vt = static_cast<T>(v);
        for (int64_t u = 0; u < width; ++u) {
          Projected<T> p;
          const scalar_t* s = s_ptr + o3 + u;
          warp::project_pixel<T>(d_ptr[o1 + u], s[0], s[hw], s[2 * hw], static_cast<T>(u), vt, w_t, cam, min_depth,
                                 max_depth, p);
          warp::tap_row_span<T>(static_cast<T>(static_cast<scalar_t>(p.y)), img_h, lo, hi);
        }
      }
    };
    warp::deterministic_scatter<T>(grad_image->mutable_data_ptr<scalar_t>(), batch, height, channels, img_h, img_w,
                                   rows, bounds);
  } else {
    at::parallel_for(0, batch * height, warp::row_grain(width), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end;) {  // contiguous runs of rows of one batch element
        const int64_t v0 = row % height, n = std::min(end - row, height - v0);
        rows(row / height, v0, v0 + n, nullptr);
        row += n;
      }
    });
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> warp_backward_kernel(
    const at::Tensor& grad_in, const std::optional<at::Tensor>& image_in, const at::Tensor& disp_in,
    const at::Tensor& sf_in, const at::Tensor& K_in, int64_t img_h, int64_t img_w, double baseline, double min_depth,
    double max_depth, bool image_grad, bool geometry_grad) {
  warp::check_geometry_inputs(disp_in, sf_in, K_in);
  warp::check_depth_args(baseline, min_depth, max_depth);
  check_image(grad_in, disp_in, "grad_warped");
  RAFT_MSF_CHECK_CPU(grad_in, "grad_warped");
  TORCH_CHECK(grad_in.size(2) == disp_in.size(2) && grad_in.size(3) == disp_in.size(3),
              "grad_warped must have the spatial size of disp, got shapes ", shape_str(grad_in), " and ",
              shape_str(disp_in));
  TORCH_CHECK(img_h >= 0 && img_w >= 0, "height and width must be >= 0, got ", img_h, " and ", img_w);
  const bool has_image = image_in.has_value() && image_in->defined();
  TORCH_CHECK(!geometry_grad || has_image, "_warp_by_scene_flow_backward: image is required when geometry_grad is true");
  at::Tensor image;
  if (has_image) {
    check_image(*image_in, disp_in, "image");
    TORCH_CHECK(image_in->size(1) == grad_in.size(1) && image_in->size(2) == img_h && image_in->size(3) == img_w,
                "image must have shape (", grad_in.size(0), ", ", grad_in.size(1), ", ", img_h, ", ", img_w,
                "), got ", shape_str(*image_in));
    image = image_in->contiguous();
  }
  const at::Tensor grad = grad_in.contiguous(), disp = disp_in.contiguous(), sf = sf_in.contiguous(),
                   K = K_in.contiguous();
  const int64_t batch = disp.size(0), channels = grad.size(1);
  const auto opts = disp.options();
  at::Tensor grad_image = image_grad ? at::empty({batch, channels, img_h, img_w}, opts) : at::empty({0}, opts);
  at::Tensor grad_disp = geometry_grad ? at::empty(disp.sizes(), opts) : at::empty({0}, opts);
  at::Tensor grad_sf = geometry_grad ? at::empty(sf.sizes(), opts) : at::empty({0}, opts);
  AT_DISPATCH_FLOATING_TYPES(disp.scalar_type(), "_warp_by_scene_flow_backward", [&] {
    using T = at::opmath_type<scalar_t>;
    const auto cams = warp::load_cameras<scalar_t, T>(K, baseline);
    if (!image_grad && !geometry_grad) return;
    const bool nothing_sampled = disp.numel() == 0 || channels == 0 || img_h == 0 || img_w == 0;
    if (nothing_sampled) {
      if (image_grad) grad_image.zero_();
      if (geometry_grad) {
        grad_disp.zero_();
        grad_sf.zero_();
      }
      return;
    }
    warp_backward_impl<scalar_t>(grad, has_image ? &image : nullptr, disp, sf, cams, img_h, img_w, min_depth,
                                 max_depth, image_grad ? &grad_image : nullptr, geometry_grad ? &grad_disp : nullptr,
                                 geometry_grad ? &grad_sf : nullptr);
  });
  return {grad_image, grad_disp, grad_sf};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("warp_by_scene_flow", &warp_forward_kernel);
  m.impl("_warp_by_scene_flow_backward", &warp_backward_kernel);
}

}  // namespace raft_msf
