"""Convex upsampling (RAFT §2.3) as one op: a C++ CPU kernel with autograd, the reference elsewhere.

:func:`convex_upsample` has the semantics of :func:`raft_msf.ops.reference.convex_upsample`.
The reference takes a softmax over the 9 neighbours (a (B, 9, f*f, h*w) tensor), gathers the
3x3 patches (unfold) and mixes them in 9 multiply-add passes, then permutes the result into
the (f*h, f*w) layout. The CPU kernel does all of it per low-resolution pixel in registers
and writes the output once (``csrc/ops/convex_upsample.cpp``).

The gradient is a second kernel (``_convex_upsample_backward``: the softmax recomputed per
pixel and, in float32, the logit and neighbour gradients vectorised over the sub-pixels; the x
gradient gathered per pixel of x), first order only like every kernel's, and has the same bits
on any thread count. The model calls the op in eval mode and the reference in training, whose
backward (:class:`~raft_msf.ops.reference._NeighbourMix`, torch ops) keeps the float bits the
reported training runs had (the op in training measured no faster per step:
benchmarks/README.md).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from . import reference
from ._autograd import register_first_order_only
from ._dispatch import use_reference

__all__ = ["UpsamplePadding", "UPSAMPLE_PADDINGS", "convex_upsample"]

UpsamplePadding = Literal["replicate", "zeros"]
UPSAMPLE_PADDINGS = ("replicate", "zeros")
NEIGHBOURS = 9  # the 3x3 neighbourhood

_ops = torch.ops.raft_msf


def _check(x: Tensor, mask: Tensor, factor: int, padding: str) -> None:
    """The argument checks of both paths (the kernel repeats the tensor ones in C++, same wording)."""
    if x.dim() != 4:
        raise ValueError(f"x must be a 4-D (B, C, h, w) tensor, got {x.dim()}-D with shape {tuple(x.shape)}")
    if not isinstance(factor, int) or isinstance(factor, bool) or factor < 1:
        raise ValueError(f"factor must be an integer >= 1, got {factor!r}")
    b, _, h, w = x.shape
    expected = (b, NEIGHBOURS * factor * factor, h, w)
    if tuple(mask.shape) != expected:
        raise ValueError(f"mask must have shape {expected} for x of shape {tuple(x.shape)}, got {tuple(mask.shape)}")
    if padding not in UPSAMPLE_PADDINGS:
        raise ValueError(f"padding must be one of {UPSAMPLE_PADDINGS}, got {padding!r}")
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"x must have dtype float32 or float64, got {x.dtype}")
    if mask.dtype != x.dtype:
        raise ValueError(f"x and mask must have the same dtype, got {x.dtype} and {mask.dtype}")


def convex_upsample(x: Tensor, mask: Tensor, factor: int = 8, padding: UpsamplePadding = "zeros") -> Tensor:
    """Upsample ``x`` by ``factor`` with learned convex combinations of 3x3 neighbourhoods.

    Args:
        x (Tensor[B, C, h, w]): low-resolution map (float32 / float64).
        mask (Tensor[B, 9 * factor**2, h, w]): logits, x's dtype; channel k * factor**2 + i * factor + j
            weighs neighbour k (row-major 3x3) for sub-pixel (i, j). The softmax over the 9 neighbours
            is taken here. Any layout; the kernel reads a channels-last mask (what a convolution in
            channels-last gives) without a copy.
        factor: upsampling factor (>= 1).
        padding: value of the neighbours outside the map: ``"zeros"`` (RAFT and the RAFT-MSF
            release) or ``"replicate"`` (the nearest border value).

    Returns:
        Tensor[B, C, factor * h, factor * w], contiguous: output pixel (factor * y + i, factor * x + j)
        is sum_k softmax(mask[:, k, i, j, y, x]) * x[:, :, y + ky - 1, x + kx - 1].

    Differentiable in x and mask (first order). A NaN logit gives NaN at its sub-pixel.

    Example:
        >>> x = torch.arange(6.0).view(1, 1, 2, 3)
        >>> convex_upsample(x, torch.zeros(1, 9 * 4, 2, 3), factor=2, padding="replicate").shape
        torch.Size([1, 1, 4, 6])
    """
    _check(x, mask, factor, padding)
    if use_reference(x, mask):
        return reference.convex_upsample(x, mask, factor, padding)
    return _ops.convex_upsample(x, mask, factor, padding == "replicate")


@torch.library.register_fake("raft_msf::convex_upsample")
def _convex_upsample_fake(x, mask, factor=8, replicate=False):
    torch._check(x.dim() == 4 and mask.dim() == 4, lambda: "x and mask must be 4-D")
    b, c, h, w = x.shape
    return x.new_empty(b, c, factor * h, factor * w)


@torch.library.register_fake("raft_msf::_convex_upsample_backward")
def _convex_upsample_backward_fake(grad, x, mask, factor, replicate):
    return x.new_empty(x.shape), mask.new_empty(mask.shape)


def _setup_context(ctx, inputs, output):
    x, mask, factor, replicate = inputs
    ctx.factor, ctx.replicate = factor, replicate
    ctx.save_for_backward(x, mask)


def _backward(ctx, grad):
    x, mask = ctx.saved_tensors
    grad_x, grad_mask = _ops._convex_upsample_backward(grad, x, mask, ctx.factor, ctx.replicate)
    return (grad_x if ctx.needs_input_grad[0] else None, grad_mask if ctx.needs_input_grad[1] else None, None, None)


torch.library.register_autograd("raft_msf::convex_upsample", _backward, setup_context=_setup_context)
register_first_order_only("_convex_upsample_backward", "convex_upsample")
