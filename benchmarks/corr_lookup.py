"""Benchmark of the correlation ops against RAFT's formulation (matmul + avg_pool2d + grid_sample).

Usage: python benchmarks/corr_lookup.py [--quick] [--out PATH] [--configs kitti,train,...]
Method and results: benchmarks/README.md. Every case is checked against RAFT before timing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bandwidth  # noqa: E402
import common  # noqa: E402

import raft_msf  # noqa: E402,F401
from raft_msf.ops._isa import CAPABILITIES  # noqa: E402
from raft_msf.ops import (  # noqa: E402
    CorrBlock,
    corr_lookup,
    corr_lookup_alt,
    corr_pyramid,
    cpu_capability_scope,
    supported_cpu_capabilities,
)

CONFIGS = {
    # name: (B, C, H, W at 1/8 resolution, all-pairs feasible, training-step figure)
    "quick": (1, 32, 16, 24, True, True),  # levels >= 2 (RAFT gives NaN on size-1 levels)
    "kitti": (1, 256, 47, 156, True, True),
    "train": (2, 256, 32, 104, True, True),
    "sintel": (1, 256, 55, 128, True, False),
    "1080p": (1, 256, 136, 240, False, False),  # volume 3.97 GiB: on-the-fly only
}
LEVELS, RADIUS, ITERS = 4, 4, 10
#: Stream-bandwidth buffer of --quick: 2x the 32 MiB L3 of this project's host, still DRAM-bound, quick.
QUICK_STREAM_MIB = 64
#: Total per-pixel drift (std, level-0 pixels) of the lookup centres over a training step's ITERS lookups.
DRIFT_PX = 3.0


# ---- RAFT core/corr.py, written out -------------------------------------------------------
def raft_pyramid(fmap1, fmap2, num_levels=LEVELS):
    b, c, h, w = fmap1.shape
    corr = torch.matmul(fmap1.view(b, c, h * w).transpose(1, 2), fmap2.view(b, c, h * w))
    corr = corr.view(b, h, w, 1, h, w) / torch.sqrt(torch.tensor(c).float())
    corr = corr.reshape(b * h * w, 1, h, w)
    pyramid = [corr]
    for _ in range(num_levels - 1):
        corr = F.avg_pool2d(corr, 2, stride=2)
        pyramid.append(corr)
    return pyramid


def raft_lookup(pyramid, coords, r=RADIUS):
    coords = coords.permute(0, 2, 3, 1)
    b, h1, w1, _ = coords.shape
    out = []
    for i, corr in enumerate(pyramid):
        d = torch.linspace(-r, r, 2 * r + 1)
        delta = torch.stack(torch.meshgrid(d, d, indexing="ij"), dim=-1)
        grid = coords.reshape(b * h1 * w1, 1, 1, 2) / 2**i + delta.view(1, 2 * r + 1, 2 * r + 1, 2)
        H, W = corr.shape[-2:]
        xg, yg = grid.split([1, 1], dim=-1)
        grid = torch.cat([2 * xg / (W - 1) - 1, 2 * yg / (H - 1) - 1], dim=-1)
        out.append(F.grid_sample(corr, grid, align_corners=True).view(b, h1, w1, -1))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous().float()


def make_inputs(b, c, h, w, requires_grad=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    f1 = torch.randn(b, c, h, w, generator=g).requires_grad_(requires_grad)
    f2 = torch.randn(b, c, h, w, generator=g).requires_grad_(requires_grad)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    coords = torch.stack([xs, ys])[None].repeat(b, 1, 1, 1) + 3 * torch.randn(b, 2, h, w, generator=g)
    return f1, f2, coords


def moving_coords(coords, seed=1):
    """ITERS lookup centres that drift like a GRU's estimates: each pixel moves linearly from
    coords by a N(0, DRIFT_PX^2) offset over the iterations (a row's windows spread apart)."""
    g = torch.Generator().manual_seed(seed)
    drift = DRIFT_PX * torch.randn(coords.shape, generator=g)
    return [coords + drift * (k / (ITERS - 1)) for k in range(ITERS)]


def _check(a, b, what):
    torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3, msg=f"{what}: outputs disagree")


