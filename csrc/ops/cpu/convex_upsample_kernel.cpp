// CPU kernels of convex_upsample and its backward (contracts: ../convex_upsample.cpp).
//
// Parallel over the B * h low-resolution rows; each pixel writes its own f x f output block
// per channel (and, in the backward, its own logit gradients; the x gradient is gathered per
// pixel of x in a second pass), so there are no atomics. float32 runs the vectorised forward and
// backward per-pixel pass of isa/convex_upsample_isa.h in the copy of the active ISA (a
// channels-last mask as is, any other as a contiguous one); float64 the scalar loops below on a
// channels-last copy of the mask (std::exp, the same max-subtracted softmax and one division per
// sub-pixel). The x gradient's gather pass is scalar for both.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <tuple>
#include <type_traits>
#include <vector>

#include "checks.h"
#include "isa/convex_upsample_isa.h"
#include "isa/cpu_capability.h"

namespace raft_msf {

namespace isa {
// The widest vector of any ISA copy (AVX-512: 16 floats): the transposed blocks are whole ones.
constexpr int64_t kMaxLanes = 16;

int64_t convex_upsample_logit_stride(const UpsampleProblem& p) {
  return (9 * p.factor * p.factor + kMaxLanes - 1) / kMaxLanes * kMaxLanes;
}

int64_t convex_upsample_scratch_floats(const UpsampleProblem& p) {
  const int64_t per_pixel = p.channels * (9 + p.factor * p.factor);
  return per_pixel + (p.mask_channels_last ? 0 : kUpsampleChunk * convex_upsample_logit_stride(p));
}

int64_t convex_upsample_backward_scratch_floats(const UpsampleProblem& p) {
  const int64_t ff = p.factor * p.factor, nlogits = 9 * ff, QS = convex_upsample_logit_stride(p);
  const int64_t grad_rows = nlogits <= kMaxTransposedLogits ? kUpsampleChunk * QS : nlogits;
  // vals (C, 9), the upstream block (C, ff), the weights (9, ff), the gradient rows, the logit rows
  return p.channels * (9 + ff) + 9 * ff + grad_rows + (p.mask_channels_last ? 0 : kUpsampleChunk * QS);
}
}  // namespace isa

namespace {

constexpr int64_t kNeighbours = 9;
using isa::kMaxTransposedLogits;

// Rows per task: about ATen's grain (32k outputs) of work, at least one row.
int64_t row_grain(int64_t channels, int64_t w, int64_t factor) {
  return std::max<int64_t>(1, 32768 / std::max<int64_t>(1, channels * w * factor * factor));
}

void check_args(const at::Tensor& x, const at::Tensor& mask, int64_t factor) {
  TORCH_CHECK_VALUE(x.dim() == 4, "x must be a 4-D (B, C, h, w) tensor, got ", x.dim(), "-D with shape ", shape_str(x));
  TORCH_CHECK_VALUE(factor >= 1, "factor must be >= 1, got ", factor);
  TORCH_CHECK_VALUE(factor <= 1024, "factor must be <= 1024, got ", factor);
  const int64_t B = x.size(0), h = x.size(2), w = x.size(3), k = kNeighbours * factor * factor;
  TORCH_CHECK_VALUE(mask.dim() == 4 && mask.size(0) == B && mask.size(1) == k && mask.size(2) == h && mask.size(3) == w,
                    "mask must have shape (", B, ", ", k, ", ", h, ", ", w, ") for x of shape ", shape_str(x),
                    ", got ", shape_str(mask));
  TORCH_CHECK_VALUE(x.scalar_type() == at::kFloat || x.scalar_type() == at::kDouble,
                    "x must have dtype float32 or float64, got ", x.scalar_type());
  TORCH_CHECK_VALUE(mask.scalar_type() == x.scalar_type(), "x and mask must have the same dtype, got ",
                    x.scalar_type(), " and ", mask.scalar_type());
  RAFT_MSF_CHECK_CPU(x, "x");
  RAFT_MSF_CHECK_CPU(mask, "mask");
}

// The pixel of x that neighbour offset d (-1, 0, +1) of pixel t reads along a dimension of size n:
// the clamped index with replicate padding, else the index, or -1 outside the map.
inline int64_t neighbour_index(int64_t t, int64_t d, int64_t n, bool replicate) {
  const int64_t u = t + d;
  if (replicate) return std::min(std::max<int64_t>(u, 0), n - 1);
  return (u >= 0 && u < n) ? u : -1;
}

// The float32 kernels' inputs: x (contiguous) and the mask as the ISA copies read it. A
// channels-last mask ((B, h, w, 9 f^2) in memory: a pixel's logits contiguous) is read as is; any
// other layout as a contiguous one, whose rows are transposed per chunk in cache, up to
// kMaxTransposedLogits logits per pixel (factor 21; the per-thread buffer then stays within
// 1 MiB); beyond that the mask is copied channels-last first. chan is the channel table of the
// chunk transpositions (the forward's logits, the backward's logit gradients).
struct Float32Inputs {
  at::Tensor mask;
  std::vector<int32_t> chan;
  isa::UpsampleProblem problem{};

