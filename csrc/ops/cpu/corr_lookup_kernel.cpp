// CPU kernels of corr_lookup, _corr_lookup_backward and _corr_lookup_fused (contracts: ../corr_ops.h).
//
// Parallel over the B*H1*W1 query pixels: each query owns its pyramid row, its output
// column and its coords gradient, so there are no atomics and the results do not depend on
// the thread count. Each level reads the (K+1)^2 lattice once (corr_kernel_common.h).
// float32 runs the vectorised tiles of isa/corr_lookup_isa.h in the copy of the active ISA
// (isa/cpu_capability.h); float64 runs the scalar templates below.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <vector>

#include "checks.h"
#include "corr_checks.h"
#include "corr_kernel_common.h"
#include "isa/corr_lookup_isa.h"
#include "isa/cpu_capability.h"

namespace raft_msf {

namespace isa {

// The widest vector of any ISA copy (AVX-512: 16 floats): buffer rows and blocks are whole ones.
constexpr int64_t kMaxLanes = 16;

int64_t round_up(int64_t x, int64_t m) { return (x + m - 1) / m * m; }

int64_t lookup_query_stride(int64_t radius) {
  const int64_t K = 2 * radius + 1;
  return round_up(K * (K + 2), kMaxLanes);
}

int64_t lookup_tile_size(int64_t radius) {
  // A tile's buffer (tile x query stride floats) kept within ~32 KiB (L1); up to 64 pixels,
  // so each channel's run is 4 whole cache lines of the output.
  constexpr int64_t kBufferFloats = 8192;
  return std::max<int64_t>(1, std::min<int64_t>(kLookupMaxTile, kBufferFloats / lookup_query_stride(radius)));
}

int64_t lookup_num_tiles(const LookupProblem& p) { return p.batch * ((p.hw1 + p.tile - 1) / p.tile); }

int64_t lookup_buffer_rows(const LookupProblem& p) { return round_up(p.tile, kMaxLanes); }

int64_t lookup_scratch_floats(const LookupProblem& p) {
  // the buffer, then two int32 channel tables of one query stride each
  return lookup_buffer_rows(p) * lookup_query_stride(p.radius) + 2 * lookup_query_stride(p.radius);
}

}  // namespace isa

namespace {

// Runs fn(begin, end, scratch) over the problem's tiles in parallel, each chunk with its own scratch.
template <typename Fn>
void for_each_tile_chunk(const isa::LookupProblem& p, int64_t tiles_per_grain, const Fn& fn) {
  const int64_t scratch = isa::lookup_scratch_floats(p);
  at::parallel_for(0, isa::lookup_num_tiles(p), tiles_per_grain, [&](int64_t begin, int64_t end) {
    std::vector<float> buf(static_cast<size_t>(scratch));
    fn(begin, end, buf.data());
  });
}

void lookup_forward_f32(const isa::LookupProblem& p) {
  const auto run = [&](int64_t begin, int64_t end, float* scratch) {
    switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
      case isa::Capability::avx512:
        return isa::avx512::lookup_forward(p, begin, end, scratch);
      case isa::Capability::avx2:
        return isa::avx2::lookup_forward(p, begin, end, scratch);
#endif
      default:
        return isa::baseline::lookup_forward(p, begin, end, scratch);
    }
  };
  for_each_tile_chunk(p, 1, run);
}

void lookup_backward_f32(const isa::LookupProblem& p) {
  const auto run = [&](int64_t begin, int64_t end, float* scratch) {
    switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
      case isa::Capability::avx512:
        return isa::avx512::lookup_backward(p, begin, end, scratch);
      case isa::Capability::avx2:
        return isa::avx2::lookup_backward(p, begin, end, scratch);
#endif
      default:
        return isa::baseline::lookup_backward(p, begin, end, scratch);
    }
  };
  for_each_tile_chunk(p, 1, run);
}

