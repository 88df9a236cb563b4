// Schemas of the big-buffer cache's probes (csrc/ops/cpu/buffer_cache.h): the idle bytes it
// holds, and a call that frees them (raft_msf.ops.empty_cache).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("_buffer_cache_bytes() -> int");
  m.def("_empty_buffer_cache() -> ()");
}
