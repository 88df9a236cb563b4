"""The RAFT-MSF release's self-supervised loss, re-implemented in plain torch: the oracle of test_release_loss.py.

Written from the release's documented behaviour (Bayrambai/raft-msf ``losses.py``
``Loss_SceneFlow_SelfSup`` with ``utils/sceneflow_util.py``, Self-Mono-SF's forward-warp kernel
``models/forwardwarp_package/forward_warp_cuda_kernel.cu``; REFERENCE.md sections 4 and 4.6),
independently of raft_msf's loss code, for predictions at the image resolution (the release's
``interpolate2d_as`` calls are then identities) and a training crop that is not rescaled
(``aug_size`` = the image size: the intrinsics are used as given). For iteration ii of N:

* stereo: the left image is rebuilt by ``grid_sample`` (bilinear, zero padding,
  align_corners=True) of the right image at normalised x = 2 (linspace(0, 1, W) - d) - 1, i.e. a
  shift of d (W - 1) pixels, with no validity mask; rho = 0.15 sum_c |.| + 0.85 mean_c SSIM(3x3)
  is averaged over the stereo mask O_disp (forward splat of ones along (d_r W, 0)); smoothness
  mean(S(d, I)) / 2^ii, weighted 0.1.
* scene flow: Z = f_x 0.54 / (d W + 1e-8) clamped to [1e-3, 80], P = Z K^-1 [u, v, 1], the
  projection p' of P + s, the warped image and points zeroed where the sample is invalid,
  averaged over disocc AND O_disp; points |P + s - P'(p')| / (|P| + 1e-8) weighted 0.2;
  smoothness mean(S(s, I) / (|P| + 1e-8)) / 2^ii weighted 200.
* masks: splat of ones with the flow clamped to +-2W, Self-Mono-SF's kernel rule (a splat is
  dropped whole when a tap is outside; the batch's last pixel never splats), clamp(0, 1) > 0.5,
  all ones when fewer than half of the batch's pixels are visible.
* L_D, L_S summed over iterations with 0.8^(N - ii - 1); total = L_S m / L_S + L_D m / L_D,
  m = max(L_D, L_S), the scales detached.

Two float-rounding details are switches, so that the same code serves as the release (checked
against the release's own losses.py in a scratch run) and as the target of raft_msf's release
setting, which does not reproduce them:

* ``validity``: ``"grid_sample_ones"`` is the release's test ``grid_sample(ones, p') >= 1.0``
  (float rounding of the bilinear weights fails it at some interior points, P3); ``"exact"``
  is p' inside [0, W - 1] x [0, H - 1].
* ``projection``: ``"z_plus_eps"`` divides by z + 1e-8 (the release, P6); ``"clamped"`` by
  max(z, 1e-3) (raft_msf.ops.project_scene_flow).
"""

from __future__ import annotations

from typing import Dict, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

BASELINE_M = 0.54
SSIM_WEIGHT = 0.85
DISP_SMOOTH_WEIGHT = 0.1
SF_POINTS_WEIGHT = 0.2
SF_SMOOTH_WEIGHT = 200.0
GAMMA = 0.8
SMOOTH_BETA = 10.0
DEPTH_RANGE_M = (1e-3, 80.0)
EPS = 1e-8
SPLAT_CLAMP_WIDTHS = 2.0
VALIDITIES = ("exact", "grid_sample_ones")
PROJECTIONS = ("clamped", "z_plus_eps")


def _to_normalised(coords: Tensor, height: int, width: int) -> Tensor:
    """(B, 2, H, W) pixel coordinates -> (B, H, W, 2) grid_sample coordinates (align_corners=True)."""
    gx = coords[:, 0] / (width - 1) * 2 - 1
    gy = coords[:, 1] / (height - 1) * 2 - 1
    return torch.stack([gx, gy], dim=-1)


