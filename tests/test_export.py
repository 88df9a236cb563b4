"""ONNX export (raft_msf.export, ``raft-msf export``): the graph runs in ONNX Runtime and OpenVINO as eager runs.

The equivalence tests export a seeded random model (non-trivial batch-norm statistics, so a batch
norm exported in the wrong mode would show) at 64x128 with batch 1 and run the graph at batch 1
and 2 on a rendered synthetic pair (the second sample a pair of noise images with other
intrinsics, whose flow leaves the map), against the eager model's ``final_only`` call on its
default (C++ kernel) path.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from raft_msf.cli import main
from raft_msf.data.synthetic import SyntheticConfig, make_scene, render_frame
from raft_msf.export import (DEFAULT_OPSET, INPUT_NAMES, MAX_OPSET, MIN_OPSET, OUTPUT_NAMES, OnnxModel, _ExportFormulation,
                             export_onnx, inverse_3x3)
from raft_msf.geometry import flip_intrinsics
from raft_msf.model import RAFTMSF, RAFTMSFConfig, load_config, optimize
from raft_msf.weights import save_weights

H, W = 64, 128
ITERS = 2
#: Agreement with eager asked by issue 28: 1e-4 px (disparity in pixels, optical flow) and 1e-4 m (scene flow).
PX_TOL = 1e-4
M_TOL = 1e-4
#: A network small enough to export in about a second (the fast tests), not a preset.
TINY = dict(feature_dim=16, hidden_dim=16, context_dim=16, encoder_dims=(8, 12, 16), corr_levels=2, corr_radius=1,
            motion_corr_dims=(16, 16), motion_state_dims=(8, 8), motion_dim=16, head_dims=(8, 8), mask_dim=16,
            disp_init_dim=8, iters=1)
TINY_SIZE = (32, 64)

needs_onnxruntime = pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None,
                                       reason="onnxruntime is not installed (pip install 'raft_msf[test]')")
#: The tracer's and exporter's notices in the tests that trace or export by hand (export_onnx silences its own).
_TRACE_NOTICES = ("ignore::torch.jit.TracerWarning", "ignore:.*torch.jit.trace. is deprecated:DeprecationWarning",
                  "ignore:.*legacy TorchScript-based ONNX export:DeprecationWarning",
                  "ignore:The feature will be removed:DeprecationWarning")


def _quiet_trace(test):
    for notice in _TRACE_NOTICES:
        test = pytest.mark.filterwarnings(notice)(test)
    return test


needs_onnx = pytest.mark.skipif(importlib.util.find_spec("onnx") is None,
                                reason="onnx is not installed (pip install 'raft_msf[test]')")


def _model(config: RAFTMSFConfig, seed: int = 0) -> RAFTMSF:
    """A seeded random model in eval mode, its batch norms' running statistics away from (0, 1)."""
    torch.manual_seed(seed)
    model = RAFTMSF.from_config(config)
    g = torch.Generator().manual_seed(seed)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.copy_(torch.randn(module.running_mean.shape, generator=g) * 0.5)
            module.running_var.copy_(torch.rand(module.running_var.shape, generator=g) + 0.5)
    return model.eval()


@functools.lru_cache(maxsize=None)
def _rendered(height: int, width: int):
    scene = make_scene(SyntheticConfig(height=height, width=width, num_cars=2, num_static_boxes=2), "kitti2015", 0)
    images = [torch.from_numpy(render_frame(scene, f, supersample=1)).permute(2, 0, 1)[None].float() / 255 for f in (0, 1)]
    return images[0], images[1], torch.from_numpy(scene.K).float()[None]


def _pair(batch: int, size=(H, W)):
    """A rendered synthetic pair (1, 3, H, W) in [0, 1] with its K; batch 2 adds a pair of uniform noise
    images with the mirrored K, whose flow leaves the map (the lookups' and sampling's border cases)."""
    image1, image2, K = _rendered(*size)
    if batch == 2:
        g = torch.Generator().manual_seed(0)
        image1, image2 = (torch.cat([x, torch.rand(x.shape, generator=g)]) for x in (image1, image2))
        K = torch.cat([K, flip_intrinsics(K, size[1])])
    return image1, image2, K


