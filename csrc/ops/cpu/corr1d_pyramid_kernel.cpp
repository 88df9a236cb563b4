// CPU kernels of corr1d_pyramid, _corr1d_pyramid_backward and _corr1d_block_backward
// (contracts: ../corr1d_ops.h).
//
// Everything is split by image row (b, h): a source pixel of row h only meets the target
// pixels of row h, so the row's whole volume slice is one (W1, C) x (C, W2) GEMM and its
// gradient two GEMMs with a (W1, W2) tile. Rows run in parallel, one single-threaded GEMM
// each (MKL runs sequentially inside a parallel region); every output element is written by
// one thread, so the results do not depend on the thread count.
// Forward: the GEMM writes level 0 in place (scale as alpha, fmap1 read through a transposed
// view: no copy) and the row is pooled into the coarser levels while still in cache.
// Backward: the level gradients (dense ones, or the lookups' lattice gradients for the block)
// are un-pooled into the row's level-0 tile, then d fmap1 = scale F2 T^T, d fmap2 = scale F1 T.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ThreadLocalState.h>
#include <torch/library.h>

#include <array>
#include <cstring>
#include <vector>

#include "checks.h"
#include "corr1d_kernel_common.h"

namespace raft_msf {
namespace {

std::vector<at::Tensor> corr1d_pyramid_cpu(const at::Tensor& fmap1_in, const at::Tensor& fmap2_in, int64_t num_levels,
                                           double scale) {
  corr1d::check_fmaps(fmap1_in, fmap2_in, num_levels);
  const int64_t B = fmap1_in.size(0), C = fmap1_in.size(1), H = fmap1_in.size(2), W1 = fmap1_in.size(3);
  const int64_t W2 = fmap2_in.size(3);
  const int64_t N = B * H * W1;
  std::vector<at::Tensor> out;
  std::vector<int64_t> ws;
  for (int64_t l = 0; l < num_levels; ++l) {
    ws.push_back(W2 >> l);
    out.push_back(l == 0 ? corr::empty_big({N, ws.back()}, fmap1_in.options())
                         : at::empty({N, ws.back()}, fmap1_in.options()));
  }
  if (N == 0) return out;
  if (C == 0) {
    for (auto& t : out) t.zero_();
    return out;
  }
  const at::Tensor fmap1 = fmap1_in.contiguous(), fmap2 = fmap2_in.contiguous();
  const at::ThreadLocalState tls;
  at::Tensor level0 = out[0].view({B * H, W1, W2});
  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr1d_pyramid_cpu", [&] {
    std::vector<scalar_t*> ptrs;
    for (auto& t : out) ptrs.push_back(t.mutable_data_ptr<scalar_t>());
    at::parallel_for(0, B * H, 1, [&](int64_t rb, int64_t re) {
      at::ThreadLocalStateGuard guard(tls);
      std::vector<scalar_t*> rows(num_levels);
      for (int64_t bh = rb; bh < re; ++bh) {
        at::Tensor dst = level0.select(0, bh);
        corr1d::row_correlation(fmap1, fmap2, bh / H, bh % H, scale, dst);
        for (int64_t l = 0; l < num_levels; ++l) rows[l] = ptrs[l] + bh * W1 * ws[l];
        corr1d::pool_query_rows<scalar_t>(rows, ws, W1);
      }
    });
  });
  return out;
}

