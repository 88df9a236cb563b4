"""Update block of RAFT-MSF: motion encoder, SepConvGRU, disparity / scene-flow heads, mask head.

Sizes follow the RAFT-MSF release (REFERENCE.md §3.1); every width is an argument so that a
small CPU model uses the same classes.
"""

from __future__ import annotations

import copy
from typing import Dict, NamedTuple, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..ops.gates import gru_gates_, gru_update_
from .packed import (PackedConv2d, check_map_size, pack_convolutions, pack_weight, packed_conv2d, packable,
                     packing_available)
from .upsample import bilinear_mask_logits

__all__ = ["MotionEncoder", "GRUPass", "GRUContext", "SepConvGRU", "PackedSepConvGRU", "UpdateHead", "UpdateBlock",
           "pack_update_block"]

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
        motion = self.relu(self.conv(features))
        if getattr(self.conv, "pad_outputs", 0) == STATE_CHANNELS:
            # the snapshot's output convolution (pack_update_block) left its last channels (zeros) for the states
            motion[:, -STATE_CHANNELS:] = torch.cat([flow, disp, sf], dim=1)
            return motion
        if motion.is_contiguous(memory_format=torch.channels_last) and not motion.is_contiguous():
            # packed convolutions (a snapshot): one channels-last map (the concatenation along the
            # channels of the (B, H, W, C) views), so the GRU does not convert the result again
            parts = [t.permute(0, 2, 3, 1) for t in (motion, flow, disp, sf)]
            return torch.cat(parts, dim=3).permute(0, 3, 1, 2)
        return torch.cat([motion, flow, disp, sf], dim=1)


class GRUPass(NamedTuple):
    """One pass (1x5 or 5x1) of :class:`SepConvGRU` with its constant input folded in.

    ``weight_zr`` (2 hidden, hidden + motion, kh, kw): conv_z's and conv_r's weights over [h, motion]
    stacked (z first); ``weight_q`` (hidden, hidden + motion, kh, kw) likewise for conv_q over
    [r * h, motion]; ``context_zr`` (B, 2 hidden, h, w) and ``context_q`` (B, hidden, h, w): the
    context's share of those convolutions plus their biases. In a GRU whose convolutions are
    :class:`~raft_msf.model.packed.PackedConv2d` (an :func:`~raft_msf.model.optimize` snapshot) the
    two weights are packed for oneDNN (:func:`~raft_msf.model.packed.pack_weight`) and the maps
    are channels-last.
    """

    weight_zr: Tensor
    context_zr: Tensor
    weight_q: Tensor
    context_q: Tensor


class GRUContext(NamedTuple):
    """The GRU's per-image constants (:meth:`SepConvGRU.prepare`): one :class:`GRUPass` per pass."""

    horizontal: GRUPass
    vertical: GRUPass


def _tanh_(x: Tensor) -> Tensor:
    """tanh in place (no autograd); float32 as 2 sigmoid(2x) - 1.

    In float32 that is within 2e-7 of torch.tanh and was about 4x faster on the AMD EPYC host
    (torch 2.13, 2 threads; benchmarks/model_ops.py, benchmarks/README.md). Other dtypes keep
    torch's tanh: in bfloat16 the rounding of sigmoid(2x) near 0.5 would cost 2^-8 absolute.
    """
    if x.dtype != torch.float32:
        return x.tanh_()
    return x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


