"""Benchmark of the warping ops: C++ CPU kernels against the pure-torch reference, side by side.

Cases (pinned seeds; every case's outputs, and gradients for fwd+bwd cases, are checked against
the reference before anything is timed):

* inputs: smooth random depth / scene flow / flow fields (as a model predicts them), float32;
* project_scene_flow fwd;
* warp_by_scene_flow fwd and fwd+bwd (gradients to image, disp and sf), C = 3 (an image) and C = 6;
* bilinear_sample at the projected points, as the loss calls it: fwd; fwd+bwd C = 3 with the
  coords gradient only (the stereo term: an input image); fwd+bwd C = 9 with both gradients (the
  scene-flow term: image, 3-D points and scene flow sampled in one call), at the projected points
  and at points spread uniformly over the map (the image-gradient scatter's worst case: every
  chunk of source rows reaches every row of the map);
* forward_splat fwd (ones, the occlusion-mask use);

at B = 2 x 32 x 104 (1/8, the lookup grid), B = 2 x 256 x 832 (the resolution of the loss) and
B = 1 x 256 x 832 (the batch of train_step.py, where the image-gradient scatter of one image is
split into chunks), each with 1 thread and with torch.get_num_threads() threads. Timing:
torch.utils.benchmark Timer.blocked_autorange, median and IQR in milliseconds. Results (with metadata: git commit,
torch version, CPU model, ISA flags and kernel copy, thread counts) go to
benchmarks/results/warp_ops.json, written atomically.

    python benchmarks/warp_ops.py            # full run (~2-3 min on 2 cores)
    python benchmarks/warp_ops.py --quick    # smoke run: small size, short timing
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Tuple

import torch
import torch.utils.benchmark as benchmark

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import raft_msf  # noqa: E402,F401  (loads the kernels)
from raft_msf.ops import bilinear_sample, forward_splat, project_scene_flow, reference, warp_by_scene_flow  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "warp_ops.json"


def smooth(b: int, c: int, h: int, w: int, g: torch.Generator) -> torch.Tensor:
    """A smooth random field in [0, 1]: uniform noise on a coarse (h/16, w/16) grid, upsampled."""
    coarse = torch.rand(b, c, max(2, h // 16), max(2, w // 16), generator=g)
    return torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=True)


def make_inputs(b: int, c: int, h: int, w: int, seed: int = 0) -> Dict[str, torch.Tensor]:
    """A plausible scene: smooth depth 2-25 m, smooth scene flow within +-0.3 m, K scaled to the grid.

    Fields are smooth as the model's outputs are, so the sampled points move coherently (a
    per-pixel random scene flow would scatter them by ~100 px and time cache misses instead).
    """
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[0.87 * w, 0.0, (w - 1) / 2], [0.0, 0.87 * w, (h - 1) / 2], [0.0, 0.0, 1.0]]).expand(b, 3, 3)
    return {
        "image": torch.rand(b, c, h, w, generator=g),
        "disp": 0.02 + 0.23 * smooth(b, 1, h, w, g),
        "sf": 0.6 * smooth(b, 3, h, w, g) - 0.3,
        "K": K.contiguous(),
        "flow": 6.0 * smooth(b, 2, h, w, g) - 3.0 + 0.5 * torch.randn(b, 2, h, w, generator=g),
    }


def spread_points(b: int, h: int, w: int, seed: int) -> torch.Tensor:
    """(b, 2, h, w) sampling points uniform over [0, w - 1] x [0, h - 1], independent per pixel."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 2, h, w, generator=g) * torch.tensor([w - 1.0, h - 1.0]).view(1, 2, 1, 1)


def cases(b: int, h: int, w: int) -> List[Tuple[str, Dict, Callable, Callable, object]]:
    """(name, inputs, kernel fn, reference fn, backward) for one size.

    backward: False (forward only), True (gradients to image, disp and sf) or a tuple of the input
    keys to differentiate.
    """
    out = []
    x3 = make_inputs(b, 3, h, w)
    out.append(("project_scene_flow fwd", x3, lambda x: project_scene_flow(x["disp"], x["sf"], x["K"]),
                lambda x: reference.project_scene_flow(x["disp"], x["sf"], x["K"]), False))
    for c in (3, 6):
        x = make_inputs(b, c, h, w, seed=c)
        kern = lambda x: warp_by_scene_flow(x["image"], x["disp"], x["sf"], x["K"])  # noqa: E731
        ref = lambda x: reference.warp_by_scene_flow(x["image"], x["disp"], x["sf"], x["K"])  # noqa: E731
        out.append((f"warp_by_scene_flow fwd C={c}", x, kern, ref, False))
        out.append((f"warp_by_scene_flow fwd+bwd C={c}", x, kern, ref, True))
    for c, grad_keys, spread in ((3, ("coords",), False), (9, ("image", "coords"), False), (9, ("image", "coords"), True)):
        x = make_inputs(b, c, h, w, seed=10 + c + spread)
        with torch.no_grad():
            x["coords"] = spread_points(b, h, w, seed=c) if spread else project_scene_flow(x["disp"], x["sf"], x["K"])[0]
        kern = lambda x: bilinear_sample(x["image"], x["coords"])  # noqa: E731
        ref = lambda x: reference.bilinear_sample(x["image"], x["coords"])  # noqa: E731
        if c == 3:
            out.append(("bilinear_sample fwd C=3", x, kern, ref, False))
        where = ", spread points" if spread else ""
        out.append((f"bilinear_sample fwd+bwd C={c} ({'+'.join(grad_keys)}){where}", x, kern, ref, grad_keys))
    out.append(("forward_splat fwd (ones)", x3, lambda x: forward_splat(x["flow"]),
                lambda x: reference.forward_splat(x["flow"]), False))
    return out


