"""Property-based fuzz of every registered op, public and private (hypothesis, seeded, bounded).

Random shapes including 0 and 1, special coordinates (NaN, +-Inf, +-1e30, exact borders),
float32 / float64, contiguous, permuted and channels-last layouts. Each example checks:

* the kernel against its pure-torch reference (values, and gradients for a random upstream grad);
* finite outputs where the contract promises them (finite maps, any coordinates);
* the same bits on a repeat and on 1 vs 2 threads (outputs and gradients);
* double backward: a clear RuntimeError;
* private ops called directly: a valid call equals the reference vector-Jacobian product, and a
  call with one operand of the wrong shape raises a RuntimeError (never reads out of bounds:
  run this file under the AddressSanitizer build to prove the last part, see README).

``gradcheck`` runs on tiny float64 shapes with coordinates away from the bilinear kinks.
``RAFT_MSF_FUZZ_EXAMPLES`` (default 30) sets the examples per property; the seed is fixed
(``derandomize``), so CI always runs the same cases.
"""

from __future__ import annotations

import math
import os
import re
from typing import Callable, Dict, List, Sequence

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import raft_msf.ops as ops
from raft_msf.ops import reference

from tests._testing import tolerance

_ops = torch.ops.raft_msf
EXAMPLES = int(os.environ.get("RAFT_MSF_FUZZ_EXAMPLES", "30"))
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
GRADCHECK_FUZZ = settings(FUZZ, max_examples=max(3, EXAMPLES // 5))
DTYPES = [torch.float32, torch.float64]
SPECIAL = [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, -1.0, -2.0, -2.5, 1e-7, -1e-7, 0.5]

# Every registered op and the properties below that exercise it (a new op must be added here).
COVERAGE = {
    "bilinear_sample": "test_fuzz_bilinear_sample", "_bilinear_sample_backward": "test_fuzz_bilinear_sample",
    "forward_splat": "test_fuzz_forward_splat", "_forward_splat_backward": "test_fuzz_forward_splat",
    "project_scene_flow": "test_fuzz_geometry", "_project_scene_flow_backward": "test_fuzz_geometry",
    "warp_by_scene_flow": "test_fuzz_geometry", "_warp_by_scene_flow_backward": "test_fuzz_geometry",
    "corr_pyramid": "test_fuzz_correlation", "_corr_pyramid_backward": "test_fuzz_correlation",
    "corr_lookup": "test_fuzz_correlation", "_corr_lookup_backward": "test_fuzz_correlation",
    "corr_lookup_alt": "test_fuzz_correlation", "_corr_lookup_alt_backward": "test_fuzz_correlation",
    "_corr_lookup_fused": "test_fuzz_correlation", "_corr_lookup_fused_backward": "test_fuzz_correlation",
    "_corr_block_backward": "test_fuzz_correlation",
    "_parallel_threads_used": "test_fuzz_parallel_threads_used",
    "_buffer_cache_bytes": "test_fuzz_buffer_cache", "_empty_buffer_cache": "test_fuzz_buffer_cache",
    # 1-D (stereo) correlation: the private backward ops run through the public ops' autograd
    "corr1d_pyramid": "test_fuzz_correlation_1d", "_corr1d_pyramid_backward": "test_fuzz_correlation_1d",
    "corr1d_lookup": "test_fuzz_correlation_1d", "_corr1d_lookup_backward": "test_fuzz_correlation_1d",
    "corr1d_lookup_alt": "test_fuzz_correlation_1d", "_corr1d_lookup_alt_backward": "test_fuzz_correlation_1d",
    "_corr1d_block_backward": "test_fuzz_correlation_1d",
    # run-time ISA dispatch of the vectorised lookup
    "_cpu_capability": "test_fuzz_cpu_capability", "_cpu_capabilities": "test_fuzz_cpu_capability",
    "_set_cpu_capability": "test_fuzz_cpu_capability",
    # convex upsampling (the private backward runs through the public op's autograd)
    "convex_upsample": "test_fuzz_convex_upsample", "_convex_upsample_backward": "test_fuzz_convex_upsample",
    "instance_norm_": "test_fuzz_instance_norm",
    "gru_gates_": "test_fuzz_gru_gates", "gru_update_": "test_fuzz_gru_gates",
}


def test_fuzz_covers_every_registered_op():
    registered = {n.split("::", 1)[1] for n in torch._C._dispatch_get_all_op_names() if n.startswith("raft_msf::")}
    missing = registered - set(COVERAGE)
    assert not missing, f"registered ops without a fuzz property (add them to COVERAGE and a test): {sorted(missing)}"
    assert set(COVERAGE) <= registered, sorted(set(COVERAGE) - registered)


# ------------------------------------------------------------------------------------------------
# strategies and helpers
# ------------------------------------------------------------------------------------------------


def _gen(data) -> torch.Generator:
    return torch.Generator().manual_seed(data.draw(st.integers(0, 2**31 - 1), label="seed"))


def _layout(data, t: torch.Tensor) -> torch.Tensor:
    """The same values in a contiguous, a permuted (non-contiguous) or a channels-last layout."""
    kind = data.draw(st.sampled_from(["contiguous", "permuted", "channels_last"]), label="layout")
    if kind == "permuted" and t.dim() >= 2:
        return t.transpose(-1, -2).contiguous().transpose(-1, -2)
    if kind == "channels_last" and t.dim() == 4:
        return t.contiguous(memory_format=torch.channels_last)
    return t


def _coords(data, g, b: int, h: int, w: int, height: int, width: int, dtype) -> torch.Tensor:
    """(B, 2, h, w) points around a height x width map with some special values and exact borders."""
    lo = torch.tensor([-3.0, -3.0], dtype=dtype).view(1, 2, 1, 1)
    span = torch.tensor([width + 6.0, height + 6.0], dtype=dtype).view(1, 2, 1, 1)
    c = lo + span * torch.rand(b, 2, h, w, generator=g, dtype=dtype)
    n = c.numel()
    if n and data.draw(st.booleans(), label="specials"):
        borders = [0.0, float(width - 1), float(height - 1), float(width), width - 1 + 1e-3, -1e-3]
        values = data.draw(st.lists(st.sampled_from(SPECIAL + borders), min_size=1, max_size=min(n, 6)), label="vals")
        where = data.draw(st.lists(st.integers(0, n - 1), min_size=len(values), max_size=len(values)), label="idx")
        flat = c.view(-1)
        for i, v in zip(where, values):
            flat[i] = v
    return c


def _close(actual: torch.Tensor, expected: torch.Tensor, what: str, scale: float = 20.0) -> None:
    tol = tolerance(actual.dtype, scale)
    torch.testing.assert_close(actual, expected, equal_nan=True, msg=lambda m: f"{what}: {m}", **tol)


def _leaves(tensors: Sequence[torch.Tensor]) -> List[torch.Tensor]:
    return [t.detach().clone(memory_format=torch.preserve_format).requires_grad_() for t in tensors]


def _run(fn: Callable, inputs: Sequence[torch.Tensor], upstream_seed: int):
    """Outputs of fn(*inputs) and the gradients of sum_k <out_k, random_k> w.r.t. the inputs."""
    leaves = _leaves(inputs)
    outs = fn(*leaves)
    outs = list(outs) if isinstance(outs, (tuple, list)) else [outs]
    g = torch.Generator().manual_seed(upstream_seed)
    diff = [o for o in outs if o.requires_grad]
    grads = [None] * len(leaves)
    if diff:
        upstream = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in diff]
        grads = list(torch.autograd.grad(diff, leaves, upstream, allow_unused=True))
    return [o.detach() for o in outs], grads


def _same_bits(fn: Callable, inputs: Sequence[torch.Tensor], first) -> None:
    """A repeat and a 1-thread run give the bits of the first run."""
    before = torch.get_num_threads()
    try:
        for threads in (before, 1):
            torch.set_num_threads(threads)
            outs, grads = _run(fn, inputs, 7)
            for a, b in zip(outs + grads, first[0] + first[1]):
                if a is None or b is None:
                    assert a is None and b is None
                    continue
                assert torch.equal(a.nan_to_num(1.5), b.nan_to_num(1.5)) and torch.equal(a.isnan(), b.isnan()), \
                    f"not bitwise repeatable on {threads} thread(s)"
    finally:
        torch.set_num_threads(before)


def _check_double_backward(fn: Callable, inputs: Sequence[torch.Tensor]) -> None:
    """Differentiating a gradient raises a clear RuntimeError (at once, for CorrBlock's default mode)."""
    leaves = _leaves(inputs)
    outs = fn(*leaves)
    out = outs[0] if isinstance(outs, (tuple, list)) else outs
    if out.numel() == 0 or not out.requires_grad:
        return
    clear = "not differentiable|does not support double backward"
    try:
        grads = torch.autograd.grad((out * out).sum(), leaves, create_graph=True, allow_unused=True)
    except RuntimeError as exc:
        assert re.search(clear, str(exc)), exc
        return
    live = [g for g in grads if g is not None and g.requires_grad]
    if live:
        with pytest.raises(RuntimeError, match=clear):
            torch.autograd.grad(sum(g.sum() for g in live), leaves, allow_unused=True)


def _compare(kernel: Callable, ref: Callable, inputs, data, *, finite_outputs: bool, scale: float = 20.0) -> None:
    got = _run(kernel, inputs, 7)
    expected = _run(ref, inputs, 7)
    for i, (a, e) in enumerate(zip(got[0], expected[0])):
        _close(a, e, f"output {i}", scale)
        if finite_outputs:
            assert torch.isfinite(a).all(), f"output {i} is not finite"
    for i, (a, e) in enumerate(zip(got[1], expected[1])):
        if a is None or e is None:
            assert (a is None or not a.abs().sum()) and (e is None or not e.abs().sum()), f"gradient {i}"
            continue
        _close(a, e, f"gradient {i}", scale)
        if finite_outputs:
            assert torch.isfinite(a).all(), f"gradient {i} is not finite"
    _same_bits(kernel, inputs, got)
    if data.draw(st.booleans(), label="double backward"):
        _check_double_backward(kernel, inputs)


def _expect_error(call: Callable) -> None:
    with pytest.raises(RuntimeError):
        call()


def _shrink(t: torch.Tensor, dim: int) -> torch.Tensor:
    """t with one more (or, when possible, one fewer) entry along dim."""
    if t.shape[dim] > 1:
        return t.narrow(dim, 0, t.shape[dim] - 1)
    return torch.cat([t, t.narrow(dim, 0, 1) if t.shape[dim] else t.new_zeros(
        tuple(1 if d == dim else s for d, s in enumerate(t.shape)))], dim)


# ------------------------------------------------------------------------------------------------
# warping ops
# ------------------------------------------------------------------------------------------------


@FUZZ
@given(data=st.data())
def test_fuzz_bilinear_sample(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES))
    b, c = data.draw(st.integers(0, 2)), data.draw(st.integers(0, 3))
    h, w = data.draw(st.integers(1, 6)), data.draw(st.integers(1, 6))
    ho, wo = data.draw(st.integers(0, 4)), data.draw(st.integers(0, 4))
    image = _layout(data, torch.randn(b, c, h, w, generator=g, dtype=dtype))
    coords = _layout(data, _coords(data, g, b, ho, wo, h, w, dtype))
    _compare(ops.bilinear_sample, reference.bilinear_sample, [image, coords], data, finite_outputs=True)
    # the private backward called directly: the reference vjp, and operands of the wrong shape refused
    grad = torch.randn(b, c, ho, wo, generator=g, dtype=dtype)
    gi, gc = _ops._bilinear_sample_backward(grad, image, coords, h, w, True, True)
    leaves = _leaves([image, coords])
    ri, rc = torch.autograd.grad(reference.bilinear_sample(*leaves)[0], leaves, grad, allow_unused=True)
    _close(gi, ri if ri is not None else torch.zeros_like(gi), "direct grad image")
    _close(gc, rc if rc is not None else torch.zeros_like(gc), "direct grad coords")
    if grad.numel():
        _expect_error(lambda: _ops._bilinear_sample_backward(_shrink(grad, 2), image, coords, h, w, True, True))
        _expect_error(lambda: _ops._bilinear_sample_backward(grad, _shrink(image, 3), coords, h, w, True, True))


