"""bfloat16 inference stages for CPUs with native bf16 matrix units (AMX-BF16 or AVX512-BF16).

:func:`raft_msf.model.optimize` with bfloat16 (its default for a ``mixed_precision`` model on
such a CPU) runs the snapshot's encoders, disparity-init head and update block as
:class:`Bf16Stage` copies: bfloat16 channels-last (oneDNN's AMX / AVX512-BF16 convolutions),
inputs converted on entry and outputs returned as contiguous float32, so correlation, geometry
and upsampling stay float32 as with autocast. The accuracy of this path against float32 is
measured in benchmarks/README.md.
"""

from __future__ import annotations

import copy
import functools
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["cpu_has_native_bf16", "Bf16Stage"]

#: /proc/cpuinfo flags of native bf16 matrix arithmetic.
NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.lru_cache(maxsize=None)
def cpu_has_native_bf16() -> bool:
    """True when the CPU advertises AMX-BF16 or AVX512-BF16 (Linux /proc/cpuinfo; False elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return any(flag in flags for flag in NATIVE_BF16_FLAGS)
    except OSError:
        pass
    return False


def _map_tuples(fn, value: Any) -> Any:
    """fn on a value, or on the leaves of (named) tuples, keeping their types."""
    if isinstance(value, tuple):
        items = [_map_tuples(fn, v) for v in value]
        return type(value)(*items) if hasattr(value, "_fields") else tuple(items)
    return fn(value)


def _leaf_to_bf16(value: Any) -> Any:
    if isinstance(value, Tensor) and value.is_floating_point():
        if value.dim() == 4:
            return value.to(torch.bfloat16, memory_format=torch.channels_last)
        return value.to(torch.bfloat16)
    return value


def _leaf_to_float(value: Any) -> Any:
    if isinstance(value, Tensor) and value.is_floating_point():
        return value.to(torch.float32).contiguous()
    return value


def _to_bf16(value: Any) -> Any:
    return _map_tuples(_leaf_to_bf16, value)


def _to_float(value: Any) -> Any:
    return _map_tuples(_leaf_to_float, value)


class Bf16Stage(nn.Module):
    """A bfloat16 channels-last copy of ``module`` called on float32 inputs; float32 contiguous outputs.

    The copy is made once, at construction (the original is not touched and not followed).

    Args:
        module: the stage to convert (an encoder, the disparity-init head, the update block).
    """

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = copy.deepcopy(module).to(torch.bfloat16, memory_format=torch.channels_last)

    def forward(self, *args: Any) -> Any:
        return self.call("forward", *args)

    def call(self, method: str, *args: Any, float_outputs: bool = True) -> Any:
        """``method`` of the bf16 copy on bf16 copies of args (tensors, also inside tuples); float32
        results, or with ``float_outputs=False`` the copy's own bf16 channels-last results (constants
        that later calls take as they are, without a conversion per call)."""
        out = getattr(self.module, method)(*(_to_bf16(a) for a in args))
        return _to_float(out) if float_outputs else out