def _sample(image: Tensor, grid: Tensor) -> Tensor:
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def _valid(coords: Tensor, grid: Tensor, validity: str) -> Tensor:
    """(B, 1, H, W) float: 1 where the sample at p' counts as valid."""
    b, _, h, w = coords.shape
    if validity == "exact":
        x, y = coords[:, 0:1], coords[:, 1:2]
        return ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).to(coords.dtype)
    return (_sample(coords.new_ones(b, 1, h, w), grid) >= 1.0).to(coords.dtype)


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    mean = lambda t: F.avg_pool2d(t, 3, 1)  # noqa: E731
    mx, my = mean(x), mean(y)
    vx, vy, cxy = mean(x * x) - mx**2, mean(y * y) - my**2, mean(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ssim = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return F.pad(((1 - ssim) / 2).clamp(0, 1), (1, 1, 1, 1))


def rho(x: Tensor, y: Tensor) -> Tensor:
    """(B, 1, H, W): 0.15 * sum_c |x - y| + 0.85 * mean_c SSIM term."""
    l1 = (x - y).abs().sum(1, keepdim=True)
    return (1 - SSIM_WEIGHT) * l1 + SSIM_WEIGHT * ssim_dissimilarity(x, y).mean(1, keepdim=True)


def smoothness_map(field: Tensor, image: Tensor) -> Tensor:
    """Edge-aware second-order smoothness, replicate padding, beta = 10: (B, C, H, W)."""
    pad = lambda t, p: F.pad(t, p, mode="replicate")  # noqa: E731
    d2x = pad(field, (1, 0, 0, 0))[..., :-1] + pad(field, (0, 1, 0, 0))[..., 1:] - 2 * field
    d2y = pad(field, (0, 0, 1, 0))[..., :-1, :] + pad(field, (0, 0, 0, 1))[..., 1:, :] - 2 * field
    gx = pad(image, (0, 1, 0, 0))
    gy = pad(image, (0, 0, 0, 1))
    wx = torch.exp(-SMOOTH_BETA * (gx[..., :-1] - gx[..., 1:]).abs().mean(1, keepdim=True))
    wy = torch.exp(-SMOOTH_BETA * (gy[..., :-1, :] - gy[..., 1:, :]).abs().mean(1, keepdim=True))
    return (d2x * wx).abs() + (d2y * wy).abs()


def release_splat_ones(flow: Tensor) -> Tensor:
    """Forward splat of ones, the kernel's rule (module docstring); flow (B, 2, H, W) already clamped."""
    b, _, h, w = flow.shape
    rows = torch.arange(h, dtype=flow.dtype).view(1, h, 1)
    cols = torch.arange(w, dtype=flow.dtype).view(1, 1, w)
    x, y = cols + flow[:, 0], rows + flow[:, 1]
    x0, y0 = x.floor(), y.floor()
    ok = (x0 >= 0) & (x0 <= w - 2) & (y0 >= 0) & (y0 <= h - 2)
    ok[-1, -1, -1] = False  # the kernel loops over B*H*W - 1 source indices
    batch = torch.arange(b).view(b, 1, 1).expand(b, h, w)
    out = flow.new_zeros(b, h, w)
    for dx, wx in ((0, x0 + 1 - x), (1, x - x0)):
        for dy, wy in ((0, y0 + 1 - y), (1, y - y0)):
            index = (batch[ok], (y0[ok] + dy).long(), (x0[ok] + dx).long())
            out.index_put_(index, (wx * wy)[ok], accumulate=True)
    return out[:, None]


def visible(flow: Tensor) -> Tensor:
    """(B, 1, H, W) bool mask of target pixels hit by the splat, with the half-batch fallback."""
    limit = SPLAT_CLAMP_WIDTHS * flow.shape[-1]
    mask = release_splat_ones(flow.detach().clamp(-limit, limit)).clamp(0, 1) > 0.5
    if mask.sum() < mask.numel() / 2:
        return torch.ones_like(mask)
    return mask


def _pixels(b: int, h: int, w: int, like: Tensor) -> Tensor:
    v, u = torch.meshgrid(torch.arange(h, dtype=like.dtype), torch.arange(w, dtype=like.dtype), indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)]).expand(b, 3, h, w)


def points_of(disp: Tensor, K: Tensor) -> Tensor:
    """3-D points (B, 3, H, W) of a width-normalised disparity."""
    b, _, h, w = disp.shape
    depth = (K[:, 0, 0].view(b, 1, 1, 1) * BASELINE_M / (disp * w + EPS)).clamp(*DEPTH_RANGE_M)
    rays = torch.inverse(K) @ _pixels(b, h, w, disp).reshape(b, 3, h * w)
    return rays.view(b, 3, h, w) * depth


def project(points: Tensor, K: Tensor, projection: str) -> Tensor:
    """Pixel coordinates (B, 2, H, W) of points (B, 3, H, W)."""
    b, _, h, w = points.shape
    q = (K @ points.reshape(b, 3, h * w)).view(b, 3, h, w)
    z = q[:, 2:3] + EPS if projection == "z_plus_eps" else q[:, 2:3].clamp(min=DEPTH_RANGE_M[0])
    return q[:, :2] / z


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    return values[mask].mean()


def stereo_terms(img_l: Tensor, img_r: Tensor, disp_l: Tensor, occ: Tensor):
    """(photometric, smoothness) of one left image; the smoothness before the 2^ii divisor."""
    b, _, h, w = disp_l.shape
    gx = 2 * (torch.linspace(0, 1, w, dtype=disp_l.dtype).view(1, 1, w) - disp_l[:, 0]) - 1
    gy = (2 * torch.linspace(0, 1, h, dtype=disp_l.dtype) - 1).view(1, h, 1).expand_as(gx)
    recon = _sample(img_r, torch.stack([gx, gy], dim=-1))
    return _masked_mean(rho(img_l, recon), occ), smoothness_map(disp_l, img_l).mean()


