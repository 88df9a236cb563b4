"""The kernels' buffer cache: big outputs (the correlation pyramid's levels, dense level
gradients, lookup outputs, 8 MiB and up) reuse the storage of earlier calls.

A model call at one resolution allocates the same big blocks every time (the all-pairs
level 0 alone is 215 MiB at 376x1248); fresh, each page faults on its first write. The C++
kernels therefore keep the blocks of dead outputs and hand them to the next request of the
same size (csrc/ops/cpu/buffer_cache.h). At most ``RAFT_MSF_BUFFER_CACHE_MIB`` MiB of idle
blocks are kept (read once, at the first big allocation; default 512, ``0`` turns the cache
off); :func:`empty_cache` frees them, e.g. after the last call at a resolution.

The tensors of ATen's own ops (convolution outputs, activations) come from the C library's
``malloc``. With glibc's defaults a freed block above its mmap threshold, or at the top of a heap
past its trim threshold, goes back to the operating system and the next block of that size page
faults anew on every first write. :func:`keep_freed_memory` raises both thresholds, process-wide,
so a loop of same-sized calls reuses its memory: the release-size model's snapshot inference took
3-12 % less time at 256x832 and 11-12 % at 376x1248 (AMD EPYC Zen 5), with 33-184 thousand page faults per call
before and none after (alternating processes, AMD EPYC; benchmarks/README.md, issue 29). The
``raft-msf`` commands call it at start.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

import torch

__all__ = ["cached_bytes", "empty_cache", "keep_freed_memory"]

# glibc's mallopt(3) parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks up to this size come from the heap, not from a fresh mapping of their own.
KEEP_MMAP_THRESHOLD = 1 << 30
#: Free memory at the top of the heap kept before any is returned to the system (mallopt's
#: argument is a C int: 2 GiB - 1 is the largest).
KEEP_TRIM_THRESHOLD = (1 << 31) - 1


def cached_bytes() -> int:
    """Bytes held by idle blocks of the buffer cache (no tensor uses them)."""
    return int(torch.ops.raft_msf._buffer_cache_bytes())


def empty_cache() -> None:
    """Free every idle block of the buffer cache (live tensors keep theirs)."""
    torch.ops.raft_msf._empty_buffer_cache()


def keep_freed_memory() -> bool:
    """Make glibc's ``malloc`` keep freed memory for reuse instead of returning it to the system.

    Process-wide and not undone (glibc has no way to read the previous settings back): blocks up
    to :data:`KEEP_MMAP_THRESHOLD` bytes come from the heap, and up to :data:`KEEP_TRIM_THRESHOLD`
    bytes of free heap are kept. The peak memory is unchanged; what the process holds after its
    peak stays held. Returns ``True`` when the settings were applied, ``False`` on a C library
    other than glibc (nothing is changed there).
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    ok = libc.mallopt(_M_MMAP_THRESHOLD, KEEP_MMAP_THRESHOLD) == 1
    return libc.mallopt(_M_TRIM_THRESHOLD, KEEP_TRIM_THRESHOLD) == 1 and ok
