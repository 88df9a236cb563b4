"""The lookup benchmarks' bandwidth floors (benchmarks/bandwidth.py): the bytes counted, the JSON fields.

No timing is asserted: only that the counts match a point-by-point count and that the quick
runs record the floor's fields with consistent values.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bandwidth  # noqa: E402

from raft_msf.ops import supported_cpu_capabilities  # noqa: E402


def _lines_by_point_2d(level_shapes, coords, radius, itemsize=4):
    """Distinct cache lines and in-map lattice rows of every window, point by point (plain Python)."""
    B, _, H1, W1 = coords.shape
    K1 = 2 * radius + 2
    lines, rows = 0, 0
    for l, (h, w) in enumerate(level_shapes):
        seen = set()
        for b in range(B):
            for p in range(H1 * W1):
                x = float(torch.tensor(coords[b, 0].reshape(-1)[p].item() / 2**l, dtype=torch.float32))
                y = float(torch.tensor(coords[b, 1].reshape(-1)[p].item() / 2**l, dtype=torch.float32))
                m = radius + 2
                if not (-m <= x <= w + m and -m <= y <= h + m):
                    continue
                x0, y0 = math.floor(x) - radius, math.floor(y) - radius
                n = b * H1 * W1 + p
                for j in range(K1):
                    pts = [((n * h + y0 + j) * w + x0 + i) * itemsize // 64
                           for i in range(K1) if 0 <= x0 + i < w and 0 <= y0 + j < h]
                    seen.update(pts)
                    rows += bool(pts)
        lines += len(seen)
    return lines, rows


def _lines_by_point_1d(level_widths, coords, radius, itemsize=4):
    B, _, H, W1 = coords.shape
    K1 = 2 * radius + 2
    lines, rows = 0, 0
    for l, w in enumerate(level_widths):
        seen = set()
        for n, xv in enumerate(coords[:, 0].reshape(-1).tolist()):
            x = float(torch.tensor(xv / 2**l, dtype=torch.float32))
            m = radius + 2
            if not (-m <= x <= w + m):
                continue
            x0 = math.floor(x) - radius
            pts = [(n * w + x0 + i) * itemsize // 64 for i in range(K1) if 0 <= x0 + i < w]
            seen.update(pts)
            rows += bool(pts)
        lines += len(seen)
    return lines, rows


def _coords(B, H, W, spread, seed):
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    c = torch.stack([xs, ys])[None].repeat(B, 1, 1, 1) + spread * torch.randn(B, 2, H, W, generator=g)
    c[0, 0, 0, 0] = float("nan")  # inactive
    c[-1, 1, -1, -1] = 1e6  # far outside: inactive
    return c


@pytest.mark.parametrize("radius", [1, 3])
def test_lookup_bytes_2d_matches_a_point_by_point_count(radius):
    """Windows at borders, outside the map, NaN: the distinct lines and rows of every in-map lattice point."""
    coords = _coords(2, 5, 7, spread=4.0, seed=radius)
    shapes = [(5, 7), (2, 3), (1, 1)]
    got = bandwidth.lookup_bytes_2d(shapes, coords, radius)
    lines, rows = _lines_by_point_2d(shapes, coords, radius)
    assert (got["lattice_lines"], got["lattice_rows"]) == (lines, rows)
    assert got["lattice_lines"] <= got["lattice_lines_per_row"] <= 2 * got["lattice_rows"]
    K = 2 * radius + 1
    assert got["output_bytes"] == 2 * len(shapes) * K * K * 5 * 7 * 4
    assert got["bytes_moved"] == 64 * lines + got["output_bytes"] + got["coords_bytes"]
    assert got["bytes_moved_2_lines_per_row"] == 128 * rows + got["output_bytes"] + got["coords_bytes"]


@pytest.mark.parametrize("radius", [1, 4])
def test_lookup_bytes_1d_matches_a_point_by_point_count(radius):
    coords = _coords(2, 3, 40, spread=6.0, seed=radius)
    widths = [40, 20, 10, 5]
    got = bandwidth.lookup_bytes_1d(widths, coords, radius)
    assert (got["lattice_lines"], got["lattice_rows"]) == _lines_by_point_1d(widths, coords, radius)
    assert got["output_bytes"] == 2 * len(widths) * (2 * radius + 1) * 3 * 40 * 4


def test_lookup_bytes_rejects_bad_coords():
    with pytest.raises(ValueError, match="coords must be"):
        bandwidth.lookup_bytes_2d([(4, 4)], torch.zeros(1, 3, 4, 4), 1)
    with pytest.raises(ValueError, match="coords must be"):
        bandwidth.lookup_bytes_1d([4], torch.zeros(2, 4, 4), 1)


def test_stream_bandwidth_counts_copy_as_read_plus_write(monkeypatch):
    """With a clock that advances 1 s per reading, each kernel takes 1 s: copy moves 2x the buffer."""
    ticks = iter(range(10**6))
    monkeypatch.setattr(bandwidth.time, "perf_counter", lambda: float(next(ticks)))
    st = bandwidth.stream_bandwidth(mib=4, reps=3)
    assert st["copy_bytes_per_s"] == 2 * 4 * 2**20 and st["sum_bytes_per_s"] == 4 * 2**20
    assert st["stream_bytes_per_s"] == st["copy_bytes_per_s"]


def test_stream_bandwidth_fields_and_bad_arguments():
    st = bandwidth.stream_bandwidth(mib=4, reps=2)
    assert st["stream_bytes_per_s"] == max(st["copy_bytes_per_s"], st["sum_bytes_per_s"]) > 0
    with pytest.raises(ValueError, match="mib >= 1"):
        bandwidth.stream_bandwidth(mib=0)


def test_floor_figures_ratios():
    moved = {"bytes_moved": 1000, "bytes_moved_2_lines_per_row": 2000}
    fl = bandwidth.floor_figures(moved, {"stream_bytes_per_s": 1e6}, {"k": 4e-3})
    assert fl["floor_s"] == pytest.approx(1e-3) and fl["floor_s_2_lines_per_row"] == pytest.approx(2e-3)
    k = fl["kernels"]["k"]
    assert k["time_over_floor"] == pytest.approx(4) and k["time_over_floor_2_lines_per_row"] == pytest.approx(2)
    assert k["floor_share"] == pytest.approx(0.25)


def _run_quick(script, out):
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", "--stream-mib", "16",
                          "--out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "floor (lookup fwd)" in res.stdout
    return json.loads(out.read_text())


def _check_floor(meta, fl, kernels):
    st = meta["stream"]
    assert st["buffer_mib"] == 16 and 1e8 < st["stream_bytes_per_s"] < 1e13
    assert meta["cpu_model"] and isinstance(meta["isa_flags"], list)
    assert meta["kernel_isa"] in supported_cpu_capabilities()
    assert 0 < fl["lattice_lines"] <= fl["lattice_lines_per_row"] <= 2 * fl["lattice_rows"]
    assert fl["bytes_moved"] > fl["output_bytes"] > 0
    assert fl["floor_s"] == pytest.approx(fl["bytes_moved"] / st["stream_bytes_per_s"])
    assert set(kernels) <= set(fl["kernels"])
    for k in kernels:
        v = fl["kernels"][k]
        assert v["median_s"] > 0 and v["time_over_floor"] == pytest.approx(v["median_s"] / fl["floor_s"])


@pytest.mark.slow
def test_corr_lookup_benchmark_quick_records_floors(tmp_path):
    r = _run_quick("corr_lookup.py", tmp_path / "r.json")
    kernels = ["lookup_fwd_ours", "lookup_fwd_raft"] + [f"lookup_fwd_ours_{i}" for i in supported_cpu_capabilities()]
    _check_floor(r["meta"], r["configs"]["quick"]["floor"], kernels)


@pytest.mark.slow
def test_corr_lookup_1d_benchmark_quick_records_floors(tmp_path):
    r = _run_quick("corr_lookup_1d.py", tmp_path / "r1.json")
    _check_floor(r["meta"], r["configs"]["quick"]["floor"], ["lookup_fwd_ours", "lookup_fwd_raft"])


# ---- benchmarks/compute_floor.py: the model's compute floors ------------------------------------
import compute_floor  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402


@pytest.mark.parametrize("kwargs, in_shape", [
    (dict(in_channels=3, out_channels=8, kernel_size=7, stride=2, padding=3), (2, 3, 17, 30)),
    (dict(in_channels=8, out_channels=8, kernel_size=(1, 5), padding=(0, 2)), (1, 8, 9, 13)),
    (dict(in_channels=8, out_channels=4, kernel_size=3, padding=2, dilation=2, groups=2, bias=False), (1, 8, 11, 7)),
])
def test_conv_flops_equals_the_flop_counter(kwargs, in_shape):
    conv = torch.nn.Conv2d(**kwargs)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        conv(torch.randn(in_shape))
    assert compute_floor.Conv.of(in_shape, conv).flops() == counter.get_total_flops()


def test_model_floor_records_every_convolution_the_counter_counts():
    """The layers floor times the convolutions it recorded: they must be exactly those the flop
    counter counted (a missed one would lower the floor): reused modules per call, functional calls too."""
    torch.manual_seed(0)
    shared = torch.nn.Conv2d(4, 4, 3, padding=1)
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, stride=2, padding=1), shared, torch.nn.ReLU(), shared)
    x = torch.randn(1, 3, 16, 24)

    def call():
        y = torch.nn.functional.conv2d(model(x), shared.weight[:, :2].contiguous(), None, 1, 1, 1, 2)
        return y.flatten(2) @ y.flatten(2).transpose(1, 2)  # a matmul: counted, at the peak rate

    f = compute_floor.model_floor(call, reps=1)
    assert f["conv_calls"] == 4 and f["distinct_conv_shapes"] == 3
    assert f["recorded_conv_flops"] == f["flops"]["by_op"]["convolution"]
    assert f["flops"]["by_op"]["bmm"] == 2 * 4 * 4 * 96
    assert f["peak_floor_s"] == pytest.approx(f["flops"]["total"] / f["rates"]["peak_flop_per_s"])
    assert f["layers_floor_s"] > f["flops"]["by_op"]["bmm"] / f["rates"]["peak_flop_per_s"]
    rates = f["rates"]
    layers_rate = f["recorded_conv_flops"] / (f["layers_floor_s"] - f["flops"]["by_op"]["bmm"] / rates["peak_flop_per_s"])
    assert rates["peak_flop_per_s"] == pytest.approx(
        max(rates["sgemm_flop_per_s"], rates["conv3x3_flop_per_s"], layers_rate), rel=1e-6)
    assert f["peak_floor_s"] <= f["layers_floor_s"] + 1e-12
    assert compute_floor.shares(f, 2 * f["peak_floor_s"])["share_of_peak_floor"] == 0.5


def test_time_split_sums_the_call_by_operator_kind():
    """One profiled call: the kinds and the rest add up to its wall time; a convolution, a concatenation,
    a relu and a sigmoid land in their kinds, and the convolution rate is its counted FLOPs over its time."""
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(8, 16, 3, padding=1)
    x = torch.randn(1, 8, 64, 96)

    def call():
        y = torch.relu(conv(x))
        return torch.cat([y, y.sigmoid()], dim=1)

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        call()
    split = compute_floor.time_split(call, counter.get_total_flops())
    kinds = [f"{kind}_s" for kind in compute_floor.SPLIT_KINDS] + ["other_operators_s", "outside_operators_s"]
    assert sum(split[k] for k in kinds) == pytest.approx(split["wall_s"], abs=5e-4)
    assert split["convolutions_s"] > 0 and split["copies and concatenation_s"] > 0 and split["elementwise_s"] > 0
    assert split["other_operators_s"] >= 0 and split["correlation_s"] == 0 and split["norms_s"] == 0
    assert split["conv_flop_per_s"] == pytest.approx(counter.get_total_flops() / split["convolutions_s"], rel=1e-2)


def _two_conv_call():
    """aten convolutions (one module called twice) and, where oneDNN's op works, its binary-add variant."""
    from raft_msf.model.packed import packing_available

    torch.manual_seed(0)
    shared = torch.nn.Conv2d(4, 4, 3, padding=1)
    first = torch.nn.Conv2d(3, 4, (1, 5), padding=(0, 2))
    x = torch.randn(1, 3, 12, 20)
    onednn = packing_available()
    w = torch.randn(6, 4, 3, 3)

    def call():
        y = shared(torch.relu(shared(first(x))))
        if onednn:
            y = torch.ops.mkldnn._convolution_pointwise(y, torch.ones(1, 6, 12, 20), w, None, [1, 1], [1, 1], [1, 1],
                                                        1, "add", None, None, [], None)
        return y

    return call, onednn


