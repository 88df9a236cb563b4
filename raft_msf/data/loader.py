"""Training DataLoader: epoch-aware sampling, worker seeding and a collate for sample dicts.

Determinism: the shuffling order depends only on (seed, epoch) (and rank with DDP), and the
per-item augmentation of :class:`~raft_msf.data.kitti_raw.KittiRawDataset` only on
(dataset seed, epoch, index). The sampler hands the epoch to the dataset inside every index
(``(index, epoch)`` tuples, for datasets with ``supports_epoch_index = True``), so persistent
workers, whose dataset copies never see a later ``dataset.set_epoch``, still use the right
epoch. A batch is therefore the same for any ``num_workers``.

Call ``set_loader_epoch(loader, epoch)`` (or ``loader.sampler.set_epoch(epoch)``) before each
epoch, as with ``DistributedSampler``.
"""

from __future__ import annotations

import functools
import random
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

__all__ = ["EpochSampler", "collate_samples", "make_train_loader", "set_loader_epoch", "seed_worker"]


class EpochSampler(Sampler):
    """Shuffled indices, reproducible from (seed, epoch); DDP-sharded when ``distributed``.

    Yields ``(index, epoch)`` tuples when ``with_epoch`` (else plain ints). ``set_epoch`` must be
    called before each epoch (it also forwards to the wrapped ``DistributedSampler``).
    """

    def __init__(
        self,
        dataset: Dataset,
        seed: int = 0,
        shuffle: bool = True,
        distributed: bool = False,
        num_replicas: Optional[int] = None,
        rank: Optional[int] = None,
        drop_last: bool = True,
        with_epoch: bool = True,
    ) -> None:
        self.num_samples_total = len(dataset)  # type: ignore[arg-type]
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.with_epoch = bool(with_epoch)
        self.epoch = 0
        self.base: Optional[DistributedSampler] = None
        if distributed:
            self.base = DistributedSampler(
                dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=self.seed, drop_last=drop_last
            )

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if self.base is not None:
            self.base.set_epoch(self.epoch)

    def __len__(self) -> int:
        return len(self.base) if self.base is not None else self.num_samples_total

    def _indices(self) -> List[int]:
        if self.base is not None:
            return list(self.base)
        if not self.shuffle:
            return list(range(self.num_samples_total))
        return np.random.default_rng([self.seed, self.epoch]).permutation(self.num_samples_total).tolist()

    def __iter__(self) -> Iterator[Union[int, Tuple[int, int]]]:
        epoch = self.epoch
        for i in self._indices():
            yield (int(i), epoch) if self.with_epoch else int(i)


def _stack(key: str, values: Sequence[torch.Tensor], samples: Sequence[Dict[str, Any]]) -> torch.Tensor:
    shape = values[0].shape
    for v, s in zip(values, samples):
        if v.shape != shape:
            raise ValueError(
                f"cannot batch field {key!r}: sample {samples[0].get('name', '?')!r} has shape {tuple(shape)}, "
                f"sample {s.get('name', '?')!r} has {tuple(v.shape)} (use a fixed crop_size so all samples match)"
            )
    return torch.stack(list(values), dim=0)


def collate_samples(samples: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """Batch a list of sample dicts: tensors stacked on a new dim 0, numbers to a tensor, strings
    (and anything else) to a list. All samples must have the same keys."""
    if not samples:
        raise ValueError("collate_samples needs at least one sample")
    keys = list(samples[0].keys())
    for s in samples[1:]:
        if list(s.keys()) != keys:
            raise ValueError(f"cannot batch samples with different fields: {keys} vs {list(s.keys())}")
    batch: Dict[str, Any] = {}
    for key in keys:
        values = [s[key] for s in samples]
        if isinstance(values[0], torch.Tensor):
            batch[key] = _stack(key, values, samples)
        elif isinstance(values[0], (bool, int, float)):
            batch[key] = torch.tensor(values)
        else:
            batch[key] = list(values)
    return batch


def seed_worker(worker_id: int, seed: int = 0, rank: int = 0) -> None:
    """DataLoader ``worker_init_fn``: seed python/numpy from the worker's torch seed, one thread each.

    The worker's torch seed is the loader's base seed (drawn from its seeded generator) plus the
    worker id, so it is reproducible; python ``random`` and numpy's global state follow it.
    """
    worker_seed = torch.initial_seed() % 2**32
    random.seed(worker_seed)
    np.random.seed(worker_seed)
    torch.set_num_threads(1)  # workers decode images; keep the main process's cores for compute
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # noqa: BLE001  (cv2 is optional here)
        pass


def make_train_loader(
    dataset: Dataset,
    batch_size: int,
    num_workers: int,
    seed: int,
    distributed: bool = False,
    drop_last: bool = True,
    *,
    shuffle: bool = True,
    num_replicas: Optional[int] = None,
    rank: Optional[int] = None,
    pin_memory: Optional[bool] = None,
    prefetch_factor: Optional[int] = None,
) -> DataLoader:
    """Training DataLoader over sample dicts.

    Uses an :class:`EpochSampler` (a ``DistributedSampler`` inside when ``distributed``; its
    ``num_replicas``/``rank`` default to the initialised process group), ``collate_samples``,
    :func:`seed_worker`, a generator seeded from (seed, rank), persistent workers when
    ``num_workers > 0`` and ``pin_memory`` = CUDA available unless given. Call
    :func:`set_loader_epoch` before every epoch.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    if len(dataset) == 0:  # type: ignore[arg-type]
        raise ValueError("make_train_loader: the dataset is empty")
    with_epoch = bool(getattr(dataset, "supports_epoch_index", False))
    sampler = EpochSampler(
        dataset,
        seed=seed,
        shuffle=shuffle,
        distributed=distributed,
        num_replicas=num_replicas,
        rank=rank,
        drop_last=drop_last,
        with_epoch=with_epoch,
    )
    the_rank = sampler.base.rank if sampler.base is not None else 0
    if drop_last and len(sampler) < batch_size:
        raise ValueError(
            f"make_train_loader: {len(sampler)} samples per replica is fewer than batch_size={batch_size} "
            f"with drop_last=True, so an epoch would have no batch"
        )
    generator = torch.Generator()
    generator.manual_seed(int(np.random.SeedSequence([int(seed), int(the_rank)]).generate_state(1, np.uint64)[0] >> 1))
    if pin_memory is None:
        pin_memory = torch.cuda.is_available()
    kwargs: Dict[str, Any] = {}
    if num_workers > 0:
        kwargs["persistent_workers"] = True
        if prefetch_factor is not None:
            kwargs["prefetch_factor"] = prefetch_factor
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate_samples,
        pin_memory=pin_memory,
        drop_last=drop_last,
        worker_init_fn=functools.partial(seed_worker, seed=int(seed), rank=int(the_rank)),
        generator=generator,
        **kwargs,
    )


def set_loader_epoch(loader: DataLoader, epoch: int) -> None:
    """Set the epoch of the loader's sampler and, for in-process loading, of its dataset."""
    sampler = loader.sampler
    if hasattr(sampler, "set_epoch"):
        sampler.set_epoch(epoch)
    if hasattr(loader.dataset, "set_epoch"):
        loader.dataset.set_epoch(epoch)
