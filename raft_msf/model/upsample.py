"""Convex upsampling (RAFT §2.3) of resolution-invariant quantities.

RAFT upsamples ``8 * flow`` because flow is in pixels; RAFT-MSF upsamples the disparity
fraction sigma(logit) * 0.3 and the metric scene flow, which do not change with resolution,
so there is no factor here. One mask serves every upsampled map.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["convex_upsample"]


def convex_upsample(x: Tensor, mask: Tensor, factor: int = 8) -> Tensor:
    """Upsample ``x`` by ``factor`` with learned convex combinations of 3x3 neighbourhoods.

    Args:
        x: (B, C, h, w) low-resolution map.
        mask: (B, 9 * factor**2, h, w) logits; channel k * factor**2 + i * factor + j weighs
            neighbour k (row-major 3x3, zero padded at the border) for sub-pixel (i, j).
            Softmax over the 9 neighbours is taken here.
        factor: upsampling factor.

    Returns:
        (B, C, factor * h, factor * w); output pixel (factor * y + i, factor * x + j) is
        sum_k softmax(mask[:, k, i, j, y, x]) * x[:, :, y + ky - 1, x + kx - 1]. The padding is
        zeros, as in RAFT and the RAFT-MSF release.
    """
    b, c, h, w = x.shape
    expected = 9 * factor * factor
    if mask.shape != (b, expected, h, w):
        raise ValueError(f"mask must have shape {(b, expected, h, w)} for x of shape {tuple(x.shape)}, got {tuple(mask.shape)}")
    weights = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    patches = F.unfold(x, kernel_size=3, padding=1).view(b, c, 9, 1, 1, h, w)
    up = (weights * patches).sum(dim=2)  # (B, C, f, f, h, w)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)
