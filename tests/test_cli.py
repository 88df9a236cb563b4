"""The ``raft-msf`` command end to end on generated data: every promised file, every bad-input message."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from raft_msf.cli import main
from raft_msf.data.calibration import write_calib_cam_to_cam
from raft_msf.data.kitti_png import read_disparity_png, read_flow_png
from raft_msf.model import RAFTMSF, RAFTMSFConfig
from raft_msf.weights import save_weights

TINY_MODEL = dict(feature_dim=32, hidden_dim=16, context_dim=16, encoder_dims=[16, 16, 32], corr_levels=2,
                  corr_radius=1, motion_corr_dims=[16, 16], motion_state_dims=[8, 8], motion_dim=32, head_dims=[8, 8],
                  mask_dim=16, disp_init_dim=8, iters=2)
SIZE = ["--size", "32", "96"]


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (40, 120, 3), dtype=np.uint8), (5, 5), 0)
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:06d}.png"), np.roll(base, 2 * i, axis=1))
    return folder


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    model = RAFTMSF.from_config(RAFTMSFConfig.from_dict(TINY_MODEL))
    return save_weights(model, tmp_path_factory.mktemp("weights") / "tiny")


MANUAL_K = ["--fx", "60", "--fy", "60", "--cx", "59.5", "--cy", "19.5"]


def test_infer_pair_writes_every_promised_file(images, weights, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["infer", str(images / "000000.png"), str(images / "000001.png"), "--weights", str(weights),
                 "--out", str(out), *SIZE, *MANUAL_K, "--threads", "1"])
    assert code == 0
    assert "ms" in capsys.readouterr().out
    disp, valid = read_disparity_png(out / "disp_0" / "000000.png")
    assert disp.shape == (40, 120) and valid.all()
    flow, flow_valid = read_flow_png(out / "flow" / "000000.png")
    assert flow.shape == (40, 120, 2) and flow_valid.all()
    assert np.load(out / "depth" / "000000.npy").shape == (40, 120)
    assert np.load(out / "scene_flow" / "000000.npy").shape == (40, 120, 3)
    np.testing.assert_allclose(np.load(out / "disparity" / "000000.npy"), disp, atol=1 / 256)
    _assert_pictures_show_the_outputs(out, images / "000000.png", images / "000001.png")


#: Largest colour difference (0-255) allowed where a picture is redrawn from a stored output that
#: was rounded: the optical flow PNG holds 1/64 px steps.
FLOW_PICTURE_TOL = 3


def _assert_pictures_show_the_outputs(out, path1, path2):
    """Each picture is the package's rendering of the outputs written next to it (the float .npy
    files exactly; the optical flow from its PNG, within its rounding), and the overview holds them."""
    from raft_msf import viz
    from raft_msf.data.kitti_png import read_image

    def picture(name):
        bgr = cv2.imread(str(out / "pictures" / f"000000_{name}.png"), cv2.IMREAD_COLOR)
        assert bgr is not None, name
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    panels = {
        "disparity": viz.disparity_to_color(np.load(out / "disparity" / "000000.npy")),
        "depth": viz.depth_to_color(np.load(out / "depth" / "000000.npy")),
        "optical flow": viz.flow_to_color(read_flow_png(out / "flow" / "000000.png")[0]),
        "scene flow": viz.scene_flow_to_color(np.load(out / "scene_flow" / "000000.npy")),
    }
    for title, expected in panels.items():
        got = picture(title.replace(" ", "_"))
        assert got.shape == expected.shape, title
        tol = FLOW_PICTURE_TOL if title == "optical flow" else 0
        assert int(np.abs(got.astype(int) - expected.astype(int)).max()) <= tol, title
    assert len({picture(t.replace(" ", "_")).tobytes() for t in panels}) == len(panels)  # four different pictures
    expected = viz.overview_image([("image 1", read_image(path1)), ("image 2", read_image(path2)), *panels.items()],
                                  columns=2)
    got = picture("overview")
    assert got.shape == expected.shape
    assert int(np.abs(got.astype(int) - expected.astype(int)).max()) <= FLOW_PICTURE_TOL


def test_infer_sequence_folder_with_calibration_file(images, weights, tmp_path):
    calib = tmp_path / "calib_cam_to_cam.txt"
    K = np.array([[60.0, 0, 59.5], [0, 60.0, 19.5], [0, 0, 1]])
    write_calib_cam_to_cam(calib, K, K, 0.54, (120, 40))
    out = tmp_path / "seq"
    assert main(["infer", str(images), "--weights", str(weights), "--calib", str(calib), "--out", str(out), *SIZE]) == 0
    assert sorted(p.name for p in (out / "disp_0").iterdir()) == ["000000.png", "000001.png"]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")  # torch's own imports
def test_infer_compiled_matches_eager(images, weights, tmp_path, monkeypatch):
    # --compile: inductor (its first call compiles); the same files, values within float tolerance
    import torch

    compiled_calls = []
    real_compile = torch.compile

    def spy(model, *args, **kwargs):
        compiled_calls.append(kwargs)
        return real_compile(model, *args, **kwargs)

    monkeypatch.setattr(torch, "compile", spy)
    outs = {}
    for name, extra in (("eager", []), ("compiled", ["--compile"])):
        outs[name] = tmp_path / name
        assert main(["infer", str(images), "--weights", str(weights), "--out", str(outs[name]), *SIZE, *MANUAL_K,
                     "--threads", "2", *extra]) == 0
        assert len(compiled_calls) == (name == "compiled")
    for kind in ("disparity", "depth", "scene_flow"):
        for frame in ("000000", "000001"):
            np.testing.assert_allclose(np.load(outs["compiled"] / kind / f"{frame}.npy"),
                                       np.load(outs["eager"] / kind / f"{frame}.npy"), rtol=1e-4, atol=1e-4)


def test_infer_without_weights_warns_loudly(images, tmp_path, capsys):
    config = tmp_path / "tiny.yaml"
    RAFTMSFConfig.from_dict(TINY_MODEL).to_yaml(config)
    code = main(["infer", str(images / "000000.png"), str(images / "000001.png"), "--model-config", str(config),
                 "--out", str(tmp_path / "o"), *SIZE, *MANUAL_K])
    assert code == 0
    assert "RANDOMLY INITIALISED" in capsys.readouterr().err


@pytest.mark.parametrize(
    "make_args, message",
    [
        (lambda d, w: [str(d / "missing.png"), str(d / "000001.png"), "--weights", str(w), *MANUAL_K], "missing.png"),
        (lambda d, w: [str(d / "000000.png"), str(d / "000001.png"), "--weights", str(w)], "missing calibration"),
        (lambda d, w: [str(d / "000000.png"), str(d / "000001.png"), "--weights", str(w), "--fx", "0", "--fy", "60",
                       "--cx", "1", "--cy", "1"], "focal lengths must be positive"),
        (lambda d, w: [str(d / "000000.png"), str(d / "small.png"), "--weights", str(w), *MANUAL_K], "small.png is 60x20"),
        (lambda d, w: [str(d / "000000.png"), str(d / "000001.png"), "--weights", str(d / "nope")], "no such file"),
        (lambda d, w: [str(d / "gray.png"), str(d / "000001.png"), "--weights", str(w), *MANUAL_K], "gray.png"),
    ],
)
def test_infer_bad_input_messages(images, weights, tmp_path, capsys, make_args, message):
    cv2.imwrite(str(images / "small.png"), np.zeros((20, 60, 3), np.uint8))
    cv2.imwrite(str(images / "gray.png"), np.zeros((40, 120), np.uint8))
    code = main(["infer", *make_args(images, weights), "--out", str(tmp_path / "o"), *SIZE])
    assert code == 2
    assert message in capsys.readouterr().err


def test_make_synthetic_and_score_gt_as_predictions(tmp_path, capsys):
    data = tmp_path / "synthetic"
    assert main(["make-synthetic", "--out", str(data), "--height", "32", "--width", "96", "--num-sequences", "1",
                 "--frames-per-sequence", "2", "--num-kitti2015-pairs", "2", "--num-cars", "1",
                 "--num-static-boxes", "1", "--supersample", "1"]) == 0
    training = data / "kitti2015" / "training"
    predictions = tmp_path / "predictions"
    for src, dst in (("disp_occ_0", "disp_0"), ("disp_occ_1", "disp_1"), ("flow_occ", "flow")):
        (predictions / dst).mkdir(parents=True)
        for f in (training / src).iterdir():
            (predictions / dst / f.name).write_bytes(f.read_bytes())
    result_json = tmp_path / "scores.json"
    assert main(["eval", "--predictions", str(predictions), "--root", str(data / "kitti2015"), "--json",
                 str(result_json)]) == 0
    metrics = json.loads(result_json.read_text())["metrics"]
    assert metrics["SF-all"] == 0.0 and metrics["D1-all"] == 0.0


def test_eval_compile_runs_the_compiled_model(weights, tmp_path, monkeypatch, capsys):
    # the evaluator's calls through a torch.compile'd model (dynamo with the eager backend here to
    # keep it quick; test_infer_compiled_matches_eager checks inductor's numbers): the same figures
    import torch

    data = tmp_path / "synthetic"
    assert main(["make-synthetic", "--out", str(data), "--height", "32", "--width", "96", "--num-sequences", "1",
                 "--frames-per-sequence", "2", "--num-kitti2015-pairs", "2", "--num-cars", "1",
                 "--num-static-boxes", "1", "--supersample", "1"]) == 0
    compiled_calls = []
    real_compile = torch.compile

    def spy(model, *args, **kwargs):
        compiled_calls.append(kwargs)
        return real_compile(model, backend="eager")

    monkeypatch.setattr(torch, "compile", spy)
    scores = {}
    for name, extra in (("eager", []), ("compiled", ["--compile"])):
        result = tmp_path / f"{name}.json"
        assert main(["eval", "--root", str(data / "kitti2015"), "--weights", str(weights), *SIZE, "--json", str(result),
                     *extra]) == 0
        assert len(compiled_calls) == (name == "compiled")
        scores[name] = json.loads(result.read_text())["metrics"]
    assert scores["compiled"].keys() == scores["eager"].keys()
    for key, value in scores["eager"].items():
        assert scores["compiled"][key] == pytest.approx(value, rel=1e-3, abs=1e-3), key
    assert main(["eval", "--predictions", str(tmp_path), "--root", str(data / "kitti2015"), "--compile"]) == 2
    assert "do not combine it with --compile" in capsys.readouterr().err


def test_make_synthetic_rejects_bad_option(tmp_path, capsys):
    assert main(["make-synthetic", "--out", str(tmp_path / "x"), "--height", "4"]) == 2
    assert "height and width must be >= 8" in capsys.readouterr().err


def test_train_reports_unknown_override(capsys):
    assert main(["train", "--config", "train_small_cpu.yaml", "no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err


def _assert_report_rows_score_their_models(report, out):
    """Each score row of the demo's report equals the KITTI 2015 protocol run again here on what the
    row names: the seeded untrained network, the constant baseline, the trained and the fine-tuned
    weights (the demo's protocol: its size and iterations, flip post-processing, one direction)."""
    import dataclasses

    import torch

    from raft_msf.data.kitti2015 import Kitti2015Dataset
    from raft_msf.eval.evaluator import evaluate_constant_baseline, evaluate_kitti2015
    from raft_msf.model import load_config
    from raft_msf.weights import load_weights

    cfg = report["config"]
    dataset = Kitti2015Dataset(out / "data" / "kitti2015")
    size = (cfg["height"], cfg["width"])

    def score(model):
        return evaluate_kitti2015(model, dataset, size=size, iters=cfg["iters"], flip_postprocess=True,
                                  bidirectional=False, progress=False)["metrics"]

    torch.manual_seed(cfg["seed"])
    untrained = RAFTMSF.from_config(dataclasses.replace(load_config(cfg["model"]), iters=cfg["iters"]))
    expected = {
        "untrained": score(untrained),
        "baseline": evaluate_constant_baseline(dataset, size=size, progress=False)["metrics"],
        "trained": score(load_weights(report["training"]["weights"])),
        "finetuned": score(load_weights(report["finetune"]["weights"])),
    }
    for row, metrics in expected.items():
        for key in ("D1-all", "D2-all", "Fl-all", "SF-all", "Fl-EPE", "abs_rel"):
            assert report[row][key] == pytest.approx(metrics[key], rel=1e-6, abs=1e-9), (row, key)
    assert report["untrained"]["Fl-EPE"] != report["trained"]["Fl-EPE"]  # the rows are of different models


@pytest.mark.slow
def test_demo_smoke(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out-dir", str(out), "--height", "64", "--width", "192", "--num-sequences", "1",
                 "--frames-per-sequence", "3", "--num-eval-pairs", "2", "--train-steps", "2", "--iters", "2",
                 "--threads", "2", "--finetune-pairs", "1", "--finetune-steps", "1"]) == 0
    report = json.loads((out / "report.json").read_text())
    _assert_report_rows_score_their_models(report, out)
    assert report["training"]["steps"] == 2 and report["finetune"]["steps"] == 1
    assert "update_block.sf_head" in report["training"]["gradients"]
    assert (out / "report.md").read_text().startswith("# raft_msf demo report")
    for name in ("overview.png", "loss_curve.png", "loss_terms.png"):
        assert (out / "pictures" / name).stat().st_size > 0
    assert any((out / "error_maps").iterdir())
    assert Path(report["training"]["weights"]).exists()


@pytest.mark.parametrize("flip", [False, True])
def test_infer_snapshot_is_packed_for_the_network_size(images, weights, tmp_path, monkeypatch, flip):
    import raft_msf.model as model_package

    calls = []
    real = model_package.optimize
    monkeypatch.setattr(model_package, "optimize", lambda m, *a, **kw: calls.append(kw) or real(m, *a, **kw))
    code = main(["infer", str(images / "000000.png"), str(images / "000001.png"), "--weights", str(weights),
                 "--out", str(tmp_path / "out"), *SIZE, *MANUAL_K, "--threads", "1"] + (["--flip-pp"] if flip else []))
    assert code == 0
    assert calls == [{"image_size": (32, 96), "batch_size": 2 if flip else 1}]  # the flipped pair in one batch
