// CPU kernels of corr_pyramid and _corr_pyramid_backward (contracts: ../corr_ops.h).
//
// Forward: level 0 by one GEMM per batch element (float32: this project's, isa/corr_gemm_isa.h;
// float64: the BLAS), then the rows pooled into the coarser levels in parallel.
// Backward: by linearity level l = scale * fmap1^T pool_l(fmap2), so each level's gradient is
// formed from its own level only; no level-0-sized gradient is ever formed.
// The backward uses no BLAS: batched and in-parallel-region GEMMs change bits with the thread
// count (measured with MKL), and no bit of these ops may.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "checks.h"
#include "corr_kernel_common.h"
#include "isa/corr_gemm_isa.h"
#include "isa/cpu_capability.h"

namespace raft_msf {
namespace {

void check_fmaps(const at::Tensor& fmap1, const at::Tensor& fmap2, int64_t num_levels) {
  RAFT_MSF_CHECK_DIM(fmap1, 4, "fmap1", "(B, C, H1, W1)");
  RAFT_MSF_CHECK_DIM(fmap2, 4, "fmap2", "(B, C, H2, W2)");
  RAFT_MSF_CHECK_FLOATING(fmap1, "fmap1");
  RAFT_MSF_CHECK_SAME_DTYPE(fmap1, fmap2, "fmap1", "fmap2");
  RAFT_MSF_CHECK_CPU(fmap1, "fmap1");
  RAFT_MSF_CHECK_CPU(fmap2, "fmap2");
  TORCH_CHECK(fmap1.size(0) == fmap2.size(0), "fmap1 and fmap2 must have the same batch size, got ", fmap1.size(0),
              " and ", fmap2.size(0));
  TORCH_CHECK(fmap1.size(1) == fmap2.size(1), "fmap1 and fmap2 must have the same channel count, got ",
              fmap1.size(1), " and ", fmap2.size(1));
  TORCH_CHECK(num_levels >= 1, "num_levels must be >= 1, got ", num_levels);
  TORCH_CHECK(num_levels <= 16, "num_levels must be <= 16, got ", num_levels);
  TORCH_CHECK((fmap2.size(2) >> (num_levels - 1)) >= 1 && (fmap2.size(3) >> (num_levels - 1)) >= 1,
              "fmap2 is too small for num_levels = ", num_levels, ": its H2 x W2 = ", fmap2.size(2), " x ",
              fmap2.size(3), " must be at least ", int64_t(1) << (num_levels - 1), " x ",
              int64_t(1) << (num_levels - 1));
}

// Pools one query row through all levels: src level l-1 (hp, wp) -> level l (hp >> 1, wp >> 1).
template <typename scalar_t>
void pool_rows(const std::vector<scalar_t*>& levels, const std::vector<int64_t>& hs, const std::vector<int64_t>& ws,
               int64_t begin, int64_t end) {
  using acc_t = at::opmath_type<scalar_t>;
  for (int64_t n = begin; n < end; ++n) {
    for (size_t l = 1; l < levels.size(); ++l) {
      const int64_t hp = hs[l - 1], wp = ws[l - 1], h = hs[l], w = ws[l];
      const scalar_t* src = levels[l - 1] + n * hp * wp;
      scalar_t* dst = levels[l] + n * h * w;
      for (int64_t y = 0; y < h; ++y) {
        const scalar_t* r0 = src + (2 * y) * wp;
        const scalar_t* r1 = r0 + wp;
        scalar_t* d = dst + y * w;
        for (int64_t x = 0; x < w; ++x) {
          const acc_t s = static_cast<acc_t>(r0[2 * x]) + static_cast<acc_t>(r0[2 * x + 1]) +
                          static_cast<acc_t>(r1[2 * x]) + static_cast<acc_t>(r1[2 * x + 1]);
          d[x] = static_cast<scalar_t>(s * acc_t(0.25));
        }
      }
    }
  }
}

// The entry points of the active ISA copy of the correlation GEMM.
struct CorrGemm {
  isa::CorrGemmTile (*tile)();
  void (*pack_a)(const isa::CorrGemmProblem&, int64_t, int64_t, float*);
  void (*pack_b)(const isa::CorrGemmProblem&, int64_t, int64_t, float*);
  void (*rows)(const isa::CorrGemmProblem&, const float*, const float*, int64_t, int64_t);
};

CorrGemm active_corr_gemm() {
  switch (isa::active_capability()) {
#if defined(RAFT_MSF_X86_ISA_KERNELS)
    case isa::Capability::avx512:
      return {isa::avx512::corr_gemm_tile, isa::avx512::corr_gemm_pack_a, isa::avx512::corr_gemm_pack_b,
              isa::avx512::corr_gemm_rows};
    case isa::Capability::avx2:
      return {isa::avx2::corr_gemm_tile, isa::avx2::corr_gemm_pack_a, isa::avx2::corr_gemm_pack_b,
              isa::avx2::corr_gemm_rows};
#endif
    default:
      return {isa::baseline::corr_gemm_tile, isa::baseline::corr_gemm_pack_a, isa::baseline::corr_gemm_pack_b,
              isa::baseline::corr_gemm_rows};
  }
}

// Rows of level0 per block that is computed and then pooled while in cache.
constexpr int64_t kPoolBlockRows = 64;

// A float32 (B, C, H, W) map as the GEMM reads it: itself when contiguous or channels-last, else a
// contiguous copy; its element strides over the channels and the pixels.
struct GemmOperand {
  at::Tensor map;
  int64_t depth_stride, col_stride;
};

GemmOperand gemm_operand(const at::Tensor& fmap) {
  if (fmap.is_contiguous()) return {fmap, fmap.size(2) * fmap.size(3), 1};
  if (fmap.is_contiguous(at::MemoryFormat::ChannelsLast)) return {fmap, 1, fmap.size(1)};
  return gemm_operand(fmap.contiguous());
}

// Level 0 of image b of f1 and f2 into levels[0] rows [row0, row0 + H1 W1), and those rows pooled
// into the coarser levels.
void level0_f32(const GemmOperand& f1, const GemmOperand& f2, int64_t b, float scale,
                const std::vector<float*>& levels, const std::vector<int64_t>& hs, const std::vector<int64_t>& ws,
                int64_t row0) {
  const CorrGemm gemm = active_corr_gemm();
  const isa::CorrGemmTile tile = gemm.tile();
  isa::CorrGemmProblem p{};
  const int64_t C = f1.map.size(1);
  p.depth = C;
  p.m = f1.map.size(2) * f1.map.size(3);
  p.n = f2.map.size(2) * f2.map.size(3);
  p.a = f1.map.const_data_ptr<float>() + b * C * p.m;
  p.b = f2.map.const_data_ptr<float>() + b * C * p.n;
  p.a_depth_stride = f1.depth_stride;
  p.a_col_stride = f1.col_stride;
  p.b_depth_stride = f2.depth_stride;
  p.b_col_stride = f2.col_stride;
  p.scale = scale;
  p.c = levels[0] + row0 * p.n;
  const int64_t a_panels = (p.m + tile.mr - 1) / tile.mr, b_panels = (p.n + tile.nr - 1) / tile.nr;
  // Zero-filled first, though the packing writes every element: uninitialised buffers measured no
  // faster (47x156: 59.7 / 64.9 ms against 56.3 / 61.7, two alternating builds, AMD EPYC Zen 5,
  // 2 threads; why was not measured).
  std::vector<float> packed_a(static_cast<size_t>(a_panels * tile.mr * p.depth));
  std::vector<float> packed_b(static_cast<size_t>(b_panels * tile.nr * p.depth));
  at::parallel_for(0, a_panels, 16, [&](int64_t b, int64_t e) { gemm.pack_a(p, b, e, packed_a.data()); });
  at::parallel_for(0, b_panels, 16, [&](int64_t b, int64_t e) { gemm.pack_b(p, b, e, packed_b.data()); });
  const int64_t block = std::max<int64_t>(1, kPoolBlockRows / tile.mr);
  at::parallel_for(0, a_panels, block, [&](int64_t begin, int64_t end) {
    for (int64_t s = begin; s < end; s += block) {
      const int64_t e = std::min(end, s + block);
      gemm.rows(p, packed_a.data(), packed_b.data(), s, e);
      if (levels.size() > 1) pool_rows<float>(levels, hs, ws, row0 + s * tile.mr, row0 + std::min(p.m, e * tile.mr));
    }
  });
}

std::vector<at::Tensor> corr_pyramid_cpu(const at::Tensor& fmap1, const at::Tensor& fmap2, int64_t num_levels,
                                         double scale) {
  check_fmaps(fmap1, fmap2, num_levels);
  const int64_t B = fmap1.size(0), C = fmap1.size(1), H1 = fmap1.size(2), W1 = fmap1.size(3);
  const int64_t H2 = fmap2.size(2), W2 = fmap2.size(3);
  const int64_t N = B * H1 * W1;
  std::vector<at::Tensor> out;
  std::vector<int64_t> hs, ws;
  for (int64_t l = 0; l < num_levels; ++l) {
    hs.push_back(H2 >> l);
    ws.push_back(W2 >> l);
    out.push_back(corr::empty_big({N, hs.back(), ws.back()}, fmap1.options()));
  }
  if (N == 0) return out;
  // Level 0 = scale * fmap1^T fmap2, one GEMM per batch element. float32: this project's GEMM
  // (isa/corr_gemm_isa.h), its rows pooled into the coarser levels block by block while they are
  // still in cache; float64: the BLAS from this thread (it splits the output among its threads,
  // never a sum), then the rows pooled in parallel. Either way the bits do not depend on the
  // thread count (tests/ops/test_regressions.py).
  const int64_t HW1 = H1 * W1, HW2 = H2 * W2;
  if (fmap1.scalar_type() == at::kFloat) {
    std::vector<float*> ptrs;
    for (auto& t : out) ptrs.push_back(t.mutable_data_ptr<float>());
    const GemmOperand f1 = gemm_operand(fmap1), f2 = gemm_operand(fmap2);
    for (int64_t b = 0; b < B; ++b) level0_f32(f1, f2, b, static_cast<float>(scale), ptrs, hs, ws, b * HW1);
    return out;
  }
  const at::Tensor f1 = fmap1.contiguous().view({B, C, HW1});
  const at::Tensor f2 = fmap2.contiguous().view({B, C, HW2});
  at::Tensor level0 = out[0].view({B, HW1, HW2});
  for (int64_t b = 0; b < B; ++b) {
    at::Tensor dst = level0.select(0, b);
    at::addmm_out(dst, dst, f1.select(0, b).t(), f2.select(0, b), /*beta=*/0, /*alpha=*/scale);
  }
  if (num_levels > 1) {
    AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr_pyramid_cpu", [&] {
      std::vector<scalar_t*> ptrs;
      for (auto& t : out) ptrs.push_back(t.mutable_data_ptr<scalar_t>());
      at::parallel_for(0, N, 64, [&](int64_t nb, int64_t ne) { pool_rows<scalar_t>(ptrs, hs, ws, nb, ne); });
    });
  }
  return out;
}

