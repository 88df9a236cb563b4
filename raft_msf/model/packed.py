"""Convolutions with their weights packed once into oneDNN's blocked layout (float32 CPU inference).

ATen's CPU convolution hands oneDNN a plain (OIHW) weight and oneDNN reorders it into its
blocked layout on every call. :class:`PackedConv2d` does that reorder once, when the copy is
built, and then calls oneDNN with the packed weight (``torch.ops.mkldnn``, the ops inductor's
CPU backend uses). The arithmetic is oneDNN's either way; results agree within float
tolerance (reassociation). Outputs come back channels-last, oneDNN's layout.

:func:`pack_convolutions` makes the packed copy of a module (the original is not touched).
:class:`~raft_msf.model.RAFTMSF` packs its 1/8-resolution stages (disparity-init head, update
block) for float32 CPU inference, where the update block's many small convolutions pay ATen's
per-call reorder most (the 7x7 ones over 1 and 3 state channels: 0.93 -> 0.61 and 1.20 -> 0.48 ms,
AMD EPYC, 2 threads, a development script; benchmarks/README.md). Training, autograd, other devices and ``torch.compile``
keep the modules as they are.

A convolution directly followed by a ReLU or LeakyReLU in an ``nn.Sequential`` is packed with
that activation as oneDNN's post-op (applied while the output tile is in registers, one pass
over the map fewer) and the activation module becomes an ``nn.Identity``: the same bits as the
convolution and the activation one after the other (oneDNN applies the same max / slope).
"""

from __future__ import annotations

import copy
import functools
from typing import Any, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["PackedConv2d", "packable", "packing_available", "pack_convolutions"]

#: Activation modules a PackedConv2d takes as its post-op (exact types: a subclass may change forward).
POST_OP_ACTIVATIONS = (nn.ReLU, nn.LeakyReLU)


def _ops() -> Any:
    return torch.ops.mkldnn


@functools.lru_cache(maxsize=None)
def _packing_works() -> bool:
    """One small packed convolution, with and without a post-op, against ``F.conv2d``: the ops are
    private to torch, so a build without them, or a version whose signatures differ, turns packing
    off instead of failing."""
    ops = _ops()
    if not (torch.backends.mkldnn.is_available() and hasattr(ops, "_reorder_convolution_weight")
            and hasattr(ops, "_convolution_pointwise")):
        return False
    w = torch.linspace(-1.0, 1.0, 2 * 3 * 3 * 3).reshape(2, 3, 3, 3)
    b = torch.tensor([0.5, -0.5])
    x = torch.linspace(-1.0, 1.0, 3 * 5 * 6).reshape(1, 3, 5, 6)
    try:
        with torch.no_grad():
            packed = ops._reorder_convolution_weight(w, [1, 1], [1, 1], [1, 1], 1)
            # the shape hint PackedConv2d passes: the same weight, maybe another blocking
            ops._reorder_convolution_weight(w, [1, 1], [1, 1], [1, 1], 1, [1, 3, 5, 6])
            want = F.conv2d(x, w, b, padding=1)
            got = ops._convolution_pointwise(x, packed, b, [1, 1], [1, 1], [1, 1], 1, "none", [], "")
            # the post-ops pack_convolutions uses
            leaky = ops._convolution_pointwise(x, packed, b, [1, 1], [1, 1], [1, 1], 1, "leaky_relu", [0.1], "")
            return bool(torch.allclose(got, want, rtol=1e-4, atol=1e-5)
                        and torch.allclose(leaky, F.leaky_relu(want, 0.1), rtol=1e-4, atol=1e-5))
    except (RuntimeError, TypeError, ValueError):
        return False


def packing_available() -> bool:
    """True when oneDNN is enabled and this torch build's packing ops work (checked once)."""
    return torch.backends.mkldnn.enabled and _packing_works()


def positive_ints(value: Any, length: int) -> Optional[Tuple[int, ...]]:
    """``value`` as a tuple of ``length`` positive ints (from a tuple, list or torch.Size; bools are
    not ints here), else None: the shape check of the size arguments (the callers name them)."""
    if not isinstance(value, (tuple, list, torch.Size)) or len(value) != length:
        return None
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
        return None
    return tuple(value)


