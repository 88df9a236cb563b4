"""Shared fixtures: dtypes, devices (CPU; CUDA only when present), seeded RNG, thread count, forced ISA copy, repo root on sys.path."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # makes `tests._testing` importable

import raft_msf  # noqa: E402,F401  (loads the compiled ops once for every test)
from raft_msf.ops import cpu_capability_scope, supported_cpu_capabilities  # noqa: E402
from raft_msf.ops._isa import CAPABILITIES  # noqa: E402

DTYPES = [torch.float32, torch.float64]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DTYPES, ids=lambda d: str(d).replace("torch.", ""))
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture
def num_threads():
    """Restores torch's thread count after a test that changes it."""
    before = torch.get_num_threads()
    yield before
    torch.set_num_threads(before)


@pytest.fixture(params=CAPABILITIES)
def isa(request):
    """Each ISA copy of the vectorised kernels in turn (raft_msf.ops.cpu_capability_scope); the
    ones this CPU or build cannot run are skipped, so an AVX-512 host runs all three."""
    if request.param not in supported_cpu_capabilities():
        pytest.skip(f"this CPU or build does not support {request.param}")
    with cpu_capability_scope(request.param):
        yield request.param
