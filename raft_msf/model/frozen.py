"""An explicit, frozen inference snapshot of a :class:`~raft_msf.model.RAFTMSF`: :func:`optimize`.

:class:`RAFTMSF` is a plain ``nn.Module``: every call runs its own modules on its current
parameters. The fast CPU inference formulation lives here instead, behind one explicit step
that returns a frozen object (as ``torch.jit.freeze`` or an OpenVINO compiled model do):

- float32 on a CPU: the encoders run channels-last and image by image, the context encoder's
  batch norms folded into its convolutions (:func:`~raft_msf.model.encoder.fold_batch_norms`),
  norms, activations and residual adds fused (:class:`~raft_msf.model.fused_encoder.FusedEncoder`);
  the disparity-init head and the update block run with their convolution weights packed once
  for oneDNN, activations as its post-ops (:func:`~raft_msf.model.packed.pack_convolutions`),
  the update block's heads on a channels-last hidden state; given the image size, every weight
  is packed in the layout oneDNN's convolution picks for it (``optimize(image_size=)``);
- bfloat16 on a CPU: the same stages as :class:`~raft_msf.model.bf16.Bf16Stage` copies;
- other devices: a frozen copy running the plain formulation.

The snapshot is taken when :func:`optimize` is called. A later change of the original model
(an optimiser step, ``load_state_dict``, a ``.data`` write, a swapped module) is **not** seen:
call :func:`optimize` again. The snapshot itself is frozen: no training mode, no autograd, no
device or dtype moves, and its tensors are not to be changed in place (the packed copies
would not follow).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import operator
import warnings
from typing import Any, ContextManager, Dict, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn
from torch.nn.utils import parametrize, prune
from torch.nn.utils.weight_norm import WeightNorm

from .bf16 import Bf16Stage, cpu_has_native_bf16
from .encoder import BasicEncoder, fold_batch_norms
from .fused_encoder import FusedEncoder
from .packed import pack_convolutions
from .raft_msf import DOWNSAMPLE, RAFTMSF, SceneFlowOutput
from .update import UpdateBlock, pack_update_block

__all__ = ["InferenceModel", "optimize", "as_inference_model"]

#: The network's stages, the sub-modules a snapshot converts.
STAGES = ("fnet", "cnet", "disp_init_head", "update_block")

#: The snapshot's precisions: float32 (packed on CPUs), bfloat16 (Bf16Stage copies, CPU), and the
#: model's own autocast (a ``mixed_precision`` model on a CPU without native bf16, or on another device).
Precision = str


def _run_channels_last(encoder, x: Tensor) -> Tensor:
    """encoder(x) image by image, each channels-last (and so every layer), the result channels-last
    too: the correlation GEMM reads that layout, the disparity-init head and the GRU want it.

    Image by image because the full-resolution layers of a batch outgrow the cache: the
    64-channel 1/2-resolution maps of two 256x832 images take 27 MiB each, one image's half
    that, and fnet on a pair ran 1.06-1.27x faster per image (AMD EPYC, 32 MiB L3, 2 threads;
    benchmarks/model_ops.py, benchmarks/README.md). The result is the same: in a snapshot every
    norm of the encoders is per image (instance norm, or batch norm folded from its running statistics).
    """
    parts = [encoder(image.contiguous(memory_format=torch.channels_last)) for image in x.split(1)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)


def _float32_stage(module: nn.Module, grid: Optional[Tuple[int, int, int]]) -> nn.Module:
    """The float32 CPU copy of a stage: an encoder with its batch norms folded and, where oneDNN's
    ops work, its norms, activations and residual adds fused (:class:`FusedEncoder`); the
    1/8-resolution stages (disparity-init head, update block) with every convolution's weight
    packed for oneDNN and their activations as its post-ops. With the (B, h, w) 1/8-resolution
    ``grid`` of an image size, every weight is packed for that size (the encoders' for one
    image of it). Without, the 1/8 stages' weights are packed in oneDNN's default blocking and the
    encoders' stay dense (packed without a size they had measured no faster: fnet alone 0.94x,
    cnet 1.02x, a whole 256x832 call 1.00x; AMD EPYC, benchmarks/README.md)."""
    if isinstance(module, BasicEncoder):
        folded = fold_batch_norms(module)
        if FusedEncoder.supports(folded):
            return FusedEncoder(folded, None if grid is None else (grid[1] * DOWNSAMPLE, grid[2] * DOWNSAMPLE))
        return copy.deepcopy(folded) if folded is module else folded
    if isinstance(module, UpdateBlock):
        return pack_update_block(module, grid)
    return pack_convolutions(module, grid)


def _check_hooks(model: nn.Module) -> None:
    """Refuse hooks a snapshot cannot carry (it converts the modules they are attached to)."""
    for name, module in model.named_modules():
        where = f"model.{name}" if name else "model"
        pre = [h for h in module._forward_pre_hooks.values() if not isinstance(h, (prune.BasePruningMethod, WeightNorm))]
        kinds = [kind for kind, hooks in (("forward pre-hooks", pre), ("forward hooks", module._forward_hooks))
                 if len(hooks)]
        if kinds:
            raise ValueError(f"{where} has {' and '.join(kinds)}: a snapshot runs converted copies of the modules "
                             "and cannot carry hooks; remove them, or run the plain model")


def _snapshot_copy(model: RAFTMSF) -> RAFTMSF:
    """A deep copy of ``model`` with pruning, weight norm and parametrizations made permanent: the
    weights the model's next forward would use, as plain parameters (the original is not touched)."""
    # A pruned module keeps its weight as a computed (non-leaf) tensor, which deepcopy refuses:
    # copy a detached clone instead; the pruning is then recomputed from weight_orig * mask below.
    memo: Dict[int, Any] = {}
    for module in model.modules():
        for value in vars(module).values():
            if isinstance(value, Tensor) and not value.is_leaf:
                memo[id(value)] = value.detach().clone()
    snapshot = copy.deepcopy(model, memo)
    for module in snapshot.modules():
        for hook in list(module._forward_pre_hooks.values()):
            if isinstance(hook, prune.BasePruningMethod):
                prune.remove(module, hook._tensor_name)
            elif isinstance(hook, WeightNorm):
                torch.nn.utils.remove_weight_norm(module, hook.name)
        if parametrize.is_parametrized(module):
            # The copy shares its generated Parametrized* class with the original, and removing a
            # parametrization deletes the property from that class: give the copy a class of its own.
            cls = type(module)
            module.__class__ = type(cls.__name__, cls.__bases__, dict(cls.__dict__))
            for tensor_name in list(module.parametrizations.keys()):
                parametrize.remove_parametrizations(module, tensor_name, leave_parametrized=True)
    return snapshot


