"""TrainConfig: YAML round trip, overrides, clear errors for unknown keys and bad types."""

from __future__ import annotations

import pytest

from raft_msf.train.config import CONFIG_DIR, ConfigError, TrainConfig, load_train_config


@pytest.mark.parametrize("name", ["train_kitti_selfsup.yaml", "train_small_cpu.yaml"])
def test_shipped_configs_load_and_round_trip(tmp_path, name):
    cfg = load_train_config(CONFIG_DIR / name)
    path = tmp_path / "cfg.yaml"
    cfg.to_yaml(path)
    again = TrainConfig.from_yaml(path)
    assert again == cfg
    assert again.to_dict() == cfg.to_dict()


def test_paper_settings():
    cfg = load_train_config("train_kitti_selfsup.yaml")
    assert cfg.batch_size == 2 and cfg.optim.lr == 1e-4 and cfg.optim.betas == (0.9, 0.999)
    assert cfg.optim.grad_clip == 1.0 and cfg.mixed_precision != "none"
    assert cfg.model.iters == 10 and cfg.total_steps == 200_000 and cfg.optim.lr_gamma == 0.5
    # epochs [23, 39, 47, 54] of 62 at 3,225 steps per epoch (global batch 8)
    assert cfg.optim.milestones == [23 * 3225, 39 * 3225, 47 * 3225, 54 * 3225]


def test_overrides_apply_with_types():
    cfg = load_train_config(
        "train_small_cpu.yaml",
        ["optim.lr=2e-4", "total_steps=2e3", "data.crop_size=[64,192]", "model.iters=3", "optim.grad_clip=null",
         "loss.per_iteration_smooth_divisor=true", "mixed_precision=bf16"],
    )
    assert cfg.optim.lr == 2e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.total_steps == 2000 and isinstance(cfg.total_steps, int)
    assert cfg.data.crop_size == (64, 192)
    assert cfg.model.iters == 3
    assert cfg.optim.grad_clip is None
    assert cfg.loss.per_iteration_smooth_divisor is True
    assert cfg.mixed_precision == "bf16"


def test_model_file_override_then_field_override():
    cfg = load_train_config(None, ["model=model_small.yaml", "model.corr_radius=2"])
    assert cfg.model.feature_dim == 64 and cfg.model.corr_radius == 2


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.lrr=1", "unknown config key 'optim.lrr'"),
        ("nosuchkey=1", "unknown config key 'nosuchkey'"),
        ("model.feature_dimm=3", "unknown config key 'model.feature_dimm'"),
        ("batch_size=two", "batch_size: expected int"),
        ("optim.lr=fast", "optim.lr: expected float"),
        ("progress=3", "progress: expected bool"),
        ("mixed_precision=fp8", "mixed_precision: expected one of"),
        ("data.crop_size=[1,2,3]", "data.crop_size"),
        ("batch_size=0", "batch_size must be >= 1"),
        ("optim=3", "optim: expected OptimConfig"),
        ("total_steps", "not of the form key.sub=value"),
        ("batch_size.x=1", "batch_size is not a section"),
        ("model=nope.yaml", "model config file 'nope.yaml' not found"),
    ],
)
def test_override_errors_are_clear(override, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        load_train_config("train_small_cpu.yaml", [override])


def test_fp16_needs_cuda():
    cfg = load_train_config(None, ["mixed_precision=fp16"])
    with pytest.raises(ConfigError, match="fp16 needs a CUDA device"):
        cfg.check_device("cpu")
    cfg.check_device("cuda")