  Float32Inputs(const at::Tensor& x, const at::Tensor& mask_in, int64_t factor, bool replicate) {
    const int64_t nl = kNeighbours * factor * factor;
    const bool transposed = !mask_in.is_contiguous(at::MemoryFormat::ChannelsLast) && nl <= kMaxTransposedLogits;
    mask = transposed ? mask_in.contiguous() : mask_in.contiguous(at::MemoryFormat::ChannelsLast);
    if (nl <= kMaxTransposedLogits)
      for (int64_t k = 0; k < nl; ++k) chan.push_back(static_cast<int32_t>(k));
    problem.x = x.const_data_ptr<float>();
    problem.mask = mask.const_data_ptr<float>();
    problem.mask_channels_last = !transposed;
    problem.chan = chan.data();
    problem.batch = x.size(0);
    problem.channels = x.size(1);
    problem.h = x.size(2);
    problem.w = x.size(3);
    problem.factor = factor;
    problem.replicate = replicate;
  }
  Float32Inputs(const Float32Inputs&) = delete;  // problem points into mask and chan
  Float32Inputs& operator=(const Float32Inputs&) = delete;
};

void forward_f32(const isa::UpsampleProblem& p) {
  const int64_t scratch = isa::convex_upsample_scratch_floats(p);
  at::parallel_for(0, p.batch * p.h, row_grain(p.channels, p.w, p.factor), [&](int64_t begin, int64_t end) {
    std::vector<float> buf(static_cast<size_t>(scratch));
    switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
      case isa::Capability::avx512:
        return isa::avx512::convex_upsample_forward(p, begin, end, buf.data());
      case isa::Capability::avx2:
        return isa::avx2::convex_upsample_forward(p, begin, end, buf.data());
#endif
      default:
        return isa::baseline::convex_upsample_forward(p, begin, end, buf.data());
    }
  });
}

void forward_f64(const double* xp, const double* mp, int64_t B, int64_t C, int64_t h, int64_t w, int64_t f,
                 bool replicate, double* op) {
  const int64_t ff = f * f, W = f * w, plane = f * h * W, hw = h * w;
  at::parallel_for(0, B * h, row_grain(C, w, f), [&](int64_t begin, int64_t end) {
    std::vector<double> vals(static_cast<size_t>(C * kNeighbours)), e(kNeighbours);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / h, y = row - b * h;
      const double* xb = xp + b * C * hw;
      for (int64_t x = 0; x < w; ++x) {
        const double* logits = mp + (row * w + x) * kNeighbours * ff;
        for (int64_t k = 0; k < kNeighbours; ++k) {
          const int64_t yy = neighbour_index(y, k / 3 - 1, h, replicate), xn = neighbour_index(x, k % 3 - 1, w, replicate);
          for (int64_t c = 0; c < C; ++c)
            vals[c * kNeighbours + k] = (yy < 0 || xn < 0) ? 0.0 : xb[c * hw + yy * w + xn];
        }
        for (int64_t s = 0; s < ff; ++s) {
          double m = logits[s];
          for (int64_t k = 1; k < kNeighbours; ++k) m = std::max(m, logits[k * ff + s]);
          double sum = 0;
          for (int64_t k = 0; k < kNeighbours; ++k) sum += e[k] = std::exp(logits[k * ff + s] - m);
          const int64_t i = s / f, j = s - i * f;
          double* o = op + b * C * plane + (f * y + i) * W + f * x + j;
          for (int64_t c = 0; c < C; ++c) {
            double acc = 0;
            for (int64_t k = 0; k < kNeighbours; ++k) acc += e[k] * vals[c * kNeighbours + k];
            o[c * plane] = acc / sum;
          }
        }
      }
    }
  });
}

