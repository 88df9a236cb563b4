// CPU kernels of bilinear_sample and _bilinear_sample_backward (contracts in
// csrc/ops/bilinear_sample.cpp). Forward and the coords gradient are owned per output pixel
// (parallel over B*Ho rows); the image gradient scatters through warp::deterministic_scatter.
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

void check_coords(const at::Tensor& coords, int64_t batch, const char* batch_name) {
  RAFT_MSF_CHECK_DIM(coords, 4, "coords", "(B, 2, Ho, Wo)");
  RAFT_MSF_CHECK_SIZE(coords, 1, 2, "coords", "channels (dim 1, x then y)");
  TORCH_CHECK(coords.size(0) == batch, batch_name, " and coords must have the same batch size, got ", batch, " and ",
              coords.size(0), " (coords shape ", shape_str(coords), ")");
  RAFT_MSF_CHECK_FLOATING(coords, "coords");
  RAFT_MSF_CHECK_CPU(coords, "coords");
}

template <typename scalar_t>
void sample_forward_impl(const at::Tensor& image, const at::Tensor& coords, at::Tensor& samples, at::Tensor& mask) {
  using T = at::opmath_type<scalar_t>;
  const int64_t batch = image.size(0), channels = image.size(1), height = image.size(2), width = image.size(3);
  const int64_t out_h = coords.size(2), out_w = coords.size(3);
  const int64_t plane = height * width, out_plane = out_h * out_w;
  const scalar_t* img_ptr = image.const_data_ptr<scalar_t>();
  const scalar_t* xy_ptr = coords.const_data_ptr<scalar_t>();
  scalar_t* out_ptr = samples.mutable_data_ptr<scalar_t>();
  scalar_t* mask_ptr = mask.mutable_data_ptr<scalar_t>();
  at::parallel_for(0, batch * out_h, warp::row_grain(out_w), [&](int64_t begin, int64_t end) {
    warp::RowTaps<T> taps(height, width, out_w);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / out_h;
      const int64_t v = row % out_h;
      const scalar_t* xs = xy_ptr + b * 2 * out_plane + v * out_w;
      const scalar_t* ys = xs + out_plane;
      const scalar_t* img = img_ptr + b * channels * plane;
      scalar_t* out = out_ptr + b * channels * out_plane + v * out_w;
      scalar_t* msk = mask_ptr + b * out_plane + v * out_w;
      // taps (and mask) of the row once, then the channels plane by plane
      for (int64_t u = 0; u < out_w; ++u) {
        const T x = static_cast<T>(xs[u]), y = static_cast<T>(ys[u]);
        taps.set(u, x, y);
        msk[u] = warp::inside_map<T>(x, y, height, width) ? scalar_t(1) : scalar_t(0);
      }
      for (int64_t c = 0; c < channels; ++c) taps.sample(img + c * plane, out + c * out_plane);
    }
  });
}

std::tuple<at::Tensor, at::Tensor> bilinear_sample_forward_kernel(const at::Tensor& image_in, const at::Tensor& coords_in) {
  RAFT_MSF_CHECK_DIM(image_in, 4, "image", "(B, C, H, W)");
  RAFT_MSF_CHECK_FLOATING(image_in, "image");
  RAFT_MSF_CHECK_CPU(image_in, "image");
  check_coords(coords_in, image_in.size(0), "image");
  RAFT_MSF_CHECK_SAME_DTYPE(image_in, coords_in, "image", "coords");
  const at::Tensor image = image_in.contiguous(), coords = coords_in.contiguous();
  const int64_t batch = image.size(0), channels = image.size(1);
  const int64_t out_h = coords.size(2), out_w = coords.size(3);
  at::Tensor samples = at::empty({batch, channels, out_h, out_w}, image.options());
  at::Tensor mask = at::empty({batch, 1, out_h, out_w}, image.options());
  if (mask.numel() == 0) return {samples, mask};
  AT_DISPATCH_FLOATING_TYPES(image.scalar_type(), "bilinear_sample", [&] {
    sample_forward_impl<scalar_t>(image, coords, samples, mask);
  });
  return {samples, mask};
}

