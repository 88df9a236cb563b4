"""Self-supervised RAFT-MSF training: ``Trainer(config).fit()`` / ``train(config, resume=False)``.

One optimizer step = ``grad_accum_steps`` micro-batches of ``batch_size`` samples on each of the
``world_size`` processes; per micro-batch: batch augmentation (``SceneFlowAugmentation``, its own
``torch.Generator``), the four passes of ``run_selfsup_passes`` (right view under no_grad; both
directions as one batch, or as separate calls with ``passes: per_direction``), the
``SelfSupSceneFlowLoss``, backward (scaled by the GradScaler for fp16). Then unscale, clip the
global gradient norm, Adam step, MultiStepLR step (milestones in optimizer steps).

Determinism and ``--resume``: the data order is a pure function of (seed, epoch, position)
(:class:`raft_msf.train.distributed.StepBatchSampler`), the dataset's per-item crop/flip a pure
function of (seed, epoch, index), and the augmentation generator is reseeded from (seed, step,
micro-batch, rank) before every micro-batch; checkpoints also hold model, optimizer, scheduler,
scaler and every RNG state. Resuming from step k therefore continues exactly as the uninterrupted
run would (bit-for-bit on CPU with a fixed thread count).

Outputs in ``output_dir``: ``config.yaml`` (the resolved config), ``train_log.jsonl`` (one JSON
object per line: ``kind`` train|val, ``step``, ``epoch``, ``lr``, loss terms, timings),
``checkpoints/step_XXXXXXXX.pt`` + ``checkpoints/latest``, ``weights/`` (final model weights,
``raft_msf.weights`` format) and ``tensorboard/`` (if the package is installed). Only rank 0 writes.

Subclasses change what a step computes through a few hooks (see :mod:`raft_msf.train.finetune`):
``build_loss``, ``build_train_loader``, ``prepare_batch`` and ``compute_loss``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

import torch
from torch import Tensor, nn

from .checkpoint import latest_checkpoint, load_checkpoint, restore_rng_state, save_checkpoint
from .config import ConfigError, TrainConfig
from .grad_stats import grouped_grad_norms
from .schedule import build_scheduler
from .distributed import DistInfo, StepBatchSampler, all_reduce_mean, barrier, init_distributed

__all__ = ["TrainResult", "Trainer", "train", "JsonlLogger", "mix_seed", "PerDirectionPasses"]

_IMAGE_KEYS = ("l1", "l2", "r1", "r2")


def mix_seed(*values: int) -> int:
    """A 63-bit seed from integers (splitmix64 chain); deterministic across runs and platforms."""
    x = 0x9E3779B97F4A7C15
    mask = (1 << 64) - 1
    for v in values:
        x = (x ^ (int(v) & mask)) & mask
        x = (x + 0x9E3779B97F4A7C15) & mask
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        x = z ^ (z >> 31)
    return x & ((1 << 63) - 1)


@dataclass
class TrainResult:
    """What a finished (or resumed and finished) run returns (on every rank; paths written by rank 0)."""

    final_step: int
    start_step: int
    loss_history: List[Tuple[int, float]]  # (step, mean total loss over the global batch), this session's steps
    val_history: List[Tuple[int, float]]
    output_dir: Path
    checkpoint_dir: Path
    last_checkpoint: Optional[Path]
    log_path: Path
    weights_path: Optional[Path]
    config_path: Path
    elapsed_s: float = 0.0


class JsonlLogger:
    """Append-only JSON-lines log: each record is one ``os.write`` of a whole line on an O_APPEND fd."""

    def __init__(self, path: Path, enabled: bool = True):
        self.path = Path(path)
        self.enabled = enabled
        self._fd: Optional[int] = None
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def truncate_after(self, step: int) -> None:
        """Drop records with ``step`` > ``step`` (a killed run's tail) before a resumed run appends."""
        if not self.enabled or not self.path.is_file():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line of a killed writer
            if int(rec.get("step", 0)) <= step:
                kept.append(line)
        from raft_msf.io_utils import atomic_write_text

        self.close()
        atomic_write_text(self.path, "".join(l + "\n" for l in kept))
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def log(self, record: Dict[str, Any]) -> None:
        if self._fd is None:
            return
        os.write(self._fd, (json.dumps(record, sort_keys=False) + "\n").encode())

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class _TensorBoard:
    """SummaryWriter when the tensorboard package is installed; otherwise a no-op (one warning line)."""

    def __init__(self, log_dir: Path, enabled: bool):
        self.writer = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # noqa: BLE001 - ImportError, or a broken tensorboard install
            warnings.warn(
                "TensorBoard logging is off: the 'tensorboard' package is not installed "
                "(pip install tensorboard, or set tensorboard=false)",
                stacklevel=3,
            )
            return
        self.writer = SummaryWriter(log_dir=str(log_dir))

    def scalars(self, prefix: str, values: Dict[str, float], step: int) -> None:
        if self.writer is not None:
            for k, v in values.items():
                self.writer.add_scalar(f"{prefix}/{k}", v, step)

    def image(self, tag: str, img: Tensor, step: int) -> None:
        if self.writer is not None:
            self.writer.add_image(tag, img.detach().float().clamp(0, 1).cpu(), step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()


class _EpochIndexed(torch.utils.data.Dataset):
    """``dataset[(index, epoch)]``: the epoch travels with the index (safe with worker processes)."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        return self.dataset[(int(item[0]), int(item[1]))]  # KittiRawDataset reads the epoch from the tuple


def _collate(samples: List[Dict[str, Any]]) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if isinstance(values[0], Tensor):
            out[key] = torch.stack(values)
        else:
            out[key] = values
    return out


def _seed_everything(seed: int) -> None:
    import random

    import numpy as np

    random.seed(mix_seed(seed, 1))
    np.random.seed(mix_seed(seed, 2) % (2**32))
    torch.manual_seed(mix_seed(seed, 3))


class PerDirectionPasses:
    """A model whose ``forward_bidirectional`` runs the two directions as two calls of the model.

    The release's ``run_raft`` is called once per direction (and per view), so in training mode
    the context encoder's batch norm normalises each direction's batch of B on its own and
    updates its running statistics once per call; ``RAFTMSF.forward_bidirectional`` runs both
    directions as one batch of 2B. :func:`raft_msf.losses.run_selfsup_passes` given this wrapper
    makes the four passes the release's four calls, in its order (L1->L2, L2->L1, flipped
    R1->R2, flipped R2->R1). The trainer uses it for ``passes: per_direction``.
    """

    def __init__(self, model: nn.Module):
        self.model = model

    def forward_bidirectional(self, img1: Tensor, img2: Tensor, K: Tensor, K2: Optional[Tensor] = None, *,
                              iters: Optional[int] = None, final_only: bool = False):
        """(model(img1, img2, K), model(img2, img1, K2)); K2 defaults to K. Same outputs as ``RAFTMSF.forward_bidirectional``."""
        K2 = K if K2 is None else K2
        return (self.model(img1, img2, K, iters=iters, final_only=final_only),
                self.model(img2, img1, K2, iters=iters, final_only=final_only))


class _StepModule(nn.Module):
    """model + loss in one module, so DistributedDataParallel sees the whole step in one forward."""

    def __init__(self, trainer: "Trainer", model: nn.Module, loss_fn: nn.Module):
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn
        self._trainer = [trainer]  # a list: not registered as a submodule

    def forward(self, batch: Dict[str, Any], include_sf: bool = True):
        return self._trainer[0].compute_loss(self.model, self.loss_fn, batch, include_sf=include_sf)


class Trainer:
    """Builds everything from a :class:`TrainConfig` and runs the loop (:meth:`fit`)."""

    log_name = "train_log.jsonl"

    def __init__(self, config: TrainConfig, resume: bool = False, dist_info: Optional[DistInfo] = None):
        self.config = config
        self.resume = bool(resume)
        config.validate()
        self.dist = dist_info if dist_info is not None else init_distributed(config.device)
        self.device = self.dist.device
        config.check_device(self.device.type)
        if config.mixed_precision == "bf16" and self.device.type == "cuda":
            raise ConfigError(
                "mixed_precision=bf16 on CUDA is not supported: the model's autocast uses float16 on CUDA "
                "(use mixed_precision=fp16, or none)"
            )
        if (self.dist.distributed and not config.ddp_find_unused_parameters and not config.model.disp_init_grad
                and config.model.disp_init != "zero"):
            raise ConfigError(
                "model.disp_init_grad=false leaves the disparity-init head without a gradient (the release's "
                "detached init), and DistributedDataParallel then fails at the second step: set "
                "ddp_find_unused_parameters=true (train_kitti_release.yaml does)"
            )
        if config.num_threads is not None:
            torch.set_num_threads(int(config.num_threads))
        self.output_dir = Path(config.output_dir)
        self.checkpoint_dir = self.output_dir / "checkpoints"
        self.is_main = self.dist.is_main

    # ---- builders (hooks) --------------------------------------------------------------------
    def build_model(self) -> nn.Module:
        from raft_msf.model import RAFTMSF

        cfg = self.config
        model_cfg = dataclasses.replace(
            cfg.model,
            iters=cfg.iters if cfg.iters is not None else cfg.model.iters,
            mixed_precision=cfg.mixed_precision != "none",
        )
        return RAFTMSF.from_config(model_cfg)

    def build_loss(self) -> nn.Module:
        from raft_msf.losses import SelfSupSceneFlowLoss

        return SelfSupSceneFlowLoss(**dataclasses.asdict(self.config.loss))

    def build_augmentation(self) -> nn.Module:
        from raft_msf.data.augmentation import ResizeOnly, SceneFlowAugmentation

        a = self.config.augmentation
        if not a.enabled:
            return ResizeOnly(a.output_size, exact_corners=a.exact_corners)
        kwargs = dataclasses.asdict(a)
        kwargs.pop("enabled")
        return SceneFlowAugmentation(**kwargs)

    def build_raw_dataset(self, split_file: str, root: str, train: bool):
        from raft_msf.data.kitti_raw import KittiRawDataset

        d = self.config.data
        split = Path(split_file)
        if not split.is_absolute() and not split.is_file() and (Path(root) / split).is_file():
            split = Path(root) / split
        return KittiRawDataset(
            root,
            str(split),
            image_ext=d.image_ext,
            crop_size=d.crop_size if train else None,
            flip_prob=d.flip_prob if train else 0.0,
            seed=self.config.seed,
            on_error=d.on_error,
            flip_convention=self.config.flip_convention,
        )

    def _loader(self, dataset, sampler) -> torch.utils.data.DataLoader:
        workers = self.config.data.num_workers
        return torch.utils.data.DataLoader(
            _EpochIndexed(dataset),
            batch_sampler=sampler,
            num_workers=workers,
            collate_fn=_collate,
            pin_memory=self.device.type == "cuda",
            persistent_workers=False,
            prefetch_factor=2 if workers > 0 else None,
            # the base seed of the workers comes from this generator, not the global RNG
            generator=torch.Generator().manual_seed(mix_seed(self.config.seed, 17)),
        )

    def build_train_loader(self, start_step: int) -> Tuple[Iterator[Dict[str, Any]], int]:
        """An iterator over this rank's micro-batches from ``start_step``, and the steps per epoch."""
        cfg = self.config
        if not cfg.data.root or not cfg.data.split_file:
            raise ConfigError("data.root and data.split_file must be set (KITTI raw root and training split)")
        dataset = self.build_raw_dataset(cfg.data.split_file, cfg.data.root, train=True)
        sampler = StepBatchSampler(
            len(dataset),
            cfg.batch_size,
            seed=cfg.seed,
            total_steps=cfg.total_steps,
            start_step=start_step,
            accum_steps=cfg.grad_accum_steps,
            rank=self.dist.rank,
            world_size=self.dist.world_size,
        )
        self.train_sampler = sampler
        return iter(self._loader(dataset, sampler)), sampler.steps_per_epoch

    def build_val_loader(self) -> Optional[torch.utils.data.DataLoader]:
        d = self.config.data
        if not d.val_split_file:
            return None
        dataset = self.build_raw_dataset(d.val_split_file, d.val_root or d.root, train=False)
        n = len(dataset)
        if d.val_max_batches is not None:
            n = min(n, d.val_max_batches * d.val_batch_size)
        mine = list(range(self.dist.rank, n, self.dist.world_size))
        batches = [[(i, 0) for i in mine[j : j + d.val_batch_size]] for j in range(0, len(mine), d.val_batch_size)]
        return self._loader(dataset, batches)

    # ---- per-step hooks ----------------------------------------------------------------------
    def prepare_batch(self, batch: Dict[str, Any], augment: nn.Module, generator: Optional[torch.Generator]):
        """Move to the device and augment (no grad)."""
        dev = self.device
        batch = {k: (v.to(dev, non_blocking=True) if isinstance(v, Tensor) else v) for k, v in batch.items()}
        with torch.no_grad():
            batch = augment(batch, generator=generator)
        return batch

    def pass_runner(self, model: nn.Module):
        """What runs a pair's two directions: ``model`` itself (``passes: batched``) or :class:`PerDirectionPasses`."""
        return PerDirectionPasses(model) if self.config.passes == "per_direction" else model

    def compute_loss(self, model: nn.Module, loss_fn: nn.Module, batch: Dict[str, Any], include_sf: bool = True):
        """The four passes and the self-supervised loss; returns (total, terms dict, fwd pass).

        ``include_sf=False`` trains on L_D alone (``disparity_only_steps``); the terms are all logged.
        """
        from raft_msf.losses import StereoImages, run_selfsup_passes

        images = StereoImages(batch["l1"], batch["l2"], batch["r1"], batch["r2"])
        passes = run_selfsup_passes(self.pass_runner(model), images, batch["K_l"], batch["K_r"], self.config.flip_convention)
        out = loss_fn(images, batch["K_l"], *passes, include_sf=include_sf)
        return out.total, out.terms, passes.fwd

    # ---- the loop ----------------------------------------------------------------------------
    def _micro_generator(self, generator: torch.Generator, step: int, micro: int) -> torch.Generator:
        chunk = micro * self.dist.world_size + self.dist.rank
        generator.manual_seed(mix_seed(self.config.seed, 29, step, chunk))
        return generator

    def fit(self) -> TrainResult:
        cfg = self.config
        t_start = time.time()
        if self.is_main:
            self.output_dir.mkdir(parents=True, exist_ok=True)
        _seed_everything(cfg.seed + self.dist.rank)

        model = self.build_model().to(self.device)
        loss_fn = self.build_loss().to(self.device)
        augment = self.build_augmentation().to(self.device)
        self.model = model
        optimizer = torch.optim.Adam(
            model.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas), eps=cfg.optim.eps,
            weight_decay=cfg.optim.weight_decay,
        )
        scheduler = build_scheduler(optimizer, cfg.optim, cfg.total_steps)
        use_scaler = cfg.mixed_precision == "fp16"
        scaler = torch.amp.GradScaler(self.device.type, enabled=use_scaler)
        aug_gen = torch.Generator()  # CPU generator (the augmentation draws on the CPU)
        self.init_from_pretrained(model)

        # -- resume
        start_step, epoch = 0, 0
        ckpt_path: Optional[Path] = None
        if self.resume:
            ckpt_path = latest_checkpoint(self.checkpoint_dir)
            if ckpt_path is None:
                if self.is_main:
                    print(f"[raft_msf.train] --resume: no checkpoint in {self.checkpoint_dir}; starting from step 0", flush=True)
            else:
                state = load_checkpoint(ckpt_path, map_location=self.device)
                model.load_state_dict(state["model"])
                optimizer.load_state_dict(state["optimizer"])
                scheduler.load_state_dict(state["scheduler"])
                if state.get("scaler"):
                    scaler.load_state_dict(state["scaler"])
                start_step, epoch = int(state["step"]), int(state["epoch"])
                self._warn_config_changes(state.get("config"))
                restore_rng_state(state["rng"], {"augmentation": aug_gen})
                if self.is_main:
                    print(f"[raft_msf.train] resumed from {ckpt_path} at step {start_step}", flush=True)
        if self.is_main:
            cfg.to_yaml(self.output_dir / "config.yaml")
        log = JsonlLogger(self.output_dir / self.log_name, enabled=self.is_main)
        if self.resume:
            log.truncate_after(start_step)
        tb = _TensorBoard(self.output_dir / "tensorboard", enabled=self.is_main and cfg.tensorboard)

        step_module: nn.Module = _StepModule(self, model, loss_fn)
        ddp = None
        if self.dist.distributed:
            ddp = nn.parallel.DistributedDataParallel(
                step_module,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=cfg.ddp_find_unused_parameters,
            )
            step_module = ddp

        loader, steps_per_epoch = self.build_train_loader(start_step)
        val_loader = self.build_val_loader()
        progress = None
        if self.is_main and cfg.progress:
            from tqdm import tqdm

            progress = tqdm(total=cfg.total_steps, initial=start_step, desc="train", dynamic_ncols=True, unit="step")

        loss_history: List[Tuple[int, float]] = []
        val_history: List[Tuple[int, float]] = []
        window: Dict[str, float] = {}
        window_n = 0
        window_t0 = time.time()
        last_ckpt = ckpt_path
        params = [p for p in model.parameters() if p.requires_grad]
        model.train()
        step = start_step
        try:
            while step < cfg.total_steps:
                epoch = step // steps_per_epoch
                optimizer.zero_grad(set_to_none=True)
                step_terms: Dict[str, Tensor] = {}
                last_batch = last_fwd = None
                for micro in range(cfg.grad_accum_steps):
                    raw = next(loader)
                    batch = self.prepare_batch(raw, augment, self._micro_generator(aug_gen, step, micro))
                    sync = ddp is None or micro == cfg.grad_accum_steps - 1
                    with (contextlib.nullcontext() if sync else ddp.no_sync()):
                        total, terms, fwd = step_module(batch, include_sf=step >= cfg.disparity_only_steps)
                        if not torch.isfinite(total.detach()):
                            raise FloatingPointError(
                                f"training loss is {total.item()} at step {step} (micro-batch {micro}); "
                                f"terms: { {k: float(v) for k, v in terms.items()} }"
                            )
                        scaler.scale(total / cfg.grad_accum_steps).backward()
                    for k, v in terms.items():
                        step_terms[k] = step_terms.get(k, 0.0) + v.detach().float() / cfg.grad_accum_steps
                    last_batch, last_fwd = batch, fwd
                scaler.unscale_(optimizer)
                self.on_gradients(step, model)
                group_norms = grouped_grad_norms(model, cfg.grad_norm_groups)
                if cfg.optim.grad_clip:
                    grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
                else:
                    grad_norm = torch.sqrt(sum((p.grad.detach().float() ** 2).sum() for p in params if p.grad is not None))
                lr = optimizer.param_groups[0]["lr"]
                scaler.step(optimizer)
                scaler.update()
                scheduler.step()
                step += 1

                # -- bookkeeping (rank-mean of the terms: one small all_reduce per step)
                names = sorted(step_terms)
                vec = all_reduce_mean(torch.stack([step_terms[k] for k in names]).detach())
                values = {k: float(v) for k, v in zip(names, vec.tolist())}
                values["grad_norm"] = float(grad_norm)
                values.update({f"grad_norm.{k}": v for k, v in group_norms.items()})
                loss_value = values.get("total", float("nan"))
                loss_history.append((step, loss_value))
                for k, v in values.items():
                    window[k] = window.get(k, 0.0) + v
                window_n += 1
                if progress is not None:
                    progress.update(1)
                    progress.set_postfix(loss=f"{loss_value:.4f}", lr=f"{lr:.2e}")
                if step % cfg.log_every == 0 or step == cfg.total_steps:
                    dt = time.time() - window_t0
                    rec = {"kind": "train", "step": step, "epoch": epoch, "lr": lr}
                    rec.update({k: v / window_n for k, v in window.items()})
                    rec["loss"] = rec.get("total", loss_value)
                    rec["step_time_s"] = dt / window_n
                    rec["samples_per_s"] = window_n * cfg.batch_size * self.dist.world_size * cfg.grad_accum_steps / max(dt, 1e-9)
                    rec["time"] = time.time()
                    log.log(rec)
                    tb.scalars("train", {k: v for k, v in rec.items() if k not in ("kind", "step", "time")}, step)
                    window, window_n, window_t0 = {}, 0, time.time()
                if self.is_main and cfg.image_every and step % cfg.image_every == 0 and last_fwd is not None:
                    self._log_images(tb, last_batch, last_fwd, step)
                if val_loader is not None and cfg.val_every and step % cfg.val_every == 0:
                    val = self.validate(model, loss_fn, val_loader)
                    val_history.append((step, val["total"]))
                    log.log({"kind": "val", "step": step, "epoch": epoch, **val, "time": time.time()})
                    tb.scalars("val", val, step)
                if (cfg.checkpoint_every and step % cfg.checkpoint_every == 0) or step == cfg.total_steps:
                    last_ckpt = self._save(model, optimizer, scheduler, scaler, aug_gen, step, step // steps_per_epoch) or last_ckpt
        finally:
            if progress is not None:
                progress.close()
            tb.close()
            log.close()

        weights_path = None
        if self.is_main:
            weights_path = self.save_final_weights(model)
        barrier()
        return TrainResult(
            final_step=step,
            start_step=start_step,
            loss_history=loss_history,
            val_history=val_history,
            output_dir=self.output_dir,
            checkpoint_dir=self.checkpoint_dir,
            last_checkpoint=last_ckpt,
            log_path=self.output_dir / self.log_name,
            weights_path=weights_path,
            config_path=self.output_dir / "config.yaml",
            elapsed_s=time.time() - t_start,
        )

    # ---- pieces ------------------------------------------------------------------------------
    def on_gradients(self, step: int, model: nn.Module) -> None:
        """Hook: called with the summed (all-reduced, unscaled, not yet clipped) gradients of ``step``."""

    def init_from_pretrained(self, model: nn.Module) -> None:
        """Hook: load starting weights (fine-tuning). Nothing for self-supervised training."""

    def _save(self, model, optimizer, scheduler, scaler, aug_gen, step: int, epoch: int) -> Optional[Path]:
        path = None
        if self.is_main:
            path = save_checkpoint(
                self.checkpoint_dir,
                step,
                model=model,
                optimizer=optimizer,
                scheduler=scheduler,
                scaler=scaler,
                epoch=epoch,
                config=self.config.to_dict(),
                generators={"augmentation": aug_gen},
                keep=self.config.keep_checkpoints,
            )
        barrier()  # the other ranks wait until the checkpoint is on disk
        return path

    def save_final_weights(self, model: nn.Module) -> Optional[Path]:
        try:
            from raft_msf.weights import save_weights
        except ImportError:
            warnings.warn("raft_msf.weights is not available: final weights not exported (checkpoints are)", stacklevel=2)
            return None
        target = self.output_dir / "weights"
        out = save_weights(model, target)
        return Path(out) if out is not None else target

    @torch.no_grad()
    def validate(self, model: nn.Module, loss_fn: nn.Module, loader) -> Dict[str, float]:
        """Self-supervised loss on the validation split (resize only, eval mode), mean over samples."""
        from raft_msf.data.augmentation import ResizeOnly

        resize = ResizeOnly(self.config.augmentation.output_size)
        was_training = model.training
        model.eval()
        sums: Dict[str, Tensor] = {}
        count = torch.zeros((), dtype=torch.float64)
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            for raw in loader:
                batch = self.prepare_batch(raw, resize, None)
                _, terms, _ = Trainer.compute_loss(self, model, loss_fn, batch)  # self-supervised, also when fine-tuning
                n = batch["l1"].shape[0]
                for k, v in terms.items():
                    sums[k] = sums.get(k, torch.zeros((), dtype=torch.float64)) + float(v) * n
                count += n
        model.train(was_training)
        names = sorted(sums) or ["total"]
        vec = torch.stack([sums.get(k, torch.zeros((), dtype=torch.float64)) for k in names] + [count])
        if self.dist.distributed:
            import torch.distributed as dist

            vec = vec.to(self.device)
            dist.all_reduce(vec)
            vec = vec.cpu()
        total_count = max(float(vec[-1]), 1.0)
        return {k: float(v) / total_count for k, v in zip(names, vec[:-1].tolist())}

    def _log_images(self, tb: _TensorBoard, batch, fwd, step: int) -> None:
        if tb.writer is None:
            return
        tb.image("train/l1", batch["l1"][0], step)
        disp = fwd.disp[-1][0].detach().float()
        tb.image("train/disp", disp / disp.max().clamp(min=1e-6), step)

    def _warn_config_changes(self, saved: Optional[Dict[str, Any]]) -> None:
        if not saved or not self.is_main:
            return
        ignore = {"total_steps", "log_every", "checkpoint_every", "keep_checkpoints", "progress", "tensorboard",
                  "image_every", "output_dir", "device", "num_threads", "data.num_workers", "finetune.init_weights"}
        now = self.config.to_dict()
        changed = []

        def walk(a, b, prefix):
            if isinstance(a, dict) and isinstance(b, dict):
                for k in sorted(set(a) | set(b)):
                    walk(a.get(k), b.get(k), f"{prefix}{k}.")
            elif a != b and prefix.rstrip(".") not in ignore:
                changed.append(f"{prefix.rstrip('.')}: {b!r} -> {a!r}")

        walk(now, saved, "")
        if changed:
            warnings.warn("resuming with a changed config (the result is no longer a continuation of the same run): "
                          + "; ".join(changed), stacklevel=3)


def train(config: TrainConfig, resume: bool = False) -> TrainResult:
    """Self-supervised training from ``config``; ``resume`` continues from the newest checkpoint in output_dir."""
    return Trainer(config, resume=resume).fit()
