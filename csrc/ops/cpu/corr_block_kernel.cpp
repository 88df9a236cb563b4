// CPU kernel of _corr_block_backward (contracts: ../corr_ops.h): CorrBlock's one-pass
// feature backward over the output gradients of all its lookups.
//
// The volume's gradient is zero outside the (K+1)^2 lattices of the lookups, so it is never
// formed: per query row n and level l, the lattice gradients of every lookup (bilinear-weight
// scatter of its output gradient) are summed, in lookup order, into a small dense tile over
// the bounding box of the row's windows; then, with G that tile,
//   d f1[n]  += sum_q G[q] * pool_l(fmap2)[q]        (f1 = scale * fmap1, channels-last)
//   d pool_l(fmap2)[q] += G[q] * f1[n]
// as contiguous C-length loops on channels-last copies. Rows are owned by one parallel chunk;
// the fmap2 side goes to one buffer per chunk (chunks by problem size, corr::scatter_chunks),
// reduced in chunk order: the same bits on any thread count, no atomics. The adjoint of the 2x2
// average-pool chain then returns the pooled gradients to fmap2.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "checks.h"
#include "corr_kernel_common.h"

namespace raft_msf {
namespace {

// y[0:C] += sum_k c[k] * rows[k*C : (k+1)*C] for k < n, four rows per pass (zero groups skipped).
template <typename T>
inline void rows_axpy_impl(const T* c, const T* __restrict__ rows, int64_t n, int64_t C, T* __restrict__ y) {
  int64_t k = 0;
  for (; k + 4 <= n; k += 4) {
    const T c0 = c[k], c1 = c[k + 1], c2 = c[k + 2], c3 = c[k + 3];
    if (c0 == 0 && c1 == 0 && c2 == 0 && c3 == 0) continue;
    const T* __restrict__ r0 = rows + k * C;
    const T* __restrict__ r1 = r0 + C;
    const T* __restrict__ r2 = r1 + C;
    const T* __restrict__ r3 = r2 + C;
    for (int64_t i = 0; i < C; ++i) y[i] += (c0 * r0[i] + c1 * r1[i]) + (c2 * r2[i] + c3 * r3[i]);
  }
  for (; k < n; ++k) {
    const T ck = c[k];
    if (ck == 0) continue;
    const T* __restrict__ r = rows + k * C;
    for (int64_t i = 0; i < C; ++i) y[i] += ck * r[i];
  }
}

RAFT_MSF_VECTOR_CLONES void rows_axpy(const float* c, const float* rows, int64_t n, int64_t C, float* y) {
  rows_axpy_impl(c, rows, n, C, y);
}
RAFT_MSF_VECTOR_CLONES void rows_axpy(const double* c, const double* rows, int64_t n, int64_t C, double* y) {
  rows_axpy_impl(c, rows, n, C, y);
}

// rows[k*C : (k+1)*C] += c[k] * x[0:C] for k < n (zero coefficients skipped).
template <typename T>
inline void outer_add_impl(const T* c, const T* __restrict__ x, int64_t n, int64_t C, T* __restrict__ rows) {
  for (int64_t k = 0; k < n; ++k) {
    const T ck = c[k];
    if (ck == 0) continue;
    T* __restrict__ r = rows + k * C;
    for (int64_t i = 0; i < C; ++i) r[i] += ck * x[i];
  }
}

RAFT_MSF_VECTOR_CLONES void outer_add(const float* c, const float* x, int64_t n, int64_t C, float* rows) {
  outer_add_impl(c, x, n, C, rows);
}
RAFT_MSF_VECTOR_CLONES void outer_add(const double* c, const double* x, int64_t n, int64_t C, double* rows) {
  outer_add_impl(c, x, n, C, rows);
}

struct LatticeBox {
  int64_t ilo = 0, ihi = 0, jlo = 0, jhi = 0;
};

std::tuple<at::Tensor, at::Tensor> corr_block_backward_cpu(at::TensorList grads, at::TensorList coords_list,
                                                           const at::Tensor& fmap1, const at::Tensor& fmap2,
                                                           int64_t num_levels, int64_t radius, double scale,
                                                           bool need_fmap1, bool need_fmap2) {
  RAFT_MSF_CHECK_DIM(fmap1, 4, "fmap1", "(B, C, H1, W1)");
  RAFT_MSF_CHECK_DIM(fmap2, 4, "fmap2", "(B, C, H2, W2)");
  RAFT_MSF_CHECK_FLOATING(fmap1, "fmap1");
  RAFT_MSF_CHECK_SAME_DTYPE(fmap1, fmap2, "fmap1", "fmap2");
  RAFT_MSF_CHECK_CPU(fmap1, "fmap1");
  RAFT_MSF_CHECK_CPU(fmap2, "fmap2");
  TORCH_CHECK(fmap1.size(0) == fmap2.size(0) && fmap1.size(1) == fmap2.size(1),
              "fmap1 and fmap2 must have the same batch size and channel count, got shapes ", shape_str(fmap1),
              " and ", shape_str(fmap2));
  TORCH_CHECK(num_levels >= 1 && num_levels <= 16, "num_levels must be in [1, 16], got ", num_levels);
  TORCH_CHECK((fmap2.size(2) >> (num_levels - 1)) >= 1 && (fmap2.size(3) >> (num_levels - 1)) >= 1,
              "fmap2 is too small for num_levels = ", num_levels);
  TORCH_CHECK(radius >= 0 && radius <= 64, "radius must be in [0, 64], got ", radius);
  TORCH_CHECK(grads.size() == coords_list.size(), "grads and coords must hold one tensor per lookup, got ",
              grads.size(), " and ", coords_list.size());
  const int64_t B = fmap1.size(0), C = fmap1.size(1), H1 = fmap1.size(2), W1 = fmap1.size(3);
  const int64_t H2 = fmap2.size(2), W2 = fmap2.size(3);
  const int64_t L = num_levels, K = 2 * radius + 1, K1 = K + 1, KK = K * K, HW1 = H1 * W1, N = B * HW1;
  const int64_t T = static_cast<int64_t>(grads.size());
  std::vector<at::Tensor> coords;
  for (int64_t t = 0; t < T; ++t) {
    const at::Tensor& g = grads[t];
    const at::Tensor& c = coords_list[t];
    TORCH_CHECK(g.dim() == 4 && g.size(0) == B && g.size(1) == L * KK && g.size(2) == H1 && g.size(3) == W1,
                "grads[", t, "] must have shape (", B, ", ", L * KK, ", ", H1, ", ", W1, "), got ", shape_str(g));
    TORCH_CHECK(c.dim() == 4 && c.size(0) == B && c.size(1) == 2 && c.size(2) == H1 && c.size(3) == W1,
                "coords[", t, "] must have shape (", B, ", 2, ", H1, ", ", W1, "), got ", shape_str(c));
    RAFT_MSF_CHECK_SAME_DTYPE(g, fmap1, "grads", "fmap1");
    RAFT_MSF_CHECK_SAME_DTYPE(c, fmap1, "coords", "fmap1");
    RAFT_MSF_CHECK_CPU(g, "grads");
    RAFT_MSF_CHECK_CPU(c, "coords");
    coords.push_back(c.contiguous());
  }
  const auto opts = fmap1.options();
  if (T == 0 || N == 0 || C == 0 || (!need_fmap1 && !need_fmap2))
    return {at::zeros(fmap1.sizes(), opts), at::zeros(fmap2.sizes(), opts)};

  std::vector<int64_t> hs, ws, offs;
  int64_t total = 0;
  for (int64_t l = 0; l < L; ++l) {
    hs.push_back(H2 >> l);
    ws.push_back(W2 >> l);
    offs.push_back(total);
    total += B * hs.back() * ws.back() * C;
  }
  at::Tensor f1 = need_fmap2 ? corr::scaled_channels_last(fmap1, scale) : at::Tensor();        // (B, HW1, C)
  std::vector<at::Tensor> pf2 = need_fmap1 ? corr::pooled_channels_last(fmap2.contiguous(), L)  // (B, h, w, C)
                                           : std::vector<at::Tensor>();
  at::Tensor gf1_cl = need_fmap1 ? at::zeros({B, HW1, C}, opts) : at::Tensor();
  const int64_t chunks = need_fmap2 ? corr::scatter_chunks(N, total) : 1;
  at::Tensor buf = need_fmap2 ? at::zeros({chunks, total}, opts) : at::Tensor();

  AT_DISPATCH_FLOATING_TYPES(fmap1.scalar_type(), "corr_block_backward_cpu", [&] {
    using acc_t = scalar_t;  // the tiles feed scalar_t vector loops (opmath of float/double is itself)
    std::vector<const scalar_t*> gp, cp, pf2p;
    std::vector<int64_t> gs;  // 4 strides per lookup gradient (any layout, e.g. expanded)
    for (int64_t t = 0; t < T; ++t) {
      gp.push_back(grads[t].const_data_ptr<scalar_t>());
      for (int d = 0; d < 4; ++d) gs.push_back(grads[t].stride(d));
      cp.push_back(coords[t].const_data_ptr<scalar_t>());
    }
    for (auto& t : pf2) pf2p.push_back(t.const_data_ptr<scalar_t>());
    const scalar_t* f1p = need_fmap2 ? f1.const_data_ptr<scalar_t>() : nullptr;
    scalar_t* gf1p = need_fmap1 ? gf1_cl.mutable_data_ptr<scalar_t>() : nullptr;
    scalar_t* bufp = need_fmap2 ? buf.mutable_data_ptr<scalar_t>() : nullptr;

    auto run_rows = [&](int64_t begin, int64_t end, scalar_t* gbuf) {
      std::vector<corr::Window<acc_t>> wins(T);
      std::vector<LatticeBox> boxes(T);
      std::vector<acc_t> xs(T), ys(T), g(K1 * K1), tile(H2 * W2);
      for (int64_t n = begin; n < end; ++n) {
        const int64_t b = n / HW1, p = n - b * HW1, py = p / W1, px = p - py * W1;
        for (int64_t t = 0; t < T; ++t) {
          xs[t] = cp[t][(2 * b) * HW1 + p];
          ys[t] = cp[t][(2 * b + 1) * HW1 + p];
        }
        const scalar_t* f1row = f1p ? f1p + n * C : nullptr;
        scalar_t* gf1row = gf1p ? gf1p + n * C : nullptr;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t h = hs[l], w = ws[l];
          const acc_t inv = acc_t(1) / static_cast<acc_t>(int64_t(1) << l);
          int64_t X0 = w, X1 = 0, Y0 = h, Y1 = 0;  // bounding box of the row's windows, in cells
          for (int64_t t = 0; t < T; ++t) {
            auto& win = wins[t];
            win = corr::make_window<acc_t>(xs[t] * inv, ys[t] * inv, h, w, radius);
            if (!win.active) continue;
            auto& bx = boxes[t];
            corr::lattice_range(win.x0, w, K1, bx.ilo, bx.ihi);
            corr::lattice_range(win.y0, h, K1, bx.jlo, bx.jhi);
            if (bx.ilo >= bx.ihi || bx.jlo >= bx.jhi) {
              win.active = false;
              continue;
            }
            X0 = std::min(X0, win.x0 + bx.ilo);
            X1 = std::max(X1, win.x0 + bx.ihi);
            Y0 = std::min(Y0, win.y0 + bx.jlo);
            Y1 = std::max(Y1, win.y0 + bx.jhi);
          }
          if (X0 >= X1 || Y0 >= Y1) continue;
          const int64_t bw = X1 - X0, bh = Y1 - Y0;
          std::fill(tile.begin(), tile.begin() + bw * bh, acc_t(0));
          bool any = false;
          for (int64_t t = 0; t < T; ++t) {
            const auto& win = wins[t];
            if (!win.active) continue;
            const int64_t* st = gs.data() + 4 * t;
            const scalar_t* G = gp[t] + b * st[0] + (l * KK) * st[1] + py * st[2] + px * st[3];
            if (!corr::scatter_window(G, st[1], win, K, g.data())) continue;
            any = true;
            const auto& bx = boxes[t];
            for (int64_t j = bx.jlo; j < bx.jhi; ++j) {
              acc_t* trow = tile.data() + (win.y0 + j - Y0) * bw + (win.x0 - X0);
              for (int64_t i = bx.ilo; i < bx.ihi; ++i) trow[i] += g[i * K1 + j];
            }
          }
          if (!any) continue;
          for (int64_t yy = 0; yy < bh; ++yy) {
            const acc_t* coef = tile.data() + yy * bw;
            const int64_t cell0 = (b * h + Y0 + yy) * w + X0;
            if (gf1row) rows_axpy(coef, pf2p[l] + cell0 * C, bw, C, gf1row);
            if (gbuf) outer_add(coef, f1row, bw, C, gbuf + offs[l] + cell0 * C);
          }
        }
      }
    };
    if (need_fmap2) {
      corr::chunked_scatter(N, chunks, total, bufp, run_rows);
    } else {
      at::parallel_for(0, N, 16, [&](int64_t nb, int64_t ne) { run_rows(nb, ne, nullptr); });
    }
  });

  at::Tensor gf1 = need_fmap1 ? gf1_cl.mul_(scale).transpose(1, 2).reshape({B, C, H1, W1}).contiguous()
                              : at::zeros(fmap1.sizes(), opts);
  at::Tensor gf2 = at::zeros(fmap2.sizes(), opts);
  if (need_fmap2) {
    at::Tensor first = buf[0];
    for (int64_t l = 0; l < L; ++l) {
      at::Tensor gl = first.narrow(0, offs[l], B * hs[l] * ws[l] * C).view({B, hs[l], ws[l], C});
      corr::unpool_add(gf2, gl.permute({0, 3, 1, 2}), l);
    }
  }
  return {gf1, gf2};
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CPU, m) { m.impl("_corr_block_backward", &corr_block_backward_cpu); }

}  // namespace raft_msf
