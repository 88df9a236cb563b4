import pytest
import torch

from raft_msf.train.config import ConfigError, OptimConfig, load_train_config
from raft_msf.train.schedule import ONECYCLE_DIV_FACTOR, build_scheduler


def _rates(optim_cfg, total_steps):
    param = torch.nn.Parameter(torch.zeros(()))
    opt = torch.optim.Adam([param], lr=optim_cfg.lr)
    sched = build_scheduler(opt, optim_cfg, total_steps)
    rates = []
    for _ in range(total_steps):
        rates.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return rates


def test_multistep_without_warmup_is_torchs_multistep():
    rates = _rates(OptimConfig(lr=1.0, milestones=[2, 4], lr_gamma=0.5), 6)
    assert rates == [1.0, 1.0, 0.5, 0.5, 0.25, 0.25]


def test_multistep_with_linear_warmup():
    rates = _rates(OptimConfig(lr=1.0, milestones=[5], lr_gamma=0.1, warmup_steps=4), 7)
    assert rates == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 0.1, 0.1])


def test_onecycle_rises_to_lr_then_anneals():
    rates = _rates(OptimConfig(lr=1.0, schedule="onecycle", onecycle_pct_start=0.2), 20)
    assert rates[0] == pytest.approx(1.0 / ONECYCLE_DIV_FACTOR)
    peak = max(range(len(rates)), key=rates.__getitem__)
    assert rates[peak] == pytest.approx(1.0, rel=0.05) and 2 <= peak <= 5
    assert all(a >= b for a, b in zip(rates[peak:], rates[peak + 1:]))
    assert rates[-1] < 0.1


def test_schedule_state_round_trips():
    cfg = OptimConfig(lr=1.0, milestones=[3], warmup_steps=2)
    param = torch.nn.Parameter(torch.zeros(()))
    opt = torch.optim.Adam([param], lr=1.0)
    sched = build_scheduler(opt, cfg, 10)
    for _ in range(2):
        opt.step()
        sched.step()
    state = sched.state_dict()
    opt2 = torch.optim.Adam([param], lr=1.0)
    sched2 = build_scheduler(opt2, cfg, 10)
    sched2.load_state_dict(state)
    assert sched2.get_last_lr() == sched.get_last_lr()


@pytest.mark.parametrize("override, match", [
    ("optim.schedule=cosine", "optim.schedule"),
    ("optim.warmup_steps=-1", "warmup_steps"),
    ("optim.onecycle_pct_start=1.5", "onecycle_pct_start"),
])
def test_bad_schedule_settings_raise(override, match):
    with pytest.raises(ConfigError, match=match):
        load_train_config("train_small_cpu.yaml", [override])