def check_input_size(input_size: Optional[Sequence[int]], in_channels: int) -> Optional[List[int]]:
    """``input_size`` as a list of four positive ints (B, C_in, H, W) with C_in = ``in_channels``; None stays None."""
    if input_size is None:
        return None
    size = positive_ints(input_size, 4)
    if size is None or size[1] != in_channels:
        raise ValueError(f"input_size must be (B, {in_channels}, H, W) with positive ints (the convolution's input), "
                         f"got {input_size!r}")
    return list(size)


def pack_weight(weight: Tensor, padding: List[int], input_size: Optional[Sequence[int]] = None) -> Tensor:
    """A float32 (C_out, C_in, kh, kw) convolution weight (stride 1, no dilation or groups) reordered
    for oneDNN once: the ``weight`` of :func:`packed_conv2d`.

    ``input_size`` (B, C_in, H, W), the shape the weight will be applied to, packs it in the layout
    oneDNN's convolution picks for that shape (see :class:`PackedConv2d`); None: oneDNN's default.
    """
    size = check_input_size(input_size, weight.shape[1])
    with torch.no_grad():
        return _ops()._reorder_convolution_weight(weight, padding, [1, 1], [1, 1], 1, size)


@functools.lru_cache(maxsize=None)
def _binary_add_works() -> bool:
    """oneDNN's convolution with an added map (its binary post-op) against ``F.conv2d`` + add, once."""
    w = torch.linspace(-1.0, 1.0, 2 * 3 * 3 * 3).reshape(2, 3, 3, 3)
    x = torch.linspace(-1.0, 1.0, 3 * 5 * 6).reshape(1, 3, 5, 6).contiguous(memory_format=torch.channels_last)
    add = torch.linspace(-2.0, 2.0, 2 * 5 * 6).reshape(1, 2, 5, 6).contiguous(memory_format=torch.channels_last)
    try:
        with torch.no_grad():
            got = _ops()._convolution_pointwise(x, add, pack_weight(w, [1, 1]), None, [1, 1], [1, 1], [1, 1], 1,
                                                "add", None, None, [], None)
            return bool(torch.allclose(got, F.conv2d(x, w, padding=1) + add, rtol=1e-4, atol=1e-5))
    except (RuntimeError, TypeError, ValueError):
        return False


def packed_conv2d(x: Tensor, weight: Tensor, padding: List[int], add: Optional[Tensor] = None) -> Tensor:
    """``F.conv2d(x, W, padding=padding)`` (``+ add``) for a weight ``pack_weight(W, padding)``; no bias, no autograd.

    An ``add`` of the output's shape in channels-last is summed by oneDNN as a post-op (one pass
    over the output fewer, the same bits); any other (a broadcast bias, another layout) by ``add_``.

    Shape:
        - x: (B, C_in, H, W) float32 CPU, best channels-last (other layouts are converted first).
        - add: broadcastable to the output, optional.
        - Output: (B, C_out, H, W), channels-last.
    """
    ops = _ops()
    if add is not None and add.dim() == 4 and add.shape[0] == x.shape[0] and add.shape[2:] == x.shape[2:] \
            and add.shape[1] == weight.shape[0] and add.is_contiguous(memory_format=torch.channels_last) \
            and add.dtype == torch.float32 and _binary_add_works():
        return ops._convolution_pointwise(x, add, weight, None, padding, [1, 1], [1, 1], 1, "add", None, None, [], None)
    y = ops._convolution_pointwise(x, weight, None, padding, [1, 1], [1, 1], 1, "none", [], "")
    return y if add is None else y.add_(add)


def _post_op(activation: Optional[nn.Module]) -> Tuple[str, List[float]]:
    """oneDNN's name and scalars of a post-op activation (None: "none")."""
    if activation is None:
        return "none", []
    if type(activation) is nn.ReLU:
        return "relu", []
    if type(activation) is nn.LeakyReLU:
        return "leaky_relu", [float(activation.negative_slope)]
    raise ValueError(f"activation must be None, nn.ReLU or nn.LeakyReLU, got {activation!r}")


def packable(conv: nn.Module) -> bool:
    """True for what :class:`PackedConv2d` takes: a float32 CPU ``nn.Conv2d`` with numeric zero padding."""
    return (type(conv) is nn.Conv2d and conv.padding_mode == "zeros" and not isinstance(conv.padding, str)
            and conv.weight.dtype == torch.float32 and conv.weight.device.type == "cpu")


