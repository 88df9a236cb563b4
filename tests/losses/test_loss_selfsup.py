import math

import pytest
import torch

from raft_msf.geometry import flip_intrinsics
from raft_msf.losses import (
    SelfSupSceneFlowLoss,
    StereoImages,
    balance_by_max,
    run_selfsup_passes,
    sequence_weights,
)


class _Pred:
    def __init__(self, disp, sf):
        self.disp, self.sf = disp, sf


def _scene_inputs(s, iters=3, perturb=0.0):
    """GT predictions of a plane scene repeated over `iters` iterations (optionally perturbed, non-smoothly)."""
    images = StereoImages(s.img_l1, s.img_l2, s.img_r1, s.img_r2)
    u = torch.arange(s.disp_l1.shape[-1], dtype=s.disp_l1.dtype)
    bump = perturb * (1 + torch.sin(0.9 * u))  # (W,), broadcast over rows
    fwd = _Pred([s.disp_l1 * (1 + bump)] * iters, [s.sf_fwd + bump] * iters)
    bwd = _Pred([s.disp_l2 * (1 + bump)] * iters, [s.sf_bwd - bump] * iters)
    return images, s.K, fwd, bwd, [s.disp_r1] * iters, [s.disp_r2] * iters


def test_sequence_weights():
    assert sequence_weights(1) == [1.0]
    w = sequence_weights(10, 0.8)
    assert len(w) == 10 and w[-1] == 1.0
    assert math.isclose(w[0], 0.8**9) and math.isclose(w[0], 0.134, abs_tol=5e-4)
    assert all(math.isclose(a / b, 0.8) for a, b in zip(w[:-1], w[1:]))
    with pytest.raises(ValueError):
        sequence_weights(0)


def test_balance_by_max_value_and_gradient_scales():
    a = torch.tensor(2.0, requires_grad=True)
    b = torch.tensor(0.5, requires_grad=True)
    total = balance_by_max(a, b)
    assert torch.isclose(total, torch.tensor(4.0))  # 2 * max
    total.backward()
    assert torch.isclose(a.grad, torch.tensor(1.0)) and torch.isclose(b.grad, torch.tensor(4.0))  # m / L
    zero = torch.tensor(0.0, requires_grad=True)
    c = torch.tensor(3.0, requires_grad=True)
    total = balance_by_max(zero, c)
    total.backward()
    assert torch.isfinite(total) and torch.isclose(total, torch.tensor(3.0)) and zero.grad == 1.0


def test_gt_predictions_score_lower_than_perturbed(plane_scene):
    loss_fn = SelfSupSceneFlowLoss()
    right = loss_fn(*_scene_inputs(plane_scene))
    wrong = loss_fn(*_scene_inputs(plane_scene, perturb=0.1))
    assert right.terms["sf_points"] < 1e-7
    assert right.terms["sf_consistency"] < 1e-7  # the backward scene flow of a rigid translation is -s_f
    assert wrong.terms["sf_consistency"] > 1e-3
    assert right.terms["disp_smooth"] == 0 and right.terms["sf_smooth"] == 0
    assert wrong.total > 2 * right.total
    # Balancing: total = 2 * max(L_D, L_S) in value.
    expected = 2 * torch.maximum(right.terms["disp"], right.terms["sf"])
    assert torch.isclose(right.total, expected)
    assert set(right.terms) == {"total", "disp", "sf", "disp_photo", "disp_smooth", "sf_image", "sf_points", "sf_smooth",
                                "sf_consistency"}
    assert all(not v.requires_grad for v in right.terms.values())


def test_terms_combine_with_the_constructor_weights(plane_scene):
    loss_fn = SelfSupSceneFlowLoss(disp_smooth_weight=0.3, sf_points_weight=0.7, sf_smooth_weight=11.0,
                                   sf_consistency_weight=0.9)
    t = loss_fn(*_scene_inputs(plane_scene, perturb=0.05)).terms
    assert torch.isclose(t["disp"], t["disp_photo"] + 0.3 * t["disp_smooth"])
    assert torch.isclose(t["sf"], t["sf_image"] + 0.7 * t["sf_points"] + 11.0 * t["sf_smooth"] + 0.9 * t["sf_consistency"])
    default = SelfSupSceneFlowLoss()(*_scene_inputs(plane_scene, perturb=0.05)).terms
    assert default["sf_consistency"] > 0  # logged, but weighted 0 in the published loss
    # Weighted 0 it is computed without autograd (consistency_grad=False): the same logged value.
    torch.testing.assert_close(default["sf_consistency"], t["sf_consistency"], rtol=1e-12, atol=0)
    assert torch.isclose(default["sf"], default["sf_image"] + 0.2 * default["sf_points"] + 200 * default["sf_smooth"])