#: Said when a bf16 snapshot is asked for on a CPU without bf16 matrix units: it runs emulated.
NO_NATIVE_BF16_WARNING = (
    "optimize: this CPU has no native bf16 matrix units (AMX-BF16 or AVX512-BF16), so the bf16 snapshot "
    "runs emulated and is usually far slower than float32 here; pass dtype=torch.float32 for speed")


def _choose_precision(model: RAFTMSF, device: torch.device, dtype: Optional[torch.dtype]) -> Precision:
    if dtype not in (None, torch.float32, torch.bfloat16):
        raise ValueError(f"dtype must be None, torch.float32 or torch.bfloat16, got {dtype}")
    if device.type != "cpu":
        if dtype == torch.bfloat16:
            raise ValueError(f"dtype=torch.bfloat16 snapshots are CPU only (the model is on {device}); "
                             "use dtype=None (the model's autocast) or torch.float32")
        return "float32" if dtype == torch.float32 or not model.config.mixed_precision else "autocast"
    if dtype == torch.float32 or (dtype is None and not model.config.mixed_precision):
        return "float32"
    if cpu_has_native_bf16():
        return "bfloat16"
    warnings.warn(NO_NATIVE_BF16_WARNING, stacklevel=4)
    return "bfloat16" if dtype == torch.bfloat16 else "autocast"


