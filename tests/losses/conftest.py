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


#: A KITTI aspect ratio (the paper's training crops are 256 x 832), small enough for float64 tests.
LOSS_BATCH_HEIGHT, LOSS_BATCH_WIDTH = 64, 208


@dataclass
class LossBatch:
    """A rendered batch with per-iteration predictions: images (B, 3, H, W) in [0, 1], K (B, 3, 3),
    disparities (fractions of W) and scene flows (metres), lists over the iterations, first first."""

    left1: Tensor
    left2: Tensor
    right1: Tensor
    right2: Tensor
    K: Tensor
    disp_l1: List[Tensor]
    disp_l2: List[Tensor]
    sf_f: List[Tensor]
    sf_b: List[Tensor]
    disp_r1: List[Tensor]
    disp_r2: List[Tensor]


def _right_view_disparity(disp_left: "np.ndarray") -> "np.ndarray":
    """Right-view disparity (pixels) from the left one: d_r(x) = d_l(x + d_r(x)), a few fixed-point steps."""
    import numpy as np

    u = np.arange(disp_left.shape[-1], dtype=np.float64)
    disp_right = disp_left.copy()
    for _ in range(3):
        disp_right = np.stack([np.interp(u + dr, u, dl) for dr, dl in zip(disp_right, disp_left)])
    return disp_right


def make_loss_batch(iters: int = 4, batch: int = 2, height: int = LOSS_BATCH_HEIGHT, width: int = LOSS_BATCH_WIDTH,
                    seed: int = 0) -> LossBatch:
    """Frames of the synthetic driving world (raft_msf.data.synthetic) with the ground truth perturbed per
    iteration by smooth random fields whose amplitude shrinks with the iteration (a converging network).

    The disparity of t+1 is the ground truth of frame t+1; the backward scene flow is approximated by
    minus the scene flow t+1 -> t+2 (constant speeds); the right-view disparities by a fixed point of the
    left ones. float64, leaf tensors without grad.
    """
    import numpy as np

    from raft_msf.data.synthetic import SyntheticConfig, make_scene, render_gt, render_pair

    config = SyntheticConfig(height=height, width=width, supersample=1)
    frames = {k: [] for k in ("l1", "l2", "r1", "r2", "d1", "d2", "sf", "sb", "dr1", "dr2", "K")}
    for index in range(batch):
        scene = make_scene(config, "raw", index, num_frames=3)
        pair = render_pair(scene, 0, config)
        next_gt = render_gt(scene, 1)
        for key, name in (("l1", "image_2_10"), ("l2", "image_2_11"), ("r1", "image_3_10"), ("r2", "image_3_11")):
            frames[key].append(pair[name].astype(np.float64).transpose(2, 0, 1) / 255.0)
        frames["d1"].append(pair["disp0"][None].astype(np.float64))
        frames["d2"].append(next_gt["disp0"][None].astype(np.float64))
        frames["dr1"].append(_right_view_disparity(pair["disp0"].astype(np.float64))[None])
        frames["dr2"].append(_right_view_disparity(next_gt["disp0"].astype(np.float64))[None])
        frames["sf"].append(pair["sf"].astype(np.float64).transpose(2, 0, 1))
        frames["sb"].append(-next_gt["sf"].astype(np.float64).transpose(2, 0, 1))
        frames["K"].append(scene.K.astype(np.float64))
    t = {k: torch.from_numpy(np.stack(v)) for k, v in frames.items()}
    generator = torch.Generator().manual_seed(seed)

    def smooth_noise(channels: int) -> Tensor:
        coarse = torch.randn(batch, channels, 4, 13, generator=generator, dtype=torch.float64)
        return torch.nn.functional.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=True)

    lists = {k: [] for k in ("disp_l1", "disp_l2", "sf_f", "sf_b", "disp_r1", "disp_r2")}
    for i in range(iters):
        amplitude = 0.3 * (iters - i) / iters
        lists["disp_l1"].append(t["d1"] / width * (1 + amplitude * smooth_noise(1)))
        lists["disp_l2"].append(t["d2"] / width * (1 + amplitude * smooth_noise(1)))
        lists["sf_f"].append(t["sf"] + amplitude * smooth_noise(3))
        lists["sf_b"].append(t["sb"] + amplitude * smooth_noise(3))
        lists["disp_r1"].append(t["dr1"] / width * (1 + amplitude * smooth_noise(1)))
        lists["disp_r2"].append(t["dr2"] / width * (1 + amplitude * smooth_noise(1)))
    return LossBatch(t["l1"], t["l2"], t["r1"], t["r2"], t["K"], **lists)


@pytest.fixture(scope="module")
def loss_batch() -> LossBatch:
    """make_loss_batch(): 2 x (64 x 208) rendered frames, 4 iterations of predictions, float64."""
    return make_loss_batch()
