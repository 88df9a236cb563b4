"""Compute floors of the model's inference: its counted FLOPs and the host's float32 rates for them.

A call's floor is the time its counted FLOPs (convolutions and matrix products, from
``torch.utils.flop_counter`` on the pure-torch formulation) take at rates measured on this host in
the same run. Two floors, both float32 and with torch's threads:

- ``peak``: every FLOP at the best of two probes: a 2048x2048 sgemm and a 128->128 3x3
  convolution over a 128x416 map (channels-last, oneDNN), or at the call's own convolutions'
  average rate alone where that is higher (``rates.peak_from == "layers"``: a probe timed in a slow
  moment). A real layer mix seldom runs faster on
  the host, so a path's ``share_of_peak_floor`` (floor / its time) is at most about 1.
- ``layers``: each of the call's convolutions (recorded at the aten level) timed alone at its own
  shape (channels-last input and weight, no autograd), times the number of calls, plus the matrix
  products (the correlation volume) at the peak rate (raft_msf's own GEMM runs them near it; the
  BLAS sgemm probe ran at less than half of it on the AMD EPYC, MKL's AVX2 code):
  what the layers cost with nothing else in the call (no glue, no correlation lookups, no
  upsampling). Small 1/8-resolution convolutions run far below the peak rate; this floor says how
  much of a path's time is the convolutions themselves.

Elementwise work (activations, the lookups, the warps, the upsampling) is not counted: it is
bandwidth-bound, and benchmarks/bandwidth.py floors the lookups. :func:`time_split` says where a
path's time above the floors goes: one profiled call, its operators' own time by kind.
:func:`conv_in_call` splits the convolutions' share of it without the profiler (whose attribution
to single operators was off by up to 20 % on the AMD EPYC Zen 5 host): every convolution of a call
timed by the wall clock in the call, and the same call (its own arguments: packed weights,
post-ops) replayed alone; the difference is what the call's cache state costs them.
"""

from __future__ import annotations

import collections
import statistics
import time
from typing import Callable, Dict, List, NamedTuple, Tuple

import torch
from torch import nn
from torch.nn import functional as F
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

#: Side of the square sgemm probe (its operands, 16 MiB each, stream from L3/DRAM like the big layers).
SGEMM_N = 2048
#: Channels of the convolution probe: the encoders' widest full-width layers and the update block's GRU.
PROBE_CHANNELS = 128
#: Map of the convolution probe: 1/2 of 256x832, the size of the encoders' first layers. Fixed, so that
#: the peak is the host's, whatever size is timed (bigger maps ran slower: 402 against 516 GFLOP/s at
#: 188x624 on the AMD EPYC Zen 5 host).
PROBE_HW = (128, 416)
#: Timed repetitions per measurement, after one warm-up call; the fastest counts (a floor is what
#: the host can do, and noise only ever adds time).
REPS = 7


def _best_time(fn: Callable[[], object], reps: int = REPS) -> float:
    fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def count_flops(call: Callable[[], object]) -> Dict[str, float]:
    """FLOPs of ``call()`` by aten op (``flop_counter``'s rule: 2 per multiply-add), and their total."""
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        call()
    by_op = {str(op).replace("aten.", ""): float(n) for op, n in counter.get_flop_counts()["Global"].items()}
    return {"total": float(counter.get_total_flops()), "by_op": by_op}


