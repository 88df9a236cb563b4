// Transposition between a tile's per-query rows and a channel-major (C, hw1) output, for the
// ISA translation units only (like vec.h: everything is inline in an unnamed namespace, so no
// copy compiled with one ISA's flags is ever linked into another's code).
//
// A tile buffer holds nq <= rows query rows of QS floats each (QS and the row count whole
// multiples of 16, the widest Vec); chan[pos] names the output channel of a row position, or
// -1 for padding. Blocks of kLanes x kLanes are transposed in registers, so the output is
// read and written as runs of kLanes consecutive pixels per channel.
#pragma once

#include <cstdint>

#include "ops/cpu/isa/vec.h"

namespace raft_msf {
namespace isa {
namespace {

inline int64_t min64(int64_t a, int64_t b) { return a < b ? a : b; }
inline int64_t max64(int64_t a, int64_t b) { return a > b ? a : b; }

// Per-query rows -> channel-major output: dst[chan[pos] * hw1 + q] = buf[q * QS + pos] for the
// tile's nq queries, kLanes x kLanes blocks transposed in registers.
inline void buffer_to_channels(const float* buf, int64_t QS, int64_t npos, const int32_t* chan, int64_t nq,
                               float* dst, int64_t hw1) {
  Vec r[Vec::kLanes];
  for (int64_t q0 = 0; q0 < nq; q0 += Vec::kLanes) {
    const int n = static_cast<int>(min64(Vec::kLanes, nq - q0));
    for (int64_t blk = 0; blk < npos; blk += Vec::kLanes) {
      for (int m = 0; m < Vec::kLanes; ++m) r[m] = Vec::loadu(buf + (q0 + m) * QS + blk);
      Vec::transpose(r);
      const int mmax = static_cast<int>(min64(Vec::kLanes, npos - blk));
      for (int m = 0; m < mmax; ++m) {
        if (chan[blk + m] < 0) continue;
        if (n == Vec::kLanes) {  // a plain store: AVX2's masked store is microcoded on AMD Zen
          r[m].storeu(dst + chan[blk + m] * hw1 + q0);
        } else {
          r[m].store(dst + chan[blk + m] * hw1 + q0, n);
        }
      }
    }
  }
}

// Channel-major gradient -> per-query rows (the inverse; padding positions read as zero).
inline void channels_to_buffer(const float* src, int64_t hw1, const int32_t* chan, int64_t npos, int64_t nq,
                               float* buf, int64_t QS) {
  Vec r[Vec::kLanes];
  for (int64_t q0 = 0; q0 < nq; q0 += Vec::kLanes) {
    const int n = static_cast<int>(min64(Vec::kLanes, nq - q0));
    for (int64_t blk = 0; blk < npos; blk += Vec::kLanes) {
      for (int m = 0; m < Vec::kLanes; ++m) {
        const int32_t c = blk + m < npos ? chan[blk + m] : -1;
        r[m] = c >= 0 ? Vec::load(src + c * hw1 + q0, n) : Vec::zero();
      }
      Vec::transpose(r);
      for (int m = 0; m < Vec::kLanes; ++m) r[m].storeu(buf + (q0 + m) * QS + blk);
    }
  }
}

}  // namespace
}  // namespace isa
}  // namespace raft_msf