at::Tensor convex_upsample_cpu(const at::Tensor& x_in, const at::Tensor& mask_in, int64_t factor, bool replicate) {
  check_args(x_in, mask_in, factor);
  const int64_t B = x_in.size(0), C = x_in.size(1), h = x_in.size(2), w = x_in.size(3);
  at::Tensor out = at::empty({B, C, factor * h, factor * w}, x_in.options());
  if (out.numel() == 0) return out;
  const at::Tensor x = x_in.contiguous();
  if (x.scalar_type() == at::kFloat) {
    Float32Inputs in(x, mask_in, factor, replicate);
    in.problem.out = out.mutable_data_ptr<float>();
    forward_f32(in.problem);
  } else {
    const at::Tensor mask = mask_in.contiguous(at::MemoryFormat::ChannelsLast);
    forward_f64(x.const_data_ptr<double>(), mask.const_data_ptr<double>(), B, C, h, w, factor, replicate,
                out.mutable_data_ptr<double>());
  }
  return out;
}


// Per-pixel pass of the backward, scalar (float64): dL/dmask in place and dL/dv into gpatch
// (B, h, w, C, 9), zero on entry. The float32 pass is the ISA copies' convex_upsample_backward_pixels.
template <typename scalar_t>
void backward_pixels_scalar(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& mask_cl, int64_t factor,
                            bool replicate, at::Tensor& grad_mask, scalar_t* gpatch) {
  using acc_t = at::opmath_type<scalar_t>;
  static_assert(std::is_same<acc_t, scalar_t>::value, "the scalar pass accumulates in the input dtype");
  const int64_t B = x.size(0), C = x.size(1), h = x.size(2), w = x.size(3), f = factor, ff = f * f;
  const int64_t nl = kNeighbours * ff, hw = h * w, W = f * w, plane = f * h * W;
  const scalar_t* gp = grad.const_data_ptr<scalar_t>();
  const scalar_t* xp = x.const_data_ptr<scalar_t>();
  const scalar_t* mp = mask_cl.const_data_ptr<scalar_t>();
  scalar_t* gmp = grad_mask.mutable_data_ptr<scalar_t>();
  at::parallel_for(0, B * h, row_grain(C, w, f), [&](int64_t begin, int64_t end) {
    std::vector<acc_t> vals(static_cast<size_t>(C * kNeighbours)), wk(kNeighbours), gw(kNeighbours), g(C);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / h, y = row - b * h;
      for (int64_t xx = 0; xx < w; ++xx) {
        for (int64_t k = 0; k < kNeighbours; ++k) {
          const int64_t yy = neighbour_index(y, k / 3 - 1, h, replicate), xn = neighbour_index(xx, k % 3 - 1, w, replicate);
          for (int64_t c = 0; c < C; ++c)
            vals[c * kNeighbours + k] = (yy < 0 || xn < 0) ? acc_t(0) : static_cast<acc_t>(xp[(b * C + c) * hw + yy * w + xn]);
        }
        const scalar_t* logits = mp + (row * w + xx) * nl;
        scalar_t* gpt = gpatch + (row * w + xx) * C * kNeighbours;
        for (int64_t sub = 0; sub < ff; ++sub) {
          const int64_t i = sub / f, j = sub - i * f;
          for (int64_t c = 0; c < C; ++c) g[c] = static_cast<acc_t>(gp[(b * C + c) * plane + (f * y + i) * W + f * xx + j]);
          acc_t m = static_cast<acc_t>(logits[sub]);
          for (int64_t k = 1; k < kNeighbours; ++k) m = std::max(m, static_cast<acc_t>(logits[k * ff + sub]));
          acc_t sum = 0;
          for (int64_t k = 0; k < kNeighbours; ++k) sum += wk[k] = std::exp(static_cast<acc_t>(logits[k * ff + sub]) - m);
          acc_t dot = 0;
          for (int64_t k = 0; k < kNeighbours; ++k) {
            wk[k] /= sum;
            acc_t acc = 0;
            for (int64_t c = 0; c < C; ++c) acc += g[c] * vals[c * kNeighbours + k];
            gw[k] = acc;
            dot += wk[k] * acc;
          }
          for (int64_t k = 0; k < kNeighbours; ++k) {
            gmp[(b * nl + k * ff + sub) * hw + y * w + xx] = static_cast<scalar_t>(wk[k] * (gw[k] - dot));
            for (int64_t c = 0; c < C; ++c) gpt[c * kNeighbours + k] += g[c] * wk[k];
          }
        }
      }
    }
  });
}