def test_conv_in_call_times_every_convolution_and_adds_up():
    """Every convolution (aten's and oneDNN's binary-add op) is timed once per run, its FLOPs are the
    flop counter's, the signatures are sorted by their loss and the call's time is convolutions + rest."""
    call, onednn = _two_conv_call()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        want = call()
    r = compute_floor.conv_in_call(call, calls=2, reps=2)
    assert r["conv_calls"] == 3 + onednn and r["calls"] == 2 and r["reps"] == 2
    aten_flops = counter.get_total_flops()  # the flop counter does not count oneDNN's op
    extra = 2.0 * 6 * 12 * 20 * 4 * 9 if onednn else 0.0
    assert r["conv_flops"] == pytest.approx(aten_flops + extra)
    rows = r["by_signature"]
    assert sorted(row["calls"] for row in rows) == [1.0] * (1 + onednn) + [2.0]
    assert [row["loss_s"] for row in rows] == sorted((row["loss_s"] for row in rows), reverse=True)
    for row in rows:
        assert row["in_call_s"] > 0 and row["alone_s"] > 0
        assert row["loss_s"] == pytest.approx(row["in_call_s"] - row["alone_s"])
    shared_row = next(row for row in rows if row["calls"] == 2.0)
    assert shared_row["weight_shape"] == [4, 4, 3, 3] and shared_row["input_shape"] == [1, 4, 12, 20]
    assert r["in_call_s"] == pytest.approx(sum(row["in_call_s"] for row in rows))
    assert r["alone_s"] == pytest.approx(sum(row["alone_s"] for row in rows))
    assert r["rest_s"] == pytest.approx(r["wall_s"] - r["in_call_s"])
    with torch.no_grad():
        assert torch.equal(call(), want)  # replays wrote into nothing the call reads


