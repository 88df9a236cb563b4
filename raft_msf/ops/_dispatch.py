"""Which implementation an op call takes: the C++ CPU kernels or the pure-torch reference.

CPU tensors take the kernels; tensors on any other device take the reference. The reference
path is forced everywhere by ``RAFT_MSF_REFERENCE=1`` in the environment (read at import) or
by :func:`set_reference_mode` / the :func:`reference_mode` context manager, for A/B runs.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

from torch import Tensor

__all__ = ["set_reference_mode", "reference_mode", "use_reference"]

_force_reference = os.environ.get("RAFT_MSF_REFERENCE", "0").strip().lower() in ("1", "true", "yes", "on")


def set_reference_mode(enabled: bool) -> None:
    """Force (True) or stop forcing (False) the pure-torch reference path for every op."""
    global _force_reference
    _force_reference = bool(enabled)


@contextlib.contextmanager
def reference_mode(enabled: bool = True) -> Iterator[None]:
    """Context manager: run the enclosed op calls on the reference path (or, with False, the kernels)."""
    global _force_reference
    previous = _force_reference
    _force_reference = bool(enabled)
    try:
        yield
    finally:
        _force_reference = previous


def use_reference(*tensors: Tensor) -> bool:
    """True when the call must take the reference path: forced, or some tensor is not on the CPU."""
    return _force_reference or any(t.device.type != "cpu" for t in tensors)
