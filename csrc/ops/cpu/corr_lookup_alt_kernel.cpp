// CPU kernels of corr_lookup_alt and _corr_lookup_alt_backward (contracts: ../corr_ops.h).
//
// No volume: fmap1 is taken channels-last (B*H1*W1, C) and pre-scaled, every level of fmap2
// is average-pooled and taken channels-last (B, h, w, C); a lookup computes the (K+1)^2
// lattice dot products of its level and combines them bilinearly.
// Backward: grad_fmap1 rows are owned by their query; grad_fmap2 is scattered into one
// buffer per chunk (chunks by problem size, corr::scatter_chunks), reduced in chunk order.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <vector>

#include "checks.h"
#include "corr_checks.h"
#include "corr_kernel_common.h"

namespace raft_msf {
namespace {

void check_alt_args(const at::Tensor& fmap1, const at::Tensor& fmap2, const at::Tensor& coords, int64_t num_levels,
                    int64_t radius) {
  RAFT_MSF_CHECK_DIM(fmap1, 4, "fmap1", "(B, C, H1, W1)");
  RAFT_MSF_CHECK_DIM(fmap2, 4, "fmap2", "(B, C, H2, W2)");
  RAFT_MSF_CHECK_DIM(coords, 4, "coords", "(B, 2, H1, W1)");
  RAFT_MSF_CHECK_SIZE(coords, 1, 2, "coords", "size(1) (x, y)");
  RAFT_MSF_CHECK_FLOATING(fmap1, "fmap1");
  RAFT_MSF_CHECK_SAME_DTYPE(fmap1, fmap2, "fmap1", "fmap2");
  RAFT_MSF_CHECK_SAME_DTYPE(fmap1, coords, "fmap1", "coords");
  RAFT_MSF_CHECK_CPU(fmap1, "fmap1");
  RAFT_MSF_CHECK_CPU(fmap2, "fmap2");
  RAFT_MSF_CHECK_CPU(coords, "coords");
  TORCH_CHECK(fmap1.size(0) == fmap2.size(0), "fmap1 and fmap2 must have the same batch size, got ", fmap1.size(0),
              " and ", fmap2.size(0));
  TORCH_CHECK(fmap1.size(1) == fmap2.size(1), "fmap1 and fmap2 must have the same channel count, got ",
              fmap1.size(1), " and ", fmap2.size(1));
  TORCH_CHECK(coords.size(0) == fmap1.size(0) && coords.size(2) == fmap1.size(2) && coords.size(3) == fmap1.size(3),
              "coords must have shape (B, 2, H1, W1) = (", fmap1.size(0), ", 2, ", fmap1.size(2), ", ", fmap1.size(3),
              ") to match fmap1, got ", shape_str(coords));
  TORCH_CHECK(radius >= 0, "radius must be >= 0, got ", radius);
  TORCH_CHECK(radius <= 64, "radius must be <= 64, got ", radius);
  TORCH_CHECK(num_levels >= 1, "num_levels must be >= 1, got ", num_levels);
  TORCH_CHECK(num_levels <= 16, "num_levels must be <= 16, got ", num_levels);
  TORCH_CHECK((fmap2.size(2) >> (num_levels - 1)) >= 1 && (fmap2.size(3) >> (num_levels - 1)) >= 1,
              "fmap2 is too small for num_levels = ", num_levels, ": its H2 x W2 = ", fmap2.size(2), " x ",
              fmap2.size(3), " must be at least ", int64_t(1) << (num_levels - 1), " x ",
              int64_t(1) << (num_levels - 1));
}

// The backward's operands: whichever feature maps are given must have the recorded sizes (the
// kernel reads them with those sizes), and the sizes, coords and grad must agree with each other.
void check_alt_backward_args(const at::Tensor& grad, const std::optional<at::Tensor>& fmap1,
                             const std::optional<at::Tensor>& fmap2, const at::Tensor& coords,
                             at::IntArrayRef fmap1_size, at::IntArrayRef fmap2_size, int64_t num_levels,
                             int64_t radius) {
  TORCH_CHECK(fmap1_size.size() == 4, "fmap1_size must have 4 entries (B, C, H1, W1), got ", fmap1_size.size());
  TORCH_CHECK(fmap2_size.size() == 4, "fmap2_size must have 4 entries (B, C, H2, W2), got ", fmap2_size.size());
  for (int d = 0; d < 4; ++d)
    TORCH_CHECK(fmap1_size[d] >= 0 && fmap2_size[d] >= 0, "fmap1_size and fmap2_size must be non-negative, got ",
                fmap1_size, " and ", fmap2_size);
  TORCH_CHECK(fmap1_size[0] == fmap2_size[0] && fmap1_size[1] == fmap2_size[1],
              "fmap1_size and fmap2_size must have the same batch size and channel count, got ", fmap1_size, " and ",
              fmap2_size);
  TORCH_CHECK(num_levels >= 1 && num_levels <= 16, "num_levels must be in [1, 16], got ", num_levels);
  TORCH_CHECK(radius >= 0 && radius <= 64, "radius must be in [0, 64], got ", radius);
  TORCH_CHECK((fmap2_size[2] >> (num_levels - 1)) >= 1 && (fmap2_size[3] >> (num_levels - 1)) >= 1,
              "fmap2_size ", fmap2_size, " is too small for num_levels = ", num_levels);
  RAFT_MSF_CHECK_DIM(coords, 4, "coords", "(B, 2, H1, W1)");
  TORCH_CHECK(coords.size(0) == fmap1_size[0] && coords.size(1) == 2 && coords.size(2) == fmap1_size[2] &&
                  coords.size(3) == fmap1_size[3],
              "coords must have shape (B, 2, H1, W1) = (", fmap1_size[0], ", 2, ", fmap1_size[2], ", ", fmap1_size[3],
              ") to match fmap1_size, got ", shape_str(coords));
  RAFT_MSF_CHECK_FLOATING(coords, "coords");
  RAFT_MSF_CHECK_CPU(coords, "coords");
  RAFT_MSF_CHECK_SAME_DTYPE(grad, coords, "grad", "coords");
  RAFT_MSF_CHECK_CPU(grad, "grad");
  if (fmap1.has_value()) {
    TORCH_CHECK(fmap1->sizes() == fmap1_size, "fmap1 must have shape fmap1_size = ", fmap1_size, ", got ",
                shape_str(*fmap1));
    RAFT_MSF_CHECK_SAME_DTYPE(*fmap1, coords, "fmap1", "coords");
    RAFT_MSF_CHECK_CPU(*fmap1, "fmap1");
  }
  if (fmap2.has_value()) {
    TORCH_CHECK(fmap2->sizes() == fmap2_size, "fmap2 must have shape fmap2_size = ", fmap2_size, ", got ",
                shape_str(*fmap2));
    RAFT_MSF_CHECK_SAME_DTYPE(*fmap2, coords, "fmap2", "coords");
    RAFT_MSF_CHECK_CPU(*fmap2, "fmap2");
  }
}

using corr::pooled_channels_last;
using corr::scaled_channels_last;

template <typename scalar_t>
struct Levels {
  std::vector<const scalar_t*> ptr;
  std::vector<int64_t> h, w;
};

// Lattice values v[i*(K+1)+j] = <f1row, pf2[row, col]> (zero outside).
template <typename scalar_t, typename acc_t>
inline void lattice_dots(const scalar_t* f1row, const scalar_t* level_b, int64_t h, int64_t w, int64_t C,
                         const corr::Window<acc_t>& win, int64_t K1, acc_t* v) {
  for (int64_t i = 0; i < K1 * K1; ++i) v[i] = 0;
  int64_t ilo, ihi, jlo, jhi;
  corr::lattice_range(win.x0, w, K1, ilo, ihi);
  corr::lattice_range(win.y0, h, K1, jlo, jhi);
  for (int64_t j = jlo; j < jhi; ++j) {
    const scalar_t* rowp = level_b + ((win.y0 + j) * w + win.x0) * C;
    for (int64_t i = ilo; i < ihi; ++i) v[i * K1 + j] = static_cast<acc_t>(corr::dot(f1row, rowp + i * C, C));
  }
}

at::Tensor corr_lookup_alt_cpu(const at::Tensor& fmap1, const at::Tensor& fmap2, const at::Tensor& coords_in,
                               int64_t num_levels, int64_t radius, double scale) {
  check_alt_args(fmap1, fmap2, coords_in, num_levels, radius);
  const int64_t B = fmap1.size(0), C = fmap1.size(1), H1 = fmap1.size(2), W1 = fmap1.size(3);
  const int64_t K = 2 * radius + 1, K1 = K + 1, KK = K * K, L = num_levels, HW1 = H1 * W1;
  at::Tensor out = at::empty({B, L * KK, H1, W1}, fmap1.options());
  if (out.numel() == 0) return out;
  at::Tensor coords = coords_in.contiguous();
  at::Tensor f1 = scaled_channels_last(fmap1, scale);  // (B, HW1, C)
  std::vector<at::Tensor> pf2 = pooled_channels_last(fmap2.contiguous(), L);
  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr_lookup_alt_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    Levels<scalar_t> lv;
    for (auto& t : pf2) {
      lv.ptr.push_back(t.const_data_ptr<scalar_t>());
      lv.h.push_back(t.size(1));
      lv.w.push_back(t.size(2));
    }
    const scalar_t* f1p = f1.const_data_ptr<scalar_t>();
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    scalar_t* op = out.mutable_data_ptr<scalar_t>();
    const int64_t N = B * HW1;
    at::parallel_for(0, N, 1, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> v(K1 * K1);
      for (int64_t n = begin; n < end; ++n) {
        const int64_t b = n / HW1, p = n - b * HW1;
        const acc_t x = static_cast<acc_t>(cp[(2 * b) * HW1 + p]);
        const acc_t y = static_cast<acc_t>(cp[(2 * b + 1) * HW1 + p]);
        const scalar_t* f1row = f1p + n * C;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t h = lv.h[l], w = lv.w[l];
          const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
          const auto win = corr::make_window<acc_t>(x * inv, y * inv, h, w, radius);
          scalar_t* o = op + (b * L + l) * KK * HW1 + p;
          if (!win.active) {
            for (int64_t c = 0; c < KK; ++c) o[c * HW1] = scalar_t(0);
            continue;
          }
          lattice_dots(f1row, lv.ptr[l] + b * h * w * C, h, w, C, win, K1, v.data());
          corr::combine_window(v.data(), win, K, o, HW1);
        }
      }
    });
  });
  return out;
}