// Sizes that agree (B, C shared; fmap2 large enough for the levels), given maps of the recorded
// sizes, and one floating dtype on the CPU for every given tensor.
void check_pyramid_backward_args(const c10::List<std::optional<at::Tensor>>& grads,
                                 const std::optional<at::Tensor>& fmap1, const std::optional<at::Tensor>& fmap2,
                                 at::IntArrayRef fmap1_size, at::IntArrayRef fmap2_size, const at::TensorOptions& opts) {
  const int64_t num_levels = static_cast<int64_t>(grads.size());
  TORCH_CHECK(num_levels <= 16, "grads must hold at most 16 levels, got ", num_levels);
  for (int d = 0; d < 4; ++d)
    TORCH_CHECK(fmap1_size[d] >= 0 && fmap2_size[d] >= 0, "fmap1_size and fmap2_size must be non-negative, got ",
                fmap1_size, " and ", fmap2_size);
  TORCH_CHECK(fmap1_size[0] == fmap2_size[0] && fmap1_size[1] == fmap2_size[1],
              "fmap1_size and fmap2_size must have the same batch size and channel count, got ", fmap1_size, " and ",
              fmap2_size);
  TORCH_CHECK((fmap2_size[2] >> (num_levels - 1)) >= 1 && (fmap2_size[3] >> (num_levels - 1)) >= 1,
              "fmap2_size ", fmap2_size, " is too small for ", num_levels, " levels");
  TORCH_CHECK(opts.dtype() == at::kFloat || opts.dtype() == at::kDouble,
              "the gradients and feature maps must be float32 or float64, got ", opts.dtype());
  TORCH_CHECK(opts.device().is_cpu(), "the gradients and feature maps must be CPU tensors, got device ", opts.device());
  for (size_t l = 0; l < grads.size(); ++l) {
    const std::optional<at::Tensor> g = grads.get(l);
    if (!g.has_value() || !g->defined()) continue;
    TORCH_CHECK(g->dtype() == opts.dtype(), "grads[", l, "] must have dtype ", opts.dtype(), ", got ", g->dtype());
    TORCH_CHECK(g->device().is_cpu(), "grads[", l, "] must be a CPU tensor, got device ", g->device());
  }
  const std::optional<at::Tensor>* maps[2] = {&fmap1, &fmap2};
  const at::IntArrayRef sizes[2] = {fmap1_size, fmap2_size};
  for (int k = 0; k < 2; ++k) {
    if (!maps[k]->has_value()) continue;
    const at::Tensor& t = **maps[k];
    const char* name = k == 0 ? "fmap1" : "fmap2";
    TORCH_CHECK(t.sizes() == sizes[k], name, " must have shape ", name, "_size = ", sizes[k], ", got ", shape_str(t));
    TORCH_CHECK(t.dtype() == opts.dtype(), name, " must have dtype ", opts.dtype(), ", got ", t.dtype());
    TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor, got device ", t.device());
  }
}

