// The big-buffer cache of buffer_cache.h, and its two private ops.
#include "buffer_cache.h"

#include <c10/core/CPUAllocator.h>
#include <c10/core/impl/alloc_cpu.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdlib>
#include <list>
#include <mutex>
#include <utility>
#include <vector>

namespace raft_msf {
namespace corr {
namespace {

int64_t env_int(const char* name, int64_t fallback) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return fallback;
  char* end = nullptr;
  const long long parsed = std::strtoll(v, &end, 10);
  TORCH_CHECK(end != nullptr && *end == '\0' && parsed >= 0 && parsed <= (int64_t(1) << 30), name,
              " must be an integer in [0, 2^30] (MiB), got '", v, "'");
  return static_cast<int64_t>(parsed);
}

class BufferCache {
 public:
  BufferCache() : limit_(env_int("RAFT_MSF_BUFFER_CACHE_MIB", kDefaultCacheMiB) << 20) {}

  // An idle block of exactly nbytes, or a fresh one.
  void* take(size_t nbytes) {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      for (auto it = idle_.begin(); it != idle_.end(); ++it) {
        if (it->first == nbytes) {
          void* data = it->second;
          idle_bytes_ -= static_cast<int64_t>(nbytes);
          idle_.erase(it);
          return data;
        }
      }
    }
    return c10::alloc_cpu(nbytes);
  }

  // Back into the cache (evicting the oldest idle blocks to stay within the limit), or freed.
  void give(void* data, size_t nbytes) {
    const int64_t size = static_cast<int64_t>(nbytes);
    std::list<std::pair<size_t, void*>> evicted;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      if (size > limit_) {
        evicted.emplace_back(nbytes, data);
      } else {
        while (idle_bytes_ + size > limit_) {
          idle_bytes_ -= static_cast<int64_t>(idle_.front().first);
          evicted.splice(evicted.end(), idle_, idle_.begin());
        }
        idle_.emplace_back(nbytes, data);
        idle_bytes_ += size;
      }
    }
    for (auto& block : evicted) c10::free_cpu(block.second);  // outside the lock
  }

  int64_t idle_bytes() {
    std::lock_guard<std::mutex> lock(mutex_);
    return idle_bytes_;
  }

  void clear() {
    std::list<std::pair<size_t, void*>> evicted;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      evicted.swap(idle_);
      idle_bytes_ = 0;
    }
    for (auto& block : evicted) c10::free_cpu(block.second);
  }

  bool enabled() const { return limit_ > 0; }

 private:
  const int64_t limit_;
  std::mutex mutex_;
  std::list<std::pair<size_t, void*>> idle_;  // oldest first
  int64_t idle_bytes_ = 0;
};

// Never destroyed: tensors may die after static destructors have run.
BufferCache& cache() {
  static BufferCache* instance = new BufferCache();
  return *instance;
}

}  // namespace

namespace {

// The DataPtr context of a cached block: its address and size, to give it back when it dies.
struct CachedBlock {
  void* data;
  size_t bytes;
};

void give_back(void* context) {
  auto* block = static_cast<CachedBlock*>(context);
  cache().give(block->data, block->bytes);
  delete block;
}

}  // namespace

at::Tensor empty_big(at::IntArrayRef sizes, const at::TensorOptions& options) {
  TORCH_INTERNAL_ASSERT(options.device().is_cpu(), "empty_big allocates CPU tensors only");
  int64_t numel = 1;
  for (const int64_t s : sizes) numel *= s;
  const int64_t nbytes = numel * static_cast<int64_t>(c10::elementSize(c10::typeMetaToScalarType(options.dtype())));
  BufferCache& c = cache();
  if (nbytes < kMinCachedBytes || !c.enabled()) return at::empty(sizes, options);
  const size_t n = static_cast<size_t>(nbytes);
  void* data = c.take(n);
  // A resizable storage with the CPU allocator, as at::empty makes: resize_ beyond the block
  // allocates a new one there and gives this block back to the cache.
  c10::DataPtr ptr(data, new CachedBlock{data, n}, &give_back, c10::Device(c10::kCPU));
  c10::Storage storage(c10::Storage::use_byte_size_t(), nbytes, std::move(ptr), c10::GetCPUAllocator(),
                       /*resizable=*/true);
  std::vector<int64_t> strides(sizes.size(), 1);
  for (int64_t d = static_cast<int64_t>(sizes.size()) - 2; d >= 0; --d) {
    strides[d] = strides[d + 1] * std::max<int64_t>(sizes[d + 1], 1);
  }
  return at::empty({0}, options).set_(storage, 0, sizes, strides);
}

int64_t buffer_cache_bytes() { return cache().idle_bytes(); }

void empty_buffer_cache() { cache().clear(); }

}  // namespace corr

TORCH_LIBRARY_IMPL(raft_msf, CompositeExplicitAutograd, m) {
  m.impl("_buffer_cache_bytes", &corr::buffer_cache_bytes);
  m.impl("_empty_buffer_cache", &corr::empty_buffer_cache);
}

}  // namespace raft_msf