// Core of every volume-free backward, on channels-last operands:
//   f1 (B, H1*W1, C) (already scaled), pf2[l] (B, h_l, w_l, C), coords (B, 2, H1, W1), grad (B, L*K*K, H1, W1).
// The lookup is out = combine(<f1[n], pf2[l][q]>); returns d f1 (B, H1*W1, C), d pf2[l] (B, h_l, w_l, C)
// (an empty list unless need_pf2) and d coords. f1 may be undefined when neither need_pf2 nor
// need_coords; pf2 must always be given (its shapes define the levels).
std::tuple<at::Tensor, std::vector<at::Tensor>, at::Tensor> window_backward_cl(
    const at::Tensor& grad_in, const at::Tensor& f1, const std::vector<at::Tensor>& pf2, const at::Tensor& coords_in,
    int64_t C, int64_t radius, bool need_f1, bool need_pf2, bool need_coords) {
  const int64_t B = coords_in.size(0), H1 = coords_in.size(2), W1 = coords_in.size(3);
  const int64_t K = 2 * radius + 1, K1 = K + 1, KK = K * K, L = static_cast<int64_t>(pf2.size()), HW1 = H1 * W1;
  TORCH_CHECK(grad_in.dim() == 4 && grad_in.size(0) == B && grad_in.size(1) == L * KK && grad_in.size(2) == H1 &&
                  grad_in.size(3) == W1,
              "grad must have shape (", B, ", ", L * KK, ", ", H1, ", ", W1, "), got ", shape_str(grad_in));
  const auto opts = grad_in.options();
  at::Tensor gcoords = at::zeros_like(coords_in, at::MemoryFormat::Contiguous);
  at::Tensor gf1 = at::zeros({B, HW1, C}, opts);
  std::vector<int64_t> hs, ws, offs;
  int64_t total = 0;
  for (int64_t l = 0; l < L; ++l) {
    hs.push_back(pf2[l].size(1));
    ws.push_back(pf2[l].size(2));
    offs.push_back(total);
    total += B * hs.back() * ws.back() * C;
  }
  const int64_t N = B * HW1;
  const int64_t chunks = need_pf2 ? corr::scatter_chunks(N, total) : 1;
  at::Tensor buf = need_pf2 ? at::zeros({chunks, total}, opts) : at::Tensor();
  auto pooled_grads = [&]() {
    std::vector<at::Tensor> out;
    if (!need_pf2) return out;
    at::Tensor first = buf[0];
    for (int64_t l = 0; l < L; ++l) out.push_back(first.narrow(0, offs[l], B * hs[l] * ws[l] * C).view({B, hs[l], ws[l], C}));
    return out;
  };
  if (N == 0 || C == 0 || (!need_f1 && !need_pf2 && !need_coords)) return {gf1, pooled_grads(), gcoords};
  at::Tensor coords = coords_in.contiguous();
  at::Tensor grad = grad_in.contiguous();
  std::vector<at::Tensor> pf2c;
  for (const auto& t : pf2) pf2c.push_back(t.contiguous());
  at::Tensor f1c = f1.defined() ? f1.contiguous() : f1;
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "corr_window_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    std::vector<const scalar_t*> pf2p;
    for (auto& t : pf2c) pf2p.push_back(t.const_data_ptr<scalar_t>());
    const scalar_t* f1p = f1c.defined() ? f1c.const_data_ptr<scalar_t>() : nullptr;
    const scalar_t* cp = coords.const_data_ptr<scalar_t>();
    const scalar_t* gp = grad.const_data_ptr<scalar_t>();
    scalar_t* gf1p = gf1.mutable_data_ptr<scalar_t>();
    scalar_t* gcp = gcoords.mutable_data_ptr<scalar_t>();
    scalar_t* bufp = need_pf2 ? buf.mutable_data_ptr<scalar_t>() : nullptr;
    auto run_queries = [&](int64_t qbegin, int64_t qend, scalar_t* chunk_buf) {
      std::vector<acc_t> g(K1 * K1), v(K1 * K1);
      for (int64_t n = qbegin; n < qend; ++n) {
        const int64_t b = n / HW1, p = n - b * HW1;
        const acc_t x = static_cast<acc_t>(cp[(2 * b) * HW1 + p]);
        const acc_t y = static_cast<acc_t>(cp[(2 * b + 1) * HW1 + p]);
        const scalar_t* f1row = f1p ? f1p + n * C : nullptr;
        scalar_t* gf1row = gf1p + n * C;
        acc_t gx_total = 0, gy_total = 0;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t h = hs[l], w = ws[l];
          const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
          const auto win = corr::make_window<acc_t>(x * inv, y * inv, h, w, radius);
          if (!win.active) continue;
          const scalar_t* G = gp + (b * L + l) * KK * HW1 + p;
          if (!corr::scatter_window(G, HW1, win, K, g.data())) continue;
          if (need_coords) {
            lattice_dots(f1row, pf2p[l] + b * h * w * C, h, w, C, win, K1, v.data());
            acc_t gx, gy;
            corr::window_coords_grad(G, HW1, v.data(), win, K, gx, gy);
            gx_total += gx * inv;
            gy_total += gy * inv;
          }
          if (!need_f1 && !need_pf2) continue;
          int64_t ilo, ihi, jlo, jhi;
          corr::lattice_range(win.x0, w, K1, ilo, ihi);
          corr::lattice_range(win.y0, h, K1, jlo, jhi);
          for (int64_t j = jlo; j < jhi; ++j) {
            const int64_t cell0 = (b * h + win.y0 + j) * w + win.x0;
            for (int64_t i = ilo; i < ihi; ++i) {
              const acc_t gij = g[i * K1 + j];
              if (gij == 0) continue;
              const int64_t cell = cell0 + i;
              if (need_f1) corr::axpy(static_cast<scalar_t>(gij), pf2p[l] + cell * C, gf1row, C);
              if (need_pf2) corr::axpy(static_cast<scalar_t>(gij), f1row, chunk_buf + offs[l] + cell * C, C);
            }
          }
        }
        if (need_coords) {
          gcp[(2 * b) * HW1 + p] = static_cast<scalar_t>(gx_total);
          gcp[(2 * b + 1) * HW1 + p] = static_cast<scalar_t>(gy_total);
        }
      }
    };
    if (need_pf2) {
      corr::chunked_scatter(N, chunks, total, bufp, run_queries);
    } else {
      at::parallel_for(0, N, 1, [&](int64_t qb, int64_t qe) { run_queries(qb, qe, nullptr); });
    }
  });
  return {gf1, pooled_grads(), gcoords};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> corr_lookup_alt_backward_cpu(
    const at::Tensor& grad_in, const std::optional<at::Tensor>& fmap1_opt, const std::optional<at::Tensor>& fmap2_opt,
    const at::Tensor& coords_in, at::IntArrayRef fmap1_size, at::IntArrayRef fmap2_size, int64_t num_levels,
    int64_t radius, double scale, bool need_fmap1, bool need_fmap2, bool need_coords) {
  check_alt_backward_args(grad_in, fmap1_opt, fmap2_opt, coords_in, fmap1_size, fmap2_size, num_levels, radius);
  TORCH_CHECK(!(need_fmap1 || need_coords) || fmap2_opt.has_value(),
              "_corr_lookup_alt_backward: fmap2 is required for the fmap1 or coords gradient");
  TORCH_CHECK(!(need_fmap2 || need_coords) || fmap1_opt.has_value(),
              "_corr_lookup_alt_backward: fmap1 is required for the fmap2 or coords gradient");
  const int64_t B = fmap1_size[0], C = fmap1_size[1], H1 = fmap1_size[2], W1 = fmap1_size[3];
  const int64_t H2 = fmap2_size[2], W2 = fmap2_size[3];
  const auto opts = grad_in.options();
  at::Tensor f1;
  if (fmap1_opt.has_value()) f1 = scaled_channels_last(*fmap1_opt, scale);
  std::vector<at::Tensor> pf2;
  if (fmap2_opt.has_value()) {
    pf2 = pooled_channels_last(fmap2_opt->contiguous(), num_levels);
  } else {
    // Only the level shapes are needed (grad_fmap2 alone): zero-stride placeholders.
    for (int64_t l = 0; l < num_levels; ++l)
      pf2.push_back(at::zeros({1}, opts).expand({B, H2 >> l, W2 >> l, C}));
  }
  auto [gf1_cl, gpf2, gcoords] = window_backward_cl(grad_in, f1, pf2, coords_in, C, radius, need_fmap1 && fmap2_opt.has_value(),
                                                    need_fmap2, need_coords);
  at::Tensor gf1 = gf1_cl.mul_(scale).transpose(1, 2).reshape({B, C, H1, W1}).contiguous();
  at::Tensor gf2 = at::zeros(fmap2_size, opts);
  for (size_t l = 0; l < gpf2.size(); ++l) corr::unpool_add(gf2, gpf2[l].permute({0, 3, 1, 2}), static_cast<int64_t>(l));
  return {gf1, gf2, gcoords};
}

