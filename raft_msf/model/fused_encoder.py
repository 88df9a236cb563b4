"""The feature and context encoders' inference formulation with norms, activations and adds fused.

:class:`FusedEncoder` runs an eval-mode :class:`~raft_msf.model.encoder.BasicEncoder` (float32,
CPU) with fewer passes over its large maps: every convolution goes through oneDNN
(``torch.ops.mkldnn._convolution_pointwise`` with the dense weight, the bits of ``F.conv2d``, or
with it packed for a given image size: the same bits without oneDNN's reorder of the weight on
every call) and writes channels-last;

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

from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from ..ops.normalization import instance_norm_
from .encoder import BasicEncoder, InstanceNorm2d, ResidualBlock
from .packed import packing_available, positive_ints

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
        image_size: (H, W) of the images the copy is for, one at a time (the snapshot runs its
            encoders image by image): every weight is packed in the blocking oneDNN's convolution
            picks for its input then, where a dense weight is reordered by oneDNN on every call
            (fnet 61.5 -> 60.5 ms, cnet 56.4 -> 55.5 ms per 256x832 image; AMD EPYC Zen 5, 2
            threads, a development script; benchmarks/README.md). Other sizes run too, with the
            same bits. None: the dense weights.

    Shape:
        - Input: (B, 3, H, W) float32 CPU, any memory format (channels-last is read without a copy).
        - Output: (B, output_dim, H/8, W/8), channels-last.
    """

    def __init__(self, encoder: BasicEncoder, image_size: Optional[Sequence[int]] = None):
        super().__init__()
        if not self.supports(encoder):
            raise ValueError("encoder must be an eval-mode float32 CPU BasicEncoder whose norms are plain instance "
                             "norms or nn.Identity (fold its batch norms first), with ungrouped zero-padded convolutions")
        self.image_size = _check_image_size(image_size)
        self.output_dim = encoder.conv2.out_channels
        self.stem = self._take(encoder.conv1, encoder.norm1)
        self.blocks = [(self._take(b.conv1, b.norm1), self._take(b.conv2, b.norm2),
                        None if b.downsample is None else self._take(b.downsample[0], b.downsample[1]))
                       for layer in (encoder.layer1, encoder.layer2, encoder.layer3) for b in layer]
        self.head = self._take(encoder.conv2, None)
        self._pack()

    def _pack(self) -> None:
        """The packed weights for image_size (none without it), each for its convolution's input."""
        self._packed: Dict[str, Tensor] = {}
        if self.image_size is None:
            return

        def pack(conv: _Conv, hw: Tuple[int, int]) -> Tuple[int, int]:
            weight = self._buffers[conv.weight]
            with torch.no_grad():
                self._packed[conv.weight] = torch.ops.mkldnn._reorder_convolution_weight(
                    weight.contiguous(), conv.padding, conv.stride, [1, 1], 1, [1, weight.shape[1], *hw])
            kh, kw = weight.shape[-2:]
            return ((hw[0] + 2 * conv.padding[0] - kh) // conv.stride[0] + 1,
                    (hw[1] + 2 * conv.padding[1] - kw) // conv.stride[1] + 1)

        hw = pack(self.stem, self.image_size)
        for conv1, conv2, downsample in self.blocks:
            if downsample is not None:
                pack(downsample, hw)
            hw = pack(conv2, pack(conv1, hw))
        pack(self.head, hw)

    def _load_from_state_dict(self, *args, **kwargs) -> None:
        super()._load_from_state_dict(*args, **kwargs)
        self._pack()  # the packed copies follow the loaded weights

    # oneDNN tensors have no storage to copy or pickle: copies carry the dense weights and pack them again.
    def __getstate__(self):
        state = super().__getstate__().copy()
        del state["_packed"]
        return state

    def __setstate__(self, state) -> None:
        state.setdefault("image_size", None)  # a copy pickled before packing existed
        super().__setstate__(state)
        self._pack()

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
        weight = self._packed.get(conv.weight, self._buffers[conv.weight])
        y = torch.ops.mkldnn._convolution_pointwise(
            x, weight, None if conv.bias is None else self._buffers[conv.bias], conv.padding,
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
        size = "" if self.image_size is None else f", image_size={self.image_size}"
        return f"output_dim={self.output_dim}, blocks={len(self.blocks)}, norms={'/'.join(sorted(norms))}{size}"


def _check_image_size(image_size: Optional[Sequence[int]]) -> Optional[Tuple[int, int]]:
    """``image_size`` as (H, W), two positive ints; None stays None."""
    if image_size is None:
        return None
    size = positive_ints(image_size, 2)
    if size is None:
        raise ValueError(f"image_size must be (H, W) with positive ints, got {image_size!r}")
    return size