def test_consistency_penalises_a_direction_blind_scene_flow(plane_scene):
    # The failure it guards against (docs/flow_learning.md): the same scene flow for t -> t+1 and
    # t+1 -> t. Opposite flows at matching pixels cost nothing, equal ones cost 2|s| / |P|.
    images, K, fwd, bwd, r1, r2 = _scene_inputs(plane_scene, iters=1)
    loss_fn = SelfSupSceneFlowLoss(sf_consistency_weight=1.0)
    exact = loss_fn(images, K, fwd, bwd, r1, r2).terms["sf_consistency"]
    blind = loss_fn(images, K, fwd, _Pred(bwd.disp, [-s for s in bwd.sf]), r1, r2).terms["sf_consistency"]
    assert exact < 1e-7 and blind > 1e-2


def test_sequence_weighting_of_identical_iterations(plane_scene):
    one = SelfSupSceneFlowLoss()(*_scene_inputs(plane_scene, iters=1, perturb=0.05)).terms
    three = SelfSupSceneFlowLoss()(*_scene_inputs(plane_scene, iters=3, perturb=0.05)).terms
    factor = 1 + 0.8 + 0.64
    for name in ("disp", "sf", "sf_image", "sf_points"):
        assert torch.isclose(three[name], factor * one[name])


def test_per_iteration_divisor_changes_only_the_smoothness_terms(plane_scene):
    inputs = _scene_inputs(plane_scene, iters=3, perturb=0.05)
    off = SelfSupSceneFlowLoss()(*inputs).terms
    on = SelfSupSceneFlowLoss(per_iteration_smooth_divisor=True)(*inputs).terms
    for name in ("disp_photo", "sf_image", "sf_points"):
        assert torch.equal(on[name], off[name])
    # Identical iterations: smoothness weighs sum_i 0.8^(2-i) / 2^i instead of sum_i 0.8^(2-i).
    ratio = (0.64 + 0.8 / 2 + 1 / 4) / (0.64 + 0.8 + 1)
    for name in ("disp_smooth", "sf_smooth"):
        assert off[name] > 0
        assert torch.isclose(on[name], ratio * off[name])
    assert not torch.isclose(on["sf"], off["sf"])


def test_smooth_reference_width_scales_only_the_smoothness_terms(plane_scene):
    inputs = _scene_inputs(plane_scene, iters=2, perturb=0.05)
    width = inputs[0].width
    plain = SelfSupSceneFlowLoss()(*inputs).terms
    same = SelfSupSceneFlowLoss(smooth_reference_width=width)(*inputs).terms
    double = SelfSupSceneFlowLoss(smooth_reference_width=2 * width)(*inputs).terms
    for name in plain:
        torch.testing.assert_close(same[name], plain[name])  # at the reference width: the plain weights
    for name in ("disp_photo", "sf_image", "sf_points"):
        assert torch.equal(double[name], plain[name])
    for name in ("disp_smooth", "sf_smooth"):
        assert plain[name] > 0
        torch.testing.assert_close(double[name], plain[name] / 4)  # (W / 2W)^2
    with pytest.raises(ValueError, match="smooth_reference_width"):
        SelfSupSceneFlowLoss(smooth_reference_width=0)


