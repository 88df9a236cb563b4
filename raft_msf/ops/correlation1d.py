"""1-D (stereo) correlation ops and drop-ins for RAFT-Stereo's ``CorrBlock1D`` and its "alt" block.

Rectified stereo: a left pixel (b, h, w1) is only correlated with the right pixels (b, h, :) of
the same row (princeton-vl/RAFT-Stereo core/corr.py). CPU tensors run the C++ kernels
(``torch.ops.raft_msf.corr1d_*``, csrc/ops/corr1d_*.cpp); other devices, or any call under
:func:`raft_msf.ops.reference_mode`, run :mod:`raft_msf.ops.reference`, which is also the
written semantics. Shapes, with K = 2r + 1:

* :func:`corr1d_pyramid` ``fmap1 (B, C, H, W1), fmap2 (B, C, H, W2)`` -> L tensors
  ``(B*H*W1, W2 >> l)``;
* :func:`corr1d_lookup` ``pyramid, coords (B, 1 or 2, H, W1)`` -> ``(B, L*K, H, W1)``;
* :func:`corr1d_lookup_alt` the same output from the feature maps, never storing the volume.

``coords`` channel 0 is the x (column) position in pixels of the level-0 right row, pixel
centres at integers (align_corners=True); a second channel (y) is ignored, as RAFT-Stereo
reads ``coords[:, :1]``. Level l samples at x / 2^l; zero outside the row. Channel
``l*K + a`` holds the offset ``a - r``: RAFT-Stereo's order, so its weights keep working.

>>> import torch, raft_msf.ops as ops
>>> f1, f2 = torch.randn(1, 8, 3, 10), torch.randn(1, 8, 3, 12)
>>> pyramid = ops.corr1d_pyramid(f1, f2, num_levels=2)
>>> [tuple(level.shape) for level in pyramid]
[(30, 12), (30, 6)]
>>> coords = torch.rand(1, 2, 3, 10) * 11
>>> ops.corr1d_lookup(pyramid, coords, radius=1).shape
torch.Size([1, 6, 3, 10])
>>> ops.CorrBlock1D(f1, f2, num_levels=2, radius=4)(coords).shape
torch.Size([1, 18, 3, 10])
"""

from __future__ import annotations

from typing import List, Optional, Sequence

import torch
from torch import Tensor

from . import reference
from ._autograd import register_first_order_only
from ._dispatch import use_reference
from .correlation import (
    _MAX_LEVELS,
    _MAX_RADIUS,
    _DeferredGrads,
    _check_int,
    _check_same,
    _check_tensor,
    _resolve_scale,
    _shape,
)

__all__ = ["corr1d_pyramid", "corr1d_lookup", "corr1d_lookup_alt", "CorrBlock1D", "AlternateCorrBlock1D"]

_ops = torch.ops.raft_msf


# --------------------------------------------------------------------------------------------
# Argument checks (the same wording as the C++ checks, so both paths fail alike)
# --------------------------------------------------------------------------------------------


def _check_fmaps(fmap1: Tensor, fmap2: Tensor, num_levels: int) -> None:
    _check_tensor(fmap1, "fmap1", 4, "(B, C, H, W1)")
    _check_tensor(fmap2, "fmap2", 4, "(B, C, H, W2)")
    _check_same(fmap1, fmap2, "fmap1", "fmap2")
    for what, i in (("batch size", 0), ("channel count", 1), ("height H (rectified rows)", 2)):
        if fmap1.shape[i] != fmap2.shape[i]:
            raise ValueError(f"fmap1 and fmap2 must have the same {what}, got {fmap1.shape[i]} and {fmap2.shape[i]}")
    _check_int(num_levels, "num_levels", 1, _MAX_LEVELS)
    w2 = fmap2.shape[-1]
    if (w2 >> (num_levels - 1)) < 1:
        raise ValueError(
            f"fmap2 is too narrow for num_levels = {num_levels}: its W2 = {w2} must be at least {1 << (num_levels - 1)}"
        )


def _check_coords(coords: Tensor, batch: Optional[int] = None, h: Optional[int] = None, w1: Optional[int] = None) -> None:
    _check_tensor(coords, "coords", 4, "(B, 1 or 2, H, W1)")
    if coords.shape[1] not in (1, 2):
        raise ValueError(f"coords must have size(1) = 1 (x) or 2 (x, y), got {coords.shape[1]} (shape {_shape(coords)})")
    if batch is not None and (coords.shape[0], coords.shape[2], coords.shape[3]) != (batch, h, w1):
        raise ValueError(
            f"coords must have shape (B, 1 or 2, H, W1) with (B, H, W1) = ({batch}, {h}, {w1}) to match fmap1, "
            f"got {_shape(coords)}"
        )


