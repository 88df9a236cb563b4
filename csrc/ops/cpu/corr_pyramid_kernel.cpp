// CPU kernels of corr_pyramid and _corr_pyramid_backward (contracts: ../corr_ops.h).
//
// Forward: blocks of query rows in parallel; per block one single-threaded GEMM (MKL, scale as
// alpha) writes level 0 in place and the block is pooled into all coarser levels right away,
// while it is still in cache.
// Backward: by linearity level l = scale * fmap1^T pool_l(fmap2), so each level's gradient
// goes through one GEMM of its own size; no level-0-sized gradient is ever formed.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ThreadLocalState.h>
#include <torch/library.h>


#include "corr_kernel_common.h"
#include "checks.h"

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
    out.push_back(at::empty({N, hs.back(), ws.back()}, fmap1.options()));
  }
  if (N == 0) return out;
  // level 0 = scale * fmap1^T fmap2, one GEMM per block of query rows written straight into
  // its final buffer (scale folded in as alpha, fmap1 read through a transposed view: no copy),
  // each block pooled into all coarser levels right away, while it is still in cache. Blocks
  // run in parallel, one single-threaded GEMM each (MKL runs sequentially inside a parallel
  // region).
  // Level-0 block = alpha * A F2 with A[r][c] = fmap1[b, c, r0 + r];
  // A is a transposed view of fmap1 (no copy). The worker threads run the caller's
  // thread-local state (dispatch keys, grad and inference mode) for their at::addmm_out.
  at::Tensor f1 = fmap1.reshape({B, C, H1 * W1});
  at::Tensor f2 = fmap2.reshape({B, C, H2 * W2});
  const at::ThreadLocalState tls;
  const int64_t HW1 = H1 * W1, HW2 = H2 * W2;
  // Blocks of ~4 MiB of level 0 (64..256 rows): measured at the KITTI grid (1 thread, CPU
  // time) 17-row blocks cost +50 % over the plain GEMM, 128-512 rows +5..10 %.
  const int64_t rows = std::min<int64_t>(
      HW1, std::max<int64_t>(64, std::min<int64_t>(256, (int64_t(4) << 20) /
                                                             std::max<int64_t>(1, HW2 * (int64_t)fmap1.element_size()))));
  const int64_t per_b = (HW1 + rows - 1) / rows;
  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr_pyramid_cpu", [&] {
    std::vector<scalar_t*> ptrs;
    for (auto& t : out) ptrs.push_back(t.mutable_data_ptr<scalar_t>());
    at::parallel_for(0, B * per_b, 1, [&](int64_t kb, int64_t ke) {
      at::ThreadLocalStateGuard guard(tls);
      for (int64_t k = kb; k < ke; ++k) {
        const int64_t b = k / per_b, r0 = (k - b * per_b) * rows, r1 = std::min(HW1, r0 + rows);
        at::Tensor dst = out[0].view({B, HW1, HW2}).select(0, b).narrow(0, r0, r1 - r0);
        at::Tensor a = f1.select(0, b).narrow(1, r0, r1 - r0).t();
        at::addmm_out(dst, dst, a, f2.select(0, b), /*beta=*/0, /*alpha=*/scale);
        if (num_levels > 1) pool_rows<scalar_t>(ptrs, hs, ws, b * HW1 + r0, b * HW1 + r1);
      }
    });
  });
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
  std::vector<at::Tensor> pooled;
  if (fmap2.has_value()) pooled = corr::pooled_levels(fmap2->contiguous(), num_levels);
  at::Tensor f1;
  if (fmap1.has_value()) f1 = fmap1->reshape({B, C, H1 * W1});
  at::Tensor grad1_flat = grad1.view({B, C, H1 * W1});
  for (int64_t l = 0; l < num_levels; ++l) {
    const std::optional<at::Tensor> g_opt = grads.get(l);
    if (!g_opt.has_value() || !g_opt->defined()) continue;
    const int64_t h = H2 >> l, w = W2 >> l;
    TORCH_CHECK(g_opt->numel() == B * H1 * W1 * h * w, "grads[", l, "] must have ", B * H1 * W1 * h * w,
                " elements (level shape (", B * H1 * W1, ", ", h, ", ", w, ")), got shape ", shape_str(*g_opt));
    at::Tensor g = g_opt->reshape({B, H1 * W1, h * w});
    if (fmap2.has_value()) {
      // d fmap1 += scale * pool_l(fmap2) g^T
      grad1_flat.baddbmm_(pooled[l].reshape({B, C, h * w}), g.transpose(1, 2), 1.0, scale);
    }
    if (fmap1.has_value()) {
      // d pool_l(fmap2) = scale * fmap1 g, then the adjoint of the pooling
      at::Tensor gp = at::bmm(f1, g).mul_(scale).view({B, C, h, w});
      corr::unpool_add(grad2, gp, l);
    }
  }
  return {grad1, grad2};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr_pyramid", &corr_pyramid_cpu);
  m.impl("_corr_pyramid_backward", &corr_pyramid_backward_cpu);
}

}  // namespace raft_msf