def training_step(kind, f1, f2, coords_seq):
    """Build + ITERS lookups at moving centres + backward to the features (one RAFT training step)."""
    f1.grad = f2.grad = None
    if kind == "raft":
        pyr = raft_pyramid(f1, f2)
        outs = [raft_lookup(pyr, c) for c in coords_seq]
    elif kind == "alt":
        outs = [corr_lookup_alt(f1, f2, c, LEVELS, RADIUS) for c in coords_seq]
    else:
        mode = {"dense": False, "fused": True, "per_lookup": "per_lookup"}[kind]
        block = CorrBlock(f1, f2, LEVELS, RADIUS, fused_backward=mode)
        outs = [block(c) for c in coords_seq]
    torch.stack([o.mean() for o in outs]).sum().backward()
    return f1.grad, f2.grad


def bench_config(name, min_time, stream):
    b, c, h, w, allpairs, step = CONFIGS[name]
    res = {"config": {"B": b, "C": c, "H": h, "W": w, "L": LEVELS, "r": RADIUS}}
    f1, f2, coords = make_inputs(b, c, h, w)
    with torch.no_grad():
        if allpairs:
            rp = raft_pyramid(f1, f2)
            op = corr_pyramid(f1, f2, LEVELS)
            for x, y in zip(rp, op):
                _check(x[:, 0], y, "pyramid")
            res["pyramid_raft"] = common.measure(lambda: raft_pyramid(f1, f2), min_time)
            res["pyramid_ours"] = common.measure(lambda: corr_pyramid(f1, f2, LEVELS), min_time)
            del rp
            rp4 = [p.unsqueeze(1) for p in op]
            _check(raft_lookup(rp4, coords), corr_lookup(op, coords, RADIUS), "lookup")
            res["lookup_fwd_raft"] = common.measure(lambda: raft_lookup(rp4, coords), min_time)
            res["lookup_fwd_ours"] = common.measure(lambda: corr_lookup(op, coords, RADIUS), min_time)
            for isa in supported_cpu_capabilities():  # every kernel copy, checked first
                with cpu_capability_scope(isa):
                    _check(raft_lookup(rp4, coords), corr_lookup(op, coords, RADIUS), f"lookup ({isa})")
                    res[f"lookup_fwd_ours_{isa}"] = common.measure(lambda: corr_lookup(op, coords, RADIUS), min_time)
            _check(corr_lookup_alt(f1, f2, coords, LEVELS, RADIUS), corr_lookup(op, coords, RADIUS), "alt")
            moved = bandwidth.lookup_bytes_2d([tuple(t.shape[1:]) for t in op], coords, RADIUS)
            timed = [k for k in res if k.startswith("lookup_fwd_")]
            res["floor"] = bandwidth.floor_figures(moved, stream, {k: res[k]["median_s"] for k in timed})
        res["alt_fwd_ours"] = common.measure(lambda: corr_lookup_alt(f1, f2, coords, LEVELS, RADIUS), min_time)
    if allpairs:
        levels_g = [p.detach().requires_grad_() for p in op]
        levels_g4 = [p.detach().unsqueeze(1).requires_grad_() for p in op]
        grad = torch.randn(b, LEVELS * (2 * RADIUS + 1) ** 2, h, w)
        res["lookup_fwdbwd_raft"] = common.measure(
            lambda: torch.autograd.grad(raft_lookup(levels_g4, coords), levels_g4, grad), min_time)
        res["lookup_fwdbwd_ours"] = common.measure(
            lambda: torch.autograd.grad(corr_lookup(levels_g, coords, RADIUS), levels_g, grad), min_time)
        for isa in supported_cpu_capabilities():
            with cpu_capability_scope(isa):
                res[f"lookup_fwdbwd_ours_{isa}"] = common.measure(
                    lambda: torch.autograd.grad(corr_lookup(levels_g, coords, RADIUS), levels_g, grad), min_time)
        # 1 vs 2 threads (lookup forward and forward+backward)
        threads = torch.get_num_threads()
        if threads >= 2:
            torch.set_num_threads(1)
            with torch.no_grad():
                res["lookup_fwd_ours_1thread"] = common.measure(lambda: corr_lookup(op, coords, RADIUS), min_time)
            res["lookup_fwdbwd_ours_1thread"] = common.measure(
                lambda: torch.autograd.grad(corr_lookup(levels_g, coords, RADIUS), levels_g, grad), min_time)
            torch.set_num_threads(threads)
        del levels_g, levels_g4, op, rp4
    g1, g2, _ = make_inputs(b, c, h, w, requires_grad=True)
    grad = torch.randn(b, LEVELS * (2 * RADIUS + 1) ** 2, h, w)
    res["alt_fwdbwd_ours"] = common.measure(
        lambda: torch.autograd.grad(corr_lookup_alt(g1, g2, coords, LEVELS, RADIUS), (g1, g2), grad), min_time)
    if step:
        seq = moving_coords(coords)
        ref = [t.clone() for t in training_step("raft", g1, g2, seq)]
        for kind in ("dense", "fused", "per_lookup", "alt"):
            for x, y in zip(training_step(kind, g1, g2, seq), ref):
                _check(x, y, f"training step {kind}")
        for kind in ("raft", "dense", "fused", "per_lookup", "alt"):
            res[f"train_step_{kind}"] = common.measure(lambda: training_step(kind, g1, g2, seq), min_time)
    return res


