"""Diagnosing whether scene flow can be learned: small, rerunnable experiments on labelled pairs.

Each function takes KITTI-2015-format pairs with ground truth (e.g. ``raft-msf make-synthetic``'s
``kitti2015/``) and reports the optical-flow scores Fl-all (%) and Fl-EPE (px), pooled over the
pairs' valid ``flow_occ`` pixels, next to the zero-motion scores of the same pixels:

* :func:`direct_optimisation` -- no network: a free scene-flow field on the 1/8 grid, bilinearly
  upsampled, optimised with Adam under the forward image term (``ops.warp_by_scene_flow`` +
  ``photometric_distance``) plus the 3-D smoothness, with the GT disparity of frame t. Shows
  whether gradient descent on the loss finds the motion at all.
* :func:`overfit` -- a network trained on the pairs themselves, either self-supervised (the
  training loss, :class:`raft_msf.losses.SelfSupSceneFlowLoss`, with any of its switches) or
  supervised (the fine-tune loss's GT terms alone), with per-term losses, the mean |sf| and the
  flow scores every ``eval_every`` steps. Supervised learning shows what the architecture and
  optimiser can do; self-supervised overfitting shows what the training signal gives.

``raft-msf diagnose direct|overfit`` runs them from the command line (one JSON record per line).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from . import ops
from .data.kitti2015 import Kitti2015Dataset
from .eval.metrics import flow_outliers
from .geometry import KITTI_BASELINE_M, backproject, disp_to_depth
from .losses import FinetuneTargets, SelfSupSceneFlowLoss, SemiSupFinetuneLoss, StereoImages, run_selfsup_passes
from .losses.photometric import DEFAULT_SSIM_WEIGHT, photometric_distance
from .losses.scene_flow import POINT_NORM_EPS
from .losses.selfsup import DEFAULT_SF_SMOOTH_WEIGHT
from .losses.smoothness import edge_aware_smoothness_map
from .model import RAFTMSF, RAFTMSFConfig

__all__ = ["LabelledPairs", "load_pairs", "flow_scores", "direction_cosine", "direct_optimisation", "overfit", "config_with",
           "OVERFIT_MODES", "DIRECT_LR", "OVERFIT_LR"]

#: Downsampling of the directly optimised field (the network's state lives at 1/8 as well).
DIRECT_GRID = 8
#: Default learning rates: Adam on the free field (metres) and on the network (the demo's rate).
DIRECT_LR = 0.05
OVERFIT_LR = 2e-4
OVERFIT_MODES = ("selfsup", "supervised")


@dataclass
class LabelledPairs:
    """A batch of labelled pairs at their original size.

    l1, l2, r1, r2: (B, 3, H, W) float images in [0, 1]; K: (B, 3, 3).
    disp1 / disp2 / flow: (B, 1|2, H, W) GT in pixels (disp_occ_0, disp_occ_1, flow_occ) with
    bool masks ``*_valid`` (B, 1, H, W).
    """

    l1: Tensor
    l2: Tensor
    r1: Tensor
    r2: Tensor
    K: Tensor
    disp1: Tensor
    disp1_valid: Tensor
    disp2: Tensor
    disp2_valid: Tensor
    flow: Tensor
    flow_valid: Tensor

    @property
    def width(self) -> int:
        return int(self.l1.shape[-1])

    def __len__(self) -> int:
        return int(self.l1.shape[0])

    def targets(self) -> FinetuneTargets:
        return FinetuneTargets(self.disp1, self.disp1_valid, self.disp2, self.disp2_valid, self.flow, self.flow_valid)

    def subset(self, indices: Sequence[int]) -> "LabelledPairs":
        """The pairs at ``indices`` (batch positions)."""
        index = torch.as_tensor(list(indices), dtype=torch.long)
        return LabelledPairs(*(getattr(self, f.name).index_select(0, index) for f in dataclasses.fields(self)))


def load_pairs(root, indices: Sequence[int]) -> LabelledPairs:
    """Pairs ``indices`` of the KITTI Scene Flow 2015 folder ``root`` (same image size), GT and right views."""
    if not indices:
        raise ValueError("load_pairs needs at least one pair index")
    dataset = Kitti2015Dataset(root, indices=list(indices), load_right=True)
    samples = [dataset[i] for i in range(len(dataset))]
    shapes = {tuple(s.image1.shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"pairs {list(indices)} of {root} have different image sizes: {sorted(shapes)}")

    def images(attr: str) -> Tensor:
        return torch.stack([getattr(s, attr).float() / 255.0 for s in samples])

    def gt(key: str) -> Tensor:
        maps = [torch.from_numpy(np.asarray(s.gt[key], np.float32)) for s in samples]
        return torch.stack([m.permute(2, 0, 1) if m.dim() == 3 else m[None] for m in maps])

    def valid(key: str) -> Tensor:
        return torch.stack([torch.from_numpy(np.asarray(s.gt_valid[key], bool))[None] for s in samples])

    return LabelledPairs(
        images("image1"), images("image2"), images("image1_right"), images("image2_right"),
        torch.stack([s.K.float() for s in samples]),
        gt("disp_occ_0"), valid("disp_occ_0"), gt("disp_occ_1"), valid("disp_occ_1"), gt("flow_occ"), valid("flow_occ"),
    )


def flow_scores(flow: Tensor, pairs: LabelledPairs) -> Dict[str, float]:
    """{"Fl-all": %, "Fl-EPE": px} of a (B, 2, H, W) flow, pooled over the valid GT pixels of all pairs."""
    if flow.shape != pairs.flow.shape:
        raise ValueError(f"flow must have the GT's shape {tuple(pairs.flow.shape)}, got {tuple(flow.shape)}")
    outliers = errors = count = 0.0
    for b in range(flow.shape[0]):
        valid = pairs.flow_valid[b, 0].numpy()
        epe, bad = flow_outliers(flow[b].detach().permute(1, 2, 0).numpy(), pairs.flow[b].permute(1, 2, 0).numpy())
        outliers += float(bad[valid].sum())
        errors += float(epe[valid].sum())
        count += float(valid.sum())
    count = max(count, 1.0)
    return {"Fl-all": 100.0 * outliers / count, "Fl-EPE": errors / count}


def direction_cosine(sf_fwd: Tensor, sf_bwd: Tensor) -> float:
    """Cosine of the mean forward and the mean backward scene flow (B, 3, H, W each).

    About -1 when the two directions are told apart (static scenes: s_b = -s_f), about +1 for a
    direction-blind network that predicts one motion for both orders of the images.
    """
    a, b = sf_fwd.mean(dim=(0, 2, 3)), sf_bwd.mean(dim=(0, 2, 3))
    return float(torch.dot(a, b) / (a.norm() * b.norm()).clamp_min(1e-12))


def _zero_motion(pairs: LabelledPairs) -> Dict[str, float]:
    return flow_scores(torch.zeros_like(pairs.flow), pairs)


def direct_optimisation(
    pairs: LabelledPairs,
    steps: int = 100,
    lr: float = DIRECT_LR,
    smooth_weight: float = DEFAULT_SF_SMOOTH_WEIGHT,
    ssim_weight: float = DEFAULT_SSIM_WEIGHT,
    baseline: float = KITTI_BASELINE_M,
    photometric: str = "ssim_l1",
) -> Dict[str, Any]:
    """Optimise a free 1/8-grid scene flow (bilinearly upsampled) under the forward image + smoothness terms.

    The disparity of frame t is the GT ``disp_occ_0`` where valid and its mean elsewhere; the
    field starts at zero motion. Returns the flow scores before and after, the zero-motion scores,
    the final loss and the mean |sf| in metres.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    b, _, h, w = pairs.l1.shape
    fill = pairs.disp1[pairs.disp1_valid].mean() if pairs.disp1_valid.any() else torch.tensor(1.0)
    disp = torch.where(pairs.disp1_valid, pairs.disp1, fill) / w  # fraction of W
    norm = backproject(disp_to_depth(disp, pairs.K, baseline), pairs.K).norm(dim=1, keepdim=True) + POINT_NORM_EPS
    field = torch.zeros(b, 3, -(-h // DIRECT_GRID), -(-w // DIRECT_GRID), requires_grad=True)
    optimiser = torch.optim.Adam([field], lr=lr)

    def upsample(x: Tensor) -> Tensor:
        return F.interpolate(x, size=(h, w), mode="bilinear", align_corners=True)

    def induced_flow() -> Tensor:
        with torch.no_grad():
            return ops.project_scene_flow(disp, upsample(field), pairs.K, baseline)[1]

    before = flow_scores(induced_flow(), pairs)
    loss = torch.zeros(())
    for _ in range(steps):
        sf = upsample(field)
        warped, valid = ops.warp_by_scene_flow(pairs.l2, disp, sf, pairs.K, baseline)
        rho = photometric_distance(pairs.l1, warped, ssim_weight, photometric)
        image = (rho * valid).sum() / valid.sum().clamp_min(1.0)
        smooth = (edge_aware_smoothness_map(sf, pairs.l1) / norm).mean()
        loss = image + smooth_weight * smooth
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        mean_sf = float(upsample(field).norm(dim=1).mean())
    return {"before": before, "after": flow_scores(induced_flow(), pairs), "zero_motion": _zero_motion(pairs),
            "final_loss": float(loss.detach()), "mean_sf_m": mean_sf, "steps": steps}


def _supervised_loss(model: RAFTMSF, pairs: LabelledPairs, loss_fn: SemiSupFinetuneLoss):
    out = model(pairs.l1, pairs.l2, pairs.K)
    result = loss_fn(pairs.l1.new_zeros(()), out.disp, out.sf, pairs.K, pairs.targets())
    return result.total, result.terms


def overfit(
    pairs: LabelledPairs,
    model_config: RAFTMSFConfig,
    mode: str = "selfsup",
    steps: int = 90,
    lr: float = OVERFIT_LR,
    grad_clip: Optional[float] = 1.0,
    loss_kwargs: Optional[Mapping[str, Any]] = None,
    eval_every: int = 30,
    seed: int = 0,
    callback: Optional[Callable[[Dict[str, Any]], None]] = None,
    batch_size: Optional[int] = None,
    held_out: Optional[LabelledPairs] = None,
) -> List[Dict[str, Any]]:
    """Train a fresh network on ``pairs`` themselves and track the flow scores.

    Args:
        pairs: the training (and scoring) pairs.
        model_config: architecture; its ``iters`` are used in training and scoring.
        mode: ``"selfsup"`` (SelfSupSceneFlowLoss(**loss_kwargs), four passes as in training) or
            ``"supervised"`` (the GT terms of SemiSupFinetuneLoss alone: D1 + D2 and the robust flow term).
        steps: Adam steps on the whole batch.
        lr, grad_clip: Adam learning rate and global gradient-norm clip (None/0: none).
        loss_kwargs: keyword arguments of the loss (e.g. ``{"sf_smooth_weight": 0}``).
        eval_every: score every this many steps (and at step 0 and the last step).
        seed: torch seed of the initialisation.
        callback: called with each record as it is made (e.g. to print it).
        batch_size: pairs per step (step k takes pairs k * batch_size ... cyclically); None: all.
        held_out: other pairs, scored as well (``"held_out"`` in the records) but never trained on.

    Returns:
        Records ``{"step", "Fl-all", "Fl-EPE", "mean_sf_m", "direction_cosine", "seconds", <loss
        terms>}`` on the
        training pairs; the first (step 0) also holds ``"zero_motion"``.
    """
    if mode not in OVERFIT_MODES:
        raise ValueError(f"mode must be one of {OVERFIT_MODES}, got {mode!r}")
    if steps < 1 or eval_every < 1:
        raise ValueError(f"steps and eval_every must be >= 1, got {steps} and {eval_every}")
    n = len(pairs)
    batch_size = n if batch_size is None else int(batch_size)
    if not 1 <= batch_size <= n:
        raise ValueError(f"batch_size must be in [1, {n}] (the number of pairs), got {batch_size}")
    torch.manual_seed(seed)
    model = RAFTMSF.from_config(model_config)
    kwargs = dict(loss_kwargs or {})
    loss_fn = SelfSupSceneFlowLoss(**kwargs) if mode == "selfsup" else SemiSupFinetuneLoss(**kwargs)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    records: List[Dict[str, Any]] = []
    start = time.perf_counter()

    def predict(batch: LabelledPairs):
        with torch.no_grad():
            return model.forward_bidirectional(batch.l1, batch.l2, batch.K)

    def record(step: int, terms: Mapping[str, Tensor]) -> None:
        model.eval()
        out, back = predict(pairs)
        rec: Dict[str, Any] = {"step": step, **flow_scores(out.flow[-1], pairs),
                               "mean_sf_m": float(out.sf[-1].norm(dim=1).mean()),
                               "direction_cosine": direction_cosine(out.sf[-1], back.sf[-1]),
                               "seconds": time.perf_counter() - start}
        if held_out is not None:
            rec["held_out"] = flow_scores(predict(held_out)[0].flow[-1], held_out)
        model.train()
        rec.update({k: float(v) for k, v in terms.items()})
        if step == 0:
            rec["zero_motion"] = _zero_motion(pairs)
            if held_out is not None:
                rec["held_out_zero_motion"] = _zero_motion(held_out)
        records.append(rec)
        if callback is not None:
            callback(rec)

    record(0, {})
    model.train()
    for step in range(1, steps + 1):
        batch = pairs if batch_size == n else pairs.subset([((step - 1) * batch_size + j) % n for j in range(batch_size)])
        if mode == "selfsup":
            images = StereoImages(batch.l1, batch.l2, batch.r1, batch.r2)
            result = loss_fn(images, batch.K, *run_selfsup_passes(model, images, batch.K, batch.K))
            total, terms = result.total, result.terms
        else:
            total, terms = _supervised_loss(model, batch, loss_fn)
        optimiser.zero_grad()
        total.backward()
        if grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        optimiser.step()
        if step % eval_every == 0 or step == steps:
            record(step, terms)
    return records


def config_with(base: RAFTMSFConfig, **fields: Any) -> RAFTMSFConfig:
    """``base`` with some fields replaced (validated)."""
    return RAFTMSFConfig.from_dict({**base.to_dict(), **fields})
