"""scikit-build-core metadata provider: the runtime requirements, with torch pinned to the build's torch.

The C++ kernels are compiled against one torch (ABI and the loader's version guard), so the wheel
must require exactly that torch: ``torch==<torch.__version__ of the build environment>``. With
build isolation that is the build requirement (pyproject.toml); with ``--no-build-isolation`` it is
whatever torch (>= 2.4) is installed, which then already satisfies the pin.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping

__all__ = ["dynamic_metadata"]

_MIN_TORCH = (2, 4)


def dynamic_metadata(field: str, settings: Mapping[str, Any]) -> List[str]:
    if field != "dependencies":
        raise RuntimeError(f"torch_pin provides 'dependencies' only, not {field!r}")
    unknown = set(settings) - {"requires"}
    if unknown:
        raise RuntimeError(f"torch_pin accepts only the 'requires' setting, got {sorted(unknown)}")
    import torch

    version = torch.__version__
    release = tuple(int(x) for x in version.split("+")[0].split(".")[:2])
    if release < _MIN_TORCH:
        raise RuntimeError(f"raft_msf needs torch >= {'.'.join(map(str, _MIN_TORCH))} to build, found {version}")
    return [*settings.get("requires", []), f"torch=={version}"]


def get_requires_for_dynamic_metadata(settings: Dict[str, Any]) -> List[str]:
    return []
