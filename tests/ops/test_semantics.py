"""The ops' semantics list of docs/ops.md, sentence by sentence: every sentence S1..S11 has tests here
or names the tests elsewhere that check it, and docs/ops.md holds exactly these sentences."""

from __future__ import annotations

import importlib
import math
import re
from pathlib import Path

import pytest
import torch

import raft_msf.ops as ops

from tests._testing import pixel_grid

F64 = torch.float64
SEMANTICS_DOC = Path(__file__).resolve().parents[2] / "docs" / "ops.md"

# sentence -> the tests that check it ("module::function"; this module's own tests included)
CHECKED_BY = {
    "S1": ["tests.ops.test_semantics::test_s1_bilinear_align_corners_and_outside_taps_dropped"],
    "S2": ["tests.ops.test_semantics::test_s2_dtypes_and_layouts_give_contiguous_outputs",
           "tests.ops.test_fuzz::test_fuzz_correlation", "tests.ops.test_fuzz::test_fuzz_geometry",
           "tests.ops.test_bilinear_sample::TestBilinearSampleErrors",
           "tests.ops.test_project_scene_flow::TestProjectSceneFlowErrors",
           "tests.ops.test_convex_upsample::TestConvexUpsampleErrors",
           "tests.ops.test_instance_norm::TestInstanceNormErrors",
           "tests.ops.test_corr_lookup::TestCorrLookupChannelsLast",
           "tests.ops.test_gru_gates::TestGruGatesErrors"],
    "S3": ["tests.ops.test_semantics::test_s3_gradients_reach_exactly_the_documented_inputs",
           "tests.ops.test_instance_norm::TestInstanceNormErrors", "tests.ops.test_gru_gates::TestGruGatesErrors"],
    "S4": ["tests.ops.test_regressions::test_k_that_requires_grad_is_a_clear_error_on_both_paths",
           "tests.ops.test_regressions::test_registered_projection_op_refuses_a_k_gradient_in_backward"],
    "S5": ["tests.ops.test_regressions::test_disp_gradient_is_exactly_zero_where_the_depth_clamp_is_active",
           "tests.ops.test_semantics::test_s5_gradients_are_zero_where_the_z_clamp_is_active"],
    "S6": ["tests.ops.test_regressions::test_double_backward_of_correlation_ops_is_a_clear_error",
           "tests.ops.test_semantics::test_s6_warping_double_backward_raises",
           "tests.ops.test_convex_upsample::TestConvexUpsampleGradients"],
    "S7": ["tests.ops.test_semantics::test_s7_non_finite_and_far_coordinates_give_zeros_and_zero_gradients",
           "tests.ops.test_fuzz::test_fuzz_bilinear_sample"],
    "S8": ["tests.ops.test_regressions::test_reference_drops_taps_outside_the_map_instead_of_multiplying_them_by_zero",
           "tests.ops.test_semantics::test_s8_non_finite_value_inside_propagates_on_both_paths"],
    "S9": ["tests.ops.test_regressions::test_outputs_and_gradients_have_the_same_bits_on_1_2_and_3_threads",
           "tests.ops.test_fuzz::test_fuzz_forward_splat",
           "tests.ops.test_convex_upsample::TestConvexUpsampleISA",
           "tests.ops.test_instance_norm::TestInstanceNormISA", "tests.ops.test_fuzz::test_fuzz_instance_norm",
           "tests.ops.test_gru_gates::TestGruGatesValues", "tests.ops.test_fuzz::test_fuzz_gru_gates"],
    "S10": ["tests.ops.test_fuzz::test_fuzz_correlation", "tests.ops.test_fuzz::test_fuzz_geometry",
            "tests.ops.test_regressions::test_corr_block_reference_path_differentiates_the_features"],
    "S11": ["tests.ops.test_fuzz::test_fuzz_covers_every_registered_op",
            "tests.ops.test_corr_lookup::TestCorrLookup",
            "tests.ops.test_regressions::test_compiled_raft_style_model_with_the_default_corr_block_matches_eager",
            "tests.ops.test_instance_norm::TestInstanceNormShapes", "tests.ops.test_gru_gates::TestGruGatesErrors"],
}


def _documented_sentences():
    text = SEMANTICS_DOC.read_text()
    start = text.index("<!-- semantics -->")
    end = text.index("<!-- /semantics -->")
    return re.findall(r"^- \*\*(S\d+)\b", text[start:end], flags=re.M)


def test_documented_semantics_sentences_are_each_checked():
    assert _documented_sentences() == list(CHECKED_BY), "docs/ops.md semantics sentences and CHECKED_BY disagree"
    for sentence, tests in CHECKED_BY.items():
        for ref in tests:
            module, name = ref.split("::")
            assert hasattr(importlib.import_module(module), name), f"{sentence}: {ref} does not exist"


