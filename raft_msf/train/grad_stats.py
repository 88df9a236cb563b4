"""Gradient norms per parameter group, for the training log (which part of the network learns).

Groups are parameter-name prefixes; each parameter counts towards the longest prefix that
matches it (at a ``.`` boundary), the rest towards ``"other"``. The trainer logs the norms of
the summed, unscaled, not yet clipped gradients of every step as ``grad_norm.<group>``.
"""

from __future__ import annotations

from typing import Dict, Sequence

import torch
from torch import nn

__all__ = ["DEFAULT_GRAD_NORM_GROUPS", "grouped_grad_norms"]

#: The parts of :class:`raft_msf.model.RAFTMSF`: encoders, disparity init, and the update block's
#: motion encoder, GRU, disparity head, scene-flow head and mask head.
DEFAULT_GRAD_NORM_GROUPS = (
    "fnet",
    "cnet",
    "disp_init_head",
    "update_block.encoder",
    "update_block.gru",
    "update_block.disp_head",
    "update_block.sf_head",
    "update_block.mask",
)


def _group_of(name: str, prefixes: Sequence[str]) -> str:
    best = "other"
    for prefix in prefixes:
        if (name == prefix or name.startswith(prefix + ".")) and (best == "other" or len(prefix) > len(best)):
            best = prefix
    return best


def grouped_grad_norms(model: nn.Module, prefixes: Sequence[str] = DEFAULT_GRAD_NORM_GROUPS) -> Dict[str, float]:
    """L2 norm of the current ``.grad`` of each parameter group.

    Args:
        model: module whose parameters carry gradients (``None`` gradients count as zero).
        prefixes: parameter-name prefixes, one group each; unmatched parameters form ``"other"``
            (present only when some parameter falls there).

    Returns:
        {group: norm} with every prefix as a key (0.0 for a group without gradients).
    """
    squares: Dict[str, torch.Tensor] = {}
    for name, param in model.named_parameters():
        group = _group_of(name, prefixes)
        if param.grad is None:
            squares.setdefault(group, torch.zeros((), dtype=torch.float64))
            continue
        value = param.grad.detach().double().pow(2).sum().cpu()
        squares[group] = squares.get(group, torch.zeros((), dtype=torch.float64)) + value
    norms = {prefix: 0.0 for prefix in prefixes}
    norms.update({group: float(total.sqrt()) for group, total in squares.items()})
    return norms