@FUZZ
@given(data=st.data())
def test_fuzz_forward_splat(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES))
    b, c = data.draw(st.integers(0, 2)), data.draw(st.integers(0, 3))
    h, w = data.draw(st.integers(0, 6)), data.draw(st.integers(0, 6))
    pixels = torch.stack(torch.meshgrid(torch.arange(w, dtype=dtype), torch.arange(h, dtype=dtype), indexing="xy"))
    flow = _layout(data, _coords(data, g, b, h, w, h, w, dtype) - pixels)
    with_values = data.draw(st.booleans(), label="values")
    values = _layout(data, torch.randn(b, c, h, w, generator=g, dtype=dtype)) if with_values else None
    inputs = [flow] + ([values] if with_values else [])
    _compare(ops.forward_splat, reference.forward_splat, inputs, data, finite_outputs=True)
    grad = torch.randn(b, c if with_values else 1, h, w, generator=g, dtype=dtype)
    gf, gv = _ops._forward_splat_backward(grad, flow, values, True, with_values)
    leaves = _leaves(inputs)
    ref = torch.autograd.grad(reference.forward_splat(*leaves), leaves, grad, allow_unused=True)
    _close(gf, ref[0] if ref[0] is not None else torch.zeros_like(gf), "direct grad flow")
    if with_values:
        _close(gv, ref[1] if ref[1] is not None else torch.zeros_like(gv), "direct grad values")
        _expect_error(lambda: _ops._forward_splat_backward(_shrink(grad, 1), flow, values, True, True))
    if flow.numel():
        _expect_error(lambda: _ops._forward_splat_backward(grad, _shrink(flow, 3), values, True, with_values))