// The float32 problem of a lookup: contiguous levels (and level gradients) in `levels`.
isa::LookupProblem make_problem(const std::vector<isa::LookupLevel>& levels, const at::Tensor& coords, int64_t radius) {
  isa::LookupProblem p{};
  p.levels = levels.data();
  p.num_levels = static_cast<int64_t>(levels.size());
  p.coords = coords.const_data_ptr<float>();
  p.batch = coords.size(0);
  p.hw1 = coords.size(2) * coords.size(3);
  p.radius = radius;
  p.tile = isa::lookup_tile_size(radius);
  return p;
}

void check_lookup_args(at::TensorList pyramid, const at::Tensor& coords, int64_t radius) {
  RAFT_MSF_CHECK_DIM(coords, 4, "coords", "(B, 2, H1, W1)");
  RAFT_MSF_CHECK_SIZE(coords, 1, 2, "coords", "size(1) (x, y)");
  RAFT_MSF_CHECK_FLOATING(coords, "coords");
  RAFT_MSF_CHECK_CPU(coords, "coords");
  TORCH_CHECK(radius >= 0, "radius must be >= 0, got ", radius);
  TORCH_CHECK(radius <= 64, "radius must be <= 64, got ", radius);
  TORCH_CHECK(!pyramid.empty(), "pyramid must hold at least one level, got an empty list");
  TORCH_CHECK(pyramid.size() <= 16, "pyramid must hold at most 16 levels, got ", pyramid.size());
  const int64_t N = coords.size(0) * coords.size(2) * coords.size(3);
  for (size_t l = 0; l < pyramid.size(); ++l) {
    const at::Tensor& t = pyramid[l];
    TORCH_CHECK(t.dim() == 3, "pyramid[", l, "] must be a 3-D (B*H1*W1, H2 >> l, W2 >> l) tensor, got ", t.dim(),
                "-D with shape ", shape_str(t));
    TORCH_CHECK(t.size(0) == N, "pyramid[", l, "] must have first dim B*H1*W1 = ", N, " (from coords ",
                shape_str(coords), "), got shape ", shape_str(t));
    TORCH_CHECK(t.size(1) >= 1 && t.size(2) >= 1, "pyramid[", l, "] must have non-empty target dims, got shape ",
                shape_str(t));
    TORCH_CHECK(t.scalar_type() == coords.scalar_type(), "pyramid[", l,
                "] and coords must have the same dtype, got ", t.scalar_type(), " and ", coords.scalar_type());
    RAFT_MSF_CHECK_CPU(t, "pyramid level");
  }
}