def _check_pyramid(pyramid: Sequence[Tensor], coords: Tensor, radius: int) -> List[Tensor]:
    if isinstance(pyramid, Tensor) or not isinstance(pyramid, (list, tuple)):
        raise TypeError(f"pyramid must be a list of tensors (one per level), got {type(pyramid).__name__}")
    pyramid = list(pyramid)
    if not pyramid:
        raise ValueError("pyramid must hold at least one level, got an empty list")
    _check_int(len(pyramid), "the number of pyramid levels", 1, _MAX_LEVELS)
    _check_coords(coords)
    _check_int(radius, "radius", 0, _MAX_RADIUS)
    n = coords.shape[0] * coords.shape[2] * coords.shape[3]
    for l, level in enumerate(pyramid):
        if not isinstance(level, Tensor):
            raise TypeError(f"pyramid[{l}] must be a torch.Tensor, got {type(level).__name__}")
        if level.dim() != 2:
            raise ValueError(
                f"pyramid[{l}] must be a 2-D (B*H*W1, W2 >> l) tensor, got {level.dim()}-D with shape {_shape(level)}"
            )
        if level.shape[0] != n:
            raise ValueError(
                f"pyramid[{l}] must have first dim B*H*W1 = {n} (from coords {_shape(coords)}), got shape {_shape(level)}"
            )
        if level.shape[1] < 1:
            raise ValueError(f"pyramid[{l}] must have a non-empty target dim, got shape {_shape(level)}")
        if level.dtype != coords.dtype:
            raise TypeError(f"pyramid[{l}] and coords must have the same dtype, got {level.dtype} and {coords.dtype}")
        if level.device != coords.device:
            raise ValueError(f"pyramid[{l}] and coords must be on the same device, got {level.device} and {coords.device}")
    return pyramid


# --------------------------------------------------------------------------------------------
# corr1d_pyramid
# --------------------------------------------------------------------------------------------


def corr1d_pyramid(fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, scale: Optional[float] = None) -> List[Tensor]:
    """Row-wise correlation volume and its pooled levels (RAFT-Stereo's CorrBlock1D volume).

    Args:
        fmap1: (Tensor[B, C, H, W1]) left features.
        fmap2: (Tensor[B, C, H, W2]) right features, same B, C, H, dtype and device.
        num_levels: L >= 1; needs W2 >> (L-1) >= 1.
        scale: factor of the dot products; None means 1/sqrt(C).

    Returns:
        L contiguous tensors, level l (Tensor[B*H*W1, W2 >> l]):
        ``level0[(b*H + h)*W1 + i, j] = scale * <fmap1[b, :, h, i], fmap2[b, :, h, j]>`` and
        level l the average pool by 2 (floor) of level l-1 along the row. RAFT-Stereo's view of
        level l is ``level.view(B*H*W1, 1, 1, -1)``. Differentiable in both maps.
    """
    _check_fmaps(fmap1, fmap2, num_levels)
    scale = _resolve_scale(scale, fmap1.shape[1])
    if use_reference(fmap1, fmap2):
        return reference.corr1d_pyramid(fmap1, fmap2, num_levels, scale)
    return list(_ops.corr1d_pyramid(fmap1, fmap2, num_levels, scale))


@torch.library.register_fake("raft_msf::corr1d_pyramid")
def _corr1d_pyramid_fake(fmap1, fmap2, num_levels, scale):
    b, _, h, w1 = fmap1.shape
    w2 = fmap2.shape[-1]
    return [fmap1.new_empty(b * h * w1, w2 >> l) for l in range(num_levels)]


@torch.library.register_fake("raft_msf::_corr1d_pyramid_backward")
def _corr1d_pyramid_backward_fake(grads, fmap1, fmap2, fmap1_size, fmap2_size, scale):
    like = next(g for g in list(grads) + [fmap1, fmap2] if g is not None)
    return like.new_empty(fmap1_size), like.new_empty(fmap2_size)


