// CPU kernels of corr1d_lookup and _corr1d_lookup_backward (contracts: ../corr1d_ops.h).
//
// Parallel over the B*H*W1 query pixels: each query owns its pyramid rows, its output column
// and its coords gradient, so there are no atomics and the results do not depend on the thread
// count. Each level reads its K+1 lattice points once (corr1d_kernel_common.h). float32 runs
// the vectorised forward of isa/corr1d_lookup_isa.h in the copy of the active ISA.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <vector>

#include "checks.h"
#include "corr1d_kernel_common.h"
#include "isa/corr1d_lookup_isa.h"
#include "isa/cpu_capability.h"

namespace raft_msf {

namespace isa {

namespace {
// The widest vector of any ISA copy (AVX-512: 16 floats): buffer rows and blocks are whole ones.
constexpr int64_t kMaxLanes = 16;
// A tile's buffer kept within ~32 KiB (L1); at most 64 queries per tile.
constexpr int64_t kBufferFloats = 8192, kMaxTile = 64;
int64_t round_up(int64_t x, int64_t m) { return (x + m - 1) / m * m; }
}  // namespace

int64_t lookup1d_query_stride(int64_t radius) { return round_up(2 * radius + 1, kMaxLanes); }

int64_t lookup1d_tile_size(int64_t radius) {
  return std::max<int64_t>(1, std::min<int64_t>(kMaxTile, kBufferFloats / lookup1d_query_stride(radius)));
}

int64_t lookup1d_buffer_rows(const Lookup1DProblem& p) { return round_up(p.tile, kMaxLanes); }

int64_t lookup1d_scratch_floats(const Lookup1DProblem& p) {
  return (lookup1d_buffer_rows(p) + 1) * lookup1d_query_stride(p.radius);  // the buffer, then the channel table
}

int64_t lookup1d_num_tiles(const Lookup1DProblem& p) { return p.batch * ((p.hw1 + p.tile - 1) / p.tile); }

}  // namespace isa

namespace {

void lookup1d_forward_f32(const isa::Lookup1DProblem& p) {
  const int64_t scratch = isa::lookup1d_scratch_floats(p);
  at::parallel_for(0, isa::lookup1d_num_tiles(p), 1, [&](int64_t begin, int64_t end) {
    std::vector<float> buf(static_cast<size_t>(scratch));
    switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
      case isa::Capability::avx512:
        return isa::avx512::lookup1d_forward(p, begin, end, buf.data());
      case isa::Capability::avx2:
        return isa::avx2::lookup1d_forward(p, begin, end, buf.data());
#endif
      default:
        return isa::baseline::lookup1d_forward(p, begin, end, buf.data());
    }
  });
}

void check_lookup_args(at::TensorList pyramid, const at::Tensor& coords, int64_t radius) {
  RAFT_MSF_CHECK_DIM(coords, 4, "coords", "(B, 1 or 2, H, W1)");
  TORCH_CHECK(!pyramid.empty(), "pyramid must hold at least one level, got an empty list");
  TORCH_CHECK(pyramid.size() <= 16, "pyramid must hold at most 16 levels, got ", pyramid.size());
  corr1d::check_coords(coords, pyramid[0], "pyramid[0]");
  corr1d::check_radius(radius);
  const int64_t N = coords.size(0) * coords.size(2) * coords.size(3);
  for (size_t l = 0; l < pyramid.size(); ++l) {
    const at::Tensor& t = pyramid[l];
    TORCH_CHECK(t.dim() == 2, "pyramid[", l, "] must be a 2-D (B*H*W1, W2 >> l) tensor, got ", t.dim(),
                "-D with shape ", shape_str(t));
    TORCH_CHECK(t.size(0) == N, "pyramid[", l, "] must have first dim B*H*W1 = ", N, " (from coords ",
                shape_str(coords), "), got shape ", shape_str(t));
    TORCH_CHECK(t.size(1) >= 1, "pyramid[", l, "] must have a non-empty target dim, got shape ", shape_str(t));
    TORCH_CHECK(t.scalar_type() == coords.scalar_type(), "pyramid[", l,
                "] and coords must have the same dtype, got ", t.scalar_type(), " and ", coords.scalar_type());
    RAFT_MSF_CHECK_CPU(t, "pyramid level");
  }
}

at::Tensor corr1d_lookup_cpu(at::TensorList pyramid, const at::Tensor& coords_in, int64_t radius) {
  check_lookup_args(pyramid, coords_in, radius);
  const int64_t B = coords_in.size(0), CC = coords_in.size(1), H = coords_in.size(2), W1 = coords_in.size(3);
  const int64_t L = static_cast<int64_t>(pyramid.size());
  const int64_t K = 2 * radius + 1, K1 = K + 1, HW1 = H * W1, N = B * HW1;
  at::Tensor out = corr::empty_big({B, L * K, H, W1}, coords_in.options());
  if (out.numel() == 0) return out;
  const at::Tensor coords = coords_in.contiguous();
  std::vector<at::Tensor> levels;
  std::vector<int64_t> ws;
  for (const auto& t : pyramid) {
    levels.push_back(t.contiguous());
    ws.push_back(t.size(1));
  }
  if (coords.scalar_type() == at::kFloat) {
    std::vector<const float*> lp;
    for (auto& t : levels) lp.push_back(t.const_data_ptr<float>());
    isa::Lookup1DProblem p{};
    p.levels = lp.data();
    p.ws = ws.data();
    p.num_levels = L;
    p.coords = coords.const_data_ptr<float>();
    p.cc = CC;
    p.batch = B;
    p.hw1 = HW1;
    p.radius = radius;
    p.tile = isa::lookup1d_tile_size(radius);
    p.out = out.mutable_data_ptr<float>();
    lookup1d_forward_f32(p);
    return out;
  }
  AT_DISPATCH_FLOATING_TYPES(coords.scalar_type(), "corr1d_lookup_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    std::vector<const scalar_t*> lp;
    for (auto& t : levels) lp.push_back(t.const_data_ptr<scalar_t>());
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    // ~32k output elements per chunk (ATen's GRAIN_SIZE): small lookups stay on one thread.
    const int64_t grain = std::max<int64_t>(1, 32768 / (L * K));
    at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> v(K1);
      std::vector<const scalar_t*> rows(L);
      for (int64_t n = begin; n < end; ++n) {
        const int64_t b = n / HW1, p = n - b * HW1;
        for (int64_t l = 0; l < L; ++l) rows[l] = lp[l] + n * ws[l];
        corr1d::lookup_query(rows.data(), ws.data(), L, static_cast<acc_t>(cp[b * CC * HW1 + p]), radius,
                             op + b * L * K * HW1 + p, HW1, v.data());
      }
    });
  });
  return out;
}

