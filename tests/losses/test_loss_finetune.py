import math

import pytest
import torch

from raft_msf import ops
from raft_msf.geometry import disp_after_scene_flow
from raft_msf.losses import FinetuneTargets, SemiSupFinetuneLoss

H, W = 12, 40
ZERO_ERROR_FLOW = 0.01**0.4


def _prediction(dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    disp = 0.02 + 0.02 * torch.rand(1, 1, H, W, generator=g, dtype=dtype)
    sf = 0.3 * (torch.rand(1, 3, H, W, generator=g, dtype=dtype) - 0.5)
    K = torch.tensor([[[30.0, 0.0, 19.5], [0.0, 30.0, 5.5], [0.0, 0.0, 1.0]]], dtype=dtype)
    return disp, sf, K


def _consistent_targets(disp, sf, K, valid=True):
    _, flow = ops.project_scene_flow(disp, sf, K)
    disp2, _ = disp_after_scene_flow(disp, sf, K)
    mask = torch.full_like(disp, valid, dtype=torch.bool)
    return FinetuneTargets(disp * W, mask, disp2, mask, flow, mask)


def test_consistent_ground_truth_gives_zero_disparity_terms():
    disp, sf, K = _prediction()
    targets = _consistent_targets(disp, sf, K)
    out = SemiSupFinetuneLoss()(torch.tensor(0.5, dtype=torch.float64), [disp] * 2, [sf] * 2, K, targets)
    assert out.terms["disp1"] < 1e-9 and out.terms["disp2"] < 1e-9
    # The robust flow penalty is (0 + 0.01)^0.4 at zero error, weighted 0.8 + 1.
    assert math.isclose(out.terms["flow"].item(), 1.8 * ZERO_ERROR_FLOW, rel_tol=1e-9)
    # disp ~ 0 keeps scale 1; unsup and flow are rescaled to the max.
    m = max(0.5, 1.8 * ZERO_ERROR_FLOW)
    assert math.isclose(out.total.item(), 2 * m + out.terms["disp"].item(), rel_tol=1e-6)


def test_wrong_predictions_are_penalised():
    disp, sf, K = _prediction()
    targets = _consistent_targets(disp, sf, K)
    loss_fn = SemiSupFinetuneLoss()
    out = loss_fn(torch.tensor(0.5, dtype=torch.float64), [disp * 1.1], [sf + 0.05], K, targets)
    assert out.terms["disp1"] > 0.05 and out.terms["disp2"] > 0.05
    assert out.terms["flow"] > 1.5 * ZERO_ERROR_FLOW


def test_gradients_reach_the_predictions():
    disp, sf, K = _prediction()
    targets = _consistent_targets(disp, sf, K)
    disp_hat = (disp * 1.1).requires_grad_(True)
    sf_hat = (sf + 0.05).requires_grad_(True)
    unsup = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    SemiSupFinetuneLoss()(unsup, [disp_hat], [sf_hat], K, targets).total.backward()
    for t in (disp_hat, sf_hat, unsup):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_low_resolution_predictions_are_upsampled():
    disp, sf, K = _prediction()
    const_disp = torch.full_like(disp, 0.03)
    const_sf = torch.zeros_like(sf)
    const_sf[:, 2] = 0.2
    targets = _consistent_targets(const_disp, const_sf, K)
    low = SemiSupFinetuneLoss()(torch.tensor(1.0), [const_disp[..., ::2, ::2]], [const_sf[..., ::2, ::2]], K, targets)
    assert low.terms["disp1"] < 1e-9 and low.terms["disp2"] < 1e-9


def test_samples_without_ground_truth_take_no_part():
    disp, sf, K = _prediction()
    targets = _consistent_targets(disp, sf, K, valid=False)
    out = SemiSupFinetuneLoss()(torch.tensor(0.5, dtype=torch.float64), [disp * 1.3], [sf], K, targets)
    assert out.terms["disp"] == 0 and out.terms["flow"] == 0
    assert torch.isclose(out.total, torch.tensor(0.5, dtype=torch.float64))


def test_bad_inputs_raise():
    disp, sf, K = _prediction()
    targets = _consistent_targets(disp, sf, K)
    loss_fn = SemiSupFinetuneLoss()
    with pytest.raises(ValueError, match="same number"):
        loss_fn(torch.tensor(0.5), [disp, disp], [sf], K, targets)
    with pytest.raises(ValueError, match="0-dim"):
        loss_fn(torch.ones(2), [disp], [sf], K, targets)
    with pytest.raises(ValueError, match="bool"):
        FinetuneTargets(targets.disp1, targets.disp1_valid.double(), targets.disp2, targets.disp2_valid, targets.flow, targets.flow_valid)
    with pytest.raises(ValueError, match="2 channel"):
        FinetuneTargets(targets.disp1, targets.disp1_valid, targets.disp2, targets.disp2_valid, targets.disp1, targets.flow_valid)
