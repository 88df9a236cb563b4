"""The build: OpenMP really parallelises, and the loader refuses a mismatched torch."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import raft_msf


def test_parallel_for_uses_threads(num_threads):
    if num_threads < 2:
        pytest.skip("torch.get_num_threads() < 2 on this machine")
    assert torch.ops.raft_msf._parallel_threads_used(1000) >= 2  # fails for a build without -fopenmp
    torch.set_num_threads(1)
    assert torch.ops.raft_msf._parallel_threads_used(1000) == 1


def test_correlation_ops_registered():
    for name in ("corr_pyramid", "_corr_pyramid_backward", "corr_lookup", "_corr_lookup_backward",
                 "corr_lookup_alt", "_corr_lookup_alt_backward", "_corr_lookup_fused", "_corr_lookup_fused_backward",
                 "_corr_block_backward"):
        assert hasattr(torch.ops.raft_msf, name), name


def test_loader_rejects_other_torch_version(tmp_path):
    """A stale build (recorded torch version != running torch) raises an ImportError with the fix."""
    import importlib.util

    origin = Path(importlib.util.find_spec("raft_msf._C").origin)
    stamp = origin.with_name("_C_torch_version.txt")
    if not stamp.is_file():
        pytest.skip("this build records no torch version")
    code = (
        "import sys, pathlib, torch\n"
        "torch.__version__ = '0.0.0-fake'\n"
        "try:\n"
        "    import raft_msf\n"
        "except ImportError as e:\n"
        "    print('IMPORT_ERROR', e); sys.exit(0)\n"
        "sys.exit(3)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "built against torch" in res.stdout and "0.0.0-fake" in res.stdout
    assert "pip install --no-build-isolation" in res.stdout


def _run_benchmark(script, *args, timeout=300):
    """Run benchmarks/<script> with args from the repository root; fail with its output if it fails."""
    root = Path(raft_msf.__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, str(root / "benchmarks" / script), *map(str, args)],
                         capture_output=True, text=True, timeout=timeout, cwd=root)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


@pytest.mark.slow
def test_benchmark_quick_runs(tmp_path):
    """benchmarks/corr_lookup.py --quick: its JSON holds every promised figure (each kernel copy this
    CPU runs among them), the memory case's output size follows from the config, and the printed
    table shows the JSON's numbers."""
    from raft_msf.ops import supported_cpu_capabilities

    out = _run_benchmark("corr_lookup.py", "--quick", "--out", tmp_path / "r.json")
    report = json.loads((tmp_path / "r.json").read_text())
    assert list(report["configs"]) == ["quick"]
    res = report["configs"]["quick"]
    cfg = res["config"]
    assert f"== quick: B{cfg['B']} C{cfg['C']} {cfg['H']}x{cfg['W']} L{cfg['L']} r{cfg['r']}" in out
    isas = list(supported_cpu_capabilities())
    assert report["meta"]["kernel_isas_supported"] == isas and report["meta"]["wall_s"] > 0
    timed = ["pyramid_raft", "pyramid_ours", "lookup_fwd_raft", "lookup_fwd_ours", "lookup_fwdbwd_raft",
             "lookup_fwdbwd_ours", "alt_fwd_ours", "alt_fwdbwd_ours",
             *(f"train_step_{k}" for k in ("raft", "dense", "fused", "per_lookup", "alt")),
             *(f"lookup_fwd_ours_{isa}" for isa in isas), *(f"lookup_fwdbwd_ours_{isa}" for isa in isas)]
    if report["meta"]["num_threads"] >= 2:
        timed += ["lookup_fwd_ours_1thread", "lookup_fwdbwd_ours_1thread"]
    for key in timed:
        assert res[key]["median_s"] > 0 and res[key]["iqr_s"] >= 0 and res[key]["runs"] >= 1, key
    for key in ("memory_allpairs", "memory_alt"):
        assert "error" not in res[key], res[key]
        assert res[key]["one_output_bytes"] == cfg["B"] * cfg["L"] * (2 * cfg["r"] + 1) ** 2 * cfg["H"] * cfg["W"] * 4
        assert res[key]["peak_rss_growth_bytes"] >= 0
    rows = {line[:44].strip(): line[44:].split() for line in out.splitlines() if line.endswith("x") and len(line) > 44}
    for label, key in (("pyramid build", "pyramid_ours"), ("lookup fwd", "lookup_fwd_ours"),
                       ("lookup fwd+bwd", "lookup_fwdbwd_ours"), ("train step: CorrBlock fused bwd (default)", "train_step_fused")):
        assert rows[label][1] == f"{res[key]['median_s'] * 1e3:.1f}", (label, rows[label], res[key])