std::tuple<std::vector<at::Tensor>, at::Tensor> corr1d_lookup_backward_cpu(const at::Tensor& grad_in,
                                                                           at::TensorList pyramid,
                                                                           const at::Tensor& coords_in, int64_t radius,
                                                                           bool need_pyramid, bool need_coords) {
  check_lookup_args(pyramid, coords_in, radius);
  const int64_t B = coords_in.size(0), CC = coords_in.size(1), H = coords_in.size(2), W1 = coords_in.size(3);
  const int64_t L = static_cast<int64_t>(pyramid.size());
  const int64_t K = 2 * radius + 1, K1 = K + 1, HW1 = H * W1, N = B * HW1;
  RAFT_MSF_CHECK_DIM(grad_in, 4, "grad", "(B, L*K, H, W1)");
  TORCH_CHECK(grad_in.size(0) == B && grad_in.size(1) == L * K && grad_in.size(2) == H && grad_in.size(3) == W1,
              "grad must have shape (", B, ", ", L * K, ", ", H, ", ", W1, "), got ", shape_str(grad_in));
  RAFT_MSF_CHECK_SAME_DTYPE(grad_in, coords_in, "grad", "coords");
  std::vector<at::Tensor> glevels;
  if (need_pyramid)
    for (const auto& t : pyramid) glevels.push_back(corr::empty_big(t.sizes(), t.options()));
  at::Tensor gcoords = at::zeros_like(coords_in, at::MemoryFormat::Contiguous);
  if (N == 0 || (!need_pyramid && !need_coords)) return {glevels, gcoords};
  const at::Tensor coords = coords_in.contiguous();
  const at::Tensor grad = grad_in.contiguous();
  std::vector<at::Tensor> levels;
  std::vector<int64_t> ws;
  for (const auto& t : pyramid) {
    levels.push_back(need_coords ? t.contiguous() : t);
    ws.push_back(t.size(1));
  }
  AT_DISPATCH_FLOATING_TYPES(coords.scalar_type(), "corr1d_lookup_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    std::vector<const scalar_t*> lp;
    std::vector<scalar_t*> gl;
    if (need_coords)
      for (auto& t : levels) lp.push_back(t.const_data_ptr<scalar_t>());
    for (auto& t : glevels) gl.push_back(t.mutable_data_ptr<scalar_t>());
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    const scalar_t* gp = grad.const_data_ptr<scalar_t>();
    scalar_t* gcp = gcoords.mutable_data_ptr<scalar_t>();
    int64_t row_elems = 0;
    for (int64_t w : ws) row_elems += w;
    const int64_t grain = std::max<int64_t>(1, 32768 / (L * K + (need_pyramid ? row_elems : 0)));
    at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> g(K1), v(K1);
      for (int64_t n = begin; n < end; ++n) {
        const int64_t b = n / HW1, p = n - b * HW1;
        const acc_t x = static_cast<acc_t>(cp[b * CC * HW1 + p]);
        const scalar_t* grad_n = gp + b * L * K * HW1 + p;
        acc_t gx_total = 0;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t w = ws[l];
          scalar_t* grow = need_pyramid ? gl[l] + n * w : nullptr;
          if (need_pyramid) std::memset(grow, 0, sizeof(scalar_t) * w);
          const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
          const auto win = corr1d::make_window<acc_t>(x * inv, w, radius);
          if (!win.active) continue;
          const scalar_t* G = grad_n + l * K * HW1;
          if (need_pyramid && corr1d::scatter_window(G, HW1, win, K, g.data())) {
            int64_t lo, hi;
            corr::lattice_range(win.x0, w, K1, lo, hi);
            for (int64_t i = lo; i < hi; ++i) grow[win.x0 + i] = static_cast<scalar_t>(g[i]);
          }
          if (need_coords) {
            corr1d::read_lattice(lp[l] + n * w, w, win, K1, v.data());
            gx_total += corr1d::window_coords_grad(G, HW1, v.data(), K) * inv;
          }
        }
        if (need_coords) gcp[b * CC * HW1 + p] = static_cast<scalar_t>(gx_total);
      }
    });
  });
  return {glevels, gcoords};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr1d_lookup", &corr1d_lookup_cpu);
  m.impl("_corr1d_lookup_backward", &corr1d_lookup_backward_cpu);
}

}  // namespace raft_msf
