"""Inference time and peak memory of RAFTMSF per image pair: C++ kernel path vs pure-torch reference path.

Method:
  * Memory: every case's process first calls ``raft_msf.ops.keep_freed_memory()`` (``--malloc keep``,
    the default, as the ``raft-msf`` commands run), so glibc keeps freed blocks for the next call;
    ``--malloc default`` keeps glibc's own thresholds. The JSON records which (``malloc``).
  * Each (size, path) case runs in its own spawned process, so the peak resident set size
    (getrusage ru_maxrss) measured there belongs to that case alone; ``peak_rss_increase_mib``
    is the peak minus the RSS just before the first forward (model and inputs already built),
    i.e. the working memory of one inference call.
  * The model (default: the release-size config, seed 0) runs in eval mode under
    torch.inference_mode with batch 1 and ``--iters`` updates (10 = the paper's setting).
    One warm-up call, then ``--runs`` timed calls (time.perf_counter around the whole call, or
    with ``--cpu-time --threads 1`` time.process_time, for a machine shared with other jobs):
    the median is reported with min/max.
  * The split comes from one extra call under torch.profiler: the model wraps its stages in
    record_function labels (raft_msf.encoders, raft_msf.corr_pyramid, raft_msf.corr_lookup,
    raft_msf.geometry, raft_msf.update, raft_msf.upsample); each label's total CPU time
    (children included) is reported in ms and as a share of the profiled call, plus
    ``correlation_ms`` = pyramid + lookups. Profiling adds some overhead, so use the shares,
    and the un-profiled median for the total.
  * Paths: "kernel" is the plain RAFTMSF in eval mode (float32, C++ kernels for CPU tensors, the
    fused GRU); "snapshot" its frozen inference snapshot ``raft_msf.model.optimize(model, image_size=(H, W))`` (folded
    batch norms, oneDNN-packed 1/8-resolution stages, channels-last encoders image by image) and
    "snapshot_final" the same with ``final_only=True``: what ``predict`` / ``raft-msf infer`` run;
    "snapshot_unsized_final" that without ``image_size`` (weights packed in oneDNN's default
    blocking, reordered on every call where its convolution picks another);
    "bf16" the snapshot of the same weights with ``mixed_precision=True`` (bf16 channels-last stages
    on CPUs with AMX-BF16 / AVX512-BF16, raft_msf.model.bf16; elsewhere the model's bf16 autocast); "release" the release's
    formulation (benchmarks/release.py: RAFT's grid_sample CorrBlock, pure-torch warps, RAFT's
    GRU, float32, contiguous); "reference" forces raft_msf.ops.reference_mode() only;
    "final" the kernel path with ``final_only=True`` (what ``raft_msf.inference.predict`` runs: the
    mask head and the upsampling for the last iteration only, RAFT's "upsampling only at the
    end"; the release formulation upsamples every iteration, as the release does); "release_final"
    the release formulation with ``final_only=True`` (RAFT's timing convention for both sides:
    ``final`` vs ``release_final`` is the like-for-like ratio of upsampling only at the end); "compiled" is
    the kernel path under ``torch.compile(model, fullgraph=True)`` (inductor,
    default options; opt-in, as its first call compiles for a minute or more: ``compile_s``
    is that call's time, and the peak RSS includes compilation; record_function labels vanish
    in the compiled graph, so no split). ``--interleave`` takes it too: its first call there is
    the warm-up and the compilation (``compile_and_first_call_s``). "onnxruntime" and "openvino"
    (``--interleave`` only) run the model exported by :func:`raft_msf.export.export_onnx` (once
    per size, in the same process: ``onnx.export_s``) in ONNX Runtime / OpenVINO (CPU, float32,
    as many threads as torch): the final iteration only, so their like-for-like baseline is
    "final" (``vs_final``: a ratio per round, final's time over theirs); with ``snapshot_final`` among
    the paths, ``snapshot_final_vs_onnx`` holds what ``predict`` runs against each runtime likewise,
    and ``snapshot_vs_plain`` the snapshots against the plain model (and, as
    ``snapshot_final_vs_unsized``, the sized snapshot against ``snapshot_unsized_final``).
    ``registered_ops`` lists the torch.ops.raft_msf operators found.
  * Floors (issue 29; ``--no-floor`` skips them): after the timings, one more process per size counts
    the FLOPs of each computation the paths run (raft_msf's pure-torch formulation, every iteration
    upsampled or the final one only; the release formulation) and measures this host's float32
    rates (benchmarks/compute_floor.py): the ``peak`` floor is the counted FLOPs at the best of a
    2048^2 sgemm, a 128->128 3x3 convolution over a 128x416 map and the model's convolutions' own
    average rate, the ``layers`` floor the model's convolutions each timed alone at its own shape
    plus the matmuls at the peak rate. With ``snapshot_final`` among the paths, one profiled call of
    it is split by operator kind (``split``: where the time above the floor goes), and its
    convolutions are timed in the call and each replayed alone by the wall clock
    (``split.conv_in_call``, compute_floor.conv_in_call), which splits its time above the peak
    floor into the convolutions' shapes, the call's cache state and the rest (:func:`above_floor`).
    Each path is reported as a share of both (floor / median time) under ``floors`` in the JSON.
  * Targets (issue 29, ``targets`` in the JSON; interleaved runs at :data:`TARGET_SIZES`): ``snapshot_final`` at
    >= :data:`TARGET_SHARE_OF_PEAK_FLOOR` of the peak floor (the median of its per-round shares
    against the probe timed in each round) and >= :data:`TARGET_VS_OPENVINO` times OpenVINO; each
    printed as met or not with the distance to its line.
  * Before timing, the kernel and bf16 cases run one release-formulation call in the same
    process and record the final full-resolution flow's mean end-point difference to it
    (``check_vs_release``); the kernel path must agree to float tolerance or the case fails.
    The bf16 case's reference is a float32 model with its weights (until 2026-12-21 late it was
    the bf16-configured model itself, whose release-formulation call also ran in bf16, so the
    bf16 EPDs recorded before then, 0.24-0.26 px at 256x832, compare bf16 with bf16).

Usage:
  python benchmarks/model_runtime.py            # 256x832 and 376x1248, 3 runs each, kernel/bf16/release
  python benchmarks/model_runtime.py --quick    # 128x256, 1 run, 2 iterations (smoke; RAFT's grid_sample
                                                # lookup needs every pyramid level >= 2 pixels)
  python benchmarks/model_runtime.py --rounds 5 --paths kernel release
                                                # noisy host: the sweep 5 times, a ratio per round
                                                # (its paths back to back), the median reported
  python benchmarks/model_runtime.py --interleave 7 --paths kernel final bf16 release
                                                # noisier host: per size one process calls the
                                                # paths in turn (order rotated), 7 rounds, a ratio
                                                # per round from calls seconds apart, the median
  python benchmarks/model_runtime.py --sizes 256x832 --interleave 5 --paths final release onnxruntime openvino
                                                # the exported ONNX graph in ONNX Runtime and
                                                # OpenVINO beside the eager paths
Writes benchmarks/results/model_runtime.json (or --out) atomically.
"""

