// CPU kernel of instance_norm_ (contract: ../instance_norm.cpp).
//
// Two passes over x, both parallel: (1) per image and chunk of kStatsChunk pixels, the channels'
// sums and sums of squares about a shift (the image's first pixel), in float32 within the chunk;
// the chunks' sums are then added in order in float64 per image and channel, giving the mean's
// offset from the shift and 1 / sqrt(var + eps); (2) per pixel, ((x - shift) - offset) * rstd,
// the ReLU and the residual add, written back into x. A chunk's sum does not depend on which
// thread takes it and the chunks are added in a fixed order, so the result is the same on any
// thread count. float32 runs the vectorised passes of isa/instance_norm_isa.h in the copy of the
// active ISA, float64 the scalar loops below. No gradient (inference_only.h).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "checks.h"
#include "inference_only.h"
#include "isa/cpu_capability.h"
#include "isa/instance_norm_isa.h"

namespace raft_msf {
namespace {

// Pixels per partial sum: 64 KiB of a 64-channel float32 map (the chunk stays in L2 while its
// channel blocks are summed), and few enough float32 additions per sum (256) for ~1e-5 relative error.
constexpr int64_t kStatsChunk = 256;
// Elements per task of the second pass (about ATen's grain).
constexpr int64_t kApplyGrainElements = 32768;

void check_args(const at::Tensor& x, const c10::optional<at::Tensor>& residual, double eps) {
  TORCH_CHECK_VALUE(x.dim() == 4, "x must be a 4-D (B, C, H, W) tensor, got ", x.dim(), "-D with shape ",
                    shape_str(x));
  TORCH_CHECK_VALUE(x.scalar_type() == at::kFloat || x.scalar_type() == at::kDouble,
                    "x must have dtype float32 or float64, got ", x.scalar_type());
  RAFT_MSF_CHECK_CPU(x, "x");
  TORCH_CHECK_VALUE(x.is_contiguous(at::MemoryFormat::ChannelsLast),
                    "x must be a dense channels-last tensor (x.contiguous(memory_format=torch.channels_last)), got "
                    "shape ", shape_str(x), " with strides ", x.strides());
  TORCH_CHECK_VALUE(std::isfinite(eps) && eps > 0, "eps must be a finite number > 0, got ", eps);
  if (!residual.has_value()) return;
  const at::Tensor& r = *residual;
  TORCH_CHECK_VALUE(r.sizes() == x.sizes(), "residual must have the shape of x ", shape_str(x), ", got ",
                    shape_str(r));
  TORCH_CHECK_VALUE(r.scalar_type() == x.scalar_type(), "x and residual must have the same dtype, got ",
                    x.scalar_type(), " and ", r.scalar_type());
  RAFT_MSF_CHECK_CPU(r, "residual");
}

// Chunk sums of the scalar (float64) path: the same order as the ISA copies' (pixels in order).
template <typename scalar_t>
void sums_scalar(const scalar_t* x, const scalar_t* shift, int64_t C, int64_t pixels, double* s1, double* s2) {
  std::fill(s1, s1 + C, 0.0);
  std::fill(s2, s2 + C, 0.0);
  for (int64_t i = 0; i < pixels; ++i)
    for (int64_t c = 0; c < C; ++c) {
      const double d = static_cast<double>(x[i * C + c]) - static_cast<double>(shift[c]);
      s1[c] += d;
      s2[c] += d * d;
    }
}

template <typename scalar_t>
void apply_scalar(scalar_t* x, const scalar_t* residual, const scalar_t* shift, const scalar_t* offset,
                  const scalar_t* rstd, int64_t C, int64_t pixels, bool relu) {
  const auto act = [relu](scalar_t v) { return relu && v < 0 ? scalar_t(0) : v; };  // NaN stays NaN
  for (int64_t i = 0; i < pixels; ++i)
    for (int64_t c = 0; c < C; ++c) {
      scalar_t y = act(((x[i * C + c] - shift[c]) - offset[c]) * rstd[c]);
      if (residual) y = act(y + residual[i * C + c]);
      x[i * C + c] = y;
    }
}

void sums_f32(const float* x, const float* shift, int64_t C, int64_t pixels, float* s1, float* s2) {
  switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
    case isa::Capability::avx512:
      return isa::avx512::instance_norm_sums(x, shift, C, pixels, s1, s2);
    case isa::Capability::avx2:
      return isa::avx2::instance_norm_sums(x, shift, C, pixels, s1, s2);
#endif
    default:
      return isa::baseline::instance_norm_sums(x, shift, C, pixels, s1, s2);
  }
}

void apply_f32(float* x, const float* residual, const float* shift, const float* offset, const float* rstd,
               int64_t C, int64_t pixels, bool relu) {
  switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
    case isa::Capability::avx512:
      return isa::avx512::instance_norm_apply(x, residual, shift, offset, rstd, C, pixels, relu);
    case isa::Capability::avx2:
      return isa::avx2::instance_norm_apply(x, residual, shift, offset, rstd, C, pixels, relu);
#endif
    default:
      return isa::baseline::instance_norm_apply(x, residual, shift, offset, rstd, C, pixels, relu);
  }
}

