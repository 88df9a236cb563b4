"""Scene-flow loss of one prediction, both directions (Self-Mono-SF ``sceneflow_loss``, REFERENCE.md 4.3).

With P1 = Z(d_1) K^-1 p~ (frame t, left), P2 likewise for t+1, p1' = pi(K (P1 + s_f)) and
p2' = pi(K (P2 + s_b)); samples are bilinear (``ops.bilinear_sample``):

    image       = mean_{O_f} rho(I_1, I_2(p1'))              + mean_{O_b} rho(I_2, I_1(p2'))
    points      = mean_{O_f} |P1 + s_f - P2(p1')| / (|P1| + eps) + mean_{O_b} |P2 + s_b - P1(p2')| / (|P2| + eps)
    smoothness  = mean(S_pix(s_f, I_1) / (|P1| + eps))       + mean(S_pix(s_b, I_2) / (|P2| + eps))
    consistency = mean_{O_f} |s_f + s_b(p1')| / (|P1| + eps)  + mean_{O_b} |s_b + s_f(p2')| / (|P2| + eps)

O_f = disocclusion(F_b) AND O_disp(t) AND inside(p1') (no inside(p1') with
``out_of_image="zero"``), O_b likewise, with F the induced optical flows; each disocclusion mask
has its own half-batch fallback before the AND.

Decision, inside(p') (``out_of_image``): by default (``"exclude"``) pixels whose projection p'
leaves the other image (some bilinear tap outside, ``ops.bilinear_sample``'s mask) are left
out. Self-Mono-SF and the RAFT-MSF release (``"zero"``) instead set their warped image, points
(and here the warped scene flow of the consistency term) to 0 before rho and the norms, and
keep them in the means wherever the splat mask says visible, which happens along the borders
(the bilinear splat gives a border pixel more than half a pixel's mass while its own
projection falls just outside). There the point term |P1 + s_f - 0| / |P1| ~ 1 pulls s_f
towards -P1 and the image term compares with black (and the zeros enter the SSIM windows of
the neighbouring pixels); with the exact scene flow of a rendered scene those border rows alone
gave a point loss of ~0.06 instead of ~0. The release's validity test is ``grid_sample(ones)
>= 1``, which float rounding also fails at some interior matches: not reproduced here
(:class:`raft_msf.losses.SelfSupSceneFlowLoss` gives its measured size).
The consistency term is not Self-Mono-SF's (it is weighted 0 unless asked for): with the frame
convention of :mod:`raft_msf.data.synthetic` (P + s_f is the point at t+1 in the camera frame of
t+1), the backward scene flow at the matching pixel is exactly -s_f for every point visible in
both frames, static or moving. It ties the two directions together, so that a network cannot
settle on one direction-blind motion (the same s for t -> t+1 and t+1 -> t, which the image term
of the stronger direction can prefer; measured in docs/flow_learning.md).
The smoothness mean runs over all pixels and the 3 scene-flow channels. Gradients reach
d_1, d_2, s_f, s_b through the projection, the samples and the points; masks are detached.

The function returns the three terms unweighted; :class:`raft_msf.losses.SelfSupSceneFlowLoss`
applies lambda_sf_pnt = 0.2, lambda_sf_sm = 200 (and the optional per-iteration divisor).
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from .. import ops
from ..geometry import KITTI_BASELINE_M, backproject, check_intrinsics, disp_to_depth
from ._utils import OutOfImage, channel_norm, check_map, check_mask, check_out_of_image, check_same_shape, masked_mean
from .occlusion import SplatRule, check_splat_rule, disocclusion_mask
from .photometric import DEFAULT_SSIM_WEIGHT, Photometric, photometric_distance
from .smoothness import DEFAULT_SMOOTH_BETA, edge_aware_smoothness_map

__all__ = ["POINT_NORM_EPS", "SceneFlowLossTerms", "scene_flow_loss"]

#: Guards the division by the point distance |P| (Self-Mono-SF: pts_norm + 1e-8).
POINT_NORM_EPS = 1e-8


class SceneFlowLossTerms(NamedTuple):
    """Unweighted terms of the scene-flow loss, both directions summed (0-dim tensors)."""

    image: Tensor
    points: Tensor
    smoothness: Tensor
    consistency: Tensor


def _one_direction(
    img_src: Tensor,
    img_tgt: Tensor,
    points_src: Tensor,
    points_tgt: Tensor,
    sf_src: Tensor,
    sf_tgt: Tensor,
    coords_src: Tensor,
    mask_src: Tensor,
    ssim_weight: float,
    smooth_beta: float,
    photometric: Photometric,
    consistency_grad: bool,
    out_of_image: OutOfImage,
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """(image, points, smoothness, consistency) of one direction src -> tgt; coords_src = p' (B, 2, H, W)."""
    # Separate sampling calls, so that the backward scatters a gradient only into the maps that
    # need one: the image passes gradient to the coordinates alone, the points to both, and the
    # target scene flow only when the consistency term is trained.
    img_warp, inside = ops.bilinear_sample(img_tgt, coords_src)
    if consistency_grad:
        samples, _ = ops.bilinear_sample(torch.cat([points_tgt, sf_tgt], dim=1), coords_src)
        points_warp, sf_warp = samples.split([3, 3], dim=1)
    else:
        points_warp, _ = ops.bilinear_sample(points_tgt, coords_src)
    if out_of_image == "exclude":
        mask_src = mask_src & inside.bool()
    else:
        img_warp = img_warp * inside
        points_warp = points_warp * inside
        if consistency_grad:
            sf_warp = sf_warp * inside
    image = masked_mean(photometric_distance(img_src, img_warp, ssim_weight, photometric), mask_src)
    norm_src = channel_norm(points_src) + POINT_NORM_EPS
    point_error = channel_norm(points_src + sf_src - points_warp) / norm_src
    points = masked_mean(point_error, mask_src)
    smoothness = (edge_aware_smoothness_map(sf_src, img_src, smooth_beta) / norm_src).mean()
    with contextlib.nullcontext() if consistency_grad else torch.no_grad():
        if not consistency_grad:
            sf_warp, _ = ops.bilinear_sample(sf_tgt, coords_src)
            if out_of_image == "zero":
                sf_warp = sf_warp * inside
        consistency = masked_mean(channel_norm(sf_src + sf_warp) / norm_src, mask_src)
    return image, points, smoothness, consistency