def test_census_switch_changes_only_the_scene_flow_image_term(plane_scene):
    inputs = _scene_inputs(plane_scene, iters=2, perturb=0.05)
    ssim = SelfSupSceneFlowLoss()(*inputs).terms
    census = SelfSupSceneFlowLoss(sf_photometric="census")(*inputs).terms
    for name in ("disp", "disp_photo", "disp_smooth", "sf_points", "sf_smooth"):
        assert torch.equal(census[name], ssim[name])
    assert census["sf_image"] > 0 and not torch.isclose(census["sf_image"], ssim["sf_image"])
    exact = SelfSupSceneFlowLoss(sf_photometric="census")(*_scene_inputs(plane_scene, iters=2)).terms
    assert exact["sf_image"] < census["sf_image"]  # the exact scene flow matches better than a perturbed one
    with pytest.raises(ValueError, match="sf_photometric"):
        SelfSupSceneFlowLoss(sf_photometric="ncc")


def test_no_occlusion_ablation_runs_without_right_disparities(plane_scene):
    images, K, fwd, bwd, _, _ = _scene_inputs(plane_scene, perturb=0.05)
    out = SelfSupSceneFlowLoss(use_occlusion=False)(images, K, fwd, bwd)
    assert torch.isfinite(out.total)
    with pytest.raises(ValueError, match="disp_r1 and disp_r2 are required"):
        SelfSupSceneFlowLoss()(images, K, fwd, bwd)


def test_passes_flip_the_right_views_and_run_them_without_grad(fake_model, plane_scene):
    s = plane_scene
    images = StereoImages(s.img_l1.float(), s.img_l2.float(), s.img_r1.float(), s.img_r2.float())
    K_r = s.K.float().clone()
    K_r[:, 0, 2] += 1.5
    fwd, bwd, disp_r1, disp_r2 = run_selfsup_passes(fake_model, images, s.K.float(), K_r)
    calls = fake_model.calls
    assert [c["grad_enabled"] for c in calls] == [True, False]
    assert torch.equal(calls[1]["K"], flip_intrinsics(K_r, images.width))
    assert torch.equal(calls[1]["img1"], images.right1.flip(-1))
    # The fake model is pointwise, so the flipped-back disparity equals a direct pass on R1.
    with torch.no_grad():
        direct_r1 = fake_model.disparities(images.right1)
        direct_r2 = fake_model.disparities(images.right2)
    for got, want in zip(disp_r1 + disp_r2, direct_r1 + direct_r2):
        assert torch.allclose(got, want)
        assert not got.requires_grad
    assert all(d.requires_grad for d in fwd.disp + bwd.disp + fwd.sf + bwd.sf)


def test_flip_convention_of_the_right_view_passes(fake_model, plane_scene):
    """``flip_convention="release"`` gives the flipped right pass the release's K (input_k_r1_flip_aug: W - c_x)."""
    s = plane_scene
    images = StereoImages(s.img_l1.float(), s.img_l2.float(), s.img_r1.float(), s.img_r2.float())
    K_r = s.K.float().clone()
    K_r[:, 0, 2] += 1.5
    run_selfsup_passes(fake_model, images, s.K.float(), K_r, flip_convention="release")
    release = K_r.clone()
    release[:, 0, 2] = images.width - K_r[:, 0, 2]
    assert torch.equal(fake_model.calls[-1]["K"], release)
    assert torch.equal(fake_model.calls[0]["K"], s.K.float())  # the left passes are not flipped
    run_selfsup_passes(fake_model, images, s.K.float(), K_r)
    default = K_r.clone()
    default[:, 0, 2] = images.width - 1 - K_r[:, 0, 2]
    assert torch.equal(fake_model.calls[-1]["K"], default)
    with pytest.raises(ValueError, match="flip_convention must be one of pixel, release"):
        run_selfsup_passes(fake_model, images, s.K.float(), K_r, flip_convention="W")


def test_gradients_reach_the_model_only_through_the_left_passes(fake_model, plane_scene):
    s = plane_scene
    images = StereoImages(s.img_l1.float(), s.img_l2.float(), s.img_r1.float(), s.img_r2.float())
    K = s.K.float()
    passes = run_selfsup_passes(fake_model, images, K)
    out = SelfSupSceneFlowLoss()(images, K, *passes)
    out.total.backward()
    grads = {n: p.grad.clone() for n, p in fake_model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads.values())
    # Same gradients when the right-view disparities are fresh detached copies: nothing else flows.
    fake_model.zero_grad()
    fwd, bwd = fake_model.forward_bidirectional(images.left1, images.left2, K)
    disp_r1 = [d.detach().clone() for d in passes.disp_r1]
    disp_r2 = [d.detach().clone() for d in passes.disp_r2]
    SelfSupSceneFlowLoss()(images, K, fwd, bwd, disp_r1, disp_r2).total.backward()
    for n, p in fake_model.named_parameters():
        assert torch.allclose(p.grad, grads[n])