def _corr1d_pyramid_setup(ctx, inputs, output):
    fmap1, fmap2, _, scale = inputs
    need1, need2 = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    # grad_fmap1 needs fmap2 and grad_fmap2 needs fmap1: save only those.
    ctx.save_for_backward(fmap1 if need2 else None, fmap2 if need1 else None)
    ctx.sizes = (list(fmap1.shape), list(fmap2.shape))
    ctx.scale = scale


def _corr1d_pyramid_backward(ctx, grads):
    fmap1, fmap2 = ctx.saved_tensors
    grad1, grad2 = _ops._corr1d_pyramid_backward(list(grads), fmap1, fmap2, ctx.sizes[0], ctx.sizes[1], ctx.scale)
    return (grad1 if ctx.needs_input_grad[0] else None), (grad2 if ctx.needs_input_grad[1] else None), None, None


torch.library.register_autograd(
    "raft_msf::corr1d_pyramid", _corr1d_pyramid_backward, setup_context=_corr1d_pyramid_setup
)


# --------------------------------------------------------------------------------------------
# corr1d_lookup
# --------------------------------------------------------------------------------------------


def corr1d_lookup(pyramid: List[Tensor], coords: Tensor, radius: int = 4) -> Tensor:
    """Radius-r linear lookup along the row in every level of a 1-D correlation pyramid.

    Args:
        pyramid: L tensors (Tensor[B*H*W1, w_l]) from :func:`corr1d_pyramid`.
        coords: (Tensor[B, 1 or 2, H, W1]) channel 0 = centre x in level-0 pixels (a y channel
            is ignored); level l samples at x / 2^l. NaN/Inf centres sample zeros.
        radius: r >= 0 (K = 2r + 1 taps per level).

    Returns:
        (Tensor[B, L*K, H, W1]): channel l*K + a is level l at x/2^l + a - r, linear
        (align_corners=True), zero outside the row. Differentiable in the levels and in the
        x channel of coords (the y channel gets zeros).
    """
    pyramid = _check_pyramid(pyramid, coords, radius)
    if use_reference(coords, *pyramid):
        return reference.corr1d_lookup(pyramid, coords, radius)
    return _ops.corr1d_lookup(pyramid, coords, radius)


@torch.library.register_fake("raft_msf::corr1d_lookup")
def _corr1d_lookup_fake(pyramid, coords, radius):
    b, _, h, w1 = coords.shape
    return coords.new_empty(b, len(pyramid) * (2 * radius + 1), h, w1)


@torch.library.register_fake("raft_msf::_corr1d_lookup_backward")
def _corr1d_lookup_backward_fake(grad, pyramid, coords, radius, need_pyramid, need_coords):
    levels = [level.new_empty(level.shape) for level in pyramid] if need_pyramid else []
    return levels, coords.new_empty(coords.shape)


def _corr1d_lookup_setup(ctx, inputs, output):
    pyramid, coords, radius = inputs
    ctx.save_for_backward(coords, *pyramid)  # shapes (level grads) or values (coords grad); no copy
    ctx.radius = radius


def _corr1d_lookup_backward(ctx, grad):
    coords, *pyramid = ctx.saved_tensors
    # In backward, needs_input_grad mirrors the inputs' structure: a list of bools for the pyramid.
    need_pyramid, need_coords = any(ctx.needs_input_grad[0]), bool(ctx.needs_input_grad[1])
    glevels, gcoords = _ops._corr1d_lookup_backward(grad, pyramid, coords, ctx.radius, need_pyramid, need_coords)
    return (list(glevels) if need_pyramid else [None] * len(pyramid)), (gcoords if need_coords else None), None


torch.library.register_autograd("raft_msf::corr1d_lookup", _corr1d_lookup_backward, setup_context=_corr1d_lookup_setup)


# --------------------------------------------------------------------------------------------
# corr1d_lookup_alt (on the fly)
# --------------------------------------------------------------------------------------------


