"""Feature and context encoders (RAFT's BasicEncoder, output at 1/8 of the input).

Layout (RAFT core/extractor.py, REFERENCE.md §2.1), with the stage widths as arguments:
conv 7x7/2 (3 -> dims[0]) + norm + ReLU; 2 residual blocks at dims[0]; a stride-2 block to
dims[1] and one more; a stride-2 block to dims[2] and one more; conv 1x1 dims[2] -> output_dim.
The defaults (64, 96, 128) are RAFT's / RAFT-MSF's.

The encoders keep the memory format of their input: a channels-last image runs every layer
channels-last (the model's float32 CPU inference does, see RAFTMSF._channels_last).
"""

from __future__ import annotations

import copy
from typing import List, Literal, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["NormKind", "InstanceNorm2d", "make_norm", "ResidualBlock", "BasicEncoder", "fold_batch_norms"]

NormKind = Literal["instance", "batch", "group", "none"]


class InstanceNorm2d(nn.InstanceNorm2d):
    """``nn.InstanceNorm2d`` (no affine parameters, no running statistics: RAFT's) that keeps a channels-last input channels-last.

    torch's instance norm makes a channels-last (B, C, H, W) input contiguous and back (two
    copies: 10.0 vs 3.2 ms on a contiguous input for 1x64x128x416, AMD EPYC, 2 threads,
    ``benchmarks/model_ops.py``). Here each image is normalised as a batch norm in training
    mode over its own (1, C, H, W) slice, which is the same statistic (biased variance over
    H x W per channel) and has a channels-last kernel (0.9 ms). Other inputs (contiguous,
    affine or tracked variants) take torch's instance norm.
    """

    def forward(self, x: Tensor) -> Tensor:
        channels_last = x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last)
        if not channels_last or self.affine or self.track_running_stats:
            return super().forward(x)
        parts = [F.batch_norm(x[i:i + 1], None, None, training=True, eps=self.eps) for i in range(x.shape[0])]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)


def make_norm(kind: NormKind, channels: int) -> nn.Module:
    """Normalisation layer by name: instance (no affine params, as RAFT), batch, group (channels/8 groups) or none."""
    if kind == "instance":
        return InstanceNorm2d(channels)
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(max(1, channels // 8), channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"norm must be one of 'instance', 'batch', 'group', 'none', got {kind!r}")


class ResidualBlock(nn.Module):
    """y = ReLU(N(conv3x3(x))); y = ReLU(N(conv3x3(y))); out = ReLU(skip(x) + y).

    skip is the identity, or conv1x1(stride) + N when the stride or the width changes.
    """

    def __init__(self, in_planes: int, planes: int, norm: NormKind, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1)
        self.norm1 = make_norm(norm, planes)
        self.norm2 = make_norm(norm, planes)
        self.relu = nn.ReLU(inplace=True)
        if stride != 1 or in_planes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, 1, stride=stride), make_norm(norm, planes))
        else:
            self.downsample = None

    def forward(self, x: Tensor) -> Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        skip = x if self.downsample is None else self.downsample(x)
        return self.relu(skip + y)


class BasicEncoder(nn.Module):
    """Image (B, 3, H, W) -> features (B, output_dim, H/8, W/8) (sizes divisible by 8).

    Args:
        output_dim: channels of the output (RAFT-MSF: 256 for both fnet and cnet).
        norm: 'instance' for the feature encoder, 'batch' for the context encoder.
        dims: widths of the three stages (RAFT: 64, 96, 128).
    """

    def __init__(self, output_dim: int = 256, norm: NormKind = "instance", dims: Sequence[int] = (64, 96, 128)):
        super().__init__()
        if len(dims) != 3 or any(int(d) < 1 for d in dims):
            raise ValueError(f"dims must be three positive stage widths, got {tuple(dims)}")
        d0, d1, d2 = (int(d) for d in dims)
        self.conv1 = nn.Conv2d(3, d0, 7, stride=2, padding=3)
        self.norm1 = make_norm(norm, d0)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(ResidualBlock(d0, d0, norm, 1), ResidualBlock(d0, d0, norm, 1))
        self.layer2 = nn.Sequential(ResidualBlock(d0, d1, norm, 2), ResidualBlock(d1, d1, norm, 1))
        self.layer3 = nn.Sequential(ResidualBlock(d1, d2, norm, 2), ResidualBlock(d2, d2, norm, 1))
        self.conv2 = nn.Conv2d(d2, output_dim, 1)
        # RAFT's init: Kaiming-normal (fan_out, relu) conv weights (biases keep PyTorch's default),
        # norm weight 1 and bias 0.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.InstanceNorm2d, nn.GroupNorm)):
                if m.weight is not None:
                    nn.init.ones_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        x = self.relu1(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        return self.conv2(x)


def _conv_norm_pairs(encoder: BasicEncoder) -> List[Tuple[nn.Module, str, nn.Conv2d]]:
    """(owner, norm attribute or index, conv before that norm) for every norm of the encoder."""
    pairs: List[Tuple[nn.Module, str, nn.Conv2d]] = [(encoder, "norm1", encoder.conv1)]
    for block in encoder.modules():
        if isinstance(block, ResidualBlock):
            pairs += [(block, "norm1", block.conv1), (block, "norm2", block.conv2)]
            if block.downsample is not None:
                pairs.append((block.downsample, "1", block.downsample[0]))
    return pairs


def _foldable(norm: nn.Module) -> bool:
    return isinstance(norm, nn.BatchNorm2d) and norm.track_running_stats and norm.running_mean is not None


def fold_batch_norms(encoder: BasicEncoder) -> BasicEncoder:
    """An inference copy of an eval-mode encoder with each batch norm folded into the conv before it.

    In eval mode a batch norm with running statistics is a per-channel affine map,
    y = (x - mean) * s + beta with s = gamma / sqrt(var + eps), so conv + norm is one conv with
    weight W * s and bias (b - mean) * s + beta: the same result up to float rounding, one pass
    over the map fewer per norm (the context encoder: 15 norms). Other norms (instance, group:
    statistics of the input) are kept. Returns ``encoder`` itself when it has nothing to fold.

    Raises:
        ValueError: the encoder is in training mode (its batch norms use batch statistics).
    """
    if encoder.training:
        raise ValueError("fold_batch_norms needs an encoder in eval mode (training-mode batch norm uses batch statistics)")
    if not any(_foldable(getattr(owner, attr)) for owner, attr, _ in _conv_norm_pairs(encoder)):
        return encoder
    folded = copy.deepcopy(encoder)
    with torch.no_grad():
        for owner, attr, conv in _conv_norm_pairs(folded):
            norm = getattr(owner, attr)
            if not _foldable(norm):
                continue
            scale = torch.rsqrt(norm.running_var + norm.eps)
            if norm.weight is not None:
                scale = scale * norm.weight
            bias = -norm.running_mean * scale if conv.bias is None else (conv.bias - norm.running_mean) * scale
            if norm.bias is not None:
                bias = bias + norm.bias
            conv.weight.mul_(scale.view(-1, 1, 1, 1))
            conv.bias = nn.Parameter(bias, requires_grad=False)
            setattr(owner, attr, nn.Identity())
    return folded