def test_bad_inputs_raise(plane_scene):
    images, K, fwd, bwd, disp_r1, disp_r2 = _scene_inputs(plane_scene)
    loss_fn = SelfSupSceneFlowLoss()
    with pytest.raises(ValueError, match="same number"):
        loss_fn(images, K, fwd, bwd, disp_r1[:2], disp_r2)
    with pytest.raises(ValueError, match="image resolution"):
        loss_fn(images, K, _Pred([d[..., :-1] for d in fwd.disp], fwd.sf), bwd, disp_r1, disp_r2)
    with pytest.raises(ValueError, match="3 channel"):
        loss_fn(images, K, _Pred(fwd.disp, fwd.disp), bwd, disp_r1, disp_r2)
    with pytest.raises(ValueError, match="same shape"):
        StereoImages(images.left1, images.left2[..., :-1], images.right1, images.right2)
    with pytest.raises(ValueError, match="sf_points_weight"):
        SelfSupSceneFlowLoss(sf_points_weight=-1.0)


def test_balance_none_adds_the_two_losses(plane_scene):
    inputs = _scene_inputs(plane_scene, iters=2, perturb=0.05)
    plain = SelfSupSceneFlowLoss(balance="none")(*inputs)
    balanced = SelfSupSceneFlowLoss()(*inputs)
    assert torch.isclose(plain.total, plain.terms["disp"] + plain.terms["sf"])
    assert torch.isclose(balanced.total, 2 * torch.maximum(balanced.terms["disp"], balanced.terms["sf"]))
    with pytest.raises(ValueError, match="balance"):
        SelfSupSceneFlowLoss(balance="mean")


@pytest.mark.parametrize("balance", ["max", "none"])
def test_include_sf_false_is_the_disparity_loss_alone(plane_scene, balance):
    inputs = _scene_inputs(plane_scene, iters=2, perturb=0.05)
    full = SelfSupSceneFlowLoss(balance=balance)(*inputs)
    disp_only = SelfSupSceneFlowLoss(balance=balance)(*inputs, include_sf=False)
    assert torch.isclose(disp_only.total, full.terms["disp"])
    # the scene-flow terms are still reported, unchanged
    for name in ("sf", "sf_image", "sf_points", "sf_smooth"):
        assert torch.equal(disp_only.terms[name], full.terms[name]), name


def test_sf_image_scales_average_the_image_term_over_a_pyramid(plane_scene):
    inputs = _scene_inputs(plane_scene, iters=2, perturb=0.05)
    one = SelfSupSceneFlowLoss()(*inputs).terms
    three = SelfSupSceneFlowLoss(sf_image_scales=3)(*inputs).terms
    for name in ("disp", "disp_photo", "disp_smooth", "sf_points", "sf_smooth", "sf_consistency"):
        assert torch.equal(three[name], one[name]), name
    assert not torch.isclose(three["sf_image"], one["sf_image"])
    assert torch.isclose(three["sf"] - three["sf_image"], one["sf"] - one["sf_image"])
    # The coarse copies see the same scene: the GT scene flow scores better than a perturbed one at each scale.
    right = SelfSupSceneFlowLoss(sf_image_scales=3)(*_scene_inputs(plane_scene, iters=1)).terms["sf_image"]
    wrong = SelfSupSceneFlowLoss(sf_image_scales=3)(*_scene_inputs(plane_scene, iters=1, perturb=0.1)).terms["sf_image"]
    assert right < 0.5 * wrong
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="sf_image_scales must be an int >= 1"):
            SelfSupSceneFlowLoss(sf_image_scales=bad)
    h, w = inputs[0].left1.shape[-2:]
    too_many = max(h, w).bit_length() + 1  # the coarsest copy would be smaller than one pixel
    with pytest.raises(ValueError, match=f"sf_image_scales={too_many} needs images of at least"):
        SelfSupSceneFlowLoss(sf_image_scales=too_many)(*inputs)