def memory_case(name, kind):
    """Runs in a subprocess: peak RSS growth of one build + ITERS lookups (forward, no grad).

    Each lookup output (B, 324, H, W) is dropped before the next call, so the figure is the
    op's own working memory plus one output.
    """
    b, c, h, w, _, _ = CONFIGS[name]
    f1, f2, coords = make_inputs(b, c, h, w)
    torch.set_num_threads(1)
    before = common.max_rss_bytes()
    with torch.no_grad():
        if kind == "allpairs":
            block = CorrBlock(f1, f2, LEVELS, RADIUS)
            for _ in range(ITERS):
                out = block(coords)
                del out
        else:
            for _ in range(ITERS):
                out = corr_lookup_alt(f1, f2, coords, LEVELS, RADIUS)
                del out
    output_bytes = b * LEVELS * (2 * RADIUS + 1) ** 2 * h * w * 4
    print(json.dumps({"peak_rss_growth_bytes": common.max_rss_bytes() - before, "one_output_bytes": output_bytes}))


def measure_memory(name, kind):
    out = subprocess.run([sys.executable, __file__, "--memory-case", name, kind], capture_output=True, text=True,
                         timeout=600)
    if out.returncode != 0:
        return {"error": out.stderr[-500:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def ratio(res, base, ours):
    if base in res and ours in res:
        return res[base]["median_s"] / res[ours]["median_s"]
    return None


def print_table(results):
    rows = [
        ("pyramid build", "pyramid_raft", "pyramid_ours"),
        ("lookup fwd", "lookup_fwd_raft", "lookup_fwd_ours"),
        *((f"lookup fwd, {isa} kernel", "lookup_fwd_raft", f"lookup_fwd_ours_{isa}") for isa in CAPABILITIES),
        ("lookup fwd+bwd", "lookup_fwdbwd_raft", "lookup_fwdbwd_ours"),
        *((f"lookup fwd+bwd, {isa} kernel", "lookup_fwdbwd_raft", f"lookup_fwdbwd_ours_{isa}") for isa in CAPABILITIES),
        ("train step: CorrBlock (dense bwd)", "train_step_raft", "train_step_dense"),
        ("train step: CorrBlock fused bwd (default)", "train_step_raft", "train_step_fused"),
        ("train step: CorrBlock per-lookup fused bwd", "train_step_raft", "train_step_per_lookup"),
        ("train step: on the fly", "train_step_raft", "train_step_alt"),
        ("lookup fwd 1 -> 2 threads", "lookup_fwd_ours_1thread", "lookup_fwd_ours"),
        ("lookup fwd+bwd 1 -> 2 threads", "lookup_fwdbwd_ours_1thread", "lookup_fwdbwd_ours"),
        ("on-the-fly fwd (vs our lookup fwd)", "lookup_fwd_ours", "alt_fwd_ours"),
        ("on-the-fly fwd+bwd (vs our lookup fwd+bwd)", "lookup_fwdbwd_ours", "alt_fwdbwd_ours"),
    ]
    for name, res in results["configs"].items():
        cfg = res["config"]
        print(f"\n== {name}: B{cfg['B']} C{cfg['C']} {cfg['H']}x{cfg['W']} L{cfg['L']} r{cfg['r']}")
        print(f"{'figure':44s} {'baseline ms':>12s} {'ours ms':>10s} {'speed-up':>9s}")
        for label, base, ours in rows:
            if ours in res:
                b = f"{res[base]['median_s'] * 1e3:12.1f}" if base in res else f"{'-':>12s}"
                r = ratio(res, base, ours)
                print(f"{label:44s} {b} {res[ours]['median_s'] * 1e3:10.1f} {('%.2fx' % r) if r else '-':>9s}")
        if "floor" in res:
            bandwidth.print_floor("lookup fwd", res["floor"])
        for key in ("memory_allpairs", "memory_alt"):
            if key in res:
                print(f"{key}: peak RSS growth {res[key].get('peak_rss_growth_bytes', 0) / 2**20:.1f} MiB")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one small config, short timings (smoke test)")
    parser.add_argument("--configs", default="kitti,train,sintel,1080p", help="comma-separated: " + ",".join(CONFIGS))
    parser.add_argument("--min-run-time", type=float, default=0.3, help="seconds per blocked_autorange")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/results/corr_lookup[_quick].json)")
    parser.add_argument("--cpu-time", action="store_true",
                        help="time with process CPU time (needs OMP_NUM_THREADS=1; for a shared machine)")
    parser.add_argument("--stream-mib", type=int, default=None,
                        help=f"buffer of the stream-bandwidth measurement (default {bandwidth.STREAM_MIB}, "
                             f"--quick {QUICK_STREAM_MIB})")
    parser.add_argument("--memory-case", nargs=2, metavar=("CONFIG", "KIND"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_case:
        memory_case(*args.memory_case)
        return
    if args.cpu_time:
        common.use_cpu_time()
    names = ["quick"] if args.quick else args.configs.split(",")
    min_time = 0.05 if args.quick else args.min_run_time
    results = {"meta": common.metadata(), "configs": {}}
    results["meta"]["stream"] = bandwidth.stream_bandwidth(args.stream_mib or (QUICK_STREAM_MIB if args.quick
                                                                               else bandwidth.STREAM_MIB))
    t0 = time.time()
    for name in names:
        res = bench_config(name, min_time, results["meta"]["stream"])
        if name in ("kitti", "quick"):
            res["memory_allpairs"] = measure_memory(name, "allpairs")
            res["memory_alt"] = measure_memory(name, "alt")
        results["configs"][name] = res
    results["meta"]["wall_s"] = time.time() - t0
    out = Path(args.out) if args.out else common.ROOT / "benchmarks" / "results" / (
        "corr_lookup_quick.json" if args.quick else "corr_lookup.json")
    common.write_json_atomic(out, results)
    print_table(results)
    meta = results["meta"]
    st = meta["stream"]
    print(f"\nstream ({st['buffer_mib']} MiB, {st['threads']} threads, medians of {st['reps']}): copy "
          f"{st['copy_bytes_per_s'] / 1e9:.1f} GB/s, sum {st['sum_bytes_per_s'] / 1e9:.1f} GB/s")
    print(f"CPU {meta['cpu_model']} ({', '.join(meta['isa_flags'])}); default kernel {meta['kernel_isa']}")
    print(f"clock {meta['clock']}, threads {results['meta']['num_threads']}, load average {results['meta']['load_average']}, "
          f"wall {results['meta']['wall_s']:.0f} s -> {out}")


if __name__ == "__main__":
    main()