def test_conv_in_call_refuses_in_place_convolutions_and_bad_counts():
    from raft_msf.model.packed import packing_available

    with pytest.raises(ValueError, match="calls and reps"):
        compute_floor.conv_in_call(lambda: None, calls=0)
    with pytest.raises(ValueError, match="calls and reps"):
        compute_floor.conv_in_call(lambda: None, reps=0)
    if not packing_available():
        pytest.skip("oneDNN's convolution op does not run on this build")
    x, w = torch.randn(1, 4, 6, 6), torch.randn(4, 4, 3, 3)

    def in_place():
        other = torch.zeros(1, 4, 6, 6)
        torch.ops.mkldnn._convolution_pointwise_(other, x, w, None, [1, 1], [1, 1], [1, 1], 1, "add", None, None, [],
                                                 None)

    with pytest.raises(NotImplementedError, match="out-of-place"):
        compute_floor.conv_in_call(in_place, calls=1, reps=1)


import model_runtime  # noqa: E402


def _floor_entry(total=100e9, conv=90e9, peak=500e9):
    return {"flops": {"total": total, "by_op": {"convolution": conv, "bmm": total - conv}},
            "rates": {"peak_flop_per_s": peak}, "peak_floor_s": total / peak}


def test_above_floor_terms_add_up_to_the_time_above_the_peak_floor():
    floor = _floor_entry()
    convs = {"alone_s": 0.19, "in_call_s": 0.2, "rest_s": 0.05, "wall_s": 0.25}
    t = model_runtime.above_floor(floor, convs)
    assert t["conv_shapes_s"] == pytest.approx(0.19 - 90e9 / 500e9)
    assert t["conv_cache_s"] == pytest.approx(0.01)
    assert t["rest_s"] == pytest.approx(0.05 - 10e9 / 500e9)
    assert t["above_s"] == pytest.approx(0.25 - 0.2)
    assert t["conv_shapes_s"] + t["conv_cache_s"] + t["rest_s"] == pytest.approx(t["above_s"])


