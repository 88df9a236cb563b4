// CPU kernels of forward_splat and _forward_splat_backward (contracts in csrc/ops/forward_splat.cpp).
// The forward scatters through warp::deterministic_scatter; the backward gathers, owned per
// source pixel (parallel over B*H rows).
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

void check_flow(const at::Tensor& flow) {
  RAFT_MSF_CHECK_DIM(flow, 4, "flow", "(B, 2, H, W)");
  RAFT_MSF_CHECK_SIZE(flow, 1, 2, "flow", "channels (dim 1, x then y)");
  RAFT_MSF_CHECK_FLOATING(flow, "flow");
  RAFT_MSF_CHECK_CPU(flow, "flow");
}

// values (B, C, H, W) with flow's batch, spatial size, dtype and device.
void check_values(const at::Tensor& values, const at::Tensor& flow, const char* name) {
  TORCH_CHECK(values.dim() == 4, name, " must be a 4-D (B, C, H, W) tensor, got ", values.dim(), "-D with shape ",
              shape_str(values));
  TORCH_CHECK(values.size(0) == flow.size(0) && values.size(2) == flow.size(2) && values.size(3) == flow.size(3),
              name, " must have flow's batch size and spatial size (", flow.size(0), ", C, ", flow.size(2), ", ",
              flow.size(3), "), got shape ", shape_str(values));
  TORCH_CHECK(values.scalar_type() == flow.scalar_type(), name, " and flow must have the same dtype, got ",
              values.scalar_type(), " and ", flow.scalar_type());
  TORCH_CHECK(values.device().is_cpu(), name, " must be a CPU tensor, got device ", values.device());
}

template <typename scalar_t>
void splat_forward_impl(const at::Tensor& flow, const at::Tensor* values, at::Tensor& out) {
  using T = at::opmath_type<scalar_t>;
  static_assert(std::is_same<T, scalar_t>::value, "the scatter accumulates in scalar_t (float32 / float64 only)");
  const int64_t batch = flow.size(0), height = flow.size(2), width = flow.size(3), channels = out.size(1);
  const int64_t hw = height * width;
  const scalar_t* f_ptr = flow.const_data_ptr<scalar_t>();
  // Whether values were given decides the ones branch, never a data pointer: an empty (C = 0)
  // tensor has a null one too.
  const bool has_values = values != nullptr;
  const scalar_t* v_ptr = has_values ? values->const_data_ptr<scalar_t>() : nullptr;
  const scalar_t one = scalar_t(1);
  auto rows = [&](int64_t b, int64_t r0, int64_t r1, T* target) {
    warp::RowTaps<T> taps(height, width, has_values ? width : 0);
    for (int64_t v = r0; v < r1; ++v) {
      const scalar_t* fx = f_ptr + b * 2 * hw + v * width;
      const scalar_t* fy = fx + hw;
      const scalar_t* val = has_values ? v_ptr + b * channels * hw + v * width : nullptr;
      const T vt = static_cast<T>(v);
      if (!has_values) {  // ones (the occlusion masks): one plane, scattered point by point
        for (int64_t u = 0; u < width; ++u) {
          const T x = static_cast<T>(static_cast<scalar_t>(static_cast<T>(u) + static_cast<T>(fx[u])));
          const T y = static_cast<T>(static_cast<scalar_t>(vt + static_cast<T>(fy[u])));
          warp::Taps<T> t;
          warp::compute_taps<T>(x, y, height, width, t);
          if (t.n == 4) {  // all taps inside (unrolled)
            target[t.off[0]] += one * t.w[0];
            target[t.off[1]] += one * t.w[1];
            target[t.off[2]] += one * t.w[2];
            target[t.off[3]] += one * t.w[3];
          } else {
            for (int k = 0; k < t.n; ++k) target[t.off[k]] += one * t.w[k];
          }
        }
        continue;
      }
      for (int64_t u = 0; u < width; ++u) {
        // the target point, rounded to scalar_t as the reference's pixels + flow is
        const T x = static_cast<T>(static_cast<scalar_t>(static_cast<T>(u) + static_cast<T>(fx[u])));
        const T y = static_cast<T>(static_cast<scalar_t>(vt + static_cast<T>(fy[u])));
        taps.set(u, x, y);
      }
      for (int64_t c = 0; c < channels; ++c) taps.scatter(target + c * hw, val + c * hw);
    }
  };
  auto bounds = [&](int64_t b, int64_t r0, int64_t r1, int64_t& lo, int64_t& hi) {
    for (int64_t v = r0; v < r1; ++v) {
      const scalar_t* fy = f_ptr + b * 2 * hw + hw + v * width;
      const T vt = static_cast<T>(v);
      for (int64_t u = 0; u < width; ++u)
        warp::tap_row_span<T>(static_cast<T>(static_cast<scalar_t>(vt + static_cast<T>(fy[u]))), height, lo, hi);
    }
  };
  warp::deterministic_scatter<T>(out.mutable_data_ptr<scalar_t>(), batch, height, channels, height, width, rows,
                                 bounds);
}