class PackedConv2d(nn.Module):
    """Inference-only copy of a float32 CPU :class:`torch.nn.Conv2d` with its weight packed for oneDNN.

    ``weight`` and ``bias`` stay as the original's (dense; e.g. the GRU reads its convolutions'
    weights), ``packed_weight`` is the reordered copy the forward uses, made at construction and
    again by ``load_state_dict`` (an in-place change of ``weight`` is not seen: build a new
    copy, as :class:`~raft_msf.model.derived.DerivedCopy` does). No autograd.

    Args:
        conv: a float32 CPU ``nn.Conv2d`` with zero padding given as numbers.
        activation: None, or an ``nn.ReLU`` / ``nn.LeakyReLU`` applied to the output as oneDNN's
            post-op (``activation(conv(x))`` in one pass).
        pad_outputs: output channels appended after conv's, all zero (zero weights and bias in
            the packed weight): room a caller fills in place instead of concatenating, and a
            width oneDNN tiles whole (384 -> 122 + 6 channels at 32x104 ran 5.37 against 5.58 ms for
            122 alone; AMD EPYC Zen 5, 2 threads, a development script; benchmarks/README.md).
        input_size: (B, C_in, H, W), the input shape the copy is for: the weight is packed in the
            blocking oneDNN picks for that shape. None: oneDNN's default blocking, which its
            convolution may not pick for the shape it gets; then oneDNN reorders the packed weight
            again on every call (the same values and bits: the convolution is the one it picks
            either way). That reorder is the cost of a shape other than ``input_size``: 0.02-0.05 ms
            per convolution and call at a 32x104 map, but 6.5 ms for a 256 -> 192 3x3 one at 8x8
            against a 0.09 ms convolution (AMD EPYC Zen 5, 2 threads, ``ONEDNN_VERBOSE=1``;
            benchmarks/README.md).

    Shape:
        - Input: (B, C_in, H, W), any memory format.
        - Output: (B, C_out + pad_outputs, H_out, W_out), ``conv``'s channels first, channels-last.
    """

    def __init__(self, conv: nn.Conv2d, activation: Optional[nn.Module] = None, pad_outputs: int = 0,
                 input_size: Optional[Sequence[int]] = None):
        super().__init__()
        if not packable(conv):
            raise ValueError(f"conv must be a float32 CPU nn.Conv2d with numeric zero padding, got {conv!r}")
        if not isinstance(pad_outputs, int) or isinstance(pad_outputs, bool) or pad_outputs < 0:
            raise ValueError(f"pad_outputs must be an integer >= 0, got {pad_outputs!r}")
        size = check_input_size(input_size, conv.in_channels)
        self.input_size = None if size is None else tuple(size)
        self.post_op, self.post_op_scalars = _post_op(activation)
        self.pad_outputs = pad_outputs
        self.in_channels, self.out_channels = conv.in_channels, conv.out_channels
        self.kernel_size, self.groups = conv.kernel_size, conv.groups
        self.stride, self.padding, self.dilation = conv.stride, conv.padding, conv.dilation
        self.weight = nn.Parameter(conv.weight.detach().clone(), requires_grad=False)
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach().clone(), requires_grad=False)
        self._pack()

    def _pack(self) -> None:
        with torch.no_grad():
            # a plain tensor (detached), never a second registered parameter
            weight, self.packed_bias = self.weight, None if self.bias is None else self.bias.detach()
            if self.pad_outputs:
                weight = F.pad(weight, (0, 0, 0, 0, 0, 0, 0, self.pad_outputs))
                bias = self.bias if self.bias is not None else weight.new_zeros(self.out_channels)
                self.packed_bias = F.pad(bias, (0, self.pad_outputs))
            self.packed_weight = _ops()._reorder_convolution_weight(
                weight, self._list(self.padding), self._list(self.stride), self._list(self.dilation), self.groups,
                None if self.input_size is None else list(self.input_size))

    def _load_from_state_dict(self, *args, **kwargs) -> None:
        super()._load_from_state_dict(*args, **kwargs)
        self._pack()  # the packed copy follows the loaded weight

    # oneDNN tensors have no storage to copy or pickle: copies carry the dense weight and pack it again.
    def __getstate__(self):
        state = super().__getstate__().copy()
        del state["packed_weight"], state["packed_bias"]
        return state

    def __setstate__(self, state) -> None:
        state.setdefault("post_op", "none")  # a copy pickled before post-ops and padding existed
        state.setdefault("post_op_scalars", [])
        state.setdefault("pad_outputs", 0)
        state.setdefault("input_size", None)
        super().__setstate__(state)
        self._pack()

    @staticmethod
    def _list(values) -> List[int]:
        return [int(v) for v in values]

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"x must be (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        if torch.is_grad_enabled() and x.requires_grad:
            raise RuntimeError("PackedConv2d is inference-only (no autograd); use the original nn.Conv2d")
        if x.dtype != torch.float32 or x.device.type != "cpu" or not torch.backends.mkldnn.enabled:
            # the packed weight serves float32 CPU oneDNN only
            y = F.conv2d(x, self.weight.to(x), None if self.bias is None else self.bias.to(x),
                         self.stride, self.padding, self.dilation, self.groups)
            if self.post_op == "relu":
                y = F.relu(y)
            elif self.post_op == "leaky_relu":
                y = F.leaky_relu(y, self.post_op_scalars[0])
            return F.pad(y, (0, 0, 0, 0, 0, self.pad_outputs)) if self.pad_outputs else y
        return _ops()._convolution_pointwise(
            x, self.packed_weight, self.packed_bias, self._list(self.padding), self._list(self.stride),
            self._list(self.dilation), self.groups, self.post_op, self.post_op_scalars, "")

    def extra_repr(self) -> str:
        post_op = "" if self.post_op == "none" else f", post_op={self.post_op}{tuple(self.post_op_scalars) or ''}"
        post_op += f", pad_outputs={self.pad_outputs}" if self.pad_outputs else ""
        post_op += f", input_size={self.input_size}" if self.input_size is not None else ""
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
                f"bias={self.bias is not None}{post_op}")