# S1 ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("forced_reference", [False, True])
def test_s1_bilinear_align_corners_and_outside_taps_dropped(forced_reference):
    image = torch.arange(1.0, 13.0, dtype=F64).view(1, 1, 3, 4)  # value = 4 y + x + 1
    coords = torch.tensor([1.25, -0.5, 3.5, 2.0, 0.0, 1.0], dtype=F64).view(1, 2, 1, 3)  # x row, then y row
    with ops.reference_mode(forced_reference):
        samples, mask = ops.bilinear_sample(image, coords)
        flow = torch.zeros(1, 2, 1, 2, dtype=F64)
        flow[0, 0, 0, 1] = 0.5  # pixel (1, 0) lands at x = 1.5: half on x = 1, half on x = 2
        splat = ops.forward_splat(flow)
    # (1.25, 2): interior; (-0.5, 0): half of pixel (0, 0), the outside tap dropped; (3.5, 1): half of (3, 1)
    assert samples.flatten().tolist() == [4 * 2 + 1.25 + 1, 0.5 * 1, 0.5 * (4 + 3 + 1)]
    assert mask.flatten().tolist() == [1.0, 0.0, 0.0]
    assert splat.flatten().tolist() == [1.0, 0.5]  # the half landing on x = 2 is outside the 1 x 2 map


# S2 ---------------------------------------------------------------------------------------------


def _all_ops(dtype, layout):
    g = torch.Generator().manual_seed(3)

    def lay(t):
        if layout == "permuted":
            return t.transpose(-1, -2).contiguous().transpose(-1, -2)
        if layout == "channels_last":
            return t.contiguous(memory_format=torch.channels_last)
        return t

    f1, f2 = lay(torch.randn(1, 3, 4, 6, generator=g, dtype=dtype)), lay(torch.randn(1, 3, 4, 6, generator=g, dtype=dtype))
    coords = lay(pixel_grid(1, 4, 6, dtype) + torch.randn(1, 2, 4, 6, generator=g, dtype=dtype))
    disp = lay(0.05 + 0.1 * torch.rand(1, 1, 4, 6, generator=g, dtype=dtype))
    sf = lay(0.2 * torch.randn(1, 3, 4, 6, generator=g, dtype=dtype))
    K = torch.tensor([[[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]]], dtype=dtype)
    mask = lay(torch.randn(1, 9 * 2 * 2, 4, 6, generator=g, dtype=dtype))  # convex upsampling logits, factor 2
    pyramid = ops.corr_pyramid(f1, f2, 2)
    return {
        "corr_pyramid": pyramid,
        "corr_lookup": [ops.corr_lookup(pyramid, coords, 1)],
        "corr_lookup_alt": [ops.corr_lookup_alt(f1, f2, coords, 2, 1)],
        "CorrBlock": [ops.CorrBlock(f1, f2, 2, 1)(coords)],
        "AlternateCorrBlock": [ops.AlternateCorrBlock(f1, f2, 2, 1)(coords)],
        "bilinear_sample": list(ops.bilinear_sample(f1, coords)),
        "forward_splat": [ops.forward_splat(coords - pixel_grid(1, 4, 6, dtype), f1)],
        "project_scene_flow": list(ops.project_scene_flow(disp, sf, K)),
        "warp_by_scene_flow": list(ops.warp_by_scene_flow(f1, disp, sf, K)),
        "convex_upsample": [ops.convex_upsample(f1, mask, 2, padding) for padding in ("zeros", "replicate")],
    }


@pytest.mark.parametrize("layout", ["contiguous", "permuted", "channels_last"])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_s2_dtypes_and_layouts_give_contiguous_outputs(dtype, layout):
    expected = _all_ops(dtype, "contiguous")
    for name, outs in _all_ops(dtype, layout).items():
        for out, ref in zip(outs, expected[name]):
            assert out.dtype == dtype and out.is_contiguous(), name
            torch.testing.assert_close(out, ref, msg=name)


# S3 ---------------------------------------------------------------------------------------------


