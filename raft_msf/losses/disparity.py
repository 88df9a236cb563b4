"""Stereo disparity loss of one left image (Self-Mono-SF ``depth_loss_left_img``, REFERENCE.md 4.2).

    I~_l(u, v) = I_r(u - d_l(u, v) * W, v)                           (bilinear, zero outside)
    photometric = mean over O_disp of rho(I_l, I~_l)
    smoothness  = mean of S_pix(d_l, I_l)                             (beta = 10)

Decision, W versus W - 1: Self-Mono-SF shifts by d * (W - 1) pixels here (it samples at
linspace(0, 1, W) - d in normalised coordinates) while its depth formula and its occlusion
splat use d * W. This package uses d * W everywhere (DESIGN.md: disparity in pixels = d * W),
so the stereo reconstruction, the occlusion mask and the depth Z = f_x b / (d W) describe the
same geometry. The difference is a factor (W - 1) / W, i.e. 0.1 % at W = 832.

Decision, out-of-view matches: left pixels whose match u - d * W leaves the right image (some
bilinear tap outside) are left out of the mean, besides O_disp. Self-Mono-SF keeps them with
zero-padded samples wherever O_disp says visible; O_disp (a bilinear splat of the right view)
does not always agree with the sampling footprint at the borders. The scene-flow loss makes
the same choice (see :mod:`raft_msf.losses.scene_flow`).

The function returns the two terms unweighted; :class:`raft_msf.losses.SelfSupSceneFlowLoss`
applies lambda_d_sm = 0.1 (and the optional per-iteration divisor).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from .. import ops
from ..geometry import pixel_grid
from ._utils import check_map, check_mask, check_same_shape, masked_mean
from .photometric import DEFAULT_SSIM_WEIGHT, photometric_distance
from .smoothness import DEFAULT_SMOOTH_BETA, edge_aware_smoothness

__all__ = ["DisparityLossTerms", "reconstruct_left_from_right", "disparity_loss"]


class DisparityLossTerms(NamedTuple):
    """Unweighted terms of the stereo loss of one left image (0-dim tensors)."""

    photometric: Tensor
    smoothness: Tensor


def reconstruct_left_from_right(img_right: Tensor, disp_left: Tensor) -> Tuple[Tensor, Tensor]:
    """Left image rebuilt from the right image by the left disparity: I_r(u - d_l * W, v).

    Args:
        img_right: (B, C, H, W) right image (or any right-view map).
        disp_left: (B, 1, H, W) left disparity as a fraction of the width W.

    Returns:
        samples (B, C, H, W): bilinear (align_corners=True pixel semantics), zero-padded;
        differentiable in both inputs.
        inside (B, 1, H, W) bool: the match and all its bilinear taps lie in the right image.
    """
    check_map(img_right, "img_right")
    check_map(disp_left, "disp_left", channels=1)
    check_same_shape(img_right, disp_left, "img_right", "disp_left", dims="bhw")
    b, _, h, w = disp_left.shape
    grid = pixel_grid(b, h, w, disp_left)
    coords = torch.cat([grid[:, 0:1] - disp_left * w, grid[:, 1:2]], dim=1)
    samples, inside = ops.bilinear_sample(img_right, coords)
    return samples, inside.bool()


def disparity_loss(
    img_left: Tensor,
    img_right: Tensor,
    disp_left: Tensor,
    occ_left: Optional[Tensor],
    ssim_weight: float = DEFAULT_SSIM_WEIGHT,
    smooth_beta: float = DEFAULT_SMOOTH_BETA,
) -> DisparityLossTerms:
    """Stereo photometric and smoothness terms for one left image.

    Args:
        img_left: (B, 3, H, W) left image in [0, 1].
        img_right: (B, 3, H, W) right image of the same instant.
        disp_left: (B, 1, H, W) predicted left disparity (fraction of W).
        occ_left: (B, 1, H, W) bool, left pixels visible in the right view
            (:func:`raft_msf.losses.occlusion.stereo_occlusion_mask`); ``None`` uses every
            pixel whose match is inside the right image.
        ssim_weight: alpha of rho.
        smooth_beta: edge sensitivity of the smoothness weights.

    Returns:
        DisparityLossTerms(photometric, smoothness), 0-dim tensors.
    """
    check_map(img_left, "img_left", channels=3)
    check_same_shape(img_left, img_right, "img_left", "img_right")
    recon, inside = reconstruct_left_from_right(img_right, disp_left)
    if occ_left is not None:
        check_mask(occ_left, img_left, "occ_left")
        inside = inside & occ_left
    photometric = masked_mean(photometric_distance(img_left, recon, ssim_weight), inside)
    return DisparityLossTerms(photometric, edge_aware_smoothness(disp_left, img_left, smooth_beta))
