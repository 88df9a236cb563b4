"""Convex upsampling (RAFT §2.3) of resolution-invariant quantities, and its bilinear start.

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

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["UpsamplePadding", "UPSAMPLE_PADDINGS", "BILINEAR_MIN_WEIGHT", "convex_upsample", "bilinear_mask_logits"]

UpsamplePadding = Literal["replicate", "zeros"]
UPSAMPLE_PADDINGS = ("replicate", "zeros")
#: Weight floor of :func:`bilinear_mask_logits` for neighbours that bilinear interpolation does
#: not use (their logit is log of this, so the mask starts within 1e-3 of bilinear and can still
#: learn to use them).
BILINEAR_MIN_WEIGHT = 1e-4


def convex_upsample(x: Tensor, mask: Tensor, factor: int = 8, padding: UpsamplePadding = "zeros") -> Tensor:
    """Upsample ``x`` by ``factor`` with learned convex combinations of 3x3 neighbourhoods.

    Args:
        x: (B, C, h, w) low-resolution map.
        mask: (B, 9 * factor**2, h, w) logits; channel k * factor**2 + i * factor + j weighs
            neighbour k (row-major 3x3) for sub-pixel (i, j). Softmax over the 9 neighbours is
            taken here.
        factor: upsampling factor.
        padding: value of the neighbours outside the map: ``"zeros"`` (RAFT and the RAFT-MSF
            release) or ``"replicate"`` (the nearest border value, so a constant map stays
            constant up to the border).

    Returns:
        (B, C, factor * h, factor * w); output pixel (factor * y + i, factor * x + j) is
        sum_k softmax(mask[:, k, i, j, y, x]) * x[:, :, y + ky - 1, x + kx - 1].
    """
    b, c, h, w = x.shape
    expected = 9 * factor * factor
    if mask.shape != (b, expected, h, w):
        raise ValueError(f"mask must have shape {(b, expected, h, w)} for x of shape {tuple(x.shape)}, got {tuple(mask.shape)}")
    if padding not in UPSAMPLE_PADDINGS:
        raise ValueError(f"padding must be one of {UPSAMPLE_PADDINGS}, got {padding!r}")
    ff, hw = factor * factor, h * w
    weights = torch.softmax(mask.view(b, 9, ff, hw), dim=1)
    if padding == "replicate":
        patches = F.unfold(F.pad(x, (1, 1, 1, 1), mode="replicate"), kernel_size=3)
    else:
        patches = F.unfold(x, kernel_size=3, padding=1)
    patches = patches.view(b, c, 9, hw)
    up = _NeighbourMix.apply(weights, patches)  # (B, C, f*f, h*w)
    return up.view(b, c, factor, factor, h, w).permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)


def _mix(weights: Tensor, patches: Tensor) -> Tensor:
    """sum_k weights[:, k] * patches[:, :, k]: (B, 9, S, P) x (B, C, 9, P) -> (B, C, S, P), 9 multiply-adds."""
    up = weights[:, None, 0] * patches[:, :, 0, None]
    for k in range(1, weights.shape[1]):
        up.addcmul_(weights[:, None, k], patches[:, :, k, None])
    return up


class _NeighbourMix(torch.autograd.Function):
    """:func:`_mix` with its adjoint written out the same way (one product and sum per neighbour).

    RAFT's broadcast product of (B, 1, 9, f, f, h, w) and (B, C, 9, 1, 1, h, w) summed over dim 2,
    and an einsum (a batched matmul of tiny matrices), give the same values but are slower
    forward and backward (benchmarks/model_ops.py).
    """

    @staticmethod
    def forward(ctx, weights: Tensor, patches: Tensor) -> Tensor:
        ctx.save_for_backward(weights, patches)
        return _mix(weights, patches)

    @staticmethod
    def backward(ctx, grad: Tensor):
        weights, patches = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: the same sums as differentiable contractions
            return (torch.einsum("bcsp,bckp->bksp", grad, patches) if ctx.needs_input_grad[0] else None,
                    torch.einsum("bcsp,bksp->bckp", grad, weights) if ctx.needs_input_grad[1] else None)
        grad = grad.contiguous()
        neighbours, channels = weights.shape[1], patches.shape[1]
        grad_weights = grad_patches = None
        # In-place updates of the (strided) neighbour slices; no out= into them, which torch.compile
        # cannot trace.
        if ctx.needs_input_grad[0]:  # d/dw[:, k] = sum_c grad[:, c] * patches[:, c, k]: multiply-adds over c
            grad_weights = torch.zeros_like(weights)
            for k in range(neighbours):
                for c in range(channels):
                    grad_weights[:, k].addcmul_(grad[:, c], patches[:, c, k, None])
        if ctx.needs_input_grad[1]:  # d/dpatches[:, :, k] = sum_s grad[:, :, s] * w[:, k, s]
            grad_patches = torch.empty_like(patches)
            for i in range(grad.shape[0]):  # per sample: the (C, S, P) product stays smaller
                for k in range(neighbours):
                    grad_patches[i, :, k].copy_((grad[i] * weights[i, None, k]).sum(dim=1))
        return grad_weights, grad_patches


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
