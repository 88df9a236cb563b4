import math

import torch
from torch import nn

from raft_msf.train.grad_stats import grouped_grad_norms


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.enc = nn.Linear(2, 2, bias=False)
        self.head = nn.Sequential(nn.Linear(2, 1, bias=False))
        self.head_extra = nn.Linear(1, 1, bias=False)  # shares a name prefix, not a module boundary


def test_norms_group_by_longest_module_prefix():
    net = _Net()
    with torch.no_grad():
        net.enc.weight.grad = torch.full((2, 2), 1.0)
        net.head[0].weight.grad = torch.tensor([[3.0, 4.0]])
        net.head_extra.weight.grad = torch.tensor([[2.0]])
    norms = grouped_grad_norms(net, ("enc", "head", "head.0", "missing"))
    assert norms["enc"] == 2.0
    assert norms["head.0"] == 5.0 and norms["head"] == 0.0  # the longer prefix takes the parameter
    assert norms["other"] == 2.0  # head_extra is not under "head."
    assert norms["missing"] == 0.0


def test_parameters_without_gradients_count_as_zero():
    net = _Net()
    norms = grouped_grad_norms(net, ("enc",))
    assert norms == {"enc": 0.0, "other": 0.0}
    net.enc.weight.grad = torch.ones(2, 2)
    assert math.isclose(grouped_grad_norms(net, ("enc",))["enc"], 2.0)
