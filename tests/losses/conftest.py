"""Builders for the loss tests: analytic textures, a rendered plane scene, a tiny fake model."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List

import pytest
import torch
from torch import Tensor, nn

from raft_msf.geometry import KITTI_BASELINE_M, MAX_DISP_FRACTION

HEIGHT, WIDTH = 32, 96
# Per-channel (a, b, phase, a2, b2, phase2): frequencies <= 0.35 rad/px keep bilinear errors small.
_TEXTURE = (
    (0.31, 0.17, 0.3, 0.11, -0.27, 1.1),
    (-0.23, 0.29, 1.7, 0.19, 0.13, 2.3),
    (0.13, -0.33, 2.9, -0.29, 0.07, 0.4),
)


def texture(u: Tensor, v: Tensor) -> Tensor:
    """Smooth RGB texture (3, ...) in [0.2, 0.8] at continuous pixel positions u, v."""
    channels = [
        0.5 + 0.2 * torch.sin(a * u + b * v + p) + 0.1 * torch.cos(a2 * u + b2 * v + p2)
        for a, b, p, a2, b2, p2 in _TEXTURE
    ]
    return torch.stack(channels, dim=0)


def grid(height: int = HEIGHT, width: int = WIDTH, dtype=torch.float64):
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij"
    )
    return u, v


@dataclass
class PlaneScene:
    """A fronto-parallel textured plane at depth z0 (left camera, t) moving by a rigid translation.

    All maps are (1, C, H, W); disparities are fractions of W; the right camera sits at +baseline in x.
    """

    img_l1: Tensor
    img_l2: Tensor
    img_r1: Tensor
    img_r2: Tensor
    disp_l1: Tensor
    disp_l2: Tensor
    disp_r1: Tensor
    disp_r2: Tensor
    sf_fwd: Tensor
    sf_bwd: Tensor
    K: Tensor


def make_plane_scene(
    z0: float = 8.0,
    translation=(0.2, 0.05, -0.4),
    height: int = HEIGHT,
    width: int = WIDTH,
    dtype=torch.float64,
) -> PlaneScene:
    fx = fy = 60.0
    cx, cy = (width - 1) / 2, (height - 1) / 2
    tx, ty, tz = translation
    z1 = z0 + tz
    K = torch.tensor([[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]], dtype=dtype)
    u, v = grid(height, width, dtype)
    shift0 = fx * KITTI_BASELINE_M / z0  # stereo disparity in pixels at t
    shift1 = fx * KITTI_BASELINE_M / z1

    # Frame t+1 pixel (u', v') shows the plane point that frame t had at (u, v):
    # u' = cx + ((u - cx) z0 + fx tx) / z1  =>  u = cx + ((u' - cx) z1 - fx tx) / z0.
    def source_u(up):
        return cx + ((up - cx) * z1 - fx * tx) / z0

    def source_v(vp):
        return cy + ((vp - cy) * z1 - fy * ty) / z0

    img_l1 = texture(u, v)
    img_l2 = texture(source_u(u), source_v(v))
    img_r1 = texture(u + shift0, v)  # right pixel u sees the left pixel u + D
    img_r2 = texture(source_u(u + shift1), source_v(v))

    def const(value, channels=1):
        return torch.full((1, channels, height, width), value, dtype=dtype)

    sf = torch.tensor(translation, dtype=dtype).view(1, 3, 1, 1).expand(1, 3, height, width).clone()
    return PlaneScene(
        img_l1=img_l1.unsqueeze(0),
        img_l2=img_l2.unsqueeze(0),
        img_r1=img_r1.unsqueeze(0),
        img_r2=img_r2.unsqueeze(0),
        disp_l1=const(shift0 / width),
        disp_l2=const(shift1 / width),
        disp_r1=const(shift0 / width),
        disp_r2=const(shift1 / width),
        sf_fwd=sf,
        sf_bwd=-sf,
        K=K,
    )


@pytest.fixture
def plane_scene() -> PlaneScene:
    return make_plane_scene()


@dataclass
class FakeOutput:
    disp: List[Tensor]
    sf: List[Tensor]
    flow: List[Tensor] = field(default_factory=list)


class FakeModel(nn.Module):
    """Per-pixel (1x1 conv) stand-in for RAFTMSF with ``forward_bidirectional``.

    Being pointwise, it commutes with horizontal flips, so the flipped-back right-view
    disparity must equal the disparity of the unflipped right image exactly.
    """

    def __init__(self, iters: int = 3) -> None:
        super().__init__()
        self.iters = iters
        self.disp_head = nn.Conv2d(3, 1, 1)
        self.sf_head = nn.Conv2d(6, 3, 1)
        with torch.no_grad():
            self.disp_head.weight.fill_(0.1)
            self.disp_head.bias.fill_(math.log(0.1 / 0.9))  # sigmoid -> ~0.1, disp ~0.03
            self.sf_head.weight.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(0))
            self.sf_head.bias.zero_()
        self.calls: List[dict] = []

    def disparities(self, img: Tensor) -> List[Tensor]:
        logit = self.disp_head(img)
        return [torch.sigmoid(logit + 0.1 * i) * MAX_DISP_FRACTION for i in range(self.iters)]

    def _pass(self, img1: Tensor, img2: Tensor) -> FakeOutput:
        sf = 0.1 * self.sf_head(torch.cat([img1, img2], dim=1))
        return FakeOutput(self.disparities(img1), [sf * (i + 1) / self.iters for i in range(self.iters)])

    def forward_bidirectional(self, img1: Tensor, img2: Tensor, K: Tensor):
        self.calls.append({"grad_enabled": torch.is_grad_enabled(), "K": K.detach().clone(), "img1": img1.detach()})
        return self._pass(img1, img2), self._pass(img2, img1)


@pytest.fixture
def fake_model() -> FakeModel:
    return FakeModel()


@pytest.fixture
def scene_factory():
    """make_plane_scene(z0=8.0, translation=(0.2, 0.05, -0.4), height, width, dtype) -> PlaneScene."""
    return make_plane_scene


@pytest.fixture
def texture_fn():
    """texture(u, v) -> (3, ...) smooth RGB texture at continuous pixel positions."""
    return texture
