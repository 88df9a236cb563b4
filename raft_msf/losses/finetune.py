"""Semi-supervised fine-tuning loss (Self-Mono-SF ``Loss_SceneFlow_SemiSupFinetune``, REFERENCE.md 5).

On the flip-post-processed predictions of every iteration i, upsampled (bilinear,
align_corners=True) to the ground-truth size H_gt x W_gt, with the GT intrinsics K (crop
adjusted, not rescaled):

    L_d1 = mean_{valid disp_occ_0} |d1_gt - d^ * W_gt|                              (pixels)
    L_fl = mean_{valid flow_occ} (|F^ - F_gt|_2 + 0.01)^0.4,   F^ = pi(K (Z(d^) K^-1 p~ + s^)) - p
    L_d2 = mean_{valid disp_occ_1} |d2_gt - f_x b / (clamp(Z(d^), 1e-3, 80) + s^_z)|
    disp = sum_i w_i (L_d1 + L_d2),  flow = sum_i w_i L_fl
    total = balance_by_max(unsup, disp, flow)

unsup is the self-supervised total (:class:`raft_msf.losses.SelfSupSceneFlowLoss`) of the same
batch. Means are pooled over the batch's valid pixels, so samples with all-zero (dummy) GT
masks, the KITTI raw part of a mixed batch, take no part; a batch without any valid pixel
gives 0 for that term.

Decision (REFERENCE.md 3.6 item 9): Self-Mono-SF weighs its 5 pyramid levels [4, 2, 1, 1, 1];
the RAFT-MSF copy kept that list and crashes with 10 iterations. Here the iterations are
weighed with the same sequence weights gamma^(N-i-1) as the self-supervised loss.

Note: L_fl is not 0 for a perfect prediction: the robust penalty gives 0.01^0.4 ~= 0.158 at
zero error (its gradient is finite there, unlike a plain norm's).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .. import ops
from ..geometry import KITTI_BASELINE_M, check_intrinsics, disp_after_scene_flow
from ._utils import channel_norm, check_map, check_same_shape, masked_mean
from .selfsup import DEFAULT_GAMMA, LossOutput, balance_by_max, sequence_weights

__all__ = ["ROBUST_FLOW_EPS", "ROBUST_FLOW_EXPONENT", "FinetuneTargets", "robust_flow_penalty", "SemiSupFinetuneLoss"]

#: (|F^ - F_gt| + eps)^q: eps and q of Self-Mono-SF ``_elementwise_robust_epe_char``.
ROBUST_FLOW_EPS = 0.01
ROBUST_FLOW_EXPONENT = 0.4


@dataclass(frozen=True)
class FinetuneTargets:
    """KITTI Scene Flow 2015 ground truth of a batch, all at H_gt x W_gt.

    disp1: (B, 1, H, W) disp_occ_0 in pixels; disp1_valid: (B, 1, H, W) bool.
    disp2: (B, 1, H, W) disp_occ_1 in pixels (frame t+1 disparity of the t pixels); disp2_valid.
    flow: (B, 2, H, W) flow_occ in pixels, x first; flow_valid: (B, 1, H, W) bool.
    """

    disp1: Tensor
    disp1_valid: Tensor
    disp2: Tensor
    disp2_valid: Tensor
    flow: Tensor
    flow_valid: Tensor

    def __post_init__(self) -> None:
        check_map(self.disp1, "disp1", channels=1)
        check_map(self.flow, "flow", channels=2)
        check_same_shape(self.flow, self.disp1, "flow", "disp1", dims="bhw")
        check_same_shape(self.disp2, self.disp1, "disp2", "disp1")
        for name in ("disp1_valid", "disp2_valid", "flow_valid"):
            mask = getattr(self, name)
            check_same_shape(mask, self.disp1, name, "disp1")
            if mask.dtype != torch.bool:
                raise ValueError(f"{name} must be a bool tensor, got {mask.dtype}")


def robust_flow_penalty(flow: Tensor, flow_gt: Tensor) -> Tensor:
    """(|flow - flow_gt|_2 + ROBUST_FLOW_EPS)^ROBUST_FLOW_EXPONENT per pixel.

    Args:
        flow: (B, 2, H, W) predicted optical flow in pixels.
        flow_gt: (B, 2, H, W) ground-truth flow.

    Returns:
        (B, 1, H, W).
    """
    check_map(flow, "flow", channels=2)
    check_same_shape(flow, flow_gt, "flow", "flow_gt")
    return (channel_norm(flow - flow_gt) + ROBUST_FLOW_EPS) ** ROBUST_FLOW_EXPONENT


def _to_size(t: Tensor, height: int, width: int) -> Tensor:
    if t.shape[-2:] == (height, width):
        return t
    return F.interpolate(t, size=(height, width), mode="bilinear", align_corners=True)


class SemiSupFinetuneLoss(nn.Module):
    """Supervised KITTI terms plus the self-supervised total, max-balanced.

    Args:
        gamma: per-iteration decay of the sequence weights gamma^(N-i-1).
        baseline: stereo baseline in metres (depth <-> disparity).
    """

    def __init__(self, gamma: float = DEFAULT_GAMMA, baseline: float = KITTI_BASELINE_M) -> None:
        super().__init__()
        if not gamma > 0:
            raise ValueError(f"gamma must be > 0, got {gamma}")
        if not baseline > 0:
            raise ValueError(f"baseline must be > 0, got {baseline}")
        self.gamma = gamma
        self.baseline = baseline

    def extra_repr(self) -> str:
        return f"gamma={self.gamma}, baseline={self.baseline}"

    def forward(
        self,
        unsup_total: Tensor,
        disp_pp: Sequence[Tensor],
        sf_pp: Sequence[Tensor],
        K: Tensor,
        targets: FinetuneTargets,
    ) -> LossOutput:
        """Fine-tuning loss.

        Args:
            unsup_total: 0-dim self-supervised total of the batch (``SelfSupSceneFlowLoss(...).total``).
            disp_pp: N x (B, 1, h, w) post-processed disparity of frame t per iteration (fraction of w).
            sf_pp: N x (B, 3, h, w) post-processed forward scene flow per iteration (metres).
            K: (B, 3, 3) intrinsics of the ground-truth grid H_gt x W_gt.
            targets: the ground truth at H_gt x W_gt.

        Returns:
            LossOutput(total, terms) with terms ``total``, ``unsup``, ``disp`` (sum of weighted
            L_d1 + L_d2), ``flow``, ``disp1``, ``disp2`` (the weighted sums of L_d1 and L_d2), detached.
        """
        if unsup_total.dim() != 0:
            raise ValueError(f"unsup_total must be a 0-dim tensor, got shape {tuple(unsup_total.shape)}")
        if len(disp_pp) != len(sf_pp) or len(disp_pp) == 0:
            raise ValueError(f"disp_pp and sf_pp need the same number (>= 1) of iterations, got {len(disp_pp)} and {len(sf_pp)}")
        check_intrinsics(K)
        b, _, height, width = targets.disp1.shape
        sums = {name: unsup_total.new_zeros(()) for name in ("disp1", "disp2", "flow")}
        for i, weight in enumerate(sequence_weights(len(disp_pp), self.gamma)):
            check_map(disp_pp[i], f"disp_pp[{i}]", channels=1)
            check_map(sf_pp[i], f"sf_pp[{i}]", channels=3)
            check_same_shape(disp_pp[i], sf_pp[i], f"disp_pp[{i}]", f"sf_pp[{i}]", dims="bhw")
            if disp_pp[i].shape[0] != b:
                raise ValueError(f"disp_pp[{i}] has batch size {disp_pp[i].shape[0]}, the targets {b}")
            disp = _to_size(disp_pp[i], height, width)
            sf = _to_size(sf_pp[i], height, width)
            K_i = K.to(disp.dtype)
            loss_d1 = masked_mean((targets.disp1 - disp * width).abs(), targets.disp1_valid)
            _, flow = ops.project_scene_flow(disp, sf, K_i, self.baseline)
            loss_fl = masked_mean(robust_flow_penalty(flow, targets.flow), targets.flow_valid)
            disp2_px, _ = disp_after_scene_flow(disp, sf, K_i, self.baseline)
            loss_d2 = masked_mean((targets.disp2 - disp2_px).abs(), targets.disp2_valid)
            sums["disp1"] = sums["disp1"] + weight * loss_d1
            sums["disp2"] = sums["disp2"] + weight * loss_d2
            sums["flow"] = sums["flow"] + weight * loss_fl
        disp_loss = sums["disp1"] + sums["disp2"]
        total = balance_by_max(unsup_total, disp_loss, sums["flow"])
        terms = {
            "total": total.detach(),
            "unsup": unsup_total.detach(),
            "disp": disp_loss.detach(),
            "flow": sums["flow"].detach(),
            "disp1": sums["disp1"].detach(),
            "disp2": sums["disp2"].detach(),
        }
        return LossOutput(total, terms)