class SepConvGRU(nn.Module):
    """Separable convolutional GRU (RAFT): a 1x5 pass then a 5x1 pass, each
    z = sigma(conv_z[h, x]), r = sigma(conv_r[h, x]), q = tanh(conv_q[r*h, x]), h = (1 - z) h + z q,
    with x = [context, motion] (``context_dim`` leading channels of x that stay the same over
    the iterations of one image).

    Execution: a convolution is linear in its input channels, so conv(W, [h, context, motion])
    = conv(W_h,m, [h, motion]) + conv(W_context, context); :meth:`prepare` computes the
    context's share (with the biases) once per image, and :meth:`step` runs one update on
    [h, motion] only: a third fewer multiply-adds per iteration at the release's sizes, the
    same result up to float reassociation. z and r come from one convolution (conv_z's and
    conv_r's weights stacked along the output channels), the update is ``torch.lerp(h, q, z)``.
    In eval mode without autograd, r * h is written into the hidden part of the [h, motion]
    input in place and float32 tanh is computed as 2 sigmoid(2x) - 1 (:func:`_tanh_`, within 2e-7).
    With packed weights (an :func:`~raft_msf.model.optimize` snapshot, float32) the gates and the
    update are the ops :func:`~raft_msf.ops.gates.gru_gates_` and :func:`~raft_msf.ops.gates.gru_update_`,
    one pass each on the convolutions' outputs. The parameters stay the six separate convs (the
    released state-dict layout).
    """

    def __init__(self, hidden_dim: int = 128, input_dim: int = 256, context_dim: int = 0):
        super().__init__()
        if not 0 <= context_dim <= input_dim:
            raise ValueError(f"context_dim must be in [0, input_dim={input_dim}], got {context_dim}")
        ch = hidden_dim + input_dim
        self.hidden_dim = hidden_dim
        self.context_dim = context_dim
        self.convz1 = nn.Conv2d(ch, hidden_dim, (1, 5), padding=(0, 2))
        self.convr1 = nn.Conv2d(ch, hidden_dim, (1, 5), padding=(0, 2))
        self.convq1 = nn.Conv2d(ch, hidden_dim, (1, 5), padding=(0, 2))
        self.convz2 = nn.Conv2d(ch, hidden_dim, (5, 1), padding=(2, 0))
        self.convr2 = nn.Conv2d(ch, hidden_dim, (5, 1), padding=(2, 0))
        self.convq2 = nn.Conv2d(ch, hidden_dim, (5, 1), padding=(2, 0))

    def _split(self, weight: Tensor) -> Tuple[Tensor, Tensor]:
        """A conv weight over [h, context, motion] -> (weight over [h, motion], weight over context)."""
        hd, cd = self.hidden_dim, self.context_dim
        return torch.cat([weight[:, :hd], weight[:, hd + cd:]], dim=1), weight[:, hd:hd + cd]

    def _context_term(self, context: Tensor, weight: Tensor, bias: Tensor, padding) -> Tensor:
        if self.context_dim == 0:
            return bias.view(1, -1, 1, 1)
        return F.conv2d(context, weight, bias, padding=padding)

    def _prepare_pass(self, context: Tensor, convz: nn.Conv2d, convr: nn.Conv2d, convq: nn.Conv2d) -> GRUPass:
        w_zr, c_zr = self._split(torch.cat([convz.weight, convr.weight]))
        w_q, c_q = self._split(convq.weight)
        padding = convz.padding
        packed = isinstance(convz, PackedConv2d)
        if packed:  # the snapshot's layout: channels-last maps, weights packed once per image
            context = context.contiguous(memory_format=torch.channels_last)
        passes = GRUPass(w_zr, self._context_term(context, c_zr, torch.cat([convz.bias, convr.bias]), padding),
                         w_q, self._context_term(context, c_q, convq.bias, padding))
        if packed:  # packed for this image's x = [h, motion] (no reorder by oneDNN on every step)
            padding = list(padding)
            b, _, height, width = context.shape
            passes = passes._replace(weight_zr=pack_weight(w_zr, padding, (b, w_zr.shape[1], height, width)),
                                     weight_q=pack_weight(w_q, padding, (b, w_q.shape[1], height, width)))
        return passes

    def prepare(self, context: Tensor) -> GRUContext:
        """(B, context_dim, h, w) context features -> the constants of :meth:`step` for this image."""
        if context.dim() != 4 or context.shape[1] != self.context_dim:
            raise ValueError(f"context must be (B, {self.context_dim}, h, w), got {tuple(context.shape)}")
        return GRUContext(self._prepare_pass(context, self.convz1, self.convr1, self.convq1),
                          self._prepare_pass(context, self.convz2, self.convr2, self.convq2))

    @staticmethod
    def _conv(x: Tensor, weight: Tensor, padding: Tuple[int, int], context: Tensor) -> Tensor:
        """conv(x) + context: a new map (the context's share of the convolution and the biases added)."""
        if weight.is_mkldnn:
            return packed_conv2d(x, weight, list(padding), context)
        return F.conv2d(x, weight, padding=padding).add_(context)

    def _pass(self, h: Tensor, motion: Tensor, p: GRUPass) -> Tensor:
        padding = (p.weight_q.shape[-2] // 2, p.weight_q.shape[-1] // 2)
        x = torch.cat([h, motion], dim=1)
        if p.weight_zr.is_mkldnn and h.dtype == torch.float32 and not (
                torch.is_grad_enabled() or self.training or torch.compiler.is_compiling()):
            # the snapshot: the gates and the update as two in-place ops on the convolutions' outputs
            zr = gru_gates_(self._conv(x, p.weight_zr, padding, p.context_zr), x, self.hidden_dim)
            return gru_update_(self._conv(x, p.weight_q, padding, p.context_q), h, zr[:, :self.hidden_dim])
        # in place on the convolutions' fresh outputs (no new map per step; the same values)
        zr = self._conv(x, p.weight_zr, padding, p.context_zr).sigmoid_()
        z, r = zr.split(self.hidden_dim, dim=1)
        # autograd: the zr convolution keeps x for its backward; training mode: the no-grad passes
        # of training (the right view's) keep training's float bits; torch.compile: inductor, which
        # fuses these ops itself, computed a wrong estimate with the in-place write into x (torch 2.13)
        if torch.is_grad_enabled() or self.training or torch.compiler.is_compiling():
            q = torch.tanh(self._conv(torch.cat([r * h, motion], dim=1), p.weight_q, padding, p.context_q))
        else:  # x is free again: its hidden part becomes r * h in place
            x[:, :self.hidden_dim].mul_(r)
            q = _tanh_(self._conv(x, p.weight_q, padding, p.context_q))
        return torch.lerp(h, q, z)

    def step(self, h: Tensor, motion: Tensor, context: GRUContext) -> Tensor:
        """One update of the hidden state h (B, hidden, h, w) from the motion features (the non-context part of x)."""
        if context.horizontal.weight_zr.is_mkldnn:  # packed: [h, motion] channels-last for oneDNN
            h = h.contiguous(memory_format=torch.channels_last)
            motion = motion.contiguous(memory_format=torch.channels_last)
        return self._pass(self._pass(h, motion, context.horizontal), motion, context.vertical)

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        """One update from the full input x = [context, motion] (prepare + step)."""
        return self.step(h, x[:, self.context_dim:], self.prepare(x[:, :self.context_dim]))


class PackedSepConvGRU(SepConvGRU):
    """A snapshot's :class:`SepConvGRU` for one map size: :meth:`prepare`'s weights made once.

    Per pass, the stacked z/r weight and the q weight over [h, motion] and the context's share of
    both (with the biases) as :class:`~raft_msf.model.packed.PackedConv2d` copies, each packed for
    its input on the (B, h, w) ``map_size``; :meth:`prepare` then only runs the two context
    convolutions per pass, where :class:`SepConvGRU` splits, stacks and packs the weights for every
    image (9.4 ms per 256x832 call with its context convolutions at 412 GFLOP/s, AMD EPYC Zen 5;
    benchmarks/README.md). The six convolutions stay and are the whole state dict; the packed
    copies are derived from them, not registered, and made again after ``load_state_dict``
    (as :class:`~raft_msf.model.packed.PackedConv2d` repacks). :meth:`step` is
    :class:`SepConvGRU`'s on the prepared passes.

    Args:
        gru: a SepConvGRU with ``context_dim`` > 0 whose convolutions are packable (float32, CPU).
        map_size: (B, h, w) of the maps the GRU will run on (other sizes run too, with the same values).
    """

    def __init__(self, gru: SepConvGRU, map_size: Sequence[int]):
        nn.Module.__init__(self)
        size = check_map_size(map_size)
        if type(gru) is not SepConvGRU or gru.context_dim == 0 or size is None:
            raise ValueError("PackedSepConvGRU needs a SepConvGRU with context_dim > 0 and a map_size (B, h, w), got "
                             f"{type(gru).__name__} with context_dim {getattr(gru, 'context_dim', None)}, {map_size!r}")
        self.hidden_dim, self.context_dim, self.map_size = gru.hidden_dim, gru.context_dim, size
        for name in ("convz1", "convr1", "convq1", "convz2", "convr2", "convq2"):
            setattr(self, name, copy.deepcopy(getattr(gru, name)))
        self._pack_passes()
        self.register_load_state_dict_post_hook(_repack_gru_passes)

    def _pack_passes(self) -> None:
        # a plain tuple, not sub-modules: derived copies, outside the state dict
        self.passes = (self._pack_pass(self.convz1, self.convr1, self.convq1, self.map_size),
                       self._pack_pass(self.convz2, self.convr2, self.convq2, self.map_size))

    def _pack_pass(self, convz: nn.Module, convr: nn.Module, convq: nn.Module, size) -> Dict[str, PackedConv2d]:
        with torch.no_grad():
            w_zr, c_zr = self._split(torch.cat([convz.weight, convr.weight]))
            w_q, c_q = self._split(convq.weight)
            parts = {"zr": (w_zr, None), "q": (w_q, None), "context_zr": (c_zr, torch.cat([convz.bias, convr.bias])),
                     "context_q": (c_q, convq.bias)}
            packed = {}
            for name, (weight, bias) in parts.items():
                conv = nn.Conv2d(weight.shape[1], weight.shape[0], tuple(weight.shape[-2:]), padding=convz.padding,
                                 bias=bias is not None)
                conv.weight.copy_(weight)
                if bias is not None:
                    conv.bias.copy_(bias)
                packed[name] = PackedConv2d(conv, input_size=(size[0], weight.shape[1], size[1], size[2]))
        return packed

    def prepare(self, context: Tensor) -> GRUContext:
        if context.dim() != 4 or context.shape[1] != self.context_dim:
            raise ValueError(f"context must be (B, {self.context_dim}, h, w), got {tuple(context.shape)}")
        context = context.contiguous(memory_format=torch.channels_last)
        return GRUContext(*(GRUPass(p["zr"].packed_weight, p["context_zr"](context), p["q"].packed_weight,
                                    p["context_q"](context)) for p in self.passes))


def _repack_gru_passes(gru: PackedSepConvGRU, incompatible_keys) -> None:
    """load_state_dict post-hook (module level, so a snapshot pickles): the passes follow the loaded convolutions."""
    gru._pack_passes()


class UpdateHead(nn.Sequential):
    """Three 3x3 convs, LeakyReLU(0.1) between them: in_dim -> dims[0] -> dims[1] -> out_dim."""

    def __init__(self, in_dim: int, out_dim: int, dims: Sequence[int] = (64, 32)):
        super().__init__(
            nn.Conv2d(in_dim, dims[0], 3, padding=1), nn.LeakyReLU(0.1),
            nn.Conv2d(dims[0], dims[1], 3, padding=1), nn.LeakyReLU(0.1),
            nn.Conv2d(dims[1], out_dim, 3, padding=1),
        )


class UpdateBlock(nn.Module):
    """One refinement step: (net, context, corr, flow, disp_logit, sf) -> (net, mask, delta_disp_logit, delta_sf).

    ``context`` is :meth:`prepare` of the context features ``inp`` (B, context_dim, h, w), made
    once per image and shared by its iterations.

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
        self.gru = SepConvGRU(hidden_dim, context_dim + motion_dim, context_dim)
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

    def prepare(self, inp: Tensor) -> GRUContext:
        """The GRU's constants of the context features inp (B, context_dim, h, w) for every iteration."""
        return self.gru.prepare(inp)

    def forward(self, net: Tensor, context: GRUContext, corr: Tensor, flow: Tensor, disp_logit: Tensor,
                sf: Tensor, need_mask: bool = True,
                heads_channels_last: bool = False) -> Tuple[Tensor, Optional[Tensor], Tensor, Tensor]:
        """``need_mask=False`` skips the mask head (mask None): an iteration whose output is not upsampled.

        ``heads_channels_last=True`` runs the three heads on one channels-last copy of the new
        hidden state, so their outputs (the mask included) come back channels-last: the float32
        CPU inference layout, in which oneDNN's convolutions and the convex_upsample kernel are
        faster (benchmarks/README.md). The values equal the contiguous run's within float tolerance.
        """
        motion = self.encoder(corr, flow, disp_logit, sf)
        net = self.gru.step(net, motion, context)
        heads_in = net.contiguous(memory_format=torch.channels_last) if heads_channels_last else net
        mask = None
        if need_mask:
            mask = self.mask(heads_in.detach() if self.mask_detach else heads_in)
        return net, mask, self.disp_head(heads_in), self.sf_head(heads_in)


def pack_update_block(block: UpdateBlock, map_size: Optional[Sequence[int]] = None) -> UpdateBlock:
    """The float32 CPU inference copy of an update block (the original is not touched).

    :func:`~raft_msf.model.packed.pack_convolutions` of it (``map_size`` (B, h, w): the 1/8
    resolution grid its weights are packed for; None: oneDNN's default blocking), and the motion encoder's output
    convolution packed with its ReLU as post-op and ``STATE_CHANNELS`` zero output channels
    appended, into which the encoder writes the raw states instead of concatenating them (the
    same values; the 128-channel convolution also ran faster than the 122-channel one on the AMD
    EPYC Zen 5: :class:`~raft_msf.model.packed.PackedConv2d`). With a ``map_size`` the GRU becomes a
    :class:`PackedSepConvGRU` (its per-image weights made once). Without oneDNN packing, the copy
    as :func:`pack_convolutions` makes it.
    """
    size = check_map_size(map_size)
    packed = copy.deepcopy(block)
    encoder = packed.encoder
    if packing_available() and packable(encoder.conv) and type(encoder.relu) is nn.ReLU:
        encoder.conv = PackedConv2d(encoder.conv, encoder.relu, pad_outputs=STATE_CHANNELS,
                                    input_size=None if size is None else (size[0], encoder.conv.in_channels, *size[1:]))
        encoder.relu = nn.Identity()
    packed = pack_convolutions(packed, map_size)
    gru = packed.gru
    if size is not None and gru.context_dim > 0 and isinstance(gru.convz1, PackedConv2d):
        packed.gru = PackedSepConvGRU(gru, size)
    return packed
