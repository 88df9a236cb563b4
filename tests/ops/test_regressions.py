"""Regression tests of the ops hardening (issue 10): one test per defect, named after what it guards."""

from __future__ import annotations

import warnings

import pytest
import torch

import raft_msf.ops as ops
from raft_msf.ops import reference

from tests._testing import assert_close, pixel_grid

F64 = torch.float64
_ops = torch.ops.raft_msf


def _intrinsics(b=1, dtype=F64):
    return torch.tensor([[5.0, 0, 2], [0, 5.0, 1], [0, 0, 1]], dtype=dtype).expand(b, 3, 3).contiguous()


def _fmaps(b=1, c=3, h=4, w=5, dtype=F64, seed=0):
    g = torch.Generator().manual_seed(seed)
    f1 = torch.randn(b, c, h, w, generator=g, dtype=dtype).requires_grad_()
    f2 = torch.randn(b, c, h, w, generator=g, dtype=dtype).requires_grad_()
    coords = (pixel_grid(b, h, w, dtype) + 1.5 * torch.randn(b, 2, h, w, generator=g, dtype=dtype)).requires_grad_()
    return f1, f2, coords


# 1 ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_forward_splat_backward_with_zero_channel_values_gives_zero_flow_gradient(dtype):
    flow = torch.randn(2, 2, 9, 3, dtype=dtype, requires_grad=True)
    values = torch.randn(2, 0, 9, 3, dtype=dtype, requires_grad=True)
    out = ops.forward_splat(flow, values)
    assert out.shape == (2, 0, 9, 3)
    g_flow, g_values = torch.autograd.grad(out.sum(), (flow, values))
    assert torch.equal(g_flow, torch.zeros_like(flow))
    assert g_values.shape == values.shape
    # the private op directly: values given (empty) is not "values is None"
    g_flow2, _ = _ops._forward_splat_backward(torch.randn(2, 0, 9, 3, dtype=dtype), flow.detach(),
                                               values.detach(), True, False)
    assert torch.equal(g_flow2, torch.zeros_like(flow))


# 2 ----------------------------------------------------------------------------------------------


def _fused_args():
    coords = torch.rand(1, 2, 2, 3, dtype=F64) * 3
    pyramid = [torch.randn(6, 4, 4, dtype=F64), torch.randn(6, 2, 2, dtype=F64)]
    fmap1_cl = torch.randn(1, 6, 3, dtype=F64)
    fmap2_cl = [torch.randn(1, 4, 4, 3, dtype=F64), torch.randn(1, 2, 2, 3, dtype=F64)]
    return pyramid, fmap1_cl, fmap2_cl, coords