def _camera(g, b: int, h: int, w: int, dtype) -> torch.Tensor:
    f = 0.5 * (h + w) * (0.5 + torch.rand(b, generator=g, dtype=dtype))
    K = torch.zeros(b, 3, 3, dtype=dtype)
    K[:, 0, 0], K[:, 1, 1] = f, f * (0.8 + 0.4 * torch.rand(b, generator=g, dtype=dtype))
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = (w - 1) / 2, (h - 1) / 2, 1.0
    return K


@FUZZ
@given(data=st.data())
def test_fuzz_geometry(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES))
    b, c = data.draw(st.integers(0, 2)), data.draw(st.integers(0, 3))
    h, w = data.draw(st.integers(1, 5)), data.draw(st.integers(1, 5))
    disp = 0.01 + 0.3 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)
    # Near the clamps the projection amplifies rounding (coords ~ q / min_depth): the extreme
    # disparities and scene flows are compared in float64 only.
    extreme = dtype == torch.float64
    if extreme and disp.numel() and data.draw(st.booleans(), label="special disp"):
        special = [0.0, -1e-8, 1e-12, -0.3, 5.0, 1e-5]
        flat = disp.view(-1)
        for i in data.draw(st.lists(st.integers(0, disp.numel() - 1), min_size=1, max_size=3)):
            flat[i] = data.draw(st.sampled_from(special))
    # (sf = 0 would put every projected point on an integer, a kink of the bilinear weights where the
    # two paths' one-sided derivatives may legitimately differ by a rounding of the point)
    sf = data.draw(st.sampled_from([0.3, 3.0] if extreme else [0.3])) * torch.randn(b, 3, h, w, generator=g, dtype=dtype)
    K = _camera(g, b, h, w, dtype)
    disp, sf = _layout(data, disp), _layout(data, sf)
    project = lambda d, s: ops.project_scene_flow(d, s, K)  # noqa: E731
    project_ref = lambda d, s: reference.project_scene_flow(d, s, K)  # noqa: E731
    _compare(project, project_ref, [disp, sf], data, finite_outputs=True, scale=200.0)
    image = _layout(data, torch.randn(b, c, h, w, generator=g, dtype=dtype))
    warp = lambda i, d, s: ops.warp_by_scene_flow(i, d, s, K)[0]  # noqa: E731
    warp_ref = lambda i, d, s: reference.warp_by_scene_flow(i, d, s, K)[0]  # noqa: E731
    _compare(warp, warp_ref, [image, disp, sf], data, finite_outputs=True, scale=200.0)
    # the mask jumps at the map border: compare it away from where the two paths' rounding of the
    # projected point could fall on either side
    mask = ops.warp_by_scene_flow(image, disp, sf, K)[1]
    x, y = reference.project_scene_flow(disp, sf, K)[0].unbind(1)
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    eps = 1e-3 * (1 + x.abs().maximum(y.abs()))
    near = ((x.abs() < eps) | ((x - (w - 1)).abs() < eps) | (y.abs() < eps) | ((y - (h - 1)).abs() < eps))
    assert ((mask[:, 0] == inside.to(mask.dtype)) | near).all()
    grad = torch.randn(b, 2, h, w, generator=g, dtype=dtype)
    gd, gs = _ops._project_scene_flow_backward(grad, disp, sf, K, 0.54, 1e-3, 80.0)
    leaves = _leaves([disp, sf])
    rd, rs = torch.autograd.grad(reference.project_scene_flow(*leaves, K)[0], leaves, grad)
    _close(gd, rd, "direct grad disp", 200.0)
    _close(gs, rs, "direct grad sf", 200.0)
    _expect_error(lambda: _ops._project_scene_flow_backward(_shrink(grad, 3), disp, sf, K, 0.54, 1e-3, 80.0))
    gw = torch.randn(b, c, h, w, generator=g, dtype=dtype)
    _expect_error(lambda: _ops._warp_by_scene_flow_backward(gw, _shrink(image, 2), disp, sf, K, h, w, 0.54, 1e-3,
                                                           80.0, True, True))
    _expect_error(lambda: _ops._warp_by_scene_flow_backward(gw, image, disp, _shrink(sf, 1), K, h, w, 0.54, 1e-3,
                                                           80.0, True, True))


