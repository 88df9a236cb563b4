// One ISA copy of instance_norm_'s float32 passes (instance_norm_isa.h). CMake compiles this
// file once per capability with RAFT_MSF_ISA_NS set to its namespace and that ISA's flags.
#include <cstdint>

#include "ops/cpu/isa/instance_norm_isa.h"
#include "ops/cpu/isa/vec.h"

#ifndef RAFT_MSF_ISA_NS
#error "RAFT_MSF_ISA_NS must name the ISA namespace (set by CMakeLists.txt)"
#endif

namespace raft_msf {
namespace isa {
namespace RAFT_MSF_ISA_NS {

namespace {
constexpr int kLanes = Vec::kLanes;

// ReLU that keeps NaN: vmax returns its second operand where either lane is NaN.
inline Vec relu(Vec v) { return vmax(Vec::zero(), v); }
}  // namespace

void instance_norm_sums(const float* x, const float* shift, int64_t channels, int64_t pixels, float* s1,
                        float* s2) {
  // Channel block outer, pixels inner: the accumulators stay in registers, the chunk's rows in cache.
  for (int64_t c0 = 0; c0 < channels; c0 += kLanes) {
    const int n = static_cast<int>(channels - c0 < kLanes ? channels - c0 : kLanes);
    const Vec s = load_lanes(shift + c0, n);
    Vec a1 = Vec::zero(), a2 = Vec::zero();
    const float* p = x + c0;
    for (int64_t i = 0; i < pixels; ++i, p += channels) {
      const Vec d = load_lanes(p, n) - s;
      a1 = a1 + d;
      a2 = fmadd(d, d, a2);  // fused on AVX2 / AVX-512, a multiply and an add in the baseline copy
    }
    a1.store(s1 + c0, n);
    a2.store(s2 + c0, n);
  }
}

void instance_norm_apply(float* x, const float* residual, const float* shift, const float* offset, const float* rstd,
                         int64_t channels, int64_t pixels, bool relu_on) {
  for (int64_t i = 0; i < pixels; ++i) {
    float* row = x + i * channels;
    const float* res = residual ? residual + i * channels : nullptr;
    for (int64_t c0 = 0; c0 < channels; c0 += kLanes) {
      const int n = static_cast<int>(channels - c0 < kLanes ? channels - c0 : kLanes);
      Vec y = ((load_lanes(row + c0, n) - load_lanes(shift + c0, n)) - load_lanes(offset + c0, n)) * load_lanes(rstd + c0, n);
      if (relu_on) y = relu(y);
      if (res) {
        y = y + load_lanes(res + c0, n);
        if (relu_on) y = relu(y);
      }
      store_lanes(row + c0, n, y);
    }
  }
}

}  // namespace RAFT_MSF_ISA_NS
}  // namespace isa
}  // namespace raft_msf
