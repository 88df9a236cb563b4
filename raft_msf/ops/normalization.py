"""Instance normalisation with its ReLU and residual add, in place: the feature encoder's inference op.

RAFT's feature encoder normalises every convolution's output per image and channel (instance
norm, no affine parameters) and follows it by a ReLU, and each residual block ends with
ReLU(skip + y). :func:`instance_norm_` does the three in two passes over the map, in place on
the (fresh) convolution output: one pass for the statistics, one for the normalisation, the
activations and the add; torch's ops take five passes and two new maps for the same
(``csrc/ops/instance_norm.cpp``). :class:`~raft_msf.model.fused_encoder.FusedEncoder` (an
:func:`~raft_msf.model.optimize` snapshot's encoder) calls it.

Inference only: the op has no gradient formula, and refuses tensors that require grad while grad
mode is on. Its value is :func:`raft_msf.ops.reference.instance_norm`.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

from . import reference
from ._dispatch import use_reference

__all__ = ["instance_norm_"]

_ops = torch.ops.raft_msf


def _check(x: Tensor, residual: Optional[Tensor], eps: float) -> None:
    """The argument checks of both paths (the kernel repeats them in C++, same wording)."""
    if not isinstance(x, Tensor) or x.dim() != 4:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"x must be a 4-D (B, C, H, W) tensor, got {shape}")
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"x must have dtype float32 or float64, got {x.dtype}")
    if not isinstance(eps, (int, float)) or isinstance(eps, bool) or not math.isfinite(eps) or eps <= 0:
        raise ValueError(f"eps must be a finite number > 0, got {eps!r}")
    if residual is not None:
        if not isinstance(residual, Tensor) or residual.shape != x.shape:
            shape = tuple(residual.shape) if isinstance(residual, Tensor) else type(residual).__name__
            raise ValueError(f"residual must have the shape of x {tuple(x.shape)}, got {shape}")
        if residual.dtype != x.dtype:
            raise ValueError(f"x and residual must have the same dtype, got {x.dtype} and {residual.dtype}")
    if torch.is_grad_enabled() and (x.requires_grad or (residual is not None and residual.requires_grad)):
        raise RuntimeError("instance_norm_ is inference-only (no gradient): call it under torch.no_grad(), "
                           "or use raft_msf.ops.reference.instance_norm")


def instance_norm_(x: Tensor, residual: Optional[Tensor] = None, eps: float = 1e-5, relu: bool = False) -> Tensor:
    """Normalise x per image and channel in place, with an optional ReLU and residual add.

    Args:
        x (Tensor[B, C, H, W]): float32 / float64, overwritten. On the CPU it must be dense
            channels-last (a oneDNN convolution's output is).
        residual (Tensor[B, C, H, W], optional): added after the first activation; x's dtype, any layout.
        eps: added to the variance (> 0).
        relu: apply ReLU after the normalisation and again after the add.

    Returns:
        x, holding act(act(IN(x)) + residual) (act(IN(x)) without a residual), act = ReLU when
        ``relu``, IN = ``F.instance_norm`` without affine parameters: RAFT's
        ``relu(norm(conv(x)))`` and ``relu(skip + relu(norm(conv(y))))``. The same bits on any
        thread count and every ISA copy.

    Example:
        >>> x = torch.arange(8.0).view(1, 2, 2, 2).contiguous(memory_format=torch.channels_last)
        >>> instance_norm_(x, relu=True)[0, 0]
        tensor([[0.0000, 0.0000],
                [0.4472, 1.3416]])
    """
    _check(x, residual, eps)
    if use_reference(x, *(() if residual is None else (residual,))):
        with torch.no_grad():
            return x.copy_(reference.instance_norm(x, residual, eps, relu))
    _ops.instance_norm_(x, residual, float(eps), bool(relu))
    return x


@torch.library.register_fake("raft_msf::instance_norm_")
def _instance_norm_fake(x, residual=None, eps=1e-5, relu=False):
    return None
