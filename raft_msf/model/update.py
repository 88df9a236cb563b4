"""Update block of RAFT-MSF: motion encoder, SepConvGRU, disparity / scene-flow heads, mask head.

Sizes follow the RAFT-MSF release (REFERENCE.md §3.1); every width is an argument so that a
small CPU model uses the same classes.
"""

from __future__ import annotations

from typing import Dict, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .upsample import bilinear_mask_logits

__all__ = ["MotionEncoder", "SepConvGRU", "UpdateHead", "UpdateBlock"]

#: Raw state channels the motion encoder appends to its features: induced flow (2), disparity (1), scene flow (3).
STATE_CHANNELS = 6


def _two_convs(in_ch: int, dims: Sequence[int]) -> nn.Sequential:
    """7x7 conv + ReLU, 3x3 conv + ReLU: the motion encoder's branch for one state input."""
    return nn.Sequential(
        nn.Conv2d(in_ch, dims[0], 7, padding=3), nn.ReLU(inplace=True),
        nn.Conv2d(dims[0], dims[1], 3, padding=1), nn.ReLU(inplace=True),
    )


class MotionEncoder(nn.Module):
    """(corr, flow, disp, sf) -> (B, out_dim, h, w) motion features.

    Branches (all ReLU): corr 1x1 -> corr_dims[0], 3x3 -> corr_dims[1]; flow (2), disparity (1)
    and scene flow (3) each 7x7 -> state_dims[0], 3x3 -> state_dims[1]; a 3x3 conv over the
    concatenation to out_dim - 6 channels; output = concat(features, flow, disp, sf).

    Release defaults: corr 324 -> 256 -> 192, states 128 -> 64, 384 -> 122, output 128.
    """

    def __init__(self, corr_channels: int, corr_dims: Sequence[int] = (256, 192),
                 state_dims: Sequence[int] = (128, 64), out_dim: int = 128):
        super().__init__()
        if out_dim <= STATE_CHANNELS:
            raise ValueError(f"motion encoder out_dim must exceed {STATE_CHANNELS}, got {out_dim}")
        self.corr = nn.Sequential(
            nn.Conv2d(corr_channels, corr_dims[0], 1), nn.ReLU(inplace=True),
            nn.Conv2d(corr_dims[0], corr_dims[1], 3, padding=1), nn.ReLU(inplace=True),
        )
        self.flow = _two_convs(2, state_dims)
        self.disp = _two_convs(1, state_dims)
        self.sf = _two_convs(3, state_dims)
        self.conv = nn.Conv2d(corr_dims[1] + 3 * state_dims[1], out_dim - STATE_CHANNELS, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, corr: Tensor, flow: Tensor, disp: Tensor, sf: Tensor) -> Tensor:
        features = torch.cat([self.corr(corr), self.flow(flow), self.disp(disp), self.sf(sf)], dim=1)
        return torch.cat([self.relu(self.conv(features)), flow, disp, sf], dim=1)


class SepConvGRU(nn.Module):
    """Separable convolutional GRU (RAFT): a 1x5 pass then a 5x1 pass, each
    z = sigma(conv_z[h, x]), r = sigma(conv_r[h, x]), q = tanh(conv_q[r*h, x]), h = (1 - z) h + z q.

    Execution: z and r come from one convolution over [h, x] with conv_z's and conv_r's weights
    stacked along the output channels (one read of [h, x], one sigmoid), and the update is
    ``torch.lerp(h, q, z)``. The parameters stay the six separate convs (the released
    state-dict layout); the stacked weights are rebuilt per call while grad mode is on or
    under torch.compile (which folds them into the graph), and
    cached (keyed by the parameters' storage and version) under no_grad / inference_mode
    (parameters that are themselves inference tensors have no version: no cache).
    """

    def __init__(self, hidden_dim: int = 128, input_dim: int = 256):
        super().__init__()
        ch = hidden_dim + input_dim
        self.hidden_dim = hidden_dim
        self.convz1 = nn.Conv2d(ch, hidden_dim, (1, 5), padding=(0, 2))
        self.convr1 = nn.Conv2d(ch, hidden_dim, (1, 5), padding=(0, 2))
        self.convq1 = nn.Conv2d(ch, hidden_dim, (1, 5), padding=(0, 2))
        self.convz2 = nn.Conv2d(ch, hidden_dim, (5, 1), padding=(2, 0))
        self.convr2 = nn.Conv2d(ch, hidden_dim, (5, 1), padding=(2, 0))
        self.convq2 = nn.Conv2d(ch, hidden_dim, (5, 1), padding=(2, 0))
        self._zr_cache: Dict[int, Tuple[tuple, Tensor, Tensor]] = {}

    def _zr_params(self, convz: nn.Conv2d, convr: nn.Conv2d) -> Tuple[Tensor, Tensor]:
        """conv_z's and conv_r's weights and biases stacked (z first)."""
        if torch.compiler.is_compiling() or torch.is_grad_enabled():
            return torch.cat([convz.weight, convr.weight]), torch.cat([convz.bias, convr.bias])
        tensors = (convz.weight, convr.weight, convz.bias, convr.bias)
        if any(t.is_inference() for t in tensors):  # inference tensors have no version counter
            return torch.cat([convz.weight, convr.weight]), torch.cat([convz.bias, convr.bias])
        key = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors)
        cached = self._zr_cache.get(id(convz))
        if cached is None or cached[0] != key:
            with torch.no_grad():
                cached = (key, torch.cat([convz.weight, convr.weight]), torch.cat([convz.bias, convr.bias]))
            self._zr_cache[id(convz)] = cached
        return cached[1], cached[2]

    def _step(self, h: Tensor, x: Tensor, convz: nn.Conv2d, convr: nn.Conv2d, convq: nn.Conv2d) -> Tensor:
        weight, bias = self._zr_params(convz, convr)
        zr = torch.sigmoid(F.conv2d(torch.cat([h, x], dim=1), weight, bias, padding=convz.padding))
        z, r = zr.split(self.hidden_dim, dim=1)
        q = torch.tanh(convq(torch.cat([r * h, x], dim=1)))
        return torch.lerp(h, q, z)

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        h = self._step(h, x, self.convz1, self.convr1, self.convq1)
        return self._step(h, x, self.convz2, self.convr2, self.convq2)