def scene_flow_loss(
    img1: Tensor,
    img2: Tensor,
    disp1: Tensor,
    disp2: Tensor,
    sf_fwd: Tensor,
    sf_bwd: Tensor,
    K: Tensor,
    occ_disp1: Optional[Tensor] = None,
    occ_disp2: Optional[Tensor] = None,
    disocclusion: bool = True,
    ssim_weight: float = DEFAULT_SSIM_WEIGHT,
    smooth_beta: float = DEFAULT_SMOOTH_BETA,
    baseline: float = KITTI_BASELINE_M,
    photometric: Photometric = "ssim_l1",
    consistency_grad: bool = True,
    out_of_image: OutOfImage = "exclude",
    splat_rule: SplatRule = "per_tap",
) -> SceneFlowLossTerms:
    """Image, 3-D point, 3-D smoothness and forward-backward consistency terms of both scene flows.

    Args:
        img1: (B, 3, H, W) left image at t, in [0, 1].
        img2: (B, 3, H, W) left image at t+1.
        disp1: (B, 1, H, W) disparity of frame t (fraction of W), from the forward pass.
        disp2: (B, 1, H, W) disparity of frame t+1, from the backward pass.
        sf_fwd: (B, 3, H, W) scene flow t -> t+1 in metres, camera frame of t.
        sf_bwd: (B, 3, H, W) scene flow t+1 -> t in metres, camera frame of t+1.
        K: (B, 3, 3) intrinsics of this H x W grid (left camera; same for t and t+1).
        occ_disp1, occ_disp2: (B, 1, H, W) bool stereo masks O_disp of frames t and t+1, ANDed
            into the temporal masks; ``None`` leaves them out.
        disocclusion: use the forward-splat disocclusion masks (False: every pixel counts).
        ssim_weight: alpha of rho.
        smooth_beta: edge sensitivity of the smoothness weights.
        baseline: stereo baseline in metres of the disparity -> depth conversion.
        photometric: distance of the image term, ``"ssim_l1"`` (Self-Mono-SF) or ``"census"``
            (:func:`raft_msf.losses.photometric.census_distance`).
        consistency_grad: False computes the consistency term without autograd (a value for
            logging, no gradient): for a caller that weighs it 0, it saves the backward through
            the target scene flow's sampling. The other terms and their gradients are unchanged.
        out_of_image: ``"exclude"`` leaves pixels whose p' leaves the other image out of the
            means; ``"zero"`` zeroes their samples and keeps them (module docstring).
        splat_rule: forward-splat rule of the disocclusion masks
            (:func:`raft_msf.losses.occlusion.splat_visibility`).

    Returns:
        SceneFlowLossTerms(image, points, smoothness, consistency), 0-dim tensors (sums of both directions).
    """
    check_map(img1, "img1", channels=3)
    check_same_shape(img1, img2, "img1", "img2")
    for name, tensor, channels in (("disp1", disp1, 1), ("disp2", disp2, 1), ("sf_fwd", sf_fwd, 3), ("sf_bwd", sf_bwd, 3)):
        check_map(tensor, name, channels=channels)
        check_same_shape(tensor, img1, name, "img1", dims="bhw")
    check_intrinsics(K)
    check_out_of_image(out_of_image)
    check_splat_rule(splat_rule)
    if K.shape[0] != img1.shape[0]:
        raise ValueError(f"K must have one (3, 3) matrix per batch element ({img1.shape[0]}), got {tuple(K.shape)}")
    K = K.to(disp1.dtype)

    points1 = backproject(disp_to_depth(disp1, K, baseline), K)
    points2 = backproject(disp_to_depth(disp2, K, baseline), K)

    coords_fwd, flow_fwd = ops.project_scene_flow(disp1, sf_fwd, K, baseline)
    coords_bwd, flow_bwd = ops.project_scene_flow(disp2, sf_bwd, K, baseline)

    with torch.no_grad():
        if disocclusion:
            mask1 = disocclusion_mask(flow_bwd, splat_rule)  # pixels of t hit from t+1
            mask2 = disocclusion_mask(flow_fwd, splat_rule)
        else:
            mask1 = torch.ones_like(disp1, dtype=torch.bool)
            mask2 = torch.ones_like(disp2, dtype=torch.bool)
        if occ_disp1 is not None:
            check_mask(occ_disp1, img1, "occ_disp1")
            mask1 = mask1 & occ_disp1
        if occ_disp2 is not None:
            check_mask(occ_disp2, img2, "occ_disp2")
            mask2 = mask2 & occ_disp2

    fwd = _one_direction(img1, img2, points1, points2, sf_fwd, sf_bwd, coords_fwd, mask1, ssim_weight, smooth_beta,
                         photometric, consistency_grad, out_of_image)
    bwd = _one_direction(img2, img1, points2, points1, sf_bwd, sf_fwd, coords_bwd, mask2, ssim_weight, smooth_beta,
                         photometric, consistency_grad, out_of_image)
    return SceneFlowLossTerms(*(f + b for f, b in zip(fwd, bwd)))
