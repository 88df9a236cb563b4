import pytest
import torch

from raft_msf import ops
from raft_msf.losses import scene_flow_loss, stereo_occlusion_mask


def _loss(s, sf_fwd=None, sf_bwd=None, **kwargs):
    return scene_flow_loss(
        s.img_l1,
        s.img_l2,
        s.disp_l1,
        s.disp_l2,
        s.sf_fwd if sf_fwd is None else sf_fwd,
        s.sf_bwd if sf_bwd is None else sf_bwd,
        s.K,
        stereo_occlusion_mask(s.disp_r1),
        stereo_occlusion_mask(s.disp_r2),
        **kwargs,
    )


@pytest.mark.parametrize("translation", [(0.2, 0.05, -0.4), (-0.3, 0.1, 0.6)])
def test_exact_rigid_motion_gives_zero_point_loss(scene_factory, translation):
    s = scene_factory(translation=translation)
    right = _loss(s)
    wrong = _loss(s, s.sf_fwd + 0.1, s.sf_bwd - 0.1)
    assert right.points < 1e-8  # P2 is linear in the pixel, so bilinear sampling is exact
    assert right.smoothness == 0  # constant scene flow
    assert wrong.points > 0.01
    # Bilinear resampling of the texture plus the SSIM windows touching the image border.
    assert right.image < 0.04 and wrong.image > 2 * right.image


def test_static_scene_gives_zero(scene_factory):
    s = scene_factory(translation=(0.0, 0.0, 0.0))
    terms = _loss(s)
    assert terms.image < 1e-10 and terms.points < 1e-10 and terms.smoothness == 0


def test_float32_matches_float64(scene_factory):
    s64 = scene_factory()
    s32 = scene_factory(dtype=torch.float32)
    t64, t32 = _loss(s64), _loss(s32)
    assert t32.image.dtype == torch.float32
    assert torch.allclose(t32.image.double(), t64.image, atol=1e-4)
    assert t32.points < 1e-5


def test_smoothness_is_normalised_by_distance(scene_factory):
    near = scene_factory(z0=4.0, translation=(0.0, 0.0, 0.0))
    far = scene_factory(z0=8.0, translation=(0.0, 0.0, 0.0))
    u = torch.arange(near.sf_fwd.shape[-1], dtype=torch.float64)
    bumpy = torch.zeros_like(near.sf_fwd)
    bumpy[:, 0] = 0.01 * (u % 2)  # zig-zag: second difference 0.02 everywhere
    s_near = _loss(near, bumpy, bumpy).smoothness
    s_far = _loss(far, bumpy, bumpy).smoothness
    assert s_near > 0
    # Same texture, same |P| pattern up to the depth factor: the ratio is z_far / z_near.
    assert torch.allclose(s_near / s_far, torch.tensor(2.0, dtype=torch.float64), rtol=1e-6)


def test_gradients_reach_disparities_and_scene_flows(plane_scene):
    s = plane_scene
    inputs = [t.clone().requires_grad_(True) for t in (s.disp_l1 * 1.05, s.disp_l2, s.sf_fwd + 0.05, s.sf_bwd)]
    terms = scene_flow_loss(s.img_l1, s.img_l2, *inputs, s.K)
    (terms.image + terms.points + terms.smoothness).backward()
    for t in inputs:
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def _single_sampling_terms(s, disp1, disp2, sf_fwd, sf_bwd):
    """The terms with one 9-channel sampling call per direction (image, points and scene flow
    together, the earlier formulation): the reference of the split calls."""
    from raft_msf import ops
    from raft_msf.geometry import backproject, disp_to_depth
    from raft_msf.losses._utils import channel_norm, masked_mean
    from raft_msf.losses.photometric import photometric_distance
    from raft_msf.losses.scene_flow import POINT_NORM_EPS

    p1, p2 = (backproject(disp_to_depth(d, s.K), s.K) for d in (disp1, disp2))
    terms = []
    for img_s, img_t, ps, pt, fs, ft, d in ((s.img_l1, s.img_l2, p1, p2, sf_fwd, sf_bwd, disp1),
                                            (s.img_l2, s.img_l1, p2, p1, sf_bwd, sf_fwd, disp2)):
        coords, _ = ops.project_scene_flow(d, fs, s.K)
        samples, inside = ops.bilinear_sample(torch.cat([img_t, pt, ft], dim=1), coords)
        img_w, pt_w, ft_w = samples.split([3, 3, 3], dim=1)
        mask = inside.bool()
        norm = channel_norm(ps) + POINT_NORM_EPS
        terms.append((masked_mean(photometric_distance(img_s, img_w), mask),
                      masked_mean(channel_norm(ps + fs - pt_w) / norm, mask),
                      masked_mean(channel_norm(fs + ft_w) / norm, mask)))
    return [a + b for a, b in zip(*terms)]


