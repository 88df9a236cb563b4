"""Pure-PyTorch reference implementations of every raft_msf op.

These functions are the written semantics of the ops, the oracle of the tests and the path
taken for non-CPU tensors (or everywhere with ``RAFT_MSF_REFERENCE=1``). They follow RAFT
(princeton-vl/RAFT core/corr.py) on purpose:

* the volume is scaled by ``1/sqrt(C)`` unless a scale is given (RAFT-3D uses 1/16);
* levels are 2x2 average pools of the volume over the target dims, floor on odd sizes;
* sampling is bilinear with align_corners=True pixel semantics (pixel centres at integer
  coordinates, x first) and zeros outside the map;
* the lookup output is level-major and, inside a level, the x-offset varies slowest and the
  y-offset fastest (RAFT's meshgrid(dy, dx) quirk, RAFT #192), so RAFT weights keep working.

Sampling is written in pixel units instead of RAFT's normalise/grid_sample round trip, so a
level of size 1 gives finite values (RAFT divides by W - 1 = 0 there) and NaN or infinite
coordinates sample zeros.
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "bilinear_sample",
    "corr_pyramid",
    "corr_lookup",
    "corr_lookup_alt",
    "project_scene_flow",
    "warp_by_scene_flow",
    "forward_splat",
]

# Coordinates are clamped to this margin outside the map before the integer cast: any tap
# further out has zero weight anyway, and the clamp keeps huge values from overflowing int64.
_OUTSIDE_MARGIN = 2.0


def _sample_flat(flat: Tensor, height: int, width: int, x: Tensor, y: Tensor) -> Tensor:
    """Bilinear zero-padded sampling of ``flat`` (N, C, H*W) at pixel points x, y (N, P) -> (N, C, P)."""
    n, c, _ = flat.shape
    finite = torch.isfinite(x) & torch.isfinite(y)
    x = torch.where(finite, x, torch.full_like(x, -_OUTSIDE_MARGIN)).clamp(-_OUTSIDE_MARGIN, width + _OUTSIDE_MARGIN)
    y = torch.where(finite, y, torch.full_like(y, -_OUTSIDE_MARGIN)).clamp(-_OUTSIDE_MARGIN, height + _OUTSIDE_MARGIN)
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    wx1 = x - x0
    wy1 = y - y0
    out = flat.new_zeros(n, c, x.shape[1])
    for dx, wx in ((0, 1 - wx1), (1, wx1)):
        for dy, wy in ((0, 1 - wy1), (1, wy1)):
            xi = x0 + dx
            yi = y0 + dy
            inside = (xi >= 0) & (xi <= width - 1) & (yi >= 0) & (yi <= height - 1)
            index = (yi.clamp(0, height - 1) * width + xi.clamp(0, width - 1)).long()
            taps = flat.gather(2, index.unsqueeze(1).expand(n, c, index.shape[1]))
            # A tap outside the map is dropped, not multiplied by a zero weight: the clamped index
            # reads a border pixel, and an Inf there would give Inf * 0 = NaN (value and gradient).
            taps = torch.where(inside.unsqueeze(1), taps, taps.new_zeros(()))
            out = out + taps * (wx * wy * inside).unsqueeze(1)
    return out


def bilinear_sample(image: Tensor, coords: Tensor) -> Tuple[Tensor, Tensor]:
    """Sample ``image`` at pixel coordinates with zero padding.

    Args:
        image: (B, C, H, W) map to sample.
        coords: (B, 2, Ho, Wo) sample points in pixels of ``image``, x (column) first.

    Returns:
        samples (B, C, Ho, Wo): bilinear, align_corners=True pixel semantics, zero outside;
        mask (B, 1, Ho, Wo): 1 where the point is finite and inside [0, W-1] x [0, H-1]
        (all four taps inside), else 0; same dtype as ``image``, no gradient.
    """
    b, c, h, w = image.shape
    ho, wo = coords.shape[-2:]
    x = coords[:, 0].reshape(b, ho * wo)
    y = coords[:, 1].reshape(b, ho * wo)
    samples = _sample_flat(image.reshape(b, c, h * w), h, w, x, y).view(b, c, ho, wo)
    with torch.no_grad():
        mask = torch.isfinite(x) & torch.isfinite(y) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    return samples, mask.view(b, 1, ho, wo).to(image.dtype)


def corr_pyramid(fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, scale: Optional[float] = None) -> List[Tensor]:
    """All-pairs correlation volume and its pooled levels.

    Args:
        fmap1: (B, C, H1, W1) source features.
        fmap2: (B, C, H2, W2) target features.
        num_levels: number of levels L (>= 1).
        scale: factor applied to the dot products; ``None`` means 1/sqrt(C).

    Returns:
        L tensors, level l of shape (B*H1*W1, H2 >> l, W2 >> l): the volume
        corr[b, i, j] = scale * <fmap1[b, :, i], fmap2[b, :, j]> (i a source pixel in row-major
        order), average-pooled 2x2 (floor) over the target dims l times.
    """
    b, c, h1, w1 = fmap1.shape
    h2, w2 = fmap2.shape[-2:]
    if scale is None:
        scale = 1.0 / math.sqrt(c)
    corr = torch.matmul(fmap1.reshape(b, c, h1 * w1).transpose(1, 2), fmap2.reshape(b, c, h2 * w2)) * scale
    corr = corr.reshape(b * h1 * w1, 1, h2, w2)
    levels = [corr]
    for _ in range(1, num_levels):
        corr = F.avg_pool2d(corr, 2, stride=2)
        levels.append(corr)
    return [level.squeeze(1) for level in levels]


def _window_offsets(radius: int, like: Tensor) -> Tuple[Tensor, Tensor]:
    """Offsets (K*K,) of the lookup window in RAFT's order: x-offset slowest, y-offset fastest."""
    k = 2 * radius + 1
    d = torch.arange(-radius, radius + 1, dtype=like.dtype, device=like.device)
    offset_x = d.view(k, 1).expand(k, k).reshape(-1)
    offset_y = d.view(1, k).expand(k, k).reshape(-1)
    return offset_x, offset_y