from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

LABELS = ("raft_msf.encoders", "raft_msf.corr_pyramid", "raft_msf.corr_lookup", "raft_msf.geometry",
          "raft_msf.update", "raft_msf.upsample")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
#: The kernel path's final flow must match the release formulation's to this mean end-point
#: difference, relative to the mean flow magnitude (float32 reassociation over 10 updates).
KERNEL_CHECK_RTOL = 1e-3
#: Paths that run the frozen snapshot raft_msf.model.optimize(model) ("bf16": of the mixed-precision model).
SNAPSHOT_PATHS = ("snapshot", "snapshot_final", "snapshot_unsized_final", "bf16")
#: Paths that upsample the final iteration only.
FINAL_ONLY_PATHS = ("final", "release_final", "snapshot_final", "snapshot_unsized_final")
#: Paths that run the exported ONNX graph (raft_msf.export), each named by its runtime (raft_msf.export.RUNTIMES).
ONNX_PATHS = ("onnxruntime", "openvino")
#: The eager path that computes what the ONNX graph computes (the final iteration only).
ONNX_BASELINE = "final"
#: Repetitions of the convolution probe in each interleaved round (the best counts; ~10 ms each).
PROBE_REPS_PER_ROUND = 3
#: Issue 29's targets for what predict() runs (snapshot_final), float32: its share of the peak floor
#: and its speed against the release's ONNX export in OpenVINO.
TARGET_SHARE_OF_PEAK_FLOOR = 0.90
TARGET_VS_OPENVINO = 1.25
#: The image sizes issue 29 sets them for (H, W).
TARGET_SIZES = ((256, 832), (376, 1248))


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _inputs(h: int, w: int):
    """The timed image pair (uniform noise, seed 0) and KITTI-like intrinsics scaled to width w."""
    import torch

    g = torch.Generator().manual_seed(0)
    img1 = torch.rand(1, 3, h, w, generator=g)
    img2 = torch.rand(1, 3, h, w, generator=g)
    f = 721.5 * w / 1242.0
    return img1, img2, torch.tensor([[[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]])


def _case(args: Dict, queue) -> None:
    import torch

    import raft_msf
    from raft_msf.model import RAFTMSF, RAFTMSFConfig, load_config, optimize
    from release import release_formulation

    if args["threads"]:
        torch.set_num_threads(args["threads"])
    torch.manual_seed(0)
    cfg = load_config(args["config"])
    if args["path"] == "bf16":
        cfg = RAFTMSFConfig.from_dict({**cfg.to_dict(), "mixed_precision": True})
    model = RAFTMSF.from_config(cfg).eval()
    h, w = args["size"]
    img1, img2, K = _inputs(h, w)
    if args["path"] in ("release", "release_final"):
        mode = release_formulation()
    else:
        mode = raft_msf.ops.reference_mode(args["path"] == "reference")
    run = torch.compile(model, fullgraph=True) if args["path"] == "compiled" else model
    if args["path"] in SNAPSHOT_PATHS:  # as predict() makes it, packed for the size (but the unsized path)
        run = optimize(model, image_size=None if args["path"] == "snapshot_unsized_final" else (h, w))

    def call(module=run, final_only=args["path"] in FINAL_ONLY_PATHS):
        with torch.no_grad() if args["path"] == "compiled" else torch.inference_mode():
            return module(img1, img2, K, iters=args["iters"], final_only=final_only)

    check = None
    compile_s = None
    if args["path"] == "compiled":
        t0 = time.perf_counter()
        call()
        compile_s = time.perf_counter() - t0
    if args["path"] in ("kernel", "final", "compiled") + SNAPSHOT_PATHS:
        reference = model
        if args["path"] == "bf16":  # the float32 release: a float32 model with the same weights
            reference = RAFTMSF.from_config(load_config(args["config"])).eval()
            reference.load_state_dict(model.state_dict())
        with release_formulation():
            want = call(reference, False).flow[-1]
        got = call().flow[-1]
        epe = float((got - want).norm(dim=1).mean())
        magnitude = float(want.norm(dim=1).mean())
        check = {"flow_epe_vs_release_px": round(epe, 5), "flow_mean_magnitude_px": round(magnitude, 3)}
        if args["path"] != "bf16" and not epe <= KERNEL_CHECK_RTOL * magnitude:
            raise AssertionError(f"{args['path']} path disagrees with the release formulation: {check}")

    with mode:
        rss_before = _rss_mib()
        call()  # warm-up
        times = []
        clock = time.process_time if args["cpu_time"] else time.perf_counter
        for _ in range(args["runs"]):
            t0 = clock()
            call()
            times.append(clock() - t0)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
        split_ms, profiled = None, None
        if args["path"] != "compiled":
            with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
                t0 = time.perf_counter()
                call()
                profiled = time.perf_counter() - t0
            split = {}
            for event in prof.key_averages():
                if event.key in LABELS:
                    split[event.key] = event.cpu_time_total / 1000.0
            split_ms = {k.split(".", 1)[1] + "_ms": round(split.get(k, 0.0), 2) for k in LABELS}
            split_ms["correlation_ms"] = round(split_ms["corr_pyramid_ms"] + split_ms["corr_lookup_ms"], 2)
    queue.put({
        "size": [h, w],
        "path": args["path"],
        "iters": args["iters"],
        "runs": args["runs"],
        "median_s": round(statistics.median(times), 4),
        "min_s": round(min(times), 4),
        "max_s": round(max(times), 4),
        "peak_rss_mib": round(peak, 1),
        "peak_rss_increase_mib": round(peak - rss_before, 1),
        "compile_s": None if compile_s is None else round(compile_s, 1),
        "profiled_call_s": None if profiled is None else round(profiled, 4),
        "split_profiled": split_ms,
        "split_share": None if split_ms is None else {k: round(v / (profiled * 1000.0), 3) for k, v in split_ms.items()},
        "threads": torch.get_num_threads(),
        "clock": "process_cpu" if args["cpu_time"] else "wall",
        "check_vs_release": check,
    })


def _interleaved_case(args: Dict, queue) -> None:
    """All paths of one size in one process, called in turn: ``interleave`` rounds of one timed call each.

    Each round calls every path once (the order rotated by one per round) and yields one ratio
    per path against the release call of the same round, seconds apart, so a host whose speed
    drifts over minutes changes both sides of a ratio alike. No memory or profile figures here.
    """
    import contextlib

    import torch

    import raft_msf
    from raft_msf.model import RAFTMSF, RAFTMSFConfig, load_config, optimize
    from release import release_formulation

    if args["threads"]:
        torch.set_num_threads(args["threads"])
    torch.manual_seed(0)
    cfg = load_config(args["config"])
    model = RAFTMSF.from_config(cfg).eval()
    models = {}
    if "bf16" in args["paths"]:  # the same weights, mixed_precision on: its snapshot
        mixed = RAFTMSF.from_config(RAFTMSFConfig.from_dict({**cfg.to_dict(), "mixed_precision": True})).eval()
        mixed.load_state_dict(model.state_dict())
        models["bf16"] = optimize(mixed)
    h, w = args["size"]
    if any(path in args["paths"] for path in ("snapshot", "snapshot_final")):  # as predict() makes it
        models["snapshot"] = models["snapshot_final"] = optimize(model, image_size=(h, w))
    if "snapshot_unsized_final" in args["paths"]:
        models["snapshot_unsized_final"] = optimize(model)
    if "compiled" in args["paths"]:
        models["compiled"] = torch.compile(model, fullgraph=True)
    img1, img2, K = _inputs(h, w)
    modes = {"release": release_formulation, "release_final": release_formulation,
             "reference": lambda: raft_msf.ops.reference_mode(True)}
    onnx_info = None
    onnx_paths = [path for path in args["paths"] if path in ONNX_PATHS]
    if onnx_paths:
        onnx_calls, onnx_info = _onnx_callables(model, (h, w), args["iters"], onnx_paths)
        models.update(onnx_calls)

    def call(path):
        if path in ONNX_PATHS:
            return models[path](img1, img2, K)
        grad_mode = torch.no_grad() if path == "compiled" else torch.inference_mode()  # as the per-process mode
        with modes.get(path, contextlib.nullcontext)(), grad_mode:
            return models.get(path, model)(img1, img2, K, iters=args["iters"],
                                           final_only=path in FINAL_ONLY_PATHS)

    want = call("release").flow[-1]
    checks = {}
    compile_s = None
    for path in args["paths"]:
        t0 = time.perf_counter()
        got = call(path).flow[-1]  # also the warm-up (and, for "compiled", the compilation)
        if path == "compiled":
            compile_s = round(time.perf_counter() - t0, 1)
        epe, magnitude = float((got - want).norm(dim=1).mean()), float(want.norm(dim=1).mean())
        checks[path] = {"flow_epe_vs_release_px": round(epe, 5), "flow_mean_magnitude_px": round(magnitude, 3)}
        if path not in ("bf16", "release") and not epe <= KERNEL_CHECK_RTOL * magnitude:
            raise AssertionError(f"{path} path disagrees with the release formulation: {checks[path]}")
    clock = time.process_time if args["cpu_time"] else time.perf_counter
    times = {path: [] for path in args["paths"]}
    # the floor's convolution probe timed in every round too: a share per round is then immune to the
    # host's speed drifting between this process and the floor's (a shared host's does, by 5 % and more)
    import compute_floor

    probe = compute_floor.conv_probe()
    probe_rates = []
    for rnd in range(args["interleave"]):
        k = rnd % len(args["paths"])
        probe_rates.append(probe.flops() / probe.best_time(PROBE_REPS_PER_ROUND))
        for path in args["paths"][k:] + args["paths"][:k]:
            t0 = clock()
            call(path)
            times[path].append(clock() - t0)
    ratios = {path: [round(r / t, 3) for r, t in zip(times["release"], times[path])]
              for path in args["paths"] if path != "release"}
    like_for_like = None  # final vs release_final: both upsample only at the end
    if "final" in times and "release_final" in times:
        per_round = [round(r / t, 3) for r, t in zip(times["release_final"], times["final"])]
        like_for_like = {"ratio_per_round": per_round, "speedup": round(statistics.median(per_round), 3)}
    vs_plain = {}  # the snapshot vs the plain model, the same computation (per-round ratios)
    for snap, plain in (("snapshot", "kernel"), ("snapshot_final", "final"), ("snapshot_final", "snapshot_unsized_final")):
        if snap in times and plain in times:
            per_round = [round(p / t, 3) for p, t in zip(times[plain], times[snap])]
            key = snap if plain != "snapshot_unsized_final" else "snapshot_final_vs_unsized"
            vs_plain[key] = {"vs": plain, "ratio_per_round": per_round, "speedup": round(statistics.median(per_round), 3)}
    vs_final = None  # the ONNX paths vs the eager call of the same computation
    if ONNX_BASELINE in times and onnx_paths:
        vs_final = {}
        for path in onnx_paths:
            per_round = [round(f / t, 3) for f, t in zip(times[ONNX_BASELINE], times[path])]
            vs_final[path] = {"ratio_per_round": per_round, "speedup": round(statistics.median(per_round), 3)}
    vs_onnx = {}  # what predict() runs (the snapshot) against each runtime: issue 29's figure
    if "snapshot_final" in times:
        for path in onnx_paths:
            per_round = [round(o / t, 3) for o, t in zip(times[path], times["snapshot_final"])]
            vs_onnx[path] = {"ratio_per_round": per_round, "speedup": round(statistics.median(per_round), 3)}
    queue.put({
        "size": [h, w], "iters": args["iters"], "interleaved_rounds": args["interleave"],
        # to the microsecond: the per-round ratios above, recomputed from these, agree to 1e-4 even
        # for --quick's 10-50 ms calls (at 0.1 ms they were off by up to 2e-3)
        "times_s": {p: [round(t, 6) for t in v] for p, v in times.items()},
        "median_s": {p: round(statistics.median(v), 4) for p, v in times.items()},
        "ratio_per_round": ratios,
        "speedup_vs_release": {p: round(statistics.median(v), 3) for p, v in ratios.items()},
        "threads": torch.get_num_threads(), "clock": "process_cpu" if args["cpu_time"] else "wall",
        "check_vs_release": checks, "compile_and_first_call_s": compile_s,
        "final_vs_release_final": like_for_like, "onnx": onnx_info, "vs_final": vs_final,
        "snapshot_vs_plain": vs_plain or None, "snapshot_final_vs_onnx": vs_onnx or None,
        "probe_flop_per_s_per_round": [round(r) for r in probe_rates],
    })


def _onnx_callables(model, size, iters: int, paths: List[str]):
    """Export ``model`` once (raft_msf.export) and load it in each runtime of ``paths``.

    Returns ({path: callable (img1, img2, K) -> SceneFlowOutput of the final iteration}, the export's
    figures and the runtimes' versions). The runtimes get torch's thread count.
    """
    import importlib.metadata
    import tempfile

    import torch

    from raft_msf.export import DEFAULT_OPSET, OnnxModel, export_onnx
    from raft_msf.model import SceneFlowOutput

    calls = {}
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        path = export_onnx(model, Path(folder) / "model.onnx", size=size, iters=iters, opset=DEFAULT_OPSET)
        info = {"export_s": round(time.perf_counter() - t0, 1), "opset": DEFAULT_OPSET,
                "file_mib": round(path.stat().st_size / 2**20, 1), "threads": torch.get_num_threads(),
                "versions": {runtime: importlib.metadata.version(runtime) for runtime in paths}}
        for runtime in paths:  # each loads the file now: the folder may go afterwards
            runner = OnnxModel(path, runtime, threads=torch.get_num_threads())

            def call(img1, img2, K, runner=runner):
                disp, sf, flow = (torch.from_numpy(x) for x in runner(img1, img2, K))
                return SceneFlowOutput([disp], [sf], [flow])

            calls[runtime] = call
    return calls, info


def _floor_kind(path: str) -> str:
    """Which counted computation a path runs: the release formulation's or raft_msf's, every
    iteration upsampled or the final one only (the ONNX graph computes the final iteration only)."""
    release = path.startswith("release")
    final = path in FINAL_ONLY_PATHS or path in ONNX_PATHS
    return ("release" if release else "raft_msf") + ("_final" if final else "")


def _floor_case(args: Dict, queue) -> None:
    """The compute floors of one size (benchmarks/compute_floor.py) for each computation the paths run."""
    import torch

    import compute_floor
    import raft_msf
    from raft_msf.model import RAFTMSF, load_config
    from release import release_formulation

    if args["threads"]:
        torch.set_num_threads(args["threads"])
    torch.manual_seed(0)
    model = RAFTMSF.from_config(load_config(args["config"])).eval()
    h, w = args["size"]
    img1, img2, K = _inputs(h, w)
    floors = {}
    for kind in sorted({_floor_kind(path) for path in args["paths"]}):
        formulation = release_formulation if kind.startswith("release") else (
            lambda: raft_msf.ops.reference_mode(True))

        def call(formulation=formulation, final_only=kind.endswith("_final")):
            with formulation():
                return model(img1, img2, K, iters=args["iters"], final_only=final_only)

        floors[kind] = compute_floor.model_floor(call)
    split = None
    if "snapshot_final" in args["paths"]:  # where predict()'s time goes (the floor's "why")
        from raft_msf.model import optimize

        snapshot = optimize(model, image_size=(h, w))

        def predict_call():
            return snapshot(img1, img2, K, iters=args["iters"], final_only=True)

        split = compute_floor.time_split(predict_call, floors["raft_msf_final"]["flops"]["by_op"].get("convolution", 0.0))
        split["conv_in_call"] = compute_floor.conv_in_call(predict_call)
    queue.put({"size": [h, w], "threads": torch.get_num_threads(), "floors": floors, "split": split})


def above_floor(floor: Dict, convs: Dict) -> Dict[str, float]:
    """Where a snapshot call's time above the peak floor goes, in seconds (the terms add up to ``above_s``).

    ``floor``: compute_floor.model_floor of the formulation (its counted FLOPs and peak rate);
    ``convs``: compute_floor.conv_in_call of the snapshot call. ``conv_shapes_s``: the snapshot's
    convolutions replayed alone over their counted FLOPs at the peak rate (their shapes' rates, the
    FLOPs the snapshot adds, such as padded output channels, and oneDNN's fixed cost per call);
    ``conv_cache_s``: the same convolutions in the call over alone (the call's cache state);
    ``rest_s``: the rest of the call over the matrix products at the peak rate (the correlation
    volume is a matrix product; the lookups, norms, concatenations, elementwise work, Python and
    dispatch are not counted and all land here).
    """
    peak = floor["rates"]["peak_flop_per_s"]
    counted = floor["flops"]["total"]
    conv_counted = floor["flops"]["by_op"].get("convolution", 0.0)
    terms = {"conv_shapes_s": convs["alone_s"] - conv_counted / peak,
             "conv_cache_s": convs["in_call_s"] - convs["alone_s"],
             "rest_s": convs["rest_s"] - (counted - conv_counted) / peak}
    return {**terms, "above_s": convs["wall_s"] - counted / peak}


def _print_above_floor(tag: str, floor: Dict, convs: Dict) -> None:
    terms = above_floor(floor, convs)
    top = ", ".join(f"{r['weight_shape'][1]}->{r['weight_shape'][0]} {r['weight_shape'][2]}x{r['weight_shape'][3]} "
                    f"at {r['input_shape'][2]}x{r['input_shape'][3]} {r['loss_s'] * 1e3:+.1f} ms"
                    for r in convs["by_signature"][:3])
    print(f"{tag} snapshot_final above the peak floor ({floor['peak_floor_s']:.3f} s), by the wall clock: "
          f"{convs['wall_s']:.3f} s a call (median of {convs['calls']}), {terms['above_s'] * 1e3:+.0f} ms = its "
          f"{convs['conv_calls']:.0f} convolutions replayed alone, over their counted FLOPs at the peak rate "
          f"{terms['conv_shapes_s'] * 1e3:+.0f} ms ({convs['alone_s']:.3f} s) + the same in the call "
          f"{terms['conv_cache_s'] * 1e3:+.0f} ms ({convs['in_call_s']:.3f} s; most: {top}) + the rest of the call "
          f"over the matrix products' floor {terms['rest_s'] * 1e3:+.0f} ms ({convs['rest_s']:.3f} s)", flush=True)


def _floor_report(size, paths: List[str], median_s: Dict[str, float], args,
                  interleaved: Optional[Dict] = None) -> Dict:
    """Run the floor case of ``size``, print it and each path's share of it; the JSON entry.

    With an ``interleaved`` result, also each path's share per round against the convolution probe
    timed in that round (its counted FLOPs at the probe's rate over its time), and their median.
    """
    import compute_floor

    floor = _run_case({"size": size, "paths": paths, "iters": args.iters, "threads": args.threads,
                       "config": args.config, "floor": True, "malloc": args.malloc})
    tag = f"{size[0]}x{size[1]}"
    for kind, f in floor["floors"].items():
        r = f["rates"]
        print(f"{tag} floor of {kind}: {f['flops']['total'] / 1e9:.1f} GFLOP counted "
              f"({', '.join(f'{op} {n / 1e9:.1f}' for op, n in f['flops']['by_op'].items())}); "
              f"sgemm {r['sgemm_flop_per_s'] / 1e9:.0f} GFLOP/s, conv 3x3 probe {r['conv3x3_flop_per_s'] / 1e9:.0f} GFLOP/s "
              f"-> peak floor {f['peak_floor_s']:.3f} s; its {f['conv_calls']} convolutions alone "
              f"({f['distinct_conv_shapes']} shapes) + matmuls -> layers floor {f['layers_floor_s']:.3f} s "
              f"({f['layers_flop_per_s'] / 1e9:.0f} GFLOP/s)", flush=True)
    split = floor.get("split")
    if split:
        conv_rate = split["conv_flop_per_s"] / floor["floors"]["raft_msf_final"]["rates"]["conv3x3_flop_per_s"]
        rest = split["wall_s"] - split["convolutions_s"]
        print(f"{tag} snapshot_final, one profiled call of {split['wall_s']:.3f} s: convolutions "
              f"{split['convolutions_s']:.3f} s at {split['conv_flop_per_s'] / 1e9:.0f} GFLOP/s ({conv_rate:.0%} of the "
              f"probe); the other {rest:.3f} s ({rest / split['wall_s']:.0%}): correlation {split['correlation_s']:.3f}, "
              f"norms {split['norms_s']:.3f}, copies and concatenation {split['copies and concatenation_s']:.3f}, "
              f"elementwise {split['elementwise_s']:.3f}, "
              f"other operators {split['other_operators_s']:.3f}, outside the operators (Python, dispatch, "
              f"profiler) {split['outside_operators_s']:.3f} s", flush=True)
        _print_above_floor(tag, floor["floors"]["raft_msf_final"], split["conv_in_call"])
    floor["share"] = {}
    for path in paths:
        if path in median_s:
            share = compute_floor.shares(floor["floors"][_floor_kind(path)], median_s[path])
            floor["share"][path] = {"floor": _floor_kind(path), **share}
            print(f"{tag} {path}: {median_s[path]:.3f} s = {share['share_of_peak_floor']:.0%} of the float32 peak "
                  f"floor, {share['share_of_layers_floor']:.0%} of the layers floor ({_floor_kind(path)})", flush=True)
            rates = (interleaved or {}).get("probe_flop_per_s_per_round")
            if rates:
                flops = floor["floors"][_floor_kind(path)]["flops"]["total"]
                per_round = [round(flops / rate / t, 3) for rate, t in zip(rates, interleaved["times_s"][path])]
                floor["share"][path]["share_of_round_probe_floor_per_round"] = per_round
                floor["share"][path]["share_of_round_probe_floor"] = round(statistics.median(per_round), 3)
                print(f"{tag} {path}: {statistics.median(per_round):.0%} of the floor at the probe timed in each "
                      f"round ({min(rates) / 1e9:.0f}-{max(rates) / 1e9:.0f} GFLOP/s), per round {per_round}", flush=True)
    return floor


def _case_or_error(args: Dict, queue) -> None:
    try:
        if args.get("malloc", "keep") == "keep":
            from raft_msf.ops import keep_freed_memory

            keep_freed_memory()  # as the raft-msf commands do; every path of the process alike
        target = _floor_case if args.get("floor") else _interleaved_case if args.get("interleave") else _case
        target(args, queue)
    except BaseException as exc:  # reported by the parent, which would otherwise wait forever
        queue.put({"error": f"{type(exc).__name__}: {exc}"})
        raise


def _run_case(args: Dict) -> Dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_case_or_error, args=(args, queue))
    proc.start()
    result = queue.get()
    proc.join()
    if "error" in result:
        raise RuntimeError(f"case {args['size']} {args.get('path') or ' '.join(args['paths'])} failed: {result['error']}")
    return result


