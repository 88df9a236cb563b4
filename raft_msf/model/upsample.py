"""Convex upsampling (RAFT §2.3) of resolution-invariant quantities, and its bilinear start.

The op itself is :func:`raft_msf.ops.convex_upsample` (re-exported here).

RAFT upsamples ``8 * flow`` because flow is in pixels; RAFT-MSF upsamples the disparity
fraction sigma(logit) * 0.3 and the metric scene flow, which do not change with resolution,
so there is no factor here. One mask serves every upsampled map.

Padding and initialisation decide what the smoothness losses see. With RAFT's zero padding a
constant field (e.g. the scene flow -T of a static scene under pure ego-translation) comes out
with a ramp towards zero along the image border, and with a randomly initialised mask head an
affine field comes out blocky (one random convex combination per 8x8 sub-pixel); the
second-order smoothness of such an output grows with |field|, so the cheapest way to lower it
is to shrink the field. Replicate padding keeps constants constant, and
:func:`bilinear_mask_logits` gives a mask whose softmax reproduces bilinear interpolation, so
a smooth field stays smooth until the mask learns otherwise.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..ops.upsampling import UPSAMPLE_PADDINGS, UpsamplePadding, convex_upsample

__all__ = ["UpsamplePadding", "UPSAMPLE_PADDINGS", "BILINEAR_MIN_WEIGHT", "convex_upsample", "bilinear_mask_logits"]

#: Weight floor of :func:`bilinear_mask_logits` for neighbours that bilinear interpolation does
#: not use (their logit is log of this, so the mask starts within 1e-3 of bilinear and can still
#: learn to use them).
BILINEAR_MIN_WEIGHT = 1e-4


def bilinear_mask_logits(factor: int = 8, min_weight: float = BILINEAR_MIN_WEIGHT) -> Tensor:
    """Mask logits (9 * factor**2,) for which :func:`convex_upsample` is bilinear interpolation.

    Output sub-pixel (i, j) of cell (y, x) lies at (y + i / factor, x + j / factor) in low-resolution
    pixels: the 1/8 grid's pixel x sits on full-resolution pixel factor * x, the convention of
    the model's intrinsics (K scaled by 1/factor) and of its stride-2 encoders. Its bilinear
    weights fall on the neighbours at offsets 0 and +1; the other neighbours get ``min_weight``
    before the softmax normalises.

    Args:
        factor: upsampling factor.
        min_weight: weight floor (> 0) of the unused neighbours.

    Returns:
        (9 * factor**2,) float32 logits in the channel order of :func:`convex_upsample`'s mask.
    """
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    if not 0 < min_weight < 1:
        raise ValueError(f"min_weight must be in (0, 1), got {min_weight}")
    frac = torch.arange(factor, dtype=torch.float64) / factor
    # 1-D weights (offset -1, 0, +1) per sub-pixel: (factor, 3)
    w1 = torch.stack([torch.zeros_like(frac), 1 - frac, frac], dim=1)
    w2 = w1[:, None, :, None] * w1[None, :, None, :]  # (i, j, ky, kx)
    w2 = w2.permute(2, 3, 0, 1).reshape(9, factor, factor)  # k = ky * 3 + kx
    return torch.log(w2.clamp_min(min_weight)).reshape(-1).to(torch.float32)
