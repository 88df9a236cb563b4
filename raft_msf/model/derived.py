"""A module derived from another one (a converted or folded copy), kept in step with the original.

The copy is built on first use and rebuilt whenever a parameter or buffer of the original
changes (by storage or version counter) or its training flag flips, so an optimiser step, a
``load_state_dict`` or ``.train()`` between two calls never leaves a stale copy.
"""

from __future__ import annotations

import itertools
from typing import Callable, Optional, Tuple

import torch
from torch import nn

__all__ = ["DerivedCopy"]


class DerivedCopy:
    """``build(module)`` cached until ``module`` changes.

    Args:
        module: the original; it is never modified.
        build: makes the derived module from the original (it must not modify the original,
            e.g. work on a ``copy.deepcopy``); called without autograd, outside inference mode.
    """

    def __init__(self, module: nn.Module, build: Callable[[nn.Module], nn.Module]):
        self.module = module
        self._build = build
        self._key: Optional[Tuple] = None
        self._copy: Optional[nn.Module] = None

    def _state_key(self) -> Tuple:
        tensors = itertools.chain(self.module.parameters(), self.module.buffers())
        # Inference tensors (made under inference_mode) have no version counter: storage only.
        return tuple((t.data_ptr(), None if t.is_inference() else t._version) for t in tensors) + (
            self.module.training,)

    def __getstate__(self):
        # a copy or pickle of the owner carries no cached copy: it is built again on first use
        return {**self.__dict__, "_key": None, "_copy": None}

    def get(self) -> nn.Module:
        """The derived module, rebuilt if the original changed since the last call."""
        key = self._state_key()
        if self._copy is None or key != self._key:
            with torch.inference_mode(False), torch.no_grad():  # plain tensors: usable outside inference_mode too
                self._copy = self._build(self.module)
            self._key = key
        return self._copy