class InferenceModel(RAFTMSF):
    """A frozen inference snapshot of a :class:`RAFTMSF` (made by :func:`optimize`): the same call
    interface (``forward``, ``forward_bidirectional``, ``config``, ``iters``), outputs equal to the
    original's within float tolerance, always without autograd.

    Args:
        model: the model to snapshot, in eval mode.
        dtype, image_size, batch_size: see :func:`optimize`.

    Attributes:
        precision: "float32" (packed stages on a CPU), "bfloat16" (bf16 stages, CPU) or "autocast"
            (the model's own autocast; a ``mixed_precision`` model without native bf16 or off the CPU).
        device: the device the snapshot runs on (the original's).
        image_size, batch_size: what a float32 CPU snapshot's weights are packed for
            (:func:`optimize`); None without ``image_size`` and for other precisions and devices.
    """

    def __init__(self, model: RAFTMSF, dtype: Optional[torch.dtype] = None, *,
                 image_size: Optional[Sequence[int]] = None, batch_size: int = 1):
        if not isinstance(model, RAFTMSF):
            raise TypeError(f"model must be a raft_msf.model.RAFTMSF, got {type(model).__name__}")
        if isinstance(model, InferenceModel):
            raise TypeError("model is already an InferenceModel snapshot; pass the original RAFTMSF")
        grid = _grid(image_size, batch_size)
        # (a parametrization's own modules keep their training flag; the snapshot bakes them in)
        training = [name or "model" for name, m in model.named_modules()
                    if m.training and not isinstance(m, parametrize.ParametrizationList)
                    and ".parametrizations." not in f".{name}."]
        if training:
            raise ValueError(f"optimize needs a model in eval mode (call model.eval() first); in training mode: "
                             f"{', '.join(training[:4])}{' ...' if len(training) > 4 else ''}")
        _check_hooks(model)
        tensors = list(model.parameters()) + list(model.buffers())
        devices = {t.device for t in tensors}
        dtypes = {t.dtype for t in tensors if t.is_floating_point()}
        if len(devices) != 1 or dtypes != {torch.float32}:
            raise ValueError(f"optimize needs a float32 model on one device, got devices {sorted(map(str, devices))} "
                             f"and dtypes {sorted(map(str, dtypes))}")
        device = devices.pop()
        precision = _choose_precision(model, device, dtype)
        nn.Module.__init__(self)  # the stages come from the snapshot, not from RAFTMSF's constructor
        self.config = model.config
        self.precision = precision
        self.device = device
        packed = precision == "float32" and device.type == "cpu"
        if not packed:
            grid = None  # other precisions and devices have no packed weights
        self.image_size = None if grid is None else (grid[1] * DOWNSAMPLE, grid[2] * DOWNSAMPLE)
        self.batch_size = None if grid is None else batch_size
        with torch.inference_mode(False), torch.no_grad():  # plain tensors: usable outside inference_mode too
            snapshot = _snapshot_copy(model)
            for name in STAGES:
                stage = getattr(snapshot, name)
                if precision == "bfloat16":
                    stage = Bf16Stage(stage)
                elif packed:
                    stage = _float32_stage(stage, grid)
                setattr(self, name, stage)
        self.train(False)
        self.requires_grad_(False)
        self._frozen = True

    # ---- frozen ------------------------------------------------------------------------------
    def train(self, mode: bool = True) -> "InferenceModel":
        if mode:
            raise RuntimeError("an InferenceModel is a frozen inference snapshot and has no training mode: "
                               "train the original RAFTMSF and call optimize(model) again")
        return super().train(False)

    def _apply(self, fn, recurse: bool = True):
        if not self.__dict__.get("_frozen", False):
            return super()._apply(fn, recurse)
        probe = fn(torch.zeros(1, dtype=torch.float32, device=self.device))
        if probe.device != self.device or probe.dtype != torch.float32:
            raise RuntimeError(f"an InferenceModel is frozen on {self.device} in float32 (precision {self.precision}): "
                               f"move or convert the original RAFTMSF and call optimize() again (asked for "
                               f"{probe.device}, {probe.dtype})")
        return self  # already there: nothing to convert

    # ---- the snapshot's formulation ----------------------------------------------------------
    def _packed(self) -> bool:
        return self.precision == "float32" and self.device.type == "cpu"

    def _stage(self, name: str, method: str = "forward", float_outputs: bool = True):
        module = getattr(self, name)
        if self.precision == "bfloat16":
            return functools.partial(module.call, method, float_outputs=float_outputs)
        call = module if method == "forward" else getattr(module, method)
        if name in ("fnet", "cnet") and self._packed():
            return functools.partial(_run_channels_last, call)
        return call

    def _heads_channels_last(self) -> bool:
        return self._packed()

    def _autocast(self, like: Tensor) -> ContextManager[Any]:
        return super()._autocast(like) if self.precision == "autocast" else contextlib.nullcontext()

    def _check_device(self, img1: Tensor) -> None:
        if img1.device != self.device:
            raise ValueError(f"img1 is on {img1.device} but this InferenceModel runs on {self.device}")

    def forward(self, img1: Tensor, img2: Tensor, K: Tensor, *, iters: Optional[int] = None,
                final_only: bool = False) -> SceneFlowOutput:
        """As :meth:`RAFTMSF.forward`, without autograd."""
        self._check_device(img1)
        with torch.no_grad():
            return super().forward(img1, img2, K, iters=iters, final_only=final_only)

    def forward_bidirectional(self, img1: Tensor, img2: Tensor, K: Tensor, K2: Optional[Tensor] = None, *,
                              iters: Optional[int] = None,
                              final_only: bool = False) -> Tuple[SceneFlowOutput, SceneFlowOutput]:
        """As :meth:`RAFTMSF.forward_bidirectional`, without autograd."""
        self._check_device(img1)
        with torch.no_grad():
            return super().forward_bidirectional(img1, img2, K, K2, iters=iters, final_only=final_only)

    def extra_repr(self) -> str:
        image_size = getattr(self, "image_size", None)  # None in a snapshot pickled before packing for a size
        size = "" if image_size is None else f", image_size={image_size}, batch_size={self.batch_size}"
        return f"precision={self.precision}, device={self.device}{size}"