def _assert_matches_eager(model: RAFTMSF, runner, batch: int, iters: int = ITERS, size=(H, W)) -> None:
    image1, image2, K = _pair(batch, size)
    with torch.no_grad():
        out = model(image1, image2, K, iters=iters, final_only=True)
    disp, sf, flow = runner(image1, image2, K)
    width = size[1]
    assert disp.shape == (batch, 1, *size) and sf.shape == (batch, 3, *size) and flow.shape == (batch, 2, *size)
    assert float(out.flow[-1].abs().max()) > 0.1  # a non-trivial estimate
    assert np.abs(disp - out.disp[-1].numpy()).max() * width <= PX_TOL
    assert np.abs(sf - out.sf[-1].numpy()).max() <= M_TOL
    assert np.abs(flow - out.flow[-1].numpy()).max() <= PX_TOL


@pytest.fixture(scope="module", params=["small", "release"])
def exported(request, tmp_path_factory):
    """(model, its ONNX file exported at batch 1, 64x128, ITERS iterations) for the small and the release preset."""
    if importlib.util.find_spec("onnx") is None:
        pytest.skip("onnx is not installed (pip install 'raft_msf[test]')")
    model = _model(load_config(request.param))
    path = export_onnx(model, tmp_path_factory.mktemp("onnx") / f"{request.param}.onnx", size=(H, W), iters=ITERS)
    return model, path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(tiny model, its ONNX file at TINY_SIZE, 1 iteration)."""
    if importlib.util.find_spec("onnx") is None:
        pytest.skip("onnx is not installed (pip install 'raft_msf[test]')")
    model = _model(RAFTMSFConfig(**TINY))
    return model, export_onnx(model, tmp_path_factory.mktemp("tiny") / "tiny.onnx", size=TINY_SIZE)


# ---- the closed-form inverse -------------------------------------------------------------------
def test_inverse_3x3_equals_the_matrix_inverse():
    g = torch.Generator().manual_seed(0)
    general = torch.randn(16, 3, 3, generator=g, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    _, _, K = _pair(2)
    for matrix in (general, K.double(), general[0]):
        torch.testing.assert_close(inverse_3x3(matrix), torch.linalg.inv(matrix), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match=r"matrix must be a \(\.\.\., 3, 3\) tensor, got shape \(2, 4, 4\)"):
        inverse_3x3(torch.eye(4).expand(2, 4, 4))


@_quiet_trace
def test_closed_form_solve_replaces_linalg_solve_in_a_trace():
    """Under the mode a traced torch.linalg.solve with 3x3 matrices records no linalg_solve (ONNX has none),
    and gives the solve's values; other sizes pass through."""
    _, _, K = _pair(2)
    rhs = torch.randn(2, 3, 40)

    def solve(A, B):
        return torch.linalg.solve(A, B)

    with _ExportFormulation():
        traced = torch.jit.trace(solve, (K, rhs))
        big = torch.linalg.solve(torch.eye(4)[None] * 2, torch.ones(1, 4, 1))
    assert "linalg_solve" not in str(traced.graph)
    torch.testing.assert_close(traced(K, rhs), torch.linalg.solve(K, rhs), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(big, torch.full((1, 4, 1), 0.5))
    assert "linalg_solve" in str(torch.jit.trace(solve, (K, rhs)).graph)  # without the mode it is there


@_quiet_trace
def test_export_formulation_writes_isfinite_as_a_comparison():
    """isfinite runs as |x| < inf under the mode (no isinf/isnan in the trace), with the same values."""
    x = torch.tensor([0.0, -1.5, float("inf"), -float("inf"), float("nan"), 3e38])

    def finite(t):
        return torch.isfinite(t) & t.isfinite()

    with _ExportFormulation():
        traced = torch.jit.trace(finite, (x,))
    assert not any(word in str(traced.graph) for word in ("isfinite", "isinf", "isnan"))
    assert traced(x).tolist() == [True, True, False, False, False, True]


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="openvino is not installed (pip install openvino)")
@_quiet_trace
def test_reference_lookup_exported_under_the_formulation_runs_right_in_openvino(tmp_path):
    """OpenVINO 2026.5 miscomputed this lookup (errors of 2.6 in correlation values of about 1) as the
    exporter writes torch.isfinite; written as |x| < inf it agrees."""
    import openvino

    from raft_msf.ops import reference

    class Lookup(torch.nn.Module):
        def forward(self, coords, level):
            return reference.corr_lookup([level], coords, 1)

    g = torch.Generator().manual_seed(0)
    h, w = 4, 8
    (level,) = reference.corr_pyramid(torch.randn(1, 8, h, w, generator=g), torch.randn(1, 8, h, w, generator=g), 1)
    coords = torch.rand(1, 2, h, w, generator=g) * torch.tensor([w + 2.0, h + 2.0]).view(1, 2, 1, 1) - 1
    with _ExportFormulation():
        torch.onnx.export(Lookup(), (coords, level), str(tmp_path / "lookup.onnx"), dynamo=False, opset_version=DEFAULT_OPSET,
                          input_names=["coords", "level"])
    compiled = openvino.Core().compile_model(str(tmp_path / "lookup.onnx"), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    got = compiled({"coords": coords.numpy(), "level": level.numpy()})[compiled.output(0)]
    assert np.abs(got - Lookup()(coords, level).numpy()).max() <= 1e-5


# ---- the graph -----------------------------------------------------------------------------------
@needs_onnx
def test_tiny_graph_standard_operators_names_and_dynamic_batch(tiny):
    """Standard operators only; inputs and outputs named as documented, the batch dynamic and H, W fixed;
    the model's modes are as before the export."""
    import onnx

    model, path = tiny
    proto = onnx.load(str(path))
    assert {node.domain for node in proto.graph.node} <= {"", "ai.onnx"}
    assert not [node.op_type for node in proto.graph.node if "raft_msf" in node.op_type.lower()]
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [DEFAULT_OPSET]

    def dims(value):
        return [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]

    h, w = TINY_SIZE
    assert [(v.name, dims(v)) for v in proto.graph.input] == [
        ("image1", ["batch", 3, h, w]), ("image2", ["batch", 3, h, w]), ("K", ["batch", 3, 3])]
    assert [v.name for v in proto.graph.output] == list(OUTPUT_NAMES)
    assert [dims(v)[0] for v in proto.graph.output] == ["batch"] * 3
    assert not any(m.training for m in model.modules())


@needs_onnxruntime
def test_tiny_graph_equals_eager_in_onnxruntime_at_batch_1_and_2(tiny):
    model, path = tiny
    runner = OnnxModel(path, "onnxruntime", threads=1)
    for batch in (1, 2):
        _assert_matches_eager(model, runner, batch, iters=TINY["iters"], size=TINY_SIZE)


@pytest.mark.slow  # a second export of the tiny model (about 3-8 s on 2 shared cores)
@needs_onnxruntime
def test_static_batch_graph_takes_batch_1_only(tmp_path):
    import onnx

    model = _model(RAFTMSFConfig(**TINY))
    path = export_onnx(model, tmp_path / "static.onnx", size=TINY_SIZE, dynamic_batch=False, opset=MIN_OPSET)
    proto = onnx.load(str(path))
    assert [d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim] == [1, 3, *TINY_SIZE]
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [MIN_OPSET]
    _assert_matches_eager(model, OnnxModel(path), 1, iters=TINY["iters"], size=TINY_SIZE)


@pytest.mark.slow  # two exports of about 10 s (small) and 20 s (release) on 2 cores
@needs_onnxruntime
def test_preset_graph_equals_eager_in_onnxruntime_at_batch_1_and_2(exported):
    model, path = exported
    runner = OnnxModel(path, "onnxruntime")
    for batch in (1, 2):
        _assert_matches_eager(model, runner, batch)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="openvino is not installed (pip install openvino)")