// Per-pixel pass of the float32 backward in the copy of the active ISA.
void backward_pixels_f32(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& mask_in, int64_t factor,
                         bool replicate, at::Tensor& grad_mask, float* gpatch) {
  Float32Inputs in(x, mask_in, factor, replicate);
  isa::UpsampleBackwardProblem bp{};
  bp.fwd = in.problem;
  const isa::UpsampleProblem& p = bp.fwd;
  bp.grad = grad.const_data_ptr<float>();
  bp.grad_mask = grad_mask.mutable_data_ptr<float>();
  bp.gpatch = gpatch;
  const int64_t scratch = isa::convex_upsample_backward_scratch_floats(p);
  at::parallel_for(0, p.batch * p.h, row_grain(p.channels, p.w, factor), [&](int64_t begin, int64_t end) {
    std::vector<float> buf(static_cast<size_t>(scratch));
    switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
      case isa::Capability::avx512:
        return isa::avx512::convex_upsample_backward_pixels(bp, begin, end, buf.data());
      case isa::Capability::avx2:
        return isa::avx2::convex_upsample_backward_pixels(bp, begin, end, buf.data());
#endif
      default:
        return isa::baseline::convex_upsample_backward_pixels(bp, begin, end, buf.data());
    }
  });
}

// dL/dx from gpatch: every (pixel, neighbour) that reads x's pixel (yy, xx), gathered in a fixed order.
template <typename scalar_t>
void gather_x_grad(const scalar_t* gpatch, int64_t B, int64_t C, int64_t h, int64_t w, bool replicate,
                   scalar_t* gxp) {
  const int64_t hw = h * w;
  at::parallel_for(0, B * h, row_grain(C, w, 1), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / h, yy = row - b * h;
      for (int64_t xx = 0; xx < w; ++xx) {
        if (yy >= 1 && yy + 1 < h && xx >= 1 && xx + 1 < w) {
          // inside the border: read exactly by its 8 neighbours and itself, each through the
          // opposite offset (no clamped reference reaches it); the general loop's order
          for (int64_t c = 0; c < C; ++c) {
            scalar_t acc = 0;
            for (int64_t dy = -1; dy <= 1; ++dy)
              for (int64_t dx = -1; dx <= 1; ++dx)
                acc += gpatch[(((b * h + yy + dy) * w + xx + dx) * C + c) * kNeighbours + (1 - dy) * 3 + (1 - dx)];
            gxp[(b * C + c) * hw + yy * w + xx] = acc;
          }
          continue;
        }
        for (int64_t c = 0; c < C; ++c) {
          scalar_t acc = 0;
          for (int64_t y = std::max<int64_t>(yy - 1, 0); y <= std::min(yy + 1, h - 1); ++y)
            for (int64_t ky = 0; ky < 3; ++ky) {
              if (neighbour_index(y, ky - 1, h, replicate) != yy) continue;
              for (int64_t x0 = std::max<int64_t>(xx - 1, 0); x0 <= std::min(xx + 1, w - 1); ++x0)
                for (int64_t kx = 0; kx < 3; ++kx)
                  if (neighbour_index(x0, kx - 1, w, replicate) == xx)
                    acc += gpatch[(((b * h + y) * w + x0) * C + c) * kNeighbours + ky * 3 + kx];
            }
          gxp[(b * C + c) * hw + yy * w + xx] = acc;
        }
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> convex_upsample_backward_cpu(const at::Tensor& grad_in, const at::Tensor& x_in,
                                                                const at::Tensor& mask_in, int64_t factor,
                                                                bool replicate) {
  check_args(x_in, mask_in, factor);
  const int64_t B = x_in.size(0), C = x_in.size(1), h = x_in.size(2), w = x_in.size(3);
  TORCH_CHECK_VALUE(grad_in.dim() == 4 && grad_in.size(0) == B && grad_in.size(1) == C &&
                        grad_in.size(2) == factor * h && grad_in.size(3) == factor * w,
                    "grad must have shape (", B, ", ", C, ", ", factor * h, ", ", factor * w, "), got ", shape_str(grad_in));
  TORCH_CHECK_VALUE(grad_in.scalar_type() == x_in.scalar_type(), "grad and x must have the same dtype, got ",
                    grad_in.scalar_type(), " and ", x_in.scalar_type());
  if (grad_in.numel() == 0)  // no output: nothing depends on x or the mask
    return {at::zeros(x_in.sizes(), x_in.options()), at::zeros(mask_in.sizes(), mask_in.options())};
  // both written in full below
  at::Tensor grad_x = at::empty(x_in.sizes(), x_in.options());
  at::Tensor grad_mask = at::empty(mask_in.sizes(), mask_in.options());
  const at::Tensor grad = grad_in.contiguous(), x = x_in.contiguous();
  // dL/dv per pixel of the grid, channel and neighbour: (B, h, w, C, 9); the float32 pass writes
  // it in full, the scalar one accumulates into it
  const bool f32 = x.scalar_type() == at::kFloat;
  at::Tensor gpatch = f32 ? at::empty({B, h, w, C, kNeighbours}, x.options())
                          : at::zeros({B, h, w, C, kNeighbours}, x.options());
  if (f32) {
    backward_pixels_f32(grad, x, mask_in, factor, replicate, grad_mask, gpatch.mutable_data_ptr<float>());
  } else {
    backward_pixels_scalar<double>(grad, x, mask_in.contiguous(at::MemoryFormat::ChannelsLast), factor, replicate,
                                   grad_mask, gpatch.mutable_data_ptr<double>());
  }
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "convex_upsample_backward_cpu", [&] {
    gather_x_grad<scalar_t>(gpatch.const_data_ptr<scalar_t>(), B, C, h, w, replicate, grad_x.mutable_data_ptr<scalar_t>());
  });
  return {grad_x, grad_mask};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("convex_upsample", &convex_upsample_cpu);
  m.impl("_convex_upsample_backward", &convex_upsample_backward_cpu);
}

}  // namespace raft_msf
