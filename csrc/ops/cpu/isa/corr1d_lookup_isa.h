// Vectorised float32 corr1d_lookup forward, one copy per ISA (cpu_capability.h); plain
// structs and declarations only (see corr_lookup_isa.h for why).
//
// Work unit: a tile of up to `tile` consecutive query pixels of one image. Per level and
// query, the K + 1 lattice points of the window are read as two overlapping vectors and
// blended (their one fractional weight is shared by all K taps) into the query's row of a
// tile buffer; the tile is then written channel-major through in-register transposes
// (tile_transpose.h). The blend is the scalar kernel's (1 - fx) v[a] + fx v[a + 1]
// (corr1d_kernel_common.h) with one rounding less where the ISA fuses the multiply-add; the
// result of a query depends on neither the tiling nor the thread count.
#pragma once

#include <cstdint>

namespace raft_msf {
namespace isa {

struct Lookup1DProblem {
  const float* const* levels;  // level l: (N, ws[l]) contiguous, N = B*H*W1
  const int64_t* ws;
  int64_t num_levels;
  const float* coords;  // (B, cc, H*W1) contiguous; channel 0 is x
  int64_t cc, batch, hw1, radius;
  int64_t tile;  // queries per tile (lookup1d_tile_size)
  float* out;    // (B, L*K, H*W1) contiguous
};

// Queries per tile, floats per query row of the tile buffer, rows of the buffer, scratch
// floats per thread (zeroed by the caller), number of tiles.
int64_t lookup1d_tile_size(int64_t radius);
int64_t lookup1d_query_stride(int64_t radius);
int64_t lookup1d_buffer_rows(const Lookup1DProblem& p);
int64_t lookup1d_scratch_floats(const Lookup1DProblem& p);
int64_t lookup1d_num_tiles(const Lookup1DProblem& p);

#define RAFT_MSF_DECLARE_LOOKUP1D_ISA(NS)                                                                  \
  namespace NS {                                                                                         \
  void lookup1d_forward(const Lookup1DProblem& p, int64_t tile_begin, int64_t tile_end, float* scratch); \
  }

RAFT_MSF_DECLARE_LOOKUP1D_ISA(baseline)
RAFT_MSF_DECLARE_LOOKUP1D_ISA(avx2)
RAFT_MSF_DECLARE_LOOKUP1D_ISA(avx512)

#undef RAFT_MSF_DECLARE_LOOKUP1D_ISA

}  // namespace isa
}  // namespace raft_msf
