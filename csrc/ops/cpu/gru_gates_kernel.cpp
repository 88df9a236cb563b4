// CPU kernels of gru_gates_ and gru_update_ (contracts: ../gru_gates.cpp).
//
// Both are one pass over the pixels, parallel over them; float32 runs the vectorised rows of
// isa/gru_gates_isa.h in the copy of the active ISA, float64 the scalar loops below.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>

#include "checks.h"
#include "inference_only.h"
#include "isa/cpu_capability.h"
#include "isa/gru_gates_isa.h"

namespace raft_msf {
namespace {

// Elements per task (about ATen's grain).
constexpr int64_t kGrainElements = 32768;

void check_map(const at::Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.dim() == 4, name, " must be a 4-D (B, C, H, W) tensor, got ", t.dim(), "-D with shape ",
                    shape_str(t));
  TORCH_CHECK_VALUE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, name,
                    " must have dtype float32 or float64, got ", t.scalar_type());
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor, got device ", t.device());
}

// The channels of a pixel contiguous and the pixels one stride apart (dense channels-last, or a
// channel slice of such a map): returns that stride.
int64_t pixel_stride(const at::Tensor& t, const char* name) {
  const int64_t B = t.size(0), C = t.size(1), H = t.size(2), W = t.size(3);
  // the stride of a dimension of size 1 is arbitrary: take the first one of size > 1
  const int64_t p = W > 1 ? t.stride(3) : H > 1 ? t.stride(2) : B > 1 ? t.stride(0) / std::max<int64_t>(1, H * W) : C;
  const bool ok = (C == 1 || t.stride(1) == 1) && p >= C && (W == 1 || t.stride(3) == p) &&
                  (H == 1 || t.stride(2) == W * p) && (B == 1 || t.stride(0) == H * W * p);
  TORCH_CHECK_VALUE(ok, name, " must be channels-last (a pixel's channels contiguous, the pixels evenly spaced), "
                    "got shape ", shape_str(t), " with strides ", t.strides());
  return p;
}

void check_same(const at::Tensor& a, const at::Tensor& b, const char* na, const char* nb) {
  TORCH_CHECK_VALUE(a.size(0) == b.size(0) && a.size(2) == b.size(2) && a.size(3) == b.size(3), na, " and ", nb,
                    " must have the same B, H, W, got ", shape_str(a), " and ", shape_str(b));
  TORCH_CHECK_VALUE(a.scalar_type() == b.scalar_type(), na, " and ", nb, " must have the same dtype, got ",
                    a.scalar_type(), " and ", b.scalar_type());
}

template <typename T>
T sigmoid(T v) {
  return T(1) / (T(1) + std::exp(-v));
}

void gru_gates_cpu(const at::Tensor& zr, const at::Tensor& x, int64_t hidden) {
  check_map(zr, "zr");
  check_map(x, "x");
  check_same(zr, x, "zr", "x");
  TORCH_CHECK_VALUE(hidden >= 1 && zr.size(1) == 2 * hidden, "zr must have 2 * hidden = ", 2 * hidden,
                    " channels (hidden >= 1), got shape ", shape_str(zr));
  TORCH_CHECK_VALUE(x.size(1) >= hidden, "x must have at least hidden = ", hidden, " channels, got shape ",
                    shape_str(x));
  TORCH_CHECK_VALUE(zr.is_contiguous(at::MemoryFormat::ChannelsLast), "zr must be a dense channels-last tensor, got "
                    "strides ", zr.strides());
  TORCH_CHECK_VALUE(x.is_contiguous(at::MemoryFormat::ChannelsLast), "x must be a dense channels-last tensor, got "
                    "strides ", x.strides());
  TORCH_CHECK_VALUE(!zr.is_alias_of(x), "zr and x must not share memory");
  const int64_t N = zr.size(0) * zr.size(2) * zr.size(3), xs = x.size(1);
  if (N == 0) return;
  const int64_t grain = std::max<int64_t>(1, kGrainElements / (2 * hidden));
  if (zr.scalar_type() == at::kFloat) {
    float* g = zr.mutable_data_ptr<float>();
    float* xp = x.mutable_data_ptr<float>();
    at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
      float* gb = g + begin * 2 * hidden;
      float* xb = xp + begin * xs;
      switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
        case isa::Capability::avx512:
          return isa::avx512::gru_gates_rows(gb, xb, xs, hidden, end - begin);
        case isa::Capability::avx2:
          return isa::avx2::gru_gates_rows(gb, xb, xs, hidden, end - begin);
#endif
        default:
          return isa::baseline::gru_gates_rows(gb, xb, xs, hidden, end - begin);
      }
    });
    return;
  }
  double* g = zr.mutable_data_ptr<double>();
  double* xp = x.mutable_data_ptr<double>();
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      double* gp = g + p * 2 * hidden;
      for (int64_t c = 0; c < 2 * hidden; ++c) gp[c] = sigmoid(gp[c]);
      for (int64_t c = 0; c < hidden; ++c) xp[p * xs + c] *= gp[hidden + c];
    }
  });
}

