"""The update block's execution path (stacked z/r conv, lerp update) against RAFT's written-out GRU."""

import copy

import pytest
import torch

from raft_msf.model import RAFTMSF
from raft_msf.model.update import SepConvGRU
from tests._testing import assert_close


def _raft_gru(gru: SepConvGRU, h, x):
    """RAFT core/update.py SepConvGRU.forward, written out with the module's own convs."""
    for convz, convr, convq in ((gru.convz1, gru.convr1, gru.convq1), (gru.convz2, gru.convr2, gru.convq2)):
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(convz(hx))
        r = torch.sigmoid(convr(hx))
        q = torch.tanh(convq(torch.cat([r * h, x], dim=1)))
        h = (1 - z) * h + z * q
    return h


@pytest.mark.parametrize("mode", ["grad", "no_grad", "inference"])
def test_gru_matches_raft(mode):
    gru = SepConvGRU(hidden_dim=16, input_dim=24)
    h = torch.tanh(torch.randn(2, 16, 7, 9))
    x = torch.randn(2, 24, 7, 9)
    want = _raft_gru(gru, h, x).detach()
    ctx = {"grad": torch.enable_grad, "no_grad": torch.no_grad, "inference": torch.inference_mode}[mode]
    with ctx():
        got = gru(h, x)
        again = gru(h, x)  # cached stacked weights on the no-grad paths
    assert_close(got.detach(), want, scale=5)
    assert torch.equal(got, again)


def test_gru_gradients_match_raft():
    gru = SepConvGRU(hidden_dim=8, input_dim=12)
    h = torch.tanh(torch.randn(1, 8, 5, 6)).requires_grad_()
    x = torch.randn(1, 12, 5, 6, requires_grad=True)
    g = torch.randn(1, 8, 5, 6)
    params = list(gru.parameters())
    got = torch.autograd.grad(gru(h, x), [h, x, *params], g)
    want = torch.autograd.grad(_raft_gru(gru, h, x), [h, x, *params], g)
    for a, b in zip(got, want):
        assert_close(a, b, scale=10)


def test_gru_cache_follows_weight_updates():
    gru = SepConvGRU(hidden_dim=8, input_dim=12)
    h, x = torch.tanh(torch.randn(1, 8, 5, 6)), torch.randn(1, 12, 5, 6)
    with torch.no_grad():
        before = gru(h, x)
        gru.convr1.weight.mul_(0.5)  # in-place update (an optimiser step)
        after = gru(h, x)
    assert not torch.equal(before, after)
    assert_close(after, _raft_gru(gru, h, x), scale=5)
    other = copy.deepcopy(gru)
    with torch.no_grad():
        other.convz2.weight.zero_()
        assert_close(other(h, x), _raft_gru(other, h, x), scale=5)
        assert_close(gru(h, x), after)


def test_release_layout_unchanged():
    model = RAFTMSF()
    assert sum(p.numel() for p in model.parameters()) == 5_743_871
    keys = [k for k in model.state_dict() if k.startswith("update_block.gru.")]
    assert keys == [f"update_block.gru.conv{g}{i}.{p}" for i in (1, 2) for g in "zrq" for p in ("weight", "bias")]


def test_input_checks_and_gru_trace_without_graph_breaks():
    model = RAFTMSF(feature_dim=16, hidden_dim=8, context_dim=8, encoder_dims=(8, 8, 8), corr_levels=1,
                    corr_radius=1, motion_corr_dims=(8, 8), motion_state_dims=(8, 8), motion_dim=16,
                    head_dims=(8, 8), mask_dim=8, disp_init_dim=8, iters=1).eval()
    img = torch.rand(1, 3, 16, 16)
    K = torch.tensor([[[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]]])
    checks = torch._dynamo.explain(model._check_inputs)(img, img, K)
    assert checks.graph_break_count == 0, [b.reason for b in checks.break_reasons]
    gru = model.update_block.gru
    with torch.no_grad():
        traced = torch._dynamo.explain(gru)(torch.rand(1, 8, 2, 2), torch.rand(1, 24, 2, 2))
    assert traced.graph_break_count == 0, [b.reason for b in traced.break_reasons]