def check_map_size(map_size: Optional[Sequence[int]]) -> Optional[Tuple[int, int, int]]:
    """``map_size`` as (B, H, W), three positive ints; None stays None."""
    if map_size is None:
        return None
    size = positive_ints(map_size, 3)
    if size is None:
        raise ValueError(f"map_size must be (B, H, W) with positive ints, got {map_size!r}")
    return size


def _input_size(conv: nn.Conv2d, map_size: Optional[Tuple[int, int, int]]) -> Optional[Tuple[int, int, int, int]]:
    return None if map_size is None else (map_size[0], conv.in_channels, map_size[1], map_size[2])


def pack_convolutions(module: nn.Module, map_size: Optional[Sequence[int]] = None) -> nn.Module:
    """A copy of ``module`` with every packable ``nn.Conv2d`` (float32, CPU, zero padding) a :class:`PackedConv2d`.

    ``map_size`` (B, H, W): the batch and size of the maps every convolution of ``module`` reads
    (a stage of same-size convolutions, such as the update block at 1/8 resolution); each is
    packed for its input (B, C_in, H, W) (:class:`PackedConv2d`'s ``input_size``). None: oneDNN's
    default blocking.

    A packable convolution followed by an ``nn.ReLU`` or ``nn.LeakyReLU`` in an ``nn.Sequential``
    takes it as its post-op, and the activation's place holds an ``nn.Identity``. Other
    convolutions stay as they are; so does everything when :func:`packing_available` is
    False. The copy is for inference: build it again after the original's weights change
    (:class:`~raft_msf.model.derived.DerivedCopy` does).
    """
    map_size = check_map_size(map_size)
    packed = copy.deepcopy(module)
    if not packing_available():
        return packed
    for sequential in [m for m in packed.modules() if isinstance(m, nn.Sequential)]:
        names = list(sequential._modules)
        for name, next_name in zip(names, names[1:]):
            conv, activation = sequential._modules[name], sequential._modules[next_name]
            if packable(conv) and type(activation) in POST_OP_ACTIVATIONS:
                sequential._modules[name] = PackedConv2d(conv, activation, input_size=_input_size(conv, map_size))
                sequential._modules[next_name] = nn.Identity()
    targets = [(parent, name, child) for parent in packed.modules() for name, child in parent.named_children()
               if packable(child)]
    for parent, name, child in targets:
        setattr(parent, name, PackedConv2d(child, input_size=_input_size(child, map_size)))
    return packed
