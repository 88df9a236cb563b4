#include <ATen/Parallel.h>
#include <torch/library.h>

#include <atomic>
#include <vector>

namespace raft_msf {
namespace {

// Runs a parallel_for over n items with grain 1 and counts the distinct thread ids seen.
int64_t parallel_threads_used(int64_t n) {
  TORCH_CHECK(n >= 1, "n must be >= 1, got ", n);
  const int max_threads = at::get_num_threads();
  std::vector<std::atomic<int>> seen(static_cast<size_t>(max_threads));
  for (auto& s : seen) s.store(0);
  at::parallel_for(0, n, 1, [&](int64_t begin, int64_t end) {
    const int tid = at::get_thread_num();
    if (tid >= 0 && tid < max_threads) seen[static_cast<size_t>(tid)].store(1);
    volatile double sink = 0;  // a little work so every thread gets a chunk
    for (int64_t i = begin; i < end; ++i) sink = sink + static_cast<double>(i);
  });
  int64_t used = 0;
  for (auto& s : seen) used += s.load();
  return used;
}

}  // namespace

TORCH_LIBRARY_IMPL(raft_msf, CompositeExplicitAutograd, m) {
  m.impl("_parallel_threads_used", &parallel_threads_used);
}

}  // namespace raft_msf
