"""`--flip-convention` of raft-msf infer, eval and submit reaches the flip post-processing."""

import cv2
import numpy as np
import pytest

import raft_msf.eval.evaluator as evaluator_module
import raft_msf.eval.submission as submission_module
import raft_msf.inference as inference_module
from raft_msf.cli import main
from raft_msf.weights import save_weights
from tests.model._builders import tiny_model


@pytest.fixture
def weights(tmp_path):
    return str(save_weights(tiny_model().eval(), tmp_path / "weights"))


def _spy(monkeypatch, module, name, result=None):
    calls = []
    real = getattr(module, name)

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs) if result is None else result

    monkeypatch.setattr(module, name, spy)
    return calls


@pytest.mark.parametrize("convention", [None, "pixel", "release"])
def test_infer_passes_the_convention_to_predict(tmp_path, weights, monkeypatch, convention):
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), rng.integers(0, 255, (64, 128, 3), dtype=np.uint8))
    calls = _spy(monkeypatch, inference_module, "predict")
    argv = ["infer", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--weights", weights, "--size", "64", "128",
            "--fx", "100", "--fy", "100", "--cx", "63.5", "--cy", "31.5", "--flip-pp", "--out", str(tmp_path / "out")]
    assert main(argv + ([] if convention is None else ["--flip-convention", convention])) == 0
    assert [c["flip_convention"] for c in calls] == [convention or "pixel"]


@pytest.mark.parametrize("convention", ["pixel", "release"])
def test_eval_and_submit_pass_the_convention(tmp_path, weights, monkeypatch, convention):
    evals = _spy(monkeypatch, evaluator_module, "evaluate_kitti2015", result={"metrics": {}})
    subs = _spy(monkeypatch, submission_module, "write_submission", result={})
    assert main(["eval", "--root", str(tmp_path), "--weights", weights, "--flip-convention", convention]) == 0
    assert main(["submit", "--root", str(tmp_path), "--weights", weights, "--out", str(tmp_path / "sub"),
                 "--flip-convention", convention]) == 0
    assert [c["flip_convention"] for c in evals + subs] == [convention, convention]


def test_an_unknown_convention_is_refused(weights, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["eval", "--root", str(tmp_path), "--weights", weights, "--flip-convention", "centre"])
    assert "invalid choice: 'centre'" in capsys.readouterr().err
