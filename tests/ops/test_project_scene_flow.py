"""raft_msf.ops.project_scene_flow: C++ kernel against the reference, gradients, errors."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from raft_msf.ops import project_scene_flow, reference, reference_mode

DTYPES = [torch.float32, torch.float64]
# coords are pixels (up to ~1e3), computed with a different but equivalent formula
# (Z p~ + K s instead of K (Z K^-1 p~ + s)): relative tolerances.
TOL = {torch.float32: dict(rtol=2e-5, atol=2e-4), torch.float64: dict(rtol=1e-10, atol=1e-9)}
GRAD_TOL = {torch.float32: dict(rtol=1e-4, atol=1e-4), torch.float64: dict(rtol=1e-9, atol=1e-9)}


def intrinsics(b, h, w, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    fx = 0.87 * w * (1 + 0.1 * torch.rand(b, generator=g, dtype=dtype))
    fy = fx * (1 + 0.05 * torch.rand(b, generator=g, dtype=dtype))
    K = torch.zeros(b, 3, 3, dtype=dtype)
    K[:, 0, 0], K[:, 1, 1] = fx, fy
    K[:, 0, 2] = (w - 1) / 2 + torch.rand(b, generator=g, dtype=dtype)
    K[:, 1, 2] = (h - 1) / 2 + torch.rand(b, generator=g, dtype=dtype)
    K[:, 2, 2] = 1
    return K


def geometry(b, h, w, dtype, seed=0, sf_scale=0.3):
    """disp in [0.02, 0.25] (depth ~2-25 m, away from the clamps), sf ~ N(0, sf_scale) metres."""
    g = torch.Generator().manual_seed(seed)
    disp = 0.02 + 0.23 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    sf = sf_scale * torch.randn(b, 3, h, w, generator=g, dtype=dtype)
    return disp, sf, intrinsics(b, h, w, dtype, seed)


def grads(fn, inputs, seed=1):
    """Outputs and input gradients of sum(out * random) for every output of fn."""
    inputs = [t.detach().clone().requires_grad_(True) for t in inputs]
    outs = fn(*inputs)
    g = torch.Generator().manual_seed(seed)
    loss = sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in outs)
    return outs, torch.autograd.grad(loss, inputs)


def pixel_grid(b, h, w, dtype):
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    return torch.stack([xs, ys]).expand(b, 2, h, w)


class TestProjectSceneFlow:
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", [(2, 5, 7), (1, 1, 1), (3, 1, 9), (1, 8, 1), (2, 16, 33)])
    def test_values(self, dtype, shape):
        disp, sf, K = geometry(*shape, dtype=dtype, seed=sum(shape))
        coords, flow = project_scene_flow(disp, sf, K)
        ref_coords, ref_flow = reference.project_scene_flow(disp, sf, K)
        assert coords.shape == (shape[0], 2, shape[1], shape[2]) and coords.dtype == dtype
        assert coords.is_contiguous() and flow.is_contiguous()
        torch.testing.assert_close(coords, ref_coords, **TOL[dtype])
        torch.testing.assert_close(flow, ref_flow, **TOL[dtype])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_backward(self, dtype):
        disp, sf, K = geometry(2, 6, 9, dtype=dtype, seed=3)
        (c, f), (gd, gs) = grads(lambda d, s: project_scene_flow(d, s, K), [disp, sf])
        (rc, rf), (rgd, rgs) = grads(lambda d, s: reference.project_scene_flow(d, s, K), [disp, sf])
        torch.testing.assert_close(gd, rgd, **GRAD_TOL[dtype])
        torch.testing.assert_close(gs, rgs, **GRAD_TOL[dtype])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_non_contiguous(self, dtype):
        disp, sf, K = geometry(2, 6, 5, dtype=dtype, seed=4)
        # permuted storage (channels-last-like), same values
        disp_nc = disp.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
        sf_nc = sf.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
        K_nc = K.transpose(1, 2).contiguous().transpose(1, 2)
        assert not sf_nc.is_contiguous() and not K_nc.is_contiguous()
        for a, b in zip(project_scene_flow(disp_nc, sf_nc, K_nc), project_scene_flow(disp, sf, K)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        (_, _), (gd, gs) = grads(lambda d, s: project_scene_flow(d, s, K_nc), [disp_nc, sf_nc])
        (_, _), (rgd, rgs) = grads(lambda d, s: reference.project_scene_flow(d, s, K), [disp, sf])
        torch.testing.assert_close(gd, rgd, **GRAD_TOL[dtype])
        torch.testing.assert_close(gs, rgs, **GRAD_TOL[dtype])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_zero_scene_flow_gives_pixel_grid(self, dtype):
        disp, _, K = geometry(2, 4, 6, dtype=dtype, seed=5)
        disp[0, 0, 0, :3] = 0.0  # depth clamps to max_depth: the grid still maps to itself
        disp[1, 0, 1, :2] = -1.0  # depth clamps to min_depth
        coords, flow = project_scene_flow(disp, torch.zeros(2, 3, 4, 6, dtype=dtype), K)
        torch.testing.assert_close(coords, pixel_grid(2, 4, 6, dtype), rtol=0, atol=1e-4)
        assert flow.abs().max() < 1e-4

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_x_translation(self, dtype):
        # sf = (t, 0, 0) at depth Z moves every pixel by f_x t / Z = t d W / b in x, 0 in y
        b, h, w, t = 2, 3, 5, 0.25
        disp = torch.full((b, 1, h, w), 0.1, dtype=dtype)
        sf = torch.zeros(b, 3, h, w, dtype=dtype)
        sf[:, 0] = t
        K = intrinsics(b, h, w, dtype)
        _, flow = project_scene_flow(disp, sf, K, baseline=0.5)
        expected = t * 0.1 * w / 0.5
        torch.testing.assert_close(flow[:, 0], torch.full((b, h, w), expected, dtype=dtype), rtol=1e-5, atol=1e-5)
        assert flow[:, 1].abs().max() < 1e-5

    def test_clamps_match_reference_gradients(self):
        dtype = torch.float64
        disp, sf, K = geometry(1, 3, 8, dtype=dtype, seed=6)
        disp[0, 0, 0, 0] = 0.0  # Z = max_depth (clamped)
        disp[0, 0, 0, 1] = -0.3  # Z = min_depth (clamped)
        disp[0, 0, 0, 2] = 1e-4  # raw depth above max
        sf[0, 2, 1, :4] = -50.0  # z' behind the camera: divided by min_depth
        (c, _), (gd, gs) = grads(lambda d, s: project_scene_flow(d, s, K), [disp, sf])
        (rc, _), (rgd, rgs) = grads(lambda d, s: reference.project_scene_flow(d, s, K), [disp, sf])
        torch.testing.assert_close(c, rc, rtol=1e-10, atol=1e-6)
        assert torch.all(gd[0, 0, 0, :3] == 0)
        torch.testing.assert_close(gd, rgd, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(gs, rgs, rtol=1e-9, atol=1e-9)
        assert torch.isfinite(c).all()

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_gradcheck(self, seed):
        disp, sf, K = geometry(2, 3, 4, dtype=torch.float64, seed=seed)
        disp.requires_grad_(True)
        sf.requires_grad_(True)
        assert torch.autograd.gradcheck(lambda d, s: project_scene_flow(d, s, K, 0.54, 1e-3, 80.0), (disp, sf))

    @pytest.mark.parametrize("which", [0, 1])
    def test_gradient_of_one_input_only(self, which):
        disp, sf, K = geometry(1, 3, 4, dtype=torch.float64, seed=7)
        inputs = [disp.clone(), sf.clone()]
        inputs[which].requires_grad_(True)
        coords, flow = project_scene_flow(*inputs, K)
        (g,) = torch.autograd.grad((flow * flow).sum(), [inputs[which]])
        ref_inputs = [disp.clone(), sf.clone()]
        ref_inputs[which].requires_grad_(True)
        _, ref_flow = reference.project_scene_flow(*ref_inputs, K)
        (rg,) = torch.autograd.grad((ref_flow * ref_flow).sum(), [ref_inputs[which]])
        torch.testing.assert_close(g, rg, rtol=1e-9, atol=1e-9)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_empty_batch(self, dtype):
        disp, sf, K = geometry(0, 4, 5, dtype=dtype)
        coords, flow = project_scene_flow(disp.requires_grad_(True), sf, K)
        assert coords.shape == (0, 2, 4, 5) and flow.shape == (0, 2, 4, 5)
        (coords.sum() + flow.sum()).backward()
        assert disp.grad.shape == disp.shape

    def test_non_finite_inputs_do_not_crash(self):
        disp, sf, K = geometry(1, 3, 4, dtype=torch.float32)
        disp[0, 0, 0, :2] = float("nan")
        disp[0, 0, 1, 0] = float("inf")
        sf[0, :, 2, 0] = float("-inf")
        sf[0, 0, 2, 1] = 1e30
        coords, flow = project_scene_flow(disp, sf, K)
        ref_coords, _ = reference.project_scene_flow(disp, sf, K)
        torch.testing.assert_close(coords, ref_coords, rtol=1e-5, atol=1e-4, equal_nan=True)

    @pytest.mark.parametrize("requires_grad", [False, True])
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_opcheck(self, requires_grad, dtype):
        disp, sf, K = geometry(2, 3, 5, dtype=dtype, seed=8)
        args = (disp.requires_grad_(requires_grad), sf.requires_grad_(requires_grad), K, 0.54, 1e-3, 80.0)
        torch.library.opcheck(torch.ops.raft_msf.project_scene_flow.default, args)

    def test_opcheck_backward_op(self):
        disp, sf, K = geometry(2, 3, 5, dtype=torch.float64, seed=9)
        grad = torch.randn(2, 2, 3, 5, dtype=torch.float64)
        torch.library.opcheck(torch.ops.raft_msf._project_scene_flow_backward.default,
                              (grad, disp, sf, K, 0.54, 1e-3, 80.0))


BAD_CASES = [
    (lambda d, s, K: (d[0], s, K), {}, "disp must be a 4-D (B, 1, H, W) tensor, got 3-D"),
    (lambda d, s, K: (d, s[:, :2], K), {}, "sf must have channels (dim 1) = 3, got 2"),
    (lambda d, s, K: (d.expand(-1, 2, -1, -1), s, K), {}, "disp must have channels (dim 1) = 1, got 2"),
    (lambda d, s, K: (d, s[:1], K), {}, "disp and sf must have the same batch size, got 2 and 1"),
    (lambda d, s, K: (d, s, K[:1]), {}, "disp and K must have the same batch size, got 2 and 1"),
    (lambda d, s, K: (d, s, K[:, :2]), {}, "K must be a (B, 3, 3) intrinsics tensor, got shape (2, 2, 3)"),
    (lambda d, s, K: (d, s[..., :3], K), {}, "disp and sf must have the same spatial size"),
    (lambda d, s, K: (d, s.double(), K), {}, "disp and sf must have the same dtype"),
    (lambda d, s, K: (d, s, K.double()), {}, "disp and K must have the same dtype"),
    (lambda d, s, K: (d.half(), s.half(), K.half()), {}, "disp must be float32 or float64, got"),
    (lambda d, s, K: (d, s, K), {"baseline": 0.0}, "baseline must be a positive finite number"),
    (lambda d, s, K: (d, s, K), {"min_depth": 0.0}, "min_depth must be a positive finite number"),
    (lambda d, s, K: (d, s, K), {"min_depth": 5.0, "max_depth": 5.0}, "max_depth must be finite and greater"),
]


class TestProjectSceneFlowErrors:
    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("make, kwargs, message", BAD_CASES)
    def test_bad_arguments(self, make, kwargs, message, forced_reference):
        disp, sf, K = geometry(2, 4, 5, dtype=torch.float32)
        with reference_mode(forced_reference):
            with pytest.raises(RuntimeError) as info:
                project_scene_flow(*make(disp, sf, K), **kwargs)
        assert message in str(info.value)

    def test_non_positive_focal_length(self):
        disp, sf, K = geometry(2, 4, 5, dtype=torch.float32)
        K[1, 1, 1] = 0.0
        with pytest.raises(RuntimeError, match=r"K must have positive focal lengths .* in batch element 1"):
            project_scene_flow(disp, sf, K)

    def test_singular_intrinsics(self):
        disp, sf, K = geometry(1, 4, 5, dtype=torch.float64)
        K[0, 2, 2] = 0.0
        with pytest.raises(RuntimeError, match="K must be a finite invertible matrix"):
            project_scene_flow(disp, sf, K)


@settings(max_examples=40, deadline=None)
@given(
    b=st.integers(0, 2), h=st.integers(1, 6), w=st.integers(1, 6), seed=st.integers(0, 2**16),
    special=st.sampled_from([None, float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 0.0]),
    double=st.booleans(),
)
def test_fuzz_against_reference(b, h, w, seed, special, double):
    dtype = torch.float64 if double else torch.float32
    disp, sf, K = geometry(b, h, w, dtype=dtype, seed=seed, sf_scale=3.0)
    if special is not None and b > 0:
        g = torch.Generator().manual_seed(seed)
        disp.view(-1)[torch.randint(disp.numel(), (1,), generator=g)] = special
        sf.view(-1)[torch.randint(sf.numel(), (2,), generator=g)] = special
    coords, flow = project_scene_flow(disp, sf, K)
    ref_coords, ref_flow = reference.project_scene_flow(disp, sf, K)
    # behind-camera points divided by min_depth reach ~1e6 px: relative tolerance
    torch.testing.assert_close(coords, ref_coords, rtol=1e-4 if not double else 1e-9, atol=1e-3, equal_nan=True)