PRIVATE_BAD_CALLS = [
    ("fused fmap1_cl rows", lambda p, f1, f2, c: _ops._corr_lookup_fused(p, f1[:, :2], f2, c, 1),
     "fmap1_cl must have shape"),
    ("fused fmap2_cl dims", lambda p, f1, f2, c: _ops._corr_lookup_fused(p, f1, [f2[0], f2[0]], c, 1),
     r"fmap2_cl\[1\] must have the target dims"),
    ("fused fmap2_cl channels", lambda p, f1, f2, c: _ops._corr_lookup_fused(p, f1, [f2[0][..., :2], f2[1]], c, 1),
     r"fmap2_cl\[0\] must be a 4-D"),
    ("fused backward fmap1_cl rows",
     lambda p, f1, f2, c: _ops._corr_lookup_fused_backward(torch.zeros(1, 18, 2, 3, dtype=F64), f1[:, :5], f2, c, 1,
                                                           True, True, True), "fmap1_cl must have shape"),
    ("fused backward fmap2_cl batch",
     lambda p, f1, f2, c: _ops._corr_lookup_fused_backward(torch.zeros(1, 18, 2, 3, dtype=F64), f1,
                                                           [f2[0].expand(2, 4, 4, 3), f2[1]], c, 1, True, True, True),
     r"fmap2_cl\[0\] must be a 4-D"),
    ("fused backward radius",
     lambda p, f1, f2, c: _ops._corr_lookup_fused_backward(torch.zeros(1, 18, 2, 3, dtype=F64), f1, f2, c, -1,
                                                           True, True, True), "radius must be >= 0"),
    ("alt backward fmap1 only, wrong shape",
     lambda p, f1, f2, c: _ops._corr_lookup_alt_backward(torch.zeros(1, 18, 2, 3, dtype=F64),
                                                         torch.randn(1, 3, 1, 1, dtype=F64), None, c, [1, 3, 2, 3],
                                                         [1, 3, 4, 4], 2, 1, 1.0, False, True, False),
     "fmap1 must have shape fmap1_size"),
    ("alt backward fmap2 only, wrong shape",
     lambda p, f1, f2, c: _ops._corr_lookup_alt_backward(torch.zeros(1, 18, 2, 3, dtype=F64), None,
                                                         torch.randn(1, 3, 2, 2, dtype=F64), c, [1, 3, 2, 3],
                                                         [1, 3, 4, 4], 2, 1, 1.0, True, False, False),
     "fmap2 must have shape fmap2_size"),
    ("alt backward coords vs sizes",
     lambda p, f1, f2, c: _ops._corr_lookup_alt_backward(torch.zeros(1, 18, 2, 3, dtype=F64),
                                                         torch.randn(1, 3, 3, 3, dtype=F64), None, c, [1, 3, 3, 3],
                                                         [1, 3, 4, 4], 2, 1, 1.0, False, True, False),
     "coords must have shape"),
    ("pyramid backward fmap1 vs size",
     lambda p, f1, f2, c: _ops._corr_pyramid_backward([torch.zeros(6, 4, 4, dtype=F64)], torch.randn(1, 3, 2, 2, dtype=F64),
                                                      None, [1, 3, 2, 3], [1, 3, 4, 4], 1.0),
     "fmap1 must have shape fmap1_size"),
    ("pyramid backward sizes disagree",
     lambda p, f1, f2, c: _ops._corr_pyramid_backward([torch.zeros(6, 4, 4, dtype=F64)], None, None, [1, 3, 2, 3],
                                                      [1, 2, 4, 4], 1.0),
     "same batch size and channel count"),
]


@pytest.mark.parametrize("case", PRIVATE_BAD_CALLS, ids=[c[0] for c in PRIVATE_BAD_CALLS])
def test_private_ops_check_every_operand_they_read(case):
    _, call, match = case
    with pytest.raises(RuntimeError, match=match):
        call(*_fused_args())


# 3 ----------------------------------------------------------------------------------------------


def _corr_cases():
    def lookup(f1, f2, c):
        return ops.corr_lookup(ops.corr_pyramid(f1, f2, 2), c, 1)

    def alt(f1, f2, c):
        return ops.corr_lookup_alt(f1, f2, c, 2, 1)

    def block(mode):
        return lambda f1, f2, c: ops.CorrBlock(f1, f2, 2, 1, fused_backward=mode)(c)

    def pyramid_only(f1, f2, c):
        return torch.cat([level.flatten() for level in ops.corr_pyramid(f1, f2, 2)])

    def lookup_only(f1, f2, c):  # the pyramid as a leaf: corr_lookup's own backward
        levels = [level.detach().requires_grad_() for level in ops.corr_pyramid(f1, f2, 2)]
        return ops.corr_lookup(levels, c, 1), levels

    return {"corr_pyramid": pyramid_only, "corr_pyramid->corr_lookup": lookup, "corr_lookup_alt": alt,
            "CorrBlock(False)": block(False), "CorrBlock(per_lookup)": block("per_lookup"),
            "CorrBlock(True)": block(True), "corr_lookup": lookup_only}


@pytest.mark.parametrize("name", list(_corr_cases()))
def test_double_backward_of_correlation_ops_is_a_clear_error(name):
    f1, f2, c = _fmaps()
    out = _corr_cases()[name](f1, f2, c)
    inputs = [f1, f2, c]
    if isinstance(out, tuple):
        out, inputs = out[0], out[1] + [c]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's "autograd kernel was not registered" warning fails the test
        with pytest.raises(RuntimeError, match="not differentiable|does not support double backward"):
            grads = torch.autograd.grad((out ** 2).sum(), inputs, create_graph=True, allow_unused=True)
            torch.autograd.grad(sum(g.sum() for g in grads if g is not None and g.requires_grad), inputs,
                                allow_unused=True)