template <typename scalar_t>
void instance_norm_impl(const at::Tensor& x, const scalar_t* residual, double eps, bool relu) {
  const int64_t B = x.size(0), C = x.size(1), HW = x.size(2) * x.size(3);
  scalar_t* xp = x.mutable_data_ptr<scalar_t>();
  const int64_t chunks = (HW + kStatsChunk - 1) / kStatsChunk;
  std::vector<double> partial(static_cast<size_t>(B * chunks * 2 * C));
  at::parallel_for(0, B * chunks, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> f1(static_cast<size_t>(C)), f2(static_cast<size_t>(C));
    for (int64_t t = begin; t < end; ++t) {
      const int64_t b = t / chunks, p0 = (t - b * chunks) * kStatsChunk, n = std::min(kStatsChunk, HW - p0);
      const scalar_t* image = xp + b * HW * C;
      double* s1 = partial.data() + t * 2 * C;
      double* s2 = s1 + C;
      if constexpr (std::is_same<scalar_t, float>::value) {
        sums_f32(image + p0 * C, image, C, n, f1.data(), f2.data());
        std::copy(f1.begin(), f1.end(), s1);
        std::copy(f2.begin(), f2.end(), s2);
      } else {
        sums_scalar(image + p0 * C, image, C, n, s1, s2);
      }
    }
  });
  // Per image and channel: the shift (copied: pixel 0 is overwritten by the second pass), the mean's
  // offset from it and 1 / sqrt(var + eps). x - mean is taken as (x - shift) - offset, both small
  // where the mean is large against the spread (a rounded float32 mean would cost ulp(mean) there).
  const size_t BC = static_cast<size_t>(B * C);
  std::vector<scalar_t> shift(BC), offset(BC), rstd(BC);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c) {
      double a1 = 0, a2 = 0;
      for (int64_t k = 0; k < chunks; ++k) {
        const double* s = partial.data() + (b * chunks + k) * 2 * C;
        a1 += s[c];
        a2 += s[C + c];
      }
      const double m = a1 / HW;
      double var = a2 / HW - m * m;
      if (var < 0) var = 0;  // rounding; a NaN (a NaN or an infinity in the channel) stays NaN
      shift[b * C + c] = xp[b * HW * C + c];
      offset[b * C + c] = static_cast<scalar_t>(m);
      rstd[b * C + c] = static_cast<scalar_t>(1.0 / std::sqrt(var + eps));
    }
  const int64_t grain = std::max<int64_t>(1, kApplyGrainElements / C);
  at::parallel_for(0, B * HW, grain, [&](int64_t begin, int64_t end) {
    for (int64_t q = begin; q < end;) {  // split at image boundaries
      const int64_t b = q / HW, stop = std::min(end, (b + 1) * HW);
      scalar_t* rows = xp + q * C;
      const scalar_t* res = residual ? residual + q * C : nullptr;
      const size_t o = static_cast<size_t>(b * C);
      if constexpr (std::is_same<scalar_t, float>::value)
        apply_f32(rows, res, shift.data() + o, offset.data() + o, rstd.data() + o, C, stop - q, relu);
      else
        apply_scalar(rows, res, shift.data() + o, offset.data() + o, rstd.data() + o, C, stop - q, relu);
      q = stop;
    }
  });
}

void instance_norm_cpu(const at::Tensor& x, const c10::optional<at::Tensor>& residual_in, double eps, bool relu) {
  check_args(x, residual_in, eps);
  if (x.numel() == 0) return;
  at::Tensor residual;
  if (residual_in.has_value()) {
    residual = residual_in->contiguous(at::MemoryFormat::ChannelsLast);
    // x is overwritten pixel by pixel: a residual sharing its memory is read from a copy
    if (residual.is_alias_of(x)) residual = residual.clone(at::MemoryFormat::ChannelsLast);
  }
  if (x.scalar_type() == at::kFloat)
    instance_norm_impl<float>(x, residual.defined() ? residual.const_data_ptr<float>() : nullptr, eps, relu);
  else
    instance_norm_impl<double>(x, residual.defined() ? residual.const_data_ptr<double>() : nullptr, eps, relu);
}

void instance_norm_autograd(const at::Tensor& x, const c10::optional<at::Tensor>& residual, double eps, bool relu) {
  refuse_grad({&x}, "instance_norm_");
  if (residual.has_value()) refuse_grad({&*residual}, "instance_norm_");
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("raft_msf::instance_norm_", "")
                             .typed<void(const at::Tensor&, const c10::optional<at::Tensor>&, double, bool)>();
  call_in_place_below_autograd({&x}, [&] { op.call(x, residual, eps, relu); });
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) { m.impl("instance_norm_", &instance_norm_cpu); }

TORCH_LIBRARY_IMPL(raft_msf, Autograd, m) { m.impl("instance_norm_", &instance_norm_autograd); }

}  // namespace raft_msf