# ------------------------------------------------------------------------------------------------
# correlation ops
# ------------------------------------------------------------------------------------------------


def _block(mode, levels: int, radius: int) -> Callable:
    def lookups(f1, f2, c1, c2):
        block = ops.CorrBlock(f1, f2, levels, radius, fused_backward=mode)
        return block(c1), block(c2)

    return lookups


@FUZZ
@given(data=st.data())
def test_fuzz_correlation(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES))
    b, c = data.draw(st.integers(0, 2)), data.draw(st.integers(0, 3))
    h1, w1 = data.draw(st.integers(0, 4)), data.draw(st.integers(0, 4))
    h2, w2 = data.draw(st.integers(1, 7)), data.draw(st.integers(1, 7))
    levels = data.draw(st.integers(1, max(1, min(h2, w2).bit_length())), label="levels")
    radius = data.draw(st.integers(0, 2), label="radius")
    f1 = _layout(data, torch.randn(b, c, h1, w1, generator=g, dtype=dtype))
    f2 = _layout(data, torch.randn(b, c, h2, w2, generator=g, dtype=dtype))
    c1 = _layout(data, _coords(data, g, b, h1, w1, h2, w2, dtype))
    c2 = _coords(data, g, b, h1, w1, h2, w2, dtype)
    scale = 1.0 / math.sqrt(c) if c else 1.0

    pyramid = lambda a, z: ops.corr_pyramid(a, z, levels)  # noqa: E731
    pyramid_ref = lambda a, z: reference.corr_pyramid(a, z, levels, scale)  # noqa: E731
    _compare(pyramid, pyramid_ref, [f1, f2], data, finite_outputs=True)

    vol = reference.corr_pyramid(f1, f2, levels, scale)
    lookup = lambda c_, *lv: ops.corr_lookup(list(lv), c_, radius)  # noqa: E731
    lookup_ref = lambda c_, *lv: reference.corr_lookup(list(lv), c_, radius)  # noqa: E731
    _compare(lookup, lookup_ref, [c1, *vol], data, finite_outputs=True)

    alt = lambda a, z, c_: ops.corr_lookup_alt(a, z, c_, levels, radius)  # noqa: E731
    alt_ref = lambda a, z, c_: reference.corr_lookup_alt(a, z, c_, levels, radius, scale)  # noqa: E731
    _compare(alt, alt_ref, [f1, f2, c1], data, finite_outputs=True)

    def two_ref(a, z, x, y):
        p = reference.corr_pyramid(a, z, levels, scale)
        return reference.corr_lookup(p, x, radius), reference.corr_lookup(p, y, radius)

    mode = data.draw(st.sampled_from([True, "per_lookup", False]), label="CorrBlock mode")
    _compare(_block(mode, levels, radius), two_ref, [f1, f2, c1, c2], data, finite_outputs=True)

    _fuzz_private_correlation(data, g, f1, f2, c1, c2, levels, radius, scale)


