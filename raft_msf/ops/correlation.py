"""Correlation ops: the all-pairs pyramid, its lookup, the on-the-fly lookup and RAFT's blocks.

CPU tensors run the C++ kernels (``torch.ops.raft_msf.*``, csrc/ops/corr_*.cpp); other devices,
or any call under :func:`raft_msf.ops.reference_mode`, run :mod:`raft_msf.ops.reference`,
which is also the written semantics (RAFT core/corr.py). Shapes, with K = 2r + 1:

* :func:`corr_pyramid` ``fmap1 (B, C, H1, W1), fmap2 (B, C, H2, W2)`` ->
  L tensors ``(B*H1*W1, H2 >> l, W2 >> l)``;
* :func:`corr_lookup` ``pyramid, coords (B, 2, H1, W1)`` -> ``(B, L*K*K, H1, W1)``;
* :func:`corr_lookup_alt` the same output from the feature maps, never storing the volume.

``coords`` are in pixels of the level-0 target grid, x (column) first, pixel centres at
integers (align_corners=True); level l samples at coords / 2^l; zero outside the map.
Channel ``l*K*K + a*K + b`` holds the x-offset ``a - r`` (slow) and y-offset ``b - r``
(fast): RAFT's order, so RAFT-family weights keep working.

>>> import torch, raft_msf.ops as ops
>>> f1, f2 = torch.randn(1, 8, 6, 10), torch.randn(1, 8, 6, 10)
>>> pyramid = ops.corr_pyramid(f1, f2, num_levels=2)
>>> [tuple(level.shape) for level in pyramid]
[(60, 6, 10), (60, 3, 5)]
>>> coords = torch.rand(1, 2, 6, 10) * 5
>>> ops.corr_lookup(pyramid, coords, radius=1).shape
torch.Size([1, 18, 6, 10])
"""

from __future__ import annotations

import math
from typing import List, Optional, Sequence

import torch
from torch import Tensor

from . import reference
from ._autograd import register_first_order_only
from ._dispatch import use_reference

__all__ = ["corr_pyramid", "corr_lookup", "corr_lookup_alt", "CorrBlock", "AlternateCorrBlock"]

_ops = torch.ops.raft_msf
_MAX_LEVELS = 16
_MAX_RADIUS = 64


# --------------------------------------------------------------------------------------------
# Argument checks (the same wording as the C++ checks, so both paths fail alike)
# --------------------------------------------------------------------------------------------


def _shape(t: Tensor) -> str:
    return "(" + ", ".join(str(s) for s in t.shape) + ")"


def _check_tensor(t, name: str, dim: int, layout: str) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != dim:
        raise ValueError(f"{name} must be a {dim}-D {layout} tensor, got {t.dim()}-D with shape {_shape(t)}")
    if t.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name} must be float32 or float64, got {t.dtype}")


