"""The RAFT-MSF release's formulation, written out, as the baseline of the model benchmarks.

``release_formulation()`` makes a RAFTMSF call run what the release runs: RAFT's CorrBlock
(matmul volume / sqrt(C), avg_pool2d pyramid, grid_sample lookups with RAFT's meshgrid delta),
the pure-torch warps (raft_msf.ops.reference_mode) and RAFT's SepConvGRU (separate z, r, q
convs over [h, context, motion] in every iteration, (1 - z) h + z q), RAFT's convex upsampling
(a broadcast product summed over the 9 neighbours, one call for the disparity and one for the
scene flow), the losses' point norms as ``Tensor.norm(p=2, dim=1)`` and SSIM's 3x3 means as
``avg_pool2d(3, stride=1)`` (Self-Mono-SF), float32, contiguous (the plain RAFTMSF: its
channels-last formulation is the optimize() snapshot's only). Everything else (encoders, heads, the rest of the
loss) is the same module code on both sides.
"""

from __future__ import annotations

import contextlib
from typing import Iterator
from unittest import mock

import torch
import torch.nn.functional as F

from raft_msf.losses import photometric as photometric_loss_module
from raft_msf.losses import scene_flow as scene_flow_loss_module
from raft_msf.model import raft_msf as raft_msf_model
from raft_msf.model.update import SepConvGRU
from raft_msf.ops import reference_mode


class RAFTCorrBlock:
    """RAFT core/corr.py CorrBlock (all-pairs volume, grid_sample lookups)."""

    def __init__(self, fmap1, fmap2, num_levels=4, radius=4):
        self.num_levels, self.radius = num_levels, radius
        b, c, h, w = fmap1.shape
        corr = torch.matmul(fmap1.reshape(b, c, h * w).transpose(1, 2), fmap2.reshape(b, c, h * w))
        corr = corr.view(b * h * w, 1, h, w) / torch.sqrt(torch.tensor(c).float())
        self.pyramid = [corr]
        for _ in range(num_levels - 1):
            corr = F.avg_pool2d(corr, 2, stride=2)
            self.pyramid.append(corr)

    def __call__(self, coords):
        r = self.radius
        coords = coords.permute(0, 2, 3, 1)
        b, h1, w1, _ = coords.shape
        out = []
        for i, corr in enumerate(self.pyramid):
            d = torch.linspace(-r, r, 2 * r + 1, device=coords.device)
            delta = torch.stack(torch.meshgrid(d, d, indexing="ij"), dim=-1)
            grid = coords.reshape(b * h1 * w1, 1, 1, 2) / 2**i + delta.view(1, 2 * r + 1, 2 * r + 1, 2)
            H, W = corr.shape[-2:]
            xg, yg = grid.split([1, 1], dim=-1)
            grid = torch.cat([2 * xg / (W - 1) - 1, 2 * yg / (H - 1) - 1], dim=-1)
            out.append(F.grid_sample(corr, grid, align_corners=True).view(b, h1, w1, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous().float()


def release_gru_prepare(gru: SepConvGRU, context):
    """The release has no per-image GRU constants: the context goes to every step as it is."""
    return context


def release_gru_step(gru: SepConvGRU, h, motion, context):
    """RAFT's GRU on x = [context, motion], recomputed every iteration."""
    return release_gru_forward(gru, h, torch.cat([context, motion], dim=1))


def release_gru_forward(gru: SepConvGRU, h, x):
    """RAFT core/update.py SepConvGRU.forward with the module's own convs."""
    for convz, convr, convq in ((gru.convz1, gru.convr1, gru.convq1), (gru.convz2, gru.convr2, gru.convq2)):
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(convz(hx))
        r = torch.sigmoid(convr(hx))
        q = torch.tanh(convq(torch.cat([r * h, x], dim=1)))
        h = (1 - z) * h + z * q
    return h


def raft_upsample(x, mask, factor=8, padding="zeros"):
    """RAFT core/raft.py upsample_flow (without its factor 8 on flow), with the model's padding."""
    b, c, h, w = x.shape
    weights = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    if padding == "replicate":
        patches = F.unfold(F.pad(x, (1, 1, 1, 1), mode="replicate"), kernel_size=3)
    else:
        patches = F.unfold(x, kernel_size=3, padding=1)
    up = torch.sum(weights * patches.view(b, c, 9, 1, 1, h, w), dim=2)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)


def release_upsample(x, mask, factor=8, padding="zeros"):
    """The release's two upsampling calls (disparity, then scene flow) for the model's one."""
    return torch.cat([raft_upsample(x[:, :1], mask, factor, padding), raft_upsample(x[:, 1:], mask, factor, padding)], 1)


def release_norm(x):
    return x.norm(p=2, dim=1, keepdim=True)


def release_box_mean3(x):
    return F.avg_pool2d(x, photometric_loss_module.SSIM_WINDOW, stride=1)


@contextlib.contextmanager
def release_formulation() -> Iterator[None]:
    """Run RAFTMSF calls (and the self-supervised loss) in the release's formulation (module docstring)."""
    with reference_mode(True), mock.patch.object(raft_msf_model, "CorrBlock", RAFTCorrBlock), \
            mock.patch.object(SepConvGRU, "forward", release_gru_forward), \
            mock.patch.object(SepConvGRU, "prepare", release_gru_prepare), \
            mock.patch.object(SepConvGRU, "step", release_gru_step), \
            mock.patch.object(raft_msf_model, "convex_upsample", release_upsample), \
            mock.patch.object(raft_msf_model, "reference_convex_upsample", release_upsample), \
            mock.patch.object(scene_flow_loss_module, "channel_norm", release_norm), \
            mock.patch.object(photometric_loss_module, "box_mean3", release_box_mean3):
        yield