def test_preset_graph_equals_eager_in_openvino(exported):
    model, path = exported
    runner = OnnxModel(path, "openvino")
    for batch in (1, 2):
        _assert_matches_eager(model, runner, batch)


# ---- the command ---------------------------------------------------------------------------------
@pytest.mark.slow  # an export with 2 iterations (about 5-10 s on 2 shared cores)
@needs_onnxruntime
def test_cli_export_end_to_end(tmp_path, capsys):
    model = _model(RAFTMSFConfig(**TINY))
    weights = save_weights(model, tmp_path / "weights")
    out = tmp_path / "deploy" / "tiny.onnx"
    h, w = TINY_SIZE
    assert main(["export", "--weights", str(weights), "--onnx", str(out), "--size", str(h), str(w), "--iters", "2",
                 "--opset", "18"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and f"fixed {h}x{w} and 2 iterations, dynamic batch" in printed
    assert "opset 18" in printed
    _assert_matches_eager(model, OnnxModel(out), 2, iters=2, size=TINY_SIZE)
    assert sorted(p.name for p in out.parent.iterdir()) == ["tiny.onnx"]  # no temporary file left


def test_cli_export_errors(tmp_path, capsys):
    assert main(["export", "--weights", str(tmp_path / "none"), "--onnx", str(tmp_path / "m.onnx")]) == 2
    assert "--weights" in capsys.readouterr().err
    weights = save_weights(_model(RAFTMSFConfig(**TINY)), tmp_path / "weights")
    assert main(["export", "--weights", str(weights), "--onnx", str(tmp_path / "m.onnx"), "--size", "60", "128"]) == 2
    assert "size must be (height, width) with positive multiples of 8, got (60, 128)" in capsys.readouterr().err
    assert main(["export", "--weights", str(weights), "--onnx", str(tmp_path / "m.onnx"), "--opset", "9"]) == 2
    assert f"opset must be in [{MIN_OPSET}, {MAX_OPSET}], got 9" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


# ---- what cannot be exported ---------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    (dict(opset=MIN_OPSET - 1), rf"opset must be in \[{MIN_OPSET}, {MAX_OPSET}\], got {MIN_OPSET - 1}"),
    (dict(opset=MAX_OPSET + 1), rf"opset must be in \[{MIN_OPSET}, {MAX_OPSET}\], got {MAX_OPSET + 1}"),
    (dict(opset=17.0), r"opset must be an int, got float 17.0"),
    (dict(size=(64, 100)), r"size must be \(height, width\) with positive multiples of 8, got \(64, 100\)"),
    (dict(size=(0, 128)), r"size must be \(height, width\) with positive multiples of 8, got \(0, 128\)"),
    (dict(size=64), r"size must be \(height, width\), got 64"),
    (dict(iters=0), r"iters must be >= 1, got 0"),
    (dict(iters=True), r"iters must be an int, got bool True"),
    (dict(dynamic_batch="yes"), r"dynamic_batch must be a bool, got str"),
])
def test_export_rejects_bad_arguments(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        export_onnx(_model(RAFTMSFConfig(**TINY)), tmp_path / "m.onnx", **{"size": TINY_SIZE, **kwargs})
    assert not list(tmp_path.iterdir())


def test_export_rejects_models_it_cannot_export(tmp_path):
    model = _model(RAFTMSFConfig(**TINY))
    model.update_block.train()
    with pytest.raises(ValueError, match=r"model must be in eval mode \(call model.eval\(\)\).*update_block"):
        export_onnx(model, tmp_path / "m.onnx", size=TINY_SIZE)
    with pytest.raises(ValueError, match="model must have mixed_precision=False"):
        export_onnx(_model(RAFTMSFConfig(**{**TINY, "mixed_precision": True})), tmp_path / "m.onnx", size=TINY_SIZE)
    with pytest.raises(TypeError, match="model must be a raft_msf.model.RAFTMSF, got Linear"):
        export_onnx(torch.nn.Linear(2, 2), tmp_path / "m.onnx", size=TINY_SIZE)
    with pytest.raises(TypeError, match=r"not its optimize\(\) snapshot"):
        export_onnx(optimize(_model(RAFTMSFConfig(**TINY))), tmp_path / "m.onnx", size=TINY_SIZE)
    assert not list(tmp_path.iterdir())


def test_export_without_onnx_says_what_to_install(tmp_path, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a))
    with pytest.raises(ModuleNotFoundError, match=r"needs the onnx package.*pip install 'raft_msf\[export\]'"):
        export_onnx(_model(RAFTMSFConfig(**TINY)), tmp_path / "m.onnx", size=TINY_SIZE)
    assert not list(tmp_path.iterdir())