@pytest.mark.slow
def test_model_ops_benchmark_quick_runs(tmp_path):
    out = _run_benchmark("model_ops.py", "--quick", "--out", tmp_path / "m.json")
    assert "channel_norm" in out and "fused kernel, channels-last mask" in out and "pure torch (training)" in out
    assert "at most" in out
    assert "InstanceNorm2d, channels-last" in out and "encoders (fnet x2 + cnet)" in out
    assert "channels-last, packed" in out and "image by image, packed" in out
    steal = json.loads((tmp_path / "m.json").read_text())["meta"]["cpu_steal_share"]
    assert steal is None or 0.0 <= steal <= 1.0  # None off Linux


@pytest.mark.slow
def test_model_runtime_benchmark_quick_runs_with_the_compiled_path(tmp_path):
    """benchmarks/model_runtime.py --quick: the kernel and torch.compile'd paths are checked against the
    release formulation before they are timed (the script fails otherwise), and the ratios are printed."""
    out = _run_benchmark("model_runtime.py", "--quick", "--threads", 2, "--paths", "kernel", "compiled", "release",
                         "--no-floor", "--out", tmp_path / "t.json", timeout=900)
    assert "kernel vs release formulation" in out and "compiled vs release formulation" in out
    report = json.loads((tmp_path / "t.json").read_text())
    compiled = [r for r in report["results"] if r["path"] == "compiled"]
    assert len(compiled) == 1 and compiled[0]["compile_s"] > 0 and compiled[0]["check_vs_release"]


@pytest.mark.slow
def test_model_runtime_benchmark_rounds_report_per_round_ratios(tmp_path):
    """--rounds repeats the sweep; each round's paths run back to back and give one ratio, the median is reported."""
    out = _run_benchmark("model_runtime.py", "--quick", "--threads", 1, "--rounds", 2, "--paths", "kernel", "release",
                         "--no-floor", "--out", tmp_path / "r.json", timeout=900)
    assert "(round 2 of 2)" in out and "over 2 rounds" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert sorted(r["round"] for r in report["results"]) == [0, 0, 1, 1]
    (ratio,) = report["ratios"]
    assert len(ratio["per_round"]) == 2 and min(ratio["per_round"]) <= ratio["speedup_vs_release"] <= max(ratio["per_round"])


@pytest.mark.slow
def test_model_runtime_benchmark_interleaved_rounds(tmp_path):
    """--interleave N: one process per size calls the paths in turn; a ratio per round, their median;
    each path checked against the release formulation first."""
    out = _run_benchmark("model_runtime.py", "--quick", "--threads", 1, "--interleave", 3, "--paths", "kernel", "final",
                         "release", "release_final", "--out", tmp_path / "i.json", timeout=900)
    assert "over 3 interleaved rounds" in out and "final vs release formulation, both upsampling only at the end" in out
    report = json.loads((tmp_path / "i.json").read_text())
    (result,) = report["results"]
    assert report["mode"] == "interleaved" and all(len(v) == 3 for v in result["times_s"].values())
    steal = report["metadata"]["cpu_steal_share"]
    assert steal is None or 0.0 <= steal <= 1.0
    like = [round(r / f, 3) for r, f in zip(result["times_s"]["release_final"], result["times_s"]["final"])]
    assert result["final_vs_release_final"]["ratio_per_round"] == pytest.approx(like, abs=2e-3)
    assert "final_vs_release_final" not in result["speedup_vs_release"]  # a ratio to release_final, kept apart
    (entry,) = [r for r in report["ratios"] if r.get("baseline") == "release_final"]
    assert entry["path"] == "final" and entry["speedup"] == result["final_vs_release_final"]["speedup"]
    assert result["check_vs_release"]["release_final"]["flow_epe_vs_release_px"] == 0  # its last estimate, bit for bit
    for path in ("kernel", "final"):
        per_round = result["ratio_per_round"][path]
        assert min(per_round) <= result["speedup_vs_release"][path] <= max(per_round)
        assert result["check_vs_release"][path]["flow_epe_vs_release_px"] <= 1e-3 * result["check_vs_release"][path][
            "flow_mean_magnitude_px"]
    # the compute floors (benchmarks/compute_floor.py): one per computation the paths run, each path a share of its own
    (floor,) = report["floors"]
    assert floor["size"] == result["size"] and set(floor["floors"]) == {"raft_msf", "raft_msf_final", "release",
                                                                          "release_final"}
    for kind, f in floor["floors"].items():
        assert f["recorded_conv_flops"] == pytest.approx(f["flops"]["by_op"]["convolution"], rel=1e-9)
        assert f["flops"]["total"] == pytest.approx(sum(f["flops"]["by_op"].values()), rel=1e-9)
        assert f["peak_floor_s"] == pytest.approx(f["flops"]["total"] / f["rates"]["peak_flop_per_s"], rel=1e-9)
    every, final = floor["floors"]["raft_msf"], floor["floors"]["raft_msf_final"]
    assert every["flops"]["total"] > final["flops"]["total"] and every["conv_calls"] > final["conv_calls"]
    for path in ("kernel", "final", "release", "release_final"):
        kind = {"kernel": "raft_msf", "final": "raft_msf_final"}.get(path, path)
        share = floor["share"][path]
        assert share["floor"] == kind
        assert share["share_of_peak_floor"] == pytest.approx(
            floor["floors"][kind]["peak_floor_s"] / result["median_s"][path], abs=1e-3)
        assert f"{path}: " in out and "of the float32 peak floor" in out
        # the share per round against the convolution probe timed in that round
        rates = result["probe_flop_per_s_per_round"]
        assert len(rates) == 3 and min(rates) > 0
        want = [floor["floors"][kind]["flops"]["total"] / r / t for r, t in zip(rates, result["times_s"][path])]
        assert share["share_of_round_probe_floor_per_round"] == pytest.approx(want, abs=2e-3)
        assert min(want) - 1e-3 <= share["share_of_round_probe_floor"] <= max(want) + 1e-3
    assert "of the floor at the probe timed in each round" in out
    root = Path(raft_msf.__file__).resolve().parents[1]
    bad = subprocess.run([sys.executable, str(root / "benchmarks" / "model_runtime.py"), "--quick", "--interleave", "2",
                          "--paths", "kernel"], capture_output=True, text=True, timeout=120, cwd=root)
    assert bad.returncode == 2 and "--interleave needs the release path" in bad.stderr