def test_corr_lookup_alt_first_order_gradients_with_create_graph_are_right():
    f1, f2, c = _fmaps()
    out = ops.corr_lookup_alt(f1, f2, c, 2, 1)
    grads = torch.autograd.grad((out ** 2).sum(), [f1, f2, c], create_graph=True)
    expected = torch.autograd.grad((ops.corr_lookup_alt(f1, f2, c, 2, 1) ** 2).sum(), [f1, f2, c])
    for g, e in zip(grads, expected):
        assert torch.equal(g.detach(), e)


# 4 ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", [True, "per_lookup", False])
@pytest.mark.parametrize("built_in_reference_mode", [False, True])
def test_corr_block_reference_path_differentiates_the_features(mode, built_in_reference_mode):
    f1, f2, c = _fmaps()
    w = torch.randn(1, 18, 4, 5, dtype=F64)
    expected = torch.autograd.grad((ops.CorrBlock(f1, f2, 2, 1, fused_backward=mode)(c) * w).sum(), [f1, f2, c])
    with ops.reference_mode(built_in_reference_mode):
        block = ops.CorrBlock(f1, f2, 2, 1, fused_backward=mode)
    with ops.reference_mode():
        out = block(c)
    assert out.requires_grad
    got = torch.autograd.grad((out * w).sum(), [f1, f2, c])
    for g, e in zip(got, expected):
        assert_close(g, e)


# 5 ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("forced_reference", [False, True])
@pytest.mark.parametrize("op", ["project_scene_flow", "warp_by_scene_flow"])
def test_k_that_requires_grad_is_a_clear_error_on_both_paths(op, forced_reference):
    disp = torch.full((1, 1, 3, 4), 0.05, dtype=F64)
    sf = torch.zeros(1, 3, 3, 4, dtype=F64)
    K = _intrinsics().requires_grad_()
    args = (disp, sf, K) if op == "project_scene_flow" else (torch.randn(1, 2, 3, 4, dtype=F64), disp, sf, K)
    with ops.reference_mode(forced_reference), pytest.raises(RuntimeError, match="K is not differentiable"):
        getattr(ops, op)(*args)
    with torch.no_grad(), ops.reference_mode(forced_reference):  # no autograd: nothing to refuse
        getattr(ops, op)(*args)


@pytest.mark.parametrize("only_k", [True, False])
def test_registered_projection_op_refuses_a_k_gradient_in_backward(only_k):
    disp = torch.full((1, 1, 3, 4), 0.05, dtype=F64, requires_grad=not only_k)
    K = _intrinsics().requires_grad_()
    coords, _ = _ops.project_scene_flow(disp, torch.zeros(1, 3, 3, 4, dtype=F64), K, 0.54, 1e-3, 80.0)
    with pytest.raises(RuntimeError, match="K is not differentiable"):
        coords.sum().backward()
    warped, _ = _ops.warp_by_scene_flow(torch.randn(1, 1, 3, 4, dtype=F64), disp, torch.zeros(1, 3, 3, 4, dtype=F64), K,
                                        0.54, 1e-3, 80.0)
    with pytest.raises(RuntimeError, match="K is not differentiable"):
        warped.sum().backward()


# 6 ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("forced_reference", [False, True])
@pytest.mark.parametrize("disp_value", [-1e-8, 1e-300, -1e-300, -0.5, float("nan")])
def test_disp_gradient_is_exactly_zero_where_the_depth_clamp_is_active(disp_value, forced_reference):
    disp = torch.tensor([disp_value, 0.1], dtype=F64).view(1, 1, 1, 2).requires_grad_()
    sf = torch.zeros(1, 3, 1, 2, dtype=F64)
    image = torch.randn(1, 2, 1, 2, dtype=F64)
    with ops.reference_mode(forced_reference):
        coords, flow = ops.project_scene_flow(disp, sf, _intrinsics())
        g_proj, = torch.autograd.grad(coords.sum() + flow.sum(), disp)
        warped, _ = ops.warp_by_scene_flow(image, disp, sf, _intrinsics())
        g_warp, = torch.autograd.grad(warped.sum(), disp)
    for g in (g_proj, g_warp):
        assert g[0, 0, 0, 0].item() == 0.0
        assert torch.isfinite(g).all()