def scene_flow_terms(img1, img2, disp1, disp2, sf_f, sf_b, K, occ1, occ2, validity: str, projection: str):
    """(image, points, smoothness) of both directions; the smoothness before the 2^ii divisor."""
    b, _, h, w = disp1.shape
    pts1, pts2 = points_of(disp1, K), points_of(disp2, K)
    coords1, coords2 = project(pts1 + sf_f, K, projection), project(pts2 + sf_b, K, projection)
    grid = _pixels(b, h, w, disp1)[:, :2]
    mask1 = visible(coords2 - grid) & occ1  # pixels of t hit from t+1
    mask2 = visible(coords1 - grid) & occ2
    image = points = smooth = 0
    for src_img, tgt_img, pts_src, pts_tgt, sf, coords, mask in (
        (img1, img2, pts1, pts2, sf_f, coords1, mask1),
        (img2, img1, pts2, pts1, sf_b, coords2, mask2),
    ):
        g = _to_normalised(coords, h, w)
        valid = _valid(coords, g, validity)
        norm = pts_src.norm(dim=1, keepdim=True) + EPS
        image = image + _masked_mean(rho(src_img, _sample(tgt_img, g) * valid), mask)
        points = points + _masked_mean((pts_src + sf - _sample(pts_tgt, g) * valid).norm(dim=1, keepdim=True) / norm,
                                       mask)
        smooth = smooth + (smoothness_map(sf, src_img) / norm).mean()
    return image, points, smooth


def release_selfsup_loss(
    left1: Tensor,
    left2: Tensor,
    right1: Tensor,
    right2: Tensor,
    K: Tensor,
    disp_l1: Sequence[Tensor],
    disp_l2: Sequence[Tensor],
    sf_f: Sequence[Tensor],
    sf_b: Sequence[Tensor],
    disp_r1: Sequence[Tensor],
    disp_r2: Sequence[Tensor],
    validity: str = "grid_sample_ones",
    projection: str = "z_plus_eps",
) -> Dict[str, Tensor]:
    """The release's loss of one batch; images (B, 3, H, W), K (B, 3, 3), per-iteration (B, C, H, W) lists.

    Returns, with autograd, the gamma-weighted sums over the iterations: ``total``, ``disp`` (L_D),
    ``sf`` (L_S), ``disp_photo``, ``disp_smooth`` and ``sf_smooth`` (after the 2^ii divisor),
    ``sf_image``, ``sf_points``.
    """
    if validity not in VALIDITIES or projection not in PROJECTIONS:
        raise ValueError(f"validity in {VALIDITIES}, projection in {PROJECTIONS}; got {validity!r}, {projection!r}")
    n = len(disp_l1)
    sums = {k: 0 for k in ("disp", "sf", "disp_photo", "disp_smooth", "sf_image", "sf_points", "sf_smooth")}
    for ii in range(n):
        weight, divisor = GAMMA ** (n - ii - 1), 2.0**ii
        occ1 = visible(torch.cat([disp_r1[ii] * disp_r1[ii].shape[-1], torch.zeros_like(disp_r1[ii])], dim=1))
        occ2 = visible(torch.cat([disp_r2[ii] * disp_r2[ii].shape[-1], torch.zeros_like(disp_r2[ii])], dim=1))
        photo1, smooth1 = stereo_terms(left1, right1, disp_l1[ii], occ1)
        photo2, smooth2 = stereo_terms(left2, right2, disp_l2[ii], occ2)
        image, points, smooth = scene_flow_terms(left1, left2, disp_l1[ii], disp_l2[ii], sf_f[ii], sf_b[ii], K,
                                                 occ1, occ2, validity, projection)
        parts = {
            "disp_photo": photo1 + photo2,
            "disp_smooth": (smooth1 + smooth2) / divisor,
            "sf_image": image,
            "sf_points": points,
            "sf_smooth": smooth / divisor,
        }
        parts["disp"] = parts["disp_photo"] + DISP_SMOOTH_WEIGHT * parts["disp_smooth"]
        parts["sf"] = parts["sf_image"] + SF_POINTS_WEIGHT * parts["sf_points"] + SF_SMOOTH_WEIGHT * parts["sf_smooth"]
        for k in sums:
            sums[k] = sums[k] + weight * parts[k]
    largest = torch.maximum(sums["disp"].detach(), sums["sf"].detach())
    total = sums["sf"] * (largest / sums["sf"].detach()) + sums["disp"] * (largest / sums["disp"].detach())
    return {"total": total, **sums}
