// Storage for the correlation kernels' big outputs (the all-pairs pyramid levels, dense level
// gradients, lookup outputs), reused across calls.
//
// A model call at one resolution asks for the same big blocks every time (215 MiB for level 0
// at 376x1248). Fresh, they come as new mappings from the C library, and every 4 KiB page
// faults on its first write (about 60 ms per 215 MiB on a 2-vCPU AMD EPYC VM, development
// script). Advising them onto transparent huge pages (this library's earlier default) cut that
// but stalled first calls for ~2 s at 376x1248 there (benchmarks/README.md, 2026-12-21
// afternoon). So blocks of at least kMinCachedBytes go back to a process-wide cache when their
// tensor dies and are handed to the next request of the same byte size, already mapped.
//
// Contract of empty_big: the same result as at::empty(sizes, options) (uninitialised, contiguous,
// 64-byte aligned, a resizable storage: resize_ works as on an at::empty result); CPU only. The cache keeps at most RAFT_MSF_BUFFER_CACHE_MIB MiB of idle
// blocks (read once; default kDefaultCacheMiB, 0 turns caching off); a block returned to a full
// cache evicts the least recently returned blocks, and empty_buffer_cache() frees every idle
// block. Thread-safe: a tensor may die on any thread.
#pragma once

#include <cstdint>

#include <ATen/ATen.h>

namespace raft_msf {
namespace corr {

// Smallest block the cache keeps (smaller ones come from the C library's heap, reused anyway).
constexpr int64_t kMinCachedBytes = int64_t(8) << 20;
// Default bound on the idle bytes kept: a 376x1248 model call's pyramid and lookup buffers fit.
constexpr int64_t kDefaultCacheMiB = 512;

at::Tensor empty_big(at::IntArrayRef sizes, const at::TensorOptions& options);

// Bytes held by idle blocks; free them.
int64_t buffer_cache_bytes();
void empty_buffer_cache();

}  // namespace corr
}  // namespace raft_msf
