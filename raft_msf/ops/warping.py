"""3-D projection, warping and splatting ops: C++ CPU kernels with autograd, reference elsewhere.

Four public functions, with the semantics of :mod:`raft_msf.ops.reference` (the written
specification and the oracle of the tests):

* :func:`project_scene_flow` -- where each pixel goes under disparity + scene flow;
* :func:`bilinear_sample` -- zero-padded bilinear sampling at pixel coordinates, with a mask;
* :func:`warp_by_scene_flow` -- the two above fused in one pass (no coordinate tensor);
* :func:`forward_splat` -- bilinear forward splatting (the disocclusion masks of the loss).

CPU tensors run the ``torch.ops.raft_msf`` kernels (float32 / float64), which have fake (meta)
implementations for ``torch.compile`` / ``opcheck`` and autograd through registered ``_<op>_backward``
ops. Other devices, or the forced reference mode (:mod:`raft_msf.ops._dispatch`), run the reference,
differentiated by torch autograd. Kernel gradients are first order only: a double backward raises.

Determinism: forward passes and the gradients owned by one output pixel are computed pixel by pixel.
The scatters (the image gradient of sampling / warping, the splat forward) accumulate per chunk and
add the chunks in a fixed order (each chunk's scratch plane is zeroed and added only over the
rows its points can touch). The chunks are cut by the problem size alone, never by the thread
count, so every output and gradient has the same bits on any ``torch.get_num_threads()``.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

from ..geometry import KITTI_BASELINE_M, MAX_DEPTH_M, MIN_DEPTH_M
from . import reference
from ._autograd import register_first_order_only
from ._dispatch import use_reference

__all__ = ["project_scene_flow", "bilinear_sample", "warp_by_scene_flow", "forward_splat"]

_ops = torch.ops.raft_msf


# ------------------------------------------------------------------------------------------------
# Argument checks of the reference path (the kernels check the same things in C++, with the same
# wording; the data-dependent focal-length / invertibility check of K runs in the kernels only).
# ------------------------------------------------------------------------------------------------


def _fail(message: str) -> None:
    raise RuntimeError(message)


def _check_rank(t: Tensor, name: str, layout: str) -> None:
    if t.dim() != len(layout.strip("()").split(",")):
        _fail(f"{name} must be a {len(layout.strip('()').split(','))}-D {layout} tensor, got {t.dim()}-D with shape {tuple(t.shape)}")


def _check_floating(t: Tensor, name: str) -> None:
    if t.dtype not in (torch.float32, torch.float64):
        _fail(f"{name} must be float32 or float64, got {t.dtype}")


def _check_same(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    if a.dtype != b.dtype:
        _fail(f"{name_a} and {name_b} must have the same dtype, got {a.dtype} and {b.dtype}")
    if a.device != b.device:
        _fail(f"{name_a} and {name_b} must be on the same device, got {a.device} and {b.device}")


def _check_batch(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    if a.shape[0] != b.shape[0]:
        _fail(f"{name_a} and {name_b} must have the same batch size, got {a.shape[0]} and {b.shape[0]} "
              f"(shapes {tuple(a.shape)} and {tuple(b.shape)})")


def _check_channels(t: Tensor, expected: int, name: str, what: str = "channels (dim 1)") -> None:
    if t.shape[1] != expected:
        _fail(f"{name} must have {what} = {expected}, got {t.shape[1]} (shape {tuple(t.shape)})")


def _check_depth_args(baseline: float, min_depth: float, max_depth: float) -> None:
    finite = lambda x: x == x and abs(x) != float("inf")  # noqa: E731
    if not (finite(baseline) and baseline > 0):
        _fail(f"baseline must be a positive finite number (metres), got {baseline}")
    if not (finite(min_depth) and min_depth > 0):
        _fail(f"min_depth must be a positive finite number (metres), got {min_depth}")
    if not (finite(max_depth) and max_depth > min_depth):
        _fail(f"max_depth must be finite and greater than min_depth = {min_depth}, got {max_depth}")


def _check_geometry(disp: Tensor, sf: Tensor, K: Tensor, baseline: float, min_depth: float, max_depth: float) -> None:
    _check_rank(disp, "disp", "(B, 1, H, W)")
    _check_rank(sf, "sf", "(B, 3, H, W)")
    _check_rank(K, "K", "(B, 3, 3)")
    _check_channels(disp, 1, "disp")
    _check_channels(sf, 3, "sf")
    if tuple(K.shape[1:]) != (3, 3):
        _fail(f"K must be a (B, 3, 3) intrinsics tensor, got shape {tuple(K.shape)}")
    _check_batch(disp, sf, "disp", "sf")
    _check_batch(disp, K, "disp", "K")
    if disp.shape[2:] != sf.shape[2:]:
        _fail(f"disp and sf must have the same spatial size (H, W), got shapes {tuple(disp.shape)} and {tuple(sf.shape)}")
    _check_floating(disp, "disp")
    _check_same(disp, sf, "disp", "sf")
    _check_same(disp, K, "disp", "K")
    _check_depth_args(baseline, min_depth, max_depth)


def _check_sample(image: Tensor, coords: Tensor) -> None:
    _check_rank(image, "image", "(B, C, H, W)")
    _check_floating(image, "image")
    _check_rank(coords, "coords", "(B, 2, Ho, Wo)")
    _check_channels(coords, 2, "coords", "channels (dim 1, x then y)")
    if coords.shape[0] != image.shape[0]:
        _fail(f"image and coords must have the same batch size, got {image.shape[0]} and {coords.shape[0]} "
              f"(coords shape {tuple(coords.shape)})")
    _check_floating(coords, "coords")
    _check_same(image, coords, "image", "coords")


def _check_image(image: Tensor, disp: Tensor) -> None:
    _check_rank(image, "image", "(B, C, H, W)")
    if image.shape[0] != disp.shape[0]:
        _fail(f"image and disp must have the same batch size, got {image.shape[0]} and {disp.shape[0]} "
              f"(shapes {tuple(image.shape)} and {tuple(disp.shape)})")
    _check_same(image, disp, "image", "disp")


def _check_splat(flow: Tensor, values: Optional[Tensor]) -> None:
    _check_rank(flow, "flow", "(B, 2, H, W)")
    _check_channels(flow, 2, "flow", "channels (dim 1, x then y)")
    _check_floating(flow, "flow")
    if values is not None:
        _check_rank(values, "values", "(B, C, H, W)")
        if values.shape[0] != flow.shape[0] or values.shape[2:] != flow.shape[2:]:
            _fail(f"values must have flow's batch size and spatial size ({flow.shape[0]}, C, {flow.shape[2]}, "
                  f"{flow.shape[3]}), got shape {tuple(values.shape)}")
        _check_same(values, flow, "values", "flow")


# ------------------------------------------------------------------------------------------------
# Fake (meta) implementations: shapes only, contiguous outputs as the kernels return.
# ------------------------------------------------------------------------------------------------


@torch.library.register_fake("raft_msf::project_scene_flow")
def _project_scene_flow_fake(disp, sf, K, baseline=KITTI_BASELINE_M, min_depth=MIN_DEPTH_M, max_depth=MAX_DEPTH_M):
    torch._check(disp.dim() == 4 and sf.dim() == 4 and K.dim() == 3, lambda: "disp, sf, K must be 4-D, 4-D, 3-D")
    b, _, h, w = disp.shape
    return disp.new_empty(b, 2, h, w), disp.new_empty(b, 2, h, w)


@torch.library.register_fake("raft_msf::_project_scene_flow_backward")
def _project_scene_flow_backward_fake(grad_coords, disp, sf, K, baseline, min_depth, max_depth):
    return disp.new_empty(disp.shape), sf.new_empty(sf.shape)


@torch.library.register_fake("raft_msf::bilinear_sample")
def _bilinear_sample_fake(image, coords):
    torch._check(image.dim() == 4 and coords.dim() == 4, lambda: "image and coords must be 4-D")
    b, c = image.shape[:2]
    ho, wo = coords.shape[2:]
    return image.new_empty(b, c, ho, wo), image.new_empty(b, 1, ho, wo)


@torch.library.register_fake("raft_msf::_bilinear_sample_backward")
def _bilinear_sample_backward_fake(grad_samples, image, coords, height, width, image_grad, coords_grad):
    b, c = grad_samples.shape[:2]
    grad_image = grad_samples.new_empty(b, c, height, width) if image_grad else grad_samples.new_empty(0)
    grad_coords = coords.new_empty(coords.shape) if coords_grad else grad_samples.new_empty(0)
    return grad_image, grad_coords


@torch.library.register_fake("raft_msf::warp_by_scene_flow")
def _warp_by_scene_flow_fake(image, disp, sf, K, baseline=KITTI_BASELINE_M, min_depth=MIN_DEPTH_M,
                             max_depth=MAX_DEPTH_M):
    torch._check(image.dim() == 4 and disp.dim() == 4, lambda: "image and disp must be 4-D")
    b, _, h, w = disp.shape
    return disp.new_empty(b, image.shape[1], h, w), disp.new_empty(b, 1, h, w)


@torch.library.register_fake("raft_msf::_warp_by_scene_flow_backward")
def _warp_by_scene_flow_backward_fake(grad_warped, image, disp, sf, K, height, width, baseline, min_depth, max_depth,
                                      image_grad, geometry_grad):
    b, c = grad_warped.shape[:2]
    grad_image = disp.new_empty(b, c, height, width) if image_grad else disp.new_empty(0)
    grad_disp = disp.new_empty(disp.shape) if geometry_grad else disp.new_empty(0)
    grad_sf = disp.new_empty(sf.shape) if geometry_grad else disp.new_empty(0)
    return grad_image, grad_disp, grad_sf


@torch.library.register_fake("raft_msf::forward_splat")
def _forward_splat_fake(flow, values=None):
    torch._check(flow.dim() == 4, lambda: "flow must be 4-D")
    b, _, h, w = flow.shape
    c = 1 if values is None else values.shape[1]
    return flow.new_empty(b, c, h, w)


@torch.library.register_fake("raft_msf::_forward_splat_backward")
def _forward_splat_backward_fake(grad_out, flow, values, flow_grad, values_grad):
    grad_flow = flow.new_empty(flow.shape) if flow_grad else flow.new_empty(0)
    grad_values = flow.new_empty(grad_out.shape) if values_grad else flow.new_empty(0)
    return grad_flow, grad_values


# ------------------------------------------------------------------------------------------------
# Autograd: setup_context saves only what the requested gradients need.
# ------------------------------------------------------------------------------------------------


def _sum_grads(grads: Sequence[Optional[Tensor]]) -> Optional[Tensor]:
    total = None
    for g in grads:
        if g is not None:
            total = g if total is None else total + g
    return total


def _k_not_differentiable(op: str) -> RuntimeError:
    return RuntimeError(
        f"{op}: K is not differentiable (it requires grad here); gradients go to disp and sf"
        f"{' and image' if op == 'warp_by_scene_flow' else ''} only: pass K.detach()"
    )


def _refuse_k_grad(K: Tensor, op: str) -> None:
    """Both paths refuse a K that requires grad (the kernels have no K gradient; the reference would)."""
    if isinstance(K, Tensor) and K.requires_grad and torch.is_grad_enabled():
        raise _k_not_differentiable(op)


def _project_setup_context(ctx, inputs, output):
    disp, sf, K, baseline, min_depth, max_depth = inputs
    ctx.depth_args = (baseline, min_depth, max_depth)
    if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
        ctx.save_for_backward(disp, sf, K)


def _project_backward(ctx, grad_coords, grad_flow):
    if ctx.needs_input_grad[2]:
        raise _k_not_differentiable("project_scene_flow")
    disp, sf, K = ctx.saved_tensors
    grad = _sum_grads((grad_coords, grad_flow))  # flow = coords - p, so both reach coords
    if grad is None:
        return None, None, None, None, None, None
    grad_disp, grad_sf = _ops._project_scene_flow_backward(grad, disp, sf, K, *ctx.depth_args)
    return (grad_disp if ctx.needs_input_grad[0] else None, grad_sf if ctx.needs_input_grad[1] else None,
            None, None, None, None)


torch.library.register_autograd("raft_msf::project_scene_flow", _project_backward,
                                setup_context=_project_setup_context)


def _sample_setup_context(ctx, inputs, output):
    image, coords = inputs
    ctx.mark_non_differentiable(output[1])  # the mask
    ctx.image_size = tuple(image.shape[2:])
    ctx.image_grad, ctx.coords_grad = bool(ctx.needs_input_grad[0]), bool(ctx.needs_input_grad[1])
    if ctx.coords_grad:
        ctx.save_for_backward(image, coords)
    elif ctx.image_grad:
        ctx.save_for_backward(None, coords)


def _sample_backward(ctx, grad_samples, grad_mask):
    image, coords = ctx.saved_tensors
    if grad_samples is None:
        return None, None
    height, width = ctx.image_size
    grad_image, grad_coords = _ops._bilinear_sample_backward(grad_samples, image, coords, height, width,
                                                             ctx.image_grad, ctx.coords_grad)
    return grad_image if ctx.image_grad else None, grad_coords if ctx.coords_grad else None


torch.library.register_autograd("raft_msf::bilinear_sample", _sample_backward, setup_context=_sample_setup_context)


def _warp_setup_context(ctx, inputs, output):
    image, disp, sf, K, baseline, min_depth, max_depth = inputs
    ctx.mark_non_differentiable(output[1])  # the mask
    ctx.depth_args = (baseline, min_depth, max_depth)
    ctx.image_size = tuple(image.shape[2:])
    ctx.image_grad = bool(ctx.needs_input_grad[0])
    ctx.geometry_grad = bool(ctx.needs_input_grad[1] or ctx.needs_input_grad[2])
    ctx.save_for_backward(image if ctx.geometry_grad else None, disp, sf, K)


def _warp_backward(ctx, grad_warped, grad_mask):
    if ctx.needs_input_grad[3]:
        raise _k_not_differentiable("warp_by_scene_flow")
    image, disp, sf, K = ctx.saved_tensors
    if grad_warped is None:
        return None, None, None, None, None, None, None
    height, width = ctx.image_size
    grad_image, grad_disp, grad_sf = _ops._warp_by_scene_flow_backward(
        grad_warped, image, disp, sf, K, height, width, *ctx.depth_args, ctx.image_grad, ctx.geometry_grad)
    return (grad_image if ctx.image_grad else None,
            grad_disp if ctx.needs_input_grad[1] else None,
            grad_sf if ctx.needs_input_grad[2] else None,
            None, None, None, None)


torch.library.register_autograd("raft_msf::warp_by_scene_flow", _warp_backward, setup_context=_warp_setup_context)


def _splat_setup_context(ctx, inputs, output):
    flow, values = inputs
    ctx.flow_grad = bool(ctx.needs_input_grad[0])
    ctx.values_grad = bool(values is not None and ctx.needs_input_grad[1])
    ctx.save_for_backward(flow, values if ctx.flow_grad else None)


def _splat_backward(ctx, grad_out):
    flow, values = ctx.saved_tensors  # values only when the flow gradient needs them (None = ones)
    if grad_out is None:
        return None, None
    grad_flow, grad_values = _ops._forward_splat_backward(grad_out, flow, values, ctx.flow_grad, ctx.values_grad)
    return grad_flow if ctx.flow_grad else None, grad_values if ctx.values_grad else None


torch.library.register_autograd("raft_msf::forward_splat", _splat_backward, setup_context=_splat_setup_context)


for _name in ("project_scene_flow", "bilinear_sample", "warp_by_scene_flow", "forward_splat"):
    register_first_order_only(f"_{_name}_backward", _name)


# ------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------


def project_scene_flow(
    disp: Tensor,
    sf: Tensor,
    K: Tensor,
    baseline: float = KITTI_BASELINE_M,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
) -> Tuple[Tensor, Tensor]:
    r"""Where each pixel goes under scene flow: :math:`p' = \pi(K (Z(d) K^{-1} \tilde p + s))`.

    Args:
        disp (Tensor[B, 1, H, W]): disparity as a fraction of the width W (pixels = disp * W).
        sf (Tensor[B, 3, H, W]): scene flow in metres, camera frame of the source image.
        K (Tensor[B, 3, 3]): intrinsics of this H x W grid, same dtype as disp, f_x, f_y > 0.
        baseline: stereo baseline b in metres (> 0; KITTI 0.54).
        min_depth, max_depth: Z = f_x b / (d W + 1e-8) is clamped to [min_depth, max_depth] metres.

    Returns:
        coords (Tensor[B, 2, H, W]): p' in pixels, x first (the lookup / warping coordinates);
        the projection divides by max(z', min_depth), so points behind the camera land far away.
        flow (Tensor[B, 2, H, W]): the induced optical flow p' - p in pixels.

    Differentiable in disp and sf (exactly zero where a clamp is active, finite everywhere); K is
    not differentiable: a K that requires grad (with grad mode on) raises a RuntimeError on every
    path, so the kernels and the reference behave alike.

    Example:
        >>> disp = torch.full((1, 1, 4, 6), 0.05); sf = torch.zeros(1, 3, 4, 6)
        >>> K = torch.tensor([[[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]]])
        >>> coords, flow = project_scene_flow(disp, sf, K)
        >>> coords.shape, float(flow.abs().max()) < 1e-4
        (torch.Size([1, 2, 4, 6]), True)
    """
    _refuse_k_grad(K, "project_scene_flow")
    if use_reference(disp, sf, K):
        _check_geometry(disp, sf, K, baseline, min_depth, max_depth)
        return reference.project_scene_flow(disp, sf, K, baseline, min_depth, max_depth)
    coords, flow = _ops.project_scene_flow(disp, sf, K, float(baseline), float(min_depth), float(max_depth))
    return coords, flow


def bilinear_sample(image: Tensor, coords: Tensor) -> Tuple[Tensor, Tensor]:
    """Sample ``image`` at pixel coordinates, bilinear with zero padding.

    Args:
        image (Tensor[B, C, H, W]): map to sample (float32 / float64).
        coords (Tensor[B, 2, Ho, Wo]): points in pixels of ``image``, x (column) first, pixel
            centres at integers (align_corners=True semantics); any values (NaN, Inf, far outside).

    Returns:
        samples (Tensor[B, C, Ho, Wo]): zero outside the map and at non-finite points;
        mask (Tensor[B, 1, Ho, Wo]): 1 where the point is finite and inside [0, W-1] x [0, H-1],
        else 0, in image's dtype, not differentiable.

    Differentiable in image and coords (the bilinear weights' derivative; one-sided at integers).

    Example:
        >>> image = torch.arange(12.0).view(1, 1, 3, 4)
        >>> coords = torch.tensor([0.5, 1.0]).view(1, 2, 1, 1)
        >>> samples, mask = bilinear_sample(image, coords)
        >>> samples.shape, samples.item(), mask.item()
        (torch.Size([1, 1, 1, 1]), 4.5, 1.0)
    """
    if use_reference(image, coords):
        _check_sample(image, coords)
        return reference.bilinear_sample(image, coords)
    samples, mask = _ops.bilinear_sample(image, coords)
    return samples, mask


def warp_by_scene_flow(
    image: Tensor,
    disp: Tensor,
    sf: Tensor,
    K: Tensor,
    baseline: float = KITTI_BASELINE_M,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
) -> Tuple[Tensor, Tensor]:
    """Warp ``image``, a map of the target frame, to the source frame through disparity + scene flow.

    Equal to ``bilinear_sample(image, project_scene_flow(disp, sf, K, ...)[0])``, computed in one
    pass on the CPU (the coordinates are never stored).

    Args:
        image (Tensor[B, C, Hi, Wi]): map to sample (an image or any feature map; normally Hi, Wi = H, W).
        disp (Tensor[B, 1, H, W]), sf (Tensor[B, 3, H, W]), K (Tensor[B, 3, 3]), baseline,
            min_depth, max_depth: as in :func:`project_scene_flow`; one dtype for all tensors.

    Returns:
        warped (Tensor[B, C, H, W]) and mask (Tensor[B, 1, H, W]) as :func:`bilinear_sample` gives.

    Differentiable in image, disp and sf; K is not differentiable (as in :func:`project_scene_flow`).

    Example:
        >>> image = torch.rand(1, 3, 4, 6); disp = torch.full((1, 1, 4, 6), 0.05)
        >>> K = torch.tensor([[[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]]])
        >>> warped, mask = warp_by_scene_flow(image, disp, torch.zeros(1, 3, 4, 6), K)
        >>> warped.shape, mask.shape
        (torch.Size([1, 3, 4, 6]), torch.Size([1, 1, 4, 6]))
    """
    _refuse_k_grad(K, "warp_by_scene_flow")
    if use_reference(image, disp, sf, K):
        _check_geometry(disp, sf, K, baseline, min_depth, max_depth)
        _check_image(image, disp)
        return reference.warp_by_scene_flow(image, disp, sf, K, baseline, min_depth, max_depth)
    warped, mask = _ops.warp_by_scene_flow(image, disp, sf, K, float(baseline), float(min_depth), float(max_depth))
    return warped, mask


def forward_splat(flow: Tensor, values: Optional[Tensor] = None) -> Tensor:
    """Bilinear forward splatting: every pixel p adds values[p] to the 4 pixels around p + flow[p].

    Args:
        flow (Tensor[B, 2, H, W]): displacement in pixels, x first (float32 / float64).
        values (Tensor[B, C, H, W] or None): what to splat, flow's dtype; None splats ones (C = 1).

    Returns:
        Tensor[B, C, H, W]: the summed bilinear contributions; targets outside the map and
        non-finite flow vectors are dropped. Deterministic (see the module docstring).

    Differentiable in flow and values (both gradients are gathers, owned per source pixel).
    The loss uses it under ``torch.no_grad()`` for occlusion masks.

    Example:
        >>> forward_splat(torch.zeros(1, 2, 2, 3)).flatten().tolist()
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    if use_reference(flow, *(() if values is None else (values,))):
        _check_splat(flow, values)
        return reference.forward_splat(flow, values)
    return _ops.forward_splat(flow, values)