def _fuzz_private_correlation(data, g, f1, f2, c1, c2, levels, radius, scale) -> None:
    """Direct calls of the private correlation ops: reference vjps, and wrong shapes refused."""
    b, c, h1, w1 = f1.shape
    kk = levels * (2 * radius + 1) ** 2
    grad = torch.randn(b, kk, h1, w1, generator=g, dtype=f1.dtype)
    leaves = _leaves([f1, f2, c1])
    ref_out = reference.corr_lookup(reference.corr_pyramid(leaves[0], leaves[1], levels, scale), leaves[2], radius)
    ref = [x if x is not None else torch.zeros_like(l) for x, l in
           zip(torch.autograd.grad(ref_out, leaves, grad, allow_unused=True), leaves)]
    sizes = (list(f1.shape), list(f2.shape))

    g1, g2, gc = _ops._corr_lookup_alt_backward(grad, f1, f2, c1, *sizes, levels, radius, scale, True, True, True)
    for name, got, expected in (("fmap1", g1, ref[0]), ("fmap2", g2, ref[1]), ("coords", gc, ref[2])):
        _close(got, expected, f"_corr_lookup_alt_backward {name}")
    g1, g2 = _ops._corr_block_backward([grad, grad], [c1, c1], f1, f2, levels, radius, scale, True, True)
    _close(g1, 2 * ref[0], "_corr_block_backward fmap1")
    _close(g2, 2 * ref[1], "_corr_block_backward fmap2")

    vol = list(_ops.corr_pyramid(f1, f2, levels, scale))
    glevels, gc = _ops._corr_lookup_backward(grad, vol, c1, radius, True, True)
    _close(gc, ref[2], "_corr_lookup_backward coords")
    g1, g2 = _ops._corr_pyramid_backward(list(glevels), f1, f2, *sizes, scale)
    _close(g1, ref[0], "_corr_pyramid_backward fmap1")
    _close(g2, ref[1], "_corr_pyramid_backward fmap2")

    f1_cl = (f1 * scale).reshape(b, c, h1 * w1).transpose(1, 2).contiguous()
    f2_cl, level = [], f2
    for l in range(levels):
        if l:
            level = _pool(level)
        f2_cl.append(level.permute(0, 2, 3, 1).contiguous())
    out = _ops._corr_lookup_fused(vol, f1_cl, f2_cl, c1, radius)
    _close(out, ref_out.detach(), "_corr_lookup_fused")
    gf1, gf2, gc = _ops._corr_lookup_fused_backward(grad, f1_cl, f2_cl, c1, radius, True, True, True)
    _close(gc, ref[2], "_corr_lookup_fused_backward coords")
    # gf1 is the gradient of the (scaled, channels-last) fmap1_cl, gf2 one per channels-last pooled level
    # of fmap2: chained back to fmap1 and fmap2 they are the reference's gradients
    _close((scale * gf1).transpose(1, 2).reshape(b, c, h1, w1), ref[0], "_corr_lookup_fused_backward fmap1")
    assert len(gf2) == levels and all(x.shape == t.shape for x, t in zip(gf2, f2_cl))
    f2_leaf = f2.detach().clone().requires_grad_()
    chained, level = [], f2_leaf
    for l in range(levels):
        if l:
            level = _pool(level)
        chained.append(level.permute(0, 2, 3, 1))
    linked = [(x, gx) for x, gx in zip(chained, gf2) if x.requires_grad]  # _pool of an empty map is a new tensor
    g2 = torch.autograd.grad([x for x, _ in linked], f2_leaf, [gx for _, gx in linked], allow_unused=True)[0]
    _close(torch.zeros_like(f2) if g2 is None else g2, ref[1], "_corr_lookup_fused_backward fmap2")

    # one operand of the wrong shape: a RuntimeError, never a read past a buffer
    if b * h1 * w1:
        _expect_error(lambda: _ops._corr_lookup_fused(vol, _shrink(f1_cl, 1), f2_cl, c1, radius))
        _expect_error(lambda: _ops._corr_lookup_fused_backward(grad, _shrink(f1_cl, 1), f2_cl, c1, radius,
                                                               True, True, True))
        _expect_error(lambda: _ops._corr_lookup_backward(_shrink(grad, 1), vol, c1, radius, True, True))
        _expect_error(lambda: _ops._corr_block_backward([_shrink(grad, 3)], [c1], f1, f2, levels, radius, scale,
                                                        True, True))
        _expect_error(lambda: _ops._corr_lookup_alt_backward(grad, _shrink(f1, 2), None, c1, *sizes, levels, radius,
                                                             scale, False, True, False))
    _expect_error(lambda: _ops._corr_lookup_fused(vol, f1_cl, [_shrink(t, 3) for t in f2_cl], c1, radius))
    _expect_error(lambda: _ops._corr_lookup_alt_backward(grad, None, _shrink(f2, 3), c1, *sizes, levels, radius,
                                                         scale, True, False, False))
    _expect_error(lambda: _ops._corr_pyramid_backward(list(glevels), _shrink(f1, 3), f2, *sizes, scale))


@FUZZ
@given(data=st.data())
def test_fuzz_correlation_1d(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES))
    b, c, h = data.draw(st.integers(0, 2)), data.draw(st.integers(0, 3)), data.draw(st.integers(0, 3))
    w1, w2 = data.draw(st.integers(0, 5)), data.draw(st.integers(1, 9))
    levels = data.draw(st.integers(1, w2.bit_length()), label="levels")
    radius = data.draw(st.integers(0, 3), label="radius")
    f1 = _layout(data, torch.randn(b, c, h, w1, generator=g, dtype=dtype))
    f2 = _layout(data, torch.randn(b, c, h, w2, generator=g, dtype=dtype))
    c1 = _coords(data, g, b, h, w1, h, w2, dtype)[:, :1].contiguous()
    scale = 1.0 / math.sqrt(c) if c else 1.0

    pyramid = lambda a, z: ops.corr1d_pyramid(a, z, levels)  # noqa: E731
    pyramid_ref = lambda a, z: reference.corr1d_pyramid(a, z, levels, scale)  # noqa: E731
    _compare(pyramid, pyramid_ref, [f1, f2], data, finite_outputs=True)

    vol = reference.corr1d_pyramid(f1, f2, levels, scale)
    lookup = lambda c_, *lv: ops.corr1d_lookup(list(lv), c_, radius)  # noqa: E731
    lookup_ref = lambda c_, *lv: reference.corr1d_lookup(list(lv), c_, radius)  # noqa: E731
    _compare(lookup, lookup_ref, [c1, *vol], data, finite_outputs=True)

    alt = lambda a, z, c_: ops.corr1d_lookup_alt(a, z, c_, levels, radius)  # noqa: E731
    alt_ref = lambda a, z, c_: reference.corr1d_lookup_alt(a, z, c_, levels, radius, scale)  # noqa: E731
    _compare(alt, alt_ref, [f1, f2, c1], data, finite_outputs=True)

    def block(a, z, x):
        return ops.CorrBlock1D(a, z, num_levels=levels, radius=radius)(x)

    def block_ref(a, z, x):  # the block's output is float32, as RAFT-Stereo's .float()
        return reference.corr1d_lookup(reference.corr1d_pyramid(a, z, levels, scale), x, radius).float()

    _compare(block, block_ref, [f1, f2, c1], data, finite_outputs=True)


@FUZZ
@given(data=st.data())
def test_fuzz_cpu_capability(data):
    from raft_msf.ops import _isa

    supported = _ops._cpu_capabilities()
    assert supported and set(supported) <= set(_isa.CAPABILITIES)
    before = _ops._cpu_capability()
    assert before in supported
    name = data.draw(st.sampled_from(list(_isa.CAPABILITIES) + ["sse9", ""]), label="capability")
    g = _gen(data)
    f1, f2 = torch.randn(1, 3, 2, 5, generator=g), torch.randn(1, 3, 6, 7, generator=g)
    coords = _coords(data, g, 1, 2, 5, 6, 7, torch.float32)
    try:
        if name not in supported:
            _expect_error(lambda: _ops._set_cpu_capability(name))
            assert _ops._cpu_capability() == before
            return
        _ops._set_cpu_capability(name)
        assert _ops._cpu_capability() == name
        vol = ops.corr_pyramid(f1, f2, 2)
        _close(ops.corr_lookup(vol, coords, 2), reference.corr_lookup(vol, coords, 2), f"corr_lookup on {name}")
    finally:
        _ops._set_cpu_capability(before)


