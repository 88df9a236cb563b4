// One ISA copy of the float32 convex_upsample forward and backward (convex_upsample_isa.h).
// CMake compiles this file once per capability with RAFT_MSF_ISA_NS set to its namespace and
// that ISA's flags.
//
// Per low-resolution pixel and sub-pixel s (lanes):
//   m = max_k L[k][s],  e_k = exp(L[k][s] - m),  out[c][s] = (sum_k e_k v[c][k]) / (sum_k e_k)
// with L the pixel's logits (k * f^2 + s) and v[c][k] its 3x3 neighbour values (zero or
// replicated outside the map). This is softmax-then-mix with one division per sub-pixel
// instead of nine.
#include <cstdint>
#include <cstring>

#include "ops/cpu/isa/convex_upsample_isa.h"
#include "ops/cpu/isa/tile_transpose.h"
#include "ops/cpu/isa/vec.h"

#ifndef RAFT_MSF_ISA_NS
#error "RAFT_MSF_ISA_NS must name the ISA namespace (set by CMakeLists.txt)"
#endif

namespace raft_msf {
namespace isa {
namespace RAFT_MSF_ISA_NS {
namespace {

constexpr int kLanes = Vec::kLanes;
constexpr int kNeighbours = 9;

// vals[c * 9 + k]: channel c of neighbour k = (ky, kx) of pixel (y, x) in image xb.
void gather_neighbours(const float* xb, int64_t channels, int64_t h, int64_t w, int64_t y, int64_t x,
                       bool replicate, float* vals) {
  const int64_t hw = h * w;
  for (int k = 0; k < kNeighbours; ++k) {
    int64_t yy = y + k / 3 - 1, xx = x + k % 3 - 1;
    const bool inside = yy >= 0 && yy < h && xx >= 0 && xx < w;
    if (!inside && !replicate) {
      for (int64_t c = 0; c < channels; ++c) vals[c * kNeighbours + k] = 0.f;
      continue;
    }
    yy = yy < 0 ? 0 : (yy >= h ? h - 1 : yy);
    xx = xx < 0 ? 0 : (xx >= w ? w - 1 : xx);
    const float* src = xb + yy * w + xx;
    for (int64_t c = 0; c < channels; ++c) vals[c * kNeighbours + k] = src[c * hw];
  }
}

// e[k] = exp(L[k] - max_j L[j]) for the n sub-pixel lanes at logits (neighbour k's run at
// k * ff); returns sum_k e[k].
inline Vec neighbour_exps(const float* logits, int64_t ff, int n, Vec* e) {
  e[0] = Vec::load(logits, n);
  Vec m = e[0];
  for (int k = 1; k < kNeighbours; ++k) {
    e[k] = Vec::load(logits + k * ff, n);
    m = vmax(m, e[k]);
  }
  Vec sum = Vec::zero();
  for (int k = 0; k < kNeighbours; ++k) {
    e[k] = vexp(e[k] - m);
    sum = sum + e[k];
  }
  return sum;
}

// up[c * ff + s] for the ff = f^2 sub-pixels of one pixel from its logits and neighbour values.
void mix_pixel(const float* logits, const float* vals, int64_t channels, int64_t ff, float* up) {
  for (int64_t s0 = 0; s0 < ff; s0 += kLanes) {
    const int n = static_cast<int>(ff - s0 < kLanes ? ff - s0 : kLanes);
    Vec e[kNeighbours];
    const Vec sum = neighbour_exps(logits + s0, ff, n, e);
    const Vec inv = Vec::set1(1.f) / sum;
    for (int64_t c = 0; c < channels; ++c) {
      const float* v = vals + c * kNeighbours;
      Vec acc = e[0] * Vec::set1(v[0]);
      for (int k = 1; k < kNeighbours; ++k) acc = fmadd(e[k], Vec::set1(v[k]), acc);
      (acc * inv).store(up + c * ff + s0, n);
    }
  }
}

// The pixel's f x f block of each channel of an (f h, f w) plane: block[c * ff + i * f + j].
void load_block(const float* src, int64_t channels, int64_t f, int64_t plane, int64_t W, float* block) {
  for (int64_t c = 0; c < channels; ++c)
    for (int64_t i = 0; i < f; ++i)
      std::memcpy(block + c * f * f + i * f, src + c * plane + i * W, sizeof(float) * static_cast<size_t>(f));
}

// One pixel of the backward: grad_logits[k * ff + s] and gpatch[c * 9 + k] (convex_upsample_isa.h)
// from its logits, neighbour values vals (C, 9) and upstream block g (C, ff); w (9, ff) is scratch.
void backward_pixel(const float* logits, const float* vals, const float* g, int64_t channels, int64_t ff, float* w,
                    float* grad_logits, float* gpatch) {
  for (int64_t s0 = 0; s0 < ff; s0 += kLanes) {
    const int n = static_cast<int>(ff - s0 < kLanes ? ff - s0 : kLanes);
    Vec e[kNeighbours];
    const Vec sum = neighbour_exps(logits + s0, ff, n, e);
    Vec dw[kNeighbours];
    for (int k = 0; k < kNeighbours; ++k) {
      e[k] = e[k] / sum;  // the softmax weight w_k
      dw[k] = Vec::zero();
    }
    for (int64_t c = 0; c < channels; ++c) {
      const Vec gc = Vec::load(g + c * ff + s0, n);
      const float* v = vals + c * kNeighbours;
      for (int k = 0; k < kNeighbours; ++k) dw[k] = fmadd(gc, Vec::set1(v[k]), dw[k]);
    }
    Vec dot = e[0] * dw[0];
    for (int k = 1; k < kNeighbours; ++k) dot = fmadd(e[k], dw[k], dot);
    for (int k = 0; k < kNeighbours; ++k) {
      (e[k] * (dw[k] - dot)).store(grad_logits + k * ff + s0, n);
      e[k].store(w + k * ff + s0, n);
    }
  }
  for (int64_t c = 0; c < channels; ++c)
    for (int k = 0; k < kNeighbours; ++k) {
      Vec acc = Vec::zero();
      for (int64_t s0 = 0; s0 < ff; s0 += kLanes) {
        const int n = static_cast<int>(ff - s0 < kLanes ? ff - s0 : kLanes);
        acc = fmadd(Vec::load(g + c * ff + s0, n), Vec::load(w + k * ff + s0, n), acc);
      }
      gpatch[c * kNeighbours + k] = acc.sum();
    }
}

// Pixels ahead whose channels-last logits are prefetched: a pixel's run (9 f^2 floats) is read
// neighbour by neighbour, a cache line in every f^2 / 16, which the hardware prefetchers miss.
constexpr int64_t kPrefetchPixels = 2;

inline void prefetch_run(const float* run, int64_t n) {
  constexpr int64_t kLineFloats = 16;
  for (int64_t i = 0; i < n; i += kLineFloats) __builtin_prefetch(run + i);
}

// The logits of pixels x0 .. x0 + nx - 1 of low-resolution row `row`: the first pixel's run of
// 9 f^2, and in *step the distance to the next one. A channels-last mask is read as is; a
// contiguous one's (9 f^2, nx) slab (channel stride h w) is transposed into logit_rows (nx
// rows of convex_upsample_logit_stride floats).
const float* chunk_logits(const UpsampleProblem& p, int64_t row, int64_t x0, int64_t nx, float* logit_rows,
                          int64_t* step) {
  const int64_t nlogits = kNeighbours * p.factor * p.factor, hw = p.h * p.w;
  if (p.mask_channels_last) {
    *step = nlogits;
    return p.mask + (row * p.w + x0) * nlogits;
  }
  const int64_t b = row / p.h, y = row - b * p.h;
  *step = convex_upsample_logit_stride(p);
  channels_to_buffer(p.mask + b * nlogits * hw + y * p.w + x0, hw, p.chan, nlogits, nx, logit_rows, *step);
  return logit_rows;
}

}  // namespace

void convex_upsample_forward(const UpsampleProblem& p, int64_t row_begin, int64_t row_end, float* scratch) {
  const int64_t C = p.channels, h = p.h, w = p.w, f = p.factor, ff = f * f, nlogits = kNeighbours * ff;
  const int64_t W = f * w, plane = f * h * W, hw = h * w;
  float* vals = scratch;                          // (C, 9)
  float* up = vals + C * kNeighbours;             // (C, ff)
  float* logit_rows = up + C * ff;                // (kUpsampleChunk, logit stride): contiguous mask only
  for (int64_t row = row_begin; row < row_end; ++row) {
    const int64_t b = row / h, y = row - b * h;
    const float* xb = p.x + b * C * hw;
    float* ob = p.out + b * C * plane + f * y * W;
    for (int64_t x0 = 0; x0 < w; x0 += kUpsampleChunk) {
      const int64_t nx = min64(kUpsampleChunk, w - x0);
      int64_t logit_step;
      const float* logits = chunk_logits(p, row, x0, nx, logit_rows, &logit_step);
      for (int64_t x = x0; x < x0 + nx; ++x, logits += logit_step) {
        if (p.mask_channels_last && x + kPrefetchPixels < w) prefetch_run(logits + kPrefetchPixels * logit_step, nlogits);
        gather_neighbours(xb, C, h, w, y, x, p.replicate, vals);
        mix_pixel(logits, vals, C, ff, up);
        for (int64_t c = 0; c < C; ++c)
          for (int64_t i = 0; i < f; ++i)
            std::memcpy(ob + c * plane + i * W + f * x, up + c * ff + i * f, sizeof(float) * static_cast<size_t>(f));
      }
    }
  }
}

void convex_upsample_backward_pixels(const UpsampleBackwardProblem& bp, int64_t row_begin, int64_t row_end,
                                     float* scratch) {
  const UpsampleProblem& p = bp.fwd;
  const int64_t C = p.channels, h = p.h, w = p.w, f = p.factor, ff = f * f, nlogits = kNeighbours * ff;
  const int64_t W = f * w, plane = f * h * W, hw = h * w, QS = convex_upsample_logit_stride(p);
  const bool grad_transposed = nlogits <= kMaxTransposedLogits;
  float* vals = scratch;                    // (C, 9)
  float* g = vals + C * kNeighbours;        // (C, ff)
  float* wk = g + C * ff;                   // (9, ff)
  float* grad_rows = wk + kNeighbours * ff;  // (kUpsampleChunk, QS), or one pixel's nlogits
  float* logit_rows = grad_rows + (grad_transposed ? kUpsampleChunk * QS : nlogits);  // contiguous mask only
  for (int64_t row = row_begin; row < row_end; ++row) {
    const int64_t b = row / h, y = row - b * h;
    const float* xb = p.x + b * C * hw;
    const float* gb = bp.grad + b * C * plane + f * y * W;
    float* gmb = bp.grad_mask + b * nlogits * hw + y * w;
    for (int64_t x0 = 0; x0 < w; x0 += kUpsampleChunk) {
      const int64_t nx = min64(kUpsampleChunk, w - x0);
      int64_t logit_step;
      const float* logits = chunk_logits(p, row, x0, nx, logit_rows, &logit_step);
      for (int64_t x = x0; x < x0 + nx; ++x, logits += logit_step) {
        if (p.mask_channels_last && x + kPrefetchPixels < w) prefetch_run(logits + kPrefetchPixels * logit_step, nlogits);
        gather_neighbours(xb, C, h, w, y, x, p.replicate, vals);
        load_block(gb + f * x, C, f, plane, W, g);
        float* grad_logits = grad_transposed ? grad_rows + (x - x0) * QS : grad_rows;
        backward_pixel(logits, vals, g, C, ff, wk, grad_logits, bp.gpatch + (row * w + x) * C * kNeighbours);
        if (!grad_transposed)
          for (int64_t k = 0; k < nlogits; ++k) gmb[k * hw + x] = grad_logits[k];
      }
      if (grad_transposed) buffer_to_channels(grad_rows, QS, nlogits, p.chan, nx, gmb + x0, hw);
    }
  }
}

}  // namespace RAFT_MSF_ISA_NS
}  // namespace isa
}  // namespace raft_msf
