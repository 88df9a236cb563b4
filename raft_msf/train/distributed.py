"""Multi-process training: torchrun / DDP setup, rank-aware helpers and the deterministic batch order.

- :func:`init_distributed` reads torchrun's environment (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``,
  ``MASTER_ADDR``/``MASTER_PORT``) and calls ``init_process_group`` with ``env://`` (gloo on CPU,
  nccl on CUDA); without ``WORLD_SIZE`` (or with 1) it is a no-op single-process setup. An
  explicit ``init_method`` (e.g. ``file:///tmp/pg``) and rank/world serve
  ``torch.multiprocessing.spawn`` launches.
- Only rank 0 writes (checkpoints, logs, progress bar): test :attr:`DistInfo.is_main`.
- :func:`exit_worker` ends a worker the way BUILD.md found reliable for gloo: destroy the process
  group, flush, ``os._exit`` — a normal interpreter shutdown of gloo workers sometimes aborts
  (``terminate called without an active exception``, SIGABRT) after all work is done.
- :class:`StepBatchSampler` makes the data order a pure function of (seed, epoch, position):
  resuming at any step yields exactly the batches an uninterrupted run would have, and a run on
  W processes with accumulation A sees the same global batches as one process with accumulation
  W x A (each process takes its own chunk of every global batch).
"""

from __future__ import annotations

import datetime
import typing
import os
import sys
from dataclasses import dataclass
from typing import Iterator, List, Optional, Tuple

import torch
import torch.distributed as dist

__all__ = [
    "DistInfo",
    "init_distributed",
    "is_distributed",
    "barrier",
    "all_reduce_mean",
    "broadcast_object",
    "cleanup_distributed",
    "exit_worker",
    "StepBatchSampler",
    "epoch_permutation",
]


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: Optional[str] = None  # None: not distributed

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.backend is not None


def _resolve_device(device: str, local_rank: int) -> torch.device:
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("device=cuda was asked for, but torch.cuda.is_available() is False")
        return torch.device("cuda", local_rank)
    return torch.device(device)


def init_distributed(
    device: str = "auto",
    *,
    init_method: Optional[str] = None,
    rank: Optional[int] = None,
    world_size: Optional[int] = None,
    timeout_s: float = 600.0,
) -> DistInfo:
    """Set up the process group when launched with several processes; return this process's info.

    With neither ``WORLD_SIZE`` > 1 in the environment nor ``world_size`` > 1, nothing is
    initialised. Already-initialised process groups are reused.
    """
    env_world = int(os.environ.get("WORLD_SIZE", "1"))
    world = int(world_size) if world_size is not None else env_world
    if world <= 1:
        return DistInfo(device=_resolve_device(device, 0))
    r = int(rank) if rank is not None else int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(r))) if rank is None else r
    dev = _resolve_device(device, local_rank)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(
            backend=backend,
            init_method=init_method or "env://",
            rank=r,
            world_size=world,
            timeout=datetime.timedelta(seconds=timeout_s),
        )
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local_rank, device=dev, backend=backend)


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def all_reduce_mean(value: torch.Tensor) -> torch.Tensor:
    """Mean over processes (a copy); the value itself when not distributed."""
    if not is_distributed():
        return value
    out = value.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / dist.get_world_size()


def broadcast_object(obj, src: int = 0):
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def exit_worker(code: int = 0) -> "typing.NoReturn":
    """Barrier, destroy the process group, flush and ``os._exit(code)`` (BUILD.md's reliable gloo exit)."""
    try:
        if dist.is_available() and dist.is_initialized():
            if code == 0:
                dist.barrier()
            dist.destroy_process_group()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


# --------------------------------------------------------------------------------------------
# deterministic data order
# --------------------------------------------------------------------------------------------


def epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    """Permutation of range(n) for ``epoch``, a pure function of (seed, epoch)."""
    g = torch.Generator()
    g.manual_seed((int(seed) * 1_000_003 + int(epoch) * 7_919 + 12_345) % (2**63 - 1))
    return torch.randperm(n, generator=g)


class StepBatchSampler(torch.utils.data.Sampler):
    """Batches of ``(dataset_index, epoch)`` pairs for optimizer steps ``start_step, ..., total_steps - 1``.

    Global batch per optimizer step = ``batch_size x world_size x accum_steps`` indices of the
    epoch permutation (drop_last: an epoch has ``n // global`` steps). Step ``s`` is at epoch
    ``s // steps_per_epoch``, position ``s % steps_per_epoch``; inside it, micro-batch ``a`` of rank
    ``r`` takes chunk ``a * world_size + r`` (so W ranks x A accumulation = 1 rank x W*A accumulation).
    This sampler yields this rank's ``accum_steps`` micro-batches per step, in order.
    The epoch travels with each index so a worker process can seed the dataset's per-item
    randomness (``set_epoch``) without sharing state with the main process.
    """

    def __init__(
        self,
        num_items: int,
        batch_size: int,
        *,
        seed: int,
        total_steps: int,
        start_step: int = 0,
        accum_steps: int = 1,
        rank: int = 0,
        world_size: int = 1,
        index_offset: int = 0,
    ):
        self.num_items = int(num_items)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.total_steps = int(total_steps)
        self.start_step = int(start_step)
        self.accum_steps = int(accum_steps)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.index_offset = int(index_offset)
        self.global_batch = self.batch_size * self.world_size * self.accum_steps
        if self.num_items < self.global_batch:
            raise ValueError(
                f"the dataset has {self.num_items} items, fewer than one global batch of {self.global_batch} "
                f"(batch_size {self.batch_size} x world {self.world_size} x grad_accum {self.accum_steps})"
            )
        self.steps_per_epoch = self.num_items // self.global_batch

    def epoch_of(self, step: int) -> int:
        return int(step) // self.steps_per_epoch

    def step_indices(self, step: int, micro: int, rank: Optional[int] = None) -> Tuple[List[int], int]:
        """This (or ``rank``'s) indices of micro-batch ``micro`` of optimizer step ``step``, and the epoch."""
        rank = self.rank if rank is None else rank
        epoch, pos = divmod(int(step), self.steps_per_epoch)
        perm = self._perm(epoch)
        chunk = micro * self.world_size + rank
        start = pos * self.global_batch + chunk * self.batch_size
        return [int(i) + self.index_offset for i in perm[start : start + self.batch_size]], epoch

    def _perm(self, epoch: int) -> torch.Tensor:
        cached = getattr(self, "_cache", None)
        if cached is None or cached[0] != epoch:
            self._cache = (epoch, epoch_permutation(self.num_items, self.seed, epoch))
        return self._cache[1]

    def __iter__(self) -> Iterator[List[Tuple[int, int]]]:
        for step in range(self.start_step, self.total_steps):
            for micro in range(self.accum_steps):
                idx, epoch = self.step_indices(step, micro)
                yield [(i, epoch) for i in idx]

    def __len__(self) -> int:
        return max(0, self.total_steps - self.start_step) * self.accum_steps
