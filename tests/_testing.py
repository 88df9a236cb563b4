"""Shared test machinery: tolerances per dtype, a float64 gradcheck wrapper, small builders.

Import from any test module (``from tests._testing import assert_close, gradcheck64``; the
``tests`` folder is importable because tests/conftest.py puts the repo root on sys.path).
"""

from __future__ import annotations

from typing import Callable, Dict, Sequence

import torch

__all__ = ["TOLERANCES", "tolerance", "assert_close", "gradcheck64", "pixel_grid"]

# (rtol, atol) per dtype for comparing a kernel with its pure-torch reference. float32 sums of
# a few hundred products differ by reassociation; the values are O(1) in every test.
TOLERANCES: Dict[torch.dtype, Dict[str, float]] = {
    torch.float64: {"rtol": 1e-9, "atol": 1e-10},
    torch.float32: {"rtol": 1e-4, "atol": 2e-5},
    torch.float16: {"rtol": 1e-2, "atol": 1e-3},
    torch.bfloat16: {"rtol": 5e-2, "atol": 1e-2},
}


def tolerance(dtype: torch.dtype, scale: float = 1.0) -> Dict[str, float]:
    """rtol/atol for ``dtype``, multiplied by ``scale`` (for longer sums)."""
    tol = TOLERANCES[dtype]
    return {"rtol": tol["rtol"] * scale, "atol": tol["atol"] * scale}


def assert_close(actual: torch.Tensor, expected: torch.Tensor, scale: float = 1.0, msg: str = "") -> None:
    """torch.testing.assert_close with the table's tolerance for actual's dtype (NaNs must match)."""
    torch.testing.assert_close(actual, expected, equal_nan=True, msg=(msg or None), **tolerance(actual.dtype, scale))


def gradcheck64(fn: Callable[..., torch.Tensor], inputs: Sequence, **kwargs) -> bool:
    """torch.autograd.gradcheck of ``fn`` with every floating tensor input cast to float64.

    Tensors that required grad keep requiring it; others stay constants. Extra kwargs go to
    gradcheck (defaults: eps 1e-6, atol 1e-5, rtol 1e-3).
    """
    cast = []
    for x in inputs:
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            y = x.detach().to(torch.float64)
            y.requires_grad_(x.requires_grad)
            cast.append(y)
        else:
            cast.append(x)
    options = {"eps": 1e-6, "atol": 1e-5, "rtol": 1e-3}
    options.update(kwargs)
    return torch.autograd.gradcheck(fn, tuple(cast), **options)


def pixel_grid(b: int, h: int, w: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, 2, H, W) pixel coordinates, x first (RAFT's coords_grid)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    return torch.stack([xs, ys], 0)[None].repeat(b, 1, 1, 1)