at::Tensor forward_splat_forward_kernel(const at::Tensor& flow_in, const std::optional<at::Tensor>& values_in) {
  check_flow(flow_in);
  const bool has_values = values_in.has_value() && values_in->defined();
  if (has_values) check_values(*values_in, flow_in, "values");
  const at::Tensor flow = flow_in.contiguous();
  const at::Tensor values = has_values ? values_in->contiguous() : at::Tensor();
  const int64_t channels = has_values ? values.size(1) : 1;
  at::Tensor out = at::empty({flow.size(0), channels, flow.size(2), flow.size(3)}, flow.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(flow.scalar_type(), "forward_splat", [&] {
    splat_forward_impl<scalar_t>(flow, has_values ? &values : nullptr, out);
  });
  return out;
}

template <typename scalar_t>
void splat_backward_impl(const at::Tensor& grad, const at::Tensor& flow, const at::Tensor* values,
                         at::Tensor* grad_flow, at::Tensor* grad_values) {
  using T = at::opmath_type<scalar_t>;
  const int64_t batch = flow.size(0), height = flow.size(2), width = flow.size(3), channels = grad.size(1);
  const int64_t hw = height * width;
  const scalar_t* g_ptr = grad.const_data_ptr<scalar_t>();
  const scalar_t* f_ptr = flow.const_data_ptr<scalar_t>();
  // Presence is decided by the tensor pointers, not by data pointers (null for empty tensors).
  const bool has_values = values != nullptr;
  const scalar_t* v_ptr = has_values ? values->const_data_ptr<scalar_t>() : nullptr;
  scalar_t* gf_ptr = grad_flow ? grad_flow->mutable_data_ptr<scalar_t>() : nullptr;
  scalar_t* gv_ptr = grad_values ? grad_values->mutable_data_ptr<scalar_t>() : nullptr;
  const scalar_t one = scalar_t(1);
  at::parallel_for(0, batch * height, warp::row_grain(width), [&](int64_t begin, int64_t end) {
    warp::RowTaps<T> taps(height, width, width);
    std::vector<T> acc(static_cast<size_t>(grad_flow ? 2 * width : 0));
    T* ax = acc.data();
    T* ay = ax + (grad_flow ? width : 0);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / height;
      const int64_t v = row % height;
      const scalar_t* fx = f_ptr + b * 2 * hw + v * width;
      const scalar_t* fy = fx + hw;
      const scalar_t* g = g_ptr + b * channels * hw;
      const T vt = static_cast<T>(v);
      for (int64_t u = 0; u < width; ++u) {
        const T x = static_cast<T>(static_cast<scalar_t>(static_cast<T>(u) + static_cast<T>(fx[u])));
        const T y = static_cast<T>(static_cast<scalar_t>(vt + static_cast<T>(fy[u])));
        taps.set(u, x, y);
      }
      const int64_t p = v * width;
      if (grad_values) {  // grad_values = bilinear sample of grad_out at the target point
        for (int64_t c = 0; c < channels; ++c) taps.sample(g + c * hw, gv_ptr + b * channels * hw + c * hw + p);
      }
      if (grad_flow) {  // d/d(target point) of sum_c values[c] * sample(grad_out[c])
        std::fill(acc.begin(), acc.end(), T(0));
        if (has_values) {
          for (int64_t c = 0; c < channels; ++c)
            taps.accumulate_coords_grad(g + c * hw, v_ptr + b * channels * hw + c * hw + p, ax, ay);
        } else {
          taps.accumulate_coords_grad(g, &one, ax, ay, 0);
        }
        for (int64_t u = 0; u < width; ++u) {
          gf_ptr[b * 2 * hw + p + u] = static_cast<scalar_t>(ax[u]);
          gf_ptr[b * 2 * hw + hw + p + u] = static_cast<scalar_t>(ay[u]);
        }
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> forward_splat_backward_kernel(const at::Tensor& grad_in, const at::Tensor& flow_in,
                                                                 const std::optional<at::Tensor>& values_in,
                                                                 bool flow_grad, bool values_grad) {
  check_flow(flow_in);
  const bool has_values = values_in.has_value() && values_in->defined();
  if (has_values) check_values(*values_in, flow_in, "values");
  check_values(grad_in, flow_in, "grad_out");
  TORCH_CHECK(!has_values || grad_in.size(1) == values_in->size(1),
              "grad_out must have the channel count of values, got shapes ", shape_str(grad_in), " and ",
              shape_str(*values_in));
  TORCH_CHECK(has_values || !flow_grad || grad_in.size(1) == 1,
              "grad_out must have 1 channel when values is None (ones were splatted), got shape ", shape_str(grad_in));
  const at::Tensor grad = grad_in.contiguous(), flow = flow_in.contiguous();
  const at::Tensor values = has_values ? values_in->contiguous() : at::Tensor();
  at::Tensor grad_flow = flow_grad ? at::empty(flow.sizes(), flow.options()) : at::empty({0}, flow.options());
  at::Tensor grad_values = values_grad ? at::empty(grad.sizes(), flow.options()) : at::empty({0}, flow.options());
  if ((!flow_grad && !values_grad) || flow.numel() == 0) return {grad_flow, grad_values};
  AT_DISPATCH_FLOATING_TYPES(flow.scalar_type(), "_forward_splat_backward", [&] {
    splat_backward_impl<scalar_t>(grad, flow, has_values ? &values : nullptr, flow_grad ? &grad_flow : nullptr,
                                  values_grad ? &grad_values : nullptr);
  });
  return {grad_flow, grad_values};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("forward_splat", &forward_splat_forward_kernel);
  m.impl("_forward_splat_backward", &forward_splat_backward_kernel);
}

}  // namespace raft_msf
