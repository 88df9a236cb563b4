"""The update block's execution path (context share prepared once, stacked z/r conv, lerp update) against RAFT's
written-out GRU."""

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


@pytest.mark.parametrize("context_dim", [0, 10, 24])
@pytest.mark.parametrize("mode", ["grad", "no_grad", "inference"])
def test_gru_matches_raft(mode, context_dim):
    gru = SepConvGRU(hidden_dim=16, input_dim=24, context_dim=context_dim).eval()  # no_grad / inference: the fast step
    h = torch.tanh(torch.randn(2, 16, 7, 9))
    x = torch.randn(2, 24, 7, 9)
    want = _raft_gru(gru, h, x).detach()
    ctx = {"grad": torch.enable_grad, "no_grad": torch.no_grad, "inference": torch.inference_mode}[mode]
    with ctx():
        got = gru(h, x)
        again = gru(h, x)
    assert_close(got.detach(), want, scale=5)
    assert torch.equal(got, again)


def test_gru_gradients_match_raft():
    gru = SepConvGRU(hidden_dim=8, input_dim=12, context_dim=5)
    h = torch.tanh(torch.randn(1, 8, 5, 6)).requires_grad_()
    x = torch.randn(1, 12, 5, 6, requires_grad=True)
    g = torch.randn(1, 8, 5, 6)
    params = list(gru.parameters())
    got = torch.autograd.grad(gru(h, x), [h, x, *params], g)
    want = torch.autograd.grad(_raft_gru(gru, h, x), [h, x, *params], g)
    for a, b in zip(got, want):
        assert_close(a, b, scale=10)


def test_one_prepared_context_serves_every_iteration():
    """prepare(context) once, step() per iteration: RAFT's GRU on [context, motion_t] each time, values and gradients."""
    gru = SepConvGRU(hidden_dim=8, input_dim=20, context_dim=12)
    context = torch.randn(2, 12, 6, 7, requires_grad=True)
    motions = [torch.randn(2, 8, 6, 7, requires_grad=True) for _ in range(3)]
    h0 = torch.tanh(torch.randn(2, 8, 6, 7))
    prepared = gru.prepare(context)
    h, h_raft = h0, h0
    for motion in motions:
        h = gru.step(h, motion, prepared)
        h_raft = _raft_gru(gru, h_raft, torch.cat([context, motion], dim=1))
    assert_close(h, h_raft, scale=10)
    inputs = [context, *motions, *gru.parameters()]
    g = torch.randn_like(h)
    for a, b in zip(torch.autograd.grad(h, inputs, g), torch.autograd.grad(h_raft, inputs, g)):
        assert_close(a, b, scale=20)


def test_gru_follows_weight_updates():
    gru = SepConvGRU(hidden_dim=8, input_dim=12, context_dim=6)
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


def test_gru_argument_errors():
    with pytest.raises(ValueError, match="context_dim must be in"):
        SepConvGRU(hidden_dim=8, input_dim=12, context_dim=13)
    gru = SepConvGRU(hidden_dim=8, input_dim=12, context_dim=4)
    with pytest.raises(ValueError, match=r"context must be \(B, 4, h, w\), got \(1, 5, 3, 3\)"):
        gru.prepare(torch.rand(1, 5, 3, 3))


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


@pytest.mark.parametrize("dtype,atol", [(torch.float32, 2e-7), (torch.float64, 0.0), (torch.bfloat16, 0.0)])
def test_inference_tanh_within_its_bound(dtype, atol):
    from raft_msf.model.update import _tanh_

    x = torch.linspace(-12, 12, 100_001, dtype=torch.float64).to(dtype)
    want = torch.tanh(x)
    got = _tanh_(x.clone())
    assert (got.double() - want.double()).abs().max().item() <= atol  # float64 and bf16 keep torch's tanh


def test_inference_step_leaves_its_inputs_alone():
    gru = SepConvGRU(hidden_dim=16, input_dim=24, context_dim=8).eval()
    h = torch.tanh(torch.randn(2, 16, 7, 9))
    motion = torch.randn(2, 16, 7, 9)
    context = gru.prepare(torch.randn(2, 8, 7, 9))
    h0, m0 = h.clone(), motion.clone()
    with torch.no_grad():
        got = gru.step(h, motion, context)
    assert torch.equal(h, h0) and torch.equal(motion, m0)
    assert_close(got, gru.step(h, motion, context).detach(), scale=5)  # the autograd path


def test_training_mode_keeps_the_training_step_without_autograd():
    """Training's no-grad passes (the right view's) compute what the autograd step computes, bit for bit."""
    gru = SepConvGRU(hidden_dim=16, input_dim=24, context_dim=8)
    h = torch.tanh(torch.randn(2, 16, 7, 9))
    motion = torch.randn(2, 16, 7, 9)
    context = gru.prepare(torch.randn(2, 8, 7, 9))
    with torch.no_grad():
        got = gru.step(h, motion, context)
    assert torch.equal(got, gru.step(h, motion, context).detach())
    with torch.no_grad():
        fast = gru.eval().step(h, motion, context)
    assert not torch.equal(fast, got)  # eval mode takes the fast step (float32 tanh via sigmoid)
    assert_close(fast, got, scale=5)