def corr1d_lookup_alt(
    fmap1: Tensor, fmap2: Tensor, coords: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None
) -> Tensor:
    """The lookup of :func:`corr1d_lookup` computed without the volume (RAFT-Stereo's "alt").

    Equal (up to rounding) to ``corr1d_lookup(corr1d_pyramid(fmap1, fmap2, num_levels, scale),
    coords, radius)``. On the CPU each thread builds the levels of one image row at a time (one
    (W1, W2) GEMM tile and its pools), looks the row's pixels up and drops the tile, so the
    extra memory is O(threads * W1 * W2) instead of the volume's O(B*H*W1*W2).

    Args:
        fmap1: (Tensor[B, C, H, W1]), fmap2: (Tensor[B, C, H, W2]) feature maps.
        coords: (Tensor[B, 1 or 2, H, W1]) channel 0 = centre x in level-0 pixels.
        num_levels: L >= 1; radius: r >= 0; scale: None means 1/sqrt(C).

    Returns:
        (Tensor[B, L*K, H, W1]) in RAFT-Stereo's channel order. Differentiable in fmap1, fmap2
        and the x channel of coords; no volume-sized buffer in forward or backward.
    """
    _check_fmaps(fmap1, fmap2, num_levels)
    _check_coords(coords, fmap1.shape[0], fmap1.shape[2], fmap1.shape[3])
    _check_same(fmap1, coords, "fmap1", "coords")
    _check_int(radius, "radius", 0, _MAX_RADIUS)
    scale = _resolve_scale(scale, fmap1.shape[1])
    if use_reference(fmap1, fmap2, coords):
        return reference.corr1d_lookup_alt(fmap1, fmap2, coords, num_levels, radius, scale)
    return _ops.corr1d_lookup_alt(fmap1, fmap2, coords, num_levels, radius, scale)


@torch.library.register_fake("raft_msf::corr1d_lookup_alt")
def _corr1d_lookup_alt_fake(fmap1, fmap2, coords, num_levels, radius, scale):
    b, _, h, w1 = fmap1.shape
    return fmap1.new_empty(b, num_levels * (2 * radius + 1), h, w1)


@torch.library.register_fake("raft_msf::_corr1d_lookup_alt_backward")
def _corr1d_lookup_alt_backward_fake(grad, fmap1, fmap2, coords, num_levels, radius, scale, need1, need2, need_coords):
    return fmap1.new_empty(fmap1.shape), fmap2.new_empty(fmap2.shape), coords.new_empty(coords.shape)


def _corr1d_lookup_alt_setup(ctx, inputs, output):
    fmap1, fmap2, coords, num_levels, radius, scale = inputs
    # Both maps are needed for some gradient; saving inputs keeps references, not copies.
    ctx.save_for_backward(fmap1, fmap2, coords)
    ctx.args = (num_levels, radius, scale)


def _corr1d_lookup_alt_backward(ctx, grad):
    fmap1, fmap2, coords = ctx.saved_tensors
    num_levels, radius, scale = ctx.args
    need1, need2, need_coords = (bool(x) for x in ctx.needs_input_grad[:3])
    g1, g2, gc = _ops._corr1d_lookup_alt_backward(
        grad, fmap1, fmap2, coords, num_levels, radius, scale, need1, need2, need_coords
    )
    return (g1 if need1 else None), (g2 if need2 else None), (gc if need_coords else None), None, None, None


torch.library.register_autograd(
    "raft_msf::corr1d_lookup_alt", _corr1d_lookup_alt_backward, setup_context=_corr1d_lookup_alt_setup
)

for _name, _public in (("_corr1d_pyramid_backward", "corr1d_pyramid"), ("_corr1d_lookup_backward", "corr1d_lookup"),
                       ("_corr1d_lookup_alt_backward", "corr1d_lookup_alt"), ("_corr1d_block_backward", "CorrBlock1D")):
    register_first_order_only(_name, _public)


# --------------------------------------------------------------------------------------------
# RAFT-Stereo's blocks
# --------------------------------------------------------------------------------------------


@torch.library.register_fake("raft_msf::_corr1d_block_backward")
def _corr1d_block_backward_fake(grads, coords, fmap1, fmap2, num_levels, radius, scale, need1, need2):
    return fmap1.new_empty(fmap1.shape), fmap2.new_empty(fmap2.shape)


def _refuse_double_backward() -> None:
    if torch.is_grad_enabled():  # backward(create_graph=True)
        raise RuntimeError(
            "CorrBlock1D's deferred backward (fused_backward=True) does not support double backward "
            "(create_graph=True); no CorrBlock1D mode does"
        )


