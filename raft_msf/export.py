"""ONNX export of :class:`~raft_msf.model.RAFTMSF`: a graph of standard operators for ONNX Runtime, OpenVINO and others.

The graph (:func:`export_onnx`, ``raft-msf export``):

* inputs ``image1``, ``image2`` (B, 3, H, W) float32 RGB in [0, 1] and ``K`` (B, 3, 3) float32
  intrinsics of the H x W images: what the network takes inside :func:`raft_msf.inference.predict`
  (after its resize to the network size and the matching scaling of K);
* outputs of the final iteration at the network size (the model's ``final_only=True``):
  ``disparity`` (B, 1, H, W) as a fraction of W (pixels = disparity * W), ``scene_flow``
  (B, 3, H, W) in metres, camera frame of image 1, and ``optical_flow`` (B, 2, H, W) in pixels, x first;
* fixed at export: H, W and the number of iterations (the recurrent loop is unrolled);
  dynamic: the batch B (unless ``dynamic_batch=False``, which fixes B = 1).

How: the model is traced by ``torch.onnx.export``'s TorchScript-based exporter (``dynamo=False``)
with every ``raft_msf`` op on its pure-torch reference path (:func:`raft_msf.ops.reference_mode`),
so no ``raft_msf::`` custom op reaches the graph; during the trace the reference's
``torch.linalg.solve`` against K (ONNX has no linear-solve operator) runs as the closed-form 3x3
inverse (:func:`inverse_3x3`), and its ``torch.isfinite`` as |x| < inf (which OpenVINO computes
right, see :class:`_ExportFormulation`). The written file is checked (``onnx.checker``, every node
in the standard ``ai.onnx`` domain) before it is moved into place.

Why that exporter: the torch.export-based one (``dynamo=True``) took 99-171 s against 9-13 s for
the small model at 64x128 with 2 iterations (side by side in one process, 1 thread, a shared
2-core host), needs ``onnxscript`` and opset >= 18 (its conversion down to 17 wrote an invalid
Split), and its graph missed eager by 1.9 px of flow at batch 3 on noise images, where this
one's agreed within 2.3e-5 px (not investigated further).

:class:`OnnxModel` runs an exported file in ONNX Runtime or OpenVINO (float32) with the same call
convention, for checks and benchmarks.
"""

from __future__ import annotations

import importlib.util
import math
import os
import warnings
from pathlib import Path
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode

from .io_utils import atomic_path
from .model import RAFTMSF
from .ops import reference_mode

__all__ = [
    "DEFAULT_OPSET",
    "DEFAULT_SIZE",
    "INPUT_NAMES",
    "MAX_OPSET",
    "MIN_OPSET",
    "OUTPUT_NAMES",
    "RUNTIMES",
    "OnnxModel",
    "export_onnx",
    "inverse_3x3",
]

#: Lowest opset the graph exports at: the in-place slice writes of the intrinsics scaling
#: (``index_put``) and the slices by the dynamic batch need opset 11 (10 and 9 fail to export).
#: Every opset from 11 to 20 ran in ONNX Runtime 1.32 and OpenVINO 2026.5 within 5.3e-5 px of
#: eager (small preset, 64x128, 2 iterations, batch 2).
MIN_OPSET = 11
#: Highest opset the TorchScript exporter has operator translations for (torch 2.13's
#: ``torch.onnx._constants.ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET``).
MAX_OPSET = 20
#: The default: opset 17 runs in ONNX Runtime >= 1.14 and OpenVINO >= 2023.0.
DEFAULT_OPSET = 17
#: Network (height, width) of :func:`raft_msf.inference.predict`'s default.
DEFAULT_SIZE = (256, 832)
#: The model works at 1/8 of the input: H and W must be multiples of it.
SIZE_MULTIPLE = 8
INPUT_NAMES = ("image1", "image2", "K")
OUTPUT_NAMES = ("disparity", "scene_flow", "optical_flow")
#: Runtimes :class:`OnnxModel` loads a graph in.
RUNTIMES = ("onnxruntime", "openvino")
#: The ONNX domain names of the standard operator set.
_STANDARD_DOMAINS = ("", "ai.onnx")
#: Name of the dynamic batch dimension in the graph.
_BATCH_DIM = "batch"
_INSTALL_HINT = "pip install 'raft_msf[export]' (or pip install onnx)"
#: Warnings of torch's TorchScript-based exporter that say nothing about this graph (see export_onnx).
_EXPORTER_NOTICES = (
    ".*legacy TorchScript-based ONNX export",
    "The feature will be removed",
    ".*operator 'instance_norm' is set to train=True",
    "Constant folding - Only steps=1 can be constant folded",
)


