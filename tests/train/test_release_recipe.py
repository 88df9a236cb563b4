"""train_kitti_release.yaml: the release's settings, its differences from the recommended recipe, and a run."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

from raft_msf.cli import main
from raft_msf.model import load_config
from raft_msf.train.config import CONFIG_DIR, TrainConfig, load_train_config
from raft_msf.weights import load_weights

from .conftest import HEIGHT, WIDTH

RELEASE = "train_kitti_release.yaml"
RECOMMENDED = "train_kitti_selfsup.yaml"
STEPS_PER_EPOCH = 25_801 // 8  # KITTI split, global batch 8 (4 processes x 2), drop_last
EPOCHS = 62
MILESTONE_EPOCHS = (23, 39, 47, 54)

# Every setting in which the recommended recipe (with its model) departs from the release's, as the
# README's "release vs recommended" table lists them. A new difference must be added there and here.
EXPECTED_DIFFERENCES = {
    "model.disp_init_grad": (True, False),
    "model.mask_init": ("bilinear", "default"),
    "model.upsample_padding": ("replicate", "zeros"),
    "model.first_lookup_raw_logit": (False, True),
    "loss.per_iteration_smooth_divisor": (False, True),
    "loss.stereo_shift": ("width", "width_minus_one"),
    "loss.out_of_image": ("exclude", "zero"),
    "loss.splat_rule": ("per_tap", "release"),
    "passes": ("batched", "per_direction"),
    "flip_convention": ("pixel", "release"),
    "augmentation.geometry": ("consistent", "release"),
    "ddp_find_unused_parameters": (False, True),
    "data.image_ext": ("auto", "jpg"),
    "data.split_file": ("train_files.txt", "kitti_train.txt"),
    "data.val_split_file": (None, "kitti_valid.txt"),
    "val_every": (0, STEPS_PER_EPOCH),
    "total_steps": (200_000, EPOCHS * STEPS_PER_EPOCH),
    # bookkeeping only
    "checkpoint_every": (5000, STEPS_PER_EPOCH),
    "output_dir": ("runs/kitti_selfsup", "runs/kitti_release"),
}


def _flat(data, prefix=""):
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def test_release_recipe_settings():
    cfg = load_train_config(RELEASE)
    assert cfg.model == load_config("release")
    loss = cfg.loss
    assert (loss.per_iteration_smooth_divisor, loss.stereo_shift, loss.out_of_image, loss.splat_rule) == (
        True, "width_minus_one", "zero", "release")
    assert (loss.ssim_weight, loss.disp_smooth_weight, loss.sf_points_weight, loss.sf_smooth_weight, loss.gamma) == (
        0.85, 0.1, 0.2, 200.0, 0.8)
    assert loss.balance == "max" and loss.sf_consistency_weight == 0 and loss.smooth_reference_width is None
    assert cfg.optim.lr == 1e-4 and cfg.optim.betas == (0.9, 0.999) and cfg.optim.eps == 1e-8
    assert cfg.optim.weight_decay == 0 and cfg.optim.grad_clip == 1.0 and cfg.optim.lr_gamma == 0.5
    assert cfg.optim.schedule == "multistep" and cfg.optim.warmup_steps == 0
    assert cfg.optim.milestones == [e * STEPS_PER_EPOCH for e in MILESTONE_EPOCHS]
    assert cfg.total_steps == EPOCHS * STEPS_PER_EPOCH
    assert (cfg.batch_size, cfg.grad_accum_steps, cfg.iters, cfg.mixed_precision) == (2, 1, 10, "fp16")
    assert cfg.passes == "per_direction" and cfg.ddp_find_unused_parameters
    a = cfg.augmentation
    assert (a.output_size, a.scale_range, a.max_translation, a.photometric_prob) == ((256, 832), (0.93, 1.0), 0.07, 0.5)
    assert (a.gamma_range, a.brightness_range, a.color_range) == ((0.8, 1.2), (0.5, 2.0), (0.8, 1.2))
    assert not a.photometric_per_sample and not a.exact_corners and a.geometry == "release"
    assert cfg.flip_convention == "release"
    assert cfg.data.crop_size == (370, 1224) and cfg.data.flip_prob == 0.5 and cfg.data.image_ext == "jpg"
    again = TrainConfig.from_yaml(_write(cfg))
    assert again == cfg


def _write(cfg):
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / "cfg.yaml"
    cfg.to_yaml(path)
    return path


def test_recommended_differs_from_the_release_only_where_listed():
    recommended = _flat(load_train_config(RECOMMENDED).to_dict())
    release = _flat(load_train_config(RELEASE).to_dict())
    assert set(recommended) == set(release)
    found = {k: (recommended[k], release[k]) for k in recommended if recommended[k] != release[k]}
    assert found == EXPECTED_DIFFERENCES


def test_shipped_release_yaml_is_in_the_config_dir():
    assert (CONFIG_DIR / RELEASE).is_file() and (CONFIG_DIR / "model_release.yaml").is_file()


# The release's model switches at a tiny size: sizes only, every behaviour switch stays the release's.
TINY_SIZES = [
    "model.feature_dim=32", "model.hidden_dim=32", "model.context_dim=32", "model.encoder_dims=[16,24,32]",
    "model.corr_levels=2", "model.corr_radius=2", "model.motion_corr_dims=[32,32]", "model.motion_state_dims=[16,16]",
    "model.motion_dim=32", "model.head_dims=[16,16]", "model.mask_dim=32", "model.disp_init_dim=16",
]


def test_release_recipe_trains_on_synthetic_raw(synthetic_root, tmp_path, capsys):
    """``raft-msf train --config train_kitti_release.yaml`` runs a few steps (float32 on the CPU)."""
    out = tmp_path / "release_run"
    split = synthetic_root / "raw" / "train_files.txt"
    steps = 2
    code = main([
        "train", "--config", RELEASE,
        f"data.root={synthetic_root / 'raw'}", f"data.split_file={split}", f"data.val_split_file={split}",
        "data.image_ext=auto", "data.crop_size=null", "data.num_workers=0", "data.val_max_batches=1",
        f"augmentation.output_size=[{HEIGHT},{WIDTH}]", *TINY_SIZES, "iters=2",
        f"total_steps={steps}", "optim.milestones=[1]", "checkpoint_every=1", "val_every=2", "log_every=1",
        "mixed_precision=none", "device=cpu", "num_threads=1", "progress=false", "tensorboard=false",
        f"output_dir={out}",
    ])
    assert code == 0, capsys.readouterr().err
    records = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    train = [r for r in records if r["kind"] == "train"]
    assert [r["step"] for r in train] == [1, 2] and all(torch.isfinite(torch.tensor(r["loss"])) for r in train)
    assert [r["lr"] for r in train] == [1e-4, 0.5e-4]  # the milestone halves the rate
    assert [r["step"] for r in records if r["kind"] == "val"] == [2]
    saved = load_train_config(out / "config.yaml")
    assert saved.loss.splat_rule == "release" and saved.passes == "per_direction"
    assert saved.flip_convention == "release" and saved.augmentation.geometry == "release"
    model = load_weights(out / "weights")
    release = load_config("release")
    for field in ("disp_init_grad", "mask_init", "upsample_padding", "first_lookup_raw_logit"):
        assert getattr(model.config, field) == getattr(release, field), field
    # per_direction: the context encoder's batch norm ran once per pass, four passes per step
    with safe_open(str(out / "weights" / "model.safetensors"), framework="pt") as f:
        assert int(f.get_tensor("cnet.norm1.num_batches_tracked")) == 4 * steps
    # the detached init head never trained (the release's disp_init_grad=False)
    first = torch.load(out / "checkpoints" / "step_00000001.pt", weights_only=True)["model"]
    assert torch.equal(first["disp_init_head.layers.0.weight"], model.state_dict()["disp_init_head.layers.0.weight"])
    assert not torch.equal(first["update_block.disp_head.0.weight"], model.state_dict()["update_block.disp_head.0.weight"])


@pytest.mark.parametrize("value", ["both", 1])
def test_passes_must_be_named(value):
    from raft_msf.train.config import ConfigError

    with pytest.raises(ConfigError, match="passes"):
        load_train_config(RELEASE, [f"passes={value}"])


def test_ddp_without_find_unused_parameters_is_a_clear_error():
    """The release's detached init head has no gradient: DDP needs find_unused_parameters (a 2-process gloo
    run of the release recipe with it off stops at step 2 with DDP's 'Expected to have finished reduction')."""
    from raft_msf.train import ConfigError, Trainer
    from raft_msf.train.distributed import DistInfo

    fake = DistInfo(rank=0, world_size=2, backend="gloo")
    with pytest.raises(ConfigError, match="ddp_find_unused_parameters=true"):
        Trainer(load_train_config(RELEASE, ["ddp_find_unused_parameters=false", "device=cpu", "mixed_precision=none"]), dist_info=fake)
    Trainer(load_train_config(RELEASE, ["device=cpu", "mixed_precision=none"]), dist_info=fake)  # as shipped: accepted
    Trainer(load_train_config(RECOMMENDED, ["device=cpu", "mixed_precision=none"]), dist_info=fake)  # trains the init head