def _grid(image_size: Optional[Sequence[int]], batch_size: int) -> Optional[Tuple[int, int, int]]:
    """The (B, h, w) 1/8-resolution grid of ``optimize``'s image_size and batch_size (None: no image_size)."""
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size <= 0:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if image_size is None:
        return None
    try:  # any two integers (numpy's too), not bools or floats
        values = list(image_size)
        size = [operator.index(v) for v in values if not isinstance(v, bool)]
    except TypeError:
        values, size = [], []
    if len(values) != 2 or len(size) != 2 or not all(v > 0 and v % DOWNSAMPLE == 0 for v in size):
        raise ValueError(f"image_size must be (height, width), positive multiples of {DOWNSAMPLE} (the network "
                         f"input), got {image_size!r}")
    return batch_size, size[0] // DOWNSAMPLE, size[1] // DOWNSAMPLE


def optimize(model: RAFTMSF, dtype: Optional[torch.dtype] = None, *, image_size: Optional[Sequence[int]] = None,
             batch_size: int = 1) -> InferenceModel:
    """A frozen inference snapshot of ``model``, converted for speed (see the module docstring).

    Call it after training or loading, and again after any change of ``model``: the snapshot
    does not follow the original. Pruning, weight norm and parametrizations are baked in (the
    weights the model's next forward would use).

    Args:
        model: an eval-mode float32 :class:`RAFTMSF`, on one device, without forward hooks.
        dtype: None (float32; bfloat16 for a ``mixed_precision`` model on a CPU with native bf16
            matrix units, AMX-BF16 or AVX512-BF16, and that model's autocast elsewhere),
            ``torch.float32`` or ``torch.bfloat16`` (CPU only). A bf16 snapshot on a CPU without
            native bf16 units runs emulated, usually far slower than float32, and warns so.
        image_size, batch_size: the (height, width) of the images and the batch the snapshot will
            mostly run (float32 on a CPU): the 1/8-resolution stages' weights are packed in the
            layout oneDNN picks for that size (:class:`~raft_msf.model.packed.PackedConv2d`; the
            encoders' too, :class:`~raft_msf.model.fused_encoder.FusedEncoder`). Any
            size still runs, with the same outputs; where oneDNN picks another layout it reorders
            such a weight on every call: 0.3-3.7 ms per call from 128x416 to 376x1248, but a 64x64
            image without ``image_size`` took 93.5 against 23.1 ms (AMD EPYC Zen 5, 2 threads;
            benchmarks/README.md). :func:`raft_msf.inference.predict` passes its network size.
            Other precisions and devices ignore them.

    Returns:
        :class:`InferenceModel`, on the model's device.

    Raises:
        ValueError: the model is (partly) in training mode, has forward hooks, is not float32 on
            one device, or ``dtype``, ``image_size`` or ``batch_size`` is not one of the above.

    Example:
        >>> from raft_msf.model import RAFTMSF, optimize
        >>> fast = optimize(RAFTMSF(iters=2).eval())
        >>> img = torch.rand(1, 3, 64, 128)
        >>> K = torch.tensor([[[100.0, 0, 63.5], [0, 100.0, 31.5], [0, 0, 1]]])
        >>> fast(img, img, K, final_only=True).disp[-1].shape
        torch.Size([1, 1, 64, 128])
    """
    return InferenceModel(model, dtype, image_size=image_size, batch_size=batch_size)


def as_inference_model(model: nn.Module, image_size: Optional[Sequence[int]] = None,
                       batch_size: int = 1) -> nn.Module:
    """``optimize(model, image_size=..., batch_size=...)`` for a plain :class:`RAFTMSF` (which must
    be in eval mode); anything else as it is: an :class:`InferenceModel`, a ``torch.compile`` d
    model, a baseline predictor."""
    if isinstance(model, RAFTMSF) and not isinstance(model, InferenceModel):
        return optimize(model, image_size=image_size, batch_size=batch_size)
    return model
