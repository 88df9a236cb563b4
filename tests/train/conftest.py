"""Shared fixtures of the training tests: a tiny synthetic KITTI raw tree and a tiny model config."""

from __future__ import annotations

from pathlib import Path
from typing import List

import pytest

# Tiny RAFT-MSF (about 60k parameters): fast enough for many optimizer steps on one CPU thread.
TINY_MODEL = [
    "model=model_small.yaml",
    "model.feature_dim=32",
    "model.hidden_dim=32",
    "model.context_dim=32",
    "model.encoder_dims=[16,24,32]",
    "model.corr_levels=2",
    "model.corr_radius=2",
    "model.motion_corr_dims=[32,32]",
    "model.motion_state_dims=[16,16]",
    "model.motion_dim=32",
    "model.head_dims=[16,16]",
    "model.mask_dim=32",
    "model.disp_init_dim=16",
]
HEIGHT, WIDTH = 32, 96


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """A KITTI-format synthetic world: raw/ (9 frames = 8 pairs, 32x96) and kitti2015/ (4 GT pairs)."""
    from raft_msf.data.synthetic import SyntheticConfig, make_synthetic

    out = tmp_path_factory.mktemp("synthetic")
    make_synthetic(
        out,
        SyntheticConfig(height=HEIGHT, width=WIDTH, num_sequences=1, frames_per_sequence=9, num_kitti2015_pairs=4,
                        supersample=1, write_gt_npy=False, num_cars=1, num_static_boxes=1),
    )
    return out


def tiny_overrides(root: Path, out_dir: Path, **extra) -> List[str]:
    """Overrides for a tiny, 1-thread, quiet training run on the synthetic tree."""
    items = [
        f"data.root={root / 'raw'}",
        f"data.split_file={root / 'raw' / 'train_files.txt'}",
        "data.crop_size=null",
        "data.num_workers=0",
        f"augmentation.output_size=[{HEIGHT},{WIDTH}]",
        *TINY_MODEL,
        "iters=2",
        "batch_size=2",
        "total_steps=4",
        "checkpoint_every=2",
        "log_every=1",
        "optim.lr=1e-3",
        "num_threads=1",
        "progress=false",
        "tensorboard=false",
        f"output_dir={out_dir}",
    ]
    items += [f"{k.replace('__', '.')}={v}" for k, v in extra.items()]
    return items


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """A trainer with ``num_threads`` sets torch's process-wide thread count: give it back after
    each test (else later tests, e.g. the op thread checks, run on the trainer's one thread)."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
