// CPU kernels of corr1d_lookup_alt and _corr1d_lookup_alt_backward (contracts: ../corr1d_ops.h).
//
// No volume: fmap1 is taken channels-last (B, H*W1, C) and pre-scaled, every level of fmap2 is
// average-pooled by 2 along W and taken channels-last (B, H, w_l, C); a lookup computes the K+1
// lattice dot products of its level and combines them linearly.
// Backward: a query (b, h, w1) reads only row (b, h) of both maps, so the work is split by image
// rows and every gradient element has one writer: no buffers, no atomics, the same bits for any
// thread count.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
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

// v[i] = <f1row, level_row[x0 + i]>, zero outside the row.
template <typename scalar_t, typename acc_t>
inline void lattice_dots(const scalar_t* f1row, const scalar_t* level_row, int64_t w, int64_t C,
                         const corr::Window<acc_t>& win, int64_t K1, acc_t* v) {
  int64_t lo, hi;
  corr::lattice_range(win.x0, w, K1, lo, hi);
  for (int64_t i = 0; i < K1; ++i)
    v[i] = (i >= lo && i < hi) ? static_cast<acc_t>(corr::dot(f1row, level_row + (win.x0 + i) * C, C)) : acc_t(0);
}

at::Tensor corr1d_lookup_alt_cpu(const at::Tensor& fmap1, const at::Tensor& fmap2, const at::Tensor& coords_in,
                                 int64_t num_levels, int64_t radius, double scale) {
  check_alt_args(fmap1, fmap2, coords_in, num_levels, radius);
  const int64_t B = fmap1.size(0), C = fmap1.size(1), H = fmap1.size(2), W1 = fmap1.size(3);
  const int64_t CC = coords_in.size(1), K = 2 * radius + 1, K1 = K + 1, L = num_levels, HW1 = H * W1;
  at::Tensor out = at::empty({B, L * K, H, W1}, fmap1.options());
  if (out.numel() == 0) return out;
  const at::Tensor coords = coords_in.contiguous();
  const at::Tensor f1 = corr::scaled_channels_last(fmap1, scale);  // (B, H*W1, C)
  const std::vector<at::Tensor> pf2 = corr1d::pooled_rows_channels_last(fmap2.contiguous(), L);
  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr1d_lookup_alt_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    std::vector<const scalar_t*> lp;
    std::vector<int64_t> ws;
    for (auto& t : pf2) {
      lp.push_back(t.const_data_ptr<scalar_t>());
      ws.push_back(t.size(2));
    }
    const scalar_t* f1p = f1.const_data_ptr<scalar_t>();
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(1, L * K1 * C));
    at::parallel_for(0, B * HW1, grain, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> v(K1);
      for (int64_t n = begin; n < end; ++n) {
        const int64_t b = n / HW1, p = n - b * HW1, h = p / W1;
        const acc_t x = static_cast<acc_t>(cp[b * CC * HW1 + p]);
        const scalar_t* f1row = f1p + n * C;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t w = ws[l];
          const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
          const auto win = corr1d::make_window<acc_t>(x * inv, w, radius);
          scalar_t* o = op + (b * L + l) * K * HW1 + p;
          if (!win.active) {
            for (int64_t a = 0; a < K; ++a) o[a * HW1] = scalar_t(0);
            continue;
          }
          lattice_dots(f1row, lp[l] + (b * H + h) * w * C, w, C, win, K1, v.data());
          corr1d::combine_window(v.data(), win, K, o, HW1);
        }
      }
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> corr1d_lookup_alt_backward_cpu(
    const at::Tensor& grad_in, const at::Tensor& fmap1, const at::Tensor& fmap2, const at::Tensor& coords_in,
    int64_t num_levels, int64_t radius, double scale, bool need1, bool need2, bool need_coords) {
  check_alt_args(fmap1, fmap2, coords_in, num_levels, radius);
  const int64_t B = fmap1.size(0), C = fmap1.size(1), H = fmap1.size(2), W1 = fmap1.size(3);
  const int64_t CC = coords_in.size(1), K = 2 * radius + 1, K1 = K + 1, L = num_levels, HW1 = H * W1;
  TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == B && grad_in.size(1) == L * K && grad_in.size(2) == H &&
                  grad_in.size(3) == W1,
              "grad must have shape (", B, ", ", L * K, ", ", H, ", ", W1, "), got ", shape_str(grad_in));
  RAFT_MSF_CHECK_SAME_DTYPE(grad_in, fmap1, "grad", "fmap1");
  const auto opts = fmap1.options();
  at::Tensor gcoords = at::zeros_like(coords_in, at::MemoryFormat::Contiguous);
  at::Tensor gf1 = at::zeros({B, HW1, C}, opts);
  at::Tensor gf2 = at::zeros(fmap2.sizes(), opts);
  if (B * HW1 == 0 || C == 0 || (!need1 && !need2 && !need_coords)) {
    return {gf1.transpose(1, 2).reshape(fmap1.sizes()).contiguous(), gf2, gcoords};
  }
  const at::Tensor coords = coords_in.contiguous();
  const at::Tensor grad = grad_in.contiguous();
  const at::Tensor f1 = corr::scaled_channels_last(fmap1, scale);
  const std::vector<at::Tensor> pf2 = corr1d::pooled_rows_channels_last(fmap2.contiguous(), L);
  std::vector<at::Tensor> gpf2;
  if (need2)
    for (const auto& t : pf2) gpf2.push_back(at::zeros(t.sizes(), opts));
  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr1d_lookup_alt_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    std::vector<const scalar_t*> lp;
    std::vector<scalar_t*> glp;
    std::vector<int64_t> ws;
    for (auto& t : pf2) {
      lp.push_back(t.const_data_ptr<scalar_t>());
      ws.push_back(t.size(2));
    }
    for (auto& t : gpf2) glp.push_back(t.mutable_data_ptr<scalar_t>());
    const scalar_t* f1p = f1.const_data_ptr<scalar_t>();
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    const scalar_t* gp = grad.const_data_ptr<scalar_t>();
    scalar_t* gf1p = gf1.mutable_data_ptr<scalar_t>();
    scalar_t* gcp = gcoords.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, B * H, 1, [&](int64_t rb, int64_t re) {
      std::vector<acc_t> g(K1), v(K1);
      for (int64_t bh = rb; bh < re; ++bh) {
        const int64_t b = bh / H;
        for (int64_t n = bh * W1; n < (bh + 1) * W1; ++n) {
          const int64_t p = n - b * HW1;
          const acc_t x = static_cast<acc_t>(cp[b * CC * HW1 + p]);
          const scalar_t* f1row = f1p + n * C;
          scalar_t* gf1row = gf1p + n * C;
          acc_t gx_total = 0;
          for (int64_t l = 0; l < L; ++l) {
            const int64_t w = ws[l];
            const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
            const auto win = corr1d::make_window<acc_t>(x * inv, w, radius);
            if (!win.active) continue;
            const scalar_t* G = gp + (b * L + l) * K * HW1 + p;
            if (!corr1d::scatter_window(G, HW1, win, K, g.data())) continue;
            const scalar_t* level_row = lp[l] + bh * w * C;
            if (need_coords) {
              lattice_dots(f1row, level_row, w, C, win, K1, v.data());
              gx_total += corr1d::window_coords_grad(G, HW1, v.data(), K) * inv;
            }
            if (!need1 && !need2) continue;
            int64_t lo, hi;
            corr::lattice_range(win.x0, w, K1, lo, hi);
            for (int64_t i = lo; i < hi; ++i) {
              if (g[i] == 0) continue;
              const int64_t q = win.x0 + i;
              if (need1) corr::axpy(static_cast<scalar_t>(g[i]), level_row + q * C, gf1row, C);
              if (need2) corr::axpy(static_cast<scalar_t>(g[i]), f1row, glp[l] + (bh * w + q) * C, C);
            }
          }
          if (need_coords) gcp[b * CC * HW1 + p] = static_cast<scalar_t>(gx_total);
        }
      }
    });
  });
  // d fmap1 = scale * d f1 (f1 = scale * fmap1); d fmap2 through the adjoint of each level's pooling.
  at::Tensor g1 = gf1.mul_(scale).transpose(1, 2).reshape(fmap1.sizes()).contiguous();
  for (size_t l = 0; l < gpf2.size(); ++l) corr1d::unpool_rows_add(gf2, gpf2[l].permute({0, 3, 1, 2}), static_cast<int64_t>(l));
  return {g1, gf2, gcoords};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr1d_lookup_alt", &corr1d_lookup_alt_cpu);
  m.impl("_corr1d_lookup_alt_backward", &corr1d_lookup_alt_backward_cpu);
}

}  // namespace raft_msf