class _Block1DPyramidFn(torch.autograd.Function):
    """CorrBlock1D's pyramid: the levels (no autograd) plus a 0-dim token that every lookup takes.

    Autograd runs this backward only after the backwards of all lookups that consumed the token
    in this pass; there the collected output gradients become the fmap gradients in one pass
    (``_corr1d_block_backward``): no volume-sized gradient, no per-lookup level gradients.
    """

    @staticmethod
    def forward(ctx, fmap1, fmap2, num_levels, radius, scale, state):
        levels = list(_ops.corr1d_pyramid(fmap1, fmap2, num_levels, scale))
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
        g1, g2 = _ops._corr1d_block_backward(
            [g for g, _ in entries], [c for _, c in entries], fmap1, fmap2, num_levels, radius, scale, need1, need2
        )
        return (g1 if need1 else None), (g2 if need2 else None), None, None, None, None


class _Block1DLookupFn(torch.autograd.Function):
    """One CorrBlock1D lookup: forward from the pyramid; backward hands its output gradient to
    the block (see :class:`_Block1DPyramidFn`) and computes the coords gradient if asked."""

    @staticmethod
    def forward(ctx, token, coords, radius, state, *levels):
        ctx.save_for_backward(coords, *levels)
        ctx.radius = radius
        ctx.state = state
        return _ops.corr1d_lookup(list(levels), coords, radius)

    @staticmethod
    def backward(ctx, grad):
        _refuse_double_backward()
        coords, *levels = ctx.saved_tensors
        token_grad = gc = None
        if ctx.needs_input_grad[0]:
            ctx.state.entries.append((torch._C._current_graph_task_id(), grad, coords))
            token_grad = grad.new_zeros(())
        if ctx.needs_input_grad[1]:
            _, gc = _ops._corr1d_lookup_backward(grad, levels, coords, ctx.radius, False, True)
        return (token_grad, gc, None, None) + (None,) * len(levels)


def _upcast(t):
    # RAFT-Stereo casts the feature maps with .float() before building its block (reg and alt
    # paths); the kernels run float32/float64, so reduced-precision maps are upcast here.
    if isinstance(t, Tensor) and t.dtype in (torch.float16, torch.bfloat16):
        return t.float()
    return t


def _block_coords(coords, batch_hw, dtype) -> Tensor:
    if not isinstance(coords, Tensor):
        raise TypeError(f"coords must be a torch.Tensor, got {type(coords).__name__}")
    if not coords.is_floating_point():
        raise TypeError(f"coords must be a floating-point tensor, got {coords.dtype}")
    if coords.dim() == 4 and coords.shape[1] > 2:
        coords = coords[:, :1]  # RAFT-Stereo reads coords[:, :1] whatever follows
    coords = coords.to(dtype)
    _check_coords(coords, *batch_hw)
    return coords