def test_targets_say_met_or_not_with_the_distance_to_the_line(capsys):
    sizes = [[256, 832], [376, 1248], [128, 256]]
    results = [{"size": s, "median_s": {"snapshot_final": 0.5, "openvino": 0.7},
                "snapshot_final_vs_onnx": {"openvino": {"speedup": v}}}
               for s, v in zip(sizes, [1.4, 1.2, 1.4])]
    floors = [{"size": s, "share": {"snapshot_final": {"share_of_round_probe_floor": v}}}
              for s, v in zip(sizes, [0.9, 0.87, 0.95])]
    targets = model_runtime._targets(results, floors)
    assert all(t["size"] != [128, 256] for t in targets)  # only the sizes the issue sets them for
    got = {(tuple(t["size"]), t["target"]): t for t in targets}
    assert len(got) == 4
    assert got[(256, 832), "vs_openvino"]["met"] and not got[(376, 1248), "vs_openvino"]["met"]
    assert got[(256, 832), "share_of_peak_floor"]["met"] and not got[(376, 1248), "share_of_peak_floor"]["met"]
    assert got[(376, 1248), "vs_openvino"]["line_s"] == pytest.approx(0.7 / 1.25)
    assert got[(376, 1248), "share_of_peak_floor"]["line_s"] == pytest.approx(0.5 * 0.87 / 0.9)
    out = capsys.readouterr().out
    assert "376x1248 target snapshot_final >= 90% of the peak floor (per-round probe): 87.0%, NOT met" in out
    assert "17 ms over the target's line 0.483 s" in out
    assert "256x832 target snapshot_final >= 1.25x OpenVINO: 1.40x, met" in out
    assert model_runtime._targets([{"size": [256, 832], "median_s": {"snapshot_final": 0.5}}], []) == []