template <typename scalar_t>
void lookup_forward_impl(const std::vector<const scalar_t*>& levels, const std::vector<int64_t>& hs,
                         const std::vector<int64_t>& ws, const scalar_t* coords, scalar_t* out, int64_t B,
                         int64_t HW1, int64_t radius, bool channels_last) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t L = static_cast<int64_t>(levels.size());
  const int64_t K = 2 * radius + 1, K1 = K + 1, KK = K * K;
  const int64_t N = B * HW1;
  const int64_t grain = std::max<int64_t>(1, 2048 / (L * K1 * K1));
  // Prefetch of the next query's window rows (its pyramid rows are far from this query's).
  auto prefetch = [&](int64_t n) {
#if defined(__GNUC__)
    const int64_t b = n / HW1, p = n - b * HW1;
    const acc_t x = static_cast<acc_t>(coords[(2 * b) * HW1 + p]);
    const acc_t y = static_cast<acc_t>(coords[(2 * b + 1) * HW1 + p]);
    for (int64_t l = 0; l < L; ++l) {
      const int64_t h = hs[l], w = ws[l];
      const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
      const auto win = corr::make_window<acc_t>(x * inv, y * inv, h, w, radius);
      if (!win.active) continue;
      int64_t ilo, ihi, jlo, jhi;
      corr::lattice_range(win.x0, w, K1, ilo, ihi);
      corr::lattice_range(win.y0, h, K1, jlo, jhi);
      if (ilo >= ihi) continue;
      const scalar_t* row = levels[l] + n * h * w + win.x0;
      for (int64_t j = jlo; j < jhi; ++j) {
        const scalar_t* r = row + (win.y0 + j) * w;
        __builtin_prefetch(r + ilo);
        __builtin_prefetch(r + ihi - 1);
      }
    }
#else
    (void)n;
#endif
  };
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> v(K1 * K1);
    for (int64_t n = begin; n < end; ++n) {
      if (n + 1 < end) prefetch(n + 1);
      const int64_t b = n / HW1, p = n - b * HW1;
      const acc_t x = static_cast<acc_t>(coords[(2 * b) * HW1 + p]);
      const acc_t y = static_cast<acc_t>(coords[(2 * b + 1) * HW1 + p]);
      // channel c of level l: out_n[(l * KK + c) * stride]
      const int64_t stride = channels_last ? 1 : HW1;
      scalar_t* out_n = channels_last ? out + n * L * KK : out + b * L * KK * HW1 + p;
      for (int64_t l = 0; l < L; ++l) {
        const int64_t h = hs[l], w = ws[l];
        const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
        const auto win = corr::make_window<acc_t>(x * inv, y * inv, h, w, radius);
        scalar_t* o = out_n + l * KK * stride;
        if (!win.active) {
          for (int64_t c = 0; c < KK; ++c) o[c * stride] = scalar_t(0);
          continue;
        }
        const scalar_t* row = levels[l] + n * h * w;
        if (win.x0 >= 0 && win.y0 >= 0 && win.x0 + K1 <= w && win.y0 + K1 <= h) {
          // interior: the whole lattice is inside, no bounds, rows read contiguously
          for (int64_t j = 0; j < K1; ++j) {
            const scalar_t* r = row + (win.y0 + j) * w + win.x0;
            for (int64_t i = 0; i < K1; ++i) v[i * K1 + j] = static_cast<acc_t>(r[i]);
          }
        } else {
          std::fill(v.begin(), v.end(), acc_t(0));
          int64_t ilo, ihi, jlo, jhi;
          corr::lattice_range(win.x0, w, K1, ilo, ihi);
          corr::lattice_range(win.y0, h, K1, jlo, jhi);
          for (int64_t j = jlo; j < jhi; ++j) {
            const scalar_t* r = row + (win.y0 + j) * w + win.x0;
            for (int64_t i = ilo; i < ihi; ++i) v[i * K1 + j] = static_cast<acc_t>(r[i]);
          }
        }
        corr::combine_window(v.data(), win, K, o, stride);
      }
    }
  });
}

at::Tensor corr_lookup_cpu(at::TensorList pyramid, const at::Tensor& coords_in, int64_t radius, bool channels_last) {
  check_lookup_args(pyramid, coords_in, radius);
  const int64_t B = coords_in.size(0), H1 = coords_in.size(2), W1 = coords_in.size(3);
  const int64_t L = static_cast<int64_t>(pyramid.size());
  const int64_t K = 2 * radius + 1;
  // channels-last: (B, H1, W1, L*K*K) in memory, seen as (B, L*K*K, H1, W1)
  at::Tensor out = channels_last
                       ? corr::empty_big({B, H1, W1, L * K * K}, coords_in.options()).permute({0, 3, 1, 2})
                       : corr::empty_big({B, L * K * K, H1, W1}, coords_in.options());
  if (out.numel() == 0) return out;
  at::Tensor coords = coords_in.contiguous();
  std::vector<at::Tensor> levels;
  std::vector<int64_t> hs, ws;
  for (const auto& t : pyramid) {
    levels.push_back(t.contiguous());
    hs.push_back(t.size(1));
    ws.push_back(t.size(2));
  }
  if (coords.scalar_type() == at::kFloat) {
    std::vector<isa::LookupLevel> lv;
    for (auto& t : levels) lv.push_back({t.const_data_ptr<float>(), nullptr, t.size(1), t.size(2)});
    isa::LookupProblem p = make_problem(lv, coords, radius);
    p.out = out.mutable_data_ptr<float>();
    p.out_channels_last = channels_last;
    lookup_forward_f32(p);
    return out;
  }
  AT_DISPATCH_FLOATING_TYPES(coords.scalar_type(), "corr_lookup_cpu", [&] {
    std::vector<const scalar_t*> ptrs;
    for (auto& t : levels) ptrs.push_back(t.const_data_ptr<scalar_t>());
    lookup_forward_impl<scalar_t>(ptrs, hs, ws, coords.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(), B,
                                  H1 * W1, radius, channels_last);
  });
  return out;
}

