"""The training side of the release's flip convention and passes: the dataset flip, the loss's flipped
right-view passes and fine-tuning's flipped-left pass (``flip_convention``), and fine-tuning's
``passes: per_direction``. A recording model stands in for RAFT-MSF: what matters is which calls are
made, with which batch and which intrinsics."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from torch import nn

from raft_msf.train.config import ConfigError, TrainConfig, load_train_config

B, N_GT, H, W = 2, 1, 16, 32
GT_H, GT_W = 20, 40


class _Recorder(nn.Module):
    """forward / forward_bidirectional with the RAFTMSF interface; records (kind, batch, K) per call."""

    def __init__(self):
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(0.01))
        self.calls = []

    def _out(self, img):
        disp = 0.05 + self.gain * img.mean(1, keepdim=True)
        sf = self.gain * img
        return SimpleNamespace(disp=[disp, disp * 1.01], sf=[sf, sf * 1.01])

    def forward(self, img1, img2, K, *, iters=None, final_only=False):
        self.calls.append(("single", img1.shape[0], K.detach().clone()))
        return self._out(img1)

    def forward_bidirectional(self, img1, img2, K, K2=None, *, iters=None, final_only=False):
        self.calls.append(("both", img1.shape[0], K.detach().clone()))
        return self._out(img1), self._out(img2)


def _K(b, cx):
    K = torch.tensor([[30.0, 0.0, cx], [0.0, 30.0, 7.5], [0.0, 0.0, 1.0]])
    return K.expand(b, 3, 3).clone()


def _batch():
    g = torch.Generator().manual_seed(0)
    batch = {k: torch.rand(B, 3, H, W, generator=g) for k in ("l1", "l2", "r1", "r2")}
    batch["K_l"], batch["K_r"] = _K(B, 15.25), _K(B, 16.0)
    return batch


def _finetune_batch():
    batch = _batch()
    g = torch.Generator().manual_seed(1)
    batch["num_gt"] = N_GT
    batch["K_gt"] = _K(N_GT, 19.5)
    valid = torch.ones(N_GT, 1, GT_H, GT_W, dtype=torch.bool)
    batch["targets"] = {
        "disp1": torch.rand(N_GT, 1, GT_H, GT_W, generator=g) * 5, "disp1_valid": valid,
        "disp2": torch.rand(N_GT, 1, GT_H, GT_W, generator=g) * 5, "disp2_valid": valid.clone(),
        "flow": torch.rand(N_GT, 2, GT_H, GT_W, generator=g), "flow_valid": valid.clone(),
    }
    return batch


def _mirror(K, offset):
    out = K.clone()
    out[:, 0, 2] = offset - K[:, 0, 2]
    return out


def _config(*overrides):
    return load_train_config(None, ["device=cpu", "mixed_precision=none", "num_threads=1", *overrides])


def test_flip_convention_field_default_and_validation():
    assert TrainConfig().flip_convention == "pixel"
    cfg = _config("flip_convention=release")
    assert TrainConfig.from_dict(cfg.to_dict()).flip_convention == "release"
    with pytest.raises(ConfigError, match="flip_convention"):
        _config("flip_convention=W")


def test_augmentation_geometry_field_default_and_validation():
    assert TrainConfig().augmentation.geometry == "consistent"
    assert _config("augmentation.geometry=release").augmentation.geometry == "release"
    with pytest.raises(ConfigError, match="augmentation.geometry"):
        _config("augmentation.geometry=exact")
    with pytest.raises(ConfigError, match="exact_corners"):
        _config("augmentation.geometry=release", "augmentation.exact_corners=true")


@pytest.mark.parametrize("geometry", ["consistent", "release"])
def test_trainer_builds_the_augmentation_geometry(geometry):
    from raft_msf.train import Trainer

    assert Trainer(_config(f"augmentation.geometry={geometry}")).build_augmentation().geometry == geometry


@pytest.mark.parametrize("convention, mirror", [("pixel", W - 1), ("release", W)])
def test_training_passes_flip_the_right_views_with_the_convention(convention, mirror):
    from raft_msf.losses import SelfSupSceneFlowLoss
    from raft_msf.train import Trainer

    trainer = Trainer(_config(f"flip_convention={convention}"))
    model, batch = _Recorder(), _batch()
    trainer.compute_loss(model, SelfSupSceneFlowLoss(), batch)
    assert [c[0] for c in model.calls] == ["both", "both"]
    assert torch.equal(model.calls[0][2], batch["K_l"])
    assert torch.equal(model.calls[1][2], _mirror(batch["K_r"], mirror))


@pytest.mark.parametrize("convention", ["pixel", "release"])
def test_trainer_gives_the_dataset_its_flip_convention(synthetic_root, convention):
    from raft_msf.train import Trainer

    raw = synthetic_root / "raw"
    trainer = Trainer(_config(f"flip_convention={convention}"))
    assert trainer.build_raw_dataset(str(raw / "train_files.txt"), str(raw), train=True).flip_convention == convention


def _finetune_trainer(*overrides):
    from raft_msf.train.finetune import FinetuneTrainer

    return FinetuneTrainer(_config("finetune.kitti2015_root=unused", *overrides))


@pytest.mark.parametrize("convention, mirror", [("pixel", W - 1), ("release", W)])
def test_finetune_batched_passes_and_flip_convention(convention, mirror):
    trainer = _finetune_trainer(f"flip_convention={convention}")
    model, batch = _Recorder(), _finetune_batch()
    total, terms, _ = trainer.compute_loss(model, trainer.build_loss(), batch)
    assert torch.isfinite(total) and "unsup_disp" in terms
    # left pair, flipped right pair (no grad), flipped left GT pair: each one batched call of both directions
    assert [(kind, b) for kind, b, _ in model.calls] == [("both", B), ("both", B), ("both", N_GT)]
    assert torch.equal(model.calls[1][2], _mirror(batch["K_r"], mirror))
    assert torch.equal(model.calls[2][2], _mirror(batch["K_l"][:N_GT], mirror))


def test_finetune_honours_per_direction_passes():
    """``passes: per_direction``: every pair's two directions are two model calls, as in training."""
    trainer = _finetune_trainer("passes=per_direction", "flip_convention=release")
    model, batch = _Recorder(), _finetune_batch()
    total, _, _ = trainer.compute_loss(model, trainer.build_loss(), batch)
    total.backward()
    assert model.gain.grad is not None and torch.isfinite(model.gain.grad)
    assert [(kind, b) for kind, b, _ in model.calls] == [("single", B)] * 4 + [("single", N_GT)] * 2
    flipped_left = _mirror(batch["K_l"][:N_GT], W)
    assert torch.equal(model.calls[4][2], flipped_left) and torch.equal(model.calls[5][2], flipped_left)
    assert torch.equal(model.calls[2][2], _mirror(batch["K_r"], W))
