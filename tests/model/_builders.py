"""Tiny models and inputs shared by the model tests (fast on 2 CPU cores)."""

from __future__ import annotations

import torch

from raft_msf.model import RAFTMSF

TINY = dict(
    feature_dim=32, hidden_dim=16, context_dim=16, encoder_dims=(8, 12, 16), corr_levels=2, corr_radius=2,
    motion_corr_dims=(16, 16), motion_state_dims=(8, 8), motion_dim=24, head_dims=(8, 8), mask_dim=16,
    disp_init_dim=8, iters=3,
)


def tiny_model(seed: int = 0, **overrides) -> RAFTMSF:
    torch.manual_seed(seed)
    return RAFTMSF(**{**TINY, **overrides})


def intrinsics(batch: int, height: int, width: int) -> torch.Tensor:
    """KITTI-like intrinsics for an H x W image (f = 721.5 px scaled from a 1242 px width)."""
    f = 721.5 * width / 1242.0
    K = torch.tensor([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return K.unsqueeze(0).repeat(batch, 1, 1)


def smooth_pair(batch: int, height: int, width: int, seed: int = 0):
    """Two smooth random images in [0, 1], the second shifted by 2 px."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(batch, 3, height // 4 + 1, width // 4 + 2, generator=g)
    big = torch.nn.functional.interpolate(base, size=(height, width + 8), mode="bilinear", align_corners=True)
    return big[..., 2:width + 2].contiguous(), big[..., :width].contiguous()
