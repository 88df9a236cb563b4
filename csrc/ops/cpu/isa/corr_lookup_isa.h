// Vectorised float32 corr_lookup forward and backward, one copy per ISA (cpu_capability.h).
//
// This header holds only plain structs and declarations: the ISA translation units include
// nothing else of the project or of ATen, so no inline function is ever emitted with one
// ISA's flags and then picked by the linker for code compiled for another.
//
// Work unit: a tile of up to `tile` consecutive query pixels of one image (the caller runs
// tiles [begin, end) per thread). Per level and query, the (K+1)^2 lattice of the window
// (K = 2r + 1) is read once; its 4 bilinear weights are shared by all K^2 taps, so the taps
// are a horizontal then a vertical 2-tap blend of lattice rows, computed as vectors along x.
// Each query's K^2 outputs of a level go to a per-query row of a tile buffer; once the whole
// tile is done, kLanes x kLanes blocks of the buffer are transposed in registers and written
// as runs of consecutive pixels per channel (the output's layout); the backward reads the
// output gradient the same way in reverse. Writing all rows before reading any back keeps
// the loads clear of pending stores. Results per query do not depend on the tiling or the
// thread count.
#pragma once

#include <cstdint>

namespace raft_msf {
namespace isa {

struct LookupLevel {
  const float* data;  // (N, h, w) contiguous, N = B*H1*W1
  float* grad;        // (N, h, w) contiguous level gradient (backward with need_pyramid), else null
  int64_t h, w;
};

struct LookupProblem {
  const LookupLevel* levels;
  int64_t num_levels;
  const float* coords;      // (B, 2, H1*W1) contiguous
  int64_t batch, hw1, radius;
  int64_t tile;             // queries per tile (lookup_tile_size)
  float* out;               // forward: (B, L*K*K, H1*W1) contiguous, or (B, H1*W1, L*K*K) (out_channels_last)
  bool out_channels_last;
  const float* grad_out;    // backward: (B, L*K*K, H1*W1) contiguous
  float* grad_coords;       // backward with need_coords: (B, 2, H1*W1) contiguous
  bool need_pyramid, need_coords;
};

// Most queries per tile (the entry points keep per-tile state on the stack).
constexpr int64_t kLookupMaxTile = 64;

// Queries per tile for a radius: keeps one level's staged outputs of a tile about L1-sized.
int64_t lookup_tile_size(int64_t radius);

// Number of tiles of a problem (B * ceil(H1*W1 / tile)).
int64_t lookup_num_tiles(const LookupProblem& p);

// Floats per query row of the tile buffer: K * (K + 2) rounded up to whole 16-float blocks.
int64_t lookup_query_stride(int64_t radius);

// Rows of the tile buffer: the tile rounded up to 16 (the widest transposed block).
int64_t lookup_buffer_rows(const LookupProblem& p);

// Floats of per-thread scratch that the entry points need (the caller allocates it, zeroed).
int64_t lookup_scratch_floats(const LookupProblem& p);

#define RAFT_MSF_DECLARE_LOOKUP_ISA(NS)                                                              \
  namespace NS {                                                                                     \
  void lookup_forward(const LookupProblem& p, int64_t tile_begin, int64_t tile_end, float* scratch);  \
  void lookup_backward(const LookupProblem& p, int64_t tile_begin, int64_t tile_end, float* scratch); \
  }

RAFT_MSF_DECLARE_LOOKUP_ISA(baseline)
RAFT_MSF_DECLARE_LOOKUP_ISA(avx2)
RAFT_MSF_DECLARE_LOOKUP_ISA(avx512)

#undef RAFT_MSF_DECLARE_LOOKUP_ISA

}  // namespace isa
}  // namespace raft_msf
