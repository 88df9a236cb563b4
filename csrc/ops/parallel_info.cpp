// Schema of the threading probe: how many distinct threads at::parallel_for used.
// Tests call it to catch a build without OpenMP (where parallel_for is silently serial).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(raft_msf, m) {
  m.def("_parallel_threads_used(int n) -> int");
}