template <typename scalar_t>
void lookup_backward_impl(const std::vector<const scalar_t*>& levels, const std::vector<scalar_t*>& glevels,
                          const std::vector<int64_t>& hs, const std::vector<int64_t>& ws, const scalar_t* coords,
                          const scalar_t* grad, scalar_t* gcoords, int64_t B, int64_t HW1, int64_t radius,
                          bool need_pyramid, bool need_coords) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t L = static_cast<int64_t>(hs.size());
  const int64_t K = 2 * radius + 1, K1 = K + 1, KK = K * K;
  const int64_t N = B * HW1;
  int64_t row_elems = 0;
  for (int64_t l = 0; l < L; ++l) row_elems += hs[l] * ws[l];
  const int64_t grain = std::max<int64_t>(1, 4096 / (L * K1 * K1 + (need_pyramid ? row_elems / 8 : 0)));
  at::parallel_for(0, N, grain, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> g(K1 * K1), v(K1 * K1);
    for (int64_t n = begin; n < end; ++n) {
      const int64_t b = n / HW1, p = n - b * HW1;
      const acc_t x = static_cast<acc_t>(coords[(2 * b) * HW1 + p]);
      const acc_t y = static_cast<acc_t>(coords[(2 * b + 1) * HW1 + p]);
      const scalar_t* grad_n = grad + b * L * KK * HW1 + p;
      acc_t gx_total = 0, gy_total = 0;
      for (int64_t l = 0; l < L; ++l) {
        const int64_t h = hs[l], w = ws[l];
        scalar_t* grow = need_pyramid ? glevels[l] + n * h * w : nullptr;
        if (need_pyramid) std::memset(grow, 0, sizeof(scalar_t) * h * w);
        const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
        const auto win = corr::make_window<acc_t>(x * inv, y * inv, h, w, radius);
        if (!win.active) continue;
        const scalar_t* G = grad_n + l * KK * HW1;
        int64_t ilo, ihi, jlo, jhi;
        corr::lattice_range(win.x0, w, K1, ilo, ihi);
        corr::lattice_range(win.y0, h, K1, jlo, jhi);
        if (need_pyramid && corr::scatter_window(G, HW1, win, K, g.data())) {
          for (int64_t i = ilo; i < ihi; ++i) {
            scalar_t* col = grow + (win.x0 + i);
            for (int64_t j = jlo; j < jhi; ++j) col[(win.y0 + j) * w] = static_cast<scalar_t>(g[i * K1 + j]);
          }
        }
        if (need_coords) {
          std::fill(v.begin(), v.end(), acc_t(0));
          const scalar_t* row = levels[l] + n * h * w;
          for (int64_t i = ilo; i < ihi; ++i) {
            const scalar_t* col = row + (win.x0 + i);
            for (int64_t j = jlo; j < jhi; ++j) v[i * K1 + j] = static_cast<acc_t>(col[(win.y0 + j) * w]);
          }
          acc_t gx, gy;
          corr::window_coords_grad(G, HW1, v.data(), win, K, gx, gy);
          gx_total += gx * inv;
          gy_total += gy * inv;
        }
      }
      if (need_coords) {
        gcoords[(2 * b) * HW1 + p] = static_cast<scalar_t>(gx_total);
        gcoords[(2 * b + 1) * HW1 + p] = static_cast<scalar_t>(gy_total);
      }
    }
  });
}

