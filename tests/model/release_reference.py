"""An independent model of the released RAFT-MSF forward pass, for the conversion tests.

Written from the release's documented behaviour (Bayrambai/raft-msf ``models/raft_sf.py``
``RAFT.run_raft``, ``models/update.py``, ``models/extractor.py``, ``models/corr.py``,
``utils/sceneflow_util.py``; REFERENCE.md sections 1.3-1.5 and 3), in pure torch functional calls
on a state dict under the release's own key names. It shares no code with ``raft_msf.model``.

Contents:

* :func:`release_layout`: every tensor of the released model, name -> shape, written out from the
  release's module layout (203 entries, the ``Restore keys`` of the release's evaluation log).
* :func:`random_release_state`: seeded random weights in that layout with non-trivial batch-norm
  running statistics (the shortcut batch norm stored twice, as ``norm3`` and ``downsample.1``).
* :func:`release_run_raft`: ``run_raft(image1, image2, K, input_size)``: per-iteration
  full-resolution disparity (fraction of W) and scene flow (metres), the first lookup with the raw
  logit x 0.3, the initial logit detached (so the init head takes no part in later updates), the
  mask head on the hidden state, convex upsampling with zero padding. ``training=True`` normalises
  the context encoder with the statistics of this call's batch and updates the running statistics
  in place, as the release's batch norm in training mode does (one call per direction).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Dict, List, Mapping, MutableMapping, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "RELEASE_WRAPPER_PREFIX",
    "FLOW_HEAD_LEFTOVERS",
    "release_layout",
    "random_release_state",
    "clone_state",
    "release_run_raft",
]

#: The release saves ``ModelAndLoss._model`` wrapped in DistributedDataParallel: keys start with this.
RELEASE_WRAPPER_PREFIX = "_model.module."

# Release constants (models/raft_sf.py, update.py, extractor.py).
_ENCODER_WIDTHS = (64, 96, 128)  # conv1 / layer1, layer2, layer3
_FEATURE_DIM = 256  # fnet output
_HIDDEN = _CONTEXT = 128  # cnet output split
_CORR_LEVELS, _CORR_RADIUS = 4, 4
_MAX_DISP = 0.3  # disparity = sigmoid(logit) * 0.3 (fraction of width)
_BASELINE = 0.54  # metres
_MIN_DEPTH, _MAX_DEPTH = 1e-3, 80.0  # depth clamp of disp2depth_kitti
_EPS = 1e-8  # disparity and projection guards
_LEAKY = 0.1  # LeakyReLU slope of the heads
_BN_MOMENTUM, _BN_EPS = 0.1, 1e-5  # nn.BatchNorm2d defaults
_IN_EPS = 1e-5  # nn.InstanceNorm2d default
_FACTOR = 8  # features at 1/8

#: RAFT's BasicUpdateBlock.flow_head (FlowHead(128, 256)): left in the release's first checkpoints.
FLOW_HEAD_LEFTOVERS = OrderedDict([
    ("update_block.flow_head.conv1.weight", (256, 128, 3, 3)),
    ("update_block.flow_head.conv1.bias", (256,)),
    ("update_block.flow_head.conv2.weight", (2, 256, 3, 3)),
    ("update_block.flow_head.conv2.bias", (2,)),
])


def _conv(layout: MutableMapping[str, Tuple[int, ...]], name: str, out_ch: int, in_ch: int, kh: int, kw: int) -> None:
    layout[f"{name}.weight"] = (out_ch, in_ch, kh, kw)
    layout[f"{name}.bias"] = (out_ch,)


def _batch_norm(layout: MutableMapping[str, Tuple[int, ...]], name: str, channels: int) -> None:
    for field in ("weight", "bias", "running_mean", "running_var"):
        layout[f"{name}.{field}"] = (channels,)
    layout[f"{name}.num_batches_tracked"] = ()


def _encoder(layout: MutableMapping[str, Tuple[int, ...]], name: str, output_dim: int, batch_norm: bool) -> None:
    """BasicEncoder: conv1 7x7/2, norm1, layer1..3 (two ResidualBlocks each), conv2 1x1; instance norm has no tensors."""
    widths = _ENCODER_WIDTHS
    _conv(layout, f"{name}.conv1", widths[0], 3, 7, 7)
    if batch_norm:
        _batch_norm(layout, f"{name}.norm1", widths[0])
    in_ch = widths[0]
    for layer, width in enumerate(widths, start=1):
        for block in range(2):
            prefix = f"{name}.layer{layer}.{block}"
            strided = layer > 1 and block == 0
            _conv(layout, f"{prefix}.conv1", width, in_ch, 3, 3)
            _conv(layout, f"{prefix}.conv2", width, width, 3, 3)
            if batch_norm:
                _batch_norm(layout, f"{prefix}.norm1", width)
                _batch_norm(layout, f"{prefix}.norm2", width)
                if strided:
                    _batch_norm(layout, f"{prefix}.norm3", width)
            if strided:
                _conv(layout, f"{prefix}.downsample.0", width, in_ch, 1, 1)
                if batch_norm:  # downsample = Sequential(conv, norm3): the same module under a second name
                    _batch_norm(layout, f"{prefix}.downsample.1", width)
            in_ch = width
    _conv(layout, f"{name}.conv2", output_dim, widths[-1], 1, 1)


def release_layout(flow_head: bool = False) -> "OrderedDict[str, Tuple[int, ...]]":
    """Name -> shape of every tensor of the released model's state dict (no wrapper prefix).

    ``flow_head=True`` adds RAFT's leftover ``update_block.flow_head`` tensors (removed from the
    published checkpoint by the release's clean_ckpt.py, REFERENCE.md 3.8).
    """
    layout: "OrderedDict[str, Tuple[int, ...]]" = OrderedDict()
    # RAFT.__init__ registers disp_head, sf_head, fnet, cnet, update_block in this order
    _conv(layout, "disp_head.0.0", 128, _FEATURE_DIM, 3, 3)
    _conv(layout, "disp_head.1.0", 1, 128, 3, 3)
    _conv(layout, "sf_head.0.0", 128, _FEATURE_DIM, 3, 3)
    _conv(layout, "sf_head.1.0", 3, 128, 3, 3)
    _encoder(layout, "fnet", _FEATURE_DIM, batch_norm=False)
    _encoder(layout, "cnet", _HIDDEN + _CONTEXT, batch_norm=True)
    ub = "update_block"
    corr_channels = _CORR_LEVELS * (2 * _CORR_RADIUS + 1) ** 2
    _conv(layout, f"{ub}.encoder.convc1", 256, corr_channels, 1, 1)
    _conv(layout, f"{ub}.encoder.convc2", 192, 256, 3, 3)
    for state, channels in (("f", 2), ("d", 1), ("sf", 3)):
        _conv(layout, f"{ub}.encoder.conv{state}1", 128, channels, 7, 7)
        _conv(layout, f"{ub}.encoder.conv{state}2", 64, 128, 3, 3)
    _conv(layout, f"{ub}.encoder.conv", 128 - 6, 192 + 3 * 64, 3, 3)
    gru_in = _HIDDEN + 128 + _HIDDEN  # [h, context, motion features]
    for gate in ("z", "r", "q"):
        _conv(layout, f"{ub}.gru.conv{gate}1", _HIDDEN, gru_in, 1, 5)
    for gate in ("z", "r", "q"):
        _conv(layout, f"{ub}.gru.conv{gate}2", _HIDDEN, gru_in, 5, 1)
    for head, out_ch in (("conv_sf", 3), ("conv_d1", 1)):
        _conv(layout, f"{ub}.{head}.0.0", 64, _HIDDEN, 3, 3)
        _conv(layout, f"{ub}.{head}.1.0", 32, 64, 3, 3)
        _conv(layout, f"{ub}.{head}.2.0", out_ch, 32, 3, 3)
    _conv(layout, f"{ub}.mask.0", 256, _HIDDEN, 3, 3)
    _conv(layout, f"{ub}.mask.2", 9 * _FACTOR * _FACTOR, 256, 1, 1)
    if flow_head:
        layout.update(FLOW_HEAD_LEFTOVERS)
    return layout


def random_release_state(seed: int = 0, flow_head: bool = False) -> Dict[str, Tensor]:
    """Seeded random tensors in :func:`release_layout` (no wrapper prefix).

    Convolutions: weights and biases uniform in +-1/sqrt(fan_in) (PyTorch's default range; over
    ten updates the disparity stays in 0.07-0.19 of the width and the scene flow within 0.3 m on
    the tests' pair). Batch norms: weight in [0.5, 1.5], bias N(0, 0.1), running mean N(0, 0.2),
    running variance in [0.5, 2], num_batches_tracked 1000; ``norm3`` and ``downsample.1`` of a
    block are the same tensors (one module under two names in the release; see :func:`clone_state`).
    """
    g = torch.Generator().manual_seed(seed)
    layout = release_layout(flow_head)
    state: Dict[str, Tensor] = {}
    for name, shape in layout.items():
        module, field = name.rsplit(".", 1)
        alias = module.replace(".downsample.1", ".norm3")
        if alias != module:  # the same tensor object, as one module's state is in the release
            state[name] = state[f"{alias}.{field}"]
            continue
        if field == "num_batches_tracked":
            state[name] = torch.tensor(1000, dtype=torch.long)
        elif field == "running_mean":
            state[name] = 0.2 * torch.randn(shape, generator=g)
        elif field == "running_var":
            state[name] = 0.5 + 1.5 * torch.rand(shape, generator=g)
        elif ".norm" in name or ".downsample.1." in name:
            state[name] = (0.5 + torch.rand(shape, generator=g)) if field == "weight" else 0.1 * torch.randn(shape, generator=g)
        else:
            in_ch, kh, kw = layout[f"{module}.weight"][1:]
            bound = (in_ch * kh * kw) ** -0.5
            state[name] = (2 * torch.rand(shape, generator=g) - 1) * bound
    return state


def clone_state(state: Mapping[str, Tensor]) -> Dict[str, Tensor]:
    """A copy of ``state`` whose ``downsample.1`` tensors are again the copies of their ``norm3``."""
    out: Dict[str, Tensor] = {}
    for name, value in state.items():
        alias = name.replace(".downsample.1.", ".norm3.")
        out[name] = out[alias] if alias != name and alias in out else value.clone()
    return out


# ---- the forward pass ---------------------------------------------------------------------------


def _conv2d(state: Mapping[str, Tensor], name: str, x: Tensor, stride: int = 1) -> Tensor:
    weight = state[f"{name}.weight"]
    kh, kw = weight.shape[-2:]
    return F.conv2d(x, weight, state[f"{name}.bias"], stride=stride, padding=(kh // 2, kw // 2))


def _norm(state: MutableMapping[str, Tensor], name: str, x: Tensor, batch_norm: bool, training: bool) -> Tensor:
    if not batch_norm:
        return F.instance_norm(x, eps=_IN_EPS)
    out = F.batch_norm(x, state[f"{name}.running_mean"], state[f"{name}.running_var"], state[f"{name}.weight"],
                       state[f"{name}.bias"], training=training, momentum=_BN_MOMENTUM, eps=_BN_EPS)
    if training:
        state[f"{name}.num_batches_tracked"] += 1
    return out


def _encode(state: MutableMapping[str, Tensor], name: str, x: Tensor, batch_norm: bool, training: bool) -> Tensor:
    x = F.relu(_norm(state, f"{name}.norm1", _conv2d(state, f"{name}.conv1", x, stride=2), batch_norm, training))
    for layer in (1, 2, 3):
        for block in range(2):
            prefix = f"{name}.layer{layer}.{block}"
            stride = 2 if (layer > 1 and block == 0) else 1
            y = F.relu(_norm(state, f"{prefix}.norm1", _conv2d(state, f"{prefix}.conv1", x, stride), batch_norm, training))
            y = F.relu(_norm(state, f"{prefix}.norm2", _conv2d(state, f"{prefix}.conv2", y), batch_norm, training))
            if stride != 1:
                x = _norm(state, f"{prefix}.norm3", _conv2d(state, f"{prefix}.downsample.0", x, stride),
                          batch_norm, training)
            x = F.relu(x + y)
    return _conv2d(state, f"{name}.conv2", x)


def _head(state: Mapping[str, Tensor], name: str, x: Tensor, layers: int) -> Tensor:
    """conv(+LeakyReLU 0.1) x (layers - 1), then a last conv without activation; modules ``name.i.0``."""
    for i in range(layers):
        x = _conv2d(state, f"{name}.{i}.0", x)
        if i < layers - 1:
            x = F.leaky_relu(x, _LEAKY)
    return x


def _corr_pyramid(fmap1: Tensor, fmap2: Tensor) -> List[Tensor]:
    """All-pairs dot products / sqrt(C), as (B*h*w, 1, h, w), then 2x2 average pooling per level."""
    b, c, h, w = fmap1.shape
    volume = torch.einsum("bci,bcj->bij", fmap1.reshape(b, c, h * w), fmap2.reshape(b, c, h * w)) / c ** 0.5
    levels = [volume.reshape(b * h * w, 1, h, w)]
    for _ in range(_CORR_LEVELS - 1):
        levels.append(F.avg_pool2d(levels[-1], 2, stride=2))
    return levels


def _corr_lookup(levels: Sequence[Tensor], coords: Tensor) -> Tensor:
    """(B, 2, h, w) lookup centres (x, y) -> (B, L*(2r+1)^2, h, w).

    Per level l: a (2r+1) x (2r+1) window around coords / 2^l, bilinear with zero padding (pixel
    centres at integers); channel l*(2r+1)^2 + a*(2r+1) + c holds x offset a - r and y offset c - r
    (the x offset varies slowest, REFERENCE.md 1.4).
    """
    b, _, h, w = coords.shape
    r = _CORR_RADIUS
    k = 2 * r + 1
    offsets = torch.arange(-r, r + 1, dtype=coords.dtype)
    dx = offsets.view(k, 1).expand(k, k)  # a: slow
    dy = offsets.view(1, k).expand(k, k)  # c: fast
    centres = coords.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 2)
    out = []
    for level, corr in enumerate(levels):
        hl, wl = corr.shape[-2:]
        x = centres[..., 0] / 2 ** level + dx
        y = centres[..., 1] / 2 ** level + dy
        grid = torch.stack([2 * x / (wl - 1) - 1, 2 * y / (hl - 1) - 1], dim=-1)
        sampled = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        out.append(sampled.view(b, h, w, k * k))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


def _lookup_coords(disp: Tensor, sf: Tensor, K: Tensor, input_size: Tuple[int, int]) -> Tensor:
    """sceneF2opticalF: project the back-projected point + scene flow with K scaled to the 1/8 grid.

    disp: (B, 1, h, w) fraction of width; sf (B, 3, h, w) metres; K (B, 3, 3) for input_size (H, W).
    Returns the (B, 2, h, w) pixel coordinates in image 2 (x first).
    """
    b, _, h, w = disp.shape
    sx, sy = w / input_size[1], h / input_size[0]
    K8 = torch.zeros_like(K)
    K8[:, 0, 0], K8[:, 0, 2] = K[:, 0, 0] * sx, K[:, 0, 2] * sx
    K8[:, 1, 1], K8[:, 1, 2] = K[:, 1, 1] * sy, K[:, 1, 2] * sy
    K8[:, 2, 2] = 1.0
    depth = (K8[:, 0, 0].view(b, 1, 1, 1) * _BASELINE / (disp * w + _EPS)).clamp(_MIN_DEPTH, _MAX_DEPTH)
    v, u = torch.meshgrid(torch.arange(h, dtype=disp.dtype), torch.arange(w, dtype=disp.dtype), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)]).reshape(1, 3, h * w).expand(b, 3, h * w)
    points = torch.linalg.inv(K8) @ pixels * depth.reshape(b, 1, h * w) + sf.reshape(b, 3, h * w)
    projected = K8 @ points
    return (projected[:, :2] / (projected[:, 2:3] + _EPS)).reshape(b, 2, h, w)


def _convex_upsample(field: Tensor, mask_logits: Tensor) -> Tensor:
    """(B, C, h, w) field, (B, 9*64, h, w) logits -> (B, C, 8h, 8w).

    Output pixel (8y + a, 8x + c) = sum_k softmax_k(logit[k*64 + a*8 + c]) * field at the k-th
    3x3 neighbour of (y, x) (k row-major over dy, dx in -1..1), zero outside the grid.
    """
    b, ch, h, w = field.shape
    weights = torch.softmax(mask_logits.view(b, 9, _FACTOR, _FACTOR, h, w), dim=1)
    padded = F.pad(field, (1, 1, 1, 1))
    neighbours = torch.stack([padded[:, :, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], dim=2)
    up = torch.einsum("bkacyx,bnkyx->bnyaxc", weights, neighbours)
    return up.reshape(b, ch, _FACTOR * h, _FACTOR * w)


def _sep_conv_gru(state: Mapping[str, Tensor], h: Tensor, x: Tensor) -> Tensor:
    for direction in ("1", "2"):
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(_conv2d(state, f"update_block.gru.convz{direction}", hx))
        r = torch.sigmoid(_conv2d(state, f"update_block.gru.convr{direction}", hx))
        q = torch.tanh(_conv2d(state, f"update_block.gru.convq{direction}", torch.cat([r * h, x], dim=1)))
        h = (1 - z) * h + z * q
    return h


def _motion_features(state: Mapping[str, Tensor], corr: Tensor, flow: Tensor, disp: Tensor, sf: Tensor) -> Tensor:
    e = "update_block.encoder"
    features = []
    for branch, x in (("c", corr), ("f", flow), ("d", disp), ("sf", sf)):
        x = F.relu(_conv2d(state, f"{e}.conv{branch}1", x))
        features.append(F.relu(_conv2d(state, f"{e}.conv{branch}2", x)))
    out = F.relu(_conv2d(state, f"{e}.conv", torch.cat(features, dim=1)))
    return torch.cat([out, flow, disp, sf], dim=1)


def release_run_raft(state: MutableMapping[str, Tensor], image1: Tensor, image2: Tensor, K: Tensor, iters: int,
                     training: bool = False) -> Tuple[List[Tensor], List[Tensor]]:
    """The release's ``run_raft`` (no mixed precision): per-iteration (disp_up, sf_up) lists.

    Args:
        state: tensors under :func:`release_layout` names (no wrapper prefix); with
            ``training=True`` the context encoder's running statistics and counters are updated in place.
        image1, image2: (B, 3, H, W) in [0, 1], H and W multiples of 8.
        K: (B, 3, 3) intrinsics of the H x W images (the release's ``aug_size`` is (H, W)).
        iters: recurrent updates.
        training: batch norm with this call's batch statistics (the release's training mode).

    Returns:
        (disps, sfs): ``iters`` tensors each, (B, 1, H, W) fraction of W and (B, 3, H, W) metres.
    """
    b, _, height, width = image1.shape
    fmaps = _encode(state, "fnet", torch.cat([image1, image2]), batch_norm=False, training=training)
    fmap1, fmap2 = fmaps[:b], fmaps[b:]
    levels = _corr_pyramid(fmap1, fmap2)
    context = _encode(state, "cnet", image1, batch_norm=True, training=training)
    net, inp = torch.tanh(context[:, :_HIDDEN]), torch.relu(context[:, _HIDDEN:])
    h8, w8 = fmap1.shape[-2:]
    sf = image1.new_zeros(b, 3, h8, w8)
    disp = _head(state, "disp_head", fmap1, layers=2)  # logit
    v, u = torch.meshgrid(torch.arange(h8, dtype=image1.dtype), torch.arange(w8, dtype=image1.dtype), indexing="ij")
    coords0 = torch.stack([u, v]).expand(b, 2, h8, w8)
    coords1 = _lookup_coords(disp * _MAX_DISP, sf, K, (height, width))  # the raw logit, no sigmoid
    disps, sfs = [], []
    for _ in range(iters):
        coords1, disp, sf = coords1.detach(), disp.detach(), sf.detach()
        corr = _corr_lookup(levels, coords1)
        motion = _motion_features(state, corr, coords1 - coords0, disp, sf)
        net = _sep_conv_gru(state, net, torch.cat([inp, motion], dim=1))
        disp = disp + _head(state, "update_block.conv_d1", net, layers=3)
        sf = sf + _head(state, "update_block.conv_sf", net, layers=3)
        mask = _conv2d(state, "update_block.mask.2", F.relu(_conv2d(state, "update_block.mask.0", net.detach())))
        fraction = torch.sigmoid(disp) * _MAX_DISP
        coords1 = _lookup_coords(fraction, sf, K, (height, width))
        disps.append(_convex_upsample(fraction, mask))
        sfs.append(_convex_upsample(sf, mask))
    return disps, sfs
