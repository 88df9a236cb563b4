// CPU kernels of corr1d_lookup_alt and _corr1d_lookup_alt_backward (contracts: ../corr1d_ops.h).
//
// The volume is never stored: image rows (b, h) run in parallel and each thread holds only the
// current row's volume slice, a (W1, W2) tile made by one GEMM (corr1d::row_correlation) and
// pooled into its coarser levels, looks the row's W1 queries up in it and drops it. Extra
// memory: one tile pyramid per thread, O(W1*W2), against O(B*H*W1*W2) for the stored volume;
// the arithmetic is the pyramid build's, so a lookup costs about one build plus one lookup.
// Backward: the features' gradient is CorrBlock1D's one-pass backward with one lookup (per row:
// lattice gradients un-pooled into a tile, two GEMMs); the coords gradient recomputes the tiles.
// Every output element has one writer: the same bits for any thread count.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ThreadLocalState.h>
#include <torch/library.h>

#include <vector>

#include "checks.h"
#include "corr1d_kernel_common.h"

namespace raft_msf {
namespace {

void check_alt_args(const at::Tensor& fmap1, const at::Tensor& fmap2, const at::Tensor& coords, int64_t num_levels,
                    int64_t radius) {
  corr1d::check_fmaps(fmap1, fmap2, num_levels);
  corr1d::check_coords(coords, fmap1, "fmap1");
  TORCH_CHECK(coords.size(0) == fmap1.size(0) && coords.size(2) == fmap1.size(2) && coords.size(3) == fmap1.size(3),
              "coords must have shape (B, 1 or 2, H, W1) with (B, H, W1) = (", fmap1.size(0), ", ", fmap1.size(2),
              ", ", fmap1.size(3), ") to match fmap1, got ", shape_str(coords));
  corr1d::check_radius(radius);
}

// Runs `per_query(n, rows)` for every query n of every image row, with rows[l] the query's
// level-l row of the row's tile pyramid (built on the fly, one per thread).
template <typename scalar_t, typename PerQuery>
void for_each_row_tile(const at::Tensor& fmap1, const at::Tensor& fmap2, int64_t num_levels, double scale,
                       const PerQuery& per_query) {
  const int64_t B = fmap1.size(0), H = fmap1.size(2), W1 = fmap1.size(3), W2 = fmap2.size(3);
  std::vector<int64_t> ws;
  for (int64_t l = 0; l < num_levels; ++l) ws.push_back(W2 >> l);
  const at::ThreadLocalState tls;
  at::parallel_for(0, B * H, 1, [&](int64_t rb, int64_t re) {
    at::ThreadLocalStateGuard guard(tls);
    std::vector<at::Tensor> tiles;
    std::vector<scalar_t*> tp;
    for (int64_t l = 0; l < num_levels; ++l) {
      tiles.push_back(at::empty({W1, ws[l]}, fmap1.options()));
      tp.push_back(tiles.back().mutable_data_ptr<scalar_t>());
    }
    std::vector<const scalar_t*> rows(num_levels);
    for (int64_t bh = rb; bh < re; ++bh) {
      corr1d::row_correlation(fmap1, fmap2, bh / H, bh % H, scale, tiles[0]);
      corr1d::pool_query_rows<scalar_t>(tp, ws, W1);
      for (int64_t x1 = 0; x1 < W1; ++x1) {
        for (int64_t l = 0; l < num_levels; ++l) rows[l] = tp[l] + x1 * ws[l];
        per_query(bh * W1 + x1, rows.data(), ws.data());
      }
    }
  });
}

at::Tensor corr1d_lookup_alt_cpu(const at::Tensor& fmap1_in, const at::Tensor& fmap2_in, const at::Tensor& coords_in,
                                 int64_t num_levels, int64_t radius, double scale) {
  check_alt_args(fmap1_in, fmap2_in, coords_in, num_levels, radius);
  const int64_t B = fmap1_in.size(0), C = fmap1_in.size(1), H = fmap1_in.size(2), W1 = fmap1_in.size(3);
  const int64_t CC = coords_in.size(1), K = 2 * radius + 1, L = num_levels, HW1 = H * W1;
  at::Tensor out = at::empty({B, L * K, H, W1}, fmap1_in.options());
  if (out.numel() == 0) return out;
  if (C == 0) return out.zero_();
  const at::Tensor fmap1 = fmap1_in.contiguous(), fmap2 = fmap2_in.contiguous(), coords = coords_in.contiguous();
  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr1d_lookup_alt_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    for_each_row_tile<scalar_t>(fmap1, fmap2, L, scale, [&](int64_t n, const scalar_t* const* rows, const int64_t* ws) {
      acc_t v[2 * 64 + 2];
      const int64_t b = n / HW1, p = n - b * HW1;
      corr1d::lookup_query(rows, ws, L, static_cast<acc_t>(cp[b * CC * HW1 + p]), radius, op + b * L * K * HW1 + p,
                           HW1, v);
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> corr1d_lookup_alt_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& fmap1_in, const at::Tensor& fmap2_in, const at::Tensor& coords_in,
    int64_t num_levels, int64_t radius, double scale, bool need1, bool need2, bool need_coords) {
  check_alt_args(fmap1_in, fmap2_in, coords_in, num_levels, radius);
  const int64_t B = fmap1_in.size(0), C = fmap1_in.size(1), H = fmap1_in.size(2), W1 = fmap1_in.size(3);
  const int64_t CC = coords_in.size(1), K = 2 * radius + 1, L = num_levels, HW1 = H * W1;
  TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == B && grad_in.size(1) == L * K && grad_in.size(2) == H &&
                  grad_in.size(3) == W1,
              "grad must have shape (", B, ", ", L * K, ", ", H, ", ", W1, "), got ", shape_str(grad_in));
  RAFT_MSF_CHECK_SAME_DTYPE(grad_in, fmap1_in, "grad", "fmap1");
  auto [g1, g2] = corr1d::block_backward({grad_in}, {coords_in}, fmap1_in, fmap2_in, num_levels, radius, scale, need1,
                                         need2);
  at::Tensor gcoords = at::zeros_like(coords_in, at::MemoryFormat::Contiguous);
  if (!need_coords || B * HW1 == 0 || C == 0) return {g1, g2, gcoords};
  const at::Tensor fmap1 = fmap1_in.contiguous(), fmap2 = fmap2_in.contiguous(), coords = coords_in.contiguous();
  const at::Tensor grad = grad_in.contiguous();
  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr1d_lookup_alt_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    const scalar_t* gp = grad.const_data_ptr<scalar_t>();
    scalar_t* gcp = gcoords.mutable_data_ptr<scalar_t>();
    for_each_row_tile<scalar_t>(fmap1, fmap2, L, scale, [&](int64_t n, const scalar_t* const* rows, const int64_t* ws) {
      acc_t v[2 * 64 + 2];
      const int64_t b = n / HW1, p = n - b * HW1;
      const acc_t x = static_cast<acc_t>(cp[b * CC * HW1 + p]);
      gcp[b * CC * HW1 + p] = static_cast<scalar_t>(
          corr1d::lookup_query_coords_grad(rows, ws, L, x, radius, gp + b * L * K * HW1 + p, HW1, v));
    });
  });
  return {g1, g2, gcoords};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr1d_lookup_alt", &corr1d_lookup_alt_cpu);
  m.impl("_corr1d_lookup_alt_backward", &corr1d_lookup_alt_backward_cpu);
}

}  // namespace raft_msf
