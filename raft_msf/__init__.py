"""raft_msf: self-supervised monocular scene flow (RAFT-MSF) with fast CPU ops.

Importing the package loads the compiled kernels (``raft_msf._C``), which register the
``torch.ops.raft_msf`` operators, then the Python side of the ops (fake kernels and
autograd). A missing or mismatched build raises an ImportError that says how to rebuild.
"""

import importlib.util
from pathlib import Path

import torch

__version__ = "0.1.0"

_REBUILD_HINT = "pip install --no-build-isolation -e . (after pip install torch==<your torch> scikit-build-core cmake ninja)"


def _load_compiled_ops() -> None:
    spec = importlib.util.find_spec("raft_msf._C")
    if spec is None or spec.origin is None:
        raise ImportError(f"raft_msf._C (the compiled CPU kernels) was not found: build it with {_REBUILD_HINT}")
    built_with = Path(spec.origin).with_name("_C_torch_version.txt")
    if built_with.is_file():
        built_version = built_with.read_text().strip()
        if built_version != torch.__version__:
            raise ImportError(
                f"raft_msf was built against torch {built_version}, but this is torch {torch.__version__}: "
                f"rebuild with {_REBUILD_HINT}"
            )
    from . import _C  # noqa: F401  (the import runs the TORCH_LIBRARY registrations)


_load_compiled_ops()

from . import ops  # noqa: E402  (register_fake / register_autograd need the library loaded)

__all__ = ["ops", "__version__"]