class Conv(NamedTuple):
    """One 2-D convolution call: shapes and hyper-parameters."""
    in_shape: Tuple[int, ...]
    weight_shape: Tuple[int, ...]
    bias: bool
    stride: Tuple[int, int]
    padding: Tuple[int, int]
    dilation: Tuple[int, int]
    groups: int

    @classmethod
    def of(cls, in_shape: Tuple[int, ...], conv: nn.Conv2d) -> "Conv":
        return cls(tuple(in_shape), tuple(conv.weight.shape), conv.bias is not None, tuple(conv.stride),
                   tuple(conv.padding), tuple(conv.dilation), conv.groups)

    def flops(self) -> float:
        """FLOPs of the call (2 per multiply-add, as flop_counter counts)."""
        n, _, h, w = self.in_shape
        out_c, in_per_group, kh, kw = self.weight_shape
        oh = (h + 2 * self.padding[0] - self.dilation[0] * (kh - 1) - 1) // self.stride[0] + 1
        ow = (w + 2 * self.padding[1] - self.dilation[1] * (kw - 1) - 1) // self.stride[1] + 1
        return 2.0 * n * oh * ow * out_c * in_per_group * kh * kw

    def best_time(self, reps: int = REPS) -> float:
        """Best seconds of the call alone: channels-last input and weight, no autograd."""
        x = torch.randn(self.in_shape).contiguous(memory_format=torch.channels_last)
        weight = torch.randn(self.weight_shape).contiguous(memory_format=torch.channels_last)
        bias = torch.randn(self.weight_shape[0]) if self.bias else None
        with torch.no_grad():
            return _best_time(lambda: F.conv2d(x, weight, bias, self.stride, self.padding, self.dilation, self.groups),
                              reps)