def _grad_cases():
    g = torch.Generator().manual_seed(4)
    f = lambda *s: torch.randn(*s, generator=g, dtype=F64)  # noqa: E731
    coords = pixel_grid(1, 3, 4, F64) + 0.3 * f(1, 2, 3, 4)
    K = torch.tensor([[[4.0, 0, 1.5], [0, 4.0, 1.0], [0, 0, 1]]], dtype=F64)
    disp, sf = 0.1 + 0.05 * torch.rand(1, 1, 3, 4, generator=g, dtype=F64), 0.1 * f(1, 3, 3, 4)
    levels = [level.detach() for level in ops.corr_pyramid(f(1, 2, 3, 4), f(1, 2, 3, 4), 2)]
    return {
        "corr_pyramid": (lambda a, b: ops.corr_pyramid(a, b, 2), [f(1, 2, 3, 4), f(1, 2, 3, 4)]),
        "corr_lookup": (lambda c, l0, l1: ops.corr_lookup([l0, l1], c, 1), [coords, *levels]),
        "corr_lookup_alt": (lambda a, b, c: ops.corr_lookup_alt(a, b, c, 2, 1), [f(1, 2, 3, 4), f(1, 2, 3, 4), coords]),
        "CorrBlock(True)": (lambda a, b, c: ops.CorrBlock(a, b, 2, 1)(c), [f(1, 2, 3, 4), f(1, 2, 3, 4), coords]),
        "CorrBlock(per_lookup)": (lambda a, b, c: ops.CorrBlock(a, b, 2, 1, fused_backward="per_lookup")(c),
                                  [f(1, 2, 3, 4), f(1, 2, 3, 4), coords]),
        "CorrBlock(False)": (lambda a, b, c: ops.CorrBlock(a, b, 2, 1, fused_backward=False)(c),
                             [f(1, 2, 3, 4), f(1, 2, 3, 4), coords]),
        "AlternateCorrBlock": (lambda a, b, c: ops.AlternateCorrBlock(a, b, 2, 1)(c), [f(1, 2, 3, 4), f(1, 2, 3, 4), coords]),
        "bilinear_sample": (lambda i, c: ops.bilinear_sample(i, c), [f(1, 2, 3, 4), coords]),
        "forward_splat": (lambda fl, v: ops.forward_splat(fl, v), [0.3 * f(1, 2, 3, 4), f(1, 2, 3, 4)]),
        "project_scene_flow": (lambda d, s: ops.project_scene_flow(d, s, K), [disp, sf]),
        "warp_by_scene_flow": (lambda i, d, s: ops.warp_by_scene_flow(i, d, s, K), [f(1, 2, 3, 4), disp, sf]),
        "convex_upsample": (lambda x, m: ops.convex_upsample(x, m, 2), [f(1, 2, 3, 4), f(1, 9 * 2 * 2, 3, 4)]),
        "convex_upsample(replicate)": (lambda x, m: ops.convex_upsample(x, m, 2, "replicate"),
                                       [f(1, 2, 3, 4), f(1, 9 * 2 * 2, 3, 4)]),
    }


@pytest.mark.parametrize("forced_reference", [False, True])
@pytest.mark.parametrize("name", list(_grad_cases()))
def test_s3_gradients_reach_exactly_the_documented_inputs(name, forced_reference):
    fn, inputs = _grad_cases()[name]
    inputs = [t.clone().requires_grad_() for t in inputs]
    with ops.reference_mode(forced_reference):
        outs = fn(*inputs)
    outs = list(outs) if isinstance(outs, (list, tuple)) else [outs]
    if name in ("bilinear_sample", "warp_by_scene_flow"):
        assert not outs[1].requires_grad, "the mask is not differentiable"
        outs = outs[:1]
    loss = sum((o * torch.randn(o.shape, generator=torch.Generator().manual_seed(1), dtype=F64)).sum() for o in outs)
    grads = torch.autograd.grad(loss, inputs)
    for i, gr in enumerate(grads):
        assert torch.isfinite(gr).all() and gr.abs().sum() > 0, f"{name}: input {i} gets no gradient"


# S5 ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("forced_reference", [False, True])
def test_s5_gradients_are_zero_where_the_z_clamp_is_active(forced_reference):
    disp = torch.full((1, 1, 1, 2), 0.2, dtype=F64, requires_grad=True)
    sf = torch.zeros(1, 3, 1, 2, dtype=F64)
    sf[0, 2, 0, 0] = -100.0  # the point moves behind the camera: z' < min_depth
    sf.requires_grad_()
    K = torch.tensor([[[4.0, 0, 0.0], [0, 4.0, 0.0], [0, 0, 1]]], dtype=F64)  # c = 0: s_z acts through z' only
    with ops.reference_mode(forced_reference):
        coords, _ = ops.project_scene_flow(disp, sf, K)
        g_disp, g_sf = torch.autograd.grad(coords.sum(), (disp, sf))
    assert torch.isfinite(coords).all()
    assert g_sf[0, 2, 0, 0].item() == 0.0  # d coords / d z' is cut by the clamp
    assert g_sf[0, 2, 0, 1].item() != 0.0


# S6 ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["bilinear_sample", "forward_splat", "project_scene_flow", "warp_by_scene_flow"])
def test_s6_warping_double_backward_raises(name):
    fn, inputs = _grad_cases()[name]
    inputs = [t.clone().requires_grad_() for t in inputs]
    out = fn(*inputs)
    out = out[0] if isinstance(out, tuple) else out
    grads = torch.autograd.grad((out ** 2).sum(), inputs, create_graph=True)
    with pytest.raises(RuntimeError, match="not differentiable: double backward"):
        torch.autograd.grad(sum(g.sum() for g in grads), inputs)