// Fused CorrBlock lookup: forward from the pyramid (corr_lookup), backward on the cached
// channels-last operands (window_backward_cl).
std::tuple<at::Tensor, std::vector<at::Tensor>, at::Tensor> corr_lookup_fused_backward_cpu(
    const at::Tensor& grad, const at::Tensor& fmap1_cl, at::TensorList fmap2_cl, const at::Tensor& coords, int64_t radius,
    bool need_fmap1, bool need_fmap2, bool need_coords) {
  corr::check_fused_operands(fmap1_cl, fmap2_cl, coords, radius);
  RAFT_MSF_CHECK_SAME_DTYPE(grad, coords, "grad", "coords");
  RAFT_MSF_CHECK_CPU(grad, "grad");
  std::vector<at::Tensor> pf2(fmap2_cl.begin(), fmap2_cl.end());
  auto [gf1, gpf2, gc] =
      window_backward_cl(grad, fmap1_cl, pf2, coords, fmap1_cl.size(2), radius, need_fmap1, need_fmap2, need_coords);
  // The level gradients are slices of one buffer; an op's outputs must not alias each other.
  for (auto& t : gpf2) t = t.clone();
  return {gf1, gpf2, gc};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) {
  m.impl("corr_lookup_alt", &corr_lookup_alt_cpu);
  m.impl("_corr_lookup_alt_backward", &corr_lookup_alt_backward_cpu);
  m.impl("_corr_lookup_fused_backward", &corr_lookup_fused_backward_cpu);
}

}  // namespace raft_msf
