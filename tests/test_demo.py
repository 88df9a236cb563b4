"""Demo options, presets and report pieces (the end-to-end smoke run is in test_cli.py)."""

import numpy as np
import pytest

from raft_msf import demo as demo_pkg
from raft_msf.cli import main
from raft_msf.demo import DEMO_PRESETS, DemoConfig, demo_config
from raft_msf.demo.report import CURVE_SIZE, TERM_CURVES, format_report, gradient_summary, term_curves


def test_presets_and_explicit_options():
    assert demo_config() == DemoConfig()
    long = demo_config("long")
    for name, value in DEMO_PRESETS["long"].items():
        assert getattr(long, name) == value
    assert long.preset == "long"
    mixed = demo_config("long", train_steps=7, num_sequences=3)
    assert mixed.train_steps == 7 and mixed.num_sequences == 3 and mixed.preset == "long"
    with pytest.raises(ValueError, match="preset"):
        demo_config("huge")
    with pytest.raises(ValueError, match="unknown demo option"):
        demo_config(steps=3)
    with pytest.raises(ValueError, match="key.sub=value"):
        DemoConfig(train_overrides=("loss.sf_smooth_weight",))
    with pytest.raises(ValueError, match="finetune_pairs"):
        DemoConfig(finetune_pairs=-1)


def test_cli_passes_preset_options_and_overrides(monkeypatch):
    seen = {}
    monkeypatch.setattr(demo_pkg, "run_demo", lambda config: seen.setdefault("config", config))
    assert main(["demo", "--preset", "long", "--train-steps", "5", "--set", "loss.sf_smooth_weight=10",
                 "--set", "model.mask_init=default", "--finetune-pairs", "2"]) == 0
    config = seen["config"]
    assert config.preset == "long" and config.train_steps == 5 and config.finetune_pairs == 2
    assert config.num_sequences == DemoConfig().num_sequences  # the long preset keeps the default drives
    assert config.train_overrides == ("loss.sf_smooth_weight=10", "model.mask_init=default")
    assert main(["demo", "--set", "no_equals_sign"]) == 2


def _records(n=20):
    return [{"kind": "train", "step": 10 * (i + 1), "disp": 1.0 / (i + 1), "sf_image": 0.5, "sf_points": 0.2,
             "sf_smooth": 1e-3, "grad_norm.fnet": float(i), "grad_norm.update_block.sf_head": 2.0} for i in range(n)]


def test_term_curves_and_gradient_summary():
    picture = term_curves(_records())
    assert picture.shape == (CURVE_SIZE[1] * len(TERM_CURVES), CURVE_SIZE[0], 3) and picture.dtype == np.uint8
    assert (picture < 255).any()
    summary = gradient_summary(_records())
    assert summary["fnet"] == (0.5, 18.5)  # mean of the first / last two of 20 records
    assert summary["update_block.sf_head"] == (2.0, 2.0)
    assert gradient_summary([]) == {}


def test_report_lists_every_row_and_the_training_facts():
    metrics = {"D1-all": 10.0, "D2-all": 20.0, "Fl-all": 30.0, "SF-all": 40.0, "Fl-EPE": 3.0}
    config = {**DemoConfig(finetune_pairs=2).__dict__}
    report = {
        "config": config, "data": {"train_pairs": 10, "eval_pairs": 4, "reused": False},
        "untrained": metrics, "baseline": metrics, "trained": metrics, "finetuned": metrics,
        "training": {"steps": 5, "first_loss": 2.0, "final_loss": 1.0, "overrides": ["loss.sf_smooth_weight=10"],
                     "gradients": {"fnet": (1.0, 0.5)}},
        "finetune": {"steps": 3, "final_loss": 0.7},
        "threads": 2, "pictures": ["overview.png"],
        "seconds": {"data": 1, "eval_before": 2, "train": 3, "eval_after": 4, "finetune": 5, "eval_finetuned": 6,
                    "total": 21},
    }
    text = format_report(report)
    for needle in ("untrained network", "trivial baseline", "trained network (self-supervised)",
                   "fine-tuned (2 labelled pairs)", "loss.sf_smooth_weight=10", "| fnet | 1 | 0.5 |",
                   "Fine-tuning: 3 steps", "loss_terms.png", "fine-tuning 5.0 s"):
        assert needle in text, needle