std::tuple<std::vector<at::Tensor>, at::Tensor> corr_lookup_backward_cpu(const at::Tensor& grad_in,
                                                                         at::TensorList pyramid,
                                                                         const at::Tensor& coords_in, int64_t radius,
                                                                         bool need_pyramid, bool need_coords) {
  check_lookup_args(pyramid, coords_in, radius);
  const int64_t B = coords_in.size(0), H1 = coords_in.size(2), W1 = coords_in.size(3);
  const int64_t L = static_cast<int64_t>(pyramid.size());
  const int64_t K = 2 * radius + 1;
  RAFT_MSF_CHECK_DIM(grad_in, 4, "grad", "(B, L*K*K, H1, W1)");
  TORCH_CHECK(grad_in.size(0) == B && grad_in.size(1) == L * K * K && grad_in.size(2) == H1 && grad_in.size(3) == W1,
              "grad must have shape (", B, ", ", L * K * K, ", ", H1, ", ", W1, "), got ", shape_str(grad_in));
  RAFT_MSF_CHECK_SAME_DTYPE(grad_in, coords_in, "grad", "coords");
  std::vector<at::Tensor> glevels;
  if (need_pyramid)
    for (const auto& t : pyramid) glevels.push_back(corr::empty_big(t.sizes(), t.options()));
  at::Tensor gcoords = need_coords ? at::empty_like(coords_in, at::MemoryFormat::Contiguous) : at::zeros_like(coords_in, at::MemoryFormat::Contiguous);
  if (B * H1 * W1 == 0 || (!need_pyramid && !need_coords)) return {glevels, gcoords};
  at::Tensor coords = coords_in.contiguous();
  at::Tensor grad = grad_in.contiguous();
  std::vector<at::Tensor> levels;
  std::vector<int64_t> hs, ws;
  for (const auto& t : pyramid) {
    levels.push_back(need_coords ? t.contiguous() : t);
    hs.push_back(t.size(1));
    ws.push_back(t.size(2));
  }
  if (coords.scalar_type() == at::kFloat) {
    std::vector<isa::LookupLevel> lv;
    for (size_t l = 0; l < levels.size(); ++l) {
      const at::Tensor& t = levels[l];
      lv.push_back({need_coords ? t.const_data_ptr<float>() : nullptr,
                    need_pyramid ? glevels[l].mutable_data_ptr<float>() : nullptr, hs[l], ws[l]});
    }
    isa::LookupProblem p = make_problem(lv, coords, radius);
    p.grad_out = grad.const_data_ptr<float>();
    p.grad_coords = need_coords ? gcoords.mutable_data_ptr<float>() : nullptr;
    p.need_pyramid = need_pyramid;
    p.need_coords = need_coords;
    lookup_backward_f32(p);
    return {glevels, gcoords};
  }
  AT_DISPATCH_FLOATING_TYPES(coords.scalar_type(), "corr_lookup_backward_cpu", [&] {
    std::vector<const scalar_t*> ptrs;
    std::vector<scalar_t*> gptrs;
    if (need_coords)
      for (auto& t : levels) ptrs.push_back(t.const_data_ptr<scalar_t>());
    for (auto& t : glevels) gptrs.push_back(t.mutable_data_ptr<scalar_t>());
    lookup_backward_impl<scalar_t>(ptrs, gptrs, hs, ws, coords.const_data_ptr<scalar_t>(),
                                   grad.const_data_ptr<scalar_t>(), gcoords.mutable_data_ptr<scalar_t>(), B, H1 * W1,
                                   radius, need_pyramid, need_coords);
  });
  return {glevels, gcoords};
}

// The CorrBlock lookup: forward from the pyramid; fmap1/fmap2 are only there for autograd.
at::Tensor corr_lookup_fused_cpu(at::TensorList pyramid, const at::Tensor& fmap1_cl, at::TensorList fmap2_cl,
                                 const at::Tensor& coords, int64_t radius) {
  check_lookup_args(pyramid, coords, radius);
  corr::check_fused_operands(fmap1_cl, fmap2_cl, coords, radius, &pyramid);  // what its backward reads
  return corr_lookup_cpu(pyramid, coords, radius, false);
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr_lookup", &corr_lookup_cpu);
  m.impl("_corr_lookup_backward", &corr_lookup_backward_cpu);
  m.impl("_corr_lookup_fused", &corr_lookup_fused_cpu);
}

}  // namespace raft_msf