@pytest.mark.slow
def test_warp_ops_benchmark_quick_runs(tmp_path):
    """benchmarks/warp_ops.py --quick checks every case against the reference before timing it and
    records the CPU it ran on."""
    out = _run_benchmark("warp_ops.py", "--quick", "--out", tmp_path / "w.json")
    assert "bilinear_sample fwd+bwd C=9 (image+coords), spread points" in out
    report = json.loads((tmp_path / "w.json").read_text())
    assert report["metadata"]["cpu_model"] and report["metadata"]["kernel_isa"]
    assert {r["case"] for r in report["results"]} >= {"forward_splat fwd (ones)", "warp_by_scene_flow fwd+bwd C=3"}
    assert all(r["agreement"]["max_fraction_out_of_tolerance"] <= 1e-4 for r in report["results"])


def test_wheel_metadata_pins_the_torch_the_kernels_were_built_against():
    """pip install . must not resolve another torch than the build's (issue: a CUDA torch 2.14 for a
    2.13+cpu build); the metadata provider pins the build environment's torch exactly."""
    import importlib.metadata as md
    import importlib.util

    root = Path(__file__).resolve().parents[2]
    spec = importlib.util.spec_from_file_location("torch_pin", root / "build_support" / "torch_pin.py")
    torch_pin = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(torch_pin)
    deps = torch_pin.dynamic_metadata("dependencies", {"requires": ["numpy"]})
    assert deps == ["numpy", f"torch=={torch.__version__}"]
    with pytest.raises(RuntimeError, match="provides 'dependencies' only"):
        torch_pin.dynamic_metadata("version", {})
    # this (editable, --no-build-isolation) install was built against the running torch and says so
    stamp = Path(importlib.util.find_spec("raft_msf._C").origin).with_name("_C_torch_version.txt")
    pins = [r for r in md.requires("raft_msf") if r.replace(" ", "").startswith("torch")]
    assert pins == [f"torch=={torch.__version__}"]
    if stamp.is_file():
        assert stamp.read_text().strip() == torch.__version__


def test_benchmark_steal_share_reads_proc_stat(monkeypatch, tmp_path):
    """benchmarks/common.py: the steal share is the steal column's growth over the total's since the start."""
    root = Path(raft_msf.__file__).resolve().parents[1]
    monkeypatch.syspath_prepend(str(root / "benchmarks"))
    import common

    stat = tmp_path / "stat"
    real_open = open

    def fake_open(path, *args, **kwargs):
        return real_open(stat if path == "/proc/stat" else path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", fake_open)
    stat.write_text("cpu  100 0 50 800 10 0 5 35 0 0\ncpu0 1 2 3\n")
    assert common.cpu_jiffies() == (35, 1000)
    monkeypatch.setattr(common, "_START_JIFFIES", (35, 1000))
    stat.write_text("cpu  190 0 60 900 10 0 5 85 0 0\n")  # 250 more jiffies, 50 of them stolen
    assert common.steal_share_since_start() == 0.2
    stat.write_text("intr 1 2 3\n")
    assert common.cpu_jiffies() is None and common.steal_share_since_start() is None