def runner(fn: Callable, inputs: Dict, backward) -> Callable[[], object]:
    """A no-argument callable running fn forward (no autograd) or forward + backward."""
    if not backward:
        def run():
            with torch.no_grad():
                return fn(inputs)
        return run
    keys = ("image", "disp", "sf") if backward is True else tuple(backward)
    leaves = {k: (v.clone().requires_grad_(True) if k in keys else v) for k, v in inputs.items()}
    params = [leaves[k] for k in keys]
    grad_out = torch.randn(inputs["image"].shape, generator=torch.Generator().manual_seed(1))

    def run():
        out = fn(leaves)[0]
        return (out, *torch.autograd.grad(out, params, grad_out))
    return run


def check_agreement(name: str, kernel_run: Callable, reference_run: Callable) -> Dict[str, float]:
    """Compare kernel and reference outputs before timing; raises when they disagree.

    float32: the kernel's coordinates (Z p~ + K s) and the reference's (K^-1 round trip) differ by
    ~1e-4 px at 832 px. That moves a warped value by ~1e-4 times the image gradient, and flips
    which side of an integer line (or of the map border) a point lies on for ~1e-4 of the points
    near one, where bilinear sampling is not differentiable (the disp / sf gradients jump) and the
    mask changes. So: every value within rtol = atol = 1e-3 (atol relative to the output's scale)
    except at most 1e-4 of the elements of each output.
    """
    got, expected = kernel_run(), reference_run()
    got = got if isinstance(got, (tuple, list)) else (got,)
    expected = expected if isinstance(expected, (tuple, list)) else (expected,)
    worst_fraction = 0.0
    for a, r in zip(got, expected):
        a, r = a.detach(), r.detach()
        assert a.shape == r.shape and a.dtype == r.dtype, f"{name}: {a.shape} {a.dtype} vs {r.shape} {r.dtype}"
        if a.numel() == 0:
            continue
        scale = max(1.0, float(r.abs().max()))
        bad = ~torch.isclose(a, r, rtol=1e-3, atol=1e-3 * scale)
        fraction = float(bad.sum()) / a.numel()
        assert fraction <= 1e-4, f"{name}: {int(bad.sum())} of {a.numel()} values differ from the reference"
        worst_fraction = max(worst_fraction, fraction)
    return {"max_fraction_out_of_tolerance": worst_fraction}


def measure(run: Callable, threads: int, min_run_time: float) -> Dict[str, float]:
    timer = benchmark.Timer(stmt="run()", globals={"run": run}, num_threads=threads)
    m = timer.blocked_autorange(min_run_time=min_run_time)
    # min is reported too: on a shared machine it is the estimate least disturbed by other load
    return {"median_ms": m.median * 1e3, "iqr_ms": m.iqr * 1e3, "min_ms": min(m.times) * 1e3, "runs": len(m.times)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: the small size only, short timing")
    parser.add_argument("--min-run-time", type=float, default=None, help="seconds per measurement (default 0.5, quick 0.05)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default {RESULTS})")
    args = parser.parse_args(argv)

    max_threads = torch.get_num_threads()
    thread_counts = sorted({1, max_threads})
    min_run_time = args.min_run_time if args.min_run_time is not None else (0.05 if args.quick else 0.5)
    sizes = [(2, 32, 104)] if args.quick else [(2, 32, 104), (2, 256, 832), (1, 256, 832)]
    torch.manual_seed(0)

    rows = []
    print(f"torch {torch.__version__}, torch.get_num_threads() = {max_threads}, threads swept: {thread_counts}")
    header = f"{'case':58s} {'size':>14s} {'thr':>3s} {'kernel ms':>10s} {'ref ms':>10s} {'speedup':>8s}"
    print(header)
    print("-" * len(header))
    for b, h, w in sizes:
        for name, inputs, kern, ref, backward in cases(b, h, w):
            kernel_run, reference_run = runner(kern, inputs, backward), runner(ref, inputs, backward)
            agreement = check_agreement(name, kernel_run, reference_run)
            for threads in thread_counts:
                k = measure(kernel_run, threads, min_run_time)
                r = measure(reference_run, threads, min_run_time)
                row = {"case": name, "batch": b, "height": h, "width": w, "threads": threads,
                       "kernel": k, "reference": r, "speedup": r["median_ms"] / k["median_ms"],
                       "agreement": agreement}
                rows.append(row)
                print(f"{name:58s} {f'{b}x{h}x{w}':>14s} {threads:3d} {k['median_ms']:10.3f} {r['median_ms']:10.3f} "
                      f"{row['speedup']:7.1f}x", flush=True)
    torch.set_num_threads(max_threads)

    payload = {
        "benchmark": "warp_ops",
        "method": "torch.utils.benchmark.Timer.blocked_autorange, median and IQR (ms); outputs checked "
                  "against raft_msf.ops.reference first; float32",
        "quick": args.quick,
        "min_run_time_s": min_run_time,
        "metadata": {
            **common.metadata(),
            "torch_num_threads": max_threads,
            "thread_counts": thread_counts,
            "parallel_info": torch.__config__.parallel_info().splitlines()[:6],
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        },
        "results": rows,
    }
    common.write_json_atomic(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