class CorrBlock1D:
    """Drop-in for RAFT-Stereo's ``CorrBlock1D`` (core/corr.py, ``--corr_implementation reg``).

    Args:
        fmap1, fmap2: (Tensor[B, C, H, W1]), (Tensor[B, C, H, W2]) left and right features
            (float16/bfloat16 maps are upcast to float32, as RAFT-Stereo does before the block).
        num_levels: L (RAFT-Stereo: 4); radius: r (RAFT-Stereo: 4); scale: None means 1/sqrt(C).
        fused_backward: ``True`` (default): deferred one-pass backward; each lookup's backward
            only hands its output gradient to the block, and after the last one a single kernel
            turns all of them into fmap gradients, one image row at a time (the lookups' lattice
            gradients un-pooled into a (W1, W2) tile, then two GEMMs); no volume-sized gradient.
            ``False``: RAFT-Stereo's graph (dense level gradients summed by autograd, then the
            pyramid backward). Same gradients up to rounding; both deterministic. Neither
            supports double backward (``create_graph=True`` through a lookup).

    ``block(coords)``: coords (Tensor[B, 2, H, W1]) as RAFT-Stereo passes them (channel 0 = x in
    level-0 pixels; only ``coords[:, :1]`` is read, any dtype) -> (Tensor[B, L*K, H, W1]) float32,
    K = 2r + 1, channel l*K + a = level l at x/2^l + a - r, zero outside the row, finite for
    NaN/Inf/far centres and width-1 levels. Gradients to fmap1, fmap2 and coords (x channel).
    ``block.out_channels`` is L*K; ``block.corr_pyramid`` holds the levels as RAFT-Stereo's
    (B*H*W1, 1, 1, W2 >> l) views. RAFT-Stereo builds (and needs the width for) one more pooled
    level that it never reads; it is not built here, so W2 >= 2^(L-1) suffices.

    >>> import torch
    >>> f1, f2 = torch.randn(2, 16, 4, 24), torch.randn(2, 16, 4, 24)
    >>> block = CorrBlock1D(f1, f2)
    >>> ys, xs = torch.meshgrid(torch.arange(4.), torch.arange(24.), indexing="ij")
    >>> block(torch.stack([xs, ys])[None].repeat(2, 1, 1, 1)).shape
    torch.Size([2, 36, 4, 24])
    """

    def __init__(
        self,
        fmap1: Tensor,
        fmap2: Tensor,
        num_levels: int = 4,
        radius: int = 4,
        scale: Optional[float] = None,
        *,
        fused_backward: bool = True,
    ):
        fmap1, fmap2 = _upcast(fmap1), _upcast(fmap2)
        _check_fmaps(fmap1, fmap2, num_levels)
        _check_int(radius, "radius", 0, _MAX_RADIUS)
        if fused_backward not in (True, False):
            raise ValueError(f"fused_backward must be True or False, got {fused_backward!r}")
        self.num_levels = num_levels
        self.radius = radius
        self.out_channels = num_levels * (2 * radius + 1)
        self.scale = _resolve_scale(scale, fmap1.shape[1])
        self._dtype = fmap1.dtype
        self._batch_hw = (fmap1.shape[0], fmap1.shape[2], fmap1.shape[3])
        needs_grad = torch.is_grad_enabled() and (fmap1.requires_grad or fmap2.requires_grad)
        self._deferred = bool(fused_backward) and needs_grad and not use_reference(fmap1, fmap2)
        if self._deferred:
            self._fmaps = (fmap1, fmap2)
            self._state = _DeferredGrads()
            self._token, *levels = _Block1DPyramidFn.apply(fmap1, fmap2, num_levels, radius, self.scale, self._state)
        else:
            levels = corr1d_pyramid(fmap1, fmap2, num_levels, self.scale)
        self._levels = levels
        self._reference_levels: Optional[List[Tensor]] = None
        self.corr_pyramid = [level.view(level.shape[0], 1, 1, level.shape[1]) for level in levels]

    def __call__(self, coords: Tensor) -> Tensor:
        coords = _block_coords(coords, self._batch_hw, self._dtype)
        if not self._deferred:
            return corr1d_lookup(self._levels, coords, self.radius).float()
        if use_reference(coords):
            # Reference forced after the block was built: a differentiable reference pyramid,
            # built once, keeps the fmap gradients.
            if self._reference_levels is None:
                self._reference_levels = reference.corr1d_pyramid(*self._fmaps, self.num_levels, self.scale)
            return reference.corr1d_lookup(self._reference_levels, coords, self.radius).float()
        if not torch.is_grad_enabled():
            return _ops.corr1d_lookup(self._levels, coords, self.radius).float()
        out = _Block1DLookupFn.apply(self._token, coords, self.radius, self._state, *self._levels)
        return out.float()


class AlternateCorrBlock1D:
    """Twin of :class:`CorrBlock1D` that never stores the volume (RAFT-Stereo's "alt").

    Same arguments, output and gradients as :class:`CorrBlock1D`; each call runs
    :func:`corr1d_lookup_alt` (the volume one image row at a time, never all of it: about the
    cost of a build per call, for O(threads * W1 * W2) extra memory). RAFT-Stereo's ``PytorchAlternateCorrBlock1D`` samples fmap2 at
    the y of coords, which its model keeps at the pixel's own row; this block always uses the
    pixel's own row (as ``CorrBlock1D`` does) and ignores y.
    """

    def __init__(self, fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None):
        fmap1, fmap2 = _upcast(fmap1), _upcast(fmap2)
        _check_fmaps(fmap1, fmap2, num_levels)
        _check_int(radius, "radius", 0, _MAX_RADIUS)
        self.num_levels = num_levels
        self.radius = radius
        self.out_channels = num_levels * (2 * radius + 1)
        self.scale = _resolve_scale(scale, fmap1.shape[1])
        self.fmap1, self.fmap2 = fmap1, fmap2

    def __call__(self, coords: Tensor) -> Tensor:
        coords = _block_coords(coords, (self.fmap1.shape[0], self.fmap1.shape[2], self.fmap1.shape[3]), self.fmap1.dtype)
        return corr1d_lookup_alt(self.fmap1, self.fmap2, coords, self.num_levels, self.radius, self.scale).float()