@needs_onnx
def test_failed_export_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "m.onnx"
    target.write_bytes(b"old")

    def broken(model, args, f, **kwargs):
        Path(f).write_bytes(b"partial")
        raise RuntimeError("exporter failed")

    monkeypatch.setattr(torch.onnx, "export", broken)
    with pytest.raises(RuntimeError, match="exporter failed"):
        export_onnx(_model(RAFTMSFConfig(**TINY)), target, size=TINY_SIZE)
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["m.onnx"]


def test_onnx_model_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match=r"runtime must be one of \('onnxruntime', 'openvino'\), got 'tensorrt'"):
        OnnxModel(tmp_path / "m.onnx", "tensorrt")
    with pytest.raises(FileNotFoundError, match="no ONNX file at"):
        OnnxModel(tmp_path / "m.onnx")
    assert INPUT_NAMES == ("image1", "image2", "K")


# ---- benchmarks/model_runtime.py: the ONNX rows ------------------------------------------------
def _model_runtime(*args, timeout=900):
    root = Path(__file__).resolve().parents[1]
    return subprocess.run([sys.executable, str(root / "benchmarks" / "model_runtime.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=root)


@pytest.mark.slow
@needs_onnxruntime
@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="openvino is not installed (pip install openvino)")
def test_model_runtime_benchmark_times_the_onnx_graph_beside_eager(tmp_path):
    """--paths ... onnxruntime openvino: the exported graph runs in each runtime, checked against the
    release formulation like every path, and gets a ratio per round to the eager "final" call."""
    res = _model_runtime("--quick", "--threads", 1, "--interleave", 2, "--paths", "final", "snapshot_final", "release",
                         "onnxruntime", "openvino", "--no-floor", "--out", tmp_path / "o.json")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "onnxruntime vs eager final (both the final iteration only)" in res.stdout
    report = json.loads((tmp_path / "o.json").read_text())
    (result,) = report["results"]
    assert result["onnx"]["export_s"] > 0 and set(result["onnx"]["versions"]) == {"onnxruntime", "openvino"}
    assert report["metadata"]["cpu_model"]
    for path in ("onnxruntime", "openvino"):
        check = result["check_vs_release"][path]
        assert check["flow_epe_vs_release_px"] <= 1e-3 * check["flow_mean_magnitude_px"]
        per_round = [round(f / t, 3) for f, t in zip(result["times_s"]["final"], result["times_s"][path])]
        assert result["vs_final"][path]["ratio_per_round"] == pytest.approx(per_round, abs=2e-3)
        (entry,) = [r for r in report["ratios"] if r["path"] == path and r.get("baseline") == "final"]
        assert entry["speedup"] == result["vs_final"][path]["speedup"]
        # what predict() runs against the runtime: the issue-29 ratio, per round
        per_round = [round(o / t, 3) for o, t in zip(result["times_s"][path], result["times_s"]["snapshot_final"])]
        assert result["snapshot_final_vs_onnx"][path]["ratio_per_round"] == pytest.approx(per_round, abs=2e-3)
        assert f"snapshot_final (what predict runs) vs {path}: median" in res.stdout
    assert report["malloc"] == "keep"


def test_model_runtime_onnx_paths_need_interleave(capsys, monkeypatch):
    monkeypatch.setattr(sys, "path", list(sys.path))  # the script puts benchmarks/ on it
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("model_runtime", root / "benchmarks" / "model_runtime.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--quick", "--paths", "release", "onnxruntime"])
    assert exit_info.value.code == 2
    assert "the onnxruntime and openvino paths need --interleave" in capsys.readouterr().err
