"""raft_msf.ops.forward_splat: C++ kernel against the reference, hand cases, gradients, determinism."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from raft_msf.ops import forward_splat, reference, reference_mode

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-12, atol=1e-12)}
SPECIALS = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30]


def make_flow(b, h, w, dtype, seed=0, scale=3.0, fractional=False):
    """Flow ~ N(0, scale) px; fractional: targets >= 0.1 px away from integer lines (for gradcheck)."""
    g = torch.Generator().manual_seed(seed)
    flow = scale * torch.randn(b, 2, h, w, generator=g, dtype=dtype)
    if fractional:
        flow = flow.floor() + 0.1 + 0.8 * torch.rand(b, 2, h, w, generator=g, dtype=dtype)
    return flow


def make_values(b, c, h, w, dtype, seed=0):
    return torch.randn(b, c, h, w, generator=torch.Generator().manual_seed(seed + 50), dtype=dtype)


def grads(fn, inputs, seed=1):
    inputs = [t.detach().clone().requires_grad_(True) for t in inputs]
    out = fn(*inputs)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    return out, torch.autograd.grad((out * g).sum(), inputs)


class TestForwardSplat:
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", [(2, 3, 6, 7), (1, 1, 1, 1), (2, 2, 1, 9), (1, 4, 8, 1), (3, 5, 10, 12)])
    def test_values(self, dtype, shape):
        b, c, h, w = shape
        flow = make_flow(b, h, w, dtype, seed=sum(shape))
        values = make_values(b, c, h, w, dtype, seed=sum(shape))
        out = forward_splat(flow, values)
        assert out.shape == (b, c, h, w) and out.is_contiguous()
        torch.testing.assert_close(out, reference.forward_splat(flow, values), **TOL[dtype])
        ones = forward_splat(flow)
        assert ones.shape == (b, 1, h, w)
        torch.testing.assert_close(ones, reference.forward_splat(flow), **TOL[dtype])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_zero_flow_gives_ones(self, dtype):
        out = forward_splat(torch.zeros(2, 2, 5, 7, dtype=dtype))
        assert torch.equal(out, torch.ones(2, 1, 5, 7, dtype=dtype))
        values = make_values(2, 3, 5, 7, dtype)
        assert torch.equal(forward_splat(torch.zeros(2, 2, 5, 7, dtype=dtype), values), values)

    def test_half_pixel_shift_splits_mass(self):
        flow = torch.zeros(1, 2, 3, 4)
        flow[:, 0] = 0.5  # every pixel sends half to itself, half to its right neighbour
        out = forward_splat(flow)[0, 0]
        expected = torch.ones(3, 4)
        expected[:, 0] = 0.5  # nobody sends to the first column from the left
        assert torch.equal(out, expected)
        assert out.sum() == 12 - 0.5 * 3  # the right column's outgoing half falls off the map

    def test_single_pixel_weights(self):
        flow = torch.full((1, 2, 3, 3), float("nan"))  # non-finite flows are dropped
        flow[0, :, 0, 0] = torch.tensor([1.25, 0.5])  # pixel (0, 0) -> (1.25, 0.5)
        values = torch.full((1, 1, 3, 3), 8.0)
        out = forward_splat(flow, values)[0, 0]
        expected = torch.zeros(3, 3)
        expected[0, 1], expected[1, 1], expected[0, 2], expected[1, 2] = 3.0, 3.0, 1.0, 1.0
        assert torch.equal(out, expected)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_far_and_non_finite_flow(self, dtype):
        flow = make_flow(2, 3, len(SPECIALS) + 1, dtype)
        for i, v in enumerate(SPECIALS):
            flow[0, 0, :, i] = v
            flow[1, :, 1, i] = v
        values = make_values(2, 2, 3, len(SPECIALS) + 1, dtype)
        out, got = grads(forward_splat, [flow, values])
        ref, expected = grads(reference.forward_splat, [flow, values])
        assert torch.isfinite(out).all()
        torch.testing.assert_close(out, ref, **TOL[dtype])
        for a, r in zip(got, expected):
            torch.testing.assert_close(a, r, **TOL[dtype])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_backward(self, dtype):
        flow = make_flow(2, 6, 7, dtype, seed=3)
        values = make_values(2, 3, 6, 7, dtype, seed=3)
        _, got = grads(forward_splat, [flow, values])
        _, expected = grads(reference.forward_splat, [flow, values])
        for a, r in zip(got, expected):
            torch.testing.assert_close(a, r, **TOL[dtype])
        _, (gf,) = grads(forward_splat, [flow])
        _, (rgf,) = grads(reference.forward_splat, [flow])
        torch.testing.assert_close(gf, rgf, **TOL[dtype])

    @pytest.mark.parametrize("which", [0, 1])
    def test_gradient_of_one_input_only(self, which):
        flow, values = make_flow(2, 4, 5, torch.float64, seed=4), make_values(2, 2, 4, 5, torch.float64, seed=4)
        results = []
        for fn in (forward_splat, reference.forward_splat):
            inputs = [flow.clone(), values.clone()]
            inputs[which].requires_grad_(True)
            results.append(torch.autograd.grad(fn(*inputs).square().sum(), [inputs[which]])[0])
        torch.testing.assert_close(results[0], results[1], **TOL[torch.float64])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_non_contiguous(self, dtype):
        flow = make_flow(2, 6, 7, dtype).permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
        values = make_values(2, 3, 6, 7, dtype).transpose(2, 3).contiguous().transpose(2, 3)
        assert not flow.is_contiguous() and not values.is_contiguous()
        out, got = grads(forward_splat, [flow, values])
        ref, expected = grads(reference.forward_splat, [flow, values])
        torch.testing.assert_close(out, ref, **TOL[dtype])
        for a, r in zip(got, expected):
            torch.testing.assert_close(a, r, **TOL[dtype])

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_gradcheck(self, seed):
        flow = make_flow(2, 4, 5, torch.float64, seed=seed, scale=1.5, fractional=True).requires_grad_(True)
        values = make_values(2, 2, 4, 5, torch.float64, seed=seed).requires_grad_(True)
        assert torch.autograd.gradcheck(forward_splat, (flow, values))
        assert torch.autograd.gradcheck(lambda f: forward_splat(f), (flow,))

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_empty(self, dtype):
        flow = make_flow(0, 4, 5, dtype).requires_grad_(True)
        values = make_values(0, 3, 4, 5, dtype).requires_grad_(True)
        out = forward_splat(flow, values)
        assert out.shape == (0, 3, 4, 5) and forward_splat(flow).shape == (0, 1, 4, 5)
        out.sum().backward()
        assert flow.grad.shape == flow.shape and values.grad.shape == values.shape
        assert forward_splat(make_flow(1, 4, 5, dtype), make_values(1, 0, 4, 5, dtype)).shape == (1, 0, 4, 5)

    @pytest.mark.parametrize("batch", [1, 2, 3])
    def test_deterministic(self, batch):
        flow = make_flow(batch, 40, 48, torch.float32, seed=5, scale=2.0)  # many sources per target
        values = make_values(batch, 3, 40, 48, torch.float32, seed=5)
        out = forward_splat(flow, values)
        for _ in range(3):
            assert torch.equal(forward_splat(flow, values), out)
        previous = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            single = forward_splat(flow, values)
        finally:
            torch.set_num_threads(previous)
        torch.testing.assert_close(single, out, rtol=1e-5, atol=1e-5)
        if batch >= previous:  # one chunk per batch element: independent of the thread count
            assert torch.equal(single, out)

    def test_no_grad_occlusion_use(self):
        flow = make_flow(2, 8, 9, torch.float32, seed=6).requires_grad_(True)
        with torch.no_grad():
            occupancy = forward_splat(flow).clamp(0, 1) > 0.5
        assert occupancy.shape == (2, 1, 8, 9) and not occupancy.requires_grad

    @pytest.mark.parametrize("requires_grad", [False, True])
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("with_values", [False, True])
    def test_opcheck(self, requires_grad, dtype, with_values):
        flow = make_flow(2, 3, 4, dtype, fractional=True).requires_grad_(requires_grad)
        values = make_values(2, 3, 3, 4, dtype).requires_grad_(requires_grad) if with_values else None
        torch.library.opcheck(torch.ops.raft_msf.forward_splat.default, (flow, values))

    @pytest.mark.parametrize("flags", [(True, True), (True, False), (False, True)])
    def test_opcheck_backward_op(self, flags):
        flow, values = make_flow(2, 3, 4, torch.float64), make_values(2, 3, 3, 4, torch.float64)
        grad = torch.randn(2, 3, 3, 4, dtype=torch.float64)
        torch.library.opcheck(torch.ops.raft_msf._forward_splat_backward.default, (grad, flow, values, *flags))


BAD_CASES = [
    (lambda f, v: (f[0], v), "flow must be a 4-D (B, 2, H, W) tensor, got 3-D"),
    (lambda f, v: (f[:, :1], v), "flow must have channels (dim 1, x then y) = 2, got 1"),
    (lambda f, v: (f, v[:1]), "values must have flow's batch size and spatial size (2, C, 4, 5), got shape (1, 3, 4, 5)"),
    (lambda f, v: (f, v[..., :2]), "values must have flow's batch size and spatial size"),
    (lambda f, v: (f, v[0]), "values must be a 4-D (B, C, H, W) tensor, got 3-D"),
    (lambda f, v: (f, v.double()), "values and flow must have the same dtype"),
    (lambda f, v: (f.long(), None), "flow must be float32 or float64, got"),
]


class TestForwardSplatErrors:
    @pytest.mark.parametrize("forced_reference", [False, True])
    @pytest.mark.parametrize("make, message", BAD_CASES)
    def test_bad_arguments(self, make, message, forced_reference):
        flow, values = make_flow(2, 4, 5, torch.float32), make_values(2, 3, 4, 5, torch.float32)
        with reference_mode(forced_reference):
            with pytest.raises(RuntimeError) as info:
                forward_splat(*make(flow, values))
        assert message in str(info.value)


@settings(max_examples=40, deadline=None)
@given(
    b=st.integers(0, 2), c=st.integers(1, 3), h=st.integers(1, 5), w=st.integers(1, 5), seed=st.integers(0, 2**16),
    scale=st.sampled_from([0.0, 0.5, 3.0, 100.0]), special=st.sampled_from([None] + SPECIALS), double=st.booleans(),
    with_values=st.booleans(),
)
def test_fuzz_against_reference(b, c, h, w, seed, scale, special, double, with_values):
    dtype = torch.float64 if double else torch.float32
    flow = make_flow(b, h, w, dtype, seed, scale)
    if special is not None and b > 0:
        flow.view(-1)[torch.randint(flow.numel(), (2,), generator=torch.Generator().manual_seed(seed))] = special
    inputs = [flow, make_values(b, c, h, w, dtype, seed)] if with_values else [flow]
    out, got = grads(forward_splat, inputs, seed)
    ref, expected = grads(reference.forward_splat, inputs, seed)
    torch.testing.assert_close(out, ref, **TOL[dtype])
    for a, r in zip(got, expected):
        torch.testing.assert_close(a, r, **TOL[dtype])


@pytest.mark.parametrize("threads", [1, 2, 4])
@pytest.mark.parametrize("channels", [None, 1, 6])
@pytest.mark.parametrize("scale", [1.0, 40.0])
def test_split_scatter_row_spans_against_reference(threads, channels, scale):
    """B = 1 < threads: the splat's chunks zero and add only the rows they can touch (narrow spans
    for small flow, wide ones for large flow, non-finite vectors touch none)."""
    b, h, w = 1, 19, 21
    flow = make_flow(b, h, w, torch.float64, seed=3, scale=scale)
    n = flow.view(-1)[::7].numel()
    flow.view(-1)[::7] = torch.tensor(SPECIALS, dtype=torch.float64).repeat(n // len(SPECIALS) + 1)[:n]
    values = None if channels is None else make_values(b, channels, h, w, torch.float64, seed=4)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        out = forward_splat(flow, values)
        again = forward_splat(flow, values)
    finally:
        torch.set_num_threads(previous)
    torch.testing.assert_close(out, reference.forward_splat(flow, values), **TOL[torch.float64])
    assert torch.equal(out, again)
