"""Which ISA copy of the vectorised CPU kernels runs: baseline, AVX2 (+FMA) or AVX-512.

The compiled library holds one copy of each vectorised kernel per capability
(csrc/ops/cpu/isa/) and starts on the best one this CPU supports. ``RAFT_MSF_ISA`` in the
environment (read at import) forces one; naming a capability the CPU or the build does not
support is an error at import, never a silent fallback. :func:`set_cpu_capability` and the
:func:`cpu_capability_scope` context manager switch at run time (the tests run every
supported copy against the reference this way).
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator, Tuple

import torch

__all__ = ["CAPABILITIES", "cpu_capability", "supported_cpu_capabilities", "set_cpu_capability", "cpu_capability_scope"]

#: Every capability name, weakest first.
CAPABILITIES: Tuple[str, ...] = ("baseline", "avx2", "avx512")

_ENV = "RAFT_MSF_ISA"


def cpu_capability() -> str:
    """The capability the vectorised kernels dispatch on now."""
    return torch.ops.raft_msf._cpu_capability()


def supported_cpu_capabilities() -> Tuple[str, ...]:
    """Capabilities this build holds kernels for and this CPU runs, weakest first."""
    return tuple(torch.ops.raft_msf._cpu_capabilities())


def set_cpu_capability(name: str) -> None:
    """Dispatch the vectorised kernels on ``name`` (one of :data:`CAPABILITIES`, supported here)."""
    if name not in CAPABILITIES:
        raise ValueError(f"unknown CPU capability {name!r}; expected one of {', '.join(CAPABILITIES)}")
    supported = supported_cpu_capabilities()
    if name not in supported:
        raise RuntimeError(
            f"CPU capability {name!r} is not supported by this CPU or build; supported: {', '.join(supported)}"
        )
    torch.ops.raft_msf._set_cpu_capability(name)


@contextlib.contextmanager
def cpu_capability_scope(name: str) -> Iterator[None]:
    """Context manager: run the enclosed kernel calls on capability ``name``, then restore."""
    previous = cpu_capability()
    set_cpu_capability(name)
    try:
        yield
    finally:
        set_cpu_capability(previous)


def _apply_environment() -> None:
    name = os.environ.get(_ENV, "").strip().lower()
    if not name:
        return
    try:
        set_cpu_capability(name)
    except (ValueError, RuntimeError) as exc:
        raise ImportError(f"{_ENV}={name}: {exc}") from exc


_apply_environment()
