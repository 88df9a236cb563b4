// One ISA copy of the GRU gate passes (gru_gates_isa.h). CMake compiles this file once per
// capability with RAFT_MSF_ISA_NS set to its namespace and that ISA's flags.
#include <cstdint>

#include "ops/cpu/isa/gru_gates_isa.h"
#include "ops/cpu/isa/vec.h"

#ifndef RAFT_MSF_ISA_NS
#error "RAFT_MSF_ISA_NS must name the ISA namespace (set by CMakeLists.txt)"
#endif

namespace raft_msf {
namespace isa {
namespace RAFT_MSF_ISA_NS {

namespace {
constexpr int kLanes = Vec::kLanes;

inline int lanes(int64_t c0, int64_t n) { return static_cast<int>(n - c0 < kLanes ? n - c0 : kLanes); }
inline Vec sigmoid(Vec x) { return Vec::set1(1.f) / (Vec::set1(1.f) + vexp(Vec::zero() - x)); }
}  // namespace

void gru_gates_rows(float* zr, float* x, int64_t x_stride, int64_t hidden, int64_t pixels) {
  const int64_t zr_stride = 2 * hidden;
  for (int64_t p = 0; p < pixels; ++p) {
    float* g = zr + p * zr_stride;
    float* xh = x + p * x_stride;
    for (int64_t c0 = 0; c0 < hidden; c0 += kLanes) {  // z
      const int n = lanes(c0, hidden);
      store_lanes(g + c0, n, sigmoid(load_lanes(g + c0, n)));
    }
    for (int64_t c0 = 0; c0 < hidden; c0 += kLanes) {  // r, and x's hidden part times r
      const int n = lanes(c0, hidden);
      const Vec r = sigmoid(load_lanes(g + hidden + c0, n));
      store_lanes(g + hidden + c0, n, r);
      store_lanes(xh + c0, n, load_lanes(xh + c0, n) * r);
    }
  }
}

void gru_update_rows(float* q, const float* h, int64_t h_stride, const float* z, int64_t z_stride, int64_t hidden,
                     int64_t pixels) {
  for (int64_t p = 0; p < pixels; ++p) {
    float* qp = q + p * hidden;
    const float* hp = h + p * h_stride;
    const float* zp = z + p * z_stride;
    for (int64_t c0 = 0; c0 < hidden; c0 += kLanes) {
      const int n = lanes(c0, hidden);
      const Vec t = Vec::set1(2.f) * sigmoid(Vec::set1(2.f) * load_lanes(qp + c0, n)) - Vec::set1(1.f);  // tanh
      const Vec hv = load_lanes(hp + c0, n);
      store_lanes(qp + c0, n, fmadd(load_lanes(zp + c0, n), t - hv, hv));  // h + z (t - h)
    }
  }
}

}  // namespace RAFT_MSF_ISA_NS
}  // namespace isa
}  // namespace raft_msf