# ---- the closed-form solve -------------------------------------------------------------------
def inverse_3x3(matrix: Tensor) -> Tensor:
    """Inverse of 3x3 matrices in closed form: the adjugate divided by the determinant.

    Args:
        matrix: (..., 3, 3) invertible matrices (intrinsics).

    Returns:
        (..., 3, 3) inverses, from products, sums and one division only (operators every ONNX
        runtime has). A singular matrix gives Inf/NaN entries (no check: the graph has no branches).
    """
    if matrix.dim() < 2 or tuple(matrix.shape[-2:]) != (3, 3):
        raise ValueError(f"matrix must be a (..., 3, 3) tensor, got shape {tuple(matrix.shape)}")
    a, b, c = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 0, 2]
    d, e, f = matrix[..., 1, 0], matrix[..., 1, 1], matrix[..., 1, 2]
    g, h, i = matrix[..., 2, 0], matrix[..., 2, 1], matrix[..., 2, 2]
    adjugate = torch.stack([
        e * i - f * h, c * h - b * i, b * f - c * e,
        f * g - d * i, a * i - c * g, c * d - a * f,
        d * h - e * g, b * g - a * h, a * e - b * d,
    ], dim=-1)
    determinant = a * adjugate[..., 0] + b * adjugate[..., 3] + c * adjugate[..., 6]
    return (adjugate / determinant.unsqueeze(-1)).reshape(matrix.shape)


def _isfinite(x: Tensor) -> Tensor:
    """``torch.isfinite(x)`` as |x| < inf: False for NaN (every comparison with NaN is) and for +-inf."""
    return x.abs() < math.inf


