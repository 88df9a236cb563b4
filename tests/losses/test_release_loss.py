"""SelfSupSceneFlowLoss under the release's switches against a re-implementation of the release's loss.

The oracle is release_loss_reference.py (plain torch, float64, written from the release's documented
behaviour; in a scratch run it agreed with the release's own losses.py to 0 in every value and 2.4e-15 in
the gradients on this batch). The batch: 2 rendered frames of the synthetic world at 64 x 208 (a KITTI
aspect ratio), 4 iterations of predictions (conftest.make_loss_batch).
"""

from __future__ import annotations

import dataclasses
import inspect

import pytest
import torch

from raft_msf.losses import SelfSupSceneFlowLoss, StereoImages
from raft_msf.train.config import LossConfig

from tests.losses.release_loss_reference import _to_normalised, _valid, points_of, project, release_selfsup_loss

#: The release's switches (REFERENCE.md 4.6): shift d * (W - 1), zeroed out-of-image samples, the
#: kernel's splat rule, the 2^i smoothness divisor; its balancing and gamma are the defaults.
RELEASE_SWITCHES = dict(stereo_shift="width_minus_one", out_of_image="zero", splat_rule="release",
                        per_iteration_smooth_divisor=True)
TERMS = ("total", "disp", "sf", "disp_photo", "disp_smooth", "sf_image", "sf_points", "sf_smooth")
PREDICTIONS = ("disp_l1", "disp_l2", "sf_f", "sf_b")
#: float64 agreement: relative for the values, relative to each gradient tensor's largest entry.
TOLERANCE = 1e-10


class _Pass:
    def __init__(self, disp, sf):
        self.disp, self.sf = disp, sf


def _leaves(batch):
    return {k: [t.clone().requires_grad_(True) for t in getattr(batch, k)] for k in PREDICTIONS}


def _ours(batch, backward=True, **switches):
    leaves = _leaves(batch)
    images = StereoImages(batch.left1, batch.left2, batch.right1, batch.right2)
    out = SelfSupSceneFlowLoss(**switches)(images, batch.K, _Pass(leaves["disp_l1"], leaves["sf_f"]),
                                           _Pass(leaves["disp_l2"], leaves["sf_b"]), batch.disp_r1, batch.disp_r2)
    if backward:
        out.total.backward()
    return {k: out.terms[k] for k in TERMS}, {k: [t.grad for t in v] for k, v in leaves.items()}


def _release(batch, validity="exact", projection="clamped", backward=True):
    leaves = _leaves(batch)
    terms = release_selfsup_loss(batch.left1, batch.left2, batch.right1, batch.right2, batch.K, leaves["disp_l1"],
                                 leaves["disp_l2"], leaves["sf_f"], leaves["sf_b"], batch.disp_r1, batch.disp_r2,
                                 validity=validity, projection=projection)
    if backward:
        terms["total"].backward()
    return {k: terms[k].detach() for k in TERMS}, {k: [t.grad for t in v] for k, v in leaves.items()}


def _value_errors(a, b):
    return {k: float((a[k] - b[k]).abs() / b[k].abs()) for k in TERMS}


@pytest.fixture
def one_thread(num_threads):
    torch.set_num_threads(1)  # float64 on 2 shared cores: one thread is much faster than two contended ones


@pytest.mark.slow
def test_release_switches_equal_the_release_loss(loss_batch, one_thread):
    terms, grads = _ours(loss_batch, **RELEASE_SWITCHES)
    want_terms, want_grads = _release(loss_batch)
    for name in TERMS:
        assert want_terms[name] > 0, name
        torch.testing.assert_close(terms[name], want_terms[name], rtol=TOLERANCE, atol=0, msg=name)
    for name in PREDICTIONS:
        for i, (got, want) in enumerate(zip(grads[name], want_grads[name])):
            assert want.abs().max() > 0, (name, i)
            torch.testing.assert_close(got, want, rtol=0, atol=TOLERANCE * float(want.abs().max()), msg=f"{name}[{i}]")
    # The batch exercises every switch: reverting any one of them leaves the release by far more than the tolerance.
    for name, default in (("stereo_shift", "width"), ("out_of_image", "exclude"), ("splat_rule", "per_tap")):
        reverted, _ = _ours(loss_batch, backward=False, **{**RELEASE_SWITCHES, name: default})
        assert max(_value_errors(reverted, want_terms).values()) > 1e3 * TOLERANCE, name