std::tuple<at::Tensor, at::Tensor> corr_pyramid_backward_cpu(const c10::List<std::optional<at::Tensor>>& grads,
                                                             const std::optional<at::Tensor>& fmap1,
                                                             const std::optional<at::Tensor>& fmap2,
                                                             at::IntArrayRef fmap1_size, at::IntArrayRef fmap2_size,
                                                             double scale) {
  TORCH_CHECK(fmap1_size.size() == 4, "fmap1_size must have 4 entries (B, C, H1, W1), got ", fmap1_size.size());
  TORCH_CHECK(fmap2_size.size() == 4, "fmap2_size must have 4 entries (B, C, H2, W2), got ", fmap2_size.size());
  const int64_t num_levels = static_cast<int64_t>(grads.size());
  TORCH_CHECK(num_levels >= 1, "grads must hold one entry per level (>= 1), got 0");
  std::optional<at::TensorOptions> opts;
  for (size_t l = 0; l < grads.size(); ++l) {
    const std::optional<at::Tensor> g = grads.get(l);
    if (g.has_value() && g->defined()) {
      opts = g->options();
      break;
    }
  }
  if (!opts && fmap1.has_value()) opts = fmap1->options();
  if (!opts && fmap2.has_value()) opts = fmap2->options();
  TORCH_CHECK(opts.has_value(), "_corr_pyramid_backward needs a gradient or a feature map to know the dtype");
  check_pyramid_backward_args(grads, fmap1, fmap2, fmap1_size, fmap2_size, *opts);
  const int64_t B = fmap1_size[0], C = fmap1_size[1], H1 = fmap1_size[2], W1 = fmap1_size[3];
  const int64_t H2 = fmap2_size[2], W2 = fmap2_size[3];
  at::Tensor grad1 = at::zeros(fmap1_size, *opts);
  at::Tensor grad2 = at::zeros(fmap2_size, *opts);
  if (B * C * H1 * W1 == 0 || B * C * H2 * W2 == 0) return {grad1, grad2};
  // Channels-last operands: pooled fmap2 levels (B, h, w, C) for grad_fmap1, fmap1 (B, HW1, C)
  // for grad_fmap2. Both gradients are owned sums in a fixed order (query rows own their
  // grad_fmap1 row, target cells of a tile their grad_fmap2 rows; levels, then targets or query
  // rows ascending), so their bits do not depend on the thread count. Zero coefficients (all but
  // the lookup windows of a corr_lookup gradient) are skipped.
  const int64_t HW1 = H1 * W1;
  std::vector<at::Tensor> pooled;
  if (fmap2.has_value()) pooled = corr::pooled_channels_last(fmap2->contiguous(), num_levels);
  at::Tensor f1;
  if (fmap1.has_value()) f1 = fmap1->reshape({B, C, HW1}).transpose(1, 2).contiguous();
  at::Tensor gf1 = at::zeros({B, HW1, C}, *opts);
  std::vector<at::Tensor> glevels;
  for (int64_t l = 0; l < num_levels; ++l) {
    const std::optional<at::Tensor> g_opt = grads.get(l);
    if (!g_opt.has_value() || !g_opt->defined()) {
      glevels.emplace_back();
      continue;
    }
    const int64_t h = H2 >> l, w = W2 >> l;
    TORCH_CHECK(g_opt->numel() == B * HW1 * h * w, "grads[", l, "] must have ", B * HW1 * h * w,
                " elements (level shape (", B * HW1, ", ", h, ", ", w, ")), got shape ", shape_str(*g_opt));
    glevels.push_back(g_opt->reshape({B, HW1, h * w}).contiguous());
  }
  constexpr int64_t kRows = 16, kCells = 64;
  AT_DISPATCH_FLOATING_TYPES(opts->dtype().toScalarType(), "_corr_pyramid_backward", [&] {
    scalar_t* gf1p = gf1.mutable_data_ptr<scalar_t>();
    for (int64_t l = 0; l < num_levels; ++l) {
      if (!glevels[l].defined()) continue;
      const int64_t hw = (H2 >> l) * (W2 >> l);
      const scalar_t* gp = glevels[l].const_data_ptr<scalar_t>();
      if (fmap2.has_value()) {  // d f1[i] += sum_q G[i, q] pool_l(fmap2)[q]
        const scalar_t* pp = pooled[l].const_data_ptr<scalar_t>();
        const int64_t per_b = (HW1 + kRows - 1) / kRows;
        at::parallel_for(0, B * per_b, 1, [&](int64_t kb, int64_t ke) {
          for (int64_t k = kb; k < ke; ++k) {
            const int64_t b = k / per_b, i0 = (k - b * per_b) * kRows, i1 = std::min(HW1, i0 + kRows);
            for (int64_t q0 = 0; q0 < hw; q0 += kCells)
              for (int64_t i = i0; i < i1; ++i) {
                const scalar_t* gi = gp + (b * HW1 + i) * hw;
                scalar_t* yi = gf1p + (b * HW1 + i) * C;
                for (int64_t q = q0; q < std::min(hw, q0 + kCells); ++q)
                  if (gi[q] != 0) corr::axpy(gi[q], pp + (b * hw + q) * C, yi, C);
              }
          }
        });
      }
      if (fmap1.has_value()) {  // d pool_l(fmap2)[q] = sum_i G[i, q] f1[i], then the adjoint of the pooling
        at::Tensor gpool = at::zeros({B, hw, C}, *opts);
        scalar_t* gq = gpool.mutable_data_ptr<scalar_t>();
        const scalar_t* fp = f1.const_data_ptr<scalar_t>();
        const int64_t per_b = (hw + kCells - 1) / kCells;
        at::parallel_for(0, B * per_b, 1, [&](int64_t kb, int64_t ke) {
          for (int64_t k = kb; k < ke; ++k) {
            const int64_t b = k / per_b, q0 = (k - b * per_b) * kCells, q1 = std::min(hw, q0 + kCells);
            for (int64_t i = 0; i < HW1; ++i) {
              const scalar_t* gi = gp + (b * HW1 + i) * hw;
              const scalar_t* xi = fp + (b * HW1 + i) * C;
              for (int64_t q = q0; q < q1; ++q)
                if (gi[q] != 0) corr::axpy(gi[q], xi, gq + (b * hw + q) * C, C);
            }
          }
        });
        gpool.mul_(scale);
        corr::unpool_add(grad2, gpool.view({B, H2 >> l, W2 >> l, C}).permute({0, 3, 1, 2}), l);
      }
    }
  });
  if (fmap2.has_value()) grad1.copy_(gf1.mul_(scale).transpose(1, 2).reshape({B, C, H1, W1}));
  return {grad1, grad2};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr_pyramid", &corr_pyramid_cpu);
  m.impl("_corr_pyramid_backward", &corr_pyramid_backward_cpu);
}

}  // namespace raft_msf