def _metadata() -> Dict:
    import torch

    import raft_msf  # noqa: F401  (registers the ops)

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout.strip())
    except OSError:
        commit, dirty = "", False
    ops = sorted(name for name in torch._C._dispatch_get_all_op_names() if name.startswith("raft_msf::"))
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import common

    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": commit, "git_dirty": dirty, "torch": torch.__version__, "python": platform.python_version(),
        "cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "load_average": os.getloadavg(), "cpu_steal_share": common.steal_share_since_start(), **common.cpu_info(),
        "registered_ops": ops,
    }


def main(argv: List[str] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="128x256, 1 run, 2 iterations")
    parser.add_argument("--sizes", nargs="+", default=["256x832", "376x1248"], help="HxW, multiples of 8")
    parser.add_argument("--iters", type=int, default=10, help="recurrent updates per call")
    parser.add_argument("--runs", type=int, default=3, help="timed calls per case (after one warm-up)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="repeat the sweep; ratios are per round (paths back to back), then their median")
    parser.add_argument("--interleave", type=int, default=0, metavar="N",
                        help="all paths of a size in one process, N rounds of one call per path in turn; "
                             "a ratio per round, their median (no memory or profile figures)")
    parser.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: torch's default)")
    parser.add_argument("--cpu-time", action="store_true", help="time with process CPU time (needs --threads 1)")
    parser.add_argument("--config", default="raft_msf", help="model preset name or config file")
    parser.add_argument("--paths", nargs="+", default=["kernel", "bf16", "release"],
                        choices=["kernel", "final", *SNAPSHOT_PATHS, "release", "release_final", "reference", "compiled",
                                 *ONNX_PATHS])
    parser.add_argument("--malloc", choices=["keep", "default"], default="keep",
                        help="keep: raft_msf.ops.keep_freed_memory() in every case's process, as the raft-msf "
                             "commands run (default); default: glibc's own thresholds")
    parser.add_argument("--no-floor", action="store_true",
                        help="skip the compute floors (counted FLOPs and this host's rates, compute_floor.py)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "model_runtime.json")
    args = parser.parse_args(argv)
    import common  # noqa: F401  (its import marks the run's start for the steal share in the metadata)

    if args.quick:
        args.sizes, args.runs, args.iters = ["128x256"], 1, 2
    if args.cpu_time and args.threads != 1:
        parser.error("--cpu-time needs --threads 1 (CPU time equals wall time only for one thread)")
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    if args.interleave < 0:
        parser.error(f"--interleave must be >= 0, got {args.interleave}")
    if args.interleave and "release" not in args.paths:
        parser.error("--interleave needs the release path")
    if not args.interleave and any(path in ONNX_PATHS for path in args.paths):
        parser.error(f"the {' and '.join(ONNX_PATHS)} paths need --interleave (one process exports the model and "
                     "calls every path in turn)")
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]
    if args.interleave:
        return _main_interleaved(args, sizes)
    results = []
    per_round = {}  # (size, path) -> the ratio to release of each round
    like_for_like = {}  # size -> final vs release_final of each round
    for rnd in range(args.rounds):
        for size in sizes:
            for path in args.paths:
                case = {"size": size, "path": path, "iters": args.iters, "runs": args.runs, "threads": args.threads,
                        "config": args.config, "cpu_time": args.cpu_time, "malloc": args.malloc}
                r = {**_run_case(case), "round": rnd}
                results.append(r)
                sp = r["split_profiled"]
                split = (f"enc {sp['encoders_ms']:.0f} ms  corr {sp['correlation_ms']:.0f} ms  update {sp['update_ms']:.0f} ms"
                         if sp else f"compile {r['compile_s']:.0f} s")
                print(f"{size[0]}x{size[1]} {path:9s} median {r['median_s']:.3f} s  peak +{r['peak_rss_increase_mib']:.0f} MiB  "
                      f"{split}  ({r['threads']} threads)"
                      + (f"  check {r['check_vs_release']}" if r["check_vs_release"] else ""), flush=True)
            by_path = {r["path"]: r["median_s"] for r in results if tuple(r["size"]) == tuple(size) and r["round"] == rnd}
            for path in ("kernel", "final", "compiled") + SNAPSHOT_PATHS:
                if path in by_path and "release" in by_path:
                    ratio = by_path["release"] / by_path[path]
                    per_round.setdefault((tuple(size), path), []).append(round(ratio, 3))
                    print(f"{size[0]}x{size[1]} {path} vs release formulation: {ratio:.2f}x"
                          + (f" (round {rnd + 1} of {args.rounds})" if args.rounds > 1 else ""), flush=True)
            if "final" in by_path and "release_final" in by_path:  # like for like: upsampling only at the end
                ratio = by_path["release_final"] / by_path["final"]
                like_for_like.setdefault(tuple(size), []).append(round(ratio, 3))
                print(f"{size[0]}x{size[1]} final vs release formulation, both upsampling only at the end: {ratio:.2f}x"
                      + (f" (round {rnd + 1} of {args.rounds})" if args.rounds > 1 else ""), flush=True)
    ratios = []
    for (size, path), values in per_round.items():
        ratios.append({"size": list(size), "path": path, "speedup_vs_release": round(statistics.median(values), 3),
                       "per_round": values})
        if args.rounds > 1:
            print(f"{size[0]}x{size[1]} {path} vs release formulation: median {statistics.median(values):.2f}x "
                  f"over {len(values)} rounds {values}", flush=True)
    for size, values in like_for_like.items():
        ratios.append({"size": list(size), "path": "final", "baseline": "release_final",
                       "speedup": round(statistics.median(values), 3), "per_round": values})
    floors = []
    if not args.no_floor:
        for size in sizes:
            medians = {path: statistics.median(r["median_s"] for r in results
                                               if tuple(r["size"]) == tuple(size) and r["path"] == path)
                       for path in args.paths}
            floors.append(_floor_report(size, list(args.paths), medians, args))
    report = {"benchmark": "model_runtime", "config": args.config, "quick": args.quick, "malloc": args.malloc,
              "metadata": _metadata(),
              "results": results, "ratios": ratios, "floors": floors}
    _write_report(args.out, report)
    return 0


def _main_interleaved(args, sizes) -> int:
    results, ratios = [], []
    for size in sizes:
        case = {"size": size, "paths": list(args.paths), "iters": args.iters, "threads": args.threads,
                "config": args.config, "cpu_time": args.cpu_time, "interleave": args.interleave,
                "malloc": args.malloc}
        r = _run_case(case)
        results.append(r)
        for path, speedup in r["speedup_vs_release"].items():
            ratios.append({"size": list(size), "path": path, "speedup_vs_release": speedup,
                           "per_round": r["ratio_per_round"][path]})
            print(f"{size[0]}x{size[1]} {path} vs release formulation: median {speedup:.2f}x over "
                  f"{args.interleave} interleaved rounds {r['ratio_per_round'][path]}  "
                  f"(median {r['median_s'][path]:.3f} s vs {r['median_s']['release']:.3f} s, {r['threads']} threads; "
                  f"check {r['check_vs_release'][path]})"
                  + (f"; compilation and first call {r['compile_and_first_call_s']} s" if path == "compiled" else ""),
                  flush=True)
        like = r["final_vs_release_final"]
        if like:
            ratios.append({"size": list(size), "path": "final", "baseline": "release_final",
                           "speedup": like["speedup"], "per_round": like["ratio_per_round"]})
            print(f"{size[0]}x{size[1]} final vs release formulation, both upsampling only at the end: "
                  f"median {like['speedup']:.2f}x over {args.interleave} interleaved rounds {like['ratio_per_round']}  "
                  f"(median {r['median_s']['final']:.3f} s vs {r['median_s']['release_final']:.3f} s)", flush=True)
        for path, entry in (r["vs_final"] or {}).items():
            ratios.append({"size": list(size), "path": path, "baseline": ONNX_BASELINE,
                           "speedup": entry["speedup"], "per_round": entry["ratio_per_round"]})
            print(f"{size[0]}x{size[1]} {path} vs eager {ONNX_BASELINE} (both the final iteration only): "
                  f"median {entry['speedup']:.2f}x over {args.interleave} interleaved rounds {entry['ratio_per_round']}  "
                  f"(median {r['median_s'][path]:.3f} s vs {r['median_s'][ONNX_BASELINE]:.3f} s; "
                  f"export {r['onnx']['export_s']} s, {r['onnx']['versions'][path]})", flush=True)
        for snap, entry in (r["snapshot_vs_plain"] or {}).items():
            print(f"{size[0]}x{size[1]} {entry['vs']} -> {snap}: median {entry['speedup']:.2f}x over "
                  f"{args.interleave} interleaved rounds {entry['ratio_per_round']}", flush=True)
        for path, entry in (r["snapshot_final_vs_onnx"] or {}).items():
            ratios.append({"size": list(size), "path": "snapshot_final", "baseline": path,
                           "speedup": entry["speedup"], "per_round": entry["ratio_per_round"]})
            print(f"{size[0]}x{size[1]} snapshot_final (what predict runs) vs {path}: median {entry['speedup']:.2f}x "
                  f"over {args.interleave} interleaved rounds {entry['ratio_per_round']}  (median "
                  f"{r['median_s']['snapshot_final']:.3f} s vs {r['median_s'][path]:.3f} s)", flush=True)
    floors = [] if args.no_floor else [_floor_report(r["size"], list(args.paths), r["median_s"], args, r)
                                       for r in results]
    targets = _targets(results, floors)
    report = {"benchmark": "model_runtime", "mode": "interleaved", "config": args.config, "quick": args.quick,
              "malloc": args.malloc,
              "metadata": _metadata(), "results": results, "ratios": ratios, "floors": floors, "targets": targets}
    _write_report(args.out, report)
    return 0


def _targets(results: List[Dict], floors: List[Dict]) -> List[Dict]:
    """Issue 29's targets for snapshot_final where the run measured them, printed; the JSON entries."""
    targets = []
    for r in results:
        if tuple(r["size"]) not in TARGET_SIZES:
            continue
        tag = f"{r['size'][0]}x{r['size'][1]}"
        vs = (r.get("snapshot_final_vs_onnx") or {}).get("openvino")
        if vs:
            need = r["median_s"]["openvino"] / TARGET_VS_OPENVINO
            targets.append({"size": r["size"], "target": "vs_openvino", "line": TARGET_VS_OPENVINO,
                            "value": vs["speedup"], "met": vs["speedup"] >= TARGET_VS_OPENVINO,
                            "line_s": need, "median_s": r["median_s"]["snapshot_final"]})
        floor = next((f for f in floors if list(f["size"]) == list(r["size"])), None)
        share = ((floor or {}).get("share") or {}).get("snapshot_final", {}).get("share_of_round_probe_floor")
        if share is not None:
            need = r["median_s"]["snapshot_final"] * share / TARGET_SHARE_OF_PEAK_FLOOR
            targets.append({"size": r["size"], "target": "share_of_peak_floor", "line": TARGET_SHARE_OF_PEAK_FLOOR,
                            "value": share, "met": share >= TARGET_SHARE_OF_PEAK_FLOOR,
                            "line_s": need, "median_s": r["median_s"]["snapshot_final"]})
        for t in targets:
            if t["size"] != r["size"]:
                continue
            what = (f">= {t['line']:.2f}x OpenVINO: {t['value']:.2f}x" if t["target"] == "vs_openvino" else
                    f">= {t['line']:.0%} of the peak floor (per-round probe): {t['value']:.1%}")
            gap = (t["median_s"] - t["line_s"]) * 1e3
            print(f"{tag} target snapshot_final {what}, {'met' if t['met'] else 'NOT met'} (its median "
                  f"{t['median_s']:.3f} s is {abs(gap):.0f} ms {'over' if gap > 0 else 'under'} the target's "
                  f"line {t['line_s']:.3f} s)", flush=True)
    return targets


def _write_report(out: Path, report: Dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
