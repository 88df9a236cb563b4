"""The feature and context encoders' inference formulation with norms, activations and adds fused.

:class:`FusedEncoder` runs an eval-mode :class:`~raft_msf.model.encoder.BasicEncoder` (float32,
CPU) with fewer passes over its large maps: every convolution goes through oneDNN
(``torch.ops.mkldnn._convolution_pointwise`` with the dense weight: the bits of ``F.conv2d``)
and writes channels-last;

- after a convolution without a norm (the context encoder, its batch norms folded by
  :func:`~raft_msf.model.encoder.fold_batch_norms`) the ReLU is oneDNN's post-op and
  ReLU(skip + y) one in-place pass (``aten._add_relu_``);
- after a convolution with an instance norm (the feature encoder) the norm, the ReLU and
  ReLU(skip + y) are :func:`~raft_msf.ops.normalization.instance_norm_`, in place on the fresh
  convolution output: two passes where torch's ops take five and two new maps.

The values are the encoder's within float tolerance (the instance norm's statistics are summed
in another order; without instance norms the bits are the same). The copy holds the weights as
buffers and no sub-modules, so nothing inside it can be hooked: its intermediate maps are
overwritten in place. Inference only (no autograd).
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional

import torch
from torch import Tensor, nn

from ..ops.normalization import instance_norm_
from .encoder import BasicEncoder, InstanceNorm2d, ResidualBlock
from .packed import packing_available

__all__ = ["FusedEncoder"]


class _Conv(NamedTuple):
    """One convolution (names of its weight and bias buffers, stride, padding) and the norm after it."""

    weight: str
    bias: Optional[str]
    stride: List[int]
    padding: List[int]
    norm_eps: Optional[float]  # an instance norm's eps; None: no norm after the convolution


def _fusable_norm(norm: nn.Module) -> bool:
    return type(norm) is nn.Identity or (type(norm) is InstanceNorm2d and not norm.affine
                                         and not norm.track_running_stats)


def _fusable_conv(conv: nn.Module) -> bool:
    return (type(conv) is nn.Conv2d and conv.groups == 1 and tuple(conv.dilation) == (1, 1)
            and conv.padding_mode == "zeros" and not isinstance(conv.padding, str)
            and conv.weight.dtype == torch.float32 and conv.weight.device.type == "cpu")


class FusedEncoder(nn.Module):
    """Inference-only copy of an eval-mode float32 CPU :class:`BasicEncoder` with fused norms (see the module).

    Args:
        encoder: a BasicEncoder whose norms are all plain instance norms (no affine parameters,
            no running statistics) or ``nn.Identity`` (folded batch norms, ``norm="none"``);
            :meth:`supports` says whether it qualifies.

    Shape:
        - Input: (B, 3, H, W) float32 CPU, any memory format (channels-last is read without a copy).
        - Output: (B, output_dim, H/8, W/8), channels-last.
    """

    def __init__(self, encoder: BasicEncoder):
        super().__init__()
        if not self.supports(encoder):
            raise ValueError("encoder must be an eval-mode float32 CPU BasicEncoder whose norms are plain instance "
                             "norms or nn.Identity (fold its batch norms first), with ungrouped zero-padded convolutions")
        self.output_dim = encoder.conv2.out_channels
        self.stem = self._take(encoder.conv1, encoder.norm1)
        self.blocks = [(self._take(b.conv1, b.norm1), self._take(b.conv2, b.norm2),
                        None if b.downsample is None else self._take(b.downsample[0], b.downsample[1]))
                       for layer in (encoder.layer1, encoder.layer2, encoder.layer3) for b in layer]
        self.head = self._take(encoder.conv2, None)

    @staticmethod
    def supports(encoder: nn.Module) -> bool:
        """True for an eval-mode float32 CPU BasicEncoder this class can run (see Args), on a torch
        build whose oneDNN ops work (:func:`~raft_msf.model.packed.packing_available`)."""
        if type(encoder) is not BasicEncoder or encoder.training or not packing_available():
            return False
        blocks = [b for layer in (encoder.layer1, encoder.layer2, encoder.layer3) for b in layer]
        if not all(type(b) is ResidualBlock for b in blocks):
            return False
        norms = [encoder.norm1] + [n for b in blocks for n in (b.norm1, b.norm2)]
        convs = [encoder.conv1, encoder.conv2] + [c for b in blocks for c in (b.conv1, b.conv2)]
        for b in blocks:
            if b.downsample is not None:
                if len(b.downsample) != 2:
                    return False
                convs.append(b.downsample[0])
                norms.append(b.downsample[1])
        return all(map(_fusable_norm, norms)) and all(map(_fusable_conv, convs))

    def _take(self, conv: nn.Conv2d, norm: Optional[nn.Module]) -> _Conv:
        index = len(self._buffers) // 2
        weight, bias = f"weight{index}", f"bias{index}"
        # channels-last, as oneDNN takes it for channels-last maps (else it is converted on every call)
        self.register_buffer(weight, conv.weight.detach().clone(memory_format=torch.channels_last))
        self.register_buffer(bias, None if conv.bias is None else conv.bias.detach().clone())
        eps = float(norm.eps) if isinstance(norm, InstanceNorm2d) else None
        return _Conv(weight, bias if conv.bias is not None else None, [int(s) for s in conv.stride],
                     [int(p) for p in conv.padding], eps)

    def _conv(self, x: Tensor, conv: _Conv, relu: bool, residual: Optional[Tensor] = None) -> Tensor:
        """conv(x), then its norm, ReLU (when ``relu``) and ``act(y + residual)``; see instance_norm_."""
        fuse_relu = relu and conv.norm_eps is None
        y = torch.ops.mkldnn._convolution_pointwise(
            x, self._buffers[conv.weight], None if conv.bias is None else self._buffers[conv.bias], conv.padding,
            conv.stride, [1, 1], 1, "relu" if fuse_relu else "none", [], "")
        if conv.norm_eps is not None:
            return instance_norm_(y, residual, conv.norm_eps, relu)
        if residual is None:
            return y
        return torch.ops.aten._add_relu_(y, residual) if relu else y.add_(residual)

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"x must be a (B, 3, H, W) image tensor, got {tuple(x.shape)}")
        if x.dtype != torch.float32 or x.device.type != "cpu":
            raise ValueError(f"x must be float32 on the CPU (a FusedEncoder's weights are), got {x.dtype} on {x.device}")
        if torch.is_grad_enabled() and x.requires_grad:
            raise RuntimeError("FusedEncoder is inference-only (no autograd); use the original BasicEncoder")
        with torch.no_grad():
            y = self._conv(x.contiguous(memory_format=torch.channels_last), self.stem, relu=True)
            for conv1, conv2, downsample in self.blocks:
                skip = y if downsample is None else self._conv(y, downsample, relu=False)
                y = self._conv(self._conv(y, conv1, relu=True), conv2, relu=True, residual=skip)
            return self._conv(y, self.head, relu=False)

    def extra_repr(self) -> str:
        norms = {"instance" if c.norm_eps is not None else "none"
                 for c in [self.stem] + [c for block in self.blocks for c in block if c is not None]}
        return f"output_dim={self.output_dim}, blocks={len(self.blocks)}, norms={'/'.join(sorted(norms))}"