class UpdateHead(nn.Sequential):
    """Three 3x3 convs, LeakyReLU(0.1) between them: in_dim -> dims[0] -> dims[1] -> out_dim."""

    def __init__(self, in_dim: int, out_dim: int, dims: Sequence[int] = (64, 32)):
        super().__init__(
            nn.Conv2d(in_dim, dims[0], 3, padding=1), nn.LeakyReLU(0.1),
            nn.Conv2d(dims[0], dims[1], 3, padding=1), nn.LeakyReLU(0.1),
            nn.Conv2d(dims[1], out_dim, 3, padding=1),
        )


class UpdateBlock(nn.Module):
    """One refinement step: (net, inp, corr, flow, disp_logit, sf) -> (net, mask, delta_disp_logit, delta_sf).

    Args:
        corr_channels: channels of the correlation lookup (levels * (2r + 1)^2).
        hidden_dim: GRU hidden state channels.
        context_dim: context feature channels (GRU input = context + motion features).
        motion_corr_dims, motion_state_dims, motion_dim: motion encoder widths (see MotionEncoder).
        head_dims: hidden widths of the disparity and scene-flow heads.
        mask_dim: hidden width of the mask head (conv3x3 -> mask_dim, ReLU, conv1x1 -> 9 * factor^2).
        upsample_factor: convex upsampling factor (8 for features at 1/8).
        mask_detach: feed the mask head the detached hidden state (the release), so the
            upsampling loss does not reach the GRU through the mask branch.
        mask_init: ``"bilinear"`` starts the mask head's last conv at zero weights and the bias of
            :func:`~raft_msf.model.upsample.bilinear_mask_logits` (convex upsampling = bilinear
            interpolation at first); ``"default"`` keeps PyTorch's init (the release).
    """

    def __init__(self, corr_channels: int, hidden_dim: int = 128, context_dim: int = 128,
                 motion_corr_dims: Sequence[int] = (256, 192), motion_state_dims: Sequence[int] = (128, 64),
                 motion_dim: int = 128, head_dims: Sequence[int] = (64, 32), mask_dim: int = 256,
                 upsample_factor: int = 8, mask_detach: bool = True, mask_init: str = "default"):
        super().__init__()
        self.mask_detach = mask_detach
        self.encoder = MotionEncoder(corr_channels, motion_corr_dims, motion_state_dims, motion_dim)
        self.gru = SepConvGRU(hidden_dim, context_dim + motion_dim)
        self.disp_head = UpdateHead(hidden_dim, 1, head_dims)
        self.sf_head = UpdateHead(hidden_dim, 3, head_dims)
        # No 0.25 factor on the mask (the release dropped RAFT's multiplication).
        self.mask = nn.Sequential(
            nn.Conv2d(hidden_dim, mask_dim, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(mask_dim, 9 * upsample_factor**2, 1),
        )
        if mask_init == "bilinear":
            last = self.mask[-1]
            with torch.no_grad():
                last.weight.zero_()
                last.bias.copy_(bilinear_mask_logits(upsample_factor))
        elif mask_init != "default":
            raise ValueError(f"mask_init must be 'bilinear' or 'default', got {mask_init!r}")

    def forward(self, net: Tensor, inp: Tensor, corr: Tensor, flow: Tensor, disp_logit: Tensor,
                sf: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        motion = self.encoder(corr, flow, disp_logit, sf)
        net = self.gru(net, torch.cat([inp, motion], dim=1))
        mask = self.mask(net.detach() if self.mask_detach else net)
        return net, mask, self.disp_head(net), self.sf_head(net)