def _pool(t: torch.Tensor) -> torch.Tensor:
    if t.numel() == 0:
        return t.new_empty(t.shape[0], t.shape[1], t.shape[2] // 2, t.shape[3] // 2)
    return torch.nn.functional.avg_pool2d(t, 2, stride=2)


_MAX_THREADS = torch.get_num_threads()


@FUZZ
@given(n=st.integers(-3, 5000), threads=st.integers(1, _MAX_THREADS))
def test_fuzz_parallel_threads_used(n, threads):
    """A parallel_for of n items with grain 1 on T threads runs on exactly the threads ATen's OpenMP
    split gives work to: min(T, n) threads share n in chunks of ceil(n / min(T, n)), so
    ceil(n / chunk) of them get a chunk (all T once n >= T, up to the rounding of the chunks)."""
    if n < 1:
        with pytest.raises(RuntimeError, match="n must be >= 1"):
            _ops._parallel_threads_used(n)
        return
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        used = _ops._parallel_threads_used(n)
    finally:
        torch.set_num_threads(before)
    chunk = -(-n // min(threads, n))
    assert used == -(-n // chunk), (n, threads, used)


@settings(FUZZ, max_examples=max(3, EXAMPLES // 3))
@given(data=st.data())
def test_fuzz_buffer_cache(data):
    """Outputs in reused (NaN-poisoned) cache blocks equal the reference; the idle count adds up."""
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES), label="dtype")
    queries = data.draw(st.sampled_from([(64, 96), (128, 192), (96, 160)]), label="fmap1 size")
    h2, w2 = data.draw(st.integers(4, 24), label="h2"), data.draw(st.integers(4, 24), label="w2")
    f1 = torch.randn(1, 4, *queries, generator=g, dtype=dtype)
    f2 = torch.randn(1, 4, h2, w2, generator=g, dtype=dtype)
    _ops._empty_buffer_cache()
    assert _ops._buffer_cache_bytes() == 0
    for _ in range(2):  # the second pyramid takes the first's (poisoned) blocks
        pyramid = ops.corr_pyramid(f1, f2, 2)
        expected_idle = sum(t.nbytes for t in pyramid if t.nbytes >= 8 << 20)
        for t in pyramid:
            t.fill_(math.nan)
        del pyramid, t
        assert _ops._buffer_cache_bytes() == expected_idle
    pyramid = ops.corr_pyramid(f1, f2, 2)
    for level, (got, want) in enumerate(zip(pyramid, reference.corr_pyramid(f1, f2, 2))):
        _close(got, want, f"corr_pyramid level {level} from cached blocks")
    _ops._empty_buffer_cache()
    assert _ops._buffer_cache_bytes() == 0


# ------------------------------------------------------------------------------------------------
# convex upsampling
# ------------------------------------------------------------------------------------------------

# |kernel - reference| of an output, relative to the largest finite |x| of its 3x3 neighbourhood
# (an output is a convex combination of those 9 values: a few ulp of it is rounding)
CONVEX_TOL = {torch.float32: 5e-6, torch.float64: 1e-13}


def _sprinkle(data, t: torch.Tensor, label: str) -> torch.Tensor:
    """t with up to 6 entries replaced by values of SPECIAL."""
    n = t.numel()
    if n and data.draw(st.booleans(), label=f"{label} specials"):
        values = data.draw(st.lists(st.sampled_from(SPECIAL), min_size=1, max_size=min(n, 6)), label=f"{label} vals")
        where = data.draw(st.lists(st.integers(0, n - 1), min_size=len(values), max_size=len(values)),
                          label=f"{label} idx")
        flat = t.view(-1)
        for i, v in zip(where, values):
            flat[i] = v
    return t


def _neighbourhood_scale(x: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, C, f h, f w): the largest finite |x| among the 3x3 neighbours of each output's cell."""
    finite = torch.where(torch.isfinite(x), x.abs(), torch.zeros_like(x))
    local = torch.nn.functional.max_pool2d(finite, 3, stride=1, padding=1)
    return local.repeat_interleave(factor, 2).repeat_interleave(factor, 3)


def _same_pattern(actual: torch.Tensor, expected: torch.Tensor, what: str) -> None:
    assert torch.equal(actual.isnan(), expected.isnan()), f"{what}: NaN in other places"
    assert torch.equal(actual.isinf(), expected.isinf()), f"{what}: infinities in other places"
    assert torch.equal(actual[actual.isinf()], expected[expected.isinf()]), f"{what}: infinities of other signs"


@FUZZ
@given(data=st.data())
def test_fuzz_convex_upsample(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES), label="dtype")
    factor = data.draw(st.sampled_from([1, 2, 3, 4, 8]), label="factor")
    padding = data.draw(st.sampled_from(["zeros", "replicate"]), label="padding")
    b, c = data.draw(st.integers(0, 2), label="b"), data.draw(st.integers(0, 3), label="c")
    h, w = data.draw(st.integers(0, 5), label="h"), data.draw(st.integers(0, 6), label="w")
    logit_scale = data.draw(st.sampled_from([1.0, 10.0, 80.0, 1e4]), label="logit scale")
    x = _sprinkle(data, torch.randn(b, c, h, w, generator=g, dtype=dtype), "x")
    mask = _sprinkle(data, logit_scale * torch.randn(b, 9 * factor * factor, h, w, generator=g, dtype=dtype), "mask")
    x, mask = _layout(data, x), _layout(data, mask)
    isa = data.draw(st.sampled_from(ops.supported_cpu_capabilities()), label="isa")
    replicate = padding == "replicate"

    with ops.cpu_capability_scope(isa):
        out = ops.convex_upsample(x, mask, factor, padding)
        direct = _ops.convex_upsample(x, mask, factor, replicate)
        before = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            single = ops.convex_upsample(x, mask, factor, padding)
        finally:
            torch.set_num_threads(before)
    ref = reference.convex_upsample(x, mask, factor, padding)
    assert out.shape == (b, c, factor * h, factor * w) and out.dtype == dtype and out.is_contiguous()
    for other, what in ((direct, "the registered op"), (single, "1 thread")):
        assert torch.equal(out.nan_to_num(1.5), other.nan_to_num(1.5)) and torch.equal(out.isnan(), other.isnan()), \
            f"{what}: other bits"

    # values: the reference's, NaN / Inf in the same places
    _same_pattern(out, ref, "output")
    finite_inputs = bool(torch.isfinite(x).all() and torch.isfinite(mask).all())
    if finite_inputs:
        assert torch.isfinite(out).all(), "finite inputs, non-finite output"
    if out.numel():
        both = torch.isfinite(ref)
        err = (out - ref).abs()[both]
        bound = (CONVEX_TOL[dtype] * _neighbourhood_scale(x, factor))[both]
        assert (err <= bound).all(), f"output: max error {(err - bound).max().item():.3g} over the bound ({isa})"

    # gradients: the reference's where the inputs are finite; never a crash otherwise
    leaves = _leaves([x, mask])
    up = ops.convex_upsample(*leaves, factor, padding)
    upstream = torch.randn(up.shape, generator=g, dtype=dtype)
    gx, gm = torch.autograd.grad(up, leaves, upstream)
    assert gx.shape == x.shape and gm.shape == mask.shape
    if finite_inputs and up.numel():
        ref_leaves = _leaves([x, mask])
        rx, rm = torch.autograd.grad(reference.convex_upsample(*ref_leaves, factor, padding), ref_leaves, upstream)
        big_x, big_g = x.abs().max().item(), upstream.abs().max().item()
        rel = 1e-6 if dtype == torch.float32 else 1e-13
        for got, want, scale, what in ((gx, rx, big_g * 9 * factor * factor, "x"),
                                       (gm, rm, big_x * big_g * max(c, 1) * 9, "mask")):
            torch.testing.assert_close(got, want, rtol=tolerance(dtype)["rtol"], atol=rel * scale,
                                       msg=lambda m: f"gradient of {what}: {m}")
        if data.draw(st.booleans(), label="double backward"):  # first order only, like every kernel's gradient
            a, m = _leaves([x, mask])
            ga, gmm = torch.autograd.grad(ops.convex_upsample(a, m, factor, padding), (a, m), upstream, create_graph=True)
            with pytest.raises(RuntimeError, match="not differentiable: double backward"):
                torch.autograd.grad(ga.square().sum() + (gmm * m).sum(), (a, m))

    # a mask of the wrong shape: a ValueError from the registered op, never a read past the buffer
    dim = data.draw(st.integers(0, 3), label="wrong dim")
    with pytest.raises(ValueError, match="mask must have shape"):
        _ops.convex_upsample(x, _shrink(mask, dim), factor, replicate)


@FUZZ
@given(data=st.data())
def test_fuzz_instance_norm(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES), label="dtype")
    b, c = data.draw(st.integers(0, 2), label="b"), data.draw(st.integers(0, 40), label="c")
    h, w = data.draw(st.integers(0, 5), label="h"), data.draw(st.integers(0, 70), label="w")
    scale = data.draw(st.sampled_from([1e-3, 1.0, 1e3]), label="scale")
    shift = data.draw(st.sampled_from([0.0, 10.0, -1e3]), label="shift")
    x = scale * torch.randn(b, c, h, w, generator=g, dtype=dtype) + shift
    if x.numel() and data.draw(st.booleans(), label="non-finite"):  # (1e30 would overflow float32 squares, as in torch)
        x.view(-1)[data.draw(st.integers(0, x.numel() - 1), label="where")] = data.draw(
            st.sampled_from([math.nan, math.inf, -math.inf]), label="value")
    x = x.contiguous(memory_format=torch.channels_last)
    residual = None
    if data.draw(st.booleans(), label="residual"):
        residual = _layout(data, torch.randn(b, c, h, w, generator=g, dtype=dtype))
    relu = data.draw(st.booleans(), label="relu")
    eps = data.draw(st.sampled_from([1e-5, 1e-3, 1.0]), label="eps")
    isa = data.draw(st.sampled_from(ops.supported_cpu_capabilities()), label="isa")

    def run(threads=None):
        y = x.clone(memory_format=torch.channels_last)
        before = torch.get_num_threads()
        try:
            if threads:
                torch.set_num_threads(threads)
            with ops.cpu_capability_scope(isa), torch.no_grad():
                ops.instance_norm_(y, residual, eps, relu)
        finally:
            torch.set_num_threads(before)
        return y

    out, single = run(), run(1)
    assert out.shape == x.shape and out.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(out.nan_to_num(1.5), single.nan_to_num(1.5)) and torch.equal(out.isnan(), single.isnan()), \
        "1 thread: other bits"
    ref = reference.instance_norm(x.double(), None if residual is None else residual.double(), eps, relu)
    if out.numel():
        # a NaN or an infinity in a channel makes the channel NaN, as in the reference
        assert torch.equal(out.isnan(), ref.isnan()), "NaN in other places"
        finite = ~ref.isnan()
        bound = (1e-4 if dtype == torch.float32 else 1e-10) * max(1.0, ref[finite].abs().max().item() if finite.any() else 1.0)
        torch.testing.assert_close(out[finite].double(), ref[finite], rtol=0, atol=bound)

    # a residual of the wrong shape: a ValueError from the registered op, never a read past the buffer
    if x.dim() == 4 and x.numel():
        dim = data.draw(st.integers(0, 3), label="wrong dim")
        with torch.no_grad(), pytest.raises(ValueError, match="residual must have the shape of x"):
            _ops.instance_norm_(x.clone(memory_format=torch.channels_last), _shrink(x, dim), eps, relu)


@FUZZ
@given(data=st.data())
def test_fuzz_gru_gates(data):
    g = _gen(data)
    dtype = data.draw(st.sampled_from(DTYPES), label="dtype")
    b, hidden = data.draw(st.integers(0, 2), label="b"), data.draw(st.integers(1, 40), label="hidden")
    h, w = data.draw(st.integers(0, 4), label="h"), data.draw(st.integers(0, 9), label="w")
    extra = data.draw(st.integers(0, 5), label="extra x channels")
    cl = torch.channels_last
    zr = _sprinkle(data, 5 * torch.randn(b, 2 * hidden, h, w, generator=g, dtype=dtype), "zr").contiguous(memory_format=cl)
    x = torch.randn(b, hidden + extra, h, w, generator=g, dtype=dtype).contiguous(memory_format=cl)
    q = _sprinkle(data, 3 * torch.randn(b, hidden, h, w, generator=g, dtype=dtype), "q").contiguous(memory_format=cl)
    state = _layout(data, torch.randn(b, hidden, h, w, generator=g, dtype=dtype)).contiguous(memory_format=cl)
    isa = data.draw(st.sampled_from(ops.supported_cpu_capabilities()), label="isa")

    def run(threads=None):
        a, y, c = zr.clone(memory_format=cl), x.clone(memory_format=cl), q.clone(memory_format=cl)
        before = torch.get_num_threads()
        try:
            if threads:
                torch.set_num_threads(threads)
            with ops.cpu_capability_scope(isa), torch.no_grad():
                ops.gru_gates_(a, y, hidden)
                ops.gru_update_(c, state, a[:, :hidden])
        finally:
            torch.set_num_threads(before)
        return a, y, c

    out, single = run(), run(1)
    for got, one, what in zip(out, single, ("zr", "x", "q")):
        assert torch.equal(got.nan_to_num(1.5), one.nan_to_num(1.5)) and torch.equal(got.isnan(), one.isnan()), \
            f"{what}: other bits on 1 thread"
    want_zr, want_x = reference.gru_gates(zr.double(), x.double(), hidden)
    want_q = reference.gru_update(q.double(), state.double(), want_zr[:, :hidden])
    bound = 1e-6 if dtype == torch.float32 else 1e-12
    for got, want, what in zip(out, (want_zr, want_x, want_q), ("zr", "x", "q")):
        assert torch.equal(got.isnan(), want.isnan()), f"{what}: NaN in other places"
        finite = ~want.isnan()
        torch.testing.assert_close(got[finite].double(), want[finite], rtol=0, atol=bound * 4,
                                   msg=lambda m: f"{what}: {m}")


# ------------------------------------------------------------------------------------------------
# gradcheck on tiny float64 shapes, coordinates away from the bilinear kinks
# ------------------------------------------------------------------------------------------------


def _smooth_coords(g, b, h, w, height, width) -> torch.Tensor:
    base = torch.randint(-1, max(height, width) + 1, (b, 2, h, w), generator=g).double()
    return base + 0.2 + 0.6 * torch.rand(b, 2, h, w, generator=g, dtype=torch.float64)


GRADCHECK: Dict[str, Callable] = {
    "bilinear_sample": lambda g: (lambda i, c: ops.bilinear_sample(i, c)[0],
                                  [torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64),
                                   _smooth_coords(g, 1, 2, 2, 3, 3)]),
    "forward_splat": lambda g: (ops.forward_splat,
                                [_smooth_coords(g, 1, 2, 3, 3, 3) - 1.0,
                                 torch.randn(1, 2, 2, 3, generator=g, dtype=torch.float64)]),
    "project_scene_flow": lambda g: (lambda d, s, K=_camera(g, 1, 2, 3, torch.float64): ops.project_scene_flow(d, s, K),
                                     [0.05 + 0.2 * torch.rand(1, 1, 2, 3, generator=g, dtype=torch.float64),
                                      0.3 * torch.randn(1, 3, 2, 3, generator=g, dtype=torch.float64)]),
    "corr_lookup_alt": lambda g: (lambda a, z, c: ops.corr_lookup_alt(a, z, c, 2, 1),
                                  [torch.randn(1, 2, 2, 2, generator=g, dtype=torch.float64),
                                   torch.randn(1, 2, 4, 4, generator=g, dtype=torch.float64),
                                   _smooth_coords(g, 1, 2, 2, 4, 4)]),
    "CorrBlock": lambda g: (lambda a, z, c: ops.CorrBlock(a, z, 2, 1)(c),
                            [torch.randn(1, 2, 2, 2, generator=g, dtype=torch.float64),
                             torch.randn(1, 2, 4, 4, generator=g, dtype=torch.float64),
                             _smooth_coords(g, 1, 2, 2, 4, 4)]),
    "convex_upsample": lambda g: (lambda a, m: ops.convex_upsample(a, m, 2, "replicate"),
                                  [torch.randn(1, 2, 2, 3, generator=g, dtype=torch.float64),
                                   3 * torch.randn(1, 36, 2, 3, generator=g, dtype=torch.float64)]),
}


@pytest.mark.parametrize("name", list(GRADCHECK))
@GRADCHECK_FUZZ
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_gradcheck_on_tiny_shapes(name, seed):
    fn, inputs = GRADCHECK[name](torch.Generator().manual_seed(seed))
    inputs = [t.requires_grad_() for t in inputs]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)