# S7 ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("forced_reference", [False, True])
def test_s7_non_finite_and_far_coordinates_give_zeros_and_zero_gradients(forced_reference):
    bad = [math.nan, math.inf, -math.inf, 1e30, -1e30, 1e6]
    coords = torch.tensor(bad + bad[::-1], dtype=F64).view(1, 2, 1, 6).requires_grad_()
    f1 = torch.randn(1, 3, 1, 6, dtype=F64, requires_grad=True)
    f2 = torch.randn(1, 3, 2, 3, dtype=F64, requires_grad=True)  # level 1 is 1 x 1
    image = torch.randn(1, 2, 4, 5, dtype=F64, requires_grad=True)
    with ops.reference_mode(forced_reference):
        outs = {
            "corr_lookup_alt": ops.corr_lookup_alt(f1, f2, coords, 2, 1),
            "CorrBlock": ops.CorrBlock(f1, f2, 2, 1)(coords),
            "bilinear_sample": ops.bilinear_sample(image, coords)[0],
            "forward_splat": ops.forward_splat(coords, f1),
        }
        grads = {k: torch.autograd.grad(v.sum(), coords, retain_graph=True)[0] for k, v in outs.items()}
    for k, v in outs.items():
        assert torch.equal(v, torch.zeros_like(v)), k
        assert torch.equal(grads[k], torch.zeros_like(coords)), k
    # a level of size 1 samples finite values (RAFT divides by W - 1 = 0 there)
    inside = torch.zeros(1, 2, 1, 6, dtype=F64)
    with ops.reference_mode(forced_reference):
        values = ops.corr_lookup_alt(f1, f2, inside, 2, 0)
    assert torch.isfinite(values).all() and values[:, 1].abs().sum() > 0


# S8 ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_s8_non_finite_value_inside_propagates_on_both_paths(bad):
    image = torch.randn(1, 1, 3, 3, dtype=F64)
    image[0, 0, 1, 2] = bad
    coords = torch.tensor([1.0, 1.5, 1.0, 1.0], dtype=F64).view(1, 2, 1, 2)  # (1, 1): x = 2 tap inside, weight 0
    got = ops.bilinear_sample(image, coords)[0]
    with ops.reference_mode():
        ref = ops.bilinear_sample(image, coords)[0]
    assert torch.isnan(got[0, 0, 0, 0]) and torch.isnan(ref[0, 0, 0, 0])  # Inf * 0 or NaN inside: NaN
    assert not torch.isfinite(got[0, 0, 0, 1]) and not torch.isfinite(ref[0, 0, 0, 1])


# S11 --------------------------------------------------------------------------------------------


def _private_correlation_calls():
    g = torch.Generator().manual_seed(5)
    f = lambda *s: torch.randn(*s, generator=g, dtype=F64)  # noqa: E731
    f1, f2 = f(1, 3, 2, 3), f(1, 3, 4, 4)
    coords = pixel_grid(1, 2, 3, F64) + 0.4 * f(1, 2, 2, 3)
    levels = list(ops.corr_pyramid(f1, f2, 2))
    grad = f(1, 18, 2, 3)
    f1_cl = (f1 * 0.5).reshape(1, 3, 6).transpose(1, 2).contiguous()
    f2_cl = [f2.permute(0, 2, 3, 1).contiguous(),
             torch.nn.functional.avg_pool2d(f2, 2, stride=2).permute(0, 2, 3, 1).contiguous()]
    sizes = ([1, 3, 2, 3], [1, 3, 4, 4])
    o = torch.ops.raft_msf
    return {
        "_corr_pyramid_backward": (o._corr_pyramid_backward.default, ([f(6, 4, 4), f(6, 2, 2)], f1, f2, *sizes, 0.5)),
        "_corr_lookup_backward": (o._corr_lookup_backward.default, (grad, levels, coords, 1, True, True)),
        "_corr_lookup_fused": (o._corr_lookup_fused.default, (levels, f1_cl, f2_cl, coords, 1)),
        "_corr_lookup_fused_backward": (o._corr_lookup_fused_backward.default,
                                        (grad, f1_cl, f2_cl, coords, 1, True, True, True)),
        "_corr_lookup_alt_backward": (o._corr_lookup_alt_backward.default,
                                      (grad, f1, f2, coords, *sizes, 2, 1, 0.5, True, True, True)),
        "_corr_block_backward": (o._corr_block_backward.default, ([grad], [coords], f1, f2, 2, 1, 0.5, True, True)),
    }


@pytest.mark.parametrize("name", list(_private_correlation_calls()))
def test_s11_private_correlation_ops_pass_opcheck(name):
    op, args = _private_correlation_calls()[name]
    torch.library.opcheck(op, args)
