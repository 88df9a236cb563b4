"""The kernels' buffer cache: big outputs (the correlation pyramid's levels, dense level
gradients, lookup outputs, 8 MiB and up) reuse the storage of earlier calls.

A model call at one resolution allocates the same big blocks every time (the all-pairs
level 0 alone is 215 MiB at 376x1248); fresh, each page faults on its first write. The C++
kernels therefore keep the blocks of dead outputs and hand them to the next request of the
same size (csrc/ops/cpu/buffer_cache.h). At most ``RAFT_MSF_BUFFER_CACHE_MIB`` MiB of idle
blocks are kept (read once, at the first big allocation; default 512, ``0`` turns the cache
off); :func:`empty_cache` frees them, e.g. after the last call at a resolution.
"""

from __future__ import annotations

import torch

__all__ = ["cached_bytes", "empty_cache"]


def cached_bytes() -> int:
    """Bytes held by idle blocks of the buffer cache (no tensor uses them)."""
    return int(torch.ops.raft_msf._buffer_cache_bytes())


def empty_cache() -> None:
    """Free every idle block of the buffer cache (live tensors keep theirs)."""
    torch.ops.raft_msf._empty_buffer_cache()
