"""Semi-supervised fine-tuning (REFERENCE.md §5): batches of KITTI 2015 GT examples + KITTI raw examples.

Each micro-batch holds ``finetune.gt_per_batch`` (1) KITTI Scene Flow 2015 training pairs with
ground truth and ``finetune.raw_per_batch`` (3) KITTI raw pairs. The loss
(:class:`raft_msf.losses.SemiSupFinetuneLoss`) max-balances the self-supervised total of the
whole batch against the supervised disparity (D1 + D2) and flow terms of the GT part, computed on
flip-post-processed predictions (a third, flipped-left bidirectional pass with autograd: 6 passes
per sample as in Self-Mono-SF; the right-view pair runs without autograd). As in training,
``passes: per_direction`` runs every pair's two directions as two model calls
(:class:`~raft_msf.train.trainer.PerDirectionPasses`, the release's run_raft calls) and
``flip_convention`` mirrors the principal point of every flipped pass.

GT examples (Self-Mono-SF fine-tune augmentation): an integer crop of scale s ~ U[0.94, 1] of
the frame at a random offset, images resized to ``augmentation.output_size`` (K: c -= offset, then
scaled), ground truth cropped but not resized, with K_gt = the cropped, unscaled intrinsics. Raw
examples go through the usual ``SceneFlowAugmentation``. No photometric augmentation of the GT part.

Order: the GT set defines the epoch (``steps_per_epoch = n_gt // (gt_per_batch x world x accum)``,
REFERENCE.md §5: an epoch is one pass over the GT set); the raw examples follow their own
permutations. Both are pure functions of (seed, step), so ``--resume`` is exact as for training.
Everything else (optimizer, schedule, checkpoints, logging, DDP) is :class:`Trainer`'s.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from .config import ConfigError, TrainConfig
from .distributed import StepBatchSampler
from .trainer import Trainer, TrainResult, mix_seed

__all__ = ["FinetuneTrainer", "finetune", "Kitti2015TrainSet", "GT_SCALE_RANGE"]

#: Self-Mono-SF fine-tune crop scale (of the already cropped frame).
GT_SCALE_RANGE = (0.94, 1.0)


class Kitti2015TrainSet(torch.utils.data.Dataset):
    """KITTI 2015 training pairs as dicts of tensors at the original size (GT as (1|2, H, W) + bool masks).

    ``dataset[(index, epoch)]``; the crop is done later, batch-wise, in :meth:`FinetuneTrainer.prepare_batch`.
    """

    def __init__(self, root: str, indices: Optional[List[int]] = None):
        from raft_msf.data.kitti2015 import Kitti2015Dataset

        self.ds = Kitti2015Dataset(root, "training", indices, load_right=True, load_gt=True)

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, item) -> Dict[str, Any]:
        index = int(item[0]) if isinstance(item, (tuple, list)) else int(item)
        s = self.ds[index]

        def f(img: Tensor) -> Tensor:
            return img.float().div(255.0)

        def m(key: str, channels_last: bool = False) -> Tuple[Tensor, Tensor]:
            value = torch.from_numpy(np.asarray(s.gt[key], dtype=np.float32))
            value = value.permute(2, 0, 1) if channels_last else value.unsqueeze(0)
            return value.contiguous(), torch.from_numpy(np.asarray(s.gt_valid[key], dtype=bool)).unsqueeze(0)

        d1, d1v = m("disp_occ_0")
        d2, d2v = m("disp_occ_1")
        fl, flv = m("flow_occ", channels_last=True)
        K = s.K.float() if isinstance(s.K, Tensor) else torch.as_tensor(s.K, dtype=torch.float32)
        return {
            "l1": f(s.image1), "l2": f(s.image2), "r1": f(s.image1_right), "r2": f(s.image2_right),
            "K_l": K, "K_r": K.clone(),
            "disp1": d1, "disp1_valid": d1v, "disp2": d2, "disp2_valid": d2v, "flow": fl, "flow_valid": flv,
        }


class _FinetuneLoss(nn.Module):
    def __init__(self, selfsup: nn.Module, semisup: nn.Module):
        super().__init__()
        self.selfsup = selfsup
        self.semisup = semisup


class FinetuneTrainer(Trainer):
    """:class:`Trainer` with the fine-tuning batch, loss and starting weights."""

    log_name = "finetune_log.jsonl"

    def __init__(self, config: TrainConfig, resume: bool = False, dist_info=None):
        super().__init__(config, resume=resume, dist_info=dist_info)
        ft = config.finetune
        if not ft.kitti2015_root:
            raise ConfigError("finetune.kitti2015_root must be set (the KITTI Scene Flow 2015 folder with training/)")

    # ---- builders ----------------------------------------------------------------------------
    def build_loss(self) -> nn.Module:
        from raft_msf.losses import SemiSupFinetuneLoss

        kwargs = {"gamma": self.config.loss.gamma, "baseline": self.config.loss.baseline}
        kwargs.update(self.config.finetune.loss)
        return _FinetuneLoss(super().build_loss(), SemiSupFinetuneLoss(**kwargs))

    def init_from_pretrained(self, model: nn.Module) -> None:
        path = self.config.finetune.init_weights
        if not path:
            return
        p = Path(path)
        if (p.is_file() and p.suffix == ".pt") or (p.is_dir() and (p / "latest").is_file()):
            from .checkpoint import load_checkpoint

            model.load_state_dict(load_checkpoint(p, map_location=self.device)["model"])
        else:
            from raft_msf.weights import load_weights

            loaded = load_weights(p, map_location=self.device)
            model.load_state_dict(loaded.state_dict())
        if self.is_main:
            print(f"[raft_msf.finetune] initial weights from {p}", flush=True)

    def build_train_loader(self, start_step: int) -> Tuple[Iterator[Dict[str, Any]], int]:
        cfg, ft = self.config, self.config.finetune
        if not cfg.data.root or not cfg.data.split_file:
            raise ConfigError("data.root and data.split_file must be set (KITTI raw examples of the mixed batches)")
        gt_set = Kitti2015TrainSet(ft.kitti2015_root, ft.gt_indices)
        common = dict(total_steps=cfg.total_steps, start_step=start_step, accum_steps=cfg.grad_accum_steps,
                      rank=self.dist.rank, world_size=self.dist.world_size)
        gt_sampler = StepBatchSampler(len(gt_set), ft.gt_per_batch, seed=cfg.seed, **common)
        gt_iter = iter(self._loader(gt_set, gt_sampler))
        raw_iter: Optional[Iterator] = None
        if ft.raw_per_batch > 0:
            raw_set = self.build_raw_dataset(cfg.data.split_file, cfg.data.root, train=True)
            # the raw examples cycle on their own epochs, indexed by the GT step
            raw_sampler = StepBatchSampler(len(raw_set), ft.raw_per_batch, seed=mix_seed(cfg.seed, 101), **common)
            raw_iter = iter(self._loader(raw_set, raw_sampler))

        def batches():
            for gt in gt_iter:
                yield {"gt": gt, "raw": next(raw_iter) if raw_iter is not None else None}

        return batches(), gt_sampler.steps_per_epoch

    # ---- per step ----------------------------------------------------------------------------
    def prepare_batch(self, batch, augment, generator):
        dev = self.device
        gt = {k: (v.to(dev) if isinstance(v, Tensor) else v) for k, v in batch["gt"].items()}
        out_h, out_w = self.config.augmentation.output_size
        from raft_msf import geometry
        from raft_msf.data.augmentation import resize_only

        h, w = gt["l1"].shape[-2:]
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        s = GT_SCALE_RANGE[0] + (GT_SCALE_RANGE[1] - GT_SCALE_RANGE[0]) * float(torch.rand((), generator=g, dtype=torch.float64))
        ch, cw = int(math.floor(h * s)), int(math.floor(w * s))
        y0 = int(torch.randint(0, h - ch + 1, (), generator=g))
        x0 = int(torch.randint(0, w - cw + 1, (), generator=g))
        crop = {k: gt[k][..., y0 : y0 + ch, x0 : x0 + cw] for k in ("l1", "l2", "r1", "r2", "disp1", "disp1_valid",
                                                                   "disp2", "disp2_valid", "flow", "flow_valid")}
        K_gt = geometry.crop_intrinsics(gt["K_l"], float(x0), float(y0))
        K_r_gt = geometry.crop_intrinsics(gt["K_r"], float(x0), float(y0))
        imgs, (K_l, K_r) = resize_only([crop[k] for k in ("l1", "l2", "r1", "r2")], [K_gt, K_r_gt], (out_h, out_w))
        merged = dict(zip(("l1", "l2", "r1", "r2"), imgs))
        merged["K_l"], merged["K_r"] = K_l, K_r
        if batch["raw"] is not None:
            raw = super().prepare_batch(batch["raw"], augment, generator)
            for k in ("l1", "l2", "r1", "r2", "K_l", "K_r"):
                merged[k] = torch.cat([merged[k], raw[k].to(merged[k].dtype)], dim=0)
        merged["num_gt"] = int(K_gt.shape[0])
        merged["K_gt"] = K_gt
        merged["targets"] = {k: crop[k] for k in ("disp1", "disp1_valid", "disp2", "disp2_valid", "flow", "flow_valid")}
        return merged

    def compute_loss(self, model: nn.Module, loss_fn: nn.Module, batch: Dict[str, Any], include_sf: bool = True):
        from raft_msf.geometry import flip_intrinsics
        from raft_msf.inference import flip_back, flip_postprocess
        from raft_msf.losses import FinetuneTargets, StereoImages, run_selfsup_passes

        images = StereoImages(batch["l1"], batch["l2"], batch["r1"], batch["r2"])
        runner = self.pass_runner(model)
        convention = self.config.flip_convention
        passes = run_selfsup_passes(runner, images, batch["K_l"], batch["K_r"], convention)
        unsup = loss_fn.selfsup(images, batch["K_l"], *passes, include_sf=include_sf)
        n = batch["num_gt"]
        width = images.width
        # flipped-left pass of the GT examples (with autograd) for the post-processed outputs
        fwd_f, _ = runner.forward_bidirectional(images.left1[:n].flip(-1), images.left2[:n].flip(-1),
                                                flip_intrinsics(batch["K_l"][:n], width, convention))
        disp_pp, sf_pp = [], []
        for d, sf, d_f, sf_f in zip(passes.fwd.disp, passes.fwd.sf, fwd_f.disp, fwd_f.sf):
            d_b, sf_b = flip_back(d_f, sf_f)
            disp_pp.append(flip_postprocess(d[:n], d_b))
            sf_pp.append(flip_postprocess(sf[:n], sf_b))
        t = batch["targets"]
        targets = FinetuneTargets(t["disp1"], t["disp1_valid"], t["disp2"], t["disp2_valid"], t["flow"], t["flow_valid"])
        out = loss_fn.semisup(unsup.total, disp_pp, sf_pp, batch["K_gt"], targets)
        terms = dict(out.terms)
        terms.update({f"unsup_{k}": v for k, v in unsup.terms.items() if k != "total"})
        return out.total, terms, passes.fwd

    def validate(self, model, loss_fn, loader):
        return super().validate(model, loss_fn.selfsup, loader)


def finetune(config: TrainConfig, resume: bool = False) -> TrainResult:
    """Semi-supervised fine-tuning from ``config`` (``finetune.*`` section); same outputs as :func:`train`."""
    return FinetuneTrainer(config, resume=resume).fit()
