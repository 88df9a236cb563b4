"""Inference time and peak memory of RAFTMSF per image pair: C++ kernel path vs pure-torch reference path.

Method:
  * Each (size, path) case runs in its own spawned process, so the peak resident set size
    (getrusage ru_maxrss) measured there belongs to that case alone; ``peak_rss_increase_mib``
    is the peak minus the RSS just before the first forward (model and inputs already built),
    i.e. the working memory of one inference call.
  * The model (default: the release-size config, seed 0) runs in eval mode under
    torch.inference_mode with batch 1 and ``--iters`` updates (10 = the paper's setting).
    One warm-up call, then ``--runs`` timed calls (time.perf_counter around the whole call):
    the median is reported with min/max.
  * The split comes from one extra call under torch.profiler: the model wraps its stages in
    record_function labels (raft_msf.encoders, raft_msf.corr_pyramid, raft_msf.corr_lookup,
    raft_msf.geometry, raft_msf.update, raft_msf.upsample); each label's total CPU time
    (children included) is reported in ms and as a share of the profiled call, plus
    ``correlation_ms`` = pyramid + lookups. Profiling adds some overhead, so use the shares,
    and the un-profiled median for the total.
  * The "kernel" path is the default dispatch (C++ kernels for CPU tensors, where they are
    registered); "reference" forces raft_msf.ops.reference_mode(). ``registered_ops`` lists the
    torch.ops.raft_msf operators found, so a run before the kernels land says so.

Usage:
  python benchmarks/model_runtime.py            # 256x832 and 376x1248, 3 runs each
  python benchmarks/model_runtime.py --quick    # 64x192, 1 run, 2 iterations (smoke)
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
from typing import Dict, List

LABELS = ("raft_msf.encoders", "raft_msf.corr_pyramid", "raft_msf.corr_lookup", "raft_msf.geometry",
          "raft_msf.update", "raft_msf.upsample")
ROOT = Path(__file__).resolve().parent.parent


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _case(args: Dict, queue) -> None:
    import torch

    import raft_msf
    from raft_msf.model import RAFTMSF, load_config

    if args["threads"]:
        torch.set_num_threads(args["threads"])
    torch.manual_seed(0)
    model = RAFTMSF.from_config(load_config(args["config"])).eval()
    h, w = args["size"]
    g = torch.Generator().manual_seed(0)
    img1 = torch.rand(1, 3, h, w, generator=g)
    img2 = torch.rand(1, 3, h, w, generator=g)
    f = 721.5 * w / 1242.0
    K = torch.tensor([[[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]])
    mode = raft_msf.ops.reference_mode(args["path"] == "reference")

    def call():
        with torch.inference_mode():
            return model(img1, img2, K, iters=args["iters"])

    with mode:
        rss_before = _rss_mib()
        call()  # warm-up
        times = []
        for _ in range(args["runs"]):
            t0 = time.perf_counter()
            call()
            times.append(time.perf_counter() - t0)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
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
        "profiled_call_s": round(profiled, 4),
        "split_profiled": split_ms,
        "split_share": {k: round(v / (profiled * 1000.0), 3) for k, v in split_ms.items()},
        "threads": torch.get_num_threads(),
    })


def _run_case(args: Dict) -> Dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_case, args=(args, queue))
    proc.start()
    result = queue.get()
    proc.join()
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
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": commit, "git_dirty": dirty, "torch": torch.__version__, "python": platform.python_version(),
        "cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "registered_ops": ops,
    }


def main(argv: List[str] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="64x192, 1 run, 2 iterations")
    parser.add_argument("--sizes", nargs="+", default=["256x832", "376x1248"], help="HxW, multiples of 8")
    parser.add_argument("--iters", type=int, default=10, help="recurrent updates per call")
    parser.add_argument("--runs", type=int, default=3, help="timed calls per case (after one warm-up)")
    parser.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: torch's default)")
    parser.add_argument("--config", default="raft_msf", help="model preset name or config file")
    parser.add_argument("--paths", nargs="+", default=["kernel", "reference"], choices=["kernel", "reference"])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "model_runtime.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.runs, args.iters = ["64x192"], 1, 2
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]
    results = []
    for size in sizes:
        for path in args.paths:
            case = {"size": size, "path": path, "iters": args.iters, "runs": args.runs, "threads": args.threads,
                    "config": args.config}
            r = _run_case(case)
            results.append(r)
            print(f"{size[0]}x{size[1]} {path:9s} median {r['median_s']:.3f} s  peak +{r['peak_rss_increase_mib']:.0f} MiB  "
                  f"enc {r['split_profiled']['encoders_ms']:.0f} ms  corr {r['split_profiled']['correlation_ms']:.0f} ms  "
                  f"update {r['split_profiled']['update_ms']:.0f} ms  ({r['threads']} threads)", flush=True)
    report = {"benchmark": "model_runtime", "config": args.config, "quick": args.quick, "metadata": _metadata(),
              "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