void gru_update_cpu(const at::Tensor& q, const at::Tensor& h, const at::Tensor& z) {
  check_map(q, "q");
  check_map(h, "h");
  check_map(z, "z");
  TORCH_CHECK_VALUE(h.sizes() == q.sizes() && z.sizes() == q.sizes(), "q, h and z must have the same shape, got ",
                    shape_str(q), ", ", shape_str(h), " and ", shape_str(z));
  check_same(q, h, "q", "h");
  check_same(q, z, "q", "z");
  TORCH_CHECK_VALUE(q.is_contiguous(at::MemoryFormat::ChannelsLast), "q must be a dense channels-last tensor, got "
                    "strides ", q.strides());
  TORCH_CHECK_VALUE(!q.is_alias_of(h) && !q.is_alias_of(z), "q must not share memory with h or z");
  const int64_t C = q.size(1), N = q.size(0) * q.size(2) * q.size(3);
  if (N == 0 || C == 0) return;
  const int64_t hs = pixel_stride(h, "h"), zs = pixel_stride(z, "z");
  const int64_t grain = std::max<int64_t>(1, kGrainElements / C);
  if (q.scalar_type() == at::kFloat) {
    float* qp = q.mutable_data_ptr<float>();
    const float* hp = h.const_data_ptr<float>();
    const float* zp = z.const_data_ptr<float>();
    at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
      float* qb = qp + begin * C;
      const float* hb = hp + begin * hs;
      const float* zb = zp + begin * zs;
      switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
        case isa::Capability::avx512:
          return isa::avx512::gru_update_rows(qb, hb, hs, zb, zs, C, end - begin);
        case isa::Capability::avx2:
          return isa::avx2::gru_update_rows(qb, hb, hs, zb, zs, C, end - begin);
#endif
        default:
          return isa::baseline::gru_update_rows(qb, hb, hs, zb, zs, C, end - begin);
      }
    });
    return;
  }
  double* qp = q.mutable_data_ptr<double>();
  const double* hp = h.const_data_ptr<double>();
  const double* zp = z.const_data_ptr<double>();
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p)
      for (int64_t c = 0; c < C; ++c) {
        const double hv = hp[p * hs + c];
        qp[p * C + c] = hv + zp[p * zs + c] * (std::tanh(qp[p * C + c]) - hv);
      }
  });
}

void gru_gates_autograd(const at::Tensor& zr, const at::Tensor& x, int64_t hidden) {
  refuse_grad({&zr, &x}, "gru_gates_");
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("raft_msf::gru_gates_", "")
                             .typed<void(const at::Tensor&, const at::Tensor&, int64_t)>();
  call_in_place_below_autograd({&zr, &x}, [&] { op.call(zr, x, hidden); });
}

void gru_update_autograd(const at::Tensor& q, const at::Tensor& h, const at::Tensor& z) {
  refuse_grad({&q, &h, &z}, "gru_update_");
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("raft_msf::gru_update_", "")
                             .typed<void(const at::Tensor&, const at::Tensor&, const at::Tensor&)>();
  call_in_place_below_autograd({&q}, [&] { op.call(q, h, z); });
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("gru_gates_", &gru_gates_cpu);
  m.impl("gru_update_", &gru_update_cpu);
}

TORCH_LIBRARY_IMPL(raft_msf, Autograd, m) {
  m.impl("gru_gates_", &gru_gates_autograd);
  m.impl("gru_update_", &gru_update_autograd);
}

}  // namespace raft_msf
