"""Time of one RAFT-MSF training step: kernel path vs the release's formulation, side by side.

Method:
  * One step = what :class:`raft_msf.train.Trainer` does per micro-batch with grad_accum 1:
    ``run_selfsup_passes`` (L1->L2 and L2->L1 with autograd via ``forward_bidirectional``, the
    flipped right pair under no_grad: 4 passes), ``SelfSupSceneFlowLoss``, backward, gradient
    clipping (1.0) and an Adam step. Batch ``--batch`` (default 1), random images in [0, 1]
    with KITTI-like intrinsics scaled to the crop, model in train mode, seed 0, float32.
  * Sizes: 256x832 (the paper's training crop) and 128x416 (a small crop); ``--quick``: 64x192
    and 128x416 with the small model and 2 iterations.
  * For each size the two paths alternate (kernel, release, kernel, ...) after one warm-up
    step each, so drift in machine load hits both; the median of ``--repeats`` timed steps
    (time.perf_counter, or time.process_time with ``--cpu-time --threads 1`` on a shared
    machine) is reported with min/max, and ratio = release / kernel median. The release path
    is benchmarks/release.py (RAFT's grid_sample CorrBlock, pure-torch warps, RAFT's GRU,
    float32); before timing, the two paths' losses on the same step are compared.
  * The optimizer state is shared across the two paths (timing only; the values do not matter).
  * Memory: ``raft_msf.ops.keep_freed_memory()`` first (``--malloc keep``, the default, as
    ``raft-msf train`` runs), so both paths reuse freed blocks; ``--malloc default`` keeps glibc's
    thresholds.
  * Threads: 2 by default (the issue's target is stated at 2 threads); ``--threads 0`` keeps
    torch's default. The JSON records torch.get_num_threads(), the load average before and after
    and the wall time, so a run on a busy machine can be recognised.
  * Default run time on 2 cores: 1 warm-up + 3 timed steps per path and size, i.e. 8 release-size
    steps at 256x832 (several seconds each) and 8 at 128x416: about 2-4 minutes. ``--quick``:
    seconds.

Usage:
  python benchmarks/train_step.py                 # release-size model, 10 iterations, 3 repeats
  python benchmarks/train_step.py --quick         # small model, smoke sizes, 2 repeats
  python benchmarks/train_step.py --threads 1     # any thread count (0: torch's default)
Writes benchmarks/results/train_step.json (or --out) atomically.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
#: Relative agreement of the two paths' losses on the same step (float32 reassociation).
LOSS_CHECK_RTOL = 1e-3


def _K(batch: int, h: int, w: int):
    import torch

    sx, sy = w / 1242.0, h / 375.0
    K = torch.tensor([[721.5377 * sx, 0.0, 609.5593 * sx], [0.0, 721.5377 * sy, 172.854 * sy], [0.0, 0.0, 1.0]])
    return K.expand(batch, 3, 3).contiguous()


def _step(model, loss_fn, opt, images, K):
    import torch

    from raft_msf.losses import run_selfsup_passes

    opt.zero_grad(set_to_none=True)
    passes = run_selfsup_passes(model, images, K, K)
    out = loss_fn(images, K, *passes)
    out.total.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return float(out.total.detach())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small model, 2 iterations, 64x192 and 128x416")
    parser.add_argument("--model", default=None, help="model YAML (default: model_raft_msf.yaml; --quick: model_small.yaml)")
    parser.add_argument("--iters", type=int, default=None, help="GRU iterations (default 10; --quick 2)")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=None, help="timed steps per path and size (default 3; --quick 2)")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2; 0: torch's default)")
    parser.add_argument("--sizes", nargs="+", default=None, help="HxW crops (default 256x832 128x416)")
    parser.add_argument("--cpu-time", action="store_true", help="time with process CPU time (needs --threads 1)")
    parser.add_argument("--malloc", choices=["keep", "default"], default="keep",
                        help="keep: raft_msf.ops.keep_freed_memory() first, as `raft-msf train` runs (default); "
                             "default: glibc's own thresholds")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "train_step.json")
    args = parser.parse_args(argv)

    import torch

    import contextlib

    import common
    import raft_msf
    from raft_msf.losses import SelfSupSceneFlowLoss, StereoImages
    from raft_msf.model import RAFTMSF, RAFTMSFConfig
    from raft_msf.train.config import CONFIG_DIR
    from release import release_formulation

    if args.cpu_time and args.threads != 1:
        parser.error("--cpu-time needs --threads 1 (CPU time equals wall time only for one thread)")
    clock = time.process_time if args.cpu_time else time.perf_counter

    def path_mode(name):
        return release_formulation() if name == "release" else contextlib.nullcontext()

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.malloc == "keep":
        raft_msf.ops.keep_freed_memory()  # both paths of this process alike
    started = time.perf_counter()
    load_before = os.getloadavg()
    model_yaml = args.model or ("model_small.yaml" if args.quick else "model_raft_msf.yaml")
    path = Path(model_yaml) if Path(model_yaml).is_file() else CONFIG_DIR / model_yaml
    iters = args.iters or (2 if args.quick else 10)
    repeats = args.repeats or (2 if args.quick else 3)
    sizes = [(128, 256), (128, 416)] if args.quick else [(256, 832), (128, 416)]  # every level >= 2 px (grid_sample)
    if args.sizes:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]
    cfg = RAFTMSFConfig.from_yaml(path)
    cfg = RAFTMSFConfig.from_dict({**cfg.to_dict(), "iters": iters, "mixed_precision": False})

    torch.manual_seed(0)
    model = RAFTMSF.from_config(cfg).train()
    loss_fn = SelfSupSceneFlowLoss()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    registered = sorted(n.split("::", 1)[1] for n in torch._C._dispatch_get_all_op_names()
                        if n.startswith("raft_msf::") and not n.split("::", 1)[1].startswith("_"))
    cases = []
    for h, w in sizes:
        g = torch.Generator().manual_seed(1)
        imgs = [torch.rand(args.batch, 3, h, w, generator=g) for _ in range(4)]
        images = StereoImages(*imgs)
        K = _K(args.batch, h, w)
        times = {"kernel": [], "release": []}
        state = {k: v.clone() for k, v in model.state_dict().items()}
        losses = {}
        for path_name in ("kernel", "release"):  # check (same weights), then this is the warm-up
            model.load_state_dict(state)
            with path_mode(path_name):
                losses[path_name] = _step(model, loss_fn, opt, images, K)
        if not abs(losses["kernel"] - losses["release"]) <= LOSS_CHECK_RTOL * abs(losses["release"]):
            raise AssertionError(f"kernel and release losses disagree: {losses}")
        for _ in range(repeats):
            for path_name in ("kernel", "release"):
                with path_mode(path_name):
                    t0 = clock()
                    _step(model, loss_fn, opt, images, K)
                    times[path_name].append(clock() - t0)
        summary = {
            p: {"median_s": statistics.median(v), "min_s": min(v), "max_s": max(v), "runs": len(v)} for p, v in times.items()
        }
        ratio = summary["release"]["median_s"] / summary["kernel"]["median_s"]
        cases.append({"height": h, "width": w, **summary, "losses_first_step": losses, "ratio_release_over_kernel": ratio})
        print(f"{h}x{w}: kernel {summary['kernel']['median_s']:.3f} s, release {summary['release']['median_s']:.3f} s, "
              f"ratio {ratio:.2f}x  (threads {torch.get_num_threads()}, iters {iters}, batch {args.batch})", flush=True)

    report = {
        "benchmark": "train_step",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "torch": torch.__version__,
        "raft_msf": raft_msf.__version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "num_threads": torch.get_num_threads(),
        "clock": "process_cpu" if args.cpu_time else "wall",
        **common.cpu_info(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "cpu_steal_share": common.steal_share_since_start(),
        "wall_s": time.perf_counter() - started,
        "quick": bool(args.quick),
        "model_config": str(path.name),
        "parameters": sum(p.numel() for p in model.parameters()),
        "iters": iters,
        "batch": args.batch,
        "repeats": repeats,
        "malloc": args.malloc,
        "registered_ops": registered,
        "step": "run_selfsup_passes (4 passes) + SelfSupSceneFlowLoss + backward + clip 1.0 + Adam",
        "cases": cases,
    }
    from raft_msf.io_utils import atomic_write_text

    atomic_write_text(args.out, json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