def corr_lookup(pyramid: List[Tensor], coords: Tensor, radius: int) -> Tensor:
    """Radius-r bilinear lookup in every level of a correlation pyramid.

    Args:
        pyramid: L tensors (B*H1*W1, H2 >> l, W2 >> l) from :func:`corr_pyramid`.
        coords: (B, 2, H1, W1) lookup centres in level-0 pixels of the target grid, x first.
        radius: r >= 0; the window is K x K with K = 2r + 1.

    Returns:
        (B, L*K*K, H1, W1). Channel l*K*K + a*K + b holds level l sampled at
        (x / 2^l + a - r, y / 2^l + b - r): level-major, x-offset a slowest, y-offset b fastest.
    """
    b, _, h1, w1 = coords.shape
    n = b * h1 * w1
    offset_x, offset_y = _window_offsets(radius, coords)
    centre_x = coords[:, 0].reshape(n, 1)
    centre_y = coords[:, 1].reshape(n, 1)
    out = []
    for level, corr in enumerate(pyramid):
        h2, w2 = corr.shape[-2:]
        x = centre_x / 2**level + offset_x
        y = centre_y / 2**level + offset_y
        sampled = _sample_flat(corr.reshape(n, 1, h2 * w2), h2, w2, x, y)
        out.append(sampled.view(b, h1, w1, offset_x.numel()))  # explicit K*K: -1 fails for B = 0
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()


def corr_lookup_alt(
    fmap1: Tensor, fmap2: Tensor, coords: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None
) -> Tensor:
    """The on-the-fly lookup: by definition equal to ``corr_lookup(corr_pyramid(...), coords, radius)``.

    Correlation is linear in fmap2, so pooling the volume over the target dims equals
    correlating with the average-pooled fmap2; the kernel uses that, the reference does not.
    """
    return corr_lookup(corr_pyramid(fmap1, fmap2, num_levels, scale), coords, radius)


