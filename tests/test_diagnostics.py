"""The flow-learning diagnostics (issue 9): direct optimisation, supervised and self-supervised overfitting.

The pairs are rendered here by the synthetic generator (small, fast); the figures of the full-size
runs are in docs/flow_learning.md.
"""

import json

import pytest
import torch

from raft_msf import diagnostics
from raft_msf.cli import main
from raft_msf.data.synthetic import SyntheticConfig, make_synthetic
from raft_msf.model import load_config

#: A tiny model (fewer channels than 'small') for the learning test.
TINY = dict(feature_dim=32, hidden_dim=32, context_dim=32, encoder_dims=(16, 24, 32), motion_corr_dims=(48, 32),
            motion_state_dims=(16, 8), motion_dim=32, head_dims=(16, 8), mask_dim=32, disp_init_dim=16, iters=3)


@pytest.fixture(scope="module")
def pairs_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("diag")
    make_synthetic(root, SyntheticConfig(height=64, width=208, num_sequences=0, num_kitti2015_pairs=2, seed=3))
    return root / "kitti2015"


def test_flow_scores_of_the_gt_and_of_zero_motion(pairs_root):
    pairs = diagnostics.load_pairs(pairs_root, [0, 1])
    exact = diagnostics.flow_scores(pairs.flow, pairs)
    assert exact == {"Fl-all": 0.0, "Fl-EPE": 0.0}
    zero = diagnostics.flow_scores(torch.zeros_like(pairs.flow), pairs)
    assert zero["Fl-all"] > 30 and zero["Fl-EPE"] > 2  # forward ego-motion: most pixels move
    with pytest.raises(ValueError, match="GT's shape"):
        diagnostics.flow_scores(pairs.flow[:, :, :8], pairs)


def test_direct_optimisation_finds_the_motion(pairs_root):
    # Gradient descent on the training loss's image + 3-D smoothness terms (weight 200), with GT
    # depth and no network, recovers most of the motion: the loss signal is sound.
    pairs = diagnostics.load_pairs(pairs_root, [0])
    out = diagnostics.direct_optimisation(pairs, steps=60)
    assert out["before"] == pytest.approx(out["zero_motion"])
    assert out["after"]["Fl-EPE"] < 0.5 * out["zero_motion"]["Fl-EPE"]
    assert out["after"]["Fl-all"] < out["zero_motion"]["Fl-all"] - 20


def test_convex_upsampling_of_the_release_penalises_a_constant_scene_flow():
    # The measured cause of the collapse to zero motion: with zero padding (the release) the 3-D
    # smoothness of a constant scene flow (pure ego-translation) grows with |sf|, so the cheapest
    # way down is to shrink the motion; with replicate padding a constant field costs nothing.
    from raft_msf.losses.smoothness import edge_aware_smoothness
    from raft_msf.model import convex_upsample

    image = torch.rand(1, 3, 32, 48, dtype=torch.float64)
    mask = torch.randn(1, 576, 4, 6, dtype=torch.float64)
    sf = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1).repeat(1, 1, 4, 6)

    def smoothness(field, padding):
        return float(edge_aware_smoothness(convex_upsample(field, mask, 8, padding), image))

    assert smoothness(sf, "zeros") > 1e-3
    assert smoothness(2 * sf, "zeros") == pytest.approx(2 * smoothness(sf, "zeros"))
    assert smoothness(sf, "replicate") < 1e-12


def test_supervised_overfitting_learns_flow(pairs_root):
    pairs = diagnostics.load_pairs(pairs_root, [0])
    cfg = diagnostics.config_with(load_config("small"), **TINY)
    records = diagnostics.overfit(pairs, cfg, mode="supervised", steps=40, lr=1e-3, eval_every=40)
    assert records[-1]["Fl-EPE"] < 0.6 * records[0]["zero_motion"]["Fl-EPE"]


@pytest.mark.slow
def test_self_supervised_training_learns_flow(pairs_root):
    # The regression guard of issue 9: self-supervised training alone, with the CPU recipe's loss
    # (train_small_cpu.yaml), must learn the motion of the pairs it sees: its end-point error and
    # its outlier rate well below those of predicting no motion (a collapse to zero motion, the
    # failure of issue 9, fails both; halving the untrained network's 22 px would not). Measured
    # (issue 30): Fl-EPE 22.2 px -> 2.58 px and Fl-all 98.4 % -> 27.7 % in 100 steps; zero motion
    # 4.93 px and 58.3 %.
    from raft_msf.train.config import load_train_config

    recipe = load_train_config("train_small_cpu.yaml").loss
    loss_kwargs = {k: getattr(recipe, k) for k in ("smooth_reference_width", "sf_consistency_weight", "balance")}
    pairs = diagnostics.load_pairs(pairs_root, [0, 1])
    cfg = diagnostics.config_with(load_config("small"), **TINY)
    records = diagnostics.overfit(pairs, cfg, mode="selfsup", steps=100, lr=1e-3, eval_every=100,
                                  loss_kwargs=loss_kwargs)
    first, last = records[0], records[-1]
    assert last["Fl-EPE"] < 0.75 * first["zero_motion"]["Fl-EPE"]
    assert last["Fl-all"] < 0.75 * first["zero_motion"]["Fl-all"]


def test_diagnose_command(pairs_root, tmp_path, capsys):
    out = tmp_path / "direct.json"
    assert main(["diagnose", "direct", "--root", str(pairs_root), "--pairs", "0", "--steps", "3",
                 "--set", "smooth_weight=0", "--json", str(out)]) == 0
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert record["steps"] == 3 and json.loads(out.read_text())[0]["steps"] == 3
    assert main(["diagnose", "overfit", "--root", str(pairs_root), "--steps", "1", "--eval-every", "1",
                 "--set-model", "iters=1", "--set-model", "mask_init=default", "--set", "sf_smooth_weight=0"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [0, 1]
    assert main(["diagnose", "overfit", "--root", str(pairs_root), "--pairs", "0,1", "--batch-size", "1",
                 "--held-out", "1", "--steps", "1", "--set-model", "iters=1", "--mode", "supervised"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last["held_out"]) == {"Fl-all", "Fl-EPE"}
    assert main(["diagnose", "direct", "--root", str(pairs_root), "--pairs", "x"]) == 2
    assert main(["diagnose", "direct", "--root", str(pairs_root), "--set", "nokey"]) == 2