class _RecordConvolutions(TorchDispatchMode):
    """Record the arguments of every aten convolution run while active (modules or functional calls)."""

    def __init__(self):
        super().__init__()
        self.calls: List[Tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.convolution.default:
            x, weight, bias, stride, padding, dilation, transposed, output_padding, groups = args
            if transposed:
                raise NotImplementedError("compute_floor counts plain convolutions only, got a transposed one")
            self.calls.append(Conv(tuple(x.shape), tuple(weight.shape), bias is not None, tuple(stride),
                                   tuple(padding), tuple(dilation), groups))
        return func(*args, **(kwargs or {}))


#: The operators :func:`conv_in_call` times (schema names, every overload): aten's convolution and
#: the oneDNN convolution with post-ops that a frozen snapshot (raft_msf.model.optimize) calls.
CONV_OP_NAMES = ("aten::convolution", "mkldnn::_convolution_pointwise")


def _signature(func, args, kwargs) -> Tuple:
    """A convolution call's operator and arguments, tensors by shape (what its time depends on)."""
    def key(a):
        if isinstance(a, torch.Tensor):
            return ("tensor", tuple(a.shape))
        return tuple(map(key, a)) if isinstance(a, (list, tuple)) else a
    return (str(func),) + tuple(key(a) for a in args) + tuple(sorted((k, key(v)) for k, v in kwargs.items()))


class _TimeConvolutions(TorchDispatchMode):
    """The wall-clock seconds of every :data:`CONV_OP_NAMES` call run while active, by signature,
    the first call's arguments and output shape of each signature, and their FLOPs."""

    def __init__(self):
        super().__init__()
        self.seconds: Dict[Tuple, List[float]] = collections.defaultdict(list)
        self.first: Dict[Tuple, Tuple] = {}
        self.flops: Dict[Tuple, float] = {}
        self.weight_shape: Dict[Tuple, Tuple[int, ...]] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func._schema.name.rstrip("_") not in CONV_OP_NAMES:  # the in-place variants too, to refuse them
            return func(*args, **kwargs)
        if func._schema.is_mutable:  # a replay would write into the call's tensors again
            raise NotImplementedError(f"conv_in_call times out-of-place convolutions only, got {func}")
        t0 = time.perf_counter()
        out = func(*args, **kwargs)
        seconds = time.perf_counter() - t0
        sig = _signature(func, args, kwargs)
        self.seconds[sig].append(seconds)
        if sig not in self.first:
            if func._schema.name == "aten::convolution" and args[6]:
                raise NotImplementedError("conv_in_call times plain convolutions only, got a transposed one")
            weight = args[2] if func._overloadname == "binary" else args[1]
            self.first[sig] = (func, args, kwargs)
            self.flops[sig] = 2.0 * out.numel() * weight.shape[1] * weight.shape[2] * weight.shape[3]
            self.weight_shape[sig] = tuple(weight.shape)
        return out


def conv_in_call(call: Callable[[], object], calls: int = 3, reps: int = REPS) -> Dict[str, object]:
    """The convolutions of ``call()`` in the call and replayed alone, by the wall clock.

    After one warm-up call, ``calls`` rounds, each of: one call with every convolution timed
    (:data:`CONV_OP_NAMES`), one call without (for the call's own time, ``wall_s``), and every
    signature's first call (the same tensors: input, packed weight, post-op operands) replayed
    ``reps`` times in a row after one untimed replay. The rounds interleave the three, so that a
    host whose speed drifts shifts them alike. Per call: ``in_call_s`` is the sum over signatures of
    the median in-call time times its calls, ``alone_s`` the same with the median replayed time;
    ``rest_s`` = ``wall_s`` (median) - ``in_call_s`` (everything but the convolutions).
    ``by_signature`` lists them by ``loss_s`` (in the call minus alone), largest first.
    Out-of-place convolutions only (a replay must not write into the call's tensors); the call's
    own in-place ops may have changed a kept input's values by the time it is replayed, which a
    float convolution's time does not depend on. Calls run under ``torch.no_grad``.
    """
    if calls < 1 or reps < 1:
        raise ValueError(f"calls and reps must be >= 1, got {calls} and {reps}")
    timer = _TimeConvolutions()
    walls: List[float] = []
    alone: Dict[Tuple, List[float]] = collections.defaultdict(list)
    with torch.no_grad():
        call()
        for _ in range(calls):
            with timer:
                call()
            t0 = time.perf_counter()
            call()
            walls.append(time.perf_counter() - t0)
            for sig, (func, args, kwargs) in timer.first.items():
                func(*args, **kwargs)
                for _ in range(reps):
                    t0 = time.perf_counter()
                    func(*args, **kwargs)
                    alone[sig].append(time.perf_counter() - t0)
    rows = []
    for sig in timer.first:
        n = len(timer.seconds[sig]) / calls
        in_call, by_itself = statistics.median(timer.seconds[sig]), statistics.median(alone[sig])
        rows.append({"op": sig[0], "input_shape": list(sig[1][1]), "weight_shape": list(timer.weight_shape[sig]),
                     "calls": n, "flops": timer.flops[sig] * n,
                     "in_call_s": in_call * n, "alone_s": by_itself * n, "loss_s": (in_call - by_itself) * n,
                     "signature": repr(sig[1:])})
    rows.sort(key=lambda r: r["loss_s"], reverse=True)
    in_call_s = sum(r["in_call_s"] for r in rows)
    wall = statistics.median(walls)
    return {"conv_calls": sum(r["calls"] for r in rows), "conv_flops": sum(r["flops"] for r in rows),
            "in_call_s": in_call_s, "alone_s": sum(r["alone_s"] for r in rows), "wall_s": wall,
            "rest_s": wall - in_call_s, "calls": calls, "reps": reps, "by_signature": rows}


def conv_probe() -> "Conv":
    """The convolution probe: PROBE_CHANNELS -> PROBE_CHANNELS 3x3 over a PROBE_HW map."""
    return Conv((1, PROBE_CHANNELS, *PROBE_HW), (PROBE_CHANNELS, PROBE_CHANNELS, 3, 3), True, (1, 1), (1, 1), (1, 1), 1)


def peak_rates(reps: int = REPS) -> Dict[str, float]:
    """Float32 FLOP/s of the two probes: a SGEMM_N^2 sgemm and a PROBE_CHANNELS 3x3 conv over PROBE_HW."""
    a, b = torch.randn(SGEMM_N, SGEMM_N), torch.randn(SGEMM_N, SGEMM_N)
    sgemm = 2.0 * SGEMM_N**3 / _best_time(lambda: a @ b, reps)
    probe = conv_probe()
    shape = probe.in_shape
    conv = probe.flops() / probe.best_time(reps)
    return {"sgemm_flop_per_s": sgemm, "conv3x3_flop_per_s": conv, "peak_flop_per_s": max(sgemm, conv),
            "sgemm_n": SGEMM_N, "conv_probe_shape": list(shape), "threads": torch.get_num_threads()}


def model_floor(call: Callable[[], object], reps: int = REPS) -> Dict[str, object]:
    """Counted FLOPs of ``call()`` (a model call in its pure-torch formulation), the host's rates and
    the two floors in seconds. The convolutions are recorded during a second call."""
    flops = count_flops(call)
    recorder = _RecordConvolutions()
    with torch.no_grad(), recorder:
        call()
    counts = collections.Counter(recorder.calls)
    layer_s = sum(n * conv.best_time(reps) for conv, n in counts.items())
    rates = peak_rates(reps)
    # The peak is at least what the call's own convolutions reached alone: a probe timed in a slow
    # moment (512 against the layers' 534 GFLOP/s once, AMD EPYC) must not lower the floor.
    conv_flops = sum(conv.flops() for conv in recorder.calls)
    if layer_s > 0 and conv_flops / layer_s > rates["peak_flop_per_s"]:
        rates["peak_flop_per_s"] = conv_flops / layer_s
        rates["peak_from"] = "layers"
    matmul_flops = flops["total"] - flops["by_op"].get("convolution", 0.0)
    layers_floor = layer_s + matmul_flops / rates["peak_flop_per_s"]
    return {
        "flops": flops, "rates": rates,
        "conv_calls": len(recorder.calls), "distinct_conv_shapes": len(counts),
        "recorded_conv_flops": sum(conv.flops() for conv in recorder.calls),
        "peak_floor_s": flops["total"] / rates["peak_flop_per_s"],
        "layers_floor_s": layers_floor,
        "layers_flop_per_s": flops["total"] / layers_floor,
    }


def shares(floor: Dict[str, object], seconds: float) -> Dict[str, float]:
    """A path's time against the floors: floor / time (1 = at the floor)."""
    return {"share_of_peak_floor": round(floor["peak_floor_s"] / seconds, 3),
            "share_of_layers_floor": round(floor["layers_floor_s"] / seconds, 3)}


#: Operator kinds of :func:`time_split`, by profiler event name (the self time of each event).
SPLIT_KINDS = {
    "convolutions": ("aten::mkldnn_convolution", "mkldnn::_convolution_pointwise", "aten::convolution",
                     "aten::_convolution", "aten::conv2d", "aten::thnn_conv2d", "aten::_slow_conv2d_forward"),
    "correlation": ("raft_msf::corr_pyramid", "raft_msf::corr_lookup", "raft_msf::corr_lookup_alt"),
    "norms": ("aten::native_batch_norm", "aten::instance_norm", "aten::batch_norm", "raft_msf::instance_norm_"),
    "copies and concatenation": ("aten::copy_", "aten::cat", "aten::contiguous", "aten::clone"),
    # the activations and the GRU's gates (what a fused gate kernel would take on)
    "elementwise": ("aten::relu", "aten::relu_", "aten::clamp_min", "aten::clamp_min_", "aten::leaky_relu",
                    "aten::sigmoid", "aten::sigmoid_", "aten::tanh", "aten::tanh_", "aten::lerp", "aten::mul",
                    "aten::mul_", "aten::add", "aten::add_", "aten::sub", "aten::sub_", "aten::_add_relu_"),
}


def time_split(call: Callable[[], object], conv_flops: float, warmup: int = 2) -> Dict[str, float]:
    """Where the time of ``call()`` goes: one call under ``torch.profiler`` after ``warmup`` calls.

    The self time of every operator on the calling thread (its worker threads' time is inside it),
    summed by :data:`SPLIT_KINDS`, the other operators together, and the rest of the call's wall
    time (Python, dispatch, the profiler's own cost) as ``outside_operators_s``. ``conv_flop_per_s``
    is ``conv_flops`` (the call's counted convolution FLOPs) over the convolutions' time.
    """
    with torch.no_grad():
        for _ in range(warmup):
            call()
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            call()
            wall = time.perf_counter() - t0
    self_s: Dict[str, float] = collections.defaultdict(float)
    for event in prof.key_averages():
        self_s[event.key] += event.self_cpu_time_total / 1e6
    split = {f"{kind}_s": sum(self_s.pop(name, 0.0) for name in names) for kind, names in SPLIT_KINDS.items()}
    split["other_operators_s"] = sum(t for name, t in self_s.items() if "::" in name)
    split["outside_operators_s"] = wall - sum(split.values())
    split["wall_s"] = wall
    split["conv_flop_per_s"] = conv_flops / split["convolutions_s"] if split["convolutions_s"] > 0 else 0.0
    return {k: round(v, 6) if k.endswith("_s") else v for k, v in split.items()}
