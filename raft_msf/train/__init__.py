"""Training: configuration, trainer, semi-supervised fine-tuning, checkpoints, multi-process setup.

Entry points (also wired into ``raft-msf train`` / ``raft-msf finetune`` and ``python -m raft_msf.train``)::

    from raft_msf.train import load_train_config, train, finetune
    cfg = load_train_config("raft_msf/configs/train_small_cpu.yaml", ["total_steps=100"])
    result = train(cfg)                # result.final_step, result.loss_history, result.last_checkpoint ...
    result = train(cfg, resume=True)   # continue bit-for-bit from the newest checkpoint

Under torchrun (``torchrun --standalone --nproc_per_node=2 -m raft_msf.train --config FILE``) the same
code runs DistributedDataParallel (gloo on CPU, nccl on GPU); only rank 0 writes.
"""

from .checkpoint import CheckpointError, latest_checkpoint, list_checkpoints, load_checkpoint, save_checkpoint
from .config import (
    AugmentationConfig,
    ConfigError,
    DataConfig,
    FinetuneConfig,
    LossConfig,
    OptimConfig,
    TrainConfig,
    load_train_config,
)
from .finetune import FinetuneTrainer, finetune
from .trainer import Trainer, TrainResult, train

__all__ = [
    "AugmentationConfig",
    "CheckpointError",
    "ConfigError",
    "DataConfig",
    "FinetuneConfig",
    "FinetuneTrainer",
    "LossConfig",
    "OptimConfig",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "finetune",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "load_train_config",
    "save_checkpoint",
    "train",
]