def _check_same(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    if a.dtype != b.dtype:
        raise TypeError(f"{name_a} and {name_b} must have the same dtype, got {a.dtype} and {b.dtype}")
    if a.device != b.device:
        raise ValueError(f"{name_a} and {name_b} must be on the same device, got {a.device} and {b.device}")


def _check_int(value, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    if value > high:
        raise ValueError(f"{name} must be <= {high}, got {value}")
    return value


def _check_fmaps(fmap1: Tensor, fmap2: Tensor, num_levels: int) -> None:
    _check_tensor(fmap1, "fmap1", 4, "(B, C, H1, W1)")
    _check_tensor(fmap2, "fmap2", 4, "(B, C, H2, W2)")
    _check_same(fmap1, fmap2, "fmap1", "fmap2")
    if fmap1.shape[0] != fmap2.shape[0]:
        raise ValueError(f"fmap1 and fmap2 must have the same batch size, got {fmap1.shape[0]} and {fmap2.shape[0]}")
    if fmap1.shape[1] != fmap2.shape[1]:
        raise ValueError(
            f"fmap1 and fmap2 must have the same channel count, got {fmap1.shape[1]} and {fmap2.shape[1]}"
        )
    _check_int(num_levels, "num_levels", 1, _MAX_LEVELS)
    h2, w2 = fmap2.shape[-2:]
    need = 1 << (num_levels - 1)
    if (h2 >> (num_levels - 1)) < 1 or (w2 >> (num_levels - 1)) < 1:
        raise ValueError(
            f"fmap2 is too small for num_levels = {num_levels}: its H2 x W2 = {h2} x {w2} must be at least {need} x {need}"
        )


def _check_coords(coords: Tensor, batch: int, h1: Optional[int] = None, w1: Optional[int] = None) -> None:
    _check_tensor(coords, "coords", 4, "(B, 2, H1, W1)")
    if coords.shape[1] != 2:
        raise ValueError(f"coords must have size(1) (x, y) = 2, got {coords.shape[1]} (shape {_shape(coords)})")
    if coords.shape[0] != batch or (h1 is not None and (coords.shape[2], coords.shape[3]) != (h1, w1)):
        expected = f"(B, 2, H1, W1) = ({batch}, 2, {h1}, {w1})" if h1 is not None else f"batch size {batch}"
        raise ValueError(f"coords must have shape {expected} to match fmap1, got {_shape(coords)}")


def _resolve_scale(scale: Optional[float], channels: int) -> float:
    if scale is None:
        return 1.0 / math.sqrt(channels) if channels > 0 else 1.0
    return float(scale)


# --------------------------------------------------------------------------------------------
# corr_pyramid
# --------------------------------------------------------------------------------------------


def corr_pyramid(fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, scale: Optional[float] = None) -> List[Tensor]:
    """All-pairs correlation volume and its 2x2 average-pooled levels (RAFT CorrBlock).

    Args:
        fmap1: (Tensor[B, C, H1, W1]) source features.
        fmap2: (Tensor[B, C, H2, W2]) target features, same B, C, dtype and device.
        num_levels: L >= 1; needs H2 >> (L-1) >= 1 and W2 >> (L-1) >= 1.
        scale: factor of the dot products; None means 1/sqrt(C) (RAFT-3D uses 1/16).

    Returns:
        L contiguous tensors, level l (Tensor[B*H1*W1, H2 >> l, W2 >> l]):
        ``level0[b*H1*W1 + i, j] = scale * <fmap1[b, :, i], fmap2[b, :, j]>`` and level l the
        floor 2x2 average pool of level l-1 over the target dims. Differentiable in both maps.
    """
    _check_fmaps(fmap1, fmap2, num_levels)
    scale = _resolve_scale(scale, fmap1.shape[1])
    if use_reference(fmap1, fmap2):
        return reference.corr_pyramid(fmap1, fmap2, num_levels, scale)
    return list(_ops.corr_pyramid(fmap1, fmap2, num_levels, scale))


@torch.library.register_fake("raft_msf::corr_pyramid")
def _corr_pyramid_fake(fmap1, fmap2, num_levels, scale):
    b, _, h1, w1 = fmap1.shape
    h2, w2 = fmap2.shape[-2:]
    return [fmap1.new_empty(b * h1 * w1, h2 >> l, w2 >> l) for l in range(num_levels)]


@torch.library.register_fake("raft_msf::_corr_pyramid_backward")
def _corr_pyramid_backward_fake(grads, fmap1, fmap2, fmap1_size, fmap2_size, scale):
    like = next(g for g in list(grads) + [fmap1, fmap2] if g is not None)
    return like.new_empty(fmap1_size), like.new_empty(fmap2_size)


def _corr_pyramid_setup(ctx, inputs, output):
    fmap1, fmap2, _, scale = inputs
    need1, need2 = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    # grad_fmap1 needs fmap2 and grad_fmap2 needs fmap1: save only those.
    ctx.save_for_backward(fmap1 if need2 else None, fmap2 if need1 else None)
    ctx.sizes = (list(fmap1.shape), list(fmap2.shape))
    ctx.scale = scale


def _corr_pyramid_backward(ctx, grads):
    fmap1, fmap2 = ctx.saved_tensors
    grad1, grad2 = _ops._corr_pyramid_backward(list(grads), fmap1, fmap2, ctx.sizes[0], ctx.sizes[1], ctx.scale)
    return (grad1 if ctx.needs_input_grad[0] else None), (grad2 if ctx.needs_input_grad[1] else None), None, None


torch.library.register_autograd("raft_msf::corr_pyramid", _corr_pyramid_backward, setup_context=_corr_pyramid_setup)


# --------------------------------------------------------------------------------------------
# corr_lookup
# --------------------------------------------------------------------------------------------


def _check_pyramid(pyramid: Sequence[Tensor], coords: Tensor, radius: int) -> List[Tensor]:
    if isinstance(pyramid, Tensor) or not isinstance(pyramid, (list, tuple)):
        raise TypeError(f"pyramid must be a list of tensors (one per level), got {type(pyramid).__name__}")
    pyramid = list(pyramid)
    if not pyramid:
        raise ValueError("pyramid must hold at least one level, got an empty list")
    _check_int(len(pyramid), "the number of pyramid levels", 1, _MAX_LEVELS)
    _check_tensor(coords, "coords", 4, "(B, 2, H1, W1)")
    if coords.shape[1] != 2:
        raise ValueError(f"coords must have size(1) (x, y) = 2, got {coords.shape[1]} (shape {_shape(coords)})")
    _check_int(radius, "radius", 0, _MAX_RADIUS)
    n = coords.shape[0] * coords.shape[2] * coords.shape[3]
    for l, level in enumerate(pyramid):
        if not isinstance(level, Tensor):
            raise TypeError(f"pyramid[{l}] must be a torch.Tensor, got {type(level).__name__}")
        if level.dim() != 3:
            raise ValueError(
                f"pyramid[{l}] must be a 3-D (B*H1*W1, H2 >> l, W2 >> l) tensor, got {level.dim()}-D with shape {_shape(level)}"
            )
        if level.shape[0] != n:
            raise ValueError(
                f"pyramid[{l}] must have first dim B*H1*W1 = {n} (from coords {_shape(coords)}), got shape {_shape(level)}"
            )
        if level.shape[1] < 1 or level.shape[2] < 1:
            raise ValueError(f"pyramid[{l}] must have non-empty target dims, got shape {_shape(level)}")
        if level.dtype != coords.dtype:
            raise TypeError(f"pyramid[{l}] and coords must have the same dtype, got {level.dtype} and {coords.dtype}")
        if level.device != coords.device:
            raise ValueError(f"pyramid[{l}] and coords must be on the same device, got {level.device} and {coords.device}")
    return pyramid


def corr_lookup(pyramid: List[Tensor], coords: Tensor, radius: int = 4, channels_last: bool = False) -> Tensor:
    """Radius-r bilinear window lookup in every level of a correlation pyramid.

    Args:
        pyramid: L tensors (Tensor[B*H1*W1, h_l, w_l]) from :func:`corr_pyramid`.
        coords: (Tensor[B, 2, H1, W1]) centres in level-0 target pixels, x first; level l
            samples at coords / 2^l. NaN/Inf centres sample zeros.
        radius: r >= 0 (window K x K, K = 2r + 1).
        channels_last: return the output in channels-last memory (each query's L*K*K values
            contiguous: what a channels-last convolution reads without a copy); the same values.

    Returns:
        (Tensor[B, L*K*K, H1, W1]): channel l*K*K + a*K + b is level l at
        (x/2^l + a - r, y/2^l + b - r), bilinear (align_corners=True), zero outside.
        Contiguous, or channels-last with ``channels_last``. Differentiable in the pyramid
        levels and in coords.
    """
    pyramid = _check_pyramid(pyramid, coords, radius)
    if use_reference(coords, *pyramid):
        out = reference.corr_lookup(pyramid, coords, radius)
        return out.contiguous(memory_format=torch.channels_last) if channels_last else out
    return _ops.corr_lookup(pyramid, coords, radius, bool(channels_last))


@torch.library.register_fake("raft_msf::corr_lookup")
def _corr_lookup_fake(pyramid, coords, radius, channels_last=False):
    b, _, h1, w1 = coords.shape
    k = 2 * radius + 1
    if channels_last:
        return coords.new_empty(b, h1, w1, len(pyramid) * k * k).permute(0, 3, 1, 2)
    return coords.new_empty(b, len(pyramid) * k * k, h1, w1)


@torch.library.register_fake("raft_msf::_corr_lookup_backward")
def _corr_lookup_backward_fake(grad, pyramid, coords, radius, need_pyramid, need_coords):
    levels = [level.new_empty(level.shape) for level in pyramid] if need_pyramid else []
    return levels, coords.new_empty(coords.shape)


def _corr_lookup_setup(ctx, inputs, output):
    pyramid, coords, radius = inputs[:3]
    # Levels are needed for their shapes (level grads) or values (coords grad); saving keeps no copy.
    ctx.save_for_backward(coords, *pyramid)
    ctx.radius = radius


def _corr_lookup_backward(ctx, grad):
    coords, *pyramid = ctx.saved_tensors
    # In backward, needs_input_grad mirrors the inputs' structure: a list of bools for the pyramid.
    need_pyramid, need_coords = any(ctx.needs_input_grad[0]), bool(ctx.needs_input_grad[1])
    glevels, gcoords = _ops._corr_lookup_backward(grad, pyramid, coords, ctx.radius, need_pyramid, need_coords)
    grads = (list(glevels) if need_pyramid else [None] * len(pyramid)), (gcoords if need_coords else None), None, None
    return grads[:len(ctx.needs_input_grad)]  # one per argument passed (channels_last may be left out)


torch.library.register_autograd("raft_msf::corr_lookup", _corr_lookup_backward, setup_context=_corr_lookup_setup)


# --------------------------------------------------------------------------------------------
# corr_lookup_alt (on the fly) and the fused CorrBlock lookup (same backward)
# --------------------------------------------------------------------------------------------


def corr_lookup_alt(
    fmap1: Tensor, fmap2: Tensor, coords: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None
) -> Tensor:
    """The lookup of :func:`corr_lookup` computed without the volume (RAFT's AlternateCorrBlock).

    Equal (up to rounding) to ``corr_lookup(corr_pyramid(fmap1, fmap2, num_levels, scale), coords,
    radius)``: correlation is linear in fmap2, so level l is computed as dot products of fmap1
    with fmap2 average-pooled l times, (K+1)^2 per level and query pixel.

    Args:
        fmap1: (Tensor[B, C, H1, W1]), fmap2: (Tensor[B, C, H2, W2]) feature maps.
        coords: (Tensor[B, 2, H1, W1]) centres in level-0 target pixels, x first.
        num_levels: L >= 1; radius: r >= 0; scale: None means 1/sqrt(C).

    Returns:
        (Tensor[B, L*K*K, H1, W1]) in RAFT's channel order. Differentiable in fmap1, fmap2
        and coords; memory O(B*C*H*W) in forward and backward.
    """
    _check_fmaps(fmap1, fmap2, num_levels)
    _check_coords(coords, fmap1.shape[0], fmap1.shape[2], fmap1.shape[3])
    _check_same(fmap1, coords, "fmap1", "coords")
    _check_int(radius, "radius", 0, _MAX_RADIUS)
    scale = _resolve_scale(scale, fmap1.shape[1])
    if use_reference(fmap1, fmap2, coords):
        return reference.corr_lookup_alt(fmap1, fmap2, coords, num_levels, radius, scale)
    return _ops.corr_lookup_alt(fmap1, fmap2, coords, num_levels, radius, scale)


@torch.library.register_fake("raft_msf::corr_lookup_alt")
def _corr_lookup_alt_fake(fmap1, fmap2, coords, num_levels, radius, scale):
    b, _, h1, w1 = fmap1.shape
    k = 2 * radius + 1
    return fmap1.new_empty(b, num_levels * k * k, h1, w1)


@torch.library.register_fake("raft_msf::_corr_lookup_alt_backward")
def _corr_lookup_alt_backward_fake(
    grad, fmap1, fmap2, coords, fmap1_size, fmap2_size, num_levels, radius, scale, need1, need2, need_coords
):
    return grad.new_empty(fmap1_size), grad.new_empty(fmap2_size), coords.new_empty(coords.shape)


def _save_alt(ctx, fmap1: Tensor, fmap2: Tensor, coords: Tensor, num_levels: int, radius: int, scale: float,
              need1: bool, need2: bool, need_coords: bool) -> None:
    # grad_fmap1 needs fmap2, grad_fmap2 needs fmap1, grad_coords needs both.
    ctx.save_for_backward(
        fmap1 if (need2 or need_coords) else None, fmap2 if (need1 or need_coords) else None, coords
    )
    ctx.sizes = (list(fmap1.shape), list(fmap2.shape))
    ctx.args = (num_levels, radius, scale)
    ctx.needs = (need1, need2, need_coords)


def _alt_backward(ctx, grad):
    fmap1, fmap2, coords = ctx.saved_tensors
    num_levels, radius, scale = ctx.args
    need1, need2, need_coords = ctx.needs
    g1, g2, gc = _ops._corr_lookup_alt_backward(
        grad, fmap1, fmap2, coords, ctx.sizes[0], ctx.sizes[1], num_levels, radius, scale, need1, need2, need_coords
    )
    return (g1 if need1 else None), (g2 if need2 else None), (gc if need_coords else None)


def _corr_lookup_alt_setup(ctx, inputs, output):
    fmap1, fmap2, coords, num_levels, radius, scale = inputs
    n1, n2, nc = (bool(x) for x in ctx.needs_input_grad[:3])
    _save_alt(ctx, fmap1, fmap2, coords, num_levels, radius, scale, n1, n2, nc)


def _corr_lookup_alt_backward(ctx, grad):
    return (*_alt_backward(ctx, grad), None, None, None)


torch.library.register_autograd(
    "raft_msf::corr_lookup_alt", _corr_lookup_alt_backward, setup_context=_corr_lookup_alt_setup
)


@torch.library.register_fake("raft_msf::_corr_lookup_fused")
def _corr_lookup_fused_fake(pyramid, fmap1_cl, fmap2_cl, coords, radius):
    return _corr_lookup_fake(pyramid, coords, radius)


@torch.library.register_fake("raft_msf::_corr_lookup_fused_backward")
def _corr_lookup_fused_backward_fake(grad, fmap1_cl, fmap2_cl, coords, radius, need1, need2, need_coords):
    levels = [t.new_empty(t.shape) for t in fmap2_cl] if need2 else []
    return fmap1_cl.new_empty(fmap1_cl.shape), levels, coords.new_empty(coords.shape)


def _corr_lookup_fused_setup(ctx, inputs, output):
    pyramid, fmap1_cl, fmap2_cl, coords, radius = inputs
    # Both operands are cached by the CorrBlock anyway, so saving them costs no memory.
    ctx.save_for_backward(fmap1_cl, coords, *fmap2_cl)
    ctx.radius = radius


def _corr_lookup_fused_backward(ctx, grad):
    fmap1_cl, coords, *fmap2_cl = ctx.saved_tensors
    # In backward, needs_input_grad mirrors the inputs' structure (lists for the list inputs).
    _, need_pyr_levels, need2_levels, need_coords, _ = ctx.needs_input_grad
    need1, need2, need_coords = bool(need_pyr_levels), any(need2_levels), bool(need_coords)
    g1, g2, gc = _ops._corr_lookup_fused_backward(grad, fmap1_cl, fmap2_cl, coords, ctx.radius, need1, need2, need_coords)
    return (
        [None] * len(fmap2_cl),
        g1 if need1 else None,
        list(g2) if need2 else [None] * len(fmap2_cl),
        gc if need_coords else None,
        None,
    )


torch.library.register_autograd(
    "raft_msf::_corr_lookup_fused", _corr_lookup_fused_backward, setup_context=_corr_lookup_fused_setup
)

for _name, _public in (("_corr_pyramid_backward", "corr_pyramid"), ("_corr_lookup_backward", "corr_lookup"),
                       ("_corr_lookup_alt_backward", "corr_lookup_alt"),
                       ("_corr_lookup_fused_backward", "CorrBlock (fused_backward='per_lookup')"),
                       ("_corr_block_backward", "CorrBlock")):
    register_first_order_only(_name, _public)


def _pool2x2(t: Tensor) -> Tensor:
    """2x2 average pool (floor) of a (B, C, H, W) map; a map without elements (C = 0) pools to an
    empty map of the pooled shape (avg_pool2d refuses C = 0)."""
    if t.numel() == 0:
        return t.new_empty(t.shape[0], t.shape[1], t.shape[2] // 2, t.shape[3] // 2)
    return torch.nn.functional.avg_pool2d(t, 2, stride=2)


# --------------------------------------------------------------------------------------------
# RAFT's blocks
# --------------------------------------------------------------------------------------------


@torch.library.register_fake("raft_msf::_corr_block_backward")
def _corr_block_backward_fake(grads, coords, fmap1, fmap2, num_levels, radius, scale, need1, need2):
    return fmap1.new_empty(fmap1.shape), fmap2.new_empty(fmap2.shape)


def _refuse_double_backward() -> None:
    if torch.is_grad_enabled():  # backward(create_graph=True)
        raise RuntimeError(
            "CorrBlock's deferred backward (fused_backward=True) does not support double backward "
            "(create_graph=True); no CorrBlock mode does"
        )


class _DeferredGrads:
    """The lookups' output gradients of one CorrBlock, collected during one backward pass.

    Each entry is (graph task id, grad, coords): grad is the tensor autograd handed to the
    lookup's backward (kept by reference, never copied; autograd does not write into a tensor
    someone else holds), coords the saved lookup centres.
    """

    __slots__ = ("entries",)

    def __init__(self):
        self.entries = []

    def take(self, task_id: int):
        """Entries of this backward pass; drops the rest (left by passes that never reached
        the pyramid, e.g. ``torch.autograd.grad(out, coords)``)."""
        mine = [(g, c) for t, g, c in self.entries if t == task_id]
        self.entries = []
        return mine


class _BlockPyramidFn(torch.autograd.Function):
    """CorrBlock's pyramid: the levels (no autograd) plus a 0-dim token that every lookup takes.

    Autograd runs this backward only after the backwards of all lookups that consumed the
    token in this pass; there the collected output gradients become the fmap gradients in
    one pass (``_corr_block_backward``): no volume-sized gradient, no per-lookup fmap sums.
    """

    @staticmethod
    def forward(ctx, fmap1, fmap2, num_levels, radius, scale, state):
        levels = list(_ops.corr_pyramid(fmap1, fmap2, num_levels, scale))
        ctx.mark_non_differentiable(*levels)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(fmap1, fmap2)
        ctx.args = (num_levels, radius, scale)
        ctx.state = state
        return (fmap1.new_zeros(()), *levels)

    @staticmethod
    def backward(ctx, _token_grad, *_level_grads):
        _refuse_double_backward()
        fmap1, fmap2 = ctx.saved_tensors
        num_levels, radius, scale = ctx.args
        need1, need2 = bool(ctx.needs_input_grad[0]), bool(ctx.needs_input_grad[1])
        entries = ctx.state.take(torch._C._current_graph_task_id())
        if not entries or not (need1 or need2):
            return None, None, None, None, None, None
        g1, g2 = _ops._corr_block_backward(
            [g for g, _ in entries], [c for _, c in entries], fmap1, fmap2, num_levels, radius, scale, need1, need2
        )
        return (g1 if need1 else None), (g2 if need2 else None), None, None, None, None


class _BlockLookupFn(torch.autograd.Function):
    """One CorrBlock lookup: forward from the pyramid; backward hands its output gradient to
    the block (see :class:`_BlockPyramidFn`) and computes the coords gradient if asked."""

    @staticmethod
    def forward(ctx, token, coords, radius, state, *levels):
        ctx.save_for_backward(coords, *levels)
        ctx.radius = radius
        ctx.state = state
        return _ops.corr_lookup(list(levels), coords, radius)

    @staticmethod
    def backward(ctx, grad):
        _refuse_double_backward()
        coords, *levels = ctx.saved_tensors
        need_token, need_coords = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        token_grad = None
        if need_token:
            ctx.state.entries.append((torch._C._current_graph_task_id(), grad, coords))
            token_grad = grad.new_zeros(())
        gc = None
        if need_coords:
            _, gc = _ops._corr_lookup_backward(grad, levels, coords, ctx.radius, False, True)
        return (token_grad, gc, None, None) + (None,) * len(levels)


class CorrBlock:
    """Drop-in for RAFT's ``CorrBlock``: all-pairs pyramid built once, looked up per iteration.

    Args:
        fmap1, fmap2: (Tensor[B, C, H1, W1]), (Tensor[B, C, H2, W2]) feature maps.
        num_levels: L (RAFT: 4); radius: r (RAFT: 4); scale: None means 1/sqrt(C).
        fused_backward: how the lookups' gradients reach fmap1 and fmap2 (same gradients up
            to rounding; speed of each in benchmarks/README.md):

            * ``True`` (the default): deferred one-pass backward. Each lookup's backward only
              hands its output gradient to the block; once all lookups of the backward pass
              are done, one kernel turns them all into fmap gradients, working only inside
              the windows (per query row: the lookups' lattice gradients summed into a tile
              over their bounding box, then GEMV/rank-1 updates against the channels-last
              features). No volume-sized gradient, no per-lookup fmap gradients. Deterministic
              for a given thread count.
            * ``"per_lookup"``: the same volume-free backward run separately for every lookup
              (autograd sums the per-lookup fmap gradients).
            * ``False``: RAFT's graph: each lookup returns dense level gradients (filled only
              inside its windows), autograd sums them and the pyramid backward turns them into
              fmap gradients with one GEMM per level.

            Double backward is not supported by any mode: ``True`` raises as soon as a backward
            runs with ``create_graph=True``, the other modes when the gradients are
            differentiated. ``retain_graph=True`` and repeated backward passes work; coords that
            require grad get their gradient in every mode.

            Under ``torch.compile`` (``torch.compiler.is_compiling()``) the default mode runs as
            ``"per_lookup"``: the deferred backward gathers the lookups' gradients in Python
            state across autograd nodes, which cannot be traced. On the reference path (other
            devices, :func:`raft_msf.ops.reference_mode`) every mode runs the pure-torch
            pyramid and lookup, differentiated by autograd (gradients to fmap1, fmap2, coords).

    ``block(coords)`` with coords (Tensor[B, 2, H1, W1]) returns (Tensor[B, L*K*K, H1, W1]);
    ``block(coords, channels_last=True)`` the same values in channels-last memory (written so by
    the kernel without autograd or in the dense mode, else a copy); ``block.out_channels`` is
    L*K*K; ``block.corr_pyramid`` holds the levels.
    """

    def __init__(
        self,
        fmap1: Tensor,
        fmap2: Tensor,
        num_levels: int = 4,
        radius: int = 4,
        scale: Optional[float] = None,
        *,
        fused_backward=True,
    ):
        _check_fmaps(fmap1, fmap2, num_levels)
        _check_int(radius, "radius", 0, _MAX_RADIUS)
        if fused_backward not in (True, False, "per_lookup"):
            raise ValueError(f"fused_backward must be True, False or 'per_lookup', got {fused_backward!r}")
        self.num_levels = num_levels
        self.radius = radius
        self.out_channels = num_levels * (2 * radius + 1) ** 2
        self.scale = _resolve_scale(scale, fmap1.shape[1])
        needs_grad = torch.is_grad_enabled() and (fmap1.requires_grad or fmap2.requires_grad)
        mode = "dense" if fused_backward is False else ("per_lookup" if fused_backward == "per_lookup" else "deferred")
        if not needs_grad or use_reference(fmap1, fmap2):
            mode = "dense"
        elif mode == "deferred" and torch.compiler.is_compiling():
            mode = "per_lookup"
        self._mode = mode
        self._batch_hw = (fmap1.shape[0], fmap1.shape[2], fmap1.shape[3])
        self._fmaps = (fmap1, fmap2)
        self._reference_pyramid: Optional[List[Tensor]] = None
        self._fused_operands: Optional[tuple] = None
        if mode == "dense":
            self.corr_pyramid = corr_pyramid(fmap1, fmap2, num_levels, self.scale)
            return
        if mode == "deferred":
            self._state = _DeferredGrads()
            self._token, *levels = _BlockPyramidFn.apply(fmap1, fmap2, num_levels, radius, self.scale, self._state)
            self.corr_pyramid = levels
            return
        with torch.no_grad():
            self.corr_pyramid = corr_pyramid(fmap1, fmap2, num_levels, self.scale)
        self._fused()

    def _fused(self) -> tuple:
        """Differentiable channels-last operands of the per-lookup volume-free backward, built once
        per block: autograd sums the lookups' gradients into them and runs the permutes and pools
        backward only once."""
        if self._fused_operands is None:
            fmap1, fmap2 = self._fmaps
            b, c, h1, w1 = fmap1.shape
            fmap1_cl = (fmap1 * self.scale).reshape(b, c, h1 * w1).transpose(1, 2).contiguous()
            pooled, level = [], fmap2
            for l in range(self.num_levels):
                if l:
                    level = _pool2x2(level)
                pooled.append(level.permute(0, 2, 3, 1).contiguous())
            self._fused_operands = (fmap1_cl, pooled)
        return self._fused_operands

    def _reference_lookup(self, coords: Tensor, channels_last: bool) -> Tensor:
        """The pure-torch stand-in of the kernel modes, gradients to fmap1 and fmap2 included (the
        kernel modes' levels carry no autograd of their own)."""
        if self._reference_pyramid is None:
            fmap1, fmap2 = self._fmaps
            self._reference_pyramid = reference.corr_pyramid(fmap1, fmap2, self.num_levels, self.scale)
        return corr_lookup(self._reference_pyramid, coords, self.radius, channels_last)

    def __call__(self, coords: Tensor, channels_last: bool = False) -> Tensor:
        if self._mode == "dense":
            return corr_lookup(self.corr_pyramid, coords, self.radius, channels_last)
        if use_reference(coords):
            return self._reference_lookup(coords, channels_last)
        _check_pyramid(self.corr_pyramid, coords, self.radius)
        b, h1, w1 = self._batch_hw
        _check_coords(coords, b, h1, w1)
        if self._mode == "deferred" and not torch.compiler.is_compiling():
            if not torch.is_grad_enabled():
                return _ops.corr_lookup(self.corr_pyramid, coords, self.radius, bool(channels_last))
            out = _BlockLookupFn.apply(self._token, coords, self.radius, self._state, *self.corr_pyramid)
        else:
            fmap1_cl, fmap2_cl = self._fused()
            out = _ops._corr_lookup_fused(self.corr_pyramid, fmap1_cl, fmap2_cl, coords, self.radius)
        return out.contiguous(memory_format=torch.channels_last) if channels_last else out


class AlternateCorrBlock:
    """Drop-in for RAFT's ``AlternateCorrBlock``: the output of :class:`CorrBlock` without the volume.

    Same arguments and output as :class:`CorrBlock` (``channels_last=True``: a channels-last copy);
    each call runs :func:`corr_lookup_alt` (memory O(B*C*H*W), gradients to fmap1, fmap2 and coords).
    """

    def __init__(self, fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None):
        _check_fmaps(fmap1, fmap2, num_levels)
        _check_int(radius, "radius", 0, _MAX_RADIUS)
        self.num_levels = num_levels
        self.radius = radius
        self.out_channels = num_levels * (2 * radius + 1) ** 2
        self.scale = _resolve_scale(scale, fmap1.shape[1])
        self.fmap1, self.fmap2 = fmap1, fmap2

    def __call__(self, coords: Tensor, channels_last: bool = False) -> Tensor:
        out = corr_lookup_alt(self.fmap1, self.fmap2, coords, self.num_levels, self.radius, self.scale)
        return out.contiguous(memory_format=torch.channels_last) if channels_last else out