template <typename scalar_t>
void sample_backward_impl(const at::Tensor& grad, const at::Tensor* image, const at::Tensor& coords, int64_t height,
                          int64_t width, at::Tensor* grad_image, at::Tensor* grad_coords) {
  using T = at::opmath_type<scalar_t>;
  static_assert(std::is_same<T, scalar_t>::value, "the scatter accumulates in scalar_t (float32 / float64 only)");
  const int64_t batch = grad.size(0), channels = grad.size(1);
  const int64_t out_h = coords.size(2), out_w = coords.size(3);
  const int64_t plane = height * width, out_plane = out_h * out_w;
  const scalar_t* g_ptr = grad.const_data_ptr<scalar_t>();
  const scalar_t* xy_ptr = coords.const_data_ptr<scalar_t>();
  const scalar_t* img_ptr = image ? image->const_data_ptr<scalar_t>() : nullptr;
  scalar_t* gxy_ptr = grad_coords ? grad_coords->mutable_data_ptr<scalar_t>() : nullptr;

  // Rows [r0, r1) of batch b: the taps of each row once, then channel plane by channel plane the
  // coords gradient (owned) and, with target, the image-gradient scatter.
  auto rows = [&](int64_t b, int64_t r0, int64_t r1, T* target) {
    warp::RowTaps<T> taps(height, width, out_w);
    std::vector<T> acc(static_cast<size_t>(gxy_ptr ? 2 * out_w : 0));
    T* ax = acc.data();
    T* ay = ax + (gxy_ptr ? out_w : 0);
    const scalar_t* img = img_ptr ? img_ptr + b * channels * plane : nullptr;
    for (int64_t v = r0; v < r1; ++v) {
      const scalar_t* xs = xy_ptr + b * 2 * out_plane + v * out_w;
      const scalar_t* ys = xs + out_plane;
      const scalar_t* g = g_ptr + b * channels * out_plane + v * out_w;
      for (int64_t u = 0; u < out_w; ++u) taps.set(u, static_cast<T>(xs[u]), static_cast<T>(ys[u]));
      if (gxy_ptr) {
        std::fill(acc.begin(), acc.end(), T(0));
        for (int64_t c = 0; c < channels; ++c) taps.accumulate_coords_grad(img + c * plane, g + c * out_plane, ax, ay);
        scalar_t* gx = gxy_ptr + b * 2 * out_plane + v * out_w;
        scalar_t* gy = gx + out_plane;
        for (int64_t u = 0; u < out_w; ++u) {
          gx[u] = static_cast<scalar_t>(ax[u]);
          gy[u] = static_cast<scalar_t>(ay[u]);
        }
      }
      if (target) {
        for (int64_t c = 0; c < channels; ++c) taps.scatter(target + c * plane, g + c * out_plane);
      }
    }
  };
  if (grad_image) {
    auto bounds = [&](int64_t b, int64_t r0, int64_t r1, int64_t& lo, int64_t& hi) {
      for (int64_t v = r0; v < r1; ++v) {
        const scalar_t* ys = xy_ptr + b * 2 * out_plane + out_plane + v * out_w;
        for (int64_t u = 0; u < out_w; ++u) warp::tap_row_span<T>(static_cast<T>(ys[u]), height, lo, hi);
      }
    };
    warp::deterministic_scatter<T>(grad_image->mutable_data_ptr<scalar_t>(), batch, out_h, channels, height, width,
                                   rows, bounds);
  } else {
    at::parallel_for(0, batch * out_h, warp::row_grain(out_w), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end;) {  // contiguous runs of rows of one batch element
        const int64_t v0 = row % out_h, n = std::min(end - row, out_h - v0);
        rows(row / out_h, v0, v0 + n, nullptr);
        row += n;
      }
    });
  }
}

std::tuple<at::Tensor, at::Tensor> bilinear_sample_backward_kernel(const at::Tensor& grad_in,
                                                                   const std::optional<at::Tensor>& image_in,
                                                                   const at::Tensor& coords_in, int64_t height,
                                                                   int64_t width, bool image_grad, bool coords_grad) {
  RAFT_MSF_CHECK_DIM(grad_in, 4, "grad_samples", "(B, C, Ho, Wo)");
  RAFT_MSF_CHECK_FLOATING(grad_in, "grad_samples");
  RAFT_MSF_CHECK_CPU(grad_in, "grad_samples");
  check_coords(coords_in, grad_in.size(0), "grad_samples");
  RAFT_MSF_CHECK_SAME_DTYPE(grad_in, coords_in, "grad_samples", "coords");
  TORCH_CHECK(grad_in.size(2) == coords_in.size(2) && grad_in.size(3) == coords_in.size(3),
              "grad_samples must have the spatial size of coords, got shapes ", shape_str(grad_in), " and ",
              shape_str(coords_in));
  TORCH_CHECK(height >= 0 && width >= 0, "height and width must be >= 0, got ", height, " and ", width);
  const bool has_image = image_in.has_value() && image_in->defined();
  TORCH_CHECK(!coords_grad || has_image, "_bilinear_sample_backward: image is required when coords_grad is true");
  at::Tensor image;
  if (has_image) {
    RAFT_MSF_CHECK_DIM(*image_in, 4, "image", "(B, C, H, W)");
    TORCH_CHECK(image_in->size(0) == grad_in.size(0) && image_in->size(1) == grad_in.size(1) &&
                    image_in->size(2) == height && image_in->size(3) == width,
                "image must have shape (", grad_in.size(0), ", ", grad_in.size(1), ", ", height, ", ", width,
                "), got ", shape_str(*image_in));
    RAFT_MSF_CHECK_SAME_DTYPE(*image_in, grad_in, "image", "grad_samples");
    RAFT_MSF_CHECK_CPU(*image_in, "image");
    image = image_in->contiguous();
  }
  const at::Tensor grad = grad_in.contiguous(), coords = coords_in.contiguous();
  const int64_t batch = grad.size(0), channels = grad.size(1);
  at::Tensor grad_image = image_grad ? at::empty({batch, channels, height, width}, grad.options())
                                     : at::empty({0}, grad.options());
  at::Tensor grad_coords = coords_grad ? at::empty(coords.sizes(), coords.options()) : at::empty({0}, grad.options());
  if (!image_grad && !coords_grad) return {grad_image, grad_coords};
  if (coords.numel() == 0 || (!coords_grad && grad_image.numel() == 0)) {
    if (image_grad) grad_image.zero_();
    return {grad_image, grad_coords};
  }
  if (channels == 0 || height == 0 || width == 0) {  // nothing to sample: all gradients are zero
    if (image_grad) grad_image.zero_();
    if (coords_grad) grad_coords.zero_();
    return {grad_image, grad_coords};
  }
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "_bilinear_sample_backward", [&] {
    sample_backward_impl<scalar_t>(grad, has_image ? &image : nullptr, coords, height, width,
                                   image_grad ? &grad_image : nullptr, coords_grad ? &grad_coords : nullptr);
  });
  return {grad_image, grad_coords};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("bilinear_sample", &bilinear_sample_forward_kernel);
  m.impl("_bilinear_sample_backward", &bilinear_sample_backward_kernel);
}

}  // namespace raft_msf