class _ExportFormulation(TorchFunctionMode):
    """While active, two torch calls of the reference ops run as equivalent formulas that export well.

    * ``torch.linalg.solve(A, B)`` with 3x3 ``A`` runs as ``inverse_3x3(A) @ B``: the reference
      projection solves K x = p for the rays, and ONNX has no solve (nor inverse) operator.
    * ``torch.isfinite(x)`` runs as |x| < inf (:func:`_isfinite`). The exporter writes isfinite as
      Not(Or(IsInf(Cast(x, double)), IsNaN(Cast(x, double)))), and OpenVINO 2026.5's CPU plugin
      computed the Where that the bilinear sampling selects with it wrongly when x came from a
      broadcast add (the lookup window's points): 4-px errors in the correlation lookup, 1.5 px in
      the final flow of a random model on noise at 128x256; ONNX Runtime was right.

    Other calls pass through.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is torch.linalg.solve and not kwargs and len(args) == 2 and tuple(args[0].shape[-2:]) == (3, 3):
            return torch.matmul(inverse_3x3(args[0]), args[1])
        if func in (torch.isfinite, Tensor.isfinite) and not kwargs and len(args) == 1:
            return _isfinite(args[0])
        return func(*args, **kwargs)


class _FinalEstimate(nn.Module):
    """The traced callable: ``model(image1, image2, K, iters=iters, final_only=True)``'s last estimate as a tuple."""

    def __init__(self, model: RAFTMSF, iters: int):
        super().__init__()
        self.model = model
        self.iters = iters

    def forward(self, image1: Tensor, image2: Tensor, K: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        out = self.model(image1, image2, K, iters=self.iters, final_only=True)
        return out.disp[-1], out.sf[-1], out.flow[-1]


# ---- argument checks -------------------------------------------------------------------------
def _check_model(model) -> None:
    from .model import InferenceModel

    if not isinstance(model, RAFTMSF):
        raise TypeError(f"model must be a raft_msf.model.RAFTMSF, got {type(model).__name__}")
    if isinstance(model, InferenceModel):
        raise TypeError("model must be the plain RAFTMSF, not its optimize() snapshot (InferenceModel): "
                        "export the model optimize() was given")
    training = sorted(name or type(model).__name__ for name, m in model.named_modules() if m.training)
    if training:
        raise ValueError(f"model must be in eval mode (call model.eval()): the graph holds the inference "
                         f"formulation, but {len(training)} module(s) are in training mode, e.g. {training[0]}")
    if model.config.mixed_precision:
        raise ValueError("model must have mixed_precision=False: the graph is float32 (load the weights into a "
                         "config with mixed_precision=False)")


def _check_int(value, name: str, low: int, high: Optional[int] = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {bound}, got {value}")
    return int(value)


def _check_size(size) -> Tuple[int, int]:
    try:
        height, width = size
    except (TypeError, ValueError):
        raise ValueError(f"size must be (height, width), got {size!r}") from None
    for value in (height, width):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0 or value % SIZE_MULTIPLE:
            raise ValueError(f"size must be (height, width) with positive multiples of {SIZE_MULTIPLE}, got {tuple(size)!r}")
    return int(height), int(width)


def _require_onnx() -> None:
    if importlib.util.find_spec("onnx") is None:
        raise ModuleNotFoundError(f"ONNX export needs the onnx package, which is not installed: {_INSTALL_HINT}")


# ---- export ----------------------------------------------------------------------------------
def export_onnx(
    model: RAFTMSF,
    path: Union[str, os.PathLike],
    size: Sequence[int] = DEFAULT_SIZE,
    iters: Optional[int] = None,
    opset: int = DEFAULT_OPSET,
    dynamic_batch: bool = True,
) -> Path:
    """Write ``model`` as an ONNX graph of standard operators (see the module docstring for its inputs and outputs).

    Args:
        model: a plain :class:`~raft_msf.model.RAFTMSF` in eval mode, float32 (``mixed_precision=False``).
        path: the .onnx file to write; written to a temporary file beside it and renamed, so an
            interrupted export leaves no torn file. Missing parent folders are created.
        size: network (height, width), positive multiples of 8; fixed in the graph.
        iters: recurrent updates unrolled into the graph (>= 1); None: the model's ``config.iters``.
        opset: ONNX opset, in [MIN_OPSET, MAX_OPSET].
        dynamic_batch: the batch dimension is dynamic (named "batch"); False fixes it to 1.

    Returns:
        The path written.

    Raises:
        TypeError: model is not a plain RAFTMSF.
        ValueError: the model is in training mode or mixed precision, or size, iters or opset are out of range.
        ModuleNotFoundError: the onnx package is missing.

    Example:
        >>> from raft_msf.model import RAFTMSF, load_config
        >>> model = RAFTMSF.from_config(load_config("small")).eval()
        >>> export_onnx(model, "small.onnx", size=(64, 128), iters=2)  # doctest: +SKIP
        PosixPath('small.onnx')
    """
    _check_model(model)
    height, width = _check_size(size)
    iters = model.config.iters if iters is None else _check_int(iters, "iters", 1)
    opset = _check_int(opset, "opset", MIN_OPSET, MAX_OPSET)
    if not isinstance(dynamic_batch, bool):
        raise ValueError(f"dynamic_batch must be a bool, got {type(dynamic_batch).__name__}")
    _require_onnx()
    import onnx

    target = Path(path)
    try:
        device = next(model.parameters()).device
    except StopIteration:
        device = torch.device("cpu")
    # Example inputs: only their shapes matter (the graph has no data-dependent branches); K has
    # positive focal lengths, as the model's input check requires.
    image = torch.full((1, 3, height, width), 0.5, device=device)
    K = torch.tensor([[[float(width), 0.0, (width - 1) / 2], [0.0, float(width), (height - 1) / 2], [0.0, 0.0, 1.0]]],
                     device=device)
    dynamic_axes = {name: {0: _BATCH_DIM} for name in INPUT_NAMES + OUTPUT_NAMES} if dynamic_batch else None
    graph = _FinalEstimate(model, iters).eval()  # the exporter sets the wrapper's mode on every sub-module
    with atomic_path(target, suffix=".onnx") as tmp:
        with warnings.catch_warnings():
            # The tracer warns about every Python value it records as a constant (the sizes, the
            # input checks); what it records is checked against eager in tests/test_export.py.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            # The exporter's own notices: the exporter chosen above is the legacy one; instance norm
            # exports with instance statistics (what eval mode uses, as there are no running ones);
            # the strided slices of the convex upsampling's reshapes are not folded into constants.
            for message in _EXPORTER_NOTICES:
                warnings.filterwarnings("ignore", message=message)
            with reference_mode(True), _ExportFormulation(), torch.no_grad():
                torch.onnx.export(graph, (image, image, K), str(tmp), dynamo=False, opset_version=opset,
                                  input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                                  dynamic_axes=dynamic_axes)
        proto = onnx.load(str(tmp))
        onnx.checker.check_model(proto)
        custom = sorted({f"{node.domain}::{node.op_type}" for node in proto.graph.node if node.domain not in _STANDARD_DOMAINS})
        if custom:
            raise RuntimeError(f"the exported graph holds non-standard operators {custom}; it would not run in "
                               "ONNX Runtime or OpenVINO")
    return target


# ---- running an exported graph ---------------------------------------------------------------
def _as_float32(x, name: str) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise ValueError(f"{name} must be a numpy array or a torch tensor, got {type(x).__name__}")
    return np.ascontiguousarray(x, dtype=np.float32)


class OnnxModel:
    """An exported graph loaded in ONNX Runtime or OpenVINO (CPU, float32), called like the network.

    Args:
        path: a file written by :func:`export_onnx`.
        runtime: ``"onnxruntime"`` or ``"openvino"``.
        threads: intra-op threads (ONNX Runtime) / inference threads (OpenVINO); None: the runtime's default.

    Calling it with (image1 (B, 3, H, W), image2, K (B, 3, 3)), numpy arrays or tensors, returns
    (disparity (B, 1, H, W), scene_flow (B, 3, H, W), optical_flow (B, 2, H, W)) as float32 numpy
    arrays. OpenVINO runs with ``INFERENCE_PRECISION_HINT=f32``: its CPU plugin would otherwise
    run bf16 on CPUs with native bf16.
    """

    def __init__(self, path: Union[str, os.PathLike], runtime: str = "onnxruntime", threads: Optional[int] = None):
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
        if threads is not None:
            threads = _check_int(threads, "threads", 1)
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no ONNX file at {path}")
        self.runtime = runtime
        if importlib.util.find_spec(runtime) is None:
            raise ModuleNotFoundError(f"the {runtime} package is not installed: pip install {runtime}")
        if runtime == "onnxruntime":
            import onnxruntime

            options = onnxruntime.SessionOptions()
            if threads is not None:
                options.intra_op_num_threads = threads
                options.inter_op_num_threads = 1
            self._session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        else:
            import openvino

            config = {"INFERENCE_PRECISION_HINT": "f32"}
            if threads is not None:
                config["INFERENCE_NUM_THREADS"] = threads
            self._compiled = openvino.Core().compile_model(str(path), "CPU", config)

    def __call__(self, image1, image2, K) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        feeds = {name: _as_float32(x, name) for name, x in zip(INPUT_NAMES, (image1, image2, K))}
        if self.runtime == "onnxruntime":
            return tuple(self._session.run(list(OUTPUT_NAMES), feeds))
        results = self._compiled(feeds)
        return tuple(np.asarray(results[self._compiled.output(name)]) for name in OUTPUT_NAMES)