@pytest.mark.parametrize("consistency_grad", [True, False])
def test_split_sampling_matches_one_call_values_and_gradients(plane_scene, consistency_grad):
    s = plane_scene
    base = (s.disp_l1 * 1.05, s.disp_l2 * 0.97, s.sf_fwd + 0.05, s.sf_bwd - 0.03)
    new = [t.clone().requires_grad_(True) for t in base]
    ref = [t.clone().requires_grad_(True) for t in base]
    terms = scene_flow_loss(s.img_l1, s.img_l2, *new, s.K, disocclusion=False, consistency_grad=consistency_grad)
    image, points, consistency = _single_sampling_terms(s, *ref)
    for got, want in ((terms.image, image), (terms.points, points), (terms.consistency, consistency)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    # The consistency term carries a gradient only when asked for; weighted 0 it adds nothing.
    assert (terms.consistency.grad_fn is not None) == consistency_grad
    weight = 0.5 if consistency_grad else 0.0
    (terms.image + terms.points + weight * terms.consistency).backward()
    (image + points + weight * consistency).backward()
    for a, b in zip(new, ref):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-12)


def test_bad_inputs_raise(plane_scene):
    s = plane_scene
    with pytest.raises(ValueError, match="3 channel"):
        scene_flow_loss(s.img_l1, s.img_l2, s.disp_l1, s.disp_l2, s.disp_l1, s.sf_bwd, s.K)
    with pytest.raises(ValueError, match="spatial size"):
        scene_flow_loss(s.img_l1, s.img_l2, s.disp_l1[..., :-1], s.disp_l2, s.sf_fwd, s.sf_bwd, s.K)
    with pytest.raises(ValueError, match="3, 3"):
        scene_flow_loss(s.img_l1, s.img_l2, s.disp_l1, s.disp_l2, s.sf_fwd, s.sf_bwd, s.K[0])
    with pytest.raises(ValueError, match="one .3, 3. matrix per batch"):
        scene_flow_loss(s.img_l1, s.img_l2, s.disp_l1, s.disp_l2, s.sf_fwd, s.sf_bwd, s.K.expand(2, 3, 3))


def test_out_of_image_zero_keeps_the_out_of_view_matches_with_zeroed_samples(scene_factory):
    # The exact rigid motion: every in-image match has zero point error, so with "zero" the point term is the
    # out-of-view pixels' |P + s - 0| / |P| (about 1 each) averaged over the stereo masks (no disocclusion masks).
    s = scene_factory(translation=(0.4, 0.0, -0.4))
    exclude = _loss(s, disocclusion=False)
    zero = _loss(s, disocclusion=False, out_of_image="zero")
    coords, _ = ops.project_scene_flow(s.disp_l1, s.sf_fwd, s.K)
    _, inside = ops.bilinear_sample(s.img_l2, coords)
    out_of_view = 1 - inside.mean()
    assert exclude.points < 1e-8 and out_of_view > 0.02
    assert zero.points > 0.9 * out_of_view and zero.image > exclude.image
    assert torch.equal(zero.smoothness, exclude.smoothness)
    with pytest.raises(ValueError, match="out_of_image must be one of"):
        _loss(s, out_of_image="nan")
    with pytest.raises(ValueError, match="splat_rule must be one of"):
        _loss(s, splat_rule="atomic")
