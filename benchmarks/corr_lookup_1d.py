"""Benchmark of the 1-D (stereo) correlation against RAFT-Stereo's formulation (einsum + avg_pool2d + grid_sample).

Usage: python benchmarks/corr_lookup_1d.py [--quick] [--out PATH] [--configs train,kitti,middlebury]
Method and results: benchmarks/README.md ("1-D correlation"). Every case is checked against
RAFT-Stereo's formulation before it is timed.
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
from raft_msf.ops import AlternateCorrBlock1D, CorrBlock1D, corr1d_lookup  # noqa: E402

CONFIGS = {
    # name: (B, C, H, W at 1/4 resolution (RAFT-Stereo's n_downsample = 2), training-step figure)
    "quick": (1, 32, 8, 48, True),
    "train": (1, 256, 80, 180, True),  # 320 x 720 training crop
    "kitti": (1, 256, 96, 312, True),  # KITTI 2015, 375 x 1242 padded to 384 x 1248
    "middlebury": (1, 256, 496, 718, False),  # Middlebury full resolution ~1984 x 2872: 1.0 GiB level 0
}
LEVELS, RADIUS, ITERS = 4, 4, 22  # RAFT-Stereo defaults; 22 = its --train_iters for Scene Flow


# ---- RAFT-Stereo core/corr.py (CorrBlock1D, PytorchAlternateCorrBlock1D) and bilinear_sampler, written out ----
def _bilinear_sampler(img, coords):
    H, W = img.shape[-2:]
    xgrid, ygrid = coords.split([1, 1], dim=-1)
    xgrid = 2 * xgrid / (W - 1) - 1
    if H > 1:
        ygrid = 2 * ygrid / (H - 1) - 1
    return F.grid_sample(img, torch.cat([xgrid, ygrid], dim=-1), align_corners=True)


class RaftStereoCorrBlock1D:
    def __init__(self, fmap1, fmap2, num_levels=LEVELS, radius=RADIUS):
        self.num_levels, self.radius = num_levels, radius
        B, D, H, W1 = fmap1.shape
        W2 = fmap2.shape[-1]
        corr = torch.einsum("aijk,aijh->ajkh", fmap1, fmap2).reshape(B, H, W1, 1, W2).contiguous()
        corr = corr / torch.sqrt(torch.tensor(D).float())
        corr = corr.reshape(B * H * W1, 1, 1, W2)
        self.dx = torch.linspace(-radius, radius, 2 * radius + 1).view(2 * radius + 1, 1)
        self.corr_pyramid = [corr]
        for _ in range(num_levels):  # L + 1 levels, as RAFT-Stereo builds them
            corr = F.avg_pool2d(corr, [1, 2], stride=[1, 2])
            self.corr_pyramid.append(corr)

    def __call__(self, coords):
        coords = coords[:, :1].permute(0, 2, 3, 1)
        b, h1, w1, _ = coords.shape
        out = []
        for i in range(self.num_levels):
            x0 = self.dx + coords.reshape(b * h1 * w1, 1, 1, 1) / 2**i
            grid = torch.cat([x0, torch.zeros_like(x0)], dim=-1)
            out.append(_bilinear_sampler(self.corr_pyramid[i], grid).view(b, h1, w1, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous().float()


class RaftStereoAlternateCorrBlock1D:
    def __init__(self, fmap1, fmap2, num_levels=LEVELS, radius=RADIUS):
        self.num_levels, self.radius, self.fmap1, self.fmap2 = num_levels, radius, fmap1, fmap2

    @staticmethod
    def corr(fmap1, fmap2, coords):
        B, D, H, W = fmap2.shape
        xgrid, ygrid = coords.split([1, 1], dim=-1)
        grid = torch.cat([2 * xgrid / (W - 1) - 1, 2 * ygrid / (H - 1) - 1], dim=-1)
        out = [torch.sum(F.grid_sample(fmap2, g, align_corners=True) * fmap1, dim=1) for g in grid.unbind(3)]
        return torch.stack(out, dim=1).permute(0, 2, 3, 1) / torch.sqrt(torch.tensor(D).float())

    def __call__(self, coords):
        r = self.radius
        coords = coords.permute(0, 2, 3, 1)
        b, h1, w1, _ = coords.shape
        fmap2 = self.fmap2
        out = []
        for i in range(self.num_levels):
            dy = torch.linspace(-r, r, 2 * r + 1)
            delta = torch.stack(torch.meshgrid(dy, torch.zeros(1), indexing="ij"), dim=-1)
            centroid = coords.reshape(b, h1, w1, 1, 2).clone()
            centroid[..., 0] = centroid[..., 0] / 2**i
            out.append(self.corr(self.fmap1, fmap2, centroid + delta.view(-1, 2)))
            fmap2 = F.avg_pool2d(fmap2, [1, 2], stride=[1, 2])
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).float()


#: Stream-bandwidth buffer of --quick: 2x the 32 MiB L3 of this project's host, still DRAM-bound, quick.
QUICK_STREAM_MIB = 64

CLOCK = "wall"  # or "cpu": process CPU time (all threads), for a machine shared with other jobs


def measure(fn, min_time):
    """common.measure (wall clock, Timer.blocked_autorange), or with CLOCK = "cpu" the median and
    IQR of the process CPU time per call (>= 3 calls and >= min_time of CPU, after a warm-up): on
    a machine whose cores other jobs share, time spent waiting for a core is not counted."""
    if CLOCK == "wall":
        return common.measure(fn, min_time)
    fn()
    times = []
    while len(times) < 3 or sum(times) < min_time:
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    q = torch.tensor(times, dtype=torch.float64).quantile(torch.tensor([0.25, 0.5, 0.75], dtype=torch.float64))
    return {"median_s": q[1].item(), "iqr_s": (q[2] - q[0]).item(), "runs": len(times), "clock": "process_cpu"}


def make_inputs(b, c, h, w, requires_grad=False, seed=0):
    """Seeded features; coords = pixel grid with x shifted by a disparity in [0, 40) px (1/4 res)."""
    g = torch.Generator().manual_seed(seed)
    f1 = torch.randn(b, c, h, w, generator=g).requires_grad_(requires_grad)
    f2 = torch.randn(b, c, h, w, generator=g).requires_grad_(requires_grad)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    coords = torch.stack([xs, ys])[None].repeat(b, 1, 1, 1)
    coords[:, 0] -= 40 * torch.rand(b, h, w, generator=g)
    return f1, f2, coords


def _check(a, b, what):
    torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3, msg=f"{what}: outputs disagree")


def training_step(kind, f1, f2, coords_list):
    """Build + ITERS lookups (coords detached, as RAFT-Stereo does) + backward to the features."""
    f1.grad = f2.grad = None
    block = {
        "raft": lambda: RaftStereoCorrBlock1D(f1, f2),
        "fused": lambda: CorrBlock1D(f1, f2, LEVELS, RADIUS),
        "dense": lambda: CorrBlock1D(f1, f2, LEVELS, RADIUS, fused_backward=False),
        "alt": lambda: AlternateCorrBlock1D(f1, f2, LEVELS, RADIUS),
    }[kind]()
    outs = [block(c) for c in coords_list]
    torch.stack([o.mean() for o in outs]).sum().backward()
    return f1.grad, f2.grad


def bench_config(name, min_time, with_raft_alt, stream):
    b, c, h, w, step = CONFIGS[name]
    res = {"config": {"B": b, "C": c, "H": h, "W": w, "L": LEVELS, "r": RADIUS, "iters": ITERS}}
    f1, f2, coords = make_inputs(b, c, h, w)
    with torch.no_grad():
        theirs, ours = RaftStereoCorrBlock1D(f1, f2), CorrBlock1D(f1, f2, LEVELS, RADIUS)
        for x, y in zip(theirs.corr_pyramid, ours.corr_pyramid):
            _check(x, y, "pyramid")
        _check(theirs(coords), ours(coords), "lookup")
        res["build_raft"] = measure(lambda: RaftStereoCorrBlock1D(f1, f2), min_time)
        res["build_ours"] = measure(lambda: CorrBlock1D(f1, f2, LEVELS, RADIUS), min_time)
        res["lookup_fwd_raft"] = measure(lambda: theirs(coords), min_time)
        res["lookup_fwd_ours"] = measure(lambda: ours(coords), min_time)
        moved = bandwidth.lookup_bytes_1d([t.shape[-1] for t in ours.corr_pyramid], coords, RADIUS)
        alt = AlternateCorrBlock1D(f1, f2, LEVELS, RADIUS)
        _check(alt(coords), ours(coords), "alt lookup")
        res["alt_fwd_ours"] = measure(lambda: alt(coords), min_time)
        if with_raft_alt:
            raft_alt = RaftStereoAlternateCorrBlock1D(f1, f2)
            _check(raft_alt(coords), ours(coords), "RAFT-Stereo alt lookup")
            res["alt_fwd_raft"] = measure(lambda: raft_alt(coords), min_time)
            del raft_alt
        threads = torch.get_num_threads()
        if threads >= 2:
            torch.set_num_threads(1)
            res["lookup_fwd_ours_1thread"] = measure(lambda: ours(coords), min_time)
            torch.set_num_threads(threads)
    # (the 1-thread time is against a floor measured with all threads: it is not listed)
    res["floor"] = bandwidth.floor_figures(moved, stream, {k: res[k]["median_s"] for k in ("lookup_fwd_ours",
                                                                                          "lookup_fwd_raft")})
    # lookup + backward to the pyramid levels (the volume gradient)
    levels_theirs = [p.detach().requires_grad_() for p in theirs.corr_pyramid[:LEVELS]]
    levels_ours = [p.detach().reshape(p.shape[0], p.shape[-1]).requires_grad_() for p in ours.corr_pyramid]
    del theirs, ours
    grad = torch.randn(b, LEVELS * (2 * RADIUS + 1), h, w)
    theirs_lookup = RaftStereoCorrBlock1D.__call__

    class _Levels:  # RAFT-Stereo's __call__ on given (differentiable) levels
        def __init__(self, levels):
            self.corr_pyramid, self.num_levels, self.radius = levels, LEVELS, RADIUS
            self.dx = torch.linspace(-RADIUS, RADIUS, 2 * RADIUS + 1).view(2 * RADIUS + 1, 1)

    lv = _Levels(levels_theirs)
    g_theirs = torch.autograd.grad(theirs_lookup(lv, coords), levels_theirs, grad)
    g_ours = torch.autograd.grad(corr1d_lookup(levels_ours, coords, RADIUS), levels_ours, grad)
    for x, y in zip(g_theirs, g_ours):
        _check(x.reshape(y.shape), y, "lookup backward")
    del g_theirs, g_ours
    res["lookup_fwdbwd_raft"] = measure(
        lambda: torch.autograd.grad(theirs_lookup(lv, coords), levels_theirs, grad), min_time)
    res["lookup_fwdbwd_ours"] = measure(
        lambda: torch.autograd.grad(corr1d_lookup(levels_ours, coords, RADIUS), levels_ours, grad), min_time)
    del lv, levels_theirs, levels_ours
    if step:
        g1, g2, _ = make_inputs(b, c, h, w, requires_grad=True)
        # x moves between iterations; y stays the row (RAFT-Stereo zeroes the y update)
        coords_list = [coords + torch.tensor([0.25 * t, 0.0]).view(1, 2, 1, 1) for t in range(ITERS)]
        ref = [t.clone() for t in training_step("raft", g1, g2, coords_list)]
        # (RAFT-Stereo's alt block is not timed in a training step: its autograd keeps 9 sampled
        # copies of fmap2 per level and lookup, ~11 GiB at the training crop.)
        kinds = ["dense", "fused", "alt"]
        for kind in kinds:
            for x, y in zip(training_step(kind, g1, g2, coords_list), ref):
                _check(x, y, f"training step {kind}")
        for kind in ["raft"] + kinds:
            res[f"train_step_{kind}"] = measure(lambda: training_step(kind, g1, g2, coords_list), min_time)
    return res


def memory_case(name, kind, lookups=3):
    """Runs in a subprocess: peak RSS growth of one block build + `lookups` lookups (no grad).

    Each lookup output (B, L*K, H, W) is dropped before the next call, so the figure is the
    block's own working memory plus one output.
    """
    b, c, h, w, _ = CONFIGS[name]
    f1, f2, coords = make_inputs(b, c, h, w)
    before = common.max_rss_bytes()
    with torch.no_grad():
        block = {"raft": RaftStereoCorrBlock1D, "ours": lambda a, b: CorrBlock1D(a, b, LEVELS, RADIUS),
                 "alt": lambda a, b: AlternateCorrBlock1D(a, b, LEVELS, RADIUS)}[kind](f1, f2)
        for _ in range(lookups):
            out = block(coords)
            del out
    print(json.dumps({"peak_rss_growth_bytes": common.max_rss_bytes() - before, "lookups": lookups,
                      "one_output_bytes": b * LEVELS * (2 * RADIUS + 1) * h * w * 4,
                      "threads": torch.get_num_threads()}))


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


ROWS = [
    ("build (CorrBlock1D.__init__)", "build_raft", "build_ours"),
    ("lookup fwd", "lookup_fwd_raft", "lookup_fwd_ours"),
    ("lookup fwd+bwd (to the levels)", "lookup_fwdbwd_raft", "lookup_fwdbwd_ours"),
    ("train step: CorrBlock1D (default)", "train_step_raft", "train_step_fused"),
    ("train step: CorrBlock1D dense bwd", "train_step_raft", "train_step_dense"),
    ("train step: AlternateCorrBlock1D", "train_step_raft", "train_step_alt"),
    ("alt lookup fwd vs RAFT-Stereo alt", "alt_fwd_raft", "alt_fwd_ours"),
    ("alt lookup fwd (vs our lookup fwd)", "lookup_fwd_ours", "alt_fwd_ours"),
    ("lookup fwd 1 -> 2 threads", "lookup_fwd_ours_1thread", "lookup_fwd_ours"),
]


def print_table(results):
    for name, res in results["configs"].items():
        cfg = res["config"]
        print(f"\n== {name}: B{cfg['B']} C{cfg['C']} {cfg['H']}x{cfg['W']} L{cfg['L']} r{cfg['r']} iters {cfg['iters']}")
        print(f"{'figure':40s} {'baseline ms':>12s} {'ours ms':>10s} {'speed-up':>9s}  {'IQR ours/base %':>16s}")
        for label, base, ours in ROWS:
            if ours not in res:
                continue
            b = f"{res[base]['median_s'] * 1e3:12.1f}" if base in res else f"{'-':>12s}"
            r = ratio(res, base, ours)
            iqr_o = 100 * res[ours]["iqr_s"] / res[ours]["median_s"]
            iqr_b = 100 * res[base]["iqr_s"] / res[base]["median_s"] if base in res else float("nan")
            print(f"{label:40s} {b} {res[ours]['median_s'] * 1e3:10.1f} {('%.2fx' % r) if r else '-':>9s}"
                  f"  {iqr_o:7.1f}/{iqr_b:<7.1f}")
        if "floor" in res:
            bandwidth.print_floor("lookup fwd", res["floor"])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one small config, short timings (smoke test)")
    parser.add_argument("--configs", default="train,kitti,middlebury", help="comma-separated: " + ",".join(CONFIGS))
    parser.add_argument("--min-run-time", type=float, default=0.5, help="seconds per blocked_autorange")
    parser.add_argument("--no-raft-alt", action="store_true", help="skip RAFT-Stereo's (slow) alt baseline")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall: Timer.blocked_autorange; cpu: process CPU time per call (for a shared machine)")
    parser.add_argument("--memory", action="store_true",
                        help="only peak-RSS figures (fresh subprocess per block kind) of the given configs")
    parser.add_argument("--stream-mib", type=int, default=None,
                        help=f"buffer of the stream-bandwidth measurement (default {bandwidth.STREAM_MIB}, "
                             f"--quick {QUICK_STREAM_MIB})")
    parser.add_argument("--memory-case", nargs=2, metavar=("CONFIG", "KIND"), help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None,
                        help="JSON path (default benchmarks/results/corr_lookup_1d[_quick].json)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.memory_case:
        memory_case(*args.memory_case)
        return
    if args.memory:
        results = {"meta": common.metadata(), "memory": {}}
        for name in args.configs.split(","):
            results["memory"][name] = {kind: measure_memory(name, kind) for kind in ("raft", "ours", "alt")}
            for kind, r in results["memory"][name].items():
                mib = r.get("peak_rss_growth_bytes", 0) / 2**20
                print(f"{name} {kind:5s} peak RSS growth {mib:9.1f} MiB {r.get('error', '')}")
        out = Path(args.out) if args.out else common.ROOT / "benchmarks" / "results" / "corr_lookup_1d_memory.json"
        common.write_json_atomic(out, results)
        print(f"-> {out}")
        return
    global ITERS, CLOCK
    CLOCK = args.clock
    if args.quick:
        ITERS = 3  # smoke run: a short training step
    names = ["quick"] if args.quick else args.configs.split(",")
    min_time = 0.05 if args.quick else args.min_run_time
    results = {"meta": common.metadata(), "configs": {}}
    results["meta"]["stream"] = bandwidth.stream_bandwidth(args.stream_mib or (QUICK_STREAM_MIB if args.quick
                                                                               else bandwidth.STREAM_MIB))
    results["meta"]["command"] = " ".join([Path(sys.executable).name] + sys.argv)
    results["meta"]["clock"] = CLOCK
    t0 = time.time()
    for name in names:
        # RAFT-Stereo's alt baseline only where it runs in reasonable time (not at full Middlebury)
        with_raft_alt = not (args.no_raft_alt or args.quick) and name != "middlebury"
        results["configs"][name] = bench_config(name, min_time, with_raft_alt, results["meta"]["stream"])
    results["meta"]["wall_s"] = time.time() - t0
    results["meta"]["load_average_end"] = __import__("os").getloadavg()
    out = Path(args.out) if args.out else common.ROOT / "benchmarks" / "results" / (
        "corr_lookup_1d_quick.json" if args.quick else "corr_lookup_1d.json")
    common.write_json_atomic(out, results)
    print_table(results)
    st = results["meta"]["stream"]
    print(f"\nstream ({st['buffer_mib']} MiB, {st['threads']} threads, medians of {st['reps']}): copy "
          f"{st['copy_bytes_per_s'] / 1e9:.1f} GB/s, sum {st['sum_bytes_per_s'] / 1e9:.1f} GB/s; CPU "
          f"{results['meta']['cpu_model']} ({', '.join(results['meta']['isa_flags'])}), kernel "
          f"{results['meta']['kernel_isa']}")
    print(f"threads {results['meta']['num_threads']}, load average {results['meta']['load_average']} -> "
          f"{results['meta']['load_average_end']}, wall {results['meta']['wall_s']:.0f} s -> {out}")


if __name__ == "__main__":
    main()