@pytest.mark.slow
def test_release_rounding_exceptions_p3_and_p6(loss_batch, one_thread):
    # The two float-rounding details raft_msf does not reproduce (SelfSupSceneFlowLoss docstring), measured
    # with the reference alone: the release's rules against the ones raft_msf's release setting follows.
    exact, _ = _release(loss_batch, backward=False)
    p6, _ = _release(loss_batch, projection="z_plus_eps", backward=False)
    p3, _ = _release(loss_batch, validity="grid_sample_ones", backward=False)
    p6_errors = _value_errors(p6, exact)
    assert max(p6_errors.values()) < 1e-8 and p6_errors["sf"] > 0  # z + 1e-8 vs max(z, 1e-3): ~1e-9
    p3_errors = _value_errors(p3, exact)
    # the stereo term has no validity test, the smoothness terms sample nothing
    assert {k for k, v in p3_errors.items() if v > 0} == {"total", "sf", "sf_image", "sf_points"}
    # The docstring's figures on this batch: 1.6 % of the in-image matches fail, the total moves by 14 %.
    assert 0.10 < p3_errors["total"] < 0.20 and p3_errors["sf_image"] > p3_errors["sf_points"]
    failing = inside = 0
    for disp, sf in zip(loss_batch.disp_l1 + loss_batch.disp_l2, loss_batch.sf_f + loss_batch.sf_b):
        coords = project(points_of(disp, loss_batch.K) + sf, loss_batch.K, "z_plus_eps")
        grid = _to_normalised(coords, *disp.shape[-2:])
        in_image = _valid(coords, grid, "exact").bool()
        release_valid = _valid(coords, grid, "grid_sample_ones").bool()
        assert not (release_valid & ~in_image).any()  # it only ever drops in-image matches
        failing += int((in_image & ~release_valid).sum())
        inside += int(in_image.sum())
    assert 0.01 < failing / inside < 0.02


def test_default_switches_are_todays_loss_and_the_config_mirrors_them(plane_scene, one_thread):
    signature = inspect.signature(SelfSupSceneFlowLoss.__init__).parameters
    config = {f.name: f.default for f in dataclasses.fields(LossConfig)}
    assert config == {name: p.default for name, p in signature.items() if name != "self"}
    assert (config["stereo_shift"], config["out_of_image"], config["splat_rule"]) == ("width", "exclude", "per_tap")
    s = plane_scene
    images = StereoImages(s.img_l1, s.img_l2, s.img_r1, s.img_r2)
    bump = 0.05 * (1 + torch.sin(0.9 * torch.arange(s.disp_l1.shape[-1], dtype=s.disp_l1.dtype)))
    inputs = (images, s.K, _Pass([s.disp_l1 * (1 + bump)] * 2, [s.sf_fwd + bump] * 2),
              _Pass([s.disp_l2 * (1 + bump)] * 2, [s.sf_bwd - bump] * 2), [s.disp_r1] * 2, [s.disp_r2] * 2)
    default = SelfSupSceneFlowLoss()(*inputs).terms
    explicit = SelfSupSceneFlowLoss(stereo_shift="width", out_of_image="exclude", splat_rule="per_tap")(*inputs).terms
    assert all(torch.equal(default[k], explicit[k]) for k in default)
    built = SelfSupSceneFlowLoss(**dataclasses.asdict(LossConfig(**RELEASE_SWITCHES)))
    assert (built.stereo_shift, built.out_of_image, built.splat_rule) == ("width_minus_one", "zero", "release")


@pytest.mark.parametrize("name", ["stereo_shift", "out_of_image", "splat_rule"])
def test_bad_switch_values_raise(name):
    with pytest.raises(ValueError, match=f"{name} must be one of .* got 'nope'"):
        SelfSupSceneFlowLoss(**{name: "nope"})