# 7 ----------------------------------------------------------------------------------------------


ZERO_CHANNEL_CASES = {
    "corr_lookup_alt": lambda f1, f2, c: ops.corr_lookup_alt(f1, f2, c, 3, 1),
    "AlternateCorrBlock": lambda f1, f2, c: ops.AlternateCorrBlock(f1, f2, 3, 1)(c),
    "CorrBlock(per_lookup)": lambda f1, f2, c: ops.CorrBlock(f1, f2, 3, 1, fused_backward="per_lookup")(c),
    "CorrBlock(True)": lambda f1, f2, c: ops.CorrBlock(f1, f2, 3, 1)(c),
    "CorrBlock(False)": lambda f1, f2, c: ops.CorrBlock(f1, f2, 3, 1, fused_backward=False)(c),
    "corr_pyramid->corr_lookup": lambda f1, f2, c: ops.corr_lookup(ops.corr_pyramid(f1, f2, 3), c, 1),
}


@pytest.mark.parametrize("name", list(ZERO_CHANNEL_CASES))
def test_zero_channels_with_several_levels_give_zeros(name):
    f1, f2, c = _fmaps(b=2, c=0, h=5, w=8)
    out = ZERO_CHANNEL_CASES[name](f1, f2, c)
    expected = reference.corr_lookup(reference.corr_pyramid(f1.detach(), f2.detach(), 3, 1.0), c.detach(), 1)
    assert out.shape == expected.shape == (2, 27, 5, 8)
    assert torch.equal(out, torch.zeros_like(out)) and torch.equal(expected, torch.zeros_like(expected))
    grads = torch.autograd.grad(out.sum(), [f1, f2, c], allow_unused=True)
    assert grads[0].shape == f1.shape and grads[1].shape == f2.shape
    assert grads[2] is None or torch.equal(grads[2], torch.zeros_like(c))


# 8 ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [float("inf"), float("-inf"), float("nan")])
def test_reference_drops_taps_outside_the_map_instead_of_multiplying_them_by_zero(bad):
    image = torch.randn(1, 2, 3, 4, dtype=F64)
    image[:, :, 0, 0] = bad  # a border pixel that the clamped index of an outside tap reads
    # points whose taps all lie outside, next to that pixel: x = -1.5 (row 0) and y = -1.5 (column 0.5)
    coords = torch.tensor([-1.5, 0.5, 0.0, -1.5], dtype=F64).view(1, 2, 1, 2).requires_grad_()
    got, _ = ops.bilinear_sample(image, coords)
    ref, _ = reference.bilinear_sample(image, coords)
    assert torch.equal(ref, torch.zeros_like(ref)) and torch.equal(got, torch.zeros_like(got))
    g_ref, = torch.autograd.grad(ref.sum(), coords)
    g_got, = torch.autograd.grad(got.sum(), coords)
    assert torch.isfinite(g_ref).all()
    assert_close(g_ref, g_got)
    # forward_splat: a non-finite value carried outside the map is dropped on both paths
    values = torch.randn(1, 1, 2, 2, dtype=F64)
    values[0, 0, 0, 0] = bad
    flow = torch.zeros(1, 2, 2, 2, dtype=F64)
    flow[0, 0, 0, 0] = -5.0
    splat, ref_splat = ops.forward_splat(flow, values), reference.forward_splat(flow, values)
    assert torch.isfinite(ref_splat).all()
    assert_close(splat, ref_splat)


# 9 ----------------------------------------------------------------------------------------------