// The common backward: per image row, `fill(bh, tile)` writes the row's level-0 gradient tile
// (W1, W2) (scalar_t, contiguous, uninitialised on entry), then the two GEMMs.
template <typename scalar_t, typename Fill>
void row_tile_backward(const at::Tensor& fmap1, const at::Tensor& fmap2, at::Tensor& grad1, at::Tensor& grad2,
                       int64_t B, int64_t H, int64_t W1, int64_t W2, double scale, bool need1, bool need2,
                       const Fill& fill) {
  const at::ThreadLocalState tls;
  at::parallel_for(0, B * H, 1, [&](int64_t rb, int64_t re) {
    at::ThreadLocalStateGuard guard(tls);
    at::Tensor tile = at::empty({W1, W2}, grad1.options());
    scalar_t* tp = tile.mutable_data_ptr<scalar_t>();
    for (int64_t bh = rb; bh < re; ++bh) {
      const int64_t b = bh / H, h = bh - b * H;
      fill(bh, tp);
      if (need1) {  // d fmap1[b, :, h, :] (C, W1) = scale * fmap2[b, :, h, :] (C, W2) @ tile^T
        at::Tensor o = grad1.select(0, b).select(1, h);
        at::addmm_out(o, o, fmap2.select(0, b).select(1, h), tile.t(), 0, scale);
      }
      if (need2) {  // d fmap2[b, :, h, :] (C, W2) = scale * fmap1[b, :, h, :] (C, W1) @ tile
        at::Tensor o = grad2.select(0, b).select(1, h);
        at::addmm_out(o, o, fmap1.select(0, b).select(1, h), tile, 0, scale);
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> corr1d_pyramid_backward_cpu(const c10::List<std::optional<at::Tensor>>& grads,
                                                               const std::optional<at::Tensor>& fmap1_opt,
                                                               const std::optional<at::Tensor>& fmap2_opt,
                                                               at::IntArrayRef fmap1_size, at::IntArrayRef fmap2_size,
                                                               double scale) {
  TORCH_CHECK(fmap1_size.size() == 4, "fmap1_size must have 4 entries (B, C, H, W1), got ", fmap1_size.size());
  TORCH_CHECK(fmap2_size.size() == 4, "fmap2_size must have 4 entries (B, C, H, W2), got ", fmap2_size.size());
  const int64_t num_levels = static_cast<int64_t>(grads.size());
  TORCH_CHECK(num_levels >= 1, "grads must hold one entry per level (>= 1), got 0");
  std::optional<at::TensorOptions> opts;
  for (size_t l = 0; l < grads.size() && !opts; ++l) {
    const std::optional<at::Tensor> g = grads.get(l);
    if (g.has_value() && g->defined()) opts = g->options();
  }
  if (!opts && fmap1_opt.has_value()) opts = fmap1_opt->options();
  if (!opts && fmap2_opt.has_value()) opts = fmap2_opt->options();
  TORCH_CHECK(opts.has_value(), "_corr1d_pyramid_backward needs a gradient or a feature map to know the dtype");
  const int64_t B = fmap1_size[0], C = fmap1_size[1], H = fmap1_size[2], W1 = fmap1_size[3], W2 = fmap2_size[3];
  TORCH_CHECK(fmap2_size[0] == B && fmap2_size[1] == C && fmap2_size[2] == H,
              "fmap2_size must share B, C, H with fmap1_size (", B, ", ", C, ", ", H, "), got (", fmap2_size[0], ", ",
              fmap2_size[1], ", ", fmap2_size[2], ")");
  const bool need1 = fmap2_opt.has_value(), need2 = fmap1_opt.has_value();
  at::Tensor grad1 = need1 ? at::empty(fmap1_size, *opts) : at::zeros(fmap1_size, *opts);
  at::Tensor grad2 = need2 ? at::empty(fmap2_size, *opts) : at::zeros(fmap2_size, *opts);
  if (B * H * W1 == 0 || W2 == 0 || C == 0 || (!need1 && !need2)) {
    grad1.zero_();
    grad2.zero_();
    return {grad1, grad2};
  }
  std::vector<at::Tensor> g;
  std::vector<int64_t> ws;
  for (int64_t l = 0; l < num_levels; ++l) {
    const std::optional<at::Tensor> g_opt = grads.get(l);
    const int64_t w = W2 >> l;
    ws.push_back(w);
    if (!g_opt.has_value() || !g_opt->defined()) {
      g.emplace_back();
      continue;
    }
    TORCH_CHECK(g_opt->numel() == B * H * W1 * w, "grads[", l, "] must have ", B * H * W1 * w,
                " elements (level shape (", B * H * W1, ", ", w, ")), got shape ", shape_str(*g_opt));
    RAFT_MSF_CHECK_SAME_DTYPE(*g_opt, grad1, "grads", "the feature maps");
    g.push_back(g_opt->reshape({B * H * W1, w}).contiguous());
  }
  const at::Tensor fmap1 = need2 ? fmap1_opt->contiguous() : at::Tensor();
  const at::Tensor fmap2 = need1 ? fmap2_opt->contiguous() : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES(grad1.scalar_type(), "corr1d_pyramid_backward_cpu", [&] {
    std::vector<const scalar_t*> gp;
    for (auto& t : g) gp.push_back(t.defined() ? t.const_data_ptr<scalar_t>() : nullptr);
    auto fill = [&](int64_t bh, scalar_t* tile) {
      std::memset(tile, 0, sizeof(scalar_t) * W1 * W2);
      for (int64_t l = 0; l < num_levels; ++l) {
        if (!gp[l]) continue;
        for (int64_t x = 0; x < W1; ++x) corr1d::unpool_row_add(gp[l] + (bh * W1 + x) * ws[l], ws[l], l, tile + x * W2);
      }
    };
    row_tile_backward<scalar_t>(fmap1, fmap2, grad1, grad2, B, H, W1, W2, scale, need1, need2, fill);
  });
  return {grad1, grad2};
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> corr1d::block_backward(at::TensorList grads, at::TensorList coords_list,
                                                          const at::Tensor& fmap1_in, const at::Tensor& fmap2_in,
                                                          int64_t num_levels, int64_t radius, double scale, bool need1,
                                                          bool need2) {
  corr1d::check_fmaps(fmap1_in, fmap2_in, num_levels);
  corr1d::check_radius(radius);
  const int64_t B = fmap1_in.size(0), C = fmap1_in.size(1), H = fmap1_in.size(2), W1 = fmap1_in.size(3);
  const int64_t W2 = fmap2_in.size(3);
  const int64_t K = 2 * radius + 1, K1 = K + 1, L = num_levels;
  TORCH_CHECK(grads.size() == coords_list.size(), "grads and coords must hold one tensor per lookup, got ",
              grads.size(), " and ", coords_list.size());
  for (size_t t = 0; t < grads.size(); ++t) {
    const at::Tensor& g = grads[t];
    const at::Tensor& c = coords_list[t];
    TORCH_CHECK(g.dim() == 4 && g.size(0) == B && g.size(1) == L * K && g.size(2) == H && g.size(3) == W1, "grads[",
                t, "] must have shape (", B, ", ", L * K, ", ", H, ", ", W1, "), got ", shape_str(g));
    corr1d::check_coords(c, fmap1_in, "fmap1");
    TORCH_CHECK(c.size(0) == B && c.size(2) == H && c.size(3) == W1, "coords[", t, "] must have shape (", B,
                ", 1 or 2, ", H, ", ", W1, "), got ", shape_str(c));
    RAFT_MSF_CHECK_SAME_DTYPE(g, fmap1_in, "grads", "fmap1");
  }
  at::Tensor grad1 = need1 ? at::empty_like(fmap1_in, at::MemoryFormat::Contiguous)
                           : at::zeros_like(fmap1_in, at::MemoryFormat::Contiguous);
  at::Tensor grad2 = need2 ? at::empty_like(fmap2_in, at::MemoryFormat::Contiguous)
                           : at::zeros_like(fmap2_in, at::MemoryFormat::Contiguous);
  if (B * H * W1 == 0 || W2 == 0 || C == 0 || (!need1 && !need2) || grads.empty()) {
    grad1.zero_();
    grad2.zero_();
    return {grad1, grad2};
  }
  const at::Tensor fmap1 = fmap1_in.contiguous(), fmap2 = fmap2_in.contiguous();
  const int64_t T = static_cast<int64_t>(grads.size());
  AT_DISPATCH_FLOATING_TYPES(grad1.scalar_type(), "corr1d_block_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    // Read the lookups' gradients and centres through their strides (expanded gradients,
    // e.g. of a mean, are never materialised).
    std::vector<const scalar_t*> gp, cp;
    std::vector<std::array<int64_t, 4>> gs, cs;
    for (int64_t t = 0; t < T; ++t) {
      gp.push_back(grads[t].const_data_ptr<scalar_t>());
      cp.push_back(coords_list[t].const_data_ptr<scalar_t>());
      gs.push_back({grads[t].stride(0), grads[t].stride(1), grads[t].stride(2), grads[t].stride(3)});
      cs.push_back({coords_list[t].stride(0), coords_list[t].stride(1), coords_list[t].stride(2),
                    coords_list[t].stride(3)});
    }
    // Per image row: each lookup's lattice gradients are summed in a (W1, W2 >> l) tile per
    // level (lookup-major, then level, then query: a level's K gradient channels are read as
    // K sequential streams), and each coarser level tile is un-pooled into the level-0 tile
    // once at the end (not once per lookup and query). The summation order is fixed by the
    // loops, never by the threads.
    int64_t coarse = 0;
    for (int64_t l = 1; l < L; ++l) coarse += W1 * (W2 >> l);
    auto fill = [&](int64_t bh, scalar_t* tile) {
      std::memset(tile, 0, sizeof(scalar_t) * W1 * W2);
      std::vector<scalar_t> coarse_tiles(static_cast<size_t>(coarse));
      std::vector<scalar_t*> level_tile(L);
      level_tile[0] = tile;
      for (int64_t l = 1, off = 0; l < L; off += W1 * (W2 >> l), ++l) level_tile[l] = coarse_tiles.data() + off;
      const int64_t b = bh / H, h = bh - b * H;
      std::vector<acc_t> g(K1);
      for (int64_t t = 0; t < T; ++t) {
        const scalar_t* crow = cp[t] + b * cs[t][0] + h * cs[t][2];
        const scalar_t* grow = gp[t] + b * gs[t][0] + h * gs[t][2];
        for (int64_t l = 0; l < L; ++l) {
          const int64_t w = W2 >> l;
          const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
          for (int64_t x1 = 0; x1 < W1; ++x1) {
            const acc_t x = static_cast<acc_t>(crow[x1 * cs[t][3]]);
            const auto win = corr1d::make_window<acc_t>(x * inv, w, radius);
            if (!win.active) continue;
            if (!corr1d::scatter_window(grow + x1 * gs[t][3] + l * K * gs[t][1], gs[t][1], win, K, g.data())) continue;
            int64_t lo, hi;
            corr::lattice_range(win.x0, w, K1, lo, hi);
            scalar_t* dst = level_tile[l] + x1 * w + win.x0;
            for (int64_t i = lo; i < hi; ++i) dst[i] += static_cast<scalar_t>(g[i]);
          }
        }
      }
      for (int64_t l = 1; l < L; ++l) {
        const int64_t w = W2 >> l;
        for (int64_t x1 = 0; x1 < W1; ++x1) corr1d::unpool_row_add(level_tile[l] + x1 * w, w, l, tile + x1 * W2);
      }
    };
    row_tile_backward<scalar_t>(fmap1, fmap2, grad1, grad2, B, H, W1, W2, scale, need1, need2, fill);
  });
  return {grad1, grad2};
}

namespace {

std::tuple<at::Tensor, at::Tensor> corr1d_block_backward_cpu(at::TensorList grads, at::TensorList coords,
                                                             const at::Tensor& fmap1, const at::Tensor& fmap2,
                                                             int64_t num_levels, int64_t radius, double scale,
                                                             bool need1, bool need2) {
  return corr1d::block_backward(grads, coords, fmap1, fmap2, num_levels, radius, scale, need1, need2);
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr1d_pyramid", &corr1d_pyramid_cpu);
  m.impl("_corr1d_pyramid_backward", &corr1d_pyramid_backward_cpu);
  m.impl("_corr1d_block_backward", &corr1d_block_backward_cpu);
}

}  // namespace raft_msf
