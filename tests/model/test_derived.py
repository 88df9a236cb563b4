"""DerivedCopy: a derived module kept in step with its original."""

import copy

import torch
from torch import nn

from raft_msf.model.derived import DerivedCopy


def _counting_copy():
    builds = []

    def build(module):
        builds.append(1)
        return copy.deepcopy(module)

    return builds, build


def test_built_once_while_the_original_stays_the_same():
    module = nn.Conv2d(2, 3, 3)
    builds, build = _counting_copy()
    derived = DerivedCopy(module, build)
    first = derived.get()
    assert derived.get() is first and len(builds) == 1
    assert first is not module and torch.equal(first.weight, module.weight)


def test_rebuilt_after_an_in_place_update_a_load_or_a_mode_change():
    module = nn.Sequential(nn.Conv2d(2, 3, 3), nn.BatchNorm2d(3))
    builds, build = _counting_copy()
    derived = DerivedCopy(module, build)
    derived.get()
    with torch.no_grad():
        module[0].weight.add_(1.0)  # an optimiser step: same storage, new version
    assert torch.equal(derived.get()[0].weight, module[0].weight) and len(builds) == 2
    module.load_state_dict({k: torch.zeros_like(v) for k, v in module.state_dict().items()})
    assert torch.equal(derived.get()[1].running_var, module[1].running_var) and len(builds) == 3
    module.eval()
    assert not derived.get().training and len(builds) == 4
    module[1].running_mean = torch.ones(3)  # a buffer replaced by a new tensor
    assert torch.equal(derived.get()[1].running_mean, torch.ones(3)) and len(builds) == 5


def test_built_without_autograd_and_outside_inference_mode():
    seen = []

    def build(module):
        seen.append((torch.is_grad_enabled(), torch.is_inference_mode_enabled()))
        return copy.deepcopy(module)

    module = nn.Linear(2, 2)
    with torch.inference_mode():
        derived = DerivedCopy(module, build).get()
    assert seen == [(False, False)]
    assert not derived.weight.is_inference()
