"""Learning-rate schedules of the trainer, stepped once per optimizer step.

* ``"multistep"``: the Self-Mono-SF / RAFT-MSF recipe: the rate is multiplied by ``lr_gamma`` at
  each milestone, optionally after a linear warm-up over ``warmup_steps`` steps (from
  ``lr / warmup_steps`` to ``lr``).
* ``"onecycle"``: RAFT's schedule (``torch.optim.lr_scheduler.OneCycleLR`` with linear annealing):
  up from ``lr / ONECYCLE_DIV_FACTOR`` to ``lr`` over ``onecycle_pct_start`` of the run, then down
  to ``lr / (ONECYCLE_DIV_FACTOR * ONECYCLE_FINAL_DIV_FACTOR)``; milestones and warm-up unused.
"""

from __future__ import annotations

from typing import Literal

import torch

__all__ = ["Schedule", "SCHEDULES", "ONECYCLE_DIV_FACTOR", "ONECYCLE_FINAL_DIV_FACTOR", "build_scheduler"]

Schedule = Literal["multistep", "onecycle"]
SCHEDULES = ("multistep", "onecycle")
#: OneCycleLR's defaults (initial rate lr / 25, final rate initial / 1e4).
ONECYCLE_DIV_FACTOR = 25.0
ONECYCLE_FINAL_DIV_FACTOR = 1e4


def build_scheduler(optimizer: torch.optim.Optimizer, optim_cfg, total_steps: int) -> torch.optim.lr_scheduler.LRScheduler:
    """The scheduler described by ``optim_cfg`` (an :class:`raft_msf.train.config.OptimConfig`).

    Args:
        optimizer: the optimizer whose rate is ``optim_cfg.lr``.
        optim_cfg: fields ``schedule``, ``lr``, ``milestones``, ``lr_gamma``, ``warmup_steps``,
            ``onecycle_pct_start``.
        total_steps: optimizer steps of the whole run (OneCycle needs it).

    Returns:
        A scheduler whose ``state_dict`` round-trips through the training checkpoint.
    """
    if optim_cfg.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer,
            max_lr=optim_cfg.lr,
            total_steps=max(int(total_steps), 1),
            pct_start=optim_cfg.onecycle_pct_start,
            anneal_strategy="linear",
            cycle_momentum=False,
            div_factor=ONECYCLE_DIV_FACTOR,
            final_div_factor=ONECYCLE_FINAL_DIV_FACTOR,
        )
    if optim_cfg.schedule != "multistep":
        raise ValueError(f"optim.schedule must be one of {SCHEDULES}, got {optim_cfg.schedule!r}")
    milestones = list(optim_cfg.milestones)
    gamma = optim_cfg.lr_gamma
    warmup = int(optim_cfg.warmup_steps)

    def factor(step: int) -> float:
        decay = gamma ** sum(1 for m in milestones if step >= m)
        ramp = min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0
        return decay * ramp

    if warmup == 0:
        return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=milestones, gamma=gamma)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