def _thread_case_outputs(threads: int):
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    dt = torch.float32
    out = {}
    for b in (1, 2):
        h, w = 20, 28  # B*H*W >= 2 * 128 query rows: several scatter chunks
        f1 = torch.randn(b, 8, h, w, generator=g, dtype=dt).requires_grad_()
        f2 = torch.randn(b, 8, h, w, generator=g, dtype=dt).requires_grad_()
        c = (torch.rand(b, 2, h, w, generator=g, dtype=dt) * torch.tensor([w, h]).view(1, 2, 1, 1)).requires_grad_()
        cases = {
            "CorrBlock(False)": lambda: ops.CorrBlock(f1, f2, 3, 2, fused_backward=False)(c),
            "CorrBlock(per_lookup)": lambda: ops.CorrBlock(f1, f2, 3, 2, fused_backward="per_lookup")(c),
            "CorrBlock(True)": lambda: ops.CorrBlock(f1, f2, 3, 2)(c),
            "corr_lookup_alt": lambda: ops.corr_lookup_alt(f1, f2, c, 3, 2),
        }
        for name, fn in cases.items():
            o = fn()
            wgt = torch.randn(o.shape, generator=g, dtype=dt)
            out[name, b] = [o, *torch.autograd.grad((o * wgt).sum(), [f1, f2, c])]
        image = torch.randn(b, 3, h, w, generator=g, dtype=dt).requires_grad_()
        samples, _ = ops.bilinear_sample(image, c)
        out["bilinear_sample", b] = [samples, *torch.autograd.grad((samples ** 2).sum(), [image, c])]
        flow = (3 * torch.randn(b, 2, h, w, generator=g, dtype=dt)).requires_grad_()
        splat = ops.forward_splat(flow, image)
        out["forward_splat", b] = [splat, *torch.autograd.grad((splat ** 2).sum(), [flow, image])]
        big1, big2 = torch.randn(b, 64, 30, 40, generator=g, dtype=dt), torch.randn(b, 64, 30, 40, generator=g, dtype=dt)
        out["corr_pyramid (GEMM)", b] = ops.corr_pyramid(big1, big2, 3)
        disp = (0.02 + 0.2 * torch.rand(b, 1, h, w, generator=g, dtype=dt)).requires_grad_()
        sf = (0.3 * torch.randn(b, 3, h, w, generator=g, dtype=dt)).requires_grad_()
        K = torch.tensor([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]], dtype=dt).expand(b, 3, 3)
        warped, _ = ops.warp_by_scene_flow(image, disp, sf, K)
        out["warp_by_scene_flow", b] = [warped, *torch.autograd.grad((warped ** 2).sum(), [image, disp, sf])]
    return out


def test_outputs_and_gradients_have_the_same_bits_on_1_2_and_3_threads(num_threads):
    runs = {t: _thread_case_outputs(t) for t in (1, 2, 3)}
    for key, tensors in runs[1].items():
        for t in (2, 3):
            for i, (a, b) in enumerate(zip(tensors, runs[t][key])):
                assert torch.equal(a, b), f"{key} tensor {i}: {t} threads differ from 1 thread"


# 10 ---------------------------------------------------------------------------------------------


class _TinyRaft(torch.nn.Module):
    """A RAFT-style recurrent refinement: encoder, one CorrBlock (default mode), iterated lookups."""

    def __init__(self):
        super().__init__()
        self.encoder = torch.nn.Conv2d(3, 8, 3, padding=1)
        self.update = torch.nn.Conv2d(2 * 9, 2, 1)

    def forward(self, image1, image2, coords):
        block = ops.CorrBlock(self.encoder(image1), self.encoder(image2), num_levels=2, radius=1)
        for _ in range(3):
            coords = coords + self.update(block(coords))
        return coords


def test_compiled_raft_style_model_with_the_default_corr_block_matches_eager():
    torch.manual_seed(0)
    model = _TinyRaft().double()
    image1, image2 = torch.randn(1, 3, 8, 10, dtype=F64), torch.randn(1, 3, 8, 10, dtype=F64)
    coords = pixel_grid(1, 8, 10, F64)
    eager = model(image1, image2, coords)
    eager_grads = torch.autograd.grad(eager.square().sum(), list(model.parameters()))
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    out = compiled(image1, image2, coords)
    grads = torch.autograd.grad(out.square().sum(), list(model.parameters()))
    assert_close(out, eager)
    for g, e in zip(grads, eager_grads):
        assert_close(g, e, scale=10)
