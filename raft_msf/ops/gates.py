"""The SepConvGRU's elementwise steps as two in-place ops: the snapshot's GRU (inference only).

Between its convolutions a GRU pass computes z, r = sigmoid(.), r * h, tanh(q) and
(1 - z) h + z tanh(q): seven torch ops and their passes over the 1/8-resolution maps.
:func:`gru_gates_` and :func:`gru_update_` do them in one pass each, in place on the fresh
convolution outputs (``csrc/ops/gru_gates.cpp``); the GRU of an
:func:`~raft_msf.model.optimize` snapshot calls them. Their values are
:func:`raft_msf.ops.reference.gru_gates` and :func:`raft_msf.ops.reference.gru_update`.

Inference only: no gradient formula; a tensor that requires grad (grad mode on) is an error.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import reference
from ._dispatch import use_reference

__all__ = ["gru_gates_", "gru_update_"]

_ops = torch.ops.raft_msf


def _check_maps(**maps: Tensor) -> None:
    for name, t in maps.items():
        if not isinstance(t, Tensor) or t.dim() != 4:
            shape = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"{name} must be a 4-D (B, C, H, W) tensor, got {shape}")
        if t.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name} must have dtype float32 or float64, got {t.dtype}")
    if torch.is_grad_enabled() and any(t.requires_grad for t in maps.values()):
        raise RuntimeError("the GRU gate ops are inference-only (no gradient): call them under torch.no_grad()")


def gru_gates_(zr: Tensor, x: Tensor, hidden: int) -> Tensor:
    """zr = sigmoid(zr) and x[:, :hidden] *= r (r = zr[:, hidden:]), in place.

    Args:
        zr (Tensor[B, 2 * hidden, H, W]): z and r pre-activations (z first); on the CPU dense channels-last.
        x (Tensor[B, C, H, W]): the GRU's [h, motion] input, C >= hidden, zr's dtype; on the CPU dense
            channels-last.
        hidden: the hidden state's channels.

    Returns:
        zr, holding sigmoid(zr); x's first ``hidden`` channels hold r * h.
    """
    _check_maps(zr=zr, x=x)
    if not isinstance(hidden, int) or isinstance(hidden, bool) or hidden < 1 or zr.shape[1] != 2 * hidden:
        raise ValueError(f"zr must have 2 * hidden channels (hidden >= 1), got hidden={hidden!r} and shape {tuple(zr.shape)}")
    if use_reference(zr, x):
        with torch.no_grad():
            gates, gated = reference.gru_gates(zr, x, hidden)
            zr.copy_(gates)
            x.copy_(gated)
        return zr
    _ops.gru_gates_(zr, x, hidden)
    return zr


def gru_update_(q: Tensor, h: Tensor, z: Tensor) -> Tensor:
    """q = h + z * (tanh(q) - h), the GRU's new state (1 - z) h + z tanh(q), in place.

    Args:
        q (Tensor[B, hidden, H, W]): the candidate's pre-activation; on the CPU dense channels-last.
        h, z (Tensor[B, hidden, H, W]): the state and the update gate, q's dtype; on the CPU with each
            pixel's channels contiguous (channels-last, or a channel slice of a channels-last map).

    Returns:
        q, holding the new state.
    """
    _check_maps(q=q, h=h, z=z)
    if h.shape != q.shape or z.shape != q.shape:
        raise ValueError(f"q, h and z must have the same shape, got {tuple(q.shape)}, {tuple(h.shape)} and {tuple(z.shape)}")
    if use_reference(q, h, z):
        with torch.no_grad():
            return q.copy_(reference.gru_update(q, h, z))
    _ops.gru_update_(q, h, z)
    return q


@torch.library.register_fake("raft_msf::gru_gates_")
def _gru_gates_fake(zr, x, hidden):
    return None


@torch.library.register_fake("raft_msf::gru_update_")
def _gru_update_fake(q, h, z):
    return None