def _pixel_grid(b: int, h: int, w: int, like: Tensor) -> Tensor:
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=like.dtype, device=like.device),
        torch.arange(w, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([xs, ys, torch.ones_like(xs)], dim=0).reshape(1, 3, h * w).expand(b, 3, h * w)


def project_scene_flow(
    disp: Tensor,
    sf: Tensor,
    K: Tensor,
    baseline: float = 0.54,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> Tuple[Tensor, Tensor]:
    """Where each pixel goes under scene flow: p' = pi(K (Z(d) K^-1 p~ + s)).

    Args:
        disp: (B, 1, H, W) disparity as a fraction of the image width W.
        sf: (B, 3, H, W) scene flow in metres, camera frame of the source image.
        K: (B, 3, 3) intrinsics of this H x W grid.
        baseline: stereo baseline b in metres (KITTI: 0.54).
        min_depth, max_depth: depth Z = f_x b / (d W) is clamped to this range (metres).

    Returns:
        coords (B, 2, H, W): p' in pixels, x first (the lookup coordinates);
        flow (B, 2, H, W): the induced optical flow p' - p.
        The projection divides by max(z', min_depth), so points that end behind the camera
        project far away (finite) instead of to inf/NaN.
    """
    b, _, h, w = disp.shape
    fx = K[:, 0, 0].view(b, 1, 1)
    denom = disp.reshape(b, 1, h * w) * w + 1e-8
    raw = fx * baseline / denom
    # Where the depth clamp is active (or raw is NaN) the gradient is exactly zero: the division is
    # differentiated only where the clamp lets it through, since d raw / d denom = -raw / denom is
    # Inf or NaN at denom = 0 and 0 * Inf would leak NaN.
    active = (raw >= min_depth) & (raw <= max_depth)
    depth = torch.where(active, fx * baseline / torch.where(active, denom, torch.ones_like(denom)),
                        raw.detach().clamp(min_depth, max_depth))
    pixels = _pixel_grid(b, h, w, disp)
    points = depth * torch.linalg.solve(K, pixels) + sf.reshape(b, 3, h * w)
    projected = torch.bmm(K, points)
    coords = projected[:, :2] / projected[:, 2:3].clamp(min=min_depth)
    coords = coords.view(b, 2, h, w)
    return coords, coords - pixels[:, :2].reshape(b, 2, h, w)


def warp_by_scene_flow(
    image: Tensor,
    disp: Tensor,
    sf: Tensor,
    K: Tensor,
    baseline: float = 0.54,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
) -> Tuple[Tensor, Tensor]:
    """Sample ``image`` (B, C, H, W), a map of the target frame, at the projected coordinates.

    Returns (warped (B, C, H, W), mask (B, 1, H, W)) as :func:`bilinear_sample` does, at the
    points of :func:`project_scene_flow` (disp, sf, K and the depth range as there).
    """
    coords, _ = project_scene_flow(disp, sf, K, baseline, min_depth, max_depth)
    return bilinear_sample(image, coords)


def forward_splat(flow: Tensor, values: Optional[Tensor] = None) -> Tensor:
    """Bilinear forward splatting: every source pixel p adds values[p] to the 4 pixels around p + flow[p].

    Args:
        flow: (B, 2, H, W) displacement in pixels, x first.
        values: (B, C, H, W) what to splat; ``None`` splats ones (C = 1), the occlusion use.

    Returns:
        (B, C, H, W) sums of the bilinear contributions. Targets outside the map and
        non-finite flow vectors are dropped.
    """
    b, _, h, w = flow.shape
    if values is None:
        values = flow.new_ones(b, 1, h, w)
    c = values.shape[1]
    pixels = _pixel_grid(b, h, w, flow)[:, :2]
    target = pixels + flow.reshape(b, 2, h * w)
    x, y = target[:, 0], target[:, 1]
    finite = torch.isfinite(x) & torch.isfinite(y)
    x = torch.where(finite, x, torch.full_like(x, -_OUTSIDE_MARGIN)).clamp(-_OUTSIDE_MARGIN, w + _OUTSIDE_MARGIN)
    y = torch.where(finite, y, torch.full_like(y, -_OUTSIDE_MARGIN)).clamp(-_OUTSIDE_MARGIN, h + _OUTSIDE_MARGIN)
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    wx1 = x - x0
    wy1 = y - y0
    flat_values = values.reshape(b, c, h * w)
    out = values.new_zeros(b, c, h * w)
    for dx, wx in ((0, 1 - wx1), (1, wx1)):
        for dy, wy in ((0, 1 - wy1), (1, wy1)):
            xi = x0 + dx
            yi = y0 + dy
            inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            index = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long()
            # values splatted outside the map are dropped, not multiplied by a zero weight (NaN * 0 = NaN)
            kept = torch.where(inside.unsqueeze(1), flat_values, flat_values.new_zeros(()))
            contribution = kept * (wx * wy * inside).unsqueeze(1)
            out = out.scatter_add(2, index.unsqueeze(1).expand(b, c, h * w), contribution)
    return out.view(b, c, h, w)


# --------------------------------------------------------------------------------------------
# 1-D (stereo) correlation: RAFT-Stereo (princeton-vl/RAFT-Stereo core/corr.py CorrBlock1D)
# --------------------------------------------------------------------------------------------

__all__ += ["corr1d_pyramid", "corr1d_lookup", "corr1d_lookup_alt"]


def corr1d_pyramid(fmap1: Tensor, fmap2: Tensor, num_levels: int = 4, scale: Optional[float] = None) -> List[Tensor]:
    """Row-wise (epipolar) correlation volume and its pooled levels, RAFT-Stereo's CorrBlock1D.

    Args:
        fmap1: (B, C, H, W1) left features.
        fmap2: (B, C, H, W2) right features (same B, C, H).
        num_levels: number of levels L (>= 1).
        scale: factor applied to the dot products; ``None`` means 1/sqrt(C).

    Returns:
        L tensors, level l of shape (B*H*W1, W2 >> l): level 0 [(b*H + h)*W1 + i, j] =
        scale * <fmap1[b, :, h, i], fmap2[b, :, h, j]> (same row only), level l the average
        pool by 2 of level l-1 (RAFT-Stereo's avg_pool2d([1, 2]); floor on odd widths).
        RAFT-Stereo builds one extra (unused) level; it is not built here.
    """
    b, c, h, w1 = fmap1.shape
    w2 = fmap2.shape[-1]
    if scale is None:
        scale = 1.0 / math.sqrt(c)
    corr = torch.matmul(fmap1.permute(0, 2, 3, 1), fmap2.permute(0, 2, 1, 3)) * scale  # (B, H, W1, W2)
    corr = corr.reshape(b * h * w1, 1, 1, w2)
    levels = [corr.reshape(b * h * w1, w2)]
    for level in range(1, num_levels):
        corr = F.avg_pool2d(corr, [1, 2], stride=[1, 2])
        levels.append(corr.reshape(b * h * w1, w2 >> level))  # explicit sizes: -1 fails for B = 0
    return levels


def corr1d_lookup(pyramid: List[Tensor], coords: Tensor, radius: int) -> Tensor:
    """Radius-r linear lookup along the row in every level of a 1-D correlation pyramid.

    Args:
        pyramid: L tensors (B*H*W1, W2 >> l) from :func:`corr1d_pyramid`.
        coords: (B, 1 or 2, H, W1); channel 0 is the lookup centre x in level-0 pixels, a
            second channel (y) is ignored, as RAFT-Stereo reads ``coords[:, :1]``.
        radius: r >= 0; K = 2r + 1 taps per level.

    Returns:
        (B, L*K, H, W1): channel l*K + a holds level l at x / 2^l + a - r (offsets ascending,
        level-major), linear interpolation with align_corners=True pixel semantics, zero
        outside the row. RAFT-Stereo samples the (N, 1, 1, w) level with grid_sample at y = 0;
        this is the same operator written in pixel units (finite for width-1 levels and for
        NaN/Inf centres, which sample zeros).
    """
    b, _, h, w1 = coords.shape
    n = b * h * w1
    k = 2 * radius + 1
    offsets = torch.arange(-radius, radius + 1, dtype=coords.dtype, device=coords.device)
    centre = coords[:, 0].reshape(n, 1)
    row_y = centre.new_zeros(n, k)  # the level is one row: y = 0
    out = []
    for level, corr in enumerate(pyramid):
        w = corr.shape[-1]
        sampled = _sample_flat(corr.reshape(n, 1, w), 1, w, centre / 2**level + offsets, row_y)
        out.append(sampled.view(b, h, w1, k))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()


def corr1d_lookup_alt(
    fmap1: Tensor, fmap2: Tensor, coords: Tensor, num_levels: int = 4, radius: int = 4, scale: Optional[float] = None
) -> Tensor:
    """The on-the-fly 1-D lookup: by definition ``corr1d_lookup(corr1d_pyramid(...), coords, radius)``."""
    return corr1d_lookup(corr1d_pyramid(fmap1, fmap2, num_levels, scale), coords, radius)


# ------------------------------------------------------------------------------------------------
# Convex upsampling (RAFT §2.3)
# ------------------------------------------------------------------------------------------------

__all__ += ["convex_upsample"]


def neighbour_patches(x: Tensor, replicate: bool) -> Tensor:
    """(B, C, h, w) -> (B, C, 9, h*w): the 3x3 neighbourhood of every pixel (row-major k = ky * 3 + kx),
    zero or (``replicate``) the nearest border value outside the map."""
    b, c, h, w = x.shape
    if x.numel() == 0:  # unfold refuses empty maps; the patches of an empty map are empty too
        return (x.reshape(b, c, 1, h * w) * 0).expand(b, c, 9, h * w)
    if replicate:
        patches = F.unfold(F.pad(x, (1, 1, 1, 1), mode="replicate"), kernel_size=3)
    else:
        patches = F.unfold(x, kernel_size=3, padding=1)
    return patches.view(b, c, 9, h * w)


def convex_upsample(x: Tensor, mask: Tensor, factor: int = 8, padding: str = "zeros") -> Tensor:
    """RAFT's convex upsampling: each output sub-pixel is a softmax-weighted mix of a 3x3 neighbourhood.

    Args:
        x: (B, C, h, w) low-resolution map.
        mask: (B, 9 * factor**2, h, w) logits; channel k * factor**2 + i * factor + j weighs
            neighbour k (row-major 3x3, offsets ky - 1, kx - 1) for sub-pixel (i, j).
        factor: upsampling factor.
        padding: ``"zeros"`` (RAFT) or ``"replicate"`` (the nearest border value).

    Returns:
        (B, C, factor * h, factor * w), contiguous; output pixel (factor * y + i, factor * x + j)
        is sum_k softmax_k(mask[:, k, i, j, y, x]) * x[:, :, y + ky - 1, x + kx - 1]. Its
        backward is :class:`_NeighbourMix`'s (the training path of the model).
    """
    b, c, h, w = x.shape
    ff, hw = factor * factor, h * w
    weights = torch.softmax(mask.reshape(b, 9, ff, hw), dim=1)
    up = _NeighbourMix.apply(weights, neighbour_patches(x, padding == "replicate"))  # (B, C, f*f, h*w)
    return up.view(b, c, factor, factor, h, w).permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)


def _mix(weights: Tensor, patches: Tensor) -> Tensor:
    """sum_k weights[:, k] * patches[:, :, k]: (B, 9, S, P) x (B, C, 9, P) -> (B, C, S, P), 9 multiply-adds."""
    up = weights[:, None, 0] * patches[:, :, 0, None]
    for k in range(1, weights.shape[1]):
        up.addcmul_(weights[:, None, k], patches[:, :, k, None])
    return up


class _NeighbourMix(torch.autograd.Function):
    """:func:`_mix` with its adjoint written out the same way (one product and sum per neighbour).

    RAFT's broadcast product of (B, 1, 9, f, f, h, w) and (B, C, 9, 1, 1, h, w) summed over dim 2,
    and an einsum (a batched matmul of tiny matrices), give the same values but are slower
    forward and backward (benchmarks/model_ops.py).
    """

    @staticmethod
    def forward(ctx, weights: Tensor, patches: Tensor) -> Tensor:
        ctx.save_for_backward(weights, patches)
        return _mix(weights, patches)

    @staticmethod
    def backward(ctx, grad: Tensor):
        weights, patches = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: the same sums as differentiable contractions
            return (torch.einsum("bcsp,bckp->bksp", grad, patches) if ctx.needs_input_grad[0] else None,
                    torch.einsum("bcsp,bksp->bckp", grad, weights) if ctx.needs_input_grad[1] else None)
        grad = grad.contiguous()
        neighbours, channels = weights.shape[1], patches.shape[1]
        grad_weights = grad_patches = None
        # In-place updates of the (strided) neighbour slices; no out= into them, which torch.compile
        # cannot trace.
        if ctx.needs_input_grad[0]:  # d/dw[:, k] = sum_c grad[:, c] * patches[:, c, k]: multiply-adds over c
            grad_weights = torch.zeros_like(weights)
            for k in range(neighbours):
                for c in range(channels):
                    grad_weights[:, k].addcmul_(grad[:, c], patches[:, c, k, None])
        if ctx.needs_input_grad[1]:  # d/dpatches[:, :, k] = sum_s grad[:, :, s] * w[:, k, s]
            grad_patches = torch.empty_like(patches)
            for i in range(grad.shape[0]):  # per sample: the (C, S, P) product stays smaller
                for k in range(neighbours):
                    grad_patches[i, :, k].copy_((grad[i] * weights[i, None, k]).sum(dim=1))
        return grad_weights, grad_patches


__all__ += ["instance_norm"]


def instance_norm(x: Tensor, residual: Optional[Tensor] = None, eps: float = 1e-5, relu: bool = False) -> Tensor:
    """The value ``instance_norm_`` writes into x: act(act(IN(x)) + residual), act = ReLU when ``relu``.

    IN is ``F.instance_norm`` without affine parameters or running statistics (per image and
    channel over H x W, biased variance; a single pixel normalises to 0, where ``F.instance_norm``
    refuses it); without a residual the result is act(IN(x)).
    """
    if x.numel() == 0:
        return x.clone()
    var, mean = torch.var_mean(x, dim=(2, 3), correction=0, keepdim=True)
    y = (x - mean) * torch.rsqrt(var + eps)
    if relu:
        y = torch.relu(y)
    if residual is None:
        return y
    y = y + residual
    return torch.relu(y) if relu else y


__all__ += ["gru_gates", "gru_update"]


def gru_gates(zr: Tensor, x: Tensor, hidden: int) -> Tuple[Tensor, Tensor]:
    """What ``gru_gates_`` writes: (sigmoid(zr), x with its first ``hidden`` channels times r = sigmoid(zr)[:, hidden:])."""
    gates = torch.sigmoid(zr)
    return gates, torch.cat([x[:, :hidden] * gates[:, hidden:], x[:, hidden:]], dim=1)


def gru_update(q: Tensor, h: Tensor, z: Tensor) -> Tensor:
    """What ``gru_update_`` writes into q: h + z * (tanh(q) - h) = (1 - z) h + z tanh(q)."""
    return h + z * (torch.tanh(q) - h)
