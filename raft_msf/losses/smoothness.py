"""Edge-aware second-order smoothness (Self-Mono-SF ``_smoothness_motion_2nd``, REFERENCE.md 4.2/4.3).

    S_pix(f, I) = |d2x f| * exp(-beta * mean_c |dx I|) + |d2y f| * exp(-beta * mean_c |dy I|)

d2 is the central second difference f[x-1] + f[x+1] - 2 f[x] and d the forward difference
I[x] - I[x+1], both with replicate padding (so the last column/row has zero image gradient
and the border second differences are one-sided). beta = 10 in both the disparity and the
scene-flow loss. A field that is linear in x and y has zero second differences inside the
map; at the first and last column (row) replicate padding makes the second difference equal
to the slope, as in Self-Mono-SF.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ._utils import check_map, check_same_shape

__all__ = ["DEFAULT_SMOOTH_BETA", "edge_aware_smoothness_map", "edge_aware_smoothness"]

#: Edge sensitivity beta of the smoothness weights (Self-Mono-SF: beta=10.0 for disparity and scene flow).
DEFAULT_SMOOTH_BETA = 10.0


def _forward_diff_x(t: Tensor) -> Tensor:
    padded = F.pad(t, (0, 1, 0, 0), mode="replicate")
    return padded[..., :-1] - padded[..., 1:]


def _forward_diff_y(t: Tensor) -> Tensor:
    padded = F.pad(t, (0, 0, 0, 1), mode="replicate")
    return padded[..., :-1, :] - padded[..., 1:, :]


def _second_diff_x(t: Tensor) -> Tensor:
    padded = F.pad(t, (1, 1, 0, 0), mode="replicate")
    return padded[..., :-2] + padded[..., 2:] - 2 * t


def _second_diff_y(t: Tensor) -> Tensor:
    padded = F.pad(t, (0, 0, 1, 1), mode="replicate")
    return padded[..., :-2, :] + padded[..., 2:, :] - 2 * t


def edge_aware_smoothness_map(field: Tensor, image: Tensor, beta: float = DEFAULT_SMOOTH_BETA) -> Tensor:
    """Per-pixel, per-channel edge-aware second-order smoothness S_pix(field, image).

    Args:
        field: (B, C, H, W) map to regularise (disparity C = 1, scene flow C = 3).
        image: (B, 3, H, W) guide image in [0, 1] (any channel count works; its gradient is
            averaged over channels).
        beta: edge sensitivity (>= 0); larger beta relaxes the penalty more at image edges.

    Returns:
        (B, C, H, W), >= 0.
    """
    check_map(field, "field")
    check_map(image, "image")
    check_same_shape(field, image, "field", "image", dims="bhw")
    if beta < 0:
        raise ValueError(f"beta must be >= 0, got {beta}")
    weight_x = torch.exp(-beta * _forward_diff_x(image).abs().mean(dim=1, keepdim=True))
    weight_y = torch.exp(-beta * _forward_diff_y(image).abs().mean(dim=1, keepdim=True))
    return (_second_diff_x(field) * weight_x).abs() + (_second_diff_y(field) * weight_y).abs()


def edge_aware_smoothness(field: Tensor, image: Tensor, beta: float = DEFAULT_SMOOTH_BETA) -> Tensor:
    """Scalar smoothness: mean of :func:`edge_aware_smoothness_map` over B, C, H, W.

    Args:
        field: (B, C, H, W) map to regularise.
        image: (B, 3, H, W) guide image.
        beta: edge sensitivity.

    Returns:
        0-dim tensor.
    """
    return edge_aware_smoothness_map(field, image, beta).mean()
